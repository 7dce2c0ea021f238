"""Image-system residuals: source- and image-plane rms of a lens model on a multiple-image catalogue.

:func:`check_images` recomputes what Lenstool writes to ``chires.dat`` (:class:`ImageCheck`, one
:class:`SystemCheck` per system), for any lens model with the Lenstool-coordinate evaluation
methods of :class:`ImageCheckModel` (``LenstoolModel`` has them); ``_solve_images`` is its Newton
image search. Imports ``catalogue``, ``cosmology`` and ``errors`` at module level; the Lenstool
frame's ``lenstool_to_radec`` only inside :func:`check_images` (``lens.lenstool`` re-exports this
module, so no import cycle).

Conventions
-----------
* **Image-system residuals** (``o_chi.c``, ``chi2_img`` under ``#ifdef CHIRES``; ``e_unlens.c``):
  images are grouped into systems by their id minus its last character (``indexCmp``: "2.1" and
  "2.3" are system "2."); each image is mapped to the source plane with its system's redshift;
  the barycentre B of a system's sources is weighted by |mu_i| of each image in the 2017 CATS
  builds that wrote these ``chires.dat`` files (``barycentre="magnification"``; the plain mean
  of the public ``bcentlist``, ``barycentre="mean"``, and ``weight_baryc.c``'s sqrt|mu| both miss
  ``chires.dat`` by >10 %); rmss = sqrt(mean_i |beta_i - B|^2); the predicted image of each
  observed image is the image of B found by a local search started at the observed position
  (``unlens_bc_single``; here: Newton's method on beta(theta) = B from the observed position),
  rmsi = sqrt(sum_i |theta_pred,i - theta_obs,i|^2 / n_found), an image not found counting as
  zero offset and not in n_found (as Lenstool).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol

import numpy as np

from ..cosmology import Cosmology
from ..errors import InputError
from .catalogue import ImageCatalogue


class ImageCheckModel(Protocol):
    """What :func:`check_images` uses of a lens model (:class:`~hilens_infer.lens.lenstool.LenstoolModel`
    has it): its name, lens-plane redshifts, optimised system redshifts ({system root: z}), the
    reference (RA, Dec) of its Lenstool coordinates, its default cosmology, and evaluation in
    Lenstool coordinates (x West, y North, arcsec) with one source redshift per point."""

    name: str
    z_planes: list
    system_redshifts: dict

    @property
    def reference(self) -> tuple: ...

    def _cosmo(self, cosmology): ...

    def radec_to_lenstool(self, ra_deg, dec_deg): ...

    def source_positions_lenstool(self, x_lt, y_lt, z_source, cosmology=None): ...

    def jacobian_lenstool(self, x_lt, y_lt, z_source, cosmology=None): ...

    def magnification_lenstool(self, x_lt, y_lt, z_source, cosmology=None): ...



# =============================================================================================
# image-system residuals (o_chi.c, chi2_img under CHIRES)
# =============================================================================================
@dataclass
class SystemCheck:
    """Source- and image-plane residuals of one multiple-image system (arcsec)."""

    id: str
    z: float
    n_images: int
    rms_source_arcsec: float
    rms_image_arcsec: float
    n_found: int
    image_ids: list
    magnifications: list
    source_offsets_arcsec: list      # |beta_i - B|
    image_offsets_east_north: list   # (dx East, dy North) predicted - observed, as chires.dat's dx, dy
    barycentre_radec: tuple
    predicted_lenstool_arcsec: list = field(default_factory=list)   # predicted images (x West, y North)

    def to_dict(self) -> dict:
        return {"id": self.id, "z": self.z, "n_images": self.n_images, "rms_source_arcsec": self.rms_source_arcsec,
                "rms_image_arcsec": self.rms_image_arcsec, "n_found": self.n_found, "image_ids": self.image_ids,
                "magnifications": self.magnifications, "source_offsets_arcsec": self.source_offsets_arcsec,
                "image_offsets_east_north": self.image_offsets_east_north,
                "barycentre_radec": list(self.barycentre_radec),
                "predicted_lenstool_arcsec": self.predicted_lenstool_arcsec}


@dataclass
class ImageCheck:
    model: str
    catalogue: str
    barycentre: str
    cosmology: str
    systems: list
    skipped: list

    def by_id(self) -> dict:
        return {s.id: s for s in self.systems}

    def to_dict(self) -> dict:
        return {"model": self.model, "catalogue": self.catalogue, "barycentre": self.barycentre,
                "cosmology": self.cosmology, "systems": [s.to_dict() for s in self.systems],
                "skipped": [{"id": i, "reason": r} for i, r in self.skipped]}


def _solve_images(model: ImageCheckModel, x0, y0, bx, by, z, cosmo, steps: int = 60, max_step: float = 1.0,
                  tol: float = 1e-7):
    """Newton's method on beta(theta) = (bx, by) from each (x0, y0) (Lenstool coordinates, arrays).

    ``z`` is one source redshift per point. Steps are capped at ``max_step`` arcsec (Newton can
    jump across a critical curve). Returns (x, y, found): found where the source-plane miss,
    scaled to the image plane by sqrt|mu|, is below 1 milliarcsec (Lenstool accepts < 0.1").
    """
    x = np.array(x0, dtype=float)
    y = np.array(y0, dtype=float)
    for _ in range(steps):
        sx, sy = model.source_positions_lenstool(x, y, z, cosmo)
        fx = np.asarray(sx) - bx
        fy = np.asarray(sy) - by
        J = np.asarray(model.jacobian_lenstool(x, y, z, cosmo))
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (J[:, 1, 1] * fx - J[:, 0, 1] * fy) / det
            dy = (-J[:, 1, 0] * fx + J[:, 0, 0] * fy) / det
        n = np.hypot(dx, dy)
        ok = np.isfinite(n)
        scale = np.where(n > max_step, max_step / np.where(n > 0, n, 1.0), 1.0)
        x = np.where(ok, x - scale * dx, x)
        y = np.where(ok, y - scale * dy, y)
        if np.all(ok & (n < tol)):
            break
    sx, sy = model.source_positions_lenstool(x, y, z, cosmo)
    mu = np.abs(model.magnification_lenstool(x, y, z, cosmo))
    miss = np.hypot(np.asarray(sx) - bx, np.asarray(sy) - by) * np.sqrt(np.where(np.isfinite(mu), mu, 0.0))
    found = np.isfinite(x) & np.isfinite(y) & (miss < 1e-3)
    return x, y, found


def check_images(model: ImageCheckModel, catalogue: ImageCatalogue, redshifts: Mapping[str, float] | None = None,
                 barycentre: str = "magnification", cosmology: Cosmology | None = None) -> ImageCheck:
    """Per-system source-plane and image-plane rms of a model on an image catalogue (module docstring).

    ``redshifts`` ({system label: z}, e.g. from :func:`redshifts_from_chires`) override, in this
    order, the model's optimised ``z_m_limit`` redshifts and the catalogue's. ``barycentre`` is
    ``"magnification"`` (|mu|-weighted, the 2017 CATS builds) or ``"mean"``. ``cosmology``
    defaults to the model's (to compare with Lenstool). Systems with fewer than 2 images or a
    redshift not behind the lens are listed in ``skipped`` with the reason. All systems are
    traced together (one compiled function for every redshift).
    """
    # the Lenstool frame, imported here: lens.lenstool re-exports this module (no import cycle)
    from ..lens.lenstool.frame import lenstool_to_radec

    if barycentre not in ("magnification", "mean"):
        raise InputError(f"barycentre must be 'magnification' or 'mean', got {barycentre!r}")
    cosmo = model._cosmo(cosmology)
    redshifts = dict(redshifts or {})
    todo = []
    skipped = []
    for label, ims in catalogue.systems().items():
        root = ims[0].system_root
        if label in redshifts:
            z = float(redshifts[label])
        elif root in model.system_redshifts:
            z = float(model.system_redshifts[root])
        else:
            z = float(ims[0].z)
        if len(ims) < 2:
            skipped.append((label, f"{len(ims)} image: a system needs at least 2"))
            continue
        if not z > model.z_planes[0]:
            skipped.append((label, f"z = {z:g} is not behind the lens (z_lens = {model.z_planes[0]:g}); "
                                   f"give its redshift (e.g. --z-from chires.dat)"))
            continue
        todo.append((label, z, ims))
    systems = []
    if todo:
        sid = np.concatenate([np.full(len(ims), k) for k, (_, _, ims) in enumerate(todo)])
        zz = np.concatenate([np.full(len(ims), z) for _, z, ims in todo])
        ra = np.array([im.ra_deg for _, _, ims in todo for im in ims])
        dec = np.array([im.dec_deg for _, _, ims in todo for im in ims])
        xl, yl = (np.asarray(v, dtype=float) for v in model.radec_to_lenstool(ra, dec))
        sx, sy = (np.asarray(v) for v in model.source_positions_lenstool(xl, yl, zz, cosmo))
        mu = np.abs(model.magnification_lenstool(xl, yl, zz, cosmo))
        bx = np.empty_like(sx)
        by = np.empty_like(sy)
        for k in range(len(todo)):
            m = sid == k
            w = mu[m] if barycentre == "magnification" else np.ones(m.sum())
            if not np.all(np.isfinite(w)) or np.sum(w) <= 0:
                w = np.ones(m.sum())
            bx[m] = np.sum(w * sx[m]) / np.sum(w)
            by[m] = np.sum(w * sy[m]) / np.sum(w)
        px, py, found = _solve_images(model, xl, yl, bx, by, zz, cosmo)
        px = np.where(found, px, xl)
        py = np.where(found, py, yl)
        dxe = -(px - xl)                     # East offset (chires.dat prints -dx of the West axis)
        dyn = py - yl
        ds = np.hypot(sx - bx, sy - by)
        for k, (label, z, ims) in enumerate(todo):
            m = sid == k
            nf = int(found[m].sum())
            rmss = float(np.sqrt(np.mean(ds[m] ** 2)))
            rmsi = float(np.sqrt(np.sum(dxe[m] ** 2 + dyn[m] ** 2) / nf)) if nf else float("nan")
            bra, bdec = lenstool_to_radec(bx[m][0], by[m][0], *model.reference)
            systems.append(SystemCheck(
                id=label, z=z, n_images=len(ims), rms_source_arcsec=rmss, rms_image_arcsec=rmsi, n_found=nf,
                image_ids=[im.id for im in ims], magnifications=[float(v) for v in mu[m]],
                source_offsets_arcsec=[float(v) for v in ds[m]],
                image_offsets_east_north=[(float(a), float(b)) for a, b in zip(dxe[m], dyn[m])],
                barycentre_radec=(float(bra), float(bdec)),
                predicted_lenstool_arcsec=[(float(a), float(b)) for a, b in zip(px[m], py[m])]))
    return ImageCheck(model=model.name, catalogue=catalogue.path, barycentre=barycentre, cosmology=cosmo.name,
                      systems=systems, skipped=skipped)
