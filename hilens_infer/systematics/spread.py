"""mu_HI at fixed HI masses per lens model, and how the models of one cluster differ there.

Pure functions of fitted emulators (p(log10 mu | log10 M_HI), :mod:`hilens_infer.emulator`):

* :func:`mu_at_masses`: median and 68 % range of mu_HI at the table masses (:data:`TABLE_MASSES`), ``None``
  where a model's emulator does not reach (a map whose field supports smaller disks only,
  :mod:`hilens_infer.simulate.support`);
* :func:`cross_model_spread`: per mass, the spread of the models' medians (max/min ratio and the standard
  deviation of log10 mu, dex) and the models whose median lies outside the 68 % band of the others (the
  equal-weight mixture of the other models' p(log mu | log M_HI), the band a user who dropped that model would
  quote).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from ..emulator import mixture_on_grid, mixture_quantile

#: log10 M_HI [Msun] at which comparisons quote mu_HI (keys "8.5" ... "10.5" in comparison.json)
TABLE_MASSES = (8.5, 9.0, 9.5, 10.0, 10.5)


def mass_key(log_mhi: float) -> str:
    """The JSON key of a table mass: ``"8.5"``, ``"9.0"``, ..., ``"10.5"`` (one decimal)."""
    return f"{float(log_mhi):.1f}"


def _covers(emu, m: float) -> bool:
    lo, hi = emu.mhi_range
    return lo - 1e-9 <= m <= hi + 1e-9


def mu_at_masses(emu, masses: Sequence[float] = TABLE_MASSES) -> dict:
    """``{"mu_median_at", "mu_lo68_at", "mu_hi68_at"}``: each ``{mass_key: mu_HI or None}`` (16/50/84 % quantiles of
    the emulated p(log10 mu | log10 M_HI); None beyond the emulator's ``mhi_range``)."""
    out = {"mu_median_at": {}, "mu_lo68_at": {}, "mu_hi68_at": {}}
    inside = [float(m) for m in masses if _covers(emu, float(m))]
    q = {}
    if inside:
        arr = 10.0 ** np.asarray(emu.quantiles(jnp.asarray(inside), jnp.asarray([0.5, 0.16, 0.84])))
        q = {m: arr[i] for i, m in enumerate(inside)}
    for m in masses:
        k = mass_key(m)
        v = q.get(float(m))
        out["mu_median_at"][k] = None if v is None else float(v[0])
        out["mu_lo68_at"][k] = None if v is None else float(v[1])
        out["mu_hi68_at"][k] = None if v is None else float(v[2])
    return out


def mixture_quantiles(emulators: Sequence, log_mhi: float, q: Sequence[float], weights=None) -> np.ndarray:
    """Quantiles ``q`` of log10 mu under the mixture sum_k w_k p_k(log10 mu | log10 M_HI) (METHOD.md "Inference").

    The emulators' components are pooled into one Gaussian mixture with log weights log w_k + log pi_kj (the
    quadrature engine's :func:`~hilens_infer.emulator.mixture_on_grid`) and inverted by :func:`hilens_infer.emulator.mixture_quantile`.
    ``weights``: default equal.
    """
    from jax.scipy.special import ndtri

    emus = list(emulators)
    w = np.full(len(emus), 1.0 / len(emus)) if weights is None else np.asarray(weights, float) / np.sum(weights)
    lw, m, s = (a[0] for a in mixture_on_grid(emus, w, np.array([float(log_mhi)])))
    qa = np.atleast_1d(np.asarray(q, float))
    shape = (qa.size, lw.size)
    out = mixture_quantile(*(jnp.broadcast_to(jnp.asarray(v), shape) for v in (lw, m, s)), ndtri(jnp.asarray(qa)),
                           n_iter=30)
    return np.asarray(out)


def cross_model_spread(emulators: Mapping[str, object], masses: Sequence[float] = TABLE_MASSES) -> dict:
    """How the models differ at each table mass (module docstring).

    ``emulators``: {label: Emulator}. Returns ``{"spread": {mass_key: {"n_models", "median_min", "median_max",
    "ratio_max_min", "sd_log10_dex"}}, "outliers": {mass_key: [labels]}, "others_band": {mass_key: {label:
    [lo68, hi68]}}}``; a mass only some models reach uses those.
    """
    labels = list(emulators)
    spread, outliers, bands = {}, {}, {}
    for m in masses:
        k = mass_key(m)
        have = [lab for lab in labels if _covers(emulators[lab], float(m))]
        if not have:
            spread[k] = {"n_models": 0}
            outliers[k] = []
            continue
        med = {lab: float(np.asarray(emulators[lab].quantiles(jnp.asarray([float(m)]), jnp.asarray([0.5])))[0, 0])
               for lab in have}
        v = np.array(list(med.values()))
        spread[k] = {"n_models": len(have), "median_min": float(10 ** v.min()), "median_max": float(10 ** v.max()),
                     "ratio_max_min": float(10 ** (v.max() - v.min())),
                     "sd_log10_dex": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0}
        outliers[k], bands[k] = [], {}
        if len(have) < 2:
            continue
        for lab in have:
            others = [emulators[o] for o in have if o != lab]
            lo, hi = mixture_quantiles(others, float(m), [0.16, 0.84])
            bands[k][lab] = [float(10 ** lo), float(10 ** hi)]
            if not lo <= med[lab] <= hi:
                outliers[k].append(lab)
    return {"spread": spread, "outliers": outliers, "others_band": bands}
