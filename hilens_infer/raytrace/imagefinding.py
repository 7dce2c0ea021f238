"""Point-source quantities and image finding: :func:`point_magnification` (autodiff Jacobian) and
:func:`find_images` (triangle search on a lattice, Newton polish, merging).

Imports ``cosmology`` and the raytrace submodule ``tracer`` only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology
from .tracer import _shooter


def point_magnification(lens, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
    """Signed point magnification 1/det(d beta / d theta) at image-plane positions (autodiff Jacobian)."""

    def beta(v):
        bx, by = lens.source_positions(v[0], v[1], z_source, cosmology)
        return jnp.stack([bx, by])

    jac = jax.jit(jax.vmap(jax.jacfwd(beta)))
    pts = jnp.stack([jnp.ravel(jnp.asarray(x_arcsec, dtype=jnp.float64)),
                     jnp.ravel(jnp.asarray(y_arcsec, dtype=jnp.float64))], axis=1)
    J = jac(pts)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return np.asarray(1.0 / det).reshape(np.shape(x_arcsec))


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
    shoot = _shooter(lens, z_source, cosmology)
    BX, BY = shoot(X, Y)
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


def _residual(lens, pts, bx, by, z_source, cosmology):
    rx, ry = lens.source_positions(jnp.asarray(pts[:, 0]), jnp.asarray(pts[:, 1]), z_source, cosmology)
    return np.hypot(np.asarray(rx) - bx, np.asarray(ry) - by)


def _newton_polish(lens, pts, bx, by, z_source, cosmology, steps):
    def beta(v):
        rx, ry = lens.source_positions(v[0], v[1], z_source, cosmology)
        return jnp.stack([rx - bx, ry - by])

    @jax.jit
    def step(v):
        f = jax.vmap(beta)(v)
        J = jax.vmap(jax.jacfwd(beta))(v)
        dv = jnp.linalg.solve(J, f[..., None])[..., 0]
        # damp long steps: Newton can jump across a critical curve
        n = jnp.linalg.norm(dv, axis=1, keepdims=True)
        dv = jnp.where(n > 1.0, dv / n, dv)
        return v - dv

    v = jnp.asarray(pts)
    for _ in range(steps):
        v = step(v)
    v = np.array(v)
    bad = ~np.all(np.isfinite(v), axis=1)
    v[bad] = pts[bad]
    return v
