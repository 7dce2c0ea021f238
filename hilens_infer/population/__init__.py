"""Population inference: the HI-stellar mass relation (normalisation alpha, slope beta, scatter sigma, optional
redshift term gamma) from a sample of lensed sources with detections, forced low-S/N measurements and upper
limits, each behind its own lens model(s).

Submodules, lower layers first: :mod:`.likelihood` (per-source marginal likelihood tables L_j(log M_HI) over the
magnification and lens models), :mod:`.model` (hyperpriors and the
non-centred NumPyro model), :mod:`.table` (the CSV table, :class:`PopulationSample`), :mod:`.fit`
(:func:`fit_population`, :func:`summarize`), :mod:`.simulate` (mock samples; ``hilens population
simulate``). This ``__init__`` only re-exports the public names.
"""
from __future__ import annotations

from .fit import fit_population, population_json, summarize, tables_for
from .likelihood import LikelihoodTables, draw_log_mu, likelihood_tables, replicate_fluxes
from .model import Hyperpriors, PopulationData, hyperpriors_from_relation, parse_hyperpriors, population_model
from .forecast import forecast
from .simulate import draw_relation, gaussian_emulator, mock_sample, noise_for_hours, simulate_population
from .table import PopulationSample, read_population_table, write_population_table

__all__ = [
    "Hyperpriors", "PopulationData", "PopulationSample", "LikelihoodTables", "draw_log_mu", "forecast",
    "simulate_population",
    "draw_relation", "fit_population", "gaussian_emulator", "likelihood_tables", "mock_sample", "noise_for_hours",
    "parse_hyperpriors", "population_json", "population_model", "read_population_table",
    "summarize", "tables_for", "write_population_table", "hyperpriors_from_relation", "replicate_fluxes",
]
