"""The NUTS engine: the same posterior as :mod:`hilens_infer.infer.quadrature`, sampled with
:func:`hilens_infer.infer.reconstruct_many` (NUTS, all mocks in one vectorised call). Holds
:func:`nuts_posteriors`.
"""
from __future__ import annotations

import time
import warnings

import numpy as np

from ..infer import SourceInput, reconstruct_many, summarize
from ..infer.quadrature import reconstruction_prior
from .util import as_list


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
    emus = as_list(emulators)
    prior = reconstruction_prior(prior)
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
                                 parametrisation=parametrisation, check=False, engine="nuts",
                                 **{"num_prior_samples": 10, **kwargs})
    wall = time.perf_counter() - t0
    x = np.asarray(idata.posterior["log_mhi"].values)  # (C, N, S)
    draws = np.moveaxis(x, -1, 0).reshape(f.size, -1)
    div = np.asarray(idata.sample_stats["diverging"].values)
    ndiv = div.reshape(-1, f.size).sum(axis=0) if div.ndim == 3 else np.full(f.size, int(div.sum()))
    return {"draws": draws, "summary": summarize(idata), "n_divergent": ndiv, "idata": idata, "wall_s": wall}
