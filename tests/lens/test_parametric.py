"""Parametric lenses (hilens_infer.lens.parametric): specs, frames and angles, stacked dPIE, pytrees."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hilens_infer import random as hrandom
from hilens_infer.cosmology import default_cosmology
from hilens_infer.errors import InputError
from hilens_infer.lens import parametric as mod
from hilens_infer.lens import profiles as P
from hilens_infer.lens.base import LensModel
from hilens_infer.lens.parametric import (Component, ParametricLens, format_lens_spec, parametric_deflection,
                                          parse_lens_spec)
from hilens_infer.sky import SkyFrame

RA0, DEC0 = 39.97, -1.58
RNG = hrandom.rng(7)
GX = jnp.asarray(RNG.uniform(-80, 80, 500))
GY = jnp.asarray(RNG.uniform(-80, 80, 500))

MIXED = (f"sie:theta_e=20,q=0.7,pa=30,core=0.5,ra={RA0},dec={DEC0},z=0.308"
         f"+shear:gamma=0.05,pa=10"
         f"+nfw:kappa_s=0.2,r_s=40,ra={RA0 + 0.002},dec={DEC0 - 0.001}"
         f"+sis:theta_e=3,ra={RA0 - 0.003},dec={DEC0 + 0.004}"
         f"+point:theta_e=1.5,ra={RA0 + 0.004},dec={DEC0 + 0.004}"
         f"+sheet:kappa=0.02"
         f"+dpie:v_disp=400,e=0.3,pa=40,core=0.3,cut=60,ra={RA0 - 0.001},dec={DEC0 - 0.002}"
         f"+dpie:v_disp=250,e=0,core=0.2,cut=30,ra={RA0 + 0.001},dec={DEC0 + 0.001}")


def _random_dpies(n, rng, circular_every=0):
    comps = []
    for i in range(n):
        eps = 0.0 if circular_every and i % circular_every == 0 else rng.uniform(0.01, 0.6)
        a = rng.uniform(0.02, 1.0)
        comps.append(Component("dpie", {"b0_arcsec": rng.uniform(0.2, 8), "eps": eps, "phi_rad": rng.uniform(-3, 3),
                                        "a_arcsec": a, "s_arcsec": a + rng.uniform(3, 80)},
                               rng.uniform(-60, 60), rng.uniform(-60, 60)))
    return comps


# ----------------------------------------------------------------------------------------------
def test_spec_round_trip_and_components():
    lens = parse_lens_spec(MIXED)
    assert isinstance(lens, LensModel)
    assert lens.z_lens == pytest.approx(0.308)
    assert (lens.frame.ra0_deg, lens.frame.dec0_deg) == (RA0, DEC0)
    assert [c.profile for c in lens.components] == ["sie", "shear", "nfw", "sis", "point", "sheet", "dpie", "dpie"]
    assert lens.footprint() is None
    # components without ra/dec sit at the frame centre; the first one defines the centre
    assert lens.components[0].x0_arcsec == 0.0 and lens.components[1].x0_arcsec == 0.0
    again = parse_lens_spec(format_lens_spec(lens))
    for a, b in zip(lens.components, again.components):
        assert a.profile == b.profile
        for k in a.params:
            assert b.params[k] == pytest.approx(a.params[k], rel=1e-12, abs=1e-14)
        assert b.x0_arcsec == pytest.approx(a.x0_arcsec, abs=1e-8)
        assert b.y0_arcsec == pytest.approx(a.y0_arcsec, abs=1e-8)
    ax, ay = lens.deflection_arcsec(GX, GY)
    bx, by = again.deflection_arcsec(GX, GY)
    np.testing.assert_allclose(ax, bx, atol=1e-9)
    np.testing.assert_allclose(ay, by, atol=1e-9)
    # the dPIE units: b0 from v_disp, KK eps from the Lenstool ellipticity
    d = lens.components[6].params
    assert d["b0_arcsec"] == pytest.approx(P.dpie_b0_arcsec(400.0), rel=1e-15)
    assert d["eps"] == pytest.approx((1 - math.sqrt(1 - 0.09)) / 0.3, rel=1e-14)
    assert lens.describe()["profiles"] == {"sie": 1, "shear": 1, "nfw": 1, "sis": 1, "point": 1, "sheet": 1, "dpie": 2}


def test_total_deflection_is_the_sum_of_kernels():
    lens = parse_lens_spec(MIXED)
    ax, ay = lens.deflection_arcsec(GX, GY)
    sx = sum(c.deflection_arcsec(GX, GY)[0] for c in lens.components)
    sy = sum(c.deflection_arcsec(GX, GY)[1] for c in lens.components)
    np.testing.assert_allclose(ax, sx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ay, sy, rtol=0, atol=1e-12)
    # shapes: scalars and 2-D grids come back in the shape given
    x2 = GX[:400].reshape(20, 20)
    y2 = GY[:400].reshape(20, 20)
    gx, gy = lens.deflection_arcsec(x2, y2)
    assert gx.shape == (20, 20)
    np.testing.assert_allclose(gx.ravel(), ax[:400], atol=1e-13)
    s = lens.deflection_arcsec(1.0, 2.0)
    assert s[0].shape == ()


@pytest.mark.parametrize("chunk,block", [(997, 16), (4096, 7), (100000, 300)])
def test_stacked_chunked_dpie_equals_loop(chunk, block):
    comps = _random_dpies(40, hrandom.rng(3), circular_every=5)
    lens = ParametricLens("dpies", SkyFrame(RA0, DEC0), 0.3, comps, chunk_size=chunk, comp_block=block)
    x = jnp.asarray(RNG.uniform(-100, 100, 5000))
    y = jnp.asarray(RNG.uniform(-100, 100, 5000))
    ax, ay = lens.deflection_arcsec(x, y)
    lx = np.zeros(x.shape)
    ly = np.zeros(x.shape)
    for c in comps:
        p = c.params
        bx, by = P.dpie_deflection(x, y, c.x0_arcsec, c.y0_arcsec, p["b0_arcsec"], p["eps"], p["phi_rad"], p["a_arcsec"],
                                   p["s_arcsec"])
        lx += np.asarray(bx)
        ly += np.asarray(by)
    scale = float(np.max(np.hypot(lx, ly)))
    np.testing.assert_allclose(np.asarray(ax), lx, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(np.asarray(ay), ly, rtol=0, atol=1e-12 * scale)
    assert [g for g, _ in lens.structure.order].count("dpie_circ") == 8
    # components come back in the order given
    assert lens.components == tuple(comps)


def test_east_north_frame_two_sis():
    # Lens-equation convention beta = theta - eff * alpha (METHOD.md): alpha = grad psi points from the
    # mass to the ray, so a lens 20" East of the reference gives alpha_x = -theta_e (West) there, and
    # the ray traced back from the reference lands East of it (beta_x > 0), i.e. it is bent towards
    # the lens. (+x is East in the internal frame.)
    d = 20.0 / 3600.0
    ra_east = RA0 + d / math.cos(math.radians(DEC0))
    lens = parse_lens_spec(f"sis:theta_e=5,ra={RA0},dec={DEC0},z=0.3+sis:theta_e=3,ra={ra_east},dec={DEC0}")
    c2 = lens.components[1]
    assert c2.x0_arcsec == pytest.approx(20.0, rel=1e-6) and abs(c2.y0_arcsec) < 1e-3
    ax, ay = lens.deflection_arcsec(0.0, 0.0)
    assert float(ax) == pytest.approx(-3.0, rel=1e-6) and abs(float(ay)) < 1e-3
    bx, by = lens.source_positions(0.0, 0.0, 1.0)
    assert float(bx) > 0 and abs(float(by)) < 1e-3
    # a ray between the two: pulled East by the East lens and West by the (stronger) lens at the centre
    ax, _ = lens.deflection_arcsec(10.0, 0.0)
    assert float(ax) == pytest.approx(5.0 - 3.0, rel=1e-6)
    bx, _ = lens.source_positions(10.0, 0.0, 1.0)
    assert float(bx) < 10.0
    # a lens North of the reference: alpha_y = -3 there, the traced ray lands North (beta_y > 0)
    lens = parse_lens_spec(f"sis:theta_e=5,ra={RA0},dec={DEC0},z=0.3+sis:theta_e=3,ra={RA0},dec={DEC0 + d}")
    ax, ay = lens.deflection_arcsec(0.0, 0.0)
    assert float(ay) == pytest.approx(-3.0, rel=1e-6) and abs(float(ax)) < 1e-3
    assert float(lens.source_positions(0.0, 0.0, 1.0)[1]) > 0


@pytest.mark.parametrize("profile", ["sie", "dpie"])
def test_position_angle_convention(profile):
    # PA East of North: pa = 0 is elongated North-South, pa = 90 East-West, pa = 45 towards North-East
    r = 8.0
    dirs = {"N": (0.0, r), "E": (r, 0.0), "NE": (r / math.sqrt(2), r / math.sqrt(2)),
            "NW": (-r / math.sqrt(2), r / math.sqrt(2))}
    for pa, longest in ((0, "N"), (90, "E"), (45, "NE"), (-45, "NW"), (135, "NW")):
        if profile == "sie":
            spec = f"sie:theta_e=10,q=0.6,pa={pa},z=0.3"
        else:
            spec = f"dpie:v_disp=500,e=0.4,pa={pa},core=1,cut=100,z=0.3"
        lens = parse_lens_spec(spec)
        k = {n: float(lens.convergence(*xy)) for n, xy in dirs.items()}
        assert max(k, key=k.get) == longest, (pa, k)
        # autodiff convergence of the total deflection agrees with the closed form
        ka = P.convergence_from_deflection(lens.deflection_arcsec, jnp.asarray([v[0] for v in dirs.values()]),
                                           jnp.asarray([v[1] for v in dirs.values()]))
        np.testing.assert_allclose(np.asarray(ka), list(k.values()), rtol=1e-10)


def test_shear_position_angle_stretches_images_along_pa():
    # pa = 0: images stretched North-South -> Jacobian eigenvalue 1 - gamma along y (North)
    lens = parse_lens_spec("shear:gamma=0.1,pa=0,z=0.3")
    g1, g2 = lens.components[0].params["gamma1"], lens.components[0].params["gamma2"]
    assert g1 == pytest.approx(-0.1) and abs(g2) < 1e-15
    lens = parse_lens_spec("shear:gamma=0.1,pa=45,z=0.3")
    g1, g2 = lens.components[0].params["gamma1"], lens.components[0].params["gamma2"]
    assert abs(g1) < 1e-15 and g2 == pytest.approx(0.1)


def test_einstein_ring_sis():
    cosmo = default_cosmology()
    te, zl, zs = 10.0, 0.3, 1.5
    lens = parse_lens_spec(f"sis:theta_e={te}", z_lens=zl)
    eff = float(cosmo.lens_efficiency(zl, zs))
    th = jnp.linspace(0, 2 * np.pi, 13)
    bx, by = lens.source_positions(te * eff * jnp.cos(th), te * eff * jnp.sin(th), zs)
    assert float(jnp.max(jnp.hypot(bx, by))) < 1e-12
    # beta = theta - eff * alpha elsewhere
    bx, by = lens.source_positions(GX, GY, zs)
    ax, ay = lens.deflection_arcsec(GX, GY)
    np.testing.assert_allclose(bx, GX - eff * ax, atol=1e-13)
    with pytest.raises(InputError, match="larger than the lens redshift"):
        lens.source_positions(GX, GY, 0.2)


def test_with_params_reuses_compilation_and_vmaps():
    comps = _random_dpies(20, hrandom.rng(11), circular_every=4) + [
        Component("sie", {"theta_e": 5.0, "q": 0.8, "phi_rad": 0.3}, 2.0, 1.0),
        Component("shear", {"gamma1": 0.03, "gamma2": -0.02})]
    lens = ParametricLens("m", SkyFrame(RA0, DEC0), 0.35, comps)
    lens.deflection_arcsec(GX, GY)
    size0 = mod._deflection_jit._cache_size()
    params2 = jax.tree_util.tree_map(lambda a: a * 1.01, lens.params)
    lens2 = lens.with_params(params2)
    ax, ay = lens2.deflection_arcsec(GX, GY)
    assert mod._deflection_jit._cache_size() == size0
    # a new lens built from components of the same structure also reuses it, and agrees
    fresh = lens.replace_components(lens2.components)
    fx, fy = fresh.deflection_arcsec(GX, GY)
    assert mod._deflection_jit._cache_size() == size0
    np.testing.assert_allclose(ax, fx, atol=1e-12)
    # vmap over stacked realisations
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), lens.params, params2)
    vx, vy = jax.vmap(lambda p: parametric_deflection(p, GX, GY, structure=lens.structure))(stacked)
    np.testing.assert_allclose(vx[0], lens.deflection_arcsec(GX, GY)[0], atol=1e-12)
    np.testing.assert_allclose(vx[1], ax, atol=1e-12)
    # the lens is a pytree: it can be a jit argument
    f = jax.jit(lambda ln, x, y: ln.deflection_arcsec(x, y))
    jx, _ = f(lens2, GX, GY)
    np.testing.assert_allclose(jx, ax, atol=1e-12)
    with pytest.raises(InputError, match="parameter tree"):
        lens.with_params({"dpie": {}})


def test_autodiff_through_a_lens():
    lens = parse_lens_spec(MIXED)
    x = GX[:50]
    y = GY[:50]
    J = P.deflection_jacobian(lens.deflection_arcsec, x, y)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in J)
    np.testing.assert_allclose(J[1], J[2], atol=1e-10)
    # kappa from autodiff equals the closed-form sum (the point mass is 0 off-centre)
    np.testing.assert_allclose(0.5 * (J[0] + J[3]), lens.convergence(x, y), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("spec,match", [
    ("", "empty"),
    ("sis:theta_e=3", "no lens redshift"),
    ("foo:theta_e=3,z=0.3", "unknown profile 'foo'; known profiles: dpie, nfw, point, shear, sheet, sie, sis"),
    ("sis:theta=3,z=0.3", "component 1 \\(sis\\): unknown key 'theta' for profile 'sis'; expected one of"),
    ("sis:theta_e=abc,z=0.3", "component 1 \\(sis\\): theta_e must be a number .*got 'abc'"),
    ("sis:z=0.3", "missing required key 'theta_e'"),
    ("sis:theta_e=-3,z=0.3", "theta_e must lie in \\[0, inf\\] arcsec, got -3"),
    ("sie:theta_e=3,q=1.5,z=0.3", "component 1 \\(sie\\): q must lie in \\(0, 1\\]"),
    ("sie:theta_e=3,q=0,z=0.3", "q must lie in \\(0, 1\\]"),
    ("sis:theta_e=3,z=0.3+sie:theta_e=2,q=0.5,qq=1", "component 2 \\(sie\\): unknown key 'qq'"),
    ("dpie:v_disp=300,e=0.2,core=5,cut=2,z=0.3", "cut must be larger than core"),
    ("dpie:v_disp=300,e=1.2,core=1,cut=20,z=0.3", "e must lie in \\[0, 1\\)"),
    ("dpie:v_disp=300,core=1,z=0.3", "missing required key 'cut'"),
    ("nfw:kappa_s=0.1,r_s=0,z=0.3", "r_s must lie in \\(0, inf\\]"),
    ("sis:theta_e=3,ra=40,z=0.3", "give both ra and dec"),
    ("sis:theta_e=3,z=0.3+sis:theta_e=2,ra=40,dec=-1", "give ra and dec on the first component"),
    ("sis:theta_e=3,z=0.3+sis:theta_e=2,z=0.4", "z=0.4 disagrees"),
    ("sis:theta_e=3,theta_e=4,z=0.3", "given twice"),
    ("sis:theta_e 3,z=0.3", "expected key=value"),
    ("sis:theta_e=3,,z=0.3", "empty item"),
    ("sis:theta_e=3,z=0.3++sis:theta_e=1", "empty"),
    ("sis:theta_e=3,z=nan", "z must be finite"),
])
def test_bad_specs_raise_clear_errors(spec, match):
    with pytest.raises(InputError, match=match):
        parse_lens_spec(spec)


def test_spec_details():
    # z passed separately must agree; exponents and signed numbers are not component separators
    with pytest.raises(InputError, match="disagrees with z_lens"):
        parse_lens_spec("sis:theta_e=3,z=0.3", z_lens=0.4)
    lens = parse_lens_spec("sis:theta_e=3e+0,ra=10,dec=+2.5+shear:gamma=5e-2", z_lens=0.3)
    assert lens.components[0].params["theta_e"] == 3.0 and lens.frame.dec0_deg == 2.5
    assert len(lens.components) == 2
    # no ra/dec anywhere: frame at (0, 0); an explicit frame places components by ra/dec
    assert parse_lens_spec("sis:theta_e=3,z=0.3").frame == SkyFrame(0.0, 0.0)
    fr = SkyFrame(RA0, DEC0)
    lens = parse_lens_spec(f"sis:theta_e=3,ra={RA0},dec={DEC0 + 10 / 3600},z=0.3", frame=fr)
    assert lens.components[0].y0_arcsec == pytest.approx(10.0, rel=1e-6)
    # upper-case profile and key names are accepted
    assert parse_lens_spec("SIS:Theta_E=3,Z=0.3").components[0].params["theta_e"] == 3.0


def test_component_validation():
    with pytest.raises(InputError, match="unknown profile"):
        Component("blob", {})
    with pytest.raises(InputError, match="missing parameter"):
        Component("sie", {"theta_e": 1.0})
    with pytest.raises(InputError, match="unknown parameter 'b0'"):
        Component("sis", {"theta_e": 1.0, "b0": 2.0})
    with pytest.raises(InputError, match="s_arcsec \\(cut radius\\) must be larger"):
        Component("dpie", {"b0_arcsec": 1.0, "eps": 0.1, "phi_rad": 0.0, "a_arcsec": 2.0, "s_arcsec": 1.0})
    with pytest.raises(InputError, match="at least one component"):
        ParametricLens("x", SkyFrame(0, 0), 0.3, [])
    with pytest.raises(InputError, match="footprint"):
        ParametricLens("x", SkyFrame(0, 0), 0.3, [Component("sis", {"theta_e": 1.0})], footprint=(1, 0, 0, 1))
    c = Component("sie", {"theta_e": 1.0, "q": 0.5, "phi_rad": 0.1})
    assert c.params["s_arcsec"] == 0.0 and hash(c) == hash(Component("sie", dict(c.params)))
    lens = ParametricLens("x", SkyFrame(0, 0), 0.3, [c], footprint=(-10, 10, -5, 5))
    assert lens.footprint() == (-10.0, 10.0, -5.0, 5.0)


@pytest.mark.slow
def test_cluster_scale_dpie_stack_is_finite_and_bounded():
    # 260 dPIE on 2.25e6 points: runs in bounded memory (chunks x component blocks) and stays finite
    comps = _random_dpies(260, hrandom.rng(5), circular_every=13)
    lens = ParametricLens("cluster", SkyFrame(RA0, DEC0), 0.3, comps)
    g = jnp.linspace(-75, 75, 1500)
    x, y = jnp.meshgrid(g, g)
    ax, ay = lens.deflection_arcsec(x, y)
    assert ax.shape == (1500, 1500)
    assert bool(jnp.all(jnp.isfinite(ax)) & jnp.all(jnp.isfinite(ay)))
    # spot-check a few points against the plain loop
    idx = hrandom.rng(0).integers(0, 1500, size=(20, 2))
    px = x[idx[:, 0], idx[:, 1]]
    py = y[idx[:, 0], idx[:, 1]]
    lx = sum(np.asarray(c.deflection_arcsec(px, py)[0]) for c in comps)
    np.testing.assert_allclose(np.asarray(ax[idx[:, 0], idx[:, 1]]), lx, atol=1e-10)
