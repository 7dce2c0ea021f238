"""Tests of the SimulationSet schema helpers and the p(log mu | log M_HI) emulator.

Truth for the accuracy checks: ``SyntheticMuModel`` (simset.py) has an exact CDF, so the
emulator's quantiles are compared with exact quantiles, not only with other draws.
"""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from hilens_infer import random as hrandom
import hilens_infer  # noqa: F401
from hilens_infer import emulator as E
from hilens_infer.emulator.basis import cox_de_boor
from hilens_infer.errors import FileFormatError, InputError
from hilens_infer.plots.emulator import plot_pit
from hilens_infer.simset import (VARIABLES, SyntheticMuModel, open_simsets, parse_prior_attr, synthetic_simset,
                                 validate_simset)

N_FIT = 20000


@pytest.fixture(scope="module")
def truth():
    return SyntheticMuModel()


@pytest.fixture(scope="module")
def train(truth):
    return synthetic_simset(hrandom.key(1), N_FIT, (8.0, 11.0), truth, seed=1, lens_model="A")


@pytest.fixture(scope="module")
def heldout(truth):
    return synthetic_simset(hrandom.key(2), N_FIT, (8.0, 11.0), truth, seed=2, lens_model="A")


@pytest.fixture(scope="module")
def emu(train):
    return E.fit_emulator(train)


# ---- SimulationSet schema ----------------------------------------------------------------------

def test_synthetic_simset_schema_and_physics(train):
    validate_simset(train)
    assert train.sizes["draw"] == N_FIT
    assert parse_prior_attr(train.attrs["prior"]) == ("uniform", (8.0, 11.0))
    # nuisance priors of METHOD.md: cos(i) uniform on [0, 1] -> mean(cos i) = 1/2 (MC sd 0.29/sqrt(N) = 0.002)
    assert abs(np.mean(np.cos(np.radians(train.inc_deg.values))) - 0.5) < 0.01
    assert train.pa_deg.min() >= 0 and train.pa_deg.max() < 180
    assert abs(np.mean(np.log(train.r_c.values)) + 0.1) < 0.01  # ln R_c ~ N(-0.1, 0.3): MC sd 0.002
    # flux = mu M / (49.7 D_L^2)
    from hilens_infer.cosmology import default_cosmology
    s = default_cosmology().hi_flux_jyhz(train.log_mhi.values, train.mu.values, 0.5)
    np.testing.assert_allclose(train.flux_jyhz.values, s, rtol=1e-12)


def test_synthetic_is_deterministic():
    a = synthetic_simset(hrandom.key(5), 100)
    b = synthetic_simset(hrandom.key(5), 100)
    xr.testing.assert_identical(a, b)


def test_synthetic_matches_its_exact_cdf(truth, train):
    # PIT of the draws under the exact CDF is uniform (KS at 20000 draws)
    from scipy import stats
    u = truth.cdf(np.log10(train.mu.values), train.log_mhi.values)
    assert stats.kstest(u, "uniform").pvalue > 1e-3


@pytest.mark.parametrize("missing", VARIABLES)
def test_validate_simset_names_missing_variable(train, missing, tmp_path):
    bad = train.drop_vars(missing)
    with pytest.raises(InputError, match=missing):
        validate_simset(bad)
    with pytest.raises(FileFormatError, match=missing) as exc:
        validate_simset(bad, path=tmp_path / "chunk.nc")
    assert "chunk.nc" in str(exc.value)


def test_validate_simset_bad_values(train):
    bad = train.copy()
    bad["mu"] = bad["mu"].copy(data=np.where(np.arange(N_FIT) == 3, np.nan, bad.mu.values))
    with pytest.raises(InputError, match="mu"):
        validate_simset(bad)
    neg = train.copy()
    neg["mu"] = -neg["mu"]
    with pytest.raises(InputError, match="mu"):
        validate_simset(neg)
    noattr = train.copy()
    del noattr.attrs["lens_model"]
    with pytest.raises(InputError, match="lens_model"):
        validate_simset(noattr)
    with pytest.raises(InputError, match="draw"):
        validate_simset(train.rename({"draw": "sample"}))


def test_open_simsets_concatenates_chunks(tmp_path):
    a = synthetic_simset(hrandom.key(3), 500, seed=3)
    b = synthetic_simset(hrandom.key(4), 700, seed=4)
    pa, pb = tmp_path / "a.nc", tmp_path / "b.nc"
    a.to_netcdf(pa)
    b.to_netcdf(pb)
    ds = open_simsets([pa, pb])
    assert ds.sizes["draw"] == 1200
    assert ds.attrs["seed"] == "3,4" and ds.attrs["n_chunks"] == 2
    np.testing.assert_array_equal(ds.mu.values[:500], a.mu.values)
    other = synthetic_simset(hrandom.key(4), 700, lens_model="other")
    with pytest.raises(InputError, match="lens_model"):
        open_simsets([a, other])
    with pytest.raises(FileFormatError):
        open_simsets([tmp_path / "nope.nc"])
    (tmp_path / "junk.nc").write_text("not netcdf")
    with pytest.raises(FileFormatError, match="junk.nc"):
        open_simsets([tmp_path / "junk.nc"])


# ---- kernels ---------------------------------------------------------------------------------------

def test_bspline_basis_partition_of_unity_and_recursion():
    k = E.clamped_knots(4, 3)
    t = jnp.linspace(0.0, 1.0, 501)
    b = np.asarray(jax.jit(lambda v: E.bspline_basis(v, k))(t))
    assert b.shape == (501, 8)
    assert np.all(b >= -1e-14)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
    cdb = jax.jit(lambda v: cox_de_boor(jnp.clip(v, 0, 1 - 1e-12), k, 3))
    np.testing.assert_allclose(b, np.asarray(cdb(t)), atol=1e-12)
    # non-uniform knots fall back to the recursion and still sum to one
    k2 = np.array([0, 0, 0, 0, 0.1, 0.5, 1, 1, 1, 1.0])
    np.testing.assert_allclose(np.asarray(E.bspline_basis(t, k2)).sum(axis=1), 1.0, atol=1e-12)


def _random_mixture(key, k=6):
    k1, k2, k3 = jax.random.split(key, 3)
    lw = jax.nn.log_softmax(jax.random.normal(k1, (k,)))
    m = 1.5 * jax.random.normal(k2, (k,))
    s = 0.02 + jnp.exp(jax.random.normal(k3, (k,)) - 1.5)
    return lw, m, s


def _ref_quantile(lw, m, s, z):
    """High-precision reference: brentq on log F (lower half) or log(1 - F) (upper half)."""
    from scipy.optimize import brentq
    from scipy.special import log_ndtr, logsumexp
    lw, m, s = (np.asarray(a, dtype=float) for a in (lw, m, s))
    if z <= 0:
        f = lambda y: logsumexp(lw + log_ndtr((y - m) / s)) - log_ndtr(z)  # noqa: E731
    else:
        f = lambda y: logsumexp(lw + log_ndtr(-(y - m) / s)) - log_ndtr(-z)  # noqa: E731
    return brentq(f, float(np.min(m - 12 * s)), float(np.max(m + 12 * s)), xtol=1e-13, rtol=1e-15)


_jq = jax.jit(E.mixture_quantile, static_argnums=4)


@pytest.mark.parametrize("seed", range(4))
def test_mixture_quantile_inverts_cdf(seed):
    lw, m, s = _random_mixture(hrandom.key(seed))
    z = jnp.linspace(-6.0, 6.0, 49)
    y = np.asarray(_jq(lw, m, s, z, 30))
    ref = np.array([_ref_quantile(lw, m, s, float(v)) for v in z])
    # 1e-7 dex is far below any physical resolution of log mu
    assert np.max(np.abs(y - ref)) < 1e-7
    # the sampler's default (20 iterations) is within 1e-6 dex for |z| <= 5 even for these harsh mixtures
    y20 = np.asarray(_jq(lw, m, s, z[4:-4], 20))
    assert np.max(np.abs(y20 - ref[4:-4])) < 1e-6


def test_mixture_quantile_gradients_match_finite_differences():
    lw, m, s = _random_mixture(hrandom.key(7))

    def f(shift, z):
        return E.mixture_quantile(lw, m + shift * jnp.arange(m.size) / m.size, s * (1 + shift), z, n_iter=30)

    f = jax.jit(f)
    grad = jax.jit(jax.grad(f, argnums=(0, 1)))
    for z0 in (-2.0, 0.3, 1.7):
        g = grad(0.0, z0)
        h = 1e-6
        fd0 = (f(h, z0) - f(-h, z0)) / (2 * h)
        fd1 = (f(0.0, z0 + h) - f(0.0, z0 - h)) / (2 * h)
        np.testing.assert_allclose([float(g[0]), float(g[1])], [float(fd0), float(fd1)], rtol=1e-5, atol=1e-8)


# ---- fitting ---------------------------------------------------------------------------------------

def test_fit_is_deterministic_and_roundtrips(tmp_path):
    ds = synthetic_simset(hrandom.key(9), 3000, seed=9)
    e1 = E.fit_emulator(ds, adam_steps=300, lbfgs_steps=0)
    e2 = E.fit_emulator(ds, adam_steps=300, lbfgs_steps=0)
    np.testing.assert_array_equal(e1.coef_mean, e2.coef_mean)
    np.testing.assert_array_equal(e1.coef_logit, e2.coef_logit)
    p = e1.save(tmp_path / "emu.json")
    back = E.load_emulator(p)
    y, x = jnp.linspace(0.2, 1.2, 7), jnp.linspace(8.1, 10.9, 7)
    np.testing.assert_allclose(np.asarray(back.log_prob(y, x)), np.asarray(e1.log_prob(y, x)), rtol=1e-13)
    assert back.source == ds.attrs["source"] and back.lens_model == ds.attrs["lens_model"]
    assert back.z_source == 0.5 and back.mhi_range == (8.0, 11.0)
    d = json.loads(p.read_text())
    assert d["provenance"]["prior"] == "uniform:8,11" and d["provenance"]["n_draws"] == 3000
    assert d["fit"]["config"]["adam_steps"] == 300 and math.isfinite(d["fit"]["loss"])
    assert d["hilens_version"] == hilens_infer.__version__
    # a changed seed changes the start but (nearly) not the fit
    e3 = E.fit_emulator(ds, adam_steps=300, lbfgs_steps=0, seed=1)
    assert not np.array_equal(e3.coef_mean, e1.coef_mean)
    # malformed files are named
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "hilens-emulator", "format_version": 1, "model": {}}')
    with pytest.raises(FileFormatError, match="bad.json"):
        E.load_emulator(bad)
    (tmp_path / "notjson.json").write_text("{oops")
    with pytest.raises(FileFormatError, match=r"notjson.json:1:"):
        E.load_emulator(tmp_path / "notjson.json")


def test_fit_rejects_bad_input():
    ds = synthetic_simset(hrandom.key(9), 200)
    with pytest.raises(InputError, match="too few"):
        E.fit_emulator(ds)
    with pytest.raises(InputError, match="n_components"):
        E.fit_emulator(synthetic_simset(hrandom.key(9), 3000), n_components=0)
    with pytest.raises(InputError, match="mu"):
        E.fit_emulator(ds.drop_vars("mu"))


def test_density_is_normalised_and_cdf_consistent(emu):
    y = jnp.linspace(-1.0, 3.0, 8001)
    for x in (8.1, 9.3, 10.9):
        p = np.exp(np.asarray(emu.log_prob(y, x)))
        assert abs(np.trapezoid(p, np.asarray(y)) - 1.0) < 1e-6
        c = np.asarray(emu.cdf(y, x))
        np.testing.assert_allclose(np.gradient(c, np.asarray(y)), p, atol=1e-3)


def test_emulator_matches_exact_truth(emu, truth):
    """The emulated conditional vs the exact synthetic one at 9 masses and 7 levels (5-95 %).

    Metric 1, |F_true(q_emu(level)) - level| < 0.03: the fit pools ~0.3 dex (~2000 of the 20000
    draws), so a probability is known to sqrt(0.25/2000) ~ 0.011 (1 sigma); 0.03 allows ~3 sigma
    at the range edges where the splines see draws on one side only. The 90-95 % levels at small mass
    lie on the second (caustic) mode and the 70 % level in the valley, so the bimodality is tested.
    Metric 2, |q_emu - q_true| < 0.02 dex where the true density exceeds 1 /dex (in the valley a
    quantile is ill-defined: 0.01 in probability moves it by 0.03 dex).
    """
    levels = np.array([0.05, 0.16, 0.3, 0.5, 0.7, 0.84, 0.95])
    worst_p, worst_q = 0.0, 0.0
    for x in (8.05, 8.2, 8.6, 9.0, 9.5, 10.0, 10.5, 10.8, 10.95):
        q_emu = np.asarray(emu.quantiles(x, jnp.asarray(levels)))
        q_true = truth.ppf(levels, x)
        worst_p = max(worst_p, float(np.max(np.abs(truth.cdf(q_emu, x) - levels))))
        dense = truth.pdf(q_true, x) > 1.0
        worst_q = max(worst_q, float(np.max(np.abs(q_emu - q_true)[dense])))
    assert worst_p < 0.03, worst_p
    assert worst_q < 0.02, worst_q


def test_emulator_sample_matches_quantiles(emu):
    d = np.asarray(emu.sample(hrandom.key(0), jnp.array([8.4, 10.2]), 40000))
    assert d.shape == (40000, 2)
    for j, x in enumerate((8.4, 10.2)):
        q = np.asarray(emu.quantiles(x, jnp.array([0.16, 0.5, 0.84])))
        # MC sd of a sample quantile from 40000 draws: sqrt(q(1-q)/n)/p < 0.002 dex here
        np.testing.assert_allclose(np.quantile(d[:, j], [0.16, 0.5, 0.84]), q, atol=0.01)


def test_quantiles_differentiable_in_mass(emu):
    f = lambda x: emu.quantiles(x, jnp.array([0.5]))[0]  # noqa: E731
    g = float(jax.grad(f)(9.2))
    fd = float((f(9.2 + 1e-5) - f(9.2 - 1e-5)) / 2e-5)
    assert np.isfinite(g) and abs(g - fd) < 1e-5
    assert g < 0  # mean log mu decreases with mass in the synthetic model (slope -0.12 dex/dex)
    gl = jax.grad(lambda x: emu.log_prob(0.5, x))(9.2)
    assert np.isfinite(float(gl))


def test_validate_emulator_on_heldout(emu, heldout, tmp_path):
    """PIT uniform (KS) and 16/50/84 % quantiles within 0.02 dex in each of 5 mass bins.

    Under a perfect model each bin's KS p-value is U(0, 1); p > 1e-3 in all 5 bins fails by chance
    with probability 0.5 %. The quantile target 0.02 dex is the project's; the empirical quantiles'
    own MC error (reported) is ~0.003 dex.
    """
    fig = tmp_path / "pit.png"
    v = E.validate_emulator(emu, heldout, n_bins=5)
    f = plot_pit(v, title=f"{emu.source} / {emu.lens_model}")
    f.savefig(fig, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(f)
    assert v.n.sum() == N_FIT and len(v.ks_pvalue) == 5
    assert np.all(v.ks_pvalue > 1e-3), v.table()
    assert v.max_abs_diff <= 0.02, v.table()
    assert np.all(v.q_mc_error < 0.01)
    assert v.passed()
    assert fig.is_file() and fig.stat().st_size > 1000
    assert "KS p" in v.table()


def test_validate_emulator_detects_a_wrong_emulator(emu):
    """The check has power: draws from a lens model 0.05 dex brighter fail it."""
    shifted = synthetic_simset(hrandom.key(3), 10000, (8.0, 11.0), SyntheticMuModel(base=0.50),
                               lens_model="A")
    v = E.validate_emulator(emu, shifted, n_bins=5)
    assert not v.passed()
    assert np.min(v.ks_pvalue) < 1e-6
    assert np.max(v.q_abs_diff) > 0.03


def test_mu_bands_ordered(emu):
    b = E.mu_of_mhi_bands(emu, np.linspace(8.0, 11.0, 13))
    assert np.all(b["mu_lo95"] < b["mu_lo68"]) and np.all(b["mu_lo68"] < b["mu_median"])
    assert np.all(b["mu_median"] < b["mu_hi68"]) and np.all(b["mu_hi68"] < b["mu_hi95"])
    assert b["mu_median"][0] > b["mu_median"][-1]  # smaller disks are magnified more (synthetic truth)
