"""How far to trust a predicted Phi_m: the whole uncertainty, and where the model was validated.

Total uncertainty (one standard deviation, Phi_m units), what ``optimize`` and ``predict`` print
after ``+-``. Its parts are independent and combine in quadrature:

- the model's own predictive std: the GP surrogate's (it only knows the DEM runs it was fitted
  to, within the DEM's replicate scatter), or, for a calibrated model, the surrogate's plus the
  calibration's (its leave-one-out error for the parametric forms, its kriging std for ``gp``;
  :mod:`meltcast.models.calibration`);
- for the calibrated DEM bridge (``dem``, the default), its posterior std: the spread of the
  prediction over the posterior of the DEM parameters plus the model discrepancy
  (:mod:`meltcast.models.bridge`); the calibration has absorbed the level error;
- for an uncalibrated DEM surrogate, the **DEM fidelity error** of the level its campaign ran at
  (:data:`FIDELITY_ERROR`): size-compressed campaign scenes sit about 0.016 below less
  compressed, finer DEM (``benchmarks/results/fidelity.json``, README "Which fidelity, and its
  error bar"). That figure is a systematic offset between levels, taken here as one standard
  deviation. A calibration to measurements absorbs such a level error, so a calibrated model
  carries its calibration error instead.

An analytic model (CPM, Farr-Groot) has no error estimate: its total is reported as unknown
(``None`` in JSON), never as 0.

The optimisation objective is **not** built on this total: the lower confidence bound
``Phi_m - kappa * std`` uses the model's std alone, because a common level error moves every
blend alike and would not change which blend is best, only the mu_r quoted for it.

Validated region. A Phi_m model is trusted where it has data: the GP surrogate within the
convex hull of its DEM training blends, a calibrated model (and the calibrated DEM bridge, whose
discrepancy term was fitted there) within the convex hull of the measured blends. :func:`region_note` says in one line when a blend lies outside (by more than
:data:`REGION_TOLERANCE` in mass fraction).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FIDELITY_ERROR", "REGION_TOLERANCE", "total_uncertainty", "uncertainty_covers", "region_note",
           "hull_distance"]

#: DEM fidelity error (one std, Phi_m) of a campaign level against finer DEM: mean over G-1, G-5
#: and G-9 of (fine - level) from ``benchmarks/fidelity.py`` (benchmarks/results/fidelity.json, the
#: fine level at 50 MPa: campaign 0.0108, 0.0127, 0.0246; coarse 0.0090, 0.0181, 0.0339), rounded
#: as the README gives them. Levels not listed (fine, campaign-clumps) have no finer reference:
#: their error is unknown.
FIDELITY_ERROR = {"campaign": 0.016, "coarse": 0.020}
#: Distance (max over classes, mass fraction) beyond which a blend is outside a validated region.
REGION_TOLERANCE = 0.01


def _fidelity_of(model) -> str | None:
    meta = getattr(model, "meta_", None)
    return meta.get("fidelity") if isinstance(meta, dict) else None


def total_uncertainty(model, X) -> dict:
    """Parts and total of the uncertainty of ``model``'s Phi_m at blends ``X`` ``(n, k)``.

    Returns a dict of ``(n,)`` arrays: ``std`` (the model's predictive std), ``surrogate``
    (the uncalibrated base model's std), ``calibration`` (what a calibration adds; 0 without),
    ``fidelity`` (the DEM fidelity error counted; 0 where absorbed or not applicable) and
    ``total`` (NaN where the model has no error estimate); and ``mean``.
    """
    X = np.atleast_2d(np.asarray(X, float))
    mean, sd = model.predict(X, return_std=True)
    sd = np.asarray(sd, float)
    base = getattr(model, "base", None)
    zero = np.zeros_like(sd)
    if base is not None:  # calibrated: its std already holds the base's and the calibration's
        bsd = np.asarray(base.predict(X, return_std=True)[1], float)
        cal = np.sqrt(np.maximum(sd**2 - bsd**2, 0.0))
        return {"mean": mean, "std": sd, "surrogate": bsd, "calibration": cal, "fidelity": zero, "total": sd}
    f = FIDELITY_ERROR.get(_fidelity_of(model))
    if f is not None:
        return {"mean": mean, "std": sd, "surrogate": sd, "calibration": zero, "fidelity": np.full_like(sd, f),
                "total": np.hypot(sd, f)}
    total = sd if np.any(sd > 0) else np.full_like(sd, math.nan)
    return {"mean": mean, "std": sd, "surrogate": sd, "calibration": zero, "fidelity": zero, "total": total}


def uncertainty_covers(model) -> str:
    """What :func:`total_uncertainty`'s total covers for ``model``, in words (one line)."""
    base = getattr(model, "base", None)
    if base is not None:
        return (f"{base.name} model std and the calibration's error ({getattr(model, 'form_', '?')} form), "
                f"in quadrature; the DEM fidelity's level error is absorbed by the calibration")
    if getattr(model, "name", None) == "dem":
        readings = getattr(model, "labels", None)
        from meltcast.models.bridge import amplitude_posteriors

        below = getattr(model, "below_", None)
        averaged = amplitude_posteriors(model) is not None
        return ("the calibrated DEM bridge's posterior std: the DEM parameters' uncertainty (surface energy, "
                "friction) and the model discrepancy" + (" (its amplitude integrated out)" if averaged else "")
                + " left by the measurements"
                + (f" and the {below[1].size} censored ones (blends known to measure below a bound)"
                   if below is not None else "")
                + (f", over the readings of the size spreads ({' and '.join(readings)}, averaged)" if readings else ""))
    fid = _fidelity_of(model)
    if fid in FIDELITY_ERROR:
        return (f"surrogate std and the DEM fidelity error +-{FIDELITY_ERROR[fid]:g} ({fid} level against "
                f"finer DEM), in quadrature")
    if fid is not None:
        return f"surrogate std only (the {fid} level's fidelity error is not known)"
    return f"no error estimate: {model.name} is an analytic model"


def hull_distance(x, P) -> float:
    """Distance (max over components) from point ``x`` to the convex hull of the rows of ``P``."""
    from scipy.optimize import nnls

    x = np.asarray(x, float)
    P = np.atleast_2d(np.asarray(P, float))
    # min ||P^T w - x|| over w >= 0 with sum(w) = 1, the sum held by a heavily weighted row
    big = 1e3
    A = np.vstack([P.T, np.full(P.shape[0], big)])
    w, _ = nnls(A, np.append(x, big))
    w = w / w.sum() if w.sum() > 0 else np.full(P.shape[0], 1.0 / P.shape[0])
    return float(np.max(np.abs(P.T @ w - x)))


def validated_region(model) -> tuple[np.ndarray, str] | None:
    """``(blends, what they are)`` spanning where ``model`` was validated, or None (analytic)."""
    if getattr(model, "base", None) is not None and getattr(model, "X_", None) is not None:
        return np.asarray(model.X_, float), f"{len(model.X_)} calibration measurement(s)"
    if getattr(model, "name", None) == "dem" and getattr(model, "X_", None) is not None:
        # the DEM physics holds everywhere; its discrepancy term was fitted at the measured blends only
        return np.asarray(model.X_, float), f"{len(model.X_)} measured blends the DEM bridge was calibrated on"
    X = getattr(model, "X_train_", None)
    if X is not None:
        return np.asarray(X, float), f"{len(np.unique(np.round(X, 6), axis=0))} DEM training blends of the surrogate"
    return None


def region_note(model, x) -> str | None:
    """One line where blend ``x`` lies outside ``model``'s validated region, else None."""
    reg = validated_region(model)
    if reg is None:
        return None
    P, what = reg
    d = hull_distance(x, P)
    if d <= REGION_TOLERANCE:
        return None
    return (f"outside the validated region: {d:.3f} (mass fraction) from the convex hull of the {what}; "
            f"the prediction there is an extrapolation")
