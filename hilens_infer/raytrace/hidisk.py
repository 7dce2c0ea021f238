"""HI disks through a lens: the traced radius of a disk (:func:`hi_disk_radius_arcsec`) and the
:data:`~hilens_infer.raytrace.profiles.HI_DISK` parameters of physical quantities (:func:`hi_disk_params`).
"""
from __future__ import annotations

import functools

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..hi.disk import solve_rd_kpc_numpy


def hi_disk_radius_arcsec(r_d_arcsec: float, tail_fraction: float = 1e-4) -> float:
    """Radius (arcsec) outside which an exponential disk of scale r_d holds < ``tail_fraction`` of its mass.

    Solves (1 + x) exp(-x) = tail_fraction (mass outside x r_d of an exponential disk, Freeman 1970, ApJ 160, 811). The Obreschkow
    molecular term removes mass from the centre only, so the HI disk's fraction outside is at most
    tail_fraction x 2 pi / N(R_c) (hi.disk.profile_norm): 1.3x for R_c = 3, 1.7x for R_c = 10.
    """
    return float(_tail_radius_in_rd(float(tail_fraction)) * r_d_arcsec)


@functools.lru_cache(maxsize=64)
def _tail_radius_in_rd(tail_fraction: float) -> float:
    """x with (1 + x) exp(-x) = ``tail_fraction`` (dimensionless, units of r_d), solved once per fraction: the
    simulations ask for it thousands of times per source (level radii, the mass support's bisection), and each
    solve took ~0.1 ms."""
    from scipy.optimize import brentq

    return brentq(lambda t: np.log1p(t) - t - np.log(tail_fraction), 1.0, 100.0)


def _disk_arrays(log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset):
    """(broadcast shape, (r_d [kpc], mass [Msun], inc [rad], PA [rad])) of draws, NumPy float64.

    NumPy, not a jitted kernel: this is per-draw set-up (microseconds per draw), and a kernel's compile (~1 s for
    the r_d solver's two loops) would sit on the critical path of a fresh process, before any grid can be sized."""
    lm, rc, inc, pa, off = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                 for v in (log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)))
    return lm.shape, (solve_rd_kpc_numpy(lm, rc, off), 10.0**lm, np.deg2rad(inc), np.deg2rad(pa))


def hi_disk_params(log_mhi, r_c, inc_deg, pa_deg, x0_arcsec, y0_arcsec, z_source: float,
                   cosmology: Cosmology | None = None, log_dhi_offset=0.0) -> dict:
    """Parameters of :data:`HI_DISK` (arrays allowed: one entry per draw) from physical quantities.

    log_mhi: log10 M_HI/Msun; r_c: H2/HI pressure ratio R_c; inc_deg: inclination (0 face on);
    pa_deg: position angle of the projected major axis, deg East of North; x0, y0: source-plane
    centre (arcsec, lens frame). The mass unit of the result is Msun (so densities are Msun/arcsec^2).
    Returns NumPy float64 arrays of the arguments' broadcast shape, computed in NumPy (nothing to compile).
    """
    cosmo = cosmology or default_cosmology()
    shape, (r_d_kpc, mass, inc, pa) = _disk_arrays(log_mhi, r_c, inc_deg, pa_deg, log_dhi_offset)
    kpc_per_arcsec = float(cosmo.kpc_per_arcsec(z_source))

    def b(v):
        return np.array(np.broadcast_to(np.asarray(v, dtype=np.float64), shape))

    return {"x0": b(x0_arcsec), "y0": b(y0_arcsec), "r_d_arcsec": r_d_kpc / kpc_per_arcsec,
            "r_c": b(r_c), "mass": mass, "inc_rad": inc, "pa_rad": pa}
