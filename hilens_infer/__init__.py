"""hilens-infer: HI magnification by galaxy clusters and HI-mass inference from lensed 21-cm fluxes.

Importing the package enables JAX float64 (``jax_enable_x64``) for the whole process, deliberately and as the
only change it makes: lens equations near critical curves and the r_d root solve need double precision (float32
loses ~1e-7 relative, which becomes percent-level errors in magnification next to a caustic).

Nothing else happens at import. JAX's persistent compilation cache is switched on by the entry points (the
``hilens`` command, :class:`Magnifier`, campaign workers); from Python call ``hilens_infer.jaxcache.enable()``
(:mod:`hilens_infer.jaxcache`). Seeds become JAX keys and NumPy generators in :mod:`hilens_infer.random`.
"""
import jax

jax.config.update("jax_enable_x64", True)

from ._version import __version__  # noqa: E402

__all__ = ["__version__", "Magnifier"]


def __getattr__(name):
    # the user-facing fast path, imported on first use (importing the simulate layer costs ~1 s)
    if name == "Magnifier":
        from .simulate.magnifier import Magnifier

        return Magnifier
    raise AttributeError(f"module 'hilens_infer' has no attribute {name!r}")
