"""Shared fixtures: the location of ../shared/data and the policy when it is missing."""
import os
from pathlib import Path

import pytest

import hilens_infer  # noqa: F401  (enables JAX x64 before any test builds arrays)

REPO = Path(__file__).resolve().parents[1]


def _shared_data_dir() -> Path:
    env = os.environ.get("HILENS_SHARED_DATA")
    if env:
        return Path(env)
    return REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data; skips the test if absent, or fails when HILENS_REQUIRE_DATA=1."""
    d = _shared_data_dir()
    if not (d / "hff_lenstool").is_dir():
        msg = f"shared lens-model data not found at {d} (set HILENS_SHARED_DATA)"
        if os.environ.get("HILENS_REQUIRE_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return d


def pytest_configure(config):
    """``HILENS_TEST_SEED=K`` (K != 0) shifts every integer seed given to ``jax.random.PRNGKey`` / ``key`` and
    ``numpy.random.default_rng`` by K, in the tests and the package alike: the whole suite then runs on other
    random numbers, which shows the tests that hold for one set of numbers only (a release checks two seeds)."""
    off = int(os.environ.get("HILENS_TEST_SEED", "0") or 0)
    if not off:
        return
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
