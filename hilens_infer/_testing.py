"""Test support: ``HILENS_TEST_SEED=K`` runs everything on other random numbers.

With K != 0, every integer seed given to ``jax.random.PRNGKey`` / ``jax.random.key`` and
``numpy.random.default_rng`` is shifted by K (and the chunk seeds of simulations, ``simulate.draws.chunk_rng``). It is applied when the package is imported, so Dask workers and
notebook kernels (which inherit the environment) shift exactly as the test process does. It exists to show the
tests that hold for one set of random numbers only (the suite is checked on two seeds); never set it for science.
"""
from __future__ import annotations

import os

_APPLIED = False
_OFFSET = 0


def seed_offset() -> int:
    """The installed shift (0 unless ``HILENS_TEST_SEED`` is set): for seeds that reach NumPy as a SeedSequence."""
    return _OFFSET


def apply_seed_shift() -> int:
    """Install the shift once when ``HILENS_TEST_SEED`` is a non-zero integer; returns the shift (0: none)."""
    global _APPLIED, _OFFSET
    raw = os.environ.get("HILENS_TEST_SEED", "0") or "0"
    try:
        off = int(raw)
    except ValueError:
        raise ValueError(f"HILENS_TEST_SEED must be an integer seed shift, got {raw!r}") from None
    if not off or _APPLIED:
        return off
    import jax
    import numpy as np

    def shift(fn):
        def wrapped(seed=None, *args, **kwargs):
            if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
                seed = int(seed) + off
            return fn(seed, *args, **kwargs)
        wrapped.__wrapped__ = fn
        return wrapped

    jax.random.PRNGKey = shift(jax.random.PRNGKey)
    jax.random.key = shift(jax.random.key)
    np.random.default_rng = shift(np.random.default_rng)
    _APPLIED = True
    _OFFSET = off
    return off
