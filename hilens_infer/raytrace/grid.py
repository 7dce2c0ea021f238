"""The cached grid: :class:`SourcePlaneGrid` (image-plane rays and their source-plane positions for one
lens and source redshift; magnifications, lensed images, source-plane mu maps) and its builder
:func:`build_source_plane_grid`.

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

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from ..cosmology import Cosmology
from ..errors import FootprintError, InputError
from ..validate import in_range
from .profiles import HI_DISK, SourceProfile, batched_mu
from .raytable import RayTable, sum_rays64
from .settings import GridSettings
from .tracer import Tracer, coarse_footprints, search_lattice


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

    def ray_arrays(self, weights: str = "array") -> tuple:
        """(x, y, weight) of every ray that enters mu, NumPy (arcsec, arcsec, arcsec^2): plain sub-rays weighted
        p^2/s^2, the sub-rays of refined pixels p^2/(s r)^2 (their plain sub-rays dropped), in that order.
        ``weights="split"`` gives (n_plain, plain weight, refined weight) instead of the per-ray array."""
        bx, by, rbx, rby = (np.asarray(a) for a in (self.bx, self.by, self.rbx, self.rby))
        x = _without_rows(bx, self.ref_rows, rbx)
        y = _without_rows(by, self.ref_rows, rby)
        n0 = int(x.size - rbx.size)
        w0, w1 = self.pixel_arcsec**2 / bx.shape[1], self.pixel_arcsec**2 / max(rbx.shape[1], 1)
        if weights == "split":
            return x, y, (n0, w0, w1)
        w = np.full(x.size, w0)
        w[n0:] = w1
        return x, y, w

    def ray_table(self):
        """:meth:`ray_arrays` as device arrays, cached."""
        t = getattr(self, "_ray_table_cache", None)
        if t is None:
            t = tuple(jax.device_put(a) for a in self.ray_arrays())
            object.__setattr__(self, "_ray_table_cache", t)  # frozen dataclass: a private memo
        return t

    def to_ray_table(self, keep_float64: bool = True) -> RayTable:
        """The sorted :class:`RayTable` of every ray of this grid with its quadrature weight (:meth:`ray_arrays`;
        the weights passed as the two values they take, not as a per-ray array). ``keep_float64=False`` drops
        the float64 rays (the simulations' table)."""
        x, y, w_split = self.ray_arrays(weights="split")
        return RayTable.from_rays(x, y, w_split, self.centre_arcsec, self.radius_arcsec, self.settings.tail_fraction,
                                  keep_float64)

    def magnification(self, profile: SourceProfile, params) -> jax.Array:
        """Total magnification mu = lensed integral / source integral (METHOD.md) for one source.

        An :data:`HI_DISK` with concrete scalar parameters is summed by the fixed-shape float64 chunk kernel
        (:func:`~hilens_infer.raytrace.raytable.sum_rays64`: compiled once, whatever the grid's size; the same
        sum to float64 rounding, ~1e-16); other profiles and traced parameters (jit, grad) by jnp."""
        if profile is HI_DISK and all(np.ndim(v) == 0 and not isinstance(v, jax.core.Tracer)
                                      for v in params.values()):
            return sum_rays64(*self.ray_arrays(), params)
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
                t = self.to_ray_table()
                object.__setattr__(self, "_ray_table_sorted", t)  # frozen dataclass: a private memo
            return t.magnifications(params, precision=precision)
        if batch is None:
            batch = int(max(1, min(n, 2e7 // max(self.n_rays, 1))))
        fn = batched_mu(profile)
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


def _without_rows(a: np.ndarray, rows: np.ndarray, tail: np.ndarray) -> np.ndarray:
    """``a`` (n, k) without its rows ``rows`` (sorted, unique), flattened, followed by ``tail`` flattened: the
    concatenation ``[a[keep].ravel(), tail.ravel()]``, copied slice by slice between the dropped rows (a boolean
    gather costs ~10x more; the refined rows are a few thousand of millions)."""
    k = a.shape[1] if a.ndim > 1 else 1
    flat = a.reshape(-1)
    n_keep = (a.shape[0] - rows.size) * k
    out = np.empty(n_keep + tail.size, dtype=np.result_type(a, tail))
    if rows.size > 50_000:  # many refined pixels (small grids of compact sources): one indexed gather
        keep = np.ones(a.shape[0], bool)
        keep[rows] = False
        out[:n_keep] = a[keep].reshape(-1)
    else:
        o = prev = 0
        for r in rows.tolist():
            n = (r - prev) * k
            out[o:o + n] = flat[prev * k:r * k]
            o += n
            prev = r + 1
        out[o:n_keep] = flat[prev * k:]
    out[n_keep:] = tail.reshape(-1)
    return out


class _Static:
    """Wraps static pytree aux data; equality by identity of the wrapped arrays keeps jit caching cheap."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return hash(tuple(id(v) for v in self.value))

    def __eq__(self, other):
        return isinstance(other, _Static) and all(a is b for a, b in zip(self.value, other.value))


#: rays traced per batch while a grid is built: only the rays of kept pixels outlive a batch, so the builder's
#: temporaries stay ~30 MB whatever the grid (tracing a whole fine level at once held ~160 MB more)
_TRACE_BATCH_RAYS = 1 << 18
#: trace one-ray-per-pixel grids through :func:`_trace_batch_1` (the same numbers as the general path, which the
#: tests compare it with by turning this off)
_ONE_RAY_FAST = True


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
    tracer = Tracer(lens, z_source, cosmology)

    # coarse lattice: cell (I, J) holds fine pixels i in [I m, I m + m), j likewise
    cx0, cy0 = st.search_centre_arcsec
    H = st.search_half_size_arcsec
    # a map is defined only inside its footprint: search there (one coarse cell inside its edge)
    Imin, Imax, Jmin, Jmax, fp = search_lattice(lens, xs, ys, cp, (cx0 - H, cx0 + H, cy0 - H, cy0 + H))
    nI, nJ = Imax - Imin, Jmax - Jmin
    if nI * nJ > 4e6:
        raise InputError(f"search region too large for coarse_pixel_arcsec={st.coarse_pixel_arcsec}: "
                         f"{nI} x {nJ} cells; reduce search_half_size_arcsec or raise coarse_pixel_arcsec")
    fx_lo, fx_hi, fy_lo, fy_hi = coarse_footprints(tracer, cp, Imin, Imax, Jmin, Jmax)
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

    want_crit = bool(st.refine and st.refine_factor > 1)
    batch = max(1, _TRACE_BATCH_RAYS // (m * m * s * s))  # cells per batch

    def trace_cells(cells_mask):
        """The cells (I, J) of ``cells_mask``, traced in batches of ~:data:`_TRACE_BATCH_RAYS` rays: which of their
        pixels have a sub-ray in the circle (n_cells, m m), rays in the circle per cell, the float32 mean offset of
        each pixel's sub-rays from the centre (for the critical-curve test; None without refinement) and the
        sub-rays' beta of the pixels kept (n_kept, s^2) with their lattice indices (n_kept, 2; int32), in cell-major
        order. Only what is kept outlives a batch."""
        I, J = np.nonzero(cells_mask)
        I = I + Imin
        J = J + Jmin
        n = I.size
        keep = np.empty((n, m * m), bool)
        cell_in = np.empty(n, np.int64)
        mx = np.empty((n, m * m), np.float32) if want_crit else None
        my = np.empty((n, m * m), np.float32) if want_crit else None
        kx, ky, kij = [], [], []
        for b0 in range(0, n, batch):
            b1 = min(n, b0 + batch)
            if s == 1 and _ONE_RAY_FAST:  # one ray per pixel: the same numbers with fewer passes over the batch (_trace_batch_1)
                k, cin, bmx, bmy, rk = _trace_batch_1(tracer, I[b0:b1], J[b0:b1], m, p, xs, ys, r2max, want_crit)
                keep[b0:b1] = k
                cell_in[b0:b1] = cin
                if want_crit:
                    mx[b0:b1] = bmx
                    my[b0:b1] = bmy
                kx.append(rk[0])
                ky.append(rk[1])
                kij.append(rk[2])
                continue
            fi, fj = pixel_indices(I[b0:b1], J[b0:b1])
            rx, ry = tracer.points(-fi[..., None] * p + sub_dx, fj[..., None] * p + sub_dy)  # (nb, m, m, s^2)
            rx = rx.reshape(b1 - b0, m * m, s * s)
            ry = ry.reshape(b1 - b0, m * m, s * s)
            inside = (rx - xs) ** 2 + (ry - ys) ** 2 < r2max
            k = inside.any(axis=2)
            keep[b0:b1] = k
            cell_in[b0:b1] = inside.sum(axis=(1, 2))
            if want_crit:  # float32 as the test works in (one rounding of the same float64 offsets)
                mx[b0:b1] = (rx.mean(2) - xs).astype(np.float32)
                my[b0:b1] = (ry.mean(2) - ys).astype(np.float32)
            kx.append(rx[k])
            ky.append(ry[k])
            kij.append(np.stack([fi.reshape(k.shape)[k], fj.reshape(k.shape)[k]], axis=1).astype(np.int32))
        return I, J, keep, cell_in, mx, my, kx, ky, kij

    parts = [trace_cells(sel)]
    total_in = int(parts[0][3].sum())
    grown = 0
    added = 0
    for grown in range(1, st.max_grow + 1):
        ring = ndimage.binary_dilation(sel, structure=np.ones((3, 3), bool)) & ~sel
        if not ring.any():
            break
        parts.append(trace_cells(ring))
        added = int(parts[-1][3].sum())
        sel = sel | ring
        total_in += added
        if added <= st.converge_tol * max(total_in, 1):
            break
    else:
        raise InputError(f"image region did not converge after {st.max_grow} rings (last ring added {added} of "
                         f"{total_in} rays); increase search_half_size_arcsec or coarse_pixel_arcsec")
    I, J, keep, cell_in = (np.concatenate([q[k] for q in parts]) for k in range(4))
    if sel[0, :].any() or sel[-1, :].any() or sel[:, 0].any() or sel[:, -1].any():
        # rays in the outer coarse ring are allowed only if none lands in the circle
        edge = np.isin(I, [Imin, Imax - 1]) | np.isin(J, [Jmin, Jmax - 1])
        if int(cell_in[edge].sum()):
            if fp is not None:
                raise FootprintError(
                    f"images of the source reach the edge of the lens model's footprint (disk radius "
                    f"{radius_arcsec:.3g} arcsec in the source plane): the model cannot hold the whole lensed disk. "
                    f"Use a map with a larger field, or a lower upper bound of the HI-mass prior (--prior "
                    f"uniform:LO,HI; larger masses have larger disks)")
            raise InputError(f"images of the source reach the edge of the search box (half-size {H} arcsec): "
                             f"enlarge it (--search-half-size ARCSEC on the command line; "
                             f"GridSettings(search_half_size_arcsec=...) in Python)")

    crit = None
    if want_crit and keep.any():
        mx = np.concatenate([q[4] for q in parts]).reshape(-1, m, m)
        my = np.concatenate([q[5] for q in parts]).reshape(-1, m, m)
        parts = [q[:4] + (None, None) + q[6:] for q in parts]  # the per-part means: freed with mx, my below
        # flags are read for kept pixels only, so only for the cells that hold one (often half the traced cells)
        crit = _crosses_critical_blocks(I, J, mx, my, need=keep.any(axis=1))
        del mx, my
        crit = crit.reshape(keep.shape)[keep]
    # lattice indices (int32: |i|, |j| < 2^31 pixels) and rays of the kept pixels, each list freed once joined
    ij = np.concatenate([a for q in parts for a in q[8]])
    rx = np.concatenate([a for q in parts for a in q[6]])
    parts = [q[:6] + (None,) + q[7:8] for q in parts]
    ry = np.concatenate([a for q in parts for a in q[7]])
    del parts

    # adaptive refinement: critical-curve crossings and large source-plane footprints
    ref_rows = np.zeros(0, dtype=int)
    rbx = np.zeros((0, (s * st.refine_factor) ** 2))
    rby = np.zeros_like(rbx)
    if crit is not None and ij.shape[0]:
        big = False  # no footprint limit: the size test (size > inf) is False everywhere, so it is skipped
        if st.refine_size_arcsec is not None:
            size = np.maximum(rx.max(1) - rx.min(1), ry.max(1) - ry.min(1))
            big = size > st.refine_size_arcsec
        ref_rows = np.nonzero(crit | big)[0]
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


def _trace_batch_1(tracer, I: np.ndarray, J: np.ndarray, m: int, p: float, xs: float, ys: float, r2max: float,
                   want_crit: bool):
    """One batch of :func:`build_source_plane_grid`'s ``trace_cells`` for one ray per pixel (supersample 1): the
    coarse cells (I, J) (m x m pixels of ``p`` arcsec each) traced at their pixel centres. Returns (kept mask
    (nb, m m), rays in the circle (centre ``xs``, ``ys``, squared radius ``r2max``; arcsec) per cell, float32
    offsets x - xs and y - ys of every pixel (None without ``want_crit``), (kept x, kept y, kept lattice indices
    (n_kept, 2) int32)).

    The same numbers as the general path: the pixel centre -i p + (-0.0) is -i p, the mean over one sub-ray is
    that ray, (x - xs)**2 is (x - xs) * (x - xs); the kept pixels come in the same (cell, pixel) order. Fewer passes:
    the centres are formed per row and column, and the kept rays are gathered by index, not by boolean mask."""
    nb, mm = I.size, m * m
    a = np.arange(m)
    cx = (-(I[:, None] * m + a)) * p  # (nb, m): x of pixel row a of each cell
    cy = (J[:, None] * m + a) * p     # (nb, m): y of pixel column b
    X = np.broadcast_to(cx[:, :, None], (nb, m, m)).reshape(-1)
    Y = np.broadcast_to(cy[:, None, :], (nb, m, m)).reshape(-1)
    rx, ry = tracer.points(X, Y)
    del X, Y
    dx = rx - xs
    dy = ry - ys
    d2 = dx * dx
    d2 += dy * dy
    inside = (d2 < r2max).reshape(nb, mm)
    del d2
    bmx = bmy = None
    if want_crit:
        bmx = dx.astype(np.float32).reshape(nb, mm)
        bmy = dy.astype(np.float32).reshape(nb, mm)
    del dx, dy
    idx = np.flatnonzero(inside)
    cell, pix = np.divmod(idx, mm)
    ij = np.empty((idx.size, 2), np.int32)
    ij[:, 0] = I[cell] * m + pix // m
    ij[:, 1] = J[cell] * m + pix % m
    return inside, np.count_nonzero(inside, axis=1), bmx, bmy, (rx[idx][:, None], ry[idx][:, None], ij)


def _crosses_critical_blocks(I: np.ndarray, J: np.ndarray, bx: np.ndarray, by: np.ndarray,
                             need: np.ndarray | None = None) -> np.ndarray:
    """True for pixels next to a critical curve: the lattice triangles of neighbouring pixel centres
    around them map to the source plane with different orientations (det A changes sign).

    The traced pixels come in coarse cells: ``bx``, ``by`` (n_cells, m, m) hold one representative source
    position per pixel of cell (I, J) (pixel (a, b) is fine pixel (I m + a, J m + b)). Neighbours across a
    cell edge are looked up in the adjacent cells; pixels at the rim of the traced region (where no flux
    lands) are judged from the neighbours they have. Returns (n_cells, m, m) booleans. Cells are taken in
    batches of ~2^20 pixels (every cell's result depends only on its own and its neighbours' positions), so
    the float32 temporaries stay a few MB whatever the grid's size.

    ``need`` (n_cells booleans, default all): the cells whose flags are wanted; the others come back False
    (unused by the caller). A flag depends only on the squares touching the pixel, i.e. on the orientations of the
    squares of its own cell and of the cells at (I - 1, J), (I, J - 1), (I - 1, J - 1), so only those are
    evaluated: the wanted flags are those of the full evaluation, bit for bit.
    """
    n, m, _ = bx.shape
    I0, J0 = int(I.min()) - 1, int(J.min()) - 1
    look = np.full((int(I.max()) - I0 + 2, int(J.max()) - J0 + 2), -1)
    look[I - I0, J - J0] = np.arange(n)
    batch = max(1, (1 << 20) // (m + 1) ** 2)
    if need is None:
        want = sq = np.arange(n)
    else:
        want = np.flatnonzero(need)
        sq_mask = np.zeros(n, bool)
        sq_mask[want] = True
        for di, dj in ((-1, 0), (0, -1), (-1, -1)):  # the squares these cells' flags read
            k = look[I[want] - I0 + di, J[want] - J0 + dj]
            sq_mask[k[k >= 0]] = True
        sq = np.flatnonzero(sq_mask)

    def nb(rows, di, dj):
        k = look[I[rows] - I0 + di, J[rows] - J0 + dj]
        return np.nonzero(k >= 0)[0], k[k >= 0]

    def pad_after(A, rows):  # (nb, m + 1, m + 1): row m from cell I + 1, column m from cell J + 1
        P = np.full((rows.size, m + 1, m + 1), np.nan, dtype=np.float32)
        P[:, :m, :m] = A[rows]
        r, k = nb(rows, 1, 0)
        P[r, m, :m] = A[k, 0, :]
        r, k = nb(rows, 0, 1)
        P[r, :m, m] = A[k, :, 0]
        r, k = nb(rows, 1, 1)
        P[r, m, m] = A[k, 0, 0]
        return P

    # float32 (positions are offsets from the source centre): only orientation signs are needed, and a sign
    # can flip by rounding only where |det A| is ~1e-6 of a pixel's area, on the curve itself (flagged anyway)
    pos = np.empty((n, m, m), dtype=bool)  # rows outside ``sq`` are never read
    neg = np.empty((n, m, m), dtype=bool)
    for b0 in range(0, sq.size, batch):
        rows = sq[b0:b0 + batch]
        X, Y = pad_after(bx, rows), pad_after(by, rows)
        # edge vectors along a (i) and b (j); the square with lower-left pixel (a, b) has two triangles:
        # (00, 10, 01) with orientation xa(a, b) yb(a, b) - xb(a, b) ya(a, b), and (11, 01, 10) with
        # xa(a, b+1) yb(a+1, b) - xb(a+1, b) ya(a, b+1)
        xa, ya = X[:, 1:, :] - X[:, :-1, :], Y[:, 1:, :] - Y[:, :-1, :]     # (nb, m, m + 1)
        xb, yb = X[:, :, 1:] - X[:, :, :-1], Y[:, :, 1:] - Y[:, :, :-1]     # (nb, m + 1, m)
        with np.errstate(invalid="ignore"):
            t1 = xa[:, :, :m] * yb[:, :m, :] - xb[:, :m, :] * ya[:, :, :m]
            t2 = xa[:, :, 1:] * yb[:, 1:, :] - xb[:, 1:, :] * ya[:, :, 1:]
        pos[rows] = (t1 > 0) | (t2 > 0)
        neg[rows] = (t1 < 0) | (t2 < 0)

    def pad_before(S, rows):  # (nb, m + 1, m + 1): row 0 from cell I - 1, column 0 from cell J - 1
        Q = np.zeros((rows.size, m + 1, m + 1), dtype=bool)
        Q[:, 1:, 1:] = S[rows]
        r, k = nb(rows, -1, 0)
        Q[r, 0, 1:] = S[k, m - 1, :]
        r, k = nb(rows, 0, -1)
        Q[r, 1:, 0] = S[k, :, m - 1]
        r, k = nb(rows, -1, -1)
        Q[r, 0, 0] = S[k, m - 1, m - 1]
        return Q

    out = np.zeros((n, m, m), dtype=bool) if want.size < n else np.empty((n, m, m), dtype=bool)
    for b0 in range(0, want.size, batch):
        rows = want[b0:b0 + batch]
        flags = []
        for S in (pos, neg):
            Q = pad_before(S, rows)  # every square touches its 4 corner pixels
            flags.append(Q[:, :-1, :-1] | Q[:, 1:, :-1] | Q[:, :-1, 1:] | Q[:, 1:, 1:])
        out[rows] = flags[0] & flags[1]
    return out
