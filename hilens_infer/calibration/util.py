"""Helpers of the calibration package that every other submodule shares: one-or-many emulators (:func:`as_list`)
and :func:`to_jsonable` for the JSON reports. The flux constant is
:meth:`hilens_infer.cosmology.Cosmology.log_flux_constant`, the lens-model weight check
:func:`hilens_infer.validate.mixture_weights`.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError


def as_list(x) -> list:
    """``x`` as a list: a list or tuple (of emulators, forward models) as it is, anything else as its one element."""
    return list(x) if isinstance(x, (list, tuple)) else [x]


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
