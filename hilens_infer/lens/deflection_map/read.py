"""Reading HFF deflection maps: FITS files -> validated arrays -> :class:`~.model.DeflectionMapLens`.

Holds the file side (after astropy io/fits: file handling apart from the data model): opening the
image HDU, unit detection, the checks of data, headers and WCS of an x/y pair (shape, equatorial
WCS, same sky positions, no NaN/inf), the conversion of pixel-axis deflections to frame (East,
North) arcsec with the ghost border (``_build``), :func:`read_hff_maps`, and locating a pair
(explicit, a directory with a glob prefix, or an x file and its y twin: :func:`find_hff_pair`,
:func:`open_hff_lens`). It imports ``model`` and ``geometry`` of this package, ``sky``, ``errors``,
``validate`` and astropy.
"""
from __future__ import annotations

import glob
import math
import os
import re
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from astropy.io import fits
from astropy.wcs import WCS

from ...errors import FileFormatError, InputError
from ...sky import SkyFrame, celestial_wcs
from ...validate import in_range
from .geometry import check_equatorial, frame_at_centre, frame_at_reference, map_geometry, pix2world, tuple33
from .model import INTERPOLATIONS, OUTSIDE, DeflectionMapLens, MapInfo

_CHUNK_ROWS_READ = 512

#: a deflection field is a gradient (alpha = grad psi of the lensing potential; Schneider, Ehlers & Falco 1992,
#: Gravitational Lenses, ch. 5), so its curl vanishes; the pair is refused when the robust ratio
#: median|curl alpha| / median|grad alpha| (:func:`curl_ratio`) exceeds this. A median, not an rms: the
#: finite-difference curl of a singular or cuspy centre (SIS, point mass) is large on the few pixels next to
#: it, and an rms let those refuse valid analytic maps (an SIS as an HFF pair gave rms(curl)/rms(div) =
#: 0.058-0.094 at 500-6000 px). Measured (tests/test_bad_inputs_2.py, case ``hff-analytic``): Williams v4
#: maps 3e-6, analytic SIS / point-mass / NFW maps (cored or not, 500-6000 px, float32/64, Dec 0-89) <= 2.1e-5;
#: x and y swapped or one sign flipped: 0.33-0.90 (the curl becomes a shear component, of the order of
#: grad alpha). 0.01 leaves a factor >= 30 on either side.
GRADIENT_TOLERANCE = 0.01
#: the curl check samples the map on at most this many pixels per axis (cost and memory bounded for any map)
_CURL_SAMPLES = 800


def curl_ratio(alpha_east, alpha_north, jacobian) -> float:
    """median|curl alpha| / median|grad alpha| of a deflection map (dimensionless; ~0 for a gradient field).

    ``alpha_east``, ``alpha_north``: (ny, nx) deflections [arcsec] along the frame's East/North axes on the
    map's pixel grid; ``jacobian``: d(x, y)/d(pixel axis 1, 2) [arcsec/pixel]. Derivatives by central
    differences (``numpy.gradient``) on a strided sub-grid, 2-pixel border dropped; chain rule
    grad f = J^-T df/dp; |grad alpha| is the Frobenius norm of the 2x2 derivative matrix (so a pure shear
    field such as a point mass, whose divergence vanishes, is measured as well). Medians, so that the few
    pixels next to a singular centre, where finite differences fail, do not decide. NaN when the map has
    no gradient at all (a constant field).
    """
    ae = np.asarray(alpha_east, dtype=float)
    an = np.asarray(alpha_north, dtype=float)
    k = max(1, int(math.ceil(max(ae.shape) / _CURL_SAMPLES)))
    ae, an = ae[::k, ::k], an[::k, ::k]
    if min(ae.shape) < 6:
        return float("nan")
    g = np.linalg.inv(np.asarray(jacobian, dtype=float) * k).T
    dae_p2, dae_p1 = np.gradient(ae)
    dan_p2, dan_p1 = np.gradient(an)
    dae_x = g[0, 0] * dae_p1 + g[0, 1] * dae_p2
    dae_y = g[1, 0] * dae_p1 + g[1, 1] * dae_p2
    dan_x = g[0, 0] * dan_p1 + g[0, 1] * dan_p2
    dan_y = g[1, 0] * dan_p1 + g[1, 1] * dan_p2
    sl = (slice(2, -2), slice(2, -2))
    curl = float(np.median(np.abs(dan_x - dae_y)[sl]))
    grad = float(np.median(np.sqrt(dae_x ** 2 + dae_y ** 2 + dan_x ** 2 + dan_y ** 2)[sl]))
    if grad == 0.0:
        return float("nan") if curl == 0.0 else float("inf")
    return curl / grad


_RATIO = "median|curl|/median|grad alpha|"


def _check_gradient(ae, an, jac, vm, px_path, py_path) -> None:
    """Refuse a pair whose deflection is not a gradient field, saying when the swapped pair would be one."""
    r = curl_ratio(ae, an, jac)
    if not r > GRADIENT_TOLERANCE:
        return
    # the same files read the other way round: pixel-axis components (A1, A2) -> (A2, A1)
    inv = np.linalg.inv(vm)
    a1 = inv[0, 0] * ae + inv[0, 1] * an
    a2 = inv[1, 0] * ae + inv[1, 1] * an
    rs = curl_ratio(vm[0, 0] * a2 + vm[0, 1] * a1, vm[1, 0] * a2 + vm[1, 1] * a1, jac)
    if rs <= GRADIENT_TOLERANCE:
        raise FileFormatError(px_path, f"the x and y maps look swapped: as given, {_RATIO} of the "
                                       f"deflection = {r:.3g} (a deflection field is a gradient, so ~0 is expected), "
                                       f"with the files the other way round {rs:.3g}; give the x map first: "
                                       f"'{py_path},{px_path}'")
    raise FileFormatError(px_path, f"the pair ({px_path}, {py_path}) is not a deflection field: {_RATIO} = "
                                   f"{r:.3g} (expected <= {GRADIENT_TOLERANCE}; a deflection is the gradient of the "
                                   f"lensing potential); check the files, their units and signs")


def _as_2d(data, path):
    shape = tuple(data.shape)
    if len(shape) < 2 or any(n != 1 for n in shape[:-2]):
        raise FileFormatError(path, f"deflection map must be 2-D (optionally with degenerate extra axes), got shape {shape}")
    if len(shape) > 2:
        data = data.reshape(shape[-2:])
    if min(data.shape) < 3:
        raise FileFormatError(path, f"deflection map must be at least 3 x 3 pixels, got {data.shape[::-1]} (nx, ny)")
    if not np.issubdtype(data.dtype, np.number) or np.issubdtype(data.dtype, np.complexfloating):
        raise FileFormatError(path, f"deflection map must hold real numbers, got dtype {data.dtype}")
    return data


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


def _compare_wcs(wx: WCS, wy: WCS, shape, px_path, py_path):
    ny, nx = shape
    pi = np.array([0, nx - 1, 0, nx - 1, (nx - 1) / 2.0])
    pj = np.array([0, 0, ny - 1, ny - 1, (ny - 1) / 2.0])
    rx, dx = pix2world(wx, pi, pj)
    ry, dy = pix2world(wy, pi, pj)
    dra = (np.mod(rx - ry + 180.0, 360.0) - 180.0) * np.cos(np.deg2rad(dx))
    sep_arcsec = np.hypot(dra, dx - dy) * 3600.0
    scale = np.abs(np.linalg.det(wx.pixel_scale_matrix)) ** 0.5 * 3600.0
    worst = float(np.max(sep_arcsec) / scale)
    if not np.isfinite(worst) or worst > 1e-3:
        raise FileFormatError(py_path, f"WCS differs from that of {px_path}: the same pixel maps to sky "
                                       f"positions {worst:.3g} pixel apart (tolerance 1e-3 pixel)")


class _NonFinite:
    def __init__(self):
        self.n = 0
        self.first = []
        self.box = [np.inf, -np.inf, np.inf, -np.inf]

    def add(self, block, row0):
        bad = ~np.isfinite(block)
        k = int(np.count_nonzero(bad))
        if not k:
            return
        self.n += k
        jj, ii = np.nonzero(bad)
        jj = jj + row0
        self.box = [min(self.box[0], ii.min()), max(self.box[1], ii.max()),
                    min(self.box[2], jj.min()), max(self.box[3], jj.max())]
        for i, j in zip(ii[:3], jj[:3]):
            if len(self.first) < 3:
                self.first.append((int(i), int(j)))

    def message(self, total):
        pts = ", ".join(f"({i}, {j})" for i, j in self.first)
        b = [int(v) for v in self.box]
        return (f"{self.n} of {total} pixel(s) are NaN or infinite, within 0-based pixel x (FITS axis 1) "
                f"{b[0]}..{b[1]} and y (axis 2) {b[2]}..{b[3]}; first at (x, y) = {pts}")


def _build(data_x, data_y, wx, wy, z_lens, unit, name, frame, interpolation, outside, paths, header_z_lens,
           check_gradient: bool = True):
    """Validate, convert pixel-axis deflections to frame (East, North) arcsec, pad, wrap."""
    px_path, py_path = paths
    if data_x.shape != data_y.shape:
        raise FileFormatError(py_path, f"shape (ny, nx) = {data_y.shape} differs from {data_x.shape} of {px_path}")
    shape = data_x.shape
    check_equatorial(wx, px_path)
    check_equatorial(wy, py_path)
    _compare_wcs(wx, wy, shape, px_path, py_path)
    z_lens = in_range("z_lens", z_lens, 0.0, None, lo_open=True)
    if interpolation not in INTERPOLATIONS:
        raise InputError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if outside not in OUTSIDE:
        raise InputError(f"outside must be one of {OUTSIDE}, got {outside!r}")
    if frame is None or (isinstance(frame, str) and frame == "reference"):
        frame = frame_at_reference(wx)
    elif isinstance(frame, str) and frame == "centre":
        frame = frame_at_centre(wx, shape)
    elif not isinstance(frame, SkyFrame):
        raise InputError(f"frame must be a SkyFrame, 'reference' or 'centre', got {frame!r}")
    geo = map_geometry(wx, shape, frame, px_path)
    jac = geo.jacobian
    scales = np.hypot(jac[0], jac[1])
    vm = jac if unit == "pixels" else jac / scales[None, :]

    ny, nx = shape
    ae = np.empty((ny + 2, nx + 2), dtype=np.float64)
    an = np.empty((ny + 2, nx + 2), dtype=np.float64)
    badx, bady = _NonFinite(), _NonFinite()
    for r0 in range(0, ny, _CHUNK_ROWS_READ):
        r1 = min(ny, r0 + _CHUNK_ROWS_READ)
        bx = np.asarray(data_x[r0:r1], dtype=np.float64)  # byte order and float32 handled here
        by = np.asarray(data_y[r0:r1], dtype=np.float64)
        badx.add(bx, r0)
        bady.add(by, r0)
        ae[1 + r0:1 + r1, 1:-1] = vm[0, 0] * bx + vm[0, 1] * by
        an[1 + r0:1 + r1, 1:-1] = vm[1, 0] * bx + vm[1, 1] * by
    if badx.n or bady.n:
        which, other, bad = (px_path, py_path, badx) if badx.n else (py_path, px_path, bady)
        extra = f" ({other} has {bady.n if badx.n else badx.n} too)" if (badx.n and bady.n) else ""
        raise FileFormatError(which, bad.message(nx * ny) + extra)
    if check_gradient:
        _check_gradient(ae[1:-1, 1:-1], an[1:-1, 1:-1], jac, vm, px_path, py_path)
    for a in (ae, an):
        pad_keys(a)
    info = MapInfo(wx, px_path, py_path, unit, data_x.dtype, jac, vm, geo.fit_error_pix, geo.footprint,
                   header_z_lens)
    return DeflectionMapLens(name=str(name), z_lens=z_lens, frame=frame, alpha_east=jnp.asarray(ae),
                             alpha_north=jnp.asarray(an), pix_from_frame=tuple33(geo.pix_from_frame),
                             interpolation=interpolation, outside=outside, meta=info)


def pad_keys(a: np.ndarray) -> None:
    """Fill the one-pixel ghost border of ``a`` in place (Keys 1981 boundary: f_-1 = 3 f_0 - 3 f_1 + f_2)."""
    a[0, 1:-1] = 3 * a[1, 1:-1] - 3 * a[2, 1:-1] + a[3, 1:-1]
    a[-1, 1:-1] = 3 * a[-2, 1:-1] - 3 * a[-3, 1:-1] + a[-4, 1:-1]
    a[:, 0] = 3 * a[:, 1] - 3 * a[:, 2] + a[:, 3]
    a[:, -1] = 3 * a[:, -2] - 3 * a[:, -3] + a[:, -4]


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
        Refuse a pair that is not a gradient field (median|curl|/median|grad alpha| > :data:`GRADIENT_TOLERANCE`,
        :func:`curl_ratio`): the x and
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
        dx = _as_2d(dx, x_path)
        dy = _as_2d(dy, y_path)
        ux = _detect_unit(x_path, headx, unit)
        uy = _detect_unit(y_path, heady, unit)
        if ux != uy:
            raise FileFormatError(y_path, f"deflection unit {uy!r} differs from {ux!r} of {x_path}")
        hz = headx.get("ZLENS")
        if hz is not None and abs(float(hz) - float(z_lens)) > 1e-6:
            warnings.warn(f"{x_path}: header ZLENS = {hz} differs from the given z_lens = {z_lens}; using {z_lens}",
                          stacklevel=2)
        lens = _build(dx, dy, wx, wy, z_lens, ux, name or _default_name(x_path), frame, interpolation, outside,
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
    d, n = os.path.split(x_path)
    n2 = re.sub(r"x-(arcsec|pixels)-deflect", r"y-\1-deflect", n)
    return os.path.join(d, n2)


def open_hff_lens(spec, z_lens: float, prefix: str | None = None, **kwargs) -> DeflectionMapLens:
    """:func:`find_hff_pair` then :func:`read_hff_maps` (``kwargs`` passed on)."""
    xp, yp, unit = find_hff_pair(spec, prefix)
    kwargs.setdefault("unit", unit or "auto")
    return read_hff_maps(xp, yp, z_lens, **kwargs)
