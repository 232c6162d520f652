"""What two threads can gain on this machine at all, to read the DEM's thread figures by.

    python benchmarks/machine_scaling.py [--repeats 2]

Three Numba kernels, each timed on 1 and 2 threads, alternated ``--repeats`` times:

- ``compute``: a chain of square roots per element, no memory traffic to speak of (the ideal
  two-thread gain is 2.0x);
- ``cache``: a streaming triad ``a = b + 1.5 c`` over 4.8 MB, more than a core's L2 and less than
  the L3: the traffic a 10,000-sphere DEM step makes (spheres and pair rows ~5 MB), swept 100
  times inside one parallel launch;
- ``memory``: the same triad over 480 MB (main memory, the STREAM-triad pattern; McCalpin,
  IEEE TCCA Newsletter, Dec 1995).

Rates are elements per second (compute) and GB/s counting 24 bytes an element (triads). The DEM
step is mostly cache- and memory-bound, so where ``cache`` and ``memory`` gain little on two
threads, so does the DEM, whatever the code. Writes ``benchmarks/results/machine_scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

RES = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


@njit(parallel=True, cache=True)
def _compute(a):
    s = 0.0
    for i in prange(a.size):
        x = a[i]
        for _ in range(200):
            x = math.sqrt(x * x + 1.0) - 0.999
        s += x
    return s


@njit(parallel=True, cache=True)
def _triad(a, b, c, sweeps):
    """``sweeps`` passes of the triad inside one parallel launch (each thread streams its own
    blocks, so the launch's own cost does not enter the rate)."""
    nb = 64
    step = (a.size + nb - 1) // nb
    for k in prange(nb):
        lo, hi = k * step, min(a.size, (k + 1) * step)
        for _ in range(sweeps):
            for i in range(lo, hi):
                a[i] = b[i] + 1.5 * c[i]


def _time(f, reps: int) -> float:
    f()
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(reps):
            f()
        best = min(best, (time.perf_counter() - t) / reps)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    cases = {}
    x = rng.random(1_000_000)
    cases["compute"] = (lambda: _compute(x), 1, x.size, "elements/s")
    for name, n, sweeps in (("cache", 200_000, 100), ("memory", 20_000_000, 1)):
        arrs = (np.zeros(n), rng.random(n), rng.random(n))
        cases[name] = ((lambda arrs=arrs, sweeps=sweeps: _triad(*arrs, sweeps)), 2, sweeps * 24 * n / 1e9, "GB/s")
    rows = []
    for name, (f, reps, size, unit) in cases.items():
        rates = {1: [], 2: []}
        for _ in range(a.repeats):
            for t in (1, 2):
                numba.set_num_threads(t)
                rates[t].append(size / _time(f, reps))
        gain = [r2 / r1 for r1, r2 in zip(rates[1], rates[2])]
        rows.append({"kernel": name, "unit": unit, "one_thread": rates[1], "two_threads": rates[2], "gain": gain})
        print(f"{name:8s} 1 thread {', '.join(f'{v:.3g}' for v in rates[1])} {unit};  2 threads "
              f"{', '.join(f'{v:.3g}' for v in rates[2])};  gain {', '.join(f'{g:.2f}' for g in gain)}")
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "machine_scaling.json").write_text(json.dumps({"numba_threads": numba.config.NUMBA_NUM_THREADS, "cpu_count": os.cpu_count(),
                                                          "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                                          "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
