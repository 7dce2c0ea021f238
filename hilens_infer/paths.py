"""Where data is found: the built-in lens descriptors and the shared data directory (moved from ``sources``)."""
from __future__ import annotations

import os
from pathlib import Path

#: the built-in lens descriptors (``models/lenses`` of the checkout)
BUILTIN_LENSES = Path(__file__).resolve().parents[1] / "models" / "lenses"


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
