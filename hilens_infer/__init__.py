"""hilens-infer: HI magnification by galaxy clusters and HI-mass inference from lensed 21-cm fluxes.

Importing the package enables JAX float64: lens equations near critical curves and the
r_d root solve need double precision (float32 loses ~1e-7 relative, which becomes percent-level
errors in magnification next to a caustic).

It also turns on JAX's persistent compilation cache (``~/.cache/hilens/jax``; ``HILENS_JAX_CACHE_DIR`` moves it,
``HILENS_JAX_CACHE=0`` turns it off; :mod:`hilens_infer.jaxcache`), so a fresh process (a CLI call, a notebook,
a Dask worker) reads the kernels earlier processes compiled instead of compiling them again.
"""
import jax

jax.config.update("jax_enable_x64", True)

from ._testing import apply_seed_shift as _apply_seed_shift  # noqa: E402
from .jaxcache import enable_persistent_cache as _enable_persistent_cache, listen as _listen  # noqa: E402

_apply_seed_shift()     # no-op unless HILENS_TEST_SEED is set (tests on other random numbers)
_enable_persistent_cache()  # warns (never fails) when the folder cannot be written
_listen()               # compile counter (jaxcache.compile_stats)

from ._version import __version__  # noqa: E402

__all__ = ["__version__", "Magnifier"]


def __getattr__(name):
    # the user-facing fast path, imported on first use (importing the simulate layer costs ~1 s)
    if name == "Magnifier":
        from .simulate.magnifier import Magnifier

        return Magnifier
    raise AttributeError(f"module 'hilens_infer' has no attribute {name!r}")
