"""Gaussian-process surrogate of Phi_m over the ternary simplex, trained on DEM campaigns.

Conventions
-----------
Inputs are **mass fractions** of the solids in class order (S-3, S-2, S-1), rows on the simplex;
the output is Phi_m as a solid **volume** fraction, like every model of :mod:`meltcast.models`.

Model
-----
``phi(x) = m(x) + c + f(z(x))`` with

- ``m`` the prior mean: an analytic packing model (de Larrard's CPM by default, see
  :mod:`meltcast.models.cpm`) or none. The GP then learns only the DEM's departure from the
  analytic model, which is smooth and small; far from the data the prediction falls back to the
  analytic model plus the mean departure ``c`` instead of to a constant.
- ``z`` an input transform for compositions: ``"barycentric"`` (Cartesian coordinates of the
  point in the equilateral triangle: distances are then Euclidean distances on the simplex) or
  ``"ilr"`` (isometric log-ratio of Egozcue et al., Math. Geol. 35 (2003) 279, with zeros
  replaced by ``eps``; stretches the edges, where one class vanishes). Chosen by grouped
  cross-validation (:func:`select_surrogate`).
- ``f ~ GP(0, s^2 Matern_nu(l1, l2) + n^2 I)``: Rasmussen & Williams, *Gaussian Processes for
  Machine Learning* (2006), ch. 4-5, through scikit-learn's ``GaussianProcessRegressor``; the
  hyperparameters maximise the log marginal likelihood. The white-noise level ``n^2`` is bounded
  below by the pooled variance of replicate DEM runs (same blend, different seeds), so the GP
  cannot interpolate the DEM's seed noise, and above by ten times it.

``predict(X, return_std=True)`` gives the predictive mean and the standard deviation of the
*latent* Phi_m (the noise of one further DEM run is excluded: it is not part of what the
surrogate is uncertain about).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from meltcast.errors import DataError, MeltcastError
from meltcast.paths import load_json, save_json
from meltcast.materials import HMX_CLASSES
from meltcast.models.base import CPMModel, PhiModel

__all__ = ["GPSurrogate", "composition_features", "pooled_replicate_variance", "cross_validate",
           "select_surrogate", "TRANSFORMS", "PRIORS"]

TRANSFORMS = ("barycentric", "ilr")
PRIORS = ("cpm", "none")


def composition_features(X, transform: str = "barycentric", eps: float = 1e-3) -> np.ndarray:
    """(n, k-1) features of compositions ``X (n, k)`` for the GP (see the module docstring)."""
    X = np.asarray(X, dtype=float)
    if transform == "barycentric":
        if X.shape[1] != 3:
            return X[:, 1:].copy()
        from meltcast.simplex import ternary_xy  # the one ternary transform (its orientation)

        return ternary_xy(X)
    if transform == "ilr":
        Z = (X + eps) / (1.0 + X.shape[1] * eps)
        L = np.log(Z)
        k = X.shape[1]
        out = np.empty((X.shape[0], k - 1))
        for j in range(1, k):  # Helmert-type balances
            out[:, j - 1] = math.sqrt(j / (j + 1.0)) * (L[:, :j].mean(axis=1) - L[:, j])
        return out
    raise MeltcastError(f"unknown composition transform {transform!r}; expected one of {', '.join(TRANSFORMS)}")


def pooled_replicate_variance(X, y, decimals: int = 6) -> tuple[float, int]:
    """Pooled within-blend variance of ``y`` over blends run more than once, and its degrees of
    freedom (0 if no blend has replicates)."""
    inv = _groups(np.asarray(X, float), decimals)
    y = np.asarray(y, float)
    ss, dof = 0.0, 0
    for g in np.unique(inv):
        v = y[inv == g]
        if v.size > 1:
            ss += float(np.sum((v - v.mean()) ** 2))
            dof += v.size - 1
    return (ss / dof if dof else 0.0), dof


class GPSurrogate(PhiModel):
    """Phi_m from a Gaussian process fitted to DEM runs (scikit-learn estimator conventions:
    parameters in ``__init__``, ``fit`` returns self, fitted attributes end in ``_``).

    Parameters
    ----------
    transform : {"barycentric", "ilr"}
    prior : {"cpm", "none"}
        Prior mean: the CPM with the HMX classes' default settings, or a constant.
    nu : float
        Smoothness of the Matern kernel (1.5 or 2.5).
    noise_floor : float or None
        Lower bound of the white-noise variance; None: the pooled replicate variance of the
        training data (at least 1e-8).
    n_restarts : int
        Optimizer restarts of the marginal likelihood (from random starts drawn with ``seed``).
    seed : int
    """

    name = "gp"

    def __init__(self, transform: str = "barycentric", prior: str = "cpm", nu: float = 2.5,
                 noise_floor: float | None = None, n_restarts: int = 3, seed: int = 0,
                 classes: Sequence = HMX_CLASSES):
        if transform not in TRANSFORMS:
            raise MeltcastError(f"unknown composition transform {transform!r}; expected one of {', '.join(TRANSFORMS)}")
        if prior not in PRIORS:
            raise MeltcastError(f"unknown prior mean {prior!r}; expected one of {', '.join(PRIORS)}")
        self.transform = transform
        self.prior = prior
        self.nu = float(nu)
        self.noise_floor = noise_floor
        self.n_restarts = int(n_restarts)
        self.seed = int(seed)
        self.classes = tuple(classes)

    # -- scikit-learn plumbing ---------------------------------------------------------------
    def get_params(self, deep: bool = True) -> dict:
        return {k: getattr(self, k) for k in ("transform", "prior", "nu", "noise_floor", "n_restarts", "seed")}

    def set_params(self, **params) -> "GPSurrogate":
        for k, v in params.items():
            setattr(self, k, v)
        return self

    def _prior(self, X: np.ndarray) -> np.ndarray:
        if self.prior == "none":
            return np.zeros(X.shape[0])
        return self._prior_model.predict(X)

    @property
    def _prior_model(self) -> PhiModel:
        m = self.__dict__.get("_cpm")
        if m is None:
            m = self.__dict__["_cpm"] = CPMModel(classes=self.classes)
        return m

    def _kernel(self, noise_lo: float, theta: np.ndarray | None = None):
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        dim = max(len(self.classes) - 1, 1)  # one length scale per composition feature
        k = (ConstantKernel(1e-4, (1e-8, 1e-1)) * Matern([0.3] * dim, (0.03, 10.0), nu=self.nu)
             + WhiteKernel(max(noise_lo, 1e-8), (max(noise_lo, 1e-8), max(10 * noise_lo, 1e-6))))
        if theta is not None:
            k = k.clone_with_theta(np.asarray(theta, float))
        return k

    def fit(self, X, y, *, theta=None) -> "GPSurrogate":
        """Fit to DEM Phi_m ``y (n,)`` at mass fractions ``X (n, k)``. With ``theta`` (log
        hyperparameters, as saved) the kernel is fixed instead of optimised."""
        from sklearn.gaussian_process import GaussianProcessRegressor

        X = self._check_X(X)
        y = np.asarray(y, dtype=float).ravel()
        if y.shape[0] != X.shape[0] or X.shape[0] < 3:
            raise DataError(f"need at least 3 DEM runs with one Phi_m each, got {X.shape[0]} rows and {y.size} values")
        if not np.all(np.isfinite(y)) or np.any(y <= 0) or np.any(y >= 1):
            raise DataError("every DEM Phi_m must be a finite number in (0, 1)")
        var, dof = pooled_replicate_variance(X, y)
        self.replicate_var_, self.replicate_dof_ = var, dof
        floor = self.noise_floor if self.noise_floor is not None else var
        r = y - self._prior(X)
        self.offset_ = float(r.mean())
        gp = GaussianProcessRegressor(
            self._kernel(floor, theta), normalize_y=False, optimizer=None if theta is not None else "fmin_l_bfgs_b",
            n_restarts_optimizer=0 if theta is not None else self.n_restarts, random_state=self.seed)
        import warnings

        from sklearn.exceptions import ConvergenceWarning

        with warnings.catch_warnings():
            # the noise level sitting on its floor (the replicate variance) is by design
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(composition_features(X, self.transform), r - self.offset_)
        self.gp_ = gp
        self.X_train_, self.y_train_ = X.copy(), y.copy()
        k = gp.kernel_
        self.noise_var_ = float(k.k2.noise_level)
        return self

    def predict(self, X, return_std: bool = False):
        if not hasattr(self, "gp_"):
            raise MeltcastError("GPSurrogate is not fitted")
        X = self._check_X(X)
        Z = composition_features(X, self.transform)
        base = self._prior(X) + self.offset_
        if not return_std:
            return base + self.gp_.predict(Z)
        mu, sd = self.gp_.predict(Z, return_std=True)
        # sklearn's std includes the white-noise term: report the latent function's
        sd = np.sqrt(np.maximum(sd**2 - self.noise_var_, 0.0))
        return base + mu, sd

    def describe(self) -> dict:
        d = {"name": self.name, "transform": self.transform, "prior": self.prior, "nu": self.nu,
             "n_train": int(self.X_train_.shape[0]) if hasattr(self, "X_train_") else 0}
        if hasattr(self, "gp_"):
            d.update(kernel=str(self.gp_.kernel_), noise_var=self.noise_var_, replicate_var=self.replicate_var_)
        d.update(getattr(self, "meta_", {}))
        return d

    # -- persistence -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        from meltcast.materials_file import classes_record

        return {"format": "meltcast-gp-surrogate/1", "params": self.get_params(), **classes_record(self.classes),
                "theta": self.gp_.kernel_.theta.tolist(),
                "X": self.X_train_.tolist(), "y": self.y_train_.tolist(),
                "noise_floor_used": float(np.exp(self.gp_.kernel_.k2.bounds[0, 0])),
                "meta": getattr(self, "meta_", {})}

    def save(self, path: str | Path) -> Path:
        return save_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "GPSurrogate":
        if d.get("format") != "meltcast-gp-surrogate/1":
            raise DataError(f"not a meltcast GP surrogate (format {d.get('format')!r})")
        from meltcast.materials_file import classes_from_record

        classes, fingerprint = classes_from_record(d, "surrogate")
        p = dict(d["params"])
        p["noise_floor"] = d.get("noise_floor_used", p.get("noise_floor"))
        m = cls(**p, classes=classes)
        m.fit(np.array(d["X"]), np.array(d["y"]), theta=np.array(d["theta"]))
        m.meta_ = dict(d.get("meta", {}))
        m.materials_fingerprint_ = fingerprint
        return m


    @classmethod
    def load(cls, path: str | Path) -> "GPSurrogate":
        d = load_json(path, "surrogate")
        try:
            return cls.from_dict(d)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"surrogate {path} is malformed: {exc}") from None


def _groups(X: np.ndarray, decimals: int = 6) -> np.ndarray:
    _, inv = np.unique(np.round(X, decimals), axis=0, return_inverse=True)
    return inv.ravel()


def cross_validate(X, y, *, n_splits: int = 5, seed: int = 0, classes=HMX_CLASSES, **params: Any) -> dict:
    """Grouped K-fold cross-validation (replicates of a blend stay in one fold): RMSE and mean
    standardised error of the surrogate against held-out DEM runs."""
    from sklearn.model_selection import GroupKFold

    X = np.asarray(X, float)
    y = np.asarray(y, float)
    g = _groups(X)
    n_splits = min(n_splits, len(np.unique(g)))
    pred = np.empty_like(y)
    sd = np.empty_like(y)
    for tr, te in GroupKFold(n_splits=n_splits).split(X, y, g):
        m = GPSurrogate(seed=seed, classes=classes, **params).fit(X[tr], y[tr])
        pred[te], sd[te] = m.predict(X[te], return_std=True)
        sd[te] = np.sqrt(sd[te] ** 2 + m.noise_var_)  # a held-out run carries its own noise
    err = pred - y
    return {"rmse": float(np.sqrt(np.mean(err**2))), "mae": float(np.mean(np.abs(err))),
            "max_abs": float(np.max(np.abs(err))), "z_rms": float(np.sqrt(np.mean((err / sd) ** 2))),
            "n": int(y.size), "n_blends": int(len(np.unique(g))), "n_splits": n_splits,
            "pred": pred.tolist(), "std": sd.tolist()}


def select_surrogate(X, y, *, seed: int = 0, n_splits: int = 5, classes=HMX_CLASSES) -> tuple[GPSurrogate, list[dict]]:
    """Cross-validate every transform and prior mean; fit the best (lowest RMSE) on all data
    (``classes``: those of the runs, a materials file's; default the study's HMX)."""
    table = []
    for transform in TRANSFORMS:
        for prior in PRIORS:
            cv = cross_validate(X, y, n_splits=n_splits, seed=seed, transform=transform, prior=prior,
                                classes=classes)
            table.append({"transform": transform, "prior": prior,
                          **{k: cv[k] for k in ("rmse", "mae", "max_abs", "z_rms", "n", "n_blends")}})
    best = min(table, key=lambda r: r["rmse"])
    model = GPSurrogate(transform=best["transform"], prior=best["prior"], seed=seed, classes=classes).fit(X, y)
    model.meta_ = {"cv": table, "cv_rmse": best["rmse"]}
    return model, table


DEFAULT_SURROGATE = "hmx_gp.json"
_LOADED: dict = {}


def load_surrogate(path: str | Path | None = None) -> GPSurrogate:
    """The fitted surrogate saved at ``path`` (default: the one shipped with meltcast, fitted to
    the shipped HMX campaign). Loaded once per process and path."""
    from meltcast.resources import shipped_path

    p = Path(path) if path is not None else shipped_path(DEFAULT_SURROGATE)
    key = str(p.resolve())
    if key not in _LOADED:
        m = GPSurrogate.load(p)
        m.meta_.setdefault("path", str(p) if path is not None else f"shipped:{DEFAULT_SURROGATE}")
        _LOADED[key] = m
    return _LOADED[key]


def adaptive_blends(X, y, k: int, *, seed: int = 0, grid: int = 61, kappa: float = 2.0,
                    classes=HMX_CLASSES) -> np.ndarray:
    """``k`` new blends for a campaign: alternately where the surrogate is least certain (largest
    predictive std) and where the optimum is most likely (largest upper confidence bound
    ``mean + kappa std``, Srinivas et al., ICML 2010). The batch is chosen greedily with the
    "kriging believer" heuristic (Ginsbourger et al. 2010): each chosen blend joins the training
    set at its predicted mean, with the kernel fixed, so the next choice moves elsewhere."""
    from meltcast.simplex import SimplexMap

    if int(k) != k or k < 1:
        raise MeltcastError(f"adaptive runs {k!r} must be a whole number >= 1")
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    model = GPSurrogate(seed=seed, classes=classes).fit(X, y)
    theta = model.gp_.kernel_.theta
    cand = SimplexMap(names=[c.name for c in classes]).grid(grid)
    chosen = []
    for i in range(int(k)):
        mu, sd = model.predict(cand, return_std=True)
        score = sd if i % 2 == 0 else mu + kappa * sd
        j = int(np.argmax(score))
        chosen.append(cand[j])
        X = np.vstack([X, cand[j]])
        y = np.append(y, mu[j])
        model = GPSurrogate(transform=model.transform, prior=model.prior, noise_floor=model.noise_var_,
                            seed=seed, classes=classes).fit(X, y, theta=theta)
        cand = np.delete(cand, j, axis=0)
    return np.array(chosen)
