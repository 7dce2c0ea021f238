"""``hilens lens``: list the lens catalogue; inspect, check (multiple images), export and plot lens models.

Examples::

    hilens lens list                                   # every descriptor of models/lenses, with its figures
    hilens lens list --cluster abells1063 --json
    hilens lens info ../shared/data/hff_lenstool/abell370/cats_v4/best.par
    hilens lens info best.par#17                       # MCMC realisation 17 (0-based row of bayes.dat)
    hilens lens check-images best.par mul_a370_specMosaic.cat --z-from chires.dat --json
    hilens lens check-images @abells1063                # every model of the cluster on one common image set
    hilens lens check-images abell370-williams-v4 --images abell370-cats-v4 --json
    hilens lens export abell2744/cats/best.par --pixel 0.2 --size 300 --out maps/ \
        --cluster abell2744 --team cats --version v4 --z-magnif 1,2,4,9
    hilens lens export abell370/cats_v4/best.par --z-source 2 --pixel 0.2 --size 300 --out maps/
    hilens lens plot abell370/cats_v4/best.par --z 0.725 --catalogue mul_a370_specMosaic.cat --out a370.png

``export`` writes any model (Lenstool ``best.par`` or ``best.par#K``, an analytic spec, an HFF
map pair) as HFF-convention FITS maps (:func:`hilens_infer.lens.deflection_map.export_lens_maps`); ``plot``
draws critical curves and caustics with observed and predicted multiple images
(:func:`hilens_infer.plots.lens.lens_figure`).

``list`` prints the lens catalogue (:func:`hilens_infer.lens.registry.catalogue_rows`): one descriptor per model in
``models/lenses`` (:mod:`hilens_infer.lens.registry`) with its cluster, team, method, version, z_lens,
whether its data files are present under the shared data directory, its image catalogue, its MCMC
realisations and its validation figures. Every ``MODEL`` argument also takes such a name
(``abell370-cats-v4``, ``abell370-cats-v4#1``).

``check-images`` prints per system ``id``, ``z``, ``n_images``, ``rms_source_arcsec`` (rms distance
of the images' sources to their barycentre) and ``rms_image_arcsec`` (rms distance between the
observed images and the predicted images of that barycentre), as Lenstool's ``chires.dat``
(``rmss``, ``rmsi``; see :mod:`hilens_infer.lens.lenstool`). The model's own cosmology is used,
to compare with Lenstool. Given ``@CLUSTER``, a model that is not a Lenstool model, ``--images`` or no
catalogue, it scores the model(s) on one common image set instead (:mod:`hilens_infer.images.scoring`,
:func:`run_score_images`): one table per cluster with n systems/images, images outside the footprint,
source- and image-plane rms, images not reproduced, chi2_pos at a stated sigma and the image-based weights.

Wiring: the main CLI calls :func:`register` with its ``add_subparsers()`` object; each
sub-command stores its function in ``args.func`` (exit code 0).
"""
from __future__ import annotations

from ._paths import output_dir, output_file

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

from ..errors import InputError


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lens list``, ``info``, ``check-images``, ``export`` and ``plot`` to an argparse ``subparsers`` object.

    Returns the group parser.
    """
    p = subparsers.add_parser("lens", help="inspect, check, export and plot lens models",
                              description="Inspect Lenstool lens models (best.par, best.par#K for realisation K), "
                                          "check them on multiple images, export any lens model as HFF-format "
                                          "maps and plot its critical curves.")
    sub = p.add_subparsers(dest="lens_command", metavar="SUBCOMMAND")

    pl = sub.add_parser("list", help="the lens catalogue: every team's model (models/lenses), with its figures",
                        description="List the lens descriptors of models/lenses: name (usable wherever a lens "
                                    "model is accepted; @CLUSTER for all of a cluster), cluster, team, method, "
                                    "version, z_lens, whether the data files are present under the shared data "
                                    "directory (HILENS_SHARED_DATA, else ../shared/data), the image catalogue, "
                                    "the MCMC realisations and the validation figures.")
    pl.add_argument("--cluster", default=None, help="only the models of this cluster (e.g. abells1063)")
    pl.add_argument("--json", action="store_true", help="print a JSON list of records")
    pl.set_defaults(func=run_list)

    pi = sub.add_parser("info", help="cluster, reference point, potentials, cosmology, realisations",
                        description="Describe a Lenstool model: reference point, potentials by kind and lens "
                                    "plane, cosmology, optimised system redshifts, MCMC realisations available.")
    pi.add_argument("model", metavar="MODEL", help="Lenstool best.par, or best.par#K for MCMC realisation K, or a "
                                                   "Lenstool lens-catalogue name (NAME or NAME#K)")
    pi.add_argument("--json", action="store_true", help="print the description as JSON")
    pi.set_defaults(func=run_info)

    pc = sub.add_parser("check-images", help="source- and image-plane rms of each multiple-image system; "
                                             "every model of a cluster on one common image set",
                        description="Map each observed image to the source plane, take the barycentre of each "
                                    "system, solve for the images of that barycentre, and report the rms in "
                                    "both planes. A Lenstool MODEL with a CATALOGUE reproduces Lenstool's "
                                    "chires.dat (rmss/rmsi) and Chi2pos. @CLUSTER (every lens descriptor of the "
                                    "cluster), a deflection-map or analytic MODEL, --images, or no CATALOGUE "
                                    "scores the model(s) on one common image set (the spectroscopic systems of "
                                    "a named catalogue, inside every model's footprint; hilens_infer.images."
                                    "scoring): one table with n systems/images, source- and image-plane rms, "
                                    "images not reproduced, chi2_pos and the image-based team weights.")
    pc.add_argument("model", metavar="MODEL", help="Lenstool best.par[#K], a lens-catalogue name (NAME or NAME#K), "
                                                   "X.fits,Y.fits (with --z-lens), an analytic spec, or @CLUSTER")
    pc.add_argument("catalogue", metavar="CATALOGUE", nargs="?", default=None,
                    help="multiple-image catalogue (id RA Dec a b theta z mag); optional: default the common "
                         "image set of the model's cluster")
    pc.add_argument("--images", metavar="CAT", default=None,
                    help="common image set: a lens-descriptor name (its image catalogue, e.g. "
                         "abells1063-caminha2016) or a catalogue file; default per cluster: its common image set "
                         "(hilens_infer.images.DEFAULT_IMAGE_SETS: the Caminha 2016 set for S1063, the CATS "
                         "constraint catalogues for A2744 and A370)")
    pc.add_argument("--z-from", metavar="CHIRES", default=None,
                    help="take system redshifts from Lenstool's chires.dat (includes optimised ones; Lenstool mode)")
    pc.add_argument("--barycentre", choices=("magnification", "mean"), default="magnification",
                    help="source-plane barycentre: |mu|-weighted (2017 CATS Lenstool builds, default) or plain mean")
    pc.add_argument("--sigma-pos", metavar="ARCSEC|catalogue", default=None,
                    help="positional error of chi2_pos (Lenstool's Chi2pos): ARCSEC for every image, or "
                         "'catalogue' for sqrt(a b) of each image (forme -10); default: the image block "
                         "(forme, sigposArcsec) of --setup, of the model, else of bestopt.par beside it; "
                         "scoring a common set: ARCSEC, default 0.5")
    pc.add_argument("--setup", metavar="PAR", default=None,
                    help="Lenstool .par whose image block sets the positional errors (the optimisation set-up)")
    pc.add_argument("--match-radius", type=float, default=None, metavar="ARCSEC",
                    help="common set: an observed image is reproduced when a predicted image lies within this "
                         "distance (default 3)")
    pc.add_argument("--pixel", type=float, default=0.25, metavar="ARCSEC",
                    help="common set: lattice step of the image search (default 0.25)")
    pc.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="common set: distances of each model's own cosmology (a Lenstool file's, else flat "
                         "LCDM Om=0.3, H0=70 as the HFF map teams; default) or Planck 2015 for all")
    pc.add_argument("--z-lens", type=float, default=None, metavar="Z", help="lens redshift (HFF map pairs)")
    pc.add_argument("--json", action="store_true", help="print the result as JSON")
    pc.set_defaults(func=run_check_images)

    pe = sub.add_parser(
        "export", help="write a lens model as HFF-format FITS maps (deflection, kappa, gamma, magnification)",
        description="Evaluate a lens model on a North-up TAN grid and write HFF-convention FITS maps: "
                    "x/y-arcsec-deflect (deflection along the pixel axes, +x West, +y North, arcsec, "
                    "D_LS/D_S = 1, source = image - deflection), kappa, gamma, gamma1, gamma2 (D_LS/D_S = 1) "
                    "and zNN-magnif (signed magnification for sources at z = NN). A model with several "
                    "lens planes (e.g. Abell 370 CATS v4) has no single D_LS/D_S = 1 map: it needs "
                    "--z-source Z, and the deflection written is then the effective deflection "
                    "(theta - beta(Z)) / (D_LS/D_S)(z_main, Z), rescaled to D_LS/D_S = 1 of the main "
                    "plane, exact for sources at Z only (recorded in the FITS headers: MULTIPL, ZSEFF, "
                    "ZMAIN, EFFMAIN); its magnification maps come from the full multi-plane Jacobian "
                    "at each --z-magnif redshift.")
    pe.add_argument("model", metavar="MODEL",
                    help="Lenstool best.par or best.par#K, an analytic spec (sis:theta_e=30,ra=..,dec=..,z=..) "
                         "or an HFF map pair X.fits,Y.fits (with --z-lens)")
    pe.add_argument("--pixel", type=float, required=True, metavar="ARCSEC", help="pixel size, arcsec")
    pe.add_argument("--size", required=True, metavar="ARCSEC[,ARCSEC]",
                    help="field size, arcsec (square, or 'x,y'); pixels = round(size / pixel)")
    pe.add_argument("--out", required=True, metavar="DIR", type=output_dir(), help="output directory (created if needed)")
    pe.add_argument("--centre", "--center", default=None, metavar="RA,DEC",
                    help="grid centre (RA, Dec in deg; default: the model's reference point)")
    pe.add_argument("--z-magnif", default="1,2,4,9", metavar="Z[,Z...]",
                    help="source redshifts of the magnification maps (default 1,2,4,9 as the HFF release; "
                         "'none' for none)")
    pe.add_argument("--z-source", type=float, default=None, metavar="Z",
                    help="multi-plane models only (required there): source redshift of the effective deflection")
    pe.add_argument("--z-lens", type=float, default=None, metavar="Z",
                    help="lens redshift (required for HFF maps; checked against Lenstool models)")
    pe.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="cosmology of D_LS/D_S for the magnification maps and multi-plane distance ratios: "
                         "the model's own (Lenstool's cosmologie block; default) or Planck 2015 (also the "
                         "fallback for models without one)")
    pe.add_argument("--cluster", default=None, help="HFF file names: cluster (with --team and --version)")
    pe.add_argument("--team", default=None, help="HFF file names: team")
    pe.add_argument("--version", dest="model_version", default=None, help="HFF file names: model version")
    pe.add_argument("--prefix", default=None,
                    help="file names <prefix>_<product>.fits (default: from the model name) when no "
                         "--cluster/--team/--version")
    pe.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                    help="on-disk data type (default float32, as the HFF release)")
    pe.add_argument("--pixels-deflect", action="store_true", help="also write x-/y-pixels-deflect")
    pe.add_argument("--overwrite", action="store_true", help="replace existing files")
    pe.add_argument("--json", action="store_true", help="print what was written as JSON")
    pe.set_defaults(func=run_export)

    pp = sub.add_parser(
        "plot", help="critical curves, caustics and multiple images at a source redshift (PNG/PDF)",
        description="Draw the critical curves (image plane) and caustics (source plane) of a lens model for "
                    "sources at --z over the HST field (default: the model's champ block, else +-80 "
                    "arcsec), with the catalogue's images of the systems at about that redshift "
                    "(|z - z_sys| < 0.05, or all with --all-systems; circles) and the model's predicted "
                    "images of each such system's source-plane barycentre (crosses).")
    pp.add_argument("model", metavar="MODEL", help="Lenstool best.par or best.par#K, analytic spec, or X.fits,Y.fits")
    pp.add_argument("--z", type=float, required=True, help="source redshift of the critical curves")
    pp.add_argument("--out", required=True, metavar="FILE", type=output_file(), help="output figure (.png, .pdf, ...)")
    pp.add_argument("--catalogue", "--catalog", default=None, metavar="CAT",
                    help="multiple-image catalogue (id RA Dec a b theta z mag)")
    pp.add_argument("--region", default=None, metavar="XMIN,XMAX,YMIN,YMAX",
                    help="field in arcsec offsets (x East, y North) of the model frame; write it with '=' "
                         "when it starts with a minus sign: --region=-60,65,-50,80")
    pp.add_argument("--pixel", type=float, default=0.5, metavar="ARCSEC",
                    help="grid step of the critical-curve and image search, arcsec (default 0.5)")
    pp.add_argument("--all-systems", action="store_true", help="mark every system, whatever its redshift")
    pp.add_argument("--z-lens", type=float, default=None, metavar="Z", help="lens redshift (HFF maps)")
    pp.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="cosmology of the ray tracing: the model's own (default) or Planck 2015")
    pp.add_argument("--dpi", type=int, default=130, help="resolution of raster output")
    pp.set_defaults(func=run_plot)

    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])
    return p


# =============================================================================================
# shared helpers
# =============================================================================================
def _floats(text: str, what: str, n: int | None = None) -> list:
    try:
        vals = [float(t) for t in str(text).replace(" ", "").split(",") if t != ""]
    except ValueError:
        raise InputError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected finite numbers, got {text!r}")
    return vals


def _cosmology(choice: str, model):
    """``--cosmology``: ``"model"``: the model's own (Lenstool's ``cosmologie`` block), else Planck 2015;
    ``"planck15"``: Planck 2015 (METHOD.md)."""
    from ..cosmology import Cosmology
    from ..lens.base import model_cosmology

    if choice == "planck15":
        return Cosmology.planck15()
    if choice != "model":
        raise InputError(f"cosmology must be 'model' or 'planck15', got {choice!r}")
    return model_cosmology(model, fallback=Cosmology.planck15())


# =============================================================================================
# export
# =============================================================================================
def run_export(args) -> int:
    """``hilens lens export MODEL --pixel P --size S --out DIR``."""
    from ..lens.deflection_map import export_lens_maps
    from ..lens.registry import load_lens

    model = load_lens(args.model, args.z_lens)
    size = _floats(args.size, "--size")
    if len(size) not in (1, 2):
        raise InputError(f"--size: expected one or two numbers (arcsec), got {args.size!r}")
    centre = _floats(args.centre, "--centre", 2) if args.centre else None
    zm = [] if str(args.z_magnif).strip().lower() in ("", "none") else _floats(args.z_magnif, "--z-magnif")
    cosmo = _cosmology(args.cosmology, model)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        res = export_lens_maps(model, args.out, args.pixel, size[0] if len(size) == 1 else tuple(size), centre=centre,
                               z_magnif=zm, z_source=args.z_source, cosmology=cosmo, prefix=args.prefix,
                               cluster=args.cluster, team=args.team, version=args.model_version, dtype=args.dtype,
                               pixels_deflect=args.pixels_deflect, overwrite=args.overwrite, source=args.model)
    for w in caught:
        print(f"note: {w.message}", file=sys.stderr)
    if args.json:
        json.dump({k: ({p: str(f) for p, f in v.items()} if k == "files" else v) for k, v in res.items()},
                  sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    what = (f"effective deflection for z_s = {res['z_source']:g} (multi-plane model)" if res["multiplane"]
            else "deflection (D_LS/D_S = 1)")
    print(f"# {model.name}: {res['nx']} x {res['ny']} pixels of {res['pixel_arcsec']:g} arcsec, {what}, "
          f"cosmology {res['cosmology']}")
    for prod, f in res["files"].items():
        print(f"{prod:20s} {f}")
    return 0


# =============================================================================================
# figures
# =============================================================================================
def run_plot(args) -> int:
    """``hilens lens plot MODEL --z Z --out FILE``."""
    import matplotlib.pyplot as plt

    from ..lens.registry import load_lens

    model = load_lens(args.model, args.z_lens)
    region = _floats(args.region, "--region", 4) if args.region else None
    from ..plots.lens import lens_figure

    cosmo = _cosmology(args.cosmology, model)
    fig, info = lens_figure(model, args.z, catalogue=args.catalogue, region=region, pixel_arcsec=args.pixel,
                            all_systems=args.all_systems, cosmology=cosmo)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=args.dpi)
    plt.close(fig)
    r = info["region"]
    print(f"# {model.name}: z_s = {args.z:g}, region x [{r[0]:g}, {r[1]:g}], y [{r[2]:g}, {r[3]:g}] arcsec, "
          f"{len(info['critical_curves'])} critical-curve segment(s), cosmology {info['cosmology']}")
    for s in info["systems"]:
        print(f"system {s['id']:>6} z = {s['z']:.4f}: {len(s['observed'])} observed, {len(s['predicted'])} "
              f"predicted image(s)")
    for i, why in info["skipped"]:
        print(f"# skipped {i}: {why}")
    print(f"wrote {out}")
    return 0


def _figures(validation: dict) -> str:
    return ", ".join(f"{k} {v:g}" if isinstance(v, (int, float)) else f"{k} {v}"
                     for k, v in validation.items() if k not in ("source", "note")) or "-"


def run_list(args) -> int:
    """``hilens lens list [--cluster C] [--json]``."""
    from ..lens.registry import catalogue_rows
    from ..paths import shared_data_dir

    rows = catalogue_rows(args.cluster)
    if args.json:
        json.dump(rows, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    cols = [("name", lambda r: r["name"]), ("cluster", lambda r: r["cluster"] or "-"),
            ("team", lambda r: r["team"] or "-"), ("method", lambda r: r["method"] or "-"),
            ("version", lambda r: r["version"] or "-"), ("z_lens", lambda r: f"{r['z_lens']:g}"),
            ("files", lambda r: "yes" if r["files_present"] else "NO: " + ",".join(r["missing_files"])),
            ("images", lambda r: Path(r["images"]).name if r["images"] else "-"),
            ("realisations", lambda r: "-" if r["n_realisations"] is None else str(r["n_realisations"])),
            ("validation", lambda r: _figures(r["validation"]))]
    table = [[f(r) for _, f in cols] for r in rows]
    widths = [max([len(h)] + [len(t[i]) for t in table]) for i, (h, _) in enumerate(cols)]
    print(f"# lens catalogue: {len(rows)} model(s); data files under {shared_data_dir()} (HILENS_SHARED_DATA)")
    print("  ".join(h.ljust(w) for (h, _), w in zip(cols, widths)).rstrip())
    for t in table:
        print("  ".join(v.ljust(w) for v, w in zip(t, widths)).rstrip())
    return 0


def _lenstool_model(spec: str):
    """``best.par[#K]``, or a lens-catalogue name (``NAME[#K]``) of a Lenstool model."""
    from ..lens.lenstool import LenstoolModel, load_lens_model
    from ..lens.registry import load_lens

    if str(spec).split("#", 1)[0].strip().endswith(".par"):
        return load_lens_model(spec)
    if ".fits" in str(spec).lower() or "," in str(spec):
        raise InputError(f"{spec!r} looks like an HFF deflection-map pair, not a Lenstool model: this command "
                         f"reads Lenstool models (best.par[#K] or a Lenstool lens-catalogue name; "
                         f"'hilens lens list' shows them)")
    model = load_lens(spec)
    if not isinstance(model, LenstoolModel):
        raise InputError(f"{spec!r} is a {type(model).__name__}, not a Lenstool model (this command reads Lenstool "
                         f"models: best.par[#K] or a Lenstool lens-catalogue name)")
    return model


def run_info(args) -> int:
    """``hilens lens info MODEL``."""
    from ..lens.registry import lens_descriptor_record

    model = _lenstool_model(args.model)
    d = model.describe()
    d["realisation"] = model.metadata.get("realisation")
    d["lens_descriptor"] = lens_descriptor_record(model)
    if args.json:
        json.dump(d, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
        return 0
    c = d["cosmology"]
    lines = [
        f"model            {d['name']}  ({d['path']})",
        f"reference        RA {d['reference_ra_deg']:.6f} deg, Dec {d['reference_dec_deg']:.6f} deg",
        f"z_lens           {d['z_lens']:g}",
        f"potentials       {d['n_potentials']}: " + ", ".join(f"{n} x profil {k}" for k, n in d["profiles"].items()),
        "lens planes      " + ", ".join(f"z = {pl['z']:g} ({pl['n_potentials']})" for pl in d["planes"]),
        f"cosmology        H0 = {c['H0']:g}, Om = {c['Om0']:g}, OL = {c['Ode0']:g} ({c.get('source', '')})",
    ]
    rec = d["lens_descriptor"]
    if rec:
        lines.insert(1, f"catalogue        {rec['cluster']}, team {rec['team']}, {rec['method']}, version "
                        f"{rec['version']}: {rec['reference']}")
    if d["system_redshifts"]:
        lines.append("system redshifts " + ", ".join(f"{k.rstrip('.')}: {v:.4f}" for k, v in d["system_redshifts"].items()))
    r = d["realisations"]
    lines.append(f"realisations     {r['n']}" + (f" in {r['file']}" if r.get("file") else "")
                 + (f"  ({r['note']})" if r.get("note") else ""))
    if d["realisation"]:
        lines.append(f"this model       realisation {d['realisation']}")
    for w in d["warnings"]:
        lines.append(f"warning          {w}")
    print("\n".join(lines))
    return 0


def run_check_images(args) -> int:
    """``hilens lens check-images MODEL CATALOGUE`` (Lenstool's chires.dat), or the common-set score
    (:func:`run_score_images`) for @CLUSTER, a non-Lenstool model, --images or no CATALOGUE."""
    from ..lens.lenstool import (LenstoolModel, check_images, load_lens_model, read_chires, read_image_catalogue,
                                 redshifts_from_chires)
    from ..lens.registry import load_lens

    spec = str(args.model).strip()
    if spec.startswith("@") or args.images is not None or args.catalogue is None:
        return run_score_images(args)
    model = (load_lens_model(spec) if spec.split("#", 1)[0].strip().endswith(".par")
             else load_lens(spec, args.z_lens))
    if not isinstance(model, LenstoolModel):
        return run_score_images(args, [model])
    cat = read_image_catalogue(args.catalogue)
    zs = None
    if args.z_from:
        zs = redshifts_from_chires(read_chires(args.z_from), cat, model)
    sigma, sigma_from = _sigma_pos_source(args, model)
    res = check_images(model, cat, redshifts=zs, barycentre=args.barycentre, sigma_pos=sigma)
    rows = [{"id": s.id, "z": s.z, "n_images": s.n_images, "rms_source_arcsec": s.rms_source_arcsec,
             "rms_image_arcsec": s.rms_image_arcsec, "n_found": s.n_found, "chi2_pos": s.chi2_pos,
             "chi2_pos_not_reached": [i for i, f in zip(s.image_ids, s.found_lenstool) if not f]}
            for s in res.systems]
    if args.json:
        json.dump({"model": res.model, "catalogue": res.catalogue, "barycentre": res.barycentre,
                   "cosmology": res.cosmology, "chi2_pos": res.chi2_pos, "sigma_pos": res.sigma_pos,
                   "sigma_pos_from": sigma_from, "systems": rows,
                   **({"chi2_pos_note": _NO_SIGMA} if res.chi2_pos is None else {}),
                   "skipped": [{"id": i, "reason": why} for i, why in res.skipped]}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"# model {res.model}, catalogue {res.catalogue}, barycentre {res.barycentre}, cosmology {res.cosmology}")
    print(f"{'id':>8} {'z':>8} {'n_images':>8} {'rms_source_arcsec':>18} {'rms_image_arcsec':>17} {'chi2_pos':>9}")
    for r in rows:
        note = "" if r["n_found"] == r["n_images"] else f"  ({r['n_images'] - r['n_found']} image(s) not found)"
        c2 = "n/a" if r["chi2_pos"] is None else f"{r['chi2_pos']:.2f}"
        if r["chi2_pos_not_reached"]:
            note += f"  (chi2_pos: {', '.join(r['chi2_pos_not_reached'])} not reached, counted 0)"
        print(f"{r['id']:>8} {r['z']:8.4f} {r['n_images']:8d} {r['rms_source_arcsec']:18.3f} "
              f"{r['rms_image_arcsec']:17.3f} {c2:>9}{note}")
    if res.chi2_pos is None:
        print(f"# chi2_pos: n/a ({_NO_SIGMA})")
    else:
        print(f"# chi2_pos {res.chi2_pos:.2f} (sigma: {res.sigma_pos}; from {sigma_from})")
    for i, why in res.skipped:
        print(f"# skipped {i}: {why}")
    return 0


def run_score_images(args, models=None) -> int:
    """``hilens lens check-images @CLUSTER [--images CAT]``: every model on one common image set, one table."""
    from ..images import DEFAULT_MATCH_RADIUS_ARCSEC, DEFAULT_SIGMA_POS_ARCSEC, common_image_set, score_models
    from ..lens.registry import expand_lens_specs, lens_descriptor_record, load_lens

    for flag, val in (("--z-from", args.z_from), ("--setup", args.setup)):
        if val is not None:
            raise InputError(f"{flag} is for one Lenstool model on its own catalogue (chires.dat); scoring on a "
                             f"common image set uses the catalogue's spectroscopic redshifts and --sigma-pos ARCSEC")
    sigma = DEFAULT_SIGMA_POS_ARCSEC
    if args.sigma_pos is not None:
        try:
            sigma = float(args.sigma_pos)
        except ValueError:
            raise InputError(f"--sigma-pos {args.sigma_pos!r}: scoring a common image set takes one positional "
                             f"error in arcsec (per-image 'catalogue' errors belong to one team's catalogue)") from None
    radius = DEFAULT_MATCH_RADIUS_ARCSEC if args.match_radius is None else args.match_radius
    spec = str(args.model).strip()
    cluster = spec[1:].strip() if spec.startswith("@") else None
    if models is None:
        models = [load_lens(s, None if len(expand_lens_specs([spec])) > 1 else args.z_lens)
                  for s in expand_lens_specs([spec])]
    if cluster is None:
        cluster = next((r.get("cluster") for r in (lens_descriptor_record(m) or {} for m in models)
                        if r.get("cluster")), None)
    if args.images is not None and args.catalogue is not None:
        raise InputError(f"give the image set once: CATALOGUE {args.catalogue} or --images {args.images}")
    images = args.images if args.images is not None else args.catalogue
    iset = common_image_set(cluster, images) if images is not None or cluster is not None else None
    if iset is None:
        raise InputError(f"{spec}: the model names no cluster (not a lens-catalogue model): give CATALOGUE or "
                         f"--images CAT")
    tab = score_models(models, iset, cluster=cluster, sigma_pos_arcsec=sigma, match_radius_arcsec=radius,
                       barycentre=args.barycentre, pixel_arcsec=args.pixel, cosmology=args.cosmology)
    if args.json:
        json.dump(tab.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(tab.table())
    return 0


#: why chi2_pos is null: said in the table and in the JSON
_NO_SIGMA = ("the model's positional errors are unknown: no --sigma-pos, and no 'sigposArcsec' (or 'forme -10') "
             "in the image block of --setup, of the model's .par or of a bestopt.par beside it; give --sigma-pos "
             "ARCSEC|catalogue or --setup PAR")


def _sigma_pos_source(args, model):
    """(positional error for chi2_pos, where it came from): --sigma-pos, else the image block of
    --setup, of the model's own .par, else of ``bestopt.par`` beside it; (None, None) if none has one."""
    from ..lens.lenstool.par import image_position_errors, read_par

    if args.sigma_pos is not None:
        return args.sigma_pos, "--sigma-pos"
    cands = []
    if args.setup:
        if not Path(args.setup).is_file():
            raise InputError(f"--setup {args.setup}: not a file")
        cands.append(Path(args.setup))
    mpath = getattr(model, "path", None)
    if mpath:
        cands.append(Path(mpath))
        cands.append(Path(mpath).with_name("bestopt.par"))
    for c in cands:
        if c.is_file():
            v = image_position_errors(read_par(str(c)))
            if v is not None:
                return v, str(c)
    return None, None


def main(argv=None) -> int:
    """Run ``hilens lens ...`` alone (for tests): ``main(["info", "best.par"])``."""
    parser = argparse.ArgumentParser(prog="hilens")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["lens"] + list(argv or []))
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
