"""SBC statistics (Talts et al. 2018, arXiv:1804.06788, "Validating Bayesian inference algorithms with
simulation-based calibration", Sec. 3-4): the rank r of the truth among L posterior draws is uniform on
{0..L} for a calibrated posterior (:func:`sbc_ranks`); uniformity is tested by a chi-square test on B equal rank
bins (Pearson 1900) and a Kolmogorov-Smirnov test on the randomised PIT (r + U)/(L + 1) (Massey 1951)
(:func:`rank_uniformity`). The empirical coverage of the 68 % / 95 % central intervals is binomial: its standard
error at the nominal level p is sqrt(p (1 - p) / n) (e.g. Casella & Berger 2002, Sec. 10.4;
:func:`interval_coverage`). Pure NumPy/SciPy.
"""
from __future__ import annotations

import math

import numpy as np

from .. import random as hrandom
from ..errors import InputError

#: nominal central-interval levels and their quantiles (the 16/84 and 2.5/97.5 % of infer.summarize)
LEVELS = {"68": (0.68, 0.16, 0.84), "95": (0.95, 0.025, 0.975)}


def sbc_ranks(truth, draws) -> np.ndarray:
    """Rank of each truth among its posterior draws: r_i = #{l : draw_il < truth_i} in {0..L} (Talts et al. 2018)."""
    t = np.asarray(truth, float)
    d = np.asarray(draws, float)
    if d.ndim != 2 or d.shape[0] != t.size:
        raise InputError(f"draws must have shape (n, L) with n = {t.size} truths, got {d.shape}")
    return np.sum(d < t[:, None], axis=1).astype(int)


def rank_uniformity(ranks, n_draws: int, n_bins: int = 20, seed: int = 0) -> dict:
    """Uniformity tests of SBC ranks on {0..L} (L = ``n_draws``).

    Chi-square (Pearson 1900) on ``n_bins`` bins of the normalised rank (r + 1/2)/(L + 1), expected
    n/B each (exact when B divides L + 1; otherwise the expected counts follow the bin widths), with
    B - 1 degrees of freedom; Kolmogorov-Smirnov on the randomised PIT (r + U)/(L + 1), U ~ U(0, 1)
    (continuous and uniform under calibration; ``seed`` fixes U). Returns ``chi2``, ``dof``,
    ``p_chi2``, ``ks_stat``, ``p_ks``, ``counts``, ``expected``, ``n_bins``, ``n_draws``.
    """
    from scipy import stats

    r = np.asarray(ranks, int)
    L = int(n_draws)
    if r.size == 0 or np.any(r < 0) or np.any(r > L):
        raise InputError(f"ranks must lie in 0..{L}")
    b = int(min(n_bins, L + 1))
    edges = np.linspace(0.0, L + 1.0, b + 1)
    counts = np.histogram(r + 0.5, bins=edges)[0]
    # expected: ranks are uniform on the integers 0..L
    per = np.histogram(np.arange(L + 1) + 0.5, bins=edges)[0] / (L + 1.0)
    expected = r.size * per
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    p_chi2 = float(stats.chi2.sf(chi2, b - 1))
    u = (r + hrandom.rng(seed).uniform(size=r.size)) / (L + 1.0)
    ks = stats.kstest(u, "uniform")
    return {"chi2": chi2, "dof": b - 1, "p_chi2": p_chi2, "ks_stat": float(ks.statistic), "p_ks": float(ks.pvalue),
            "counts": counts.tolist(), "expected": expected.tolist(), "n_bins": b, "n_draws": L}


def interval_coverage(inside, nominal: float) -> dict:
    """Empirical coverage of one interval level with binomial error bars.

    ``inside``: booleans (truth inside its interval). Returns ``fraction`` f, ``n``, ``nominal`` p,
    ``sigma_nominal`` = sqrt(p (1 - p) / n) (binomial standard error under calibration, used for the
    test), ``sigma_empirical`` = sqrt(f (1 - f) / n), ``z`` = (f - p) / sigma_nominal and
    ``within_2sigma`` (|z| <= 2).
    """
    a = np.asarray(inside, bool)
    n = int(a.size)
    if n == 0:
        raise InputError("no mocks to compute a coverage from")
    fr = float(a.mean())
    p = float(nominal)
    sn = math.sqrt(p * (1 - p) / n)
    return {"fraction": fr, "n": n, "nominal": p, "sigma_nominal": sn, "sigma_empirical": math.sqrt(fr * (1 - fr) / n),
            "z": (fr - p) / sn, "within_2sigma": bool(abs(fr - p) <= 2 * sn)}
