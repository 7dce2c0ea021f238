"""Helpers shared by the studies (SBC, bias experiment, uncertainty curves): the median emulated magnification
(:func:`median_mu`), the SBC's default fixed noise (:func:`default_sigma_jyhz`) and the dispatch to the two
reconstruction engines (``_reconstruct``: ``"quadrature"`` or ``"nuts"``). Imports cosmology, errors and
calibration.util, .quadrature and .nuts; never the studies.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..validate import mixture_weights
from .nuts import nuts_posteriors
from .quadrature import quadrature_posteriors
from .util import _as_list, _parse_prior


def median_mu(emulators, log_mhi, weights=None) -> np.ndarray:
    """Median of the emulated lens-model mixture p(mu | M_HI) at ``log_mhi`` [log10 Msun] (bisection on its CDF)."""
    emus = _as_list(emulators)
    w = mixture_weights(weights, len(emus))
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
