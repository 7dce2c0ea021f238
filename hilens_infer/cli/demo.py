"""``hilens demo [--out DIR] [--quick] [--fresh]``: the default end-to-end job on the built-in demo.

Simulate, fit and validate the emulator, reconstruct a mock detection, a small coverage study,
MeerKAT observing time, and a report folder (figures, ``report.md``, ``summary.json``); see
:mod:`hilens_infer.workflows.demo`.
"""
from __future__ import annotations

from ._paths import output_dir


def register(sub) -> None:
    """Add the ``demo`` command."""
    p = sub.add_parser(
        "demo", help="run the whole chain on the built-in demo cluster and source; write a report folder",
        description="Simulate the built-in demo source behind the demo cluster, fit and validate the emulator, "
                    "reconstruct a mock 5-sigma detection (exact quadrature draws, or NUTS with --engine nuts), "
                    "run a small coverage study with fresh "
                    "ray-traced mocks and a bias experiment, compute the MeerKAT UHF observing time, and write "
                    "figures, report.md and summary.json to --out. Re-running with the same --out reuses steps "
                    "whose inputs are unchanged and recomputes (overwrites) the others.")
    p.add_argument("--out", default="demo-report", type=output_dir(), help="report folder (default demo-report)")
    p.add_argument("--quick", action="store_true", help="small sizes (1200 draws, 2 x 300 posterior draws, 100 mocks)")
    p.add_argument("--engine", choices=("auto", "nuts", "quadrature"), default="auto",
                   help="posterior engine (default auto: quadrature, exact for this one source with fixed weights)")
    p.add_argument("--fresh", action="store_true", help="recompute every step even if its inputs are unchanged")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run :func:`hilens_infer.workflows.run_demo` and print where the report is."""
    from ..workflows import DemoConfig, run_demo

    cfg = (DemoConfig.quick(seed=args.seed, engine=args.engine) if args.quick
           else DemoConfig(seed=args.seed, engine=args.engine))
    s = run_demo(args.out, quick=args.quick, config=cfg, reuse=not args.fresh,
                 progress=None if args.quiet else (lambda m: print(m, flush=True)))
    p = s["posterior"]
    print(f"mock: true log M_HI = {s['mock']['log_mhi_true']}, recovered {p['log_mhi_median']:.3f} "
          f"(68 %: {p['log_mhi_lo68']:.3f}-{p['log_mhi_hi68']:.3f}); coverage 68/95 % = "
          f"{s['coverage']['coverage']['68']['fraction']:.3f}/{s['coverage']['coverage']['95']['fraction']:.3f}; "
          f"MeerKAT {s['observing_time']['band']} time {s['observing_time']['hours']:.2f} h")
    print(f"report: {args.out}/report.md")
    return 0
