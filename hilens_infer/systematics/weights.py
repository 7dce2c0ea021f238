"""Lens-model weights of a mixture (METHOD.md "Inference": p(log mu | log M) = sum_k w_k p_k(log mu | log M)).

The weightings a user chooses among:

* ``equal`` (the default): w_k = 1/K, the teams' models taken as equally credible;
* ``user``: any non-negative weights, normalised (:func:`normalise_weights`);
* ``inferred``: a Dirichlet(alpha) prior on w, sampled with the mass (``infer.reconstruct(..., infer_weights=True)``).
  For one source this gives exactly the equal-weight posterior of M_HI (the likelihood is linear in w, so only the
  prior mean of w enters), and the model probabilities P(k | data) = w_k Z_k / sum_j w_j Z_j; the weights are
  learnt only from several sources sharing them (``reconstruct_many(..., share_weights=True)``);
* ``images``: from each model's reproduction of one common image set of the cluster
  (:mod:`hilens_infer.images.scoring`, weights defined there).

Imports errors only.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import InputError


def normalise_weights(weights: Sequence[float], labels: Sequence[str], what: str = "weights") -> list[float]:
    """``weights`` (one per label, >= 0, not all 0) divided by their sum; an :class:`InputError` names ``what``."""
    w = np.asarray([float(v) for v in weights], float)
    if w.shape != (len(labels),):
        raise InputError(f"{what}: {w.size} given for {len(labels)} lens models ({', '.join(labels)})")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
        raise InputError(f"{what} must be finite, >= 0 and not all 0, got {list(weights)}")
    return [float(v) for v in w / w.sum()]
