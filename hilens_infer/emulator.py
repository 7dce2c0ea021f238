"""Emulator of p(log10 mu_HI | log10 M_HI) for one (source, lens model): a spline-weighted Gaussian mixture.

METHOD.md "Inference" needs p(mu_HI | M_HI) from the per-source simulations ("Per-source
simulation ensembles"). Ray-traced magnifications are skewed (tails to high mu near caustics)
and can be multimodal, so the emulator is a conditional Gaussian mixture in y = log10 mu:

    p(y | x) = sum_k pi_k(x) Normal(y | m_k(x), s_k(x)),    x = log10 M_HI [Msun]

(a mixture density network with a spline "network", Bishop 1994, "Mixture density networks",
Eq. 23), whose softmax logits, means and log-widths are cubic B-splines in x over the fitted
mass range (de Boor 1978, Cox-de Boor recursion), fitted by maximum likelihood with a
second-difference (P-spline) penalty on the coefficients (Eilers & Marx 1996, Stat. Sci. 11, 89,
Eq. 6). Outside the fitted range the parameters are held at their edge values (and
:mod:`hilens_infer.infer` warns).

Everything callable on an :class:`Emulator` is JAX and differentiable in log10 M_HI.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import logging
import math
import warnings
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.special import logsumexp, ndtr

from . import random as hrandom
from ._version import __version__
from .errors import FileFormatError, InputError, read_text
from .schema import check_keys
from .simset import open_simsets, parse_prior_attr

log = logging.getLogger(__name__)

FORMAT_NAME = "hilens-emulator"
FORMAT_VERSION = 1

__all__ = [
    "EmulatorConfig", "Emulator", "EmulatorArrays", "EmulatorWarning", "EmulatorValidation",
    "fit_emulator", "load_emulator", "validate_emulator", "mu_of_mhi_bands",
    "bspline_basis", "clamped_knots", "mixture_components", "mixture_cdf", "mixture_log_prob", "mixture_quantile",
    "plot_pit",
]


class EmulatorWarning(UserWarning):
    """The emulator is used or fitted in a way that may bias it (outside its range, odd design)."""


# ---------------------------------------------------------------------------------------------
# pure JAX kernels (shared with infer/)
# ---------------------------------------------------------------------------------------------

def clamped_knots(n_interior: int, degree: int = 3) -> np.ndarray:
    """Open uniform (clamped) knot vector on [0, 1] with ``n_interior`` interior knots (de Boor 1978)."""
    inner = np.linspace(0.0, 1.0, n_interior + 2)
    return np.concatenate([np.zeros(degree), inner, np.ones(degree)])


def _is_clamped_uniform(knots: np.ndarray, degree: int) -> int:
    """Number of knot intervals if ``knots`` is a clamped uniform vector on [0, 1], else 0."""
    inner = knots[degree:len(knots) - degree]
    if not (np.allclose(knots[:degree + 1], 0.0) and np.allclose(knots[-degree - 1:], 1.0)):
        return 0
    n_int = len(inner) - 1
    return n_int if n_int >= 1 and np.allclose(np.diff(inner), 1.0 / n_int) else 0


def _cox_de_boor(t, knots: np.ndarray, degree: int):
    knots = np.asarray(knots, dtype=float)
    t = t[..., None]
    kl = jnp.asarray(knots[:-1])
    kr = jnp.asarray(knots[1:])
    b = ((t >= kl) & (t < kr)).astype(jnp.float64)  # degree 0
    for p in range(1, degree + 1):
        n = len(knots) - p - 1
        d1 = knots[p:p + n] - knots[:n]
        d2 = knots[p + 1:p + 1 + n] - knots[1:1 + n]
        inv1 = jnp.asarray(np.where(d1 > 0, 1.0 / np.where(d1 > 0, d1, 1.0), 0.0))
        inv2 = jnp.asarray(np.where(d2 > 0, 1.0 / np.where(d2 > 0, d2, 1.0), 0.0))
        left = (t - jnp.asarray(knots[:n])) * inv1 * b[..., :n]
        right = (jnp.asarray(knots[p + 1:p + 1 + n]) - t) * inv2 * b[..., 1:n + 1]
        b = left + right
    return b


_POLY_CACHE: dict = {}


def _piecewise_poly(knots: np.ndarray, degree: int, n_int: int) -> np.ndarray:
    """(n_int, degree + 1, n_basis): B_b(t) = sum_p M[j, p, b] tau^p on interval j, tau = t n_int - j."""
    key = (tuple(np.round(knots, 12)), degree)
    if key not in _POLY_CACHE:
        n_basis = len(knots) - degree - 1
        m = np.zeros((n_int, degree + 1, n_basis))
        taus = np.linspace(0.1, 0.9, degree + 1)
        vander = np.vander(taus, degree + 1, increasing=True)
        with jax.ensure_compile_time_eval():  # may be first called while tracing
            for j in range(n_int):
                vals = np.asarray(_cox_de_boor(jnp.asarray((j + taus) / n_int), knots, degree))  # (p, B)
                m[j] = np.linalg.solve(vander, vals)
        _POLY_CACHE[key] = m
    return _POLY_CACHE[key]


def bspline_basis(t, knots: np.ndarray, degree: int = 3):
    """B-spline basis functions at ``t`` in [0, 1] (clamped outside), shape ``t.shape + (n_basis,)``.

    Cox-de Boor recursion (de Boor 1978, "A Practical Guide to Splines", Eq. IX.14);
    ``n_basis = len(knots) - degree - 1``. For clamped uniform knots (what :func:`clamped_knots`
    makes) the same polynomials are evaluated from their per-interval power-basis coefficients,
    which is much cheaper inside samplers. Differentiable in ``t`` (JAX).
    """
    knots = np.asarray(knots, dtype=float)
    t = jnp.clip(jnp.asarray(t, dtype=jnp.float64), 0.0, 1.0 - 1e-12)
    n_int = _is_clamped_uniform(knots, degree)
    if not n_int:
        return _cox_de_boor(t, knots, degree)
    m = jnp.asarray(_piecewise_poly(knots, degree, n_int))
    u = t * n_int
    j = jnp.clip(jnp.floor(jax.lax.stop_gradient(u)), 0, n_int - 1).astype(jnp.int32)
    tau = (u - j)[..., None]
    powers = jnp.concatenate([jnp.ones_like(tau)] + [tau ** p for p in range(1, degree + 1)], axis=-1)
    return jnp.einsum("...p,...pb->...b", powers, m[j])


class EmulatorArrays(NamedTuple):
    """The numbers of one emulator as JAX arrays (stackable along leading axes for batches).

    ``logit``, ``mean``, ``logsd``: B-spline coefficients, shape (n_basis, K); ``mean`` and
    ``logsd`` act on standardised y' = (log10 mu - y_loc) / y_scale. ``lo``, ``hi``: fitted
    log10 M_HI range [log10 Msun]; ``y_loc``, ``y_scale`` [dex]; ``sd_floor`` [dex].
    """

    logit: jnp.ndarray
    mean: jnp.ndarray
    logsd: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray
    y_loc: jnp.ndarray
    y_scale: jnp.ndarray
    sd_floor: jnp.ndarray


def mixture_components(arr: EmulatorArrays, log_mhi, knots: np.ndarray, degree: int = 3):
    """Mixture weights (log), means and widths of log10 mu at ``log_mhi`` [log10 Msun].

    Returns ``(log_w, mean_dex, sd_dex)``, each of shape ``broadcast(log_mhi, arr batch) + (K,)``:
    pi_k = softmax_k(sum_b B_b(x) c^logit_bk), m_k = y_loc + y_scale sum_b B_b(x) c^mean_bk,
    s_k = sd_floor + y_scale exp(sum_b B_b(x) c^logsd_bk) (module docstring; Bishop 1994 Eq. 23-26).
    """
    x = jnp.asarray(log_mhi, dtype=jnp.float64)
    # x (...,) -> t (...,); the arrays may carry leading batch axes that broadcast against x
    t = (x - arr.lo) / (arr.hi - arr.lo)
    basis = bspline_basis(t, knots, degree)  # (..., B)
    logit = jnp.einsum("...b,...bk->...k", basis, arr.logit)
    mean = jnp.einsum("...b,...bk->...k", basis, arr.mean)
    logsd = jnp.einsum("...b,...bk->...k", basis, arr.logsd)
    log_w = jax.nn.log_softmax(logit, axis=-1)
    y_loc = jnp.asarray(arr.y_loc)[..., None]
    y_scale = jnp.asarray(arr.y_scale)[..., None]
    mean_dex = y_loc + y_scale * mean
    sd_dex = jnp.asarray(arr.sd_floor)[..., None] + y_scale * jnp.exp(logsd)
    return log_w, mean_dex, sd_dex


_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def mixture_log_prob(log_w, mean, sd, y):
    """log sum_k pi_k Normal(y | m_k, s_k) [log 1/dex]; components along the last axis."""
    y = jnp.asarray(y)[..., None]
    zz = (y - mean) / sd
    return logsumexp(log_w - 0.5 * zz * zz - jnp.log(sd) - _LOG_SQRT_2PI, axis=-1)


def mixture_cdf(log_w, mean, sd, y):
    """sum_k pi_k Phi((y - m_k) / s_k); components along the last axis."""
    y = jnp.asarray(y)[..., None]
    return jnp.sum(jnp.exp(log_w) * ndtr((y - mean) / sd), axis=-1)


def mixture_quantile(log_w, mean, sd, z, n_iter: int = 20):
    """Quantile y of a 1-D Gaussian mixture at probability Phi(z) (``z`` a standard-normal deviate).

    Solves F(y) = Phi(z) by safeguarded Newton iterations on log F (Press et al. 2007, Numerical
    Recipes 3rd ed., Sec. 9.4 "rtsafe") inside the bracket [min_k(m_k + s_k z), max_k(m_k + s_k z)]
    (every component CDF is <= Phi(z) at the lower end and >= at the upper end). The upper half
    is solved through the survival function for tail accuracy. The iterations carry no gradient;
    one final Newton step does, which gives the implicit-function-theorem derivatives
    dy/dtheta = -(dF/dtheta) / p(y) and dy/dz = phi(z) / p(y). Components along the last axis.
    """
    z = jnp.asarray(z, dtype=jnp.float64)
    log_w, mean, sd = jnp.broadcast_arrays(log_w, mean, sd)
    w = jnp.exp(log_w)
    a = -jnp.abs(z)
    sgn = jnp.where(z > 0, 1.0, -1.0)
    target = ndtr(a)

    def h_and_dens(v, w_, mt, s_):
        u = (v[..., None] - mt) / s_
        hcdf = jnp.sum(w_ * ndtr(u), axis=-1)
        dens = jnp.sum(w_ * jnp.exp(-0.5 * u * u) / s_, axis=-1) / math.sqrt(2.0 * math.pi)
        return hcdf, dens

    w0, m0, s0 = jax.lax.stop_gradient((w, mean, sd))
    a0, sg0, t0 = jax.lax.stop_gradient((a, sgn, target))
    mt0 = -sg0[..., None] * m0
    qk = mt0 + s0 * a0[..., None]
    lo = jnp.min(qk, axis=-1)
    hi = jnp.max(qk, axis=-1)
    v = jnp.sum(w0 * qk, axis=-1)

    def body(_, state):
        v, lo, hi = state
        hcdf, dens = h_and_dens(v, w0, mt0, s0)
        f = hcdf - t0
        lo = jnp.where(f < 0, v, lo)
        hi = jnp.where(f >= 0, v, hi)
        # Newton on log H(v) = log Phi(a): converges fast also deep in the (log-concave) lower tail
        vn = v - (jnp.log(jnp.maximum(hcdf, 1e-300)) - jnp.log(t0)) * hcdf / jnp.maximum(dens, 1e-300)
        ok = (vn > lo) & (vn < hi) & jnp.isfinite(vn)
        return jnp.where(ok, vn, 0.5 * (lo + hi)), lo, hi

    v, lo, hi = jax.lax.fori_loop(0, n_iter, body, (v, lo, hi))
    v = jax.lax.stop_gradient(v)
    # final differentiable Newton step (implicit function theorem)
    mt = -sgn[..., None] * mean
    hcdf, dens = h_and_dens(v, w, mt, sd)
    step = (hcdf - target) / jnp.maximum(dens, 1e-300)
    width = jax.lax.stop_gradient(hi - lo) + 1e-12
    step = jnp.where(jnp.abs(step) <= width, step, 0.0 * step)
    v = v - step
    return -sgn * v


# ---------------------------------------------------------------------------------------------
# configuration and the Emulator object
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EmulatorConfig:
    """Fit settings of :func:`fit_emulator`.

    ``n_components``: mixture components K; ``n_knots``: interior B-spline knots (n_basis =
    n_knots + degree + 1); ``smooth``: weight of the second-difference penalty (Eilers & Marx
    1996) per coefficient sequence, relative to the mean negative log-likelihood per draw [nats];
    ``adam_steps``/``adam_lr``, ``lbfgs_steps``: optimiser budget; ``seed``: the jitter of the
    initial coefficients (fits are deterministic given it); ``sd_floor_dex``: smallest component
    width [dex].
    """

    n_components: int = 5
    n_knots: int = 4
    degree: int = 3
    smooth: float = 1e-3
    adam_steps: int = 1500
    adam_lr: float = 0.03
    lbfgs_steps: int = 100
    seed: int = 0
    sd_floor_dex: float = 1e-3

    def check(self) -> "EmulatorConfig":
        """Validate the settings (raises InputError naming the bad one)."""
        if int(self.n_components) < 1:
            raise InputError(f"n_components must be >= 1, got {self.n_components}")
        if int(self.n_knots) < 0:
            raise InputError(f"n_knots must be >= 0, got {self.n_knots}")
        if int(self.degree) < 1:
            raise InputError(f"degree must be >= 1, got {self.degree}")
        if not (self.smooth >= 0 and np.isfinite(self.smooth)):
            raise InputError(f"smooth must be finite and >= 0, got {self.smooth}")
        if int(self.adam_steps) < 1 or int(self.lbfgs_steps) < 0:
            raise InputError("adam_steps must be >= 1 and lbfgs_steps >= 0")
        if not (self.sd_floor_dex > 0):
            raise InputError(f"sd_floor_dex must be > 0 dex, got {self.sd_floor_dex}")
        return self


@dataclass(frozen=True, eq=False)
class Emulator:
    """Conditional density p(log10 mu | log10 M_HI) of one (source, lens model) (module docstring).

    Build with :func:`fit_emulator` or :meth:`load`. ``log_mhi`` arguments are log10 M_HI
    [Msun], ``log_mu`` arguments log10 mu_HI; densities are per dex of log10 mu.
    """

    coef_logit: np.ndarray
    coef_mean: np.ndarray
    coef_logsd: np.ndarray
    knots: np.ndarray
    degree: int
    mhi_lo: float
    mhi_hi: float
    y_loc: float
    y_scale: float
    sd_floor: float
    provenance: dict = field(default_factory=dict)
    fit_info: dict = field(default_factory=dict)

    def __post_init__(self):
        """Check the arrays' shapes and values when the emulator is built (InputError naming the field), so that
        a wrong one is refused here, not later as a NaN somewhere else."""
        msg = _emulator_problem(self)
        if msg:
            raise InputError(f"Emulator: {msg}")

    # ---- provenance ----
    @property
    def mhi_range(self) -> tuple[float, float]:
        """The fitted log10 M_HI range [log10 Msun]; parameters are held constant outside it."""
        return (float(self.mhi_lo), float(self.mhi_hi))

    @property
    def source(self) -> str:
        """Source name of the SimulationSet the emulator was fitted to."""
        return str(self.provenance.get("source", ""))

    @property
    def z_source(self) -> float:
        """Source redshift of the SimulationSet."""
        return float(self.provenance.get("z_source", float("nan")))

    @property
    def lens_model(self) -> str:
        """Lens-model name of the SimulationSet."""
        return str(self.provenance.get("lens_model", ""))

    @property
    def n_components(self) -> int:
        """Number of mixture components K."""
        return int(self.coef_logit.shape[1])

    @property
    def n_basis(self) -> int:
        """Number of B-spline basis functions."""
        return int(self.coef_logit.shape[0])

    def arrays(self) -> EmulatorArrays:
        """The emulator's numbers as :class:`EmulatorArrays` (for batched JAX code)."""
        f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
        return EmulatorArrays(f(self.coef_logit), f(self.coef_mean), f(self.coef_logsd), f(self.mhi_lo),
                              f(self.mhi_hi), f(self.y_loc), f(self.y_scale), f(self.sd_floor))

    # ---- density (jit-compiled kernels, cached per knot vector) ----
    def _kern(self):
        return _kernels(tuple(float(v) for v in self.knots), int(self.degree))

    def components(self, log_mhi):
        """(log weights, means [dex], widths [dex]) of the mixture at ``log_mhi``, shape ``log_mhi.shape + (K,)``."""
        return self._kern()["components"](self.arrays(), jnp.asarray(log_mhi, dtype=jnp.float64))

    def log_prob(self, log_mu, log_mhi):
        """log p(log10 mu | log10 M_HI) [log of 1/dex], broadcasting ``log_mu`` against ``log_mhi``."""
        return self._kern()["log_prob"](self.arrays(), jnp.asarray(log_mu, dtype=jnp.float64),
                                        jnp.asarray(log_mhi, dtype=jnp.float64))

    def cdf(self, log_mu, log_mhi):
        """P(log10 mu' <= log_mu | log10 M_HI), broadcasting ``log_mu`` against ``log_mhi``."""
        return self._kern()["cdf"](self.arrays(), jnp.asarray(log_mu, dtype=jnp.float64),
                                   jnp.asarray(log_mhi, dtype=jnp.float64))

    def quantiles(self, log_mhi, q):
        """Quantiles ``q`` (in (0, 1)) of log10 mu at ``log_mhi``, shape ``log_mhi.shape + q.shape``.

        Root finding on the mixture CDF (:func:`mixture_quantile`); differentiable in ``log_mhi``.
        """
        if not isinstance(q, jax.core.Tracer):
            qa = np.asarray(q, dtype=float)
            if np.any(qa <= 0) or np.any(qa >= 1):
                raise InputError("quantile levels q must lie strictly inside (0, 1)")
        return self._kern()["quantiles"](self.arrays(), jnp.asarray(log_mhi, dtype=jnp.float64),
                                         jnp.asarray(q, dtype=jnp.float64))

    def sample(self, key, log_mhi, n: int):
        """``n`` draws of log10 mu per element of ``log_mhi``, shape ``(n,) + log_mhi.shape`` (JAX key)."""
        return self._kern()["sample"](self.arrays(), key, jnp.asarray(log_mhi, dtype=jnp.float64), int(n))

    # ---- persistence ----
    def to_dict(self) -> dict:
        """A JSON-serialisable dict (format ``hilens-emulator`` v1) with its ``checksum``."""
        d = {
            "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "hilens_version": __version__,
            "model": {
                "kind": "bspline-gaussian-mixture", "degree": int(self.degree),
                "knots": [float(v) for v in self.knots], "mhi_range": list(self.mhi_range),
                "y_loc": float(self.y_loc), "y_scale": float(self.y_scale), "sd_floor_dex": float(self.sd_floor),
                "coef_logit": np.asarray(self.coef_logit).tolist(),
                "coef_mean": np.asarray(self.coef_mean).tolist(),
                "coef_logsd": np.asarray(self.coef_logsd).tolist(),
            },
            "provenance": _jsonable(self.provenance),
            "fit": _jsonable(self.fit_info),
        }
        d["checksum"] = _checksum(d)
        return d

    def save(self, path) -> Path:
        """Write the emulator as JSON (numbers, provenance, fit settings and loss) to ``path``."""
        from .outputs import write_text_atomic

        return write_text_atomic(Path(path), json.dumps(self.to_dict(), indent=1))   # never half-written

    @classmethod
    def from_dict(cls, d: dict, path=None) -> "Emulator":
        """Rebuild from :meth:`to_dict` output; raises FileFormatError (``path``) on a malformed dict."""
        where = path if path is not None else "<emulator dict>"
        if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
            raise FileFormatError(where, f"not a {FORMAT_NAME} file (missing 'format': '{FORMAT_NAME}')")
        if not isinstance(d.get("format_version"), int) or d["format_version"] != FORMAT_VERSION:
            raise FileFormatError(where, f"unsupported format_version {d.get('format_version')!r} "
                                         f"(this hilens reads {FORMAT_VERSION})")
        check_keys(where, None, d, _TOP_KEYS, required=("model",))
        if not isinstance(d["model"], dict):
            raise FileFormatError(where, "'model' must be an object")
        check_keys(where, "model", d["model"], _MODEL_KEYS, required=_MODEL_KEYS)
        for key in ("provenance", "fit"):
            if key in d and not isinstance(d[key], dict):
                raise FileFormatError(where, f"{key!r} must be an object")
        if d["model"]["kind"] != "bspline-gaussian-mixture":
            raise FileFormatError(where, f"model kind {d['model']['kind']!r} is not 'bspline-gaussian-mixture'")
        if "checksum" in d and d["checksum"] != _checksum(d):
            raise FileFormatError(where, "checksum mismatch: the file was changed after it was written (or is "
                                         "truncated); refit the emulator or restore the file")
        try:
            m = d["model"]
            cl = np.asarray(m["coef_logit"], dtype=float)
            cm = np.asarray(m["coef_mean"], dtype=float)
            cs = np.asarray(m["coef_logsd"], dtype=float)
            knots = np.asarray(m["knots"], dtype=float)
            degree = int(m["degree"])
            lo, hi = (float(v) for v in m["mhi_range"])
            emu = cls(cl, cm, cs, knots, degree, lo, hi, float(m["y_loc"]), float(m["y_scale"]),
                      float(m["sd_floor_dex"]), dict(d.get("provenance", {})), dict(d.get("fit", {})))
        except InputError as exc:
            raise FileFormatError(where, str(exc).removeprefix("Emulator: ")) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(where, f"malformed emulator: {exc!r}") from None
        return emu

    @classmethod
    def load(cls, path) -> "Emulator":
        """Read an emulator JSON written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileFormatError(path, "emulator file not found")
        try:
            d = json.loads(read_text(path, "an emulator JSON file (hilens emulate writes them)"))
        except json.JSONDecodeError as exc:
            raise FileFormatError(path, f"not valid JSON: {exc.msg}", line=exc.lineno) from None
        return cls.from_dict(d, path=path)


def _emulator_problem(e: "Emulator") -> str | None:
    """What is wrong with an Emulator's arrays and numbers (a sentence), or None; shared by the constructor and
    :meth:`Emulator.from_dict`."""
    try:
        cl, cm, cs = (np.asarray(a, dtype=float) for a in (e.coef_logit, e.coef_mean, e.coef_logsd))
        knots = np.asarray(e.knots, dtype=float)
        degree = int(e.degree)
        lo, hi = float(e.mhi_lo), float(e.mhi_hi)
        y_loc, y_scale, floor = float(e.y_loc), float(e.y_scale), float(e.sd_floor)
    except (TypeError, ValueError) as exc:
        return f"arrays and numbers expected: {exc}"
    if not (1 <= degree <= 5) or knots.ndim != 1 or np.any(np.diff(knots) < 0) or not np.all(np.isfinite(knots)):
        return f"knots must be a finite non-decreasing vector and degree in 1..5, got degree {degree}"
    nb = len(knots) - degree - 1
    if cl.ndim != 2 or cl.shape != cm.shape or cl.shape != cs.shape or cl.shape[0] != nb or cl.shape[1] < 1:
        return f"coefficient arrays must all be (n_basis={nb}, K); got {cl.shape}, {cm.shape}, {cs.shape}"
    for name, a in (("coef_logit", cl), ("coef_mean", cm), ("coef_logsd", cs)):
        if not np.all(np.isfinite(a)):
            return f"{name} has non-finite values"
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        return f"mhi_range must be finite and increasing, got {(lo, hi)}"
    for name, v in (("y_scale", y_scale), ("sd_floor_dex", floor)):
        if not (math.isfinite(v) and v > 0):
            return f"{name} must be finite and > 0, got {v!r}"
    if not math.isfinite(y_loc):
        return "y_loc must be finite"
    if not isinstance(e.provenance, dict) or not isinstance(e.fit_info, dict):
        return "provenance and fit_info must be dicts"
    return None


def check_emulator_redshift(where: str, emulators, z) -> None:
    """Refuse a source redshift ``z`` that differs (by > 1e-6) from the ``z_source`` its emulators were fitted at
    (their provenance); emulators without a recorded z_source are not checked. ``where`` starts the message
    (e.g. ``"table.csv:3: source 'A'"``). Shared by ``reconstruct`` and the population table."""
    z = float(z)
    for e in emulators:
        ze = e.z_source
        if math.isfinite(ze) and abs(z - ze) > 1e-6:
            lm = f" (lens model {e.lens_model!r})" if e.lens_model else ""
            raise InputError(f"{where}: z = {z:g} differs from the z_source = {ze:g} its emulator{lm} was fitted "
                             f"at (its provenance); the magnification depends on z: simulate and fit emulators at "
                             f"z = {z:g}, or correct the redshift")


#: the keys of an emulator file and of its "model" object (anything else is an error)
_TOP_KEYS = {"format", "format_version", "hilens_version", "model", "provenance", "fit", "checksum"}
_MODEL_KEYS = {"kind", "degree", "knots", "mhi_range", "y_loc", "y_scale", "sd_floor_dex", "coef_logit",
               "coef_mean", "coef_logsd"}


def _checksum(d: dict) -> str:
    """SHA-256 of the file's content without its checksum (canonical JSON: sorted keys; floats as repr,
    which JSON round-trips exactly)."""
    body = {k: v for k, v in d.items() if k != "checksum"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


@lru_cache(maxsize=16)
def _kernels(knots: tuple, degree: int) -> dict:
    """jit-compiled density kernels of emulators sharing one knot vector."""
    kn = np.asarray(knots)

    def components(arr, x):
        return mixture_components(arr, x, kn, degree)

    def log_prob(arr, y, x):
        y, x = jnp.broadcast_arrays(y, x)
        return mixture_log_prob(*components(arr, x), y)

    def cdf(arr, y, x):
        y, x = jnp.broadcast_arrays(y, x)
        return mixture_cdf(*components(arr, x), y)

    def quantiles(arr, x, q):
        lw, m, s = components(arr, x)
        xs, qs = x.shape, q.shape
        shp = xs + (1,) * len(qs) + lw.shape[-1:]
        zq = jnp.broadcast_to(jax.scipy.special.ndtri(q), xs + qs)
        return mixture_quantile(lw.reshape(shp), m.reshape(shp), s.reshape(shp), zq, n_iter=30)

    def sample(arr, key, x, n):
        lw, m, s = components(arr, x)
        k1, k2 = jax.random.split(key)
        shape = (n,) + x.shape
        comp = jax.random.categorical(k1, lw, axis=-1, shape=shape)
        mm = jnp.take_along_axis(jnp.broadcast_to(m, shape + m.shape[-1:]), comp[..., None], axis=-1)[..., 0]
        ss = jnp.take_along_axis(jnp.broadcast_to(s, shape + s.shape[-1:]), comp[..., None], axis=-1)[..., 0]
        return mm + ss * jax.random.normal(k2, shape)

    return {"components": jax.jit(components), "log_prob": jax.jit(log_prob), "cdf": jax.jit(cdf),
            "quantiles": jax.jit(quantiles), "sample": jax.jit(sample, static_argnums=3)}


def load_emulator(path) -> Emulator:
    """Read an emulator JSON (see :meth:`Emulator.save`)."""
    return Emulator.load(path)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


# ---------------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------------

def _second_diff_penalty(c):
    d2 = c[2:] - 2.0 * c[1:-1] + c[:-2]
    return jnp.sum(d2 * d2)


def _init_coefs(t, ys, basis, n_comp, n_basis, key):
    """Initial coefficients: component means follow binned conditional quantiles (least squares)."""
    n_bins = max(2 * n_basis, 8)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    centres, qs, sds = [], [], []
    levels = (np.arange(n_comp) + 0.5) / n_comp
    for i in range(n_bins):
        m = (t >= edges[i]) & (t <= edges[i + 1])
        if np.count_nonzero(m) < 10:
            continue
        centres.append(0.5 * (edges[i] + edges[i + 1]))
        qs.append(np.quantile(ys[m], levels))
        sds.append(np.std(ys[m]))
    if len(centres) < 2:
        centres, qs, sds = [0.5], [np.quantile(ys, levels)], [np.std(ys)]
    bc = np.asarray(bspline_basis(np.asarray(centres), basis["knots"], basis["degree"]))
    qs = np.asarray(qs)
    lam = 1e-3
    a = bc.T @ bc + lam * np.eye(n_basis)
    coef_mean = np.linalg.solve(a, bc.T @ qs)  # (B, K)
    sd0 = max(float(np.median(sds)), 1e-2)
    coef_logsd = np.full((n_basis, n_comp), np.log(0.6 * sd0 / max(1.0, math.sqrt(n_comp) / 1.5)))
    jit_ = 0.01 * np.asarray(jax.random.normal(key, (3, n_basis, n_comp)))
    return {"logit": jit_[0], "mean": coef_mean + jit_[1], "logsd": coef_logsd + jit_[2]}


def _nll(p, consts):
    """Mean negative log-likelihood per draw [nats] of log10 mu (density per dex; Bishop 1994 Eq. 29)."""
    basis, ys, floor_std, log_y_scale, _ = consts
    logit = basis @ p["logit"]
    mean = basis @ p["mean"]
    sd = floor_std + jnp.exp(basis @ p["logsd"])
    lw = jax.nn.log_softmax(logit, axis=-1)
    return -jnp.mean(mixture_log_prob(lw, mean, sd, ys)) + log_y_scale


def _loss(p, consts):
    """NLL + P-spline second-difference penalty (Eilers & Marx 1996 Eq. 6) + a tiny logit gauge fix."""
    pen = sum(_second_diff_penalty(p[k]) for k in ("logit", "mean", "logsd"))
    return _nll(p, consts) + consts[4] * pen + 1e-6 * jnp.sum(p["logit"] ** 2)


@lru_cache(maxsize=8)
def _fit_functions(adam_steps: int, adam_lr: float, lbfgs_steps: int):
    """Compiled Adam and L-BFGS loops (cached: refits with the same settings do not recompile)."""
    adam = optax.adam(adam_lr)

    @jax.jit
    def run_adam(p, consts):
        st = adam.init(p)

        def step(carry, _):
            p, st = carry
            val, g = jax.value_and_grad(_loss)(p, consts)
            upd, st = adam.update(g, st, p)
            return (optax.apply_updates(p, upd), st), val

        (p, _), vals = jax.lax.scan(step, (p, st), None, length=adam_steps)
        return p, vals

    run_lbfgs = None
    if lbfgs_steps > 0:
        lb = optax.lbfgs()

        def _run_lbfgs(p, consts):
            f = partial(_loss, consts=consts)
            vg = optax.value_and_grad_from_state(f)
            st = lb.init(p)

            def step(carry, _):
                p, st = carry
                val, g = vg(p, state=st)
                upd, st = lb.update(g, st, p, value=val, grad=g, value_fn=f)
                return (optax.apply_updates(p, upd), st), val

            (p, _), _ = jax.lax.scan(step, (p, st), None, length=lbfgs_steps)
            return p

        run_lbfgs = jax.jit(_run_lbfgs)

    return run_adam, run_lbfgs, jax.jit(_loss), jax.jit(_nll)


#: fit_emulator needs at least this many draws per mixture component (300 for the default 5)
MIN_DRAWS_PER_COMPONENT = 60


def min_simulated_draws(holdout: float = 0.2, n_components: int | None = None) -> int:
    """The fewest draws to simulate so that, after ``holdout`` of them are held out for the validation, the fit
    keeps ``MIN_DRAWS_PER_COMPONENT`` per component (default components: :class:`EmulatorConfig`'s): 375 for
    the defaults. Lets callers refuse a too-small ``--draws``/``--n`` before anything is traced."""
    k = int(n_components if n_components is not None else EmulatorConfig().n_components)
    need = MIN_DRAWS_PER_COMPONENT * k
    n = int(math.ceil(need / (1.0 - float(holdout))))
    while int(round(n * (1.0 - float(holdout)))) < need:
        n += 1
    return n


def fit_emulator(simsets, config: EmulatorConfig | None = None, **overrides) -> Emulator:
    """Fit p(log10 mu | log10 M_HI) to a SimulationSet (Dataset, path, or list of chunks of one).

    Maximum likelihood of the conditional Gaussian mixture (module docstring; Bishop 1994 Eq. 29)
    with the P-spline penalty (Eilers & Marx 1996 Eq. 6): Adam (Kingma & Ba 2015) then L-BFGS
    (Nocedal & Wright 2006, Alg. 7.5, via optax). Deterministic given ``config.seed``.
    ``overrides`` replace fields of ``config``. The SimulationSet should be drawn with a uniform
    log10 M_HI prior (METHOD.md "Per-source simulation ensembles"); other designs only warn,
    since the conditional likelihood does not depend on the mass design.
    """
    cfg = dataclasses.replace(config or EmulatorConfig(), **overrides).check()
    ds = open_simsets(simsets)
    x = np.asarray(ds["log_mhi"].values, dtype=float)
    y = np.log10(np.asarray(ds["mu"].values, dtype=float))
    n = x.size
    k_comp = int(cfg.n_components)
    if n < MIN_DRAWS_PER_COMPONENT * k_comp:
        raise InputError(f"fit_emulator: {n} draws are too few for {k_comp} components "
                         f"(need >= {MIN_DRAWS_PER_COMPONENT * k_comp})")
    try:
        kind, vals = parse_prior_attr(str(ds.attrs["prior"]))
    except InputError:
        kind, vals = "unknown", ()
    if kind == "uniform" and len(vals) == 2:
        lo, hi = float(vals[0]), float(vals[1])
        if x.min() < lo - 1e-9 or x.max() > hi + 1e-9:
            raise InputError(f"fit_emulator: draws span log_mhi [{x.min():.3f}, {x.max():.3f}] outside the "
                             f"stated prior {ds.attrs['prior']!r}")
    else:
        lo, hi = float(x.min()), float(x.max())
        warnings.warn(EmulatorWarning(
            f"SimulationSet prior is {ds.attrs['prior']!r}, not 'uniform:lo,hi': the emulator is fitted over the "
            f"draws' range [{lo:.3f}, {hi:.3f}] and is poorly constrained where draws are sparse"))
    if not hi > lo:
        raise InputError("fit_emulator: the draws must span a range of log_mhi")
    knots = clamped_knots(int(cfg.n_knots), int(cfg.degree))
    n_basis = len(knots) - int(cfg.degree) - 1
    y_loc = float(np.median(y))
    y_scale = float(np.std(y)) or 1.0
    ys = (y - y_loc) / y_scale
    t = (x - lo) / (hi - lo)
    basis_np = np.asarray(bspline_basis(t, knots, int(cfg.degree)))  # (N, B)
    key = hrandom.key(int(cfg.seed))
    p0 = _init_coefs(t, ys, {"knots": knots, "degree": int(cfg.degree)}, k_comp, n_basis, key)
    p0 = jax.tree_util.tree_map(jnp.asarray, p0)
    basis = jnp.asarray(basis_np)
    ysj = jnp.asarray(ys)
    consts = (basis, ysj, jnp.asarray(float(cfg.sd_floor_dex) / y_scale), jnp.asarray(math.log(y_scale)),
              jnp.asarray(float(cfg.smooth)))
    run_adam, run_lbfgs, loss_fn, nll_fn = _fit_functions(int(cfg.adam_steps), float(cfg.adam_lr), int(cfg.lbfgs_steps))
    p_adam, adam_trace = run_adam(p0, consts)
    loss_adam = float(loss_fn(p_adam, consts))
    p_best, loss_best, used_lbfgs = p_adam, loss_adam, False
    if run_lbfgs is not None:
        p_lb = run_lbfgs(p_adam, consts)
        loss_lb = float(loss_fn(p_lb, consts))
        finite = all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree_util.tree_leaves(p_lb))
        if finite and np.isfinite(loss_lb) and loss_lb <= loss_adam:
            p_best, loss_best, used_lbfgs = p_lb, loss_lb, True
    if not np.isfinite(loss_best):
        raise InputError("fit_emulator: the fit diverged (non-finite loss); check the SimulationSet for outliers")
    nll_best = float(nll_fn(p_best, consts))
    prov = {k: _jsonable(v) for k, v in ds.attrs.items()}
    prov["n_draws"] = int(n)
    prov["log_mhi_data_range"] = [float(x.min()), float(x.max())]
    fit_info = {
        "config": dataclasses.asdict(cfg), "loss": loss_best, "nll_per_draw_nats": nll_best,
        "loss_after_adam": loss_adam, "used_lbfgs": used_lbfgs,
        "adam_first_last": [float(adam_trace[0]), float(adam_trace[-1])],
        "fitted_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "hilens_version": __version__,
    }
    log.info("emulator fit %s/%s: %d draws, loss %.5f (NLL %.5f nats/draw)", prov.get("source"),
             prov.get("lens_model"), n, loss_best, nll_best)
    return Emulator(np.asarray(p_best["logit"]), np.asarray(p_best["mean"]), np.asarray(p_best["logsd"]), knots,
                    int(cfg.degree), lo, hi, y_loc, y_scale, float(cfg.sd_floor_dex), prov, fit_info)


# ---------------------------------------------------------------------------------------------
# validation and bands
# ---------------------------------------------------------------------------------------------

@dataclass
class EmulatorValidation:
    """Per-mass-bin checks of an emulator on held-out draws (:func:`validate_emulator`).

    ``bin_edges`` [log10 Msun] (n_bins + 1); ``n`` draws per bin; ``ks_stat``, ``ks_pvalue``:
    Kolmogorov-Smirnov test of the PIT values F(log mu_i | log M_i) against U(0, 1);
    ``q_levels``; ``q_model`` / ``q_empirical``: quantiles of log10 mu in each bin [dex]
    (model: of the bin's mixture of conditionals); ``q_abs_diff`` [dex]; ``q_mc_error`` [dex]:
    the 1-sigma sampling error of the empirical quantile, sqrt(q(1-q)/n)/p(q).
    """

    bin_edges: np.ndarray
    n: np.ndarray
    ks_stat: np.ndarray
    ks_pvalue: np.ndarray
    q_levels: np.ndarray
    q_model: np.ndarray
    q_empirical: np.ndarray
    q_abs_diff: np.ndarray
    q_mc_error: np.ndarray
    pit: list = field(repr=False, default_factory=list)

    @property
    def max_abs_diff(self) -> float:
        """Largest quantile difference over bins and levels [dex]."""
        return float(np.max(self.q_abs_diff))

    def passed(self, tol_dex: float = 0.02, p_min: float = 0.01) -> bool:
        """True when every bin has KS p >= ``p_min`` and every quantile difference <= ``tol_dex`` [dex]
        (the issue-5 acceptance: KS p > 0.01 in each of 5 bins, quantiles within 0.02 dex)."""
        return bool(np.all(self.ks_pvalue >= p_min) and np.all(self.q_abs_diff <= tol_dex))

    def table(self) -> str:
        """A plain-text table (one line per bin)."""
        lv = " ".join(f"|dq{int(round(100 * q))}|" for q in self.q_levels)
        lines = [f"{'bin [log10 Msun]':>18} {'n':>6} {'KS p':>7}  {lv}  [dex]  (MC 1-sigma)"]
        for i in range(len(self.n)):
            dq = " ".join(f"{v:7.4f}" for v in self.q_abs_diff[i])
            mc = " ".join(f"{v:.4f}" for v in self.q_mc_error[i])
            lines.append(f"{self.bin_edges[i]:8.3f}-{self.bin_edges[i + 1]:<8.3f} {self.n[i]:6d} "
                         f"{self.ks_pvalue[i]:7.3f}  {dq}  ({mc})")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Plain dict (lists) for JSON output."""
        return {k: _jsonable(getattr(self, k)) for k in
                ("bin_edges", "n", "ks_stat", "ks_pvalue", "q_levels", "q_model", "q_empirical", "q_abs_diff",
                 "q_mc_error")}


def _bin_mixture_quantile(lw, m, s, levels):
    """Quantiles of a bin's mixture of conditionals, mean_i F(y | x_i) = q, by bisection (NumPy).

    ``lw``, ``m``, ``s``: (n, K) component log-weights, means and widths of the n draws in the bin.
    Returns the quantiles [dex] and the bin-mixture density there [1/dex].
    """
    from scipy.special import ndtr as _ndtr
    w = np.exp(lw)
    lo = np.full(len(levels), float(np.min(m - 10 * s)))
    hi = np.full(len(levels), float(np.max(m + 10 * s)))
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        f = np.sum(w[None] * _ndtr((mid[:, None, None] - m[None]) / s[None]), axis=-1).mean(axis=-1)
        lo = np.where(f < levels, mid, lo)
        hi = np.where(f >= levels, mid, hi)
    q = 0.5 * (lo + hi)
    u = (q[:, None, None] - m[None]) / s[None]
    dens = np.sum(w[None] * np.exp(-0.5 * u * u) / (s[None] * math.sqrt(2 * math.pi)), axis=-1).mean(axis=-1)
    return q, dens


#: fewest held-out draws per mass bin for which the KS test and the quantile comparison mean anything
MIN_DRAWS_PER_BIN = 10


def validate_emulator(emu: Emulator, heldout_ds, n_bins: int = 5, q_levels=(0.16, 0.5, 0.84),
                      figure=None) -> EmulatorValidation:
    """Check ``emu`` against held-out draws (a SimulationSet, path or chunks) in ``n_bins`` mass bins.

    In each equal-width log10 M_HI bin: the PIT values u_i = F(log10 mu_i | log10 M_HI,i) must be
    U(0, 1) for a calibrated conditional density (Dawid 1984, J. R. Stat. Soc. A 147, 278;
    Gneiting et al. 2007, JRSS B 69, 243, Sec. 3.1), tested by Kolmogorov-Smirnov
    (``scipy.stats.kstest``); and the 16/50/84 % quantiles of log10 mu compared with the
    empirical ones [dex] (target <= 0.02 dex). ``figure``: a path for a PIT-histogram PNG.
    A bin with fewer than :data:`MIN_DRAWS_PER_BIN` draws is an :class:`InputError` (not a NaN row).
    """
    from scipy import stats

    ds = open_simsets(heldout_ds)
    if ds.attrs.get("source") != emu.source or ds.attrs.get("lens_model") != emu.lens_model:
        warnings.warn(EmulatorWarning(
            f"validating emulator for {emu.source}/{emu.lens_model} on draws of "
            f"{ds.attrs.get('source')}/{ds.attrs.get('lens_model')}"))
    x = np.asarray(ds["log_mhi"].values, dtype=float)
    y = np.log10(np.asarray(ds["mu"].values, dtype=float))
    n_bins = int(n_bins)
    if n_bins < 1:
        raise InputError(f"n_bins must be >= 1, got {n_bins}")
    lo = max(float(x.min()), emu.mhi_range[0])
    hi = min(float(x.max()), emu.mhi_range[1])
    if not hi > lo:
        raise InputError(f"held-out draws span [{x.min():.3f}, {x.max():.3f}], outside the emulator range "
                         f"{emu.mhi_range}")
    edges = np.linspace(lo, hi, n_bins + 1)
    counts = np.histogram(x[(x >= lo) & (x <= hi)], bins=edges)[0]
    if np.any(counts < MIN_DRAWS_PER_BIN):
        k = int(np.argmin(counts))
        fit_bins = max(1, int(np.count_nonzero((x >= lo) & (x <= hi)) // (2 * MIN_DRAWS_PER_BIN)))
        raise InputError(
            f"validation needs >= {MIN_DRAWS_PER_BIN} held-out draws in every one of the {n_bins} mass bins; bin "
            f"{edges[k]:.3f}-{edges[k + 1]:.3f} holds {int(counts[k])} (counts per bin: "
            f"{', '.join(str(int(c)) for c in counts)}): give more held-out draws or fewer bins "
            f"(n_bins / --bins, e.g. {min(fit_bins, n_bins - 1) if n_bins > 1 else 1})")
    levels = np.asarray(q_levels, dtype=float)
    lw_all, m_all, s_all = (np.asarray(a) for a in emu.components(jnp.asarray(x)))
    pit_all = np.asarray(mixture_cdf(jnp.asarray(lw_all), jnp.asarray(m_all), jnp.asarray(s_all), jnp.asarray(y)))
    res = {k: [] for k in ("n", "ks_stat", "ks_pvalue", "q_model", "q_emp", "q_mc")}
    pits = []
    for i in range(n_bins):
        m = (x >= edges[i]) & ((x < edges[i + 1]) if i < n_bins - 1 else (x <= edges[i + 1]))
        nb = int(np.count_nonzero(m))
        res["n"].append(nb)
        u = pit_all[m]
        pits.append(u)
        ks = stats.kstest(u, "uniform")
        res["ks_stat"].append(float(ks.statistic))
        res["ks_pvalue"].append(float(ks.pvalue))
        qm, dens = _bin_mixture_quantile(lw_all[m], m_all[m], s_all[m], levels)
        res["q_model"].append(qm)
        res["q_emp"].append(np.quantile(y[m], levels))
        res["q_mc"].append(np.sqrt(levels * (1 - levels) / nb) / dens)
    qm = np.asarray(res["q_model"])
    qe = np.asarray(res["q_emp"])
    out = EmulatorValidation(edges, np.asarray(res["n"]), np.asarray(res["ks_stat"]), np.asarray(res["ks_pvalue"]),
                             levels, qm, qe, np.abs(qm - qe), np.asarray(res["q_mc"]), pits)
    if figure is not None:
        plot_pit(out, figure, title=f"{emu.source} / {emu.lens_model}")
    return out


def plot_pit(validation: EmulatorValidation, path, title: str = "") -> Path:
    """Write a PIT histogram per mass bin (matplotlib Agg) to ``path``; a flat histogram means calibrated."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nb = len(validation.n)
    fig, axes = plt.subplots(1, nb, figsize=(2.6 * nb, 2.6), sharey=True, squeeze=False)
    for i, ax in enumerate(axes[0]):
        u = validation.pit[i] if i < len(validation.pit) else np.array([])
        nbins = 20
        if u.size:
            ax.hist(u, bins=nbins, range=(0, 1), density=True, color="C0", alpha=0.8)
            band = 2 * math.sqrt(nbins / u.size)
            ax.axhspan(1 - band, 1 + band, color="0.8", zorder=0)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xlabel("PIT")
        ax.set_title(f"[{validation.bin_edges[i]:.2f}, {validation.bin_edges[i + 1]:.2f}]\n"
                     f"KS p={validation.ks_pvalue[i]:.2f}", fontsize=8)
    axes[0][0].set_ylabel("density")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def mu_of_mhi_bands(emu: Emulator, grid) -> dict:
    """Median and 68/95 % bands of mu_HI versus log10 M_HI on ``grid`` [log10 Msun] (for figures).

    Returns a dict of arrays (same length as ``grid``): ``log_mhi``, ``mu_median``, ``mu_lo68``,
    ``mu_hi68``, ``mu_lo95``, ``mu_hi95`` (linear magnification; quantiles 50, 16/84, 2.5/97.5 %
    of the emulated p(log10 mu | log10 M_HI), METHOD.md "Per-source simulation ensembles").
    """
    g = np.atleast_1d(np.asarray(grid, dtype=float))
    q = np.asarray(emu.quantiles(jnp.asarray(g), jnp.asarray([0.5, 0.16, 0.84, 0.025, 0.975])))
    mu = 10.0 ** q
    return {"log_mhi": g, "mu_median": mu[:, 0], "mu_lo68": mu[:, 1], "mu_hi68": mu[:, 2],
            "mu_lo95": mu[:, 3], "mu_hi95": mu[:, 4]}
