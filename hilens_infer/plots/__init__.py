"""Figures, one module per area.

The contract of every figure function here:

* it takes ``ax=None`` (or ``fig=None`` for a figure of several panels) and draws into what it is given, else
  into a new Figure;
* it returns the matplotlib Figure (never calls ``show``);
* it never calls ``matplotlib.use`` (on a machine without a display matplotlib picks Agg itself);
* it writes nothing: the caller saves (``fig.savefig(path, dpi=...)``) and closes the figure.

Modules: :mod:`.axes` (:func:`figure_and_axes`, :func:`save_figure`: the shared steps), :mod:`.lens` (critical curves and caustics, multiple images, lensed images), :mod:`.simulate` (figures of
simulation ensembles), :mod:`.emulator` (PIT histograms), :mod:`.infer` (corner plot of a reconstruction),
:mod:`.calibration` (SBC ranks and coverage, relative uncertainty curves), :mod:`.systematics` (mu_HI(M_HI) of every
lens model of a comparison), :mod:`.population` (the M*-M_HI relation, its corner plot, the forecast),
:mod:`.spectrum` (intrinsic and lensed 21-cm lines, mu(v)) and :mod:`.survey` (the survey report's figures).
"""
from __future__ import annotations

from .axes import figure_and_axes, save_figure
from .calibration import plot_relative_uncertainty, plot_sbc
from .emulator import plot_pit
from .infer import plot_corner
from .lens import (critical_curves, default_region, inverse_magnification_grid, lens_figure, plot_critical_curves,
                   plot_lensed_image, select_systems)
from .population import plot_forecast, plot_population_corner, plot_relation
from .simulate import (plot_flux_cdf, plot_mean_image_field, plot_mu_mhi, plot_mu_mhi_emulator, plot_mu_vs_pa,
                       plot_source_plane_map)
from .spectrum import plot_line_profiles
from .survey import plot_flux_redshift, plot_mu_mhi_sample, plot_targets_on_sky
from .systematics import plot_mu_mhi_models

__all__ = ["critical_curves", "inverse_magnification_grid", "plot_critical_curves", "plot_lensed_image",
           "lens_figure", "select_systems", "default_region",
           "plot_mu_mhi", "plot_flux_cdf", "plot_mean_image_field", "plot_source_plane_map", "plot_mu_vs_pa",
           "plot_mu_mhi_emulator", "plot_pit", "plot_corner", "plot_sbc", "plot_relative_uncertainty",
           "plot_mu_mhi_models", "plot_population_corner", "plot_relation", "plot_forecast",
           "plot_mu_mhi_sample", "plot_flux_redshift", "plot_targets_on_sky", "plot_line_profiles", "figure_and_axes",
           "save_figure"]
