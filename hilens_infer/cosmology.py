"""Distances, lens efficiency, angular scales and the HI flux <-> mass relation.

Two faces of one cosmology:

* :class:`Cosmology` wraps an astropy cosmology (Planck 2015 by default, METHOD.md "Forward
  model") for vectorised NumPy work at the edges of the package;
* :class:`DistanceTable` is a frozen, JAX-friendly interpolation table of the comoving
  distance, so that distances can be evaluated inside ``jit``-compiled code.

Distances are in Mpc; all are angular-diameter distances except the luminosity distance D_L.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
from astropy import cosmology as _acosmo
from astropy import units as u

from .constants import ARCSEC_PER_RAD, C_KMS, HI_MASS_CONST
from .errors import InputError
from .validate import finite, in_range


# astropy >= 8 takes (z1, z2) in angular_diameter_distance and deprecates the _z1z2 method
_ADD_TAKES_TWO = len(inspect.signature(_acosmo.FLRW.angular_diameter_distance).parameters) > 2


def _check_z(name: str, z):
    z = np.asarray(z, dtype=float)
    if not np.all(np.isfinite(z)) or np.any(z < 0):
        raise InputError(f"{name} must be finite and >= 0, got {z!r}")
    return z


@dataclass(frozen=True)
class Cosmology:
    """A background cosmology (astropy) with the distances the lens and HI models need.

    Parameters
    ----------
    astropy_cosmology:
        Any astropy FLRW instance; defaults to ``astropy.cosmology.Planck15``
        (Planck Collaboration 2016, A&A 594, A13, Table 4 last column).
    """

    astropy_cosmology: _acosmo.FLRW = field(default_factory=lambda: _acosmo.Planck15)

    @classmethod
    def planck15(cls) -> "Cosmology":
        """The project cosmology, Planck 2015 (H0 = 67.74, Om0 = 0.3075)."""
        return cls(_acosmo.Planck15)

    @classmethod
    def from_params(cls, h0: float = 70.0, om0: float = 0.3, ode0: float | None = None, w0: float = -1.0,
                    wa: float = 0.0) -> "Cosmology":
        """A matter + dark-energy cosmology without radiation (as Lenstool's ``cosmologie`` block).

        ``h0`` in km/s/Mpc; ``ode0`` defaults to 1 - om0 (flat).
        """
        h0 = in_range("H0", h0, 0, None, lo_open=True, unit="km/s/Mpc")
        om0 = in_range("Omega_m", om0, 0, None)
        if ode0 is None:
            ode0 = 1.0 - om0
        ode0 = finite("Omega_Lambda", ode0)
        if wa != 0.0:
            c = _acosmo.w0waCDM(H0=h0, Om0=om0, Ode0=ode0, w0=w0, wa=wa, Tcmb0=0.0)
        elif w0 != -1.0:
            c = _acosmo.wCDM(H0=h0, Om0=om0, Ode0=ode0, w0=w0, Tcmb0=0.0)
        elif abs(om0 + ode0 - 1.0) < 1e-12:
            c = _acosmo.FlatLambdaCDM(H0=h0, Om0=om0, Tcmb0=0.0)
        else:
            c = _acosmo.LambdaCDM(H0=h0, Om0=om0, Ode0=ode0, Tcmb0=0.0)
        return cls(c)

    @property
    def name(self) -> str:
        """A short human-readable description (astropy's name or the parameters)."""
        c = self.astropy_cosmology
        return c.name or f"H0={c.H0.value:g},Om0={c.Om0:g},Ode0={c.Ode0:g}"

    def describe(self) -> dict:
        """The parameters as a plain dict (for metadata)."""
        c = self.astropy_cosmology
        return {"name": self.name, "H0": float(c.H0.value), "Om0": float(c.Om0), "Ode0": float(c.Ode0),
                "Tcmb0": float(c.Tcmb0.value)}

    # ---- distances (Mpc) -------------------------------------------------------------
    def angular_diameter_distance_mpc(self, z) -> np.ndarray:
        """Angular-diameter distance D_A(z) in Mpc."""
        z = _check_z("z", z)
        return self.astropy_cosmology.angular_diameter_distance(z).to_value(u.Mpc)

    def angular_diameter_distance_z1z2_mpc(self, z1, z2) -> np.ndarray:
        """Angular-diameter distance between z1 < z2 in Mpc (D_LS for z1 = z_lens, z2 = z_source)."""
        z1 = _check_z("z1", z1)
        z2 = _check_z("z2", z2)
        c = self.astropy_cosmology
        if _ADD_TAKES_TWO:
            return c.angular_diameter_distance(z1, z2).to_value(u.Mpc)
        return c.angular_diameter_distance_z1z2(z1, z2).to_value(u.Mpc)

    def luminosity_distance_mpc(self, z) -> np.ndarray:
        """Luminosity distance D_L(z) in Mpc."""
        z = _check_z("z", z)
        return self.astropy_cosmology.luminosity_distance(z).to_value(u.Mpc)

    def lens_efficiency(self, z_lens, z_source) -> np.ndarray:
        """D_LS / D_S for a lens at ``z_lens`` and a source at ``z_source`` (0 where z_source <= z_lens).

        Scales deflections stored for D_LS/D_S = 1 (HFF maps, Lenstool) to a source redshift
        (METHOD.md, lens equation).
        """
        zl = _check_z("z_lens", z_lens)
        zs = _check_z("z_source", z_source)
        zl_b, zs_b = np.broadcast_arrays(zl, zs)
        out = np.zeros(zl_b.shape, dtype=float)
        m = zs_b > zl_b
        if np.any(m):
            dls = self.angular_diameter_distance_z1z2_mpc(zl_b[m], zs_b[m])
            ds = self.angular_diameter_distance_mpc(zs_b[m])
            out[m] = dls / ds
        return out if out.ndim else float(out)

    def kpc_per_arcsec(self, z) -> np.ndarray:
        """Proper transverse kpc per arcsec at redshift z (D_A / 206264.8 * 1000)."""
        return self.angular_diameter_distance_mpc(z) * 1e3 / ARCSEC_PER_RAD

    def arcsec_to_kpc(self, theta_arcsec, z) -> np.ndarray:
        """Proper length in kpc subtended by ``theta_arcsec`` at redshift z."""
        return np.asarray(theta_arcsec, dtype=float) * self.kpc_per_arcsec(z)

    def kpc_to_arcsec(self, length_kpc, z) -> np.ndarray:
        """Angle in arcsec subtended by a proper length ``length_kpc`` at redshift z."""
        return np.asarray(length_kpc, dtype=float) / self.kpc_per_arcsec(z)

    # ---- HI flux <-> mass --------------------------------------------------------------
    def hi_mass_per_flux(self, z):
        """The HI flux constant 49.7 D_L(z)^2 [Msun per Jy Hz, D_L in Mpc]: M_HI = 49.7 D_L^2 S_HI / mu
        (METHOD.md "Forward model"; Meyer et al. 2017 Eq. 50, :data:`~hilens_infer.constants.HI_MASS_CONST`).

        A float64 scalar for a scalar ``z``, an array for an array. Every flux <-> mass conversion of the
        package goes through this method or :meth:`log_flux_constant`.
        """
        dl = self.luminosity_distance_mpc(z)
        return HI_MASS_CONST * dl**2

    def log_flux_constant(self, z):
        """c(z) = log10(49.7 D_L(z)^2 / Mpc^2), so that S_HI = 10^(log M_HI + log mu - c) [Jy Hz] (METHOD.md
        "Forward model"); the log10 of :meth:`hi_mass_per_flux`. A float for a scalar ``z``, an array for an
        array."""
        c = np.log10(self.hi_mass_per_flux(z))
        return float(c) if np.ndim(c) == 0 else c

    def hi_flux_jyhz(self, log_mhi, mu, z) -> np.ndarray:
        """Lensed HI flux S_HI [Jy Hz] = mu M_HI / (49.7 D_L^2) (METHOD.md; Meyer et al. 2017 Eq. 50).

        ``log_mhi`` is log10 of the intrinsic HI mass in Msun, ``mu`` the HI magnification.
        """
        return np.asarray(mu, dtype=float) * 10.0 ** np.asarray(log_mhi, dtype=float) / self.hi_mass_per_flux(z)

    def hi_log_mass(self, flux_jyhz, mu, z) -> np.ndarray:
        """Intrinsic log10 M_HI [Msun] from a lensed flux [Jy Hz] and magnification (inverse of :meth:`hi_flux_jyhz`)."""
        f = np.asarray(flux_jyhz, dtype=float)
        if np.any(f <= 0):
            raise InputError("flux_jyhz must be > 0 to convert to a mass")
        return np.log10(f * self.hi_mass_per_flux(z) / np.asarray(mu, dtype=float))

    def table(self, z_max: float = 12.0, n: int = 4096) -> "DistanceTable":
        """A :class:`DistanceTable` for use inside jitted code, tabulated on 0 <= z <= z_max."""
        return DistanceTable.from_cosmology(self, z_max=z_max, n=n)


@dataclass(frozen=True)
class DistanceTable:
    """Comoving distance tabulated in z, interpolated with ``jnp.interp`` (jit- and grad-friendly).

    Cubic-in-z variation of D_C is resolved well by a 4096-point linear table: the relative
    interpolation error is < 1e-6 for 0 < z < 12 (checked in the tests).
    """

    z: np.ndarray
    dc_mpc: np.ndarray
    dh_mpc: float
    ok0: float

    @classmethod
    def from_cosmology(cls, cosmo: Cosmology, z_max: float = 12.0, n: int = 4096) -> "DistanceTable":
        """Tabulate ``cosmo``'s line-of-sight comoving distance on a grid denser at low z."""
        c = cosmo.astropy_cosmology
        # sqrt spacing: denser at low z where lenses sit
        z = np.linspace(0.0, np.sqrt(z_max), n) ** 2
        dc = c.comoving_distance(z).to_value(u.Mpc)
        dh = (C_KMS / c.H0.value)
        return cls(z=z, dc_mpc=dc, dh_mpc=float(dh), ok0=float(c.Ok0))

    def _dm(self, dc):
        # transverse comoving distance from line-of-sight comoving distance (Hogg 1999, Eq. 16)
        if abs(self.ok0) < 1e-12:
            return dc
        s = np.sqrt(abs(self.ok0))
        if self.ok0 > 0:
            return self.dh_mpc / s * jnp.sinh(s * dc / self.dh_mpc)
        return self.dh_mpc / s * jnp.sin(s * dc / self.dh_mpc)

    def comoving_distance_mpc(self, z):
        """Line-of-sight comoving distance in Mpc (JAX)."""
        return jnp.interp(z, jnp.asarray(self.z), jnp.asarray(self.dc_mpc))

    def angular_diameter_distance_mpc(self, z):
        """D_A(z) in Mpc (JAX)."""
        return self._dm(self.comoving_distance_mpc(z)) / (1.0 + z)

    def angular_diameter_distance_z1z2_mpc(self, z1, z2):
        """D_A(z1, z2) in Mpc (JAX; Hogg 1999 Eq. 19, valid for Omega_k >= 0)."""
        d1 = self._dm(self.comoving_distance_mpc(z1))
        d2 = self._dm(self.comoving_distance_mpc(z2))
        if abs(self.ok0) < 1e-12:
            return (d2 - d1) / (1.0 + z2)
        return (d2 * jnp.sqrt(1 + self.ok0 * d1**2 / self.dh_mpc**2)
                - d1 * jnp.sqrt(1 + self.ok0 * d2**2 / self.dh_mpc**2)) / (1.0 + z2)

    def luminosity_distance_mpc(self, z):
        """D_L(z) in Mpc (JAX)."""
        return self._dm(self.comoving_distance_mpc(z)) * (1.0 + z)

    def lens_efficiency(self, z_lens, z_source):
        """D_LS/D_S (JAX), 0 where z_source <= z_lens."""
        e = self.angular_diameter_distance_z1z2_mpc(z_lens, z_source) / self.angular_diameter_distance_mpc(z_source)
        return jnp.where(z_source > z_lens, e, 0.0)


PLANCK15 = Cosmology.planck15()


def default_cosmology() -> Cosmology:
    """The project cosmology (Planck 2015, METHOD.md)."""
    return PLANCK15


def hff_cosmology() -> Cosmology:
    """Flat LambdaCDM, Om = 0.3, H0 = 70: the 'standard cosmology' the HFF map teams state (Williams v4 readme).

    Used for models that carry no cosmology of their own (HFF deflection maps) with ``cosmology="model"``
    (:func:`hilens_infer.images.score_models`).
    """
    return Cosmology.from_params(70.0, 0.3)
