"""Tabulated deflection of slow lens models: :class:`TabulatedLens`, :class:`LensTabulation`, :func:`tabulate_lens`.

Why
---
A Lenstool model (hundreds of dPIE potentials; Abell 370 on two lens planes) costs ~3.8 us per ray per core
to trace directly, and an ensemble traces millions of rays. Its deflection is smooth on the scale of the
fine pixels, so it is evaluated once on a regular lattice (``pixel_arcsec``, default
:data:`DEFAULT_PIXEL_ARCSEC`) over the region where the images of one source can lie, kept in the disk
cache (:func:`~hilens_infer.lens.cache.cached_deflection_grid`), and interpolated (Keys 1981 bicubic, the
kernels of :mod:`hilens_infer.lens.deflection_map`) while tracing.

What is tabulated
-----------------
Models with ``linear_efficiency`` (parametric, maps): the D_LS/D_S = 1 deflection, one table for every source
redshift. Others (several planes, and Lenstool models, whose positions pass through Lenstool's RA-linear
coordinates): the effective deflection (theta - beta(theta; z_s)) / (D_LS/D_S)(z_lens, z_s)
(``effective_deflection_arcsec``, as :class:`~hilens_infer.lens.deflection_map.EffectiveDeflectionLens`), so
that theta - (D_LS/D_S) alpha reproduces the model's own source positions at z_s exactly; it holds only for
that z_s and cosmology, and :meth:`TabulatedLens.linear_efficiency` refuses any other. The lattice is in the
model's own frame (x East, y North arcsec; node (i, j) at (i p, j p), anchored at the frame origin), so
source positions and images line up with the direct model.

Outside the table
-----------------
:meth:`TabulatedLens.host_deflection` (what the ray tracer calls, point by point): inside the fine box,
interpolated; on a node of the outer table (a 0.5" lattice over the whole search box, holding the ray
tracer's coarse search lattice: cell corners and centres), that node's value, exact; anywhere else the
model itself. So the table can cost accuracy inside its box only and never gives a wrong number outside:
the max|alpha| sampling, any ray a too-small box misses, a disk larger than the box was made for, are traced
directly. The fine box is the image region of the largest disk of the configuration (:func:`image_region_box`).
The jit-able :meth:`TabulatedLens.deflection_arcsec` (image finding, plots) falls back per call (``lax.cond``).

Measured accuracy and cost: docs/architecture.md "Tabulated deflection of slow lens models" and
``tests/lens/test_tabulated.py``.
"""
from __future__ import annotations

import functools
import hashlib
import math
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from .base import cosmology_fingerprint, is_slow, model_fingerprint, model_footprint
from .cache import cached_deflection_grid, model_hash
from .deflection_map.kernels import interp, pad_keys

__all__ = ["LensTabulation", "TabulatedLens", "tabulate_lens", "image_region_box", "tabulated_for_source",
           "should_tabulate", "DEFAULT_PIXEL_ARCSEC", "AUTO_MIN_COMPONENTS"]

#: lattice spacing of the tables [arcsec] (measured choice: docs/architecture.md "Tabulated deflection")
DEFAULT_PIXEL_ARCSEC = 0.1
#: ``mode="auto"`` tabulates parametric models with at least this many components (and every Lenstool or
#: multi-plane model); analytic test lenses (a few components) stay direct
AUTO_MIN_COMPONENTS = 20
_MODES = ("auto", "direct", "always")
_INTERP = ("bicubic", "bilinear")


@dataclass(frozen=True)
class LensTabulation:
    """How simulations trace slow lens models (part of :class:`~hilens_infer.simulate.SimulationConfig`).

    ``mode``: ``"auto"`` (default: tabulate Lenstool models, multi-plane models and parametric models of
    >= :data:`AUTO_MIN_COMPONENTS` components; trace the rest directly), ``"direct"`` (never tabulate: the
    reference), ``"always"`` (tabulate any model with a fingerprint). ``pixel_arcsec``: lattice spacing of
    the fine table (<= 1"); ``interpolation``: ``"bicubic"`` (Keys 1981) or ``"bilinear"``; ``margin_arcsec``:
    the image region is the set of outer-lattice cells whose mapped corners come within (disk radius +
    margin) of the source, dilated by ``dilate_arcsec`` (:func:`image_region_box`); ``cache_dir``: the disk cache (default ``$HILENS_CACHE`` or
    ``~/.cache/hilens``; not part of the numbers).
    """

    mode: str = "auto"
    pixel_arcsec: float = DEFAULT_PIXEL_ARCSEC
    interpolation: str = "bicubic"
    margin_arcsec: float = 2.0
    dilate_arcsec: float = 3.0
    cache_dir: str | None = None

    def __post_init__(self):
        if self.mode not in _MODES:
            raise InputError(f"tabulation mode must be one of {_MODES}, got {self.mode!r}")
        if self.interpolation not in _INTERP:
            raise InputError(f"tabulation interpolation must be one of {_INTERP}, got {self.interpolation!r}")
        for name in ("pixel_arcsec", "margin_arcsec", "dilate_arcsec"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
                    or (name == "pixel_arcsec" and not 0 < v <= 1.0):
                raise InputError(f"tabulation {name} must be a {'positive' if name == 'pixel_arcsec' else 'non-negative'}"
                                 f" number of arcsec{' <= 1' if name == 'pixel_arcsec' else ''}, got {v!r}")

    def describe(self) -> dict:
        """What fixes the numbers (``cache_dir`` left out): goes into the simulation config hash."""
        d = asdict(self)
        d.pop("cache_dir")
        return d


def should_tabulate(lens, tabulation: LensTabulation | None) -> bool:
    """Whether ``tabulation`` asks for ``lens`` to be tabulated (see :class:`LensTabulation` ``mode``)."""
    if tabulation is None or tabulation.mode == "direct" or isinstance(lens, TabulatedLens):
        return False
    if tabulation.mode == "always":
        return True
    if not (_is_linear(lens) or hasattr(lens, "effective_deflection_arcsec")):
        return False
    if is_slow(lens) or len(getattr(lens, "planes", ()) or ()) > 1:
        return True
    return len(getattr(lens, "components", ()) or ()) >= AUTO_MIN_COMPONENTS


def _is_linear(model) -> bool:
    """True when source_positions = theta - (D_LS/D_S) deflection_arcsec exactly (``linear_efficiency``)."""
    return callable(getattr(model, "linear_efficiency", None))


class _Effective:
    """What a z-specific table holds: (theta - beta(theta; z_source)) / (D_LS/D_S)(z_lens, z_source) [arcsec]
    of a model without ``linear_efficiency`` -- several planes, or a Lenstool plane, whose positions pass
    through Lenstool's own RA-linear coordinates (a 1e-4 relative, position-dependent departure from
    theta - eff alpha on S1063 at Dec -44 deg). A fingerprinted single-plane view for the disk cache."""

    def __init__(self, model, z_source, cosmology):
        self.model = model
        self.z_source = float(z_source)
        self.cosmology = cosmology
        self.name = getattr(model, "name", "lens")
        self.z_lens = float(model.z_lens)
        self.frame = model.frame

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """The effective deflection (East, North) [arcsec] at frame offsets [arcsec]."""
        return self.model.effective_deflection_arcsec(x_arcsec, y_arcsec, self.z_source, self.cosmology)

    def fingerprint(self) -> dict:
        """The model's fingerprint, z_source and the cosmology of the distance ratios."""
        return {"type": "effective deflection (theta - beta) / (D_LS/D_S)(z_lens, z_source)",
                "model": model_fingerprint(self.model), "z_source": self.z_source,
                "cosmology": cosmology_fingerprint(self.cosmology)}


def _tabulated_quantity(model, z_source, cosmology):
    """(object whose deflection_arcsec is tabulated, z_source or None, cosmology or None)."""
    if _is_linear(model):
        return model, None, None
    if not hasattr(model, "effective_deflection_arcsec"):
        raise InputError(f"cannot tabulate {getattr(model, 'name', model)!r}: it has neither linear_efficiency "
                         f"nor effective_deflection_arcsec")
    if z_source is None:
        raise InputError(f"{getattr(model, 'name', 'model')} has no source-independent deflection (several "
                         f"planes or Lenstool coordinates): its table needs z_source")
    cosmo = cosmology or default_cosmology()
    return _Effective(model, z_source, cosmo), float(z_source), cosmo


#: points per jitted table interpolation / direct model call of :meth:`TabulatedLens.host_deflection`
#: (one compiled shape each: compiling the Keys kernel costs ~2 s, the A370 model ~3 s per shape)
_TABLE_CALL = 1 << 16
_DIRECT_CALL = 1 << 13


@functools.partial(jax.jit, static_argnames=("method",))
def _table_eval(ae, an, h, x, y, method):
    a, b, _ = interp(ae, an, h, x, y, method=method)
    return a, b


def _padded_calls(fn, x, y, size):
    """fn on (x, y) in calls of exactly ``size`` points (the last one padded with its last point)."""
    n = x.size
    ox = np.empty(n)
    oy = np.empty(n)
    for s in range(0, n, size):
        idx = np.minimum(np.arange(s, s + size), n - 1)
        a, b = fn(x[idx], y[idx])
        m = min(size, n - s)
        ox[s:s + m] = np.asarray(a)[:m]
        oy[s:s + m] = np.asarray(b)[:m]
    return ox, oy


class TabulatedLens:
    """A lens model's deflection interpolated from a regular table, the model itself outside (module docstring).

    A :class:`~hilens_infer.lens.base.LensModel` in ``model.frame``. ``deflection_arcsec`` is the model's
    D_LS/D_S = 1 deflection (single plane) or its effective deflection for ``z_source`` (several planes);
    ``source_positions`` = theta - (D_LS/D_S) alpha; ``linear_efficiency`` lets the ray tracer compile one
    deflection per lens. Two tables: the *fine* one (``box``, spacing ``pixel_arcsec``, interpolated), and
    optionally an *outer* one (``outer``: axes and arrays on a coarser lattice over the whole search box)
    used only at its own nodes, where it is exact -- the ray tracer's coarse search lattice (cell corners
    and centres) lies on them. Attributes: ``model``, ``z_source`` (None for single-plane models),
    ``cosmology`` (of the distance ratios of a z-specific table; None otherwise), ``box`` (xmin, xmax, ymin, ymax
    arcsec: the outermost fine nodes), ``pixel_arcsec``, ``interpolation``, ``info`` (cache keys, seconds, hit).
    """

    def __init__(self, model, x_arcsec_1d, y_arcsec_1d, alpha_east, alpha_north, *, z_source=None,
                 cosmology=None, interpolation="bicubic", outer=None, info=None):
        x = np.asarray(x_arcsec_1d, float)
        y = np.asarray(y_arcsec_1d, float)
        ae = np.asarray(alpha_east, float)
        an = np.asarray(alpha_north, float)
        p = _spacing(x, y, ae, an)
        if interpolation not in _INTERP:
            raise InputError(f"interpolation must be one of {_INTERP}, got {interpolation!r}")
        quantity, zs, cosmo = _tabulated_quantity(model, z_source, cosmology)
        self.model = model
        self.z_source = zs
        self.cosmology = cosmo
        self._cosmo_fp = cosmology_fingerprint(cosmo) if zs is not None else None
        self.name = f"{getattr(model, 'name', 'lens')} (tabulated {p:g}\" {interpolation})"
        self.z_lens = float(model.z_lens)
        self.frame = model.frame
        self.pixel_arcsec = p
        self.interpolation = interpolation
        self.box = (float(x[0]), float(x[-1]), float(y[0]), float(y[-1]))
        self.shape = ae.shape
        self.info = dict(info or {})
        pe = np.empty((y.size + 2, x.size + 2))
        pn = np.empty_like(pe)
        pe[1:-1, 1:-1] = ae
        pn[1:-1, 1:-1] = an
        pad_keys(pe)     # Keys' boundary condition on the ghost border (as the HFF maps)
        pad_keys(pn)
        self._ae = jnp.asarray(pe)
        self._an = jnp.asarray(pn)
        # frame (x East, y North) -> fractional node indices (column = x, row = y)
        self._h = jnp.asarray([[1.0 / p, 0.0, -x[0] / p], [0.0, 1.0 / p, -y[0] / p], [0.0, 0.0, 1.0]])
        self._direct = quantity.deflection_arcsec
        self._direct_jit = None
        self.outer = None
        if outer is not None:
            xo, yo, aeo, ano = (np.asarray(v, float) for v in outer)
            self.outer = (xo, yo, aeo, ano, _spacing(xo, yo, aeo, ano))

    def inside(self, x_arcsec, y_arcsec) -> np.ndarray:
        """NumPy booleans: True where the point is interpolated from the fine table (between its outermost nodes)."""
        x0, x1, y0, y1 = self.box
        x = np.asarray(x_arcsec, float)
        y = np.asarray(y_arcsec, float)
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)

    def host_deflection(self, x_arcsec, y_arcsec):
        """alpha (East, North) [arcsec] at NumPy frame offsets [arcsec], point by point: the fine table inside
        its box, the outer table at its nodes (exact), the model itself elsewhere (NumPy arrays out).

        The ray tracer calls this instead of a jitted :meth:`deflection_arcsec` (``raytrace.tracer``)."""
        x = np.asarray(x_arcsec, float).ravel()
        y = np.asarray(y_arcsec, float).ravel()
        ax = np.empty(x.size)
        ay = np.empty(x.size)
        fine = self.inside(x, y)
        if fine.any():
            ax[fine], ay[fine] = _padded_calls(
                lambda u, v: _table_eval(self._ae, self._an, self._h, u, v, method=self.interpolation),
                x[fine], y[fine], _TABLE_CALL)
        rest = np.nonzero(~fine)[0]
        if rest.size and self.outer is not None:
            xo, yo, aeo, ano, po = self.outer
            fi = (x[rest] - xo[0]) / po
            fj = (y[rest] - yo[0]) / po
            i = np.rint(fi)
            j = np.rint(fj)
            on = ((np.abs(fi - i) < 1e-7) & (np.abs(fj - j) < 1e-7) & (i >= 0) & (i < xo.size)
                  & (j >= 0) & (j < yo.size))
            k = rest[on]
            ax[k] = aeo[j[on].astype(int), i[on].astype(int)]
            ay[k] = ano[j[on].astype(int), i[on].astype(int)]
            rest = rest[~on]
        if rest.size:
            if self._direct_jit is None:
                self._direct_jit = jax.jit(self._direct)
            ax[rest], ay[rest] = _padded_calls(self._direct_jit, x[rest], y[rest], _DIRECT_CALL)
        return ax, ay

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """alpha (East, North) [arcsec] at frame offsets [arcsec] (jit-able): the fine table where every point
        of the call lies inside it, else the model for the whole call (``lax.cond``: one branch runs)."""
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        x, y = jnp.broadcast_arrays(x, y)

        def table(xy):
            return _table_eval(self._ae, self._an, self._h, xy[0], xy[1], method=self.interpolation)

        def direct(xy):
            ae, an = self._direct(xy[0], xy[1])
            return jnp.asarray(ae, jnp.float64), jnp.asarray(an, jnp.float64)

        x0, x1, y0, y1 = self.box
        ok = jnp.all((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        return jax.lax.cond(ok, table, direct, (x, y))

    def linear_efficiency(self, z_source: float, cosmology: Cosmology | None = None) -> float:
        """D_LS/D_S of the main plane: source_positions = theta - eff alpha. For several planes only at the
        tabulated z_source and cosmology (else :class:`InputError`: the table would be wrong there)."""
        cosmo = cosmology or getattr(self.model, "cosmology", None) or default_cosmology()
        if self.z_source is not None:
            if abs(float(z_source) - self.z_source) > 1e-9 or cosmology_fingerprint(cosmo) != self._cosmo_fp:
                raise InputError(f"{self.name}: the table holds the effective deflection for "
                                 f"z_source = {self.z_source:g} and its cosmology only; asked for z_source = "
                                 f"{float(z_source):g} ({getattr(cosmo, 'name', cosmo)}): tabulate that redshift")
        if not float(z_source) > self.z_lens:
            raise InputError(f"source redshift z={z_source!r} must be larger than the lens redshift "
                             f"z_lens={self.z_lens!r}")
        return float(cosmo.lens_efficiency(self.z_lens, float(z_source)))

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """beta = theta - (D_LS/D_S) alpha(theta) [arcsec, frame offsets] (METHOD.md lens equation)."""
        eff = self.linear_efficiency(z_source, cosmology)
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        ax, ay = self.deflection_arcsec(x, y)
        return x - eff * ax, y - eff * ay

    def footprint(self):
        """The model's footprint (the table falls back to the model outside its box)."""
        return model_footprint(self.model)

    def fingerprint(self) -> dict:
        """Canonical description of the numbers (the model, z_source, cosmology, lattice, interpolation)."""
        return {"type": "TabulatedLens", "model": model_fingerprint(self.model), "z_source": self.z_source,
                "cosmology": self._cosmo_fp, "box": list(self.box), "shape": list(self.shape),
                "pixel_arcsec": self.pixel_arcsec, "interpolation": self.interpolation}

    def describe(self) -> dict:
        """JSON-able record (for SimulationSet attributes): box, pixel, interpolation, nodes, cache keys."""
        d = {"model": getattr(self.model, "name", ""), "model_sha256": self.info.get("model_sha256"),
             "z_source": self.z_source, "box_arcsec": [round(v, 9) for v in self.box],
             "pixel_arcsec": round(self.pixel_arcsec, 12), "interpolation": self.interpolation,
             "nodes": [int(self.shape[1]), int(self.shape[0])], "cache_key": self.info.get("key"),
             "outside": "outer table at its nodes, else the model traced directly"}
        if self.outer is not None:
            xo, yo, _, _, po = self.outer
            d["outer_box_arcsec"] = [float(xo[0]), float(xo[-1]), float(yo[0]), float(yo[-1])]
            d["outer_pixel_arcsec"] = round(po, 12)
            d["outer_cache_key"] = self.info.get("outer_key")
        return d

    def __repr__(self):
        return f"TabulatedLens({self.name!r}, box={self.box}, nodes={self.shape[1]}x{self.shape[0]})"


def _spacing(x, y, ae, an) -> float:
    """The common node spacing [arcsec] of table axes x, y (checked, with the (ny, nx) array shapes)."""
    if x.size < 4 or y.size < 4 or ae.shape != (y.size, x.size) or an.shape != ae.shape:
        raise InputError(f"a table needs >= 4 x 4 nodes and arrays of shape (ny, nx) = ({y.size}, {x.size}); "
                         f"got {ae.shape} and {an.shape}")
    p = float(x[1] - x[0])
    tol = 1e-9 * max(p, 1.0)
    if p <= 0 or not (np.allclose(np.diff(x), p, rtol=0, atol=tol) and np.allclose(np.diff(y), p, rtol=0, atol=tol)):
        raise InputError("table axes must be increasing with one common spacing (arcsec)")
    if not (np.all(np.isfinite(ae)) and np.all(np.isfinite(an))):
        raise InputError("table deflections must be finite")
    return p


def _snap_axis(lo: float, hi: float, p: float) -> np.ndarray:
    """Nodes i p (global lattice anchored at the frame origin) covering [lo, hi] [arcsec], >= 4 of them."""
    i0 = math.floor(lo / p + 1e-9)
    i1 = math.ceil(hi / p - 1e-9)
    return np.arange(i0, max(i1, i0 + 3) + 1) * p


def _grid(model, x, y, z_source, cosmology, cache_dir):
    quantity = _tabulated_quantity(model, z_source, cosmology)[0]
    # chunks of 65k points: 1.4x faster than the cache's default 262k for A370 (cache-sized temporaries)
    return cached_deflection_grid(quantity, x, y, cache_dir=cache_dir, chunk_points=1 << 16, return_info=True)


def tabulate_lens(model, box, z_source: float | None = None, *, pixel_arcsec: float = DEFAULT_PIXEL_ARCSEC,
                  interpolation: str = "bicubic", cosmology: Cosmology | None = None, cache_dir=None,
                  outer_box=None, outer_pixel_arcsec: float = 0.5) -> TabulatedLens:
    """A :class:`TabulatedLens` of ``model`` over ``box`` = (xmin, xmax, ymin, ymax) [arcsec, model frame].

    Nodes at multiples of ``pixel_arcsec`` covering the box; evaluated once and kept in the disk cache
    (:func:`~hilens_infer.lens.cache.cached_deflection_grid`). ``outer_box``: also an outer table (nodes at
    multiples of ``outer_pixel_arcsec``), used at its nodes only. ``z_source`` and ``cosmology`` (default
    Planck 2015) are required for models with several planes (the effective deflection), ignored otherwise.
    """
    p = float(pixel_arcsec)
    if not (math.isfinite(p) and p > 0):
        raise InputError(f"pixel_arcsec must be a positive number of arcsec, got {pixel_arcsec!r}")
    _, zs, cosmo = _tabulated_quantity(model, z_source, cosmology)     # checks z_source where it is needed
    x, y = (_snap_axis(*_check_box(box)[k:k + 2], p) for k in (0, 2))
    ax, ay, gi = _grid(model, x, y, z_source, cosmo, cache_dir)
    info = {"key": gi["key"], "hit": bool(gi["hit"]), "seconds": float(gi["seconds"]), "path": str(gi["path"]),
            "model_sha256": model_hash(model), "n_evaluated": 0 if gi["hit"] else int(x.size * y.size)}
    outer = None
    if outer_box is not None:
        xo, yo = (_snap_axis(*_check_box(outer_box)[k:k + 2], float(outer_pixel_arcsec)) for k in (0, 2))
        aox, aoy, go = _grid(model, xo, yo, z_source, cosmo, cache_dir)
        outer = (xo, yo, aox, aoy)
        info.update(outer_key=go["key"], outer_hit=bool(go["hit"]), seconds=info["seconds"] + float(go["seconds"]))
        info["n_evaluated"] += 0 if go["hit"] else int(xo.size * yo.size)
    return TabulatedLens(model, x, y, ax, ay, z_source=zs, cosmology=cosmo,
                         interpolation=interpolation, outer=outer, info=info)


def _check_box(box) -> tuple:
    try:
        xmin, xmax, ymin, ymax = (float(v) for v in box)
    except (TypeError, ValueError):
        raise InputError(f"box must be (xmin, xmax, ymin, ymax) in arcsec, got {box!r}") from None
    if not (all(math.isfinite(v) for v in (xmin, xmax, ymin, ymax)) and xmin < xmax and ymin < ymax):
        raise InputError(f"box must be finite (xmin, xmax, ymin, ymax) with xmin < xmax, ymin < ymax; got {box!r}")
    return xmin, xmax, ymin, ymax


def image_region_box(model, z_source: float, centre, radius_arcsec: float, search_centre, search_half_size_arcsec,
                     *, cosmology: Cosmology | None = None, margin_arcsec: float = 2.0, dilate_arcsec: float = 3.0,
                     cell_arcsec: float = 0.5, cache_dir=None):
    """(box, search_box): the box (xmin, xmax, ymin, ymax) [arcsec] holding every image of the disk
    (``centre``, ``radius_arcsec``), and the search square padded by 2" (both in the model frame).

    A direct pass on a lattice of ``cell_arcsec`` over the search square (``search_centre``, half-size
    [arcsec]; disk-cached like the tables, and then the outer table of :func:`tabulate_lens`): a cell is
    kept when the source-plane bounding box of its four mapped corners comes within radius +
    ``margin_arcsec`` of ``centre``; the kept cells are dilated by ``dilate_arcsec`` (the tracer dilates by
    one coarse cell and grows rings) and boxed. box is None when no cell is kept (the tracer then finds no
    image either). ``cosmology``: that of the distance ratios (default Planck 2015).
    """
    cosmo = cosmology or default_cosmology()
    c = float(cell_arcsec)
    sx, sy = (float(v) for v in search_centre)
    h = float(search_half_size_arcsec) + 2.0
    x = _snap_axis(sx - h, sx + h, c)
    y = _snap_axis(sy - h, sy + h, c)
    ax, ay, _ = _grid(model, x, y, z_source, cosmo, cache_dir)
    eff = float(cosmo.lens_efficiency(float(model.z_lens), float(z_source)))
    X, Y = np.meshgrid(x, y)
    bx = X - eff * ax - float(centre[0])
    by = Y - eff * ay - float(centre[1])
    cx = np.stack([bx[:-1, :-1], bx[1:, :-1], bx[:-1, 1:], bx[1:, 1:]])
    cy = np.stack([by[:-1, :-1], by[1:, :-1], by[:-1, 1:], by[1:, 1:]])
    # distance from the source centre (the origin here) to each cell's source-plane bounding box
    dx = np.maximum(0.0, np.maximum(cx.min(0), -cx.max(0)))
    dy = np.maximum(0.0, np.maximum(cy.min(0), -cy.max(0)))
    keep = np.hypot(dx, dy) <= float(radius_arcsec) + float(margin_arcsec)
    search = (float(x[0]), float(x[-1]), float(y[0]), float(y[-1]))
    if not keep.any():
        return None, search
    n_dil = int(math.ceil(float(dilate_arcsec) / c))
    if n_dil:
        from scipy import ndimage

        keep = ndimage.binary_dilation(keep, structure=np.ones((3, 3), bool), iterations=n_dil)
    rows, cols = np.nonzero(keep)
    return (float(x[cols.min()]), float(x[cols.max() + 1]), float(y[rows.min()]), float(y[rows.max() + 1])), search


#: TabulatedLens objects of this process (LRU), so that the tracer's caches (keyed by lens identity) are
#: shared by every chunk and level of one source
_TABLES: "OrderedDict[tuple, tuple]" = OrderedDict()
_TABLES_LIMIT = 4


def tabulated_for_source(model, z_source: float, centre, radius_arcsec: float, search_centre,
                         search_half_size_arcsec: float, tabulation: LensTabulation,
                         cosmology: Cosmology | None = None, outer_pixel_arcsec: float = 0.5):
    """(lens, record): the :class:`TabulatedLens` a simulation of one source traces, or ``(model, None)`` when
    ``tabulation`` does not ask for it or no image region exists. Its fine table covers the image region of
    the disk (``centre``, ``radius_arcsec``) found by :func:`image_region_box` in the search square, its outer
    table (``outer_pixel_arcsec``: half the tracer's coarse cell, so every corner and centre of the coarse
    search lattice is a node) the square. Cached per process. ``record`` (:meth:`TabulatedLens.describe`
    plus ``seconds`` spent here, the cache ``hit`` and ``n_evaluated`` model evaluations) is what the
    SimulationSet attributes record (without the last three, which depend on the cache).
    """
    if not should_tabulate(model, tabulation):
        return model, None
    cosmo = cosmology or default_cosmology()
    linear = _is_linear(model)
    key = (id(model), None if linear else float(z_source), None if linear else cosmo.name,
           round(float(centre[0]), 9), round(float(centre[1]), 9), round(float(radius_arcsec), 9),
           round(float(search_centre[0]), 9), round(float(search_centre[1]), 9),
           round(float(search_half_size_arcsec), 9), float(outer_pixel_arcsec), tabulation)
    hit = _TABLES.get(key)
    if hit is not None and hit[0] is model:
        _TABLES.move_to_end(key)
        return hit[1], dict(hit[2], seconds=0.0, hit=True)
    t0 = time.perf_counter()
    box, search = image_region_box(model, z_source, centre, radius_arcsec, search_centre, search_half_size_arcsec,
                                   cosmology=cosmo, margin_arcsec=tabulation.margin_arcsec,
                                   dilate_arcsec=tabulation.dilate_arcsec, cell_arcsec=outer_pixel_arcsec,
                                   cache_dir=tabulation.cache_dir)
    if box is None:
        return model, None
    lens = tabulate_lens(model, box, z_source, pixel_arcsec=tabulation.pixel_arcsec,
                         interpolation=tabulation.interpolation, cosmology=cosmo, cache_dir=tabulation.cache_dir,
                         outer_box=search, outer_pixel_arcsec=outer_pixel_arcsec)
    rec = dict(lens.describe(), seconds=time.perf_counter() - t0, hit=lens.info["hit"],
               n_evaluated=lens.info["n_evaluated"])
    _TABLES[key] = (model, lens, rec)
    while len(_TABLES) > _TABLES_LIMIT:
        _TABLES.popitem(last=False)
    return lens, rec


def table_digest(lens) -> str | None:
    """16 hex digits identifying a :class:`TabulatedLens`'s numbers (None for any other lens): for grid caches."""
    if not isinstance(lens, TabulatedLens):
        return None
    return hashlib.sha256(str(lens.info.get("key")).encode() + repr(lens.box).encode()
                          + lens.interpolation.encode()).hexdigest()[:16]
