"""Helpers of the calibration package that every other submodule shares: argument normalisation (one-or-many
emulators, the reconstruction prior and its support) and :func:`to_jsonable` for the JSON reports. The flux
constant is :meth:`hilens_infer.cosmology.Cosmology.log_flux_constant`, the lens-model weight check
:func:`hilens_infer.validate.mixture_weights`.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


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
