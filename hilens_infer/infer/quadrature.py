"""The quadrature engine: the emulator-based posterior of log10 M_HI (METHOD.md "Inference")

    p(x | S0) ∝ p(x) ∫ p(S0 | S_HI) p(y | x) dy,   x = log10 M_HI,  y = log10 mu,  S_HI = 10^(x + y - c),

c = log10(49.7 D_L^2), by direct numerical integration on a grid (:func:`quadrature_posteriors`, vectorised over
mocks with JAX): exact up to the grid, thousands of reconstructions per minute, and the reference that the NUTS
engine of :mod:`hilens_infer.calibration` is checked against (:func:`hilens_infer.calibration.compare_engines`).
Holds :class:`QuadraturePosteriors`, the jitted kernel (:func:`quadrature_kernel`) and the per-mock flux grid
(:func:`flux_grid`) that the population likelihood shares, and the prior helpers of the reconstructions
(:func:`reconstruction_prior`, :func:`prior_support`).
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from scipy.special import logsumexp as logsumexp_np
from scipy.special import softmax

from ..cosmology import Cosmology, default_cosmology
from ..emulator import Emulator, mixture_log_prob, mixture_log_prob_numpy, mixture_on_grid
from ..errors import EmulatorWarning, InputError
from ..validate import mixture_weights
from .model import take_node
from .priors import LogUniformPrior, MstarPrior, parse_prior


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


def reconstruction_prior(prior):
    """The prior on log10 M_HI of a reconstruction: a :class:`LogUniformPrior` or :class:`MstarPrior` as given, or
    parsed from a :func:`parse_prior` string; anything else is an :class:`InputError`."""
    if isinstance(prior, str):
        prior = parse_prior(prior)
    if not isinstance(prior, (LogUniformPrior, MstarPrior)):
        raise InputError(f"prior must be an infer.LogUniformPrior, MstarPrior or a parse_prior string, got "
                         f"{type(prior).__name__}")
    return prior


def prior_support(prior) -> tuple[float, float]:
    """(lo, hi) [log10 Msun] of the log10 M_HI grid of ``prior``: its support, for an M*-based prior the range
    holding all but 1e-6 of it."""
    lo, hi = prior.support(1e-6) if getattr(prior, "kind", "") == "mstar" else prior.support()
    return float(lo), float(hi)


@dataclass
class QuadraturePosteriors:
    """Posteriors of log10 M_HI of many mocks on one grid (:func:`quadrature_posteriors`).

    ``log_mhi`` (n_x,) [log10 Msun]; ``pdf`` (n, n_x) [1/dex], normalised by the trapezoid rule;
    ``cdf`` (n, n_x). Quantiles and draws invert the CDF by linear interpolation. ``log_evidence`` (n,): ln of
    the marginal likelihood p(S0) up to a constant that is the same for every lens model and weighting of the same
    mock (ratios of evidences are model probabilities).
    """

    log_mhi: np.ndarray
    pdf: np.ndarray
    cdf: np.ndarray
    log_evidence: np.ndarray | None = None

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
def quadrature_kernel(batch: int):
    """jit(lax.map over mocks, ``batch`` at a time) of log p(x) + log ∫ p(y = e + c - x | x) L(10^e) de on (n_x) x
    (n_e) points (x = log10 M_HI, y = log10 mu, e = log10 S_HI [dex], c = log10(49.7 D_L^2))."""

    def run(xg, log_px, lw, m, s, c, e_grid, log_lw):
        def one(args):
            e, llw = args  # (n_e,), (n_e,)
            y = e[None, :] + c - xg[:, None]  # (n_x, n_e): log mu on the line of constant flux 10^e
            lp = mixture_log_prob(lw[:, None, :], m[:, None, :], s[:, None, :], y)
            return log_px + logsumexp(lp + llw[None, :], axis=1)

        return jax.lax.map(one, (e_grid, log_lw), batch_size=batch)

    return jax.jit(run)


def flux_nodes(f, sg, up, e_lo: float, e_hi: float, n_log: int, n_lin: int):
    """Per-mock grid e = log10 S_HI [dex] and its trapezoid weights [dex], shapes (n, n_log + n_lin).

    ``n_log`` points uniform in e over [``e_lo``, min(S0 + 8 sigma_S, 10^``e_hi``)] merged with ``n_lin`` points
    uniform in S_HI over S0 +- 8 sigma_S (from 10^``e_lo`` for upper limits)."""
    s_top = f + 8.0 * sg
    top = np.where(s_top > 10.0 ** e_lo, np.log10(np.maximum(s_top, 1e-300)), e_hi)
    top = np.minimum(top, e_hi)
    ga = e_lo + np.linspace(0.0, 1.0, n_log)[None] * (top - e_lo)[:, None]
    lin_lo = np.where(up, 10.0 ** e_lo, np.maximum(f - 8.0 * sg, 10.0 ** e_lo))
    lin_hi = np.minimum(s_top, 10.0 ** e_hi)
    lin_hi = np.maximum(lin_hi, lin_lo * (1 + 1e-9))
    gb = np.log10(lin_lo[:, None] + np.linspace(0.0, 1.0, n_lin)[None] * (lin_hi - lin_lo)[:, None])
    eg = np.sort(np.concatenate([ga, gb], axis=1), axis=1)
    de = np.diff(eg, axis=1)
    wt = np.zeros_like(eg)
    wt[:, 1:] += 0.5 * de
    wt[:, :-1] += 0.5 * de
    return eg, wt


def flux_log_likelihood(eg, f, sg, up):
    """log L(S0 | S_HI = 10^eg) per mock and node, up to the Gaussian's normalisation: -(S0 - S_HI)^2 / (2 sigma_S^2),
    or log Phi((S_lim - S_HI) / sigma_S) for upper limits (the likelihood of infer.hi_mass_model). ``eg`` (n, n_e)
    [dex]; ``f``, ``sg`` [Jy Hz] and ``up`` (n,)."""
    from scipy.special import log_ndtr as _lndtr

    sflux = 10.0 ** eg
    return np.where(up[:, None], _lndtr((f[:, None] - sflux) / sg[:, None]),
                    -0.5 * ((f[:, None] - sflux) / sg[:, None]) ** 2)


def flux_grid(f, sg, up, e_lo: float, e_hi: float, n_log: int, n_lin: int):
    """Per-mock grid e = log10 S_HI [dex] and log(L(S0 | 10^e) x trapezoid weight) on it, shapes (n, n_log + n_lin):
    the nodes of :func:`flux_nodes` and the likelihood of :func:`flux_log_likelihood`."""
    eg, wt = flux_nodes(f, sg, up, e_lo, e_hi, n_log, n_lin)
    return eg, flux_log_likelihood(eg, f, sg, up) + np.log(np.maximum(wt, 1e-300))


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
    return _solve(emulators, flux_jyhz, sigma_jyhz, prior, weights, upper_limit, z_source, cosmology, n_x, n_log,
                  n_lin, batch, True)[0]


@dataclass
class _Grids:
    """What :func:`quadrature_draws` needs of :func:`_solve`'s integration: c = log10(49.7 D_L^2), the e grids
    (n, n_e) [dex] with their log-likelihoods, the lens-model weights and the emulators."""

    c: float
    eg: np.ndarray
    log_l: np.ndarray
    weights: np.ndarray
    emulators: list


def _solve(emulators, flux_jyhz, sigma_jyhz, prior, weights, upper_limit, z_source, cosmology, n_x, n_log, n_lin,
           batch, warn_range: bool):
    emus = _as_list(emulators)
    if not emus or not all(isinstance(e, Emulator) for e in emus):
        raise InputError("emulators must be one or more hilens_infer.emulator.Emulator")
    w = mixture_weights(weights, len(emus))
    prior = reconstruction_prior(prior)
    cosmo = cosmology or default_cosmology()
    z = float(z_source if z_source is not None else emus[0].z_source)
    if not (z > 0 and math.isfinite(z)):
        raise InputError(f"z_source must be > 0, got {z}")
    f = np.atleast_1d(np.asarray(flux_jyhz, float))
    sg = np.broadcast_to(np.asarray(sigma_jyhz, float), f.shape).copy()
    up = np.broadcast_to(np.asarray(upper_limit, bool), f.shape).copy()
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(sg)) and np.all(sg > 0)):
        raise InputError("flux_jyhz must be finite and sigma_jyhz finite and > 0 (Jy Hz)")
    lo, hi = prior_support(prior)
    for e in emus if warn_range else ():
        elo, ehi = e.mhi_range
        if lo < elo - 1e-6 or hi > ehi + 1e-6:
            warnings.warn(EmulatorWarning(
                f"prior support [{lo:.3f}, {hi:.3f}] reaches beyond emulator {e.lens_model!r}'s range "
                f"[{elo:g}, {ehi:g}]; p(mu | M_HI) is held at its edge value there"), stacklevel=3)
    xg = np.linspace(lo, hi, int(n_x))
    log_px = prior.log_prob_numpy(xg)
    log_px = np.where(np.isfinite(log_px), log_px, -1e300)
    lw, m, s = mixture_on_grid(emus, w, xg)
    live = lw > -25.0
    ymin = float(np.min(np.where(live, m - 8 * s, np.inf)))
    ymax = float(np.max(np.where(live, m + 8 * s, -np.inf)))
    c = cosmo.log_flux_constant(z)
    e_lo, e_hi = lo + ymin - c, hi + ymax - c
    eg, wt = flux_nodes(f, sg, up, e_lo, e_hi, int(n_log), int(n_lin))
    log_l = flux_log_likelihood(eg, f, sg, up)
    log_lw = log_l + np.log(np.maximum(wt, 1e-300))
    lp = np.asarray(quadrature_kernel(int(batch))(jnp.asarray(xg), jnp.asarray(log_px), jnp.asarray(lw), jnp.asarray(m),
                                             jnp.asarray(s), c, jnp.asarray(eg), jnp.asarray(log_lw)))
    mx = lp.max(axis=1, keepdims=True)
    if not np.all(np.isfinite(mx)):
        bad = int(np.argmax(~np.isfinite(mx[:, 0])))
        raise InputError(f"mock {bad}: flux {f[bad]:g} +- {sg[bad]:g} Jy Hz has zero likelihood over the prior "
                         f"support [{lo:.2f}, {hi:.2f}]")
    p = np.exp(lp - mx)
    norm = np.trapezoid(p, xg, axis=1)
    log_z = mx[:, 0] + np.log(norm)
    p /= norm[:, None]
    dx = np.diff(xg)
    cdf = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(0.5 * (p[:, 1:] + p[:, :-1]) * dx, axis=1)], axis=1)
    cdf /= cdf[:, -1:]
    return QuadraturePosteriors(xg, p, cdf, log_z), _Grids(c, eg, log_l, w, emus)


def quadrature_draws(emulators, flux_jyhz: float, sigma_jyhz: float, prior, rng: np.random.Generator, n_draws: int,
                     *, weights=None, upper_limit: bool = False, z_source: float | None = None,
                     cosmology: Cosmology | None = None, n_x: int = 512, n_log: int = 384, n_lin: int = 128,
                     n_prior: int = 0) -> dict:
    """Independent draws of (log10 M_HI, log10 mu) from the posterior of one source, by the quadrature.

    x = log10 M_HI by inverting the CDF of p(x | S0) (:func:`quadrature_posteriors`, same grids); then, at each drawn
    x, y = log10 mu from p(y | x, S0) ∝ p(y | x) L(S0 | 10^(x + y - c)) on the nodes y = e + c - x of the flux grid
    (so a narrow likelihood is resolved as in the integral): a cell chosen with probability its trapezoid mass, then
    the CDF of the density linear across the cell inverted exactly (t = 2 r / (g_i + sqrt(g_i^2 + 2 a r)), Press et
    al. 2007 Eq. 5.6.4). Exact up to the grids, the same order as the quadrature itself; no Markov chain, so no
    burn-in, autocorrelation or divergences. ``n_prior`` > 0 adds as many draws of the generative model (x from the
    prior, y from the lens-model mixture at x: a component drawn by its weight, then its Gaussian).

    ``rng``: NumPy generator. Returns ``log_mhi`` [log10 Msun], ``log_mu`` [dex] (n_draws,), ``model_resp``
    (n_draws, J), each lens model's responsibility softmax_j(log w_j + log p_j(y | x)), ``log_density`` (log p(x) +
    log p(y | x) + log L, unnormalised [log 1/dex^2]), ``log_flux_constant`` c, ``grid`` (the grid sizes, in words);
    with ``n_prior``, ``prior_log_mhi``, ``prior_log_mu`` and ``prior_model_resp`` likewise. Unlike
    :func:`quadrature_posteriors` it does not warn when the prior's 1e-6 tails reach beyond an emulator's mass range:
    the caller checks where the posterior lies.
    """
    qp, g = _solve(emulators, flux_jyhz, sigma_jyhz, prior, weights, upper_limit, z_source, cosmology, n_x, n_log,
                   n_lin, 16, False)
    if qp.n != 1:
        raise InputError("quadrature_draws is for one source: give one flux and one sigma")
    prior = reconstruction_prior(prior)
    nd, npr = int(n_draws), int(n_prior)
    c, idx = np.unique(qp.cdf[0], return_index=True)
    x = np.interp(rng.uniform(size=nd), c, qp.log_mhi[idx])
    x_all = np.concatenate([x, prior.sample_numpy(rng, npr)])
    # every lens model's mixture at every x in one call per emulator (one compiled shape), weights included
    lw, m, s = mixture_on_grid(g.emulators, g.weights, x_all)  # (nd + npr, sum K)
    owner = np.repeat(np.arange(len(g.emulators)), [e.n_components for e in g.emulators])
    y = _conditional_y(rng, x, lw[:nd], m[:nd], s[:nd], g.eg[0] + g.c, g.log_l[0])
    log_pj = _log_pj(lw[:nd], m[:nd], s[:nd], owner, y)  # (nd, J), weights included
    out = {"log_mhi": x, "log_mu": y, "model_resp": softmax(log_pj, axis=1), "log_flux_constant": float(g.c),
           "grid": f"log M_HI: {int(n_x)} nodes over the prior support; "
                   f"log S_HI: {int(n_log)} log + {int(n_lin)} linear"}
    f, sg, up = (np.atleast_1d(np.asarray(v, t)) for v, t in ((flux_jyhz, float), (sigma_jyhz, float),
                                                              (upper_limit, bool)))
    out["log_density"] = (prior.log_prob_numpy(x) + logsumexp_np(log_pj, axis=1)
                          + flux_log_likelihood((x + y - g.c)[None], f, sg, up)[0])
    if npr:
        sl = slice(nd, nd + npr)
        gumbel = -np.log(-np.log(rng.uniform(size=lw[sl].shape)))
        k = np.argmax(lw[sl] + gumbel, axis=1)  # component drawn by its weight (Gumbel-max)
        rows = np.arange(npr)
        yp = m[sl][rows, k] + s[sl][rows, k] * rng.standard_normal(npr)
        out.update(prior_log_mhi=x_all[sl], prior_log_mu=yp,
                   prior_model_resp=softmax(_log_pj(lw[sl], m[sl], s[sl], owner, yp), axis=1))
    return out


def _log_pj(lw, m, s, owner, y):
    """log(w_j p_j(y | x)) per draw and lens model j from the concatenated components (n, K) of all models
    (``owner``: the model of each component)."""
    return np.stack([mixture_log_prob_numpy(lw[:, owner == j], m[:, owner == j], s[:, owner == j], y)
                     for j in range(int(owner.max()) + 1)], axis=1)


_Y_CHUNK = 256  # draws per call of the compiled conditional sampler (one shape for any number of draws)


def _conditional_y(rng, x, lw, m, s, y_off, log_l):
    """One y per x from the density linear between the nodes y = y_off - x (see :func:`quadrature_draws`), in
    chunks of :data:`_Y_CHUNK` draws (the last padded)."""
    n = x.size
    out = np.empty(n)
    u = rng.uniform(size=n)
    for a in range(0, n, _Y_CHUNK):
        b = min(n, a + _Y_CHUNK)
        pad = lambda v: np.concatenate([v[a:b], np.repeat(v[b - 1:b], _Y_CHUNK - (b - a), axis=0)])  # noqa: E731
        y = _conditional_y_kernel(pad(x), pad(lw), pad(m), pad(s), y_off, log_l, pad(u))
        out[a:b] = np.asarray(y)[:b - a]
    return out


@jax.jit
def _conditional_y_kernel(x, lw, m, s, y_off, log_l, u):
    y = y_off[None, :] - x[:, None]  # (n, n_e), increasing along the row
    lg = mixture_log_prob(lw[:, None, :], m[:, None, :], s[:, None, :], y) + log_l[None, :]
    g = jnp.exp(lg - jnp.max(lg, axis=1, keepdims=True))
    h = jnp.diff(y, axis=1)
    mass = 0.5 * (g[:, 1:] + g[:, :-1]) * h
    cum = jnp.cumsum(mass, axis=1)
    ut = u * cum[:, -1]
    i = jnp.minimum(jnp.sum(cum < ut[:, None], axis=1), mass.shape[1] - 1)  # the cell holding ut
    g0, g1, h0, m0 = take_node(g, i), take_node(g, i + 1), take_node(h, i), take_node(mass, i)
    r = ut - (take_node(cum, i) - m0)
    slope = (g1 - g0) / h0
    t = 2.0 * r / (g0 + jnp.sqrt(jnp.maximum(g0 * g0 + 2.0 * slope * r, 0.0)))
    return take_node(y, i) + jnp.clip(t, 0.0, h0)
