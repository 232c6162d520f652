"""Compress in two stages: the coarse skeleton first, the fines put in its voids, then the whole.

    python benchmarks/dem_two_stage.py [--c 0.5] [--n 6000] [--mu 0] [--seed 1] [--lam 0.8] [--d-min UM]

The one-stage ``compress`` (``benchmarks/dem_compress.py``) grows every particle of a random gas
in proportion to its radius, so over a wide size range each coarse surface sweeps the fines
ahead of it (G-5 at its true sizes: minimisations doubling every 0.016 in phi, docs/validation.md).
This tries the skeleton first:

1. the skeleton (classes S-3 and S-2) alone, compressed to jamming in the cube the whole scene
   would get (``pack``'s cube at ``phi_init``), with ``pack``'s compress protocol and settings;
2. every radius of the jammed skeleton shrunk by ``--lam`` about its centre, and the fines (S-1)
   put at random in its voids at their true size relative to it (random sequential addition,
   largest first, against the skeleton and the fines placed), so the sizes are the scene's;
3. the standard compress of the whole from there.

Per run: the steps of each stage, the skeleton's jammed phi, phi where stage 3 starts and the
jammed phi. Stage 3's minimisations are printed as they finish (a long run shows where its
steps go). One JSON row per run is appended to ``benchmarks/results/dem_two_stage.jsonl``.
Compare with the one-stage rows of ``dem_compress.jsonl`` (same c, N, mu, seed): G-5, the
classes' log-sizes compressed by ``c`` (c = 1: the true sizes; then ``--d-min 24`` and some
170,000 particles, as ``pack`` asks).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "dem_two_stage.jsonl"


def fill_voids(centres, radii, L, r_new, rng, tries=20_000):
    """Positions for spheres of radii ``r_new`` at random in the periodic cube of side ``L``,
    overlapping neither the spheres ``(centres, radii)`` nor each other (largest first). Exits
    with code 2 (one line on stderr) when a sphere finds no room in ``tries`` draws."""
    from scipy.spatial import cKDTree

    tree = cKDTree(centres, boxsize=L)
    rmax = float(radii.max())
    cell = 2.0 * float(r_new.max())
    nc = max(1, int(L // cell))
    grid = defaultdict(list)
    placed = np.empty((r_new.size, 3))
    out_r = np.empty(r_new.size)
    k_placed = 0
    for k in np.argsort(-r_new, kind="stable"):
        r = r_new[k]
        for _ in range(tries):
            x = rng.random(3) * L
            ids = tree.query_ball_point(x, r + rmax)
            if ids:
                dd = centres[ids] - x
                dd -= L * np.round(dd / L)
                if np.any(np.einsum("ij,ij->i", dd, dd) < (r + radii[ids]) ** 2):
                    continue
            g = np.floor(x / cell).astype(int) % nc
            near = [m for a in (-1, 0, 1) for b in (-1, 0, 1) for e in (-1, 0, 1)
                    for m in grid.get(((g[0] + a) % nc, (g[1] + b) % nc, (g[2] + e) % nc), ())]
            if near:
                dd = placed[near] - x
                dd -= L * np.round(dd / L)
                if np.any(np.einsum("ij,ij->i", dd, dd) < (r + out_r[near]) ** 2):
                    continue
            grid[tuple(g)].append(k_placed)
            placed[k_placed], out_r[k_placed] = x, r
            k_placed += 1
            break
        else:
            print(f"dem_two_stage.py: no room for a fine sphere of radius {r * 1e6:.3g} um after {tries} draws "
                  f"({k_placed} placed); try a smaller --lam", file=sys.stderr)
            raise SystemExit(2)
    return placed, out_r


def run(c: float, n: int, mu: float, seed: int, lam: float, d_min_um: float | None, threads: int) -> dict:
    import numba

    from meltcast import __version__, progress
    from meltcast.campaign.runs import reduced_classes
    from meltcast.dem import pack as P
    from meltcast.dem.engine import Container
    from meltcast.dem.insert import insert_random
    from meltcast.materials import HMX_CLASSES, Blend

    numba.set_num_threads(threads)
    kw = {} if d_min_um is None else {"d_min_um": d_min_um}
    blend = Blend((0.5, 0.3, 0.2), reduced_classes(HMX_CLASSES, c))
    scene, contact, settings = P.settings_from_keywords(blend=blend, n_particles=n, protocol="compress", friction=mu,
                                                        seed=seed, mass_scaling=True, **kw)
    rng = np.random.default_rng(seed)
    d, ci, _ = P.draw_sizes(scene, rng)
    skel = ci < 2
    L = (float(np.sum(math.pi / 6 * d**3)) / scene.phi_init) ** (1 / 3)
    cube = Container("cube", (L,))
    row = {"c": c, "N": n, "mu": mu, "seed": seed, "lam": lam, "d_min_um": d_min_um, "code_version": __version__,
           "size_ratio": float(d.max() / d.min()), "n_skeleton": int(skel.sum()), "n_fines": int((~skel).sum())}
    t0 = time.perf_counter()
    # 1: the skeleton alone
    pos, _ = insert_random(d[skel], cube, rng, height=L)
    sim = P.build_simulation(P.build_bodies(scene, d[skel], ci[skel]), pos, 0.5 * d[skel], contact, settings, cube, rng)
    P.simulate(sim, settings, quiet=True)
    grown = float(sim.srad.max() / (0.5 * d[skel].max()))
    row.update(stage1_steps=sim.steps, phi_skeleton=P._phi_cube(sim), skeleton_growth=grown)
    print(f"  skeleton: {sim.steps} steps, phi {row['phi_skeleton']:.4f}", flush=True)
    # 2: shrink by lam, the fines in the voids at their true size relative to the skeleton
    rs = sim.srad * lam
    placed, rf = fill_voids(sim.pos, rs, L, 0.5 * d[~skel] * grown * lam, rng)
    pos_all, rad_all = np.r_[sim.pos, placed], np.r_[rs, rf]
    cls_all = np.r_[ci[skel][sim.order], np.full(rf.size, 2)]
    sim2 = P.build_simulation(P.build_bodies(scene, 2 * rad_all, cls_all), pos_all, rad_all, contact, settings, cube,
                              rng)
    row["phi_stage3_start"] = P._phi_cube(sim2)
    print(f"  fines placed: {rf.size}, phi {row['phi_stage3_start']:.4f}", flush=True)
    # 3: the whole
    proto = P.Protocol(sim2, settings)
    seen = 0
    with progress.bar(None, "compress", quiet=True) as pb:  # silent: the minimisations are printed instead
        while not proto.step(pb):
            for h in proto.history[seen:]:
                print(f"    step {h['step']}: phi {h['phi']:.4f}, {'jammed' if h['jammed'] else 'unjammed'}, "
                      f"{h['min_steps']} steps, {time.perf_counter() - t0:.0f} s", flush=True)
            seen = len(proto.history)
    h = proto.history
    row.update(stage3_steps=sim2.steps, steps=sim.steps + sim2.steps, phi=P._phi_cube(sim2), minimisations=len(h),
               longest_minimisation=max(x["min_steps"] for x in h), threads=threads,
               wall_s=time.perf_counter() - t0)
    return row


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c", type=float, default=0.5, help="size exponent (1: the true sizes)")
    ap.add_argument("--n", type=int, default=6000)
    ap.add_argument("--mu", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lam", type=float, default=0.8, help="the skeleton's radii shrink by this before the fill")
    ap.add_argument("--d-min", type=float, default=None, help="cut the PSDs below this diameter, um")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    if not 0.0 < a.lam < 1.0:
        ap.error(f"--lam {a.lam:g} must be in (0, 1): the skeleton shrinks to make room")
    row = run(a.c, a.n, a.mu, a.seed, a.lam, a.d_min, a.threads)
    print(json.dumps(row))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with OUT.open("a") as fh:
        fh.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
