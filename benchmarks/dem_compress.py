"""The compress protocol over wide size ranges: steps to jam and the jammed phi, with and without
mass scaling.

    python benchmarks/dem_compress.py [--c 0.3,0.5] [--n 1000,6000] [--mu 0,0.5] [--seeds 1,2] [--scaling off,on]

The scene is G-5 (50:30:20 by mass) with the HMX classes' log-sizes compressed by ``c`` about the
coarse median (:func:`meltcast.campaign.runs.reduced_classes`, as the campaign scenes do; c = 1
is the true sizes), packed by ``compress`` (no gravity, periodic cube, O'Hern et al.'s grow /
minimise / bisect with FIRE) once with the true masses and once with ``mass_scaling`` (every
body's mass times ``(R_max / R)^2``, so every sphere has the largest one's vibration period and
the step grows by the size ratio). ``--n`` gives one particle count per ``c`` (a cube must hold
more than two grown coarse spheres: the protocol refuses fewer and names the count).

Per run: the steps to the jammed state, the minimisations, how many of the jammed verdicts the
step budget of one minimisation (300,000 steps) gave rather than an energy plateau (a verdict by
budget is a minimisation that had not converged), the largest size ratio and the jammed phi.
Step counts, not wall times, are the figure (the wall is printed for scale). One JSON row per
run is appended to ``benchmarks/results/dem_compress.jsonl`` as it finishes; runs already there
(same c, N, mu, seed, scaling) are skipped, so an interrupted invocation resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "dem_compress.jsonl"


def run(c: float, n: int, mu: float, seed: int, scaling: bool) -> dict:
    from meltcast import __version__
    from meltcast.campaign.runs import reduced_classes
    from meltcast.dem.pack import Protocol, pack
    from meltcast.materials import HMX_CLASSES, Blend

    blend = Blend((0.5, 0.3, 0.2), reduced_classes(HMX_CLASSES, c))
    t = time.perf_counter()
    r = pack(blend=blend, n_particles=n, protocol="compress", friction=mu, seed=seed, mass_scaling=scaling)
    wall = time.perf_counter() - t
    h = r.history
    return {"c": c, "N": n, "mu": mu, "seed": seed, "mass_scaling": scaling, "code_version": __version__,
            "size_ratio": float(r.radii.max() / r.radii.min()), "phi": r.phi_core, "steps": r.n_steps,
            "minimisations": len(h), "jammed_verdicts": sum(x["jammed"] for x in h),
            "verdicts_by_budget": sum(x["jammed"] and x["min_steps"] >= Protocol._MIN_BUDGET for x in h),
            "longest_minimisation": max(x["min_steps"] for x in h), "first_dphi": abs(h[0]["dphi"]),
            "dt_s": r.dt, "wall_s": wall}


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c", default="0.3,0.5", help="size exponents, one scene each")
    ap.add_argument("--n", default="1000,6000", help="particle count per size exponent")
    ap.add_argument("--mu", default="0,0.5")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--scaling", default="off,on", help="mass scaling off, on or both")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    import numba

    numba.set_num_threads(a.threads)
    cs = [float(x) for x in a.c.split(",")]
    ns = [int(x) for x in a.n.split(",")]
    if len(ns) != len(cs):
        raise SystemExit("--n needs one particle count per --c")
    done = [json.loads(ln) for ln in OUT.read_text().splitlines() if ln.strip()] if OUT.exists() else []
    key = ("c", "N", "mu", "seed", "mass_scaling")
    for c, n in zip(cs, ns):
        for mu in (float(x) for x in a.mu.split(",")):
            for seed in (int(x) for x in a.seeds.split(",")):
                for scaling in (x.strip() == "on" for x in a.scaling.split(",")):
                    want = (c, n, mu, seed, scaling)
                    if any(tuple(r[k] for k in key) == want for r in done):
                        continue
                    r = run(c, n, mu, seed, scaling)
                    print(json.dumps(r), flush=True)
                    OUT.parent.mkdir(parents=True, exist_ok=True)
                    with OUT.open("a") as f:
                        f.write(json.dumps(r) + "\n")
                    done.append(r)
    print("\n| c | size ratio | N | mu | seed | mass scaling | steps to jam | minimisations | jammed verdicts "
          "(by budget) | longest minimisation | phi jammed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in sorted(done, key=lambda r: tuple(r[k] for k in key)):
        print(f"| {r['c']:g} | {r['size_ratio']:.1f} | {r['N']:,} | {r['mu']:g} | {r['seed']} "
              f"| {'on' if r['mass_scaling'] else 'off'} | {r['steps']:,} | {r['minimisations']} "
              f"| {r['jammed_verdicts']} ({r['verdicts_by_budget']}) | {r['longest_minimisation']:,} "
              f"| {r['phi']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
