"""Whole ensembles: :func:`simulate` (all chunks in memory) and :func:`simulate_to_dir` (chunk files,
resumable; :class:`SimulateResult`). The top layer.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import xarray as xr

from ..errors import InputError
from ..outputs import check_output_dir
from ..simset import DRAW_DIM
from ..sources import load_source
from .chunk import config_hash, prepare_chunks, simulate_chunk
from .config import SimulationConfig, chunk_plan
from .files import chunk_is_valid, chunk_path, write_chunk
from .lenses import load_lens_cached, resolve_realisations


def simulate(source, lens_spec, config: SimulationConfig | None = None, z_lens: float | None = None,
             lens=None, timings: dict | None = None) -> xr.Dataset:
    """A whole ensemble in memory (all chunks concatenated): ``source`` (Source or SOURCE spec) behind ``lens_spec``.

    ``lens`` may be given directly (a LensModel; then realisations are not available). Same numbers
    as :func:`simulate_to_dir` writes. ``timings``: a dict the grid and evaluation seconds and compile counts are
    added to (:func:`~hilens_infer.simulate.magnify_draws`).
    """
    cfg = config or SimulationConfig()
    src = load_source(source)
    if lens is not None:
        if cfg.realisations:
            raise InputError("realisations need a lens spec (a Lenstool .par path), not a LensModel object")
        reals = None
        spec_str = str(lens_spec or getattr(lens, "name", "lens"))
    else:
        reals = resolve_realisations(lens_spec, z_lens, cfg)
        spec_str = str(lens_spec)
    plan = chunk_plan(cfg.n, cfg.chunk, reals)
    chash = config_hash(src, spec_str, z_lens, cfg, reals)
    parts = []
    prepared = set()
    for spec in plan:
        lm = lens if lens is not None else load_lens_cached(lens_spec, z_lens, spec.realisation)
        ck = (id(lm),) if lens is not None else (spec_str, z_lens, spec.realisation)
        if spec.realisation not in prepared:  # every grid of this lens model's chunks, traced in threads
            prepared.add(spec.realisation)
            prepare_chunks(src, lm, cfg, [s for s in plan if s.realisation == spec.realisation], cache_key=ck,
                           timings=timings)
        parts.append(simulate_chunk(src, lm, cfg, spec, lens_spec=spec_str, n_chunks=len(plan), chash=chash,
                                    cache_key=ck, timings=timings))
    return _concat(parts)


def _concat(parts: list) -> xr.Dataset:
    if len(parts) == 1:
        return parts[0]
    out = xr.concat(parts, dim=DRAW_DIM, combine_attrs="override", data_vars="all")
    out.attrs = dict(parts[0].attrs)
    out.attrs.pop("chunk", None)
    out.attrs["n_chunks"] = len(parts)
    return out


@dataclass
class SimulateResult:
    """What :func:`simulate_to_dir` did: chunk ``paths`` (all, in order), ``computed`` / ``skipped`` chunk
    indices, and ``timings`` (wall seconds: ``grid_s`` building grids, ``mu_s`` evaluating draws, ``load_s``
    loading lens models, ``total_s``; CPU seconds ``grid_cpu_s``, ``mu_cpu_s``; counts ``n_grids``, ``n_draws``)."""

    source: str
    lens_spec: str
    paths: list
    computed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def simulate_to_dir(source, lens_spec: str, config: SimulationConfig, out_dir, *, z_lens: float | None = None,
                    resume: bool = False, slots: Sequence[int] | None = None, progress=None) -> SimulateResult:
    """Simulate ``source`` behind ``lens_spec`` and write one chunk file per chunk into ``out_dir``.

    ``resume``: skip chunks whose file exists and is valid (:func:`chunk_is_valid`); without it an
    existing chunk file is an error. ``slots``: only the chunks of these realisation slots (a
    campaign splits realisations into tasks). ``progress``: callable(k) after each chunk.
    """
    t_all = time.perf_counter()
    check_output_dir(out_dir, "out_dir")           # before any work: a bad destination must not cost a run
    src = load_source(source)
    spec_str = str(lens_spec).strip()
    timings: dict = {}
    t0 = time.perf_counter()
    reals = resolve_realisations(spec_str, z_lens, config)
    plan = chunk_plan(config.n, config.chunk, reals)
    chash = config_hash(src, spec_str, z_lens, config, reals)
    res = SimulateResult(src.name, spec_str, [chunk_path(out_dir, src.name, spec_str, s.index) for s in plan])
    todo = []
    for s, p in zip(plan, res.paths):
        if slots is not None and s.slot not in slots:
            continue
        if p.exists():
            if not resume:
                raise InputError(f"{p} exists: pass --resume to continue an interrupted run, or use another --out")
            if chunk_is_valid(p, chash, s):
                res.skipped.append(s.index)
                continue
        todo.append(s)
    prepared = set()
    for s in todo:
        lm = load_lens_cached(spec_str, z_lens, s.realisation)
        timings["load_s"] = timings.get("load_s", 0.0) + (time.perf_counter() - t0)
        if s.realisation not in prepared:  # the grids of the chunks still to do, traced in threads
            prepared.add(s.realisation)
            prepare_chunks(src, lm, config, [c for c in todo if c.realisation == s.realisation],
                           cache_key=(spec_str, z_lens, s.realisation), timings=timings)
        ds = simulate_chunk(src, lm, config, s, lens_spec=spec_str, n_chunks=len(plan), chash=chash,
                            cache_key=(spec_str, z_lens, s.realisation), timings=timings)
        write_chunk(ds, res.paths[s.index])
        res.computed.append(s.index)
        if progress is not None:
            progress(s.index)
        t0 = time.perf_counter()
    timings["total_s"] = time.perf_counter() - t_all
    res.timings = timings
    return res
