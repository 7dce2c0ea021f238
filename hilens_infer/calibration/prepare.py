"""Simulate + fit: the emulator a calibration study needs (:func:`prepare_emulator`: simulate draws of a source
behind a lens model, fit the emulator on most of them and validate it on the rest). Imports errors, simulate and
emulator (lazily); no other calibration submodule.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..errors import InputError
from ..simulate import SimulationConfig


def prepare_emulator(source, lens_spec: str, *, n: int = 3000, prior: str = "uniform:8,11", seed: int = 0,
                     holdout: float = 0.2, z_lens: float | None = None, out_dir=None, config: SimulationConfig | None = None,
                     emulator_config=None, progress: Callable | None = None) -> dict:
    """Simulate ``n`` draws of ``source`` behind ``lens_spec`` (uniform log M_HI prior), fit the emulator on the
    first 1 - ``holdout`` of them and validate it on the rest (PIT + quantiles).

    ``out_dir``: write the chunk files there (resumable, :func:`hilens_infer.simulate.simulate_to_dir`);
    otherwise simulate in memory. Returns ``ensemble`` (xarray Dataset), ``emulator``, ``validation``
    (EmulatorValidation), ``config`` and ``timings`` [s].
    """
    from ..emulator import fit_emulator, min_simulated_draws, validate_emulator
    from ..simulate import open_ensemble, simulate, simulate_to_dir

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
