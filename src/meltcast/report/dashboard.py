"""The dashboard: optuna-dashboard over a saved study, read-only.

``meltcast dashboard`` must never change a study (the trash icon of optuna-dashboard once
emptied a study of 453 trials). Three layers make sure of it:

1. an SQLite study is opened through SQLite's read-only URI
   (:func:`meltcast.study.storage.read_only_url`): SQLite itself refuses every write;
2. the WSGI app is wrapped in :class:`ReadOnlyDashboard`, which answers every request that is not
   GET/HEAD/OPTIONS (every write endpoint of optuna-dashboard: deleting or renaming a study,
   notes, user attributes, telling trials, uploading or deleting artifacts) with ``403`` and a
   reason the dashboard shows, before optuna-dashboard sees it. This covers non-SQLite storages
   and the artifact folder too (optuna-dashboard deletes a study's artifacts *before* it tries
   to delete the study);
3. the artifact store is wrapped in :class:`ReadOnlyArtifactStore` (reads only).

:class:`ReadOnlyDashboard` also rewrites two things in the study page's JSON (the file is not
touched): the note starts with a line saying the page is read-only, and the "Best Trial" card
lists the best trial's blend (its ``blend`` user attribute, in class order) instead of the
sampler's ``u1``, ``u2`` (optuna-dashboard shows a best trial's parameters there; meltcast's
parameters are the coordinates of :class:`meltcast.simplex.SimplexMap`, which mean nothing to a
reader).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from meltcast.errors import MeltcastError
from meltcast.materials import HMX_CLASSES
from meltcast.study.storage import read_only_url

__all__ = ["READ_ONLY_REASON", "ReadOnlyDashboard", "ReadOnlyArtifactStore", "bind_server", "dashboard_app",
           "serve"]

#: The reason a refused write shows in the dashboard (and its log).
READ_ONLY_REASON = ("meltcast dashboard is read-only: the study file is never changed (deleting, renaming, "
                    "notes, attributes and uploads are refused)")
#: The line the study note starts with in the dashboard.
READ_ONLY_NOTE = ("> **Read-only**: served by `meltcast dashboard`, which refuses every change "
                  "(the trash icon, notes, uploads); the study file is never written.\n\n")

_READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_STUDY_DETAIL = re.compile(r"^/api/studies/(\d+)$")


class ReadOnlyArtifactStore:
    """An Optuna artifact store that reads from ``store`` and refuses writes and removals."""

    def __init__(self, store):
        self._store = store

    def open_reader(self, artifact_id: str):
        return self._store.open_reader(artifact_id)

    def write(self, artifact_id: str, content_body) -> None:
        raise PermissionError(READ_ONLY_REASON)

    def remove(self, artifact_id: str) -> None:
        raise PermissionError(READ_ONLY_REASON)


class ReadOnlyDashboard:
    """WSGI middleware over optuna-dashboard's app: refuses every write request, marks the note
    read-only and shows the best trial's blend (see the module docstring).

    Parameters
    ----------
    app : WSGI application
        ``optuna_dashboard.wsgi(...)``.
    storage : optuna.storages.BaseStorage
        The (read-only) storage the app serves, to read the best trial's blend.
    """

    def __init__(self, app, storage):
        self.app, self.storage = app, storage

    def __call__(self, environ, start_response):
        method = environ.get("REQUEST_METHOD", "GET").upper()
        if method not in _READ_METHODS:
            body = json.dumps({"reason": READ_ONLY_REASON}).encode()
            print(f"meltcast dashboard: refused {method} {environ.get('PATH_INFO', '')} (read-only)",
                  file=sys.stderr)
            start_response("403 Forbidden", [("Content-Type", "application/json"),
                                              ("Content-Length", str(len(body)))])
            return [body]
        if method == "GET" and _STUDY_DETAIL.match(environ.get("PATH_INFO", "").rstrip("/")):
            return self._study_detail(environ, start_response)
        return self.app(environ, start_response)

    def _study_detail(self, environ, start_response):
        seen = {}

        def keep(status, headers, exc_info=None):
            seen["status"], seen["headers"] = status, headers
            return lambda data: None  # optuna-dashboard (bottle) returns its body, never write()s

        it = self.app(environ, keep)
        try:
            body = b"".join(it)
        finally:
            if hasattr(it, "close"):
                it.close()
        headers = seen["headers"]
        enc = {k.lower(): v for k, v in headers}.get("content-encoding", "")
        if seen["status"].startswith("200") and not enc:
            try:
                data = json.loads(body)
            except ValueError:
                data = None
            if isinstance(data, dict):
                self.rewrite(data)
                body = json.dumps(data).encode()
        headers = [(k, v) for k, v in headers if k.lower() != "content-length"] + [("Content-Length", str(len(body)))]
        start_response(seen["status"], headers)
        return [body]

    def rewrite(self, data: dict) -> dict:
        """Mark the note read-only and put the blend in the best trials' parameters (in place)."""
        note = data.get("note")
        if isinstance(note, dict):
            note["body"] = READ_ONLY_NOTE + (note.get("body") or "")
        for t in data.get("best_trials") or []:
            try:
                blend = self.storage.get_trial(t["trial_id"]).user_attrs.get("blend")
            except Exception:  # a trial that cannot be read keeps its parameters
                continue
            if not isinstance(blend, dict) or not t.get("params"):
                continue
            template = t["params"][0]
            t["params"] = [dict(template, name=f"{c.name} (wt%)", param_internal_value=float(blend[c.name]),
                                param_external_value=f"{100 * float(blend[c.name]):.1f}",
                                param_external_pytyp="<class 'float'>")
                           for c in HMX_CLASSES if c.name in blend]
        return data


def bind_server(host: str, port: int):
    """A threaded WSGI server bound to ``host:port`` (the app is set later), so that a busy or
    invalid port is a one-line :class:`MeltcastError` before any study is opened."""
    from socketserver import ThreadingMixIn
    from wsgiref.simple_server import WSGIRequestHandler, WSGIServer

    if not isinstance(port, int) or not (0 <= port <= 65535):
        raise MeltcastError(f"--port {port!r} must be an integer in 0..65535")

    class Server(ThreadingMixIn, WSGIServer):
        daemon_threads = True

    try:
        return Server((host, port), WSGIRequestHandler)
    except OSError as exc:
        import errno

        why = "is in use" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror or exc})"
        raise MeltcastError(f"port {port} on {host} {why}: choose another with --port") from None


def dashboard_app(url: str, path: Path | None, artifacts: Path | None):
    """The read-only optuna-dashboard app for storage ``url`` (the SQLite ``path`` is opened
    read-only) with the artifacts in ``artifacts`` (a folder, or None)."""
    import optuna
    import optuna_dashboard
    from optuna.artifacts import FileSystemArtifactStore

    # skip_table_creation: a reader creates nothing (on SQLite's read-only URI it could not)
    storage = optuna.storages.RDBStorage(read_only_url(path) if path is not None else url,
                                         skip_compatibility_check=True, skip_table_creation=True)
    store = None
    if artifacts is not None and artifacts.is_dir():
        store = ReadOnlyArtifactStore(FileSystemArtifactStore(str(artifacts)))
    app = optuna_dashboard.wsgi(storage, artifact_store=store)
    return ReadOnlyDashboard(app, storage)


def serve(server, app) -> None:
    """Serve ``app`` on the bound ``server`` until Ctrl-C (which ends it quietly)."""
    server.set_app(app)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
