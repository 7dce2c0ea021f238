"""HI line fluxes in the units analysts quote, converted to the package's Jy Hz: :func:`flux_to_jyhz` (the one
converter every flux input goes through), :func:`parse_flux` (text such as ``"12 mJy km/s"``),
:func:`jyhz_per_jy_kms` (the factor of a velocity-integrated flux) and :data:`VELOCITY_CONVENTIONS`.

Accepted (any astropy unit of the same physical type, with SI/metric prefixes):

* a plain number: Jy Hz, the package's unit (METHOD.md "Forward model");
* an energy flux: W m^-2 (1 Jy Hz = 1e-26 W m^-2 exactly, the definition of the jansky), erg s^-1 cm^-2, ...;
* a frequency-integrated flux density: Jy Hz, mJy MHz, ...;
* a velocity-integrated flux density: Jy km/s, mJy km/s, ... This needs the source redshift z and a velocity
  convention. The line is at nu_obs = nu_HI / (1 + z) (nu_HI = :data:`~hilens_infer.constants.NU_HI_MHZ`), and
  an interval dV of the quoted velocity maps onto the observed-frequency interval dnu (Meyer et al. 2017, PASA
  34, e052, Sects. 2-5, which set out the frequency and velocity forms of the HI mass; c in km/s):

  - ``"rest"`` (default): V is the velocity in the source's rest frame (the physical line width, what
    M_HI = 2.35e5 (1+z)^-1 D_L^2 int S dV uses): dnu = nu_obs dV / c, so S[Jy Hz] = S[Jy km/s] nu_obs / c;
  - ``"optical"``: V = c z_obs, the apparent (observer-frame) optical velocity of each channel: dV = c (1+z)
    dnu / nu_obs, so S[Jy Hz] = S[Jy km/s] nu_obs / (c (1 + z)) (the (1+z)^-2 form of the mass equation);
  - ``"radio"``: V = c (nu_HI - nu) / nu_HI, the radio convention, linear in frequency: dV = c dnu / nu_HI, so
    S[Jy Hz] = S[Jy km/s] nu_HI / c, whatever z.

  At z = 0 the three agree: 4738 Jy Hz per Jy km/s, which times 49.7 gives the classic 2.355e5 of
  M_HI = 2.355e5 D^2 int S dV [Msun, Mpc, Jy km/s]. Which one a catalogue uses is the analyst's to know: the velocity columns of
  spectral cubes are often "optical" (``VOPT``) or "radio" (``VRAD``); widths quoted as physical rotation
  widths are "rest". The default follows the issue that asked for this converter (S = S_v nu_obs / c).
  The equations above are derived here from the definitions of each velocity; Meyer et al. (2017) give the
  same forms but their equation numbers were not re-checked against the paper for this module.
"""
from __future__ import annotations

import math

import numpy as np

from .constants import C_KMS, NU_HI_MHZ
from .errors import InputError

#: velocity conventions of a velocity-integrated flux (module docstring)
VELOCITY_CONVENTIONS = ("rest", "optical", "radio")
#: the accepted units, as error messages and help texts name them
ACCEPTED_UNITS = ("a plain number (Jy Hz)", "Jy Hz", "W m^-2 (or any energy flux, e.g. erg s^-1 cm^-2)",
                  "Jy km/s", "mJy km/s (or any flux density x velocity)")
#: 1 Jy Hz in W m^-2 (1 Jy = 1e-26 W m^-2 Hz^-1, exact)
W_M2_PER_JYHZ = 1e-26


def _accepted() -> str:
    return ", ".join(ACCEPTED_UNITS)


def check_convention(convention: str, what: str = "flux") -> str:
    """``convention`` if it is one of :data:`VELOCITY_CONVENTIONS`, else an InputError naming ``what``."""
    if convention not in VELOCITY_CONVENTIONS:
        raise InputError(f"{what}: velocity convention must be one of {', '.join(VELOCITY_CONVENTIONS)}, "
                         f"got {convention!r}")
    return convention


def jyhz_per_jy_kms(z, convention: str = "rest", *, what: str = "flux"):
    """Jy Hz per Jy km/s of a velocity-integrated HI flux at redshift ``z`` (module docstring for the formulas;
    Meyer et al. 2017, PASA 34, e052): ``"rest"`` nu_HI / ((1+z) c), ``"optical"`` nu_HI / ((1+z)^2 c),
    ``"radio"`` nu_HI / c, with nu_HI in Hz and c in km/s. ``z`` >= 0 (scalar or array); ``what`` names the
    input in errors."""
    check_convention(convention, what)
    if z is None:
        raise InputError(f"{what}: a velocity-integrated flux (Jy km/s) needs the source redshift z to convert to "
                         f"Jy Hz (nu_obs = nu_HI / (1 + z)); give z (or emulators that carry z_source)")
    zz = np.asarray(z, dtype=float)
    if not np.all(np.isfinite(zz)) or np.any(zz < 0):
        raise InputError(f"{what}: redshift z must be finite and >= 0, got {z!r}")
    nu_hi_hz = NU_HI_MHZ * 1e6
    power = {"rest": 1.0, "optical": 2.0, "radio": 0.0}[convention]
    out = nu_hi_hz / C_KMS / (1.0 + zz) ** power
    return float(out) if np.ndim(out) == 0 else out


def parse_flux(text, *, what: str = "flux"):
    """A flux written as text: ``"12.5"`` (Jy Hz), ``"12.5 Jy Hz"``, ``"3e-20 W m^-2"``, ``"40 mJy km/s"``.
    Returns a float (a plain number: Jy Hz) or an astropy Quantity of an accepted kind (module docstring);
    anything else is an InputError naming ``what`` (e.g. ``--flux``) and the accepted units."""
    s = str(text).strip()
    try:
        return float(s)
    except ValueError:
        pass
    from astropy import units as u

    try:
        q = u.Quantity(s)
    except (TypeError, ValueError) as exc:
        reason = str(exc).split(".")[0]
        raise InputError(f"{what}: cannot read {s!r} as a flux ({reason}); accepted: {_accepted()}; e.g. '12.5', "
                         f"'3e-20 W m^-2', '40 mJy km/s'") from None
    _kind(q, what)
    return q


def _kind(q, what: str) -> str:
    """'energy' (Jy Hz, W m^-2, ...), 'velocity' (Jy km/s, ...) or an InputError naming ``what``."""
    from astropy import units as u

    unit = q.unit
    if unit.is_equivalent(u.W / u.m ** 2):
        return "energy"
    if unit.is_equivalent(u.Jy * u.km / u.s):
        return "velocity"
    if unit == u.dimensionless_unscaled:
        return "plain"
    raise InputError(f"{what}: unit {unit.to_string()!r} is not a flux unit; accepted: {_accepted()}")


def flux_to_jyhz(value, z=None, *, convention: str = "rest", what: str = "flux"):
    """``value`` in Jy Hz [float, or an array for array input].

    ``value``: a number or array (already Jy Hz, returned as float / float array), an astropy Quantity of an
    energy flux or a velocity-integrated flux density, or text (:func:`parse_flux`). ``z``: the source redshift,
    needed only for a velocity-integrated flux; ``convention``: its velocity convention (``"rest"``,
    ``"optical"``, ``"radio"``; module docstring). Conversion: energy fluxes by the jansky's definition
    (1 Jy Hz = 1e-26 W m^-2); velocity-integrated ones by S[Jy Hz] = S[Jy km/s] x :func:`jyhz_per_jy_kms`
    (Meyer et al. 2017, PASA 34, e052). ``what`` names the input (``--flux``, ``sigma_jyhz``, ...) in errors.
    """
    check_convention(convention, what)
    if isinstance(value, (str, bytes)):
        value = parse_flux(value.decode() if isinstance(value, bytes) else value, what=what)
    if not hasattr(value, "unit"):
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"{what}: expected a number (Jy Hz), an astropy Quantity or text such as "
                             f"'40 mJy km/s', got {value!r}") from None
        return float(a) if a.ndim == 0 else a
    from astropy import units as u

    kind = _kind(value, what)
    if kind == "plain":
        a = np.asarray(value.to_value(u.dimensionless_unscaled), dtype=float)
    elif kind == "energy":
        a = np.asarray(value.to_value(u.W / u.m ** 2), dtype=float) / W_M2_PER_JYHZ
    else:
        a = np.asarray(value.to_value(u.Jy * u.km / u.s), dtype=float) * jyhz_per_jy_kms(z, convention, what=what)
    return float(a) if a.ndim == 0 else a


def is_plain(value) -> bool:
    """True when ``value`` carries no unit (a number, array or numeric text): it is Jy Hz as it stands."""
    if hasattr(value, "unit"):
        return False
    if isinstance(value, (str, bytes)):
        try:
            float(value)
        except ValueError:
            return False
    return True


def describe_flux(value) -> str:
    """``value`` as given (for provenance): ``'12.5 Jy Hz'`` for a plain number, the Quantity's text otherwise."""
    if hasattr(value, "unit"):
        return f"{value.value:g} {value.unit.to_string()}" if np.ndim(value.value) == 0 else str(value)
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return f"{v:g} Jy Hz" if math.isfinite(v) else str(value)
