"""Many draws of one HI disk: :class:`RayTable`, a grid's rays sorted by source-plane distance so that each
draw sums only the rays within its tail radius, its float32/float64 evaluators and :func:`warm_up`.

Imports ``errors``, ``hi.disk`` (lazily) and the raytrace submodules ``profiles`` and ``hidisk``; the grid
module imports this one (``SourcePlaneGrid`` appears here only as a type).
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from .hidisk import hi_disk_radius_arcsec
from .profiles import HI_DISK, _batched_mu

if TYPE_CHECKING:
    from .grid import SourcePlaneGrid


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
    from ..hi.disk import disk_constants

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
