"""Lenstool models: the ``.par`` reader, Lenstool's conventions, MCMC realisations and image checks.

What is here
------------
* :func:`read_par` parses a Lenstool parameter file into blocks (:class:`ParFile`);
  :func:`read_lenstool` / :func:`load_lens_model` build a :class:`LenstoolModel` from it, a
  ``LensModel`` (``lens/base.py``) in the internal frame.
* :func:`read_bayes` reads ``bayes.dat`` / ``bayestot.dat`` MCMC samples;
  :meth:`LenstoolModel.realisation` and :meth:`LenstoolModel.random_realisations` turn them into
  lens models (checked against the free parameters of ``bestopt.par``).
* :func:`read_image_catalogue` reads multiple-image catalogues (``mul_*.cat``), :func:`read_chires`
  Lenstool's own residuals (``chires.dat``), and :func:`check_images` recomputes them.
* ``potfile`` blocks of a model file (``bestopt.par``) are expanded into their clumps with the
  scaling relations below, so ``bestopt.par`` rebuilds ``best.par`` (to 1e-6" for Abell 370).

Verification (``tests/test_lenstool.py``): Abell 370's per-system rmss / rmsi match
``chires.dat`` to 1.8 % / 1.5 % (worst system), per-image offsets to 0.035"; the image-plane
chi2 (sigma = 0.5") of all four shared CATS models matches the ``#Chi2pos`` of their
``best.par`` to 0.3 %; MCMC realisations reproduce ``bayes.dat``'s ``Chi2`` column (0.1-0.4 %
for Abell 370 and S1063; Abell 2744's ``bayestot.dat`` rows scatter by up to 10 %, cause not found).

Evaluation (``LenstoolPlane.deflection_lt``, used by every method): one jitted function per plane
with the parameters as arguments (realisations reuse the compilation); points in chunks of
:data:`_POINT_CHUNK` (``lax.map``), ``lax.scan`` over potentials, the elliptical dPIE evaluated with
a vectorisable ln(|P|^2/|Q|^2) (:func:`~hilens_infer.lens.profiles.log_ratio`, custom JVP) and atan2 (:func:`~hilens_infer.lens.profiles.atan2_vec`)
instead of XLA's scalar float64 ``log``/``atan2`` calls, and its shared intermediates materialised
once per potential (see :func:`~hilens_infer.lens.profiles.dpie_deflection_prepared`). Results equal the
:mod:`~hilens_infer.lens.profiles` kernels to < 1e-12 relative (measured <= 6e-13, for a plane
whose total deflection is 2000 x smaller than its potentials'; ~1e-14 elsewhere), derivatives
included; ``benchmarks/lenstool_eval.py`` times it (Abell 2744, 258 potentials, 1500^2 points).

Conventions (established from the classic Lenstool C source, files named below, as stored in
the public Lenstool repositories; every one is checked against Lenstool's own ``chires.dat`` for
Abell 370 in ``tests/test_lenstool.py``)
------------------------------------------------------------------------------------------------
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
* **Cosmology** (``r_cosmologie.c``, ``set_default.c``): the file's ``cosmologie`` block (``H0``,
  ``omegaM``/``omega``, ``omegaX``/``lambda``, ``wX``, ``wa``; ``omegaK 0`` means flat with
  omegaX = 1 - omegaM); without a block Lenstool's defaults H0 = 50, omegaM = 1, omegaX = 0.
  The model carries it (:attr:`LenstoolModel.cosmology`) and uses it for the kpc <-> arcsec
  conversions of its own radii.
* **Which cosmology traces rays**: ``source_positions(x, y, z_source, cosmology=None)`` uses the
  **model's** cosmology when ``cosmology`` is None, which reproduces Lenstool. The project's
  science layer (METHOD.md: Planck 2015) must pass ``Cosmology.planck15()`` explicitly; only the
  distance ratios (D_LS/D_S, and D_ij/D_j between planes) change then, the potentials stay as
  fitted (in arcsec). The size of that change, measured in ``tests/test_lenstool.py``
  (``test_planck15_versus_model_cosmology``) for Abell 370 (z_l = 0.375, model H0 = 70,
  Om = 0.3): D_LS/D_S drops by 0.24 % at z_s = 0.725, 0.23 % at 1.06, 0.19 % at 3 and 0.17 % at
  6; the point magnification of the five Great Arc images (system 2, z = 0.725) changes by
  -4.6 % to +9.2 % (those images lie next to the critical curve), that of the triple image of
  system 6 (z = 1.06) by < 0.6 %.
* **Several lens planes**: potentials are grouped by ``z_lens``; each group is a lens plane
  (:class:`LenstoolPlane`), and rays are traced with the recursive multi-plane equation
  (:mod:`hilens_infer.lens.multiplane`). Planes at or behind the source do not act (as
  Lenstool's ``e_grad_gal`` skips clumps with z_lens >= z_image). Abell 370 (CATS v4) puts the
  30 members of the ``galsort_z1Group.cat`` group at z = 1.05: a single-plane evaluation (all
  at z = 0.375) misses ``chires.dat`` by up to 9 % (rmss) and 14 % (rmsi) for the systems behind
  z = 1.05, the multi-plane one reproduces it to < 2 %.
* **Image-system residuals** (``o_chi.c``, ``chi2_img`` under ``#ifdef CHIRES``; ``e_unlens.c``):
  images are grouped into systems by their id minus its last character (``indexCmp``: "2.1" and
  "2.3" are system "2."); each image is mapped to the source plane with its system's redshift;
  the barycentre B of a system's sources is weighted by |mu_i| of each image in the 2017 CATS
  builds that wrote these ``chires.dat`` files (``barycentre="magnification"``; the plain mean
  of the public ``bcentlist``, ``barycentre="mean"``, and ``weight_baryc.c``'s sqrt|mu| both miss
  ``chires.dat`` by >10 %); rmss = sqrt(mean_i |beta_i - B|^2); the predicted image of each
  observed image is the image of B found by a local search started at the observed position
  (``unlens_bc_single``; here: Newton's method on beta(theta) = B from the observed position),
  rmsi = sqrt(sum_i |theta_pred,i - theta_obs,i|^2 / n_found), an image not found counting as
  zero offset and not in n_found (as Lenstool).
* **bayes.dat** columns (``#``-lines, in order): ``#Nsample``, ``#ln(Lhood)``, then per optimised
  potential ``#NAME : x (arcsec)``, ``y (arcsec)``, ``emass`` (or ``gamma`` for profil 14),
  ``theta (deg)``, ``rc (arcsec|kpc)``, ``sigma (km/s)``, ``rcut (arcsec|kpc)``; then
  ``#Redshift of IMAGE`` for optimised system redshifts; then ``#PotN rcut (arcsec)`` /
  ``#PotN sigma (km/s)`` for the scaling relation of the N-th potfile; last ``#Chi2``. A potfile
  member (a potential of ``best.par`` named after a catalogue id of that potfile, at its
  ``zlens``) scales as sigma = sigma* 10^(0.4 (mag0 - mag) / vdslope), rcut = rcut*
  10^(0.4 (mag0 - mag) 2 / slope) (``set_potfile.c``, ``scale_pot``).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ...cosmology import ARCSEC_PER_RAD, Cosmology
from ...errors import FileFormatError, InputError, read_text_lines
from ...sky import SkyFrame
from .. import profiles as _prof
from ..base import check_source_behind
from ..multiplane import MultiPlaneLens, trace_with_ratios

__all__ = [
    "ParEntry", "ParBlock", "ParFile", "read_par",
    "LenstoolPotential", "LenstoolPlane", "LenstoolModel", "read_lenstool", "load_lens_model",
    "lenstool_cosmology", "radec_to_lenstool", "lenstool_to_radec",
    "BayesColumn", "BayesSamples", "read_bayes", "free_parameters",
    "MultipleImage", "ImageCatalogue", "read_image_catalogue",
    "ChiresImage", "ChiresSystem", "ChiresTable", "read_chires", "redshifts_from_chires",
    "SystemCheck", "ImageCheck", "check_images",
    "SUPPORTED_PROFILES",
]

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

#: Lenstool's defaults without a cosmologie block (set_default.c)
LENSTOOL_DEFAULT_COSMOLOGY = {"H0": 50.0, "omegaM": 1.0, "omegaX": 0.0, "wX": -1.0, "wa": 0.0}

# top-level sections of a .par file (Lenstool init_grille.c and documentation)
_SECTIONS = {
    "runmode", "image", "source", "grille", "cline", "grande", "observation", "champ", "cosmologie",
    "cosmolimit", "potentiel", "limit", "potfile", "dynfile", "dynamic", "cleanlens", "vfield", "msgrid",
    "shearfield", "shearmap", "time", "fini", "arclet", "frame",
}
# keys that share their name with a section, per block
_KEYS_NAMED_LIKE_SECTIONS = {"runmode": {"image", "source", "time", "arclet", "grille"},
                             "image": {"arclet", "source"}, "source": {"grille"}, "grande": {"source", "image"},
                             "cleanlens": {"image", "source"}}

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

_TOL_Z = 1e-4   # two potentials are in one plane if their z_lens agree to this


def _pow10(x: float) -> float:
    """10**x as a float, inf on overflow (instead of Python's OverflowError)."""
    with np.errstate(over="ignore"):
        return float(np.power(10.0, x))


def _cosmo_key(cosmo: Cosmology) -> str:
    return repr(cosmo.astropy_cosmology)      # astropy's repr lists every parameter


def _fmt_loc(block: "ParBlock") -> str:
    return f"'{block.keyword}{' ' + block.label if block.label else ''}' (line {block.line})"


# =============================================================================================
# the .par tokenizer
# =============================================================================================
@dataclass(frozen=True)
class ParEntry:
    """One ``key values...`` line inside a block (values as written)."""

    key: str
    values: tuple
    line: int


@dataclass
class ParBlock:
    """A block ``keyword [label] ... end`` of a .par file."""

    keyword: str
    label: str | None
    line: int
    entries: list = field(default_factory=list)
    end_line: int | None = None

    def find(self, *keys) -> ParEntry | None:
        """The last entry whose key is one of ``keys`` (Lenstool: later lines overwrite), or None."""
        for e in reversed(self.entries):
            if e.key in keys:
                return e
        return None

    def as_dict(self) -> dict:
        """{key: values} of the block (last occurrence wins), values as strings joined by spaces."""
        return {e.key: " ".join(e.values) for e in self.entries}


@dataclass
class ParFile:
    """The blocks of a Lenstool .par file, in file order."""

    path: str
    blocks: list
    header: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def blocks_of(self, keyword: str) -> list:
        """Blocks with this keyword (``potfile`` also matches ``potfile0``, ``potfile1``, ...)."""
        if keyword == "potfile":
            return [b for b in self.blocks if re.fullmatch(r"potfile\d*", b.keyword)]
        return [b for b in self.blocks if b.keyword == keyword]

    def first(self, keyword: str) -> ParBlock | None:
        bs = self.blocks_of(keyword)
        return bs[0] if bs else None


def _section_name(word: str) -> str | None:
    """The canonical section name of ``word`` (``potfile3`` -> ``potfile``), or None."""
    if word in _SECTIONS:
        return word
    if re.fullmatch(r"potfile\d*", word):
        return "potfile"
    return None


def read_par(path, text: str | None = None) -> ParFile:
    """Tokenise a Lenstool .par file into blocks (no interpretation of values).

    Rules (Lenstool's ``fmot``/``flire``): ``#`` starts a comment; blank lines are ignored; a block
    is ``keyword [label]``, key lines, ``end``; ``fini`` ends the file. Errors
    (:class:`FileFormatError` naming the file and line): an unknown word outside a block; a block
    still open at the end of the file (truncated) or when the next section starts (missing
    ``end``). A stray ``end`` between blocks is harmless and noted in ``warnings``.
    ``text`` parses a string instead of reading ``path`` (``path`` then only names it).
    """
    p = str(path)
    if text is None:
        try:
            with open(p, "r", encoding="utf-8", errors="replace") as fh:
                text = fh.read()
        except OSError as exc:
            raise FileFormatError(p, f"cannot read the file: {exc.strerror or exc}") from None
    blocks: list = []
    header: list = []
    warnings: list = []
    cur: ParBlock | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if stripped.startswith("#"):
            if cur is None and not blocks:
                header.append(stripped)
            continue
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        head = tokens[0]
        if cur is None:
            if head == "fini":
                break
            if head == "end":
                warnings.append(f"line {lineno}: stray 'end' outside any block (ignored)")
                continue
            if _section_name(head) is None:
                raise FileFormatError(p, f"unexpected {head!r} outside a block: expected a section keyword "
                                         f"(runmode, grille, potentiel NAME, limit NAME, potfile, cosmologie, "
                                         f"image, source, champ, ...) or 'fini'", lineno)
            if len(tokens) > 2:
                raise FileFormatError(p, f"section line {stripped!r}: expected '{head}' or '{head} LABEL'", lineno)
            cur = ParBlock(keyword=head, label=tokens[1] if len(tokens) == 2 else None, line=lineno)
            continue
        if head == "end":
            if len(tokens) > 1:
                raise FileFormatError(p, f"'end' takes no value, got {stripped!r}", lineno)
            cur.end_line = lineno
            blocks.append(cur)
            cur = None
            continue
        sec = _section_name(head)
        if head == "fini" or (sec is not None and head not in _KEYS_NAMED_LIKE_SECTIONS.get(
                _section_name(cur.keyword) or cur.keyword, set())):
            raise FileFormatError(p, f"{head!r} inside block {_fmt_loc(cur)}: missing 'end' of that block", lineno)
        cur.entries.append(ParEntry(head, tuple(tokens[1:]), lineno))
    if cur is not None:
        raise FileFormatError(p, f"the file ends inside block {_fmt_loc(cur)}: missing 'end' (truncated file?)",
                              cur.line)
    return ParFile(path=p, blocks=blocks, header=header, warnings=warnings)


# ---- value conversion ---------------------------------------------------------------------
def _value(path: str, block: ParBlock, entry: ParEntry, index: int = 0, kind: type = float, what: str = ""):
    """Token ``index`` of ``entry`` as ``kind`` (float/int), or a FileFormatError naming file, line and expectation."""
    desc = what or ("an integer" if kind is int else "a number")
    if index >= len(entry.values):
        raise FileFormatError(path, f"{entry.key} in {_fmt_loc(block)} expects {desc} as value {index + 1}, "
                                    f"got {len(entry.values)} value(s)", entry.line)
    tok = entry.values[index]
    try:
        if kind is int:
            v = float(tok)
            if not v.is_integer():
                raise ValueError
            return int(v)
        v = float(tok)
    except ValueError:
        raise FileFormatError(path, f"{entry.key} in {_fmt_loc(block)} expects {desc}, got {tok!r}",
                              entry.line) from None
    if not math.isfinite(v):
        raise FileFormatError(path, f"{entry.key} in {_fmt_loc(block)} expects a finite {desc}, got {tok!r}",
                              entry.line)
    return v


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


def _internal_to_lt(x, y, ra0: float, dec0: float):
    """Internal TAN offsets (x East, y North, arcsec) -> Lenstool coordinates (JAX, exact)."""
    d0 = math.radians(dec0)
    s0, c0 = math.sin(d0), math.cos(d0)
    xi = jnp.asarray(x, dtype=jnp.float64) / ARCSEC_PER_RAD
    eta = jnp.asarray(y, dtype=jnp.float64) / ARCSEC_PER_RAD
    den = c0 - eta * s0
    dra = jnp.arctan2(xi, den)
    dec = jnp.arctan2(s0 + eta * c0, jnp.sqrt(xi * xi + den * den))
    return -dra * ARCSEC_PER_RAD * c0, (dec - d0) * ARCSEC_PER_RAD


def _lt_to_internal(xl, yl, ra0: float, dec0: float):
    """Lenstool coordinates -> internal TAN offsets (JAX, exact inverse of :func:`_internal_to_lt`)."""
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
                model_id = _value(par.path, b, e, 0, int)
            elif e.key == "H0":
                vals["H0"] = _value(par.path, b, e)
            elif e.key in ("omegaM", "omega"):
                vals["omegaM"] = _value(par.path, b, e)
            elif e.key in ("omegaX", "lambda"):
                vals["omegaX"] = _value(par.path, b, e)
            elif e.key in ("wX", "q", "w0"):
                vals["wX"] = _value(par.path, b, e)
            elif e.key in ("wa", "n", "delta", "w1"):
                vals["wa"] = _value(par.path, b, e)
            elif e.key == "omegaK":
                omega_k = _value(par.path, b, e)
            # other keys: kept visible in metadata (ParBlock), not used by Lenstool either
        if model_id != 1 and (vals["wX"] != -1.0 or vals["wa"] != 0.0):
            e = b.find("model")
            raise FileFormatError(par.path, f"cosmologie model {model_id} with wX/wa is not supported "
                                            f"(expected model 1: w0-wa dark energy)", e.line if e else b.line)
        if vals["H0"] <= 0 or vals["omegaM"] < 0:
            raise FileFormatError(par.path, f"cosmologie in {_fmt_loc(b)}: expected H0 > 0 and omegaM >= 0, "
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


def _potential_fingerprint(p: LenstoolPotential) -> list:
    """The numbers of one potential that enter its deflection (floats exact through JSON's repr)."""
    return [int(p.profil), float(p.z_lens), float(p.x_arcsec), float(p.y_arcsec), float(p.emass),
            float(p.theta_deg), float(p.rc_arcsec), float(p.rcut_arcsec), float(p.v_disp_kms)]


def _build_potential(par: ParFile, block: ParBlock, kpc_of, ref) -> LenstoolPotential:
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
            raise FileFormatError(path, f"unknown key {e.key!r} in {_fmt_loc(block)}: expected one of "
                                        f"{', '.join(sorted(set(_POTENTIAL_KEYS) | {'mag'}))}", e.line)
        if canon == "nid":
            vals[canon] = " ".join(e.values)
        elif canon == "profil":
            vals[canon] = _value(path, block, e, 0, int, "an integer profile number")
        else:
            vals[canon] = _value(path, block, e)
        lines[canon] = e.line
    name = str(vals.get("nid") or block.label or f"#{block.line}")
    if "profil" not in vals:
        raise FileFormatError(path, f"{_fmt_loc(block)} has no 'profil' line (expected e.g. 'profil 81')", block.line)
    prof = vals["profil"]
    if prof not in SUPPORTED_PROFILES:
        what = _KNOWN_PROFILES.get(prof, "unknown profile")
        raise FileFormatError(path, f"{_fmt_loc(block)}: profil {prof} ({what}) is not supported; supported: "
                                    + ", ".join(f"{k} ({v})" for k, v in SUPPORTED_PROFILES.items()),
                              lines["profil"])
    for canon, v in vals.items():
        if canon not in _USED_KEYS[prof] and v not in (0, 0.0):
            key = next(e.key for e in block.entries if _POTENTIAL_KEYS.get(e.key) == canon)
            raise FileFormatError(path, f"{key} = {v:g} in {_fmt_loc(block)} is not used by profil {prof} "
                                        f"({SUPPORTED_PROFILES[prof]}): expected it absent or 0", lines[canon])
    z = vals.get("z", 0.0)
    if not 0 < z <= 20:
        raise FileFormatError(path, f"{_fmt_loc(block)}: expected 0 < z_lens <= 20 (Lenstool: 'No redshift "
                                    f"defined' for 0), got {z:g}", lines.get("z", block.line))
    x = vals.get("x", 0.0)
    y = vals.get("y", 0.0)
    if "x_wcs" in vals or "y_wcs" in vals:
        if ref is None:
            raise FileFormatError(path, f"{_fmt_loc(block)} uses x/y_centre_wcs but the file has no "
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
        if vals.get("kappa", 0.0) != 0.0:
            raise FileFormatError(path, f"kappa = {vals['kappa']:g} in {_fmt_loc(block)}: Lenstool's profil 14 "
                                        f"has no convergence (r_potentiel.c does not read 'kappa'); expected 0",
                                  lines["kappa"])
        return LenstoolPotential(name=name, profil=14, z_lens=z, x_arcsec=x, y_arcsec=y, emass=emass,
                                 theta_deg=theta, mag=vals.get("mag", 0.0), line=block.line)
    # profil 81
    if not (0.0 <= emass < 1.0):
        raise FileFormatError(path, f"ellipticite = {emass:g} in {_fmt_loc(block)}: expected 0 <= e < 1 "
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
        raise FileFormatError(path, f"{_fmt_loc(block)}: profil 81 needs cut_radius or cut_radius_kpc "
                                    f"(expected a finite truncation radius)", block.line)
    if not (rc >= 0.0 and rcut > rc):
        raise FileFormatError(path, f"{_fmt_loc(block)}: expected 0 <= core radius < cut radius, got "
                                    f"{rc:g} and {rcut:g} arcsec", lines.get("rcut", lines.get("rcut_kpc", block.line)))
    sigma = vals.get("sigma", 0.0)
    if sigma < 0:
        raise FileFormatError(path, f"v_disp = {sigma:g} in {_fmt_loc(block)}: expected >= 0 km/s", lines["sigma"])
    return LenstoolPotential(name=name, profil=81, z_lens=z, x_arcsec=x, y_arcsec=y, emass=emass,
                             theta_deg=theta, rc_arcsec=rc, rcut_arcsec=rcut, v_disp_kms=sigma,
                             mag=vals.get("mag", 0.0), line=block.line,
                             rc_kpc=rc * kpc, rcut_kpc=rcut * kpc)


# =============================================================================================
# one lens plane: stacked, jitted evaluation in Lenstool coordinates
# =============================================================================================
#: points per evaluation chunk (``jax.lax.map`` over chunks): XLA materialises ~13 temporaries of
#: 8 B x chunk per potential, which then stay in cache (0.5 MB each), and splits each loop fusion of
#: >= 32768 points over two threads; larger grids cost no more memory. Chunk sizes from 4096 to
#: 262144 measured within 10 % of each other on the 2-core machine.
_POINT_CHUNK = 1 << 16


# the elliptical dPIE kernel and its vectorised log/atan2 live in lens/profiles.py (one implementation)
_dpie_elliptical = _prof.dpie_deflection_prepared


def _dpie_circular(x, y, p):
    """Circular dPIE (Lenstool eps <= 2e-4), one division: b0 s/(s-a) R (B - A)/(A B) along R.

    A = sqrt(a^2 + R^2) + a, B = sqrt(s^2 + R^2) + s: the same value as
    :func:`~hilens_infer.lens.profiles.dpie_deflection_circular`'s 1/A - 1/B (Eliasdottir et al. 2007,
    Eq. A23 as in Lenstool e_grad.c); 0 at the centre.
    """
    dx = x - p["x0"]
    dy = y - p["y0"]
    u = dx * dx + dy * dy
    ok = u > 0
    us = jnp.where(ok, u, 1.0)
    A = jnp.sqrt(us + p["a2"]) + p["a"]
    B = jnp.sqrt(us + p["s2"]) + p["s"]
    t = jnp.where(ok, p["k"] * ((B - A) / (A * B)), 0.0)
    return t * dx, t * dy


def _circular_prepare(x0, y0, b0, a, s):
    return {"x0": x0, "y0": y0, "a": a, "s": s, "a2": a * a, "s2": s * s, "k": b0 * s / (s - a)}


def _plane_chunk(consts: dict, x, y):
    """Sum over a plane's potentials at 1-D Lenstool positions: ``lax.scan`` over potentials, one per step.

    One potential at a time over all points of the chunk is what XLA's CPU backend fuses best
    (measured against blocks of 4-32 potentials per step, broadcast or unrolled: those were 1.3-2x
    slower); the per-potential constants are prepared once, outside the scan.
    """
    ax = jnp.zeros_like(x)
    ay = jnp.zeros_like(y)
    # 1.0 that XLA cannot constant-fold (it depends on the data; x - x = 0 for finite x): see _dpie_elliptical
    one = 1.0 + jnp.where(jnp.isfinite(x[0]), x[0] - x[0], 0.0)
    if "ell" in consts:
        pre = _prof.dpie_prepare(*consts["ell"])

        def body(carry, p):
            gx, gy = _dpie_elliptical(x, y, p, one)
            return (carry[0] + gx, carry[1] + gy), None

        (ax, ay), _ = jax.lax.scan(body, (ax, ay), pre)
    if "cir" in consts:
        prc = _circular_prepare(*consts["cir"])

        def bodyc(carry, p):
            gx, gy = _dpie_circular(x, y, p)
            return (carry[0] + gx, carry[1] + gy), None

        (ax, ay), _ = jax.lax.scan(bodyc, (ax, ay), prc)
    if "shear" in consts:
        gx, gy = _prof.shear_deflection(x[None, :], y[None, :], *consts["shear"])
        ax = ax + gx.sum(0)
        ay = ay + gy.sum(0)
    return ax, ay


def _plane_deflection(consts: dict, x, y):
    """Sum of a plane's potentials at Lenstool positions; ``consts`` from :meth:`LenstoolPlane._build`.

    The parameters are an argument (not closed over), so one compiled function serves every
    model and realisation with the same numbers of potentials per group. Points are flattened
    and, beyond :data:`_POINT_CHUNK`, evaluated in chunks with ``jax.lax.map`` (memory stays at a
    few tens of MB whatever the grid; the last chunk is padded).
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    y = jnp.asarray(y, dtype=jnp.float64)
    shape = jnp.broadcast_shapes(x.shape, y.shape)
    xf = jnp.broadcast_to(x, shape).reshape(-1)
    yf = jnp.broadcast_to(y, shape).reshape(-1)
    n = xf.shape[0]
    if n <= _POINT_CHUNK:
        ax, ay = _plane_chunk(consts, xf, yf)
    else:
        nch = -(-n // _POINT_CHUNK)
        size = -(-(-(-n // nch)) // 128) * 128          # equal chunks (multiple of 128): little padding
        pad = nch * size - n
        xc = jnp.pad(xf, (0, pad), mode="edge").reshape(nch, size)
        yc = jnp.pad(yf, (0, pad), mode="edge").reshape(nch, size)
        ax, ay = jax.lax.map(lambda v: _plane_chunk(consts, v[0], v[1]), (xc, yc))
        ax = ax.reshape(-1)[:n]
        ay = ay.reshape(-1)[:n]
    return ax.reshape(shape), ay.reshape(shape)


_plane_deflection_jit = jax.jit(_plane_deflection)


def _beta_all(consts_list, x, y, ratios):
    fns = [(lambda a, b, c=c: _plane_deflection(c, a, b)) for c in consts_list]
    return trace_with_ratios(x, y, fns, ratios)


_beta_all_jit = jax.jit(_beta_all)


def _beta_point(v, r, consts_list):
    bx, by = _beta_all(consts_list, v[0], v[1], r)
    return jnp.stack([bx, by])


_jac_all_jit = jax.jit(jax.vmap(jax.jacfwd(_beta_point), in_axes=(0, 0, None)))


@partial(jax.jit, static_argnums=(4, 5))
def _source_positions_internal(consts_list, x, y, ratios, ra0: float, dec0: float):
    """Internal offsets -> Lenstool coordinates -> lens equation -> internal offsets, one compiled function."""
    xl, yl = _internal_to_lt(x, y, ra0, dec0)
    bx, by = _beta_all(consts_list, xl, yl, ratios)
    return _lt_to_internal(bx, by, ra0, dec0)


@partial(jax.jit, static_argnums=(3, 4))
def _deflection_internal(consts, x, y, ra0: float, dec0: float):
    """Lenstool-frame deflection at internal offsets, transformed with the map's exact local Jacobian."""
    xl, yl = _internal_to_lt(x, y, ra0, dec0)
    ax, ay = _plane_deflection(consts, xl, yl)
    # J = d(internal)/d(lt) at (xl, yl), applied to (ax, ay) as a forward-mode tangent
    _, (ex, ey) = jax.jvp(lambda a, b: _lt_to_internal(a, b, ra0, dec0), (xl, yl), (ax, ay))
    return ex, ey


class LenstoolPlane:
    """The potentials of one redshift, as a ``LensModel`` (internal frame) with exact Lenstool evaluation.

    :meth:`deflection_lt` is the jitted sum of all its potentials in Lenstool coordinates
    (elliptical dPIEs, circular dPIEs and shears in three vectorised groups; D_LS/D_S = 1).
    """

    def __init__(self, potentials: Sequence[LenstoolPotential], frame: SkyFrame, name: str = "",
                 cosmology: Cosmology | None = None):
        self.potentials = list(potentials)
        if not self.potentials:
            raise InputError("a lens plane needs at least one potential")
        self.z_lens = float(self.potentials[0].z_lens)
        self.frame = frame
        self.name = name or f"plane z={self.z_lens:g}"
        self.cosmology = cosmology
        self._build()

    def _build(self):
        dp = [p for p in self.potentials if p.profil == 81 and p.v_disp_kms > 0]
        ell = [p for p in dp if p.eps > _prof.DPIE_CIRCULAR_EPS]
        cir = [p for p in dp if p.eps <= _prof.DPIE_CIRCULAR_EPS]
        sh = [p for p in self.potentials if p.profil == 14 and p.emass != 0.0]
        self.n_elliptical, self.n_circular, self.n_shear = len(ell), len(cir), len(sh)
        consts = {}
        if ell:     # (n,) arrays: x0, y0, b0, eps, phi (rad), core, cut
            consts["ell"] = (np.array([p.x_arcsec for p in ell]), np.array([p.y_arcsec for p in ell]),
                             np.array([p.b0_arcsec for p in ell]), np.array([p.eps for p in ell]),
                             np.radians([p.theta_deg for p in ell]), np.array([p.rc_arcsec for p in ell]),
                             np.array([p.rcut_arcsec for p in ell]))
        if cir:     # (n,) arrays: x0, y0, b0, core, cut
            consts["cir"] = (np.array([p.x_arcsec for p in cir]), np.array([p.y_arcsec for p in cir]),
                             np.array([p.b0_arcsec for p in cir]), np.array([p.rc_arcsec for p in cir]),
                             np.array([p.rcut_arcsec for p in cir]))
        if sh:
            g = np.array([p.emass for p in sh])
            th = np.radians([p.theta_deg for p in sh])
            consts["shear"] = (np.array([p.x_arcsec for p in sh])[:, None], np.array([p.y_arcsec for p in sh])[:, None],
                               (g * np.cos(2 * th))[:, None], (g * np.sin(2 * th))[:, None])
        self._consts = consts

    def deflection_lt(self, x_lt, y_lt):
        """Summed deflection (arcsec, D_LS/D_S = 1) at Lenstool-coordinate positions (jitted)."""
        return _plane_deflection_jit(self._consts, x_lt, y_lt)

    # ---- LensModel -------------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) in arcsec for D_LS/D_S = 1 at internal offsets (exact local Jacobian)."""
        return _deflection_internal(self._consts, x_arcsec, y_arcsec, self.frame.ra0_deg, self.frame.dec0_deg)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Single-plane source positions (internal frame), Lenstool evaluation (module docstring)."""
        z_source = float(z_source)
        check_source_behind(self.z_lens, z_source)
        cosmo = cosmology or self.cosmology
        if cosmo is None:
            raise InputError(f"{self.name}: pass a cosmology (the plane has none of its own)")
        eff = float(cosmo.lens_efficiency(self.z_lens, z_source))
        return _source_positions_internal([self._consts], x_arcsec, y_arcsec, jnp.asarray([[0.0], [eff]]),
                                          self.frame.ra0_deg, self.frame.dec0_deg)

    def footprint(self):
        """None: a parametric model is defined everywhere."""
        return None

    def fingerprint(self) -> dict:
        """Canonical description of what this plane evaluates (for cache keys; see ``lens/cache.py``).

        The numbers that enter the deflection (profile, redshift, centre, ellipticity, angle, radii,
        v_disp of every potential, in file order) and the frame; not the name, path or magnitudes.
        """
        return {"type": "LenstoolPlane", "z_lens": self.z_lens,
                "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "potentials": [_potential_fingerprint(p) for p in self.potentials]}

    def __repr__(self):
        return (f"LenstoolPlane(z={self.z_lens}, {len(self.potentials)} potentials: {self.n_elliptical} elliptical "
                f"dPIE, {self.n_circular} circular dPIE, {self.n_shear} shear)")


# =============================================================================================
# the model
# =============================================================================================
class LenstoolModel:
    """A Lenstool model as a ``LensModel`` (internal frame, x East, y North, TAN at the reference).

    Attributes: ``name``, ``z_lens`` (the redshift of the first potential, Lenstool's lens[0]),
    ``frame``, ``cosmology`` (the file's), ``potentials`` (:class:`LenstoolPotential`, file order),
    ``planes`` (:class:`LenstoolPlane`, by redshift), ``z_planes``, ``system_redshifts`` (optimised
    image-system redshifts from ``z_m_limit`` lines, by system root such as ``"8."``), ``path``,
    ``metadata`` (reference, cosmology, grid, unknown-key blocks, warnings, realisation info).
    See the module docstring for the conventions and the choice of cosmology.
    """

    def __init__(self, potentials: Sequence[LenstoolPotential], frame: SkyFrame, cosmology: Cosmology,
                 name: str = "lenstool", path: str | None = None, metadata: dict | None = None,
                 system_redshifts: Mapping[str, float] | None = None, parfile: ParFile | None = None):
        self.potentials = list(potentials)
        if not self.potentials:
            raise InputError("a Lenstool model needs at least one potential")
        self.frame = frame
        self.cosmology = cosmology
        self.name = name
        self.path = path
        self.metadata = dict(metadata or {})
        self.system_redshifts = dict(system_redshifts or {})
        self.parfile = parfile
        self.z_lens = float(self.potentials[0].z_lens)
        groups: dict = {}
        for p in self.potentials:
            key = next((k for k in groups if abs(k - p.z_lens) <= _TOL_Z), p.z_lens)
            groups.setdefault(key, []).append(p)
        self.planes = [LenstoolPlane(groups[k], frame, name=f"{name} z={k:g}", cosmology=cosmology)
                       for k in sorted(groups)]
        self.z_planes = [pl.z_lens for pl in self.planes]
        self.multiplane = MultiPlaneLens(self.planes, name=name, cosmology=cosmology,
                                         main_plane=int(np.argmin([abs(z - self.z_lens) for z in self.z_planes])))
        self._bayes = None
        self._ratio_cache: dict = {}

    # ---- coordinates ---------------------------------------------------------------------
    @property
    def reference(self) -> tuple:
        return (self.frame.ra0_deg, self.frame.dec0_deg)

    def to_lenstool(self, x_arcsec, y_arcsec):
        """Internal offsets (x East, y North) -> Lenstool coordinates (x West, y North), exact."""
        return _internal_to_lt(x_arcsec, y_arcsec, *self.reference)

    def from_lenstool(self, x_lt, y_lt):
        """Lenstool coordinates -> internal offsets, exact."""
        return _lt_to_internal(x_lt, y_lt, *self.reference)

    def radec_to_lenstool(self, ra_deg, dec_deg):
        """RA/Dec (deg) -> Lenstool coordinates of this model (NumPy)."""
        return radec_to_lenstool(ra_deg, dec_deg, *self.reference)

    # ---- evaluation in Lenstool coordinates -----------------------------------------------
    def _cosmo(self, cosmology):
        return cosmology if cosmology is not None else self.cosmology

    def _ratio_matrix(self, z_source: float, cosmology) -> np.ndarray:
        """(P+1, P) distance ratios over ALL P planes for one source: D_ij/D_j between planes, and
        D_is/D_s in the last row (0 for planes at or behind the source, which then do not act)."""
        z_source = float(z_source)
        check_source_behind(self.z_planes[0], z_source)
        cosmo = self._cosmo(cosmology)
        key = (z_source, _cosmo_key(cosmo))
        r = self._ratio_cache.get(key)
        if r is None:
            P = len(self.z_planes)
            r = np.zeros((P + 1, P))
            for j in range(1, P):
                dj = float(cosmo.angular_diameter_distance_mpc(self.z_planes[j]))
                for i in range(j):
                    r[j, i] = float(cosmo.angular_diameter_distance_z1z2_mpc(self.z_planes[i], self.z_planes[j])) / dj
            ds = float(cosmo.angular_diameter_distance_mpc(z_source))
            for i, zi in enumerate(self.z_planes):
                if zi < z_source:
                    r[P, i] = float(cosmo.angular_diameter_distance_z1z2_mpc(zi, z_source)) / ds
            self._ratio_cache[key] = r
        return r

    def _ratio_matrices(self, z_sources, cosmology) -> np.ndarray:
        zs = np.asarray(z_sources, dtype=float)
        out = np.empty(zs.shape + (len(self.z_planes) + 1, len(self.z_planes)))
        for z in np.unique(zs):
            out[zs == z] = self._ratio_matrix(float(z), cosmology)
        return out

    @property
    def _consts(self) -> list:
        return [pl._consts for pl in self.planes]

    def source_positions_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """Source positions in Lenstool coordinates of Lenstool-coordinate image positions (exact Lenstool).

        ``z_source`` a float, or (NumPy, concrete) one redshift per point, broadcast against x, y.
        """
        x = jnp.asarray(x_lt, dtype=jnp.float64)
        y = jnp.asarray(y_lt, dtype=jnp.float64)
        if np.ndim(z_source) == 0:
            r = jnp.asarray(self._ratio_matrix(float(z_source), cosmology))
        else:
            shape = jnp.broadcast_shapes(x.shape, y.shape, np.shape(z_source))
            x, y = jnp.broadcast_to(x, shape), jnp.broadcast_to(y, shape)
            r = jnp.asarray(self._ratio_matrices(np.broadcast_to(z_source, shape), cosmology))
        return _beta_all_jit(self._consts, x, y, r)

    def jacobian_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """d beta / d theta (shape (..., 2, 2)) in Lenstool coordinates at image positions (autodiff).

        ``z_source`` a float or one redshift per point (as :meth:`source_positions_lenstool`).
        """
        x = np.asarray(x_lt, dtype=float)
        y = np.asarray(y_lt, dtype=float)
        shape = np.broadcast_shapes(x.shape, y.shape, np.shape(z_source))
        zs = np.broadcast_to(np.asarray(z_source, dtype=float), shape).ravel()
        r = self._ratio_matrices(zs, cosmology)
        pts = np.stack([np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()], axis=1)
        J = _jac_all_jit(jnp.asarray(pts), jnp.asarray(r), self._consts)
        return J.reshape(shape + (2, 2))

    def magnification_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """Signed point magnification 1/det(d beta/d theta) at Lenstool-coordinate positions (NumPy)."""
        J = np.asarray(self.jacobian_lenstool(x_lt, y_lt, z_source, cosmology))
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        with np.errstate(divide="ignore"):
            return 1.0 / det

    # ---- LensModel -----------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) for D_LS/D_S = 1 in the internal frame (single-plane models only).

        A model with several lens planes (Abell 370) has no source-independent deflection map:
        this raises (see :class:`~hilens_infer.lens.multiplane.MultiPlaneLens`); use
        :meth:`source_positions`, :meth:`effective_deflection_arcsec` or ``planes[i].deflection_arcsec``.
        """
        if len(self.planes) > 1:
            return self.multiplane.deflection_arcsec(x_arcsec, y_arcsec)
        return self.planes[0].deflection_arcsec(x_arcsec, y_arcsec)

    def effective_deflection_arcsec(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """(theta - beta) / (D_LS/D_S of the main plane) for one source redshift (arcsec, internal frame)."""
        cosmo = self._cosmo(cosmology)
        eff = float(cosmo.lens_efficiency(self.z_lens, float(z_source)))
        if eff <= 0:
            raise InputError(f"z_source={z_source!r} must lie behind z_lens={self.z_lens}")
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        bx, by = self.source_positions(x, y, z_source, cosmo)
        return (x - bx) / eff, (y - by) / eff

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Source-plane positions (arcsec, internal frame) for a source at ``z_source``.

        ``cosmology=None`` uses the MODEL's cosmology (reproduces Lenstool); the science layer
        passes Planck 2015 explicitly (module docstring). Multi-plane models use the recursive
        lens equation. jit/vmap/grad-able in the positions.
        """
        r = jnp.asarray(self._ratio_matrix(float(z_source), cosmology))
        return _source_positions_internal(self._consts, x_arcsec, y_arcsec, r, *self.reference)

    def footprint(self):
        """None: the model is defined everywhere (its ``champ`` is kept in ``metadata``)."""
        return None

    def fingerprint(self) -> dict:
        """Canonical description of the model's numbers (for cache keys; see ``lens/cache.py``).

        Frame (reference RA/Dec, deg), the model's cosmology (its parameters), the lens planes
        (redshifts, main plane) and every potential's evaluated parameters (file order). Name, path,
        metadata and realisation bookkeeping are left out: two models with the same numbers give
        the same fingerprint.
        """
        from ..cache import cosmology_fingerprint

        return {"type": "LenstoolModel", "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "cosmology": cosmology_fingerprint(self.cosmology), "z_lens": self.z_lens,
                "z_planes": [float(z) for z in self.z_planes], "main_plane": self.multiplane.main_plane,
                "planes": [[_potential_fingerprint(p) for p in pl.potentials] for pl in self.planes]}

    # ---- realisations ----------------------------------------------------------------------
    def _bayes_samples(self):
        if self._bayes is None:
            self._bayes = _RealisationSource.discover(self)
            self._note_realisations()
        return self._bayes

    def _note_realisations(self):
        src = self._bayes
        n = 0 if src is None else src.samples.n
        d = {"n": n, "file": None if src is None else src.samples.path,
             "bestopt": None if src is None else src.bestopt_path}
        if n == 0:
            d["note"] = f"best model only: {self._bayes_note()}"
        elif n < 10:
            d["note"] = f"only {n} MCMC samples"
        self.metadata["realisations"] = d
        return d

    @property
    def n_realisations(self) -> int:
        """Number of MCMC samples available (0 if there is no bayes.dat / bayestot.dat next to the file)."""
        src = self._bayes_samples()
        return 0 if src is None else src.samples.n

    def attach_bayes(self, bayes_path, bestopt_path=None) -> "LenstoolModel":
        """Use these bayes.dat and bestopt.par files for realisations (checked against each other)."""
        self._bayes = _RealisationSource.load(self, Path(bayes_path),
                                              Path(bestopt_path) if bestopt_path else None)
        self._note_realisations()
        return self

    def realisation(self, k: int) -> "LenstoolModel":
        """The k-th MCMC sample (0-based row of bayes.dat) as a lens model.

        Without samples (``n_realisations == 0``) only the best model exists: k = 0 returns it with
        the fallback noted in ``metadata['realisation']``; other k raise.
        """
        src = self._bayes_samples()
        n = 0 if src is None else src.samples.n
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise InputError(f"realisation index must be an integer, got {k!r}")
        k = int(k)
        if n == 0:
            if k == 0:
                return self._best_fallback()
            raise InputError(f"{self.name}: no MCMC samples ({self._bayes_note()}); only realisation 0 "
                             f"(the best model) exists, got {k}")
        if not (0 <= k < n):
            raise InputError(f"realisation index must lie in [0, {n - 1}] ({n} samples in "
                             f"{src.samples.path}), got {k}")
        return src.model_for(k)

    def random_realisations(self, n: int, key=0) -> list:
        """A seeded random subset (without replacement) of ``n`` realisations.

        ``key`` is a JAX PRNG key or an integer seed (same seed = same subset). Without samples,
        returns ``[best model]`` with the fallback noted in its metadata.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"n must be a positive integer, got {n!r}")
        avail = self.n_realisations
        if avail == 0:
            return [self._best_fallback()]
        if n > avail:
            raise InputError(f"asked for {n} realisations but {self._bayes_samples().samples.path} has only "
                             f"{avail} samples")
        if not hasattr(key, "shape"):
            key = jax.random.PRNGKey(int(key))
        idx = np.asarray(jax.random.choice(key, avail, shape=(int(n),), replace=False))
        return [self.realisation(int(i)) for i in idx]

    def _bayes_note(self) -> str:
        src = self._bayes
        if src is None:
            return "no bayes.dat or bayestot.dat next to the model file"
        return f"{src.samples.path} has no sample rows"

    def _best_fallback(self) -> "LenstoolModel":
        m = self.copy()
        m.metadata["realisation"] = {"index": None, "fallback": f"best model: {self._bayes_note()}"}
        return m

    def copy(self, potentials: Sequence[LenstoolPotential] | None = None, name: str | None = None,
             system_redshifts: Mapping[str, float] | None = None, metadata: dict | None = None) -> "LenstoolModel":
        """A new model with (optionally) other potentials, name, system redshifts or metadata."""
        m = LenstoolModel(potentials if potentials is not None else self.potentials, self.frame, self.cosmology,
                          name=name or self.name, path=self.path,
                          metadata=metadata if metadata is not None else dict(self.metadata),
                          system_redshifts=system_redshifts if system_redshifts is not None else self.system_redshifts,
                          parfile=self.parfile)
        m._bayes = self._bayes
        return m

    # ---- description -----------------------------------------------------------------------
    def describe(self) -> dict:
        """Cluster, reference point, potentials by kind and plane, cosmology, realisations (for ``hilens lens info``)."""
        kinds: dict = {}
        for p in self.potentials:
            kinds[f"{p.profil} ({p.kind})"] = kinds.get(f"{p.profil} ({p.kind})", 0) + 1
        self._bayes_samples()
        real = self._note_realisations()
        return {
            "name": self.name, "path": self.path,
            "reference_ra_deg": self.frame.ra0_deg, "reference_dec_deg": self.frame.dec0_deg,
            "z_lens": self.z_lens, "n_potentials": len(self.potentials), "profiles": kinds,
            "planes": [{"z": pl.z_lens, "n_potentials": len(pl.potentials)} for pl in self.planes],
            "cosmology": self.metadata.get("cosmology", self.cosmology.describe()),
            "system_redshifts": self.system_redshifts,
            "realisations": real,
            "warnings": self.metadata.get("warnings", []),
        }

    def __repr__(self):
        return (f"LenstoolModel({self.name!r}, {len(self.potentials)} potentials, planes z={self.z_planes}, "
                f"ref=({self.frame.ra0_deg}, {self.frame.dec0_deg}))")


# ---- building a model from a file ---------------------------------------------------------
def _reference(par: ParFile):
    b = par.first("runmode")
    if b is None:
        return None, None
    e = b.find("reference")
    if e is None:
        return None, None
    mode = _value(par.path, b, e, 0, int, "a reference mode (1 or 3)")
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


def _kpc_function(cosmo: Cosmology, path: str | None = None):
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


def _z_m_limits(par: ParFile) -> list:
    """z_m_limit lines of the image block: dicts (id, name, root, block, v1, v2, line)."""
    out = []
    for b in par.blocks_of("image"):
        for e in b.entries:
            if e.key != "z_m_limit":
                continue
            if len(e.values) < 4:
                raise FileFormatError(par.path, "z_m_limit expects 'z_m_limit ID NAME BLOCK VALUE [VALUE2 PREC]'",
                                      e.line)
            name = e.values[1]
            out.append({"id": e.values[0], "name": name, "root": name[:-1] if len(name) > 1 else name,
                        "block": _value(par.path, b, e, 2, int, "an integer block flag"),
                        "v1": _value(par.path, b, e, 3),
                        "v2": _value(par.path, b, e, 4) if len(e.values) > 4 else None, "line": e.line})
    return out


def _potfile_potentials(par: ParFile, block: ParBlock, kpc_of, ref) -> list:
    """The clumps of a ``potfile`` block of the model file (set_potfile.c, ftype 1/3, profil 81).

    Catalogue ``id x y a b theta mag lum`` (``#REFERENCE 3 RA Dec``: relative arcsec, x West; no
    header: relative to the model's reference, Lenstool's ``convertXY_compat``; ``#REFERENCE 0``:
    absolute degrees), path relative to the .par file. e = (a^2-b^2)/(a^2+b^2), theta in deg,
    rc = core 10^(0.4 (mag0 - mag)/2), sigma = sigma* 10^(0.4 (mag0-mag)/vdslope),
    rcut = rcut* 10^(0.4 (mag0-mag) 2/slope), with the first value of ``sigma``/``cut(kpc)``
    (bestopt.par writes the best-fit value there).
    """
    path = par.path
    where = _fmt_loc(block)
    e = block.find("filein")
    if e is None or len(e.values) < 2:
        raise FileFormatError(path, f"{where}: expected 'filein TYPE FILE'", block.line)
    ftype = _value(path, block, e, 0, int, "an integer file type")
    if ftype not in (1, 3):
        raise FileFormatError(path, f"{where}: potfile file type {ftype} is not supported (expected 1 or 3: "
                                    f"'id x y a b theta mag lum')", e.line)
    cat = Path(path).parent / e.values[1]
    et = block.find("type")
    ptype = _value(path, block, et, 0, int, "a profile number") if et else 81
    if ptype != 81:
        raise FileFormatError(path, f"{where}: potfile profil {ptype} is not supported (expected 81)", et.line)
    ez = block.find("zlens", "z_lens")
    zl = _value(path, block, ez) if ez else 0.0
    if not 0 < zl <= 20:
        raise FileFormatError(path, f"{where}: expected 0 < zlens <= 20, got {zl:g}", ez.line if ez else block.line)

    def scal(keys, kpc_key):
        ent = block.find(*keys)
        if ent is None:
            return None, None
        idx = 1 if len(ent.values) >= 3 else 0
        v = _value(path, block, ent, idx)
        if ent.key == kpc_key:
            v = v / kpc_of(zl)
        return v, ent

    sigma, es = scal(("sigma",), "")
    if sigma is None:
        raise FileFormatError(path, f"{where}: potfile sigma not defined (expected 'sigma BLOCK VALUE VALUE2')",
                              block.line)
    cut, ec = scal(("cutkpc", "cut"), "cutkpc")
    if cut is None:
        raise FileFormatError(path, f"{where}: potfile cut length not defined (expected cut or cutkpc)", block.line)
    core, eco = scal(("corekpc", "core"), "corekpc")
    if core is None:
        raise FileFormatError(path, f"{where}: potfile core length not defined (expected core or corekpc)",
                              block.line)
    em = block.find("mag0", "r200")
    mag0 = _value(path, block, em) if em else 0.0
    esl = block.find("slope")
    slope = _value(path, block, esl, 1 if len(esl.values) >= 2 else 0) if esl else 4.0
    evd = block.find("vdslope")
    vdslope = _value(path, block, evd, 1 if len(evd.values) >= 2 else 0) if evd else 4.0
    if slope == 0 or vdslope == 0:
        raise FileFormatError(path, f"{where}: slope and vdslope must be non-zero", block.line)
    for key in ("vdscatter", "rcutscatter"):
        ent = block.find(key)
        if ent is not None and _value(path, block, ent, 0, int, "an integer block flag") != 0:
            raise FileFormatError(path, f"{where}: {key} draws random scatter; not supported (expected block 0)",
                                  ent.line)
    if not cat.is_file():
        raise FileFormatError(path, f"{where}: potfile catalogue {cat} not found", e.line)
    out = []
    cref = None         # None: relative to the model reference (no header)
    with open(cat, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            t = raw.split()
            if not t:
                continue
            if t[0].upper().startswith("#REFERENCE"):
                try:
                    mode = int(float(t[1]))
                    cref = ("abs",) if mode == 0 else (float(t[2]), float(t[3]))
                except (IndexError, ValueError):
                    raise FileFormatError(str(cat), "#REFERENCE expects 'mode [RA Dec]'", lineno) from None
                continue
            if t[0].startswith("#"):
                continue
            if len(t) < 8:
                continue            # set_potfile.c skips lines that do not scan 8 fields
            try:
                x, y, a, b, th, mag = (float(v) for v in t[1:7])
            except ValueError:
                continue
            if not all(math.isfinite(v) for v in (x, y, a, b, th, mag)):
                raise FileFormatError(str(cat), "non-finite value in a potfile row", lineno)
            if cref is not None and cref[0] != "abs":
                ra, dec = lenstool_to_radec(x, y, cref[0], cref[1])
                x, y = (float(v) for v in radec_to_lenstool(ra, dec, ref[0], ref[1]))
            elif cref is not None:
                x, y = (float(v) for v in radec_to_lenstool(x, y, ref[0], ref[1]))
            if a * a + b * b <= 0:
                raise FileFormatError(str(cat), "a potfile clump needs a > 0 or b > 0", lineno)
            emass = (a * a - b * b) / (a * a + b * b)
            if not 0 <= emass < 1:
                raise FileFormatError(str(cat), f"potfile clump {t[0]} has ellipticity {emass:g} (expected a >= b, "
                                                f"b > 0)", lineno)
            f = 0.4 * (mag0 - mag) if mag != 0 else 0.0
            rc = core * _pow10(f / 2.0)
            rcut = cut * _pow10(f * 2.0 / slope)
            sig = sigma * _pow10(f / vdslope)
            if not (0 <= rc < rcut and math.isfinite(rcut) and math.isfinite(sig) and sig >= 0):
                raise FileFormatError(str(cat), f"potfile clump {t[0]}: core {rc:g} and cut {rcut:g} arcsec "
                                                f"(expected core < cut)", lineno)
            kpc = kpc_of(zl)
            out.append(LenstoolPotential(name=t[0], profil=81, z_lens=zl, x_arcsec=x, y_arcsec=y, emass=emass,
                                         theta_deg=th, rc_arcsec=rc, rcut_arcsec=rcut, v_disp_kms=sig, mag=mag,
                                         line=block.line, rc_kpc=rc * kpc, rcut_kpc=rcut * kpc))
    return out


def read_lenstool(path, name: str | None = None) -> LenstoolModel:
    """Read a Lenstool .par file (``best.par``) into a :class:`LenstoolModel` (module docstring)."""
    par = read_par(path)
    return _model_from_par(par, name=name)


def _model_from_par(par: ParFile, name: str | None = None) -> LenstoolModel:
    ref, _ = _reference(par)
    if ref is None:
        raise FileFormatError(par.path, "no 'reference' line in a runmode block: expected "
                                        "'reference 3 RA_deg Dec_deg' (the origin of the relative coordinates)")
    cosmo, cdesc = lenstool_cosmology(par)
    kpc_of = _kpc_function(cosmo, par.path)
    pots = [_build_potential(par, b, kpc_of, ref) for b in par.blocks_of("potentiel")]
    for b in par.blocks_of("potfile"):
        pots.extend(_potfile_potentials(par, b, kpc_of, ref))
    if not pots:
        raise FileFormatError(par.path, "no 'potentiel' block: expected at least one potential")
    names = [p.name for p in pots]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        warn = [f"duplicate potential names {dup[:5]} (realisations address potentials by name)"]
    else:
        warn = []
    zlim = _z_m_limits(par)
    sysz = {z["root"]: z["v1"] for z in zlim if z["block"] == 0}
    known = {"potentiel", "runmode", "cosmologie", "grille", "image", "limit", "potfile"}
    other = {}
    for b in par.blocks:
        if b.keyword not in known and not re.fullmatch(r"potfile\d*", b.keyword):
            other.setdefault(b.keyword, []).append(b.as_dict())
    g = par.first("grille")
    n_potfile = len(pots) - len(par.blocks_of("potentiel"))
    meta = {
        "format": "lenstool", "header": par.header, "reference_ra_deg": ref[0], "reference_dec_deg": ref[1],
        "cosmology": dict(cdesc, **cosmo.describe()),
        "cosmologie_block": par.first("cosmologie").as_dict() if par.first("cosmologie") else {},
        "grille": g.as_dict() if g else {},
        "runmode": par.first("runmode").as_dict(),
        "image": [b.as_dict() for b in par.blocks_of("image")],
        "limits": {b.label: b.as_dict() for b in par.blocks_of("limit")},
        "potfile_blocks": [b.as_dict() for b in par.blocks_of("potfile")],
        "n_potfile_clumps": n_potfile,
        "other_blocks": other,
        "z_m_limit": zlim,
        "warnings": list(par.warnings) + warn,
    }
    if g is not None:
        e = g.find("nlentille", "nlens")
        if e is not None:
            n = _value(par.path, g, e, 0, int)
            if n != len(pots):
                meta["warnings"].append(f"grille/nlentille = {n} but {len(pots)} potentiel blocks")
    parent = Path(par.path).resolve().parent
    model_name = name or "/".join(x for x in (parent.parent.name, parent.name) if x) or Path(par.path).stem
    return LenstoolModel(pots, SkyFrame(ref[0], ref[1]), cosmo, name=model_name, path=par.path, metadata=meta,
                         system_redshifts=sysz, parfile=par)


def load_lens_model(spec: str) -> LenstoolModel:
    """``best.par`` -> the best model; ``best.par#17`` -> its MCMC realisation 17 (0-based row of bayes.dat)."""
    spec = str(spec).strip()
    if "#" in spec:
        head, _, idx = spec.rpartition("#")
        try:
            k = int(idx)
        except ValueError:
            raise InputError(f"model spec {spec!r}: expected FILE.par or FILE.par#K with an integer K, "
                             f"got {idx!r}") from None
    else:
        head, k = spec, None
    if not Path(head).is_file():
        raise InputError(f"model spec {spec!r}: {head} is not a file")
    model = read_lenstool(head)
    return model if k is None else model.realisation(k)


# =============================================================================================
# bayes.dat
# =============================================================================================
_PARAM_ALIASES = {"x": "x", "y": "y", "emass": "emass", "gamma": "emass", "epot": "epot", "theta": "theta",
                  "rc": "rc", "rcore": "rc", "rcut": "rcut", "sigma": "sigma", "v_disp": "sigma", "z": "z"}
_LIMIT_KEYS = {"x_centre": "x", "y_centre": "y", "ellipticite": "emass", "ellipticity": "emass", "gamma": "emass",
               "ellip_pot": "epot", "angle_pos": "theta", "core_radius": "rc", "core_radius_kpc": "rc",
               "cut_radius": "rcut", "cut_radius_kpc": "rcut", "v_disp": "sigma", "z_lens": "z"}
_META_COLUMNS = {"nsample": "nsample", "ln(lhood)": "lnlike", "chi2": "chi2", "lhood": "lnlike",
                 "ln(evidence)": "lnevidence"}


@dataclass(frozen=True)
class BayesColumn:
    """One column of bayes.dat: ``kind`` 'meta' | 'potential' | 'redshift' | 'potfile', with its target."""

    index: int
    header: str
    kind: str
    target: str | int | None
    param: str
    unit: str
    line: int

    @property
    def key(self) -> tuple:
        return (self.kind, self.target, self.param)


@dataclass
class BayesSamples:
    """Rows of a bayes.dat file with their columns."""

    path: str
    columns: list
    data: np.ndarray

    @property
    def n(self) -> int:
        return int(self.data.shape[0])

    def free_columns(self) -> list:
        return [c for c in self.columns if c.kind != "meta"]

    def column(self, kind, target, param) -> BayesColumn | None:
        for c in self.columns:
            if c.key == (kind, target, param):
                return c
        return None


def _parse_bayes_header(path: str, text: str, index: int, line: int) -> BayesColumn:
    h = text.strip()
    low = h.lower()
    if low in _META_COLUMNS:
        return BayesColumn(index, h, "meta", None, _META_COLUMNS[low], "", line)
    m = re.fullmatch(r"redshift of\s+(\S+)", h, flags=re.I)
    if m:
        name = m.group(1)
        return BayesColumn(index, h, "redshift", name[:-1] if len(name) > 1 else name, "z", "", line)
    m = re.fullmatch(r"pot(\d+)\s+(\w+)\s*(?:\(([^)]*)\))?", h, flags=re.I)
    if m:
        param = {"rcut": "rcut", "sigma": "sigma", "rcore": "rc", "rc": "rc"}.get(m.group(2).lower())
        if param is None:
            raise FileFormatError(path, f"column header {h!r}: unsupported potfile parameter {m.group(2)!r} "
                                        f"(expected rcut or sigma)", line)
        return BayesColumn(index, h, "potfile", int(m.group(1)), param, (m.group(3) or "").strip(), line)
    m = re.fullmatch(r"(\S+)\s*:\s*(\w+)\s*(?:\(([^)]*)\))?", h)
    if m:
        param = _PARAM_ALIASES.get(m.group(2).lower())
        if param is None:
            raise FileFormatError(path, f"column header {h!r}: unknown parameter {m.group(2)!r} (expected one of "
                                        f"{', '.join(sorted(set(_PARAM_ALIASES)))})", line)
        return BayesColumn(index, h, "potential", m.group(1), param, (m.group(3) or "").strip(), line)
    raise FileFormatError(path, f"column header {h!r} not understood: expected '#Nsample', '#ln(Lhood)', "
                                f"'#NAME : param (unit)', '#Redshift of IMAGE', '#PotN param (unit)' or '#Chi2'", line)


def read_bayes(path) -> BayesSamples:
    """Read a Lenstool bayes.dat / bayestot.dat: ``#`` header lines name the columns, one sample per row."""
    p = str(path)
    lines = read_text_lines(p)
    cols: list = []
    rows: list = []
    for lineno, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            if rows:
                raise FileFormatError(p, f"header line {s!r} after the first sample row: expected all '#' "
                                         f"column names first", lineno)
            cols.append(_parse_bayes_header(p, s[1:], len(cols), lineno))
            continue
        if not cols:
            raise FileFormatError(p, "a sample row before any '#' column header", lineno)
        toks = s.split()
        if len(toks) != len(cols):
            raise FileFormatError(p, f"row has {len(toks)} values, expected {len(cols)} (one per '#' header line)",
                                  lineno)
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            raise FileFormatError(p, f"non-numeric value {bad!r}: expected {len(cols)} numbers", lineno) from None
        if not all(math.isfinite(v) for v in vals):
            raise FileFormatError(p, "non-finite value in a sample row", lineno)
        rows.append(vals)
    if not cols:
        raise FileFormatError(p, "no '#' column header lines (expected '#Nsample', '#ln(Lhood)', ...)")
    seen = set()
    for c in cols:
        if c.kind != "meta":
            if c.key in seen:
                raise FileFormatError(p, f"column {c.header!r} appears twice", c.line)
            seen.add(c.key)
    data = np.array(rows, dtype=float).reshape(len(rows), len(cols))
    return BayesSamples(path=p, columns=cols, data=data)


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def free_parameters(par: ParFile) -> list:
    """The free parameters of an optimisation file (``bestopt.par``), as (kind, target, param, line).

    From ``limit NAME`` blocks (block flag != 0), free ``z_m_limit`` lines (image block) and the
    free ``sigma``/``cutkpc`` (``cut``) scaling parameters of each potfile block (first value != 0),
    in file order: the order in which Lenstool writes bayes.dat columns.
    """
    out = []
    for b in par.blocks:
        if b.keyword == "limit":
            for e in b.entries:
                canon = _LIMIT_KEYS.get(e.key)
                if canon is None:
                    raise FileFormatError(par.path, f"unknown key {e.key!r} in {_fmt_loc(b)}: expected one of "
                                                    f"{', '.join(sorted(_LIMIT_KEYS))}", e.line)
                if _value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    out.append(("potential", b.label, canon, e.line))
    for z in _z_m_limits(par):
        if z["block"] != 0:
            out.append(("redshift", z["root"], "z", z["line"]))
    for j, b in enumerate(par.blocks_of("potfile")):
        for e in b.entries:
            if e.key in ("sigma", "cutkpc", "cut", "corekpc", "core") and len(e.values) >= 3:
                if _value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    param = {"sigma": "sigma", "cutkpc": "rcut", "cut": "rcut"}.get(e.key, "rc")
                    out.append(("potfile", j, param, e.line))
            elif e.key in ("slope", "vdslope", "vdscatter", "rcutscatter") and len(e.values) >= 2:
                if _value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    out.append(("potfile", j, e.key, e.line))
    for b in par.blocks_of("cosmolimit"):
        for e in b.entries:
            if e.values and _value(par.path, b, e, 0, int, "an integer block flag") != 0:
                out.append(("cosmology", None, e.key, e.line))
    return out


@dataclass
class _Potfile:
    index: int
    path: str
    zlens: float
    mag0: float
    slope: float
    vdslope: float
    members: list          # indices into model.potentials


class _RealisationSource:
    """bayes.dat + bestopt.par of a model, checked against each other, producing realisations."""

    def __init__(self, model: LenstoolModel, samples: BayesSamples, bestopt_path: str | None,
                 potfiles: list):
        self.model = model
        self.samples = samples
        self.bestopt_path = bestopt_path
        self.potfiles = potfiles

    @classmethod
    def discover(cls, model: LenstoolModel):
        if model.path is None:
            return None
        d = Path(model.path).parent
        bayes = next((d / n for n in ("bayes.dat", "bayestot.dat") if (d / n).is_file()), None)
        if bayes is None:
            return None
        bestopt = d / "bestopt.par"
        return cls.load(model, bayes, bestopt if bestopt.is_file() else None)

    @classmethod
    def load(cls, model: LenstoolModel, bayes: Path, bestopt: Path | None):
        samples = read_bayes(bayes)
        potfiles: list = []
        if bestopt is not None:
            opt = read_par(bestopt)
            _check_columns(samples, opt)
            potfiles = _potfiles(opt, model)
        elif any(c.kind == "potfile" for c in samples.columns):
            raise FileFormatError(str(bayes), "has potfile columns but there is no bestopt.par next to it "
                                              "(needed for the potfile scaling relations)")
        return cls(model, samples, str(bestopt) if bestopt else None, potfiles)

    def model_for(self, k: int) -> LenstoolModel:
        m = self.model
        row = self.samples.data[k]
        pots = list(m.potentials)
        by_name = {p.name: i for i, p in enumerate(pots)}
        sysz = dict(m.system_redshifts)
        cosmo = m.cosmology
        kpc_of = _kpc_function(cosmo, self.samples.path)
        info = {"index": k, "file": self.samples.path}
        for c in self.samples.columns:
            v = float(row[c.index])
            if c.kind == "meta":
                info[c.param] = v
            elif c.kind == "redshift":
                sysz[c.target] = v
            elif c.kind == "potential":
                i = by_name.get(c.target)
                if i is None:
                    raise FileFormatError(self.samples.path, f"column {c.header!r}: no potential named "
                                                             f"{c.target!r} in {m.path}", c.line)
                pots[i] = _apply(pots[i], c, v, kpc_of, self.samples.path)
        for pf in self.potfiles:
            for c in self.samples.columns:
                if c.kind != "potfile" or c.target != pf.index:
                    continue
                v = float(row[c.index])
                if c.unit.lower() == "kpc" and c.param in ("rcut", "rc"):
                    v = v / kpc_of(pf.zlens)
                for i in pf.members:
                    p = pots[i]
                    f = 0.4 * (pf.mag0 - p.mag)
                    if c.param == "sigma":
                        pots[i] = replace(p, v_disp_kms=v * _pow10(f / pf.vdslope))
                    elif c.param == "rcut":
                        r = v * _pow10(f * 2.0 / pf.slope)
                        pots[i] = replace(p, rcut_arcsec=r, rcut_kpc=r * kpc_of(p.z_lens))
                    else:
                        raise FileFormatError(self.samples.path, f"column {c.header!r}: potfile {c.param} "
                                                                 f"realisations are not supported", c.line)
        for p in pots:
            finite = all(math.isfinite(v) for v in (p.x_arcsec, p.y_arcsec, p.emass, p.theta_deg, p.v_disp_kms))
            if not finite or (p.profil == 81 and not (0 <= p.rc_arcsec < p.rcut_arcsec < math.inf
                                                      and 0 <= p.emass < 1 and p.v_disp_kms >= 0)):
                raise FileFormatError(self.samples.path, f"sample row {k}: potential {p.name} gets invalid values "
                                                         f"(rc={p.rc_arcsec:g}, rcut={p.rcut_arcsec:g}, "
                                                         f"e={p.emass:g}, sigma={p.v_disp_kms:g})")
        meta = dict(m.metadata)
        meta["realisation"] = info
        out = m.copy(potentials=pots, name=f"{m.name}#{k}", system_redshifts=sysz, metadata=meta)
        return out


def _apply(p: LenstoolPotential, c: BayesColumn, v: float, kpc_of, path: str) -> LenstoolPotential:
    unit = c.unit.lower()
    if c.param == "x":
        return replace(p, x_arcsec=v)
    if c.param == "y":
        return replace(p, y_arcsec=v)
    if c.param == "emass":
        return replace(p, emass=v)
    if c.param == "epot":
        return replace(p, emass=2.0 * v / (1.0 + v * v))
    if c.param == "theta":
        return replace(p, theta_deg=v)
    if c.param == "sigma":
        return replace(p, v_disp_kms=v)
    if c.param in ("rc", "rcut"):
        kpc = kpc_of(p.z_lens)
        if unit == "kpc":
            v = v / kpc
        elif unit not in ("arcsec", ""):
            raise FileFormatError(path, f"column {c.header!r}: unit {c.unit!r} not understood (expected arcsec or kpc)",
                                  c.line)
        if c.param == "rc":
            return replace(p, rc_arcsec=v, rc_kpc=v * kpc)
        return replace(p, rcut_arcsec=v, rcut_kpc=v * kpc)
    raise FileFormatError(path, f"column {c.header!r}: parameter {c.param!r} cannot be applied", c.line)


def _check_columns(samples: BayesSamples, opt: ParFile) -> None:
    """bayes.dat columns must be exactly the free parameters of bestopt.par (else an error naming the file)."""
    free = free_parameters(opt)
    want = {(k, t, p) for k, t, p, _ in free}
    have = {c.key for c in samples.free_columns()}
    missing = sorted(want - have, key=str)
    extra = sorted(have - want, key=str)
    if missing or extra:
        parts = []
        if extra:
            parts.append("columns not free in bestopt.par: " + ", ".join(
                samples.column(*k).header for k in extra))
        if missing:
            parts.append("free in bestopt.par but no column: " + ", ".join(f"{k[1]}:{k[2]}" for k in missing))
        raise FileFormatError(samples.path, f"columns do not match the free parameters of {opt.path} ("
                              + "; ".join(parts) + ")")


def _potfiles(opt: ParFile, model: LenstoolModel) -> list:
    """Potfile definitions of bestopt.par with their members among the model's potentials."""
    out = []
    base = Path(opt.path).parent
    for j, b in enumerate(opt.blocks_of("potfile")):
        e = b.find("filein")
        if e is None or len(e.values) < 2:
            raise FileFormatError(opt.path, f"{_fmt_loc(b)}: expected 'filein TYPE FILE'", b.line)
        ftype = _value(opt.path, b, e, 0, int)
        cat = base / e.values[1]
        ez = b.find("zlens", "z_lens")
        zl = _value(opt.path, b, ez) if ez else 0.0
        em = b.find("mag0", "r200")
        mag0 = _value(opt.path, b, em) if em else 0.0
        es = b.find("slope")
        slope = _value(opt.path, b, es, 1) if es else 4.0
        ev = b.find("vdslope")
        vdslope = _value(opt.path, b, ev, 1) if ev else 4.0
        if ftype not in (1, 3):
            raise FileFormatError(opt.path, f"{_fmt_loc(b)}: potfile type {ftype} realisations are not supported "
                                            f"(expected filein 1 or 3: id x y a b theta mag lum)", e.line)
        if not cat.is_file():
            raise FileFormatError(opt.path, f"{_fmt_loc(b)}: potfile catalogue {cat} not found", e.line)
        ids = set()
        with open(cat, "r", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                t = line.split()
                if t and not t[0].startswith("#"):
                    ids.add(t[0])
        members = [i for i, p in enumerate(model.potentials)
                   if p.name in ids and abs(p.z_lens - zl) <= _TOL_Z and p.mag != 0]
        # consistency: the best model's members follow one scaling relation
        if members:
            s = np.array([model.potentials[i].v_disp_kms / _pow10(0.4 * (mag0 - model.potentials[i].mag) / vdslope)
                          for i in members])
            if s.max() - s.min() > 1e-3 * max(abs(s.mean()), 1e-30):
                raise FileFormatError(opt.path, f"{_fmt_loc(b)}: the potentials of {model.path} named after "
                                                f"{cat.name} do not follow one sigma scaling relation "
                                                f"(sigma* from {s.min():.4g} to {s.max():.4g} km/s)", b.line)
        out.append(_Potfile(index=j, path=str(cat), zlens=zl, mag0=mag0, slope=slope, vdslope=vdslope,
                            members=members))
    return out


# =============================================================================================
# image catalogues
# =============================================================================================
@dataclass(frozen=True)
class MultipleImage:
    """One observed image: id, sky position (deg), shape (a, b arcsec, theta deg), redshift, magnitude."""

    id: str
    ra_deg: float
    dec_deg: float
    a: float
    b: float
    theta_deg: float
    z: float
    mag: float
    line: int

    @property
    def system_root(self) -> str:
        """Lenstool's family key: the id minus its last character (indexCmp)."""
        return self.id[:-1] if len(self.id) > 1 else self.id


def _system_label(root: str) -> str:
    return root.rstrip(".") or root


@dataclass
class ImageCatalogue:
    """Observed multiple images (``mul_*.cat``), grouped into systems as Lenstool does."""

    path: str
    images: list
    excluded: int = 0

    def systems(self) -> dict:
        """{system label ("2"): [images]} in order of first appearance (label = root without the trailing '.')."""
        out: dict = {}
        for im in self.images:
            out.setdefault(_system_label(im.system_root), []).append(im)
        return out


def read_image_catalogue(path) -> ImageCatalogue:
    """Read a Lenstool multiple-image catalogue: ``id RA Dec a b theta z mag`` per line.

    Lines starting with ``#`` are excluded images (or comments), except ``#REFERENCE mode RA Dec``:
    mode 0 (or no such line) means absolute RA/Dec in degrees, mode 1 or 3 relative arcsec (x West,
    y North) about (RA, Dec), converted here to RA/Dec. A row must have 8 fields (``mag`` may be
    missing: 7); errors (:class:`FileFormatError`) name the file, the line and what was expected.
    """
    p = str(path)
    lines = read_text_lines(p)
    ref = None
    images = []
    excluded = 0
    names = set()
    for lineno, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = re.match(r"#\s*REFERENCE\s+(\S+)(?:\s+(\S+)\s+(\S+))?", s, flags=re.I)
            if m:
                try:
                    mode = int(float(m.group(1)))
                except ValueError:
                    raise FileFormatError(p, f"#REFERENCE expects a mode (0, 1 or 3), got {m.group(1)!r}",
                                          lineno) from None
                if mode == 0:
                    ref = None
                elif mode in (1, 3):
                    if m.group(2) is None:
                        raise FileFormatError(p, f"#REFERENCE {mode} expects RA and Dec", lineno)
                    try:
                        ref = (float(m.group(2)), float(m.group(3)))
                    except ValueError:
                        raise FileFormatError(p, f"#REFERENCE {mode} expects RA Dec in degrees, got "
                                                 f"{m.group(2)!r} {m.group(3)!r}", lineno) from None
                else:
                    raise FileFormatError(p, f"#REFERENCE mode {mode} is not supported (expected 0, 1 or 3)", lineno)
            else:
                excluded += 1
            continue
        toks = s.split()
        if len(toks) not in (7, 8):
            raise FileFormatError(p, f"expected 8 fields 'id RA Dec a b theta z mag', got {len(toks)}", lineno)
        try:
            v = [float(t) for t in toks[1:]]
        except ValueError:
            bad = next(t for t in toks[1:] if not _is_float(t))
            raise FileFormatError(p, f"non-numeric field {bad!r}: expected 'id RA Dec a b theta z mag' "
                                     f"with numbers after the id", lineno) from None
        if not all(math.isfinite(x) for x in v):
            raise FileFormatError(p, "non-finite field: expected finite numbers", lineno)
        if len(v) == 6:
            v.append(float("nan"))
        x, y, a, b, th, z, mag = v
        if ref is not None:
            x, y = (float(t) for t in lenstool_to_radec(x, y, ref[0], ref[1]))
        if not (-360.0 <= x <= 360.0 and -90.0 <= y <= 90.0):
            raise FileFormatError(p, f"position ({x}, {y}) is not RA, Dec in degrees (expected |RA| <= 360, "
                                     f"|Dec| <= 90; relative coordinates need a '#REFERENCE 3 RA Dec' line)", lineno)
        if a < 0 or b < 0 or z < 0:
            raise FileFormatError(p, f"expected a >= 0, b >= 0 and z >= 0, got a={a}, b={b}, z={z}", lineno)
        if toks[0] in names:
            raise FileFormatError(p, f"image id {toks[0]!r} appears twice", lineno)
        names.add(toks[0])
        images.append(MultipleImage(toks[0], x % 360.0, y, a, b, th, z, mag, lineno))
    if not images:
        raise FileFormatError(p, "no image rows (expected lines 'id RA Dec a b theta z mag')")
    return ImageCatalogue(path=p, images=images, excluded=excluded)


# =============================================================================================
# chires.dat
# =============================================================================================
@dataclass(frozen=True)
class ChiresImage:
    id: str
    z: float
    chi2: float
    rmss: float
    rmsi: float
    dx: float
    dy: float
    nwarn: int
    line: int


@dataclass
class ChiresSystem:
    """Lenstool's per-system line of chires.dat (rmss, rmsi in arcsec) and its per-image lines."""

    id: str
    z: float
    n_images: int
    chi2: float
    rmss: float
    rmsi: float
    nwarn: int
    line: int
    images: list = field(default_factory=list)


@dataclass
class ChiresTable:
    path: str
    systems: dict
    summary: dict


def read_chires(path) -> ChiresTable:
    """Read Lenstool's ``chires.dat`` ('chi multiples' table; other sections are skipped).

    Rows ``N ID z Narcs chip chix chiy chia rmss rmsi dx dy nwarn``: per image (dx, dy numbers),
    then the system (dx, dy = N/A, Narcs = number of images). Systems are keyed by label ("2").
    """
    p = str(path)
    lines = read_text_lines(p)
    systems: dict = {}
    summary: dict = {}
    pending: list = []
    in_table = False
    for lineno, raw in enumerate(lines, start=1):
        t = raw.split()
        if not t:
            continue
        if t[0] == "chi" and len(t) > 1 and t[1] == "multiples":
            in_table = True
            continue
        if t[0].startswith("log(Likelihood)") or t[0] == "chitot":
            try:
                val = float(t[-1])
            except ValueError:
                raise FileFormatError(p, f"{t[0]} line: expected a number", lineno) from None
            if t[0] == "chitot":
                summary["chitot"] = val
            elif in_table:
                summary["lnlike_multiples"] = val
            else:
                summary["lnlike"] = val
            in_table = False
            continue
        if not in_table:
            continue
        if t[0] == "N" and "rmss" in t:
            continue
        if t[0] == "chimul":
            try:
                summary.update(chi2=float(t[1]), rmss=float(t[5]), rmsi=float(t[6]))
            except (IndexError, ValueError):
                raise FileFormatError(p, "chimul line: expected 'chimul chip chix chiy chia rmss rmsi ...'",
                                      lineno) from None
            continue
        if len(t) != 13:
            raise FileFormatError(p, f"expected 13 columns 'N ID z Narcs chip chix chiy chia rmss rmsi dx dy nwarn', "
                                     f"got {len(t)}", lineno)
        try:
            z = float(t[2])
            narcs = int(t[3])
            chip = float(t[4])
            rmss = float(t[8])
            rmsi = float(t[9])
            nwarn = int(t[12])
            if t[10] == "N/A":
                dx = dy = None
            else:
                dx, dy = float(t[10]), float(t[11])
        except ValueError:
            raise FileFormatError(p, "non-numeric value: expected 'N ID z Narcs chip chix chiy chia rmss rmsi dx dy "
                                     "nwarn'", lineno) from None
        if dx is None:
            root = t[1][:-1] if len(t[1]) > 1 else t[1]
            label = _system_label(root)
            systems[label] = ChiresSystem(label, z, narcs, chip, rmss, rmsi, nwarn, lineno, images=pending)
            pending = []
        else:
            pending.append(ChiresImage(t[1], z, chip, rmss, rmsi, dx, dy, nwarn, lineno))
    if not systems:
        raise FileFormatError(p, "no 'chi multiples' table with system lines found")
    return ChiresTable(path=p, systems=systems, summary=summary)


def redshifts_from_chires(chires: ChiresTable, catalogue: ImageCatalogue | None = None,
                          model: LenstoolModel | None = None, tol: float = 6e-4) -> dict:
    """Per-system redshifts from chires.dat (printed with 3 decimals), sharpened where possible.

    Where the catalogue's redshift or the model's optimised ``z_m_limit`` value agrees with the
    chires.dat value to ``tol`` (rounding), that more precise value is used; otherwise (e.g. a
    catalogue z of 0 for a redshift Lenstool optimised) the chires.dat value.
    """
    out = {}
    cat = catalogue.systems() if catalogue is not None else {}
    for label, s in chires.systems.items():
        z = s.z
        cands = []
        if model is not None:
            zm = model.system_redshifts.get(label + ".", model.system_redshifts.get(label))
            if zm is not None:
                cands.append(zm)
        if label in cat:
            cands.append(cat[label][0].z)
        for c in cands:
            if abs(c - s.z) <= tol:
                z = c
                break
        out[label] = z
    return out


# =============================================================================================
# image-system residuals (o_chi.c, chi2_img under CHIRES)
# =============================================================================================
@dataclass
class SystemCheck:
    """Source- and image-plane residuals of one multiple-image system (arcsec)."""

    id: str
    z: float
    n_images: int
    rms_source_arcsec: float
    rms_image_arcsec: float
    n_found: int
    image_ids: list
    magnifications: list
    source_offsets_arcsec: list      # |beta_i - B|
    image_offsets_east_north: list   # (dx East, dy North) predicted - observed, as chires.dat's dx, dy
    barycentre_radec: tuple
    predicted_lenstool_arcsec: list = field(default_factory=list)   # predicted images (x West, y North)

    def to_dict(self) -> dict:
        return {"id": self.id, "z": self.z, "n_images": self.n_images, "rms_source_arcsec": self.rms_source_arcsec,
                "rms_image_arcsec": self.rms_image_arcsec, "n_found": self.n_found, "image_ids": self.image_ids,
                "magnifications": self.magnifications, "source_offsets_arcsec": self.source_offsets_arcsec,
                "image_offsets_east_north": self.image_offsets_east_north,
                "barycentre_radec": list(self.barycentre_radec),
                "predicted_lenstool_arcsec": self.predicted_lenstool_arcsec}


@dataclass
class ImageCheck:
    model: str
    catalogue: str
    barycentre: str
    cosmology: str
    systems: list
    skipped: list

    def by_id(self) -> dict:
        return {s.id: s for s in self.systems}

    def to_dict(self) -> dict:
        return {"model": self.model, "catalogue": self.catalogue, "barycentre": self.barycentre,
                "cosmology": self.cosmology, "systems": [s.to_dict() for s in self.systems],
                "skipped": [{"id": i, "reason": r} for i, r in self.skipped]}


def _solve_images(model: LenstoolModel, x0, y0, bx, by, z, cosmo, steps: int = 60, max_step: float = 1.0,
                  tol: float = 1e-7):
    """Newton's method on beta(theta) = (bx, by) from each (x0, y0) (Lenstool coordinates, arrays).

    ``z`` is one source redshift per point. Steps are capped at ``max_step`` arcsec (Newton can
    jump across a critical curve). Returns (x, y, found): found where the source-plane miss,
    scaled to the image plane by sqrt|mu|, is below 1 milliarcsec (Lenstool accepts < 0.1").
    """
    x = np.array(x0, dtype=float)
    y = np.array(y0, dtype=float)
    for _ in range(steps):
        sx, sy = model.source_positions_lenstool(x, y, z, cosmo)
        fx = np.asarray(sx) - bx
        fy = np.asarray(sy) - by
        J = np.asarray(model.jacobian_lenstool(x, y, z, cosmo))
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (J[:, 1, 1] * fx - J[:, 0, 1] * fy) / det
            dy = (-J[:, 1, 0] * fx + J[:, 0, 0] * fy) / det
        n = np.hypot(dx, dy)
        ok = np.isfinite(n)
        scale = np.where(n > max_step, max_step / np.where(n > 0, n, 1.0), 1.0)
        x = np.where(ok, x - scale * dx, x)
        y = np.where(ok, y - scale * dy, y)
        if np.all(ok & (n < tol)):
            break
    sx, sy = model.source_positions_lenstool(x, y, z, cosmo)
    mu = np.abs(model.magnification_lenstool(x, y, z, cosmo))
    miss = np.hypot(np.asarray(sx) - bx, np.asarray(sy) - by) * np.sqrt(np.where(np.isfinite(mu), mu, 0.0))
    found = np.isfinite(x) & np.isfinite(y) & (miss < 1e-3)
    return x, y, found


def check_images(model: LenstoolModel, catalogue: ImageCatalogue, redshifts: Mapping[str, float] | None = None,
                 barycentre: str = "magnification", cosmology: Cosmology | None = None) -> ImageCheck:
    """Per-system source-plane and image-plane rms of a model on an image catalogue (module docstring).

    ``redshifts`` ({system label: z}, e.g. from :func:`redshifts_from_chires`) override, in this
    order, the model's optimised ``z_m_limit`` redshifts and the catalogue's. ``barycentre`` is
    ``"magnification"`` (|mu|-weighted, the 2017 CATS builds) or ``"mean"``. ``cosmology``
    defaults to the model's (to compare with Lenstool). Systems with fewer than 2 images or a
    redshift not behind the lens are listed in ``skipped`` with the reason. All systems are
    traced together (one compiled function for every redshift).
    """
    if barycentre not in ("magnification", "mean"):
        raise InputError(f"barycentre must be 'magnification' or 'mean', got {barycentre!r}")
    cosmo = model._cosmo(cosmology)
    redshifts = dict(redshifts or {})
    todo = []
    skipped = []
    for label, ims in catalogue.systems().items():
        root = ims[0].system_root
        if label in redshifts:
            z = float(redshifts[label])
        elif root in model.system_redshifts:
            z = float(model.system_redshifts[root])
        else:
            z = float(ims[0].z)
        if len(ims) < 2:
            skipped.append((label, f"{len(ims)} image: a system needs at least 2"))
            continue
        if not z > model.z_planes[0]:
            skipped.append((label, f"z = {z:g} is not behind the lens (z_lens = {model.z_planes[0]:g}); "
                                   f"give its redshift (e.g. --z-from chires.dat)"))
            continue
        todo.append((label, z, ims))
    systems = []
    if todo:
        sid = np.concatenate([np.full(len(ims), k) for k, (_, _, ims) in enumerate(todo)])
        zz = np.concatenate([np.full(len(ims), z) for _, z, ims in todo])
        ra = np.array([im.ra_deg for _, _, ims in todo for im in ims])
        dec = np.array([im.dec_deg for _, _, ims in todo for im in ims])
        xl, yl = (np.asarray(v, dtype=float) for v in model.radec_to_lenstool(ra, dec))
        sx, sy = (np.asarray(v) for v in model.source_positions_lenstool(xl, yl, zz, cosmo))
        mu = np.abs(model.magnification_lenstool(xl, yl, zz, cosmo))
        bx = np.empty_like(sx)
        by = np.empty_like(sy)
        for k in range(len(todo)):
            m = sid == k
            w = mu[m] if barycentre == "magnification" else np.ones(m.sum())
            if not np.all(np.isfinite(w)) or np.sum(w) <= 0:
                w = np.ones(m.sum())
            bx[m] = np.sum(w * sx[m]) / np.sum(w)
            by[m] = np.sum(w * sy[m]) / np.sum(w)
        px, py, found = _solve_images(model, xl, yl, bx, by, zz, cosmo)
        px = np.where(found, px, xl)
        py = np.where(found, py, yl)
        dxe = -(px - xl)                     # East offset (chires.dat prints -dx of the West axis)
        dyn = py - yl
        ds = np.hypot(sx - bx, sy - by)
        for k, (label, z, ims) in enumerate(todo):
            m = sid == k
            nf = int(found[m].sum())
            rmss = float(np.sqrt(np.mean(ds[m] ** 2)))
            rmsi = float(np.sqrt(np.sum(dxe[m] ** 2 + dyn[m] ** 2) / nf)) if nf else float("nan")
            bra, bdec = lenstool_to_radec(bx[m][0], by[m][0], *model.reference)
            systems.append(SystemCheck(
                id=label, z=z, n_images=len(ims), rms_source_arcsec=rmss, rms_image_arcsec=rmsi, n_found=nf,
                image_ids=[im.id for im in ims], magnifications=[float(v) for v in mu[m]],
                source_offsets_arcsec=[float(v) for v in ds[m]],
                image_offsets_east_north=[(float(a), float(b)) for a, b in zip(dxe[m], dyn[m])],
                barycentre_radec=(float(bra), float(bdec)),
                predicted_lenstool_arcsec=[(float(a), float(b)) for a, b in zip(px[m], py[m])]))
    return ImageCheck(model=model.name, catalogue=catalogue.path, barycentre=barycentre, cosmology=cosmo.name,
                      systems=systems, skipped=skipped)
