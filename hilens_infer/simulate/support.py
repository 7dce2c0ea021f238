"""The HI-mass range a (source, lens model) pair supports: :func:`mass_support`.

A deflection map covers a finite field (the Williams HFF v4 maps 136-200", CATS exports what they were cut
to). The lensed images of a large HI disk can pass its edge: a Great-Arc disk of log M_HI = 11 with R_c at
+6 sigma has a tail radius of 69" in the source plane, and its images run past a 150" field. Rays beyond the
edge have no deflection, so the flux of such a disk cannot be computed there.

Decision (issue "Every team's lens model"): the ensemble of a pair is drawn over the part of the prior the
model supports, and this range is computed, reported and carried, never hidden:

* the largest mass supported is the largest upper end of the prior's log M_HI support for which the largest
  disk the grids are sized for (:mod:`.grids`: R_c within +6 sigma, the ray tracer's tail fraction) stays
  inside the map: its tail radius <= :data:`~hilens_infer.raytrace.reach.REACH_MARGIN` x
  :func:`~hilens_infer.raytrace.reach.footprint_reach_arcsec` (found by bisection, rounded down to 0.01 dex);
* a uniform prior is narrowed to end there (so the emulator fitted to the ensemble covers exactly the
  supported range, ``Emulator.mhi_range``), normal and M*-based priors are truncated there; the chunk files
  record the requested prior (``prior_requested``), the supported maximum (``log_mhi_supported_max``) and how
  it was found (``mass_support_json``), and a :class:`FootprintWarning` says so when the prior is cut;
* only when less than :data:`MIN_SUPPORTED_DEX` of the prior's range is left is the model refused
  (:class:`~hilens_infer.errors.FootprintError`, naming the supported maximum).

Models without a footprint (analytic, Lenstool traced directly) support every mass.
"""
from __future__ import annotations

import json
import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass

from ..cosmology import Cosmology, default_cosmology
from ..errors import FootprintError, FootprintWarning
from ..raytrace import GridSettings, hi_disk_radius_arcsec
from ..raytrace.reach import REACH_MARGIN, footprint_reach_arcsec
from .grids import ln_rc_bounds, rd_range_kpc
from .priors import MassPrior, NuisancePriors

#: a model supporting less than this much of the prior's log M_HI range [dex] is refused
MIN_SUPPORTED_DEX = 0.1


@dataclass(frozen=True)
class MassSupport:
    """What :func:`mass_support` found for one (source, lens model) pair.

    ``prior``: the prior the ensemble is drawn from (the requested one, cut when needed); ``requested``:
    its requested log M_HI support [log10 Msun]; ``log_mhi_max``: the largest supported mass (None: the whole
    requested range); ``reach_arcsec``: the footprint reach (source-plane radius, arcsec; inf without
    footprint); ``radius_needed_arcsec``: the tail radius of the largest disk the requested range sizes the
    grids for.
    """

    prior: MassPrior
    requested: tuple
    log_mhi_max: float | None
    reach_arcsec: float
    radius_needed_arcsec: float

    @property
    def truncated(self) -> bool:
        """Whether the prior was cut."""
        return self.log_mhi_max is not None

    def describe(self) -> dict:
        """Plain-dict record (the chunk attribute ``mass_support_json``)."""
        return {"requested_log_mhi_range": list(self.requested), "log_mhi_supported_max": self.log_mhi_max,
                "reach_arcsec": None if math.isinf(self.reach_arcsec) else self.reach_arcsec,
                "reach_margin": REACH_MARGIN, "radius_needed_arcsec": self.radius_needed_arcsec,
                "prior_used": self.prior.attr(), "truncated": self.truncated,
                "rule": "largest prior upper end whose largest grid disk (R_c +6 sigma, tail radius) stays within "
                        "REACH_MARGIN x the footprint reach (hilens_infer.simulate.support)"}

    def to_json(self) -> str:
        """:meth:`describe` as sorted-key JSON (the chunk attribute)."""
        return json.dumps(self.describe(), sort_keys=True)


_CACHE: "OrderedDict[tuple, tuple]" = OrderedDict()


def _floor_cdex(v: float) -> int:
    """floor(100 v) [units of 0.01 dex] with the 1e-9 slack the supported maximum is rounded down with."""
    return math.floor(v * 100.0 + 1e-9)


def _radius_arcsec(lo: float, hi: float, nuisance: NuisancePriors, kpc_per_arcsec: float, tail: float) -> float:
    return hi_disk_radius_arcsec(rd_range_kpc(float(lo), float(hi), *ln_rc_bounds(nuisance))[1] / kpc_per_arcsec,
                                 tail)


def mass_support(lens, z_source: float, centre_arcsec, prior: MassPrior, settings: GridSettings | None = None,
                 nuisance: NuisancePriors | None = None, cosmology: Cosmology | None = None,
                 what: str = "source") -> MassSupport:
    """The part of ``prior`` that ``lens`` can simulate for a source at ``centre_arcsec`` (module docstring).

    ``centre_arcsec``: source-plane position (x East, y North, arcsec, lens frame); ``z_source``; ``settings``
    and ``nuisance``: those of the ensemble (they size the grids); ``what``: names the source in messages.
    Cached per (lens, source, prior, settings). Raises :class:`FootprintError` if less than
    :data:`MIN_SUPPORTED_DEX` of the prior's range is supported.
    """
    st = settings or GridSettings()
    nz = nuisance or NuisancePriors()
    cosmo = cosmology or default_cosmology()
    xs, ys = (float(v) for v in centre_arcsec)
    key = (id(lens), float(z_source), round(xs, 6), round(ys, 6), prior, st, nz, cosmo.name)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is lens:
        return hit[1]
    lo, hi = (float(v) for v in prior.support())
    kpa = float(cosmo.kpc_per_arcsec(float(z_source)))
    need = _radius_arcsec(lo, hi, nz, kpa, st.tail_fraction)
    reach = footprint_reach_arcsec(lens, z_source, (xs, ys), st.coarse_pixel_arcsec, cosmo)
    usable = REACH_MARGIN * reach
    if need <= usable:
        res = MassSupport(prior, (lo, hi), None, reach, need)
    else:
        a, b = lo, hi
        if _radius_arcsec(lo, lo, nz, kpa, st.tail_fraction) > usable:
            b = lo
        else:
            for _ in range(40):  # radius grows monotonically with the upper end
                if _floor_cdex(a) == _floor_cdex(b):
                    # a only grows and stays below b, and _floor_cdex is monotone: the 40 steps would end in this
                    # same 0.01-dex bin, so ``top`` is already what they give (each step costs 289 r_d solves)
                    break
                m = 0.5 * (a + b)
                a, b = (m, b) if _radius_arcsec(lo, m, nz, kpa, st.tail_fraction) <= usable else (a, m)
        top = _floor_cdex(a) / 100.0
        name = getattr(lens, "name", "?")
        if top - lo < MIN_SUPPORTED_DEX:
            raise FootprintError(
                f"{what}: the field of lens model {name} holds the images of disks up to a source-plane radius of "
                f"{reach:.1f} arcsec only, which supports log M_HI <= {top:.2f} of the prior's range [{lo:g}, {hi:g}] "
                f"(less than {MIN_SUPPORTED_DEX} dex): use a map with a larger field")
        res = MassSupport(prior.truncated(top), (lo, hi), top, reach, need)
        warnings.warn(FootprintWarning(
            f"{what}: lens model {name} holds disks up to a source-plane radius of {reach:.1f} arcsec (its field); "
            f"the largest disks of log M_HI <= {hi:g} need {need:.1f} arcsec, so the ensemble is drawn over "
            f"log M_HI <= {top:.2f} ({res.prior.attr()}; recorded as log_mhi_supported_max) and its emulator covers "
            f"that range only"), stacklevel=2)
    _CACHE[key] = (lens, res)
    while len(_CACHE) > 64:
        _CACHE.popitem(last=False)
    return res
