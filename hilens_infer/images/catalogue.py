"""Multiple-image catalogues: observed images and their grouping into systems.

:class:`MultipleImage`, :class:`ImageCatalogue` (grouped into systems as Lenstool does: the id
minus its last character) and :func:`read_image_catalogue` (Lenstool's ``mul_*.cat`` format, the
format of the catalogues of every shared model). Used with any lens model. Imports ``errors`` at
module level; the Lenstool relative-coordinate conversion (``lens.lenstool.frame``, for
``#REFERENCE 1|3`` catalogues) and ``lens.lenstool.par._is_float`` only inside
:func:`read_image_catalogue`, so ``lens.lenstool`` can re-export this module without an import cycle.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from ..errors import FileFormatError, read_text_lines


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


def _system_label(root: str) -> str:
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
            out.setdefault(_system_label(im.system_root), []).append(im)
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
        systems.setdefault(_system_label(im.system_root), []).append(im)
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


def read_image_catalogue(path) -> ImageCatalogue:
    """Read a Lenstool multiple-image catalogue: ``id RA Dec a b theta z mag`` per line.

    Lines starting with ``#`` are excluded images (or comments), except ``#REFERENCE mode RA Dec``:
    mode 0 (or no such line) means absolute RA/Dec in degrees, mode 1 or 3 relative arcsec (x West,
    y North) about (RA, Dec), converted here to RA/Dec. A row must have 8 fields (``mag`` may be
    missing: 7); errors (:class:`FileFormatError`) name the file, the line and what was expected.
    """
    # the Lenstool frame, imported here: lens.lenstool re-exports this module (no import cycle)
    from ..lens.lenstool.frame import lenstool_to_radec
    from ..lens.lenstool.par import _is_float

    p = str(path)
    lines = read_text_lines(p)
    ref = None
    images = []
    excluded = 0
    names = set()
    for lineno, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = re.match(r"#\s*REFERENCE\s+(\S+)(?:\s+(\S+)\s+(\S+))?", s, flags=re.I)
            if m:
                try:
                    mode = int(float(m.group(1)))
                except ValueError:
                    raise FileFormatError(p, f"#REFERENCE expects a mode (0, 1 or 3), got {m.group(1)!r}",
                                          lineno) from None
                if mode == 0:
                    ref = None
                elif mode in (1, 3):
                    if m.group(2) is None:
                        raise FileFormatError(p, f"#REFERENCE {mode} expects RA and Dec", lineno)
                    try:
                        ref = (float(m.group(2)), float(m.group(3)))
                    except ValueError:
                        raise FileFormatError(p, f"#REFERENCE {mode} expects RA Dec in degrees, got "
                                                 f"{m.group(2)!r} {m.group(3)!r}", lineno) from None
                else:
                    raise FileFormatError(p, f"#REFERENCE mode {mode} is not supported (expected 0, 1 or 3)", lineno)
            else:
                excluded += 1
            continue
        toks = s.split()
        if len(toks) not in (7, 8):
            raise FileFormatError(p, f"expected 8 fields 'id RA Dec a b theta z mag', got {len(toks)}", lineno)
        try:
            v = [float(t) for t in toks[1:]]
        except ValueError:
            bad = next(t for t in toks[1:] if not _is_float(t))
            raise FileFormatError(p, f"non-numeric field {bad!r}: expected 'id RA Dec a b theta z mag' "
                                     f"with numbers after the id", lineno) from None
        if not all(math.isfinite(x) for x in v):
            raise FileFormatError(p, "non-finite field: expected finite numbers", lineno)
        if len(v) == 6:
            v.append(float("nan"))
        x, y, a, b, th, z, mag = v
        if ref is not None:
            x, y = (float(t) for t in lenstool_to_radec(x, y, ref[0], ref[1]))
        if not (-360.0 <= x <= 360.0 and -90.0 <= y <= 90.0):
            raise FileFormatError(p, f"position ({x}, {y}) is not RA, Dec in degrees (expected |RA| <= 360, "
                                     f"|Dec| <= 90; relative coordinates need a '#REFERENCE 3 RA Dec' line)", lineno)
        if a < 0 or b < 0 or z < 0:
            raise FileFormatError(p, f"expected a >= 0, b >= 0 and z >= 0, got a={a}, b={b}, z={z}", lineno)
        if toks[0] in names:
            raise FileFormatError(p, f"image id {toks[0]!r} appears twice", lineno)
        names.add(toks[0])
        images.append(MultipleImage(toks[0], x % 360.0, y, a, b, th, z, mag, lineno))
    if not images:
        raise FileFormatError(p, "no image rows (expected lines 'id RA Dec a b theta z mag')")
    return ImageCatalogue(path=p, images=images, excluded=excluded)
