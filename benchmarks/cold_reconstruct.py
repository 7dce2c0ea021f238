"""Wall time of ``hilens reconstruct`` of one source in fresh processes: an empty cache folder, then the same
folder warm, twice (issue 24: targets <= 10 s empty and <= 3 s warm, default sampling included), for each engine
(``--engines``: the default ``auto``, i.e. the quadrature's independent draws for this fixed-weight source, and
``nuts``).

Each run is a new Python process running the CLI (``hilens_infer.cli.main``) with ``HILENS_CACHE`` set to one
temporary folder (the JAX compilation cache and the stored executables live there). A small wrapper around
``main`` reports, from ``jaxcache.compile_stats`` and ``jax.monitoring``, the XLA compilations run, the persistent
cache hits, the seconds of tracing + lowering + compiling, and the import time; the wall time is measured from
outside (interpreter start-up included). The load average (``os.getloadavg``) is printed with each run: on a
machine running other jobs the times are not comparable.

    python benchmarks/cold_reconstruct.py                       # makes the demo's emulator if needed
    python benchmarks/cold_reconstruct.py --emulator EMU.json --json

    python benchmarks/cold_reconstruct.py --population POP/population.csv   # also 'hilens population fit'

Exit status 0; the ratios against the targets are printed (below 1: met; the population fit has no target of its
own, the ratio is against the reconstruct targets).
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

TARGET_EMPTY_S = 10.0
TARGET_WARM_S = 3.0

_WRAPPER = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
trace = {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0}
names = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
         "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
         "/jax/core/compile/backend_compile_duration": "compile_s"}
def on(event, duration, **kw):
    if event in names:
        trace[names[event]] += duration
jax.monitoring.register_event_duration_secs_listener(on)
from hilens_infer import jaxcache
from hilens_infer.cli import main
jaxcache.compile_stats()
t_import = time.perf_counter() - t0
rc = main(sys.argv[1:])
st = jaxcache.compile_stats()
st.update(trace, import_s=t_import, rc=rc, in_process_s=time.perf_counter() - t0)
print("HILENS-BENCH " + json.dumps(st), file=sys.stderr)
"""


def _demo_emulator(folder: Path) -> Path:
    """The quick demo's emulator (``hilens demo --quick``), made in ``folder`` unless it is there."""
    emu = folder / "emulator.json"
    if not emu.exists():
        subprocess.run([sys.executable, "-m", "hilens_infer", "demo", "--quick", "--out", str(folder)], check=True,
                       stdout=subprocess.DEVNULL)
    return emu


def run_once(emulator: Path, cache: Path, out: Path, args: argparse.Namespace, engine: str) -> dict:
    """One fresh process of ``hilens reconstruct`` (``engine`` "population": ``hilens population fit`` of
    ``args.population``): wall time [s], compile counts and seconds, load average."""
    if engine == "population":
        cmd = [sys.executable, "-c", _WRAPPER, "population", "fit", str(args.population), "--out", str(out),
               "--seed", str(args.seed), "--json"]
    else:
        cmd = [sys.executable, "-c", _WRAPPER, "reconstruct", "--emulators", str(emulator), "--flux", str(args.flux),
               "--sigma", str(args.sigma), "--prior", args.prior, "--out", str(out), "--seed", str(args.seed),
               "--json", "--engine", engine]
    env = dict(os.environ, HILENS_CACHE=str(cache))
    env.pop("HILENS_JAX_CACHE_DIR", None)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    # run outside the checkout: ``python -c`` puts the working folder first on sys.path, ahead of PYTHONPATH
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(cache.parent))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"reconstruct failed ({p.returncode}):\n{p.stderr[-3000:]}")
    line = [ln for ln in p.stderr.splitlines() if ln.startswith("HILENS-BENCH ")][-1]
    rec = json.loads(line.split(" ", 1)[1])
    rec.update(wall_s=wall, load_1min_before=load, load_1min_after=os.getloadavg()[0],
               summary=json.loads(p.stdout))
    return rec


def _headline(rec: dict) -> float:
    """The run's headline number: the posterior median of log M_HI (reconstruct) or of alpha (population fit)."""
    summ = rec["summary"]
    return float(summ["log_mhi_median"] if "log_mhi_median" in summ else summ["alpha_median"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--emulator", type=Path, help="emulator JSON (default: the quick demo's, made if missing)")
    ap.add_argument("--demo-dir", type=Path, default=Path(tempfile.gettempdir()) / "hilens-cold-demo")
    ap.add_argument("--flux", type=float, default=20.0, help="S0 [Jy Hz]")
    ap.add_argument("--sigma", type=float, default=4.0, help="sigma_S [Jy Hz]")
    ap.add_argument("--prior", default="loguniform:8,11")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warm-runs", type=int, default=2)
    ap.add_argument("--engines", default="auto,nuts",
                    help="comma-separated --engine values, each timed with its own empty cache (default auto,nuts: the "
                         "default quadrature draws, then NUTS)")
    ap.add_argument("--population", type=Path, default=None,
                    help="a population table (hilens population simulate): also time 'hilens population fit' of it")
    ap.add_argument("--json", action="store_true", help="print the records as JSON")
    args = ap.parse_args(argv)
    emulator = args.emulator or _demo_emulator(args.demo_dir)
    rows = []
    engines = [e.strip() for e in args.engines.split(",") if e.strip()] + (["population"] if args.population else [])
    for engine in engines:
        with tempfile.TemporaryDirectory(prefix="hilens-cold-") as tmp:
            cache = Path(tmp) / "cache"
            cache.mkdir()
            for i in range(1 + int(args.warm_runs)):
                rec = run_once(emulator, cache, Path(tmp) / f"posterior{i}.nc", args, engine)
                rec.update(cache="empty" if i == 0 else "warm", engine=engine)
                rows.append(rec)
    if args.json:
        print(json.dumps(rows, indent=1))
    print(f"{'engine':10} {'cache':6} {'wall s':>7} {'import s':>8} {'compiles':>8} {'hits':>5} {'trace s':>7} "
          f"{'lower s':>7} {'xla s':>6} {'load':>5} {'median':>8}  target ratio")
    for r in rows:
        target = TARGET_EMPTY_S if r["cache"] == "empty" else TARGET_WARM_S
        print(f"{r['engine']:10} {r['cache']:6} {r['wall_s']:7.2f} {r['import_s']:8.2f} {r['compiles']:8d} "
              f"{r['cache_hits']:5d} {r['trace_s']:7.2f} {r['lower_s']:7.2f} {r['compile_s']:6.2f} "
              f"{r['load_1min_before']:5.2f} {_headline(r):8.4f}  {r['wall_s'] / target:.2f} of {target:g} s")
    for engine in engines:
        med = {_headline(r) for r in rows if r["engine"] == engine}
        print(f"{engine}: same posterior median in every run: {len(med) == 1}")
    print(f"cpu count {os.cpu_count()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
