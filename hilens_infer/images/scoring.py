"""Every lens model of a cluster scored on one common image set, and team weights from that reproduction.

:func:`common_image_set` picks the image set (spectroscopic systems of one named catalogue),
:func:`score_models` scores any lens models on it (Lenstool models, HFF deflection maps, analytic
lenses: anything with ``frame``, ``source_positions`` and ``footprint``) into a :class:`ScoreTable`,
and :func:`image_weights` turns the scores into normalised model weights. ``hilens lens check-images
@CLUSTER`` prints the table. Imports ``catalogue``, ``cosmology`` and ``errors`` at module level;
``raytrace.imagefinding``, the lens registry and the Lenstool ``.par`` reader only inside the functions
that need them (``lens.lenstool`` imports this package).

Method (docs/architecture.md, "Scoring every model on a common image set")
-------------------------------------------------------------------------
* **The common set.** The systems of one catalogue (default :data:`DEFAULT_IMAGE_SETS`, or
  ``images=``) with a spectroscopic redshift: catalogue z > z_lens and no ``z_m_limit`` line for the
  system in the Lenstool ``best.par`` / ``bestopt.par`` of the descriptor that names the catalogue
  (those redshifts were fitted, so they belong to one team's model). Images outside any scored
  model's footprint are removed (and listed, with the model), then systems left with fewer than 2
  images. Every model is evaluated at the same catalogue redshift of each system.
* **Source plane.** Each observed image theta_i is mapped to beta_i = theta_i - (D_LS/D_S) alpha(theta_i)
  (or the multi-plane equation) in the model's own cosmology; the system's barycentre B is the
  |mu_i|-weighted mean (the 2017 CATS convention, ``barycentre="magnification"``) or the plain mean;
  rms_source = sqrt(mean_i |beta_i - B|^2) over all images of all systems.
* **Image plane.** The images of B are solved with :func:`~hilens_infer.raytrace.find_images` over
  the system's bounding box grown by ``match_radius_arcsec`` + 2", clipped to the model's footprint,
  and matched one-to-one to the observed images (minimum total distance, Hungarian algorithm);
  an observed image is *reproduced* when its match lies within ``match_radius_arcsec`` (default 3").
  rms_image = sqrt(mean |theta_pred - theta_obs|^2) over reproduced images (as Lenstool's rmsi);
  rms_image_all counts each image not reproduced at the match radius (a lower bound on its offset),
  so a model cannot improve its score by losing images. chi2_pos = sum over reproduced images of
  |theta_pred - theta_obs|^2 / sigma_pos^2 (sigma_pos stated, default 0.5"; images not reproduced
  count zero, as Lenstool's chi2_img).

Weights (:func:`image_weights`): see its docstring; the default is inverse-variance in rms_image_all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..cosmology import Cosmology
from ..errors import InputError
from .catalogue import ImageCatalogue, read_image_catalogue

__all__ = ["DEFAULT_IMAGE_SETS", "DEFAULT_SIGMA_POS_ARCSEC", "DEFAULT_MATCH_RADIUS_ARCSEC", "WEIGHT_METHODS",
           "ImageSet", "SystemScore", "ModelScore", "ScoreTable", "common_image_set", "score_models",
           "image_weights", "hff_cosmology"]

#: the catalogue of each cluster's common image set: the lens descriptor whose ``images`` it is
#: (S1063: Caminha et al. 2016 v2, spectroscopic families only, 55 images with z; A2744 and A370: the
#: CATS constraint catalogues, spectroscopic systems of the Lenstool-HPC benchmark set)
DEFAULT_IMAGE_SETS = {"abells1063": "abells1063-caminha2016", "abell2744": "abell2744-cats",
                      "abell370": "abell370-cats-v4"}
#: the stated positional error of chi2_pos (arcsec): the CATS / Caminha sigposArcsec
DEFAULT_SIGMA_POS_ARCSEC = 0.5
#: an observed image is reproduced when a predicted image lies within this distance (arcsec)
DEFAULT_MATCH_RADIUS_ARCSEC = 3.0
#: the methods of :func:`image_weights`
WEIGHT_METHODS = ("inverse-variance", "tempered", "equal", "likelihood")


def hff_cosmology() -> Cosmology:
    """Flat LambdaCDM, Om = 0.3, H0 = 70: the 'standard cosmology' the HFF map teams state (Williams v4 readme).

    Used for models that carry no cosmology of their own (HFF deflection maps) with ``cosmology="model"``.
    """
    return Cosmology.from_params(70.0, 0.3)


# =============================================================================================
# the common image set
# =============================================================================================
@dataclass
class ImageSet:
    """A catalogue restricted to the systems that are scored, with what was left out and why.

    ``catalogue``: the kept images (an :class:`ImageCatalogue`); ``redshifts``: {system: z} used for every
    model; ``excluded``: [(system or image id, reason)]; ``rule``: the selection in words; ``source``:
    the descriptor name or file the catalogue came from.
    """

    cluster: str | None
    source: str
    path: str
    catalogue: ImageCatalogue
    redshifts: dict
    excluded: list = field(default_factory=list)
    rule: str = ""

    @property
    def n_images(self) -> int:
        """Images in the set."""
        return len(self.catalogue.images)

    @property
    def n_systems(self) -> int:
        """Multiple-image systems in the set."""
        return len(self.catalogue.systems())

    def to_dict(self) -> dict:
        """Plain-dict record (JSON)."""
        return {"cluster": self.cluster, "source": self.source, "path": self.path, "rule": self.rule,
                "n_systems": self.n_systems, "n_images": self.n_images, "redshifts": dict(self.redshifts),
                "images": [im.id for im in self.catalogue.images],
                "excluded": [{"id": i, "reason": r} for i, r in self.excluded]}


def _fitted_redshift_systems(desc) -> set:
    """System labels whose redshift a Lenstool descriptor's best.par / bestopt.par fits (``z_m_limit``)."""
    from ..lens.lenstool.par import _z_m_limits, read_par

    if desc.kind != "lenstool":
        return set()
    par = desc.require("lenstool")
    out = set()
    for p in (par, par.with_name("bestopt.par")):
        if p.is_file():
            out |= {(z["root"].rstrip(".") or z["root"]) for z in _z_m_limits(read_par(str(p)))}
    return out


def _descriptor_of_catalogue(path: Path, cluster: str | None):
    """The lens descriptor whose ``images`` file is ``path`` (None if none is)."""
    from ..lens.registry import lens_catalogue

    for d in lens_catalogue(cluster):
        p = d.data_path("images")
        if p is not None and p.is_file() and p.resolve() == path.resolve():
            return d
    return None


def common_image_set(cluster: str | None = None, images=None, z_lens: float | None = None) -> ImageSet:
    """The spectroscopic image set of a cluster (module docstring), footprints not yet applied.

    ``images``: a lens-descriptor name (its ``images`` catalogue), a catalogue file, or None for
    :data:`DEFAULT_IMAGE_SETS` [``cluster``]. A system is kept when its catalogue z exceeds the lens
    redshift (``z_lens``, default the descriptor's or, for a bare file, the cluster's descriptors') and
    its redshift is not fitted (``z_m_limit``) by the Lenstool model of the descriptor naming the
    catalogue; a bare file named by no descriptor keeps every catalogue z > z_lens (stated in ``rule``).
    """
    from ..lens.registry import builtin_lenses, lens_catalogue, lens_clusters, read_lens_descriptor, REPO_LENSES

    if images is None:
        if cluster not in DEFAULT_IMAGE_SETS:
            raise InputError(f"cluster {cluster!r} has no default image set; give images=CATALOGUE (a lens-descriptor "
                             f"name or a catalogue file); defaults exist for {', '.join(sorted(DEFAULT_IMAGE_SETS))}")
        images = DEFAULT_IMAGE_SETS[cluster]
    spec = str(images)
    desc = None
    if spec in builtin_lenses() or spec.endswith(".toml"):
        desc = read_lens_descriptor(REPO_LENSES / f"{spec}.toml" if spec in builtin_lenses() else spec)
        if "images" not in desc.files:
            raise InputError(f"--images {spec}: lens descriptor {desc.path} names no image catalogue ('images' key)")
        path = desc.require("images")
    else:
        path = Path(spec)
        if not path.is_file():
            known = [d.name for d in lens_catalogue(cluster) if "images" in d.files]
            raise InputError(f"--images {spec}: neither a catalogue file nor a lens descriptor with an image "
                             f"catalogue ({', '.join(known) or 'none'})")
        desc = _descriptor_of_catalogue(path, cluster)
    if cluster is None and desc is not None:
        cluster = desc.cluster
    if desc is not None and cluster is not None and desc.cluster not in (None, cluster):
        raise InputError(f"--images {spec}: the catalogue of {desc.name} is of cluster {desc.cluster}, not {cluster}"
                         f" (clusters: {', '.join(lens_clusters())})")
    if z_lens is None:
        zs = [desc.z_lens] if desc is not None else [d.z_lens for d in lens_catalogue(cluster)]
        if not zs:
            raise InputError(f"--images {spec}: give z_lens (no lens descriptor of cluster {cluster!r})")
        z_lens = max(zs)
    cat = read_image_catalogue(path)
    fitted = _fitted_redshift_systems(desc) if desc is not None else set()
    kept, excluded, redshifts = [], [], {}
    for label, ims in cat.systems().items():
        zc = [im.z for im in ims]
        if label in fitted:
            excluded.append((label, f"redshift fitted by {desc.name} (z_m_limit): not spectroscopic"))
        elif not min(zc) > z_lens:
            excluded.append((label, f"catalogue z = {min(zc):g} is not behind the lens (z_lens = {z_lens:g}): "
                                    f"no spectroscopic redshift"))
        elif max(zc) - min(zc) > 1e-6:
            excluded.append((label, f"its images disagree on z ({min(zc):g} to {max(zc):g})"))
        elif len(ims) < 2:
            excluded.append((label, "a single image"))
        else:
            kept.extend(ims)
            redshifts[label] = float(zc[0])
    if not kept:
        raise InputError(f"--images {spec}: no system of {path} has a spectroscopic redshift behind the lens "
                         f"(z_lens = {z_lens:g}) and at least 2 images")
    name = desc.name if desc is not None else str(path)
    rule = (f"systems of {Path(path).name} with catalogue z > z_lens = {z_lens:g}"
            + (f" whose redshift {desc.name} does not fit (z_m_limit)" if desc is not None and desc.kind == "lenstool"
               else "" if desc is not None else " (a file named by no lens descriptor: every catalogue z taken as "
                                                  "spectroscopic)")
            + "; images outside any scored model's footprint removed, then systems with < 2 images")
    sub = ImageCatalogue(path=str(path), images=kept, excluded=cat.excluded)
    return ImageSet(cluster=cluster, source=name, path=str(path), catalogue=sub, redshifts=redshifts,
                    excluded=excluded, rule=rule)


def _as_image_set(images, cluster) -> ImageSet:
    if isinstance(images, ImageSet):
        return images
    if isinstance(images, ImageCatalogue):
        red = {}
        excl = []
        kept = []
        for label, ims in images.systems().items():
            if len(ims) >= 2 and ims[0].z > 0:
                red[label] = float(ims[0].z)
                kept.extend(ims)
            else:
                excl.append((label, "fewer than 2 images or no redshift"))
        return ImageSet(cluster=cluster, source=images.path, path=images.path,
                        catalogue=ImageCatalogue(images.path, kept, images.excluded), redshifts=red, excluded=excl,
                        rule="every system of the catalogue with z > 0 and >= 2 images")
    return common_image_set(cluster, images)


# =============================================================================================
# scores
# =============================================================================================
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
                     "(hilens_infer.images.scoring.image_weights)")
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
    own = getattr(model, "cosmology", None)
    return own if isinstance(own, Cosmology) else hff_cosmology()


def _inside(model, x, y) -> np.ndarray:
    """Boolean: inside the model's domain (``inside`` if it has one, else its footprint box; None: everywhere)."""
    fn = getattr(model, "inside", None)
    if callable(fn):
        return np.asarray(fn(x, y), dtype=bool)
    fp = model.footprint() if hasattr(model, "footprint") else None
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
    from ..lens.registry import lens_descriptor_record

    rec = lens_descriptor_record(model) or {}
    return rec.get(key)


def _score_one(model, systems, redshifts, n_outside, cosmo, barycentre, sigma, radius, pixel) -> ModelScore:
    from ..raytrace.imagefinding import find_images, point_magnification, trace_points

    fp = model.footprint() if hasattr(model, "footprint") else None
    scores = []
    for label, ims in systems:
        z = redshifts[label]
        x, y = _offsets(model, ims)
        # the search's own compiled tracer (padded chunks: no compilation per system size)
        bx, by = trace_points(model, x, y, z, cosmo)
        mu = np.asarray(point_magnification(model, x, y, z, cosmo), dtype=float)
        w = np.abs(mu) if barycentre == "magnification" else np.ones_like(mu)
        if not (np.all(np.isfinite(w)) and w.sum() > 0):
            w = np.ones_like(mu)
        cx, cy = float(np.sum(w * bx) / w.sum()), float(np.sum(w * by) / w.sum())
        ds = np.hypot(bx - cx, by - cy)
        pad = radius + 2.0
        reg = [x.min() - pad, x.max() + pad, y.min() - pad, y.max() + pad]
        if fp is not None:    # a map's search stays inside it (outside, a traced map deflects by 0)
            eps = 1e-3
            reg = [max(reg[0], fp[0] + eps), min(reg[1], fp[1] - eps), max(reg[2], fp[2] + eps),
                   min(reg[3], fp[3] - eps)]
        pred = find_images(model, cx, cy, z, cosmo, region=tuple(reg), pixel_arcsec=pixel)
        if len(pred):
            pred = pred[_inside(model, pred[:, 0], pred[:, 1])]
        offs = _match(np.stack([x, y], axis=1), pred, radius)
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
    :func:`hff_cosmology`), ``"planck15"`` or a :class:`Cosmology` (distances D_LS/D_S).
    """
    from ..lens.registry import expand_lens_specs, load_lens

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
    iset = _as_image_set(images, cluster)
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


# =============================================================================================
# weights
# =============================================================================================
def _score_values(scores):
    """(names, rms_image_all (arcsec), chi2 with images not reproduced at the match radius, n_images)."""
    if isinstance(scores, ScoreTable):
        rows = scores.rows
    elif isinstance(scores, Mapping):
        rows = list(scores.values())
    else:
        rows = list(scores)
    if not rows:
        raise InputError("image_weights needs at least one model score")
    names, s, n = [], [], []
    for i, r in enumerate(rows):
        if isinstance(r, ModelScore):
            names.append(r.model)
            s.append(r.rms_image_all_arcsec)
            n.append(r.n_images)
        elif isinstance(r, (int, float)):
            names.append(str(i))
            s.append(float(r))
            n.append(1)
        else:
            raise InputError(f"image_weights: score {i} is a {type(r).__name__}; expected a ModelScore, a ScoreTable "
                             f"or rms values (arcsec)")
    s = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(s) & (s > 0)):
        bad = [nm for nm, v in zip(names, s) if not (np.isfinite(v) and v > 0)]
        raise InputError(f"image_weights: models {bad} have no finite positive image-plane rms (no image reproduced?)")
    if len(set(n)) > 1:
        raise InputError(f"image_weights: the models were scored on different image sets ({dict(zip(names, n))} "
                         f"images): score them together (score_models) on one common set")
    return names, s, n[0]


def image_weights(scores, method: str = "inverse-variance") -> np.ndarray:
    """Normalised model weights (sum 1, in the order of ``scores``) from the reproduction of a common image set.

    ``scores``: a :class:`ScoreTable`, :class:`ModelScore` objects (one image set) or bare rms values
    (arcsec). Each model k has s_k = ``rms_image_all_arcsec`` (images not reproduced counted at the
    match radius). Methods:

    * ``"inverse-variance"`` (default): w_k = s_k^-2 / sum_j s_j^-2. Why: every model's residual is
      dominated by model error (s_k = 0.3-3" against < 0.1" astrometry), so s_k^2 is the variance of
      that model's predictions of the image positions; treating the models as independent predictors
      with those error variances, the minimum-variance linear combination weights them by 1/s_k^2
      (inverse-variance weighting; e.g. Bevington & Robinson 2003, Eq. 4.17). A model twice as wrong
      gets a quarter of the weight; no model takes all of it.
    * ``"tempered"``: w_k ~ exp(-chi2_k / (2 chi2_min)) = exp(-s_k^2 / (2 s_min^2)): the Gaussian
      log-likelihood divided by a temperature chi2_min set by the best model, so that the whole image
      set counts as one effective measurement at the best model's error (the residuals of one model's
      images are correlated model error, not N independent data). Sharper than inverse-variance
      beyond s_k ~ 1.5 s_min.
    * ``"equal"``: 1/K.
    * ``"likelihood"``: w_k ~ exp(-(chi2_k - chi2_min)/2), chi2_k = N s_k^2 / sigma^2 with sigma = 0.5"
      (each image independent, astrometric error): shown for comparison only: with chi2 differing by
      hundreds one model takes all the weight, which claims a precision the models do not have.

    All but ``"likelihood"`` are invariant to the stated positional error, to the unit (a common
    factor on every s_k) and to the order of the models; their ordering follows s_k (smaller s_k,
    larger weight). Caveat: a model is scored on images it was (partly) fitted to, so each team gains
    on its own catalogue (S1063: Caminha 0.50 on Caminha's images, 0.14 on the CATS gold set;
    docs/architecture.md): compare weights over several ``images`` choices.
    """
    if method not in WEIGHT_METHODS:
        raise InputError(f"method must be one of {', '.join(WEIGHT_METHODS)}, got {method!r}")
    names, s, n = _score_values(scores)
    if method == "equal":
        w = np.ones_like(s)
    elif method == "inverse-variance":
        w = 1.0 / (s / s.min()) ** 2
    elif method == "tempered":
        w = np.exp(-0.5 * ((s / s.min()) ** 2 - 1.0))
    else:
        chi2 = n * s ** 2 / DEFAULT_SIGMA_POS_ARCSEC ** 2
        w = np.exp(-0.5 * (chi2 - chi2.min()))
    return w / w.sum()
