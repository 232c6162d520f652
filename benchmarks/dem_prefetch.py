"""The contact loop with and without its partner prefetch, on settled mono beds of growing N.

    python benchmarks/dem_prefetch.py [--sizes 2000,18000,50000,200000] [--reps 7] [--threads 1]

The contact loop (:func:`meltcast.dem.kernels.compute_forces`) prefetches the partner rows of
the pair ``PREFETCH_AHEAD`` places ahead on lists longer than ``PREFETCH_MIN_PAIRS``
(:mod:`meltcast.dem.prefetch`). The switch is the last field of the work tuple
(:func:`~meltcast.dem.kernels.force_work`), so this script times the same compiled loop with the
hint forced off and on, alternated batch by batch (the minimum of ``--reps`` batches, each about
two million list pairs), on the peers' mono bed settled once at N = 2,000 and tiled k x k (the
beds of ``benchmarks/dem_scaling.py``: the same depth, contacts and list pairs per particle at
every N). It checks that both give the same bits, and prints ns per list pair, the ratio, and
whether the shipped threshold turns the hint on at that N. Rows go to
``benchmarks/results/dem_prefetch.json``. Run it on a quiet machine: a few minutes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
OUT = ROOT / "benchmarks" / "results" / "dem_prefetch.json"


def tiled_bed(base: str, n: int):
    """The settled 2,000-sphere bed in ``base`` tiled to ``n`` spheres, 200 steps run (contacts
    found again, springs loaded)."""
    import dem_scaling as DS

    from meltcast.dem.engine import Container, Simulation

    z = np.load(base)
    k = int(round(math.sqrt(n / DS.BASE_N)))
    if k * k * DS.BASE_N != n:
        raise SystemExit(f"N = {n} is not 2,000 k^2")
    L = float(z["L"])
    shifts = np.array([(ix * L, iy * L, 0.0) for ix in range(k) for iy in range(k)])
    pos = (z["pos"][None, :, :] + shifts[:, None, :]).reshape(-1, 3)
    sim = Simulation.from_spheres(pos, np.tile(z["rad"], k * k), DS.material(),
                                  Container("periodic", (k * L, k * L)), spatial_sort=True)
    sim.run(200)
    return sim


def time_loop(sim, reps: int) -> dict:
    from meltcast.dem import kernels as K

    start, nbr, hist, _ = sim._nl
    n = sim.srad.size

    def caller(ahead: bool):
        work = K.force_work(start, nbr)[:-1] + (ahead,)
        F, T, info = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(3)
        h, wh = hist.copy(), sim.whist.copy()

        def f():
            K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega, sim.mass, start,
                             nbr, h, work, sim.walls, wh, sim.params, sim.t, F, T, info)
            return F, T, h

        return f

    off, on = caller(False), caller(True)
    a, b = off(), on()  # one call each from the same state: the same bits
    same = all(np.array_equal(x, y) for x, y in zip(a, b))
    calls = max(3, int(2e6 / nbr.size))
    t = {"off": [], "on": []}
    for _ in range(reps):
        for k, f in (("off", off), ("on", on)):
            t0 = time.perf_counter()
            for _ in range(calls):
                f()
            t[k].append((time.perf_counter() - t0) / calls)
    return {"N": n, "list_pairs": int(nbr.size), "calls_per_batch": calls, "reps": reps, "same_bits": same,
            "shipped_on": bool(nbr.size > K.PREFETCH_MIN_PAIRS),
            "ns_per_pair_off": 1e9 * min(t["off"]) / nbr.size, "ns_per_pair_on": 1e9 * min(t["on"]) / nbr.size,
            "speedup": min(t["off"]) / min(t["on"]),
            "speedup_median": float(np.median(t["off"]) / np.median(t["on"]))}


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)  # huge pages, as the meltcast DEM commands have
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="2000,18000,50000,200000", help="N, each 2,000 k^2 (comma-separated)")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    import numba

    import dem_scaling as DS

    from meltcast.dem import kernels as K

    numba.set_num_threads(a.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = str(Path(tmp) / "bed.npz")
        DS.worker_base(base, a.seed)
        for n in (int(x) for x in a.sizes.split(",")):
            rows.append(time_loop(tiled_bed(base, n), a.reps))
            r = rows[-1]
            print(f"  N={n}: off {r['ns_per_pair_off']:.1f}, on {r['ns_per_pair_on']:.1f} ns/pair "
                  f"({r['speedup']:.3f}x), same bits {r['same_bits']}", flush=True)
    print(f"\ncontact loop alone, {a.threads} thread(s), minimum of {a.reps} batches; "
          f"shipped: {K.PREFETCH_AHEAD} pairs ahead, on above {K.PREFETCH_MIN_PAIRS:,} list pairs")
    print("| N | list pairs | ns per pair, off | on | on / off speed-up | shipped |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['N']:,} | {r['list_pairs']:,} | {r['ns_per_pair_off']:.1f} | {r['ns_per_pair_on']:.1f} "
              f"| {r['speedup']:.2f}x | {'on' if r['shipped_on'] else 'off'} |")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"threads": a.threads, "prefetch_ahead": K.PREFETCH_AHEAD,
                               "prefetch_min_pairs": K.PREFETCH_MIN_PAIRS, "rows": rows}, indent=2))
    print(f"written {OUT.relative_to(ROOT)}")
    return 0 if all(r["same_bits"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
