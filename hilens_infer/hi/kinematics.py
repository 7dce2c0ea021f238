"""Kinematics of the model HI disk: rotation curve, flat speed from the baryonic Tully-Fisher relation, dispersion.

The science and the priors are in ``docs/velocity.md``. In short, for a disk of baryonic mass
M_b = M* + 1.33 M_HI (Lelli et al. 2019, MNRAS 484, 3267, Sect. 3; the 1.33 accounts for helium):

* flat rotation speed V_flat from the Lelli et al. 2019 BTFR for V_f (their Table 1, V_f row, orthogonal fit),

      log10(M_b / Msun) = s log10(V_f / km s^-1) + I,   s = 3.85 +- 0.09,  I = 1.99 +- 0.18,

  with orthogonal intrinsic scatter sigma_perp = 0.026 +- 0.007 dex (their "~6 per cent"). V_f is the SPARC
  flat velocity: the mean of the rotation curve along its flat part (Lelli et al. 2016, AJ 152, 157), which is
  what the model's asymptotic speed V_flat means here. At fixed M_b the scatter of log V_f is
  sigma_perp sqrt(1 + s^2) / s (geometry of an orthogonal scatter about a line of slope s);
* rotation curve V(R): the arctan model of Courteau 1997 (AJ 114, 2402), V(R) = (2/pi) V_flat arctan(R / r_t),
  or the Polyex form of Giovanelli & Haynes 2002 (ApJ 571, L107), V(R) = V_0 (1 - exp(-R/r_PE)) (1 + alpha R/r_PE);
  the turnover radius (r_t or r_PE) is x_t times the disk's scale length r_d (the Obreschkow r_d of
  :mod:`.disk`). x_t = 1 is an ASSUMPTION of this package, not a published calibration (``docs/velocity.md``);
* isotropic Gaussian HI velocity dispersion sigma_HI = 11.7 +- 2.3 km/s (Mogotsi et al. 2016, AJ 151, 15: THINGS
  individual HI profiles in regions of bright CO);
* systemic velocity: the disk's centre moves with the source redshift z; line-of-sight velocities u in the source's
  rest frame shift frequencies by the relativistic Doppler factor, composed with (1 + z) (:func:`observed_frequency_mhz`).

Line-of-sight velocity of a disk point at disk-plane radius R and azimuth phi (from the receding half of the
major axis): v_los = V(R) sin(i) cos(phi) (thin disk in circular rotation).

Everything numeric is ``jax.numpy`` (jit-, vmap-, grad-able) and float64.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..constants import C_KMS, NU_HI_MHZ
from ..errors import InputError
from ..validate import finite, in_range

#: gas mass per HI mass, M_gas = 1.33 M_HI (helium; Lelli et al. 2019, MNRAS 484, 3267, Sect. 3)
HELIUM_FACTOR = 1.33
#: HI velocity dispersion, km/s, and its scatter (Mogotsi et al. 2016, AJ 151, 15, abstract: 11.7 +- 2.3 km/s)
SIGMA_HI_KMS = 11.7
SIGMA_HI_SCATTER_KMS = 2.3
#: turnover radius in units of the HI scale length r_d: an assumption of this package (docs/velocity.md), not a fit
X_TURN_DEFAULT = 1.0
#: rotation-curve forms known to :func:`rotation_speed`
CURVES = ("arctan", "polyex")


@dataclass(frozen=True)
class BaryonicTullyFisher:
    """A baryonic Tully-Fisher relation log10(M_b/Msun) = slope log10(V/km s^-1) + intercept, orthogonal scatter.

    Defaults: Lelli et al. 2019 (MNRAS 484, 3267), Table 1, the V_f row (flat rotation velocity, 123 SPARC galaxies,
    orthogonal maximum-likelihood fit): slope 3.85 +- 0.09, intercept 1.99 +- 0.18, sigma_perp 0.026 +- 0.007 dex.
    The abstract states the slope and the "~6 per cent" (10^0.026 = 1.062) orthogonal scatter; the intercept and
    the Table 1 values were read from two independent quotations of that table, not from the paper itself
    (``verified=False``; docs/velocity.md).
    """

    slope: float = 3.85
    slope_err: float = 0.09
    intercept: float = 1.99
    intercept_err: float = 0.18
    sigma_perp_dex: float = 0.026
    velocity: str = "V_f (mean velocity along the flat part of the rotation curve; Lelli et al. 2016, AJ 152, 157)"
    source: str = "Lelli et al. 2019, MNRAS 484, 3267, Table 1 (V_f row)"
    verified: bool = False

    def __post_init__(self):
        in_range("slope", self.slope, 0.0, None, lo_open=True)
        finite("intercept", self.intercept)
        in_range("sigma_perp_dex", self.sigma_perp_dex, 0.0, None, unit="dex")

    def log_vflat_kms(self, log_mbar):
        """Mean log10(V_flat / km s^-1) at log10(M_b / Msun): (log M_b - intercept) / slope (the relation inverted)."""
        return (jnp.asarray(log_mbar, dtype=float) - self.intercept) / self.slope

    @property
    def log_v_scatter_dex(self) -> float:
        """Scatter of log10 V at fixed M_b (dex): sigma_perp sqrt(1 + s^2) / s (orthogonal scatter about a line of
        slope s, projected on the velocity axis)."""
        return self.sigma_perp_dex * math.sqrt(1.0 + self.slope**2) / self.slope

    def describe(self) -> dict:
        """The numbers and their provenance, for metadata."""
        return {"slope": self.slope, "intercept": self.intercept, "sigma_perp_dex": self.sigma_perp_dex,
                "log_v_scatter_dex": self.log_v_scatter_dex, "velocity": self.velocity, "source": self.source,
                "verified": self.verified}


#: the default relation (Lelli et al. 2019, Table 1, V_f)
LELLI2019 = BaryonicTullyFisher()


def log_baryonic_mass(log_mstar, log_mhi):
    """log10(M_b / Msun) with M_b = M* + 1.33 M_HI (Lelli et al. 2019, MNRAS 484, 3267, Sect. 3). jnp, broadcasts."""
    ls = jnp.asarray(log_mstar, dtype=float)
    lh = jnp.asarray(log_mhi, dtype=float) + math.log10(HELIUM_FACTOR)
    return jnp.logaddexp(ls * math.log(10.0), lh * math.log(10.0)) / math.log(10.0)


def vflat_kms(log_mstar, log_mhi, btfr_offset_dex=0.0, relation: BaryonicTullyFisher = LELLI2019):
    """Flat rotation speed V_flat (km/s) of a disk from the baryonic Tully-Fisher relation.

    log10 V_flat = (log10 M_b - I) / s + btfr_offset_dex, M_b = M* + 1.33 M_HI (Lelli et al. 2019, MNRAS 484, 3267,
    Table 1, V_f row; :class:`BaryonicTullyFisher`). ``btfr_offset_dex``: the draw's offset from the mean relation;
    its prior is Normal(0, ``relation.log_v_scatter_dex``) (docs/velocity.md). jnp, broadcasts.
    """
    lv = relation.log_vflat_kms(log_baryonic_mass(log_mstar, log_mhi)) + jnp.asarray(btfr_offset_dex, dtype=float)
    return 10.0 ** lv


def arctan_curve(r_kpc, v_flat_kms, r_turn_kpc):
    """Arctan rotation curve (km/s): V(R) = (2/pi) V_flat arctan(R / r_t) (Courteau 1997, AJ 114, 2402, the
    'arctan' model with zero velocity and radius offsets). ``r_kpc`` and ``r_turn_kpc`` in kpc. jnp."""
    r = jnp.asarray(r_kpc, dtype=float)
    return (2.0 / jnp.pi) * v_flat_kms * jnp.arctan(r / r_turn_kpc)


def polyex_curve(r_kpc, v0_kms, r_pe_kpc, alpha=0.0):
    """Polyex rotation curve (km/s): V(R) = V_0 (1 - exp(-R/r_PE)) (1 + alpha R/r_PE) (Giovanelli & Haynes 2002,
    ApJ 571, L107). ``alpha`` = 0 gives a curve flat at V_0; V_0 is then V_flat. jnp."""
    x = jnp.asarray(r_kpc, dtype=float) / r_pe_kpc
    return v0_kms * (-jnp.expm1(-x)) * (1.0 + alpha * x)


@dataclass(frozen=True)
class DiskKinematics:
    """Kinematic parameters of one HI disk (the nuisance parameters of the line; docs/velocity.md).

    Parameters
    ----------
    v_flat_kms : asymptotic (flat) rotation speed, km/s (> 0): V_flat of the arctan curve, V_0 of Polyex.
    r_turn_kpc : turnover radius, kpc (> 0): r_t of the arctan curve, r_PE of Polyex.
    sigma_kms : isotropic Gaussian velocity dispersion, km/s (>= 0; default 11.7, Mogotsi et al. 2016, AJ 151, 15).
    curve : "arctan" (Courteau 1997, default) or "polyex" (Giovanelli & Haynes 2002).
    polyex_alpha : outer slope alpha of Polyex (dimensionless; 0 = flat), ignored by "arctan".
    """

    v_flat_kms: float
    r_turn_kpc: float
    sigma_kms: float = SIGMA_HI_KMS
    curve: str = "arctan"
    polyex_alpha: float = 0.0

    def __post_init__(self):
        s = object.__setattr__
        s(self, "v_flat_kms", in_range("v_flat_kms", self.v_flat_kms, 0.0, 1000.0, lo_open=True, unit="km/s"))
        s(self, "r_turn_kpc", in_range("r_turn_kpc", self.r_turn_kpc, 0.0, None, lo_open=True, unit="kpc"))
        s(self, "sigma_kms", in_range("sigma_kms", self.sigma_kms, 0.0, 200.0, unit="km/s"))
        s(self, "polyex_alpha", finite("polyex_alpha", self.polyex_alpha))
        if self.curve not in CURVES:
            raise InputError(f"curve must be one of {CURVES}, got {self.curve!r}")

    def rotation_speed(self, r_kpc):
        """Circular speed V(R) in km/s at disk-plane radius ``r_kpc`` (kpc): :func:`arctan_curve` or
        :func:`polyex_curve`. jnp."""
        if self.curve == "arctan":
            return arctan_curve(r_kpc, self.v_flat_kms, self.r_turn_kpc)
        return polyex_curve(r_kpc, self.v_flat_kms, self.r_turn_kpc, self.polyex_alpha)

    def describe(self) -> dict:
        """The parameters as a plain dict (for metadata)."""
        return {"v_flat_kms": self.v_flat_kms, "r_turn_kpc": self.r_turn_kpc, "sigma_kms": self.sigma_kms,
                "curve": self.curve, "polyex_alpha": self.polyex_alpha}


def disk_kinematics(log_mhi: float, log_mstar: float, r_d_kpc: float, btfr_offset_dex: float = 0.0,
                    x_turn: float = X_TURN_DEFAULT, sigma_kms: float = SIGMA_HI_KMS, curve: str = "arctan",
                    polyex_alpha: float = 0.0, relation: BaryonicTullyFisher = LELLI2019) -> DiskKinematics:
    """:class:`DiskKinematics` of a disk from its masses and scale length.

    V_flat from :func:`vflat_kms` (Lelli et al. 2019 BTFR with M_b = M* + 1.33 M_HI, plus ``btfr_offset_dex``);
    turnover radius x_turn r_d (kpc; x_turn = 1 is this package's assumption, docs/velocity.md); dispersion
    ``sigma_kms`` (km/s, default Mogotsi et al. 2016). ``log_mhi``, ``log_mstar`` in log10 Msun; ``r_d_kpc`` the
    HI disk's scale length (``HIDisk.r_d_kpc()``).
    """
    lm = in_range("log_mhi", log_mhi, 4.0, 13.0, unit="(log10 Msun)")
    ls = in_range("log_mstar", log_mstar, 4.0, 13.0, unit="(log10 Msun)")
    rd = in_range("r_d_kpc", r_d_kpc, 0.0, None, lo_open=True, unit="kpc")
    xt = in_range("x_turn", x_turn, 0.0, None, lo_open=True)
    off = in_range("btfr_offset_dex", btfr_offset_dex, -1.0, 1.0, unit="dex")
    v = float(vflat_kms(ls, lm, off, relation))
    return DiskKinematics(v_flat_kms=v, r_turn_kpc=xt * rd, sigma_kms=sigma_kms, curve=curve,
                          polyex_alpha=polyex_alpha)


def doppler_factor(u_kms):
    """1 + z_kin of a source-frame line-of-sight velocity u (km/s, positive receding): sqrt((1 + b)/(1 - b)),
    b = u/c (special-relativistic longitudinal Doppler effect). jnp."""
    b = jnp.asarray(u_kms, dtype=float) / C_KMS
    return jnp.sqrt((1.0 + b) / (1.0 - b))


def observed_frequency_mhz(u_kms, z):
    """Observed frequency (MHz) of HI emitted with source-frame line-of-sight velocity u (km/s) by a source at
    redshift z: nu = nu_HI / [(1 + z) (1 + z_kin(u))] (redshifts compose multiplicatively; :func:`doppler_factor`),
    nu_HI = :data:`~hilens_infer.constants.NU_HI_MHZ`. u = 0 is the systemic velocity. jnp."""
    return NU_HI_MHZ / ((1.0 + jnp.asarray(z, dtype=float)) * doppler_factor(u_kms))


def source_velocity_kms(nu_mhz, z):
    """Inverse of :func:`observed_frequency_mhz`: the source-frame velocity u (km/s) observed at ``nu_mhz``.
    With k = nu_HI / ((1 + z) nu) = 1 + z_kin, u = c (k^2 - 1)/(k^2 + 1). NumPy float64."""
    k = NU_HI_MHZ / ((1.0 + float(z)) * np.asarray(nu_mhz, dtype=np.float64))
    return C_KMS * (k * k - 1.0) / (k * k + 1.0)


def radio_velocity_kms(nu_mhz):
    """Radio-convention velocity (km/s) of an observed frequency: c (1 - nu / nu_HI) (the radio definition,
    e.g. Meyer et al. 2017, PASA 34, e052). NumPy float64."""
    return C_KMS * (1.0 - np.asarray(nu_mhz, dtype=np.float64) / NU_HI_MHZ)


def optical_velocity_kms(nu_mhz):
    """Optical-convention velocity (km/s) of an observed frequency: c (nu_HI / nu - 1) = c z_obs (the optical
    definition, e.g. Meyer et al. 2017, PASA 34, e052). NumPy float64."""
    return C_KMS * (NU_HI_MHZ / np.asarray(nu_mhz, dtype=np.float64) - 1.0)
