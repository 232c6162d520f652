"""``meltcast suggest`` (the next blends to measure), ``meltcast export`` (a study as CSV) and
``meltcast studies`` (what a folder or a server holds)."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

from meltcast import validation as V
from meltcast.errors import MeltcastError

from meltcast.cli.common import _add_materials_arg, _fraction, _json_safe, _materials, _phi_model


def _run_suggest(a) -> int:
    from meltcast.models.calibration import load_measured_csv
    from meltcast.study.suggest import suggest

    if a.n < 1:
        raise MeltcastError(f"-n {a.n} must be >= 1")
    mat = _materials(a)
    X, y = load_measured_csv(a.calibration, mat.names)
    cal = a.calibration
    # the model is refitted to the measurements by suggest(), not wrapped in a calibration here
    model = _phi_model(argparse.Namespace(**{**vars(a), "calibration": None, "calibration_form": "auto"}), mat)
    if a.objective == "viscosity":
        if a.solids is None:
            raise MeltcastError("--objective viscosity needs --solids W (the solids mass fraction)")
        V.check("solids content", a.solids, V.Interval(0, 1, closed="neither"))
    V.check("shear rate", a.shear, V.Interval(0, None, closed="neither"))
    picks = suggest(model, X, y, n=a.n, objective=a.objective, solids=a.solids, shear=a.shear,
                    rho_m=mat.matrix.density)
    unit = "Phi_m" if a.objective == "packing" else "mu_r"
    out = {"objective": a.objective, "criterion": "expected improvement over the best measured blend, batch by "
           "kriging believer", "gain_unit": unit, "measured": cal, "n_measured": int(y.size), "model": model.name,
           "suggestions": [p.to_dict() for p in picks]}
    if a.objective == "viscosity":
        out.update(solids=a.solids, shear=a.shear)
    if a.json:
        print(json.dumps(_json_safe(out), indent=2, allow_nan=False))
        return 0
    print(f"Next blends to measure ({a.objective} objective; expected improvement over the best of {y.size} "
          f"measured blends in {cal}, {model.name} model refitted to them):")
    for i, p in enumerate(picks, 1):
        lab = ":".join(f"{100 * v:.1f}" for v in p.blend.values())
        print(f"  {i}. {':'.join(p.blend)} = {lab}  Phi_m {p.phi_m:.4f} +- {p.std:.4f}  expected gain "
              f"{p.expected_gain:.3g} ({unit})")
    if len(picks) < a.n:
        print(f"  (only {len(picks)}: no other blend of the grid is at least 0.02 from those measured and picked)")
    return 0


_EXPORT_FIELDS = ("trial", "source", "state", "phi_m", "std", "phi_m_lcb", "mu_r", "value", "verifies",
                  "dem_phi_m", "dem_std", "dem_fidelity", "predicted_phi_m", "error")


def _run_export(a) -> int:
    import optuna

    from meltcast.paths import writable_file
    from meltcast.report import open_study

    out = writable_file(a.csv, "--csv")
    study, _, _ = open_study(a.study_or_storage, a.study)
    names: list[str] = []
    for t in study.trials:
        for n in t.user_attrs.get("blend", {}):
            if n not in names:
                names.append(n)
    rows = []
    for t in study.trials:
        u = t.user_attrs
        if "blend" not in u:
            continue
        r = {"trial": t.number, "source": u.get("source", "sampler"), "state": t.state.name.lower(),
             "phi_m": u.get("phi_m"), "std": u.get("phi_std", 0.0 if t.state == optuna.trial.TrialState.COMPLETE
                                                     else None),
             "phi_m_lcb": u.get("phi_lcb", u.get("phi_m")), "mu_r": u.get("mu_r"), "value": t.value,
             "verifies": u.get("verifies"), "dem_phi_m": u.get("dem_phi_m"), "dem_std": u.get("dem_std"),
             "dem_fidelity": u.get("dem_fidelity"), "predicted_phi_m": u.get("predicted_phi_m"),
             "error": u.get("error")}
        r.update({n: u["blend"].get(n) for n in names})
        rows.append(r)
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["trial", "source", *names, *_EXPORT_FIELDS[2:]])
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                        for k, v in r.items()})
    tmp.replace(out)
    print(f"{out}: {len(rows)} trials of study {study.study_name!r} "
          f"({sum(r['source'] == 'verify' for r in rows)} verification rows)")
    return 0


def _run_studies(a) -> int:
    import optuna

    from meltcast.study.storage import StudyError, read_only_url

    target = a.where or "studies"
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    if "://" in target and not target.startswith("sqlite:///"):
        sources = [(target, target)]
    else:
        p = Path(target[len("sqlite:///"):] if target.startswith("sqlite:///") else target)
        if p.is_dir():
            files = sorted(p.glob("*.db"))
        elif p.is_file():
            files = [p]
        else:
            raise StudyError(f"{p} is neither a folder of study files nor a study file")
        sources = [(str(f), read_only_url(f)) for f in files]
    listing = []
    for where, url in sources:
        try:
            storage = optuna.storages.RDBStorage(url, skip_compatibility_check=False)
            summaries = optuna.study.get_all_study_summaries(storage)
        except Exception as exc:  # an unreadable file is listed as such, the others still are
            listing.append({"storage": where, "error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__})
            continue
        for s in summaries:
            ua = s.user_attrs
            best = s.best_trial
            listing.append({"storage": where, "study": s.study_name, "trials": s.n_trials,
                            "objective": ua.get("objective"), "solids": ua.get("solids"), "shear": ua.get("shear"),
                            "model": ua.get("model"), "materials": ua.get("materials"),
                            "best_blend": best.user_attrs.get("blend") if best else None,
                            "best_phi_m": best.user_attrs.get("phi_m") if best else None,
                            "best_value": best.value if best else None, "version": ua.get("version")})
    if a.json:
        print(json.dumps(_json_safe(listing), indent=2))
        return 0
    if not listing:
        print(f"no studies in {target}")
        return 0
    for r in listing:
        if "error" in r:
            print(f"{r['storage']}: unreadable ({r['error']})")
            continue
        b = r["best_blend"]
        lab = (":".join(b) + " = " + ":".join(f"{100 * v:.1f}" for v in b.values())) if b else "no completed trial"
        phi = f", Phi_m {r['best_phi_m']:.4f}" if r["best_phi_m"] is not None else ""
        cond = f"{r['objective']}, solids {r['solids']:g}, shear {r['shear']:g} 1/s, model {r['model']}"
        mat = f", materials {r['materials']}" if r["materials"] else ""
        print(f"{r['study']} ({r['storage']}): {r['trials']} trials; {cond}{mat}; best {lab}{phi}")
    return 0


def register(sub) -> dict:
    """``suggest``, ``export`` and ``studies``."""
    ps = sub.add_parser("suggest", help="the next blends to measure (expected improvement under the calibrated model)")
    ps.add_argument("--calibration", required=True, metavar="MEASURED.csv",
                    help="the measured Phi_m so far (header: the class names, then phi_m)")
    ps.add_argument("-n", type=int, default=3, help="how many blends (default 3)")
    ps.add_argument("--objective", default="packing", choices=V.OBJECTIVES,
                    help="packing (maximise Phi_m, default) or viscosity (minimise mu_r at --solids, --shear)")
    ps.add_argument("--solids", type=_fraction, default=None, help="solids mass fraction (viscosity objective)")
    ps.add_argument("--shear", type=_fraction, default=10.0, help="shear rate, 1/s (default 10)")
    ps.add_argument("--model", default="dem", choices=V.PHI_MODELS, help="Phi_m model (default dem)")
    ps.add_argument("--surrogate", default=None, metavar="FILE.json", help="a saved model of --model's kind")
    _add_materials_arg(ps)
    ps.add_argument("--json", action="store_true", help="keys suggestions (blend, phi_m, std, expected_gain), ...")
    pe = sub.add_parser("export", help="every trial of a study (and its verification rows) as CSV")
    pe.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pe.add_argument("--study", default=None, help="study name, where the storage holds several")
    pe.add_argument("--csv", required=True, metavar="FILE.csv", help="where to write")
    pl = sub.add_parser("studies", help="the studies of a folder, a study file or a storage URL")
    pl.add_argument("where", nargs="?", default=None, help="folder (default studies/), .db file, or URL")
    pl.add_argument("--json", action="store_true")
    return {"suggest": _run_suggest, "export": _run_export, "studies": _run_studies}


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: meltcast suggest | export | studies")
