"""The package's settings from the environment: the one reader of each ``HILENS_*`` variable.

Every variable is read when its function is called (never at import), so a test or a notebook that changes
``os.environ`` is seen by the next call. Switches are on unless set to an off spelling (``0``, ``off``,
``false`` or ``no``, any case, blanks ignored); numbers are checked here and a bad value raises
:class:`~hilens_infer.errors.InputError` naming the variable.

===========================  ==============================================================================
``HILENS_CACHE``             the cache root (:func:`cache_root`): ``~/.cache/hilens`` when unset
``HILENS_JAX_CACHE``         switch of JAX's persistent compilation cache (:func:`jax_cache_on`)
``HILENS_JAX_CACHE_DIR``     its folder (:func:`jax_cache_dir`): ``<cache root>/jax`` when unset
``HILENS_GRID_CACHE``        switch of the store of traced level grids (:func:`grid_cache_on`)
``HILENS_GRID_CACHE_DIR``    its folder (:func:`grid_cache_dir`): ``<cache root>/grids`` when unset
``HILENS_GRID_CACHE_MB``     its size cap in megabytes (:func:`grid_cache_mb`)
``HILENS_GRID_THREADS``      threads tracing the level grids of one call (:func:`grid_threads`)
``HILENS_TEST_SEED``         integer shift of every seed (tests only; :func:`seed_shift`)
===========================  ==============================================================================

The data folders (``HILENS_SHARED_DATA``, ``HILENS_SOURCES``) are read by :mod:`hilens_infer.paths`.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from .errors import InputError

#: spellings that turn a switch off (compared lower-case, blanks stripped)
OFF_SPELLINGS = ("0", "off", "false", "no")


def _switch(name: str) -> bool:
    """True unless the environment variable ``name`` is one of :data:`OFF_SPELLINGS` (unset: on)."""
    return os.environ.get(name, "1").strip().lower() not in OFF_SPELLINGS


def cache_root() -> Path:
    """The package's cache root folder: ``$HILENS_CACHE`` if set, else ``~/.cache/hilens``. It holds the cached
    deflection fields (``lens.cache``) and, unless moved, the compilation cache (``jax/``) and the grid store
    (``grids/``)."""
    env = os.environ.get("HILENS_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "hilens"


def _folder(name: str, default_sub: str) -> Path:
    """``$name`` as a folder (``~`` expanded), else ``<cache root>/default_sub``."""
    env = os.environ.get(name)
    return Path(env).expanduser() if env else cache_root() / default_sub


def jax_cache_on() -> bool:
    """Whether JAX's persistent compilation cache may be switched on (``HILENS_JAX_CACHE``, default on)."""
    return _switch("HILENS_JAX_CACHE")


def jax_cache_dir() -> Path:
    """Folder of the persistent compilation cache: ``$HILENS_JAX_CACHE_DIR``, else ``<cache root>/jax``."""
    return _folder("HILENS_JAX_CACHE_DIR", "jax")


def grid_cache_on() -> bool:
    """Whether the store of traced level grids is used (``HILENS_GRID_CACHE``, default on)."""
    return _switch("HILENS_GRID_CACHE")


def grid_cache_dir() -> Path:
    """Folder of the grid store: ``$HILENS_GRID_CACHE_DIR``, else ``<cache root>/grids``."""
    return _folder("HILENS_GRID_CACHE_DIR", "grids")


def grid_cache_mb(default: float) -> float:
    """``$HILENS_GRID_CACHE_MB`` (the grid store's cap, megabytes: a finite number >= 0), else ``default``."""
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


def grid_threads(default: int) -> int:
    """``$HILENS_GRID_THREADS`` (threads tracing the level grids of one call: a positive integer), else ``default``."""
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


def seed_shift() -> int:
    """``$HILENS_TEST_SEED`` (an integer, default 0): the shift :mod:`hilens_infer.random` adds to every seed, so
    the test suite can run on other random numbers. Dask workers and notebook kernels inherit the environment and
    shift alike. Never set it for science."""
    raw = os.environ.get("HILENS_TEST_SEED", "0") or "0"
    try:
        return int(raw)
    except ValueError:
        raise InputError(f"HILENS_TEST_SEED must be an integer seed shift, got {raw!r}") from None


def check_environment() -> None:
    """Validate the numeric ``HILENS_*`` variables before any work (InputError naming the variable):
    ``HILENS_GRID_CACHE_MB``, ``HILENS_GRID_THREADS`` and ``HILENS_TEST_SEED``. Called by the ``hilens`` entry
    point right after the arguments are parsed (the grid store also checks its cap on every look-up), so a bad
    value fails at once on a warm and on an empty cache alike."""
    grid_cache_mb(0.0)
    grid_threads(1)
    seed_shift()
