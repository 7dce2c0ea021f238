"""The one internal sky frame: arcsec offsets East (x) and North (y) of a reference RA/Dec.

The projection is gnomonic (TAN), the FITS standard for small fields (Calabretta & Greisen 2002,
A&A 395, 1077, Eqs. 54-55 for the TAN projection). Readers of other frames (Lenstool's relative
coordinates, FITS pixel grids, catalogue RA/Dec) convert at their boundary through this module.

Note the handedness: +x is East, i.e. towards *increasing* RA, which is to the *left* on a
North-up image. Lenstool and the HFF maps use +x West; their readers flip the sign.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from astropy.wcs import WCS

from .constants import ARCSEC_PER_RAD
from .errors import FileFormatError, InputError
from .validate import in_range


def _xp(*arrays):
    """jax.numpy if any input is a JAX array or tracer (so conversions stay differentiable), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


@dataclass(frozen=True)
class SkyFrame:
    """A tangent-plane frame about (ra0_deg, dec0_deg); offsets in arcsec East/North."""

    ra0_deg: float
    dec0_deg: float

    def __post_init__(self):
        in_range("ra0_deg", self.ra0_deg, -360.0, 360.0, unit="deg")
        in_range("dec0_deg", self.dec0_deg, -90.0, 90.0, unit="deg")

    def to_offsets(self, ra_deg, dec_deg):
        """(RA, Dec) in degrees -> (x_east, y_north) arcsec offsets (gnomonic projection).

        NumPy in, NumPy out; JAX arrays (or tracers) in, JAX out, so the conversion can sit
        inside jitted and differentiated lens equations.
        """
        xp = _xp(ra_deg, dec_deg)
        ra = xp.deg2rad(xp.asarray(ra_deg, dtype=float))
        dec = xp.deg2rad(xp.asarray(dec_deg, dtype=float))
        ra0 = np.deg2rad(self.ra0_deg)
        dec0 = np.deg2rad(self.dec0_deg)
        dra = ra - ra0
        cosc = np.sin(dec0) * xp.sin(dec) + np.cos(dec0) * xp.cos(dec) * xp.cos(dra)
        if xp is np and np.any(cosc <= 0):
            raise InputError("position more than 90 deg from the frame's reference point")
        xi = xp.cos(dec) * xp.sin(dra) / cosc
        eta = (np.cos(dec0) * xp.sin(dec) - np.sin(dec0) * xp.cos(dec) * xp.cos(dra)) / cosc
        return xi * ARCSEC_PER_RAD, eta * ARCSEC_PER_RAD

    def to_radec(self, x_arcsec, y_arcsec):
        """(x_east, y_north) arcsec offsets -> (RA, Dec) in degrees (inverse gnomonic projection).

        Same NumPy/JAX behaviour as :meth:`to_offsets`; RA is wrapped to [0, 360).
        """
        xp = _xp(x_arcsec, y_arcsec)
        xi = xp.asarray(x_arcsec, dtype=float) / ARCSEC_PER_RAD
        eta = xp.asarray(y_arcsec, dtype=float) / ARCSEC_PER_RAD
        ra0 = np.deg2rad(self.ra0_deg)
        dec0 = np.deg2rad(self.dec0_deg)
        denom = np.cos(dec0) - eta * np.sin(dec0)
        ra = ra0 + xp.arctan2(xi, denom)
        dec = xp.arctan2(np.sin(dec0) + eta * np.cos(dec0), xp.hypot(xi, denom))
        return xp.mod(xp.rad2deg(ra), 360.0), xp.rad2deg(dec)

    def grid_wcs(self, nx: int, ny: int, pixel_arcsec: float, centre_x_arcsec: float = 0.0,
                 centre_y_arcsec: float = 0.0) -> WCS:
        """A North-up, East-left TAN WCS for an ``nx`` x ``ny`` grid centred on a frame offset.

        The grid's pixel (i, j) (0-based, FITS axis 1 = i) has offsets
        x = centre_x - (i - (nx-1)/2) * pixel, y = centre_y + (j - (ny-1)/2) * pixel, i.e. the
        WCS reference point is the frame's reference and CRPIX places the grid on it exactly.
        """
        in_range("pixel_arcsec", pixel_arcsec, 0, None, lo_open=True, unit="arcsec")
        w = WCS(naxis=2)
        w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        w.wcs.cunit = ["deg", "deg"]
        w.wcs.crval = [self.ra0_deg, self.dec0_deg]
        w.wcs.cdelt = [-pixel_arcsec / 3600.0, pixel_arcsec / 3600.0]
        # FITS pixels are 1-based; pixel i (0-based) sits at offset x_i; frame origin at crpix
        w.wcs.crpix = [(nx - 1) / 2.0 + 1.0 + centre_x_arcsec / pixel_arcsec,
                       (ny - 1) / 2.0 + 1.0 - centre_y_arcsec / pixel_arcsec]
        w.wcs.radesys = "ICRS"
        w.wcs.equinox = 2000.0
        w.pixel_shape = (nx, ny)
        return w

    def pixel_to_offsets(self, wcs: WCS, px, py):
        """0-based FITS pixel coordinates (axis 1, axis 2) of ``wcs`` -> frame offsets in arcsec."""
        ra, dec = wcs.all_pix2world(np.asarray(px, dtype=float), np.asarray(py, dtype=float), 0)
        return self.to_offsets(ra, dec)

    def offsets_to_pixel(self, wcs: WCS, x_arcsec, y_arcsec):
        """Frame offsets in arcsec -> 0-based FITS pixel coordinates of ``wcs``."""
        ra, dec = self.to_radec(x_arcsec, y_arcsec)
        return wcs.all_world2pix(ra, dec, 0)


def celestial_wcs(header, path="<header>") -> WCS:
    """The celestial WCS of a FITS header, or a :class:`FileFormatError` naming ``path``."""
    try:
        w = WCS(header)
    except Exception as exc:  # astropy raises several types for broken headers
        raise FileFormatError(path, f"invalid WCS: {exc}") from None
    if not w.has_celestial or w.naxis < 2:
        raise FileFormatError(path, "no celestial WCS (expected RA/Dec axes, e.g. CTYPE1='RA---TAN')")
    return w.celestial
