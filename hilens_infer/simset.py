"""SimulationSet schema helpers: the variables, validation, opening chunks, and a synthetic generator.

A SimulationSet (METHOD.md "Per-source simulation ensembles") is an :class:`xarray.Dataset`
with one dimension ``draw`` and one row per ray-traced draw of the nuisance parameters:

==============  =====================================================================
``log_mhi``     log10 intrinsic HI mass [Msun]
``r_c``         molecular-to-atomic pressure ratio R_c (Obreschkow et al. 2009) [-]
``inc_deg``     disk inclination, 0 = face on [deg]
``pa_deg``      disk position angle East of North [deg]
``r_d_kpc``     exponential scale length of the neutral hydrogen [kpc]
``mu``          HI magnification mu_HI [-]
``flux_jyhz``   lensed HI flux S_HI [Jy Hz]
``realisation`` (optional) index of the lens-model MCMC realisation used for the draw
==============  =====================================================================

with attributes ``source``, ``z_source``, ``lens_model``, ``prior`` (e.g. ``"uniform:8,11"``),
``seed``, ``hilens_version`` (and the grid settings, free form).

This module only knows the schema (the simulations that fill it live in ``simulate/``);
:func:`synthetic_simset` makes realistic *fake* ensembles so that the emulator and the
inference can be exercised without ray tracing.
"""
from __future__ import annotations

import hashlib
import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import jax
import numpy as np
import xarray as xr
from scipy import stats as _stats

from ._version import __version__
from .cosmology import Cosmology, default_cosmology
from .errors import FileFormatError, InputError

#: required data variables of a SimulationSet, each 1-D along ``draw``
VARIABLES: tuple[str, ...] = ("log_mhi", "r_c", "inc_deg", "pa_deg", "r_d_kpc", "mu", "flux_jyhz")
#: optional data variables
OPTIONAL_VARIABLES: tuple[str, ...] = ("realisation",)
#: required attributes (provenance)
ATTRIBUTES: tuple[str, ...] = ("source", "z_source", "lens_model", "prior", "seed", "hilens_version")
#: the draw dimension
DRAW_DIM = "draw"

__all__ = [
    "VARIABLES", "OPTIONAL_VARIABLES", "ATTRIBUTES", "DRAW_DIM",
    "validate_simset", "open_simsets", "find_chunk_files", "expand_simset_paths", "CHUNK_NAME_RE", "data_checksum", "CHECKSUM_ATTR", "parse_prior_attr", "SyntheticMuModel", "synthetic_simset",
]


def _fail(path, msg):
    if path is not None:
        return FileFormatError(path, msg)
    return InputError(f"SimulationSet: {msg}")


def parse_prior_attr(prior: str) -> tuple[str, tuple[float, ...]]:
    """Parse a SimulationSet ``prior`` attribute such as ``"uniform:8,11"`` into ``("uniform", (8.0, 11.0))``.

    The numbers are log10 M_HI [Msun] for ``uniform``; other kinds are returned with their numbers.
    """
    if not isinstance(prior, str) or ":" not in prior:
        raise InputError(f"prior attribute must look like 'kind:a,b', got {prior!r}")
    kind, _, rest = prior.partition(":")
    try:
        vals = tuple(float(v) for v in rest.split(",") if v.strip())
    except ValueError:
        raise InputError(f"prior attribute {prior!r}: numbers after ':' must be comma-separated floats") from None
    return kind.strip().lower(), vals


def validate_simset(ds, path=None) -> xr.Dataset:
    """Check that ``ds`` is a well-formed SimulationSet and return it.

    Checks: an :class:`xarray.Dataset` with a ``draw`` dimension; every variable in
    :data:`VARIABLES` present, 1-D along ``draw`` and finite; ``mu > 0``; ``flux_jyhz >= 0``;
    the attributes in :data:`ATTRIBUTES` present; ``z_source > 0``; inclinations in [0, 90] deg, R_c and
    r_d > 0; and, for a file (``path`` given) that carries one, its checksum (:data:`CHECKSUM_ATTR`, :func:`data_checksum`).

    Raises :class:`~hilens_infer.errors.FileFormatError` naming ``path`` when given, else
    :class:`~hilens_infer.errors.InputError`; the message names the missing or bad variable.
    """
    if not isinstance(ds, xr.Dataset):
        raise _fail(path, f"expected an xarray.Dataset, got {type(ds).__name__}")
    if DRAW_DIM not in ds.dims:
        raise _fail(path, f"missing dimension {DRAW_DIM!r} (dims are {tuple(ds.dims)})")
    if ds.sizes[DRAW_DIM] == 0:
        raise _fail(path, "the SimulationSet has no draws")
    for name in VARIABLES:
        if name not in ds.data_vars:
            raise _fail(path, f"missing variable {name!r} (a SimulationSet needs {', '.join(VARIABLES)})")
        v = ds[name]
        if v.dims != (DRAW_DIM,):
            raise _fail(path, f"variable {name!r} must have dims ('draw',), got {v.dims}")
        a = np.asarray(v.values, dtype=float)
        if not np.all(np.isfinite(a)):
            n = int(a.size - np.count_nonzero(np.isfinite(a)))
            raise _fail(path, f"variable {name!r} has {n} non-finite value(s)")
    if np.any(np.asarray(ds["mu"].values) <= 0):
        raise _fail(path, "variable 'mu' must be > 0 everywhere")
    if np.any(np.asarray(ds["flux_jyhz"].values) < 0):
        raise _fail(path, "variable 'flux_jyhz' must be >= 0 everywhere")
    for name in OPTIONAL_VARIABLES:
        if name in ds.data_vars and ds[name].dims != (DRAW_DIM,):
            raise _fail(path, f"variable {name!r} must have dims ('draw',), got {ds[name].dims}")
    for name in ATTRIBUTES:
        if name not in ds.attrs:
            raise _fail(path, f"missing attribute {name!r} (a SimulationSet needs {', '.join(ATTRIBUTES)})")
    try:
        zs = float(ds.attrs["z_source"])
    except (TypeError, ValueError):
        raise _fail(path, f"attribute 'z_source' must be a number, got {ds.attrs['z_source']!r}") from None
    if not np.isfinite(zs) or zs <= 0:
        raise _fail(path, f"attribute 'z_source' must be finite and > 0, got {zs!r}")
    for name, lo, hi in (("inc_deg", 0.0, 90.0), ("r_c", 0.0, None), ("r_d_kpc", 0.0, None)):
        a = np.asarray(ds[name].values, dtype=float)
        if np.any(a < lo) or (hi is not None and np.any(a > hi)) or (hi is None and np.any(a <= lo)):
            rng = f"[{lo:g}, {hi:g}]" if hi is not None else f"> {lo:g}"
            raise _fail(path, f"variable {name!r} must lie in {rng} everywhere")
    # files only: an in-memory Dataset may be a legitimate subset (isel) of a checked chunk
    if path is not None and CHECKSUM_ATTR in ds.attrs and str(ds.attrs[CHECKSUM_ATTR]) != data_checksum(ds):
        raise _fail(path, f"checksum mismatch ({CHECKSUM_ATTR}): the chunk was changed after it was written, or is "
                          f"damaged; delete it and rerun with --resume")
    return ds


#: attribute holding the SHA-256 of a chunk's numbers and provenance (:func:`data_checksum`), written by
#: ``simulate``'s chunk writer and checked by :func:`validate_simset` when present
CHECKSUM_ATTR = "data_sha256"
#: attributes left out of the checksum (added when chunks are combined)
_UNHASHED_ATTRS = (CHECKSUM_ATTR, "n_chunks")


def _canonical(v):
    if isinstance(v, (str, bytes)):
        return v.decode() if isinstance(v, bytes) else v
    a = np.asarray(v)
    if a.dtype.kind in "iub":
        return [int(x) for x in a.ravel()]
    if a.dtype.kind == "f":
        return [repr(float(x)) for x in a.ravel()]
    return str(v)


def data_checksum(ds: xr.Dataset) -> str:
    """SHA-256 over every data variable (as float64, in name order), the ``draw`` coordinate and every attribute
    but the checksum itself: any change to a written chunk, in a number or its provenance, changes it."""
    h = hashlib.sha256()
    for name in sorted(ds.data_vars):
        h.update(name.encode())
        h.update(np.ascontiguousarray(np.asarray(ds[name].values, dtype=np.float64)).tobytes())
    if DRAW_DIM in ds.coords:
        h.update(np.ascontiguousarray(np.asarray(ds[DRAW_DIM].values, dtype=np.float64)).tobytes())
    attrs = {str(k): _canonical(v) for k, v in ds.attrs.items() if k not in _UNHASHED_ATTRS}
    h.update(json.dumps(attrs, sort_keys=True).encode())
    return h.hexdigest()


#: file names of SimulationSet chunks: ``<source>__<lens tag>__cNNNN.nc``
CHUNK_NAME_RE = re.compile(r"^(?P<src>.+?)__(?P<tag>.+)__c(?P<k>\d+)\.nc$")


def find_chunk_files(directory) -> dict:
    """Chunk files in ``directory`` grouped by (source, lens tag): ``{(source, tag): [paths sorted by chunk]}``."""
    out: dict = {}
    for p in sorted(Path(directory).glob("*__*__c*.nc")):
        m = CHUNK_NAME_RE.match(p.name)
        if m:
            out.setdefault((m["src"], m["tag"]), []).append((int(m["k"]), p))
    return {k: [p for _, p in sorted(v)] for k, v in out.items()}


def expand_simset_paths(paths) -> list:
    """Paths with every folder replaced by its chunk files (one (source, lens model) per folder, else
    :class:`InputError` listing what it holds); Datasets and files are kept as they are."""
    if isinstance(paths, (str, Path, xr.Dataset)):
        paths = [paths]
    out = []
    for p in paths:
        if isinstance(p, (str, Path)) and Path(p).is_dir():
            groups = find_chunk_files(p)
            if not groups:
                raise FileFormatError(p, "folder holds no SimulationSet chunk files (<source>__<lens>__cNNNN.nc)")
            if len(groups) > 1:
                names = ", ".join(f"{s}__{t}" for s, t in groups)
                raise InputError(f"{p}: the folder holds the ensembles of {len(groups)} (source, lens model) pairs "
                                 f"({names}); give one pair's files, e.g. {p}/{next(iter(groups))[0]}__"
                                 f"{next(iter(groups))[1]}__c*.nc")
            out.extend(next(iter(groups.values())))
        else:
            out.append(p)
    return out


class DuplicateChunkWarning(UserWarning):
    """The same SimulationSet chunk was given more than once (a repeated glob, a copy): it is read once."""


def _chunk_identity(d: xr.Dataset):
    """What identifies a chunk's draws: its configuration hash, chunk index and realisation slot (as ``simulate``
    writes them: the seed and every setting are in the hash), else its data checksum; None when neither is
    recorded (an in-memory Dataset)."""
    a = d.attrs
    if "config_hash" in a and "chunk" in a:
        return ("config", str(a["config_hash"]), int(a["chunk"]), int(a.get("realisation_slot", 0)))
    if CHECKSUM_ATTR in a:
        return ("sha256", str(a[CHECKSUM_ATTR]))
    return None


def _drop_duplicate_chunks(dsets: list, names: list) -> list:
    """``dsets`` with every chunk that repeats an earlier one (:func:`_chunk_identity`) left out, and a
    :class:`DuplicateChunkWarning` naming both: fitting both copies would count the same draws twice."""
    seen: dict = {}
    out, dropped = [], []
    for d, name in zip(dsets, names):
        key = _chunk_identity(d)
        if key is not None and key in seen:
            dropped.append(f"{name} (the same draws as {seen[key]})")
            continue
        if key is not None:
            seen[key] = name
        out.append(d)
    if dropped:
        warnings.warn(DuplicateChunkWarning(
            f"{len(dropped)} SimulationSet chunk(s) given more than once, read once: " + "; ".join(dropped[:5])
            + (f"; ... {len(dropped) - 5} more" if len(dropped) > 5 else "")), stacklevel=3)
    return out


def open_simsets(paths: Sequence | str | Path | xr.Dataset) -> xr.Dataset:
    """Open and validate SimulationSet chunks (netCDF paths or Datasets) and concatenate them along ``draw``.

    All chunks must belong to one source and one lens model (same ``source``, ``lens_model``
    and ``z_source`` attributes), else :class:`~hilens_infer.errors.InputError`. The result
    keeps the first chunk's attributes, with ``seed`` replaced by the comma-separated seeds of
    all chunks when they differ, and ``n_chunks`` added. Chunks drawn with different ``prior``
    attributes are refused (the emulator needs one known design). A chunk given twice (the same file, or a copy:
    same configuration hash and chunk index, else same data checksum) is read once, with a
    :class:`DuplicateChunkWarning`.
    """
    paths = expand_simset_paths(paths)
    if not paths:
        raise InputError("open_simsets: no SimulationSet given")
    dsets = []
    for p in paths:
        if isinstance(p, xr.Dataset):
            dsets.append(validate_simset(p))
            continue
        pth = Path(p)
        if not pth.is_file():
            raise FileFormatError(pth, "SimulationSet file not found")
        try:
            d = xr.load_dataset(pth)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a format error
            raise FileFormatError(pth, f"cannot be read as netCDF: {exc}") from exc
        dsets.append(validate_simset(d, path=pth))
    dsets = _drop_duplicate_chunks(dsets, [p if not isinstance(p, xr.Dataset) else f"dataset {i}"
                                          for i, p in enumerate(paths)])
    first = dsets[0]
    for i, d in enumerate(dsets[1:], start=1):
        for key in ("source", "lens_model", "prior"):
            if str(d.attrs[key]) != str(first.attrs[key]):
                raise InputError(
                    f"open_simsets: chunk {i} has {key}={d.attrs[key]!r} but chunk 0 has {first.attrs[key]!r}; "
                    "chunks of one SimulationSet must share source, lens model and prior")
        if not np.isclose(float(d.attrs["z_source"]), float(first.attrs["z_source"]), rtol=0, atol=1e-9):
            raise InputError(f"open_simsets: chunk {i} has z_source={d.attrs['z_source']!r}, chunk 0 "
                             f"{first.attrs['z_source']!r}")
    if len(dsets) == 1:
        out = first.copy()
        out.attrs.pop(CHECKSUM_ATTR, None)          # verified; it describes the file, not what is made of it
        out.attrs["n_chunks"] = 1
        return out
    keep = [v for v in VARIABLES + OPTIONAL_VARIABLES if all(v in d.data_vars for d in dsets)]
    out = xr.concat([d[keep] for d in dsets], dim=DRAW_DIM, combine_attrs="override")
    out = out.assign_coords({DRAW_DIM: np.arange(out.sizes[DRAW_DIM])}) if DRAW_DIM in out.coords else out
    attrs = dict(first.attrs)
    seeds = [str(d.attrs["seed"]) for d in dsets]
    if len(set(seeds)) > 1:
        attrs["seed"] = ",".join(seeds)
    attrs["n_chunks"] = len(dsets)
    attrs.pop(CHECKSUM_ATTR, None)
    out.attrs = attrs
    return out


# ---------------------------------------------------------------------------------------------
# synthetic ensembles (tests only: no ray tracing, no physics beyond plausible shapes)
# ---------------------------------------------------------------------------------------------

def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass(frozen=True)
class SyntheticMuModel:
    """A known, smooth-in-mass, skewed and bimodal p(log10 mu | log10 M_HI) for FAKE ensembles.

    log10 mu given x = log10 M_HI [Msun] is a two-part mixture (made up; it mimics what
    ray-traced HI disks show, METHOD.md "Per-source simulation ensembles"):

    * main part, weight 1 - p2(x): skew-normal (Azzalini 1985) with location
      ``base + slope (x - pivot)`` [dex], scale ``softplus`` of ``width0 - width_slope (x - pivot)``
      (floored at ``width_min``) [dex] and shape ``alpha`` (> 0: tail towards high mu);
      the mean log mu falls with mass: big disks average over the caustic;
    * a high-mu mode for small disks, weight p2(x) = ``amp2 * sigmoid(-(x - x2) / dx2)``, a
      Gaussian ``offset2`` dex above the main location with width ``width2`` [dex].

    All methods are NumPy (exact density, CDF and quantiles for checks) except :meth:`sample`.
    """

    base: float = 0.45
    slope: float = -0.12
    pivot: float = 9.5
    width0: float = 0.10
    width_slope: float = 0.03
    width_min: float = 0.04
    alpha: float = 4.0
    amp2: float = 0.3
    x2: float = 9.3
    dx2: float = 0.25
    offset2: float = 0.5
    width2: float = 0.06

    def params(self, log_mhi):
        """Parameters at ``log_mhi``: (loc1, scale1, alpha, p2, loc2, scale2), all in dex except p2, alpha."""
        x = np.asarray(log_mhi, dtype=float)
        loc1 = self.base + self.slope * (x - self.pivot)
        raw = self.width0 - self.width_slope * (x - self.pivot) - self.width_min
        scale1 = self.width_min + 0.05 * _softplus(raw / 0.05)
        p2 = self.amp2 * _sigmoid(-(x - self.x2) / self.dx2)
        loc2 = loc1 + self.offset2
        return loc1, scale1, self.alpha, p2, loc2, np.full_like(x, self.width2)

    def pdf(self, log_mu, log_mhi):
        """Density of log10 mu [1/dex] at ``log_mhi`` [log10 Msun]."""
        loc1, s1, a, p2, loc2, s2 = self.params(log_mhi)
        y = np.asarray(log_mu, dtype=float)
        return (1 - p2) * _stats.skewnorm.pdf(y, a, loc1, s1) + p2 * _stats.norm.pdf(y, loc2, s2)

    def cdf(self, log_mu, log_mhi):
        """CDF of log10 mu at ``log_mhi`` [log10 Msun]."""
        loc1, s1, a, p2, loc2, s2 = self.params(log_mhi)
        y = np.asarray(log_mu, dtype=float)
        return (1 - p2) * _stats.skewnorm.cdf(y, a, loc1, s1) + p2 * _stats.norm.cdf(y, loc2, s2)

    def ppf(self, q, log_mhi):
        """Quantile(s) ``q`` of log10 mu at a scalar ``log_mhi`` [log10 Msun] (bracketed root finding)."""
        from scipy.optimize import brentq
        x = float(log_mhi)
        out = []
        for qq in np.atleast_1d(q):
            out.append(brentq(lambda y: float(self.cdf(y, x)) - qq, -3.0, 5.0, xtol=1e-10))
        return np.asarray(out) if np.ndim(q) else out[0]

    def sample(self, key, log_mhi):
        """One log10 mu draw per element of ``log_mhi`` (JAX PRNG ``key``)."""
        x = np.asarray(log_mhi, dtype=float)
        loc1, s1, a, p2, loc2, s2 = self.params(x)
        k0, k1, k2, k3 = jax.random.split(key, 4)
        delta = a / np.sqrt(1 + a * a)
        u0 = np.abs(np.asarray(jax.random.normal(k0, x.shape)))
        u1 = np.asarray(jax.random.normal(k1, x.shape))
        # skew-normal by the Azzalini (1985) representation: delta |U0| + sqrt(1 - delta^2) U1
        y1 = loc1 + s1 * (delta * u0 + np.sqrt(1 - delta * delta) * u1)
        y2 = loc2 + s2 * np.asarray(jax.random.normal(k2, x.shape))
        pick2 = np.asarray(jax.random.uniform(k3, x.shape)) < p2
        return np.where(pick2, y2, y1)


def synthetic_simset(key, n: int, log_mhi_range=(8.0, 11.0), mu_fn: Callable | SyntheticMuModel | None = None, *,
                     source: str = "synthetic-source", lens_model: str = "synthetic-lens", z_source: float = 0.5,
                     seed: int | None = None, cosmology: Cosmology | None = None,
                     n_realisations: int | None = None) -> xr.Dataset:
    """A FAKE SimulationSet of ``n`` draws with log10 M_HI uniform on ``log_mhi_range`` [log10 Msun].

    Nuisance parameters follow METHOD.md "Per-source simulation ensembles": PA uniform on
    [0, 180) deg, inclination with density sin(i) on [0, 90] deg, ln R_c ~ Normal(-0.1, 0.3).
    ``r_d_kpc`` is a rough stand-in: D_HI from Wang et al. 2016 (log10 D_HI/kpc =
    0.506 log10 M_HI - 3.293) and r_d = D_HI / 7 (not the Obreschkow root; fake data only).
    log10 mu comes from ``mu_fn``: a :class:`SyntheticMuModel` (default ``SyntheticMuModel()``)
    or any callable ``mu_fn(key, log_mhi) -> log10 mu`` (same shape). The flux is
    S_HI = mu M_HI / (49.7 D_L^2) [Jy Hz] (METHOD.md "Forward model").

    ``key`` is a JAX PRNG key; the same key gives the same Dataset.
    """
    n = int(n)
    if n <= 0:
        raise InputError(f"n must be a positive number of draws, got {n}")
    lo, hi = float(log_mhi_range[0]), float(log_mhi_range[1])
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise InputError(f"log_mhi_range must be (lo, hi) with lo < hi, got {log_mhi_range!r}")
    cosmo = cosmology or default_cosmology()
    if mu_fn is None:
        mu_fn = SyntheticMuModel()
    kx, kmu, kpa, kinc, krc, kre = jax.random.split(key, 6)
    log_mhi = np.asarray(jax.random.uniform(kx, (n,), minval=lo, maxval=hi), dtype=float)
    if isinstance(mu_fn, SyntheticMuModel):
        log_mu = mu_fn.sample(kmu, log_mhi)
    else:
        log_mu = np.asarray(mu_fn(kmu, log_mhi), dtype=float)
        if log_mu.shape != log_mhi.shape:
            raise InputError(f"mu_fn must return one log10 mu per draw, shape {log_mhi.shape}, got {log_mu.shape}")
    mu = 10.0 ** log_mu
    pa = np.asarray(jax.random.uniform(kpa, (n,), minval=0.0, maxval=180.0))
    # density sin(i) on [0, pi/2]: cos(i) uniform on [0, 1]
    inc = np.degrees(np.arccos(np.asarray(jax.random.uniform(kinc, (n,)))))
    r_c = np.exp(-0.1 + 0.3 * np.asarray(jax.random.normal(krc, (n,))))
    d_hi = 10.0 ** (0.506 * log_mhi - 3.293)
    r_d = d_hi / 7.0
    flux = cosmo.hi_flux_jyhz(log_mhi, mu, z_source)
    data = {
        "log_mhi": (DRAW_DIM, log_mhi, {"units": "log10 Msun"}),
        "r_c": (DRAW_DIM, r_c, {"units": "1"}),
        "inc_deg": (DRAW_DIM, inc, {"units": "deg"}),
        "pa_deg": (DRAW_DIM, pa, {"units": "deg"}),
        "r_d_kpc": (DRAW_DIM, r_d, {"units": "kpc"}),
        "mu": (DRAW_DIM, mu, {"units": "1"}),
        "flux_jyhz": (DRAW_DIM, np.asarray(flux, dtype=float), {"units": "Jy Hz"}),
    }
    if n_realisations:
        data["realisation"] = (DRAW_DIM, np.asarray(
            jax.random.randint(kre, (n,), 0, int(n_realisations))), {})
    attrs = {
        "source": source, "z_source": float(z_source), "lens_model": lens_model,
        "prior": f"uniform:{lo:g},{hi:g}",
        "seed": int(seed) if seed is not None else -1,
        "hilens_version": __version__, "synthetic": 1,
        "grid": "none (synthetic ensemble, no ray tracing)",
    }
    return xr.Dataset(data, attrs=attrs)
