"""``hilens emulate`` (fit / validate an emulator of p(log mu | log M_HI)) and ``hilens reconstruct``.

Command lines::

    hilens emulate SIMS... --out EMU.json            # fit (SimulationSet chunks of one source + lens model)
    hilens emulate validate EMU.json SIMS... [--figure PIT.png]
    hilens reconstruct (--emulators EMU... | --source SRC --lens MODEL...|@CLUSTER [--sim-draws N] [--sim-dir DIR])
                       [--weights w1,w2,...|--infer-weights] --flux S0 --sigma SIG
                       [--velocity-convention rest|optical|radio] [--upper-limit]
                       --prior mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR|loguniform:LO,HI
                       --out post.nc [--json] [--corner fig.png]

Fluxes: a plain number is Jy Hz; with a unit (quoted: ``--flux "40 mJy km/s"``) W m^-2, Jy Hz, Jy km/s, mJy km/s
(any astropy flux or flux-density x velocity unit), converted by :func:`hilens_infer.units.flux_to_jyhz` at the
emulators' z_source (velocity-integrated fluxes in ``--velocity-convention``, default rest). Masses log10 Msun.
With ``--upper-limit``, ``--flux`` is the flux limit (the observation is S0 < flux, e.g. 3 sigma).
``--source`` with ``--lens`` builds the emulators itself (:func:`hilens_infer.workflows.reconstruct.reconstruct_to_file`,
:func:`hilens_infer.calibration.prepare.emulators_for`:
``--sim-draws`` per model, log M_HI uniform over the prior's support within [6, 12], default ray-tracing
settings), keeping them in ``--sim-dir`` so that the next call with the same inputs starts at the sampler. ``register(subparsers)`` adds both commands; each sets
``func(args) -> int`` (0 ok, 1 emulator validation failed, 2 bad input). Convergence problems of
``reconstruct`` are printed as warnings on stderr (the posterior is still written).
"""
from __future__ import annotations

from ._paths import emulator_draws, flux_value, output_dir, output_file

import json
import sys
import warnings
from pathlib import Path

from ..errors import HilensError, InputError
from ..units import VELOCITY_CONVENTIONS

__all__ = ["register"]


def register(subparsers) -> None:
    """Add the ``emulate`` and ``reconstruct`` sub-commands to an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "emulate", help="fit (or validate) an emulator of p(log mu | log M_HI) from SimulationSets",
        description="Fit: hilens emulate SIMS... --out EMU.json.  Validate: hilens emulate validate EMU.json SIMS... "
                    "[--figure PIT.png] (PIT KS p-values and 16/50/84 % quantile differences per mass bin).")
    p.add_argument("items", nargs="+", metavar="SIMS",
                   help="SimulationSet netCDF chunks of one source and lens model; or 'validate EMU SIMS...'")
    p.add_argument("--out", type=output_file(".json"), help="emulator JSON to write (fit)")
    p.add_argument("--n-components", type=int, default=5, help="Gaussian mixture components (default 5)")
    p.add_argument("--n-knots", type=int, default=4, help="interior B-spline knots in log M_HI (default 4)")
    p.add_argument("--smooth", type=float, default=1e-3, help="second-difference penalty weight (default 1e-3)")
    p.add_argument("--adam-steps", type=int, default=1500)
    p.add_argument("--lbfgs-steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="seed of the initial coefficients (fits are deterministic)")
    p.add_argument("--figure", type=output_file(what="--figure"), help="PIT histogram PNG (validate)")
    p.add_argument("--bins", type=int, default=5, help="mass bins for validation (default 5)")
    p.add_argument("--tolerance", type=float, default=0.02, help="quantile tolerance in dex (validate; default 0.02)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_emulate)

    r = subparsers.add_parser(
        "reconstruct", help="posterior of the intrinsic HI mass from a lensed 21-cm flux",
        description="Infer log10 M_HI from a lensed flux S0 +- sigma (Jy Hz; or W m^-2, Jy km/s, mJy km/s) with lens-model emulators "
                    "(METHOD.md 'Inference'); writes ArviZ InferenceData (netCDF).")
    r.add_argument("--emulators", nargs="+", metavar="EMU",
                   help="emulator JSON files, one per lens model (or --source and --lens instead)")
    r.add_argument("--source", help="instead of --emulators: the source (name or TOML) whose ensembles and "
                                    "emulators are built (or reused from --sim-dir) for every --lens model")
    r.add_argument("--lens", nargs="+", metavar="MODEL",
                   help="with --source: lens models, @CLUSTER for every model of a cluster")
    r.add_argument("--sim-draws", type=emulator_draws("--sim-draws"), default=2000,
                   help="with --source: simulated draws per lens model (default 2000)")
    r.add_argument("--sim-dir", type=output_dir("--sim-dir"), default=None,
                   help="with --source: folder of the simulations and emulators, reused by later calls with the "
                        "same inputs (default: reconstruct_emulators/ beside --out)")
    w = r.add_mutually_exclusive_group()
    w.add_argument("--weights", help="lens-model weights w1,w2,... summing to 1 (default equal)")
    w.add_argument("--infer-weights", action="store_true", help="infer the weights (Dirichlet(1) prior)")
    r.add_argument("--flux", type=flux_value("--flux"), required=True,
                   help="measured lensed flux S0 (the limit with --upper-limit): a plain number is Jy Hz; or with a "
                        "unit, quoted: '3e-20 W m^-2', '0.04 Jy km/s', '40 mJy km/s'")
    r.add_argument("--sigma", type=flux_value("--sigma"), required=True,
                   help="flux noise sigma_S, same forms as --flux (a plain number is Jy Hz)")
    r.add_argument("--velocity-convention", choices=VELOCITY_CONVENTIONS, default="rest",
                   help="velocity of a Jy km/s flux: rest (source-frame width: S[Jy Hz] = S[Jy km/s] nu_obs / c, "
                        "default), optical (observer-frame cz: / (1+z) more) or radio (nu_HI / c); Meyer et al. "
                        "2017, PASA 34, e052")
    r.add_argument("--upper-limit", action="store_true", help="non-detection: S0 < --flux (censored likelihood)")
    r.add_argument("--prior", required=True,
                   help="mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR (Maddox 2015 relation) or loguniform:LO,HI (log10 Msun)")
    r.add_argument("--out", required=True, type=output_file(".nc"), help="posterior netCDF to write")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--corner", type=output_file(what="--corner"), help="corner plot PNG of log M_HI, log mu and flux")
    r.add_argument("--engine", choices=("auto", "nuts", "quadrature"), default="auto",
                   help="quadrature: independent draws of the exact posterior on a grid (fixed weights); nuts: NumPyro "
                        "NUTS; auto (default): quadrature unless --infer-weights")
    r.add_argument("--chains", type=int, default=4, help="chains (quadrature: groups of independent draws)")
    r.add_argument("--warmup", type=int, default=1000, help="NUTS warmup steps per chain")
    r.add_argument("--samples", type=int, default=1000, help="draws per chain")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--target-accept", type=float, default=0.85)
    r.set_defaults(func=_cmd_reconstruct)


def _err(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def _cmd_emulate(args) -> int:
    items = list(args.items)
    try:
        if items[0] == "validate":
            if len(items) < 3:
                return _err("usage: hilens emulate validate EMU.json SIMS... [--figure PIT.png]")
            return _validate(items[1], items[2:], args)
        if items[0] == "fit":
            items = items[1:]
        if not items:
            return _err("no SimulationSet given")
        if not args.out:
            return _err("--out EMU.json is required to fit an emulator")
        return _fit(items, args)
    except HilensError as exc:
        return _err(str(exc))


def _fit(paths, args) -> int:
    from ..emulator import EmulatorConfig
    from ..workflows.emulate import fit_emulator_file

    cfg = EmulatorConfig(n_components=args.n_components, n_knots=args.n_knots, smooth=args.smooth,
                         adam_steps=args.adam_steps, lbfgs_steps=args.lbfgs_steps, seed=args.seed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, info = fit_emulator_file(paths, cfg, args.out)
    for w in caught:
        print(f"warning: {w.category.__name__}: {w.message}", file=sys.stderr)
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for k, v in info.items():
            print(f"{k}: {v}")
    return 0


def _validate(emu_path, sims, args) -> int:
    from ..workflows.emulate import validate_emulator_file

    emu, val = validate_emulator_file(emu_path, sims, n_bins=args.bins, figure=args.figure)
    ok = val.passed(tol_dex=args.tolerance)
    if args.json:
        d = val.to_dict()
        d["passed"] = ok
        d["tolerance_dex"] = args.tolerance
        print(json.dumps(d, indent=1))
    else:
        print(f"emulator {emu_path} ({emu.source} / {emu.lens_model}) on {len(sims)} file(s)")
        print(val.table())
        print(f"min KS p-value: {float(min(val.ks_pvalue)):.4f}; max |quantile difference|: {val.max_abs_diff:.4f} dex "
              f"(tolerance {args.tolerance} dex): {'PASS' if ok else 'FAIL'}")
        if args.figure:
            print(f"PIT figure: {args.figure}")
    return 0 if ok else 1


def _cmd_reconstruct(args) -> int:
    try:
        return _reconstruct(args)
    except HilensError as exc:
        return _err(str(exc))


def _reconstruct(args) -> int:
    from ..workflows.reconstruct import reconstruct_to_file

    weights = None
    if args.weights:
        try:
            weights = [float(v) for v in args.weights.split(",")]
        except ValueError:
            raise InputError(f"--weights must be comma-separated numbers, got {args.weights!r}") from None
    out, caught = reconstruct_to_file(
        args.flux, args.sigma, args.prior, args.out, emulators=args.emulators, source=args.source,
        lens_specs=args.lens, sim_draws=args.sim_draws, sim_dir=args.sim_dir, weights=weights,
        infer_weights=args.infer_weights, upper_limit=args.upper_limit, velocity_convention=args.velocity_convention,
        num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples, seed=args.seed,
        target_accept_prob=args.target_accept, engine=args.engine, corner=args.corner,
        progress=lambda m: print(m, file=sys.stderr))
    for w in caught:
        print(f"warning: {w.category.__name__}: {w.message}", file=sys.stderr)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for k, v in out.items():
            if k == "model_probabilities":
                v = ", ".join(f"{m}={p:.4f}" for m, p in v.items())
            elif isinstance(v, float):
                v = f"{v:.4f}"
            print(f"{k}: {v}")
    return 0
