"""Lens models: analytic profiles, parametric (Lenstool) models and HFF deflection maps.

``lens/`` knows nothing about HI. Every model satisfies :class:`~hilens_infer.lens.base.LensModel`;
:class:`MultipleImage` / :class:`ImageCatalogue` are the observed multiple images of any model
(``lens/catalogue.py``).
"""
from .base import LensModel, ray_shoot_single_plane
from .catalogue import ImageCatalogue, MultipleImage, system_label

__all__ = ["LensModel", "ray_shoot_single_plane", "MultipleImage", "ImageCatalogue", "system_label"]
