"""Multiple-image systems, for any lens model: catalogues of observed images, their residuals, and scores.

* ``catalogue``: :class:`MultipleImage`, :class:`ImageCatalogue` (images grouped into systems) and
  :func:`read_image_catalogue` (Lenstool's ``mul_*.cat`` format).
* ``residuals``: :func:`check_images`, the per-system source- and image-plane rms of a lens model
  on a catalogue (Lenstool's ``chires.dat``), with :class:`SystemCheck` / :class:`ImageCheck`.
* ``sets``: :func:`common_image_set` (the spectroscopic systems of one named catalogue, :class:`ImageSet`).
* ``scoring``: :func:`score_models` (every model of a cluster, Lenstool or deflection map, on one image
  set: :class:`ScoreTable`) and :func:`predicted_images` (one system's barycentre and its predicted images).
* ``weights``: :func:`image_weights` (team weights from the scores).
"""
from .catalogue import ImageCatalogue, MultipleImage, read_image_catalogue
from .residuals import ImageCheck, ImageCheckModel, SystemCheck, check_images
from .sets import DEFAULT_IMAGE_SETS, DEFAULT_SIGMA_POS_ARCSEC, ImageSet, as_image_set, common_image_set
from .weights import WEIGHT_METHODS, image_weights
from .scoring import (DEFAULT_MATCH_RADIUS_ARCSEC, ModelScore, PredictedImages, ScoreTable, SystemScore,
                      predicted_images, score_models)

__all__ = ["MultipleImage", "ImageCatalogue", "read_image_catalogue",
           "SystemCheck", "ImageCheck", "ImageCheckModel", "check_images",
           "DEFAULT_IMAGE_SETS", "DEFAULT_SIGMA_POS_ARCSEC", "ImageSet", "common_image_set", "as_image_set",
           "WEIGHT_METHODS", "image_weights",
           "DEFAULT_MATCH_RADIUS_ARCSEC", "SystemScore", "ModelScore", "ScoreTable", "PredictedImages",
           "predicted_images", "score_models"]
