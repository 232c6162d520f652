"""Maximum packing density Phi_m of particle blends: the models behind every prediction.

Every Phi_m model is an object with the same small interface, so that ``optimize`` and the
reports never care which one they hold:

- ``name`` : str, the key users select it by (``"gp"``, ``"cpm"``, ``"farr-groot"``);
- ``classes`` : the particle classes whose mass fractions it takes;
- ``predict(X, return_std=False)`` : ``X`` is ``(n, k) float`` mass fractions of the solids in
  class order (rows on the simplex); returns ``(n,) float`` Phi_m (solid volume fraction), and
  with ``return_std=True`` also a ``(n,) float`` standard deviation (0 for analytic models).

The analytic models live in this package (:mod:`.cpm`, :mod:`.farr_groot`); the DEM-trained
surrogate implements the same interface elsewhere. :func:`get_model` builds one by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np

from meltcast.errors import MeltcastError
from meltcast.materials import HMX_CLASSES, Blend, ParticleClass, as_fraction_array
from meltcast.models.cpm import CompactionIndex, cpm_interaction_matrix, cpm_packing_density

__all__ = ["PhiModel", "CPMModel", "FarrGrootModel"]


class PhiModel:
    """Common behaviour of Phi_m models: validation of X and the scalar convenience call."""

    name: str = "?"
    classes: tuple[ParticleClass, ...] = HMX_CLASSES

    def predict(self, X, return_std: bool = False):  # pragma: no cover - interface
        raise NotImplementedError

    def _check_X(self, X) -> np.ndarray:
        X = as_fraction_array(X)
        if X.ndim != 2 or X.shape[1] != len(self.classes):
            raise MeltcastError(f"{self.name}: X must have shape (n, {len(self.classes)}), got {X.shape}")
        if not np.all(np.isfinite(X)) or np.any(X < 0) or np.any(np.abs(X.sum(axis=1) - 1.0) > 1e-9):
            raise MeltcastError(f"{self.name}: every row of X must be finite, >= 0 and sum to 1")
        return X

    def phi_m(self, blend: Blend) -> float:
        """Phi_m of one blend (float)."""
        return float(self.predict(blend.mass_fractions[None, :])[0])

    def describe(self) -> dict:
        """Settings that identify this model (stored with every study)."""
        return {"name": self.name}

    def _mass_to_volume(self, X: np.ndarray) -> np.ndarray:
        rho = np.array([c.density for c in self.classes])
        V = X / rho
        return V / V.sum(axis=1, keepdims=True)


def _class_grid(classes: Sequence[ParticleClass], n_bins: int, span: float):
    """Flatten the classes' size bins: (m,) diameters, (m,) owning class, (k, m) weights."""
    ds, owners, ws = [], [], []
    for k, c in enumerate(classes):
        d, w = c.size_bins(n_bins, span)
        ds.append(d)
        ws.append(w)
        owners.append(np.full(d.size, k))
    d = np.concatenate(ds)
    owner = np.concatenate(owners)
    order = np.argsort(-d, kind="stable")
    W = np.zeros((len(classes), d.size))
    W[owner, np.arange(d.size)] = np.concatenate(ws)
    return d[order], owner[order], W[:, order]


@dataclass(frozen=True)
class CPMModel(PhiModel):
    """de Larrard's compressible packing model over lognormal particle classes.

    Each class's volume-weighted PSD is cut into ``n_bins`` geometric bins (see
    :meth:`ParticleClass.size_bins`); every bin is a monosized fraction whose residual packing
    density is ``beta = phi_mono (1 + K) / K``, so that a monosized assembly of the class's shape
    packs at ``phi_mono`` under the same protocol. Bins of all classes interact through the CPM
    (:mod:`meltcast.models.cpm`).

    Parameters
    ----------
    classes : sequence of ParticleClass
    K : float
        Compaction index; default 4.75, de Larrard's (1999) index for a dry packing compacted by
        vibration alone, which is the study's protocol (tapped density: powder vibrated until its
        volume stops changing, no compressive load). Use 9 for vibration + compression.
    n_bins : int
        Size bins per class.
    span : float
        Truncation of each lognormal PSD, in standard deviations of ln d.
    container_diameter_mm : float or None
        If given, apply de Larrard's wall effect of a cylinder of this diameter (mm).
    k_wall : float
        Packing density ratio of the wall-perturbed layer (0.88, de Larrard 1999).
    """

    classes: tuple[ParticleClass, ...] = HMX_CLASSES
    K: float = CompactionIndex.VIBRATION
    n_bins: int = 15
    span: float = 2.5
    container_diameter_mm: float | None = None
    k_wall: float = 0.88
    name: str = field(default="cpm", init=False)

    def __post_init__(self):
        if not self.K > 0:
            raise MeltcastError(f"compaction index K = {self.K!r} must be > 0")
        if self.n_bins < 1:
            raise MeltcastError(f"n_bins = {self.n_bins!r} must be >= 1")
        if self.container_diameter_mm is not None and not self.container_diameter_mm > 0:
            raise MeltcastError(f"container diameter {self.container_diameter_mm!r} mm must be > 0")

    @cached_property
    def _grid(self):
        d, owner, W = _class_grid(self.classes, self.n_bins, self.span)
        phi_mono = np.array([c.phi_mono for c in self.classes])[owner]
        beta = phi_mono * (1.0 + self.K) / self.K
        if self.container_diameter_mm is not None:
            f_wall = 1.0 - (1.0 - np.minimum(d / (1000.0 * self.container_diameter_mm), 1.0)) ** 2
            beta = beta * (1.0 - (1.0 - self.k_wall) * f_wall)
        if np.any(beta >= 1.0):
            raise MeltcastError(
                f"residual packing density {beta.max():.3f} >= 1 (phi_mono too high for K = {self.K:g})"
            )
        return d, beta, W, cpm_interaction_matrix(d, beta)

    def predict(self, X, return_std: bool = False):
        X = self._check_X(X)
        d, beta, W, M = self._grid
        y = self._mass_to_volume(X) @ W
        phi = cpm_packing_density(y, beta, M, self.K)
        return (phi, np.zeros_like(phi)) if return_std else phi

    def describe(self) -> dict:
        return {
            "name": self.name, "K": self.K, "n_bins": self.n_bins, "span": self.span,
            "container_diameter_mm": self.container_diameter_mm, "k_wall": self.k_wall,
            "phi_mono": {c.name: c.phi_mono for c in self.classes},
        }


@dataclass(frozen=True)
class FarrGrootModel(PhiModel):
    """Farr & Groot's 1-D algorithm for the random close packing of polydisperse **spheres**.

    An independent check on the CPM: its one constant is set by the monodisperse random close
    packing (0.6435), nothing is fitted to blends, and it knows nothing of particle shape (every
    class is treated as spheres of its PSD), so it is expected to differ from the CPM where shape
    matters. See :mod:`meltcast.models.farr_groot` for the method, its sources, and how our
    reconstruction of it was validated.
    """

    classes: tuple[ParticleClass, ...] = HMX_CLASSES
    n_bins: int = 15
    span: float = 2.5
    name: str = field(default="farr-groot", init=False)

    @cached_property
    def _grid(self):
        d, _, W = _class_grid(self.classes, self.n_bins, self.span)
        return d, W

    def predict(self, X, return_std: bool = False):
        from meltcast.models.farr_groot import farr_groot_phi

        X = self._check_X(X)
        d, W = self._grid
        phi = np.asarray(farr_groot_phi(d, self._mass_to_volume(X) @ W), dtype=float).reshape(-1)
        return (phi, np.zeros_like(phi)) if return_std else phi

    def describe(self) -> dict:
        return {"name": self.name, "n_bins": self.n_bins, "span": self.span}
