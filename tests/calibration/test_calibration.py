"""Calibration: quadrature posteriors, SBC statistics, bias experiment, relative-uncertainty curves.

Fast tests use FAKE ensembles (simset.synthetic_simset) and their emulators; the ``slow`` tests are the
issue's acceptance checks on the demo source with fresh ray-traced mocks (1000 SBC reconstructions,
1000 bias realisations) and the NUTS sampler checked against the exact quadrature posterior.
"""
import math
import warnings

import numpy as np
import pytest

from hilens_infer import random as hrandom
import hilens_infer  # noqa: F401
from hilens_infer import calibration as C
from hilens_infer.cosmology import default_cosmology
from hilens_infer.emulator import fit_emulator
from hilens_infer.errors import InputError
from hilens_infer.infer import LogUniformPrior, grid_posterior, quadrature_posteriors
from hilens_infer.plots.calibration import plot_relative_uncertainty
from hilens_infer.raytrace import FAST_GRID_SETTINGS
from hilens_infer.simset import SyntheticMuModel, synthetic_simset
from hilens_infer.simulate import ForwardModel, fresh_key

PRIOR = LogUniformPrior(8.0, 11.0)


@pytest.fixture(scope="module")
def fake():
    """A fake ensemble with a skewed, bimodal p(log mu | log M) and its emulator (fitted quickly)."""
    ds = synthetic_simset(hrandom.key(3), 3000, (8.0, 11.0), SyntheticMuModel(), source="fake",
                          lens_model="fake-lens", z_source=0.7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        emu = fit_emulator(ds, adam_steps=500, lbfgs_steps=40)
    return ds, emu


# ------------------------------------------------------------------------------------------------
# statistics helpers
# ------------------------------------------------------------------------------------------------
def test_sbc_ranks_and_uniformity():
    rng = hrandom.rng(0)
    n, L = 2000, 99
    truth = rng.normal(size=n)
    draws = rng.normal(size=(n, L))  # calibrated: truth and draws from the same distribution
    r = C.sbc_ranks(truth, draws)
    assert r.min() >= 0 and r.max() <= L
    u = C.rank_uniformity(r, L)
    assert u["dof"] == 19 and sum(u["counts"]) == n
    assert np.allclose(u["expected"], n / 20)
    assert u["p_chi2"] > 0.001 and u["p_ks"] > 0.001
    # overconfident posterior (draws too narrow): U-shaped ranks, rejected
    bad = C.rank_uniformity(C.sbc_ranks(truth, 0.5 * rng.normal(size=(n, L))), L)
    assert bad["p_chi2"] < 1e-6 and bad["p_ks"] < 1e-6
    with pytest.raises(InputError):
        C.sbc_ranks(truth, draws[:10])


def test_interval_coverage_binomial_errors():
    inside = np.r_[np.ones(680, bool), np.zeros(320, bool)]
    c = C.interval_coverage(inside, 0.68)
    assert c["fraction"] == pytest.approx(0.68) and c["n"] == 1000
    assert c["sigma_nominal"] == pytest.approx(math.sqrt(0.68 * 0.32 / 1000))
    assert c["within_2sigma"] and c["z"] == pytest.approx(0.0)
    c2 = C.interval_coverage(np.r_[np.ones(600, bool), np.zeros(400, bool)], 0.68)
    assert not c2["within_2sigma"] and c2["z"] < -5


# ------------------------------------------------------------------------------------------------
# the quadrature engine
# ------------------------------------------------------------------------------------------------
def _brute_force_posterior(emu, flux, sigma, prior, x):
    """p(x | S0) on grid x by a dense rectangle rule over y with the emulator's own density (independent code)."""
    c = math.log10(49.7 * float(default_cosmology().luminosity_distance_mpc(emu.z_source)) ** 2)
    y = np.linspace(-0.5, 2.5, 6001)
    X, Y = np.meshgrid(x, y, indexing="ij")
    lp = np.asarray(emu.log_prob(Y, X))
    s = 10.0 ** (X + Y - c)
    like = np.exp(-0.5 * ((flux - s) / sigma) ** 2)
    post = np.exp(np.asarray(prior.log_prob(x))) * np.sum(np.exp(lp) * like, axis=1)
    return post / np.trapezoid(post, x)


@pytest.mark.parametrize("snr", [0.7, 5.0, 40.0])
def test_quadrature_matches_brute_force(fake, snr):
    _, emu = fake
    mu = float(C.median_mu(emu, 9.6)[0])
    s = float(default_cosmology().hi_flux_jyhz(9.6, mu, emu.z_source))
    q = quadrature_posteriors(emu, s, s / snr, PRIOR)
    ref = _brute_force_posterior(emu, s, s / snr, PRIOR, q.log_mhi)
    cref = np.concatenate([[0], np.cumsum(0.5 * (ref[1:] + ref[:-1]) * np.diff(q.log_mhi))])
    assert np.max(np.abs(q.cdf[0] - cref / cref[-1])) < 2e-3
    assert q.pdf.shape == (1, q.log_mhi.size) and np.trapezoid(q.pdf[0], q.log_mhi) == pytest.approx(1.0)


def test_quadrature_noise_free_limit_is_the_emulator_width(fake):
    """sigma_S -> 0: p(x | S0) ∝ p(x) p(y = log S0 + c - x | x), whose width is the emulator's (lensing only)."""
    _, emu = fake
    mu = float(C.median_mu(emu, 9.0)[0])
    s = float(default_cosmology().hi_flux_jyhz(9.0, mu, emu.z_source))
    q = quadrature_posteriors(emu, s, s * 1e-5, PRIOR, n_x=2048)
    c = math.log10(49.7 * float(default_cosmology().luminosity_distance_mpc(emu.z_source)) ** 2)
    x = q.log_mhi
    ref = np.exp(np.asarray(emu.log_prob(np.log10(s) + c - x, x)))
    ref /= np.trapezoid(ref, x)
    assert np.max(np.abs(q.pdf[0] - ref)) < 0.01 * ref.max()
    assert q.summary()[0]["log_mhi_median"] == pytest.approx(9.0, abs=0.03)


def test_quadrature_agrees_with_raw_draw_grid_posterior(fake):
    """The emulator-based quadrature against infer.grid_posterior (raw draws, no emulator) at several S/N.

    The raw-draw posterior from 3000 draws has its own Monte Carlo error, measured here by bootstrap (20
    resamples of the draws); the two must agree within 3 bootstrap sigma plus 0.01 dex for the emulator's
    smoothing. (A fixed 0.03 dex failed on another seed at S/N 5: 0.039 at the 16 % point, where the raw-draw
    quantile's bootstrap sigma is ~0.015 dex.)
    """
    ds, emu = fake
    fl = np.array([0.5, 3.0, 15.0, 60.0])
    levels = [0.16, 0.5, 0.84]
    q = quadrature_posteriors(emu, fl, fl / 5, PRIOR).quantile(levels)
    rng = hrandom.rng(11)
    n = ds.sizes["draw"]
    boots = [ds.isel(draw=rng.integers(0, n, n)) for _ in range(20)]
    for i, f in enumerate(fl):
        g = grid_posterior(ds, f, f / 5, PRIOR).quantile(levels)
        sd = np.std([grid_posterior(b, f, f / 5, PRIOR).quantile(levels) for b in boots], axis=0, ddof=1)
        assert np.all(np.abs(q[i] - g) < 3 * sd + 0.01), (f, q[i], g, sd)


def test_quadrature_upper_limit_and_mixture(fake):
    _, emu = fake
    s_lim = 2.0
    q = quadrature_posteriors([emu, emu], s_lim, 0.5, PRIOR, upper_limit=True, weights=[0.3, 0.7])
    m = q.summary()[0]
    assert 8.0 <= m["log_mhi_lo95"] < m["log_mhi_median"] < m["log_mhi_hi95"] < 11.0
    q1 = quadrature_posteriors(emu, s_lim, 0.5, PRIOR, upper_limit=True)
    assert np.allclose(q.cdf, q1.cdf, atol=1e-9)  # the same emulator twice = that emulator
    with pytest.raises(InputError):
        quadrature_posteriors(emu, 1.0, 0.0, PRIOR)
    with pytest.raises(InputError):
        quadrature_posteriors(emu, 1.0, 0.1, PRIOR, weights=[0.5, 0.5])


def test_sbc_on_emulator_data_is_calibrated(fake):
    """SBC machinery: mocks drawn from the emulator itself must give calibrated quadrature posteriors."""
    _, emu = fake
    r = C.run_sbc(None, emu, PRIOR, 600, data_from="emulator", seed=1)
    assert r.n == 600 and r.ranks.max() <= r.n_rank_draws == 99
    for c in r.coverage.values():
        assert abs(c["fraction"] - c["nominal"]) <= 3 * c["sigma_nominal"], c
    assert r.uniformity["p_chi2"] > 1e-3
    d = r.to_dict(arrays=True)
    assert len(d["truths"]) == 600 and d["engine"] == "quadrature"
    with pytest.raises(InputError):
        C.run_sbc(None, emu, PRIOR, 10)  # ray tracing needs a forward model


def test_relative_uncertainty_curves(fake, tmp_path):
    _, emu = fake
    cur = C.relative_uncertainty_curves(emu, PRIOR, np.array([8.5, 9.5, 10.5]))
    assert np.all(np.diff(cur["flux_jyhz"]) > 0)
    # noise widens the posterior; the 95 % interval is wider than the 68 %
    assert np.all(cur["d68_noise"] > cur["d68_lensing"])
    assert np.all(cur["d95_lensing"] > cur["d68_lensing"]) and np.all(cur["d95_noise"] > cur["d68_noise"])
    fig = plot_relative_uncertainty(cur)
    fig.savefig(tmp_path / "c.png", dpi=110)
    assert (tmp_path / "c.png").stat().st_size > 1000
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_forward_model_fresh_draws_match_single_disk_tracing():
    """ForwardModel.draw (simulation grids) gives the mu of magnify_hi_disk for the same disk, and S_HI, within the
    tracer's accuracy (default settings: FAST_GRID_SETTINGS trades up to a few % on nearly edge-on disks, e.g.
    3.3 % at i = 86.5 deg here, for speed; calibration studies share them between simulation and mocks)."""
    from hilens_infer.raytrace import magnify_hi_disk
    from hilens_infer.simulate import SimulationConfig
    from hilens_infer.sources import Source

    spec = "sis:theta_e=20,ra=39.97134,dec=-1.58226"
    src = Source(name="sis-test", z=1.0, ra_deg=39.97134 + 8.0 / 3600, dec_deg=-1.58226 + 3.0 / 3600)
    fm = ForwardModel(src, spec, SimulationConfig(prior="uniform:9,9.5"), z_lens=0.375)
    d = fm.draw(fresh_key(0), np.array([9.1, 9.3, 9.45]))
    assert set(d) >= {"log_mhi", "r_c", "inc_deg", "pa_deg", "mu", "flux_jyhz"}
    for i in range(3):
        r = magnify_hi_disk(fm.lens, fm.centre[0], fm.centre[1], src.z, d["log_mhi"][i], d["inc_deg"][i],
                            d["pa_deg"][i], r_c=d["r_c"][i])
        assert d["mu"][i] == pytest.approx(r.mu, rel=5e-3)
        assert d["flux_jyhz"][i] == pytest.approx(r.mu * 10 ** d["log_mhi"][i] * r.flux_per_mass, rel=5e-3)
    d2 = fm.draw(fresh_key(0), np.array([9.1, 9.3, 9.45]))
    assert np.array_equal(d["mu"], d2["mu"])  # same key, same numbers


# ------------------------------------------------------------------------------------------------
# acceptance checks on the demo source (slow)
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_model():
    """The demo source behind the demo cluster: 3000 simulated draws (fast grids), emulator, forward model."""
    from hilens_infer.simulate import SimulationConfig

    cfg = SimulationConfig(n=3000, prior="uniform:8,11", chunk=3000, seed=0, settings=FAST_GRID_SETTINGS)
    r = C.prepare_emulator("demo-source", "demo-cluster", config=cfg)
    fm = ForwardModel("demo-source", "demo-cluster", cfg)
    return r["emulator"], fm, r["validation"]


@pytest.mark.slow
def test_sbc_demo_source_1000_fresh_mocks_calibrated(demo_model):
    """Issue acceptance: 1000 SBC reconstructions with FRESH ray-traced mocks, coverage within binomial 2 sigma."""
    emu, fm, _ = demo_model
    r = C.run_sbc(fm, emu, PRIOR, 1000, seed=0)
    print(r.table())
    assert r.n == 1000
    for k, c in r.coverage.items():
        assert c["within_2sigma"], (k, c)
    assert r.uniformity["p_chi2"] > 0.01 and r.uniformity["p_ks"] > 0.01
    assert np.all(r.flux_true > 0) and np.all(r.mu_true > 1)


@pytest.mark.slow
def test_bias_experiment_demo_source_within_0p1_dex(demo_model):
    """Issue acceptance: mean recovered log M_HI within 0.1 dex of the truth at 5 sigma (1000 realisations)."""
    emu, fm, _ = demo_model
    rows = [C.bias_experiment(fm, emu, 9.8, PRIOR, 1000, seed=0),
            C.bias_experiment(fm, emu, 9.8, PRIOR, 1000, seed=0, mu_mode="fresh")]
    print(C.bias_table(rows))
    b = rows[0]
    assert abs(b.bias) < 0.1
    lo, hi = b.spread68
    assert lo < 9.8 < hi
    assert b.coverage["68"]["fraction"] == pytest.approx(0.68, abs=3 * b.coverage["68"]["sigma_nominal"])
    assert b.coverage["95"]["fraction"] == pytest.approx(0.95, abs=3 * b.coverage["95"]["sigma_nominal"])
    assert abs(rows[1].bias) < 0.1
    assert "| demo-source / demo-cluster |" in C.bias_table(rows)


@pytest.mark.slow
def test_nuts_sbc_demo_source_matches_quadrature(demo_model):
    """The sampler: NUTS (mass parametrisation) posteriors of 300 SBC mocks (2 chains x 100 draws each) agree with
    the exact quadrature posteriors of the same mocks: medians, and the coverage of their intervals.

    NUTS intervals come from 200 correlated draws: their 2.5/97.5 % quantiles scatter and fall short of the tails,
    so the NUTS 95 % coverage sits ~1-3 % below the exact one by Monte Carlo error alone. The check is therefore
    NUTS coverage = quadrature coverage within 0.05, and the quadrature coverage within 3 binomial sigma of nominal
    (the 1000-mock quadrature SBC above holds the 2-sigma acceptance check)."""
    emu, fm, _ = demo_model
    r = C.run_sbc(fm, emu, PRIOR, 300, seed=5, engine="nuts")
    q = C.run_sbc(fm, emu, PRIOR, 300, seed=5)  # the same mocks with the quadrature engine
    print(r.table(), q.table(), sep="\n")
    assert np.array_equal(q.flux_obs, r.flux_obs)
    for k in ("68", "95"):
        assert abs(r.coverage[k]["fraction"] - q.coverage[k]["fraction"]) <= 0.05, k
        c = q.coverage[k]
        assert abs(c["fraction"] - c["nominal"]) <= 3 * c["sigma_nominal"], c
    sd = 0.5 * (q.hi68 - q.lo68)
    assert np.sqrt(np.mean(((r.median - q.median) / sd) ** 2)) < 0.25
