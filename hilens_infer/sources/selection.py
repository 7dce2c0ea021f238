"""Source selection from the HFF-DeepSpace catalogues (Shipley et al. 2018, ApJS 235, 14).

Inputs, per cluster, three ASCII files aligned by ``id`` (the 3D-HST formats the release follows:
a ``#``-header line naming the columns, one object per row, -99 / -1 for missing values):

* photometry ``<field>.cat``: ``id x y ra dec ... z_spec star_flag ... use_phot ...``;
* EAZY ``<field>.zout`` (Brammer et al. 2008): ``id z_spec z_a ... l68 u68 ... z_peak ...``;
* FAST ``<field>.fout`` (Kriek et al. 2009): ``id z ltau metal lage Av lmass lsfr ...`` (``lmass`` is
  the apparent log10 M*_im [Msun]; ``l68_lmass``/``u68_lmass`` give its 68 % interval when present);
* a magnification column (``mu_*`` or ``magnif*``) in any of them, else mu_im is computed from the
  lens model (|point magnification| at the image, METHOD.md).

Criteria (METHOD.md "Source catalogue and selection"), a detection is kept when

  (i)   ``use_phot == 1``;   (ii) ``star_flag == 0`` (not a star);
  (iii) inside the lens model's map (its footprint, else a square of ``field_half_size_arcsec`` about
        the model's reference point);
  (iv)  not a cluster member: ``id <= member_id_min`` (the release numbers cluster members above 20000);
  (v)   a spectroscopic z (``z_spec > 0``), or a photometric z whose 68 % interval is narrower than 20 %
        of its upper value: u68 - l68 < 0.2 u68 (sigma_z / <z> < 0.1);
  (vi)  z > z_cluster + 0.04;
  (vii) predicted flux S = mu_im 10^<log M_HI> / (49.7 D_L^2) > 5 Jy Hz, with <log M_HI> the
        Maddox et al. 2015 mean at the intrinsic M* = M*_im / mu_im (METHOD.md).

Multiple images of one galaxy are merged after (vi): image centroids are ray traced to the source
plane (each at its own z) and linked (friends of friends) when closer than ``merge_kpc`` (50 kpc,
proper, at their mean redshift) and their redshifts agree (68 % intervals overlap; spec-z taken as
+-0.01 (1 + z)); detections within ``match_arcsec`` of images of one system of a literature image
catalogue are linked too. Each group keeps its detection with the largest intrinsic M*, and (vii)
is applied to it. Counts are reported in the shape of Table 1 of the method's source paper:
all; (i)-(iv); (i)-(vi); final.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import FileFormatError, InputError, read_text_lines
from ..hi.scaling import MADDOX2015, MaddoxRelation, TabulatedRelation
from ..lens import ImageCatalogue
from ..lens.base import model_footprint
from ..lens.lenstool import read_image_catalogue
from ..raytrace import point_magnification
from .positions import trace_to_source_plane
from .record import Source, SourceImage, write_source

__all__ = ["CLUSTER_REDSHIFTS", "REQUIRED_COLUMNS", "read_table", "HFFCatalogue", "read_hffds",
           "SelectionCriteria", "SelectionResult", "Candidates", "hffds_candidates", "select_sources",
           "select_candidates", "model_magnification", "write_selected", "format_counts"]

#: HFF cluster redshifts (METHOD.md; MACS J0717 and J1149 from Lotz et al. 2017, ApJ 837, 97, Table 1)
CLUSTER_REDSHIFTS = {"abell2744": 0.308, "abells1063": 0.348, "abell370": 0.375, "macs0416": 0.396,
                     "macs0717": 0.545, "macs1149": 0.543}
#: columns each file must have
REQUIRED_COLUMNS = {"cat": ("id", "ra", "dec", "use_phot", "star_flag"),
                    "zout": ("id", "z_spec", "z_peak", "l68", "u68"),
                    "fout": ("id", "lmass")}
_MU_RE = re.compile(r"^(mu($|_)|magnif)", re.I)


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
def read_table(path, required: Sequence[str] = ()) -> dict:
    """Read a 3D-HST/EAZY/FAST style ASCII table into ``{column: float array}``.

    The header is the last ``#`` line before the first data row whose number of names equals the
    number of data columns (FAST writes several comment lines). Errors (:class:`FileFormatError`)
    name the file, the line, and a missing ``required`` column.
    """
    p = str(path)
    lines = read_text_lines(p)
    comments = []
    rows = []
    first_row_line = None
    for lineno, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            if first_row_line is None:
                comments.append((lineno, s.lstrip("#").split()))
            continue
        if first_row_line is None:
            first_row_line = lineno
        rows.append((lineno, s.split()))
    if not rows:
        raise FileFormatError(p, "no data rows")
    ncol = len(rows[0][1])
    header = next((names for _, names in reversed(comments) if len(names) == ncol), None)
    if header is None:
        raise FileFormatError(p, f"no '#' header line naming the {ncol} columns of the data (expected e.g. "
                                 f"'# id x y ra dec ...')", first_row_line)
    data = np.empty((len(rows), ncol))
    for i, (lineno, toks) in enumerate(rows):
        if len(toks) != ncol:
            raise FileFormatError(p, f"expected {ncol} columns like the header, got {len(toks)}", lineno)
        try:
            data[i] = [float(t) for t in toks]
        except ValueError:
            bad = next(t for t in toks if not _isfloat(t))
            raise FileFormatError(p, f"non-numeric value {bad!r}", lineno) from None
    out = {name: data[:, j] for j, name in enumerate(header)}
    for name in required:
        if name not in out:
            raise FileFormatError(p, f"missing required column {name!r} (columns: {' '.join(header[:12])}"
                                     f"{' ...' if len(header) > 12 else ''})")
    return out


def _isfloat(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


@dataclass
class HFFCatalogue:
    """The three files of one field, aligned by ``id``: ``columns`` maps names to arrays (photometry
    first; ``.zout`` / ``.fout`` columns that clash get a ``zout_`` / ``fout_`` prefix), ``paths``."""

    columns: dict
    paths: dict

    def __len__(self) -> int:
        return int(self.columns["id"].size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def has(self, name: str) -> bool:
        return name in self.columns


def _sibling(cat_path: Path, ext: str) -> Path:
    for cand in (cat_path.with_suffix(ext), Path(str(cat_path) + ext), cat_path.parent / (cat_path.stem + ext)):
        if cand.is_file():
            return cand
    hits = sorted(cat_path.parent.glob(f"*{ext}"))
    if len(hits) == 1:
        return hits[0]
    raise InputError(f"no {ext} file found beside {cat_path} (pass it explicitly)")


def read_hffds(cat_path, zout_path=None, fout_path=None) -> HFFCatalogue:
    """Read photometry, EAZY and FAST files of one field and align them by ``id``.

    ``zout_path`` / ``fout_path`` default to the ``.zout`` / ``.fout`` beside ``cat_path``. A missing
    required column (:data:`REQUIRED_COLUMNS`) or an id of the photometry missing from the other
    files is a :class:`FileFormatError`.
    """
    cp = Path(cat_path)
    zp = Path(zout_path) if zout_path else _sibling(cp, ".zout")
    fp = Path(fout_path) if fout_path else _sibling(cp, ".fout")
    cat = read_table(cp, REQUIRED_COLUMNS["cat"])
    ids = cat["id"].astype(np.int64)
    if np.unique(ids).size != ids.size:
        raise FileFormatError(cp, "column 'id' has repeated values")
    cols = dict(cat)
    cols["id"] = ids
    for tag, path in (("zout", zp), ("fout", fp)):
        t = read_table(path, REQUIRED_COLUMNS[tag])
        tid = t["id"].astype(np.int64)
        pos = {int(v): i for i, v in enumerate(tid)}
        miss = [int(v) for v in ids if int(v) not in pos]
        if miss:
            raise FileFormatError(path, f"{len(miss)} id(s) of {cp.name} are missing here (e.g. {miss[0]})")
        order = np.array([pos[int(v)] for v in ids], dtype=int)
        for name, arr in t.items():
            if name == "id":
                continue
            key = name if name not in cols else f"{tag}_{name}"
            cols[key] = arr[order]
    return HFFCatalogue(cols, {"cat": str(cp), "zout": str(zp), "fout": str(fp)})


# --------------------------------------------------------------------------------------------
# criteria
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SelectionCriteria:
    """Numbers of criteria (i)-(vii) and of the merging (module docstring).

    ``z_cluster``; ``member_id_min`` (ids above are cluster members); ``dz_min`` (0.04);
    ``zphot_width_frac`` (0.2: u68 - l68 < 0.2 u68); ``flux_min_jyhz`` (5 Jy Hz); ``merge_kpc`` (50);
    ``match_arcsec`` (0.5, literature images); ``field_half_size_arcsec`` (100, used when the lens model
    has no footprint); ``mu_column`` (None: auto-detect ``mu_*``/``magnif*``, ``"model"``: from the lens);
    ``mstar_err_dex`` (uncertainty of lmass when the file has no 68 % interval); ``relation`` (the M*->M_HI relation: Maddox-shaped default, or a published table, ``hi.scaling.relation_by_name``).
    """

    z_cluster: float
    member_id_min: int = 20000
    dz_min: float = 0.04
    zphot_width_frac: float = 0.2
    flux_min_jyhz: float = 5.0
    merge_kpc: float = 50.0
    match_arcsec: float = 0.5
    field_half_size_arcsec: float = 100.0
    mu_column: str | None = None
    mstar_err_dex: float = 0.1
    relation: MaddoxRelation | TabulatedRelation = MADDOX2015

    @classmethod
    def for_cluster(cls, cluster: str, **kw) -> "SelectionCriteria":
        """Criteria with ``z_cluster`` of a named HFF cluster (:data:`CLUSTER_REDSHIFTS`)."""
        key = cluster.lower().replace(" ", "").replace("-", "")
        if key not in CLUSTER_REDSHIFTS:
            raise InputError(f"unknown cluster {cluster!r}: expected one of {', '.join(CLUSTER_REDSHIFTS)} "
                             f"(or give --z-cluster)")
        return cls(z_cluster=CLUSTER_REDSHIFTS[key], **kw)


@dataclass
class SelectionResult:
    """Outcome of :func:`select_sources`: ``counts`` (ordered (label, number) after each step),
    ``table`` (``{"all", "(i)-(iv)", "(i)-(vi)", "final"}`` counts), ``selected`` (row indices into the
    catalogue, one per kept galaxy), ``groups`` (row indices merged into each kept one), per-row
    arrays ``z``, ``mu_im``, ``log_mstar_int``, ``log_mhi_pred``, ``flux_pred_jyhz``, ``beta`` (n, 2)
    source-plane positions [arcsec], and ``sources`` (:class:`Source` records of the kept galaxies)."""

    cluster: str
    counts: list
    table: dict
    selected: np.ndarray
    groups: list
    arrays: dict
    sources: list = field(default_factory=list)

    def report(self) -> str:
        """The counts after each criterion, one per line."""
        w = max(len(k) for k, _ in self.counts)
        return "\n".join(f"{self.cluster:<12} {k:<{w}} {v:6d}" for k, v in self.counts)


@dataclass
class Candidates:
    """A catalogue in the selection's own terms: one entry per detection, whatever the file format.

    Readers map their columns onto these arrays (each mapping is written down in the reader's docstring and in
    docs/survey.md). ``path``: the file named in errors; ``ids`` (int); ``ra_deg``, ``dec_deg`` [deg];
    ``z`` (the adopted redshift), ``z_lo``, ``z_hi`` (its 68 % interval), ``z_is_spec`` (bool);
    ``log_mstar_app`` (apparent log10 M*_im [Msun], NaN when unknown) and ``log_mstar_err`` [dex];
    ``masks``: the catalogue criteria as ordered ``(key, label, bool array)`` with keys ``"i"``, ``"ii"``,
    ``"iv"``, ``"v"`` (the footprint (iii) and the redshift cut (vi) are the selection's own);
    ``mu_catalogue``: a magnification column of the file (None: from the lens model); ``mu_err``
    (per-row uncertainty of it, or None); ``system_names``: per-row name of a published multiple-image
    system (None or "" where none), linking detections exactly as an image catalogue does; ``record``:
    per-row dict of extra provenance for a selected source's ``[catalogue]`` table (added to, or replacing, the
    file, id, z kind and redshift interval the selection records itself).
    """

    path: str
    ids: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    z: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    z_is_spec: np.ndarray
    log_mstar_app: np.ndarray
    log_mstar_err: np.ndarray
    masks: list
    mu_catalogue: np.ndarray | None = None
    mu_source: str = ""
    mu_err: np.ndarray | None = None
    system_names: list | None = None
    record: Callable[[int], dict] | None = None

    def __len__(self) -> int:
        return int(self.ids.size)


def _mu_column(cat: HFFCatalogue, crit: SelectionCriteria) -> str | None:
    if crit.mu_column == "model":
        return None
    if crit.mu_column:
        if not cat.has(crit.mu_column):
            raise FileFormatError(cat.paths["cat"], f"missing magnification column {crit.mu_column!r}")
        return crit.mu_column
    hits = [c for c in cat.columns if _MU_RE.match(c) and not c.endswith(("_err", "_lo", "_hi"))]
    return hits[0] if hits else None


def model_magnification(lens, x_arcsec, y_arcsec, z, cosmology: Cosmology | None = None) -> np.ndarray:
    """|point magnification| of ``lens`` at image positions (``x_arcsec``, ``y_arcsec``: lens frame) for
    per-object source redshifts ``z`` (one value or one per position); 1 / |det A| of the lens equation."""
    cosmo = cosmology or default_cosmology()
    x = np.atleast_1d(np.asarray(x_arcsec, float))
    y = np.atleast_1d(np.asarray(y_arcsec, float))
    zz = np.broadcast_to(np.asarray(z, float), x.shape)
    if hasattr(lens, "magnification_lenstool"):
        xl, yl = lens.to_lenstool(x, y)
        return np.abs(np.asarray(lens.magnification_lenstool(np.asarray(xl), np.asarray(yl), zz, cosmo)))
    out = np.empty(x.size)
    for zv in np.unique(zz):
        m = zz == zv
        out[m] = np.abs(point_magnification(lens, x[m], y[m], float(zv), cosmo))
    return out


def hffds_candidates(cat: HFFCatalogue, criteria: SelectionCriteria) -> Candidates:
    """The HFF-DeepSpace files (Shipley et al. 2018) in the selection's terms (module docstring: (i) use_phot,
    (ii) star_flag, (iv) id <= member_id_min, (v) spec-z or a narrow EAZY 68 % interval)."""
    ids = cat["id"]
    zspec = cat["z_spec"] if not cat.has("zout_z_spec") else np.where(cat["zout_z_spec"] > 0, cat["zout_z_spec"],
                                                                         cat["z_spec"])
    spec = zspec > 0
    z = np.where(spec, zspec, cat["z_peak"])
    l68, u68 = cat["l68"], cat["u68"]
    with np.errstate(invalid="ignore"):
        good_z = spec | ((u68 > 0) & (l68 >= 0) & (u68 - l68 < criteria.zphot_width_frac * u68))
    zlo, zhi = _z_interval(z, zspec, l68, u68)
    err = np.full(len(cat), float(criteria.mstar_err_dex))
    if cat.has("l68_lmass") and cat.has("u68_lmass"):
        lo, hi = cat["l68_lmass"], cat["u68_lmass"]
        ok = hi > lo
        ok &= lo > 0
        err = np.where(ok, 0.5 * (hi - lo), err)
    col = _mu_column(cat, criteria)
    mu_err = None
    if col is not None:
        for c in ("mu_err", f"{col}_err"):
            if cat.has(c):
                mu_err = cat[c]
                break
    masks = [("i", "(i) use_phot = 1", cat["use_phot"] == 1),
             ("ii", "(ii) star_flag = 0", cat["star_flag"] == 0),
             ("iv", f"(iv) not a cluster member (id <= {criteria.member_id_min})", ids <= criteria.member_id_min),
             ("v", "(v) spec-z, or photo-z with (u68 - l68) < 0.2 u68", good_z)]

    def record(r: int) -> dict:  # the EAZY interval as written (also for a spec-z, whose own interval is +-0.01 (1+z))
        return {"l68": float(l68[r]), "u68": float(u68[r])}

    return Candidates(cat.paths["cat"], ids, cat["ra"], cat["dec"], z, zlo, zhi, spec, cat["lmass"], err, masks,
                      mu_catalogue=cat[col] if col is not None else None, mu_source=col or "", mu_err=mu_err,
                      record=record)


def _z_interval(z, zspec, l68, u68):
    spec = zspec > 0
    lo = np.where(spec, z - 0.01 * (1 + z), l68)
    hi = np.where(spec, z + 0.01 * (1 + z), u68)
    return lo, hi


def select_sources(cat: HFFCatalogue, lens, criteria: SelectionCriteria, cluster: str = "",
                   lens_spec: str | None = None, cosmology: Cosmology | None = None,
                   image_catalogue=None) -> SelectionResult:
    """Apply criteria (i)-(vii) and the multiple-image merging (module docstring) to one HFF-DeepSpace field.

    ``lens``: the LensModel (footprint, source-plane positions, mu_im when the catalogue has none);
    ``lens_spec``: recorded in the sources' files; ``image_catalogue``: optional Lenstool
    multiple-image catalogue (path or ImageCatalogue) of the field. Returns a :class:`SelectionResult`.
    """
    return select_candidates(hffds_candidates(cat, criteria), lens, criteria, cluster, lens_spec, cosmology,
                             image_catalogue)


def select_candidates(cand: Candidates, lens, criteria: SelectionCriteria, cluster: str = "",
                      lens_spec: str | None = None, cosmology: Cosmology | None = None,
                      image_catalogue=None) -> SelectionResult:
    """Criteria (i)-(vii) and the multiple-image merging (module docstring) on any catalogue's :class:`Candidates`.

    The catalogue's own criteria (``cand.masks``: (i), (ii), (iv), (v)) are applied in roman order around
    the selection's own (iii) inside ``lens``'s footprint (else a square of ``criteria.field_half_size_arcsec``)
    and (vi) z > z_cluster + dz_min. Then mu_im (the catalogue's column, else ``lens``'s |point
    magnification| at the image), M* = M*_im / mu_im, the relation's mean log M_HI and the predicted flux;
    the merging of multiple images (source-plane friends of friends, named systems, ``image_catalogue``: one
    multiple-image catalogue, path or :class:`~hilens_infer.lens.ImageCatalogue`, or a list of them);
    the detection with the largest intrinsic M* of each group; (vii) on it.
    """
    cosmo = cosmology or default_cosmology()
    n = len(cand)
    ids = cand.ids
    counts = [("all", n)]
    keep = np.ones(n, bool)
    masks = {k: (label, np.asarray(m, bool)) for k, label, m in cand.masks}
    missing = [k for k in ("i", "ii", "iv", "v") if k not in masks]
    if missing or len(masks) != 4:
        raise InputError(f"catalogue criteria must be (i), (ii), (iv) and (v), got {sorted(masks)} (missing: {missing})")

    def step(label, mask):
        nonlocal keep
        keep = keep & mask
        counts.append((label, int(keep.sum())))

    step(*masks["i"])
    step(*masks["ii"])
    x, y = lens.frame.to_offsets(cand.ra_deg, cand.dec_deg)
    x, y = np.asarray(x, float), np.asarray(y, float)
    fp = model_footprint(lens)
    if fp is None:
        h = float(criteria.field_half_size_arcsec)
        fp = (-h, h, -h, h)
    inside = (x >= fp[0]) & (x <= fp[1]) & (y >= fp[2]) & (y <= fp[3])
    step("(iii) inside the lens model's map", inside)
    step(*masks["iv"])
    step(*masks["v"])
    z = np.asarray(cand.z, float)
    step(f"(vi) z > z_cluster + {criteria.dz_min:g} = {criteria.z_cluster + criteria.dz_min:g}",
         z > criteria.z_cluster + criteria.dz_min)
    table = {"all": n, "(i)-(iv)": counts[4][1], "(i)-(vi)": counts[6][1]}

    # magnification, intrinsic M*, predicted HI mass and flux (rows that survived (vi))
    rows = np.nonzero(keep)[0]
    mu = np.full(n, np.nan)
    if cand.mu_catalogue is not None:
        mu[rows] = np.asarray(cand.mu_catalogue, float)[rows]
        mu_src = cand.mu_source or "catalogue"
    else:
        if rows.size:
            mu[rows] = model_magnification(lens, x[rows], y[rows], z[rows], cosmo)
        mu_src = "lens model (|point magnification| at the image)"
    if rows.size and not np.all(np.isfinite(mu[rows]) & (mu[rows] > 0)):
        bad = rows[~(np.isfinite(mu[rows]) & (mu[rows] > 0))][0]
        raise FileFormatError(cand.path, f"object id {int(ids[bad])}: magnification {mu[bad]!r} "
                                         f"({mu_src}) is not a positive number")
    lmass = np.asarray(cand.log_mstar_app, float)
    log_ms_int = lmass - np.log10(np.where(mu > 0, mu, np.nan))  # M* = M*_im / mu_im (METHOD.md)
    mhi_mean = np.asarray(criteria.relation(np.nan_to_num(log_ms_int, nan=0.0))[0], float)
    flux = np.full(n, np.nan)
    if rows.size:
        # S = mu M_HI / (49.7 D_L^2), METHOD.md
        flux[rows] = mu[rows] * 10.0 ** mhi_mean[rows] / cosmo.hi_mass_per_flux(np.asarray(z[rows], float))
    flux[~np.isfinite(log_ms_int)] = np.nan  # no stellar mass: no prediction, never kept by (vii)

    # source-plane positions and merging of multiple images (friends of friends)
    beta = np.full((n, 2), np.nan)
    for zz in np.unique(z[rows]):
        r = rows[z[rows] == zz]
        beta[r] = trace_to_source_plane(lens, cand.ra_deg[r], cand.dec_deg[r], float(zz), cosmo,
                                        what=f"catalogue objects at z={zz:g}")
    zlo, zhi = np.asarray(cand.z_lo, float), np.asarray(cand.z_hi, float)
    parent = {int(i): int(i) for i in rows}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(a, b):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)

    if rows.size > 1:
        kpa = np.asarray(cosmo.kpc_per_arcsec(z[rows]), float)
        b = beta[rows]
        d_arcsec = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1])
        d_kpc = d_arcsec * 0.5 * (kpa[:, None] + kpa[None, :])  # proper kpc at the pair's (mean) redshift
        zl, zh = zlo[rows], zhi[rows]
        link = (d_kpc < criteria.merge_kpc) & (zl[:, None] <= zh[None, :]) & (zl[None, :] <= zh[:, None])
        for ia, ib in zip(*np.nonzero(np.triu(link, 1))):
            union(int(rows[ia]), int(rows[ib]))
    n_named = 0
    if cand.system_names is not None and rows.size:
        by_name: dict = {}
        for r in rows:
            nm = cand.system_names[int(r)]
            if nm:
                by_name.setdefault(nm, []).append(int(r))
        for members in by_name.values():
            n_named += len(members) > 1
            for b in members[1:]:
                union(members[0], b)
    cats = [] if image_catalogue is None else (
        list(image_catalogue) if isinstance(image_catalogue, (list, tuple)) else [image_catalogue])
    for ic in cats if rows.size else []:
        ic = ic if isinstance(ic, ImageCatalogue) else read_image_catalogue(ic)
        cos_d = math.cos(math.radians(float(np.mean(cand.dec_deg[rows]))))
        for sid, ims in ic.systems().items():
            members = []
            for im in ims:
                d = np.hypot((cand.ra_deg[rows] - im.ra_deg) * cos_d, cand.dec_deg[rows] - im.dec_deg) * 3600.0
                j = int(np.argmin(d))
                if d[j] < criteria.match_arcsec:
                    members.append(int(rows[j]))
            for b in members[1:]:
                union(members[0], b)
    groups: dict = {}
    for a in rows:
        groups.setdefault(find(int(a)), []).append(int(a))
    kept = []
    merged = []
    for g in groups.values():
        best = max(g, key=lambda r: (np.nan_to_num(log_ms_int[r], nan=-np.inf), -r))  # largest intrinsic M*
        kept.append(best)
        merged.append(sorted(g))
    order = np.argsort(kept)
    kept = np.array(kept, dtype=int)[order]
    merged = [merged[i] for i in order]
    counts.append(("merged multiple images", int(kept.size)))
    with np.errstate(invalid="ignore"):
        ok = flux[kept] > criteria.flux_min_jyhz
    kept = kept[ok]
    merged = [m for m, o in zip(merged, ok) if o]
    counts.append((f"(vii) predicted flux > {criteria.flux_min_jyhz:g} Jy Hz (final)", int(kept.size)))
    table["final"] = int(kept.size)
    arrays = {"z": z, "mu_im": mu, "log_mstar_int": log_ms_int, "log_mhi_pred": mhi_mean, "flux_pred_jyhz": flux,
              "beta": beta, "x": x, "y": y, "mu_source": mu_src, "named_systems_merged": n_named}
    res = SelectionResult(cluster or "field", counts, table, kept, merged, arrays)
    res.sources = [_as_source(cand, res, r, g, lens, lens_spec, cluster) for r, g in zip(kept, merged)]
    return res


def _as_source(cand: Candidates, res, r, group, lens, lens_spec, cluster) -> Source:
    a = res.arrays
    ra, dec = lens.frame.to_radec(float(a["beta"][r, 0]), float(a["beta"][r, 1]))
    mu_err = 0.0 if cand.mu_err is None else float(cand.mu_err[r])
    ids = cand.ids
    meta = {"lens_model": lens_spec or str(getattr(lens, "name", "")),
            "method": "ray-traced catalogue centroid (image with the largest intrinsic M* of its group)",
            "x_arcsec": float(a["beta"][r, 0]), "y_arcsec": float(a["beta"][r, 1]), "z_traced": float(a["z"][r])}
    rec = {"file": Path(cand.path).name, "id": int(ids[r]), "z_kind": "spec" if cand.z_is_spec[r] else "phot",
           "l68": float(cand.z_lo[r]), "u68": float(cand.z_hi[r])}
    if cand.record is not None:
        rec.update(cand.record(int(r)))
    rec.update({"merged_ids": [int(ids[g]) for g in group], "mu_source": str(a["mu_source"]),
                "log_mhi_pred": float(a["log_mhi_pred"][r]), "flux_pred_jyhz": float(a["flux_pred_jyhz"][r])})
    name = f"{cluster or 'field'}-{int(ids[r])}"
    return Source(name=name, z=float(a["z"][r]), cluster=cluster, ra_deg=float(ra), dec_deg=float(dec),
                  images=(SourceImage(str(int(ids[r])), float(cand.ra_deg[r]), float(cand.dec_deg[r])),),
                  position_meta=meta, log_mstar_image=float(cand.log_mstar_app[r]),
                  log_mstar_image_err=float(cand.log_mstar_err[r]), mu_image=float(a["mu_im"][r]),
                  mu_image_err=mu_err, extra={"catalogue": rec},
                  notes=f"selected from {Path(cand.path).name} by hilens catalog select")


def write_selected(result: SelectionResult, out_dir) -> list[Path]:
    """Write the kept galaxies as Source TOML files ``<out_dir>/<cluster>-<id>.toml``; returns the paths."""
    out = []
    for s in result.sources:
        out.append(write_source(s, Path(out_dir) / f"{s.name}.toml",
                                header=f"{s.name}: selected by hilens catalog select (criteria (i)-(vii), METHOD.md)"))
    return out


def format_counts(results: Sequence[SelectionResult]) -> str:
    """Table-1-shaped summary: one row per cluster, columns all, (i)-(iv), (i)-(vi), final, and a total."""
    cols = ["all", "(i)-(iv)", "(i)-(vi)", "final"]
    lines = [f"{'cluster':<12}" + "".join(f"{c:>10}" for c in cols)]
    tot = dict.fromkeys(cols, 0)
    for r in results:
        lines.append(f"{r.cluster:<12}" + "".join(f"{r.table[c]:>10d}" for c in cols))
        for c in cols:
            tot[c] += r.table[c]
    if len(results) > 1:
        lines.append(f"{'total':<12}" + "".join(f"{tot[c]:>10d}" for c in cols))
    return "\n".join(lines)
