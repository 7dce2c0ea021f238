"""Output paths checked before any work starts, so that a run never ends in a traceback that loses its results.

Every command that writes checks its outputs first (:func:`check_output_file`, :func:`check_output_dir`):
the folder that will hold them is created if needed and a probe file is written and removed there, so a
missing, read-only or mistyped destination (a file where a folder is needed, or the reverse) is an
:class:`~hilens_infer.errors.InputError` naming the parameter and the path, raised in the first second of a
run, not after minutes of sampling. Uses only ``errors``.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
import uuid
from pathlib import Path

from .errors import InputError

__all__ = ["check_output_file", "check_output_dir", "write_text_atomic"]


def _probe_writable(folder: Path, what: str, target: Path) -> None:
    try:
        fd, name = tempfile.mkstemp(prefix=".hilens-probe-", dir=folder)
    except OSError as exc:
        raise InputError(f"{what}: cannot write into {folder} (for {target}): {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(name)


def _make_dir(folder: Path, what: str, target: Path) -> None:
    for parent in (folder, *folder.parents):
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{what}: {target} cannot be created: {parent} is a file, not a folder")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what}: cannot create the folder {folder} (for {target}): {exc.strerror or exc}") from None


def check_output_file(path, what: str = "--out", *, overwrite: bool = True, suffixes: tuple = ()) -> Path:
    """Check that the file ``path`` can be written; create its folder. Returns the path.

    ``what`` names the parameter in messages; ``overwrite=False`` refuses an existing file; ``suffixes``
    (e.g. ``(".nc",)``) are the accepted file endings, empty for any.
    """
    if path is None or str(path) == "":
        raise InputError(f"{what}: an output file path is needed")
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{what}: {p} is a folder; give a file path (e.g. {p / ('out' + (suffixes[0] if suffixes else ''))})")
    if suffixes and p.suffix.lower() not in suffixes:
        raise InputError(f"{what}: {p} should end in {' or '.join(suffixes)}")
    if p.exists() and not overwrite:
        raise InputError(f"{what}: {p} exists; remove it or choose another path")
    _make_dir(p.parent, what, p)
    _probe_writable(p.parent, what, p)
    return p


def check_output_dir(path, what: str = "--out") -> Path:
    """Check that the folder ``path`` exists or can be created, and can be written into. Returns the path."""
    if path is None or str(path) == "":
        raise InputError(f"{what}: an output folder is needed")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{what}: {p} is a file; give a folder (existing or new) for the outputs")
    _make_dir(p, what, p)
    _probe_writable(p, what, p)
    return p


@contextlib.contextmanager
def atomic_target(path):
    """Context manager yielding a temporary path beside ``path``; on a clean exit it replaces ``path``
    (``os.replace``), on any error it is removed: an interrupted writer leaves the old file or none."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_target`), so that an interrupted run (Ctrl-C,
    a crash) leaves the old file or none, never a half-written one."""
    with atomic_target(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)
