"""The scale bridge: de Larrard's CPM at the true sizes, with residual packing densities and
binary interactions that the DEM decides, calibrated to measured tapped densities by a Bayesian
method.

Why this bridge
---------------
A DEM scene of a whole HMX blend at its true size ratios (S-3/S-1 = 42, S-1's tail a decade
finer still) holds ~30,000 fines per coarse particle; a size-compressed scene cannot see fines
filling voids at all (below a ratio of ~6.5 no sphere passes the window between touching larger
ones). The CPM handles the size ratios as de Larrard built it: binary interaction functions
fitted to binary packings at true sizes (his were aggregates; ours are binary DEM pours of two
sizes, which a desktop DEM can afford up to a ratio of ~10). What the CPM cannot know is how
densely each size packs on its own once friction and cohesion act; that is the residual packing
density ``beta`` of every size bin, and a monosized DEM bed answers it at any size, because a bin
of diameter ``d`` differs from another only by its Bond number (:mod:`meltcast.campaign.calibrate`).

Forward model (units: sizes in um, surface energy in J/m^2, densities kg/m^3; packing densities
are solid volume fractions, blends mass fractions of the solids)::

    Bo(d)    = 9 gamma / (2 rho g d^2)          JKR pull-off of two equal spheres over weight
    phi_b    = phi_DEM(Bo(d_b), mu)             emulated monosized pour, bin b of any class
    beta_b   = phi_b (1 + K) / K                 so that the bin alone packs at phi_b
    Phi_m(x) = CPM(x; d_b, beta_b, K; I)         meltcast.models.cpm, true sizes

``I`` is the pairs' interaction (:class:`meltcast.models.interaction.BinaryInteraction`): the
shipped bridge takes de Larrard's functions corrected to binary DEM pours at the true size
ratios (they underrate void filling from a ratio of 3.5 up), a file saved without one (before
2026-12-20) de Larrard's functions unchanged.

``phi_DEM`` is a Gaussian process over ``(log10(1 + Bo), mu)`` fitted to the DEM runs
(:class:`MonoResponse`); beyond the largest Bond number run it is held at that run's value (the
cohesive plateau seen in docs/validation.md; an extrapolation, stated as such). ``K`` is the
compaction index of the protocol (default 4.75, de Larrard's for vibration without load, the
study's tapping).

Calibration (Kennedy & O'Hagan, J. R. Stat. Soc. B 63 (2001) 425)
------------------------------------------------------------------
``y_i = Phi_m(x_i; theta) + delta(x_i) + eps_i`` with ``theta = (log10 gamma, mu)``, a
model discrepancy ``delta ~ GP(b, s^2 k(x, x'))`` (Matern 5/2 over the mass fractions, length
scale ``ell``; an unknown constant ``b ~ N(0, sigma_b^2)``) and measurement noise
``eps ~ N(0, sigma_m^2)``. Integrating ``b`` and ``delta`` out, ``y | theta`` is Gaussian with
covariance ``sigma_b^2 11' + s^2 K + sigma_m^2 I``; the posterior of ``theta`` is evaluated on
a grid (uniform prior in ``log10 gamma`` and ``mu`` over the ranges given), which is exact for
two parameters and needs no sampler tuning. A prediction is the posterior mixture over the grid
of the discrepancy-corrected model (mean and variance by the law of total variance), so the
parameters' uncertainty carries into every std that ``predict`` and ``optimize`` print.
Hyperparameters ``sigma_b, ell`` are fixed (three measurements cannot estimate them); their
values are in :class:`DiscrepancyPrior` with the reasons. The amplitude ``s`` is chosen by a
leave-one-out rule there, or integrated out over a ladder of values by evidence
(:class:`AmplitudeAverage`, what ``meltcast calibrate`` does by default).

Censored measurements
---------------------
A measurement known only as a bound (``y_j < u_j``: "G-5 gave the highest Phi_m of the nine"
says each of the other six measured below G-5's 0.8293) is an inequality observation. Given the
measured values and ``theta``, the censored blends' measured values ``v = f(x_b) + eps`` are jointly
Gaussian, ``N(m_b(theta), S)``; the bound makes them a truncated Gaussian (Da Veiga & Marrel,
Ann. Fac. Sci. Toulouse 21 (2012) 529). Its probability ``P(theta) = P(v < u)`` multiplies the
grid weight of ``theta`` (and the evidence), and since ``f(x) | v`` is Gaussian with a mean linear
in ``v``, the prediction at any blend follows exactly from the truncated ``v``'s first two
moments: ``E f(x) = m_x + B (E v - m_b)``, ``Var f(x) = Sigma_xx - B Sigma_bx + B Cov(v) B'`` with
``B = Sigma_xb S^-1``. ``P``, ``E v`` and ``Cov v`` come from seeded joint draws of ``v`` (the same
draws at every grid point: common random numbers), :data:`BridgeCalibration.CENSORED_DRAWS` of
them; a joint draw of ``f`` takes a kept draw of ``v`` and the Gaussian around it, so ``sample``
is exact up to that representation.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from meltcast.errors import DataError, MeltcastError
from meltcast.paths import load_json, save_json
from meltcast.materials import HMX_CLASSES
from meltcast.models.base import PhiModel, _class_grid
from meltcast.models.cpm import CompactionIndex, cpm_packing_density_many
from meltcast.models.interaction import BinaryInteraction

__all__ = ["bond_number", "MonoResponse", "BridgeModel", "DiscrepancyPrior", "BridgeCalibration",
           "BridgeMixture", "AmplitudeAverage", "amplitude_posteriors", "load_bridge", "FORMAT", "MIXTURE_FORMAT", "HMX_LN_PRIOR"]

G = 9.81
FORMAT = "meltcast-dem-bridge/1"
MIXTURE_FORMAT = "meltcast-dem-bridge-mixture/1"

#: Prior probability of the ln reading of the study's HMX spreads (``calibrate --ln-prior``): odds
#: of 3:1 for log10, because the paper's mu values read as log10 come near its d50 values and
#: read as ln are 10-45 times off (docs/validation.md, "The base of the spreads, weighed").
HMX_LN_PRIOR = 0.25


def bond_number(d_um, surface_energy: float, density: float) -> np.ndarray:
    """JKR pull-off over weight of two equal spheres of diameter ``d_um`` (um):
    ``9 gamma / (2 rho g d^2)`` (same law as :func:`meltcast.dem.pack.adhesion`)."""
    d = np.asarray(d_um, float) * 1e-6
    return 9.0 * surface_energy / (2.0 * density * G * d * d)


class MonoResponse:
    """Emulator of the DEM's monosized poured packing ``phi(Bo, mu)``: a GP over
    ``z = (log10(1 + Bo), mu)`` (constant x anisotropic RBF + white noise), fitted to calibration
    runs (rows with ``bond``, ``friction``, ``phi_core``).

    The hyperparameters are fitted by scikit-learn (maximum marginal likelihood, 5 starts) when
    ``theta`` is not given; a saved response (``theta`` given, as every ``optimize`` loads it) is
    conditioned and evaluated in numpy alone, the same equations as scikit-learn's
    ``GaussianProcessRegressor`` (Rasmussen & Williams 2006, Algorithm 2.1, jitter 1e-10 on the
    diagonal), so that loading a model does not import scikit-learn (a second of ``optimize``)."""

    #: jitter on the training covariance's diagonal, as scikit-learn's ``alpha`` default
    JITTER = 1e-10

    def __init__(self, rows: Sequence[dict], theta=None, kernel: str | None = None):
        rows = list(rows)
        if len(rows) < 3:
            raise DataError(f"the DEM response needs >= 3 runs, got {len(rows)}")
        self.rows = [{"bond": float(r["bond"]), "friction": float(r["friction"]), "phi_core": float(r["phi_core"])}
                     for r in rows]
        Z = np.array([[math.log10(1.0 + r["bond"]), r["friction"]] for r in self.rows])
        y = np.array([r["phi_core"] for r in self.rows])
        if not np.all(np.isfinite(y)) or np.any((y <= 0) | (y >= 1)):
            raise DataError("every DEM packing fraction of the response must lie in (0, 1)")
        self.z_max = Z.max(axis=0)
        self.z_min = Z.min(axis=0)
        self.mean_ = float(y.mean())
        if theta is None:
            theta, kernel = self._fit_theta(Z, y - self.mean_)
        theta = np.asarray(theta, float)
        if theta.shape != (4,) or not np.all(np.isfinite(theta)):
            raise DataError(f"the DEM response's theta must be 4 finite numbers, got {theta.tolist()!r}")
        self.theta_ = theta
        self.kernel_str_ = kernel if kernel is not None else self._describe(theta)
        self.signal_var_, self.noise_var_ = float(np.exp(theta[0])), float(np.exp(theta[3]))
        self.length_scale_ = np.exp(theta[1:3])
        self.Z_ = Z
        K = self._k(Z, Z) + (self.noise_var_ + self.JITTER) * np.eye(len(Z))
        self.L_ = np.linalg.cholesky(K)
        self.alpha_ = self._solve_lower_t(self._solve_lower(y - self.mean_))

    @staticmethod
    def _fit_theta(Z, y):
        """Hyperparameters by scikit-learn's maximum marginal likelihood (the only use of it here)."""
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        k = (ConstantKernel(1e-3, (1e-6, 1.0)) * RBF([1.0, 0.3], ((0.2, 20.0), (0.05, 10.0)))
             + WhiteKernel(1e-5, (1e-7, 1e-3)))
        gp = GaussianProcessRegressor(k, optimizer="fmin_l_bfgs_b", n_restarts_optimizer=4, random_state=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(Z, y)
        return gp.kernel_.theta, str(gp.kernel_)

    @staticmethod
    def _describe(theta) -> str:
        c, l0, l1, w = np.exp(np.asarray(theta, float))
        return f"{math.sqrt(c):.3g}**2 * RBF(length_scale=[{l0:.3g}, {l1:.3g}]) + WhiteKernel(noise_level={w:.3g})"

    def _k(self, A, B) -> np.ndarray:
        """The signal part of the kernel (constant x anisotropic RBF) between rows of A and B."""
        d = (A[:, None, :] - B[None, :, :]) / self.length_scale_
        return self.signal_var_ * np.exp(-0.5 * np.einsum("ijk,ijk->ij", d, d))

    def _solve_lower(self, b):
        from scipy.linalg import solve_triangular

        return solve_triangular(self.L_, b, lower=True)

    def _solve_lower_t(self, b):
        from scipy.linalg import solve_triangular

        return solve_triangular(self.L_, b, lower=True, trans="T")

    def predict(self, bond, friction, return_std: bool = False):
        """Mean (and latent std) of the poured monosized packing at Bond numbers ``bond`` and
        friction ``friction`` (broadcast). Bond numbers beyond the runs' range are held at its
        end (the plateau), frictions clipped to the runs' range."""
        b = np.asarray(bond, float)
        m = np.broadcast_to(np.asarray(friction, float), b.shape)
        z0 = np.clip(np.log10(1.0 + b), self.z_min[0], self.z_max[0])
        z1 = np.clip(m, self.z_min[1], self.z_max[1])
        Z = np.stack([z0.ravel(), z1.ravel()], axis=1)
        Ks = self._k(Z, self.Z_)
        mu = Ks @ self.alpha_
        if not return_std:
            return (self.mean_ + mu).reshape(b.shape)
        V = self._solve_lower(Ks.T)
        # latent: the prior's signal variance less what the runs explain (no white noise)
        sd = np.sqrt(np.maximum(self.signal_var_ - np.einsum("ij,ij->j", V, V), 0.0))
        return (self.mean_ + mu).reshape(b.shape), sd.reshape(b.shape)

    def to_dict(self) -> dict:
        return {"rows": self.rows, "theta": self.theta_.tolist(), "kernel": self.kernel_str_}

    @classmethod
    def from_dict(cls, d: dict) -> "MonoResponse":
        return cls(d["rows"], theta=d["theta"], kernel=d.get("kernel"))


@dataclass(frozen=True)
class BridgeModel(PhiModel):
    """Phi_m at parameters ``(surface_energy, friction)``: the CPM over every class's size bins
    with each bin's residual packing from the DEM response (module docstring)."""

    response: MonoResponse = None  # type: ignore[assignment]
    surface_energy: float = 1e-3
    friction: float = 0.3
    K: float = CompactionIndex.VIBRATION
    classes: tuple = HMX_CLASSES
    n_bins: int = 15
    span: float = 2.5
    interaction: BinaryInteraction = field(default_factory=BinaryInteraction)
    name: str = field(default="dem", init=False)

    def __post_init__(self):
        if self.response is None:
            raise MeltcastError("BridgeModel needs a DEM response (MonoResponse)")
        if not self.surface_energy >= 0 or not self.K > 0:
            raise MeltcastError(f"surface energy {self.surface_energy!r} J/m^2 must be >= 0 and K {self.K!r} > 0")

    def predict(self, X, return_std: bool = False):
        X = self._check_X(X)
        phi = BridgeGrid(self.response, self.classes, self.K, self.n_bins, self.span, self.interaction).predict(
            self._mass_to_volume(X), [self.surface_energy], [self.friction])[:, 0]
        return (phi, np.zeros_like(phi)) if return_std else phi

    def describe(self) -> dict:
        return {"name": self.name, "surface_energy": self.surface_energy, "friction": self.friction, "K": self.K,
                "n_bins": self.n_bins, "span": self.span, "interaction": self.interaction.describe()}


class BridgeGrid:
    """The CPM's bins of the classes, evaluated at many parameter pairs at once."""

    def __init__(self, response: MonoResponse, classes, K: float, n_bins: int = 15, span: float = 2.5,
                 interaction: BinaryInteraction | None = None):
        self.response, self.K = response, float(K)
        self.interaction = interaction if interaction is not None else BinaryInteraction()
        self.d, owner, self.W = _class_grid(classes, n_bins, span)
        self.rho = np.array([c.density for c in classes])[owner]

    def bonds(self, gammas) -> np.ndarray:
        """(p, m) Bond number of every bin at each of the ``p`` surface energies (J/m^2)."""
        g = np.asarray(gammas, float)[:, None]
        return 9.0 * g / (2.0 * self.rho[None, :] * G * (self.d[None, :] * 1e-6) ** 2)

    def betas(self, gammas, frictions) -> np.ndarray:
        """(p, m) residual packing of every bin at each of the ``p`` parameter pairs."""
        return self.betas_at(self.bonds(gammas), frictions)

    def betas_at(self, bonds, frictions) -> np.ndarray:
        """(p, m) residual packing of the bins at Bond numbers ``bonds`` (p, m) and ``p``
        frictions: the DEM response's monosized packing, ``beta = phi (1 + K) / K``. (A
        size-compressed scene gives its bins the Bond numbers of their true sizes, not of ``d``.)"""
        bo = np.atleast_2d(np.asarray(bonds, float))
        mu = np.broadcast_to(np.asarray(frictions, float).reshape(-1)[:, None], bo.shape)
        phi = self.response.predict(bo, mu)
        return np.clip(phi, 0.05, 0.95) * (1.0 + self.K) / self.K

    def prepare(self, gammas, frictions) -> tuple[np.ndarray, np.ndarray]:
        """``(betas (p, m), matrices (p, m, m))`` at ``p`` parameter pairs, for :meth:`predict`
        (the matrices with the bridge's :class:`BinaryInteraction`)."""
        B = self.betas(gammas, frictions)
        return B, self.interaction.matrices(self.d, B, self.bonds(gammas))

    def predict(self, V: np.ndarray, gammas=None, frictions=None, prepared=None) -> np.ndarray:
        """(n, p) Phi_m of ``n`` blends (solid *volume* fractions per class) at ``p`` pairs
        (or at the pairs of ``prepared``, from :meth:`prepare`)."""
        B, Ms = prepared if prepared is not None else self.prepare(gammas, frictions)
        y = np.atleast_2d(V) @ self.W
        step = max(1, 8192 // max(B.shape[0], 1))  # blocks of blends small enough to stay in cache
        return np.concatenate([cpm_packing_density_many(y[i : i + step], B, Ms, self.K)
                               for i in range(0, y.shape[0], step)], axis=0)


@dataclass(frozen=True)
class DiscrepancyPrior:
    """Fixed hyperparameters of the calibration (module docstring), with their reasons.

    - ``bias_std`` 0.05: the CPM moved the shipped campaign by -0.043 to -0.054 from the DEM at
      the same sizes; a constant offset of that size between any packing model and a tapped
      measurement is expected, and is left to the data.
    - ``gp_std``, ``length_scale`` 0.3 (mass fraction): the shape error allowed beyond the offset,
      smooth on the scale that separates the reference blends (0.1 to 0.28). ``gp_std`` is chosen
      at fit time from :data:`GP_STDS` as the smallest whose leave-one-out standardised errors
      have an RMS of at most 1 (the predictive std is then honest on the measurements: Bachoc,
      Comput. Stat. Data Anal. 66 (2013) 55, the criterion the ``gp`` calibration form uses
      too); a number given instead is used as is. ``meltcast calibrate`` (since 2026-12-24,
      ``--discrepancy average``) instead integrates the amplitude out: one calibration per value
      of :data:`GP_STDS` (a near-geometric ladder, so equal prior weights are close to a
      log-uniform prior between 0.005 and 0.08), averaged by their evidence
      (:class:`AmplitudeAverage`); with three measurements a chosen amplitude is a noisy plug-in,
      and in the leave-one-out, where it is chosen again on two, noisier still.
    - ``noise_std`` 0.005: repeatability of a tapped density
      (:data:`meltcast.models.calibration.MEASUREMENT_STD`).
    - ranges: ``log10 gamma`` in [-6, -1.3] (1e-6 to 0.05 J/m^2: from powders whose asperities
      cut JKR's smooth-sphere adhesion a thousandfold up to HMX's estimated surface energy,
      0.043); ``mu`` in [0.1, 0.7].
    """

    bias_std: float = 0.05
    gp_std: float | str = "auto"
    length_scale: float = 0.3
    noise_std: float = 0.005
    log_gamma: tuple = (-6.0, -1.3, 48)
    friction: tuple = (0.1, 0.7, 13)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        lg = np.linspace(*self.log_gamma[:2], int(self.log_gamma[2]))
        mu = np.linspace(*self.friction[:2], int(self.friction[2]))
        LG, MU = np.meshgrid(lg, mu, indexing="ij")
        return LG.ravel(), MU.ravel()


#: Candidate discrepancy amplitudes (Phi_m units) for ``DiscrepancyPrior(gp_std="auto")``.
GP_STDS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08)


def _resample(w: np.ndarray, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Systematic resampling of weights ``w`` into at most ``q`` points: the grid indices and
    their weights (counts over ``q``), deterministic (offsets at the middle of each stratum)."""
    cdf = np.cumsum(w / w.sum())
    pos = (np.arange(q) + 0.5) / q
    idx = np.minimum(np.searchsorted(cdf, pos), w.size - 1)
    u, counts = np.unique(idx, return_counts=True)
    return u, counts / q


def _psd_root(C: np.ndarray) -> np.ndarray:
    """A square root ``R`` of a covariance (``R R' = C``) that tolerates a singular one (from its
    eigendecomposition, negative round-off clipped)."""
    vals, vecs = np.linalg.eigh(C)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


def _below_all(E: np.ndarray, slack: np.ndarray) -> np.ndarray:
    """``(g, D)`` booleans: draw ``d`` of ``E (D, m)`` lies below ``slack[g]`` in every column
    (a column at a time over contiguous rows: much faster than ``np.all`` over a short axis)."""
    Ec = np.ascontiguousarray(E.T)
    ok = Ec[0][None, :] < slack[:, :1]
    for j in range(1, Ec.shape[0]):
        ok &= Ec[j][None, :] < slack[:, j : j + 1]
    return ok


def _matern52(A: np.ndarray, B: np.ndarray, ell: float) -> np.ndarray:
    r = np.sqrt(np.maximum(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1), 0.0)) / ell
    return (1.0 + math.sqrt(5) * r + 5.0 / 3.0 * r * r) * np.exp(-math.sqrt(5) * r)


def _grid_summary(lg: np.ndarray, mu: np.ndarray, w: np.ndarray) -> dict:
    """Mean, std and correlation of ``log10 gamma`` and ``mu`` under grid weights ``w``; the MAP
    point; the effective number of grid points."""
    m1, m2 = float(w @ lg), float(w @ mu)
    s1 = math.sqrt(max(float(w @ (lg - m1) ** 2), 0.0))
    s2 = math.sqrt(max(float(w @ (mu - m2) ** 2), 0.0))
    c = float(w @ ((lg - m1) * (mu - m2))) / (s1 * s2) if s1 > 0 and s2 > 0 else 0.0
    j = int(np.argmax(w))
    return {"params": {"log10_surface_energy": m1, "surface_energy": 10.0**m1, "friction": m2},
            "std": {"log10_surface_energy": s1, "friction": s2},
            "correlation": c,
            "map": {"log10_surface_energy": float(lg[j]), "friction": float(mu[j])},
            "effective_points": float(1.0 / (w @ w))}


class BridgeCalibration(PhiModel):
    """The calibrated bridge (module docstring): posterior over ``(log10 gamma, mu)`` on a grid,
    predictions as the posterior mixture of the discrepancy-corrected CPM. A :class:`PhiModel`
    (name ``dem``): ``predict(X, return_std=True)`` gives the mean and the total std (parameters,
    discrepancy; not the measurement noise of a new measurement)."""

    name = "dem"
    #: grid points carried into predictions: a deterministic systematic resample of the whole
    #: posterior (Kitagawa 1996), so that a broad posterior is represented, not only its top
    MAX_POINTS = 48
    #: joint draws of the censored measurements per fit, and their seed (module docstring)
    CENSORED_DRAWS = 16384
    CENSORED_SEED = 0

    def __init__(self, response: MonoResponse, *, K: float = CompactionIndex.VIBRATION,
                 prior: DiscrepancyPrior = DiscrepancyPrior(), classes=HMX_CLASSES, n_bins: int = 15,
                 span: float = 2.5, interaction: BinaryInteraction | None = None):
        if not (isinstance(K, (int, float)) and math.isfinite(K) and K > 0):
            raise MeltcastError(f"compaction index K = {K!r} must be a finite number > 0")
        self.response, self.K, self.prior = response, float(K), prior
        self.classes, self.n_bins, self.span = tuple(classes), int(n_bins), float(span)
        self.interaction = interaction if interaction is not None else BinaryInteraction()
        self.grid = BridgeGrid(response, self.classes, self.K, self.n_bins, self.span, self.interaction)
        self.lg, self.mu = prior.grid()
        self._prepared = self.grid.prepare(10.0**self.lg, self.mu)  # every grid point's CPM, once
        #: the prior in use: ``prior`` with ``gp_std`` resolved ("auto": chosen by :meth:`fit`)
        self._p = prior if prior.gp_std != "auto" else replace(prior, gp_std=0.01)
        self.meta_: dict = {}

    @property
    def gp_std_(self) -> float:
        """The discrepancy GP's amplitude in use (Phi_m units): the prior's, or the one
        :meth:`fit` chose where the prior says "auto"."""
        return self._p.gp_std

    def _at(self, idx):
        B, Ms = self._prepared
        return B[idx], Ms[idx]

    # -- fitting -----------------------------------------------------------------------------
    def _cov(self, X: np.ndarray) -> np.ndarray:
        p = self._p
        return (p.bias_std**2 + p.gp_std**2 * _matern52(X, X, p.length_scale)
                + p.noise_std**2 * np.eye(X.shape[0]))

    def _whitened(self, X, y, H):
        """The residuals ``y - H`` (H (n, p): the model at the measured blends over the grid)
        whitened by the Cholesky factor ``L`` of their covariance: ``(A, L, C, R)``."""
        R = y[:, None] - H
        C = self._cov(X)
        L = np.linalg.cholesky(C)
        return np.linalg.solve(L, R), L, C, R

    def _posterior(self, X, y, H):
        """Log weights over the grid; H (n, p): the model at the measured blends."""
        A, L, C, R = self._whitened(X, y, H)
        logw = -0.5 * (A * A).sum(axis=0)
        logw -= logw.max()
        w = np.exp(logw)
        return w / w.sum(), np.linalg.solve(C, R)

    def _check_below(self, below):
        """``below`` as ``(Xb (m, k) mass fractions, ub (m,) bounds)`` checked, or None."""
        if below is None:
            return None
        Xb, ub = below
        Xb = self._check_X(Xb)
        ub = np.asarray(ub, float).ravel()
        if ub.size != Xb.shape[0] or ub.size < 1:
            raise DataError(f"need one bound per censored blend, got {Xb.shape[0]} blends and {ub.size} bounds")
        if not np.all(np.isfinite(ub) & (ub > 0) & (ub < 1)):
            raise DataError(f"censored bounds {ub.tolist()} must lie in (0, 1)")
        return Xb.copy(), ub.copy()

    def fit(self, X, y, source: str = "", below=None, below_source: str = "") -> "BridgeCalibration":
        """Posterior from measured Phi_m ``y (n,)`` at mass fractions ``X (n, k)`` (n >= 1), and
        optionally censored measurements ``below = (Xb (m, k), ub (m,))``: blends known to have
        measured below ``ub`` (module docstring). The discrepancy amplitude ("auto") is chosen
        on the measured values alone."""
        X = self._check_X(X)
        y = np.asarray(y, float).ravel()
        if y.size != X.shape[0] or y.size < 1:
            raise DataError(f"need one measured Phi_m per blend, got {X.shape[0]} blends and {y.size} values")
        below = self._check_below(below)
        self.X_, self.y_ = X.copy(), y.copy()
        self.below_, self.below_source_ = None, ""  # the amplitude is chosen without the bounds
        self.H_ = self.grid.predict(self._mass_to_volume(X), prepared=self._prepared)
        self.gp_std_table_ = []
        if self.prior.gp_std == "auto":
            chosen = GP_STDS[-1]
            for g in GP_STDS if y.size >= 2 else ():
                self._p = replace(self.prior, gp_std=g)
                z = self._loo_z()
                self.gp_std_table_.append({"gp_std": g, "loo_z_rms": z})
                if z <= 1.0:
                    chosen = g
                    break
            self._p = replace(self.prior, gp_std=chosen if y.size >= 2 else 0.01)
        self.below_, self.below_source_ = below, str(below_source) if below is not None else ""
        self.w_, self.alpha_, self.keep_, self.keep_w_, self.cond_, self.log_p_below_ = self._carry(
            X, y, self.H_, below)
        self.source_ = str(source)
        return self

    def refit(self, X, y, source: str = "", below=None, below_source: str = "") -> "BridgeCalibration":
        """A new calibration with every setting of this one (response, K, prior, classes, bins,
        interaction) fitted to ``X``, ``y`` (and ``below``, none unless given); this one is left
        as it was. The grid and its prepared CPM depend on the settings alone, so they are
        shared, not rebuilt."""
        new = copy.copy(self)
        new.meta_ = {}
        return new.fit(X, y, source=source, below=below, below_source=below_source)

    def _carry(self, X_tr, y_tr, H_tr, below):
        """The posterior from measurements ``(X_tr, y_tr)`` (model ``H_tr`` over the grid) and
        censored ``below``: ``(w, alpha, keep, keep_w, cond, log_p)``, the grid weights, GP
        weights, the carried grid points and their weights, the censored moments at the carried
        points (None without ``below``) and ``log P(bounds | measured)``."""
        w, alpha = self._posterior(X_tr, y_tr, H_tr)
        if below is None:
            keep, kw = _resample(w, self.MAX_POINTS)
            return w, alpha, keep, kw, None, 0.0
        Xb, ub = below
        idx = np.flatnonzero(w > 1e-12 * w.max())
        mb, Sbb = self._predict_grid(Xb, idx, X_tr, alpha, full=True)  # f at the censored blends
        S = Sbb + self._p.noise_std**2 * np.eye(ub.size)  # ... and their measured values
        E = np.random.default_rng(self.CENSORED_SEED).standard_normal((self.CENSORED_DRAWS, ub.size)) @ _psd_root(S).T
        slack = ub[None, :] - mb.T  # (|idx|, m): how far each grid point's mean lies below the bounds
        P = np.concatenate([_below_all(E, slack[i : i + 64]).mean(axis=1) for i in range(0, idx.size, 64)])
        p = float(w[idx] @ P)
        if not p > 0.0:
            raise DataError(f"the censored bounds {ub.tolist()} have probability 0 given the measured values "
                            f"(none of {self.CENSORED_DRAWS} joint draws at any parameter value meets them)")
        w2 = np.zeros_like(w)
        w2[idx] = w[idx] * P / p
        keep, kw = _resample(w2, self.MAX_POINTS)
        pos = np.searchsorted(idx, keep)
        mask = _below_all(E, slack[pos])  # (q, D)
        mf = mask.astype(float)
        cnt = mf.sum(axis=1)
        d = (mf @ E) / cnt[:, None]  # E v - m_b at each carried point
        m = ub.size
        T = (mf @ (E[:, :, None] * E[:, None, :]).reshape(-1, m * m)).reshape(-1, m, m) / cnt[:, None, None]
        T = T - d[:, :, None] * d[:, None, :]
        cond = {"Xb": Xb, "S": S, "E": E, "mask": mask, "d": d, "T": T, "mb": mb[:, pos]}
        return w2, alpha, keep, kw, cond, math.log(p)

    def _predict_grid(self, X: np.ndarray, idx: np.ndarray, X_tr, alpha, full: bool = False,
                      cond: dict | None = None, H: np.ndarray | None = None):
        """(n, q) means and (n,) variance of the corrected model at grid points ``idx``; ``full``:
        the (n, n) covariance instead (the discrepancy's, the same at every grid point).
        ``cond``: conditioned on censored measurements (from :meth:`_carry`, carried points
        ``idx``), which adds ``B`` (n, m) as a third item: the means include ``B d``; the
        variance (or covariance) returned is the part common to every grid point, each point
        adding ``B T_g B'``. ``H``: the uncorrected model at ``X`` and ``idx``, where the caller
        has it (an :class:`AmplitudeAverage` shares it between amplitudes)."""
        p = self._p
        if H is None:
            H = self.grid.predict(self._mass_to_volume(X), prepared=self._at(idx))
        k = p.bias_std**2 + p.gp_std**2 * _matern52(X, X_tr, p.length_scale)  # (n, ntr)
        mean = H + k @ alpha[:, idx]
        CK = np.linalg.solve(self._cov(X_tr), k.T)
        if cond is not None:
            kb = p.bias_std**2 + p.gp_std**2 * _matern52(cond["Xb"], X_tr, p.length_scale)  # (m, ntr)
            Sxb = p.bias_std**2 + p.gp_std**2 * _matern52(X, cond["Xb"], p.length_scale) - CK.T @ kb.T  # (n, m)
            B = np.linalg.solve(cond["S"], Sxb.T).T
            mean = mean + B @ cond["d"].T
        if full:
            cov = p.bias_std**2 + p.gp_std**2 * _matern52(X, X, p.length_scale) - k @ CK
            if cond is not None:
                cov = cov - B @ Sxb.T
                return mean, 0.5 * (cov + cov.T), B
            return mean, 0.5 * (cov + cov.T)
        var = p.bias_std**2 + p.gp_std**2 - np.einsum("ij,ji->i", k, CK)
        if cond is not None:
            return mean, np.maximum(var - np.einsum("ij,ij->i", B, Sxb), 0.0), B
        return mean, np.maximum(var, 0.0)

    def _moments(self, X, idx, w, X_tr, alpha, cond, H=None):
        """Mean and std (n,) of the posterior mixture at ``X`` over carried points ``idx`` with
        weights ``w`` (law of total variance)."""
        if cond is None:
            mean, var = self._predict_grid(X, idx, X_tr, alpha, H=H)
            within = var
        else:
            mean, var, B = self._predict_grid(X, idx, X_tr, alpha, cond=cond, H=H)
            within = var + np.einsum("ni,ij,nj->n", B, np.einsum("q,qij->ij", w, cond["T"]), B)
        m = mean @ w
        return m, np.sqrt(np.maximum(within + (mean**2) @ w - m**2, 0.0))

    def predict(self, X, return_std: bool = False):
        if not hasattr(self, "w_"):
            raise MeltcastError("the DEM bridge is not calibrated (fit it to measurements first)")
        X = self._check_X(X)
        m, sd = self._moments(X, self.keep_, self.keep_w_, self.X_, self.alpha_, self.cond_)
        return (m, sd) if return_std else m

    def _joint(self, X, measurement: bool):
        """``(mean (n, q), cov (n, n), B)``: each carried grid point's corrected mean at ``X``, the
        discrepancy GP's conditional covariance, which is the same at every grid point (it does
        not depend on the parameters; with censored measurements each point adds
        ``B T_g B'``, ``B`` None without them); ``measurement`` adds the noise of a new
        measurement."""
        if not hasattr(self, "w_"):
            raise MeltcastError("the DEM bridge is not calibrated (fit it to measurements first)")
        X = self._check_X(X)
        out = self._predict_grid(X, self.keep_, self.X_, self.alpha_, full=True, cond=self.cond_)
        mean, gp, B = out if self.cond_ is not None else (*out, None)
        if measurement:
            gp = gp + self._p.noise_std**2 * np.eye(X.shape[0])
        return mean, gp, B

    def predict_cov(self, X, measurement: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n,)`` and joint covariance ``(n, n)`` of Phi_m at the blends ``X`` (mass
        fractions): the posterior mixture's exact first two moments, the discrepancy's
        conditional covariance plus the spread of the grid points' means
        (``predict(X, return_std=True)``'s std is the square root of its diagonal).
        ``measurement``: of a new tapped measurement at each blend (plus the prior's
        ``noise_std``, independent between blends)."""
        mean, gp, B = self._joint(X, measurement)
        w = self.keep_w_
        m = mean @ w
        dev = mean - m[:, None]
        if B is not None:
            gp = gp + B @ np.einsum("q,qij->ij", w, self.cond_["T"]) @ B.T
        return m, gp + (dev * w) @ dev.T

    def sample(self, X, n: int, seed: int = 0, measurement: bool = False) -> np.ndarray:
        """``n`` joint draws ``(n, len(X))`` of Phi_m at the blends ``X`` from the posterior
        predictive: a carried grid point drawn by its weight, then the discrepancy's conditional
        Gaussian around its mean (``measurement``: plus independent measurement noise); with
        censored measurements, around the mean given one of that point's kept draws of them
        (module docstring). Seeded."""
        mean, gp, B = self._joint(X, measurement)
        root = _psd_root(gp)
        rng = np.random.default_rng(seed)
        w = self.keep_w_
        pick = rng.choice(w.size, size=int(n), p=w / w.sum())
        out = mean[:, pick].T + rng.standard_normal((int(n), mean.shape[0])) @ root.T
        if B is not None:
            out += (self._kept_draws(pick, rng) - self.cond_["d"][pick]) @ B.T
        return out

    def _kept_draws(self, pick, rng) -> np.ndarray:
        """``(len(pick), m)``: for each carried grid point in ``pick``, one of its kept draws of
        the censored values' deviations ``v - m_b`` (uniformly among them)."""
        c = self.cond_
        out = np.empty((pick.size, c["E"].shape[1]))
        for g in np.unique(pick):
            rows = np.flatnonzero(pick == g)
            kept = np.flatnonzero(c["mask"][g])
            out[rows] = c["E"][kept[rng.integers(kept.size, size=rows.size)]]
        return out

    def sample_censored(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` joint draws ``(n, m)`` of the censored blends' measured values themselves (each
        below its bound: the truncated Gaussian of the module docstring, noise included), not of a
        new measurement there (which :meth:`sample` gives). Seeded."""
        if getattr(self, "cond_", None) is None:
            raise MeltcastError("this calibration has no censored measurements")
        rng = np.random.default_rng(seed)
        w = self.keep_w_
        pick = rng.choice(w.size, size=int(n), p=w / w.sum())
        return self.cond_["mb"][:, pick].T + self._kept_draws(pick, rng)  # means before the bounds

    # -- reports -----------------------------------------------------------------------------
    def censored_summary(self) -> dict:
        """The censored measurements (blends, bounds, source), the probability of their bounds
        given the measured values alone, and the sampling that represents them (``min_kept_draws``:
        the fewest draws that meet the bounds at a carried grid point, on which that point's
        truncated moments rest)."""
        Xb, ub = self.below_
        return {"X": Xb.tolist(), "below": ub.tolist(), "source": self.below_source_,
                "p_given_measured": math.exp(self.log_p_below_), "draws": self.CENSORED_DRAWS,
                "seed": self.CENSORED_SEED, "min_kept_draws": int(self.cond_["mask"].sum(axis=1).min())}

    def posterior_summary(self) -> dict:
        """Mean, std and correlation of ``log10 gamma`` and ``mu``; the MAP point."""
        return _grid_summary(self.lg, self.mu, self.w_)

    def log_evidence(self, censored: bool = True) -> float:
        """Natural log of the marginal likelihood ``p(y | model)`` of the fitted measurements
        (``censored``: times the probability of the censored bounds given them, ``p(y, v < u)``):
        the Gaussian density of ``y`` (offset, discrepancy and noise integrated out, module
        docstring) averaged over the uniform prior grid of ``theta``. Two structural choices
        fitted to the same measurements (a reading of the size spreads, ``K``, an interaction)
        compare by the difference of their log evidences, the log Bayes factor (Kass & Raftery,
        J. Am. Stat. Assoc. 90 (1995) 773: below log 3, about 1.1, "not worth more than a bare
        mention"). The ``gp_std`` in use enters ``C``: compare at the same one, or say which."""
        if not hasattr(self, "y_"):
            raise MeltcastError("the DEM bridge is not calibrated (fit it to measurements first)")
        A, L, _, _ = self._whitened(self.X_, self.y_, self.H_)
        n = self.y_.size
        lp = -0.5 * (A * A).sum(axis=0) - float(np.log(np.diag(L)).sum()) - 0.5 * n * math.log(2.0 * math.pi)
        top = float(lp.max())
        return top + math.log(float(np.exp(lp - top).mean())) + (self.log_p_below_ if censored else 0.0)

    def _loo_z(self) -> float:
        """RMS of the leave-one-out errors over their predictive std (a new measurement's:
        including the measurement noise)."""
        r = self.loo()["loo"]
        nz = self._p.noise_std
        return math.sqrt(sum((e["error"] / math.hypot(e["std"], nz)) ** 2 for e in r) / len(r))

    def below_without(self, i: int):
        """The censored measurements that remain when measured blend ``i`` is left out: a bound
        equal to its measured value is that measurement ("below G-5's 0.8293") and leaves with it;
        None where none remain or none were given."""
        if self.below_ is None:
            return None
        Xb, ub = self.below_
        keep = np.abs(ub - self.y_[i]) > 1e-12
        return (Xb[keep], ub[keep]) if keep.any() else None

    def loo(self) -> dict:
        """Each measured blend predicted from the posterior refitted on the others (with the
        censored measurements that do not depend on it, :meth:`below_without`)."""
        n = self.y_.size
        if n < 2:
            raise DataError("leave-one-out needs at least 2 measured blends")
        out = []
        for i in range(n):
            tr = np.arange(n) != i
            _, alpha, order, ww, cond, _ = self._carry(self.X_[tr], self.y_[tr], self.H_[tr],
                                                       self.below_without(i))
            mm, ss = self._moments(self.X_[i : i + 1], order, ww, self.X_[tr], alpha, cond)
            m, sd = float(mm[0]), float(ss[0])
            out.append({"blend": self.X_[i].tolist(), "measured": float(self.y_[i]), "predicted": m,
                        "std": sd, "error": m - float(self.y_[i])})
        rmse = math.sqrt(sum(r["error"] ** 2 for r in out) / n)
        return {"loo_rmse": rmse, "loo": out}

    def describe(self) -> dict:
        d = {"name": self.name, "K": self.K, "n_bins": self.n_bins, "span": self.span,
             "prior": asdict(self.prior), "gp_std": self.gp_std_, "interaction": self.interaction.describe(),
             "n_measured": int(self.y_.size) if hasattr(self, "y_") else 0}
        if getattr(self, "below_", None) is not None:
            d["censored"] = self.censored_summary()
        if hasattr(self, "w_"):
            d["posterior"] = self.posterior_summary()
        d.update(self.meta_)
        return d

    def with_amplitude(self, gp_std: float) -> "BridgeCalibration":
        """This calibration's settings at a fixed discrepancy amplitude ``gp_std``, unfitted; the
        grid and its prepared CPM are shared, not rebuilt."""
        g = float(gp_std)
        if not (math.isfinite(g) and g > 0):
            raise MeltcastError(f"discrepancy amplitude {gp_std!r} must be a finite number > 0")
        new = copy.copy(self)
        for k in ("X_", "y_", "H_", "w_", "alpha_", "keep_", "keep_w_", "cond_", "below_"):
            new.__dict__.pop(k, None)
        new.prior = new._p = replace(self.prior, gp_std=g)
        new.meta_ = {}
        return new

    # -- persistence -------------------------------------------------------------------------
    def _record(self) -> dict:
        """Settings, response, interaction and data: what a file needs to refit this."""
        from meltcast.materials_file import classes_record

        return {"format": FORMAT, **classes_record(self.classes), "K": self.K, "n_bins": self.n_bins,
                "span": self.span, "prior": asdict(self.prior), "response": self.response.to_dict(),
                "measured": {"X": self.X_.tolist(), "y": self.y_.tolist(), "source": self.source_},
                **({"censored": self.censored_summary()} if self.below_ is not None else {}),
                "interaction": self.interaction.to_dict()}

    def to_dict(self) -> dict:
        return {**self._record(), "posterior": self.posterior_summary(),
                "loo": self.loo() if self.y_.size >= 2 else None,
                "gp_std": self.gp_std_, "gp_std_table": self.gp_std_table_, "meta": self.meta_}

    def save(self, path: str | Path) -> Path:
        return save_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "BridgeCalibration | AmplitudeAverage":
        """A saved calibration, refitted to its data; one saved with its discrepancy amplitude
        averaged (``prior.gp_std`` "average") comes back as an :class:`AmplitudeAverage`."""
        if d.get("format") != FORMAT:
            raise DataError(f"not a meltcast DEM bridge (format {d.get('format')!r})")
        from meltcast.materials_file import classes_from_record

        classes, fingerprint = classes_from_record(d, "bridge")
        pr = dict(d["prior"])
        pr["log_gamma"], pr["friction"] = tuple(pr["log_gamma"]), tuple(pr["friction"])
        amps = d.get("amplitudes") if pr.get("gp_std") == AmplitudeAverage.GP_STD else None
        if amps is not None:
            pr["gp_std"] = float(amps["values"][0])
        # files written before the interaction was recorded used de Larrard's functions
        inter = BinaryInteraction.from_dict(d["interaction"]) if d.get("interaction") is not None else None
        m = cls(MonoResponse.from_dict(d["response"]), K=d["K"], prior=DiscrepancyPrior(**pr),
                classes=classes, n_bins=d["n_bins"], span=d["span"], interaction=inter)
        if amps is not None:
            m = AmplitudeAverage(m, amps["values"], amps["prior"])
        cen = d.get("censored")  # files before 2026-12-24 have none
        below = (np.array(cen["X"]), np.array(cen["below"])) if cen else None
        m.fit(np.array(d["measured"]["X"]), np.array(d["measured"]["y"]), source=d["measured"].get("source", ""),
              below=below, below_source=cen.get("source", "") if cen else "")
        m.meta_ = dict(d.get("meta", {}))
        m.materials_fingerprint_ = fingerprint
        return m


class BridgeMixture(PhiModel):
    """The calibrated bridge averaged over readings of the classes' size spreads.

    science.md leaves open the base of the paper's lognormal sigma (log10 makes S-1 span about
    two decades, ln about one), and the bridge's prediction of S-1-rich blends hangs on it. This
    is Bayesian model averaging over the readings (Hoeting, Madigan, Raftery & Volinsky, Stat.
    Sci. 14 (1999) 382): one :class:`BridgeCalibration` per reading, each fitted to the same
    measurements, weighted by ``prior_k Z_k`` (``Z_k`` its marginal likelihood,
    :meth:`BridgeCalibration.log_evidence`). A prediction is the weighted mixture (mean, and std
    by the law of total variance), so the doubt about the reading is in every ``+-``. The first
    component is the materials' own reading (its classes are this model's ``classes``). The
    shipped default averages log10 and ln at prior odds 3:1 for log10 (the paper's mu values
    read as log10 come near its d50 values, read as ln they are 10-45 times off; the odds are a
    judgement, stated in the file), docs/validation.md "The base of the spreads, weighed".
    """

    name = "dem"

    def __init__(self, components: Sequence[BridgeCalibration], prior: Sequence[float], labels: Sequence[str]):
        if not (len(components) == len(prior) == len(labels) >= 1):
            raise MeltcastError("a bridge mixture needs one prior weight and one label per component")
        p = np.asarray(prior, float)
        if not (np.all(np.isfinite(p)) and np.all(p > 0)):
            raise MeltcastError(f"the prior weights of a bridge mixture must be > 0, got {list(prior)}")
        self.components, self.labels = list(components), [str(v) for v in labels]
        self.prior_w = p / p.sum()
        self.classes = self.components[0].classes
        self.K, self.prior, self.interaction = self.components[0].K, self.components[0].prior, self.components[0].interaction
        self.meta_: dict = {}

    @staticmethod
    def _weights(logz, prior_w) -> np.ndarray:
        a = np.log(prior_w) + np.asarray(logz, float)
        w = np.exp(a - a.max())
        return w / w.sum()

    def fit(self, X, y, source: str = "", below=None, below_source: str = "") -> "BridgeMixture":
        """Fit every reading to the measured ``y`` at mass fractions ``X`` (and the censored
        ``below``, :meth:`BridgeCalibration.fit`); weights by evidence (of both)."""
        for c in self.components:
            c.fit(X, y, source=source, below=below, below_source=below_source)
        return self.weigh()

    def weigh(self) -> "BridgeMixture":
        """Take the measurements and weights from components already fitted (to the same data):
        what :meth:`fit` does after fitting them, and what a mixture of fitted readings at other
        prior odds needs (``BridgeMixture(m.components, odds, m.labels).weigh()``)."""
        c0 = self.components[0]
        def same(a, b):
            return (a is None) == (b is None) and (a is None or all(np.array_equal(u, v) for u, v in zip(a, b)))

        if any(not np.array_equal(c.y_, c0.y_) or not np.array_equal(c.X_, c0.X_) or not same(c.below_, c0.below_)
               for c in self.components):
            raise MeltcastError("the readings of a bridge mixture must be fitted to the same measurements")
        self.X_, self.y_, self.source_ = c0.X_, c0.y_, c0.source_
        self.below_, self.below_source_ = c0.below_, c0.below_source_
        self.weights_ = self._weights([c.log_evidence() for c in self.components], self.prior_w)
        return self

    def refit(self, X, y, source: str = "", below=None, below_source: str = "") -> "BridgeMixture":
        """A new mixture with every setting of this one fitted to ``X``, ``y`` (and ``below``,
        none unless given; this one unchanged, nested mixtures too)."""
        new = copy.copy(self)
        new.components = [c.refit(X, y, source=source, below=below, below_source=below_source)
                          for c in self.components]
        new.meta_ = {}
        return new.weigh()

    # what a mixture of mixtures needs from its components (AmplitudeAverage inside a reading)
    @property
    def w_(self) -> np.ndarray:
        """The parameters' posterior grid weights, pooled over the components."""
        return sum(wk * c.w_ for wk, c in zip(self.weights_, self.components))

    @property
    def lg(self) -> np.ndarray:
        return self.components[0].lg

    @property
    def mu(self) -> np.ndarray:
        return self.components[0].mu

    @property
    def log_p_below_(self) -> float:
        """``log P(censored bounds | measured values)`` under the mixture."""
        return self.log_evidence(True) - self.log_evidence(False)

    def below_without(self, i: int):
        """:meth:`BridgeCalibration.below_without` (the components share their data)."""
        return self.components[0].below_without(i)

    @property
    def gp_std_(self) -> dict:
        """Each reading's discrepancy amplitude in use, by label."""
        return {k: c.gp_std_ for k, c in zip(self.labels, self.components)}

    def _parts(self, X):
        """Each component's mean and std at ``X``."""
        return [c.predict(X, return_std=True) for c in self.components]

    def predict(self, X, return_std: bool = False):
        if not hasattr(self, "weights_"):
            raise MeltcastError("the DEM bridge is not calibrated (fit it to measurements first)")
        parts = self._parts(X)
        w = self.weights_
        m = sum(wk * pk[0] for wk, pk in zip(w, parts))
        if not return_std:
            return m
        v = sum(wk * (pk[1] ** 2 + pk[0] ** 2) for wk, pk in zip(w, parts)) - m**2
        return m, np.sqrt(np.maximum(v, 0.0))

    def predict_cov(self, X, measurement: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Mean and joint covariance of the mixture (:meth:`BridgeCalibration.predict_cov`)."""
        parts = [c.predict_cov(X, measurement) for c in self.components]
        w = self.weights_
        m = sum(wk * pk[0] for wk, pk in zip(w, parts))
        cov = sum(wk * (pk[1] + np.outer(pk[0] - m, pk[0] - m)) for wk, pk in zip(w, parts))
        return m, cov

    def _draw(self, n: int, seed: int, draw) -> np.ndarray:
        """``n`` draws: a component drawn by its weight, then ``draw(component, n, seed)``'s row."""
        rng = np.random.default_rng(seed)
        which = rng.choice(len(self.components), size=int(n), p=self.weights_)
        out = None
        for k, c in enumerate(self.components):
            d = draw(c, int(n), int(rng.integers(2**31)))
            out = d if out is None else np.where((which == k)[:, None], d, out)
        return out

    def sample(self, X, n: int, seed: int = 0, measurement: bool = False) -> np.ndarray:
        """``n`` joint draws (a reading drawn by its weight, then its own draw). Seeded."""
        return self._draw(n, seed, lambda c, k, s: c.sample(X, k, seed=s, measurement=measurement))

    def sample_censored(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` joint draws of the censored measured values (a reading drawn by its weight, then
        :meth:`BridgeCalibration.sample_censored`). Seeded."""
        return self._draw(n, seed, lambda c, k, s: c.sample_censored(k, seed=s))

    def log_evidence(self, censored: bool = True) -> float:
        """Natural log of the prior-weighted marginal likelihood of the fitted measurements
        (``censored``: and of the censored bounds)."""
        z = np.array([c.log_evidence(censored) for c in self.components])
        top = float(z.max())
        return top + math.log(float(self.prior_w @ np.exp(z - top)))

    def censored_summary(self) -> dict:
        """The censored measurements and the probability of their bounds given the measured
        values alone, under the average (each reading's, weighted by its evidence on them)."""
        parts = [c.censored_summary() for c in self.components]
        d = {k: v for k, v in parts[0].items() if not k.startswith("p_given_measured_by_")}
        d["p_given_measured"] = math.exp(self.log_p_below_)
        by = "amplitude" if isinstance(self, AmplitudeAverage) else "reading"
        d[f"p_given_measured_by_{by}"] = {k: c["p_given_measured"] for k, c in zip(self.labels, parts)}
        d["min_kept_draws"] = min(c["min_kept_draws"] for c in parts)
        return d

    def posterior_summary(self) -> dict:
        """The parameters' posterior pooled over the readings (their grids are the same prior
        grid): mean, std, correlation, MAP; plus each reading's weight."""
        return {**_grid_summary(self.lg, self.mu, self.w_), "readings": dict(zip(self.labels, map(float, self.weights_)))}

    def loo(self) -> dict:
        """Each measured blend predicted from the others: every reading refitted on them (and
        on the censored measurements that do not depend on it,
        :meth:`BridgeCalibration.below_without`), and the weights too (their evidence on them)."""
        n = self.y_.size
        if n < 2:
            raise DataError("leave-one-out needs at least 2 measured blends")
        out = []
        for i in range(n):
            tr = np.arange(n) != i
            sub = self.refit(self.X_[tr], self.y_[tr], below=self.below_without(i))
            m, sd = sub.predict(self.X_[i : i + 1], return_std=True)
            out.append({"blend": self.X_[i].tolist(), "measured": float(self.y_[i]), "predicted": float(m[0]),
                        "std": float(sd[0]), "error": float(m[0]) - float(self.y_[i]),
                        "weights": dict(zip(self.labels, map(float, sub.weights_)))})
        return {"loo_rmse": math.sqrt(sum(r["error"] ** 2 for r in out) / n), "loo": out}

    def describe(self) -> dict:
        d = {"name": self.name, "averaged_over": "readings of the size spreads",
             "readings": {k: {"prior": float(p), "weight": float(w)}
                          for k, p, w in zip(self.labels, self.prior_w, getattr(self, "weights_", self.prior_w))},
             "components": [c.describe() for c in self.components]}
        if getattr(self, "below_", None) is not None:
            d["censored"] = self.censored_summary()
        d.update(self.meta_)
        return d

    def to_dict(self) -> dict:
        return {"format": MIXTURE_FORMAT, "labels": self.labels, "prior": self.prior_w.tolist(),
                "weights": self.weights_.tolist(), "components": [c.to_dict() for c in self.components],
                **({"censored": self.censored_summary()} if self.below_ is not None else {}),
                "posterior": self.posterior_summary(), "loo": self.loo() if self.y_.size >= 2 else None,
                "meta": self.meta_}

    def save(self, path: str | Path) -> Path:
        return save_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "BridgeMixture":
        if d.get("format") != MIXTURE_FORMAT:
            raise DataError(f"not a meltcast DEM bridge mixture (format {d.get('format')!r})")
        comps = [_from_record(c) for c in d["components"]]
        m = cls(comps, d["prior"], d["labels"]).weigh()  # each component refitted on load: same weights
        m.meta_ = dict(d.get("meta", {}))
        m.materials_fingerprint_ = comps[0].materials_fingerprint_
        return m


class AmplitudeAverage(BridgeMixture):
    """One calibration with its discrepancy amplitude ``s`` integrated out: a
    :class:`BridgeCalibration` per amplitude (default :data:`GP_STDS`, equal prior weights, close
    to a log-uniform prior over 0.005-0.08), each fitted to the same data, weighted by its
    evidence (with the censored bounds, where given). The hierarchical treatment of a GP
    hyperparameter (Rasmussen & Williams, "Gaussian Processes for Machine Learning", MIT Press
    2006, section 5.2) in place of a plug-in choice, which three measurements make noisy. Saved
    as one calibration record whose ``prior.gp_std`` is "average", with the amplitudes, their
    prior and their weights; the shipped default holds one per reading of the spreads."""

    GP_STD = "average"
    #: grid points each amplitude carries into predictions (a single calibration carries
    #: ``BridgeCalibration.MAX_POINTS``, 48): with six amplitudes a reading carries 96, and
    #: predictions differ from carrying 48 each by less than 0.0007 over the simplex (of stds
    #: 0.0045-0.039) at a third of the CPM evaluations
    POINTS_PER_AMPLITUDE = 16

    def __init__(self, base: BridgeCalibration, amplitudes: Sequence[float] = GP_STDS,
                 prior: Sequence[float] | None = None):
        amps = [float(g) for g in amplitudes]
        comps = [base.with_amplitude(g) for g in amps]
        for c in comps:
            c.MAX_POINTS = self.POINTS_PER_AMPLITUDE
        super().__init__(comps, prior if prior is not None else [1.0] * len(amps), [f"{g:g}" for g in amps])
        self.amplitudes = amps
        self.prior = replace(base.prior, gp_std=self.GP_STD)

    @property
    def gp_std_(self) -> str:
        return self.GP_STD

    @property
    def response(self) -> MonoResponse:
        """The DEM response the amplitudes share (like their other settings)."""
        return self.components[0].response

    def _parts(self, X):
        """Each amplitude's mean and std at ``X``: the amplitudes share the grid, so the CPM is
        evaluated once at the union of their carried grid points."""
        X = self._check_X(X)
        cs = self.components
        union = np.unique(np.concatenate([c.keep_ for c in cs]))
        Hu = cs[0].grid.predict(cs[0]._mass_to_volume(X), prepared=cs[0]._at(union))
        return [c._moments(X, c.keep_, c.keep_w_, c.X_, c.alpha_, c.cond_, H=Hu[:, np.searchsorted(union, c.keep_)])
                for c in cs]

    def amplitude_summary(self) -> dict:
        """The amplitudes' posterior: weights, mean and the MAP value."""
        w = self.weights_
        return {"values": self.amplitudes, "prior": self.prior_w.tolist(), "weights": w.tolist(),
                "mean": float(w @ np.array(self.amplitudes)), "map": self.amplitudes[int(np.argmax(w))]}

    def posterior_summary(self) -> dict:
        return {**_grid_summary(self.lg, self.mu, self.w_), "amplitudes": self.amplitude_summary()}

    def _own(self) -> dict:
        """What differs from the first amplitude's record: the prior, the amplitudes, and the
        censored bounds' probability under the average."""
        d = {"prior": asdict(self.prior), "gp_std": self.GP_STD}
        if hasattr(self, "weights_"):
            d["amplitudes"] = self.amplitude_summary()
            if self.below_ is not None:
                d["censored"] = self.censored_summary()
        return d

    def describe(self) -> dict:
        d = {**self.components[0].describe(), **self._own()}
        d.pop("posterior", None)
        if hasattr(self, "weights_"):
            d["posterior"] = self.posterior_summary()
        d.update(self.meta_)
        return d

    def to_dict(self) -> dict:
        return {**self.components[0]._record(), **self._own(), "posterior": self.posterior_summary(),
                "loo": self.loo() if self.y_.size >= 2 else None, "meta": self.meta_}


def amplitude_posteriors(model):
    """The discrepancy amplitudes' posterior of a bridge: one summary (an
    :class:`AmplitudeAverage`), one per reading (a mixture of readings of amplitude averages), or
    None (a chosen or fixed amplitude)."""
    if isinstance(model, AmplitudeAverage):
        return model.amplitude_summary()
    if isinstance(model, BridgeMixture) and all(isinstance(c, AmplitudeAverage) for c in model.components):
        return {k: c.amplitude_summary() for k, c in zip(model.labels, model.components)}
    return None


def _from_record(d) -> "BridgeCalibration | BridgeMixture":
    """A saved bridge record, by its format: a mixture of readings, or a calibration (an
    amplitude average is a calibration record)."""
    return (BridgeMixture if isinstance(d, dict) and d.get("format") == MIXTURE_FORMAT
            else BridgeCalibration).from_dict(d)


_LOADED: dict = {}


def load_bridge(path: str | Path | None = None) -> "BridgeCalibration | BridgeMixture":
    """The calibrated bridge saved at ``path`` (default: the shipped ``hmx_dem.json``). Loaded
    once per process, path and file version (a file rewritten since is read again)."""
    from meltcast.resources import shipped_path

    path = Path(path) if path is not None else shipped_path("hmx_dem.json")
    try:
        key = (str(path.resolve()), path.stat().st_mtime_ns)
    except OSError:  # missing or unreadable: load_json says so in one line
        key = None
    if key is None:
        return _read_bridge(path)
    if key not in _LOADED:
        _LOADED[key] = _read_bridge(path)
    return _LOADED[key]


def _read_bridge(path: Path) -> "BridgeCalibration | BridgeMixture":
    from meltcast.resources import is_shipped

    d = load_json(path, "DEM bridge")
    try:
        m = _from_record(d)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise DataError(f"DEM bridge {path} is malformed: {exc}") from None
    m.meta_["path"] = "shipped:hmx_dem.json" if is_shipped(path) else str(path)
    return m
