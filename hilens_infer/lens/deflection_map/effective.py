"""The effective single-plane deflection of a multi-plane model for one source redshift.

Holds :class:`EffectiveDeflectionLens`, a ``LensModel`` wrapper whose deflection is the effective
multi-plane deflection scaled to D_LS/D_S = 1 of the main plane, so that ``export.write_hff_maps``
(``hilens lens export --z-source``) can write it.
"""
from __future__ import annotations

from ...cosmology import Cosmology, default_cosmology
from ...errors import InputError
from ...validate import in_range
from ..base import model_cosmology, ray_shoot_single_plane


class EffectiveDeflectionLens:
    """The single-plane equivalent of a multi-plane model for one source redshift (for exports).

    A model with several lens planes (e.g. Abell 370, CATS v4) has no source-independent
    D_LS/D_S = 1 deflection map. For one source redshift ``z_source`` its effective deflection

        alpha_eff(theta) = (theta - beta(theta; z_source)) / (D_LS/D_S)(z_main, z_source)

    (``model.effective_deflection_arcsec``; z_main = ``model.z_lens``, the main plane) is a map
    scaled to D_LS/D_S = 1 *of the main plane*: beta = theta - (D_LS/D_S)(z_main, z) alpha_eff
    reproduces the multi-plane source positions exactly at z = z_source, and only approximately at
    other redshifts. This object is a ``LensModel`` whose ``deflection_arcsec`` is alpha_eff (arcsec,
    East/North, internal frame), so :func:`write_hff_maps` can write it. ``cosmology``: that of the
    distance ratios (default: the model's own, else Planck 2015).
    """

    def __init__(self, model, z_source: float, cosmology: Cosmology | None = None):
        if not hasattr(model, "effective_deflection_arcsec"):
            raise InputError(f"{getattr(model, 'name', model)!r} has no effective_deflection_arcsec "
                             f"(not a multi-plane model)")
        self.model = model
        self.z_source = float(in_range("z_source", z_source, float(model.z_lens), None, lo_open=True))
        # the model's own distances, else Planck 2015
        self.cosmology = cosmology or model_cosmology(model, fallback=default_cosmology())
        self.z_lens = float(model.z_lens)
        self.frame = model.frame
        self.name = f"{model.name} (effective, z_s={self.z_source:g})"
        self.efficiency = float(self.cosmology.lens_efficiency(self.z_lens, self.z_source))

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """alpha_eff (East, North) in arcsec, D_LS/D_S = 1 of the main plane, at frame offsets (arcsec)."""
        return self.model.effective_deflection_arcsec(x_arcsec, y_arcsec, self.z_source, self.cosmology)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """beta = theta - (D_LS/D_S)(z_main, z_source) alpha_eff: exact only at this object's ``z_source``."""
        return ray_shoot_single_plane(self, x_arcsec, y_arcsec, z_source, cosmology or self.cosmology)

    def footprint(self):
        """The model's footprint."""
        return self.model.footprint()
