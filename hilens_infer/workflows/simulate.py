"""The simulation commands as one call each: :func:`simulate_source` (``hilens simulate``), :func:`campaign_from_specs`
(``hilens campaign``), :func:`summarize_dir` (``hilens summarize``); :func:`simulation_config` builds the
:class:`~hilens_infer.simulate.SimulationConfig` of their options.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from ..simulate import CampaignReport, run_campaign
from ..errors import InputError
from ..lens.registry import expand_lens_specs
from ..lens.tabulated import LensTabulation
from ..plots import (plot_flux_cdf, plot_mean_image_field, plot_mu_mhi, plot_mu_vs_pa, plot_source_plane_map,
                     save_figure)
from ..raytrace import GridSettings
from ..simulate import (SimulateResult, SimulationConfig, chunk_plan, find_chunks, flux_distribution,
                        load_lens_cached, mean_lensed_image, mu_mhi_bands, mu_versus_pa, open_ensemble,
                        simulate_to_dir, source_plane_products, summarize_simset, write_mean_image)
from ..sources import load_source, source_from_json

__all__ = ["simulation_config", "simulate_source", "campaign_from_specs", "summarize_dir"]


def simulation_config(n: int = 1000, prior: str = "uniform:8,11", chunk: int = 250, seed: int = 0,
                      realisations: int | None = None, position: str = "auto", *, pixel: float | None = None,
                      supersample: int | None = None, search_half_size: float | None = None, direct: bool = False,
                      table_pixel: float | None = None) -> SimulationConfig:
    """The configuration of ``hilens simulate`` / ``hilens campaign`` from their options.

    ``pixel`` [arcsec] sets the image-plane pixel (and the image-search cell to max(1, pixel)); ``supersample``
    sub-rays per pixel per axis; ``search_half_size`` [arcsec] the half-size of the image search box; ``direct``:
    trace slow lens models ray by ray instead of through their deflection table, whose node spacing is
    ``table_pixel`` [arcsec]. Options left at None keep the defaults of :class:`GridSettings` and
    :class:`LensTabulation`.
    """
    tab = {"mode": "direct"} if direct else {}
    if table_pixel is not None:
        tab["pixel_arcsec"] = table_pixel
    kw = {}
    if pixel is not None:
        kw["pixel_arcsec"] = pixel
        kw["coarse_pixel_arcsec"] = max(1.0, pixel)
    if supersample is not None:
        kw["supersample"] = supersample
    if search_half_size is not None:
        kw["search_half_size_arcsec"] = search_half_size
    return SimulationConfig(n=n, prior=prior, chunk=chunk, seed=seed, realisations=realisations,
                            settings=GridSettings(**kw), position=position, tabulation=LensTabulation(**tab))


def simulate_source(source, lens_specs: Sequence[str], config: SimulationConfig, out_dir, *,
                    z_lens: float | None = None, resume: bool = False, stellar_mass: tuple | None = None,
                    mu_image: tuple | None = None, progress: bool = False) -> tuple[SimulateResult, dict]:
    """One (source, lens model) ensemble into ``out_dir`` (:func:`hilens_infer.simulate.simulate_to_dir`).

    ``lens_specs``: lens specs that expand (``@CLUSTER``) to exactly one model; ``stellar_mass`` = (log10 M*_im
    [Msun], error [dex]) and ``mu_image`` = (mu, error) of the source's image override the source file (a
    missing one keeps the file's value; ``mu_image`` alone needs a stellar mass in the file); ``progress``: a
    progress bar (one step per chunk) on stderr. Returns the result and the summary row of the ensemble
    (:func:`hilens_infer.simulate.summarize_simset`).
    """
    specs = expand_lens_specs(lens_specs)
    if len(specs) != 1:
        raise InputError(f"hilens simulate takes one --lens model, got {len(specs)} ({', '.join(specs)}); "
                         f"use hilens campaign for several")
    src = load_source(source)
    if stellar_mass is not None or mu_image is not None:
        if stellar_mass is None and src.log_mstar_image is None:
            raise InputError("--mu-image needs --log-mstar (the source file has no stellar mass)")
        m, me = stellar_mass if stellar_mass is not None else (src.log_mstar_image, src.log_mstar_image_err or 0.0)
        mu, mue = mu_image if mu_image is not None else (src.mu_image or 1.0, src.mu_image_err or 0.0)
        src = src.with_stellar_mass(m, me, mu, mue)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(chunk_plan(config.n, config.chunk, [0] * (config.realisations or 0) or None)),
                   unit="chunk", desc=src.name)
    try:
        res = simulate_to_dir(src, specs[0], config, out_dir, z_lens=z_lens, resume=resume,
                              progress=(lambda k: bar.update(1)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    return res, summarize_simset(open_ensemble(res.paths))


def _expand_sources(items) -> list:
    out = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            out.extend(sorted(p.glob("*.toml")))
        else:
            out.append(it)
    return out


def campaign_from_specs(sources: Sequence, lens_specs: Sequence[str], config: SimulationConfig, out_dir,
                        **kw) -> CampaignReport:
    """:func:`hilens_infer.simulate.run_campaign` over ``sources`` (names, TOML files, or folders of TOML files)
    and ``lens_specs`` (``@CLUSTER`` expanded); ``kw`` as for ``run_campaign``."""
    return run_campaign(_expand_sources(sources), expand_lens_specs(lens_specs), config, out_dir, **kw)


def summarize_dir(chunk_dir, out_dir=None, *, images: bool = True, n_image: int = 48) -> tuple[list, Path]:
    """Table and figures of every ensemble (source, lens model) of the chunk files in ``chunk_dir``.

    Into ``out_dir`` (default ``chunk_dir/summary``): ``summary.csv``, ``summary.json`` (one row each,
    :func:`hilens_infer.simulate.summarize_simset`), per ensemble the mu_HI(M_HI) bands and p(S_HI) figures, and with
    ``images`` the mean lensed image of ``n_image`` draws (FITS and PNG), the source-plane map and mu_HI(PA) (these
    ray trace). Returns (rows, the output folder).
    """
    groups = find_chunks(chunk_dir)
    if not groups:
        raise InputError(f"no chunk files (<source>__<lens>__cNNNN.nc) in {chunk_dir}")
    out = Path(out_dir) if out_dir else Path(chunk_dir) / "summary"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for (src_name, tag), paths in groups.items():
        ds = open_ensemble(paths)
        row = summarize_simset(ds)
        row["files"] = len(paths)
        rows.append(row)
        stem = f"{src_name}__{tag}"
        title = f"{src_name} x {ds.attrs['lens_model']}"
        save_figure(plot_mu_mhi(mu_mhi_bands(ds), title=title), out / f"{stem}_mu_mhi.png", dpi=120)
        save_figure(plot_flux_cdf(flux_distribution(ds), title=title), out / f"{stem}_flux_cdf.png", dpi=120)
        if images:
            _image_products(ds, out, stem, title, n_image)
    keys = [k for k in rows[0] if k != "mhi_relation"]
    with open(out / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    return rows, out


def _image_products(ds, out: Path, stem: str, title: str, n_image: int) -> None:
    spec = str(ds.attrs["lens_spec"])
    real = int(ds.attrs.get("realisation", -1))
    z_lens = None if spec.split("#")[0].endswith(".par") else float(ds.attrs["z_lens"])
    lens = load_lens_cached(spec, z_lens, real if real >= 0 else None)
    settings = GridSettings(**{k: (tuple(v) if isinstance(v, list) else v)
                               for k, v in json.loads(ds.attrs["grid_settings"]).items()})
    mean = mean_lensed_image(ds, lens, n_max=n_image, settings=settings)
    write_mean_image(out / f"{stem}_mean_image.fits", mean["image"], mean["wcs"], ds, mean["draws"].sizes["draw"])
    z = float(ds.attrs["z_source"])
    save_figure(plot_mean_image_field(mean, lens, z, title=f"{title}: mean lensed HI"), out / f"{stem}_mean_image.png",
                dpi=120)
    prod = source_plane_products(ds, mean["grid"], n_max=n_image)
    save_figure(plot_source_plane_map(prod, title=f"{title}: source plane"), out / f"{stem}_source_map.png", dpi=120)
    src = source_from_json(ds.attrs["source_json"])
    if src.pa_deg is not None:
        log_m = float(np.median(ds["log_mhi"].values))
        res = mu_versus_pa(src, lens, log_m, settings=settings)
        marks = {"adopted PA (East of North)": src.pa_deg}
        pub = src.extra.get("orientation", {}).get("pa_published_deg")
        if pub is not None:
            marks["published value read as East of North"] = float(pub)
        save_figure(plot_mu_vs_pa(res, marks, title=f"{title}: mu_HI(PA) at log M_HI = {log_m:.2f}"),
                    out / f"{stem}_mu_pa.png", dpi=120)
