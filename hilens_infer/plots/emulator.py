"""The figure of an emulator's validation: :func:`plot_pit` (PIT histograms per mass bin).

It follows the contract of :mod:`hilens_infer.plots` (returns the Figure, writes nothing).
"""
from __future__ import annotations

import math

import numpy as np

from ..emulator import EmulatorValidation


def plot_pit(validation: EmulatorValidation, title: str = "", fig=None):
    """PIT histograms of :func:`~hilens_infer.emulator.validate_emulator`, one panel per mass bin [log10 Msun]
    with the bin's KS p-value; the grey band is +-2 sigma of a uniform histogram's bars, so a flat histogram
    within it means calibrated. ``fig``: a Figure to draw the panels into (default a new one). Returns the
    Figure (the demo and ``hilens emulate validate`` save it at dpi 110)."""
    import matplotlib.pyplot as plt

    nb = len(validation.n)
    if fig is None:
        fig = plt.figure(figsize=(2.6 * nb, 2.6))
    axes = fig.subplots(1, nb, sharey=True, squeeze=False)
    for i, ax in enumerate(axes[0]):
        u = validation.pit[i] if i < len(validation.pit) else np.array([])
        nbins = 20
        if u.size:
            ax.hist(u, bins=nbins, range=(0, 1), density=True, color="C0", alpha=0.8)
            band = 2 * math.sqrt(nbins / u.size)
            ax.axhspan(1 - band, 1 + band, color="0.8", zorder=0)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xlabel("PIT")
        ax.set_title(f"[{validation.bin_edges[i]:.2f}, {validation.bin_edges[i + 1]:.2f}]\n"
                     f"KS p={validation.ks_pvalue[i]:.2f}", fontsize=8)
    axes[0][0].set_ylabel("density")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
