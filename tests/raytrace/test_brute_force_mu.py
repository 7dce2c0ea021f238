"""mu_HI of the package against an independent brute-force integration on real cluster models (issue 10).

The brute force shares with the package only the lens equation's inputs and the source profile:

* Williams HFF v4 maps: the two FITS files are read here with astropy, positions go frame -> sky -> map pixel
  through astropy's own TAN (``astropy.wcs``), the deflection at a pixel position is
  ``scipy.ndimage.map_coordinates`` on the raw arrays (order 1 = the package's bilinear model; order 3, a cubic
  B-spline, measures how much the interpolation model itself matters), scaled by D_LS/D_S from
  ``astropy.cosmology.Planck15`` (the package's cosmology for every model);
* CATS Lenstool models: beta(theta) is the package's own dPIE sum (``lens.source_positions`` with Planck 2015),
  so what is independent there is the integration;
* the integration: one uniform lattice of pixel centres (no adaptive pixel, no critical-curve refinement, no
  ray table, and no tail cut but the region's), restricted to the cells of a coarse search lattice whose
  source-plane image comes within 20 r_d of the disk centre (dilated by one cell; the mass beyond 20 r_d is
  4.8e-8), mu = sum Sigma(beta) p^2 / M_HI; its lattice is not aligned with the package's;
* the profile: ``hi.disk.projected_surface_density`` with r_d from ``hi.disk.solve_rd_kpc`` (the profile is
  the physics under test elsewhere, tests/hi/test_hi.py; reusing it here tests the lensing integral only).

The measured agreement and the brute force's own convergence are in docs/architecture.md "Tests and CI" and at
``TOL`` below. The tests print each case (``pytest -s``).
"""
from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np
import pytest
from astropy import units as u
from astropy.cosmology import Planck15
from astropy.io import fits
from astropy.wcs import WCS
from scipy import ndimage

from hilens_infer import random as hrandom
from hilens_infer.hi.disk import projected_surface_density, solve_rd_kpc

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
R_C = float(np.exp(-0.1))
#: (log M_HI, inclination deg, PA deg East of North): two masses, two orientations
DISKS = ((9.0, 30.0, 20.0), (9.5, 70.0, 110.0), (10.0, 55.0, -40.0))


def _d_ls(z1: float, z2: float):
    """D_A between z1 and z2 (astropy >= 8 takes two redshifts in angular_diameter_distance)."""
    try:
        return Planck15.angular_diameter_distance(z1, z2)
    except TypeError:
        return Planck15.angular_diameter_distance_z1z2(z1, z2)


# ---- the disk, from astropy distances ---------------------------------------------------------------------
def disk_rd_arcsec(log_mhi: float, z: float) -> float:
    """Scale length r_d in arcsec: r_d(kpc) of the normalised Obreschkow profile over D_A(z) (Planck 2015)."""
    kpc_per_arcsec = Planck15.angular_diameter_distance(z).to_value(u.kpc) / ARCSEC_PER_RAD
    return float(solve_rd_kpc(log_mhi, R_C)) / kpc_per_arcsec


# ---- Williams map: an independent reader and interpolator ---------------------------------------------------
class WilliamsBrute:
    """beta(theta) through an HFF deflection-map pair read with astropy; positions in ``frame`` (x East, y North).

    ``order``: map_coordinates spline order (1 bilinear, 3 cubic B-spline). HFF convention: the files give the
    deflection in arcsec along the map's pixel axes 1 and 2 for D_LS/D_S = 1, so a ray at map pixel (i, j)
    lands at (i, j) - eff (alpha_x, alpha_y) / (pixel scale) (lens equation, e.g. Schneider, Ehlers & Falco 1992,
    Eq. 5.7, in pixel units).
    """

    def __init__(self, x_path, y_path, z_lens: float, z_source: float, frame, order: int = 1):
        self.ax = fits.getdata(x_path).astype(float)
        self.ay = fits.getdata(y_path).astype(float)
        self.wmap = WCS(fits.getheader(x_path)).celestial
        self.scale = self.wmap.proj_plane_pixel_scales()
        self.scale = np.array([s.to_value(u.arcsec) for s in self.scale])
        # the frame as a 1"-pixel TAN WCS whose 0-based pixel (-x, y) is frame offset (x, y)
        wf = WCS(naxis=2)
        wf.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        wf.wcs.crval = [frame.ra0_deg, frame.dec0_deg]
        wf.wcs.crpix = [1.0, 1.0]
        wf.wcs.cdelt = [-1.0 / 3600.0, 1.0 / 3600.0]
        wf.wcs.radesys = self.wmap.wcs.radesys or "ICRS"
        self.wf = wf
        self.eff = float(_d_ls(z_lens, z_source) / Planck15.angular_diameter_distance(z_source))
        self.order = order

    def _frame_to_map(self, x, y):
        ra, dec = self.wf.wcs_pix2world(-x, y, 0)
        return self.wmap.wcs_world2pix(ra, dec, 0)

    def _map_to_frame(self, i, j):
        ra, dec = self.wmap.wcs_pix2world(i, j, 0)
        px, py = self.wf.wcs_world2pix(ra, dec, 0)
        return -px, py

    def frame_box(self, margin_pix: float = 2.0):
        """(x0, x1, y0, y1) arcsec: the frame bounding box of the map's pixel centres, ``margin_pix`` inside."""
        ny, nx = self.ax.shape
        i = np.array([margin_pix, nx - 1 - margin_pix, margin_pix, nx - 1 - margin_pix])
        j = np.array([margin_pix, margin_pix, ny - 1 - margin_pix, ny - 1 - margin_pix])
        x, y = self._map_to_frame(i, j)
        return float(x.min()), float(x.max()), float(y.min()), float(y.max())

    def inside(self, x, y, margin_pix: float = 2.0):
        """True where (x, y) lies at least ``margin_pix`` map pixels inside the map."""
        i, j = self._frame_to_map(x, y)
        ny, nx = self.ax.shape
        return (i >= margin_pix) & (i <= nx - 1 - margin_pix) & (j >= margin_pix) & (j <= ny - 1 - margin_pix)

    def __call__(self, x, y):
        i, j = self._frame_to_map(np.asarray(x, float), np.asarray(y, float))
        c = np.stack([j, i])  # numpy order: axis 0 = FITS axis 2
        dx = ndimage.map_coordinates(self.ax, c, order=self.order, mode="nearest")
        dy = ndimage.map_coordinates(self.ay, c, order=self.order, mode="nearest")
        return self._map_to_frame(i - self.eff * dx / self.scale[0], j - self.eff * dy / self.scale[1])


# ---- the brute-force integral -------------------------------------------------------------------------------
def _beta_chunked(beta_fn, x, y, chunk=1 << 16):
    bx = np.empty_like(x)
    by = np.empty_like(y)
    for s in range(0, x.size, chunk):
        e = min(s + chunk, x.size)
        xs, ys = x[s:e], y[s:e]
        if e - s < chunk:  # pad to one shape: jitted models compile once
            xs = np.pad(xs, (0, chunk - (e - s)), mode="edge")
            ys = np.pad(ys, (0, chunk - (e - s)), mode="edge")
        b = beta_fn(xs, ys)
        bx[s:e] = np.asarray(b[0])[: e - s]
        by[s:e] = np.asarray(b[1])[: e - s]
    return bx, by


def image_cells(beta_fn, centre, reach_arcsec: float, box, cell_arcsec: float, dilate: int = 1):
    """Coarse cells (lower-left corners, arcsec) whose centre maps within ``reach_arcsec`` + the local cell image
    size of ``centre`` in the source plane, dilated by ``dilate`` cells; ``box`` = (x0, x1, y0, y1) searched.

    Returns (corners (n, 2), touches_edge): touches_edge is True if a kept cell lies on the box boundary.
    """
    x0, x1, y0, y1 = box
    nx = int(np.ceil((x1 - x0) / cell_arcsec))
    ny = int(np.ceil((y1 - y0) / cell_arcsec))
    xc = x0 + (np.arange(nx) + 0.5) * cell_arcsec
    yc = y0 + (np.arange(ny) + 0.5) * cell_arcsec
    X, Y = np.meshgrid(xc, yc)
    bx, by = _beta_chunked(beta_fn, X.ravel(), Y.ravel())
    bx, by = bx.reshape(X.shape), by.reshape(X.shape)
    d = np.hypot(bx - centre[0], by - centre[1])
    # local source-plane size of a cell: the largest step to a neighbouring cell centre's image
    step = np.zeros_like(d)
    for ax_ in (0, 1):
        s = np.hypot(np.diff(bx, axis=ax_), np.diff(by, axis=ax_))
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[ax_] = slice(0, -1)
        hi[ax_] = slice(1, None)
        step[tuple(lo)] = np.maximum(step[tuple(lo)], s)
        step[tuple(hi)] = np.maximum(step[tuple(hi)], s)
    keep = d <= reach_arcsec + step
    if dilate:
        keep = ndimage.binary_dilation(keep, iterations=dilate)
    edge = bool(keep[0].any() or keep[-1].any() or keep[:, 0].any() or keep[:, -1].any())
    jj, ii = np.nonzero(keep)
    return np.stack([x0 + ii * cell_arcsec, y0 + jj * cell_arcsec], axis=1), edge


def brute_mu(beta_fn, centre, z_source: float, disks, cells, cell_arcsec: float, pixel_arcsec: float):
    """mu of each disk (log M_HI, i, PA) = sum over a uniform lattice of Sigma(beta(theta)) p^2 / M_HI.

    The lattice: ``cell_arcsec / pixel_arcsec`` (an integer) pixel centres per axis in each kept cell.
    """
    n = int(round(cell_arcsec / pixel_arcsec))
    assert abs(n * pixel_arcsec - cell_arcsec) < 1e-9
    off = (np.arange(n) + 0.5) * pixel_arcsec
    ox, oy = np.meshgrid(off, off)
    x = (cells[:, 0][:, None] + ox.ravel()[None]).ravel()
    y = (cells[:, 1][:, None] + oy.ravel()[None]).ravel()
    bx, by = _beta_chunked(beta_fn, x, y)
    out = []
    for log_mhi, inc, pa in disks:
        sig = projected_surface_density(jnp.asarray(bx), jnp.asarray(by), centre[0], centre[1],
                                        disk_rd_arcsec(log_mhi, z_source), R_C, 1.0, np.deg2rad(inc), np.deg2rad(pa))
        out.append(float(jnp.sum(sig)) * pixel_arcsec**2)
    return np.array(out), x.size


# ---- the checks -----------------------------------------------------------------------------------------------
#: the brute force's own lattice: 0.1" pixels in 0.5" cells kept within 20 r_d (of the largest disk) of the centre
PIXEL_ARCSEC = 0.1
CELL_ARCSEC = 0.5
REACH_RD = 20.0
#: |mu_pkg / mu_brute - 1| allowed: the package's measured worst case against a converged reference (4.2e-4,
#: docs/architecture.md "Ray-tracing defaults") plus the brute force's own error at 0.1" (<= 1.1e-5 from halving
#: its pixel; enlarging its region moves mu by < 1e-9), rounded up
TOL = 5e-4
#: the interpolation model of a map (bilinear vs cubic B-spline) must move mu by less than the 0.2 % target
TOL_INTERPOLATION = 2e-3


def _package_mu(lens, src, centre):
    """mu_HI of DISKS from the simulation path (default GridSettings: three pixel levels for these disks)."""
    from hilens_infer.simulate import magnify_draws

    n = len(DISKS)
    draws = {"log_mhi": np.array([d[0] for d in DISKS]), "r_c": np.full(n, R_C),
             "inc_deg": np.array([d[1] for d in DISKS]), "pa_deg": np.array([d[2] for d in DISKS])}
    return np.asarray(magnify_draws(lens, src.z, centre, draws)["mu"], dtype=float)


def _brute(beta_fn, centre, z, box):
    reach = REACH_RD * max(disk_rd_arcsec(d[0], z) for d in DISKS)
    cells, touches_edge = image_cells(beta_fn, centre, reach, box, CELL_ARCSEC)
    assert not touches_edge, f"the images reach the search box {box}: enlarge it"
    mu, n_rays = brute_mu(beta_fn, centre, z, DISKS, cells, CELL_ARCSEC, PIXEL_ARCSEC)
    return mu, n_rays


def _report(label, mu_pkg, mu_bf, n_rays, t0, c0):
    for d, a, b in zip(DISKS, mu_pkg, mu_bf):
        print(f"{label} log M_HI={d[0]} i={d[1]} PA={d[2]}: mu_pkg={a:.6f} mu_brute={b:.6f} "
              f"rel={a / b - 1:+.2e}")
    print(f"{label}: {n_rays} brute-force rays, {time.perf_counter() - t0:.1f} s wall, "
          f"{time.process_time() - c0:.1f} cpu-s")


@pytest.mark.slow
@pytest.mark.data
def test_williams_map_mu_matches_brute_force(shared_data):
    from hilens_infer.lens.registry import load_lens
    from hilens_infer.sources import load_source

    t0, c0 = time.perf_counter(), time.process_time()
    lens = load_lens("abells1063-williams-v4")
    src = load_source("as1063-triple-z1.43")
    centre = src.source_offsets(lens)
    mu_pkg = _package_mu(lens, src, centre)
    x_path, y_path = (shared_data / "hff_williams_v4" /
                      f"hlsp_frontier_model_abells1063_williams_v4_{a}-arcsec-deflect.fits" for a in "xy")
    bilinear = WilliamsBrute(x_path, y_path, lens.z_lens, src.z, lens.frame, order=1)
    # the reader is independent: it must give the package's bilinear beta (both exact at map pixel centres)
    rng = hrandom.rng(10)
    xs, ys = centre[0] + rng.uniform(-40.0, 40.0, 2000), centre[1] + rng.uniform(-40.0, 40.0, 2000)
    bx, by = (np.asarray(b) for b in lens.source_positions(xs, ys, src.z))
    ox, oy = bilinear(xs, ys)
    assert np.max(np.hypot(bx - ox, by - oy)) < 1e-6  # arcsec; measured 2e-10
    # search box: the map's pixel-centre rectangle, within 100" of the source
    mb = bilinear.frame_box()
    box = (max(mb[0], centre[0] - 100.0), min(mb[1], centre[0] + 100.0),
           max(mb[2], centre[1] - 100.0), min(mb[3], centre[1] + 100.0))
    mu_bf, n_rays = _brute(bilinear, centre, src.z, box)
    mu_cubic, _ = _brute(WilliamsBrute(x_path, y_path, lens.z_lens, src.z, lens.frame, order=3), centre, src.z, box)
    _report("Williams v4 AS1063 (bilinear)", mu_pkg, mu_bf, n_rays, t0, c0)
    print("cubic B-spline / bilinear brute force - 1:", np.array2string(mu_cubic / mu_bf - 1, precision=3))
    np.testing.assert_allclose(mu_pkg, mu_bf, rtol=TOL)
    np.testing.assert_allclose(mu_cubic, mu_bf, rtol=TOL_INTERPOLATION)


@pytest.mark.slow
@pytest.mark.data
def test_cats_lenstool_mu_matches_brute_force(shared_data):
    from hilens_infer.cosmology import default_cosmology
    from hilens_infer.lens.registry import load_lens
    from hilens_infer.sources import load_source

    t0, c0 = time.perf_counter(), time.process_time()
    lens = load_lens("abells1063-cats-gold")
    assert len(lens.planes) == 1
    src = load_source("as1063-triple-z1.43")
    centre = src.source_offsets(lens)
    mu_pkg = _package_mu(lens, src, centre)
    planck = default_cosmology()  # the science layer's cosmology (Lenstool's own only reproduces Lenstool)

    def beta(x, y):
        return lens.source_positions(x, y, src.z, planck)

    box = (centre[0] - 100.0, centre[0] + 100.0, centre[1] - 100.0, centre[1] + 100.0)
    mu_bf, n_rays = _brute(beta, centre, src.z, box)
    _report("CATS gold AS1063", mu_pkg, mu_bf, n_rays, t0, c0)
    np.testing.assert_allclose(mu_pkg, mu_bf, rtol=TOL)
