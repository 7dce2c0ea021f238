"""Potential records and their Lenstool parameter conversions.

:class:`LenstoolPotential` (one potential in Lenstool's units and frame), ``build_potential``
(one ``potentiel`` block -> a potential, with the checks and unit conversions below), the
supported and known profile numbers, the accepted keys, ``potential_fingerprint`` (cache keys)
and the shared helpers ``pow10`` (scaling relations) and ``TOL_Z`` (plane grouping).

Conventions
-----------
* **Ellipticity**: ``ellipticite`` is the *mass* ellipticity e = (a^2 - b^2)/(a^2 + b^2); the dPIE
  deflection uses eps = (a - b)/(a + b) = (1 - sqrt(1 - e^2))/e (``set_lens.c``, ``update_epot.c``,
  Kassiola & Kovner 1993), and Lenstool switches to the circular formula when eps <= 2e-4
  (``e_grad.c``, case 81).
* **Orientation**: ``angle_pos`` in degrees, major axis counter-clockwise from +x (West) towards
  +y (North) (``e_grad.c``: the offsets are rotated by theta, Q.x = P.x cos + P.y sin); hence the
  sky position angle East of North is PA = angle_pos + 90 deg (mod 180).
* **Radii**: ``core_radius`` / ``cut_radius`` in arcsec; their ``_kpc`` twins win when present
  and are converted at each potential's own ``z_lens`` with the model's cosmology
  (``set_lens.c``: rc = rckpc / (d0/h * D_A(z)), i.e. kpc / (kpc per arcsec)).
* **Strength**: b0 = 6 pi (v_disp / c)^2 (radians; x 206264.8 for arcsec) (``set_lens.c``,
  ``set_dynamics``: ``b0 = 6.*pia_c2*sigma*sigma``); the dPIE deflection is
  b0 s/(s - a) [I(a) - I(s)] with I the Kassiola & Kovner PIEMD function (``e_grad.c``, ``ci05``),
  s = cut, a = core radius. D_LS/D_S is not in b0: the summed deflection of a plane is scaled by
  the D_LS/D_S of that plane (``o_dpl.c``: ps = C - dr * Grad).
* **External shear** (profil 14, ``e_grad.c`` case 14; ``r_potentiel.c`` reads ``gamma`` into the
  same slot as ``ellipticite``): in the frame rotated by theta = ``angle_pos``,
  alpha = (gamma x', -gamma y'), i.e. psi = gamma/2 (x'^2 - y'^2): shear gamma1 + i gamma2 =
  gamma exp(2 i theta) in Lenstool coordinates, images stretched along ``angle_pos``; scaled by
  D_LS/D_S like any potential. ``kappa`` is not a key Lenstool's ``r_potentiel.c`` reads: a
  non-zero value is refused here rather than silently dropped.
* **Required and defaults**: every potential needs ``profil`` and ``z_lens`` (> 0); a dPIE (81) needs
  ``v_disp`` (its mass normalisation: a block without it is an error, never a massless halo) and a cut
  radius (``cut_radius`` or ``cut_radius_kpc``); an external shear (14) needs ``gamma``. The rest take
  Lenstool's defaults: centre ``x_centre = y_centre = 0`` (the reference), ``ellipticite 0``,
  ``angle_pos 0``, ``core_radius 0``, ``mag 0``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import FileFormatError
from .. import profiles as _prof
from .frame import radec_to_lenstool
from .par import ParBlock, ParFile, fmt_loc, entry_value

#: profil numbers this reader evaluates, with what they are
SUPPORTED_PROFILES = {81: "dPIE (truncated PIEMD, Kassiola & Kovner I0.5(a) - I0.5(s))", 14: "external shear"}

# Lenstool profile names for error messages (Lenstool documentation, e_grad.c)
_KNOWN_PROFILES = {
    0: "SIS", 1: "SIS", -1: "SIE", -2: "truncated SIE", 2: "SIS", 3: "power law with core",
    4: "elliptical isothermal with core (potential ellipticity)", 41: "truncated profil 4", 5: "Hubble-like",
    6: "power law", 7: "point mass", 8: "PIEMD (no cut)", 81: "dPIE", 82: "PIEMD with shallow centre",
    83: "EMD 3/2", 84: "EMD isothermal + 3/2", 85: "EMD 1", 86: "EMD 1 truncated", 87: "EMD mixture",
    88: "EMD mixture", 89: "EMD mixture", 9: "mass sheet", 10: "spline", 11: "1/r^4 mass", 12: "NFW",
    121: "triaxial NFW", 13: "Sersic", 14: "external shear", 15: "Einasto", 16: "Hernquist",
}

# potentiel keys Lenstool's r_potentiel.c reads (plus kappa, present in the CATS files)
_POTENTIAL_KEYS = {
    "profil": "profil", "profile": "profil", "nid": "nid",
    "x_centre": "x", "y_centre": "y", "x_centre_wcs": "x_wcs", "y_centre_wcs": "y_wcs",
    "ellipticite": "emass", "ellipticity": "emass", "gamma": "emass", "ellip_pot": "epot",
    "angle_pos": "theta", "phi": "phi",
    "core_radius": "rc", "scale_radius": "rc", "re": "rc",
    "core_radius_kpc": "rc_kpc", "scale_radius_kpc": "rc_kpc", "re_kpc": "rc_kpc",
    "cut_radius": "rcut", "virial_radius": "rcut", "r200": "rcut",
    "cut_radius_kpc": "rcut_kpc", "virial_radius_kpc": "rcut_kpc", "r200_kpc": "rcut_kpc",
    "v_disp": "sigma", "sigma_e": "sigma",
    "exponent": "alpha", "alpha": "alpha", "exposant": "alpha", "n": "alpha",
    "beta": "beta", "concentration": "beta", "c": "beta", "rc_slope": "rcslope",
    "z_lens": "z", "pmass": "pmass", "rhos": "pmass",
    "masse": "masse", "m200": "masse", "mass": "masse", "kappa": "kappa",
}
# keys meaningful for the supported profiles; others must be absent or zero
_USED_KEYS = {81: {"profil", "nid", "x", "y", "x_wcs", "y_wcs", "emass", "epot", "theta", "rc", "rc_kpc", "rcut",
                   "rcut_kpc", "sigma", "z", "mag"},
              14: {"profil", "nid", "x", "y", "x_wcs", "y_wcs", "emass", "theta", "z", "kappa", "mag"}}

TOL_Z = 1e-4   # two potentials are in one plane if their z_lens agree to this


def pow10(x: float) -> float:
    """10**x as a float, inf on overflow (instead of Python's OverflowError)."""
    with np.errstate(over="ignore"):
        return float(np.power(10.0, x))


# =============================================================================================
# potentials
# =============================================================================================
@dataclass(frozen=True)
class LenstoolPotential:
    """One Lenstool potential in Lenstool's own units and frame (x West, y North, arcsec).

    ``emass`` is the mass ellipticity (a^2-b^2)/(a^2+b^2) for profil 81 and the shear gamma for
    profil 14; ``theta_deg`` is ``angle_pos``; ``rc_arcsec``/``rcut_arcsec`` the core and cut
    radii after the ``_kpc`` twins were applied; ``v_disp_kms`` Lenstool's ``v_disp``.
    """

    name: str
    profil: int
    z_lens: float
    x_arcsec: float = 0.0
    y_arcsec: float = 0.0
    emass: float = 0.0
    theta_deg: float = 0.0
    rc_arcsec: float = 0.0
    rcut_arcsec: float = math.inf
    v_disp_kms: float = 0.0
    mag: float = 0.0
    line: int | None = None
    rc_kpc: float | None = None
    rcut_kpc: float | None = None

    @property
    def kind(self) -> str:
        return SUPPORTED_PROFILES.get(self.profil, _KNOWN_PROFILES.get(self.profil, "unknown"))

    @property
    def eps(self) -> float:
        """Kassiola & Kovner deflection ellipticity (a-b)/(a+b) of a dPIE."""
        return float(_prof.dpie_eps_from_lenstool(self.emass))

    @property
    def b0_arcsec(self) -> float:
        """6 pi (v_disp/c)^2 in arcsec (for D_LS/D_S = 1)."""
        return float(_prof.dpie_b0_arcsec(self.v_disp_kms))

    def describe(self) -> dict:
        d = {"name": self.name, "profil": self.profil, "kind": self.kind, "z_lens": self.z_lens,
             "x_arcsec": self.x_arcsec, "y_arcsec": self.y_arcsec}
        if self.profil == 14:
            d.update(gamma=self.emass, angle_pos_deg=self.theta_deg)
        else:
            d.update(ellipticite=self.emass, angle_pos_deg=self.theta_deg, core_radius_arcsec=self.rc_arcsec,
                     cut_radius_arcsec=self.rcut_arcsec, v_disp_kms=self.v_disp_kms, mag=self.mag)
        return d


def potential_fingerprint(p: LenstoolPotential) -> list:
    """The numbers of one potential that enter its deflection (floats exact through JSON's repr)."""
    return [int(p.profil), float(p.z_lens), float(p.x_arcsec), float(p.y_arcsec), float(p.emass),
            float(p.theta_deg), float(p.rc_arcsec), float(p.rcut_arcsec), float(p.v_disp_kms)]


def build_potential(par: ParFile, block: ParBlock, kpc_of, ref) -> LenstoolPotential:
    """Interpret one ``potentiel`` block (module docstring conventions); ``kpc_of(z)``: kpc per arcsec."""
    path = par.path
    vals: dict = {}
    lines: dict = {}
    for e in block.entries:
        if e.key.startswith("mag"):
            canon = "mag"                    # r_potentiel.c: strncmp(second, "mag", 3)
        else:
            canon = _POTENTIAL_KEYS.get(e.key)
        if canon is None:
            raise FileFormatError(path, f"unknown key {e.key!r} in {fmt_loc(block)}: expected one of "
                                        f"{', '.join(sorted(set(_POTENTIAL_KEYS) | {'mag'}))}", e.line)
        if canon == "nid":
            vals[canon] = " ".join(e.values)
        elif canon == "profil":
            vals[canon] = entry_value(path, block, e, 0, int, "an integer profile number")
        else:
            vals[canon] = entry_value(path, block, e)
        lines[canon] = e.line
    name = str(vals.get("nid") or block.label or f"#{block.line}")
    if "profil" not in vals:
        raise FileFormatError(path, f"{fmt_loc(block)} has no 'profil' line (expected e.g. 'profil 81')", block.line)
    prof = vals["profil"]
    if prof not in SUPPORTED_PROFILES:
        what = _KNOWN_PROFILES.get(prof, "unknown profile")
        raise FileFormatError(path, f"{fmt_loc(block)}: profil {prof} ({what}) is not supported; supported: "
                                    + ", ".join(f"{k} ({v})" for k, v in SUPPORTED_PROFILES.items()),
                              lines["profil"])
    for canon, v in vals.items():
        if canon not in _USED_KEYS[prof] and v not in (0, 0.0):
            key = next(e.key for e in block.entries if _POTENTIAL_KEYS.get(e.key) == canon)
            raise FileFormatError(path, f"{key} = {v:g} in {fmt_loc(block)} is not used by profil {prof} "
                                        f"({SUPPORTED_PROFILES[prof]}): expected it absent or 0", lines[canon])
    z = vals.get("z", 0.0)
    if not 0 < z <= 20:
        raise FileFormatError(path, f"{fmt_loc(block)}: expected 0 < z_lens <= 20 (Lenstool: 'No redshift "
                                    f"defined' for 0), got {z:g}", lines.get("z", block.line))
    x = vals.get("x", 0.0)
    y = vals.get("y", 0.0)
    if "x_wcs" in vals or "y_wcs" in vals:
        if ref is None:
            raise FileFormatError(path, f"{fmt_loc(block)} uses x/y_centre_wcs but the file has no "
                                        f"runmode/reference", block.line)
        ra = vals.get("x_wcs", ref[0])
        dec = vals.get("y_wcs", ref[1])
        xw, yw = radec_to_lenstool(ra, dec, ref[0], ref[1])
        x = float(xw) if "x_wcs" in vals else x
        y = float(yw) if "y_wcs" in vals else y
    emass = vals.get("emass", 0.0)
    if "epot" in vals and "emass" not in vals:
        ep = vals["epot"]
        emass = 2.0 * ep / (1.0 + ep * ep)      # set_lens.c: emass from epot
    theta = vals.get("theta", 0.0)
    if prof == 14:
        if "emass" not in vals:
            raise FileFormatError(path, f"{fmt_loc(block)}: profil 14 (external shear) has no 'gamma' line: the "
                                        f"shear strength has no default (expected e.g. 'gamma 0.1')", block.line)
        if vals.get("kappa", 0.0) != 0.0:
            raise FileFormatError(path, f"kappa = {vals['kappa']:g} in {fmt_loc(block)}: Lenstool's profil 14 "
                                        f"has no convergence (r_potentiel.c does not read 'kappa'); expected 0",
                                  lines["kappa"])
        return LenstoolPotential(name=name, profil=14, z_lens=z, x_arcsec=x, y_arcsec=y, emass=emass,
                                 theta_deg=theta, mag=vals.get("mag", 0.0), line=block.line)
    # profil 81
    if not (0.0 <= emass < 1.0):
        raise FileFormatError(path, f"ellipticite = {emass:g} in {fmt_loc(block)}: expected 0 <= e < 1 "
                                    f"(the mass ellipticity (a^2-b^2)/(a^2+b^2))", lines.get("emass", block.line))
    kpc = kpc_of(z)
    rc = vals.get("rc", 0.0)
    rc_kpc = vals.get("rc_kpc")
    if rc_kpc is not None and rc_kpc != 0.0:
        rc = rc_kpc / kpc                      # set_lens.c: the kpc value wins when non-zero
    rcut = vals.get("rcut", math.inf)
    rcut_kpc = vals.get("rcut_kpc")
    if rcut_kpc is not None:
        rcut = rcut_kpc / kpc
    if not math.isfinite(rcut):
        raise FileFormatError(path, f"{fmt_loc(block)}: profil 81 needs cut_radius or cut_radius_kpc "
                                    f"(expected a finite truncation radius)", block.line)
    if not (rc >= 0.0 and rcut > rc):
        raise FileFormatError(path, f"{fmt_loc(block)}: expected 0 <= core radius < cut radius, got "
                                    f"{rc:g} and {rcut:g} arcsec", lines.get("rcut", lines.get("rcut_kpc", block.line)))
    if "sigma" not in vals:
        # Lenstool's set_dynamics derives b0 from v_disp only; without it the potential would have no mass
        raise FileFormatError(path, f"{fmt_loc(block)}: profil 81 (dPIE) has no 'v_disp' line: its mass "
                                    f"normalisation has no default (expected e.g. 'v_disp 1000.' in km/s)", block.line)
    sigma = vals["sigma"]
    if sigma < 0:
        raise FileFormatError(path, f"v_disp = {sigma:g} in {fmt_loc(block)}: expected >= 0 km/s", lines["sigma"])
    return LenstoolPotential(name=name, profil=81, z_lens=z, x_arcsec=x, y_arcsec=y, emass=emass,
                             theta_deg=theta, rc_arcsec=rc, rcut_arcsec=rcut, v_disp_kms=sigma,
                             mag=vals.get("mag", 0.0), line=block.line,
                             rc_kpc=rc * kpc, rcut_kpc=rcut * kpc)
