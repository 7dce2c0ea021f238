"""Readers for the Pagul et al. 2021 HFF cluster-field catalogues, and their mapping onto the selection.

Pagul, Sanchez, Davidzon & Mobasher 2021 (arXiv:2103.01952; Zenodo 5338978, CC-BY-4.0), as released, two
files per cluster field (``../shared/data/hff_pagul21/README.md``):

* ``photometry_cluster_<field>.csv``: the LePhare outputs of the cluster field (one row per detection) with
  SIMBAD spectroscopic cross-matches; comma separated, one header line naming the 73 columns of the release,
  empty cells for missing values (a UTF-8 byte-order mark, as spreadsheets write it, is accepted);
* ``magnifications_<field>.cat``: whitespace separated, the point magnification of every public HFF lens model
  at each galaxy covered by at least one of them, ``-999`` where a model does not cover it. Quirks of the
  release, handled here and nowhere else: the header names ``old_mu`` and ``magnification_factor_best``,
  which no row carries (rows have two fields fewer than the header); team names end in ``/``; some team/version
  names repeat (``bradac/v4.1/`` twice: they become ``bradac/v4.1`` and ``bradac/v4.1#2``); the Abell 2744 and
  Abell S1063 files open with a second header line of another table (``id ra dec ... lens_model best med lo hi
  m000 ...``) that no row follows (skipped, and said in ``notes``).

Every reader checks what it reads against what the release declares: an unknown or missing column, a row of
the wrong width, a non-number where a number belongs, a NaN position, a file of another cluster (the
``FIELD`` column, the ``cluster`` and ``z_lens`` columns), or a magnification file whose galaxies are not
those of the photometry (same id at another position) is a :class:`~hilens_infer.errors.FileFormatError`
naming the file, the line and the column.

:func:`pagul_candidates` maps the columns onto the selection's criteria (``catalog.select_candidates``);
the mapping is in its docstring and in docs/survey.md.
"""
from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError
from ..schema import nearest_key_hint
from ..sources import Candidates, SelectionCriteria

__all__ = ["PAGUL_FIELDS", "PHOTOMETRY_COLUMNS", "PagulPhotometry", "PagulMagnifications", "PagulCriteria",
           "read_pagul_photometry", "read_pagul_magnifications", "pagul_candidates", "pagul_files",
           "system_of_name", "cluster_key", "check_pair"]

#: cluster (the project's name, as in models/lenses) -> (file tag of the release, its FIELD value)
PAGUL_FIELDS = {"abell370": ("a370", "A370clu"), "abell2744": ("a2744", "A2744clu"),
                "abells1063": ("as1063", "AS1063clu")}

#: the 73 columns of the released CSV, in order (an unknown column is an error naming the nearest of these)
PHOTOMETRY_COLUMNS = tuple((
    "IDENT Z_BEST Z_BEST68_LOW Z_BEST68_HIGH Z_ML Z_ML68_LOW Z_ML68_HIGH CHI_BEST MOD_BEST EXTLAW_BEST EBV_BEST "
    "AGE_BEST PDZ_BEST Z_SEC CHI_SEC MOD_SEC EBV_SEC PDZ_SEC MOD_STAR CHI_STAR SCALE_BEST NBAND_USED CONTEXT ZSPEC "
    + " ".join(f"MAG_OBS{i}" for i in range(15)) + " " + " ".join(f"MAG_MOD{i}" for i in range(15)) +
    " AGE_MED MASS_MED SFR_MED ZSPEC_FLAG ZSPEC_REF ZSPEC_SEP FIELD RA DEC SIMBAD_MAIN_ID SIMBAD_RA SIMBAD_DEC "
    "SIMBAD_OTYPE SIMBAD_ZSPEC SIMBAD_RVZ_QUAL SIMBAD_RVZ_BIBCODE SIMBAD_MATCH_SEP_ARCSEC ZSPEC_SOURCE "
    "SIMBAD_ZSPEC_USABLE_FOR_LENSING").split())
#: text columns (kept as str; every other column is a number, empty = NaN)
_TEXT = {"FIELD", "SIMBAD_MAIN_ID", "SIMBAD_OTYPE", "SIMBAD_RVZ_QUAL", "SIMBAD_RVZ_BIBCODE", "ZSPEC_SOURCE",
         "ZSPEC_REF", "ZSPEC_FLAG"}
_BOOL = {"SIMBAD_ZSPEC_USABLE_FOR_LENSING"}
#: the columns the selection reads (missing one is an error even where the rest is the release's)
REQUIRED_PHOTOMETRY = ("IDENT", "RA", "DEC", "FIELD", "Z_BEST", "Z_BEST68_LOW", "Z_BEST68_HIGH", "CHI_BEST",
                       "CHI_STAR", "NBAND_USED", "MASS_MED", "SIMBAD_MAIN_ID", "SIMBAD_OTYPE", "SIMBAD_ZSPEC",
                       "SIMBAD_RVZ_QUAL", "SIMBAD_MATCH_SEP_ARCSEC", "SIMBAD_ZSPEC_USABLE_FOR_LENSING")
#: leading columns of the magnification file (then the model columns)
_MAG_LEAD = ("id", "ra", "dec", "z_source", "cluster", "z_lens")
#: names the release's magnification header carries that no row does
_MAG_GHOSTS = ("old_mu", "magnification_factor_best")
#: the release's "not covered by this model" value
NOT_COVERED = -999.0


def _decode(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(path, f"cannot read the file: {exc.strerror or exc}") from None
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError as exc:
            raise FileFormatError(path, f"not valid UTF-16 text ({exc.reason} at byte {exc.start})") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise FileFormatError(path, f"not UTF-8 text ({exc.reason}); expected the release's CSV/ASCII table",
                              line) from None


# --------------------------------------------------------------------------------------------
# photometry
# --------------------------------------------------------------------------------------------
@dataclass
class PagulPhotometry:
    """One ``photometry_cluster_<field>.csv``: ``columns`` maps each released column to an array (float, NaN for
    empty cells; ``str`` for text columns; ``bool`` for the usable-redshift flag), ``ids`` (int, unique),
    ``field`` (the FIELD value, e.g. ``A370clu``), ``cluster`` (the project's cluster name) and ``path``."""

    path: str
    columns: dict
    field: str
    cluster: str

    def __len__(self) -> int:
        return int(self.columns["IDENT"].size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def ids(self) -> np.ndarray:
        """Detection ids (``IDENT``), int64."""
        return self.columns["IDENT"]


def _cluster_of_field(field_value: str) -> str | None:
    for cl, (_, fv) in PAGUL_FIELDS.items():
        if fv == field_value:
            return cl
    return None


def cluster_key(cluster: str | None) -> str | None:
    """The project's name of a cluster of the release (``abell370``, ``abell2744``, ``abells1063``; case, blanks
    and hyphens ignored), None for None; anything else is an :class:`InputError` listing the three."""
    if cluster is None:
        return None
    key = str(cluster).lower().replace(" ", "").replace("-", "")
    if key not in PAGUL_FIELDS:
        raise InputError(f"cluster {cluster!r}: the Pagul et al. 2021 catalogues cover {', '.join(PAGUL_FIELDS)}")
    return key


def read_pagul_photometry(path, cluster: str | None = None) -> PagulPhotometry:
    """Read a released ``photometry_cluster_<field>.csv`` (module docstring), strictly.

    ``cluster`` (``abell370``, ``abell2744``, ``abells1063``): the file's ``FIELD`` must be that cluster's.
    Returns a :class:`PagulPhotometry`; errors are :class:`FileFormatError` naming the file, line and column.
    """
    p = Path(path)
    want = cluster_key(cluster)
    text = _decode(p)
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not any(c.strip() for c in rows[0]):
        raise FileFormatError(p, "empty file: expected a header line naming the release's columns (IDENT,Z_BEST,...)")
    header = [h.strip() for h in rows[0]]
    seen = set()
    for h in header:
        if h in seen:
            raise FileFormatError(p, f"column {h!r} appears twice in the header", 1)
        seen.add(h)
        if h not in PHOTOMETRY_COLUMNS:
            raise FileFormatError(p, f"unknown column {h!r}{nearest_key_hint(h, PHOTOMETRY_COLUMNS)} (expected the "
                                     f"columns of the Pagul et al. 2021 release)", 1)
    missing = [c for c in REQUIRED_PHOTOMETRY if c not in seen]
    if missing:
        raise FileFormatError(p, f"missing column(s) {', '.join(missing)} (the selection reads them)", 1)
    data = [(i, r) for i, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    if not data:
        raise FileFormatError(p, "no data rows after the header")
    ncol = len(header)
    for lineno, r in data:
        if len(r) != ncol:
            raise FileFormatError(p, f"expected {ncol} comma-separated fields like the header, got {len(r)}", lineno)
    cols: dict = {}
    for j, name in enumerate(header):
        vals = [r[j].strip() for _, r in data]
        if name in _TEXT:
            cols[name] = np.array(vals, dtype=object)
        elif name in _BOOL:
            out = np.zeros(len(vals), bool)
            for k, v in enumerate(vals):
                if v in ("True", "true", "1"):
                    out[k] = True
                elif v not in ("False", "false", "0", ""):
                    raise FileFormatError(p, f"column {name}: expected True or False, got {v!r}", data[k][0])
            cols[name] = out
        else:
            arr = np.empty(len(vals))
            for k, v in enumerate(vals):
                if v == "":
                    arr[k] = np.nan
                    continue
                try:
                    arr[k] = float(v)
                except ValueError:
                    raise FileFormatError(p, f"column {name}: expected a number or an empty cell, got {v!r}",
                                          data[k][0]) from None
            cols[name] = arr
    ident = cols["IDENT"]
    bad = ~np.isfinite(ident) | (ident != np.round(ident))
    if bad.any():
        k = int(np.argmax(bad))
        raise FileFormatError(p, f"column IDENT: expected an integer id, got {ident[k]!r}", data[k][0])
    ids = ident.astype(np.int64)
    u, c = np.unique(ids, return_counts=True)
    if (c > 1).any():
        dup = int(u[c > 1][0])
        k = int(np.nonzero(ids == dup)[0][1])
        raise FileFormatError(p, f"column IDENT: id {dup} repeated", data[k][0])
    cols["IDENT"] = ids
    for name, lo, hi in (("RA", 0.0, 360.0), ("DEC", -90.0, 90.0)):
        v = cols[name]
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(v) | (v < lo) | (v > hi)
        if bad.any():
            k = int(np.argmax(bad))
            raise FileFormatError(p, f"column {name}: expected a position in [{lo:g}, {hi:g}] deg, got "
                                     f"{data[k][1][header.index(name)]!r} (id {ids[k]})", data[k][0])
    fields = sorted(set(cols["FIELD"]))
    if len(fields) != 1:
        raise FileFormatError(p, f"column FIELD: one cluster field per file expected, got {', '.join(fields)}")
    got = _cluster_of_field(fields[0])
    if got is None:
        known = ", ".join(f"{fv} ({cl})" for cl, (_, fv) in PAGUL_FIELDS.items())
        raise FileFormatError(p, f"column FIELD: {fields[0]!r} is not a cluster field of the release (expected {known})")
    if want is not None and got != want:
        raise FileFormatError(p, f"column FIELD: this is the {fields[0]} file ({got}), not {want} "
                                 f"(expected FIELD = {PAGUL_FIELDS[want][1]})")
    return PagulPhotometry(str(p), cols, fields[0], got)


# --------------------------------------------------------------------------------------------
# magnifications
# --------------------------------------------------------------------------------------------
@dataclass
class PagulMagnifications:
    """One ``magnifications_<field>.cat``: ``ids``, ``ra_deg``, ``dec_deg``, ``z_source`` (the redshift each
    magnification was computed at), ``cluster``, ``z_lens``; ``models`` (unique labels ``team/version``, a
    repeated one as ``team/version#2``) and ``mu`` (label -> |point magnification| array, NaN where the model
    does not cover the galaxy); ``notes`` (what the reader passed over, e.g. a header line of another table)."""

    path: str
    ids: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    z_source: np.ndarray
    cluster: str
    z_lens: float
    models: list
    mu: dict
    notes: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.ids.size)

    def column(self, label: str) -> np.ndarray:
        """The magnification column ``label`` (``team/version``, trailing ``/`` optional); errors list the labels."""
        key = str(label).strip().rstrip("/")
        if key not in self.mu:
            raise InputError(f"{self.path}: no magnification column {label!r}{nearest_key_hint(key, self.models)} "
                             f"(columns: {', '.join(self.models)})")
        return self.mu[key]

    def on(self, ids) -> dict:
        """label -> magnification at the detections ``ids`` (NaN for those not in this file)."""
        pos = {int(v): i for i, v in enumerate(self.ids)}
        idx = np.array([pos.get(int(v), -1) for v in ids])
        out = {}
        for k, arr in self.mu.items():
            v = np.full(idx.size, np.nan)
            v[idx >= 0] = arr[idx[idx >= 0]]
            out[k] = v
        return out


_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def read_pagul_magnifications(path, cluster: str | None = None) -> PagulMagnifications:
    """Read a released ``magnifications_<field>.cat`` (module docstring, with its header quirks), strictly.

    ``cluster``: the file's ``cluster`` column must name it. Returns a :class:`PagulMagnifications`.
    """
    p = Path(path)
    want = cluster_key(cluster)
    lines = _decode(p).splitlines()
    headers, data = [], []
    for lineno, raw in enumerate(lines, start=1):
        toks = raw.split()
        if not toks:
            continue
        if toks[0] == "id":
            if data:
                raise FileFormatError(p, "a header line after data rows", lineno)
            headers.append((lineno, toks))
        elif not headers:
            raise FileFormatError(p, "expected a header line starting with 'id' (id ra dec z_source ...)", lineno)
        else:
            data.append((lineno, toks))
    if not data:
        raise FileFormatError(p, "no data rows")
    width = len(data[0][1])
    notes = []
    chosen = None
    for lineno, names in reversed(headers):
        real = [n for n in names if n not in _MAG_GHOSTS]
        if len(real) == width and tuple(real[:6]) == _MAG_LEAD:
            chosen = (lineno, names, real)
            break
    if chosen is None:
        raise FileFormatError(p, f"no header line names the {width} fields of the rows (expected "
                                 f"'{' '.join(_MAG_LEAD)}' then one name per model, with the release's extra names "
                                 f"{' and '.join(_MAG_GHOSTS)})", headers[-1][0] if headers else 1)
    hline, names, real = chosen
    ghosts = [n for n in names if n in _MAG_GHOSTS]
    if ghosts:
        notes.append(f"line {hline}: header names {', '.join(ghosts)}, which no row carries (release quirk): ignored")
    for lineno, other in headers:
        if lineno != hline:
            notes.append(f"line {lineno}: a header of another table ({len(other)} names: "
                         f"{' '.join(other[:9])} ...) with no rows of its width: ignored")
    labels, counts = [], {}
    for n in real[6:]:
        base = n.rstrip("/")
        if not base or "/" not in base:
            raise FileFormatError(p, f"model column {n!r}: expected 'team/version/'", hline)
        counts[base] = counts.get(base, 0) + 1
        labels.append(base if counts[base] == 1 else f"{base}#{counts[base]}")
    n = len(data)
    num = np.empty((n, width - 1))
    clusters = []
    for i, (lineno, toks) in enumerate(data):
        if len(toks) != width:
            raise FileFormatError(p, f"expected {width} fields like the other rows, got {len(toks)}", lineno)
        clusters.append(toks[4])
        vals = toks[:4] + toks[5:]
        for j, t in enumerate(vals):
            if not _NUM.match(t):
                name = (list(_MAG_LEAD[:4]) + list(_MAG_LEAD[5:]) + labels)[j]
                raise FileFormatError(p, f"column {name}: expected a number, got {t!r}", lineno)
        num[i] = [float(t) for t in vals]
    ids_f = num[:, 0]
    if np.any(ids_f != np.round(ids_f)):
        raise FileFormatError(p, "column id: expected integer ids")
    ids = ids_f.astype(np.int64)
    u, c = np.unique(ids, return_counts=True)
    if (c > 1).any():
        dup = int(u[c > 1][0])
        raise FileFormatError(p, f"column id: id {dup} repeated", data[int(np.nonzero(ids == dup)[0][1])][0])
    ra, dec, zs, zl = num[:, 1], num[:, 2], num[:, 3], num[:, 4]
    for name, v, lo, hi in (("ra", ra, 0, 360), ("dec", dec, -90, 90)):
        bad = ~np.isfinite(v) | (v < lo) | (v > hi)
        if bad.any():
            k = int(np.argmax(bad))
            raise FileFormatError(p, f"column {name}: expected a position in [{lo}, {hi}] deg, got {v[k]!r}",
                                  data[k][0])
    cl = sorted(set(clusters))
    if len(cl) != 1:
        raise FileFormatError(p, f"column cluster: one cluster per file expected, got {', '.join(cl)}")
    if cl[0] not in PAGUL_FIELDS:
        raise FileFormatError(p, f"column cluster: {cl[0]!r} is not a cluster of the release ({', '.join(PAGUL_FIELDS)})")
    if want is not None and cl[0] != want:
        raise FileFormatError(p, f"column cluster: this file is of {cl[0]}, not {want}")
    if np.ptp(zl) > 0:
        raise FileFormatError(p, f"column z_lens: one lens redshift expected, got {np.unique(zl)}")
    bad_z = ~(zs > zl)
    if bad_z.any():
        k = int(np.argmax(bad_z))
        raise FileFormatError(p, f"column z_source: {zs[k]:g} is not behind the lens (z_lens = {zl[k]:g})", data[k][0])
    mu_all = num[:, 5:]
    nc = mu_all == NOT_COVERED
    bad_mu = ~nc & ~(mu_all > 0)
    if bad_mu.any():
        i, j = (int(v[0]) for v in np.nonzero(bad_mu))
        raise FileFormatError(p, f"column {labels[j]}: magnification {float(mu_all[i, j]):g} is neither > 0 nor "
                                 f"{NOT_COVERED:g} (not covered)", data[i][0])
    mu_all = np.where(nc, np.nan, mu_all)
    mu = {lab: mu_all[:, j] for j, lab in enumerate(labels)}
    return PagulMagnifications(str(p), ids, ra, dec, zs, cl[0], float(zl[0]), labels, mu, notes)


def pagul_files(cluster: str, directory) -> tuple[Path, Path]:
    """(photometry CSV, magnification file) of ``cluster`` under ``directory`` (the release's file names)."""
    key = cluster_key(cluster)
    tag = PAGUL_FIELDS[key][0]
    d = Path(directory)
    return d / f"photometry_cluster_{tag}.csv", d / f"magnifications_{tag}.cat"


def check_pair(phot: PagulPhotometry, mags: PagulMagnifications, tol_arcsec: float = 0.1) -> None:
    """Raise :class:`FileFormatError` unless ``mags`` describes galaxies of ``phot`` (same cluster; every id
    present in the photometry, at the same position to ``tol_arcsec``)."""
    if mags.cluster != phot.cluster:
        raise FileFormatError(mags.path, f"magnifications of {mags.cluster}, photometry {phot.path} of {phot.cluster}")
    pos = {int(v): i for i, v in enumerate(phot.ids)}
    miss = [int(v) for v in mags.ids if int(v) not in pos]
    if miss:
        raise FileFormatError(mags.path, f"{len(miss)} id(s) not in {Path(phot.path).name} (e.g. {miss[0]}): "
                                         f"not the magnifications of this photometry")
    idx = np.array([pos[int(v)] for v in mags.ids])
    cosd = np.cos(np.radians(mags.dec_deg))
    sep = 3600.0 * np.hypot((mags.ra_deg - phot["RA"][idx]) * cosd, mags.dec_deg - phot["DEC"][idx])
    if np.any(sep > tol_arcsec):
        k = int(np.argmax(sep))
        raise FileFormatError(mags.path, f"id {int(mags.ids[k])} lies {sep[k]:.2f}\" from the photometry's "
                                         f"position of that id (> {tol_arcsec:g}\"): not the same catalogue")


# --------------------------------------------------------------------------------------------
# the mapping onto criteria (i)-(vii)
# --------------------------------------------------------------------------------------------
#: SIMBAD object types of stars (SIMBAD's object classification: '*' and its star subtypes)
STAR_OTYPES = frozenset({"*", "**", "PM*", "HB*", "WD*", "LM*", "BD*", "RG*", "AB*", "C*", "S*", "V*", "Em*",
                         "HV*", "Pe*", "bC*", "sg*", "s*r", "s*y", "s*b", "RR*", "Ce*", "Mi*", "LP*", "Ir*", "Or*",
                         "Er*", "Ro*", "El*", "EB*", "SB*", "low*", "Y*O", "TT*", "Ae*", "HS*", "YS*"})
#: SIMBAD object types that name a galaxy as a member of a cluster (GiC: galaxy in cluster; BiC: brightest)
MEMBER_OTYPES = frozenset({"GiC", "BiC"})


@dataclass(frozen=True)
class PagulCriteria:
    """How the Pagul et al. 2021 columns map onto criteria (i), (ii), (iv) and (v) (see :func:`pagul_candidates`).

    ``nband_min`` (7) and ``chi2_per_band_max`` (10): photometry quality; ``spec_match_arcsec`` (0.5"):
    largest SIMBAD match separation of a usable spectroscopic redshift; ``spec_qualities`` (SIMBAD quality
    letters accepted; all five by default: the letters grade the quoted redshift error, and redshifts from
    MUSE and grism surveys quoted without errors get D or E); ``member_dz`` (0.015): a spectroscopic
    redshift within +- member_dz (1 + z_cluster) of the cluster (about 4500 km/s, three times a rich cluster's
    velocity dispersion) is a member; ``mstar_err_dex`` (0.15): uncertainty of MASS_MED (the release gives
    no interval for it; about the width of SED-fit stellar-mass posteriors for HST photometry).
    """

    nband_min: int = 7
    chi2_per_band_max: float = 10.0
    spec_match_arcsec: float = 0.5
    spec_qualities: str = "ABCDE"
    member_dz: float = 0.015
    mstar_err_dex: float = 0.15

    def __post_init__(self):
        if isinstance(self.nband_min, bool) or int(self.nband_min) != self.nband_min or self.nband_min < 1:
            raise InputError(f"nband_min must be a positive integer, got {self.nband_min!r}")
        for name in ("chi2_per_band_max", "spec_match_arcsec", "member_dz", "mstar_err_dex"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a finite number > 0, got {v!r}")
        if not self.spec_qualities or set(self.spec_qualities) - set("ABCDE"):
            raise InputError(f"spec_qualities must be letters of ABCDE, got {self.spec_qualities!r}")


def system_of_name(name: str) -> str:
    """The multiple-image system a SIMBAD name refers to, or "" if it names none.

    Image catalogues name an image ``S.I`` (system S, image I) or a knot ``S.I.K``, after the catalogue's
    tag and the cluster (``[DSB2018] A370  3.2.4``, ``[KIS2018] AS1063 15.3``, ``[IKO2015] 7.1``): the
    system is the tag, the words between and S. Names whose last word is not of that form return "".
    """
    words = str(name or "").split()
    if len(words) < 2 or not words[0].startswith("["):
        return ""
    m = re.match(r"^(\d+)[a-z]?(\.\d+[a-z]?)+$", words[-1])
    if not m:
        return ""
    return " ".join(words[:-1] + [m.group(1)])


def pagul_candidates(phot: PagulPhotometry, criteria: SelectionCriteria, pcrit: PagulCriteria | None = None,
                     mu_catalogue: np.ndarray | None = None, mu_source: str = "") -> Candidates:
    """The photometry in the selection's terms (``catalog.select_candidates``). The mapping (docs/survey.md):

    * redshift: a usable spectroscopic one, SIMBAD_ZSPEC when SIMBAD_ZSPEC_USABLE_FOR_LENSING is True, its
      SIMBAD_MATCH_SEP_ARCSEC <= ``spec_match_arcsec`` and its SIMBAD_RVZ_QUAL among ``spec_qualities``
      (interval +-0.01 (1 + z), as for spec-z in the HFF-DeepSpace selection); else Z_BEST with the 68 %
      interval [Z_BEST68_LOW, Z_BEST68_HIGH];
    * (i) photometry quality: NBAND_USED >= ``nband_min``, a converged fit (CHI_BEST < 1e9, LePhare's
      failure value) and CHI_BEST / NBAND_USED < ``chi2_per_band_max``, and a stellar mass (MASS_MED);
    * (ii) a galaxy, not a star: CHI_BEST < CHI_STAR (the galaxy templates fit better than the stellar ones;
      in this release CHI_STAR is 1e9 everywhere, so this removes only failed fits) and no stellar SIMBAD
      object type (:data:`STAR_OTYPES`);
    * (iv) not a cluster member: SIMBAD_OTYPE not a cluster-member type (:data:`MEMBER_OTYPES`), a usable
      spec-z not within +- ``member_dz`` (1 + z_cluster) of the cluster, and a photo-z whose 68 % interval
      does not contain z_cluster;
    * (v) a reliable redshift: a usable spectroscopic one, else a photometric one with
      (Z_BEST68_HIGH - Z_BEST68_LOW) < ``criteria.zphot_width_frac`` x Z_BEST68_HIGH (sigma_z / <z> < 0.1);
    * M*_im = 10^MASS_MED (apparent), uncertainty ``mstar_err_dex``;
    * multiple images: SIMBAD_MAIN_ID names of one system (:func:`system_of_name`) link detections.

    ``mu_catalogue``: the magnification per detection to de-lens M* with (e.g. a team's column of the
    magnification file, :meth:`PagulMagnifications.on`); None: the selection's lens model at each image.
    """
    pc = pcrit or PagulCriteria()
    zc = float(criteria.z_cluster)
    n = len(phot)
    usable = np.asarray(phot["SIMBAD_ZSPEC_USABLE_FOR_LENSING"], bool)
    zsp = np.asarray(phot["SIMBAD_ZSPEC"], float)
    sep = np.asarray(phot["SIMBAD_MATCH_SEP_ARCSEC"], float)
    qual = phot["SIMBAD_RVZ_QUAL"]
    with np.errstate(invalid="ignore"):
        spec = (usable & np.isfinite(zsp) & (zsp > 0) & (sep <= pc.spec_match_arcsec)
                & np.array([bool(q) and q in pc.spec_qualities for q in qual]))
    zb, lo68, hi68 = (np.asarray(phot[c], float) for c in ("Z_BEST", "Z_BEST68_LOW", "Z_BEST68_HIGH"))
    z = np.where(spec, zsp, zb)
    z_lo = np.where(spec, z - 0.01 * (1 + z), lo68)
    z_hi = np.where(spec, z + 0.01 * (1 + z), hi68)
    nb = np.asarray(phot["NBAND_USED"], float)
    chi = np.asarray(phot["CHI_BEST"], float)
    chis = np.asarray(phot["CHI_STAR"], float)
    mass = np.asarray(phot["MASS_MED"], float)
    otype = [str(t) for t in phot["SIMBAD_OTYPE"]]
    with np.errstate(invalid="ignore", divide="ignore"):
        good_phot = (nb >= pc.nband_min) & (chi < 1e9) & (chi / nb < pc.chi2_per_band_max) & np.isfinite(mass)
        galaxy = (chi < chis) & np.array([t not in STAR_OTYPES for t in otype])
        member = (np.array([t in MEMBER_OTYPES for t in otype])
                  | (spec & (np.abs(zsp - zc) <= pc.member_dz * (1 + zc)))
                  | (~spec & (lo68 <= zc) & (hi68 >= zc)))
        good_z = spec | ((hi68 > 0) & (lo68 >= 0) & (hi68 - lo68 < criteria.zphot_width_frac * hi68))
    masks = [("i", f"(i) photometry: NBAND_USED >= {pc.nband_min}, CHI_BEST/NBAND_USED < {pc.chi2_per_band_max:g}, "
                   f"MASS_MED given", good_phot),
             ("ii", "(ii) a galaxy: CHI_BEST < CHI_STAR, SIMBAD type not a star", galaxy),
             ("iv", "(iv) not a cluster member (SIMBAD type, spec-z, photo-z interval)", ~member),
             ("v", f"(v) usable spec-z, or photo-z with (hi68 - lo68) < {criteria.zphot_width_frac:g} hi68", good_z)]
    names = [str(v) for v in phot["SIMBAD_MAIN_ID"]]
    systems = [system_of_name(v) for v in names]
    bib = phot["SIMBAD_RVZ_BIBCODE"] if "SIMBAD_RVZ_BIBCODE" in phot.columns else [""] * n

    def record(r: int) -> dict:
        rec = {}
        if names[r]:
            rec["simbad_main_id"] = names[r]
        if spec[r] and bib[r]:
            rec["z_reference"] = str(bib[r])
        return rec

    return Candidates(phot.path, phot.ids, np.asarray(phot["RA"], float), np.asarray(phot["DEC"], float), z, z_lo,
                      z_hi, spec, mass, np.full(n, float(pc.mstar_err_dex)), masks,
                      mu_catalogue=None if mu_catalogue is None else np.asarray(mu_catalogue, float),
                      mu_source=mu_source, system_names=systems, record=record)
