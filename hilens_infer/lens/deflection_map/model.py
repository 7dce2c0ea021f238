"""HFF deflection maps: read, interpolate (JAX), check the footprint, and export any lens model.

The Hubble Frontier Fields lens-model release (``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits``,
see ``shared/data/README.md``) stores each model as a pair of FITS images of the deflection.

Conventions (established here; binding for this module)
-------------------------------------------------------
File side (the HFF convention):

* ``x-arcsec-deflect`` / ``y-arcsec-deflect``: the deflection alpha_hat in arcsec, scaled to
  D_LS/D_S = 1, decomposed along the map's **pixel axes**: x along FITS axis 1 (numpy column
  index ``i``), y along FITS axis 2 (numpy row index ``j``). On a North-up map (CDELT1 < 0) +x
  points towards decreasing RA, i.e. **West**, and +y North.
* ``x-pixels-deflect`` / ``y-pixels-deflect``: the same vector in pixels of that map
  (alpha_arcsec_k = alpha_pix_k * s_k, with s_k the pixel scale along axis k).
* Lens equation in the map's own pixel coordinates: the source of the image pixel position
  (i, j) lies at (i - alpha_pix_x, j - alpha_pix_y) (source = image - deflection, D_LS/D_S = 1).

Internal side (docs/architecture.md): offsets x East, y North (arcsec) in the gnomonic (TAN)
tangent plane of the lens model's :class:`~hilens_infer.sky.SkyFrame`; deflections (East, North),
arcsec, D_LS/D_S = 1.

Conversion. Let J = d(x_east, y_north)/d(i, j) be the Jacobian (arcsec per pixel) of the map's
pixel grid in the frame, evaluated at the map centre, with columns J_k (the on-sky step of one
pixel along axis k) and s_k = |J_k|. Then

    alpha_frame = J @ alpha_pix = sum_k alpha_arcsec_k * J_k / s_k .

For a North-up map with pixel p arcsec, J = diag(-p, +p): **alpha_east = -alpha_x_arcsec =
-alpha_pix_x * p, alpha_north = +alpha_y_arcsec = +alpha_pix_y * p**. For a map rotated by a CD/PC
matrix the columns of J rotate with it. When the frame's tangent point is the map's CRVAL (the
default) and the map is TAN without distortion, pixel -> frame offsets is exactly linear and J is
exact everywhere. For a frame with another tangent point (separated by d from CRVAL), the local
Jacobian at radius r from the map centre differs from the central one by ~ d r / R^2 (relative,
R = 206265 arcsec/rad), so the vector error is ~ |alpha| d r / R^2: 4e-5 arcsec for
|alpha| = 50", d = 100", r = 300". Deflections are converted once, at load time.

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

Interpolation (JAX; differentiable, jit-able): ``"bilinear"`` (default) or ``"bicubic"`` (Keys
1981, IEEE Trans. ASSP 29, 1153, cubic convolution, a = -1/2, i.e. Catmull-Rom, with Keys' boundary condition
f_-1 = 3 f_0 - 3 f_1 + f_2). Both are exact at pixel centres. The bilinear error on a cell of
sides h_x, h_y is bounded by (h_x^2/8) max|f_xx| + (h_y^2/8) max|f_yy| (tensor product of 1-D
linear interpolation, error h^2/8 max|f''|); cubic convolution is third-order, O(h^3).
Measured (tests/test_deflection_map.py) on a cored isothermal sphere (b = 10", core s = 2")
sampled at h = 0.5": bilinear max |error| 0.088" (at the core; the local bound above is 0.156"
there and is never exceeded), bicubic 0.010"; both reproduce pixel-centre values to < 1e-10".

Footprint: the interpolation domain is between the outermost pixel centres,
0 <= i <= nx - 1, 0 <= j <= ny - 1 (a 1e-6 pixel tolerance absorbs round-off). Points outside
raise :class:`~hilens_infer.errors.FootprintError` (``outside="raise"``, the default; the check
runs on concrete arrays before the jitted kernel) or get a zero deflection with a boolean mask
(``outside="mask"``, :meth:`DeflectionMapLens.deflection_and_mask`). Inside ``jit`` the check
cannot run: traced calls behave as ``"mask"`` (zero deflection outside); call
:meth:`DeflectionMapLens.check_footprint` on the concrete grid first.

Writing (:func:`write_hff_maps`): any :class:`~hilens_infer.lens.base.LensModel` is evaluated at
the pixel centres of a North-up TAN grid (``SkyFrame.grid_wcs``) and written in the HFF convention
above. ``kappa``/``gamma1``/``gamma2``/``gamma`` come from the Jacobian A_kl = d alpha_k/d theta_l
in the **map's pixel-axis frame** (x West, y North): kappa = (A_xx + A_yy)/2,
gamma1 = (A_xx - A_yy)/2, gamma2 = (A_xy + A_yx)/2; under the x -> -x flip gamma1 is unchanged and
**gamma2 has the opposite sign of the internal (x East) frame**. A is from second-order central
finite differences of the written deflection map (default, one-sided second order at the edges;
works for any model) or from JAX autodiff of the model's deflection (``derivatives="autodiff"``).
Magnification for a source at z: mu = 1 / ((1 - e kappa)^2 - e^2 gamma^2), e = D_LS/D_S
(Bartelmann & Schneider 2001, Phys. Rep. 340, 291, Sect. 3.1), or with
``magnification="determinant"`` mu = 1 / det(I - e A) from the full Jacobian (needed when A is not
symmetric, as for the effective deflection of a multi-plane model). Models with several lens
planes have no D_LS/D_S = 1 map; :class:`EffectiveDeflectionLens` wraps one for a single source
redshift (the effective deflection rescaled to D_LS/D_S = 1 of the main plane), which
``hilens lens export --z-source`` writes, recording it in the headers (``header_cards``).
"""
from __future__ import annotations

import dataclasses
import glob
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from astropy.io import fits
from astropy.wcs import WCS

from ..cosmology import ARCSEC_PER_RAD, Cosmology, default_cosmology
from ..errors import FileFormatError, FootprintError, InputError
from ..sky import SkyFrame, celestial_wcs
from ..validate import in_range
from .base import ray_shoot_single_plane, single_plane_efficiency

__all__ = [
    "DeflectionMapLens",
    "MapInfo",
    "read_hff_maps",
    "open_hff_lens",
    "find_hff_pair",
    "write_hff_maps",
    "hff_filename",
    "EffectiveDeflectionLens",
    "DEFLECTION_PRODUCTS",
    "DERIVED_PRODUCTS",
]

#: deflection products of the HFF release
DEFLECTION_PRODUCTS = ("x-arcsec-deflect", "y-arcsec-deflect", "x-pixels-deflect", "y-pixels-deflect")
#: products derived from the deflection Jacobian (all for D_LS/D_S = 1)
DERIVED_PRODUCTS = ("kappa", "gamma", "gamma1", "gamma2")

_INTERPOLATIONS = ("bilinear", "bicubic")
_OUTSIDE = ("raise", "mask")
_EDGE_TOL_PIX = 1e-6
_WCS_WARN_PIX = 1e-3
_CHUNK_ROWS_READ = 512


# ------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------
def _is_tracer(*arrays) -> bool:
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def _apply_h_np(h: np.ndarray, x, y):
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


def _check_equatorial(w: WCS, path) -> None:
    ct = [c.upper() for c in w.wcs.ctype]
    lng, lat = ct[w.wcs.lng], ct[w.wcs.lat]
    if not (lng.startswith("RA") and lat.startswith("DEC")):
        raise FileFormatError(path, f"celestial WCS must be equatorial (RA/Dec), got CTYPE {w.wcs.ctype}")
    if sorted((w.wcs.lng, w.wcs.lat)) != [0, 1]:
        raise FileFormatError(path, "the celestial axes must be FITS axes 1 and 2")


def _pix2world(w: WCS, px, py):
    """0-based pixel (axis 1, axis 2) -> (RA, Dec) deg for a 2-axis celestial WCS."""
    world = w.all_pix2world(np.column_stack([np.ravel(px), np.ravel(py)]), 0)
    return world[:, w.wcs.lng], world[:, w.wcs.lat]


def _frame_at_reference(w: WCS) -> SkyFrame:
    return SkyFrame(float(w.wcs.crval[w.wcs.lng]), float(w.wcs.crval[w.wcs.lat]))


def _frame_at_centre(w: WCS, shape) -> SkyFrame:
    ny, nx = shape
    ra, dec = _pix2world(w, [(nx - 1) / 2.0], [(ny - 1) / 2.0])
    return SkyFrame(float(ra[0]), float(dec[0]))


@dataclass(frozen=True)
class _Geometry:
    pix_from_frame: np.ndarray  # 3x3 homography, frame arcsec -> 0-based pixel
    jacobian: np.ndarray  # 2x2, d(x_east, y_north)/d(i, j) at the map centre, arcsec/pixel
    fit_error_pix: float
    footprint: tuple


def _geometry(w: WCS, shape, frame: SkyFrame, path) -> _Geometry:
    """Fit the frame -> pixel homography and the central Jacobian (see module docstring)."""
    ny, nx = shape

    def pix2off(px, py):
        ra, dec = _pix2world(w, px, py)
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
    hx, hy = _apply_h_np(h, qx, qy)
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
    ex, ey = _apply_h_np(hinv, bx, by)
    fp = (float(ex.min()), float(ex.max()), float(ey.min()), float(ey.max()))
    return _Geometry(h, jac, err, fp)


class MapInfo:
    """Provenance and geometry of a loaded map (identity-compared, so it can be static jit data).

    Attributes: ``wcs`` (astropy, celestial), ``x_path``, ``y_path``, ``unit`` ('arcsec' or
    'pixels', as read), ``dtype`` (file dtype), ``jacobian`` (2x2 d(x_east, y_north)/d(i, j) at the map
    centre, arcsec/pixel), ``pixel_scale_arcsec`` ((s_x, s_y), arcsec per pixel along the pixel axes),
    ``vector_matrix`` (2x2 M with alpha_frame = M @ (alpha_x, alpha_y) as stored in the file),
    ``wcs_fit_error_pix`` (max residual of the projective pixel map), ``footprint``.
    """

    def __init__(self, wcs, x_path, y_path, unit, dtype, jacobian, vector_matrix, wcs_fit_error_pix, footprint,
                 header_z_lens=None):
        self.wcs = wcs
        self.x_path = str(x_path)
        self.y_path = str(y_path)
        self.unit = unit
        self.dtype = str(dtype)
        self.jacobian = np.asarray(jacobian, dtype=float)
        self.pixel_scale_arcsec = tuple(float(s) for s in np.hypot(self.jacobian[0], self.jacobian[1]))
        self.vector_matrix = np.asarray(vector_matrix, dtype=float)
        self.wcs_fit_error_pix = float(wcs_fit_error_pix)
        self.footprint = tuple(footprint)
        self.header_z_lens = header_z_lens

    def __repr__(self):
        return (f"MapInfo(x_path={self.x_path!r}, y_path={self.y_path!r}, unit={self.unit!r}, dtype={self.dtype!r}, "
                f"pixel_scale_arcsec={self.pixel_scale_arcsec}, wcs_fit_error_pix={self.wcs_fit_error_pix:.2g})")


# ------------------------------------------------------------------------------------------
# JAX kernels
# ------------------------------------------------------------------------------------------
def _keys_weights(t):
    """Cubic-convolution weights (Keys 1981, a = -1/2) for offsets -1, 0, 1, 2; t in [0, 1]."""
    t2 = t * t
    t3 = t2 * t
    return (0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2), 0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2))


@jax.jit
def _pixel_coords(h, x, y):
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w


def _interp_impl(ae, an, h, x, y, method):
    nyp, nxp = ae.shape
    nx, ny = nxp - 2, nyp - 2
    px, py = _pixel_coords(h, x, y)
    inside = ((px >= -_EDGE_TOL_PIX) & (px <= nx - 1 + _EDGE_TOL_PIX)
              & (py >= -_EDGE_TOL_PIX) & (py <= ny - 1 + _EDGE_TOL_PIX))
    pxc = jnp.where(inside, jnp.clip(px, 0.0, nx - 1.0), 0.0)
    pyc = jnp.where(inside, jnp.clip(py, 0.0, ny - 1.0), 0.0)
    i0 = jnp.clip(jnp.floor(pxc), 0, nx - 2).astype(jnp.int32)
    j0 = jnp.clip(jnp.floor(pyc), 0, ny - 2).astype(jnp.int32)
    tx = pxc - i0
    ty = pyc - j0
    # padded arrays: map pixel (i, j) sits at [j + 1, i + 1]
    if method == "bilinear":
        wx = (1.0 - tx, tx)
        wy = (1.0 - ty, ty)
        offs = (0, 1)
    else:
        wx = _keys_weights(tx)
        wy = _keys_weights(ty)
        offs = (-1, 0, 1, 2)
    ve = jnp.zeros_like(pxc)
    vn = jnp.zeros_like(pxc)
    for b, oy in enumerate(offs):
        rows = j0 + 1 + oy
        for a, ox in enumerate(offs):
            cols = i0 + 1 + ox
            wgt = wy[b] * wx[a]
            ve = ve + wgt * ae[rows, cols]
            vn = vn + wgt * an[rows, cols]
    return jnp.where(inside, ve, 0.0), jnp.where(inside, vn, 0.0), inside


_interp = jax.jit(_interp_impl, static_argnames=("method",))


# ------------------------------------------------------------------------------------------
# the lens model
# ------------------------------------------------------------------------------------------
@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True, eq=False)
class DeflectionMapLens:
    """A lens model given by a deflection map on a pixel grid (HFF format), interpolated in JAX.

    Build it with :func:`read_hff_maps` / :meth:`from_fits` (files) or :meth:`from_arrays`.
    Satisfies :class:`~hilens_infer.lens.base.LensModel`: positions are arcsec offsets (x East,
    y North) in ``frame``; deflections (East, North) in arcsec for D_LS/D_S = 1.

    Fields
    ------
    name: str
        Model label.
    z_lens: float
        Lens redshift (user-given: HFF files do not reliably carry it).
    frame: SkyFrame
        The frame positions are expressed in (default: tangent point = the map's CRVAL).
    alpha_east, alpha_north: jax.Array
        Deflection components in the frame, arcsec, on the map grid padded by one ghost pixel on
        each side (shape (ny + 2, nx + 2); map pixel (i, j) at [j + 1, i + 1]).
    pix_from_frame: tuple
        3x3 homography (nested tuple) from frame arcsec to 0-based fractional map pixels.
    interpolation: "bilinear" | "bicubic"
    outside: "raise" | "mask"
    meta: MapInfo
        Provenance and geometry (paths, WCS, Jacobian, WCS-fit residual, footprint).

    The class is a JAX pytree (arrays are leaves, the rest static), so it can be passed to
    ``jax.jit``-compiled functions as an argument without embedding the maps as constants.
    """

    name: str
    z_lens: float
    frame: SkyFrame
    alpha_east: jax.Array = field(repr=False)
    alpha_north: jax.Array = field(repr=False)
    pix_from_frame: tuple = field(repr=False)
    interpolation: str = "bilinear"
    outside: str = "raise"
    meta: MapInfo | None = field(default=None, repr=False)

    def __post_init__(self):
        if not isinstance(self.frame, SkyFrame):
            raise InputError(f"frame must be a SkyFrame, got {type(self.frame).__name__}")
        in_range("z_lens", self.z_lens, 0.0, None, lo_open=True)
        if self.interpolation not in _INTERPOLATIONS:
            raise InputError(f"interpolation must be one of {_INTERPOLATIONS}, got {self.interpolation!r}")
        if self.outside not in _OUTSIDE:
            raise InputError(f"outside must be one of {_OUTSIDE}, got {self.outside!r}")
        if self.alpha_east.shape != self.alpha_north.shape or self.alpha_east.ndim != 2:
            raise InputError("alpha_east and alpha_north must be 2-D arrays of the same shape")
        if min(self.alpha_east.shape) < 5:
            raise InputError("the padded deflection arrays must be at least 5 x 5 (maps of >= 3 x 3 pixels)")

    # ---- pytree -----------------------------------------------------------------------
    def tree_flatten(self):
        aux = (self.name, self.z_lens, self.frame, self.pix_from_frame, self.interpolation, self.outside, self.meta)
        return (self.alpha_east, self.alpha_north), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        for f, v in zip(("name", "z_lens", "frame", "pix_from_frame", "interpolation", "outside", "meta"), aux):
            object.__setattr__(obj, f, v)
        object.__setattr__(obj, "alpha_east", children[0])
        object.__setattr__(obj, "alpha_north", children[1])
        return obj

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_fits(cls, x_path, y_path, z_lens: float, **kwargs) -> "DeflectionMapLens":
        """Same as :func:`read_hff_maps`."""
        return read_hff_maps(x_path, y_path, z_lens, **kwargs)

    @classmethod
    def from_arrays(cls, alpha_x, alpha_y, wcs: WCS, z_lens: float, *, unit: str = "arcsec",
                    name: str = "deflection map", frame: SkyFrame | str | None = None,
                    interpolation: str = "bilinear", outside: str = "raise",
                    paths=("<alpha_x array>", "<alpha_y array>")) -> "DeflectionMapLens":
        """Build from in-memory pixel-axis deflection maps (HFF convention, numpy order [j, i]).

        ``alpha_x``/``alpha_y``: deflection along FITS axes 1/2 in ``unit`` ('arcsec' or 'pixels'),
        D_LS/D_S = 1; ``wcs``: their celestial WCS; ``frame``: a SkyFrame, ``"reference"`` (default:
        tangent point at CRVAL) or ``"centre"`` (the map centre).
        """
        ax = _as_2d(alpha_x, paths[0])
        ay = _as_2d(alpha_y, paths[1])
        w = wcs.celestial if wcs.naxis > 2 else wcs
        if not w.has_celestial:
            raise FileFormatError(paths[0], "no celestial WCS")
        return _build(ax, ay, w, w, z_lens, unit, name, frame, interpolation, outside, paths, None)

    # ---- properties -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) of the map (numpy order)."""
        nyp, nxp = self.alpha_east.shape
        return nyp - 2, nxp - 2

    @property
    def pixel_scale_arcsec(self) -> tuple[float, float]:
        """Pixel scale (arcsec/pixel) along FITS axes 1 and 2 at the map centre."""
        return self.meta.pixel_scale_arcsec

    def _h(self):
        return np.asarray(self.pix_from_frame, dtype=float)

    # ---- LensModel interface ---------------------------------------------------------------
    def footprint(self):
        """(xmin, xmax, ymin, ymax) arcsec in ``frame``: bounding box of the interpolation domain.

        The domain is the (possibly rotated) rectangle between the outermost pixel centres; for
        rotated maps points inside this box can still be outside (see :meth:`inside`).
        """
        return self.meta.footprint

    def pixel_coordinates(self, x_arcsec, y_arcsec):
        """Frame offsets (arcsec) -> 0-based fractional map pixels (axis 1, axis 2) via the homography."""
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        return _pixel_coords(jnp.asarray(self._h()), x, y)

    def inside(self, x_arcsec, y_arcsec):
        """Boolean array: True where the point lies in the interpolation domain."""
        px, py = self.pixel_coordinates(x_arcsec, y_arcsec)
        ny, nx = self.shape
        return ((px >= -_EDGE_TOL_PIX) & (px <= nx - 1 + _EDGE_TOL_PIX)
                & (py >= -_EDGE_TOL_PIX) & (py <= ny - 1 + _EDGE_TOL_PIX))

    def check_footprint(self, x_arcsec, y_arcsec) -> None:
        """Raise :class:`FootprintError` if any (concrete) point falls outside the map; no-op on tracers."""
        if _is_tracer(x_arcsec, y_arcsec):
            return
        x, y = np.broadcast_arrays(np.asarray(x_arcsec, dtype=float), np.asarray(y_arcsec, dtype=float))
        px, py = _apply_h_np(self._h(), x, y)
        ny, nx = self.shape
        with np.errstate(invalid="ignore"):
            ok = ((px >= -_EDGE_TOL_PIX) & (px <= nx - 1 + _EDGE_TOL_PIX)
                  & (py >= -_EDGE_TOL_PIX) & (py <= ny - 1 + _EDGE_TOL_PIX))
        nbad = int(ok.size - np.count_nonzero(ok))
        if nbad:
            bad = np.flatnonzero(~ok.ravel())[:3]
            ex = ", ".join(f"({x.ravel()[k]:.6g}, {y.ravel()[k]:.6g})" for k in bad)
            fx0, fx1, fy0, fy1 = self.footprint()
            raise FootprintError(
                f"{nbad} of {ok.size} point(s) fall outside the deflection map '{self.name}' "
                f"({self.meta.x_path}): its interpolation domain is pixel x in [0, {nx - 1}], y in [0, {ny - 1}] "
                f"(outermost pixel centres), within x (East) in [{fx0:.6g}, {fx1:.6g}] and y (North) in "
                f"[{fy0:.6g}, {fy1:.6g}] arcsec of the frame at RA, Dec = ({self.frame.ra0_deg:.7g}, "
                f"{self.frame.dec0_deg:.7g}) deg; e.g. (x, y) = {ex} arcsec. Use outside='mask' to get zero "
                "deflection and a mask there.")

    def deflection_and_mask(self, x_arcsec, y_arcsec):
        """(alpha_east, alpha_north, inside): deflection in arcsec (D_LS/D_S = 1), 0 outside the map.

        Never raises for points outside; ``inside`` is a boolean array of the broadcast shape.
        """
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        x, y = jnp.broadcast_arrays(x, y)
        return _interp(self.alpha_east, self.alpha_north, jnp.asarray(self._h()), x, y,
                       method=self.interpolation)

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) in arcsec for D_LS/D_S = 1 at frame offsets (arcsec).

        With ``outside="raise"`` concrete inputs outside the map raise :class:`FootprintError`;
        traced inputs (inside ``jit``) and ``outside="mask"`` give 0 outside.
        """
        if self.outside == "raise":
            self.check_footprint(x_arcsec, y_arcsec)
        ae, an, _ = self.deflection_and_mask(x_arcsec, y_arcsec)
        return ae, an

    def linear_efficiency(self, z_source: float, cosmology: Cosmology | None = None) -> float:
        """D_LS/D_S: source_positions is exactly theta - eff * deflection (single plane; see lens.base)."""
        return single_plane_efficiency(self, z_source, cosmology)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """beta = theta - (D_LS/D_S) alpha(theta) (METHOD.md), arcsec offsets in ``frame``."""
        return ray_shoot_single_plane(self, x_arcsec, y_arcsec, z_source, cosmology)

    # ---- variants ---------------------------------------------------------------------------
    def with_options(self, *, interpolation: str | None = None, outside: str | None = None,
                     name: str | None = None, z_lens: float | None = None) -> "DeflectionMapLens":
        """A copy with other interpolation / outside policy / name / z_lens (maps shared, no copy)."""
        return dataclasses.replace(self, interpolation=interpolation or self.interpolation,
                                   outside=outside or self.outside, name=name or self.name,
                                   z_lens=self.z_lens if z_lens is None else z_lens)

    def with_frame(self, frame: SkyFrame) -> "DeflectionMapLens":
        """The same map expressed in another frame (positions and deflection vectors converted)."""
        m = self.meta
        ny, nx = self.shape
        geo = _geometry(m.wcs, (ny, nx), frame, m.x_path)
        # alpha_new = J_new J_old^-1 alpha_old (both Jacobians at the map centre)
        r = geo.jacobian @ np.linalg.inv(m.jacobian)
        ae = r[0, 0] * self.alpha_east + r[0, 1] * self.alpha_north
        an = r[1, 0] * self.alpha_east + r[1, 1] * self.alpha_north
        vm = r @ m.vector_matrix
        info = MapInfo(m.wcs, m.x_path, m.y_path, m.unit, m.dtype, geo.jacobian, vm, geo.fit_error_pix,
                       geo.footprint, m.header_z_lens)
        return dataclasses.replace(self, frame=frame, alpha_east=ae, alpha_north=an,
                                   pix_from_frame=_tuple33(geo.pix_from_frame), meta=info)


def _tuple33(h):
    return tuple(tuple(float(v) for v in row) for row in np.asarray(h))


# ------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------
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
    rx, dx = _pix2world(wx, pi, pj)
    ry, dy = _pix2world(wy, pi, pj)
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


def _build(data_x, data_y, wx, wy, z_lens, unit, name, frame, interpolation, outside, paths, header_z_lens):
    """Validate, convert pixel-axis deflections to frame (East, North) arcsec, pad, wrap."""
    px_path, py_path = paths
    if data_x.shape != data_y.shape:
        raise FileFormatError(py_path, f"shape (ny, nx) = {data_y.shape} differs from {data_x.shape} of {px_path}")
    shape = data_x.shape
    _check_equatorial(wx, px_path)
    _check_equatorial(wy, py_path)
    _compare_wcs(wx, wy, shape, px_path, py_path)
    z_lens = in_range("z_lens", z_lens, 0.0, None, lo_open=True)
    if interpolation not in _INTERPOLATIONS:
        raise InputError(f"interpolation must be one of {_INTERPOLATIONS}, got {interpolation!r}")
    if outside not in _OUTSIDE:
        raise InputError(f"outside must be one of {_OUTSIDE}, got {outside!r}")
    if frame is None or (isinstance(frame, str) and frame == "reference"):
        frame = _frame_at_reference(wx)
    elif isinstance(frame, str) and frame == "centre":
        frame = _frame_at_centre(wx, shape)
    elif not isinstance(frame, SkyFrame):
        raise InputError(f"frame must be a SkyFrame, 'reference' or 'centre', got {frame!r}")
    geo = _geometry(wx, shape, frame, px_path)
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
    for a in (ae, an):
        _pad_keys(a)
    info = MapInfo(wx, px_path, py_path, unit, data_x.dtype, jac, vm, geo.fit_error_pix, geo.footprint,
                   header_z_lens)
    return DeflectionMapLens(name=str(name), z_lens=z_lens, frame=frame, alpha_east=jnp.asarray(ae),
                             alpha_north=jnp.asarray(an), pix_from_frame=_tuple33(geo.pix_from_frame),
                             interpolation=interpolation, outside=outside, meta=info)


def _pad_keys(a: np.ndarray) -> None:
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
                  memmap: bool = True) -> DeflectionMapLens:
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

    Raises
    ------
    FileFormatError
        Missing/unreadable file, non-2-D data, no celestial (RA/Dec) WCS, x/y shapes or WCS that
        differ, NaN/inf pixels (count and pixel range given); the message names the file.
    """
    if z_lens is None:
        raise InputError("z_lens must be given (the HFF files do not reliably carry the lens redshift)")
    hx, dx, headx, _ = _open_map(x_path, memmap)
    try:
        hy, dy, heady, _ = _open_map(y_path, memmap)
    except Exception:
        hx.close()
        raise
    try:
        wx = celestial_wcs(headx, x_path)
        wy = celestial_wcs(heady, y_path)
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
                      (str(x_path), str(y_path)), hz)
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
                yp = _y_twin(xp)
                if not Path(yp).is_file():
                    raise FileFormatError(yp, f"y map missing for {xp}")
                return xp, yp, unit
        raise FileFormatError(p, f"no '*x-arcsec-deflect.fits' or '*x-pixels-deflect.fits' with prefix {prefix!r}")
    if p.is_file():
        yp = _y_twin(str(p))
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


def _y_twin(x_path: str) -> str:
    d, n = os.path.split(x_path)
    n2 = re.sub(r"x-(arcsec|pixels)-deflect", r"y-\1-deflect", n)
    return os.path.join(d, n2)


def open_hff_lens(spec, z_lens: float, prefix: str | None = None, **kwargs) -> DeflectionMapLens:
    """:func:`find_hff_pair` then :func:`read_hff_maps` (``kwargs`` passed on)."""
    xp, yp, unit = find_hff_pair(spec, prefix)
    kwargs.setdefault("unit", unit or "auto")
    return read_hff_maps(xp, yp, z_lens, **kwargs)


# ------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------
class EffectiveDeflectionLens:
    """The single-plane equivalent of a multi-plane model for one source redshift (for exports).

    A model with several lens planes (e.g. Abell 370, CATS v4) has no source-independent
    D_LS/D_S = 1 deflection map. For one source redshift ``z_source`` its effective deflection

        alpha_eff(theta) = (theta - beta(theta; z_source)) / (D_LS/D_S)(z_main, z_source)

    (``model.effective_deflection_arcsec``; z_main = ``model.z_lens``, the main plane) is a map
    scaled to D_LS/D_S = 1 *of the main plane*: beta = theta - (D_LS/D_S)(z_main, z) alpha_eff
    reproduces the multi-plane source positions exactly at z = z_source, and only approximately at
    other redshifts. This object is a ``LensModel`` whose ``deflection_arcsec`` is alpha_eff (arcsec,
    East/North, internal frame), so :func:`write_hff_maps` can write it. ``cosmology``: that of the
    distance ratios (default: the model's own, else Planck 2015).
    """

    def __init__(self, model, z_source: float, cosmology: Cosmology | None = None):
        if not hasattr(model, "effective_deflection_arcsec"):
            raise InputError(f"{getattr(model, 'name', model)!r} has no effective_deflection_arcsec "
                             f"(not a multi-plane model)")
        self.model = model
        self.z_source = float(in_range("z_source", z_source, float(model.z_lens), None, lo_open=True))
        self.cosmology = cosmology or getattr(model, "cosmology", None) or default_cosmology()
        self.z_lens = float(model.z_lens)
        self.frame = model.frame
        self.name = f"{model.name} (effective, z_s={self.z_source:g})"
        self.efficiency = float(self.cosmology.lens_efficiency(self.z_lens, self.z_source))

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """alpha_eff (East, North) in arcsec, D_LS/D_S = 1 of the main plane, at frame offsets (arcsec)."""
        return self.model.effective_deflection_arcsec(x_arcsec, y_arcsec, self.z_source, self.cosmology)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """beta = theta - (D_LS/D_S)(z_main, z_source) alpha_eff: exact only at this object's ``z_source``."""
        return ray_shoot_single_plane(self, x_arcsec, y_arcsec, z_source, cosmology or self.cosmology)

    def footprint(self):
        """The model's footprint."""
        return self.model.footprint()

def hff_filename(product: str, prefix: str | None = None, cluster: str | None = None, team: str | None = None,
                 version: str | None = None) -> str:
    """``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits`` if all three are given, else
    ``<prefix>_<product>.fits``."""
    if cluster and team and version:
        return f"hlsp_frontier_model_{cluster}_{team}_{version}_{product}.fits"
    if any((cluster, team, version)):
        raise InputError("give all of cluster, team and version (HFF file names), or none and a prefix")
    if not prefix:
        raise InputError("prefix must be given when cluster/team/version are not")
    return f"{prefix}_{product}.fits"


def _magnif_product(z: float) -> str:
    z = float(z)
    if z == round(z):
        return f"z{int(round(z)):02d}-magnif"
    return "z" + f"{z:g}".replace(".", "p") + "-magnif"


def _parse_products(products, z_magnif):
    prods = []
    zs = {}
    for p in products:
        m = re.fullmatch(r"z(\d+)-magnif", p)
        if m:
            zs[p] = float(m.group(1))
        elif p in DEFLECTION_PRODUCTS or p in DERIVED_PRODUCTS:
            if p not in prods:
                prods.append(p)
        else:
            raise InputError(f"unknown product {p!r}; expected one of {DEFLECTION_PRODUCTS + DERIVED_PRODUCTS} "
                             "or 'zNN-magnif'")
    for z in (z_magnif or ()):
        zs[_magnif_product(z)] = float(in_range("z_magnif", z, 0.0, None, lo_open=True))
    return prods, zs


def _evaluator(model, fn):
    """Chunk evaluator of fn(model, x, y) -> arrays: jitted (model closed over) with eager fallback."""
    if isinstance(model, DeflectionMapLens):
        return lambda x, y: fn(model, x, y)  # its kernel is jitted with the maps as arguments
    jitted = jax.jit(lambda x, y: fn(model, x, y))
    state = {"jit": True}
    tracer_errors = (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError,
                     jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)

    def run(x, y):
        if state["jit"]:
            try:
                return jitted(x, y)
            except tracer_errors:
                state["jit"] = False
        return fn(model, x, y)

    return run


def _defl_fn(model, x, y):
    ax, ay = model.deflection_arcsec(x, y)
    return jnp.stack([jnp.asarray(ax), jnp.asarray(ay)])


def _jac_fn(model, x, y):
    def one(xy):
        ax, ay = model.deflection_arcsec(xy[0], xy[1])
        return jnp.stack([ax, ay])

    return jax.vmap(jax.jacfwd(one))(jnp.stack([x, y], axis=-1))  # [n, k, l] = d alpha_k / d theta_l


def write_hff_maps(model, out_dir, prefix: str | None = None, pixel_arcsec: float | None = None,
                   size_arcsec=None, *, nx: int | None = None, ny: int | None = None, centre=None,
                   products=("x-arcsec-deflect", "y-arcsec-deflect"), z_magnif=None,
                   cosmology: Cosmology | None = None, cluster: str | None = None, team: str | None = None,
                   version: str | None = None, derivatives: str = "finite-difference", dtype="float64",
                   chunk_pixels: int = 262144, overwrite: bool = False, header_cards=None,
                   magnification: str = "kappa-gamma") -> dict:
    """Evaluate a lens model on a North-up TAN grid and write HFF-convention FITS maps.

    Parameters
    ----------
    model:
        Any :class:`~hilens_infer.lens.base.LensModel` (deflection (East, North) arcsec, D_LS/D_S = 1).
    out_dir:
        Output directory (created if needed).
    prefix / cluster, team, version:
        File names ``<prefix>_<product>.fits``, or ``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits``.
    pixel_arcsec:
        Pixel size in arcsec.
    size_arcsec or nx, ny:
        Field size (scalar or (x, y), arcsec; nx = round(size_x / pixel)) or pixel counts (>= 3).
    centre:
        (RA, Dec) deg of the grid centre, or a SkyFrame (grid centred on its reference); default:
        the model's frame. The WCS is ``SkyFrame(centre).grid_wcs(...)`` (tangent point at the grid
        centre, CDELT1 < 0).
    products:
        Any of ``x-/y-arcsec-deflect``, ``x-/y-pixels-deflect`` (pixel axes, +x West, +y North),
        ``kappa``, ``gamma1``, ``gamma2`` (pixel-axis frame: gamma2 sign opposite to x East),
        ``gamma`` = sqrt(gamma1^2 + gamma2^2), ``zNN-magnif`` (source at z = NN); all for
        D_LS/D_S = 1 except the magnification.
    z_magnif:
        Extra source redshifts for ``zNN-magnif`` maps: mu = 1/((1 - e kappa)^2 - e^2 gamma^2),
        e = D_LS/D_S from ``cosmology`` (default Planck 2015). Non-integer z are named e.g. ``z1p5-magnif``.
    derivatives:
        ``"finite-difference"`` (default; second-order central differences of the sampled deflection
        map, one-sided second order at the edges, error O(h^2)) or ``"autodiff"`` (JAX forward-mode
        Jacobian of ``model.deflection_arcsec``; needs a differentiable model; for a
        :class:`DeflectionMapLens` it gives the one-sided slope of a bilinear cell, first order
        only, so keep the default there).
    dtype:
        On-disk data type ("float64" default, or "float32" as many HFF maps).
    chunk_pixels:
        Pixels per model evaluation (bounds memory).
    header_cards:
        Extra header cards for every file: a sequence of ``(key, value[, comment])``; keys
        ``COMMENT``/``HISTORY`` add such lines (e.g. the provenance of an effective multi-plane map).
    magnification:
        ``"kappa-gamma"`` (default): mu = 1/((1 - e kappa)^2 - e^2 gamma^2), which assumes a
        symmetric Jacobian (one lens plane); ``"determinant"``: mu = 1/det(I - e d alpha/d theta)
        with the full Jacobian, exact also for the effective deflection of a multi-plane model
        (whose Jacobian has an antisymmetric part; Schneider, Ehlers & Falco 1992, Sect. 9.1).

    Returns
    -------
    dict product -> Path of the written files.
    """
    if pixel_arcsec is None:
        raise InputError("pixel_arcsec must be given")
    pixel = in_range("pixel_arcsec", pixel_arcsec, 0.0, None, lo_open=True, unit="arcsec")
    if derivatives not in ("finite-difference", "autodiff"):
        raise InputError(f"derivatives must be 'finite-difference' or 'autodiff', got {derivatives!r}")
    if magnification not in ("kappa-gamma", "determinant"):
        raise InputError(f"magnification must be 'kappa-gamma' or 'determinant', got {magnification!r}")
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise InputError(f"dtype must be float32 or float64, got {dtype}")
    if nx is None or ny is None:
        if size_arcsec is None:
            raise InputError("give size_arcsec or both nx and ny")
        sx, sy = (size_arcsec, size_arcsec) if np.ndim(size_arcsec) == 0 else tuple(size_arcsec)
        sx = in_range("size_arcsec (x)", sx, 0.0, None, lo_open=True, unit="arcsec")
        sy = in_range("size_arcsec (y)", sy, 0.0, None, lo_open=True, unit="arcsec")
        nx = nx if nx is not None else int(round(sx / pixel))
        ny = ny if ny is not None else int(round(sy / pixel))
    nx, ny = int(nx), int(ny)
    if nx < 3 or ny < 3:
        raise InputError(f"the grid must have at least 3 x 3 pixels, got nx = {nx}, ny = {ny}")
    prods, magnif = _parse_products(products, z_magnif)
    if not prods and not magnif:
        raise InputError("no products requested")
    names = {p: hff_filename(p, prefix, cluster, team, version) for p in list(prods) + list(magnif)}
    out_dir = Path(out_dir)
    if not overwrite:
        for p, nm in names.items():
            if (out_dir / nm).exists():
                raise FileFormatError(out_dir / nm, "exists; pass overwrite=True to replace it")

    if centre is None:
        out_frame = model.frame
    elif isinstance(centre, SkyFrame):
        out_frame = centre
    else:
        ra_c, dec_c = centre
        out_frame = SkyFrame(float(ra_c), float(dec_c))
    wcs = out_frame.grid_wcs(nx, ny, pixel)
    same = (out_frame.ra0_deg == model.frame.ra0_deg) and (out_frame.dec0_deg == model.frame.dec0_deg)
    # vector conversion model frame -> output-grid frame (constant Jacobian at the grid centre)
    if same:
        jv = np.eye(2)
    else:
        xc, yc = model.frame.to_offsets(out_frame.ra0_deg, out_frame.dec0_deg)
        st = 1.0

        def m2o(a, b):
            return np.array(out_frame.to_offsets(*model.frame.to_radec(a, b)))

        jv = np.column_stack([(m2o(xc + st, yc) - m2o(xc - st, yc)) / (2 * st),
                              (m2o(xc, yc + st) - m2o(xc, yc - st)) / (2 * st)])
    flip = np.diag([-1.0, 1.0])  # (East, North) -> pixel axes (West, North)
    to_pix = flip @ jv

    need_jac = any(p in DERIVED_PRODUCTS for p in prods) or bool(magnif)
    need_defl = any(p in DEFLECTION_PRODUCTS for p in prods) or (need_jac and derivatives == "finite-difference")
    a_pix = np.empty((2, ny, nx), dtype=np.float64) if need_defl else None
    jac_pix = np.empty((2, 2, ny, nx), dtype=np.float64) if (need_jac and derivatives == "autodiff") else None

    i_idx = np.arange(nx, dtype=np.float64)
    rows = max(1, int(chunk_pixels) // nx)
    ev_defl = _evaluator(model, _defl_fn) if need_defl else None
    ev_jac = _evaluator(model, _jac_fn) if jac_pix is not None else None
    full = rows * nx
    for r0 in range(0, ny, rows):
        r1 = min(ny, r0 + rows)
        jj, ii = np.meshgrid(np.arange(r0, r1, dtype=np.float64), i_idx, indexing="ij")
        xo = -(ii - (nx - 1) / 2.0) * pixel  # grid_wcs: exact TAN offsets of the pixel centres
        yo = (jj - (ny - 1) / 2.0) * pixel
        if same:
            xm, ym = xo.ravel(), yo.ravel()
        else:
            xm, ym = model.frame.to_offsets(*out_frame.to_radec(xo.ravel(), yo.ravel()))
        n = xm.size
        if n < full:  # pad to a fixed chunk shape (one compilation)
            xm = np.concatenate([xm, np.full(full - n, xm[-1])])
            ym = np.concatenate([ym, np.full(full - n, ym[-1])])
        xj, yj = jnp.asarray(xm), jnp.asarray(ym)
        if ev_defl is not None:
            a = np.asarray(ev_defl(xj, yj))[:, :n]
            a_pix[:, r0:r1, :] = (to_pix @ a).reshape(2, r1 - r0, nx)
        if ev_jac is not None:
            jm = np.asarray(ev_jac(xj, yj))[:n]  # (n, 2, 2) in the model frame
            # d alpha_pix / d theta_pix = T A T^-1 with T = to_pix (vectors and positions alike)
            jp = np.einsum("ak,nkl,lb->abn", to_pix, jm, np.linalg.inv(to_pix))
            jac_pix[:, :, r0:r1, :] = jp.reshape(2, 2, r1 - r0, nx)
    if a_pix is not None and not np.all(np.isfinite(a_pix)):
        nbad = int(a_pix.size - np.count_nonzero(np.isfinite(a_pix)))
        raise InputError(f"model '{model.name}' returned {nbad} non-finite deflection value(s) on the grid")

    if need_jac and derivatives == "finite-difference":
        jac_pix = np.empty((2, 2, ny, nx), dtype=np.float64)
        for k in range(2):
            # theta_x (West) increases with i, theta_y (North) with j; spacing = pixel
            jac_pix[k, 0] = np.gradient(a_pix[k], pixel, axis=1, edge_order=2)
            jac_pix[k, 1] = np.gradient(a_pix[k], pixel, axis=0, edge_order=2)

    out = {}
    if need_jac:
        kappa = 0.5 * (jac_pix[0, 0] + jac_pix[1, 1])
        g1 = 0.5 * (jac_pix[0, 0] - jac_pix[1, 1])
        g2 = 0.5 * (jac_pix[0, 1] + jac_pix[1, 0])
        gam = np.hypot(g1, g2)
        out.update({"kappa": kappa, "gamma1": g1, "gamma2": g2, "gamma": gam})
    if a_pix is not None:
        out.update({"x-arcsec-deflect": a_pix[0], "y-arcsec-deflect": a_pix[1],
                    "x-pixels-deflect": a_pix[0] / pixel, "y-pixels-deflect": a_pix[1] / pixel})
    cosmo = cosmology or default_cosmology()
    zinfo = {}
    for p, z in magnif.items():
        e = float(cosmo.lens_efficiency(model.z_lens, z))
        with np.errstate(divide="ignore"):
            if magnification == "determinant":
                out[p] = 1.0 / ((1.0 - e * jac_pix[0, 0]) * (1.0 - e * jac_pix[1, 1])
                                - e * e * jac_pix[0, 1] * jac_pix[1, 0])
            else:
                out[p] = 1.0 / ((1.0 - e * out["kappa"]) ** 2 - e**2 * out["gamma"] ** 2)
        zinfo[p] = (z, e)

    out_dir.mkdir(parents=True, exist_ok=True)
    from .. import __version__

    written = {}
    for p in list(prods) + list(magnif):
        hdr = wcs.to_header()
        hdr["HLPROD"] = (p, "product")
        mname = str(model.name)
        hdr["HLMODEL"] = (mname, "lens model name") if len(mname) <= 47 else mname[:68]   # card <= 80 chars
        hdr["ZLENS"] = (float(model.z_lens), "lens redshift")
        hdr["PIXSCALE"] = (pixel, "[arcsec/pixel] pixel scale")
        if p.endswith("magnif"):
            z, e = zinfo[p]
            hdr["ZSOURCE"] = (z, "source redshift of the magnification")
            hdr["LENSEFF"] = (e, "D_LS/D_S used")
            hdr["COSMO"] = (cosmo.name[:68], "cosmology of D_LS/D_S")
            hdr["BUNIT"] = ("", "magnification (signed)")
        else:
            hdr["DLSDS"] = (1.0, "values scaled to D_LS/D_S = 1")
            if p.endswith("arcsec-deflect"):
                hdr["BUNIT"] = ("arcsec", "deflection along the pixel axis")
            elif p.endswith("pixels-deflect"):
                hdr["BUNIT"] = ("pixel", "deflection along the pixel axis")
            else:
                hdr["BUNIT"] = ("", "dimensionless")
        if p in DERIVED_PRODUCTS or p.endswith("magnif"):
            hdr["DERIVS"] = (derivatives, "how the deflection Jacobian was computed")
        hdr["COMMENT"] = "Values scaled to D_LS/D_S = 1 (deflection, kappa, gamma)."
        hdr["COMMENT"] = "Deflection along the map pixel axes: +x = FITS axis 1 = West (decreasing RA),"
        hdr["COMMENT"] = "+y = axis 2 = North; source position = image position - deflection."
        hdr["COMMENT"] = "gamma1/gamma2 in the pixel-axis frame (x West, y North)."
        if cluster:
            hdr["CLUSTER"] = cluster
            hdr["TEAM"] = team
            hdr["MVERSION"] = (version, "model version")
        if p.endswith("magnif"):
            hdr["MAGNIF"] = (magnification, "mu formula (kappa-gamma or determinant)")
        for card in (header_cards or ()):
            if card[0] in ("COMMENT", "HISTORY"):
                hdr[card[0]] = str(card[1])
            else:
                hdr[card[0]] = tuple(card[1:]) if len(card) > 2 else card[1]
        hdr["ORIGIN"] = f"hilens_infer {__version__}"
        path = out_dir / names[p]
        if path.exists() and not overwrite:
            raise FileFormatError(path, "exists; pass overwrite=True to replace it")
        fits.PrimaryHDU(data=np.ascontiguousarray(out[p], dtype=dtype), header=hdr).writeto(path, overwrite=overwrite)
        written[p] = path
    return written
