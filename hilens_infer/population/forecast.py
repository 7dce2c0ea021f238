"""Forecast: how many targets and hours pin the relation down (:func:`forecast`, ``hilens population forecast``).

For a target list (a population table: each target's emulators, redshift and stellar-mass columns; its flux
columns are ignored) and a set of total observing times, the hours are split equally over the targets (a
MeerKAT track per target: sigma_int from :func:`~.simulate.noise_for_hours`, ∝ (H / N)^-1/2), fluxes are
simulated from an assumed relation (default: the hyperprior means) through the model's generative story
(:func:`~.simulate.mock_sample`, magnifications from the targets' emulators), fitted, and the 68 % widths of
alpha, beta and sigma are averaged over ``n_repeats`` mock realisations; the same for the first N targets of the
list (``target_counts``). Non-detections below ``limit_nsigma`` are published as limits.
"""
from __future__ import annotations

import time

import numpy as np

from .. import random as hrandom
from ..errors import InputError
from .fit import POP_PARAMS, population_data, run_nuts, tables_for
from .model import Hyperpriors, check_relation
from .simulate import mock_sample, noise_for_hours
from .table import PopulationSample


def forecast(targets: PopulationSample, hours, *, target_counts=None, relation=None, band: str = "uhf",
             hyper: Hyperpriors | None = None, n_repeats: int = 4, limit_nsigma: float | None = 3.0, seed: int = 0,
             num_warmup: int = 300, num_samples: int = 300, num_chains: int = 1) -> dict:
    """Expected 68 % widths of alpha, beta, sigma versus total hours and number of targets (module docstring).

    ``hours``: total hours (list); ``target_counts``: numbers of targets (the first N of the list; default all).
    Returns ``rows``: one dict per (n_targets, hours) with ``hours_per_target``, ``sigma_jyhz_median`` [Jy Hz],
    ``detected_fraction`` and ``{param}_width68`` (mean over repeats) and ``{param}_width68_sd``; and ``relation``.
    """
    hyper = hyper or Hyperpriors()
    rel = check_relation(relation) if relation is not None else (hyper.alpha_mean, hyper.beta_mean, 0.3)
    if int(n_repeats) < 1:
        raise InputError(f"n_repeats (the CLI's --repeats) must be >= 1, got {n_repeats}")
    hrs = [float(h) for h in np.atleast_1d(hours)]
    counts = [targets.n] if target_counts is None else [int(n) for n in target_counts]
    if any(not (0 < h < float('inf')) for h in hrs) or any(not 1 <= n <= targets.n for n in counts):
        raise InputError(f"hours must be > 0 and target counts in 1..{targets.n}; got {hrs}, {counts}")
    m, _ = targets.mstar_prior()
    rows = []
    t0 = time.perf_counter()
    for n in counts:
        sub = targets.subset(np.arange(n))
        for h in hrs:
            sg = noise_for_hours(h / n, sub.z, band)
            datas, det = [], []
            for r in range(int(n_repeats)):
                s = mock_sample(hrandom.key(int(seed) * 1000 + r), sub.emulators, sub.z, rel,
                                weights=sub.weights, hyper=hyper, mstar_obs=m[:n], sigma_jyhz=sg,
                                mu_im=sub.mu_im, err_log_mstar=float(np.median(sub.err_log_mstar_im)),
                                err_mu_frac=float(np.median(sub.err_mu_im / sub.mu_im)), limit_nsigma=limit_nsigma)
                datas.append(population_data(s, tables_for(s)))
                det.append(1.0 - s.upper_limit.mean())
            out = run_nuts(datas, hyper, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                           seed=int(seed) + n)
            row = {"n_targets": n, "hours_total": h, "hours_per_target": h / n,
                   "sigma_jyhz_median": float(np.median(sg)), "detected_fraction": float(np.mean(det))}
            for k in POP_PARAMS:
                d = out["sites"][k].reshape(len(datas), -1)
                w = np.percentile(d, 84, axis=1) - np.percentile(d, 16, axis=1)
                row[f"{k}_width68"] = float(w.mean())
                row[f"{k}_width68_sd"] = float(w.std(ddof=1)) if w.size > 1 else float("nan")
            rows.append(row)
    return {"rows": rows, "relation": rel, "band": band, "time_s": time.perf_counter() - t0}

