"""Benchmark: cold start of a simulation (issue 14), each case in a fresh subprocess.

Run:  .venv/bin/python benchmarks/cold_start.py [--n 1000] [--size 1500] [--keep DIR]

The lens is an analytic SIS (theta_E = 30", z = 0.375) written as HFF-format deflection maps with the package's
own writer (``--size`` x ``--size`` pixels of 0.2", in a temporary folder), read back as a DeflectionMapLens: the
format campaigns read. The source is Great-Arc-like (z = 0.725, 3" from the SIS centre, i = 75 +- 5 deg,
PA = 140 +- 5 deg), ``--n`` draws of log M_HI ~ U(8, 11) with the default accuracy (``GridSettings()``),
through ``hilens_infer.simulate.simulate`` (chunks of 250). Imports (also the dask import xarray makes when it
builds its first Dataset) and map reading are not timed.

Cases, each a fresh Python process:

(a) first call with an empty persistent compilation cache (``HILENS_JAX_CACHE_DIR`` = a new folder) and an empty
    grid store (``HILENS_GRID_CACHE_DIR``, simulate/gridstore.py): a machine that never ran the package;
(b) first call with both warm (filled by (a)): a later CLI call, notebook restart or Dask worker; also shown with the
    compilation cache warm and the grid store empty (the same source on a new lens model, say);
(c) steady state: in one process, a first call, then three calls with other seeds (new draws, same grids and
    kernels); the median of the three.

For each: wall seconds (and the process's CPU seconds, all threads: less sensitive to a busy machine) split into
grids (the grid phase of ``magnify_draws``: level grids traced in two threads or read from the store, the search
box sized, compiles waited for inside it) and other (mass support, draws, disk parameters, the ray sums, the
Dataset); then the compile seconds (tracing + lowering + XLA compile, or the persistent-cache reads that replace
them; from jax.monitoring events, in any thread: ``compile_ahead`` runs them beside the grid phase, so they overlap
the two parts), the number of XLA compiles (cache reads not counted), and peak RSS of the process (ru_maxrss, MB).
Then (a)/(c) and (b)/(c).
Targets: (b)/(c) <= 3, (a)/(c) <= 10, peak RSS < 800 MB. The machine is shared and small: measure all three
in one run (this script) and compare ratios, not absolute seconds, between machines.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RA0, DEC0, ZL = 39.97134, -1.58226, 0.375


def _child(args) -> None:
    """One case in this (fresh) process: print one JSON line."""
    import resource

    sys.path.insert(0, str(ROOT))
    import jax

    stats = {"compiles": 0, "compile_s": 0.0, "hits": 0}
    names: dict = {}

    def on_dur(event, duration, fun_name="?", **_kw):
        if event == "/jax/core/compile/backend_compile_duration":
            stats["compiles"] += 1
            n, t = names.get(fun_name, (0, 0.0))
            names[fun_name] = (n + 1, t + duration)
        if event.startswith("/jax/core/compile/"):
            stats["compile_s"] += duration

    def on_event(event, **_kw):
        if event == "/jax/compilation_cache/cache_hits":
            stats["hits"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_dur)
    jax.monitoring.register_event_listener(on_event)

    # imports are not timed: xarray imports dask (if installed) when it makes its first Dataset, 0.5-2.7 s here
    # (this machine sets PYTHONDONTWRITEBYTECODE, so every process compiles dask's sources)
    import xarray  # noqa: F401
    try:
        import dask.array  # noqa: F401
    except ImportError:
        pass
    from hilens_infer.lens.deflection_map import open_hff_lens
    from hilens_infer.simulate import SimulationConfig, simulate
    from hilens_infer.sources import Source
    from hilens_infer.jaxcache import enable as enable_jax_cache
    enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

    # the finite-difference curl check of the reader trips on the SIS cusp (one pixel): the maps are ours
    lens = open_hff_lens(args.maps, ZL, check_gradient=False)
    src = Source(name="arc-like", z=0.725, ra_deg=RA0, dec_deg=DEC0 + 3.0 / 3600, inc_deg=75.0, inc_sigma_deg=5.0,
                 pa_deg=140.0, pa_sigma_deg=5.0)

    def call(seed):
        snap = dict(stats)
        t = {}
        t0, c0 = time.perf_counter(), time.process_time()
        ds = simulate(src, "sis-map", SimulationConfig(n=args.n, chunk=250, prior="uniform:8,11", seed=seed),
                      lens=lens, timings=t)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        grids = t.get("grid_s", 0.0)
        return {"wall_s": wall, "cpu_s": cpu, "compile_s": stats["compile_s"] - snap["compile_s"], "grids_s": grids,
                "other_s": wall - grids, "n_traced": t.get("n_grids", 0), "n_read": t.get("n_grids_read", 0),
                "compiles": stats["compiles"] - snap["compiles"] - (stats["hits"] - snap["hits"]),
                "cache_reads": stats["hits"] - snap["hits"], "mu_mean": float(ds["mu"].mean())}

    out = {"first": call(1)}
    if args.case == "c":
        reps = [call(s) for s in (2, 3, 4)]
        out["reps"] = reps
        med = sorted(reps, key=lambda r: r["wall_s"])[1]
        out["steady"] = med
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["compiled"] = sorted(([k, v[0], round(v[1], 3)] for k, v in names.items()), key=lambda r: -r[2])
    print("RESULT " + json.dumps(out))


def _run_case(case: str, maps: str, n: int, cache_dir: str, store_dir: str) -> dict:
    env = dict(os.environ, HILENS_JAX_CACHE_DIR=cache_dir, HILENS_GRID_CACHE_DIR=store_dir)
    for k in ("HILENS_JAX_CACHE", "HILENS_GRID_CACHE"):
        env.pop(k, None)
    r = subprocess.run([sys.executable, __file__, "--child", case, "--maps", maps, "--n", str(n)], env=env,
                       capture_output=True, text=True, cwd=str(ROOT))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode != 0 or not lines:
        raise SystemExit(f"case ({case}) failed (rc {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _row(label: str, r: dict, rss: float) -> str:
    return (f"{label:<34} {r['wall_s']:6.2f} s = grids {r['grids_s']:5.2f} ({r['n_traced']} traced, {r['n_read']} "
            f"read) + other {r['other_s']:5.2f}   compile {r['compile_s']:5.2f} s in {r['compiles']:2d} compiles + "
            f"{r['cache_reads']:2d} cache reads   peak RSS {rss:5.0f} MB   (cpu {r['cpu_s']:.2f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="draws per call (default 1000)")
    ap.add_argument("--size", type=int, default=1500, help="map side in pixels of 0.2 arcsec (default 1500)")
    ap.add_argument("--keep", default=None, help="folder for the maps and the cache (default: a temporary one)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run the four cases this many times (fresh caches each time) and also print the median "
                         "ratios: on a shared machine single runs scatter by ~20 %% (default 1)")
    ap.add_argument("--verbose", action="store_true", help="list the compiled functions of (a) and (b)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--maps", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.case = args.child
        return _child(args)

    sys.path.insert(0, str(ROOT))
    from hilens_infer.lens.deflection_map import write_hff_maps
    from hilens_infer.lens.parametric import parse_lens_spec

    tmp = tempfile.TemporaryDirectory() if args.keep is None else None
    base = Path(args.keep or tmp.name)
    base.mkdir(parents=True, exist_ok=True)
    maps = base / "maps"
    sis = parse_lens_spec(f"sis:theta_e=30,ra={RA0},dec={DEC0}", ZL)
    t0 = time.perf_counter()
    files = write_hff_maps(sis, maps, "sis", 0.2, nx=args.size, ny=args.size, overwrite=True)
    print(f"SIS maps {args.size}^2 px of 0.2\" written in {time.perf_counter() - t0:.1f} s ({maps})")
    spec = f"{files['x-arcsec-deflect']},{files['y-arcsec-deflect']}"
    ratios = []
    for rep in range(max(1, args.repeat)):
        tag = f"{os.getpid()}-{int(time.time())}-{rep}"
        cache, store = base / f"jax-cache-{tag}", base / f"grid-store-{tag}"
        ra = _run_case("a", spec, args.n, str(cache), str(store))
        rb = _run_case("b", spec, args.n, str(cache), str(store))
        rb0 = _run_case("b", spec, args.n, str(cache), str(base / f"grid-store-empty-{tag}"))
        rc = _run_case("c", spec, args.n, str(cache), str(store))
        c = rc["steady"]
        head = f" (run {rep + 1} of {args.repeat})" if args.repeat > 1 else ""
        print(f"{args.n} draws, Great-Arc-like source behind the SIS map, default GridSettings, fresh processes{head}:")
        print(_row("(a) first call, empty caches", ra["first"], ra["peak_rss_mb"]))
        print(_row("(b) first call, warm caches", rb["first"], rb["peak_rss_mb"]))
        print(_row("    (b, grid store empty)", rb0["first"], rb0["peak_rss_mb"]))
        print(_row("(c) steady state (median of 3)", c, rc["peak_rss_mb"]))
        print("    (c) calls: " + ", ".join(f"{r['wall_s']:.3f} s" for r in rc["reps"]) +
              f"; its first call {rc['first']['wall_s']:.2f} s")
        ratio_a, ratio_b = ra["first"]["wall_s"] / c["wall_s"], rb["first"]["wall_s"] / c["wall_s"]
        ratios.append((ratio_a, ratio_b, max(ra["peak_rss_mb"], rb["peak_rss_mb"], rc["peak_rss_mb"])))
        print(f"ratios: (a)/(c) = {ratio_a:.1f} (target <= 10)   (b)/(c) = {ratio_b:.1f} (target <= 3)   "
              f"per draw (c): {1e3 * c['wall_s'] / args.n:.3f} ms")
        print(f"same numbers in (a) and (b): mean mu {ra['first']['mu_mean']:.10g} / {rb['first']['mu_mean']:.10g} / "
              f"{rb0['first']['mu_mean']:.10g}")
        if args.verbose:
            for label, r in (("a", ra), ("b", rb)):
                print(f"compiled in ({label}) [name, compiles or cache reads, backend seconds]: {r['compiled']}")
    if len(ratios) > 1:
        ra_s, rb_s, rss = (sorted(v) for v in zip(*ratios))
        mid = len(ratios) // 2
        print(f"over {len(ratios)} runs: median (a)/(c) = {ra_s[mid]:.1f} (range {ra_s[0]:.1f}-{ra_s[-1]:.1f}), "
              f"median (b)/(c) = {rb_s[mid]:.1f} (range {rb_s[0]:.1f}-{rb_s[-1]:.1f}), largest peak RSS "
              f"{rss[-1]:.0f} MB")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
