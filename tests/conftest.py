"""Shared fixtures: the location of ../shared/data and the policy when it is missing."""
import os
from pathlib import Path

import pytest

import hilens_infer  # noqa: F401  (enables JAX x64 before any test builds arrays)
import hilens_infer.jaxcache
from hilens_infer.paths import shared_data_dir

# the persistent compilation cache and compile counter, on for the whole session as in the CLI
hilens_infer.jaxcache.enable()

@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data; skips the test if absent, or fails when HILENS_REQUIRE_DATA=1."""
    d = shared_data_dir()
    if not (d / "hff_lenstool").is_dir():
        msg = f"shared lens-model data not found at {d} (set HILENS_SHARED_DATA)"
        if os.environ.get("HILENS_REQUIRE_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return d


# HILENS_TEST_SEED=K (K != 0) shifts every integer seed by K in the package, its Dask workers and the tests' own
# seeds: hilens_infer.random applies it (key(seed), rng(seed)); tests make their keys and generators there too.
