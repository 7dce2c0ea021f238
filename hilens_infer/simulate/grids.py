"""Per-source simulation ensembles: priors, seeded batched draws, SimulationSet chunks on disk, summaries.

METHOD.md "Per-source simulation ensembles": for one source behind one lens model, draw the HI-disk
nuisance parameters and ray trace every draw,

* PA uniform on [0, 180) deg (a thin axisymmetric disk is symmetric under PA -> PA + 180);
* inclination i with density proportional to sin(i) on [0, 90] deg (cos i uniform on [0, 1]);
* ln R_c ~ Normal(-0.1, 0.3);
* log10 M_HI uniform over a range, Normal, or from the stellar mass (Maddox et al. 2015 via
  :func:`hilens_infer.hi.scaling.maddox_log_mhi`, with the source's intrinsic M* = M*_im / mu_im);
* sources with a fixed orientation draw i and PA from Normal(value, scatter) instead (PA wrapped
  mod 180, i folded back into [0, 90] by reflection at 0 and 90 deg).

Randomness (docs/architecture.md): one JAX key ``PRNGKey(seed)``; chunk k of a (source, lens model)
ensemble draws from ``fold_in(key, k)``, so a chunk's numbers do not depend on which other chunks
ran, in which process, or in which order. With the same seed every (source, lens model) pair sees
the same nuisance draws (common random numbers: differences between lens models are not noise).

Efficiency: the ray-traced grid (:func:`~hilens_infer.raytrace.build_source_plane_grid`) must contain
the largest disk drawn and resolve the smallest (``GridSettings.for_disk``). Each draw is put on the
coarsest pixel level that resolves it (``GridSettings.pixel_levels``: level k has pixel ``pixel_arcsec / 2^k``;
thin, nearly edge-on disks need finer levels), and each level has one grid, sized for the largest disk
the configuration can put there: the prior's mass range with R_c within +-6 sigma and axis ratios down
to :func:`source_q_min`. Which grids exist depends on the configuration only (the prior's mass range,
redshift, orientation prior, settings), never on the draws, so results do not depend on chunking
history or caches. A draw larger than its level's grid allows (R_c beyond 6 sigma, p ~ 2e-9, or an
inclination beyond 4 sigma of a fixed orientation) is traced on an extra grid made for it. The levels
of one source share one traced search lattice. A grid's rays become one flat table sorted by
source-plane distance (:class:`~hilens_infer.raytrace.RayTable`): each draw sums only the rays within
its own tail radius (:func:`~hilens_infer.raytrace.hi_disk_radius_arcsec`, < ``tail_fraction`` of its
mass outside), with exactly the weights of :meth:`~hilens_infer.raytrace.SourcePlaneGrid.magnification`,
one draw at a time in a jitted ``lax.map`` (on CPUs ~3.5x faster than vmapping the (draws, rays) block),
in float32 with float64 block sums (|d mu| / mu ~ 1e-8, half the cost of float64). The image search
box of a grid is centred on the source with half-size radius + max|alpha| (every image of a point at
beta lies |alpha(theta)| from it).

On disk, a SimulationSet (:mod:`hilens_infer.simset`) is one netCDF file per (source, lens model,
chunk), ``<source>__<lens tag>__c<k>.nc``, written atomically (temporary name, then ``os.replace``):
an interrupted run resumes without losing or duplicating draws.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from . import __version__
from .cosmology import Cosmology, default_cosmology
from .errors import FileFormatError, InputError
from .hi.scaling import MADDOX2015, MaddoxRelation
from .hi.disk import Q_MIN
from .raytrace import (HI_DISK, GridSettings, RayTable, _shooter, build_source_plane_grid, hi_disk_params,
                       hi_disk_radius_arcsec, warm_up)
from .simset import DRAW_DIM, open_simsets, validate_simset
from .sources import Source, load_source

__all__ = [
    "LN_RC_MEAN", "LN_RC_SD", "LOG_MHI_LIMITS", "MassPrior", "NuisancePriors", "SimulationConfig", "ChunkSpec",
    "chunk_plan", "realisation_indices", "resolve_realisations", "warm_up", "draw_parameters", "magnify_draws",
    "source_q_min",
    "simulate_chunk", "simulate",
    "simulate_to_dir", "SimulateResult", "lens_label", "lens_tag", "chunk_path", "config_hash", "write_chunk",
    "chunk_is_valid", "find_chunks", "open_ensemble", "load_lens_cached",
    "mu_mhi_bands", "flux_distribution", "correlation_mu_mhi", "summarize_simset", "mean_lensed_image",
    "write_mean_image", "source_plane_products", "mu_versus_pa",
]

#: ln R_c ~ Normal(LN_RC_MEAN, LN_RC_SD) (METHOD.md "Per-source simulation ensembles")
LN_RC_MEAN = -0.1
LN_RC_SD = 0.3
#: log10 M_HI [Msun] range every draw is kept in (Normal and M*-based priors are truncated to it)
LOG_MHI_LIMITS = (6.0, 12.0)
#: sigma range of ln R_c a level's grid is sized for (draws beyond get their own grid)
_RC_NSIGMA = 6.0
#: sigma range of a fixed orientation's inclination scatter the level grids are sized for
_INC_NSIGMA = 4.0
#: grids kept per process (LRU), keyed by lens, redshift, centre, radius and settings (a task uses 3-6)
_GRID_CACHE_SIZE = 8


# ============================================================================================
# priors
# ============================================================================================
@dataclass(frozen=True)
class NuisancePriors:
    """Priors of the HI-disk nuisance parameters (METHOD.md): ln R_c ~ Normal(mean, sd); i, PA: module docstring."""

    ln_rc_mean: float = LN_RC_MEAN
    ln_rc_sd: float = LN_RC_SD

    def __post_init__(self):
        if not (math.isfinite(self.ln_rc_mean) and math.isfinite(self.ln_rc_sd) and self.ln_rc_sd > 0):
            raise InputError(f"ln R_c prior needs a finite mean and sd > 0, got ({self.ln_rc_mean}, {self.ln_rc_sd})")

    def describe(self, source: Source | None = None) -> dict:
        """Plain-dict description (for metadata), with the source's fixed orientation if any."""
        d = {"r_c": f"ln R_c ~ Normal({self.ln_rc_mean:g}, {self.ln_rc_sd:g})"}
        if source is not None and source.inc_deg is not None:
            d["inc_deg"] = (f"Normal({source.inc_deg:g}, {source.inc_sigma_deg:g}) deg folded into [0, 90] "
                            f"(fixed orientation of source {source.name})")
        else:
            d["inc_deg"] = "density sin(i) on [0, 90] deg (cos i ~ Uniform(0, 1))"
        if source is not None and source.pa_deg is not None:
            d["pa_deg"] = (f"Normal({source.pa_deg:g}, {source.pa_sigma_deg:g}) deg East of North, wrapped mod 180 "
                           f"(fixed orientation of source {source.name})")
        else:
            d["pa_deg"] = "Uniform[0, 180) deg East of North"
        return d


@dataclass(frozen=True)
class MassPrior:
    """Prior of log10 M_HI [Msun].

    ``kind``: ``"uniform"`` (``a``, ``b`` = lo, hi), ``"normal"`` (``a``, ``b`` = mean, sd) or ``"mstar"``
    (``a``, ``b`` = mean and sd of the intrinsic log10 M* [Msun]; each draw takes log M* ~ Normal(a, b),
    then log M_HI ~ Normal(mu(M*), sigma(M*)) of ``relation``, Maddox et al. 2015: the M*_im and mu_im
    uncertainties (first order, :meth:`Source.intrinsic_log_mstar`) and the relation's scatter both
    enter, through the relation's shape). Normal and mstar draws are truncated to :data:`LOG_MHI_LIMITS`.
    """

    kind: str
    a: float
    b: float
    relation: MaddoxRelation = MADDOX2015

    def __post_init__(self):
        if self.kind not in ("uniform", "normal", "mstar"):
            raise InputError(f"mass prior kind must be uniform, normal or mstar, got {self.kind!r}")
        a, b = float(self.a), float(self.b)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"mass prior {self.kind}: numbers must be finite, got ({self.a}, {self.b})")
        lo, hi = LOG_MHI_LIMITS
        if self.kind == "uniform":
            if not hi >= b > a >= lo:
                raise InputError(f"uniform log M_HI prior range [{a:g}, {b:g}] is empty or outside "
                                 f"[{lo:g}, {hi:g}] (expected lo < hi, log10 Msun)")
        elif b <= 0:
            raise InputError(f"{self.kind} prior: the sd must be > 0 dex, got {b:g}")
        elif self.kind == "normal" and not lo < a < hi:
            raise InputError(f"normal log M_HI prior mean {a:g} must lie in ({lo:g}, {hi:g})")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)

    @classmethod
    def parse(cls, spec: str, source: Source | None = None, relation: MaddoxRelation | None = None) -> "MassPrior":
        """``"uniform:8,11"``, ``"normal:9.84,0.27"``, ``"mstar"`` (from ``source``) or ``"mstar:MEAN,SD"``.

        mstar without numbers uses :meth:`Source.intrinsic_log_mstar` (M* = M*_im / mu_im, METHOD.md).
        """
        rel = relation or MADDOX2015
        if isinstance(spec, MassPrior):
            return spec
        s = str(spec).strip().lower()
        kind, _, rest = s.partition(":")
        kind = kind.strip()
        try:
            vals = [float(v) for v in rest.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"--prior {spec!r}: expected uniform:LO,HI, normal:MEAN,SD or mstar") from None
        if kind == "mstar" and not vals:
            if source is None:
                raise InputError("--prior mstar needs a source with a stellar mass")
            m, sd = source.intrinsic_log_mstar()
            return cls("mstar", m, max(sd, 1e-6), rel)
        if kind not in ("uniform", "normal", "mstar") or len(vals) != 2:
            raise InputError(f"--prior {spec!r}: expected uniform:LO,HI, normal:MEAN,SD, mstar or mstar:MEAN,SD "
                             f"(log10 Msun)")
        return cls(kind, vals[0], vals[1], rel)

    def attr(self) -> str:
        """The SimulationSet ``prior`` attribute, e.g. ``"uniform:8,11"`` (see :func:`simset.parse_prior_attr`)."""
        return f"{self.kind}:{self.a:.10g},{self.b:.10g}"

    def log_mhi_moments(self) -> tuple[float, float]:
        """Mean and sd of log10 M_HI [dex] under this prior (mstar: first-order, sd^2 = s^2 + (slope b)^2)."""
        if self.kind == "uniform":
            return 0.5 * (self.a + self.b), (self.b - self.a) / math.sqrt(12.0)
        if self.kind == "normal":
            return self.a, self.b
        m, s = (float(v) for v in self.relation(self.a))
        slope = float(self.relation(self.a + 1e-4)[0] - self.relation(self.a - 1e-4)[0]) / 2e-4
        return m, math.hypot(s, slope * self.b)

    def support(self) -> tuple[float, float]:
        """The log10 M_HI range [Msun] the draws come from: [lo, hi) for uniform, mean +- 5 sd (clipped to
        :data:`LOG_MHI_LIMITS`) otherwise; it fixes which grids a configuration uses."""
        if self.kind == "uniform":
            return self.a, self.b
        m, sd = self.log_mhi_moments()
        lo, hi = LOG_MHI_LIMITS
        return max(lo, m - 5 * sd), min(hi, m + 5 * sd)

    def sample(self, key, n: int) -> dict:
        """``n`` draws: ``{"log_mhi": ...}`` (plus ``"log_mstar"`` for mstar), NumPy float64."""
        lo, hi = LOG_MHI_LIMITS
        if self.kind == "uniform":
            return {"log_mhi": np.asarray(jax.random.uniform(key, (n,), minval=self.a, maxval=self.b), float)}
        if self.kind == "normal":
            z = jax.random.truncated_normal(key, (lo - self.a) / self.b, (hi - self.a) / self.b, (n,))
            return {"log_mhi": self.a + self.b * np.asarray(z, float)}
        k1, k2 = jax.random.split(key)
        log_ms = self.a + self.b * np.asarray(jax.random.normal(k1, (n,)), float)
        mean, sc = (np.asarray(v, float) for v in self.relation(log_ms))
        z = np.asarray(jax.random.truncated_normal(k2, (lo - mean) / sc, (hi - mean) / sc, (n,)), float)
        return {"log_mhi": mean + sc * z, "log_mstar": log_ms}

    def describe(self) -> dict:
        """Plain-dict description for metadata (the M*-M_HI relation is always included)."""
        d = {"kind": self.kind, "spec": self.attr(), "log_mhi_limits": list(LOG_MHI_LIMITS)}
        if self.kind == "uniform":
            d["text"] = f"log10 M_HI ~ Uniform[{self.a:g}, {self.b:g})"
        elif self.kind == "normal":
            d["text"] = f"log10 M_HI ~ Normal({self.a:g}, {self.b:g}) truncated to {list(LOG_MHI_LIMITS)}"
        else:
            m, s = self.log_mhi_moments()
            d["text"] = (f"log10 M* ~ Normal({self.a:.4g}, {self.b:.4g}) (intrinsic), log10 M_HI | M* ~ "
                         f"Normal(Maddox2015 mean, scatter); first-order log M_HI ~ {m:.3f} +- {s:.3f}")
            d["log_mhi_mean"], d["log_mhi_sd"] = m, s
        d["mhi_relation"] = self.relation.describe()
        return d


# ============================================================================================
# configuration and chunk plan
# ============================================================================================
@dataclass(frozen=True)
class SimulationConfig:
    """Everything that fixes a (source, lens model) ensemble's numbers.

    ``n`` draws in all (split evenly over MCMC realisations when ``realisations`` is set), ``chunk``
    draws per file, ``prior`` (a :class:`MassPrior` spec), ``seed``, ``realisations`` (number of
    lens-model MCMC realisations, spread evenly over the available samples; None: the given model),
    ``settings`` (ray-tracer accuracy), ``nuisance``,
    ``position`` (``Source.source_offsets`` mode), ``cosmology`` (default Planck 2015).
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

    def __post_init__(self):
        for name in ("n", "chunk", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or (v < 1 and name != "seed") or v < 0:
                raise InputError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} integer, "
                                 f"got {v!r}")
        if self.realisations is not None and (not isinstance(self.realisations, (int, np.integer))
                                              or self.realisations < 1):
            raise InputError(f"realisations must be a positive integer or None, got {self.realisations!r}")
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


# ============================================================================================
# lens models: labels, tags, per-process cache
# ============================================================================================
def lens_label(spec: str) -> str:
    """Readable name of a lens spec: a file's last three path parts (``abell370/cats_v4/best.par``), else the spec."""
    s = str(spec).strip()
    head = s.split("#", 1)[0]
    parts = [p.strip() for p in head.split(",")]
    if head.endswith(".par") or (len(parts) == 2 and all(p.lower().endswith((".fits", ".fit", ".fits.gz"))
                                                        for p in parts)):
        return "/".join(Path(parts[0]).resolve().parts[-3:])
    return s


def lens_tag(spec: str) -> str:
    """A file-name-safe tag for a lens spec: slug of :func:`lens_label` plus 6 hex digits of its hash."""
    label = lens_label(spec)
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", label.replace("/", "-")).strip("-")[:48] or "lens"
    return f"{slug}-{hashlib.sha1(str(spec).strip().encode()).hexdigest()[:6]}"


_LENS_CACHE: "OrderedDict[tuple, object]" = OrderedDict()


def load_lens_cached(spec: str, z_lens: float | None = None, realisation: int | None = None):
    """``load_lens(spec)`` (realisation ``spec#k`` when given), cached per process (a campaign's workers reuse it)."""
    from .lens.registry import load_lens

    key = (str(spec), z_lens, realisation)
    m = _LENS_CACHE.get(key)
    if m is None:
        if realisation is not None:
            base = load_lens_cached(spec, z_lens, None)
            if not hasattr(base, "realisation"):
                raise InputError(f"lens model {spec!r} has no MCMC realisations (only Lenstool .par models do)")
            m = base.realisation(int(realisation))
        else:
            m = load_lens(str(spec), z_lens)
        _LENS_CACHE[key] = m
        while len(_LENS_CACHE) > 16:
            _LENS_CACHE.popitem(last=False)
    else:
        _LENS_CACHE.move_to_end(key)
    return m


def resolve_realisations(spec, z_lens, config: SimulationConfig) -> list[int] | None:
    """The MCMC rows (0-based, bayes.dat) a configuration uses for ``spec`` (None without realisations)."""
    if not config.realisations:
        return None
    base = load_lens_cached(spec, z_lens)
    n_av = int(getattr(base, "n_realisations", 0) or 0)
    if n_av == 0:
        raise InputError(f"--realisations {config.realisations}: lens model {spec!r} has no MCMC samples "
                         f"(needs a Lenstool .par with bayes.dat beside it)")
    return realisation_indices(n_av, int(config.realisations))


# ============================================================================================
# draws
# ============================================================================================
def _fold_deg(i_deg):
    """Reflect angles into [0, 90] deg at 0 and 90 (triangle wave of period 180)."""
    t = np.mod(i_deg, 180.0)
    return np.where(t > 90.0, 180.0 - t, t)


def draw_parameters(key, n: int, prior: MassPrior, source: Source | None = None,
                    nuisance: NuisancePriors | None = None) -> dict:
    """``n`` draws of (log_mhi, r_c, inc_deg, pa_deg) [+ log_mstar] from ``key`` (JAX PRNG key), NumPy float64.

    Priors: module docstring (METHOD.md). One subkey per quantity (``split(key, 4)``), so the
    orientation draws do not change when only the mass prior changes.
    """
    nz = nuisance or NuisancePriors()
    k_m, k_rc, k_inc, k_pa = jax.random.split(key, 4)
    out = prior.sample(k_m, n)
    out["r_c"] = np.exp(nz.ln_rc_mean + nz.ln_rc_sd * np.asarray(jax.random.normal(k_rc, (n,)), float))
    if source is not None and source.inc_deg is not None:
        inc = source.inc_deg + source.inc_sigma_deg * np.asarray(jax.random.normal(k_inc, (n,)), float)
        out["inc_deg"] = _fold_deg(inc)
    else:  # density sin(i): cos i ~ U(0, 1) (isotropic orientations)
        out["inc_deg"] = np.degrees(np.arccos(np.asarray(jax.random.uniform(k_inc, (n,)), float)))
    if source is not None and source.pa_deg is not None:
        pa = source.pa_deg + source.pa_sigma_deg * np.asarray(jax.random.normal(k_pa, (n,)), float)
        out["pa_deg"] = np.mod(pa, 180.0)
    else:
        out["pa_deg"] = np.asarray(jax.random.uniform(k_pa, (n,), minval=0.0, maxval=180.0), float)
    return out


# ============================================================================================
# grids and magnifications
# ============================================================================================
_GRID_CACHE: "OrderedDict[tuple, object]" = OrderedDict()


@functools.lru_cache(maxsize=None)
def _solve_rd_jit():
    from .hi.disk import solve_rd_kpc

    return jax.jit(solve_rd_kpc)


@functools.lru_cache(maxsize=4096)
def _rd_range_kpc(lo: float, hi: float, nuisance: NuisancePriors) -> tuple[float, float]:
    """Min and max r_d [kpc] over log M_HI in [lo, hi] and ln R_c within +-6 sigma (dense 17 x 17 sample)."""
    m = np.linspace(lo, hi, 17)
    lr = nuisance.ln_rc_mean + nuisance.ln_rc_sd * np.linspace(-_RC_NSIGMA, _RC_NSIGMA, 17)
    M, L = np.meshgrid(m, lr)
    rd = np.asarray(_solve_rd_jit()(jnp.asarray(M.ravel()), jnp.asarray(np.exp(L.ravel()))))
    rd = rd[np.isfinite(rd)]
    if rd.size == 0:
        raise InputError(f"no Obreschkow disk solution for log M_HI in [{lo}, {hi}]")
    return float(rd.min()), float(rd.max())


_ALPHA_CACHE: "OrderedDict[tuple, float]" = OrderedDict()


def _alpha_max(lens, z, centre, reach, cosmo) -> float:
    """Largest |theta - beta| [arcsec] on a 4" lattice within ``reach`` of ``centre`` (cached per lens, z, box)."""
    key = (id(lens), float(z), round(float(centre[0]), 3), round(float(centre[1]), 3), round(float(reach), 3))
    hit = _ALPHA_CACHE.get(key)
    if hit is not None and hit[0] is lens:
        return hit[1]
    g = np.arange(-reach, reach + 1e-9, 4.0)
    X, Y = np.meshgrid(centre[0] + g, centre[1] + g)
    x, y = X.ravel(), Y.ravel()
    bx, by = _shooter(lens, float(z), cosmo)(x, y, finite=False)
    a = np.hypot(x - bx, y - by)
    a = float(np.max(a[np.isfinite(a)])) if np.any(np.isfinite(a)) else 0.0
    _ALPHA_CACHE[key] = (lens, a)
    while len(_ALPHA_CACHE) > 64:
        _ALPHA_CACHE.popitem(last=False)
    return a


def _search_settings(st: GridSettings, centre, radius: float, lens=None, z=None, cosmo=None) -> GridSettings:
    """Settings whose search box surely holds every image of a disk of ``radius`` at ``centre`` (arcsec).

    Every image theta of a source point beta satisfies |theta - beta| = |alpha(theta)|, so the images of
    the disk lie within radius + max|alpha| of its centre: the box is centred on the source with that
    half-size (max|alpha| sampled around it, +10 % + 10", rounded up to 50"), and its centre is rounded to
    the coarse cell, so that the grids of one source share one traced search lattice; without a lens,
    the configured box is enlarged to reach |centre| + 2 radius + 20".
    """
    if lens is not None:
        fp = lens.footprint() if hasattr(lens, "footprint") else None
        reach = radius + 150.0
        if fp is not None:  # stay inside a map's footprint when sampling the deflection
            reach = min(reach, max(10.0, min(abs(centre[0] - fp[0]), abs(fp[1] - centre[0]),
                                             abs(centre[1] - fp[2]), abs(fp[3] - centre[1])) - 1.0))
        a = _alpha_max(lens, z, (round(float(centre[0]), 3), round(float(centre[1]), 3)), 50.0 * math.ceil(reach / 50.0),
                       cosmo)
        half = float(math.ceil((radius + 1.1 * a + 10.0 + st.coarse_pixel_arcsec) / 50.0) * 50.0)
        c = st.coarse_pixel_arcsec
        return dataclasses.replace(st, search_centre_arcsec=(round(float(centre[0]) / c) * c,
                                                             round(float(centre[1]) / c) * c),
                                   search_half_size_arcsec=half)
    need = max(abs(centre[0] - st.search_centre_arcsec[0]), abs(centre[1] - st.search_centre_arcsec[1])) \
        + 2.0 * radius + 20.0
    if need > st.search_half_size_arcsec:
        st = dataclasses.replace(st, search_half_size_arcsec=float(math.ceil(need / 10.0) * 10.0))
    return st


@dataclass(frozen=True)
class _GridSummary:
    """What is kept of a built grid besides its ray table (the grid's own arrays are dropped to save memory)."""

    pixel_arcsec: float
    radius_arcsec: float
    n_pixels: int
    n_rays: int
    settings: GridSettings


def _grid(lens, z, centre, radius, st, cosmo, cache_key, timings):
    """(grid summary, ray table) of the images of the circle (centre, ``radius``) [arcsec] traced with the
    settings ``st`` (pixel already chosen; search box sized here), cached when ``cache_key`` is given."""
    ts, cs = time.perf_counter(), time.process_time()
    st = _search_settings(st, centre, radius, lens, z, cosmo)
    if timings is not None:  # sizing the search box (deflection sampled once per lens, z, box) counts as grid time
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - ts
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - cs
    key = None
    if cache_key is not None:
        key = (cache_key, float(z), round(float(centre[0]), 9), round(float(centre[1]), 9), round(radius, 9), st,
               cosmo.name)
        hit = _GRID_CACHE.get(key)
        if hit is not None:
            _GRID_CACHE.move_to_end(key)
            return hit
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        g = build_source_plane_grid(lens, z, centre, radius, st, cosmo)
    except InputError as exc:
        if "edge of the search box" not in str(exc):
            raise
        st = dataclasses.replace(st, search_half_size_arcsec=2 * st.search_half_size_arcsec)
        g = build_source_plane_grid(lens, z, centre, radius, st, cosmo)
    hit = (_GridSummary(g.pixel_arcsec, g.radius_arcsec, g.n_pixels, g.n_rays, g.settings), RayTable.from_grid(g))
    if timings is not None:
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - t0
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - c0
        timings["n_grids"] = timings.get("n_grids", 0) + 1
    if key is not None:
        _GRID_CACHE[key] = hit
        while len(_GRID_CACHE) > _GRID_CACHE_SIZE:
            _GRID_CACHE.popitem(last=False)
    return hit


def _level_rd_max(k: int, rd_hi: float, q_lo: float, st: GridSettings) -> float:
    """Largest r_d [arcsec] a disk at pixel level ``k`` can have when r_d <= rd_hi and q >= q_lo.

    A disk is at level k above the coarsest when the next coarser pixel p_(k-1) = 2 p_k fails a rule of
    :meth:`GridSettings.pixel_levels`: r_d < min_pixels_per_rd p_(k-1) or q r_d < min_pixels_per_thickness
    p_(k-1); the bound is largest at q_lo. The coarsest level takes every disk up to rd_hi.
    """
    if k == st.coarsest_level:
        return rd_hi
    p_prev = st.pixel_arcsec / 2.0 ** (k - 1)
    t = max(st.min_pixels_per_rd * p_prev, st.min_pixels_per_thickness * p_prev / max(q_lo, Q_MIN))
    return min(rd_hi, t)


def magnify_draws(lens, z: float, centre, draws: dict, settings: GridSettings | None = None,
                  cosmology: Cosmology | None = None, nuisance: NuisancePriors | None = None,
                  cache_key=None, timings: dict | None = None, log_mhi_range=None,
                  q_min: float | None = None) -> dict:
    """mu_HI and r_d for many draws of one source (centre: source-plane x, y arcsec in the lens frame).

    ``draws``: arrays ``log_mhi``, ``r_c``, ``inc_deg``, ``pa_deg``. Each draw is traced at the coarsest
    pixel level that resolves it (``GridSettings.pixel_levels``, the rules of ``for_disk``), on one
    grid per level. A level's grid is sized for the largest disk the prior can put on it: the r_d range
    of ``log_mhi_range`` (the prior's support; default the draws' range) with R_c within +-6 sigma, and
    axis ratios down to ``q_min`` (default hi.disk.Q_MIN, i.e. any inclination); so which grids exist
    depends on the configuration, never on the draws, and results do not depend on chunking history or
    caches. Each draw sums only the rays within its own tail radius
    (:class:`~hilens_infer.raytrace.RayTable`); draws larger than their level's grid allows (R_c beyond
    6 sigma, or q < ``q_min``) are traced on an extra grid made for them. Returns ``{"mu", "r_d_kpc",
    "grids"}`` (``grids``: one dict per grid used: level, pixel, radius, rays, draws). Raises if any
    magnification is not finite and > 0.
    """
    st = settings or GridSettings()
    cosmo = cosmology or default_cosmology()
    nz = nuisance or NuisancePriors()
    p = hi_disk_params(draws["log_mhi"], draws["r_c"], draws["inc_deg"], draws["pa_deg"], centre[0], centre[1],
                       z, cosmo)
    p = {k: np.asarray(v, dtype=float) for k, v in p.items()}
    rd = p["r_d_arcsec"]
    if not np.all(np.isfinite(rd)):
        bad = int(np.argmax(~np.isfinite(rd)))
        raise InputError(f"no HI disk solution for draw {bad} (log M_HI = {draws['log_mhi'][bad]:.3f}, "
                         f"R_c = {draws['r_c'][bad]:.3g})")
    kpa = float(cosmo.kpc_per_arcsec(z))
    n = rd.size
    lm = np.asarray(draws["log_mhi"], float)
    lo, hi = log_mhi_range or (float(lm.min()), float(lm.max()))
    rd_hi = _rd_range_kpc(float(lo), float(hi), nz)[1] / kpa
    q_lo = Q_MIN if q_min is None else max(float(q_min), Q_MIN)
    level = st.pixel_levels(rd, np.abs(np.cos(p["inc_rad"])))
    mu = np.full(n, np.nan)
    info = []
    t0, c0 = time.perf_counter(), time.process_time()
    g_before = (timings or {}).get("grid_s", 0.0)
    gc_before = (timings or {}).get("grid_cpu_s", 0.0)
    for k in np.unique(level):
        sel = np.nonzero(level == k)[0]
        st_k = st.at_level(int(k))
        rd_max = _level_rd_max(int(k), rd_hi, q_lo, st) * (1 + 1e-9)
        jobs = [(sel[rd[sel] <= rd_max], rd_max, "level")]
        over = sel[rd[sel] > rd_max]
        if over.size:  # beyond what the prior puts on this level: a grid made for exactly these draws
            jobs.append((over, float(rd[over].max()), "overflow"))
        for ss, r_max, what in jobs:
            if ss.size == 0:
                continue
            radius = hi_disk_radius_arcsec(r_max, st.tail_fraction)
            g, table = _grid(lens, z, centre, radius, st_k, cosmo, cache_key if what == "level" else None, timings)
            mu[ss] = table.magnifications({key: v[ss] for key, v in p.items()})
            info.append({"level": int(k), "kind": what, "rd_max_arcsec": float(r_max), "pixel_arcsec": g.pixel_arcsec,
                         "radius_arcsec": g.radius_arcsec, "n_pixels": g.n_pixels, "n_rays": g.n_rays,
                         "n_draws": int(ss.size), "mean_rays_per_draw": float(np.mean(table.rays_within_tail(rd[ss]))),
                         "search_half_size_arcsec": g.settings.search_half_size_arcsec})
    if timings is not None:
        total = time.perf_counter() - t0
        timings["mu_s"] = timings.get("mu_s", 0.0) + total - (timings.get("grid_s", 0.0) - g_before)
        timings["mu_cpu_s"] = timings.get("mu_cpu_s", 0.0) + time.process_time() - c0 - (
            timings.get("grid_cpu_s", 0.0) - gc_before)
        timings["n_draws"] = timings.get("n_draws", 0) + n
    if not (np.all(np.isfinite(mu)) and np.all(mu > 0)):
        bad = int(np.argmax(~(np.isfinite(mu) & (mu > 0))))
        raise InputError(f"ray tracing gave mu = {mu[bad]!r} for draw {bad}: the disk left the traced region or "
                         f"the lens model is not finite there")
    return {"mu": mu, "r_d_kpc": rd * kpa, "grids": info}


def source_q_min(source: Source | None) -> float:
    """Smallest axis ratio cos i the inclination prior of ``source`` produces within 4 sigma (hi.disk.Q_MIN
    for free orientations or when the range reaches edge-on); sizes the pixel-level grids."""
    if source is None or source.inc_deg is None:
        return Q_MIN
    top = float(source.inc_deg) + _INC_NSIGMA * float(source.inc_sigma_deg)
    return Q_MIN if top >= 90.0 else max(Q_MIN, math.cos(math.radians(top)))


# ============================================================================================
# one chunk, in memory
# ============================================================================================
def _json(v) -> str:
    return json.dumps(v, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def config_hash(source: Source, lens_spec: str, z_lens, config: SimulationConfig, realisations) -> str:
    """SHA-256 (16 hex digits) of everything that fixes the numbers of an ensemble's chunks."""
    d = {"source": source.to_dict(), "lens": str(lens_spec).strip(), "z_lens": z_lens,
         "prior": config.mass_prior(source).attr(), "n": int(config.n), "chunk": int(config.chunk),
         "seed": int(config.seed), "realisations": list(realisations) if realisations else None,
         "settings": config.settings.describe(),
         "nuisance": dataclasses.asdict(config.nuisance), "position": config.position,
         "cosmology": config.cosmo.describe()}
    return hashlib.sha256(_json(d).encode()).hexdigest()[:16]


def simulate_chunk(source: Source, lens, config: SimulationConfig, spec: ChunkSpec, *, lens_spec: str | None = None,
                   n_chunks: int | None = None, chash: str = "", cache_key=None,
                   timings: dict | None = None) -> xr.Dataset:
    """The SimulationSet of one chunk (``spec`` from :func:`chunk_plan`) for ``source`` behind ``lens``.

    ``lens`` is the LensModel of this chunk's realisation. Draws come from
    ``fold_in(PRNGKey(config.seed), spec.index)``; the Dataset has one row per draw (coordinate
    ``draw`` = global draw index) and the attributes listed in :mod:`hilens_infer.simset` plus the
    provenance (source record, lens spec, priors, M*-M_HI relation, grids, seed, chunk).
    """
    cosmo = config.cosmo
    prior = config.mass_prior(source)
    key = jax.random.fold_in(jax.random.PRNGKey(int(config.seed)), int(spec.index))
    draws = draw_parameters(key, spec.size, prior, source, config.nuisance)
    centre = source.source_offsets(lens, cosmo, config.position)
    res = magnify_draws(lens, source.z, centre, draws, config.settings, cosmo, config.nuisance,
                        cache_key=cache_key, timings=timings, log_mhi_range=prior.support(),
                        q_min=source_q_min(source))
    flux = cosmo.hi_flux_jyhz(draws["log_mhi"], res["mu"], source.z)
    idx = np.arange(spec.start, spec.start + spec.size)
    data = {
        "log_mhi": (DRAW_DIM, draws["log_mhi"], {"units": "log10 Msun", "long_name": "intrinsic HI mass"}),
        "r_c": (DRAW_DIM, draws["r_c"], {"units": "1", "long_name": "central H2/HI ratio R_c"}),
        "inc_deg": (DRAW_DIM, draws["inc_deg"], {"units": "deg", "long_name": "inclination (0 = face on)"}),
        "pa_deg": (DRAW_DIM, draws["pa_deg"], {"units": "deg", "long_name": "position angle East of North"}),
        "r_d_kpc": (DRAW_DIM, res["r_d_kpc"], {"units": "kpc", "long_name": "HI scale length"}),
        "mu": (DRAW_DIM, res["mu"], {"units": "1", "long_name": "HI magnification mu_HI"}),
        "flux_jyhz": (DRAW_DIM, np.asarray(flux, float), {"units": "Jy Hz", "long_name": "lensed HI flux S_HI"}),
    }
    if spec.realisation is not None:
        data["realisation"] = (DRAW_DIM, np.full(spec.size, int(spec.realisation), dtype=np.int64),
                               {"long_name": "lens-model MCMC realisation (0-based row of bayes.dat)"})
    if "log_mstar" in draws:
        data["log_mstar"] = (DRAW_DIM, draws["log_mstar"], {"units": "log10 Msun",
                                                            "long_name": "intrinsic stellar mass drawn"})
    ra, dec = lens.frame.to_radec(centre[0], centre[1])
    spec_str = str(lens_spec) if lens_spec is not None else str(getattr(lens, "name", "lens"))
    attrs = {
        "source": source.name, "z_source": float(source.z), "lens_model": lens_label(spec_str),
        "prior": prior.attr(), "seed": int(config.seed), "hilens_version": __version__,
        "lens_spec": spec_str, "lens_name": str(getattr(lens, "name", "")), "z_lens": float(lens.z_lens),
        "realisation": -1 if spec.realisation is None else int(spec.realisation), "realisation_slot": int(spec.slot),
        "chunk": int(spec.index), "n_chunks": int(n_chunks or 0), "chunk_size": int(config.chunk),
        "draw_start": int(spec.start), "n_draws_total": int(config.n), "config_hash": chash,
        "key_derivation": "jax.random.fold_in(jax.random.PRNGKey(seed), chunk), then split(4): mass, R_c, i, PA",
        "source_json": source.to_json(), "source_x_arcsec": float(centre[0]), "source_y_arcsec": float(centre[1]),
        "source_ra_deg": float(ra), "source_dec_deg": float(dec), "position_mode": config.position,
        "prior_json": _json(prior.describe()), "nuisance_json": _json(config.nuisance.describe(source)),
        "mhi_relation": _json(prior.relation.describe()),
        "grid_settings": _json(config.settings.describe()),
        "grids_json": _json(res["grids"]), "cosmology": _json(cosmo.describe()),
        "flux_relation": "S_HI [Jy Hz] = mu M_HI / (49.7 D_L^2) (METHOD.md)",
    }
    return xr.Dataset(data, coords={DRAW_DIM: idx}, attrs=attrs)


def simulate(source, lens_spec, config: SimulationConfig | None = None, z_lens: float | None = None,
             lens=None) -> xr.Dataset:
    """A whole ensemble in memory (all chunks concatenated): ``source`` (Source or SOURCE spec) behind ``lens_spec``.

    ``lens`` may be given directly (a LensModel; then realisations are not available). Same numbers
    as :func:`simulate_to_dir` writes.
    """
    cfg = config or SimulationConfig()
    src = load_source(source)
    if lens is not None:
        if cfg.realisations:
            raise InputError("realisations need a lens spec (a Lenstool .par path), not a LensModel object")
        reals = None
        spec_str = str(lens_spec or getattr(lens, "name", "lens"))
    else:
        reals = resolve_realisations(lens_spec, z_lens, cfg)
        spec_str = str(lens_spec)
    plan = chunk_plan(cfg.n, cfg.chunk, reals)
    chash = config_hash(src, spec_str, z_lens, cfg, reals)
    parts = []
    for spec in plan:
        lm = lens if lens is not None else load_lens_cached(lens_spec, z_lens, spec.realisation)
        ck = (id(lm),) if lens is not None else (spec_str, z_lens, spec.realisation)
        parts.append(simulate_chunk(src, lm, cfg, spec, lens_spec=spec_str, n_chunks=len(plan), chash=chash,
                                    cache_key=ck))
    return _concat(parts)


def _concat(parts: list) -> xr.Dataset:
    if len(parts) == 1:
        return parts[0]
    out = xr.concat(parts, dim=DRAW_DIM, combine_attrs="override", data_vars="all")
    out.attrs = dict(parts[0].attrs)
    out.attrs.pop("chunk", None)
    out.attrs["n_chunks"] = len(parts)
    return out


# ============================================================================================
# chunks on disk
# ============================================================================================
def chunk_path(out_dir, source_name: str, lens_spec: str, k: int) -> Path:
    """``out_dir/<source>__<lens tag>__c<k:04d>.nc``."""
    return Path(out_dir) / f"{source_name}__{lens_tag(lens_spec)}__c{int(k):04d}.nc"


def write_chunk(ds: xr.Dataset, path) -> Path:
    """Write ``ds`` to ``path`` atomically: a temporary name in the same folder, then ``os.replace``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        ds.to_netcdf(tmp, engine="netcdf4")
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p


def chunk_is_valid(path, chash: str | None = None, spec: ChunkSpec | None = None) -> bool:
    """True if ``path`` is a readable, valid SimulationSet chunk matching ``chash`` and ``spec``.

    A chunk written by another configuration (different ``config_hash``) raises :class:`InputError`
    (never overwritten silently); an unreadable or malformed file is False (it will be redone).
    """
    p = Path(path)
    if not p.is_file():
        return False
    try:
        ds = xr.load_dataset(p, engine="netcdf4")
        validate_simset(ds, path=p)
    except Exception:  # noqa: BLE001 - any unreadable file is redone
        return False
    if chash is not None and str(ds.attrs.get("config_hash", "")) != chash:
        raise InputError(f"{p} was written by a different configuration (config_hash "
                         f"{ds.attrs.get('config_hash')!r}, expected {chash!r}); use another output folder")
    if spec is not None:
        if int(ds.attrs.get("chunk", -1)) != spec.index or ds.sizes[DRAW_DIM] != spec.size:
            return False
        if int(ds[DRAW_DIM].values[0]) != spec.start:
            return False
    return True


@dataclass
class SimulateResult:
    """What :func:`simulate_to_dir` did: chunk ``paths`` (all, in order), ``computed`` / ``skipped`` chunk
    indices, and ``timings`` (wall seconds: ``grid_s`` building grids, ``mu_s`` evaluating draws, ``load_s``
    loading lens models, ``total_s``; CPU seconds ``grid_cpu_s``, ``mu_cpu_s``; counts ``n_grids``, ``n_draws``)."""

    source: str
    lens_spec: str
    paths: list
    computed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def simulate_to_dir(source, lens_spec: str, config: SimulationConfig, out_dir, *, z_lens: float | None = None,
                    resume: bool = False, slots: Sequence[int] | None = None, progress=None) -> SimulateResult:
    """Simulate ``source`` behind ``lens_spec`` and write one chunk file per chunk into ``out_dir``.

    ``resume``: skip chunks whose file exists and is valid (:func:`chunk_is_valid`); without it an
    existing chunk file is an error. ``slots``: only the chunks of these realisation slots (a
    campaign splits realisations into tasks). ``progress``: callable(k) after each chunk.
    """
    t_all = time.perf_counter()
    src = load_source(source)
    spec_str = str(lens_spec).strip()
    timings: dict = {}
    t0 = time.perf_counter()
    reals = resolve_realisations(spec_str, z_lens, config)
    plan = chunk_plan(config.n, config.chunk, reals)
    chash = config_hash(src, spec_str, z_lens, config, reals)
    res = SimulateResult(src.name, spec_str, [chunk_path(out_dir, src.name, spec_str, s.index) for s in plan])
    todo = []
    for s, p in zip(plan, res.paths):
        if slots is not None and s.slot not in slots:
            continue
        if p.exists():
            if not resume:
                raise InputError(f"{p} exists: pass --resume to continue an interrupted run, or use another --out")
            if chunk_is_valid(p, chash, s):
                res.skipped.append(s.index)
                continue
        todo.append(s)
    for s in todo:
        lm = load_lens_cached(spec_str, z_lens, s.realisation)
        timings["load_s"] = timings.get("load_s", 0.0) + (time.perf_counter() - t0)
        ds = simulate_chunk(src, lm, config, s, lens_spec=spec_str, n_chunks=len(plan), chash=chash,
                            cache_key=(spec_str, z_lens, s.realisation), timings=timings)
        write_chunk(ds, res.paths[s.index])
        res.computed.append(s.index)
        if progress is not None:
            progress(s.index)
        t0 = time.perf_counter()
    timings["total_s"] = time.perf_counter() - t_all
    res.timings = timings
    return res


def find_chunks(directory) -> dict:
    """Chunk files under ``directory`` grouped by (source, lens tag): ``{(source, tag): [paths sorted by chunk]}``."""
    out: dict = {}
    for p in sorted(Path(directory).glob("*__*__c*.nc")):
        m = re.match(r"^(?P<src>.+?)__(?P<tag>.+)__c(?P<k>\d+)\.nc$", p.name)
        if m:
            out.setdefault((m["src"], m["tag"]), []).append((int(m["k"]), p))
    return {k: [p for _, p in sorted(v)] for k, v in out.items()}


def open_ensemble(paths) -> xr.Dataset:
    """Chunk files of one (source, lens model) as one Dataset (:func:`simset.open_simsets`, extra variables kept)."""
    paths = list(paths)
    base = open_simsets(paths)
    dsets = [xr.load_dataset(p, engine="netcdf4") for p in paths]
    extra = [v for v in dsets[0].data_vars if v not in base.data_vars and all(v in d.data_vars for d in dsets)]
    if extra:
        ex = xr.concat([d[extra] for d in dsets], dim=DRAW_DIM, combine_attrs="override")
        base = base.assign({v: (DRAW_DIM, ex[v].values, ex[v].attrs) for v in extra})
    draws = np.concatenate([d[DRAW_DIM].values for d in dsets])
    if np.unique(draws).size != draws.size:
        raise FileFormatError(paths[0], "chunks overlap: some draw indices appear twice")
    return base.assign_coords({DRAW_DIM: draws})


# ============================================================================================
# summaries
# ============================================================================================
def mu_mhi_bands(ds: xr.Dataset, edges=None, bin_dex: float = 0.25) -> dict:
    """mu_HI versus log10 M_HI: per bin the mean, median and 68/95 % central intervals (16/84, 2.5/97.5 %).

    ``edges`` [log10 Msun] default: ``bin_dex`` wide bins over the draws' range. Returns arrays
    ``edges``, ``centre``, ``n``, ``mean``, ``median``, ``lo68``, ``hi68``, ``lo95``, ``hi95`` (NaN for empty bins).
    """
    x = np.asarray(ds["log_mhi"].values, float)
    mu = np.asarray(ds["mu"].values, float)
    if edges is None:
        lo = math.floor(x.min() / bin_dex) * bin_dex
        hi = math.ceil(x.max() / bin_dex) * bin_dex
        edges = np.arange(lo, hi + 0.5 * bin_dex, bin_dex)
        if edges.size < 2:
            edges = np.array([lo, lo + bin_dex])
    edges = np.asarray(edges, float)
    k = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    nb = edges.size - 1
    out = {name: np.full(nb, np.nan) for name in ("mean", "median", "lo68", "hi68", "lo95", "hi95")}
    out["n"] = np.zeros(nb, int)
    for b in range(nb):
        v = mu[k == b]
        out["n"][b] = v.size
        if v.size:
            out["mean"][b] = v.mean()
            out["median"][b], out["lo68"][b], out["hi68"][b], out["lo95"][b], out["hi95"][b] = np.percentile(
                v, [50, 16, 84, 2.5, 97.5])
    out["edges"] = edges
    out["centre"] = 0.5 * (edges[1:] + edges[:-1])
    return out


def flux_distribution(ds: xr.Dataset) -> dict:
    """Cumulative distribution of the lensed flux S_HI [Jy Hz] with its median and 68/95 % central intervals.

    Returns ``flux`` (sorted), ``cdf`` (empirical, (i + 1)/n), ``median``, ``mean``, ``lo68``, ``hi68``,
    ``lo95``, ``hi95`` (percentiles 16/84 and 2.5/97.5).
    """
    f = np.sort(np.asarray(ds["flux_jyhz"].values, float))
    q = np.percentile(f, [50, 16, 84, 2.5, 97.5])
    return {"flux": f, "cdf": (np.arange(f.size) + 1.0) / f.size, "median": q[0], "mean": float(f.mean()),
            "lo68": q[1], "hi68": q[2], "lo95": q[3], "hi95": q[4]}


def correlation_mu_mhi(ds: xr.Dataset) -> dict:
    """Pearson correlation of mu_HI with M_HI (``r``, linear M_HI) and with log10 M_HI (``r_log``), with p-values."""
    from scipy import stats

    x = np.asarray(ds["log_mhi"].values, float)
    mu = np.asarray(ds["mu"].values, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(mu) == 0:
        return {"r": float("nan"), "p": float("nan"), "r_log": float("nan"), "p_log": float("nan")}
    r, p = stats.pearsonr(mu, 10.0 ** x)
    rl, pl = stats.pearsonr(mu, x)
    return {"r": float(r), "p": float(p), "r_log": float(rl), "p_log": float(pl)}


def summarize_simset(ds: xr.Dataset) -> dict:
    """One row of the summary table for an ensemble: source, lens model, prior, n, mu and flux statistics,
    corr(mu_HI, M_HI), and the M*-M_HI relation used (JSON of ``MaddoxRelation.describe``)."""
    mu = np.asarray(ds["mu"].values, float)
    fd = flux_distribution(ds)
    c = correlation_mu_mhi(ds)
    q = np.percentile(mu, [50, 16, 84, 2.5, 97.5])
    row = {"source": ds.attrs["source"], "lens_model": ds.attrs["lens_model"], "z_source": float(ds.attrs["z_source"]),
           "prior": ds.attrs["prior"], "n": int(mu.size), "mu_mean": float(mu.mean()), "mu_median": float(q[0]),
           "mu_lo68": float(q[1]), "mu_hi68": float(q[2]), "mu_lo95": float(q[3]), "mu_hi95": float(q[4]),
           "flux_median_jyhz": float(fd["median"]), "flux_lo68_jyhz": float(fd["lo68"]),
           "flux_hi68_jyhz": float(fd["hi68"]), "flux_lo95_jyhz": float(fd["lo95"]),
           "flux_hi95_jyhz": float(fd["hi95"]), "corr_mu_mhi": c["r"], "corr_mu_logmhi": c["r_log"],
           "mhi_relation": str(ds.attrs.get("mhi_relation", ""))}
    if "realisation" in ds:
        row["n_realisations"] = int(np.unique(ds["realisation"].values).size)
    return row


def _subset(ds: xr.Dataset, n_max: int) -> xr.Dataset:
    n = ds.sizes[DRAW_DIM]
    if n <= n_max:
        return ds
    idx = np.unique(np.linspace(0, n - 1, n_max).round().astype(int))
    return ds.isel({DRAW_DIM: idx})


def _image_grid(lens, z, centre, ds, settings, cosmo):
    rd = np.asarray(ds["r_d_kpc"].values, float) / float(cosmo.kpc_per_arcsec(z))
    st = (settings or GridSettings()).for_disk(float(rd.min()))
    radius = hi_disk_radius_arcsec(float(rd.max()), st.tail_fraction)
    st = _search_settings(st, centre, radius, lens, z, cosmo)
    return build_source_plane_grid(lens, z, centre, radius, st, cosmo)


def mean_lensed_image(ds: xr.Dataset, lens, n_max: int = 64, settings: GridSettings | None = None,
                      cosmology: Cosmology | None = None) -> dict:
    """Mean lensed HI image of (up to ``n_max`` evenly picked) draws of an ensemble, on one grid.

    ``lens``: the LensModel of the ensemble (for realisations: any one). The grid resolves the
    smallest disk of the subset (``settings.for_disk``) and holds the largest. Returns
    ``image`` [ny, nx] (Jy Hz / arcsec^2; S = mu M_HI / (49.7 D_L^2), METHOD.md), ``wcs`` (North up,
    East left), ``extent`` (x at the left and right edges, y at the bottom and top; arcsec, lens
    frame), ``grid`` (the SourcePlaneGrid) and ``draws`` (the subset used).
    """
    cosmo = cosmology or default_cosmology()
    sub = _subset(ds, n_max)
    z = float(ds.attrs["z_source"])
    centre = (float(ds.attrs["source_x_arcsec"]), float(ds.attrs["source_y_arcsec"]))
    grid = _image_grid(lens, z, centre, sub, settings, cosmo)
    p = hi_disk_params(sub["log_mhi"].values, sub["r_c"].values, sub["inc_deg"].values, sub["pa_deg"].values,
                       centre[0], centre[1], z, cosmo)
    fpm = 1.0 / (49.7 * float(cosmo.luminosity_distance_mpc(z)) ** 2)  # Jy Hz per Msun (METHOD.md)
    n = sub.sizes[DRAW_DIM]

    @jax.jit
    def total(g, q):  # sum over draws of the per-pixel mean density (one draw at a time: fused, little memory)
        return jax.lax.fori_loop(0, n, lambda i, acc: acc + g.pixel_values(
            HI_DISK, jax.tree_util.tree_map(lambda v: v[i], q)), jnp.zeros(g.n_pixels))

    vals = np.asarray(total(grid, {k: jnp.asarray(v) for k, v in p.items()})) / n * fpm
    i0, i1, j0, j1 = grid.lattice_bounds()
    pad = 2
    i0, j0, i1, j1 = i0 - pad, j0 - pad, i1 + pad, j1 + pad
    img = np.zeros((j1 - j0 + 1, i1 - i0 + 1))
    img[grid.ij[:, 1] - j0, grid.ij[:, 0] - i0] = vals
    pix = grid.pixel_arcsec
    cx = -0.5 * (i0 + i1) * pix
    cy = 0.5 * (j0 + j1) * pix
    w = lens.frame.grid_wcs(img.shape[1], img.shape[0], pix, cx, cy)
    extent = (-(i0 - 0.5) * pix, -(i1 + 0.5) * pix, (j0 - 0.5) * pix, (j1 + 0.5) * pix)
    return {"image": img, "wcs": w, "extent": extent, "grid": grid, "draws": sub, "pixel_arcsec": pix}


def write_mean_image(path, image, wcs, ds: xr.Dataset, n_used: int) -> Path:
    """Write a mean lensed image as FITS (Jy Hz / arcsec^2, celestial WCS, provenance in the header)."""
    from astropy.io import fits

    hdr = wcs.to_header()
    hdr["BUNIT"] = ("Jy Hz / arcsec2", "mean lensed HI surface brightness")
    hdr["SOURCE"] = (str(ds.attrs["source"])[:60], "source")
    hdr["LENS"] = (str(ds.attrs["lens_model"])[:60], "lens model")
    hdr["ZSOURCE"] = (float(ds.attrs["z_source"]), "source redshift")
    hdr["NDRAWS"] = (int(n_used), "draws averaged")
    hdr["PRIOR"] = (str(ds.attrs["prior"])[:60], "log M_HI prior")
    hdr["HILENS"] = (__version__, "hilens-infer version")
    p = Path(path)
    fits.PrimaryHDU(data=np.asarray(image, np.float64), header=hdr).writeto(p, overwrite=True)
    return p


def source_plane_products(ds: xr.Dataset, grid, n_max: int = 64, cosmology: Cosmology | None = None,
                          half_size_arcsec: float | None = None, rays_per_cell: float = 12.0) -> dict:
    """Source-plane magnification map around the source and the mean disk surface density on it.

    ``grid``: a SourcePlaneGrid around the source (e.g. from :func:`mean_lensed_image`); the map's half
    size defaults to 5 x the largest r_d of the draws (at most the grid radius) and its cell to hold
    ~``rays_per_cell`` rays on average. Returns ``mu_map`` (2-D histogram of rays x area ratio,
    METHOD.md), ``x_edges``, ``y_edges`` (arcsec, lens frame; x decreasing to the right), ``disk`` (mean
    projected Sigma_HI of the draws in Msun / arcsec^2 on a 201 x 201 lattice ``disk_x``, ``disk_y``
    spanning the map) and ``centre``.
    """
    from .hi.disk import projected_surface_density

    cosmo = cosmology or default_cosmology()
    sub = _subset(ds, n_max)
    z = float(ds.attrs["z_source"])
    centre = (float(ds.attrs["source_x_arcsec"]), float(ds.attrs["source_y_arcsec"]))
    rd_max = float(np.max(sub["r_d_kpc"].values)) / float(cosmo.kpc_per_arcsec(z))
    h = float(half_size_arcsec or min(grid.radius_arcsec, 5.0 * rd_max))
    density = grid.n_rays / (math.pi * grid.radius_arcsec ** 2)  # rays per arcsec^2 in the source plane
    cell = max(math.sqrt(rays_per_cell / density), h / 400.0)
    mu_map, xe, ye = grid.source_magnification_map(cell_arcsec=cell, half_size_arcsec=h)
    p = hi_disk_params(sub["log_mhi"].values, sub["r_c"].values, sub["inc_deg"].values, sub["pa_deg"].values,
                       centre[0], centre[1], z, cosmo)
    xc = np.linspace(xe[0], xe[-1], 201)
    yc = np.linspace(ye[0], ye[-1], 201)
    X, Y = np.meshgrid(xc, yc)
    disk = np.zeros_like(X)
    for i in range(sub.sizes[DRAW_DIM]):
        disk += np.asarray(projected_surface_density(X, Y, p["x0"][i], p["y0"][i], p["r_d_arcsec"][i], p["r_c"][i],
                                                     p["mass"][i], p["inc_rad"][i], p["pa_rad"][i]))
    return {"mu_map": mu_map, "x_edges": xe, "y_edges": ye, "disk": disk / sub.sizes[DRAW_DIM], "disk_x": xc,
            "disk_y": yc, "centre": centre}


def mu_versus_pa(source: Source, lens, log_mhi: float, pa_deg=None, inc_deg: float | None = None,
                 r_c: float = math.exp(LN_RC_MEAN), settings: GridSettings | None = None,
                 cosmology: Cosmology | None = None, position: str = "auto") -> dict:
    """mu_HI as a function of PA [deg East of North] at fixed log10 M_HI, inclination and R_c (one grid).

    Shows how sensitive a fixed-orientation source is to its PA (e.g. to the convention it was
    converted from). ``pa_deg`` default 0..180 in 5-deg steps; ``inc_deg`` default the source's (else
    60). Returns ``pa_deg``, ``mu``, ``log_mhi``, ``inc_deg``, ``r_c``.
    """
    cosmo = cosmology or default_cosmology()
    pa = np.arange(0.0, 180.1, 5.0) if pa_deg is None else np.asarray(pa_deg, float)
    if inc_deg is None:
        inc_deg = source.inc_deg if source.inc_deg is not None else 60.0
    inc = float(inc_deg)
    centre = source.source_offsets(lens, cosmo, position)
    p = hi_disk_params(np.full(pa.size, float(log_mhi)), np.full(pa.size, float(r_c)), np.full(pa.size, inc), pa,
                       centre[0], centre[1], source.z, cosmo)
    p = {k: np.asarray(v, float) for k, v in p.items()}
    rd = float(p["r_d_arcsec"][0])
    st = (settings or GridSettings()).for_disk(rd, abs(math.cos(math.radians(inc))))
    g, table = _grid(lens, source.z, centre, hi_disk_radius_arcsec(rd, st.tail_fraction), st, cosmo, None, None)
    mu = table.magnifications(p)
    return {"pa_deg": pa, "mu": mu, "log_mhi": float(log_mhi), "inc_deg": inc, "r_c": float(r_c),
            "pixel_arcsec": g.pixel_arcsec, "n_rays": g.n_rays}


