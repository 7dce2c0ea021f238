"""The quadrature engine: the emulator-based posterior of log10 M_HI (METHOD.md "Inference")

    p(x | S0) ∝ p(x) ∫ p(S0 | S_HI) p(y | x) dy,   x = log10 M_HI,  y = log10 mu,  S_HI = 10^(x + y - c),

c = log10(49.7 D_L^2), by direct numerical integration on a grid (:func:`quadrature_posteriors`, vectorised over
mocks with JAX): exact up to the grid, thousands of reconstructions per minute, and the reference that the NUTS
engine (:mod:`.nuts`) is checked against (:func:`hilens_infer.calibration.compare_engines`). Holds
:class:`QuadraturePosteriors` and the jitted kernel. Imports cosmology, emulator, errors and calibration.util only.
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

from ..cosmology import Cosmology, default_cosmology
from ..emulator import Emulator, EmulatorWarning, mixture_log_prob
from ..errors import InputError
from ..validate import mixture_weights
from .util import _as_list, _parse_prior, _prior_support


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


def _flux_grid(f, sg, up, e_lo: float, e_hi: float, n_log: int, n_lin: int):
    """Per-mock grid e = log10 S_HI [dex] and log(L(S0 | 10^e) x trapezoid weight) on it, shapes (n, n_log + n_lin).

    ``n_log`` points uniform in e over [``e_lo``, min(S0 + 8 sigma_S, 10^``e_hi``)] merged with ``n_lin`` points
    uniform in S_HI over S0 +- 8 sigma_S (from 10^``e_lo`` for upper limits); L is Normal(S0 | S_HI, sigma_S),
    or Phi((S_lim - S_HI) / sigma_S) for upper limits (the likelihood of infer.hi_mass_model).
    """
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
    sflux = 10.0 ** eg
    from scipy.special import log_ndtr as _lndtr

    log_l = np.where(up[:, None], _lndtr((f[:, None] - sflux) / sg[:, None]),
                     -0.5 * ((f[:, None] - sflux) / sg[:, None]) ** 2)
    return eg, log_l + np.log(np.maximum(wt, 1e-300))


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
    w = mixture_weights(weights, len(emus))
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
    c = cosmo.log_flux_constant(z)
    e_lo, e_hi = lo + ymin - c, hi + ymax - c
    eg, log_lw = _flux_grid(f, sg, up, e_lo, e_hi, int(n_log), int(n_lin))
    lp = np.asarray(_quad_kernel(int(batch))(jnp.asarray(xg), jnp.asarray(log_px), jnp.asarray(lw), jnp.asarray(m),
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
    return QuadraturePosteriors(xg, p, cdf, log_z)
