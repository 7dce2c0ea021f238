"""Lens models as a simulation sees them: readable labels, file-name tags, and the per-process cache.

:func:`lens_label`, :func:`realisation_label`, :func:`lens_tag`, :func:`load_lens_cached` (``_LENS_CACHE``, LRU of 16 models:
a campaign's workers reuse their models) and :func:`resolve_realisations`.
"""
from __future__ import annotations

import hashlib
import re
from collections import OrderedDict
from pathlib import Path

from ..errors import InputError
from ..lens.registry import builtin_lenses, load_lens
from .config import SimulationConfig, realisation_indices


def lens_label(spec: str) -> str:
    """Readable name of a lens spec: a file's last three path parts (``abell370/cats_v4/best.par``), a lens
    descriptor's name or path (``abell370-cats-v4``; like a file, without its ``#K``), else the spec."""
    s = str(spec).strip()
    head = s.split("#", 1)[0]
    if head.endswith(".toml") or head in builtin_lenses():
        return head
    parts = [p.strip() for p in head.split(",")]
    if head.endswith(".par") or (len(parts) == 2 and all(p.lower().endswith((".fits", ".fit", ".fits.gz"))
                                                        for p in parts)):
        return "/".join(Path(parts[0]).resolve().parts[-3:])
    return s


def realisation_label(spec: str) -> str:
    """:func:`lens_label` of a spec with its ``#K`` realisation suffix kept (``abell370/cats_v4/best.par#3``): the
    name of one model of a comparison."""
    s = str(spec).strip()
    return lens_label(s) + ("#" + s.split("#", 1)[1].strip() if "#" in s else "")


def lens_tag(spec: str) -> str:
    """A file-name-safe tag for a lens spec: slug of :func:`lens_label` plus 6 hex digits of its hash."""
    label = lens_label(spec)
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", label.replace("/", "-")).strip("-")[:48] or "lens"
    return f"{slug}-{hashlib.sha1(str(spec).strip().encode()).hexdigest()[:6]}"


_LENS_CACHE: "OrderedDict[tuple, object]" = OrderedDict()


def load_lens_cached(spec: str, z_lens: float | None = None, realisation: int | None = None):
    """``load_lens(spec)`` (realisation ``spec#k`` when given), cached per process (a campaign's workers reuse it)."""
    key = (str(spec), z_lens, realisation)
    m = _LENS_CACHE.get(key)
    if m is None:
        if realisation is not None:
            base = load_lens_cached(spec, z_lens, None)
            if not hasattr(base, "realisation"):
                raise InputError(f"lens model {spec!r} has no MCMC realisations (only Lenstool .par models do)")
            m = base.realisation(int(realisation))
        else:
            m = load_lens(str(spec), z_lens)
        _LENS_CACHE[key] = m
        while len(_LENS_CACHE) > 16:
            _LENS_CACHE.popitem(last=False)
    else:
        _LENS_CACHE.move_to_end(key)
    return m


def resolve_realisations(spec, z_lens, config: SimulationConfig) -> list[int] | None:
    """The MCMC rows (0-based, bayes.dat) a configuration uses for ``spec`` (None without realisations)."""
    if not config.realisations:
        return None
    base = load_lens_cached(spec, z_lens)
    n_av = int(getattr(base, "n_realisations", 0) or 0)
    if n_av == 0:
        raise InputError(f"--realisations {config.realisations}: lens model {spec!r} has no MCMC samples "
                         f"(needs a Lenstool .par with bayes.dat beside it)")
    return realisation_indices(n_av, int(config.realisations))
