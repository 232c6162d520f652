"""Wall time of ``optimize --solids 0.7 --shear 10 --quiet`` end to end, fresh study each run.

    python benchmarks/optimize_time.py [--repeat 5] [--ref GITREV] [--resume]

Each run is a new process in a new temporary working directory (so ``studies/`` starts empty:
a fresh study, its SQLite file created, the note, figures and result artifact stored), timed
from process start to exit: interpreter start, imports, the 150 trials, the polish trial, the
report figures and the writes. ``--resume`` also times a second run in the same directory
(it resumes the study and adds 151 trials). ``--ref GITREV`` times that commit too, exported with
``git archive`` into a temporary folder and run from its ``src/`` with this environment's
packages (``PYTHONPATH``; no git state changes); runs of the two trees alternate (A B A B), so a
machine shared with other work slows both alike. Prints the median, min and max and writes
``benchmarks/results/optimize_time.json``. The issue's "before" is ``--ref 966eb4e``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["optimize", "--solids", "0.7", "--shear", "10", "--quiet"]
# the console script's entry point, run by this interpreter from a chosen source tree
RUN = "import sys; from meltcast.cli import main; sys.exit(main(sys.argv[1:]))"
CHECK = "import meltcast, sys; print(meltcast.__file__)"


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def _env(src: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), PYTHONDONTWRITEBYTECODE="1")
    env.pop("MELTCAST_SCHEDULER", None)
    return env


def _trials(workdir: Path) -> int:
    """Trials in the study file the run left (a run that saved nothing is an error)."""
    files = list((workdir / "studies").glob("*.db"))
    if len(files) != 1:
        raise SystemExit(f"expected one study file in {workdir}/studies, found {len(files)}")
    with sqlite3.connect(files[0]) as con:
        return int(con.execute("select count(*) from trials where state = 'COMPLETE'").fetchone()[0])


def _time_run(src: Path, workdir: Path) -> tuple[float, int]:
    """``(wall s, completed trials in the study afterwards)`` of one ``optimize`` process."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", RUN, *ARGS], cwd=workdir, env=_env(src), capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"optimize failed in {workdir} (source {src}):\n{p.stderr}")
    return wall, _trials(workdir)


def _summary(xs: list[float]) -> dict:
    return {"median_s": statistics.median(xs), "min_s": min(xs), "max_s": max(xs), "runs_s": xs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per tree (default 5)")
    ap.add_argument("--ref", default=None, metavar="GITREV", help="also time this commit (e.g. 966eb4e)")
    ap.add_argument("--resume", action="store_true", help="also time a resumed run after each fresh one")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "optimize_time.json"))
    a = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="meltcast-optimize-time-"))
    trees = {"current": ROOT / "src"}
    try:
        if a.ref:
            ref_root = tmp / "ref"
            ref_root.mkdir()
            archive = subprocess.run(["git", "archive", a.ref], cwd=ROOT, capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(ref_root)], input=archive, check=True)
            trees[f"ref {a.ref}"] = ref_root / "src"
        for label, src in trees.items():  # each tree imports its own meltcast, not the installed one
            where = subprocess.run([sys.executable, "-c", CHECK], env=_env(src), capture_output=True,
                                   text=True, check=True).stdout.strip()
            if not Path(where).resolve().is_relative_to(src.resolve()):
                raise SystemExit(f"{label}: meltcast imported from {where}, not from {src}")
        times = {label: {"fresh": [], "resume": []} for label in trees}
        trials = {label: {} for label in trees}
        load = [os.getloadavg()[0]]
        for i in range(a.repeat):
            for label, src in trees.items():  # alternate the trees: A B A B
                wd = tmp / f"run-{i}-{label.replace(' ', '-')}"
                wd.mkdir()
                wall, n = _time_run(src, wd)
                times[label]["fresh"].append(wall)
                trials[label]["fresh"] = n
                line = f"run {i + 1}/{a.repeat} {label:<14} fresh {wall:6.2f} s ({n} trials)"
                if a.resume:
                    wall, n = _time_run(src, wd)
                    times[label]["resume"].append(wall)
                    trials[label]["resume"] = n
                    line += f", resumed {wall:6.2f} s ({n} trials)"
                print(line, flush=True)
                shutil.rmtree(wd, ignore_errors=True)
            load.append(os.getloadavg()[0])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"\noptimize {' '.join(ARGS[1:])}: wall time per run, {a.repeat} runs per tree "
          f"({os.cpu_count()} CPUs, 1-min load average {min(load):.2f}..{max(load):.2f})")
    print(f"  {'tree':<16} {'kind':<7} {'median s':>9} {'min s':>7} {'max s':>7}")
    out = {}
    for label in trees:
        out[label] = {}
        for kind in ("fresh", "resume"):
            xs = times[label][kind]
            if xs:
                out[label][kind] = {**_summary(xs), "trials_after": trials[label][kind]}
                s = out[label][kind]
                print(f"  {label:<16} {kind:<7} {s['median_s']:9.2f} {s['min_s']:7.2f} {s['max_s']:7.2f}")
    if a.ref:
        ref = f"ref {a.ref}"
        for kind in ("fresh", "resume"):
            if kind in out[ref]:
                r = out[ref][kind]["median_s"] / out["current"][kind]["median_s"]
                print(f"  {kind}: current is {r:.1f}x faster than {a.ref} (medians)")
    result = {
        "command": " ".join(ARGS), "repeat": a.repeat, "ref": a.ref,
        "current_commit": _git("rev-parse", "--short", "HEAD") + (" (+ uncommitted changes)"
                                                               if _git("status", "--porcelain", "--", "src") else ""),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_1min": load},
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "trees": out,
    }
    path = Path(a.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
