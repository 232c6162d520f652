"""de Larrard's compressible packing model (CPM) for blends of polydisperse particle classes.

The CPM predicts the packing density of a dry granular mix from the sizes, the volume fractions
and the *residual packing density* beta of each monosized fraction, through two binary
interaction effects (loosening of a dominant coarse skeleton by finer grains, and the wall effect
of coarser grains on a dominant fine fraction) and a compaction index K that says how much energy
the packing process spends.

Notation (shapes: n blends, m size bins over all classes, sorted coarse to fine)
------------------------------------------------------------------------------
- ``y`` (n, m): solid-volume fraction of each bin, rows sum to 1.
- ``beta`` (m,): residual (virtual) packing density of each monosized bin.
- Virtual packing density with bin i dominant::

      gamma_i = beta_i / (1 - sum_{j coarser} [1 - beta_i + b_ij beta_i (1 - 1/beta_j)] y_j
                            - sum_{j finer}   [1 - a_ij beta_i / beta_j] y_j)

  with ``a_ij = sqrt(1 - (1 - d_j/d_i)^1.02)`` (loosening, j finer) and
  ``b_ij = 1 - (1 - d_i/d_j)^1.50`` (wall effect, j coarser). Both are 1 for equal sizes and 0
  for infinitely different sizes. The denominator is linear in ``y``: ``1 - y @ M.T`` with a
  constant (m, m) matrix ``M``, which makes a batch of blends one matrix product.
- Actual packing density Phi solves the compaction equation::

      K = sum_i (y_i / beta_i) / (1/Phi - 1/gamma_i)

  For one monosized fraction this gives the identity ``Phi = beta K / (1 + K)``.

Source: F. de Larrard, *Concrete Mixture Proportioning: a scientific approach*, E & FN Spon,
London 1999, chapter 1 (CPM; eqs. for a_ij, b_ij with exponents 1.02 and 1.50; compaction
indices: simple pouring 4.1, rodding 4.5, vibration 4.75, vibration + 10 kPa compression 9).
Sedran & de Larrard, "RENE-LCPC: un logiciel pour optimiser la granularite des materiaux de genie
civil", Bull. LCPC 194 (1994), gives the same equations.

Container wall effect (optional): a layer of half a grain next to a wall packs looser. de Larrard
(1999, section 1.2.5) corrects each beta_i by the perturbed volume fraction
``f_i = 1 - (1 - d_i / D)^2`` of a cylinder of diameter D, ``beta_i' = beta_i (1 - (1 - k_w) f_i)``
with ``k_w = 0.88``.

Units: sizes in any consistent unit (meltcast passes micrometres); packing densities are solid
volume fractions (dimensionless).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["cpm_interaction_matrix", "cpm_virtual_packing", "cpm_packing_density", "cpm_packing_density_many",
           "CompactionIndex"]


class CompactionIndex:
    """Compaction indices K of de Larrard (1999, Table 1.x), by packing protocol."""

    POURING = 4.1
    RODDING = 4.5
    VIBRATION = 4.75
    VIBRATION_COMPRESSION = 9.0


def cpm_interaction_matrix(d: np.ndarray, beta: np.ndarray, *, ratio_exponent=None,
                           loosening=None) -> np.ndarray:
    """(m, m) float: the matrix M with ``gamma_i = beta_i / (1 - (M @ y)_i)``.

    Parameters
    ----------
    d : (m,) float
        Bin diameters (any unit, > 0).
    beta : (m,) float
        Residual packing densities of the monosized bins, in (0, 1).
    ratio_exponent : callable, optional
        Not de Larrard's: the correction fitted to binary DEM pours
        (:class:`meltcast.models.interaction.BinaryInteraction`): maps the (m, m) size ratios
        ``x`` (smaller over larger, <= 1) to exponents ``p`` and evaluates both interaction
        functions at ``x^p``. None: de Larrard's functions.
    loosening : (m,) float, optional
        The same correction's cohesive term: a share ``s_j`` in [0, 1] by which a finer bin j
        loosens a coarser one as if it were of its size, ``a_ij -> a_ij + (1 - a_ij) s_j``.
        None: none.
    """
    s = None if loosening is None else np.asarray(loosening, dtype=float)[None, :]
    return cpm_interaction_matrices(d, np.asarray(beta, dtype=float)[None, :], ratio_exponent=ratio_exponent,
                                    loosenings=s)[0]


def cpm_virtual_packing(y: np.ndarray, beta: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(n, m) float: virtual packing density gamma_i of each bin as the dominant one."""
    denom = 1.0 - y @ M.T
    with np.errstate(divide="ignore"):
        return np.where(denom > 0.0, beta / np.maximum(denom, 1e-300), np.inf)


def cpm_packing_density(y: np.ndarray, beta: np.ndarray, M: np.ndarray, K: float, iters: int = 60) -> np.ndarray:
    """(n,) float: CPM actual packing density for a batch of gradings.

    Solves ``K = sum_i c_i / (s - t_i)`` for ``s = 1/Phi`` with ``c_i = y_i / beta_i`` and
    ``t_i = 1/gamma_i``. The right-hand side decreases monotonically in ``s`` on
    ``(max t_i, inf)``, and ``s`` is bracketed by ``[t_max, t_max + sum(c)/K]``, so bisection
    converges unconditionally (60 halvings: relative precision ~1e-18 of the bracket).

    Parameters
    ----------
    y : (n, m) float
        Volume fractions of the bins (rows sum to 1, >= 0).
    beta : (m,) float
    M : (m, m) float
        From :func:`cpm_interaction_matrix`.
    K : float
        Compaction index (> 0).
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    gamma = cpm_virtual_packing(y, beta, M)
    present = y > 0.0
    c = np.where(present, y / beta, 0.0)
    t = np.where(present, 1.0 / gamma, 0.0)
    t_max = t.max(axis=1)
    lo = t_max.copy()
    hi = t_max + c.sum(axis=1) / K
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(present, c / (mid[:, None] - t), 0.0).sum(axis=1)
        too_dense = g > K  # s too small, i.e. Phi too large
        lo = np.where(too_dense, mid, lo)
        hi = np.where(too_dense, hi, mid)
    return 1.0 / hi


def cpm_interaction_matrices(d: np.ndarray, betas: np.ndarray, *, ratio_exponent=None,
                             loosenings=None) -> np.ndarray:
    """(q, m, m): :func:`cpm_interaction_matrix` for each of ``q`` rows of residual packings
    ``betas (q, m)`` (and of loosening shares ``loosenings (q, m)``), in one vectorised pass: the
    size-ratio terms are computed once, since only ``beta`` and the shares vary between rows."""
    # de Larrard's loosening a(d_j/d_i) for finer j and wall effect b(d_i/d_j) for coarser j
    d = np.asarray(d, dtype=float)
    B = np.atleast_2d(np.asarray(betas, dtype=float))
    di, dj = d[:, None], d[None, :]
    finer, coarser = dj < di, dj > di
    ratio_f = np.where(finer, dj / di, 1.0)
    ratio_c = np.where(coarser, di / dj, 1.0)
    if ratio_exponent is not None:
        ratio_f = ratio_f ** ratio_exponent(ratio_f)
        ratio_c = ratio_c ** ratio_exponent(ratio_c)
    a = np.sqrt(1.0 - (1.0 - ratio_f) ** 1.02)[None, :, :]
    if loosenings is not None:
        s = np.atleast_2d(np.asarray(loosenings, dtype=float))[:, None, :]
        a = a + (1.0 - a) * s
    b = (1.0 - (1.0 - ratio_c) ** 1.50)[None, :, :]
    bi, bj = B[:, :, None], B[:, None, :]
    # Equal sizes (including i == j): both expressions reduce to 1 - beta_i / beta_j (0 on the
    # diagonal), so the matrix is continuous across bins of different classes at the same size.
    M = np.where(coarser[None], 1.0 - bi + b * bi * (1.0 - 1.0 / bj), 1.0 - a * bi / bj)
    idx = np.arange(d.size)
    M[:, idx, idx] = 0.0
    return M


def cpm_packing_density_many(y: np.ndarray, betas: np.ndarray, Ms: np.ndarray, K: float,
                             bisections: int = 6, newton: int = 6) -> np.ndarray:
    """(n, q) float: :func:`cpm_packing_density` of ``n`` gradings under each of ``q`` sets of
    residual packings ``betas (q, m)`` with their matrices ``Ms (q, m, m)``, vectorised.

    Same equation and bracket as :func:`cpm_packing_density`; ``bisections`` halvings, then
    Newton steps from the bracket's left end. ``g(s) = sum_i c_i / (s - t_i)`` is convex and
    decreasing on ``(max t_i, inf)``, so Newton's iterates from a point left of the root stay
    left of it and converge monotonically (quadratically near it): after 6 halvings and 6 steps
    the result agrees with 60 halvings to 1e-12 (tests/test_bridge.py checks it on random gradings).

    Cost: 12 ms for 97 gradings x 84 sets x 45 bins (the blocks `optimize`'s feasibility scan and
    report map evaluate), against 34 ms with the sum over bins by ``np.einsum`` and a masked
    temporary at every pass (2026-12-25; the results moved by at most 3e-16 relative, the BLAS
    sum's other order)."""
    y = np.atleast_2d(np.asarray(y, dtype=float))  # (n, m)
    betas = np.atleast_2d(betas)  # (q, m)
    denom = 1.0 - np.matmul(y, np.swapaxes(Ms, 1, 2))  # (q, n, m): 1 - sum_j M_ij y_j, by BLAS
    present = (y > 0.0)[None, :, :]
    # t = 1/gamma; a bin whose denominator is <= 0 has gamma = inf, t = 0 (it never binds)
    t = np.where(present & (denom > 0.0), denom / betas[:, None, :], 0.0)
    c = np.where(present, y[None, :, :] / betas[:, None, :], 0.0)
    t_max = t.max(axis=2)
    lo = t_max.copy()
    hi = t_max + c.sum(axis=2) / K
    # Every iterate s stays right of t_max >= t, so s - t > 0 in every bin; an absent bin has
    # c = 0 and adds exactly zero, and needs no mask. Two buffers of the (q, n, m) size, written
    # in place, instead of fresh temporaries at each pass.
    a = np.empty_like(t)
    b = np.empty_like(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            np.subtract(mid[:, :, None], t, out=a)
            np.divide(c, a, out=a)  # c / (s - t)
            too_dense = a.sum(axis=2) > K
            lo = np.where(too_dense, mid, lo)
            hi = np.where(too_dense, hi, mid)
        s = np.where(lo > t_max, lo, 0.5 * (lo + hi))  # strictly right of the pole
        for _ in range(newton):
            np.subtract(s[:, :, None], t, out=a)
            np.divide(1.0, a, out=a)  # r = 1 / (s - t)
            np.multiply(c, a, out=b)  # c r
            g = b.sum(axis=2) - K
            np.multiply(b, a, out=b)  # c r^2
            dg = -b.sum(axis=2)
            step = np.where(dg < 0, g / dg, 0.0)
            s = np.clip(s - step, lo, hi)
    return (1.0 / s).T


@dataclass(frozen=True)
class _Grid:
    """Bins of all classes, flattened coarse to fine, with the class-to-bin weights."""

    d: np.ndarray  # (m,)
    beta: np.ndarray  # (m,)
    W: np.ndarray  # (k, m): volume fraction of each class's solids in each bin
    M: np.ndarray  # (m, m)
