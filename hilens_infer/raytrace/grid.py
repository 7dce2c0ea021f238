"""Ray tracing: image-plane grids, the pixel-centre method, magnification, lensed images, image finding.

The method (METHOD.md, "Lensing"): surface brightness is conserved, so the lensed image is the
source profile evaluated at the source-plane position beta(theta) of each image-plane ray, and

    mu = (integral of the lensed image over the image plane) / (integral of the source).

Design for speed: the source-plane positions of a fixed set of image-plane rays depend only on
(lens, z_source). :func:`build_source_plane_grid` computes them once, for a region sized
automatically to hold every image of a source-plane circle; after that a draw of the disk costs
only a surface-density evaluation per ray (:meth:`SourcePlaneGrid.magnifications` is jitted and
vmapped over draws).

Grid construction:

1. a coarse lattice (``coarse_pixel_arcsec``) over the search box is ray-traced at its corners;
   a coarse cell is kept when the source-plane bounding box of its mapped corners and centre
   comes within the source radius of the source centre;
2. the kept set is dilated by one cell, and then grown ring by ring until the outermost ring
   adds less than ``converge_tol`` of the rays landing inside the source circle (the lensed flux
   of a uniform disk of that radius has converged);
3. every kept cell is split into fine pixels (``pixel_arcsec``), each traced with
   ``supersample`` x ``supersample`` sub-rays; pixels none of whose sub-rays land in the circle are
   dropped;
4. adaptive refinement (the finer option for compact sources): pixels crossed by a critical curve
   (the mapped sub-cells change orientation) or whose source-plane footprint exceeds
   ``refine_size_arcsec`` get ``refine_factor`` times more sub-rays per axis.

The source-plane magnification map is the 2-D histogram of ray positions on a source-plane grid
times the ray/cell area ratio (METHOD.md).
"""
from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from .cosmology import Cosmology, default_cosmology
from .errors import FootprintError, InputError
from .validate import in_range

#: number of rays traced per jitted call while building grids (bounds memory)
_TRACE_CHUNK = 1 << 16


# --------------------------------------------------------------------------------------------
# settings and tracing helpers
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GridSettings:
    """Accuracy settings of the ray tracer (defaults meet 0.2 % on the Obreschkow disk; see tests).

    pixel_arcsec: image-plane pixel; supersample: sub-rays per pixel per axis (pixel-centre method
    on sub-pixels); coarse_pixel_arcsec: cell of the region search (rounded to a multiple of the
    pixel); search_half_size_arcsec: half-size of the square searched for images, centred on
    ``search_centre_arcsec`` (the lens frame's origin by default); converge_tol: relative change of
    the in-circle ray count at which region growth stops; refine_factor / refine_size_arcsec:
    adaptive refinement of pixels on critical curves or with source-plane footprints larger than
    refine_size_arcsec (None: 1/4 of the source radius' natural scale given to the builder);
    tail_fraction: mass fraction of an HI disk left outside the traced circle; min_pixels_per_rd,
    min_pixels_per_thickness: the HI-disk resolution rules of :meth:`pixel_levels` (pixels per r_d and
    per q r_d); max_pixel_arcsec: the coarsest pixel a simulation (many draws, :meth:`pixel_levels`) may trace an
    HI disk that it resolves on (None: never coarser than pixel_arcsec; single disks and images keep
    pixel_arcsec). 0.4" pixels on log M_HI 10-11 disks agree with converged references to <= 3.8e-4
    (0.8": up to 1.5e-3 next to a caustic; docs/architecture.md).
    """

    pixel_arcsec: float = 0.2
    supersample: int = 1
    coarse_pixel_arcsec: float = 1.0
    search_half_size_arcsec: float = 100.0
    search_centre_arcsec: tuple[float, float] = (0.0, 0.0)
    converge_tol: float = 1e-6
    max_grow: int = 20
    refine_factor: int = 2
    refine_size_arcsec: float | None = None
    refine: bool = True
    tail_fraction: float = 1e-4
    min_pixels_per_rd: float = 2.0
    min_pixels_per_thickness: float = 0.5
    max_pixel_arcsec: float | None = 0.4

    def __post_init__(self):
        in_range("pixel_arcsec", self.pixel_arcsec, 0, None, lo_open=True, unit="arcsec")
        in_range("coarse_pixel_arcsec", self.coarse_pixel_arcsec, self.pixel_arcsec, None, unit="arcsec")
        in_range("search_half_size_arcsec", self.search_half_size_arcsec, 0, None, lo_open=True, unit="arcsec")
        if int(self.supersample) != self.supersample or self.supersample < 1:
            raise InputError(f"supersample must be a positive integer, got {self.supersample!r}")
        if int(self.refine_factor) != self.refine_factor or self.refine_factor < 1:
            raise InputError(f"refine_factor must be a positive integer, got {self.refine_factor!r}")
        in_range("converge_tol", self.converge_tol, 0, 1, lo_open=True)
        in_range("tail_fraction", self.tail_fraction, 0, 0.01, lo_open=True)
        in_range("min_pixels_per_rd", self.min_pixels_per_rd, 0, None)
        in_range("min_pixels_per_thickness", self.min_pixels_per_thickness, 0, None)
        if self.max_pixel_arcsec is not None:
            in_range("max_pixel_arcsec", self.max_pixel_arcsec, self.pixel_arcsec, None, unit="arcsec")

    def _resolves(self, rd, q, p):
        """Both rules of :meth:`pixel_levels` at pixel ``p`` (arrays)."""
        ok = np.ones(np.broadcast(rd, q, p).shape, bool)
        if self.min_pixels_per_rd > 0:
            ok &= rd / p >= self.min_pixels_per_rd
        if self.min_pixels_per_thickness > 0:
            ok &= q * rd / p >= self.min_pixels_per_thickness
        return ok

    @property
    def coarsest_level(self) -> int:
        """The lowest pixel level (<= 0): ``pixel_arcsec`` doubled up to ``max_pixel_arcsec``."""
        k = 0
        while self.max_pixel_arcsec is not None and self.pixel_arcsec * 2.0 ** (1 - k) <= self.max_pixel_arcsec:
            k -= 1
        return k

    def pixel_levels(self, r_d_arcsec, q=1.0, coarsen: bool = True) -> np.ndarray:
        """Pixel level k of disks of scale length ``r_d_arcsec`` [arcsec] and projected axis ratio ``q`` = cos i
        (floored at hi.disk.Q_MIN): level k has pixel ``pixel_arcsec / 2**k``. Disks that ``pixel_arcsec``
        does not resolve get the first halving that does (k > 0); with ``coarsen``, disks it resolves get the
        coarsest pixel up to ``max_pixel_arcsec`` that still does (k <= 0), else k = 0. Resolving: r_d / p >= min_pixels_per_rd and
        q r_d / p >= min_pixels_per_thickness. Vectorised over r_d and q (int array of their broadcast shape).
        """
        from .hi.disk import Q_MIN

        rd = np.asarray(r_d_arcsec, float)
        qq = np.maximum(np.asarray(q, float), Q_MIN)
        k = np.zeros(np.broadcast(rd, qq).shape, dtype=int)
        p = np.full(k.shape, float(self.pixel_arcsec))
        for _ in range(80):  # halving in floating point, exactly as the pixel of each level is formed
            bad = ~self._resolves(rd, qq, p)
            if not bad.any():
                break
            p = np.where(bad, 0.5 * p, p)
            k = k + bad
        up = (k == 0) & coarsen
        for _ in range(-self.coarsest_level if coarsen else 0):  # doubling while the doubled pixel still resolves the disk
            up &= self._resolves(rd, qq, 2.0 * p)
            if not up.any():
                break
            p = np.where(up, 2.0 * p, p)
            k = k - up
        return k

    def at_level(self, k: int) -> "GridSettings":
        """These settings with the pixel of level ``k`` (``pixel_arcsec / 2**k``; the coarse search cell at least
        one pixel)."""
        if k == 0:
            return self
        p = self.pixel_arcsec / 2.0 ** int(k)
        return dataclasses.replace(self, pixel_arcsec=p, coarse_pixel_arcsec=max(self.coarse_pixel_arcsec, p))

    def for_disk(self, r_d_min_arcsec: float, q_min: float = 1.0) -> "GridSettings":
        """These settings with the pixel halved until it resolves the smallest disk (:meth:`pixel_levels`
        without coarsening: an explicit pixel is never made coarser for a single disk or image).

        ``r_d_min_arcsec``: smallest scale length (arcsec); ``q_min``: smallest projected axis ratio
        cos i of the disks (floored at hi.disk.Q_MIN). Requires r_d / p >= min_pixels_per_rd and
        q r_d / p >= min_pixels_per_thickness.
        """
        return self.at_level(int(self.pixel_levels(r_d_min_arcsec, q_min, coarsen=False)))

    def describe(self) -> dict:
        """Settings as a flat dict (for metadata and FITS headers)."""
        d = dataclasses.asdict(self)
        d["search_centre_arcsec"] = list(self.search_centre_arcsec)
        return d


#: jitted deflection / trace functions per lens (LRU): compiling one per grid cost ~0.1 s each
_JITS: "OrderedDict[tuple, tuple]" = OrderedDict()
_JIT_LIMIT = 16


def _jitted(lens, z_source=None, cosmology=None):
    """A jitted alpha(theta) of ``lens`` (``z_source`` None) or beta(theta) at ``z_source``, cached per lens."""
    key = (id(lens), None if z_source is None else float(z_source), id(cosmology))
    hit = _JITS.get(key)
    if hit is not None and hit[0] is lens and hit[1] is cosmology:
        _JITS.move_to_end(key)
        return hit[2]
    if z_source is None:
        fn = jax.jit(lambda x, y: lens.deflection_arcsec(x, y))
    else:
        fn = jax.jit(lambda x, y: lens.source_positions(x, y, z_source, cosmology))
    _JITS[key] = (lens, cosmology, fn)
    while len(_JITS) > _JIT_LIMIT:
        _JITS.popitem(last=False)
    return fn


def _shooter(lens, z_source: float, cosmology: Cosmology | None):
    """beta(theta) for one lens and source redshift, traced in chunks (NumPy in and out, arcsec; the returned
    function takes ``finite=False`` to return non-finite positions instead of raising)."""
    return _Tracer(lens, z_source, cosmology).points


def _chunked(fn, x, y):
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    n = x.size
    ox = np.empty(n)
    oy = np.empty(n)
    chunk = _TRACE_CHUNK if n > _TRACE_CHUNK // 4 else max(1024, 1 << int(np.ceil(np.log2(max(n, 1)))))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        cx = np.zeros(chunk)
        cy = np.zeros(chunk)
        cx[: stop - start] = x[start:stop]
        cy[: stop - start] = y[start:stop]
        rx, ry = fn(cx, cy)
        ox[start:stop] = np.asarray(rx)[: stop - start]
        oy[start:stop] = np.asarray(ry)[: stop - start]
    return ox, oy


def warm_up_tracer(lens, z_source: float, cosmology: Cosmology | None = None) -> float:
    """Compile the ray shooter of ``lens`` at ``z_source`` for every chunk shape :func:`_chunked` uses
    (seconds taken; once per process and lens, or per redshift for multi-plane lenses)."""
    t0 = time.perf_counter()
    tr = _Tracer(lens, z_source, cosmology)
    c = lens.footprint() if hasattr(lens, "footprint") else None  # trace inside a map's footprint
    x0, y0 = (0.5 * (c[0] + c[1]), 0.5 * (c[2] + c[3])) if c is not None else (0.0, 0.0)
    small = 1024
    while small <= _TRACE_CHUNK // 4:  # the shapes of _chunked: powers of two up to a quarter chunk, then a chunk
        _chunked(tr._fn, np.full(small, x0), np.full(small, y0))
        small *= 2
    _chunked(tr._fn, np.full(_TRACE_CHUNK, x0), np.full(_TRACE_CHUNK, y0))
    return time.perf_counter() - t0


class _Tracer:
    """Source-plane positions beta (arcsec) for one (lens, z_source).

    Single-plane lenses (``linear_efficiency``): beta = theta - (D_LS/D_S) alpha(theta) with one compiled
    alpha per lens, shared by every source redshift (lens/base.py); otherwise one compiled multi-plane
    trace per (lens, z_source).
    """

    def __init__(self, lens, z_source, cosmology):
        self.lens = lens
        self.z_source = float(z_source)
        self.cosmology = cosmology
        lin = getattr(lens, "linear_efficiency", None)
        self.eff = None if lin is None else float(lin(z_source, cosmology))
        self._fn = _jitted(lens) if self.eff is not None else _jitted(lens, z_source, cosmology)

    def points(self, x, y, finite: bool = True):
        """beta (arcsec) of arbitrary image-plane points (flattened NumPy arrays); ``finite``: raise a named
        error if any is not finite (else return them as they are)."""
        if self.eff is None:
            bx, by = _chunked(self._fn, x, y)
        else:
            x = np.asarray(x, dtype=float).ravel()
            y = np.asarray(y, dtype=float).ravel()
            ax, ay = _chunked(self._fn, x, y)
            bx, by = x - self.eff * ax, y - self.eff * ay
        return _finite(bx, by) if finite else (bx, by)


#: coarse-lattice footprints per (lens, z, cosmology, cell, box) (LRU): shared by every pixel level of one
#: source, so a source's levels trace the search box once
_COARSE: "OrderedDict[tuple, tuple]" = OrderedDict()
_COARSE_LIMIT = 8


def _coarse_footprints(tracer: _Tracer, cp: float, Imin: int, Imax: int, Jmin: int, Jmax: int) -> np.ndarray:
    """Source-plane bounding boxes (4, nI, nJ: x min, x max, y min, y max; arcsec) of the coarse cells
    I in [Imin, Imax), J in [Jmin, Jmax) of size ``cp``, from the mapped corners and centre of each cell.

    Cell (I, J) spans x in [-(I + 1) cp, -I cp], y in [J cp, (J + 1) cp] (x grows East, I West). The
    fine pixels assigned to it are offset from this by half a fine pixel; the selection is dilated by a
    cell and grown until converged, so the bounding boxes need not be exact. The traced lattice is
    cached (deflections of single-plane lenses, shared by every redshift; else source positions).
    """
    ex = -np.arange(Imin, Imax + 1) * cp
    ey = np.arange(Jmin, Jmax + 1) * cp
    EX, EY = np.meshgrid(ex, ey, indexing="ij")
    CX = 0.5 * (EX[:-1, :-1] + EX[1:, 1:])
    CY = 0.5 * (EY[:-1, :-1] + EY[1:, 1:])
    x = np.concatenate([EX.ravel(), CX.ravel()])
    y = np.concatenate([EY.ravel(), CY.ravel()])
    box = (round(cp, 12), Imin, Imax, Jmin, Jmax)
    if tracer.eff is not None:
        key = (id(tracer.lens), "alpha") + box
    else:
        key = (id(tracer.lens), tracer.z_source, id(tracer.cosmology)) + box
    hit = _COARSE.get(key)
    if hit is not None and hit[0] is tracer.lens and hit[1] is tracer.cosmology:
        _COARSE.move_to_end(key)
        a, b = hit[2]
    else:
        a, b = _chunked(tracer._fn, x, y)
        _COARSE[key] = (tracer.lens, tracer.cosmology, (a, b))
        while len(_COARSE) > _COARSE_LIMIT:
            _COARSE.popitem(last=False)
    bx, by = (x - tracer.eff * a, y - tracer.eff * b) if tracer.eff is not None else (a, b)
    bx, by = _finite(bx, by)
    nc = EX.size
    bxc, byc = bx[:nc].reshape(EX.shape), by[:nc].reshape(EX.shape)
    bxm, bym = bx[nc:].reshape(CX.shape), by[nc:].reshape(CX.shape)
    out = np.empty((4,) + CX.shape)
    for k, (c, mid) in enumerate(((bxc, bxm), (byc, bym))):
        st = (c[:-1, :-1], c[1:, :-1], c[:-1, 1:], c[1:, 1:], mid)
        out[2 * k] = np.minimum.reduce(st)
        out[2 * k + 1] = np.maximum.reduce(st)
    return out


def _finite(bx, by):
    if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(by))):
        raise InputError("the lens model returned non-finite deflections (rays outside its footprint?)")
    return bx, by


# --------------------------------------------------------------------------------------------
# source profiles
# --------------------------------------------------------------------------------------------
class SourceProfile(NamedTuple):
    """A source model: ``density(bx, by, params)`` (per arcsec^2) and its exact ``total(params)``."""

    density: Callable
    total: Callable


def _uniform_disk_density(bx, by, p):
    r2 = (bx - p["x0"]) ** 2 + (by - p["y0"]) ** 2
    return jnp.where(r2 < p["radius"] ** 2, p["amplitude"], 0.0)


#: uniform disk of radius ``radius`` (arcsec) and surface brightness ``amplitude``: exact SIS solutions
UNIFORM_DISK = SourceProfile(_uniform_disk_density, lambda p: p["amplitude"] * jnp.pi * p["radius"] ** 2)


def _gaussian_density(bx, by, p):
    r2 = (bx - p["x0"]) ** 2 + (by - p["y0"]) ** 2
    return p["flux"] / (2 * jnp.pi * p["sigma"] ** 2) * jnp.exp(-0.5 * r2 / p["sigma"] ** 2)


#: circular Gaussian of total ``flux`` and width ``sigma`` (arcsec): compact-source tests
GAUSSIAN = SourceProfile(_gaussian_density, lambda p: p["flux"])


def _hi_disk_density(bx, by, p):
    from .hi.disk import projected_surface_density

    return projected_surface_density(bx, by, p["x0"], p["y0"], p["r_d_arcsec"], p["r_c"], p["mass"],
                                     p["inc_rad"], p["pa_rad"])


#: the Obreschkow et al. 2009 HI disk (hi.disk), normalised so its integral is ``mass``
HI_DISK = SourceProfile(_hi_disk_density, lambda p: p["mass"])


# --------------------------------------------------------------------------------------------
# the cached grid
# --------------------------------------------------------------------------------------------
@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class SourcePlaneGrid:
    """Image-plane rays and their cached source-plane positions, for one lens and source redshift.

    Pixel (i, j) of the fine lattice has its centre at x = -i * pixel, y = j * pixel (arcsec, frame
    offsets), so i grows towards the West as FITS axis 1 of a North-up image.

    Arrays: ``ij`` (n_pix, 2) lattice indices of the kept pixels; ``bx``, ``by`` (n_pix, s^2)
    source-plane positions of their sub-rays; ``ref_rows`` indices of refined pixels (in ``ij``)
    with ``rbx``, ``rby`` (n_ref, (s r)^2); those pixels use the refined values instead.
    """

    bx: np.ndarray
    by: np.ndarray
    rbx: np.ndarray
    rby: np.ndarray
    ref_rows: np.ndarray = field(metadata={"static": True})
    ij: np.ndarray = field(metadata={"static": True})
    pixel_arcsec: float = field(metadata={"static": True})
    z_source: float = field(metadata={"static": True})
    centre_arcsec: tuple = field(metadata={"static": True})
    radius_arcsec: float = field(metadata={"static": True})
    settings: GridSettings = field(metadata={"static": True})
    lens_name: str = field(metadata={"static": True})
    frame: object = field(metadata={"static": True})
    info: dict = field(default_factory=dict, metadata={"static": True})

    # pytree: arrays are leaves, everything else is static (hashed by id for jit caching)
    def tree_flatten(self):
        leaves = (self.bx, self.by, self.rbx, self.rby)
        aux = (self.ref_rows, self.ij, self.pixel_arcsec, self.z_source, self.centre_arcsec, self.radius_arcsec,
               self.settings, self.lens_name, self.frame, self.info)
        return leaves, _Static(aux)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(*leaves, *aux.value)

    @property
    def n_pixels(self) -> int:
        """Number of image-plane pixels kept."""
        return int(self.ij.shape[0])

    @property
    def n_rays(self) -> int:
        """Number of rays evaluated per draw."""
        return int(self.bx.size + self.rbx.size)

    def _normal_mask(self) -> np.ndarray:
        m = np.ones(self.n_pixels, dtype=bool)
        m[self.ref_rows] = False
        return m

    def pixel_values(self, profile: SourceProfile, params) -> jax.Array:
        """Mean source density over each kept pixel's sub-rays (per arcsec^2), shape (n_pix,)."""
        v = jnp.mean(profile.density(self.bx, self.by, params), axis=-1)
        if self.rbx.shape[0]:
            vr = jnp.mean(profile.density(self.rbx, self.rby, params), axis=-1)
            v = v.at[jnp.asarray(self.ref_rows)].set(vr)
        return v

    def ray_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, weight) of every ray that enters mu, NumPy (arcsec, arcsec, arcsec^2): plain sub-rays weighted
        p^2/s^2, the sub-rays of refined pixels p^2/(s r)^2 (their plain sub-rays dropped)."""
        keep = self._normal_mask()
        bx, by, rbx, rby = (np.asarray(a) for a in (self.bx, self.by, self.rbx, self.rby))
        x = np.concatenate([bx[keep].ravel(), rbx.ravel()])
        y = np.concatenate([by[keep].ravel(), rby.ravel()])
        w = np.full(x.size, self.pixel_arcsec**2 / bx.shape[1])
        w[int(keep.sum()) * bx.shape[1]:] = self.pixel_arcsec**2 / max(rbx.shape[1], 1)
        return x, y, w

    def ray_table(self):
        """:meth:`ray_arrays` as device arrays, cached."""
        t = getattr(self, "_ray_table_cache", None)
        if t is None:
            t = tuple(jax.device_put(a) for a in self.ray_arrays())
            object.__setattr__(self, "_ray_table_cache", t)  # frozen dataclass: a private memo
        return t

    def magnification(self, profile: SourceProfile, params) -> jax.Array:
        """Total magnification mu = lensed integral / source integral (METHOD.md) for one source."""
        x, y, w = self.ray_table()
        return jnp.sum(w * profile.density(x, y, params)) / profile.total(params)

    def magnifications(self, profile: SourceProfile, params, batch: int | None = None,
                       precision: str = "float32") -> np.ndarray:
        """mu for many draws: ``params`` is a dict of arrays with a leading draw axis.

        For :data:`HI_DISK` the draws go through the grid's :class:`RayTable` (each draw sums only the
        rays within its own tail radius; ``precision`` "float32" by default, |d mu| / mu ~ 1e-8, or
        "float64"; ``batch`` is not used). Other profiles are vmapped in batches of ``batch`` (default: sized
        to ~2e7 ray evaluations) under one jitted function in float64; after the first call each draw costs one
        density evaluation per ray.
        """
        n = int(np.shape(next(iter(params.values())))[0])
        if profile is HI_DISK:
            t = getattr(self, "_ray_table_sorted", None)
            if t is None:
                t = RayTable.from_grid(self)
                object.__setattr__(self, "_ray_table_sorted", t)  # frozen dataclass: a private memo
            return t.magnifications(params, precision=precision)
        if batch is None:
            batch = int(max(1, min(n, 2e7 // max(self.n_rays, 1))))
        fn = _batched_mu(profile)
        x, y, w = self.ray_table()
        out = np.empty(n)
        for start in range(0, n, batch):
            stop = min(start + batch, n)
            chunk = {k: jnp.asarray(np.asarray(v)[start:stop]) for k, v in params.items()}
            if stop - start < batch:  # pad: one compiled shape
                chunk = {k: jnp.concatenate([v, jnp.repeat(v[-1:], batch - (stop - start), axis=0)])
                         for k, v in chunk.items()}
            out[start:stop] = np.asarray(fn(x, y, w, chunk))[: stop - start]
        return out

    # ---- products --------------------------------------------------------------------------
    def lattice_bounds(self):
        """(i0, i1, j0, j1) inclusive lattice bounds of the kept pixels."""
        return (int(self.ij[:, 0].min()), int(self.ij[:, 0].max()), int(self.ij[:, 1].min()),
                int(self.ij[:, 1].max()))

    def image(self, profile: SourceProfile, params, pad: int = 2):
        """The lensed image on the bounding lattice: (array[ny, nx] per arcsec^2, centre_x, centre_y) in arcsec."""
        i0, i1, j0, j1 = self.lattice_bounds()
        i0 -= pad
        j0 -= pad
        i1 += pad
        j1 += pad
        img = np.zeros((j1 - j0 + 1, i1 - i0 + 1))
        vals = np.asarray(self.pixel_values(profile, params))
        img[self.ij[:, 1] - j0, self.ij[:, 0] - i0] = vals
        p = self.pixel_arcsec
        cx = -0.5 * (i0 + i1) * p
        cy = 0.5 * (j0 + j1) * p
        return img, cx, cy

    def source_magnification_map(self, cell_arcsec: float | None = None, half_size_arcsec: float | None = None):
        """Source-plane magnification map around the source: 2-D histogram of rays times area ratio.

        Returns (mu_map[ny, nx], x_edges, y_edges) in the frame (x East: column 0 is the *West* edge
        so the array displays North-up East-left like the image). Complete only within
        ``radius_arcsec`` of the source centre (rays were kept only for that circle).
        """
        h = half_size_arcsec or self.radius_arcsec
        c = cell_arcsec or max(h / 100.0, self.pixel_arcsec / 4)
        n = int(np.ceil(2 * h / c))
        x0, y0 = self.centre_arcsec
        xe = x0 + h - np.arange(n + 1) * c  # decreasing: West to the right
        ye = y0 - h + np.arange(n + 1) * c
        bx, by, w = self.ray_arrays()
        hist, _, _ = np.histogram2d(by, -bx, bins=[ye, -xe], weights=w)
        return hist / c**2, xe, ye


class _Static:
    """Wraps static pytree aux data; equality by identity of the wrapped arrays keeps jit caching cheap."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return hash(tuple(id(v) for v in self.value))

    def __eq__(self, other):
        return isinstance(other, _Static) and all(a is b for a, b in zip(self.value, other.value))


_MU_FUNCS: dict = {}


def _batched_mu(profile: SourceProfile):
    fn = _MU_FUNCS.get(profile)
    if fn is None:
        # lax.map (one fused reduction per draw) beats vmap's (draws, rays) blocks on CPU caches
        fn = jax.jit(lambda x, y, w, p: jax.lax.map(
            lambda q: jnp.sum(w * profile.density(x, y, q)) / profile.total(q), p))
        _MU_FUNCS[profile] = fn
    return fn


# --------------------------------------------------------------------------------------------
# many draws of one HI disk: the sorted ray table
# --------------------------------------------------------------------------------------------
def _pow2_at_least(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(n, 1)))))


#: ray-count buckets of the evaluation: multiples of 1024 near 1024 x 2^(j/2), shared by every table so
#: compiled shapes are reused
_BUCKETS = np.unique(1024 * np.ceil(2.0 ** (np.arange(0, 48) / 2.0)).astype(np.int64))
#: draws per evaluator call: compiled shapes are (bucket size,) x (1, 2, 4, ..., 64 draws)
_EVAL_BATCH = 64
#: the HI_DISK parameters in the column order of the evaluators' (draws, 7) input
_DISK_KEYS = ("x0", "y0", "r_d_arcsec", "r_c", "mass", "inc_rad", "pa_rad")
#: rays summed in float32 before the partial sums are added in float64 (bounds float32 rounding to 1024 eps)
_BLOCK = 1024


class RayTable:
    """A grid's rays as one flat table sorted by source-plane distance from the grid centre.

    Each ray carries its quadrature weight: pixel^2 / s^2 for the s x s sub-rays of a plain pixel,
    pixel^2 / (s r)^2 for the sub-rays of a refined pixel (whose plain sub-rays are dropped), so
    sum_i w_i Sigma(beta_i) is exactly what :meth:`SourcePlaneGrid.magnification` sums (METHOD.md:
    mu = lensed integral / source integral). Sorting by distance lets a draw evaluate only the
    rays within its own tail radius (:func:`hi_disk_radius_arcsec`): the rest carry less than
    ~``tail_fraction`` of its mass. The table is padded to a size of :data:`_BUCKETS` (weight 0,
    far away) so that compiled evaluators are shared between tables.

    ``precision="float32"`` (default) evaluates the disk on float32 offsets from the grid centre and
    sums blocks of 1024 rays in float32, the block sums in float64: measured |d mu| / mu ~ 1e-8 (the
    accuracy budget of the ray tracer is 2e-3), at about half the cost of float64 on CPUs (twice the
    SIMD lanes). ``"float64"`` sums exactly what :meth:`SourcePlaneGrid.magnification` sums.
    """

    def __init__(self, bx, by, w, centre_arcsec, radius_arcsec: float, tail_fraction: float):
        cx, cy = (float(v) for v in centre_arcsec)
        dx, dy, w = np.asarray(bx, float) - cx, np.asarray(by, float) - cy, np.asarray(w, float)
        d = np.hypot(dx, dy)
        # sorted by distance quantised to 2^16 shells (a linear-time radix sort, ~5x faster than sorting
        # floats); a prefix cut at distance D keeps every ray of every shell starting within D, so every
        # ray with d <= D (plus at most the rest of one shell of width max(d) / 65535)
        shell = float(d.max()) / 65535.0 if d.size and d.max() > 0 else 1.0
        key = np.minimum(d / shell, 65535).astype(np.uint16)
        order = np.argsort(key, kind="stable")
        self.n = int(d.size)
        self.size = int(_BUCKETS[np.searchsorted(_BUCKETS, self.n)])
        self._shell = shell
        self._key = key[order].astype(np.int32)  # sorted shell indices: a shell's inner edge is key * shell
        self.dx, self.dy, self.w = (np.empty(self.size) for _ in range(3))
        for src, dst, fill in ((dx, self.dx, 1e6), (dy, self.dy, 1e6), (w, self.w, 0.0)):
            np.take(src, order, out=dst[: self.n])
            dst[self.n:] = fill  # padding: far away, weight 0
        self.centre_arcsec = (cx, cy)
        self.radius_arcsec = float(radius_arcsec)
        self.tail_fraction = float(tail_fraction)
        self._device: dict = {}

    @classmethod
    def from_grid(cls, g: "SourcePlaneGrid") -> "RayTable":
        """The table of every ray of ``g`` with its quadrature weight."""
        return cls(*g.ray_arrays(), g.centre_arcsec, g.radius_arcsec, g.settings.tail_fraction)

    def _arrays(self, size: int, precision: str):
        key = (size, precision)
        hit = self._device.get(key)
        if hit is None:
            dt = np.float32 if precision == "float32" else np.float64
            # device_put, not jnp.asarray: the latter compiles a staging function per new shape
            hit = tuple(jax.device_put(np.ascontiguousarray(a[:size], dtype=dt)) for a in (self.dx, self.dy, self.w))
            self._device[key] = hit
        return hit

    def rays_within_tail(self, r_d_arcsec) -> np.ndarray:
        """Number of rays (the sorted prefix) within the tail radius of disks of scale ``r_d_arcsec`` [arcsec]."""
        x = hi_disk_radius_arcsec(1.0, self.tail_fraction)  # tail radius in units of r_d
        r = x * np.asarray(r_d_arcsec, float) / self._shell
        # every ray of a shell whose inner edge (key * shell) lies within the radius
        k = np.minimum(np.floor(r), 65536.0).astype(np.int64)
        return np.minimum(np.searchsorted(self._key, k, side="right"), self.n)

    def magnifications(self, params: dict, precision: str = "float32") -> np.ndarray:
        """mu of each draw (``params``: arrays of :data:`HI_DISK` parameters, positions in the grid's frame,
        arcsec) over the rays within its tail radius."""
        if precision not in ("float32", "float64"):
            raise InputError(f"precision must be 'float32' or 'float64', got {precision!r}")
        rd = np.asarray(params["r_d_arcsec"], float)
        k = self.rays_within_tail(rd)
        need = _BUCKETS[np.minimum(np.searchsorted(_BUCKETS, k), np.searchsorted(_BUCKETS, self.size))]
        need = np.minimum(need, self.size)
        cx, cy = self.centre_arcsec
        # one (n, 7) float64 array: a single host-to-device transfer per call
        q_all = np.stack([np.broadcast_to(np.asarray(params[k], float), rd.shape) for k in _DISK_KEYS], axis=1)
        q_all[:, 0] -= cx
        q_all[:, 1] -= cy
        fn = _eval_rays32 if precision == "float32" else _eval_rays64
        out = np.empty(rd.size)
        for size in np.unique(need):
            sel = np.nonzero(need == size)[0]
            bx, by, w = self._arrays(int(size), precision)
            for s0 in range(0, sel.size, _EVAL_BATCH):  # batches of 64 (the last one 1, 2, 4, ... 32, padded)
                part = sel[s0:s0 + _EVAL_BATCH]
                b = min(_EVAL_BATCH, _pow2_at_least(part.size))
                idx = np.concatenate([part, np.full(b - part.size, part[-1])])
                out[part] = np.asarray(fn(bx, by, w, q_all[idx]))[: part.size]
        return out


def warm_up(max_rays: int = 1 << 21, precision: str = "float32") -> float:
    """Compile the ray evaluator for every bucket size up to ``max_rays`` (seconds taken); once per process."""
    t0 = time.perf_counter()
    fn = _eval_rays32 if precision == "float32" else _eval_rays64
    dt = jnp.float32 if precision == "float32" else jnp.float64
    for b in (1, 2, 4, 8, 16, 32, 64):
        q = np.tile(np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.5, 0.5]), (b, 1))
        for size in _BUCKETS[: int(np.searchsorted(_BUCKETS, max_rays)) + 1]:
            z = jnp.zeros(int(size), dtype=dt)
            fn(z, z, z, q).block_until_ready()
    return time.perf_counter() - t0


def _eval_rays64(bx, by, w, q):
    """sum_i w_i Sigma(beta_i) / M for each draw of ``q`` (draws, 7) in float64: the generic profile evaluator
    (:func:`_batched_mu`) on :data:`HI_DISK`."""
    return _batched_mu(HI_DISK)(bx, by, w, {k: q[:, i] for i, k in enumerate(_DISK_KEYS)})


@jax.jit
def _eval_rays32(bx, by, w, q):
    """sum_i w_i Sigma(beta_i) / M per draw as :func:`_eval_rays64`, on float32 rays: the disk shape in float32 (the amplitude, a constant, is
    applied in float64), blocks of :data:`_BLOCK` rays summed in float32, the block sums in float64.

    The shape is hi.disk's exp(-x) / (1 + R_c exp(-1.6 x)) = e^5 / (1 + R_c e^8) with e = exp(-x/5)
    (Obreschkow et al. 2009, ApJ 698, 1467; hi.disk.sigma_hi_msun_per_kpc2); the factors 1/5, 1/r_d and 1/q are folded into the rotation
    so that e = exp(-|A (beta - beta_0)|). Blocks are summed by a dot product with ones (vectorised).
    """
    from .hi.disk import disk_constants

    f = jnp.float32

    def one(p):
        c = disk_constants(*(p[i] for i in range(7)))
        k = 0.2 * c.inv_rd
        a11, a12 = f(k * c.sin_pa), f(k * c.cos_pa)
        a21, a22 = f(k * c.inv_q * c.cos_pa), f(-k * c.inv_q * c.sin_pa)
        dx = bx - f(c.x0)
        dy = by - f(c.y0)
        u = dx * a11 + dy * a12
        v = dx * a21 + dy * a22
        e = jnp.exp(-jnp.sqrt(u * u + v * v))
        e4 = (e * e) * (e * e)
        val = (w * (e4 * e) / (1.0 + f(c.r_c) * (e4 * e4))).reshape(-1, _BLOCK)
        part = jnp.dot(val, jnp.ones(_BLOCK, dtype=f), preferred_element_type=f)
        return jnp.sum(part.astype(jnp.float64)) * c.amp / p[4]

    return jax.lax.map(one, q)


def _sub_offsets(s: int) -> np.ndarray:
    """Offsets (units of the pixel) of an s x s sub-ray lattice centred in the pixel."""
    return (np.arange(s) + 0.5) / s - 0.5


def build_source_plane_grid(lens, z_source: float, centre_arcsec, radius_arcsec: float,
                            settings: GridSettings | None = None, cosmology: Cosmology | None = None,
                            progress: bool = False) -> SourcePlaneGrid:
    """Trace rays for every image of the source-plane circle (centre, radius) and cache them.

    ``centre_arcsec`` (x East, y North) and ``radius_arcsec`` are in the lens frame's source plane;
    the radius must enclose the source (for an HI disk, several scale lengths of the largest disk
    that will be drawn: :func:`hi_disk_radius_arcsec`). ``cosmology`` sets D_LS/D_S (None: the lens
    model's default, Planck15 for analytic and map lenses).
    """
    st = settings or GridSettings()
    in_range("radius_arcsec", radius_arcsec, 0, None, lo_open=True, unit="arcsec")
    xs, ys = (float(v) for v in centre_arcsec)
    p = st.pixel_arcsec
    m = max(1, int(round(st.coarse_pixel_arcsec / p)))
    cp = m * p
    tracer = _Tracer(lens, z_source, cosmology)

    # coarse lattice: cell (I, J) holds fine pixels i in [I m, I m + m), j likewise
    cx0, cy0 = st.search_centre_arcsec
    H = st.search_half_size_arcsec
    bx0, bx1, by0, by1 = cx0 - H, cx0 + H, cy0 - H, cy0 + H
    fp = lens.footprint() if hasattr(lens, "footprint") else None
    if fp is not None:
        # a map is defined only inside its footprint: search there (one coarse cell inside its edge)
        fx0, fx1, fy0, fy1 = (float(v) for v in fp)
        if not (fx0 + cp <= xs <= fx1 - cp and fy0 + cp <= ys <= fy1 - cp):
            raise FootprintError(f"source position ({xs:.3f}, {ys:.3f}) arcsec lies outside the footprint of lens "
                                 f"model {getattr(lens, 'name', '?')}: x in [{fx0:.1f}, {fx1:.1f}], "
                                 f"y in [{fy0:.1f}, {fy1:.1f}] arcsec")
        bx0, bx1 = max(bx0, fx0 + cp), min(bx1, fx1 - cp)
        by0, by1 = max(by0, fy0 + cp), min(by1, fy1 - cp)
    Imin = int(np.ceil(-bx1 / cp))
    Imax = int(np.floor(-bx0 / cp))
    Jmin = int(np.ceil(by0 / cp))
    Jmax = int(np.floor(by1 / cp))
    nI, nJ = Imax - Imin, Jmax - Jmin
    if nI * nJ > 4e6:
        raise InputError(f"search region too large for coarse_pixel_arcsec={st.coarse_pixel_arcsec}: "
                         f"{nI} x {nJ} cells; reduce search_half_size_arcsec or raise coarse_pixel_arcsec")
    fx_lo, fx_hi, fy_lo, fy_hi = _coarse_footprints(tracer, cp, Imin, Imax, Jmin, Jmax)
    dx = np.maximum(np.maximum(fx_lo - xs, xs - fx_hi), 0.0)
    dy = np.maximum(np.maximum(fy_lo - ys, ys - fy_hi), 0.0)
    sel = dx**2 + dy**2 < radius_arcsec**2
    if not sel.any():
        raise InputError(f"no image of the source at ({xs:.3f}, {ys:.3f}) arcsec (radius {radius_arcsec:.3f}) "
                         f"was found inside the search box of half-size {H} arcsec about {st.search_centre_arcsec}")
    sel = ndimage.binary_dilation(sel, structure=np.ones((3, 3), bool))

    s = st.supersample
    off = _sub_offsets(s)
    OX, OY = np.meshgrid(off, off, indexing="ij")
    sub_dx = (-OX * p).ravel()  # i grows West: x decreases
    sub_dy = (OY * p).ravel()
    r2max = radius_arcsec**2
    a_m = np.arange(m)

    def pixel_indices(I, J):
        """Fine-lattice indices (n_cells, m, m) of the pixels of coarse cells (I, J)."""
        fi = np.broadcast_to((I[:, None] * m + a_m)[:, :, None], (I.size, m, m))
        fj = np.broadcast_to((J[:, None] * m + a_m)[:, None, :], (J.size, m, m))
        return fi, fj

    def trace_cells(cells_mask):
        """(I, J) of the cells, their sub-rays' beta (n_cells, m m, s^2) and which land in the circle."""
        I, J = np.nonzero(cells_mask)
        I = I + Imin
        J = J + Jmin
        fi, fj = pixel_indices(I, J)
        rx, ry = tracer.points(-fi[..., None] * p + sub_dx, fj[..., None] * p + sub_dy)  # (n, m, m, s^2)
        rx = rx.reshape(I.size, m * m, s * s)
        ry = ry.reshape(I.size, m * m, s * s)
        return I, J, rx, ry, (rx - xs) ** 2 + (ry - ys) ** 2 < r2max

    parts = [trace_cells(sel)]
    total_in = int(parts[0][4].sum())
    grown = 0
    added = 0
    for grown in range(1, st.max_grow + 1):
        ring = ndimage.binary_dilation(sel, structure=np.ones((3, 3), bool)) & ~sel
        if not ring.any():
            break
        parts.append(trace_cells(ring))
        added = int(parts[-1][4].sum())
        sel = sel | ring
        total_in += added
        if added <= st.converge_tol * max(total_in, 1):
            break
    else:
        raise InputError(f"image region did not converge after {st.max_grow} rings (last ring added {added} of "
                         f"{total_in} rays); increase search_half_size_arcsec or coarse_pixel_arcsec")
    I, J, rx, ry, inside = (np.concatenate([q[k] for q in parts]) for k in range(5))
    if sel[0, :].any() or sel[-1, :].any() or sel[:, 0].any() or sel[:, -1].any():
        # rays in the outer coarse ring are allowed only if none lands in the circle
        edge = np.isin(I, [Imin, Imax - 1]) | np.isin(J, [Jmin, Jmax - 1])
        if int(inside[edge].sum()):
            where = "the lens model's footprint" if fp is not None else f"the search box (half-size {H} arcsec)"
            raise InputError(f"images of the source reach the edge of {where}: enlarge "
                             f"GridSettings.search_half_size_arcsec or use a larger map")

    keep = inside.any(axis=2)                                              # (n_cells, m m)
    crit = None
    if st.refine and st.refine_factor > 1 and keep.any():
        crit = _crosses_critical_blocks(I, J, (rx.mean(2) - xs).reshape(-1, m, m), (ry.mean(2) - ys).reshape(-1, m, m))
        crit = crit.reshape(keep.shape)[keep]
    fi, fj = (f.reshape(keep.shape) for f in pixel_indices(I, J))
    ij = np.stack([fi[keep], fj[keep]], axis=1)
    rx, ry = rx[keep], ry[keep]

    # adaptive refinement: critical-curve crossings and large source-plane footprints
    ref_rows = np.zeros(0, dtype=int)
    rbx = np.zeros((0, (s * st.refine_factor) ** 2))
    rby = np.zeros_like(rbx)
    if crit is not None and ij.shape[0]:
        size = np.maximum(rx.max(1) - rx.min(1), ry.max(1) - ry.min(1))
        rsize = st.refine_size_arcsec if st.refine_size_arcsec is not None else np.inf
        ref_rows = np.nonzero(crit | (size > rsize))[0]
        if ref_rows.size:
            sr = s * st.refine_factor
            roff = _sub_offsets(sr)
            ROX, ROY = np.meshgrid(roff, roff, indexing="ij")
            xc = -ij[ref_rows, 0] * p
            yc = ij[ref_rows, 1] * p
            qx, qy = tracer.points((xc[:, None] - ROX.ravel()[None, :] * p).ravel(),
                                   (yc[:, None] + ROY.ravel()[None, :] * p).ravel())
            rbx = qx.reshape(-1, sr * sr)
            rby = qy.reshape(-1, sr * sr)
    info = {"n_coarse_cells": int(sel.sum()), "grow_rings": grown, "n_pixels": int(ij.shape[0]),
            "n_refined": int(ref_rows.size), "coarse_pixel_arcsec": cp}
    # NumPy arrays (jnp functions take them as they are): converting data-dependent shapes to device arrays
    # compiled a staging function per grid
    return SourcePlaneGrid(bx=rx, by=ry, rbx=rbx, rby=rby,
                           ref_rows=ref_rows, ij=ij, pixel_arcsec=p, z_source=float(z_source),
                           centre_arcsec=(xs, ys), radius_arcsec=float(radius_arcsec), settings=st,
                           lens_name=getattr(lens, "name", type(lens).__name__), frame=getattr(lens, "frame", None),
                           info=info)


def _crosses_critical_blocks(I: np.ndarray, J: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """True for pixels next to a critical curve: the lattice triangles of neighbouring pixel centres
    around them map to the source plane with different orientations (det A changes sign).

    The traced pixels come in coarse cells: ``bx``, ``by`` (n_cells, m, m) hold one representative source
    position per pixel of cell (I, J) (pixel (a, b) is fine pixel (I m + a, J m + b)). Neighbours across a
    cell edge are looked up in the adjacent cells; pixels at the rim of the traced region (where no flux
    lands) are judged from the neighbours they have. Returns (n_cells, m, m) booleans.
    """
    n, m, _ = bx.shape
    I0, J0 = int(I.min()) - 1, int(J.min()) - 1
    look = np.full((int(I.max()) - I0 + 2, int(J.max()) - J0 + 2), -1)
    look[I - I0, J - J0] = np.arange(n)

    def nb(di, dj):
        k = look[I - I0 + di, J - J0 + dj]
        return np.nonzero(k >= 0)[0], k[k >= 0]

    def pad_after(A):  # (n, m + 1, m + 1): row m from cell I + 1, column m from cell J + 1
        P = np.full((n, m + 1, m + 1), np.nan, dtype=np.float32)
        P[:, :m, :m] = A
        r, k = nb(1, 0)
        P[r, m, :m] = A[k, 0, :]
        r, k = nb(0, 1)
        P[r, :m, m] = A[k, :, 0]
        r, k = nb(1, 1)
        P[r, m, m] = A[k, 0, 0]
        return P

    # float32 (positions are offsets from the source centre): only orientation signs are needed, and a sign
    # can flip by rounding only where |det A| is ~1e-6 of a pixel's area, on the curve itself (flagged anyway)
    X, Y = pad_after(bx), pad_after(by)
    # edge vectors along a (i) and b (j); the square with lower-left pixel (a, b) has two triangles:
    # (00, 10, 01) with orientation xa(a, b) yb(a, b) - xb(a, b) ya(a, b), and (11, 01, 10) with
    # xa(a, b+1) yb(a+1, b) - xb(a+1, b) ya(a, b+1)
    xa, ya = X[:, 1:, :] - X[:, :-1, :], Y[:, 1:, :] - Y[:, :-1, :]     # (n, m, m + 1)
    xb, yb = X[:, :, 1:] - X[:, :, :-1], Y[:, :, 1:] - Y[:, :, :-1]     # (n, m + 1, m)
    with np.errstate(invalid="ignore"):
        t1 = xa[:, :, :m] * yb[:, :m, :] - xb[:, :m, :] * ya[:, :, :m]
        t2 = xa[:, :, 1:] * yb[:, 1:, :] - xb[:, 1:, :] * ya[:, :, 1:]

    def pad_before(S):  # (n, m + 1, m + 1): row 0 from cell I - 1, column 0 from cell J - 1
        Q = np.zeros((n, m + 1, m + 1), dtype=bool)
        Q[:, 1:, 1:] = S
        r, k = nb(-1, 0)
        Q[r, 0, 1:] = S[k, m - 1, :]
        r, k = nb(0, -1)
        Q[r, 1:, 0] = S[k, :, m - 1]
        r, k = nb(-1, -1)
        Q[r, 0, 0] = S[k, m - 1, m - 1]
        return Q

    out = []
    for S in ((t1 > 0) | (t2 > 0), (t1 < 0) | (t2 < 0)):
        Q = pad_before(S)  # every square touches its 4 corner pixels
        out.append(Q[:, :-1, :-1] | Q[:, 1:, :-1] | Q[:, :-1, 1:] | Q[:, 1:, 1:])
    return out[0] & out[1]


# --------------------------------------------------------------------------------------------
# HI disks through a lens
# --------------------------------------------------------------------------------------------
def hi_disk_radius_arcsec(r_d_arcsec: float, tail_fraction: float = 1e-4) -> float:
    """Radius (arcsec) outside which an exponential disk of scale r_d holds < ``tail_fraction`` of its mass.

    Solves (1 + x) exp(-x) = tail_fraction (mass outside x r_d of an exponential disk, Freeman 1970, ApJ 160, 811). The Obreschkow
    molecular term removes mass from the centre only, so the HI disk's fraction outside is at most
    tail_fraction x 2 pi / N(R_c) (hi.disk.profile_norm): 1.3x for R_c = 3, 1.7x for R_c = 10.
    """
    from scipy.optimize import brentq

    x = brentq(lambda t: np.log1p(t) - t - np.log(tail_fraction), 1.0, 100.0)
    return float(x * r_d_arcsec)


def hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, x0_arcsec, y0_arcsec, z_source: float,
                   cosmology: Cosmology | None = None, log_dhi_offset=0.0) -> dict:
    """Parameters of :data:`HI_DISK` (arrays allowed: one entry per draw) from physical quantities.

    log_mhi: log10 M_HI/Msun; r_c: H2/HI pressure ratio R_c; inc_deg: inclination (0 face on);
    pa_deg: position angle of the projected major axis, deg East of North; x0, y0: source-plane
    centre (arcsec, lens frame). The mass unit of the result is Msun (so densities are Msun/arcsec^2).
    """
    from .hi.disk import solve_rd_kpc

    cosmo = cosmology or default_cosmology()
    log_mhi = jnp.asarray(log_mhi, dtype=jnp.float64)
    r_c = jnp.asarray(r_c, dtype=jnp.float64)
    r_d_kpc = solve_rd_kpc(log_mhi, r_c, log_dhi_offset)
    kpc_per_arcsec = float(cosmo.kpc_per_arcsec(z_source))
    shape = jnp.broadcast_shapes(jnp.shape(log_mhi), jnp.shape(r_c), np.shape(inc_deg), np.shape(pa_deg))

    def b(v):
        return jnp.broadcast_to(jnp.asarray(v, dtype=jnp.float64), shape)

    return {"x0": b(x0_arcsec), "y0": b(y0_arcsec), "r_d_arcsec": b(r_d_kpc / kpc_per_arcsec), "r_c": b(r_c),
            "mass": b(10.0**log_mhi), "inc_rad": b(jnp.deg2rad(jnp.asarray(inc_deg, dtype=jnp.float64))),
            "pa_rad": b(jnp.deg2rad(jnp.asarray(pa_deg, dtype=jnp.float64)))}


# --------------------------------------------------------------------------------------------
# point-source quantities and image finding
# --------------------------------------------------------------------------------------------
def point_magnification(lens, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
    """Signed point magnification 1/det(d beta / d theta) at image-plane positions (autodiff Jacobian)."""

    def beta(v):
        bx, by = lens.source_positions(v[0], v[1], z_source, cosmology)
        return jnp.stack([bx, by])

    jac = jax.jit(jax.vmap(jax.jacfwd(beta)))
    pts = jnp.stack([jnp.ravel(jnp.asarray(x_arcsec, dtype=jnp.float64)),
                     jnp.ravel(jnp.asarray(y_arcsec, dtype=jnp.float64))], axis=1)
    J = jac(pts)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return np.asarray(1.0 / det).reshape(np.shape(x_arcsec))


def find_images(lens, beta_x: float, beta_y: float, z_source: float, cosmology: Cosmology | None = None,
                region=None, pixel_arcsec: float = 0.5, tol_arcsec: float = 1e-6, newton_steps: int = 30):
    """All image-plane positions whose rays land on the source-plane point (beta_x, beta_y).

    Triangle search: the region (xmin, xmax, ymin, ymax; default a 200 arcsec box about the frame
    origin) is tiled by a lattice of ``pixel_arcsec`` cells split into two triangles each; a
    triangle whose mapped image contains beta yields a candidate (barycentric interpolation),
    polished by Newton iterations on beta(theta) = beta with the autodiff Jacobian, and duplicates
    (within 10 tol) are merged. Returns an array (n, 2) of (x, y) arcsec, sorted by decreasing |mu|.
    """
    if region is None:
        region = (-100.0, 100.0, -100.0, 100.0)
    xmin, xmax, ymin, ymax = (float(v) for v in region)
    nx = int(np.ceil((xmax - xmin) / pixel_arcsec)) + 1
    ny = int(np.ceil((ymax - ymin) / pixel_arcsec)) + 1
    gx = np.linspace(xmin, xmax, nx)
    gy = np.linspace(ymin, ymax, ny)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    shoot = _shooter(lens, z_source, cosmology)
    BX, BY = shoot(X, Y)
    BX = BX.reshape(X.shape) - beta_x
    BY = BY.reshape(X.shape) - beta_y

    cands = []
    for tri in (((0, 0), (1, 0), (0, 1)), ((1, 1), (0, 1), (1, 0))):
        sl = [(slice(a, nx - 1 + a), slice(b, ny - 1 + b)) for a, b in tri]
        ax, ay = BX[sl[0]], BY[sl[0]]
        bx_, by_ = BX[sl[1]], BY[sl[1]]
        cx_, cy_ = BX[sl[2]], BY[sl[2]]
        # barycentric coordinates of the origin (beta) in the mapped triangle
        det = (bx_ - ax) * (cy_ - ay) - (cx_ - ax) * (by_ - ay)
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = ((-ax) * (cy_ - ay) - (cx_ - ax) * (-ay)) / det
            l2 = ((bx_ - ax) * (-ay) - (-ax) * (by_ - ay)) / det
        ok = (det != 0) & (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
        ii, jj = np.nonzero(ok)
        for i, j in zip(ii, jj):
            (a0, b0), (a1, b1), (a2, b2) = tri
            px = X[i + a0, j + b0] + l1[i, j] * (X[i + a1, j + b1] - X[i + a0, j + b0]) + l2[i, j] * (
                X[i + a2, j + b2] - X[i + a0, j + b0])
            py = Y[i + a0, j + b0] + l1[i, j] * (Y[i + a1, j + b1] - Y[i + a0, j + b0]) + l2[i, j] * (
                Y[i + a2, j + b2] - Y[i + a0, j + b0])
            cands.append((px, py))
    if not cands:
        return np.zeros((0, 2))
    pts = _newton_polish(lens, np.array(cands), beta_x, beta_y, z_source, cosmology, newton_steps)
    res = _residual(lens, pts, beta_x, beta_y, z_source, cosmology)
    pts = pts[res < max(tol_arcsec * 1e3, 1e-4)]
    merged: list = []
    for pt in pts:
        if not any(np.hypot(*(pt - q)) < max(10 * tol_arcsec, 1e-3) for q in merged):
            merged.append(pt)
    out = np.array(merged).reshape(-1, 2)
    if out.shape[0]:
        mu = np.abs(point_magnification(lens, out[:, 0], out[:, 1], z_source, cosmology))
        out = out[np.argsort(-mu)]
    return out


def _residual(lens, pts, bx, by, z_source, cosmology):
    rx, ry = lens.source_positions(jnp.asarray(pts[:, 0]), jnp.asarray(pts[:, 1]), z_source, cosmology)
    return np.hypot(np.asarray(rx) - bx, np.asarray(ry) - by)


def _newton_polish(lens, pts, bx, by, z_source, cosmology, steps):
    def beta(v):
        rx, ry = lens.source_positions(v[0], v[1], z_source, cosmology)
        return jnp.stack([rx - bx, ry - by])

    @jax.jit
    def step(v):
        f = jax.vmap(beta)(v)
        J = jax.vmap(jax.jacfwd(beta))(v)
        dv = jnp.linalg.solve(J, f[..., None])[..., 0]
        # damp long steps: Newton can jump across a critical curve
        n = jnp.linalg.norm(dv, axis=1, keepdims=True)
        dv = jnp.where(n > 1.0, dv / n, dv)
        return v - dv

    v = jnp.asarray(pts)
    for _ in range(steps):
        v = step(v)
    v = np.array(v)
    bad = ~np.all(np.isfinite(v), axis=1)
    v[bad] = pts[bad]
    return v


# --------------------------------------------------------------------------------------------
# one HI disk, end to end
# --------------------------------------------------------------------------------------------
@dataclass
class MagnifyResult:
    """The outcome of :func:`magnify_hi_disk`: total HI magnification, flux and the products."""

    mu: float
    flux_jyhz: float
    log_mhi: float
    z: float
    r_d_kpc: float
    source_x_arcsec: float
    source_y_arcsec: float
    grid: SourcePlaneGrid
    params: dict
    flux_per_mass: float  # Jy Hz per Msun: 1 / (49.7 D_L^2)

    def to_dict(self) -> dict:
        """JSON-ready summary (``mu``, ``flux_jyhz``, ``log_mhi``, ``z`` and grid settings)."""
        return {"mu": self.mu, "flux_jyhz": self.flux_jyhz, "log_mhi": self.log_mhi, "z": self.z,
                "r_d_kpc": self.r_d_kpc, "source_x_arcsec": self.source_x_arcsec,
                "source_y_arcsec": self.source_y_arcsec, "n_pixels": self.grid.n_pixels, "n_rays": self.grid.n_rays,
                "grid": self.grid.settings.describe(), "lens": self.grid.lens_name}

    def lensed_image(self):
        """(image[ny, nx] in Jy Hz / arcsec^2, astropy WCS) of the lensed HI disk, North up, East left."""
        img, cx, cy = self.grid.image(HI_DISK, self.params)
        ny, nx = img.shape
        w = self.grid.frame.grid_wcs(nx, ny, self.grid.pixel_arcsec, cx, cy)
        return img * self.flux_per_mass, w

    def write_image(self, path) -> None:
        """Write the lensed image as FITS (Jy Hz / arcsec^2, celestial WCS, provenance in the header)."""
        from astropy.io import fits

        img, w = self.lensed_image()
        hdr = w.to_header()
        hdr["BUNIT"] = ("Jy Hz / arcsec2", "lensed HI surface brightness")
        hdr["MU_HI"] = (self.mu, "total HI magnification")
        hdr["FLUX"] = (self.flux_jyhz, "lensed HI flux [Jy Hz]")
        hdr["LOGMHI"] = (self.log_mhi, "log10 intrinsic M_HI [Msun]")
        hdr["ZSOURCE"] = (self.z, "source redshift")
        hdr["LENS"] = str(self.grid.lens_name)[:68]
        hdr["PIXSUB"] = (self.grid.settings.supersample, "sub-rays per pixel per axis")
        fits.PrimaryHDU(data=img.astype(np.float64), header=hdr).writeto(path, overwrite=True)


def magnify_hi_disk(lens, source_x_arcsec: float, source_y_arcsec: float, z_source: float, log_mhi: float,
                    inc_deg: float, pa_deg: float, r_c: float = float(np.exp(-0.1)),
                    settings: GridSettings | None = None, cosmology: Cosmology | None = None,
                    log_dhi_offset: float = 0.0) -> MagnifyResult:
    """Lensed image, mu_HI and flux of one Obreschkow HI disk behind ``lens``.

    Source position in the lens frame (arcsec East/North); ``z_source``; log10 M_HI/Msun;
    inclination (deg, 0 = face on); PA of the projected major axis (deg East of North); R_c
    (default exp(-0.1), the median of METHOD.md's prior). ``cosmology`` (default Planck15) gives
    D_LS/D_S, angular scales and D_L.
    """
    from .hi.disk import HIDisk
    from .lens.base import check_source_behind

    HIDisk(log_mhi=log_mhi, r_c=r_c, inc_deg=inc_deg, pa_deg=pa_deg)  # validates, names bad parameters
    check_source_behind(lens.z_lens, z_source)
    cosmo = cosmology or default_cosmology()
    p = hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, source_x_arcsec, source_y_arcsec, z_source, cosmo,
                       log_dhi_offset)
    st = (settings or GridSettings()).for_disk(float(p["r_d_arcsec"]), float(np.cos(np.deg2rad(inc_deg))))
    radius = hi_disk_radius_arcsec(float(p["r_d_arcsec"]), st.tail_fraction)
    grid = build_source_plane_grid(lens, z_source, (source_x_arcsec, source_y_arcsec), radius, st, cosmo)
    mu = float(grid.magnification(HI_DISK, p))
    fpm = 1.0 / (49.7 * float(cosmo.luminosity_distance_mpc(z_source)) ** 2)
    kpa = float(cosmo.kpc_per_arcsec(z_source))
    return MagnifyResult(mu=mu, flux_jyhz=mu * 10**log_mhi * fpm, log_mhi=float(log_mhi), z=float(z_source),
                         r_d_kpc=float(p["r_d_arcsec"]) * kpa, source_x_arcsec=float(source_x_arcsec),
                         source_y_arcsec=float(source_y_arcsec), grid=grid, params=p, flux_per_mass=fpm)
