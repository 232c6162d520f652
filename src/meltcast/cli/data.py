"""Commands over data: ``meltcast fit`` (viscosity model), ``surrogate`` (GP on a campaign),
``campaign`` (DEM runs over the simplex) and ``calibrate`` (DEM parameters to measured tapped
densities, through the scale bridge)."""

from __future__ import annotations

import json
import math
import sys

from meltcast import validation as V
from meltcast.errors import MeltcastError
from meltcast.resources import DEFAULT_USER_DATASET, SHIPPED

from meltcast.cli.common import _add_materials_arg, _json_safe, _seeds, report_stop


def _num(v, spec: str, blank: str = "-") -> str:
    """``v`` formatted, or ``blank`` where the figure is undefined (None, nan, inf)."""
    return format(v, spec) if v is not None and math.isfinite(v) else format(blank, f">{spec.split('.')[0]}")


def _run_fit(a) -> int:
    """Fit the modified model; undefined figures are ``null`` in JSON and ``-`` in the table."""
    from meltcast.rheology import ModifiedModelFit, compare_models, load_viscosity_csv, parse_fixed

    fixed = parse_fixed(a.fix)
    phi, phi_m, g, y = load_viscosity_csv(a.data)
    fit = ModifiedModelFit(fixed=fixed).fit(phi, phi_m, g, y)
    table = compare_models(phi, phi_m, g, y, fit=fit)
    out = {"params": fit.params_, "stderr": fit.stderr_, "fixed": sorted(fixed), "r": fit.r_,
           "r2": fit.r2_, "r2_log": fit.r2_log_, "rmse_log": fit.rmse_log_, "n_obs": fit.n_obs_,
           "convention": a.convention, "models": table}
    if a.json:
        print(json.dumps(_json_safe(out), indent=2, allow_nan=False))
        return 0
    print(f"Modified model fitted to {fit.n_obs_} measurements ({a.convention} convention):")
    for k in ("mu", "n", "N"):
        se = fit.stderr_[k]
        tag = " (fixed)" if k in fixed else (f" +- {se:.4g}" if math.isfinite(se) else
                                             " (standard error undetermined by these data)")
        print(f"  {k:>2} = {fit.params_[k]:.4g}{tag}")
    print(f"  R = {_num(fit.r_, '.4f')}   R^2 = {_num(fit.r2_, '.4f')}   RMS ln-residual = {fit.rmse_log_:.4f}")
    print(f"\n  {'model':<18} {'fitted':>6} {'RMS ln':>8} {'R':>8} {'R^2':>8}")
    for row in table:
        print(f"  {row['model']:<18} {row['n_fitted']:>6} {_num(row['rmse_log'], '8.4f')} "
              f"{_num(row['r'], '8.4f')} {_num(row['r2'], '8.4f')}")
    notes = [f"  {row['model']}: {row['note']}" for row in table if row.get("note")]
    if notes:
        print("\n".join(["", *notes]))
    return 0


def _run_surrogate(a) -> int:
    from meltcast.campaign.dataset import open_datasets
    from meltcast.models.surrogate import select_surrogate

    from meltcast.cli.common import _materials
    from meltcast.errors import DataError

    mat = _materials(a)
    if not mat.is_default and not a.dataset:
        raise DataError("the shipped campaign holds the study's HMX runs; give --dataset with the runs of "
                        f"meltcast campaign --materials {mat.path}")
    specs = a.dataset or [SHIPPED]  # default: the shipped campaign, wherever meltcast is installed
    if mat.is_default:
        ds = open_datasets(specs)
    else:
        from meltcast.campaign.dataset import CombinedDataset, open_dataset

        parts = [open_dataset(s, names=mat.names) for s in specs]
        ds = parts[0] if len(parts) == 1 else CombinedDataset(parts)
    from meltcast.campaign.runs import is_stale

    X, y = ds.training_data(a.fidelity, None if mat.is_default else mat.classes_fingerprint, exclude=is_stale)
    model, table = select_surrogate(X, y, seed=a.seed, classes=mat.classes)
    model.meta_.update(dataset=" + ".join(str(s) for s in specs), fidelity=a.fidelity, n_runs=int(y.size))
    from meltcast._version import code_version

    model.meta_["version"] = code_version()
    if a.output:
        model.save(a.output)
    out = {"chosen": {"transform": model.transform, "prior": model.prior}, "cv": table,
           "kernel": str(model.gp_.kernel_), "replicate_std": model.replicate_var_**0.5,
           "n_runs": int(y.size), "saved": a.output}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"GP surrogate on {y.size} runs ({table[0]['n_blends']} blends) of {ds.where}")
    print(f"  replicate std of DEM Phi_m: {model.replicate_var_**0.5:.4f}")
    print(f"  {'transform':<12} {'prior':<6} {'CV RMSE':>8} {'MAE':>8} {'max':>8} {'z rms':>6}")
    for r in table:
        print(f"  {r['transform']:<12} {r['prior']:<6} {r['rmse']:8.4f} {r['mae']:8.4f} {r['max_abs']:8.4f} {r['z_rms']:6.2f}")
    print(f"  chosen: {model.transform} + {model.prior} prior; kernel {model.gp_.kernel_}")
    if a.output:
        print(f"Saved: {a.output}")
    return 0


def _run_campaign(a) -> int:
    from meltcast.campaign import FIDELITIES, design, run_campaign
    from meltcast.campaign.runs import is_stale
    from meltcast.campaign.dataset import open_dataset, open_datasets
    from meltcast.campaign.executor import get_executor

    if a.fidelity not in FIDELITIES:
        raise MeltcastError(f"unknown fidelity {a.fidelity!r}; expected one of {', '.join(FIDELITIES)}")
    fid = FIDELITIES[a.fidelity]
    if a.resume_any_code and not a.checkpoint_dir:
        raise MeltcastError("--resume-any-code resumes the checkpoints of a --checkpoint-dir DIR; none was given")
    from meltcast.cli.common import _materials

    mat = _materials(a)
    names = None if mat.is_default else mat.names
    ds = open_dataset(a.dataset, write=True, names=names)  # the shipped dataset is read-only: refused here
    ds.rows()  # refuse a foreign or broken file (or one of other classes) before any run
    ex = get_executor(a.scheduler, a.workers)
    quiet = a.quiet or a.json
    out = {"dataset": ds.where, "fidelity": fid.as_dict(), **ex.describe()}
    if a.adaptive:
        from meltcast.models.surrogate import adaptive_blends

        if mat.is_default:  # what the shipped surrogate learned from plus the runs added since
            X, y = open_datasets([SHIPPED, a.dataset]).training_data(fid.name, exclude=is_stale)
        else:
            X, y = ds.training_data(fid.name, mat.classes_fingerprint, exclude=is_stale)
        blends = adaptive_blends(X, y, a.adaptive, seed=a.design_seed, classes=mat.classes)
        seeds = a.seeds[:1]
    else:
        if a.n_space < 0:
            raise MeltcastError(f"--n-space {a.n_space} must be >= 0")
        blends = design(a.n_space, a.design_seed, k=len(mat.classes))
        seeds = a.seeds
    out["blends"] = int(len(blends))
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        # Ctrl-C stops the campaign even where the shell started it with SIGINT ignored
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        out.update(run_campaign(ds, blends, seeds, fid, ex, quiet=quiet, threads_per_run=a.threads,
                                classes=None if mat.is_default else mat.classes, checkpoint_dir=a.checkpoint_dir,
                                resume_any_code=a.resume_any_code))
    except KeyboardInterrupt as exc:
        return report_stop(exc, f"every finished run is saved in {ds.where}")
    finally:
        ex.close()
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"campaign {fid.name}: {out['ok']} runs added, {out['failed']} failed, "
              f"{out['skipped']} already done -> {ds.where}")
        if out["stale"]:
            print(f"  ({out['stale']} earlier runs of {fid.name!r} were made at its former settings: run again, "
                  f"and no longer used for training)")
    return 1 if out["failed"] and not out["ok"] else 0


def _readings(classes) -> dict:
    """The classes under each reading of their lognormal spreads, the given one first:
    ``{"log10": ..., "ln": ...}`` in that order or the other."""
    if not any(c.psd is None and c.sigma > 0 for c in classes):
        raise MeltcastError("--ln-prior averages two readings of the classes' lognormal spreads; these classes have "
                            "none (each is monosized or has a measured size distribution): use --ln-prior 0")
    base = classes[0].log_base
    if any(abs(c.log_base - base) > 1e-12 for c in classes):
        raise MeltcastError("--ln-prior averages two readings of the spreads; the classes are read in "
                            f"different bases ({', '.join(f'{c.name} {c.log_base:g}' for c in classes)})")
    if base == 10.0:
        order = (("log10", 10.0), ("ln", math.e))
    elif abs(base - math.e) < 1e-12:
        order = (("ln", base), ("log10", 10.0))
    else:
        raise MeltcastError(f"--ln-prior averages the log10 and ln readings; the classes are read in base {base:g}")
    return {k: tuple(c if b == base else c.with_(log_base=b) for c in classes) for k, b in order}


def _run_calibrate(a) -> int:
    from meltcast.campaign.calibrate import CAL_FIDELITIES, RunLog, run_mono_design, training_rows
    from meltcast.campaign.executor import get_executor
    from meltcast.models.bridge import (HMX_LN_PRIOR, AmplitudeAverage, BridgeCalibration, BridgeMixture,
                                        DiscrepancyPrior, MonoResponse, amplitude_posteriors)
    from meltcast.models.calibration import load_measured_csv
    from meltcast.paths import writable_file

    if a.fidelity not in CAL_FIDELITIES:
        raise MeltcastError(f"unknown calibration fidelity {a.fidelity!r}; expected one of {', '.join(CAL_FIDELITIES)}")
    fid = CAL_FIDELITIES[a.fidelity]
    if not (math.isfinite(a.compaction_index) and a.compaction_index > 0):
        raise MeltcastError(f"compaction index K = {a.compaction_index!r} must be a finite number > 0")
    from meltcast.cli.common import _materials

    mat = _materials(a)
    from meltcast.resources import dataset_path

    # 'shipped': the study's three tapped densities and the paper's ordering, wherever meltcast is installed
    a.measured = dataset_path(a.measured, "hmx_measured.csv")
    if a.below is not None:
        a.below = dataset_path(a.below, "hmx_below.csv")
    X, y = load_measured_csv(a.measured, mat.names)  # checked before any DEM run
    below = load_measured_csv(a.below, mat.names, column="below") if a.below else None
    from meltcast.models.interaction import load_interaction

    interaction = load_interaction(a.interaction)  # so is the interaction file
    if y.size < 2:
        raise MeltcastError(f"{a.measured}: {y.size} measured blend; calibration with leave-one-out needs >= 2")
    p_ln = (HMX_LN_PRIOR if mat.is_default else 0.0) if a.ln_prior is None else a.ln_prior
    if not (math.isfinite(p_ln) and 0.0 <= p_ln < 1.0):
        raise MeltcastError(f"--ln-prior {a.ln_prior!r} must be a probability in [0, 1): the prior weight of the "
                            f"ln reading (0: the materials' own reading alone)")
    disc = a.discrepancy.strip().lower()
    if disc in ("average", "auto"):
        disc_prior = DiscrepancyPrior()
    else:
        try:
            amp = float(disc)
        except ValueError:
            amp = math.nan
        if not (math.isfinite(amp) and amp > 0):
            raise MeltcastError(f"--discrepancy {a.discrepancy!r} must be 'average', 'auto' or an amplitude > 0 "
                                f"(Phi_m units)")
        disc_prior = DiscrepancyPrior(gp_std=amp)
    if a.output:
        writable_file(a.output, "--output")
    log = RunLog(dataset_path(a.runs, "hmx_calibration_runs.jsonl"))
    log.rows()  # a foreign or broken run log is refused before any run
    quiet = a.quiet or a.json
    ex = get_executor(a.scheduler, a.workers)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        counts = run_mono_design(log, fid, ex, quiet=quiet)
    except KeyboardInterrupt as exc:
        return report_stop(exc, f"every finished run is saved in {log.path}")
    finally:
        ex.close()
    rows = training_rows(log, fid.name)
    from meltcast._version import code_version

    # the DEM response is dimensionless (Bond number x friction): any materials' classes use it
    response = MonoResponse(rows)

    def bridge(classes):
        base = BridgeCalibration(response, K=a.compaction_index, classes=classes, interaction=interaction,
                                 prior=disc_prior)
        return AmplitudeAverage(base) if disc == "average" else base

    if p_ln > 0.0:
        readings = _readings(mat.classes)
        prior = [p_ln if label == "ln" else 1.0 - p_ln for label in readings]
        model = BridgeMixture([bridge(c) for c in readings.values()], prior, list(readings))
    else:
        model = bridge(mat.classes)
    model.fit(X, y, source=str(a.measured), below=below, below_source=str(a.below or ""))
    post = model.posterior_summary()
    loo = model.loo()
    model.meta_.update(runs=str(log.path), dem_design=fid.as_dict(), n_runs=len(rows), version=code_version(),
                       materials=mat.path,
                       command="meltcast calibrate " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "")
    if a.output:
        model.save(a.output)
    from meltcast.materials import Blend

    refs = Blend.references() if mat.is_default else []
    import numpy as np

    pm, ps = (model.predict(np.array([b.mass_fractions for b in refs]), return_std=True) if refs
              else (np.zeros(0), np.zeros(0)))
    out = {"params": post["params"], "std": post["std"], "correlation": post["correlation"], "map": post["map"],
           "loo_rmse": loo["loo_rmse"], "loo": loo["loo"], "log_evidence": model.log_evidence(),
           "gp_std": model.gp_std_, "K": model.K, "readings": post.get("readings"),
           "discrepancy": amplitude_posteriors(model),
           "censored": model.censored_summary() if below is not None else None,
           "interaction": {**interaction.describe(), "source": interaction.meta.get("path", "de Larrard")}, "runs": {**counts, "log": str(log.path),
           "used": len(rows)}, "reference_blends": {b.name: {"phi_m": float(m), "std": float(s)}
                                                   for b, m, s in zip(refs, pm, ps)},
           "saved": a.output}
    if a.json:
        print(json.dumps(_json_safe(out), indent=2, allow_nan=False))
        return 0
    p, sd = post["params"], post["std"]
    print(f"DEM bridge calibrated to {y.size} measured blends ({a.measured}); {len(rows)} DEM runs in {log.path}")
    print(f"  surface energy  gamma = {p['surface_energy']:.3g} J/m^2 (log10 {p['log10_surface_energy']:.2f} "
          f"+- {sd['log10_surface_energy']:.2f})")
    print(f"  friction        mu    = {p['friction']:.3f} +- {sd['friction']:.3f}   correlation {post['correlation']:+.2f}")
    it = interaction.describe()
    print("  interaction     " + ("de Larrard's functions" if interaction.is_de_larrard else
                                  f"DEM-fitted: ratio exponent 1 + ((r - 1) / {it['r1']:g})^{it['n']:g}, cohesive "
                                  f"loosening B0 {format(it['B0'], '.3g') if it['B0'] is not None else 'none'} "
                                  f"({interaction.meta.get('path', '')})"))
    def amp(c):
        """A reading's (or the model's) discrepancy amplitude, in words."""
        if isinstance(c, AmplitudeAverage):
            return f"discrepancy std averaged, mean {c.amplitude_summary()['mean']:.3g}"
        return f"discrepancy std {c.gp_std_:g}"

    readings = isinstance(model, BridgeMixture) and not isinstance(model, AmplitudeAverage)
    if readings:
        print("  readings        " + ", ".join(f"{k} {w:.2f} (prior {p:.2f}, {amp(c)})" for k, w, p, c in
                                             zip(model.labels, model.weights_, model.prior_w, model.components))
              + ": the size spreads' base, averaged by evidence")
        print(f"  log evidence    {out['log_evidence']:.3f} (of the average)")
    else:
        print(f"  log evidence    {out['log_evidence']:.3f} ({amp(model)}; compare materials readings or K by its "
              f"difference)")
    if disc == "average":
        first = model.components[0] if readings else model
        print("  discrepancy     its amplitude integrated out: " + ", ".join(f"{v:g}" for v in first.amplitudes)
              + " at equal prior weights, weighted by evidence")
    if below is not None:
        cen = out["censored"]
        nb = below[1].size
        print(f"  censored        {nb} blend{'s' if nb != 1 else ''} measured below a bound ({a.below}); probability of the "
              f"bounds given the measured values alone {cen['p_given_measured']:.2f}")
        if cen["min_kept_draws"] < 200:
            print(f"  warning: at some parameter values only {cen['min_kept_draws']} of {cen['draws']} joint draws meet "
                  f"the bounds; the censored moments there are rough (the bounds lie far in the model's lower tail)",
                  file=sys.stderr)
    print(f"  leave-one-out RMS error {loo['loo_rmse']:.4f}:")
    for r in loo["loo"]:
        print(f"    {':'.join(f'{100 * v:.0f}' for v in r['blend']):>9}  measured {r['measured']:.4f}  "
              f"predicted {r['predicted']:.4f} +- {r['std']:.4f}")
    if refs:
        best = int(np.argmax(pm))
        print("  reference blends: " + "  ".join(f"{b.name} {m:.3f}" for b, m in zip(refs, pm))
              + f"   (highest: {refs[best].name})")
    if a.output:
        print(f"Saved: {a.output}  (use it: optimize --model dem --surrogate {a.output})")
    return 0


def register(sub) -> dict:
    """``fit``, ``surrogate``, ``campaign`` and ``calibrate``."""
    pf = sub.add_parser("fit", help="fit the modified viscosity model to measurements")
    pf.add_argument("data", help="CSV with header solids,phi_m,shear_rate,mu_r")
    pf.add_argument("--fix", default=None, help="parameters held fixed, e.g. mu=2.5,N=4")
    pf.add_argument("--convention", default="mass", choices=V.CONVENTIONS,
                    help="units of the solids column (default mass fraction)")
    pf.add_argument("--json", action="store_true")
    ps = sub.add_parser("surrogate", help="fit the GP surrogate to a campaign dataset (cross-validated)")
    ps.add_argument("--dataset", action="append", default=None, metavar="CSV|URL#table|shipped",
                    help="campaign dataset to fit to (repeat to combine; 'shipped': the dataset installed with "
                         "meltcast, the default; e.g. --dataset shipped --dataset " + DEFAULT_USER_DATASET + ")")
    ps.add_argument("--fidelity", default="campaign")
    _add_materials_arg(ps)
    ps.add_argument("-o", "--output", default=None, metavar="FILE.json", help="save the fitted surrogate")
    ps.add_argument("--seed", type=int, default=0)
    ps.add_argument("--json", action="store_true")
    pg = sub.add_parser("campaign", help="DEM packing runs over the simplex, appended to a dataset")
    pg.add_argument("--dataset", default=DEFAULT_USER_DATASET,
                    help=f"CSV to append to (created if absent; default {DEFAULT_USER_DATASET} under the working "
                         "directory; the shipped dataset is read-only), or a database URL with the table after '#' "
                         "(e.g. postgresql://host/db#campaign; default table meltcast_campaign)")
    pg.add_argument("--fidelity", default="campaign", help="fidelity level (default campaign)")
    _add_materials_arg(pg)
    pg.add_argument("--n-space", type=int, default=28, help="space-filling interior blends (default 28)")
    pg.add_argument("--design-seed", type=int, default=0, help="seed of the Sobol design (default 0)")
    pg.add_argument("--seeds", type=_seeds, default=[1, 2], help="DEM seeds per blend (default 1,2)")
    pg.add_argument("--adaptive", type=int, default=0, metavar="K",
                    help="instead of the design, add K runs where a surrogate of the shipped runs plus "
                         "--dataset's is least certain or the optimum most likely")
    pg.add_argument("--workers", type=int, default=None, help="parallel runs (default: all cores)")
    pg.add_argument("--scheduler", default=None,
                    help="executor: local processes (default), local-dask (a Dask LocalCluster) or "
                         "tcp://HOST:PORT (a Dask scheduler); also $MELTCAST_SCHEDULER")
    pg.add_argument("--threads", type=int, default=1, help="Numba threads per run (default 1)")
    pg.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                    help="keep each run's state in DIR (shared by the workers), so that a killed campaign of "
                         "long runs resumes each where it was; delete DIR to run afresh")
    pg.add_argument("--resume-any-code", action="store_true",
                    help="resume checkpoints in --checkpoint-dir that other DEM sources wrote (the rows' "
                         "version then lists every code that ran them)")
    pg.add_argument("--json", action="store_true")
    pg.add_argument("--quiet", action="store_true")
    pc = sub.add_parser("calibrate", help="calibrate the DEM's micro-parameters to measured tapped densities "
                                          "(Bayesian, through the scale bridge)")
    pc.add_argument("--measured", required=True, metavar="CSV|shipped",
                    help="measured Phi_m, header S-3,S-2,S-1,phi_m (the --materials file's class names); 'shipped': "
                         "the study's three tapped densities (surrogate/hmx_measured.csv)")
    pc.add_argument("--below", default=None, metavar="CSV|shipped",
                    help="censored measurements: blends known only to have measured below a bound, header "
                         "S-3,S-2,S-1,below (e.g. 'G-5 gave the highest Phi_m': the other blends below G-5's value; "
                         "a bound equal to a measured value leaves with that blend in the leave-one-out); 'shipped': "
                         "that finding of the study (surrogate/hmx_below.csv)")
    _add_materials_arg(pc)
    pc.add_argument("--fidelity", default="campaign", help="DEM design: campaign (default) or smoke (a pipeline test)")
    pc.add_argument("--runs", default="studies/calibration_runs.jsonl", metavar="FILE.jsonl|shipped",
                    help="run log of the DEM design (created if absent; resumed: runs already in it are not rerun; "
                         "default studies/calibration_runs.jsonl); 'shipped': the runs installed with meltcast "
                         "(read-only; the campaign and soft designs are complete there, so nothing is rerun)")
    pc.add_argument("--compaction-index", type=float, default=4.75, metavar="K",
                    help="CPM compaction index of the tapping protocol (default 4.75: de Larrard's vibration)")
    pc.add_argument("--interaction", default="shipped", metavar="shipped|cpm|FILE.json",
                    help="the CPM's binary interaction functions: 'shipped' (default: fitted to binary DEM pours at "
                         "true size ratios, surrogate/hmx_interaction.json), 'cpm' (de Larrard's), or a file "
                         "written by benchmarks/bridge.py binaries --ship")
    pc.add_argument("--ln-prior", type=float, default=None, metavar="P",
                    help="average the bridge over both readings of the classes' lognormal spreads (log10 and ln) "
                         "by their evidence, P the prior probability of ln; 0: the materials' own reading alone "
                         "(default for a materials file; the study's HMX classes, whose base the paper leaves "
                         "open, average at P = 0.25, meltcast.models.bridge.HMX_LN_PRIOR, as shipped)")
    pc.add_argument("--discrepancy", default="average", metavar="average|auto|S",
                    help="the model discrepancy's amplitude: 'average' (default: integrated out over 0.005-0.08 by "
                         "evidence, meltcast.models.bridge.AmplitudeAverage), 'auto' (the smallest whose "
                         "leave-one-out errors are honest, the rule shipped before 2026-12-24) or a number")
    pc.add_argument("-o", "--output", default=None, metavar="FILE.json", help="save the calibrated bridge")
    pc.add_argument("--workers", type=int, default=None, help="parallel DEM runs (default: all cores)")
    pc.add_argument("--scheduler", default=None, help="executor: local (default), local-dask or tcp://HOST:PORT")
    pc.add_argument("--json", action="store_true", help="keys params, std, correlation, loo_rmse, loo, ...")
    pc.add_argument("--quiet", action="store_true")
    return {"fit": _run_fit, "surrogate": _run_surrogate, "campaign": _run_campaign, "calibrate": _run_calibrate}
