"""``hilens calibrate``: simulation-based calibration, bias experiment and relative-uncertainty curves.

    hilens calibrate SOURCE... --lens MODEL... --out DIR [--emulator EMU.json...] [--studies sbc,bias,curves]
                     [--n-sbc 1000] [--engine quadrature|nuts] [--bias-log-mhi 9.8] [--n-bias 1000]

Without ``--emulator`` each (source, lens model) is simulated first (``--n-sim`` draws, uniform prior,
chunk files in DIR/simulations) and its emulator fitted and validated. Mocks always use FRESH ray-traced
disks (:mod:`hilens_infer.calibration`). Writes ``calibration.json``, ``calibration.md`` (tables) and
figures (``sbc_<source>.png``, ``curves_<source>.png``) to DIR.
"""
from __future__ import annotations

from pathlib import Path

from ._paths import emulator_draws, output_dir


def register(sub) -> None:
    """Add the ``calibrate`` command."""
    p = sub.add_parser(
        "calibrate", help="coverage (SBC), bias and relative-uncertainty studies with fresh ray-traced mocks",
        description="Simulation-based calibration of the HI-mass posterior (ranks, 68/95 %% coverage with binomial "
                    "errors), the METHOD.md bias experiment (sigma_S = S_HI/5) and Delta M_HI/<M_HI> versus S_HI, "
                    "for each source and lens model. Mocks are ray traced afresh (never drawn from the emulator).")
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="source TOML file(s) or stem(s) (models/sources)")
    p.add_argument("--lens", required=True, nargs="+", metavar="MODEL",
                   help="lens model(s): lens-catalogue name (hilens lens list), @CLUSTER for every model of a "
                        "cluster, Lenstool best.par, 'X.fits,Y.fits' HFF maps or an analytic spec")
    p.add_argument("--z-lens", type=float, default=None, help="lens redshift (HFF maps, analytic specs)")
    p.add_argument("--emulator", nargs="+", default=None, metavar="EMU.json",
                   help="fitted emulators, one per --lens model (one SOURCE only); default: simulate and fit")
    p.add_argument("--weights", default=None, help="lens-model weights W1,W2,... (default equal)")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder")
    p.add_argument("--studies", default="sbc,bias,curves", help="comma-separated: sbc, bias, curves (default all)")
    p.add_argument("--prior", default="loguniform:8,11",
                   help="reconstruction prior (truths of the SBC come from it): loguniform:LO,HI or "
                        "mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR (default loguniform:8,11)")
    p.add_argument("--n-sim", type=emulator_draws("--n-sim"), default=3000,
                   help="draws per ensemble when simulating (default 3000)")
    p.add_argument("--sim-prior", default="uniform:8,11", help="log M_HI prior of the simulations (default uniform:8,11)")
    p.add_argument("--n-sbc", type=int, default=1000, help="SBC mocks (default 1000)")
    p.add_argument("--engine", default="quadrature", choices=("quadrature", "nuts"),
                   help="reconstruction engine: exact numerical quadrature (fast) or NUTS (default quadrature)")
    p.add_argument("--sigma", type=float, default=None, help="fixed SBC noise sigma_S, Jy Hz (default: the "
                                                            "prior-median flux / --snr-ref)")
    p.add_argument("--snr-ref", type=float, default=5.0, help="S/N of the prior-median galaxy in the SBC (default 5)")
    p.add_argument("--bias-log-mhi", type=float, nargs="+", default=[9.8], help="true log10 M_HI of the bias "
                                                                                "experiment (default 9.8)")
    p.add_argument("--n-bias", type=int, default=1000, help="noise realisations of the bias experiment (default 1000)")
    p.add_argument("--mu-mode", default="median", choices=("median", "fresh"),
                   help="mu_HI of the bias truth: median of fresh disks, or one fresh disk (default median)")
    p.add_argument("--fast-grids", action="store_true",
                   help="relaxed thin-disk ray-tracer rule (raytrace.FAST_GRID_SETTINGS; ~7x less tracing)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run :func:`hilens_infer.workflows.run_calibration` and print its progress and where it wrote."""
    from ..workflows import run_calibration

    say = lambda m: print(m, flush=True)  # noqa: E731
    run_calibration(args.sources, args.lens, args.out, emulators=args.emulator,
                    weights=[float(v) for v in args.weights.split(",")] if args.weights else None,
                    studies=args.studies, prior=args.prior, n_sim=args.n_sim, sim_prior=args.sim_prior,
                    n_sbc=args.n_sbc, engine=args.engine, sigma_jyhz=args.sigma, snr_ref=args.snr_ref,
                    bias_log_mhi=args.bias_log_mhi, n_bias=args.n_bias, mu_mode=args.mu_mode,
                    fast_grids=args.fast_grids, z_lens=args.z_lens, seed=args.seed, progress=say)
    out = Path(args.out)
    say(f"[calibrate] wrote {out / 'calibration.md'} and {out / 'calibration.json'}")
    return 0
