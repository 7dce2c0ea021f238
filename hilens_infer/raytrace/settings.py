"""Accuracy settings of the ray tracer: :class:`GridSettings` (pixel, supersampling, search box, region
growth, adaptive refinement, HI-disk tail and the pixel-level rules of simulations).

"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..hi.disk import Q_MIN
from ..validate import in_range


@dataclass(frozen=True)
class GridSettings:
    """Accuracy settings of the ray tracer (defaults meet 0.2 % on the Obreschkow disk; see tests).

    pixel_arcsec: image-plane pixel; supersample: sub-rays per pixel per axis (pixel-centre method
    on sub-pixels); coarse_pixel_arcsec: cell of the region search (rounded to a multiple of the
    pixel); search_half_size_arcsec: half-size of the square searched for images, centred on
    ``search_centre_arcsec`` (the lens frame's origin by default); converge_tol: relative change of
    the in-circle ray count at which region growth stops; refine_factor / refine_size_arcsec:
    adaptive refinement of pixels on critical curves or with source-plane footprints larger than
    refine_size_arcsec (None: 1/4 of the source radius' natural scale given to the builder);
    tail_fraction: mass fraction of an HI disk left outside the traced circle; min_pixels_per_rd,
    min_pixels_per_thickness: the HI-disk resolution rules of :meth:`pixel_levels` (pixels per r_d and
    per q r_d); max_pixel_arcsec: the coarsest pixel a simulation (many draws, :meth:`pixel_levels`) may trace an
    HI disk that it resolves on (None: never coarser than pixel_arcsec; single disks and images keep
    pixel_arcsec). 0.4" pixels on log M_HI 10-11 disks agree with converged references to <= 3.8e-4
    (0.8": up to 1.5e-3 next to a caustic; docs/architecture.md).
    """

    pixel_arcsec: float = 0.2
    supersample: int = 1
    coarse_pixel_arcsec: float = 1.0
    search_half_size_arcsec: float = 100.0
    search_centre_arcsec: tuple[float, float] = (0.0, 0.0)
    converge_tol: float = 1e-6
    max_grow: int = 20
    refine_factor: int = 2
    refine_size_arcsec: float | None = None
    refine: bool = True
    tail_fraction: float = 1e-4
    min_pixels_per_rd: float = 2.0
    min_pixels_per_thickness: float = 0.5
    max_pixel_arcsec: float | None = 0.4

    def __post_init__(self):
        in_range("pixel_arcsec", self.pixel_arcsec, 0, None, lo_open=True, unit="arcsec")
        in_range("coarse_pixel_arcsec", self.coarse_pixel_arcsec, 0, None, lo_open=True, unit="arcsec")
        if self.pixel_arcsec > self.coarse_pixel_arcsec:   # name the pixel (what a user sets), not the search cell
            raise InputError(f"pixel_arcsec (the CLI's --pixel) must be <= coarse_pixel_arcsec = "
                             f"{self.coarse_pixel_arcsec:g} arcsec (the cell of the image search), got "
                             f"{self.pixel_arcsec:g}")
        in_range("search_half_size_arcsec", self.search_half_size_arcsec, 0, None, lo_open=True, unit="arcsec")
        if int(self.supersample) != self.supersample or self.supersample < 1:
            raise InputError(f"supersample must be a positive integer, got {self.supersample!r}")
        if int(self.refine_factor) != self.refine_factor or self.refine_factor < 1:
            raise InputError(f"refine_factor must be a positive integer, got {self.refine_factor!r}")
        in_range("converge_tol", self.converge_tol, 0, 1, lo_open=True)
        in_range("tail_fraction", self.tail_fraction, 0, 0.01, lo_open=True)
        in_range("min_pixels_per_rd", self.min_pixels_per_rd, 0, None)
        in_range("min_pixels_per_thickness", self.min_pixels_per_thickness, 0, None)
        if self.max_pixel_arcsec is not None:
            in_range("max_pixel_arcsec", self.max_pixel_arcsec, self.pixel_arcsec, None, unit="arcsec")

    def _resolves(self, rd, q, p):
        """Both rules of :meth:`pixel_levels` at pixel ``p`` (arrays)."""
        ok = np.ones(np.broadcast(rd, q, p).shape, bool)
        if self.min_pixels_per_rd > 0:
            ok &= rd / p >= self.min_pixels_per_rd
        if self.min_pixels_per_thickness > 0:
            ok &= q * rd / p >= self.min_pixels_per_thickness
        return ok

    @property
    def coarsest_level(self) -> int:
        """The lowest pixel level (<= 0): ``pixel_arcsec`` doubled up to ``max_pixel_arcsec``."""
        k = 0
        while self.max_pixel_arcsec is not None and self.pixel_arcsec * 2.0 ** (1 - k) <= self.max_pixel_arcsec:
            k -= 1
        return k

    def pixel_levels(self, r_d_arcsec, q=1.0, coarsen: bool = True) -> np.ndarray:
        """Pixel level k of disks of scale length ``r_d_arcsec`` [arcsec] and projected axis ratio ``q`` = cos i
        (floored at hi.disk.Q_MIN): level k has pixel ``pixel_arcsec / 2**k``. Disks that ``pixel_arcsec``
        does not resolve get the first halving that does (k > 0); with ``coarsen``, disks it resolves get the
        coarsest pixel up to ``max_pixel_arcsec`` that still does (k <= 0), else k = 0. Resolving: r_d / p >= min_pixels_per_rd and
        q r_d / p >= min_pixels_per_thickness. Vectorised over r_d and q (int array of their broadcast shape).
        """
        rd = np.asarray(r_d_arcsec, float)
        qq = np.maximum(np.asarray(q, float), Q_MIN)
        k = np.zeros(np.broadcast(rd, qq).shape, dtype=int)
        p = np.full(k.shape, float(self.pixel_arcsec))
        for _ in range(80):  # halving in floating point, exactly as the pixel of each level is formed
            bad = ~self._resolves(rd, qq, p)
            if not bad.any():
                break
            p = np.where(bad, 0.5 * p, p)
            k = k + bad
        up = (k == 0) & coarsen
        for _ in range(-self.coarsest_level if coarsen else 0):  # doubling while the doubled pixel still resolves the disk
            up &= self._resolves(rd, qq, 2.0 * p)
            if not up.any():
                break
            p = np.where(up, 2.0 * p, p)
            k = k - up
        return k

    def at_level(self, k: int) -> "GridSettings":
        """These settings with the pixel of level ``k`` (``pixel_arcsec / 2**k``; the coarse search cell at least
        one pixel)."""
        if k == 0:
            return self
        p = self.pixel_arcsec / 2.0 ** int(k)
        return dataclasses.replace(self, pixel_arcsec=p, coarse_pixel_arcsec=max(self.coarse_pixel_arcsec, p))

    def for_disk(self, r_d_min_arcsec: float, q_min: float = 1.0) -> "GridSettings":
        """These settings with the pixel halved until it resolves the smallest disk (:meth:`pixel_levels`
        without coarsening: an explicit pixel is never made coarser for a single disk or image).

        ``r_d_min_arcsec``: smallest scale length (arcsec); ``q_min``: smallest projected axis ratio
        cos i of the disks (floored at hi.disk.Q_MIN). Requires r_d / p >= min_pixels_per_rd and
        q r_d / p >= min_pixels_per_thickness.
        """
        return self.at_level(int(self.pixel_levels(r_d_min_arcsec, q_min, coarsen=False)))

    def describe(self) -> dict:
        """Settings as a flat dict (for metadata and FITS headers)."""
        d = dataclasses.asdict(self)
        d["search_centre_arcsec"] = list(self.search_centre_arcsec)
        return d


#: ray-tracer settings of the demo, the notebooks' quick mode and the calibration tests: the default
#: GridSettings except that nearly edge-on disks need only 1/8 of a pixel across their projected scale
#: length cos(i) r_d instead of 1/2 (``min_pixels_per_thickness``), so draws with cos i < 1/4 are traced on
#: pixels up to 4x coarser than the default. Calibration studies are unaffected because the simulations and
#: the fresh mocks share the settings. Measured against the default for the demo source at i = 85-89 deg
#: (log M_HI 8.2 and 9.8): |d mu| / mu <= 0.19 %; next to a caustic cusp of the SIE + shear test lens at
#: i = 80-90 deg (log M_HI 9) it reaches 1.4 %, and 3.3 % for an SIS's image at i = 86.5 deg
#: (tests/calibration/test_calibration.py), so it is not the default.
FAST_GRID_SETTINGS = GridSettings(min_pixels_per_thickness=0.125)
