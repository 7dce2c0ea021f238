"""The emulator's conditional Gaussian mixture in y = log10 mu, as pure JAX kernels: its components at given masses
(:func:`mixture_components`, on :class:`~hilens_infer.emulator.model.EmulatorArrays`), log density, CDF and
quantiles (:func:`mixture_log_prob`, :func:`mixture_cdf`, :func:`mixture_quantile`; :func:`mixture_log_prob_numpy`
the log density in NumPy, for eager callers), and a lens-model mixture of
emulators on a mass grid as one mixture (:func:`mixture_on_grid`). What infer, calibration, systematics and
population use of the emulator.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp, ndtr

from .basis import bspline_basis


def mixture_components(arr, log_mhi, knots: np.ndarray, degree: int = 3):
    """Mixture weights (log), means and widths of log10 mu at ``log_mhi`` [log10 Msun] of the emulator whose
    numbers are ``arr`` (:class:`~hilens_infer.emulator.model.EmulatorArrays`).

    Returns ``(log_w, mean_dex, sd_dex)``, each of shape ``broadcast(log_mhi, arr batch) + (K,)``:
    pi_k = softmax_k(sum_b B_b(x) c^logit_bk), m_k = y_loc + y_scale sum_b B_b(x) c^mean_bk,
    s_k = sd_floor + y_scale exp(sum_b B_b(x) c^logsd_bk) (module docstring; Bishop 1994 Eq. 23-26).
    """
    x = jnp.asarray(log_mhi, dtype=jnp.float64)
    # x (...,) -> t (...,); the arrays may carry leading batch axes that broadcast against x
    t = (x - arr.lo) / (arr.hi - arr.lo)
    basis = bspline_basis(t, knots, degree)  # (..., B)
    logit = jnp.einsum("...b,...bk->...k", basis, arr.logit)
    mean = jnp.einsum("...b,...bk->...k", basis, arr.mean)
    logsd = jnp.einsum("...b,...bk->...k", basis, arr.logsd)
    log_w = jax.nn.log_softmax(logit, axis=-1)
    y_loc = jnp.asarray(arr.y_loc)[..., None]
    y_scale = jnp.asarray(arr.y_scale)[..., None]
    mean_dex = y_loc + y_scale * mean
    sd_dex = jnp.asarray(arr.sd_floor)[..., None] + y_scale * jnp.exp(logsd)
    return log_w, mean_dex, sd_dex


_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def mixture_log_prob(log_w, mean, sd, y):
    """log sum_k pi_k Normal(y | m_k, s_k) [log 1/dex]; components along the last axis."""
    y = jnp.asarray(y)[..., None]
    zz = (y - mean) / sd
    return logsumexp(log_w - 0.5 * zz * zz - jnp.log(sd) - _LOG_SQRT_2PI, axis=-1)


def mixture_log_prob_numpy(log_w, mean, sd, y):
    """:func:`mixture_log_prob` in NumPy (the same formula), for eager callers, where each jnp operation would compile
    a kernel of its own per shape: log sum_k pi_k Normal(y | m_k, s_k) [log 1/dex]; components along the last axis."""
    from scipy.special import logsumexp as logsumexp_np

    zz = (np.asarray(y, dtype=float)[..., None] - mean) / sd
    return logsumexp_np(log_w - 0.5 * zz * zz - np.log(sd) - _LOG_SQRT_2PI, axis=-1)


def mixture_cdf(log_w, mean, sd, y):
    """sum_k pi_k Phi((y - m_k) / s_k); components along the last axis."""
    y = jnp.asarray(y)[..., None]
    return jnp.sum(jnp.exp(log_w) * ndtr((y - mean) / sd), axis=-1)


def mixture_quantile(log_w, mean, sd, z, n_iter: int = 20):
    """Quantile y of a 1-D Gaussian mixture at probability Phi(z) (``z`` a standard-normal deviate).

    Solves F(y) = Phi(z) by safeguarded Newton iterations on log F (Press et al. 2007, Numerical
    Recipes 3rd ed., Sec. 9.4 "rtsafe") inside the bracket [min_k(m_k + s_k z), max_k(m_k + s_k z)]
    (every component CDF is <= Phi(z) at the lower end and >= at the upper end). The upper half
    is solved through the survival function for tail accuracy. The iterations carry no gradient;
    one final Newton step does, which gives the implicit-function-theorem derivatives
    dy/dtheta = -(dF/dtheta) / p(y) and dy/dz = phi(z) / p(y). Components along the last axis.
    """
    z = jnp.asarray(z, dtype=jnp.float64)
    log_w, mean, sd = jnp.broadcast_arrays(log_w, mean, sd)
    w = jnp.exp(log_w)
    a = -jnp.abs(z)
    sgn = jnp.where(z > 0, 1.0, -1.0)
    target = ndtr(a)

    def h_and_dens(v, w_, mt, s_):
        u = (v[..., None] - mt) / s_
        hcdf = jnp.sum(w_ * ndtr(u), axis=-1)
        dens = jnp.sum(w_ * jnp.exp(-0.5 * u * u) / s_, axis=-1) / math.sqrt(2.0 * math.pi)
        return hcdf, dens

    w0, m0, s0 = jax.lax.stop_gradient((w, mean, sd))
    a0, sg0, t0 = jax.lax.stop_gradient((a, sgn, target))
    mt0 = -sg0[..., None] * m0
    qk = mt0 + s0 * a0[..., None]
    lo = jnp.min(qk, axis=-1)
    hi = jnp.max(qk, axis=-1)
    v = jnp.sum(w0 * qk, axis=-1)

    def body(_, state):
        v, lo, hi = state
        hcdf, dens = h_and_dens(v, w0, mt0, s0)
        f = hcdf - t0
        lo = jnp.where(f < 0, v, lo)
        hi = jnp.where(f >= 0, v, hi)
        # Newton on log H(v) = log Phi(a): converges fast also deep in the (log-concave) lower tail
        vn = v - (jnp.log(jnp.maximum(hcdf, 1e-300)) - jnp.log(t0)) * hcdf / jnp.maximum(dens, 1e-300)
        ok = (vn > lo) & (vn < hi) & jnp.isfinite(vn)
        return jnp.where(ok, vn, 0.5 * (lo + hi)), lo, hi

    v, lo, hi = jax.lax.fori_loop(0, n_iter, body, (v, lo, hi))
    v = jax.lax.stop_gradient(v)
    # final differentiable Newton step (implicit function theorem)
    mt = -sgn[..., None] * mean
    hcdf, dens = h_and_dens(v, w, mt, sd)
    step = (hcdf - target) / jnp.maximum(dens, 1e-300)
    width = jax.lax.stop_gradient(hi - lo) + 1e-12
    step = jnp.where(jnp.abs(step) <= width, step, 0.0 * step)
    v = v - step
    return -sgn * v



def mixture_on_grid(emulators, weights, xg):
    """Lens-model mixture sum_k w_k p_k(y | x) as one Gaussian mixture per grid mass: (n_x, sum K) arrays.

    ``emulators``: one per lens model; ``weights``: their weights w_k (a zero weight gives log-weights -1e3);
    ``xg``: log10 M_HI grid [log10 Msun] (n_x,). Returns (log weights, means [dex], widths [dex]) of y = log10 mu.
    """
    lws, ms, ss = [], [], []
    for w, e in zip(weights, emulators):
        lw, m, s = (np.asarray(a, float) for a in e.components(jnp.asarray(xg)))
        lws.append(lw + (math.log(w) if w > 0 else -1e3))
        ms.append(m)
        ss.append(s)
    return np.concatenate(lws, -1), np.concatenate(ms, -1), np.concatenate(ss, -1)
