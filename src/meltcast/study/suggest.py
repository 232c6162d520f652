"""The next blends to measure: a batch of expected-improvement suggestions under the calibrated model.

Lab measurements are the scarce resource. Given the measured blends, the model calibrated to
them gives a mean and a std of Phi_m at every blend; :func:`suggest` proposes the ``n`` blends
whose measurement is expected to improve the objective most.

Criterion (documented choice): **expected improvement** (Jones, Schonlau & Welch, J. Global
Optim. 13 (1998) 455) of the objective over the best measured blend,
``EI(x) = E[max(0, f(Phi_m(x)) - f_best)]`` with ``Phi_m(x) ~ N(mean, std^2)`` of the calibrated
model and ``f`` the objective: ``f = Phi_m`` for ``packing``; ``f = -mu_r`` at the given solids
content and shear rate for ``viscosity`` (a blend that cannot flow counts as no improvement).
Both objectives increase with Phi_m, so the improvement starts at one ``Phi*`` per blend (found
by bisection) and the expectation is a 48-point Gauss-Legendre quadrature of the smooth part
above it (a rule over the whole line would straddle the kink of ``max``; for ``packing`` this
matches the closed form to 1e-9, a test). ``expected_gain`` is in the objective's
units: Phi_m for packing, mu_r for viscosity.

Batch (so that the suggestions spread out instead of clustering at one peak): the **kriging
believer** (Ginsbourger, Le Riche & Carraro, in *Computational Intelligence in Expensive
Optimization Problems*, Springer 2010): after each pick the model is refitted as if that blend
had been measured at its predicted mean, which shrinks the std around it and so its neighbours'
EI; then the next pick. Refitting needs a model that can be refitted to measurements: the DEM
bridge (:class:`~meltcast.models.bridge.BridgeCalibration`: its Kennedy-O'Hagan posterior is
refitted on the user's measurements) or a :class:`~meltcast.models.calibration.CalibratedModel`.
Candidates: the feasible blends of a simplex grid (:meth:`meltcast.simplex.SimplexMap.grid`) at
least ``min_sep`` (mass fraction, max norm) from every measured and every picked blend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from meltcast.errors import MeltcastError

__all__ = ["Suggestion", "suggest", "expected_improvement", "calibrated_for_suggest"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(48)
_Z_TOP = 10.0  # standard deviations: the normal density beyond is below 1e-22


@dataclass(frozen=True)
class Suggestion:
    blend: dict
    phi_m: float
    std: float
    expected_gain: float

    def to_dict(self) -> dict:
        return {"blend": self.blend, "phi_m": self.phi_m, "std": self.std, "expected_gain": self.expected_gain}


def expected_improvement(mean, std, f, best: float) -> np.ndarray:
    """``E[max(0, f(Phi) - best)]`` for ``Phi ~ N(mean, std^2)`` (vectorised over ``n`` blends);
    ``f`` maps an ``(n, q)`` array of Phi_m (row ``i`` for blend ``i``) to objective values,
    non-decreasing in Phi_m (``-inf`` where not allowed)."""
    mean = np.asarray(mean, float)
    std = np.maximum(np.asarray(std, float), 1e-12)
    lo, hi = np.full(mean.shape, -_Z_TOP), np.full(mean.shape, _Z_TOP)

    def g(z):  # improvement at standardised z, (n,) -> (n,)
        v = f(np.clip(mean + std * z, 1e-6, 1.0 - 1e-9)[:, None])[:, 0]
        return np.where(np.isfinite(v), v - best, -np.inf)

    below = g(lo) <= 0.0
    for _ in range(60):  # bisection for the start of the improvement, where it lies inside
        mid = 0.5 * (lo + hi)
        up = g(mid) > 0.0
        hi = np.where(below & up, mid, hi)
        lo = np.where(below & ~up, mid, lo)
    z0 = np.where(below, hi, -_Z_TOP)
    z = z0[:, None] + (0.5 * (_GL_X[None, :] + 1.0)) * (_Z_TOP - z0)[:, None]  # (n, 48) nodes
    v = f(np.clip(mean[:, None] + std[:, None] * z, 1e-6, 1.0 - 1e-9))
    gain = np.where(np.isfinite(v), np.maximum(v - best, 0.0), 0.0)
    dens = np.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)
    out = (gain * dens) @ _GL_W * 0.5 * (_Z_TOP - z0)
    return np.where(g(np.full(mean.shape, _Z_TOP)) > 0.0, out, 0.0)


def calibrated_for_suggest(model, X, y, source: str = ""):
    """The model to suggest with: the DEM bridge refitted to ``(X, y)`` (its posterior becomes
    the user's), a calibrated model as given, any other model calibrated to ``(X, y)``."""
    from meltcast.models.bridge import BridgeCalibration, BridgeMixture
    from meltcast.models.calibration import CalibratedModel

    if isinstance(model, (BridgeCalibration, BridgeMixture)):
        return _refit(model, X, y, source)
    if isinstance(model, CalibratedModel):
        return model
    return CalibratedModel(model).fit(X, y, source=source)


def _refit(model, X, y, source=""):
    from meltcast.models.bridge import BridgeCalibration, BridgeMixture
    from meltcast.models.calibration import CalibratedModel

    if isinstance(model, (BridgeCalibration, BridgeMixture)):  # its censored measurements stay with it
        return model.refit(X, y, source=source, below=model.below_, below_source=model.below_source_)
    if isinstance(model, CalibratedModel):
        return CalibratedModel(model.base, form=model.form, noise=model.noise).fit(X, y, source=source)
    raise MeltcastError(f"the {model.name} model cannot be refitted to measurements")


def suggest(model, X, y, *, n: int = 3, objective: str = "packing", solids: float | None = None,
            shear: float = 10.0, convention: str = "mass", viscosity_model: str | None = None,
            rho_m: float | None = None, bounds=None, grid: int = 41, min_sep: float = 0.02) -> list[Suggestion]:
    """``n`` blends to measure next (module docstring), best first. ``model`` is refitted to the
    measurements ``X (m, k)`` (mass fractions), ``y (m,)`` (Phi_m) by
    :func:`calibrated_for_suggest`."""
    from meltcast.materials import DNAN
    from meltcast.rheology import relative_viscosity
    from meltcast.simplex import SimplexMap

    if not (isinstance(n, int) and n >= 1):
        raise MeltcastError(f"-n {n!r} must be a whole number >= 1")
    if objective not in ("packing", "viscosity"):
        raise MeltcastError(f"unknown objective {objective!r}; expected packing or viscosity")
    X = np.atleast_2d(np.asarray(X, float))
    y = np.asarray(y, float).ravel()
    names = [c.name for c in model.classes]
    inv_rho = 1.0 / np.array([c.density for c in model.classes])
    rho_m = DNAN.density if rho_m is None else float(rho_m)
    if objective == "viscosity":
        if solids is None:
            raise MeltcastError("--objective viscosity needs --solids (the solids mass fraction)")

        def f_at(Xb):
            rho_p = 1.0 / (np.atleast_2d(Xb) @ inv_rho)

            def f(phi):
                w = np.full_like(phi, solids)
                mu = relative_viscosity(w, phi, np.full_like(phi, shear), model=viscosity_model or "paper",
                                        convention=convention, rho_p=np.broadcast_to(rho_p[:, None], phi.shape),
                                        rho_m=rho_m)
                return np.where(np.isfinite(mu), -mu, -np.inf)
            return f
    else:
        def f_at(Xb):
            return lambda phi: phi
    best = float(np.max(f_at(X)(y[:, None])))
    if not math.isfinite(best):
        raise MeltcastError(f"no measured blend can carry {solids:g} solids: every measured Phi_m is below it, so "
                            f"there is nothing to improve on in viscosity; use --objective packing")
    lo = [(bounds or {}).get(k, (0.0, 1.0))[0] for k in names]
    hi = [(bounds or {}).get(k, (0.0, 1.0))[1] for k in names]
    G = SimplexMap(lo, hi, names).grid(grid)
    cur = calibrated_for_suggest(model, X, y)
    Xs, ys = X.copy(), y.copy()
    out: list[Suggestion] = []
    taken = X.copy()
    for _ in range(n):
        far = np.all(np.max(np.abs(G[:, None, :] - taken[None, :, :]), axis=2) >= min_sep, axis=1)
        C = G[far]
        if C.shape[0] == 0:
            break
        m, s = cur.predict(C, return_std=True)
        ei = expected_improvement(m, s, f_at(C), best)
        j = int(np.argmax(ei - 1e-12 * np.arange(ei.size)))  # ties: the first grid point
        x = C[j]
        out.append(Suggestion({k: float(v) for k, v in zip(names, x)}, float(m[j]), float(s[j]), float(ei[j])))
        taken = np.vstack([taken, x])
        Xs, ys = np.vstack([Xs, x]), np.append(ys, m[j])
        cur = _refit(cur, Xs, ys)  # the kriging believer: as if measured at its mean
    return out
