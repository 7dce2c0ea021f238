"""Figures of single-source reconstructions (:mod:`hilens_infer.infer`): :func:`plot_corner`."""
from __future__ import annotations

import numpy as np


def plot_corner(idata, source: int = 0, fig=None):
    """Corner plot (``corner`` package) of log10 M_HI [log10 Msun], log10 mu_HI and the model flux S_HI [Jy Hz]
    of source ``source`` of a :func:`hilens_infer.infer.reconstruct` posterior, with the 16/50/84 % quantiles.

    Draws into ``fig`` (a matplotlib Figure with room for the 3 x 3 panels, as ``corner.corner`` takes it) or a new
    Figure, and returns it; writes nothing (the CLI and the demo save it with ``fig.savefig(path, dpi=100)``).
    """
    import corner

    post = idata.posterior
    cols = [np.asarray(post[v].values)[..., source].ravel() for v in ("log_mhi", "log_mu", "flux_model")]
    return corner.corner(np.column_stack(cols), labels=[r"$\log_{10} M_{\rm HI}$", r"$\log_{10}\mu_{\rm HI}$",
                                                        r"$S_{\rm HI}$ [Jy Hz]"],
                         quantiles=[0.16, 0.5, 0.84], show_titles=True, fig=fig)
