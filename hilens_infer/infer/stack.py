"""Stacking inputs for the samplers: checked :class:`~.inputs.SourceInput` records into one :class:`Prepared`
(padded, stacked emulator arrays and priors as :class:`~.model.ModelData`), the flux tables of the "flux"
parametrisation (:func:`flux_tables`, its jitted kernel cached per configuration), the prior-dominated test of
``parametrisation="auto"``, and subset/group helpers.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp as logsumexp_np

from ..cosmology import Cosmology, default_cosmology
from ..emulator import Emulator, EmulatorArrays, compiled_components, mixture_components, mixture_log_prob
from ..errors import InputError
from ..jaxcache import stored_kernel
from .inputs import SourceInput, check_source
from .model import FluxTables, ModelData, log_prior


def _pad_emulator(e: Emulator, k: int) -> EmulatorArrays:
    # NumPy throughout the stacking: eager JAX ops would compile a kernel per operation and shape (~50 ms each)
    a = jax.tree_util.tree_map(np.asarray, e.arrays())
    pad = k - e.n_components
    if pad == 0:
        return a
    return a._replace(logit=np.pad(a.logit, ((0, 0), (0, pad)), constant_values=-40.0),
                      mean=np.pad(a.mean, ((0, 0), (0, pad))), logsd=np.pad(a.logsd, ((0, 0), (0, pad))))


@dataclass
class Prepared:
    """The checked, stacked sources of one call (:func:`prepare`): ``data`` (:class:`~.model.ModelData`), source
    ``names``, ``lens_models`` names per source, ``z_source``, luminosity distances ``d_l`` [Mpc], lens-model
    ``weights`` (S, J), ``priors``, the emulators' spline ``knots`` [log10 Msun] and ``degree``, ``prior_kind``
    and the ``emulators`` themselves."""

    data: ModelData
    names: list
    lens_models: list
    z_source: np.ndarray
    d_l: np.ndarray
    weights: np.ndarray
    priors: list
    knots: np.ndarray
    degree: int
    prior_kind: str
    emulators: list


def prepare(sources: Sequence[SourceInput], cosmology: Cosmology | None) -> Prepared:
    """Check every source (:func:`~.inputs.check_source`) and stack them into one :class:`Prepared`: emulators
    padded to a common number of components, fluxes and sigmas [Jy Hz], c = log10(49.7 D_L^2) per source
    (:meth:`~hilens_infer.cosmology.Cosmology.log_flux_constant`, default cosmology Planck 2015) and the prior
    arrays [log10 Msun]. All sources need the same prior kind, number of lens models and spline knots."""
    if isinstance(sources, SourceInput):
        sources = [sources]
    sources = list(sources)
    if not sources:
        raise InputError("no source given")
    checked = [check_source(s, i) for i, s in enumerate(sources)]
    kinds = {s.prior.kind for s in sources}
    if len(kinds) > 1:
        raise InputError(f"all sources of one call need the same prior kind, got {sorted(kinds)}")
    prior_kind = kinds.pop()
    n_mod = {len(list(s.emulators)) for s in sources}
    if len(n_mod) > 1:
        raise InputError(f"all sources of one call need the same number of lens models, got {sorted(n_mod)}")
    emus_all = [list(s.emulators) for s in sources]
    e0 = emus_all[0][0]
    for emus in emus_all:
        for e in emus:
            if e.degree != e0.degree or len(e.knots) != len(e0.knots) or not np.allclose(e.knots, e0.knots):
                raise InputError("all emulators of one call need the same spline knots and degree "
                                 f"(refit with the same n_knots); got {len(e.knots)} vs {len(e0.knots)} knots")
    k_max = max(e.n_components for emus in emus_all for e in emus)
    stacked = [jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[_pad_emulator(e, k_max) for e in emus])
               for emus in emus_all]
    emu_arr = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *stacked)
    cosmo = cosmology or default_cosmology()
    zs = np.array([c[1] for c in checked])
    dl = np.asarray(cosmo.luminosity_distance_mpc(zs), dtype=float).reshape(-1)
    log_c = cosmo.log_flux_constant(zs)
    w = np.stack([c[2] for c in checked])
    n_src = len(sources)
    if prior_kind == "loguniform":
        lo = np.array([s.prior.lo for s in sources])
        hi = np.array([s.prior.hi for s in sources])
        plw = pm = psd = np.zeros((n_src, 1))
    else:
        comps = [s.prior.components() for s in sources]
        q = max(len(c[0]) for c in comps)
        plw = np.full((n_src, q), -1e3)
        pm = np.zeros((n_src, q))
        psd = np.ones((n_src, q))
        for i, (a, b, c) in enumerate(comps):
            plw[i, :len(a)], pm[i, :len(a)], psd[i, :len(a)] = a, b, c
        plw = plw - logsumexp_np(plw, axis=1, keepdims=True)
        lo = hi = np.zeros(n_src)
    data = ModelData(emu=emu_arr, log_weights=np.log(np.clip(np.asarray(w, float), 1e-300, None)),
                     flux=np.asarray([float(s.flux_jyhz) for s in sources]),
                     sigma=np.asarray([float(s.sigma_jyhz) for s in sources]),
                     upper=np.asarray([bool(s.upper_limit) for s in sources]), log_c=np.asarray(log_c, float),
                     prior_lo=np.asarray(lo, float), prior_hi=np.asarray(hi, float), prior_logw=np.asarray(plw),
                     prior_mean=np.asarray(pm), prior_sd=np.asarray(psd))
    return Prepared(data, [c[0] for c in checked], [c[3] for c in checked], zs, dl, w,
                     [s.prior for s in sources], np.asarray(e0.knots), int(e0.degree), prior_kind, emus_all)


def subset(tree, idx):
    """The sources ``idx`` (leading axis) of every array of a pytree (:class:`~.model.ModelData`, FluxTables), as
    NumPy arrays: a copy of the values (an eager JAX gather would compile a kernel per array shape)."""
    idx = np.asarray(idx)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], tree)


@lru_cache(maxsize=8)
def _table_kernel(knots: tuple, degree: int, kind: str):
    """jit(lax.map over sources) of log[p(M = x) p(y | M)] on each source's (n_e, n_y) table points."""
    kn = np.asarray(knots)

    def one(args):
        dd, x, y = args  # one source
        dd1 = jax.tree_util.tree_map(lambda a: a[None], dd)
        xf = x.reshape(-1, 1)
        lw_, m_, s_ = mixture_components(dd1.emu, xf[:, :, None], kn, degree)  # (P, 1, J, K)
        lw_ = lw_ + dd1.log_weights[:, :, None]
        lp = mixture_log_prob(lw_.reshape(lw_.shape[0], 1, -1), m_.reshape(m_.shape[0], 1, -1),
                              s_.reshape(s_.shape[0], 1, -1), y.reshape(-1, 1))
        lp = lp + log_prior(dd1, kind, xf)
        return lp.reshape(x.shape)

    return jax.jit(lambda a: jax.lax.map(one, a))


def flux_range(prep: Prepared, n_sigma: float = 8.0):
    """Per source, the range of e = log10(S_HI / s_ref) [dex] where prior support, emulated magnifications and the
    likelihood overlap (:func:`flux_tables`): returns (c, s_ref, sup, ymin, ymax, ea, eb) with c = log10(s_ref) +
    log10(49.7 D_L^2), s_ref = max(S0, sigma_S) [Jy Hz], the priors' 1e-7 supports (S, 2) [log10 Msun] and the
    magnification range [ymin, ymax] [dex]. A flux that no mass in the prior support can produce (within
    ``n_sigma`` sigma_S) is an InputError naming the source."""
    d = prep.data
    flux = np.asarray(d.flux, dtype=float)
    sig = np.asarray(d.sigma, dtype=float)
    upper = np.asarray(d.upper)
    log_c = np.asarray(d.log_c)
    s_ref = np.where(flux > sig, flux, sig)
    c = np.log10(s_ref) + log_c
    sup = np.array([p.support(1e-7) for p in prep.priors])  # (S, 2)
    xg = np.linspace(0.0, 1.0, 33)[:, None] * (sup[:, 1] - sup[:, 0])[None] + sup[:, 0][None]  # (33, S)
    lw, m, s = (np.asarray(a) for a in compiled_components(d.emu, xg[:, :, None], prep.knots,
                                                          prep.degree))  # (33, S, J, K)
    live = (lw + np.asarray(d.log_weights)[None, :, :, None]) > -25
    ymin = np.where(live, m - 8 * s, np.inf).min(axis=(0, 2, 3))
    ymax = np.where(live, m + 8 * s, -np.inf).max(axis=(0, 2, 3))
    # e range allowed by the prior support and the emulated magnifications
    ea = sup[:, 0] + ymin - c
    eb = sup[:, 1] + ymax - c
    # ... cut to where the likelihood is not negligible: S_HI <= S0 + n_sigma sigma_S (and >= S0 - n_sigma
    # sigma_S for detections, below)
    s_hi = flux + n_sigma * sig
    s_lo = np.where(upper, -np.inf, flux - n_sigma * sig)
    with np.errstate(divide="ignore", invalid="ignore"):
        eb = np.minimum(eb, np.log10(np.maximum(s_hi, 1e-6 * sig) / s_ref))
        ea = np.where(s_lo > s_ref * 10.0 ** ea, np.log10(np.maximum(s_lo, 1e-300) / s_ref), ea)
    if np.any(~(eb > ea + 1e-6)):
        i = int(np.flatnonzero(~(eb > ea + 1e-6))[0])
        raise InputError(f"source {prep.names[i]}: the flux {flux[i]:g} +- {sig[i]:g} Jy Hz "
                         f"{'(upper limit) ' if upper[i] else ''}cannot be produced by any M_HI in the prior support "
                         f"[{sup[i, 0]:.2f}, {sup[i, 1]:.2f}] with the emulated magnifications "
                         f"(log10 mu in [{ymin[i]:.2f}, {ymax[i]:.2f}])")
    return c, s_ref, sup, ymin, ymax, ea, eb


def flux_tables(prep: Prepared, n_e: int = 48, n_y: int = 256, n_sigma: float = 8.0) -> FluxTables:
    """Build :class:`FluxTables` for every source (e range: where prior support and likelihood overlap).

    The e range is the part of [prior support + plausible log mu] that lies within ``n_sigma`` of
    the measured flux (detections) or below the limit + ``n_sigma`` sigma_S (upper limits); its ``n_e``
    rows are uniform in e (the densities change on the 0.1-dex scale of the emulators' mass
    dependence, so ~0.05 dex spacing keeps the interpolated map close to the exact one).
    """
    d = prep.data
    c, s_ref, sup, ymin, ymax, ea, eb = flux_range(prep, n_sigma)
    pad = 1e-4 * (eb - ea)
    ea, eb = ea + pad, eb - pad
    e_grid = ea[:, None] + np.linspace(0.0, 1.0, int(n_e))[None] * (eb - ea)[:, None]  # (S, n_e)
    y_lo = np.maximum(ymin[:, None], c[:, None] + e_grid - sup[:, 1:2])
    y_hi = np.minimum(ymax[:, None], c[:, None] + e_grid - sup[:, 0:1])
    y_hi = np.maximum(y_hi, y_lo + 1e-9)
    frac = np.linspace(0.0, 1.0, int(n_y))
    yg = y_lo[..., None] + frac * (y_hi - y_lo)[..., None]  # (S, n_e, n_y)
    xs = c[:, None, None] + e_grid[..., None] - yg
    cfg = (tuple(float(v) for v in prep.knots), int(prep.degree), prep.prior_kind)
    targs = (d, jnp.asarray(xs), jnp.asarray(yg))
    kernel = stored_kernel("flux-table", _table_kernel(*cfg), targs, key={"config": repr(cfg)})
    lp = np.asarray(kernel(targs))
    lp = np.where(np.isfinite(lp), lp, -np.inf)
    mx = lp.max(axis=-1, keepdims=True)
    mx_ok = np.isfinite(mx)
    dens = np.exp(lp - np.where(mx_ok, mx, 0.0))
    dens = np.where(mx_ok, dens, 1.0) + 1e-12  # floor: dT/du stays finite where the density underflows
    h = 1.0 / (int(n_y) - 1)  # cell width in s
    cdf = np.concatenate([np.zeros(dens.shape[:2] + (1,)), np.cumsum(0.5 * (dens[..., 1:] + dens[..., :-1]), -1)],
                         -1) * h
    tot = cdf[..., -1:]
    span = y_hi - y_lo
    log_z = np.where(mx_ok[..., 0], mx[..., 0] + np.log(tot[..., 0] * span), -np.inf)
    return FluxTables(jnp.asarray(c), jnp.asarray(s_ref), jnp.asarray(s_ref * 10.0 ** e_grid[:, 0]),
                      jnp.asarray(s_ref * 10.0 ** e_grid[:, -1]), jnp.asarray(e_grid), jnp.asarray(y_lo), jnp.asarray(span),
                      jnp.asarray(dens / tot), jnp.asarray(cdf / tot), jnp.asarray(log_z))


def prior_dominated(prep: Prepared, tab: FluxTables, ratio: float = 0.6) -> np.ndarray:
    """True where the likelihood hardly constrains log S_HI (posterior sd > ``ratio`` x prior sd on the
    table's e grid): there the posterior is close to the prior, whose hard mass edges the mass
    parametrisation handles smoothly, while in flux coordinates they become steep walls."""
    d = prep.data
    eg = np.asarray(tab.e_grid)
    sflux = np.asarray(tab.s_ref)[:, None] * 10.0 ** eg
    f, sg = np.asarray(d.flux)[:, None], np.asarray(d.sigma)[:, None]
    from scipy.special import log_ndtr as _lndtr
    log_l = np.where(np.asarray(d.upper)[:, None], _lndtr((f - sflux) / sg), -0.5 * ((f - sflux) / sg) ** 2)

    def sd(lp):
        w = np.exp(lp - lp.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)
        m = (w * eg).sum(axis=1)
        return np.sqrt((w * (eg - m[:, None]) ** 2).sum(axis=1))

    log_z = np.asarray(tab.log_z)
    return sd(log_z + log_l) > ratio * sd(log_z)


def group_axis(tree, mode: str):
    """Add a leading group axis: (S, ...) -> (S, 1, ...) for independent sources, (1, S, ...) joint (NumPy arrays,
    as :func:`subset`)."""
    if mode == "independent":
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[:, None], tree)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[None], tree)
