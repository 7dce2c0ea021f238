"""Relative uncertainty Delta M_HI / <M_HI> versus S_HI, lensing only and with noise (METHOD.md "Validation
experiments"), from quadrature posteriors at the median emulated magnification: :func:`relative_uncertainty_curves`
and its figure :func:`plot_relative_uncertainty`. Imports cosmology, plots (lazily) and calibration.util,
.quadrature and .common.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..validate import mixture_weights
from .common import median_mu
from .quadrature import quadrature_posteriors
from .util import _as_list, _parse_prior, _prior_support


def relative_uncertainty_curves(emulators, prior, log_mhi=None, *, snr: float = 5.0, noiseless_snr: float = 1e4,
                                weights=None, z_source: float | None = None, cosmology: Cosmology | None = None,
                                quad_kwargs=None) -> dict:
    """Delta M_HI / <M_HI> at 68 and 95 % versus S_HI, without and with noise (METHOD.md "Validation experiments").

    For each true log10 M_HI on ``log_mhi`` (default 25 points inside the prior support, 0.25 dex from its
    edges) the expected flux is S_HI = mu_med M_HI / (49.7 D_L^2) with mu_med the median emulated mu
    (:func:`median_mu`). Its posterior (quadrature engine, S0 = S_HI) is computed (a) "lensing only" with
    sigma_S = S_HI / ``noiseless_snr`` (the width is then that of p(mu | M_HI)) and (b) with noise,
    sigma_S = S_HI / ``snr``. Delta_68 = (M_84 - M_16) / <M>, Delta_95 = (M_97.5 - M_2.5) / <M>, with linear
    masses and <M> the posterior mean. Returns arrays ``log_mhi``, ``mu``, ``flux_jyhz``, ``d68_lensing``,
    ``d95_lensing``, ``d68_noise``, ``d95_noise`` and the settings.
    """
    emus = _as_list(emulators)
    prior = _parse_prior(prior)
    w = mixture_weights(weights, len(emus))
    cosmo = cosmology or default_cosmology()
    z = float(z_source if z_source is not None else emus[0].z_source)
    if log_mhi is None:
        lo, hi = _prior_support(prior)
        log_mhi = np.linspace(lo + 0.25, hi - 0.25, 25)
    x = np.asarray(log_mhi, float)
    mu = median_mu(emus, x, w)
    s = np.asarray(cosmo.hi_flux_jyhz(x, mu, z), float)
    out = {"log_mhi": x, "mu": mu, "flux_jyhz": s, "snr": float(snr), "noiseless_snr": float(noiseless_snr)}
    for tag, r in (("lensing", noiseless_snr), ("noise", snr)):
        post = quadrature_posteriors(emus, s, s / float(r), prior, weights=w, z_source=z, cosmology=cosmo,
                                     **(quad_kwargs or {}))
        q = 10.0 ** post.quantile([0.16, 0.84, 0.025, 0.975])
        mm = post.mean_mass()
        out[f"d68_{tag}"] = (q[:, 1] - q[:, 0]) / mm
        out[f"d95_{tag}"] = (q[:, 3] - q[:, 2]) / mm
    return out


def plot_relative_uncertainty(curves: dict, path=None, title: str = ""):
    """Figure of :func:`relative_uncertainty_curves`: Delta M_HI / <M_HI> (68 %: solid, 95 %: dashed) versus S_HI
    [Jy Hz], lensing only and with noise. Saved to ``path`` when given."""
    from .. import plots as _plots  # noqa: F401
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    s = curves["flux_jyhz"]
    ax.plot(s, curves["d68_lensing"], color="tab:blue", label="lensing only, 68 %")
    ax.plot(s, curves["d95_lensing"], color="tab:blue", ls="--", label="lensing only, 95 %")
    ax.plot(s, curves["d68_noise"], color="tab:red", label=f"with noise (S/N = {curves['snr']:g}), 68 %")
    ax.plot(s, curves["d95_noise"], color="tab:red", ls="--", label=f"with noise (S/N = {curves['snr']:g}), 95 %")
    ax.set_xscale("log")
    ax.set_xlabel(r"$S_{\rm HI}$ [Jy Hz]")
    ax.set_ylabel(r"$\Delta M_{\rm HI} / \langle M_{\rm HI} \rangle$")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), dpi=110)
    return fig
