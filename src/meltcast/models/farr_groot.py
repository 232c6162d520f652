"""Random close packing fraction of polydisperse hard spheres by Farr & Groot's 1-D mapping.

What this module is for
-----------------------
meltcast needs the maximum packing density Phi_m of a blend of crystal grades. The CPM
(:mod:`meltcast.models.cpm`) is the main model; this module is an independent estimate that
treats every particle as a frictionless hard **sphere** and has a single constant, fixed once by
the monodisperse value. :func:`farr_groot_phi` takes binned size distributions (diameters and the
solid-volume fraction in each bin) and returns the predicted random close packing fraction.

The method (Farr and Groot 2009; applied to lognormals by Farr 2013)
--------------------------------------------------------------------
1. **From spheres to rods.** A straight line drawn through a packing cuts the spheres into chords
   (rods). Spheres of bin ``i`` (diameter ``D_i``, solid-volume fraction ``y_i``) have a number
   density proportional to ``y_i / D_i**3`` and a cross-section proportional to ``D_i**2``, so the
   line meets them at a rate ``lambda_i ~ y_i / D_i`` per unit length. A sphere hit at a uniformly
   random impact point gives a chord of length ``L`` with density::

       p_i(L) = 2 L / D_i**2,   0 < L <= D_i        (mean chord 2 D_i / 3)

   The length of line inside bin ``i`` is then ``~ lambda_i * 2 D_i / 3 ~ y_i``: the line fraction
   equals the volume fraction (Delesse-Rosiwal), so the packing fraction of the rods on the line
   *is* the 3-D packing fraction. The rods of all bins form one pool, counted by
   ``nu(L) = sum_i lambda_i p_i(L)``.
2. **Packing the rods, longest first.** All rods, whatever sphere they came from, are sorted by
   length and placed in descending order. A placed rod of length ``L`` must keep a free length
   ``f L`` beside it. The free stretches of line ("gaps") form a multiset; each new rod takes the
   **largest** gap ``g``:

   - if ``g >= (1 + 2 f) L`` the rod fits: ``g`` is replaced by the gaps ``f L`` and
     ``g - (1 + f) L``, and the line keeps its length;
   - otherwise the line is lengthened by ``(1 + 2 f) L - g`` and ``g`` is replaced by two gaps
     ``f L``.

   The first rod starts the line with one gap ``f L``. The packing fraction is the rod length over
   the final line length, ``Phi = sum(L) / X``.
3. **The constant.** ``f`` is the only parameter. Equal spheres still give a spread of chords
   (``p(L) = 2L/D**2``), and with ``f = 0.76535`` they pack at ``Phi = 0.6435``, the monodisperse
   value of the method (Farr 2013: his fitted formula for a single lognormal of width ``sigma``
   equals ``1 - 0.57 + 0.2135 = 0.6435`` at ``sigma = 0``).

Exact behaviour built in: Phi depends only on diameter ratios (scale invariance); splitting a bin
into bins of the same diameter changes nothing; for two sizes of infinitely different diameter the
two straight branches of the exact limit, ``Phi = p / (1 - x)`` (fines filling the voids of the
coarse packing) and ``Phi = 1 / (1 - x + x / p)`` (coarse spheres as filler in a fine packing),
are reproduced to about 1e-3 away from the optimum; at the optimum fine fraction
``x* = (1 - p) / (2 - p)`` the cusp ``1 - (1 - p)**2 = 0.873`` is rounded off to about 0.860.

How it is evaluated here
------------------------
Instead of simulating a finite set of random rods (the original algorithm, one realisation per
call), the rod sequence is taken in its continuum limit: chord lengths are cut into geometric
levels (ratio ``LEVEL_RATIO``) from the largest diameter down, each level holding the exact count
and length of the chords of all bins that fall in it, and the gap multiset is kept as counts and
total lengths in geometric buckets (ratio ``GAP_RATIO``). All rods of a level are identical, so
the greedy rule is applied to whole groups of rods and gaps at once. This is deterministic, smooth
in the inputs, and agrees with a direct rod-by-rod simulation of the same rule to about 1e-4 (the
discretisation error is of order ``(LEVEL_RATIO - 1) / 100``); equal spheres give 0.64347.

Validation (tests/test_farr_groot.py): monodisperse 0.6435; scale invariance; the exact
infinite-size-ratio branches; single lognormals against Farr's (2013) fitted curve (agreement
better than 5e-4 for ``sigma <= 1.5``) and against the empirical fit of Desmond & Weeks (2014).

Units and range
---------------
Diameters in any consistent unit (only ratios matter), positive and finite. Fractions are solid
volume fractions (dimensionless). Any number of bins and any size ratio are accepted; the cost
grows with ``log(D_max / D_min)`` (about 1 ms per distribution for a size span of 1000).
Results lie in ``[0.6435, 1)``; they describe frictionless spheres in random close packing, not
faceted crystals or a particular compaction protocol.

Sources
-------
- R. S. Farr and R. D. Groot, "Close packing density of polydisperse hard spheres",
  J. Chem. Phys. 131, 244104 (2009); arXiv:0912.0852.
- R. S. Farr, "Random close packing fractions of lognormal distributions of hard spheres",
  Powder Technol. 245, 28-34 (2013); arXiv:1306.1442 (reference code: spherepack1d,
  sourceforge.net/projects/spherepack1d).
- K. W. Desmond and E. R. Weeks, "Influence of particle size distribution on random close packing
  of spheres", Phys. Rev. E 90, 022204 (2014) (independent check only).

Provenance note: the full text of the two papers was not at hand when this module was written.
The chord mapping, the longest-first greedy rule and ``f`` were reconstructed, then checked
numerically against Farr's (2013) fitted single-lognormal formula (quoted from memory; it agrees
with this module to better than 5e-4 over ``0 <= sigma <= 1.5``, which a wrong rule or a wrongly
remembered formula would not do), and against the exact infinite-size-ratio branches. Confirm the
rule against the papers or spherepack1d before relying on details such as the rounded cusp.
"""

from __future__ import annotations

import math

import numpy as np

from meltcast.errors import MeltcastError

__all__ = ["farr_groot_phi", "FREE_LENGTH", "PHI_MONO", "LEVEL_RATIO", "GAP_RATIO"]

#: Free length kept beside a rod, as a multiple of the rod's length (the method's one constant).
#: Fixed so that equal spheres pack at PHI_MONO in the continuum limit.
FREE_LENGTH = 0.76535

#: Random close packing fraction of equal spheres given by the method (Farr 2013).
PHI_MONO = 0.6435

#: Ratio between successive chord-length levels (discretisation of the rod sequence).
LEVEL_RATIO = 1.02

#: Ratio between successive gap-size buckets.
GAP_RATIO = 1.02

#: Chords shorter than this fraction of the smallest diameter are lumped into one last level.
_CHORD_FLOOR = 0.02

_SUM_TOL = 1e-6


def farr_groot_phi(diameters, volume_fractions):
    """Random close packing fraction of a polydisperse sphere mixture (Farr & Groot 2009).

    Parameters
    ----------
    diameters : (m,) array_like of float
        Bin diameters, any consistent length unit (only ratios matter); positive and finite.
        Repeated diameters are allowed.
    volume_fractions : (m,) or (n, m) array_like of float
        Solid-volume fraction of each bin; each row non-negative and summing to 1 (to 1e-6; rows
        are renormalised). Bins of zero weight are allowed and ignored.

    Returns
    -------
    float or (n,) ndarray of float
        Predicted random close packing fraction (solid volume / total volume): a float for 1-D
        ``volume_fractions``, one value per row for 2-D input. Equal spheres give 0.6435; any
        polydispersity gives more, up to 1.

    Raises
    ------
    ValueError
        (:class:`meltcast.errors.MeltcastError`) for a non-positive or non-finite diameter,
        mismatched shapes, or a row that is negative, non-finite or does not sum to 1.

    Notes
    -----
    Spheres of bin ``i`` meet a random line at a rate ``lambda_i ~ y_i / D_i`` and leave chords
    with density ``2 L / D_i**2`` on ``(0, D_i]``. All chords are placed longest first; each takes
    the largest gap ``g`` and, with ``f = FREE_LENGTH``, either fits (``g >= (1 + 2f) L``: ``g`` ->
    ``f L`` + ``g - (1 + f) L``) or lengthens the line by ``(1 + 2f) L - g`` (``g`` -> two gaps
    ``f L``). ``Phi = sum(L) / X`` with ``X`` the final line length. The chord sequence is
    evaluated in its continuum limit on geometric levels; see the module docstring for the
    derivation, the accuracy (about 1e-4) and the sources.

    Examples
    --------
    >>> round(farr_groot_phi([1.0], [1.0]), 4)
    0.6435
    >>> farr_groot_phi([10.0, 1.0], [[0.5, 0.5], [0.8, 0.2]]).shape
    (2,)
    """
    d = np.asarray(diameters, dtype=float)
    if d.ndim != 1 or d.size == 0:
        raise MeltcastError(f"diameters must be a non-empty 1-D array, got shape {d.shape}")
    bad = np.flatnonzero(~(np.isfinite(d) & (d > 0)))
    if bad.size:
        i = int(bad[0])
        raise MeltcastError(f"diameters[{i}] = {float(d[i])!r} must be positive and finite")
    y = np.asarray(volume_fractions, dtype=float)
    scalar = y.ndim == 1
    Y = y[None, :] if scalar else y
    if Y.ndim != 2 or Y.shape[1] != d.size:
        raise MeltcastError(
            f"volume_fractions must have shape ({d.size},) or (n, {d.size}), got {y.shape}"
        )
    if not np.all(np.isfinite(Y)):
        r, k = (int(v[0]) for v in np.nonzero(~np.isfinite(Y)))
        raise MeltcastError(f"volume fraction {float(Y[r, k])!r} (row {r}, bin {k}) must be finite")
    if np.any(Y < 0):
        r, k = (int(v[0]) for v in np.nonzero(Y < 0))
        raise MeltcastError(f"volume fraction {float(Y[r, k])!r} (row {r}, bin {k}) must be >= 0")
    sums = Y.sum(axis=1)
    off = np.flatnonzero(np.abs(sums - 1.0) > _SUM_TOL)
    if off.size:
        r = int(off[0])
        raise MeltcastError(f"volume fractions of row {r} sum to {float(sums[r])!r}, expected 1")
    Y = Y / sums[:, None]

    out = np.empty(Y.shape[0])
    # Rows with the same largest and smallest occupied bin share one chord-level grid.
    pos = Y > 0
    big = np.where(pos, d[None, :], -np.inf).max(axis=1)
    small = np.where(pos, d[None, :], np.inf).min(axis=1)
    keys = np.stack([big, small], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = np.asarray(inverse).reshape(-1)
    for g, (dmax, dmin) in enumerate(uniq):
        rows = np.flatnonzero(inverse == g)
        counts, lengths = _chord_levels(d, Y[rows], dmax, dmin)
        for j, r in enumerate(rows):
            out[r] = _pack_rods(counts[j], lengths[j], dmax)
    return float(out[0]) if scalar else out


def _chord_levels(d, Y, dmax, dmin):
    """Chord counts and total chord lengths per geometric level, for rows sharing one grid.

    Level ``k`` holds chords with ``e[k+1] < L <= e[k]``, ``e[k] = dmax * LEVEL_RATIO**-k``; the
    last level reaches down to 0. Returns two ``(n, K)`` arrays (count and length per level, up
    to a common factor per row), longest level first.
    """
    n_lev = max(1, math.ceil(math.log(dmax / (_CHORD_FLOOR * dmin)) / math.log(LEVEL_RATIO)))
    edges = dmax * LEVEL_RATIO ** -np.arange(n_lev + 1.0)
    edges[-1] = 0.0
    # For a sphere of diameter D the fraction of chords shorter than L is (min(L, D) / D)**2 and
    # their share of the chord length is (min(L, D) / D)**3.
    u = np.minimum(edges[None, :], d[:, None]) / d[:, None]
    u2 = u * u
    u3 = u2 * u
    rate = Y / d[None, :]  # lambda_i, chords per unit line length (common factor dropped)
    counts = rate @ (u2[:, :-1] - u2[:, 1:])
    lengths = (rate * d[None, :]) @ ((2.0 / 3.0) * (u3[:, :-1] - u3[:, 1:]))
    return counts, lengths


def _pack_rods(counts, lengths, dmax):
    """Greedy longest-first packing of the chord levels; returns sum(L) / X for one row.

    Gaps are kept as (count, total length) in geometric buckets; bucket ``j`` holds sizes in
    ``(top_size * GAP_RATIO**-(j+1), top_size * GAP_RATIO**-j]``. Every gap is at least ``f`` times
    the current rod length, and the largest gap never grows, so the scan only moves down.
    """
    f = FREE_LENGTH
    a = 1.0 + f
    b = 1.0 + 2.0 * f
    top_size = f * dmax * (1.0 + 1e-12)
    log_r = math.log(GAP_RATIO)
    occupied = counts > 0
    if not np.any(occupied):  # pragma: no cover - a valid row always has chords
        return PHI_MONO
    shortest = float(np.min(lengths[occupied] / counts[occupied]))
    n_buckets = int(math.log(top_size / (f * shortest)) / log_r) + 2
    cnt = [0.0] * (n_buckets + 1)
    tot = [0.0] * (n_buckets + 1)
    last = n_buckets

    def bucket(size):
        j = int(math.log(top_size / size) / log_r)
        return j if j < last else last

    head = last + 1  # first possibly non-empty bucket (largest gaps); > last means no gaps yet
    line = 0.0  # total line length X
    rods = 0.0  # total rod length
    for c_k, l_k in zip(counts.tolist(), lengths.tolist()):
        if c_k <= 0.0:
            continue
        ell = l_k / c_k  # all rods of this level have this length
        rods += l_k
        left = c_k  # rods of this level still to place
        new_gaps = 0.0  # gaps of size f * ell created by this level
        a_ell = a * ell
        b_ell = b * ell
        while left > 0.0:
            while head <= last and cnt[head] <= 0.0:
                head += 1
            if head > last:
                # No gap left but those this level made itself (size f*ell < (1+2f)*ell): each
                # rod lengthens the line by (1+2f)*ell - f*ell and adds one gap net.
                line += left * a_ell
                new_gaps += left
                break
            n = cnt[head]
            size = tot[head] / n
            if size >= b_ell:
                # The rods fit. A gap stays the largest while it is above the bucket's lower
                # edge, so whole rounds of one rod per gap are applied at once.
                floor_size = top_size * math.exp(-(head + 1) * log_r)
                limit = b_ell if b_ell > floor_size else floor_size
                rounds = max(1.0, math.floor((size - limit) / a_ell) + 1.0)
                used = min(left, n * rounds)
                tot[head] -= used * a_ell
                new_gaps += used
                left -= used
                j = bucket(tot[head] / n)
                if j > head:
                    cnt[j] += n
                    tot[j] += tot[head]
                    cnt[head] = 0.0
                    tot[head] = 0.0
            else:
                # Too small: each rod takes one such gap and lengthens the line.
                used = n if n <= left else left
                line += used * b_ell - (tot[head] if used == n else used * size)
                new_gaps += 2.0 * used
                left -= used
                if used == n:
                    cnt[head] = 0.0
                    tot[head] = 0.0
                else:
                    cnt[head] -= used
                    tot[head] -= used * size
        j = bucket(f * ell)
        cnt[j] += new_gaps
        tot[j] += new_gaps * f * ell
        if j < head:
            head = j
    return rods / line
