"""Workflows: what one command of ``hilens`` does, as one library call (the CLI parses its arguments, calls one of
these and prints). They may use every layer of the package but :mod:`hilens_infer.cli`.

* :mod:`.demo`: :func:`run_demo`, :class:`DemoConfig` (``hilens demo``);
* :mod:`.simulate`: :func:`simulation_config`, :func:`simulate_source`, :func:`campaign_from_specs`,
  :func:`summarize_dir` (``hilens simulate``, ``campaign``, ``summarize``);
* :mod:`.catalog`: :func:`select_to_dir` (``hilens catalog select``);
* :mod:`.emulate`: :func:`fit_emulator_file`, :func:`validate_emulator_file` (``hilens emulate``);
* :mod:`.reconstruct`: :func:`reconstruct_to_file` (``hilens reconstruct``, from emulators or from a source and
  its lens models);
* :mod:`.magnify`: :func:`magnify_at`, :class:`LineSettings` (``hilens magnify``, with the 21-cm line),
  :func:`line_profiles_for_source` (one catalogued source's line behind every model of its cluster);
* :mod:`.systematics`: :func:`run_systematics` (``hilens systematics``: the image-set weights, the comparison, its
  figure and tables);
* :mod:`.calibrate`: :func:`run_calibration` (``hilens calibrate``: SBC, bias and relative-uncertainty studies, their
  tables and figures);
* :mod:`.population`: :func:`fit_population_file`, :func:`forecast_to_dir` (``hilens population fit``,
  ``forecast``);
* :mod:`.survey`: :func:`survey_from_files` (``hilens survey``);
* :mod:`.cache`: :func:`cache_folders`, :func:`clear_cache_folders` (``hilens cache``).

The names are imported on first use (PEP 562 ``__getattr__``): a command imports its own workflow module, not all
twelve (importing them all costs ~1.5 s of every ``hilens`` call: the simulation, calibration and plotting layers).
"""
from __future__ import annotations

import importlib

#: public name -> the workflow module that defines it
_WHERE = {
    "cache_folders": "cache", "clear_cache_folders": "cache", "run_calibration": "calibrate",
    "select_to_dir": "catalog", "DEMO_LENS": "demo", "DEMO_SOURCE": "demo", "DemoConfig": "demo", "run_demo": "demo",
    "fit_emulator_file": "emulate", "validate_emulator_file": "emulate", "magnify_at": "magnify",
    "LineSettings": "magnify", "line_profiles_for_source": "magnify",
    "fit_population_file": "population", "forecast_to_dir": "population", "reconstruct_to_file": "reconstruct",
    "campaign_from_specs": "simulate", "simulate_source": "simulate", "simulation_config": "simulate",
    "summarize_dir": "simulate", "survey_from_files": "survey", "run_systematics": "systematics",
}

__all__ = list(_WHERE)


def __getattr__(name):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
