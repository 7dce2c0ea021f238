"""Figures, one module per area.

The contract of every figure function here:

* it takes ``ax=None`` (or ``fig=None`` for a figure of several panels) and draws into what it is given, else
  into a new Figure;
* it returns the matplotlib Figure (never calls ``show``);
* it never calls ``matplotlib.use`` (on a machine without a display matplotlib picks Agg itself);
* it writes nothing: the caller saves (``fig.savefig(path, dpi=...)``) and closes the figure.

Modules: :mod:`.lens` (critical curves and caustics, lensed images), :mod:`.simulate` (figures of simulation
ensembles), :mod:`.systematics` (mu_HI(M_HI) of every lens model of a comparison).
"""
from __future__ import annotations

from .lens import (critical_curves, default_region, inverse_magnification_grid, lens_figure, plot_critical_curves,
                   plot_lensed_image, select_systems)
from .simulate import (plot_flux_cdf, plot_mean_image_field, plot_mu_mhi, plot_mu_mhi_emulator, plot_mu_vs_pa,
                       plot_source_plane_map)
from .systematics import plot_mu_mhi_models

__all__ = ["critical_curves", "inverse_magnification_grid", "plot_critical_curves", "plot_lensed_image",
           "lens_figure", "select_systems", "default_region",
           "plot_mu_mhi", "plot_flux_cdf", "plot_mean_image_field", "plot_source_plane_map", "plot_mu_vs_pa",
           "plot_mu_mhi_emulator", "plot_mu_mhi_models"]
