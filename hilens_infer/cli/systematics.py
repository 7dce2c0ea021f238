"""``hilens systematics``: one source behind several lens models, side by side, and their mixture.

    hilens systematics SOURCE --lens MODEL1 MODEL2 ... | @CLUSTER [--labels L1 L2 ...] --out DIR [--n 8000]
                       [--z-lens Z] [--mock-log-mhi 9.8] [--mock-model 0] [--weights W1 W2 ...]
                       [--image-weights auto|none|CATALOGUE] [--fast-grids] [--json]

Writes DIR/mu_mhi_models.png (all models on shared axes, then a panel per model), comparison.txt /
comparison.json (per model: team, method, source position and rms, supported mass range, mu_HI at log M_HI
8.5 ... 10.5, validation; across models: spread, outliers; the mock's posterior with each model alone and with the
mixture under equal, inferred, image-set and user weights), emulator_<label>.json and the simulations
(resumable chunk files).
"""
from __future__ import annotations

from ._paths import emulator_draws, finite_float, int_at_least, output_dir

import json


def register(sub) -> None:
    """Add the ``systematics`` command."""
    p = sub.add_parser(
        "systematics", help="lens-model systematics: emulators per lens model side by side, and their mixture",
        description="Simulate one source behind two or more lens models (Lenstool best.par, best.par#K "
                    "realisations, HFF 'X.fits,Y.fits' maps of any team, analytic specs), fit and validate one "
                    "emulator each, draw mu_HI(M_HI) per model side by side, and reconstruct a mock detection "
                    "with each model alone and with their mixture (METHOD.md 'Inference').")
    p.add_argument("source", metavar="SOURCE", help="source TOML file or stem (models/sources)")
    p.add_argument("--lens", required=True, nargs="+", metavar="MODEL",
                   help="two or more lens models: lens-catalogue names (hilens lens list), @CLUSTER for every "
                        "model of a cluster (e.g. @abells1063), best.par[#K], X.fits,Y.fits, analytic specs")
    p.add_argument("--labels", nargs="+", default=None, help="names of the models (default from the specs)")
    p.add_argument("--z-lens", type=finite_float("--z-lens", 0.0, lo_open=True), default=None,
                   help="lens redshift (HFF maps, analytic specs)")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder")
    p.add_argument("--n", type=emulator_draws("--n"), default=8000,
                   help="draws per lens model (default 8000: on the CATS models 6000 "
                   "fitted draws pass the PIT/quantile validation, 1600 do not)")
    p.add_argument("--prior", default="uniform:8,11", help="simulation log M_HI prior (default uniform:8,11)")
    p.add_argument("--recon-prior", default="loguniform:8,11", help="reconstruction prior (default loguniform:8,11)")
    p.add_argument("--mock-log-mhi", type=finite_float("--mock-log-mhi"), default=9.8,
                   help="true log10 M_HI of the mock (default 9.8)")
    p.add_argument("--mock-model", type=int_at_least(0, "--mock-model"), default=0,
                   help="index of the lens model the mock is traced through")
    p.add_argument("--sigma-frac", type=finite_float("--sigma-frac", 0.0, lo_open=True), default=0.2,
                   help="sigma_S / S_HI of the mock (default 0.2: S/N 5)")
    p.add_argument("--weights", type=finite_float("--weights", 0.0), nargs="+", default=None, metavar="W",
                   help="user lens-model weights, one per model (normalised): an extra mixture beside equal and "
                        "inferred weights")
    p.add_argument("--inferred", choices=("exact", "nuts"), default="exact",
                   help="inferred (Dirichlet) weights: exact for one source (the equal-weight posterior and weight "
                        "means (1 + P_k)/(K + 1), default) or sampled with NUTS")
    p.add_argument("--image-weights", default="auto", metavar="auto|none|CATALOGUE",
                   help="weights from each model's reproduction of one common image set (auto: the cluster's "
                        "default set; a catalogue path; none: skip)")
    p.add_argument("--fast-grids", action="store_true",
                   help="relaxed thin-disk ray-tracer rule (raytrace.FAST_GRID_SETTINGS)")
    p.add_argument("--direct", action="store_true",
                   help="trace Lenstool / multi-plane models ray by ray instead of through their cached deflection "
                        "table (the default; lens/tabulated.py)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print comparison.json instead of the table")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run :func:`hilens_infer.workflows.run_systematics` and print its table."""
    from ..workflows import run_systematics

    res = run_systematics(args.source, args.lens, args.labels, out_dir=args.out, image_set=args.image_weights,
                          fast_grids=args.fast_grids, direct=args.direct, n=args.n, prior=args.prior,
                          weights=args.weights, inferred=args.inferred, recon_prior=args.recon_prior,
                          z_lens=args.z_lens, mock_log_mhi=args.mock_log_mhi, mock_model=args.mock_model,
                          sigma_frac=args.sigma_frac, seed=args.seed, progress=print)
    print(json.dumps(res.to_dict(), indent=1, default=float) if args.json else res.table())
    print(f"figure: {res.figure}")
    return 0
