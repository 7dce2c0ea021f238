"""Lens-model systematics: one source behind every lens model of its cluster, side by side, and their mixture.

Independent lens models of one cluster (other teams' HFF maps, a team's gold and silver models, a Lenstool best
model and its MCMC realisations) predict different p(mu_HI | M_HI) for the same source (``hilens systematics``).

Submodules, lowest layer first (the figure is :func:`hilens_infer.plots.plot_mu_mhi_models`):

* :mod:`.spread`: mu_HI at the table masses per model, the spread of the models and the outliers;
* :mod:`.weights`: the mixture's lens-model weights (equal, user, inferred, from the image set);
* :mod:`.compare`: :func:`compare_lens_models`, :class:`ModelComparison` (simulate, fit, validate, reconstruct).

Any lens spec of :func:`hilens_infer.lens.registry.load_lens` works: a lens-catalogue name, ``best.par``,
``best.par#k`` (realisation k of ``bayes.dat``), an HFF pair ``X.fits,Y.fits`` (with ``z_lens``), an analytic spec.
"""
from __future__ import annotations

from .compare import ModelComparison, compare_lens_models
from .spread import TABLE_MASSES, cross_model_spread, mass_key, mixture_quantiles, mu_at_masses
from .weights import normalise_weights

__all__ = ["ModelComparison", "compare_lens_models", "TABLE_MASSES", "cross_model_spread",
           "mass_key", "mixture_quantiles", "mu_at_masses", "normalise_weights"]
