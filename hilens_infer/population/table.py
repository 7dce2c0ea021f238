"""The population table (CSV): one row per source, read strictly (:func:`read_population_table`) and written by
:func:`write_population_table`; in memory a :class:`PopulationSample`.

Columns (header required, any order; unknown columns are errors):
``source`` (name), ``emulators`` (emulator JSON paths separated by ``;``, relative to the table's folder; one per
lens model), optional ``weights`` (lens-model weights separated by ``;``, summing to 1; default equal),
``flux_jyhz``, ``sigma_jyhz`` [Jy Hz] (a forced measurement, any sign, and its 1-sigma noise; for an upper limit
the limit S_lim and the noise), ``upper_limit`` (true/false, 1/0), ``log_mstar_im``, ``err_log_mstar_im``
[log10 Msun] (apparent stellar mass on the image and its error), ``mu_im``, ``err_mu_im`` (the stellar
magnification and its error), ``z`` (must be the ``z_source`` the row's emulators were fitted at); optional
``flux_unit`` (the unit of that row's ``flux_jyhz`` and ``sigma_jyhz`` when they are not Jy Hz: ``W m^-2``,
``Jy km/s``, ``mJy km/s``, ...; empty = Jy Hz) and ``velocity_convention`` (``rest``, the default, ``optical`` or
``radio``, for Jy km/s): such rows are converted to Jy Hz on reading by :func:`hilens_infer.units.flux_to_jyhz`
at the row's ``z`` (the in-memory sample and the written table are always Jy Hz). One row per
source: a source name given twice is an error (a repeated row would count one source twice). An upper limit's
``flux_jyhz`` is the limit itself and must be > 0. The file is UTF-8 (a byte-order mark, as spreadsheets write
it, is skipped) or UTF-16 with its byte-order mark.
"""
from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..emulator import Emulator, check_emulator_redshift
from ..errors import FileFormatError, InputError, read_text
from ..outputs import write_text_atomic
from ..schema import nearest_key_hint
from ..units import check_convention, flux_to_jyhz, parse_flux

REQUIRED = ("source", "emulators", "flux_jyhz", "sigma_jyhz", "upper_limit", "log_mstar_im", "err_log_mstar_im",
            "mu_im", "err_mu_im", "z")
OPTIONAL = ("weights",)
#: optional columns the reader accepts besides OPTIONAL (the writer writes Jy Hz and leaves them out)
UNIT_COLUMNS = ("flux_unit", "velocity_convention")
_TRUE = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


@dataclass
class PopulationSample:
    """N sources of a population fit (module docstring for the meaning and units of each array, shape (N,)).

    ``emulators``: per source a list of Emulators; ``weights``: per source None (equal) or an array;
    ``emulator_paths``: per source the file paths (None for in-memory emulators).
    """

    names: list
    emulators: list
    weights: list
    flux_jyhz: np.ndarray
    sigma_jyhz: np.ndarray
    upper_limit: np.ndarray
    log_mstar_im: np.ndarray
    err_log_mstar_im: np.ndarray
    mu_im: np.ndarray
    err_mu_im: np.ndarray
    z: np.ndarray
    emulator_paths: list | None = None
    truth: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.names)
        for name in ("flux_jyhz", "sigma_jyhz", "log_mstar_im", "err_log_mstar_im", "mu_im", "err_mu_im", "z"):
            a = np.asarray(getattr(self, name), float).reshape(-1)
            if a.size != n:
                raise InputError(f"{name} has {a.size} entries for {n} sources")
            if not np.all(np.isfinite(a)):
                raise InputError(f"{name} must be finite (source {self.names[int(np.argmax(~np.isfinite(a)))]})")
            setattr(self, name, a)
        self.upper_limit = np.asarray(self.upper_limit, bool).reshape(-1)
        if len(self.emulators) != n or len(self.weights) != n or self.upper_limit.size != n:
            raise InputError(f"emulators, weights and upper_limit need {n} entries")
        for what, a, lo in (("sigma_jyhz", self.sigma_jyhz, 0.0), ("err_log_mstar_im", self.err_log_mstar_im, 0.0),
                            ("mu_im", self.mu_im, 0.0), ("z", self.z, 0.0)):
            if np.any(a <= lo):
                i = int(np.argmax(a <= lo))
                raise InputError(f"{what} must be > {lo:g}, got {a[i]!r} for source {self.names[i]}")
        if np.any(self.err_mu_im < 0):
            raise InputError(f"err_mu_im must be >= 0 (source {self.names[int(np.argmax(self.err_mu_im < 0))]})")
        seen: dict = {}
        for j, nm in enumerate(self.names):
            if nm in seen:
                raise InputError(f"source {nm!r} is given twice (entries {seen[nm]} and {j}): one entry per source, "
                                 f"or a repeated source would count as more data")
            seen[nm] = j
        bad = self.upper_limit & ~(self.flux_jyhz > 0)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"source {self.names[i]}: an upper limit's flux_jyhz is the limit S_lim and must be > 0, "
                             f"got {self.flux_jyhz[i]!r}")

    @property
    def n(self) -> int:
        """Number of sources."""
        return len(self.names)

    def mstar_prior(self) -> tuple[np.ndarray, np.ndarray]:
        """(m_j, s_j) [log10 Msun]: log M*_im - log10 mu_im and the two errors in quadrature, with
        err(log10 mu) = err_mu / (mu ln 10) (first-order propagation)."""
        m = self.log_mstar_im - np.log10(self.mu_im)
        s = np.sqrt(self.err_log_mstar_im ** 2 + (self.err_mu_im / (self.mu_im * math.log(10.0))) ** 2)
        return m, s

    def subset(self, idx) -> "PopulationSample":
        """The sources ``idx`` (indices or a boolean mask) as a new sample."""
        idx = np.flatnonzero(np.asarray(idx)) if np.asarray(idx).dtype == bool else np.asarray(idx, int)
        pick = lambda seq: [seq[i] for i in idx]  # noqa: E731
        return PopulationSample(pick(self.names), pick(self.emulators), pick(self.weights), self.flux_jyhz[idx],
                                self.sigma_jyhz[idx], self.upper_limit[idx], self.log_mstar_im[idx],
                                self.err_log_mstar_im[idx], self.mu_im[idx], self.err_mu_im[idx], self.z[idx],
                                pick(self.emulator_paths) if self.emulator_paths else None,
                                {k: np.asarray(v)[idx] if np.ndim(v) else v for k, v in self.truth.items()})


def _num(path, line, col, text) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise FileFormatError(path, f"column {col!r}: {text!r} is not a number", line=line) from None
    if not math.isfinite(v):
        raise FileFormatError(path, f"column {col!r}: {text!r} is not finite", line=line)
    return v


@functools.lru_cache(maxsize=32)
def _unit_quantity(unit: str):
    """1 of ``unit`` as an astropy Quantity (parsed once per unit string: tables repeat one unit on every row)."""
    return parse_flux(f"1 {unit}", what="column 'flux_unit'")


def _row_to_jyhz(path, line, r, nums) -> tuple:
    """A row's flux and sigma in Jy Hz from its ``flux_unit`` / ``velocity_convention`` (module docstring)."""
    conv = r.get("velocity_convention") or "rest"
    unit = r.get("flux_unit") or ""
    try:
        check_convention(conv, "column 'velocity_convention'")
        one = _unit_quantity(unit) if unit else 1.0
        return tuple(flux_to_jyhz(nums[c] * one, nums["z"], convention=conv, what="column 'flux_unit'")
                     for c in ("flux_jyhz", "sigma_jyhz"))
    except InputError as exc:
        raise FileFormatError(path, str(exc), line=line) from None


def read_population_table(path) -> PopulationSample:
    """Read a population CSV (module docstring); errors name the file, line and column.

    Refused besides malformed values: a source given on two lines, a row whose ``z`` differs from the
    ``z_source`` of its emulators, an upper limit whose limit is not > 0.
    """
    import io

    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, "population table not found")
    cache: dict = {}
    rows = []
    first_line: dict = {}
    reader = csv.DictReader(io.StringIO(read_text(path, "a population table (CSV, UTF-8)"), newline=""))
    try:
        header = [h.strip() for h in (reader.fieldnames or [])]
    except csv.Error as exc:
        raise FileFormatError(path, f"not a CSV table: {exc}", line=1) from None
    if not header:
        raise FileFormatError(path, "empty file: a header line with the columns " + ", ".join(REQUIRED) +
                              " is needed", line=1)
    known = REQUIRED + OPTIONAL + UNIT_COLUMNS
    for h in header:
        if h not in known:
            raise FileFormatError(path, f"unknown column {h!r}{nearest_key_hint(h, known)}", line=1)
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise FileFormatError(path, f"column(s) {', '.join(dup)} given twice", line=1)
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise FileFormatError(path, f"missing column(s) {', '.join(missing)}", line=1)
    reader.fieldnames = header
    while True:
        try:
            raw = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise FileFormatError(path, f"not a CSV row: {exc}", line=reader.line_num) from None
        line = reader.line_num
        if None in raw or any(raw.get(c) is None for c in header):
            raise FileFormatError(path, f"expected {len(header)} fields", line=line)
        r = {k: v.strip() for k, v in raw.items()}
        name = r["source"] or f"row{line}"
        if name in first_line:
            raise FileFormatError(path, f"source {name!r} is given again (first on line {first_line[name]}): one "
                                        f"row per source; a repeated row would count the source twice", line=line)
        first_line[name] = line
        paths = [p.strip() for p in r["emulators"].split(";") if p.strip()]
        if not paths:
            raise FileFormatError(path, "column 'emulators': no emulator path", line=line)
        emus, full = [], []
        for p in paths:
            fp = Path(p) if Path(p).is_absolute() else path.parent / p
            if fp not in cache:
                if not fp.is_file():
                    raise FileFormatError(path, f"column 'emulators': file {str(fp)!r} not found", line=line)
                cache[fp] = Emulator.load(fp)
            emus.append(cache[fp])
            full.append(str(fp))
        w = None
        if r.get("weights"):
            w = np.array([_num(path, line, "weights", v) for v in r["weights"].split(";")])
            if w.size != len(emus) or np.any(w < 0) or abs(w.sum() - 1) > 1e-6:
                raise FileFormatError(path, f"column 'weights': {len(emus)} weights >= 0 summing to 1 expected, "
                                            f"got {r['weights']!r}", line=line)
        up = _TRUE.get(r["upper_limit"].lower())
        if up is None:
            raise FileFormatError(path, f"column 'upper_limit': {r['upper_limit']!r} is not true/false", line=line)
        nums = {c: _num(path, line, c, r[c]) for c in REQUIRED if c not in ("source", "emulators", "upper_limit")}
        for c, lo in (("sigma_jyhz", 0.0), ("err_log_mstar_im", 0.0), ("mu_im", 0.0), ("z", 0.0)):
            if not nums[c] > lo:
                raise FileFormatError(path, f"column {c!r} must be > {lo:g}, got {nums[c]!r}", line=line)
        if nums["err_mu_im"] < 0:
            raise FileFormatError(path, f"column 'err_mu_im' must be >= 0, got {nums['err_mu_im']!r}", line=line)
        if r.get("flux_unit") or r.get("velocity_convention"):
            nums["flux_jyhz"], nums["sigma_jyhz"] = _row_to_jyhz(path, line, r, nums)
        if up and not nums["flux_jyhz"] > 0:
            raise FileFormatError(path, f"column 'flux_jyhz': an upper limit's flux is the limit S_lim and must be "
                                        f"> 0, got {nums['flux_jyhz']!r}", line=line)
        try:
            check_emulator_redshift(f"column 'z' of source {name!r}", emus, nums["z"])
        except InputError as exc:
            raise FileFormatError(path, str(exc), line=line) from None
        rows.append((name, emus, w, up, nums, full))
    if not rows:
        raise FileFormatError(path, "no source rows after the header")
    col = lambda c: np.array([row[4][c] for row in rows])  # noqa: E731
    return PopulationSample([row[0] for row in rows], [row[1] for row in rows], [row[2] for row in rows],
                            col("flux_jyhz"), col("sigma_jyhz"), np.array([row[3] for row in rows]),
                            col("log_mstar_im"), col("err_log_mstar_im"), col("mu_im"), col("err_mu_im"), col("z"),
                            [row[5] for row in rows])


def write_population_table(sample: PopulationSample, path, emulator_paths=None) -> Path:
    """Write ``sample`` as a population CSV; ``emulator_paths`` (per source a list, default the sample's) are
    written relative to the table's folder where possible."""
    path = Path(path)
    paths = emulator_paths if emulator_paths is not None else sample.emulator_paths
    if paths is None:
        raise InputError("write_population_table needs emulator_paths (the sample's emulators are in memory only)")
    import io

    fh = io.StringIO(newline="")
    # formed in memory and written atomically: an interrupted run leaves the old table or none, never half of one
    w = csv.writer(fh)
    w.writerow(REQUIRED + OPTIONAL)
    for j in range(sample.n):
        rel = []
        for p in paths[j]:
            p = Path(p)
            try:
                rel.append(str(p.resolve().relative_to(path.parent.resolve())))
            except ValueError:
                rel.append(str(p.resolve()))
        wt = "" if sample.weights[j] is None else ";".join(repr(float(v)) for v in sample.weights[j])
        w.writerow([sample.names[j], ";".join(rel), repr(float(sample.flux_jyhz[j])),
                    repr(float(sample.sigma_jyhz[j])), "true" if sample.upper_limit[j] else "false",
                    repr(float(sample.log_mstar_im[j])), repr(float(sample.err_log_mstar_im[j])),
                    repr(float(sample.mu_im[j])), repr(float(sample.err_mu_im[j])), repr(float(sample.z[j])), wt])
    return write_text_atomic(path, fh.getvalue())
