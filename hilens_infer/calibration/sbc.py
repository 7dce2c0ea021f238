"""Calibration and planning: simulation-based calibration (SBC), the bias experiment, relative-uncertainty curves.

METHOD.md "Validation experiments": the posteriors of :mod:`hilens_infer.infer` must be calibrated
(coverage) and unbiased. Every study here draws mock observations through the SAME forward model
as the simulations (METHOD.md "Forward model"), with FRESH ray-traced disks, never through the
emulator, so that emulator error shows up as miscalibration:

1. a truth log10 M_HI from the reconstruction prior (or fixed, for the bias experiment);
2. a fresh set of HI-disk nuisance parameters (METHOD.md priors: PA uniform on [0, 180) deg,
   i with density sin i, ln R_c ~ Normal(-0.1, 0.3); :func:`hilens_infer.simulate.draw_parameters`)
   ray traced on the cached source-plane grid (:func:`hilens_infer.simulate.magnify_draws`) -> mu_HI;
3. S_HI = mu_HI M_HI / (49.7 D_L^2) [Jy Hz] (METHOD.md "Forward model") and S0 ~ Normal(S_HI, sigma_S).

Each mock is then reconstructed with the emulator-based posterior (METHOD.md "Inference")

    p(x | S0) ∝ p(x) ∫ p(S0 | S_HI) p(y | x) dy,   x = log10 M_HI,  y = log10 mu,  S_HI = 10^(x + y - c),

c = log10(49.7 D_L^2). Two engines do this:

* ``"nuts"``: :func:`hilens_infer.infer.reconstruct_many` (NUTS, all mocks in one vectorised call);
* ``"quadrature"``: the same posterior by direct numerical integration on a grid (:func:`quadrature_posteriors`,
  vectorised over mocks with JAX): exact up to the grid, thousands of reconstructions per minute,
  and the reference that NUTS is checked against (:func:`compare_engines`).

Statistics (Talts et al. 2018, arXiv:1804.06788, "Validating Bayesian inference algorithms with
simulation-based calibration", Sec. 3-4): the rank r of the truth among L posterior draws is uniform on
{0..L} for a calibrated posterior; uniformity is tested by a chi-square test on B equal rank bins
(Pearson 1900) and a Kolmogorov-Smirnov test on the randomised PIT (r + U)/(L + 1) (Massey 1951).
The empirical coverage of the 68 % / 95 % central intervals is binomial: its standard error at the
nominal level p is sqrt(p (1 - p) / n) (e.g. Casella & Berger 2002, Sec. 10.4).

Noise model of the SBC. sigma_S must not carry information about the truth that the analysis ignores:
with sigma_S = S_HI,true / 5 (the bias experiment's choice), the quoted sigma_S would reveal S_HI
exactly. The SBC therefore uses ONE fixed sigma_S for all mocks (default: the flux of the prior-median
mass at the emulator's median magnification divided by ``snr_ref`` = 5), so it tests exactly the
likelihood the reconstruction assumes. The bias experiment follows METHOD.md (sigma_S = S_HI / 5).
"""
from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from .cosmology import HI_MASS_CONST, Cosmology, default_cosmology
from .emulator import Emulator, EmulatorWarning, mixture_log_prob
from .errors import InputError
from .raytrace import GridSettings
from .simulate import SimulationConfig, draw_parameters, load_lens_cached, magnify_draws, source_q_min
from .sources import Source, load_source

__all__ = [
    "FRESH_KEY_TAG", "FAST_GRID_SETTINGS", "ForwardModel", "fresh_key", "to_jsonable", "QuadraturePosteriors",
    "quadrature_posteriors", "nuts_posteriors",
    "sbc_ranks", "rank_uniformity", "interval_coverage", "SBCResult", "run_sbc", "plot_sbc", "compare_engines",
    "diagnose_sbc", "BiasResult", "bias_experiment", "bias_table", "relative_uncertainty_curves",
    "plot_relative_uncertainty", "default_sigma_jyhz", "prepare_emulator", "median_mu",
]

#: folded into the study seed so that fresh draws never reuse a simulation chunk's key
#: (chunks use ``fold_in(PRNGKey(seed), k)`` with small k; this tag is far beyond any chunk index)
FRESH_KEY_TAG = 0x5BC0FFEE & 0x7FFFFFFF
#: ray-tracer settings of the demo, the notebooks' quick mode and the calibration tests: the default
#: GridSettings except that nearly edge-on disks need only 1/8 of a pixel across their projected scale
#: length cos(i) r_d instead of 1/2 (``min_pixels_per_thickness``), so draws with cos i < 1/4 are traced on
#: pixels up to 4x coarser than the default. Calibration studies are unaffected because the simulations and
#: the fresh mocks share the settings. Measured against the default for the demo source at i = 85-89 deg
#: (log M_HI 8.2 and 9.8): |d mu| / mu <= 0.19 %; next to a caustic cusp of the SIE + shear test lens at
#: i = 80-90 deg (log M_HI 9) it reaches 1.4 % (session 3), so it is not the default.
FAST_GRID_SETTINGS = GridSettings(min_pixels_per_thickness=0.125)
#: nominal central-interval levels and their quantiles (the 16/84 and 2.5/97.5 % of infer.summarize)
LEVELS = {"68": (0.68, 0.16, 0.84), "95": (0.95, 0.025, 0.975)}


def _log_c(z: float, cosmo: Cosmology) -> float:
    """log10(49.7 D_L^2 / Mpc^2): S_HI = 10^(log M_HI + log mu - c) (METHOD.md "Forward model")."""
    return float(np.log10(HI_MASS_CONST * float(cosmo.luminosity_distance_mpc(z)) ** 2))


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, float).ravel()
    if w.size != n or np.any(~np.isfinite(w)) or np.any(w < 0) or abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must be {n} finite numbers >= 0 summing to 1, got {w.tolist()}")
    return w


def _parse_prior(prior):
    from .infer import LogUniformPrior, MstarPrior, parse_prior

    if isinstance(prior, str):
        prior = parse_prior(prior)
    if not isinstance(prior, (LogUniformPrior, MstarPrior)):
        raise InputError(f"prior must be an infer.LogUniformPrior, MstarPrior or a parse_prior string, got "
                         f"{type(prior).__name__}")
    return prior


def _prior_support(prior) -> tuple[float, float]:
    lo, hi = prior.support(1e-6) if getattr(prior, "kind", "") == "mstar" else prior.support()
    return float(lo), float(hi)


# ============================================================================================
# the forward model with fresh ray-traced draws
# ============================================================================================
@dataclass
class ForwardModel:
    """One source behind one lens model, ray traced afresh for every mock (module docstring, steps 2-3).

    ``source``: a :class:`~hilens_infer.sources.Source` or SOURCE spec; ``lens_spec``: what
    :func:`hilens_infer.lens.registry.load_lens` accepts (the lens is loaded through the per-process
    cache of :mod:`hilens_infer.simulate`); ``config``: the :class:`SimulationConfig` of the source's
    simulations (its ray-tracer ``settings``, ``nuisance`` priors, ``position`` mode,
    ``cosmology`` and mass ``prior``, which fixes the grids). With the same config and lens spec the
    source-plane grids are those of :func:`hilens_infer.simulate.simulate` (shared through its grid cache).
    """

    source: Source | str
    lens_spec: str
    config: SimulationConfig = field(default_factory=SimulationConfig)
    z_lens: float | None = None

    def __post_init__(self):
        self.source = load_source(self.source)
        self.lens_spec = str(self.lens_spec).strip()
        self.lens = load_lens_cached(self.lens_spec, self.z_lens, None)
        self.cosmo = self.config.cosmo
        self.centre = self.source.source_offsets(self.lens, self.cosmo, self.config.position)
        self.log_c = _log_c(self.source.z, self.cosmo)

    @property
    def z_source(self) -> float:
        """Source redshift."""
        return float(self.source.z)

    @property
    def name(self) -> str:
        """``source / lens label`` for tables."""
        from .simulate import lens_label

        return f"{self.source.name} / {lens_label(self.lens_spec)}"

    def flux_jyhz(self, log_mhi, mu) -> np.ndarray:
        """S_HI [Jy Hz] = mu 10^log_mhi / (49.7 D_L^2) (METHOD.md "Forward model")."""
        return np.asarray(self.cosmo.hi_flux_jyhz(np.asarray(log_mhi, float), np.asarray(mu, float), self.source.z),
                          float)

    def draw(self, key, log_mhi) -> dict:
        """Fresh ray-traced disks at the given log10 M_HI [Msun] (one per element).

        Nuisance parameters from ``config.nuisance`` and the source's orientation (METHOD.md priors,
        :func:`~hilens_infer.simulate.draw_parameters`; the mass draw is replaced by ``log_mhi``),
        traced with :func:`~hilens_infer.simulate.magnify_draws` on the simulation's grids. Returns
        NumPy arrays ``log_mhi``, ``r_c``, ``inc_deg`` [deg], ``pa_deg`` [deg E of N], ``mu``,
        ``r_d_kpc`` [kpc] and ``flux_jyhz`` (S_HI [Jy Hz]).
        """
        x = np.atleast_1d(np.asarray(log_mhi, float))
        mp = self.config.mass_prior(self.source)
        d = draw_parameters(key, x.size, mp, self.source, self.config.nuisance)
        d["log_mhi"] = x
        d.pop("log_mstar", None)
        res = magnify_draws(self.lens, self.source.z, self.centre, d, self.config.settings, self.cosmo,
                            self.config.nuisance, cache_key=(self.lens_spec, self.z_lens, None),
                            log_mhi_range=mp.support(), q_min=source_q_min(self.source))
        d["mu"] = res["mu"]
        d["r_d_kpc"] = res["r_d_kpc"]
        d["flux_jyhz"] = self.flux_jyhz(x, res["mu"])
        return d


def fresh_key(seed: int, stream: int = 0):
    """The JAX key of fresh draws for study ``seed``: fold_in(fold_in(PRNGKey(seed), FRESH_KEY_TAG), stream)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(int(seed)), FRESH_KEY_TAG), int(stream))


# ============================================================================================
# the quadrature engine
# ============================================================================================
@dataclass
class QuadraturePosteriors:
    """Posteriors of log10 M_HI of many mocks on one grid (:func:`quadrature_posteriors`).

    ``log_mhi`` (n_x,) [log10 Msun]; ``pdf`` (n, n_x) [1/dex], normalised by the trapezoid rule;
    ``cdf`` (n, n_x). Quantiles and draws invert the CDF by linear interpolation.
    """

    log_mhi: np.ndarray
    pdf: np.ndarray
    cdf: np.ndarray

    @property
    def n(self) -> int:
        """Number of posteriors."""
        return int(self.pdf.shape[0])

    def quantile(self, q) -> np.ndarray:
        """Quantiles ``q`` (scalar or sequence in [0, 1]) of log10 M_HI, shape (n,) or (n, len(q))."""
        qa = np.atleast_1d(np.asarray(q, float))
        out = np.empty((self.n, qa.size))
        for i in range(self.n):
            c, idx = np.unique(self.cdf[i], return_index=True)
            out[i] = np.interp(qa, c, self.log_mhi[idx])
        return out[:, 0] if np.ndim(q) == 0 else out

    def cdf_at(self, log_mhi) -> np.ndarray:
        """P(log10 M_HI < ``log_mhi`` | S0) per posterior (``log_mhi`` scalar or (n,))."""
        x = np.broadcast_to(np.asarray(log_mhi, float), (self.n,))
        return np.array([np.interp(x[i], self.log_mhi, self.cdf[i]) for i in range(self.n)])

    def sample(self, key, n_draws: int) -> np.ndarray:
        """``n_draws`` iid posterior draws per posterior (inverse CDF of uniform deviates), shape (n, n_draws)."""
        u = np.asarray(jax.random.uniform(key, (self.n, int(n_draws))), float)
        out = np.empty_like(u)
        for i in range(self.n):
            c, idx = np.unique(self.cdf[i], return_index=True)
            out[i] = np.interp(u[i], c, self.log_mhi[idx])
        return out

    def mean_mass(self) -> np.ndarray:
        """Posterior mean of the linear mass <M_HI> [Msun] per posterior (trapezoid rule)."""
        m = 10.0 ** self.log_mhi
        return np.trapezoid(self.pdf * m[None], self.log_mhi, axis=1)

    def summary(self) -> list[dict]:
        """Per posterior: ``log_mhi_median``, ``log_mhi_lo68``/``hi68`` (16/84 %), ``log_mhi_lo95``/``hi95``
        (2.5/97.5 %) [log10 Msun] (the keys of :func:`hilens_infer.infer.summarize`) and ``mean_mhi`` [Msun]."""
        q = self.quantile([0.5, 0.16, 0.84, 0.025, 0.975])
        mm = self.mean_mass()
        return [{"log_mhi_median": float(a[0]), "log_mhi_lo68": float(a[1]), "log_mhi_hi68": float(a[2]),
                 "log_mhi_lo95": float(a[3]), "log_mhi_hi95": float(a[4]), "mean_mhi": float(b)}
                for a, b in zip(q, mm)]


@functools.lru_cache(maxsize=8)
def _quad_kernel(batch: int):
    """jit(lax.map over mocks) of log p(x) + log ∫ p(y = e + c - x | x) L(10^e) de on (n_x) x (n_e) points."""

    def run(xg, log_px, lw, m, s, c, e_grid, log_lw):
        def one(args):
            e, llw = args  # (n_e,), (n_e,)
            y = e[None, :] + c - xg[:, None]  # (n_x, n_e): log mu on the line of constant flux 10^e
            lp = mixture_log_prob(lw[:, None, :], m[:, None, :], s[:, None, :], y)
            return log_px + logsumexp(lp + llw[None, :], axis=1)

        return jax.lax.map(one, (e_grid, log_lw), batch_size=batch)

    return jax.jit(run)


def _mixture_on_grid(emulators, weights, xg):
    """Lens-model mixture sum_k w_k p_k(y | x) as one Gaussian mixture per grid mass: (n_x, sum K) arrays."""
    lws, ms, ss = [], [], []
    for w, e in zip(weights, emulators):
        lw, m, s = (np.asarray(a, float) for a in e.components(jnp.asarray(xg)))
        lws.append(lw + (math.log(w) if w > 0 else -1e3))
        ms.append(m)
        ss.append(s)
    return np.concatenate(lws, -1), np.concatenate(ms, -1), np.concatenate(ss, -1)


def quadrature_posteriors(emulators, flux_jyhz, sigma_jyhz, prior, *, weights=None, upper_limit=False,
                          z_source: float | None = None, cosmology: Cosmology | None = None, n_x: int = 512,
                          n_log: int = 384, n_lin: int = 128, batch: int = 16) -> QuadraturePosteriors:
    """The posterior of :func:`hilens_infer.infer.reconstruct` by numerical integration, for many fluxes at once.

    p(x | S0) ∝ p(x) ∫ p(y | x) L(S0 | 10^(x + y - c)) dy (METHOD.md "Inference"), x = log10 M_HI on
    ``n_x`` uniform points over the prior support, p(y | x) = sum_k w_k p_k(log10 mu | x) the lens-model
    mixture of the emulators. At fixed x the substitution y = e + c - x (e = log10 S_HI) gives
    ∫ p(e + c - x | x) L(10^e) de, evaluated by the trapezoid rule on an e grid adapted to each mock:
    ``n_log`` points uniform in e over all fluxes the prior and emulators allow (up to S0 + 8 sigma_S)
    merged with ``n_lin`` points uniform in S_HI over S0 +- 8 sigma_S, so that both a prior-dominated
    and an almost noise-free likelihood (sigma_S -> 0, "lensing only") are resolved. L is Normal(S0 | S_HI,
    sigma_S), or Phi((S_lim - S_HI) / sigma_S) for upper limits (the likelihood of infer.hi_mass_model).

    ``emulators``: one Emulator per lens model (all of one source); ``flux_jyhz``, ``sigma_jyhz``
    [Jy Hz] and ``upper_limit``: scalars or arrays (n,); ``prior``: LogUniformPrior, MstarPrior or a
    parse_prior string; ``weights``: lens-model weights (default equal). Cost ~ n n_x (n_log + n_lin) K.
    """
    emus = _as_list(emulators)
    if not emus or not all(isinstance(e, Emulator) for e in emus):
        raise InputError("emulators must be one or more hilens_infer.emulator.Emulator")
    w = _weights(weights, len(emus))
    prior = _parse_prior(prior)
    cosmo = cosmology or default_cosmology()
    z = float(z_source if z_source is not None else emus[0].z_source)
    if not (z > 0 and math.isfinite(z)):
        raise InputError(f"z_source must be > 0, got {z}")
    f = np.atleast_1d(np.asarray(flux_jyhz, float))
    sg = np.broadcast_to(np.asarray(sigma_jyhz, float), f.shape).copy()
    up = np.broadcast_to(np.asarray(upper_limit, bool), f.shape).copy()
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(sg)) and np.all(sg > 0)):
        raise InputError("flux_jyhz must be finite and sigma_jyhz finite and > 0 (Jy Hz)")
    lo, hi = _prior_support(prior)
    for e in emus:
        elo, ehi = e.mhi_range
        if lo < elo - 1e-6 or hi > ehi + 1e-6:
            warnings.warn(EmulatorWarning(
                f"prior support [{lo:.3f}, {hi:.3f}] reaches beyond emulator {e.lens_model!r}'s range "
                f"[{elo:g}, {ehi:g}]; p(mu | M_HI) is held at its edge value there"), stacklevel=2)
    xg = np.linspace(lo, hi, int(n_x))
    log_px = np.asarray(prior.log_prob(jnp.asarray(xg)), float)
    log_px = np.where(np.isfinite(log_px), log_px, -1e300)
    lw, m, s = _mixture_on_grid(emus, w, xg)
    live = lw > -25.0
    ymin = float(np.min(np.where(live, m - 8 * s, np.inf)))
    ymax = float(np.max(np.where(live, m + 8 * s, -np.inf)))
    c = _log_c(z, cosmo)
    e_lo, e_hi = lo + ymin - c, hi + ymax - c
    # e grid per mock: log-uniform part + linear-in-flux part around S0
    s_top = f + 8.0 * sg
    top = np.where(s_top > 10.0 ** e_lo, np.log10(np.maximum(s_top, 1e-300)), e_hi)
    top = np.minimum(top, e_hi)
    ga = e_lo + np.linspace(0.0, 1.0, int(n_log))[None] * (top - e_lo)[:, None]
    lin_lo = np.where(up, 10.0 ** e_lo, np.maximum(f - 8.0 * sg, 10.0 ** e_lo))
    lin_hi = np.minimum(s_top, 10.0 ** e_hi)
    lin_hi = np.maximum(lin_hi, lin_lo * (1 + 1e-9))
    gb = np.log10(lin_lo[:, None] + np.linspace(0.0, 1.0, int(n_lin))[None] * (lin_hi - lin_lo)[:, None])
    eg = np.sort(np.concatenate([ga, gb], axis=1), axis=1)
    de = np.diff(eg, axis=1)
    wt = np.zeros_like(eg)
    wt[:, 1:] += 0.5 * de
    wt[:, :-1] += 0.5 * de
    sflux = 10.0 ** eg
    from scipy.special import log_ndtr as _lndtr

    log_l = np.where(up[:, None], _lndtr((f[:, None] - sflux) / sg[:, None]),
                     -0.5 * ((f[:, None] - sflux) / sg[:, None]) ** 2)
    log_lw = log_l + np.log(np.maximum(wt, 1e-300))
    lp = np.asarray(_quad_kernel(int(batch))(jnp.asarray(xg), jnp.asarray(log_px), jnp.asarray(lw), jnp.asarray(m),
                                             jnp.asarray(s), c, jnp.asarray(eg), jnp.asarray(log_lw)))
    mx = lp.max(axis=1, keepdims=True)
    if not np.all(np.isfinite(mx)):
        bad = int(np.argmax(~np.isfinite(mx[:, 0])))
        raise InputError(f"mock {bad}: flux {f[bad]:g} +- {sg[bad]:g} Jy Hz has zero likelihood over the prior "
                         f"support [{lo:.2f}, {hi:.2f}]")
    p = np.exp(lp - mx)
    p /= np.trapezoid(p, xg, axis=1)[:, None]
    dx = np.diff(xg)
    cdf = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(0.5 * (p[:, 1:] + p[:, :-1]) * dx, axis=1)], axis=1)
    cdf /= cdf[:, -1:]
    return QuadraturePosteriors(xg, p, cdf)


def nuts_posteriors(emulators, flux_jyhz, sigma_jyhz, prior, *, weights=None, upper_limit=False, num_chains: int = 2,
                    num_warmup: int = 200, num_samples: int = 150, max_tree_depth: int = 5,
                    parametrisation: str = "mass", seed: int = 0, **kwargs) -> dict:
    """Posterior draws of log10 M_HI for many fluxes of one source with NUTS (:func:`infer.reconstruct_many`).

    All mocks go into one vectorised call (every mock its own chains, step size and mass matrix).
    ``max_tree_depth`` 5 (<= 31 leapfrog steps) bounds the cost of the vectorised sampler (the 2-D
    posterior needs ~8 steps per transition). ``parametrisation`` defaults to infer's ``"mass"``
    parametrisation: SBC mocks span all S/N, and infer's default ``"flux"`` parametrisation was measured to
    fail below S/N ~ 3 (divergences, chains stuck; medians off by up to 0.75 dex from the exact quadrature
    posterior, which agrees with infer.grid_posterior from raw draws to 0.005 dex), while ``"mass"`` agrees
    with quadrature to 0.1 posterior sd (rms) at all S/N. Returns ``draws`` (n, chains x samples)
    [log10 Msun], ``summary`` (list of :func:`infer.summarize` dicts), ``n_divergent`` (n,), ``idata`` and
    ``wall_s``. Other keywords go to :func:`infer.reconstruct_many`.
    """
    from .infer import SourceInput, reconstruct_many, summarize

    emus = _as_list(emulators)
    prior = _parse_prior(prior)
    f = np.atleast_1d(np.asarray(flux_jyhz, float))
    sg = np.broadcast_to(np.asarray(sigma_jyhz, float), f.shape)
    up = np.broadcast_to(np.asarray(upper_limit, bool), f.shape)
    srcs = [SourceInput(emus, float(f[i]), float(sg[i]), prior, upper_limit=bool(up[i]), weights=weights)
            for i in range(f.size)]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = reconstruct_many(srcs, num_chains=int(num_chains), num_warmup=int(num_warmup),
                                 num_samples=int(num_samples), max_tree_depth=int(max_tree_depth), seed=int(seed),
                                 parametrisation=parametrisation, check=False, **{"num_prior_samples": 10, **kwargs})
    wall = time.perf_counter() - t0
    x = np.asarray(idata.posterior["log_mhi"].values)  # (C, N, S)
    draws = np.moveaxis(x, -1, 0).reshape(f.size, -1)
    div = np.asarray(idata.sample_stats["diverging"].values)
    ndiv = div.reshape(-1, f.size).sum(axis=0) if div.ndim == 3 else np.full(f.size, int(div.sum()))
    return {"draws": draws, "summary": summarize(idata), "n_divergent": ndiv, "idata": idata, "wall_s": wall}


# ============================================================================================
# SBC statistics
# ============================================================================================
def sbc_ranks(truth, draws) -> np.ndarray:
    """Rank of each truth among its posterior draws: r_i = #{l : draw_il < truth_i} in {0..L} (Talts et al. 2018)."""
    t = np.asarray(truth, float)
    d = np.asarray(draws, float)
    if d.ndim != 2 or d.shape[0] != t.size:
        raise InputError(f"draws must have shape (n, L) with n = {t.size} truths, got {d.shape}")
    return np.sum(d < t[:, None], axis=1).astype(int)


def rank_uniformity(ranks, n_draws: int, n_bins: int = 20, seed: int = 0) -> dict:
    """Uniformity tests of SBC ranks on {0..L} (L = ``n_draws``).

    Chi-square (Pearson 1900) on ``n_bins`` bins of the normalised rank (r + 1/2)/(L + 1), expected
    n/B each (exact when B divides L + 1; otherwise the expected counts follow the bin widths), with
    B - 1 degrees of freedom; Kolmogorov-Smirnov on the randomised PIT (r + U)/(L + 1), U ~ U(0, 1)
    (continuous and uniform under calibration; ``seed`` fixes U). Returns ``chi2``, ``dof``,
    ``p_chi2``, ``ks_stat``, ``p_ks``, ``counts``, ``expected``, ``n_bins``, ``n_draws``.
    """
    from scipy import stats

    r = np.asarray(ranks, int)
    L = int(n_draws)
    if r.size == 0 or np.any(r < 0) or np.any(r > L):
        raise InputError(f"ranks must lie in 0..{L}")
    b = int(min(n_bins, L + 1))
    edges = np.linspace(0.0, L + 1.0, b + 1)
    counts = np.histogram(r + 0.5, bins=edges)[0]
    # expected: ranks are uniform on the integers 0..L
    per = np.histogram(np.arange(L + 1) + 0.5, bins=edges)[0] / (L + 1.0)
    expected = r.size * per
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    p_chi2 = float(stats.chi2.sf(chi2, b - 1))
    u = (r + np.random.default_rng(seed).uniform(size=r.size)) / (L + 1.0)
    ks = stats.kstest(u, "uniform")
    return {"chi2": chi2, "dof": b - 1, "p_chi2": p_chi2, "ks_stat": float(ks.statistic), "p_ks": float(ks.pvalue),
            "counts": counts.tolist(), "expected": expected.tolist(), "n_bins": b, "n_draws": L}


def interval_coverage(inside, nominal: float) -> dict:
    """Empirical coverage of one interval level with binomial error bars.

    ``inside``: booleans (truth inside its interval). Returns ``fraction`` f, ``n``, ``nominal`` p,
    ``sigma_nominal`` = sqrt(p (1 - p) / n) (binomial standard error under calibration, used for the
    test), ``sigma_empirical`` = sqrt(f (1 - f) / n), ``z`` = (f - p) / sigma_nominal and
    ``within_2sigma`` (|z| <= 2).
    """
    a = np.asarray(inside, bool)
    n = int(a.size)
    if n == 0:
        raise InputError("no mocks to compute a coverage from")
    fr = float(a.mean())
    p = float(nominal)
    sn = math.sqrt(p * (1 - p) / n)
    return {"fraction": fr, "n": n, "nominal": p, "sigma_nominal": sn, "sigma_empirical": math.sqrt(fr * (1 - fr) / n),
            "z": (fr - p) / sn, "within_2sigma": bool(abs(fr - p) <= 2 * sn)}


# ============================================================================================
# helpers shared by the studies
# ============================================================================================
def median_mu(emulators, log_mhi, weights=None) -> np.ndarray:
    """Median of the emulated lens-model mixture p(mu | M_HI) at ``log_mhi`` [log10 Msun] (bisection on its CDF)."""
    emus = _as_list(emulators)
    w = _weights(weights, len(emus))
    x = np.atleast_1d(np.asarray(log_mhi, float))
    if len(emus) == 1:
        return 10.0 ** np.asarray(emus[0].quantiles(jnp.asarray(x), jnp.asarray([0.5])), float)[:, 0]
    lo = np.full(x.shape, -1.0)
    hi = np.full(x.shape, 4.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        cdf = sum(wk * np.asarray(e.cdf(jnp.asarray(mid), jnp.asarray(x)), float) for wk, e in zip(w, emus))
        lo = np.where(cdf < 0.5, mid, lo)
        hi = np.where(cdf >= 0.5, mid, hi)
    return 10.0 ** (0.5 * (lo + hi))


def default_sigma_jyhz(emulators, prior, snr_ref: float = 5.0, weights=None, z_source=None,
                       cosmology: Cosmology | None = None) -> float:
    """The SBC's fixed noise [Jy Hz]: S_HI of the prior-median mass at the median emulated mu, divided by ``snr_ref``."""
    emus = _as_list(emulators)
    prior = _parse_prior(prior)
    cosmo = cosmology or default_cosmology()
    z = float(z_source if z_source is not None else emus[0].z_source)
    x = float(prior.median())
    mu = float(median_mu(emus, x, weights)[0])
    return float(cosmo.hi_flux_jyhz(x, mu, z)) / float(snr_ref)


def _reconstruct(engine: str, emus, flux, sigma, prior, weights, key, n_rank_draws, cosmo, z, nuts_kwargs,
                 quad_kwargs):
    """Median, 68/95 % intervals, CDF at a point (via draws or grid), and L rank draws for each mock."""
    if engine == "quadrature":
        post = quadrature_posteriors(emus, flux, sigma, prior, weights=weights, z_source=z, cosmology=cosmo,
                                     **(quad_kwargs or {}))
        q = post.quantile([0.5, 0.16, 0.84, 0.025, 0.975])
        draws = post.sample(key, n_rank_draws)
        return {"q": q, "rank_draws": draws, "post": post, "n_divergent": None}
    if engine == "nuts":
        out = nuts_posteriors(emus, flux, sigma, prior, weights=weights, seed=int(jax.random.randint(
            key, (), 0, 2 ** 30)), **(nuts_kwargs or {}))
        d = out["draws"]
        q = np.percentile(d, [50, 16, 84, 2.5, 97.5], axis=1).T
        # L rank draws: evenly thinned (SBC wants nearly independent draws)
        idx = np.unique(np.linspace(0, d.shape[1] - 1, min(n_rank_draws, d.shape[1])).round().astype(int))
        return {"q": q, "rank_draws": d[:, idx], "all_draws": d, "n_divergent": out["n_divergent"],
                "wall_nuts_s": out["wall_s"]}
    raise InputError(f"engine must be 'quadrature' or 'nuts', got {engine!r}")


# ============================================================================================
# simulation-based calibration
# ============================================================================================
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
    w = _weights(weights, len(emus))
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
    from . import plots as _plots  # noqa: F401  (headless backend)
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


# ============================================================================================
# bias experiment
# ============================================================================================
@dataclass
class BiasResult:
    """Outcome of :func:`bias_experiment` for one (source, lens model): masses log10 Msun, fluxes Jy Hz.

    ``medians`` (n,) posterior medians; ``inside68``/``inside95`` (n,) whether the truth lies inside each
    central interval; summary fields: ``mean_recovered`` (mean of the medians), ``spread68`` (16/84 %
    of the medians), ``sd_recovered``, ``bias`` = mean_recovered - truth [dex], ``coverage`` (dicts of
    :func:`interval_coverage`).
    """

    name: str
    engine: str
    log_mhi_true: float
    mu_true: float
    mu_mode: str
    flux_true: float
    sigma_jyhz: float
    medians: np.ndarray
    inside68: np.ndarray
    inside95: np.ndarray
    coverage: dict
    timings: dict = field(default_factory=dict)

    @property
    def mean_recovered(self) -> float:
        """Mean recovered log10 M_HI (mean of the posterior medians) [log10 Msun]."""
        return float(np.mean(self.medians))

    @property
    def bias(self) -> float:
        """Mean recovered minus true log10 M_HI [dex]."""
        return self.mean_recovered - self.log_mhi_true

    @property
    def spread68(self) -> tuple[float, float]:
        """16 and 84 % percentiles of the recovered medians [log10 Msun]."""
        a, b = np.percentile(self.medians, [16, 84])
        return float(a), float(b)

    def row(self) -> dict:
        """One table row (JSON-ready)."""
        a, b = self.spread68
        return {"source_lens": self.name, "engine": self.engine, "n": int(self.medians.size),
                "log_mhi_true": self.log_mhi_true, "mu_true": self.mu_true, "mu_mode": self.mu_mode,
                "flux_true_jyhz": self.flux_true, "sigma_jyhz": self.sigma_jyhz,
                "mean_recovered": self.mean_recovered, "sd_recovered": float(np.std(self.medians)),
                "spread68_lo": a, "spread68_hi": b, "bias_dex": self.bias,
                "sem_dex": float(np.std(self.medians) / math.sqrt(self.medians.size)),
                "frac68": self.coverage["68"]["fraction"], "frac68_err": self.coverage["68"]["sigma_empirical"],
                "frac95": self.coverage["95"]["fraction"], "frac95_err": self.coverage["95"]["sigma_empirical"],
                "timings": self.timings}


def bias_experiment(forward, emulators, log_mhi_true: float, prior, n: int = 1000, *, snr: float = 5.0,
                    mu_mode: str = "median", n_mu: int = 200, weights=None, engine: str = "quadrature",
                    seed: int = 0, name: str | None = None, nuts_kwargs=None, quad_kwargs=None) -> BiasResult:
    """METHOD.md bias experiment: fix log10 M_HI (hence mu_HI and S_HI), draw S0 ~ Normal(S_HI, S_HI / snr)
    ``n`` times, reconstruct each, and report the mean recovered log10 M_HI (posterior medians) with its
    68 % spread and the fraction of truths inside the 68/95 % intervals.

    mu_HI (``mu_mode``): ``"median"`` = median of ``n_mu`` fresh ray-traced disks at the true mass (the
    typical galaxy of that mass), or ``"fresh"`` = one fresh ray-traced disk (one particular galaxy: the
    recovered mass then shifts by log10(mu_true / typical mu)). ``forward``/``emulators``/``weights``: as
    in :func:`run_sbc` (the first forward model is used for mu). sigma_S = S_HI / snr [Jy Hz].
    """
    t0 = time.perf_counter()
    emus = _as_list(emulators)
    fwd = _as_list(forward)
    prior = _parse_prior(prior)
    w = _weights(weights, len(emus))
    x0 = float(log_mhi_true)
    k_mu, k_noise, k_post = jax.random.split(fresh_key(seed, 1), 3)
    if mu_mode == "median":
        mu0 = float(np.median(fwd[0].draw(k_mu, np.full(int(n_mu), x0))["mu"]))
    elif mu_mode == "fresh":
        mu0 = float(fwd[0].draw(k_mu, np.array([x0]))["mu"][0])
    else:
        raise InputError(f"mu_mode must be 'median' or 'fresh', got {mu_mode!r}")
    s_true = float(fwd[0].flux_jyhz(x0, mu0))
    sig = s_true / float(snr)
    s_obs = s_true + sig * np.asarray(jax.random.normal(k_noise, (int(n),)), float)
    t1 = time.perf_counter()
    rec = _reconstruct(engine, emus, s_obs, sig, prior, w, k_post, 9, fwd[0].cosmo, fwd[0].z_source, nuts_kwargs,
                       quad_kwargs)
    q = rec["q"]
    in68 = (x0 >= q[:, 1]) & (x0 <= q[:, 2])
    in95 = (x0 >= q[:, 3]) & (x0 <= q[:, 4])
    cov = {"68": interval_coverage(in68, 0.68), "95": interval_coverage(in95, 0.95)}
    tm = {"draws_s": t1 - t0, "reconstruct_s": time.perf_counter() - t1}
    return BiasResult(name or fwd[0].name, engine, x0, mu0, mu_mode, s_true, sig, q[:, 0], in68, in95, cov, tm)


def bias_table(results: Sequence[BiasResult]) -> str:
    """Markdown table, one row per (source, lens model): truth, mu, S_HI, mean recovered +- 68 % spread, bias,
    fractions of truths inside the 68/95 % intervals (binomial errors)."""
    head = ("| source / lens model | log M_HI true | mu_HI | S_HI [Jy Hz] | mean recovered (16-84 %) | bias [dex] "
            "| in 68 % | in 95 % | n | engine |")
    lines = [head, "|" + "---|" * 10]
    for r in results:
        d = r.row()
        lines.append(f"| {d['source_lens']} | {d['log_mhi_true']:.2f} | {d['mu_true']:.2f} ({d['mu_mode']}) | "
                     f"{d['flux_true_jyhz']:.4g} | {d['mean_recovered']:.3f} ({d['spread68_lo']:.3f}-"
                     f"{d['spread68_hi']:.3f}) | {d['bias_dex']:+.3f} +- {d['sem_dex']:.3f} | "
                     f"{d['frac68']:.3f} +- {d['frac68_err']:.3f} | {d['frac95']:.3f} +- {d['frac95_err']:.3f} | "
                     f"{d['n']} | {d['engine']} |")
    return "\n".join(lines)


# ============================================================================================
# relative uncertainty versus flux
# ============================================================================================
def relative_uncertainty_curves(emulators, prior, log_mhi=None, *, snr: float = 5.0, noiseless_snr: float = 1e4,
                                weights=None, z_source: float | None = None, cosmology: Cosmology | None = None,
                                quad_kwargs=None) -> dict:
    """Delta M_HI / <M_HI> at 68 and 95 % versus S_HI, without and with noise (METHOD.md "Validation experiments").

    For each true log10 M_HI on ``log_mhi`` (default 25 points inside the prior support, 0.25 dex from its
    edges) the expected flux is S_HI = mu_med M_HI / (49.7 D_L^2) with mu_med the median emulated mu
    (:func:`median_mu`). Its posterior (quadrature engine, S0 = S_HI) is computed (a) "lensing only" with
    sigma_S = S_HI / ``noiseless_snr`` (the width is then that of p(mu | M_HI)) and (b) with noise,
    sigma_S = S_HI / ``snr``. Delta_68 = (M_84 - M_16) / <M>, Delta_95 = (M_97.5 - M_2.5) / <M>, with linear
    masses and <M> the posterior mean. Returns arrays ``log_mhi``, ``mu``, ``flux_jyhz``, ``d68_lensing``,
    ``d95_lensing``, ``d68_noise``, ``d95_noise`` and the settings.
    """
    emus = _as_list(emulators)
    prior = _parse_prior(prior)
    w = _weights(weights, len(emus))
    cosmo = cosmology or default_cosmology()
    z = float(z_source if z_source is not None else emus[0].z_source)
    if log_mhi is None:
        lo, hi = _prior_support(prior)
        log_mhi = np.linspace(lo + 0.25, hi - 0.25, 25)
    x = np.asarray(log_mhi, float)
    mu = median_mu(emus, x, w)
    s = np.asarray(cosmo.hi_flux_jyhz(x, mu, z), float)
    out = {"log_mhi": x, "mu": mu, "flux_jyhz": s, "snr": float(snr), "noiseless_snr": float(noiseless_snr)}
    for tag, r in (("lensing", noiseless_snr), ("noise", snr)):
        post = quadrature_posteriors(emus, s, s / float(r), prior, weights=w, z_source=z, cosmology=cosmo,
                                     **(quad_kwargs or {}))
        q = 10.0 ** post.quantile([0.16, 0.84, 0.025, 0.975])
        mm = post.mean_mass()
        out[f"d68_{tag}"] = (q[:, 1] - q[:, 0]) / mm
        out[f"d95_{tag}"] = (q[:, 3] - q[:, 2]) / mm
    return out


def plot_relative_uncertainty(curves: dict, path=None, title: str = ""):
    """Figure of :func:`relative_uncertainty_curves`: Delta M_HI / <M_HI> (68 %: solid, 95 %: dashed) versus S_HI
    [Jy Hz], lensing only and with noise. Saved to ``path`` when given."""
    from . import plots as _plots  # noqa: F401
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    s = curves["flux_jyhz"]
    ax.plot(s, curves["d68_lensing"], color="tab:blue", label="lensing only, 68 %")
    ax.plot(s, curves["d95_lensing"], color="tab:blue", ls="--", label="lensing only, 95 %")
    ax.plot(s, curves["d68_noise"], color="tab:red", label=f"with noise (S/N = {curves['snr']:g}), 68 %")
    ax.plot(s, curves["d95_noise"], color="tab:red", ls="--", label=f"with noise (S/N = {curves['snr']:g}), 95 %")
    ax.set_xscale("log")
    ax.set_xlabel(r"$S_{\rm HI}$ [Jy Hz]")
    ax.set_ylabel(r"$\Delta M_{\rm HI} / \langle M_{\rm HI} \rangle$")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), dpi=110)
    return fig


# ============================================================================================
# simulate + fit: the emulator a study needs
# ============================================================================================
def prepare_emulator(source, lens_spec: str, *, n: int = 3000, prior: str = "uniform:8,11", seed: int = 0,
                     holdout: float = 0.2, z_lens: float | None = None, out_dir=None, config: SimulationConfig | None = None,
                     emulator_config=None, progress: Callable | None = None) -> dict:
    """Simulate ``n`` draws of ``source`` behind ``lens_spec`` (uniform log M_HI prior), fit the emulator on the
    first 1 - ``holdout`` of them and validate it on the rest (PIT + quantiles).

    ``out_dir``: write the chunk files there (resumable, :func:`hilens_infer.simulate.simulate_to_dir`);
    otherwise simulate in memory. Returns ``ensemble`` (xarray Dataset), ``emulator``, ``validation``
    (EmulatorValidation), ``config`` and ``timings`` [s].
    """
    from .emulator import fit_emulator, validate_emulator
    from .simulate import open_ensemble, simulate, simulate_to_dir

    say = progress or (lambda m: None)
    cfg = config or SimulationConfig(n=int(n), prior=prior, chunk=min(int(n), 1000), seed=int(seed))
    t0 = time.perf_counter()
    if out_dir is not None:
        res = simulate_to_dir(source, lens_spec, cfg, out_dir, z_lens=z_lens, resume=True)
        ds = open_ensemble(res.paths)
    else:
        ds = simulate(source, lens_spec, cfg, z_lens=z_lens)
    t_sim = time.perf_counter() - t0
    say(f"simulated {ds.sizes['draw']} draws in {t_sim:.1f} s")
    n_all = ds.sizes["draw"]
    n_tr = int(round(n_all * (1 - float(holdout))))
    if not 0 < n_tr < n_all:
        raise InputError(f"holdout {holdout} leaves no training or no held-out draws of {n_all}")
    t0 = time.perf_counter()
    emu = fit_emulator(ds.isel(draw=slice(0, n_tr)), emulator_config)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    val = validate_emulator(emu, ds.isel(draw=slice(n_tr, n_all)))
    t_val = time.perf_counter() - t0
    say(f"emulator fitted in {t_fit:.1f} s, validated in {t_val:.1f} s: max |dq| = {val.max_abs_diff:.4f} dex, "
        f"min KS p = {np.nanmin(val.ks_pvalue):.3f}")
    return {"ensemble": ds, "emulator": emu, "validation": val, "config": cfg, "n_train": n_tr,
            "timings": {"simulate_s": t_sim, "fit_s": t_fit, "validate_s": t_val}}


def to_jsonable(obj):
    """Recursively convert NumPy scalars/arrays in ``obj`` to plain Python (for json.dump)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj
