"""Helpers of the calibration package that every other submodule shares: the flux constant c = log10(49.7 D_L^2)
(:func:`_log_c`), argument normalisation (one-or-many emulators, lens-model weights, the reconstruction prior and
its support) and :func:`to_jsonable` for the JSON reports. The lowest layer: imports only cosmology, errors and
(lazily) infer, never another calibration submodule.
"""
from __future__ import annotations

import math

import numpy as np

from ..cosmology import HI_MASS_CONST, Cosmology
from ..errors import InputError


def _log_c(z: float, cosmo: Cosmology) -> float:
    """log10(49.7 D_L^2 / Mpc^2): S_HI = 10^(log M_HI + log mu - c) (METHOD.md "Forward model")."""
    return float(np.log10(HI_MASS_CONST * float(cosmo.luminosity_distance_mpc(z)) ** 2))


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, float).ravel()
    if w.size != n or np.any(~np.isfinite(w)) or np.any(w < 0) or abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must be {n} finite numbers >= 0 summing to 1, got {w.tolist()}")
    return w


def _parse_prior(prior):
    from ..infer import LogUniformPrior, MstarPrior, parse_prior

    if isinstance(prior, str):
        prior = parse_prior(prior)
    if not isinstance(prior, (LogUniformPrior, MstarPrior)):
        raise InputError(f"prior must be an infer.LogUniformPrior, MstarPrior or a parse_prior string, got "
                         f"{type(prior).__name__}")
    return prior


def _prior_support(prior) -> tuple[float, float]:
    lo, hi = prior.support(1e-6) if getattr(prior, "kind", "") == "mstar" else prior.support()
    return float(lo), float(hi)


def to_jsonable(obj):
    """Recursively convert NumPy scalars/arrays in ``obj`` to plain Python (for json.dump)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj
