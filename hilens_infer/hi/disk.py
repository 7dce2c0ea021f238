"""The HI disk: Obreschkow et al. 2009 profile, its scale length from the HI size, and its thin-disk projection.

Profile (METHOD.md "HI disk"; Obreschkow et al. 2009, ApJ 698, 1467):

    Sigma_HI(r) = [M_H / (2 pi r_d^2)] exp(-r/r_d) / (1 + R_c exp(-1.6 r/r_d)),   M_H = M_HI + M_H2.

**Normalisation used here.** The profile as written does not integrate to M_HI exactly: its integral is
M_HI (1 + M_H2/M_HI) N(R_c) / (2 pi), with N(R_c) = :func:`profile_norm`. Over R_c in [0.05, 20] that ratio
(:func:`as_written_mass_ratio`) lies between 0.98563 and 1.00103 (1.00044 at R_c = 0.05, maximum 1.00103
near R_c = 0.22, 1.00095 at 0.3, 0.99781 at 1, 0.99041 at 3, minimum 0.98563 near R_c = 9.1, 0.98884 at 20):
the H2/HI fit is good to 1.5 %. This module therefore keeps the *shape* of the profile and normalises it to
M_HI exactly,

    Sigma_HI(r) = M_HI / (N(R_c) r_d^2) * exp(-r/r_d) / (1 + R_c exp(-1.6 r/r_d)),

and uses this SAME normalised profile in the size condition Sigma_HI(D_HI/2) = 1 Msun/pc^2 that fixes r_d
(:func:`solve_rd_kpc`). The as-written profile is kept only for reference
(:func:`sigma_hi_as_written_msun_per_kpc2`); using it in the size condition would change r_d by -0.5 % to
+1 % for log M_HI in [8, 11] and R_c in [0.3, 10] (more next to the no-root limit below).

**The r_d solve.** With t = (D_HI/2)/r_d the size condition reads h(t) = K, where
h(t) = t^2 exp(-t)/(1 + R_c exp(-1.6 t)) and K = N(R_c) (D_HI/2)^2 Sigma_D / M_HI. ln h is strictly concave
(d^2 ln h/dt^2 = -2/t^2 - 2.56 q(1-q) < 0 with q = R_c e^{-1.6t}/(1 + R_c e^{-1.6t})), so h has one maximum at
t* (> 2, the root of 2/t - 1 + 1.6 q = 0), two roots when K < h(t*) and none when K > h(t*). The smaller
r_d is the larger t, which lies in the exact bracket [t*, t_hi]. No root means that no disk of this
shape and mass reaches 1 Msun/pc^2 at D_HI/2: this happens for the mean Wang et al. relation at small R_c and
high mass (log M_HI > 10.47 at R_c = 0.05, > 11.33 at R_c = 0.3) and for positive size offsets of more
than a few hundredths of a dex (:func:`max_log_dhi_offset` gives the limit: +0.024 dex at log M_HI = 9
and +0.012 at 11 for the median R_c = 0.9, +0.044 / +0.032 for R_c = 3; the Wang et al. relation itself
scatters by 0.06 dex): the mean Wang relation lies just below the largest D_HI an exponential-like disk
of that mass can have. There the solver returns NaN, by design: a caller that draws size offsets must
truncate them at :func:`max_log_dhi_offset`; :class:`HIDisk` raises instead.

Frame for the projection: arcsec offsets x East, y North; PA East of North (docs/architecture.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..validate import finite, in_range
from .scaling import SIGMA_DHI_MSUN_PER_KPC2, WANG16_SCATTER_DEX, h2_hi_ratio, hi_diameter_kpc

#: floor on the projected axis ratio cos(i): keeps an edge-on (i = 90 deg) infinitely thin disk, which would be
#: a line of zero width, finite; the projected integral stays exactly ``mass`` (the floor only thickens it)
Q_MIN = 0.05
#: default central H2/HI ratio: exp(-0.1), the median of METHOD.md's ln R_c ~ Normal(-0.1, 0.3)
DEFAULT_R_C = math.exp(-0.1)
#: radial exponent of the H2/HI ratio profile, R_mol(r) = R_c exp(-1.6 r/r_d) (Obreschkow et al. 2009)
_H2_EXP = 1.6

# ---- Gauss-Laguerre quadrature for N(R_c) --------------------------------------------------------------
# N(R_c) = 2 pi int_0^inf x e^{-x} / (1 + R_c e^{-1.6 x}) dx. With x = s y the weight e^{-y} of laggauss
# absorbs e^{-s y}; the leftover factor e^{(1-s) y} is folded into the weights. s = 0.3 packs the nodes
# densely in x where the 1/(1 + R_c e^{-1.6x}) step sits (x ~ ln R_c / 1.6, complex poles 1.96 off the real
# axis), which plain Gauss-Laguerre resolves only with ~100+ nodes. 64 nodes: relative error < 1e-12 for
# R_c <= 100 and < 2e-11 for R_c <= 1000 (checked against adaptive quadrature).
_GL_SCALE = 0.3
_GL_Y, _GL_W = np.polynomial.laguerre.laggauss(64)
_GL_X = _GL_SCALE * _GL_Y
_GL_WX = 2.0 * np.pi * _GL_SCALE**2 * _GL_Y * np.exp(np.log(_GL_W) + (1.0 - _GL_SCALE) * _GL_Y)

_LN10 = math.log(10.0)
_LN_SIGMA_D = math.log(SIGMA_DHI_MSUN_PER_KPC2)
_N_ITER_PEAK = 50  # safeguarded Newton steps for t*; quadratic once close, bisection-safe otherwise
_N_ITER_ROOT = 64  # ... for the root: a near-double root (K ~ h(t*)) converges only linearly (halving)


def profile_norm(r_c, xp=jnp):
    """Integral of the profile shape over the plane in units of r_d^2 (dimensionless).

    N(R_c) = 2 pi int_0^inf x exp(-x) / (1 + R_c exp(-1.6 x)) dx.

    N -> 2 pi as R_c -> 0. The exactly normalised profile is M_HI / (N r_d^2) * shape
    (shape from Obreschkow et al. 2009, ApJ 698, 1467). Fixed 64-node rescaled Gauss-Laguerre rule
    (relative error < 1e-12 for 0 < R_c <= 100). Broadcasts over ``r_c``; ``xp`` the array module (``jax.numpy``,
    default, or ``numpy``).
    """
    r_c = xp.asarray(r_c, dtype=float)
    x = xp.asarray(_GL_X)
    return xp.sum(xp.asarray(_GL_WX) / (1.0 + r_c[..., None] * xp.exp(-_H2_EXP * x)), axis=-1)


def as_written_mass_ratio(r_c):
    """(integral of the Obreschkow profile as written, with M_H/(2 pi r_d^2)) / M_HI, dimensionless.

    = (1 + M_H2/M_HI) N(R_c) / (2 pi), with M_H2/M_HI from :func:`~hilens_infer.hi.scaling.h2_hi_ratio`
    (Obreschkow et al. 2009). Between 0.98563 and 1.00103 for R_c in [0.05, 20] (see the module docstring).
    """
    return (1.0 + h2_hi_ratio(r_c)) * profile_norm(r_c) / (2.0 * np.pi)


def _shape(x, r_c):
    """exp(-x)/(1 + R_c exp(-1.6 x)) with one exp: e = exp(-x/5), e^5 and e^8 by multiplication."""
    e = jnp.exp(-0.2 * x)
    e2 = e * e
    e4 = e2 * e2
    return (e4 * e) / (1.0 + r_c * (e4 * e4))


def sigma_hi_msun_per_kpc2(r_kpc, log_mhi, r_c, r_d_kpc):
    """Face-on HI surface density in Msun/kpc^2 at disk-plane radius ``r_kpc`` (kpc), normalised to M_HI exactly.

    Sigma_HI(r) = M_HI / (N(R_c) r_d^2) exp(-r/r_d) / (1 + R_c exp(-1.6 r/r_d))   (shape: Obreschkow et al.
    2009, ApJ 698, 1467; normalisation: this module, N = :func:`profile_norm`). ``log_mhi`` = log10(M_HI/Msun),
    ``r_c`` the central H2/HI ratio, ``r_d_kpc`` the scale length (kpc). Divide by 1e6 for Msun/pc^2.
    """
    r_kpc = jnp.asarray(r_kpc, dtype=float)
    r_d_kpc = jnp.asarray(r_d_kpc, dtype=float)
    amp = 10.0 ** jnp.asarray(log_mhi, dtype=float) / (profile_norm(r_c) * r_d_kpc**2)
    return amp * _shape(r_kpc / r_d_kpc, r_c)


def sigma_hi_as_written_msun_per_kpc2(r_kpc, log_mhi, r_c, r_d_kpc):
    """The Obreschkow profile exactly as METHOD.md writes it, in Msun/kpc^2 (reference only).

    Integrates to M_HI x :func:`as_written_mass_ratio`, not to M_HI.

    Sigma_HI(r) = [M_H/(2 pi r_d^2)] exp(-r/r_d)/(1 + R_c exp(-1.6 r/r_d)), M_H = M_HI (1 + M_H2/M_HI)
    (Obreschkow et al. 2009, ApJ 698, 1467). Not used by the solver or the projection.
    """
    r_kpc = jnp.asarray(r_kpc, dtype=float)
    r_d_kpc = jnp.asarray(r_d_kpc, dtype=float)
    m_h = 10.0 ** jnp.asarray(log_mhi, dtype=float) * (1.0 + h2_hi_ratio(r_c))
    return m_h / (2.0 * np.pi * r_d_kpc**2) * _shape(r_kpc / r_d_kpc, r_c)


# ---- r_d solver ------------------------------------------------------------------------------------------
# Written once for two array modules (``xp``): jax.numpy (solve_rd_kpc: jit-, vmap-, grad-able) and NumPy
# (solve_rd_kpc_numpy: the per-draw set-up of simulations, no compile). Same steps, same iteration counts; the
# two differ only by the libraries' exp/log rounding (relative 1e-13, tests/hi/test_hi.py).
def _ln_h(t, r_c, xp=jnp):
    """ln h(t) = 2 ln t - t - ln(1 + R_c e^{-1.6 t}); h = t^2 x shape(t), the size condition's left side."""
    return 2.0 * xp.log(t) - t - xp.log1p(r_c * xp.exp(-_H2_EXP * t))


def _dln_h(t, r_c, xp=jnp):
    """d ln h/dt = 2/t - 1 + 1.6 q, q = R_c e^{-1.6t}/(1 + R_c e^{-1.6t}); strictly decreasing in t."""
    e = r_c * xp.exp(-_H2_EXP * t)
    return 2.0 / t - 1.0 + _H2_EXP * e / (1.0 + e)


def _d2ln_h(t, r_c, xp=jnp):
    """d^2 ln h/dt^2 = -2/t^2 - 2.56 q (1 - q) < 0 (ln h strictly concave)."""
    e = r_c * xp.exp(-_H2_EXP * t)
    q = e / (1.0 + e)
    return -2.0 / t**2 - _H2_EXP**2 * q * (1.0 - q)


def _decreasing_root(g, dg, lo, hi, t0, n_iter, xp=jnp):
    """Root of a strictly decreasing g with g(lo) >= 0 >= g(hi): Newton, falling back to bisection.

    Fixed iteration count (jit/vmap-friendly, and every element's steps independent of the others'); the bracket
    shrinks on every step, so it cannot diverge.
    """

    def body(_, state):
        lo, hi, t = state
        gt = g(t)
        lo = xp.where(gt > 0.0, t, lo)
        hi = xp.where(gt > 0.0, hi, t)
        tn = t - gt / dg(t)
        inside = (tn > lo) & (tn < hi)  # also False for NaN (dg = 0)
        return lo, hi, xp.where(inside, tn, 0.5 * (lo + hi))

    if xp is np:
        state = (lo, hi, t0)
        for i in range(n_iter):
            state = body(i, state)
        return state[2]
    _, _, t = jax.lax.fori_loop(0, n_iter, body, (lo, hi, t0))
    return t


def _peak_t(r_c, xp=jnp):
    """t* = argmax h(t): root of 2/t - 1 + 1.6 q(t) in the exact bracket [2, max(4, ln(3.2 R_c)/1.6)].

    Lower end: q > 0 makes the derivative positive for t <= 2. Upper end: for t >= 4, 2/t - 1 <= -1/2, and
    t >= ln(3.2 R_c)/1.6 gives 1.6 q < 1.6 R_c e^{-1.6t} <= 1/2, so the derivative is negative.
    """
    lo = xp.full_like(r_c, 2.0)
    hi = xp.maximum(4.0, xp.log(3.2 * r_c) / _H2_EXP)
    return _decreasing_root(lambda t: _dln_h(t, r_c, xp), lambda t: _d2ln_h(t, r_c, xp), lo, hi, 0.5 * (lo + hi),
                            _N_ITER_PEAK, xp)


def _t_upper(ln_k, r_c, xp=jnp):
    """A t >= the larger root with ln h decreasing there.

    ln h(t) <= 2 ln t - t <= -(1 - 2/e) t (since ln t <= t/e), so t >= -ln K/(1 - 2/e) gives ln h <= ln K;
    max with the upper end of the t* bracket keeps it right of t*.
    """
    t_k = -ln_k / (1.0 - 2.0 / math.e)
    return xp.maximum(xp.maximum(t_k, 4.0), xp.log(3.2 * r_c) / _H2_EXP + 1e-3)


def _larger_root_t(ln_k, r_c, xp=jnp):
    """Larger root t of ln h(t) = ln K (NaN when ln K > max ln h)."""
    t_star = _peak_t(r_c, xp)
    lo = t_star
    hi = _t_upper(ln_k, r_c, xp)
    # start at the right end: on a concave decreasing function Newton from the right never overshoots the root
    t = _decreasing_root(lambda t: _ln_h(t, r_c, xp) - ln_k, lambda t: _dln_h(t, r_c, xp), lo, hi, hi, _N_ITER_ROOT,
                         xp)
    # 1e-12 slack: an offset exactly at max_log_dhi_offset (the tangent case, t = t*) must not round to NaN
    exists = _ln_h(t_star, r_c, xp) >= ln_k - 1e-12
    return xp.where(exists, t, xp.nan)


@jax.custom_jvp
def _solve_t(ln_k, r_c):
    """:func:`_larger_root_t` in JAX, with implicit-function derivatives."""
    return _larger_root_t(ln_k, r_c, jnp)


@_solve_t.defjvp
def _solve_t_jvp(primals, tangents):
    ln_k, r_c = primals
    d_ln_k, d_r_c = tangents
    t = _solve_t(ln_k, r_c)
    # phi(t; ln K, R_c) = ln h(t; R_c) - ln K = 0  =>  dt = (d ln K - d ln h/dR_c dR_c) / (d ln h/dt)
    e = jnp.exp(-_H2_EXP * t)
    dlnh_drc = -e / (1.0 + r_c * e)
    return t, (d_ln_k - dlnh_drc * d_r_c) / _dln_h(t, r_c)


def _ln_k(log_mhi, r_c, log_dhi_offset, xp=jnp):
    """ln K = ln[N(R_c) (D_HI/2)^2 Sigma_D / M_HI] (kpc, Msun), computed in logs to avoid overflow."""
    ln_half_d = xp.log(hi_diameter_kpc(log_mhi, log_dhi_offset, xp) / 2.0)
    return xp.log(profile_norm(r_c, xp)) + 2.0 * ln_half_d + _LN_SIGMA_D - _LN10 * log_mhi


@jax.jit  # jitted so that eager calls do not re-trace the fixed-step loops; still vmap-/grad-able
def solve_rd_kpc(log_mhi, r_c, log_dhi_offset=0.0):
    """Scale length r_d (kpc) of the exactly normalised HI profile: the SMALLER root of Sigma_HI(D_HI/2) = 1 Msun/pc^2.

    D_HI from Wang et al. 2016 (MNRAS 460, 2143), log10(D_HI/kpc) = 0.506 log M_HI - 3.293 + log_dhi_offset;
    Sigma_HI the Obreschkow et al. 2009 profile normalised to M_HI (:func:`sigma_hi_msun_per_kpc2`; not the
    as-written M_H normalisation, see the module docstring). Solved as t = (D_HI/2)/r_d, the larger root of
    h(t) = K, in the exact bracket [t*, t_hi] (t* = argmax h) by a fixed number of safeguarded Newton steps:
    jit-, vmap- and grad-able (implicit-function derivatives), broadcasts over its arguments.

    Returns NaN where no root exists, i.e. where ``log_dhi_offset > max_log_dhi_offset(log_mhi, r_c)``: no disk
    of this shape reaches 1 Msun/pc^2 at D_HI/2 there. ``log_mhi`` = log10(M_HI/Msun), ``r_c`` > 0.
    """
    return _rd_kpc(log_mhi, r_c, log_dhi_offset, jnp, _solve_t)


def solve_rd_kpc_numpy(log_mhi, r_c, log_dhi_offset=0.0) -> np.ndarray:
    """:func:`solve_rd_kpc` in NumPy (kpc; NumPy float64 in and out, NaN where no root): the same steps, no JAX
    dispatch and nothing to compile, for the per-draw set-up of simulations (a fresh process would otherwise spend
    ~1 s compiling the solver's two loops). Agrees with :func:`solve_rd_kpc` to ~1e-13 (the libraries' exp/log
    rounding), ~1e-8 next to the tangent case where the double root is ill-conditioned; not differentiable."""
    with np.errstate(all="ignore"):  # Newton steps at dg = 0 and log(R_c <= 0) give NaN/inf that the steps reject
        return np.asarray(_rd_kpc(log_mhi, r_c, log_dhi_offset, np, lambda k, r: _larger_root_t(k, r, np)),
                          dtype=np.float64)


def _rd_kpc(log_mhi, r_c, log_dhi_offset, xp, larger_root):
    """r_d = (D_HI/2)/t [kpc] with t = ``larger_root``(ln K, R_c), the arguments broadcast (module ``xp``); D_HI from
    Wang et al. 2016 (MNRAS 460, 2143), h(t) = K the size condition on the Obreschkow et al. 2009 profile (module
    docstring)."""
    log_mhi, r_c, off = xp.broadcast_arrays(*(xp.asarray(v, dtype=float) for v in (log_mhi, r_c, log_dhi_offset)))
    t = larger_root(_ln_k(log_mhi, r_c, off, xp), r_c)
    return hi_diameter_kpc(log_mhi, off, xp) / (2.0 * t)


@jax.jit
def max_log_dhi_offset(log_mhi, r_c):
    """Largest size offset (dex) from the Wang et al. 2016 relation for which the r_d solve has a root.

    = 0.5 log10[h(t*) / K(offset = 0)] (see the module docstring). Negative values mean that even the mean
    relation has no solution for this (M_HI, R_c). Compare: the relation's scatter is 0.06 dex
    (``WANG16_SCATTER_DEX``). jnp, broadcasts.
    """
    log_mhi, r_c = jnp.broadcast_arrays(jnp.asarray(log_mhi, dtype=float), jnp.asarray(r_c, dtype=float))
    return 0.5 * (_ln_h(_peak_t(r_c), r_c) - _ln_k(log_mhi, r_c, 0.0)) / _LN10


# ---- projection on the sky -------------------------------------------------------------------------------
class DiskConstants(NamedTuple):
    """Per-disk constants of :func:`surface_density_from_constants` (computed once, outside the hot loop)."""

    x0: jnp.ndarray       # centre, arcsec East
    y0: jnp.ndarray       # centre, arcsec North
    sin_pa: jnp.ndarray   # major axis = (sin PA, cos PA) in (x, y)
    cos_pa: jnp.ndarray
    inv_rd: jnp.ndarray   # 1 / r_d, 1/arcsec
    inv_q: jnp.ndarray    # 1 / max(cos i, Q_MIN)
    r_c: jnp.ndarray
    amp: jnp.ndarray      # mass / (N(R_c) r_d^2 q), mass per arcsec^2


def disk_constants(x0_arcsec, y0_arcsec, r_d_arcsec, r_c, mass, inc_rad, pa_rad) -> DiskConstants:
    """Precompute the constants of the projected disk (see :func:`projected_surface_density` for the arguments)."""
    f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
    r_d, r_c, inc, pa = f(r_d_arcsec), f(r_c), f(inc_rad), f(pa_rad)
    q = jnp.maximum(jnp.abs(jnp.cos(inc)), Q_MIN)
    amp = f(mass) / (profile_norm(r_c) * r_d**2 * q)
    return DiskConstants(f(x0_arcsec), f(y0_arcsec), jnp.sin(pa), jnp.cos(pa), 1.0 / r_d, 1.0 / q, r_c, amp)


def surface_density_from_constants(x_arcsec, y_arcsec, c: DiskConstants):
    """Projected surface density (mass per arcsec^2) at sky points from precomputed :class:`DiskConstants`.

    Hot path: two multiply-adds for the rotation, one sqrt, one exp, one division per point.
    """
    dx = jnp.asarray(x_arcsec, dtype=float) - c.x0
    dy = jnp.asarray(y_arcsec, dtype=float) - c.y0
    u = dx * c.sin_pa + dy * c.cos_pa            # along the projected major axis
    v = (dx * c.cos_pa - dy * c.sin_pa) * c.inv_q  # along the minor axis, de-projected to the disk plane
    # the tiny offset keeps grad finite at the exact centre (the cusp); it changes no float64 value that matters
    x = jnp.sqrt(u * u + v * v + 1e-300) * c.inv_rd
    return c.amp * _shape(x, c.r_c)


def projected_surface_density(x_arcsec, y_arcsec, x0_arcsec, y0_arcsec, r_d_arcsec, r_c, mass, inc_rad, pa_rad):
    """Surface density (``mass`` units per arcsec^2) of the inclined infinitely thin HI disk at sky points.

    Frame: x East, y North (arcsec). PA (``pa_rad``, radians) is the position angle of the projected major
    axis East of North: major-axis unit vector (sin PA, cos PA). With u along the major and v along the
    minor axis, the disk-plane radius is r = sqrt(u^2 + (v/q)^2) and the projected density
    Sigma(r)/q, q = max(cos i, Q_MIN) (thin-disk projection; Q_MIN = 0.05 keeps i = 90 deg finite). Sigma is
    the exactly normalised Obreschkow et al. 2009 profile (:func:`sigma_hi_msun_per_kpc2`) with total
    ``mass``, so the sky integral is exactly ``mass`` for every i and PA. ``r_d_arcsec`` scale length in
    arcsec, ``r_c`` central H2/HI ratio, ``inc_rad`` inclination (0 = face on). Pure jnp, broadcasts.
    """
    c = disk_constants(x0_arcsec, y0_arcsec, r_d_arcsec, r_c, mass, inc_rad, pa_rad)
    return surface_density_from_constants(x_arcsec, y_arcsec, c)


# ---- user-boundary configuration -------------------------------------------------------------------------
@dataclass(frozen=True)
class HIDisk:
    """One HI disk at the user boundary: validated parameters, degrees for angles.

    Parameters
    ----------
    log_mhi : log10(M_HI/Msun), in [4, 13].
    r_c : central H2/HI ratio R_c, in (0, 1000] (default exp(-0.1), the median of METHOD.md's prior).
    inc_deg : inclination in degrees, [0, 90] (0 = face on).
    pa_deg : position angle of the projected major axis, degrees East of North (any finite value).
    log_dhi_offset : offset of log10 D_HI from the Wang et al. 2016 mean relation (dex), in [-1, 1]
        and at most :func:`max_log_dhi_offset` for this (M_HI, R_c) (else no r_d exists).
    """

    log_mhi: float
    r_c: float = DEFAULT_R_C
    inc_deg: float = 0.0
    pa_deg: float = 0.0
    log_dhi_offset: float = 0.0
    _r_d_kpc: float = field(init=False, repr=False, compare=False, default=float("nan"))

    def __post_init__(self):
        s = object.__setattr__
        s(self, "log_mhi", in_range("log_mhi", self.log_mhi, 4.0, 13.0, unit="(log10 Msun)"))
        s(self, "r_c", in_range("r_c", self.r_c, 0.0, 1000.0, lo_open=True))
        s(self, "inc_deg", in_range("inc_deg", self.inc_deg, 0.0, 90.0, unit="deg"))
        s(self, "pa_deg", finite("pa_deg", self.pa_deg))
        off = in_range("log_dhi_offset", self.log_dhi_offset, -1.0, 1.0, unit="dex")
        s(self, "log_dhi_offset", off)
        r_d = float(solve_rd_kpc(self.log_mhi, self.r_c, off))
        if not math.isfinite(r_d):
            off_max = float(max_log_dhi_offset(self.log_mhi, self.r_c))
            raise InputError(
                f"log_dhi_offset must be <= {off_max:.4f} dex for log_mhi={self.log_mhi:g}, r_c={self.r_c:g} "
                f"(got {off:g}): no Obreschkow disk of this mass and R_c reaches 1 Msun/pc^2 at D_HI/2 "
                f"(Wang et al. 2016 scatter is {WANG16_SCATTER_DEX} dex); use a larger r_c or a smaller offset")
        s(self, "_r_d_kpc", r_d)

    @property
    def mhi_msun(self) -> float:
        """M_HI in Msun."""
        return 10.0 ** self.log_mhi

    def dhi_kpc(self) -> float:
        """HI diameter D_HI (kpc) at 1 Msun/pc^2 (Wang et al. 2016 plus ``log_dhi_offset``)."""
        return float(hi_diameter_kpc(self.log_mhi, self.log_dhi_offset))

    def r_d_kpc(self) -> float:
        """Scale length r_d in kpc (smaller root; :func:`solve_rd_kpc`)."""
        return self._r_d_kpc

    def surface_density_args(self, kpc_per_arcsec: float, x0_arcsec: float = 0.0, y0_arcsec: float = 0.0,
                             mass: float | None = None) -> tuple:
        """Arguments 3.. of :func:`projected_surface_density`: (x0, y0, r_d_arcsec, r_c, mass, inc_rad, pa_rad).

        ``kpc_per_arcsec``: physical scale at the source redshift (kpc/arcsec, from the angular-diameter
        distance, e.g. ``Cosmology``). ``x0_arcsec, y0_arcsec``: disk centre (x East, y North).
        ``mass``: total of the projected map, default M_HI in Msun (the map is then Msun/arcsec^2; pass a
        flux in Jy Hz for Jy Hz/arcsec^2).
        """
        kpa = in_range("kpc_per_arcsec", kpc_per_arcsec, 0.0, None, lo_open=True, unit="kpc/arcsec")
        x0 = finite("x0_arcsec", x0_arcsec)
        y0 = finite("y0_arcsec", y0_arcsec)
        m = self.mhi_msun if mass is None else in_range("mass", mass, 0.0, None)
        return (x0, y0, self._r_d_kpc / kpa, self.r_c, m, math.radians(self.inc_deg), math.radians(self.pa_deg))

    def describe(self) -> dict:
        """The parameters and derived sizes as a plain dict (for metadata)."""
        return {"log_mhi": self.log_mhi, "r_c": self.r_c, "inc_deg": self.inc_deg, "pa_deg": self.pa_deg,
                "log_dhi_offset": self.log_dhi_offset, "dhi_kpc": self.dhi_kpc(), "r_d_kpc": self._r_d_kpc,
                "profile": "Obreschkow+2009, normalised to M_HI", "size": "Wang+2016"}
