"""Empirical HI scaling relations: HI size (Wang+2016), H2/HI ratio (Obreschkow+2009), M*->M_HI (Maddox+2015).

All functions are pure ``jax.numpy`` (jit-, vmap- and grad-able) and broadcast over their arguments.
Masses are log10(M / Msun), lengths kpc, scatters dex. METHOD.md "HI disk" and "HI mass prior from the
stellar mass" are the science these implement.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..errors import FileFormatError, InputError, read_text_lines
from ..validate import finite, in_range

# ---- Wang et al. 2016 (MNRAS 460, 2143) HI size-mass relation ----------------------------------------
#: slope of log10(D_HI/kpc) against log10(M_HI/Msun) (Wang et al. 2016, MNRAS 460, 2143, their D_HI-M_HI fit)
WANG16_SLOPE = 0.506
#: intercept of the same fit (Wang et al. 2016)
WANG16_INTERCEPT = -3.293
#: intrinsic+observed scatter of log10 D_HI about the fit, dex (Wang et al. 2016 quote ~0.06 dex)
WANG16_SCATTER_DEX = 0.06
#: surface density that defines D_HI, Msun/pc^2 (Wang et al. 2016; Broeils & Rhee 1997)
SIGMA_DHI_MSUN_PER_PC2 = 1.0
#: the same in Msun/kpc^2 (1 pc^-2 = 1e6 kpc^-2)
SIGMA_DHI_MSUN_PER_KPC2 = 1.0e6


def hi_diameter_kpc(log_mhi, log_dhi_offset=0.0, xp=jnp):
    """HI diameter D_HI in kpc, where the face-on HI surface density falls to 1 Msun/pc^2.

    log10(D_HI/kpc) = 0.506 log10(M_HI/Msun) - 3.293 + log_dhi_offset   (Wang et al. 2016, MNRAS 460, 2143).

    Parameters
    ----------
    log_mhi : log10(M_HI / Msun).
    log_dhi_offset : offset from the mean relation in dex; draw it from Normal(0, WANG16_SCATTER_DEX)
        to include the relation's ~0.06 dex scatter (0 gives the mean relation).
    xp : the array module, ``jax.numpy`` (default) or ``numpy`` (no JAX dispatch: per-draw set-up code).
    """
    log_mhi = xp.asarray(log_mhi, dtype=float)
    return 10.0 ** (WANG16_SLOPE * log_mhi + WANG16_INTERCEPT + log_dhi_offset)


# ---- Obreschkow et al. 2009 (ApJ 698, 1467) H2/HI ratio ----------------------------------------------
def h2_hi_ratio(r_c):
    """Galaxy-integrated molecular-to-atomic mass ratio M_H2/M_HI (dimensionless) for a disk with central ratio R_c.

    M_H2/M_HI = 1 / (3.44 R_c^-0.506 + 4.82 R_c^-1.054)   (Obreschkow et al. 2009, ApJ 698, 1467, fit to
    the integral of their Sigma_H2/Sigma_HI profile; as quoted in METHOD.md "HI disk").

    ``r_c`` is the central H2/HI surface-density ratio R_mol^c (dimensionless, > 0).
    """
    r_c = jnp.asarray(r_c, dtype=float)
    return 1.0 / (3.44 * r_c ** -0.506 + 4.82 * r_c ** -1.054)


# ---- Maddox et al. 2015 (MNRAS 447, 1610) M* -> M_HI ---------------------------------------------------
@dataclass(frozen=True)
class MaddoxRelation:
    """Mean log10 M_HI and its scatter as functions of log10 M* (z = 0, HI-selected ALFALFA x SDSS galaxies).

    Mean: a continuous broken line in log-log,

        <log M_HI> = log_mhi_at_break + slope_low  (log M* - log_mstar_break)   for log M* <  break
                   = log_mhi_at_break + slope_high (log M* - log_mstar_break)   for log M* >= break

    Scatter: linear interpolation in log M* between ``scatter_nodes`` (held constant outside them).

    Provenance of the defaults (read this before relying on them). Maddox et al. 2015 (MNRAS 447, 1610,
    "Variation of galactic cold gas reservoirs with stellar mass") show, for ALFALFA alpha.40 x SDSS, that the
    mean HI mass rises steeply with M* below M* ~ 1e9 Msun and flattens above it, with a scatter of
    ~0.3 dex that shrinks at the high-mass end (their binned M_HI-M* relation). Their tabulated bin values
    could NOT be consulted when this was written (no copy of the paper was reachable), so the defaults are:

    * break at log M* = 9.0 (Maddox et al. 2015, text: the relation changes slope near 1e9 Msun);
    * slopes 0.712 (below) and 0.276 (above): recalled from the ALFALFA broken power law of the same
      collaboration (Huang et al. 2012, ApJ 756, 113), *not verified* against either paper;
    * log M_HI = 9.40 at the break: the mean of the two recalled branches' values at log M* = 9
      (9.525 and 9.267), chosen to make the mean continuous; uncertain by ~0.15 dex;
    * scatter 0.30 dex up to log M* = 9.5, falling linearly to 0.20 dex at log M* = 11.0
      (shape from the description above; the numbers are rounded guesses, uncertain by ~0.05-0.1 dex).

    Replace them with the published table values (construct a ``MaddoxRelation`` with other numbers)
    when those are at hand; ``describe()`` records what was used, with ``verified=False`` for the defaults.
    The relation is assumed not to evolve with redshift (METHOD.md, a conservative choice).
    """

    log_mstar_break: float = 9.0
    log_mhi_at_break: float = 9.40
    slope_low: float = 0.712
    slope_high: float = 0.276
    scatter_nodes_log_mstar: tuple = (9.5, 11.0)
    scatter_nodes_dex: tuple = (0.30, 0.20)
    #: log M* range covered by the ALFALFA x SDSS data (outside it the relation is extrapolated)
    valid_log_mstar: tuple = (7.0, 11.5)
    source: str = ("Maddox et al. 2015, MNRAS 447, 1610 (shape); slopes recalled from Huang et al. 2012, "
                   "ApJ 756, 113; normalisation and scatter nodes approximate")
    verified: bool = False

    def __post_init__(self):
        finite("log_mstar_break", self.log_mstar_break)
        finite("log_mhi_at_break", self.log_mhi_at_break)
        finite("slope_low", self.slope_low)
        finite("slope_high", self.slope_high)
        xs = tuple(float(v) for v in self.scatter_nodes_log_mstar)
        ss = tuple(float(v) for v in self.scatter_nodes_dex)
        # store tuples so that the frozen dataclass stays hashable (usable as a jit static argument)
        object.__setattr__(self, "scatter_nodes_log_mstar", xs)
        object.__setattr__(self, "scatter_nodes_dex", ss)
        object.__setattr__(self, "valid_log_mstar", tuple(float(v) for v in self.valid_log_mstar))
        if len(xs) == 0 or len(xs) != len(ss):
            raise InputError("scatter_nodes_log_mstar and scatter_nodes_dex must be non-empty and of equal "
                             f"length, got {len(xs)} and {len(ss)}")
        for i, (x, s) in enumerate(zip(xs, ss)):
            finite(f"scatter_nodes_log_mstar[{i}]", x)
            in_range(f"scatter_nodes_dex[{i}]", s, 0.0, None, lo_open=True, unit="dex")
        if any(b <= a for a, b in zip(xs[:-1], xs[1:])):
            raise InputError(f"scatter_nodes_log_mstar must be strictly increasing, got {xs}")

    def __call__(self, log_mstar):
        """(mean log10 M_HI, scatter in dex) at log10(M*/Msun) ``log_mstar`` (broadcasts; jnp)."""
        x = jnp.asarray(log_mstar, dtype=float)
        d = x - self.log_mstar_break
        mean = self.log_mhi_at_break + jnp.where(d < 0.0, self.slope_low, self.slope_high) * d
        xs = jnp.asarray(self.scatter_nodes_log_mstar, dtype=float)
        ss = jnp.asarray(self.scatter_nodes_dex, dtype=float)
        scatter = jnp.interp(x, xs, ss)  # constant beyond the end nodes
        return mean, scatter

    def describe(self) -> dict:
        """Plain-dict description of the relation (for metadata of simulation sets and posteriors)."""
        return {"relation": "Maddox2015 M*-M_HI (broken line)", "log_mstar_break": float(self.log_mstar_break),
                "log_mhi_at_break": float(self.log_mhi_at_break), "slope_low": float(self.slope_low),
                "slope_high": float(self.slope_high),
                "scatter_nodes_log_mstar": [float(v) for v in self.scatter_nodes_log_mstar],
                "scatter_nodes_dex": [float(v) for v in self.scatter_nodes_dex],
                "valid_log_mstar": [float(v) for v in self.valid_log_mstar], "source": self.source,
                "verified": bool(self.verified)}


#: the default relation (see :class:`MaddoxRelation` for where its numbers come from and how certain they are)
MADDOX2015 = MaddoxRelation()


def maddox_log_mhi(log_mstar, relation: MaddoxRelation | None = None):
    """Mean log10(M_HI/Msun) and its scatter (dex) at stellar mass log10(M*/Msun) (Maddox et al. 2015, MNRAS 447, 1610).

    Returns ``(mean, scatter)`` as jnp arrays broadcast to ``log_mstar``. ``relation`` defaults to
    :data:`MADDOX2015`, whose coefficients are approximate (see :class:`MaddoxRelation`).
    Outside ``relation.valid_log_mstar`` the mean is extrapolated linearly and the scatter held constant.
    """
    return (MADDOX2015 if relation is None else relation)(log_mstar)


# ---- published M* -> M_HI tables (Calette et al. 2018; Brown et al. 2017) -----------------------------
@dataclass(frozen=True)
class TabulatedRelation:
    """A published M* -> M_HI relation given as a table of log10(M_HI/M*) against log10 M*.

    ``log_mstar``: table nodes [log10 Msun], strictly increasing; ``log_ratio``: log10(M_HI/M*) there;
    ``scatter_dex``: the population's 1-sigma scatter of log M_HI at each node [dex]. Between nodes the ratio
    and the scatter are interpolated linearly; outside the table they are held at the end values (M_HI
    proportional to M* there), and ``valid_log_mstar`` records the table's range. ``name``, ``source``
    (paper and file) and ``scatter_note`` (where the scatter comes from) travel into every output's metadata.
    Same interface as :class:`MaddoxRelation` (``relation(log_mstar) -> (mean, scatter)``, ``describe()``).
    """

    name: str
    log_mstar: tuple
    log_ratio: tuple
    scatter_dex: tuple
    source: str
    scatter_note: str = ""
    verified: bool = True

    def __post_init__(self):
        xs = tuple(float(v) for v in self.log_mstar)
        rs = tuple(float(v) for v in self.log_ratio)
        ss = tuple(float(v) for v in self.scatter_dex)
        object.__setattr__(self, "log_mstar", xs)
        object.__setattr__(self, "log_ratio", rs)
        object.__setattr__(self, "scatter_dex", ss)
        if len(xs) < 2 or len(xs) != len(rs) or len(xs) != len(ss):
            raise InputError(f"relation {self.name}: log_mstar, log_ratio and scatter_dex need >= 2 nodes of equal "
                             f"length, got {len(xs)}, {len(rs)}, {len(ss)}")
        for i, (x, r, s) in enumerate(zip(xs, rs, ss)):
            finite(f"relation {self.name}: log_mstar[{i}]", x)
            finite(f"relation {self.name}: log_ratio[{i}]", r)
            in_range(f"relation {self.name}: scatter_dex[{i}]", s, 0.0, None, lo_open=True, unit="dex")
        if any(b <= a for a, b in zip(xs[:-1], xs[1:])):
            raise InputError(f"relation {self.name}: log_mstar must be strictly increasing, got {xs}")

    @property
    def valid_log_mstar(self) -> tuple:
        """The log M* range the table covers [log10 Msun]."""
        return (self.log_mstar[0], self.log_mstar[-1])

    def __call__(self, log_mstar):
        """(mean log10 M_HI, scatter in dex) at log10(M*/Msun) ``log_mstar`` (broadcasts; jnp)."""
        x = jnp.asarray(log_mstar, dtype=float)
        xs = jnp.asarray(self.log_mstar, dtype=float)
        mean = x + jnp.interp(x, xs, jnp.asarray(self.log_ratio, dtype=float))
        return mean, jnp.interp(x, xs, jnp.asarray(self.scatter_dex, dtype=float))

    def describe(self) -> dict:
        """Plain-dict description (for metadata of simulation sets, tables and reports)."""
        return {"relation": self.name, "log_mstar": list(self.log_mstar), "log_mhi_over_mstar": list(self.log_ratio),
                "scatter_dex": list(self.scatter_dex), "valid_log_mstar": list(self.valid_log_mstar),
                "extrapolation": "log(M_HI/M*) and scatter held at the table's end values",
                "source": self.source, "scatter_note": self.scatter_note, "verified": bool(self.verified)}


def _read_columns(path, ncol: int) -> list:
    rows = []
    for lineno, raw in enumerate(read_text_lines(path), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        toks = s.split()
        if len(toks) != ncol:
            raise FileFormatError(path, f"expected {ncol} numbers per row, got {len(toks)}", lineno)
        try:
            rows.append([float(t) for t in toks])
        except ValueError:
            raise FileFormatError(path, f"expected {ncol} numbers, got {s!r}", lineno) from None
    if len(rows) < 2:
        raise FileFormatError(path, f"expected at least 2 rows of {ncol} numbers, got {len(rows)}")
    return rows


def read_calette2018(path) -> TabulatedRelation:
    """Calette et al. 2018 (PASA 35, e031; arXiv:1803.07692) late types: ``log_mstar mean lo_1sigma hi_1sigma``
    of log10(M_HI/M*) (``../shared/data/hi_scaling/calette2018_ltg.dat``). The scatter is half the width between
    the tabulated 1-sigma bounds of the distribution."""
    rows = _read_columns(path, 4)
    return TabulatedRelation(
        "calette2018-ltg", tuple(r[0] for r in rows), tuple(r[1] for r in rows),
        tuple(0.5 * (r[3] - r[2]) for r in rows),
        source=f"Calette et al. 2018, PASA 35, e031 (late types, Chabrier IMF), table {Path(str(path)).name}",
        scatter_note="half the distance between the tabulated 1-sigma bounds of log(M_HI/M*)")


def read_brown2017(path, scatter_from: TabulatedRelation | None = None) -> TabulatedRelation:
    """Brown et al. 2017 (MNRAS 466, 1275) stacked medians of all galaxies: ``log_mstar median lo hi`` of
    log10(M_HI/M*) (``../shared/data/hi_scaling/brown2017_all.dat``; lo/hi bound the median, not the population).

    Stacking gives no scatter, so the scatter is borrowed: that of ``scatter_from`` (a relation, e.g. Calette
    et al. 2018 at the same M*), else 0.3 dex at every node (the Maddox-shaped default's low-mass value).
    The choice is written into ``scatter_note``.
    """
    rows = _read_columns(path, 4)
    xs = tuple(r[0] for r in rows)
    if scatter_from is not None:
        sc = tuple(float(v) for v in np.asarray(scatter_from(np.asarray(xs))[1]))
        note = f"stacking gives no scatter: borrowed from {scatter_from.name} at the same M*"
    else:
        sc = tuple(0.3 for _ in xs)
        note = "stacking gives no scatter: 0.3 dex assumed"
    return TabulatedRelation("brown2017-all", xs, tuple(r[1] for r in rows), sc,
                             source=f"Brown et al. 2017, MNRAS 466, 1275 (ALFALFA stacks of SDSS, all galaxies, "
                                    f"medians), table {Path(str(path)).name}", scatter_note=note)


#: names a relation can be given by (files under ``hi_scaling/`` of the shared data directory)
RELATION_FILES = {"calette2018": "calette2018_ltg.dat", "brown2017": "brown2017_all.dat"}


def relation_by_name(spec, data_dir=None):
    """An M* -> M_HI relation from a name or a file.

    ``"maddox2015"`` (the Maddox-shaped default, :data:`MADDOX2015`, numbers not verified), ``"calette2018"``,
    ``"brown2017"`` (the tables in ``<data_dir>/hi_scaling/``; ``data_dir`` default: the shared data directory),
    or the path of a table in either file's format (``calette`` or ``brown`` in its name tells which), or a
    relation object (returned as is).
    """
    if isinstance(spec, (MaddoxRelation, TabulatedRelation)):
        return spec
    key = str(spec).strip()
    low = key.lower()
    if low in ("maddox2015", "maddox", "default"):
        return MADDOX2015
    if data_dir is None:
        from ..sources import shared_data_dir

        data_dir = shared_data_dir()
    if low in RELATION_FILES:
        path = Path(data_dir) / "hi_scaling" / RELATION_FILES[low]
    else:
        path = Path(key)
        if not path.is_file():
            raise InputError(f"M*-M_HI relation {spec!r}: expected maddox2015, {', '.join(RELATION_FILES)} or the path "
                             f"of a table file")
    if not path.is_file():
        raise InputError(f"M*-M_HI relation {spec!r}: table {path} not found (is the shared data directory set? "
                         f"HILENS_SHARED_DATA)")
    name = path.name.lower()
    if "brown" in name:
        cal = Path(data_dir) / "hi_scaling" / RELATION_FILES["calette2018"]
        return read_brown2017(path, read_calette2018(cal) if cal.is_file() else None)
    if "calette" in name or "callette" in name:
        return read_calette2018(path)
    raise InputError(f"M*-M_HI relation file {path}: cannot tell its format (expected 'calette' or 'brown' in the name)")
