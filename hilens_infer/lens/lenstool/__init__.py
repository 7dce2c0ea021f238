"""Lenstool models: the ``.par`` reader, Lenstool's conventions, MCMC realisations and image checks.

What is here
------------
* :func:`read_par` parses a Lenstool parameter file into blocks (:class:`ParFile`);
  :func:`read_lenstool` / :func:`load_lens_model` build a :class:`LenstoolModel` from it, a
  ``LensModel`` (``lens/base.py``) in the internal frame.
* :func:`read_bayes` reads ``bayes.dat`` / ``bayestot.dat`` MCMC samples;
  :meth:`LenstoolModel.realisation` and :meth:`LenstoolModel.random_realisations` turn them into
  lens models (checked against the free parameters of ``bestopt.par``).
* :func:`read_image_catalogue` reads multiple-image catalogues (``mul_*.cat``) into the format-neutral
  :class:`~hilens_infer.lens.catalogue.ImageCatalogue`, :func:`read_chires` Lenstool's own residuals
  (``chires.dat``), and :func:`check_images` recomputes them (:class:`ImageCheck`).
* ``potfile`` blocks of a model file (``bestopt.par``) are expanded into their clumps with the
  scaling relations of ``potfile``, so ``bestopt.par`` rebuilds ``best.par`` (to 1e-6" for Abell 370).

Verification (``tests/lens/test_lenstool.py``): Abell 370's per-system rmss / rmsi match
``chires.dat`` to 1.8 % / 1.5 % (worst system), per-image offsets to 0.035"; the image-plane
chi2 (sigma = 0.5") of all four shared CATS models matches the ``#Chi2pos`` of their
``best.par`` to 0.3 %; MCMC realisations reproduce ``bayes.dat``'s ``Chi2`` column (0.1-0.4 %
for Abell 370 and S1063; Abell 2744's ``bayestot.dat`` rows scatter by up to 10 %, cause not found).

Layout (one concept per module; lower layers never import higher ones)
----------------------------------------------------------------------
* ``par``: the ``.par`` tokenizer and value conversion.
* ``frame``: Lenstool coordinates <-> RA/Dec <-> the internal frame; the reference point; the
  file's cosmology.
* ``potentials``: :class:`LenstoolPotential` and the conversion of a ``potentiel`` block.
* ``plane``: one lens plane, :class:`LenstoolPlane`: the stacked, jitted evaluation.
* ``potfile``: potfile catalogues expanded into clumps; their scaling relations.
* ``realisations``: ``bayes.dat`` samples and MCMC realisations.
* ``model``: :class:`LenstoolModel`, :func:`read_lenstool`, :func:`load_lens_model`.
* ``catalogue``: the ``mul_*.cat`` reader (the types are :mod:`hilens_infer.lens.catalogue`'s).
* ``residuals``: :func:`check_images`, Lenstool's ``chires.dat`` recomputed for a model with the
  Lenstool-coordinate evaluation of :class:`~hilens_infer.lens.lenstool.residuals.ImageCheckModel`.
* ``chires``: ``chires.dat`` and :func:`redshifts_from_chires`.

Conventions (established from the classic Lenstool C source, files named in each submodule, as
stored in the public Lenstool repositories; every one is checked against Lenstool's own
``chires.dat`` for Abell 370 in ``tests/lens/test_lenstool.py``): relative coordinates, the model in the
internal frame and the cosmology in ``frame``; ellipticity, orientation, radii, strength and
external shear in ``potentials``; which cosmology traces rays and several lens planes in ``model``;
the evaluation in ``plane``; potfile scaling in ``potfile``; bayes.dat columns in ``realisations``;
image-system residuals in ``residuals``.
"""
from .catalogue import read_image_catalogue
from .chires import ChiresImage, ChiresSystem, ChiresTable, read_chires, redshifts_from_chires
from .frame import LENSTOOL_DEFAULT_COSMOLOGY, lenstool_cosmology, lenstool_to_radec, radec_to_lenstool
from .model import LenstoolModel, load_lens_model, read_lenstool
from .par import ParBlock, ParEntry, ParFile, read_par
from .plane import LenstoolPlane
from .potentials import SUPPORTED_PROFILES, LenstoolPotential
from .realisations import BayesColumn, BayesSamples, free_parameters, read_bayes
from .residuals import ImageCheck, ImageCheckModel, SystemCheck, check_images

__all__ = [
    "ParEntry", "ParBlock", "ParFile", "read_par",
    "LenstoolPotential", "LenstoolPlane", "LenstoolModel", "read_lenstool", "load_lens_model",
    "lenstool_cosmology", "radec_to_lenstool", "lenstool_to_radec",
    "BayesColumn", "BayesSamples", "read_bayes", "free_parameters",
    "read_image_catalogue",
    "ChiresImage", "ChiresSystem", "ChiresTable", "read_chires", "redshifts_from_chires",
    "SystemCheck", "ImageCheck", "ImageCheckModel", "check_images",
    "SUPPORTED_PROFILES", "LENSTOOL_DEFAULT_COSMOLOGY",
]
