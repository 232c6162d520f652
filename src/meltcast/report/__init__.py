"""Reports of saved studies: a view over a study, plotly figures, offline HTML, PNGs, the study
note and artifacts stored with a study, and the dashboard.

Reports read studies; they never write to them (SQLite files are opened read-only), and the
dashboard (:mod:`meltcast.report.dashboard`) refuses every write request.
"""

from __future__ import annotations

from meltcast.report.core import (StudyView, annotate_study, blend_colour, figures, note_html, study_note,
                                  write_html, write_pngs)
from meltcast.study.storage import artifact_dir, open_study, resolve_storage

__all__ = ["StudyView", "annotate_study", "blend_colour", "figures", "note_html", "study_note", "write_html",
           "write_pngs", "open_study", "resolve_storage", "artifact_dir"]
