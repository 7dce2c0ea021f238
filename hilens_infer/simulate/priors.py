"""Priors of an ensemble's draws: the HI-disk nuisance parameters and log10 M_HI (METHOD.md).

METHOD.md "Per-source simulation ensembles": for one source behind one lens model the draws are

* PA uniform on [0, 180) deg (a thin axisymmetric disk is symmetric under PA -> PA + 180);
* inclination i with density proportional to sin(i) on [0, 90] deg (cos i uniform on [0, 1]);
* ln R_c ~ Normal(-0.1, 0.3);
* log10 M_HI uniform over a range, Normal, or from the stellar mass (Maddox et al. 2015 via
  :func:`hilens_infer.hi.scaling.maddox_log_mhi`, with the source's intrinsic M* = M*_im / mu_im);
* sources with a fixed orientation draw i and PA from Normal(value, scatter) instead (PA wrapped
  mod 180, i folded back into [0, 90] by reflection at 0 and 90 deg).

Holds :class:`NuisancePriors`, :class:`MassPrior` and the constants ``LN_RC_MEAN``, ``LN_RC_SD``,
``LOG_MHI_LIMITS``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import truncnorm

from .. import random as hrandom
from ..errors import InputError
from ..hi.scaling import MADDOX2015, MaddoxRelation
from ..sources import Source

def generator(rng) -> np.random.Generator:
    """A NumPy Generator (PCG64) from ``rng``: a Generator (returned as it is), a SeedSequence, an int seed, or a
    JAX PRNG key (its key data seed the sequence). Draws are made with NumPy: no XLA compile per draw shape."""
    if isinstance(rng, np.random.Generator):
        if getattr(rng.bit_generator, "seed_seq", None) is None:
            raise InputError("rng: a Generator made from a SeedSequence is needed (np.random.default_rng(seed))")
        return rng
    if isinstance(rng, np.random.SeedSequence):
        return np.random.Generator(np.random.PCG64(rng))
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return hrandom.rng(int(rng))  # PCG64(SeedSequence(seed)); HILENS_TEST_SEED shifts it
    try:
        import jax

        data = np.asarray(jax.random.key_data(rng) if jax.dtypes.issubdtype(getattr(rng, "dtype", None),
                                                                             jax.dtypes.prng_key) else rng)
    except (TypeError, ValueError) as exc:
        raise InputError(f"rng must be a NumPy Generator or SeedSequence, an int seed or a JAX key, got "
                         f"{type(rng).__name__}") from exc
    if data.dtype != np.uint32 or data.size == 0:
        raise InputError(f"rng must be a NumPy Generator or SeedSequence, an int seed or a JAX key, got an array "
                         f"of {data.dtype} {data.shape}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(v) for v in data.ravel()])))


def spawn(rng, k: int) -> list:
    """``k`` independent Generators spawned from ``rng``'s SeedSequence (anything :func:`generator` takes)."""
    return [np.random.Generator(np.random.PCG64(s)) for s in generator(rng).bit_generator.seed_seq.spawn(int(k))]


#: ln R_c ~ Normal(LN_RC_MEAN, LN_RC_SD) (METHOD.md "Per-source simulation ensembles")
LN_RC_MEAN = -0.1
LN_RC_SD = 0.3
#: log10 M_HI [Msun] range every draw is kept in (Normal and M*-based priors are truncated to it)
LOG_MHI_LIMITS = (6.0, 12.0)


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
    ``log_mhi_max``: a further upper truncation of normal and mstar draws [log10 Msun] (the largest mass a finite
    lens model can hold for the source, :mod:`.support`; a uniform prior is narrowed instead, see :meth:`truncated`).
    """

    kind: str
    a: float
    b: float
    relation: MaddoxRelation = MADDOX2015
    log_mhi_max: float | None = None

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
        if self.log_mhi_max is not None:
            top = float(self.log_mhi_max)
            if self.kind == "uniform" or not lo < top <= hi:
                raise InputError(f"log_mhi_max={self.log_mhi_max!r}: an upper truncation needs a normal or mstar "
                                 f"prior and a value in ({lo:g}, {hi:g}] (a uniform prior is narrowed instead)")
            object.__setattr__(self, "log_mhi_max", top)

    @property
    def _hi_limit(self) -> float:
        return LOG_MHI_LIMITS[1] if self.log_mhi_max is None else min(LOG_MHI_LIMITS[1], self.log_mhi_max)

    def truncated(self, log_mhi_max: float) -> "MassPrior":
        """This prior with no draw above ``log_mhi_max`` [log10 Msun]: a uniform range ends there, normal and
        mstar draws are truncated there (renormalised). Returns ``self`` if the support already ends below."""
        top = float(log_mhi_max)
        if top >= self.support()[1]:
            return self
        if self.kind == "uniform":
            return MassPrior("uniform", self.a, top, self.relation)
        return MassPrior(self.kind, self.a, self.b, self.relation, top)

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
        lo = LOG_MHI_LIMITS[0]
        return max(lo, m - 5 * sd), min(self._hi_limit, m + 5 * sd)

    def sample(self, rng, n: int) -> dict:
        """``n`` draws: ``{"log_mhi": ...}`` (plus ``"log_mstar"`` for mstar), NumPy float64. ``rng``: anything
        :func:`generator` takes (a NumPy Generator or SeedSequence, an int seed, a JAX key)."""
        rng = generator(rng)
        lo, hi = LOG_MHI_LIMITS[0], self._hi_limit
        if self.kind == "uniform":
            return {"log_mhi": rng.uniform(self.a, self.b, n)}
        if self.kind == "normal":
            z = truncnorm.rvs((lo - self.a) / self.b, (hi - self.a) / self.b, size=n, random_state=rng)
            return {"log_mhi": self.a + self.b * np.asarray(z, float)}
        r1, r2 = spawn(rng, 2)
        log_ms = self.a + self.b * r1.standard_normal(n)
        mean, sc = (np.asarray(v, float) for v in self.relation(log_ms))
        z = np.asarray(truncnorm.rvs((lo - mean) / sc, (hi - mean) / sc, size=n, random_state=r2), float)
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
        if self.log_mhi_max is not None:
            d["log_mhi_max"] = self.log_mhi_max
            d["text"] += f", truncated above log10 M_HI = {self.log_mhi_max:g}"
        d["mhi_relation"] = self.relation.describe()
        return d
