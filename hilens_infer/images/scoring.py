"""Every lens model of a cluster scored on one common image set.

:func:`score_models` scores any lens models (Lenstool models, HFF deflection maps, analytic
lenses: anything with ``frame``, ``source_positions`` and ``footprint``) on an image set
(``sets``: :func:`~hilens_infer.images.common_image_set`) into a :class:`ScoreTable`;
:func:`predicted_images` is the one step (barycentre of a system's traced images, then its
images) behind each row; ``weights``: :func:`~hilens_infer.images.image_weights` turns the
scores into normalised model weights. ``hilens lens check-images @CLUSTER`` prints the table.

Method (docs/architecture.md, "Scoring every model on a common image set")
-------------------------------------------------------------------------
* **The common set** (``sets``). The systems of one catalogue with a spectroscopic redshift. Images
  outside any scored model's footprint are removed (and listed, with the model), then systems left
  with fewer than 2 images. Every model is evaluated at the same catalogue redshift of each system.
* **Source plane.** Each observed image theta_i is mapped to beta_i = theta_i - (D_LS/D_S)
  alpha(theta_i) (or the multi-plane equation) in the model's own cosmology; the system's
  barycentre B is the |mu_i|-weighted mean (the 2017 CATS convention,
  ``barycentre="magnification"``) or the plain mean; rms_source = sqrt(mean_i |beta_i - B|^2)
  over all images of all systems.
* **Image plane** (:func:`predicted_images`). The images of B are solved with
  :func:`~hilens_infer.raytrace.find_images` over the system's bounding box grown by
  ``match_radius_arcsec`` + 2", clipped to the model's footprint,
  and matched one-to-one to the observed images (minimum total distance, Hungarian algorithm);
  an observed image is *reproduced* when its match lies within ``match_radius_arcsec`` (default 3").
  rms_image = sqrt(mean |theta_pred - theta_obs|^2) over reproduced images (as Lenstool's rmsi);
  rms_image_all counts each image not reproduced at the match radius (a lower bound on its offset),
  so a model cannot improve its score by losing images. chi2_pos = sum over reproduced images of
  |theta_pred - theta_obs|^2 / sigma_pos^2 (sigma_pos stated, default 0.5"; images not reproduced
  count zero, as Lenstool's chi2_img).

Weights (``weights``, :func:`~hilens_infer.images.image_weights`): see its docstring; the default is
inverse-variance in rms_image_all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..cosmology import Cosmology, hff_cosmology
from ..errors import InputError
from ..lens.registry import expand_lens_specs, lens_descriptor_record, load_lens
from ..raytrace.imagefinding import find_images, point_magnification, trace_points
from ..lens import ImageCatalogue
from ..lens.base import model_cosmology, model_footprint
from .sets import DEFAULT_SIGMA_POS_ARCSEC, ImageSet, as_image_set
from .weights import image_weights

__all__ = ["DEFAULT_MATCH_RADIUS_ARCSEC", "SystemScore", "ModelScore", "ScoreTable", "PredictedImages",
           "predicted_images", "score_models"]

#: an observed image is reproduced when a predicted image lies within this distance (arcsec)
DEFAULT_MATCH_RADIUS_ARCSEC = 3.0


@dataclass
class SystemScore:
    """One system under one model: per-image source offsets, matched predicted images (arcsec)."""

    id: str
    z: float
    image_ids: list
    magnifications: list              # signed mu at the observed images
    source_offsets_arcsec: list       # |beta_i - B|
    image_offsets_arcsec: list        # |theta_pred - theta_obs| of reproduced images; None where not reproduced
    n_predicted: int                  # images of B found in the search box
    rms_source_arcsec: float

    @property
    def n_images(self) -> int:
        """Observed images of the system."""
        return len(self.image_ids)

    @property
    def n_not_reproduced(self) -> int:
        """Observed images with no predicted image within the match radius."""
        return sum(d is None for d in self.image_offsets_arcsec)

    def to_dict(self) -> dict:
        """Plain-dict record (offsets in arcsec)."""
        return {"id": self.id, "z": self.z, "n_images": self.n_images, "image_ids": self.image_ids,
                "magnifications": self.magnifications, "source_offsets_arcsec": self.source_offsets_arcsec,
                "image_offsets_arcsec": self.image_offsets_arcsec, "n_predicted": self.n_predicted,
                "n_not_reproduced": self.n_not_reproduced, "rms_source_arcsec": self.rms_source_arcsec}


@dataclass
class ModelScore:
    """One model on the common image set (module docstring for the definitions; arcsec)."""

    model: str
    team: str | None
    method: str | None
    cosmology: str
    n_systems: int
    n_images: int
    n_outside_footprint: int          # images of the input set outside this model's footprint
    rms_source_arcsec: float
    rms_image_arcsec: float           # reproduced images only (none reproduced: inf; None in to_dict)
    rms_image_all_arcsec: float       # images not reproduced counted at the match radius
    n_not_reproduced: int
    chi2_pos: float
    systems: list

    def to_dict(self) -> dict:
        """Plain-dict record (rms in arcsec)."""
        return {"model": self.model, "team": self.team, "method": self.method, "cosmology": self.cosmology,
                "n_systems": self.n_systems, "n_images": self.n_images,
                "n_outside_footprint": self.n_outside_footprint, "rms_source_arcsec": self.rms_source_arcsec,
                "rms_image_arcsec": self.rms_image_arcsec if math.isfinite(self.rms_image_arcsec) else None,
                "rms_image_all_arcsec": self.rms_image_all_arcsec,
                "n_not_reproduced": self.n_not_reproduced, "chi2_pos": self.chi2_pos,
                "systems": [s.to_dict() for s in self.systems]}


@dataclass
class ScoreTable:
    """One cluster's table: every model on one image set. ``rows`` are :class:`ModelScore`."""

    image_set: ImageSet
    rows: list
    sigma_pos_arcsec: float
    match_radius_arcsec: float
    barycentre: str
    pixel_arcsec: float

    @property
    def models(self) -> list:
        """Model names, in row order."""
        return [r.model for r in self.rows]

    def weights(self, method: str = "inverse-variance") -> dict:
        """{model: weight} from :func:`image_weights`."""
        return dict(zip(self.models, (float(w) for w in image_weights(self.rows, method))))

    def row(self, model: str) -> ModelScore:
        """The row of ``model`` (InputError naming the models there if absent)."""
        for r in self.rows:
            if r.model == model:
                return r
        raise InputError(f"model {model!r} is not in the table ({', '.join(self.models)})")

    def table(self) -> str:
        """The text table (``hilens lens check-images @CLUSTER``): one row per model, weights, exclusions."""
        iset = self.image_set
        wi, wt = self.weights("inverse-variance"), self.weights("tempered")
        lines = [f"# cluster {iset.cluster or '-'}: image set {iset.source} ({iset.path}): {iset.n_systems} systems, "
                 f"{iset.n_images} images",
                 f"# selection: {iset.rule}",
                 f"# chi2_pos with sigma_pos = {self.sigma_pos_arcsec:g}\" for every image; reproduced: a predicted image "
                 f"within {self.match_radius_arcsec:g}\" (rms_img_all counts the others at {self.match_radius_arcsec:g}\"); "
                 f"barycentre {self.barycentre}; image search lattice {self.pixel_arcsec:g}\""]
        cols = ["model", "team", "n_sys", "n_img", "n_outside", "rms_src\"", "rms_img\"", "rms_img_all\"",
                "not_reproduced", "chi2_pos", "w_inv_var", "w_tempered"]
        table = [[r.model, r.team or "-", str(r.n_systems), str(r.n_images), str(r.n_outside_footprint),
                  f"{r.rms_source_arcsec:.3f}", f"{r.rms_image_arcsec:.3f}", f"{r.rms_image_all_arcsec:.3f}",
                  str(r.n_not_reproduced), f"{r.chi2_pos:.1f}", f"{wi[r.model]:.3f}", f"{wt[r.model]:.3f}"]
                 for r in self.rows]
        widths = [max([len(h)] + [len(t[i]) for t in table]) for i, h in enumerate(cols)]
        lines.append("  ".join(h.ljust(w) for h, w in zip(cols, widths)).rstrip())
        lines += ["  ".join(v.ljust(w) for v, w in zip(t, widths)).rstrip() for t in table]
        lines.append("# w_inv_var = s^-2 / sum s^-2, w_tempered ~ exp(-s^2 / (2 s_min^2)), s = rms_img_all "
                     "(hilens_infer.images.image_weights)")
        for i, why in iset.excluded:
            lines.append(f"# excluded {i}: {why}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Plain-dict record: the image set, settings, every row and the weights of each method."""
        return {"cluster": self.image_set.cluster, "image_set": self.image_set.to_dict(),
                "sigma_pos_arcsec": self.sigma_pos_arcsec, "match_radius_arcsec": self.match_radius_arcsec,
                "barycentre": self.barycentre, "pixel_arcsec": self.pixel_arcsec,
                "models": [r.to_dict() for r in self.rows],
                "weights": {m: self.weights(m) for m in ("inverse-variance", "tempered", "equal")}}


def _model_cosmology(model, cosmology) -> Cosmology:
    if isinstance(cosmology, Cosmology):
        return cosmology
    if cosmology == "planck15":
        return Cosmology.planck15()
    if cosmology != "model":
        raise InputError(f"cosmology must be 'model', 'planck15' or a Cosmology, got {cosmology!r}")
    return model_cosmology(model, fallback=hff_cosmology())   # the HFF map teams' flat 70/0.3


def _inside(model, x, y) -> np.ndarray:
    """Boolean: inside the model's domain (``inside`` if it has one, else its footprint box; None: everywhere)."""
    fn = getattr(model, "inside", None)
    if callable(fn):
        return np.asarray(fn(x, y), dtype=bool)
    fp = model_footprint(model)
    if fp is None:
        return np.ones(np.shape(x), dtype=bool)
    return (x >= fp[0]) & (x <= fp[1]) & (y >= fp[2]) & (y <= fp[3])


def _offsets(model, ims):
    x, y = model.frame.to_offsets(np.array([im.ra_deg for im in ims]), np.array([im.dec_deg for im in ims]))
    return np.asarray(x, dtype=float), np.asarray(y, dtype=float)


def _match(obs: np.ndarray, pred: np.ndarray, radius: float) -> list:
    """Per observed image the distance to its one-to-one matched predicted image (None beyond ``radius``)."""
    from scipy.optimize import linear_sum_assignment

    out: list = [None] * len(obs)
    if len(pred) == 0:
        return out
    d = np.hypot(obs[:, None, 0] - pred[None, :, 0], obs[:, None, 1] - pred[None, :, 1])
    r, c = linear_sum_assignment(d)
    for i, j in zip(r, c):
        if d[i, j] <= radius:
            out[i] = float(d[i, j])
    return out


def _descriptor_field(model, key):
    rec = lens_descriptor_record(model) or {}
    return rec.get(key)


@dataclass(frozen=True)
class PredictedImages:
    """One system through one model (:func:`predicted_images`); positions in the model's frame [arcsec].

    ``observed`` (n, 2): the observed images; ``traced`` (n, 2): their source-plane positions beta_i;
    ``magnification`` (n,): signed point magnification mu_i at them; ``barycentre``: (x, y) of the source
    (|mu|-weighted or plain mean of beta_i); ``predicted`` (m, 2): the images of the barycentre, sorted by
    decreasing |mu|; ``region``: (xmin, xmax, ymin, ymax) of the image search.
    """

    observed: np.ndarray
    traced: np.ndarray
    magnification: np.ndarray
    barycentre: tuple
    predicted: np.ndarray
    region: tuple


def predicted_images(model, images, z: float, cosmology: Cosmology | None = None, *, region=None,
                     margin_arcsec: float = DEFAULT_MATCH_RADIUS_ARCSEC + 2.0, pixel_arcsec: float = 0.25,
                     barycentre: str = "magnification") -> PredictedImages:
    """The images a lens model predicts for one multiple-image system: barycentre of the traced images, then its images.

    ``images``: the system's observed images (objects with ``ra_deg``, ``dec_deg`` [deg], e.g.
    :class:`~hilens_infer.lens.MultipleImage`); ``z``: the system's redshift; ``cosmology``: distances D_LS/D_S
    (None: the model's default). Each image theta_i is traced to beta_i (the image search's own compiled tracer,
    :func:`~hilens_infer.raytrace.imagefinding.trace_points`); the barycentre B is the |mu_i|-weighted mean
    (``barycentre="magnification"``, the 2017 CATS convention; the plain mean if the weights are not finite and
    positive) or the plain mean (``"mean"``); the images of B are solved with
    :func:`~hilens_infer.raytrace.find_images` on a lattice of ``pixel_arcsec`` over ``region`` (xmin, xmax, ymin,
    ymax arcsec; default the images' bounding box grown by ``margin_arcsec``, clipped to the model's footprint).
    """
    if barycentre not in ("magnification", "mean"):
        raise InputError(f"barycentre must be 'magnification' or 'mean', got {barycentre!r}")
    x, y = _offsets(model, images)
    # the search's own compiled tracer (padded chunks: no compilation per system size)
    bx, by = trace_points(model, x, y, z, cosmology)
    mu = np.asarray(point_magnification(model, x, y, z, cosmology), dtype=float)
    w = np.abs(mu) if barycentre == "magnification" else np.ones_like(mu)
    if not (np.all(np.isfinite(w)) and w.sum() > 0):
        w = np.ones_like(mu)
    cx, cy = float(np.sum(w * bx) / w.sum()), float(np.sum(w * by) / w.sum())
    if region is None:
        pad = margin_arcsec
        reg = [x.min() - pad, x.max() + pad, y.min() - pad, y.max() + pad]
        fp = model_footprint(model)
        if fp is not None:    # a map's search stays inside it (outside, a traced map deflects by 0)
            eps = 1e-3
            reg = [max(reg[0], fp[0] + eps), min(reg[1], fp[1] - eps), max(reg[2], fp[2] + eps),
                   min(reg[3], fp[3] - eps)]
        region = tuple(reg)
    pred = find_images(model, cx, cy, z, cosmology, region=tuple(region), pixel_arcsec=pixel_arcsec)
    return PredictedImages(observed=np.stack([x, y], axis=1), traced=np.stack([np.asarray(bx), np.asarray(by)], axis=1),
                           magnification=mu, barycentre=(cx, cy), predicted=pred, region=tuple(region))


def _score_one(model, systems, redshifts, n_outside, cosmo, barycentre, sigma, radius, pixel) -> ModelScore:
    scores = []
    for label, ims in systems:
        z = redshifts[label]
        p = predicted_images(model, ims, z, cosmo, margin_arcsec=radius + 2.0, pixel_arcsec=pixel,
                             barycentre=barycentre)
        mu = p.magnification
        ds = np.hypot(p.traced[:, 0] - p.barycentre[0], p.traced[:, 1] - p.barycentre[1])
        pred = p.predicted
        if len(pred):
            pred = pred[_inside(model, pred[:, 0], pred[:, 1])]
        offs = _match(p.observed, pred, radius)
        scores.append(SystemScore(id=label, z=z, image_ids=[im.id for im in ims],
                                  magnifications=[float(v) for v in mu], source_offsets_arcsec=[float(v) for v in ds],
                                  image_offsets_arcsec=offs, n_predicted=int(len(pred)),
                                  rms_source_arcsec=float(np.sqrt(np.mean(ds ** 2)))))
    ds_all = np.concatenate([s.source_offsets_arcsec for s in scores])
    d_rep = np.array([d for s in scores for d in s.image_offsets_arcsec if d is not None])
    n_img = int(ds_all.size)
    n_miss = n_img - int(d_rep.size)
    rms_i = float(np.sqrt(np.mean(d_rep ** 2))) if d_rep.size else math.inf
    rms_all = float(np.sqrt((np.sum(d_rep ** 2) + n_miss * radius ** 2) / n_img))
    return ModelScore(model=model.name, team=_descriptor_field(model, "team"),
                      method=_descriptor_field(model, "method"), cosmology=cosmo.name, n_systems=len(scores),
                      n_images=n_img, n_outside_footprint=n_outside,
                      rms_source_arcsec=float(np.sqrt(np.mean(ds_all ** 2))), rms_image_arcsec=rms_i,
                      rms_image_all_arcsec=rms_all, n_not_reproduced=n_miss,
                      chi2_pos=float(np.sum(d_rep ** 2) / sigma ** 2), systems=scores)


def score_models(models: Sequence, images=None, *, cluster: str | None = None,
                 sigma_pos_arcsec: float = DEFAULT_SIGMA_POS_ARCSEC,
                 match_radius_arcsec: float = DEFAULT_MATCH_RADIUS_ARCSEC, barycentre: str = "magnification",
                 pixel_arcsec: float = 0.25, cosmology="model") -> ScoreTable:
    """Score lens models on one common image set (module docstring); returns a :class:`ScoreTable`.

    ``models``: lens models or specs for :func:`~hilens_infer.lens.registry.load_lens` (``@CLUSTER``
    expands). ``images``: an :class:`ImageSet`, an :class:`ImageCatalogue` (every system with z > 0), a
    lens-descriptor name or catalogue file (:func:`common_image_set`), or None for the cluster's default
    (``cluster``, else the cluster of the first model's descriptor). The set is restricted to the
    images inside every model's footprint; what that removes is appended to ``image_set.excluded``.
    ``sigma_pos_arcsec``: the stated positional error of chi2_pos; ``match_radius_arcsec``: how far
    a predicted image may lie from its observed image to count as reproducing it; ``pixel_arcsec``:
    lattice of the image search; ``cosmology``: ``"model"`` (each model's own: a Lenstool file's, else
    :func:`~hilens_infer.cosmology.hff_cosmology`), ``"planck15"`` or a :class:`Cosmology` (distances D_LS/D_S).
    """
    if barycentre not in ("magnification", "mean"):
        raise InputError(f"barycentre must be 'magnification' or 'mean', got {barycentre!r}")
    for nm, v in (("sigma_pos_arcsec", sigma_pos_arcsec), ("match_radius_arcsec", match_radius_arcsec),
                  ("pixel_arcsec", pixel_arcsec)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"{nm} must be a positive number of arcsec, got {v!r}")
    if isinstance(models, str) or not isinstance(models, Sequence):
        models = [models]
    loaded = []
    for m in models:
        if isinstance(m, str):
            loaded.extend(load_lens(s) for s in expand_lens_specs([m]))
        else:
            loaded.append(m)
    if not loaded:
        raise InputError("score_models needs at least one lens model")
    names = [m.name for m in loaded]
    if len(set(names)) != len(names):
        raise InputError(f"two models have the same name ({names}): the table is keyed by name")
    if cluster is None:
        cluster = next((c for c in (_descriptor_field(m, "cluster") for m in loaded) if c), None)
    iset = as_image_set(images, cluster)
    systems = iset.catalogue.systems()
    # the footprint restriction: an image outside any model's map is removed for every model
    inside_all = {}
    n_out = {}
    for m in loaded:
        n = 0
        for label, ims in systems.items():
            x, y = _offsets(m, ims)
            ok = _inside(m, x, y)
            n += int((~ok).sum())
            for im, k in zip(ims, ok):
                inside_all.setdefault(im.id, []).append(None if k else m.name)
        n_out[m.name] = n
    excluded = list(iset.excluded)
    keep = []
    for label, ims in systems.items():
        inside = []
        for im in ims:
            outside_of = [nm for nm in inside_all[im.id] if nm is not None]
            if outside_of:
                excluded.append((im.id, f"outside the footprint of {', '.join(outside_of)}"))
            else:
                inside.append(im)
        if len(inside) < 2:
            if len(inside) < len(ims):
                excluded.append((label, f"{len(inside)} image(s) left inside every model's footprint"))
            continue
        keep.append((label, inside))
    if not keep:
        raise InputError(f"no system of {iset.path} keeps 2 images inside every model's footprint "
                         f"({', '.join(names)})")
    common = ImageSet(cluster=iset.cluster, source=iset.source, path=iset.path,
                      catalogue=ImageCatalogue(iset.path, [im for _, ims in keep for im in ims],
                                               iset.catalogue.excluded),
                      redshifts={lab: iset.redshifts[lab] for lab, _ in keep}, excluded=excluded, rule=iset.rule)
    rows = [_score_one(m, keep, common.redshifts, n_out[m.name], _model_cosmology(m, cosmology), barycentre,
                       float(sigma_pos_arcsec), float(match_radius_arcsec), float(pixel_arcsec)) for m in loaded]
    return ScoreTable(image_set=common, rows=rows, sigma_pos_arcsec=float(sigma_pos_arcsec),
                      match_radius_arcsec=float(match_radius_arcsec), barycentre=barycentre,
                      pixel_arcsec=float(pixel_arcsec))
