"""Lenstool's multiple-image catalogue format (``mul_*.cat``): :func:`read_image_catalogue`.

The format of the catalogues of every shared model: ``id RA Dec a b theta z mag`` per line, with
``#REFERENCE 1|3 RA Dec`` for relative Lenstool coordinates (converted with ``frame``).
"""
from __future__ import annotations

import math
import re

from ...errors import FileFormatError, read_text_lines
from ..catalogue import ImageCatalogue, MultipleImage
from .frame import lenstool_to_radec
from .par import is_float


def read_image_catalogue(path) -> ImageCatalogue:
    """Read a Lenstool multiple-image catalogue: ``id RA Dec a b theta z mag`` per line.

    Lines starting with ``#`` are excluded images (or comments), except ``#REFERENCE mode RA Dec``:
    mode 0 (or no such line) means absolute RA/Dec in degrees, mode 1 or 3 relative arcsec (x West,
    y North) about (RA, Dec), converted here to RA/Dec. A row must have 8 fields (``mag`` may be
    missing: 7); errors (:class:`FileFormatError`) name the file, the line and what was expected.
    """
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
            bad = next(t for t in toks[1:] if not is_float(t))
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
