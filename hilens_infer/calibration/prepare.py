"""Simulate + fit: the emulator a calibration study needs (:func:`prepare_emulator`: simulate draws of a source
behind a lens model, fit the emulator on most of them and validate it on the rest). It uses no other calibration submodule.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..emulator import Emulator, fit_emulator, min_simulated_draws, validate_emulator
from ..errors import HilensError, InputError
from ..lens.registry import expand_lens_specs
from ..simulate import SimulationConfig, config_hash, lens_tag, open_ensemble, simulate, simulate_to_dir
from ..sources import load_source


def prepare_emulator(source, lens_spec: str, *, n: int = 3000, prior: str = "uniform:8,11", seed: int = 0,
                     holdout: float = 0.2, z_lens: float | None = None, out_dir=None, config: SimulationConfig | None = None,
                     emulator_config=None, progress: Callable | None = None) -> dict:
    """Simulate ``n`` draws of ``source`` behind ``lens_spec`` (uniform log M_HI prior), fit the emulator on the
    first 1 - ``holdout`` of them and validate it on the rest (PIT + quantiles).

    ``out_dir``: write the chunk files there (resumable, :func:`hilens_infer.simulate.simulate_to_dir`);
    otherwise simulate in memory. Returns ``ensemble`` (xarray Dataset), ``emulator``, ``validation``
    (EmulatorValidation), ``config`` and ``timings`` [s].
    """
    say = progress or (lambda m: None)
    if not 0.0 < float(holdout) < 1.0:
        raise InputError(f"holdout must lie in (0, 1), got {holdout!r}")
    cfg = config or SimulationConfig(n=int(n), prior=prior, chunk=min(int(n), 1000), seed=int(seed))
    need = min_simulated_draws(holdout, getattr(emulator_config, "n_components", None))
    if int(cfg.n) < need:          # refused before anything is traced, not by fit_emulator afterwards
        raise InputError(f"n = {cfg.n} draws are too few: the emulator fit needs >= {need} simulated draws "
                         f"({need - int(round(need * float(holdout)))} fitted after {holdout:g} are held out for "
                         f"the validation)")
    t0 = time.perf_counter()
    if out_dir is not None:
        res = simulate_to_dir(source, lens_spec, cfg, out_dir, z_lens=z_lens, resume=True)
        ds = open_ensemble(res.paths)
    else:
        ds = simulate(source, lens_spec, cfg, z_lens=z_lens)
    t_sim = time.perf_counter() - t0
    say(f"simulated {ds.sizes['draw']} draws in {t_sim:.1f} s")
    n_all = ds.sizes["draw"]
    n_tr = int(round(n_all * (1 - float(holdout))))
    if not 0 < n_tr < n_all:
        raise InputError(f"holdout {holdout} leaves no training or no held-out draws of {n_all}")
    t0 = time.perf_counter()
    emu = fit_emulator(ds.isel(draw=slice(0, n_tr)), emulator_config)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    val = validate_emulator(emu, ds.isel(draw=slice(n_tr, n_all)))
    t_val = time.perf_counter() - t0
    say(f"emulator fitted in {t_fit:.1f} s, validated in {t_val:.1f} s: max |dq| = {val.max_abs_diff:.4f} dex, "
        f"min KS p = {np.nanmin(val.ks_pvalue):.3f}")
    return {"ensemble": ds, "emulator": emu, "validation": val, "config": cfg, "n_train": n_tr,
            "timings": {"simulate_s": t_sim, "fit_s": t_fit, "validate_s": t_val}}


def emulators_for(source, lens_specs, work_dir, *, n: int = 2000, prior: str = "uniform:8,11", seed: int = 0,
                  z_lens: float | None = None, config: SimulationConfig | None = None, emulator_config=None,
                  progress: Callable | None = None) -> list:
    """One emulator per lens model of ``source``, simulated and fitted where missing, reused where present: what
    ``hilens reconstruct --source SRC --lens @CLUSTER`` needs (issue 24 item 6).

    ``lens_specs``: lens specs or ``@CLUSTER`` (every model of that cluster, :func:`~hilens_infer.lens.registry.
    expand_lens_specs`); ``work_dir``: folder of the chunks (``sims/<tag>/``, resumable) and emulators
    (``<source>__<tag>.json``), keyed by :func:`hilens_infer.simulate.chunk.config_hash` (source record, lens,
    prior, n, seed, settings, cosmology): a later call with the same inputs loads the emulator instead of
    simulating again, one with other inputs writes a new file. ``n`` draws per model, log M_HI ~ ``prior``
    (:func:`prepare_emulator`; 20 % held out for its validation, reported by ``progress``). Returns a list of
    (lens spec, Emulator, path).
    """
    say = progress or (lambda m: None)
    src = load_source(source)
    specs = expand_lens_specs(lens_specs)
    if not specs:
        raise InputError("lens_specs: no lens model given")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    out = []
    for spec in specs:
        cfg = config or SimulationConfig(n=int(n), prior=prior, chunk=min(int(n), 1000), seed=int(seed))
        key = config_hash(src, spec, z_lens, cfg, None)
        tag = lens_tag(spec)
        path = work / f"{src.name}__{tag}__{key}.json"
        if path.is_file():
            try:
                emu = Emulator.load(path)
                say(f"{spec}: emulator {path.name} reused")
                out.append((spec, emu, path))
                continue
            except HilensError as exc:  # a damaged file: simulate and fit again
                say(f"{spec}: {path.name} unreadable ({exc}); fitting again")
        say(f"{spec}: simulating {cfg.n} draws of {src.name} and fitting the emulator")
        res = prepare_emulator(src, spec, config=cfg, z_lens=z_lens, out_dir=work / "sims" / f"{tag}__{key}",
                               emulator_config=emulator_config, progress=lambda m, s=spec: say(f"{s}: {m}"))
        out.append((spec, res["emulator"], res["emulator"].save(path)))
    return out
