"""``meltcast optimize`` (and the ``optimize`` shortcut) and ``meltcast predict``."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

from meltcast import validation as V
from meltcast.resources import DEFAULT_USER_DATASET

from meltcast.cli.common import (stopped, _add_calibration_args, _add_materials_arg, _fmt_mu, _fraction,
                                 _json_safe, _materials, _phi_model)


def _add_optimize_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--solids", type=_fraction, default=0.7,
                   help="solids content, mass fraction of the suspension in (0, 1) (default 0.7)")
    p.add_argument("--shear", type=_fraction, default=10.0, help="shear rate, 1/s (default 10)")
    p.add_argument("--objective", default="viscosity", choices=V.OBJECTIVES,
                   help="viscosity (minimise mu_r, default) or packing (maximise Phi_m)")
    p.add_argument("--model", default="dem", choices=V.PHI_MODELS,
                   help="Phi_m model: dem (default: the DEM bridge calibrated to the measured tapped densities, "
                        "shipped with meltcast), gp (GP on the size-compressed DEM campaign), cpm or farr-groot")
    p.add_argument("--surrogate", default=None, metavar="FILE.json",
                   help="a saved model of --model's kind instead of the shipped one (dem: from meltcast calibrate -o; "
                        "gp: from meltcast surrogate -o)")
    _add_calibration_args(p)
    p.add_argument("--kappa", type=_fraction, default=1.0,
                   help="optimise Phi_m - kappa*std, the lower confidence bound (default 1; 0: the mean)")
    p.add_argument("--verify", type=int, default=0, metavar="K",
                   help="verify the K best distinct blends by direct DEM (campaign fidelity)")
    p.add_argument("--verify-fidelity", default="campaign", metavar="LEVEL",
                   help="DEM fidelity level of --verify runs (default campaign, that of the shipped dataset; "
                        "smoke: seconds a run, for trying the pipeline)")
    p.add_argument("--dataset", default=DEFAULT_USER_DATASET,
                   help=f"campaign dataset that --verify runs are appended to (default {DEFAULT_USER_DATASET} "
                        f"under the working directory; the shipped dataset is read-only)")
    p.add_argument("--workers", type=int, default=None, help="parallel DEM runs for --verify (default: min(K, 2))")
    p.add_argument("--scheduler", default=None,
                   help="executor for --verify: local (default), local-dask or tcp://HOST:PORT (also $MELTCAST_SCHEDULER)")
    p.add_argument("--viscosity-model", default="paper", choices=V.VISCOSITY_MODELS,
                   help="relative viscosity model (default: paper, the study's fitted model)")
    p.add_argument("--convention", default="mass", choices=V.CONVENTIONS,
                   help="solids fraction entering Phi = phi/Phi_m (default mass, as the study)")
    p.add_argument("--trials", type=int, default=None, help="sampler trials to add (default 150)")
    p.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    p.add_argument("--study", default=None, help="study name (default derived from the settings)")
    p.add_argument("--storage", default=None,
                   help="Optuna storage URL (default sqlite:///studies/<study>.db in the working directory)")
    _add_materials_arg(p)
    p.add_argument("--bound", action="append", default=[], metavar="CLASS=LO:HI",
                   help="allowed mass fractions of a class by name, e.g. --bound S-1=0.1:0.3 (repeatable)")
    for role, name in (("coarse", "S-3"), ("medium", "S-2"), ("fine", "S-1")):
        p.add_argument(f"--min-{role}", type=_fraction, default=None, metavar="F",
                       help=f"lowest mass fraction of the {role} class ({name} by default)")
        p.add_argument(f"--max-{role}", type=_fraction, default=None, metavar="F",
                       help=f"highest mass fraction of the {role} class ({name} by default)")
    p.add_argument("--no-polish", action="store_true", help="skip the final Nelder-Mead polish trial")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _bounds_from_args(a, mat) -> dict:
    """``{class name: (lo, hi)}`` from ``--bound NAME=LO:HI`` and ``--min/--max-ROLE``."""
    from meltcast.errors import MeltcastError
    from meltcast.materials import class_for_role

    out = {}
    for role in ("coarse", "medium", "fine"):
        lo, hi = getattr(a, f"min_{role}"), getattr(a, f"max_{role}")
        if lo is not None or hi is not None:
            name = class_for_role(role, mat.classes).name
            out[name] = (0.0 if lo is None else lo, 1.0 if hi is None else hi)
    for text in a.bound:
        name, eq, rng = text.rpartition("=")
        parts = rng.split(":")
        try:
            lo, hi = (float(parts[0]), float(parts[1])) if eq and len(parts) == 2 else (None, None)
        except ValueError:
            lo = hi = None
        if lo is None or not name.strip():
            raise MeltcastError(f"--bound {text!r} must read CLASS=LO:HI, e.g. {mat.names[-1]}=0.1:0.3")
        if name.strip() not in mat.names:
            raise MeltcastError(f"--bound names unknown class {name.strip()!r}; the classes are {', '.join(mat.names)}")
        out[name.strip()] = (lo, hi)
    return out


def _default_name_for_this_model(name: str, phi_model: str, quiet: bool) -> str:
    """The default study ``name``, unless its file holds trials of another Phi_m model (a meltcast
    whose shipped model has been re-fitted since, or one from before the model was recorded):
    then ``name-m<hash>``, a study of this model's own, and one line says so. The old study is
    left as it was."""
    from meltcast.study.storage import default_storage, stored_study_attrs

    attrs = stored_study_attrs(default_storage(name), name)
    if attrs is None or attrs.get("phi_model") == phi_model:
        return name  # no such study yet, or one of this model
    new = f"{name}-m{phi_model.split(':')[-1]}"
    if not quiet:
        print(f"note: study {name!r} holds trials of another Phi_m model (the shipped model has changed since); "
              f"this run uses study {new!r}", file=sys.stderr)
    return new


def _run_optimize(a) -> int:
    from meltcast.study import OptimizeSettings, default_study_name, run_study, study_identity
    from meltcast.study.storage import default_storage

    mat = _materials(a)
    model = _phi_model(a, mat)
    settings = OptimizeSettings(
        solids=a.solids, shear=a.shear, objective=a.objective, model=model, trials=a.trials, seed=a.seed,
        study=a.study, storage=a.storage, bounds=_bounds_from_args(a, mat), convention=a.convention,
        viscosity_model=a.viscosity_model, quiet=a.quiet or a.json, polish=not a.no_polish, kappa=a.kappa,
        verify=a.verify, dataset=a.dataset, verify_fidelity=a.verify_fidelity, materials=mat)
    if settings.storage is None:
        # the command line's documented default: one SQLite file per study in ./studies
        names = [c.name for c in model.classes]
        identity = study_identity(settings, model, names)
        name = settings.study or default_study_name(identity)
        if settings.study is None:
            name = _default_name_for_this_model(name, identity["phi_model"], quiet=a.quiet or a.json)
        settings = replace(settings, study=name, storage=default_storage(name))
    executor = None
    if a.verify > 0:
        from meltcast.campaign.executor import get_executor

        executor = get_executor(a.scheduler, a.workers or min(a.verify, 2))
        settings = replace(settings, executor=executor)
    try:  # the shipped or a foreign --dataset is refused inside, before any trial
        res = run_study(settings)
    except KeyboardInterrupt as exc:
        word, code = stopped(exc)
        print(f"meltcast: {exc or word}; every completed trial is saved in the study", file=sys.stderr)
        return code
    finally:
        if executor is not None:
            executor.close()
    from meltcast.report import annotate_study

    annotate_study(res.optuna_study, res.storage, res.to_dict())
    if a.json:
        print(json.dumps(_json_safe(res.to_dict()), indent=2))
        return 0
    _print_result(res)
    print(f"Saved: {res.storage}")
    return 0


def _pm(total) -> str:
    return f" +- {total:.4f}" if total is not None and math.isfinite(total) else ""


def _print_result(res) -> None:
    """The human-readable result: every figure says what it is."""
    b, best = res.blend, res.best
    print(f"Best blend ({res.objective} objective, Phi_m model {res.model}, {res.n_trials} trials in study "
          f"{res.study!r})")
    print(f"  {':'.join(c.name for c in b.classes)} = {b.label()} wt%")
    print(f"  Phi_m = {best.phi_m:.4f}{_pm(best.total_std)}   maximum packing fraction (solid volume fraction "
          f"at which the blend jams)")
    matrix = (res.materials.get("matrix") or {}).get("name", "DNAN")
    print(f"  mu_r  = {_fmt_mu(best.mu_r)}   relative viscosity (suspension over the molten {matrix}) at the mean Phi_m, "
          f"{res.solids:g} solids ({res.convention} fraction), {res.shear:g} 1/s")
    if best.std and res.kappa:
        print(f"          {_fmt_mu(best.mu_r_lcb)} at the lower bound Phi_m - {res.kappa:g} x {best.std:.4f} "
              f"(model std) = {best.phi_lcb:.4f}, which the search optimised")
    u = res.uncertainty
    if best.total_std is not None and math.isfinite(best.total_std):
        parts = ", ".join(f"{k} {u[f'{k}_std']:.4f}" for k in ("surrogate", "fidelity", "calibration")
                          if u.get(f"{k}_std"))
        print(f"  +- is one standard deviation: {u['covers']} ({parts})")
    else:
        print(f"  Phi_m has no +-: {u['covers']}")
    if res.region_note:
        print(f"  Note: {res.region_note}")
    if res.references:
        lcb = bool(res.kappa) and any(r.std for r in res.references)
        print("Reference blends (same models; +- as above; mu_r at the mean Phi_m"
              + (", and at the lower bound the search uses):" if lcb else "):"))
        head = f"  {'blend':<5} {'S-3:S-2:S-1':<12} {'Phi_m':>7} {'+-':>7} {'mu_r':>14}"
        print(head + (f" {'mu_r (bound)':>14}" if lcb else ""))
        for r in res.references:
            pm = f"{r.total_std:7.4f}" if r.total_std is not None and math.isfinite(r.total_std) else f"{'-':>7}"
            line = f"  {r.blend.name:<5} {r.blend.label():<12} {r.phi_m:7.4f} {pm} {_fmt_mu(r.mu_r):>14}"
            print(line + (f" {_fmt_mu(r.mu_r_lcb):>14}" if lcb else ""))
    if res.verification:
        print(f"Verification by direct DEM ({res.verification[0].get('dem_fidelity', 'campaign')} fidelity; "
              f"+- the surrogate's std and the DEM replicate std):")
        order = ":".join(res.verification[0]["blend"])
        print(f"  {'trial':>5} {order:<16} {'predicted':>17} {'DEM':>17} {'z':>6}")
        for v in res.verification:
            x = v["blend"]
            lab = ":".join(f"{100 * x[k]:.1f}" for k in x)
            pred = f"{v['predicted_phi_m']:.4f} +- {v['predicted_std']:.4f}"
            if "error" in v:
                print(f"  {v['trial']:>5} {lab:<16} {pred:>17} failed: {v['error']}")
                continue
            dem = f"{v['dem_phi_m']:.4f} +- {v['dem_std']:.4f}"
            z = f"{v['z']:6.2f}" if v.get("z") is not None else "     -"
            print(f"  {v['trial']:>5} {lab:<16} {pred:>17} {dem:>17} {z}")
        where = res.verification[0].get("dataset")
        if where:
            print(f"  runs appended to {where}")


def _run_predict(a) -> int:
    from meltcast.materials import Blend
    from meltcast.study import predict_blends
    from meltcast.study.uncertainty import region_note, total_uncertainty, uncertainty_covers

    mat = _materials(a)
    blend = Blend.parse(a.blend, mat.classes)
    model = _phi_model(a, mat)
    # the same function as optimize's reference table: the same mu_r for the same blend
    p = predict_blends(model, [blend], solids=a.solids, shear=a.shear, convention=a.convention,
                       rho_m=mat.matrix.density)[0]
    u = total_uncertainty(model, blend.mass_fractions[None, :])
    out = {"blend": blend.as_dict(), "phi_m": p.phi_m, "std": p.std, "total_std": p.total_std,
           "uncertainty": {"covers": uncertainty_covers(model),
                           **{f"{k}_std": float(u[k][0]) for k in ("surrogate", "fidelity", "calibration")}},
           "model": model.name, "region_note": region_note(model, blend.mass_fractions)}
    if a.calibration:
        d = model.describe()
        out["calibration"] = {k: d[k] for k in ("form", "coef", "loo_rmse", "noise", "source", "gp") if k in d}
    if a.solids is not None:
        out.update(solids=a.solids, shear=a.shear, convention=a.convention, mu_r=p.mu_r)
    if a.json:
        print(json.dumps(_json_safe(out), indent=2, allow_nan=False))
        return 0
    name = model.name
    if "calibration" in out:
        c = out["calibration"]
        loo = c["loo_rmse"][c["form"]]
        name += f", calibrated: {c['form']}, " + (f"leave-one-out RMSE {loo:.4f}" if loo is not None else
                                                "one measurement: no leave-one-out error")
    print(f"{blend}: Phi_m = {p.phi_m:.4f}{_pm(p.total_std)} ({name}; maximum packing fraction)")
    print(f"  +- is one standard deviation: {out['uncertainty']['covers']}" if _pm(p.total_std) else
          f"  Phi_m has no +-: {out['uncertainty']['covers']}")
    if "mu_r" in out:
        print(f"  mu_r = {_fmt_mu(p.mu_r)} (relative viscosity, suspension over the molten {mat.matrix.name}) at the mean Phi_m, "
              f"{a.solids:g} solids ({a.convention} fraction), {a.shear:g} 1/s")
    if out["region_note"]:
        print(f"  Note: {out['region_note']}")
    return 0


def register(sub) -> dict:
    """``optimize`` and ``predict``."""
    po = sub.add_parser("optimize", help="find the best S-3:S-2:S-1 blend (Optuna study)")
    _add_optimize_args(po)
    pp = sub.add_parser("predict", help="Phi_m (and mu_r) of one blend")
    pp.add_argument("--blend", required=True, help="S-3:S-2:S-1 as 50:30:20 (the --materials file's classes in its "
                                                   "order), or G-1..G-9")
    _add_materials_arg(pp)
    pp.add_argument("--model", default="dem", choices=V.PHI_MODELS,
                    help="Phi_m model: dem (default: the shipped calibrated DEM bridge), gp, cpm, farr-groot")
    pp.add_argument("--surrogate", default=None, metavar="FILE.json",
                    help="a saved model of --model's kind instead of the shipped one")
    _add_calibration_args(pp)
    pp.add_argument("--solids", type=_fraction, default=None, help="also give mu_r at this solids mass fraction")
    pp.add_argument("--shear", type=_fraction, default=10.0)
    pp.add_argument("--convention", default="mass", choices=V.CONVENTIONS)
    pp.add_argument("--json", action="store_true")
    return {"optimize": _run_optimize, "predict": _run_predict}
