"""``hilens systematics`` as one call: :func:`run_systematics` compares the lens models of one source
(:func:`hilens_infer.systematics.compare_lens_models`) and writes the comparison's products (figure, tables)."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..lens.registry import expand_lens_specs
from ..lens.tabulated import LensTabulation
from ..plots import plot_mu_mhi_models, save_figure
from ..raytrace import FAST_GRID_SETTINGS, GridSettings
from ..simulate import SimulationConfig
from ..sources import load_source
from ..systematics import ModelComparison, compare_lens_models
from ..systematics.weights import weights_from_images

__all__ = ["run_systematics"]


def run_systematics(source, lens_specs, labels=None, *, out_dir=None, image_set: str | None = None,
                    fast_grids: bool = False, direct: bool = False, n: int = 8000, prior: str = "uniform:8,11",
                    seed: int = 0, config=None, progress=None, **kw) -> ModelComparison:
    """:func:`~hilens_infer.systematics.compare_lens_models` (same arguments), then, when ``out_dir`` is given,
    ``mu_mhi_models.png`` (:func:`hilens_infer.plots.plot_mu_mhi_models`, dpi 130; its path in ``.figure``),
    ``comparison.json`` and ``comparison.txt`` in it (:meth:`ModelComparison.save`).

    ``lens_specs``: ``@CLUSTER`` is expanded (:func:`hilens_infer.lens.registry.expand_lens_specs`).
    ``image_set``: image-set weights (:func:`hilens_infer.systematics.weights.weights_from_images`, its score table
    through ``progress``) from the cluster's default image set (``"auto"``) or an image catalogue (a path or
    descriptor name); ``None`` (default) or ``"none"``: none, unless ``image_weights`` is given.
    ``fast_grids`` (:data:`hilens_infer.raytrace.FAST_GRID_SETTINGS`) or ``direct`` (Lenstool / multi-plane models
    traced ray by ray, :class:`hilens_infer.lens.tabulated.LensTabulation`): the simulations' ``config`` is built from
    ``n``, ``prior`` and ``seed`` with them (with neither, and no ``config``, that of
    :func:`~hilens_infer.systematics.compare_lens_models`).
    """
    lens_specs = expand_lens_specs(lens_specs)
    if config is None and (fast_grids or direct):
        config = SimulationConfig(n=n, prior=prior, chunk=min(n, 1000), seed=seed,
                                  settings=FAST_GRID_SETTINGS if fast_grids else GridSettings(),
                                  tabulation=LensTabulation(mode="direct" if direct else "auto"))
    if image_set is not None and str(image_set).lower() != "none":
        if kw.get("image_weights") is not None:
            raise InputError("run_systematics: give image_set or image_weights, not both")
        got = weights_from_images(lens_specs, labels, source, None if image_set == "auto" else image_set,
                                  progress=progress)
        kw["image_weights"], kw["image_scores"] = got if got is not None else (None, None)
    res = compare_lens_models(source, lens_specs, labels, out_dir=out_dir, n=n, prior=prior, seed=seed, config=config,
                              progress=progress, **kw)
    if out_dir is not None:
        out = Path(out_dir)
        src = load_source(source)
        fig = plot_mu_mhi_models(res.bands, teams={m["name"]: m.get("team") for m in res.models},
                                 title=f"{src.name} (z = {src.z}): mu_HI(M_HI) per lens model")
        res.figure = out / "mu_mhi_models.png"
        res.figure.parent.mkdir(parents=True, exist_ok=True)
        save_figure(fig, res.figure, dpi=130)
        res.save(out)
    return res
