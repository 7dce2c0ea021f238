"""Seeds to keys and generators (hilens_infer.random): the numbers of jax.random.PRNGKey / numpy's default_rng
bit for bit, and HILENS_TEST_SEED shifts every seed given there."""
import jax
import numpy as np
import pytest

from hilens_infer import random as hrandom
from hilens_infer.errors import InputError


def test_same_numbers_as_jax_and_numpy(monkeypatch):
    monkeypatch.delenv("HILENS_TEST_SEED", raising=False)
    for s in (0, 3, 2**40, np.int64(7)):
        assert np.array_equal(hrandom.key(s), jax.random.PRNGKey(s))
        assert np.array_equal(hrandom.rng(s).random(8), np.random.default_rng(s).random(8))
    ss = np.random.SeedSequence(3, spawn_key=(2,))
    assert np.array_equal(hrandom.rng(3, spawn_key=(2,)).random(8), np.random.Generator(np.random.PCG64(ss)).random(8))


def test_seed_shift(monkeypatch):
    monkeypatch.setenv("HILENS_TEST_SEED", "5")
    assert np.array_equal(hrandom.key(2), jax.random.PRNGKey(7))
    assert np.array_equal(hrandom.rng(2, spawn_key=(1,)).random(4),
                          np.random.Generator(np.random.PCG64(np.random.SeedSequence(7, spawn_key=(1,)))).random(4))
    assert hrandom.rng(None).random() != hrandom.rng(None).random()   # fresh entropy, not shifted
    monkeypatch.setenv("HILENS_TEST_SEED", "one")
    with pytest.raises(InputError, match="HILENS_TEST_SEED must be an integer seed shift, got 'one'"):
        hrandom.key(0)
