"""The classes' shapes in the DEM response of the scale bridge (issue 14, design (a): "with shapes").

    python benchmarks/bridge_shapes.py run [--workers 2] [--only KEY,...]   # the DEM pours (resumable)
    python benchmarks/bridge_shapes.py report                               # factors, LOO, chart

The bridge reads every size bin's residual packing from one DEM response of *spheres* with a
rolling resistance of 0.1 (:data:`meltcast.campaign.calibrate.ROLLING_FRICTION`, which stands for
the crystals' irregular shapes). The study's own DEM modelled S-3 as ellipsoidal clumps, S-2 as
polyhedral clumps and S-1 as spheres (science.md), and the materials file declares the same
shapes (``ellipsoid:1.25:1:1``, ``polyhedron``, ``sphere``). Here the response's scene (the
``campaign`` calibration fidelity: 1,500 particles of 0.1 mm equivalent diameter poured into a
periodic box, a 50 MPa contact, seed 0) is run with those clumps at Bo = 0: at the posterior
surface energy S-3 and S-2 are non-cohesive (Bo 0.004 and 0.2 at their medians), so only their
non-cohesive packing enters the bridge. Each shape is run without rolling resistance (the shape
in place of the proxy) and with it (both), beside spheres without it.

The report turns the pours into each class's shape factor, ``phi(shape) / phi(sphere, rolling
0.1)`` at the same friction, interpolated in friction, and calibrates the shipped bridge with
S-3's and S-2's residual packings scaled by those factors (the same calibration as shipped: grid
posterior, discrepancy prior; nothing fitted to the measurements but what the shipped
calibration fits). Packings are the sphere union's (what the DEM packs) and, beside them, the
true shape's volume at the packed positions: the 16-sphere polyhedron holds 74 % of its mesh's
volume, so the two bracket the shape (docs/validation.md, "Clumps").

Rows: ``benchmarks/results/bridge_shapes.jsonl`` (one per pour, flushed as it ends; a rerun
adds only what is missing). Report: ``benchmarks/results/bridge_shapes.json`` and
``docs/figures/dem_bridge_shapes.png``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
ROWS = RES / "bridge_shapes.jsonl"
sys.path.insert(0, str(ROOT / "benchmarks"))

#: the classes' shapes and clump sizes: S-3's 8-sphere ellipsoid holds 0.965 of its volume
#: (where more spheres stop paying, docs/validation.md "Clumps"); S-2's polyhedron at 16
#: spheres 0.74 (30 spheres, 0.83, would double a run's cost)
SHAPES = {"S-3": ("ellipsoid:1.25:1:1", 8), "S-2": ("polyhedron", 16), "S-1": ("sphere", 1)}

#: the pours, in the order run: (class, friction, rolling resistance, clump spheres; None: the
#: class's own from SHAPES). S-2 at 30 spheres checks how S-2's packing moves with the template's
#: fidelity; S-2's friction scan came last (a 16-sphere pour takes 18-25 min on one core here).
DESIGN = [("S-3", 0.35, 0.0, None), ("S-2", 0.35, 0.0, None), ("S-1", 0.35, 0.0, None), ("S-3", 0.35, 0.1, None),
          ("S-2", 0.35, 0.0, 30), ("S-3", 0.15, 0.0, None), ("S-3", 0.6, 0.0, None), ("S-2", 0.35, 0.1, None),
          ("S-2", 0.15, 0.0, None), ("S-2", 0.6, 0.0, None)]


def key(cls: str, mu: float, roll: float, n: int | None = None) -> str:
    shape, n0 = SHAPES[cls]
    return f"{shape}|{n or n0}|mu{mu:g}|roll{roll:g}"


def pour(cls: str, mu: float, roll: float, n_spheres: int | None = None, threads: int = 1) -> dict:
    """One pour of the response's scene (calibration fidelity ``campaign``) with a class's shape
    (its clump of ``n_spheres``, default the class's own)."""
    from meltcast._version import code_version
    from meltcast.campaign.calibrate import CAL_FIDELITIES
    from meltcast.dem import pack as P

    fid = CAL_FIDELITIES["campaign"]
    shape, n = SHAPES[cls]
    n = n_spheres or n
    t0 = time.perf_counter()
    r = P.pack(mono_mm=fid.diameter_mm, n_particles=fid.n_particles, friction=mu, rolling_friction=roll,
               protocol="pour", seed=0, t_max=fid.t_max, core_margin=fid.core_margin,
               youngs_modulus=fid.youngs_modulus, threads=threads,
               **({} if shape == "sphere" else {"shape": shape, "clump_max_spheres": n}))
    true = r.settings.get("phi_true_shape") or {}
    return {"key": key(cls, mu, roll, n), "class": cls, "shape": shape, "max_spheres": n, "friction": mu,
            "rolling_friction": roll, "seed": 0, "phi_core": float(r.phi_core), "phi_bulk": float(r.phi_bulk),
            "phi_core_true_shape": true.get("phi_core"),
            "dt": r.dt, "n_particles": r.n_particles,
            "n_steps": r.n_steps, "wall_s": time.perf_counter() - t0, "warnings": list(r.warnings),
            "fidelity": "campaign", "version": code_version(), "status": "ok"}


def _log():
    """The pours' run log: the calibration's crash-safe JSONL log (a torn last line is cut off
    before the next append), keyed by :func:`key`."""
    from meltcast.campaign.calibrate import RunLog

    return RunLog(ROWS)


def _rows() -> dict:
    return {r["key"]: r for r in _log().rows()}


def run(workers: int, only=None) -> int:
    from meltcast.campaign.executor import drive, get_executor

    log = _log()
    done = log.done()
    todo = [t for t in DESIGN if key(*t) not in done and (not only or key(*t) in only)]
    print(f"{len(todo)} pours to run, {len(done)} done")

    def append(row):
        log.append(row)
        print(f"{row['key']}: phi_core {row.get('phi_core', float('nan')):.4f} ({row.get('status')}, "
              f"{row.get('wall_s', 0):.0f} s)", flush=True)

    def failed(k, err):
        return {"key": key(*k), "status": "failed", "error": err}

    ex = get_executor("local", workers)
    try:
        drive(ex, [(t, pour, t) for t in todo], append, failed, "shape pours", quiet=False)
    finally:
        ex.close()
    return 0


def _spheres_rolling() -> dict:
    """The shipped response's own non-cohesive pours (spheres, rolling 0.1, same scene): friction
    -> phi_core."""
    out = {}
    for line in (ROOT / "surrogate" / "hmx_calibration_runs.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r["fidelity"] == "campaign" and r["bond"] == 0.0 and r["status"] == "ok":
            out[float(r["friction"])] = float(r["phi_core"])
    return out


def _factor(rows: dict, sph: dict, cls: str, roll: float, which: str = "phi_core", n: int | None = None):
    """Class ``cls``'s shape factor against the response's spheres (its clump of ``n`` spheres):
    (frictions, factors) where pours of both exist; None without any."""
    pts = sorted((m, rows[key(cls, m, roll, n)][which] / sph[m]) for m in sph
                 if key(cls, m, roll, n) in rows and rows[key(cls, m, roll, n)].get(which) is not None)
    return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else None


def _factor_fn(f3, f2):
    """(p,) frictions -> (p, 3) factors (S-3, S-2, S-1), each class's factor interpolated
    linearly in friction between its pours (constant beyond them; 1 for a class not given)."""
    def fn(mu):
        mu = np.asarray(mu, float).reshape(-1)
        cols = [np.interp(mu, *f) if f is not None else np.ones_like(mu) for f in (f3, f2)]
        return np.stack(cols + [np.ones_like(mu)], axis=1)
    return fn


def report() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bridge import MEASURED, scaled_calibration, shipped_reading
    from meltcast.models.interaction import load_interaction

    rows = {k: r for k, r in _rows().items() if r.get("status") == "ok"}
    if not rows:
        raise SystemExit("bridge_shapes.py: no pours yet (run `python benchmarks/bridge_shapes.py run` first)")
    sph = _spheres_rolling()
    shipped = shipped_reading()
    inter = load_interaction("shipped")
    out = {"measured": MEASURED, "spheres_rolling_0.1": sph, "pours": list(rows.values()), "cases": []}
    print("pours (Bo 0, the response's scene; phi_core of the sphere union, true shape in brackets):")
    for r in sorted(rows.values(), key=lambda r: (r["class"], r["rolling_friction"], r["friction"])):
        t = r.get("phi_core_true_shape")
        ref = sph.get(r["friction"])
        print(f"  {r['class']} {r['shape']:18s} {r['max_spheres']:2d} spheres, mu {r['friction']:.2f} rolling {r['rolling_friction']:.1f}: "
              f"{r['phi_core']:.4f}" + (f" ({t:.4f})" if t is not None and r["shape"] != "sphere" else "")
              + (f", x {r['phi_core'] / ref:.3f} of the response's spheres" if ref else "")
              + f"  [{r['n_steps']} steps, {r['wall_s']:.0f} s]")

    def case(name, f3, f2):
        res = scaled_calibration(shipped.response, inter, shipped.K, factors=_factor_fn(f3, f2))
        res.update(name=name, S3=None if f3 is None else {"friction": f3[0].tolist(), "factor": f3[1].tolist()},
                   S2=None if f2 is None else {"friction": f2[0].tolist(), "factor": f2[1].tolist()})
        out["cases"].append(res)
        errs = " / ".join(f"{e:+.4f}" for e in res["loo_errors"])
        print(f"  {name:58s} LOO {res['loo_rmse']:.4f} ({errs}); top {', '.join(res['top'])}; "
              f"log10 gamma {res['log10_gamma']:+.2f}")

    f3, f2 = _factor(rows, sph, "S-3", 0.0), _factor(rows, sph, "S-2", 0.0)
    print("the shipped bridge calibrated with S-3's and S-2's residual packings scaled by their shape factors")
    print("(sphere-union packings; each factor interpolated linearly in friction between its pours, constant "
          "beyond; a factor of one pour used at every friction):")
    case("shipped (spheres, rolling 0.1)", None, None)
    if f3 is not None or f2 is not None:
        case("shapes in place of the rolling resistance", f3, f2)
    if f3 is not None and f2 is not None:
        case("  S-3's alone", f3, None)
        case("  S-2's alone", None, f2)
        t3 = _factor(rows, sph, "S-3", 0.0, "phi_core_true_shape")
        case("  S-3 counted with its true volume (an upper bound)", t3, f2)
    f30 = _factor(rows, sph, "S-2", 0.0, n=30)
    if f3 is not None and f30 is not None:
        case("  S-2 as a 30-sphere clump", f3, f30)
    r3, r2 = _factor(rows, sph, "S-3", 0.1), _factor(rows, sph, "S-2", 0.1)
    if r3 is not None or r2 is not None:
        case("shapes and rolling 0.1", r3, r2)
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_shapes.json").write_text(json.dumps(out, indent=1))

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1, 1.4]})
    ax = axs[0]
    m = sorted(sph)
    ax.plot(m, [sph[x] for x in m], "ko-", label="spheres, rolling 0.1 (the shipped response)")
    styles = {("S-3", 0.0, 8): ("C0", "o-"), ("S-2", 0.0, 16): ("C3", "s-"), ("S-2", 0.0, 30): ("C1", "D-"),
              ("S-3", 0.1, 8): ("C0", "o:"), ("S-2", 0.1, 16): ("C3", "s:"), ("S-1", 0.0, 1): ("0.5", "^-")}
    for (cls, roll, n), (col, st) in styles.items():
        pts = sorted((r["friction"], r["phi_core"], r.get("phi_core_true_shape")) for r in rows.values()
                     if r["class"] == cls and r["rolling_friction"] == roll and r["max_spheres"] == n)
        if not pts:
            continue
        lab = f"{cls}: {SHAPES[cls][0]} ({n} spheres), rolling {roll:g}"
        ax.plot([p[0] for p in pts], [p[1] for p in pts], st, color=col, label=lab)
        if cls == "S-3":
            ax.plot([p[0] for p in pts], [p[2] for p in pts], st[0], color=col, mfc="none", alpha=0.6)
    ax.set_xlabel("sliding friction")
    ax.set_ylabel("phi_core, Bo = 0 (sphere union; open: S-3's true volume)")
    ax.set_title("monosized pours of the response's scene", fontsize=9)
    ax.legend(fontsize=6)
    ax = axs[1]
    names = [c["name"] for c in out["cases"]]
    ax.barh(range(len(names)), [c["loo_rmse"] for c in out["cases"]], color="C2")
    ax.set_yticks(range(len(names)), names, fontsize=6)
    ax.invert_yaxis()
    ax.axvline(0.012, color="k", ls="--", label="goal 0.012")
    ax.set_xlabel("LOO RMS over G-1, G-5, G-9 (calibrated as shipped)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "figures" / "dem_bridge_shapes.png", dpi=130)
    print("wrote benchmarks/results/bridge_shapes.json, docs/figures/dem_bridge_shapes.png")
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--only", default="")
    sub.add_parser("report")
    a = ap.parse_args()
    from meltcast.errors import MeltcastError

    try:
        sys.exit(run(a.workers, set(filter(None, a.only.split(",")))) if a.what == "run" else report())
    except MeltcastError as exc:  # a bad --workers, a foreign or damaged rows file: one line
        print(f"bridge_shapes.py: error: {exc}", file=sys.stderr)
        sys.exit(2)
