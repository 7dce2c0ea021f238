"""Lens-model systematics (issue 5, item 5): per-model emulators side by side and their mixture."""
import json

import numpy as np
import pytest

from hilens_infer.errors import InputError

DEMO = "demo-cluster"
# the demo cluster plus a kappa = 0.15 mass sheet: a second "team's" model of the same cluster (mu_HI of the
# demo source at log M_HI = 9.8: 31.7 instead of 27.6, +0.06 dex)
HEAVY = ("dpie:v_disp=1100,e=0.45,pa=56,core=12,cut=250,ra=39.97134,dec=-1.58226,z=0.375"
         "+dpie:v_disp=650,e=0.35,pa=-19,core=6,cut=150,ra=39.97356,dec=-1.57393"
         "+dpie:v_disp=300,e=0.2,pa=50,core=0.1,cut=30,ra=39.97140,dec=-1.58210+shear:gamma=0.04,pa=20"
         "+sheet:kappa=0.15")


def test_bad_inputs_are_named():
    from hilens_infer.systematics import compare_lens_models

    with pytest.raises(InputError, match="at least two lens models"):
        compare_lens_models("demo-source", [DEMO])
    with pytest.raises(InputError, match="labels: 1 given for 2"):
        compare_lens_models("demo-source", [DEMO, HEAVY], labels=["a"])
    with pytest.raises(InputError, match="distinct"):
        compare_lens_models("demo-source", [DEMO, HEAVY], labels=["a", "a"])
    with pytest.raises(InputError, match="mock_model"):
        compare_lens_models("demo-source", [DEMO, HEAVY], mock_model=2)


@pytest.mark.slow
def test_two_models_shift_the_mass_by_their_magnification_ratio(tmp_path):
    """S = mu M: with a broad prior the single-model posteriors of log M_HI differ by log10(mu_B / mu_A) at the
    inferred mass (to 0.02 dex: NUTS medians carry ~0.005 dex Monte Carlo error each, and a median of log mu
    differs from the posterior's effective mu by <~0.01 dex for these narrow p(mu)), and the equal-weight
    mixture's median lies between them."""
    from hilens_infer.raytrace import FAST_GRID_SETTINGS
    from hilens_infer.simulate import SimulationConfig
    from hilens_infer.workflows import run_systematics

    cfg = SimulationConfig(n=600, prior="uniform:8,11", chunk=1000, seed=1, settings=FAST_GRID_SETTINGS)
    # NUTS in the generative ("mass") coordinates: one run, where "auto" tried flux coordinates first and reran
    # twice (a third of the test's time each); the assertions below hold for either
    res = run_systematics("demo-source", [DEMO, HEAVY], ["demo", "heavy"], config=cfg, out_dir=tmp_path,
                              nuts={"num_warmup": 300, "num_samples": 500, "parametrisation": "mass"}, seed=2, weights=[3, 1],
                              inferred="nuts")
    print(res.table())
    a, b = res.posteriors["demo alone"], res.posteriors["heavy alone"]
    mix = res.posteriors["mixture (equal weights)"]
    x = 0.5 * (a["log_mhi_median"] + b["log_mhi_median"])
    mu_a = np.interp(x, res.bands["demo"]["log_mhi"], res.bands["demo"]["mu_median"])
    mu_b = np.interp(x, res.bands["heavy"]["log_mhi"], res.bands["heavy"]["mu_median"])
    assert mu_b / mu_a > 1.1                                                # the models do differ here
    shift = a["log_mhi_median"] - b["log_mhi_median"]
    assert shift == pytest.approx(np.log10(mu_b / mu_a), abs=0.02)
    lo, hi = sorted((a["log_mhi_median"], b["log_mhi_median"]))
    assert lo - 0.01 <= mix["log_mhi_median"] <= hi + 0.01
    # user weights 3:1 pull the mixture towards "demo"; model probabilities are w_k Z_k / sum w_j Z_j
    user = res.posteriors["mixture (user weights)"]
    assert abs(user["log_mhi_median"] - a["log_mhi_median"]) < abs(mix["log_mhi_median"] - a["log_mhi_median"])
    pe, pu = mix["model_probabilities"], user["model_probabilities"]
    assert pu["demo"] / pu["heavy"] == pytest.approx(3 * pe["demo"] / pe["heavy"], rel=1e-9)
    inferred = res.posteriors["mixture (inferred weights)"]
    assert len(inferred["model_probabilities"]) == 2
    assert sum(inferred["model_probabilities"].values()) == pytest.approx(1.0, abs=1e-6)
    # one source: Dirichlet(1) weights give the equal-weight posterior of M_HI (likelihood linear in w), and
    # E[w_k | S0] = (1 + P_k) / (K + 1); NUTS quantiles of 2000 draws carry ~0.01 dex, the weight means ~0.01
    assert inferred["log_mhi_median"] == pytest.approx(mix["log_mhi_median"], abs=0.03)
    for lab in ("demo", "heavy"):
        assert inferred["weights_posterior_mean"][lab] == pytest.approx(
            inferred["weights_posterior_mean_expected"][lab], abs=0.03)
        assert inferred["model_probabilities"][lab] == pytest.approx(mix["model_probabilities"][lab], abs=0.05)
    # files: figure, table, JSON with every number, one emulator per model
    assert res.figure.is_file() and (tmp_path / "comparison.txt").read_text().startswith("  model")
    d = json.loads((tmp_path / "comparison.json").read_text())
    assert [m["name"] for m in d["models"]] == ["demo", "heavy"] and d["mock"]["lens_label"] == "demo"
    assert set(d["models"][0]["mu_median_at"]) == {"8.5", "9.0", "9.5", "10.0", "10.5"}
    for m in d["models"]:  # the analytic models place the source where its stored position is (no images)
        assert m["log_mhi_range"] == [8.0, 11.0] and not m["field_limited"]
        assert m["mu_lo68_at"]["9.5"] < m["mu_median_at"]["9.5"] < m["mu_hi68_at"]["9.5"]
    # the spread at 9.5 is the ratio of the two medians
    r = d["models"][1]["mu_median_at"]["9.5"] / d["models"][0]["mu_median_at"]["9.5"]
    assert d["across_models"]["spread"]["9.5"]["ratio_max_min"] == pytest.approx(max(r, 1 / r), rel=1e-9)
    assert len(list(tmp_path.glob("emulator_*.json"))) == 2
