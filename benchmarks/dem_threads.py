"""Thread scaling of the DEM engine, on a quiet machine and beside one competing busy process.

    python benchmarks/dem_threads.py [--sizes 2000,10000] [--layers default,omp-active,omp-passive,workqueue,tbb]
                                     [--seconds 1.5] [--repeats 3]

For each bed size N the peers' mono scene (``../shared/peers/common.py``, d = 1 mm, mu = 0.5,
Hertz) is settled once (0.3 s simulated, as ``dem_profile.py``); then, for each threading
configuration, a fresh worker process loads that bed, runs 300 steps (springs form again) and
times ``Simulation.run`` on 1 and on 2 threads, alternately, ``--repeats`` times each, quiet and
again while ``python -c 'while True: pass'`` keeps one core busy (started before the worker,
killed right after it). A worker also checks that both thread counts end at bit-identical
positions.

Configurations (environment of the worker; meltcast's own default is ``default``):

- ``default``: nothing set, i.e. what ``import meltcast.dem`` chooses.
- ``omp-active`` / ``omp-passive``: GNU OpenMP with ``OMP_WAIT_POLICY=ACTIVE`` (waiting threads
  spin) or ``PASSIVE`` (they sleep at once).
- ``workqueue``: Numba's portable layer.
- ``tbb``: Intel TBB, where ``import tbb``'s libraries are found (``pip install tbb``; or
  ``--tbb-lib DIR`` holding ``libtbb.so.12``); reported unavailable otherwise.

Prints a table (particle-steps/s, median over repeats; speed-up of 2 threads over 1; "on 2": the
share of the 2-thread timing's steps that the engine's governor ran on two threads, the rest on
one, median over repeats) and writes ``benchmarks/results/dem_threads.json``. Timings on a shared machine are noisy: run it on
a quiet one for figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEERS = Path(os.environ.get("PEERS_DIR", ROOT.parent / "shared" / "peers"))
OUT = ROOT / "benchmarks" / "results" / "dem_threads.json"

LAYERS = {
    "default": {},
    "omp-active": {"NUMBA_THREADING_LAYER": "omp", "OMP_WAIT_POLICY": "ACTIVE"},
    "omp-passive": {"NUMBA_THREADING_LAYER": "omp", "OMP_WAIT_POLICY": "PASSIVE"},
    "workqueue": {"NUMBA_THREADING_LAYER": "workqueue"},
    "tbb": {"NUMBA_THREADING_LAYER": "tbb"},
}
#: Variables a configuration may set; the worker starts with all of them removed.
CONTROLLED = ("NUMBA_THREADING_LAYER", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "NUMBA_NUM_THREADS")


def _scene(N):
    """The peers' mono scene of N spheres: positions, radii, box side, as dem_profile.py."""
    sys.path.insert(0, str(PEERS))
    import common

    d = 1e-3
    Vs = N * math.pi / 6 * d**3
    L = common.auto_L(Vs, d)
    H = Vs / (0.25 * L * L) + d
    pos, rad = common.make_spheres(N, 0, d, 1.0, L, H, 1)
    return pos, rad, L


def _simulation(pos, rad, L, sort):
    from meltcast.dem.engine import Container, Material, Simulation

    return Simulation.from_spheres(pos, rad, Material(density=1910.0), Container("periodic", (L, L)),
                                   spatial_sort=sort)


def settle(N, path):
    """Worker: settle the scene on 2 threads and save the bed (internal order) to ``path``."""
    import meltcast.dem  # noqa: F401  (first: it picks the threading layer before numba starts one)
    import numba
    import numpy as np

    numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    pos, rad, L = _scene(N)
    sim = _simulation(pos, rad, L, True)
    sim.run(int(0.3 / sim.dt))
    np.savez(path, pos=sim.pos, vel=sim.vel, omega=sim.omega, rad=sim.srad, L=L, t=sim.t)


def measure(path, seconds, repeats):
    """Worker: particle-steps/s on 1 and 2 threads from the saved bed; prints one JSON line."""
    import meltcast.dem  # noqa: F401  (first: set_num_threads below starts the threading layer)
    import numba
    import numpy as np

    z = np.load(path)
    n_threads = (1, 2)

    def fresh():
        sim = _simulation(z["pos"], z["rad"], float(z["L"]), False)  # already sorted
        sim.vel[:] = z["vel"]
        sim.omega[:] = z["omega"]
        sim.t = float(z["t"])
        return sim

    N = z["rad"].size
    rates = {n: [] for n in n_threads}
    shares = []
    ends = {}
    steps = None
    for rep in range(repeats):
        for n in n_threads:
            numba.set_num_threads(n)
            sim = fresh()
            sim.run(300)
            if steps is None:  # about `seconds` of one thread
                t0 = time.perf_counter()
                sim.run(200)
                steps = max(200, int(seconds * 200 / (time.perf_counter() - t0)))
                sim = fresh()
                sim.run(300)
            before = dict(sim._governor.steps_on)
            t0 = time.perf_counter()
            sim.run(steps)
            rates[n].append(N * steps / (time.perf_counter() - t0))
            if n > 1:  # the share of the timed steps the governor ran on n threads
                on = {k: v - before.get(k, 0) for k, v in sim._governor.steps_on.items()}
                shares.append(on.get(n, 0) / max(1, sum(on.values())))
            ends.setdefault(n, sim.pos.copy())
    identical = all(np.array_equal(ends[n_threads[0]], ends[n]) for n in n_threads)
    print(json.dumps({"layer": numba.threading_layer(), "steps": steps, "identical": bool(identical),
                      "rates": {str(n): rates[n] for n in n_threads},
                      "share_on_2": shares}))


def _worker_env(layer, tbb_lib):
    env = {k: v for k, v in os.environ.items() if k not in CONTROLLED}
    env.update(LAYERS[layer])
    env["NUMBA_NUM_THREADS"] = "2"
    if layer == "tbb" and tbb_lib:
        env["LD_LIBRARY_PATH"] = f"{tbb_lib}:{env.get('LD_LIBRARY_PATH', '')}"
    return env


def run_worker(args, env, busy):
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        time.sleep(0.2 if busy else 0.0)
        r = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True, text=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def _median(xs):
    xs = sorted(xs)
    k = len(xs) // 2
    return xs[k] if len(xs) % 2 else 0.5 * (xs[k - 1] + xs[k])


def main():
    from meltcast.hugepages import reexec

    # huge pages for the DEM arrays, as the meltcast commands have (MELTCAST_HUGEPAGES=0: without)
    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="2000,10000")
    ap.add_argument("--layers", default="default,omp-active,omp-passive,workqueue,tbb")
    ap.add_argument("--seconds", type=float, default=1.5, help="length of one timing, s")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tbb-lib", default=None, help="folder with libtbb.so.12 (else: found as installed)")
    ap.add_argument("--worker", choices=("settle", "measure"), help=argparse.SUPPRESS)
    ap.add_argument("--bed", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker == "settle":
        return settle(int(a.sizes), a.bed)
    if a.worker == "measure":
        return measure(a.bed, a.seconds, a.repeats)

    sizes = [int(s) for s in a.sizes.split(",")]
    layers = [s for s in a.layers.split(",") if s]
    unknown = [s for s in layers if s not in LAYERS]
    if unknown:
        ap.error(f"unknown layer {unknown[0]!r}; known: {', '.join(LAYERS)}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for N in sizes:
            bed = str(Path(tmp) / f"bed{N}.npz")
            r = subprocess.run([sys.executable, __file__, "--worker", "settle", "--sizes", str(N), "--bed", bed],
                               env=_worker_env("default", None))
            if r.returncode != 0:
                sys.exit(f"settling N = {N} failed")
            for layer in layers:
                for busy in (False, True):
                    res = run_worker(["--worker", "measure", "--bed", bed, "--seconds", str(a.seconds),
                                      "--repeats", str(a.repeats)], _worker_env(layer, a.tbb_lib), busy)
                    row = {"N": N, "config": layer, "load": "busy" if busy else "quiet", **res}
                    if "rates" in res:
                        one, two = _median(res["rates"]["1"]), _median(res["rates"]["2"])
                        row.update(one_thread=one, two_threads=two, speedup=two / one)
                    rows.append(row)
                    _print_row(row)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"command": "python benchmarks/dem_threads.py " + " ".join(sys.argv[1:]),
                               "scene": "peers mono, d = 1 mm, mu = 0.5, Hertz, settled 0.3 s",
                               "cpus": os.cpu_count(), "rows": rows}, indent=1) + "\n")
    print(f"\nwrote {OUT.relative_to(ROOT)}")


_HEADER = False


def _print_row(r):
    global _HEADER
    if not _HEADER:
        print(f"| {'N':>6} | {'config':<12} | {'load':<5} | {'layer':<9} | {'1 thread':>9} | {'2 threads':>9} | "
              f"{'2/1':>5} | same | on 2 |")
        print(f"|{'-' * 8}|{'-' * 14}|{'-' * 7}|{'-' * 11}|{'-' * 11}|{'-' * 11}|{'-' * 7}|------|------|")
        _HEADER = True
    if "error" in r:
        print(f"| {r['N']:>6} | {r['config']:<12} | {r['load']:<5} | unavailable: {r['error'][:60]}")
        return
    print(f"| {r['N']:>6} | {r['config']:<12} | {r['load']:<5} | {r['layer']:<9} | {r['one_thread']:9.3g} | "
          f"{r['two_threads']:9.3g} | {r['speedup']:5.2f} | {'yes' if r['identical'] else 'NO'}  | "
          f"{100 * _median(r.get('share_on_2') or [math.nan]):3.0f}% |", flush=True)


if __name__ == "__main__":
    main()
