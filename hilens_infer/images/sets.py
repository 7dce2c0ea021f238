"""The common image set of a cluster: the spectroscopic systems of one named catalogue, scored for every model.

:func:`common_image_set` picks the set: the systems of one catalogue (default :data:`DEFAULT_IMAGE_SETS`, or
``images=``) with a spectroscopic redshift: catalogue z > z_lens and no ``z_m_limit`` line for the system in
the Lenstool ``best.par`` / ``bestopt.par`` of the descriptor that names the catalogue (those redshifts were
fitted, so they belong to one team's model). :func:`~hilens_infer.images.score_models` then removes the images
outside any scored model's footprint, then systems left with fewer than 2 images; every model is evaluated at
the same catalogue redshift of each system (docs/architecture.md, "Scoring every model on a common image set").
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..lens.lenstool.par import read_par, z_m_limits
from ..lens.registry import builtin_lenses, lens_catalogue, lens_clusters, read_lens_descriptor
from ..paths import BUILTIN_LENSES
from ..lens import ImageCatalogue
from ..lens.lenstool import read_image_catalogue

__all__ = ["DEFAULT_IMAGE_SETS", "DEFAULT_SIGMA_POS_ARCSEC", "ImageSet", "common_image_set", "as_image_set"]

#: the catalogue of each cluster's common image set: the lens descriptor whose ``images`` it is
#: (S1063: Caminha et al. 2016 v2, spectroscopic families only, 55 images with z; A2744 and A370: the
#: CATS constraint catalogues, spectroscopic systems of the Lenstool-HPC benchmark set)
DEFAULT_IMAGE_SETS = {"abells1063": "abells1063-caminha2016", "abell2744": "abell2744-cats",
                      "abell370": "abell370-cats-v4"}
#: the stated positional error of chi2_pos (arcsec): the CATS / Caminha sigposArcsec
DEFAULT_SIGMA_POS_ARCSEC = 0.5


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
    if desc.kind != "lenstool":
        return set()
    par = desc.require("lenstool")
    out = set()
    for p in (par, par.with_name("bestopt.par")):
        if p.is_file():
            out |= {(z["root"].rstrip(".") or z["root"]) for z in z_m_limits(read_par(str(p)))}
    return out


def _descriptor_of_catalogue(path: Path, cluster: str | None):
    """The lens descriptor whose ``images`` file is ``path`` (None if none is)."""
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
    if images is None:
        if cluster not in DEFAULT_IMAGE_SETS:
            raise InputError(f"cluster {cluster!r} has no default image set; give images=CATALOGUE (a lens-descriptor "
                             f"name or a catalogue file); defaults exist for {', '.join(sorted(DEFAULT_IMAGE_SETS))}")
        images = DEFAULT_IMAGE_SETS[cluster]
    spec = str(images)
    desc = None
    if spec in builtin_lenses() or spec.endswith(".toml"):
        desc = read_lens_descriptor(BUILTIN_LENSES / f"{spec}.toml" if spec in builtin_lenses() else spec)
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


def as_image_set(images, cluster: str | None = None) -> ImageSet:
    """``images`` as an :class:`ImageSet`: returned as is; an :class:`ImageCatalogue` keeps every system with
    z > 0 and at least 2 images; anything else goes to :func:`common_image_set` (with ``cluster``)."""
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
