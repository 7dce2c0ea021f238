"""HI disks through a lens: the traced radius of a disk (:func:`hi_disk_radius_arcsec`) and the
:data:`~hilens_infer.raytrace.profiles.HI_DISK` parameters of physical quantities (:func:`hi_disk_params`).

Imports ``cosmology`` and (lazily) ``hi.disk``; no other raytrace submodule.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology


def hi_disk_radius_arcsec(r_d_arcsec: float, tail_fraction: float = 1e-4) -> float:
    """Radius (arcsec) outside which an exponential disk of scale r_d holds < ``tail_fraction`` of its mass.

    Solves (1 + x) exp(-x) = tail_fraction (mass outside x r_d of an exponential disk, Freeman 1970, ApJ 160, 811). The Obreschkow
    molecular term removes mass from the centre only, so the HI disk's fraction outside is at most
    tail_fraction x 2 pi / N(R_c) (hi.disk.profile_norm): 1.3x for R_c = 3, 1.7x for R_c = 10.
    """
    from scipy.optimize import brentq

    x = brentq(lambda t: np.log1p(t) - t - np.log(tail_fraction), 1.0, 100.0)
    return float(x * r_d_arcsec)


def _bucket(n: int) -> int:
    """Padded length of ``n`` draws: a power of two, at least 256 (a few compiled shapes serve every count)."""
    return max(256, 1 << max(0, int(np.ceil(np.log2(max(n, 1))))))


@jax.jit
def _disk_params_kernel(log_mhi, r_c, inc_deg, pa_deg, off):
    """r_d [kpc], mass [Msun], inclination and PA [rad] of padded 1-D draw arrays (one compiled kernel per bucket)."""
    from ..hi.disk import solve_rd_kpc

    return (solve_rd_kpc(log_mhi, r_c, off), 10.0**log_mhi, jnp.deg2rad(inc_deg), jnp.deg2rad(pa_deg))


def hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, x0_arcsec, y0_arcsec, z_source: float,
                   cosmology: Cosmology | None = None, log_dhi_offset=0.0) -> dict:
    """Parameters of :data:`HI_DISK` (arrays allowed: one entry per draw) from physical quantities.

    log_mhi: log10 M_HI/Msun; r_c: H2/HI pressure ratio R_c; inc_deg: inclination (0 face on);
    pa_deg: position angle of the projected major axis, deg East of North; x0, y0: source-plane
    centre (arcsec, lens frame). The mass unit of the result is Msun (so densities are Msun/arcsec^2).
    Returns NumPy float64 arrays of the arguments' broadcast shape. The draws are padded to a power of two
    (>= 256) and go through one jitted kernel, so new draw counts do not compile again.
    """
    cosmo = cosmology or default_cosmology()
    shape = np.broadcast_shapes(*(np.shape(v) for v in (log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)))
    n = int(np.prod(shape, dtype=np.int64))
    m = _bucket(n)

    def pad(v):
        a = np.broadcast_to(np.asarray(v, dtype=np.float64), shape).ravel()
        out = np.empty(m)
        out[:n] = a
        out[n:] = a[-1] if n else 0.0  # copies of a real draw: no NaN from the padding
        return out

    r_d_kpc, mass, inc, pa = (np.asarray(v)[:n].reshape(shape) for v in _disk_params_kernel(
        pad(log_mhi), pad(r_c), pad(inc_deg), pad(pa_deg), pad(log_dhi_offset)))
    kpc_per_arcsec = float(cosmo.kpc_per_arcsec(z_source))

    def b(v):
        return np.array(np.broadcast_to(np.asarray(v, dtype=np.float64), shape))

    return {"x0": b(x0_arcsec), "y0": b(y0_arcsec), "r_d_arcsec": r_d_kpc / kpc_per_arcsec,
            "r_c": b(r_c), "mass": mass, "inc_rad": inc, "pa_rad": pa}
