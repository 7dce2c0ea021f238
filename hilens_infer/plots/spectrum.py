"""The 21-cm line of a lensed disk: intrinsic against lensed profiles and the magnification per channel, mu(v)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plot_line_profiles"]


def plot_line_profiles(spectra: dict, *, title: str | None = None, fig=None):
    """Two panels sharing the source-frame velocity axis [km/s, 0 = systemic]: the flux density [mJy] of each lensed
    profile and of the intrinsic one (dashed, from the first spectrum: the same disk for every entry) scaled by the
    first line's total mu, so that the shapes compare directly; and
    mu(v) = lensed / intrinsic flux per channel (where the intrinsic flux density exceeds 1 % of its peak: the
    ratio of two vanishing wings says nothing) with each line's total mu as a dotted level.

    ``spectra``: {label: :class:`~hilens_infer.raytrace.LensedSpectrum`}, e.g. one disk behind each team's model.
    Returns the Figure (``fig`` if given, drawn with two stacked Axes)."""
    if fig is None:
        fig = plt.figure(figsize=(7.0, 6.0))
    ax_f, ax_mu = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    first = next(iter(spectra.values()))
    u = first.channels.u_kms
    ax_f.step(u, 1e3 * first.mu * first.intrinsic.flux_density_jy, where="mid", color="k", ls="--", lw=1.0,
              label=f"intrinsic x {first.mu:.2f} (W50 {first.intrinsic.statistics().w50_kms:.0f} km/s)")
    top = 0.0
    for i, (label, sp) in enumerate(spectra.items()):
        col = f"C{i % 10}"
        uu = sp.channels.u_kms
        st = sp.lensed.statistics()
        ax_f.step(uu, 1e3 * sp.lensed.flux_density_jy, where="mid", color=col, lw=1.2,
                  label=f"{label}: mu = {sp.mu:.2f}, W50 {st.w50_kms:.0f} km/s")
        fi = sp.intrinsic.flux_density_jy
        mu_v = np.where(fi > 0.01 * fi.max(), sp.mu_channel, np.nan)
        ax_mu.plot(uu, mu_v, color=col, lw=1.2)
        ax_mu.axhline(sp.mu, color=col, ls=":", lw=0.8)
        top = max(top, float(np.nanmax(mu_v)) if np.any(np.isfinite(mu_v)) else 0.0)
    ax_f.set_ylabel("flux density [mJy]")
    ax_f.legend(fontsize=7, loc="upper right")
    ax_mu.set_ylabel("mu(v)")
    ax_mu.set_xlabel("velocity, source frame [km/s]")
    if top > 0:
        ax_mu.set_ylim(0.0, 1.1 * top)
    if title:
        ax_f.set_title(title, fontsize=9)
    return fig
