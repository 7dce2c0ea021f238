"""Figures: critical curves and caustics, lensed HI images, mu_HI(M_HI) bands.

Every function returns the matplotlib Figure and never calls ``show``; the Agg backend is used
when no display is set, so figures render in CI and notebooks alike.
"""
from __future__ import annotations

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
    try:  # headless machines
        import os

        if not os.environ.get("DISPLAY"):
            matplotlib.use("Agg")
    except Exception:  # pragma: no cover
        pass

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from ..cosmology import Cosmology


def inverse_magnification_grid(lens, z_source: float, x_arcsec: np.ndarray, y_arcsec: np.ndarray,
                               cosmology: Cosmology | None = None, chunk: int = 1 << 15) -> np.ndarray:
    """det(d beta / d theta) = 1/mu on a grid of image-plane points (arcsec), by autodiff of the lens equation.

    Works for any LensModel, multi-plane models included, since it differentiates ``source_positions``.
    """

    def beta(v):
        bx, by = lens.source_positions(v[0], v[1], z_source, cosmology)
        return jnp.stack([bx, by])

    jac = jax.jit(jax.vmap(jax.jacfwd(beta)))
    pts = np.stack([np.ravel(x_arcsec), np.ravel(y_arcsec)], axis=1)
    out = np.empty(pts.shape[0])
    for s in range(0, pts.shape[0], chunk):
        blk = pts[s:s + chunk]
        n = blk.shape[0]
        if n < chunk:  # pad to one compiled shape
            blk = np.concatenate([blk, np.repeat(blk[-1:], chunk - n, axis=0)])
        J = np.asarray(jac(jnp.asarray(blk)))[:n]
        out[s:s + n] = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return out.reshape(np.shape(x_arcsec))


def critical_curves(lens, z_source: float, region, pixel_arcsec: float = 0.5, cosmology: Cosmology | None = None):
    """Critical curves (det A = 0) in the image plane and their caustics in the source plane.

    ``region`` = (xmin, xmax, ymin, ymax) arcsec in the lens frame. Returns two lists of (n, 2) arrays
    (x, y arcsec): the critical-curve polylines (marching squares on det A, via matplotlib's contour
    generator) and the caustics (the same vertices mapped through the lens equation).
    """
    import contourpy

    xmin, xmax, ymin, ymax = region
    gx = np.arange(xmin, xmax + 0.5 * pixel_arcsec, pixel_arcsec)
    gy = np.arange(ymin, ymax + 0.5 * pixel_arcsec, pixel_arcsec)
    X, Y = np.meshgrid(gx, gy)
    det = inverse_magnification_grid(lens, z_source, X, Y, cosmology)
    gen = contourpy.contour_generator(gx, gy, det)
    crit = [np.asarray(line) for line in gen.lines(0.0) if len(line) > 2]
    caus = []
    for line in crit:
        bx, by = lens.source_positions(jnp.asarray(line[:, 0]), jnp.asarray(line[:, 1]), z_source, cosmology)
        caus.append(np.stack([np.asarray(bx), np.asarray(by)], axis=1))
    return crit, caus


def plot_critical_curves(lens, z_source: float, region, pixel_arcsec: float = 0.5, observed=None, predicted=None,
                         cosmology: Cosmology | None = None, title: str | None = None):
    """Figure: critical curves (left, image plane) and caustics (right, source plane) at ``z_source``.

    ``observed`` / ``predicted``: optional (n, 2) arrays of image positions (arcsec, lens frame) marked
    on the image plane. Axes show arcsec East (increasing to the left, as on the sky) and North.
    """
    crit, caus = critical_curves(lens, z_source, region, pixel_arcsec, cosmology)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 5.2))
    for c in crit:
        a1.plot(c[:, 0], c[:, 1], color="crimson", lw=0.8)
    for c in caus:
        a2.plot(c[:, 0], c[:, 1], color="navy", lw=0.8)
    if observed is not None and len(observed):
        o = np.asarray(observed)
        a1.plot(o[:, 0], o[:, 1], "o", mfc="none", mec="k", ms=6, label="observed images")
    if predicted is not None and len(predicted):
        q = np.asarray(predicted)
        a1.plot(q[:, 0], q[:, 1], "+", color="darkorange", ms=7, label="predicted images")
    if observed is not None or predicted is not None:
        a1.legend(loc="upper right", fontsize=8)
    for a, t in ((a1, "image plane: critical curves"), (a2, "source plane: caustics")):
        a.set_aspect("equal")
        a.invert_xaxis()  # East to the left
        a.set_xlabel("x [arcsec East]")
        a.set_ylabel("y [arcsec North]")
        a.set_title(t, fontsize=10)
    a1.set_xlim(region[1], region[0])
    a1.set_ylim(region[2], region[3])
    fig.suptitle(title or f"{getattr(lens, 'name', 'lens')} at z_s = {z_source}")
    fig.tight_layout()
    return fig


def plot_lensed_image(image, wcs, title: str = "lensed HI", contours: int = 6):
    """Figure: a lensed image (Jy Hz / arcsec^2) on its celestial WCS with log-spaced contours."""
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection=wcs)
    im = ax.imshow(image, origin="lower", cmap="magma")
    pos = image[image > 0]
    if pos.size and contours:
        levels = np.geomspace(image.max() * 1e-2, image.max() * 0.9, contours)
        ax.contour(image, levels=levels, colors="w", linewidths=0.5)
    fig.colorbar(im, ax=ax, label="Jy Hz arcsec$^{-2}$")
    ax.set_xlabel("RA")
    ax.set_ylabel("Dec")
    ax.set_title(title)
    return fig
