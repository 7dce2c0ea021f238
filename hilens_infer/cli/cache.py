"""``hilens cache``: where the package keeps what a later process reuses, how large it is, and clearing it.

Example::

    hilens cache                 # the folders, their sizes and whether each is on
    hilens cache clear --grids   # remove the stored level grids (traced again when next needed)

Three caches (README "Compilation cache and grid store"): JAX's compiled kernels (``jaxcache.py``), the traced
level grids (``simulate/gridstore.py``) and the evaluated deflection fields of slow lens models
(``lens/cache.py``). Each is safe to delete. Wiring: :func:`register` adds the sub-command; :func:`run` is its
``func`` (exit 0).
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def _folder_size(d: Path | None) -> tuple[int, int]:
    if d is None or not d.exists():
        return 0, 0
    files = [p for p in d.rglob("*") if p.is_file()]
    return len(files), int(sum(p.stat().st_size for p in files))


def cache_folders() -> dict:
    """``{name: {"dir", "enabled", "files", "bytes"}}`` of the compilation cache, the grid store and the deflection
    cache (the deflection cache's folder holds the other two by default: its own files are its ``*.npz``)."""
    from ..jaxcache import persistent_cache_status
    from ..settings import cache_root, jax_cache_dir
    from ..simulate.gridstore import grid_store_dir, store_info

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


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``cache`` sub-command to an argparse ``subparsers`` object; returns its parser."""
    p = subparsers.add_parser("cache", help="show or clear the compilation cache, grid store and deflection cache",
                              description="Show where the package keeps compiled kernels, traced level grids and "
                                          "evaluated deflection fields, and clear them.")
    p.add_argument("action", nargs="?", choices=("info", "clear"), default="info", help="info (default) or clear")
    p.add_argument("--grids", action="store_true", help="clear: the level grids")
    p.add_argument("--kernels", action="store_true", help="clear: the compiled kernels")
    p.add_argument("--deflections", action="store_true", help="clear: the deflection fields")
    p.add_argument("--json", action="store_true", help="print the record as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Print the caches, or clear the ones named (all three without a flag)."""
    info = cache_folders()
    if args.action == "clear":
        names = [n for n, flag in (("level_grids", args.grids), ("compiled_kernels", args.kernels),
                                   ("deflection_fields", args.deflections)) if flag] or list(info)
        for n in names:
            d = Path(info[n]["dir"]) if info[n]["dir"] else None
            if d is None or not d.exists():
                continue
            if n == "deflection_fields":  # its folder also holds the other two (by default): its own files only
                for p in d.glob("*.npz"):
                    p.unlink(missing_ok=True)
            else:
                shutil.rmtree(d, ignore_errors=True)
            print(f"cleared {n}: {d}")
        info = cache_folders()
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    for n, r in info.items():
        cap = f", cap {r['cap_bytes'] / 1e6:.0f} MB" if "cap_bytes" in r else ""
        state = "on" if r["enabled"] else "off"
        print(f"{n:<18} {state:<3} {r['files']:5d} files {r['bytes'] / 1e6:9.1f} MB{cap}  {r['dir']}")
    return 0
