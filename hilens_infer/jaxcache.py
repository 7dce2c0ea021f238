"""JAX compilation: the persistent compilation cache, stored kernels and a compile counter.

Persistent cache. XLA compiles every jitted kernel once per process (tens to hundreds of ms each); JAX can
store the compiled executables on disk and reuse them in later processes. Importing the package does not switch
it on: :func:`enable` does, once per process, and the entry points call it (``hilens``'s ``cli.main``, the
construction of a :class:`~hilens_infer.Magnifier`, each campaign task in its Dask worker). From Python, call
``hilens_infer.jaxcache.enable()`` before the first simulation to share the CLI's cache::

    import hilens_infer.jaxcache
    hilens_infer.jaxcache.enable()      # the folder used, or None (off, or not writable: a warning says why)

Its folder (:func:`hilens_infer.settings.jax_cache_dir`), in order:

* ``$HILENS_JAX_CACHE_DIR`` (relocates the compilation cache alone);
* ``$HILENS_CACHE/jax`` (``HILENS_CACHE`` is the package's cache root, also used by ``lens/cache.py``);
* ``~/.cache/hilens/jax``.

``HILENS_JAX_CACHE=0`` (or ``off``/``false``/``no``) keeps it off. A folder or cache the user set in JAX itself
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left as it is. A folder that cannot be created or written only
warns (the package then compiles in memory as JAX always does). Every kernel is cached, however fast its
compile (``jax_persistent_cache_min_compile_time_secs = 0``): ours take 0.02-0.5 s each and are many. The folder
is not size-capped (JAX's cap needs the ``filelock`` package, not a dependency): ~5 MB for a simulation's
kernels, tens of MB after many versions and lens shapes; deleting it is always safe.

Stored executables. :func:`stored_kernel` keeps a hot kernel's compiled executable in ``<cache>/executables/``
(``jax.experimental.serialize_executable``), keyed by the package's source hash, the machine and whatever the
caller says the program depends on: a later process loads it in ~20 ms, where even a warm JAX cache traces and
lowers the Python again for its key (0.1-0.3 s per kernel, under the GIL; ~5 s for a NUTS runner). Used for the
ray-table evaluator, the deflection-map tracers, the emulator's components kernel, the sampler's NUTS,
prior-predictive and flux-table kernels (``infer/sampler.py``, ``infer/stack.py``) and the population NUTS
(``population/fit.py``; :func:`run_stored` for the NUTS runs), and only while the persistent cache is on
(otherwise the jitted function is used as it is). Each file starts with the SHA-256 of its contents, checked before anything is deserialized: a damaged file
(one bit flipped in its machine code aborts the process when loaded) is deleted and compiled again.

Compile counter. :func:`compile_stats` returns running totals of XLA compilations in this process (and their
seconds: tracing, lowering to MLIR and the backend compile, or the persistent-cache read that replaces it),
from ``jax.monitoring`` events counted from :func:`enable` or the first :func:`compile_stats` call on; the
benchmarks and tests take differences of two snapshots.
"""
from __future__ import annotations

import atexit
import hashlib
import json
import os
import threading
import uuid
import warnings
from collections import OrderedDict
from pathlib import Path

import jax
import numpy as np

from .settings import jax_cache_dir, jax_cache_on

_STATE = {"dir": None, "reason": "not initialised"}

_LOCK = threading.Lock()
_STATS = {"backend_compiles": 0, "cache_hits": 0, "compile_s": 0.0, "trace_s": 0.0, "lower_s": 0.0}
_LISTENING = False
_ENABLED = False


def enable() -> Path | None:
    """Switch on the persistent compilation cache (:func:`enable_persistent_cache` with the folder of the
    environment) and the compile counter, once per process: later calls change nothing. Returns the cache's
    folder, or None when it is off (``HILENS_JAX_CACHE=0``) or not writable."""
    global _ENABLED
    with _LOCK:
        first, _ENABLED = not _ENABLED, True
    if first:
        listen()
        enable_persistent_cache()
    return persistent_cache_status()["dir"]


def enable_persistent_cache(path=None) -> Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`hilens_infer.settings.jax_cache_dir`),
    every call (:func:`enable` is the once-per-process switch of the entry points); returns the
    folder used, or None when it is off (``HILENS_JAX_CACHE=0``), set by the user in JAX already (then that folder
    is returned), or not writable (a warning says why)."""
    if path is None and not jax_cache_on():
        _STATE.update(dir=None, reason="HILENS_JAX_CACHE is off")
        return None
    user = jax.config.jax_compilation_cache_dir
    if path is None and user:
        _STATE.update(dir=Path(user), reason="set by the user in JAX")
        return Path(user)
    d = Path(path).expanduser() if path is not None else jax_cache_dir()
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
    the persistent cache instead), ``compile_s`` (seconds of tracing + lowering + compiling or cache reads),
    counted from the first call of this or :func:`enable` on."""
    listen()
    with _LOCK:
        s = dict(_STATS)
    return {"compiles": s["backend_compiles"] - s["cache_hits"], "cache_hits": s["cache_hits"],
            "compile_s": s["compile_s"] + s["trace_s"] + s["lower_s"]}


# ---- kernels stored compiled ----------------------------------------------------------------------------------
_STORED: "OrderedDict[tuple, object]" = OrderedDict()
_STORED_LIMIT = 32
_STORED_LOCK = threading.Lock()
_SOURCE_HASH: list = []
_MACHINE: list = []
#: bump when the file layout of a stored executable changes (2: a SHA-256 of the contents heads the file)
_EXECUTABLE_FORMAT = 2
#: a stored executable's file: this magic, the SHA-256 of the rest, then the pickled (description, payload, trees)
_EXEC_MAGIC = b"HILENS-XLA-EXEC-2\n"


def pack_executable(body: bytes) -> bytes:
    """The file bytes of a stored executable: magic, SHA-256 of ``body``, ``body``."""
    return _EXEC_MAGIC + hashlib.sha256(body).digest() + body


def unpack_executable(raw: bytes) -> bytes | None:
    """``body`` of a stored executable's file, or None when the file is not one or its checksum fails: machine
    code with one bit flipped can abort the process when it is loaded (LLVM ``Unable to allocate section
    memory``), so nothing is deserialized before its SHA-256 is checked."""
    n = len(_EXEC_MAGIC)
    if raw[:n] != _EXEC_MAGIC or len(raw) < n + 32:
        return None
    body = raw[n + 32:]
    return body if hashlib.sha256(body).digest() == raw[n:n + 32] else None


def _source_hash() -> str:
    """SHA-256 of every .py file of the package (the kernels' code and everything they import from it)."""
    if not _SOURCE_HASH:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _SOURCE_HASH.append(h.hexdigest())
    return _SOURCE_HASH[0]


def _machine() -> dict:
    """What an XLA executable is compiled for besides its program: JAX and jaxlib versions, backend and its
    platform version, device kind, XLA flags, and on the CPU the processor's model and instruction-set flags (XLA
    compiles for the host's features: a cache folder shared by unlike machines must not mix them)."""
    if not _MACHINE:
        import platform

        import jaxlib

        dev = jax.devices()[0]
        d = {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
             "platform_version": str(getattr(dev.client, "platform_version", "")), "device_kind": dev.device_kind,
             "xla_flags": os.environ.get("XLA_FLAGS", ""), "machine": platform.machine()}
        if d["backend"] == "cpu":
            cpu = ""
            try:
                with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                    cpu = "".join(ln for ln in fh if ln.startswith(("model name", "flags")) or ln.startswith("Features"))
            except OSError:
                cpu = platform.processor()
            d["cpu_sha256"] = hashlib.sha256(cpu.encode()).hexdigest()
        _MACHINE.append(d)
    return _MACHINE[0]


def _signature(args) -> tuple:
    """Pytree structure, shapes and dtypes of ``args`` (what a compiled executable accepts)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    return (str(tree),) + tuple((tuple(np.shape(a)), str(getattr(a, "dtype", np.asarray(a).dtype))) for a in leaves)


def stored_kernel(name: str, fn, *example_args, key: dict | None = None, test_run: bool = True):
    """``fn`` (a jitted function) compiled for arguments shaped like ``example_args`` (same pytree structure,
    shapes and dtypes: call the result only with such arguments), its executable kept in the compilation cache's
    folder (``executables/``) so that a later process loads it instead of tracing, lowering and compiling again.

    Why: with a warm persistent cache JAX still traces and lowers the Python of every kernel to form the cache key
    (0.1-0.3 s per kernel, mostly under the GIL, which also slows every other thread); loading a serialized
    executable takes ~20 ms. The first process compiles ``fn`` (under a module name of its own, see
    :func:`_load_or_compile`), returns that executable and writes its file atomically from a background thread once
    a deserialized copy reproduces its numbers, so both processes run the same program.

    Keyed by ``name``, the package's source hash, the arguments' signature, the x64 flag, the machine the
    executable was compiled for (:func:`_machine`) and ``key`` (a JSON-able dict of everything else the traced
    program depends on: a caller whose function closes over numbers must describe them there). A file is used
    only if its stored description equals the wanted one. Falls back to ``fn`` itself when the cache is off or
    anything fails (an unwritable folder, a damaged file, a backend that cannot serialize).

    ``test_run``: run the executable on ``example_args`` when it is loaded, and both the compiled and the
    deserialized copy when it is written (their outputs must agree bit for bit). For a kernel whose one run costs
    seconds (a whole NUTS run) pass False: a loaded file is then checked only by its SHA-256 and description, and a
    written one by loading it back; the caller should fall back to ``fn`` if the executable raises."""
    sig = _signature(example_args)
    extra = json.dumps(key, sort_keys=True, default=str) if key is not None else ""
    d = _STATE.get("dir")
    memo = (name, sig, extra, str(d), bool(test_run))
    with _STORED_LOCK:
        hit = _STORED.get(memo)
        if hit is not None:
            _STORED.move_to_end(memo)
            return hit
        out = fn
        if d is not None:
            try:
                out = _load_or_compile(Path(d), name, fn, example_args, sig, extra, bool(test_run))
            except Exception:  # noqa: BLE001 -- see the docstring: the jitted function is always right
                out = fn
        _STORED[memo] = out
        while len(_STORED) > _STORED_LIMIT:
            _STORED.popitem(last=False)
        return out


def run_stored(name: str, fn, *args, key: dict | None = None):
    """``fn(*args)`` through its stored executable (:func:`stored_kernel` with ``test_run=False``: for a kernel whose
    one run is the whole job, e.g. a NUTS run), falling back to ``fn`` itself if the loaded executable raises."""
    stored = stored_kernel(name, fn, *args, key=key, test_run=False)
    try:
        return stored(*args)
    except Exception:  # noqa: BLE001 -- an executable that loads but cannot run: the jitted function is right
        if stored is fn:
            raise
        return fn(*args)


def _init_custom_calls() -> None:
    """Make the CPU's LAPACK kernels callable before an executable is deserialized. jaxlib fills their function
    pointers (from SciPy's LAPACK) only when a linear-algebra op is first lowered; an executable loaded from disk
    into a process that never lowered one (NUTS's dense mass matrix: a Cholesky factorization) would call null
    pointers and crash the process. jaxlib's initializer is private, so a failure falls back to lowering one
    1x1 Cholesky (a few ms)."""
    if _LAPACK_READY:
        return
    try:
        from jaxlib import lapack

        lapack._lapack.initialize()
    except Exception:  # noqa: BLE001 -- another jaxlib layout: lowering any LAPACK op initializes them too
        jax.jit(jax.numpy.linalg.cholesky).lower(np.eye(1))
    _LAPACK_READY.append(True)


_LAPACK_READY: list = []


def _load_or_compile(folder: Path, name, fn, example_args, sig, extra, test_run: bool = True):
    import pickle

    from jax.experimental import serialize_executable as se

    desc = {"format": _EXECUTABLE_FORMAT, "name": name, "source": _source_hash(), "machine": _machine(),
            "x64": bool(jax.config.jax_enable_x64), "args": list(sig), "key": extra}
    text = json.dumps(desc, sort_keys=True)
    digest = hashlib.sha256(text.encode()).hexdigest()
    path = folder / "executables" / f"{name}-{digest[:32]}.bin"
    if path.exists():
        try:
            body = unpack_executable(path.read_bytes())
            if body is None:          # damaged (or an older layout): never deserialized; removed, compiled again
                path.unlink(missing_ok=True)
                raise ValueError(f"{path}: checksum mismatch")
            stored_text, payload, in_tree, out_tree = pickle.loads(body)
            if stored_text == text:
                _init_custom_calls()
                loaded = se.deserialize_and_load(payload, in_tree, out_tree)
                if test_run:
                    jax.block_until_ready(loaded(*example_args))  # a file that loads but cannot run is not used
                return loaded
        except Exception:  # noqa: BLE001 -- a damaged or foreign file: compiled again and overwritten
            pass

    # compiled under a module name never used before: XLA:CPU cannot re-serialize an executable that JAX read from
    # its persistent cache (the copy loads, then fails at run time), and a new name keeps that cache from answering
    def stored(*args):
        return fn(*args)

    stored.__name__ = stored.__qualname__ = f"hilens_{name.replace('-', '_')}_{uuid.uuid4().hex}"
    compiled = jax.jit(stored).lower(*example_args).compile()
    # kept on disk from a background thread (~50 ms: serialize, check, write), off the caller's critical path
    t = threading.Thread(target=_save, args=(path, text, compiled, example_args, test_run), name="hilens-store-kernel",
                         daemon=True)
    t.start()
    _SAVING.append(t)
    return compiled


_SAVING: list = []


def _save(path: Path, text: str, compiled, example_args, test_run: bool = True) -> None:
    """Write ``compiled`` to ``path`` (atomically), only if its serialization loads and (``test_run``) gives the
    executable's own numbers on the example arguments; anything failing leaves no file (the next process compiles
    again)."""
    import pickle

    from jax.experimental import serialize_executable as se

    try:
        payload, in_tree, out_tree = se.serialize(compiled)
        copy = se.deserialize_and_load(payload, in_tree, out_tree)
        if test_run:
            want = jax.tree_util.tree_leaves(compiled(*example_args))
            got = jax.tree_util.tree_leaves(copy(*example_args))
            if len(want) != len(got) or not all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                                                for a, b in zip(want, got)):
                return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}")
        tmp.write_bytes(pack_executable(pickle.dumps((text, payload, in_tree, out_tree),
                                                      protocol=pickle.HIGHEST_PROTOCOL)))
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 -- not serializable here, or an unwritable folder: nothing is stored
        pass


def wait_for_stored_kernels(timeout_s: float = 60.0) -> None:
    """Wait until the executables being written in the background are on disk (tests, and at exit)."""
    while _SAVING:
        _SAVING.pop().join(timeout=timeout_s)


atexit.register(wait_for_stored_kernels)
