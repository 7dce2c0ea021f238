"""How large a source a finite lens model can hold: :func:`footprint_reach_arcsec`.

A deflection map (an HFF pair, a tabulated model) is defined only inside its footprint. The images of a
source-plane circle of radius R about the source grow with R; once an image reaches the map's edge the lensed
flux of that circle can no longer be computed (rays beyond the edge have no deflection).
:func:`footprint_reach_arcsec` gives the largest R whose images stay inside: the coarse lattice of the grid
builder (:mod:`.grid`, step 1), laid over the whole footprint less one cell, is traced once, and R is the
smallest source-plane distance from the source centre to the mapped bounding box of any cell of the
lattice's outer ring. A circle smaller than that puts no ray of the outer ring inside it, which is the
grid builder's own test for "the images reach the edge" (:class:`~hilens_infer.errors.FootprintError`).

The cell boxes come from each cell's mapped corners and centre, so a fold crossing an edge cell can put a
few of its rays slightly outside its box: callers keep a margin (:data:`REACH_MARGIN`).
"""
from __future__ import annotations

import math

import numpy as np

from ..cosmology import Cosmology
from .tracer import Tracer, coarse_footprints, search_lattice
from ..lens.base import model_footprint

#: fraction of the reach a caller should use (the cell boxes are approximate, see the module docstring)
REACH_MARGIN = 0.95


def footprint_reach_arcsec(lens, z_source: float, centre_arcsec, coarse_pixel_arcsec: float = 1.0,
                           cosmology: Cosmology | None = None) -> float:
    """Largest source-plane radius [arcsec] about ``centre_arcsec`` whose images stay inside ``lens.footprint()``.

    ``centre_arcsec``: source-plane (x East, y North) in the lens frame [arcsec]; ``coarse_pixel_arcsec``: the
    cell of the traced lattice (the grid builder's ``GridSettings.coarse_pixel_arcsec``). Returns ``inf`` for a
    model without a footprint (analytic, Lenstool). Raises :class:`FootprintError` if the centre itself is not
    inside the footprint by at least one cell.
    """
    fp = model_footprint(lens)
    if fp is None:
        return math.inf
    xs, ys = (float(v) for v in centre_arcsec)
    cp = float(coarse_pixel_arcsec)
    # the grid builder's own lattice, laid over the whole footprint (one cell inside its edge)
    Imin, Imax, Jmin, Jmax, _ = search_lattice(lens, xs, ys, cp)
    tracer = Tracer(lens, float(z_source), cosmology)
    fx_lo, fx_hi, fy_lo, fy_hi = coarse_footprints(tracer, cp, Imin, Imax, Jmin, Jmax)
    dx = np.maximum(np.maximum(fx_lo - xs, xs - fx_hi), 0.0)
    dy = np.maximum(np.maximum(fy_lo - ys, ys - fy_hi), 0.0)
    d = np.hypot(dx, dy)
    ring = np.concatenate([d[0, :], d[-1, :], d[:, 0], d[:, -1]])
    ring = ring[np.isfinite(ring)]
    return float(ring.min()) if ring.size else math.inf
