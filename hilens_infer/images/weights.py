"""Normalised lens-model weights from the reproduction of a common image set (:func:`image_weights`).

The scores are :class:`~hilens_infer.images.ModelScore` rows (a :class:`~hilens_infer.images.ScoreTable`, or
bare rms values); they are read by their fields (``model``, ``rms_image_all_arcsec``, ``n_images``), so this
module sits below ``scoring``, whose :meth:`ScoreTable.weights` calls it.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from ..errors import InputError
from .sets import DEFAULT_SIGMA_POS_ARCSEC

__all__ = ["WEIGHT_METHODS", "image_weights"]

#: the methods of :func:`image_weights`
WEIGHT_METHODS = ("inverse-variance", "tempered", "equal", "likelihood")


def _score_values(scores):
    """(names, rms_image_all (arcsec), chi2 with images not reproduced at the match radius, n_images)."""
    if hasattr(scores, "rows") and not isinstance(scores, Mapping):   # a ScoreTable
        rows = scores.rows
    elif isinstance(scores, Mapping):
        rows = list(scores.values())
    else:
        rows = list(scores)
    if not rows:
        raise InputError("image_weights needs at least one model score")
    names, s, n = [], [], []
    for i, r in enumerate(rows):
        if all(hasattr(r, k) for k in ("model", "rms_image_all_arcsec", "n_images")):   # a ModelScore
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
