"""Campaign throughput: the local process executor against a Dask cluster, same runs.

    python benchmarks/executors.py [--blends 8] [--workers 2] [--fidelity coarse]

Runs the same campaign (the first ``--blends`` blends of the default design, seed 1) three ways
into fresh datasets: local executor with one worker (the serial baseline), local executor with
``--workers`` processes, and a Dask ``LocalCluster`` (``local-dask``) with as many single-threaded
workers; checks the three datasets agree run for run, and reports runs per minute. Writes
``benchmarks/results/executors.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blends", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fidelity", default="coarse")
    a = ap.parse_args()
    from meltcast.campaign import FIDELITIES, Dataset, design, run_campaign
    from meltcast.campaign.executor import get_executor

    blends = design(28, 0)[: a.blends]
    fid = FIDELITIES[a.fidelity]
    rows, results = [], {}
    tmp = Path(tempfile.mkdtemp(prefix="meltcast-exec-"))
    for name, sched, workers in (("local, 1 worker", "local", 1), (f"local, {a.workers} workers", "local", a.workers),
                                 (f"dask LocalCluster, {a.workers} workers", "local-dask", a.workers)):
        ex = get_executor(sched, workers)
        ds = Dataset(tmp / f"{sched}-{workers}.csv")
        t = time.perf_counter()
        out = run_campaign(ds, blends, [1], fid, ex)
        wall = time.perf_counter() - t
        ex.close()
        results[name] = sorted((round(r["S-3"], 6), round(r["S-2"], 6), r["phi_core"]) for r in ds.rows())
        rows.append({"executor": name, "runs": out["ok"], "failed": out["failed"], "wall_s": wall,
                     "runs_per_min": 60 * out["ok"] / wall})
        print(rows[-1], flush=True)
    vals = list(results.values())
    same = all(v == vals[0] for v in vals)
    base = rows[0]["wall_s"]
    for r in rows:
        r["speedup_vs_serial"] = base / r["wall_s"]
    out = {"fidelity": fid.as_dict(), "blends": a.blends, "identical_datasets": same, "rows": rows}
    (ROOT / "benchmarks" / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "benchmarks" / "results" / "executors.json").write_text(json.dumps(out, indent=2))
    print("\n| executor | runs | wall [s] | runs/min | speed-up vs 1 worker |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['executor']} | {r['runs']} | {r['wall_s']:.1f} | {r['runs_per_min']:.1f} | {r['speedup_vs_serial']:.2f} |")
    print(f"datasets identical run for run: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
