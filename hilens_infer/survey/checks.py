"""The project's lens models checked against the catalogue's own magnifications.

The Pagul et al. 2021 magnification files give, at every galaxy, the point magnification of each public HFF
model at the galaxy's redshift. Where the project holds the same model (the Williams v4 GRALE maps, the
CATS Lenstool models), :func:`compare_point_magnifications` recomputes |mu| at every catalogue galaxy that
model covers, at the catalogue's ``z_source``, and compares: an end-to-end test of the readers, the frames
(RA/Dec -> model), the lens efficiency D_LS/D_S(z) and the magnification itself.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cosmology import default_cosmology
from ..errors import InputError
from ..lens.base import model_footprint
from ..simulate import lens_label, load_lens_cached
from ..sources import model_magnification
from .pagul import PagulMagnifications

__all__ = ["MagnificationCheck", "compare_point_magnifications", "MODEL_COLUMNS"]

#: the catalogue column of each built-in model the shared data holds (team/version as the release names it)
MODEL_COLUMNS = {"abell370-williams-v4": "williams/v4", "abell2744-williams-v4": "williams/v4",
                 "abells1063-williams-v4": "williams/v4", "abell370-cats-v4": "cats/v4",
                 "abell2744-cats": "cats/v4", "abells1063-cats-gold": "cats/v4"}


@dataclass
class MagnificationCheck:
    """Ratios mu_project / mu_catalogue at the galaxies both cover (``ids``, ``mu_project``, ``mu_catalogue``,
    ``z``), with ``median``, ``p16``, ``p84`` of the ratio over those with mu_catalogue < ``mu_max``."""

    model: str
    column: str
    ids: np.ndarray
    z: np.ndarray
    mu_project: np.ndarray
    mu_catalogue: np.ndarray
    mu_max: float

    @property
    def ratio(self) -> np.ndarray:
        """mu_project / mu_catalogue at every compared galaxy."""
        return self.mu_project / self.mu_catalogue

    def _sel(self) -> np.ndarray:
        return self.ratio[self.mu_catalogue < self.mu_max]

    @property
    def n(self) -> int:
        """Galaxies in the statistics (mu_catalogue < mu_max)."""
        return int(self._sel().size)

    @property
    def median(self) -> float:
        """Median ratio."""
        return float(np.median(self._sel()))

    @property
    def p16(self) -> float:
        """16th percentile of the ratio."""
        return float(np.percentile(self._sel(), 15.865))

    @property
    def p84(self) -> float:
        """84th percentile of the ratio."""
        return float(np.percentile(self._sel(), 84.135))

    def line(self) -> str:
        """One line for tables: model, column, n, median and 16-84 % of the ratio."""
        return (f"{self.model:<26s} {self.column:<12s} n={self.n:4d} median ratio {self.median:.4f} "
                f"(16-84 %: {self.p16:.4f}-{self.p84:.4f})")


def compare_point_magnifications(mags: PagulMagnifications, lens_spec: str, column: str | None = None,
                                 mu_max: float = 5.0) -> MagnificationCheck:
    """|point magnification| of ``lens_spec`` at every galaxy of ``mags`` whose ``column`` (default: the model's
    :data:`MODEL_COLUMNS` entry) is given and that lies inside the model's footprint, at that galaxy's
    ``z_source``; returned with the catalogue's values as a :class:`MagnificationCheck` (statistics over
    mu_catalogue < ``mu_max``: near critical curves a point magnification is ill-conditioned in both codes)."""
    label = lens_label(lens_spec)
    col = column or MODEL_COLUMNS.get(label)
    if col is None:
        raise InputError(f"no catalogue column known for {label}: pass column= (one of {', '.join(mags.models)})")
    mu_cat = mags.column(col)
    lens = load_lens_cached(lens_spec)
    x, y = (np.asarray(v, float) for v in lens.frame.to_offsets(mags.ra_deg, mags.dec_deg))
    ok = np.isfinite(mu_cat)
    fp = model_footprint(lens)
    if fp is not None:
        m = 2.0  # arcsec: keep the finite-difference stencil inside the map
        ok &= (x > fp[0] + m) & (x < fp[1] - m) & (y > fp[2] + m) & (y < fp[3] - m)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        raise InputError(f"{label}: no galaxy of {mags.path} has a {col} value inside the model")
    mu = model_magnification(lens, x[idx], y[idx], mags.z_source[idx], default_cosmology())
    return MagnificationCheck(label, col, mags.ids[idx], mags.z_source[idx], mu, mu_cat[idx], float(mu_max))
