"""Phi_m of a campaign run against more faithful (and costlier) DEM scenes, versus wall time.

    python benchmarks/fidelity.py [--blends G-1,G-5,G-9] [--levels coarse,campaign,fine,campaign-clumps]

Every level of :data:`meltcast.campaign.FIDELITIES` packs the same blends (seed 1, one thread)
and transfers its result to the true sizes through the CPM (see :mod:`meltcast.campaign`). The
error of a level is its transferred Phi_m minus that of the most faithful level run (``fine``:
sizes compressed less, c = 0.35, and 6000 particles). Writes
``benchmarks/results/fidelity.json``; ``benchmarks/phi_models.py`` draws the chart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "fidelity.json"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blends", default="G-1,G-5,G-9")
    ap.add_argument("--levels", default="coarse,campaign,fine,campaign-clumps")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    import dataclasses

    from meltcast.campaign import FIDELITIES, run_blend
    from meltcast.dem.engine import UnstableSimulationError
    from meltcast.materials import Blend

    rows = json.loads(OUT.read_text()) if OUT.exists() else []
    have = {(r["blend"], r["level"], r["seed"]) for r in rows}
    for name in a.blends.split(","):
        b = Blend.parse(name)
        for lev in a.levels.split(","):
            if (name, lev, a.seed) in have:
                continue
            fid = FIDELITIES[lev]
            try:
                r = run_blend(b.mass_fractions, fid, a.seed, threads=1)
            except UnstableSimulationError as exc:
                # the guard stopped the run: repeat once at half the step, and say so
                print(f"{name} {lev}: {exc}; rerun at dt scale {fid.dt_scale / 2:g}", flush=True)
                fid = dataclasses.replace(fid, dt_scale=fid.dt_scale / 2)
                r = run_blend(b.mass_fractions, fid, a.seed, threads=1)
            rows.append({"blend": name, "level": lev, "seed": a.seed, "phi_m": r["phi_m"],
                         "phi_core": r["phi_core"], "cpm_reduced": r["cpm_reduced"], "cpm_true": r["cpm_true"],
                         "n_particles": r["n_particles"], "n_steps": r["n_steps"], "wall_s": r["wall_s"],
                         "settings": json.loads(r["fidelity_settings"]), "version": r["version"]})
            print(rows[-1], flush=True)
            OUT.parent.mkdir(parents=True, exist_ok=True)
            OUT.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
