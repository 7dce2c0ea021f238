"""One chunk of an ensemble, in memory: :func:`simulate_chunk` (draws, magnifications, provenance
attributes) and :func:`config_hash` (what fixes a chunk's numbers).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import xarray as xr

from .._version import __version__
from ..simset import DRAW_DIM
from ..sources import Source
from .config import ChunkSpec, SimulationConfig
from .draws import KEY_DERIVATION, chunk_rng, draw_parameters
from .grids import magnify_draws, prepare_for_draws, source_q_min
from .lenses import lens_label
from .support import mass_support


def _json(v) -> str:
    return json.dumps(v, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def config_hash(source: Source, lens_spec: str, z_lens, config: SimulationConfig, realisations) -> str:
    """SHA-256 (16 hex digits) of everything that fixes the numbers of an ensemble's chunks."""
    d = {"source": source.to_dict(), "lens": str(lens_spec).strip(), "z_lens": z_lens,
         "prior": config.mass_prior(source).attr(), "n": int(config.n), "chunk": int(config.chunk),
         "seed": int(config.seed), "realisations": list(realisations) if realisations else None,
         "settings": config.settings.describe(),
         "nuisance": dataclasses.asdict(config.nuisance), "position": config.position,
         "cosmology": config.cosmo.describe(), "tabulation": config.tabulation.describe()}
    return hashlib.sha256(_json(d).encode()).hexdigest()[:16]


def _table_record(rec, config: SimulationConfig) -> dict:
    """What the chunk records of the lens table it was traced through (lens/tabulated.py): the settings, and
    the table's box, pixel, interpolation, nodes and cache keys -- not the timing or cache hit (run-dependent)."""
    out = {"settings": config.tabulation.describe()}
    if rec is not None:
        out["table"] = {k: v for k, v in rec.items() if k not in ("seconds", "hit", "n_evaluated")}
    return out


def _chunk_draws(source: Source, lens, config: SimulationConfig, spec: ChunkSpec):
    """(source-plane centre [arcsec], requested prior, mass support, draws) of one chunk (NumPy, a few ms)."""
    requested = config.mass_prior(source)
    centre = source.source_offsets(lens, config.cosmo, config.position)
    support = mass_support(lens, source.z, centre, requested, config.settings, config.nuisance, config.cosmo,
                           what=f"source {source.name}")
    draws = draw_parameters(chunk_rng(config.seed, spec.index), spec.size, support.prior, source, config.nuisance)
    return centre, requested, support, draws


def prepare_chunks(source: Source, lens, config: SimulationConfig, specs, *, cache_key=None,
                   timings: dict | None = None) -> int:
    """Build, in threads, every level grid the chunks ``specs`` (all of one lens model ``lens``) will use, before
    they run one by one (each chunk alone would trace only its own new levels, one or two at a time); returns the
    number of grids. The chunks' draws are made here as :func:`simulate_chunk` makes them (a few ms), so exactly
    the grids they need are built, whatever the ensemble's size. ``cache_key``: the one the chunks will get."""
    specs = list(specs)
    if len(specs) == 0:
        return 0
    parts = [_chunk_draws(source, lens, config, s) for s in specs]
    centre, _, support, _ = parts[0]
    draws = {k: np.concatenate([d[3][k] for d in parts]) for k in ("log_mhi", "r_c", "inc_deg", "pa_deg")}
    return prepare_for_draws(lens, source.z, centre, draws, config.settings, config.cosmo, config.nuisance,
                             cache_key=cache_key, log_mhi_range=support.prior.support(), q_min=source_q_min(source),
                             tabulation=config.tabulation, timings=timings)


def simulate_chunk(source: Source, lens, config: SimulationConfig, spec: ChunkSpec, *, lens_spec: str | None = None,
                   n_chunks: int | None = None, chash: str = "", cache_key=None,
                   timings: dict | None = None) -> xr.Dataset:
    """The SimulationSet of one chunk (``spec`` from :func:`chunk_plan`) for ``source`` behind ``lens``.

    ``lens`` is the LensModel of this chunk's realisation. Draws come from
    ``chunk_rng(config.seed, spec.index)``; the Dataset has one row per draw (coordinate
    ``draw`` = global draw index) and the attributes listed in :mod:`hilens_infer.simset` plus the
    provenance (source record, lens spec, priors, M*-M_HI relation, grids, seed, chunk). The prior is cut to
    the mass range the lens model's field supports (:func:`~hilens_infer.simulate.support.mass_support`):
    ``prior`` is the one drawn from, ``prior_requested`` the configured one, ``log_mhi_supported_max`` the
    largest mass drawn (the prior's upper end when nothing was cut).
    """
    cosmo = config.cosmo
    centre, requested, support, draws = _chunk_draws(source, lens, config, spec)
    prior = support.prior
    res = magnify_draws(lens, source.z, centre, draws, config.settings, cosmo, config.nuisance,
                        cache_key=cache_key, timings=timings, log_mhi_range=prior.support(),
                        q_min=source_q_min(source), tabulation=config.tabulation)
    flux = cosmo.hi_flux_jyhz(draws["log_mhi"], res["mu"], source.z)
    idx = np.arange(spec.start, spec.start + spec.size)
    data = {
        "log_mhi": (DRAW_DIM, draws["log_mhi"], {"units": "log10 Msun", "long_name": "intrinsic HI mass"}),
        "r_c": (DRAW_DIM, draws["r_c"], {"units": "1", "long_name": "central H2/HI ratio R_c"}),
        "inc_deg": (DRAW_DIM, draws["inc_deg"], {"units": "deg", "long_name": "inclination (0 = face on)"}),
        "pa_deg": (DRAW_DIM, draws["pa_deg"], {"units": "deg", "long_name": "position angle East of North"}),
        "r_d_kpc": (DRAW_DIM, res["r_d_kpc"], {"units": "kpc", "long_name": "HI scale length"}),
        "mu": (DRAW_DIM, res["mu"], {"units": "1", "long_name": "HI magnification mu_HI"}),
        "flux_jyhz": (DRAW_DIM, np.asarray(flux, float), {"units": "Jy Hz", "long_name": "lensed HI flux S_HI"}),
    }
    if spec.realisation is not None:
        data["realisation"] = (DRAW_DIM, np.full(spec.size, int(spec.realisation), dtype=np.int64),
                               {"long_name": "lens-model MCMC realisation (0-based row of bayes.dat)"})
    if "log_mstar" in draws:
        data["log_mstar"] = (DRAW_DIM, draws["log_mstar"], {"units": "log10 Msun",
                                                            "long_name": "intrinsic stellar mass drawn"})
    ra, dec = lens.frame.to_radec(centre[0], centre[1])
    spec_str = str(lens_spec) if lens_spec is not None else str(getattr(lens, "name", "lens"))
    attrs = {
        "source": source.name, "z_source": float(source.z), "lens_model": lens_label(spec_str),
        "prior": prior.attr(), "prior_requested": requested.attr(),
        "log_mhi_supported_max": float(support.log_mhi_max) if support.truncated else float(prior.support()[1]),
        "mass_support_json": support.to_json(), "seed": int(config.seed), "hilens_version": __version__,
        "lens_spec": spec_str, "lens_name": str(getattr(lens, "name", "")), "z_lens": float(lens.z_lens),
        "realisation": -1 if spec.realisation is None else int(spec.realisation), "realisation_slot": int(spec.slot),
        "chunk": int(spec.index), "n_chunks": int(n_chunks or 0), "chunk_size": int(config.chunk),
        "draw_start": int(spec.start), "n_draws_total": int(config.n), "config_hash": chash,
        "key_derivation": KEY_DERIVATION,
        "source_json": source.to_json(), "source_x_arcsec": float(centre[0]), "source_y_arcsec": float(centre[1]),
        "source_ra_deg": float(ra), "source_dec_deg": float(dec), "position_mode": config.position,
        "prior_json": _json(prior.describe()), "nuisance_json": _json(config.nuisance.describe(source)),
        "mhi_relation": _json(prior.relation.describe()),
        "grid_settings": _json(config.settings.describe()),
        "grids_json": _json(res["grids"]), "cosmology": _json(cosmo.describe()),
        "lens_tabulation": "direct" if res["tabulation"] is None else "tabulated",
        "lens_tabulation_json": _json(_table_record(res["tabulation"], config)),
        "flux_relation": "S_HI [Jy Hz] = mu M_HI / (49.7 D_L^2) (METHOD.md)",
    }
    return xr.Dataset(data, coords={DRAW_DIM: idx}, attrs=attrs)
