"""Pure JAX lens kernels: point mass, SIS, SIE (+core), NFW, dPIE, external shear, mass sheet.

Conventions (docs/architecture.md):

* every function takes image-plane positions ``x, y`` (arcsec, any broadcastable shapes) and the
  profile parameters (arcsec, radians or dimensionless; any of them may be JAX arrays that broadcast
  against the positions, e.g. shape ``(n_comp, 1)`` against points of shape ``(1, n_pts)``);
* deflections ``<name>_deflection -> (ax, ay)`` are in arcsec for D_LS/D_S = 1 (strengths such as
  ``theta_e``, ``kappa_s`` and ``b0`` are quoted for D_LS/D_S = 1); potentials in arcsec^2;
  convergences dimensionless;
* the orientation ``phi_rad`` is the direction of the major axis of the mass, counter-clockwise from
  the +x axis towards the +y axis *of the same frame as x, y* (in the internal frame, x East and
  y North, a major axis at position angle PA East of North has phi = pi/2 - PA);
* everything is jit/vmap/grad-able: no Python branching on values; special points (centres, q = 1,
  x = 1 for the NFW, eps = 0 for the dPIE) are handled with ``jnp.where`` on safe arguments, so no
  NaN appears in values or forward-mode derivatives away from genuine singularities.

Sign convention: the deflection is alpha = grad psi in the lens equation beta = theta - (D_LS/D_S) alpha
(METHOD.md), so for a mass centred at theta_0 it points from theta_0 towards the ray, e.g. the SIS
alpha = theta_e (theta - theta_0)/|theta - theta_0|; the ray traced back to the source plane lands
closer to the mass.

Point-wise autodiff helpers (:func:`deflection_jacobian`, :func:`hessian`,
:func:`convergence_from_deflection`, :func:`shear_from_deflection`,
:func:`magnification_from_deflection`) work with any deflection function, including whole lens
models (``lens.deflection_arcsec``).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..constants import ARCSEC_PER_RAD, C_KMS

__all__ = [
    "DPIE_CIRCULAR_EPS",
    "point_mass_deflection", "point_mass_potential", "point_mass_convergence",
    "sis_deflection", "sis_potential", "sis_convergence",
    "sie_deflection", "sie_potential", "sie_convergence",
    "nfw_deflection", "nfw_potential", "nfw_convergence",
    "shear_deflection", "shear_potential", "shear_convergence",
    "sheet_deflection", "sheet_potential", "sheet_convergence",
    "dpie_deflection", "dpie_deflection_elliptical", "dpie_deflection_circular",
    "dpie_potential", "dpie_convergence", "dpie_b0_arcsec", "dpie_v_disp_kms",
    "dpie_eps_from_lenstool", "dpie_lenstool_from_eps", "dpie_prepare", "dpie_deflection_prepared",
    "atan2_fast", "deflection_jacobian", "hessian", "convergence_from_deflection", "shear_from_deflection",
    "inverse_magnification_from_deflection", "magnification_from_deflection",
]

#: Lenstool switches profil 81 to the circular formula when eps <= this (Lenstool e_grad.c, case 81)
DPIE_CIRCULAR_EPS = 2e-4

# below this sqrt(1 - q^2) the SIE uses a series in (1 - q^2) (exact to < 1e-20 relative)
_SIE_SERIES_E = 1e-2
# below this |1 - x^2| the NFW uses a series in (1 - x^2) (exact to < 1e-21 relative)
_NFW_SERIES_W = 1e-3
# the elliptical dPIE kernel clamps eps to at least this (its 1/sqrt(eps) form is exact to ~1e-11 there)
_DPIE_EPS_FLOOR = 1e-10


def _f(v):
    return jnp.asarray(v, dtype=jnp.float64)


# Cephes atan rational approximation, |x| <= 0.66, relative error ~1 ulp in double
# (S. L. Moshier, Methods and Programs for Mathematical Functions, 1989; Cephes atan.c)
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)


def _atan_small(t):
    """atan(t) for |t| <= 0.66 (Cephes rational approximation), branch-free and vectorisable."""
    z = t * t
    p = (((_ATAN_P[0] * z + _ATAN_P[1]) * z + _ATAN_P[2]) * z + _ATAN_P[3]) * z + _ATAN_P[4]
    q = ((((z + _ATAN_Q[0]) * z + _ATAN_Q[1]) * z + _ATAN_Q[2]) * z + _ATAN_Q[3]) * z + _ATAN_Q[4]
    return t + t * z * p / q


def atan2_fast(y, x):
    """atan2(y, x) in (-pi, pi] to ~2 ulp, built from vectorisable arithmetic (XLA's CPU atan2 is scalar, ~10x slower).

    Octant reduction to t = min/max in [0, 1], then atan(t) = pi/4 + atan((t-1)/(t+1)) for t > 0.66
    (Cephes atan.c reduction); atan2(0, 0) = 0. Differentiable (derivative of the rational form).
    """
    ax_ = jnp.abs(x)
    ay_ = jnp.abs(y)
    swap = ay_ > ax_
    num = jnp.where(swap, ax_, ay_)
    den = jnp.where(swap, ay_, ax_)
    t = num / jnp.where(den > 0, den, 1.0)
    big = t > 0.66
    r = jnp.where(big, 0.25 * math.pi, 0.0) + _atan_small(jnp.where(big, (t - 1.0) / (t + 1.0), t))
    r = jnp.where(swap, 0.5 * math.pi - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _offsets(x, y, x0, y0):
    return _f(x) - _f(x0), _f(y) - _f(y0)


def _to_principal(dx, dy, phi_rad):
    """Rotate offsets into the frame whose +x axis is the major axis at angle phi (ccw from +x)."""
    c = jnp.cos(_f(phi_rad))
    s = jnp.sin(_f(phi_rad))
    return dx * c + dy * s, -dx * s + dy * c, c, s


def _from_principal(ax, ay, c, s):
    """Rotate a vector from the principal frame back to the input frame."""
    return ax * c - ay * s, ax * s + ay * c


# =============================================================================================
# point mass
# =============================================================================================
def point_mass_deflection(x, y, x0, y0, theta_e):
    """Point-mass deflection alpha = theta_e^2 (x - x0, y - y0) / r^2 in arcsec (0 at the centre).

    Schneider, Ehlers & Falco 1992 (SEF), Ch. 8 (point-mass lens). ``theta_e`` is the Einstein radius (arcsec) for D_LS/D_S = 1.
    """
    dx, dy = _offsets(x, y, x0, y0)
    r2 = dx * dx + dy * dy
    ok = r2 > 0
    f = jnp.where(ok, _f(theta_e) ** 2 / jnp.where(ok, r2, 1.0), 0.0)
    return f * dx, f * dy


def point_mass_potential(x, y, x0, y0, theta_e):
    """Point-mass potential psi = theta_e^2 ln(r / 1 arcsec) in arcsec^2 (-inf at the centre).

    SEF 1992, Ch. 8 (gradient gives :func:`point_mass_deflection`).
    """
    dx, dy = _offsets(x, y, x0, y0)
    return 0.5 * _f(theta_e) ** 2 * jnp.log(dx * dx + dy * dy)


def point_mass_convergence(x, y, x0, y0, theta_e):
    """Convergence of a point mass: 0 everywhere except the centre (a delta function of mass pi theta_e^2)."""
    dx, dy = _offsets(x, y, x0, y0)
    return jnp.zeros(jnp.broadcast_shapes(dx.shape, dy.shape, jnp.shape(theta_e)))


# =============================================================================================
# singular isothermal sphere
# =============================================================================================
def sis_deflection(x, y, x0, y0, theta_e):
    """SIS deflection alpha = theta_e (x - x0, y - y0) / r in arcsec (|alpha| = theta_e; 0 at the centre).

    SEF 1992, Ch. 8 (singular isothermal sphere).
    """
    dx, dy = _offsets(x, y, x0, y0)
    r2 = dx * dx + dy * dy
    ok = r2 > 0
    f = jnp.where(ok, _f(theta_e) / jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    return f * dx, f * dy


def sis_potential(x, y, x0, y0, theta_e):
    """SIS potential psi = theta_e r in arcsec^2 (SEF 1992, Ch. 8)."""
    dx, dy = _offsets(x, y, x0, y0)
    return _f(theta_e) * jnp.sqrt(dx * dx + dy * dy)


def sis_convergence(x, y, x0, y0, theta_e):
    """SIS convergence kappa = theta_e / (2 r) (SEF 1992, Ch. 8; inf at the centre)."""
    dx, dy = _offsets(x, y, x0, y0)
    return 0.5 * _f(theta_e) / jnp.sqrt(dx * dx + dy * dy)


# =============================================================================================
# (softened) isothermal ellipse, Keeton's form
# =============================================================================================
def _atan_ratio(e2, z):
    """atan(e z) / e with e^2 = e2 >= 0, exact also at e = 0 (series in e2 z^2 for e < 1e-2, where |z| <~ 1)."""
    small = jnp.abs(e2) < _SIE_SERIES_E**2
    es = jnp.sqrt(jnp.where(small, 0.25, e2))
    t = e2 * z * z
    series = z * (1.0 - t * (1.0 / 3.0 - t * (1.0 / 5.0 - t * (1.0 / 7.0 - t / 9.0))))
    return jnp.where(small, series, jnp.arctan(es * z) / es)


def _atanh_ratio(e2, z):
    """atanh(e z) / e with e^2 = e2 >= 0, exact also at e = 0 (series in e2 z^2 for e < 1e-2, where |z| <= 1)."""
    small = jnp.abs(e2) < _SIE_SERIES_E**2
    es = jnp.sqrt(jnp.where(small, 0.25, e2))
    t = e2 * z * z
    series = z * (1.0 + t * (1.0 / 3.0 + t * (1.0 / 5.0 + t * (1.0 / 7.0 + t / 9.0))))
    return jnp.where(small, series, jnp.arctanh(es * z) / es)


def _sie_keeton_deflection(x, y, amp, q, s):
    """Softened isothermal ellipse in its principal frame, Keeton's parametrisation.

    kappa = amp / (2 q sqrt(s^2 + x^2 + y^2/q^2)) (major axis along x), deflection
    amp / sqrt(1-q^2) * (atan(sqrt(1-q^2) x / (psi + s)), atanh(sqrt(1-q^2) y / (psi + q^2 s))),
    psi = sqrt(q^2 (s^2 + x^2) + y^2) (Keeton 2001, astro-ph/0102341, Sec. 3.1; Keeton & Kochanek 1998).
    """
    e2 = 1.0 - q * q  # q <= 1; the series branch also covers |e2| < 1e-4 smoothly (exact derivatives at q = 1)
    psi = jnp.sqrt(q * q * (s * s + x * x) + y * y)
    den_x = psi + s
    den_y = psi + q * q * s
    # both denominators vanish only at the centre of a singular profile, where the deflection is 0
    zx = x / jnp.where(den_x > 0, den_x, 1.0)
    zy = y / jnp.where(den_y > 0, den_y, 1.0)
    return amp * _atan_ratio(e2, zx), amp * _atanh_ratio(e2, zy), psi


def _sie_keeton_potential(x, y, amp, q, s):
    """Potential of :func:`_sie_keeton_deflection`, 0 at the centre (Keeton 2001, Sec. 3.1, softened SIE potential).

    psi_lens = x ax + y ay - amp s ln sqrt((psi + s)^2 + (1 - q^2) x^2) + amp s ln((1 + q) s).
    """
    ax, ay, psi = _sie_keeton_deflection(x, y, amp, q, s)
    has_core = s > 0
    ss = jnp.where(has_core, s, 1.0)
    core_term = amp * ss * (0.5 * jnp.log((psi + ss) ** 2 + (1.0 - q * q) * x * x) - jnp.log((1.0 + q) * ss))
    return x * ax + y * ay - jnp.where(has_core, core_term, 0.0)


# =============================================================================================
# SIE with optional core (theta_e normalised as in Kormann, Schneider & Bartelmann 1994)
# =============================================================================================
def _sie_keeton_params(theta_e, q, s_arcsec):
    q = _f(q)
    sq = jnp.sqrt(q)
    # kappa = theta_e / (2 sqrt(s^2 + q x^2 + y^2/q)) == Keeton's form with amp = theta_e sqrt(q), s_K = s/sqrt(q)
    return _f(theta_e) * sq, q, _f(s_arcsec) / sq


def sie_deflection(x, y, x0, y0, theta_e, q, phi_rad, s_arcsec=0.0):
    """Deflection (arcsec) of an isothermal ellipse with core s (arcsec), axis ratio 0 < q <= 1, major axis at phi.

    Convergence kappa = theta_e / (2 sqrt(s^2 + q x'^2 + y'^2 / q)) in the principal frame (x' along
    the major axis): theta_e is the equivalent-area Einstein radius of the singular case (Kormann,
    Schneider & Bartelmann 1994, A&A 284, 285, Sec. 3 normalisation with f = q), so q = 1 gives the SIS (or
    cored isothermal sphere) with the same theta_e. Closed form: Keeton 2001 (astro-ph/0102341) Sec. 3.1;
    exact at q = 1 through a series in (1 - q^2).
    """
    dx, dy = _offsets(x, y, x0, y0)
    xr, yr, c, s = _to_principal(dx, dy, phi_rad)
    amp, qq, sk = _sie_keeton_params(theta_e, q, s_arcsec)
    ax, ay, _ = _sie_keeton_deflection(xr, yr, amp, qq, sk)
    return _from_principal(ax, ay, c, s)


def sie_potential(x, y, x0, y0, theta_e, q, phi_rad, s_arcsec=0.0):
    """Potential (arcsec^2, 0 at the centre) of :func:`sie_deflection` (Keeton 2001, Sec. 3.1)."""
    dx, dy = _offsets(x, y, x0, y0)
    xr, yr, _, _ = _to_principal(dx, dy, phi_rad)
    amp, qq, sk = _sie_keeton_params(theta_e, q, s_arcsec)
    return _sie_keeton_potential(xr, yr, amp, qq, sk)


def sie_convergence(x, y, x0, y0, theta_e, q, phi_rad, s_arcsec=0.0):
    """Convergence theta_e / (2 sqrt(s^2 + q x'^2 + y'^2/q)) of :func:`sie_deflection` (Kormann et al. 1994, Sec. 3)."""
    dx, dy = _offsets(x, y, x0, y0)
    xr, yr, _, _ = _to_principal(dx, dy, phi_rad)
    q = _f(q)
    return 0.5 * _f(theta_e) / jnp.sqrt(_f(s_arcsec) ** 2 + q * xr * xr + yr * yr / q)


# =============================================================================================
# spherical NFW
# =============================================================================================
def _nfw_series_F(w):
    # F = sum_n w^n / (2n + 1) with w = 1 - x^2 (Taylor series of atanh(u)/u, u^2 = w)
    return 1.0 + w * (1.0 / 3 + w * (1.0 / 5 + w * (1.0 / 7 + w * (1.0 / 9 + w * (1.0 / 11 + w / 13)))))


def _nfw_series_Fm1_over_w(w):
    return 1.0 / 3 + w * (1.0 / 5 + w * (1.0 / 7 + w * (1.0 / 9 + w * (1.0 / 11 + w / 13))))


def _nfw_functions(xs):
    """(F, (F - 1)/(1 - x^2), h, g) of the dimensionless radius x > 0, stable everywhere.

    F(x) = atanh(sqrt(1-x^2))/sqrt(1-x^2) (x < 1), atan(sqrt(x^2-1))/sqrt(x^2-1) (x > 1), 1 at x = 1;
    h(x) = ln(x/2) + F(x) (deflection), g(x) = ln^2(x/2) - (1 - x^2) F(x)^2 (potential)
    (Golse & Kneib 2002, A&A 390, 821, Sec. 2, Eqs. 4-6; Bartelmann 1996, A&A 313, 697).
    """
    w = 1.0 - xs * xs
    near = jnp.abs(w) < _NFW_SERIES_W
    inner = w >= _NFW_SERIES_W
    outer = w <= -_NFW_SERIES_W
    # x < 1 with arctanh(u) = ln((1+u)/x), rearranged to avoid cancellation as x -> 0
    wi = jnp.where(inner, w, 0.5)
    xi = jnp.where(inner, xs, math.sqrt(0.5))
    u = jnp.sqrt(wi)
    L = jnp.log((1.0 + u) / xi)
    F_in = L / u
    lg = jnp.log1p(-xi * xi / (2.0 * (1.0 + u)))          # ln((1 + u)/2)
    h_in = (jnp.log(2.0 / xi) * xi * xi / (1.0 + u) + lg) / u
    g_in = lg * jnp.log(xi * xi / (2.0 * (1.0 + u)))       # ln^2(x/2) - L^2, factorised
    # x > 1
    wo = jnp.where(outer, w, -0.5)
    xo = jnp.where(outer, xs, math.sqrt(1.5))
    v = jnp.sqrt(-wo)
    at = jnp.arctan(v)
    F_out = at / v
    h_out = jnp.log(xo / 2.0) + F_out
    g_out = jnp.log(xo / 2.0) ** 2 + at * at
    # |1 - x^2| < 1e-3
    wn = jnp.where(near, w, 0.0)
    xn = jnp.where(near, xs, 1.0)
    F_n = _nfw_series_F(wn)
    h_n = jnp.log(xn / 2.0) + F_n
    g_n = jnp.log(xn / 2.0) ** 2 - wn * F_n * F_n

    F = jnp.where(inner, F_in, jnp.where(outer, F_out, F_n))
    Fm1w = jnp.where(near, _nfw_series_Fm1_over_w(wn), (F - 1.0) / jnp.where(near, 1.0, w))
    h = jnp.where(inner, h_in, jnp.where(outer, h_out, h_n))
    g = jnp.where(inner, g_in, jnp.where(outer, g_out, g_n))
    return F, Fm1w, h, g


def _nfw_radius(x, y, x0, y0, r_s_arcsec):
    dx, dy = _offsets(x, y, x0, y0)
    r2 = dx * dx + dy * dy
    ok = r2 > 0
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    rs = _f(r_s_arcsec)
    return dx, dy, r, ok, rs, r / rs


def nfw_deflection(x, y, x0, y0, kappa_s, r_s_arcsec):
    """Spherical NFW deflection alpha = 4 kappa_s r_s h(r/r_s) / (r/r_s) (radial), arcsec; 0 at the centre.

    h(x) = ln(x/2) + F(x) (Golse & Kneib 2002, Eq. 6a; Bartelmann 1996); kappa_s = rho_s r_s / Sigma_cr
    for D_LS/D_S = 1, r_s in arcsec. Safe at r = r_s (series in 1 - x^2).
    """
    dx, dy, r, ok, rs, xs = _nfw_radius(x, y, x0, y0, r_s_arcsec)
    _, _, h, _ = _nfw_functions(xs)
    f = jnp.where(ok, 4.0 * _f(kappa_s) * rs * rs * h / (r * r), 0.0)
    return f * dx, f * dy


def nfw_potential(x, y, x0, y0, kappa_s, r_s_arcsec):
    """Spherical NFW potential psi = 2 kappa_s r_s^2 g(r/r_s) in arcsec^2, 0 at the centre (Golse & Kneib 2002, Sec. 2)."""
    dx, dy, r, ok, rs, xs = _nfw_radius(x, y, x0, y0, r_s_arcsec)
    _, _, _, g = _nfw_functions(xs)
    return jnp.where(ok, 2.0 * _f(kappa_s) * rs * rs * g, 0.0)


def nfw_convergence(x, y, x0, y0, kappa_s, r_s_arcsec):
    """Spherical NFW convergence kappa = 2 kappa_s (1 - F(x)) / (x^2 - 1), x = r/r_s (Golse & Kneib 2002, Eq. 6b).

    Equals 2 kappa_s / 3 at r = r_s; inf at the centre.
    """
    dx, dy, r, ok, rs, xs = _nfw_radius(x, y, x0, y0, r_s_arcsec)
    _, Fm1w, _, _ = _nfw_functions(xs)
    return jnp.where(ok, 2.0 * _f(kappa_s) * Fm1w, jnp.inf)


# =============================================================================================
# external shear and mass sheet
# =============================================================================================
def shear_deflection(x, y, x0, y0, gamma1, gamma2):
    """External-shear deflection (gamma1 dx + gamma2 dy, gamma2 dx - gamma1 dy) in arcsec about (x0, y0).

    Gradient of psi = (gamma1 (dx^2 - dy^2) + 2 gamma2 dx dy) / 2 (Kovner 1987; Keeton 2001, Sec. 2).
    gamma1 + i gamma2 = gamma exp(2 i phi) with phi the direction (ccw from +x) along which images are stretched.
    """
    dx, dy = _offsets(x, y, x0, y0)
    g1 = _f(gamma1)
    g2 = _f(gamma2)
    return g1 * dx + g2 * dy, g2 * dx - g1 * dy


def shear_potential(x, y, x0, y0, gamma1, gamma2):
    """External-shear potential (gamma1 (dx^2 - dy^2) + 2 gamma2 dx dy) / 2 in arcsec^2 (Keeton 2001, Sec. 2)."""
    dx, dy = _offsets(x, y, x0, y0)
    return 0.5 * (_f(gamma1) * (dx * dx - dy * dy) + 2.0 * _f(gamma2) * dx * dy)


def shear_convergence(x, y, x0, y0, gamma1, gamma2):
    """Convergence of an external shear: 0."""
    dx, dy = _offsets(x, y, x0, y0)
    return jnp.zeros(jnp.broadcast_shapes(dx.shape, dy.shape, jnp.shape(gamma1), jnp.shape(gamma2)))


def sheet_deflection(x, y, x0, y0, kappa):
    """Uniform mass sheet deflection alpha = kappa (dx, dy) in arcsec (psi = kappa r^2 / 2; Falco, Gorenstein & Shapiro 1985)."""
    dx, dy = _offsets(x, y, x0, y0)
    k = _f(kappa)
    return k * dx, k * dy


def sheet_potential(x, y, x0, y0, kappa):
    """Mass-sheet potential kappa r^2 / 2 in arcsec^2 (Falco, Gorenstein & Shapiro 1985)."""
    dx, dy = _offsets(x, y, x0, y0)
    return 0.5 * _f(kappa) * (dx * dx + dy * dy)


def sheet_convergence(x, y, x0, y0, kappa):
    """Mass-sheet convergence: kappa everywhere."""
    dx, dy = _offsets(x, y, x0, y0)
    return jnp.broadcast_to(_f(kappa), jnp.broadcast_shapes(dx.shape, dy.shape, jnp.shape(kappa)))


# =============================================================================================
# dPIE (Lenstool profil 81)
# =============================================================================================
def dpie_b0_arcsec(v_disp_kms):
    """Lenstool's dPIE strength b0 = 6 pi (sigma / c)^2 in arcsec (Lenstool set_lens; Eliasdottir et al. 2007, arXiv:0710.5636, App. A).

    ``v_disp_kms`` is Lenstool's ``v_disp`` (km/s). Works on floats, NumPy and JAX arrays.
    """
    return 6.0 * math.pi * (v_disp_kms / C_KMS) ** 2 * ARCSEC_PER_RAD


def dpie_v_disp_kms(b0_arcsec):
    """Inverse of :func:`dpie_b0_arcsec`: sigma = c sqrt(b0 / (6 pi)) in km/s (b0 in arcsec)."""
    return C_KMS * (b0_arcsec / (6.0 * math.pi * ARCSEC_PER_RAD)) ** 0.5


def dpie_eps_from_lenstool(e):
    """Kassiola & Kovner eps = (a-b)/(a+b) from Lenstool's mass ellipticity e = (a^2-b^2)/(a^2+b^2).

    eps = (1 - sqrt(1 - e^2)) / e (Lenstool set_lens, epot for profil 81), evaluated as the equal,
    cancellation-free e / (1 + sqrt(1 - e^2)), which is 0 at e = 0. ``e`` in [0, 1).
    """
    return e / (1.0 + (1.0 - e * e) ** 0.5)


def dpie_lenstool_from_eps(eps):
    """Inverse of :func:`dpie_eps_from_lenstool`: e = 2 eps / (1 + eps^2)."""
    return 2.0 * eps / (1.0 + eps * eps)


def dpie_prepare(x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec):
    """Per-component constants of the elliptical dPIE kernel (arrays of any common shape), as a dict.

    Used by :func:`dpie_deflection_prepared` so that a stack of components pays the trigonometry
    and square roots of its parameters once, not once per point. ``eps`` is clamped to >= 1e-10.
    """
    e = jnp.maximum(_f(eps), _DPIE_EPS_FLOOR)
    a = _f(a_arcsec)
    s = _f(s_arcsec)
    phi = _f(phi_rad)
    sqe = jnp.sqrt(e)
    cx1 = (1.0 - e) / (1.0 + e)
    return {
        "x0": _f(x0), "y0": _f(y0), "cos": jnp.cos(phi), "sin": jnp.sin(phi),
        "cx1": cx1, "icx1": 1.0 / cx1, "ixro": 1.0 / (1.0 + e) ** 2, "iyro": 1.0 / (1.0 - e) ** 2,
        "tsqe": 2.0 * sqe, "da": 2.0 * a * sqe, "ds": 2.0 * s * sqe, "a2": a * a, "s2": s * s,
        # b0 s/(s-a) times |zci| = (1 - e^2) / (2 sqrt(e)) of Lenstool's ci05
        "k": _f(b0_arcsec) * s / (s - a) * (1.0 - e * e) / (2.0 * sqe),
        # shifts of x' at the removable 0/0 points, balancing rounding (~1e-16 w / shift) and
        # truncation (~shift * kappa): ~1e-8 relative either way
        "nudge_a": 1e-8 * a + 1e-12 * s, "nudge_s": 1e-8 * s, "a_zero": a == 0.0,
    }


# ---- vectorisable elementary functions ---------------------------------------------------------
# XLA's CPU backend evaluates float64 log and atan2 with scalar library calls (~7 and ~14 ns per
# element); the dPIE kernel needs one of each per point and potential. The two functions below use
# only arithmetic, bit operations and one division each, which XLA vectorises.
_MANT_MASK = 0x000FFFFFFFFFFFFF
_EXP_ONE = 0x3FF0000000000000
_LN2_HI = 0.693359375                    # ln 2 = _LN2_HI + _LN2_LO (Cephes log.c split)
_LN2_LO = -2.121944400546905827679e-4
_ATANH_COEF = tuple(1.0 / (2 * n + 1) for n in range(11))   # 2 atanh(z) = 2 sum z^(2n+1) / (2n+1)


def _mantissa_exponent(v):
    """v >= 0 -> (m in [1, 2), integer exponent e, normal) with v = m 2^e exactly for normal v.

    ``normal`` is False for 0, subnormals (which XLA's CPU backend treats as 0 anyway: it flushes
    them), inf, NaN and negative numbers; m and e are then meaningless.
    """
    bits = jax.lax.bitcast_convert_type(v, jnp.int64)
    ex = (bits >> 52) & 0x7FF
    e = ex - 1023
    m = jax.lax.bitcast_convert_type((bits & _MANT_MASK) | _EXP_ONE, jnp.float64)
    return m, e, (ex != 0) & (ex != 0x7FF) & (bits >= 0)


@jax.custom_jvp
def log_ratio(a, b):
    """ln(a / b) for a, b >= 0, to ~1 ulp, with one division and no library call.

    a = ma 2^ea, b = mb 2^eb with ma, mb in [1, 2) (exact bit operations); one of ma, mb is doubled
    so that r = ma/mb lies in [1/sqrt 2, sqrt 2); then ln(a/b) = (ea - eb) ln 2 + 2 atanh(z),
    z = (ma - mb)/(ma + mb) (|z| <= 0.1716; ma - mb is exact, Sterbenz), 2 atanh(z) summed to z^21
    (truncation < 1e-18 relative; Abramowitz & Stegun 4.5.64 / 4.1.27 series of ln((1+z)/(1-z))),
    ln 2 split as in Cephes log.c (Moshier 1989). Zero (and subnormal, flushed to zero as XLA's CPU
    backend does), inf and NaN give what ln(a/b) gives there (-inf, +inf, NaN).
    Derivative: d ln(a/b) = da/a - db/b (custom JVP: the bit operations have none).
    """
    ma, ea, oka = _mantissa_exponent(a)
    mb, eb, okb = _mantissa_exponent(b)
    lo = ma < 0.70710678118654752440 * mb
    hi = ma >= 1.41421356237309504880 * mb
    ma = jnp.where(lo, ma + ma, ma)
    mb = jnp.where(hi, mb + mb, mb)
    e = (ea - eb - lo.astype(jnp.int64) + hi.astype(jnp.int64)).astype(jnp.float64)
    z = (ma - mb) / (ma + mb)
    w = z * z
    acc = _ATANH_COEF[-1]
    for c in _ATANH_COEF[-2::-1]:
        acc = acc * w + c
    r = e * _LN2_HI + (2.0 * z * acc + e * _LN2_LO)
    # special values: compare the inputs with subnormals flushed to 0 (as the hardware mode does)
    a0 = jnp.where(oka | (a != a) | (a == jnp.inf), a, jnp.where(a < 0, jnp.nan, 0.0))
    b0 = jnp.where(okb | (b != b) | (b == jnp.inf), b, jnp.where(b < 0, jnp.nan, 0.0))
    return jnp.where(oka & okb, r, jnp.where(a0 > b0, jnp.inf, jnp.where(a0 < b0, -jnp.inf, jnp.nan)))


@log_ratio.defjvp
def _log_ratio_jvp(primals, tangents):
    a, b = primals
    ta, tb = tangents
    return log_ratio(a, b), ta / a - tb / b


def atan2_vec(y, x):
    """atan2(y, x) in (-pi, pi] to ~2 ulp: :func:`atan2_fast` with one division.

    Octant reduction to t = min/max of |x|, |y|; for t > 0.66 the reduced argument
    (t - 1)/(t + 1) = (min - max)/(min + max) is formed directly (same value, one division fewer);
    then Cephes' rational atan (Moshier 1989, atan.c). atan2(0, 0) = 0. Differentiable.
    """
    ax_ = jnp.abs(x)
    ay_ = jnp.abs(y)
    swap = ay_ > ax_
    num = jnp.where(swap, ax_, ay_)
    den = jnp.where(swap, ay_, ax_)
    big = num > 0.66 * den
    t = jnp.where(big, num - den, num) / jnp.where(big, num + den, jnp.where(den > 0, den, 1.0))
    r = jnp.where(big, 0.25 * math.pi, 0.0) + _atan_small(t)
    r = jnp.where(swap, 0.5 * math.pi - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def dpie_deflection_prepared(x, y, p, one=1.0):
    """Elliptical dPIE deflection (arcsec) from :func:`dpie_prepare` constants ``p`` (broadcast against x, y).

    Lenstool profil 81 (e_grad.c): alpha = b0 s/(s-a) [I(a) - I(s)] in the principal frame, with the
    Kassiola & Kovner (1993, ApJ 417, 450) PIEMD complex deflection of core w (Lenstool ci05)

        I(w) = -i (1 - e^2) / (2 sqrt(e)) ln[(cx1 x + i (2 sqrt(e) sqrt(w^2 + rho^2) - y / cx1)) / (x + i (2 w sqrt(e) - y))],

    cx1 = (1-e)/(1+e), rho^2 = x^2/(1+e)^2 + y^2/(1-e)^2, ax = Re I, ay = Im I. The two logarithms are
    merged into one, ln(P/Q) with P = N_a D_s and Q = D_a N_s (exact: each argument lies in
    (-pi/2, pi/2) with the sign of x, so no branch is crossed); one log ratio (:func:`log_ratio`) and one atan2 (:func:`atan2_vec`) per point, both in forms XLA
    vectorises; ``one`` (=1.0, passed traced) makes XLA materialise shared intermediates once
    (1.5x faster on CPU, no bit changed).
    The removable 0/0 of the formula at x' = 0, y' = 2 w sqrt(e) (which Lenstool returns as NaN)
    is sidestepped by moving x' by 1e-8 w there (result accurate to ~1e-8 relative); points within
    d of it lose ~1e-16 w / d relative precision, as in Lenstool. For a = 0 that point is the
    singular centre, where the deflection is set to 0 (as for the SIS).
    """
    dx = _f(x) - p["x0"]
    dy = _f(y) - p["y0"]
    c = p["cos"]
    sn = p["sin"]
    xr = dx * c + dy * sn
    yr = dy * c - dx * sn
    da = p["da"]
    ds = p["ds"]
    on_axis = xr == 0.0
    bad_a = on_axis & (yr == da)
    xr = xr + jnp.where(bad_a, p["nudge_a"], 0.0) + jnp.where(on_axis & (yr == ds), p["nudge_s"], 0.0)
    keep = ~(bad_a & p["a_zero"])
    rem2 = xr * xr * p["ixro"] + yr * yr * p["iyro"]
    nr = p["cx1"] * xr
    yc = yr * p["icx1"]
    nia = p["tsqe"] * jnp.sqrt(p["a2"] + rem2) - yc
    nis = p["tsqe"] * jnp.sqrt(p["s2"] + rem2) - yc
    dia = da - yr
    dis = ds - yr
    pr = nr * xr - nia * dis
    pi_ = nr * dis + nia * xr
    qr = xr * nr - dia * nis
    qi = xr * nis + dia * nr
    rr = (pr * qr + pi_ * qi) / one
    ri = (pi_ * qr - pr * qi) / one
    pp = (pr * pr + pi_ * pi_) / one
    qq = (qr * qr + qi * qi) / one
    k = p["k"]
    axp = (k * atan2_vec(ri, rr)) / one
    ayp = (-0.5 * k * log_ratio(pp, qq)) / one
    return jnp.where(keep, axp * c - ayp * sn, 0.0), jnp.where(keep, axp * sn + ayp * c, 0.0)




def dpie_deflection_elliptical(x, y, x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec):
    """Elliptical branch of Lenstool's dPIE (any eps > 0; see :func:`dpie_deflection_prepared`), arcsec."""
    return dpie_deflection_prepared(x, y, dpie_prepare(x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec))


def dpie_deflection_circular(x, y, x0, y0, b0_arcsec, a_arcsec, s_arcsec):
    """Circular dPIE deflection (arcsec), Lenstool's branch for eps <= 2e-4 (0 at the centre).

    alpha(R) = b0 s/(s-a) [(sqrt(a^2+R^2) - a) - (sqrt(s^2+R^2) - s)] / R (Eliasdottir et al. 2007,
    arXiv:0710.5636, Eq. A23 as modified in Lenstool e_grad.c), evaluated as the algebraically equal
    b0 s/(s-a) R [1/(sqrt(a^2+R^2) + a) - 1/(sqrt(s^2+R^2) + s)], free of cancellation at small R.
    """
    dx, dy = _offsets(x, y, x0, y0)
    a = _f(a_arcsec)
    s = _f(s_arcsec)
    u = dx * dx + dy * dy
    ok = u > 0
    us = jnp.where(ok, u, 1.0)
    t = _f(b0_arcsec) * s / (s - a) * (1.0 / (jnp.sqrt(us + a * a) + a) - 1.0 / (jnp.sqrt(us + s * s) + s))
    t = jnp.where(ok, t, 0.0)
    return t * dx, t * dy


def dpie_deflection(x, y, x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec, eps_circular=DPIE_CIRCULAR_EPS):
    """dPIE (Lenstool profil 81) deflection in arcsec for D_LS/D_S = 1, exactly as Lenstool evaluates it.

    ``b0_arcsec`` = 6 pi (sigma/c)^2 (:func:`dpie_b0_arcsec`); ``eps`` = (a-b)/(a+b) the Kassiola & Kovner
    ellipticity (:func:`dpie_eps_from_lenstool`); ``a_arcsec`` core, ``s_arcsec`` cut radius (s > a >= 0);
    ``phi_rad`` major-axis direction. For eps > ``eps_circular`` (Lenstool: 2e-4) the elliptical PIEMD
    difference (:func:`dpie_deflection_prepared`), else the circular formula
    (:func:`dpie_deflection_circular`). Both branches are evaluated (this is the convenient
    one-component kernel); :class:`~hilens_infer.lens.parametric.ParametricLens` groups components
    by branch instead. Pass ``eps_circular=0`` for the elliptical formula at all eps > 0.
    """
    ell = dpie_deflection_elliptical(x, y, x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec)
    cir = dpie_deflection_circular(x, y, x0, y0, b0_arcsec, a_arcsec, s_arcsec)
    use_ell = _f(eps) > eps_circular
    return jnp.where(use_ell, ell[0], cir[0]), jnp.where(use_ell, ell[1], cir[1])


def _circular_isothermal_core_potential(R2, w):
    """sqrt(w^2+R^2) - w - w ln[(w + sqrt(w^2+R^2)) / (2w)], the potential of (sqrt(w^2+R^2) - w)/R (0 at R = 0)."""
    sq = jnp.sqrt(w * w + R2)
    d = R2 / (sq + w)                       # sqrt(w^2 + R^2) - w without cancellation
    has = w > 0
    ws = jnp.where(has, w, 1.0)
    return d - jnp.where(has, ws * jnp.log1p(d / (2.0 * ws)), 0.0)


def dpie_potential(x, y, x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec, eps_circular=DPIE_CIRCULAR_EPS):
    """dPIE lens potential in arcsec^2 (0 at the centre) whose gradient is :func:`dpie_deflection`.

    Circular branch (eps <= eps_circular): b0 s/(s-a) [phi_a - phi_s], phi_w = sqrt(w^2+R^2) - w -
    w ln[(w + sqrt(w^2+R^2))/(2w)] (integral of Eliasdottir et al. 2007, Eq. A23). Elliptical branch:
    each PIEMD term I(w) is Keeton's softened isothermal ellipse with q = (1-eps)/(1+eps),
    s_K = w (1+eps) and amplitude 1 - eps (same surface density; Keeton 2001 Sec. 3.1 potential).
    """
    dx, dy = _offsets(x, y, x0, y0)
    xr, yr, _, _ = _to_principal(dx, dy, phi_rad)
    a = _f(a_arcsec)
    s = _f(s_arcsec)
    e = jnp.maximum(_f(eps), _DPIE_EPS_FLOOR)
    pref = _f(b0_arcsec) * s / (s - a)
    q = (1.0 - e) / (1.0 + e)
    amp = 1.0 - e
    ell = pref * (_sie_keeton_potential(xr, yr, amp, q, a * (1.0 + e))
                  - _sie_keeton_potential(xr, yr, amp, q, s * (1.0 + e)))
    R2 = dx * dx + dy * dy
    cir = pref * (_circular_isothermal_core_potential(R2, a) - _circular_isothermal_core_potential(R2, s))
    return jnp.where(_f(eps) > eps_circular, ell, cir)


def dpie_convergence(x, y, x0, y0, b0_arcsec, eps, phi_rad, a_arcsec, s_arcsec, eps_circular=DPIE_CIRCULAR_EPS):
    """dPIE convergence kappa = (b0/2) s/(s-a) [1/sqrt(a^2 + rho^2) - 1/sqrt(s^2 + rho^2)].

    rho^2 = x'^2/(1+eps)^2 + y'^2/(1-eps)^2 in the principal frame (Eliasdottir et al. 2007, App. A, with
    Kassiola & Kovner 1993 elliptical radius); eps is taken as 0 where eps <= eps_circular, as the
    deflection is.
    """
    dx, dy = _offsets(x, y, x0, y0)
    xr, yr, _, _ = _to_principal(dx, dy, phi_rad)
    e = jnp.where(_f(eps) > eps_circular, _f(eps), 0.0)
    a = _f(a_arcsec)
    s = _f(s_arcsec)
    rho2 = xr * xr / (1.0 + e) ** 2 + yr * yr / (1.0 - e) ** 2
    return 0.5 * _f(b0_arcsec) * s / (s - a) * (1.0 / jnp.sqrt(a * a + rho2) - 1.0 / jnp.sqrt(s * s + rho2))


# =============================================================================================
# autodiff helpers
# =============================================================================================
def deflection_jacobian(deflection_fn, x, y):
    """Jacobian (d ax/dx, d ax/dy, d ay/dx, d ay/dy) of ``deflection_fn(x, y) -> (ax, ay)`` at the points.

    Forward-mode autodiff with unit tangents (one primal evaluation, two tangent streams), so it
    costs a few deflection evaluations and no more memory than one. ``deflection_fn`` must act point
    by point (output i depends only on input i), as every lens model does. For a deflection at
    D_LS/D_S = 1 this is the Hessian of the lens potential (dimensionless).
    """
    x = _f(x)
    y = _f(y)
    x, y = jnp.broadcast_arrays(x, y)
    one = jnp.ones_like(x)
    zero = jnp.zeros_like(x)
    tx = jnp.stack([one, zero])
    ty = jnp.stack([zero, one])

    def tangent(tx_, ty_):
        return jax.jvp(lambda a, b: tuple(deflection_fn(a, b)), (x, y), (tx_, ty_))[1]

    dax, day = jax.vmap(tangent)(tx, ty)
    return dax[0], dax[1], day[0], day[1]


def hessian(deflection_fn):
    """A function (x, y) -> (psi_xx, psi_xy, psi_yx, psi_yy): the Jacobian of ``deflection_fn`` (see :func:`deflection_jacobian`)."""

    def h(x, y):
        return deflection_jacobian(deflection_fn, x, y)

    return h


def convergence_from_deflection(deflection_fn, x, y, efficiency=1.0):
    """Convergence kappa = eff * div(alpha) / 2 by autodiff (SEF 1992, Ch. 5)."""
    axx, _, _, ayy = deflection_jacobian(deflection_fn, x, y)
    return 0.5 * efficiency * (axx + ayy)


def shear_from_deflection(deflection_fn, x, y, efficiency=1.0):
    """Shear (gamma1, gamma2) = eff * ((psi_xx - psi_yy)/2, psi_xy) by autodiff (SEF 1992, Ch. 5); psi_xy symmetrised."""
    axx, axy, ayx, ayy = deflection_jacobian(deflection_fn, x, y)
    return 0.5 * efficiency * (axx - ayy), 0.5 * efficiency * (axy + ayx)


def inverse_magnification_from_deflection(deflection_fn, x, y, efficiency=1.0):
    """det A = det(I - eff * d alpha / d theta), the signed inverse point magnification (SEF 1992, Ch. 5)."""
    axx, axy, ayx, ayy = deflection_jacobian(deflection_fn, x, y)
    return (1.0 - efficiency * axx) * (1.0 - efficiency * ayy) - efficiency * efficiency * axy * ayx


def magnification_from_deflection(deflection_fn, x, y, efficiency=1.0):
    """Signed point magnification mu = 1 / det A (inf on critical curves; SEF 1992, Ch. 5)."""
    return 1.0 / inverse_magnification_from_deflection(deflection_fn, x, y, efficiency)
