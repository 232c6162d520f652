"""Calibration of a Phi_m model to measured (tapped) packing densities.

DEM and analytic models miss what a real powder does (cohesion of the fines, the exact tapping
protocol, shapes), so their Phi_m is corrected with the few blends measured in the laboratory.
With a handful of measurements the correction must have very few parameters; the form is chosen
by leave-one-out (LOO) cross-validation over the measured blends:

- ``bias``: ``phi = s(x) + a``;
- ``affine``: ``phi = a + b s(x)`` (needs >= 3 measurements);
- ``fines``: ``phi = s(x) + a + b x_fine``, a correction linear in the fine class's mass fraction
  (the part of the departure physics puts first: cohesive fines pack worse than the cohesionless
  model assumes; needs >= 3 measurements);
- ``gp``: ``phi = s(x) + a + g(x)``, a Gaussian process on the residuals (universal kriging:
  Rasmussen & Williams 2006, section 2.7, with a constant mean of unknown value ``a``), Matern
  5/2 kernel over the mass fractions (Euclidean distance on the simplex), noise the measurement
  repeatability plus the base model's own variance. The length scale is chosen from
  :data:`GP_LENGTH_SCALES` by the same LOO (so the ``gp`` form's LOO figure is slightly
  optimistic beside the other forms', which have no hyperparameter); the amplitude is the
  residuals' scatter about their mean less the noise, floored at the noise (a moment estimate:
  with three measurements a likelihood fit of the length scale runs to its bound). Needs >= 3
  measurements. Its predictive std grows away from the measured blends, unlike the others', and
  is scaled up where leave-one-out shows it too small (Bachoc 2013; see :meth:`CalibratedModel.fit`).

Measured CSV: header ``S-3,S-2,S-1,phi_m``, one blend a row, mass fractions summing to 1 and
``phi_m`` a solid volume fraction in (0, 1).

The calibrated prediction's variance is the base model's plus the calibration's. For the
parametric forms that is the residual variance left by the chosen form (its LOO mean squared
error, which counts both the scatter of measurements about the corrected model and the
uncertainty of the fitted correction), never less than one measurement's variance; for ``gp`` it is the kriging variance (including the
uncertainty of ``a``) plus the measurement noise, so it is the spread of a new *measurement*.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from meltcast.errors import DataError, MeltcastError
from meltcast.materials import HMX_CLASSES
from meltcast.models.base import PhiModel

__all__ = ["load_measured_csv", "CalibratedModel", "FORMS", "GP_LENGTH_SCALES", "MEASUREMENT_STD"]

HEADER = ("S-3", "S-2", "S-1", "phi_m")
FORMS = ("bias", "affine", "fines", "gp")
_MIN_N = {"bias": 1, "affine": 3, "fines": 3, "gp": 3}
#: Candidate length scales of the ``gp`` form, in mass fraction (the nine reference blends are
#: 0.1 to 0.28 apart).
GP_LENGTH_SCALES = (0.1, 0.15, 0.2, 0.3, 0.5, 1.0)
#: Assumed repeatability (one standard deviation) of a measured tapped Phi_m. An ASSUMPTION:
#: the study gives no repeatability; 0.005 is about 0.6 % of the value, typical of tapped-density
#: practice. Set ``CalibratedModel(noise=...)`` where the laboratory knows better.
MEASUREMENT_STD = 0.005


def load_measured_csv(path: str | Path, names=None, column: str = "phi_m") -> tuple[np.ndarray, np.ndarray]:
    """``X (n, k)`` mass fractions and ``y (n,)`` measured Phi_m from a CSV (see module doc);
    ``names``: the class names the header must start with (default S-3, S-2, S-1), then
    ``column`` (``phi_m``; ``below`` for the upper bounds of censored measurements,
    :meth:`meltcast.models.bridge.BridgeCalibration.fit`)."""
    path = Path(path)
    header = (*(HEADER[:-1] if names is None else names), column)
    k = len(header) - 1
    count = {3: "three", 4: "four", 5: "five", 6: "six"}.get(k + 1, str(k + 1))
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"measurement file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0]) != header:
        raise DataError(f"{path}: header must be {','.join(header)}, got {','.join(rows[0]) if rows else 'nothing'}")
    X, y = [], []
    for i, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        try:
            vals = [float(c) for c in r]
        except ValueError:
            raise DataError(f"{path}, line {i}: {','.join(r)} is not {count} numbers") from None
        if len(vals) != k + 1 or not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}, line {i}: expected {count} finite numbers, got {','.join(r)}")
        x = np.array(vals[:k])
        if np.any(x < 0) or abs(x.sum() - 1.0) > 1e-6:
            raise DataError(f"{path}, line {i}: mass fractions {x.tolist()} must be >= 0 and sum to 1 "
                            f"(they sum to {x.sum():g})")
        if not (0.0 < vals[k] < 1.0):
            raise DataError(f"{path}, line {i}: {column} {vals[k]:g} must lie in (0, 1)")
        X.append(x)
        y.append(vals[k])
    if not X:
        raise DataError(f"{path} holds no measurements")
    return np.array(X), np.array(y)


def _design(form: str, s: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares design of a parametric form: the target is ``y - offset``, columns multiply
    the parameters."""
    n = s.size
    if form == "bias":
        return np.ones((n, 1)), s
    if form == "affine":
        return np.column_stack([np.ones(n), s]), np.zeros(n)
    if form == "fines":  # the finest class is the last in blend order (S-1 of the default)
        return np.column_stack([np.ones(n), X[:, -1]]), s
    raise MeltcastError(f"unknown calibration form {form!r}; expected one of {', '.join(FORMS)}")


def _matern52(A: np.ndarray, B: np.ndarray, ell: float) -> np.ndarray:
    """Matern 5/2 correlation between rows of A and B (Euclidean distance / ell)."""
    r = np.sqrt(np.maximum(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1), 0.0)) * (math.sqrt(5.0) / ell)
    return (1.0 + r + r * r / 3.0) * np.exp(-r)


def _gp_fit(ell: float, noise: float, X, r, sd) -> dict:
    """Universal-kriging state for residuals ``r`` at ``X`` (base model std ``sd``)."""
    n = r.size
    amp2 = max(float(np.var(r, ddof=1)) - noise**2 if n > 1 else 0.0, noise**2)
    K = amp2 * _matern52(X, X, ell) + np.diag(noise**2 + sd**2)
    L = np.linalg.cholesky(K)
    Ki = lambda v: np.linalg.solve(L.T, np.linalg.solve(L, v))  # noqa: E731
    Ki1 = Ki(np.ones(n))
    s11 = float(Ki1.sum())
    a = float(Ki1 @ r) / s11  # GLS constant: 1'K^-1 r / 1'K^-1 1 (K symmetric)
    return {"ell": ell, "amp2": amp2, "noise": noise, "a": a, "X": X, "alpha": Ki(r - a), "L": L,
            "Ki1": Ki1, "s11": s11}


def _gp_predict(st: dict, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Correction mean ``a + g(x)`` and its variance (kriging, incl. that of ``a``, + noise)."""
    ks = st["amp2"] * _matern52(X, st["X"], st["ell"])  # (m, n)
    mean = st["a"] + ks @ st["alpha"]
    v = np.linalg.solve(st["L"], ks.T)  # (n, m)
    u = 1.0 - ks @ st["Ki1"]
    var = st["amp2"] - (v * v).sum(0) + u * u / st["s11"]
    return mean, np.maximum(var, 0.0) + st["noise"] ** 2


def _fit(form, s, X, y, sd=None, ell=None, noise=MEASUREMENT_STD):
    if form == "gp":
        return _gp_fit(ell, noise, X, y - s, np.zeros_like(s) if sd is None else sd)
    A, off = _design(form, s, X)
    coef, *_ = np.linalg.lstsq(A, y - off, rcond=None)
    return coef


def _apply(form, coef, s, X):
    A, off = _design(form, s, X)
    return off + A @ coef


def _loo(form, s, X, y, sd=None, ell=None, noise=MEASUREMENT_STD) -> tuple[float, list, list]:
    """Leave-one-out RMSE of a form, its held-out predictions and (``gp`` only) their predicted
    stds (inf, [], [] if undetermined)."""
    n = y.size
    sd = np.zeros_like(s) if sd is None else sd
    pred, stds = [], []
    for i in range(n):
        m = np.arange(n) != i
        if m.sum() < _MIN_N[form] - 1 or (form != "gp" and m.sum() < _design(form, s[m], X[m])[0].shape[1]):
            return math.inf, [], []
        coef = _fit(form, s[m], X[m], y[m], sd[m], ell, noise)
        if form == "gp":  # with the held-out blend's predicted std, to judge the std by LOO too
            corr, var = _gp_predict(coef, X[i:i + 1])
            pred.append(float(s[i] + corr[0]))
            stds.append(float(np.sqrt(sd[i] ** 2 + var[0])))
        else:
            pred.append(float(_apply(form, coef, s[i:i + 1], X[i:i + 1])[0]))
    return float(np.sqrt(np.mean(np.square(np.array(pred) - y)))), pred, stds


class CalibratedModel(PhiModel):
    """A Phi_m model corrected to measurements (see the module docstring).

    Parameters
    ----------
    base : PhiModel
    form : {"auto", "bias", "affine", "fines", "gp"}
        ``auto`` (default): the form with the lowest LOO error among those the number of
        measurements allows (ties go to the simpler form).
    noise : float
        Standard deviation of one measurement (Phi_m units): the ``gp`` form's noise and the
        floor of every form's added std (default :data:`MEASUREMENT_STD`).
    """

    def __init__(self, base: PhiModel, form: str = "auto", noise: float = MEASUREMENT_STD):
        if form != "auto" and form not in FORMS:
            raise MeltcastError(f"unknown calibration form {form!r}; expected auto or one of {', '.join(FORMS)}")
        if not (math.isfinite(noise) and noise > 0):
            raise MeltcastError(f"measurement std {noise!r} must be > 0")
        self.base = base
        self.form = form
        self.noise = float(noise)
        self.classes = base.classes
        self.name = f"{base.name}+cal"

    @classmethod
    def from_csv(cls, base: PhiModel, path: str | Path, form: str = "auto", measured=None) -> "CalibratedModel":
        """Calibrate ``base`` to the measurement CSV at ``path`` (``measured``: its already
        loaded ``(X, y)``, when the caller read it first to fail early)."""
        X, y = load_measured_csv(path, [c.name for c in base.classes]) if measured is None else measured
        return cls(base, form=form).fit(X, y, source=str(path))

    def fit(self, X, y, source: str = "") -> "CalibratedModel":
        X = self._check_X(X)
        y = np.asarray(y, float)
        s, sd = self.base.predict(X, return_std=True)
        res = {f: _loo(f, s, X, y) for f in FORMS if f != "gp" and y.size >= _MIN_N[f]}
        self.gp_loo_ = {}
        if y.size >= _MIN_N["gp"]:
            self.gp_loo_ = {ell: _loo("gp", s, X, y, sd, ell, self.noise) for ell in GP_LENGTH_SCALES}
            # the shortest length scale among equals: the least smoothing the data allow
            self.gp_length_ = min(self.gp_loo_, key=lambda e: (round(self.gp_loo_[e][0], 12), e))
            res["gp"] = self.gp_loo_[self.gp_length_]
        self.loo_ = {f: r[0] for f, r in res.items()}
        self.loo_pred_ = {f: r[1] for f, r in res.items()}
        if "gp" in res:  # RMS of (held-out error / predicted std): about 1 if the std is honest
            err = np.array(res["gp"][1]) - y
            self.gp_loo_z_ = float(np.sqrt(np.mean((err / np.array(res["gp"][2])) ** 2)))
            # Where the held-out errors exceed their predicted stds, the correction's variance is
            # scaled up so their RMS ratio is 1: the cross-validation estimate of a GP's variance
            # scale (Bachoc 2013, Comput. Stat. Data Anal. 66, 55-69). The mean is unchanged by a
            # common scale of the covariance; the variance is never scaled down.
            self.gp_var_scale_ = max(1.0, self.gp_loo_z_**2)
        if self.form == "auto":
            # smallest LOO error; among forms within 1e-12 prefer the simpler (FORMS order)
            self.form_ = min(self.loo_, key=lambda f: (round(self.loo_[f], 12), FORMS.index(f)))
        else:
            if y.size < _MIN_N[self.form]:
                raise DataError(f"calibration form {self.form!r} needs at least {_MIN_N[self.form]} "
                                f"measurements, got {y.size}")
            self.form_ = self.form
        if self.form_ == "gp":
            self.state_ = _fit("gp", s, X, y, sd, self.gp_length_, self.noise)
            self.coef_ = np.array([self.state_["a"]])
            self.var_ = None
        else:
            self.state_ = self.coef_ = _fit(self.form_, s, X, y)
            resid = y - _apply(self.form_, self.coef_, s, X)
            loo = self.loo_.get(self.form_, math.inf)
            # variance of the correction: its LOO error where defined, else the residual scatter;
            # never below one measurement's variance (one or two measurements say little)
            self.var_ = max(loo**2 if math.isfinite(loo) else float(np.mean(resid**2)), self.noise**2)
        self.X_, self.y_, self.source_ = X, y, source
        return self

    def predict(self, X, return_std: bool = False):
        X = self._check_X(X)
        if return_std:
            s, sd = self.base.predict(X, return_std=True)
        else:
            s, sd = self.base.predict(X), None
        if self.form_ == "gp":
            corr, var = _gp_predict(self.state_, X)
            var = var * self.gp_var_scale_
            out = s + corr
            return (out, np.sqrt(sd**2 + var)) if return_std else out
        out = _apply(self.form_, self.coef_, s, X)
        if self.form_ == "affine":
            sd = None if sd is None else sd * abs(self.coef_[1])
        if not return_std:
            return out
        return out, np.sqrt(sd**2 + self.var_)

    def describe(self) -> dict:
        d = {"name": self.name, "base": self.base.describe(), "form": self.form_,
             "coef": [float(c) for c in self.coef_],
             "loo_rmse": {f: (v if math.isfinite(v) else None) for f, v in self.loo_.items()},  # None: undefined
             "noise": self.noise,
             "measurements": [{**{c.name: float(v) for c, v in zip(HMX_CLASSES, x)}, "phi_m": float(p)}
                              for x, p in zip(self.X_, self.y_)], "source": self.source_}
        if self.form_ == "gp":
            d["gp"] = {"length_scale": self.gp_length_, "amplitude": math.sqrt(self.state_["amp2"]),
                       "loo_z_rms": self.gp_loo_z_,
                       "variance_scale": self.gp_var_scale_, "loo_rmse_by_length_scale": {str(e): r[0] for e, r in self.gp_loo_.items()}}
        else:
            d["std_added"] = math.sqrt(self.var_)
        return d
