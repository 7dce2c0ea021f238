"""The bias experiment (METHOD.md "Validation experiments"): one fixed true log10 M_HI (hence mu_HI and S_HI)
observed many times with sigma_S = S_HI / snr, reconstructed, and summarised as the mean recovered mass with its
68 % spread and the interval coverages. Holds :class:`BiasResult`, :func:`bias_experiment` and the Markdown
:func:`bias_table`. Imports errors and calibration.util, .forward, .stats and .common.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import jax
import numpy as np

from ..errors import InputError
from ..validate import mixture_weights
from .common import _reconstruct
from .forward import fresh_key
from .stats import interval_coverage
from .util import _as_list, _parse_prior


@dataclass
class BiasResult:
    """Outcome of :func:`bias_experiment` for one (source, lens model): masses log10 Msun, fluxes Jy Hz.

    ``medians`` (n,) posterior medians; ``inside68``/``inside95`` (n,) whether the truth lies inside each
    central interval; summary fields: ``mean_recovered`` (mean of the medians), ``spread68`` (16/84 %
    of the medians), ``sd_recovered``, ``bias`` = mean_recovered - truth [dex], ``coverage`` (dicts of
    :func:`interval_coverage`).
    """

    name: str
    engine: str
    log_mhi_true: float
    mu_true: float
    mu_mode: str
    flux_true: float
    sigma_jyhz: float
    medians: np.ndarray
    inside68: np.ndarray
    inside95: np.ndarray
    coverage: dict
    timings: dict = field(default_factory=dict)

    @property
    def mean_recovered(self) -> float:
        """Mean recovered log10 M_HI (mean of the posterior medians) [log10 Msun]."""
        return float(np.mean(self.medians))

    @property
    def bias(self) -> float:
        """Mean recovered minus true log10 M_HI [dex]."""
        return self.mean_recovered - self.log_mhi_true

    @property
    def spread68(self) -> tuple[float, float]:
        """16 and 84 % percentiles of the recovered medians [log10 Msun]."""
        a, b = np.percentile(self.medians, [16, 84])
        return float(a), float(b)

    def row(self) -> dict:
        """One table row (JSON-ready)."""
        a, b = self.spread68
        return {"source_lens": self.name, "engine": self.engine, "n": int(self.medians.size),
                "log_mhi_true": self.log_mhi_true, "mu_true": self.mu_true, "mu_mode": self.mu_mode,
                "flux_true_jyhz": self.flux_true, "sigma_jyhz": self.sigma_jyhz,
                "mean_recovered": self.mean_recovered, "sd_recovered": float(np.std(self.medians)),
                "spread68_lo": a, "spread68_hi": b, "bias_dex": self.bias,
                "sem_dex": float(np.std(self.medians) / math.sqrt(self.medians.size)),
                "frac68": self.coverage["68"]["fraction"], "frac68_err": self.coverage["68"]["sigma_empirical"],
                "frac95": self.coverage["95"]["fraction"], "frac95_err": self.coverage["95"]["sigma_empirical"],
                "timings": self.timings}


def bias_experiment(forward, emulators, log_mhi_true: float, prior, n: int = 1000, *, snr: float = 5.0,
                    mu_mode: str = "median", n_mu: int = 200, weights=None, engine: str = "quadrature",
                    seed: int = 0, name: str | None = None, nuts_kwargs=None, quad_kwargs=None) -> BiasResult:
    """METHOD.md bias experiment: fix log10 M_HI (hence mu_HI and S_HI), draw S0 ~ Normal(S_HI, S_HI / snr)
    ``n`` times, reconstruct each, and report the mean recovered log10 M_HI (posterior medians) with its
    68 % spread and the fraction of truths inside the 68/95 % intervals.

    mu_HI (``mu_mode``): ``"median"`` = median of ``n_mu`` fresh ray-traced disks at the true mass (the
    typical galaxy of that mass), or ``"fresh"`` = one fresh ray-traced disk (one particular galaxy: the
    recovered mass then shifts by log10(mu_true / typical mu)). ``forward``/``emulators``/``weights``: as
    in :func:`run_sbc` (the first forward model is used for mu). sigma_S = S_HI / snr [Jy Hz].
    """
    t0 = time.perf_counter()
    emus = _as_list(emulators)
    fwd = _as_list(forward)
    prior = _parse_prior(prior)
    w = mixture_weights(weights, len(emus))
    x0 = float(log_mhi_true)
    k_mu, k_noise, k_post = jax.random.split(fresh_key(seed, 1), 3)
    if mu_mode == "median":
        mu0 = float(np.median(fwd[0].draw(k_mu, np.full(int(n_mu), x0))["mu"]))
    elif mu_mode == "fresh":
        mu0 = float(fwd[0].draw(k_mu, np.array([x0]))["mu"][0])
    else:
        raise InputError(f"mu_mode must be 'median' or 'fresh', got {mu_mode!r}")
    s_true = float(fwd[0].flux_jyhz(x0, mu0))
    sig = s_true / float(snr)
    s_obs = s_true + sig * np.asarray(jax.random.normal(k_noise, (int(n),)), float)
    t1 = time.perf_counter()
    rec = _reconstruct(engine, emus, s_obs, sig, prior, w, k_post, 9, fwd[0].cosmo, fwd[0].z_source, nuts_kwargs,
                       quad_kwargs)
    q = rec["q"]
    in68 = (x0 >= q[:, 1]) & (x0 <= q[:, 2])
    in95 = (x0 >= q[:, 3]) & (x0 <= q[:, 4])
    cov = {"68": interval_coverage(in68, 0.68), "95": interval_coverage(in95, 0.95)}
    tm = {"draws_s": t1 - t0, "reconstruct_s": time.perf_counter() - t1}
    return BiasResult(name or fwd[0].name, engine, x0, mu0, mu_mode, s_true, sig, q[:, 0], in68, in95, cov, tm)


def bias_table(results: Sequence[BiasResult]) -> str:
    """Markdown table, one row per (source, lens model): truth, mu, S_HI, mean recovered +- 68 % spread, bias,
    fractions of truths inside the 68/95 % intervals (binomial errors)."""
    head = ("| source / lens model | log M_HI true | mu_HI | S_HI [Jy Hz] | mean recovered (16-84 %) | bias [dex] "
            "| in 68 % | in 95 % | n | engine |")
    lines = [head, "|" + "---|" * 10]
    for r in results:
        d = r.row()
        lines.append(f"| {d['source_lens']} | {d['log_mhi_true']:.2f} | {d['mu_true']:.2f} ({d['mu_mode']}) | "
                     f"{d['flux_true_jyhz']:.4g} | {d['mean_recovered']:.3f} ({d['spread68_lo']:.3f}-"
                     f"{d['spread68_hi']:.3f}) | {d['bias_dex']:+.3f} +- {d['sem_dex']:.3f} | "
                     f"{d['frac68']:.3f} +- {d['frac68_err']:.3f} | {d['frac95']:.3f} +- {d['frac95_err']:.3f} | "
                     f"{d['n']} | {d['engine']} |")
    return "\n".join(lines)
