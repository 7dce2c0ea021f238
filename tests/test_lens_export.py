"""``hilens lens export`` (HFF-format maps of any model) and ``hilens lens plot`` (critical curves + images).

Round trip: a model is exported, read back with ``read_hff_maps`` and compared at random off-grid
points with the model itself. The allowed error is the bilinear interpolation bound of the map,
computed from the map's own second differences (docstring of ``lens/deflection_map.py``): on a
cell, |f - I f| <= (h_x^2/8) max|f_xx| + (h_y^2/8) max|f_yy|, with h^2 f'' estimated by the
second differences Delta^2 f of the map over the 4 x 4 pixels around the cell, so
bound = (max|Delta^2_x f| + max|Delta^2_y f|) / 8. Where the field has structure below the pixel
scale (the cores of cluster galaxies, r_core << 0.5": points within 2 pixels of a potential
centre) f'' is not resolved and that bound does not apply; there the deflection is nearly a
jump or a kink, for which (max|Delta^2_x f| + max|Delta^2_y f|) / 2 is the 1-D bound (exact for
f = s|x| or a step between two pixel centres); 1.5 times it is required there (2-D cusps exceed
the 1-D value slightly: measured up to 1.07 for Abell 370).
"""
from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

import jax.numpy as jnp

from hilens_infer.lens.deflection_map import export_lens_maps
from hilens_infer.plots.lens import default_region, lens_figure, select_systems
from hilens_infer.cli.lens import main as lens_main
from hilens_infer.errors import InputError
from hilens_infer.lens.deflection_map import read_hff_maps
from hilens_infer.lens.lenstool import load_lens_model, read_image_catalogue
from hilens_infer.lens.parametric import parse_lens_spec

SPEC = ("sie:theta_e=18,q=0.7,pa=30,core=2,ra=39.97134,dec=-1.58226,z=0.375"
        "+dpie:v_disp=600,e=0.3,pa=-40,core=3,cut=150,ra=39.9725,dec=-1.5805"
        "+shear:gamma=0.04,pa=70")


def _second_difference_bounds(lens_map, x, y):
    """(smooth bound, kink bound) per component at points (x, y): see the module docstring."""
    px, py = (np.asarray(v) for v in lens_map.pixel_coordinates(jnp.asarray(x), jnp.asarray(y)))
    i0 = np.floor(px).astype(int)
    j0 = np.floor(py).astype(int)
    out = []
    for a in (np.asarray(lens_map.alpha_east)[1:-1, 1:-1], np.asarray(lens_map.alpha_north)[1:-1, 1:-1]):
        d2x = np.zeros_like(a)
        d2y = np.zeros_like(a)
        d2x[:, 1:-1] = np.abs(a[:, 2:] - 2 * a[:, 1:-1] + a[:, :-2])
        d2y[1:-1, :] = np.abs(a[2:, :] - 2 * a[1:-1, :] + a[:-2, :])
        s = np.array([d2x[j - 1:j + 3, i - 1:i + 3].max() + d2y[j - 1:j + 3, i - 1:i + 3].max()
                      for i, j in zip(i0, j0)])
        out.append(s)
    s = np.stack(out)              # (2, n): max|D2x| + max|D2y| per component
    return s / 8.0, s / 2.0


def _random_interior(lens_map, n, seed=0):
    """Random points at least 2 pixels inside the map (the 4 x 4 windows stay inside)."""
    fx0, fx1, fy0, fy1 = lens_map.footprint()
    rng = np.random.default_rng(seed)
    m = 2.5 * lens_map.pixel_scale_arcsec[0]
    return rng.uniform(fx0 + m, fx1 - m, n), rng.uniform(fy0 + m, fy1 - m, n)


def _read_back(res, model):
    f = res["files"]
    return read_hff_maps(f["x-arcsec-deflect"], f["y-arcsec-deflect"], z_lens=model.z_lens, frame=model.frame)


def _pixel_centres(lens_map, k=7):
    ny, nx = lens_map.shape
    ii = np.linspace(0, nx - 1, k).round()
    jj = np.linspace(0, ny - 1, k).round()
    I, J = np.meshgrid(ii, jj)
    ra, dec = lens_map.meta.wcs.all_pix2world(I.ravel(), J.ravel(), 0)
    return lens_map.frame.to_offsets(ra, dec)


def _potential_distance(model, x, y):
    """Distance (arcsec) of each point to the nearest potential centre of a Lenstool model."""
    xl = jnp.asarray([p.x_arcsec for p in model.potentials])
    yl = jnp.asarray([p.y_arcsec for p in model.potentials])
    xi, yi = (np.asarray(v) for v in model.from_lenstool(xl, yl))
    return np.min(np.hypot(x[:, None] - xi[None], y[:, None] - yi[None]), axis=1)


# ---------------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------------
def test_analytic_lens_round_trip_within_bilinear_bound(tmp_path):
    lens = parse_lens_spec(SPEC)
    res = export_lens_maps(lens, tmp_path, 0.5, (60.0, 50.0), z_magnif=[2.0], prefix="ana", dtype="float64")
    assert (res["nx"], res["ny"]) == (120, 100) and not res["multiplane"]
    lm = _read_back(res, lens)
    # exact at pixel centres (orientation, WCS and sign conventions)
    xc, yc = _pixel_centres(lm)
    a_map = np.asarray(lm.deflection_arcsec(xc, yc))
    a_mod = np.asarray(lens.deflection_arcsec(jnp.asarray(xc), jnp.asarray(yc)))
    assert np.max(np.abs(a_map - a_mod)) < 1e-9
    # off-grid: within the smooth bilinear bound everywhere (all cores are resolved at 0.5")
    x, y = _random_interior(lm, 3000)
    err = np.abs(np.asarray(lm.deflection_arcsec(x, y)) - np.asarray(lens.deflection_arcsec(jnp.asarray(x),
                                                                                             jnp.asarray(y))))
    smooth, _ = _second_difference_bounds(lm, x, y)
    assert np.all(err <= smooth + 1e-12), np.max(err / smooth)
    assert np.max(err) > 1e-4            # the test is not vacuous: interpolation errors are there
    # files and headers
    h = fits.getheader(res["files"]["x-arcsec-deflect"])
    assert h["DLSDS"] == 1.0 and h["BUNIT"] == "arcsec" and h["CDELT1"] < 0 and "MULTIPL" not in h
    hm = fits.getheader(res["files"]["z02-magnif"])
    assert hm["ZSOURCE"] == 2.0 and 0 < hm["LENSEFF"] < 1
    assert set(res["files"]) == {"x-arcsec-deflect", "y-arcsec-deflect", "kappa", "gamma", "gamma1", "gamma2",
                                 "z02-magnif"}


def test_cli_export_analytic_spec_float32_and_centre(tmp_path):
    out = tmp_path / "maps"
    rc = lens_main(["export", SPEC, "--pixel", "1.0", "--size", "40", "--out", str(out), "--z-magnif", "1,9",
                    "--centre", "39.9720,-1.5815", "--cluster", "testcl", "--team", "hilens", "--version", "v1"])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert "hlsp_frontier_model_testcl_hilens_v1_x-arcsec-deflect.fits" in names
    assert "hlsp_frontier_model_testcl_hilens_v1_z09-magnif.fits" in names
    px = out / "hlsp_frontier_model_testcl_hilens_v1_x-arcsec-deflect.fits"
    with fits.open(px) as h:
        assert h[0].data.dtype.kind == "f" and h[0].data.dtype.itemsize == 4 and h[0].data.shape == (40, 40)
        assert abs(h[0].header["CRVAL1"] - 39.9720) < 1e-12
    lens = parse_lens_spec(SPEC)
    lm = read_hff_maps(px, str(px).replace("x-arcsec", "y-arcsec"), z_lens=0.375, frame=lens.frame)
    x, y = _random_interior(lm, 500, seed=3)
    a_mod = np.asarray(lens.deflection_arcsec(jnp.asarray(x), jnp.asarray(y)))
    err = np.abs(np.asarray(lm.deflection_arcsec(x, y)) - a_mod)
    smooth, _ = _second_difference_bounds(lm, x, y)
    # float32 storage adds ~6e-8 relative; the vector rotation between the two tangent points is ~1e-8
    assert np.all(err <= smooth + 1e-7 * np.abs(a_mod).max() + 1e-6)
    with pytest.raises(SystemExit):        # argparse: a required option missing
        lens_main(["export", SPEC, "--pixel", "1.0", "--out", str(out)])


@pytest.fixture(scope="module")
def a2744(shared_data):
    return load_lens_model(str(shared_data / "hff_lenstool/abell2744/cats/best.par"))


@pytest.fixture(scope="module")
def a370(shared_data):
    return load_lens_model(str(shared_data / "hff_lenstool/abell370/cats_v4/best.par"))


def test_a2744_best_par_round_trip(a2744, tmp_path):
    res = export_lens_maps(a2744, tmp_path, 0.5, 60.0, z_magnif=[], prefix="a2744", dtype="float64")
    lm = _read_back(res, a2744)
    xc, yc = _pixel_centres(lm)
    a_map = np.asarray(lm.deflection_arcsec(xc, yc))
    a_mod = np.asarray(a2744.deflection_arcsec(jnp.asarray(xc), jnp.asarray(yc)))
    assert np.max(np.abs(a_map - a_mod)) < 1e-9
    x, y = _random_interior(lm, 3000, seed=1)
    err = np.abs(np.asarray(lm.deflection_arcsec(x, y)) - np.asarray(a2744.deflection_arcsec(jnp.asarray(x),
                                                                                             jnp.asarray(y))))
    smooth, kink = _second_difference_bounds(lm, x, y)
    # farther than two pixels from every potential centre the cores are resolved: smooth bound
    far = _potential_distance(a2744, x, y) > 1.0
    assert far.mean() > 0.9
    assert np.all(err[:, far] <= smooth[:, far] + 1e-12), np.max(err[:, far] / smooth[:, far])
    assert np.all(err <= 1.5 * kink + 1e-12)


def test_a370_needs_z_source_and_reproduces_two_plane_sources(a370, tmp_path):
    with pytest.raises(InputError, match=r"2 lens planes.*no single D_LS/D_S = 1 deflection map.*--z-source"):
        export_lens_maps(a370, tmp_path, 0.5, 60.0, prefix="a370")
    zs = 2.0
    res = export_lens_maps(a370, tmp_path, 0.5, 60.0, z_source=zs, z_magnif=[], prefix="a370", dtype="float64")
    assert res["multiplane"] and res["z_source"] == zs
    h = fits.getheader(res["files"]["x-arcsec-deflect"])
    assert h["MULTIPL"] is True and h["ZSEFF"] == zs and h["ZMAIN"] == a370.z_lens and h["DLSDS"] == 1.0
    cosmo = a370.cosmology
    assert abs(h["EFFMAIN"] - float(cosmo.lens_efficiency(a370.z_lens, zs))) < 1e-12
    assert "Effective deflection" in str(h["COMMENT"])
    lm = _read_back(res, a370)
    eff = h["EFFMAIN"]
    # source positions at pixel centres: exact two-plane positions
    xc, yc = _pixel_centres(lm)
    b_map = np.asarray(lm.source_positions(xc, yc, zs, cosmo))
    b_mod = np.asarray(a370.source_positions(jnp.asarray(xc), jnp.asarray(yc), zs, cosmo))
    assert np.max(np.abs(b_map - b_mod)) < 1e-9
    # off-grid: within eff x the interpolation bound of the map
    x, y = _random_interior(lm, 2000, seed=2)
    b_map = np.asarray(lm.source_positions(x, y, zs, cosmo))
    b_mod = np.asarray(a370.source_positions(jnp.asarray(x), jnp.asarray(y), zs, cosmo))
    err = np.abs(b_map - b_mod)
    smooth, kink = _second_difference_bounds(lm, x, y)
    far = _potential_distance(a370, x, y) > 1.0
    assert far.mean() > 0.9
    assert np.all(err[:, far] <= eff * smooth[:, far] + 1e-12), np.max(err[:, far] / (eff * smooth[:, far]))
    assert np.all(err <= 1.5 * eff * kink + 1e-12)


@pytest.mark.slow
def test_a370_magnification_maps_are_multi_plane(a370, tmp_path):
    zs = 2.0
    cosmo = a370.cosmology
    res = export_lens_maps(a370, tmp_path, 0.5, 60.0, z_source=zs, z_magnif=[zs, 4.0], prefix="a370", dtype="float64")
    assert {"z02-magnif", "z04-magnif"} <= set(res["files"])
    assert fits.getheader(res["files"]["z04-magnif"])["ZSEFF"] == 4.0      # its own effective deflection
    lm = _read_back(res, a370)
    # the magnification map at z_s is the multi-plane one (full Jacobian determinant)
    hm = fits.getheader(res["files"]["z02-magnif"])
    assert hm["MAGNIF"] == "determinant" and hm["ZSEFF"] == zs
    from hilens_infer.raytrace import point_magnification

    mu_map = fits.getdata(res["files"]["z02-magnif"])
    ny, nx = mu_map.shape
    jj, ii = np.meshgrid(np.arange(10, ny - 10, 4), np.arange(10, nx - 10, 4), indexing="ij")
    ra, dec = lm.meta.wcs.all_pix2world(ii.ravel(), jj.ravel(), 0)
    px, py = a370.frame.to_offsets(ra, dec)
    mu = point_magnification(a370, px, py, zs, cosmo)
    # away from critical curves and galaxy cores the finite-difference Jacobian is accurate
    ok = (np.abs(mu) < 10) & (_potential_distance(a370, px, py) > 2.0)
    assert ok.sum() > 50
    rel = np.abs(mu_map[jj.ravel(), ii.ravel()][ok] / mu[ok] - 1)
    assert np.median(rel) < 0.005 and np.percentile(rel, 90) < 0.02


# ---------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------
def test_default_region_from_champ(a370):
    # champ of Abell 370: xmin -65 xmax 60 ymin -50 ymax 80 in Lenstool coordinates (+x West)
    assert default_region(a370) == (-60.0, 65.0, -50.0, 80.0)
    assert default_region(parse_lens_spec(SPEC)) == (-80.0, 80.0, -80.0, 80.0)


def test_plot_analytic_lens_marks_catalogue_images(tmp_path):
    """Quick figure check: a catalogue made of the lens's own images of one source."""
    from hilens_infer.raytrace import find_images

    lens = parse_lens_spec("sie:theta_e=12,q=0.75,pa=40,core=0.5,ra=39.97134,dec=-1.58226,z=0.375")
    imgs = find_images(lens, 0.8, -0.5, 1.5, region=(-25, 25, -25, 25), pixel_arcsec=0.5)
    assert len(imgs) >= 3
    ra, dec = lens.frame.to_radec(imgs[:, 0], imgs[:, 1])
    cat = tmp_path / "mul.cat"
    cat.write_text("".join(f"7.{k + 1} {r:.12f} {d:.12f} 0.3 0.2 0 1.5 25\n" for k, (r, d) in enumerate(zip(ra, dec)))
                   + "9.1 39.97 -1.58 0.3 0.2 0 3.0 25\n9.2 39.971 -1.581 0.3 0.2 0 3.0 25\n")
    fig, info = lens_figure(lens, 1.5, catalogue=cat, region=(-25.0, 25.0, -25.0, 25.0), pixel_arcsec=0.5)
    assert [s["id"] for s in info["systems"]] == ["7"]              # system 9 (z = 3) is not at z ~ 1.5
    s7 = info["systems"][0]
    assert np.max(np.abs(s7["observed"] - imgs)) < 1e-6             # RA/Dec round trip to the frame
    d = np.min(np.hypot(s7["predicted"][:, None, 0] - imgs[None, :, 0],
                        s7["predicted"][:, None, 1] - imgs[None, :, 1]), axis=0)
    assert np.all(d < 1e-4)                                         # the model predicts its own images
    assert len(info["critical_curves"]) >= 1
    out = tmp_path / "f.png"
    fig.savefig(out, dpi=50)
    assert out.read_bytes()[:4] == b"\x89PNG"
    chosen, skipped = select_systems(lens, cat, 1.5, all_systems=True)
    assert [c[0] for c in chosen] == ["7", "9"] and [c[1] for c in chosen] == [1.5, 3.0] and not skipped
    assert [c[0] for c in select_systems(lens, cat, 3.04)[0]] == ["9"]
    assert select_systems(lens, cat, 3.06)[0] == []
    with pytest.raises(InputError, match="larger than the lens redshift"):
        lens_figure(lens, 0.2)


@pytest.mark.slow
def test_a370_plot_great_arc_on_the_critical_curve(a370, shared_data, tmp_path):
    cat = read_image_catalogue(shared_data / "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat")
    out = tmp_path / "a370.png"
    fig, info = lens_figure(a370, 0.725, catalogue=cat, region=(-22.0, 22.0, -24.0, 4.0), pixel_arcsec=0.5)
    fig.savefig(out, dpi=60)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    systems = {s["id"]: s for s in info["systems"]}
    assert "2" in systems and all(abs(s["z"] - 0.725) < 0.05 for s in systems.values())
    arc = systems["2"]
    crit = np.concatenate(info["critical_curves"])
    d = np.min(np.hypot(arc["observed"][:, None, 0] - crit[None, :, 0],
                        arc["observed"][:, None, 1] - crit[None, :, 1]), axis=1)
    # 2.2-2.5 (the merging pairs of the arc) lie within 1.3" of the curve; 2.1, the East end of the
    # arc (mu ~ 8), at 3.9"
    assert np.sum(d < 2.0) >= 4 and np.all(d < 4.5) and np.median(d) < 1.0, d
    # they straddle it: both image parities among the Great Arc images
    assert np.any(arc["magnification"] > 0) and np.any(arc["magnification"] < 0)
    # predicted images of the barycentre sit near the observed ones
    pred = arc["predicted"]
    assert len(pred) >= 3
    dp = np.min(np.hypot(arc["observed"][:, None, 0] - pred[None, :, 0],
                         arc["observed"][:, None, 1] - pred[None, :, 1]), axis=1)
    assert np.median(dp) < 2.0


@pytest.mark.slow
def test_cli_plot_default_region(shared_data, tmp_path, capsys):
    d = shared_data / "hff_lenstool/abell370/cats_v4"
    out = tmp_path / "fig.png"
    rc = lens_main(["plot", str(d / "best.par"), "--z", "0.725", "--out", str(out), "--catalogue",
                    str(d / "mul_a370_specMosaic.cat"), "--pixel", "1.0"])
    assert rc == 0 and out.stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "region x [-60, 65], y [-50, 80]" in text and "system      2" in text
