"""Small argument checks that raise :class:`~hilens_infer.errors.InputError` with the parameter's name."""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError


def finite(name: str, value) -> float:
    """Return ``value`` as float, or raise naming ``name`` if it is not a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    return v


def in_range(name: str, value, lo=None, hi=None, lo_open=False, hi_open=False, unit: str = "") -> float:
    """Return ``value`` as a finite float inside [lo, hi] (bounds optional, open if asked), else raise."""
    v = finite(name, value)
    bad = (lo is not None and (v < lo or (lo_open and v == lo))) or (
        hi is not None and (v > hi or (hi_open and v == hi))
    )
    if bad:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        u = f" {unit}" if unit else ""
        raise InputError(f"{name} must lie in {lb}{lo_s}, {hi_s}{rb}{u}, got {v!r}")
    return v


def finite_array(name: str, arr) -> np.ndarray:
    """Return ``arr`` as a float array, or raise naming ``name`` if any element is NaN or infinite."""
    a = np.asarray(arr, dtype=float)
    if not np.all(np.isfinite(a)):
        n = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise InputError(f"{name} must be finite everywhere; {n} non-finite value(s) found")
    return a


#: the largest source redshift accepted (as in a source TOML): an HI disk farther away is no known galaxy, and
#: its angular size (D_A falls beyond z ~ 1.6) makes the image search fail with a message about the search box
Z_SOURCE_MAX = 20.0
#: log10 M_HI [Msun] range of an HI disk (hi.disk.HIDisk; the CLI's --log-mhi)
LOG_MHI_RANGE = (4.0, 13.0)


def source_redshift(name: str, z) -> float:
    """``z`` as a float in (0, :data:`Z_SOURCE_MAX`], else an InputError naming ``name``."""
    return in_range(name, z, 0.0, Z_SOURCE_MAX, lo_open=True)
