"""Population-level simulation-based calibration (Talts et al. 2018, arXiv:1804.06788): :func:`population_sbc`
draws (alpha, beta, sigma) from the hyperpriors, one mock population per draw (:func:`~.simulate.mock_sample`:
the model's own generative story, magnifications from the emulators), fits every population, and returns
ranks, 68/95 % coverage (binomial errors, calibration.stats), bias and interval widths, and the same bias for
the naive route (:func:`naive_fit`: a straight line fitted by least squares to per-source posterior medians
under a flat log M_HI prior, non-detections dropped).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax
import numpy as np

from .. import random as hrandom
from ..calibration.stats import interval_coverage, rank_uniformity, sbc_ranks
from ..errors import InputError
from .fit import POP_PARAMS, population_data, run_nuts, tables_for
from .model import LOG_MSTAR_PIVOT, Hyperpriors
from .simulate import draw_relation, mock_sample


def naive_fit(sample, tables) -> tuple[float, float]:
    """(alpha, beta) of the naive route: per source the posterior median of log M_HI under a flat prior on the
    table grid (p ∝ L_j(x)), its log M* taken as m_j (log M*_im - log10 mu_im), upper limits dropped, and an
    ordinary least-squares line through (m_j - 10, median_j). NaN when fewer than 3 detections remain."""
    keep = ~sample.upper_limit
    if keep.sum() < 3:
        return float("nan"), float("nan")
    ll = tables.log_l[keep]
    p = np.exp(ll - ll.max(axis=1, keepdims=True))
    cdf = np.cumsum(p, axis=1)
    cdf /= cdf[:, -1:]
    med = np.array([np.interp(0.5, c, tables.x_grid) for c in cdf])
    m, _ = sample.mstar_prior()
    b, a = np.polyfit(m[keep] - LOG_MSTAR_PIVOT, med, 1)
    return float(a), float(b)


@dataclass
class PopulationSBCResult:
    """Outcome of :func:`population_sbc` (arrays over the P populations; ``post`` {param: (P, L)} thinned draws).

    ``truth`` {param: (P,)}; ``ranks`` {param: (P,)} in 0..L; ``uniformity`` and ``coverage`` {param: {...}} (the
    calibration.stats dicts; coverage keyed "68"/"95"); ``bias`` / ``width68`` {param: mean over populations of
    median - truth / hi68 - lo68}; ``naive`` {alpha, beta: (P,)}; ``detected_fraction`` (P,); timings [s].
    """

    n_sources: int
    truth: dict
    post: dict
    ranks: dict
    uniformity: dict
    coverage: dict
    bias: dict
    width68: dict
    naive: dict
    detected_fraction: np.ndarray
    n_divergent: int
    timings: dict = field(default_factory=dict)

    def table(self) -> str:
        """A plain-text table of coverage, rank-uniformity p-values, bias and width per parameter."""
        lines = [f"population SBC: {len(self.truth['alpha'])} populations x {self.n_sources} sources, "
                 f"detected fraction {np.mean(self.detected_fraction):.2f}, divergences {self.n_divergent}",
                 "param   cov68 (z)      cov95 (z)      p_chi2  p_ks   bias     width68  naive bias"]
        for k in POP_PARAMS:
            c68, c95 = self.coverage[k]["68"], self.coverage[k]["95"]
            nb = np.nanmean(self.naive[k] - self.truth[k]) if k in self.naive else float("nan")
            lines.append(f"{k:7s} {c68['fraction']:.3f} ({c68['z']:+.1f})  {c95['fraction']:.3f} ({c95['z']:+.1f})  "
                         f"{self.uniformity[k]['p_chi2']:.3f}   {self.uniformity[k]['p_ks']:.3f}  "
                         f"{self.bias[k]:+.4f}  {self.width68[k]:.4f}  {nb:+.4f}")
        return "\n".join(lines)


def population_sbc(emulators, n_populations: int, n_sources: int, hyper: Hyperpriors | None = None, *,
                   z: float = 1.0, seed: int = 0, snr: float = 5.0, limit_nsigma: float | None = 3.0,
                   num_warmup: int = 400, num_samples: int = 400, num_chains: int = 2, n_ranks: int = 99,
                   batch: int = 8, parametrisation: str = "marginal", mstar_sd: float = 0.5,
                   grid=None) -> PopulationSBCResult:
    """SBC of the population model (module docstring).

    ``emulators``: a list of per-source emulator lists, assigned to the sources in turn; sources at redshift ``z``;
    noise from ``snr`` at the hyperprior-mean relation, non-detections below ``limit_nsigma`` published as
    limits (:func:`~.simulate.mock_sample`). Populations are fitted ``batch`` at a time (vmapped lanes of one
    compiled sampler). ``n_ranks``: draws per population kept for the ranks (thinned evenly). ``grid``: the
    likelihood grid (lo, hi, n) [log10 Msun] (default :data:`~.likelihood.LOG_MHI_GRID`).
    """
    hyper = hyper or Hyperpriors()
    if n_populations < 2 or n_sources < 1:
        raise InputError(f"need n_populations >= 2 and n_sources >= 1, got {n_populations}, {n_sources}")
    key = hrandom.key(int(seed))
    t0 = time.perf_counter()
    samples, datas, truths, naive = [], [], {k: [] for k in POP_PARAMS}, {"alpha": [], "beta": []}
    for p in range(int(n_populations)):
        kp = jax.random.fold_in(key, p)
        rel = draw_relation(jax.random.fold_in(kp, 0), hyper)
        emus = [emulators[j % len(emulators)] for j in range(int(n_sources))]
        s = mock_sample(jax.random.fold_in(kp, 1), emus, np.full(int(n_sources), float(z)), rel, hyper=hyper,
                        snr=snr, limit_nsigma=limit_nsigma, mstar_sd=mstar_sd)
        tab = tables_for(s) if grid is None else tables_for(s, grid=grid)
        samples.append(s)
        datas.append(population_data(s, tab))
        for k, v in zip(POP_PARAMS, rel):
            truths[k].append(v)
        a, b = naive_fit(s, tab)
        naive["alpha"].append(a)
        naive["beta"].append(b)
    t1 = time.perf_counter()
    post = {k: [] for k in POP_PARAMS}
    n_div = 0
    for i in range(0, len(datas), int(batch)):
        chunk = datas[i:i + int(batch)]
        while len(chunk) < int(batch):  # pad the last batch (same compiled shapes); padded fits are discarded
            chunk = chunk + chunk[-1:]
        r = run_nuts(chunk, hyper, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                     seed=int(seed) * 7919 + i, parametrisation=parametrisation)
        keep = min(int(batch), len(datas) - i)
        n_div += int(r["diverging"][:keep].sum())
        for k in POP_PARAMS:
            post[k].append(r["sites"][k][:keep].reshape(keep, -1))
    t2 = time.perf_counter()
    truth = {k: np.asarray(v) for k, v in truths.items()}
    out = {k: {} for k in ("ranks", "uniformity", "coverage", "bias", "width68")}
    thinned = {}
    for k in POP_PARAMS:
        d = np.concatenate(post[k], axis=0)
        idx = np.linspace(0, d.shape[1] - 1, int(n_ranks)).round().astype(int)
        thinned[k] = d[:, idx]
        out["ranks"][k] = sbc_ranks(truth[k], thinned[k])
        out["uniformity"][k] = rank_uniformity(out["ranks"][k], int(n_ranks), n_bins=10)
        q = np.percentile(d, [2.5, 16, 50, 84, 97.5], axis=1)
        out["coverage"][k] = {"68": interval_coverage((truth[k] > q[1]) & (truth[k] < q[3]), 0.68),
                              "95": interval_coverage((truth[k] > q[0]) & (truth[k] < q[4]), 0.95)}
        out["bias"][k] = float(np.mean(q[2] - truth[k]))
        out["width68"][k] = float(np.mean(q[3] - q[1]))
    det = np.array([1.0 - s.upper_limit.mean() for s in samples])
    return PopulationSBCResult(int(n_sources), truth, thinned, out["ranks"], out["uniformity"], out["coverage"],
                               out["bias"], out["width68"], {k: np.asarray(v) for k, v in naive.items()}, det, n_div,
                               {"mocks_s": t1 - t0, "fits_s": t2 - t1})
