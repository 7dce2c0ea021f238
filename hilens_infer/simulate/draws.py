"""Seeded batched draws of (log M_HI, R_c, i, PA) from the priors (:mod:`.priors` lists them).

Randomness (docs/architecture.md): one JAX key ``PRNGKey(seed)``; chunk k of a (source, lens model)
ensemble draws from ``fold_in(key, k)`` (:func:`.chunk.simulate_chunk`), so a chunk's numbers do not
depend on which other chunks ran, in which process, or in which order. With the same seed every
(source, lens model) pair sees the same nuisance draws (common random numbers: differences between
lens models are not noise). Imports priors only.
"""
from __future__ import annotations

import jax
import numpy as np

from ..sources import Source
from .priors import MassPrior, NuisancePriors


def _fold_deg(i_deg):
    """Reflect angles into [0, 90] deg at 0 and 90 (triangle wave of period 180)."""
    t = np.mod(i_deg, 180.0)
    return np.where(t > 90.0, 180.0 - t, t)


def draw_parameters(key, n: int, prior: MassPrior, source: Source | None = None,
                    nuisance: NuisancePriors | None = None) -> dict:
    """``n`` draws of (log_mhi, r_c, inc_deg, pa_deg) [+ log_mstar] from ``key`` (JAX PRNG key), NumPy float64.

    Priors: module docstring (METHOD.md). One subkey per quantity (``split(key, 4)``), so the
    orientation draws do not change when only the mass prior changes.
    """
    nz = nuisance or NuisancePriors()
    k_m, k_rc, k_inc, k_pa = jax.random.split(key, 4)
    out = prior.sample(k_m, n)
    out["r_c"] = np.exp(nz.ln_rc_mean + nz.ln_rc_sd * np.asarray(jax.random.normal(k_rc, (n,)), float))
    if source is not None and source.inc_deg is not None:
        inc = source.inc_deg + source.inc_sigma_deg * np.asarray(jax.random.normal(k_inc, (n,)), float)
        out["inc_deg"] = _fold_deg(inc)
    else:  # density sin(i): cos i ~ U(0, 1) (isotropic orientations)
        out["inc_deg"] = np.degrees(np.arccos(np.asarray(jax.random.uniform(k_inc, (n,)), float)))
    if source is not None and source.pa_deg is not None:
        pa = source.pa_deg + source.pa_sigma_deg * np.asarray(jax.random.normal(k_pa, (n,)), float)
        out["pa_deg"] = np.mod(pa, 180.0)
    else:
        out["pa_deg"] = np.asarray(jax.random.uniform(k_pa, (n,), minval=0.0, maxval=180.0), float)
    return out
