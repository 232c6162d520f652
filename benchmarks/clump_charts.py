"""Clump fidelity over rho and theta, and fidelity against sphere count against DEM cost.

    python benchmarks/clump_charts.py

Writes ``docs/figures/clump_rho_theta.png`` (sphere count and volume ratio over a grid of rho
and theta, for the S-3 ellipsoid and the S-2 HMX polyhedron, like the study's parameter chart)
and ``docs/figures/clump_cost.png`` (volume ratio and RMS surface deviation against the number
of spheres per clump, beside the DEM cost of a bed of such clumps), with the numbers in
``benchmarks/results/clump_charts.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]


def main():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numba

    from meltcast.geometry import clumps, shapes
    from meltcast.dem.pack import pack

    numba.set_num_threads(1)
    rhos = (0.2, 0.3, 0.5, 0.7)
    thetas = (90.0, 120.0, 140.0, 160.0, 170.0)
    grids = {}
    for spec in ("ellipsoid:1.25:1:1", "polyhedron"):
        mesh = shapes.shape_from_spec(spec)
        grids[spec] = clumps.rho_theta_grid(mesh, rhos, thetas, max_spheres=200)
    fig, axs = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for col, (spec, rows) in enumerate(grids.items()):
        for rho in rhos:
            sel = [r for r in rows if r["rho"] == rho]
            axs[0, col].plot([r["theta"] for r in sel], [r["n_spheres"] for r in sel], "o-", label=f"rho {rho:g}")
            axs[1, col].plot([r["theta"] for r in sel], [r["volume_ratio"] for r in sel], "o-", label=f"rho {rho:g}")
        axs[0, col].set_title(spec)
        axs[0, col].set_yscale("log")
        axs[0, col].set_ylabel("spheres per clump")
        axs[1, col].set_ylabel("volume ratio (union / mesh)")
        axs[1, col].set_xlabel("theta [deg]")
    axs[0, 0].legend(fontsize=7)
    fig.tight_layout()
    out = ROOT / "docs" / "figures"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "clump_rho_theta.png", dpi=120)

    # fidelity vs sphere count vs DEM cost (ellipsoid of S-3, medial-axis clumps capped)
    mesh = shapes.shape_from_spec("ellipsoid:1.25:1:1")
    cost = []
    for cap in (1, 2, 4, 8, 16, 32):
        t = clumps.medial_axis_clump(mesh, rho=0.2, theta=170.0, max_spheres=cap)
        t0 = time.perf_counter()
        r = pack(mono_mm=1.0, shape="ellipsoid:1.25:1:1", n_particles=150, lateral_mm=8.0, max_steps=4000,
                 clump_rho=0.2, clump_theta=170.0, clump_max_spheres=cap)
        cost.append({"max_spheres": cap, "n_spheres": t.n_spheres, "volume_ratio": t.metrics["volume_ratio"],
                     "rms_deviation": t.metrics["rms_deviation"], "dt": r.dt, "wall_s": r.wall_s,
                     "us_per_clump_step": 1e6 * r.wall_s / (150 * r.n_steps),
                     "us_per_clump_per_simulated_ms": 1e6 * r.wall_s / (150 * r.n_steps * r.dt * 1e3),
                     "total_s": time.perf_counter() - t0})
        print(cost[-1], flush=True)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    n = [c["n_spheres"] for c in cost]
    ax[0].plot(n, [c["volume_ratio"] for c in cost], "o-", label="volume ratio")
    ax[0].plot(n, [1 - c["rms_deviation"] for c in cost], "s-", label="1 - RMS deviation / d_eq")
    ax[0].set_xscale("log")
    ax[0].set_xlabel("spheres per clump")
    ax[0].legend(fontsize=7)
    ax[1].plot(n, [c["us_per_clump_per_simulated_ms"] for c in cost], "o-")
    ax[1].set_xscale("log")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("spheres per clump")
    ax[1].set_ylabel("CPU us per clump per simulated ms")
    fig.tight_layout()
    fig.savefig(out / "clump_cost.png", dpi=120)
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "clump_charts.json").write_text(json.dumps({"grid": grids, "cost": cost}, indent=2, default=float))


if __name__ == "__main__":
    main()
