"""Throughput of a pour against the Verlet skin, relative to the shipped skin.

    python benchmarks/dem_skin.py [--n 2000] [--steps 20000] [--fractions 0.1,0.15,0.2,0.3] [--repeat 2]

The engine's neighbour list keeps pairs within ``2 r + skin`` and is rebuilt when a sphere has
moved half the skin (``Simulation(skin_fraction=...)``, the skin as a fraction of the smallest
diameter; shipped 0.2). A thin skin makes the list short and the rebuilds frequent, a thick one
the reverse. This pours the peer scene ``mono`` (``../shared/peers``: the spheres, material and
time step LIGGGHTS and YADE run) on one thread at each skin, the skins alternated in every
repeat so a shared machine slows all alike, and prints particle-steps per second and rebuilds,
each skin as a ratio to the shipped one in the same repeat. Writes
``benchmarks/results/dem_skin.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEERS = ROOT.parent / "shared" / "peers"
RES = ROOT / "benchmarks" / "results"
SHIPPED = 0.2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--fractions", default="0.1,0.15,0.2,0.3")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args(argv)
    try:
        fracs = [float(v) for v in a.fractions.split(",")]
    except ValueError:
        ap.error(f"--fractions {a.fractions!r}: expected numbers separated by commas")
    if SHIPPED not in fracs:
        fracs.append(SHIPPED)
    if a.n < 100 or a.steps < 100 or a.repeat < 1 or not all(0 < f <= 1 for f in fracs):
        ap.error("need --n >= 100, --steps >= 100, --repeat >= 1 and skin fractions in (0, 1]")
    sys.path.insert(0, str(PEERS))
    import common  # the peers' scene generator

    import numba

    from meltcast.dem.engine import Container, Material, Simulation

    numba.set_num_threads(1)
    P = common.params()
    d = P["d"]
    mat = Material(density=1910.0, youngs_modulus=P["E"], poisson=P["nu"], restitution=P["e"], friction=P["mu"])
    Vs = a.n * math.pi / 6 * d**3
    L = common.auto_L(Vs, d)
    pos, rad = common.make_spheres(a.n, 0, d, 1.0, L, Vs / (P["phi_init"] * L * L) + d, 1)
    cont = Container("periodic", (L, L))

    def sim(f):
        return Simulation.from_spheres(pos, rad, mat, cont, dt_fraction=P["dt_frac"], spatial_sort=True,
                                       skin_fraction=f)

    sim(SHIPPED).run(10)  # compile / load the cached kernels outside the timing
    runs = []
    for rep in range(a.repeat):
        row = {}
        for f in fracs:
            s = sim(f)
            s.run(a.steps)
            row[f] = {"psteps_per_s": a.n * s.steps / s.wall_s, "rebuilds": s.rebuilds}
        for f in fracs:
            row[f]["ratio_to_shipped"] = row[f]["psteps_per_s"] / row[SHIPPED]["psteps_per_s"]
            print(f"repeat {rep + 1}: skin {f:g} d  {row[f]['psteps_per_s'] / 1e6:.2f}e6 particle-steps/s  "
                  f"{row[f]['ratio_to_shipped']:.3f}x shipped  {row[f]['rebuilds']} rebuilds", flush=True)
        runs.append({str(f): v for f, v in row.items()})
    med = {str(f): statistics.median(r[str(f)]["ratio_to_shipped"] for r in runs) for f in fracs}
    print("median ratio to the shipped skin: " + ", ".join(f"{f} d {v:.3f}x" for f, v in med.items()))
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "dem_skin.json").write_text(json.dumps({"n": a.n, "steps": a.steps, "threads": 1, "scene": "peers mono",
                                                   "shipped": SHIPPED, "runs": runs, "median_ratio": med}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
