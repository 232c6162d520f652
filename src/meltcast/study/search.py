"""Inverse design of a blend: an Optuna study over the ternary simplex.

``optimize`` is a thin adapter between Optuna and our own arrays: each trial samples two numbers
``u1, u2`` in [0, 1], :class:`~meltcast.simplex.SimplexMap` turns them into a blend (uniformly
over the feasible region), a Phi_m model predicts its maximum packing density, and
:mod:`meltcast.rheology` its relative viscosity at the target solids content and shear rate.

Objectives
----------
- ``viscosity`` (default): minimise ``mu_r`` at ``solids`` and ``shear``. Blends whose Phi_m is at
  or below the solids content cannot flow; their trials record ``mu_r = inf``.
- ``packing``: maximise Phi_m.

Uncertainty. With a model that reports a predictive standard deviation (the DEM surrogate,
``gp``, the default), both objectives use the lower confidence bound
``Phi_m - kappa * std`` (``kappa = 1`` by default; 0 gives the plain mean): a blend is only as
good as what the surrogate can vouch for, so the optimum is not drawn to where the surrogate
extrapolates. Trials record the mean ``phi_m``, ``phi_std`` and the bound ``phi_lcb``.

Verification. ``verify=K`` packs the K best distinct blends (at least 0.02 apart in every
fraction) by direct DEM at the campaign fidelity (:mod:`meltcast.campaign`) through an executor
(:mod:`meltcast.campaign.executor`), appends the runs to the dataset, and records each as a trial
(``source = "verify"``, ``verifies`` = the trial number, ``dem_phi_m``, ``dem_std``), beside the
study attribute ``verification``.

After the sampler's trials, the best point is polished by a bounded Nelder-Mead search on the
same model (in ``u`` space) and recorded as one more trial (user attribute ``source = "polish"``;
every trial also carries ``blend``, ``phi_m`` and ``mu_r``, null where the blend cannot flow),
so every reported blend is a trial of the study.

Studies are saved (default ``sqlite:///studies/<study>.db`` under the working directory) with
their settings, seed and code version as study user attributes; re-running with the same study
name resumes it and adds trials, and refuses if the settings differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from meltcast import progress
from meltcast._version import code_version
from meltcast.errors import InfeasibleSolidsError, MeltcastError, StudyError
from meltcast.materials import DNAN, HMX_CLASSES, Blend
from meltcast.models import PhiModel, get_model
from meltcast.rheology import DEFAULT_MODEL, MODELS, _check_convention, max_feasible_solids, relative_viscosity
from meltcast.simplex import SimplexMap
from meltcast.study.storage import default_storage, open_storage

__all__ = ["optimize", "OptimizeResult", "OBJECTIVES", "default_study_name"]

OBJECTIVES = ("viscosity", "packing")
DEFAULT_TRIALS = 150


@dataclass
class BlendPrediction:
    """Predicted Phi_m and mu_r of one blend (``mu_r`` is ``inf`` where it cannot flow)."""

    blend: Blend
    phi_m: float
    mu_r: float
    std: float = 0.0

    def to_dict(self) -> dict:
        return {"name": self.blend.name, "blend": self.blend.as_dict(), "phi_m": self.phi_m,
                "std": self.std, "mu_r": None if not math.isfinite(self.mu_r) else self.mu_r}


@dataclass
class OptimizeResult:
    """What :func:`optimize` found, with everything needed to reproduce it."""

    best: BlendPrediction
    solids: float
    shear: float
    objective: str
    model: str
    study: str
    storage: str
    n_trials: int
    seed: int
    convention: str
    viscosity_model: str
    bounds: dict
    max_phi_m: float
    references: list[BlendPrediction] = field(default_factory=list)
    model_settings: dict = field(default_factory=dict)
    version: str = ""
    kappa: float = 0.0
    verification: list = field(default_factory=list)
    #: the Optuna study itself (not serialised)
    optuna_study: object = field(default=None, repr=False, compare=False)

    @property
    def blend(self) -> Blend:
        return self.best.blend

    @property
    def phi_m(self) -> float:
        return self.best.phi_m

    @property
    def mu_r(self) -> float:
        return self.best.mu_r

    def to_dict(self) -> dict:
        """JSON-ready dict (keys: blend, phi_m, mu_r, solids, shear, objective, model, study,
        storage, n_trials, seed, ... and the reference blends)."""
        return {
            "blend": self.blend.as_dict(), "phi_m": self.phi_m, "std": self.best.std,
            "kappa": self.kappa, "mu_r": None if not math.isfinite(self.mu_r) else self.mu_r,
            "solids": self.solids, "shear": self.shear, "objective": self.objective,
            "model": self.model, "study": self.study, "storage": self.storage,
            "n_trials": self.n_trials, "seed": self.seed, "convention": self.convention,
            "viscosity_model": self.viscosity_model, "bounds": self.bounds,
            "max_phi_m": self.max_phi_m, "model_settings": self.model_settings,
            "references": [r.to_dict() for r in self.references], "version": self.version,
            "verification": self.verification,
        }


def _check_unit_interval(name: str, v: float, *, closed: bool = False) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise MeltcastError(f"{name} {v!r} is not a number") from None
    ok = (0.0 <= v <= 1.0) if closed else (0.0 < v < 1.0)
    if not (math.isfinite(v) and ok):
        raise MeltcastError(f"{name} {v:g} must be a mass fraction in {'[0, 1]' if closed else '(0, 1)'}")
    return v


def default_study_name(objective: str, solids: float, shear: float, model: str, bounds: Mapping) -> str:
    """E.g. ``viscosity-s0.7-g10-cpm``; bounds append ``-S-1max0.3``-style tags."""
    base = f"viscosity-s{solids:g}-g{shear:g}-{model}" if objective == "viscosity" else f"packing-{model}"
    for name in sorted(bounds):
        lo, hi = bounds[name]
        if lo > 0:
            base += f"-{name}min{lo:g}"
        if hi < 1:
            base += f"-{name}max{hi:g}"
    return base


_SETTING_KEYS = ("objective", "solids", "shear", "model", "convention", "viscosity_model", "bounds", "kappa")
DEFAULT_KAPPA = 1.0


def optimize(
    solids: float = 0.7,
    shear: float = 10.0,
    *,
    objective: str = "viscosity",
    model: str | PhiModel = "gp",
    trials: int | None = None,
    seed: int = 0,
    study: str | None = None,
    storage: str | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    convention: str = "mass",
    viscosity_model: str = DEFAULT_MODEL,
    quiet: bool = True,
    polish: bool = True,
    kappa: float = DEFAULT_KAPPA,
    calibration: str | Path | None = None,
    calibration_form: str = "auto",
    verify: int = 0,
    dataset: str | Path | None = None,
    executor=None,
    verify_fidelity="campaign",
) -> OptimizeResult:
    """Find the blend of S-3, S-2 and S-1 with the lowest viscosity (or highest Phi_m).

    Parameters
    ----------
    solids : float
        Solids content, **mass fraction** of the suspension, in (0, 1).
    shear : float
        Shear rate, 1/s (> 0).
    objective : {"viscosity", "packing"}
    model : str or PhiModel
        Phi_m model (``"gp"``, the shipped DEM surrogate, default; ``"cpm"``, ``"farr-groot"``)
        or a model object.
    trials : int, optional
        Sampler trials to add (default 150: a few seconds).
    seed : int
        Seed of the sampler. On resume the sampler is seeded with ``seed + n_existing_trials`` so
        added trials do not repeat earlier ones; both are recorded.
    study, storage : str, optional
        Study name and Optuna storage URL (defaults: derived from the settings, and
        ``sqlite:///studies/<study>.db`` under the working directory).
    bounds : mapping, optional
        ``{"S-1": (0.0, 0.3), ...}``: allowed range of each class's mass fraction.
    convention : {"mass", "volume"}
        Solids convention of the viscosity model (see :mod:`meltcast.rheology`).
    viscosity_model : str
        A model of :data:`meltcast.rheology.MODELS` (default: the study's fitted model).
    quiet : bool
        No progress bar (one is drawn on stderr only if it is a terminal).
    polish : bool
        Polish the sampler's best point with Nelder-Mead and record it as a trial.
    kappa : float
        Lower-confidence-bound weight (>= 0) on the model's predictive std (module docstring).
    calibration : path, optional
        CSV of measured Phi_m (``S-3,S-2,S-1,phi_m``): the model is calibrated to it
        (:mod:`meltcast.models.calibration`).
    calibration_form : str
        The correction's form: ``auto`` (lowest leave-one-out error), ``bias``, ``affine``,
        ``fines`` or ``gp``.
    verify : int
        Verify the best ``verify`` distinct blends by direct DEM (module docstring).
    dataset : path, optional
        Campaign dataset the verification runs are appended to (default
        ``surrogate/hmx_campaign.csv`` under the working directory).
    executor : optional
        Executor for the verification runs (default: local processes).
    verify_fidelity : str or Fidelity
        DEM level of the verification runs (default ``campaign``, that of the shipped dataset).

    Raises
    ------
    MeltcastError
        Bad solids, shear, objective, bounds, or storage.
    InfeasibleSolidsError
        If ``solids`` is at or beyond the highest Phi_m the bounds allow (viscosity objective).
    """
    import optuna

    solids = _check_unit_interval("solids content", solids)
    try:
        shear = float(shear)
    except (TypeError, ValueError):
        raise MeltcastError(f"shear rate {shear!r} is not a number") from None
    if not (math.isfinite(shear) and shear > 0):
        raise MeltcastError(f"shear rate {shear:g} 1/s must be > 0")
    if objective not in OBJECTIVES:
        raise MeltcastError(f"unknown objective {objective!r}; expected 'viscosity' or 'packing'")
    _check_convention(convention)
    if viscosity_model.lower() not in MODELS:
        raise MeltcastError(f"unknown viscosity model {viscosity_model!r}; expected one of {', '.join(MODELS)}")
    if MODELS[viscosity_model.lower()].params and not MODELS[viscosity_model.lower()].defaults:
        raise MeltcastError(f"viscosity model {viscosity_model!r} has no default constants; fit it first")
    if trials is None:
        trials = DEFAULT_TRIALS
    if int(trials) != trials or trials < 0:
        raise MeltcastError(f"trials {trials!r} must be a whole number >= 0")
    trials = int(trials)
    try:
        kappa = float(kappa)
    except (TypeError, ValueError):
        raise MeltcastError(f"kappa {kappa!r} is not a number") from None
    if not (math.isfinite(kappa) and kappa >= 0):
        raise MeltcastError(f"kappa {kappa:g} must be >= 0")
    if int(verify) != verify or verify < 0:
        raise MeltcastError(f"verify {verify!r} must be a whole number >= 0")
    phi_model = get_model(model) if isinstance(model, str) else model
    if calibration is not None:
        from meltcast.models.calibration import CalibratedModel

        phi_model = CalibratedModel.from_csv(phi_model, calibration, calibration_form)
    names = [c.name for c in phi_model.classes]
    bounds = {k: (float(v[0]), float(v[1])) for k, v in (bounds or {}).items()}
    for k in bounds:
        if k not in names:
            raise MeltcastError(f"bounds name unknown class {k!r}; expected one of {names}")
    lo = [bounds.get(n, (0.0, 1.0))[0] for n in names]
    hi = [bounds.get(n, (0.0, 1.0))[1] for n in names]
    smap = SimplexMap(lo, hi, names)
    rho_p = phi_model.classes[0].density

    def phi_of(X):
        """(mean, std, objective Phi_m) at blends X."""
        mean, sd = phi_model.predict(X, return_std=True)
        return mean, sd, mean - kappa * sd

    def mu_of(phi_m):
        return relative_viscosity(np.full_like(phi_m, solids), phi_m, np.full_like(phi_m, shear),
                                  model=viscosity_model, convention=convention, rho_p=rho_p,
                                  rho_m=DNAN.density)

    # Feasibility scan: the highest Phi_m the bounds allow (also a sanity net for the search).
    grid = smap.grid(61)
    grid_phi = phi_of(grid)[2]
    i_best = int(np.argmax(grid_phi))
    max_phi = float(grid_phi[i_best])
    w_max = float(max_feasible_solids(max_phi, convention, rho_p, DNAN.density))
    if objective == "viscosity" and solids >= w_max:
        raise InfeasibleSolidsError(
            f"solids content {solids:g} is at or beyond the highest Phi_m achievable here "
            f"({max_phi:.4f}, {phi_model.name} model{', lower bound' if kappa else ''}, {convention} convention): the largest "
            f"feasible solids content is below {w_max:.4f}",
            solids=solids, phi_m=max_phi, max_solids=w_max,
        )

    model_name = phi_model.name
    study_name = study or default_study_name(objective, solids, shear, model_name, bounds)
    if storage is None:
        storage = default_storage(study_name)
        Path(storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    store = open_storage(storage)
    settings = {"objective": objective, "solids": solids, "shear": shear, "model": model_name,
                "convention": convention, "viscosity_model": viscosity_model.lower(),
                "bounds": {n: [a, b] for n, a, b in zip(names, lo, hi)}, "kappa": kappa}
    # Optuna logs a traceback for the trial a Ctrl-C interrupts; meltcast reports that itself.
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    direction = "minimize" if objective == "viscosity" else "maximize"
    try:
        existing = optuna.load_study(study_name=study_name, storage=store)
    except KeyError:
        existing = None
    except Exception as exc:
        raise StudyError(f"cannot read study {study_name!r} in {storage!r}: {str(exc).splitlines()[0]}") from None
    if existing is not None:
        attrs = existing.user_attrs
        for k in _SETTING_KEYS:
            if k in attrs and attrs[k] != settings[k]:
                raise StudyError(
                    f"study {study_name!r} was created with {k} = {attrs[k]!r}, not {settings[k]!r}; "
                    f"use another --study name"
                )
        if existing.direction.name.lower() != direction:
            raise StudyError(f"study {study_name!r} is a {existing.direction.name.lower()} study; expected {direction}")
    n_before = len(existing.trials) if existing is not None else 0
    sampler = optuna.samplers.TPESampler(seed=seed + n_before, multivariate=True, n_startup_trials=20)
    st = optuna.create_study(study_name=study_name, storage=store, direction=direction,
                             sampler=sampler, load_if_exists=True)
    if existing is None:
        for k, v in settings.items():
            st.set_user_attr(k, v)
        st.set_user_attr("seed", seed)
        st.set_user_attr("model_settings", phi_model.describe())
        st.set_user_attr("version", code_version())
    runs = list(st.user_attrs.get("runs", []))
    runs.append({"seed": seed, "sampler_seed": seed + n_before, "trials": trials, "version": code_version()})
    st.set_user_attr("runs", runs)

    def evaluate(u1: float, u2: float):
        x = smap(u1, u2)
        mean, sd, phi_obj = (float(v[0]) for v in phi_of(x[None, :]))
        mu = float(mu_of(np.array([phi_obj]))[0])
        return x, (mean, sd, phi_obj), mu

    def record(trial, x, phis, mu):
        # Few attributes per trial: each set_user_attr is one storage round trip.
        trial.set_user_attr("blend", {n: float(v) for n, v in zip(names, x)})
        trial.set_user_attr("phi_m", phis[0])
        if phis[1] > 0:
            trial.set_user_attr("phi_std", phis[1])
            trial.set_user_attr("phi_lcb", phis[2])
        trial.set_user_attr("mu_r", mu if math.isfinite(mu) else None)

    def objective_fn(trial):
        u1 = trial.suggest_float("u1", 0.0, 1.0)
        u2 = trial.suggest_float("u2", 0.0, 1.0)
        x, phis, mu = evaluate(u1, u2)
        record(trial, x, phis, mu)
        return mu if objective == "viscosity" else phis[2]

    with progress.bar(trials + (1 if polish else 0), f"optimize {study_name}", quiet=quiet,
                      unit="trials") as pb, _GracefulInterrupt() as stop:

        def after_trial(s, t):
            pb.advance()
            if stop.requested:
                s.stop()

        st.optimize(objective_fn, n_trials=trials, callbacks=[after_trial], gc_after_trial=False, catch=())
        if stop.requested:
            raise KeyboardInterrupt(f"interrupted after {len(st.trials)} trials")
        if polish:
            _polish(st, evaluate, objective, objective_fn)
            pb.advance()

    best = st.best_trial
    x = np.array([best.user_attrs["blend"][n] for n in names])
    best_pred = BlendPrediction(Blend(x / x.sum(), phi_model.classes), best.user_attrs["phi_m"],
                                best.user_attrs["mu_r"] if best.user_attrs["mu_r"] is not None else math.inf,
                                best.user_attrs.get("phi_std", 0.0))
    refs = Blend.references() if phi_model.classes == HMX_CLASSES else []
    ref_preds = []
    if refs:
        rmean, rsd, robj = phi_of(np.array([b.mass_fractions for b in refs]))
        rmu = mu_of(robj)
        ref_preds = [BlendPrediction(b, float(p), float(m), float(q)) for b, p, m, q in zip(refs, rmean, rmu, rsd)]
    verification = []
    if verify:
        verification = _verify(st, int(verify), objective, names, phi_model, dataset, executor, quiet, seed,
                               verify_fidelity)
    result = OptimizeResult(
        best=best_pred, solids=solids, shear=shear, objective=objective, model=model_name,
        study=study_name, storage=storage, n_trials=len(st.trials), seed=seed,
        convention=convention, viscosity_model=viscosity_model.lower(),
        bounds=settings["bounds"], max_phi_m=max_phi, references=ref_preds,
        model_settings=phi_model.describe(), version=code_version(), kappa=kappa,
        verification=verification, optuna_study=st,
    )
    return result


def _distinct_best(st, k: int, objective: str, names, min_sep: float = 0.02) -> list:
    """The k best completed trials whose blends differ by at least ``min_sep`` in some fraction."""
    import optuna

    done = [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE and t.value is not None
            and math.isfinite(t.value) and t.user_attrs.get("source") != "verify"]
    done.sort(key=lambda t: t.value, reverse=objective != "viscosity")
    out = []
    for t in done:
        x = np.array([t.user_attrs["blend"][n] for n in names])
        if all(np.max(np.abs(x - y)) >= min_sep for _, y in out):
            out.append((t, x))
        if len(out) == k:
            break
    return out


def _verify(st, k, objective, names, phi_model, dataset, executor, quiet, seed, fidelity) -> list[dict]:
    """Direct DEM at the k best distinct blends: predicted against simulated Phi_m."""
    import optuna

    from meltcast.campaign import FIDELITIES, Fidelity, open_dataset, run_blend
    from meltcast.campaign.executor import get_executor

    if isinstance(fidelity, Fidelity):
        fid = fidelity
    elif fidelity in FIDELITIES:
        fid = FIDELITIES[fidelity]
    else:
        raise MeltcastError(f"unknown fidelity {fidelity!r}; expected one of {', '.join(FIDELITIES)}")
    ds = open_dataset(dataset if dataset is not None else Path("surrogate") / "hmx_campaign.csv")
    ds.rows()  # refuse a foreign dataset before running anything
    own = executor is None
    ex = executor or get_executor(None, min(k, 2))
    picks = _distinct_best(st, k, objective, names)
    dem_seed = 1000 + seed
    tasks = [(i, run_blend, (x.tolist(), fid, dem_seed, 1)) for i, (_, x) in enumerate(picks)]
    base = getattr(phi_model, "base", None)  # a calibrated model: the DEM compares with its base
    out = []
    with progress.bar(len(tasks), "verify by DEM", quiet=quiet, unit="runs") as pb:
        for i, row, err in ex.run(tasks):
            t, x = picks[i]
            pred_model = base if base is not None else phi_model
            pm, ps = (float(v[0]) for v in pred_model.predict(x[None, :], return_std=True))
            rec = {"trial": t.number, "blend": {n: float(v) for n, v in zip(names, x)},
                   "predicted_phi_m": pm, "predicted_std": ps, "model": pred_model.name}
            if err is None:
                ds.append(row)
                noise = float(getattr(pred_model, "replicate_var_", 0.0)) ** 0.5
                rec.update(dem_phi_m=float(row["phi_m"]), dem_std=noise, dem_phi_core=float(row["phi_core"]),
                           dem_wall_s=float(row["wall_s"]), dem_seed=dem_seed, dem_fidelity=fid.name,
                           z=(float(row["phi_m"]) - pm) / math.hypot(ps, noise) if math.hypot(ps, noise) > 0 else None)
                if base is not None:
                    rec["calibrated_predicted_phi_m"] = float(phi_model.predict(x[None, :])[0])
            else:
                rec["error"] = err
            out.append(rec)
            attrs = {"source": "verify", "verifies": t.number, **{k2: v for k2, v in rec.items() if k2 != "trial"}}
            st.add_trial(optuna.trial.create_trial(params=t.params, distributions=t.distributions,
                                                   value=t.value, user_attrs=attrs))
            pb.advance()
    if own:
        ex.close()
    out.sort(key=lambda r: r["trial"])
    st.set_user_attr("verification", out)
    return out


class _GracefulInterrupt:
    """First Ctrl-C: let the running trial finish and be saved, then stop. Second: abort.

    Optuna's own handling of a KeyboardInterrupt that lands inside its bookkeeping can leave the
    trial half-written, so the signal only sets a flag that a trial callback acts on.
    """

    def __enter__(self):
        import signal
        import threading

        self.requested = False
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.requested:
                    raise KeyboardInterrupt
                self.requested = True

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        import signal

        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _polish(st, evaluate, objective, objective_fn) -> None:
    """Nelder-Mead on the model from the best trial; record the result as a trial."""
    from scipy.optimize import minimize

    sign = 1.0 if objective == "viscosity" else -1.0

    def f(u):
        u = np.clip(u, 0.0, 1.0)
        _, phis, mu = evaluate(u[0], u[1])
        v = mu if objective == "viscosity" else phis[2]
        return sign * v if math.isfinite(v) else 1e300

    try:
        start = st.best_trial
        u0 = np.array([start.params["u1"], start.params["u2"]])
    except ValueError:  # no completed trial yet
        u0 = np.array([0.5, 0.5])
    res = minimize(f, u0, method="Nelder-Mead", bounds=[(0, 1), (0, 1)],
                   options={"xatol": 1e-7, "fatol": 1e-10, "maxiter": 400})
    u = np.clip(res.x, 0.0, 1.0)
    st.enqueue_trial({"u1": float(u[0]), "u2": float(u[1])}, user_attrs={"source": "polish"})
    st.optimize(objective_fn, n_trials=1, catch=())
