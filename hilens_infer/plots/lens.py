"""Lens figures: critical curves and caustics, with observed and predicted multiple images; lensed HI images.

Every figure function takes ``ax=None`` (draws into given axes, else a new figure), returns the matplotlib
Figure, never calls ``show`` or ``matplotlib.use`` and writes nothing (the caller saves).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from ..cosmology import Cosmology
from ..errors import InputError
from ..lens.base import model_cosmology
from ..lens.lenstool import read_image_catalogue
from ..raytrace import find_images, point_magnification
from ..raytrace.tracer import padded_source_positions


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
                         cosmology: Cosmology | None = None, title: str | None = None, ax=None):
    """Figure: critical curves (left, image plane) and caustics (right, source plane) at ``z_source``.

    ``observed`` / ``predicted``: optional (n, 2) arrays of image positions (arcsec, lens frame) marked
    on the image plane. Axes show arcsec East (increasing to the left, as on the sky) and North.
    ``ax``: a pair of axes (image plane, source plane) to draw into; default a new 11 x 5.2 in figure.
    """
    crit, caus = critical_curves(lens, z_source, region, pixel_arcsec, cosmology)
    if ax is None:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 5.2))
    else:
        a1, a2 = ax
        fig = a1.figure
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


def plot_lensed_image(image, wcs, title: str = "lensed HI", contours: int = 6, ax=None):
    """Figure: a lensed image (Jy Hz / arcsec^2) on its celestial WCS with log-spaced contours.

    ``ax``: axes with the ``wcs`` projection to draw into; default a new 6 x 5.5 in figure."""
    if ax is None:
        fig = plt.figure(figsize=(6, 5.5))
        ax = fig.add_subplot(projection=wcs)
    else:
        fig = ax.figure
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


# =============================================================================================
# a lens model's field: critical curves with observed and predicted multiple images
# =============================================================================================
def default_region(model, half_width_arcsec: float = 80.0) -> tuple:
    """(xmin, xmax, ymin, ymax) arcsec (x East, y North) of the model's field (``field_box()``, a Lenstool
    ``champ`` block), else +-``half_width_arcsec``."""
    box = model.field_box() if callable(getattr(model, "field_box", None)) else None
    if box is not None:
        return box
    h = float(half_width_arcsec)
    return (-h, h, -h, h)


class _PaddedView:
    """A view of a lens model whose ``source_positions`` pads concrete 1-D inputs (one compilation for many
    critical-curve polylines, :func:`~hilens_infer.raytrace.tracer.padded_source_positions`); same results."""

    def __init__(self, model):
        self._model = model
        self.name = model.name
        self.z_lens = model.z_lens
        self.frame = model.frame

    def __getattr__(self, item):
        return getattr(self._model, item)

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        return self._model.deflection_arcsec(x_arcsec, y_arcsec)

    def footprint(self):
        return self._model.footprint()

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        return padded_source_positions(self._model, x_arcsec, y_arcsec, z_source, cosmology)


def _system_redshift(model, label: str, images) -> float:
    root = images[0].system_root
    sysz = getattr(model, "system_redshifts", {}) or {}
    if root in sysz:
        return float(sysz[root])
    if label in sysz:
        return float(sysz[label])
    return float(images[0].z)


def select_systems(model, catalogue, z_source: float, dz: float = 0.05, all_systems: bool = False):
    """The catalogue's systems to mark at ``z_source``: ([(label, z_sys, images)], [(label, reason)]).

    z_sys is the model's optimised redshift of the system (``z_m_limit``), else the catalogue's;
    kept when |z_sys - z_source| < ``dz`` (all with ``all_systems``); systems not behind the lens
    are returned as skipped.
    """
    cat = catalogue if hasattr(catalogue, "systems") else read_image_catalogue(catalogue)
    keep, skipped = [], []
    for label, ims in cat.systems().items():
        zs = _system_redshift(model, label, ims)
        if not all_systems and not abs(zs - float(z_source)) < dz:
            continue
        if not zs > model.z_lens:
            skipped.append((label, f"z = {zs:g} is not behind the lens"))
            continue
        keep.append((label, zs, ims))
    return keep, skipped


def lens_figure(model, z_source: float, *, catalogue=None, region=None, pixel_arcsec: float = 0.5,
                all_systems: bool = False, dz: float = 0.05, cosmology: Cosmology | None = None,
                title: str | None = None, ax=None):
    """Critical curves / caustics at ``z_source`` with observed and predicted multiple images.

    ``catalogue``: an :class:`~hilens_infer.lens.ImageCatalogue` or a path; the systems
    with |z_sys - z_source| < ``dz`` (all with ``all_systems``) are marked: observed images (model
    frame offsets of their RA/Dec) and the images predicted by the model for the |mu|-weighted
    barycentre of their sources (as Lenstool, ``check_images``), found with
    :func:`hilens_infer.raytrace.find_images` over ``region`` at the system's own redshift
    (z_sys: the model's optimised value, else the catalogue's). ``region``: (xmin, xmax, ymin,
    ymax) arcsec, default :func:`default_region`. The critical curves come from
    :func:`plot_critical_curves` (autodiff of ``source_positions``, so
    multi-plane models work). ``cosmology``: of the ray tracing (default the model's own, else Planck 2015).

    ``ax``: a pair of axes (image plane, source plane) to draw into (:func:`plot_critical_curves`).
    Returns ``(fig, info)``; ``info`` has ``region``, ``critical_curves`` (list of (n, 2) arrays,
    arcsec), ``systems`` (per marked system: ``id``, ``z``, ``observed`` (n, 2), ``magnification``
    (signed, at the observed images), ``predicted`` (m, 2)) and ``skipped`` [(id, reason)].
    """
    cosmo = cosmology or model_cosmology(model, fallback=Cosmology.planck15())
    z_source = float(z_source)
    if not z_source > model.z_lens:
        raise InputError(f"--z {z_source:g} must be larger than the lens redshift {model.z_lens:g}")
    region = tuple(float(v) for v in (region if region is not None else default_region(model)))
    if len(region) != 4 or not (region[0] < region[1] and region[2] < region[3]):
        raise InputError(f"region must be xmin,xmax,ymin,ymax with xmin < xmax and ymin < ymax, got {region}")
    if not (pixel_arcsec > 0):
        raise InputError(f"--pixel must be > 0 arcsec, got {pixel_arcsec}")
    systems = []
    skipped = []
    if catalogue is not None:
        chosen, skipped = select_systems(model, catalogue, z_source, dz, all_systems)
        for label, zs, ims in chosen:
            ox, oy = model.frame.to_offsets(np.array([im.ra_deg for im in ims]), np.array([im.dec_deg for im in ims]))
            obs = np.stack([np.asarray(ox, dtype=float), np.asarray(oy, dtype=float)], axis=1)
            bx, by = (np.asarray(v) for v in model.source_positions(jnp.asarray(obs[:, 0]), jnp.asarray(obs[:, 1]),
                                                                   zs, cosmo))
            mu = np.asarray(point_magnification(model, obs[:, 0], obs[:, 1], zs, cosmo))
            w = np.abs(mu)
            if not (np.all(np.isfinite(w)) and w.sum() > 0):
                w = np.ones_like(w)
            bcx, bcy = float(np.sum(w * bx) / w.sum()), float(np.sum(w * by) / w.sum())
            pred = find_images(model, bcx, bcy, zs, cosmo, region=region, pixel_arcsec=pixel_arcsec)
            systems.append({"id": label, "z": zs, "observed": obs, "magnification": mu, "predicted": pred,
                            "barycentre": (bcx, bcy)})
    observed = np.concatenate([s["observed"] for s in systems]) if systems else None
    predicted = (np.concatenate([s["predicted"] for s in systems if len(s["predicted"])] or [np.zeros((0, 2))])
                 if systems else None)
    fig = plot_critical_curves(_PaddedView(model), z_source, region, pixel_arcsec, observed=observed,
                               predicted=predicted,
                               cosmology=cosmo, title=title or f"{model.name}: z_s = {z_source:g}", ax=ax)
    a1 = fig.axes[0] if ax is None else ax[0]
    crit = [np.asarray(ln.get_xydata()) for ln in a1.lines if ln.get_color() == "crimson"]
    for s in systems:
        c = s["observed"].mean(axis=0)
        a1.annotate(s["id"], (c[0], c[1]), fontsize=7, color="k", xytext=(4, 4), textcoords="offset points")
    return fig, {"region": region, "critical_curves": crit, "systems": systems, "skipped": skipped,
                 "cosmology": cosmo.name}
