"""A uniform, continuous map from the unit square onto (a bounded part of) the ternary simplex.

Optuna samples two independent numbers ``u = (u1, u2)`` in [0, 1]^2; :class:`SimplexMap` turns
them into a blend ``x`` (three mass fractions, summing to 1). The map is built so that

- uniform ``u`` gives ``x`` **uniform over the feasible region** (no bias toward the centre or the
  corners, unlike normalising three uniform numbers);
- every corner and edge of the region is reached (``u`` on the square's boundary);
- it is continuous, so nearby ``u`` mean nearby blends (which samplers such as TPE rely on).

Construction. The feasible region ``{x : sum x = 1, lo <= x <= hi}`` is a convex polygon with
vertices ``v0 .. v_{p-1}``. Fan it from ``v0`` into triangles ``(v0, v_k, v_{k+1})``. ``u2``
walks along the polygon's far boundary ``v1 -> v2 -> ... -> v_{p-1}``: each edge gets a share of
``[0, 1]`` proportional to its fan triangle's area, and is traversed linearly within its share.
``u1`` is the radial coordinate, ``x = v0 + sqrt(u1) (c(u2) - v0)`` where ``c(u2)`` is the
boundary point. On one triangle this is the classical area-preserving map (the ``sqrt`` corrects
for the triangle's area growing linearly with the distance from ``v0``; cf. Osada et al., ACM
Trans. Graph. 21 (2002) 807, eq. 1); the area shares make it uniform over the whole fan.

For the unbounded simplex with ``v0`` the pure-coarse corner:
``x = (1 - sqrt(u1), sqrt(u1) (1 - u2), sqrt(u1) u2)``.

Other numbers of classes (``k`` classes, ``k - 1`` numbers ``u``):

- ``k = 2``: the feasible segment, walked linearly by ``u1`` (uniform).
- ``k = 4, 5``: stick breaking. Class ``i`` takes ``x_i = a_i + t_i (b_i - a_i)`` of what is
  left, with ``t_i = 1 - (1 - u_i)^(1/m)`` (the quantile of Beta(1, m), ``m`` the classes still
  to come) and ``[a_i, b_i]`` the range that keeps the rest feasible under the bounds. Without
  bounds this is exactly uniform over the simplex (the marginals of a flat Dirichlet: Devroye,
  *Non-Uniform Random Variate Generation*, 1986, ch. XI.4); with bounds it is continuous and
  reaches the whole polytope but is not exactly uniform over it.
"""

from __future__ import annotations

import numpy as np

from meltcast.errors import MeltcastError

__all__ = ["SimplexMap", "ternary_xy"]

_EPS = 1e-12


class SimplexMap:
    """Uniform map of ``[0, 1]^(k-1)`` onto the blends allowed by per-class bounds.

    Parameters
    ----------
    lower, upper : (k,) float, optional
        Bounds on each class's mass fraction (k = 2 to 5 classes), in [0, 1]. Default: no bounds.
    names : sequence of str
        Class names, for error messages.

    Raises
    ------
    MeltcastError
        If the bounds leave no feasible blend.
    """

    def __init__(self, lower=None, upper=None, names=("S-3", "S-2", "S-1")):
        k = len(names)
        lo = np.zeros(k) if lower is None else np.asarray(lower, dtype=float)
        hi = np.ones(k) if upper is None else np.asarray(upper, dtype=float)
        for arr, what in ((lo, "lower"), (hi, "upper")):
            if arr.shape != (k,) or not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(arr > 1):
                raise MeltcastError(f"{what} bounds {arr.tolist()} must be {k} numbers in [0, 1]")
        for n, a, b in zip(names, lo, hi):
            if a > b:
                raise MeltcastError(f"bounds for {n}: minimum {a:g} is above maximum {b:g}")
        if lo.sum() > 1 + 1e-9:
            raise MeltcastError(f"bounds leave no feasible blend: minimum fractions sum to {lo.sum():g} > 1")
        if hi.sum() < 1 - 1e-9:
            raise MeltcastError(f"bounds leave no feasible blend: maximum fractions sum to {hi.sum():g} < 1")
        if not 2 <= k <= 5:
            raise MeltcastError(f"a blend space needs 2 to 5 classes, got {k}")
        self.lower, self.upper, self.names = lo, hi, tuple(names)
        self.k, self.dim = k, k - 1
        if k == 3:
            self.vertices = self._polygon(lo, hi)
            self._build()

    # -- geometry ------------------------------------------------------------------------------
    @staticmethod
    def _polygon(lo, hi) -> np.ndarray:
        """(p, 3) float: vertices of the feasible polygon, in counter-clockwise order."""
        pts = []
        for i in range(3):
            for j in range(3):
                if i == j:
                    continue
                m = 3 - i - j
                for a in (lo[i], hi[i]):
                    for b in (lo[j], hi[j]):
                        x = np.empty(3)
                        x[i], x[j], x[m] = a, b, 1.0 - a - b
                        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
                            pts.append(np.clip(x, lo, hi))
        P = np.unique(np.round(np.array(pts), 12), axis=0)
        # 2-D coordinates in the simplex plane, then sort by angle around the centroid.
        xy = _to_plane(P)
        c = xy.mean(axis=0)
        ang = np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0])
        P = P[np.argsort(ang)]
        # Start the fan at the vertex with the largest first fraction (the pure-coarse corner for
        # an unbounded simplex), so the default map is the textbook one.
        start = int(np.argmax(P[:, 0] - 1e-9 * np.arange(len(P))))
        return np.roll(P, -start, axis=0)

    def _build(self):
        V = self.vertices
        self.area = 0.0
        if len(V) >= 3:
            xy = _to_plane(V)
            tri = [_tri_area(xy[0], xy[k], xy[k + 1]) for k in range(1, len(V) - 1)]
            self.area = float(sum(tri))
        if self.area > _EPS:
            w = np.array(tri) / self.area
            self._mode = "fan"
            self._cum = np.concatenate([[0.0], np.cumsum(w)])
            self._cum[-1] = 1.0
        elif len(V) >= 2:
            # Degenerate region (a segment): walk it with u2; u1 is unused.
            xy = _to_plane(V)
            d = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)
            i, j = np.unravel_index(np.argmax(d), d.shape)
            self._mode, self._seg = "segment", (V[i], V[j])
        else:
            self._mode = "point"

    # -- the map -------------------------------------------------------------------------------
    def map(self, U) -> np.ndarray:
        """(n, k) blends for ``U (n, k - 1)`` in [0, 1] (any number of classes)."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        if U.shape[1] != self.dim:
            raise MeltcastError(f"{self.k} classes need {self.dim} numbers per blend, got {U.shape[1]}")
        if self.k == 3:
            return self(U[:, 0], U[:, 1])
        U = np.clip(U, 0.0, 1.0)
        lo, hi, k = self.lower, self.upper, self.k
        x = np.zeros((U.shape[0], k))
        rem = np.ones(U.shape[0])
        for i in range(k - 1):
            a = np.maximum(lo[i], rem - hi[i + 1:].sum())
            b = np.minimum(hi[i], rem - lo[i + 1:].sum())
            b = np.maximum(a, b)
            m = k - 1 - i
            t = U[:, i] if k == 2 else 1.0 - (1.0 - U[:, i]) ** (1.0 / m)
            x[:, i] = a + t * (b - a)
            rem = rem - x[:, i]
        x[:, -1] = np.maximum(rem, 0.0)
        x = np.clip(x, lo, hi)
        return x / x.sum(axis=1, keepdims=True)

    def __call__(self, u1, u2=None) -> np.ndarray:
        """Blend(s) for ``u1, u2`` in [0, 1] (three classes): ``(3,)`` for scalars, ``(n, 3)``
        for arrays. Two classes take ``u1`` alone; for any ``k`` see :meth:`map`."""
        if self.k != 3:
            scalar = np.ndim(u1) == 0
            if self.k == 2 and u2 is None:
                x = self.map(np.atleast_1d(np.asarray(u1, float))[:, None])
                return x[0] if scalar else x
            raise MeltcastError(f"{self.k} classes: use SimplexMap.map with {self.dim} numbers per blend")
        scalar = np.ndim(u1) == 0 and np.ndim(u2) == 0
        u1 = np.clip(np.atleast_1d(np.asarray(u1, dtype=float)), 0.0, 1.0)
        u2 = np.clip(np.atleast_1d(np.asarray(u2, dtype=float)), 0.0, 1.0)
        u1, u2 = np.broadcast_arrays(u1, u2)
        V = self.vertices
        if self._mode == "point":
            x = np.repeat(V[:1], u1.size, axis=0)
        elif self._mode == "segment":
            a, b = self._seg
            x = a[None, :] + u2[:, None] * (b - a)[None, :]
        else:
            k = np.clip(np.searchsorted(self._cum, u2, side="right") - 1, 0, len(V) - 3)
            t = (u2 - self._cum[k]) / np.maximum(self._cum[k + 1] - self._cum[k], _EPS)
            t = np.clip(t, 0.0, 1.0)
            c = V[k + 1] * (1.0 - t)[:, None] + V[k + 2] * t[:, None]
            x = V[0][None, :] + np.sqrt(u1)[:, None] * (c - V[0][None, :])
        x = np.clip(x, self.lower, self.upper)
        x /= x.sum(axis=1, keepdims=True)  # round-off only: every x is already on the plane
        return x[0] if scalar else x

    def sample(self, n: int, seed: int | None = None) -> np.ndarray:
        """(n, 3) float: ``n`` blends uniform over the feasible region."""
        rng = np.random.default_rng(seed)
        if self.k != 3:
            return self.map(rng.random((n, self.dim)))
        return self(rng.random(n), rng.random(n))

    def grid(self, n: int = 40) -> np.ndarray:
        """(~n^2, 3) float: a regular grid in ``u`` mapped onto the region (includes corners).
        Two classes: ``n`` points along the segment; four or five: ``min(n^(k-1), 4096)`` points
        of a Sobol sequence (seed 0) plus the corners of the ``u`` cube."""
        if self.k == 2:
            return self.map(np.linspace(0.0, 1.0, n)[:, None])
        if self.k > 3:
            import itertools

            from scipy.stats import qmc

            m = int(min(n ** self.dim, 4096))
            U = qmc.Sobol(self.dim, scramble=True, seed=0).random(2 ** int(np.ceil(np.log2(m))))
            corners = np.array(list(itertools.product((0.0, 1.0), repeat=self.dim)))
            return np.unique(np.round(self.map(np.vstack([corners, U])), 12), axis=0)
        g = np.linspace(0.0, 1.0, n)
        U1, U2 = np.meshgrid(g, g)
        return np.unique(np.round(self(U1.ravel(), U2.ravel()), 12), axis=0)

    def contains(self, x, tol: float = 1e-9) -> np.ndarray:
        """Whether each blend of ``x`` ((n, 3) or (3,)) lies in the feasible region."""
        x = np.atleast_2d(x)
        return (np.all(x >= self.lower - tol, axis=1) & np.all(x <= self.upper + tol, axis=1)
                & (np.abs(x.sum(axis=1) - 1.0) <= tol))


def ternary_xy(x) -> np.ndarray:
    """Barycentric -> Cartesian: ``(n, 3)`` (or ``(3,)``) fractions to ``(n, 2)`` points in an
    equilateral triangle of unit side. The one ternary transform of meltcast: every ternary
    figure (report HTML and PNG, the figures stored for the dashboard) and the GP's barycentric
    features use it, so they all share one orientation.

    Orientation, in blend order (``HMX_CLASSES``: S-3 coarse, S-2 medium, S-1 fine):

    - column 0 (S-3) at the bottom left ``(0, 0)``;
    - column 1 (S-2) at the bottom right ``(1, 0)``;
    - column 2 (S-1) at the top ``(1/2, sqrt(3)/2)``.

    A point's distance from the edge opposite a corner is, in units of the triangle's height,
    that corner's fraction.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    if x.shape[-1] != 3:
        raise MeltcastError(f"ternary_xy needs 3 fractions per blend, got shape {x.shape}")
    return np.column_stack([x[:, 1] + 0.5 * x[:, 2], (np.sqrt(3) / 2) * x[:, 2]])


_to_plane = ternary_xy  # the name SimplexMap's geometry (and its tests) use


def _tri_area(a, b, c) -> float:
    return 0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
