"""Ray tracer against exact solutions: SIS + uniform disk, SIS + compact Gaussian, no lens,
surface-brightness conservation, image finding, and the default accuracy on Obreschkow disks."""
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS

from hilens_infer import random as hrandom
from hilens_infer.cosmology import PLANCK15
from hilens_infer.errors import InputError
from hilens_infer.lens import profiles as P
from hilens_infer.raytrace import (GAUSSIAN, HI_DISK, UNIFORM_DISK, GridSettings, build_source_plane_grid,
                                   find_images, hi_disk_params, magnify_hi_disk, point_magnification)
from lens_doubles import KernelLens  # tests/lens_doubles.py


THETA_E = 10.0
SIS = KernelLens(((P.sis_deflection, dict(x0=0.0, y0=0.0, theta_e=THETA_E)),))
NOLENS = KernelLens(())


@pytest.mark.parametrize("radius", [20.0, 5.0, 2.0])
def test_sis_uniform_disk_exact(radius):
    # SIS + centred uniform disk: mu = (1 + tE/R)^2 for R > tE, 4 tE/R for R < tE (image areas)
    st = GridSettings(pixel_arcsec=0.05, supersample=2, search_half_size_arcsec=45)
    g = build_source_plane_grid(SIS, 1.0, (0.0, 0.0), radius * 1.05, st)
    p = {"x0": 0.0, "y0": 0.0, "radius": radius, "amplitude": 1.0}
    mu = float(g.magnification(UNIFORM_DISK, p))
    exact = (1 + THETA_E / radius) ** 2 if radius > THETA_E else 4 * THETA_E / radius
    # a hard edge misassigns only rays within half a sub-pixel (0.0125") of the image boundaries:
    # <= 1.3 % of the image area for R = 2; the signed errors cancel to first order, so 1e-3 is safe
    assert mu == pytest.approx(exact, rel=1e-3)


def _mean_inverse_distance(beta, sigma, n=1500):
    # <1/|b|> over a circular Gaussian centred at distance beta (polar quadrature about the lens centre)
    r = np.linspace(1e-6, beta + 8 * sigma, n)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    R, PH = np.meshgrid(r, phi, indexing="ij")
    d2 = R**2 + beta**2 - 2 * R * beta * np.cos(PH)
    w = np.exp(-0.5 * d2 / sigma**2) / (2 * np.pi * sigma**2)
    dr, dphi = r[1] - r[0], phi[1] - phi[0]
    return float(np.sum(w * dr * dphi))  # integrand (1/r) * w * r dr dphi


@pytest.mark.parametrize("beta,sigma", [(2.0, 0.1), (4.0, 0.05)])
def test_compact_gaussian_approaches_point_source(beta, sigma):
    # SIS point-source total magnification for beta < tE is 2 tE/beta (both images); a Gaussian of
    # width sigma gets exactly 2 tE <1/|b|> over the Gaussian
    st = GridSettings(pixel_arcsec=0.02, supersample=2, coarse_pixel_arcsec=0.5, search_half_size_arcsec=16)
    g = build_source_plane_grid(SIS, 1.0, (beta, 0.0), 8 * sigma, st)
    mu = float(g.magnification(GAUSSIAN, {"x0": beta, "y0": 0.0, "sigma": sigma, "flux": 1.0}))
    exact = 2 * THETA_E * _mean_inverse_distance(beta, sigma)
    assert mu == pytest.approx(exact, rel=2e-4)
    # and the finite-size correction is second order in sigma/beta: within (sigma/beta)^2 of the point value
    assert abs(mu / (2 * THETA_E / beta) - 1) < (sigma / beta) ** 2


def test_no_lens_gives_unit_magnification():
    st = GridSettings(pixel_arcsec=0.1, supersample=2, tail_fraction=1e-7, search_half_size_arcsec=40)
    res = magnify_hi_disk(NOLENS, 3.0, 1.0, 0.725, 9.8, 60.0, 30.0, settings=st)
    assert res.mu == pytest.approx(1.0, abs=1e-6)


def test_surface_brightness_conserved():
    # the lensed image's peak cannot exceed the source's peak and, with fine pixels, reaches it
    st = GridSettings(pixel_arcsec=0.02, supersample=1, coarse_pixel_arcsec=0.5, search_half_size_arcsec=16)
    p = {"x0": 3.0, "y0": 0.0, "sigma": 0.2, "flux": 1.0}
    g = build_source_plane_grid(SIS, 1.0, (3.0, 0.0), 1.6, st)
    img, _, _ = g.image(GAUSSIAN, p)
    peak = 1.0 / (2 * np.pi * 0.2**2)
    assert img.max() <= peak * (1 + 1e-12)
    assert img.max() > peak * 0.995


def test_point_magnification_sis():
    # SIS: mu(theta) = 1 / (1 - tE/|theta|)
    th = np.array([15.0, 25.0, 6.0])
    mu = point_magnification(SIS, th, np.zeros(3), 1.0)
    assert np.allclose(mu, 1 / (1 - THETA_E / th), rtol=1e-10)


def test_find_images_sis_exact():
    bx, by = 2.0, 0.5
    b = np.hypot(bx, by)
    imgs = find_images(SIS, bx, by, 1.0, region=(-20, 20, -20, 20))
    assert imgs.shape == (2, 2)
    r = np.hypot(imgs[:, 0], imgs[:, 1])
    assert np.allclose(np.sort(r), [THETA_E - b, THETA_E + b], atol=1e-8)


def test_find_images_cored_sie_odd_number():
    # a non-singular lens has an odd number of images (Burke 1981); all map back to the source
    lens = KernelLens(((P.sie_deflection, dict(x0=0.0, y0=0.0, theta_e=10.0, q=0.7, phi_rad=0.3, s_arcsec=1.0)),))
    for src in [(0.3, 0.2), (1.5, -0.4), (8.0, 3.0)]:
        imgs = find_images(lens, *src, 1.0, region=(-25, 25, -25, 25), pixel_arcsec=0.25)
        assert imgs.shape[0] % 2 == 1
        bx, by = lens.source_positions(imgs[:, 0], imgs[:, 1], 1.0)
        assert np.allclose(np.asarray(bx), src[0], atol=1e-6) and np.allclose(np.asarray(by), src[1], atol=1e-6)


def test_source_plane_magnification_map_sis():
    # mu_src(beta) = 2 tE / beta inside the Einstein radius (sum over both images)
    st = GridSettings(pixel_arcsec=0.05, supersample=2, search_half_size_arcsec=30)
    g = build_source_plane_grid(SIS, 1.0, (3.0, 0.0), 1.5, st)
    m, xe, ye = g.source_magnification_map(cell_arcsec=0.1, half_size_arcsec=1.0)
    xc = 0.5 * (xe[1:] + xe[:-1])
    yc = 0.5 * (ye[1:] + ye[:-1])
    X, Y = np.meshgrid(xc, yc)
    b = np.hypot(X, Y)
    ok = np.hypot(X - 3.0, Y) < 0.9
    # each 0.1" cell holds ~ (0.1/0.025)^2 mu ~ 100 rays: lattice aliasing ~ a few %; the mean is tight
    ratio = m[ok] / (2 * THETA_E / b[ok])
    assert np.median(np.abs(ratio - 1)) < 0.05
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.01)


def test_many_draws_equal_single_draws_and_are_reproducible():
    st = GridSettings(search_half_size_arcsec=40)
    rng = hrandom.rng(3)
    n = 7
    p = hi_disk_params(np.full(n, 9.5), np.exp(rng.normal(-0.1, 0.3, n)), rng.uniform(0, 90, n),
                       rng.uniform(0, 180, n), 4.0, 1.0, 0.725)
    g = build_source_plane_grid(SIS, 0.725, (4.0, 1.0), 20.0, st)
    single = [float(g.magnification(HI_DISK, {k: v[i] for k, v in p.items()})) for i in range(n)]
    # HI disks go through the sorted RayTable: each draw stops at its tail radius (< ~1e-5 of its mass beyond)
    mu64 = g.magnifications(HI_DISK, p, precision="float64")
    assert np.allclose(mu64, single, rtol=2e-5) and not np.allclose(mu64, single, rtol=1e-12)
    mu = g.magnifications(HI_DISK, p)  # default float32 rays, float64 block sums
    assert np.allclose(mu, mu64, rtol=1e-6)
    assert np.array_equal(mu, g.magnifications(HI_DISK, p))
    # other profiles: vmapped batches of every ray, exactly the single-draw sum
    gp = {"x0": p["x0"], "y0": p["y0"], "sigma": np.linspace(0.3, 1.5, n), "flux": np.ones(n)}
    mg = g.magnifications(GAUSSIAN, gp, batch=3)
    sg = [float(g.magnification(GAUSSIAN, {k: v[i] for k, v in gp.items()})) for i in range(n)]
    assert np.allclose(mg, sg, rtol=1e-12) and np.array_equal(mg, g.magnifications(GAUSSIAN, gp, batch=3))


def test_lensed_image_fits_flux_and_position(tmp_path):
    st = GridSettings(pixel_arcsec=0.1, supersample=2, search_half_size_arcsec=30)
    frame = NOLENS.frame
    ra, dec = frame.to_radec(5.0, -2.0)
    res = magnify_hi_disk(NOLENS, 5.0, -2.0, 0.725, 9.0, 0.0, 0.0, settings=st)
    path = tmp_path / "img.fits"
    res.write_image(path)
    with fits.open(path) as hdul:
        data = hdul[0].data
        hdr = hdul[0].header
        w = WCS(hdr)
    assert hdr["BUNIT"].startswith("Jy Hz")
    # total flux in the FITS image equals flux_jyhz
    assert data.sum() * 0.1**2 == pytest.approx(res.flux_jyhz, rel=1e-6)
    # the disk centre lands where the WCS says the source is (face-on: the peak pixel)
    j, i = np.unravel_index(np.argmax(data), data.shape)
    pra, pdec = w.all_pix2world(i, j, 0)
    assert abs((pra - ra) * np.cos(np.deg2rad(dec)) * 3600) < 0.1
    assert abs((pdec - dec) * 3600) < 0.1
    # flux relation: S = mu M / (49.7 D_L^2)
    assert res.flux_jyhz == pytest.approx(PLANCK15.hi_flux_jyhz(9.0, res.mu, 0.725), rel=1e-12)


def test_no_image_in_search_box_is_an_error():
    with pytest.raises(InputError, match="no image"):
        build_source_plane_grid(NOLENS, 1.0, (200.0, 0.0), 2.0, GridSettings(search_half_size_arcsec=20))


def test_images_beyond_search_box_are_an_error():
    with pytest.raises(InputError, match="search box"):
        build_source_plane_grid(SIS, 1.0, (0.0, 0.0), 8.0, GridSettings(search_half_size_arcsec=12))


def test_bad_disk_parameters_are_named():
    with pytest.raises(InputError, match="inc"):
        magnify_hi_disk(NOLENS, 0.0, 0.0, 0.725, 9.0, 95.0, 0.0)
    with pytest.raises(InputError, match="z"):
        magnify_hi_disk(NOLENS, 0.0, 0.0, 0.2, 9.0, 30.0, 0.0)


# ---- default accuracy ------------------------------------------------------------------------
SIE_SHEAR = KernelLens(((P.sie_deflection, dict(x0=0.0, y0=0.0, theta_e=30.0, q=0.7, phi_rad=0.7, s_arcsec=1.0)),
                        (P.shear_deflection, dict(x0=0.0, y0=0.0, gamma1=0.03, gamma2=0.02))),
                       z_lens=0.375)


def _planck_lens():
    # same SIE + shear but with the D_LS/D_S of a z = 0.725 source behind z = 0.375 (Planck15)
    eff = float(PLANCK15.lens_efficiency(0.375, 0.725))
    return KernelLens(SIE_SHEAR.kernels, z_lens=0.375, efficiency=eff)


@pytest.mark.slow
@pytest.mark.parametrize("log_mhi", [8.0, 9.0, 10.5])
@pytest.mark.parametrize("inc", [20.0, 75.0])
@pytest.mark.parametrize("where", ["far", "near"])
def test_default_settings_within_0p2_percent(log_mhi, inc, where):
    # far: ~5" from the caustics (mu ~ 4); near: on the major-axis cusp of the tangential caustic (mu ~ 10-40)
    lens = _planck_lens()
    x, y = (6.0, 4.0) if where == "far" else (2.0 * np.cos(0.7), 2.0 * np.sin(0.7))
    default = magnify_hi_disk(lens, x, y, 0.725, log_mhi, inc, 40.0, settings=GridSettings(search_half_size_arcsec=90))
    ref_st = GridSettings(pixel_arcsec=0.05, supersample=2, tail_fraction=1e-7, min_pixels_per_rd=8,
                          search_half_size_arcsec=90)
    ref = magnify_hi_disk(lens, x, y, 0.725, log_mhi, inc, 40.0, settings=ref_st)
    print(f"ACCURACY log_mhi={log_mhi} inc={inc} {where}: mu={default.mu:.5f} ref={ref.mu:.5f} "
          f"rel={default.mu / ref.mu - 1:+.2e}")
    assert default.mu == pytest.approx(ref.mu, rel=2e-3)
    # the pixel a simulation traces this disk on (GridSettings.pixel_levels may coarsen it up to
    # max_pixel_arcsec for large disks: 0.4" for log M_HI 10.5 here)
    st = GridSettings(search_half_size_arcsec=90)
    d = hi_disk_params(log_mhi, float(np.exp(-0.1)), inc, 40.0, x, y, 0.725)
    level = int(st.pixel_levels(float(d["r_d_arcsec"]), abs(np.cos(float(d["inc_rad"])))))
    sim = magnify_hi_disk(lens, x, y, 0.725, log_mhi, inc, 40.0, settings=st.at_level(level))
    print(f"ACCURACY-SIM level={level} pixel={st.at_level(level).pixel_arcsec}: rel={sim.mu / ref.mu - 1:+.2e}")
    assert sim.mu == pytest.approx(ref.mu, rel=2e-3)


@dataclass(frozen=True)
class ZLens(KernelLens):
    """Efficiency depends on the source redshift (a toy D_LS/D_S), as for a real lens."""

    def eff(self, z_source):
        return 1.0 - self.z_lens / z_source

    def source_positions(self, x, y, z_source, cosmology=None):
        ax, ay = self.deflection_arcsec(x, y)
        e = self.eff(z_source)
        return jnp.asarray(x) - e * ax, jnp.asarray(y) - e * ay


@dataclass(frozen=True)
class MemoZLens(ZLens):
    def linear_efficiency(self, z_source, cosmology=None):
        return self.eff(z_source)


def test_single_plane_deflections_equal_direct_tracing():
    # single-plane path: beta = theta - eff * alpha(theta) with one compiled alpha per lens and the coarse
    # search lattice's deflections cached; must equal direct multi-step tracing, for one source and for a
    # second source at another redshift, which reuses the cached lattice (no new entry)
    from hilens_infer.raytrace import tracer as R

    kernels = ((P.sie_deflection, dict(x0=0.0, y0=0.0, theta_e=12.0, q=0.75, phi_rad=0.4, s_arcsec=0.5)),)
    direct = ZLens(kernels)
    memo = MemoZLens(kernels)
    st = GridSettings(search_half_size_arcsec=30)
    p = hi_disk_params(9.0, 0.9, 50.0, 20.0, 1.0, 0.5, 0.725)
    g1 = build_source_plane_grid(direct, 0.725, (1.0, 0.5), 6.0, st)
    g2 = build_source_plane_grid(memo, 0.725, (1.0, 0.5), 6.0, st)
    assert np.array_equal(g1.ij, g2.ij)
    assert np.allclose(np.asarray(g1.bx), np.asarray(g2.bx), atol=1e-12)
    assert float(g1.magnification(HI_DISK, p)) == pytest.approx(float(g2.magnification(HI_DISK, p)), rel=1e-12)
    n_alpha = sum(1 for k in R._COARSE if k[0] == id(memo) and k[1] == "alpha")
    assert n_alpha == 1
    h1 = build_source_plane_grid(direct, 1.2, (1.5, 0.0), 6.0, st)
    h2 = build_source_plane_grid(memo, 1.2, (1.5, 0.0), 6.0, st)
    assert np.array_equal(h1.ij, h2.ij)
    assert np.allclose(np.asarray(h1.bx), np.asarray(h2.bx), atol=1e-12)
    assert sum(1 for k in R._COARSE if k[0] == id(memo) and k[1] == "alpha") == n_alpha


def test_coarse_lattice_cut_from_a_larger_one_is_the_same_trace():
    """A search box inside a lattice traced before (the mass support's whole footprint) is cut from it: the cell
    boxes equal those of tracing the smaller lattice itself, bit for bit (every box is cut from one lattice of
    cells anchored at 0, so each corner is the same number traced by the same elementwise kernel)."""
    from hilens_infer.lens.deflection_map import DeflectionMapLens
    from hilens_infer.lens.parametric import parse_lens_spec
    from hilens_infer.raytrace import tracer as T

    sis = parse_lens_spec("sis:theta_e=10", 0.375)
    wcs = sis.frame.grid_wcs(201, 201, 0.5)
    g = (np.arange(201) - 100.0) * 0.5
    GX, GY = np.meshgrid(-g, g)
    ae, an = (np.asarray(v) for v in sis.deflection_arcsec(jnp.asarray(GX), jnp.asarray(GY)))
    lens = DeflectionMapLens.from_arrays(-ae, an, wcs, 0.375)
    tr = T.Tracer(lens, 1.0, None)
    big = T.search_lattice(lens, 0.0, 0.3, 1.0)[:4]
    full = T.coarse_footprints(tr, 1.0, *big)
    sub = (big[0] + 7, big[1] - 11, big[2] + 3, big[3] - 5)
    cut = T.coarse_footprints(tr, 1.0, *sub)
    for k in [k for k in T._COARSE if k[0] == id(lens)]:
        del T._COARSE[k]
    direct = T.coarse_footprints(tr, 1.0, *sub)
    assert cut.shape == direct.shape == (4, sub[1] - sub[0], sub[3] - sub[2])
    assert np.array_equal(cut, direct)
    assert np.array_equal(full[:, 7:full.shape[1] - 11, 3:full.shape[2] - 5], direct)


def test_critical_pixels_found_across_coarse_cells():
    # SIS: the critical curve is the Einstein circle; every pixel whose centre lies within ~1 pixel of it
    # must be flagged (and none far from it), whichever coarse cell its neighbours belong to
    st = GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=30, refine_factor=2)
    g = build_source_plane_grid(SIS, 1.0, (0.0, 0.3), 2.0, st)
    r = np.hypot(-g.ij[:, 0] * 0.2, g.ij[:, 1] * 0.2)
    e = THETA_E
    flagged = np.zeros(g.n_pixels, bool)
    flagged[g.ref_rows] = True
    near = np.abs(r - e) < 0.1  # within half a pixel: the lattice triangles around it straddle the curve
    assert near.sum() > 100 and flagged[near].all()
    assert not flagged[np.abs(r - e) > 0.45].any()


@pytest.mark.slow
@pytest.mark.parametrize("inc,pa", [(80.0, 90.0), (87.0, 37.0), (90.0, 0.0), (90.0, 90.0)])
def test_default_settings_resolve_thin_disks(inc, pa):
    # nearly edge-on disks: q r_d can be far below the 0.2" pixel; for_disk shrinks the pixel until
    # q r_d >= 0.5 pixel (without it: 4 % errors at i = 87-90 deg, log M_HI = 9)
    lens = _planck_lens()
    x, y = 2.0 * np.cos(0.7), 2.0 * np.sin(0.7)
    default = magnify_hi_disk(lens, x, y, 0.725, 9.0, inc, pa, settings=GridSettings(search_half_size_arcsec=90))
    # reference: 2x finer than the default across the disk thickness, tail 1e-7 (8.6e6 rays, ~1.4 GB).
    # It agrees with a 4x finer one (pixel 0.2/16 -> 0.00625" by the thickness rule, 2x2 sub-rays, 1.35e8 rays,
    # 11 GB) to 1.5e-6 at i = 90 deg (29.353589 vs 29.353544), so it is converged far below the 2e-3 tolerance.
    ref_st = GridSettings(pixel_arcsec=0.2 / 8, supersample=1, tail_fraction=1e-7, min_pixels_per_rd=8,
                          min_pixels_per_thickness=1.5, search_half_size_arcsec=90)
    ref = magnify_hi_disk(lens, x, y, 0.725, 9.0, inc, pa, settings=ref_st)
    assert default.mu == pytest.approx(ref.mu, rel=2e-3)


def _sis_map_lens():
    """An SIE (theta_E = 10", q = 0.7) written as a 0.5" deflection map of 201^2 pixels (a DeflectionMapLens)."""
    from hilens_infer.lens.deflection_map import DeflectionMapLens
    from hilens_infer.lens.parametric import parse_lens_spec

    sis = parse_lens_spec("sie:theta_e=10,q=0.7,pa=30", 0.375)
    wcs = sis.frame.grid_wcs(201, 201, 0.5)
    g = (np.arange(201) - 100.0) * 0.5
    GX, GY = np.meshgrid(-g, g)
    ae, an = (np.asarray(v) for v in sis.deflection_arcsec(jnp.asarray(GX), jnp.asarray(GY)))
    return DeflectionMapLens.from_arrays(-ae, an, wcs, 0.375)


@pytest.mark.parametrize("pixel,centre,radius", [(0.1, (0.5, 0.3), 3.0), (0.025, (2.0, -1.0), 1.2)])
def test_one_ray_fast_path_is_the_general_builder_bit_for_bit(monkeypatch, pixel, centre, radius):
    """The one-ray-per-pixel batch (_trace_batch_1) and the critical-curve test restricted to cells with kept pixels
    give the grid of the general path with the full test bit for bit -- kept pixels, their order, rays,
    critical-curve refinement -- and so the same ray table (the map's caustic crosses these circles: refined pixels
    are present); ray_arrays equals the boolean-mask concatenation it replaces."""
    from hilens_infer.raytrace import RayTable
    from hilens_infer.raytrace import grid as G

    lens = _sis_map_lens()
    st = GridSettings(pixel_arcsec=pixel, search_half_size_arcsec=40.0)
    fast = build_source_plane_grid(lens, 1.3, centre, radius, st)
    monkeypatch.setattr(G, "_ONE_RAY_FAST", False)
    full = G._crosses_critical_blocks
    monkeypatch.setattr(G, "_crosses_critical_blocks", lambda I, J, bx, by, need=None: full(I, J, bx, by))
    ref = build_source_plane_grid(lens, 1.3, centre, radius, st)
    keep = np.ones(ref.n_pixels, bool)
    keep[ref.ref_rows] = False
    x, y, w = ref.ray_arrays()
    assert np.array_equal(x, np.concatenate([ref.bx[keep].ravel(), ref.rbx.ravel()]))
    assert np.array_equal(y, np.concatenate([ref.by[keep].ravel(), ref.rby.ravel()]))
    assert np.array_equal(w[:keep.sum()], np.full(keep.sum(), pixel**2)) and np.all(w[keep.sum():] == pixel**2 / 4)
    assert fast.n_pixels > 1000 and ref.ref_rows.size > 0
    for a in ("ij", "bx", "by", "rbx", "rby", "ref_rows"):
        assert np.array_equal(getattr(fast, a), getattr(ref, a)), a
    assert fast.info == ref.info
    tf, tr = fast.to_ray_table(keep_float64=False), ref.to_ray_table(keep_float64=False)
    sf, sr = tf.sorted_float32(), tr.sorted_float32()
    for k in ("x", "y", "w", "shell_counts"):
        assert np.array_equal(sf[k], sr[k]), k
    # the split weights give the table of the per-ray weight array
    full = RayTable(*ref.ray_arrays(), ref.centre_arcsec, ref.radius_arcsec, st.tail_fraction, keep_float64=False)
    sa = full.sorted_float32()
    for k in ("x", "y", "w", "shell_counts"):
        assert np.array_equal(sf[k], sa[k]), k
    assert sf["shell"] == sa["shell"]


def test_shell_keys_equal_hypot_keys_at_shell_boundaries():
    """shell_keys (sqrt(dx^2 + dy^2), hypot where it could matter) gives the shell width and the keys that np.hypot
    gives, also for rays put exactly on shell boundaries and on the farthest ray."""
    from hilens_infer.raytrace.raytable import shell_keys

    rng = hrandom.rng(5)
    cx, cy = 0.3, -1.7
    x = cx + rng.normal(0, 3, 300_000)
    y = cy + rng.normal(0, 3, 300_000)
    d = np.hypot(x - cx, y - cy)
    shell = float(d.max()) / 65535.0
    # rays on (and one ulp about) shell edges k * shell, at random angles
    k = rng.integers(1, 65535, 20_000)
    r = k * shell
    r = np.concatenate([r, np.nextafter(r, 0), np.nextafter(r, np.inf)])
    phi = rng.uniform(0, 2 * np.pi, r.size)
    x = np.concatenate([x, cx + r * np.cos(phi), [cx]])
    y = np.concatenate([y, cy + r * np.sin(phi), [cy]])
    key, sh = shell_keys(x, y, cx, cy)
    d = np.hypot(x - cx, y - cy)
    ref_shell = float(d.max()) / 65535.0
    ref = np.empty(d.size, np.uint16)
    ref[:] = np.minimum(d / ref_shell, 65535)
    assert sh == ref_shell
    assert np.array_equal(key, ref)
