"""Fitting an emulator to a SimulationSet: :func:`fit_emulator` (maximum likelihood with a second-difference
P-spline penalty, Adam then L-BFGS through optax; the model in :mod:`hilens_infer.emulator`) and the smallest
ensembles it accepts (:data:`MIN_DRAWS_PER_COMPONENT`, :func:`min_simulated_draws`).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import logging
import math
import warnings
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import random as hrandom
from .._version import __version__
from ..errors import EmulatorWarning, InputError
from ..simset import open_simsets, parse_prior_attr
from .basis import bspline_basis, clamped_knots
from .io import jsonable
from .mixture import mixture_log_prob
from .model import Emulator, EmulatorConfig

log = logging.getLogger(__name__)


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
    prov = {k: jsonable(v) for k, v in ds.attrs.items()}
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
