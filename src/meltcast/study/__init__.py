"""Inverse design as an Optuna study, and where studies are stored.

- :mod:`.settings` -- :class:`OptimizeSettings` (one run's settings, validated once), the study
  identity a resume must match, and the default study name built from it;
- :mod:`.search` -- :func:`optimize` / :func:`run_study`: the study over the simplex (trials <->
  arrays, resume, lower confidence bound, polish, DEM verification through an executor);
- :mod:`.uncertainty` -- the whole uncertainty of a Phi_m (model std, DEM fidelity error,
  calibration) and the region where a model was validated;
- :mod:`.storage` -- storage URLs, opening them (read-only for reports and dashboards), the
  default study file and the artifact folder beside it.
"""

from __future__ import annotations

from meltcast.study.search import (OBJECTIVES, BlendPrediction, OptimizeResult, default_study_name, optimize,
                                   predict_blends, run_study)
from meltcast.study.settings import OptimizeSettings, study_identity
from meltcast.study.storage import default_storage, open_study, open_storage, resolve_storage

__all__ = ["optimize", "run_study", "OptimizeSettings", "OptimizeResult", "BlendPrediction", "OBJECTIVES",
           "default_study_name", "study_identity", "predict_blends",
           "default_storage", "open_storage", "open_study", "resolve_storage"]
