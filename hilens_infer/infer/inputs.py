"""Inputs of a reconstruction and their checks: :class:`SourceInput` (one source's flux, noise, prior and
emulators) and the per-source validation (lens-model weights, prior range against emulator range).
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..emulator import Emulator, check_emulator_redshift
from ..errors import EmulatorWarning, InputError
from ..units import describe_flux, flux_to_jyhz, is_plain
from ..validate import finite, mixture_weights
from .priors import LogUniformPrior, MstarPrior

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceInput:
    """One source's observation and models for :func:`reconstruct_many`.

    ``flux_jyhz``: measured lensed flux S0 [Jy Hz], or the flux limit when ``upper_limit``
    (the observation is then S0 < flux_jyhz); ``sigma_jyhz``: Gaussian noise sigma_S [Jy Hz]. Both may instead
    be given in another flux unit (an astropy Quantity or text such as ``"40 mJy km/s"``, ``"3e-20 W m^-2"``):
    they are converted to Jy Hz on construction by :func:`hilens_infer.units.flux_to_jyhz`, velocity-integrated
    ones at ``z_source`` (else the emulators') in ``velocity_convention`` (``"rest"``, ``"optical"``,
    ``"radio"``; :mod:`hilens_infer.units`); ``flux_input`` then records the values as given;
    ``emulators``: one :class:`~hilens_infer.emulator.Emulator` per lens model, all of this
    source; ``weights``: lens-model weights (default equal; ignored when weights are inferred);
    ``z_source``: checked against the emulators' (taken from them when None).
    """

    emulators: Sequence[Emulator]
    flux_jyhz: float
    sigma_jyhz: float
    prior: object
    upper_limit: bool = False
    weights: Sequence[float] | None = None
    name: str | None = None
    z_source: float | None = None
    velocity_convention: str = "rest"
    flux_input: str | None = None

    def __post_init__(self):
        if is_plain(self.flux_jyhz) and is_plain(self.sigma_jyhz):
            return
        z = self.z_source
        if z is None:
            emus = [self.emulators] if isinstance(self.emulators, Emulator) else list(self.emulators or [])
            zs = [float(e.z_source) for e in emus if isinstance(e, Emulator) and np.isfinite(e.z_source)]
            z = zs[0] if zs else None
        given = f"flux {describe_flux(self.flux_jyhz)}, sigma {describe_flux(self.sigma_jyhz)}"
        conv = self.velocity_convention
        object.__setattr__(self, "flux_jyhz", flux_to_jyhz(self.flux_jyhz, z, convention=conv, what="flux_jyhz"))
        object.__setattr__(self, "sigma_jyhz", flux_to_jyhz(self.sigma_jyhz, z, convention=conv, what="sigma_jyhz"))
        object.__setattr__(self, "flux_input", f"{given} (velocity convention {conv})")


def check_source(src: SourceInput, index: int):
    """Validate one source; returns (name, z_source, weights, lens-model names)."""
    where = f"source {index}" + (f" ({src.name})" if src.name else "")
    emus = list(src.emulators) if not isinstance(src.emulators, Emulator) else [src.emulators]
    if not emus:
        raise InputError(f"{where}: no emulator given")
    for e in emus:
        if not isinstance(e, Emulator):
            raise InputError(f"{where}: emulators must be hilens_infer.emulator.Emulator, got {type(e).__name__}")
    names = {e.source for e in emus}
    if len(names) > 1:
        raise InputError(f"{where}: emulators of different sources mixed in one call: {sorted(names)}")
    zs = np.array([e.z_source for e in emus])
    if np.all(np.isfinite(zs)) and np.ptp(zs) > 1e-6:
        raise InputError(f"{where}: emulators disagree on z_source: {zs.tolist()}")
    z = src.z_source if src.z_source is not None else float(zs[0])
    z = finite(f"{where}: z_source", z)
    if z <= 0:
        raise InputError(f"{where}: z_source must be > 0, got {z}")
    if src.z_source is not None:
        check_emulator_redshift(where, emus, z)
    finite(f"{where}: flux_jyhz (Jy Hz)", src.flux_jyhz)
    sig = finite(f"{where}: sigma_jyhz (Jy Hz)", src.sigma_jyhz)
    if sig <= 0:
        raise InputError(f"{where}: sigma_jyhz must be > 0 Jy Hz, got {sig}")
    if not isinstance(src.prior, (LogUniformPrior, MstarPrior)):
        raise InputError(f"{where}: prior must be LogUniformPrior or MstarPrior (see parse_prior), "
                         f"got {type(src.prior).__name__}")
    w = mixture_weights(src.weights, len(emus))
    name = src.name if src.name is not None else (emus[0].source or f"source{index}")
    if src.name is not None and emus[0].source and src.name != emus[0].source:
        raise InputError(f"{where}: name {src.name!r} differs from the emulators' source {emus[0].source!r}")
    # prior range vs emulator range
    plo, phi = src.prior.support()
    for e in emus:
        elo, ehi = e.mhi_range
        below, above = elo - plo, phi - ehi
        if below > 1e-6 or above > 1e-6:
            parts = []
            if below > 1e-6:
                parts.append(f"{below:.3f} dex below")
            if above > 1e-6:
                parts.append(f"{above:.3f} dex above")
            msg = (f"{where}: the prior {src.prior.describe()} reaches {' and '.join(parts)} the range "
                   f"[{elo:g}, {ehi:g}] over which emulator {e.lens_model!r} was fitted; p(mu | M_HI) is held at "
                   "its edge value there")
            warnings.warn(EmulatorWarning(msg), stacklevel=3)
            log.warning(msg)
    lm = []
    for e in emus:
        nm = e.lens_model or "model"
        while nm in lm:
            nm = nm + "'"
        lm.append(nm)
    return name, z, w, lm
