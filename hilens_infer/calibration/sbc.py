"""Simulation-based calibration (SBC) of the HI-mass posterior: mocks from the forward model with fresh
ray-traced disks (:mod:`.forward`), reconstructed with the emulator-based posterior (:mod:`.quadrature` or
:mod:`.nuts`), ranked and tested for uniformity and coverage (:mod:`.stats`; Talts et al. 2018). Holds
:class:`SBCResult`, :func:`run_sbc`, :func:`plot_sbc`, :func:`compare_engines` (NUTS against quadrature) and
:func:`diagnose_sbc`. Imports cosmology, errors, plots (lazily) and calibration.util, .forward, .quadrature,
.nuts, .stats and .common.

Noise model of the SBC. sigma_S must not carry information about the truth that the analysis ignores:
with sigma_S = S_HI,true / 5 (the bias experiment's choice), the quoted sigma_S would reveal S_HI
exactly. The SBC therefore uses ONE fixed sigma_S for all mocks (default: the flux of the prior-median
mass at the emulator's median magnification divided by ``snr_ref`` = 5), so it tests exactly the
likelihood the reconstruction assumes. The bias experiment follows METHOD.md (sigma_S = S_HI / 5).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import default_cosmology
from ..errors import InputError
from ..validate import mixture_weights
from .common import _reconstruct, default_sigma_jyhz
from .forward import fresh_key
from .nuts import nuts_posteriors
from .quadrature import quadrature_posteriors
from .stats import interval_coverage, rank_uniformity, sbc_ranks
from .util import _as_list, _parse_prior


@dataclass
class SBCResult:
    """Outcome of :func:`run_sbc` (arrays per mock; fluxes in Jy Hz, masses in log10 Msun).

    ``coverage``: {"68": ..., "95": ...} of :func:`interval_coverage`; ``uniformity``: the
    :func:`rank_uniformity` dict; ``pit``: F(truth) from the engine (quadrature: the posterior CDF;
    NUTS: rank / L); ``settings`` and ``timings`` [s].
    """

    engine: str
    truths: np.ndarray
    model_index: np.ndarray
    mu_true: np.ndarray
    flux_true: np.ndarray
    flux_obs: np.ndarray
    sigma_jyhz: float
    median: np.ndarray
    lo68: np.ndarray
    hi68: np.ndarray
    lo95: np.ndarray
    hi95: np.ndarray
    ranks: np.ndarray
    n_rank_draws: int
    pit: np.ndarray
    coverage: dict
    uniformity: dict
    settings: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    n_divergent: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of mocks."""
        return int(self.truths.size)

    def passed(self, nsigma: float = 2.0, p_min: float = 0.01) -> bool:
        """True when both coverages lie within ``nsigma`` binomial sigma of nominal and the rank chi-square p >= p_min."""
        ok = all(abs(c["fraction"] - c["nominal"]) <= nsigma * c["sigma_nominal"] for c in self.coverage.values())
        return bool(ok and self.uniformity["p_chi2"] >= p_min)

    def to_dict(self, arrays: bool = False) -> dict:
        """JSON-ready summary (``arrays``: include the per-mock arrays)."""
        d = {"engine": self.engine, "n": self.n, "sigma_jyhz": self.sigma_jyhz, "n_rank_draws": self.n_rank_draws,
             "coverage": self.coverage, "uniformity": {k: v for k, v in self.uniformity.items()},
             "passed_2sigma": self.passed(), "settings": self.settings, "timings": self.timings,
             "bias_median_minus_truth_dex": float(np.mean(self.median - self.truths)),
             "pit_ks_p": _ks_p(self.pit)}
        if self.n_divergent is not None:
            d["n_divergent_total"] = int(np.sum(self.n_divergent))
            d["n_mocks_with_divergences"] = int(np.sum(np.asarray(self.n_divergent) > 0))
        if arrays:
            for k in ("truths", "model_index", "mu_true", "flux_true", "flux_obs", "median", "lo68", "hi68", "lo95",
                      "hi95", "ranks", "pit"):
                d[k] = np.asarray(getattr(self, k)).tolist()
        return d

    def table(self) -> str:
        """Plain-text summary: coverages with binomial errors and the uniformity tests."""
        lines = [f"SBC ({self.engine}, {self.n} mocks, sigma_S = {self.sigma_jyhz:.4g} Jy Hz, L = {self.n_rank_draws})"]
        for k, c in self.coverage.items():
            lines.append(f"  {k} % interval: coverage {c['fraction']:.3f} +- {c['sigma_empirical']:.3f} "
                         f"(nominal {c['nominal']:.2f} +- {c['sigma_nominal']:.3f}; z = {c['z']:+.2f})")
        u = self.uniformity
        lines.append(f"  ranks: chi2 = {u['chi2']:.1f} / {u['dof']} dof, p = {u['p_chi2']:.3f}; KS p = {u['p_ks']:.3f}")
        return "\n".join(lines)


def _ks_p(u) -> float:
    from scipy import stats

    return float(stats.kstest(np.asarray(u, float), "uniform").pvalue)


def run_sbc(forward, emulators, prior, n: int = 1000, *, weights=None, sigma_jyhz: float | None = None,
            snr_ref: float = 5.0, engine: str = "quadrature", seed: int = 0, n_rank_draws: int = 99,
            n_bins: int = 20, nuts_kwargs: dict | None = None, quad_kwargs: dict | None = None,
            data_from: str = "raytrace", progress: Callable | None = None) -> SBCResult:
    """Simulation-based calibration of the HI-mass posterior (module docstring; Talts et al. 2018).

    ``forward``: a :class:`ForwardModel` (or one per lens model, paired with ``emulators`` and drawn with
    ``weights``); ``emulators``: the Emulator(s) the reconstruction uses; ``prior``: the reconstruction
    prior (truths are drawn from it); ``n`` mocks; ``sigma_jyhz``: the fixed noise sigma_S [Jy Hz]
    (default :func:`default_sigma_jyhz` with ``snr_ref``); ``engine``: ``"quadrature"`` or ``"nuts"``;
    ``n_rank_draws`` L posterior draws per mock for the ranks (L + 1 divisible by ``n_bins`` keeps the
    chi-square exact); ``data_from``: ``"raytrace"`` (fresh ray-traced disks, the real test) or
    ``"emulator"`` (mu drawn from the emulators themselves: isolates the inference numerics, see
    :func:`diagnose_sbc`; ``forward`` may then be None). ``nuts_kwargs`` go to :func:`nuts_posteriors`,
    ``quad_kwargs`` to :func:`quadrature_posteriors`. Deterministic given ``seed``.
    """
    t_all = time.perf_counter()
    emus = _as_list(emulators)
    if forward is None:
        if data_from != "emulator":
            raise InputError("forward=None is only allowed with data_from='emulator' (no ray tracing)")
        fwd = []
        z, cosmo = float(emus[0].z_source), default_cosmology()
    else:
        fwd = _as_list(forward)
        if len(fwd) != len(emus):
            raise InputError(f"{len(fwd)} forward model(s) for {len(emus)} emulator(s): give one per lens model")
        z, cosmo = fwd[0].z_source, fwd[0].cosmo
    w = mixture_weights(weights, len(emus))
    prior = _parse_prior(prior)
    n = int(n)
    if n < 1:
        raise InputError(f"n must be >= 1, got {n}")
    say = progress or (lambda msg: None)
    k_truth, k_model, k_draw, k_noise, k_post = jax.random.split(fresh_key(seed), 5)
    truths = np.asarray(prior.sample(k_truth, n), float)
    model = np.asarray(jax.random.choice(k_model, len(emus), (n,), p=jnp.asarray(w)), int) if len(emus) > 1 \
        else np.zeros(n, int)
    t0 = time.perf_counter()
    mu = np.empty(n)
    if data_from == "raytrace":
        for k, fm in enumerate(fwd):
            sel = np.nonzero(model == k)[0]
            if sel.size:
                mu[sel] = fm.draw(jax.random.fold_in(k_draw, k), truths[sel])["mu"]
    elif data_from == "emulator":
        for k, e in enumerate(emus):
            sel = np.nonzero(model == k)[0]
            if sel.size:
                mu[sel] = 10.0 ** np.asarray(e.sample(jax.random.fold_in(k_draw, k), jnp.asarray(truths[sel]), 1),
                                             float)[0]
    else:
        raise InputError(f"data_from must be 'raytrace' or 'emulator', got {data_from!r}")
    t_draw = time.perf_counter() - t0
    flux_true = np.asarray(cosmo.hi_flux_jyhz(truths, mu, z), float)
    sig = float(sigma_jyhz) if sigma_jyhz is not None else default_sigma_jyhz(emus, prior, snr_ref, w, z, cosmo)
    if not (sig > 0 and math.isfinite(sig)):
        raise InputError(f"sigma_jyhz must be > 0 Jy Hz, got {sig}")
    flux_obs = flux_true + sig * np.asarray(jax.random.normal(k_noise, (n,)), float)
    say(f"SBC: {n} mocks ({data_from}, {t_draw:.1f} s), sigma_S = {sig:.4g} Jy Hz; reconstructing with {engine}")
    t0 = time.perf_counter()
    rec = _reconstruct(engine, emus, flux_obs, sig, prior, w, k_post, int(n_rank_draws), cosmo, z, nuts_kwargs,
                       quad_kwargs)
    t_rec = time.perf_counter() - t0
    q = rec["q"]
    ranks = sbc_ranks(truths, rec["rank_draws"])
    L = int(rec["rank_draws"].shape[1])
    if engine == "quadrature":
        pit = rec["post"].cdf_at(truths)
    else:
        pit = (np.sum(rec["all_draws"] < truths[:, None], axis=1) + 0.5) / (rec["all_draws"].shape[1] + 1.0)
    cov = {"68": interval_coverage((truths >= q[:, 1]) & (truths <= q[:, 2]), 0.68),
           "95": interval_coverage((truths >= q[:, 3]) & (truths <= q[:, 4]), 0.95)}
    uni = rank_uniformity(ranks, L, n_bins, seed)
    settings = {"engine": engine, "seed": int(seed), "prior": prior.describe(), "weights": w.tolist(),
                "data_from": data_from, "snr_ref": float(snr_ref), "n_rank_draws": L,
                "forward": [fm.name for fm in fwd] or None, "z_source": z,
                "nuts": dict(nuts_kwargs or {}), "quadrature": dict(quad_kwargs or {})}
    timings = {"draws_s": t_draw, "reconstruct_s": t_rec, "total_s": time.perf_counter() - t_all}
    if "wall_nuts_s" in rec:
        timings["nuts_s"] = rec["wall_nuts_s"]
    res = SBCResult(engine, truths, model, mu, flux_true, flux_obs, sig, q[:, 0], q[:, 1], q[:, 2], q[:, 3], q[:, 4],
                    ranks, L, pit, cov, uni, settings, timings, rec.get("n_divergent"))
    say(res.table().replace("\n", "\n    "))
    return res


def plot_sbc(result: SBCResult, path=None, title: str = ""):
    """Figure: rank histogram with the 99 % binomial band of a uniform histogram, and the empirical
    coverage of the 68/95 % intervals with binomial 1- and 2-sigma bars. Saved to ``path`` when given."""
    from .. import plots as _plots  # noqa: F401  (headless backend)
    import matplotlib.pyplot as plt
    from scipy import stats

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.5, 3.6), gridspec_kw={"width_ratios": [2.2, 1]})
    u = result.uniformity
    b = u["n_bins"]
    cnt = np.asarray(u["counts"])
    exp = np.asarray(u["expected"])
    x = np.arange(b)
    pb = exp / result.n
    lo = stats.binom.ppf(0.005, result.n, pb)
    hi = stats.binom.ppf(0.995, result.n, pb)
    a1.fill_between(np.r_[x, b] - 0.5, np.r_[lo, lo[-1]], np.r_[hi, hi[-1]], step="post", color="0.85",
                    label="99 % band (uniform)")
    a1.bar(x, cnt, width=0.9, color="tab:blue", alpha=0.8, label="ranks")
    a1.axhline(result.n / b, color="k", lw=0.8)
    a1.set_xlabel(f"rank of truth among L = {result.n_rank_draws} draws (binned)")
    a1.set_ylabel("mocks")
    a1.set_title(f"SBC ranks: chi2 p = {u['p_chi2']:.2f}, KS p = {u['p_ks']:.2f}", fontsize=9)
    a1.legend(fontsize=7, loc="lower right")
    for i, (k, c) in enumerate(result.coverage.items()):
        a2.errorbar([i], [c["fraction"]], yerr=[[2 * c["sigma_nominal"]], [2 * c["sigma_nominal"]]], fmt="none",
                    ecolor="0.6", elinewidth=6, alpha=0.6)
        a2.errorbar([i], [c["fraction"]], yerr=[c["sigma_empirical"]], fmt="o", color="tab:red", capsize=3)
        a2.plot([i - 0.3, i + 0.3], [c["nominal"]] * 2, color="k", lw=1.2)
    a2.set_xticks(range(len(result.coverage)))
    a2.set_xticklabels([f"{k} %" for k in result.coverage])
    a2.set_xlim(-0.6, len(result.coverage) - 0.4)
    a2.set_ylabel("empirical coverage")
    a2.set_title("coverage (black: nominal;\ngrey: nominal-centred 2 sigma)", fontsize=8)
    fig.suptitle(title or f"SBC: {result.n} mocks, {result.engine}", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), dpi=110)
    return fig


def compare_engines(emulators, flux_jyhz, sigma_jyhz, prior, *, weights=None, nuts_kwargs=None, quad_kwargs=None,
                    seed: int = 0) -> dict:
    """NUTS against quadrature on the same fluxes: per mock, the differences of the median and of the 16/84 and
    2.5/97.5 % quantiles [dex], also in units of the quadrature posterior sd. A sampler problem shows as
    |d median| >> the Monte Carlo error (~ sd / sqrt(ESS)). Returns arrays and their summary (max, rms)."""
    emus = _as_list(emulators)
    prior = _parse_prior(prior)
    quad = quadrature_posteriors(emus, flux_jyhz, sigma_jyhz, prior, weights=weights, **(quad_kwargs or {}))
    nut = nuts_posteriors(emus, flux_jyhz, sigma_jyhz, prior, weights=weights, seed=seed, **(nuts_kwargs or {}))
    qq = quad.quantile([0.5, 0.16, 0.84, 0.025, 0.975])
    qn = np.percentile(nut["draws"], [50, 16, 84, 2.5, 97.5], axis=1).T
    m = quad.log_mhi
    mean = np.trapezoid(quad.pdf * m[None], m, axis=1)
    sd = np.sqrt(np.maximum(np.trapezoid(quad.pdf * (m[None] - mean[:, None]) ** 2, m, axis=1), 1e-12))
    d = qn - qq
    return {"quadrature_q": qq, "nuts_q": qn, "diff_dex": d, "diff_over_sd": d / sd[:, None], "sd_dex": sd,
            "n_divergent": nut["n_divergent"], "nuts_wall_s": nut["wall_s"],
            "max_abs_median_diff_dex": float(np.max(np.abs(d[:, 0]))),
            "rms_median_diff_over_sd": float(np.sqrt(np.mean((d[:, 0] / sd) ** 2))),
            "max_abs_q_diff_over_sd": float(np.max(np.abs(d / sd[:, None])))}


def diagnose_sbc(forward, emulators, prior, n: int = 500, *, weights=None, sigma_jyhz=None, seed: int = 0,
                 n_nuts: int = 100, nuts_kwargs=None, progress=None) -> dict:
    """Which part is at fault when an SBC fails: the emulator, the sampler, or the model/likelihood code.

    1. **emulator**: PIT of the emulator on ``n`` fresh ray-traced (log M_HI, mu) pairs drawn at prior truths
       (KS test; :func:`hilens_infer.emulator.validate_emulator` on fresh draws);
    2. **model / numerics**: SBC with the quadrature engine on data drawn from the emulator itself: must pass
       whatever the emulator's accuracy (fails only if the likelihood or prior handling is wrong);
    3. **emulator in the posterior**: SBC with the quadrature engine on fresh ray-traced data;
    4. **sampler**: NUTS against quadrature on ``n_nuts`` of those mocks (:func:`compare_engines`).
    Returns each step's numbers and a one-line ``verdict``.
    """
    from scipy import stats

    emus = _as_list(emulators)
    fwd = _as_list(forward)
    prior = _parse_prior(prior)
    say = progress or (lambda m: None)
    out: dict = {}
    key = fresh_key(seed, 17)
    x = np.asarray(prior.sample(key, int(n)), float)
    pits = []
    for k, (fm, e) in enumerate(zip(fwd, emus)):
        d = fm.draw(jax.random.fold_in(key, k + 1), x)
        pits.append(np.asarray(e.cdf(jnp.log10(jnp.asarray(d["mu"])), jnp.asarray(x)), float))
    out["emulator_pit_ks_p"] = [float(stats.kstest(p, "uniform").pvalue) for p in pits]
    say(f"diagnose: emulator PIT on fresh draws KS p = {out['emulator_pit_ks_p']}")
    s_emu = run_sbc(fwd, emus, prior, n, weights=weights, sigma_jyhz=sigma_jyhz, seed=seed + 1, data_from="emulator")
    out["sbc_emulator_data"] = s_emu.to_dict()
    s_rt = run_sbc(fwd, emus, prior, n, weights=weights, sigma_jyhz=sigma_jyhz, seed=seed + 2)
    out["sbc_raytrace_data"] = s_rt.to_dict()
    say(f"diagnose: SBC(emulator data) passed={s_emu.passed()}, SBC(ray-traced) passed={s_rt.passed()}")
    if n_nuts:
        m = min(int(n_nuts), s_rt.n)
        cmp_ = compare_engines(emus, s_rt.flux_obs[:m], s_rt.sigma_jyhz, prior, weights=weights,
                               nuts_kwargs=nuts_kwargs, seed=seed)
        out["nuts_vs_quadrature"] = {k: v for k, v in cmp_.items() if np.ndim(v) == 0}
        out["nuts_vs_quadrature"]["n_divergent_total"] = int(np.sum(cmp_["n_divergent"]))
        say(f"diagnose: NUTS - quadrature medians: max {cmp_['max_abs_median_diff_dex']:.4f} dex, "
            f"rms {cmp_['rms_median_diff_over_sd']:.3f} sd")
    if not s_emu.passed():
        v = "model/likelihood numerics: the SBC fails even on emulator-generated data"
    elif not s_rt.passed():
        v = "emulator: calibrated on its own data but not on fresh ray-traced disks (refit with more draws/components)"
    elif n_nuts and out["nuts_vs_quadrature"]["rms_median_diff_over_sd"] > 0.2:
        v = "sampler: NUTS posteriors differ from the exact quadrature ones"
    else:
        v = "all calibrated: emulator, model and (where checked) sampler"
    out["verdict"] = v
    return out
