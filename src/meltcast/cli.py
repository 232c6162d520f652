"""Command-line interface: ``meltcast <command>`` and the ``optimize`` shortcut.

Every user error ends in one line on stderr (``meltcast: error: ...``) and exit code 2, never a
traceback; Ctrl-C ends with exit code 130 after saying what was kept. ``--json`` output goes to
stdout alone (progress bars, if any, go to stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Sequence

from .errors import MeltcastError, is_interrupt

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit code 2."""

    def error(self, message):  # noqa: D401 - argparse hook
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    return v


#: ``auto`` and :data:`meltcast.calibration.FORMS` (spelt out: the parser must not import numpy).
CALIBRATION_FORMS = ("auto", "bias", "affine", "fines", "gp")


def _add_calibration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", default=None, metavar="CSV",
                   help="measured Phi_m (header S-3,S-2,S-1,phi_m) to calibrate the model to")
    p.add_argument("--calibration-form", default="auto", choices=CALIBRATION_FORMS,
                   help="correction to the measurements (default auto: the lowest leave-one-out error)")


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


def _fmt_mu(mu) -> str:
    return "not flowable" if mu is None or not math.isfinite(mu) else f"{mu:,.1f}"


def _run_optimize(a) -> int:
    from .study import optimize

    model = _phi_model(a)
    executor = None
    if a.verify > 0:  # a bad --verify is refused by optimize itself
        from .executor import get_executor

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


def _run_fit(a) -> int:
    from .rheology import ModifiedModelFit, compare_models, load_viscosity_csv, parse_fixed

    fixed = parse_fixed(a.fix)
    phi, phi_m, g, y = load_viscosity_csv(a.data)
    fit = ModifiedModelFit(fixed=fixed).fit(phi, phi_m, g, y)
    table = compare_models(phi, phi_m, g, y, fit=fit)
    out = {"params": fit.params_, "stderr": fit.stderr_, "fixed": sorted(fixed), "r": fit.r_,
           "r2": fit.r2_, "r2_log": fit.r2_log_, "rmse_log": fit.rmse_log_, "n_obs": fit.n_obs_,
           "convention": a.convention, "models": table}
    if a.json:
        print(json.dumps(out, indent=2, allow_nan=False, default=_nan_to_none))
        return 0
    print(f"Modified model fitted to {fit.n_obs_} measurements ({a.convention} convention):")
    for k in ("mu", "n", "N"):
        tag = " (fixed)" if k in fixed else f" +- {fit.stderr_[k]:.4g}"
        print(f"  {k:>2} = {fit.params_[k]:.4g}{tag}")
    print(f"  R = {fit.r_:.4f}   R^2 = {fit.r2_:.4f}   RMS ln-residual = {fit.rmse_log_:.4f}")
    print(f"\n  {'model':<18} {'fitted':>6} {'RMS ln':>8} {'R':>8} {'R^2':>8}")
    for row in table:
        print(f"  {row['model']:<18} {row['n_fitted']:>6} {row['rmse_log']:8.4f} {row['r']:8.4f} {row['r2']:8.4f}")
    return 0


def _nan_to_none(o):
    return None


def _phi_model(a):
    """The Phi_m model the arguments name (``--model``, ``--surrogate``, ``--calibration``)."""
    from .packing import get_model

    name = a.model.strip().lower()
    surrogate = getattr(a, "surrogate", None)
    if surrogate and name != "gp":
        raise MeltcastError(f"--surrogate applies to --model gp, not {a.model!r}")
    measured = None
    if a.calibration_form != "auto" and not a.calibration:
        raise MeltcastError(f"--calibration-form {a.calibration_form} needs --calibration CSV")
    if a.calibration:
        from .calibration import load_measured_csv

        measured = load_measured_csv(a.calibration)  # a bad file fails before any model loads
    model = get_model(name, path=surrogate) if name == "gp" else get_model(name)
    if measured is not None:
        from .calibration import CalibratedModel

        model = CalibratedModel.from_csv(model, a.calibration, a.calibration_form, measured)
    return model


def _run_surrogate(a) -> int:
    from .campaign import open_dataset
    from .surrogate import select_surrogate

    X, y = open_dataset(a.dataset).training_data(a.fidelity)
    model, table = select_surrogate(X, y, seed=a.seed)
    model.meta_.update(dataset=str(a.dataset), fidelity=a.fidelity, n_runs=int(y.size))
    from ._version import code_version

    model.meta_["version"] = code_version()
    if a.output:
        model.save(a.output)
    out = {"chosen": {"transform": model.transform, "prior": model.prior}, "cv": table,
           "kernel": str(model.gp_.kernel_), "replicate_std": model.replicate_var_**0.5,
           "n_runs": int(y.size), "saved": a.output}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"GP surrogate on {y.size} runs ({table[0]['n_blends']} blends) of {a.dataset}")
    print(f"  replicate std of DEM Phi_m: {model.replicate_var_**0.5:.4f}")
    print(f"  {'transform':<12} {'prior':<6} {'CV RMSE':>8} {'MAE':>8} {'max':>8} {'z rms':>6}")
    for r in table:
        print(f"  {r['transform']:<12} {r['prior']:<6} {r['rmse']:8.4f} {r['mae']:8.4f} {r['max_abs']:8.4f} {r['z_rms']:6.2f}")
    print(f"  chosen: {model.transform} + {model.prior} prior; kernel {model.gp_.kernel_}")
    if a.output:
        print(f"Saved: {a.output}")
    return 0


def _run_predict(a) -> int:
    from .materials import Blend
    from .rheology import relative_viscosity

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


def _run_pack(a) -> int:
    from .dem.pack import check_save_path, pack

    if a.save:
        check_save_path(a.save)  # refuse before a possibly long run, not after it

    if a.threads is not None:
        import numba

        if not 1 <= a.threads <= numba.config.NUMBA_NUM_THREADS:
            raise MeltcastError(f"--threads {a.threads} must lie in 1..{numba.config.NUMBA_NUM_THREADS}")
        numba.set_num_threads(a.threads)
    res = pack(mono_mm=a.mono, blend=a.blend, n_particles=a.n_particles, friction=a.friction,
               restitution=a.restitution, rolling_friction=a.rolling_friction,
               youngs_modulus=a.youngs_modulus, law=a.law, protocol=a.protocol,
               container=a.container, container_diameter_mm=a.container_diameter,
               lateral_mm=a.lateral, seed=a.seed, dt_scale=a.dt_scale, max_steps=a.max_steps,
               span=a.span, d_min_um=a.d_min, shape=a.shape, clump_rho=a.rho, clump_theta=a.theta,
               clump_max_spheres=a.max_spheres, quiet=a.quiet or a.json)
    if a.save:
        res.save(a.save)
    if a.json:
        print(json.dumps(res.to_dict(), indent=2, default=float))
        return 0
    print(f"{res.protocol}: {res.n_particles} particles, {res.n_steps} steps of {res.dt:.3g} s "
          f"in {res.wall_s:.1f} s ({res.psteps_per_s:,.0f} particle-steps/s)")
    print(f"  phi_core = {res.phi_core:.4f}   phi_bulk = {res.phi_bulk:.4f}")
    if a.save:
        print(f"  saved {a.save}")
    return 0


def _run_clump(a) -> int:
    from .dem.pack import clump_template

    t = clump_template(a.shape, rho=a.rho, theta=a.theta, max_spheres=a.max_spheres, method=a.method)
    if a.save:
        t.save(a.save)
    out = {"shape": a.shape, "method": a.method, "rho": a.rho, "theta": a.theta,
           "max_spheres": a.max_spheres, "n_spheres": t.n_spheres, **t.metrics,
           "centres": t.centres.tolist(), "radii": t.radii.tolist(), "d_eq": t.d_eq}
    out["n_spheres"] = t.n_spheres
    if a.json:
        print(json.dumps(out, indent=2, default=float))
        return 0
    m = t.metrics
    print(f"{a.shape}: {t.n_spheres} spheres (rho {a.rho:g}, theta {a.theta:g} deg, {a.method})")
    print(f"  volume ratio {m.get('volume_ratio', float('nan')):.4f}   RMS deviation "
          f"{m.get('rms_deviation', float('nan')):.4f} d_eq   Hausdorff {m.get('hausdorff', float('nan')):.4f} d_eq")
    if a.save:
        print(f"  saved {a.save}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="meltcast", description="Inverse design of low-viscosity HMX/DNAN melt-cast blends.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, required=True)
    po = sub.add_parser("optimize", help="find the best S-3:S-2:S-1 blend (Optuna study)")
    _add_optimize_args(po)
    pf = sub.add_parser("fit", help="fit the modified viscosity model to measurements")
    pf.add_argument("data", help="CSV with header solids,phi_m,shear_rate,mu_r")
    pf.add_argument("--fix", default=None, help="parameters held fixed, e.g. mu=2.5,N=4")
    pf.add_argument("--convention", default="mass", choices=("mass", "volume"),
                    help="units of the solids column (default mass fraction)")
    pf.add_argument("--json", action="store_true")
    pp = sub.add_parser("predict", help="Phi_m (and mu_r) of one blend")
    pp.add_argument("--blend", required=True, help="S-3:S-2:S-1 as 50:30:20, or G-1..G-9")
    pp.add_argument("--model", default="gp", help="Phi_m model: gp (default: the shipped DEM surrogate), cpm, farr-groot")
    pp.add_argument("--surrogate", default=None, metavar="FILE.json", help="a saved GP surrogate instead of the shipped one")
    _add_calibration_args(pp)
    pp.add_argument("--solids", type=_fraction, default=None, help="also give mu_r at this solids mass fraction")
    pp.add_argument("--shear", type=_fraction, default=10.0)
    pp.add_argument("--convention", default="mass", choices=("mass", "volume"))
    pp.add_argument("--json", action="store_true")
    pk = sub.add_parser("pack", help="one DEM packing run (spheres)")
    src = pk.add_mutually_exclusive_group(required=True)
    src.add_argument("--mono", type=_fraction, metavar="D_MM", help="monodisperse spheres of this diameter, mm")
    src.add_argument("--blend", help="S-3:S-2:S-1 blend drawn from the HMX size distributions")
    pk.add_argument("--n-particles", type=int, default=2000)
    pk.add_argument("--friction", type=_fraction, default=0.5)
    pk.add_argument("--restitution", type=_fraction, default=0.5)
    pk.add_argument("--rolling-friction", type=_fraction, default=0.0)
    pk.add_argument("--youngs-modulus", type=_fraction, default=5e6, help="Pa (default 5e6, softened)")
    pk.add_argument("--law", default="hertz", choices=("hertz", "linear"))
    pk.add_argument("--protocol", default="pour", choices=("pour", "tap", "compress"))
    pk.add_argument("--container", default="periodic", choices=("periodic", "box", "cylinder"))
    pk.add_argument("--container-diameter", type=_fraction, default=None, metavar="D_MM")
    pk.add_argument("--lateral", type=_fraction, default=None, metavar="L_MM",
                    help="lateral size of a periodic or box container, mm (default automatic)")
    pk.add_argument("--shape", default=None,
                    help="particle shape: sphere (default), ellipsoid:A:B:C, polyhedron, cube, a mesh "
                         "file, or 'classes' for each HMX class's own shape; non-spheres are clumps")
    pk.add_argument("--rho", type=_fraction, default=0.3, help="clumps: smallest/largest sphere radius")
    pk.add_argument("--theta", type=_fraction, default=160.0, help="clumps: largest intersection angle, deg")
    pk.add_argument("--max-spheres", type=int, default=None, help="clumps: cap on spheres per clump")
    pk.add_argument("--span", type=_fraction, default=2.5,
                    help="truncate each class's PSD at +-SPAN sigma (recorded; default 2.5)")
    pk.add_argument("--d-min", type=_fraction, default=None, metavar="UM",
                    help="also drop particles finer than this diameter, um (recorded)")
    pk.add_argument("--seed", type=int, default=0)
    pk.add_argument("--dt-scale", type=_fraction, default=1.0)
    pk.add_argument("--max-steps", type=int, default=5_000_000)
    pk.add_argument("--threads", type=int, default=None, help="Numba threads (default: all cores)")
    pk.add_argument("--save", default=None, metavar="FILE", help="write particles (.npz, .vtk or .xyz)")
    pk.add_argument("--json", action="store_true")
    pk.add_argument("--quiet", action="store_true")
    pc = sub.add_parser("clump", help="build a clump template of overlapping spheres for a shape")
    pc.add_argument("--shape", required=True, help="ellipsoid:A:B:C, polyhedron, cube, sphere, or a mesh file")
    pc.add_argument("--rho", type=_fraction, default=0.3)
    pc.add_argument("--theta", type=_fraction, default=160.0)
    pc.add_argument("--max-spheres", type=int, default=None)
    pc.add_argument("--method", default="medial", choices=("medial", "greedy"))
    pc.add_argument("--save", default=None, metavar="FILE.json")
    pc.add_argument("--json", action="store_true")
    pr = sub.add_parser("report", help="HTML page and PNG figures of a saved study")
    pr.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pr.add_argument("--study", default=None, help="study name, where the storage holds several")
    pr.add_argument("-o", "--output", default=None, metavar="report.html",
                    help="HTML page to write (default report.html unless only --png is given)")
    pr.add_argument("--png", default=None, metavar="DIR", help="also write the figures as PNG files here")
    pr.add_argument("--mu-max", type=_fraction, default=1000.0, help="viscosity limit for castable solids (default 1000)")
    pr.add_argument("--blend", action="append", help="another blend for the viscosity curves (repeatable)")
    pd = sub.add_parser("dashboard", help="serve optuna-dashboard over a saved study (loopback)")
    pd.add_argument("study_or_storage", nargs="?", default=None,
                    help="study file (.db), storage URL, or folder (default studies/, newest file)")
    pd.add_argument("--study", default=None)
    pd.add_argument("--host", default="127.0.0.1")
    pd.add_argument("--port", type=int, default=8080)
    ps = sub.add_parser("surrogate", help="fit the GP surrogate to a campaign dataset (cross-validated)")
    ps.add_argument("--dataset", default="surrogate/hmx_campaign.csv")
    ps.add_argument("--fidelity", default="campaign")
    ps.add_argument("-o", "--output", default=None, metavar="FILE.json", help="save the fitted surrogate")
    ps.add_argument("--seed", type=int, default=0)
    ps.add_argument("--json", action="store_true")
    pg = sub.add_parser("campaign", help="DEM packing runs over the simplex, appended to a dataset")
    pg.add_argument("--dataset", default="surrogate/hmx_campaign.csv",
                    help="CSV to append to (created if absent), or a database URL with the table after '#' "
                         "(e.g. postgresql://host/db#campaign; default table meltcast_campaign)")
    pg.add_argument("--fidelity", default="campaign", help="fidelity level (default campaign)")
    pg.add_argument("--n-space", type=int, default=28, help="space-filling interior blends (default 28)")
    pg.add_argument("--design-seed", type=int, default=0, help="seed of the Sobol design (default 0)")
    pg.add_argument("--seeds", type=_seeds, default=[1, 2], help="DEM seeds per blend (default 1,2)")
    pg.add_argument("--adaptive", type=int, default=0, metavar="K",
                    help="instead of the design, add K runs where the surrogate is least certain "
                         "or the optimum most likely")
    pg.add_argument("--workers", type=int, default=None, help="parallel runs (default: all cores)")
    pg.add_argument("--scheduler", default=None,
                    help="executor: local processes (default), local-dask (a Dask LocalCluster) or "
                         "tcp://HOST:PORT (a Dask scheduler); also $MELTCAST_SCHEDULER")
    pg.add_argument("--threads", type=int, default=1, help="Numba threads per run (default 1)")
    pg.add_argument("--json", action="store_true")
    pg.add_argument("--quiet", action="store_true")
    return p


def _seeds(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds {text!r} must be whole numbers separated by commas") from None
    if not out:
        raise argparse.ArgumentTypeError("give at least one seed")
    return out


def _run_campaign(a) -> int:
    from .campaign import FIDELITIES, design, open_dataset, run_campaign
    from .executor import get_executor

    if a.fidelity not in FIDELITIES:
        raise MeltcastError(f"unknown fidelity {a.fidelity!r}; expected one of {', '.join(FIDELITIES)}")
    fid = FIDELITIES[a.fidelity]
    ds = open_dataset(a.dataset)
    ds.rows()  # refuse a foreign or broken file before any run
    ex = get_executor(a.scheduler, a.workers)
    quiet = a.quiet or a.json
    out = {"dataset": ds.where, "fidelity": fid.as_dict(), **ex.describe()}
    if a.adaptive:
        from .surrogate import adaptive_blends

        X, y = ds.training_data(fid.name)
        blends = adaptive_blends(X, y, a.adaptive, seed=a.design_seed)
        seeds = a.seeds[:1]
    else:
        if a.n_space < 0:
            raise MeltcastError(f"--n-space {a.n_space} must be >= 0")
        blends = design(a.n_space, a.design_seed)
        seeds = a.seeds
    out["blends"] = int(len(blends))
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        # Ctrl-C stops the campaign even where the shell started it with SIGINT ignored
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        out.update(run_campaign(ds, blends, seeds, fid, ex, quiet=quiet, threads_per_run=a.threads))
    except KeyboardInterrupt:
        print(f"meltcast: interrupted; every finished run is saved in {ds.where}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        ex.close()
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"campaign {fid.name}: {out['ok']} runs added, {out['failed']} failed, "
              f"{out['skipped']} already done -> {ds.where}")
    return 1 if out["failed"] and not out["ok"] else 0


def _run_report(a) -> int:
    from .report import StudyView, open_study, write_html, write_pngs

    if not (a.mu_max > 1):
        raise MeltcastError(f"--mu-max {a.mu_max:g} must be > 1 (relative to the melt)")
    if a.output is None and a.png is None:
        a.output = "report.html"
    study, _, path = open_study(a.study_or_storage, a.study)
    extra = [b for b in (a.blend or [])]
    v = StudyView(study, extra)
    done = []
    if a.output:
        done.append(str(write_html(v, a.output, a.mu_max)))
    if a.png:
        done += [str(p) for p in write_pngs(v, a.png, a.mu_max)]
    print("\n".join(done))
    return 0


def _run_dashboard(a) -> int:
    from .report import artifact_dir, open_study, resolve_storage

    open_study(a.study_or_storage, a.study)  # one-line errors for missing/corrupt/empty, on a copy
    url, path = resolve_storage(a.study_or_storage)
    if not (0 <= a.port < 65536):
        raise MeltcastError(f"--port {a.port} must lie in 0..65535")
    import optuna_dashboard
    from optuna.artifacts import FileSystemArtifactStore

    adir = artifact_dir(url)
    store = FileSystemArtifactStore(str(adir)) if adir is not None and adir.is_dir() else None
    print(f"meltcast dashboard: {path or url} on http://{a.host}:{a.port}/ (Ctrl-C to stop)", file=sys.stderr)
    if path is not None and a.study_or_storage in (None, "studies", "studies/"):
        others = [p.name for p in sorted(path.parent.glob("*.db")) if p != path]
        if others:
            print(f"  (the newest study file; also in {path.parent}/: {', '.join(others)})", file=sys.stderr)
    optuna_dashboard.run_server(url, host=a.host, port=a.port, artifact_store=store)
    return 0


_COMMANDS = {"optimize": _run_optimize, "fit": _run_fit, "predict": _run_predict, "pack": _run_pack,
             "clump": _run_clump, "campaign": _run_campaign, "surrogate": _run_surrogate,
             "report": _run_report, "dashboard": _run_dashboard}


def _guarded(fn, args) -> int:
    try:
        return fn(args)
    except MeltcastError as exc:
        print(f"meltcast: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("meltcast: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemError as exc:  # Ctrl-C inside a compiled kernel (see errors.is_interrupt)
        if not is_interrupt(exc):
            raise
        print("meltcast: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader (e.g. `| head`) went away: stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``meltcast``."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    return _guarded(_COMMANDS[args.command], args)


def optimize_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``optimize`` (the same as ``meltcast optimize``)."""
    p = _Parser(prog="optimize", description="Find the best S-3:S-2:S-1 blend (Optuna study).")
    _add_optimize_args(p)
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return _guarded(_run_optimize, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
