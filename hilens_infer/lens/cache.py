"""Disk cache of deflection fields evaluated on regular grids.

Evaluating a cluster model (hundreds of dPIE potentials) on a fine grid takes seconds to
minutes; the same grid of the same model is needed again and again (exports, figures, ray
tracing of many sources). :func:`cached_deflection_grid` evaluates a model's deflection on the
grid ``x_arcsec_1d`` x ``y_arcsec_1d`` once, in chunks, and keeps the arrays on disk.

Key
---
SHA-256 (hex) of a canonical JSON description (sorted keys, floats written with ``repr``, which
round-trips float64 exactly) of

* the model: :func:`~hilens_infer.lens.base.model_fingerprint` -- the model's own ``fingerprint()``
  (``LenstoolModel``, ``LenstoolPlane``, ``ParametricLens``: profile parameters, frame, cosmology, planes;
  :class:`~hilens_infer.lens.deflection_map.DeflectionMapLens`: the SHA-256 of its arrays;
  :class:`~hilens_infer.lens.multiplane.MultiPlaneLens`: its planes);
* what is evaluated: the D_LS/D_S = 1 deflection of a single-plane model, or, for a model with
  several lens planes, the effective deflection (theta - beta) / (D_LS/D_S)_main for one
  ``z_source`` with the cosmology of the distance ratios (:func:`cosmology_fingerprint`);
* the grid: the exact float64 bytes of both axes (SHA-256), their lengths;
* :data:`CACHE_FORMAT` and :data:`EVALUATION_VERSION` (bump the latter when the numbers a model
  evaluates to change, e.g. a kernel fix, so that old files are no longer found).

Files and trust
---------------
``<cache_dir>/<key>.npz`` (uncompressed NumPy archive: ``ax``, ``ay`` (ny, nx) arcsec, the grid
axes ``x``, ``y``, the ``key`` and the JSON ``description``). ``cache_dir`` is the argument, else
``settings.cache_root()`` (``$HILENS_CACHE``, else ``~/.cache/hilens``). Files are written atomically (a temporary file in the
same directory, flushed and ``os.replace``-d onto the final name), so a reader never sees a half
written file. A file that cannot be read, or whose stored key, grid, shapes or finiteness do not
match, is recomputed and overwritten -- never trusted. A cache directory that cannot be written
only gives a warning: the result is returned all the same.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import weakref
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..settings import cache_root
from .base import canonical_form, cosmology_fingerprint, model_cosmology, model_fingerprint

__all__ = ["CACHE_FORMAT", "EVALUATION_VERSION", "cosmology_fingerprint",
           "model_fingerprint", "model_hash", "grid_cache_key", "cached_deflection_grid", "evaluate_deflection_grid",
           "is_multiplane"]

#: layout of the .npz files (bump when the stored arrays change)
CACHE_FORMAT = 1
#: version of the numbers the models evaluate to (bump when a kernel changes its results)
EVALUATION_VERSION = 1
#: points per model evaluation (bounds memory: ~ a few hundred bytes per point in the kernels)
DEFAULT_CHUNK_POINTS = 1 << 18


# ---------------------------------------------------------------------------------------------
# canonical descriptions
# ---------------------------------------------------------------------------------------------
def is_multiplane(model) -> bool:
    """True for a model with more than one lens plane (``len(model.planes) > 1``)."""
    return len(getattr(model, "planes", ()) or ()) > 1


def _canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def model_hash(model) -> str:
    """SHA-256 (hex) of the canonical JSON of :func:`model_fingerprint` (stable across sessions)."""
    return hashlib.sha256(_canonical_json(model_fingerprint(model)).encode()).hexdigest()


_HASH_MEMO: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_HASH_MEMO_BY_ID: dict = {}


def model_hash_memo(model) -> str | None:
    """:func:`model_hash` of ``model``, memoised per object (hashing a 1500^2 map pair takes ~50 ms); None for a
    model without a fingerprint. Lens models are immutable, so the memo cannot go stale."""
    try:
        hit = _HASH_MEMO.get(model)
    except TypeError:  # not weak-referenceable: memo by id, checked by identity
        ent = _HASH_MEMO_BY_ID.get(id(model))
        hit = ent[1] if ent is not None and ent[0] is model else None
    if hit is not None:
        return hit or None
    try:
        h = model_hash(model)
    except (InputError, TypeError, AttributeError):
        h = ""
    try:
        _HASH_MEMO[model] = h
    except TypeError:
        _HASH_MEMO_BY_ID[id(model)] = (model, h)
    return h or None


def _axis(name, v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim != 1 or a.size < 1:
        raise InputError(f"{name} must be a non-empty 1-D array of positions (arcsec), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite (arcsec)")
    return np.ascontiguousarray(a)


def _effective_cosmology(model, cosmology):
    return cosmology or model_cosmology(model, fallback=default_cosmology())   # the model's own, else Planck 2015


def _description(model, x, y, z_source, cosmology) -> dict:
    multi = is_multiplane(model)
    if multi and z_source is None:
        raise InputError(_MULTIPLANE_MESSAGE.format(name=getattr(model, "name", "model"),
                                                    z=getattr(model, "z_planes", "?")))
    d = {"format": CACHE_FORMAT, "evaluation": EVALUATION_VERSION, "model": model_fingerprint(model),
         "grid": {"nx": int(x.size), "ny": int(y.size),
                  "x_sha256": hashlib.sha256(x.astype("<f8").tobytes()).hexdigest(),
                  "y_sha256": hashlib.sha256(y.astype("<f8").tobytes()).hexdigest(),
                  "x_range": [float(x[0]), float(x[-1])], "y_range": [float(y[0]), float(y[-1])]}}
    if multi:
        d["quantity"] = "effective deflection (theta - beta) / (D_LS/D_S)_main"
        d["z_source"] = float(z_source)
        d["cosmology"] = cosmology_fingerprint(_effective_cosmology(model, cosmology))
    else:
        d["quantity"] = "deflection D_LS/D_S = 1"
    return d


_MULTIPLANE_MESSAGE = ("{name} has several lens planes (z = {z}): its deflection depends on the source "
                       "redshift, so there is no single D_LS/D_S = 1 map; give z_source to evaluate the "
                       "effective deflection (theta - beta(z_source)) / (D_LS/D_S of the main plane)")


def grid_cache_key(model, x_arcsec_1d, y_arcsec_1d, z_source: float | None = None,
                   cosmology: Cosmology | None = None) -> str:
    """The SHA-256 (hex) cache key of a model's deflection on a grid (module docstring)."""
    x = _axis("x_arcsec_1d", x_arcsec_1d)
    y = _axis("y_arcsec_1d", y_arcsec_1d)
    return hashlib.sha256(_canonical_json(_description(model, x, y, z_source, cosmology)).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------
def evaluate_deflection_grid(model, x_arcsec_1d, y_arcsec_1d, z_source: float | None = None,
                             cosmology: Cosmology | None = None, chunk_points: int = DEFAULT_CHUNK_POINTS):
    """Deflection (East, North; arcsec, D_LS/D_S = 1) on the grid, no cache: arrays (ny, nx).

    Row j, column i is the point (x[i], y[j]) (frame offsets, arcsec). Single-plane models:
    ``model.deflection_arcsec``; models with several planes: ``model.effective_deflection_arcsec``
    for ``z_source`` (required) with ``cosmology`` (default: the model's own, else Planck 2015).
    Evaluated in chunks of ``chunk_points`` points, the last one padded to the same shape (one
    compilation). Non-finite values raise :class:`InputError`.
    """
    x = _axis("x_arcsec_1d", x_arcsec_1d)
    y = _axis("y_arcsec_1d", y_arcsec_1d)
    multi = is_multiplane(model)
    if multi and z_source is None:
        raise InputError(_MULTIPLANE_MESSAGE.format(name=getattr(model, "name", "model"),
                                                    z=getattr(model, "z_planes", "?")))
    cosmo = _effective_cosmology(model, cosmology) if multi else None
    nx, ny = x.size, y.size
    n = nx * ny
    chunk = int(max(1, min(int(chunk_points), n)))
    ax = np.empty(n)
    ay = np.empty(n)
    for s in range(0, n, chunk):
        idx = np.arange(s, s + chunk)
        idx = np.minimum(idx, n - 1)               # pad with the last point (fixed shape)
        xs = jnp.asarray(x[idx % nx])
        ys = jnp.asarray(y[idx // nx])
        if multi:
            a, b = model.effective_deflection_arcsec(xs, ys, float(z_source), cosmo)
        else:
            a, b = model.deflection_arcsec(xs, ys)
        m = min(chunk, n - s)
        ax[s:s + m] = np.asarray(a)[:m]
        ay[s:s + m] = np.asarray(b)[:m]
    if not (np.all(np.isfinite(ax)) and np.all(np.isfinite(ay))):
        bad = int(np.count_nonzero(~np.isfinite(ax)) + np.count_nonzero(~np.isfinite(ay)))
        raise InputError(f"model '{getattr(model, 'name', '?')}' returned {bad} non-finite deflection value(s) "
                         f"on the grid")
    return ax.reshape(ny, nx), ay.reshape(ny, nx)


def _load(path: Path, key: str, x: np.ndarray, y: np.ndarray):
    """The cached (ax, ay) if the file is complete and matches exactly, else None (never raises)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            if not (np.array_equal(f["x"], x) and np.array_equal(f["y"], y)):
                return None
            ax = np.array(f["ax"], dtype=np.float64)
            ay = np.array(f["ay"], dtype=np.float64)
    except Exception:     # truncated, corrupt, not an npz, missing arrays, unreadable: recompute
        return None
    if ax.shape != (y.size, x.size) or ay.shape != ax.shape:
        return None
    if not (np.all(np.isfinite(ax)) and np.all(np.isfinite(ay))):
        return None
    return ax, ay


def write_npz_atomic(path: Path, **arrays) -> None:
    """``np.savez`` of ``arrays`` to ``path`` atomically: a temporary file in the same folder, flushed to disk, then
    ``os.replace``-d onto the name, so a reader never sees a half-written file. Raises OSError (the temporary file
    removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=f".{path.stem[:16]}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _store(path: Path, key: str, x, y, ax, ay, description: dict) -> bool:
    """Write atomically (:func:`write_npz_atomic`); False (and a warning) on failure."""
    try:
        write_npz_atomic(path, ax=ax, ay=ay, x=x, y=y, key=np.str_(key),
                         description=np.str_(_canonical_json(description)))
        return True
    except OSError as exc:
        warnings.warn(f"deflection cache: could not write {path} ({exc}); result not cached", stacklevel=3)
        return False


def cached_deflection_grid(model, x_arcsec_1d, y_arcsec_1d, cache_dir=None, z_source: float | None = None,
                           cosmology: Cosmology | None = None, chunk_points: int = DEFAULT_CHUNK_POINTS,
                           return_info: bool = False):
    """A model's deflection on a regular grid, from the disk cache when present (module docstring).

    Parameters
    ----------
    model:
        A lens model with a fingerprint (``LenstoolModel``, ``ParametricLens``, ``DeflectionMapLens``,
        ``MultiPlaneLens``; see :func:`model_fingerprint`).
    x_arcsec_1d, y_arcsec_1d:
        Grid axes, frame offsets in arcsec (x East, y North); the grid is their outer product.
    cache_dir:
        Directory of the cache files (default :func:`hilens_infer.settings.cache_root`).
    z_source:
        Source redshift; required for models with several lens planes (the effective deflection
        for that redshift, part of the key), ignored otherwise (the D_LS/D_S = 1 deflection does
        not depend on it).
    cosmology:
        Cosmology of the multi-plane distance ratios (default: the model's own, else Planck 2015).
    chunk_points:
        Points per model evaluation (memory bound).
    return_info:
        Also return a dict: ``hit`` (served from disk), ``path``, ``key``, ``seconds``, ``stored``.

    Returns
    -------
    (ax, ay) NumPy arrays of shape (ny, nx), arcsec (East, North), D_LS/D_S = 1 (row j = y[j]);
    plus the info dict with ``return_info``.
    """
    t0 = time.perf_counter()
    x = _axis("x_arcsec_1d", x_arcsec_1d)
    y = _axis("y_arcsec_1d", y_arcsec_1d)
    desc = _description(model, x, y, z_source, cosmology)
    key = hashlib.sha256(_canonical_json(desc).encode()).hexdigest()
    d = Path(cache_dir).expanduser() if cache_dir is not None else cache_root()
    path = d / f"{key}.npz"
    got = _load(path, key, x, y) if path.exists() else None
    if got is not None:
        info = {"hit": True, "path": path, "key": key, "seconds": time.perf_counter() - t0, "stored": True}
        return (got + (info,)) if return_info else got
    ax, ay = evaluate_deflection_grid(model, x, y, z_source=z_source if is_multiplane(model) else None,
                                      cosmology=cosmology, chunk_points=chunk_points)
    stored = _store(path, key, x, y, ax, ay, desc)
    info = {"hit": False, "path": path, "key": key, "seconds": time.perf_counter() - t0, "stored": stored}
    return (ax, ay, info) if return_info else (ax, ay)
