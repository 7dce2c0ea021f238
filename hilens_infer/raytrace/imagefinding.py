"""Point-source quantities and image finding: :func:`point_magnification` (autodiff Jacobian) and
:func:`find_images` (triangle search on a lattice, Newton polish, merging).

The compiled Jacobian and Newton step are cached per lens (:func:`_point_functions`, LRU): single-plane
lenses (``linear_efficiency``) share one pair for every source redshift, since beta = theta - eff alpha
(lens/base.py) with eff passed as an argument; inputs are padded to power-of-two lengths so a few shapes
are compiled. Lenses whose ``source_positions`` already runs module-level compiled kernels with their data
as arguments declare ``source_positions_compiled = True`` (``LenstoolModel``): they are evaluated without
an enclosing ``jax.jit``, whose per-redshift compilation (2-3 s for a 260-potential model) is what
would cost. Before, each call compiled both afresh (1-4 s per call for Lenstool and map models, which
made scoring a catalogue of tens of systems cost minutes).
"""
from __future__ import annotations

from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology
from .tracer import chunked, check_finite, shooter


#: compiled (Jacobian, Newton step) per lens (LRU), see the module docstring
_POINT_FNS: "OrderedDict[tuple, tuple]" = OrderedDict()
_POINT_FNS_LIMIT = 16


def _point_functions(lens, z_source: float, cosmology: Cosmology | None):
    """(jacobian(v, eff), newton_step(v, b, eff), eff) of ``lens`` for sources at ``z_source``.

    ``jacobian``: d beta / d theta at points v (n, 2), shape (n, 2, 2); ``newton_step``: one damped
    Newton step towards beta(v) = b (steps longer than 1 arcsec are cut to 1 arcsec: Newton can jump
    across a critical curve). Single-plane lenses: beta = theta - eff alpha(theta), one compiled pair
    for every redshift; other lenses: beta = ``source_positions`` at ``z_source``, one pair per redshift.
    """
    lin = getattr(lens, "linear_efficiency", None)
    compiled = lin is None and bool(getattr(lens, "source_positions_compiled", False))
    if lin is not None:
        eff = float(lin(z_source, cosmology))
        key = (id(lens), None, None)

        def beta(v, e):
            ax, ay = lens.deflection_arcsec(v[0], v[1])
            return jnp.stack([v[0] - e * ax, v[1] - e * ay])
    else:
        eff = 0.0
        key = (id(lens), float(z_source), id(cosmology))

        def beta(v, e):
            bx, by = lens.source_positions(v[0], v[1], z_source, cosmology)
            return jnp.stack([bx, by])

    hit = _POINT_FNS.get(key)
    if hit is not None and hit[0] is lens and (lin is not None or hit[1] is cosmology):
        _POINT_FNS.move_to_end(key)
        return hit[2] + (eff,)
    jac = jax.vmap(jax.jacfwd(beta), in_axes=(0, None))

    def step(v, b, e):
        f = jax.vmap(beta, in_axes=(0, None))(v, e) - b
        J = jax.vmap(jax.jacfwd(beta), in_axes=(0, None))(v, e)
        dv = jnp.linalg.solve(J, f[..., None])[..., 0]
        n = jnp.linalg.norm(dv, axis=1, keepdims=True)
        dv = jnp.where(n > 1.0, dv / n, dv)
        return v - dv

    if not compiled:
        jac, step = jax.jit(jac), jax.jit(step)
    _POINT_FNS[key] = (lens, cosmology, (jac, step))
    while len(_POINT_FNS) > _POINT_FNS_LIMIT:
        _POINT_FNS.popitem(last=False)
    return jac, step, eff


def _padded(pts: np.ndarray) -> np.ndarray:
    """(n, 2) points padded with copies of the first to a power-of-two length >= 16 (bounded compiled shapes)."""
    n = pts.shape[0]
    m = max(16, 1 << max(n - 1, 0).bit_length())
    return np.concatenate([pts, np.repeat(pts[:1], m - n, axis=0)]) if m > n else pts


def point_magnification(lens, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
    """Signed point magnification 1/det(d beta / d theta) at image-plane positions (autodiff Jacobian)."""
    jac, _, eff = _point_functions(lens, z_source, cosmology)
    pts = np.stack([np.ravel(np.asarray(x_arcsec, dtype=float)), np.ravel(np.asarray(y_arcsec, dtype=float))], axis=1)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(np.shape(x_arcsec))
    J = np.asarray(jac(jnp.asarray(_padded(pts)), eff))[:n]
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    with np.errstate(divide="ignore"):
        return (1.0 / det).reshape(np.shape(x_arcsec))


def find_images(lens, beta_x: float, beta_y: float, z_source: float, cosmology: Cosmology | None = None,
                region=None, pixel_arcsec: float = 0.5, tol_arcsec: float = 1e-6, newton_steps: int = 30):
    """All image-plane positions whose rays land on the source-plane point (beta_x, beta_y).

    Triangle search: the region (xmin, xmax, ymin, ymax; default a 200 arcsec box about the frame
    origin) is tiled by a lattice of ``pixel_arcsec`` cells split into two triangles each; a
    triangle whose mapped image contains beta yields a candidate (barycentric interpolation),
    polished by Newton iterations on beta(theta) = beta with the autodiff Jacobian, and duplicates
    (within 10 tol) are merged. Returns an array (n, 2) of (x, y) arcsec, sorted by decreasing |mu|.
    """
    if region is None:
        region = (-100.0, 100.0, -100.0, 100.0)
    xmin, xmax, ymin, ymax = (float(v) for v in region)
    nx = int(np.ceil((xmax - xmin) / pixel_arcsec)) + 1
    ny = int(np.ceil((ymax - ymin) / pixel_arcsec)) + 1
    gx = np.linspace(xmin, xmax, nx)
    gy = np.linspace(ymin, ymax, ny)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    BX, BY = trace_points(lens, X, Y, z_source, cosmology)
    BX = BX.reshape(X.shape) - beta_x
    BY = BY.reshape(X.shape) - beta_y

    cands = []
    for tri in (((0, 0), (1, 0), (0, 1)), ((1, 1), (0, 1), (1, 0))):
        sl = [(slice(a, nx - 1 + a), slice(b, ny - 1 + b)) for a, b in tri]
        ax, ay = BX[sl[0]], BY[sl[0]]
        bx_, by_ = BX[sl[1]], BY[sl[1]]
        cx_, cy_ = BX[sl[2]], BY[sl[2]]
        # barycentric coordinates of the origin (beta) in the mapped triangle
        det = (bx_ - ax) * (cy_ - ay) - (cx_ - ax) * (by_ - ay)
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = ((-ax) * (cy_ - ay) - (cx_ - ax) * (-ay)) / det
            l2 = ((bx_ - ax) * (-ay) - (-ax) * (by_ - ay)) / det
        ok = (det != 0) & (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
        ii, jj = np.nonzero(ok)
        for i, j in zip(ii, jj):
            (a0, b0), (a1, b1), (a2, b2) = tri
            px = X[i + a0, j + b0] + l1[i, j] * (X[i + a1, j + b1] - X[i + a0, j + b0]) + l2[i, j] * (
                X[i + a2, j + b2] - X[i + a0, j + b0])
            py = Y[i + a0, j + b0] + l1[i, j] * (Y[i + a1, j + b1] - Y[i + a0, j + b0]) + l2[i, j] * (
                Y[i + a2, j + b2] - Y[i + a0, j + b0])
            cands.append((px, py))
    if not cands:
        return np.zeros((0, 2))
    pts = _newton_polish(lens, np.array(cands), beta_x, beta_y, z_source, cosmology, newton_steps)
    res = _residual(lens, pts, beta_x, beta_y, z_source, cosmology)
    pts = pts[res < max(tol_arcsec * 1e3, 1e-4)]
    merged: list = []
    for pt in pts:
        if not any(np.hypot(*(pt - q)) < max(10 * tol_arcsec, 1e-3) for q in merged):
            merged.append(pt)
    out = np.array(merged).reshape(-1, 2)
    if out.shape[0]:
        mu = np.abs(point_magnification(lens, out[:, 0], out[:, 1], z_source, cosmology))
        out = out[np.argsort(-mu)]
    return out


def trace_points(lens, x, y, z_source, cosmology, finite: bool = True):
    """beta (arcsec, flattened NumPy) of image-plane points: the compiled tracer, or ``source_positions`` in
    fixed-size chunks for lenses that compile it themselves (``source_positions_compiled``)."""
    if getattr(lens, "linear_efficiency", None) is None and getattr(lens, "source_positions_compiled", False):
        bx, by = chunked(lambda a, b: lens.source_positions(a, b, z_source, cosmology), x, y)
        return check_finite(bx, by) if finite else (bx, by)
    return shooter(lens, z_source, cosmology)(x, y, finite=finite)


def _residual(lens, pts, bx, by, z_source, cosmology):
    """Source-plane miss (arcsec) of each point; through the compiled tracer, so a point that Newton moved
    outside a map's footprint gets a large (or non-finite) miss instead of raising."""
    rx, ry = trace_points(lens, pts[:, 0], pts[:, 1], z_source, cosmology, finite=False)
    return np.hypot(np.asarray(rx) - bx, np.asarray(ry) - by)


def _newton_polish(lens, pts, bx, by, z_source, cosmology, steps):
    """``steps`` damped Newton steps on beta(theta) = (bx, by) from each of ``pts`` (n, 2); non-finite results
    fall back to their start."""
    _, step, eff = _point_functions(lens, z_source, cosmology)
    n = pts.shape[0]
    v = jnp.asarray(_padded(np.asarray(pts, dtype=float)))
    b = jnp.asarray([float(bx), float(by)])
    for _ in range(steps):
        v = step(v, b, eff)
    v = np.array(v)[:n]
    bad = ~np.all(np.isfinite(v), axis=1)
    v[bad] = pts[bad]
    return v
