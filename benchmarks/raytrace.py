"""Benchmark: HI-disk draws per second behind an analytic cluster lens, against a NumPy baseline.

Case (issue 2): a Great-Arc-like source, z_s = 0.725 behind a z = 0.375 cluster of a few hundred
dPIE components, log M_HI = 9.8, 0.2 arcsec image-plane pixels, images spread over ~40 arcsec.

* hilens: ``build_source_plane_grid`` once (timed separately), then ``SourcePlaneGrid.magnifications``
  over N draws of (PA, inclination, R_c) at the default accuracy.
* baseline: a straightforward NumPy pixel-centre implementation of the same method: per draw, look
  up the deflection on the image grid (bilinear interpolation in a precomputed deflection map),
  rasterise the disk on a source-plane image, interpolate that image at the traced positions, sum.

Prints both rates, their ratio, mu agreement, and the peak resident memory. Run:
``python benchmarks/raytrace.py [--draws 3000] [--components 300]``.
"""
from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from scipy import ndimage

import hilens_infer  # noqa: F401  (x64)
from hilens_infer.cosmology import PLANCK15
from hilens_infer.hi.disk import solve_rd_kpc
from hilens_infer.lens import profiles as P
from hilens_infer.lens.parametric import Component, ParametricLens
from hilens_infer.raytrace import (HI_DISK, GridSettings, build_source_plane_grid, find_images, hi_disk_params,
                                   hi_disk_radius_arcsec)
from hilens_infer.sky import SkyFrame
from hilens_infer.jaxcache import enable as enable_jax_cache
enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

Z_LENS, Z_SOURCE, LOG_MHI = 0.375, 0.725, 9.8


def cluster_lens(n_components: int, seed: int = 2) -> ParametricLens:
    """A cluster-like lens: two large-core dPIE haloes plus n-2 galaxy-scale dPIEs (fixed seed)."""
    rng = np.random.default_rng(seed)
    comps = [Component("dpie", dict(b0_arcsec=float(P.dpie_b0_arcsec(1100.0)), eps=0.25, phi_rad=0.6,
                                    a_arcsec=12.0, s_arcsec=250.0), 0.0, 0.0),
             Component("dpie", dict(b0_arcsec=float(P.dpie_b0_arcsec(650.0)), eps=0.2, phi_rad=1.9,
                                    a_arcsec=6.0, s_arcsec=150.0), -8.0, 30.0)]
    for _ in range(n_components - 2):
        r = 70.0 * np.sqrt(rng.uniform())
        t = rng.uniform(0, 2 * np.pi)
        comps.append(Component("dpie", dict(b0_arcsec=float(P.dpie_b0_arcsec(rng.uniform(60, 220))),
                                            eps=float(rng.uniform(0.0, 0.3)), phi_rad=float(rng.uniform(0, np.pi)),
                                            a_arcsec=0.05, s_arcsec=float(rng.uniform(3, 15))),
                               float(r * np.cos(t)), float(r * np.sin(t))))
    return ParametricLens("bench-cluster", SkyFrame(39.97134, -1.58226), Z_LENS, comps)


def baseline_numpy(lens, grid_box, pixel, params, n_draws, src_pixel):
    """NumPy pixel-centre method: per draw, deflection lookup + source raster + interpolation + sum."""
    (x0, x1, y0, y1) = grid_box
    xs = np.arange(x1, x0 - 1e-9, -pixel)  # West to the right, as the FITS grid
    ys = np.arange(y0, y1 + 1e-9, pixel)
    X, Y = np.meshgrid(xs, ys)
    # deflection map at 0.2" over the box (computed once, as a precomputed map would be)
    ax, ay = lens.deflection_arcsec(X, Y)
    ax = np.asarray(ax)
    ay = np.asarray(ay)
    eff = float(PLANCK15.lens_efficiency(Z_LENS, Z_SOURCE))
    # fractional pixel coordinates of the image grid in the map (identity here, but looked up per draw)
    rows, cols = np.mgrid[0:X.shape[0], 0:X.shape[1]].astype(float)
    mus = []
    t0 = time.perf_counter()
    for k in range(n_draws):
        p = {kk: float(np.asarray(v)[k]) for kk, v in params.items()}
        dax = ndimage.map_coordinates(ax, [rows, cols], order=1)
        day = ndimage.map_coordinates(ay, [rows, cols], order=1)
        bx = X - eff * dax
        by = Y - eff * day
        # source raster around the disk centre
        h = hi_disk_radius_arcsec(p["r_d_arcsec"])
        sx = np.arange(p["x0"] - h, p["x0"] + h + 1e-9, src_pixel)
        sy = np.arange(p["y0"] - h, p["y0"] + h + 1e-9, src_pixel)
        SX, SY = np.meshgrid(sx, sy)
        dx, dy = SX - p["x0"], SY - p["y0"]
        sp, cp = np.sin(p["pa_rad"]), np.cos(p["pa_rad"])
        q = max(np.cos(p["inc_rad"]), 0.05)
        u = dx * sp + dy * cp
        v = (dx * cp - dy * sp) / q
        r = np.sqrt(u * u + v * v) / p["r_d_arcsec"]
        shape = np.exp(-r) / (1 + p["r_c"] * np.exp(-1.6 * r))
        src = shape / (shape.sum() * src_pixel**2) * p["mass"]  # normalised on its own raster
        ci = (bx - sx[0]) / src_pixel
        cj = (by - sy[0]) / src_pixel
        lensed = ndimage.map_coordinates(src, [cj, ci], order=1, cval=0.0)
        mus.append(lensed.sum() * pixel**2 / p["mass"])
    return np.array(mus), time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=3000)
    ap.add_argument("--baseline-draws", type=int, default=40)
    ap.add_argument("--components", type=int, default=300)
    ap.add_argument("--source", type=float, nargs=2, default=(-2.0, 5.0),
                    help="source x y (arcsec; the default has 5 images spread over 43 arcsec)")
    args = ap.parse_args(argv)

    lens = cluster_lens(args.components)
    xs, ys = args.source
    imgs = find_images(lens, xs, ys, Z_SOURCE, PLANCK15, region=(-80, 80, -80, 80), pixel_arcsec=0.5)
    spread = max(np.hypot(*(a - b)) for a in imgs for b in imgs) if len(imgs) > 1 else 0.0
    rng = np.random.default_rng(0)
    n = args.draws
    params = hi_disk_params(np.full(n, LOG_MHI), np.exp(rng.normal(-0.1, 0.3, n)),
                            np.rad2deg(np.arccos(rng.uniform(0, 1, n))), rng.uniform(0, 180, n), xs, ys, Z_SOURCE,
                            PLANCK15)
    r_d = float(solve_rd_kpc(LOG_MHI, np.exp(-0.1))) / PLANCK15.kpc_per_arcsec(Z_SOURCE)
    settings = GridSettings(search_half_size_arcsec=90.0)
    radius = hi_disk_radius_arcsec(float(np.max(params["r_d_arcsec"])), settings.tail_fraction)

    t = time.perf_counter()
    grid = build_source_plane_grid(lens, Z_SOURCE, (xs, ys), radius, settings, PLANCK15)
    t_build = time.perf_counter() - t
    grid.magnifications(HI_DISK, {k: v[:64] for k, v in params.items()})  # compile
    i0, i1, j0, j1 = grid.lattice_bounds()
    p = grid.pixel_arcsec
    box = (-i1 * p, -i0 * p, j0 * p, j1 * p)
    nb = args.baseline_draws
    # alternate the two measurements (3 rounds, best of each): load on a shared machine hits both alike
    t_draws, t_b = np.inf, np.inf
    for _ in range(3):
        t = time.perf_counter()
        mu = grid.magnifications(HI_DISK, params)
        t_draws = min(t_draws, time.perf_counter() - t)
        mu_b, tb = baseline_numpy(lens, box, p, {k: np.asarray(v[:nb]) for k, v in params.items()}, nb,
                                  src_pixel=r_d / 8)
        t_b = min(t_b, tb)
    rate = n / t_draws
    rate_b = nb / t_b
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    print(f"lens: {args.components} dPIE components, z_l = {Z_LENS}; source z_s = {Z_SOURCE}, "
          f"log M_HI = {LOG_MHI}, r_d = {r_d:.2f} arcsec")
    print(f"images: {len(imgs)} spread over {spread:.1f} arcsec; traced box {box[1]-box[0]:.1f} x "
          f"{box[3]-box[2]:.1f} arcsec")
    print(f"grid: pixel {p} arcsec, {grid.n_pixels} pixels kept, {grid.n_rays} rays/draw, "
          f"{grid.info['n_refined']} refined; build {t_build:.2f} s (once per lens and source)")
    print(f"hilens   : {rate:10.1f} draws/s  ({n} draws in {t_draws:.2f} s, after compilation; best of 3)")
    print(f"baseline : {rate_b:10.2f} draws/s  ({nb} draws in {t_b:.2f} s, NumPy, full box {p} arcsec; best of 3)")
    print(f"speed-up : {rate / rate_b:10.1f} x   (target >= 100 x)")
    print(f"target   : >= 1000 draws/s -> {'met' if rate >= 1000 else 'NOT met'}")
    print(f"mu (first {nb} draws): hilens mean {mu[:nb].mean():.4f}, baseline mean {mu_b.mean():.4f}, "
          f"max |rel diff| {np.max(np.abs(mu_b / mu[:nb] - 1)):.2e}")
    print(f"peak resident memory: {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
