"""Benchmark: all potentials of a Lenstool model on a regular grid, jitted, against a NumPy loop.

Case (issue "real cluster lens models"): Abell 2744 (CATS, 258 dPIE potentials: 206 elliptical,
52 circular) on a 1500 x 1500 grid (300" at 0.2", the field of an HFF export), evaluated in
Lenstool coordinates (``LenstoolPlane.deflection_lt``; the grid is built there once, so no RA/Dec
round trip per point). Target: < 5 s on the 2-core development machine, memory < 2 GB.

* hilens: ``plane.deflection_lt(X, Y)`` (jitted; points in chunks of ``lenstool.plane._POINT_CHUNK`` with
  ``lax.map``, ``lax.scan`` over potentials, vectorisable log/atan2). Compiled first (timed
  separately), then the best and median of ``--repeat`` runs.
* baseline: a direct NumPy implementation of the same dPIE formulas (Lenstool e_grad.c case 81:
  Kassiola & Kovner PIEMD difference b0 s/(s-a) [I(a) - I(s)] with ``np.log``/``np.arctan2``, the
  circular branch for eps <= 2e-4), a Python loop over the potentials, on the first ``--subset-rows``
  rows of the grid, scaled to the full grid; its result is compared with hilens' on those rows.
* ``--previous``: also times the previous JAX path (``profiles.dpie_deflection_prepared`` and
  ``dpie_deflection_circular`` over the whole grid, one potential per ``lax.scan`` step).

Prints the times, the speed-up, the agreement, the peak resident memory (``resource.getrusage``)
and the load average (the machine is shared: timings scale with it). Run:
``python benchmarks/lenstool_eval.py [--n 1500] [--repeat 3] [--previous]``.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hilens_infer  # noqa: F401  (x64)
from hilens_infer.lens import lenstool as LT
from hilens_infer.lens.lenstool import plane as LT_plane
from hilens_infer.lens import profiles as P
from hilens_infer.jaxcache import enable as enable_jax_cache
enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

DEFAULT_MODEL = Path(__file__).resolve().parents[1].parent / "shared/data/hff_lenstool/abell2744/cats/best.par"


def numpy_plane(plane, x, y):
    """Direct NumPy dPIE sum over the plane's potentials (one Python-loop iteration per potential)."""
    ax = np.zeros_like(x)
    ay = np.zeros_like(y)
    for p in plane.potentials:
        if p.profil == 14:
            th = np.radians(p.theta_deg)
            g1, g2 = p.emass * np.cos(2 * th), p.emass * np.sin(2 * th)
            dx, dy = x - p.x_arcsec, y - p.y_arcsec
            ax += g1 * dx + g2 * dy
            ay += g2 * dx - g1 * dy
            continue
        if p.v_disp_kms <= 0:
            continue
        b0 = p.b0_arcsec
        a, s = p.rc_arcsec, p.rcut_arcsec
        e = p.eps
        dx, dy = x - p.x_arcsec, y - p.y_arcsec
        if e <= P.DPIE_CIRCULAR_EPS:                     # e_grad.c: circular formula
            R2 = dx * dx + dy * dy
            with np.errstate(invalid="ignore", divide="ignore"):
                t = b0 * s / (s - a) * (1.0 / (np.sqrt(R2 + a * a) + a) - 1.0 / (np.sqrt(R2 + s * s) + s))
            t = np.where(R2 > 0, t, 0.0)
            ax += t * dx
            ay += t * dy
            continue
        c, sn = np.cos(np.radians(p.theta_deg)), np.sin(np.radians(p.theta_deg))
        xr = dx * c + dy * sn
        yr = -dx * sn + dy * c
        sqe = np.sqrt(e)
        cx1 = (1 - e) / (1 + e)
        rho2 = xr * xr / (1 + e) ** 2 + yr * yr / (1 - e) ** 2
        zci = (1 - e * e) / (2 * sqe)        # |zci| of Lenstool's ci05

        def ci05(w):
            # I(w) = -i zci ln[(cx1 x + i (2 sqrt(e) sqrt(w^2 + rho^2) - y / cx1)) / (x + i (2 w sqrt(e) - y))]
            num = cx1 * xr + 1j * (2 * sqe * np.sqrt(w * w + rho2) - yr / cx1)
            den = xr + 1j * (2 * w * sqe - yr)
            L = np.log(num / den)
            return zci * L.imag, -zci * L.real          # -i zci L = zci (Im L - i Re L)

        axa, aya = ci05(a)
        axs, ays = ci05(s)
        f = b0 * s / (s - a)
        gx, gy = f * (axa - axs), f * (aya - ays)
        ax += gx * c - gy * sn
        ay += gx * sn + gy * c
    return ax, ay


def previous_plane(consts, x, y):
    """The previous JAX evaluation (profiles kernels, one potential per scan step over all points)."""
    xf, yf = x.reshape(1, -1), y.reshape(1, -1)
    ax = jnp.zeros(xf.shape[1])
    ay = jnp.zeros(xf.shape[1])
    if "ell" in consts:
        def body(carry, p):
            gx, gy = P.dpie_deflection_prepared(xf, yf, P.dpie_prepare(*[v[None, None] for v in p]))
            return (carry[0] + gx.sum(0), carry[1] + gy.sum(0)), None
        (ax, ay), _ = jax.lax.scan(body, (ax, ay), consts["ell"])
    if "cir" in consts:
        def bodyc(carry, p):
            gx, gy = P.dpie_deflection_circular(xf, yf, *[v[None, None] for v in p])
            return (carry[0] + gx.sum(0), carry[1] + gy.sum(0)), None
        (ax, ay), _ = jax.lax.scan(bodyc, (ax, ay), consts["cir"])
    return ax.reshape(x.shape), ay.reshape(x.shape)


def _timed(fn, repeat):
    ts, cs = [], []
    out = None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return out, ts, cs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(DEFAULT_MODEL), help="Lenstool best.par (default: Abell 2744 CATS)")
    ap.add_argument("--n", type=int, default=1500, help="grid points per side (default 1500)")
    ap.add_argument("--half-width", type=float, default=150.0, help="grid half width, arcsec (default 150)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs after compilation (default 3)")
    ap.add_argument("--subset-rows", type=int, default=60, help="grid rows for the NumPy baseline (default 60)")
    ap.add_argument("--previous", action="store_true", help="also time the previous JAX implementation")
    args = ap.parse_args(argv)

    load0 = os.getloadavg()
    model = LT.read_lenstool(args.model)
    if len(model.planes) != 1:
        print("note: multi-plane model; benchmarking its first plane", file=sys.stderr)
    plane = model.planes[0]
    g = np.linspace(-args.half_width, args.half_width, args.n)
    X, Y = np.meshgrid(g, g)                      # Lenstool coordinates, built once
    Xj, Yj = jnp.asarray(X), jnp.asarray(Y)
    npts = X.size
    print(f"model {model.name}: {plane}")
    print(f"grid {args.n} x {args.n} = {npts} points, {len(plane.potentials)} potentials, chunk "
          f"{LT_plane._POINT_CHUNK} points; load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} on "
          f"{os.cpu_count()} CPUs")

    t = time.perf_counter()
    compiled = jax.jit(LT_plane._plane_deflection).lower(plane._consts, Xj, Yj).compile()
    t_compile = time.perf_counter() - t
    (ax, ay), ts, cs = _timed(lambda: compiled(plane._consts, Xj, Yj), args.repeat)
    ax, ay = np.asarray(ax), np.asarray(ay)
    t_best, t_med = min(ts), float(np.median(ts))
    per = t_best / (npts * len(plane.potentials)) * 1e9
    print(f"hilens jitted     : compile {t_compile:.2f} s; run best {t_best:.3f} s, median {t_med:.3f} s "
          f"(cpu {min(cs):.3f} s), {per:.2f} ns per point and potential")

    rows = max(1, min(args.subset_rows, args.n))
    xs, ys = X[:rows].ravel(), Y[:rows].ravel()
    t = time.perf_counter()
    bx, by = numpy_plane(plane, xs, ys)
    t_np_sub = time.perf_counter() - t
    t_np = t_np_sub * npts / xs.size
    mag = np.hypot(ax[:rows].ravel(), ay[:rows].ravel())
    rel = float(np.max(np.hypot(ax[:rows].ravel() - bx, ay[:rows].ravel() - by) / np.maximum(mag, 1e-300)))
    print(f"numpy loop        : {t_np_sub:.2f} s on {xs.size} points -> {t_np:.1f} s for the grid (scaled)")
    print(f"speed-up          : {t_np / t_best:.1f}x (best) / {t_np / t_med:.1f}x (median); "
          f"max relative difference to numpy {rel:.1e}")

    if args.previous:
        cp = jax.jit(previous_plane).lower(plane._consts, Xj, Yj).compile()
        (px, py), pts, _ = _timed(lambda: cp(plane._consts, Xj, Yj), max(1, args.repeat - 1))
        relp = float(np.max(np.hypot(np.asarray(px) - ax, np.asarray(py) - ay) / np.maximum(np.hypot(ax, ay),
                                                                                              1e-300)))
        print(f"previous JAX path : best {min(pts):.3f} s ({min(pts) / t_best:.1f}x slower); max relative "
              f"difference {relp:.1e}")

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # kB on Linux
    load1 = os.getloadavg()
    print(f"peak memory       : {peak_mb:.0f} MB (max resident set size of this process)")
    print(f"load average now  : {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    print(f"target < 5 s      : {'met' if t_best < 5.0 else 'NOT met'} (best run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
