"""Lens kernels (hilens_infer.lens.profiles): analytic identities, limits, Lenstool's dPIE, autodiff helpers."""
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilens_infer import random as hrandom
from hilens_infer.constants import ARCSEC_PER_RAD, C_KMS
from hilens_infer.lens import profiles as P

RNG = hrandom.rng(20240607)
# points in a 120" box around the origin, avoiding exact centres
PX = jnp.asarray(RNG.uniform(-60, 60, 400))
PY = jnp.asarray(RNG.uniform(-60, 60, 400))


@partial(jax.jit, static_argnums=(0,))
def _ev(fn, x, y, p):
    return fn(x, y, *p)


def ev(fn, x, y, *p):
    """fn(x, y, *p) through one jitted function per kernel (parameters traced: no recompiles)."""
    return _ev(fn, jnp.asarray(x, dtype=jnp.float64), jnp.asarray(y, dtype=jnp.float64), tuple(p))


@partial(jax.jit, static_argnums=(0,))
def _jac(fn, x, y, p):
    return P.deflection_jacobian(lambda a, b: fn(a, b, *p), x, y)


def jac(fn, x, y, *p):
    """Autodiff Jacobian of deflection kernel fn at (x, y), jitted per kernel."""
    return _jac(fn, jnp.atleast_1d(jnp.asarray(x, dtype=jnp.float64)),
                jnp.atleast_1d(jnp.asarray(y, dtype=jnp.float64)), tuple(p))


dpie_ell_always = partial(P.dpie_deflection, eps_circular=0.0)
dpie_switch_1e7 = partial(P.dpie_deflection, eps_circular=1e-7)


@partial(jax.jit, static_argnums=(0, 1))
def _defl_and_grad(defl, pot, x, y, p):
    ax, ay = defl(x, y, *p)
    gx, gy = jax.vmap(jax.grad(lambda a, b: pot(a, b, *p), argnums=(0, 1)))(x, y)
    return ax, ay, gx, gy


@partial(jax.jit, static_argnums=(0, 1))
def _jac_and_kappa(defl, kappa, x, y, p):
    return P.deflection_jacobian(lambda a, b: defl(a, b, *p), x, y), kappa(x, y, *p)


def _assert_grad_of_potential(defl, pot, p, x=PX, y=PY, rtol=1e-10):
    """Autodiff gradient of the potential == deflection, to rtol of the largest |alpha|."""
    ax, ay, gx, gy = _defl_and_grad(defl, pot, x, y, tuple(p))
    scale = float(jnp.max(jnp.hypot(ax, ay)))
    np.testing.assert_allclose(np.asarray(gx), np.asarray(ax), rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(np.asarray(gy), np.asarray(ay), rtol=0, atol=rtol * scale)


def _assert_curl_free_and_div(defl, kappa, p, x=PX, y=PY, tol=1e-10):
    """Autodiff Jacobian of the deflection symmetric, and its half trace == closed-form kappa."""
    (axx, axy, ayx, ayy), k = _jac_and_kappa(defl, kappa, x, y, tuple(p))
    scale = float(jnp.max(jnp.abs(jnp.stack([axx, axy, ayx, ayy]))))
    assert float(jnp.max(jnp.abs(axy - ayx))) <= tol * scale
    np.testing.assert_allclose(np.asarray(0.5 * (axx + ayy)), np.asarray(k), rtol=tol, atol=tol * scale)


# ----------------------------------------------------------------------------------------------
# Lenstool's PIEMD formula written directly with complex numbers (reference for the optimised kernel)
# ----------------------------------------------------------------------------------------------
def _lenstool_dpie_reference(x, y, x0, y0, b0, eps, phi, a, s):
    """Lenstool e_grad.c profil 81 (elliptical branch), two separate complex logarithms, NumPy."""
    dx = np.asarray(x) - x0
    dy = np.asarray(y) - y0
    c, sn = math.cos(phi), math.sin(phi)
    xr = dx * c + dy * sn
    yr = dy * c - dx * sn
    sqe = math.sqrt(eps)
    cx1 = (1 - eps) / (1 + eps)
    rem2 = xr**2 / (1 + eps) ** 2 + yr**2 / (1 - eps) ** 2

    def ci05(w):
        zci = -0.5j * (1 - eps * eps) / sqe
        znum = cx1 * xr + 1j * (2 * sqe * np.sqrt(w * w + rem2) - yr / cx1)
        zden = xr + 1j * (2 * w * sqe - yr)
        return zci * np.log(znum / zden)

    z = b0 * s / (s - a) * (ci05(a) - ci05(s))
    return z.real * c - z.imag * sn, z.real * sn + z.imag * c


# ==============================================================================================
# point mass, SIS
# ==============================================================================================
def test_point_mass_einstein_radius_and_potential():
    te = 7.0
    ax, ay = ev(P.point_mass_deflection, PX, PY, 1.0, -2.0, te)
    r = np.hypot(np.asarray(PX) - 1.0, np.asarray(PY) + 2.0)
    np.testing.assert_allclose(np.hypot(ax, ay), te**2 / r, rtol=1e-13)
    # radial, pointing towards the mass (alpha parallel to the offset)
    np.testing.assert_allclose(np.asarray(ax) * (np.asarray(PY) + 2.0), np.asarray(ay) * (np.asarray(PX) - 1.0),
                               atol=1e-10)
    _assert_grad_of_potential(P.point_mass_deflection, P.point_mass_potential, (1.0, -2.0, te))
    # at |r| = theta_e the deflection equals theta_e; centre gives 0, not NaN
    assert float(ev(P.point_mass_deflection, te, 0.0, 0.0, 0.0, te)[0]) == pytest.approx(te, rel=1e-15)
    assert ev(P.point_mass_deflection, 0.0, 0.0, 0.0, 0.0, te) == (0.0, 0.0)


def test_sis_einstein_radius_potential_convergence():
    te = 12.5
    ax, ay = ev(P.sis_deflection, PX, PY, 3.0, 4.0, te)
    np.testing.assert_allclose(np.hypot(ax, ay), te, rtol=1e-14)
    _assert_grad_of_potential(P.sis_deflection, P.sis_potential, (3.0, 4.0, te))
    _assert_curl_free_and_div(P.sis_deflection, P.sis_convergence, (3.0, 4.0, te))
    cx, cy = ev(P.sis_deflection, 3.0, 4.0, 3.0, 4.0, te)
    assert float(cx) == 0.0 and float(cy) == 0.0


# ==============================================================================================
# SIE (+ core)
# ==============================================================================================
@pytest.mark.parametrize("q", [0.25, 0.7, 0.99, 1 - 1e-9, 1.0])
@pytest.mark.parametrize("core", [0.0, 1.5])
def test_sie_potential_gradient_and_divergence(q, core):
    args = (2.0, -1.0, 15.0, q, 0.6, core)
    _assert_grad_of_potential(P.sie_deflection, P.sie_potential, args)
    _assert_curl_free_and_div(P.sie_deflection, P.sie_convergence, args)


def test_sie_q1_is_sis_and_cored_sphere():
    ax, ay = ev(P.sie_deflection, PX, PY, 0.0, 0.0, 10.0, 1.0, 0.3)
    bx, by = ev(P.sis_deflection, PX, PY, 0.0, 0.0, 10.0)
    np.testing.assert_allclose(ax, bx, rtol=0, atol=1e-13)
    np.testing.assert_allclose(ay, by, rtol=0, atol=1e-13)
    # cored isothermal sphere alpha(r) = theta_e (sqrt(s^2 + r^2) - s) / r (Hinshaw & Krauss 1987)
    s = 2.0
    ax, ay = ev(P.sie_deflection, PX, PY, 0.0, 0.0, 10.0, 1.0, 0.0, s)
    r = np.hypot(PX, PY)
    np.testing.assert_allclose(np.hypot(ax, ay), 10.0 * (np.sqrt(s * s + r * r) - s) / r, rtol=1e-13)


def test_sie_continuous_across_q_series_switch():
    # the series in (1 - q^2) takes over at sqrt(1 - q^2) = 1e-2
    e_sw = 1e-2
    q_lo = math.sqrt(1 - (e_sw * (1 + 1e-9)) ** 2)
    q_hi = math.sqrt(1 - (e_sw * (1 - 1e-9)) ** 2)
    for core in (0.0, 1.0):
        a = ev(P.sie_deflection, PX, PY, 0.0, 0.0, 10.0, q_lo, 0.4, core)
        b = ev(P.sie_deflection, PX, PY, 0.0, 0.0, 10.0, q_hi, 0.4, core)
        np.testing.assert_allclose(a[0], b[0], atol=1e-12)
        np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    # derivatives with respect to q are smooth through q = 1 (MCMC over q)
    dq = jax.jit(jax.grad(lambda q: P.sie_deflection(3.0, 2.0, 0.0, 0.0, 10.0, q, 0.3)[0]))
    assert float(dq(1.0)) == pytest.approx(float(dq(1 - 1e-6)), rel=1e-4)
    assert float(dq(1 - 1e-6)) == pytest.approx(float(dq(1 - 2e-6)), rel=1e-4)
    # SIE -> SIS smoothly as q -> 1 (first order in 1 - q)
    for dq in (1e-2, 1e-4, 1e-6):
        ax, ay = ev(P.sie_deflection, PX, PY, 0.0, 0.0, 10.0, 1 - dq, 0.4)
        bx, by = ev(P.sis_deflection, PX, PY, 0.0, 0.0, 10.0)
        assert float(jnp.max(jnp.hypot(ax - bx, ay - by))) < 10.0 * dq


def test_sie_critical_curve_is_the_half_convergence_ellipse():
    # singular SIE: gamma = kappa, so det A = 1 - 2 kappa vanishes on q x'^2 + y'^2/q = theta_e^2
    te, q, phi = 9.0, 0.55, 0.8
    t = jnp.linspace(0, 2 * np.pi, 73)[:-1]
    xr = te / np.sqrt(q) * jnp.cos(t)
    yr = te * np.sqrt(q) * jnp.sin(t)
    x = 5.0 + xr * np.cos(phi) - yr * np.sin(phi)
    y = -3.0 + xr * np.sin(phi) + yr * np.cos(phi)
    axx, axy, ayx, ayy = jac(P.sie_deflection, x, y, 5.0, -3.0, te, q, phi)
    det = (1 - axx) * (1 - ayy) - axy * ayx
    assert float(jnp.max(jnp.abs(det))) < 1e-12
    k = ev(P.sie_convergence, x, y, 5.0, -3.0, te, q, phi)
    np.testing.assert_allclose(k, 0.5, rtol=1e-13)


def _gauss_legendre(lo, hi, n_panels=8, order=32, geometric=True):
    """Composite Gauss-Legendre nodes/weights on [lo, hi] (panels geometric in r when lo = 0)."""
    t, w = np.polynomial.legendre.leggauss(order)
    if geometric:
        edges = np.concatenate([[0.0], hi * np.geomspace(1e-4, 1.0, n_panels)])
    else:
        edges = np.linspace(lo, hi, n_panels + 1)
    xs, ws = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        xs.append(0.5 * (b - a) * t + 0.5 * (b + a))
        ws.append(0.5 * (b - a) * w)
    return np.concatenate(xs), np.concatenate(ws)


def _gauss_law_check(defl, kappa, p, R, cx=0.0, cy=0.0, n_theta=256, rtol=1e-9):
    """Line integral of alpha . n around a circle == 2 * integral of kappa over the disk (divergence theorem)."""
    th = np.arange(n_theta) * 2 * np.pi / n_theta
    x = cx + R * np.cos(th)
    y = cy + R * np.sin(th)
    ax, ay = ev(defl, x, y, *p)
    flux = float(np.sum(np.asarray(ax) * np.cos(th) + np.asarray(ay) * np.sin(th)) * R * 2 * np.pi / n_theta)
    r, wr = _gauss_legendre(0.0, R, n_panels=24, order=24)
    rr, tt = np.meshgrid(r, th, indexing="ij")
    k = np.asarray(ev(kappa, cx + rr * np.cos(tt), cy + rr * np.sin(tt), *p))
    mass = float(np.sum(k * rr * wr[:, None]) * 2 * np.pi / n_theta)
    assert flux == pytest.approx(2 * mass, rel=rtol)


def test_sie_gauss_law():
    for core in (0.0, 0.7):
        args = (1.0, 2.0, 11.0, 0.45, 1.1, core)
        _gauss_law_check(P.sie_deflection, P.sie_convergence, args, R=17.0, cx=1.0, cy=2.0)


# ==============================================================================================
# NFW
# ==============================================================================================
def test_nfw_potential_gradient_and_convergence():
    args = (1.0, -2.0, 0.25, 35.0)
    _assert_grad_of_potential(P.nfw_deflection, P.nfw_potential, args)
    _assert_curl_free_and_div(P.nfw_deflection, P.nfw_convergence, args)


def test_nfw_at_and_around_the_scale_radius():
    ks, rs = 0.3, 20.0
    # known values at x = 1: alpha = 4 ks rs (1 - ln 2), kappa = 2 ks / 3
    ax, ay = ev(P.nfw_deflection, rs, 0.0, 0.0, 0.0, ks, rs)
    assert float(ax) == pytest.approx(4 * ks * rs * (1 - math.log(2)), rel=1e-14)
    assert float(ev(P.nfw_convergence, 0.0, rs, 0.0, 0.0, ks, rs)) == pytest.approx(2 * ks / 3, rel=1e-14)
    # continuity across the series switch at |1 - x^2| = 1e-3, both sides
    for w in (1e-3, -1e-3):
        xa = math.sqrt(1 - w * (1 + 1e-9)) * rs
        xb = math.sqrt(1 - w * (1 - 1e-9)) * rs
        for f in (P.nfw_potential, P.nfw_convergence, P.nfw_deflection):
            v = ev(f, [xa, xb], [0.0, 0.0], 0.0, 0.0, ks, rs)
            va, vb = np.asarray(v[0] if isinstance(v, tuple) else v)
            assert float(va) == pytest.approx(float(vb), rel=1e-11)
    # autodiff is finite at exactly x = 1
    J = jac(P.nfw_deflection, rs, 0.0, 0.0, 0.0, ks, rs)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in J)
    assert float(0.5 * (J[0] + J[3])[0]) == pytest.approx(2 * ks / 3, rel=1e-12)


def test_nfw_large_radius_and_gauss_law():
    ks, rs = 0.2, 10.0
    # alpha r = 4 ks rs^2 [ln(x/2) + F(x)] with F -> pi/(2x): point-mass like with a log
    for x in (1e3, 1e5):
        ax, _ = ev(P.nfw_deflection, x * rs, 0.0, 0.0, 0.0, ks, rs)
        m = float(ax) * x * rs / (4 * ks * rs * rs)
        assert abs(m - math.log(x / 2) - math.pi / (2 * x)) < 2.0 / x**2
    # alpha(R) R = 2 * int_0^R kappa r dr (enclosed mass / pi), at x < 1, = 1, > 1
    for R in (3.0, rs, 45.0):
        r, w = _gauss_legendre(0.0, R, n_panels=30, order=24)
        k = np.asarray(ev(P.nfw_convergence, jnp.asarray(r), 0.0, 0.0, 0.0, ks, rs))
        enclosed = 2 * float(np.sum(k * r * w))
        ax, _ = ev(P.nfw_deflection, R, 0.0, 0.0, 0.0, ks, rs)
        assert float(ax) * R == pytest.approx(enclosed, rel=1e-9)
    # centre: zero deflection, finite potential
    assert float(ev(P.nfw_deflection, 0.0, 0.0, 0.0, 0.0, ks, rs)[0]) == 0.0
    assert float(ev(P.nfw_potential, 0.0, 0.0, 0.0, 0.0, ks, rs)) == 0.0
    # small x: accurate (no cancellation in ln(x/2) + F): compare with the series h ~ x^2/4 (2 ln(2/x) - 1)
    x = 1e-5
    ax, _ = ev(P.nfw_deflection, x * rs, 0.0, 0.0, 0.0, ks, rs)
    h = float(ax) * x / (4 * ks * rs)
    assert h == pytest.approx(x * x / 4 * (2 * math.log(2 / x) - 1), rel=1e-8)


# ==============================================================================================
# shear, sheet
# ==============================================================================================
def test_shear_and_sheet():
    _assert_grad_of_potential(P.shear_deflection, P.shear_potential, (1.0, 2.0, 0.05, -0.03))
    _assert_curl_free_and_div(P.shear_deflection, P.shear_convergence, (1.0, 2.0, 0.05, -0.03), tol=1e-14)
    _assert_grad_of_potential(P.sheet_deflection, P.sheet_potential, (1.0, 2.0, 0.1))
    np.testing.assert_allclose(ev(P.sheet_convergence, PX, PY, 1.0, 2.0, 0.1), 0.1)


# ==============================================================================================
# dPIE
# ==============================================================================================
DPIE_EPS = [3e-4, 0.01, 0.15, 0.4, 0.75]


def test_dpie_conversions():
    # b0 = 6 pi (sigma/c)^2 in arcsec; 1000 km/s -> 43.2598"
    assert P.dpie_b0_arcsec(1000.0) == pytest.approx(6 * math.pi * (1000 / C_KMS) ** 2 * ARCSEC_PER_RAD, rel=1e-15)
    assert P.dpie_b0_arcsec(1000.0) == pytest.approx(43.25983, rel=1e-6)
    assert P.dpie_v_disp_kms(P.dpie_b0_arcsec(734.0)) == pytest.approx(734.0, rel=1e-14)
    # eps = (1 - sqrt(1 - e^2)) / e, 0 at e = 0, and its inverse
    for e in (1e-9, 0.1, 0.3, 0.6, 0.95):
        ref = e / 2 + e**3 / 8 if e < 1e-6 else (1 - math.sqrt(1 - e * e)) / e
        assert P.dpie_eps_from_lenstool(e) == pytest.approx(ref, rel=1e-13)
        assert P.dpie_lenstool_from_eps(P.dpie_eps_from_lenstool(e)) == pytest.approx(e, rel=1e-14)
    assert P.dpie_eps_from_lenstool(0.0) == 0.0
    assert float(P.dpie_eps_from_lenstool(jnp.asarray(0.0))) == 0.0


@pytest.mark.parametrize("eps", DPIE_EPS)
def test_dpie_matches_lenstool_formula(eps):
    x = np.concatenate([np.asarray(PX), RNG.uniform(-3, 3, 100), RNG.uniform(-800, 800, 50)])
    y = np.concatenate([np.asarray(PY), RNG.uniform(-3, 3, 100), RNG.uniform(-800, 800, 50)])
    args = (3.0, -2.0, 25.0, eps, 0.7, 1.5, 90.0)
    rx, ry = _lenstool_dpie_reference(x, y, *args)
    ax, ay = ev(P.dpie_deflection, jnp.asarray(x), jnp.asarray(y), *args)
    np.testing.assert_allclose(np.asarray(ax), rx, rtol=0, atol=1e-12 * 25.0)
    np.testing.assert_allclose(np.asarray(ay), ry, rtol=0, atol=1e-12 * 25.0)


@pytest.mark.parametrize("eps", [0.0, 1e-4] + DPIE_EPS)
def test_dpie_potential_gradient_curl_and_convergence(eps):
    args = (-4.0, 6.0, 30.0, eps, -1.2, 2.0, 120.0)
    _assert_grad_of_potential(P.dpie_deflection, P.dpie_potential, args)
    _assert_curl_free_and_div(P.dpie_deflection, P.dpie_convergence, args)


def test_dpie_circular_closed_form():
    # Eliasdottir et al. 2007, Eq. A23: alpha(R) = b0 s/(s-a) [(sqrt(a^2+R^2)-a) - (sqrt(s^2+R^2)-s)] / R
    b0, a, s = 20.0, 1.2, 60.0
    ax, ay = ev(P.dpie_deflection, PX, PY, 0.0, 0.0, b0, 0.0, 0.0, a, s)
    R = np.hypot(PX, PY)
    expect = b0 * s / (s - a) * ((np.sqrt(a * a + R * R) - a) - (np.sqrt(s * s + R * R) - s)) / R
    np.testing.assert_allclose(np.hypot(ax, ay), expect, rtol=1e-12)
    # Gauss: alpha(R) R = 2 * int kappa r dr
    R0 = 25.0
    r, w = _gauss_legendre(0.0, R0, n_panels=30, order=24)
    k = np.asarray(ev(P.dpie_convergence, jnp.asarray(r), 0.0, 0.0, 0.0, b0, 0.0, 0.0, a, s))
    assert float(ev(P.dpie_deflection, R0, 0.0, 0.0, 0.0, b0, 0.0, 0.0, a, s)[0]) * R0 == pytest.approx(
        2 * float(np.sum(k * r * w)), rel=1e-10)


def test_dpie_small_eps_limit_and_lenstool_switch():
    b0, a, s = 20.0, 1.2, 60.0
    cx, cy = ev(P.dpie_deflection_circular, PX, PY, 0.0, 0.0, b0, a, s)
    norm = np.hypot(cx, cy)

    def rel_diff(eps, fn=P.dpie_deflection):
        ex, ey = ev(fn, PX, PY, 0.0, 0.0, b0, eps, 0.9, a, s)
        return float(np.max(np.hypot(ex - cx, ey - cy) / norm))

    # the elliptical formula tends to the circular one linearly in eps (no precision loss as eps -> 0)
    assert rel_diff(1e-7, dpie_ell_always) < 1e-6
    assert rel_diff(1e-10, dpie_ell_always) < 1e-9
    # continuous (1e-6) across a switch placed at eps_circular = 1e-7
    assert rel_diff(1e-7 * (1 + 1e-9), dpie_switch_1e7) < 1e-6
    assert rel_diff(1e-7, dpie_switch_1e7) == 0.0
    # Lenstool's own switch at eps = 2e-4 has a jump of order eps (reproduced on purpose)
    jump = rel_diff(P.DPIE_CIRCULAR_EPS * (1 + 1e-9))
    assert 0.1 * P.DPIE_CIRCULAR_EPS < jump < 1.5 * P.DPIE_CIRCULAR_EPS


def test_dpie_special_points_are_finite():
    b0, eps, a, s = 20.0, 0.25, 0.5, 50.0
    # x' = 0, y' = 2 w sqrt(eps): the removable 0/0 of the PIEMD formula (Lenstool returns NaN there)
    y_bad = np.array([2 * a * math.sqrt(eps), 2 * s * math.sqrt(eps)])
    ax, ay = ev(P.dpie_deflection, jnp.zeros(2), jnp.asarray(y_bad), 0.0, 0.0, b0, eps, 0.0, a, s)
    assert np.all(np.isfinite(ax)) and np.all(np.isfinite(ay))
    # the field is smooth there: a_y is even and a_x odd in x', so compare with symmetric neighbours
    h = 1e-4 * np.array([a, s])
    px, py = ev(P.dpie_deflection, jnp.asarray(h), jnp.asarray(y_bad), 0.0, 0.0, b0, eps, 0.0, a, s)
    mx, my = ev(P.dpie_deflection, jnp.asarray(-h), jnp.asarray(y_bad), 0.0, 0.0, b0, eps, 0.0, a, s)
    np.testing.assert_allclose(ay, 0.5 * (py + my), rtol=1e-7)
    np.testing.assert_allclose(ax, 0.5 * (px + mx), atol=1e-7 * b0)
    # centre: zero deflection, also with a = 0; finite Jacobian with a core
    for core in (0.0, a):
        cx, cy = ev(P.dpie_deflection, 0.0, 0.0, 0.0, 0.0, b0, eps, 0.3, core, s)
        assert abs(float(cx)) < 1e-8 and abs(float(cy)) < 1e-8
        cx, cy = ev(P.dpie_deflection, 0.0, 0.0, 0.0, 0.0, b0, 0.0, 0.3, core, s)
        assert float(cx) == 0.0 and float(cy) == 0.0
    J = jac(P.dpie_deflection, 0.0, 0.0, 0.0, 0.0, b0, eps, 0.3, a, s)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in J)
    # central convergence (b0/2)(1/a - 1/s) s/(s-a) = b0 / (2 a)
    assert float(0.5 * (J[0] + J[3])[0]) == pytest.approx(b0 / (2 * a), rel=1e-10)


def test_dpie_elliptical_gauss_law():
    args = (2.0, 1.0, 30.0, 0.35, 0.4, 2.0, 100.0)
    _gauss_law_check(P.dpie_deflection, P.dpie_convergence, args, R=40.0, cx=2.0, cy=1.0, rtol=1e-9)


@pytest.mark.parametrize("which", ["dpie", "sie"])
def test_rotation_covariance(which):
    # rotating the profile by d rotates the deflection field: alpha(R p; phi + d) = R alpha(p; phi)
    d = 0.83
    c, s = math.cos(d), math.sin(d)
    x0, y0 = 3.0, -1.0
    if which == "dpie":
        def f(x, y, phi):
            return ev(P.dpie_deflection, x, y, x0, y0, 25.0, 0.3, phi, 1.0, 80.0)
    else:
        def f(x, y, phi):
            return ev(P.sie_deflection, x, y, x0, y0, 12.0, 0.6, phi, 0.5)
    ax, ay = f(PX, PY, 0.2)
    xr = x0 + c * (PX - x0) - s * (PY - y0)
    yr = y0 + s * (PX - x0) + c * (PY - y0)
    bx, by = f(xr, yr, 0.2 + d)
    np.testing.assert_allclose(bx, c * ax - s * ay, atol=1e-12)
    np.testing.assert_allclose(by, s * ax + c * ay, atol=1e-12)


def test_dpie_broadcasts_over_components():
    # params of shape (n_comp, 1) against points of shape (1, n_pts): the per-component sum matches a loop
    n = 5
    b0 = RNG.uniform(1, 30, n)
    eps = RNG.uniform(0.01, 0.6, n)
    phi = RNG.uniform(0, np.pi, n)
    a = RNG.uniform(0.05, 2, n)
    s = a + RNG.uniform(10, 100, n)
    x0 = RNG.uniform(-20, 20, n)
    y0 = RNG.uniform(-20, 20, n)
    col = lambda v: jnp.asarray(v)[:, None]  # noqa: E731
    ax, ay = ev(P.dpie_deflection, PX[None, :], PY[None, :], col(x0), col(y0), col(b0), col(eps), col(phi),
                col(a), col(s))
    assert ax.shape == (n, PX.size)
    for i in range(n):
        bx, by = ev(P.dpie_deflection, PX, PY, x0[i], y0[i], b0[i], eps[i], phi[i], a[i], s[i])
        np.testing.assert_allclose(ax[i], bx, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ay[i], by, rtol=1e-12, atol=1e-12)


def test_autodiff_helpers():
    te, eff = 10.0, 0.6
    # the helpers on a composite deflection (SIS + shear + sheet), under one jit
    g1, g2, ks = 0.05, -0.03, 0.1

    def defl(x, y):
        a = P.sis_deflection(x, y, 0.0, 0.0, te)
        b = P.shear_deflection(x, y, 0.0, 0.0, g1, g2)
        c = P.sheet_deflection(x, y, 0.0, 0.0, ks)
        return a[0] + b[0] + c[0], a[1] + b[1] + c[1]

    @jax.jit
    def helpers(x, y):
        return (P.magnification_from_deflection(defl, x, y, efficiency=eff),
                P.convergence_from_deflection(defl, x, y, efficiency=eff),
                P.shear_from_deflection(defl, x, y, efficiency=eff), P.hessian(defl)(x, y))

    mu, kappa, (s1, s2), H = helpers(PX, PY)
    x, y = np.asarray(PX), np.asarray(PY)
    r = np.hypot(x, y)
    # SIS: kappa = gamma = theta_e/(2r), gamma1 = -gamma cos 2theta, gamma2 = -gamma sin 2theta (SEF 1992 Sec. 8.1.4)
    k_exp = eff * (te / (2 * r) + ks)
    s1_exp = eff * (-te / (2 * r) * (x * x - y * y) / r**2 + g1)
    s2_exp = eff * (-te / (2 * r) * 2 * x * y / r**2 + g2)
    np.testing.assert_allclose(kappa, k_exp, rtol=1e-12)
    np.testing.assert_allclose(s1, s1_exp, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(s2, s2_exp, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(mu, 1.0 / ((1 - k_exp) ** 2 - s1_exp**2 - s2_exp**2), rtol=1e-10)
    np.testing.assert_allclose(H[1], H[2], atol=1e-15)


# ==============================================================================================
# property tests: curl-free deflections, divergence = 2 kappa, at random points and parameters
# ==============================================================================================
_jac_dpie = jax.jit(lambda x, y, p: P.deflection_jacobian(lambda a, b: P.dpie_deflection(a, b, *p), x, y))
_kap_dpie = jax.jit(lambda x, y, p: P.dpie_convergence(x, y, *p))
_jac_sie = jax.jit(lambda x, y, p: P.deflection_jacobian(lambda a, b: P.sie_deflection(a, b, *p), x, y))
_kap_sie = jax.jit(lambda x, y, p: P.sie_convergence(x, y, *p))
_jac_nfw = jax.jit(lambda x, y, p: P.deflection_jacobian(lambda a, b: P.nfw_deflection(a, b, *p), x, y))
_kap_nfw = jax.jit(lambda x, y, p: P.nfw_convergence(x, y, *p))

coord = st.floats(-200, 200, allow_nan=False)


def _check_jac(J, k, tol=1e-9):
    axx, axy, ayx, ayy = (float(j[0]) for j in J)
    scale = max(abs(axx), abs(axy), abs(ayx), abs(ayy), 1e-12)
    assert abs(axy - ayx) <= tol * scale
    assert 0.5 * (axx + ayy) == pytest.approx(float(k[0]), rel=tol, abs=tol * scale)


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, b0=st.floats(0.5, 50), eps=st.floats(0.0, 0.85), phi=st.floats(-4, 4),
       a=st.floats(0.01, 5), ds=st.floats(0.5, 300))
def test_property_dpie_curl_free(x, y, b0, eps, phi, a, ds):
    p = (1.0, -2.0, b0, eps, phi, a, a + ds)
    xs, ys = jnp.asarray([x]), jnp.asarray([y])
    _check_jac(_jac_dpie(xs, ys, p), _kap_dpie(xs, ys, p))


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, te=st.floats(0.5, 40), q=st.floats(0.1, 1.0), phi=st.floats(-4, 4), s=st.floats(0.0, 5))
def test_property_sie_curl_free(x, y, te, q, phi, s):
    if math.hypot(x, y) < 1e-3:
        return
    p = (0.0, 0.0, te, q, phi, s)
    xs, ys = jnp.asarray([x]), jnp.asarray([y])
    _check_jac(_jac_sie(xs, ys, p), _kap_sie(xs, ys, p))


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, ks=st.floats(0.01, 2), rs=st.floats(1, 300))
def test_property_nfw_curl_free(x, y, ks, rs):
    if math.hypot(x, y) < 1e-3 * rs:
        return
    p = (0.0, 0.0, ks, rs)
    xs, ys = jnp.asarray([x]), jnp.asarray([y])
    _check_jac(_jac_nfw(xs, ys, p), _kap_nfw(xs, ys, p))


def test_atan2_fast_matches_arctan2():
    rng = hrandom.rng(1)
    y = np.concatenate([rng.normal(size=20000) * 10.0 ** rng.uniform(-8, 8, 20000), [0.0, 0.0, 1.0, -1.0, 0.0, 2.0, -3.0]])
    x = np.concatenate([rng.normal(size=20000) * 10.0 ** rng.uniform(-8, 8, 20000), [0.0, 1.0, 0.0, 0.0, -1.0, 2.0, -3.0]])
    got = np.asarray(jax.jit(P.atan2_fast)(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got, np.arctan2(y, x), rtol=0, atol=1e-15)
