"""The emulator of p(log10 mu_HI | log10 M_HI) for one (source, lens model): :class:`EmulatorConfig` (fit
settings), :class:`Emulator` (the fitted model, its density kernels and its JSON file), :class:`EmulatorArrays`
(its numbers for batched JAX code), :func:`load_emulator`, :func:`check_emulator_redshift` and
:func:`mu_of_mhi_bands`. The model is described in :mod:`hilens_infer.emulator`.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._version import __version__
from ..errors import FileFormatError, InputError, read_text
from ..jaxcache import stored_kernel
from ..outputs import write_text_atomic
from ..schema import check_keys
from .io import FORMAT_NAME, FORMAT_VERSION, MODEL_KEYS, TOP_KEYS, checksum, jsonable
from .mixture import mixture_cdf, mixture_components, mixture_log_prob, mixture_quantile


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
        """(log weights, means [dex], widths [dex]) of the mixture at ``log_mhi``, shape ``log_mhi.shape + (K,)``
        (:func:`compiled_components`)."""
        return compiled_components(self.arrays(), log_mhi, self.knots, self.degree)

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
            "provenance": jsonable(self.provenance),
            "fit": jsonable(self.fit_info),
        }
        d["checksum"] = checksum(d)
        return d

    def save(self, path) -> Path:
        """Write the emulator as JSON (numbers, provenance, fit settings and loss) to ``path``."""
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
        check_keys(where, None, d, TOP_KEYS, required=("model",))
        if not isinstance(d["model"], dict):
            raise FileFormatError(where, "'model' must be an object")
        check_keys(where, "model", d["model"], MODEL_KEYS, required=MODEL_KEYS)
        for key in ("provenance", "fit"):
            if key in d and not isinstance(d[key], dict):
                raise FileFormatError(where, f"{key!r} must be an object")
        if d["model"]["kind"] != "bspline-gaussian-mixture":
            raise FileFormatError(where, f"model kind {d['model']['kind']!r} is not 'bspline-gaussian-mixture'")
        if "checksum" in d and d["checksum"] != checksum(d):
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


def compiled_components(arr, log_mhi, knots, degree: int):
    """:func:`~.mixture.mixture_components` of the arrays ``arr`` at ``log_mhi`` [log10 Msun] through one compiled
    kernel per knot vector and degree (called eagerly, each of its operations would compile a kernel of its own),
    kept as a stored executable per argument shape (``jaxcache.stored_kernel``: a later process loads it instead of
    tracing the B-spline recursion again, ~0.2 s): (log weights, means [dex], widths [dex]), shape
    ``broadcast + (K,)``."""
    kn = tuple(float(v) for v in knots)
    args = (jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.float64), arr),
            jnp.asarray(log_mhi, dtype=jnp.float64))
    jitted = _kernels(kn, int(degree))["components"]
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(args)):
        return jitted(*args)  # inside a trace: part of the caller's program
    return stored_kernel("emulator-components", jitted, *args, key={"knots": kn, "degree": int(degree)})(*args)


def load_emulator(path) -> Emulator:
    """Read an emulator JSON (see :meth:`Emulator.save`)."""
    return Emulator.load(path)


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
