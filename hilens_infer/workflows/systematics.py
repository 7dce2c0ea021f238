"""``hilens systematics`` as one call: :func:`run_systematics` compares the lens models of one source
(:func:`hilens_infer.systematics.compare_lens_models`) and writes the comparison's products (figure, tables)."""
from __future__ import annotations

from pathlib import Path

from ..plots import plot_mu_mhi_models
from ..sources import load_source
from ..systematics import ModelComparison, compare_lens_models

__all__ = ["run_systematics"]


def run_systematics(source, lens_specs, labels=None, *, out_dir=None, **kw) -> ModelComparison:
    """:func:`~hilens_infer.systematics.compare_lens_models` (same arguments), then, when ``out_dir`` is given,
    ``mu_mhi_models.png`` (:func:`hilens_infer.plots.plot_mu_mhi_models`, dpi 130; its path in ``.figure``),
    ``comparison.json`` and ``comparison.txt`` in it (:meth:`ModelComparison.save`)."""
    import matplotlib.pyplot as plt

    res = compare_lens_models(source, lens_specs, labels, out_dir=out_dir, **kw)
    if out_dir is not None:
        out = Path(out_dir)
        src = load_source(source)
        fig = plot_mu_mhi_models(res.bands, teams={m["name"]: m.get("team") for m in res.models},
                                 title=f"{src.name} (z = {src.z}): mu_HI(M_HI) per lens model")
        res.figure = out / "mu_mhi_models.png"
        res.figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(res.figure, dpi=130)
        plt.close(fig)
        res.save(out)
    return res
