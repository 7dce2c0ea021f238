"""Key checks shared by every reader of a keyed format (TOML source and lens files, emulator JSON, ...).

A reader declares the keys each table may hold; anything else is a :class:`~hilens_infer.errors.FileFormatError`
that names the file, the line where the key is (when the text is at hand), the table, and the nearest known key,
so that a typo (``[orientaton]``, ``log_mstar_imag``) stops the run instead of being ignored. Uses only ``errors``.
"""
from __future__ import annotations

import difflib
import re
from typing import Iterable, Mapping

from .errors import FileFormatError

__all__ = ["nearest_key_hint", "find_key_line", "check_keys", "check_type"]


def nearest_key_hint(key: str, allowed: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest allowed key, else the list of allowed keys."""
    allowed = sorted(set(allowed))
    close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
    if close:
        return f" (did you mean {close[0]!r}?)"
    return f" (known keys: {', '.join(allowed)})"


_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")


def find_key_line(text: str | None, key: str, table: str | None = None) -> int | None:
    """1-based line of ``key = ...`` inside ``[table]`` (top level if None) of a TOML text, or of the header
    ``[key]`` itself; None when not found (inline tables and dotted keys are not searched)."""
    if not text:
        return None
    current = None
    kre = re.compile(r'^\s*["\']?' + re.escape(str(key)) + r'["\']?\s*=')
    for i, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line)
        if m:
            current = m.group(1).strip()
            if table is None and current == key:
                return i
            continue
        if current == table and kre.match(line):
            return i
    return None


def check_keys(path, table: str | None, mapping: Mapping, allowed: Iterable[str], *, text: str | None = None,
               required: Iterable[str] = ()) -> None:
    """Raise :class:`FileFormatError` for the first key of ``mapping`` not in ``allowed`` or a missing
    ``required`` key. ``table``: the table's name for the message (None = top level); ``text``: the file's
    text, used to name the line."""
    allowed = set(allowed)
    where = f"[{table}]" if table else "the top level"
    for key in mapping:
        if key not in allowed:
            line = find_key_line(text, key, table)
            raise FileFormatError(path, f"unknown key {key!r} in {where}{nearest_key_hint(key, allowed)}", line)
    for key in required:
        if key not in mapping:
            raise FileFormatError(path, f"missing key {key!r} in {where}", None)


def check_type(path, table: str | None, key: str, value, types: tuple, what: str, *, text: str | None = None):
    """Return ``value`` if it is an instance of ``types`` (booleans never count as numbers), else raise
    :class:`FileFormatError` naming the key and ``what`` was expected."""
    is_bool = isinstance(value, bool)
    if (is_bool and bool not in types) or not isinstance(value, types):
        where = f"[{table}] " if table else ""
        raise FileFormatError(path, f"{where}{key} must be {what}, got {value!r}", find_key_line(text, key, table))
    return value
