"""Lens-model weights of a mixture (METHOD.md "Inference": p(log mu | log M) = sum_k w_k p_k(log mu | log M)).

The weightings a user chooses among:

* ``equal`` (the default): w_k = 1/K, the teams' models taken as equally credible;
* ``user``: any non-negative weights, normalised (:func:`normalise_weights`);
* ``inferred``: a Dirichlet(alpha) prior on w, sampled with the mass (``infer.reconstruct(..., infer_weights=True)``).
  For one source this gives exactly the equal-weight posterior of M_HI (the likelihood is linear in w, so only the
  prior mean of w enters), and the model probabilities P(k | data) = w_k Z_k / sum_j w_j Z_j; the weights are
  learnt only from several sources sharing them (``reconstruct_many(..., share_weights=True)``);
* ``images``: from each model's reproduction of one common image set of the cluster
  (:mod:`hilens_infer.images`: scores in `scoring`, weights in `weights`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import InputError
from ..images import DEFAULT_IMAGE_SETS, image_weights, score_models
from ..lens.registry import lens_catalogue
from ..simulate import realisation_label
from ..sources import load_source
from ..validate import mixture_weights


def normalise_weights(weights: Sequence[float], labels: Sequence[str], what: str = "weights") -> list[float]:
    """``weights`` (one per label, >= 0, not all 0) divided by their sum; an :class:`InputError` names ``what``
    (:func:`hilens_infer.validate.mixture_weights`)."""
    return [float(v) for v in mixture_weights(weights, len(labels), normalise=True, what=what, labels=labels)]


def weights_from_images(specs: Sequence[str], labels: Sequence[str] | None, source=None, images=None,
                        method: str = "inverse-variance", progress=None) -> tuple[dict, dict] | None:
    """({label: weight}, the score table as a dict) from each model's reproduction of one common image set of the
    cluster, or None when there is none (e.g. analytic models of no cluster).

    ``specs``: the lens specs (as for :func:`~hilens_infer.systematics.compare_lens_models`), ``labels`` their names
    (default the specs); ``source``: a Source or SOURCE spec whose ``cluster`` picks the default image set when the
    models' descriptors do not; ``images``: an image catalogue or descriptor name
    (:func:`hilens_infer.images.common_image_set`); ``method``: :func:`hilens_infer.images.image_weights`
    (default inverse-variance in each model's image-plane rms, images not reproduced counted at the match radius).
    The score table is printed through ``progress`` when given.
    """
    say = progress or (lambda m: None)
    labs = list(labels) if labels is not None else [realisation_label(s) for s in specs]
    cluster = None
    if images is None:
        by_name = {d.name: d.cluster for d in lens_catalogue()}
        clusters = {by_name.get(str(s).split("#", 1)[0].strip()) for s in specs}
        clusters.discard(None)
        if len(clusters) == 1:
            cluster = clusters.pop()
        elif source is not None:
            cluster = getattr(load_source(source), "cluster", None) or None
        if cluster not in DEFAULT_IMAGE_SETS:
            say(f"[systematics] no common image set for these models (cluster {cluster or 'unknown'}; sets exist for "
                f"{', '.join(DEFAULT_IMAGE_SETS)}): no image-set weights")
            return None
    table = score_models(list(specs), images, cluster=cluster)
    say(table.table())
    w = image_weights(table, method)
    return {lab: float(v) for lab, v in zip(labs, w)}, {"method": method, **table.to_dict()}
