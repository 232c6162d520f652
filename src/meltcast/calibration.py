"""Calibration of a Phi_m model to measured (tapped) packing densities.

DEM and analytic models miss what a real powder does (cohesion of the fines, the exact tapping
protocol, shapes), so their Phi_m is corrected with the few blends measured in the laboratory.
With a handful of measurements the correction must have very few parameters; the form is chosen
by leave-one-out (LOO) cross-validation over the measured blends:

- ``bias``: ``phi = s(x) + a``;
- ``affine``: ``phi = a + b s(x)`` (needs >= 3 measurements);
- ``fines``: ``phi = s(x) + a + b x_fine``, a correction linear in the fine class's mass fraction
  (the part of the departure physics puts first: cohesive fines pack worse than the cohesionless
  model assumes; needs >= 3 measurements).

Measured CSV: header ``S-3,S-2,S-1,phi_m``, one blend a row, mass fractions summing to 1 and
``phi_m`` a solid volume fraction in (0, 1).

The calibrated prediction's variance is the base model's plus the calibration's: the residual
variance left by the chosen form (its LOO mean squared error, which counts both the scatter of
measurements about the corrected model and the uncertainty of the fitted correction).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .errors import DataError, MeltcastError
from .materials import HMX_CLASSES
from .packing import PhiModel

__all__ = ["load_measured_csv", "CalibratedModel", "FORMS"]

HEADER = ("S-3", "S-2", "S-1", "phi_m")
FORMS = ("bias", "affine", "fines")
_MIN_N = {"bias": 1, "affine": 3, "fines": 3}


def load_measured_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``X (n, 3)`` mass fractions and ``y (n,)`` measured Phi_m from a CSV (see module doc)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"measurement file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0]) != HEADER:
        raise DataError(f"{path}: header must be {','.join(HEADER)}, got {','.join(rows[0]) if rows else 'nothing'}")
    X, y = [], []
    for i, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        try:
            vals = [float(c) for c in r]
        except ValueError:
            raise DataError(f"{path}, line {i}: {','.join(r)} is not four numbers") from None
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}, line {i}: expected 4 finite numbers, got {','.join(r)}")
        x = np.array(vals[:3])
        if np.any(x < 0) or abs(x.sum() - 1.0) > 1e-6:
            raise DataError(f"{path}, line {i}: mass fractions {x.tolist()} must be >= 0 and sum to 1 "
                            f"(they sum to {x.sum():g})")
        if not (0.0 < vals[3] < 1.0):
            raise DataError(f"{path}, line {i}: phi_m {vals[3]:g} must lie in (0, 1)")
        X.append(x)
        y.append(vals[3])
    if not X:
        raise DataError(f"{path} holds no measurements")
    return np.array(X), np.array(y)


def _design(form: str, s: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares design: the target is ``y - offset``, columns multiply the parameters."""
    n = s.size
    if form == "bias":
        return np.ones((n, 1)), s
    if form == "affine":
        return np.column_stack([np.ones(n), s]), np.zeros(n)
    if form == "fines":
        return np.column_stack([np.ones(n), X[:, 2]]), s
    raise MeltcastError(f"unknown calibration form {form!r}; expected one of {', '.join(FORMS)}")


def _fit(form, s, X, y):
    A, off = _design(form, s, X)
    coef, *_ = np.linalg.lstsq(A, y - off, rcond=None)
    return coef


def _apply(form, coef, s, X):
    A, off = _design(form, s, X)
    return off + A @ coef


def _loo(form, s, X, y) -> tuple[float, list]:
    """Leave-one-out RMSE of a form and its held-out predictions (inf, [] if undetermined)."""
    n = y.size
    pred = []
    for i in range(n):
        m = np.arange(n) != i
        if m.sum() < _MIN_N[form] - 1 or m.sum() < _design(form, s[m], X[m])[0].shape[1]:
            return math.inf, []
        coef = _fit(form, s[m], X[m], y[m])
        pred.append(float(_apply(form, coef, s[i:i + 1], X[i:i + 1])[0]))
    return float(np.sqrt(np.mean(np.square(np.array(pred) - y)))), pred


class CalibratedModel(PhiModel):
    """A Phi_m model corrected to measurements (see the module docstring).

    Parameters
    ----------
    base : PhiModel
    form : {"auto", "bias", "affine", "fines"}
        ``auto`` (default): the form with the lowest LOO error among those the number of
        measurements allows (ties go to the simpler form).
    """

    def __init__(self, base: PhiModel, form: str = "auto"):
        if form != "auto" and form not in FORMS:
            raise MeltcastError(f"unknown calibration form {form!r}; expected auto or one of {', '.join(FORMS)}")
        self.base = base
        self.form = form
        self.classes = base.classes
        self.name = f"{base.name}+cal"

    def fit(self, X, y, source: str = "") -> "CalibratedModel":
        X = self._check_X(X)
        y = np.asarray(y, float)
        s = self.base.predict(X)
        res = {f: _loo(f, s, X, y) for f in FORMS if y.size >= _MIN_N[f]}
        self.loo_ = {f: r[0] for f, r in res.items()}
        self.loo_pred_ = {f: r[1] for f, r in res.items()}
        if self.form == "auto":
            # smallest LOO error; among forms within 1e-12 prefer the simpler (dict order)
            self.form_ = min(self.loo_, key=lambda f: (round(self.loo_[f], 12), FORMS.index(f)))
        else:
            if y.size < _MIN_N[self.form]:
                raise DataError(f"calibration form {self.form!r} needs at least {_MIN_N[self.form]} "
                                f"measurements, got {y.size}")
            self.form_ = self.form
        self.coef_ = _fit(self.form_, s, X, y)
        resid = y - _apply(self.form_, self.coef_, s, X)
        loo = self.loo_.get(self.form_, math.inf)
        # variance of the correction: its LOO error where defined, else the residual scatter
        self.var_ = loo**2 if math.isfinite(loo) else float(np.mean(resid**2))
        self.X_, self.y_, self.source_ = X, y, source
        return self

    def predict(self, X, return_std: bool = False):
        X = self._check_X(X)
        if return_std:
            s, sd = self.base.predict(X, return_std=True)
        else:
            s, sd = self.base.predict(X), None
        out = _apply(self.form_, self.coef_, s, X)
        if self.form_ == "affine":
            sd = None if sd is None else sd * abs(self.coef_[1])
        if not return_std:
            return out
        return out, np.sqrt(sd**2 + self.var_)

    def describe(self) -> dict:
        return {"name": self.name, "base": self.base.describe(), "form": self.form_,
                "coef": [float(c) for c in self.coef_], "loo_rmse": self.loo_, "std_added": math.sqrt(self.var_),
                "measurements": [{**{c.name: float(v) for c, v in zip(HMX_CLASSES, x)}, "phi_m": float(p)}
                                 for x, p in zip(self.X_, self.y_)], "source": self.source_}
