"""Lenstool models (hilens_infer.lens.lenstool) and the multi-plane lens equation (lens.multiplane).

The proof that the conventions are Lenstool's: for Abell 370 (CATS v4, a two-plane model) the
per-system source-plane rms matches chires.dat's rmss within 5 % for every system and the image-plane
rms its rmsi within 10 % (measured: 1.8 % and 1.5 % worst); the image-plane chi2 of all four
shared models reproduces the '#Chi2pos' of their best.par within 1 % (Abell 2744 and Abell S1063,
which have no chires.dat, included); MCMC realisations reproduce bayes.dat's Chi2 column.
"""
import io
import json
import math
import tempfile
from contextlib import redirect_stdout
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilens_infer import random as hrandom
from hilens_infer.constants import ARCSEC_PER_RAD, C_KMS
from hilens_infer.cosmology import Cosmology
from hilens_infer.errors import FileFormatError, InputError
from hilens_infer.lens import lenstool as L
from hilens_infer.lens.lenstool.frame import internal_to_lt, lt_to_internal
from hilens_infer.lens.lenstool.model import model_from_par
from hilens_infer.lens.base import LensModel, ray_shoot_single_plane
from hilens_infer.lens.multiplane import MultiPlaneLens, plane_distance_ratios, trace_planes
from hilens_infer.sky import SkyFrame

A370 = "hff_lenstool/abell370/cats_v4"
A2744 = "hff_lenstool/abell2744/cats"
S1063G = "hff_lenstool/abells1063/cats_gold"
S1063S = "hff_lenstool/abells1063/cats_silver"
CATALOGUES = {A370: "mul_a370_specMosaic.cat", A2744: "img_mul_constraints.cat", S1063G: "mul_gold.cat",
              S1063S: "mul_silver.cat"}

MINI_PAR = """# a small model
runmode
\treference     3 39.971340 -1.582260
\tend
potentiel O1
\tprofil       81
\tx_centre     2.0
\ty_centre     -3.0
\tellipticite  0.4
\tangle_pos    30.0
\tcore_radius_kpc  20.0
\tcut_radius_kpc   800.0
\tv_disp       900.0
\tz_lens       0.375
\tend
potentiel G1
\tprofil       81
\tx_centre     -20.0
\ty_centre     10.0
\tellipticite  0.0
\tangle_pos    0.0
\tcore_radius  0.05
\tcut_radius   5.0
\tv_disp       150.0
\tz_lens       0.375
\tend
cosmologie
\tH0        70.0
\tomegaM    0.3
\tomegaX    0.7
\tomegaK    0.
\tend
fini
"""


def _par(text, name="mini.par"):
    return model_from_par(L.read_par(name, text=text))


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# =============================================================================================
# an independent port of Lenstool's C (e_grad.c, ci05, set_lens.c), NumPy, for the kernel check
# =============================================================================================
def _c_ci05(x, y, eps, rc):
    sqe = np.sqrt(eps)
    cx1 = (1 - eps) / (1 + eps)
    rem2 = x * x / (1 + eps) ** 2 + y * y / (1 - eps) ** 2
    znum = cx1 * x + 1j * (2 * sqe * np.sqrt(rc * rc + rem2) - y / cx1)
    zden = x + 1j * (2 * rc * sqe - y)
    z = (-0.5j * (1 - eps * eps) / sqe) * np.log(znum / zden)
    return z.real, z.imag


def _c_grad(pot, x, y):
    """e_grad_pot of one potential, Lenstool coordinates (the C code transcribed)."""
    th = math.radians(pot.theta_deg)
    P = (x - pot.x_arcsec, y - pot.y_arcsec)
    Qx = P[0] * math.cos(th) + P[1] * math.sin(th)
    Qy = P[1] * math.cos(th) - P[0] * math.sin(th)
    if pot.profil == 14:
        gx, gy = pot.emass * Qx, -pot.emass * Qy
    else:
        e = pot.emass
        epot = (1 - math.sqrt(1 - e * e)) / e if e > 0 else 0.0
        b0 = 6 * math.pi * (pot.v_disp_kms / C_KMS) ** 2 * ARCSEC_PER_RAD
        rc, rcut = pot.rc_arcsec, pot.rcut_arcsec
        if epot > 2e-4:
            t05 = b0 * rcut / (rcut - rc)
            a1 = _c_ci05(Qx, Qy, epot, rc)
            a2 = _c_ci05(Qx, Qy, epot, rcut)
            gx, gy = t05 * (a1[0] - a2[0]), t05 * (a1[1] - a2[1])
        else:
            u = Qx * Qx + Qy * Qy
            t = (np.sqrt(u + rc * rc) - rc - np.sqrt(u + rcut * rcut) + rcut) * b0 * rcut / (rcut - rc) / u
            gx, gy = t * Qx, t * Qy
    # rotation(g, -theta)
    return gx * math.cos(th) - gy * math.sin(th), gx * math.sin(th) + gy * math.cos(th)


# =============================================================================================
# the .par reader
# =============================================================================================
def test_read_par_blocks_comments_and_values():
    par = L.read_par("mini.par", text=MINI_PAR)
    assert [b.keyword for b in par.blocks] == ["runmode", "potentiel", "potentiel", "cosmologie"]
    assert par.header == ["# a small model"]
    assert par.blocks[1].label == "O1" and par.blocks[1].find("v_disp").values == ("900.0",)
    m = _par(MINI_PAR)
    assert isinstance(m, LensModel)
    assert m.frame == SkyFrame(39.97134, -1.58226)
    assert len(m.potentials) == 2 and m.z_lens == 0.375 and m.z_planes == [0.375]


def test_kpc_twins_win_and_use_the_model_cosmology():
    m = _par(MINI_PAR)
    kpc = float(Cosmology.from_params(70.0, 0.3, 0.7).kpc_per_arcsec(0.375))
    o1 = m.potentials[0]
    assert o1.rc_arcsec == pytest.approx(20.0 / kpc, rel=1e-12)
    assert o1.rcut_arcsec == pytest.approx(800.0 / kpc, rel=1e-12)
    # both given: the kpc value wins (set_lens.c)
    m2 = _par(MINI_PAR.replace("\tcore_radius_kpc  20.0\n", "\tcore_radius 99.0\n\tcore_radius_kpc  20.0\n"))
    assert m2.potentials[0].rc_arcsec == pytest.approx(20.0 / kpc, rel=1e-12)
    # another cosmology changes the arcsec radius (each potential's own z_lens)
    m3 = _par(MINI_PAR.replace("H0        70.0", "H0        50.0"))
    assert m3.potentials[0].rc_arcsec == pytest.approx(20.0 / kpc * 50.0 / 70.0, rel=1e-9)


def test_default_and_flat_cosmology():
    no_block = MINI_PAR.split("cosmologie")[0] + "fini\n"
    m = _par(no_block)
    d = m.cosmology.describe()
    assert (d["H0"], d["Om0"], d["Ode0"]) == (50.0, 1.0, 0.0)        # Lenstool's set_default.c
    m = _par(MINI_PAR.replace("omegaX    0.7", "omegaX    0.2"))      # omegaK 0: flat, OX = 1 - OM
    assert m.cosmology.describe()["Ode0"] == pytest.approx(0.7)
    old = MINI_PAR.replace("omegaM", "omega").replace("omegaX", "lambda").replace("\tomegaK    0.\n", "")
    assert _par(old).cosmology.describe()["Ode0"] == pytest.approx(0.7)


def test_stray_end_is_only_a_warning_and_other_blocks_are_kept():
    text = MINI_PAR.replace("cosmologie", "champ\n\txmin -60\n\tmystery 3 4\n\tend\n\tend\ncosmologie")
    m = _par(text)
    assert any("stray 'end'" in w for w in m.metadata["warnings"])
    assert m.metadata["other_blocks"]["champ"][0]["mystery"] == "3 4"


@pytest.mark.parametrize("text, line, words", [
    (MINI_PAR.replace("\tv_disp       900.0\n\tz_lens       0.375\n\tend\n", "\tv_disp       900.0\n\tz_lens       0.375\n", 1),
     15, ["missing 'end'", "potentiel O1", "line 5"]),
    (MINI_PAR.split("potentiel G1")[0] + "potentiel G1\n\tprofil 81\n\tv_disp 100\n",
     16, ["ends inside block", "potentiel G1", "truncated"]),
    (MINI_PAR.replace("v_disp       900.0", "v_disp       9OO.0"), 13, ["v_disp", "expects a number", "9OO.0"]),
    (MINI_PAR.replace("\tz_lens       0.375\n", "\tz_lens       0.375\n\tbanana 3\n", 1),
     15, ["unknown key 'banana'", "potentiel O1", "expected one of", "v_disp"]),
    (MINI_PAR.replace("profil       81", "profil       12", 1), 6, ["profil 12", "NFW", "not supported", "81"]),
    (MINI_PAR.replace("runmode", "rnmode"), 2, ["unexpected 'rnmode'", "section keyword"]),
    (MINI_PAR.replace("\treference     3 39.971340 -1.582260\n", ""), None, ["reference"]),
    (MINI_PAR.replace("ellipticite  0.4", "ellipticite  1.2"), 9, ["ellipticite", "0 <= e < 1"]),
    (MINI_PAR.replace("cut_radius   5.0", "cut_radius   0.01"), 23, ["core radius < cut radius"]),
    (MINI_PAR.replace("\tz_lens       0.375\n", "\tz_lens       0\n", 1), 14, ["z_lens"]),
    (MINI_PAR.replace("reference     3", "reference     2"), 3, ["reference mode 2"]),
])
def test_bad_par_files_name_file_line_and_expectation(text, line, words):
    with pytest.raises(FileFormatError) as ei:
        _par(text, name="bad.par")
    msg = str(ei.value)
    assert ei.value.path == "bad.par" and ei.value.line == line, msg
    for w in words:
        assert w in msg, (w, msg)


def test_external_shear_profile_and_kappa():
    text = MINI_PAR.replace("fini", "") + "potentiel S\n\tprofil 14\n\tgamma 0.1\n\tangle_pos 50.0\n\tkappa 0.0\n" \
                                         "\tz_lens 0.375\n\tend\nfini\n"
    m = _par(text)
    sh = m.potentials[-1]
    assert sh.profil == 14 and sh.emass == 0.1 and sh.theta_deg == 50.0
    x = np.array([3.0, -7.0, 12.0])
    y = np.array([5.0, 1.0, -9.0])
    ax, ay = m.planes[0].deflection_lt(x, y)
    rx = sum(_c_grad(p, x, y)[0] for p in m.potentials)
    ry = sum(_c_grad(p, x, y)[1] for p in m.potentials)
    np.testing.assert_allclose(ax, rx, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ay, ry, rtol=0, atol=1e-10)
    with pytest.raises(FileFormatError, match="kappa"):
        _par(text.replace("kappa 0.0", "kappa 0.05"))
    with pytest.raises(FileFormatError, match="not used by profil 14"):
        _par(text.replace("kappa 0.0", "v_disp 300"))


def test_x_centre_wcs_uses_the_linear_lenstool_offset():
    text = MINI_PAR.replace("\tx_centre     2.0\n\ty_centre     -3.0\n",
                            "\tx_centre_wcs 39.970\n\ty_centre_wcs -1.580\n")
    p = _par(text).potentials[0]
    assert p.x_arcsec == pytest.approx(-(39.970 - 39.971340) * 3600 * math.cos(math.radians(-1.58226)), abs=1e-9)
    assert p.y_arcsec == pytest.approx((-1.580 + 1.582260) * 3600, abs=1e-9)


def test_kernel_matches_a_port_of_lenstools_c():
    """Random dPIEs (elliptical, near-threshold and circular) + shear vs the C code transcribed."""
    rng = hrandom.rng(7)
    pots = []
    for i in range(40):
        e = [0.0, 1e-4, 4.5e-4, rng.uniform(0.01, 0.9)][i % 4]     # eps ~ e/2: circular, circular, elliptical
        rc = rng.uniform(0.01, 5.0)
        pots.append(L.LenstoolPotential(name=str(i), profil=81, z_lens=0.3, x_arcsec=rng.uniform(-40, 40),
                                        y_arcsec=rng.uniform(-40, 40), emass=e, theta_deg=rng.uniform(-180, 180),
                                        rc_arcsec=rc, rcut_arcsec=rc + rng.uniform(1, 300),
                                        v_disp_kms=rng.uniform(50, 1200)))
    pots.append(L.LenstoolPotential(name="s", profil=14, z_lens=0.3, emass=0.08, theta_deg=-33.0))
    plane = L.LenstoolPlane(pots, SkyFrame(10.0, -30.0))
    assert (plane.n_elliptical, plane.n_circular, plane.n_shear) == (20, 20, 1)
    x = rng.uniform(-60, 60, 300)
    y = rng.uniform(-60, 60, 300)
    ax, ay = plane.deflection_lt(x, y)
    rx = sum(_c_grad(p, x, y)[0] for p in pots)
    ry = sum(_c_grad(p, x, y)[1] for p in pots)
    np.testing.assert_allclose(np.asarray(ax), rx, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(np.asarray(ay), ry, rtol=1e-10, atol=1e-9)


# =============================================================================================
# frames
# =============================================================================================
@pytest.mark.parametrize("ref", [(39.97134, -1.58226), (342.18322, -44.530889), (3.586259, -30.400174)])
def test_frame_conversions_are_exact_and_lenstool_is_linear(ref):
    rng = hrandom.rng(3)
    xl = rng.uniform(-150, 150, 200)
    yl = rng.uniform(-150, 150, 200)
    xi, yi = lt_to_internal(xl, yl, *ref)
    xb, yb = internal_to_lt(xi, yi, *ref)
    np.testing.assert_allclose(xb, xl, atol=1e-9)
    np.testing.assert_allclose(yb, yl, atol=1e-9)
    # through RA/Dec: the internal frame is the TAN SkyFrame, Lenstool's the linear offset
    ra, dec = L.lenstool_to_radec(xl, yl, *ref)
    xs, ys = SkyFrame(*ref).to_offsets(ra, dec)
    np.testing.assert_allclose(np.asarray(xi), xs, atol=1e-8)
    np.testing.assert_allclose(np.asarray(yi), ys, atol=1e-8)
    xr, yr = L.radec_to_lenstool(ra, dec, *ref)
    np.testing.assert_allclose(xr, xl, atol=1e-8)
    # +x West: a smaller RA is a positive x
    assert L.radec_to_lenstool(ref[0] - 0.001, ref[1], *ref)[0] > 0


def test_deflection_arcsec_agrees_with_source_positions_and_jit():
    m = _par(MINI_PAR)
    rng = hrandom.rng(5)
    x = jnp.asarray(rng.uniform(-60, 60, 100))
    y = jnp.asarray(rng.uniform(-60, 60, 100))
    eff = float(m.cosmology.lens_efficiency(m.z_lens, 2.0))
    bx, by = m.source_positions(x, y, 2.0)
    ax, ay = m.deflection_arcsec(x, y)
    # second order in alpha / 206265: a few milliarcsec at most
    assert float(jnp.max(jnp.hypot(bx - (x - eff * ax), by - (y - eff * ay)))) < 5e-3
    # the single-plane helper of base.py gives the same to that order
    sx, sy = ray_shoot_single_plane(m, x, y, 2.0, m.cosmology)
    assert float(jnp.max(jnp.hypot(sx - bx, sy - by))) < 5e-3
    # East component is minus Lenstool's (West) one at the reference point
    axl, ayl = m.planes[0].deflection_lt(0.0, 0.0)
    ax0, ay0 = m.deflection_arcsec(0.0, 0.0)
    assert float(ax0) == pytest.approx(-float(axl), abs=1e-12) and float(ay0) == pytest.approx(float(ayl), abs=1e-12)
    # jit / vmap / jacfwd in the positions (how raytrace.py calls it)
    f = jax.jit(lambda a, b: m.source_positions(a, b, 2.0))
    jx, jy = f(x, y)
    np.testing.assert_allclose(jx, bx, atol=1e-10)
    J = jax.jit(jax.vmap(jax.jacfwd(lambda v: jnp.stack(m.source_positions(v[0], v[1], 2.0)))))(jnp.stack([x, y], 1))
    assert J.shape == (100, 2, 2) and bool(jnp.all(jnp.isfinite(J)))
    # model cosmology by default; another cosmology changes the efficiency only
    px, py = m.source_positions(x, y, 2.0, Cosmology.planck15())
    eff_p = float(Cosmology.planck15().lens_efficiency(m.z_lens, 2.0))
    assert float(jnp.max(jnp.hypot(px - (x - eff_p * ax), py - (y - eff_p * ay)))) < 5e-3


# =============================================================================================
# multi-plane
# =============================================================================================
class _SIS:
    """A tiny LensModel for the recursion tests."""

    def __init__(self, z, x0, y0, te, frame=SkyFrame(10.0, 20.0)):
        self.z_lens, self.x0, self.y0, self.te, self.frame, self.name = z, x0, y0, te, frame, f"sis{z}"

    def deflection_arcsec(self, x, y):
        from hilens_infer.lens.profiles import sis_deflection
        return sis_deflection(x, y, self.x0, self.y0, self.te)

    def source_positions(self, x, y, z_source, cosmology=None):
        return ray_shoot_single_plane(self, x, y, z_source, cosmology)

    def footprint(self):
        return None


def test_multiplane_reduces_to_single_plane_and_recursion_by_hand():
    c = Cosmology.planck15()
    p1 = _SIS(0.3, 1.0, -2.0, 10.0)
    p2 = _SIS(1.0, -5.0, 3.0, 4.0)
    x = jnp.asarray(np.linspace(-30, 30, 13))
    y = jnp.asarray(np.linspace(20, -25, 13))
    one = MultiPlaneLens([p1])
    bx, by = one.source_positions(x, y, 2.0, c)
    sx, sy = ray_shoot_single_plane(p1, x, y, 2.0, c)
    np.testing.assert_allclose(bx, sx, atol=1e-12)
    np.testing.assert_allclose(one.deflection_arcsec(x, y)[0], p1.deflection_arcsec(x, y)[0])
    two = MultiPlaneLens([p2, p1], cosmology=c)        # sorted by redshift
    assert two.z_planes == [0.3, 1.0] and two.z_lens == 0.3 and isinstance(two, LensModel)
    bx, by = two.source_positions(x, y, 2.0)
    a1 = p1.deflection_arcsec(x, y)
    d = lambda z1, z2: float(c.angular_diameter_distance_z1z2_mpc(z1, z2))
    D = lambda z: float(c.angular_diameter_distance_mpc(z))
    t2x = x - d(0.3, 1.0) / D(1.0) * a1[0]
    t2y = y - d(0.3, 1.0) / D(1.0) * a1[1]
    a2 = p2.deflection_arcsec(t2x, t2y)
    ex = x - d(0.3, 2.0) / D(2.0) * a1[0] - d(1.0, 2.0) / D(2.0) * a2[0]
    ey = y - d(0.3, 2.0) / D(2.0) * a1[1] - d(1.0, 2.0) / D(2.0) * a2[1]
    np.testing.assert_allclose(bx, ex, atol=1e-12)
    np.testing.assert_allclose(by, ey, atol=1e-12)
    # a plane at or behind the source does not act
    bx, by = two.source_positions(x, y, 0.9)
    sx, sy = ray_shoot_single_plane(p1, x, y, 0.9, c)
    np.testing.assert_allclose(bx, sx, atol=1e-12)
    # effective deflection reproduces the recursion for that source
    ex_, ey_ = two.effective_deflection_arcsec(x, y, 2.0)
    eff = float(c.lens_efficiency(0.3, 2.0))
    np.testing.assert_allclose(x - eff * ex_, two.source_positions(x, y, 2.0)[0], atol=1e-12)
    active, ratios = plane_distance_ratios([0.3, 1.0], 2.0, c)
    assert active == [0, 1] and ratios.shape == (3, 2) and ratios[0, 0] == 0.0
    np.testing.assert_allclose(trace_planes(x, y, [0.3, 1.0], [p1.deflection_arcsec, p2.deflection_arcsec], 2.0, c)[0],
                               two.source_positions(x, y, 2.0)[0])


def test_multiplane_errors():
    p1 = _SIS(0.3, 0, 0, 10.0)
    with pytest.raises(InputError, match="no single deflection map"):
        MultiPlaneLens([p1, _SIS(1.0, 0, 0, 1.0)]).deflection_arcsec(0.0, 1.0)
    with pytest.raises(InputError, match="distinct redshifts"):
        MultiPlaneLens([p1, _SIS(0.3, 1, 1, 1.0)])
    with pytest.raises(InputError, match="share one reference"):
        MultiPlaneLens([p1, _SIS(1.0, 0, 0, 1.0, frame=SkyFrame(10.1, 20.0))])
    with pytest.raises(InputError, match="larger than the lens redshift"):
        MultiPlaneLens([p1]).source_positions(1.0, 1.0, 0.2)
    with pytest.raises(InputError, match="not a LensModel"):
        MultiPlaneLens([object()])


# =============================================================================================
# image catalogues, chires.dat, bayes.dat: format errors
# =============================================================================================
def test_image_catalogue_reading_and_errors(tmp_path):
    text = ("1.1 39.967047 -1.5769172 0.5 0.5 50 0.8041 25.0\n"
            "#1.2 39.976273 -1.5760558 0.5 0.5 50 0.8041 25.0\n"
            "1.3 39.968691 -1.5766113 0.5 0.5 50 0.8041 25.0\n"
            "5.2 39.97 -1.58 0.1 0.1 0 4.0 25\n105.1 39.971 -1.581 0.1 0.1 0 4.0 25\n"
            "#REFERENCE 3 39.971340 -1.582260\n7.1 10.0 -5.0 0.1 0.1 0 2.0\n7.2 -10.0 5.0 0.1 0.1 0 2.0\n")
    cat = L.read_image_catalogue(_write(tmp_path, "m.cat", text))
    assert cat.excluded == 1 and len(cat.images) == 6
    sy = cat.systems()
    assert list(sy) == ["1", "5", "105", "7"] and [i.id for i in sy["1"]] == ["1.1", "1.3"]
    ra, dec = L.lenstool_to_radec(10.0, -5.0, 39.971340, -1.582260)
    assert sy["7"][0].ra_deg == pytest.approx(float(ra)) and sy["7"][0].dec_deg == pytest.approx(float(dec))
    assert math.isnan(sy["7"][0].mag)
    for bad, line, word in [("1.1 39.96 -1.57 0.5 0.5 50 0.8\n1.2 39.96 -1.5x 0.5 0.5 50 0.8 25\n", 2, "non-numeric"),
                            ("1.1 39.96 -1.57 0.5 0.5\n", 1, "expected 8 fields"),
                            ("1.1 39.96 -1.57 0.5 0.5 50 -1 25\n", 1, "z >= 0"),
                            ("1.1 39.96 -171.57 0.5 0.5 50 1 25\n", 1, "RA, Dec"),
                            ("1.1 39.96 -1.57 0.5 0.5 50 1 25\n1.1 39.96 -1.57 0.5 0.5 50 1 25\n", 2, "twice"),
                            ("#REFERENCE 7 1 2\n", 1, "mode 7")]:
        with pytest.raises(FileFormatError) as ei:
            L.read_image_catalogue(_write(tmp_path, "bad.cat", bad))
        assert ei.value.line == line and word in str(ei.value) and "bad.cat" in str(ei.value)


def test_bayes_reading_and_errors(tmp_path):
    good = "#Nsample\n#ln(Lhood)\n#O1 : x (arcsec)\n#O1 : rc (kpc)\n#Redshift of 8.2\n#Pot0 sigma (km/s)\n#Chi2\n" \
           "1 -10 1.5 20 2.8 180 30\n2 -11 1.6 21 2.9 181 31\n"
    b = L.read_bayes(_write(tmp_path, "bayes.dat", good))
    assert b.n == 2 and [c.kind for c in b.columns] == ["meta", "meta", "potential", "potential", "redshift",
                                                        "potfile", "meta"]
    assert b.columns[3].unit == "kpc" and b.columns[4].target == "8." and b.columns[5].target == 0
    for bad, line, word in [(good.replace("2 -11 1.6 21 2.9 181 31", "2 -11 1.6 21 2.9 181"), 9, "expected 7"),
                            (good.replace("1.6 21", "1.6 2l"), 9, "non-numeric"),
                            (good.replace("#O1 : rc (kpc)", "#O1 : wobble"), 4, "unknown parameter"),
                            (good.replace("#Chi2\n", "#Chi2\n#Late\n"), 8, "not understood"),
                            (good.replace("#O1 : rc (kpc)", "#O1 : x (arcsec)"), 4, "twice")]:
        with pytest.raises(FileFormatError) as ei:
            L.read_bayes(_write(tmp_path, "bad.dat", bad))
        assert ei.value.line == line and word in str(ei.value), str(ei.value)


def test_bayes_columns_must_match_bestopt_and_fallback_without_samples(tmp_path):
    _write(tmp_path, "best.par", MINI_PAR)
    opt = MINI_PAR.replace("potentiel G1", "limit O1\n\tx_centre 1 0.0 4.0 0.1\n\tv_disp 3 900 50 0.1\n\tend\n"
                                           "potentiel G1")
    _write(tmp_path, "bestopt.par", opt)
    m = L.read_lenstool(tmp_path / "best.par")
    assert m.n_realisations == 0
    assert m.realisation(0).metadata["realisation"]["fallback"].startswith("best model")
    assert len(m.random_realisations(5, key=1)) == 1
    with pytest.raises(InputError, match="only realisation 0"):
        m.realisation(1)
    _write(tmp_path, "bayes.dat", "#Nsample\n#ln(Lhood)\n#O1 : x (arcsec)\n#O1 : sigma (km/s)\n#Chi2\n"
                                  "1 -3 2.5 950 4\n1 -4 1.5 850 5\n1 -5 0.5 800 6\n")
    m = L.read_lenstool(tmp_path / "best.par")
    assert m.n_realisations == 3
    r = m.realisation(1)
    assert r.potentials[0].x_arcsec == 1.5 and r.potentials[0].v_disp_kms == 850
    assert r.potentials[1] == m.potentials[1] and r.metadata["realisation"]["chi2"] == 5
    a = [x.name for x in m.random_realisations(2, key=4)]
    assert a == [x.name for x in m.random_realisations(2, key=hrandom.key(4))] and len(set(a)) == 2
    with pytest.raises(InputError, match="only 3 samples"):
        m.random_realisations(4)
    with pytest.raises(InputError, match=r"\[0, 2\]"):
        m.realisation(3)
    _write(tmp_path, "bayes.dat", "#Nsample\n#ln(Lhood)\n#O1 : y (arcsec)\n#O1 : sigma (km/s)\n#Chi2\n1 -3 2.5 950 4\n")
    with pytest.raises(FileFormatError) as ei:
        L.read_lenstool(tmp_path / "best.par").realisation(0)
    msg = str(ei.value)
    assert "bayes.dat" in msg and "bestopt.par" in msg and "O1 : y" in msg and "O1:x" in msg


def test_load_lens_model_spec(tmp_path):
    _write(tmp_path, "best.par", MINI_PAR)
    assert isinstance(L.load_lens_model(str(tmp_path / "best.par")), L.LenstoolModel)
    with pytest.raises(InputError, match="integer K"):
        L.load_lens_model(str(tmp_path / "best.par") + "#x")
    with pytest.raises(InputError, match="not a file"):
        L.load_lens_model(str(tmp_path / "nope.par"))


# =============================================================================================
# fuzzing: nothing but FileFormatError
# =============================================================================================
_LINES = st.one_of(
    st.sampled_from(["runmode", "end", "fini", "potentiel O1", "potentiel", "limit O1", "cosmologie", "champ",
                     "potfile0", "image", "grille", "\treference 3 39.97 -1.58", "\treference 3 x y",
                     "\treference 1 02:39:53.1 -01:34:56", "\tprofil 81", "\tprofil 14", "\tprofil 8",
                     "\tz_lens 0.375", "\tz_lens -1", "\tv_disp 500", "\tv_disp nan", "\tellipticite 0.3",
                     "\tellipticite 1.5", "\tcore_radius 0.1", "\tcut_radius 100", "\tcut_radius_kpc 0",
                     "\tgamma 0.1", "\tkappa 0.2", "\tH0 0", "\tH0 70", "\tomegaM 3", "\tomegaX 5", "\tomegaK 0.",
                     "\tmodel 2", "\twX -0.5", "\tx_centre_wcs 39.9", "\tz_m_limit 1 8.0 0 2.8 0 0",
                     "\tz_m_limit 1", "\tnlentille 3", "\tangle_pos 1e400", "\tmag 20", "# comment", "",
                     "\tfilein 1 nofile.cat", "\tsigma 3 100 10", "\tellip_pot 0.9"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=30))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_LINES, max_size=40))
def test_fuzz_par_reader_raises_only_file_format_errors(lines):
    text = "\n".join(lines)
    try:
        m = model_from_par(L.read_par("fuzz.par", text=text))
    except FileFormatError:
        return
    assert isinstance(m, L.LenstoolModel) and m.potentials


_MINI_LINES = MINI_PAR.splitlines()
_TOKENS = ["", "end", "fini", "potentiel", "81", "14", "0", "-1", "1e999", "nan", "x", "#", "3", "0.375",
           "limit O1", "cosmologie", "\t", "reference", "kappa 1"]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(_MINI_LINES) - 1), st.sampled_from(["drop", "dup", "token", "cut"]),
                          st.integers(0, 4), st.sampled_from(_TOKENS)), max_size=6))
def test_fuzz_mutated_par_raises_only_file_format_errors(edits):
    """Deletions, duplications, token swaps and truncations of a valid file: a model or a FileFormatError."""
    lines = list(_MINI_LINES)
    for i, op, j, tok in edits:
        if not lines:
            break
        i %= len(lines)
        if op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "cut":
            lines = lines[:i]
        else:
            t = lines[i].split()
            if t:
                t[j % len(t)] = tok
            lines[i] = "\t" + " ".join(t)
    try:
        m = model_from_par(L.read_par("fuzz.par", text="\n".join(lines)))
    except FileFormatError:
        return
    assert m.potentials and all(math.isfinite(p.b0_arcsec) and p.rcut_arcsec > p.rc_arcsec >= 0 for p in m.potentials)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.sampled_from(["1.1 39.96 -1.57 0.5 0.5 50 0.8 25", "#1.2 1 2 3", "#REFERENCE 3 39.97 -1.58",
                     "#REFERENCE 0", "#REFERENCE x", "2.1 10 -5 0.1 0.1 0 2.0", "2.1 1e999 0 0 0 0 0 0", ""]),
    st.text(max_size=40)), max_size=12))
def test_fuzz_catalogue_and_bayes_readers(lines):
    text = "\n".join(lines)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.txt"
        p.write_text(text, encoding="utf-8", errors="replace")
        for reader in (L.read_image_catalogue, L.read_bayes, L.read_chires):
            try:
                reader(p)
            except FileFormatError:
                pass


# =============================================================================================
# the shared CATS models
# =============================================================================================
@pytest.fixture(scope="module")
def a370(shared_data):
    d = shared_data / A370
    m = L.read_lenstool(d / "best.par")
    cat = L.read_image_catalogue(d / CATALOGUES[A370])
    ch = L.read_chires(d / "chires.dat")
    zs = L.redshifts_from_chires(ch, cat, m)
    return m, cat, ch, zs, L.check_images(m, cat, redshifts=zs)


def test_a370_is_a_two_plane_model(a370, shared_data):
    m = a370[0]
    assert len(m.potentials) == 162 and m.z_planes == [0.375, 1.05] and m.z_lens == 0.375
    ids = {ln.split()[0] for ln in (shared_data / A370 / "galsort_z1Group.cat").read_text().splitlines()
           if ln.strip() and not ln.startswith("#")}
    assert {p.name for p in m.planes[1].potentials} == ids and len(ids) == 30
    assert m.cosmology.describe()["H0"] == 70.0 and m.system_redshifts["800."] == pytest.approx(5.810226)
    with pytest.raises(InputError, match="no single deflection map"):
        m.deflection_arcsec(0.0, 0.0)
    # the generic MultiPlaneLens over its planes agrees (internal-frame deflections) to milliarcsec
    x = jnp.asarray(np.linspace(-50, 50, 21))
    bx, by = m.source_positions(x, x[::-1], 3.0)
    gx, gy = m.multiplane.source_positions(x, x[::-1], 3.0)
    assert float(jnp.max(jnp.hypot(bx - gx, by - gy))) < 0.01


def test_a370_reproduces_chires_rmss_and_rmsi(a370):
    """The proof: every system within 5 % (rmss) and 10 % (rmsi) of Lenstool's chires.dat."""
    m, cat, ch, zs, res = a370
    assert res.skipped == [] and len(res.systems) == len(ch.systems) == 43
    rs, ri = [], []
    for s in res.systems:
        c = ch.systems[s.id]
        assert s.n_images == c.n_images and s.n_found == s.n_images
        assert s.z == pytest.approx(c.z, abs=6e-4)
        rs.append(s.rms_source_arcsec / c.rmss)
        ri.append(s.rms_image_arcsec / c.rmsi)
        # per image: the printed dx, dy (East, North offsets of the predicted image) and |beta - B|
        ims = {i.id: i for i in c.images}
        for iid, (dx, dy), so in zip(s.image_ids, s.image_offsets_east_north, s.source_offsets_arcsec):
            assert abs(dx - ims[iid].dx) < 0.05 and abs(dy - ims[iid].dy) < 0.05
            assert abs(so - ims[iid].rmss) < 0.01
    rs, ri = np.array(rs), np.array(ri)
    assert np.all(np.abs(rs - 1) < 0.05), rs
    assert np.all(np.abs(ri - 1) < 0.10), ri
    assert np.max(np.abs(rs - 1)) < 0.025 and np.max(np.abs(ri - 1)) < 0.02     # measured: 1.8 %, 1.5 %
    # chires.dat's summary line: rms over all images
    tot_s = np.sqrt(np.mean(np.concatenate([np.square(s.source_offsets_arcsec) for s in res.systems])))
    tot_i = np.sqrt(np.mean(np.concatenate([np.sum(np.square(s.image_offsets_east_north), 1) for s in res.systems])))
    assert tot_s == pytest.approx(ch.summary["rmss"], abs=0.002)      # 0.4895 vs 0.489
    assert tot_i == pytest.approx(ch.summary["rmsi"], abs=0.01)       # 1.107 vs 1.11


@pytest.mark.slow
def test_a370_needs_the_weighted_barycentre_and_two_planes(a370):
    m, cat, ch, zs, _ = a370
    mean = L.check_images(m, cat, redshifts=zs, barycentre="mean")
    worst = max(abs(s.rms_source_arcsec / ch.systems[s.id].rmss - 1) for s in mean.systems)
    assert worst > 0.10
    # one plane (the z = 1.05 group moved to z = 0.375): sources behind 1.05 then miss chires.dat
    single = m.copy(potentials=[replace(p, z_lens=0.375) for p in m.potentials])
    assert single.z_planes == [0.375]
    res = L.check_images(single, cat, redshifts=zs)
    miss = [abs(s.rms_source_arcsec / ch.systems[s.id].rmss - 1) for s in res.systems if s.z > 1.05]
    assert max(miss) > 0.05


def test_as1063_and_a2744_images_converge_and_chi2pos_is_reproduced(shared_data, a370):
    """Image-plane chi2 (sigma = 0.5" of bestopt.par) vs best.par's '#Chi2pos', and source-plane rms.

    Bound: every system's images meet in the source plane to < 1" and, for Abell 2744 and S1063,
    the median system to < 0.3" (their image-plane rms is ~0.5-0.7", compressed in the source
    plane by the magnification; A370's is 1.1"). Measured median source-plane rms: 0.16" (A2744),
    0.15" (S1063 gold), 0.19" (S1063 silver), 0.43" (A370); largest 0.79", 0.44", 0.41", 0.94".
    """
    results = {A370: a370[4]}
    for key in (A2744, S1063G, S1063S):
        d = shared_data / key
        m = L.read_lenstool(d / "best.par")
        results[key] = L.check_images(m, L.read_image_catalogue(d / CATALOGUES[key]))
    for key, res in results.items():
        header = L.read_par(shared_data / key / "best.par").header
        chi2pos = float(next(h for h in header if h.startswith("#Chi2pos")).split(":")[1])
        chi2 = sum(np.sum(np.square(s.image_offsets_east_north)) for s in res.systems) / 0.5 ** 2
        assert chi2 == pytest.approx(chi2pos, rel=0.01), key
        rms = np.array([s.rms_source_arcsec for s in res.systems])
        assert res.skipped == [] and np.max(rms) < 1.0, (key, rms)
        if key != A370:
            assert np.median(rms) < 0.3, (key, rms)
        assert all(s.n_found == s.n_images for s in res.systems)


def test_bestopt_with_potfiles_rebuilds_best(shared_data):
    for key in (A370, S1063G):
        best = L.read_lenstool(shared_data / key / "best.par")
        opt = L.read_lenstool(shared_data / key / "bestopt.par")
        assert len(opt.potentials) == len(best.potentials) and opt.metadata["n_potfile_clumps"] > 100
        x = jnp.asarray(np.linspace(-60, 60, 25))
        b1 = best.source_positions(x, x[::-1], 3.0)
        b2 = opt.source_positions(x, x[::-1], 3.0)
        assert float(jnp.max(jnp.hypot(b1[0] - b2[0], b1[1] - b2[1]))) < 1e-4


def test_a370_realisations(a370, shared_data):
    m, cat, ch, zs, _ = a370
    assert m.n_realisations == 2
    assert "only 2 MCMC samples" in m.describe()["realisations"]["note"]
    assert m.metadata["realisations"]["n"] == 2 and "only 2" in m.metadata["realisations"]["note"]
    r = m.realisation(1)
    info = r.metadata["realisation"]
    assert info["index"] == 1 and r.name.endswith("#1")
    assert r.system_redshifts["8."] == pytest.approx(2.807467)       # '#Redshift of 8.2' of row 2
    o1 = next(p for p in r.potentials if p.name == "O1")
    assert (o1.x_arcsec, o1.emass, o1.rc_arcsec) == (1.598717, 0.411710, 2.420344)
    # the potfile scaling relation: Pot1 sigma (z = 1.05 group) rescales its 30 members
    g = [p for p, q in zip(r.potentials, m.potentials) if p.z_lens > 1]
    gm = [q for q in m.potentials if q.z_lens > 1]
    ratio = np.array([p.v_disp_kms / q.v_disp_kms for p, q in zip(g, gm)])
    assert np.allclose(ratio, 142.200165 / 137.95036, rtol=1e-5)
    res = L.check_images(r, cat)
    chi2 = sum(np.sum(np.square(s.image_offsets_east_north)) for s in res.systems) / 0.25
    assert chi2 == pytest.approx(info["chi2"], rel=0.01)          # bayes.dat's Chi2: 639.56
    assert L.load_lens_model(str(shared_data / A370 / "best.par") + "#1").potentials == r.potentials
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        m.realisation(2)
    with pytest.raises(FileFormatError, match="do not match the free parameters"):
        L.read_lenstool(shared_data / A370 / "best.par").attach_bayes(shared_data / A370 / "bayes.dat",
                                                                       shared_data / S1063G / "bestopt.par")


@pytest.mark.slow
def test_as1063_silver_realisations_reproduce_bayes_chi2(shared_data):
    d = shared_data / S1063S
    m = L.read_lenstool(d / "best.par")
    cat = L.read_image_catalogue(d / CATALOGUES[S1063S])
    assert m.n_realisations == 1010
    for r in m.random_realisations(2, key=11):
        res = L.check_images(r, cat)
        chi2 = sum(np.sum(np.square(s.image_offsets_east_north)) for s in res.systems) / 0.25
        assert chi2 == pytest.approx(r.metadata["realisation"]["chi2"], rel=0.01)


@pytest.mark.slow
def test_predicted_images_agree_with_raytrace_find_images(a370):
    from hilens_infer.raytrace import find_images
    m, cat, ch, zs, res = a370
    s = res.by_id()["6"]                      # the z ~ 1.06 triple image, an HI target
    bra, bdec = s.barycentre_radec
    bx, by = (float(v) for v in m.radec_to_lenstool(bra, bdec))
    ix, iy = m.from_lenstool(bx, by)           # the barycentre in the internal frame
    # images of the barycentre (internal frame) from the ray tracer's triangle search
    found = find_images(m, float(ix), float(iy), s.z, region=(-60, 60, -60, 60), pixel_arcsec=0.5)
    pred = np.array(s.predicted_lenstool_arcsec)
    px, py = m.from_lenstool(pred[:, 0], pred[:, 1])
    assert found.shape[0] >= 3
    for a, b in zip(np.asarray(px), np.asarray(py)):
        assert np.min(np.hypot(found[:, 0] - a, found[:, 1] - b)) < 1e-3


def test_planck15_versus_model_cosmology(a370):
    """Size of the switch to the project's Planck 2015 (the science layer passes it explicitly)."""
    m, cat, ch, zs, res = a370
    p15 = Cosmology.planck15()
    for zs_, lo, hi in [(0.725, 0.9970, 0.9980), (1.06, 0.9970, 0.9980), (3.0, 0.9975, 0.9985), (6.0, 0.998, 0.999)]:
        r = float(p15.lens_efficiency(0.375, zs_) / m.cosmology.lens_efficiency(0.375, zs_))
        assert lo < r < hi, (zs_, r)
    ims = cat.systems()["2"]                   # the Great Arc, z = 0.725
    xl, yl = m.radec_to_lenstool([i.ra_deg for i in ims], [i.dec_deg for i in ims])
    mu_m = m.magnification_lenstool(xl, yl, 0.7251)
    mu_p = m.magnification_lenstool(xl, yl, 0.7251, p15)
    change = np.abs(mu_p / mu_m - 1)
    assert np.all(change < 0.15) and np.max(change) > 0.01     # measured: 1-9 % (images near the critical curve)


def test_read_chires(a370):
    ch = a370[2]
    s = ch.systems["2"]
    assert (s.z, s.n_images, s.rmss, s.rmsi) == (0.725, 5, 0.236, 1.25) and len(s.images) == 5
    assert ch.summary["rmss"] == 0.489 and ch.summary["chitot"] == 617.82


def test_cli_lens_info_and_check_images(shared_data, a370):
    from hilens_infer.cli.lens import main
    d = shared_data / S1063G
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["info", str(d / "best.par")]) == 0
    text = out.getvalue()
    assert "342.183220" in text and "profil 14" in text and "H0 = 70" in text and "realisations     2" in text
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["check-images", str(shared_data / A370 / "best.par#0"), str(shared_data / A370 / CATALOGUES[A370]),
                     "--z-from", str(shared_data / A370 / "chires.dat"), "--json"]) == 0
    j = json.loads(out.getvalue())
    row = next(r for r in j["systems"] if r["id"] == "2")
    assert set(row) >= {"id", "z", "n_images", "rms_source_arcsec", "rms_image_arcsec"} and row["n_images"] == 5
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["check-images", str(d / "best.par"), str(d / CATALOGUES[S1063G]), "--barycentre", "mean"]) == 0
    assert "rms_source_arcsec" in out.getvalue()


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.parametrize("key,catalogue,setup", [
    ("hff_lenstool/abells1063/bergamini2019", "obs_arcs.dat", "bestopt.par"),
    ("hff_lenstool/abells1063/caminha2016", "A1063_obs_arcs_v11.dat", "A1063_lenstool_Caminha2016.par")])
def test_bergamini_and_caminha_chi2pos_is_reproduced(shared_data, key, catalogue, setup):
    """chi2_pos (forme -10: sigma^2 = a b per image, plain-mean barycentre, Lenstool's triangle search)
    vs best.par's '#Chi2pos': measured 69.90 vs 69.90 and 36.94 vs 36.99 (Caminha's 50.b, |mu| ~ 3500
    on the critical line, is not reached by Lenstool's search and counts zero; 38.54 if it counted)."""
    d = shared_data / key
    m = L.read_lenstool(d / "best.par")
    sig = L.par.image_position_errors(L.read_par(d / setup))
    assert sig == "catalogue"
    res = L.check_images(m, L.read_image_catalogue(d / catalogue), barycentre="mean", sigma_pos=sig)
    header = L.read_par(d / "best.par").header
    chi2pos = float(next(h for h in header if h.startswith("#Chi2pos")).split(":")[1])
    assert res.chi2_pos == pytest.approx(chi2pos, rel=0.05)
    assert res.chi2_pos == pytest.approx(chi2pos, rel=0.005)          # measured: 0.0 % and 0.15 %
    assert res.skipped == [] and sum(s.n_images for s in res.systems) == (55 if "bergamini" in key else 60)
    missed = [i for s in res.systems for i, f in zip(s.image_ids, s.found_lenstool) if not f]
    assert missed == ([] if "bergamini" in key else ["50.b"])
    assert res.chi2_pos == pytest.approx(sum(sum(s.chi2_pos_images) for s in res.systems))


def test_image_position_errors_from_the_image_block():
    base = MINI_PAR.replace("cosmologie\n", "cosmology\n")        # Lenstool also reads this spelling
    assert _par(base).cosmology.describe() == _par(MINI_PAR).cosmology.describe()
    pe = L.par.image_position_errors
    assert pe(L.read_par("a.par", text=base)) is None
    img = "image\n\tmultfile 1 arcs.dat\n\tforme {f}\n\tsigposArcsec 0.4\n\tend\n"
    assert pe(L.read_par("a.par", text=img.format(f=-10) + base)) == "catalogue"
    assert pe(L.read_par("a.par", text=img.format(f=-2) + base)) == 0.4
    with pytest.raises(FileFormatError, match="forme -11"):
        pe(L.read_par("a.par", text=img.format(f=-11) + base))
    with pytest.raises(InputError, match="sigma_pos"):
        L.check_images(_par(MINI_PAR), None, sigma_pos=-1)
