"""Cubic B-spline bases of the emulator: :func:`clamped_knots` (open uniform knot vectors on [0, 1]) and
:func:`bspline_basis` (Cox-de Boor recursion, de Boor 1978; for clamped uniform knots the exact piecewise
polynomials, tabulated once per knot vector). Pure JAX / NumPy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def clamped_knots(n_interior: int, degree: int = 3) -> np.ndarray:
    """Open uniform (clamped) knot vector on [0, 1] with ``n_interior`` interior knots (de Boor 1978)."""
    inner = np.linspace(0.0, 1.0, n_interior + 2)
    return np.concatenate([np.zeros(degree), inner, np.ones(degree)])


def _is_clamped_uniform(knots: np.ndarray, degree: int) -> int:
    """Number of knot intervals if ``knots`` is a clamped uniform vector on [0, 1], else 0."""
    inner = knots[degree:len(knots) - degree]
    if not (np.allclose(knots[:degree + 1], 0.0) and np.allclose(knots[-degree - 1:], 1.0)):
        return 0
    n_int = len(inner) - 1
    return n_int if n_int >= 1 and np.allclose(np.diff(inner), 1.0 / n_int) else 0


def cox_de_boor(t, knots: np.ndarray, degree: int):
    """B-spline basis values (..., n_knots - 1 - degree) at ``t`` (same units as ``knots``, here log10 M_HI) by the
    Cox-de Boor recursion (de Boor 1978, A Practical Guide to Splines, Ch. IX); 0/0 terms of repeated knots are 0."""
    knots = np.asarray(knots, dtype=float)
    t = t[..., None]
    kl = jnp.asarray(knots[:-1])
    kr = jnp.asarray(knots[1:])
    b = ((t >= kl) & (t < kr)).astype(jnp.float64)  # degree 0
    for p in range(1, degree + 1):
        n = len(knots) - p - 1
        d1 = knots[p:p + n] - knots[:n]
        d2 = knots[p + 1:p + 1 + n] - knots[1:1 + n]
        inv1 = jnp.asarray(np.where(d1 > 0, 1.0 / np.where(d1 > 0, d1, 1.0), 0.0))
        inv2 = jnp.asarray(np.where(d2 > 0, 1.0 / np.where(d2 > 0, d2, 1.0), 0.0))
        left = (t - jnp.asarray(knots[:n])) * inv1 * b[..., :n]
        right = (jnp.asarray(knots[p + 1:p + 1 + n]) - t) * inv2 * b[..., 1:n + 1]
        b = left + right
    return b


_POLY_CACHE: dict = {}


def _piecewise_poly(knots: np.ndarray, degree: int, n_int: int) -> np.ndarray:
    """(n_int, degree + 1, n_basis): B_b(t) = sum_p M[j, p, b] tau^p on interval j, tau = t n_int - j."""
    key = (tuple(np.round(knots, 12)), degree)
    if key not in _POLY_CACHE:
        n_basis = len(knots) - degree - 1
        m = np.zeros((n_int, degree + 1, n_basis))
        taus = np.linspace(0.1, 0.9, degree + 1)
        vander = np.vander(taus, degree + 1, increasing=True)
        with jax.ensure_compile_time_eval():  # may be first called while tracing
            for j in range(n_int):
                vals = np.asarray(cox_de_boor(jnp.asarray((j + taus) / n_int), knots, degree))  # (p, B)
                m[j] = np.linalg.solve(vander, vals)
        _POLY_CACHE[key] = m
    return _POLY_CACHE[key]


def bspline_basis(t, knots: np.ndarray, degree: int = 3):
    """B-spline basis functions at ``t`` in [0, 1] (clamped outside), shape ``t.shape + (n_basis,)``.

    Cox-de Boor recursion (de Boor 1978, "A Practical Guide to Splines", Eq. IX.14);
    ``n_basis = len(knots) - degree - 1``. For clamped uniform knots (what :func:`clamped_knots`
    makes) the same polynomials are evaluated from their per-interval power-basis coefficients,
    which is much cheaper inside samplers. Differentiable in ``t`` (JAX).
    """
    knots = np.asarray(knots, dtype=float)
    t = jnp.clip(jnp.asarray(t, dtype=jnp.float64), 0.0, 1.0 - 1e-12)
    n_int = _is_clamped_uniform(knots, degree)
    if not n_int:
        return cox_de_boor(t, knots, degree)
    m = jnp.asarray(_piecewise_poly(knots, degree, n_int))
    u = t * n_int
    j = jnp.clip(jnp.floor(jax.lax.stop_gradient(u)), 0, n_int - 1).astype(jnp.int32)
    tau = (u - j)[..., None]
    powers = jnp.concatenate([jnp.ones_like(tau)] + [tau ** p for p in range(1, degree + 1)], axis=-1)
    return jnp.einsum("...p,...pb->...b", powers, m[j])
