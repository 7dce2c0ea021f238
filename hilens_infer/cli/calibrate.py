"""``hilens calibrate``: simulation-based calibration, bias experiment and relative-uncertainty curves.

    hilens calibrate SOURCE... --lens MODEL... --out DIR [--emulator EMU.json...] [--studies sbc,bias,curves]
                     [--n-sbc 1000] [--engine quadrature|nuts] [--bias-log-mhi 9.8] [--n-bias 1000]

Without ``--emulator`` each (source, lens model) is simulated first (``--n-sim`` draws, uniform prior,
chunk files in DIR/simulations) and its emulator fitted and validated. Mocks always use FRESH ray-traced
disks (:mod:`hilens_infer.calibration`). Writes ``calibration.json``, ``calibration.md`` (tables) and
figures (``sbc_<source>.png``, ``curves_<source>.png``) to DIR.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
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
    """Run the requested studies and write the tables and figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .. import calibration as C
    from ..emulator import load_emulator
    from ..infer import parse_prior
    from ..plots.calibration import plot_relative_uncertainty, plot_sbc
    from ..raytrace import FAST_GRID_SETTINGS, GridSettings
    from ..simulate import ForwardModel, SimulationConfig, lens_tag
    from ..sources import load_source

    from ..lens.registry import expand_lens_specs

    args.lens = expand_lens_specs(args.lens)
    studies = {s.strip() for s in args.studies.split(",") if s.strip()}
    bad = studies - {"sbc", "bias", "curves"}
    if bad:
        raise InputError(f"--studies: unknown {sorted(bad)} (use sbc, bias, curves)")
    if args.emulator and len(args.sources) != 1:
        raise InputError("--emulator needs exactly one SOURCE")
    if args.emulator and len(args.emulator) != len(args.lens):
        raise InputError(f"--emulator: {len(args.emulator)} file(s) for {len(args.lens)} --lens model(s)")
    weights = [float(v) for v in args.weights.split(",")] if args.weights else None
    prior = parse_prior(args.prior)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = FAST_GRID_SETTINGS if args.fast_grids else GridSettings()
    say = lambda m: print(m, flush=True)  # noqa: E731
    report = {"prior": prior.describe(), "studies": sorted(studies), "sources": {}}
    md = ["# hilens calibrate", ""]
    bias_rows = []
    for sname in args.sources:
        src = load_source(sname)
        emus, fwds = [], []
        val = {}
        for j, lens in enumerate(args.lens):
            cfg = SimulationConfig(n=int(args.n_sim), prior=args.sim_prior, chunk=min(int(args.n_sim), 1000),
                                   seed=int(args.seed), settings=settings)
            if args.emulator:
                emu = load_emulator(args.emulator[j])
                if emu.source and emu.source != src.name:
                    raise InputError(f"emulator {args.emulator[j]} is for source {emu.source!r}, not {src.name!r}")
            else:
                say(f"[calibrate] {src.name} / {lens}: simulate {args.n_sim} draws and fit the emulator")
                r = C.prepare_emulator(src, lens, config=cfg, z_lens=args.z_lens, out_dir=out / "simulations",
                                       progress=lambda m: say("    " + m))
                emu = r["emulator"]
                emu.save(out / f"emulator_{src.name}__{lens_tag(lens)}.json")
                val[lens] = {"max_abs_quantile_diff_dex": r["validation"].max_abs_diff,
                             "ks_pvalue": r["validation"].ks_pvalue.tolist()}
            emus.append(emu)
            fwds.append(ForwardModel(src, lens, cfg, z_lens=args.z_lens))
        rep: dict = {"emulator_validation": val}
        md += [f"## {src.name}", ""]
        if "sbc" in studies:
            sbc = C.run_sbc(fwds, emus, prior, int(args.n_sbc), weights=weights, sigma_jyhz=args.sigma,
                            snr_ref=args.snr_ref, engine=args.engine, seed=int(args.seed), progress=say)
            fig = plot_sbc(sbc, title=f"{src.name}: SBC, {sbc.n} fresh mocks")
            fig.savefig(out / f"sbc_{src.name}.png", dpi=110)
            plt.close(fig)
            rep["sbc"] = sbc.to_dict(arrays=True)
            md += ["```", sbc.table(), "```", "", f"![SBC](sbc_{src.name}.png)", ""]
        if "bias" in studies:
            for j, lens in enumerate(args.lens):
                for x0 in args.bias_log_mhi:
                    b = C.bias_experiment(fwds[j], emus[j], float(x0), prior, int(args.n_bias), mu_mode=args.mu_mode,
                                          engine=args.engine, seed=int(args.seed))
                    bias_rows.append(b)
                    say(f"[calibrate] bias {b.name} at {x0}: mean recovered {b.mean_recovered:.3f} "
                        f"(bias {b.bias:+.3f} dex), in 68/95 %: {b.coverage['68']['fraction']:.3f}/"
                        f"{b.coverage['95']['fraction']:.3f}")
            rep["bias"] = [b.row() for b in bias_rows if b.name.startswith(src.name + " /")]
        if "curves" in studies:
            cur = C.relative_uncertainty_curves(emus, prior, weights=weights)
            fig = plot_relative_uncertainty(cur, title=src.name)
            fig.savefig(out / f"curves_{src.name}.png", dpi=110)
            plt.close(fig)
            rep["curves"] = cur
            md += [f"![relative uncertainty](curves_{src.name}.png)", ""]
        report["sources"][src.name] = rep
    if bias_rows:
        md += ["## Bias experiment", "", C.bias_table(bias_rows), ""]
    (out / "calibration.json").write_text(json.dumps(C.to_jsonable(report), indent=1))
    (out / "calibration.md").write_text("\n".join(md))
    say(f"[calibrate] wrote {out / 'calibration.md'} and {out / 'calibration.json'}")
    return 0
