"""Benchmark: the survey's unit of work, one further (source, lens model) ensemble in a warm process.

Run:  python benchmarks/survey_unit.py [--k 8] [--lenstool] [--seed 7] [--save-mu PATH] [--keep-cache]

A survey runs every selected background galaxy of a cluster catalogue (~100 per cluster) through every lens
model of the cluster, 1000 draws each, in Dask LocalCluster workers with one compute thread, level grids
traced in the worker's thread and no grid store (``hilens_infer.simulate.campaign.WORKER_ENV``, and the workers'
malloc settings ``WORKER_MALLOC_ENV``; this script re-executes itself with both). Once a worker is warm
(tracer and evaluator compiled, lens model loaded) the cost of one more source is: its level grids, the
1000 draws' evaluation, and the rest (draws, mass support, flux, the chunk Datasets). That is what this
script times, for ``--k`` catalogue-like sources after a warm-up source:

* one detected image per source, uniform in radius 20-100" from the cluster centre (uniform angle; images
  outside the lens model's field are redrawn), traced to the source plane by each model; z uniform in 0.4-4, free disk orientation, log M_HI ~ Normal(9.5, 0.4)
  (``SimulationConfig(n=1000, chunk=250, prior="normal:9.5,0.4")``), seeded (``--seed``);
* lens model ``abell370-williams-v4`` (Williams HFF v4 deflection map of Abell 370); ``--lenstool`` adds
  ``abell370-cats-v4`` (Lenstool CATS, traced through its cached deflection table, ``lens/tabulated.py``).

Each unit runs the ``simulate_to_dir`` path without writing files: ``prepare_chunks`` then the four
``simulate_chunk`` calls (grids, draws, flux, Datasets). Reported per unit: wall and CPU seconds
(``time.process_time``) split into grids (``grid_s`` / ``grid_cpu_s`` of the timings, tabulation included),
draw evaluation (``mu_s`` / ``mu_cpu_s``) and the rest; the number of compiles during the unit
(``jaxcache.compile_stats``); then the median and the ratio of the median wall to the 0.6 s target, with
``os.getloadavg()``. By default the lens table and compilation caches live in a fresh temporary directory
(``HILENS_CACHE``, removed at the end), so a Lenstool source's table is made as in a survey's first run
(``--keep-cache``: use the user's caches). ``--save-mu PATH`` writes every unit's mu per draw (``.npz``) to compare code versions.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 0.6
#: Abell 370 cluster centre (RA, Dec deg): the reference point of the CATS model
CENTRE = (39.971340, -1.582260)


def _use_checkout() -> None:
    """Import hilens_infer from this checkout unless PYTHONPATH says where (to time another version)."""
    if not os.environ.get("PYTHONPATH"):
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _reexec(argv) -> None:
    """Run again with a campaign worker's environment (glibc reads the malloc settings at start-up only)."""
    _use_checkout()
    from hilens_infer.simulate import WORKER_ENV, WORKER_MALLOC_ENV

    want = {**WORKER_ENV, **WORKER_MALLOC_ENV}
    if any(os.environ.get(k) != v for k, v in want.items()):
        os.execve(sys.executable, [sys.executable, __file__, *argv], {**os.environ, **want})


def catalogue_sources(lens, k: int, seed: int):
    """``k`` catalogue-like Sources (seeded): one detected image each, at radius U(20, 100)" from the cluster
    centre (uniform angle), z ~ U(0.4, 4), free orientation; the source-plane position is that image traced
    through each lens model (``Source.source_offsets``, as for catalogue sources). Images outside ``lens``'s
    field (less 12") are redrawn."""
    import numpy as np

    from hilens_infer.sources import Source, SourceImage

    rng = np.random.default_rng(seed)
    fp = lens.footprint() if hasattr(lens, "footprint") else None
    out = []
    while len(out) < k:
        r, phi, z = rng.uniform(20, 100), rng.uniform(0, 2 * np.pi), float(rng.uniform(0.4, 4.0))
        ra = CENTRE[0] + r * np.sin(phi) / 3600 / np.cos(np.radians(CENTRE[1]))
        dec = CENTRE[1] + r * np.cos(phi) / 3600
        if fp is not None:
            x, y = lens.frame.to_offsets(float(ra), float(dec))
            c = 12.0
            if not (fp[0] + c <= x <= fp[1] - c and fp[2] + c <= y <= fp[3] - c):
                continue
        name = f"cat{len(out)}"
        out.append((Source(name=name, z=z, images=(SourceImage(f"{name}.1", float(ra), float(dec)),)), r))
    return out


def run_unit(src, spec, lens, cfg, label):
    """One (source, model) ensemble as ``simulate_to_dir`` runs it, without files: (timings, mu per draw)."""
    import numpy as np

    from hilens_infer.jaxcache import compile_stats
    from hilens_infer.simulate import chunk_plan
    from hilens_infer.simulate.chunk import prepare_chunks, simulate_chunk

    tim: dict = {}
    k0 = compile_stats()
    t0, c0 = time.perf_counter(), time.process_time()
    plan = chunk_plan(cfg.n, cfg.chunk)
    key = (spec, None, None, label)
    prepare_chunks(src, lens, cfg, plan, cache_key=key, timings=tim)
    mus = [simulate_chunk(src, lens, cfg, s, lens_spec=spec, n_chunks=len(plan), cache_key=key,
                          timings=tim)["mu"].values for s in plan]
    tim["wall_s"] = time.perf_counter() - t0
    tim["cpu_s"] = time.process_time() - c0
    k1 = compile_stats()
    tim["compiles"] = k1["compiles"] - k0["compiles"] + k1["cache_hits"] - k0["cache_hits"]
    for w in ("", "_cpu"):
        tim[f"rest{w}_s"] = tim[f"{'wall' if not w else 'cpu'}_s"] - tim.get(f"grid{w}_s", 0.0) - tim.get(f"mu{w}_s", 0.0)
    return tim, np.concatenate(mus)


def time_model(spec, k, seed, cfg, saved):
    """Warm up on one source, then time ``k`` catalogue-like sources behind ``spec``; prints a table."""
    import numpy as np

    from hilens_infer.simulate.lenses import load_lens_cached

    from hilens_infer.errors import FootprintError

    lens = load_lens_cached(spec)
    cands = iter(catalogue_sources(lens, 20 * (k + 1), seed))
    refused = 0

    def unit(label):
        nonlocal refused
        for src, r in cands:  # a source whose images the field cannot hold is refused (as a survey skips it)
            try:
                return (src, r) + run_unit(src, spec, lens, cfg, label)
            except FootprintError:
                refused += 1
        raise RuntimeError("ran out of candidate sources")

    t0 = time.perf_counter()
    unit("warm")
    print(f"\n[{spec}] warm-up source: {time.perf_counter() - t0:.2f} s wall (compiles, load)")
    print(f"{'unit':<6}{'r_arcsec':>9}{'z':>6}{'wall':>7}{'cpu':>7}{'grid w':>8}{'grid c':>8}{'eval w':>8}"
          f"{'eval c':>8}{'rest w':>8}{'rest c':>8}{'grids':>6}{'cmpl':>5}")
    rows = []
    for j in range(k):
        src, r, t, mu = unit(f"u{j}")
        saved[f"{spec}/{src.name}"] = mu
        rows.append(t)
        print(f"{j:<6}{r:>9.1f}{src.z:>6.2f}{t['wall_s']:>7.2f}{t['cpu_s']:>7.2f}{t.get('grid_s', 0):>8.2f}"
              f"{t.get('grid_cpu_s', 0):>8.2f}{t.get('mu_s', 0):>8.2f}{t.get('mu_cpu_s', 0):>8.2f}"
              f"{t['rest_s']:>8.2f}{t['rest_cpu_s']:>8.2f}{t.get('n_grids', 0):>6d}{t['compiles']:>5d}")
    print(f"refused (images beyond the field, not timed): {refused}")
    med = {q: float(np.median([t.get(q, 0.0) for t in rows])) for q in
           ("wall_s", "cpu_s", "grid_s", "grid_cpu_s", "mu_s", "mu_cpu_s", "rest_s", "rest_cpu_s")}
    print(f"median  wall {med['wall_s']:.3f} s (grids {med['grid_s']:.3f}, eval {med['mu_s']:.3f}, rest "
          f"{med['rest_s']:.3f}); cpu {med['cpu_s']:.3f} s (grids {med['grid_cpu_s']:.3f}, eval "
          f"{med['mu_cpu_s']:.3f}, rest {med['rest_cpu_s']:.3f}); wall / target {med['wall_s'] / TARGET_S:.2f}, "
          f"cpu / target {med['cpu_s'] / TARGET_S:.2f}; compiles in units: {sum(t['compiles'] for t in rows)}; "
          f"loadavg {tuple(round(v, 2) for v in os.getloadavg())}")
    return med


def main(argv=None) -> int:
    """Entry point (see the module docstring); returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=8, help="sources timed per model after the warm-up (default 8)")
    ap.add_argument("--seed", type=int, default=7, help="seed of the catalogue-like sources (default 7)")
    ap.add_argument("--lenstool", action="store_true", help="also time abell370-cats-v4 (Lenstool, tabulated)")
    ap.add_argument("--no-map", action="store_true", help="skip abell370-williams-v4")
    ap.add_argument("--save-mu", default=None, help="write every unit's mu per draw to this .npz")
    ap.add_argument("--keep-cache", action="store_true", help="use the user's caches, not a fresh temporary one")
    args = ap.parse_args(argv)
    _reexec(argv)
    if not args.keep_cache and "HILENS_SURVEY_BENCH_TMP" not in os.environ:
        tmp = tempfile.mkdtemp(prefix="hilens-survey-bench-")
        os.environ["HILENS_CACHE"] = tmp
        os.environ["HILENS_SURVEY_BENCH_TMP"] = tmp
    _use_checkout()
    import numpy as np

    import hilens_infer
    from hilens_infer.simulate import SimulationConfig
    from hilens_infer.jaxcache import enable as enable_jax_cache
    enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

    print(f"hilens_infer from {Path(hilens_infer.__file__).parent}; {os.cpu_count()} cores; "
          f"HILENS_CACHE={os.environ.get('HILENS_CACHE', '(default)')}; loadavg at start "
          f"{tuple(round(v, 2) for v in os.getloadavg())}")
    cfg = SimulationConfig(n=1000, chunk=250, prior="normal:9.5,0.4")
    saved: dict = {}
    if not args.no_map:
        time_model("abell370-williams-v4", args.k, args.seed, cfg, saved)
    if args.lenstool:
        time_model("abell370-cats-v4", args.k, args.seed, cfg, saved)
    if args.save_mu:
        np.savez(args.save_mu, **saved)
        print(f"mu per draw written to {args.save_mu}")
    if os.environ.get("HILENS_SURVEY_BENCH_TMP") == os.environ.get("HILENS_CACHE"):  # the fresh caches made above
        import shutil

        from hilens_infer.jaxcache import wait_for_stored_kernels

        wait_for_stored_kernels()  # background writes of compiled kernels into it end first
        shutil.rmtree(os.environ["HILENS_CACHE"], ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
