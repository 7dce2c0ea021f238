"""Figures of simulation ensembles: mu_HI(M_HI) bands, p(S_HI), mean lensed image, source-plane map, mu(PA), and
the ray-traced draws beside an emulator's bands.

Every function follows the contract of :mod:`hilens_infer.plots` (``ax=None``, returns the Figure, writes
nothing). Inputs are the dicts of :mod:`hilens_infer.simulate`'s summary functions.
"""
from __future__ import annotations

import numpy as np

from .axes import figure_and_axes
from .lens import inverse_magnification_grid

__all__ = ["plot_mu_mhi", "plot_flux_cdf", "plot_mean_image_field", "plot_source_plane_map", "plot_mu_vs_pa",
           "plot_mu_mhi_emulator"]


def plot_mu_mhi(bands: dict, title: str = "", ax=None):
    """mu_HI versus log10 M_HI: mean (line), median (dashed), 68 % and 95 % bands (``simulate.mu_mhi_bands``)."""
    fig, ax = figure_and_axes(ax, (6, 4.2))
    ok = bands["n"] > 0
    x = bands["centre"][ok]
    ax.fill_between(x, bands["lo95"][ok], bands["hi95"][ok], color="tab:blue", alpha=0.18, lw=0, label="95 %")
    ax.fill_between(x, bands["lo68"][ok], bands["hi68"][ok], color="tab:blue", alpha=0.35, lw=0, label="68 %")
    ax.plot(x, bands["mean"][ok], color="tab:blue", lw=1.8, label="mean")
    ax.plot(x, bands["median"][ok], color="navy", lw=1.0, ls="--", label="median")
    ax.set_xlabel(r"$\log_{10} M_{\rm HI}$ [M$_\odot$]")
    ax.set_ylabel(r"$\mu_{\rm HI}$")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_flux_cdf(fd: dict, title: str = "", ax=None):
    """Cumulative distribution of S_HI [Jy Hz], median, 68/95 % intervals (``simulate.flux_distribution``)."""
    fig, ax = figure_and_axes(ax, (6, 4.2))
    ax.axvspan(fd["lo95"], fd["hi95"], color="tab:orange", alpha=0.15, lw=0, label="95 % interval")
    ax.axvspan(fd["lo68"], fd["hi68"], color="tab:orange", alpha=0.3, lw=0, label="68 % interval")
    ax.step(fd["flux"], fd["cdf"], where="post", color="k", lw=1.2, label=r"$P(<S_{\rm HI})$")
    ax.axvline(fd["median"], color="tab:red", lw=1, label=f"median {fd['median']:.3g} Jy Hz")
    ax.set_xscale("log")
    ax.set_xlabel(r"$S_{\rm HI}$ [Jy Hz]")
    ax.set_ylabel("cumulative probability")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_mean_image_field(mean: dict, lens=None, z_source: float | None = None, field_half_size: float | None = None,
                          cosmology=None, title: str = "", critical_pixel: float = 1.0, levels: int = 6, ax=None):
    """Contours of the mean lensed HI image (``simulate.mean_lensed_image``) over the field.

    Background: log10 |mu| of a point source at ``z_source`` (from ``lens``) over a square field of
    ``field_half_size`` arcsec about the image (default: the image extent plus 30"), with the
    critical curves; axes are arcsec East (to the left) and North in the lens frame.
    """
    img = mean["image"]
    xl, xr, yb, yt = mean["extent"]
    cx, cy = 0.5 * (xl + xr), 0.5 * (yb + yt)
    h = field_half_size or 0.5 * max(abs(xl - xr), abs(yt - yb)) + 30.0
    fig, ax = figure_and_axes(ax, (6.4, 5.6))
    if lens is not None and z_source is not None:
        gx = np.arange(cx - h, cx + h + 0.5 * critical_pixel, critical_pixel)
        gy = np.arange(cy - h, cy + h + 0.5 * critical_pixel, critical_pixel)
        X, Y = np.meshgrid(gx, gy)
        det = inverse_magnification_grid(lens, z_source, X, Y, cosmology)
        with np.errstate(divide="ignore"):
            lm = np.log10(np.clip(1.0 / np.abs(det), 1e-2, 1e3))
        pc = ax.pcolormesh(gx, gy, lm, cmap="Greys", shading="nearest", vmin=0, vmax=2)
        fig.colorbar(pc, ax=ax, label=r"$\log_{10}|\mu_{\rm point}|$")
        ax.contour(gx, gy, det, levels=[0.0], colors="crimson", linewidths=0.7)
    if img.max() > 0:
        lv = np.geomspace(img.max() * 1e-2, img.max() * 0.9, levels)
        ny, nx = img.shape
        xs = np.linspace(xl, xr, nx + 1)
        xs = 0.5 * (xs[1:] + xs[:-1])
        ys = np.linspace(yb, yt, ny + 1)
        ys = 0.5 * (ys[1:] + ys[:-1])
        ax.contour(xs, ys, img, levels=lv, colors="tab:blue", linewidths=0.8)
    ax.set_xlim(cx + h, cx - h)  # East to the left
    ax.set_ylim(cy - h, cy + h)
    ax.set_aspect("equal")
    ax.set_xlabel("x [arcsec East]")
    ax.set_ylabel("y [arcsec North]")
    ax.set_title(title or "mean lensed HI image", fontsize=10)
    fig.tight_layout()
    return fig


def plot_source_plane_map(prod: dict, title: str = "", levels: int = 5, ax=None):
    """Source-plane magnification map around the source (axes arcsec East and North), mean disk contours
    (``simulate.source_plane_products``)."""
    fig, ax = figure_and_axes(ax, (6.2, 5.4))
    xe, ye, m = prod["x_edges"], prod["y_edges"], prod["mu_map"]
    with np.errstate(divide="ignore"):
        lm = np.where(m > 0, np.log10(np.maximum(m, 1e-12)), np.nan)
    pc = ax.pcolormesh(xe, ye, lm, cmap="viridis", shading="flat")
    fig.colorbar(pc, ax=ax, label=r"$\log_{10}\mu_{\rm src}$")
    d = prod["disk"]
    if d.max() > 0:
        ax.contour(prod["disk_x"], prod["disk_y"], d, levels=np.geomspace(d.max() * 1e-2, d.max() * 0.9, levels),
                   colors="w", linewidths=0.8)
    ax.plot(*prod["centre"], "+", color="tab:red", ms=9)
    ax.set_xlim(xe[0], xe[-1])  # xe decreases: East on the left
    ax.set_ylim(ye[0], ye[-1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [arcsec East]")
    ax.set_ylabel("y [arcsec North]")
    ax.set_title(title or "source-plane magnification and mean HI disk", fontsize=10)
    fig.tight_layout()
    return fig


def plot_mu_vs_pa(res: dict, marks: dict | None = None, title: str = "", ax=None):
    """mu_HI versus PA (deg East of North) at fixed M_HI (``simulate.mu_versus_pa``); ``marks``: {label: PA} lines."""
    fig, ax = figure_and_axes(ax, (6, 4))
    ax.plot(res["pa_deg"], res["mu"], "-o", ms=3, color="k")
    colors = ["tab:blue", "tab:red", "tab:green", "tab:orange"]
    for i, (lab, pa) in enumerate((marks or {}).items()):
        ax.axvline(float(pa) % 180.0, color=colors[i % len(colors)], ls="--", lw=1, label=f"{lab} ({pa:g} deg)")
    ax.set_xlabel("PA [deg East of North]")
    ax.set_ylabel(r"$\mu_{\rm HI}$")
    ax.set_xlim(0, 180)
    if marks:
        ax.legend(fontsize=8)
    ax.set_title(title or (f"log M_HI = {res['log_mhi']:g}, i = {res['inc_deg']:g} deg, R_c = {res['r_c']:.2f}"),
                 fontsize=10)
    fig.tight_layout()
    return fig


def plot_mu_mhi_emulator(bands: dict, emulator_bands: dict, log_mhi, mu, mock: dict | None = None, title: str = "",
                         ax=None):
    """mu_HI versus log10 M_HI [Msun]: the ray-traced draws (``log_mhi``, ``mu``), their median and 68 % per mass bin
    (``bands``: ``simulate.mu_mhi_bands``), an emulator's median and 68/95 % bands (``emulator_bands``:
    ``emulator.mu_of_mhi_bands`` on the grid ``emulator_bands["log_mhi"]``) and a mock ({"log_mhi_true", "mu_true"})."""
    fig, ax = figure_and_axes(ax, (6.2, 4.3))
    b, e = bands, emulator_bands
    g = e["log_mhi"]
    ok = b["n"] > 0
    ax.plot(log_mhi, mu, ",", color="0.6", alpha=0.6, label="ray-traced draws")
    ax.errorbar(b["centre"][ok], b["median"][ok], yerr=[b["median"][ok] - b["lo68"][ok], b["hi68"][ok] - b["median"][ok]],
                fmt="o", ms=3, color="k", capsize=2, label="draws: median, 68 %")
    ax.fill_between(g, e["mu_lo95"], e["mu_hi95"], color="tab:blue", alpha=0.18, lw=0, label="emulator 95 %")
    ax.fill_between(g, e["mu_lo68"], e["mu_hi68"], color="tab:blue", alpha=0.35, lw=0, label="emulator 68 %")
    ax.plot(g, e["mu_median"], color="tab:blue", lw=1.5, label="emulator median")
    if mock is not None:
        ax.plot([mock["log_mhi_true"]], [mock["mu_true"]], "*", ms=12, color="tab:red", label="mock (fresh disk)")
    ax.set_xlabel(r"$\log_{10} M_{\rm HI}$ [M$_\odot$]")
    ax.set_ylabel(r"$\mu_{\rm HI}$")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig
