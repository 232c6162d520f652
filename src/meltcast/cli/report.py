"""``meltcast report`` (offline HTML and PNGs of a saved study) and ``meltcast dashboard``."""

from __future__ import annotations

import argparse
import sys

from meltcast.errors import MeltcastError

from meltcast.cli.common import _fraction


def _port(text: str) -> int:
    """A TCP port, 0..65535 (0: any free port)."""
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid port {text!r}: expected an integer in 0..65535") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port {p} must lie in 0..65535")
    return p


def _run_report(a) -> int:
    from meltcast.paths import remove_created, writable_dir, writable_file

    if not (a.mu_max > 1):
        raise MeltcastError(f"--mu-max {a.mu_max:g} must be > 1 (relative to the melt)")
    if a.output is None and a.png is None:
        a.output = "report.html"
    # every output is checked before the study is opened or a figure is built
    if a.output:
        writable_file(a.output, "report")
    created = writable_dir(a.png, "PNG folder")[1] if a.png else None
    try:
        from meltcast.report import StudyView, open_study, write_html, write_pngs

        study, _, path = open_study(a.study_or_storage, a.study)
        v = StudyView(study, list(a.blend or []))
        done = []
        if a.output:
            done.append(str(write_html(v, a.output, a.mu_max)))
        if a.png:
            done += [str(p) for p in write_pngs(v, a.png, a.mu_max)]
    except BaseException:
        remove_created(created)  # no empty PNG folder left behind by a refused study
        raise
    print("\n".join(done))
    return 0


def _run_dashboard(a) -> int:
    from meltcast.report.dashboard import bind_server

    server = bind_server(a.host, a.port)  # a busy port is one line, before anything else
    try:
        from meltcast.report import artifact_dir, open_study, resolve_storage
        from meltcast.report.dashboard import dashboard_app, serve

        open_study(a.study_or_storage, a.study)  # one-line errors: missing/corrupt/empty (read-only)
        url, path = resolve_storage(a.study_or_storage)
        app = dashboard_app(url, path, artifact_dir(url))
    except BaseException:
        server.server_close()
        raise
    port = server.server_address[1]
    print(f"meltcast dashboard: {path or url} on http://{a.host}:{port}/ (read-only: the study is never "
          f"changed; Ctrl-C to stop)", file=sys.stderr)
    if path is not None and a.study_or_storage in (None, "studies", "studies/"):
        others = [p.name for p in sorted(path.parent.glob("*.db")) if p != path]
        if others:
            print(f"  (the newest study file; also in {path.parent}/: {', '.join(others)})", file=sys.stderr)
    sys.stderr.flush()
    serve(server, app)
    return 0


def register(sub) -> dict:
    """``report`` and ``dashboard``."""
    pr = sub.add_parser("report", help="HTML page and PNG figures of a saved study")
    pr.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pr.add_argument("--study", default=None, help="study name, where the storage holds several")
    pr.add_argument("-o", "--output", default=None, metavar="report.html",
                    help="HTML page to write, in an existing folder (default report.html unless only --png is given)")
    pr.add_argument("--png", default=None, metavar="DIR", help="also write the figures as PNG files here (created)")
    pr.add_argument("--mu-max", type=_fraction, default=1000.0, help="viscosity limit for castable solids (default 1000)")
    pr.add_argument("--blend", action="append", help="another blend for the viscosity curves (repeatable)")
    pd = sub.add_parser("dashboard", help="serve optuna-dashboard over a saved study, read-only (loopback)")
    pd.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pd.add_argument("--study", default=None)
    pd.add_argument("--host", default="127.0.0.1")
    pd.add_argument("--port", type=_port, default=8080, help="TCP port (default 8080; 0: any free port)")
    return {"report": _run_report, "dashboard": _run_dashboard}
