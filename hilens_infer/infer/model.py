"""The NumPyro models and their parametrisations: :class:`ModelData` (a group of sources as arrays), the
generative "mass" model :func:`hi_mass_model`, and the "flux" reparametrisation :func:`hi_mass_model_flux` with
its conditional quantile tables :class:`FluxTables` and their inversion (see the package docstring for why).
Pure functions of arrays.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import log_ndtr, logsumexp

from ..emulator import EmulatorArrays, mixture_components, mixture_log_prob, mixture_quantile


class ModelData(NamedTuple):
    """Arrays of a group of sources (leading axis: source; lens models on the next).

    ``emu``: stacked :class:`EmulatorArrays` (S, J, ...); ``log_weights`` (S, J); ``flux``,
    ``sigma`` [Jy Hz] (S,); ``upper`` (S,) bool; ``log_c`` (S,) = log10(49.7 D_L^2 / Mpc^2);
    prior: ``prior_lo``/``prior_hi`` (S,) for log-uniform, ``prior_logw``/``prior_mean``/
    ``prior_sd`` (S, Q) for the M* mixture.
    """

    emu: EmulatorArrays
    log_weights: jnp.ndarray
    flux: jnp.ndarray
    sigma: jnp.ndarray
    upper: jnp.ndarray
    log_c: jnp.ndarray
    prior_lo: jnp.ndarray
    prior_hi: jnp.ndarray
    prior_logw: jnp.ndarray
    prior_mean: jnp.ndarray
    prior_sd: jnp.ndarray


def _weights_site(data: ModelData, infer_weights: bool, dirichlet_alpha: float):
    n_src, n_mod = data.log_weights.shape
    if infer_weights:
        w = numpyro.sample("model_weights", dist.Dirichlet(jnp.full((n_mod,), float(dirichlet_alpha))))
        return jnp.broadcast_to(jnp.log(jnp.clip(w, 1e-300)), (n_src, n_mod))
    return data.log_weights


def log_prior(data: ModelData, prior_kind: str, x):
    """log p(log10 M_HI) per source (log-uniform: METHOD.md "Inference"; M*: the quadrature mixture)."""
    if prior_kind == "loguniform":
        inside = (x >= data.prior_lo) & (x <= data.prior_hi)
        return jnp.where(inside, -jnp.log(data.prior_hi - data.prior_lo), -jnp.inf)
    return mixture_log_prob(data.prior_logw, data.prior_mean, data.prior_sd, x)


def _observe(data: ModelData, flux_model, predictive: bool, has_upper: bool = True):
    if predictive:
        numpyro.sample("flux_obs", dist.Normal(flux_model, data.sigma))
        return
    if not has_upper:  # static: no upper limit in this call
        numpyro.sample("flux_obs", dist.Normal(flux_model, data.sigma), obs=data.flux)
        return
    # S0 ~ Normal(S_HI, sigma_S) (METHOD.md "Inference"); masked for upper limits
    numpyro.sample("flux_obs", dist.Normal(flux_model, data.sigma).mask(~data.upper), obs=data.flux)
    # censored likelihood of a non-detection: P(S0 < S_lim | S_HI) = Phi((S_lim - S_HI) / sigma_S)
    numpyro.factor("flux_limit", jnp.where(data.upper, log_ndtr((data.flux - flux_model) / data.sigma), 0.0))


def hi_mass_model(data: ModelData, *, prior_kind: str, infer_weights: bool, knots, degree: int,
                  dirichlet_alpha: float = 1.0, predictive: bool = False, quantile_iter: int = 20,
                  has_upper: bool = True):
    """Generative NumPyro model of a group of sources (plate ``source``), "prior" parametrisation.

    Latents: ``log_mhi`` (log10 M_HI [Msun]; log-uniform or the M* mixture), ``z_mu`` (standard
    normal; log10 mu = Q(Phi(z_mu) | log_mhi), the quantile of the lens-model mixture
    p(mu | M) = sum_k w_k p_k(mu | M), METHOD.md "Inference"), and ``model_weights`` (Dirichlet,
    shared by the group) when ``infer_weights``. S_HI = mu M_HI / (49.7 D_L^2) (METHOD.md
    "Forward model"); S0 ~ Normal(S_HI, sigma_S), or for an upper limit the censored
    P(S0 < S_lim) = Phi((S_lim - S_HI)/sigma_S). ``predictive``: draw ``flux_obs`` instead.
    Deterministic: ``log_mu``, ``mu_hi``, ``flux_model`` [Jy Hz], ``model_resp`` (responsibility
    of each lens model given the latents). Best for prior-dominated posteriors (upper limits, low S/N).
    """
    n_src, n_mod = data.log_weights.shape
    log_wm = _weights_site(data, infer_weights, dirichlet_alpha)
    with numpyro.plate("source", n_src):
        if prior_kind == "loguniform":
            log_mhi = numpyro.sample("log_mhi", dist.Uniform(data.prior_lo, data.prior_hi))
        else:
            log_mhi = numpyro.sample("log_mhi", dist.MixtureSameFamily(
                dist.Categorical(logits=data.prior_logw), dist.Normal(data.prior_mean, data.prior_sd)))
        z = numpyro.sample("z_mu", dist.Normal(0.0, 1.0))
        lw, m, s = mixture_components(data.emu, log_mhi[:, None], knots, degree)  # (S, J, K)
        k = lw.shape[-1]
        lw_tot = (log_wm[:, :, None] + lw).reshape(n_src, n_mod * k)
        log_mu = mixture_quantile(lw_tot, m.reshape(n_src, n_mod * k), s.reshape(n_src, n_mod * k), z,
                                  n_iter=quantile_iter)
        numpyro.deterministic("log_mu", log_mu)
        numpyro.deterministic("mu_hi", 10.0 ** log_mu)
        # S_HI = mu M_HI / (49.7 D_L^2) (METHOD.md "Forward model"; Meyer et al. 2017 Eq. 50)
        flux_model = numpyro.deterministic("flux_model", 10.0 ** (log_mhi + log_mu - data.log_c))
        lp_j = mixture_log_prob(lw, m, s, log_mu[:, None])  # (S, J)
        numpyro.deterministic("model_resp", jax.nn.softmax(log_wm + lp_j, axis=-1))
        _observe(data, flux_model, predictive, has_upper)


class FluxTables(NamedTuple):
    """Conditional quantile tables for the flux parametrisation (:func:`hi_mass_model_flux`).

    For each source, along the lines log10 M_HI + log10 mu = ``c`` + e of constant lensed flux
    S_HI = ``s_ref`` 10^e: rows at ``e_grid`` (S, n_e) [dex]. Row r covers log10 mu in
    [``y_lo``, ``y_lo`` + ``y_span``] (S, n_e) [dex], mapped affinely onto s in [0, 1] (n_y nodes), where
    ``dens`` (S, n_e, n_y) is the piecewise-linear density in s of q_e(y) ∝ p(M = c + e - y) p(y | M)
    and ``cdf`` its CDF; ``log_z`` (S, n_e): log of the row normalisation (the prior density of
    log10 S_HI, up to a constant). ``c`` = log10(s_ref 49.7 D_L^2); ``s_ref`` [Jy Hz] > 0;
    ``s_floor``, ``s_ceil`` = s_ref 10^e_grid[0], s_ref 10^e_grid[-1] [Jy Hz]: outside them the posterior has
    no mass (prior support) or < e^-32 of it (likelihood beyond 8 sigma_S).
    """

    c: jnp.ndarray
    s_ref: jnp.ndarray
    s_floor: jnp.ndarray
    s_ceil: jnp.ndarray
    e_grid: jnp.ndarray
    y_lo: jnp.ndarray
    y_span: jnp.ndarray
    dens: jnp.ndarray
    cdf: jnp.ndarray
    log_z: jnp.ndarray


def take_row(a, i):
    """``a[s, i[s]]`` for each source s: row ``i`` of each source's table (``a`` (S, n, ...), ``i`` (S,) int,
    in bounds by the caller's clipping)."""
    return jax.vmap(lambda a_s, i_s: jax.lax.dynamic_index_in_dim(a_s, i_s, axis=0, keepdims=False))(a, i)


def take_node(a, i):
    """``a[s, i[s]]`` for each source s of a (S, n) array; ``i`` (S,) int, in bounds by the caller's clipping."""
    return jnp.take_along_axis(a, i[:, None], axis=1, mode="promise_in_bounds")[:, 0]


def _flux_quantile(u, e, tab: FluxTables):
    """T(u; e) and log dT/du (exact for this T) from the two rows bracketing e (uniform e grid).

    Between rows the support [y_lo, y_lo + y_span] is interpolated linearly in e (exact where a prior
    edge cuts it, since the edge moves linearly with e) and, on the unit interval s, the densities are
    mixed linearly, (1 - w) g_a(s) + w g_b(s): pointwise second-order accurate in the row spacing, also
    where mode weights change with e. The mixed CDF is the same mix of the row CDFs; its cell (the last
    node at or below u) is found by counting the row's nodes at or below u and inverted exactly within the cell
    (quadratic CDF, t = 2 r / (d_i + sqrt(d_i^2 + 2 a r)), the cancellation-free root, Press et al. 2007 Eq. 5.6.4).
    """
    n_src, n_e = tab.e_grid.shape
    n_y = tab.dens.shape[-1]
    e0 = tab.e_grid[:, 0]
    de = tab.e_grid[:, 1] - tab.e_grid[:, 0]
    pos = (e - e0) / de
    i = jnp.clip(jnp.floor(jax.lax.stop_gradient(pos)), 0, n_e - 2).astype(jnp.int32)
    w = jnp.clip(pos - i, 0.0, 1.0)
    # the two bracketing rows as whole slices, and single nodes of them by index: the indices are clipped
    # above, so the gathers are promised in bounds (jnp's default "fill" mode adds masks and selects to
    # every gather and to its gradient: most of the compiled NUTS program)
    rows = lambda a: (take_row(a, i), take_row(a, i + 1))  # noqa: E731
    cdf_a, cdf_b = rows(tab.cdf)
    dens_a, dens_b = rows(tab.dens)
    w0 = jax.lax.stop_gradient(w)
    # the cell of the mixed CDF holding u: the last node with (1 - w) F_a + w F_b <= u (a count over the row,
    # the same index a bisection finds on a monotone CDF, without its log2(n_y) unrolled gathers)
    cm = (1.0 - w0)[:, None] * cdf_a + w0[:, None] * cdf_b
    k = jnp.clip(jnp.sum(cm <= jax.lax.stop_gradient(u)[:, None], axis=1) - 1, 0, n_y - 2).astype(jnp.int32)
    blend = lambda ra, rb, j: (1.0 - w) * take_node(ra, j) + w * take_node(rb, j)  # noqa: E731
    c0 = blend(cdf_a, cdf_b, k)
    d0, d1 = blend(dens_a, dens_b, k), blend(dens_a, dens_b, k + 1)
    h = 1.0 / (n_y - 1)
    a = (d1 - d0) / h
    r = jnp.clip(u - c0, 0.0, None)
    t = 2.0 * r / (d0 + jnp.sqrt(jnp.clip(d0 * d0 + 2.0 * a * r, 0.0, None)))
    sv, gs = k * h + t, d0 + a * t
    y_lo = (1.0 - w) * take_node(tab.y_lo, i) + w * take_node(tab.y_lo, i + 1)
    span = (1.0 - w) * take_node(tab.y_span, i) + w * take_node(tab.y_span, i + 1)
    return y_lo + sv * span, jnp.log(span) - jnp.log(gs)


def hi_mass_model_flux(data: ModelData, tab: FluxTables, *, prior_kind: str, infer_weights: bool, knots,
                       degree: int, dirichlet_alpha: float = 1.0, has_upper: bool = True):
    """The posterior of :func:`hi_mass_model` in coordinates that follow the flux (default for NUTS).

    Latents: ``flux_latent`` v (flat), with S_HI = S_floor + (S_ceil - S_floor) sigmoid(v / kappa)
    [Jy Hz], kappa = (S_ceil - S_floor) / (4 sigma_S): dS/dv = sigma_S mid-range, so the Gaussian
    likelihood is quadratic in v, while the ends of the flux range the prior, emulators and
    likelihood allow are approached logarithmically instead of as cliffs; and
    e = log10(S_HI / s_ref), and ``z_mu`` (standard normal), with log10 mu = T(Phi(z); e) the quantile of q_e(y) ∝ p(M = c + e - y) p(y | M) along the line
    of constant flux (a Rosenblatt 1952 transform, Ann. Math. Stat. 23, 470) and log10 M_HI =
    c + e - log10 mu. The map (v, z) -> (log M, log mu) has Jacobian (de/dv) phi(z) dT/du, so
    the factor log p(M) + log p(log mu | M) + log dT/du + log de/dv makes the density exact (change of variables,
    e.g. Papamakarios et al. 2021, JMLR 22(57), Eq. 2) whatever the table resolution; with exact
    tables the posterior factorises into p(e | S0) Normal(z | 0, 1), which NUTS samples in a few
    steps even when p(log mu | M) is multimodal or the posterior presses on a prior edge.
    """
    n_src, n_mod = data.log_weights.shape
    log_wm = _weights_site(data, infer_weights, dirichlet_alpha)
    with numpyro.plate("source", n_src):
        v = numpyro.sample("flux_latent", dist.ImproperUniform(dist.constraints.real, (), ()))
        z = numpyro.sample("z_mu", dist.Normal(0.0, 1.0))
        # S_HI = S_floor + (S_ceil - S_floor) sigmoid(v / kappa), kappa = (S_ceil - S_floor) / (4 sigma_S):
        # slope dS/dv = sigma_S mid-range (the Gaussian likelihood is quadratic in v), log barriers at both ends
        span_s = tab.s_ceil - tab.s_floor
        kappa = span_s / (4.0 * data.sigma)
        uv = v / kappa
        flux_model = tab.s_floor + span_s * jax.nn.sigmoid(uv)
        e = jnp.log10(flux_model / tab.s_ref)
        # log de/dv = log[(span / kappa) sigmoid(u) sigmoid(-u) / (S_HI ln 10)]
        log_dedv = (jnp.log(span_s / kappa) - jax.nn.softplus(-uv) - jax.nn.softplus(uv) - jnp.log(flux_model)
                    - math.log(math.log(10.0)))
        log_mu, log_dtdu = _flux_quantile(jax.scipy.special.ndtr(z), e, tab)
        log_mhi = tab.c + e - log_mu
        numpyro.deterministic("log_mhi", log_mhi)
        numpyro.deterministic("log_mu", log_mu)
        numpyro.deterministic("mu_hi", 10.0 ** log_mu)
        # S_HI = mu M_HI / (49.7 D_L^2) = s_ref 10^e on these coordinates (METHOD.md "Forward model")
        numpyro.deterministic("flux_model", flux_model)
        lw, m, s = mixture_components(data.emu, log_mhi[:, None], knots, degree)
        lp_j = mixture_log_prob(lw, m, s, log_mu[:, None])  # (S, J)
        lp_mix = logsumexp(log_wm + lp_j, axis=-1)
        numpyro.factor("prior_and_jacobian", log_prior(data, prior_kind, log_mhi) + lp_mix + log_dtdu + log_dedv)
        numpyro.deterministic("model_resp", jax.nn.softmax(log_wm + lp_j, axis=-1))
        _observe(data, flux_model, False, has_upper)
