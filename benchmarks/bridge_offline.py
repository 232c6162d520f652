"""The bridge off the measured line: the six held-back blends in the ternary DEM, at one scene.

    python benchmarks/bridge_offline.py predict [--scene cohesive|rolling]  # the bridge at the scene; commit first
    python benchmarks/bridge_offline.py run [--scene ...] [--workers 2]     # the six blends x the seeds (resumable)
    python benchmarks/bridge_offline.py report [--scene ...]                # nine-blend table and chart

Every ternary DEM check of the bridge so far (``bridge.py ladder``) is on the line of the three
measured blends, G-1, G-5 and G-9. The held-out check is on the six blends off that line (G-2,
G-3, G-4, G-6, G-7, G-8), and the bridge's ranking there is its weakest part
(``bridge_outlook.py``). This runs those six in the ladder's best-resolved scenes: size
exponent c = 0.4 (S-3/S-1 = 42^0.4 = 4.5), the bridge's DEM response contact (friction 0.3,
rolling resistance 0.1, 50 MPa), a periodic box 3 coarse diameters wide, 6,000 spheres, PSDs cut
at 2 sigma (read as log10); ``cohesive`` (the default) with every sphere at its true size's Bond
number for a surface energy of 1e-4 J/m^2, ``rolling`` without adhesion, ``posterior`` at the
shipped bridge's pooled posterior surface energy (2.7e-5 J/m^2; all nine blends run there). Those scenes' two
seeds on the line agreed within 0.003-0.004 (docs/validation.md, "Cohesion in the ternary
DEM"); their G-1, G-5 and G-9 rows are reused from ``benchmarks/results/bridge_ladder.csv``. The bridge's prediction for the scene is
``bridge.ladder_bridge`` (the CPM at the scene's compressed sizes, every bin at the DEM
response for its true-size Bond number, the shipped interaction). The scene cannot see fines
filling voids (the coarse windows pass fines only above a ratio of ~6.5), so this checks how
the bridge combines sizes and cohesion off the line, not its void filling.

Rows: ``benchmarks/results/bridge_offline.csv`` (a campaign dataset: resumable, crash-safe, both
scenes); predictions: ``benchmarks/results/bridge_offline_predictions.txt`` (``..._rolling`` for
the second scene); table: ``benchmarks/results/bridge_offline.json`` (key by scene); chart:
``docs/figures/dem_bridge_offline.png`` (both scenes run so far).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
ROWS = RES / "bridge_offline.csv"
sys.path.insert(0, str(ROOT / "benchmarks"))

#: scene -> (size exponent c, surface energy J/m^2 or None, rolling resistance); ``posterior``: the
#: shipped bridge's pooled posterior surface energy (2.7e-5 J/m^2), a scene the ladder never ran
#: (its three line blends run here too)
SCENES = {"cohesive": (0.4, 1e-4, 0.1), "rolling": (0.4, None, 0.1), "posterior": (0.4, 2.7e-5, 0.1)}
OFF = {"G-2": (0.4, 0.4, 0.2), "G-3": (0.4, 0.3, 0.3), "G-4": (0.5, 0.4, 0.1),
       "G-6": (0.5, 0.2, 0.3), "G-7": (0.6, 0.3, 0.1), "G-8": (0.6, 0.2, 0.2)}
ON = {"G-1": (0.4, 0.5, 0.1), "G-5": (0.5, 0.3, 0.2), "G-9": (0.6, 0.1, 0.3)}
NINE = ("G-1", "G-2", "G-3", "G-4", "G-5", "G-6", "G-7", "G-8", "G-9")


def _blend(name):
    return OFF.get(name) or ON[name]


def _pred_path(scene: str) -> Path:
    return RES / ("bridge_offline_predictions.txt" if scene == "cohesive" else f"bridge_offline_predictions_{scene}.txt")


def _fidelity(scene: str):
    from bridge import ladder_fidelity

    c, g, r = SCENES[scene]
    return ladder_fidelity(c, surface_energy=g, rolling=r)


def predicted(scene: str) -> dict:
    from bridge import ladder_bridge

    c, g, r = SCENES[scene]
    v = ladder_bridge(c, g, r, blends=[_blend(n) for n in NINE])
    return dict(zip(NINE, map(float, v)))


def predict(scene: str) -> int:
    p = predicted(scene)
    c, g, r = SCENES[scene]
    order = sorted(NINE, key=lambda n: -p[n])
    lines = [f"# bridge_offline.py predict: the shipped bridge (log10 reading, shipped interaction) at the scene "
             f"{_fidelity(scene).name} (c = {c:g}, gamma {g if g else 0:g} J/m^2, rolling {r:g})",
             ("# written before the six off-line blends ran; G-1, G-5, G-9 ran earlier (bridge_ladder.csv)"
              if all(_dem_rows(scene)[n] for n in ON) else "# written before any of the nine blends ran")]
    lines += [f"{n} {':'.join(f'{100 * v:.0f}' for v in _blend(n))} {p[n]:.4f}" for n in NINE]
    lines += [f"# bridge ranking at the scene: {', '.join(order)}",
              "# expectation: the DEM's shape error over the nine (error less its mean) within 0.010 RMS, and a "
              "nine-blend Spearman of the DEM against these values of at least 0.6"]
    _pred_path(scene).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def run(scene: str, workers: int, seeds) -> int:
    from meltcast.campaign import run_campaign
    from meltcast.campaign.dataset import Dataset
    from meltcast.campaign.executor import get_executor

    if not _pred_path(scene).exists():
        raise SystemExit(f"bridge_offline.py: write (and commit) the predictions first: bridge_offline.py predict "
                         f"--scene {scene}")
    ex = get_executor("local", workers)
    try:
        have = _dem_rows(scene)
        todo = [np.array(_blend(n)) for n in NINE if n in OFF or not have[n]]  # the line blends if the ladder lacks them
        out = run_campaign(Dataset(ROWS), todo, seeds, _fidelity(scene), ex, quiet=False)
    finally:
        ex.close()
    print(out)
    return report()


def _dem_rows(scene: str) -> dict:
    from bridge import LADDER
    from meltcast.campaign.dataset import Dataset

    fid = _fidelity(scene).name
    rows = [r for path in (LADDER, ROWS) if path.exists() for r in Dataset(path).rows()
            if r["status"] == "ok" and r["fidelity"] == fid]
    out = {}
    for n in NINE:
        b = _blend(n)
        out[n] = [float(r["phi_core"]) for r in rows if all(abs(float(r[k]) - v) < 1e-6
                                                             for k, v in zip(("S-3", "S-2", "S-1"), b))]
    return out


def report() -> int:
    tables = {s: t for s in SCENES if (t := _table(s)) is not None}
    if not tables:
        print("bridge_offline.py: no scene has runs of four blends yet", file=sys.stderr)
        return 1
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_offline.json").write_text(json.dumps(tables, indent=1))
    for out in tables.values():
        have = out["blends"]
        print(f"scene {out['scene']}: blends {len(have)}")
        print("blend | DEM seeds | DEM mean | bridge | bridge - DEM")
        for n in have:
            print(f"{n} | {', '.join(f'{v:.4f}' for v in out['dem'][n])} | {out['dem_mean'][n]:.4f} | "
                  f"{out['bridge'][n]:.4f} | {out['error'][n]:+.4f}")
        print(f"RMS {out['rms']:.4f}, mean {out['mean_error']:+.4f}, shape RMS {out['shape_rms']:.4f}; Spearman "
              f"nine {out['spearman_all']:.2f}, off the line {out['spearman_off_line']}")
        print(f"ranking DEM    {', '.join(out['ranking_dem'])}\nranking bridge {', '.join(out['ranking_bridge'])}")
    _chart(tables)
    return 0


def _table(scene: str) -> dict | None:
    """The scene's nine-blend comparison, or None while fewer than four blends have runs."""
    from scipy.stats import spearmanr

    dem = _dem_rows(scene)
    have = [n for n in NINE if dem[n]]
    if len(have) < 4:
        return None
    p = predicted(scene)
    d = np.array([np.mean(dem[n]) for n in have])
    b = np.array([p[n] for n in have])
    e = b - d
    off = [i for i, n in enumerate(have) if n in OFF]
    out = {"scene": _fidelity(scene).name, "blends": have,
           "dem": {n: dem[n] for n in have}, "dem_mean": dict(zip(have, map(float, d))),
           "bridge": dict(zip(have, map(float, b))), "error": dict(zip(have, map(float, e))),
           "rms": float(np.sqrt(np.mean(e**2))), "mean_error": float(e.mean()),
           "shape_rms": float(np.sqrt(np.mean((e - e.mean()) ** 2))),
           "spearman_all": float(spearmanr(b, d).statistic),
           "spearman_off_line": float(spearmanr(b[off], d[off]).statistic) if len(off) >= 3 else None,
           "seed_spread": {n: float(np.ptp(dem[n])) for n in have if len(dem[n]) > 1},
           "ranking_dem": [have[i] for i in np.argsort(-d)], "ranking_bridge": [have[i] for i in np.argsort(-b)]}
    return out


def _chart(tables: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(tables), figsize=(7.5 * len(tables), 4.0), squeeze=False)
    for ax, out in zip(axs[0], tables.values()):
        names = out["blends"]
        x = np.arange(len(names))
        for i, n in enumerate(names):
            ax.plot([i] * len(out["dem"][n]), out["dem"][n], "o", color="C0", ms=4, alpha=0.6,
                    label="DEM, each seed" if i == 0 else None)
        ax.plot(x, [out["dem_mean"][n] for n in names], "s", color="C0", label="DEM, mean")
        ax.plot(x, [out["bridge"][n] for n in names], "D", color="C3", label="bridge at the scene (written first)")
        ax.set_xticks(x, [f"{n}\n{'line' if n in ON else 'off'}" for n in names], fontsize=8)
        ax.set_ylabel("phi (the scene's core)")
        ax.set_title(f"{out['scene']}: shape RMS {out['shape_rms']:.3f}, Spearman {out['spearman_all']:.2f}",
                     fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    figs = ROOT / "docs" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    fig.savefig(figs / "dem_bridge_offline.png", dpi=120)


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    pp = sub.add_parser("predict")
    r = sub.add_parser("run")
    for q in (pp, r):
        q.add_argument("--scene", default="cohesive", choices=sorted(SCENES))
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--seeds", default="1,2")
    sub.add_parser("report")
    a = ap.parse_args()
    if a.what == "predict":
        return predict(a.scene)
    if a.what == "run":
        try:
            seeds = [int(v) for v in a.seeds.split(",")]
        except ValueError:
            print(f"bridge_offline.py: --seeds {a.seeds!r} must be comma-separated integers", file=sys.stderr)
            return 2
        if a.workers < 1:
            print(f"bridge_offline.py: --workers {a.workers} must be at least 1", file=sys.stderr)
            return 2
        return run(a.scene, a.workers, seeds)
    return report()


if __name__ == "__main__":
    from meltcast.errors import MeltcastError

    try:
        sys.exit(main())
    except MeltcastError as e:
        print(f"bridge_offline.py: {e}", file=sys.stderr)
        sys.exit(2)
