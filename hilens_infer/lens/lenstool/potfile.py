"""Potfiles: catalogues of galaxy-scale clumps scaled from their magnitudes (``set_potfile.c``).

``potfile_potentials`` expands a ``potfile`` block of a model file into its clumps, so
``bestopt.par`` rebuilds ``best.par`` (to 1e-6" for Abell 370); ``_Potfile`` / ``potfile_definitions`` are the
potfile definitions of ``bestopt.par`` with their members among a model's potentials, which MCMC
realisations rescale (``realisations``). A potfile member (a potential of ``best.par`` named after a
catalogue id of that potfile, at its ``zlens``) scales as sigma = sigma* 10^(0.4 (mag0 - mag) / vdslope),
rcut = rcut* 10^(0.4 (mag0 - mag) 2 / slope) (``set_potfile.c``, ``scale_pot``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import FileFormatError
from .frame import lenstool_to_radec, radec_to_lenstool
from .par import ParBlock, ParFile, fmt_loc, entry_value
from .potentials import TOL_Z, LenstoolPotential, pow10


def potfile_potentials(par: ParFile, block: ParBlock, kpc_of, ref) -> list:
    """The clumps of a ``potfile`` block of the model file (set_potfile.c, ftype 1/3, profil 81).

    Catalogue ``id x y a b theta mag lum`` (``#REFERENCE 3 RA Dec``: relative arcsec, x West; no
    header: relative to the model's reference, Lenstool's ``convertXY_compat``; ``#REFERENCE 0``:
    absolute degrees), path relative to the .par file. e = (a^2-b^2)/(a^2+b^2), theta in deg,
    rc = core 10^(0.4 (mag0 - mag)/2), sigma = sigma* 10^(0.4 (mag0-mag)/vdslope),
    rcut = rcut* 10^(0.4 (mag0-mag) 2/slope), with the first value of ``sigma``/``cut(kpc)``
    (bestopt.par writes the best-fit value there).
    """
    path = par.path
    where = fmt_loc(block)
    e = block.find("filein")
    if e is None or len(e.values) < 2:
        raise FileFormatError(path, f"{where}: expected 'filein TYPE FILE'", block.line)
    ftype = entry_value(path, block, e, 0, int, "an integer file type")
    if ftype not in (1, 3):
        raise FileFormatError(path, f"{where}: potfile file type {ftype} is not supported (expected 1 or 3: "
                                    f"'id x y a b theta mag lum')", e.line)
    cat = Path(path).parent / e.values[1]
    et = block.find("type")
    ptype = entry_value(path, block, et, 0, int, "a profile number") if et else 81
    if ptype != 81:
        raise FileFormatError(path, f"{where}: potfile profil {ptype} is not supported (expected 81)", et.line)
    ez = block.find("zlens", "z_lens")
    zl = entry_value(path, block, ez) if ez else 0.0
    if not 0 < zl <= 20:
        raise FileFormatError(path, f"{where}: expected 0 < zlens <= 20, got {zl:g}", ez.line if ez else block.line)

    def scal(keys, kpc_key):
        ent = block.find(*keys)
        if ent is None:
            return None, None
        idx = 1 if len(ent.values) >= 3 else 0
        v = entry_value(path, block, ent, idx)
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
    mag0 = entry_value(path, block, em) if em else 0.0
    esl = block.find("slope")
    slope = entry_value(path, block, esl, 1 if len(esl.values) >= 2 else 0) if esl else 4.0
    evd = block.find("vdslope")
    vdslope = entry_value(path, block, evd, 1 if len(evd.values) >= 2 else 0) if evd else 4.0
    if slope == 0 or vdslope == 0:
        raise FileFormatError(path, f"{where}: slope and vdslope must be non-zero", block.line)
    for key in ("vdscatter", "rcutscatter"):
        ent = block.find(key)
        if ent is not None and entry_value(path, block, ent, 0, int, "an integer block flag") != 0:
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
            # set_potfile.c skips rows that do not scan 8 fields; a galaxy silently missing from the model is
            # worse than a stop, so a short or non-numeric row is an error here
            if len(t) < 8:
                raise FileFormatError(str(cat), f"potfile row has {len(t)} fields; expected 8 "
                                                f"('id x y a b theta mag lum')", lineno)
            try:
                x, y, a, b, th, mag = (float(v) for v in t[1:7])
                float(t[7])
            except ValueError:
                raise FileFormatError(str(cat), "potfile row: expected numbers in fields 2-8 "
                                                "('id x y a b theta mag lum')", lineno) from None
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
            rc = core * pow10(f / 2.0)
            rcut = cut * pow10(f * 2.0 / slope)
            sig = sigma * pow10(f / vdslope)
            if not (0 <= rc < rcut and math.isfinite(rcut) and math.isfinite(sig) and sig >= 0):
                raise FileFormatError(str(cat), f"potfile clump {t[0]}: core {rc:g} and cut {rcut:g} arcsec "
                                                f"(expected core < cut)", lineno)
            kpc = kpc_of(zl)
            out.append(LenstoolPotential(name=t[0], profil=81, z_lens=zl, x_arcsec=x, y_arcsec=y, emass=emass,
                                         theta_deg=th, rc_arcsec=rc, rcut_arcsec=rcut, v_disp_kms=sig, mag=mag,
                                         line=block.line, rc_kpc=rc * kpc, rcut_kpc=rcut * kpc))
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


def potfile_definitions(opt: ParFile, potentials, model_path) -> list:
    """Potfile definitions of bestopt.par with their members among a model's ``potentials``
    (:class:`LenstoolPotential`, file order; ``model_path`` names the model file in errors)."""
    out = []
    base = Path(opt.path).parent
    for j, b in enumerate(opt.blocks_of("potfile")):
        e = b.find("filein")
        if e is None or len(e.values) < 2:
            raise FileFormatError(opt.path, f"{fmt_loc(b)}: expected 'filein TYPE FILE'", b.line)
        ftype = entry_value(opt.path, b, e, 0, int)
        cat = base / e.values[1]
        ez = b.find("zlens", "z_lens")
        zl = entry_value(opt.path, b, ez) if ez else 0.0
        em = b.find("mag0", "r200")
        mag0 = entry_value(opt.path, b, em) if em else 0.0
        es = b.find("slope")
        slope = entry_value(opt.path, b, es, 1) if es else 4.0
        ev = b.find("vdslope")
        vdslope = entry_value(opt.path, b, ev, 1) if ev else 4.0
        if ftype not in (1, 3):
            raise FileFormatError(opt.path, f"{fmt_loc(b)}: potfile type {ftype} realisations are not supported "
                                            f"(expected filein 1 or 3: id x y a b theta mag lum)", e.line)
        if not cat.is_file():
            raise FileFormatError(opt.path, f"{fmt_loc(b)}: potfile catalogue {cat} not found", e.line)
        ids = set()
        with open(cat, "r", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                t = line.split()
                if t and not t[0].startswith("#"):
                    ids.add(t[0])
        members = [i for i, p in enumerate(potentials)
                   if p.name in ids and abs(p.z_lens - zl) <= TOL_Z and p.mag != 0]
        # consistency: the best model's members follow one scaling relation
        if members:
            s = np.array([potentials[i].v_disp_kms / pow10(0.4 * (mag0 - potentials[i].mag) / vdslope)
                          for i in members])
            if s.max() - s.min() > 1e-3 * max(abs(s.mean()), 1e-30):
                raise FileFormatError(opt.path, f"{fmt_loc(b)}: the potentials of {model_path} named after "
                                                f"{cat.name} do not follow one sigma scaling relation "
                                                f"(sigma* from {s.min():.4g} to {s.max():.4g} km/s)", b.line)
        out.append(_Potfile(index=j, path=str(cat), zlens=zl, mag0=mag0, slope=slope, vdslope=vdslope,
                            members=members))
    return out
