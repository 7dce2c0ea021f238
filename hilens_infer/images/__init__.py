"""Lens models scored on multiple-image systems, for any lens model.

The image types are :mod:`hilens_infer.lens.catalogue`'s (``hilens_infer.lens.ImageCatalogue``); Lenstool's
``mul_*.cat`` reader and ``chires.dat`` residuals are :mod:`hilens_infer.lens.lenstool`'s.

* ``sets``: :func:`common_image_set` (the spectroscopic systems of one named catalogue, :class:`ImageSet`).
* ``scoring``: :func:`score_models` (every model of a cluster, Lenstool or deflection map, on one image
  set: :class:`ScoreTable`) and :func:`predicted_images` (one system's barycentre and its predicted images).
* ``weights``: :func:`image_weights` (team weights from the scores).
"""
from .sets import DEFAULT_IMAGE_SETS, DEFAULT_SIGMA_POS_ARCSEC, ImageSet, as_image_set, common_image_set
from .weights import WEIGHT_METHODS, image_weights
from .scoring import (DEFAULT_MATCH_RADIUS_ARCSEC, ModelScore, PredictedImages, ScoreTable, SystemScore,
                      predicted_images, score_models)

__all__ = ["DEFAULT_IMAGE_SETS", "DEFAULT_SIGMA_POS_ARCSEC", "ImageSet", "common_image_set", "as_image_set",
           "WEIGHT_METHODS", "image_weights",
           "DEFAULT_MATCH_RADIUS_ARCSEC", "SystemScore", "ModelScore", "ScoreTable", "PredictedImages",
           "predicted_images", "score_models"]
