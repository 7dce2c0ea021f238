"""``hilens cache`` as library calls: :func:`cache_folders` (where the package keeps what a later process reuses,
how large it is) and :func:`clear_cache_folders`.

Three caches (README "Compilation cache and grid store"): JAX's compiled kernels (``jaxcache.py``), the traced
level grids (``simulate/gridstore.py``) and the evaluated deflection fields of slow lens models
(``lens/cache.py``). Each is safe to delete.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from ..jaxcache import persistent_cache_status
from ..settings import cache_root, jax_cache_dir
from ..simulate.gridstore import grid_store_dir, store_info

__all__ = ["CACHE_NAMES", "cache_folders", "clear_cache_folders"]

#: the caches, in the order of :func:`cache_folders`
CACHE_NAMES = ("compiled_kernels", "level_grids", "deflection_fields")


def _folder_size(d: Path | None) -> tuple[int, int]:
    if d is None or not d.exists():
        return 0, 0
    files = [p for p in d.rglob("*") if p.is_file()]
    return len(files), int(sum(p.stat().st_size for p in files))


def cache_folders() -> dict:
    """``{name: {"dir", "enabled", "files", "bytes"}}`` of the compilation cache, the grid store and the deflection
    cache (the deflection cache's folder holds the other two by default: its own files are its ``*.npz``)."""
    jax_dir = persistent_cache_status()["dir"] or jax_cache_dir()
    out = {"compiled_kernels": {"dir": str(jax_dir), "enabled": persistent_cache_status()["dir"] is not None}}
    out["compiled_kernels"]["files"], out["compiled_kernels"]["bytes"] = _folder_size(Path(jax_dir))
    g = store_info()
    out["level_grids"] = {"dir": g["dir"] or str(grid_store_dir() or ""), "enabled": g["enabled"],
                          "files": g["files"], "bytes": g["bytes"], "cap_bytes": g["cap_bytes"]}
    d = cache_root()
    defl = list(d.glob("*.npz")) if d.exists() else []
    out["deflection_fields"] = {"dir": str(d), "enabled": True, "files": len(defl),
                                "bytes": int(sum(p.stat().st_size for p in defl))}
    return out


def clear_cache_folders(names=None) -> list:
    """Delete the caches ``names`` (of :data:`CACHE_NAMES`; default all three); returns the (name, folder) pairs
    cleared (a cache whose folder does not exist is skipped)."""
    info = cache_folders()
    cleared = []
    for n in names or list(info):
        d = Path(info[n]["dir"]) if info[n]["dir"] else None
        if d is None or not d.exists():
            continue
        if n == "deflection_fields":  # its folder also holds the other two (by default): its own files only
            for p in d.glob("*.npz"):
                p.unlink(missing_ok=True)
        else:
            shutil.rmtree(d, ignore_errors=True)
        cleared.append((n, d))
    return cleared
