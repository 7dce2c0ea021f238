"""Seeds to random-number generators: the one place an integer seed becomes a JAX key or a NumPy generator.

:func:`key` gives ``jax.random.PRNGKey(seed)`` and :func:`rng` gives ``numpy.random.default_rng(seed)`` (PCG64
from ``SeedSequence(seed)``, optionally with a ``spawn_key`` for an independent stream per chunk), the same
numbers bit for bit. Keys and generators derived from these (``fold_in``, ``split``, ``spawn``) are made where
they are used.

Test shift: with ``HILENS_TEST_SEED=K`` (:func:`hilens_infer.settings.seed_shift`, read at every call) every seed
given here is ``seed + K``, so the test suite runs on other random numbers and shows the tests that hold for one
set of random numbers only. Dask workers and notebook kernels inherit the environment and shift alike. JAX and
NumPy themselves are never changed: a key or generator made without this module is not shifted. Never set it
for science.
"""
from __future__ import annotations

import jax
import numpy as np

from .settings import seed_shift


def _shifted(value) -> int:
    """The integer seed ``value`` plus the test shift (0 unless ``HILENS_TEST_SEED`` is set)."""
    return int(value) + seed_shift()


def key(value) -> jax.Array:
    """``jax.random.PRNGKey`` of the integer seed ``value`` (plus the test shift): a raw uint32[2] key."""
    return jax.random.PRNGKey(_shifted(value))


def rng(value, spawn_key: tuple = ()) -> np.random.Generator:
    """NumPy PCG64 Generator from ``SeedSequence(value, spawn_key=spawn_key)`` (``value`` an integer seed plus the
    test shift, or None for fresh OS entropy as in NumPy). With ``spawn_key=()`` it equals
    ``numpy.random.default_rng(value)``; ``spawn_key=(k,)`` gives stream k of that seed, independent of the others
    and of which ones were made."""
    entropy = None if value is None else _shifted(value)
    ss = np.random.SeedSequence(entropy, spawn_key=tuple(int(k) for k in spawn_key))
    return np.random.Generator(np.random.PCG64(ss))
