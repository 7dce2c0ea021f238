"""The default end-to-end job (``hilens demo``): the whole chain on the built-in demo, no external data.

Lens: ``demo-cluster`` (models/lenses/demo-cluster.toml, an analytic Abell-370-like cluster at
z = 0.375); source: ``demo-source`` (models/sources/demo-source.toml, z = 0.725, five images). Steps:

1. **simulate**: ray trace ``n_sim`` HI disks with log10 M_HI ~ Uniform[8, 11) and the METHOD.md
   nuisance priors (:func:`hilens_infer.simulate.simulate_to_dir`; chunk files in ``simulations/``);
2. **emulator**: fit p(log mu | log M_HI) on 80 % of the draws (:func:`hilens_infer.emulator.fit_emulator`);
3. **validate** it on the other 20 % (PIT KS tests and 16/50/84 % quantiles per mass bin);
4. **mock**: a galaxy with log10 M_HI = 9.8 and a FRESH ray-traced disk (new orientation and R_c),
   S_HI = mu M_HI / (49.7 D_L^2) (METHOD.md), observed as S0 ~ Normal(S_HI, S_HI / 5) (a 5-sigma detection);
5. **posterior** of the mock (:func:`hilens_infer.infer.reconstruct`, log-uniform prior on [8, 11]; by default
   its exact engine for one source with fixed weights, independent draws by quadrature; ``engine="nuts"`` for
   NumPyro's NUTS); also the posterior with the M*-based prior (quadrature engine, for comparison);
6. **coverage**: a small simulation-based calibration (:func:`hilens_infer.calibration.run_sbc`, fresh
   ray-traced mocks, quadrature engine) and a small bias experiment at the mock's mass;
7. **obstime**: MeerKAT UHF time to detect the mock's S_HI at S/N 5 (METHOD.md "Observing time"),
   with A_gal from the lensed image of the mock's disk;
8. **report**: figures, ``report.md`` and ``summary.json`` in the output folder.

Re-running with the same output folder REUSES a finished step only when a hash of all its inputs
(settings, seeds, the hashes of the steps it depends on, the package version) matches the one recorded
in ``state.json`` and its output files exist; any other step is recomputed and its files OVERWRITTEN
(``reuse=False`` / ``--fresh`` recomputes everything). Ray tracing uses
:data:`hilens_infer.raytrace.FAST_GRID_SETTINGS` (the default ray tracer with a relaxed thin-disk rule)
so that the job runs in about two minutes on two cores.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from .._version import __version__
from ..calibration import bias_experiment, run_sbc, to_jsonable
from ..emulator import EmulatorConfig, fit_emulator, load_emulator, mu_of_mhi_bands, validate_emulator
from ..infer import load_posterior, parse_prior, quadrature_posteriors, reconstruct, save_posterior, summarize
from ..observe import galaxy_area_arcsec2, observing_time_hours
from ..plots import plot_corner, plot_lensed_image, plot_mu_mhi_emulator, plot_pit, plot_sbc, save_figure
from ..raytrace import FAST_GRID_SETTINGS, magnify_hi_disk
from ..simulate import (ForwardModel, SimulationConfig, chunk_path, config_hash, flux_distribution, fresh_key,
                        mu_mhi_bands, open_ensemble, simulate_to_dir)
from ..sources import load_source

__all__ = ["DemoConfig", "run_demo", "DEMO_LENS", "DEMO_SOURCE", "Steps"]

#: the built-in lens and source of the demo
DEMO_LENS = "demo-cluster"
DEMO_SOURCE = "demo-source"


@dataclass(frozen=True)
class DemoConfig:
    """Settings of :func:`run_demo` (``quick()`` gives the small version used by tests and ``--quick``).

    ``n_sim`` simulated draws (log10 M_HI ~ ``sim_prior``); ``prior``: reconstruction prior (log-uniform);
    ``log_mhi_true`` [log10 Msun] and ``snr`` of the mock (sigma_S = S_HI / snr); the posterior's ``engine``
    (:func:`hilens_infer.infer.reconstruct_many`: ``"auto"``, ``"quadrature"`` or ``"nuts"``), ``num_chains``,
    ``num_samples`` and NUTS's ``num_warmup``; ``n_coverage`` SBC mocks and ``n_bias`` noise
    realisations (quadrature engine); ``emulator_steps`` = (Adam, L-BFGS) steps of the emulator fit;
    ``band``: MeerKAT band preset of the observing time; ``seed``.
    """

    n_sim: int = 3000
    sim_prior: str = "uniform:8,11"
    prior: str = "loguniform:8,11"
    log_mhi_true: float = 9.8
    snr: float = 5.0
    num_chains: int = 4
    num_warmup: int = 500
    num_samples: int = 1000
    engine: str = "auto"
    n_coverage: int = 200
    n_bias: int = 200
    emulator_steps: tuple = (1500, 100)
    band: str = "uhf"
    seed: int = 0

    @classmethod
    def quick(cls, **kw) -> "DemoConfig":
        """Small sizes for tests (``hilens demo --quick``): 1200 draws, 2 x 300 posterior draws, 100 mocks."""
        base = dict(n_sim=1200, num_chains=2, num_warmup=300, num_samples=300, n_coverage=100, n_bias=100,
                    emulator_steps=(600, 50))
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict:
        """Plain dict (for hashes and the report)."""
        return dataclasses.asdict(self)


def _sampler(cfg: DemoConfig) -> str:
    """The posterior step's engine and sizes, in words."""
    if cfg.engine == "nuts":
        return f"NUTS {cfg.num_chains} chains x {cfg.num_samples} (warmup {cfg.num_warmup})"
    return f"quadrature, {cfg.num_chains} x {cfg.num_samples} independent draws"


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(to_jsonable(obj), sort_keys=True, default=str).encode()).hexdigest()[:16]


class Steps:
    """Bookkeeping of the demo's steps: input hashes in ``state.json``, reuse, timings [s], progress lines.

    ``out``: the report folder (``state.json`` in it); ``reuse``: reuse a step whose inputs are unchanged;
    ``say``: callable(str) for progress lines; ``n_steps``: the number of steps (for "[demo k/n]").
    """

    def __init__(self, out: Path, reuse: bool, say: Callable, n_steps: int):
        self.out = out
        self.reuse = reuse
        self.say = say
        self.n = n_steps
        self.k = 0
        self.path = out / "state.json"
        try:
            self.state = json.loads(self.path.read_text()) if (reuse and self.path.is_file()) else {}
        except (OSError, json.JSONDecodeError):
            self.state = {}
        self.log: dict = {}

    def run(self, name: str, what: str, inputs: dict, outputs: list, compute: Callable, load: Callable):
        """Step ``name`` (``what`` for the progress line): ``load()`` when the hash of ``inputs`` matches
        ``state.json`` and every path of ``outputs`` (relative to ``out``) exists, else ``compute()``.
        Returns (value, input hash)."""
        self.k += 1
        h = _hash({"inputs": inputs, "version": __version__})
        st = self.state.get(name)
        t0 = time.perf_counter()
        ok = self.reuse and st and st.get("hash") == h and all((self.out / p).exists() for p in outputs)
        if ok:
            try:
                value = load()
            except Exception:  # noqa: BLE001 - a damaged file is recomputed
                ok = False
        if not ok:
            self.say(f"[demo {self.k}/{self.n}] {what} ...")
            value = compute()
            self.state[name] = {"hash": h, "outputs": list(outputs), "seconds": round(time.perf_counter() - t0, 2)}
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.state, indent=1))
            os.replace(tmp, self.path)
        dt = time.perf_counter() - t0
        self.log[name] = {"seconds": round(dt, 2), "reused": bool(ok), "hash": h,
                          "computed_seconds": self.state[name].get("seconds", round(dt, 2))}
        self.say(f"[demo {self.k}/{self.n}] {what}: {'reused (inputs unchanged)' if ok else 'done'} in {dt:.1f} s")
        return value, h


def _mstar_prior_spec(src) -> str | None:
    """The infer M*-prior spec ``mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR`` of a source (None without a stellar mass)."""
    if not src.has_stellar_mass:
        return None
    mu = float(src.mu_image)
    err_mu = (src.mu_image_err or 0.0) / (mu * math.log(10.0))
    return f"mstar:{src.log_mstar_image:.6g},{(src.log_mstar_image_err or 0.0):.6g},{math.log10(mu):.6g},{err_mu:.6g}"


def run_demo(out_dir="demo-report", quick: bool = False, *, config: DemoConfig | None = None, reuse: bool = True,
             progress: Callable | None = print) -> dict:
    """Run the default end-to-end job (module docstring) and write the report folder ``out_dir``.

    ``quick``: :meth:`DemoConfig.quick` sizes (unless ``config`` is given); ``reuse``: reuse steps whose
    inputs are unchanged (module docstring); ``progress``: callable(str) for progress lines (None: silent).
    Returns the summary dict also written to ``out_dir/summary.json``.
    """
    t_all = time.perf_counter()
    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    say = progress or (lambda m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    steps = Steps(out, reuse, say, 8)
    src = load_source(DEMO_SOURCE)
    sim_cfg = SimulationConfig(n=int(cfg.n_sim), prior=cfg.sim_prior, chunk=int(cfg.n_sim), seed=int(cfg.seed),
                               settings=FAST_GRID_SETTINGS)
    say(f"hilens demo: source {src.name} (z = {src.z}) behind {DEMO_LENS}; output {out.resolve()}"
        f"{' (quick)' if quick else ''}")
    fwd_holder: dict = {}

    def forward() -> ForwardModel:
        if "f" not in fwd_holder:
            fwd_holder["f"] = ForwardModel(src, DEMO_LENS, sim_cfg)
        return fwd_holder["f"]

    # ---- 1. simulate ---------------------------------------------------------------------------------
    sim_dir = out / "simulations"
    chash = config_hash(src, DEMO_LENS, None, sim_cfg, None)
    sim_paths = [chunk_path(sim_dir, src.name, DEMO_LENS, 0)]

    def do_sim():
        if sim_dir.is_dir():  # chunk files of another configuration: this folder belongs to the demo
            for p in sim_dir.glob(f"{src.name}__*__c*.nc"):
                p.unlink()
        res = simulate_to_dir(src, DEMO_LENS, sim_cfg, sim_dir, resume=True)
        return open_ensemble(res.paths)

    ds, h_sim = steps.run("simulate", f"simulate {cfg.n_sim} ray-traced HI disks ({cfg.sim_prior})",
                          {"config_hash": chash}, [str(p.relative_to(out)) for p in sim_paths], do_sim,
                          lambda: open_ensemble(sim_paths))
    n_all = ds.sizes["draw"]
    n_tr = int(round(0.8 * n_all))
    train, held = ds.isel(draw=slice(0, n_tr)), ds.isel(draw=slice(n_tr, n_all))

    # ---- 2. emulator ---------------------------------------------------------------------------------
    ecfg = EmulatorConfig(adam_steps=int(cfg.emulator_steps[0]), lbfgs_steps=int(cfg.emulator_steps[1]),
                          seed=int(cfg.seed))

    def do_fit():
        e = fit_emulator(train, ecfg)
        e.save(out / "emulator.json")
        return e

    emu, h_emu = steps.run("emulator", f"fit the emulator p(log mu | log M_HI) on {n_tr} draws",
                           {"sim": h_sim, "n_train": n_tr, "emulator": dataclasses.asdict(ecfg)}, ["emulator.json"],
                           do_fit, lambda: load_emulator(out / "emulator.json"))

    # ---- 3. validate ---------------------------------------------------------------------------------
    def do_val():
        v = validate_emulator(emu, held)
        fig = plot_pit(v, title=f"{src.name} / {DEMO_LENS}: emulator PIT (held-out draws)")
        save_figure(fig, out / "figures" / "pit.png", dpi=110)
        d = v.to_dict()
        d["table"] = v.table()
        d["passed"] = bool(v.passed())
        d["max_abs_diff_dex"] = float(v.max_abs_diff)
        (out / "validation.json").write_text(json.dumps(to_jsonable(d), indent=1))
        return d

    val, _ = steps.run("validate", f"validate the emulator on {n_all - n_tr} held-out draws (PIT + quantiles)",
                       {"emu": h_emu, "sim": h_sim, "n_train": n_tr}, ["validation.json", "figures/pit.png"], do_val,
                       lambda: json.loads((out / "validation.json").read_text()))

    # ---- 4. mock -------------------------------------------------------------------------------------
    def do_mock():
        k_draw, k_noise = jax.random.split(fresh_key(cfg.seed, 101))
        d = forward().draw(k_draw, np.array([cfg.log_mhi_true]))
        s_true = float(d["flux_jyhz"][0])
        sig = s_true / float(cfg.snr)
        s_obs = s_true + sig * float(jax.random.normal(k_noise, ()))
        m = {"log_mhi_true": float(cfg.log_mhi_true), "mu_true": float(d["mu"][0]), "flux_true_jyhz": s_true,
             "sigma_jyhz": sig, "flux_obs_jyhz": s_obs, "snr_expected": float(cfg.snr),
             "inc_deg": float(d["inc_deg"][0]), "pa_deg": float(d["pa_deg"][0]), "r_c": float(d["r_c"][0]),
             "r_d_kpc": float(d["r_d_kpc"][0])}
        (out / "mock.json").write_text(json.dumps(m, indent=1))
        return m

    mock, h_mock = steps.run("mock", f"mock detection: log M_HI = {cfg.log_mhi_true}, fresh disk, "
                                     f"S/N = {cfg.snr:g}", {"sim_cfg": chash, "cfg": cfg.to_dict()}, ["mock.json"],
                             do_mock, lambda: json.loads((out / "mock.json").read_text()))

    # ---- 5. posterior --------------------------------------------------------------------------------
    prior = parse_prior(cfg.prior)
    mstar_spec = _mstar_prior_spec(src)

    def do_post():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            idata = reconstruct(emu, mock["flux_obs_jyhz"], mock["sigma_jyhz"], prior, num_chains=int(cfg.num_chains),
                                num_warmup=int(cfg.num_warmup), num_samples=int(cfg.num_samples), seed=int(cfg.seed),
                                engine=cfg.engine)
        save_posterior(idata, out / "posterior.nc")
        fig = plot_corner(idata)
        save_figure(fig, out / "figures" / "corner.png", dpi=100)
        extra = {"warnings": sorted({" ".join(str(w.message).split())[:400] for w in caught})}
        if mstar_spec:
            q = quadrature_posteriors(emu, mock["flux_obs_jyhz"], mock["sigma_jyhz"], mstar_spec)
            extra["mstar_prior"] = {"prior": mstar_spec, **q.summary()[0]}
        (out / "posterior_extra.json").write_text(json.dumps(to_jsonable(extra), indent=1))
        return idata, extra

    (idata, post_extra), h_post = steps.run(
        "posterior", f"reconstruct the mock ({_sampler(cfg)})",
        {"emu": h_emu, "mock": h_mock, "cfg": cfg.to_dict()}, ["posterior.nc", "posterior_extra.json",
                                                               "figures/corner.png"],
        do_post, lambda: (load_posterior(out / "posterior.nc"),
                          json.loads((out / "posterior_extra.json").read_text())))
    post = summarize(idata)[0]
    x0 = float(cfg.log_mhi_true)
    post["truth_in_68"] = bool(post["log_mhi_lo68"] <= x0 <= post["log_mhi_hi68"])
    post["truth_in_95"] = bool(post["log_mhi_lo95"] <= x0 <= post["log_mhi_hi95"])

    # ---- 6. coverage + bias --------------------------------------------------------------------------
    def do_cov():
        sbc = run_sbc(forward(), emu, prior, int(cfg.n_coverage), seed=int(cfg.seed), engine="quadrature")
        fig = plot_sbc(sbc, title=f"{src.name} / {DEMO_LENS}: SBC with {sbc.n} fresh ray-traced mocks")
        save_figure(fig, out / "figures" / "coverage.png", dpi=110)
        b = bias_experiment(forward(), emu, x0, prior, int(cfg.n_bias), snr=float(cfg.snr), seed=int(cfg.seed),
                            n_mu=min(200, int(cfg.n_bias)))
        d = {"sbc": sbc.to_dict(arrays=True), "bias": b.row()}
        (out / "coverage.json").write_text(json.dumps(to_jsonable(d), indent=1))
        return d

    cov, _ = steps.run("coverage", f"coverage study: {cfg.n_coverage} fresh ray-traced mocks (SBC) and "
                                   f"{cfg.n_bias} noise realisations (bias)",
                       {"emu": h_emu, "sim_cfg": chash, "cfg": cfg.to_dict()}, ["coverage.json", "figures/coverage.png"],
                       do_cov, lambda: json.loads((out / "coverage.json").read_text()))

    # ---- 7. lensed image + observing time ------------------------------------------------------------
    def do_obs():
        f = forward()
        r = magnify_hi_disk(f.lens, f.centre[0], f.centre[1], src.z, x0, mock["inc_deg"], mock["pa_deg"],
                            r_c=mock["r_c"], settings=FAST_GRID_SETTINGS)
        img, wcs = r.lensed_image()
        r.write_image(out / "lensed_hi.fits")
        fig = plot_lensed_image(img, wcs, title=f"{src.name}: lensed HI, log M_HI = {x0}, mu = {r.mu:.1f}")
        save_figure(fig, out / "figures" / "lensed_image.png", dpi=110)
        pix = r.grid.pixel_arcsec ** 2
        a_gal = galaxy_area_arcsec2(img, pix)
        ot = observing_time_hours(mock["flux_true_jyhz"], src.z, band=cfg.band, galaxy_area_arcsec2=a_gal,
                                  snr=float(cfg.snr))
        d = {"mu_image_check": float(r.mu), "galaxy_area_arcsec2": a_gal, **ot.to_dict()}
        (out / "obstime.json").write_text(json.dumps(to_jsonable(d), indent=1))
        return d

    obs, _ = steps.run("obstime", f"lensed image and MeerKAT {cfg.band.upper()} observing time",
                       {"mock": h_mock, "cfg": cfg.to_dict()},
                       ["obstime.json", "lensed_hi.fits", "figures/lensed_image.png"], do_obs,
                       lambda: json.loads((out / "obstime.json").read_text()))

    # ---- 8. figures + report -------------------------------------------------------------------------
    def do_report():
        fig = plot_mu_mhi_emulator(mu_mhi_bands(ds, bin_dex=0.25), mu_of_mhi_bands(emu, np.linspace(*emu.mhi_range, 61)),
                                   ds["log_mhi"].values, ds["mu"].values, mock, title=f"{src.name} / {DEMO_LENS}")
        save_figure(fig, out / "figures" / "mu_mhi.png", dpi=110)
        return True

    steps.run("figures", "mu_HI(M_HI) figure", {"sim": h_sim, "emu": h_emu, "mock": h_mock}, ["figures/mu_mhi.png"],
              do_report, lambda: True)
    fd = flux_distribution(ds)
    mu_all = np.asarray(ds["mu"].values, float)
    summary = {
        "hilens_version": __version__, "quick": bool(quick), "config": cfg.to_dict(),
        "lens": {"name": DEMO_LENS, "z_lens": float(forward().lens.z_lens)},
        "source": {"name": src.name, "z": float(src.z), "ra_deg": src.ra_deg, "dec_deg": src.dec_deg,
                   "x_arcsec": forward().centre[0], "y_arcsec": forward().centre[1]},
        "simulation": {"n": int(n_all), "prior": cfg.sim_prior, "mu_median": float(np.median(mu_all)),
                       "mu_lo68": float(np.percentile(mu_all, 16)), "mu_hi68": float(np.percentile(mu_all, 84)),
                       "flux_median_jyhz": float(fd["median"]), "grid_settings": FAST_GRID_SETTINGS.describe()},
        "emulator": {"n_train": int(n_tr), "n_components": emu.n_components,
                     "nll_per_draw_nats": emu.fit_info.get("nll_per_draw_nats"),
                     "validation": {"ks_pvalue": val["ks_pvalue"], "min_ks_pvalue": _nanmin(val["ks_pvalue"]),
                                    "max_abs_quantile_diff_dex": val["max_abs_diff_dex"], "passed": val["passed"],
                                    "bin_edges": val["bin_edges"]}},
        "mock": mock,
        "posterior": {**{k: v for k, v in post.items() if k != "source"}, "prior": prior.describe(),
                      "sampler": _sampler(cfg),
                      "warnings": post_extra.get("warnings", [])},
        "posterior_mstar_prior": post_extra.get("mstar_prior"),
        "coverage": {k: v for k, v in cov["sbc"].items() if k not in ("truths", "model_index", "mu_true", "flux_true",
                                                                   "flux_obs", "median", "lo68", "hi68", "lo95",
                                                                   "hi95", "ranks", "pit")},
        "bias": cov["bias"],
        "observing_time": obs,
        "steps": steps.log,
        "figures": sorted(str(p.relative_to(out)) for p in (out / "figures").glob("*.png")),
    }
    summary["wall_s"] = round(time.perf_counter() - t_all, 1)
    (out / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=1))
    (out / "report.md").write_text(_report_md(summary, val))
    say(f"hilens demo: done in {summary['wall_s']:.1f} s; report: {out / 'report.md'}")
    return to_jsonable(summary)


def _nanmin(v) -> float | None:
    a = np.asarray([np.nan if x is None else x for x in v], float)
    return float(np.nanmin(a)) if np.any(np.isfinite(a)) else None


def _fmt(v, spec=".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def _report_md(s: dict, val: dict) -> str:
    """The Markdown report of :func:`run_demo` (numbers from the summary dict)."""
    m, p, c, b, o = s["mock"], s["posterior"], s["coverage"], s["bias"], s["observing_time"]
    ev = s["emulator"]["validation"]
    ks = ", ".join(_fmt(v, ".2f") for v in ev["ks_pvalue"])
    lines = [
        "# hilens demo report",
        "",
        f"hilens-infer {s['hilens_version']}{' (quick mode)' if s['quick'] else ''}; wall time {s['wall_s']:.1f} s this "
        f"run ({sum(v['computed_seconds'] for v in s['steps'].values()):.1f} s to compute all steps; see Steps). "
        f"Source **{s['source']['name']}** (z = {s['source']['z']}) at (x, y) = ({s['source']['x_arcsec']:.2f}, "
        f"{s['source']['y_arcsec']:.2f}) arcsec behind **{s['lens']['name']}** (z = {s['lens']['z_lens']}).",
        "",
        "## 1. Simulations",
        f"{s['simulation']['n']} ray-traced HI disks, log M_HI ~ {s['simulation']['prior']}, METHOD.md nuisance priors. "
        f"mu_HI median {s['simulation']['mu_median']:.2f} (68 %: {s['simulation']['mu_lo68']:.2f}-"
        f"{s['simulation']['mu_hi68']:.2f}); median lensed flux {s['simulation']['flux_median_jyhz']:.3g} Jy Hz.",
        "",
        "![mu(M_HI)](figures/mu_mhi.png)",
        "",
        "## 2. Emulator and its validation",
        f"{s['emulator']['n_components']}-component spline Gaussian mixture fitted on {s['emulator']['n_train']} draws "
        f"(NLL {_fmt(s['emulator']['nll_per_draw_nats'])} nats/draw). Held-out PIT KS p-values per mass bin: {ks}; "
        f"largest 16/50/84 % quantile difference {ev['max_abs_quantile_diff_dex']:.4f} dex "
        f"({'passes' if ev['passed'] else 'FAILS'} the 0.02 dex / p >= 0.01 check).",
        "",
        "```",
        val.get("table", ""),
        "```",
        "",
        "![PIT](figures/pit.png)",
        "",
        "## 3. Mock detection and its posterior",
        f"True log M_HI = {m['log_mhi_true']}, a fresh disk (i = {m['inc_deg']:.1f} deg, PA = {m['pa_deg']:.1f} deg, "
        f"R_c = {m['r_c']:.3f}) with mu_HI = {m['mu_true']:.2f}: S_HI = {m['flux_true_jyhz']:.4g} Jy Hz; observed "
        f"S0 = {m['flux_obs_jyhz']:.4g} +- {m['sigma_jyhz']:.4g} Jy Hz.",
        "",
        f"Posterior ({p['sampler']}, prior {p['prior']}): log M_HI = **{p['log_mhi_median']:.3f}** "
        f"(68 %: {p['log_mhi_lo68']:.3f}-{p['log_mhi_hi68']:.3f}; 95 %: {p['log_mhi_lo95']:.3f}-{p['log_mhi_hi95']:.3f}); "
        f"mu_HI = {p['mu_median']:.2f} ({p['mu_lo68']:.2f}-{p['mu_hi68']:.2f}). r_hat = {p['r_hat']:.4f}, "
        f"bulk ESS = {p['ess_bulk']:.0f}, divergences = {p['n_divergent']}. Truth inside the 68 % interval: "
        f"{'yes' if p['truth_in_68'] else 'no'}; inside the 95 % interval: {'yes' if p['truth_in_95'] else 'no'}.",
    ]
    if s.get("posterior_mstar_prior"):
        q = s["posterior_mstar_prior"]
        lines += ["", f"With the M*-based prior ({q['prior']}, Maddox et al. 2015; quadrature engine): log M_HI = "
                      f"{q['log_mhi_median']:.3f} (68 %: {q['log_mhi_lo68']:.3f}-{q['log_mhi_hi68']:.3f})."]
    if p.get("warnings"):
        lines += ["", "Sampler warnings: " + "; ".join(p["warnings"])]
    c68, c95 = c["coverage"]["68"], c["coverage"]["95"]
    u = c["uniformity"]
    lines += [
        "", "![corner](figures/corner.png)", "",
        "## 4. Coverage (simulation-based calibration) and bias",
        f"{c['n']} mocks with truths from the prior and FRESH ray-traced disks, fixed sigma_S = {c['sigma_jyhz']:.4g} "
        f"Jy Hz, reconstructed with the {c['engine']} engine:",
        "",
        "| interval | empirical coverage | nominal | binomial sigma | within 2 sigma |",
        "|---|---|---|---|---|",
        f"| 68 % | {c68['fraction']:.3f} +- {c68['sigma_empirical']:.3f} | {c68['nominal']:.2f} | {c68['sigma_nominal']:.3f} | "
        f"{'yes' if c68['within_2sigma'] else 'no'} |",
        f"| 95 % | {c95['fraction']:.3f} +- {c95['sigma_empirical']:.3f} | {c95['nominal']:.2f} | {c95['sigma_nominal']:.3f} | "
        f"{'yes' if c95['within_2sigma'] else 'no'} |",
        "",
        f"Rank uniformity (L = {c['n_rank_draws']}): chi-square {u['chi2']:.1f} / {u['dof']} dof, p = {u['p_chi2']:.3f}; "
        f"KS p = {u['p_ks']:.3f}.",
        "",
        "![coverage](figures/coverage.png)",
        "",
        f"Bias experiment (METHOD.md): log M_HI = {b['log_mhi_true']}, mu_HI = {b['mu_true']:.2f} ({b['mu_mode']} of "
        f"fresh disks), S_HI = {b['flux_true_jyhz']:.4g} Jy Hz, {b['n']} noise realisations with sigma_S = S_HI/5: "
        f"mean recovered log M_HI = **{b['mean_recovered']:.3f}** (68 % spread {b['spread68_lo']:.3f}-"
        f"{b['spread68_hi']:.3f}; bias {b['bias_dex']:+.3f} +- {b['sem_dex']:.3f} dex); truths inside the 68 % "
        f"interval {b['frac68']:.3f} +- {b['frac68_err']:.3f}, inside the 95 % interval {b['frac95']:.3f} +- "
        f"{b['frac95_err']:.3f}.",
        "",
        "## 5. Observing time (MeerKAT)",
        f"nu_obs = {o['nu_obs_mhz']:.2f} MHz ({o['band']} band), SEFD {o['sefd_jy']:.0f} Jy, {o['antennas']} antennas, "
        f"line width {o['width_kms']:g} km/s, lensed image area above 1 % of peak {o['galaxy_area_arcsec2']:.1f} arcsec^2 "
        f"(beam {o['beam_area_arcsec2']:.0f} arcsec^2): **{o['hours']:.2f} h** on source for S/N = {o['snr']:g} on "
        f"S_HI = {o['flux_jyhz']:.4g} Jy Hz ({o['point_source_hours']:.2f} h if unresolved).",
        "",
        "![lensed image](figures/lensed_image.png)",
        "",
        "## Steps",
        "",
        "A step is reused when a hash of all its inputs matches `state.json` and its files exist; otherwise it is "
        "recomputed and its files overwritten.",
        "",
        "| step | computed in [s] | this run [s] | reused |",
        "|---|---|---|---|",
    ]
    lines += [f"| {k} | {v['computed_seconds']:.1f} | {v['seconds']:.1f} | {'yes' if v['reused'] else 'no'} |"
              for k, v in s["steps"].items()]
    lines += ["", "Files: `summary.json` (all numbers), `posterior.nc` (ArviZ InferenceData), `emulator.json`, "
                  "`simulations/*.nc` (SimulationSet), `lensed_hi.fits`, `figures/*.png`.", ""]
    return "\n".join(lines)
