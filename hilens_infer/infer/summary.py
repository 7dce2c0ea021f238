"""Diagnostics, summaries and I/O of posteriors: :func:`check_convergence` (r_hat, ESS, divergences; a
:class:`~hilens_infer.errors.ConvergenceWarning`), :func:`summarize` (medians, intervals, lens-model
probabilities) and netCDF :func:`save_posterior` / :func:`load_posterior`. Works on ArviZ InferenceData only; the
corner plot is :func:`hilens_infer.plots.infer.plot_corner`.
"""
from __future__ import annotations

import importlib.util
import logging
import os
import warnings
from pathlib import Path

import numpy as np

from ..errors import ConvergenceWarning
from ..outputs import check_output_file

log = logging.getLogger(__name__)


def divergences(idata) -> np.ndarray:
    """NUTS's divergent-transition flags (chain, draw[, source]) of a posterior; all False for independent draws
    (the quadrature engine: no Markov chain, so nothing can diverge), which carry no ``diverging`` stat."""
    st = getattr(idata, "sample_stats", None)
    if st is not None and "diverging" in st:
        return np.asarray(st["diverging"].values)
    return np.zeros(tuple(idata.posterior.sizes[d] for d in ("chain", "draw", "source")), dtype=bool)


def check_convergence(idata, rhat_max: float = 1.01, ess_min: float = 400.0, var_names=("log_mhi", "log_mu")) -> dict:
    """Warn (:class:`ConvergenceWarning` + logging) when r_hat > ``rhat_max``, bulk or tail ESS <
    ``ess_min`` (Vehtari et al. 2021, Bayesian Analysis 16, 667, Sec. 4-5) or any divergence. With one chain
    r_hat is undefined (NaN) and not a criterion; the ESS and divergences still are.

    Returns per-source ``{"r_hat", "ess_bulk", "ess_tail", "n_divergent", "ok"}`` lists.
    """
    import arviz as az

    post = idata.posterior[list(var_names)]
    rhat = az.rhat(post)
    ess_b = az.ess(post, method="bulk")
    ess_t = az.ess(post, method="tail")
    src = list(idata.posterior["source"].values)
    div = divergences(idata)
    out = {"source": src, "r_hat": [], "ess_bulk": [], "ess_tail": [], "n_divergent": [], "ok": []}
    problems = []
    for i, s in enumerate(src):
        r = max(float(rhat[v].values[i]) for v in var_names)
        eb = min(float(ess_b[v].values[i]) for v in var_names)
        et = min(float(ess_t[v].values[i]) for v in var_names)
        nd = int(div[..., i].sum()) if div.ndim == 3 else int(div.sum())
        one_chain = int(idata.posterior.sizes.get("chain", 1)) < 2   # r_hat needs >= 2 chains: not a criterion
        ok = (one_chain or r <= rhat_max) and (eb >= ess_min) and (et >= ess_min) and nd == 0
        for k, v in (("r_hat", r), ("ess_bulk", eb), ("ess_tail", et), ("n_divergent", nd), ("ok", ok)):
            out[k].append(v)
        if not ok:
            rh = "r_hat n/a (one chain)" if one_chain else f"r_hat={r:.4f} (max {rhat_max})"
            problems.append(f"{s}: {rh}, ESS bulk={eb:.0f} tail={et:.0f} (min "
                            f"{ess_min:.0f}), divergences={nd}")
    if problems:
        head = f"NUTS convergence problems in {len(problems)} of {len(src)} source(s); do not trust these posteriors " \
               "before rerunning with more warmup/samples or a higher target_accept_prob:\n  "
        msg = head + "\n  ".join(problems[:20]) + ("\n  ..." if len(problems) > 20 else "")
        warnings.warn(ConvergenceWarning(msg), stacklevel=2)
        log.warning(msg)
    return out


def summarize(idata) -> list[dict]:
    """Per-source summary: posterior median and 68/95 % intervals of log10 M_HI [log10 Msun] and mu_HI,
    and the posterior probability of each lens model (mean responsibility over the posterior draws).

    Keys: ``source``, ``log_mhi_median``, ``log_mhi_lo68``, ``log_mhi_hi68``, ``log_mhi_lo95``,
    ``log_mhi_hi95``, ``mu_median``, ``mu_lo68``, ``mu_hi68``, ``mu_lo95``, ``mu_hi95``,
    ``model_probabilities`` {lens model: p}, ``r_hat``, ``ess_bulk``, ``n_divergent``.
    """
    import arviz as az

    post = idata.posterior
    x = np.asarray(post["log_mhi"].values)
    mu = np.asarray(post["mu_hi"].values)
    resp = np.asarray(post["model_resp"].values)
    lms = [str(v) for v in post["lens_model"].values]
    rhat = az.rhat(post[["log_mhi"]])["log_mhi"].values
    essb = az.ess(post[["log_mhi"]], method="bulk")["log_mhi"].values
    div = divergences(idata)
    out = []
    qs = [50, 16, 84, 2.5, 97.5]
    for i, s in enumerate(post["source"].values):
        qx = np.percentile(x[..., i].ravel(), qs)
        qm = np.percentile(mu[..., i].ravel(), qs)
        p = resp[..., i, :].reshape(-1, resp.shape[-1]).mean(axis=0)
        out.append({
            "source": str(s), "log_mhi_median": float(qx[0]), "log_mhi_lo68": float(qx[1]),
            "log_mhi_hi68": float(qx[2]), "log_mhi_lo95": float(qx[3]), "log_mhi_hi95": float(qx[4]),
            "mu_median": float(qm[0]), "mu_lo68": float(qm[1]), "mu_hi68": float(qm[2]),
            "mu_lo95": float(qm[3]), "mu_hi95": float(qm[4]),
            "model_probabilities": {lm: float(v) for lm, v in zip(lms, p)},
            "r_hat": float(rhat[i]), "ess_bulk": float(essb[i]),
            "n_divergent": int(div[..., i].sum()) if div.ndim == 3 else int(div.sum()),
        })
    return out


def _nc_engine() -> str:
    if importlib.util.find_spec("netCDF4") is not None:
        return "netcdf4"
    return "h5netcdf"


def save_posterior(idata, path) -> Path:
    """Write the InferenceData (all groups) to the netCDF-4 file ``path`` (atomically: temp file + rename;
    the folder is created if needed). Read it back with :func:`load_posterior` or ``az.from_netcdf(path)``."""
    path = check_output_file(path, "posterior path")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        idata.to_netcdf(str(tmp), engine=_nc_engine())
        os.replace(tmp, path)                       # atomic: never a half-written posterior
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_posterior(path):
    """Read an InferenceData written by :func:`save_posterior`."""
    import arviz as az

    return az.from_netcdf(str(path), engine=_nc_engine())

