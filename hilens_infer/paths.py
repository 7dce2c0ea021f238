"""Where data is found: the package's built-in lens descriptors and sources, and the shared data directory.

* Built-in lens descriptors (``data/lenses/*.toml``) and sources (``data/sources/*.toml``) ship inside the
  package (package data, found with :mod:`importlib.resources`); in a checkout the top-level
  ``models/lenses`` and ``models/sources`` are links to these folders.
* Data files named in a descriptor or a source file (``lenstool``, ``catalogue``, ...) are relative to the
  shared data directory: ``$HILENS_SHARED_DATA``, else ``../shared/data`` beside the repository.
* ``SOURCE`` stems are looked up in ``$HILENS_SOURCES`` (an ``os.pathsep``-separated list of folders), then
  in the built-in sources.

This module is the one reader of ``HILENS_SHARED_DATA`` and ``HILENS_SOURCES``.
"""
from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

__all__ = ["BUILTIN_LENSES", "BUILTIN_SOURCES", "shared_data_dir", "resolve_data_path", "source_search_path"]


def _package_folder(name: str) -> Path:
    """A folder of the package data (``hilens_infer/data/<name>``) as a file-system path.

    The package is installed as files (a wheel unpacked into site-packages, or an editable checkout), so the
    resource is a real directory.
    """
    return Path(str(files(__package__).joinpath("data", name)))


#: the built-in lens descriptors (``hilens_infer/data/lenses``; ``models/lenses`` in a checkout)
BUILTIN_LENSES = _package_folder("lenses")
#: the built-in source files (``hilens_infer/data/sources``; ``models/sources`` in a checkout)
BUILTIN_SOURCES = _package_folder("sources")


def shared_data_dir() -> Path:
    """The shared data directory: ``$HILENS_SHARED_DATA``, else ``../shared/data`` beside the repository."""
    env = os.environ.get("HILENS_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def resolve_data_path(p: str | os.PathLike, base: Path | None = None) -> Path:
    """Absolute path of a path recorded in a source file (kept if absolute, else under ``base`` or the shared data)."""
    pth = Path(p)
    if pth.is_absolute():
        return pth
    return (base or shared_data_dir()) / pth


def source_search_path() -> list[Path]:
    """Folders searched for ``<stem>.toml``: ``$HILENS_SOURCES`` entries, then the built-in sources."""
    out = [Path(d) for d in os.environ.get("HILENS_SOURCES", "").split(os.pathsep) if d]
    out.append(BUILTIN_SOURCES)
    return out
