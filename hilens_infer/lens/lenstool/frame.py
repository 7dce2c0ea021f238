"""Lenstool coordinates and cosmology: the frame conversions and the model's cosmology.

Lenstool's relative coordinates <-> RA/Dec (NumPy) and <-> the internal TAN frame (JAX, exact);
the reference point of a ``.par`` file (``runmode/reference``, ``par_reference``); its cosmology
(:func:`lenstool_cosmology`, Lenstool's defaults without a ``cosmologie`` block) and the memoised
kpc-per-arcsec of that cosmology (``kpc_function``).

Conventions
-----------
* **Relative coordinates** (``set_potfile.c``, ``r_potentiel.c`` for ``x_centre_wcs``):
  x = -(RA - RA0) * 3600 * cos(Dec0), y = (Dec - Dec0) * 3600, in arcsec, **+x West, +y North**,
  cos of the *reference* Dec: a plain linear offset, not a projection. (RA - RA0 is wrapped to
  [-180, 180) deg here; Lenstool does not wrap.) ``runmode/reference 3 RA0 Dec0`` (or mode 1)
  fixes (RA0, Dec0). Image catalogues without a ``#REFERENCE`` line, or with ``#REFERENCE 0``,
  hold absolute RA/Dec in degrees (``set_potfile.c``: "Default, absolute wcs coordinates");
  ``#REFERENCE 1|3 RA Dec`` means relative arcsec about that point.
* **The model in the internal frame**: :class:`LenstoolModel` has ``frame = SkyFrame(RA0, Dec0)``
  (TAN, x East, y North). Every evaluation converts internal offsets -> RA/Dec -> Lenstool
  coordinates, evaluates there exactly as Lenstool does, and maps source positions back the same
  way. (The two frames differ by ~tan(Dec0) x y / 206265, 0.05" at 100" from the reference of
  Abell S1063, so a plain sign flip of x would not do.) ``deflection_arcsec`` returns the
  Lenstool deflection transformed by the exact local Jacobian of that map; the lens equation
  applied to it agrees with ``source_positions`` to second order in alpha / 206265 (6
  milliarcsec at most over the central 120" x 120" of Abell 2744 at z_s = 2).
* **Cosmology** (``r_cosmologie.c``, ``set_default.c``): the file's ``cosmologie`` block (``H0``,
  ``omegaM``/``omega``, ``omegaX``/``lambda``, ``wX``, ``wa``; ``omegaK 0`` means flat with
  omegaX = 1 - omegaM); without a block Lenstool's defaults H0 = 50, omegaM = 1, omegaX = 0.
  The model carries it (:attr:`LenstoolModel.cosmology`) and uses it for the kpc <-> arcsec
  conversions of its own radii.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ...constants import ARCSEC_PER_RAD
from ...cosmology import Cosmology
from ...errors import FileFormatError
from .par import ParFile, fmt_loc, entry_value

#: Lenstool's defaults without a cosmologie block (set_default.c)
LENSTOOL_DEFAULT_COSMOLOGY = {"H0": 50.0, "omegaM": 1.0, "omegaX": 0.0, "wX": -1.0, "wa": 0.0}


# =============================================================================================
# coordinates
# =============================================================================================
def radec_to_lenstool(ra_deg, dec_deg, ra0_deg: float, dec0_deg: float):
    """(RA, Dec) in degrees -> Lenstool relative arcsec (x West, y North; module docstring), NumPy."""
    dra = (np.asarray(ra_deg, dtype=float) - ra0_deg + 180.0) % 360.0 - 180.0
    x = -dra * 3600.0 * math.cos(math.radians(dec0_deg))
    y = (np.asarray(dec_deg, dtype=float) - dec0_deg) * 3600.0
    return x, y


def lenstool_to_radec(x_arcsec, y_arcsec, ra0_deg: float, dec0_deg: float):
    """Inverse of :func:`radec_to_lenstool` (RA in [0, 360))."""
    ra = ra0_deg - np.asarray(x_arcsec, dtype=float) / (3600.0 * math.cos(math.radians(dec0_deg)))
    dec = dec0_deg + np.asarray(y_arcsec, dtype=float) / 3600.0
    return np.mod(ra, 360.0), dec


def internal_to_lt(x, y, ra0: float, dec0: float):
    """Internal TAN offsets (x East, y North, arcsec) -> Lenstool coordinates (JAX, exact)."""
    d0 = math.radians(dec0)
    s0, c0 = math.sin(d0), math.cos(d0)
    xi = jnp.asarray(x, dtype=jnp.float64) / ARCSEC_PER_RAD
    eta = jnp.asarray(y, dtype=jnp.float64) / ARCSEC_PER_RAD
    den = c0 - eta * s0
    dra = jnp.arctan2(xi, den)
    dec = jnp.arctan2(s0 + eta * c0, jnp.sqrt(xi * xi + den * den))
    return -dra * ARCSEC_PER_RAD * c0, (dec - d0) * ARCSEC_PER_RAD


def lt_to_internal(xl, yl, ra0: float, dec0: float):
    """Lenstool coordinates -> internal TAN offsets (JAX, exact inverse of :func:`internal_to_lt`)."""
    d0 = math.radians(dec0)
    s0, c0 = math.sin(d0), math.cos(d0)
    dra = -jnp.asarray(xl, dtype=jnp.float64) / (ARCSEC_PER_RAD * c0)
    dec = d0 + jnp.asarray(yl, dtype=jnp.float64) / ARCSEC_PER_RAD
    sd, cd = jnp.sin(dec), jnp.cos(dec)
    cdra = jnp.cos(dra)
    cosc = s0 * sd + c0 * cd * cdra
    xi = cd * jnp.sin(dra) / cosc
    eta = (c0 * sd - s0 * cd * cdra) / cosc
    return xi * ARCSEC_PER_RAD, eta * ARCSEC_PER_RAD


def _parse_sexagesimal(tok: str, hours: bool) -> float:
    parts = [float(p) for p in tok.replace(":", " ").split()]
    if not parts or len(parts) > 3:
        raise ValueError(tok)
    if len(parts) == 1:
        return parts[0]
    sign = -1.0 if tok.strip().startswith("-") else 1.0
    v = abs(parts[0]) + (parts[1] / 60.0 if len(parts) > 1 else 0.0) + (parts[2] / 3600.0 if len(parts) > 2 else 0.0)
    return sign * v * (15.0 if hours else 1.0)


def par_reference(par: ParFile):
    """The ``runmode`` block's ``reference 1|3 RA Dec`` of a ``.par`` file: ((RA, Dec) deg, the entry's line), or
    (None, None) without one; a mode other than 1 or 3 or a malformed entry is a :class:`FileFormatError`."""
    b = par.first("runmode")
    if b is None:
        return None, None
    e = b.find("reference")
    if e is None:
        return None, None
    mode = entry_value(par.path, b, e, 0, int, "a reference mode (1 or 3)")
    if mode not in (1, 3):
        raise FileFormatError(par.path, f"runmode/reference mode {mode} is not supported (expected 1 or 3: "
                                        f"'reference 3 RA_deg Dec_deg')", e.line)
    if len(e.values) < 3:
        raise FileFormatError(par.path, "runmode/reference expects 'reference 3 RA Dec'", e.line)
    try:
        ra = _parse_sexagesimal(e.values[1], hours=":" in e.values[1])
        dec = _parse_sexagesimal(e.values[2], hours=False)
    except ValueError:
        raise FileFormatError(par.path, f"runmode/reference expects RA and Dec (degrees), got {e.values[1:]!r}",
                              e.line) from None
    if not (0.0 <= ra < 360.0 and -90.0 < dec < 90.0):
        raise FileFormatError(par.path, f"runmode/reference: expected 0 <= RA < 360 and |Dec| < 90 deg, got "
                              f"{ra}, {dec}", e.line)
    return (ra, dec), e.line


# =============================================================================================
# cosmology
# =============================================================================================
def lenstool_cosmology(par: ParFile) -> tuple:
    """The :class:`Cosmology` of a .par file (its ``cosmologie`` block, else Lenstool's defaults) and a description."""
    b = par.first("cosmologie")
    vals = dict(LENSTOOL_DEFAULT_COSMOLOGY)
    omega_k = None
    model_id = 1
    source = "Lenstool defaults (no cosmologie block)"
    if b is not None:
        source = f"cosmologie block (line {b.line})"
        for e in b.entries:
            if e.key == "model":
                model_id = entry_value(par.path, b, e, 0, int)
            elif e.key == "H0":
                vals["H0"] = entry_value(par.path, b, e)
            elif e.key in ("omegaM", "omega"):
                vals["omegaM"] = entry_value(par.path, b, e)
            elif e.key in ("omegaX", "lambda"):
                vals["omegaX"] = entry_value(par.path, b, e)
            elif e.key in ("wX", "q", "w0"):
                vals["wX"] = entry_value(par.path, b, e)
            elif e.key in ("wa", "n", "delta", "w1"):
                vals["wa"] = entry_value(par.path, b, e)
            elif e.key == "omegaK":
                omega_k = entry_value(par.path, b, e)
            # other keys: kept visible in metadata (ParBlock), not used by Lenstool either
        if model_id != 1 and (vals["wX"] != -1.0 or vals["wa"] != 0.0):
            e = b.find("model")
            raise FileFormatError(par.path, f"cosmologie model {model_id} with wX/wa is not supported "
                                            f"(expected model 1: w0-wa dark energy)", e.line if e else b.line)
        if vals["H0"] <= 0 or vals["omegaM"] < 0:
            raise FileFormatError(par.path, f"cosmologie in {fmt_loc(b)}: expected H0 > 0 and omegaM >= 0, "
                                            f"got H0={vals['H0']}, omegaM={vals['omegaM']}", b.line)
    if omega_k == 0.0:
        vals["omegaX"] = 1.0 - vals["omegaM"]    # r_cosmologie.c: omegaK 0 means flat
    try:
        cosmo = Cosmology.from_params(h0=vals["H0"], om0=vals["omegaM"], ode0=vals["omegaX"], w0=vals["wX"],
                                      wa=vals["wa"])
    except Exception as exc:    # astropy raises several types for unphysical parameters
        raise FileFormatError(par.path, f"cosmologie: not a valid cosmology ({exc})", b.line if b else None) from None
    desc = dict(vals, source=source, omegaK_keyword=omega_k)
    return cosmo, desc


def kpc_function(cosmo: Cosmology, path: str | None = None):
    """A memoised z -> kpc per arcsec of ``cosmo`` (astropy calls are slow); a non-finite or
    non-positive distance is a FileFormatError naming ``path`` (the cosmology is unusable there)."""
    cache: dict = {}

    def kpc_of(z: float) -> float:
        z = float(z)
        v = cache.get(z)
        if v is None:
            try:
                with np.errstate(all="ignore"):
                    v = float(cosmo.kpc_per_arcsec(z))
            except Exception:   # astropy raises various types for unphysical cosmologies
                v = float("nan")
            if not (math.isfinite(v) and v > 0):
                raise FileFormatError(path or "<model>", f"the model's cosmology ({cosmo.name}) gives no valid "
                                                         f"angular-diameter distance to z = {z:g}")
            cache[z] = v
        return v

    return kpc_of
