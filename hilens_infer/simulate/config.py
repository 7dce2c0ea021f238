"""What fixes an ensemble's numbers (:class:`SimulationConfig`) and how its draws split into chunks.

:class:`ChunkSpec`, :func:`chunk_plan` (``chunk`` draws per file, realisations spread evenly) and
:func:`realisation_indices` (which MCMC rows a run uses).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..lens.tabulated import LensTabulation
from ..raytrace import GridSettings
from ..sources import Source
from .priors import MassPrior, NuisancePriors


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that fixes a (source, lens model) ensemble's numbers.

    ``n`` draws in all (split evenly over MCMC realisations when ``realisations`` is set), ``chunk``
    draws per file, ``prior`` (a :class:`MassPrior` spec), ``seed``, ``realisations`` (number of
    lens-model MCMC realisations, spread evenly over the available samples; None: the given model),
    ``settings`` (ray-tracer accuracy), ``nuisance``,
    ``position`` (``Source.source_offsets`` mode), ``cosmology`` (default Planck 2015), ``tabulation``
    (how slow lens models are traced: by default Lenstool and multi-plane models through a cached deflection
    table, :class:`~hilens_infer.lens.tabulated.LensTabulation`; ``LensTabulation(mode="direct")`` traces them
    ray by ray, the reference).
    """

    n: int = 1000
    prior: str = "uniform:8,11"
    chunk: int = 250
    seed: int = 0
    realisations: int | None = None
    settings: GridSettings = field(default_factory=GridSettings)
    nuisance: NuisancePriors = field(default_factory=NuisancePriors)
    position: str = "auto"
    cosmology: Cosmology | None = None
    tabulation: LensTabulation = field(default_factory=LensTabulation)

    def __post_init__(self):
        for name in ("n", "chunk", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or (v < 1 and name != "seed") or v < 0:
                raise InputError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} integer, "
                                 f"got {v!r}")
        if self.realisations is not None and (not isinstance(self.realisations, (int, np.integer))
                                              or self.realisations < 1):
            raise InputError(f"realisations must be a positive integer or None, got {self.realisations!r}")
        if not isinstance(self.tabulation, LensTabulation):
            raise InputError(f"tabulation must be a LensTabulation, got {self.tabulation!r}")
        if self.position not in ("auto", "images", "stored"):
            raise InputError(f"position must be auto, images or stored, got {self.position!r}")

    @property
    def cosmo(self) -> Cosmology:
        """The cosmology in use (Planck 2015 unless given)."""
        return self.cosmology or default_cosmology()

    def mass_prior(self, source: Source | None = None) -> MassPrior:
        """The resolved :class:`MassPrior` for ``source``."""
        return MassPrior.parse(self.prior, source)


@dataclass(frozen=True)
class ChunkSpec:
    """One chunk: global ``index`` k, the lens ``realisation`` (MCMC row, None = given model), its
    ``slot`` among the chosen realisations, the global index ``start`` of its first draw, and ``size``."""

    index: int
    realisation: int | None
    slot: int
    start: int
    size: int


def realisation_indices(n_available: int, n: int) -> list[int]:
    """``n`` MCMC rows spread evenly over ``n_available``: floor((j + 1/2) n_available / n), j = 0..n-1."""
    if n > n_available:
        raise InputError(f"asked for {n} lens-model realisations but only {n_available} MCMC samples exist")
    return [int((j + 0.5) * n_available / n) for j in range(n)]


def chunk_plan(n: int, chunk: int, realisations: Sequence[int] | None = None) -> list[ChunkSpec]:
    """The chunks of an ensemble: ``n`` draws, ``chunk`` per file; with realisations the draws are split
    evenly over them (the first n mod R get one more) and each chunk holds one realisation."""
    plan = []
    start = 0
    reals = [None] if not realisations else list(realisations)
    R = len(reals)
    for slot, r in enumerate(reals):
        n_r = n // R + (1 if slot < n % R else 0)
        for off in range(0, n_r, chunk):
            size = min(chunk, n_r - off)
            plan.append(ChunkSpec(len(plan), r, slot, start, size))
            start += size
    return plan
