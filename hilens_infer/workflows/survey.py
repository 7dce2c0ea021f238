"""``hilens survey`` as one call: :func:`survey_from_files` finds the files of each cluster, builds the
:class:`~hilens_infer.survey.ClusterInput` of each and runs :func:`hilens_infer.survey.run_survey`."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ..errors import InputError
from ..lens.registry import expand_lens_specs
from ..survey import ClusterInput, SurveyConfig, SurveyResult, pagul_files, run_survey

__all__ = ["survey_from_files"]


def _per_cluster(values, n: int, name: str, default):
    if values is None:
        return [default(i) for i in range(n)]
    if len(values) != n:
        raise InputError(f"{name} given {len(values)} time(s) for {n} --cluster: give it once per cluster, in order")
    return list(values)


def survey_from_files(clusters: Sequence[str], cfg: SurveyConfig, out_dir, *, data_dir=None,
                      catalogues: Sequence[str] | None = None, magnifications: Sequence[str] | None = None,
                      lenses: Sequence[str] | None = None, select_models: Sequence[str] | None = None,
                      **kw) -> SurveyResult:
    """A survey of ``clusters`` (:func:`hilens_infer.survey.run_survey` with ``cfg`` into ``out_dir``; ``kw``: its
    keywords) from the Pagul et al. 2021 release's files.

    ``catalogues`` / ``magnifications`` (photometry CSV and magnification .cat), ``lenses`` (the models of a
    cluster separated by ``;``, ``@CLUSTER`` expanded; default ``@CLUSTER``) and ``select_models`` (the model of the
    selection; default the first of its lenses) are given once per cluster, in order, or left out: the files then
    come from ``data_dir`` (the folder of the release). Missing files are refused before any work.
    """
    n = len(clusters)
    if data_dir is None and catalogues is None:
        raise InputError("give --catalogue (one per --cluster) or --data-dir (the folder of the release's files)")
    files = [pagul_files(c, data_dir) if data_dir else (None, None) for c in clusters]
    cats = _per_cluster(catalogues, n, "--catalogue", lambda i: str(files[i][0]))
    mags = _per_cluster(magnifications, n, "--magnifications",
                        lambda i: str(files[i][1]) if files[i][1] is not None and Path(files[i][1]).is_file() else None)
    lens = _per_cluster(lenses, n, "--lens", lambda i: f"@{clusters[i]}")
    sel = _per_cluster(select_models, n, "--select-model", lambda i: None)
    for path, what in [(c, "--catalogue") for c in cats] + [(m, "--magnifications") for m in mags if m]:
        if not Path(path).is_file():
            raise InputError(f"{what} {path}: no such file")
    inputs = [ClusterInput(c, cats[i], tuple(expand_lens_specs([s for s in lens[i].split(";") if s.strip()])),
                           mags[i], sel[i]) for i, c in enumerate(clusters)]
    return run_survey(inputs, cfg, out_dir, **kw)
