"""Workflows: what one command of ``hilens`` does, as one library call (the CLI parses its arguments, calls one of
these and prints). They may use every layer of the package but :mod:`hilens_infer.cli`.

* :mod:`.demo`: :func:`run_demo`, :class:`DemoConfig` (``hilens demo``);
* :mod:`.simulate`: :func:`simulation_config`, :func:`simulate_source`, :func:`campaign_from_specs`,
  :func:`summarize_dir` (``hilens simulate``, ``campaign``, ``summarize``);
* :mod:`.catalog`: :func:`select_to_dir` (``hilens catalog select``);
* :mod:`.emulate`: :func:`fit_emulator_file`, :func:`validate_emulator_file` (``hilens emulate``);
* :mod:`.reconstruct`: :func:`reconstruct_to_file` (``hilens reconstruct``, from emulators or from a source and
  its lens models);
* :mod:`.magnify`: :func:`magnify_at` (``hilens magnify``);
* :mod:`.systematics`: :func:`run_systematics` (``hilens systematics``: the image-set weights, the comparison, its
  figure and tables);
* :mod:`.calibrate`: :func:`run_calibration` (``hilens calibrate``: SBC, bias and relative-uncertainty studies, their
  tables and figures);
* :mod:`.population`: :func:`fit_population_file`, :func:`forecast_to_dir` (``hilens population fit``,
  ``forecast``);
* :mod:`.survey`: :func:`survey_from_files` (``hilens survey``);
* :mod:`.cache`: :func:`cache_folders`, :func:`clear_cache_folders` (``hilens cache``).
"""
from __future__ import annotations

from .cache import cache_folders, clear_cache_folders
from .calibrate import run_calibration
from .catalog import select_to_dir
from .demo import DEMO_LENS, DEMO_SOURCE, DemoConfig, run_demo
from .emulate import fit_emulator_file, validate_emulator_file
from .magnify import magnify_at
from .population import fit_population_file, forecast_to_dir
from .reconstruct import reconstruct_to_file
from .simulate import campaign_from_specs, simulate_source, simulation_config, summarize_dir
from .survey import survey_from_files
from .systematics import run_systematics

__all__ = ["DEMO_LENS", "DEMO_SOURCE", "DemoConfig", "run_demo", "simulation_config", "simulate_source",
           "campaign_from_specs", "summarize_dir", "select_to_dir", "fit_emulator_file", "validate_emulator_file",
           "reconstruct_to_file", "magnify_at", "run_systematics", "run_calibration", "fit_population_file",
           "forecast_to_dir", "survey_from_files", "cache_folders", "clear_cache_folders"]
