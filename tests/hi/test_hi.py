"""Tests of hilens_infer.hi: scaling relations, Obreschkow profile normalisation, r_d solver, projected thin disk."""
import math

from hilens_infer import random as hrandom
import hilens_infer  # noqa: F401  (x64 before any array is built)

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.optimize import brentq, minimize_scalar

from hilens_infer.errors import InputError
from hilens_infer.hi import (
    MADDOX2015,
    Q_MIN,
    HIDisk,
    MaddoxRelation,
    as_written_mass_ratio,
    disk_constants,
    h2_hi_ratio,
    hi_diameter_kpc,
    maddox_log_mhi,
    max_log_dhi_offset,
    profile_norm,
    projected_surface_density,
    sigma_hi_as_written_msun_per_kpc2,
    sigma_hi_msun_per_kpc2,
    solve_rd_kpc,
    surface_density_from_constants,
)

SIGMA_D = 1.0e6  # 1 Msun/pc^2 in Msun/kpc^2


# ---- independent numpy/scipy references ----------------------------------------------------------------
def norm_quad(r_c):
    """2 pi int x e^-x / (1 + R_c e^-1.6x) dx by adaptive quadrature, split so that quad sees every scale."""
    f = lambda x: x * np.exp(-x) / (1.0 + r_c * np.exp(-1.6 * x))  # noqa: E731
    edges = [0, 1, 2, 4, 8, 16, 32, 64, 128]
    s = sum(quad(f, a, b, epsabs=0, epsrel=1e-13, limit=200)[0] for a, b in zip(edges[:-1], edges[1:]))
    return 2 * np.pi * (s + quad(f, 128, np.inf)[0])


def ln_sigma_ref(r_kpc, r_d, log_mhi, r_c, n_ref):
    """ln of the exactly normalised profile (Msun/kpc^2), numpy."""
    x = r_kpc / r_d
    return log_mhi * np.log(10) - np.log(n_ref) - 2 * np.log(r_d) - x - np.log1p(r_c * np.exp(-1.6 * x))


def reference_roots(log_mhi, r_c, offset=0.0):
    """All roots r_d of Sigma(D/2) = 1 Msun/pc^2 from a fine log scan plus brentq (xtol ~ 1e-15 relative)."""
    n_ref = norm_quad(r_c)
    half_d = 0.5 * 10 ** (0.506 * log_mhi - 3.293 + offset)
    g = lambda lr: ln_sigma_ref(half_d, np.exp(lr), log_mhi, r_c, n_ref) - np.log(SIGMA_D)  # noqa: E731
    lr = np.linspace(np.log(half_d / 200), np.log(half_d * 100), 4001)
    gv = g(lr)
    idx = np.nonzero(np.sign(gv[:-1]) != np.sign(gv[1:]))[0]
    roots = [math.exp(brentq(g, lr[i], lr[i + 1], xtol=1e-15, rtol=1e-15, maxiter=200)) for i in idx]
    # the scan could step over a sliver of positive g next to tangency: also report the exact maximum of g
    opt = minimize_scalar(lambda v: -g(v), bounds=(lr[0], lr[-1]), method="bounded", options={"xatol": 1e-12})
    return roots, -opt.fun, half_d


# ---- scaling relations -----------------------------------------------------------------------------------
def test_wang_size_relation_values():
    # log10 D = 0.506*10 - 3.293 = 1.767
    assert float(hi_diameter_kpc(10.0)) == pytest.approx(10**1.767, rel=1e-12)
    assert float(hi_diameter_kpc(9.0, 0.06)) == pytest.approx(10 ** (0.506 * 9 - 3.293 + 0.06), rel=1e-12)
    np.testing.assert_allclose(hi_diameter_kpc(np.array([8.0, 10.0])), 10 ** (0.506 * np.array([8, 10]) - 3.293))


def test_h2_hi_ratio_values():
    assert float(h2_hi_ratio(1.0)) == pytest.approx(1 / (3.44 + 4.82), rel=1e-14)
    assert float(h2_hi_ratio(4.0)) == pytest.approx(1 / (3.44 * 4**-0.506 + 4.82 * 4**-1.054), rel=1e-14)
    assert np.all(np.diff(np.asarray(h2_hi_ratio(np.geomspace(0.01, 100, 50)))) > 0)  # more H2 at larger R_c


def test_maddox_default_relation():
    mean, sc = maddox_log_mhi(np.array([8.0, 9.0, 10.0, 7.0, 10.25, 11.5]))
    np.testing.assert_allclose(mean[:3], [9.40 - 0.712, 9.40, 9.40 + 0.276], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sc[3:], [0.30, 0.25, 0.20], atol=1e-12)
    # continuous at the break and flatter above it
    eps = 1e-9
    lo, _ = maddox_log_mhi(9.0 - eps)
    hi, _ = maddox_log_mhi(9.0 + eps)
    assert abs(float(hi - lo)) < 1e-8
    d = MADDOX2015.describe()
    assert d["verified"] is False and "Maddox" in d["source"] and d["slope_high"] < d["slope_low"]


def test_maddox_custom_relation_and_validation():
    rel = MaddoxRelation(log_mstar_break=9.5, log_mhi_at_break=9.0, slope_low=1.0, slope_high=0.0,
                         scatter_nodes_log_mstar=[9.0], scatter_nodes_dex=[0.4])
    mean, sc = maddox_log_mhi(np.array([8.5, 10.5]), rel)
    np.testing.assert_allclose(mean, [8.0, 9.0])
    np.testing.assert_allclose(sc, [0.4, 0.4])
    hash(rel)  # lists were stored as tuples
    with pytest.raises(InputError, match="scatter_nodes_dex"):
        MaddoxRelation(scatter_nodes_log_mstar=(9.0, 10.0), scatter_nodes_dex=(0.3, -0.1))
    with pytest.raises(InputError, match="increasing"):
        MaddoxRelation(scatter_nodes_log_mstar=(10.0, 9.0), scatter_nodes_dex=(0.3, 0.2))
    with pytest.raises(InputError, match="slope_low"):
        MaddoxRelation(slope_low=float("nan"))


# ---- normalisation ---------------------------------------------------------------------------------------
def test_profile_norm_vs_quad():
    rcs = np.concatenate([np.geomspace(1e-3, 100.0, 25), [0.05, 20.0]])
    got = np.asarray(profile_norm(rcs))
    ref = np.array([norm_quad(r) for r in rcs])
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=0)
    assert float(profile_norm(0.0)) == pytest.approx(2 * np.pi, rel=1e-12)  # pure exponential: 2 pi


def test_as_written_normalisation_report():
    """Print and bound (Obreschkow profile as written, with M_H) integral / M_HI over R_c in [0.05, 20]."""
    rcs = np.array([0.05, 0.1, 0.22, 0.3, 1.0, 3.0, 9.1, 20.0])
    ratio = np.asarray(as_written_mass_ratio(rcs))
    # independent check: radial quadrature of the as-written profile itself
    prof = jax.jit(sigma_hi_as_written_msun_per_kpc2)
    for rc, rr in zip(rcs[[0, 4, 7]], ratio[[0, 4, 7]]):
        f = lambda r: 2 * np.pi * r * float(prof(r, 9.0, rc, 2.0))  # noqa: E731
        direct = sum(quad(f, a, b, epsrel=1e-12, limit=200)[0] for a, b in [(0, 4), (4, 20), (20, 200)]) / 1e9
        assert direct == pytest.approx(rr, rel=1e-9)
    print("\nR_c   as-written integral / M_HI")
    for rc, rr in zip(rcs, ratio):
        print(f"{rc:6.2f}  {rr:.5f}")
    fine = np.asarray(as_written_mass_ratio(np.geomspace(0.05, 20, 2000)))
    print(f"range over R_c in [0.05, 20]: {fine.min():.5f} .. {fine.max():.5f}")
    assert 0.9855 < fine.min() < 0.9858 and 1.0009 < fine.max() < 1.0012
    # R_c -> 0 is a pure exponential with no H2: exact
    assert float(as_written_mass_ratio(1e-8)) == pytest.approx(1.0, abs=1e-6)


def test_normalised_profile_integrates_to_mhi():
    prof = jax.jit(sigma_hi_msun_per_kpc2)
    for rc in (0.05, 1.0, 20.0):
        f = lambda r: 2 * np.pi * r * float(prof(r, 9.5, rc, 3.0))  # noqa: E731
        tot = sum(quad(f, a, b, epsrel=1e-12, limit=200)[0] for a, b in [(0, 6), (6, 30), (30, 300)])
        assert tot == pytest.approx(10**9.5, rel=1e-9)


# ---- r_d solver ------------------------------------------------------------------------------------------
GRID_M = np.linspace(7.0, 11.0, 9)
GRID_RC = np.geomspace(0.05, 20.0, 12)


def test_solver_vs_brentq_grid():
    """Smaller root matches brentq on a fine scan to 1e-6 relative; NaN exactly where no root exists."""
    mm, rr = np.meshgrid(GRID_M, GRID_RC, indexing="ij")
    got = np.asarray(jax.jit(solve_rd_kpc)(mm, rr))
    worst, n_root, n_none = 0.0, 0, 0
    for i, m in enumerate(GRID_M):
        for j, rc in enumerate(GRID_RC):
            roots, gmax, half_d = reference_roots(m, rc)
            if gmax < 0:
                assert roots == [] and np.isnan(got[i, j]), (m, rc)
                n_none += 1
                continue
            assert len(roots) == 2, (m, rc, roots)
            small, large = roots
            assert small < large
            worst = max(worst, abs(got[i, j] / small - 1))
            assert got[i, j] == pytest.approx(small, rel=1e-6), (m, rc)
            # the returned root satisfies the size condition with the independent (quad) normalisation
            ln_s = ln_sigma_ref(half_d, got[i, j], m, rc, norm_quad(rc))
            assert abs(ln_s - np.log(SIGMA_D)) < 1e-9
            n_root += 1
    print(f"\nsolver vs brentq: {n_root} roots, worst relative error {worst:.2e}; {n_none} grid points have no root")
    assert n_root > 80 and n_none >= 1  # the grid must exercise both branches


def test_solver_no_root_region_and_max_offset():
    # R_c = 0.05, log M_HI = 11: the mean Wang size is beyond what the profile can reach
    assert np.isnan(float(solve_rd_kpc(11.0, 0.05)))
    roots, gmax, _ = reference_roots(11.0, 0.05)
    assert roots == [] and gmax < 0
    for m, rc in [(9.0, 0.9), (10.5, 3.0), (7.5, 0.05)]:
        off = float(max_log_dhi_offset(m, rc))
        assert np.isfinite(float(solve_rd_kpc(m, rc, off - 1e-7)))
        assert np.isnan(float(solve_rd_kpc(m, rc, off + 1e-7)))
        assert reference_roots(m, rc, off + 1e-4)[0] == []
        assert len(reference_roots(m, rc, off - 1e-4)[0]) == 2
    assert float(max_log_dhi_offset(9.0, 0.9)) == pytest.approx(0.0237, abs=5e-4)


def test_solver_jit_vmap_grad():
    m = jnp.array([8.0, 9.5, 10.2])
    rc = jnp.array([0.3, 1.0, 5.0])
    off = jnp.array([0.0, -0.1, 0.01])
    a = solve_rd_kpc(m, rc, off)
    b = jax.jit(solve_rd_kpc)(m, rc, off)
    c = jax.vmap(solve_rd_kpc)(m, rc, off)
    np.testing.assert_allclose(a, b, rtol=1e-13)
    np.testing.assert_allclose(a, c, rtol=1e-13)
    assert a.shape == (3,) and solve_rd_kpc(9.0, jnp.ones((2, 3))).shape == (2, 3)
    # implicit-function derivatives vs central differences
    p0 = np.array([9.5, 1.0, -0.05])
    grads = jax.grad(solve_rd_kpc, argnums=(0, 1, 2))(*p0)
    h = 1e-5
    for k in range(3):
        dp = np.eye(3)[k] * h
        fd = (solve_rd_kpc(*(p0 + dp)) - solve_rd_kpc(*(p0 - dp))) / (2 * h)
        assert float(grads[k]) == pytest.approx(float(fd), rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(m=st.floats(7.0, 11.0), log_rc=st.floats(np.log(0.05), np.log(20.0)), frac=st.floats(0.0, 1.0))
def test_solver_residual_property(m, log_rc, frac):
    rc = math.exp(log_rc)
    off_max = float(max_log_dhi_offset(m, rc))
    off = -0.3 + frac * (off_max - 1e-3 + 0.3)  # anywhere from -0.3 dex to just below the limit
    r_d = float(solve_rd_kpc(m, rc, off))
    assert np.isfinite(r_d) and r_d > 0
    half_d = 0.5 * 10 ** (0.506 * m - 3.293 + off)
    ln_s = ln_sigma_ref(half_d, r_d, m, rc, norm_quad(rc))
    assert abs(ln_s - np.log(SIGMA_D)) < 1e-9
    # smaller root <=> Sigma(D/2) increases with r_d there: d ln Sigma/d r_d = -(t/r_d)(2/t - 1 + 1.6 q) >= 0
    t = half_d / r_d
    q = rc * np.exp(-1.6 * t) / (1 + rc * np.exp(-1.6 * t))
    assert 2 / t - 1 + 1.6 * q < 0 and t > 2


# ---- projected disk ----------------------------------------------------------------------------------------
_psd = jax.jit(projected_surface_density)


def grid_mass(inc_deg, pa_deg, r_c, r_d=1.0, mass=2.5, x0=0.37, y0=-0.21, half=20.0, hfac=0.4, aligned=False):
    """Sky integral of the projected disk by the midpoint rule, Richardson-extrapolated over two grids.

    Grid: +-half*r_d around the centre, which sits at a pixel centre; pixel hfac*q*r_d (x and y), or, with
    ``aligned`` (PA a multiple of 90 deg), hfac*q*r_d across and hfac*r_d along the major axis. Error budget:
    the tail beyond 20 r_d holds < 5e-8 of the mass; the midpoint-rule error is dominated by the cusp of the
    profile at the centre and scales exactly as h^3 at fixed sub-pixel geometry (measured: 1e-3 .. 4e-6
    at h = 0.4 q r_d, 8x less at h/2), so (8 I(h/2) - I(h))/7 removes it, leaving < 3e-7 in all cases
    measured. Returns (integral, density on the finer grid).
    """
    q = max(math.cos(math.radians(inc_deg)), Q_MIN)

    def integ(hx, hy):
        nx, ny = int(math.ceil(half * r_d / hx)), int(math.ceil(half * r_d / hy))
        xx, yy = jnp.meshgrid((np.arange(-nx, nx) + 0.5) * hx + x0, (np.arange(-ny, ny) + 0.5) * hy + y0)
        s = _psd(xx, yy, x0, y0, r_d, r_c, mass, math.radians(inc_deg), math.radians(pa_deg))
        return float(jnp.sum(s)) * hx * hy, s

    h_minor = hfac * q * r_d
    h_major = hfac * r_d if aligned else h_minor
    hx, hy = (h_minor, h_major) if (aligned and round(pa_deg / 90.0) % 2 == 0) else (h_major, h_minor)
    coarse, _ = integ(hx, hy)
    fine, s = integ(hx / 2, hy / 2)
    return (8 * fine - coarse) / 7, s


@pytest.mark.parametrize("inc_deg,pa_deg,r_c,hfac,aligned", [
    (0, 0, 1.0, 0.4, False), (45, 30, 0.05, 0.4, False), (30, 0, 0.135, 0.4, False), (70, 123, 20.0, 0.4, False),
    (85, 200, 3.0, 0.4, False), (90, 0, 1.0, 0.4, True), (90, 90, 1.0, 0.4, True), (90, 57, 0.5, 0.8, False)])
def test_projected_disk_integrates_to_mass(inc_deg, pa_deg, r_c, hfac, aligned):
    """Sky integral = mass to 1e-6 (grid error budget in :func:`grid_mass`); positive and finite."""
    tot, s = grid_mass(inc_deg, pa_deg, r_c, hfac=hfac, aligned=aligned)
    assert tot == pytest.approx(2.5, rel=1e-6)
    assert bool(jnp.all(s > 0)) and bool(jnp.all(jnp.isfinite(s)))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inc=st.floats(0.0, 80.0), pa=st.floats(0.0, 360.0), log_rc=st.floats(np.log(0.05), np.log(20.0)),
       r_d=st.floats(0.3, 3.0), mass=st.floats(1e-3, 1e12), x0=st.floats(-5, 5), y0=st.floats(-5, 5))
def test_projected_mass_and_positivity_property(inc, pa, log_rc, r_d, mass, x0, y0):
    tot, s = grid_mass(inc, pa, math.exp(log_rc), r_d=r_d, mass=mass, x0=x0, y0=y0)
    assert tot == pytest.approx(mass, rel=1e-6)
    assert bool(jnp.all(s > 0)) and bool(jnp.all(jnp.isfinite(s)))


def _moments(inc_deg, pa_deg):
    q = max(math.cos(math.radians(inc_deg)), Q_MIN)
    h = min(0.5 * q, 0.1)
    ax = (np.arange(int(round(40 / h))) + 0.5) * h - 20
    xx, yy = np.meshgrid(ax, ax)
    s = np.asarray(_psd(xx, yy, 0.0, 0.0, 1.0, 1.0, 1.0, math.radians(inc_deg), math.radians(pa_deg)))
    w = s / s.sum()
    return (w * xx * xx).sum(), (w * yy * yy).sum(), (w * xx * yy).sum(), q


def test_pa_convention_second_moments():
    # PA = 0: major axis North-South (y); PA = 90: East-West (x); ratio of moments = 1/q^2
    mxx, myy, mxy, q = _moments(60, 0)
    assert myy / mxx == pytest.approx(1 / q**2, rel=1e-4) and abs(mxy) < 1e-10 * myy
    mxx, myy, mxy, q = _moments(60, 90)
    assert mxx / myy == pytest.approx(1 / q**2, rel=1e-4) and abs(mxy) < 1e-10 * mxx
    # PA = 30 (East of North): the major-axis eigenvector is (sin 30, cos 30) in (x, y)
    mxx, myy, mxy, q = _moments(60, 30)
    evals, evecs = np.linalg.eigh(np.array([[mxx, mxy], [mxy, myy]]))
    major = evecs[:, 1] * np.sign(evecs[1, 1])
    np.testing.assert_allclose(major, [0.5, math.sqrt(3) / 2], atol=1e-6)
    assert evals[1] / evals[0] == pytest.approx(1 / q**2, rel=1e-4)
    # PA and PA + 180 deg give the same disk
    pts = np.array([[0.7, -1.3], [2.0, 0.4]])
    a = _psd(pts[:, 0], pts[:, 1], 0.1, 0.2, 1.0, 1.0, 1.0, 0.9, 0.4)
    b = _psd(pts[:, 0], pts[:, 1], 0.1, 0.2, 1.0, 1.0, 1.0, 0.9, 0.4 + np.pi)
    np.testing.assert_allclose(a, b, rtol=1e-13)


def test_centre_and_axes_match_face_on_profile():
    disk = HIDisk(log_mhi=9.7, r_c=1.5, inc_deg=60.0, pa_deg=20.0)
    kpa = 4.6  # kpc per arcsec
    args = disk.surface_density_args(kpa, x0_arcsec=1.0, y0_arcsec=-2.0)
    x0, y0, r_d_as, r_c, mass, inc, pa = args
    cos_i = math.cos(math.radians(60.0))
    face_centre = float(sigma_hi_msun_per_kpc2(0.0, 9.7, 1.5, disk.r_d_kpc())) * kpa**2  # Msun / arcsec^2
    assert float(projected_surface_density(x0, y0, *args)) == pytest.approx(face_centre / cos_i, rel=1e-12)
    # 0.8 arcsec along the major axis is 0.8 arcsec in the disk; along the minor axis it is 0.8 / cos i
    d = 0.8
    e_maj = np.array([math.sin(pa), math.cos(pa)])
    e_min = np.array([math.cos(pa), -math.sin(pa)])
    for e, r_as in [(e_maj, d), (e_min, d / cos_i)]:
        val = float(projected_surface_density(x0 + d * e[0], y0 + d * e[1], *args))
        ref = float(sigma_hi_msun_per_kpc2(r_as * kpa, 9.7, 1.5, disk.r_d_kpc())) * kpa**2 / cos_i
        assert val == pytest.approx(ref, rel=1e-12)
    # edge on: axis ratio floored at Q_MIN
    edge = HIDisk(log_mhi=9.7, r_c=1.5, inc_deg=90.0).surface_density_args(kpa)
    assert float(projected_surface_density(0.0, 0.0, *edge)) == pytest.approx(face_centre / Q_MIN, rel=1e-12)


def test_constants_path_and_shapes():
    c = disk_constants(0.0, 0.0, 1.2, 0.8, 3.0, 0.5, 1.0)
    x = jnp.linspace(-3, 3, 7)[:, None]
    y = jnp.linspace(-2, 2, 5)[None, :]
    a = surface_density_from_constants(x, y, c)
    b = projected_surface_density(x, y, 0.0, 0.0, 1.2, 0.8, 3.0, 0.5, 1.0)
    assert a.shape == (7, 5)
    np.testing.assert_allclose(a, b, rtol=0)
    g = jax.grad(lambda x0: projected_surface_density(0.0, 0.0, x0, 0.0, 1.0, 1.0, 1.0, 0.3, 0.2))(0.0)
    assert np.isfinite(float(g))  # no NaN gradient at the cusp


# ---- HIDisk ----------------------------------------------------------------------------------------------
def test_hidisk_values():
    d = HIDisk(log_mhi=9.0, r_c=1.0, inc_deg=30.0, pa_deg=10.0, log_dhi_offset=-0.02)
    assert d.r_d_kpc() == pytest.approx(float(solve_rd_kpc(9.0, 1.0, -0.02)), rel=1e-14)
    assert d.dhi_kpc() == pytest.approx(10 ** (0.506 * 9 - 3.293 - 0.02), rel=1e-12)
    args = d.surface_density_args(5.0, 1.0, 2.0, mass=7.0)
    assert args == pytest.approx((1.0, 2.0, d.r_d_kpc() / 5.0, 1.0, 7.0, math.radians(30), math.radians(10)))
    assert d.surface_density_args(5.0)[4] == pytest.approx(1e9)
    assert d.describe()["r_d_kpc"] == d.r_d_kpc()


@pytest.mark.parametrize("kwargs,name", [
    (dict(log_mhi=float("nan")), "log_mhi"), (dict(log_mhi=3.0), "log_mhi"), (dict(log_mhi=13.5), "log_mhi"),
    (dict(log_mhi=float("inf")), "log_mhi"), (dict(log_mhi=9, r_c=0.0), "r_c"), (dict(log_mhi=9, r_c=-1.0), "r_c"),
    (dict(log_mhi=9, r_c=float("nan")), "r_c"), (dict(log_mhi=9, r_c=float("inf")), "r_c"),
    (dict(log_mhi=9, inc_deg=-1.0), "inc_deg"), (dict(log_mhi=9, inc_deg=90.5), "inc_deg"),
    (dict(log_mhi=9, pa_deg=float("inf")), "pa_deg"), (dict(log_mhi=9, log_dhi_offset=2.0), "log_dhi_offset"),
    (dict(log_mhi=9, r_c=1.0, log_dhi_offset=0.2), "log_dhi_offset"), (dict(log_mhi=11, r_c=0.05), "log_dhi_offset"),
    (dict(log_mhi="abc"), "log_mhi"),
])
def test_hidisk_bad_inputs(kwargs, name):
    with pytest.raises(InputError, match=name) as exc:
        HIDisk(**kwargs)
    msg = str(exc.value)
    assert ("must lie in" in msg) or ("finite" in msg) or ("<=" in msg)


def test_hidisk_bad_args():
    d = HIDisk(log_mhi=9.0)
    with pytest.raises(InputError, match="kpc_per_arcsec"):
        d.surface_density_args(0.0)
    with pytest.raises(InputError, match="mass"):
        d.surface_density_args(5.0, mass=-1.0)
    with pytest.raises(InputError, match="x0_arcsec"):
        d.surface_density_args(5.0, x0_arcsec=float("nan"))


def test_numpy_rd_solver_is_the_jax_solver():
    """solve_rd_kpc_numpy (the simulations' per-draw set-up, no compile) runs the same steps as the jitted
    solve_rd_kpc: the two agree to 1e-12 (they differ only by the libraries' exp/log rounding, ~1e-13 measured;
    1e-7 next to the tangent case, where the root is ill-conditioned), NaN exactly where no root exists, including
    offsets at and just past the tangent case."""
    from hilens_infer.hi import solve_rd_kpc_numpy

    rng = hrandom.rng(5)
    lm = np.concatenate([rng.uniform(7.0, 11.5, 3000), np.full(6, 9.0)])
    rc = np.concatenate([np.exp(rng.normal(-0.1, 0.6, 3000)), np.full(6, 0.9)])
    lim = float(max_log_dhi_offset(9.0, 0.9))
    off = np.concatenate([rng.normal(0.0, 0.06, 3000), lim + np.array([-1e-3, -1e-9, 0.0, 1e-9, 1e-3, 0.2])])
    want = np.asarray(solve_rd_kpc(lm, rc, off))
    got = solve_rd_kpc_numpy(lm, rc, off)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and got.shape == want.shape
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.isnan(want).sum() > 500 and np.isfinite(want).sum() > 1500  # both branches are exercised
    rel = np.abs(got / want - 1.0)
    ok = np.isfinite(want)
    assert np.max(rel[:3000][ok[:3000]]) < 1e-12
    # at the tangent (double root) t moves by sqrt(d ln K): 1e-16 of rounding in ln K moves r_d by ~1e-8
    assert np.max(rel[3000:][ok[3000:]]) < 1e-7
    # broadcasting and scalars as the JAX solver
    assert solve_rd_kpc_numpy(9.5, 0.9).shape == ()
    assert solve_rd_kpc_numpy(np.array([9.0, 10.0]), 0.9).shape == (2,)
