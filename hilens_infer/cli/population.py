"""``hilens population``: the HI-stellar mass relation of a lensed sample (:mod:`hilens_infer.population`).

Examples::

    hilens population fit TABLE.csv --out pop.nc --json
    hilens population simulate --lens demo-cluster --n-sources 40 --relation 9.4,0.6,0.3 --out mock/
    hilens population forecast mock/table.csv --hours 50,200 --targets-n 10,40 --out fc/

``fit`` reads the table (columns: :mod:`hilens_infer.population.table`), fits the hierarchical model and writes
the InferenceData (netCDF), ``--plots DIR`` the corner plot and the relation figure; ``--json`` prints
``alpha_median``, ``alpha_lo68``, ``alpha_hi68``, ``alpha_lo95``, ``alpha_hi95`` and the same for beta and sigma.
The netCDF holds ``log_likelihood`` and ``posterior_predictive`` groups (``az.loo``, ``az.compare``,
``az.plot_ppc``); ``--hyperpriors relation=calette2018`` fits under a published relation.
``simulate`` builds a mock sample end to end (simulations + emulators per position, fresh ray-traced truths,
noisy fluxes) and writes ``table.csv``, ``truth.json`` and ``emulators/``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from ._paths import emulator_draws, finite_float, int_at_least, output_dir, output_file


def _relation(text: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--relation: ALPHA,BETA,SIGMA[,GAMMA] numbers expected, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--relation: ALPHA,BETA,SIGMA[,GAMMA] must be finite numbers, got {text!r}")
    if len(vals) not in (3, 4) or vals[2] < 0:
        raise argparse.ArgumentTypeError(f"--relation: ALPHA,BETA,SIGMA[,GAMMA] with SIGMA >= 0, got {text!r}")
    return vals


def _positive_list(what: str, cast=float):
    """argparse type: comma-separated positive finite numbers (``cast`` each), refused while parsing."""
    def parse(text: str) -> list:
        try:
            vals = [cast(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}: comma-separated numbers expected, got {text!r}") from None
        if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
            raise argparse.ArgumentTypeError(f"{what}: positive finite numbers expected, got {text!r}")
        return vals
    return parse


def _positions(text: str) -> tuple:
    try:
        pts = tuple(tuple(float(v) for v in p.split(",")) for p in text.split(";") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--positions: 'X,Y;X,Y;...' arcsec expected, got {text!r}")
    if not pts or any(len(p) != 2 for p in pts):
        raise argparse.ArgumentTypeError(f"--positions: 'X,Y;X,Y;...' arcsec expected, got {text!r}")
    return pts


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``population`` command group (``fit``, ``simulate``, ``forecast``); returns its parser."""
    p = subparsers.add_parser("population", help="population inference: the HI-stellar mass relation of a sample",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="population_command", metavar="SUBCOMMAND")

    f = sub.add_parser("fit", help="fit the HI-stellar mass relation to a population table")
    f.add_argument("table", help="population CSV (source, emulators, flux_jyhz, sigma_jyhz, upper_limit, "
                                 "log_mstar_im, err_log_mstar_im, mu_im, err_mu_im, z[, weights])")
    f.add_argument("--out", required=True, type=output_file(".nc"), help="posterior netCDF file (.nc)")
    f.add_argument("--hyperpriors", default=None,
                   help="e.g. 'alpha=9.45,1;beta=0.57,0.5;sigma=0.5' (default: centred on Papastergis+2012); "
                        "'relation=NAME[;...]' centres them on maddox2015, calette2018 or brown2017 (for az.compare "
                        "of fits under each relation: docs/inference-files.md)")
    f.add_argument("--fit-gamma", action="store_true", help="also fit gamma (log M_HI term in log10(1+z))")
    f.add_argument("--parametrisation", choices=("marginal", "noncentred"), default="marginal")
    f.add_argument("--warmup", type=int_at_least(1, "--warmup"), default=1000)
    f.add_argument("--samples", type=int_at_least(1, "--samples"), default=1000)
    f.add_argument("--chains", type=int_at_least(1, "--chains"), default=2)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--plots", type=output_dir("--plots"), default=None,
                   help="folder for corner.png and relation.png")
    f.add_argument("--json", action="store_true", help="print the population summary as JSON")
    f.set_defaults(func=run_fit)

    s = sub.add_parser("simulate", help="build a mock population behind a lens model, end to end")
    s.add_argument("--lens", required=True, help="lens model (any spec load_lens accepts, e.g. demo-cluster)")
    s.add_argument("--n-sources", type=int_at_least(1, "--n-sources"), required=True)
    s.add_argument("--relation", type=_relation, required=True, help="ALPHA,BETA,SIGMA[,GAMMA] (log M* pivot 10)")
    s.add_argument("--out", required=True, type=output_dir(), help="output folder")
    noise = s.add_mutually_exclusive_group()
    noise.add_argument("--snr", type=finite_float("--snr", 0.0, lo_open=True), default=5.0,
                       help="S/N at the hyperprior-mean relation (default 5)")
    noise.add_argument("--hours", type=finite_float("--hours", 0.0, lo_open=True), default=None,
                       help="MeerKAT hours per source (noise from --band)")
    s.add_argument("--band", choices=("uhf", "l"), default="uhf")
    s.add_argument("--z", type=finite_float("--z", 0.0, lo_open=True), default=1.0,
                   help="source redshift (default 1.0)")
    s.add_argument("--positions", type=_positions, default=None,
                   help="source-plane positions 'X,Y;X,Y' [arcsec, lens frame] (default 4 at 3-14 arcsec)")
    s.add_argument("--draws", type=emulator_draws("--draws"), default=1500,
                   help="ray-traced draws per position for its emulator")
    s.add_argument("--limit-nsigma", type=finite_float("--limit-nsigma", 0.0, lo_open=True), default=None,
                   help="publish S0 < N sigma as upper limits at N sigma (default: forced fluxes for all)")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=run_simulate)

    fc = sub.add_parser("forecast", help="expected 68 %% widths of alpha, beta, sigma vs hours and targets")
    fc.add_argument("targets", help="target list as a population table (flux columns ignored)")
    fc.add_argument("--hours", required=True, type=_positive_list("--hours"),
                    help="total hours, comma-separated (e.g. 50,100,200)")
    fc.add_argument("--targets-n", default=None, type=_positive_list("--targets-n", int),
                    help="numbers of targets (first N of the list), e.g. 10,20,40")
    fc.add_argument("--band", choices=("uhf", "l"), default="uhf")
    fc.add_argument("--relation", type=_relation, default=None, help="assumed ALPHA,BETA,SIGMA (default "
                                                                     "hyperprior means, sigma 0.3)")
    fc.add_argument("--repeats", type=int_at_least(1, "--repeats"), default=4,
                    help="mock realisations per point (default 4)")
    fc.add_argument("--limit-nsigma", type=finite_float("--limit-nsigma", 0.0, lo_open=True), default=3.0)
    fc.add_argument("--seed", type=int, default=0)
    fc.add_argument("--out", required=True, type=output_dir(), help="folder for forecast.json and forecast.png")
    fc.set_defaults(func=run_forecast)
    p.set_defaults(func=lambda a: (p.print_help(), 1)[1])
    return p


def run_fit(args) -> int:
    """``hilens population fit``."""
    from ..infer.summary import save_posterior
    from ..population import fit_population, parse_hyperpriors, population_json, read_population_table

    sample = read_population_table(args.table)
    hyper = parse_hyperpriors(args.hyperpriors)
    idata = fit_population(sample, hyper, fit_gamma=args.fit_gamma, num_warmup=args.warmup,
                           num_samples=args.samples, num_chains=args.chains, seed=args.seed,
                           parametrisation=args.parametrisation)
    save_posterior(idata, args.out)
    if args.plots:
        from pathlib import Path

        import matplotlib.pyplot as plt

        from ..plots.population import plot_population_corner, plot_relation

        for name, fig in (("corner.png", plot_population_corner(idata)), ("relation.png", plot_relation(idata))):
            fig.savefig(Path(args.plots) / name, dpi=110)
            plt.close(fig)
    j = population_json(idata)
    if args.json:
        print(json.dumps(j, indent=1))
    else:
        for k in ("alpha", "beta", "sigma", "gamma"):
            if f"{k}_median" in j:
                print(f"{k:6s} {j[k + '_median']:.3f}  68% [{j[k + '_lo68']:.3f}, {j[k + '_hi68']:.3f}]  "
                      f"95% [{j[k + '_lo95']:.3f}, {j[k + '_hi95']:.3f}]")
        print(f"{j['n_sources']} sources, {j['n_divergent']} divergent transitions; posterior: {args.out}")
    return 0


def run_simulate(args) -> int:
    """``hilens population simulate``."""
    from ..population.simulate import DEFAULT_POSITIONS, simulate_population

    r = simulate_population(args.lens, args.n_sources, args.relation, args.out, z=args.z,
                            snr=None if args.hours is not None else args.snr, hours=args.hours, band=args.band,
                            positions=args.positions or DEFAULT_POSITIONS, draws=args.draws,
                            limit_nsigma=args.limit_nsigma, seed=args.seed,
                            progress=lambda m: print(m, file=sys.stderr))
    s = r["sample"]
    print(f"wrote {r['table']} ({s.n} sources, {int(s.upper_limit.sum())} upper limits) and "
          f"{len(r['emulators'])} emulators; truth in truth.json")
    return 0


def run_forecast(args) -> int:
    """``hilens population forecast``."""
    from pathlib import Path

    from ..calibration.util import to_jsonable
    from ..outputs import write_text_atomic
    from ..population import read_population_table
    from ..plots.population import plot_forecast
    from ..population.forecast import forecast

    t = read_population_table(args.targets)
    hours = args.hours
    counts = args.targets_n
    r = forecast(t, hours, target_counts=counts, relation=args.relation, band=args.band, n_repeats=args.repeats,
                 limit_nsigma=args.limit_nsigma, seed=args.seed)
    out = Path(args.out)
    write_text_atomic(out / "forecast.json", json.dumps(to_jsonable(r), indent=1))
    import matplotlib.pyplot as plt

    fig = plot_forecast(r)
    fig.savefig(out / "forecast.png", dpi=110)
    plt.close(fig)
    print("n_targets hours  h/target  det.frac  w68(alpha) w68(beta) w68(sigma)")
    for row in r["rows"]:
        print(f"{row['n_targets']:9d} {row['hours_total']:6.1f} {row['hours_per_target']:8.2f}  "
              f"{row['detected_fraction']:7.2f}  {row['alpha_width68']:9.3f} {row['beta_width68']:9.3f} "
              f"{row['sigma_width68']:9.3f}")
    return 0
