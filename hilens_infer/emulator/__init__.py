"""Emulator of p(log10 mu_HI | log10 M_HI) for one (source, lens model): a spline-weighted Gaussian mixture.

METHOD.md "Inference" needs p(mu_HI | M_HI) from the per-source simulations ("Per-source
simulation ensembles"). Ray-traced magnifications are skewed (tails to high mu near caustics)
and can be multimodal, so the emulator is a conditional Gaussian mixture in y = log10 mu:

    p(y | x) = sum_k pi_k(x) Normal(y | m_k(x), s_k(x)),    x = log10 M_HI [Msun]

(a mixture density network with a spline "network", Bishop 1994, "Mixture density networks",
Eq. 23), whose softmax logits, means and log-widths are cubic B-splines in x over the fitted
mass range (de Boor 1978, Cox-de Boor recursion), fitted by maximum likelihood with a
second-difference (P-spline) penalty on the coefficients (Eilers & Marx 1996, Stat. Sci. 11, 89,
Eq. 6). Outside the fitted range the parameters are held at their edge values (and
:mod:`hilens_infer.infer` warns).

Everything callable on an :class:`Emulator` is JAX and differentiable in log10 M_HI.

Submodules, lowest layer first: :mod:`.basis` (knots and the B-spline basis), :mod:`.mixture` (the mixture
kernels, pure JAX), :mod:`.io` (the JSON format and its checksum), :mod:`.model` (:class:`Emulator`,
:class:`EmulatorConfig`, :class:`EmulatorArrays`, :func:`load_emulator`), :mod:`.fit` (:func:`fit_emulator`,
optax), :mod:`.validate` (:func:`validate_emulator`, numbers only; the PIT figure is
:func:`hilens_infer.plots.emulator.plot_pit`). This ``__init__`` only re-exports the public names.
"""
from __future__ import annotations

from .basis import bspline_basis, clamped_knots
from .fit import MIN_DRAWS_PER_COMPONENT, fit_emulator, min_simulated_draws
from .io import FORMAT_NAME, FORMAT_VERSION
from .mixture import (mixture_cdf, mixture_components, mixture_log_prob, mixture_log_prob_numpy, mixture_on_grid,
                      mixture_quantile)
from .model import (Emulator, EmulatorArrays, EmulatorConfig, check_emulator_redshift, compiled_components,
                    load_emulator, mu_of_mhi_bands)
from .validate import MIN_DRAWS_PER_BIN, EmulatorValidation, validate_emulator

__all__ = [
    "EmulatorConfig", "Emulator", "EmulatorArrays", "EmulatorValidation",
    "fit_emulator", "load_emulator", "validate_emulator", "mu_of_mhi_bands", "check_emulator_redshift",
    "min_simulated_draws", "MIN_DRAWS_PER_COMPONENT", "MIN_DRAWS_PER_BIN", "FORMAT_NAME", "FORMAT_VERSION",
    "bspline_basis", "clamped_knots", "compiled_components", "mixture_components", "mixture_cdf", "mixture_log_prob",
    "mixture_log_prob_numpy", "mixture_quantile", "mixture_on_grid",
]
