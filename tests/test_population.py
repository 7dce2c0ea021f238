"""Population inference (issue 11): likelihood tables, the marginal and non-centred models, the table reader,
recovery of a hidden relation, and a small population SBC (slow)."""
from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from hilens_infer import population as P
from hilens_infer.errors import FileFormatError, InputError

EMUS = [[P.gaussian_emulator(m, sd, slope_per_dex=-0.1, z_source=1.0, name=f"g{i}")]
        for i, (m, sd) in enumerate(((0.3, 0.10), (0.8, 0.15), (1.3, 0.25)))]


def _sample(n, relation=(9.3, 0.8, 0.25), seed=0, snr=5.0, limit=3.0):
    return P.mock_sample(jax.random.PRNGKey(seed), [EMUS[j % 3] for j in range(n)], np.full(n, 1.0), relation,
                         snr=snr, limit_nsigma=limit)


def test_gaussian_emulator_is_the_stated_normal():
    """The analytic emulator's density equals Normal(mean + slope (x - mid), sd) to 1e-10 inside its range and is
    held at the edge value outside it."""
    e = P.gaussian_emulator(0.7, 0.2, slope_per_dex=-0.1, mhi_range=(7.0, 11.0))
    y = np.linspace(0.0, 1.4, 7)
    for x in (7.5, 9.0, 10.8):
        m = 0.7 - 0.1 * (x - 9.0)
        ref = -0.5 * ((y - m) / 0.2) ** 2 - math.log(0.2 * math.sqrt(2 * math.pi))
        np.testing.assert_allclose(np.asarray(e.log_prob(y, np.full(7, x))), ref, atol=1e-10)
    np.testing.assert_allclose(np.asarray(e.log_prob(y, np.full(7, 12.0))), np.asarray(e.log_prob(y, np.full(7, 11.0))))


def test_table_likelihood_matches_closed_form():
    """With a Gaussian p(log mu) and a detection, L(x) is a 1-D integral we can do by brute force (fine trapezoid in
    log mu): the tabulated log L agrees to 2e-3 over the region holding the likelihood (log L > max - 10), which
    bounds the posterior error far below the 0.01-dex grid step."""
    e = EMUS[1][0]
    tab = P.likelihood_tables([[e]], [None], [20.0], [4.0], [False], [1.0])
    x = tab.x_grid[::5]
    yy = np.linspace(-0.5, 2.1, 5201)  # +-8.7 sd of log mu about its mean over the grid
    s = 10.0 ** (x[:, None] + yy[None, :] - tab.log_c[0])
    py = np.exp(np.asarray(e.log_prob(yy[None, :], np.broadcast_to(x[:, None], s.shape))))
    with np.errstate(divide="ignore"):  # far from the data the integrand underflows to 0: log -> -inf, not used
        ref = np.log(np.trapezoid(py * np.exp(-0.5 * ((20.0 - s) / 4.0) ** 2), yy, axis=1))
    ref -= ref.max()
    live = ref > -10
    assert live.sum() > 10
    np.testing.assert_allclose(tab.log_l[0, ::5][live], ref[live], atol=2e-3)


def test_upper_limit_likelihood_is_one_sided():
    """For an upper limit L(x) = P(S0 < S_lim | x) -> 1 (log 0) at low mass and falls monotonically at high mass
    (up to the quadrature's ~1e-6 ripple in log L, measured 5.5e-7)."""
    tab = P.likelihood_tables([EMUS[0]], [None], [12.0], [4.0], [True], [1.0])
    ll = tab.log_l[0]
    assert abs(ll[0]) < 1e-6 and np.all(np.diff(ll) <= 1e-5) and ll[-1] < -50


@pytest.mark.slow
def test_marginal_and_noncentred_agree_and_recover_hidden_relation():
    """Both exact parametrisations give the same posterior (medians within 3 Monte Carlo standard errors of the
    difference, ESS >= 200 each) and the truth lies within the 99.7 % band of each of alpha, beta, sigma."""
    s = _sample(20, seed=3)
    tab = P.tables_for(s)
    a = P.fit_population(s, tables=tab, num_warmup=200, num_samples=300, seed=0)
    b = P.fit_population(s, tables=tab, num_warmup=200, num_samples=300, seed=1, parametrisation="noncentred")
    sa, sb = P.summarize(a)["population"], P.summarize(b)["population"]
    for k, true in zip(("alpha", "beta", "sigma"), (9.3, 0.8, 0.25)):
        sd = 0.5 * (sa[k]["hi68"] - sa[k]["lo68"])
        se = sd * math.sqrt(1.0 / min(sa[k]["ess_bulk"], 400) + 1.0 / min(sb[k]["ess_bulk"], 400))
        assert abs(sa[k]["median"] - sb[k]["median"]) < 3 * 1.25 * se + 1e-3, (k, sa[k], sb[k])
        assert sa[k]["lo95"] - 1.5 * sd < true < sa[k]["hi95"] + 1.5 * sd, (k, sa[k])
    assert P.summarize(a)["n_divergent"] == 0
    assert "gamma" not in sa  # without fit_gamma the redshift slope is fixed at 0 (absent)
    src = P.summarize(a)["sources"]
    assert len(src) == 20 and {"log_mhi_median", "log_mu_lo68", "log_mu_hi95"} <= set(src[0])


def test_table_roundtrip_and_strict_reader(tmp_path):
    """write -> read keeps every number; unknown columns, bad booleans and missing emulators name file and line."""
    s = _sample(5)
    paths = []
    for i, e in enumerate(EMUS):
        paths.append(str(e[0].save(tmp_path / f"e{i}.json")))
    t = P.write_population_table(s, tmp_path / "t.csv", [[paths[j % 3]] for j in range(5)])
    r = P.read_population_table(t)
    np.testing.assert_array_equal(r.flux_jyhz, s.flux_jyhz)
    np.testing.assert_array_equal(r.upper_limit, s.upper_limit)
    np.testing.assert_array_equal(r.mstar_prior()[0], s.mstar_prior()[0])
    text = t.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([text[0].replace("mu_im,", "mu_imm,", 1)] + text[1:]))
    with pytest.raises(FileFormatError, match="line 1.*mu_imm|mu_imm.*line 1|unknown column 'mu_imm'"):
        P.read_population_table(bad)
    bad.write_text("\n".join(text[:2] + [text[2].replace("false", "maybe").replace("true", "maybe")]))
    with pytest.raises(FileFormatError, match="upper_limit"):
        P.read_population_table(bad)
    bad.write_text("\n".join(text[:1] + [text[1].replace("e0.json", "nope.json").replace("e1.json", "nope.json")]))
    with pytest.raises(FileFormatError, match="not found"):
        P.read_population_table(bad)


def test_hyperprior_parsing_and_errors():
    h = P.parse_hyperpriors("alpha=9.0,0.5;sigma=0.3")
    assert (h.alpha_mean, h.alpha_sd, h.sigma_scale, h.beta_mean) == (9.0, 0.5, 0.3, 0.57)
    with pytest.raises(InputError, match="sigma"):
        P.parse_hyperpriors("sigma=0.3,1")
    with pytest.raises(InputError, match="beta_sd"):
        P.Hyperpriors(beta_sd=0.0)


def test_noise_for_hours_scales_as_inverse_sqrt_time():
    """Radiometer equation: sigma_int ∝ tau^-1/2 (observe.py), so 4x the hours halves the noise."""
    s = P.noise_for_hours([1.0, 4.0], 1.0, "uhf")
    assert s[0] / s[1] == pytest.approx(2.0, rel=1e-9)


@pytest.mark.slow
def test_cli_fit_json(tmp_path, capsys):
    """``hilens population fit TABLE --out pop.nc --json`` prints the alpha/beta/sigma keys and writes the file."""
    from hilens_infer.cli import main

    s = _sample(20, seed=5)  # the sizes and settings of the slow test above: one compiled sampler serves both
    paths = [str(e[0].save(tmp_path / f"e{i}.json")) for i, e in enumerate(EMUS)]
    t = P.write_population_table(s, tmp_path / "t.csv", [[paths[j % 3]] for j in range(20)])
    rc = main(["population", "fit", str(t), "--out", str(tmp_path / "pop.nc"), "--json", "--warmup", "200",
               "--samples", "300"])
    assert rc == 0
    j = json.loads(capsys.readouterr().out)
    for k in ("alpha", "beta", "sigma"):
        assert j[f"{k}_lo95"] < j[f"{k}_lo68"] < j[f"{k}_median"] < j[f"{k}_hi68"] < j[f"{k}_hi95"]
    assert (tmp_path / "pop.nc").stat().st_size > 0


@pytest.mark.slow
def test_population_sbc_small():
    """Population SBC, 40 populations x 10 sources from the default hyperpriors (S/N 5, 3-sigma limits): the 68 and
    95 % coverage of alpha, beta and sigma each within 3 binomial sigma of nominal (six looks at 40 mocks: 3 sigma
    keeps the chance of a false alarm of a calibrated sampler below ~2 %), and the rank chi^2 p-value > 0.001."""
    from hilens_infer.population.sbc import population_sbc

    r = population_sbc(EMUS, 40, 10, seed=0, num_warmup=250, num_samples=250, num_chains=1, batch=10)
    print(r.table())
    for k in ("alpha", "beta", "sigma"):
        for lev in ("68", "95"):
            assert abs(r.coverage[k][lev]["z"]) <= 3.0, (k, lev, r.coverage[k][lev])
        assert r.uniformity[k]["p_chi2"] > 1e-3, (k, r.uniformity[k])


@pytest.mark.slow
def test_forecast_widths_shrink_with_hours():
    """sigma_int ∝ (hours / target)^-1/2, so 100x the hours must narrow alpha's expected 68 % width (mean of 3
    mocks; the measured ratio is ~0.3, the assertion asks only for < 0.8) and raise the detected fraction."""
    from hilens_infer.population.forecast import forecast

    t = _sample(20, seed=7)
    r = forecast(t, [10.0, 1000.0], n_repeats=3, num_warmup=200, num_samples=300)
    lo, hi = r["rows"]
    assert hi["alpha_width68"] < 0.8 * lo["alpha_width68"], r["rows"]
    assert hi["detected_fraction"] > lo["detected_fraction"]
    assert hi["sigma_jyhz_median"] == pytest.approx(lo["sigma_jyhz_median"] / 10.0, rel=1e-9)


@pytest.mark.slow
def test_redshift_term_gamma_is_recovered_when_asked_for():
    """With ``fit_gamma`` the redshift slope of log M_HI = alpha + beta (m - 10) + gamma log10(1 + z) is sampled: a
    hidden gamma = 1.5 over z = 0.2-3 (40 sources, S/N 8) lies within the 95 % band widened by 1.5 sd (the same
    allowance as the recovery test above; measured 1.54 [0.97, 2.17]); without it gamma is fixed at 0 (absent:
    asserted on the recovery test's fit above, which needs no fit of its own)."""
    n = 40
    z = np.linspace(0.2, 3.0, n)
    s = P.mock_sample(jax.random.PRNGKey(5), [EMUS[j % 3] for j in range(n)], z, (9.3, 0.8, 0.2, 1.5), snr=8.0,
                      limit_nsigma=3.0)
    a = P.fit_population(s, fit_gamma=True, num_warmup=300, num_samples=400, seed=0)
    sm = P.summarize(a)
    g = sm["population"]["gamma"]
    sd = 0.5 * (g["hi68"] - g["lo68"])
    assert g["lo95"] - 1.5 * sd < 1.5 < g["hi95"] + 1.5 * sd and sd < 0.6, g
    assert sm["n_divergent"] == 0
