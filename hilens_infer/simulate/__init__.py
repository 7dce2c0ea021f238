"""Per-source simulation ensembles: priors, seeded batched draws, SimulationSet chunks on disk, summaries.

METHOD.md "Per-source simulation ensembles": for one source behind one lens model, draw the HI-disk
nuisance parameters (PA uniform, i with density sin i, ln R_c ~ Normal(-0.1, 0.3), log10 M_HI from a
uniform, Normal or M*-based prior; fixed orientations drawn around their values: :mod:`.priors`) and
ray trace every draw.

Randomness (docs/architecture.md): chunk k of a (source, lens model) ensemble draws from NumPy's PCG64
seeded by ``SeedSequence(seed, spawn_key=(k,))`` (:func:`.draws.chunk_rng`), so a chunk's numbers do not
depend on which other chunks ran, in which process, or in which order; with the same seed every
(source, lens model) pair sees the same nuisance draws (common random numbers).

Submodules, lowest layer first:

* :mod:`.priors`: ``NuisancePriors``, ``MassPrior``, ``LN_RC_MEAN``, ``LN_RC_SD``, ``LOG_MHI_LIMITS``;
* :mod:`.config`: ``SimulationConfig``, ``ChunkSpec``, ``chunk_plan``, ``realisation_indices``;
* :mod:`.lenses`: ``lens_label``, ``realisation_label``, ``lens_tag``, ``load_lens_cached`` (per-process cache), ``resolve_realisations``;
* :mod:`.draws`: ``draw_parameters``, ``chunk_rng``;
* :mod:`.gridstore`: the disk store of traced level grids (read by a later process instead of tracing again);
* :mod:`.grids`: one grid per pixel level, the grid cache, ``magnify_draws``, ``source_q_min``;
* :mod:`.magnifier`: ``Magnifier``, the user-facing fast path (own parameter values, grids cached in the object);
* :mod:`.chunk`: one chunk in memory (``simulate_chunk``), ``config_hash``;
* :mod:`.files`: chunk files on disk (``chunk_path``, atomic ``write_chunk``, ``chunk_is_valid``,
  ``find_chunks``, ``open_ensemble``);
* :mod:`.driver`: ``simulate`` (in memory), ``simulate_to_dir`` (files, resumable), ``SimulateResult``;
* :mod:`.campaign`: many sources x many lens models as independent Dask tasks (``plan_campaign``,
  ``run_campaign``, ``run_tasks``, ``CampaignTask``, ...);
* :mod:`.forward`: ``ForwardModel`` (fresh ray-traced mocks of the calibration studies), ``fresh_key``,
  ``FRESH_KEY_TAG``;
* :mod:`.summary`: ``mu_mhi_bands``, ``flux_distribution``, ``correlation_mu_mhi``, ``summarize_simset``,
  ``mean_lensed_image``, ``write_mean_image``, ``source_plane_products``, ``mu_versus_pa``.

This package's ``__init__`` only re-exports; submodules never import from it.
"""
from __future__ import annotations

from .campaign import (WORKER_ENV, WORKER_MALLOC_ENV, CampaignReport, CampaignTask, TaskResult, local_cluster,
                       plan_campaign, run_campaign, run_task, run_tasks, task_is_done)
from .chunk import config_hash, simulate_chunk
from .config import ChunkSpec, SimulationConfig, chunk_plan, realisation_indices
from .draws import chunk_rng, draw_parameters
from .driver import SimulateResult, simulate, simulate_to_dir
from .forward import FRESH_KEY_TAG, ForwardModel, fresh_key
from .files import chunk_is_valid, chunk_path, find_chunks, open_ensemble, write_chunk
from .grids import magnify_draws, source_q_min
from .lenses import lens_label, lens_tag, load_lens_cached, realisation_label, resolve_realisations
from .magnifier import Magnifier
from .priors import LN_RC_MEAN, LN_RC_SD, LOG_MHI_LIMITS, MassPrior, NuisancePriors
from .summary import (correlation_mu_mhi, flux_distribution, mean_lensed_image, mu_mhi_bands, mu_versus_pa,
                      source_plane_products, summarize_simset, write_mean_image)

__all__ = [
    "LN_RC_MEAN", "LN_RC_SD", "LOG_MHI_LIMITS", "MassPrior", "NuisancePriors", "SimulationConfig", "ChunkSpec",
    "chunk_plan", "realisation_indices", "resolve_realisations", "draw_parameters", "chunk_rng",
    "magnify_draws",
    "source_q_min", "Magnifier",
    "simulate_chunk", "simulate",
    "simulate_to_dir", "SimulateResult", "lens_label", "realisation_label", "lens_tag", "chunk_path", "config_hash", "write_chunk",
    "chunk_is_valid", "find_chunks", "open_ensemble", "load_lens_cached",
    "mu_mhi_bands", "flux_distribution", "correlation_mu_mhi", "summarize_simset", "mean_lensed_image",
    "write_mean_image", "source_plane_products", "mu_versus_pa",
    "CampaignTask", "TaskResult", "CampaignReport", "plan_campaign", "run_task", "task_is_done", "run_campaign",
    "run_tasks", "local_cluster", "WORKER_ENV", "WORKER_MALLOC_ENV", "ForwardModel", "fresh_key", "FRESH_KEY_TAG",
]
