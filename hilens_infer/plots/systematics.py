"""The figure of a lens-model comparison: :func:`plot_mu_mhi_models` (mu_HI versus M_HI for every model).

It follows the contract of :mod:`hilens_infer.plots` (returns the Figure, writes nothing).
"""
from __future__ import annotations

from typing import Mapping

from ..errors import InputError

__all__ = ["plot_mu_mhi_models"]


def plot_mu_mhi_models(bands: dict, title: str = "", teams: Mapping[str, str | None] | None = None, fig=None):
    """mu_HI versus log10 M_HI [Msun] for every lens model: one panel with all models' 16/50/84 % bands on shared
    axes, then one panel per model (68/95 % bands) with the other models' medians thin and grey.

    ``bands``: {label: :func:`hilens_infer.emulator.mu_of_mhi_bands` dict over that model's supported mass range};
    ``teams``: {label: team} for the panel titles; ``fig``: a Figure to draw the panels into (default a new one).
    Returns the Figure (the comparison saves it at dpi 130).
    """
    import matplotlib.pyplot as plt

    labels = list(bands)
    if not labels:
        raise InputError("plot_mu_mhi_models needs at least one lens model")
    n = len(labels)
    ncol = min(n + 1, 4)
    nrow = -(-(n + 1) // ncol)
    if fig is None:
        fig = plt.figure(figsize=(3.1 * ncol + 0.6, 3.0 * nrow + 0.6))
    axes = fig.subplots(nrow, ncol, sharex=True, sharey=True, squeeze=False)
    flat = list(axes.ravel())
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    col = {lab: colours[i % len(colours)] for i, lab in enumerate(labels)}
    ax0 = flat[0]
    for lab in labels:
        b = bands[lab]
        ax0.fill_between(b["log_mhi"], b["mu_lo68"], b["mu_hi68"], color=col[lab], alpha=0.22, lw=0)
        ax0.plot(b["log_mhi"], b["mu_median"], color=col[lab], lw=1.6, label=lab)
    ax0.set_title("all models: median, 68 %", fontsize=9)
    ax0.legend(fontsize=6, loc="best")
    for ax, lab in zip(flat[1:], labels):
        b = bands[lab]
        for other in labels:
            if other != lab:
                ax.plot(bands[other]["log_mhi"], bands[other]["mu_median"], color="0.6", lw=0.8)
        ax.fill_between(b["log_mhi"], b["mu_lo95"], b["mu_hi95"], color=col[lab], alpha=0.18, lw=0)
        ax.fill_between(b["log_mhi"], b["mu_lo68"], b["mu_hi68"], color=col[lab], alpha=0.38, lw=0)
        ax.plot(b["log_mhi"], b["mu_median"], color=col[lab], lw=1.8)
        team = (teams or {}).get(lab)
        ax.set_title(lab + (f" ({team})" if team else ""), fontsize=8)
    for ax in flat[n + 1:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel(r"$\log_{10} M_{\rm HI}$ [M$_\odot$]")
    for row in axes:
        row[0].set_ylabel(r"$\mu_{\rm HI}$")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
