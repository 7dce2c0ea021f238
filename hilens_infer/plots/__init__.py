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

from .lens import critical_curves, inverse_magnification_grid, plot_critical_curves, plot_lensed_image

__all__ = ["critical_curves", "inverse_magnification_grid", "plot_critical_curves", "plot_lensed_image"]
