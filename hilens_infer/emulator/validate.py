"""Checking an emulator on held-out draws: :func:`validate_emulator` (per mass bin, the PIT values' KS test and the
16/50/84 % quantiles of log10 mu against the empirical ones) and its :class:`EmulatorValidation`. Numbers only.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from ..errors import EmulatorWarning, InputError
from ..simset import open_simsets
from .io import jsonable
from .mixture import mixture_cdf
from .model import Emulator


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
        return {k: jsonable(getattr(self, k)) for k in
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


def validate_emulator(emu: Emulator, heldout_ds, n_bins: int = 5, q_levels=(0.16, 0.5, 0.84)) -> EmulatorValidation:
    """Check ``emu`` against held-out draws (a SimulationSet, path or chunks) in ``n_bins`` mass bins.

    In each equal-width log10 M_HI bin: the PIT values u_i = F(log10 mu_i | log10 M_HI,i) must be
    U(0, 1) for a calibrated conditional density (Dawid 1984, J. R. Stat. Soc. A 147, 278;
    Gneiting et al. 2007, JRSS B 69, 243, Sec. 3.1), tested by Kolmogorov-Smirnov
    (``scipy.stats.kstest``); and the 16/50/84 % quantiles of log10 mu compared with the
    empirical ones [dex] (target <= 0.02 dex). The PIT histograms are drawn by
    :func:`hilens_infer.plots.emulator.plot_pit`.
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
    return out
