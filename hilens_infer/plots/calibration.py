"""Figures of the calibration studies: :func:`plot_sbc` (SBC ranks and coverage) and
:func:`plot_relative_uncertainty` (Delta M_HI / <M_HI> versus S_HI).

They follow the contract of :mod:`hilens_infer.plots` (``ax=None`` or ``fig=None``, return the Figure, write
nothing).
"""
from __future__ import annotations

import numpy as np

from ..calibration import SBCResult
from .axes import figure_and_axes


def plot_sbc(result: SBCResult, title: str = "", fig=None):
    """Figure of :func:`~hilens_infer.calibration.run_sbc`: rank histogram with the 99 % binomial band of a uniform
    histogram, and the empirical coverage of the 68/95 % intervals with binomial 1- and 2-sigma bars. ``fig``: a
    Figure to draw the two panels into (default a new one). Returns the Figure (callers save it at dpi 110)."""
    import matplotlib.pyplot as plt
    from scipy import stats

    if fig is None:
        fig = plt.figure(figsize=(9.5, 3.6))
    a1, a2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    u = result.uniformity
    b = u["n_bins"]
    cnt = np.asarray(u["counts"])
    exp = np.asarray(u["expected"])
    x = np.arange(b)
    pb = exp / result.n
    lo = stats.binom.ppf(0.005, result.n, pb)
    hi = stats.binom.ppf(0.995, result.n, pb)
    a1.fill_between(np.r_[x, b] - 0.5, np.r_[lo, lo[-1]], np.r_[hi, hi[-1]], step="post", color="0.85",
                    label="99 % band (uniform)")
    a1.bar(x, cnt, width=0.9, color="tab:blue", alpha=0.8, label="ranks")
    a1.axhline(result.n / b, color="k", lw=0.8)
    a1.set_xlabel(f"rank of truth among L = {result.n_rank_draws} draws (binned)")
    a1.set_ylabel("mocks")
    a1.set_title(f"SBC ranks: chi2 p = {u['p_chi2']:.2f}, KS p = {u['p_ks']:.2f}", fontsize=9)
    a1.legend(fontsize=7, loc="lower right")
    for i, (k, c) in enumerate(result.coverage.items()):
        a2.errorbar([i], [c["fraction"]], yerr=[[2 * c["sigma_nominal"]], [2 * c["sigma_nominal"]]], fmt="none",
                    ecolor="0.6", elinewidth=6, alpha=0.6)
        a2.errorbar([i], [c["fraction"]], yerr=[c["sigma_empirical"]], fmt="o", color="tab:red", capsize=3)
        a2.plot([i - 0.3, i + 0.3], [c["nominal"]] * 2, color="k", lw=1.2)
    a2.set_xticks(range(len(result.coverage)))
    a2.set_xticklabels([f"{k} %" for k in result.coverage])
    a2.set_xlim(-0.6, len(result.coverage) - 0.4)
    a2.set_ylabel("empirical coverage")
    a2.set_title("coverage (black: nominal;\ngrey: nominal-centred 2 sigma)", fontsize=8)
    fig.suptitle(title or f"SBC: {result.n} mocks, {result.engine}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_relative_uncertainty(curves: dict, title: str = "", ax=None):
    """Figure of :func:`~hilens_infer.calibration.relative_uncertainty_curves`: Delta M_HI / <M_HI> (68 %: solid,
    95 %: dashed) versus S_HI [Jy Hz], lensing only and with noise. ``ax``: the Axes to draw into (default a new
    Figure). Returns the Figure (callers save it at dpi 110)."""
    fig, ax = figure_and_axes(ax, (6, 4.2))
    s = curves["flux_jyhz"]
    ax.plot(s, curves["d68_lensing"], color="tab:blue", label="lensing only, 68 %")
    ax.plot(s, curves["d95_lensing"], color="tab:blue", ls="--", label="lensing only, 95 %")
    ax.plot(s, curves["d68_noise"], color="tab:red", label=f"with noise (S/N = {curves['snr']:g}), 68 %")
    ax.plot(s, curves["d95_noise"], color="tab:red", ls="--", label=f"with noise (S/N = {curves['snr']:g}), 95 %")
    ax.set_xscale("log")
    ax.set_xlabel(r"$S_{\rm HI}$ [Jy Hz]")
    ax.set_ylabel(r"$\Delta M_{\rm HI} / \langle M_{\rm HI} \rangle$")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig
