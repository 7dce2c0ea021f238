"""Multiple-image systems scored for any lens model.

* ``scoring``: :func:`common_image_set`, :func:`score_models` (every model of a cluster, Lenstool or
  deflection map, on one image set: :class:`ScoreTable`) and :func:`image_weights` (team weights).

The image types are :mod:`hilens_infer.lens.catalogue`'s (:class:`~hilens_infer.lens.catalogue.ImageCatalogue`);
Lenstool's ``mul_*.cat`` reader and ``chires.dat`` residuals are :mod:`hilens_infer.lens.lenstool`'s
(:func:`~hilens_infer.lens.lenstool.read_image_catalogue`, :func:`~hilens_infer.lens.lenstool.check_images`).
"""
from .scoring import ImageSet, ModelScore, ScoreTable, common_image_set, image_weights, score_models

__all__ = ["ImageSet", "ModelScore", "ScoreTable", "common_image_set", "score_models", "image_weights"]
