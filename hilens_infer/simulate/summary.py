"""Summaries of an ensemble: mu-M_HI bands, flux distribution, correlations, the summary-table row,
mean lensed image (and its FITS), source-plane products, mu versus PA. Inputs are SimulationSets;
nothing imports it within simulate.
"""
from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .._version import __version__
from ..cosmology import Cosmology, default_cosmology
from ..hi.disk import projected_surface_density
from ..raytrace import HI_DISK, GridSettings, build_source_plane_grid, hi_disk_params, hi_disk_radius_arcsec
from ..simset import DRAW_DIM
from ..sources import Source
from .grids import level_grid, search_settings
from .priors import LN_RC_MEAN


def mu_mhi_bands(ds: xr.Dataset, edges=None, bin_dex: float = 0.25) -> dict:
    """mu_HI versus log10 M_HI: per bin the mean, median and 68/95 % central intervals (16/84, 2.5/97.5 %).

    ``edges`` [log10 Msun] default: ``bin_dex`` wide bins over the draws' range. Returns arrays
    ``edges``, ``centre``, ``n``, ``mean``, ``median``, ``lo68``, ``hi68``, ``lo95``, ``hi95`` (NaN for empty bins).
    """
    x = np.asarray(ds["log_mhi"].values, float)
    mu = np.asarray(ds["mu"].values, float)
    if edges is None:
        lo = math.floor(x.min() / bin_dex) * bin_dex
        hi = math.ceil(x.max() / bin_dex) * bin_dex
        edges = np.arange(lo, hi + 0.5 * bin_dex, bin_dex)
        if edges.size < 2:
            edges = np.array([lo, lo + bin_dex])
    edges = np.asarray(edges, float)
    k = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    nb = edges.size - 1
    out = {name: np.full(nb, np.nan) for name in ("mean", "median", "lo68", "hi68", "lo95", "hi95")}
    out["n"] = np.zeros(nb, int)
    for b in range(nb):
        v = mu[k == b]
        out["n"][b] = v.size
        if v.size:
            out["mean"][b] = v.mean()
            out["median"][b], out["lo68"][b], out["hi68"][b], out["lo95"][b], out["hi95"][b] = np.percentile(
                v, [50, 16, 84, 2.5, 97.5])
    out["edges"] = edges
    out["centre"] = 0.5 * (edges[1:] + edges[:-1])
    return out


def flux_distribution(ds: xr.Dataset) -> dict:
    """Cumulative distribution of the lensed flux S_HI [Jy Hz] with its median and 68/95 % central intervals.

    Returns ``flux`` (sorted), ``cdf`` (empirical, (i + 1)/n), ``median``, ``mean``, ``lo68``, ``hi68``,
    ``lo95``, ``hi95`` (percentiles 16/84 and 2.5/97.5).
    """
    f = np.sort(np.asarray(ds["flux_jyhz"].values, float))
    q = np.percentile(f, [50, 16, 84, 2.5, 97.5])
    return {"flux": f, "cdf": (np.arange(f.size) + 1.0) / f.size, "median": q[0], "mean": float(f.mean()),
            "lo68": q[1], "hi68": q[2], "lo95": q[3], "hi95": q[4]}


def correlation_mu_mhi(ds: xr.Dataset) -> dict:
    """Pearson correlation of mu_HI with M_HI (``r``, linear M_HI) and with log10 M_HI (``r_log``), with p-values."""
    from scipy import stats

    x = np.asarray(ds["log_mhi"].values, float)
    mu = np.asarray(ds["mu"].values, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(mu) == 0:
        return {"r": float("nan"), "p": float("nan"), "r_log": float("nan"), "p_log": float("nan")}
    r, p = stats.pearsonr(mu, 10.0 ** x)
    rl, pl = stats.pearsonr(mu, x)
    return {"r": float(r), "p": float(p), "r_log": float(rl), "p_log": float(pl)}


def summarize_simset(ds: xr.Dataset) -> dict:
    """One row of the summary table for an ensemble: source, lens model, prior, n, mu and flux statistics,
    corr(mu_HI, M_HI), and the M*-M_HI relation used (JSON of ``MaddoxRelation.describe``)."""
    mu = np.asarray(ds["mu"].values, float)
    fd = flux_distribution(ds)
    c = correlation_mu_mhi(ds)
    q = np.percentile(mu, [50, 16, 84, 2.5, 97.5])
    row = {"source": ds.attrs["source"], "lens_model": ds.attrs["lens_model"], "z_source": float(ds.attrs["z_source"]),
           "prior": ds.attrs["prior"], "n": int(mu.size), "mu_mean": float(mu.mean()), "mu_median": float(q[0]),
           "mu_lo68": float(q[1]), "mu_hi68": float(q[2]), "mu_lo95": float(q[3]), "mu_hi95": float(q[4]),
           "flux_median_jyhz": float(fd["median"]), "flux_lo68_jyhz": float(fd["lo68"]),
           "flux_hi68_jyhz": float(fd["hi68"]), "flux_lo95_jyhz": float(fd["lo95"]),
           "flux_hi95_jyhz": float(fd["hi95"]), "corr_mu_mhi": c["r"], "corr_mu_logmhi": c["r_log"],
           "mhi_relation": str(ds.attrs.get("mhi_relation", ""))}
    if "realisation" in ds:
        row["n_realisations"] = int(np.unique(ds["realisation"].values).size)
    return row


def _subset(ds: xr.Dataset, n_max: int) -> xr.Dataset:
    n = ds.sizes[DRAW_DIM]
    if n <= n_max:
        return ds
    idx = np.unique(np.linspace(0, n - 1, n_max).round().astype(int))
    return ds.isel({DRAW_DIM: idx})


def _image_grid(lens, z, centre, ds, settings, cosmo):
    rd = np.asarray(ds["r_d_kpc"].values, float) / float(cosmo.kpc_per_arcsec(z))
    st = (settings or GridSettings()).for_disk(float(rd.min()))
    radius = hi_disk_radius_arcsec(float(rd.max()), st.tail_fraction)
    st = search_settings(st, centre, radius, lens, z, cosmo)
    return build_source_plane_grid(lens, z, centre, radius, st, cosmo)


def mean_lensed_image(ds: xr.Dataset, lens, n_max: int = 64, settings: GridSettings | None = None,
                      cosmology: Cosmology | None = None) -> dict:
    """Mean lensed HI image of (up to ``n_max`` evenly picked) draws of an ensemble, on one grid.

    ``lens``: the LensModel of the ensemble (for realisations: any one). The grid resolves the
    smallest disk of the subset (``settings.for_disk``) and holds the largest. Returns
    ``image`` [ny, nx] (Jy Hz / arcsec^2; S = mu M_HI / (49.7 D_L^2), METHOD.md), ``wcs`` (North up,
    East left), ``extent`` (x at the left and right edges, y at the bottom and top; arcsec, lens
    frame), ``grid`` (the SourcePlaneGrid) and ``draws`` (the subset used).
    """
    cosmo = cosmology or default_cosmology()
    sub = _subset(ds, n_max)
    z = float(ds.attrs["z_source"])
    centre = (float(ds.attrs["source_x_arcsec"]), float(ds.attrs["source_y_arcsec"]))
    grid = _image_grid(lens, z, centre, sub, settings, cosmo)
    p = hi_disk_params(sub["log_mhi"].values, sub["r_c"].values, sub["inc_deg"].values, sub["pa_deg"].values,
                       centre[0], centre[1], z, cosmo)
    fpm = 1.0 / float(cosmo.hi_mass_per_flux(z))  # Jy Hz per Msun (METHOD.md)
    n = sub.sizes[DRAW_DIM]

    @jax.jit
    def total(g, q):  # sum over draws of the per-pixel mean density (one draw at a time: fused, little memory)
        return jax.lax.fori_loop(0, n, lambda i, acc: acc + g.pixel_values(
            HI_DISK, jax.tree_util.tree_map(lambda v: v[i], q)), jnp.zeros(g.n_pixels))

    vals = np.asarray(total(grid, {k: jnp.asarray(v) for k, v in p.items()})) / n * fpm
    i0, i1, j0, j1 = grid.lattice_bounds()
    pad = 2
    i0, j0, i1, j1 = i0 - pad, j0 - pad, i1 + pad, j1 + pad
    img = np.zeros((j1 - j0 + 1, i1 - i0 + 1))
    img[grid.ij[:, 1] - j0, grid.ij[:, 0] - i0] = vals
    pix = grid.pixel_arcsec
    cx = -0.5 * (i0 + i1) * pix
    cy = 0.5 * (j0 + j1) * pix
    w = lens.frame.grid_wcs(img.shape[1], img.shape[0], pix, cx, cy)
    extent = (-(i0 - 0.5) * pix, -(i1 + 0.5) * pix, (j0 - 0.5) * pix, (j1 + 0.5) * pix)
    return {"image": img, "wcs": w, "extent": extent, "grid": grid, "draws": sub, "pixel_arcsec": pix}


def write_mean_image(path, image, wcs, ds: xr.Dataset, n_used: int) -> Path:
    """Write a mean lensed image as FITS (Jy Hz / arcsec^2, celestial WCS, provenance in the header)."""
    from astropy.io import fits

    hdr = wcs.to_header()
    hdr["BUNIT"] = ("Jy Hz / arcsec2", "mean lensed HI surface brightness")
    hdr["SOURCE"] = (str(ds.attrs["source"])[:60], "source")
    hdr["LENS"] = (str(ds.attrs["lens_model"])[:60], "lens model")
    hdr["ZSOURCE"] = (float(ds.attrs["z_source"]), "source redshift")
    hdr["NDRAWS"] = (int(n_used), "draws averaged")
    hdr["PRIOR"] = (str(ds.attrs["prior"])[:60], "log M_HI prior")
    hdr["HILENS"] = (__version__, "hilens-infer version")
    p = Path(path)
    fits.PrimaryHDU(data=np.asarray(image, np.float64), header=hdr).writeto(p, overwrite=True)
    return p


def source_plane_products(ds: xr.Dataset, grid, n_max: int = 64, cosmology: Cosmology | None = None,
                          half_size_arcsec: float | None = None, rays_per_cell: float = 12.0) -> dict:
    """Source-plane magnification map around the source and the mean disk surface density on it.

    ``grid``: a SourcePlaneGrid around the source (e.g. from :func:`mean_lensed_image`); the map's half
    size defaults to 5 x the largest r_d of the draws (at most the grid radius) and its cell to hold
    ~``rays_per_cell`` rays on average. Returns ``mu_map`` (2-D histogram of rays x area ratio,
    METHOD.md), ``x_edges``, ``y_edges`` (arcsec, lens frame; x decreasing to the right), ``disk`` (mean
    projected Sigma_HI of the draws in Msun / arcsec^2 on a 201 x 201 lattice ``disk_x``, ``disk_y``
    spanning the map) and ``centre``.
    """
    cosmo = cosmology or default_cosmology()
    sub = _subset(ds, n_max)
    z = float(ds.attrs["z_source"])
    centre = (float(ds.attrs["source_x_arcsec"]), float(ds.attrs["source_y_arcsec"]))
    rd_max = float(np.max(sub["r_d_kpc"].values)) / float(cosmo.kpc_per_arcsec(z))
    h = float(half_size_arcsec or min(grid.radius_arcsec, 5.0 * rd_max))
    density = grid.n_rays / (math.pi * grid.radius_arcsec ** 2)  # rays per arcsec^2 in the source plane
    cell = max(math.sqrt(rays_per_cell / density), h / 400.0)
    mu_map, xe, ye = grid.source_magnification_map(cell_arcsec=cell, half_size_arcsec=h)
    p = hi_disk_params(sub["log_mhi"].values, sub["r_c"].values, sub["inc_deg"].values, sub["pa_deg"].values,
                       centre[0], centre[1], z, cosmo)
    xc = np.linspace(xe[0], xe[-1], 201)
    yc = np.linspace(ye[0], ye[-1], 201)
    X, Y = np.meshgrid(xc, yc)
    disk = np.zeros_like(X)
    for i in range(sub.sizes[DRAW_DIM]):
        disk += np.asarray(projected_surface_density(X, Y, p["x0"][i], p["y0"][i], p["r_d_arcsec"][i], p["r_c"][i],
                                                     p["mass"][i], p["inc_rad"][i], p["pa_rad"][i]))
    return {"mu_map": mu_map, "x_edges": xe, "y_edges": ye, "disk": disk / sub.sizes[DRAW_DIM], "disk_x": xc,
            "disk_y": yc, "centre": centre}


def mu_versus_pa(source: Source, lens, log_mhi: float, pa_deg=None, inc_deg: float | None = None,
                 r_c: float = math.exp(LN_RC_MEAN), settings: GridSettings | None = None,
                 cosmology: Cosmology | None = None, position: str = "auto") -> dict:
    """mu_HI as a function of PA [deg East of North] at fixed log10 M_HI, inclination and R_c (one grid).

    Shows how sensitive a fixed-orientation source is to its PA (e.g. to the convention it was
    converted from). ``pa_deg`` default 0..180 in 5-deg steps; ``inc_deg`` default the source's (else
    60). Returns ``pa_deg``, ``mu``, ``log_mhi``, ``inc_deg``, ``r_c``.
    """
    cosmo = cosmology or default_cosmology()
    pa = np.arange(0.0, 180.1, 5.0) if pa_deg is None else np.asarray(pa_deg, float)
    if inc_deg is None:
        inc_deg = source.inc_deg if source.inc_deg is not None else 60.0
    inc = float(inc_deg)
    centre = source.source_offsets(lens, cosmo, position)
    p = hi_disk_params(np.full(pa.size, float(log_mhi)), np.full(pa.size, float(r_c)), np.full(pa.size, inc), pa,
                       centre[0], centre[1], source.z, cosmo)
    p = {k: np.asarray(v, float) for k, v in p.items()}
    rd = float(p["r_d_arcsec"][0])
    st = (settings or GridSettings()).for_disk(rd, abs(math.cos(math.radians(inc))))
    g, table = level_grid(lens, source.z, centre, hi_disk_radius_arcsec(rd, st.tail_fraction), st, cosmo, None, None)
    mu = table.magnifications(p)
    return {"pa_deg": pa, "mu": mu, "log_mhi": float(log_mhi), "inc_deg": inc, "r_c": float(r_c),
            "pixel_arcsec": g.pixel_arcsec, "n_rays": g.n_rays}
