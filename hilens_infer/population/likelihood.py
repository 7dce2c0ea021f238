"""Per-source marginal likelihood tables for the population model (:func:`likelihood_tables`).

For source j, x = log10 M_HI, y = log10 mu, e = log10 S_HI and c_j = log10(49.7 D_L^2):

    L_j(x) = ∫ p(S0_j | 10^(x + y - c_j)) p_j(y | x) dy,   p_j(y | x) = sum_k w_jk p_jk(y | x)

(METHOD.md "Inference", the lens-model index k marginalised in closed form as in :mod:`hilens_infer.infer`),
tabulated once on a fixed x grid by the trapezoid rule of :mod:`hilens_infer.infer.quadrature` (its e grid
and jitted kernel, reused), so that the hierarchical NUTS only interpolates log L_j(x) (linearly, with the edge
slopes beyond the grid). The likelihood of a detection is Normal(S0 | S_HI, sigma_S); of an upper limit
P(S0 < S_lim | S_HI) = Phi((S_lim - S_HI) / sigma_S) (the one-sided, censored likelihood of infer.hi_mass_model).
Outside an emulator's fitted mass range p(y | x) is held at its edge value (the emulator's own rule).
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jax.scipy.special import logsumexp

from ..cosmology import Cosmology, default_cosmology
from ..emulator import mixture_log_prob, mixture_on_grid
from ..errors import InputError
from ..infer.quadrature import flux_grid, quadrature_kernel
from ..validate import mixture_weights

#: default log10 M_HI grid [log10 Msun] of the tables: spacing 0.02 dex. The marginal model's node sum is exact to
#: < 6e-5 for Gaussians wider than 0.014 dex (tau_j >= |beta| err(log M*) ~ 0.05 in practice), and L_j of an
#: S/N-5 detection is ~0.1-0.2 dex wide (the mu spread and the flux error), so linear interpolation (the
#: non-centred model) errs by ~dx^2/(8 w^2) <= 5e-3 in log L; 0.01 dex (701 nodes) doubles the cost for no
#: measurable change in the benchmark's posteriors
LOG_MHI_GRID = (6.0, 13.0, 351)


@dataclass
class LikelihoodTables:
    """log L_j(x) on one x grid for every source, and what drawing log mu given x needs.

    ``x_grid`` (n_x,) [log10 Msun]; ``log_l`` (N, n_x) [log, up to a per-source constant]; ``log_c`` (N,)
    [log10 Mpc^2]; per source the e grid ``e_grid`` (N, n_e) [dex] with ``log_lw`` (N, n_e) (log likelihood x
    trapezoid weight) and the lens-model mixture on the x grid, ``mix`` = (log w, mean, sd), each (N, n_x, K);
    ``log_l_offset`` (N,): the constant dropped from ``log_l``, so that ``log_l + log_l_offset[:, None]`` is
    log p(S0_j | x) itself (a density in 1/(Jy Hz) for a detection, the Gaussian's 1/(sigma sqrt(2 pi))
    included; a probability for an upper limit); None for tables built without it (then 0 is assumed).
    """

    x_grid: np.ndarray
    log_l: np.ndarray
    log_c: np.ndarray
    e_grid: np.ndarray
    log_lw: np.ndarray
    mix: tuple
    log_l_offset: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of sources."""
        return int(self.log_l.shape[0])


def likelihood_tables(emulators, weights, flux_jyhz, sigma_jyhz, upper_limit, z_source, *,
                      cosmology: Cosmology | None = None, grid=LOG_MHI_GRID, n_log: int = 384,
                      n_lin: int = 128) -> LikelihoodTables:
    """Tabulate log L_j(x) (module docstring) for N sources.

    ``emulators``: per source a list of Emulators (its lens models); ``weights``: per source None (equal) or the
    lens-model weights; ``flux_jyhz``, ``sigma_jyhz`` [Jy Hz], ``upper_limit`` (bool), ``z_source``: (N,).
    ``grid`` = (lo, hi, n) of log10 M_HI [log10 Msun]. Sources with the same emulators, weights and redshift share
    one kernel call. Cost ~ N n_x (n_log + n_lin) K.
    """
    f = np.asarray(flux_jyhz, float).reshape(-1)
    n = f.size
    sg = np.asarray(sigma_jyhz, float).reshape(-1)
    up = np.asarray(upper_limit, bool).reshape(-1)
    zs = np.asarray(z_source, float).reshape(-1)
    if not (len(emulators) == n == sg.size == up.size == zs.size and len(weights) == n):
        raise InputError(f"emulators, weights, flux_jyhz, sigma_jyhz, upper_limit and z_source need one entry per "
                         f"source; got {len(emulators)}, {len(weights)}, {n}, {sg.size}, {up.size}, {zs.size}")
    bad = ~(np.isfinite(f) & np.isfinite(sg) & (sg > 0) & np.isfinite(zs) & (zs > 0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"source {i}: flux_jyhz must be finite, sigma_jyhz finite and > 0 [Jy Hz] and z > 0; got "
                         f"{f[i]!r}, {sg[i]!r}, z = {zs[i]!r}")
    cosmo = cosmology or default_cosmology()
    lo, hi, n_x = float(grid[0]), float(grid[1]), int(grid[2])
    if not (hi > lo and n_x >= 16):
        raise InputError(f"grid must be (lo, hi, n) with hi > lo and n >= 16, got {grid}")
    xg = np.linspace(lo, hi, n_x)
    groups: dict = {}
    for j in range(n):
        w = mixture_weights(weights[j], len(emulators[j]))
        key = (tuple(id(e) for e in emulators[j]), tuple(np.round(w, 12)), float(zs[j]))
        groups.setdefault(key, []).append(j)
    k_max = 0
    per = {}
    for key, idx in groups.items():
        j0 = idx[0]
        lw, m, s = mixture_on_grid(list(emulators[j0]), mixture_weights(weights[j0], len(emulators[j0])), xg)
        k_max = max(k_max, lw.shape[-1])
        per[key] = (idx, lw, m, s)
    n_e = int(n_log) + int(n_lin)
    log_l = np.empty((n, n_x))
    e_grid = np.empty((n, n_e))
    log_lw = np.empty((n, n_e))
    mix = [np.full((n, n_x, k_max), -1e3), np.zeros((n, n_x, k_max)), np.ones((n, n_x, k_max))]
    log_c = np.empty(n)
    offset = np.empty(n)
    zero = jnp.zeros(n_x)
    for key, (idx, lw, m, s) in per.items():
        idx = np.asarray(idx)
        c = cosmo.log_flux_constant(key[2])
        live = lw > -25.0
        ymin = float(np.min(np.where(live, m - 8 * s, np.inf)))
        ymax = float(np.max(np.where(live, m + 8 * s, -np.inf)))
        eg, llw = flux_grid(f[idx], sg[idx], up[idx], lo + ymin - c, hi + ymax - c, int(n_log), int(n_lin))
        lp = np.asarray(quadrature_kernel(16)(jnp.asarray(xg), zero, jnp.asarray(lw), jnp.asarray(m), jnp.asarray(s), c,
                                         jnp.asarray(eg), jnp.asarray(llw)))
        if not np.all(np.isfinite(lp)):
            j = int(idx[np.flatnonzero(~np.all(np.isfinite(lp), axis=1))[0]])
            raise InputError(f"source {j}: flux {f[j]:g} +- {sg[j]:g} Jy Hz gives a non-finite likelihood on the "
                             f"log M_HI grid [{lo}, {hi}]")
        log_l[idx] = lp - lp.max(axis=1, keepdims=True)
        # flux_grid's Gaussian omits its normalisation: put it back so that log_l + offset = log p(S0 | x)
        offset[idx] = lp.max(axis=1) - np.where(up[idx], 0.0, np.log(sg[idx] * np.sqrt(2.0 * np.pi)))
        e_grid[idx], log_lw[idx], log_c[idx] = eg, llw, c
        kk = lw.shape[-1]
        mix[0][idx, :, :kk], mix[1][idx, :, :kk], mix[2][idx, :, :kk] = lw[None], m[None], s[None]
    return LikelihoodTables(xg, log_l, log_c, e_grid, log_lw, tuple(mix), offset)


def interp_log_l(x_grid_lo: float, dx: float, log_l, x):
    """log L_j(x_j) by linear interpolation on the uniform grid (edge slopes beyond it); ``log_l`` (N, n_x), x (N,)."""
    n_x = log_l.shape[-1]
    pos = (x - x_grid_lo) / dx
    i = jnp.clip(jnp.floor(jax.lax.stop_gradient(pos)), 0, n_x - 2).astype(jnp.int32)
    t = pos - i
    # i is clipped into the grid: gathers promised in bounds (the default "fill" mode adds masks to the gathers and
    # their gradients in every NUTS step)
    a = jnp.take_along_axis(log_l, i[:, None], axis=1, mode="promise_in_bounds")[:, 0]
    b = jnp.take_along_axis(log_l, i[:, None] + 1, axis=1, mode="promise_in_bounds")[:, 0]
    return a + t * (b - a)


@jax.jit
def _draw_log_mu(key, x_draws, x_lo, dx, lw, m, s, e_grid, log_lw, log_c):
    """One log10 mu per draw from p(y | x, S0) ∝ p(y = e + c - x | x) L(10^e) (Gumbel-max on the e grid).

    ``x_draws`` (N, D); mixture (N, n_x, K) taken at the nearest grid mass; e grid (N, n_e). Returns (N, D).
    """
    n_x = lw.shape[1]

    def one(args):
        k, x, lw_, m_, s_, eg, llw, c = args
        i = jnp.clip(jnp.round((x - x_lo) / dx), 0, n_x - 1).astype(jnp.int32)  # (D,)
        y = eg[None, :] + c - x[:, None]  # (D, n_e)
        lp = mixture_log_prob(lw_[i][:, None, :], m_[i][:, None, :], s_[i][:, None, :], y) + llw[None, :]
        pick = jax.random.categorical(k, lp, axis=-1)
        return jnp.take_along_axis(y, pick[:, None], axis=1)[:, 0]

    keys = jax.random.split(key, x_draws.shape[0])
    return jax.lax.map(one, (keys, x_draws, lw, m, s, e_grid, log_lw, log_c))


def draw_log_mu(key, tables: LikelihoodTables, log_mhi_draws) -> np.ndarray:
    """Posterior draws of log10 mu_HI given posterior draws of log10 M_HI, shape (N, D) -> (N, D)."""
    xg = tables.x_grid
    x = jnp.asarray(np.asarray(log_mhi_draws, float))
    out = _draw_log_mu(key, x, float(xg[0]), float(xg[1] - xg[0]), *(jnp.asarray(a) for a in tables.mix),
                       jnp.asarray(tables.e_grid), jnp.asarray(tables.log_lw), jnp.asarray(tables.log_c))
    return np.asarray(out)



def _node_log_weights(x_lo: float, dx: float, n_x: int, mean, sd):
    """log of the self-normalised Gaussian weights Normal(x_i | mean, sd) dx / sum_i (...) on the grid nodes,
    shape mean.shape + (n_x,). The trapezoid (here: node-sum) rule integrates a Gaussian of width sd sampled at
    spacing dx with relative error ~ 2 exp(-2 pi^2 sd^2 / dx^2) (Poisson summation; Trefethen & Weideman 2014,
    SIAM Rev. 56, 385, Sec. 5): 6e-5 at sd = 0.7 dx, 3e-9 at sd = dx. Self-normalised, it stays a weighted
    mean of nearby L_i for sd < dx and when the Gaussian reaches beyond the grid."""
    xg = x_lo + dx * jnp.arange(n_x)
    t = (xg - mean[..., None]) / sd[..., None]
    lw = -0.5 * t * t
    return lw - logsumexp(lw, axis=-1, keepdims=True)


def marginal_log_l(x_lo: float, dx: float, log_l, mean, sd):
    """log ∫ L_j(x) Normal(x | mean_j, sd_j) dx per source (``log_l`` (N, n_x), ``mean``, ``sd`` (N,) [dex]) by the
    self-normalised node sum of :func:`_node_log_weights` (its error bounds)."""
    return logsumexp(log_l + _node_log_weights(x_lo, dx, log_l.shape[-1], mean, sd), axis=-1)


@jax.jit
def _replicate_fluxes(key, mean, sd, x_lo, dx, lw, m, s, log_c, sigma):
    """Replicated measured fluxes of new sources like each observed one: per (source, draw) x ~ Normal(mean, sd)
    [log10 M_HI], log10 mu ~ p_j(y | x) (the lens-model mixture at the nearest grid mass), S_HI = 10^(x + y - c_j)
    (METHOD.md "Forward model") and S0 ~ Normal(S_HI, sigma_j) [Jy Hz]. ``mean``, ``sd`` (N, D); mixture
    (N, n_x, K); ``log_c``, ``sigma`` (N,). Returns (N, D)."""
    n_x = lw.shape[1]
    k1, k2, k3, k4 = jax.random.split(key, 4)
    x = mean + sd * jax.random.normal(k1, mean.shape)
    i = jnp.clip(jnp.round((x - x_lo) / dx), 0, n_x - 1).astype(jnp.int32)  # (N, D)
    pick = lambda a: jnp.take_along_axis(a, i[:, :, None], axis=1)  # noqa: E731  (N, D, K)
    lw_i, m_i, s_i = pick(lw), pick(m), pick(s)
    comp = jax.random.categorical(k2, lw_i, axis=-1)[..., None]  # (N, D, 1)
    y = (jnp.take_along_axis(m_i, comp, axis=-1)[..., 0]
         + jnp.take_along_axis(s_i, comp, axis=-1)[..., 0] * jax.random.normal(k3, mean.shape))
    s_hi = 10.0 ** (x + y - log_c[:, None])
    return s_hi + sigma[:, None] * jax.random.normal(k4, mean.shape)


def replicate_fluxes(key, tables: LikelihoodTables, mean, sd, sigma_jyhz) -> np.ndarray:
    """Posterior-predictive fluxes [Jy Hz] of a population fit: for each source j and posterior draw, a new
    source of the same catalogue mass, redshift, lens models and noise, drawn from the population relation
    (log M_HI ~ Normal(``mean``, ``sd``), both (N, D) [dex]), its lens-model mixture p_j(log mu | log M_HI) and
    Normal(S_HI, sigma_j). The replication matches :func:`marginal_log_l` (the likelihood given the population
    parameters). Returns (N, D)."""
    xg = tables.x_grid
    out = _replicate_fluxes(key, jnp.asarray(mean, float), jnp.asarray(sd, float), float(xg[0]),
                            float(xg[1] - xg[0]), *(jnp.asarray(a) for a in tables.mix), jnp.asarray(tables.log_c),
                            jnp.asarray(np.asarray(sigma_jyhz, float)))
    return np.asarray(out)


@jax.jit
def draw_log_mhi(key, x_lo, dx, log_l, mean, sd):
    """One log10 M_HI per (source, draw) from L_j(x) Normal(x | mean, sd) on the grid nodes (categorical over nodes,
    then uniform within +-dx/2 of the node); ``mean``, ``sd`` (N, D). Returns (N, D)."""
    n_x = log_l.shape[-1]

    def one(args):
        k, ll, m, s = args  # (n_x,), (D,), (D,)
        lw = ll[None, :] + _node_log_weights(x_lo, dx, n_x, m, s)
        k1, k2 = jax.random.split(k)
        i = jax.random.categorical(k1, lw, axis=-1)
        return x_lo + dx * (i + jax.random.uniform(k2, i.shape, minval=-0.5, maxval=0.5))

    keys = jax.random.split(key, log_l.shape[0])
    return jax.lax.map(one, (keys, log_l, mean, sd))
