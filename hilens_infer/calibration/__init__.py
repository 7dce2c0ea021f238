"""Calibration and planning: simulation-based calibration (SBC), the bias experiment, relative-uncertainty curves.

METHOD.md "Validation experiments": the posteriors of :mod:`hilens_infer.infer` must be calibrated
(coverage) and unbiased. Every study here draws mock observations through the SAME forward model
as the simulations (METHOD.md "Forward model"), with FRESH ray-traced disks, never through the
emulator, so that emulator error shows up as miscalibration (:class:`hilens_infer.simulate.ForwardModel`).
Each mock is then reconstructed with the emulator-based posterior (METHOD.md "Inference") by one of two engines:

* ``"nuts"``: :func:`hilens_infer.infer.reconstruct_many` (NUTS, all mocks in one vectorised call; :mod:`.nuts`);
* ``"quadrature"``: the same posterior by direct numerical integration on a grid
  (:func:`hilens_infer.infer.quadrature_posteriors`), the reference that NUTS is checked against
  (:func:`compare_engines`).

Submodules, lowest layer first: ``util`` (shared argument helpers, :func:`to_jsonable`); ``nuts`` (the NUTS
engine); ``stats`` (SBC ranks, rank uniformity, binomial coverage; Talts et al. 2018); ``common`` (helpers
shared by the studies: :func:`median_mu`, :func:`default_sigma_jyhz`, the engine dispatch); the studies ``sbc``
(:func:`run_sbc`, :func:`diagnose_sbc`, with the SBC's noise model), ``bias`` (:func:`bias_experiment`) and
``curves`` (:func:`relative_uncertainty_curves`); ``prepare`` (:func:`prepare_emulator`: simulate + fit).
Their figures are in :mod:`hilens_infer.plots.calibration`. Submodules import each other directly, never
through this package.
"""
from __future__ import annotations

from .bias import BiasResult, bias_experiment, bias_table
from .common import default_sigma_jyhz, median_mu
from .curves import relative_uncertainty_curves
from .nuts import nuts_posteriors
from .prepare import emulators_for, prepare_emulator
from .sbc import SBCResult, compare_engines, diagnose_sbc, run_sbc
from .stats import interval_coverage, rank_uniformity, sbc_ranks
from .util import to_jsonable

__all__ = [
    "to_jsonable", "nuts_posteriors",
    "sbc_ranks", "rank_uniformity", "interval_coverage", "SBCResult", "run_sbc", "compare_engines",
    "diagnose_sbc", "BiasResult", "bias_experiment", "bias_table", "relative_uncertainty_curves",
    "default_sigma_jyhz", "prepare_emulator", "emulators_for", "median_mu",
]
