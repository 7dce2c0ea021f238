"""The lens model of a deflection map: :class:`DeflectionMapLens` (a JAX pytree) and its :class:`MapInfo`.

Holds the data model: validation of the fields, the pytree protocol, the ``LensModel`` interface
(deflection, footprint check, source positions) evaluated through the kernels, the variants
(other options, another frame), and the builder from pixel-axis arrays (:func:`build_map_lens`: validation,
the gradient-field check :func:`curl_ratio`, conversion to frame arcsec), which ``read`` calls for files.

Footprint: the interpolation domain is between the outermost pixel centres,
0 <= i <= nx - 1, 0 <= j <= ny - 1 (a 1e-6 pixel tolerance absorbs round-off). Points outside
raise :class:`~hilens_infer.errors.FootprintError` (``outside="raise"``, the default; the check
runs on concrete arrays before the jitted kernel) or get a zero deflection with a boolean mask
(``outside="mask"``, :meth:`DeflectionMapLens.deflection_and_mask`). Inside ``jit`` the check
cannot run: traced calls behave as ``"mask"`` (zero deflection outside); call
:meth:`DeflectionMapLens.check_footprint` on the concrete grid first.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from astropy.wcs import WCS

from ...cosmology import Cosmology
from ...errors import FileFormatError, FootprintError, InputError
from ...sky import SkyFrame
from ...validate import in_range
from ..base import canonical_form, ray_shoot_single_plane, single_plane_efficiency
from .geometry import apply_h_np, check_equatorial, frame_at_centre, frame_at_reference, map_geometry, pix2world, tuple33
from .kernels import EDGE_TOL_PIX, interp, is_tracer, pad_keys, pixel_coords

INTERPOLATIONS = ("bilinear", "bicubic")
OUTSIDE = ("raise", "mask")


class MapInfo:
    """Provenance and geometry of a loaded map (identity-compared, so it can be static jit data).

    Attributes: ``wcs`` (astropy, celestial), ``x_path``, ``y_path``, ``unit`` ('arcsec' or
    'pixels', as read), ``dtype`` (file dtype), ``jacobian`` (2x2 d(x_east, y_north)/d(i, j) at the map
    centre, arcsec/pixel), ``pixel_scale_arcsec`` ((s_x, s_y), arcsec per pixel along the pixel axes),
    ``vector_matrix`` (2x2 M with alpha_frame = M @ (alpha_x, alpha_y) as stored in the file),
    ``wcs_fit_error_pix`` (max residual of the projective pixel map), ``footprint``, ``lens_descriptor``
    (the catalogue record of a model loaded from a lens descriptor, :mod:`hilens_infer.lens.registry`; else None).
    """

    def __init__(self, wcs, x_path, y_path, unit, dtype, jacobian, vector_matrix, wcs_fit_error_pix, footprint,
                 header_z_lens=None, lens_descriptor=None):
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
        self.lens_descriptor = lens_descriptor

    def __repr__(self):
        return (f"MapInfo(x_path={self.x_path!r}, y_path={self.y_path!r}, unit={self.unit!r}, dtype={self.dtype!r}, "
                f"pixel_scale_arcsec={self.pixel_scale_arcsec}, wcs_fit_error_pix={self.wcs_fit_error_pix:.2g})")


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True, eq=False)
class DeflectionMapLens:
    """A lens model given by a deflection map on a pixel grid (HFF format), interpolated in JAX.

    Build it with :func:`read_hff_maps` (files) or :meth:`from_arrays`.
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
        if self.interpolation not in INTERPOLATIONS:
            raise InputError(f"interpolation must be one of {INTERPOLATIONS}, got {self.interpolation!r}")
        if self.outside not in OUTSIDE:
            raise InputError(f"outside must be one of {OUTSIDE}, got {self.outside!r}")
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
    def from_arrays(cls, alpha_x, alpha_y, wcs: WCS, z_lens: float, *, unit: str = "arcsec",
                    name: str = "deflection map", frame: SkyFrame | str | None = None,
                    interpolation: str = "bilinear", outside: str = "raise",
                    paths=("<alpha_x array>", "<alpha_y array>")) -> "DeflectionMapLens":
        """Build from in-memory pixel-axis deflection maps (HFF convention, numpy order [j, i]).

        ``alpha_x``/``alpha_y``: deflection along FITS axes 1/2 in ``unit`` ('arcsec' or 'pixels'),
        D_LS/D_S = 1; ``wcs``: their celestial WCS; ``frame``: a SkyFrame, ``"reference"`` (default:
        tangent point at CRVAL) or ``"centre"`` (the map centre).
        """
        ax = as_2d(alpha_x, paths[0])
        ay = as_2d(alpha_y, paths[1])
        w = wcs.celestial if wcs.naxis > 2 else wcs
        if not w.has_celestial:
            raise FileFormatError(paths[0], "no celestial WCS")
        return build_map_lens(ax, ay, w, w, z_lens, unit, name, frame, interpolation, outside, paths, None)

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

    def fingerprint(self) -> dict:
        """Canonical description of the numbers (cache keys, ``lens/cache.py``): the SHA-256 of the padded
        deflection arrays (little-endian float64, with their shapes), the homography, frame (deg), interpolation
        and z_lens."""
        h = hashlib.sha256()
        for a in (self.alpha_east, self.alpha_north):
            arr = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())
        return {"type": "DeflectionMapLens", "arrays_sha256": h.hexdigest(),
                "pix_from_frame": canonical_form(np.asarray(self.pix_from_frame, dtype=float)),
                "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "interpolation": self.interpolation, "z_lens": float(self.z_lens)}

    def pixel_coordinates(self, x_arcsec, y_arcsec):
        """Frame offsets (arcsec) -> 0-based fractional map pixels (axis 1, axis 2) via the homography."""
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        return pixel_coords(jnp.asarray(self._h()), x, y)

    def inside(self, x_arcsec, y_arcsec):
        """Boolean array: True where the point lies in the interpolation domain."""
        px, py = self.pixel_coordinates(x_arcsec, y_arcsec)
        ny, nx = self.shape
        return ((px >= -EDGE_TOL_PIX) & (px <= nx - 1 + EDGE_TOL_PIX)
                & (py >= -EDGE_TOL_PIX) & (py <= ny - 1 + EDGE_TOL_PIX))

    def check_footprint(self, x_arcsec, y_arcsec) -> None:
        """Raise :class:`FootprintError` if any (concrete) point falls outside the map; no-op on tracers."""
        if is_tracer(x_arcsec, y_arcsec):
            return
        x, y = np.broadcast_arrays(np.asarray(x_arcsec, dtype=float), np.asarray(y_arcsec, dtype=float))
        px, py = apply_h_np(self._h(), x, y)
        ny, nx = self.shape
        with np.errstate(invalid="ignore"):
            ok = ((px >= -EDGE_TOL_PIX) & (px <= nx - 1 + EDGE_TOL_PIX)
                  & (py >= -EDGE_TOL_PIX) & (py <= ny - 1 + EDGE_TOL_PIX))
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
        return interp(self.alpha_east, self.alpha_north, jnp.asarray(self._h()), x, y,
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
        geo = map_geometry(m.wcs, (ny, nx), frame, m.x_path)
        # alpha_new = J_new J_old^-1 alpha_old (both Jacobians at the map centre)
        r = geo.jacobian @ np.linalg.inv(m.jacobian)
        ae = r[0, 0] * self.alpha_east + r[0, 1] * self.alpha_north
        an = r[1, 0] * self.alpha_east + r[1, 1] * self.alpha_north
        vm = r @ m.vector_matrix
        info = MapInfo(m.wcs, m.x_path, m.y_path, m.unit, m.dtype, geo.jacobian, vm, geo.fit_error_pix,
                       geo.footprint, m.header_z_lens, m.lens_descriptor)
        return dataclasses.replace(self, frame=frame, alpha_east=ae, alpha_north=an,
                                   pix_from_frame=tuple33(geo.pix_from_frame), meta=info)


# =============================================================================================
# building from pixel-axis arrays (from_arrays, and read_hff_maps for files)
# =============================================================================================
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


def as_2d(data, path):
    """``data`` as a 2-D real array of at least 3 x 3 pixels (degenerate leading axes dropped), else a
    FileFormatError naming ``path``."""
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


def build_map_lens(data_x, data_y, wx, wy, z_lens, unit, name, frame, interpolation, outside, paths, header_z_lens,
           check_gradient: bool = True):
    """A :class:`DeflectionMapLens` from pixel-axis deflection maps (FITS axes 1/2, numpy order [j, i], in
    ``unit`` 'arcsec' or 'pixels', D_LS/D_S = 1) with their celestial WCS ``wx``/``wy``: validated (shapes, WCS,
    finite values, a gradient field unless ``check_gradient`` is False), converted to frame (East, North)
    arcsec, padded with Keys' ghost border. ``paths`` name the two maps in errors; ``header_z_lens`` is kept in
    :class:`MapInfo`."""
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
