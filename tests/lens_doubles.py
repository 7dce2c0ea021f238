"""Test doubles shared by several test files: minimal LensModels built from profile kernels (not collected)."""
from dataclasses import dataclass

import jax.numpy as jnp

from hilens_infer.sky import SkyFrame


@dataclass(frozen=True)
class KernelLens:
    """A minimal LensModel around profile kernels, with D_LS/D_S fixed to 1 (the exact-solution tests)."""

    kernels: tuple
    name: str = "kernel-lens"
    z_lens: float = 0.3
    frame: SkyFrame = SkyFrame(39.97134, -1.58226)
    efficiency: float = 1.0

    def deflection_arcsec(self, x, y):
        ax = jnp.zeros_like(jnp.asarray(x, dtype=float))
        ay = jnp.zeros_like(ax)
        for fn, kw in self.kernels:
            dx, dy = fn(x, y, **kw)
            ax, ay = ax + dx, ay + dy
        return ax, ay

    def source_positions(self, x, y, z_source, cosmology=None):
        ax, ay = self.deflection_arcsec(x, y)
        return jnp.asarray(x) - self.efficiency * ax, jnp.asarray(y) - self.efficiency * ay

    def footprint(self):
        return None
