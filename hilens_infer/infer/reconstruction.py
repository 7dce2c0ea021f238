"""From a measured (lensed) HI flux to the intrinsic HI mass: NumPyro model, NUTS, ArviZ output.

METHOD.md "Inference": p(M_HI | S0) ∝ p(M_HI) ∫ p(S0 | S_HI) p(S_HI | M_HI) dS_HI with
S_HI = mu_HI M_HI / (49.7 D_L^2) and mu_HI ~ p(mu | M_HI) from the per-source simulations,
here through emulators (:mod:`hilens_infer.emulator`), one per lens model, mixed with weights
w_k (equal by default, user-set, or inferred with a Dirichlet prior).

Why the sampler sees other coordinates than (log M_HI, log mu). The flux constrains only the
product mu M_HI, so the posterior is a narrow ridge along x + y = const (x = log10 M_HI,
y = log10 mu), and p(y | x) may be multimodal (several lens models, or a high-mu mode near a
caustic): sampling (x, y) directly leaves separated modes NUTS cannot cross. Two exact
reparametrisations are implemented (the discrete lens-model index is always marginalised in
closed form, and the posterior probability of each model is the mean responsibility):

* ``flux`` (:func:`hi_mass_model_flux`, the default for informative data): latents v, a smooth
  monotone coordinate of the lensed flux S_HI, and z ~ Normal(0, 1) with y = T(Phi(z); S_HI) the
  conditional quantile of p(y | x) p(x) along the line of constant flux (tabulated per source
  before sampling). The likelihood then depends on v alone and z is (nearly) independent standard
  normal: the ridge becomes an axis and multimodality in y disappears into the quantile map.
  A Jacobian factor keeps the posterior exact whatever the table resolution.
* ``mass`` (:func:`hi_mass_model`, the generative model; used when the data hardly constrain the
  flux, and for the prior predictive): latents x and z with y = Q(Phi(z) | x), the quantile of the
  lens-model mixture at x, solved by safeguarded Newton iterations with implicit-function gradients
  (:func:`hilens_infer.emulator.mixture_quantile`); the prior becomes p(x) Normal(z).

Sources are independent unless lens-model weights are inferred and shared: then one joint NUTS
runs over all sources (a numpyro plate); otherwise every source gets its own NUTS chains (own
step size and dense mass matrix), vectorised with ``jax.vmap`` and run block by block.

This module never ray traces; :func:`grid_posterior` is the direct numerical cross-check from
raw SimulationSet draws.
"""
from __future__ import annotations

import importlib.util
import json
import logging
import math
import warnings
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import log_ndtr, logsumexp

from . import __version__
from .cosmology import HI_MASS_CONST, Cosmology, default_cosmology
from .emulator import Emulator, EmulatorArrays, EmulatorWarning, mixture_components, mixture_log_prob, mixture_quantile
from .errors import InputError
from .validate import finite

log = logging.getLogger(__name__)

__all__ = [
    "ConvergenceWarning", "LogUniformPrior", "MstarPrior", "parse_prior", "SourceInput",
    "hi_mass_model", "hi_mass_model_flux", "ModelData", "FluxTables", "reconstruct", "reconstruct_many", "summarize", "save_posterior", "load_posterior",
    "check_convergence", "grid_posterior", "GridPosterior", "corner_plot",
]


class ConvergenceWarning(UserWarning):
    """NUTS did not converge well enough to trust the posterior (r_hat, ESS or divergences)."""


# ---------------------------------------------------------------------------------------------
# priors on log10 M_HI
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LogUniformPrior:
    """p(M_HI) ∝ 1/M_HI on [10^lo, 10^hi] Msun, i.e. uniform in log10 M_HI (METHOD.md "Inference").

    ``lo``, ``hi`` in log10 Msun.
    """

    lo: float
    hi: float
    kind: str = field(default="loguniform", init=False)

    def __post_init__(self):
        lo = finite("prior lo (log10 M_HI)", self.lo)
        hi = finite("prior hi (log10 M_HI)", self.hi)
        if not hi > lo:
            raise InputError(f"log-uniform prior needs lo < hi (log10 Msun), got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def log_prob(self, log_mhi):
        """log p(log10 M_HI) [log 1/dex]; -inf outside [lo, hi]."""
        x = jnp.asarray(log_mhi, dtype=jnp.float64)
        inside = (x >= self.lo) & (x <= self.hi)
        return jnp.where(inside, -math.log(self.hi - self.lo), -jnp.inf)

    def sample(self, key, n: int):
        """``n`` draws of log10 M_HI [log10 Msun]."""
        return jax.random.uniform(key, (int(n),), minval=self.lo, maxval=self.hi)

    def support(self, tail: float = 0.0) -> tuple[float, float]:
        """The range holding all the prior mass, (lo, hi) [log10 Msun]."""
        return (self.lo, self.hi)

    def median(self) -> float:
        """Prior median of log10 M_HI."""
        return 0.5 * (self.lo + self.hi)

    def describe(self) -> str:
        """The CLI spelling, ``loguniform:LO,HI``."""
        return f"loguniform:{self.lo:g},{self.hi:g}"


def _default_relation():
    try:
        from .hi.scaling import maddox_log_mhi  # lazy: written elsewhere in the package
    except ImportError as exc:
        raise InputError("MstarPrior: no relation given and hilens_infer.hi.scaling.maddox_log_mhi cannot be "
                         f"imported ({exc}); pass relation=callable(log_mstar) -> (mean, scatter)") from None
    return maddox_log_mhi


@dataclass(frozen=True)
class MstarPrior:
    """HI-mass prior from the catalogue stellar mass (METHOD.md "HI mass prior from the stellar mass").

    The intrinsic stellar mass is log10 M* = log10 M*_im - log10 mu_im with Gaussian errors on
    both, so log10 M* ~ Normal(log M*_im - log mu_im, sqrt(err_M*^2 + err_mu^2)); then
    log10 M_HI | M* ~ Normal(mean(M*), scatter(M*)) from ``relation(log_mstar) -> (mean, scatter)``
    [log10 Msun, dex] (default: Maddox et al. 2015 via ``hilens_infer.hi.scaling.maddox_log_mhi``).
    The M* integral is done by Gauss-Hermite quadrature with ``n_quad`` nodes (Abramowitz &
    Stegun 1972, Eq. 25.4.46), so the prior is an exact Gaussian mixture in log10 M_HI and the
    relation need not be JAX-traceable. Inputs in log10 Msun (masses) and dex (errors).
    """

    log_mstar_im: float
    err_log_mstar_im: float
    log_mu_im: float
    err_log_mu_im: float
    relation: Callable | None = None
    n_quad: int = 40
    kind: str = field(default="mstar", init=False)

    def __post_init__(self):
        finite("log_mstar_im (log10 Msun)", self.log_mstar_im)
        finite("log_mu_im", self.log_mu_im)
        for name in ("err_log_mstar_im", "err_log_mu_im"):
            v = finite(f"{name} (dex)", getattr(self, name))
            if v < 0:
                raise InputError(f"{name} must be >= 0 dex, got {v}")
        if int(self.n_quad) < 1:
            raise InputError(f"n_quad must be >= 1, got {self.n_quad}")
        lw, m, s = self._compute_components()
        object.__setattr__(self, "_comps", (lw, m, s))

    @property
    def log_mstar_mean(self) -> float:
        """Mean intrinsic log10 M* = log10 M*_im - log10 mu_im [log10 Msun] (METHOD.md)."""
        return float(self.log_mstar_im) - float(self.log_mu_im)

    @property
    def log_mstar_sd(self) -> float:
        """Error of the intrinsic log10 M* [dex]: the two errors in quadrature."""
        return float(math.hypot(float(self.err_log_mstar_im), float(self.err_log_mu_im)))

    def _compute_components(self):
        rel = self.relation or _default_relation()
        t, wq = np.polynomial.hermite.hermgauss(int(self.n_quad))
        wq = wq / math.sqrt(math.pi)
        keep = wq > 1e-14
        t, wq = t[keep], wq[keep]
        sd = self.log_mstar_sd
        if sd == 0:
            t, wq = np.zeros(1), np.ones(1)
        xs = self.log_mstar_mean + math.sqrt(2.0) * sd * t
        try:
            mean, scat = rel(xs)
            mean = np.broadcast_to(np.asarray(mean, dtype=float), xs.shape)
            scat = np.broadcast_to(np.asarray(scat, dtype=float), xs.shape)
        except Exception:  # noqa: BLE001 - scalar-only relations
            pairs = [rel(float(v)) for v in xs]
            mean = np.asarray([float(p[0]) for p in pairs])
            scat = np.asarray([float(p[1]) for p in pairs])
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(scat)) and np.all(scat > 0)):
            raise InputError(f"MstarPrior: relation returned a non-finite mean or a scatter <= 0 for log M* in "
                             f"[{xs.min():.2f}, {xs.max():.2f}]")
        return np.log(wq), mean.astype(float), scat.astype(float)

    def components(self):
        """(log weights, means [log10 Msun], widths [dex]) of the Gaussian mixture in log10 M_HI."""
        return self._comps

    def log_prob(self, log_mhi):
        """log p(log10 M_HI) [log 1/dex] (the quadrature mixture)."""
        lw, m, s = (jnp.asarray(a) for a in self._comps)
        return mixture_log_prob(lw, m, s, jnp.asarray(log_mhi, dtype=jnp.float64))

    def sample(self, key, n: int):
        """``n`` draws of log10 M_HI [log10 Msun] from the mixture."""
        lw, m, s = (jnp.asarray(a) for a in self._comps)
        k1, k2 = jax.random.split(key)
        c = jax.random.categorical(k1, lw, shape=(int(n),))
        return m[c] + s[c] * jax.random.normal(k2, (int(n),))

    def _cdf(self, x):
        from scipy.special import ndtr
        lw, m, s = self._comps
        return float(np.sum(np.exp(lw) * ndtr((x - m) / s)))

    def quantile(self, q: float) -> float:
        """Prior quantile of log10 M_HI [log10 Msun] (bisection)."""
        lw, m, s = self._comps
        lo, hi = float(np.min(m - 12 * s)), float(np.max(m + 12 * s))
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if self._cdf(mid) < q:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def support(self, tail: float = 1e-3) -> tuple[float, float]:
        """The central range holding 1 - 2 ``tail`` of the prior mass [log10 Msun]."""
        return (self.quantile(tail), self.quantile(1 - tail))

    def median(self) -> float:
        """Prior median of log10 M_HI."""
        return self.quantile(0.5)

    def describe(self) -> str:
        """The CLI spelling, ``mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR``."""
        return (f"mstar:{self.log_mstar_im:g},{self.err_log_mstar_im:g},{self.log_mu_im:g},"
                f"{self.err_log_mu_im:g}")


def parse_prior(spec: str, relation: Callable | None = None):
    """Parse ``mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR`` or ``loguniform:LO,HI`` into a prior object."""
    if not isinstance(spec, str) or ":" not in spec:
        raise InputError(f"prior must be 'mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR' or 'loguniform:LO,HI', got {spec!r}")
    kind, _, rest = spec.partition(":")
    try:
        vals = [float(v) for v in rest.split(",")]
    except ValueError:
        raise InputError(f"prior {spec!r}: the values after ':' must be comma-separated numbers") from None
    kind = kind.strip().lower()
    if kind in ("loguniform", "log-uniform", "log_uniform"):
        if len(vals) != 2:
            raise InputError(f"prior {spec!r}: loguniform needs 2 numbers LO,HI (log10 Msun)")
        return LogUniformPrior(*vals)
    if kind == "mstar":
        if len(vals) != 4:
            raise InputError(f"prior {spec!r}: mstar needs 4 numbers LOGMSTAR_IM,ERR,LOGMU_IM,ERR")
        return MstarPrior(*vals, relation=relation)
    raise InputError(f"prior kind {kind!r} unknown (use 'mstar' or 'loguniform')")


# ---------------------------------------------------------------------------------------------
# inputs and their checks
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SourceInput:
    """One source's observation and models for :func:`reconstruct_many`.

    ``flux_jyhz``: measured lensed flux S0 [Jy Hz], or the flux limit when ``upper_limit``
    (the observation is then S0 < flux_jyhz); ``sigma_jyhz``: Gaussian noise sigma_S [Jy Hz];
    ``emulators``: one :class:`~hilens_infer.emulator.Emulator` per lens model, all of this
    source; ``weights``: lens-model weights (default equal; ignored when weights are inferred);
    ``z_source``: checked against the emulators' (taken from them when None).
    """

    emulators: Sequence[Emulator]
    flux_jyhz: float
    sigma_jyhz: float
    prior: object
    upper_limit: bool = False
    weights: Sequence[float] | None = None
    name: str | None = None
    z_source: float | None = None


def _check_weights(weights, n_models: int) -> np.ndarray:
    if weights is None:
        return np.full(n_models, 1.0 / n_models)
    w = np.asarray(weights, dtype=float).ravel()
    if w.size != n_models:
        raise InputError(f"weights: {w.size} value(s) given for {n_models} lens model(s)")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"weights must be finite and >= 0, got {w.tolist()}")
    if abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must sum to 1, got sum {w.sum():.8g} ({w.tolist()})")
    return w


def _check_source(src: SourceInput, index: int):
    """Validate one source; returns (name, z_source, weights, lens-model names)."""
    where = f"source {index}" + (f" ({src.name})" if src.name else "")
    emus = list(src.emulators) if not isinstance(src.emulators, Emulator) else [src.emulators]
    if not emus:
        raise InputError(f"{where}: no emulator given")
    for e in emus:
        if not isinstance(e, Emulator):
            raise InputError(f"{where}: emulators must be hilens_infer.emulator.Emulator, got {type(e).__name__}")
    names = {e.source for e in emus}
    if len(names) > 1:
        raise InputError(f"{where}: emulators of different sources mixed in one call: {sorted(names)}")
    zs = np.array([e.z_source for e in emus])
    if np.all(np.isfinite(zs)) and np.ptp(zs) > 1e-6:
        raise InputError(f"{where}: emulators disagree on z_source: {zs.tolist()}")
    z = src.z_source if src.z_source is not None else float(zs[0])
    z = finite(f"{where}: z_source", z)
    if z <= 0:
        raise InputError(f"{where}: z_source must be > 0, got {z}")
    if src.z_source is not None and np.isfinite(zs[0]) and abs(z - zs[0]) > 1e-6:
        raise InputError(f"{where}: z_source={z} differs from the emulators' z_source={zs[0]}")
    finite(f"{where}: flux_jyhz (Jy Hz)", src.flux_jyhz)
    sig = finite(f"{where}: sigma_jyhz (Jy Hz)", src.sigma_jyhz)
    if sig <= 0:
        raise InputError(f"{where}: sigma_jyhz must be > 0 Jy Hz, got {sig}")
    if not isinstance(src.prior, (LogUniformPrior, MstarPrior)):
        raise InputError(f"{where}: prior must be LogUniformPrior or MstarPrior (see parse_prior), "
                         f"got {type(src.prior).__name__}")
    w = _check_weights(src.weights, len(emus))
    name = src.name if src.name is not None else (emus[0].source or f"source{index}")
    if src.name is not None and emus[0].source and src.name != emus[0].source:
        raise InputError(f"{where}: name {src.name!r} differs from the emulators' source {emus[0].source!r}")
    # prior range vs emulator range
    plo, phi = src.prior.support()
    for e in emus:
        elo, ehi = e.mhi_range
        below, above = elo - plo, phi - ehi
        if below > 1e-6 or above > 1e-6:
            parts = []
            if below > 1e-6:
                parts.append(f"{below:.3f} dex below")
            if above > 1e-6:
                parts.append(f"{above:.3f} dex above")
            msg = (f"{where}: the prior {src.prior.describe()} reaches {' and '.join(parts)} the range "
                   f"[{elo:g}, {ehi:g}] over which emulator {e.lens_model!r} was fitted; p(mu | M_HI) is held at "
                   "its edge value there")
            warnings.warn(EmulatorWarning(msg), stacklevel=3)
            log.warning(msg)
    lm = []
    for e in emus:
        nm = e.lens_model or "model"
        while nm in lm:
            nm = nm + "'"
        lm.append(nm)
    return name, z, w, lm


# ---------------------------------------------------------------------------------------------
# the NumPyro models
# ---------------------------------------------------------------------------------------------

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


def _log_prior(data: ModelData, prior_kind: str, x):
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


def _flux_quantile(u, e, tab: FluxTables):
    """T(u; e) and log dT/du (exact for this T) from the two rows bracketing e (uniform e grid).

    Between rows the support [y_lo, y_lo + y_span] is interpolated linearly in e (exact where a prior
    edge cuts it, since the edge moves linearly with e) and, on the unit interval s, the densities are
    mixed linearly, (1 - w) g_a(s) + w g_b(s): pointwise second-order accurate in the row spacing, also
    where mode weights change with e. The mixed CDF is the same mix of the row CDFs; its cell is found
    by bisection on the node index and inverted exactly within the cell (quadratic CDF,
    t = 2 r / (d_i + sqrt(d_i^2 + 2 a r)), the cancellation-free root, Press et al. 2007 Eq. 5.6.4).
    """
    n_src, n_e = tab.e_grid.shape
    n_y = tab.dens.shape[-1]
    e0 = tab.e_grid[:, 0]
    de = tab.e_grid[:, 1] - tab.e_grid[:, 0]
    pos = (e - e0) / de
    i = jnp.clip(jnp.floor(jax.lax.stop_gradient(pos)), 0, n_e - 2).astype(jnp.int32)
    w = jnp.clip(pos - i, 0.0, 1.0)
    cdf = tab.cdf.reshape(n_src, n_e * n_y)
    dens = tab.dens.reshape(n_src, n_e * n_y)
    ba, bb = i * n_y, (i + 1) * n_y
    take = lambda a, j: jnp.take_along_axis(a, j[:, None], axis=1)[:, 0]  # noqa: E731
    blend = lambda a, k: (1.0 - w) * take(a, ba + k) + w * take(a, bb + k)  # noqa: E731
    u0 = jax.lax.stop_gradient(u)
    w0 = jax.lax.stop_gradient(w)
    lo = jnp.zeros_like(i)
    hi = jnp.full_like(i, n_y - 1)
    for _ in range(int(math.ceil(math.log2(n_y - 1)))):
        mid = (lo + hi) // 2
        cm = (1.0 - w0) * take(cdf, ba + mid) + w0 * take(cdf, bb + mid)
        below = cm <= u0
        lo = jnp.where(below, mid, lo)
        hi = jnp.where(below, hi, mid)
    k = jnp.clip(lo, 0, n_y - 2)
    c0 = blend(cdf, k)
    d0, d1 = blend(dens, k), blend(dens, k + 1)
    h = 1.0 / (n_y - 1)
    a = (d1 - d0) / h
    r = jnp.clip(u - c0, 0.0, None)
    t = 2.0 * r / (d0 + jnp.sqrt(jnp.clip(d0 * d0 + 2.0 * a * r, 0.0, None)))
    sv, gs = k * h + t, d0 + a * t
    col = lambda a_, j: jnp.take_along_axis(a_, j[:, None], axis=1)[:, 0]  # noqa: E731
    y_lo = (1.0 - w) * col(tab.y_lo, i) + w * col(tab.y_lo, i + 1)
    span = (1.0 - w) * col(tab.y_span, i) + w * col(tab.y_span, i + 1)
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
        numpyro.factor("prior_and_jacobian", _log_prior(data, prior_kind, log_mhi) + lp_mix + log_dtdu + log_dedv)
        numpyro.deterministic("model_resp", jax.nn.softmax(log_wm + lp_j, axis=-1))
        _observe(data, flux_model, False, has_upper)


# ---------------------------------------------------------------------------------------------
# stacking inputs
# ---------------------------------------------------------------------------------------------

def _pad_emulator(e: Emulator, k: int) -> EmulatorArrays:
    a = e.arrays()
    pad = k - e.n_components
    if pad == 0:
        return a
    return a._replace(logit=jnp.pad(a.logit, ((0, 0), (0, pad)), constant_values=-40.0),
                      mean=jnp.pad(a.mean, ((0, 0), (0, pad))), logsd=jnp.pad(a.logsd, ((0, 0), (0, pad))))


@dataclass
class _Prepared:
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


def _prepare(sources: Sequence[SourceInput], cosmology: Cosmology | None) -> _Prepared:
    if isinstance(sources, SourceInput):
        sources = [sources]
    sources = list(sources)
    if not sources:
        raise InputError("no source given")
    checked = [_check_source(s, i) for i, s in enumerate(sources)]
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
    stacked = [jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[_pad_emulator(e, k_max) for e in emus])
               for emus in emus_all]
    emu_arr = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *stacked)
    cosmo = cosmology or default_cosmology()
    zs = np.array([c[1] for c in checked])
    dl = np.asarray(cosmo.luminosity_distance_mpc(zs), dtype=float).reshape(-1)
    log_c = np.log10(HI_MASS_CONST * dl**2)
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
        plw = plw - np.asarray(logsumexp(jnp.asarray(plw), axis=1, keepdims=True))
        lo = hi = np.zeros(n_src)
    data = ModelData(emu=emu_arr, log_weights=jnp.log(jnp.clip(jnp.asarray(w), 1e-300)),
                     flux=jnp.asarray([float(s.flux_jyhz) for s in sources]),
                     sigma=jnp.asarray([float(s.sigma_jyhz) for s in sources]),
                     upper=jnp.asarray([bool(s.upper_limit) for s in sources]), log_c=jnp.asarray(log_c),
                     prior_lo=jnp.asarray(lo), prior_hi=jnp.asarray(hi), prior_logw=jnp.asarray(plw),
                     prior_mean=jnp.asarray(pm), prior_sd=jnp.asarray(psd))
    return _Prepared(data, [c[0] for c in checked], [c[3] for c in checked], zs, dl, w,
                     [s.prior for s in sources], np.asarray(e0.knots), int(e0.degree), prior_kind, emus_all)


def _subset(tree, idx):
    idx = np.asarray(idx)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[idx], tree)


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
        lp = lp + _log_prior(dd1, kind, xf)
        return lp.reshape(x.shape)

    return jax.jit(lambda a: jax.lax.map(one, a))


def _flux_tables(prep: _Prepared, n_e: int = 48, n_y: int = 256, n_sigma: float = 8.0) -> FluxTables:
    """Build :class:`FluxTables` for every source (e range: where prior support and likelihood overlap).

    The e range is the part of [prior support + plausible log mu] that lies within ``n_sigma`` of
    the measured flux (detections) or below the limit + ``n_sigma`` sigma_S (upper limits); its ``n_e``
    rows are uniform in e (the densities change on the 0.1-dex scale of the emulators' mass
    dependence, so ~0.05 dex spacing keeps the interpolated map close to the exact one).
    """
    d = prep.data
    flux = np.asarray(d.flux, dtype=float)
    sig = np.asarray(d.sigma, dtype=float)
    upper = np.asarray(d.upper)
    log_c = np.asarray(d.log_c)
    s_ref = np.where(flux > sig, flux, sig)
    c = np.log10(s_ref) + log_c
    sup = np.array([p.support(1e-7) for p in prep.priors])  # (S, 2)
    xg = np.linspace(0.0, 1.0, 33)[:, None] * (sup[:, 1] - sup[:, 0])[None] + sup[:, 0][None]  # (33, S)
    lw, m, s = (np.asarray(a) for a in mixture_components(d.emu, jnp.asarray(xg)[:, :, None], prep.knots,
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
    pad = 1e-4 * (eb - ea)
    ea, eb = ea + pad, eb - pad
    e_grid = ea[:, None] + np.linspace(0.0, 1.0, int(n_e))[None] * (eb - ea)[:, None]  # (S, n_e)
    y_lo = np.maximum(ymin[:, None], c[:, None] + e_grid - sup[:, 1:2])
    y_hi = np.minimum(ymax[:, None], c[:, None] + e_grid - sup[:, 0:1])
    y_hi = np.maximum(y_hi, y_lo + 1e-9)
    frac = np.linspace(0.0, 1.0, int(n_y))
    yg = y_lo[..., None] + frac * (y_hi - y_lo)[..., None]  # (S, n_e, n_y)
    xs = c[:, None, None] + e_grid[..., None] - yg
    kernel = _table_kernel(tuple(float(v) for v in prep.knots), int(prep.degree), prep.prior_kind)
    lp = np.asarray(kernel((d, jnp.asarray(xs), jnp.asarray(yg))))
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


def _prior_dominated(prep: _Prepared, tab: FluxTables, ratio: float = 0.6) -> np.ndarray:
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


def _group(tree, mode: str):
    """Add a leading group axis: (S, ...) -> (S, 1, ...) for independent sources, (1, S, ...) joint."""
    if mode == "independent":
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[:, None], tree)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)


# ---------------------------------------------------------------------------------------------
# sampling (compiled runners are cached per configuration)
# ---------------------------------------------------------------------------------------------

def _make_model(param: str, prior_kind: str, infer_weights: bool, knots: tuple, degree: int, alpha: float,
                quantile_iter: int, has_upper: bool = True, predictive: bool = False):
    kn = np.asarray(knots)
    if param == "flux":
        base = partial(hi_mass_model_flux, prior_kind=prior_kind, infer_weights=infer_weights, knots=kn,
                       degree=degree, dirichlet_alpha=alpha, has_upper=has_upper)
        return lambda args: base(*args)
    base = partial(hi_mass_model, prior_kind=prior_kind, infer_weights=infer_weights, knots=kn, degree=degree,
                   dirichlet_alpha=alpha, quantile_iter=quantile_iter, predictive=predictive, has_upper=has_upper)
    return lambda args: base(args[0])


@lru_cache(maxsize=32)
def _nuts_runner(model_key: tuple, num_warmup: int, num_samples: int, target_accept_prob: float,
                 max_tree_depth: int, dense: bool, n_devices: int = 1):
    """jit(vmap over groups of vmap over chains) of NUTS (Hoffman & Gelman 2014, Alg. 6; NumPyro's iterative
    tree building), each chain with its own dual-averaging step size and mass matrix (Stan's windowed warmup)."""
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import constrain_fn, potential_energy

    model = _make_model(*model_key)

    def pe_gen(args):
        return partial(potential_energy, model, (args,), {})

    init_kernel, sample_kernel = hmc(potential_fn_gen=pe_gen, algo="NUTS")

    def one_chain(k, z0, args):
        st = init_kernel(z0, num_warmup, dense_mass=dense, target_accept_prob=target_accept_prob,
                         max_tree_depth=max_tree_depth, model_args=(args,), rng_key=k)

        def warm(st, _):
            return sample_kernel(st, model_args=(args,)), None

        st, _ = jax.lax.scan(warm, st, None, length=num_warmup)

        def samp(st, _):
            st = sample_kernel(st, model_args=(args,))
            return st, (st.z, st.potential_energy, st.energy, st.diverging, st.num_steps, st.accept_prob,
                        st.adapt_state.step_size)

        _, tr = jax.lax.scan(samp, st, None, length=num_samples)
        z_tr = tr[0]
        sites = jax.vmap(lambda zz: constrain_fn(model, (args,), {}, zz, return_deterministic=True))(z_tr)
        return sites, tr[1:]

    # One flat vmap over a block of (group, chain) lanes (compiles about twice as fast as nested vmaps);
    # blocks run one after another (lax.map): vmapped NUTS steps all lanes until the longest tree of the
    # block is built, so small blocks waste fewer gradient evaluations than one block of all lanes.
    block = jax.vmap(one_chain)

    def blocks(k, z, a):
        return jax.lax.map(lambda t: block(*t), (k, z, a))

    return jax.jit(blocks) if n_devices == 1 else jax.pmap(blocks)


def _run_lanes(runner_args: tuple, keys, init, gargs, block_lanes: int):
    """Run NUTS on the (G, C) lanes in blocks of ``block_lanes`` (split over the local XLA devices when
    there are several, e.g. after ``numpyro.set_host_device_count``); outputs reshaped to (G, C, ...)."""
    g, c = keys.shape[:2]
    n = g * c
    b = max(1, min(int(block_lanes), n))
    nb = -(-n // b)
    n_dev = min(jax.local_device_count(), nb)
    nb = -(-nb // n_dev) * n_dev
    pad = nb * b - n
    lead = (n_dev, nb // n_dev, b) if n_dev > 1 else (nb, b)

    def prep(a, repeat=1):
        a = jnp.repeat(a, repeat, axis=0) if repeat > 1 else a.reshape((n,) + a.shape[2:])
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
        return a.reshape(lead + a.shape[1:])

    runner = _nuts_runner(*runner_args, n_devices=n_dev)
    out = runner(prep(keys), jax.tree_util.tree_map(prep, init),
                 jax.tree_util.tree_map(lambda a: prep(a, repeat=c), gargs))
    nl = len(lead)
    return jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((nb * b,) + a.shape[nl:])[:n].reshape(
        (g, c) + a.shape[nl:]), out)


@lru_cache(maxsize=16)
def _prior_runner(model_key: tuple, n: int):
    from numpyro.infer import Predictive

    model = _make_model(*model_key)

    def one(k, args):
        return Predictive(model, num_samples=n)(k, args)

    return jax.jit(jax.vmap(one))


def _init_unconstrained(param: str, prep: _Prepared, idx, key, n_chains: int, mode: str, infer_weights: bool,
                        tables: FluxTables | None = None):
    """Starting points (G, C, S_g) in the bulk of the posterior, jittered per chain, in unconstrained space."""
    d = _subset(prep.data, idx)
    n_src = len(idx)
    k1, k2 = jax.random.split(key)
    jz = 0.3 * np.asarray(jax.random.normal(k2, (n_chains, n_src)))
    if param == "flux":
        tab = _subset(tables, idx)
        eg = np.asarray(tab.e_grid)
        sflux = np.asarray(tab.s_ref)[:, None] * 10.0 ** eg
        f, sg = np.asarray(d.flux)[:, None], np.asarray(d.sigma)[:, None]
        from scipy.special import log_ndtr as _lndtr
        log_l = np.where(np.asarray(d.upper)[:, None], _lndtr((f - sflux) / sg), -0.5 * ((f - sflux) / sg) ** 2)
        lp = np.asarray(tab.log_z) + log_l
        wgt = np.exp(lp - lp.max(axis=1, keepdims=True))
        wgt /= wgt.sum(axis=1, keepdims=True)
        mean = (wgt * eg).sum(axis=1)
        sd = np.sqrt(np.maximum((wgt * (eg - mean[:, None]) ** 2).sum(axis=1), 1e-12))
        sd = np.maximum(sd, (eg[:, 1] - eg[:, 0]))
        e0 = mean[None] + 0.3 * sd[None] * np.asarray(jax.random.normal(k1, (n_chains, n_src)))
        e0 = np.clip(e0, eg[:, 0] + 0.5 * (eg[:, 1] - eg[:, 0]), eg[:, -1] - 0.5 * (eg[:, 1] - eg[:, 0]))
        s_fl, s_ce = np.asarray(tab.s_floor)[None], np.asarray(tab.s_ceil)[None]
        frac = np.clip((np.asarray(tab.s_ref)[None] * 10.0 ** e0 - s_fl) / (s_ce - s_fl), 1e-6, 1 - 1e-6)
        kappa = (s_ce - s_fl) / (4.0 * np.asarray(d.sigma)[None])
        v0 = kappa * (np.log(frac) - np.log1p(-frac))  # inverse of the sigmoid map
        init = {"flux_latent": v0, "z_mu": jz}
    else:
        priors = [prep.priors[i] for i in idx]
        x0 = np.array([p.median() for p in priors], dtype=float)
        lo = np.array([p.support()[0] for p in priors])
        hi = np.array([p.support()[1] for p in priors])
        for _ in range(2):  # rough ridge point for detections (log M = log S0 + log c - median log mu)
            lw, m, s = mixture_components(d.emu, jnp.asarray(x0)[:, None], prep.knots, prep.degree)
            lw_tot = (d.log_weights[:, :, None] + lw).reshape(n_src, -1)
            med = np.asarray(mixture_quantile(lw_tot, m.reshape(n_src, -1), s.reshape(n_src, -1), jnp.zeros(n_src)))
            flux = np.asarray(d.flux)
            det = (~np.asarray(d.upper)) & (flux > 2 * np.asarray(d.sigma))
            x0 = np.where(det, np.log10(np.where(det, flux, 1.0)) + np.asarray(d.log_c) - med, x0)
        span = hi - lo
        x0 = np.clip(x0, lo + 0.05 * span, hi - 0.05 * span)
        xs = np.clip(x0[None] + 0.05 * np.asarray(jax.random.normal(k1, (n_chains, n_src))),
                     lo + 0.02 * span, hi - 0.02 * span)
        if prep.prior_kind == "loguniform":
            f = (xs - lo) / (hi - lo)
            xs = np.log(f) - np.log1p(-f)  # inverse of numpyro's sigmoid transform for Uniform
        init = {"log_mhi": xs, "z_mu": jz}
    if mode == "independent":
        init = {k: np.moveaxis(v, 1, 0)[..., None] for k, v in init.items()}  # (S, C, 1)
    else:
        init = {k: v[None] for k, v in init.items()}  # (1, C, S)
    if infer_weights:
        g, c = next(iter(init.values())).shape[:2]
        init["model_weights"] = np.zeros((g, c, prep.weights.shape[1] - 1))  # stick-breaking origin = equal
    return {k: jnp.asarray(v) for k, v in init.items()}


def _to_source_axis(samples: dict, mode: str) -> dict:
    """(G, C, N, S_g, ...) -> (C, N, S, ...); shared weights (1, C, N, J) -> (C, N, J)."""
    out = {}
    for k, v in samples.items():
        v = np.asarray(v)
        if k == "model_weights":
            out[k] = np.moveaxis(v, 0, 2) if mode == "independent" else v[0]
        elif mode == "independent":
            out[k] = np.moveaxis(v[:, :, :, 0], 0, 2)
        else:
            out[k] = v[0]
    return out


def reconstruct(emulators, flux_jyhz: float, sigma_jyhz: float, prior, *, upper_limit: bool = False,
                weights=None, infer_weights: bool = False, z_source: float | None = None, name: str | None = None,
                **kwargs):
    """Posterior of log10 M_HI for one source from its lensed flux (METHOD.md "Inference").

    ``emulators``: one Emulator per lens model of this source; ``flux_jyhz`` S0 [Jy Hz] (the
    limit when ``upper_limit``); ``sigma_jyhz`` [Jy Hz]; ``prior``: :class:`LogUniformPrior`,
    :class:`MstarPrior` or a :func:`parse_prior` string; ``weights``: fixed lens-model weights
    (default equal); ``infer_weights``: Dirichlet prior on the weights instead. Other keywords go to
    :func:`reconstruct_many`. Returns ArviZ InferenceData (dim ``source`` of length 1).
    """
    if isinstance(prior, str):
        prior = parse_prior(prior)
    if isinstance(emulators, Emulator):
        emulators = [emulators]
    if infer_weights and weights is not None:
        raise InputError("give either fixed weights or infer_weights=True, not both")
    src = SourceInput(list(emulators), flux_jyhz, sigma_jyhz, prior, upper_limit=upper_limit, weights=weights,
                      name=name, z_source=z_source)
    return reconstruct_many([src], infer_weights=infer_weights, **kwargs)


def reconstruct_many(sources: Sequence[SourceInput], *, infer_weights: bool = False, share_weights: bool = True,
                     dirichlet_alpha: float = 1.0, num_chains: int = 4, num_warmup: int = 1000,
                     num_samples: int = 1000, seed: int = 0, target_accept_prob: float = 0.85,
                     max_tree_depth: int = 10, dense_mass: bool = True, parametrisation: str = "auto",
                     num_prior_samples: int = 1000, quantile_iter: int = 20, table_shape=(48, 256), block_lanes: int | None = None,
                     cosmology: Cosmology | None = None, check: bool = True):
    """Posteriors of log10 M_HI for many sources at once (NUTS), as one ArviZ InferenceData.

    Every source has its own chains (vectorised over sources) unless ``infer_weights`` and
    ``share_weights`` (one set of lens-model weights for all sources, Dirichlet(``dirichlet_alpha``)
    prior): then one joint NUTS runs over the plate of sources. ``parametrisation``: ``"flux"``
    (:func:`hi_mass_model_flux`; ``table_shape`` = (n_e, n_y) of its tables), ``"mass"``
    (:func:`hi_mass_model`, latents log M_HI and the local quantile deviate) or ``"auto"`` (default:
    flux unless the likelihood hardly narrows the prior, see :func:`_prior_dominated`; sources whose chains
    diverge are rerun in the other parametrisation and the run with fewer divergences is kept). ``block_lanes``: chains
    stepped together (vectorised; default ``num_chains``, i.e. one source's chains); blocks run in
    sequence, split over the local XLA devices. NUTS runs ``num_chains`` x ``num_samples`` draws after ``num_warmup`` adaptation steps. ``check``:
    warn (:class:`ConvergenceWarning`) on r_hat > 1.01, bulk/tail ESS < 400 or divergences.

    Groups: ``posterior`` (log_mhi [log10 Msun], log_mu, mu_hi, flux_model [Jy Hz], model_resp and
    model_weights when inferred), ``sample_stats``, ``observed_data`` (flux_obs), ``constant_data``
    (all inputs), ``prior`` and ``prior_predictive`` (from the generative model).
    """
    import arviz as az

    for nm, v in (("num_chains", num_chains), ("num_warmup", num_warmup), ("num_samples", num_samples)):
        if int(v) < 1:
            raise InputError(f"{nm} must be >= 1, got {v}")
    if not 0 < float(target_accept_prob) < 1:
        raise InputError(f"target_accept_prob must lie in (0, 1), got {target_accept_prob}")
    if float(dirichlet_alpha) <= 0:
        raise InputError(f"dirichlet_alpha must be > 0, got {dirichlet_alpha}")
    if parametrisation not in ("auto", "flux", "mass"):
        raise InputError(f"parametrisation must be 'auto', 'flux' or 'mass', got {parametrisation!r}")
    prep = _prepare(sources, cosmology)
    n_src = len(prep.names)
    n_mod = prep.weights.shape[1]
    infer_weights = bool(infer_weights)
    if infer_weights and share_weights and n_src > 1:
        if any(lm != prep.lens_models[0] for lm in prep.lens_models):
            raise InputError("shared inferred weights need the same lens models (names, order) for every source")
        mode = "joint"
    else:
        mode = "independent"
    tables = _flux_tables(prep, n_e=int(table_shape[0]), n_y=int(table_shape[1]))
    if parametrisation == "auto":
        use_flux = ~_prior_dominated(prep, tables)
        if mode == "joint":
            use_flux[:] = bool(use_flux.any())  # one model for the whole plate
    else:
        use_flux = np.full(n_src, parametrisation == "flux")
    key = jax.random.PRNGKey(int(seed))
    k_init, k_run, k_prior = jax.random.split(key, 3)
    knots_t = tuple(float(v) for v in prep.knots)
    n_c, n_s = int(num_chains), int(num_samples)
    has_upper = bool(np.any(np.asarray(prep.data.upper)))
    runner_args = (int(num_warmup), n_s, float(target_accept_prob), int(max_tree_depth), bool(dense_mass))

    def run(param, idx, gi):
        """NUTS for sources ``idx`` in one parametrisation: (idx, posterior sites, stats, divergences per group)."""
        mkey = (param, prep.prior_kind, infer_weights, knots_t, prep.degree, float(dirichlet_alpha),
                int(quantile_iter), has_upper)
        args = (_subset(prep.data, idx), _subset(tables, idx)) if param == "flux" else (_subset(prep.data, idx),)
        gargs = _group(args, mode)
        n_groups = gargs[0].flux.shape[0]
        init = _init_unconstrained(param, prep, idx, jax.random.fold_in(k_init, gi), n_c, mode, infer_weights, tables)
        keys = jax.random.split(jax.random.fold_in(k_run, gi), n_groups * n_c).reshape(n_groups, n_c, -1)
        sites, stats = _run_lanes((mkey,) + runner_args, keys, init, gargs, n_c if block_lanes is None else block_lanes)
        sites = {k: v for k, v in sites.items() if k in _POSTERIOR_VARS}
        n_div = np.asarray(stats[2]).sum(axis=(1, 2))  # (G,): per source (independent) or the plate (joint)
        return [idx, _to_source_axis(sites, mode), stats, n_div]

    parts = []
    for gi, (param, idx) in enumerate((("flux", np.flatnonzero(use_flux)), ("mass", np.flatnonzero(~use_flux)))):
        if idx.size:
            parts.append(run(param, idx, gi))
    if parametrisation == "auto":
        # Divergences mean the geometry defeated the sampler in that parametrisation (flux: steep walls where
        # the prior edges meet the flux coordinate; mass: a likelihood ridge): rerun those sources in the other
        # one and keep, per source, the run with fewer divergences (constant_data.flux_parametrisation says which).
        for gi, part in enumerate(list(parts)):
            idx, _, _, n_div = part
            bad = np.flatnonzero(n_div > 0)
            if bad.size == 0:
                continue
            sub = idx if mode == "joint" else idx[bad]
            was_flux = bool(use_flux[sub[0]])
            redo = run("mass" if was_flux else "flux", sub, gi + 2)
            better = redo[3] < n_div[bad]
            if not better.any():
                continue
            keep = np.flatnonzero(better)
            if mode == "independent":
                redo = [sub[keep], {k: v[:, :, keep] for k, v in redo[1].items()},
                        tuple(np.asarray(v)[keep] for v in redo[2]), redo[3][keep]]
            parts.append(redo)
            use_flux[redo[0]] = not was_flux
            log.info("auto parametrisation: %d source(s) rerun as %s (fewer divergences)", len(redo[0]),
                     "mass" if was_flux else "flux")
    post_parts = {i: (pt[0], pt[1]) for i, pt in enumerate(parts)}  # later parts override earlier ones
    stat_parts = {i: (pt[0], pt[2]) for i, pt in enumerate(parts)}
    post = _merge_sources(post_parts, n_src, mode)
    stats = _merge_stats(stat_parts, n_src, mode, n_c, n_s)
    # prior and prior predictive from the generative model
    pkey = ("mass", prep.prior_kind, infer_weights, knots_t, prep.degree, float(dirichlet_alpha),
            int(quantile_iter), True, True)
    gargs = _group((prep.data,), mode)
    pr = _prior_runner(pkey, int(num_prior_samples))(jax.random.split(k_prior, gargs[0].flux.shape[0]), gargs)
    pr = _to_source_axis({k: np.asarray(v)[:, None] for k, v in pr.items()}, mode)
    prior_pred = {"flux_obs": pr.pop("flux_obs")}
    prior_s = {k: v for k, v in pr.items() if k in _POSTERIOR_VARS}
    src_coord = _unique(prep.names)
    same_lm = all(lm == prep.lens_models[0] for lm in prep.lens_models)
    coords = {"source": src_coord, "lens_model": prep.lens_models[0] if same_lm else [f"model{j}" for j in range(n_mod)]}
    dims = {k: ["source"] for k in ("log_mhi", "log_mu", "mu_hi", "flux_model", "flux_obs")}
    dims["model_resp"] = ["source", "lens_model"]
    dims["model_weights"] = ["source", "lens_model"] if mode == "independent" else ["lens_model"]
    if mode == "independent":
        for k in stats:
            dims[k] = ["source"]
    const = _constant_data(prep)
    const["flux_parametrisation"] = use_flux.astype(np.int8)
    if not same_lm:
        const["lens_model_name"] = np.asarray(prep.lens_models, dtype=str)
    for k, v in const.items():
        dims[k] = ["source", "lens_model"] if np.ndim(v) == 2 else ["source"]
    attrs = {
        "hilens_version": __version__, "inference_library": "numpyro", "sampler": "NUTS",
        "sampling_mode": mode, "num_chains": n_c, "num_warmup": int(num_warmup), "num_samples": n_s,
        "seed": int(seed), "infer_weights": int(infer_weights), "dirichlet_alpha": float(dirichlet_alpha),
        "target_accept_prob": float(target_accept_prob), "dense_mass": int(bool(dense_mass)),
        "parametrisation": parametrisation,
        "prior_kind": prep.prior_kind, "priors": json.dumps([p.describe() for p in prep.priors]),
        "lens_models": json.dumps(prep.lens_models),
        "emulators": json.dumps([[{"source": e.source, "lens_model": e.lens_model, "z_source": e.z_source,
                                   "mhi_range": list(e.mhi_range), "fit_loss": e.fit_info.get("loss"),
                                   "simset_seed": str(e.provenance.get("seed")),
                                   "n_draws": e.provenance.get("n_draws")} for e in emus]
                                 for emus in prep.emulators], default=str),
        "likelihood": "Normal(S0 | mu M_HI / (49.7 D_L^2), sigma_S); upper limits: Phi((S_lim - S_HI)/sigma_S)",
    }
    idata = az.from_dict(posterior=post, sample_stats=stats, observed_data={"flux_obs": np.asarray(prep.data.flux)},
                         constant_data=const, prior=prior_s, prior_predictive=prior_pred, coords=coords, dims=dims,
                         attrs=attrs, posterior_attrs=dict(attrs))
    _check_posterior_range(idata, prep)
    if check:
        check_convergence(idata)
    return idata


_POSTERIOR_VARS = ("log_mhi", "log_mu", "mu_hi", "flux_model", "model_resp", "model_weights")


def _merge_sources(parts: dict, n_src: int, mode: str) -> dict:
    out = {}
    for idx, d in parts.values():
        for k, v in d.items():
            if k == "model_weights" and mode == "joint":
                out[k] = v
                continue
            if k not in out:
                out[k] = np.zeros(v.shape[:2] + (n_src,) + v.shape[3:], dtype=v.dtype)
            out[k][:, :, idx] = v
    return out


def _merge_stats(parts: dict, n_src: int, mode: str, n_c: int, n_s: int) -> dict:
    names = ("lp", "energy", "diverging", "n_steps", "acceptance_rate", "step_size")
    out = {}
    for idx, st in parts.values():
        for name, v in zip(names, st):
            v = np.asarray(v)  # (G, C, N)
            if name == "lp":
                v = -v
            if mode == "independent":
                if name not in out:
                    out[name] = np.zeros((n_c, n_s, n_src), dtype=v.dtype)
                out[name][:, :, idx] = np.moveaxis(v, 0, -1)
            else:
                out[name] = v[0]
    out["tree_depth"] = (np.floor(np.log2(np.maximum(out["n_steps"], 1))) + 1).astype(int)
    return out


def _unique(names):
    out = []
    for n in names:
        nm = str(n)
        i = 1
        while nm in out:
            nm = f"{n}#{i}"
            i += 1
        out.append(nm)
    return out


def _constant_data(prep: _Prepared) -> dict:
    d = prep.data
    out = {
        "flux_jyhz": np.asarray(d.flux), "sigma_jyhz": np.asarray(d.sigma),
        "upper_limit": np.asarray(d.upper).astype(np.int8), "z_source": prep.z_source,
        "d_l_mpc": prep.d_l, "log10_flux_const": np.asarray(d.log_c), "weights": prep.weights,
        "emulator_mhi_lo": np.asarray(d.emu.lo), "emulator_mhi_hi": np.asarray(d.emu.hi),
    }
    if prep.prior_kind == "loguniform":
        out["prior_lo"] = np.asarray(d.prior_lo)
        out["prior_hi"] = np.asarray(d.prior_hi)
    else:
        for nm in ("log_mstar_im", "err_log_mstar_im", "log_mu_im", "err_log_mu_im"):
            out[f"prior_{nm}"] = np.asarray([float(getattr(p, nm)) for p in prep.priors])
    return out


def _check_posterior_range(idata, prep: _Prepared):
    x = np.asarray(idata.posterior["log_mhi"].values)  # (C, N, S)
    lo = np.asarray(prep.data.emu.lo).max(axis=1)
    hi = np.asarray(prep.data.emu.hi).min(axis=1)
    for i, name in enumerate(prep.names):
        xi = x[..., i]
        frac = float(np.mean((xi < lo[i]) | (xi > hi[i])))
        if frac > 0.01:
            msg = (f"source {name}: {100 * frac:.1f} % of the posterior of log10 M_HI lies outside the emulators' "
                   f"common range [{lo[i]:g}, {hi[i]:g}] (furthest {max(lo[i] - xi.min(), xi.max() - hi[i]):.3f} dex "
                   "beyond); extend the simulations")
            warnings.warn(EmulatorWarning(msg), stacklevel=3)
            log.warning(msg)


# ---------------------------------------------------------------------------------------------
# diagnostics and summaries
# ---------------------------------------------------------------------------------------------

def check_convergence(idata, rhat_max: float = 1.01, ess_min: float = 400.0, var_names=("log_mhi", "log_mu")) -> dict:
    """Warn (:class:`ConvergenceWarning` + logging) when r_hat > ``rhat_max``, bulk or tail ESS <
    ``ess_min`` (Vehtari et al. 2021, Bayesian Analysis 16, 667, Sec. 4-5) or any divergence.

    Returns per-source ``{"r_hat", "ess_bulk", "ess_tail", "n_divergent", "ok"}`` lists.
    """
    import arviz as az

    post = idata.posterior[list(var_names)]
    rhat = az.rhat(post)
    ess_b = az.ess(post, method="bulk")
    ess_t = az.ess(post, method="tail")
    src = list(idata.posterior["source"].values)
    div = np.asarray(idata.sample_stats["diverging"].values)
    out = {"source": src, "r_hat": [], "ess_bulk": [], "ess_tail": [], "n_divergent": [], "ok": []}
    problems = []
    for i, s in enumerate(src):
        r = max(float(rhat[v].values[i]) for v in var_names)
        eb = min(float(ess_b[v].values[i]) for v in var_names)
        et = min(float(ess_t[v].values[i]) for v in var_names)
        nd = int(div[..., i].sum()) if div.ndim == 3 else int(div.sum())
        ok = (r <= rhat_max) and (eb >= ess_min) and (et >= ess_min) and nd == 0
        for k, v in (("r_hat", r), ("ess_bulk", eb), ("ess_tail", et), ("n_divergent", nd), ("ok", ok)):
            out[k].append(v)
        if not ok:
            problems.append(f"{s}: r_hat={r:.4f} (max {rhat_max}), ESS bulk={eb:.0f} tail={et:.0f} (min "
                            f"{ess_min:.0f}), divergences={nd}")
    if problems:
        head = f"NUTS convergence problems in {len(problems)} of {len(src)} source(s); do not trust these posteriors " \
               "before rerunning with more warmup/samples or a higher target_accept_prob:\n  "
        msg = head + "\n  ".join(problems[:20]) + ("\n  ..." if len(problems) > 20 else "")
        warnings.warn(ConvergenceWarning(msg), stacklevel=2)
        log.warning(msg)
    return out


def summarize(idata) -> list[dict]:
    """Per-source summary: posterior median and 68/95 % intervals of log10 M_HI [log10 Msun] and mu_HI,
    and the posterior probability of each lens model (mean responsibility over the posterior draws).

    Keys: ``source``, ``log_mhi_median``, ``log_mhi_lo68``, ``log_mhi_hi68``, ``log_mhi_lo95``,
    ``log_mhi_hi95``, ``mu_median``, ``mu_lo68``, ``mu_hi68``, ``mu_lo95``, ``mu_hi95``,
    ``model_probabilities`` {lens model: p}, ``r_hat``, ``ess_bulk``, ``n_divergent``.
    """
    import arviz as az

    post = idata.posterior
    x = np.asarray(post["log_mhi"].values)
    mu = np.asarray(post["mu_hi"].values)
    resp = np.asarray(post["model_resp"].values)
    lms = [str(v) for v in post["lens_model"].values]
    rhat = az.rhat(post[["log_mhi"]])["log_mhi"].values
    essb = az.ess(post[["log_mhi"]], method="bulk")["log_mhi"].values
    div = np.asarray(idata.sample_stats["diverging"].values)
    out = []
    qs = [50, 16, 84, 2.5, 97.5]
    for i, s in enumerate(post["source"].values):
        qx = np.percentile(x[..., i].ravel(), qs)
        qm = np.percentile(mu[..., i].ravel(), qs)
        p = resp[..., i, :].reshape(-1, resp.shape[-1]).mean(axis=0)
        out.append({
            "source": str(s), "log_mhi_median": float(qx[0]), "log_mhi_lo68": float(qx[1]),
            "log_mhi_hi68": float(qx[2]), "log_mhi_lo95": float(qx[3]), "log_mhi_hi95": float(qx[4]),
            "mu_median": float(qm[0]), "mu_lo68": float(qm[1]), "mu_hi68": float(qm[2]),
            "mu_lo95": float(qm[3]), "mu_hi95": float(qm[4]),
            "model_probabilities": {lm: float(v) for lm, v in zip(lms, p)},
            "r_hat": float(rhat[i]), "ess_bulk": float(essb[i]),
            "n_divergent": int(div[..., i].sum()) if div.ndim == 3 else int(div.sum()),
        })
    return out


def _nc_engine() -> str:
    if importlib.util.find_spec("netCDF4") is not None:
        return "netcdf4"
    return "h5netcdf"


def save_posterior(idata, path) -> Path:
    """Write the InferenceData (all groups) to the netCDF-4 file ``path``."""
    path = Path(path)
    idata.to_netcdf(str(path), engine=_nc_engine())
    return path


def load_posterior(path):
    """Read an InferenceData written by :func:`save_posterior`."""
    import arviz as az

    return az.from_netcdf(str(path), engine=_nc_engine())


def corner_plot(idata, path, source: int = 0) -> Path:
    """Corner plot (``corner`` package) of log10 M_HI, log10 mu and the model flux [Jy Hz] for one source."""
    import matplotlib
    matplotlib.use("Agg")
    import corner
    import matplotlib.pyplot as plt

    post = idata.posterior
    cols = [np.asarray(post[v].values)[..., source].ravel() for v in ("log_mhi", "log_mu", "flux_model")]
    fig = corner.corner(np.column_stack(cols), labels=[r"$\log_{10} M_{\rm HI}$", r"$\log_{10}\mu_{\rm HI}$",
                                                       r"$S_{\rm HI}$ [Jy Hz]"],
                        quantiles=[0.16, 0.5, 0.84], show_titles=True)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# the direct numerical posterior from raw draws (cross-check)
# ---------------------------------------------------------------------------------------------

@dataclass
class GridPosterior:
    """Posterior of log10 M_HI on a grid from raw SimulationSet draws (:func:`grid_posterior`).

    ``log_mhi`` grid [log10 Msun]; ``pdf`` [1/dex], ``cdf``; ``model_probabilities``; summary
    quantiles [log10 Msun]; ``mu_median``/``mu_lo68``/``mu_hi68`` from the draw-weighted posterior;
    ``n_eff_min``: smallest kernel-effective number of draws behind any grid point.
    """

    log_mhi: np.ndarray
    pdf: np.ndarray
    cdf: np.ndarray
    model_probabilities: dict
    mu_median: float
    mu_lo68: float
    mu_hi68: float
    n_eff_min: float

    def quantile(self, q):
        """Quantile(s) of log10 M_HI by interpolating the CDF."""
        c, idx = np.unique(self.cdf, return_index=True)
        return np.interp(q, c, self.log_mhi[idx])

    def summary(self) -> dict:
        """Same keys as :func:`summarize` (log_mhi_* and mu_*, model_probabilities)."""
        q = self.quantile([0.5, 0.16, 0.84, 0.025, 0.975])
        return {"log_mhi_median": float(q[0]), "log_mhi_lo68": float(q[1]), "log_mhi_hi68": float(q[2]),
                "log_mhi_lo95": float(q[3]), "log_mhi_hi95": float(q[4]), "mu_median": self.mu_median,
                "mu_lo68": self.mu_lo68, "mu_hi68": self.mu_hi68, "model_probabilities": self.model_probabilities}


def _wquantile(v, w, q):
    o = np.argsort(v)
    v, w = v[o], w[o]
    c = np.cumsum(w)
    c = (c - 0.5 * w) / c[-1]
    return np.interp(q, c, v)


def grid_posterior(simsets, flux_jyhz: float, sigma_jyhz: float, prior, *, weights=None, upper_limit: bool = False,
                   grid=None, n_grid: int = 400, bandwidth: float = 0.03, z_source: float | None = None,
                   cosmology: Cosmology | None = None) -> GridPosterior:
    """Direct posterior p(log10 M_HI | S0) from raw draws by Bayes' rule on a grid (no emulator, no MCMC).

    p(M | S0) ∝ p(M) sum_k w_k <L(S0 | S_HI,i(M))>_{i near M, model k} (METHOD.md "Inference"),
    where S_HI,i(M) = mu_i M / (49.7 D_L^2) uses draw i's magnification at the grid mass and the
    average runs over draws of lens model k with Gaussian kernel weights exp(-(x_i - M)^2 /
    (2 bandwidth^2)) in log10 M_HI (Nadaraya 1964 / Watson 1964 kernel regression). L is
    Normal(S0 | S_HI, sigma_S), or Phi((S_lim - S_HI)/sigma_S) for an upper limit.
    ``simsets``: one SimulationSet (Dataset, path or list of chunks) per lens model; ``prior``
    as for :func:`reconstruct`; ``bandwidth`` [dex]; fluxes [Jy Hz].
    """
    from scipy.special import log_ndtr as _log_ndtr

    from .simset import open_simsets

    if isinstance(prior, str):
        prior = parse_prior(prior)
    if not isinstance(prior, (LogUniformPrior, MstarPrior)):
        raise InputError("prior must be LogUniformPrior, MstarPrior or a parse_prior string")
    flux = finite("flux_jyhz (Jy Hz)", flux_jyhz)
    sigma = finite("sigma_jyhz (Jy Hz)", sigma_jyhz)
    if sigma <= 0:
        raise InputError(f"sigma_jyhz must be > 0 Jy Hz, got {sigma}")
    bw = finite("bandwidth (dex)", bandwidth)
    if bw <= 0:
        raise InputError(f"bandwidth must be > 0 dex, got {bw}")
    if not isinstance(simsets, (list, tuple)):
        simsets = [simsets]
    dss = [open_simsets(s) for s in simsets]
    srcs = {str(d.attrs["source"]) for d in dss}
    if len(srcs) > 1:
        raise InputError(f"grid_posterior: SimulationSets of different sources mixed: {sorted(srcs)}")
    zs = np.array([float(d.attrs["z_source"]) for d in dss])
    if np.ptp(zs) > 1e-6:
        raise InputError(f"grid_posterior: SimulationSets disagree on z_source: {zs.tolist()}")
    z = float(zs[0]) if z_source is None else finite("z_source", z_source)
    w = _check_weights(weights, len(dss))
    cosmo = cosmology or default_cosmology()
    log_c = float(np.log10(HI_MASS_CONST * float(cosmo.luminosity_distance_mpc(z)) ** 2))
    lo = max(float(d["log_mhi"].min()) for d in dss)
    hi = min(float(d["log_mhi"].max()) for d in dss)
    if grid is None:
        plo, phi = prior.support(1e-5)
        g = np.linspace(max(lo, plo), min(hi, phi), int(n_grid))
    else:
        g = np.asarray(grid, dtype=float)
    log_prior = np.asarray(prior.log_prob(g))
    like = np.zeros((len(dss), g.size))
    neff = np.inf
    mu_parts = []  # (log mu_i, weight) pieces for the mu posterior
    for k, d in enumerate(dss):
        x = np.asarray(d["log_mhi"].values, dtype=float)
        lmu = np.log10(np.asarray(d["mu"].values, dtype=float))
        o = np.argsort(x)
        x, lmu = x[o], lmu[o]
        for j, gj in enumerate(g):
            i0, i1 = np.searchsorted(x, [gj - 5 * bw, gj + 5 * bw])
            xs, ls = x[i0:i1], lmu[i0:i1]
            if xs.size == 0:
                like[k, j] = 0.0
                neff = 0.0
                continue
            kw = np.exp(-0.5 * ((xs - gj) / bw) ** 2)
            s_model = 10.0 ** (gj + ls - log_c)
            if upper_limit:
                li = np.exp(_log_ndtr((flux - s_model) / sigma))
            else:
                li = np.exp(-0.5 * ((flux - s_model) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
            like[k, j] = np.sum(kw * li) / np.sum(kw)
            neff = min(neff, np.sum(kw) ** 2 / np.sum(kw * kw))
            if np.isfinite(log_prior[j]):
                mu_parts.append((ls, w[k] * np.exp(log_prior[j]) * kw * li / np.sum(kw)))
    prior_p = np.exp(log_prior - np.max(log_prior[np.isfinite(log_prior)]))
    prior_p[~np.isfinite(log_prior)] = 0.0
    post_k = prior_p[None] * like * w[:, None]
    ev_k = np.trapezoid(post_k, g, axis=1)
    tot = float(ev_k.sum())
    if not (tot > 0 and np.isfinite(tot)):
        raise InputError("grid_posterior: the likelihood vanishes on the whole grid (flux far outside what the "
                         "draws can produce?)")
    pdf = post_k.sum(axis=0) / tot
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(g))])
    cdf /= cdf[-1]
    lmus = np.concatenate([p[0] for p in mu_parts])
    wts = np.concatenate([p[1] for p in mu_parts])
    qmu = 10.0 ** _wquantile(lmus, wts, np.array([0.5, 0.16, 0.84]))
    names = [str(d.attrs["lens_model"]) for d in dss]
    probs = {}
    for nm, v in zip(names, ev_k / tot):
        key = nm
        while key in probs:
            key += "'"
        probs[key] = float(v)
    return GridPosterior(g, pdf, cdf, probs, float(qmu[0]), float(qmu[1]), float(qmu[2]), float(neff))
