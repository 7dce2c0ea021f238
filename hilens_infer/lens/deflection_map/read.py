"""Reading HFF deflection maps: FITS files -> validated arrays -> :class:`~.model.DeflectionMapLens`.

Holds the file side (after astropy io/fits: file handling apart from the data model): opening the
image HDU, unit detection, the checks of data, headers and WCS of an x/y pair (shape, equatorial
WCS cards), :func:`read_hff_maps` (the arrays go to ``model.build_map_lens``: validation, conversion to
frame arcsec, ghost border), and locating a pair (explicit, a directory with a glob prefix, or an x file
and its y twin: :func:`find_hff_pair`, :func:`open_hff_lens`).
"""
from __future__ import annotations

import glob
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
from astropy.io import fits
from astropy.wcs import WCS

from ...errors import FileFormatError, InputError
from ...sky import SkyFrame, celestial_wcs
from .model import DeflectionMapLens, as_2d, build_map_lens

def _open_map(path, memmap=True):
    """(hdul, data, header, hdu index) of the primary HDU or the first image extension."""
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(path, "file not found" if not p.exists() else "not a regular file")
    try:
        hdul = fits.open(p, memmap=memmap)
    except Exception as exc:  # astropy raises OSError and others for non-FITS files
        raise FileFormatError(path, f"not a readable FITS file: {exc}") from None
    for idx, hdu in enumerate(hdul):
        if idx > 0 and not isinstance(hdu, (fits.ImageHDU, fits.CompImageHDU)):
            continue
        if hdu.header.get("NAXIS", 0) == 0 and not isinstance(hdu, fits.CompImageHDU):
            if idx == 0:
                continue
            hdul.close()
            raise FileFormatError(path, f"HDU {idx} holds no image data")
        try:
            data = hdu.data
        except Exception as exc:
            hdul.close()
            raise FileFormatError(path, f"cannot read the image data of HDU {idx}: {exc}") from None
        if data is None:
            if idx == 0:
                continue
            hdul.close()
            raise FileFormatError(path, f"HDU {idx} holds no image data")
        return hdul, data, hdu.header, idx
    hdul.close()
    raise FileFormatError(path, "no image data in the primary HDU or in an image extension")


def _detect_unit(path, header, unit):
    if unit not in ("auto", "arcsec", "pixels"):
        raise InputError(f"unit must be 'auto', 'arcsec' or 'pixels', got {unit!r}")
    if unit != "auto":
        return unit
    name = Path(path).name.lower()
    if "arcsec-deflect" in name:
        return "arcsec"
    if "pixels-deflect" in name or "pixel-deflect" in name:
        return "pixels"
    bunit = str(header.get("BUNIT", "")).strip().lower()
    if bunit.startswith("arcsec"):
        return "arcsec"
    if bunit.startswith("pix"):
        return "pixels"
    raise FileFormatError(path, "cannot tell whether the deflections are in arcsec or pixels (no "
                                "'arcsec-deflect'/'pixels-deflect' in the file name, no BUNIT); pass unit='arcsec' "
                                "or unit='pixels'")


def _default_name(x_path) -> str:
    n = Path(x_path).name
    n = re.sub(r"\.fits(\.gz)?$", "", n, flags=re.I)
    n = re.sub(r"[_-]?x-(arcsec|pixels?)-deflect$", "", n, flags=re.I)
    return n or Path(x_path).name


def read_hff_maps(x_path, y_path, z_lens: float, *, name: str | None = None, frame: SkyFrame | str | None = None,
                  unit: str = "auto", interpolation: str = "bilinear", outside: str = "raise",
                  memmap: bool = True, check_gradient: bool = True) -> DeflectionMapLens:
    """Read an HFF x/y deflection-map pair into a :class:`DeflectionMapLens`.

    Parameters
    ----------
    x_path, y_path:
        FITS files of the deflection along the map's pixel axes 1 and 2 (``*x-arcsec-deflect.fits``
        / ``*y-arcsec-deflect.fits``, or the ``pixels`` variant), D_LS/D_S = 1. Data in the primary
        HDU or the first image extension, float32/float64/scaled integers, any byte order; read
        through a memory map in row blocks and converted once to float64 (East, North) arcsec.
    z_lens:
        Lens redshift (required: the files do not reliably carry it). A differing ``ZLENS`` header
        keyword (as written by :func:`write_hff_maps`) triggers a warning.
    name:
        Model label; default: the file name without the product suffix.
    frame:
        SkyFrame for positions; ``"reference"`` (default, tangent point at CRVAL: pixel <-> frame is
        then exactly linear for TAN) or ``"centre"`` (map centre), or another model's frame.
    unit:
        ``"auto"`` (from the file name, else BUNIT), ``"arcsec"`` or ``"pixels"``.
    interpolation, outside:
        See :class:`DeflectionMapLens`.
    check_gradient:
        Refuse a pair that is not a gradient field (median|curl|/median|grad alpha| > :data:`~.model.GRADIENT_TOLERANCE`,
        :func:`~.model.curl_ratio`): the x and
        y files swapped, a component with the wrong sign, or not deflections at all. File names that say the
        opposite axis (``y-...-deflect`` given as the x map) are refused too.

    Raises
    ------
    FileFormatError
        Missing/unreadable file, non-2-D data, no celestial (RA/Dec) WCS, x/y shapes or WCS that
        differ, NaN/inf pixels (count and pixel range given); the message names the file.
    """
    if z_lens is None:
        raise InputError("z_lens must be given (the HFF files do not reliably carry the lens redshift)")
    ax_x, ax_y = _axis_from_name(x_path), _axis_from_name(y_path)
    if ax_x == "y" or ax_y == "x":
        raise FileFormatError(x_path, f"the file names say the maps are swapped ({Path(x_path).name} is given as the "
                                      f"x map, {Path(y_path).name} as the y map); give the x map first: "
                                      f"'{y_path},{x_path}'" if (ax_x, ax_y) == ("y", "x") else
                                      f"the file names say both maps are the {ax_x or ax_y} deflection "
                                      f"({Path(x_path).name}, {Path(y_path).name}); give an x and a y map")
    hx, dx, headx, _ = _open_map(x_path, memmap)
    try:
        hy, dy, heady, _ = _open_map(y_path, memmap)
    except Exception:
        hx.close()
        raise
    try:
        wx = celestial_wcs(headx, x_path)
        wy = celestial_wcs(heady, y_path)
        _check_wcs_cards(headx, x_path)
        _check_wcs_cards(heady, y_path)
        dx = as_2d(dx, x_path)
        dy = as_2d(dy, y_path)
        ux = _detect_unit(x_path, headx, unit)
        uy = _detect_unit(y_path, heady, unit)
        if ux != uy:
            raise FileFormatError(y_path, f"deflection unit {uy!r} differs from {ux!r} of {x_path}")
        hz = headx.get("ZLENS")
        if hz is not None and abs(float(hz) - float(z_lens)) > 1e-6:
            warnings.warn(f"{x_path}: header ZLENS = {hz} differs from the given z_lens = {z_lens}; using {z_lens}",
                          stacklevel=2)
        lens = build_map_lens(dx, dy, wx, wy, z_lens, ux, name or _default_name(x_path), frame, interpolation, outside,
                              (str(x_path), str(y_path)), hz, check_gradient)
    finally:
        del dx, dy
        hx.close()
        hy.close()
    return lens


def find_hff_pair(spec, prefix: str | None = None):
    """Locate an x/y deflection-map pair: returns (x_path, y_path, unit) with unit 'arcsec' or 'pixels'.

    ``spec`` is one of: ``"X.fits,Y.fits"`` (explicit pair, unit from the names, else 'auto' is
    returned as None); a directory, searched for ``<prefix>*x-arcsec-deflect.fits`` (preferred) or
    ``<prefix>*x-pixels-deflect.fits`` with the matching ``y-`` file (``prefix`` may contain glob
    wildcards; exactly one match is required); or the path of an x file (the y file is its
    ``x-`` -> ``y-`` twin).
    """
    s = str(spec)
    if "," in s:
        parts = [p.strip() for p in s.split(",")]
        if len(parts) != 2 or not all(parts):
            raise InputError(f"expected 'X.fits,Y.fits', got {s!r}")
        for p in parts:
            if not Path(p).is_file():
                raise FileFormatError(p, "file not found")
        return parts[0], parts[1], _unit_from_name(parts[0])
    p = Path(s)
    if p.is_dir():
        for unit in ("arcsec", "pixels"):
            pre = "" if not prefix else (prefix if _has_glob(prefix) else glob.escape(prefix))
            pat = str(p / f"{pre}*x-{unit}-deflect.fits")
            hits = sorted(glob.glob(pat))
            if len(hits) > 1:
                raise FileFormatError(p, f"{len(hits)} x-{unit}-deflect maps match prefix {prefix!r}: "
                                         f"{[Path(h).name for h in hits]}; give a longer prefix")
            if hits:
                xp = hits[0]
                yp = y_twin(xp)
                if not Path(yp).is_file():
                    raise FileFormatError(yp, f"y map missing for {xp}")
                return xp, yp, unit
        raise FileFormatError(p, f"no '*x-arcsec-deflect.fits' or '*x-pixels-deflect.fits' with prefix {prefix!r}")
    if p.is_file():
        yp = y_twin(str(p))
        if yp == str(p):
            raise FileFormatError(p, "cannot derive the y map from this name (expected '...x-arcsec-deflect.fits' "
                                     "or '...x-pixels-deflect.fits'); give 'X.fits,Y.fits'")
        if not Path(yp).is_file():
            raise FileFormatError(yp, f"y map missing for {p}")
        return str(p), yp, _unit_from_name(str(p))
    raise FileFormatError(p, "file or directory not found")


def _has_glob(s):
    return any(c in s for c in "*?[")


def _unit_from_name(path):
    n = Path(path).name.lower()
    if "arcsec-deflect" in n:
        return "arcsec"
    if "pixels-deflect" in n:
        return "pixels"
    return None


def _check_wcs_cards(header, path) -> None:
    """The WCS cards a map's geometry rests on must be in its header: a missing CRPIX or CDELT would otherwise
    take a FITS default (0, 1 deg) and shift or rescale the whole map without a word."""
    missing = [k for i in (1, 2) for k in (f"CTYPE{i}", f"CRPIX{i}", f"CRVAL{i}") if k not in header]
    has_cd = any(f"CD{i}_{j}" in header for i in (1, 2) for j in (1, 2))
    if has_cd:
        missing += [k for k in ("CD1_1", "CD2_2") if k not in header and not ("CD1_2" in header and "CD2_1" in header)]
    elif not all(f"CDELT{i}" in header for i in (1, 2)):
        missing += [f"CDELT{i}" for i in (1, 2) if f"CDELT{i}" not in header] or ["CDi_j"]
    if missing:
        raise FileFormatError(path, f"incomplete WCS: missing {', '.join(missing)} (a deflection map needs CTYPEi, "
                                    f"CRPIXi, CRVALi and CDi_j or CDELTi for both axes)")
    for k in ("CRPIX1", "CRPIX2", "CRVAL1", "CRVAL2", "CDELT1", "CDELT2", "CD1_1", "CD1_2", "CD2_1", "CD2_2"):
        if k in header:
            v = header[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise FileFormatError(path, f"WCS card {k} = {v!r}: expected a finite number")


def _axis_from_name(path) -> str | None:
    """'x' or 'y' when the file name carries an HFF product name (``x-arcsec-deflect`` ...), else None."""
    m = re.search(r"(?<![a-z])([xy])-(arcsec|pixels?)-deflect", Path(path).name.lower())
    return m.group(1) if m else None


def y_twin(x_path: str) -> str:
    """The path of the y-deflection map that pairs with the HFF x-deflection map ``x_path`` (``x-arcsec-deflect`` ->
    ``y-arcsec-deflect``, same for ``pixels``)."""
    d, n = os.path.split(x_path)
    n2 = re.sub(r"x-(arcsec|pixels)-deflect", r"y-\1-deflect", n)
    return os.path.join(d, n2)


def open_hff_lens(spec, z_lens: float, prefix: str | None = None, **kwargs) -> DeflectionMapLens:
    """:func:`find_hff_pair` then :func:`read_hff_maps` (``kwargs`` passed on)."""
    xp, yp, unit = find_hff_pair(spec, prefix)
    kwargs.setdefault("unit", unit or "auto")
    return read_hff_maps(xp, yp, z_lens, **kwargs)
