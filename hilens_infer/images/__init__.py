"""Multiple-image systems, for any lens model: catalogues of observed images and their residuals.

* ``catalogue``: :class:`MultipleImage`, :class:`ImageCatalogue` (images grouped into systems) and
  :func:`read_image_catalogue` (Lenstool's ``mul_*.cat`` format).
* ``residuals``: :func:`check_images`, the per-system source- and image-plane rms of a lens model
  on a catalogue (Lenstool's ``chires.dat``), with :class:`SystemCheck` / :class:`ImageCheck`.
* ``scoring``: :func:`common_image_set`, :func:`score_models` (every model of a cluster, Lenstool or
  deflection map, on one image set: :class:`ScoreTable`) and :func:`image_weights` (team weights).

Beside ``raytrace`` and ``lens/base``: it imports ``cosmology`` and ``errors``, and the Lenstool
frame conversion only inside the functions that need it (``lens.lenstool`` re-exports these names).
"""
from .catalogue import ImageCatalogue, MultipleImage, read_image_catalogue
from .residuals import ImageCheck, ImageCheckModel, SystemCheck, check_images
from .scoring import ImageSet, ModelScore, ScoreTable, common_image_set, image_weights, score_models

__all__ = ["MultipleImage", "ImageCatalogue", "read_image_catalogue",
           "SystemCheck", "ImageCheck", "ImageCheckModel", "check_images",
           "ImageSet", "ModelScore", "ScoreTable", "common_image_set", "score_models", "image_weights"]
