"""The survey: from a cluster field's galaxy catalogue to ranked HI targets (docs/survey.md).

* :mod:`.pagul`: readers of the Pagul et al. 2021 HFF cluster-field catalogues and their mapping onto the
  selection's criteria (i)-(vii);
* :mod:`.predict`: the predicted lensed HI flux from ray-traced draws under an M* -> M_HI relation;
* :mod:`.run`: ``run_survey`` (selection, ensembles through every lens model, targets table);
* :mod:`.report`: ``report.md`` and its figures.
"""
from .pagul import (PAGUL_FIELDS, PagulCriteria, PagulMagnifications, PagulPhotometry, check_pair, pagul_candidates,
                    pagul_files, read_pagul_magnifications, read_pagul_photometry)
from .predict import FluxPrediction, ModelDraws, best_hours, predict_flux, proposal_for
from .run import ClusterInput, SurveyConfig, SurveyResult, plan_cluster, run_survey, team_spread

__all__ = ["PAGUL_FIELDS", "PagulCriteria", "PagulMagnifications", "PagulPhotometry", "check_pair",
           "pagul_candidates", "pagul_files", "read_pagul_magnifications", "read_pagul_photometry", "FluxPrediction",
           "ModelDraws", "best_hours", "predict_flux", "proposal_for", "ClusterInput", "SurveyConfig", "SurveyResult",
           "plan_cluster", "run_survey", "team_spread"]
