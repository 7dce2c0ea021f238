"""Stored kernels (jaxcache.stored_kernel): the exported program gives the jitted function's numbers bit for bit,
is read back by a later process (simulated by clearing the memo), survives a damaged file by exporting again, and
is not used when the compilation cache is off."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_stored_kernel_is_the_same_program_and_is_read_back(folder):
    x = np.linspace(0.1, 2.0, 4096)
    want = float(_kernel(x, np.int32(7)))
    f = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    assert f is not _kernel
    files = list((folder / "exported").glob("test-kernel-*.bin"))
    assert len(files) == 1
    assert float(f(x, np.int32(7))) == want  # bit for bit
    assert float(f(x * 1.5, np.int32(3))) == float(_kernel(x * 1.5, np.int32(3)))  # a function of its data
    jaxcache._STORED.clear()  # a later process: the file is deserialized, not exported again
    mtime = files[0].stat().st_mtime_ns
    g = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    assert float(g(x, np.int32(7))) == want and files[0].stat().st_mtime_ns == mtime
    jaxcache._STORED.clear()
    files[0].write_bytes(b"not a serialized export")  # damaged: exported again and rewritten
    h = jaxcache.stored_kernel("test-kernel", _kernel, x, np.int32(7))
    assert float(h(x, np.int32(7))) == want and files[0].read_bytes() != b"not a serialized export"
    # another shape is another kernel (and another file)
    jaxcache.stored_kernel("test-kernel", _kernel, x[:100], np.int32(7))
    assert len(list((folder / "exported").glob("test-kernel-*.bin"))) == 2


def test_stored_kernel_is_the_function_itself_when_the_cache_is_off(folder, monkeypatch):
    monkeypatch.setitem(jaxcache._STATE, "dir", None)
    assert jaxcache.stored_kernel("test-kernel-off", _kernel, np.ones(8), np.int32(1)) is _kernel
