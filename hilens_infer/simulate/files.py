"""Chunks on disk: file names, atomic writes, validity checks (resume), finding and opening chunk files.

A SimulationSet (:mod:`hilens_infer.simset`) is one netCDF file per (source, lens model, chunk),
``<source>__<lens tag>__c<k>.nc``, written atomically (temporary name, then ``os.replace``): an
interrupted run resumes without losing or duplicating draws.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from ..errors import FileFormatError, InputError
from ..outputs import atomic_target
from ..simset import CHECKSUM_ATTR, DRAW_DIM, data_checksum, find_chunk_files, open_simsets, validate_simset
from .config import ChunkSpec
from .lenses import lens_tag


def chunk_path(out_dir, source_name: str, lens_spec: str, k: int) -> Path:
    """``out_dir/<source>__<lens tag>__c<k:04d>.nc``."""
    return Path(out_dir) / f"{source_name}__{lens_tag(lens_spec)}__c{int(k):04d}.nc"


def write_chunk(ds: xr.Dataset, path) -> Path:
    """Write ``ds`` to ``path`` atomically (a temporary name in the same folder, then ``os.replace``), with its
    checksum (:func:`hilens_infer.simset.data_checksum`) so that any later change to the file is detected."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    ds = ds.copy()
    ds.attrs[CHECKSUM_ATTR] = data_checksum(ds)
    with atomic_target(p) as tmp:
        ds.to_netcdf(tmp, engine="netcdf4")
    return p


def chunk_is_valid(path, chash: str | None = None, spec: ChunkSpec | None = None) -> bool:
    """True if ``path`` is a readable, valid SimulationSet chunk matching ``chash`` and ``spec``.

    A chunk written by another configuration (different ``config_hash``) raises :class:`InputError`
    (never overwritten silently); an unreadable or malformed file is False (it will be redone).
    """
    p = Path(path)
    if not p.is_file():
        return False
    try:
        ds = xr.load_dataset(p, engine="netcdf4")
        validate_simset(ds, path=p)
    except Exception:  # noqa: BLE001 - any unreadable file is redone
        return False
    if chash is not None and str(ds.attrs.get("config_hash", "")) != chash:
        raise InputError(f"{p} was written by a different configuration (config_hash "
                         f"{ds.attrs.get('config_hash')!r}, expected {chash!r}); use another output folder")
    if spec is not None:
        if int(ds.attrs.get("chunk", -1)) != spec.index or ds.sizes[DRAW_DIM] != spec.size:
            return False
        if int(ds[DRAW_DIM].values[0]) != spec.start:
            return False
    return True


def find_chunks(directory) -> dict:
    """Chunk files under ``directory`` grouped by (source, lens tag): ``{(source, tag): [paths sorted by chunk]}``."""
    return find_chunk_files(directory)


def open_ensemble(paths) -> xr.Dataset:
    """Chunk files of one (source, lens model) as one Dataset (:func:`simset.open_simsets`, extra variables kept)."""
    paths = list(paths)
    base = open_simsets(paths)
    dsets = [xr.load_dataset(p, engine="netcdf4") for p in paths]
    extra = [v for v in dsets[0].data_vars if v not in base.data_vars and all(v in d.data_vars for d in dsets)]
    if extra:
        ex = xr.concat([d[extra] for d in dsets], dim=DRAW_DIM, combine_attrs="override")
        base = base.assign({v: (DRAW_DIM, ex[v].values, ex[v].attrs) for v in extra})
    draws = np.concatenate([d[DRAW_DIM].values for d in dsets])
    if np.unique(draws).size != draws.size:
        raise FileFormatError(paths[0], "chunks overlap: some draw indices appear twice")
    return base.assign_coords({DRAW_DIM: draws})
