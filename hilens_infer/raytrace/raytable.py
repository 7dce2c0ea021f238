"""Many draws of one HI disk: :class:`RayTable`, a grid's rays sorted by source-plane distance so that each
draw sums only the rays within its tail radius, its float32/float64 evaluators and :func:`warm_up`.

A table is built from ray arrays (:meth:`RayTable.from_rays`); the grid module builds one from a grid's rays
(:meth:`~hilens_infer.raytrace.grid.SourcePlaneGrid.to_ray_table`).
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..hi.disk import disk_constants, surface_density_from_constants
from ..jaxcache import stored_kernel
from .hidisk import hi_disk_radius_arcsec


#: ray-count buckets of a draw's prefix: multiples of 1024 near 1024 x 2^(j/2). A draw sums the rays of its bucket
#: (the rays within its tail radius rounded up), so which rays enter a draw's sum does not depend on the table
_BUCKETS = np.unique(1024 * np.ceil(2.0 ** (np.arange(0, 48) / 2.0)).astype(np.int64))
#: draws per evaluator call (fewer are padded with copies whose prefix is empty: they cost nothing)
_EVAL_BATCH = 64
#: the HI_DISK parameters in the column order of the evaluators' (draws, 7) input
_DISK_KEYS = ("x0", "y0", "r_d_arcsec", "r_c", "mass", "inc_rad", "pa_rad")
#: rays summed in float32 before the partial sums are added in float64 (bounds float32 rounding to 1024 eps)
_BLOCK = 1024
#: blocks evaluated per step of a draw's loop (the step's rays past the draw's prefix are masked to 0)
_STEP_BLOCKS = 8
#: rays per device chunk of a table: every table is cut into chunks of this one shape, so one compiled
#: evaluator serves every table, pixel level, prefix and number of draws
_CHUNK = 1 << 17


class RayTable:
    """A grid's rays as one flat table sorted by source-plane distance from the grid centre.

    Each ray carries its quadrature weight: pixel^2 / s^2 for the s x s sub-rays of a plain pixel,
    pixel^2 / (s r)^2 for the sub-rays of a refined pixel (whose plain sub-rays are dropped), so
    sum_i w_i Sigma(beta_i) is exactly what :meth:`SourcePlaneGrid.magnification` sums (METHOD.md:
    mu = lensed integral / source integral). Sorting by distance lets a draw evaluate only the
    rays within its own tail radius (:func:`hi_disk_radius_arcsec`), rounded up to a size of
    :data:`_BUCKETS`: the rest carry less than ~``tail_fraction`` of its mass.

    On the device the table is cut into chunks of :data:`_CHUNK` rays (the last one padded with weight-0 rays
    far away), and the evaluator takes, per draw, the number of blocks of each chunk it sums as data: one
    compiled kernel (per precision) serves every table, prefix and number of draws.

    ``precision="float32"`` (default) evaluates the disk on float32 offsets from the grid centre and
    sums blocks of 1024 rays in float32, the block sums in float64: measured |d mu| / mu ~ 1e-8 (the
    accuracy budget of the ray tracer is 2e-3), at about half the cost of float64 on CPUs (twice the
    SIMD lanes). ``"float64"`` sums exactly what :meth:`SourcePlaneGrid.magnification` sums; it needs
    the float64 rays, which a table made with ``keep_float64=False`` (simulations: 24 bytes per ray saved) drops.
    """

    def __init__(self, bx, by, w, centre_arcsec, radius_arcsec: float, tail_fraction: float,
                 keep_float64: bool = True, *, w_split: tuple | None = None):
        cx, cy = (float(v) for v in centre_arcsec)
        bx, by = (np.asarray(a, float).ravel() for a in (bx, by))
        self.n = n = int(bx.size)
        if w_split is None:
            w = np.asarray(w, float).ravel()
        else:  # (n0, w0, w1): rays [0, n0) weigh w0, the rest w1 (a grid's plain and refined rays)
            n0, w0, w1 = int(w_split[0]), float(w_split[1]), float(w_split[2])
        # sorted by distance quantised to 2^16 shells (a linear-time radix sort, ~5x faster than sorting
        # floats); a prefix cut at distance D keeps every ray of every shell starting within D, so every
        # ray with d <= D (plus at most the rest of one shell of width max(d) / 65535). The distances are those of
        # np.hypot, formed in slices of _CHUNK rays (shell_keys: sqrt(dx^2 + dy^2), the few rays where that could
        # round differently checked with hypot): no full-length float64 temporaries.
        key, shell = shell_keys(bx, by, cx, cy)
        order = np.argsort(key, kind="stable")
        self.n_chunks = max(1, -(-n // _CHUNK))
        self.size = self.n_chunks * _CHUNK
        self._shell = shell
        self._key = key[order]  # sorted shell indices (uint16): a shell's inner edge is key * shell
        del key
        self.centre_arcsec = (cx, cy)
        self.radius_arcsec = float(radius_arcsec)
        self.tail_fraction = float(tail_fraction)
        self._device: dict = {}
        self._host64 = None
        if keep_float64:
            if w_split is not None:
                w = np.full(n, w1)
                w[:n0] = w0
            host = []
            for src, c0, fill in ((bx, cx, 1e6), (by, cy, 1e6), (w, 0.0, 0.0)):  # padding: far away, weight 0
                a = np.full(self.size, fill)
                np.take(src, order, out=a[:n])
                if c0:
                    a[:n] -= c0
                host.append(a)
            self._host64 = host
            self._device["float32"] = self._chunks(host, np.float32)
        else:
            # float32 chunks straight from the unsorted rays (device_put, not jnp.asarray: the latter compiles a
            # staging function per shape); the same numbers as the float64 route: float32(x - c)
            chunks = []
            tmp = np.empty(min(n, _CHUNK))
            for c in range(self.n_chunks):
                idx = order[c * _CHUNK:(c + 1) * _CHUNK]
                k = idx.size
                part = []
                for src, c0 in ((bx, cx), (by, cy)):
                    a = np.full(_CHUNK, 1e6, dtype=np.float32)  # padding: far away, weight 0
                    t = tmp[:k]
                    np.take(src, idx, out=t)
                    t -= c0
                    a[:k] = t
                    part.append(jax.device_put(a))
                a = np.zeros(_CHUNK, dtype=np.float32)
                if w_split is None:
                    a[:k] = w[idx]
                else:  # the same float32 values as casting the gathered weights
                    a[:k] = np.where(idx < n0, np.float32(w0), np.float32(w1))
                part.append(jax.device_put(a))
                chunks.append(tuple(part))
            self._device["float32"] = chunks

    def sorted_float32(self) -> dict:
        """The table as stored on disk (:mod:`hilens_infer.simulate.gridstore`), NumPy, unpadded: ``x``, ``y``
        (float32 offsets from the centre, arcsec, sorted by distance), ``w`` (float32 weights, arcsec^2) and
        ``shell_counts`` (int64 rays per distance shell: the sorted shell keys run-length coded), ``shell``
        (arcsec), ``n``."""
        parts = [np.concatenate([np.asarray(c[k]) for c in self._device["float32"]])[: self.n] for k in range(3)]
        counts = np.bincount(self._key, minlength=65536).astype(np.int64)
        return {"x": parts[0], "y": parts[1], "w": parts[2], "shell_counts": counts, "shell": self._shell,
                "n": self.n}

    @classmethod
    def from_sorted_float32(cls, x, y, w, shell_counts, shell: float, centre_arcsec, radius_arcsec: float,
                            tail_fraction: float) -> "RayTable":
        """The float32 table :meth:`sorted_float32` wrote (the same device chunks, shell keys and prefixes; no
        float64 rays, as ``keep_float64=False``)."""
        self = cls.__new__(cls)
        n = int(np.asarray(x).size)
        counts = np.asarray(shell_counts, np.int64)
        if counts.shape != (65536,) or int(counts.sum()) != n or np.asarray(y).size != n or np.asarray(w).size != n:
            raise InputError(f"inconsistent ray table: {n} rays, shell counts summing to {int(counts.sum())}")
        self.n = n
        self.n_chunks = max(1, -(-n // _CHUNK))
        self.size = self.n_chunks * _CHUNK
        self._shell = float(shell)
        self._key = np.repeat(np.arange(65536, dtype=np.uint16), counts)
        self.centre_arcsec = tuple(float(v) for v in centre_arcsec)
        self.radius_arcsec = float(radius_arcsec)
        self.tail_fraction = float(tail_fraction)
        self._host64 = None
        chunks = []
        for c in range(self.n_chunks):
            part = []
            for src, fill in ((x, 1e6), (y, 1e6), (w, 0.0)):  # padding: far away, weight 0 (as __init__)
                a = np.full(_CHUNK, fill, dtype=np.float32)
                seg = np.asarray(src[c * _CHUNK:(c + 1) * _CHUNK], dtype=np.float32)
                a[: seg.size] = seg
                part.append(jax.device_put(a))
            chunks.append(tuple(part))
        self._device = {"float32": chunks}
        return self

    def _chunks(self, host, dt):
        return [tuple(jax.device_put(np.ascontiguousarray(a[c * _CHUNK:(c + 1) * _CHUNK], dtype=dt)) for a in host)
                for c in range(self.n_chunks)]

    @classmethod
    def from_rays(cls, x, y, w_split: tuple, centre_arcsec, radius_arcsec: float, tail_fraction: float,
                  keep_float64: bool = True) -> "RayTable":
        """The table of rays at source-plane (``x``, ``y``) [arcsec] about ``centre_arcsec`` whose quadrature
        weights take two values: ``w_split`` = (n0, w0, w1), rays [0, n0) weigh w0 and the rest w1 [arcsec^2]
        (the plain and refined rays of a grid, :meth:`SourcePlaneGrid.ray_arrays` with ``weights="split"``).
        ``radius_arcsec``: the traced source-plane radius; ``tail_fraction``: the HI-disk tail of the settings."""
        return cls(x, y, None, centre_arcsec, radius_arcsec, tail_fraction, keep_float64, w_split=w_split)

    @property
    def nbytes(self) -> int:
        """Bytes held by the table (device chunks, host float64 copy, shell keys)."""
        dev = sum(a.nbytes for chunks in self._device.values() for c in chunks for a in c)
        return int(dev + self._key.nbytes + (0 if self._host64 is None else sum(a.nbytes for a in self._host64)))

    def _arrays(self, precision: str):
        hit = self._device.get(precision)
        if hit is None:
            if self._host64 is None:
                raise InputError("this RayTable was made with keep_float64=False: precision='float64' needs the "
                                 "float64 rays (build it with keep_float64=True)")
            hit = self._device[precision] = self._chunks(self._host64, np.float64)
        return hit

    def rays_within_tail(self, r_d_arcsec) -> np.ndarray:
        """Number of rays (the sorted prefix) within the tail radius of disks of scale ``r_d_arcsec`` [arcsec]."""
        x = hi_disk_radius_arcsec(1.0, self.tail_fraction)  # tail radius in units of r_d
        r = x * np.asarray(r_d_arcsec, float) / self._shell
        # every ray of a shell whose inner edge (key * shell) lies within the radius
        k = np.minimum(np.floor(r), 65536.0).astype(np.int64)
        return np.minimum(np.searchsorted(self._key, k, side="right"), self.n)

    def rays_summed(self, r_d_arcsec) -> np.ndarray:
        """Rays each draw sums: its prefix (:meth:`rays_within_tail`) rounded up to a size of :data:`_BUCKETS`,
        at most the table (a multiple of 1024, the block of the float32 sums)."""
        k = self.rays_within_tail(r_d_arcsec)
        need = _BUCKETS[np.minimum(np.searchsorted(_BUCKETS, k), len(_BUCKETS) - 1)]
        top = -(-self.n // _BLOCK) * _BLOCK  # rays past n are padding (weight 0): summing them changes nothing
        return np.minimum(need, top)

    def magnifications(self, params: dict, precision: str = "float32") -> np.ndarray:
        """mu of each draw (``params``: arrays of :data:`HI_DISK` parameters, positions in the grid's frame,
        arcsec) over the rays within its tail radius."""
        if precision not in ("float32", "float64"):
            raise InputError(f"precision must be 'float32' or 'float64', got {precision!r}")
        rd = np.atleast_1d(np.asarray(params["r_d_arcsec"], float))
        need = self.rays_summed(rd)
        cx, cy = self.centre_arcsec
        # one (n, 7) float64 array: a single host-to-device transfer per call
        q_all = np.stack([np.broadcast_to(np.asarray(params[k], float), rd.shape).ravel() for k in _DISK_KEYS],
                         axis=1)
        q_all[:, 0] -= cx
        q_all[:, 1] -= cy
        fn = _evaluator32() if precision == "float32" else _eval_chunk64
        chunks = self._arrays(precision)
        acc = np.zeros(rd.size)
        for c, (bx, by, w) in enumerate(chunks):
            # rays of this chunk each draw sums (0 for draws whose prefix ends before it)
            here = np.clip(need - c * _CHUNK, 0, _CHUNK)
            sel = np.nonzero(here)[0]
            for s0 in range(0, sel.size, _EVAL_BATCH):  # batches of 64, the last one padded with empty prefixes
                part = sel[s0:s0 + _EVAL_BATCH]
                idx = np.concatenate([part, np.full(_EVAL_BATCH - part.size, part[-1])])
                cnt = np.zeros(_EVAL_BATCH, np.int32)
                cnt[: part.size] = here[part]
                acc[part] += np.asarray(fn(bx, by, w, q_all[idx], cnt))[: part.size]
        return acc


def shell_keys(bx: np.ndarray, by: np.ndarray, cx: float, cy: float) -> tuple[np.ndarray, float]:
    """(uint16 shell index of every ray, shell width [arcsec]): d = hypot(x - cx, y - cy), shell = max(d) / 65535
    (1 where max(d) = 0), key = min(d / shell, 65535) truncated, exactly as with np.hypot throughout.

    np.hypot costs ~20 ns per ray; sqrt(dx^2 + dy^2) ~3 ns and differs from it by at most a few units in the last
    place (|relative difference| <= 4 eps, eps = 2^-52). So the maximum is taken from the fast distances and
    re-evaluated with hypot on every ray within 1e-13 of it, and a key is re-evaluated with hypot wherever
    d / shell lies within 1e-13 (relative) of an integer, the only place where the truncation could differ:
    the same keys and shell as hypot everywhere (tested against it in tests/raytrace/test_raytrace.py)."""
    n = int(bx.size)
    sl = [slice(a, min(a + _CHUNK, n)) for a in range(0, n, _CHUNK)]
    d = np.empty(n)
    for s in sl:
        dx = bx[s] - cx
        dy = by[s] - cy
        dx *= dx
        dy *= dy
        dx += dy
        np.sqrt(dx, out=d[s])
    dmax = 0.0
    if n:
        fast = float(d.max())
        near = np.nonzero(d >= fast * (1.0 - 1e-13))[0]
        dmax = float(np.hypot(bx[near] - cx, by[near] - cy).max())
    shell = dmax / 65535.0 if dmax > 0 else 1.0
    key = np.empty(n, np.uint16)
    tol = 1e-13
    for s in sl:
        q = d[s]
        q /= shell
        f = q - np.floor(q)
        risky = np.nonzero((f <= tol * q + 1e-300) | (f >= 1.0 - tol * q))[0]
        if risky.size:  # at a shell boundary to rounding: the hypot distance decides, as before
            r = risky + s.start
            q[risky] = np.hypot(bx[r] - cx, by[r] - cy) / shell
        key[s] = np.minimum(q, 65535)
    return key, shell


def warm_up(max_rays: int | None = None, precision: str = "float32") -> float:
    """Compile the ray evaluator (seconds taken; once per process, and read from the persistent compilation
    cache after the first process): one kernel serves every table, so ``max_rays`` (kept for old callers) is
    not used."""
    t0 = time.perf_counter()
    fn = _evaluator32() if precision == "float32" else _eval_chunk64
    dt = jnp.float32 if precision == "float32" else jnp.float64
    q = np.tile(np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.5, 0.5]), (_EVAL_BATCH, 1))
    z = jax.device_put(np.zeros(_CHUNK, dtype=dt))
    fn(z, z, z, q, np.zeros(_EVAL_BATCH, np.int32)).block_until_ready()
    return time.perf_counter() - t0


@jax.jit
def _eval_chunk64(bx, by, w, q, cnt):
    """sum_i w_i Sigma(beta_i) / M over the first ``cnt`` rays of a chunk for each draw of ``q`` (draws, 7) in
    float64: the reference, the density of :data:`~hilens_infer.raytrace.profiles.HI_DISK` (hi.disk) on every
    ray. Each draw loops over steps of :data:`_STEP_BLOCKS` x :data:`_BLOCK` rays up to its own count (rays of
    the last step past it masked to 0), so padded draws (count 0) cost nothing."""
    step = _STEP_BLOCKS * _BLOCK
    ray = jnp.arange(step)

    def one(a):
        p, n = a
        c = disk_constants(*(p[i] for i in range(7)))

        def body(s, tot):
            o = s * step
            xs, ys, ws = (jax.lax.dynamic_slice(v, (o,), (step,)) for v in (bx, by, w))
            val = jnp.where(o + ray < n, ws * surface_density_from_constants(xs, ys, c), 0.0)
            return tot + jnp.sum(val)

        return jax.lax.fori_loop(0, (n + step - 1) // step, body, jnp.float64(0.0)) / p[4]

    return jax.lax.map(one, (q, cnt))


def sum_rays64(x, y, w, params) -> float:
    """mu = sum_i w_i Sigma(beta_i) / M of one HI disk (``params``: scalar :data:`HI_DISK` parameters) over every
    ray (x, y arcsec, weights arcsec^2; any order), in float64 through the fixed-shape chunk kernel: no compile
    per grid size (the sum of :meth:`SourcePlaneGrid.magnification`, summed chunk by chunk)."""
    x, y, w = (np.asarray(v, float).ravel() for v in (x, y, w))
    q = np.tile(np.array([float(np.asarray(params[k])) for k in _DISK_KEYS]), (_EVAL_BATCH, 1))
    cnt = np.zeros(_EVAL_BATCH, np.int32)
    tot = 0.0
    for c0 in range(0, x.size, _CHUNK):
        k = min(_CHUNK, x.size - c0)
        parts = []
        for v, fill in ((x, 1e6), (y, 1e6), (w, 0.0)):
            a = np.full(_CHUNK, fill)
            a[:k] = v[c0:c0 + k]
            parts.append(jax.device_put(a))
        cnt[0] = k
        tot += float(np.asarray(_eval_chunk64(*parts, q, cnt))[0])
    return tot


_EVAL32: dict = {}


def _evaluator32():
    """:func:`_eval_chunk32` as a stored kernel for chunks of :data:`_CHUNK` rays (``jaxcache.stored_kernel``: a
    later process loads its compiled executable instead of tracing and compiling it again); memoised here so that a
    call does not rebuild the example arrays."""
    hit = _EVAL32.get(_CHUNK)
    if hit is None:
        z = np.zeros(_CHUNK, np.float32)
        hit = _EVAL32[_CHUNK] = stored_kernel("eval_chunk32", _eval_chunk32, z, z, z, np.zeros((_EVAL_BATCH, 7)),
                                              np.zeros(_EVAL_BATCH, np.int32))
    return hit


@jax.jit
def _eval_chunk32(bx, by, w, q, cnt):
    """sum_i w_i Sigma(beta_i) / M per draw as :func:`_eval_chunk64` over the first ``cnt`` rays of a chunk, on
    float32 rays: the disk shape in float32 (the amplitude, a constant, is applied in float64),
    blocks of :data:`_BLOCK` rays summed in float32, the block sums in float64.

    The shape is hi.disk's exp(-x) / (1 + R_c exp(-1.6 x)) = e^5 / (1 + R_c e^8) with e = exp(-x/5)
    (Obreschkow et al. 2009, ApJ 698, 1467; hi.disk.sigma_hi_msun_per_kpc2); the factors 1/5, 1/r_d and 1/q are
    folded into the rotation so that e = exp(-|A (beta - beta_0)|). Blocks are summed by a dot product with ones
    (vectorised). Each draw loops over steps of :data:`_STEP_BLOCKS` blocks up to its own count (data, not shape);
    the blocks of its last step past the count are multiplied by 0.
    """
    f = jnp.float32
    step = _STEP_BLOCKS * _BLOCK
    ones = jnp.ones(_BLOCK, dtype=f)
    blk = jnp.arange(_STEP_BLOCKS)

    def one(a):
        p, n = a
        c = disk_constants(*(p[i] for i in range(7)))
        k = 0.2 * c.inv_rd
        a11, a12 = f(k * c.sin_pa), f(k * c.cos_pa)
        a21, a22 = f(k * c.inv_q * c.cos_pa), f(-k * c.inv_q * c.sin_pa)
        x0, y0, rc = f(c.x0), f(c.y0), f(c.r_c)
        nb = n // _BLOCK  # counts are multiples of the block

        def body(s, tot):
            o = s * step
            dx = jax.lax.dynamic_slice(bx, (o,), (step,)) - x0
            dy = jax.lax.dynamic_slice(by, (o,), (step,)) - y0
            ww = jax.lax.dynamic_slice(w, (o,), (step,))
            u = dx * a11 + dy * a12
            v = dx * a21 + dy * a22
            e = jnp.exp(-jnp.sqrt(u * u + v * v))
            e4 = (e * e) * (e * e)
            val = (ww * (e4 * e) / (1.0 + rc * (e4 * e4))).reshape(_STEP_BLOCKS, _BLOCK)
            part = jnp.dot(val, ones, preferred_element_type=f)
            part = jnp.where(s * _STEP_BLOCKS + blk < nb, part, f(0.0))
            return tot + jnp.sum(part.astype(jnp.float64))

        tot = jax.lax.fori_loop(0, (nb + _STEP_BLOCKS - 1) // _STEP_BLOCKS, body, jnp.float64(0.0))
        return tot * c.amp / p[4]

    return jax.lax.map(one, (q, cnt))
