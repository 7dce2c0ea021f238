"""``hilens simulate``, ``hilens campaign``, ``hilens summarize`` and ``hilens catalog select``.

* ``simulate SOURCE --lens MODEL [--realisations N] --n 1000 --prior uniform:8,11 --out DIR [--seed S] [--chunk 250]``
  one (source, lens model) ensemble in this process, one netCDF file per chunk;
* ``campaign SOURCES... --lens MODELS... --n N --out DIR [--scheduler ADDR] [--resume]``: every source x
  every lens model as Dask tasks (LocalCluster by default);
* ``summarize DIR``: table (printed, and ``summary.csv``/``summary.json``) and figures per ensemble;
* ``catalog select CAT --cluster abell370 --lens MODEL --out DIR``: criteria (i)-(vii) on HFF-DeepSpace files.
"""
from __future__ import annotations

from ._paths import output_dir

import json
import sys
from pathlib import Path

from ..errors import InputError


def _grid_args(p) -> None:
    g = p.add_argument_group("ray-tracer accuracy (defaults: the ray tracer's; the image search box is sized "
                             "automatically from the disk radius and the lens deflection)")
    g.add_argument("--pixel", type=float, default=None, help="image-plane pixel, arcsec (default 0.2)")
    g.add_argument("--supersample", type=int, default=None, help="sub-rays per pixel per axis (default 1)")
    g.add_argument("--search-half-size", type=float, default=None, metavar="ARCSEC",
                   help="half-size of the square searched for images around the source (default 100 arcsec); "
                        "enlarge it when images of large disks reach the edge of the search box")
    g.add_argument("--direct", action="store_true",
                   help="trace Lenstool / multi-plane models ray by ray (the reference) instead of through their "
                        "cached deflection table (default; lens/tabulated.py)")
    g.add_argument("--table-pixel", type=float, default=None, metavar="ARCSEC",
                   help="node spacing of the deflection tables of slow lens models (default 0.1 arcsec)")


def _ensemble_args(p) -> None:
    p.add_argument("--lens", required=True, nargs="+", metavar="MODEL",
                   help="lens model(s): a lens-catalogue name (hilens lens list; NAME#K for MCMC realisation K), "
                        "@CLUSTER for every model of a cluster, Lenstool best.par, 'X.fits,Y.fits' HFF maps, "
                        "or an analytic spec")
    p.add_argument("--z-lens", type=float, default=None, help="lens redshift (analytic specs without z=, HFF maps)")
    p.add_argument("--realisations", type=int, default=None,
                   help="draw over N MCMC realisations of a Lenstool model (spread evenly over bayes.dat)")
    p.add_argument("--n", type=int, default=1000, help="draws per (source, lens model) (default 1000)")
    p.add_argument("--prior", default="uniform:8,11",
                   help="log M_HI prior: uniform:LO,HI | normal:MEAN,SD | mstar (Maddox+2015 from the source's M*)")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder for the chunk files")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--chunk", type=int, default=250, help="draws per chunk file (default 250)")
    p.add_argument("--resume", action="store_true", help="skip chunk files that exist and are valid")
    p.add_argument("--position", default="auto", choices=("auto", "images", "stored"),
                   help="source position: trace the source's images through each model (auto), or its stored RA/Dec")
    _grid_args(p)


def register(sub) -> None:
    """Add the ``simulate``, ``campaign``, ``summarize`` and ``catalog`` commands."""
    p = sub.add_parser("simulate", help="ray-trace an ensemble of HI disks for one source behind one lens model",
                       description="Draw HI-disk nuisance parameters (METHOD.md) and ray trace each draw; one "
                                   "netCDF SimulationSet file per chunk in --out.")
    p.add_argument("source", metavar="SOURCE", help="source TOML file or its stem (models/sources)")
    _ensemble_args(p)
    p.add_argument("--log-mstar", default=None, metavar="M[,ERR]",
                   help="apparent log10 M*_im [Msun] (and its error, dex), overriding the source file")
    p.add_argument("--mu-image", default=None, metavar="MU[,ERR]",
                   help="image-plane magnification of that image (and its error), overriding the source file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_simulate)

    c = sub.add_parser("campaign", help="many sources x many lens models on Dask",
                       description="Every source x every lens model (x realisations) as independent Dask tasks; "
                                   "each task writes its own chunk files.")
    c.add_argument("sources", nargs="+", metavar="SOURCE", help="source TOML files or stems (or folders of them)")
    _ensemble_args(c)
    c.add_argument("--scheduler", default=None,
                   help="Dask scheduler address (tcp://host:8786); 'sync' runs in this process; default a "
                        "LocalCluster with one single-threaded worker process per core")
    c.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: CPU cores)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run_campaign_cmd)

    s = sub.add_parser("summarize", help="table and figures of the ensembles in a folder",
                       description="mu_HI(M_HI) bands, p(S_HI), corr(mu_HI, M_HI), mean lensed image (FITS + PNG) "
                                   "and source-plane magnification map per (source, lens model).")
    s.add_argument("dir", metavar="DIR", help="folder with chunk files")
    s.add_argument("--out", default=None, type=output_dir(), help="folder for table and figures (default DIR/summary)")
    s.add_argument("--no-images", action="store_true", help="skip figures that need ray tracing (images, maps, mu(PA))")
    s.add_argument("--n-image", type=int, default=48, help="draws averaged in the mean image (default 48)")
    s.add_argument("--json", action="store_true", help="print the table as JSON")
    s.set_defaults(func=run_summarize)

    k = sub.add_parser("catalog", help="source catalogues")
    ksub = k.add_subparsers(dest="catalog_command", metavar="ACTION")
    ks = ksub.add_parser("select", help="select HI targets from HFF-DeepSpace catalogues (criteria (i)-(vii))",
                         description="Apply METHOD.md criteria (i)-(vii) to a Shipley+2018 catalogue (.cat with "
                                     ".zout and .fout beside it), merge multiple images, write Source files.")
    ks.add_argument("cat", metavar="CAT", help="photometric catalogue (.cat)")
    ks.add_argument("--cluster", required=True, help="cluster name (abell370, abell2744, abells1063, macs0416, ...)")
    ks.add_argument("--lens", required=True, help="lens model of the field")
    ks.add_argument("--z-lens", type=float, default=None, help="lens redshift (analytic specs, maps)")
    ks.add_argument("--out", required=True, type=output_dir(), help="folder for the selected Source TOML files")
    ks.add_argument("--zout", default=None, help="EAZY .zout (default: beside CAT)")
    ks.add_argument("--fout", default=None, help="FAST .fout (default: beside CAT)")
    ks.add_argument("--z-cluster", type=float, default=None, help="cluster redshift (default: the known value)")
    ks.add_argument("--mu-column", default=None, help="magnification column (default: auto mu_*/magnif*; "
                                                      "'model': from the lens model)")
    ks.add_argument("--images", default=None, help="literature multiple-image catalogue (Lenstool mul_*.cat)")
    ks.add_argument("--field-half-size", type=float, default=100.0,
                    help="half-size (arcsec) of the lens model's map when it has no footprint (default 100)")
    ks.add_argument("--flux-min", type=float, default=5.0, help="criterion (vii) threshold, Jy Hz (default 5)")
    ks.add_argument("--merge-kpc", type=float, default=50.0, help="source-plane matching radius, kpc (default 50)")
    ks.set_defaults(func=run_catalog_select)
    k.set_defaults(func=lambda args: (k.print_help(), 1)[1])


# ---------------------------------------------------------------------------------------------
def _config(args):
    from ..lens.tabulated import LensTabulation
    from ..raytrace import GridSettings
    from ..simulate import SimulationConfig

    tab = {"mode": "direct"} if args.direct else {}
    if args.table_pixel is not None:
        tab["pixel_arcsec"] = args.table_pixel
    kw = {}
    if args.pixel is not None:
        kw["pixel_arcsec"] = args.pixel
        kw["coarse_pixel_arcsec"] = max(1.0, args.pixel)
    if args.supersample is not None:
        kw["supersample"] = args.supersample
    if args.search_half_size is not None:
        kw["search_half_size_arcsec"] = args.search_half_size
    return SimulationConfig(n=args.n, prior=args.prior, chunk=args.chunk, seed=args.seed,
                            realisations=args.realisations, settings=GridSettings(**kw),
                            position=args.position, tabulation=LensTabulation(**tab))


def _pair(text, name):
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise InputError(f"{name} expects VALUE or VALUE,ERR, got {text!r}") from None
    if len(vals) not in (1, 2):
        raise InputError(f"{name} expects VALUE or VALUE,ERR, got {text!r}")
    return vals[0], (vals[1] if len(vals) == 2 else 0.0)


def _print_row(row: dict) -> None:
    print(f"{row['source']} x {row['lens_model']}: n = {row['n']}, prior {row['prior']}")
    print(f"  mu_HI      mean {row['mu_mean']:.3f}  median {row['mu_median']:.3f}  68% [{row['mu_lo68']:.3f}, "
          f"{row['mu_hi68']:.3f}]  95% [{row['mu_lo95']:.3f}, {row['mu_hi95']:.3f}]")
    print(f"  S_HI       median {row['flux_median_jyhz']:.4g} Jy Hz  68% [{row['flux_lo68_jyhz']:.4g}, "
          f"{row['flux_hi68_jyhz']:.4g}]  95% [{row['flux_lo95_jyhz']:.4g}, {row['flux_hi95_jyhz']:.4g}]")
    print(f"  corr(mu_HI, M_HI) = {row['corr_mu_mhi']:.3f}   corr(mu_HI, log M_HI) = {row['corr_mu_logmhi']:.3f}")


def run_simulate(args) -> int:
    """Execute ``hilens simulate``."""
    from ..simulate import open_ensemble, simulate_to_dir, summarize_simset
    from ..sources import load_source

    from ..lens.registry import expand_lens_specs

    args.lens = expand_lens_specs(args.lens)
    if len(args.lens) != 1:
        raise InputError(f"hilens simulate takes one --lens model, got {len(args.lens)} ({', '.join(args.lens)}); "
                         f"use hilens campaign for several")
    src = load_source(args.source)
    if args.log_mstar is not None or args.mu_image is not None:
        if args.log_mstar is None and src.log_mstar_image is None:
            raise InputError("--mu-image needs --log-mstar (the source file has no stellar mass)")
        m, me = _pair(args.log_mstar, "--log-mstar") if args.log_mstar is not None else (
            src.log_mstar_image, src.log_mstar_image_err or 0.0)
        mu, mue = _pair(args.mu_image, "--mu-image") if args.mu_image is not None else (
            src.mu_image or 1.0, src.mu_image_err or 0.0)
        src = src.with_stellar_mass(m, me, mu, mue)
    cfg = _config(args)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        from ..simulate import chunk_plan

        bar = tqdm(total=len(chunk_plan(cfg.n, cfg.chunk, [0] * (cfg.realisations or 0) or None)), unit="chunk",
                   desc=src.name)
    try:
        res = simulate_to_dir(src, args.lens[0], cfg, args.out, z_lens=args.z_lens, resume=args.resume,
                              progress=(lambda k: bar.update(1)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    t = res.timings
    print(f"{len(res.computed)} chunk(s) computed, {len(res.skipped)} skipped (already done) in {args.out}")
    if t.get("n_draws"):
        print(f"  {t.get('n_grids', 0)} grid(s) in {t.get('grid_s', 0.0):.1f} s, {t['n_draws']} draws in "
              f"{t.get('mu_s', 0.0):.1f} s")
    _print_row(summarize_simset(open_ensemble(res.paths)))
    return 0


def _expand_sources(items) -> list:
    out = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            out.extend(sorted(p.glob("*.toml")))
        else:
            out.append(it)
    return out


def run_campaign_cmd(args) -> int:
    """Execute ``hilens campaign``."""
    from ..simulate import run_campaign
    from ..lens.registry import expand_lens_specs

    args.lens = expand_lens_specs(args.lens)
    cfg = _config(args)
    rep = run_campaign(_expand_sources(args.sources), args.lens, cfg, args.out, z_lens=args.z_lens,
                       scheduler=args.scheduler, n_workers=args.workers, resume=args.resume,
                       progress=not args.no_progress)
    print(rep.summary())
    return 1 if rep.n_failed else 0


def run_summarize(args) -> int:
    """Execute ``hilens summarize``."""
    import matplotlib.pyplot as plt

    from .. import plots_sim
    from ..simulate import (find_chunks, flux_distribution, mu_mhi_bands, open_ensemble, summarize_simset)

    groups = find_chunks(args.dir)
    if not groups:
        raise InputError(f"no chunk files (<source>__<lens>__cNNNN.nc) in {args.dir}")
    out = Path(args.out) if args.out else Path(args.dir) / "summary"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for (src_name, tag), paths in groups.items():
        ds = open_ensemble(paths)
        row = summarize_simset(ds)
        row["files"] = len(paths)
        rows.append(row)
        stem = f"{src_name}__{tag}"
        title = f"{src_name} x {ds.attrs['lens_model']}"
        fig = plots_sim.plot_mu_mhi(mu_mhi_bands(ds), title=title)
        fig.savefig(out / f"{stem}_mu_mhi.png", dpi=120)
        plt.close(fig)
        fig = plots_sim.plot_flux_cdf(flux_distribution(ds), title=title)
        fig.savefig(out / f"{stem}_flux_cdf.png", dpi=120)
        plt.close(fig)
        if not args.no_images:
            _image_products(ds, out, stem, title, args.n_image)
    import csv

    keys = [k for k in rows[0] if k != "mhi_relation"]
    with open(out / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            _print_row(r)
        print(f"M*-M_HI relation: {rows[0]['mhi_relation']}")
        print(f"table and figures in {out}")
    return 0


def _image_products(ds, out: Path, stem: str, title: str, n_image: int) -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    from .. import plots_sim
    from ..raytrace import GridSettings
    from ..simulate import (load_lens_cached, mean_lensed_image, mu_versus_pa, source_plane_products,
                            write_mean_image)
    from ..sources import source_from_json

    spec = str(ds.attrs["lens_spec"])
    real = int(ds.attrs.get("realisation", -1))
    z_lens = None if spec.split("#")[0].endswith(".par") else float(ds.attrs["z_lens"])
    lens = load_lens_cached(spec, z_lens, real if real >= 0 else None)
    settings = GridSettings(**{k: (tuple(v) if isinstance(v, list) else v)
                               for k, v in json.loads(ds.attrs["grid_settings"]).items()})
    mean = mean_lensed_image(ds, lens, n_max=n_image, settings=settings)
    write_mean_image(out / f"{stem}_mean_image.fits", mean["image"], mean["wcs"], ds, mean["draws"].sizes["draw"])
    z = float(ds.attrs["z_source"])
    fig = plots_sim.plot_mean_image_field(mean, lens, z, title=f"{title}: mean lensed HI")
    fig.savefig(out / f"{stem}_mean_image.png", dpi=120)
    plt.close(fig)
    prod = source_plane_products(ds, mean["grid"], n_max=n_image)
    fig = plots_sim.plot_source_plane_map(prod, title=f"{title}: source plane")
    fig.savefig(out / f"{stem}_source_map.png", dpi=120)
    plt.close(fig)
    src = source_from_json(ds.attrs["source_json"])
    if src.pa_deg is not None:
        log_m = float(np.median(ds["log_mhi"].values))
        res = mu_versus_pa(src, lens, log_m, settings=settings)
        marks = {"adopted PA (East of North)": src.pa_deg}
        pub = src.extra.get("orientation", {}).get("pa_published_deg")
        if pub is not None:
            marks["published value read as East of North"] = float(pub)
        fig = plots_sim.plot_mu_vs_pa(res, marks, title=f"{title}: mu_HI(PA) at log M_HI = {log_m:.2f}")
        fig.savefig(out / f"{stem}_mu_pa.png", dpi=120)
        plt.close(fig)


def run_catalog_select(args) -> int:
    """Execute ``hilens catalog select``."""
    from ..catalog import SelectionCriteria, format_counts, read_hffds, select_sources, write_selected
    from ..lens.registry import load_lens

    kw = {"field_half_size_arcsec": args.field_half_size, "flux_min_jyhz": args.flux_min,
          "merge_kpc": args.merge_kpc, "mu_column": args.mu_column}
    crit = (SelectionCriteria(z_cluster=args.z_cluster, **kw) if args.z_cluster is not None
            else SelectionCriteria.for_cluster(args.cluster, **kw))
    cat = read_hffds(args.cat, args.zout, args.fout)
    lens = load_lens(args.lens, args.z_lens)
    res = select_sources(cat, lens, crit, cluster=args.cluster, lens_spec=args.lens, image_catalogue=args.images)
    paths = write_selected(res, args.out)
    print(res.report())
    print()
    print(format_counts([res]))
    print(f"{len(paths)} source file(s) written to {args.out}", file=sys.stderr)
    return 0
