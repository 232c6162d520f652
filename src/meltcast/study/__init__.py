"""Inverse design as an Optuna study, and where studies are stored.

- :mod:`.search` -- :func:`optimize`: the study over the simplex (trials <-> arrays, resume,
  lower confidence bound, polish, DEM verification through an executor);
- :mod:`.storage` -- storage URLs, opening them (read-only for reports and dashboards), the
  default study file and the artifact folder beside it.
"""

from __future__ import annotations

from meltcast.study.search import OBJECTIVES, BlendPrediction, OptimizeResult, default_study_name, optimize
from meltcast.study.storage import default_storage, open_study, open_storage, resolve_storage

__all__ = ["optimize", "OptimizeResult", "BlendPrediction", "OBJECTIVES", "default_study_name",
           "default_storage", "open_storage", "open_study", "resolve_storage"]
