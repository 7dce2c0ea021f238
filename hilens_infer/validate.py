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


def mixture_weights(weights, n: int, normalise: bool = False, what: str = "weights", labels=None) -> np.ndarray:
    """Lens-model weights w_k of an ``n``-model mixture p(log mu | log M) = sum_k w_k p_k(log mu | log M)
    (METHOD.md "Inference") as a float array (n,): the one weight check of the package.

    ``None`` gives equal weights 1/n. Otherwise ``n`` finite numbers >= 0 that sum to 1 (within 1e-6); with
    ``normalise`` they need only be not all 0 and are divided by their sum. A wrong input is an
    :class:`~hilens_infer.errors.InputError` naming ``what`` (and the models' ``labels`` when given).
    """
    if weights is None:
        return np.full(n, 1.0 / n)
    if normalise:
        w = np.asarray([float(v) for v in weights], float)
        if w.shape != (n,):
            models = f"{n} lens models" + (f" ({', '.join(labels)})" if labels is not None else "")
            raise InputError(f"{what}: {w.size} given for {models}")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise InputError(f"{what} must be finite, >= 0 and not all 0, got {list(weights)}")
        return w / w.sum()
    w = np.asarray(weights, dtype=float).ravel()
    if w.size != n:
        raise InputError(f"{what}: {w.size} value(s) given for {n} lens model(s)")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"{what} must be finite and >= 0, got {w.tolist()}")
    if abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"{what} must sum to 1, got sum {w.sum():.8g} ({w.tolist()})")
    return w


#: the largest source redshift accepted (as in a source TOML): an HI disk farther away is no known galaxy, and
#: its angular size (D_A falls beyond z ~ 1.6) makes the image search fail with a message about the search box
Z_SOURCE_MAX = 20.0
#: log10 M_HI [Msun] range of an HI disk (hi.disk.HIDisk; the CLI's --log-mhi)
LOG_MHI_RANGE = (4.0, 13.0)


def source_redshift(name: str, z) -> float:
    """``z`` as a float in (0, :data:`Z_SOURCE_MAX`], else an InputError naming ``name``."""
    return in_range(name, z, 0.0, Z_SOURCE_MAX, lo_open=True)


def env_grid_cache_mb(default: float) -> float:
    """``$HILENS_GRID_CACHE_MB`` (the grid store's cap, megabytes: a finite number >= 0), else ``default``."""
    import os

    raw = os.environ.get("HILENS_GRID_CACHE_MB")
    if raw is None:
        return float(default)
    try:
        mb = float(raw)
    except ValueError:
        raise InputError(f"HILENS_GRID_CACHE_MB must be a number of megabytes, got {raw!r}") from None
    if not (mb >= 0 and math.isfinite(mb)):
        raise InputError(f"HILENS_GRID_CACHE_MB must be >= 0, got {raw!r}")
    return mb


def env_grid_threads(default: int) -> int:
    """``$HILENS_GRID_THREADS`` (threads tracing the level grids of one call: a positive integer), else ``default``."""
    import os

    raw = os.environ.get("HILENS_GRID_THREADS")
    if raw is None:
        return int(default)
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError(f"HILENS_GRID_THREADS must be a positive integer, got {raw!r}")
    return n


def check_environment() -> None:
    """Validate the numeric ``HILENS_*`` environment variables before any work (InputError naming the variable):
    ``HILENS_GRID_CACHE_MB`` and ``HILENS_GRID_THREADS`` (their one reader each: :func:`env_grid_cache_mb`,
    :func:`env_grid_threads`). Called by the ``hilens`` entry point right after the arguments are parsed, and by
    the grid store on its first look-up, so a bad value fails at once on a warm and on an empty cache alike."""
    env_grid_cache_mb(0.0)
    env_grid_threads(1)
