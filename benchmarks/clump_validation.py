"""Packings of rigid clumps against known results, and how phi converges with the sphere count.

    python benchmarks/clump_validation.py [--scenes spheres,ellipsoid,cube] [--quick] [--threads N]

Scenes (periodic box, 6 volume-equivalent diameters wide, gravity pour, soft Hertz-Mindlin
material E = 5 MPa as in the peers' scenes, d_eq = 1 mm, seed 1):

- spheres, frictionless: random close packing, about 0.64 (Scott & Kilgour, J. Phys. D 2 (1969)
  863; Berryman, Phys. Rev. A 27 (1983) 1053: 0.64).
- ellipsoids 1.25:1:0.8, frictionless, medial-axis clumps of 4 ... ~50 spheres: the measured and
  simulated jammed density of such ellipsoids is about 0.74 (Man, Donev, Stillinger et al., Phys.
  Rev. Lett. 94 (2005) 198001: 0.74 simulated for frictionless axis ratios near 1.25:1:0.8,
  0.685-0.71 measured for M&M candies). The clump's bumps add geometric friction, so phi should
  rise toward that value as the sphere count grows.
- cubes, friction 0.5, clumps of 8 and 27 spheres (strongly rounded cubes: the medial-axis
  spheres cannot fill the corners), poured and then tapped (the densest state this protocol
  reaches). Random packings of frictional cube-like particles reach about 0.67 at their densest
  (e.g. Baker & Kudrolli, Phys. Rev. E 82 (2010) 061304, ~0.67 for tapped dice).

Two packing fractions are reported for clumps: ``phi_union`` counts each clump's sphere-union
volume, what the DEM packs (the engine's default); ``phi_true`` counts the true shape's volume at
the same positions and overstates phi by the template's missing volume. The template's
``volume_ratio`` (union / true) is listed beside them.

Writes ``benchmarks/results/clump_validation.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "clump_validation.json"

# (label, shape, friction, max sphere counts, protocol, reference value, reference source)
SCENES = [
    ("spheres", None, 0.0, (None,), "pour", 0.64, "RCP (Scott & Kilgour 1969)"),
    ("ellipsoid 1.25:1:0.8", "ellipsoid:1.25:1:0.8", 0.0, (4, 8, 16, None), "pour", 0.74,
     "Man et al. 2005 (frictionless)"),
    ("cube", "cube", 0.5, (8, 27), "tap", 0.67, "tapped cube-like (Baker & Kudrolli 2010)"),
]


def _merge(row: dict) -> None:
    rows = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    rows = [r for r in rows if (r["scene"], r["spheres_per_particle"]) != (row["scene"], row["spheres_per_particle"])]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(rows + [row], indent=2))


def run(quick: bool = False, scenes: str = "all", n: int | None = None) -> list[dict]:
    from meltcast.dem.pack import clump_template, pack

    n = n or (250 if quick else 800)
    rows = []
    for label, shape, mu, counts, protocol, ref, src in SCENES:
        if scenes != "all" and label.split()[0] not in scenes.split(","):
            continue
        for m in counts:
            t0 = time.perf_counter()
            r = pack(mono_mm=1.0, n_particles=n, friction=mu, shape=shape, clump_max_spheres=m,
                     protocol=protocol, lateral_mm=6.0, t_max=1.5, seed=1, max_taps=10)
            wall = time.perf_counter() - t0
            if shape is None:
                n_sph, vr, phi_true = 1, 1.0, r.phi_core
            else:
                tpl = clump_template(shape, max_spheres=m)
                n_sph, vr = tpl.n_spheres, float(tpl.metrics["volume_ratio"])
                phi_true = r.settings["phi_true_shape"]["phi_core"]
            rows.append({"scene": label, "shape": shape or "sphere", "friction": mu, "protocol": protocol,
                         "n_particles": n, "spheres_per_particle": n_sph, "volume_ratio": vr,
                         "phi_union": r.phi_core, "phi_true": phi_true, "steps": r.n_steps,
                         "sim_time_s": r.n_steps * r.dt, "wall_s": wall, "reference": ref, "source": src})
            print(rows[-1], flush=True)
            if not quick:
                _merge(rows[-1])
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="250 particles a scene (smoke run, not the figures)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenes", default="all", help="all, or some of spheres,ellipsoid,cube")
    ap.add_argument("--n", type=int, default=None, help="particles a scene (default 800)")
    a = ap.parse_args()
    import numba

    numba.set_num_threads(a.threads)
    run(a.quick, a.scenes, a.n)
    rows = json.loads(RESULTS.read_text()) if RESULTS.exists() and not a.quick else []
    print("\n| scene | friction | protocol | spheres/particle | volume ratio | phi (union) | phi (true shape) "
          "| reference | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['friction']} | {r['protocol']} | {r['spheres_per_particle']} | "
              f"{r['volume_ratio']:.3f} | {r['phi_union']:.3f} | {r['phi_true']:.3f} | "
              f"{r['reference']} ({r['source']}) | {r['wall_s']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
