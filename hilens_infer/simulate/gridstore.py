"""Disk store of traced level grids (their ray tables): a later process reads a grid instead of tracing it again.

A simulation's level grids (:mod:`.grids`) depend only on the lens model's numbers, the source redshift and
position, the grid's radius and settings (search box included) and the cosmology -- never on the draws. Tracing
the 3-6 grids of one source takes 1-3 s on two cores; reading them back takes ~0.1 s. Every CLI call, notebook
restart and Dask worker that simulates the same (source, lens model) again therefore reads them from here.

Key
---
SHA-256 (hex) of the canonical JSON (sorted keys, floats by ``repr``: exact) of :data:`STORE_FORMAT`,
:data:`BUILDER_VERSION` (bump it when the grid builder or the ray table change which rays or weights they make),
the lens model's :func:`~hilens_infer.lens.cache.model_hash` (its numbers: arrays' SHA-256 for maps, every profile
parameter for parametric and Lenstool models, the table and the model for tabulated lenses), ``z_source``, the
source-plane centre and radius (arcsec), ``GridSettings.describe()`` (pixel, search box, refinement, tail), the
cosmology's :func:`~hilens_infer.lens.cache.cosmology_fingerprint`, and the JAX version and backend (float
rounding of the tracer). A lens without a fingerprint is not stored (traced in every process, as before).

Files and trust
---------------
``<dir>/<key>.npz``, uncompressed: the sorted float32 ray offsets ``x``, ``y`` (arcsec from the centre), the
weight of each ray as an index ``w_index`` (uint8) into ``w_values`` (float32: a table has 2-3 distinct weights,
plain and refined pixels), ``shell_counts`` (rays per distance shell: the sorted shell keys, run-length coded) and
a JSON ``meta`` (the key's description, the grid summary, the shell width). 9 bytes per ray: ~45 MB for the six
grids of a 1000-draw Great-Arc-like ensemble. Written atomically (a temporary file in the folder, then
``os.replace``). A file whose key, format, sizes, indices or finiteness do not match is traced again and
overwritten, never trusted. The folder is capped (:data:`DEFAULT_CAP_MB`, ``HILENS_GRID_CACHE_MB``): after each
write the least recently used files (modification time; a read touches it) are removed down to the cap.

Folder: ``$HILENS_GRID_CACHE_DIR``, else ``$HILENS_CACHE/grids``, else ``~/.cache/hilens/grids``;
``HILENS_GRID_CACHE=0`` (or off/false/no) turns the store off. A folder that cannot be written warns once and the
grids are traced as before.
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path

import jax
import numpy as np

from ..errors import InputError
from ..settings import grid_cache_dir, grid_cache_mb, grid_cache_on
from ..lens.cache import cosmology_fingerprint, model_hash_memo, write_npz_atomic
from ..raytrace import RayTable

#: layout of the .npz files
STORE_FORMAT = 1
#: version of the rays and weights the grid builder makes (bump when they change: old files are no longer found)
BUILDER_VERSION = 1
#: default size cap of the folder (MB)
DEFAULT_CAP_MB = 2048
_WARNED = {"unwritable": False}
#: model_hash per lens object (hashing a 1500^2 map's arrays takes ~50 ms): weak keys, so lenses are not kept alive


def grid_store_dir() -> Path | None:
    """The store's folder, or None when ``HILENS_GRID_CACHE`` turns it off (module docstring)."""
    return grid_cache_dir() if grid_cache_on() else None


def _cap_bytes() -> int:
    return int(grid_cache_mb(DEFAULT_CAP_MB) * 1e6)


def store_key(lens, z_source: float, centre_arcsec, radius_arcsec: float, settings, cosmology) -> tuple | None:
    """(key, description) of a level grid (module docstring), or None when the store is off or the lens has no
    fingerprint. ``settings``: the grid's GridSettings with its search box already sized."""
    if grid_store_dir() is None:
        return None
    _cap_bytes()          # a bad HILENS_GRID_CACHE_MB fails here, before the grid is traced (not when it is stored)
    lh = model_hash_memo(lens)
    if lh is None:
        return None
    desc = {"format": STORE_FORMAT, "builder": BUILDER_VERSION, "lens_sha256": lh, "z_source": float(z_source),
            "centre_arcsec": [float(centre_arcsec[0]), float(centre_arcsec[1])],
            "radius_arcsec": float(radius_arcsec), "settings": settings.describe(),
            "cosmology": cosmology_fingerprint(cosmology), "jax": jax.__version__, "backend": jax.default_backend()}
    text = json.dumps(desc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest(), desc


def load(key: str, desc: dict):
    """(summary dict, RayTable) stored under ``key``, or None when absent or not trustworthy (then it is traced
    again and overwritten). The summary holds ``pixel_arcsec``, ``radius_arcsec``, ``n_pixels``, ``n_rays`` and
    ``search_half_size_arcsec`` (the box the builder ended with)."""
    d = grid_store_dir()
    if d is None:
        return None
    path = d / f"{key}.npz"
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            x, y, wi, wv, counts = (f[k] for k in ("x", "y", "w_index", "w_values", "shell_counts"))
        ok = (meta.get("key") == key and meta.get("description") == json.loads(json.dumps(desc))
              and x.dtype == np.float32 and y.dtype == np.float32 and wi.dtype == np.uint8
              and x.shape == y.shape == wi.shape == (int(meta["n"]),) and counts.shape == (65536,)
              and int(counts.sum()) == x.size and wv.ndim == 1 and (wi.size == 0 or int(wi.max()) < wv.size)
              and bool(np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(wv).all()))
        if not ok:
            return None
        table = RayTable.from_sorted_float32(x, y, wv[wi], counts, meta["shell"], meta["centre_arcsec"],
                                             meta["radius_arcsec"], meta["tail_fraction"])
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, InputError):
        return None
    try:
        os.utime(path)  # least recently used goes first when the folder is over its cap
    except OSError:
        pass
    return meta["summary"], table


def save(key: str, desc: dict, summary: dict, table: RayTable) -> bool:
    """Write a traced grid's table under ``key`` (atomically), then trim the folder to its cap; False (and a
    warning, once per process) when the folder cannot be written."""
    d = grid_store_dir()
    if d is None:
        return False
    t = table.sorted_float32()
    wv, wi = np.unique(t["w"], return_inverse=True)
    if wv.size > 255:  # never expected (2-3 weights); a table that is not of that kind is simply not stored
        return False
    meta = {"key": key, "description": desc, "n": int(t["n"]), "shell": float(t["shell"]),
            "centre_arcsec": list(table.centre_arcsec), "radius_arcsec": table.radius_arcsec,
            "tail_fraction": table.tail_fraction, "summary": summary}
    try:
        write_npz_atomic(d / f"{key}.npz", x=t["x"], y=t["y"], w_index=wi.astype(np.uint8).reshape(-1),
                         w_values=wv.astype(np.float32), shell_counts=t["shell_counts"],
                         meta=np.array(json.dumps(meta, sort_keys=True)))
    except OSError as exc:
        if not _WARNED["unwritable"]:
            warnings.warn(f"hilens_infer: the grid store {d} cannot be written ({exc}); level grids are traced in "
                          f"every process. Set HILENS_GRID_CACHE_DIR to a writable folder, or HILENS_GRID_CACHE=0",
                          RuntimeWarning, stacklevel=3)
            _WARNED["unwritable"] = True
        return False
    trim(d)
    return True


def trim(folder: Path | None = None, cap_bytes: int | None = None) -> int:
    """Remove the least recently used files of the store until it holds at most ``cap_bytes`` (default
    ``HILENS_GRID_CACHE_MB``); returns the bytes removed."""
    d = folder or grid_store_dir()
    if d is None or not d.exists():
        return 0
    cap = _cap_bytes() if cap_bytes is None else int(cap_bytes)
    files = []
    for p in d.glob("*.npz"):
        try:
            st = p.stat()
        except OSError:
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(f[1] for f in files)
    removed = 0
    for _, size, p in sorted(files):
        if total <= cap:
            break
        try:
            p.unlink()
        except OSError:
            continue
        total -= size
        removed += size
    return removed


def store_info() -> dict:
    """``{"dir", "files", "bytes", "cap_bytes", "enabled"}`` of the store."""
    d = grid_store_dir()
    if d is None:
        return {"dir": None, "files": 0, "bytes": 0, "cap_bytes": _cap_bytes(), "enabled": False}
    files = list(d.glob("*.npz")) if d.exists() else []
    return {"dir": str(d), "files": len(files), "bytes": int(sum(p.stat().st_size for p in files)),
            "cap_bytes": _cap_bytes(), "enabled": True}
