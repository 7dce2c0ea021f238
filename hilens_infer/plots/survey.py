"""Survey figures (``hilens survey``'s report), from the rows of ``targets.csv`` (dicts).

* :func:`plot_mu_mhi_sample`: per cluster, every target's median mu_HI (68 % bar) against its median
  predicted log M_HI, coloured by redshift;
* :func:`plot_flux_redshift`: median predicted lensed flux (68 % bar) against redshift, all clusters, with the
  selection's flux cut;
* :func:`plot_targets_on_sky`: a cluster's targets on the sky (arcsec East/North of the selection model's
  reference) over that model's critical curve for a source at z = 1.

Each takes ``ax=None`` and returns the Figure (the :mod:`hilens_infer.plots` contract).
"""
from __future__ import annotations

import math

import numpy as np

from ..lens.base import model_footprint
from ..simulate import lens_label, load_lens_cached
from .axes import figure_and_axes
from .lens import critical_curves

__all__ = ["plot_mu_mhi_sample", "plot_flux_redshift", "plot_targets_on_sky"]


def plot_mu_mhi_sample(rows, cluster: str, ax=None):
    """Median mu_HI (16-84 % bars) against median log10 M_HI [Msun] of one cluster's targets, coloured by z."""
    fig, ax = figure_and_axes(ax)
    r = [d for d in rows if d["cluster"] == cluster]
    if r:
        x = np.array([d["log_mhi"] for d in r])
        y = np.array([d["mu_hi_median"] for d in r])
        xe = np.array([[d["log_mhi"] - d["log_mhi_lo68"], d["log_mhi_hi68"] - d["log_mhi"]] for d in r]).T
        ye = np.array([[d["mu_hi_median"] - d["mu_hi_lo68"], d["mu_hi_hi68"] - d["mu_hi_median"]] for d in r]).T
        ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="none", ecolor="0.7", lw=0.8, zorder=1)
        sc = ax.scatter(x, y, c=[d["z"] for d in r], cmap="viridis", s=22, zorder=2)
        fig.colorbar(sc, ax=ax, label="z")
        ax.set_yscale("log")
    ax.set_xlabel(r"predicted $\log_{10} M_{\rm HI}$ [M$_\odot$] (median, 68 %)")
    ax.set_ylabel(r"$\mu_{\rm HI}$ (median, 68 %)")
    ax.set_title(f"{cluster}: {len(r)} targets")
    return fig


def plot_flux_redshift(rows, flux_min_jyhz: float | None = None, ax=None):
    """Median predicted lensed HI flux [Jy Hz] (16-84 % bars) against redshift, one colour per cluster."""
    fig, ax = figure_and_axes(ax)
    for cl in sorted({d["cluster"] for d in rows}):
        r = [d for d in rows if d["cluster"] == cl]
        z = np.array([d["z"] for d in r])
        f = np.array([d["flux_jyhz_median"] for d in r])
        fe = np.array([[d["flux_jyhz_median"] - d["flux_jyhz_lo68"], d["flux_jyhz_hi68"] - d["flux_jyhz_median"]]
                       for d in r]).T
        ax.errorbar(z, f, yerr=fe, fmt="o", ms=3.5, lw=0.7, label=f"{cl} ({len(r)})")
    if flux_min_jyhz:
        ax.axhline(flux_min_jyhz, color="k", ls=":", lw=0.8, label=f"selection cut {flux_min_jyhz:g} Jy Hz")
    ax.set_yscale("log")
    ax.set_xlabel("z")
    ax.set_ylabel(r"predicted lensed $S_{\rm HI}$ [Jy Hz]")
    ax.legend(fontsize=8)
    return fig


def plot_targets_on_sky(rows, cluster: str, lens_spec: str, z_curve: float = 1.0, half_size_arcsec: float | None = None,
                        ax=None, pixel_arcsec: float = 0.5):
    """A cluster's targets (colour: log10 median flux [Jy Hz]) on the sky, in arcsec East/North of ``lens_spec``'s
    reference point, over its critical curve for a source at ``z_curve``."""
    fig, ax = figure_and_axes(ax, (6.0, 5.5))
    lens = load_lens_cached(lens_spec)
    r = [d for d in rows if d["cluster"] == cluster]
    x, y = (np.asarray(v, float) for v in lens.frame.to_offsets(np.array([d["ra"] for d in r]),
                                                                np.array([d["dec"] for d in r])))
    h = half_size_arcsec or max(60.0, float(np.max(np.abs(np.concatenate([x, y]))) + 10.0) if r else 60.0)
    fp = model_footprint(lens)
    reg = (-h, h, -h, h)
    if fp is not None:
        reg = (max(-h, fp[0]), min(h, fp[1]), max(-h, fp[2]), min(h, fp[3]))
    crit, _ = critical_curves(lens, z_curve, reg, pixel_arcsec=pixel_arcsec)
    for k, line in enumerate(crit):
        ax.plot(line[:, 0], line[:, 1], color="crimson", lw=0.8, label=f"critical curve, z = {z_curve:g}" if k == 0 else None)
    if r:
        sc = ax.scatter(x, y, c=np.log10([d["flux_jyhz_median"] for d in r]), cmap="plasma", s=26, edgecolor="k",
                        lw=0.3, zorder=3)
        fig.colorbar(sc, ax=ax, label=r"$\log_{10} S_{\rm HI}$ [Jy Hz]")
        for d, xi, yi in zip(r, x, y):
            if d["rank"] <= 10:
                ax.annotate(str(d["rank"]), (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(h, -h)  # East to the left
    ax.set_ylim(-h, h)
    ax.set_aspect("equal")
    ax.set_xlabel('x [arcsec East]')
    ax.set_ylabel('y [arcsec North]')
    ax.set_title(f"{cluster}: targets over {lens_label(lens_spec)}")
    ax.legend(fontsize=8, loc="lower left")
    return fig
