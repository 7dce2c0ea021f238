"""The ``.par`` tokenizer and value conversion (Lenstool's ``fmot``/``flire``).

:func:`read_par` splits a Lenstool parameter file into blocks (:class:`ParFile`, :class:`ParBlock`,
:class:`ParEntry`) without interpreting any value; ``entry_value`` converts one token to a number with an
error naming the file, line and expectation; ``z_m_limits`` reads the ``z_m_limit`` lines of the
image block.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from ...errors import FileFormatError

# top-level sections of a .par file (Lenstool init_grille.c and documentation)
_SECTIONS = {
    "runmode", "image", "source", "grille", "cline", "grande", "observation", "champ", "cosmologie",
    "cosmolimit", "potentiel", "limit", "potfile", "dynfile", "dynamic", "cleanlens", "vfield", "msgrid",
    "shearfield", "shearmap", "time", "fini", "arclet", "frame",
}
# keys that share their name with a section, per block
_KEYS_NAMED_LIKE_SECTIONS = {"runmode": {"image", "source", "time", "arclet", "grille"},
                             "image": {"arclet", "source"}, "source": {"grille"}, "grande": {"source", "image"},
                             "cleanlens": {"image", "source"}}


def fmt_loc(block: "ParBlock") -> str:
    """Where a ``.par`` block is, for error messages: ``'keyword label' (line N)``."""
    return f"'{block.keyword}{' ' + block.label if block.label else ''}' (line {block.line})"


# =============================================================================================
# the .par tokenizer
# =============================================================================================
@dataclass(frozen=True)
class ParEntry:
    """One ``key values...`` line inside a block (values as written)."""

    key: str
    values: tuple
    line: int


@dataclass
class ParBlock:
    """A block ``keyword [label] ... end`` of a .par file."""

    keyword: str
    label: str | None
    line: int
    entries: list = field(default_factory=list)
    end_line: int | None = None

    def find(self, *keys) -> ParEntry | None:
        """The last entry whose key is one of ``keys`` (Lenstool: later lines overwrite), or None."""
        for e in reversed(self.entries):
            if e.key in keys:
                return e
        return None

    def as_dict(self) -> dict:
        """{key: values} of the block (last occurrence wins), values as strings joined by spaces."""
        return {e.key: " ".join(e.values) for e in self.entries}


@dataclass
class ParFile:
    """The blocks of a Lenstool .par file, in file order."""

    path: str
    blocks: list
    header: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def blocks_of(self, keyword: str) -> list:
        """Blocks with this keyword (``potfile`` also matches ``potfile0``, ``potfile1``, ...)."""
        if keyword == "potfile":
            return [b for b in self.blocks if re.fullmatch(r"potfile\d*", b.keyword)]
        return [b for b in self.blocks if b.keyword == keyword]

    def first(self, keyword: str) -> ParBlock | None:
        bs = self.blocks_of(keyword)
        return bs[0] if bs else None


def _section_name(word: str) -> str | None:
    """The canonical section name of ``word`` (``potfile3`` -> ``potfile``), or None."""
    if word in _SECTIONS:
        return word
    if word == "cosmology":          # Lenstool reads the section by its first 8 letters ("cosmolog")
        return "cosmologie"
    if re.fullmatch(r"potfile\d*", word):
        return "potfile"
    return None


def read_par(path, text: str | None = None) -> ParFile:
    """Tokenise a Lenstool .par file into blocks (no interpretation of values).

    Rules (Lenstool's ``fmot``/``flire``): ``#`` starts a comment; blank lines are ignored; a block
    is ``keyword [label]``, key lines, ``end``; ``fini`` ends the file. Errors
    (:class:`FileFormatError` naming the file and line): an unknown word outside a block; a block
    still open at the end of the file (truncated) or when the next section starts (missing
    ``end``); no ``fini`` (truncated between blocks). A stray ``end`` between blocks is harmless and noted in ``warnings``.
    ``text`` parses a string instead of reading ``path`` (``path`` then only names it).
    """
    p = str(path)
    if text is None:
        try:
            with open(p, "r", encoding="utf-8", errors="replace") as fh:
                text = fh.read()
        except OSError as exc:
            raise FileFormatError(p, f"cannot read the file: {exc.strerror or exc}") from None
    blocks: list = []
    header: list = []
    warnings: list = []
    cur: ParBlock | None = None
    finished = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if stripped.startswith("#"):
            if cur is None and not blocks:
                header.append(stripped)
            continue
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        head = tokens[0]
        if cur is None:
            if head == "fini":
                finished = True
                break
            if head == "end":
                warnings.append(f"line {lineno}: stray 'end' outside any block (ignored)")
                continue
            if _section_name(head) is None:
                raise FileFormatError(p, f"unexpected {head!r} outside a block: expected a section keyword "
                                         f"(runmode, grille, potentiel NAME, limit NAME, potfile, cosmologie, "
                                         f"image, source, champ, ...) or 'fini'", lineno)
            if len(tokens) > 2:
                raise FileFormatError(p, f"section line {stripped!r}: expected '{head}' or '{head} LABEL'", lineno)
            # 'cosmology' is stored as 'cosmologie' (the one Lenstool section it names)
            cur = ParBlock(keyword="cosmologie" if head == "cosmology" else head,
                           label=tokens[1] if len(tokens) == 2 else None, line=lineno)
            continue
        if head == "end":
            if len(tokens) > 1:
                raise FileFormatError(p, f"'end' takes no value, got {stripped!r}", lineno)
            cur.end_line = lineno
            blocks.append(cur)
            cur = None
            continue
        sec = _section_name(head)
        if head == "fini" or (sec is not None and head not in _KEYS_NAMED_LIKE_SECTIONS.get(
                _section_name(cur.keyword) or cur.keyword, set())):
            raise FileFormatError(p, f"{head!r} inside block {fmt_loc(cur)}: missing 'end' of that block", lineno)
        cur.entries.append(ParEntry(head, tuple(tokens[1:]), lineno))
    if cur is not None:
        raise FileFormatError(p, f"the file ends inside block {fmt_loc(cur)}: missing 'end' (truncated file?)",
                              cur.line)
    if not finished:
        # every Lenstool file ends with 'fini'; without it whole blocks may be missing (a truncated file)
        raise FileFormatError(p, "the file ends without 'fini' (a truncated file? Lenstool files end with 'fini')",
                              len(text.splitlines()) or None)
    return ParFile(path=p, blocks=blocks, header=header, warnings=warnings)


# ---- value conversion ---------------------------------------------------------------------
def entry_value(path: str, block: ParBlock, entry: ParEntry, index: int = 0, kind: type = float, what: str = ""):
    """Token ``index`` of ``entry`` as ``kind`` (float/int), or a FileFormatError naming file, line and expectation."""
    desc = what or ("an integer" if kind is int else "a number")
    if index >= len(entry.values):
        raise FileFormatError(path, f"{entry.key} in {fmt_loc(block)} expects {desc} as value {index + 1}, "
                                    f"got {len(entry.values)} value(s)", entry.line)
    tok = entry.values[index]
    try:
        if kind is int:
            v = float(tok)
            if not v.is_integer():
                raise ValueError
            return int(v)
        v = float(tok)
    except ValueError:
        raise FileFormatError(path, f"{entry.key} in {fmt_loc(block)} expects {desc}, got {tok!r}",
                              entry.line) from None
    if not math.isfinite(v):
        raise FileFormatError(path, f"{entry.key} in {fmt_loc(block)} expects a finite {desc}, got {tok!r}",
                              entry.line)
    return v


def is_float(t: str) -> bool:
    """True if the token ``t`` reads as a number (Python's ``float``)."""
    try:
        float(t)
        return True
    except ValueError:
        return False


def z_m_limits(par: ParFile) -> list:
    """z_m_limit lines of the image block: dicts (id, name, root, block, v1, v2, line)."""
    out = []
    for b in par.blocks_of("image"):
        for e in b.entries:
            if e.key != "z_m_limit":
                continue
            if len(e.values) < 4:
                raise FileFormatError(par.path, "z_m_limit expects 'z_m_limit ID NAME BLOCK VALUE [VALUE2 PREC]'",
                                      e.line)
            name = e.values[1]
            out.append({"id": e.values[0], "name": name, "root": name[:-1] if len(name) > 1 else name,
                        "block": entry_value(par.path, b, e, 2, int, "an integer block flag"),
                        "v1": entry_value(par.path, b, e, 3),
                        "v2": entry_value(par.path, b, e, 4) if len(e.values) > 4 else None, "line": e.line})
    return out


def image_position_errors(par: ParFile):
    """The positional error of the image-plane chi2 set by the ``image`` block, or None.

    ``forme -10``: each image's sigma^2 = a b from the catalogue (returns ``"catalogue"``);
    another ``forme`` with ``sigposArcsec``: that one error for every image (a float, arcsec);
    no ``image`` block with either: None. ``forme -11`` (separate a^2, b^2) is not supported.
    """
    forme = sig = None
    for b in par.blocks_of("image"):
        e = b.find("forme")
        if e is not None:
            forme = entry_value(par.path, b, e, 0, int, "an integer forme")
        e = b.find("sigposArcsec", "sigposarcsec")
        if e is not None:
            sig = entry_value(par.path, b, e, 0)
    if forme == -11:
        raise FileFormatError(par.path, "image/forme -11 (sigma_x = a, sigma_y = b) is not supported; "
                                        "give the positional error explicitly")
    if forme == -10:
        return "catalogue"
    return sig
