"""One HI disk, end to end: :func:`magnify_hi_disk` (validate, size and build the grid, mu_HI, flux) and
its :class:`MagnifyResult` (summary dict, lensed image with WCS, FITS output).

Top layer of the package.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..hi.disk import HIDisk
from ..lens.base import check_source_behind
from ..validate import source_redshift
from .grid import SourcePlaneGrid, build_source_plane_grid
from .hidisk import hi_disk_params, hi_disk_radius_arcsec
from .profiles import HI_DISK
from .settings import GridSettings


@dataclass
class MagnifyResult:
    """The outcome of :func:`magnify_hi_disk`: total HI magnification, flux and the products."""

    mu: float
    flux_jyhz: float
    log_mhi: float
    z: float
    r_d_kpc: float
    source_x_arcsec: float
    source_y_arcsec: float
    grid: SourcePlaneGrid
    params: dict
    flux_per_mass: float  # Jy Hz per Msun: 1 / (49.7 D_L^2)

    def to_dict(self) -> dict:
        """JSON-ready summary (``mu``, ``flux_jyhz``, ``log_mhi``, ``z`` and grid settings)."""
        return {"mu": self.mu, "flux_jyhz": self.flux_jyhz, "log_mhi": self.log_mhi, "z": self.z,
                "r_d_kpc": self.r_d_kpc, "source_x_arcsec": self.source_x_arcsec,
                "source_y_arcsec": self.source_y_arcsec, "n_pixels": self.grid.n_pixels, "n_rays": self.grid.n_rays,
                "grid": self.grid.settings.describe(), "lens": self.grid.lens_name}

    def lensed_image(self):
        """(image[ny, nx] in Jy Hz / arcsec^2, astropy WCS) of the lensed HI disk, North up, East left."""
        img, cx, cy = self.grid.image(HI_DISK, self.params)
        ny, nx = img.shape
        w = self.grid.frame.grid_wcs(nx, ny, self.grid.pixel_arcsec, cx, cy)
        return img * self.flux_per_mass, w

    def write_image(self, path) -> None:
        """Write the lensed image as FITS (Jy Hz / arcsec^2, celestial WCS, provenance in the header)."""
        from astropy.io import fits

        img, w = self.lensed_image()
        hdr = w.to_header()
        hdr["BUNIT"] = ("Jy Hz / arcsec2", "lensed HI surface brightness")
        hdr["MU_HI"] = (self.mu, "total HI magnification")
        hdr["FLUX"] = (self.flux_jyhz, "lensed HI flux [Jy Hz]")
        hdr["LOGMHI"] = (self.log_mhi, "log10 intrinsic M_HI [Msun]")
        hdr["ZSOURCE"] = (self.z, "source redshift")
        hdr["LENS"] = str(self.grid.lens_name)[:68]
        hdr["PIXSUB"] = (self.grid.settings.supersample, "sub-rays per pixel per axis")
        fits.PrimaryHDU(data=img.astype(np.float64), header=hdr).writeto(path, overwrite=True)


def magnify_hi_disk(lens, source_x_arcsec: float, source_y_arcsec: float, z_source: float, log_mhi: float,
                    inc_deg: float, pa_deg: float, r_c: float = float(np.exp(-0.1)),
                    settings: GridSettings | None = None, cosmology: Cosmology | None = None,
                    log_dhi_offset: float = 0.0) -> MagnifyResult:
    """Lensed image, mu_HI and flux of one Obreschkow HI disk behind ``lens``.

    Source position in the lens frame (arcsec East/North); ``z_source``; log10 M_HI/Msun;
    inclination (deg, 0 = face on); PA of the projected major axis (deg East of North); R_c
    (default exp(-0.1), the median of METHOD.md's prior). ``cosmology`` (default Planck15) gives
    D_LS/D_S, angular scales and D_L.
    """
    HIDisk(log_mhi=log_mhi, r_c=r_c, inc_deg=inc_deg, pa_deg=pa_deg)  # validates, names bad parameters
    source_redshift("z_source", z_source)
    check_source_behind(lens.z_lens, z_source)
    cosmo = cosmology or default_cosmology()
    p = hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, source_x_arcsec, source_y_arcsec, z_source, cosmo,
                       log_dhi_offset)
    st = (settings or GridSettings()).for_disk(float(p["r_d_arcsec"]), float(np.cos(np.deg2rad(inc_deg))))
    radius = hi_disk_radius_arcsec(float(p["r_d_arcsec"]), st.tail_fraction)
    grid = build_source_plane_grid(lens, z_source, (source_x_arcsec, source_y_arcsec), radius, st, cosmo)
    mu = float(grid.magnification(HI_DISK, p))
    fpm = 1.0 / float(cosmo.hi_mass_per_flux(z_source))
    kpa = float(cosmo.kpc_per_arcsec(z_source))
    return MagnifyResult(mu=mu, flux_jyhz=mu * 10**log_mhi * fpm, log_mhi=float(log_mhi), z=float(z_source),
                         r_d_kpc=float(p["r_d_arcsec"]) * kpa, source_x_arcsec=float(source_x_arcsec),
                         source_y_arcsec=float(source_y_arcsec), grid=grid, params=p, flux_per_mass=fpm)
