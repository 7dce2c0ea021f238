"""JAX compilation: the persistent compilation cache (on by default) and a compile counter.

Persistent cache. XLA compiles every jitted kernel once per process (tens to hundreds of ms each); JAX can
store the compiled executables on disk and reuse them in later processes. :func:`enable_persistent_cache`
runs when ``hilens_infer`` is imported, so CLI calls, notebooks and Dask workers (which import the package)
share one cache. Its folder, in order:

* ``$HILENS_JAX_CACHE_DIR`` (relocates the compilation cache alone);
* ``$HILENS_CACHE/jax`` (``HILENS_CACHE`` is the package's cache root, also used by ``lens/cache.py``);
* ``~/.cache/hilens/jax``.

``HILENS_JAX_CACHE=0`` (or ``off``/``false``/``no``) turns it off. A folder or cache the user set in JAX itself
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left as it is. A folder that cannot be created or written only
warns (the package then compiles in memory as JAX always does). Every kernel is cached, however fast its
compile (``jax_persistent_cache_min_compile_time_secs = 0``): ours take 0.02-0.5 s each and are many. The folder
is not size-capped (JAX's cap needs the ``filelock`` package, not a dependency): ~5 MB for a simulation's
kernels, tens of MB after many versions and lens shapes; deleting it is always safe.

Compile counter. :func:`compile_stats` returns running totals of XLA compilations in this process (and their
seconds: tracing, lowering to MLIR and the backend compile, or the persistent-cache read that replaces it),
from ``jax.monitoring`` events; the benchmarks and tests take differences of two snapshots.
"""
from __future__ import annotations

import os
import threading
import uuid
import warnings
from pathlib import Path

import jax

_OFF = ("0", "off", "false", "no")
_STATE = {"dir": None, "reason": "not initialised"}

_LOCK = threading.Lock()
_STATS = {"backend_compiles": 0, "cache_hits": 0, "compile_s": 0.0, "trace_s": 0.0, "lower_s": 0.0}
_LISTENING = False


def default_jax_cache_dir() -> Path:
    """Folder of the persistent compilation cache: ``$HILENS_JAX_CACHE_DIR``, else ``$HILENS_CACHE/jax``, else
    ``~/.cache/hilens/jax``."""
    env = os.environ.get("HILENS_JAX_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    root = os.environ.get("HILENS_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "hilens") / "jax"


def enable_persistent_cache(path=None) -> Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`default_jax_cache_dir`); returns the
    folder used, or None when it is off (``HILENS_JAX_CACHE=0``), set by the user in JAX already (then that folder
    is returned), or not writable (a warning says why)."""
    if path is None and os.environ.get("HILENS_JAX_CACHE", "1").strip().lower() in _OFF:
        _STATE.update(dir=None, reason="HILENS_JAX_CACHE is off")
        return None
    user = jax.config.jax_compilation_cache_dir
    if path is None and user:
        _STATE.update(dir=Path(user), reason="set by the user in JAX")
        return Path(user)
    d = Path(path).expanduser() if path is not None else default_jax_cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        warnings.warn(f"hilens_infer: the JAX compilation cache folder {d} cannot be written ({exc}); kernels are "
                      f"compiled in every process. Set HILENS_JAX_CACHE_DIR to a writable folder, or "
                      f"HILENS_JAX_CACHE=0 to silence this", RuntimeWarning, stacklevel=2)
        _STATE.update(dir=None, reason=f"not writable: {exc}")
        return None
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _STATE.update(dir=d, reason="enabled")
    return d


def persistent_cache_status() -> dict:
    """``{"dir": folder or None, "reason": why}`` of the persistent compilation cache in this process."""
    return dict(_STATE)


def _on_duration(event: str, duration: float, **_kw) -> None:
    key = {"/jax/core/compile/backend_compile_duration": "compile_s",
           "/jax/core/compile/jaxpr_trace_duration": "trace_s",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s"}.get(event)
    if key is not None:
        with _LOCK:
            _STATS[key] += float(duration)
            if key == "compile_s":
                _STATS["backend_compiles"] += 1


def _on_event(event: str, **_kw) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        with _LOCK:
            _STATS["cache_hits"] += 1


def listen() -> None:
    """Register the ``jax.monitoring`` listeners behind :func:`compile_stats` (once per process)."""
    global _LISTENING
    if not _LISTENING:
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _LISTENING = True


def compile_stats() -> dict:
    """Running totals of this process: ``compiles`` (XLA compilations run), ``cache_hits`` (executables read from
    the persistent cache instead), ``compile_s`` (seconds of tracing + lowering + compiling or cache reads)."""
    with _LOCK:
        s = dict(_STATS)
    return {"compiles": s["backend_compiles"] - s["cache_hits"], "cache_hits": s["cache_hits"],
            "compile_s": s["compile_s"] + s["trace_s"] + s["lower_s"]}


# ---- kernels stored traced -------------------------------------------------------------------------------------
_STORED: dict = {}
_STORED_LOCK = threading.Lock()
_SOURCE_HASH: list = []


def _source_hash() -> str:
    """SHA-256 of every .py file of the package (the kernels' code and everything they import from it)."""
    if not _SOURCE_HASH:
        import hashlib

        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _SOURCE_HASH.append(h.hexdigest())
    return _SOURCE_HASH[0]


def stored_kernel(name: str, fn, *example_args):
    """``fn`` (a jitted function of fixed-shape arrays) for arguments shaped like ``example_args``, served through a
    ``jax.export`` serialization kept in the compilation cache's folder (``exported/``).

    Why: a warm persistent cache still makes JAX trace and lower the Python of every kernel to form the cache key
    (0.2-0.3 s per kernel, under the GIL, so it cannot overlap other work); a deserialized export needs neither,
    and its compile is then a cache read. The first process exports (the trace jit would do anyway), writes the
    file atomically and calls the export, so both processes run the same program. Keyed by ``name``, the package's
    source hash, the JAX version, backend and x64 flag, and the arguments' shapes and dtypes. Falls back to ``fn``
    itself when the cache is off, ``flatbuffers`` (JAX's serialization) is missing, or anything fails."""
    import hashlib
    import json

    import numpy as np

    sig = tuple((tuple(np.shape(a)), str(getattr(a, "dtype", np.asarray(a).dtype))) for a in example_args)
    memo = (name, sig)
    hit = _STORED.get(memo)
    if hit is not None:
        return hit
    with _STORED_LOCK:
        hit = _STORED.get(memo)
        if hit is not None:
            return hit
        out = fn
        d = _STATE.get("dir")
        if d is not None:
            try:
                from jax import export

                desc = {"name": name, "source": _source_hash(), "jax": jax.__version__,
                        "backend": jax.default_backend(), "x64": bool(jax.config.jax_enable_x64), "args": [list(s) for s in sig]}
                key = hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()
                path = Path(d) / "exported" / f"{name}-{key[:32]}.bin"
                exp = None
                if path.exists():
                    try:
                        exp = export.deserialize(bytearray(path.read_bytes()))
                    except Exception:  # noqa: BLE001 -- a damaged file is exported again
                        exp = None
                if exp is None:
                    exp = export.export(fn)(*example_args)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}")
                    tmp.write_bytes(exp.serialize())
                    os.replace(tmp, path)
                out = jax.jit(exp.call)
            except Exception:  # noqa: BLE001 -- no flatbuffers, an unwritable folder, an export JAX refuses
                out = fn
        _STORED[memo] = out
        return out
