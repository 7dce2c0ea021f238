"""Benchmark: the three-cluster survey from an empty cache, and the cost of one further target behind one model.

Run:  .venv/bin/python benchmarks/survey.py [--n 1000] [--workers 2] [--out DIR] [--unit-only] [--max-targets N]

(1) The survey: ``hilens survey`` of Abell 370, Abell 2744 and Abell S1063 (the Pagul et al. 2021 catalogues in
    the shared data, every built-in model of each cluster, ``--n`` draws per (target, model)) on a local Dask
    cluster, with every cache empty (``HILENS_CACHE``, the JAX compilation cache and the grid store in a new
    temporary folder): wall time, ensembles, seconds per (target, model) ensemble and per target, peak RSS of
    the process tree (this process and its Dask workers, sampled every 0.5 s), and the projection to all six
    HFF clusters x nine teams at the measured per-ensemble cost (target: 30 minutes for the three clusters).
(2) The unit: one further target behind one deflection-map model in a warm process (tracer compiled, lens
    loaded, grid store off as in campaign workers): its grids, ``--n`` draws and its flux distribution, the median
    over several survey targets; printed against the issue's target of 0.6 s and against the 610 s the source
    paper's code took for the same unit (measured side by side on one map on 2026-12-22; that code cannot run
    here, so the number is quoted, not re-measured).

Timings depend on the load: run on an otherwise idle machine; the load average is printed with the results.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: seconds the source paper's code took for one (source, map) unit, measured side by side on 2026-12-22
PAPER_UNIT_S = 610.0
#: the issue's targets
UNIT_TARGET_S = 0.6
SURVEY_TARGET_S = 30 * 60
CLUSTERS = ("abell370", "abell2744", "abells1063")


class RSSSampler:
    """Peak resident memory [MB] of this process and all its children, sampled every ``dt`` seconds."""

    def __init__(self, dt: float = 0.5):
        import psutil

        self.proc = psutil.Process()
        self.dt = dt
        self.peak = 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        import psutil

        while not self._stop.is_set():
            total = 0
            for p in [self.proc] + self.proc.children(recursive=True):
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total / 2**20)
            self._stop.wait(self.dt)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def run_survey_benchmark(n: int, workers: int, out: Path, max_targets: int | None) -> dict:
    from hilens_infer.lens.registry import expand_lens_specs
    from hilens_infer.paths import shared_data_dir
    from hilens_infer.survey import ClusterInput, SurveyConfig, pagul_files, run_survey

    data = shared_data_dir() / "hff_pagul21"
    inputs = []
    for c in CLUSTERS:
        ph, mg = pagul_files(c, data)
        inputs.append(ClusterInput(c, str(ph), tuple(expand_lens_specs(f"@{c}")), str(mg)))
    cfg = SurveyConfig(n=n, max_targets=max_targets)
    t0 = time.perf_counter()
    with RSSSampler() as rss:
        res = run_survey(inputs, cfg, out, n_workers=workers, progress=True)
    wall = time.perf_counter() - t0
    n_ens = sum(len(p.tasks) for p in res.plans)
    n_src = len(res.rows)
    task_s = [r.seconds for rep in res.reports for r in rep.results]
    models = {c.cluster: len(c.lens_specs) for c in inputs}
    return {"wall_s": wall, "ensembles": n_ens, "targets": n_src, "peak_rss_mb": rss.peak, "task_s": task_s,
            "models": models, "out": str(out)}


def run_unit_benchmark(n: int, k: int = 6) -> dict:
    """Median seconds of one further (target, map) unit in a warm process (module docstring (2))."""
    os.environ["HILENS_GRID_CACHE"] = "0"
    import numpy as np

    from hilens_infer.sources import SelectionCriteria, select_candidates
    from hilens_infer.hi.scaling import relation_by_name
    from hilens_infer.simulate import SimulationConfig, load_lens_cached, simulate
    from hilens_infer.paths import shared_data_dir
    from hilens_infer.survey import pagul_candidates, pagul_files, predict_flux, proposal_for, read_pagul_photometry
    from hilens_infer.survey.predict import ModelDraws
    from hilens_infer.jaxcache import enable as enable_jax_cache
    enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

    spec = "abell370-williams-v4"
    ph, _ = pagul_files("abell370", shared_data_dir() / "hff_pagul21")
    phot = read_pagul_photometry(ph, "abell370")
    crit = SelectionCriteria.for_cluster("abell370", merge_kpc=5.0)
    lens = load_lens_cached(spec)
    sel = select_candidates(pagul_candidates(phot, crit), lens, crit, cluster="abell370")
    rels = [relation_by_name(r) for r in ("maddox2015", "calette2018", "brown2017")]
    times, split = [], []
    from hilens_infer.errors import FootprintError

    i = 0
    for src in sel.sources:
        if i > k:
            break
        m = src.log_mstar_image - np.log10(src.mu_image)
        lo, hi = proposal_for(rels, [m], src.log_mstar_image_err)
        cfg = SimulationConfig(n=n, chunk=250, prior=f"uniform:{lo:.3f},{hi:.3f}")
        tm: dict = {}
        t0 = time.perf_counter()
        try:
            ds = simulate(src, spec, cfg, lens=lens, timings=tm)
        except FootprintError:  # too near the map's edge (the survey leaves such a pair out)
            continue
        d = ModelDraws(spec, ds["log_mhi"].values, ds["mu"].values, ds["flux_jyhz"].values, lo, hi, m)
        predict_flux([d], rels[0], src.log_mstar_image_err)
        dt = time.perf_counter() - t0
        if i > 0:  # the first unit pays the compiles
            times.append(dt)
            split.append((tm.get("grid_s", float("nan")), tm.get("mu_s", float("nan"))))
        i += 1
    g = np.array(split)
    return {"unit_s": float(np.median(times)), "units": times, "grid_s": float(np.median(g[:, 0])),
            "mu_s": float(np.median(g[:, 1])), "k": len(times)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--out", default=None, help="survey output folder (default: a temporary one)")
    ap.add_argument("--max-targets", type=int, default=None, help="targets per cluster (default all)")
    ap.add_argument("--unit-only", action="store_true")
    ap.add_argument("--skip-unit", action="store_true")
    args = ap.parse_args(argv)

    tmp = tempfile.mkdtemp(prefix="hilens-bench-survey-")
    # every cache empty: deflection tables, grid store, compiled kernels (set before hilens_infer is imported)
    os.environ["HILENS_CACHE"] = str(Path(tmp) / "cache")
    os.environ["HILENS_JAX_CACHE_DIR"] = str(Path(tmp) / "jax")
    print(f"caches under {tmp} (empty); load average before: {os.getloadavg()}", flush=True)
    if not args.unit_only:
        out = Path(args.out) if args.out else Path(tmp) / "survey"
        s = run_survey_benchmark(args.n, args.workers, out, args.max_targets)
        per_ens = s["wall_s"] * args.workers / max(1, s["ensembles"])
        import numpy as np

        ts = np.array(s["task_s"]) if s["task_s"] else np.array([float("nan")])
        print("\n== survey (3 clusters, empty caches) ==")
        print(f"targets {s['targets']}, ensembles {s['ensembles']} ({s['models']} models per cluster), "
              f"{args.n} draws each, {args.workers} workers")
        print(f"wall {s['wall_s']:.0f} s = {s['wall_s'] / 60:.1f} min (target {SURVEY_TARGET_S / 60:.0f} min: "
              f"ratio {s['wall_s'] / SURVEY_TARGET_S:.2f}); per ensemble {per_ens:.2f} worker-s; per target "
              f"{s['wall_s'] / max(1, s['targets']):.2f} s wall")
        print(f"task seconds: median {np.median(ts):.2f}, 90 % {np.percentile(ts, 90):.2f}, max {ts.max():.2f}")
        print(f"peak RSS (process + workers) {s['peak_rss_mb']:.0f} MB")
        proj = 6 * 9 * (s["ensembles"] / max(1, sum(s["models"].values()))) * per_ens / args.workers
        print(f"projection, 6 HFF clusters x 9 teams at the same targets per cluster and cost: "
              f"{proj / 60:.0f} min on {args.workers} cores")
        print(f"outputs: {s['out']}")
    if not args.skip_unit:
        u = run_unit_benchmark(args.n)
        print("\n== one further target behind one map (warm process, abell370-williams-v4) ==")
        print(f"median {u['unit_s']:.3f} s over {u['k']} targets (grids {u['grid_s']:.3f} s, draws {u['mu_s']:.3f} s); "
              f"target {UNIT_TARGET_S} s: ratio {u['unit_s'] / UNIT_TARGET_S:.2f}; the source paper's code "
              f"{PAPER_UNIT_S:.0f} s (2026-12-22): {PAPER_UNIT_S / u['unit_s']:.0f}x faster")
        print("units:", " ".join(f"{t:.3f}" for t in u["units"]))
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
