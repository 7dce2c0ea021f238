"""Multiple-image catalogues: observed images and their grouping into systems, for any lens model.

:class:`MultipleImage`, :class:`ImageCatalogue` (grouped into systems as Lenstool does: the id minus its
last character; :func:`system_label` names a system) and :func:`check_catalogue` (one redshift per system,
no image far from the others). Format-neutral: Lenstool's ``mul_*.cat`` reader is
:func:`hilens_infer.lens.lenstool.read_image_catalogue`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import FileFormatError


# =============================================================================================
# image catalogues
# =============================================================================================
@dataclass(frozen=True)
class MultipleImage:
    """One observed image: id, sky position (deg), shape (a, b arcsec, theta deg), redshift, magnitude."""

    id: str
    ra_deg: float
    dec_deg: float
    a: float
    b: float
    theta_deg: float
    z: float
    mag: float
    line: int

    @property
    def system_root(self) -> str:
        """Lenstool's family key: the id minus its last character (indexCmp)."""
        return self.id[:-1] if len(self.id) > 1 else self.id


def system_label(root: str) -> str:
    """The label of a system from its family key (image id minus its last character): "2." -> "2"."""
    return root.rstrip(".") or root


@dataclass
class ImageCatalogue:
    """Observed multiple images (``mul_*.cat``), grouped into systems as Lenstool does."""

    path: str
    images: list
    excluded: int = 0

    def __post_init__(self):
        """Refuse a system whose images give different redshifts, and an image far from all the others (an RA
        written in hours, a sign lost); :func:`check_catalogue` (FileFormatError naming the file and line)."""
        check_catalogue(self.path, self.images)

    def systems(self) -> dict:
        """{system label ("2"): [images]} in order of first appearance (label = root without the trailing '.')."""
        out: dict = {}
        for im in self.images:
            out.setdefault(system_label(im.system_root), []).append(im)
        return out


#: the largest distance [deg] of an image from the catalogue's median position: the multiple images of one
#: cluster lie within a few arcmin (the shared catalogues: <= 1.5'); an RA in hours is ~10-300 deg off
MAX_IMAGE_SPREAD_DEG = 0.5
#: images of one system whose redshifts differ by more than this are refused (one source, one redshift)
SYSTEM_Z_TOLERANCE = 1e-4


def _line(im):
    """The catalogue line of ``im``, or None for an image built in memory (line 0 or none)."""
    ln = getattr(im, "line", None)
    return ln if isinstance(ln, int) and ln > 0 else None


def _where(im) -> str:
    return f"line {_line(im)}" if _line(im) is not None else "in memory"


def check_catalogue(path, images) -> None:
    """Refuse images that cannot be one cluster's multiple images, before any tracing (FileFormatError naming
    ``path`` and the line): images of one system (Lenstool's family key) at different redshifts, and an image more
    than :data:`MAX_IMAGE_SPREAD_DEG` from the catalogue's median position (with the RA it would have if written
    in hours)."""
    systems: dict = {}
    for im in images:
        systems.setdefault(system_label(im.system_root), []).append(im)
    for label, ims in systems.items():
        zs = [im.z for im in ims]
        if max(zs) - min(zs) > SYSTEM_Z_TOLERANCE:
            lo, hi = ims[zs.index(min(zs))], ims[zs.index(max(zs))]
            raise FileFormatError(path, f"system {label!r}: image {lo.id!r} ({_where(lo)}) has z = {lo.z:g}, image "
                                        f"{hi.id!r} ({_where(hi)}) z = {hi.z:g}; the images of one system share "
                                        f"one source redshift: correct the catalogue", _line(hi))
    if len(images) < 3:
        return
    import numpy as np

    ra = np.array([im.ra_deg for im in images], dtype=float)
    dec = np.array([im.dec_deg for im in images], dtype=float)
    ra0 = float(np.median(ra))
    dra = (np.mod(ra - ra0 + 180.0, 360.0) - 180.0)
    dec0 = float(np.median(dec))
    sep = np.hypot(dra * np.cos(np.deg2rad(dec0)), dec - dec0)
    k = int(np.argmax(sep))
    if sep[k] > MAX_IMAGE_SPREAD_DEG:
        im = images[k]
        hours = (f"; written in hours, its RA would be {im.ra_deg * 15.0 % 360.0:.6f} deg"
                 if abs(im.ra_deg * 15.0 % 360.0 - ra0) * math.cos(math.radians(dec0)) < MAX_IMAGE_SPREAD_DEG
                 else "")
        raise FileFormatError(path, f"image {im.id!r} at (RA, Dec) = ({im.ra_deg:g}, {im.dec_deg:g}) deg is "
                                    f"{sep[k]:.3g} deg from the other images (median ({ra0:.5f}, {dec0:.5f})): not "
                                    f"an image of this cluster; RA and Dec must be in degrees{hours}",
                              _line(im))
