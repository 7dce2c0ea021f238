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


#: draws per call of the disk-parameter kernel: every draw count is padded to whole blocks (one compiled shape)
_PARAM_BLOCK = 1024


@jax.jit
def _disk_params_kernel(log_mhi, r_c, inc_deg, pa_deg, off):
    """r_d [kpc], mass [Msun], inclination and PA [rad] of one block of draws (1-D arrays of _PARAM_BLOCK)."""
    from ..hi.disk import solve_rd_kpc

    return (solve_rd_kpc(log_mhi, r_c, off), 10.0**log_mhi, jnp.deg2rad(inc_deg), jnp.deg2rad(pa_deg))


_KERNEL: dict = {}


def _disk_params():
    """:func:`_disk_params_kernel` as a stored kernel for blocks of :data:`_PARAM_BLOCK` draws
    (``jaxcache.stored_kernel``: a later process reads its traced program instead of tracing it again); the same
    program either way."""
    hit = _KERNEL.get(_PARAM_BLOCK)
    if hit is None:
        from ..jaxcache import stored_kernel

        z = np.zeros(_PARAM_BLOCK)
        hit = _KERNEL[_PARAM_BLOCK] = stored_kernel("disk_params", _disk_params_kernel, z, z, z, z, z)
    return hit


def _disk_arrays(log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset):
    """(broadcast shape, (r_d [kpc], mass [Msun], inc [rad], PA [rad])) of draws, NumPy, through
    :func:`_disk_params_kernel` in padded blocks of :data:`_PARAM_BLOCK` (one compiled shape for every count)."""
    shape = np.broadcast_shapes(*(np.shape(v) for v in (log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)))
    n = int(np.prod(shape, dtype=np.int64))
    m = max(1, -(-n // _PARAM_BLOCK)) * _PARAM_BLOCK

    def pad(v):
        a = np.broadcast_to(np.asarray(v, dtype=np.float64), shape).ravel()
        out = np.empty(m)
        out[:n] = a
        out[n:] = a[-1] if n else 1.0  # copies of a real draw: no NaN from the padding
        return out

    cols = [pad(v) for v in (log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)]
    res = [np.empty(m) for _ in range(4)]
    kernel = _disk_params()
    for b0 in range(0, m, _PARAM_BLOCK):  # whole blocks: one compiled shape for every draw count
        sl = slice(b0, b0 + _PARAM_BLOCK)
        for dst, v in zip(res, kernel(*(c[sl] for c in cols))):
            dst[sl] = np.asarray(v)
    return shape, tuple(v[:n].reshape(shape) for v in res)


def solve_rd_kpc_blocks(log_mhi, r_c, log_dhi_offset=0.0) -> np.ndarray:
    """r_d [kpc] of disks (``hi.disk.solve_rd_kpc``, NumPy in and out) through the block kernel of
    :func:`hi_disk_params`: any count, no compile of its own."""
    return _disk_arrays(log_mhi, r_c, 0.0, 0.0, log_dhi_offset)[1][0]


def hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, x0_arcsec, y0_arcsec, z_source: float,
                   cosmology: Cosmology | None = None, log_dhi_offset=0.0) -> dict:
    """Parameters of :data:`HI_DISK` (arrays allowed: one entry per draw) from physical quantities.

    log_mhi: log10 M_HI/Msun; r_c: H2/HI pressure ratio R_c; inc_deg: inclination (0 face on);
    pa_deg: position angle of the projected major axis, deg East of North; x0, y0: source-plane
    centre (arcsec, lens frame). The mass unit of the result is Msun (so densities are Msun/arcsec^2).
    Returns NumPy float64 arrays of the arguments' broadcast shape. The draws go through one jitted kernel in
    padded blocks of 1024, so new draw counts do not compile again.
    """
    cosmo = cosmology or default_cosmology()
    shape, (r_d_kpc, mass, inc, pa) = _disk_arrays(log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)
    kpc_per_arcsec = float(cosmo.kpc_per_arcsec(z_source))

    def b(v):
        return np.array(np.broadcast_to(np.asarray(v, dtype=np.float64), shape))

    return {"x0": b(x0_arcsec), "y0": b(y0_arcsec), "r_d_arcsec": r_d_kpc / kpc_per_arcsec,
            "r_c": b(r_c), "mass": mass, "inc_rad": inc, "pa_rad": pa}
