"""Tracing helpers: compiled ray shooters cached per lens (:func:`_jitted`, :class:`Tracer`,
:func:`shooter`), chunked evaluation (:func:`chunked`), :func:`warm_up_tracer`, and the cached coarse search
lattice of the grid builder (:func:`coarse_footprints`).

Both module-level LRU caches (``_JITS``, ``_COARSE``) live here only.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict

import jax
import numpy as np

from ..cosmology import Cosmology
from ..errors import FootprintError, InputError
from ..jaxcache import persistent_cache_status, stored_kernel
from ..lens.base import model_footprint
from ..lens.cache import cosmology_fingerprint, model_hash_memo

#: rays per jitted call of a tracer (bounds memory): every call is padded to whole chunks of this one shape, so a
#: lens has one compiled tracer (a map tracer compiles in ~0.3 s; a second, smaller shape for short calls cost one
#: more compile per process and saved only ~4 ms per short call)
TRACE_CHUNK = 1 << 16


#: jitted deflection / trace functions per lens (LRU): compiling one per grid cost ~0.1 s each
_JITS: "OrderedDict[tuple, tuple]" = OrderedDict()
_JIT_LIMIT = 16


def _array_leaves(lens):
    """(device leaves, treedef) of a lens that is a pytree of arrays only (deflection maps, parametric lenses),
    else None: such a lens is passed to its compiled tracer as arguments, not baked in as constants."""
    try:
        leaves, treedef = jax.tree_util.tree_flatten(lens)
    except Exception:  # noqa: BLE001 -- not a pytree: trace it as a closure
        return None
    if not leaves or len(leaves) == 1 and leaves[0] is lens:
        return None
    if not all(isinstance(v, (np.ndarray, jax.Array)) for v in leaves):
        return None
    return [jax.device_put(v) for v in leaves], treedef


def _jitted(lens, z_source=None, cosmology=None):
    """A jitted alpha(theta) of ``lens`` (``z_source`` None) or beta(theta) at ``z_source``, cached per lens:
    a function of (x, y) arrays.

    A lens that is a pytree of arrays (:class:`~hilens_infer.lens.deflection_map.DeflectionMapLens`) goes in as
    arguments (its arrays put on the device once): a closure would bake a 1500^2 map into the executable as
    constants, which took ~4 s to compile per chunk shape and ~0.8 s to read back from the persistent cache;
    as arguments the kernel compiles in ~0.1 s and is shared by every map of the same shape."""
    key = (id(lens), None if z_source is None else float(z_source), id(cosmology))
    hit = _JITS.get(key)
    if hit is not None and hit[0] is lens and hit[1] is cosmology:
        _JITS.move_to_end(key)
        return hit[2]
    host = getattr(lens, "host_deflection", None)  # a tabulated lens dispatches point by point (lens/tabulated.py)
    tree = None if host is not None else _array_leaves(lens)
    if z_source is None and host is not None:
        fn = host
    elif tree is not None:
        leaves, treedef = tree

        def call(lv, x, y):
            m = jax.tree_util.tree_unflatten(treedef, lv)
            return m.deflection_arcsec(x, y) if z_source is None else m.source_positions(x, y, z_source, cosmology)

        inner = jax.jit(call)
        resolved: list = []  # the chunk kernel, resolved on the first chunk (a stored executable, or inner itself)

        def fn(x, y):
            if np.shape(x) != (TRACE_CHUNK,) or np.shape(y) != (TRACE_CHUNK,):
                return inner(leaves, x, y)
            if not resolved:
                key = _stored_key(lens, z_source, cosmology) if persistent_cache_status()["dir"] else None
                resolved.append(inner if key is None else stored_kernel("tracer", inner, leaves, x, y, key=key))
            return resolved[0](leaves, x, y)
    elif z_source is None:
        fn = jax.jit(lambda x, y: lens.deflection_arcsec(x, y))
    else:
        fn = jax.jit(lambda x, y: lens.source_positions(x, y, z_source, cosmology))
    _JITS[key] = (lens, cosmology, fn)
    while len(_JITS) > _JIT_LIMIT:
        _JITS.popitem(last=False)
    return fn


def _stored_key(lens, z_source, cosmology) -> dict | None:
    """What a lens's compiled tracer depends on besides its argument shapes (``jaxcache.stored_kernel``): the
    class, the SHA-256 of the model's numbers (``lens.cache.model_hash``: the maps and every static parameter
    the trace reads), and for a source-plane trace the redshift and cosmology. None (plain jit) for a lens with no
    fingerprint: its program could depend on numbers nothing describes."""
    h = model_hash_memo(lens)
    if h is None:
        return None
    d = {"class": f"{type(lens).__module__}.{type(lens).__qualname__}", "model": h}
    if z_source is not None:
        try:
            d.update(z_source=float(z_source), cosmology=cosmology_fingerprint(cosmology))
        except (AttributeError, TypeError, ValueError):  # a cosmology astropy cannot describe: plain jit
            return None
    return d


def shooter(lens, z_source: float, cosmology: Cosmology | None):
    """beta(theta) for one lens and source redshift, traced in chunks (NumPy in and out, arcsec; the returned
    function takes ``finite=False`` to return non-finite positions instead of raising)."""
    return Tracer(lens, z_source, cosmology).points


def chunked(fn, x, y):
    """``fn`` (a traced (x, y) -> (a, b) of :data:`TRACE_CHUNK`-ray arrays) over arbitrary points, in whole chunks
    (the last zero-padded): flattened NumPy float64 (a, b), in ``fn``'s units (arcsec for the tracers)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    n = x.size
    ox = np.empty(n)
    oy = np.empty(n)
    chunk = TRACE_CHUNK
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        if stop - start == chunk:  # a whole chunk: passed as it is (the call copies it to the device anyway)
            cx, cy = x[start:stop], y[start:stop]
        else:  # the last, short one: zero-padded to the one compiled shape
            cx = np.zeros(chunk)
            cy = np.zeros(chunk)
            cx[: stop - start] = x[start:stop]
            cy[: stop - start] = y[start:stop]
        rx, ry = fn(cx, cy)
        ox[start:stop] = np.asarray(rx)[: stop - start]
        oy[start:stop] = np.asarray(ry)[: stop - start]
    return ox, oy


def warm_up_tracer(lens, z_source: float, cosmology: Cosmology | None = None) -> float:
    """Compile the ray shooter of ``lens`` at ``z_source`` for the chunk shape :func:`chunked` uses (seconds taken;
    once per process and lens, or per redshift for multi-plane lenses)."""
    t0 = time.perf_counter()
    tr = Tracer(lens, z_source, cosmology)
    c = model_footprint(lens)  # trace inside a map's footprint
    x0, y0 = (0.5 * (c[0] + c[1]), 0.5 * (c[2] + c[3])) if c is not None else (0.0, 0.0)
    chunked(tr.fn, np.full(TRACE_CHUNK, x0), np.full(TRACE_CHUNK, y0))
    return time.perf_counter() - t0


class Tracer:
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
        self.fn = _jitted(lens) if self.eff is not None else _jitted(lens, z_source, cosmology)

    def points(self, x, y, finite: bool = True):
        """beta (arcsec) of arbitrary image-plane points (flattened NumPy arrays); ``finite``: raise a named
        error if any is not finite (else return them as they are)."""
        if self.eff is None:
            bx, by = chunked(self.fn, x, y)
        else:
            x = np.asarray(x, dtype=float).ravel()
            y = np.asarray(y, dtype=float).ravel()
            bx, by = chunked(self.fn, x, y)
            # beta = theta - eff alpha in place (the same numbers: negation is exact and addition commutes)
            bx *= -self.eff
            bx += x
            by *= -self.eff
            by += y
        return check_finite(bx, by) if finite else (bx, by)


#: traced coarse lattices per (lens, z, cosmology, cell, box) (LRU): a box inside one traced before is cut from it, so
#: a source's mass support (the whole footprint) and its pixel levels (the search box) trace the lattice once
_COARSE: "OrderedDict[tuple, tuple]" = OrderedDict()
_COARSE_LIMIT = 8
_COARSE_LOCK = threading.Lock()


def search_lattice(lens, xs: float, ys: float, cp: float, box=None):
    """Coarse-cell index ranges (Imin, Imax, Jmin, Jmax) of the grid builder's search lattice, and the footprint.

    ``box``: (x0, x1, y0, y1) arcsec to search, clipped to one cell ``cp`` inside the lens model's footprint when it
    has one; None searches the whole footprint. Cell (I, J) spans x in [-(I + 1) cp, -I cp], y in [J cp, (J + 1) cp].
    Raises :class:`FootprintError` if the source (``xs``, ``ys``, arcsec) is not inside the footprint by a cell.
    """
    fp = model_footprint(lens)
    bx0, bx1, by0, by1 = (None,) * 4 if box is None else box
    if fp is not None:
        fx0, fx1, fy0, fy1 = (float(v) for v in fp)
        if not (fx0 + cp <= xs <= fx1 - cp and fy0 + cp <= ys <= fy1 - cp):
            raise FootprintError(f"source position ({xs:.3f}, {ys:.3f}) arcsec lies outside the footprint of lens "
                                 f"model {getattr(lens, 'name', '?')}: x in [{fx0:.1f}, {fx1:.1f}], "
                                 f"y in [{fy0:.1f}, {fy1:.1f}] arcsec")
        if box is None:
            bx0, bx1, by0, by1 = fx0 + cp, fx1 - cp, fy0 + cp, fy1 - cp
        else:
            bx0, bx1 = max(bx0, fx0 + cp), min(bx1, fx1 - cp)
            by0, by1 = max(by0, fy0 + cp), min(by1, fy1 - cp)
    elif box is None:
        raise InputError(f"lens model {getattr(lens, 'name', '?')} has no footprint: give the search box")
    return (int(np.ceil(-bx1 / cp)), int(np.floor(-bx0 / cp)), int(np.ceil(by0 / cp)), int(np.floor(by1 / cp)), fp)


def coarse_footprints(tracer: Tracer, cp: float, Imin: int, Imax: int, Jmin: int, Jmax: int) -> np.ndarray:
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
    if tracer.eff is not None:
        base = (id(tracer.lens), "alpha", round(cp, 12))
    else:
        base = (id(tracer.lens), tracer.z_source, id(tracer.cosmology), round(cp, 12))
    with _COARSE_LOCK:  # the level grids of one source are traced in threads and share this lattice: trace it once
        traced = None  # (corner a, corner b, centre a, centre b): the tracer's output at EX/EY and CX/CY
        # any lattice traced before with this cell and a box holding this one (every box is cut from the same lattice
        # of cells anchored at 0, so a point's coordinates and its trace are the same numbers whatever the box)
        for key, (lens, cosmo, (i0, i1, j0, j1), arrays) in reversed(_COARSE.items()):
            if (key[:-1] == base and lens is tracer.lens and (tracer.eff is not None or cosmo is tracer.cosmology)
                    and i0 <= Imin and Imax <= i1 and j0 <= Jmin and Jmax <= j1):
                _COARSE.move_to_end(key)
                ci, cj = slice(Imin - i0, Imax - i0 + 1), slice(Jmin - j0, Jmax - j0 + 1)
                mi, mj = slice(Imin - i0, Imax - i0), slice(Jmin - j0, Jmax - j0)
                traced = (arrays[0][ci, cj], arrays[1][ci, cj], arrays[2][mi, mj], arrays[3][mi, mj])
                break
        if traced is None:
            a, b = chunked(tracer.fn, np.concatenate([EX.ravel(), CX.ravel()]),
                            np.concatenate([EY.ravel(), CY.ravel()]))
            nc = EX.size
            traced = (a[:nc].reshape(EX.shape), b[:nc].reshape(EX.shape), a[nc:].reshape(CX.shape),
                      b[nc:].reshape(CX.shape))
            box = (Imin, Imax, Jmin, Jmax)
            _COARSE[base + (box,)] = (tracer.lens, tracer.cosmology, box, traced)
            while len(_COARSE) > _COARSE_LIMIT:
                _COARSE.popitem(last=False)
    ac, bc, am, bm = traced
    if tracer.eff is not None:
        ac, bc, am, bm = EX - tracer.eff * ac, EY - tracer.eff * bc, CX - tracer.eff * am, CY - tracer.eff * bm
    bxc, byc = check_finite(ac, bc)
    bxm, bym = check_finite(am, bm)
    out = np.empty((4,) + CX.shape)
    for k, (c, mid) in enumerate(((bxc, bxm), (byc, bym))):
        st = (c[:-1, :-1], c[1:, :-1], c[:-1, 1:], c[1:, 1:], mid)
        out[2 * k] = np.minimum.reduce(st)
        out[2 * k + 1] = np.maximum.reduce(st)
    return out


def check_finite(bx, by):
    """(bx, by) unchanged (arcsec), or an :class:`InputError` if any position is not finite."""
    if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(by))):
        raise InputError("the lens model returned non-finite deflections (rays outside its footprint?)")
    return bx, by


def padded_source_positions(model, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
    """``model.source_positions`` (arcsec, frame offsets) with concrete 1-D inputs padded to 2^k >= 256 points.

    A model's jitted kernels compile once per input shape; a caller that traces many arrays of different
    lengths (one per critical-curve polyline) would pay one compilation each. Padding with the last point
    caps that at a few compilations; the padding is cut off again, so the results are identical. Traced
    inputs (inside jit/vmap) and anything but two equal 1-D non-empty arrays pass through unchanged.
    """
    if isinstance(x_arcsec, jax.core.Tracer) or isinstance(y_arcsec, jax.core.Tracer):
        return model.source_positions(x_arcsec, y_arcsec, z_source, cosmology)
    x = np.asarray(x_arcsec, dtype=float)
    y = np.asarray(y_arcsec, dtype=float)
    if x.ndim != 1 or x.shape != y.shape or x.size == 0:
        return model.source_positions(x_arcsec, y_arcsec, z_source, cosmology)
    n = x.size
    m = max(256, 1 << (n - 1).bit_length())
    xp = np.concatenate([x, np.full(m - n, x[-1])])
    yp = np.concatenate([y, np.full(m - n, y[-1])])
    bx, by = model.source_positions(jax.numpy.asarray(xp), jax.numpy.asarray(yp), z_source, cosmology)
    return bx[:n], by[:n]
