"""Steps to settle, measured: the true-size-ratio clouds of ``dem_scaling.py`` poured to rest.

    python benchmarks/dem_settle.py [--kinds poly,bi7.5,bi42,mono] [--n 10000] [--threads 2] [--seed 1] [--t-max 1]

``benchmarks/dem_scaling.py`` (b) *estimates* the steps a scene at the true HMX size ratios needs
to settle (a measured mono settle scaled by each cloud's free-fall time). This script measures
them: each scene's loose cloud (``dem_scaling.build_scene``: phi = 0.3 in a periodic cell; ``poly``
is G-5 with the HMX classes at their true sizes, S-1 cut below 24 um, diameters 52 apart) falls
under gravity until the peers' rest rule holds, with each sphere's own diameter in it: the
translational kinetic energy below 1e-5 of sum(m g d), checked every 0.01 s of simulated time,
after at least 0.05 s (given up after ``--t-max``, 1 s). A scene that the overlap guard stops is
run again at half the step (up to a quarter), and each failure is kept in its row: a guard that
stops every step at the same instant marks an overloaded contact, not a step too long. Reported
per scene: the steps and simulated time to rest, wall time and cost per particle-step on the
thread count given, list rebuilds, and the settled bed's packing fraction (``measure_packing``:
bulk, and core where the bed is deep enough to have one).

One JSON row per scene is appended to ``benchmarks/results/dem_settle.jsonl`` as it finishes, and
a scene already there (same kind, N, seed, threads) is not run again, so an interrupted run
starts again at the scene it was on (a scene itself is not checkpointed). At N = 10,000 the mono
and ratio-7.5 scenes take minutes, the true-size poly scene more than half an hour.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
OUT = ROOT / "benchmarks" / "results" / "dem_settle.jsonl"


def settle(kind: str, n: int, seed: int, threads: int, dt_scale: float = 1.0, t_max: float = 1.0) -> dict:
    import numba

    import dem_scaling as DS

    from meltcast import __version__
    from meltcast.dem.engine import Simulation
    from meltcast.dem.measure import measure_packing

    numba.set_num_threads(threads)
    sim, H = DS.build_scene(kind, n, seed, 0.3, pour=False)
    if dt_scale != 1.0:  # the same cloud, a shorter step
        sim = Simulation.from_spheres(sim.spos, sim.srad, DS.material(), sim.container, spatial_sort=True,
                                      dt_scale=dt_scale)
    d = 2.0 * sim.srad
    check = max(1, int(round(0.01 / sim.dt)))
    potref = float(np.sum(sim.mass * 9.81 * d))  # one sphere a body: masses and diameters align
    r0 = sim.rebuilds
    t0 = time.perf_counter()
    ke_ratio = math.inf
    while True:
        sim.run(check)
        ke_ratio = 0.5 * float(np.sum(sim.mass * np.sum(sim.vel**2, axis=1))) / potref
        print(f"    {kind} t = {sim.time:.3f} s, {sim.steps} steps, KE / sum(m g d) = {ke_ratio:.2e}, "
              f"{time.perf_counter() - t0:.0f} s wall", flush=True)
        if (sim.time >= 0.05 and ke_ratio < 1e-5) or sim.time >= t_max:
            break
    wall = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a shallow bed has no core: NaN, said in the row
        m = measure_packing(sim.spos, sim.srad, sim.container)
    return {"kind": kind, "N": n, "seed": seed, "threads": threads, "code_version": __version__, "dt_scale": dt_scale,
            "size_ratio": float(d.max() / d.min()), "d_min_um": 1e6 * float(d.min()), "dt_s": sim.dt, "t_max_s": t_max,
            "cloud_height_m": H, "cell_m": float(sim.params.lx), "rested": bool(ke_ratio < 1e-5),
            "ke_ratio": ke_ratio, "t_settle_s": sim.time, "steps": sim.steps, "rebuilds": sim.rebuilds - r0,
            "wall_s": wall, "s_per_particle_step": wall * threads / (n * sim.steps),
            "phi_bulk": float(m.phi_bulk), "phi_core": float(m.phi_core)}


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="poly,bi7.5,bi42,mono")
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--t-max", type=float, default=1.0, help="simulated seconds after which a scene is given up")
    a = ap.parse_args()
    done = []
    if OUT.exists():
        done = [json.loads(ln) for ln in OUT.read_text().splitlines() if ln.strip()]
    for kind in a.kinds.split(","):
        if any((r["kind"], r["N"], r["seed"], r["threads"]) == (kind, a.n, a.seed, a.threads) for r in done):
            print(f"  {kind} N={a.n}: already in {OUT.name}", flush=True)
            continue
        from meltcast.dem.engine import UnstableSimulationError

        failed = []
        for dt_scale in (1.0, 0.5, 0.25):  # the engine's guard says when the step is too long
            try:
                r = settle(kind, a.n, a.seed, a.threads, dt_scale, a.t_max)
                break
            except UnstableSimulationError as e:
                print(f"  {kind} N={a.n} at dt scale {dt_scale}: {e}", flush=True)
                failed.append({"dt_scale": dt_scale, "error": str(e)})
        else:
            r = {"kind": kind, "N": a.n, "seed": a.seed, "threads": a.threads, "rested": False}
        r["unstable_at"] = failed  # the longer steps that the overlap guard stopped
        OUT.parent.mkdir(parents=True, exist_ok=True)
        with OUT.open("a") as f:
            f.write(json.dumps(r) + "\n")
        done.append(r)
    print("\n| scene | N | d max/min | dt scale | dt [s] | steps to rest | simulated [s] | rebuilds | wall [min] "
          "| threads | ns per particle-step x threads | phi bulk |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in done:
        if r["N"] == a.n and r["seed"] == a.seed and "steps" in r:
            print(f"| {r['kind']} | {r['N']:,} | {r['size_ratio']:.1f} | {r.get('dt_scale', 1.0):g} | {r['dt_s']:.2g} "
                  f"| {r['steps']:,}"
                  f"{'' if r['rested'] else ' (not at rest)'} | {r['t_settle_s']:.3f} | {r['rebuilds']:,} "
                  f"| {r['wall_s'] / 60:.1f} | {r['threads']} | {1e9 * r['s_per_particle_step']:.0f} "
                  f"| {r['phi_bulk']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
