"""The default end-to-end job: ``hilens demo`` (quick mode) writes a sane report folder; reuse of steps."""
import json

import pytest

import hilens_infer  # noqa: F401
from hilens_infer.cli import build_parser
from hilens_infer.workflows import DemoConfig, run_demo
from hilens_infer.workflows.demo import Steps


def test_demo_command_registered():
    p = build_parser()
    a = p.parse_args(["demo", "--out", "x", "--quick"])
    assert a.quick and a.out == "x" and callable(a.func)
    a = p.parse_args(["calibrate", "demo-source", "--lens", "demo-cluster", "--out", "y", "--n-sbc", "50"])
    assert a.n_sbc == 50 and a.engine == "quadrature" and callable(a.func)
    q = DemoConfig.quick()
    assert q.n_sim < DemoConfig().n_sim and q.n_coverage < DemoConfig().n_coverage


def test_steps_reuse_only_when_inputs_match(tmp_path):
    """A step is reused iff its input hash matches state.json and its outputs exist; otherwise recomputed."""
    calls = []

    def compute():
        calls.append(1)
        (tmp_path / "a.txt").write_text("x")
        return "computed"

    st = Steps(tmp_path, True, lambda m: None, 1)
    assert st.run("a", "step a", {"k": 1}, ["a.txt"], compute, lambda: "loaded")[0] == "computed"
    st = Steps(tmp_path, True, lambda m: None, 1)
    assert st.run("a", "step a", {"k": 1}, ["a.txt"], compute, lambda: "loaded")[0] == "loaded"
    assert st.log["a"]["reused"] and len(calls) == 1
    st = Steps(tmp_path, True, lambda m: None, 1)
    assert st.run("a", "step a", {"k": 2}, ["a.txt"], compute, lambda: "loaded")[0] == "computed"  # inputs changed
    (tmp_path / "a.txt").unlink()
    st = Steps(tmp_path, True, lambda m: None, 1)
    assert st.run("a", "step a", {"k": 2}, ["a.txt"], compute, lambda: "loaded")[0] == "computed"  # output missing
    st = Steps(tmp_path, False, lambda m: None, 1)
    assert st.run("a", "step a", {"k": 2}, ["a.txt"], compute, lambda: "loaded")[0] == "computed"  # --fresh
    assert len(calls) == 4


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path):
    out = tmp_path / "demo-report"
    lines = []
    s = run_demo(out, quick=True, progress=lines.append)
    for f in ("report.md", "summary.json", "emulator.json", "posterior.nc", "lensed_hi.fits", "state.json",
              "figures/mu_mhi.png", "figures/pit.png", "figures/corner.png", "figures/lensed_image.png",
              "figures/coverage.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert any("[demo 8/8]" in m for m in lines)
    d = json.loads((out / "summary.json").read_text())
    assert d == s and d["quick"]
    # the mock's truth inside the 95 % interval, a sane posterior and sampler
    p = d["posterior"]
    assert p["truth_in_95"] and p["log_mhi_lo95"] < p["log_mhi_median"] < p["log_mhi_hi95"]
    assert abs(p["log_mhi_median"] - d["mock"]["log_mhi_true"]) < 0.3
    # split-R-hat can lie below 1 (it did at 0.9996 on another CPU); only a large value says the chains disagree
    assert p["r_hat"] < 1.05 and p["n_divergent"] <= 5
    assert 5 < d["mock"]["mu_true"] < 50 and d["mock"]["flux_true_jyhz"] > 0
    # emulator validation: PIT p-values reported per mass bin
    ks = d["emulator"]["validation"]["ks_pvalue"]
    assert len(ks) == 5 and all(0 <= v <= 1 for v in ks)
    # coverage study and bias: numbers in range
    cov = d["coverage"]["coverage"]
    assert d["coverage"]["n"] == DemoConfig.quick().n_coverage
    for k in ("68", "95"):
        assert abs(cov[k]["fraction"] - cov[k]["nominal"]) <= 3 * cov[k]["sigma_nominal"] + 1e-9
    assert abs(d["bias"]["bias_dex"]) < 0.1
    # observing time: UHF covers the line at 823 MHz; positive, finite hours
    o = d["observing_time"]
    assert o["band"] == "uhf" and 820 < o["nu_obs_mhz"] < 826 and 0 < o["hours"] < 1e4
    rep = (out / "report.md").read_text()
    for head in ("## 1. Simulations", "## 2. Emulator", "## 3. Mock detection", "## 4. Coverage",
                 "## 5. Observing time", "KS p-values"):
        assert head in rep
    # re-running with the same folder reuses every step (inputs unchanged)
    s2 = run_demo(out, quick=True, progress=None)
    assert all(v["reused"] for v in s2["steps"].values())
    assert s2["posterior"]["log_mhi_median"] == pytest.approx(p["log_mhi_median"])
