"""Sources: the galaxies whose HI is simulated, read from (and written to) TOML files.

A :class:`Source` (METHOD.md "Per-source simulation ensembles", "HI mass prior from the stellar
mass") holds

* ``name``, ``cluster``, redshift ``z``;
* a sky position (RA/Dec, deg) of the **source-plane** position, with the lens model it was derived
  with, and/or the observed **image** positions (RA/Dec) it was derived from;
* the apparent (image-plane) stellar mass log10 M*_im [Msun] with its uncertainty [dex] and the
  image-plane magnification mu_im with its uncertainty (intrinsic M* = M*_im / mu_im, METHOD.md);
* optionally a fixed inclination and/or position angle (deg, PA East of North) with their scatter.

File format (``models/sources/<name>.toml``)::

    name = "a370-great-arc"
    cluster = "abell370"
    z = 0.725

    [position]                 # source-plane position
    ra_deg = 39.97...
    dec_deg = -1.58...
    lens_model = "hff_lenstool/abell370/cats_v4/best.par"   # the model it was derived with
    catalogue = "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat"
    system = "2"
    method = "mean of the ray-traced image centroids"

    [[images]]                 # the images used (one for a singly imaged catalogue source)
    id = "2.1"
    ra_deg = ...
    dec_deg = ...

    [stellar_mass]             # every number absent = not known: give it as an input
    log_mstar_image = 10.1     # apparent log10 M*_im [Msun]
    log_mstar_image_err = 0.1  # [dex]
    mu_image = 5.0             # image-plane magnification of the image the mass was measured on
    mu_image_err = 1.0

    [orientation]              # optional: fixed disk orientation (drawn with Normal scatter)
    inc_deg = 75.0
    inc_sigma_deg = 5.0
    pa_deg = 140.0             # East of North
    pa_sigma_deg = 5.0

Every key is checked against this layout: an unknown key or table (``[orientaton]``, ``redshift =``,
``log_mstar_imag``) is a :class:`~hilens_infer.errors.FileFormatError` naming the file, the line and the
nearest known key, and numbers must be numbers. Besides the values above, ``[position]`` may record its
provenance (``lens_model``, ``catalogue``, ``system``, ``z_traced``, ``cosmology``, ``method``, ``x_arcsec``,
``y_arcsec``, ``rms_arcsec``), ``[stellar_mass]`` a ``status``, ``[orientation]`` the published PA and its
convention, every table ``reference``/``notes``, and a ``[catalogue]`` table the record ``hilens catalog
select`` took the source from.

Paths inside a file (``lens_model``, ``catalogue``) are relative to the shared data directory
(``HILENS_SHARED_DATA``, else ``../shared/data`` beside the repository) unless absolute.

Which source-plane position a simulation uses (:meth:`Source.source_offsets`): with
``use="auto"`` (default) the recorded images are ray-traced through the lens model in use and
averaged (each lens model, and each MCMC realisation, has its own source position, consistent with
the observed images); a source without images uses its stored RA/Dec.

``SOURCE`` arguments accept a path to such a file or its stem (searched in ``HILENS_SOURCES``,
an ``os.pathsep``-separated list of folders, then the repository's ``models/sources/``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .cosmology import Cosmology, default_cosmology
from .errors import FileFormatError, FootprintError, InputError
from .schema import check_keys, check_type, find_key_line, nearest_key_hint
from .validate import finite, in_range

__all__ = [
    "SourceImage", "Source", "DerivedPosition", "read_source", "source_from_dict", "source_from_json", "write_source",
    "load_source", "find_source_file",
    "source_search_path", "shared_data_dir", "resolve_data_path", "derive_source_position", "trace_to_source_plane",
    "check_in_footprint", "pa_from_source_paper", "PROFILED_TARGETS", "COMPARISON_TARGETS", "write_profiled_targets",
]

#: repository folder with the source files shipped with the project
REPO_SOURCES = Path(__file__).resolve().parents[1] / "models" / "sources"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


# --------------------------------------------------------------------------------------------
# paths
# --------------------------------------------------------------------------------------------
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
    """Folders searched for ``<stem>.toml``: ``$HILENS_SOURCES`` entries, then the repository's models/sources."""
    out = [Path(d) for d in os.environ.get("HILENS_SOURCES", "").split(os.pathsep) if d]
    out.append(REPO_SOURCES)
    return out


def find_source_file(spec: str | os.PathLike) -> Path:
    """The TOML file for ``spec``: an existing path, or a stem looked up in :func:`source_search_path`."""
    s = str(spec).strip()
    if not s:
        raise InputError("SOURCE is empty: expected a .toml path or the stem of a file in models/sources")
    p = Path(s)
    if p.is_file():
        return p
    if p.suffix == ".toml" or os.sep in s:
        raise InputError(f"source file {s} does not exist")
    for d in source_search_path():
        cand = d / f"{s}.toml"
        if cand.is_file():
            return cand
    avail = sorted({q.stem for d in source_search_path() if d.is_dir() for q in d.glob("*.toml")})
    raise InputError(f"no source named {s!r}: not a file, and no {s}.toml in "
                     f"{', '.join(str(d) for d in source_search_path())} (available: {', '.join(avail) or 'none'})")


# --------------------------------------------------------------------------------------------
# the record
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SourceImage:
    """One observed image of a source: catalogue ``id`` and its position (RA, Dec in degrees)."""

    id: str
    ra_deg: float
    dec_deg: float

    def __post_init__(self):
        object.__setattr__(self, "id", str(self.id))
        object.__setattr__(self, "ra_deg", in_range(f"image {self.id} ra_deg", self.ra_deg, -360, 360, unit="deg")
                           % 360.0)
        object.__setattr__(self, "dec_deg", in_range(f"image {self.id} dec_deg", self.dec_deg, -90, 90, unit="deg"))


def _opt(name, v, lo=None, hi=None, lo_open=False, unit=""):
    return None if v is None else in_range(name, v, lo, hi, lo_open=lo_open, unit=unit)


@dataclass(frozen=True)
class Source:
    """A background galaxy to simulate (see the module docstring for the fields and the file format).

    Units: ``z`` redshift; ``ra_deg``, ``dec_deg`` source-plane position [deg]; ``log_mstar_image``
    apparent log10 M*_im [Msun] and ``log_mstar_image_err`` [dex]; ``mu_image`` image-plane
    magnification (and ``mu_image_err``); ``inc_deg`` [0, 90] and ``pa_deg`` (East of North, stored
    mod 180) with Normal scatter ``*_sigma_deg`` [deg]. ``position_meta`` records how the position
    was derived (lens model, catalogue, system, method); ``extra`` keeps any other TOML tables.
    """

    name: str
    z: float
    cluster: str = ""
    ra_deg: float | None = None
    dec_deg: float | None = None
    images: tuple = ()
    position_meta: dict = field(default_factory=dict, compare=False)
    log_mstar_image: float | None = None
    log_mstar_image_err: float | None = None
    mu_image: float | None = None
    mu_image_err: float | None = None
    inc_deg: float | None = None
    inc_sigma_deg: float = 0.0
    pa_deg: float | None = None
    pa_sigma_deg: float = 0.0
    notes: str = ""
    extra: dict = field(default_factory=dict, compare=False)
    path: str | None = field(default=None, compare=False)

    def __post_init__(self):
        s = object.__setattr__
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name) or "__" in self.name:
            raise InputError(f"source name must be a non-empty word of letters, digits, '.', '_', '+', '-' "
                             f"(no '__', which separates file-name fields), got {self.name!r}")
        s(self, "z", in_range(f"source {self.name}: z", self.z, 0.0, 20.0, lo_open=True))
        if (self.ra_deg is None) != (self.dec_deg is None):
            raise InputError(f"source {self.name}: give both ra_deg and dec_deg, or neither")
        if self.ra_deg is not None:
            s(self, "ra_deg", in_range(f"source {self.name}: ra_deg", self.ra_deg, -360, 360, unit="deg") % 360.0)
            s(self, "dec_deg", in_range(f"source {self.name}: dec_deg", self.dec_deg, -90, 90, unit="deg"))
        imgs = tuple(im if isinstance(im, SourceImage) else SourceImage(**im) for im in self.images)
        s(self, "images", imgs)
        if self.ra_deg is None and not imgs:
            raise InputError(f"source {self.name}: needs a position (ra_deg, dec_deg) or at least one image")
        n = self.name
        s(self, "log_mstar_image", _opt(f"source {n}: log_mstar_image", self.log_mstar_image, 4.0, 13.5,
                                        unit="log10 Msun"))
        s(self, "log_mstar_image_err", _opt(f"source {n}: log_mstar_image_err", self.log_mstar_image_err, 0, 3,
                                            unit="dex"))
        s(self, "mu_image", _opt(f"source {n}: mu_image", self.mu_image, 0, None, lo_open=True))
        s(self, "mu_image_err", _opt(f"source {n}: mu_image_err", self.mu_image_err, 0, None))
        s(self, "inc_deg", _opt(f"source {n}: inc_deg", self.inc_deg, 0, 90, unit="deg"))
        s(self, "inc_sigma_deg", in_range(f"source {n}: inc_sigma_deg", self.inc_sigma_deg, 0, 90, unit="deg"))
        if self.pa_deg is not None:
            s(self, "pa_deg", finite(f"source {n}: pa_deg", self.pa_deg) % 180.0)
        s(self, "pa_sigma_deg", in_range(f"source {n}: pa_sigma_deg", self.pa_sigma_deg, 0, 180, unit="deg"))

    # ---- derived quantities -------------------------------------------------------------------
    @property
    def has_stellar_mass(self) -> bool:
        """True when log M*_im and mu_im are both known (the M*-based HI prior can be used)."""
        return self.log_mstar_image is not None and self.mu_image is not None

    def intrinsic_log_mstar(self) -> tuple[float, float]:
        """(mean, sd) of the intrinsic log10 M* [Msun, dex]: log M* = log M*_im - log10 mu_im (METHOD.md).

        sd = sqrt(err_M*^2 + (err_mu / (mu ln 10))^2) (first-order error propagation; missing
        uncertainties count as 0). Raises :class:`InputError` naming what is missing.
        """
        missing = [k for k in ("log_mstar_image", "mu_image") if getattr(self, k) is None]
        if missing:
            raise InputError(f"source {self.name}: {' and '.join(missing)} not known (file {self.path or '-'}): "
                             f"set them in [stellar_mass] or pass them as inputs (e.g. --log-mstar, --mu-image) "
                             f"to use the M*-based HI prior")
        mean = self.log_mstar_image - math.log10(self.mu_image)
        e1 = self.log_mstar_image_err or 0.0
        e2 = (self.mu_image_err or 0.0) / (self.mu_image * math.log(10.0))
        return mean, math.hypot(e1, e2)

    def with_stellar_mass(self, log_mstar_image: float, log_mstar_image_err: float = 0.0, mu_image: float = 1.0,
                          mu_image_err: float = 0.0) -> "Source":
        """A copy with the stellar mass given explicitly (log10 Msun, dex; mu_im and its error)."""
        return dataclasses.replace(self, log_mstar_image=log_mstar_image, log_mstar_image_err=log_mstar_image_err,
                                   mu_image=mu_image, mu_image_err=mu_image_err)

    def source_offsets(self, lens, cosmology: Cosmology | None = None, use: str = "auto") -> tuple[float, float]:
        """Source-plane position (x East, y North, arcsec) in ``lens.frame`` for this lens model.

        ``use``: ``"auto"`` traces the recorded images through ``lens`` and averages them when there are
        images, else converts the stored RA/Dec; ``"images"`` or ``"stored"`` force one or the other.
        ``cosmology`` (default Planck 2015) sets D_LS/D_S. Checks the redshift is behind the lens
        (:class:`InputError`) and the positions are in the lens model's footprint (:class:`FootprintError`).
        """
        from .lens.base import check_source_behind

        if use not in ("auto", "images", "stored"):
            raise InputError(f"position mode must be 'auto', 'images' or 'stored', got {use!r}")
        check_source_behind(float(lens.z_lens), self.z)
        if use == "images" or (use == "auto" and self.images):
            if not self.images:
                raise InputError(f"source {self.name} lists no images to trace")
            ra = np.array([im.ra_deg for im in self.images])
            dec = np.array([im.dec_deg for im in self.images])
            traced = trace_to_source_plane(lens, ra, dec, self.z, cosmology, what=f"source {self.name}")
            x, y = (float(v) for v in traced.mean(axis=0))
        else:
            if self.ra_deg is None:
                raise InputError(f"source {self.name} has no stored position (ra_deg, dec_deg)")
            x, y = (float(v) for v in lens.frame.to_offsets(self.ra_deg, self.dec_deg))
        check_in_footprint(lens, [x], [y], f"source {self.name} (source plane)")
        return x, y

    # ---- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """TOML-ready nested dict (absent values omitted)."""
        d: dict = {"name": self.name, "z": self.z}
        if self.cluster:
            d["cluster"] = self.cluster
        if self.notes:
            d["notes"] = self.notes
        pos = {}
        if self.ra_deg is not None:
            pos.update(ra_deg=self.ra_deg, dec_deg=self.dec_deg)
        pos.update({k: v for k, v in self.position_meta.items() if v is not None})
        if pos:
            d["position"] = pos
        if self.images:
            d["images"] = [{"id": im.id, "ra_deg": im.ra_deg, "dec_deg": im.dec_deg} for im in self.images]
        sm = {k: getattr(self, k) for k in ("log_mstar_image", "log_mstar_image_err", "mu_image", "mu_image_err")
              if getattr(self, k) is not None}
        sm.update(self.extra.get("stellar_mass", {}))
        if sm:
            d["stellar_mass"] = sm
        ori = {}
        if self.inc_deg is not None:
            ori.update(inc_deg=self.inc_deg, inc_sigma_deg=self.inc_sigma_deg)
        if self.pa_deg is not None:
            ori.update(pa_deg=self.pa_deg, pa_sigma_deg=self.pa_sigma_deg)
        ori.update(self.extra.get("orientation", {}))
        if ori:
            d["orientation"] = ori
        for k, v in self.extra.items():
            if k not in ("stellar_mass", "orientation"):
                d[k] = v
        return d

    def to_json(self) -> str:
        """The record as one JSON string (for SimulationSet metadata)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    def describe(self) -> dict:
        """Flat summary for tables and metadata."""
        return {"name": self.name, "cluster": self.cluster, "z": self.z, "ra_deg": self.ra_deg,
                "dec_deg": self.dec_deg, "n_images": len(self.images),
                "image_ids": [im.id for im in self.images], "log_mstar_image": self.log_mstar_image,
                "mu_image": self.mu_image, "inc_deg": self.inc_deg, "pa_deg": self.pa_deg}


#: the keys each table of a source file may hold (anything else is an error naming the nearest key)
_TOP_KEYS = {"name", "z", "cluster", "notes", "position", "images", "stellar_mass", "orientation", "catalogue"}
_POS_VALUE_KEYS = {"ra_deg", "dec_deg"}
#: provenance of a derived position (written by write_profiled_targets and hilens catalog select)
_POS_META_KEYS = {"lens_model", "catalogue", "system", "z_traced", "cosmology", "method", "x_arcsec", "y_arcsec",
                  "rms_arcsec", "reference", "notes"}
_IMAGE_KEYS = {"id", "ra_deg", "dec_deg"}
_SM_KEYS = {"log_mstar_image", "log_mstar_image_err", "mu_image", "mu_image_err"}
_SM_META_KEYS = {"status", "reference", "notes"}
_OR_KEYS = {"inc_deg", "inc_sigma_deg", "pa_deg", "pa_sigma_deg"}
_OR_META_KEYS = {"pa_convention", "pa_published_deg", "pa_published_convention", "reference", "notes"}
#: the catalogue record of a source selected by ``hilens catalog select`` (provenance only)
_CAT_KEYS = {"file", "id", "merged_ids", "z_kind", "l68", "u68", "mu_source", "log_mhi_pred", "flux_pred_jyhz",
             "simbad_main_id", "z_reference"}
_NUMBER = (int, float)


def _table(where, d: dict, key: str, text: str | None) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise FileFormatError(where, f"{key} must be a table ([{key}]), got {type(v).__name__}",
                              find_key_line(text, key))
    return dict(v)


def _numbers(where, table: str | None, d: dict, keys, text: str | None) -> None:
    for k in keys:
        if k in d:
            check_type(where, table, k, d[k], _NUMBER, "a number", text=text)


def _strings(where, table: str | None, d: dict, keys, text: str | None) -> None:
    for k in keys:
        if k in d:
            check_type(where, table, k, d[k], (str,), "a string", text=text)


def _from_dict(d: dict, path: str | None, text: str | None = None) -> Source:
    where = path or "<dict>"
    if not isinstance(d, dict):
        raise FileFormatError(where, f"a source must be a table of keys, got {type(d).__name__}")
    check_keys(where, None, d, _TOP_KEYS, text=text)
    for key in ("name", "z"):
        if key not in d:
            raise FileFormatError(where, f"missing top-level key {key!r} (a source needs name and z)")
    check_type(where, None, "name", d["name"], (str,), "a string", text=text)
    _numbers(where, None, d, ("z",), text)
    for k in ("cluster", "notes"):
        if k in d:
            check_type(where, None, k, d[k], (str,), "a string", text=text)
    pos = _table(where, d, "position", text)
    check_keys(where, "position", pos, _POS_VALUE_KEYS | _POS_META_KEYS, text=text)
    _numbers(where, "position", pos, ("ra_deg", "dec_deg", "z_traced", "x_arcsec", "y_arcsec", "rms_arcsec"), text)
    _strings(where, "position", pos, ("lens_model", "catalogue", "system", "cosmology", "method", "reference",
                                      "notes"), text)
    ra = pos.pop("ra_deg", None)
    dec = pos.pop("dec_deg", None)
    images = d.get("images", [])
    if not isinstance(images, list) or not all(isinstance(i, dict) for i in images):
        raise FileFormatError(where, "[[images]] must be an array of tables with id, ra_deg, dec_deg",
                              find_key_line(text, "images"))
    for i, im in enumerate(images):
        extra_keys = set(im) - _IMAGE_KEYS
        if extra_keys:
            k = sorted(extra_keys)[0]
            raise FileFormatError(where, f"image {i}: unknown key {k!r}{nearest_key_hint(k, _IMAGE_KEYS)}")
        miss = _IMAGE_KEYS - set(im)
        if miss:
            raise FileFormatError(where, f"image {i}: missing {', '.join(sorted(miss))}")
        check_type(where, f"images {i}", "id", im["id"], (str, int), "a string or an integer")
        _numbers(where, f"images {i}", im, ("ra_deg", "dec_deg"), None)
    sm = _table(where, d, "stellar_mass", text)
    check_keys(where, "stellar_mass", sm, _SM_KEYS | _SM_META_KEYS, text=text)
    _numbers(where, "stellar_mass", sm, _SM_KEYS, text)
    _strings(where, "stellar_mass", sm, _SM_META_KEYS, text)
    ori = _table(where, d, "orientation", text)
    check_keys(where, "orientation", ori, _OR_KEYS | _OR_META_KEYS, text=text)
    _numbers(where, "orientation", ori, _OR_KEYS | {"pa_published_deg"}, text)
    _strings(where, "orientation", ori, _OR_META_KEYS - {"pa_published_deg"}, text)
    for a, b in (("inc_sigma_deg", "inc_deg"), ("pa_sigma_deg", "pa_deg")):
        if a in ori and b not in ori:
            raise FileFormatError(where, f"[orientation] {a} given without {b}: the scatter belongs to a fixed "
                                         f"{b}; give {b} or remove {a}", find_key_line(text, a, "orientation"))
    extra = {}
    if "catalogue" in d:
        cat = _table(where, d, "catalogue", text)
        check_keys(where, "catalogue", cat, _CAT_KEYS, text=text)
        extra["catalogue"] = cat
    sm_extra = {k: v for k, v in sm.items() if k not in _SM_KEYS}
    or_extra = {k: v for k, v in ori.items() if k not in _OR_KEYS}
    if sm_extra:
        extra["stellar_mass"] = sm_extra
    if or_extra:
        extra["orientation"] = or_extra
    try:
        return Source(name=d["name"], z=d["z"], cluster=str(d.get("cluster", "")), ra_deg=ra, dec_deg=dec,
                      images=tuple(SourceImage(str(im["id"]), im["ra_deg"], im["dec_deg"]) for im in images),
                      position_meta=pos, notes=str(d.get("notes", "")),
                      log_mstar_image=sm.get("log_mstar_image"), log_mstar_image_err=sm.get("log_mstar_image_err"),
                      mu_image=sm.get("mu_image"), mu_image_err=sm.get("mu_image_err"),
                      inc_deg=ori.get("inc_deg"), inc_sigma_deg=ori.get("inc_sigma_deg", 0.0),
                      pa_deg=ori.get("pa_deg"), pa_sigma_deg=ori.get("pa_sigma_deg", 0.0),
                      extra=extra, path=path)
    except InputError as exc:
        raise FileFormatError(where, str(exc)) from None


def source_from_dict(d: dict, path: str | None = None) -> Source:
    """A :class:`Source` from the nested dict of :meth:`Source.to_dict` (or a parsed TOML file)."""
    return _from_dict(d, path)


def source_from_json(text: str) -> Source:
    """A :class:`Source` from :meth:`Source.to_json` (e.g. a SimulationSet's ``source_json`` attribute)."""
    return _from_dict(json.loads(text), None)


def read_source(path: str | os.PathLike) -> Source:
    """Read one source TOML file (errors name the file and what is wrong)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")      # once: parsed, and searched for the line of a bad key
    except OSError as exc:
        raise FileFormatError(p, f"cannot read the file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise FileFormatError(p, f"not UTF-8 text (byte {exc.start}): TOML files are UTF-8") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(p, f"not valid TOML: {exc}") from None
    return _from_dict(d, str(p), text)


def load_source(spec: str | os.PathLike | Source) -> Source:
    """A :class:`Source` from a path, a file stem (see :func:`find_source_file`), or a Source (returned as is)."""
    if isinstance(spec, Source):
        return spec
    return read_source(find_source_file(spec))


def write_source(source: Source, path: str | os.PathLike, header: str = "") -> Path:
    """Write ``source`` as TOML (``header`` lines become leading ``#`` comments); atomic (temp file + rename)."""
    import tomli_w

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = ""
    if header:
        text = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines()) + "\n"
    text += tomli_w.dumps(source.to_dict())
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return p


# --------------------------------------------------------------------------------------------
# source-plane positions
# --------------------------------------------------------------------------------------------
def check_in_footprint(lens, x_arcsec, y_arcsec, what: str = "position") -> None:
    """Raise :class:`FootprintError` if any (x, y) [arcsec, lens frame] lies outside ``lens.footprint()``."""
    fp = lens.footprint() if hasattr(lens, "footprint") else None
    if fp is None:
        return
    xmin, xmax, ymin, ymax = (float(v) for v in fp)
    x = np.asarray(x_arcsec, dtype=float)
    y = np.asarray(y_arcsec, dtype=float)
    bad = ~((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise FootprintError(f"{what}: ({x[i]:.2f}, {y[i]:.2f}) arcsec lies outside the footprint of lens model "
                             f"{getattr(lens, 'name', '?')} (x in [{xmin:.1f}, {xmax:.1f}], y in [{ymin:.1f}, "
                             f"{ymax:.1f}] arcsec about its reference point)")


def trace_to_source_plane(lens, ra_deg, dec_deg, z: float, cosmology: Cosmology | None = None,
                          what: str = "images") -> np.ndarray:
    """Source-plane positions (n, 2) [arcsec, lens frame] of image positions (RA, Dec deg) at redshift ``z``.

    Lens equation beta = theta - (D_LS/D_S) alpha(theta) (METHOD.md; multi-plane models use their own
    recursion) with ``cosmology`` (default Planck 2015, METHOD.md) passed explicitly to the model.
    """
    from .lens.base import check_source_behind

    check_source_behind(float(lens.z_lens), float(z))
    cosmo = cosmology or default_cosmology()
    x, y = lens.frame.to_offsets(np.atleast_1d(np.asarray(ra_deg, float)), np.atleast_1d(np.asarray(dec_deg, float)))
    check_in_footprint(lens, x, y, what)
    bx, by = lens.source_positions(np.asarray(x), np.asarray(y), float(z), cosmo)
    out = np.stack([np.asarray(bx, dtype=float), np.asarray(by, dtype=float)], axis=1)
    if not np.all(np.isfinite(out)):
        raise FootprintError(f"{what}: the lens model {getattr(lens, 'name', '?')} returned non-finite source "
                             f"positions (outside its footprint?)")
    return out


@dataclass(frozen=True)
class DerivedPosition:
    """A source-plane position derived from multiple images (see :func:`derive_source_position`).

    ``ra_deg``, ``dec_deg``: the mean source-plane position as RA/Dec [deg]; ``x_arcsec``, ``y_arcsec``:
    the same in the lens frame [arcsec]; ``image_ids`` and ``image_radec`` (n, 2) [deg] the images used;
    ``traced`` (n, 2) their source-plane positions [arcsec]; ``rms_arcsec`` their rms distance from
    the mean; ``lens_name``, ``z``.
    """

    ra_deg: float
    dec_deg: float
    x_arcsec: float
    y_arcsec: float
    image_ids: tuple
    image_radec: np.ndarray
    traced: np.ndarray
    rms_arcsec: float
    lens_name: str
    z: float

    def images(self) -> tuple:
        """The images used, as :class:`SourceImage` records."""
        return tuple(SourceImage(i, float(r), float(d)) for i, (r, d) in zip(self.image_ids, self.image_radec))


def derive_source_position(model, catalogue, system_id, z: float, image_ids: Sequence[str] | None = None,
                           cosmology: Cosmology | None = None) -> DerivedPosition:
    """Source position of a multiple-image system: the mean of its ray-traced image centroids.

    ``model``: a LensModel or a spec for :func:`~hilens_infer.lens.registry.load_lens` (e.g. a
    ``best.par`` path); ``catalogue``: a Lenstool image catalogue path (``mul_*.cat``) or an
    :class:`~hilens_infer.lens.ImageCatalogue`; ``system_id``: the system label (``"2"``);
    ``z``: source redshift used for the tracing; ``image_ids``: which images (default all
    non-excluded images of the system). Each image centroid theta_i maps to beta_i by the lens
    equation (METHOD.md, ``cosmology`` default Planck 2015); the position is mean_i beta_i in the
    lens frame, converted to RA/Dec with the model's frame.
    """
    from .lens import ImageCatalogue
    from .lens.lenstool import read_image_catalogue
    from .lens.registry import load_lens

    lens = load_lens(model) if isinstance(model, (str, os.PathLike)) else model
    cat = catalogue if isinstance(catalogue, ImageCatalogue) else read_image_catalogue(catalogue)
    systems = cat.systems()
    sid = str(system_id).rstrip(".")
    if sid not in systems:
        raise InputError(f"system {system_id!r} is not in {cat.path} (systems: {', '.join(systems)})")
    ims = systems[sid]
    if image_ids is not None:
        want = [str(i) for i in image_ids]
        byid = {im.id: im for im in ims}
        miss = [i for i in want if i not in byid]
        if miss:
            raise InputError(f"images {', '.join(miss)} are not (non-excluded) images of system {sid} in {cat.path} "
                             f"(it has {', '.join(byid)})")
        ims = [byid[i] for i in want]
    radec = np.array([[im.ra_deg, im.dec_deg] for im in ims], dtype=float)
    traced = trace_to_source_plane(lens, radec[:, 0], radec[:, 1], z, cosmology, what=f"system {sid} images")
    x, y = traced.mean(axis=0)
    ra, dec = lens.frame.to_radec(float(x), float(y))
    rms = float(np.sqrt(np.mean(np.sum((traced - traced.mean(axis=0)) ** 2, axis=1))))
    return DerivedPosition(ra_deg=float(ra), dec_deg=float(dec), x_arcsec=float(x), y_arcsec=float(y),
                           image_ids=tuple(im.id for im in ims), image_radec=radec, traced=traced, rms_arcsec=rms,
                           lens_name=str(getattr(lens, "name", "?")), z=float(z))


# --------------------------------------------------------------------------------------------
# the profiled targets
# --------------------------------------------------------------------------------------------
def pa_from_source_paper(pa_published_deg: float) -> float:
    """PA East of North [deg, mod 180] from the source paper's simulation-code angle.

    That code puts the disk major axis at (180 - P) deg counter-clockwise from West; North lies
    90 deg and East 180 deg counter-clockwise from West, so PA_EoN = (180 - P) - 90 = 90 - P (mod 180).
    """
    return (90.0 - float(pa_published_deg)) % 180.0


_PA_CONVENTION = ("the source paper's simulation code puts the disk major axis at 180 - PA deg counter-clockwise "
                  "from West; East of North this is PA_EoN = 90 - PA_published (mod 180)")

#: the three profiled targets: how their files are derived (paths relative to the shared data)
PROFILED_TARGETS = (
    {"name": "a370-great-arc", "cluster": "abell370", "z": 0.725, "system": "2",
     "model": "hff_lenstool/abell370/cats_v4/best.par",
     "catalogue": "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat",
     "inc_deg": 75.0, "inc_sigma_deg": 5.0, "pa_published_deg": 130.0, "pa_sigma_deg": 5.0,
     "notes": "The Great Arc of Abell 370 (system 2, z = 0.725, five images)."},
    {"name": "a370-triple-z1.06", "cluster": "abell370", "z": 1.0633, "system": "6",
     "model": "hff_lenstool/abell370/cats_v4/best.par",
     "catalogue": "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat",
     "inc_deg": 70.0, "inc_sigma_deg": 8.0, "pa_published_deg": 175.0, "pa_sigma_deg": 10.0,
     "notes": "Abell 370 system 6, a triple image at z = 1.0633 (catalogue redshift)."},
    {"name": "as1063-triple-z1.43", "cluster": "abells1063", "z": 1.428, "system": "6",
     "model": "hff_lenstool/abells1063/cats_gold/best.par",
     "catalogue": "hff_lenstool/abells1063/cats_gold/mul_gold.cat",
     "notes": "Abell S1063 system 6 of the gold catalogue, a triple image at z = 1.428; free orientation."},
)

#: further derived sources (same derivation, written by :func:`write_profiled_targets` too): lens-model comparisons
COMPARISON_TARGETS = (
    {"name": "a2744-triple-z1.69", "cluster": "abell2744", "z": 1.688, "system": "1",
     "model": "hff_lenstool/abell2744/cats/best.par",
     "catalogue": "hff_lenstool/abell2744/cats/img_mul_constraints.cat",
     "notes": "Abell 2744 system 1 of the CATS constraints, a triple image at z = 1.688; free orientation. "
              "Used to compare the best model with its bayestot.dat MCMC realisations (hilens systematics)."},
)


def _target_source(t: dict, data: Path, cosmology: Cosmology | None = None) -> Source:
    pos = derive_source_position(str(data / t["model"]), str(data / t["catalogue"]), t["system"], t["z"],
                                 cosmology=cosmology)
    meta = {"lens_model": t["model"], "catalogue": t["catalogue"], "system": t["system"],
            "z_traced": float(t["z"]), "cosmology": (cosmology or default_cosmology()).name,
            "method": "mean of the ray-traced image centroids (lens equation through lens_model)",
            "x_arcsec": pos.x_arcsec, "y_arcsec": pos.y_arcsec, "rms_arcsec": pos.rms_arcsec}
    extra: dict = {}
    kw: dict = {}
    if "inc_deg" in t:
        kw.update(inc_deg=t["inc_deg"], inc_sigma_deg=t["inc_sigma_deg"])
    if "pa_published_deg" in t:
        kw.update(pa_deg=pa_from_source_paper(t["pa_published_deg"]), pa_sigma_deg=t["pa_sigma_deg"])
        extra["orientation"] = {"pa_convention": "East of North",
                                "pa_published_deg": float(t["pa_published_deg"]),
                                "pa_published_convention": _PA_CONVENTION}
    extra["stellar_mass"] = {"status": "unknown: no file we have gives M*_im or mu_im for this source; give "
                                       "log_mstar_image (+ _err) and mu_image (+ _err) here or as inputs"}
    return Source(name=t["name"], z=t["z"], cluster=t["cluster"], ra_deg=pos.ra_deg, dec_deg=pos.dec_deg,
                  images=pos.images(), position_meta=meta, notes=t["notes"], extra=extra, **kw)


def write_profiled_targets(out_dir: str | os.PathLike = REPO_SOURCES, data_dir: str | os.PathLike | None = None,
                           cosmology: Cosmology | None = None) -> list[Path]:
    """Derive and write the profiled targets' TOML files (:data:`PROFILED_TARGETS`, then
    :data:`COMPARISON_TARGETS`) into ``out_dir``.

    Positions come from :func:`derive_source_position` on the shared data (``data_dir``, default
    :func:`shared_data_dir`); run ``python -m hilens_infer.sources [OUT_DIR]`` to regenerate them.
    """
    data = Path(data_dir) if data_dir else shared_data_dir()
    out = []
    for t in PROFILED_TARGETS + COMPARISON_TARGETS:
        src = _target_source(t, data, cosmology)
        header = (f"{src.name}: generated by hilens_infer.sources.write_profiled_targets from the shared data.\n"
                  f"Source position = mean of the ray-traced centroids of images "
                  f"{', '.join(im.id for im in src.images)}"
                  f"\nof system {t['system']} ({t['catalogue']}) through {t['model']} at z = {t['z']} (Planck 2015 "
                  f"distance ratios).")
        if "pa_published_deg" in t:
            header += (f"\nOrientation: published PA {t['pa_published_deg']:g} deg in the source paper's code "
                       f"convention (major axis at 180 - PA deg\ncounter-clockwise from West) = "
                       f"{src.pa_deg:g} deg East of North (PA_EoN = 90 - PA_published mod 180).")
        out.append(write_source(src, Path(out_dir) / f"{src.name}.toml", header=header))
    return out


if __name__ == "__main__":  # pragma: no cover - maintenance entry point
    import sys

    for p in write_profiled_targets(sys.argv[1] if len(sys.argv) > 1 else REPO_SOURCES):
        print(p)
