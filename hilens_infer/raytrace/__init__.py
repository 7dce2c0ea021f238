"""Ray tracing: image-plane grids, the pixel-centre method, magnification, lensed images, image finding.

The method (METHOD.md, "Lensing"): surface brightness is conserved, so the lensed image is the
source profile evaluated at the source-plane position beta(theta) of each image-plane ray, and

    mu = (integral of the lensed image over the image plane) / (integral of the source).

Design for speed: the source-plane positions of a fixed set of image-plane rays depend only on
(lens, z_source). :func:`build_source_plane_grid` computes them once, for a region sized
automatically to hold every image of a source-plane circle; after that a draw of the disk costs
only a surface-density evaluation per ray (:meth:`SourcePlaneGrid.magnifications`; many draws of an
HI disk go through the sorted :class:`RayTable`).

Submodules, lowest layer first:

- ``settings``: :class:`GridSettings`, the accuracy settings and pixel-level rules, and the
  :data:`FAST_GRID_SETTINGS` preset;
- ``tracer``: compiled ray shooters cached per lens, :func:`warm_up_tracer`, the cached coarse search lattice;
- ``profiles``: :class:`SourceProfile`, :data:`UNIFORM_DISK`, :data:`GAUSSIAN`, :data:`HI_DISK`;
- ``hidisk``: :func:`hi_disk_radius_arcsec`, :func:`hi_disk_params`;
- ``raytable``: :class:`RayTable` (many draws of one HI disk, built from ray arrays), :func:`warm_up`;
- ``grid``: :class:`SourcePlaneGrid` and :func:`build_source_plane_grid` (grid construction described there);
- ``imagefinding``: :func:`point_magnification`, :func:`find_images`;
- ``magnify``: :func:`magnify_hi_disk` and :class:`MagnifyResult` (one HI disk end to end);
- ``spectrum``: the 21-cm line from the same rays (:func:`hi_disk_spectrum`, :class:`LensedSpectrum`,
  :class:`ChannelGrid`, :func:`profile_statistics`).
"""
from __future__ import annotations

from .settings import FAST_GRID_SETTINGS, GridSettings
from .tracer import warm_up_tracer
from .profiles import GAUSSIAN, HI_DISK, UNIFORM_DISK, SourceProfile
from .hidisk import hi_disk_params, hi_disk_radius_arcsec
from .raytable import RayTable, warm_up
from .grid import SourcePlaneGrid, build_source_plane_grid
from .imagefinding import find_images, point_magnification
from .magnify import MagnifyResult, magnify_hi_disk
from .spectrum import ChannelGrid, LensedSpectrum, LineProfile, channel_grid, hi_disk_spectrum, profile_statistics

__all__ = [
    "GridSettings", "FAST_GRID_SETTINGS", "warm_up_tracer", "SourceProfile", "UNIFORM_DISK", "GAUSSIAN", "HI_DISK",
    "hi_disk_radius_arcsec", "hi_disk_params", "RayTable", "warm_up", "SourcePlaneGrid",
    "build_source_plane_grid", "point_magnification", "find_images", "MagnifyResult", "magnify_hi_disk",
    "ChannelGrid", "LensedSpectrum", "LineProfile", "channel_grid", "hi_disk_spectrum", "profile_statistics",
]
