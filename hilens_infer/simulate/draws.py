"""Seeded batched draws of (log M_HI, R_c, i, PA) from the priors (:mod:`.priors` lists them).

Randomness (docs/architecture.md): NumPy's PCG64 from ``SeedSequence(seed, spawn_key=(k,))`` for chunk k of a
(source, lens model) ensemble (:func:`chunk_rng`), so a chunk's numbers do not depend on which other chunks ran,
in which process, or in which order; each chunk spawns one stream per quantity (mass, R_c, i, PA). With the
same seed every (source, lens model) pair sees the same nuisance draws (common random numbers: differences
between lens models are not noise). NumPy rather than jax.random: the draws are a few thousand numbers, and
JAX's generator compiled five kernels (threefry seed, fold-in, split, uniform, normal) per process, ~0.8 s of a
cold start.
"""
from __future__ import annotations

import numpy as np

from .. import random as hrandom
from ..sources import Source
from .priors import MassPrior, NuisancePriors, spawn

#: what the chunk attribute ``key_derivation`` says
KEY_DERIVATION = ("numpy PCG64(SeedSequence(seed, spawn_key=(chunk,))), then spawn(4): mass, R_c, i, PA "
                  "(hilens_infer.simulate.draws)")


def chunk_rng(seed: int, chunk: int) -> np.random.Generator:
    """The generator of chunk ``chunk`` of an ensemble with ``seed`` (module docstring; shifted by
    ``HILENS_TEST_SEED`` in :func:`hilens_infer.random.rng`)."""
    return hrandom.rng(seed, spawn_key=(int(chunk),))


def _fold_deg(i_deg):
    """Reflect angles into [0, 90] deg at 0 and 90 (triangle wave of period 180)."""
    t = np.mod(i_deg, 180.0)
    return np.where(t > 90.0, 180.0 - t, t)


def draw_parameters(rng, n: int, prior: MassPrior, source: Source | None = None,
                    nuisance: NuisancePriors | None = None) -> dict:
    """``n`` draws of (log_mhi, r_c, inc_deg, pa_deg) [+ log_mstar], NumPy float64.

    ``rng``: a NumPy Generator made from a SeedSequence (:func:`chunk_rng`), a SeedSequence, an int seed or a
    JAX key (:func:`.priors.generator`). Priors: module docstring (METHOD.md). One spawned stream per quantity,
    so the orientation draws do not change when only the mass prior changes.
    """
    nz = nuisance or NuisancePriors()
    g_m, g_rc, g_inc, g_pa = spawn(rng, 4)
    out = prior.sample(g_m, n)
    out["r_c"] = np.exp(nz.ln_rc_mean + nz.ln_rc_sd * g_rc.standard_normal(n))
    if source is not None and source.inc_deg is not None:
        out["inc_deg"] = _fold_deg(source.inc_deg + source.inc_sigma_deg * g_inc.standard_normal(n))
    else:  # density sin(i): cos i ~ U(0, 1) (isotropic orientations)
        out["inc_deg"] = np.degrees(np.arccos(g_inc.random(n)))
    if source is not None and source.pa_deg is not None:
        out["pa_deg"] = np.mod(source.pa_deg + source.pa_sigma_deg * g_pa.standard_normal(n), 180.0)
    else:
        out["pa_deg"] = g_pa.uniform(0.0, 180.0, n)
    return out
