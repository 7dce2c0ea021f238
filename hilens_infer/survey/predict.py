"""The predicted lensed HI flux of a target from its ray-traced draws and an M* -> M_HI relation.

Each (source, lens model) ensemble is drawn once from a *proposal*: log M_HI uniform on [lo, hi], wide enough
to cover every relation compared (:func:`proposal_for`; hi is lowered to the largest mass a finite map
supports, which the chunk's ``prior`` attribute then records). Under a
relation R and model k the prior of log M_HI is

    p_Rk(log M_HI) = integral N(log M_HI; m_R(x), s_R(x)) N(x; log M*_k, sigma_*) dx,
    log M*_k = log M*_im - log10 mu_im,k                                   (METHOD.md "HI mass prior")

(mu_im,k: model k's point magnification at the image), computed by Gauss-Hermite quadrature in x. The
draws' importance weights w_i = p_Rk(log M_HI,i) / q(log M_HI,i) turn the ensemble into the joint of
(mu_HI, M_HI) under that prior, so one ensemble serves every relation (self-normalised importance sampling,
e.g. Owen 2013, "Monte Carlo theory, methods and examples", ch. 9; effective sample size
ESS = (sum w)^2 / sum w^2, same source). The lensed flux of each draw is
S_HI = mu_HI M_HI / (49.7 D_L^2) [Jy Hz] (METHOD.md), and the lens models are an equal-weight mixture
(METHOD.md "Inference"), each model's weights normalised to 1 before pooling; a model whose field holds
less than 95 % of a target's prior is left out of that target's pool (its draws describe a truncated prior).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from ..constants import NU_HI_MHZ
from ..errors import InputError
from ..observe import BANDS, observing_time_hours
from ..simulate.priors import LOG_MHI_LIMITS

__all__ = ["log_mhi_prior_density", "proposal_for", "importance_weights", "weighted_quantiles", "ModelDraws",
           "FluxPrediction", "predict_flux", "best_hours", "ess"]

#: Gauss-Hermite nodes for the M* uncertainty integral (40 nodes: exact to < 1e-10 for the smooth relations)
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(40)
#: quantile levels of the 68 % interval
Q16, Q50, Q84 = 0.158655, 0.5, 0.841345


def log_mhi_prior_density(log_mhi, relation, log_mstar: float, log_mstar_sd: float) -> np.ndarray:
    """Prior density of log10 M_HI [per dex] at ``log_mhi`` for intrinsic log10 M* ~ Normal(``log_mstar``,
    ``log_mstar_sd``) and log M_HI | M* ~ Normal(``relation`` mean, scatter) (module docstring)."""
    y = np.asarray(log_mhi, float)
    if not (math.isfinite(log_mstar) and math.isfinite(log_mstar_sd) and log_mstar_sd >= 0):
        raise InputError(f"log_mstar = {log_mstar!r} +- {log_mstar_sd!r}: expected finite numbers (sd >= 0)")
    xs = log_mstar + log_mstar_sd * _GH_X
    mean, sc = (np.asarray(v, float) for v in relation(xs))
    w = _GH_W / _GH_W.sum()
    return np.sum(w[:, None] * stats.norm.pdf(y.ravel()[None, :], mean[:, None], sc[:, None]), axis=0).reshape(y.shape)


def _moments(relation, log_mstar: float, log_mstar_sd: float) -> tuple[float, float]:
    xs = log_mstar + log_mstar_sd * _GH_X
    mean, sc = (np.asarray(v, float) for v in relation(xs))
    w = _GH_W / _GH_W.sum()
    m = float(np.sum(w * mean))
    v = float(np.sum(w * (sc**2 + mean**2)) - m**2)
    return m, math.sqrt(max(v, 0.0))


def proposal_for(relations, log_mstars, log_mstar_sd: float, below_sd: float = 3.0,
                 above_sd: float = 2.5) -> tuple[float, float]:
    """(lo, hi) [log10 Msun] of a uniform proposal of log10 M_HI covering every relation x model prior from
    ``below_sd`` sd under the lowest mean to ``above_sd`` sd over the highest (clipped to [6, 12]).

    ``relations``: M* -> M_HI relations; ``log_mstars``: the intrinsic log10 M* under each lens model;
    ``log_mstar_sd``: their uncertainty [dex]. The upper end sizes the ray-tracing grids (the largest disk),
    so it is cut at 2.5 sd (the prior mass above, <= 0.6 %, is reported per target as
    ``prior_beyond_support``); a uniform proposal keeps the largest disk exactly there.
    """
    mom = [_moments(r, float(m), float(log_mstar_sd)) for r in relations for m in log_mstars]
    if not mom:
        raise InputError("proposal_for needs at least one relation and one stellar mass")
    lo = min(a - below_sd * b for a, b in mom)
    hi = max(a + above_sd * b for a, b in mom)
    lo = max(LOG_MHI_LIMITS[0], lo)
    hi = min(LOG_MHI_LIMITS[1], hi)
    if not hi > lo + 0.05:
        raise InputError(f"the HI-mass priors lie outside log10 M_HI in {list(LOG_MHI_LIMITS)} (means "
                         f"{[round(a, 2) for a, _ in mom]})")
    return round(lo, 3), round(hi, 3)


def importance_weights(log_mhi, relation, log_mstar: float, log_mstar_sd: float, q_lo: float,
                       q_hi: float) -> tuple[np.ndarray, float]:
    """(weights normalised to sum 1, the target's prior mass outside [``q_lo``, ``q_hi``]) for draws
    ``log_mhi`` from the uniform proposal on [``q_lo``, ``q_hi``] (module docstring).

    The second number is the fraction of the target prior the proposal cannot reach (its tails, and a map
    too small for the largest disks): the weighted draws describe the target truncated to the proposal.
    """
    y = np.asarray(log_mhi, float)
    if not q_hi > q_lo:
        raise InputError(f"empty proposal range [{q_lo}, {q_hi}]")
    inside = (y >= q_lo) & (y <= q_hi)
    w = np.where(inside, log_mhi_prior_density(y, relation, log_mstar, log_mstar_sd), 0.0)
    s = w.sum()
    if not (s > 0 and np.isfinite(s)):
        raise InputError(f"no draw carries weight under the prior (log M* = {log_mstar:.2f}): the proposal "
                         f"[{q_lo:.2f}, {q_hi:.2f}] misses it")
    grid = np.linspace(q_lo, q_hi, 801)
    inside_mass = float(np.trapezoid(log_mhi_prior_density(grid, relation, log_mstar, log_mstar_sd), grid))
    return w / s, max(0.0, 1.0 - inside_mass)


def ess(weights) -> float:
    """Effective sample size (sum w)^2 / sum w^2 of importance weights."""
    w = np.asarray(weights, float)
    return float(w.sum() ** 2 / np.sum(w**2))


def weighted_quantiles(values, weights, qs=(Q16, Q50, Q84)) -> np.ndarray:
    """Quantiles ``qs`` of ``values`` under ``weights`` (>= 0): the weighted empirical CDF, interpolated at the
    mid-points of each draw's weight (so equal weights give the usual sample quantiles' Hazen estimate)."""
    v = np.asarray(values, float)
    w = np.asarray(weights, float)
    if v.shape != w.shape or v.size == 0:
        raise InputError(f"values and weights must be non-empty and of one shape, got {v.shape} and {w.shape}")
    o = np.argsort(v)
    v, w = v[o], w[o]
    c = np.cumsum(w)
    c = (c - 0.5 * w) / c[-1]
    return np.interp(np.asarray(qs, float), c, v)


@dataclass
class ModelDraws:
    """One (source, lens model) ensemble: the draws' ``log_mhi``, ``mu`` and ``flux_jyhz``, the proposal's
    ``q_mean``, ``q_sd``, ``q_hi`` [log10 Msun], and ``log_mstar`` (intrinsic, under this model's mu_im)."""

    model: str
    log_mhi: np.ndarray
    mu: np.ndarray
    flux_jyhz: np.ndarray
    q_lo: float
    q_hi: float
    log_mstar: float


@dataclass
class FluxPrediction:
    """A target's predicted mu_HI, M_HI and lensed flux under one relation (quantiles 16/50/84 %), pooled over
    the lens models used with equal weights; ``per_model`` holds each model's median mu_HI and flux, its ESS,
    the prior fraction its draws miss and whether it was ``used``; ``ess`` the smallest effective sample size
    of a used model, ``beyond_support`` the largest prior fraction a used model misses."""

    relation: str
    mu_q: np.ndarray
    log_mhi_q: np.ndarray
    flux_q: np.ndarray
    per_model: dict = field(default_factory=dict)
    ess: float = float("nan")
    beyond_support: float = 0.0


def predict_flux(draws: list, relation, log_mstar_sd: float, relation_name: str = "",
                 max_beyond: float = 0.05) -> FluxPrediction:
    """Pool ``draws`` (:class:`ModelDraws`, one per lens model) into a :class:`FluxPrediction` under ``relation``.

    A model whose draws miss more than ``max_beyond`` of the prior (a map whose field cannot hold the larger
    disks: its ensemble describes a truncated prior) is left out of the pool (``per_model[m]["used"]`` False);
    if every model misses more, the one missing least is used alone and ``beyond_support`` says how much.
    """
    if not draws:
        raise InputError("predict_flux needs the draws of at least one lens model")
    per, parts = {}, []
    for d in draws:
        w, b = importance_weights(d.log_mhi, relation, d.log_mstar, log_mstar_sd, d.q_lo, d.q_hi)
        per[d.model] = {"mu_median": float(weighted_quantiles(d.mu, w, (Q50,))[0]),
                        "flux_jyhz_median": float(weighted_quantiles(d.flux_jyhz, w, (Q50,))[0]),
                        "ess": ess(w), "prior_beyond_support": b, "log_mstar": d.log_mstar, "used": False}
        parts.append((d, w, b))
    used = [t for t in parts if t[2] <= max_beyond] or [min(parts, key=lambda t: t[2])]
    vals_mu, vals_m, vals_f, wts = [], [], [], []
    e_min, beyond = float("inf"), 0.0
    for d, w, b in used:
        per[d.model]["used"] = True
        e_min, beyond = min(e_min, per[d.model]["ess"]), max(beyond, b)
        vals_mu.append(d.mu)
        vals_m.append(d.log_mhi)
        vals_f.append(d.flux_jyhz)
        wts.append(w / len(used))
    mu, lm, fl, w = (np.concatenate(v) for v in (vals_mu, vals_m, vals_f, wts))
    return FluxPrediction(relation_name or getattr(relation, "name", "relation"), weighted_quantiles(mu, w),
                          weighted_quantiles(lm, w), weighted_quantiles(fl, w), per, e_min, beyond)


def best_hours(flux_jyhz: float, z: float, snr: float = 5.0, width_kms: float = 200.0, sefd_jy=None,
               antennas: int | None = None) -> tuple[float, str]:
    """(hours, band) for a ``snr``-sigma detection of ``flux_jyhz`` [Jy Hz] at redshift ``z`` (METHOD.md
    "Observing time", unresolved: A_gal = 0): with ``sefd_jy`` [Jy] that telescope; else the MeerKAT band
    (L, UHF) covering nu_obs that needs the least time, or (nan, "none") if no band covers it."""
    kw = {"snr": snr, "width_kms": width_kms}
    if antennas is not None:
        kw["antennas"] = antennas
    if sefd_jy is not None:
        return observing_time_hours(flux_jyhz, z, sefd_jy=sefd_jy, **kw).hours, "user SEFD"
    nu = NU_HI_MHZ / (1.0 + z)
    best = (float("nan"), "none")
    for name, band in BANDS.items():
        if band.contains(nu):
            h = observing_time_hours(flux_jyhz, z, band=name, **kw).hours
            if not h >= best[0]:
                best = (h, name)
    return best
