"""What a checkpoint of a packing run costs: file size per particle, write and resume time.

    python benchmarks/dem_checkpoint.py [N ...]      (default: 2000 10000)

For each N: a monodisperse periodic pour scene (1 mm spheres, friction 0.5), 500 steps into the
pour (contacts and spring history present), then the best of 3 checkpoint writes
(:meth:`meltcast.dem.checkpoint.Checkpointer.write`: savez + fsync + rename) and of 3 reads with
the state put back (:func:`~meltcast.dem.checkpoint.read_checkpoint` +
:meth:`~meltcast.dem.engine.Simulation.load_state`), beside the wall time of 500 steps for
scale. Prints a table; writes ``benchmarks/results/dem_checkpoint.json``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _best(f, n=3):
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def measure(n: int) -> dict:
    import meltcast.dem.pack as P
    from meltcast.dem.checkpoint import Checkpointer, read_checkpoint, settings_identity

    scene, contact, run = P.settings_from_keywords(mono_mm=1.0, n_particles=n, friction=0.5, seed=1)
    rng = np.random.default_rng(run.seed)
    diam, cls_idx, _ = P.draw_sizes(scene, rng)
    bodies = P.build_bodies(scene, diam, cls_idx)
    cont = P.scene_container(scene, run, diam, bodies.d_insert)
    pos = P.insert_scene(scene, cont, bodies.d_insert, rng)
    sim = P.build_simulation(bodies, pos, 0.5 * diam, contact, run, cont, rng)
    sim.run(10)  # compile / warm
    t0 = time.perf_counter()
    sim.run(500)
    steps_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ck.npz"
        ck = Checkpointer(path, 0, settings_identity(scene, contact, run))
        stage = {"stage": "pour", "target": None, "n_taps": 0}
        write_s = _best(lambda: ck.write(sim, stage=stage, history=[], rng_state={}, done=False))
        size = path.stat().st_size

        def resume():
            _, arrays = read_checkpoint(path)
            sim.load_state(arrays)

        read_s = _best(resume)
    return {"n_particles": n, "file_mb": size / 1e6, "bytes_per_particle": size / n, "write_s": write_s,
            "read_and_load_s": read_s, "steps_500_s": steps_s,
            "pairs_in_list": int(sim._nl[1].size)}


def main(argv):
    from meltcast._version import code_version

    sizes = [int(a) for a in argv] or [2000, 10000]
    rows = [measure(n) for n in sizes]
    print(f"{'N':>8} {'file MB':>8} {'B/particle':>10} {'write s':>8} {'read+load s':>11} {'500 steps s':>11}")
    for r in rows:
        print(f"{r['n_particles']:>8} {r['file_mb']:>8.2f} {r['bytes_per_particle']:>10.0f} {r['write_s']:>8.3f} "
              f"{r['read_and_load_s']:>11.3f} {r['steps_500_s']:>11.2f}")
    out = ROOT / "benchmarks" / "results" / "dem_checkpoint.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"version": code_version(), "rows": rows,
                               "command": "python benchmarks/dem_checkpoint.py " + " ".join(map(str, sizes))},
                              indent=2))
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main(sys.argv[1:])
