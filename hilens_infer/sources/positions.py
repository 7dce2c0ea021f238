"""Source-plane positions: image positions ray traced through a lens model, footprint checks, and the
position of a multiple-image system (the mean of its ray-traced image centroids).

Lens equation beta = theta - (D_LS/D_S) alpha(theta) (METHOD.md; multi-plane models use their own
recursion); distances of the ``cosmology`` passed, default Planck 2015.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import FootprintError, InputError
from ..lens import ImageCatalogue
from ..lens.lenstool import read_image_catalogue
from ..lens.base import check_source_behind, model_footprint
from ..lens.registry import load_lens

__all__ = ["check_in_footprint", "trace_to_source_plane", "DerivedPosition", "derive_source_position"]


def check_in_footprint(lens, x_arcsec, y_arcsec, what: str = "position") -> None:
    """Raise :class:`FootprintError` if any (x, y) [arcsec, lens frame] lies outside ``lens.footprint()``."""
    fp = model_footprint(lens)
    if fp is None:
        return
    xmin, xmax, ymin, ymax = (float(v) for v in fp)
    x = np.asarray(x_arcsec, dtype=float)
    y = np.asarray(y_arcsec, dtype=float)
    bad = ~((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise FootprintError(f"{what}: ({x[i]:.2f}, {y[i]:.2f}) arcsec lies outside the footprint of lens model "
                             f"{getattr(lens, 'name', '?')} (x in [{xmin:.1f}, {xmax:.1f}], y in [{ymin:.1f}, "
                             f"{ymax:.1f}] arcsec about its reference point)")


def trace_to_source_plane(lens, ra_deg, dec_deg, z: float, cosmology: Cosmology | None = None,
                          what: str = "images") -> np.ndarray:
    """Source-plane positions (n, 2) [arcsec, lens frame] of image positions (RA, Dec deg) at redshift ``z``.

    Lens equation beta = theta - (D_LS/D_S) alpha(theta) (METHOD.md; multi-plane models use their own
    recursion) with ``cosmology`` (default Planck 2015, METHOD.md) passed explicitly to the model.
    """
    check_source_behind(float(lens.z_lens), float(z))
    cosmo = cosmology or default_cosmology()
    x, y = lens.frame.to_offsets(np.atleast_1d(np.asarray(ra_deg, float)), np.atleast_1d(np.asarray(dec_deg, float)))
    check_in_footprint(lens, x, y, what)
    bx, by = lens.source_positions(np.asarray(x), np.asarray(y), float(z), cosmo)
    out = np.stack([np.asarray(bx, dtype=float), np.asarray(by, dtype=float)], axis=1)
    if not np.all(np.isfinite(out)):
        raise FootprintError(f"{what}: the lens model {getattr(lens, 'name', '?')} returned non-finite source "
                             f"positions (outside its footprint?)")
    return out


@dataclass(frozen=True)
class DerivedPosition:
    """A source-plane position derived from multiple images (see :func:`derive_source_position`).

    ``ra_deg``, ``dec_deg``: the mean source-plane position as RA/Dec [deg]; ``x_arcsec``, ``y_arcsec``:
    the same in the lens frame [arcsec]; ``image_ids`` and ``image_radec`` (n, 2) [deg] the images used;
    ``traced`` (n, 2) their source-plane positions [arcsec]; ``rms_arcsec`` their rms distance from
    the mean; ``lens_name``, ``z``.
    """

    ra_deg: float
    dec_deg: float
    x_arcsec: float
    y_arcsec: float
    image_ids: tuple
    image_radec: np.ndarray
    traced: np.ndarray
    rms_arcsec: float
    lens_name: str
    z: float


def derive_source_position(model, catalogue, system_id, z: float, image_ids: Sequence[str] | None = None,
                           cosmology: Cosmology | None = None) -> DerivedPosition:
    """Source position of a multiple-image system: the mean of its ray-traced image centroids.

    ``model``: a LensModel or a spec for :func:`~hilens_infer.lens.registry.load_lens` (e.g. a
    ``best.par`` path); ``catalogue``: a Lenstool image catalogue path (``mul_*.cat``) or an
    :class:`~hilens_infer.lens.lenstool.ImageCatalogue`; ``system_id``: the system label (``"2"``);
    ``z``: source redshift used for the tracing; ``image_ids``: which images (default all
    non-excluded images of the system). Each image centroid theta_i maps to beta_i by the lens
    equation (METHOD.md, ``cosmology`` default Planck 2015); the position is mean_i beta_i in the
    lens frame, converted to RA/Dec with the model's frame.
    """
    lens = load_lens(model) if isinstance(model, (str, os.PathLike)) else model
    cat = catalogue if isinstance(catalogue, ImageCatalogue) else read_image_catalogue(catalogue)
    systems = cat.systems()
    sid = str(system_id).rstrip(".")
    if sid not in systems:
        raise InputError(f"system {system_id!r} is not in {cat.path} (systems: {', '.join(systems)})")
    ims = systems[sid]
    if image_ids is not None:
        want = [str(i) for i in image_ids]
        byid = {im.id: im for im in ims}
        miss = [i for i in want if i not in byid]
        if miss:
            raise InputError(f"images {', '.join(miss)} are not (non-excluded) images of system {sid} in {cat.path} "
                             f"(it has {', '.join(byid)})")
        ims = [byid[i] for i in want]
    radec = np.array([[im.ra_deg, im.dec_deg] for im in ims], dtype=float)
    traced = trace_to_source_plane(lens, radec[:, 0], radec[:, 1], z, cosmology, what=f"system {sid} images")
    x, y = traced.mean(axis=0)
    ra, dec = lens.frame.to_radec(float(x), float(y))
    rms = float(np.sqrt(np.mean(np.sum((traced - traced.mean(axis=0)) ** 2, axis=1))))
    return DerivedPosition(ra_deg=float(ra), dec_deg=float(dec), x_arcsec=float(x), y_arcsec=float(y),
                           image_ids=tuple(im.id for im in ims), image_radec=radec, traced=traced, rms_arcsec=rms,
                           lens_name=str(getattr(lens, "name", "?")), z=float(z))
