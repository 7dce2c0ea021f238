"""Geometry of a map's WCS in a lens frame: the frame -> pixel homography, central Jacobian, footprint.

Holds the numpy/astropy side of the pixel grid: the exact TAN homography or its least-squares fit and
its check (``map_geometry`` -> ``_Geometry``), the pixel -> RA/Dec helper, the equatorial-WCS check, the
default frames of a map (CRVAL or centre) and ``tuple33``.

Positions -> fractional map pixels (the hot path, pure ``jnp``): a precomputed projective
(homography) map p = H(x, y), 3 x 3, applied as p = (H00 x + H01 y + H02) / (H20 x + H21 y + H22).
For a plain TAN WCS (no SIP/distortion tables, LONPOLE = 180) H is built analytically: FITS
intermediate world coordinates are the gnomonic standard coordinates of CRVAL, linear in the
pixels through the CD matrix (Calabretta & Greisen 2002, A&A 395, 1077), and two gnomonic planes
are related by the rotation between their tangent-point bases acting on homogeneous coordinates.
H is then exact whatever the frame's tangent point, and affine when it is CRVAL (the default).
Otherwise H is fitted (Hartley-normalised linear least squares) to astropy's pixel -> world ->
frame chain on a 9 x 9 grid. Either way it is checked against that chain on an interleaved
8 x 8 grid and the worst residual is kept in ``meta.wcs_fit_error_pix`` (a warning above 1e-3
pixel). Measured for TAN maps: <= 1e-9 pixel, the float64 resolution of RA/Dec in degrees
inside astropy. A purely affine approximation would not do for a frame whose tangent point is
d away from CRVAL: measured on a 3000^2, 0.2" map, it errs by 1.05e-3 pixel at r < 300" for
d = 100" (1.05e-4 pixel for d = 10"), i.e. ~ d r^2 / R^2, whence the projective form.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from astropy.wcs import WCS

from ...constants import ARCSEC_PER_RAD
from ...errors import FileFormatError, InputError
from ...sky import SkyFrame

_WCS_WARN_PIX = 1e-3


def apply_h_np(h: np.ndarray, x, y):
    """Homography (3x3) applied with numpy: (x, y) -> (u, v)."""
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w


def _fit_homography(x, y, u, v) -> np.ndarray:
    """Least-squares homography (u, v) = H(x, y) with Hartley normalisation (H[2, 2] = 1)."""

    def norm(a, b):
        ma, mb = a.mean(), b.mean()
        s = max(np.ptp(a), np.ptp(b)) / 2.0 or 1.0
        return np.array([[1 / s, 0, -ma / s], [0, 1 / s, -mb / s], [0, 0, 1.0]])

    tx, tu = norm(x, y), norm(u, v)
    xn, yn = tx[0, 0] * x + tx[0, 2], tx[1, 1] * y + tx[1, 2]
    un, vn = tu[0, 0] * u + tu[0, 2], tu[1, 1] * v + tu[1, 2]
    n = x.size
    a = np.zeros((2 * n, 8))
    b = np.concatenate([un, vn])
    a[:n, 0], a[:n, 1], a[:n, 2] = xn, yn, 1.0
    a[:n, 6], a[:n, 7] = -xn * un, -yn * un
    a[n:, 3], a[n:, 4], a[n:, 5] = xn, yn, 1.0
    a[n:, 6], a[n:, 7] = -xn * vn, -yn * vn
    h, *_ = np.linalg.lstsq(a, b, rcond=None)
    hn = np.array([[h[0], h[1], h[2]], [h[3], h[4], h[5]], [h[6], h[7], 1.0]])
    hh = np.linalg.inv(tu) @ hn @ tx
    return hh / hh[2, 2]


def _unit_vectors(ra_deg, dec_deg):
    """Unit vectors (radial, East, North) at (RA, Dec) in equatorial Cartesian coordinates."""
    a, d = np.deg2rad(ra_deg), np.deg2rad(dec_deg)
    r = np.array([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)])
    e = np.array([-np.sin(a), np.cos(a), 0.0])
    n = np.array([-np.sin(d) * np.cos(a), -np.sin(d) * np.sin(a), np.cos(d)])
    return r, e, n


def _tan_homography(w: WCS, frame: SkyFrame):
    """Exact frame -> pixel homography for a plain TAN WCS (no SIP/distortion, LONPOLE = 180), else None.

    FITS TAN intermediate world coordinates are the gnomonic standard coordinates (xi, eta) of
    CRVAL (Calabretta & Greisen 2002, Sect. 5.1.3 with the default LONPOLE = 180 deg), linear in the
    pixels through the CD matrix. Two gnomonic planes are related by the rotation between their
    tangent-point bases acting on homogeneous coordinates (xi, eta, 1): a homography.
    """
    ct = [c.upper() for c in w.wcs.ctype]
    if not (ct[w.wcs.lng].endswith("-TAN") and ct[w.wcs.lat].endswith("-TAN")):
        return None
    if w.sip is not None or any(getattr(w, a, None) is not None for a in ("cpdis1", "cpdis2", "det2im1", "det2im2")):
        return None
    if abs(float(w.wcs.lonpole) - 180.0) > 1e-12 or len(w.wcs.get_pv()) > 0:
        return None
    cd = np.asarray(w.pixel_scale_matrix, dtype=float)[[w.wcs.lng, w.wcs.lat], :]  # deg / pixel
    crpix0 = np.asarray(w.wcs.crpix, dtype=float) - 1.0
    f0, fe, fn = _unit_vectors(w.wcs.crval[w.wcs.lng], w.wcs.crval[w.wcs.lat])
    e0, ee, en = _unit_vectors(frame.ra0_deg, frame.dec0_deg)
    # frame homogeneous (x, y, 1) [rad] -> direction -> map homogeneous (xi, eta, w) [rad]
    rot = np.column_stack([ee, en, e0])
    to_map = np.vstack([fe, fn, f0]) @ rot
    s = np.diag([1.0 / ARCSEC_PER_RAD, 1.0 / ARCSEC_PER_RAD, 1.0])
    c = np.linalg.inv(cd) * (180.0 / np.pi)  # rad -> pixel
    p = np.array([[c[0, 0], c[0, 1], crpix0[0]], [c[1, 0], c[1, 1], crpix0[1]], [0.0, 0.0, 1.0]])
    h = p @ to_map @ s
    return h / h[2, 2]


def check_equatorial(w: WCS, path) -> None:
    """Raise :class:`FileFormatError` (naming ``path``) unless ``w``'s celestial axes are RA/Dec on FITS axes 1, 2."""
    ct = [c.upper() for c in w.wcs.ctype]
    lng, lat = ct[w.wcs.lng], ct[w.wcs.lat]
    if not (lng.startswith("RA") and lat.startswith("DEC")):
        raise FileFormatError(path, f"celestial WCS must be equatorial (RA/Dec), got CTYPE {w.wcs.ctype}")
    if sorted((w.wcs.lng, w.wcs.lat)) != [0, 1]:
        raise FileFormatError(path, "the celestial axes must be FITS axes 1 and 2")


def pix2world(w: WCS, px, py):
    """0-based pixel (axis 1, axis 2) -> (RA, Dec) deg for a 2-axis celestial WCS."""
    world = w.all_pix2world(np.column_stack([np.ravel(px), np.ravel(py)]), 0)
    return world[:, w.wcs.lng], world[:, w.wcs.lat]


def frame_at_reference(w: WCS) -> SkyFrame:
    """The lens frame centred on the map WCS's reference point CRVAL (RA, Dec deg)."""
    return SkyFrame(float(w.wcs.crval[w.wcs.lng]), float(w.wcs.crval[w.wcs.lat]))


def frame_at_centre(w: WCS, shape) -> SkyFrame:
    """The lens frame centred on the RA/Dec (deg) of the centre of a map of ``shape`` (ny, nx) pixels."""
    ny, nx = shape
    ra, dec = pix2world(w, [(nx - 1) / 2.0], [(ny - 1) / 2.0])
    return SkyFrame(float(ra[0]), float(dec[0]))


@dataclass(frozen=True)
class _Geometry:
    pix_from_frame: np.ndarray  # 3x3 homography, frame arcsec -> 0-based pixel
    jacobian: np.ndarray  # 2x2, d(x_east, y_north)/d(i, j) at the map centre, arcsec/pixel
    fit_error_pix: float
    footprint: tuple


def map_geometry(w: WCS, shape, frame: SkyFrame, path) -> _Geometry:
    """Fit the frame -> pixel homography and the central Jacobian (see module docstring)."""
    ny, nx = shape

    def pix2off(px, py):
        ra, dec = pix2world(w, px, py)
        try:
            return frame.to_offsets(ra, dec)
        except ValueError as exc:
            raise InputError(f"frame {frame} cannot represent the map {path}: {exc}") from None

    h = _tan_homography(w, frame)
    if h is None:  # not a plain TAN WCS: least-squares projective fit
        gx, gy = np.meshgrid(np.linspace(-0.5, nx - 0.5, 9), np.linspace(-0.5, ny - 0.5, 9))
        gx, gy = gx.ravel(), gy.ravel()
        fx, fy = pix2off(gx, gy)
        h = _fit_homography(fx, fy, gx, gy)
    # check on an interleaved grid
    cx, cy = np.meshgrid(np.linspace(-0.5, nx - 0.5, 17)[1::2], np.linspace(-0.5, ny - 0.5, 17)[1::2])
    cx, cy = cx.ravel(), cy.ravel()
    qx, qy = pix2off(cx, cy)
    hx, hy = apply_h_np(h, qx, qy)
    err = float(np.max(np.hypot(hx - cx, hy - cy)))
    if err > _WCS_WARN_PIX:
        warnings.warn(f"{path}: the projective approximation of the map WCS errs by up to {err:.2g} pixel "
                      "(non-TAN or distorted WCS)", stacklevel=3)
    hinv = np.linalg.inv(h)
    pc = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0, 1.0])
    q = hinv @ pc
    xy = q[:2] / q[2]
    jac = (hinv[:2, :2] - np.outer(xy, hinv[2, :2])) / q[2]
    if not np.all(np.isfinite(jac)) or abs(np.linalg.det(jac)) < 1e-300:
        raise FileFormatError(path, "singular WCS pixel matrix (CD/PC/CDELT)")
    # footprint: bounding box of the domain boundary (pixel centres of the outer pixels)
    t = np.linspace(0.0, 1.0, 65)
    bx = np.concatenate([t * (nx - 1), np.full_like(t, nx - 1), t * (nx - 1), np.zeros_like(t)])
    by = np.concatenate([np.zeros_like(t), t * (ny - 1), np.full_like(t, ny - 1), t * (ny - 1)])
    ex, ey = apply_h_np(hinv, bx, by)
    fp = (float(ex.min()), float(ex.max()), float(ey.min()), float(ey.max()))
    return _Geometry(h, jac, err, fp)


def tuple33(h):
    """A 3x3 matrix (e.g. the frame -> pixel homography) as a tuple of tuples of floats (hashable, JSON-able)."""
    return tuple(tuple(float(v) for v in row) for row in np.asarray(h))
