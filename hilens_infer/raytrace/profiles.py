"""Source profiles: :class:`SourceProfile` (a density and its exact total) with :data:`UNIFORM_DISK`,
:data:`GAUSSIAN` and :data:`HI_DISK`, and the generic jitted many-draw evaluator of a profile
(:func:`batched_mu`, compiled once per profile in ``_MU_FUNCS``).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..hi.disk import projected_surface_density


class SourceProfile(NamedTuple):
    """A source model: ``density(bx, by, params)`` (per arcsec^2) and its exact ``total(params)``."""

    density: Callable
    total: Callable


def _uniform_disk_density(bx, by, p):
    r2 = (bx - p["x0"]) ** 2 + (by - p["y0"]) ** 2
    return jnp.where(r2 < p["radius"] ** 2, p["amplitude"], 0.0)


#: uniform disk of radius ``radius`` (arcsec) and surface brightness ``amplitude``: exact SIS solutions
UNIFORM_DISK = SourceProfile(_uniform_disk_density, lambda p: p["amplitude"] * jnp.pi * p["radius"] ** 2)


def _gaussian_density(bx, by, p):
    r2 = (bx - p["x0"]) ** 2 + (by - p["y0"]) ** 2
    return p["flux"] / (2 * jnp.pi * p["sigma"] ** 2) * jnp.exp(-0.5 * r2 / p["sigma"] ** 2)


#: circular Gaussian of total ``flux`` and width ``sigma`` (arcsec): compact-source tests
GAUSSIAN = SourceProfile(_gaussian_density, lambda p: p["flux"])


def _hi_disk_density(bx, by, p):
    return projected_surface_density(bx, by, p["x0"], p["y0"], p["r_d_arcsec"], p["r_c"], p["mass"],
                                     p["inc_rad"], p["pa_rad"])


#: the Obreschkow et al. 2009 HI disk (hi.disk), normalised so its integral is ``mass``
HI_DISK = SourceProfile(_hi_disk_density, lambda p: p["mass"])


_MU_FUNCS: dict = {}


def batched_mu(profile: SourceProfile):
    """The jitted many-draw mu of ``profile``: ``fn(x, y, w, params)`` sums w * density over the rays (x, y arcsec,
    w arcsec^2) for each draw of ``params`` (a dict of arrays with a leading draw axis) over the profile's total."""
    fn = _MU_FUNCS.get(profile)
    if fn is None:
        # lax.map (one fused reduction per draw) beats vmap's (draws, rays) blocks on CPU caches
        fn = jax.jit(lambda x, y, w, p: jax.lax.map(
            lambda q: jnp.sum(w * profile.density(x, y, q)) / profile.total(q), p))
        _MU_FUNCS[profile] = fn
    return fn
