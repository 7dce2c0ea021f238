"""Image-system residuals: source- and image-plane rms of a Lenstool model on a multiple-image catalogue.

:func:`check_images` recomputes what Lenstool writes to ``chires.dat`` (:class:`ImageCheck`, one
:class:`SystemCheck` per system). Its protocol, :class:`ImageCheckModel`, is Lenstool's: evaluation in
Lenstool coordinates (x West, y North) with one source redshift per point, the reference point of
those coordinates and the model file's optimised system redshifts; :class:`LenstoolModel` implements
it (other lens models are scored by :mod:`hilens_infer.images.scoring`). ``_solve_images`` is its
Newton image search.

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
* **Chi2pos** (``chi2_img``; ``sigma_pos=``): sum of |theta_pred - theta_obs|^2 / sigma_i^2, sigma_i^2 =
  a b of each image (``forme -10``) or ``sigposArcsec``^2; with the plain-mean barycentre the predicted
  images come from Lenstool's own triangle search (:func:`_lenstool_search`), an image it cannot
  reach counting zero; this reproduces the headers of Bergamini 2019 (69.90) and Caminha 2016 v2
  (36.94 vs 36.99). The 2017 CATS builds: |mu| barycentre and the Newton images (0.3 % or better).
  docs/architecture.md, "Image-system residuals and Chi2pos".
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol

import numpy as np

from ...cosmology import Cosmology
from ...errors import InputError
from ..catalogue import ImageCatalogue
from .frame import lenstool_to_radec


class ImageCheckModel(Protocol):
    """What :func:`check_images` uses of a lens model: Lenstool's (:class:`~hilens_infer.lens.lenstool.LenstoolModel`
    implements it): its name, lens-plane redshifts, optimised system redshifts ({system root: z}), the
    reference (RA, Dec, deg) of its Lenstool coordinates, the model file's cosmology (used when
    :func:`check_images` is given none), and evaluation in Lenstool coordinates (x West, y North, arcsec)
    with one source redshift per point."""

    name: str
    z_planes: list
    system_redshifts: dict
    cosmology: Cosmology

    @property
    def reference(self) -> tuple: ...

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
    chi2_pos: float | None = None            # Lenstool's image-plane chi2 of the system (None: no sigma)
    sigma_pos_arcsec: list = field(default_factory=list)           # per image: the positional error used
    found_lenstool: list = field(default_factory=list)             # per image: Lenstool's search found it
    chi2_pos_images: list = field(default_factory=list)            # per image chi2 terms

    def to_dict(self) -> dict:
        return {"id": self.id, "z": self.z, "n_images": self.n_images, "rms_source_arcsec": self.rms_source_arcsec,
                "rms_image_arcsec": self.rms_image_arcsec, "n_found": self.n_found, "image_ids": self.image_ids,
                "magnifications": self.magnifications, "source_offsets_arcsec": self.source_offsets_arcsec,
                "image_offsets_east_north": self.image_offsets_east_north,
                "barycentre_radec": list(self.barycentre_radec),
                "predicted_lenstool_arcsec": self.predicted_lenstool_arcsec,
                "chi2_pos": self.chi2_pos, "sigma_pos_arcsec": self.sigma_pos_arcsec,
                "found_lenstool": self.found_lenstool, "chi2_pos_images": self.chi2_pos_images}


@dataclass
class ImageCheck:
    model: str
    catalogue: str
    barycentre: str
    cosmology: str
    systems: list
    skipped: list
    sigma_pos: str | None = None     # how each image's positional error was set (None: no chi2_pos)

    @property
    def chi2_pos(self) -> float | None:
        """Lenstool's ``Chi2pos``: the sum of the systems' image-plane chi2 (None without a sigma)."""
        if self.sigma_pos is None:
            return None
        return float(sum(s.chi2_pos for s in self.systems))

    def by_id(self) -> dict:
        return {s.id: s for s in self.systems}

    def to_dict(self) -> dict:
        return {"model": self.model, "catalogue": self.catalogue, "barycentre": self.barycentre,
                "cosmology": self.cosmology, "sigma_pos": self.sigma_pos, "chi2_pos": self.chi2_pos,
                "systems": [s.to_dict() for s in self.systems],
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


# Lenstool's image search (e_unlens.c unlens_bc_single, e_im_prec.c, e_inthere.c), re-implemented
_LT_DMIN = 1e-4      # dimension.h DMIN: stop when |det| of the source triangle < DMIN^2
_LT_NITMAX = 100     # dimension.h NITMAX


def _same_side(t, p):
    """>= 0 where p lies on the same side of the line (t0, t1) as t2 (or on it); t (n, 3, 2), p (n, 2)."""
    ab = t[:, 1] - t[:, 0]
    cross_c = ab[:, 0] * (t[:, 2, 1] - t[:, 0, 1]) - ab[:, 1] * (t[:, 2, 0] - t[:, 0, 0])
    cross_p = ab[:, 0] * (p[:, 1] - t[:, 0, 1]) - ab[:, 1] * (p[:, 0] - t[:, 0, 0])
    return cross_c * cross_p


def _lenstool_search(model: ImageCheckModel, x0, y0, bx, by, z, dd, cosmo):
    """Lenstool's triangle walk towards the image of (bx, by) from each observed image (x0, y0).

    The start triangle has its corners at 2 dd above and (+-1.7 dd, -dd) about the observed image;
    each step splits the current image-plane triangle into four (corner midpoints), keeps the
    inner one when its source triangle holds the barycentre, a corner one grown 1.5x when that
    holds it, else steps outwards (a corner triangle reflected and grown 2x); it stops when the
    source triangle is smaller than DMIN^2 (|det|) or after NITMAX + 2 steps. Returns the
    barycentres of the final image and source triangles ((n, 2) each). Lenstool's test of the
    corner C triangle uses the same rotation twice (so its second test repeats the first); kept.
    """
    n = len(x0)
    P = np.stack([bx, by], axis=1)
    E = np.empty((n, 3, 2))
    E[:, 0] = np.stack([x0, y0 + 2 * dd], axis=1)
    E[:, 1] = np.stack([x0 + 1.7 * dd, y0 - dd], axis=1)
    E[:, 2] = np.stack([x0 - 1.7 * dd, y0 - dd], axis=1)
    z3 = np.repeat(np.asarray(z, dtype=float), 3)

    def transform(t):
        sx, sy = model.source_positions_lenstool(t[:, :, 0].ravel(), t[:, :, 1].ravel(), z3, cosmo)
        return np.stack([np.asarray(sx).reshape(n, 3), np.asarray(sy).reshape(n, 3)], axis=2)

    def rot_anti(t):      # P1: (b, c, a) <- (a, b, c), i.e. new a = c, b = a, c = b
        return t[:, [2, 0, 1]]

    def rot_clock(t):     # P2: new a = b, b = c, c = a
        return t[:, [1, 2, 0]]

    def zoom(t):          # sides x2 about (nearly) the same centre
        return (5 * t - t[:, [1, 2, 0]] - t[:, [2, 0, 1]]) / 3.0

    def zoom1(t):         # sides x1.5
        return (8 * t - t[:, [1, 2, 0]] - t[:, [2, 0, 1]]) / 6.0

    Es = transform(E)
    active = np.ones(n, dtype=bool)
    it = np.zeros(n, dtype=int)
    for _ in range(_LT_NITMAX + 3):
        if not active.any():
            break
        # interieur: Ia = mid(Eb, Ec), Ib = mid(Ea, Ec), Ic = mid(Ea, Eb)
        Ii = np.stack([(E[:, 1] + E[:, 2]) / 2, (E[:, 0] + E[:, 2]) / 2, (E[:, 0] + E[:, 1]) / 2], axis=1)
        Is = transform(Ii)
        sc = _same_side(Is, P)
        sb = _same_side(rot_anti(Is), P)
        sa = _same_side(rot_clock(Is), P)
        inner = (sa >= 0) & (sb >= 0) & (sc >= 0)
        Ri = Ii.copy()
        Rs = Is.copy()
        regrid = ~inner
        # corner A: (Ea, Ib, Ic)
        mA = ~inner & (sa < 0)
        mB = ~inner & ~mA & (sb < 0)
        mC = ~inner & ~mA & ~mB
        for m, corner in ((mA, 0), (mB, 1), (mC, 2)):
            Ri[m, corner] = E[m, corner]
            Rs[m, corner] = Es[m, corner]
        newi = Ri.copy()
        # corner A tests
        sAb = _same_side(rot_anti(Rs), P)
        sAc = _same_side(Rs, P)
        # corner B tests
        sBc = sAc
        sBa = _same_side(rot_clock(Rs), P)
        # corner C tests (Lenstool applies P2 twice to the same triangle: both tests are one)
        sCa = sBa
        a, b, c = Ri[:, 0], Ri[:, 1], Ri[:, 2]
        inA = mA & (sAc >= 0) & (sAb >= 0)
        inB = mB & (sBc >= 0) & (sBa >= 0)
        inC = mC & (sCa >= 0)
        grow1 = inA | inB | inC
        newi[grow1] = zoom1(Ri[grow1])
        out = regrid & ~grow1
        refl = Ri.copy()
        m = mA & ~inA & (sAc < 0)
        refl[m, 2] = a[m] + b[m] - c[m]
        m = mA & ~inA & ~(sAc < 0)
        refl[m, 1] = a[m] + c[m] - b[m]
        m = mB & ~inB & (sBc < 0)
        refl[m, 2] = a[m] + b[m] - c[m]
        m = mB & ~inB & ~(sBc < 0) & (sBa < 0)
        refl[m, 0] = c[m] + b[m] - a[m]
        m = mC & ~inC
        refl[m, 0] = c[m] + b[m] - a[m]
        newi[out] = zoom(refl[out])
        news = Rs.copy()
        if regrid.any():
            ts = transform(newi)
            news[regrid] = ts[regrid]
        E = np.where(active[:, None, None], newi, E)
        Es = np.where(active[:, None, None], news, Es)
        det = ((Es[:, 1, 0] - Es[:, 0, 0]) * (Es[:, 2, 1] - Es[:, 0, 1])
               - (Es[:, 1, 1] - Es[:, 0, 1]) * (Es[:, 2, 0] - Es[:, 0, 0]))
        small = np.abs(det) < _LT_DMIN ** 2
        stop = small | (it > _LT_NITMAX)
        it = np.where(active & ~small, it + 1, it)
        active &= ~stop
    return E.mean(axis=1), Es.mean(axis=1)


def _sigma_pos_spec(sigma_pos):
    """None, a positive number (arcsec, one error for every image) or "catalogue" (sqrt(a b) of each image)."""
    if sigma_pos is None:
        return None
    if isinstance(sigma_pos, str) and sigma_pos.strip().lower() == "catalogue":
        return "catalogue"
    try:
        v = float(sigma_pos)
    except (TypeError, ValueError):
        raise InputError(f"sigma_pos must be a positive number of arcsec or 'catalogue', got {sigma_pos!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(f"sigma_pos must be a positive number of arcsec or 'catalogue', got {sigma_pos!r}")
    return v


def check_images(model: ImageCheckModel, catalogue: ImageCatalogue, redshifts: Mapping[str, float] | None = None,
                 barycentre: str = "magnification", cosmology: Cosmology | None = None,
                 sigma_pos=None, search: str | None = None) -> ImageCheck:
    """Per-system source-plane and image-plane rms of a model on an image catalogue (module docstring).

    ``redshifts`` ({system label: z}, e.g. from :func:`redshifts_from_chires`) override, in this
    order, the model's optimised ``z_m_limit`` redshifts and the catalogue's. ``barycentre`` is
    ``"magnification"`` (|mu|-weighted, the 2017 CATS builds) or ``"mean"``. ``cosmology``
    defaults to the model's (to compare with Lenstool). Systems with fewer than 2 images or a
    redshift not behind the lens are listed in ``skipped`` with the reason. All systems are
    traced together (one compiled function for every redshift).

    ``sigma_pos`` adds Lenstool's image-plane chi2 (``Chi2pos``, module docstring): a number is
    one positional error (arcsec) for every image (``forme -1/-2`` with ``sigposArcsec``);
    ``"catalogue"`` takes each image's sigma^2 = a b from the catalogue (``forme -10``). None: no chi2.
    ``search`` decides which predicted images enter chi2_pos: ``"lenstool"`` (Lenstool's triangle
    walk, :func:`_lenstool_search`; an image it cannot reach counts zero, as in ``chi2_img``) or
    ``"newton"`` (the Newton images of the rms); default ``"lenstool"`` with ``barycentre="mean"``
    (the Lenstool source that has that barycentre: Bergamini 2019, Caminha 2016 v2) and ``"newton"``
    with ``"magnification"`` (the 2017 CATS builds, whose search found every image).
    """
    if barycentre not in ("magnification", "mean"):
        raise InputError(f"barycentre must be 'magnification' or 'mean', got {barycentre!r}")
    sigma = _sigma_pos_spec(sigma_pos)
    if search is None:
        search = "lenstool" if barycentre == "mean" else "newton"
    if search not in ("lenstool", "newton"):
        raise InputError(f"search must be 'lenstool' or 'newton', got {search!r}")
    cosmo = cosmology if cosmology is not None else model.cosmology
    redshifts = dict(redshifts or {})
    todo = []
    skipped = []
    for label, ims in catalogue.systems().items():
        root = ims[0].system_root
        if label in redshifts:
            z = float(redshifts[label])
        elif root in model.system_redshifts:
            z = float(model.system_redshifts[root])
        elif label in model.system_redshifts:      # 'z_m_limit 1 50a' names system "50" of images "50.a"
            z = float(model.system_redshifts[label])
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
        if sigma is not None:
            # Lenstool's own search (unlens_bc_single): start size from the source-plane miss
            # scaled by |mu|, capped at 0.4 x the smallest distance between the system's images
            dmin = np.empty_like(xl)
            for k in range(len(todo)):
                m = sid == k
                d = np.hypot(xl[m][:, None] - xl[m][None, :], yl[m][:, None] - yl[m][None, :])
                dmin[m] = np.min(d[~np.eye(m.sum(), dtype=bool)])
            mu_ok = np.where(np.isfinite(mu), mu, 0.0)
            dd = np.minimum(0.7 * ds * mu_ok, 0.4 * dmin)
            if search == "lenstool":
                (lx, ly), (lsx, lsy) = (v.T for v in _lenstool_search(model, xl, yl, bx, by, zz, dd, cosmo))
                lfound = np.hypot(lsx - bx, lsy - by) * mu_ok < 0.1
            else:
                lx, ly, lfound = px, py, found
            ldx = np.where(lfound, lx - xl, 0.0)
            ldy = np.where(lfound, ly - yl, 0.0)
            if sigma == "catalogue":
                s2 = np.array([im.a * im.b for _, _, ims in todo for im in ims])
                if not np.all(s2 > 0):
                    bad = [im.id for _, _, ims in todo for im in ims if not im.a * im.b > 0]
                    raise InputError(f"sigma_pos 'catalogue' needs a b > 0 for every image (forme -10); "
                                     f"{bad[:5]} have a b = 0")
            else:
                s2 = np.full(len(xl), float(sigma) ** 2)
            c2 = (ldx ** 2 + ldy ** 2) / s2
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
            if sigma is not None:
                s_ = systems[-1]
                s_.chi2_pos = float(np.sum(c2[m]))
                s_.sigma_pos_arcsec = [float(v) for v in np.sqrt(s2[m])]
                s_.found_lenstool = [bool(v) for v in lfound[m]]
                s_.chi2_pos_images = [float(v) for v in c2[m]]
    desc = None if sigma is None else ("catalogue sqrt(a b) per image (forme -10)" if sigma == "catalogue"
                                       else f"{float(sigma):g} arcsec for every image") + f", {search} search"
    return ImageCheck(model=model.name, catalogue=catalogue.path, barycentre=barycentre, cosmology=cosmo.name,
                      systems=systems, skipped=skipped, sigma_pos=desc)
