"""``hilens calibrate`` as one call: :func:`run_calibration` runs the coverage (SBC), bias and relative-uncertainty
studies of :mod:`hilens_infer.calibration` for each source and lens model and writes their tables and figures."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable, Sequence

from ..calibration import (bias_experiment, bias_table, prepare_emulator, relative_uncertainty_curves, run_sbc,
                           to_jsonable)
from ..emulator import load_emulator
from ..errors import InputError
from ..infer import parse_prior
from ..lens.registry import expand_lens_specs
from ..plots import plot_relative_uncertainty, plot_sbc, save_figure
from ..raytrace import FAST_GRID_SETTINGS, GridSettings
from ..simulate import ForwardModel, SimulationConfig, lens_tag
from ..sources import load_source

__all__ = ["run_calibration"]

_STUDIES = ("sbc", "bias", "curves")


def run_calibration(sources: Sequence[str], lens_specs: Sequence[str], out_dir, *,
                    emulators: Sequence[str] | None = None, weights: Sequence[float] | None = None,
                    studies: str | Iterable[str] = "sbc,bias,curves", prior: str = "loguniform:8,11",
                    n_sim: int = 3000, sim_prior: str = "uniform:8,11", n_sbc: int = 1000,
                    engine: str = "quadrature", sigma_jyhz: float | None = None, snr_ref: float = 5.0,
                    bias_log_mhi: Sequence[float] = (9.8,), n_bias: int = 1000, mu_mode: str = "median",
                    fast_grids: bool = False, z_lens: float | None = None, seed: int = 0,
                    progress: Callable[[str], None] | None = None) -> dict:
    """Run the calibration ``studies`` for every source and write them to ``out_dir``; returns the report
    (what ``calibration.json`` holds, before :func:`hilens_infer.calibration.to_jsonable`).

    ``sources``: source names or TOML files; ``lens_specs``: lens specs (``@CLUSTER`` expanded,
    :func:`hilens_infer.lens.registry.expand_lens_specs`); ``emulators``: fitted emulator files, one per lens model
    (one source only), else each (source, lens model) is simulated (``n_sim`` draws from ``sim_prior``, chunk files
    in ``out_dir/simulations``), its emulator fitted, validated and saved as
    ``emulator_<source>__<lens tag>.json``. ``weights``: lens-model weights of the mixture (default equal).
    ``studies``: ``sbc``, ``bias``, ``curves`` (a comma-separated string or names). ``prior``: the reconstruction
    prior (:func:`hilens_infer.infer.parse_prior`; the SBC truths come from it). SBC: ``n_sbc`` fresh ray-traced
    mocks with noise ``sigma_jyhz`` [Jy Hz] (default the prior-median flux / ``snr_ref``),
    :func:`hilens_infer.calibration.run_sbc` with ``engine`` (``quadrature`` or ``nuts``). Bias: ``n_bias`` noise
    realisations at each true log10 M_HI [Msun] of ``bias_log_mhi`` (``mu_mode``:
    :func:`hilens_infer.calibration.bias_experiment`). Curves: Delta M_HI / <M_HI> versus S_HI
    (:func:`hilens_infer.calibration.relative_uncertainty_curves`). ``fast_grids``: the relaxed ray-tracer rule
    (:data:`hilens_infer.raytrace.FAST_GRID_SETTINGS`); ``z_lens``: lens redshift (HFF maps, analytic specs).

    Writes ``calibration.json``, ``calibration.md`` and the figures ``sbc_<source>.png`` and
    ``curves_<source>.png`` (dpi 110) to ``out_dir``; ``progress`` receives one line per step (prefixed ``"    "``
    inside a simulation and fit).
    """
    lens_specs = expand_lens_specs(lens_specs)
    if isinstance(studies, str):
        studies = studies.split(",")
    studies = {s.strip() for s in studies if s.strip()}
    bad = studies - set(_STUDIES)
    if bad:
        raise InputError(f"--studies: unknown {sorted(bad)} (use sbc, bias, curves)")
    if emulators and len(sources) != 1:
        raise InputError("--emulator needs exactly one SOURCE")
    if emulators and len(emulators) != len(lens_specs):
        raise InputError(f"--emulator: {len(emulators)} file(s) for {len(lens_specs)} --lens model(s)")
    prior = parse_prior(prior)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = FAST_GRID_SETTINGS if fast_grids else GridSettings()
    say = progress or (lambda m: None)
    report = {"prior": prior.describe(), "studies": sorted(studies), "sources": {}}
    md = ["# hilens calibrate", ""]
    bias_rows = []
    for sname in sources:
        src = load_source(sname)
        emus, fwds = [], []
        val = {}
        for j, lens in enumerate(lens_specs):
            cfg = SimulationConfig(n=int(n_sim), prior=sim_prior, chunk=min(int(n_sim), 1000),
                                   seed=int(seed), settings=settings)
            if emulators:
                emu = load_emulator(emulators[j])
                if emu.source and emu.source != src.name:
                    raise InputError(f"emulator {emulators[j]} is for source {emu.source!r}, not {src.name!r}")
            else:
                say(f"[calibrate] {src.name} / {lens}: simulate {n_sim} draws and fit the emulator")
                r = prepare_emulator(src, lens, config=cfg, z_lens=z_lens, out_dir=out / "simulations",
                                     progress=lambda m: say("    " + m))
                emu = r["emulator"]
                emu.save(out / f"emulator_{src.name}__{lens_tag(lens)}.json")
                val[lens] = {"max_abs_quantile_diff_dex": r["validation"].max_abs_diff,
                             "ks_pvalue": r["validation"].ks_pvalue.tolist()}
            emus.append(emu)
            fwds.append(ForwardModel(src, lens, cfg, z_lens=z_lens))
        rep: dict = {"emulator_validation": val}
        md += [f"## {src.name}", ""]
        if "sbc" in studies:
            sbc = run_sbc(fwds, emus, prior, int(n_sbc), weights=weights, sigma_jyhz=sigma_jyhz,
                          snr_ref=snr_ref, engine=engine, seed=int(seed), progress=say)
            fig = plot_sbc(sbc, title=f"{src.name}: SBC, {sbc.n} fresh mocks")
            save_figure(fig, out / f"sbc_{src.name}.png", dpi=110)
            rep["sbc"] = sbc.to_dict(arrays=True)
            md += ["```", sbc.table(), "```", "", f"![SBC](sbc_{src.name}.png)", ""]
        if "bias" in studies:
            for j, lens in enumerate(lens_specs):
                for x0 in bias_log_mhi:
                    b = bias_experiment(fwds[j], emus[j], float(x0), prior, int(n_bias), mu_mode=mu_mode,
                                        engine=engine, seed=int(seed))
                    bias_rows.append(b)
                    say(f"[calibrate] bias {b.name} at {x0}: mean recovered {b.mean_recovered:.3f} "
                        f"(bias {b.bias:+.3f} dex), in 68/95 %: {b.coverage['68']['fraction']:.3f}/"
                        f"{b.coverage['95']['fraction']:.3f}")
            rep["bias"] = [b.row() for b in bias_rows if b.name.startswith(src.name + " /")]
        if "curves" in studies:
            cur = relative_uncertainty_curves(emus, prior, weights=weights)
            fig = plot_relative_uncertainty(cur, title=src.name)
            save_figure(fig, out / f"curves_{src.name}.png", dpi=110)
            rep["curves"] = cur
            md += [f"![relative uncertainty](curves_{src.name}.png)", ""]
        report["sources"][src.name] = rep
    if bias_rows:
        md += ["## Bias experiment", "", bias_table(bias_rows), ""]
    (out / "calibration.json").write_text(json.dumps(to_jsonable(report), indent=1))
    (out / "calibration.md").write_text("\n".join(md))
    return report
