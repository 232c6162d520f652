"""Does the binary interaction fitted to *poured* DEM carry over to the *tapped* state?

    python benchmarks/bridge_tap.py run --stage mono [--workers 2] [--taps 10]
    python benchmarks/bridge_tap.py predict      # the tapped binaries' CPM, from the tapped monos
    python benchmarks/bridge_tap.py run --stage binary [--workers 2] [--taps 10]
    python benchmarks/bridge_tap.py report       # table + docs/figures/dem_bridge_tap.png

The shipped bridge (:mod:`meltcast.models.bridge`) is built from pours only: monosized pours give
each size's residual packing, and the binary interaction (:mod:`meltcast.models.interaction`)
was fitted to poured binaries. The measurements are tapped densities. Tapping densifies a
cohesive bed far more than a free-flowing one (docs/validation.md, "Cohesion and tapping":
+0.052 against +0.020 after 30 taps at Bo = 30), so a design that taps nowhere is only right if
the interaction it fitted to pours still holds once both the binaries and their monosized
components are tapped. This script tests that at the ratio where the cohesive term was fitted
(3.5, 70 % coarse by volume: the bridge's binaries at Bo = 0, 100 and 1000):

1. ``mono``: each of the six monosized components in the binary scene's own contact (1 mm coarse
   at Bo = 0, 100/3.5^2, 1000/3.5^2; 1/3.5 mm fines at Bo = 0, 100, 1000; friction 0.3, rolling
   resistance 0.1, 50 MPa, 1,500 spheres), poured then tapped ``--taps`` times (3 mm drops, the
   same taps as the binaries);
2. ``predict``: the shipped interaction's CPM of each binary, from these monos, poured (tap 0)
   and tapped; written to ``benchmarks/results/bridge_tap_predictions.txt`` *before* the binaries
   run (commit it first);
3. ``binary``: the three binaries, poured (their tap 0 repeats the shipped pour rows) and tapped.

Rows: ``benchmarks/results/bridge_tap.jsonl`` (one per run, keyed, so a stopped run resumes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
ROWS = RES / "bridge_tap.jsonl"
#: the first run (2026-12-21), made while a stale Numba cache rebuilt the list inside the time loop
#: in the old row order: another chaotic realisation of the same runs, so the pair shows the
#: run-to-run spread (its predictions were the blind ones, committed before its binaries ran)
RUN1 = RES / "bridge_tap_run1.jsonl"
PRED = RES / "bridge_tap_predictions.txt"
FIG = ROOT / "docs" / "figures" / "dem_bridge_tap.png"
sys.path.insert(0, str(ROOT / "benchmarks"))

RATIO = 3.5
XC = 0.7
BONDS = (0.0, 100.0, 1000.0)  #: the fines' Bond number; the coarse have it over RATIO^2
SCENE = dict(friction=0.3, rolling_friction=0.1, youngs_modulus=5e7)
N_MONO = 1500
T_MAX = 0.5


def _mono_keys():
    for b in BONDS:
        yield {"kind": "mono", "d_mm": 1.0, "bond": b / RATIO**2}
        yield {"kind": "mono", "d_mm": round(1.0 / RATIO, 6), "bond": b}


def _binary_keys():
    for b in BONDS:
        yield {"kind": "binary", "ratio": RATIO, "xc": XC, "bond": b}


def _rows(path: Path | None = None) -> list[dict]:
    path = ROWS if path is None else path
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _done(rows: list[dict], key: dict, taps: int) -> bool:
    """``rows`` hold one of ``key`` tapped at least ``taps`` times (its tap curve holds every tap)."""
    return any(r["key"] == key and r.get("taps_asked", 0) >= taps for r in rows)


def _run_one(key: dict, taps: int) -> dict:
    import bridge
    from meltcast.dem.pack import pack

    t0 = time.perf_counter()
    if key["kind"] == "binary":
        row = bridge.binary(key["xc"], 120, key["ratio"], 0.3, SCENE["youngs_modulus"], 0, key["bond"] or None, 0.1,
                            4.0, taps)
        row = {"key": key, "taps_asked": taps, **row}
    else:
        r = pack(mono_mm=key["d_mm"], n_particles=N_MONO, seed=0, t_max=T_MAX, bond_number=key["bond"] or None,
                 threads=1, quiet=True, **SCENE, **bridge._tap_settings(taps))
        row = {"key": key, "taps_asked": taps, "phi_core": r.phi_core, "phi_bulk": r.phi_bulk, "taps": r.n_taps,
               "tap_curve": r.tap_curve, "steps": r.n_steps, "warnings": r.warnings,
               "wall_s": time.perf_counter() - t0, "version": r.version}
    return row


def run(stage: str, workers: int, taps: int) -> int:
    rows = _rows()
    keys = _missing(rows, (list(_mono_keys()) if stage in ("mono", "all") else [])
                    + (list(_binary_keys()) if stage in ("binary", "all") else []), taps)
    if stage in ("binary", "all") and not PRED.exists():
        print("bridge_tap.py: run 'predict' (and commit its file) before the binaries", file=sys.stderr)
        return 2
    RES.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=max(1, workers)) as ex:
        futs = {ex.submit(_run_one, k, taps): k for k in keys}
        for f in futs:
            row = f.result()
            with open(ROWS, "a") as fh:
                fh.write(json.dumps(row) + "\n")
            curve = row.get("tap_curve") or []
            print(json.dumps(row["key"]), f"poured {curve[0]['phi_core']:.4f}" if curve else "",
                  f"tapped {row['phi_core']:.4f} after {row.get('taps')} taps, {row['wall_s']:.0f} s", flush=True)
    return 0


def _curve(row: dict, tap: int, what: str = "phi_core") -> float:
    for h in row["tap_curve"]:
        if h["tap"] == tap:
            return float(h[what])
    return math.nan


def _find(rows, key):
    hit = [r for r in rows if r["key"] == key]
    return hit[-1] if hit else None


def _predictions(rows, taps: int, xcs=None) -> list[dict]:
    """The shipped interaction's CPM of each binary at tap 0 and at ``taps``, from the monos."""
    from meltcast.models.bridge import load_bridge
    from meltcast.models.interaction import BinaryRun, load_interaction

    inter = load_interaction("shipped")
    K = float(load_bridge().K)  # the shipped bridge's compaction index, as the interaction was fitted at
    out = []
    for b in BONDS:
        mc = _find(rows, {"kind": "mono", "d_mm": 1.0, "bond": b / RATIO**2})
        mf = _find(rows, {"kind": "mono", "d_mm": round(1.0 / RATIO, 6), "bond": b})
        if mc is None or mf is None:
            continue
        xc = XC if xcs is None else xcs.get(b, XC)
        res = {"bond": b, "xc": xc}
        for tap in sorted({0, min(10, taps), taps}):
            ph = (_curve(mc, tap), _curve(mf, tap))
            run = BinaryRun(RATIO, xc, 0.5, ph, (b / RATIO**2, b))
            res[f"mono_{tap}"] = ph
            res[f"cpm_{tap}"] = float(inter.binary(run, K)[0])
        out.append(res)
    return out


def _binaries(rows, taps: int):
    """The binary rows by Bond number, their core compositions, and the CPM predicted for each
    at that composition (:func:`_predictions`)."""
    bins = {b: _find(rows, {"kind": "binary", "ratio": RATIO, "xc": XC, "bond": b}) for b in BONDS}
    xcs = {b: r["xc_core"] for b, r in bins.items() if r is not None and r.get("xc_core")}
    return bins, xcs, {p["bond"]: p for p in _predictions(rows, taps, xcs)}


def _missing(rows, keys, taps: int) -> list[dict]:
    """The ``keys`` that ``rows`` hold no run of, tapped at least ``taps`` times."""
    return [k for k in keys if not _done(rows, k, taps)]


def predict(taps: int) -> int:
    rows = _rows()
    missing = _missing(rows, _mono_keys(), taps)
    if missing:  # nothing written: the committed predictions stay as they are
        print(f"bridge_tap.py: {len(missing)} of the 6 monos have no run of {taps} taps or more "
              f"(run 'run --stage mono --taps {taps}' first)", file=sys.stderr)
        return 2
    pred = _predictions(rows, taps)
    lines = [f"# bridge_tap.py predict, {time.strftime('%Y-%m-%d %H:%M')} UTC: the shipped interaction's CPM of the",
             f"# ratio-{RATIO} binaries at {XC:.0%} coarse (nominal), from this scene's monosized beds, poured and after",
             f"# {taps} taps, written before the binaries ran"]
    for p in pred:
        lines.append(f"Bo {p['bond']:g}: poured {p['cpm_0']:.4f}, {taps} taps {p[f'cpm_{taps}']:.4f}"
                     f"  (monos coarse/fine poured {p['mono_0'][0]:.4f}/{p['mono_0'][1]:.4f}, tapped "
                     f"{p[f'mono_{taps}'][0]:.4f}/{p[f'mono_{taps}'][1]:.4f})")
    PRED.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def report(taps: int) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _rows()
    missing = _missing(rows, [*_mono_keys(), *_binary_keys()], taps)
    if missing:  # nothing written
        print(f"bridge_tap.py: {len(missing)} of the 9 runs have no run of {taps} taps or more", file=sys.stderr)
        return 2
    bins, xcs, pred = _binaries(rows, taps)
    bins1, _, pred1 = _binaries(_rows(RUN1), taps)
    print("| fines' Bo | taps | monos coarse / fine | binary DEM | CPM (shipped interaction) | CPM - DEM "
          "| first run: DEM, CPM - DEM |")
    print("|---|---|---|---|---|---|---|")
    table = []
    for b in BONDS:
        r, p = bins[b], pred.get(b)
        if r is None or p is None:
            continue
        for tap in sorted({0, min(10, taps), taps}):
            dem = _curve(r, tap)
            r1, p1 = bins1.get(b), pred1.get(b)
            dem1 = _curve(r1, tap) if r1 is not None else math.nan
            cpm1 = p1[f"cpm_{tap}"] if p1 is not None else math.nan
            table.append({"bond": b, "tap": tap, "dem": dem, "cpm": p[f"cpm_{tap}"], "mono": p[f"mono_{tap}"],
                          "dem_run1": dem1, "cpm_run1": cpm1})
            print(f"| {b:g} | {tap} | {p[f'mono_{tap}'][0]:.3f} / {p[f'mono_{tap}'][1]:.3f} | {dem:.3f} | "
                  f"{p[f'cpm_{tap}']:.3f} | {p[f'cpm_{tap}'] - dem:+.3f} | {dem1:.3f}, {cpm1 - dem1:+.3f} |")
    for tap in sorted({0, taps}):
        e = [x["cpm"] - x["dem"] for x in table if x["tap"] == tap]
        e1 = [x["cpm_run1"] - x["dem_run1"] for x in table if x["tap"] == tap]
        if e:
            print(f"RMS CPM - DEM at {tap} taps: {math.sqrt(np.mean(np.square(e))):.4f} (first run "
                  f"{math.sqrt(np.mean(np.square(e1))):.4f})")
    json.dump({"rows": table, "xc_core": xcs, "taps": taps}, open(RES / "bridge_tap.json", "w"), indent=1)
    if not table:
        return 0
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for b, col in zip(BONDS, ("C0", "C1", "C3")):
        r = bins[b]
        if r is None:
            continue
        t = [h["tap"] for h in r["tap_curve"]]
        ax[0].plot(t, [h["phi_core"] for h in r["tap_curve"]], "-", color=col, label=f"binary DEM, fines Bo {b:g}")
        mf = _find(rows, {"kind": "mono", "d_mm": round(1.0 / RATIO, 6), "bond": b})
        ax[0].plot([h["tap"] for h in mf["tap_curve"]], [h["phi_core"] for h in mf["tap_curve"]], ":", color=col,
                   label=f"fines alone, Bo {b:g}")
        pts = [x for x in table if x["bond"] == b]
        ax[1].plot([x["tap"] for x in pts], [x["dem"] for x in pts], "o-", color=col, label=f"DEM, Bo {b:g}")
        ax[1].plot([x["tap"] for x in pts], [x["cpm"] for x in pts], "s--", color=col, mfc="none",
                   label=f"CPM from the monos, Bo {b:g}")
    ax[0].set(xlabel="taps (3 mm drops)", ylabel="phi_core", title=f"ratio {RATIO}, {XC:.0%} coarse: tap curves")
    ax[1].set(xlabel="taps", ylabel="phi_core", title="binary DEM against the pour-fitted CPM")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    FIG.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIG, dpi=120)
    print(f"wrote {FIG.relative_to(ROOT)}")
    return 0


def main() -> int:
    from meltcast.hugepages import reexec

    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run")
    r.add_argument("--stage", choices=("mono", "binary", "all"), default="mono")
    r.add_argument("--workers", type=int, default=2)
    for p in (r, sub.add_parser("predict"), sub.add_parser("report")):
        p.add_argument("--taps", type=int, default=10)
    a = ap.parse_args()
    if a.taps < 1:
        print(f"bridge_tap.py: --taps {a.taps} must be a whole number >= 1", file=sys.stderr)
        return 2
    if a.what == "run":
        return run(a.stage, a.workers, a.taps)
    if a.what == "predict":
        return predict(a.taps)
    return report(a.taps)


if __name__ == "__main__":
    sys.exit(main())
