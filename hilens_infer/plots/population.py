"""Figures of population fits and forecasts (:mod:`hilens_infer.population`): :func:`plot_population_corner`
(alpha, beta, sigma), :func:`plot_relation` (the fitted log M_HI - log M* relation and every source) and
:func:`plot_forecast` (expected widths against observing time)."""
from __future__ import annotations

import numpy as np

from ..population.model import LOG_MSTAR_PIVOT
from .axes import figure_and_axes


def plot_population_corner(idata, truth: dict | None = None, fig=None):
    """Corner plot (``corner`` package) of alpha [log10 Msun], beta and sigma [dex] (and gamma) of a
    :func:`hilens_infer.population.fit_population` posterior; ``truth`` {name: value} marks true values.

    Draws into ``fig`` (a Figure with room for the panels) or a new Figure and returns it; writes nothing (the CLI
    saves it with ``fig.savefig(path, dpi=110)``).
    """
    import corner

    post = idata.posterior
    names = [k for k in ("alpha", "beta", "sigma", "gamma") if k in post]
    arr = np.stack([np.asarray(post[k].values).ravel() for k in names], axis=1)
    return corner.corner(arr, labels=[rf"$\{k}$" for k in names], quantiles=[0.16, 0.5, 0.84], show_titles=True,
                         truths=[truth.get(k) for k in names] if truth else None, fig=fig)


def plot_relation(idata, truth: dict | None = None, ax=None):
    """log M_HI vs log M* [log10 Msun]: the posterior band (68/95 %) of alpha + beta (log M* - 10) and every
    source's posterior (median and 68 % intervals of log M* and log M_HI; open markers for upper limits) of a
    :func:`hilens_infer.population.fit_population` result; ``truth`` {alpha, beta} draws the true relation.

    Draws into ``ax`` or a new 6.0 x 4.6 in Figure and returns the Figure; writes nothing (the CLI saves it with
    ``fig.savefig(path, dpi=110)``).
    """
    post = idata.posterior
    a = np.asarray(post["alpha"].values).ravel()
    b = np.asarray(post["beta"].values).ravel()
    xs = np.asarray(post["log_mstar"].values).reshape(-1, post.sizes["source"])
    ys = np.asarray(post["log_mhi"].values).reshape(-1, post.sizes["source"])
    up = np.asarray(idata.constant_data["upper_limit"].values).astype(bool)
    lo_m, hi_m = np.percentile(xs, 1), np.percentile(xs, 99)
    grid = np.linspace(lo_m - 0.2, hi_m + 0.2, 60)
    lines = a[:, None] + b[:, None] * (grid[None] - LOG_MSTAR_PIVOT)
    new = ax is None
    fig, ax = figure_and_axes(ax, (6.0, 4.6))
    for lo, hi, al in ((2.5, 97.5, 0.18), (16, 84, 0.35)):
        ax.fill_between(grid, np.percentile(lines, lo, 0), np.percentile(lines, hi, 0), color="C0", alpha=al, lw=0)
    ax.plot(grid, np.median(lines, 0), color="C0", label="relation (posterior median, 68/95 %)")
    qx = np.percentile(xs, [16, 50, 84], axis=0)
    qy = np.percentile(ys, [16, 50, 84], axis=0)
    for sel, mk, lab in ((~up, "o", "detections / forced"), (up, "v", "upper limits")):
        if sel.any():
            ax.errorbar(qx[1, sel], qy[1, sel], xerr=[qx[1, sel] - qx[0, sel], qx[2, sel] - qx[1, sel]],
                        yerr=[qy[1, sel] - qy[0, sel], qy[2, sel] - qy[1, sel]], fmt=mk, ms=3.5, color="k",
                        mfc="k" if mk == "o" else "none", elinewidth=0.6, alpha=0.7, label=f"sources: {lab}")
    if truth and "alpha" in truth and "beta" in truth:
        ax.plot(grid, truth["alpha"] + truth["beta"] * (grid - LOG_MSTAR_PIVOT), "r--", lw=1, label="truth")
    ax.set_xlabel(r"$\log_{10} M_*/M_\odot$")
    ax.set_ylabel(r"$\log_{10} M_{\rm HI}/M_\odot$ (shrunk posteriors)")
    ax.legend(fontsize=7, loc="best")
    if new:
        fig.tight_layout()
    return fig


def plot_forecast(result: dict, fig=None):
    """68 % widths of alpha [dex] and beta versus total hours, one line per number of targets, from
    :func:`hilens_infer.population.forecast`'s result.

    Draws its two panels into ``fig`` or a new 8.0 x 3.4 in Figure and returns it; writes nothing (the CLI saves
    it with ``fig.savefig(path, dpi=110)``).
    """
    import matplotlib.pyplot as plt

    rows = result["rows"]
    if fig is None:
        fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.4))
    else:
        axes = fig.subplots(1, 2)
    for ax, k in zip(axes, ("alpha", "beta")):
        for n in sorted({r["n_targets"] for r in rows}):
            sel = sorted((r for r in rows if r["n_targets"] == n), key=lambda r: r["hours_total"])
            ax.errorbar([r["hours_total"] for r in sel], [r[f"{k}_width68"] for r in sel],
                        yerr=[r[f"{k}_width68_sd"] for r in sel], marker="o", ms=3, label=f"{n} targets")
        ax.set_xscale("log")
        ax.set_xlabel("total hours")
        ax.set_ylabel(f"expected 68 % width of {k}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
