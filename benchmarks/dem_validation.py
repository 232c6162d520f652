"""Validation of the sphere DEM against known packings, with charts.

    python benchmarks/dem_validation.py [all|friction|cylinder|binary|stability] [--quick]

- ``friction``: monodisperse pours (N = 2000, periodic) for mu = 0 ... 1: phi_core should fall
  monotonically from random close packing (~0.64) toward random loose packing (~0.55-0.58);
  mu = 0.5 near 0.59-0.61. Also frictionless ``compress``.
- ``cylinder``: spheres poured (mu = 0.5) into a cylinder of 10 diameters: phi_bulk against the
  wall correlation of Benyahia & O'Neill, Part. Sci. Technol. 23 (2005) 169,
  ``eps = 0.390 + 1.740 / (D/d + 1.140)^2`` (0.596 at D/d = 10).
- ``binary``: binary spheres at size ratios 4 and 7, phi against the fines' volume fraction,
  beside the CPM and Farr-Groot predictions for the same binary (chart).
- ``stability``: sweep of the time-step scale and of Young's modulus (stiffness): phi and the
  largest overlap against each, marking where the guard stops the run instead of letting it
  diverge (chart).

Results go to ``benchmarks/results/dem_validation.json`` (merged per section) and the charts to
``docs/figures/``. ``--quick`` uses smaller scenes (for a smoke run, not for the figures).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "dem_validation.json"
FIGS = ROOT / "docs" / "figures"


def _save(section, data):
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    allr = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    allr[section] = data
    RESULTS.write_text(json.dumps(allr, indent=2))


def friction(quick=False):
    from meltcast.dem.pack import pack

    n = 600 if quick else 2000
    rows = []
    for mu in (0.0, 0.1, 0.2, 0.3, 0.5, 1.0):
        t = time.perf_counter()
        r = pack(mono_mm=1.0, n_particles=n, friction=mu, seed=1)
        rows.append({"mu": mu, "phi_core": r.phi_core, "phi_bulk": r.phi_bulk, "steps": r.n_steps,
                     "wall_s": time.perf_counter() - t})
        print(rows[-1], flush=True)
    r = pack(mono_mm=1.0, n_particles=n // 2, friction=0.0, protocol="compress", seed=1)
    comp = {"phi": r.phi_core, "steps": r.n_steps, "n": r.n_particles}
    print("compress", comp, flush=True)
    _save("friction", {"pour": rows, "compress": comp, "n": n})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([x["mu"] for x in rows], [x["phi_core"] for x in rows], "o-", label=f"meltcast pour, N={n}")
    ax.axhspan(0.635, 0.645, color="C2", alpha=0.2, label="random close packing")
    ax.axhspan(0.55, 0.58, color="C3", alpha=0.15, label="random loose packing")
    ax.axhline(comp["phi"], color="C1", ls="--", label=f"compress, frictionless ({comp['phi']:.3f})")
    ax.set_xlabel("sliding friction mu")
    ax.set_ylabel("phi_core")
    ax.legend(fontsize=7)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_friction.png", dpi=120)


def cylinder(quick=False):
    from meltcast.dem.pack import pack

    out = []
    for ratio in ((6.0, 10.0) if not quick else (10.0,)):
        D = ratio
        n = int(0.6 * math.pi / 4 * D**2 * 2.0 * D / (math.pi / 6))  # bed about 2 D tall
        if quick:
            n = min(n, 800)
        r = pack(mono_mm=1.0, n_particles=n, friction=0.5, container="cylinder", container_diameter_mm=D, seed=1)
        eps = 0.390 + 1.740 / (ratio + 1.140) ** 2
        # the correlation describes a whole cross-section (wall layer included) of a tall bed:
        # measure the full cylinder between 3 d above the floor and 3 d below the free surface
        from meltcast.dem import measure as M

        z_lo, z_hi = 3e-3, r.z_surf - 3e-3
        Rc = D / 2 * 1e-3
        section = M.cylinder_volume(r.positions, r.radii, Rc, z_lo, z_hi) / (math.pi * Rc**2 * (z_hi - z_lo))
        out.append({"D_over_d": ratio, "n": n, "phi_section": section, "phi_bulk": r.phi_bulk,
                    "phi_core": r.phi_core, "benyahia_oneill": 1 - eps})
        print(out[-1], flush=True)
    _save("cylinder", out)


def binary(quick=False):
    from meltcast.dem.pack import pack
    from meltcast.materials import ParticleClass
    from meltcast.models import CPMModel, FarrGrootModel

    res = {}
    # Beds of few coarse spheres over many fines are costly: ratio 7 at 20 % fines needs ~86
    # fines per coarse sphere and a 7x smaller step. Ratio 4 is run over fine fractions in a
    # narrow periodic column (5 coarse diameters); ratio 7 only at 10 % fines.
    for ratio, n, fractions in ((4.0, 4000, (0.0, 0.1, 0.2, 0.3)), (7.0, 6000, (0.1,))):
        if quick:
            n = 800
        dem = []
        for xf in fractions:
            coarse = ParticleClass("C", "coarse", d50_um=1000.0, sigma=0.0, phi_mono=0.64)
            fine = ParticleClass("F", "fine", d50_um=1000.0 / ratio, sigma=0.0, phi_mono=0.64)
            from meltcast.materials import Blend

            b = Blend([1 - xf, xf], classes=(coarse, fine))
            # a bed of few coarse spheres is shallow: measure 1.5 coarse diameters from its ends
            r = pack(blend=b, n_particles=n, friction=0.0, seed=1, t_max=3.0, core_margin=1.5, lateral_mm=5.0)
            dem.append({"fine_fraction": xf, "phi_core": r.phi_core, "n": n, "steps": r.n_steps})
            print(ratio, dem[-1], flush=True)
        xs = np.linspace(0, 0.6, 61)
        X = np.column_stack([1 - xs, xs])
        classes = (ParticleClass("C", "coarse", d50_um=1000.0, sigma=0.0, phi_mono=0.64),
                   ParticleClass("F", "fine", d50_um=1000.0 / ratio, sigma=0.0, phi_mono=0.64))
        res[str(ratio)] = {"dem": dem, "x": xs.tolist(),
                           "cpm": CPMModel(classes=classes, K=9.0).predict(X).tolist(),
                           "farr_groot": FarrGrootModel(classes=classes).predict(X).tolist()}
    _save("binary", res)
    _plot_binary(res)


def _plot_binary(res):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(res), figsize=(4 * len(res), 3.5), sharey=True, squeeze=False)
    axs = axs[0]
    for ax, (ratio, r) in zip(axs, res.items()):
        ax.plot(r["x"], r["cpm"], label="CPM (K = 9, beta from 0.64)")
        ax.plot(r["x"], r["farr_groot"], label="Farr-Groot")
        ax.plot([d["fine_fraction"] for d in r["dem"]], [d["phi_core"] for d in r["dem"]], "ko",
                label="meltcast DEM, frictionless pour")
        ax.set_title(f"size ratio {float(ratio):g}")
        ax.set_xlabel("fines volume fraction")
    axs[0].set_ylabel("phi")
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_binary.png", dpi=120)


def _max_overlap(pos, rad, L):
    """Largest overlap / smaller radius in a packing periodic in x and y with period L."""
    from scipy.spatial import cKDTree

    p = pos.copy()
    p[:, :2] %= L
    p[:, 2] -= p[:, 2].min()
    tree = cKDTree(p, boxsize=[L, L, 1e9])
    pairs = tree.query_pairs(2 * rad.max(), output_type="ndarray")
    d = p[pairs[:, 0]] - p[pairs[:, 1]]
    d[:, :2] -= L * np.round(d[:, :2] / L)
    ov = rad[pairs[:, 0]] + rad[pairs[:, 1]] - np.sqrt((d**2).sum(1))
    return float(np.max(ov / np.minimum(rad[pairs[:, 0]], rad[pairs[:, 1]]), initial=0.0))


def stability(quick=False):
    from meltcast.dem.engine import UnstableSimulationError
    from meltcast.dem.pack import pack

    n = 400 if quick else 1000
    rows = []
    for kind, values in (("dt_scale", (0.5, 1, 2, 3, 4, 6, 8, 12, 20)),
                         ("youngs_modulus", (5e5, 1e6, 5e6, 5e7, 5e8))):
        for v in values:
            kw = {"dt_scale": v} if kind == "dt_scale" else {"youngs_modulus": v}
            row = {"sweep": kind, "value": v}
            try:
                r = pack(mono_mm=1.0, n_particles=n, friction=0.5, lateral_mm=8.0, seed=1,
                         max_overlap=0.25, t_max=1.0, **kw)
                row.update(status="ok", phi_core=r.phi_core, steps=r.n_steps, dt=r.dt,
                           max_overlap=_max_overlap(r.positions, r.radii, r.settings["container_size_mm"][0] * 1e-3))
            except UnstableSimulationError as exc:
                row.update(status="stopped by guard", message=str(exc), step=exc.step, dt=exc.dt)
            rows.append(row)
            print(row, flush=True)
    _save("stability", rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(8, 3.2))
    for ax, kind, label in ((axs[0], "dt_scale", "time-step scale (x 0.2 Rayleigh)"),
                            (axs[1], "youngs_modulus", "Young's modulus E [Pa] (dt follows)")):
        sel = [r for r in rows if r["sweep"] == kind]
        ok = [r for r in sel if r["status"] == "ok"]
        bad = [r for r in sel if r["status"] != "ok"]
        ax.plot([r["value"] for r in ok], [r["phi_core"] for r in ok], "o-", label="phi_core")
        ax2 = ax.twinx()
        ax2.plot([r["value"] for r in ok], [100 * r["max_overlap"] for r in ok], "s--", color="C1",
                 label="largest final overlap")
        ax2.set_ylabel("largest overlap [% of radius]", color="C1")
        for r in bad:
            ax.axvline(r["value"], color="C3", ls=":", lw=1)
        if bad:
            ax.plot([], [], color="C3", ls=":", label="stopped by the stability guard")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("phi_core")
        ax.legend(fontsize=7)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_stability.png", dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", nargs="?", default="all", choices=("all", "friction", "cylinder", "binary", "stability"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    for name in (("friction", "cylinder", "stability", "binary") if a.what == "all" else (a.what,)):
        globals()[name](a.quick)


if __name__ == "__main__":
    sys.exit(main())
