"""Reports and dashboards of saved studies: a real browser renders the HTML, the dashboard serves
the study with its note, figures and artifacts, and bad study files are refused untouched."""

import hashlib
import json
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from wsgiref.util import setup_testing_defaults

import pytest

from meltcast.study import optimize

from .conftest import ROOT, script

ARTIFACTS = ROOT / "tests" / "artifacts"


@pytest.fixture(scope="module")
def saved_study(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    storage = f"sqlite:///{d / 'studies' / 's.db'}"
    (d / "studies").mkdir()
    res = optimize(0.7, 10.0, trials=30, study="s", storage=storage)
    return d / "studies" / "s.db", res


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("headless Chromium is required for the report test (apt-get install chromium; .ci/run installs it)")
    return exe


def _render(html: Path, screenshot: Path | None = None) -> str:
    exe = _chromium()
    base = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000"]
    if screenshot is not None:
        subprocess.run(base + ["--window-size=1200,5200", f"--screenshot={screenshot}", html.as_uri()],
                       capture_output=True, timeout=120, check=False)
    out = subprocess.run(base + ["--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    return out.stdout


def test_report_renders_in_a_real_browser(saved_study, tmp_path, cli_env):
    db, _ = saved_study
    before = _digest(db)
    out = subprocess.run([script("meltcast"), "report", str(db), "-o", str(tmp_path / "r.html"),
                          "--png", str(tmp_path / "png"), "--blend", "40:40:20"],
                         capture_output=True, text=True, env=cli_env)
    assert out.returncode == 0, out.stderr
    assert _digest(db) == before
    html = tmp_path / "r.html"
    assert "cdn.plot.ly" not in html.read_text()[:2000] and html.stat().st_size > 1_000_000  # plotly inlined
    ARTIFACTS.mkdir(exist_ok=True)
    dom = _render(html, ARTIFACTS / "report.png")
    assert 'data-js-errors=""' in dom
    for name in ("ternary", "ternary_std", "viscosity_solids", "viscosity_shear", "history", "verification", "castable"):
        # plotly marks a graph div it has drawn with the js-plotly-plot class and an SVG inside
        seg = dom.split(f'id="fig-{name}"', 1)
        assert len(seg) == 2, name
        assert "js-plotly-plot" in seg[0][-300:] + seg[1][:300], name
    assert dom.count('class="main-svg"') >= 7
    assert (ARTIFACTS / "report.png").stat().st_size > 10_000
    for f in ("ternary.png", "viscosity.png", "history_castable.png"):
        assert (tmp_path / "png" / f).stat().st_size > 10_000


def test_the_browser_check_catches_javascript_errors(tmp_path):
    from meltcast.report.core import _ERROR_HOOK

    p = tmp_path / "bad.html"
    p.write_text(f"<html><head>{_ERROR_HOOK}</head><body data-js-errors=''><script>undefinedThing()</script></body></html>")
    assert "undefinedThing" in _render(p)


def _wsgi_get(app, path):
    env = {}
    setup_testing_defaults(env)
    env["PATH_INFO"], _, env["QUERY_STRING"] = path.partition("?")
    status = {}
    body = b"".join(app(env, lambda s, h, e=None: status.setdefault("s", s)))
    return status["s"], json.loads(body)


def test_dashboard_api_serves_note_figures_and_artifacts(saved_study):
    import optuna_dashboard

    db, res = saved_study
    app = optuna_dashboard.wsgi(f"sqlite:///{db}")
    s, d = _wsgi_get(app, "/api/studies")
    assert s.startswith("200") and [x["study_name"] for x in d["study_summaries"]] == ["s"]
    sid = d["study_summaries"][0]["study_id"]
    s, d = _wsgi_get(app, f"/api/studies/{sid}?after=0")
    assert "Best blend" in d["note"]["body"] and "gp" in d["note"]["body"]
    assert {g["id"] for g in d["plotly_graph_objects"]} == {"ternary", "viscosity_solids"}
    assert [a["filename"] for a in d["artifacts"]] == ["result.json"]
    saved = json.loads((db.parent / "artifacts" / d["artifacts"][0]["artifact_id"]).read_text())
    assert saved["blend"] == res.to_dict()["blend"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dashboard_command_serves_on_loopback(saved_study, cli_env):
    db, _ = saved_study
    port = _free_port()
    p = subprocess.Popen([script("meltcast"), "dashboard", str(db), "--port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=cli_env)
    try:
        deadline = time.time() + 90  # generous: a loaded CI machine starts Python slowly
        while time.time() < deadline and p.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=5) as r:
                    d = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.2)
        else:
            pytest.fail(f"dashboard did not answer: {p.stderr.read1().decode()[-500:] if p.poll() is not None else ''}")
        assert d["study_summaries"][0]["study_name"] == "s"
    finally:
        p.terminate()
        p.wait(timeout=10)


def _empty_study(path: Path) -> None:
    import optuna

    optuna.create_study(study_name="empty", storage=f"sqlite:///{path}")


@pytest.mark.parametrize("case, message", [("missing", "does not exist"), ("corrupt", "cannot read"),
                                           ("empty", "no completed trials"), ("foreign", "not an SQLite")])
@pytest.mark.parametrize("command", ["report", "dashboard"])
def test_bad_studies_are_refused_and_left_untouched(tmp_path, cli_env, case, message, command):
    f = tmp_path / "x.db"
    if case == "corrupt":
        f.write_bytes(b"SQLite format 3\x00" + b"\x00garbage" * 50)
    elif case == "foreign":
        f.write_text("not a database\n")
    elif case == "empty":
        _empty_study(f)
    before = _digest(f) if f.exists() else None
    extra = ["-o", str(tmp_path / "r.html")] if command == "report" else ["--port", str(_free_port())]
    out = subprocess.run([script("meltcast"), command, str(f), *extra], capture_output=True, text=True,
                         env=cli_env, timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and message in out.stderr
    assert (_digest(f) if f.exists() else None) == before
    assert not (tmp_path / "r.html").exists()
