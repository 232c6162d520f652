"""Rigid clumps of overlapping spheres that stand for non-spherical crystals in the DEM.

The DEM engine packs a non-spherical HMX crystal as a rigid *clump* (multi-sphere particle): a set
of overlapping spheres fixed in one body frame. The spheres only carry the contact geometry; the
mass, the centre of mass and the inertia are those of the **true** crystal mesh, so a clump
template stores both (:class:`ClumpTemplate`).

Body frame
----------
The origin is the centre of mass of the true mesh (uniform density) and the axes are its principal
axes of inertia, sorted so that the principal moments ascend (``I1 <= I2 <= I3``; axis 1 is the
"long" axis of an elongated crystal). Each axis is signed so that its largest mesh-frame component
is positive and the frame is right-handed. A mesh-frame point ``x`` has body coordinates
``(x - origin) @ rotation`` (``rotation``'s columns are the principal axes in the mesh frame).

Generators
----------
:func:`medial_axis_clump`
    The study's method, in the spirit of Taghavi (2011), the "bubble pack" behind PFC's clump
    template generator: approximate the medial axis by the Voronoi vertices of dense surface
    samples (circumcentres of the Delaunay tetrahedra that fall inside the body; Amenta, Choi and
    Kolluri 2001), give each the radius of the largest sphere centred there that stays inside (its
    exact distance to the mesh), then select spheres largest first, subject to the size ratio
    ``rho`` and the intersection-angle limit ``theta`` (convention below).
:func:`greedy_inscribed_clump`
    An independent cross-check on a voxel grid: interior by scan-line parity, inscribed radius by
    the Euclidean distance transform, candidates at the centres of maximal balls, largest first,
    each accepted only if it covers enough voxels that no placed sphere covers yet.

Intersection angle
------------------
For two spheres ``(c1, r1)`` and ``(c2, r2)`` whose surfaces cross, let ``alpha`` be the angle
between the two radii drawn to a point of the intersection circle,
``cos(alpha) = (r1^2 + r2^2 - d^2) / (2 r1 r2)`` with ``d = |c1 - c2|``. The **intersection
angle** used here is its supplement, ``theta_12 = 180 deg - alpha``, the opening angle of the
crease that the two spheres leave in the clump surface: ``theta_12 = 0`` for spheres that just
touch (a cusp), ``90 deg`` when the radii meet at a right angle, and ``180 deg`` when one sphere is
internally tangent to the other (no crease: complete overlap). Disjoint spheres count as ``0``,
nested ones as ``180``. A candidate is accepted only if ``theta_12 <= theta`` against every sphere
already accepted, so ``theta`` is an *upper bound on the overlap*: a larger ``theta`` admits more
strongly overlapping spheres, hence more spheres and a smoother clump, which is how the bubble-pack
angle behaves (values near 180 deg give the most pebbles). With the raw ``alpha`` the same bound
would read ``alpha >= 180 deg - theta``; we use the supplement so that the parameter grows with
the number of spheres, as the study's ``theta = 160 deg`` presumes.

Geometry kernels
----------------
No spatial index package is assumed (trimesh's ``contains`` and ``nearest`` need ``rtree``).
Point-to-mesh distances are exact: the closest point on each candidate triangle follows Ericson
(2005, sec. 5.1.5); candidates are pruned with a certified lower bound, ``max(|plane distance|,
|centroid distance| - triangle circumradius about its centroid)``, so a triangle is skipped only if
it cannot be closer. The sign comes from the angle-weighted pseudo-normal of the closest feature
(face, edge or vertex), which is exact for closed, consistently oriented meshes (Baerentzen and
Aanaes 2005). Cost is ``O(n_points * n_faces)`` dense BLAS work plus a few exact tests per point.

Fidelity metrics (:func:`clump_metrics`)
----------------------------------------
- ``volume_ratio``: volume of the *union* of the spheres over the mesh volume, by randomised
  quasi-Monte Carlo (4 independent Owen-scrambled Sobol' sets in the clump's bounding box). The
  spread of the 4 replicates gives ``volume_ratio_stderr``. With the default 2^16 points the
  error is about 2e-4 to 6e-4 (rms over 20 seeds: 5.4e-4 for one sphere filling half its box,
  2.0e-4 for two overlapping spheres, both against exact volumes), matching the reported
  standard error.
- ``rms_deviation`` and ``hausdorff``: symmetric surface distances between the clump's outer
  (exposed) surface and the mesh surface, relative to the volume-equivalent diameter. Mesh
  samples are area-weighted (scrambled Sobol' in face-and-barycentric space); clump samples are
  Fibonacci lattices on each sphere, in proportion to its area, rotated at random, keeping only the
  points not buried inside another sphere. Distances from clump samples to the mesh are exact;
  from mesh samples to the union of spheres they are exact (``min_j |p - c_j| - r_j``) whenever the
  sample lies outside the union and otherwise come from the nearest exposed clump sample (error
  below the clump sampling spacing). Being a maximum over samples, ``hausdorff`` underestimates the
  true value by at most about the sampling spacing ``surface_sample_spacing`` (also reported,
  relative to ``d_eq``); ``rms_deviation`` is an unbiased-in-the-limit area average with a
  relative sampling error of order ``1/sqrt(n_samples)``.
- ``max_protrusion``: the largest depth by which a sphere pokes out of the mesh (exact; zero for
  both generators here, whose radii are exact inscribed radii), relative to ``d_eq``.

Sources
-------
- R. Taghavi, "Automatic clump generation based on mid-surface", Proc. 2nd Int. FLAC/DEM Symposium,
  Melbourne, 2011, pp. 791-797 (the bubble-pack algorithm with parameters ratio and angle; Itasca
  PFC ``clump template create bubblepack``).
- N. Amenta, S. Choi and R. K. Kolluri, "The power crust, unions of balls, and the medial axis
  transform", Comput. Geom. 19 (2001) 127-153 (Voronoi vertices of dense surface samples
  approximate the medial axis).
- C. Ericson, *Real-Time Collision Detection*, Morgan Kaufmann 2005, sec. 5.1.5 (closest point on
  a triangle).
- J. A. Baerentzen and H. Aanaes, "Signed distance computation using the angle weighted
  pseudonormal", IEEE TVCG 11 (2005) 243-253; G. Thuermer and C. A. Wuethrich, "Computing vertex
  normals from polygonal facets", J. Graph. Tools 3 (1998) 43-46.
- T. Hildebrand and P. Rueegsegger, "A new method for the model-independent assessment of
  thickness in three-dimensional images", J. Microsc. 185 (1997) 67-75 (maximal balls of the
  distance transform: the candidate set of the greedy generator).
- A. B. Owen, "Scrambling Sobol' and Niederreiter-Xing points", J. Complexity 14 (1998) 466-489;
  scipy.stats.qmc.Sobol. A. Gonzalez, "Measurement of areas on a sphere using Fibonacci and
  latitude-longitude lattices", Math. Geosci. 42 (2010) 49-64.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import trimesh
from scipy import ndimage, spatial
from scipy.spatial.transform import Rotation
from scipy.stats import qmc

from meltcast.errors import DataError, MeltcastError
from meltcast.geometry.shapes import mass_properties

__all__ = [
    "ClumpTemplate",
    "medial_axis_clump",
    "greedy_inscribed_clump",
    "clump_metrics",
    "rho_theta_grid",
    "principal_frame",
    "intersection_angle",
]

_FORMAT = "meltcast.clump_template"
_FORMAT_VERSION = 1
_PAIR_BUDGET = 131072  # dense (points x faces) entries per block (small blocks stay in cache)


# --------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------


def _check_rho(rho: Any) -> float:
    try:
        value = float(rho)
    except (TypeError, ValueError):
        raise MeltcastError(f"rho must be a number in (0, 1], got {rho!r}") from None
    if not (math.isfinite(value) and 0.0 < value <= 1.0):
        raise MeltcastError(f"rho must be in (0, 1] (smallest/largest sphere radius), got {rho!r}")
    return value


def _check_theta(theta: Any) -> float:
    try:
        value = float(theta)
    except (TypeError, ValueError):
        raise MeltcastError(f"theta must be a number of degrees in (0, 180), got {theta!r}") from None
    if not (math.isfinite(value) and 0.0 < value < 180.0):
        raise MeltcastError(f"theta must be in (0, 180) degrees, got {theta!r}")
    return value


def _check_int(name: str, value: Any, minimum: int, *, allow_none: bool = False) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise MeltcastError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise MeltcastError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _check_fraction(name: str, value: Any, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MeltcastError(f"{name} must be a number in [{lo}, {hi}], got {value!r}") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise MeltcastError(f"{name} must be in [{lo}, {hi}], got {value!r}")
    return v


def _check_mesh(mesh: Any) -> trimesh.Trimesh:
    """A closed, consistently wound, positive-volume copy of ``mesh`` (inverted if inside out)."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeltcastError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) < 4:
        raise MeltcastError(f"mesh must have at least 4 faces, got {len(mesh.faces)}")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeltcastError("mesh vertices must all be finite")
    if not mesh.is_watertight:
        raise MeltcastError("mesh must be closed (watertight) to define a solid")
    if not mesh.is_winding_consistent:
        raise MeltcastError("mesh faces must be consistently wound")
    out = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, float).copy(),
                          faces=np.asarray(mesh.faces).copy(), process=False)
    vol = float(out.volume)
    if not math.isfinite(vol) or abs(vol) <= 1e-12 * float(np.ptp(out.vertices, axis=0).max()) ** 3:
        raise MeltcastError(f"mesh must enclose a positive volume, got {vol!r}")
    if vol < 0:
        out.invert()
    return out


# --------------------------------------------------------------------------------------------
# body frame
# --------------------------------------------------------------------------------------------


def principal_frame(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre of mass, principal axes and principal moments of a solid mesh at unit density.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed, consistently wound triangle mesh (any length unit ``L``).

    Returns
    -------
    origin : (3,) float
        Centre of mass in the mesh frame, ``L``.
    rotation : (3, 3) float
        Proper rotation whose columns are the principal axes (mesh frame), ordered by ascending
        moment, each signed so that its largest component is positive (the third is flipped if
        needed for ``det = +1``). Body coordinates: ``(x - origin) @ rotation``.
    moments : (3,) float
        Principal moments of inertia per unit density about the centre of mass, ascending,
        ``L^5``.
    """
    # shapes.mass_properties orders and signs the principal axes by the same convention
    mp = mass_properties(_check_mesh(mesh))
    return np.array(mp.centre_of_mass), np.array(mp.principal_axes), np.array(mp.principal_moments)


# --------------------------------------------------------------------------------------------
# exact signed distance to a closed triangle mesh
# --------------------------------------------------------------------------------------------


def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles ``abc`` to points ``p`` (all ``(n, 3)``), with the feature hit.

    Region codes: 0 face interior, 1/2/3 vertex a/b/c, 4/5/6 edge ab/bc/ca. Follows the Voronoi
    region tests of Ericson (2005, sec. 5.1.5); vectorised, last assignment = highest priority.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    bp = p - b
    cp = p - c
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        den = np.where(den == 0.0, 1.0, den)
        v = vb / den
        w = vc / den
        q = a + ab * v[:, None] + ac * w[:, None]
        region = np.zeros(len(p), dtype=np.int8)

        e_bc = d4 - d3
        f_bc = d5 - d6
        m = (va <= 0) & (e_bc >= 0) & (f_bc >= 0)
        t = e_bc / np.where(e_bc + f_bc == 0, 1.0, e_bc + f_bc)
        q = np.where(m[:, None], b + (c - b) * t[:, None], q)
        region[m] = 5

        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2 / np.where(d2 - d6 == 0, 1.0, d2 - d6)
        q = np.where(m[:, None], a + ac * t[:, None], q)
        region[m] = 6

        m = (d6 >= 0) & (d5 <= d6)
        q = np.where(m[:, None], c, q)
        region[m] = 3

        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1 / np.where(d1 - d3 == 0, 1.0, d1 - d3)
        q = np.where(m[:, None], a + ab * t[:, None], q)
        region[m] = 4

        m = (d3 >= 0) & (d4 <= d3)
        q = np.where(m[:, None], b, q)
        region[m] = 2

        m = (d1 <= 0) & (d2 <= 0)
        q = np.where(m[:, None], a, q)
        region[m] = 1
    return q, region


class _MeshSDF:
    """Exact signed distance (negative inside) to a closed, outward-wound triangle mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.asarray(vertices, float)
        f = np.asarray(faces, np.int64)
        self.faces = f
        tri = v[f]
        self.a, self.b, self.c = tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy()
        n = np.cross(self.b - self.a, self.c - self.a)
        nn = np.linalg.norm(n, axis=1)
        self.area = 0.5 * nn
        self.normals = n / np.where(nn > 0, nn, 1.0)[:, None]
        self.offsets = np.einsum("ij,ij->i", self.normals, self.a)
        self.centroids = tri.mean(axis=1)
        self.c2 = np.einsum("ij,ij->i", self.centroids, self.centroids)
        self.crad = np.linalg.norm(tri - self.centroids[:, None, :], axis=2).max(axis=1)
        self.scale = float(np.ptp(v, axis=0).max())
        # angle-weighted vertex pseudo-normals (Thuermer & Wuethrich 1998)
        ang = np.empty((len(f), 3))
        for k in range(3):
            e1 = tri[:, (k + 1) % 3] - tri[:, k]
            e2 = tri[:, (k + 2) % 3] - tri[:, k]
            cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(
                np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
            ang[:, k] = np.arccos(np.clip(cosang, -1.0, 1.0))
        vn = np.zeros_like(v)
        np.add.at(vn, f.ravel(), (self.normals[:, None, :] * ang[:, :, None]).reshape(-1, 3))
        self.vertex_pn = vn / np.maximum(np.linalg.norm(vn, axis=1), 1e-300)[:, None]
        # edge pseudo-normals: sum of the two adjacent face normals; local edges ab, bc, ca
        e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
        _, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        en = np.zeros((inv.max() + 1, 3))
        np.add.at(en, inv, np.repeat(self.normals, 3, axis=0))
        self.edge_pn = en / np.maximum(np.linalg.norm(en, axis=1), 1e-300)[:, None]
        self.face_edge = inv.reshape(-1, 3)

    def _pseudo_normal(self, face: np.ndarray, region: np.ndarray) -> np.ndarray:
        out = self.normals[face].copy()
        vm = (region >= 1) & (region <= 3)
        out[vm] = self.vertex_pn[self.faces[face[vm], region[vm] - 1]]
        em = region >= 4
        out[em] = self.edge_pn[self.face_edge[face[em], region[em] - 4]]
        return out

    def _exact(self, p: np.ndarray, face: np.ndarray):
        q, reg = _closest_on_triangles(p, self.a[face], self.b[face], self.c[face])
        return np.linalg.norm(p - q, axis=1), q, reg

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Signed distances ``(n,)`` of ``points (n, 3)``: negative inside, positive outside."""
        pts = np.asarray(points, float).reshape(-1, 3)
        nf = len(self.faces)
        out = np.empty(len(pts))
        kk = min(8, nf)
        block = max(1, _PAIR_BUDGET // nf)
        tol = 1e-12 * self.scale
        for s in range(0, len(pts), block):
            p = pts[s:s + block]
            nb = len(p)
            pd = np.abs(p @ self.normals.T - self.offsets)
            cd2 = np.einsum("ij,ij->i", p, p)[:, None] + self.c2[None, :] - 2.0 * (p @ self.centroids.T)
            lb = np.maximum(pd, np.sqrt(np.maximum(cd2, 0.0)) - self.crad[None, :])
            if kk < nf:
                part = np.argpartition(lb, kk, axis=1)
                cand = part[:, :kk]
                lb_next = np.take_along_axis(lb, part[:, kk:kk + 1], axis=1)[:, 0]
            else:
                cand = np.broadcast_to(np.arange(nf), (nb, nf))
                lb_next = np.full(nb, np.inf)
            rows = np.repeat(np.arange(nb), cand.shape[1])
            d, q, reg = self._exact(p[rows], cand.ravel())
            d = d.reshape(nb, -1)
            j = np.argmin(d, axis=1)
            pick = np.arange(nb) * cand.shape[1] + j
            best_d = d[np.arange(nb), j]
            best_f = cand.ravel()[pick]
            best_q = q[pick]
            best_r = reg[pick]
            # rows where an unexamined triangle could still be closer: test every such triangle
            unc = np.nonzero(best_d > lb_next + tol)[0]
            if len(unc):
                per = max(1, _PAIR_BUDGET // max(nf, 1))
                for u0 in range(0, len(unc), per):
                    uu = unc[u0:u0 + per]
                    rr, ff = np.nonzero(lb[uu] < best_d[uu, None] - tol)
                    if not len(rr):
                        continue
                    d2_, q2_, r2_ = self._exact(p[uu[rr]], ff)
                    order = np.lexsort((d2_, rr))
                    first = order[np.r_[True, rr[order][1:] != rr[order][:-1]]]
                    tgt = uu[rr[first]]
                    better = d2_[first] < best_d[tgt]
                    tgt, first = tgt[better], first[better]
                    best_d[tgt] = d2_[first]
                    best_f[tgt] = ff[first]
                    best_q[tgt] = q2_[first]
                    best_r[tgt] = r2_[first]
            pn = self._pseudo_normal(best_f, best_r)
            side = np.einsum("ij,ij->i", p - best_q, pn)
            out[s:s + nb] = np.where(side < 0, -best_d, best_d)
        return out


# --------------------------------------------------------------------------------------------
# prepared mesh: body frame, normalised to d_eq = 1
# --------------------------------------------------------------------------------------------


@dataclass
class _Prepared:
    vertices: np.ndarray  # (nv, 3) body frame, unit d_eq
    faces: np.ndarray
    sdf: _MeshSDF
    origin: np.ndarray  # (3,) mesh frame (true units)
    rotation: np.ndarray  # (3, 3)
    volume: float  # true units, L^3
    inertia: np.ndarray  # (3,) true units per unit density, L^5
    d_eq: float  # true units
    volume_unit: float  # volume at d_eq = 1 (= pi/6 up to rounding)
    area_unit: float


def _d_eq(volume: float) -> float:
    return (6.0 * volume / math.pi) ** (1.0 / 3.0)


def _prepare(mesh: Any, frame: tuple[np.ndarray, np.ndarray] | None = None) -> _Prepared:
    m = _check_mesh(mesh)
    mp = mass_properties(m)  # the one mesh mass-properties path (shapes)
    volume, inertia = mp.volume, np.array(mp.inertia)
    if frame is None:
        origin, rotation, moments = (np.array(mp.centre_of_mass), np.array(mp.principal_axes),
                                     np.array(mp.principal_moments))
    else:
        origin, rotation = (np.asarray(x, float) for x in frame)
        moments = np.diag(rotation.T @ inertia @ rotation).copy()
    d_eq = _d_eq(volume)
    body = (np.asarray(m.vertices, float) - origin) @ rotation
    unit = body / d_eq
    sdf = _MeshSDF(unit, m.faces)
    return _Prepared(unit, np.asarray(m.faces), sdf, np.asarray(origin, float), np.asarray(rotation, float),
                     volume, np.asarray(moments, float), d_eq, volume / d_eq**3, float(sdf.area.sum()))


# --------------------------------------------------------------------------------------------
# sampling helpers
# --------------------------------------------------------------------------------------------


def _sobol(n: int, d: int, seed: int) -> np.ndarray:
    """``n`` points of an Owen-scrambled Sobol' sequence in ``[0, 1)^d`` (first n of 2^m)."""
    m = max(0, int(math.ceil(math.log2(max(n, 1)))))
    return qmc.Sobol(d, scramble=True, seed=seed).random_base2(m)[:n]


def _sample_surface(prep: _Prepared, n: int, seed: int) -> np.ndarray:
    """``(n, 3)`` area-weighted surface points; Sobol' in (face choice, barycentric) space."""
    u = _sobol(n, 3, seed)
    cdf = np.cumsum(prep.sdf.area)
    face = np.minimum(np.searchsorted(cdf, u[:, 0] * cdf[-1], side="right"), len(cdf) - 1)
    s = np.sqrt(u[:, 1])
    wa, wb, wc = 1.0 - s, s * (1.0 - u[:, 2]), s * u[:, 2]
    sdf = prep.sdf
    return wa[:, None] * sdf.a[face] + wb[:, None] * sdf.b[face] + wc[:, None] * sdf.c[face]


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    rho = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * (math.pi * (3.0 - math.sqrt(5.0)))
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


# --------------------------------------------------------------------------------------------
# intersection angle and the bubble-pack selection
# --------------------------------------------------------------------------------------------


def intersection_angle(c1, r1, c2, r2) -> np.ndarray:
    """Intersection angle (degrees) of spheres ``(c1, r1)`` and ``(c2, r2)``, broadcasting.

    ``theta_12 = 180 - alpha`` with ``cos(alpha) = (r1^2 + r2^2 - d^2) / (2 r1 r2)``: 0 for
    touching or disjoint spheres, 180 for internally tangent or nested ones (see the module
    docstring for why the supplement is used).

    Parameters
    ----------
    c1, c2 : (..., 3) float
        Centres, any length unit ``L``.
    r1, r2 : (...) float
        Radii, ``L``, positive.

    Returns
    -------
    (...) float
        Angle in degrees, in ``[0, 180]``.
    """
    d2 = np.sum((np.asarray(c1, float) - np.asarray(c2, float)) ** 2, axis=-1)
    r1 = np.asarray(r1, float)
    r2 = np.asarray(r2, float)
    cos_alpha = np.clip((r1 * r1 + r2 * r2 - d2) / (2.0 * r1 * r2), -1.0, 1.0)
    return 180.0 - np.degrees(np.arccos(cos_alpha))


def _select_by_angle(cc: np.ndarray, rr: np.ndarray, rho: float, theta: float,
                     max_spheres: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Largest-first bubble-pack selection from candidates sorted by descending radius."""
    keep = rr >= rho * rr[0] * (1.0 - 1e-12)
    cc, rr = cc[keep], rr[keep]
    # theta_12 > theta  <=>  alpha < 180 - theta  <=>  cos(alpha) > -cos(theta)
    thr = -math.cos(math.radians(theta))
    cap = len(rr) if max_spheres is None else min(max_spheres, len(rr))
    acc_c = np.empty((cap, 3))
    acc_r = np.empty(cap)
    acc_r2 = np.empty(cap)
    n = 0
    for i in range(len(rr)):
        c, r = cc[i], rr[i]
        if n:
            d2 = np.sum((acc_c[:n] - c) ** 2, axis=1)
            cos_alpha = (acc_r2[:n] + r * r - d2) / (2.0 * acc_r[:n] * r)
            if np.any(cos_alpha > thr):
                continue
        acc_c[n], acc_r[n], acc_r2[n] = c, r, r * r
        n += 1
        if n >= cap:
            break
    return acc_c[:n].copy(), acc_r[:n].copy()


def _medial_candidates(prep: _Prepared, n_surface: int, seed: int, rho_min: float):
    """Interior Voronoi vertices of surface samples and their exact inscribed radii (unit d_eq).

    Returns centres ``(k, 3)`` and radii ``(k,)`` sorted by descending radius. A candidate's exact
    inscribed radius never exceeds its circumradius (the empty circumsphere passes through surface
    samples), so candidates whose circumradius is below ``rho_min`` times the best radius found so
    far are dropped unevaluated: they could never be selected.
    """
    pts = _sample_surface(prep, n_surface, seed)
    if len(prep.vertices) <= n_surface:
        pts = np.vstack([pts, prep.vertices])
    pts = np.unique(pts, axis=0)
    try:
        tets = spatial.Delaunay(pts).simplices
    except Exception as exc:  # qhull failure on a degenerate sample
        raise MeltcastError(f"Delaunay tetrahedralisation of the surface samples failed: {type(exc).__name__}") from None
    a, b, c, d = (pts[tets[:, k]] for k in range(4))
    u, v, w = b - a, c - a, d - a
    vxw, wxu, uxv = np.cross(v, w), np.cross(w, u), np.cross(u, v)
    det = np.einsum("ij,ij->i", u, vxw)
    edge = (np.linalg.norm(u, axis=1) + np.linalg.norm(v, axis=1) + np.linalg.norm(w, axis=1)) / 3.0
    ok = np.abs(det) > 1e-9 * edge**3
    num = (np.einsum("ij,ij->i", u, u)[:, None] * vxw + np.einsum("ij,ij->i", v, v)[:, None] * wxu
           + np.einsum("ij,ij->i", w, w)[:, None] * uxv)
    with np.errstate(divide="ignore", invalid="ignore"):
        off = num / (2.0 * det[:, None])
    centre = a + off
    rc = np.linalg.norm(off, axis=1)
    lo, hi = prep.vertices.min(axis=0), prep.vertices.max(axis=0)
    ok &= np.all(np.isfinite(centre), axis=1) & np.all((centre > lo) & (centre < hi), axis=1)
    centre, rc = centre[ok], rc[ok]
    order = np.argsort(-rc, kind="stable")
    centre, rc = centre[order], rc[order]
    cs, rs = [], []
    best = 0.0
    batch = 2048
    for s in range(0, len(rc), batch):
        if best > 0 and rc[s] < rho_min * best:
            break
        sd = prep.sdf(centre[s:s + batch])
        inside = sd < 0
        cs.append(centre[s:s + batch][inside])
        rs.append(-sd[inside])
        if inside.any():
            best = max(best, float((-sd[inside]).max()))
    cc = np.vstack(cs) if cs else np.empty((0, 3))
    rr = np.concatenate(rs) if rs else np.empty(0)
    if not len(rr):  # fall back on the centre of mass (or the deepest surface-sample midpoint)
        probe = np.vstack([np.zeros((1, 3)), 0.5 * (pts[:1] + pts[-1:])])
        sd = prep.sdf(probe)
        if not np.any(sd < 0):
            raise MeltcastError("no interior point found for a clump sphere; is the mesh degenerate?")
        k = int(np.argmin(sd))
        cc, rr = probe[k:k + 1], -sd[k:k + 1]
    order = np.lexsort((np.arange(len(rr)), -rr))
    return cc[order], rr[order]


# --------------------------------------------------------------------------------------------
# the template
# --------------------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise MeltcastError(f"clump template settings/metrics must be JSON-like, got {type(obj).__name__}")


def _frozen(a: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError):
        raise MeltcastError(f"{name} must be a float array of shape {shape}") from None
    if arr.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, arr.shape)):
        raise MeltcastError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeltcastError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ClumpTemplate:
    """A rigid multi-sphere template of one particle shape, in its body frame.

    Attributes
    ----------
    centres : (m, 3) float
        Sphere centres in the body frame (origin = centre of mass of the true mesh, axes = its
        principal axes, see the module docstring), length unit ``L`` of the mesh.
    radii : (m,) float
        Sphere radii, ``L``.
    volume : float
        Volume of the TRUE mesh, ``L^3`` (not of the sphere union).
    inertia : (3,) float
        Principal moments of inertia of the TRUE mesh per unit density about its centre of mass,
        ascending, ``L^5`` (multiply by the density for ``kg m^2``). Diagonal in the body frame.
    d_eq : float
        Volume-equivalent diameter ``(6 volume / pi)^(1/3)``, ``L``.
    settings : dict
        How it was made (``method``, ``rho``, ``theta``, ``max_spheres``, ``seed``, ...).
    metrics : dict
        Fidelity metrics from :func:`clump_metrics` (all dimensionless), possibly empty.
    origin : (3,) float
        Centre of mass in the source-mesh frame, ``L``.
    rotation : (3, 3) float
        Columns = body axes in the source-mesh frame: ``x_mesh = origin + rotation @ x_body``.
    """

    centres: np.ndarray
    radii: np.ndarray
    volume: float
    inertia: np.ndarray
    d_eq: float
    settings: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        centres = _frozen(self.centres, (None, 3), "centres")
        radii = _frozen(self.radii, (None,), "radii")
        if len(radii) < 1 or len(radii) != len(centres):
            raise MeltcastError(f"a clump needs >= 1 sphere and one radius per centre, got {len(centres)} centres and {len(radii)} radii")
        if np.any(radii <= 0):
            raise MeltcastError(f"sphere radii must be positive, got min {radii.min()!r}")
        inertia = _frozen(self.inertia, (3,), "inertia")
        if np.any(inertia < 0):
            raise MeltcastError(f"principal moments must be non-negative, got {inertia.tolist()}")
        rotation = _frozen(self.rotation, (3, 3), "rotation")
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-8):
            raise MeltcastError("rotation must be an orthonormal 3x3 matrix")
        origin = _frozen(self.origin, (3,), "origin")
        for name in ("volume", "d_eq"):
            val = getattr(self, name)
            try:
                fval = float(val)
            except (TypeError, ValueError):
                raise MeltcastError(f"{name} must be a positive number, got {val!r}") from None
            if not (math.isfinite(fval) and fval > 0):
                raise MeltcastError(f"{name} must be a positive number, got {val!r}")
            object.__setattr__(self, name, fval)
        if not isinstance(self.settings, Mapping) or not isinstance(self.metrics, Mapping):
            raise MeltcastError("settings and metrics must be dicts")
        for name, val in (("centres", centres), ("radii", radii), ("inertia", inertia),
                          ("rotation", rotation), ("origin", origin),
                          ("settings", _jsonable(self.settings)), ("metrics", _jsonable(self.metrics))):
            object.__setattr__(self, name, val)

    @property
    def n_spheres(self) -> int:
        """Number of spheres in the clump."""
        return int(len(self.radii))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ClumpTemplate):
            return NotImplemented
        return (np.array_equal(self.centres, other.centres) and np.array_equal(self.radii, other.radii)
                and self.volume == other.volume and np.array_equal(self.inertia, other.inertia)
                and self.d_eq == other.d_eq and np.array_equal(self.origin, other.origin)
                and np.array_equal(self.rotation, other.rotation)
                and self.settings == other.settings and self.metrics == other.metrics)

    __hash__ = None  # type: ignore[assignment]

    def scaled(self, d_eq: float) -> "ClumpTemplate":
        """Copy scaled to the equivalent diameter ``d_eq`` (``L``).

        With ``s = d_eq / self.d_eq``: centres, radii and origin scale as ``s``, volume as
        ``s^3``, inertia (per unit density) as ``s^5``; dimensionless metrics are unchanged.
        """
        try:
            new = float(d_eq)
        except (TypeError, ValueError):
            raise MeltcastError(f"d_eq must be a positive number, got {d_eq!r}") from None
        if not (math.isfinite(new) and new > 0):
            raise MeltcastError(f"d_eq must be a positive number, got {d_eq!r}")
        s = new / self.d_eq
        return ClumpTemplate(self.centres * s, self.radii * s, self.volume * s**3, self.inertia * s**5,
                             new, dict(self.settings), dict(self.metrics), self.origin * s, self.rotation)

    def to_dict(self) -> dict:
        """JSON-ready dict (floats are written by ``repr``, so a round trip is exact)."""
        return {"format": _FORMAT, "version": _FORMAT_VERSION,
                "centres": self.centres.tolist(), "radii": self.radii.tolist(),
                "volume": self.volume, "inertia": self.inertia.tolist(), "d_eq": self.d_eq,
                "origin": self.origin.tolist(), "rotation": self.rotation.tolist(),
                "settings": self.settings, "metrics": self.metrics}

    @classmethod
    def from_dict(cls, data: Mapping) -> "ClumpTemplate":
        """Inverse of :meth:`to_dict`; raises :class:`DataError` on a malformed dict."""
        if not isinstance(data, Mapping) or data.get("format") != _FORMAT:
            raise DataError(f"not a clump template (format must be {_FORMAT!r})")
        if data.get("version") != _FORMAT_VERSION:
            raise DataError(f"unsupported clump template version {data.get('version')!r}")
        try:
            return cls(centres=data["centres"], radii=data["radii"], volume=data["volume"],
                       inertia=data["inertia"], d_eq=data["d_eq"], settings=data.get("settings", {}),
                       metrics=data.get("metrics", {}), origin=data.get("origin", [0.0, 0.0, 0.0]),
                       rotation=data.get("rotation", np.eye(3).tolist()))
        except KeyError as exc:
            raise DataError(f"clump template is missing field {exc.args[0]!r}") from None
        except MeltcastError as exc:
            raise DataError(f"invalid clump template: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the template as JSON to ``path``; returns the path."""
        p = Path(path)
        try:
            p.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise DataError(f"cannot write clump template {str(p)!r}: {exc.strerror or exc}") from None
        return p

    @classmethod
    def load(cls, path: str | Path) -> "ClumpTemplate":
        """Read a template written by :meth:`save`; raises :class:`DataError` if it cannot."""
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise DataError(f"cannot read clump template {str(p)!r}: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise DataError(f"clump template {str(p)!r} is not valid JSON (line {exc.lineno})") from None
        return cls.from_dict(data)


def _with_repairs(met: dict, mesh: trimesh.Trimesh) -> dict:
    """``met`` plus ``repairs``, what :func:`meltcast.geometry.shapes.load_mesh` repaired in the
    source mesh (only when it repaired something, so a clean mesh's metrics are unchanged)."""
    repairs = list((getattr(mesh, "metadata", None) or {}).get("repairs", []))
    return {**met, "repairs": repairs} if repairs else met


def _template(prep: _Prepared, cc: np.ndarray, rr: np.ndarray, settings: dict, metrics: dict) -> ClumpTemplate:
    return ClumpTemplate(cc * prep.d_eq, rr * prep.d_eq, prep.volume, prep.inertia, prep.d_eq,
                         settings, metrics, prep.origin, prep.rotation)


# --------------------------------------------------------------------------------------------
# generator 1: medial axis / bubble pack
# --------------------------------------------------------------------------------------------


def medial_axis_clump(mesh: trimesh.Trimesh, rho: float = 0.3, theta: float = 160.0,
                      max_spheres: int | None = None, *, n_surface: int = 2000, seed: int = 0,
                      metrics: bool = True) -> ClumpTemplate:
    """Clump from the medial axis of a closed mesh, bubble-pack style (Taghavi 2011).

    1. ``n_surface`` area-weighted surface samples (scrambled Sobol', seeded) plus the mesh
       vertices (when there are at most ``n_surface`` of them, so crystal corners are kept).
    2. Delaunay tetrahedralisation (``scipy.spatial.Delaunay``); the circumcentres inside the
       body are medial-axis samples. Each gets the radius of the largest sphere centred there
       that stays inside: its exact distance to the mesh surface (never more than the
       circumradius), so every sphere is inscribed.
    3. Largest first, a candidate is accepted if its radius is ``>= rho * r_max`` (``r_max`` the
       largest candidate radius) and its intersection angle with every accepted sphere is
       ``<= theta``; the angle is ``180 deg - alpha`` with ``cos(alpha) = (r1^2 + r2^2 -
       d^2) / (2 r1 r2)`` (0 = touching, 180 = nested; see the module docstring), so a larger
       ``theta`` allows more overlap and gives more spheres. Stops at ``max_spheres``.

    The result always has at least one sphere and is deterministic given ``seed``.

    The volume ratio is robust, the sphere count much less so: the medial axis of a faceted mesh
    has sheets that reach every convex edge, and how many of their spheres pass the ``rho`` and
    ``theta`` tests depends on the tessellation and on ``n_surface``. On a 1.5:1:1 ellipsoid at
    ``rho = 0.3``, ``theta = 160`` the ratio stays within 0.96-0.98 while the count ranges from 5
    to 70 over icosphere levels 2-5 and 500-4000 samples. Polyhedral crystals (box, HMX habit)
    give 150-250 spheres at these settings; use ``max_spheres`` to bound the DEM cost.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed, consistently wound mesh of the particle (length unit ``L``, any frame).
    rho : float, default 0.3
        Smallest-to-largest sphere radius ratio, in ``(0, 1]``.
    theta : float, default 160
        Largest allowed sphere-sphere intersection angle, degrees, in ``(0, 180)``.
    max_spheres : int, optional
        Cap on the number of spheres (``>= 1``).
    n_surface : int, default 2000
        Number of surface samples for the Delaunay step (``>= 50``); the medial axis gets finer,
        and the generation slower, as it grows.
    seed : int, default 0
        Seed of the surface sampling (and of the metrics' sampling).
    metrics : bool, default True
        Compute :func:`clump_metrics` (default sample sizes) into ``template.metrics``.

    Returns
    -------
    ClumpTemplate
        Spheres in the body frame of the true mesh, with its volume and principal inertia.
    """
    rho = _check_rho(rho)
    theta = _check_theta(theta)
    max_spheres = _check_int("max_spheres", max_spheres, 1, allow_none=True)
    n_surface = _check_int("n_surface", n_surface, 50)
    seed = _check_int("seed", seed, 0)
    prep = _prepare(mesh)
    cc, rr = _medial_candidates(prep, n_surface, seed, rho)
    sc, sr = _select_by_angle(cc, rr, rho, theta, max_spheres)
    settings = {"method": "medial_axis", "rho": rho, "theta": theta, "max_spheres": max_spheres,
                "n_surface": n_surface, "seed": seed, "n_candidates": int(len(rr)),
                "angle_convention": "theta_12 = 180 - alpha, cos(alpha) = (r1^2 + r2^2 - d^2)/(2 r1 r2)"}
    met = _metrics_unit(prep, sc, sr, seed=seed) if metrics else {}
    return _template(prep, sc, sr, settings, _with_repairs(met, mesh))


# --------------------------------------------------------------------------------------------
# generator 2: greedy largest inscribed spheres on a voxel grid
# --------------------------------------------------------------------------------------------


def _voxelize(prep: _Prepared, lo: np.ndarray, h: float, shape: tuple[int, int, int]) -> np.ndarray:
    """Interior of the mesh at voxel centres ``lo + h (i + 1/2)``, by ray parity along +z.

    Every triangle is rasterised onto the (x, y) column centres it covers (strict edge tests;
    the grid is offset by an irrational fraction of a voxel so no centre lies exactly on an edge),
    the crossing heights are binned per column and a cumulative count gives the parity.
    """
    nx, ny, nz = shape
    xs = lo[0] + h * (np.arange(nx) + 0.5)
    ys = lo[1] + h * (np.arange(ny) + 0.5)
    zs = lo[2] + h * (np.arange(nz) + 0.5)
    sdf = prep.sdf
    ax, ay, az = sdf.a.T
    bx, by, bz = sdf.b.T
    cx, cy, cz = sdf.c.T
    xmin = np.minimum(np.minimum(ax, bx), cx)
    xmax = np.maximum(np.maximum(ax, bx), cx)
    ymin = np.minimum(np.minimum(ay, by), cy)
    ymax = np.maximum(np.maximum(ay, by), cy)
    i0 = np.clip(np.ceil((xmin - xs[0]) / h), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((xmax - xs[0]) / h), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil((ymin - ys[0]) / h), 0, ny).astype(np.int64)
    j1 = np.clip(np.floor((ymax - ys[0]) / h), -1, ny - 1).astype(np.int64)
    ni = np.maximum(i1 - i0 + 1, 0)
    nj = np.maximum(j1 - j0 + 1, 0)
    cnt = ni * nj
    t = np.repeat(np.arange(len(cnt)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ii = i0[t] + local // nj[t]
    jj = j0[t] + local % nj[t]
    px, py = xs[ii], ys[jj]
    w0 = (bx[t] - ax[t]) * (py - ay[t]) - (by[t] - ay[t]) * (px - ax[t])  # opposite c
    w1 = (cx[t] - bx[t]) * (py - by[t]) - (cy[t] - by[t]) * (px - bx[t])  # opposite a
    w2 = (ax[t] - cx[t]) * (py - cy[t]) - (ay[t] - cy[t]) * (px - cx[t])  # opposite b
    hit = ((w0 > 0) & (w1 > 0) & (w2 > 0)) | ((w0 < 0) & (w1 < 0) & (w2 < 0))
    t, ii, jj, w0, w1, w2 = t[hit], ii[hit], jj[hit], w0[hit], w1[hit], w2[hit]
    tot = w0 + w1 + w2
    z = (w1 * az[t] + w2 * bz[t] + w0 * cz[t]) / tot
    k0 = np.searchsorted(zs, z, side="left")
    flat = (ii * ny + jj) * (nz + 1) + k0
    counts = np.bincount(flat, minlength=nx * ny * (nz + 1)).reshape(nx, ny, nz + 1)
    below = np.cumsum(counts, axis=2)[:, :, :nz]
    return (below % 2) == 1


def _maximal_ball_mask(edt: np.ndarray, h: float, tol: float = 0.25) -> np.ndarray:
    """Voxels whose inscribed ball is not inside a 26-neighbour's ball (centres of maximal balls).

    A ball ``(p, r_p)`` lies inside ``(q, r_q)`` when ``r_q >= r_p + |p - q|``. On a sampled
    distance map nearly every voxel passes the strict test (the map's slope is below 1 along
    diagonals), so a ball counts as contained already when it is within ``tol * h`` of it; this
    keeps the ridge of the map (a few hundred voxels instead of most of the interior).
    """
    pad = np.pad(edt, 1)
    core = pad[1:-1, 1:-1, 1:-1]
    keep = core > 0
    n0, n1, n2 = edt.shape
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx == dy == dz == 0:
                    continue
                nb = pad[1 + dx:1 + dx + n0, 1 + dy:1 + dy + n1, 1 + dz:1 + dz + n2]
                step = h * math.sqrt(dx * dx + dy * dy + dz * dz)
                keep &= nb < core + step - tol * h
    return keep


def greedy_inscribed_clump(mesh: trimesh.Trimesh, n_spheres: int = 100, resolution: int = 48,
                           rho: float = 0.3, *, min_gain: float = 0.05, seed: int = 0,
                           metrics: bool = True) -> ClumpTemplate:
    """Clump of the largest inscribed spheres that still cover uncovered interior voxels.

    1. Voxelise the body frame (``resolution`` voxels along the longest bounding-box edge,
       pitch ``h``): interior by ray parity at voxel centres.
    2. Euclidean distance transform (``scipy.ndimage.distance_transform_edt``): the inscribed
       radius at each interior voxel to within about ``h/2``. Candidates are the centres of
       maximal balls (a ball not contained in a neighbour's ball; Hildebrand & Rueegsegger 1997);
       each candidate's radius is then its exact distance to the mesh, so spheres are inscribed.
    3. Largest first, place the sphere if its radius is ``>= rho * r_max`` and at least
       ``min_gain`` of the interior voxels inside it are not yet covered by placed spheres (a
       voxel is covered when its centre lies inside a placed sphere); stop after ``n_spheres``,
       when every interior voxel is covered, or when the next radius is ``< rho * r_max``.

    The voxel-centred reading of the greedy rule ("the largest sphere centred on an uncovered
    voxel") is not used: on a 1.5:1:1 ellipsoid it stops after 3 spheres at a volume ratio near
    0.76, because the spheres it can still centre near the tips are small. Requiring new coverage
    instead of an uncovered centre keeps the largest-first order while letting big, overlapping
    spheres fill the body.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed, consistently wound mesh (length unit ``L``).
    n_spheres : int, default 100
        Maximum number of spheres (``>= 1``).
    resolution : int, default 48
        Voxels along the longest edge of the bounding box (``8 .. 256``).
    rho : float, default 0.3
        Smallest-to-largest radius ratio, in ``(0, 1]``.
    min_gain : float, default 0.05
        Least fraction of a candidate's interior voxels that must be newly covered, in ``[0, 1]``.
    seed : int, default 0
        Seed of the metrics' sampling (the generator itself is deterministic).
    metrics : bool, default True
        Compute :func:`clump_metrics` into ``template.metrics``.

    Returns
    -------
    ClumpTemplate
    """
    n_spheres = _check_int("n_spheres", n_spheres, 1)
    resolution = _check_int("resolution", resolution, 8)
    if resolution > 256:
        raise MeltcastError(f"resolution must be <= 256, got {resolution}")
    rho = _check_rho(rho)
    min_gain = _check_fraction("min_gain", min_gain, 0.0, 1.0)
    seed = _check_int("seed", seed, 0)
    prep = _prepare(mesh)
    vlo, vhi = prep.vertices.min(axis=0), prep.vertices.max(axis=0)
    h = float((vhi - vlo).max()) / resolution
    # a voxel centre sits (up to a tiny irrational jitter) on the centre of mass, so symmetric
    # bodies get their medial axis on grid points; two empty layers pad every side
    k_lo = np.ceil(-vlo / h - 0.5) + 2
    jitter = h * 1e-4 * np.array([math.sqrt(2) - 1, math.sqrt(3) - 1.5, math.pi - 3])
    lo = -h * (k_lo + 0.5) + jitter
    shape = tuple(int(np.ceil((vhi[k] - lo[k]) / h)) + 2 for k in range(3))
    inside = _voxelize(prep, lo, h, shape)
    n_in = int(inside.sum())
    if n_in == 0:
        raise MeltcastError(f"no voxel centre falls inside the mesh at resolution {resolution}; raise it")
    edt = ndimage.distance_transform_edt(inside, sampling=h)
    cand = _maximal_ball_mask(edt, h) & (edt >= rho * edt.max() - h)
    idx = np.argwhere(cand)
    centres = lo + h * (idx + 0.5)
    r_exact = -prep.sdf(centres)
    good = r_exact > 0
    idx, centres, r_exact = idx[good], centres[good], r_exact[good]
    if not len(r_exact):
        raise MeltcastError("no interior candidate sphere found; raise the resolution")
    order = np.lexsort((np.arange(len(r_exact)), -r_exact))
    idx, centres, r_exact = idx[order], centres[order], r_exact[order]
    r_max = r_exact[0]
    covered = np.zeros_like(inside)
    n_covered = 0
    acc_c, acc_r = [], []
    grid = [np.arange(s) for s in shape]
    for k in range(len(r_exact)):
        r = r_exact[k]
        if r < rho * r_max * (1.0 - 1e-12) or len(acc_r) >= n_spheres or n_covered >= n_in:
            break
        c = centres[k]
        sl = []
        for ax in range(3):
            a0 = max(int(np.floor((c[ax] - r - lo[ax]) / h - 0.5)), 0)
            a1 = min(int(np.ceil((c[ax] + r - lo[ax]) / h - 0.5)) + 1, shape[ax])
            sl.append(slice(a0, a1))
        gx = (lo[0] + h * (grid[0][sl[0]] + 0.5) - c[0]) ** 2
        gy = (lo[1] + h * (grid[1][sl[1]] + 0.5) - c[1]) ** 2
        gz = (lo[2] + h * (grid[2][sl[2]] + 0.5) - c[2]) ** 2
        ball = (gx[:, None, None] + gy[None, :, None] + gz[None, None, :]) <= r * r
        sub_in = inside[tuple(sl)] & ball
        tot = int(sub_in.sum())
        if tot == 0:
            continue
        new = int((sub_in & ~covered[tuple(sl)]).sum())
        if acc_r and (new == 0 or new < min_gain * tot):
            continue
        covered[tuple(sl)] |= sub_in
        n_covered += new
        acc_c.append(c)
        acc_r.append(r)
    sc, sr = np.array(acc_c), np.array(acc_r)
    settings = {"method": "greedy_inscribed", "rho": rho, "n_spheres": n_spheres,
                "resolution": resolution, "min_gain": min_gain, "seed": seed,
                "voxel_pitch_rel": h, "voxel_coverage": n_covered / n_in}
    met = _metrics_unit(prep, sc, sr, seed=seed) if metrics else {}
    return _template(prep, sc, sr, settings, _with_repairs(met, mesh))


# --------------------------------------------------------------------------------------------
# fidelity metrics
# --------------------------------------------------------------------------------------------


def _union_min_gap(p: np.ndarray, cc: np.ndarray, rr: np.ndarray) -> np.ndarray:
    """``min_j (|p - c_j| - r_j)`` for points ``(n, 3)``: < 0 inside the union of spheres."""
    out = np.empty(len(p))
    block = max(1, _PAIR_BUDGET // max(len(rr), 1))
    for s in range(0, len(p), block):
        q = p[s:s + block]
        d = np.sqrt(np.maximum(np.einsum("ij,ij->i", q, q)[:, None] + np.einsum("ij,ij->i", cc, cc)[None, :]
                               - 2.0 * q @ cc.T, 0.0))
        out[s:s + block] = (d - rr[None, :]).min(axis=1)
    return out


def _metrics_unit(prep: _Prepared, cc: np.ndarray, rr: np.ndarray, *, n_samples: int = 4096,
                  n_volume: int = 65536, seed: int = 0) -> dict:
    """Metrics of spheres ``(cc, rr)`` given in the prepared (unit d_eq, body) frame."""
    cc = np.asarray(cc, float).reshape(-1, 3)
    rr = np.asarray(rr, float).reshape(-1)
    # volume of the union: 4 randomised QMC replicates in the union's bounding box
    blo = (cc - rr[:, None]).min(axis=0)
    bhi = (cc + rr[:, None]).max(axis=0)
    box = float(np.prod(bhi - blo))
    reps = 4
    per = max(1, n_volume // reps)
    fr = []
    for k in range(reps):
        u = _sobol(per, 3, seed * 7919 + 101 + k)
        pts = blo + u * (bhi - blo)
        fr.append(float(np.mean(_union_min_gap(pts, cc, rr) < 0)))
    ratios = np.array(fr) * box / prep.volume_unit
    vr = float(ratios.mean())
    vr_se = float(ratios.std(ddof=1) / math.sqrt(reps))
    # clump outer surface: Fibonacci lattices in proportion to sphere area, exposed points only
    rng = np.random.default_rng(seed + 17)
    area = rr**2
    counts = np.maximum(np.round(n_samples * area / area.sum()).astype(int), 4)
    rots = Rotation.random(len(rr), random_state=rng).as_matrix() if len(rr) > 1 else np.eye(3)[None]
    pieces, owner = [], []
    for j, n in enumerate(counts):
        pieces.append(cc[j] + rr[j] * (_fibonacci_sphere(int(n)) @ rots[j].T))
        owner.append(np.full(int(n), j))
    pc = np.vstack(pieces)
    own = np.concatenate(owner)
    exposed = np.ones(len(pc), bool)
    for j in range(len(rr)):
        d = np.linalg.norm(pc - cc[j], axis=1)
        exposed &= ~((d < rr[j] * (1.0 - 1e-9)) & (own != j))
    pc = pc[exposed]
    d_clump = np.abs(prep.sdf(pc)) if len(pc) else np.zeros(1)
    # mesh surface -> union of spheres
    pm = _sample_surface(prep, n_samples, seed * 7919 + 3)
    d_mesh = _union_min_gap(pm, cc, rr)
    inner = d_mesh < 0
    if inner.any() and len(pc):
        d_mesh[inner] = spatial.cKDTree(pc).query(pm[inner])[0]
    d_mesh = np.abs(d_mesh)
    rms = math.sqrt(0.5 * (float(np.mean(d_clump**2)) + float(np.mean(d_mesh**2))))
    haus = float(max(d_clump.max(), d_mesh.max()))
    protrusion = float(max(0.0, float(np.max(rr + prep.sdf(cc)))))
    return {"n_spheres": int(len(rr)), "volume_ratio": vr, "volume_ratio_stderr": vr_se,
            "rms_deviation": rms, "hausdorff": haus, "max_protrusion": protrusion,
            "rms_clump_to_mesh": float(np.sqrt(np.mean(d_clump**2))),
            "rms_mesh_to_clump": float(np.sqrt(np.mean(d_mesh**2))),
            "surface_sample_spacing": math.sqrt(prep.area_unit / n_samples),
            "n_samples": int(n_samples), "n_volume": int(per * reps)}


def clump_metrics(clump: ClumpTemplate | tuple[np.ndarray, np.ndarray], mesh: trimesh.Trimesh, *,
                  n_samples: int = 4096, n_volume: int = 65536, seed: int = 0) -> dict:
    """Fidelity of a sphere clump to the mesh it stands for.

    Parameters
    ----------
    clump : ClumpTemplate or (centres (m, 3), radii (m,))
        A template (its spheres are read in its body frame; the mesh is moved into that frame
        with the template's ``origin``/``rotation``, after scaling it to the template's ``d_eq``)
        or bare arrays in the mesh's own frame and length unit.
    mesh : trimesh.Trimesh
        The closed mesh the clump approximates.
    n_samples : int, default 4096
        Surface samples on each of the two surfaces (``>= 64``).
    n_volume : int, default 65536
        Quasi-Monte Carlo points for the union volume, split into 4 replicates (``>= 1024``).
    seed : int, default 0
        Seed of every sampler (results are deterministic given it).

    Returns
    -------
    dict
        ``n_spheres``; ``volume_ratio`` (union of spheres / mesh volume) and its standard error
        ``volume_ratio_stderr``; ``rms_deviation`` and ``hausdorff`` (symmetric surface
        distances / ``d_eq``), with the one-sided ``rms_clump_to_mesh`` and
        ``rms_mesh_to_clump``; ``max_protrusion`` (/ ``d_eq``); ``surface_sample_spacing``
        (``sqrt(area / n_samples) / d_eq``, the resolution of the surface estimates);
        ``n_samples`` and ``n_volume``. Accuracy: see the module docstring.
    """
    n_samples = _check_int("n_samples", n_samples, 64)
    n_volume = _check_int("n_volume", n_volume, 1024)
    seed = _check_int("seed", seed, 0)
    if isinstance(clump, ClumpTemplate):
        m = _check_mesh(mesh)
        vol = mass_properties(m).volume
        s = clump.d_eq / _d_eq(vol)
        scaled = trimesh.Trimesh(vertices=np.asarray(m.vertices) * s, faces=m.faces, process=False)
        prep = _prepare(scaled, frame=(clump.origin, clump.rotation))
        cc, rr = clump.centres / prep.d_eq, clump.radii / prep.d_eq
    else:
        try:
            centres, radii = clump
        except (TypeError, ValueError):
            raise MeltcastError("clump must be a ClumpTemplate or a (centres, radii) pair") from None
        centres = _frozen(centres, (None, 3), "centres")
        radii = _frozen(radii, (None,), "radii")
        if len(radii) < 1 or len(radii) != len(centres) or np.any(radii <= 0):
            raise MeltcastError(f"need >= 1 sphere, one positive radius per centre; got {len(centres)} centres, {len(radii)} radii")
        prep = _prepare(mesh, frame=(np.zeros(3), np.eye(3)))
        cc, rr = centres / prep.d_eq, radii / prep.d_eq
    return _metrics_unit(prep, cc, rr, n_samples=n_samples, n_volume=n_volume, seed=seed)


# --------------------------------------------------------------------------------------------
# parameter study
# --------------------------------------------------------------------------------------------


def rho_theta_grid(mesh: trimesh.Trimesh, rhos: Iterable[float], thetas: Iterable[float], *,
                   max_spheres: int | None = None, n_surface: int = 2000, seed: int = 0,
                   n_samples: int = 4096, n_volume: int = 65536) -> list[dict]:
    """Medial-axis clumps of one mesh over a grid of ``rho`` x ``theta``, with their fidelity.

    The body frame, the Delaunay step and the candidate radii are computed once and shared.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed mesh.
    rhos : iterable of float
        Radius ratios, each in ``(0, 1]``.
    thetas : iterable of float
        Intersection angles, degrees, each in ``(0, 180)``.
    max_spheres, n_surface, seed
        As for :func:`medial_axis_clump`.
    n_samples, n_volume
        As for :func:`clump_metrics`.

    Returns
    -------
    list of dict
        One row per ``(rho, theta)`` (rho-major order): ``rho``, ``theta``, ``n_spheres``,
        ``volume_ratio``, ``volume_ratio_stderr``, ``rms_deviation``, ``hausdorff``.
    """
    rho_list = [_check_rho(r) for r in rhos]
    theta_list = [_check_theta(t) for t in thetas]
    if not rho_list or not theta_list:
        raise MeltcastError("rhos and thetas must each hold at least one value")
    max_spheres = _check_int("max_spheres", max_spheres, 1, allow_none=True)
    n_surface = _check_int("n_surface", n_surface, 50)
    seed = _check_int("seed", seed, 0)
    n_samples = _check_int("n_samples", n_samples, 64)
    n_volume = _check_int("n_volume", n_volume, 1024)
    prep = _prepare(mesh)
    cc, rr = _medial_candidates(prep, n_surface, seed, min(rho_list))
    rows = []
    for rho in rho_list:
        for theta in theta_list:
            sc, sr = _select_by_angle(cc, rr, rho, theta, max_spheres)
            met = _metrics_unit(prep, sc, sr, n_samples=n_samples, n_volume=n_volume, seed=seed)
            rows.append({"rho": rho, "theta": theta, "n_spheres": met["n_spheres"],
                         "volume_ratio": met["volume_ratio"],
                         "volume_ratio_stderr": met["volume_ratio_stderr"],
                         "rms_deviation": met["rms_deviation"], "hausdorff": met["hausdorff"]})
    return rows
