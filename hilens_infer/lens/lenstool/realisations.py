"""bayes.dat MCMC realisations: reading the samples and turning a row into a lens model.

:func:`read_bayes` (``bayes.dat`` / ``bayestot.dat``: :class:`BayesSamples`, :class:`BayesColumn`),
:func:`free_parameters` of an optimisation file (``bestopt.par``), the check that both agree, and
``RealisationSource``, which :meth:`~hilens_infer.lens.lenstool.LenstoolModel.realisation` uses to
build the k-th sample (potentials by name, system redshifts, potfile scaling relations) of any
:class:`RealisedModel`.

* **bayes.dat** columns (``#``-lines, in order): ``#Nsample``, ``#ln(Lhood)``, then per optimised
  potential ``#NAME : x (arcsec)``, ``y (arcsec)``, ``emass`` (or ``gamma`` for profil 14),
  ``theta (deg)``, ``rc (arcsec|kpc)``, ``sigma (km/s)``, ``rcut (arcsec|kpc)``; then
  ``#Redshift of IMAGE`` for optimised system redshifts; then ``#PotN rcut (arcsec)`` /
  ``#PotN sigma (km/s)`` for the scaling relation of the N-th potfile; last ``#Chi2``.
  Potfile members scale as in ``potfile`` (its docstring).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from ...errors import FileFormatError, read_text_lines
from .frame import kpc_function
from .par import ParFile, fmt_loc, is_float, entry_value, z_m_limits, read_par
from .potentials import LenstoolPotential, pow10
from .potfile import potfile_definitions



class RealisedModel(Protocol):
    """What :class:`RealisationSource` uses of the model it turns into realisations
    (:class:`~hilens_infer.lens.lenstool.LenstoolModel` implements it): the model file (``path``), its potentials
    (file order), optimised system redshifts, cosmology (kpc <-> arcsec of the samples), metadata, and
    ``copy``, which builds the realisation from new potentials, name, system redshifts and metadata."""

    name: str
    path: str | None
    potentials: list
    system_redshifts: dict
    cosmology: object
    metadata: dict

    def copy(self, potentials=None, name=None, system_redshifts=None, metadata=None): ...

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
            bad = next(t for t in toks if not is_float(t))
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
                    raise FileFormatError(par.path, f"unknown key {e.key!r} in {fmt_loc(b)}: expected one of "
                                                    f"{', '.join(sorted(_LIMIT_KEYS))}", e.line)
                if entry_value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    out.append(("potential", b.label, canon, e.line))
    for z in z_m_limits(par):
        if z["block"] != 0:
            out.append(("redshift", z["root"], "z", z["line"]))
    for j, b in enumerate(par.blocks_of("potfile")):
        for e in b.entries:
            if e.key in ("sigma", "cutkpc", "cut", "corekpc", "core") and len(e.values) >= 3:
                if entry_value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    param = {"sigma": "sigma", "cutkpc": "rcut", "cut": "rcut"}.get(e.key, "rc")
                    out.append(("potfile", j, param, e.line))
            elif e.key in ("slope", "vdslope", "vdscatter", "rcutscatter") and len(e.values) >= 2:
                if entry_value(par.path, b, e, 0, int, "an integer block flag") != 0:
                    out.append(("potfile", j, e.key, e.line))
    for b in par.blocks_of("cosmolimit"):
        for e in b.entries:
            if e.values and entry_value(par.path, b, e, 0, int, "an integer block flag") != 0:
                out.append(("cosmology", None, e.key, e.line))
    return out


class RealisationSource:
    """bayes.dat + bestopt.par of a model, checked against each other, producing realisations."""

    def __init__(self, model: RealisedModel, samples: BayesSamples, bestopt_path: str | None,
                 potfiles: list):
        self.model = model
        self.samples = samples
        self.bestopt_path = bestopt_path
        self.potfiles = potfiles

    @classmethod
    def discover(cls, model: RealisedModel):
        if model.path is None:
            return None
        d = Path(model.path).parent
        bayes = next((d / n for n in ("bayes.dat", "bayestot.dat") if (d / n).is_file()), None)
        if bayes is None:
            return None
        bestopt = d / "bestopt.par"
        return cls.load(model, bayes, bestopt if bestopt.is_file() else None)

    @classmethod
    def load(cls, model: RealisedModel, bayes: Path, bestopt: Path | None):
        samples = read_bayes(bayes)
        potfiles: list = []
        if bestopt is not None:
            opt = read_par(bestopt)
            _check_columns(samples, opt)
            potfiles = potfile_definitions(opt, model.potentials, model.path)
        elif any(c.kind == "potfile" for c in samples.columns):
            raise FileFormatError(str(bayes), "has potfile columns but there is no bestopt.par next to it "
                                              "(needed for the potfile scaling relations)")
        return cls(model, samples, str(bestopt) if bestopt else None, potfiles)

    def model_for(self, k: int) -> RealisedModel:
        m = self.model
        row = self.samples.data[k]
        pots = list(m.potentials)
        by_name = {p.name: i for i, p in enumerate(pots)}
        sysz = dict(m.system_redshifts)
        cosmo = m.cosmology
        kpc_of = kpc_function(cosmo, self.samples.path)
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
                        pots[i] = replace(p, v_disp_kms=v * pow10(f / pf.vdslope))
                    elif c.param == "rcut":
                        r = v * pow10(f * 2.0 / pf.slope)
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
