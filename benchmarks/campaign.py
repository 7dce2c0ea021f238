"""Benchmark: ray-traced HI draws per second per core, grid-building time per (source, lens model), and the
projected wall time of a campaign of 400 sources x 1000 draws x 5 lens models on this machine.

Run:  .venv/bin/python benchmarks/campaign.py [--n 1000] [--typical 5] [--repeat 3] [--cores N] [--no-lenstool]

What is measured (one process, JAX/XLA limited to one thread, as in a campaign's workers). Times are
CPU seconds of this process (``time.process_time``): with one compute thread that is what a
dedicated core needs, and it does not depend on how busy a shared machine is (wall seconds are
printed too).

* the Great Arc (models/sources/a370-great-arc.toml, fixed orientation) behind the CATS v4 Abell 370
  Lenstool model (shared data), default ray-tracer accuracy (``GridSettings()``), log M_HI ~ U(8, 11),
  ``--n`` draws in chunks of 250: grid-building seconds, evaluation seconds, draws/s;
* ``--typical`` catalogue-like sources (random positions 20-80" from the cluster centre, z = 0.8-2,
  free orientation; seeded): the Great Arc is the most magnified target (long arc, mu ~ 10-60), so
  it bounds the cost from above, and a catalogue of ~100 sources per cluster is mostly made of
  these mildly magnified ones.

Lens models: the Lenstool model itself (300 dPIE in two planes, ~3.8 us per ray per core: timed once,
``--no-lenstool`` skips it) and its main plane exported as HFF-style deflection maps (the format in which
the HFF teams publish their models, so what a 5-team campaign reads). Deflection-map ensembles are run
``--repeat`` times from scratch (grid, search-lattice and deflection caches cleared) and the median is
reported: single runs on this shared 2-core VM scatter by up to 2x (memory first-touch, neighbours).
The script re-executes itself with the campaign workers' malloc settings
(``hilens_infer.simulate.campaign.WORKER_MALLOC_ENV``: freed memory is reused instead of being faulted in again;
``--default-malloc`` keeps the process's own).

Projection: wall = n_sources x n_models x (seconds per (source, model) ensemble) / cores, for the
Great Arc cost (upper bound) and the typical-source cost; the target is 30 minutes. Lens-model
loading (once per worker) and the Dask start-up (a few seconds) are not included.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

# one compute thread, as in a campaign's LocalCluster workers (set before JAX is imported)
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HILENS_GRID_THREADS", "1")
# every ensemble from scratch, as a campaign's first run: no grids read back from the disk store
os.environ.setdefault("HILENS_GRID_CACHE", "0")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hilens_infer.raytrace import GridSettings, warm_up, warm_up_tracer  # noqa: E402
from hilens_infer.simulate import SimulationConfig, chunk_plan, load_lens_cached, simulate_chunk  # noqa: E402
from hilens_infer.paths import shared_data_dir  # noqa: E402
from hilens_infer.sources import Source, load_source  # noqa: E402
from hilens_infer.jaxcache import enable as enable_jax_cache  # noqa: E402
enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

TARGET_S = 30 * 60


def run_one(src, spec, cfg, label, z_lens=None, repeat: int = 1):
    """Simulate one (source, lens model) ensemble (no files); return its timings (the run with the median
    CPU time of ``repeat`` runs, every run from scratch: grid, search-lattice and deflection caches cleared)."""
    if repeat > 1:
        runs = sorted((run_one(src, spec, cfg, f"{label}-r{k}", z_lens) for k in range(repeat)),
                      key=lambda t: t["cpu_s"])
        return runs[len(runs) // 2]
    from hilens_infer.raytrace import tracer as R
    from hilens_infer.simulate import grids as S

    R._COARSE.clear()
    S._ALPHA_CACHE.clear()
    lens = load_lens_cached(spec, z_lens)
    tim: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()
    plan = chunk_plan(cfg.n, cfg.chunk)
    grids = []
    for s in plan:
        ds = simulate_chunk(src, lens, cfg, s, lens_spec=spec, n_chunks=len(plan), cache_key=(spec, label),
                            timings=tim)
        grids = ds.attrs["grids_json"]
    tim["wall_s"] = time.perf_counter() - t0
    tim["cpu_s"] = time.process_time() - c0
    import json

    g = json.loads(grids)
    tim["rays_per_draw"] = float(np.average([x["mean_rays_per_draw"] for x in g], weights=[x["n_draws"] for x in g]))
    tim["grid_rays"] = int(sum(x["n_rays"] for x in g))
    return tim


def export_map(lens, out_dir: Path) -> str:
    """The main lens plane of the Lenstool model as an HFF-style deflection map pair (0.2", 500"); returns the spec."""
    from hilens_infer.lens.deflection_map import write_hff_maps

    x = out_dir / "a370_cats_main_x-arcsec-deflect.fits"
    y = out_dir / "a370_cats_main_y-arcsec-deflect.fits"
    if not (x.is_file() and y.is_file()):
        write_hff_maps(lens.planes[0], out_dir, prefix="a370_cats_main", pixel_arcsec=0.2, size_arcsec=500,
                       dtype="float32", overwrite=True)
    return f"{x},{y}"


def time_model(label, spec, z_lens, cfg, arc, n_typical, rows, repeat):
    """Time the Great Arc and ``n_typical`` catalogue-like sources behind one lens model (appends to rows)."""
    tim = run_one(arc, spec, cfg, label + "-arc", z_lens, repeat)
    rows.append((label, "Great Arc (a370-great-arc)", tim))
    rng = np.random.default_rng(2024)
    for k in range(n_typical):
        r = rng.uniform(20, 80)
        phi = rng.uniform(0, 2 * np.pi)
        z = float(rng.uniform(0.8, 2.0))
        ra = 39.97134 + r * np.sin(phi) / 3600 / np.cos(np.radians(-1.58226))
        dec = -1.58226 + r * np.cos(phi) / 3600
        src = Source(name=f"typical{k}", z=z, ra_deg=float(ra), dec_deg=float(dec))
        tim = run_one(src, spec, cfg, f"{label}-typ{k}", z_lens, repeat)
        rows.append((label, f"typical {k}: r = {r:.0f}\", z = {z:.2f}", tim))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="draws per (source, lens model) (default 1000)")
    ap.add_argument("--typical", type=int, default=5, help="catalogue-like sources to time (default 5)")
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="cores of the projection")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs per deflection-map ensemble, each from scratch; the median is reported (default 3)")
    ap.add_argument("--sources", type=int, default=400)
    ap.add_argument("--models", type=int, default=5)
    ap.add_argument("--map-dir", default="/tmp/hilens-bench-maps",
                    help="where the exported deflection maps are kept between runs")
    ap.add_argument("--no-map", action="store_true", help="skip the deflection-map model")
    ap.add_argument("--no-lenstool", action="store_true",
                    help="skip timing the Lenstool model itself (it is still loaded to export the maps)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="keep this process's malloc settings instead of a campaign worker's")
    args = ap.parse_args(argv)
    from hilens_infer.simulate import WORKER_ENV, WORKER_MALLOC_ENV

    if not args.default_malloc and any(os.environ.get(k) != v for k, v in WORKER_MALLOC_ENV.items()):
        # glibc reads them at start-up only: run again as a campaign worker is started (local_cluster)
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **WORKER_ENV, **WORKER_MALLOC_ENV})

    spec = str(shared_data_dir() / "hff_lenstool/abell370/cats_v4/best.par")
    t0 = time.process_time()
    lens = load_lens_cached(spec)
    t_load = time.process_time() - t0
    cfg = SimulationConfig(n=args.n, chunk=250, prior="uniform:8,11", settings=GridSettings())
    arc = load_source("a370-great-arc")
    # warm-up (jit compilation of the tracer and of the draw evaluation): not part of the per-pair cost
    # (a chunk of 250 draws compiles the draw functions at the campaign's chunk shape)
    warm_cfg = SimulationConfig(n=250, chunk=250, prior="uniform:8,8.2", settings=GridSettings())
    t0 = time.process_time()
    if not args.no_lenstool:
        run_one(arc, spec, warm_cfg, "warm")
        warm_up_tracer(lens, arc.z)
    t_warm = time.process_time() - t0
    t_compile = warm_up(1 << 22)

    print(f"machine: {os.cpu_count()} cores; projection for {args.cores} core(s), one single-threaded worker each; "
          f"malloc: {'process default' if args.default_malloc else WORKER_MALLOC_ENV}")
    print(f"one-off per worker (cpu-s): load {t_load:.1f}, tracer warm-up {t_warm:.1f}, evaluator compilation "
          f"{t_compile:.1f}")
    print(f"settings: default GridSettings(), one grid per pixel level, prior uniform:8,11, {args.n} draws, "
          f"chunks of 250")
    rows: list = []
    models = []
    if not args.no_lenstool:
        time_model("lenstool", spec, None, cfg, arc, args.typical, rows, 1)
        models.append(("lenstool", f"Lenstool CATS v4 Abell 370 ({len(lens.potentials)} potentials, "
                                   f"{len(lens.planes)} planes): {spec}"))
    if not args.no_map:
        mdir = Path(args.map_dir)
        mdir.mkdir(parents=True, exist_ok=True)
        mspec = export_map(lens, mdir)
        t0 = time.process_time()
        run_one(arc, mspec, warm_cfg, "warm-map", 0.375)
        warm_up_tracer(load_lens_cached(mspec, 0.375), arc.z)
        print(f"one-off per worker (cpu-s): deflection-map tracer warm-up {time.process_time() - t0:.1f}")
        time_model("map", mspec, 0.375, cfg, arc, args.typical, rows, args.repeat)
        models.append(("map", "HFF-style deflection maps (main plane of that model, 0.2\" pixels, 500\" field, "
                              "bilinear)"))
    print()
    for key, text in models:
        print(f"  [{key}] {text}")
    print()
    print(f"{'model':<9}{'ensemble':<32}{'grids':>6}{'grid cpu-s':>11}{'eval cpu-s':>11}{'draws/s/core':>13}"
          f"{'rays/draw':>10}{'cpu-s/pair':>11}{'wall-s':>8}")
    for key, name, t in rows:
        dps = t["n_draws"] / t["mu_cpu_s"]
        print(f"{key:<9}{name:<32}{t['n_grids']:>6d}{t['grid_cpu_s']:>11.1f}{t['mu_cpu_s']:>11.1f}{dps:>13.1f}"
              f"{t['rays_per_draw']:>10.3g}{t['cpu_s']:>11.1f}{t['wall_s']:>8.1f}")
    pairs = args.sources * args.models
    scale = 1000.0 / args.n  # grids are built once per ensemble; evaluation scales with the draws

    def per_pair(t):
        return t["grid_cpu_s"] + t["mu_cpu_s"] * scale + max(0.0, t["cpu_s"] - t["grid_cpu_s"] - t["mu_cpu_s"])

    print()
    print(f"campaign: {args.sources} sources x 1000 draws x {args.models} lens models = {pairs} ensembles on "
          f"{args.cores} core(s)" + (f" (evaluation scaled from {args.n} draws)" if args.n != 1000 else ""))
    verdicts = []
    for key, _ in models:
        mine = [t for k, _, t in rows if k == key]
        arc_s = per_pair(mine[0])
        proj = pairs * arc_s / args.cores
        line = (f"  [{key}] every source like the Great Arc (upper bound): {proj / 60:7.1f} min "
                f"({arc_s:.1f} cpu-s per ensemble, grids {mine[0]['grid_cpu_s']:.1f})")
        print(line)
        verdicts.append((f"{key} upper bound", proj))
        if len(mine) > 1:
            typ = float(np.mean([per_pair(t) for t in mine[1:]]))
            typ_g = float(np.mean([t["grid_cpu_s"] for t in mine[1:]]))
            proj_t = pairs * typ / args.cores
            print(f"  [{key}] typical sources:                             {proj_t / 60:7.1f} min "
                  f"({typ:.1f} cpu-s per ensemble, grids {typ_g:.1f})")
            verdicts.append((f"{key} typical", proj_t))
    print("  target 30 min: " + ", ".join(f"{'met' if v <= TARGET_S else 'NOT met'} ({k})" for k, v in verdicts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
