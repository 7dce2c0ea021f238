"""The quadrature engine's independent posterior draws (``infer.quadrature_draws``, ``reconstruct(engine=...)``).

Reference: the posterior p(x, y | S0) ∝ p(x) sum_j w_j p_j(y | x) L(S0 | 10^(x + y - c)) evaluated by brute force on
a fine uniform 2-D grid (1200 x 1200 nodes, 0.0025 dex: >= 4 per likelihood width of the sharpest case, independent of the engine's adapted grids), for two lens models whose
p(y | x) are Gaussians with different means and mass slopes (``gaussian_emulator``), so the posterior is bimodal in
y and not separable. Draws are compared with its marginal CDFs by Kolmogorov-Smirnov tests at p > 1e-3 (a false
alarm once in a thousand runs) and the lens-model probabilities within 4 binomial standard errors.
"""
import warnings

import arviz as az
import numpy as np
import pytest
from scipy import stats
from scipy.special import log_ndtr, logsumexp

from hilens_infer import infer as I
from hilens_infer import random as hrandom
from hilens_infer.cosmology import default_cosmology
from hilens_infer.errors import InputError
from hilens_infer.infer.quadrature import quadrature_draws
from hilens_infer.population.simulate import gaussian_emulator

Z = 1.0
N = 4000


@pytest.fixture(scope="module")
def emus():
    return [gaussian_emulator(0.3, 0.08, slope_per_dex=-0.1, z_source=Z, name="g"),
            gaussian_emulator(0.9, 0.15, slope_per_dex=0.05, z_source=Z, name="g")]


def brute_force(emus, weights, prior, f, sg, upper):
    """Marginal CDFs of x and y and the lens-model probabilities on a fine uniform grid."""
    lo, hi = prior.support()
    x = np.linspace(lo, hi, 1200)
    y = np.linspace(-0.8, 2.0, 1200)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    c = default_cosmology().log_flux_constant(Z)
    s = 10.0 ** (xx + yy - c)
    log_l = log_ndtr((f - s) / sg) if upper else -0.5 * ((f - s) / sg) ** 2
    log_pj = np.stack([np.log(w) + np.asarray(e.log_prob(yy, xx)) for w, e in zip(weights, emus)])
    lp = np.asarray(prior.log_prob(x))[:, None] + logsumexp(log_pj, axis=0) + log_l
    p = np.exp(lp - lp.max())
    px, py = p.sum(axis=1), p.sum(axis=0)
    pj = np.exp(log_pj + (log_l + np.asarray(prior.log_prob(x))[:, None] - lp.max())[None]).sum(axis=(1, 2))

    def cdf(grid, dens):
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]))])
        return lambda v: np.interp(v, grid, cum / cum[-1])

    return cdf(x, px), cdf(y, py), pj / pj.sum()


@pytest.mark.parametrize("snr, upper", [(40.0, False), (4.0, False), (None, True)])
def test_draws_follow_the_exact_posterior(emus, snr, upper):
    """x, y and the model responsibilities of the draws against the brute-force posterior: a sharp detection (the
    likelihood narrower than p(y | x)), a weak one, and an upper limit."""
    prior = I.LogUniformPrior(8.0, 11.0)
    w = np.array([0.4, 0.6])
    s_true = float(default_cosmology().hi_flux_jyhz(9.6, 10.0 ** 0.8, Z))
    f, sg = (s_true, s_true / snr) if not upper else (s_true, s_true / 3.0)
    d = quadrature_draws(emus, f, sg, prior, hrandom.rng(5), N, weights=w, upper_limit=upper)
    cdf_x, cdf_y, pj = brute_force(emus, w, prior, f, sg, upper)
    assert stats.kstest(d["log_mhi"], cdf_x).pvalue > 1e-3
    assert stats.kstest(d["log_mu"], cdf_y).pvalue > 1e-3
    # the conditional: F(y_i | x_i, S0) by brute force at each draw's own x is uniform
    yg = np.linspace(-0.8, 2.0, 1500)
    x = d["log_mhi"][:, None]
    s = 10.0 ** (x + yg[None, :] - default_cosmology().log_flux_constant(Z))
    log_l = log_ndtr((f - s) / sg) if upper else -0.5 * ((f - s) / sg) ** 2
    lp = logsumexp(np.stack([np.log(wj) + np.asarray(e.log_prob(yg[None, :], x)) for wj, e in zip(w, emus)]),
                   axis=0) + log_l
    p = np.exp(lp - lp.max(axis=1, keepdims=True))
    cum = np.concatenate([np.zeros((N, 1)), np.cumsum(0.5 * (p[:, 1:] + p[:, :-1]), axis=1)], axis=1)
    cum /= cum[:, -1:]
    pit = np.array([np.interp(yi, yg, ci) for yi, ci in zip(d["log_mu"], cum)])
    assert stats.kstest(pit, "uniform").pvalue > 1e-3
    se = np.sqrt(pj * (1 - pj) / N)
    np.testing.assert_array_less(np.abs(d["model_resp"].mean(axis=0) - pj), 4 * se + 1e-3)
    assert np.all(np.isfinite(d["log_density"]))


def test_prior_draws_are_the_generative_model(emus):
    """Prior draws: log M_HI uniform over the prior (KS), and log mu given log M_HI distributed as the lens-model
    mixture: its conditional CDF at the drawn pairs (the PIT) is uniform (KS)."""
    prior = I.LogUniformPrior(8.0, 11.0)
    w = np.array([0.3, 0.7])
    d = quadrature_draws(emus, 30.0, 5.0, prior, hrandom.rng(6), 10, weights=w, n_prior=N)
    x, y = d["prior_log_mhi"], d["prior_log_mu"]
    assert stats.kstest(x, stats.uniform(8.0, 3.0).cdf).pvalue > 1e-3
    pit = sum(wj * np.asarray(e.cdf(y, x)) for wj, e in zip(w, emus))
    assert stats.kstest(pit, "uniform").pvalue > 1e-3


def test_reconstruct_engines(emus):
    """``engine="auto"`` with fixed weights gives the quadrature's independent draws in the NUTS engine's groups and
    variables (ArviZ's loo works on them, no divergences to report); inferred weights cannot use it."""
    s0 = float(default_cosmology().hi_flux_jyhz(9.5, 10.0 ** 0.6, Z))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no convergence or range warning for exact draws inside the emulators' range
        idata = I.reconstruct(emus, s0, s0 / 6, "loguniform:8,11", num_chains=3, num_samples=400, seed=2)
    assert idata.posterior.attrs["engine"] == "quadrature"
    for g in ("posterior", "sample_stats", "log_likelihood", "posterior_predictive", "prior", "prior_predictive",
              "observed_data", "constant_data"):
        assert g in idata.groups(), g
    assert dict(idata.posterior.sizes) == {"chain": 3, "draw": 400, "source": 1, "lens_model": 2}
    post = idata.posterior
    c = float(idata.constant_data["log10_flux_const"].values[0])
    np.testing.assert_allclose(post["flux_model"].values, 10.0 ** (post["log_mhi"] + post["log_mu"] - c).values,
                               rtol=1e-12)
    np.testing.assert_allclose(post["model_resp"].values.sum(axis=-1), 1.0, rtol=1e-12)
    s = I.summarize(idata)[0]
    assert s["n_divergent"] == 0 and s["ess_bulk"] > 900  # independent draws: ESS about the 1200 draws
    assert np.isfinite(az.loo(idata, pointwise=True).elpd_loo)
    same = I.reconstruct(emus, s0, s0 / 6, "loguniform:8,11", num_chains=3, num_samples=400, seed=2)
    np.testing.assert_array_equal(same.posterior["log_mhi"].values, post["log_mhi"].values)  # seeded
    with pytest.raises(InputError, match="engine='quadrature' needs fixed"):
        I.reconstruct(emus, s0, s0 / 6, "loguniform:8,11", engine="quadrature", infer_weights=True)
    with pytest.raises(InputError, match="engine must be"):
        I.reconstruct(emus, s0, s0 / 6, "loguniform:8,11", engine="grid")
    with pytest.raises(InputError, match="cannot be produced"):
        I.reconstruct(emus, 1e9, 1.0, "loguniform:8,11")


def test_numpy_prior_helpers_are_the_priors():
    """The priors' NumPy density and draws (what the engine uses) are their JAX ones: log p equal to 1e-12 (log-uniform and
    an M*-based mixture), draws following the prior's CDF (KS)."""
    rel = lambda lm: (9.0 + 0.6 * (np.asarray(lm) - 10.0), np.full(np.shape(lm), 0.25))  # noqa: E731
    for prior in (I.LogUniformPrior(8.0, 11.0), I.MstarPrior(10.3, 0.1, 0.4, 0.1, relation=rel)):
        x = np.linspace(7.0, 12.0, 501)
        np.testing.assert_allclose(prior.log_prob_numpy(x), np.asarray(prior.log_prob(x)), rtol=0, atol=1e-12)
        d = prior.sample_numpy(hrandom.rng(9), N)
        xg = np.linspace(6.0, 13.0, 20001)
        pdf = np.exp(np.asarray(prior.log_prob(xg)))
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(xg))])
        assert stats.kstest(d, lambda v: np.interp(v, xg, cdf / cdf[-1])).pvalue > 1e-3
