"""JAX interpolation kernels of the deflection maps: pure functions, differentiable, jit-able.

Holds the frame -> pixel homography applied in ``jnp`` (``pixel_coords``), the bilinear / bicubic
interpolation of the ghost-padded maps with its footprint mask (``interp``), the footprint tolerance
``EDGE_TOL_PIX``, the tracer test ``is_tracer`` and Keys' ghost border of a map (``pad_keys``).

Interpolation (JAX; differentiable, jit-able): ``"bilinear"`` (default) or ``"bicubic"`` (Keys
1981, IEEE Trans. ASSP 29, 1153, cubic convolution, a = -1/2, i.e. Catmull-Rom, with Keys' boundary condition
f_-1 = 3 f_0 - 3 f_1 + f_2). Both are exact at pixel centres. The bilinear error on a cell of
sides h_x, h_y is bounded by (h_x^2/8) max|f_xx| + (h_y^2/8) max|f_yy| (tensor product of 1-D
linear interpolation, error h^2/8 max|f''|); cubic convolution is third-order, O(h^3).
Measured (tests/lens/test_deflection_map.py) on a cored isothermal sphere (b = 10", core s = 2")
sampled at h = 0.5": bilinear max |error| 0.088" (at the core; the local bound above is 0.156"
there and is never exceeded), bicubic 0.010"; both reproduce pixel-centre values to < 1e-10".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

EDGE_TOL_PIX = 1e-6


def is_tracer(*arrays) -> bool:
    """True if any of ``arrays`` is a JAX tracer (called inside jit/vmap/grad), i.e. its values are not known."""
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def _keys_weights(t):
    """Cubic-convolution weights (Keys 1981, a = -1/2) for offsets -1, 0, 1, 2; t in [0, 1]."""
    t2 = t * t
    t3 = t2 * t
    return (0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2), 0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2))


@jax.jit
def pixel_coords(h, x, y):
    """Pixel coordinates (i, j) of frame offsets ``x``, ``y`` [arcsec] through the homography ``h`` (3x3):
    (i, j, 1) ~ h (x, y, 1) (projective map, divided by its third component)."""
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w


def _interp_impl(ae, an, h, x, y, method):
    nyp, nxp = ae.shape
    nx, ny = nxp - 2, nyp - 2
    px, py = pixel_coords(h, x, y)
    inside = ((px >= -EDGE_TOL_PIX) & (px <= nx - 1 + EDGE_TOL_PIX)
              & (py >= -EDGE_TOL_PIX) & (py <= ny - 1 + EDGE_TOL_PIX))
    pxc = jnp.where(inside, jnp.clip(px, 0.0, nx - 1.0), 0.0)
    pyc = jnp.where(inside, jnp.clip(py, 0.0, ny - 1.0), 0.0)
    i0 = jnp.clip(jnp.floor(pxc), 0, nx - 2).astype(jnp.int32)
    j0 = jnp.clip(jnp.floor(pyc), 0, ny - 2).astype(jnp.int32)
    tx = pxc - i0
    ty = pyc - j0
    # padded arrays: map pixel (i, j) sits at [j + 1, i + 1]
    if method == "bilinear":
        wx = (1.0 - tx, tx)
        wy = (1.0 - ty, ty)
        offs = (0, 1)
    else:
        wx = _keys_weights(tx)
        wy = _keys_weights(ty)
        offs = (-1, 0, 1, 2)
    ve = jnp.zeros_like(pxc)
    vn = jnp.zeros_like(pxc)
    for b, oy in enumerate(offs):
        rows = j0 + 1 + oy
        for a, ox in enumerate(offs):
            cols = i0 + 1 + ox
            wgt = wy[b] * wx[a]
            ve = ve + wgt * ae[rows, cols]
            vn = vn + wgt * an[rows, cols]
    return jnp.where(inside, ve, 0.0), jnp.where(inside, vn, 0.0), inside


interp = jax.jit(_interp_impl, static_argnames=("method",))


def pad_keys(a: np.ndarray) -> None:
    """Fill the one-pixel ghost border of ``a`` in place (Keys 1981 boundary: f_-1 = 3 f_0 - 3 f_1 + f_2)."""
    a[0, 1:-1] = 3 * a[1, 1:-1] - 3 * a[2, 1:-1] + a[3, 1:-1]
    a[-1, 1:-1] = 3 * a[-2, 1:-1] - 3 * a[-3, 1:-1] + a[-4, 1:-1]
    a[:, 0] = 3 * a[:, 1] - 3 * a[:, 2] + a[:, 3]
    a[:, -1] = 3 * a[:, -2] - 3 * a[:, -3] + a[:, -4]
