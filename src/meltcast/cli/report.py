"""``meltcast report`` (offline HTML and PNGs of a saved study) and ``meltcast dashboard``."""

from __future__ import annotations

import sys

from meltcast.errors import MeltcastError

from meltcast.cli.common import _fraction


def _run_report(a) -> int:
    from meltcast.report import StudyView, open_study, write_html, write_pngs

    if not (a.mu_max > 1):
        raise MeltcastError(f"--mu-max {a.mu_max:g} must be > 1 (relative to the melt)")
    if a.output is None and a.png is None:
        a.output = "report.html"
    study, _, path = open_study(a.study_or_storage, a.study)
    extra = [b for b in (a.blend or [])]
    v = StudyView(study, extra)
    done = []
    if a.output:
        done.append(str(write_html(v, a.output, a.mu_max)))
    if a.png:
        done += [str(p) for p in write_pngs(v, a.png, a.mu_max)]
    print("\n".join(done))
    return 0


def _run_dashboard(a) -> int:
    from meltcast.report import artifact_dir, open_study, resolve_storage

    open_study(a.study_or_storage, a.study)  # one-line errors for missing/corrupt/empty, on a copy
    url, path = resolve_storage(a.study_or_storage)
    if not (0 <= a.port < 65536):
        raise MeltcastError(f"--port {a.port} must lie in 0..65535")
    import optuna_dashboard
    from optuna.artifacts import FileSystemArtifactStore

    adir = artifact_dir(url)
    store = FileSystemArtifactStore(str(adir)) if adir is not None and adir.is_dir() else None
    print(f"meltcast dashboard: {path or url} on http://{a.host}:{a.port}/ (Ctrl-C to stop)", file=sys.stderr)
    if path is not None and a.study_or_storage in (None, "studies", "studies/"):
        others = [p.name for p in sorted(path.parent.glob("*.db")) if p != path]
        if others:
            print(f"  (the newest study file; also in {path.parent}/: {', '.join(others)})", file=sys.stderr)
    optuna_dashboard.run_server(url, host=a.host, port=a.port, artifact_store=store)
    return 0


def register(sub) -> dict:
    """``report`` and ``dashboard``."""
    pr = sub.add_parser("report", help="HTML page and PNG figures of a saved study")
    pr.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pr.add_argument("--study", default=None, help="study name, where the storage holds several")
    pr.add_argument("-o", "--output", default=None, metavar="report.html",
                    help="HTML page to write (default report.html unless only --png is given)")
    pr.add_argument("--png", default=None, metavar="DIR", help="also write the figures as PNG files here")
    pr.add_argument("--mu-max", type=_fraction, default=1000.0, help="viscosity limit for castable solids (default 1000)")
    pr.add_argument("--blend", action="append", help="another blend for the viscosity curves (repeatable)")
    pd = sub.add_parser("dashboard", help="serve optuna-dashboard over a saved study (loopback)")
    pd.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pd.add_argument("--study", default=None)
    pd.add_argument("--host", default="127.0.0.1")
    pd.add_argument("--port", type=int, default=8080)
    return {"report": _run_report, "dashboard": _run_dashboard}
