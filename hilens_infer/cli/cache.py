"""``hilens cache``: where the package keeps what a later process reuses, how large it is, and clearing it.

Example::

    hilens cache                 # the folders, their sizes and whether each is on
    hilens cache clear --grids   # remove the stored level grids (traced again when next needed)

Three caches (README "Compilation cache and grid store"): JAX's compiled kernels (``jaxcache.py``), the traced
level grids (``simulate/gridstore.py``) and the evaluated deflection fields of slow lens models
(``lens/cache.py``; :mod:`hilens_infer.workflows.cache`). Each is safe to delete. Wiring: :func:`register` adds the
sub-command; :func:`run` is its ``func`` (exit 0).
"""
from __future__ import annotations

import argparse
import json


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
    from ..workflows.cache import cache_folders, clear_cache_folders

    if args.action == "clear":
        names = [n for n, flag in (("level_grids", args.grids), ("compiled_kernels", args.kernels),
                                   ("deflection_fields", args.deflections)) if flag] or None
        for n, d in clear_cache_folders(names):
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
