"""Relative viscosity of concentrated suspensions: the models of the study, and fitting them.

All models give the relative viscosity ``mu_r = eta / eta_s`` (suspension over matrix melt,
dimensionless) from a solids content ``phi``, the blend's maximum packing density ``phi_m`` and,
for the shear-dependent models, the shear rate ``gamma`` in 1/s. ``Phi = phi / phi_m`` is the
reduced solids content. Every function is vectorised over numpy arrays (broadcasting) and returns
``inf`` wherever ``Phi >= 1``: at or beyond Phi_m there is no flowable suspension.

Solids conventions
------------------
``mass`` (default): ``phi`` is the **mass fraction** of solids in the suspension, divided by
Phi_m (a volume fraction) exactly as the study did; its fitted constants ([mu] = 2.5, n = 0.67,
N = 4) only hold in this convention. ``volume``: ``phi`` is the **volume fraction** of solids
computed from the mass fraction and the two densities (:func:`meltcast.materials.mass_to_volume_fraction`),
the physically consistent reading of every model below. The public function
:func:`relative_viscosity` always takes the *mass* fraction and converts it when asked for the
volume convention.

Sources
-------
- Einstein, Ann. Phys. 19 (1906) 289 and 34 (1911) 591: ``mu_r = 1 + [mu] phi``, [mu] = 2.5
  for hard spheres (dilute, phi < ~0.05). The study prints a minus sign; the physical law has plus.
- Maron & Pierce, J. Colloid Sci. 11 (1956) 80: ``mu_r = (1 - Phi)^-2``.
- Eilers, Kolloid-Z. 97 (1941) 313: ``mu_r = (1 + 1.25 phi / (1 - Phi))^2``.
- Krieger & Dougherty, Trans. Soc. Rheol. 3 (1959) 137: ``mu_r = (1 - Phi)^(-[mu] phi_m)``.
- Chong, Christiansen & Baer, J. Appl. Polym. Sci. 15 (1971) 2007:
  ``mu_r = (1 + 0.75 Phi / (1 - Phi))^2``.
- Nzihou (as cited by the study): ``mu_r = (1 + (D / gamma^n) Phi / (1 - Phi))^B``, all three
  constants free.
- The study's modified model: ``mu_r = (1 + ([mu] / gamma^n) Phi / (1 - Phi))^N``; its fitted form
  [mu] = 2.5, n = 0.67, N = 4 (R = 0.9959 at 10 1/s) is the default. ``n`` follows from the
  Casson picture (0.5 at high shear).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from meltcast.errors import DataError, InfeasibleSolidsError, MeltcastError
from meltcast.materials import DNAN, HMX_DENSITY, mass_to_volume_fraction, volume_to_mass_fraction
from meltcast.validation import CONVENTIONS, Interval, Options, check, check_all, parse

__all__ = [
    "MODELS",
    "ViscosityModel",
    "relative_viscosity",
    "evaluate",
    "model_phi",
    "max_feasible_solids",
    "ModifiedModelFit",
    "compare_models",
    "load_viscosity_csv",
    "CONVENTIONS",
    "DEFAULT_MODEL",
]

DEFAULT_MODEL = "paper"

#: What the inputs of :func:`relative_viscosity` may be.
_SOLIDS = Interval(0.0, 1.0, closed="left")
_PHI_M = Interval(0.0, 1.0, closed="right")
_SHEAR = Interval(0.0, None, closed="neither")
_MU_MAX = Interval(1.0, None, closed="neither")


def _reduced(phi, phi_m):
    """Phi = phi / phi_m and a mask of the flowable region (Phi < 1)."""
    Phi = np.asarray(phi, dtype=float) / np.asarray(phi_m, dtype=float)
    return Phi, Phi < 1.0


def _crowding(Phi, ok):
    """Phi / (1 - Phi) where flowable, nan elsewhere (replaced by inf at the end)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, Phi / np.where(ok, 1.0 - Phi, 1.0), np.nan)


def _finish(mu, ok):
    out = np.where(ok, mu, np.inf)
    return out if out.ndim else float(out)


def einstein(phi, phi_m, gamma=None, *, intrinsic=2.5):
    """Einstein (1906, 1911): ``mu_r = 1 + [mu] phi`` (dilute limit; ``phi_m`` only bounds it)."""
    Phi, ok = _reduced(phi, phi_m)
    return _finish(1.0 + intrinsic * np.asarray(phi, dtype=float) + 0.0 * Phi, ok)


def maron_pierce(phi, phi_m, gamma=None):
    """Maron & Pierce (1956): ``mu_r = (1 - Phi)^-2``."""
    Phi, ok = _reduced(phi, phi_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _finish((1.0 - Phi) ** -2.0, ok)


def eilers(phi, phi_m, gamma=None):
    """Eilers (1941): ``mu_r = (1 + 1.25 phi / (1 - Phi))^2``."""
    Phi, ok = _reduced(phi, phi_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _finish((1.0 + 1.25 * np.asarray(phi, dtype=float) / (1.0 - Phi)) ** 2, ok)


def krieger_dougherty(phi, phi_m, gamma=None, *, intrinsic=2.5):
    """Krieger & Dougherty (1959): ``mu_r = (1 - Phi)^(-[mu] phi_m)``."""
    Phi, ok = _reduced(phi, phi_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _finish((1.0 - Phi) ** (-intrinsic * np.asarray(phi_m, dtype=float)), ok)


def chong(phi, phi_m, gamma=None):
    """Chong, Christiansen & Baer (1971): ``mu_r = (1 + 0.75 Phi / (1 - Phi))^2``."""
    Phi, ok = _reduced(phi, phi_m)
    return _finish((1.0 + 0.75 * _crowding(Phi, ok)) ** 2, ok)


def modified(phi, phi_m, gamma, *, mu=2.5, n=0.67, N=4.0):
    """The study's general modified model: ``mu_r = (1 + (mu / gamma^n) Phi / (1 - Phi))^N``.

    With the defaults it is the study's fitted model ([mu] = 2.5, n = 0.67, N = 4; fitted in the
    *mass* convention at 10 1/s, R = 0.9959). Valid for shear rates 0.1-100 1/s (the measured
    range) and Phi < 1.
    """
    Phi, ok = _reduced(phi, phi_m)
    g = np.asarray(gamma, dtype=float)
    return _finish((1.0 + (mu / g**n) * _crowding(Phi, ok)) ** N, ok)


def nzihou(phi, phi_m, gamma, *, D, n, B):
    """Nzihou's model as cited by the study: ``mu_r = (1 + (D / gamma^n) Phi / (1 - Phi))^B``.

    The same functional form as :func:`modified` with all three constants free; it has no
    universal constants, so ``D``, ``n`` and ``B`` must be given (or fitted).
    """
    return modified(phi, phi_m, gamma, mu=D, n=n, N=B)


@dataclass(frozen=True)
class ViscosityModel:
    """A named relative-viscosity model: its function, parameters and defaults."""

    name: str
    func: Callable
    params: tuple[str, ...] = ()
    defaults: Mapping[str, float] = field(default_factory=dict)
    shear_dependent: bool = False
    equation: str = ""

    def __call__(self, phi, phi_m, gamma=None, **params):
        p = {**self.defaults, **params}
        missing = [k for k in self.params if k not in p]
        if missing:
            raise MeltcastError(f"model {self.name!r} needs parameter(s) {', '.join(missing)}")
        unknown = set(params) - set(self.params)
        if unknown:
            raise MeltcastError(f"model {self.name!r} has no parameter {sorted(unknown)[0]!r}; it takes {list(self.params)}")
        return self.func(phi, phi_m, gamma, **p)


MODELS: dict[str, ViscosityModel] = {
    "einstein": ViscosityModel("einstein", einstein, ("intrinsic",), {"intrinsic": 2.5}, False,
                               "1 + [mu] phi"),
    "maron-pierce": ViscosityModel("maron-pierce", maron_pierce, (), {}, False, "(1 - Phi)^-2"),
    "eilers": ViscosityModel("eilers", eilers, (), {}, False, "(1 + 1.25 phi / (1 - Phi))^2"),
    "krieger-dougherty": ViscosityModel("krieger-dougherty", krieger_dougherty, ("intrinsic",),
                                        {"intrinsic": 2.5}, False, "(1 - Phi)^(-[mu] phi_m)"),
    "chong": ViscosityModel("chong", chong, (), {}, False, "(1 + 0.75 Phi / (1 - Phi))^2"),
    "nzihou": ViscosityModel("nzihou", nzihou, ("D", "n", "B"), {}, True,
                             "(1 + (D / gamma^n) Phi / (1 - Phi))^B"),
    "modified": ViscosityModel("modified", modified, ("mu", "n", "N"),
                               {"mu": 2.5, "n": 0.67, "N": 4.0}, True,
                               "(1 + ([mu] / gamma^n) Phi / (1 - Phi))^N"),
    "paper": ViscosityModel("paper", modified, (), {"mu": 2.5, "n": 0.67, "N": 4.0}, True,
                            "(1 + (2.5 / gamma^0.67) Phi / (1 - Phi))^4"),
}
# The command line offers meltcast.validation.VISCOSITY_MODELS (it must not import numpy to build its
# parser): a model added here is added there too (tests/test_validation.py compares the two).


def _get_model(name: str) -> ViscosityModel:
    key = name.strip().lower() if isinstance(name, str) else name
    return MODELS[check("viscosity model", key, Options(*MODELS))]


def _check_convention(convention: str) -> str:
    return check("solids convention", convention, Options(*CONVENTIONS))


def model_phi(solids, convention: str = "mass", rho_p: float = HMX_DENSITY, rho_m: float = DNAN.density):
    """The solids fraction a model is fed: the mass fraction itself, or the volume fraction."""
    if _check_convention(convention) == "mass":
        return solids
    return mass_to_volume_fraction(solids, rho_p, rho_m)


def max_feasible_solids(phi_m, convention: str = "mass", rho_p: float = HMX_DENSITY,
                        rho_m: float = DNAN.density):
    """Supremum of the solids **mass fraction** that stays below Phi_m in this convention."""
    if _check_convention(convention) == "mass":
        return phi_m
    return volume_to_mass_fraction(phi_m, rho_p, rho_m)


def evaluate(model: str, phi, phi_m, gamma=None, **params):
    """Vectorised model evaluation on the model's own ``phi`` (no convention conversion)."""
    return _get_model(model)(phi, phi_m, gamma, **params)


def relative_viscosity(solids, phi_m, shear_rate=10.0, *, model: str = DEFAULT_MODEL,
                       convention: str = "mass", rho_p: float = HMX_DENSITY,
                       rho_m: float = DNAN.density, **params):
    """Relative viscosity ``mu_r`` of an HMX/DNAN suspension.

    Parameters
    ----------
    solids : float or array
        Solids content as a **mass fraction** of the suspension, in [0, 1).
    phi_m : float or array
        Maximum packing density of the blend (solid volume fraction), in (0, 1].
    shear_rate : float or array
        Shear rate, 1/s (> 0); ignored by shear-independent models.
    model : str
        One of :data:`MODELS` (default ``"paper"``: [mu] = 2.5, n = 0.67, N = 4).
    convention : {"mass", "volume"}
        How ``solids`` enters ``Phi`` (see the module docstring).
    rho_p, rho_m : float
        Particle and melt densities, kg/m^3, for the volume convention.
    **params
        Model parameters overriding the defaults (e.g. ``mu=2.5, n=0.5, N=4``).

    Returns
    -------
    float or ndarray
        ``mu_r``. For array input, ``inf`` where ``Phi >= 1``.

    Raises
    ------
    InfeasibleSolidsError
        For scalar input at or beyond Phi_m, naming the largest feasible solids content.
    MeltcastError
        For solids outside [0, 1), phi_m outside (0, 1], or a non-positive shear rate.
    """
    scalar = all(np.ndim(v) == 0 for v in (solids, phi_m, shear_rate))
    w = np.asarray(solids, dtype=float)
    pm = np.asarray(phi_m, dtype=float)
    g = np.asarray(shear_rate, dtype=float)
    check_all("solids content", w, _SOLIDS)
    check_all("Phi_m", pm, _PHI_M)
    m = _get_model(model)
    if m.shear_dependent:
        check_all("shear rate", g, _SHEAR)
    phi = model_phi(w, convention, rho_p, rho_m)
    mu = m(phi, pm, g, **params)
    if scalar and not math.isfinite(mu):
        wmax = float(max_feasible_solids(pm, convention, rho_p, rho_m))
        raise InfeasibleSolidsError(
            f"solids content {float(w):g} (mass fraction) is at or beyond Phi_m = {float(pm):.4f} "
            f"({convention} convention): no flowable suspension; the largest feasible solids "
            f"content is below {wmax:.4f}",
            solids=float(w), phi_m=float(pm), max_solids=wmax,
        )
    return mu


# --------------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------------

_MOD_PARAMS = ("mu", "n", "N")
_BOUNDS = {"mu": (1e-6, 1e3), "n": (-3.0, 3.0), "N": (1e-3, 50.0)}


def _scores(y, yhat) -> tuple[float, float]:
    """(R, R^2) on linear mu_r: Pearson correlation and coefficient of determination."""
    y = np.asarray(y, float)
    yhat = np.asarray(yhat, float)
    if not np.all(np.isfinite(yhat)):
        return float("nan"), float("-inf")
    r = float(np.corrcoef(y, yhat)[0, 1]) if np.std(yhat) > 0 else float("nan")
    ss_res = float(np.sum((y - yhat) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return r, 1.0 - ss_res / ss_tot


class ModifiedModelFit:
    """Least-squares fit of the general modified model's free parameters ([mu], n, N).

    scikit-learn style estimator: ``__init__`` stores settings, :meth:`fit` validates and returns
    ``self``; fitted attributes end in ``_``.

    The fit minimises squared residuals of ``ln mu_r`` (relative viscosities span orders of
    magnitude; a linear-space fit would be ruled by the few most viscous samples). Standard errors
    come from the Jacobian at the optimum: ``cov = s^2 (J^T J)^-1`` with
    ``s^2 = SSR / (n_obs - n_free)``. ``r_`` and ``r2_`` are reported on linear ``mu_r``, the
    way the study reports its R (correlation of measured and predicted viscosities);
    ``r2_log_`` is R^2 of the fitted quantity.

    What the data cannot determine is said, not invented: a free ``n`` needs two or more shear
    rates, and the free parameters need at least as many distinct conditions (solids/Phi_m, shear
    rate) as there are of them, else :meth:`fit` raises :class:`~meltcast.errors.DataError`
    naming the parameter and what to fix. A standard error that the data leave undefined (no
    residual degree of freedom, a singular Jacobian) is ``nan``, as is ``r_`` when the prediction
    is constant (the command line writes these as ``null``).

    Parameters
    ----------
    fixed : mapping, optional
        Parameters held fixed, e.g. ``{"mu": 2.5, "N": 4}``.
    initial : mapping, optional
        Starting values (defaults: the study's 2.5, 0.67, 4).
    """

    def __init__(self, fixed: Mapping[str, float] | None = None, initial: Mapping[str, float] | None = None):
        self.fixed = dict(fixed or {})
        self.initial = dict(initial or {})

    def fit(self, phi, phi_m, shear_rate, mu_r) -> "ModifiedModelFit":
        from scipy.optimize import least_squares

        unknown = set(self.fixed) - set(_MOD_PARAMS)
        if unknown:
            raise MeltcastError(f"cannot fix {sorted(unknown)[0]!r}: the modified model's parameters are mu, n, N")
        phi, phi_m, g, y = _validate_data(phi, phi_m, shear_rate, mu_r)
        free = [p for p in _MOD_PARAMS if p not in self.fixed]
        _check_identifiable(free, phi / phi_m, g)
        start = {"mu": 2.5, "n": 0.67, "N": 4.0, **self.initial}
        ly = np.log(y)
        crowd = (phi / phi_m) / (1.0 - phi / phi_m)

        def unpack(theta):
            p = dict(self.fixed)
            p.update(zip(free, theta))
            return p

        def resid(theta):
            p = unpack(theta)
            inner = 1.0 + (p["mu"] / g ** p["n"]) * crowd
            return p["N"] * np.log(inner) - ly

        if free:
            lo = [_BOUNDS[p][0] for p in free]
            hi = [_BOUNDS[p][1] for p in free]
            x0 = np.clip([start[p] for p in free], lo, hi)
            sol = least_squares(resid, x0, bounds=(lo, hi), x_scale="jac", method="trf")
            theta = sol.x
            J = sol.jac
            dof = y.size - len(free)
            se = np.full(len(free), np.nan)  # undefined unless the data leave a residual to scale by
            if dof > 0:
                s2 = float(np.sum(sol.fun**2)) / dof
                try:
                    cov = np.linalg.inv(J.T @ J) * s2
                    se = np.sqrt(np.clip(np.diag(cov), 0, None))
                except np.linalg.LinAlgError:
                    pass
                se = np.where(np.isfinite(se), se, np.nan)
        else:
            theta, se = np.array([]), np.array([])
        self.params_ = unpack(theta)
        self.params_ = {k: float(self.params_[k]) for k in _MOD_PARAMS}
        self.stderr_ = {k: (0.0 if k in self.fixed else float(se[free.index(k)])) for k in _MOD_PARAMS}
        self.free_ = tuple(free)
        yhat = self.predict(phi, phi_m, g)
        self.r_, self.r2_ = _scores(y, yhat)
        lres = np.log(yhat) - ly
        self.rmse_log_ = float(np.sqrt(np.mean(lres**2)))
        self.r2_log_ = float(1.0 - np.sum(lres**2) / np.sum((ly - ly.mean()) ** 2))
        self.n_obs_ = int(y.size)
        return self

    def predict(self, phi, phi_m, shear_rate):
        return modified(phi, phi_m, shear_rate, **self.params_)


def _check_identifiable(free, Phi, g) -> None:
    """Refuse a fit whose free parameters the data cannot determine (one line, what to do)."""
    shears = np.unique(g)
    if "n" in free and shears.size < 2:
        raise DataError(f"cannot fit n: every measurement is at shear rate {shears[0]:g} 1/s; "
                        "add another shear rate or fix n (e.g. --fix n=0.67)")
    conditions = np.unique(np.column_stack([np.round(Phi, 12), g]), axis=0).shape[0]
    if conditions < len(free):
        raise DataError(f"cannot fit {', '.join(free)}: the data hold {conditions} distinct condition(s) "
                        f"(solids/Phi_m, shear rate) for {len(free)} free parameters; fix "
                        f"{len(free) - conditions} (e.g. --fix N=4) or add measurements")


def _validate_data(phi, phi_m, shear_rate, mu_r):
    arrs = [np.asarray(a, dtype=float).ravel() for a in (phi, phi_m, shear_rate, mu_r)]
    n = arrs[0].size
    if any(a.size != n for a in arrs):
        raise DataError("solids, phi_m, shear_rate and mu_r must have the same length")
    if n < 2:
        raise DataError(f"need at least 2 measurements to fit, got {n}")
    phi, phi_m, g, y = arrs
    names = ("solids", "phi_m", "shear_rate", "mu_r")
    for name, a in zip(names, arrs):
        if not np.all(np.isfinite(a)):
            raise DataError(f"column {name} has a non-finite value {a[~np.isfinite(a)][0]:g}")
    if np.any(phi < 0) or np.any(phi >= 1):
        raise DataError(f"solids value {phi[(phi < 0) | (phi >= 1)][0]:g} outside [0, 1)")
    if np.any(phi_m <= 0) or np.any(phi_m > 1):
        raise DataError(f"phi_m value {phi_m[(phi_m <= 0) | (phi_m > 1)][0]:g} outside (0, 1]")
    bad = phi >= phi_m
    if np.any(bad):
        i = int(np.argmax(bad))
        raise DataError(f"row {i + 1}: solids {phi[i]:g} is at or beyond phi_m {phi_m[i]:g}; no model is finite there")
    if np.any(g <= 0):
        raise DataError(f"shear_rate value {g[g <= 0][0]:g} must be > 0")
    if np.any(y <= 0):
        raise DataError(f"mu_r value {y[y <= 0][0]:g} must be > 0")
    return phi, phi_m, g, y


def compare_models(phi, phi_m, shear_rate, mu_r, fit: ModifiedModelFit | None = None) -> list[dict]:
    """Score every model on the same data.

    Fixed-constant models are evaluated as published; Nzihou's three constants are fitted (as the
    study did); the general modified model uses ``fit`` (fitted here with all parameters free if
    not given); ``paper`` is the study's fitted model. Each row: ``model``, ``equation``,
    ``n_fitted``, ``params``, ``rmse_log`` (RMS of ln residuals), ``r``, ``r2`` (linear mu_r).
    Where the data cannot determine Nzihou's three constants, its row has ``params``,
    ``rmse_log``, ``r`` and ``r2`` None and a ``note`` saying why. ``r`` is nan for a model whose
    prediction is constant over the data (a correlation is undefined there).
    """
    phi, phi_m, g, y = _validate_data(phi, phi_m, shear_rate, mu_r)
    rows = []
    try:
        nz = ModifiedModelFit().fit(phi, phi_m, g, y)
    except DataError as exc:
        # the reason without its advice to fix a parameter: Nzihou's constants are all free
        nz, nz_note = None, "not fitted: " + str(exc).split(";")[0]
    gen = fit if fit is not None else ModifiedModelFit().fit(phi, phi_m, g, y)
    for name, m in MODELS.items():
        if name == "nzihou" and nz is None:
            rows.append({"model": name, "equation": m.equation, "n_fitted": 3, "params": None,
                         "rmse_log": None, "r": None, "r2": None, "note": nz_note})
            continue
        if name == "nzihou":
            params = {"D": nz.params_["mu"], "n": nz.params_["n"], "B": nz.params_["N"]}
            n_fit = 3
        elif name == "modified":
            params = dict(gen.params_)
            n_fit = len(gen.free_)
        else:
            params = {}
            n_fit = 0
        yhat = np.asarray(m(phi, phi_m, g, **params), dtype=float)
        r, r2 = _scores(y, yhat)
        with np.errstate(divide="ignore", invalid="ignore"):
            rmse = float(np.sqrt(np.mean((np.log(yhat) - np.log(y)) ** 2)))
        rows.append({"model": name, "equation": m.equation, "n_fitted": n_fit,
                     "params": {k: float(v) for k, v in params.items()},
                     "rmse_log": rmse, "r": r, "r2": r2})
    return rows


def load_viscosity_csv(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read measurements from a CSV with the header ``solids,phi_m,shear_rate,mu_r``.

    Returns the four columns as ``(n,) float`` arrays. Raises :class:`DataError` with a one-line
    message for a missing file, a wrong header, or a non-numeric cell.
    """
    import csv
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise DataError(f"data file {str(p)!r} not found")
    want = ["solids", "phi_m", "shear_rate", "mu_r"]
    try:
        with p.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {str(p)!r}: {exc}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise DataError(f"{str(p)!r} is empty; expected the header {','.join(want)}")
    header = [c.strip() for c in rows[0]]
    if header != want:
        raise DataError(f"{str(p)!r} has header {','.join(header)!r}; expected {','.join(want)}")
    data = []
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != 4:
            raise DataError(f"{str(p)!r} line {i}: expected 4 values, got {len(r)}")
        try:
            data.append([float(c) for c in r])
        except ValueError:
            raise DataError(f"{str(p)!r} line {i}: non-numeric value in {r!r}") from None
    if not data:
        raise DataError(f"{str(p)!r} has no data rows")
    a = np.array(data)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3]


def parse_fixed(text: str | None) -> dict[str, float]:
    """Parse ``"mu=2.5,N=4"`` into ``{"mu": 2.5, "N": 4.0}``."""
    out: dict[str, float] = {}
    if not text:
        return out
    for part in text.split(","):
        if not part.strip():
            continue
        if "=" not in part:
            raise MeltcastError(f"--fix expects NAME=VALUE pairs like mu=2.5,N=4; got {part!r}")
        k, v = (s.strip() for s in part.split("=", 1))
        if k not in _MOD_PARAMS:
            raise MeltcastError(f"--fix: unknown parameter {k!r}; the modified model has mu, n, N")
        lo, hi = _BOUNDS[k]
        # the fit's own bounds: a value outside them could never be a fitted one either
        out[k] = parse(f"--fix {k}", v, Interval(lo, hi))
    return out


def max_castable_solids(phi_m, mu_max: float, shear_rate: float = 10.0, *, model: str = DEFAULT_MODEL,
                        convention: str = "mass", rho_p: float = HMX_DENSITY, rho_m: float = DNAN.density,
                        tol: float = 1e-7, **params):
    """Largest solids **mass fraction** whose relative viscosity stays at or below ``mu_max``.

    Every model here increases monotonically with the solids content and diverges at Phi_m, so
    the answer is the root of ``mu_r(w) = mu_max`` on ``[0, max_feasible_solids)``, found by
    bisection (vectorised over ``phi_m``). ``mu_max`` must exceed 1 (the matrix alone).
    """
    mu_max = float(check("viscosity limit mu_max", float(mu_max), _MU_MAX))
    phi_m = np.atleast_1d(np.asarray(phi_m, dtype=float))
    lo = np.zeros_like(phi_m)
    hi = np.asarray(max_feasible_solids(phi_m, convention, rho_p, rho_m), dtype=float) * (1 - 1e-12)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        mu = relative_viscosity(mid, phi_m, np.full_like(mid, shear_rate), model=model, convention=convention,
                                rho_p=rho_p, rho_m=rho_m, **params)
        ok = mu <= mu_max
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
        if np.all(hi - lo < tol):
            break
    return lo
