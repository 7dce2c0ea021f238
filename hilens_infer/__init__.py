"""hilens-infer: HI magnification by galaxy clusters and HI-mass inference from lensed 21-cm fluxes.

Importing the package enables JAX float64: lens equations near critical curves and the
r_d root solve need double precision (float32 loses ~1e-7 relative, which becomes percent-level
errors in magnification next to a caustic).
"""
import jax

jax.config.update("jax_enable_x64", True)

from ._testing import apply_seed_shift as _apply_seed_shift  # noqa: E402

_apply_seed_shift()     # no-op unless HILENS_TEST_SEED is set (tests on other random numbers)

__version__ = "0.1.0"

__all__ = ["__version__"]
