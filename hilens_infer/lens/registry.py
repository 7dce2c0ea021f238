"""Load a lens model from what a user types: an analytic spec, a Lenstool .par file, HFF maps, or a lens descriptor.

``load_lens(spec, z_lens=None)`` accepts

* ``best.par`` or ``best.par#17`` (Lenstool model, optionally its MCMC realisation 17);
* ``X.fits,Y.fits`` (a pair of HFF deflection maps, ``x-``/``y-arcsec-deflect`` or ``-pixels-deflect``);
  ``z_lens`` is then required;
* an analytic spec such as ``sis:theta_e=30,ra=39.97,dec=-1.58`` (components joined with ``+``;
  see :func:`hilens_infer.lens.parametric.parse_lens_spec`);
* a lens descriptor ``NAME.toml``, or the bare name of one in the repository's ``models/lenses/``
  (the lens catalogue: ``demo-cluster``, ``abell370-cats-v4``, ``abells1063-williams-v4``, ...), with
  ``#K`` for MCMC realisation K of a Lenstool descriptor (``abell370-cats-v4#1``).

Lens descriptor (TOML; every key checked, an unknown one is a FileFormatError naming the line and the
nearest key)::

    name = "abell370-cats-v4"          # <cluster>-<team>[-<variant>]
    cluster = "abell370"
    z_lens = 0.375
    team = "cats"
    method = "parametric"              # or "free-form"
    version = "v4"
    reference = "Lagattuta et al. 2017, MNRAS 469, 3946"
    description = "..."
    # exactly one model source:
    lenstool = "hff_lenstool/abell370/cats_v4/best.par"       # a Lenstool model, or
    # deflection_x = ".../x-arcsec-deflect.fits"               # an HFF map pair (both keys), or
    # deflection_y = ".../y-arcsec-deflect.fits"
    # spec = "sis:theta_e=30,ra=..,dec=.."                     # an analytic spec
    realisations = "hff_lenstool/abell370/cats_v4/bayes.dat"   # optional: MCMC samples (Lenstool only)
    images = "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat"   # optional: the team's image catalogue
    readme = "..."                     # optional: the data's readme
    [validation]                       # optional: validation figures (VALIDATION_KEYS)
    chi2_pos_header = 617.8

Data paths are relative to the shared data directory (``HILENS_SHARED_DATA``, else ``../shared/data``
beside the repository; :func:`hilens_infer.paths.shared_data_dir`) unless absolute; a missing file is
a FileFormatError naming the key, the file and ``HILENS_SHARED_DATA``. ``z_lens`` of a Lenstool descriptor
must agree with the ``.par`` file. The loaded model carries the descriptor's record
(:meth:`LensDescriptor.record`: name, cluster, team, method, version, reference, files, validation):
read it with :func:`lens_descriptor_record` (it lives in ``LenstoolModel.metadata``, ``ParametricLens.meta``
or ``DeflectionMapLens.meta.lens_descriptor``).

:func:`expand_lens_specs` turns ``@CLUSTER`` into every descriptor of that cluster (the CLI commands that
take several ``--lens`` models use it); :func:`lens_catalogue` lists the descriptors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import FileFormatError, InputError
from ..paths import BUILTIN_LENSES, resolve_data_path, shared_data_dir
from ..schema import check_keys, check_type, find_key_line
from .deflection_map import read_hff_maps
from .deflection_map.read import y_twin
from .lenstool import load_lens_model, read_lenstool
from .parametric import SPEC_KEYS, parse_lens_spec

__all__ = ["REPO_LENSES", "VALIDATION_KEYS", "LensDescriptor", "builtin_lenses", "read_lens_descriptor",
           "load_lens_descriptor", "lens_catalogue", "lens_clusters", "expand_lens_specs", "lens_descriptor_record",
           "load_lens", "catalogue_rows"]

#: built-in lens descriptors (package data, :data:`hilens_infer.paths.BUILTIN_LENSES`)
REPO_LENSES = BUILTIN_LENSES

#: the data-file keys of a descriptor (paths relative to the shared data directory)
_FILE_KEYS = ("lenstool", "deflection_x", "deflection_y", "realisations", "images", "readme")
_STRING_KEYS = ("name", "cluster", "team", "method", "version", "reference", "description", "spec") + _FILE_KEYS
#: the keys of a lens descriptor (anything else is an error naming the nearest one)
_DESCRIPTOR_KEYS = set(_STRING_KEYS) | {"z_lens", "validation"}
_METHODS = ("parametric", "free-form")
#: the figures a ``[validation]`` table may hold, with their types
VALIDATION_KEYS = {
    "chi2_pos_header": (int, float),    # '#Chi2pos' of the best.par header (Lenstool's image-plane chi^2)
    "dof_header": (int,),               # degrees of freedom of the header's '#Chi2tot(dof=N)'
    "n_images": (int,),                 # multiple images in the team's constraint catalogue
    "n_systems": (int,),                # multiple-image systems among them
    "rms_image_arcsec": (int, float),   # image-plane rms (arcsec), e.g. as published or recomputed
    "rms_source_arcsec": (int, float),  # source-plane rms (arcsec)
    "source": (str,),                   # where the figures come from
    "note": (str,),
}
_FITS_ENDINGS = (".fits", ".fits.gz", ".fit", ".fts")


# --------------------------------------------------------------------------------------------
# descriptors
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LensDescriptor:
    """One lens descriptor (see the module docstring); paths are as written in the file.

    ``kind``: ``"analytic"`` (``spec``), ``"lenstool"`` (``lenstool``) or ``"deflection-map"``
    (``deflection_x`` + ``deflection_y``). ``files``: data-file key -> path as written.
    """

    name: str
    path: str
    z_lens: float
    kind: str
    cluster: str | None = None
    team: str | None = None
    method: str | None = None
    version: str | None = None
    reference: str | None = None
    description: str | None = None
    spec: str | None = None
    files: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    text: str | None = field(default=None, repr=False, compare=False)

    def data_path(self, key: str) -> Path | None:
        """Absolute path of data file ``key`` (None if the descriptor has none)."""
        rel = self.files.get(key)
        return None if rel is None else resolve_data_path(rel)

    def require(self, key: str) -> Path:
        """:meth:`data_path`, or a FileFormatError naming the key, the file and ``HILENS_SHARED_DATA``."""
        p = self.data_path(key)
        if p is None:
            raise FileFormatError(self.path, f"no {key!r} key")
        if not p.is_file():
            rel = self.files[key]
            where = ("" if Path(rel).is_absolute() else
                     f" (paths are relative to the shared data directory {shared_data_dir()}: set "
                     f"HILENS_SHARED_DATA to the folder that holds {rel})")
            raise FileFormatError(self.path, f"{key} = {rel!r}: {p} does not exist{where}",
                                  find_key_line(self.text, key))
        return p

    def missing_files(self) -> list[str]:
        """The data-file keys whose file does not exist."""
        return [k for k in self.files if not self.data_path(k).is_file()]

    def n_realisations(self) -> int | None:
        """Rows of the realisations file (lines that are neither empty nor ``#`` comments); None without one."""
        p = self.data_path("realisations")
        if p is None or not p.is_file():
            return None
        with open(p, "r", encoding="utf-8", errors="replace") as fh:
            return sum(1 for line in fh if line.strip() and not line.lstrip().startswith("#"))

    def record(self) -> dict:
        """JSON-friendly description (what a loaded model carries, and ``hilens lens list --json``)."""
        return {"name": self.name, "cluster": self.cluster, "z_lens": self.z_lens, "team": self.team,
                "method": self.method, "version": self.version, "reference": self.reference,
                "description": self.description, "kind": self.kind, "descriptor": self.path,
                "files": dict(self.files), "validation": dict(self.validation)}


def builtin_lenses() -> list[str]:
    """Names of the lens descriptors shipped in ``models/lenses``."""
    return sorted(p.stem for p in REPO_LENSES.glob("*.toml")) if REPO_LENSES.is_dir() else []


def read_lens_descriptor(path) -> LensDescriptor:
    """Parse and check a lens descriptor (keys, types, one model source); data files are not opened."""
    import tomllib

    path = Path(path)
    try:
        text = path.read_text()
        d = tomllib.loads(text)
    except FileNotFoundError:
        raise InputError(f"lens descriptor {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(path, f"not valid TOML: {exc}") from None
    check_keys(path, None, d, _DESCRIPTOR_KEYS, text=text)
    sources = [k for k in ("spec", "lenstool", "deflection_x") if k in d]
    if "deflection_y" in d and "deflection_x" not in d:
        sources.append("deflection_y")
    if "z_lens" not in d or not sources:
        missing = "z_lens" if "z_lens" not in d else "spec"
        raise FileFormatError(path, f"missing key {missing!r} (expected name, z_lens and one of spec, lenstool, "
                                    f"deflection_x + deflection_y)")
    if len(sources) > 1:
        raise FileFormatError(path, f"give exactly one of spec, lenstool, deflection_x + deflection_y; got "
                                    f"{', '.join(sources)}", find_key_line(text, sources[1]))
    for key in _STRING_KEYS:
        if key in d:
            check_type(path, None, key, d[key], (str,), "a string", text=text)
    check_type(path, None, "z_lens", d["z_lens"], (int, float), "a number", text=text)
    z = float(d["z_lens"])
    if not (math.isfinite(z) and z > 0):
        raise FileFormatError(path, f"z_lens must be a positive number, got {d['z_lens']!r}",
                              find_key_line(text, "z_lens"))
    if sources[0] in ("deflection_x", "deflection_y"):
        other = "deflection_y" if sources[0] == "deflection_x" else "deflection_x"
        if other not in d:
            raise FileFormatError(path, f"HFF deflection maps come as a pair: {sources[0]} needs {other}",
                                  find_key_line(text, sources[0]))
    kind = {"spec": "analytic", "lenstool": "lenstool"}.get(sources[0], "deflection-map")
    if "realisations" in d and kind != "lenstool":
        raise FileFormatError(path, "realisations (MCMC samples, bayes.dat) belong to a Lenstool model (lenstool = "
                                    "...)", find_key_line(text, "realisations"))
    if "method" in d and d["method"] not in _METHODS:
        raise FileFormatError(path, f"method must be one of {', '.join(_METHODS)}, got {d['method']!r}"
                                    f"{_did_you_mean(d['method'], _METHODS)}", find_key_line(text, "method"))
    val = d.get("validation", {})
    if not isinstance(val, dict):
        raise FileFormatError(path, "validation must be a table ([validation])", find_key_line(text, "validation"))
    check_keys(path, "validation", val, VALIDATION_KEYS, text=text)
    for k, v in val.items():
        types = VALIDATION_KEYS[k]
        check_type(path, "validation", k, v, types, "a string" if types == (str,) else
                   "an integer" if types == (int,) else "a number", text=text)
    return LensDescriptor(
        name=str(d.get("name", path.stem)), path=str(path), z_lens=z, kind=kind,
        cluster=d.get("cluster"), team=d.get("team"), method=d.get("method"), version=d.get("version"),
        reference=d.get("reference"), description=d.get("description"),
        spec="".join(str(d["spec"]).split()) if "spec" in d else None,
        files={k: d[k] for k in _FILE_KEYS if k in d}, validation=dict(val), text=text)


def _did_you_mean(word: str, known) -> str:
    import difflib

    close = difflib.get_close_matches(str(word), sorted(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def lens_catalogue(cluster: str | None = None) -> list[LensDescriptor]:
    """The descriptors of ``models/lenses`` (of one ``cluster`` if given), by name."""
    out = [read_lens_descriptor(REPO_LENSES / f"{n}.toml") for n in builtin_lenses()]
    return [d for d in out if cluster is None or d.cluster == cluster]


def catalogue_rows(cluster: str | None = None) -> list[dict]:
    """One record per lens descriptor of ``models/lenses`` (of ``cluster`` if given; ``hilens lens list``): the
    descriptor's :meth:`LensDescriptor.record` plus ``files_present`` (bool), ``missing_files`` (keys), ``images``
    (path as written or None) and ``n_realisations`` (sample rows of the realisations file, None without one).
    A ``cluster`` with no descriptor is an InputError naming the known clusters."""
    descs = lens_catalogue(cluster)
    if cluster is not None and not descs:
        raise InputError(f"--cluster {cluster!r}: no lens descriptor of that cluster; known clusters: "
                         f"{', '.join(lens_clusters()) or 'none'}")
    rows = []
    for d in descs:
        r = d.record()
        missing = d.missing_files()
        r.update({"files_present": not missing, "missing_files": missing, "images": d.files.get("images"),
                  "n_realisations": d.n_realisations() if "realisations" not in missing else None})
        rows.append(r)
    return rows


def lens_clusters() -> dict[str, list[str]]:
    """cluster -> the (sorted) names of its descriptors in ``models/lenses``."""
    out: dict = {}
    for d in lens_catalogue():
        if d.cluster:
            out.setdefault(d.cluster, []).append(Path(d.path).stem)   # the name load_lens takes
    return {c: sorted(v) for c, v in sorted(out.items())}


def expand_lens_specs(specs) -> list[str]:
    """``@CLUSTER`` -> every descriptor of that cluster in ``models/lenses`` (sorted); other specs unchanged."""
    if isinstance(specs, str):
        specs = [specs]
    out: list[str] = []
    clusters = None
    for s in specs:
        s = str(s).strip()
        if not s.startswith("@"):
            out.append(s)
            continue
        clusters = clusters if clusters is not None else lens_clusters()
        c = s[1:].strip()
        if c not in clusters:
            hint = _did_you_mean(c, clusters)
            raise InputError(f"lens {s!r}: no lens descriptor in {REPO_LENSES} has cluster = {c!r}{hint}; "
                             f"known clusters: {', '.join('@' + k for k in clusters) or 'none'}")
        out.extend(clusters[c])
    return out


def lens_descriptor_record(model) -> dict | None:
    """The record (:meth:`LensDescriptor.record`) a model loaded from a lens descriptor carries, else None."""
    for holder in (getattr(model, "metadata", None), getattr(model, "meta", None)):
        if isinstance(holder, dict) and isinstance(holder.get("lens_descriptor"), dict):
            return holder["lens_descriptor"]
    meta = getattr(model, "meta", None)
    rec = getattr(meta, "lens_descriptor", None)
    return rec if isinstance(rec, dict) else None


def _tag(holder: dict, desc: LensDescriptor) -> None:
    holder.update({k: v for k, v in (("cluster", desc.cluster), ("team", desc.team), ("method", desc.method),
                                     ("version", desc.version), ("reference", desc.reference),
                                     ("description", desc.description)) if v is not None})
    holder["descriptor"] = desc.path
    holder["lens_descriptor"] = desc.record()


def load_lens_descriptor(path, z_lens: float | None = None, realisation: int | None = None):
    """The lens model of a TOML descriptor (see the module docstring); errors name the file.

    ``z_lens`` overrides the redshift of an analytic descriptor; for a Lenstool or HFF descriptor it must
    agree with the descriptor's. ``realisation``: MCMC sample K of a Lenstool descriptor.
    """
    desc = read_lens_descriptor(path)
    if desc.kind == "analytic":
        if realisation is not None:
            raise InputError(f"lens {desc.name}#{realisation}: an analytic lens descriptor has no MCMC realisations")
        z = desc.z_lens if z_lens is None else float(z_lens)
        lens = parse_lens_spec(desc.spec, z_lens=z, name=desc.name)
        _tag(lens.meta, desc)
        return lens
    if z_lens is not None and abs(float(z_lens) - desc.z_lens) > 1e-6:
        raise InputError(f"--z-lens {z_lens} disagrees with z_lens = {desc.z_lens} of lens descriptor {desc.path}")
    if desc.kind == "lenstool":
        par = desc.require("lenstool")
        model = read_lenstool(par, name=desc.name)
        if abs(model.z_lens - desc.z_lens) > 1e-6:
            raise FileFormatError(desc.path, f"z_lens = {desc.z_lens} but the Lenstool model {par} has z_lens = "
                                             f"{model.z_lens}", find_key_line(desc.text, "z_lens"))
        if "realisations" in desc.files:
            bayes = desc.require("realisations")
            beside = [par.parent / n for n in ("bayes.dat", "bayestot.dat")]
            found = next((b for b in beside if b.is_file()), None)
            if found is None or found.resolve() != bayes.resolve():
                bestopt = next((b for b in (bayes.parent / "bestopt.par", par.parent / "bestopt.par") if b.is_file()),
                               None)   # beside the samples, else beside the model
                model.attach_bayes(bayes, bestopt)
        _tag(model.metadata, desc)
        return model if realisation is None else model.realisation(int(realisation))
    if realisation is not None:
        raise InputError(f"lens {desc.name}#{realisation}: a deflection-map descriptor has no MCMC realisations "
                         f"(only Lenstool models do)")
    lens = read_hff_maps(desc.require("deflection_x"), desc.require("deflection_y"), z_lens=desc.z_lens,
                         name=desc.name)
    lens.meta.lens_descriptor = desc.record()
    return lens


# --------------------------------------------------------------------------------------------
# load_lens
# --------------------------------------------------------------------------------------------
def _single_map_error(spec: str, parts: list) -> InputError:
    """The error for a spec that names FITS files but not an x/y pair."""
    given = [p for p in parts if p]
    hint = ""
    if len(given) == 1:
        twin = y_twin(given[0])
        if twin != given[0] and Path(twin).is_file():
            hint = f" (e.g. --lens {given[0]},{twin})"
    return InputError(f"lens {spec!r}: HFF deflection maps come as a pair, the x map then the y map, separated by "
                      f"a comma: X.fits,Y.fits{hint}; got {len(given)} file(s)")


def _realisation_index(spec: str, tail: str) -> int:
    try:
        return int(tail)
    except ValueError:
        raise InputError(f"lens {spec!r}: expected NAME or NAME#K with an integer realisation K, "
                         f"got {tail!r}") from None


def load_lens(spec: str, z_lens: float | None = None):
    """Return a LensModel for ``spec`` (see module docstring); errors name the spec and what was expected."""
    spec = spec.strip()
    if not spec:
        raise InputError("--lens is empty: expected an analytic spec, a .par file, X.fits,Y.fits or a lens "
                         "descriptor name")
    head, sep, tail = spec.partition("#")
    names = builtin_lenses()
    if head.endswith(".toml") or head in names:
        path = Path(head) if head.endswith(".toml") else REPO_LENSES / f"{head}.toml"
        return load_lens_descriptor(path, z_lens, _realisation_index(spec, tail) if sep else None)
    if spec.startswith("@"):
        raise InputError(f"lens {spec!r}: @CLUSTER stands for several lens models; give it to a command that takes "
                         f"several (--lens of campaign, systematics, calibrate), or name one of "
                         f"{', '.join(expand_lens_specs([spec]))}")
    if head.endswith(".par"):
        model = load_lens_model(spec)
        if z_lens is not None and abs(float(z_lens) - model.z_lens) > 1e-6:
            raise InputError(f"--z-lens {z_lens} disagrees with the Lenstool model's z_lens = {model.z_lens}")
        return model
    parts = [p.strip() for p in spec.split(",")]
    is_fits = [p.lower().endswith(_FITS_ENDINGS) for p in parts]
    if any(is_fits) and not (len(parts) == 2 and all(is_fits)):
        raise _single_map_error(spec, parts)
    if len(parts) == 2 and all(is_fits):
        if z_lens is None:
            raise InputError("--z-lens is required with HFF deflection maps (the FITS files do not carry it)")
        for p in parts:
            if not Path(p).exists():
                raise InputError(f"deflection map {p} does not exist")
        return read_hff_maps(parts[0], parts[1], z_lens=float(z_lens))
    if not any(c in spec for c in ":=+,/") and head.lower() not in SPEC_KEYS:
        raise InputError(f"lens {spec!r}: not a lens descriptor name{_did_you_mean(head, names)}; the lens "
                         f"catalogue (models/lenses) has {', '.join(names)}; or give an analytic spec "
                         f"(e.g. sis:theta_e=30,ra=..,dec=..), a .par file or X.fits,Y.fits")
    return parse_lens_spec(spec, z_lens=z_lens)
