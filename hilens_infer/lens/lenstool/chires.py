"""chires.dat: Lenstool's own per-system and per-image residuals, and the redshifts it used.

:func:`read_chires` reads the 'chi multiples' table of ``chires.dat`` (:class:`ChiresTable`,
:class:`ChiresSystem`, :class:`ChiresImage`); :func:`redshifts_from_chires` turns it into
per-system redshifts for :func:`~hilens_infer.lens.lenstool.check_images`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ...errors import FileFormatError, read_text_lines
from ..catalogue import ImageCatalogue, system_label
from .model import LenstoolModel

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
            label = system_label(root)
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
