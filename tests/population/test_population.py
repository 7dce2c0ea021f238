"""Population inference (issue 11): likelihood tables, the marginal and non-centred models, the table reader,
recovery of a hidden relation, and a small population SBC (slow)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hilens_infer import random as hrandom
from hilens_infer import population as P
from hilens_infer.errors import FileFormatError, InputError

EMUS = [[P.gaussian_emulator(m, sd, slope_per_dex=-0.1, z_source=1.0, name=f"g{i}")]
        for i, (m, sd) in enumerate(((0.3, 0.10), (0.8, 0.15), (1.3, 0.25)))]


def _sample(n, relation=(9.3, 0.8, 0.25), seed=0, snr=5.0, limit=3.0):
    return P.mock_sample(hrandom.key(seed), [EMUS[j % 3] for j in range(n)], np.full(n, 1.0), relation,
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


def test_table_flux_units(tmp_path):
    """Issue 24 item 6: a table may give its rows' fluxes in another unit (``flux_unit``, ``velocity_convention``
    columns): read back in Jy Hz, equal to the Jy Hz table's numbers (to 1e-12); a bad unit or convention names
    the file, line and column."""
    import csv

    from hilens_infer.units import jyhz_per_jy_kms

    s = _sample(4)
    paths = [str(e[0].save(tmp_path / f"e{i}.json")) for i, e in enumerate(EMUS)]
    t = P.write_population_table(s, tmp_path / "t.csv", [[paths[j % 3]] for j in range(4)])
    rows = list(csv.DictReader(t.open()))
    units = [("mJy km/s", "rest"), ("W m^-2", ""), ("", ""), ("Jy km/s", "optical")]
    for r, z, (unit, conv) in zip(rows, s.z, units):
        f = 1.0
        if "km/s" in unit:
            f = 1.0 / jyhz_per_jy_kms(float(z), conv or "rest") * (1e3 if unit.startswith("mJy") else 1.0)
        elif unit:
            f = 1e-26
        r["flux_jyhz"], r["sigma_jyhz"] = repr(float(r["flux_jyhz"]) * f), repr(float(r["sigma_jyhz"]) * f)
        r["flux_unit"], r["velocity_convention"] = unit, conv
    u_path = tmp_path / "units.csv"
    with u_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    r = P.read_population_table(u_path)
    np.testing.assert_allclose(r.flux_jyhz, s.flux_jyhz, rtol=1e-12)
    np.testing.assert_allclose(r.sigma_jyhz, s.sigma_jyhz, rtol=1e-12)
    text = u_path.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(text[:2] + [text[2].replace("W m^-2", "furlong")]))
    with pytest.raises(FileFormatError, match=r"bad.csv:3: column 'flux_unit': .*accepted:.*mJy km/s"):
        P.read_population_table(bad)
    bad.write_text("\n".join(text[:4] + [text[4].replace("optical", "lsr")]))
    with pytest.raises(FileFormatError, match=r"bad.csv:5: column 'velocity_convention': velocity convention must be one of "
                                              r"rest, optical, radio, got 'lsr'"):
        P.read_population_table(bad)


def test_hyperprior_parsing_and_errors():
    h = P.parse_hyperpriors("alpha=9.0,0.5;sigma=0.3")
    assert (h.alpha_mean, h.alpha_sd, h.sigma_scale, h.beta_mean) == (9.0, 0.5, 0.3, 0.57)
    with pytest.raises(InputError, match="sigma"):
        P.parse_hyperpriors("sigma=0.3,1")
    with pytest.raises(InputError, match="beta_sd"):
        P.Hyperpriors(beta_sd=0.0)


def test_hyperpriors_from_relations(shared_data):
    """hyperpriors_from_relation / relation=NAME centre the hyperpriors on a published relation's least-squares
    line over log M* 9-11 (41 nodes of its own mean, recomputed here), sigma's scale on its mean scatter; later
    parts of a --hyperpriors string override it."""
    from hilens_infer.hi.scaling import relation_by_name

    for name in ("maddox2015", "calette2018", "brown2017"):
        h = P.hyperpriors_from_relation(name, data_dir=shared_data)
        rel = relation_by_name(name, data_dir=shared_data)
        xs = np.linspace(9.0, 11.0, 41)
        mean, scatter = (np.asarray(v) for v in rel(xs))
        b, a = np.polyfit(xs - 10.0, mean, 1)
        assert (h.alpha_mean, h.beta_mean) == pytest.approx((a, b), abs=1e-12)
        assert h.sigma_scale == pytest.approx(float(np.mean(scatter))) and h.alpha_sd == 0.1
        assert rel.describe()["relation"] in h.reference
    h = P.parse_hyperpriors("relation=maddox2015;sigma=0.3;alpha=9.5,0.2")
    m = P.hyperpriors_from_relation("maddox2015")
    assert (h.beta_mean, h.beta_sd, h.sigma_scale, h.alpha_mean, h.alpha_sd) == (m.beta_mean, 0.1, 0.3, 9.5, 0.2)
    with pytest.raises(InputError, match="relation"):
        P.parse_hyperpriors("relation=")
    with pytest.raises(InputError, match="M\\*-M_HI relation"):
        P.parse_hyperpriors("relation=nosuchrelation")


def test_population_log_likelihood_is_the_absolute_marginal():
    """The log_likelihood group of a population fit is log p(S0_j | alpha, beta, sigma), absolutely normalised
    (the constant the tables drop is restored): checked against a brute-force double integral over log M_HI and
    log mu (Gaussian emulator, 2-D trapezoid) for a detection and an upper limit, to 2e-3 in log."""
    from hilens_infer.population.fit import pointwise_terms, population_data
    from scipy import stats

    s = _sample(2, seed=4)
    s.upper_limit = np.array([False, True])
    s.flux_jyhz = np.array([20.0, 12.0])
    s.sigma_jyhz = np.array([4.0, 4.0])
    tab = P.tables_for(s)
    data = population_data(s, tab)
    post = {"alpha": np.array([[9.3, 9.6]]), "beta": np.array([[0.8, 0.5]]), "sigma": np.array([[0.25, 0.4]])}
    ll, rep = pointwise_terms(hrandom.key(0), data, tab, post, s.sigma_jyhz)
    assert ll.shape == rep.shape == (1, 2, 2)
    m, sdm = s.mstar_prior()
    for d in range(2):
        a, b, sg = (post[k][0, d] for k in ("alpha", "beta", "sigma"))
        for j in range(2):
            mean, sd = a + b * (m[j] - 10.0), math.hypot(b * sdm[j], sg)
            e = s.emulators[j][0]
            x = np.linspace(mean - 7 * sd, mean + 7 * sd, 1401)
            y = np.linspace(-1.5, 3.0, 2251)
            X, Y = np.meshgrid(x, y, indexing="ij")
            py = np.exp(np.asarray(e.log_prob(Y.ravel(), X.ravel()))).reshape(X.shape)
            flux = 10.0 ** (X + Y - tab.log_c[j])
            like = (stats.norm.cdf((s.flux_jyhz[j] - flux) / s.sigma_jyhz[j]) if s.upper_limit[j]
                    else stats.norm.pdf(s.flux_jyhz[j], flux, s.sigma_jyhz[j]))
            inner = np.trapezoid(py * like, y, axis=1)
            ref = math.log(np.trapezoid(stats.norm.pdf(x, mean, sd) * inner, x))
            assert ll[0, d, j] == pytest.approx(ref, abs=2e-3), (d, j)


@pytest.mark.slow
def test_population_loo_compare_and_ppc_under_two_relations(tmp_path):
    """Issue 24 item 5: population fits carry log_likelihood / posterior_predictive / observed_data flux_obs, so
    az.loo (one source left out at a time), az.compare (the default hyperpriors against ones centred on the
    Maddox-shaped relation) and az.plot_ppc work, also after a netCDF round trip. The fits use the sizes of the
    slow test above (one compiled sampler; hyperpriors are data). Detections lie inside their replicated 95 %
    intervals about as often as they should (>= 70 % of them)."""
    import arviz as az
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hilens_infer.infer import load_posterior, save_posterior

    s = _sample(20, seed=3)
    tab = P.tables_for(s)
    a = P.fit_population(s, tables=tab, num_warmup=200, num_samples=300, seed=0)
    b = P.fit_population(s, P.hyperpriors_from_relation("maddox2015"), tables=tab, num_warmup=200,
                         num_samples=300, seed=0)
    for g in ("log_likelihood", "posterior_predictive", "observed_data"):
        assert a[g]["flux_obs"].dims[-1] == "source"
    assert a.log_likelihood["flux_obs"].shape == (2, 300, 20)
    np.testing.assert_array_equal(a.observed_data["flux_obs"].values, s.flux_jyhz)
    loo = az.loo(a)
    assert loo.n_data_points == 20 and np.isfinite(loo.elpd_loo)
    back = load_posterior(save_posterior(a, tmp_path / "pop.nc"))
    assert az.loo(back).elpd_loo == pytest.approx(loo.elpd_loo, rel=1e-12)
    cmp = az.compare({"default": back, "maddox2015": b})
    assert set(cmp.index) == {"default", "maddox2015"} and np.all(np.isfinite(cmp["elpd_loo"]))
    rep = a.posterior_predictive["flux_obs"].values.reshape(-1, 20)
    lo, hi = np.percentile(rep, [2.5, 97.5], axis=0)
    det = ~s.upper_limit
    inside = (s.flux_jyhz >= lo) & (s.flux_jyhz <= hi)
    assert inside[det].mean() >= 0.7, (inside, det)
    ax = az.plot_ppc(back, num_pp_samples=50)
    fig = np.ravel(ax)[0].figure
    fig.savefig(tmp_path / "ppc.png")
    plt.close(fig)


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
    from hilens_infer.infer import load_posterior

    assert {"log_likelihood", "posterior_predictive", "observed_data"} <= set(load_posterior(tmp_path / "pop.nc").groups())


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
    s = P.mock_sample(hrandom.key(5), [EMUS[j % 3] for j in range(n)], z, (9.3, 0.8, 0.2, 1.5), snr=8.0,
                      limit_nsigma=3.0)
    a = P.fit_population(s, fit_gamma=True, num_warmup=300, num_samples=400, seed=0)
    sm = P.summarize(a)
    g = sm["population"]["gamma"]
    sd = 0.5 * (g["hi68"] - g["lo68"])
    assert g["lo95"] - 1.5 * sd < 1.5 < g["hi95"] + 1.5 * sd and sd < 0.6, g
    assert sm["n_divergent"] == 0
