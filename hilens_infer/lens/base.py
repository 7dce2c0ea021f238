"""The interface every lens model satisfies.

Conventions (docs/architecture.md):

* positions are arcsec offsets (x East, y North) in the model's own :class:`~hilens_infer.sky.SkyFrame`;
* ``deflection_arcsec`` returns the deflection scaled to D_LS/D_S = 1 (as the HFF maps and
  Lenstool store it), components (East, North), so that for a single plane
  beta = theta - (D_LS/D_S) alpha (METHOD.md, lens equation);
* ``source_positions`` applies the full lens equation for a source redshift (models with
  several planes override it with the recursive multi-plane equation);
* arrays in, JAX arrays out; evaluation must be jit-able (no Python control flow on values).

Optional capabilities (a model may define them; the helpers here give the default for one that does not):

* ``footprint()`` -> (xmin, xmax, ymin, ymax) arcsec or None: :func:`model_footprint` (default None, defined
  everywhere);
* ``fingerprint()`` -> a JSON-able dict of the numbers the model evaluates to (cache keys):
  :func:`model_fingerprint` (no default: a model without one cannot be cached);
* ``cosmology`` (the model's own, e.g. a Lenstool file's ``cosmologie``): :func:`model_cosmology` (default:
  the fallback each caller states);
* ``slow_to_evaluate`` (class attribute, True for models worth tabulating: Lenstool, multi-plane):
  :func:`is_slow` (default False);
* ``linear_efficiency(z_source, cosmology)`` (single-plane identity source_positions = theta - eff * deflection,
  see :func:`single_plane_efficiency`), ``effective_deflection_arcsec(x, y, z_source, cosmology)``,
  ``source_positions_compiled`` (True when ``source_positions`` needs no ``jax.jit`` around it): looked up with
  ``getattr(model, name, None)``, absent by default.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..sky import SkyFrame


@runtime_checkable
class LensModel(Protocol):
    """What the ray tracer needs of a lens model."""

    name: str
    z_lens: float
    frame: SkyFrame

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) in arcsec for D_LS/D_S = 1 at frame offsets (arcsec)."""

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Source-plane positions (arcsec, frame offsets) of image-plane positions for a source at ``z_source``."""

    def footprint(self):
        """(xmin, xmax, ymin, ymax) in arcsec where the model is defined, or None if everywhere."""


def model_footprint(model):
    """The model's ``footprint()`` ((xmin, xmax, ymin, ymax) arcsec, frame offsets), or None (defined everywhere)
    for a model without one."""
    fp = getattr(model, "footprint", None)
    return fp() if callable(fp) else None


def is_slow(model) -> bool:
    """True for a model whose class says it is slow to evaluate (``slow_to_evaluate``: Lenstool and multi-plane
    models, worth tabulating), else False."""
    return bool(getattr(model, "slow_to_evaluate", False))


def model_cosmology(model, fallback: Cosmology) -> Cosmology:
    """The cosmology of ``model``'s own distances (``model.cosmology``, e.g. a Lenstool file's ``cosmologie``
    block), else ``fallback``: each caller states its fallback (the CLI: Planck 2015; image scoring: flat
    LCDM H0 = 70, Om = 0.3, as the HFF map teams)."""
    return getattr(model, "cosmology", None) or fallback


def canonical_form(v):
    """JSON-able canonical form of astropy quantities, NumPy scalars/arrays, classes (cache keys)."""
    if hasattr(v, "unit") and hasattr(v, "value"):           # astropy Quantity
        return {"value": canonical_form(np.asarray(v.value).tolist()), "unit": str(v.unit)}
    if isinstance(v, type):
        return f"{v.__module__}.{v.__qualname__}"
    if isinstance(v, np.ndarray):
        return canonical_form(v.tolist())
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [canonical_form(u) for u in v]
    if isinstance(v, dict):
        return {str(k): canonical_form(u) for k, u in v.items()}
    return v


def cosmology_fingerprint(cosmo: Cosmology | None):
    """Canonical description of a :class:`Cosmology`: astropy class and every parameter (no metadata).

    H0 in km/s/Mpc, Tcmb0 in K, m_nu in eV (as astropy stores them); ``None`` stays ``None``.
    """
    if cosmo is None:
        return None
    c = getattr(cosmo, "astropy_cosmology", cosmo)
    d = dict(c.to_format("mapping"))
    d.pop("meta", None)
    d.pop("name", None)
    return canonical_form(d)


def model_fingerprint(model) -> dict:
    """Canonical description of the numbers a lens model evaluates to (the model part of a cache key): its
    ``fingerprint()`` in :func:`canonical_form`. A model without one raises :class:`InputError` (it cannot be
    cached safely)."""
    fp = getattr(model, "fingerprint", None)
    if callable(fp):
        return canonical_form(fp())
    raise InputError(f"cannot cache a {type(model).__name__} ({getattr(model, 'name', '?')}): it has no "
                     f"fingerprint() describing its numbers")


def check_source_behind(z_lens: float, z_source: float) -> None:
    """Raise :class:`InputError` unless the source lies behind the lens."""
    if not (z_source > z_lens):
        raise InputError(f"source redshift z={z_source!r} must be larger than the lens redshift z_lens={z_lens!r}")


def ray_shoot_single_plane(model, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
    """Single-plane lens equation beta = theta - (D_LS/D_S) alpha(theta) (METHOD.md), arcsec."""
    check_source_behind(model.z_lens, z_source)
    cosmo = cosmology or default_cosmology()
    eff = float(cosmo.lens_efficiency(model.z_lens, z_source))
    x = jnp.asarray(x_arcsec, dtype=jnp.float64)
    y = jnp.asarray(y_arcsec, dtype=jnp.float64)
    ax, ay = model.deflection_arcsec(x, y)
    return x - eff * ax, y - eff * ay


def single_plane_efficiency(model, z_source: float, cosmology: Cosmology | None = None) -> float:
    """D_LS/D_S of a single-plane model, for which source_positions = theta - eff * deflection_arcsec exactly.

    Models that satisfy this identity expose it as ``linear_efficiency(z_source, cosmology)``; the ray
    tracer then memoises their deflections on its pixel lattice and reuses them for every source
    and redshift. Multi-plane models do not have the method (or return None).
    """
    check_source_behind(model.z_lens, z_source)
    cosmo = cosmology or default_cosmology()
    return float(cosmo.lens_efficiency(model.z_lens, z_source))
