"""Helpers of the calibration package that every other submodule shares: one-or-many emulators (:func:`as_list`)
and :func:`to_jsonable` for the JSON reports (the population package still takes the flux constant ``_log_c`` and
the weight check ``_weights`` from here; their package-wide replacements are
:meth:`hilens_infer.cosmology.Cosmology.log_flux_constant` and :func:`hilens_infer.validate.mixture_weights`).
The lowest layer: never another calibration submodule.
"""
from __future__ import annotations

import math

import numpy as np

from ..cosmology import HI_MASS_CONST, Cosmology
from ..errors import InputError


def _log_c(z: float, cosmo: Cosmology) -> float:
    """log10(49.7 D_L^2 / Mpc^2): S_HI = 10^(log M_HI + log mu - c) (METHOD.md "Forward model")."""
    return float(np.log10(HI_MASS_CONST * float(cosmo.luminosity_distance_mpc(z)) ** 2))


def as_list(x) -> list:
    """``x`` as a list: a list or tuple (of emulators, forward models) as it is, anything else as its one element."""
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, float).ravel()
    if w.size != n or np.any(~np.isfinite(w)) or np.any(w < 0) or abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must be {n} finite numbers >= 0 summing to 1, got {w.tolist()}")
    return w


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
