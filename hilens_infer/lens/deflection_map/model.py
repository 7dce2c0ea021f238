"""The lens model of a deflection map: :class:`DeflectionMapLens` (a JAX pytree) and its :class:`MapInfo`.

Holds the data model: validation of the fields, the pytree protocol, the ``LensModel`` interface
(deflection, footprint check, source positions) evaluated through the kernels, and the variants
(other options, another frame). It imports ``kernels`` and ``geometry`` of this package and
``lens.base``, ``sky``, ``errors``, ``validate``, ``cosmology``; the constructors from files or arrays
import ``read`` inside the call (``read`` builds this class), never at module level.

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
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from astropy.wcs import WCS

from ...cosmology import Cosmology
from ...errors import FileFormatError, FootprintError, InputError
from ...sky import SkyFrame
from ...validate import in_range
from ..base import ray_shoot_single_plane, single_plane_efficiency
from .geometry import apply_h_np, map_geometry, tuple33
from .kernels import EDGE_TOL_PIX, interp, is_tracer, pixel_coords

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
    def from_fits(cls, x_path, y_path, z_lens: float, **kwargs) -> "DeflectionMapLens":
        """Same as :func:`read_hff_maps`."""
        from .read import read_hff_maps  # read builds this class: deferred import, no cycle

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
        from .read import _as_2d, _build  # read builds this class: deferred import, no cycle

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
