"""What adhesion does to packings: monosized spheres against Bond number, tap curves, and the blends.

    python benchmarks/dem_cohesion.py bond     # phi of poured 1 mm spheres, Bo = 0 ... 1000
    python benchmarks/dem_cohesion.py tap      # tap curves (cohesive / not) and drop heights
    python benchmarks/dem_cohesion.py blends   # the nine reference blends, campaign scene, with / without
    python benchmarks/dem_cohesion.py blend-seeds --seeds 1   # more seeds of adhesive pours (spread)
    python benchmarks/dem_cohesion.py blend-rolling --seeds 0  # adhesive pours with rolling resistance 0.1
    python benchmarks/dem_cohesion.py plot     # docs/figures/dem_cohesion.png, dem_tap.png, dem_cohesion_blends.png

Every run is one row appended to ``benchmarks/results/dem_cohesion.jsonl`` as it finishes (the
script resumes: rows already there are skipped), one thread, seeded. The adhesion law is the
one of :mod:`meltcast.dem.kernels` (JKR pull-off, constant in contact, a short linear tail); a
Bond number ``Bo = F_po / (m g)`` is given at the size simulated for ``--mono`` and at the fine
class's true median (24 um) for blends, every sphere keeping the Bond number of its true size.

References drawn on the Bond-number chart (numbers read in the sources, see
``benchmarks/data/cohesion_refs.json``): random loose packing of rough spheres at vanishing
pressure 0.550 (Jerkins et al., arXiv:0710.5160), the adhesive loose packing limit 1/2^3 = 0.125
at coordination 2 (Liu, Li, Baule & Makse, Soft Matter 2015, arXiv:1410.2165) and the range
0.135-0.639 of adhesive packings simulated by Liu, Jin, Chen, Makse & Li (arXiv:1604.05150). The packing fractions of Parteli
et al. (Sci. Rep. 4 (2014) 6227) and Yang, Zou & Yu (Phys. Rev. E 62 (2000) 3900) were not
available as numbers here: the chart does not pretend to compare with them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "dem_cohesion.jsonl"
FIG = ROOT / "docs" / "figures"

BONDS = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
DROPS_MM = (1.0, 3.0, 6.0, 14.0)  # 3: USP <616> Method I / ASTM B527; 14: USP Method II
TAP_BOND = 30.0
#: HMX's surface energy as estimated here (meltcast.materials.HMX_SURFACE_ENERGY, 0.043 J/m^2,
#: from epsilon-CL-20): smooth-sphere JKR at this value gives Bo ~ 1.8e4 at S-1's 24 um,
#: ~590 at S-2's 133 um, ~10 at S-3's 999 um.
BLEND_GAMMA = 0.043  # == HMX_SURFACE_ENERGY (a literal: rows are keyed by it)
MONO = dict(mono_mm=1.0, friction=0.3)


def _rows() -> list[dict]:
    if not OUT.exists():
        return []
    return [json.loads(line) for line in OUT.read_text().splitlines() if line.strip()]


def _append(row: dict) -> None:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with OUT.open("a") as fh:
        fh.write(json.dumps(row) + "\n")
        fh.flush()


def _run(key: dict, **kw) -> None:
    from meltcast.dem.pack import pack

    have = [r["key"] for r in _rows()]
    if key in have:
        return
    t0 = time.perf_counter()
    try:
        r = pack(quiet=True, threads=1, **kw)
    except Exception as exc:  # a failed run is a row too (the chart says so)
        _append({"key": key, "error": str(exc)})
        print(key, "failed:", exc, file=sys.stderr)
        return
    row = {"key": key, "phi_core": r.phi_core, "phi_bulk": r.phi_bulk, "n_steps": r.n_steps,
           "wall_s": time.perf_counter() - t0, "n_particles": r.n_particles, "warnings": r.warnings,
           "adhesion": r.settings.get("adhesion"), "n_taps": r.n_taps,
           "tap_curve": r.tap_curve or None,
           "wall_correction": r.settings.get("wall_correction"), "version": r.version}
    _append(row)
    print(key, f"phi_core {r.phi_core:.4f} phi_bulk {r.phi_bulk:.4f} taps {r.n_taps} "
          f"{row['wall_s']:.0f} s", flush=True)


def bond(n: int, seeds) -> None:
    for seed in seeds:
        for B in BONDS:
            _run({"kind": "bond", "B": B, "n": n, "seed": seed}, n_particles=n, seed=seed,
                 bond_number=B if B > 0 else None, **MONO)


def tap(n: int, taps: int) -> None:
    for B in (0.0, TAP_BOND):
        for h in DROPS_MM:
            _run({"kind": "tap", "B": B, "drop_mm": h, "n": n, "taps": taps}, n_particles=n, seed=0,
                 protocol="tap", tap_height_mm=h, tap_reads=(taps,), max_taps=taps,
                 bond_number=B if B > 0 else None, **MONO)


def _campaign_scene(name: str) -> dict:
    """``pack`` keywords of reference blend ``name`` in the campaign scene (its fidelity's
    compressed classes, particle count, friction, truncation, margins and limits)."""
    from meltcast.campaign.runs import FIDELITIES
    from meltcast.materials import Blend

    fid = FIDELITIES["campaign"]
    return dict(blend=Blend(Blend.reference(name).mass_fractions, classes=fid.classes()),
                n_particles=fid.n_particles, friction=fid.friction, span=fid.span, core_margin=fid.core_margin,
                ke_ratio=fid.ke_ratio, lateral_min_dmax=fid.lateral_dmax, size_exponent=fid.size_exponent,
                t_max=fid.t_max)


def blends(taps: int) -> None:
    from meltcast.materials import REFERENCE_BLENDS

    # the pours first (all nine, cheap), then taps of the three measured blends
    for g in (0.0, BLEND_GAMMA):
        for name in REFERENCE_BLENDS:
            _run({"kind": "blend", "blend": name, "gamma": g, "protocol": "pour"},
                 **_campaign_scene(name), surface_energy=g or None, seed=0)
    for g in (0.0, BLEND_GAMMA):
        for name in ("G-1", "G-5", "G-9"):
            _run({"kind": "blend", "blend": name, "gamma": g, "protocol": "tap", "taps": taps},
                 **_campaign_scene(name), surface_energy=g or None, seed=0,
                 protocol="tap", tap_reads=(taps,), max_taps=taps)


def blend_seeds(seeds, names=("G-4", "G-5", "G-6", "G-1", "G-9")) -> None:
    """More seeds of adhesive pours: the seed-to-seed spread behind the blends chart's ranking."""
    for seed in seeds:
        for name in names:
            _run({"kind": "blend-seed", "blend": name, "gamma": BLEND_GAMMA, "protocol": "pour", "seed": seed},
                 **_campaign_scene(name), surface_energy=BLEND_GAMMA, seed=seed)


def blend_rolling(seeds, mu_r=0.1) -> None:
    """Adhesive pours of the nine blends with rolling resistance ``mu_r`` (the lever that holds
    loose adhesive structures up, see docs/validation.md)."""
    from meltcast.materials import REFERENCE_BLENDS

    for seed in seeds:
        for name in REFERENCE_BLENDS:
            _run({"kind": "blend-rolling", "blend": name, "gamma": BLEND_GAMMA, "mu_r": mu_r, "seed": seed},
                 **_campaign_scene(name), surface_energy=BLEND_GAMMA, rolling_friction=mu_r, seed=seed)


def plot() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [r for r in _rows() if "error" not in r]
    FIG.mkdir(parents=True, exist_ok=True)
    # 1. phi against Bond number
    br = [r for r in rows if r["key"]["kind"] == "bond"]
    if br:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        Bs = sorted({r["key"]["B"] for r in br})
        x = [max(B, 0.3) for B in Bs]
        for field, mk, lab in (("phi_core", "o-", "meltcast, core of the bed"), ("phi_bulk", "s--", "meltcast, whole bed")):
            y = [np.mean([r[field] for r in br if r["key"]["B"] == B]) for B in Bs]
            ax.plot(x, y, mk, label=lab)
        ax.axhline(0.550, color="grey", ls=":", label="RLP, rough spheres, zero pressure (Jerkins 2008)")
        ax.axhspan(0.135, 0.639, color="tab:green", alpha=0.07,
                   label="adhesive DEM packings 0.135-0.639 (Liu et al. 2015/16)")
        ax.axhline(0.125, color="tab:green", ls="-.", label="adhesive loose limit 1/8 (Liu et al. 2015)")
        ax.set_xscale("log")
        ax.set_xlabel("Bond number F_po / (m g)   (Bo = 0 drawn at 0.3)")
        ax.set_ylabel("packing fraction (poured)")
        ax.set_title(f"Poured 1 mm spheres, mu = 0.3, N = {br[0]['n_particles']}")
        ax.set_ylim(0.1, 0.7)
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        fig.savefig(FIG / "dem_cohesion.png", dpi=130)
        plt.close(fig)
    # 2. tap curves and drop heights
    tr = [r for r in rows if r["key"]["kind"] == "tap" and r["tap_curve"]]
    if tr:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        for r in tr:
            if r["key"]["drop_mm"] != 3.0:
                continue
            c = r["tap_curve"]
            lab = "cohesive, Bo = %g" % r["key"]["B"] if r["key"]["B"] else "non-cohesive"
            a1.plot([h["tap"] for h in c], [h["phi_bulk"] for h in c], "-", label=lab + " (whole bed)")
            a1.plot([h["tap"] for h in c], [h["phi_core"] for h in c], "--", label=lab + " (core)")
        a1.set_xlabel("tap")
        a1.set_ylabel("packing fraction")
        a1.set_title("3 mm drops (USP <616> Method I)")
        a1.legend(fontsize=7)
        for B in sorted({r["key"]["B"] for r in tr}):
            rs = sorted([r for r in tr if r["key"]["B"] == B], key=lambda r: r["key"]["drop_mm"])
            v = [math.sqrt(2 * 9.81 * r["key"]["drop_mm"] * 1e-3) for r in rs]
            a2.plot(v, [r["tap_curve"][-1]["phi_bulk"] for r in rs], "o-",
                    label=("cohesive, Bo = %g" % B if B else "non-cohesive") + f", after {rs[0]['key']['taps']} taps")
            a2.plot(v, [r["tap_curve"][0]["phi_bulk"] for r in rs], "x:", color=a2.lines[-1].get_color(),
                    label="poured")
        for h in DROPS_MM:
            a2.annotate(f"{h:g} mm", (math.sqrt(2 * 9.81 * h * 1e-3), 0.0), xycoords=("data", "axes fraction"),
                        fontsize=7, ha="center", va="bottom")
        a2.set_xlabel("tap intensity: impact speed sqrt(2 g h), m/s")
        a2.set_ylabel("packing fraction, whole bed")
        a2.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(FIG / "dem_tap.png", dpi=130)
        plt.close(fig)
    # 3. the blends against fines fraction
    bl = [r for r in rows if r["key"]["kind"] == "blend"]
    if bl:
        from meltcast.materials import Blend

        fig, ax = plt.subplots(figsize=(10, 4.8))
        for g, proto, mk in ((0.0, "pour", "o"), (BLEND_GAMMA, "pour", "s"), (0.0, "tap", "^"), (BLEND_GAMMA, "tap", "v")):
            rs = [r for r in bl if r["key"]["gamma"] == g and r["key"]["protocol"] == proto]
            if not rs:
                continue
            f = np.array([Blend.reference(r["key"]["blend"]).mass_fractions[2] for r in rs])
            coarse = np.array([Blend.reference(r["key"]["blend"]).mass_fractions[0] for r in rs])
            y = np.array([r["phi_core"] for r in rs])
            lab = f"{proto}, " + (f"adhesive, gamma = {g:g} J/m2 (capped)" if g else "no adhesion")
            dx = 0.004 if proto == "tap" else 0.0
            line = ax.plot(f + dx, y, mk, label=lab, alpha=0.85)[0]
            for c0 in np.unique(coarse):  # blends of one coarse fraction: a thin line
                k = np.argsort(f[coarse == c0])
                ax.plot((f + dx)[coarse == c0][k], y[coarse == c0][k], "-", lw=0.6, color=line.get_color())
            if proto == "pour":
                for r, fx, yy in zip(rs, f, y):
                    ax.annotate(r["key"]["blend"], (fx, yy), xytext=(4, -3), textcoords="offset points", fontsize=6)
        roll = [r for r in rows if r["key"]["kind"] == "blend-rolling"]
        if roll:
            names = sorted({r["key"]["blend"] for r in roll})
            f = np.array([Blend.reference(n).mass_fractions[2] for n in names])
            coarse = np.array([Blend.reference(n).mass_fractions[0] for n in names])
            y = np.array([np.mean([r["phi_core"] for r in roll if r["key"]["blend"] == n]) for n in names])
            ns = len({r["key"]["seed"] for r in roll})
            line = ax.plot(f, y, "D", color="tab:purple",
                           label=f"pour, adhesive + rolling resistance {roll[0]['key']['mu_r']:g} (mean of {ns} seeds)")[0]
            for c0 in np.unique(coarse):
                k = np.argsort(f[coarse == c0])
                ax.plot(f[coarse == c0][k], y[coarse == c0][k], "-", lw=0.6, color=line.get_color())
            for n, fx, yy in zip(names, f, y):
                ax.annotate(n, (fx, yy), xytext=(4, -3), textcoords="offset points", fontsize=6)
            ax.set_ylim(0.43, None)
        more = [r for r in rows if r["key"]["kind"] == "blend-seed"]
        if more:
            ax.plot([Blend.reference(r["key"]["blend"]).mass_fractions[2] - 0.004 for r in more],
                    [r["phi_core"] for r in more], "s", mfc="none", color="tab:orange",
                    label="pour, adhesive, other seeds")
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.text(0.02, 0.5, "measured tapped (true sizes):\nG-1 0.793  G-5 0.829  G-9 0.798\n"
                "lines: blends of one S-3 fraction", transform=ax.transAxes, fontsize=7, va="center")
        ax.set_xlabel("fines (S-1) mass fraction")
        ax.set_ylabel("phi_core, campaign scene (sizes compressed, c = 0.25)")
        ax.set_title("Nine reference blends: what adhesion does")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        fig.savefig(FIG / "dem_cohesion_blends.png", dpi=130)
        plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("bond", "tap", "blends", "blend-seeds", "blend-rolling", "plot"))
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--taps", type=int, default=30)
    a = ap.parse_args()
    if a.what == "bond":
        bond(a.n, [int(s) for s in a.seeds.split(",")])
    elif a.what == "tap":
        tap(a.n, a.taps)
    elif a.what == "blends":
        blends(a.taps)
    elif a.what == "blend-seeds":
        blend_seeds([int(s) for s in a.seeds.split(",")])
    elif a.what == "blend-rolling":
        blend_rolling([int(s) for s in a.seeds.split(",")])
    plot()
    return 0


if __name__ == "__main__":
    sys.exit(main())
