"""Stored kernels (jaxcache.stored_kernel): the stored executable gives the jitted function's numbers bit for bit,
is loaded back by a later process (simulated by clearing the memo) without compiling, survives a damaged or foreign
file by compiling again, keys on what the caller says the program depends on, and is not used when the compilation
cache is off."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hilens_infer import random as hrandom
from hilens_infer import jaxcache


@jax.jit
def _kernel(x, n):
    def body(i, acc):
        return acc + jnp.sum(jnp.exp(-x * (i + 1)))
    return jax.lax.fori_loop(0, n, body, 0.0) / x.size


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setitem(jaxcache._STATE, "dir", tmp_path)
    saved = dict(jaxcache._STORED)
    jaxcache._STORED.clear()
    yield tmp_path
    jaxcache._STORED.clear()
    jaxcache._STORED.update(saved)


def _files(folder, name="test-kernel"):
    jaxcache.wait_for_stored_kernels()  # written in the background
    return sorted((folder / "executables").glob(f"{name}-*.bin"))


def test_stored_kernel_is_the_same_program_and_is_loaded_back(folder):
    x = np.linspace(0.1, 2.0, 4096)
    want = float(_kernel(x, np.int32(7)))
    f = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    assert f is not _kernel
    files = _files(folder)
    assert len(files) == 1
    assert float(f(x, np.int32(7))) == want  # bit for bit
    assert float(f(x * 1.5, np.int32(3))) == float(_kernel(x * 1.5, np.int32(3)))  # a function of its data
    jaxcache._STORED.clear()  # a later process: the executable is loaded, nothing is compiled or written
    mtime = files[0].stat().st_mtime_ns
    jaxcache.listen()
    before = jaxcache.compile_stats()
    g = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    assert float(g(x, np.int32(7))) == want and files[0].stat().st_mtime_ns == mtime
    after = jaxcache.compile_stats()
    assert after["compiles"] == before["compiles"] and after["cache_hits"] == before["cache_hits"]
    jaxcache._STORED.clear()
    files[0].write_bytes(b"not a stored executable")  # damaged: compiled again and rewritten
    h = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    jaxcache.wait_for_stored_kernels()
    assert float(h(x, np.int32(7))) == want and files[0].read_bytes() != b"not a stored executable"
    # another shape is another executable (and another file)
    jaxcache.stored_kernel("test-kernel", _kernel, x[:100], np.int32(7))
    assert len(_files(folder)) == 2


def test_stored_kernel_keys_on_what_the_caller_declares(folder):
    """Two closures over different numbers, told apart only by ``key``, get two executables with their own
    numbers: a key that omitted them would serve one program for both (the failure ``key`` exists to prevent)."""
    x = np.linspace(0.1, 2.0, 256)
    outs, want = [], []
    for scale in (1.0, 3.0):
        fn = jax.jit(lambda v, s=scale: jnp.sum(v * s))
        k = jaxcache.stored_kernel("test-closure", fn, x, key={"scale": scale})
        outs.append(float(k(x)))
        want.append(float(fn(x)))
    assert outs == want and want[1] == pytest.approx(3.0 * want[0], rel=1e-15)
    assert len(_files(folder, "test-closure")) == 2


def test_stored_kernel_ignores_a_file_made_for_another_description(folder):
    """A file whose stored description differs from the wanted one (another machine, JAX or source version writing
    under a colliding name) is not loaded: the kernel is compiled for this one and the file replaced."""
    import pickle

    x = np.linspace(0.1, 2.0, 512)
    jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(2))
    (path,) = _files(folder)
    text, payload, in_tree, out_tree = pickle.loads(jaxcache.unpack_executable(path.read_bytes()))
    path.write_bytes(jaxcache.pack_executable(pickle.dumps((text.replace('"jax"', '"jax-other"'), payload, in_tree,
                                                             out_tree))))
    jaxcache._STORED.clear()
    g = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(2))
    jaxcache.wait_for_stored_kernels()
    assert float(g(x, np.int32(2))) == float(_kernel(x, np.int32(2)))
    assert pickle.loads(jaxcache.unpack_executable(path.read_bytes()))[0] == text


_CHOLESKY_SCRIPT = """
import sys
import numpy as np
import jax
import jax.numpy as jnp
import hilens_infer
from hilens_infer import jaxcache

jaxcache._STATE["dir"] = sys.argv[1]
fn = jax.jit(lambda a: jnp.linalg.cholesky(a @ a.T + 3.0 * jnp.eye(a.shape[0])).sum())
a = np.arange(9.0).reshape(3, 3) / 7.0
k = jaxcache.stored_kernel("test-cholesky", fn, a, test_run=False)
jaxcache.wait_for_stored_kernels()
print(repr(float(k(a))), repr(float(fn(a))) if sys.argv[2] == "first" else "")
"""


def test_stored_kernel_with_lapack_loads_in_a_fresh_process(tmp_path):
    """An executable holding a LAPACK call (NUTS's dense mass matrix: a Cholesky factorization), written without a
    test run (``test_run=False``), loads and runs in a fresh process that has lowered no linear algebra (jaxlib
    fills the LAPACK pointers only then; unfilled, the loaded program crashed the process) with the same number."""
    import subprocess
    import sys

    first = subprocess.run([sys.executable, "-c", _CHOLESKY_SCRIPT, str(tmp_path), "first"], capture_output=True,
                           text=True, check=True).stdout.split()
    assert first[0] == first[1] and len(list((tmp_path / "executables").glob("test-cholesky-*.bin"))) == 1
    again = subprocess.run([sys.executable, "-c", _CHOLESKY_SCRIPT, str(tmp_path), "again"], capture_output=True,
                           text=True)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.split() == first[:1]


def test_stored_kernel_is_the_function_itself_when_the_cache_is_off(folder, monkeypatch):
    monkeypatch.setitem(jaxcache._STATE, "dir", None)
    assert jaxcache.stored_kernel("test-kernel-off", _kernel, np.ones(8), np.int32(1)) is _kernel


def test_map_tracer_runs_a_stored_executable_with_the_jitted_numbers(folder, monkeypatch):
    """A deflection map's tracer chunks go through a stored executable keyed by the model's hash: the same source
    positions as the plain jitted tracer, bit for bit; another map (other numbers) gets its own executable."""
    import jax.numpy as jnp

    from hilens_infer.lens.deflection_map import DeflectionMapLens
    from hilens_infer.lens.parametric import parse_lens_spec
    from hilens_infer.raytrace import tracer as T

    sis = parse_lens_spec("sis:theta_e=10", 0.375)
    wcs = sis.frame.grid_wcs(81, 81, 0.5)
    g = (np.arange(81) - 40.0) * 0.5
    GX, GY = np.meshgrid(-g, g)
    ae, an = (np.asarray(v) for v in sis.deflection_arcsec(jnp.asarray(GX), jnp.asarray(GY)))
    rng = hrandom.rng(3)
    x, y = rng.uniform(-15, 15, 70000), rng.uniform(-15, 15, 70000)  # two chunks, the second padded

    def trace(lens):
        T._JITS.clear()
        return T.Tracer(lens, 1.0, None).points(x, y)

    lens = DeflectionMapLens.from_arrays(-ae, an, wcs, 0.375)
    monkeypatch.setitem(jaxcache._STATE, "dir", None)
    want = trace(lens)
    monkeypatch.setitem(jaxcache._STATE, "dir", folder)
    got = trace(lens)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert len(_files(folder, "tracer")) == 1
    other = DeflectionMapLens.from_arrays(-1.1 * ae, 1.1 * an, wcs, 0.375)
    bx, _ = trace(other)
    assert len(_files(folder, "tracer")) == 2
    assert not np.array_equal(bx, got[0])
    T._JITS.clear()
