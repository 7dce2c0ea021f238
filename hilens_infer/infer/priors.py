"""Priors on log10 M_HI: :class:`LogUniformPrior`, the stellar-mass prior :class:`MstarPrior` (METHOD.md "HI
mass prior from the stellar mass") and :func:`parse_prior` (the CLI spelling).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..emulator import mixture_log_prob, mixture_log_prob_numpy
from ..errors import InputError
from ..hi.scaling import maddox_log_mhi
from ..validate import finite


@dataclass(frozen=True)
class LogUniformPrior:
    """p(M_HI) ∝ 1/M_HI on [10^lo, 10^hi] Msun, i.e. uniform in log10 M_HI (METHOD.md "Inference").

    ``lo``, ``hi`` in log10 Msun.
    """

    lo: float
    hi: float
    kind: str = field(default="loguniform", init=False)

    def __post_init__(self):
        lo = finite("prior lo (log10 M_HI)", self.lo)
        hi = finite("prior hi (log10 M_HI)", self.hi)
        if not hi > lo:
            raise InputError(f"log-uniform prior needs lo < hi (log10 Msun), got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def log_prob(self, log_mhi):
        """log p(log10 M_HI) [log 1/dex]; -inf outside [lo, hi]."""
        x = jnp.asarray(log_mhi, dtype=jnp.float64)
        inside = (x >= self.lo) & (x <= self.hi)
        return jnp.where(inside, -math.log(self.hi - self.lo), -jnp.inf)

    def sample(self, key, n: int):
        """``n`` draws of log10 M_HI [log10 Msun]."""
        return jax.random.uniform(key, (int(n),), minval=self.lo, maxval=self.hi)

    def log_prob_numpy(self, log_mhi) -> np.ndarray:
        """:meth:`log_prob` in NumPy (for eager callers: no kernel compiled) [log 1/dex]."""
        x = np.asarray(log_mhi, dtype=float)
        return np.where((x >= self.lo) & (x <= self.hi), -math.log(self.hi - self.lo), -np.inf)

    def sample_numpy(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws of log10 M_HI [log10 Msun] from a NumPy generator."""
        return rng.uniform(self.lo, self.hi, size=int(n))

    def support(self, tail: float = 0.0) -> tuple[float, float]:
        """The range holding all the prior mass, (lo, hi) [log10 Msun]."""
        return (self.lo, self.hi)

    def median(self) -> float:
        """Prior median of log10 M_HI."""
        return 0.5 * (self.lo + self.hi)

    def describe(self) -> str:
        """The CLI spelling, ``loguniform:LO,HI``."""
        return f"loguniform:{self.lo:g},{self.hi:g}"


@dataclass(frozen=True)
class MstarPrior:
    """HI-mass prior from the catalogue stellar mass (METHOD.md "HI mass prior from the stellar mass").

    The intrinsic stellar mass is log10 M* = log10 M*_im - log10 mu_im with Gaussian errors on
    both, so log10 M* ~ Normal(log M*_im - log mu_im, sqrt(err_M*^2 + err_mu^2)); then
    log10 M_HI | M* ~ Normal(mean(M*), scatter(M*)) from ``relation(log_mstar) -> (mean, scatter)``
    [log10 Msun, dex] (default: Maddox et al. 2015 via ``hilens_infer.hi.scaling.maddox_log_mhi``).
    The M* integral is done by Gauss-Hermite quadrature with ``n_quad`` nodes (Abramowitz &
    Stegun 1972, Eq. 25.4.46), so the prior is an exact Gaussian mixture in log10 M_HI and the
    relation need not be JAX-traceable. Inputs in log10 Msun (masses) and dex (errors).
    """

    log_mstar_im: float
    err_log_mstar_im: float
    log_mu_im: float
    err_log_mu_im: float
    relation: Callable | None = None
    n_quad: int = 40
    kind: str = field(default="mstar", init=False)

    def __post_init__(self):
        finite("log_mstar_im (log10 Msun)", self.log_mstar_im)
        finite("log_mu_im", self.log_mu_im)
        for name in ("err_log_mstar_im", "err_log_mu_im"):
            v = finite(f"{name} (dex)", getattr(self, name))
            if v < 0:
                raise InputError(f"{name} must be >= 0 dex, got {v}")
        if int(self.n_quad) < 1:
            raise InputError(f"n_quad must be >= 1, got {self.n_quad}")
        lw, m, s = self._compute_components()
        object.__setattr__(self, "_comps", (lw, m, s))

    @property
    def log_mstar_mean(self) -> float:
        """Mean intrinsic log10 M* = log10 M*_im - log10 mu_im [log10 Msun] (METHOD.md)."""
        return float(self.log_mstar_im) - float(self.log_mu_im)

    @property
    def log_mstar_sd(self) -> float:
        """Error of the intrinsic log10 M* [dex]: the two errors in quadrature."""
        return float(math.hypot(float(self.err_log_mstar_im), float(self.err_log_mu_im)))

    def _compute_components(self):
        rel = self.relation or maddox_log_mhi
        t, wq = np.polynomial.hermite.hermgauss(int(self.n_quad))
        wq = wq / math.sqrt(math.pi)
        keep = wq > 1e-14
        t, wq = t[keep], wq[keep]
        sd = self.log_mstar_sd
        if sd == 0:
            t, wq = np.zeros(1), np.ones(1)
        xs = self.log_mstar_mean + math.sqrt(2.0) * sd * t
        try:
            mean, scat = rel(xs)
            mean = np.broadcast_to(np.asarray(mean, dtype=float), xs.shape)
            scat = np.broadcast_to(np.asarray(scat, dtype=float), xs.shape)
        except Exception:  # noqa: BLE001 - scalar-only relations
            pairs = [rel(float(v)) for v in xs]
            mean = np.asarray([float(p[0]) for p in pairs])
            scat = np.asarray([float(p[1]) for p in pairs])
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(scat)) and np.all(scat > 0)):
            raise InputError(f"MstarPrior: relation returned a non-finite mean or a scatter <= 0 for log M* in "
                             f"[{xs.min():.2f}, {xs.max():.2f}]")
        return np.log(wq), mean.astype(float), scat.astype(float)

    def components(self):
        """(log weights, means [log10 Msun], widths [dex]) of the Gaussian mixture in log10 M_HI."""
        return self._comps

    def log_prob(self, log_mhi):
        """log p(log10 M_HI) [log 1/dex] (the quadrature mixture)."""
        lw, m, s = (jnp.asarray(a) for a in self._comps)
        return mixture_log_prob(lw, m, s, jnp.asarray(log_mhi, dtype=jnp.float64))

    def sample(self, key, n: int):
        """``n`` draws of log10 M_HI [log10 Msun] from the mixture."""
        lw, m, s = (jnp.asarray(a) for a in self._comps)
        k1, k2 = jax.random.split(key)
        c = jax.random.categorical(k1, lw, shape=(int(n),))
        return m[c] + s[c] * jax.random.normal(k2, (int(n),))

    def log_prob_numpy(self, log_mhi) -> np.ndarray:
        """:meth:`log_prob` in NumPy (for eager callers: no kernel compiled) [log 1/dex]."""
        lw, m, s = self._comps
        return mixture_log_prob_numpy(lw, m, s, log_mhi)

    def sample_numpy(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws of log10 M_HI [log10 Msun] from a NumPy generator: a component by its weight, then its
        Gaussian."""
        lw, m, s = self._comps
        p = np.exp(lw - np.max(lw))
        k = rng.choice(lw.size, size=int(n), p=p / p.sum())
        return m[k] + s[k] * rng.standard_normal(int(n))

    def _cdf(self, x):
        from scipy.special import ndtr
        lw, m, s = self._comps
        return float(np.sum(np.exp(lw) * ndtr((x - m) / s)))

    def quantile(self, q: float) -> float:
        """Prior quantile of log10 M_HI [log10 Msun] (bisection)."""
        lw, m, s = self._comps
        lo, hi = float(np.min(m - 12 * s)), float(np.max(m + 12 * s))
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if self._cdf(mid) < q:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def support(self, tail: float = 1e-3) -> tuple[float, float]:
        """The central range holding 1 - 2 ``tail`` of the prior mass [log10 Msun]."""
        return (self.quantile(tail), self.quantile(1 - tail))

    def median(self) -> float:
        """Prior median of log10 M_HI."""
        return self.quantile(0.5)

    def describe(self) -> str:
        """The CLI spelling, ``mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR``."""
        return (f"mstar:{self.log_mstar_im:g},{self.err_log_mstar_im:g},{self.log_mu_im:g},"
                f"{self.err_log_mu_im:g}")


def parse_prior(spec: str, relation: Callable | None = None):
    """Parse ``mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR`` or ``loguniform:LO,HI`` into a prior object."""
    if not isinstance(spec, str) or ":" not in spec:
        raise InputError(f"prior must be 'mstar:LOGMSTAR_IM,ERR,LOGMU_IM,ERR' or 'loguniform:LO,HI', got {spec!r}")
    kind, _, rest = spec.partition(":")
    try:
        vals = [float(v) for v in rest.split(",")]
    except ValueError:
        raise InputError(f"prior {spec!r}: the values after ':' must be comma-separated numbers") from None
    kind = kind.strip().lower()
    if kind in ("loguniform", "log-uniform", "log_uniform"):
        if len(vals) != 2:
            raise InputError(f"prior {spec!r}: loguniform needs 2 numbers LO,HI (log10 Msun)")
        return LogUniformPrior(*vals)
    if kind == "mstar":
        if len(vals) != 4:
            raise InputError(f"prior {spec!r}: mstar needs 4 numbers LOGMSTAR_IM,ERR,LOGMU_IM,ERR")
        return MstarPrior(*vals, relation=relation)
    raise InputError(f"prior kind {kind!r} unknown (use 'mstar' or 'loguniform')")
