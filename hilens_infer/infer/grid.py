"""The direct numerical posterior from raw SimulationSet draws (the cross-check of the NUTS posteriors, no
emulator, no MCMC): :class:`GridPosterior` and :func:`grid_posterior`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..simset import open_simsets
from ..units import flux_to_jyhz
from ..validate import finite, mixture_weights
from .priors import LogUniformPrior, MstarPrior, parse_prior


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
                   cosmology: Cosmology | None = None, velocity_convention: str = "rest") -> GridPosterior:
    """Direct posterior p(log10 M_HI | S0) from raw draws by Bayes' rule on a grid (no emulator, no MCMC).

    p(M | S0) ∝ p(M) sum_k w_k <L(S0 | S_HI,i(M))>_{i near M, model k} (METHOD.md "Inference"),
    where S_HI,i(M) = mu_i M / (49.7 D_L^2) uses draw i's magnification at the grid mass and the
    average runs over draws of lens model k with Gaussian kernel weights exp(-(x_i - M)^2 /
    (2 bandwidth^2)) in log10 M_HI (Nadaraya 1964 / Watson 1964 kernel regression). L is
    Normal(S0 | S_HI, sigma_S), or Phi((S_lim - S_HI)/sigma_S) for an upper limit.
    ``simsets``: one SimulationSet (Dataset, path or list of chunks) per lens model; ``prior``
    as for :func:`reconstruct`; ``bandwidth`` [dex]; fluxes [Jy Hz], or astropy Quantities / text in another
    flux unit converted by :func:`hilens_infer.units.flux_to_jyhz` at the source redshift (``velocity_convention``
    for Jy km/s).
    """
    from scipy.special import log_ndtr as _log_ndtr

    if isinstance(prior, str):
        prior = parse_prior(prior)
    if not isinstance(prior, (LogUniformPrior, MstarPrior)):
        raise InputError("prior must be LogUniformPrior, MstarPrior or a parse_prior string")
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
    flux = finite("flux_jyhz (Jy Hz)", flux_to_jyhz(flux_jyhz, z, convention=velocity_convention, what="flux_jyhz"))
    sigma = finite("sigma_jyhz (Jy Hz)", flux_to_jyhz(sigma_jyhz, z, convention=velocity_convention,
                                                      what="sigma_jyhz"))
    if sigma <= 0:
        raise InputError(f"sigma_jyhz must be > 0 Jy Hz, got {sigma}")
    w = mixture_weights(weights, len(dss))
    cosmo = cosmology or default_cosmology()
    log_c = cosmo.log_flux_constant(z)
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
