"""Tests of the HI-mass inference (NumPyro/NUTS), the grid method and the emulate/reconstruct CLI.

The non-slow tests share one NUTS configuration (2 lens models, log-uniform prior, 4 chains x 500
draws after 300 warmup) so that the compiled sampler is reused; the slow ones are the statistical
cross-checks against the direct grid method on large synthetic ensembles.
"""
import argparse
import importlib.util
import json
import math
import warnings

import arviz as az
import jax
import numpy as np
import pytest
from scipy import stats

from hilens_infer import random as hrandom
import hilens_infer  # noqa: F401
from hilens_infer import infer as I
from hilens_infer.infer.stack import prepare
from hilens_infer.cosmology import default_cosmology
from hilens_infer.emulator import fit_emulator
from hilens_infer.errors import ConvergenceWarning, EmulatorWarning, InputError
from hilens_infer.plots.infer import plot_corner
from hilens_infer.simset import SyntheticMuModel, synthetic_simset

FAST = dict(num_chains=4, num_warmup=300, num_samples=500, num_prior_samples=1000, engine="nuts")
MODEL_B = SyntheticMuModel(base=0.30, slope=-0.10, amp2=0.1)
PRIOR = I.LogUniformPrior(8.2, 10.8)
Z = 0.5


def flux_of(log_mhi, log_mu):
    return float(default_cosmology().hi_flux_jyhz(log_mhi, 10.0 ** log_mu, Z))


@pytest.fixture(scope="module")
def sims():
    a = synthetic_simset(hrandom.key(11), 8000, (8.0, 11.0), SyntheticMuModel(), lens_model="A", seed=11)
    b = synthetic_simset(hrandom.key(12), 8000, (8.0, 11.0), MODEL_B, lens_model="B", seed=12)
    return a, b


@pytest.fixture(scope="module")
def emus(sims):
    return [fit_emulator(s) for s in sims]


@pytest.fixture(scope="module")
def detection(emus):
    s0 = flux_of(9.4, 0.45)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        idata = I.reconstruct(emus, s0, s0 / 8.0, PRIOR, seed=3, **FAST)
    return s0, idata


# ---- priors --------------------------------------------------------------------------------------

def test_loguniform_prior():
    p = I.LogUniformPrior(8.0, 10.0)
    np.testing.assert_allclose(np.asarray(p.log_prob(np.array([8.5, 9.9]))), np.log(0.5))
    assert np.isneginf(np.asarray(p.log_prob(10.5)))
    assert p.describe() == "loguniform:8,10" and p.median() == 9.0
    with pytest.raises(InputError, match="lo < hi"):
        I.LogUniformPrior(10.0, 8.0)
    with pytest.raises(InputError, match="finite"):
        I.LogUniformPrior(float("nan"), 8.0)


def test_mstar_prior_propagates_both_errors():
    """Linear relation: log M_HI ~ N(a + b (m_im - mu_im), sqrt(s^2 + b^2 (e_m^2 + e_mu^2))) exactly."""
    a, b, scat = 9.0, 0.6, 0.25
    rel = lambda lm: (a + b * (np.asarray(lm) - 10.0), np.full(np.shape(lm), scat))  # noqa: E731
    p = I.MstarPrior(10.5, 0.1, 0.3, 0.2, relation=rel)
    assert p.log_mstar_mean == pytest.approx(10.2) and p.log_mstar_sd == pytest.approx(np.hypot(0.1, 0.2))
    lw, m, s = p.components()
    w = np.exp(lw)
    mean = np.sum(w * m)
    var = np.sum(w * (s**2 + m**2)) - mean**2
    assert mean == pytest.approx(a + b * 0.2, abs=1e-10)
    assert np.sqrt(var) == pytest.approx(np.sqrt(scat**2 + b**2 * (0.1**2 + 0.2**2)), rel=1e-8)
    # density integrates to one; a scalar-only relation gives the same prior
    x = np.linspace(6, 12, 6001)
    assert np.trapezoid(np.exp(np.asarray(p.log_prob(x))), x) == pytest.approx(1.0, abs=1e-8)
    p2 = I.MstarPrior(10.5, 0.1, 0.3, 0.2, relation=lambda v: (a + b * (float(v) - 10.0), scat))
    np.testing.assert_allclose(p2.components()[1], m)
    with pytest.raises(InputError, match="err_log_mu_im"):
        I.MstarPrior(10.5, 0.1, 0.3, -0.2, relation=rel)
    with pytest.raises(InputError, match="scatter"):
        I.MstarPrior(10.5, 0.1, 0.3, 0.2, relation=lambda v: (9.0 + 0 * np.asarray(v), 0 * np.asarray(v)))


def test_mstar_prior_default_relation():
    if importlib.util.find_spec("hilens_infer.hi.scaling") is None:
        with pytest.raises(InputError, match="maddox_log_mhi"):
            I.MstarPrior(10.0, 0.1, 0.3, 0.1)
    else:
        p = I.MstarPrior(10.0, 0.1, 0.3, 0.1)
        assert np.isfinite(p.median())


def test_parse_prior():
    assert I.parse_prior("loguniform:8,11") == I.LogUniformPrior(8.0, 11.0)
    p = I.parse_prior("mstar:10.5,0.1,0.3,0.05", relation=lambda v: (9.0 + 0 * np.asarray(v), 0.3 + 0 * np.asarray(v)))
    assert isinstance(p, I.MstarPrior) and p.err_log_mu_im == 0.05
    for bad in ("uniform:8,11", "loguniform:8", "mstar:1,2,3", "loguniform:a,b", "8,11"):
        with pytest.raises(InputError):
            I.parse_prior(bad)


# ---- bad input -------------------------------------------------------------------------------------

def test_bad_inputs_are_named_errors(emus):
    s0 = flux_of(9.4, 0.45)
    for sigma in (0.0, -1.0):
        with pytest.raises(InputError, match="sigma"):
            I.reconstruct(emus, s0, sigma, PRIOR)
    for f in (float("nan"), float("inf")):
        with pytest.raises(InputError, match="flux"):
            I.reconstruct(emus, f, 1.0, PRIOR)
    with pytest.raises(InputError, match="2 lens model"):
        I.reconstruct(emus, s0, 1.0, PRIOR, weights=[1.0])
    with pytest.raises(InputError, match="sum to 1"):
        I.reconstruct(emus, s0, 1.0, PRIOR, weights=[0.5, 0.6])
    with pytest.raises(InputError, match=">= 0"):
        I.reconstruct(emus, s0, 1.0, PRIOR, weights=[1.5, -0.5])
    with pytest.raises(InputError, match="not both"):
        I.reconstruct(emus, s0, 1.0, PRIOR, weights=[0.5, 0.5], infer_weights=True)
    import dataclasses
    other = dataclasses.replace(emus[1], provenance={**emus[1].provenance, "source": "another-galaxy"})
    with pytest.raises(InputError, match="different sources"):
        I.reconstruct([emus[0], other], s0, 1.0, PRIOR)
    with pytest.raises(InputError, match="cannot be produced"):
        I.reconstruct(emus, 1e9, 1.0, PRIOR)
    with pytest.raises(InputError, match="no emulator"):
        I.reconstruct([], s0, 1.0, PRIOR)
    with pytest.raises(InputError, match="prior"):
        I.reconstruct(emus, s0, 1.0, (8.0, 11.0))
    with pytest.raises(InputError, match="z_source"):
        I.reconstruct(emus, s0, 1.0, PRIOR, z_source=0.7)


def test_prior_beyond_emulator_range_warns_with_distance(emus):
    src = I.SourceInput(emus, flux_of(9.4, 0.45), 2.0, I.LogUniformPrior(7.5, 11.2))
    with pytest.warns(EmulatorWarning, match=r"0\.500 dex below and 0\.200 dex above"):
        prepare([src], None)


# ---- one fast NUTS run -------------------------------------------------------------------------------

def test_inference_data_layout(detection, tmp_path):
    s0, idata = detection
    for g in ("posterior", "sample_stats", "observed_data", "prior", "prior_predictive", "constant_data"):
        assert g in idata.groups()
    post = idata.posterior
    assert post["log_mhi"].dims == ("chain", "draw", "source")
    assert post["model_resp"].dims == ("chain", "draw", "source", "lens_model")
    assert list(post["lens_model"].values) == ["A", "B"]
    assert post.sizes["chain"] == 4 and post.sizes["draw"] == 500
    np.testing.assert_allclose(post["model_resp"].sum("lens_model"), 1.0, rtol=1e-12)
    # S_HI = mu M / (49.7 D_L^2) on every draw (METHOD.md)
    dl = float(idata.constant_data["d_l_mpc"].values[0])
    s_hi = post["mu_hi"] * 10.0 ** post["log_mhi"] / (49.7 * dl**2)
    np.testing.assert_allclose(s_hi, post["flux_model"], rtol=1e-10)
    np.testing.assert_allclose(idata.observed_data["flux_obs"].values, [s0])
    cd = idata.constant_data
    assert float(cd["sigma_jyhz"].values[0]) == pytest.approx(s0 / 8.0)
    np.testing.assert_allclose(cd["weights"].values, [[0.5, 0.5]])
    assert float(cd["prior_lo"].values[0]) == 8.2 and int(cd["upper_limit"].values[0]) == 0
    assert idata.attrs["sampler"] == "NUTS" and json.loads(idata.attrs["lens_models"]) == [["A", "B"]]
    # prior group = the prior: log M_HI uniform on [8.2, 10.8]
    pr = idata.prior["log_mhi"].values.ravel()
    assert pr.min() >= 8.2 and pr.max() <= 10.8 and stats.kstest(pr, "uniform", (8.2, 2.6)).pvalue > 1e-3
    path = I.save_posterior(idata, tmp_path / "post.nc")
    back = I.load_posterior(path)
    np.testing.assert_array_equal(back.posterior["log_mhi"].values, post["log_mhi"].values)
    assert back.attrs["sampler"] == "NUTS"
    fig = plot_corner(idata)
    assert len(fig.axes) == 9
    fig.savefig(tmp_path / "corner.png", dpi=100)
    assert (tmp_path / "corner.png").stat().st_size > 1000


def test_summary_and_convergence(detection, sims):
    s0, idata = detection
    assert int(idata.constant_data["flux_parametrisation"].values[0]) == 1  # auto: a detection
    s = I.summarize(idata)[0]
    for k in ("log_mhi_median", "log_mhi_lo68", "log_mhi_hi68", "log_mhi_lo95", "log_mhi_hi95", "mu_median"):
        assert np.isfinite(s[k])
    assert s["log_mhi_lo95"] < s["log_mhi_lo68"] < s["log_mhi_median"] < s["log_mhi_hi68"] < s["log_mhi_hi95"]
    assert sum(s["model_probabilities"].values()) == pytest.approx(1.0)
    assert s["r_hat"] <= 1.01 and s["ess_bulk"] >= 400 and s["n_divergent"] == 0
    # loose agreement with the grid method here (8000 draws, 2000 NUTS draws); the strict check is slow
    g = I.grid_posterior(list(sims), s0, s0 / 8.0, PRIOR).summary()
    assert abs(s["log_mhi_median"] - g["log_mhi_median"]) < 0.04
    for m in ("A", "B"):
        assert abs(s["model_probabilities"][m] - g["model_probabilities"][m]) < 0.08


def test_arviz_loo_compare_and_ppc(detection, emus, tmp_path):
    """Issue 24 item 5: the posterior file has ``log_likelihood`` and ``posterior_predictive`` groups (flux_obs per
    chain, draw, source) beside ``observed_data``, so that az.loo, az.compare and az.plot_ppc work, also after a
    round trip through netCDF. The log-likelihood is Normal(S0 | flux_model, sigma) on every draw; the replicates
    scatter about flux_model by sigma. A second fit of the same flux under a narrower prior (same sampler
    configuration, so no new compile) makes the comparison."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s0, idata = detection
    sig = s0 / 8.0
    for g in ("log_likelihood", "posterior_predictive", "observed_data"):
        assert "flux_obs" in idata[g]
    ll = idata.log_likelihood["flux_obs"]
    assert ll.dims == ("chain", "draw", "source") and idata.posterior_predictive["flux_obs"].dims == ll.dims
    fm = idata.posterior["flux_model"].values
    np.testing.assert_allclose(ll.values, stats.norm.logpdf(s0, fm, sig), rtol=1e-12)
    resid = (idata.posterior_predictive["flux_obs"].values - fm).ravel() / sig
    assert abs(resid.mean()) < 5 / math.sqrt(resid.size) and abs(resid.std() - 1) < 0.05
    loo = az.loo(idata)
    assert np.isfinite(loo.elpd_loo) and loo.n_data_points == 1
    back = I.load_posterior(I.save_posterior(idata, tmp_path / "post.nc"))
    assert az.loo(back).elpd_loo == pytest.approx(loo.elpd_loo, rel=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        narrow = I.reconstruct(emus, s0, sig, I.LogUniformPrior(8.9, 10.8), seed=4, **FAST)
    cmp = az.compare({"wide": idata, "narrow": narrow})
    assert set(cmp.index) == {"wide", "narrow"} and np.all(np.isfinite(cmp["elpd_loo"]))
    ax = az.plot_ppc(back, num_pp_samples=50)
    fig = np.ravel(ax)[0].figure
    fig.savefig(tmp_path / "ppc.png")
    plt.close(fig)
    assert (tmp_path / "ppc.png").stat().st_size > 1000


def test_pointwise_log_likelihood_of_limits_and_detections():
    """Detections: log Normal(S0 | S, sigma); upper limits: log Phi((S_lim - S) / sigma) (a probability), as in
    the model (no sampler)."""
    fm = np.array([[[1.0, 5.0], [2.0, 9.0]]])  # (chain, draw, source)
    ll, rep = I.pointwise_log_likelihood(fm, np.array([1.5, 6.0]), np.array([0.5, 2.0]), np.array([False, True]),
                                         hrandom.key(0))
    np.testing.assert_allclose(ll[..., 0], stats.norm.logpdf(1.5, fm[..., 0], 0.5), rtol=1e-12)
    np.testing.assert_allclose(ll[..., 1], stats.norm.logcdf((6.0 - fm[..., 1]) / 2.0), rtol=1e-12)
    assert rep.shape == fm.shape and np.all(np.isfinite(rep))


def test_uninformative_flux_returns_the_prior(emus):
    """With sigma_S >> any flux the posterior is the prior: checks the flux parametrisation's Jacobian.

    log M_HI must be U(8.2, 10.8) and log mu | M_HI the equal-weight mixture of the two emulators
    (its PIT uniform). KS on every 4th draw (500 draws, ESS/draw ~ 1 after thinning). The flux
    parametrisation is forced (``auto`` would pick the mass one for such a prior-dominated case):
    its mixing is worse here (hard prior edges become steep walls), which is why a convergence
    warning is tolerated in this one test; exactness is what is checked.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        idata = I.reconstruct(emus, 10.0, 1e5, PRIOR, seed=1, parametrisation="flux", **FAST)
    assert int(idata.constant_data["flux_parametrisation"].values[0]) == 1
    x = idata.posterior["log_mhi"].values[..., 0][:, ::4].ravel()
    y = idata.posterior["log_mu"].values[..., 0][:, ::4].ravel()
    assert stats.kstest(x, "uniform", (8.2, 2.6)).pvalue > 1e-3
    pit = 0.5 * np.asarray(emus[0].cdf(y, x)) + 0.5 * np.asarray(emus[1].cdf(y, x))
    assert stats.kstest(pit, "uniform").pvalue > 1e-3
    # model probabilities = prior weights
    p = I.summarize(idata)[0]["model_probabilities"]
    assert abs(p["A"] - 0.5) < 0.03


def test_convergence_warning_on_bad_chains():
    rng = hrandom.rng(0)
    x = rng.normal(size=(4, 100, 1)) + np.arange(4)[:, None, None]  # chains disagree
    fake = az.from_dict(posterior={"log_mhi": x, "log_mu": x}, sample_stats={"diverging": np.zeros((4, 100, 1), bool)},
                        coords={"source": ["g1"]}, dims={"log_mhi": ["source"], "log_mu": ["source"],
                                                         "diverging": ["source"]})
    with pytest.warns(ConvergenceWarning, match="r_hat"):
        out = I.check_convergence(fake)
    assert out["ok"] == [False]


# ---- grid method -------------------------------------------------------------------------------------

def test_grid_posterior_against_analytic():
    """With a (nearly) fixed mu the grid posterior is p(M) Normal(S0 | mu M / C, sigma), known in closed form."""
    ds = synthetic_simset(hrandom.key(0), 20000, (8.0, 11.0), lambda k, x: 0.5 + 1e-4 * jax.random.normal(k, x.shape))
    s0, sig = flux_of(9.5, 0.5), flux_of(9.5, 0.5) / 6
    g = I.grid_posterior(ds, s0, sig, PRIOR, n_grid=800)
    x = g.log_mhi
    ana = np.exp(-0.5 * ((s0 - np.array([flux_of(v, 0.5) for v in x])) / sig) ** 2)
    ana /= np.trapezoid(ana, x)
    np.testing.assert_allclose(g.pdf, ana, atol=2e-3 * ana.max())
    assert g.mu_median == pytest.approx(10**0.5, rel=1e-3)
    with pytest.raises(InputError, match="sigma"):
        I.grid_posterior(ds, s0, 0.0, PRIOR)
    with pytest.raises(InputError, match="flux"):
        I.grid_posterior(ds, float("nan"), 1.0, PRIOR)
    other = synthetic_simset(hrandom.key(1), 1000, source="elsewhere")
    with pytest.raises(InputError, match="different sources"):
        I.grid_posterior([ds, other], s0, sig, PRIOR)


# ---- CLI -------------------------------------------------------------------------------------------

def _parser():
    from hilens_infer.cli import emulate as cli
    ap = argparse.ArgumentParser(prog="hilens")
    sub = ap.add_subparsers(dest="command")
    cli.register(sub)
    return ap


def test_cli_emulate_and_reconstruct(sims, tmp_path, capsys):
    ap = _parser()
    paths = []
    for s in sims:
        p = tmp_path / f"{s.attrs['lens_model']}.nc"
        s.to_netcdf(p)
        paths.append(p)
    emu_paths = []
    for p in paths:
        out = tmp_path / (p.stem + ".json")
        args = ap.parse_args(["emulate", str(p), "--out", str(out)])
        assert args.func(args) == 0
        emu_paths.append(out)
    assert "nll_per_draw_nats" in capsys.readouterr().out
    held = tmp_path / "held.nc"
    synthetic_simset(hrandom.key(99), 8000, (8.0, 11.0), SyntheticMuModel(), lens_model="A").to_netcdf(held)
    fig = tmp_path / "pit.png"
    args = ap.parse_args(["emulate", "validate", str(emu_paths[0]), str(held), "--figure", str(fig)])
    rc = args.func(args)
    out = capsys.readouterr().out
    assert "KS p" in out and "max |quantile difference|" in out and fig.is_file()
    assert rc == (0 if "PASS" in out else 1)
    s0 = flux_of(9.4, 0.45)
    post = tmp_path / "post.nc"
    corner_png = tmp_path / "corner.png"
    # the flux in mJy km/s (rest-frame velocity, the default) and its noise in W m^-2 (issue 24 item 6)
    s0_mjykms = s0 / (1420.405751768e6 / (1 + Z) / 299792.458) * 1e3
    args = ap.parse_args(["reconstruct", "--emulators", *map(str, emu_paths), "--weights", "0.5,0.5",
                          "--flux", f"{s0_mjykms!r} mJy km/s", "--sigma", f"{s0 / 8 * 1e-26!r} W m^-2",
                          "--prior", "loguniform:8.2,10.8",
                          "--out", str(post), "--json", "--corner", str(corner_png),
                          "--warmup", "300", "--samples", "500", "--seed", "3"])
    assert args.func(args) == 0
    res = json.loads(capsys.readouterr().out)
    for k in ("log_mhi_median", "log_mhi_lo68", "log_mhi_hi68", "log_mhi_lo95", "log_mhi_hi95", "mu_median",
              "model_probabilities"):
        assert k in res
    assert set(res["model_probabilities"]) == {"A", "B"}
    assert res["engine"] == "quadrature"  # fixed weights: the default engine's exact draws
    assert post.is_file() and corner_png.is_file()
    back = I.load_posterior(post)
    assert back.posterior.sizes["draw"] == 500
    np.testing.assert_allclose(back.constant_data["flux_jyhz"].values, [s0], rtol=1e-12)
    np.testing.assert_allclose(back.constant_data["sigma_jyhz"].values, [s0 / 8], rtol=1e-12)
    assert "mJy" in back.attrs["flux_input"] and "W / m2" in back.attrs["flux_input"] and "log_likelihood" in back.groups()
    # bad input: exit code 2 and a named message
    args = ap.parse_args(["reconstruct", "--emulators", *map(str, emu_paths), "--weights", "0.7,0.7",
                          "--flux", str(s0), "--sigma", "1", "--prior", "loguniform:8.2,10.8", "--out", str(post)])
    assert args.func(args) == 2
    assert "sum to 1" in capsys.readouterr().err
    args = ap.parse_args(["reconstruct", "--emulators", str(tmp_path / "missing.json"), "--flux", "1", "--sigma", "1",
                          "--prior", "loguniform:8,11", "--out", str(post)])
    assert args.func(args) == 2
    args = ap.parse_args(["emulate", str(paths[0])])
    assert args.func(args) == 2  # --out missing


def test_cli_reconstruct_builds_emulators_from_source_and_lenses(tmp_path, capsys):
    """Issue 24 item 6: ``reconstruct --source SRC --lens M1 M2`` simulates and fits one emulator per model in
    --sim-dir, reconstructs with their mixture, and a second call with the same inputs reuses the files (no new
    simulation); --emulators together with --source, or neither, is a named error (exit 2). Two analytic SIS
    lenses (a few seconds of ray tracing); the sampler sizes are the CLI test's above."""
    from hilens_infer.sources import Source, write_source

    src = write_source(Source(name="north30", z=1.0, ra_deg=39.97134, dec_deg=-1.58226 + 30 / 3600),
                       tmp_path / "north30.toml")
    lenses = [f"sis:theta_e={t},ra=39.97134,dec=-1.58226,z=0.375" for t in (20, 15)]
    base = ["reconstruct", "--source", str(src), "--lens", *lenses, "--sim-draws", "400", "--sim-dir",
            str(tmp_path / "emus"), "--flux", "5 mJy km/s", "--sigma", "2", "--prior", "loguniform:8.2,10.8",
            "--json", "--warmup", "300", "--samples", "500", "--seed", "3"]
    ap = _parser()
    outs = []
    for k in range(2):
        args = ap.parse_args(base + ["--out", str(tmp_path / f"post{k}.nc")])
        assert args.func(args) == 0
        cap = capsys.readouterr()
        outs.append((json.loads(cap.out), cap.err))
    (first, err0), (second, err1) = outs
    assert "simulating 400 draws" in err0 and "reused" not in err0
    assert err1.count("reused") == 2 and "simulating" not in err1
    assert first["emulators"] == second["emulators"] and len(first["emulators"]) == 2
    assert set(first["model_probabilities"]) == set(lenses)
    post = I.load_posterior(tmp_path / "post0.nc")
    assert post.constant_data["flux_jyhz"].values[0] == pytest.approx(0.005 * 1420.405751768e6 / 2.0 / 299792.458)
    ap2 = ap.parse_args(base + ["--out", str(tmp_path / "p.nc"), "--emulators", first["emulators"][0]])
    assert ap2.func(ap2) == 2 and "not both" in capsys.readouterr().err
    ap3 = ap.parse_args(["reconstruct", "--flux", "1", "--sigma", "1", "--prior", "loguniform:8,11", "--out",
                         str(tmp_path / "p.nc")])
    assert ap3.func(ap3) == 2 and "--source SRC with --lens" in capsys.readouterr().err


# ---- slow statistical cross-checks -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def big():
    """200000 draws per lens model: the grid method's Monte Carlo error on the median is < 0.005 dex.

    The emulators are fitted on the first 40000 of them (the fit costs ~linear in N; 8000 per mass bin
    keep the emulator's own quantile noise ~0.005 dex, inside the 0.01 dex budget of :func:`_compare`)."""
    a = synthetic_simset(hrandom.key(21), 200000, (8.0, 11.0), SyntheticMuModel(), lens_model="A", seed=21)
    b = synthetic_simset(hrandom.key(22), 200000, (8.0, 11.0), MODEL_B, lens_model="B", seed=22)
    fit = slice(0, 40000)
    return (a, b), [fit_emulator(a.isel(draw=fit)), fit_emulator(b.isel(draw=fit))]


SLOW = dict(num_chains=4, num_warmup=1000, num_samples=2500, num_prior_samples=200, engine="nuts")


def _quantile_se(q, q_tail, p, p_tail, ess):
    """Monte Carlo standard error [dex] of the p-quantile q from ESS draws: sqrt(p(1-p)/ESS) / f(q), with the
    density f(q) ~ |p - p_tail| / |q - q_tail| from the neighbouring (95 %) quantile, so a skewed tail gets
    its larger error (Gelman et al. 2013, BDA3, Sec. 10.5; asymptotic quantile variance)."""
    f = abs(p - p_tail) / max(abs(q - q_tail), 1e-6)
    return math.sqrt(p * (1 - p) / ess) / f


def _compare(nuts, grid, tol_med=0.02, tol_p=0.03, emulator_dex=0.01):
    """Medians within 0.02 dex, 68 % widths within their error budget, model probabilities within 0.03.

    NUTS Monte Carlo error (10000 draws, ESS > 4000): median ~1.25 sd/sqrt(ESS) < 0.005 dex for
    sd < 0.25 dex; a probability sqrt(p(1-p)/ESS) < 0.01. The 68 % width: 3 sigma of the NUTS quantile errors
    (:func:`_quantile_se`, from the posterior's own shape: a long low tail has a low density at the 16 %
    point) plus 0.01 dex per endpoint for the emulators; a fixed 5 % failed on another seed for the skewed
    S/N 4 posterior (5.5 % with both quantiles inside this budget). The grid method's MC error is smaller
    (200000 draws per model).
    """
    w_n = nuts["log_mhi_hi68"] - nuts["log_mhi_lo68"]
    w_g = grid["log_mhi_hi68"] - grid["log_mhi_lo68"]
    ess = nuts["ess_bulk"]
    se_lo = _quantile_se(nuts["log_mhi_lo68"], nuts["log_mhi_lo95"], 0.16, 0.025, ess)
    se_hi = _quantile_se(nuts["log_mhi_hi68"], nuts["log_mhi_hi95"], 0.84, 0.975, ess)
    tol_width = 3 * math.hypot(se_lo, se_hi) + 2 * emulator_dex
    msg = f"NUTS {nuts} vs grid {grid} (width tolerance {tol_width:.4f} dex)"
    assert abs(nuts["log_mhi_median"] - grid["log_mhi_median"]) < tol_med, msg
    assert abs(w_n - w_g) < tol_width, msg
    for m, p in grid["model_probabilities"].items():
        assert abs(nuts["model_probabilities"][m] - p) < tol_p, msg


@pytest.mark.slow
@pytest.mark.parametrize("snr,log_m", [(8.0, 9.0), (4.0, 9.6), (20.0, 8.6)])
def test_nuts_matches_grid_detection(big, snr, log_m):
    sims_, emus_ = big
    s0 = flux_of(log_m, 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        idata = I.reconstruct(emus_, s0, s0 / snr, PRIOR, seed=5, **SLOW)
    nuts = I.summarize(idata)[0]
    grid = I.grid_posterior(list(sims_), s0, s0 / snr, PRIOR).summary()
    _compare(nuts, grid)
    assert abs(nuts["mu_median"] / grid["mu_median"] - 1) < 0.03


@pytest.mark.slow
@pytest.mark.parametrize("parametrisation", ["flux", "mass"])
def test_nuts_matches_grid_upper_limit(big, parametrisation):
    sims_, emus_ = big
    sig = flux_of(9.0, 0.5) / 3.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        # "mass" puts most of the posterior against the prior's lower edge here: 1 divergence in 10000 transitions
        # happens on some CPUs even at target_accept_prob 0.95 (floating point differs between machines), so
        # the sampler facts are asserted below with tolerances instead of turning any warning into an error
        idata = I.reconstruct(emus_, 3 * sig, sig, PRIOR, upper_limit=True, seed=6, parametrisation=parametrisation,
                              target_accept_prob=0.85 if parametrisation == "flux" else 0.95, **SLOW)
    nuts = I.summarize(idata)[0]
    # a divergence rate <= 0.1 % cannot move the posterior beyond _compare's tolerances (the excluded region
    # would hold <= 0.1 % of the mass); r_hat and ESS as check_convergence demands
    n_trans = SLOW["num_chains"] * SLOW["num_samples"]
    assert nuts["n_divergent"] <= 0.001 * n_trans and nuts["r_hat"] < 1.01 and nuts["ess_bulk"] > 400, nuts
    grid = I.grid_posterior(list(sims_), 3 * sig, sig, PRIOR, upper_limit=True).summary()
    _compare(nuts, grid)
    # censoring, not a detection at 0: the model flux stays mostly below the limit
    assert np.mean(idata.posterior["flux_model"].values < 3 * sig + 2 * sig) > 0.97


@pytest.mark.slow
def test_nuts_matches_grid_mstar_prior_and_weights(big):
    sims_, emus_ = big
    rel = lambda lm: (9.3 + 0.7 * (np.asarray(lm) - 10.0), 0.3 + 0.0 * np.asarray(lm))  # noqa: E731
    prior = I.MstarPrior(10.4, 0.1, 0.4, 0.08, relation=rel)
    s0 = flux_of(9.1, 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        idata = I.reconstruct(emus_, s0, s0 / 6, prior, weights=[0.7, 0.3], seed=7, **SLOW)
    nuts = I.summarize(idata)[0]
    grid = I.grid_posterior(list(sims_), s0, s0 / 6, prior, weights=[0.7, 0.3]).summary()
    _compare(nuts, grid)


@pytest.mark.slow
def test_batch_and_shared_weights(big):
    sims_, emus_ = big
    import dataclasses
    fluxes = [flux_of(m, 0.5) for m in (8.8, 9.4, 10.0)]
    srcs = []
    for i, f in enumerate(fluxes):
        e_i = [dataclasses.replace(e, provenance={**e.provenance, "source": f"g{i}"}) for e in emus_]
        srcs.append(I.SourceInput(e_i, f, f / 8, PRIOR, name=f"g{i}"))
    idata = I.reconstruct_many(srcs, seed=8, **SLOW)
    summ = I.summarize(idata)
    assert [s["source"] for s in summ] == ["g0", "g1", "g2"]
    for s, f in zip(summ, fluxes):
        grid = I.grid_posterior(list(sims_), f, f / 8, PRIOR).summary()
        assert abs(s["log_mhi_median"] - grid["log_mhi_median"]) < 0.02
    # shared inferred weights: one joint NUTS over the plate
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        # structure of the joint plate only (its numbers are not compared): a short run
        joint = I.reconstruct_many(srcs, infer_weights=True, seed=9, num_chains=2, num_warmup=300, num_samples=300)
    assert joint.posterior["model_weights"].dims == ("chain", "draw", "lens_model")
    np.testing.assert_allclose(joint.posterior["model_weights"].sum("lens_model"), 1.0, rtol=1e-10)
    assert joint.attrs["sampling_mode"] == "joint"
    for s in I.summarize(joint):
        assert sum(s["model_probabilities"].values()) == pytest.approx(1.0)
