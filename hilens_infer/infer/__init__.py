"""From a measured (lensed) HI flux to the intrinsic HI mass: NumPyro model, NUTS or exact quadrature draws,
ArviZ output.

METHOD.md "Inference": p(M_HI | S0) ∝ p(M_HI) ∫ p(S0 | S_HI) p(S_HI | M_HI) dS_HI with
S_HI = mu_HI M_HI / (49.7 D_L^2) and mu_HI ~ p(mu | M_HI) from the per-source simulations,
here through emulators (:mod:`hilens_infer.emulator`), one per lens model, mixed with weights
w_k (equal by default, user-set, or inferred with a Dirichlet prior).

Why the sampler sees other coordinates than (log M_HI, log mu). The flux constrains only the
product mu M_HI, so the posterior is a narrow ridge along x + y = const (x = log10 M_HI,
y = log10 mu), and p(y | x) may be multimodal (several lens models, or a high-mu mode near a
caustic): sampling (x, y) directly leaves separated modes NUTS cannot cross. Two exact
reparametrisations are implemented (the discrete lens-model index is always marginalised in
closed form, and the posterior probability of each model is the mean responsibility):

* ``flux`` (:func:`hi_mass_model_flux`, the default for informative data): latents v, a smooth
  monotone coordinate of the lensed flux S_HI, and z ~ Normal(0, 1) with y = T(Phi(z); S_HI) the
  conditional quantile of p(y | x) p(x) along the line of constant flux (tabulated per source
  before sampling). The likelihood then depends on v alone and z is (nearly) independent standard
  normal: the ridge becomes an axis and multimodality in y disappears into the quantile map.
  A Jacobian factor keeps the posterior exact whatever the table resolution.
* ``mass`` (:func:`hi_mass_model`, the generative model; used when the data hardly constrain the
  flux, and for the prior predictive): latents x and z with y = Q(Phi(z) | x), the quantile of the
  lens-model mixture at x, solved by safeguarded Newton iterations with implicit-function gradients
  (:func:`hilens_infer.emulator.mixture_quantile`); the prior becomes p(x) Normal(z).

Engines (:func:`reconstruct_many`'s ``engine``): with fixed lens-model weights each source's posterior is
two-dimensional, and the default draws it exactly by quadrature (:func:`quadrature_draws`, independent draws, no
Markov chain); inferred weights couple the lens models (and, shared, the sources) and use NUTS.

Sources are independent unless lens-model weights are inferred and shared: then one joint NUTS
runs over all sources (a numpyro plate); otherwise every source gets its own NUTS chains (own
step size and dense mass matrix), vectorised with ``jax.vmap`` and run block by block.

This package never ray traces; :func:`grid_posterior` is the direct numerical cross-check from
raw SimulationSet draws.

Submodules, lower layers first: :mod:`.priors` (priors on log10 M_HI),
:mod:`.inputs` (:class:`SourceInput` and its checks), :mod:`.model` (the NumPyro models and flux tables type),
:mod:`.summary` (diagnostics, summaries, I/O), :mod:`.stack` (stacking inputs, building flux tables),
:mod:`.sampler` (NUTS runners and lanes, compiled-runner caches), :mod:`.reconstruction` (:func:`reconstruct`,
:func:`reconstruct_many`, InferenceData assembly), :mod:`.grid` (:func:`grid_posterior`), :mod:`.quadrature`
(:func:`quadrature_posteriors`, the same posterior by numerical integration). This ``__init__``
only re-exports the public names.
"""
from __future__ import annotations

from .grid import GridPosterior, grid_posterior
from .inputs import SourceInput
from .model import FluxTables, ModelData, hi_mass_model, hi_mass_model_flux
from .priors import LogUniformPrior, MstarPrior, parse_prior
from .quadrature import QuadraturePosteriors, quadrature_draws, quadrature_posteriors
from .reconstruction import pointwise_log_likelihood, reconstruct, reconstruct_many
from .summary import check_convergence, load_posterior, save_posterior, summarize

__all__ = [
    "LogUniformPrior", "MstarPrior", "parse_prior", "SourceInput",
    "hi_mass_model", "hi_mass_model_flux", "ModelData", "FluxTables", "reconstruct", "reconstruct_many", "pointwise_log_likelihood", "summarize", "save_posterior", "load_posterior",
    "check_convergence", "grid_posterior", "GridPosterior", "QuadraturePosteriors",
    "quadrature_posteriors", "quadrature_draws",
]
