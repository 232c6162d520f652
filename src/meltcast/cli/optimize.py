"""``meltcast optimize`` (and the ``optimize`` shortcut) and ``meltcast predict``."""

from __future__ import annotations

import argparse
import json
import sys


from meltcast.cli.common import (EXIT_INTERRUPTED, _add_calibration_args, _fmt_mu, _fraction,
                                 _phi_model)


def _add_optimize_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--solids", type=_fraction, default=0.7,
                   help="solids content, mass fraction of the suspension in (0, 1) (default 0.7)")
    p.add_argument("--shear", type=_fraction, default=10.0, help="shear rate, 1/s (default 10)")
    p.add_argument("--objective", default="viscosity",
                   help="viscosity (minimise mu_r, default) or packing (maximise Phi_m)")
    p.add_argument("--model", default="gp",
                   help="Phi_m model: gp (default: the DEM surrogate shipped with meltcast), cpm or farr-groot")
    p.add_argument("--surrogate", default=None, metavar="FILE.json", help="a saved GP surrogate instead of the shipped one")
    _add_calibration_args(p)
    p.add_argument("--kappa", type=_fraction, default=1.0,
                   help="optimise Phi_m - kappa*std, the lower confidence bound (default 1; 0: the mean)")
    p.add_argument("--verify", type=int, default=0, metavar="K",
                   help="verify the K best distinct blends by direct DEM (campaign fidelity)")
    p.add_argument("--dataset", default="surrogate/hmx_campaign.csv",
                   help="campaign dataset that --verify runs are appended to")
    p.add_argument("--workers", type=int, default=None, help="parallel DEM runs for --verify (default: min(K, 2))")
    p.add_argument("--scheduler", default=None,
                   help="executor for --verify: local (default), local-dask or tcp://HOST:PORT (also $MELTCAST_SCHEDULER)")
    p.add_argument("--viscosity-model", default="paper",
                   help="relative viscosity model (default: paper, the study's fitted model)")
    p.add_argument("--convention", default="mass", choices=("mass", "volume"),
                   help="solids fraction entering Phi = phi/Phi_m (default mass, as the study)")
    p.add_argument("--trials", type=int, default=None, help="sampler trials to add (default 150)")
    p.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    p.add_argument("--study", default=None, help="study name (default derived from the settings)")
    p.add_argument("--storage", default=None,
                   help="Optuna storage URL (default sqlite:///studies/<study>.db in the working directory)")
    for role, name in (("coarse", "S-3"), ("medium", "S-2"), ("fine", "S-1")):
        p.add_argument(f"--min-{role}", type=_fraction, default=None, metavar="F",
                       help=f"lowest mass fraction of {name} ({role})")
        p.add_argument(f"--max-{role}", type=_fraction, default=None, metavar="F",
                       help=f"highest mass fraction of {name} ({role})")
    p.add_argument("--no-polish", action="store_true", help="skip the final Nelder-Mead polish trial")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _bounds_from_args(a) -> dict:
    out = {}
    for role, name in (("coarse", "S-3"), ("medium", "S-2"), ("fine", "S-1")):
        lo, hi = getattr(a, f"min_{role}"), getattr(a, f"max_{role}")
        if lo is not None or hi is not None:
            out[name] = (0.0 if lo is None else lo, 1.0 if hi is None else hi)
    return out


def _run_optimize(a) -> int:
    from meltcast.study import optimize

    model = _phi_model(a)
    executor = None
    if a.verify > 0:  # a bad --verify is refused by optimize itself
        from meltcast.campaign.executor import get_executor

        executor = get_executor(a.scheduler, a.workers or min(a.verify, 2))
    try:
        res = optimize(a.solids, a.shear, objective=a.objective, model=model, trials=a.trials,
                       seed=a.seed, study=a.study, storage=a.storage, bounds=_bounds_from_args(a),
                       convention=a.convention, viscosity_model=a.viscosity_model,
                       quiet=a.quiet or a.json, polish=not a.no_polish, kappa=a.kappa,
                       verify=a.verify, dataset=a.dataset, executor=executor)
    except KeyboardInterrupt as exc:
        print(f"meltcast: {exc or 'interrupted'}; every completed trial is saved in the study",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    from meltcast.report import annotate_study

    annotate_study(res.optuna_study, res.storage, res.to_dict())
    if a.json:
        print(json.dumps(res.to_dict(), indent=2))
        return 0
    b = res.blend
    print(f"Best blend ({res.objective}, Phi_m model {res.model}, {res.n_trials} trials in study "
          f"{res.study!r})")
    sd = f" +- {res.best.std:.4f}" if res.best.std else ""
    print(f"  S-3:S-2:S-1 = {b.label()} wt%   Phi_m = {res.phi_m:.4f}{sd}   mu_r = {_fmt_mu(res.mu_r)}"
          f"   at {res.solids:g} solids (mass), {res.shear:g} 1/s")
    if res.best.std and res.kappa:
        print(f"  (objective on the lower bound Phi_m - {res.kappa:g} std; mu_r evaluated there)")
    if res.references:
        print("Reference blends (same models):")
        print(f"  {'blend':<5} {'S-3:S-2:S-1':<12} {'Phi_m':>7} {'std':>7} {'mu_r':>14}")
        for r in res.references:
            print(f"  {r.blend.name:<5} {r.blend.label():<12} {r.phi_m:7.4f} {r.std:7.4f} {_fmt_mu(r.mu_r):>14}")
    if res.verification:
        print("Verification by direct DEM (campaign fidelity):")
        print(f"  {'trial':>5} {'S-3:S-2:S-1':<16} {'predicted':>17} {'DEM':>17} {'z':>6}")
        for v in res.verification:
            x = v["blend"]
            lab = ":".join(f"{100 * x[k]:.1f}" for k in ("S-3", "S-2", "S-1"))
            pred = f"{v['predicted_phi_m']:.4f} +- {v['predicted_std']:.4f}"
            if "error" in v:
                print(f"  {v['trial']:>5} {lab:<16} {pred:>17} failed: {v['error']}")
                continue
            dem = f"{v['dem_phi_m']:.4f} +- {v['dem_std']:.4f}"
            z = f"{v['z']:6.2f}" if v.get("z") is not None else "     -"
            print(f"  {v['trial']:>5} {lab:<16} {pred:>17} {dem:>17} {z}")
    print(f"Saved: {res.storage}")
    return 0


def _run_predict(a) -> int:
    from meltcast.materials import Blend
    from meltcast.rheology import relative_viscosity

    blend = Blend.parse(a.blend)
    model = _phi_model(a)
    phi_m, std = model.predict(blend.mass_fractions[None, :], return_std=True)
    out = {"blend": blend.as_dict(), "phi_m": float(phi_m[0]), "std": float(std[0]), "model": model.name}
    if a.calibration:
        d = model.describe()
        out["calibration"] = {k: d[k] for k in ("form", "coef", "loo_rmse", "noise", "source", "gp") if k in d}
    if a.solids is not None:
        out.update(solids=a.solids, shear=a.shear, convention=a.convention,
                   mu_r=relative_viscosity(a.solids, float(phi_m[0]), a.shear, convention=a.convention))
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        name = model.name
        if "calibration" in out:
            c = out["calibration"]
            loo = c["loo_rmse"][c["form"]]
            name += f", calibrated: {c['form']}, " + (f"leave-one-out RMSE {loo:.4f}" if loo is not None else
                                                    "one measurement: no leave-one-out error")
        line = f"{blend}: Phi_m = {out['phi_m']:.4f} +- {out['std']:.4f} ({name})"
        if "mu_r" in out:
            line += f", mu_r = {out['mu_r']:,.1f} at {a.solids:g} solids, {a.shear:g} 1/s"
        print(line)
    return 0


def register(sub) -> dict:
    """``optimize`` and ``predict``."""
    po = sub.add_parser("optimize", help="find the best S-3:S-2:S-1 blend (Optuna study)")
    _add_optimize_args(po)
    pp = sub.add_parser("predict", help="Phi_m (and mu_r) of one blend")
    pp.add_argument("--blend", required=True, help="S-3:S-2:S-1 as 50:30:20, or G-1..G-9")
    pp.add_argument("--model", default="gp", help="Phi_m model: gp (default: the shipped DEM surrogate), cpm, farr-groot")
    pp.add_argument("--surrogate", default=None, metavar="FILE.json", help="a saved GP surrogate instead of the shipped one")
    _add_calibration_args(pp)
    pp.add_argument("--solids", type=_fraction, default=None, help="also give mu_r at this solids mass fraction")
    pp.add_argument("--shear", type=_fraction, default=10.0)
    pp.add_argument("--convention", default="mass", choices=("mass", "volume"))
    pp.add_argument("--json", action="store_true")
    return {"optimize": _run_optimize, "predict": _run_predict}
