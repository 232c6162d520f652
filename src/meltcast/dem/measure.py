"""Exact solid volume of a sphere packing inside measurement regions (for packing fractions phi).

A DEM packing is a set of spheres (centres ``pos`` (n, 3) and radii ``rad`` (n,), metres). The
packing fraction of a region is the solid volume inside it divided by the region's volume. This
module computes that solid volume *analytically*: every sphere contributes the exact volume of
its intersection with the region, so a sphere cut by a wall counts only the part inside. Counting
centres (each sphere all in or all out) or Monte-Carlo sampling gives noisy, biased profiles next
to walls and in thin bins; the functions here do not.

Regions
-------
- :func:`slab_volume`: between two horizontal planes, laterally unbounded (periodic x, y boxes:
  the slab's cross-section is the whole period). Closed form (spherical caps).
- :func:`box_volume`: an axis-aligned box. The horizontal slice of a sphere is a disc; its
  overlap with the box's rectangle has a closed form; that area is integrated over height by
  Gauss-Legendre quadrature split at every height where the slice changes shape.
- :func:`cylinder_volume`: a vertical circular cylinder between two heights. Same scheme with the
  circle-circle (lens) overlap area.
- :func:`height_profile`, :func:`radial_profile`: solid fraction in horizontal slabs and in
  coaxial annuli.
- :func:`measure_packing`: a bed in its :class:`~meltcast.dem.engine.Container`: ``phi_core``
  (a core region away from floor, walls and free surface), ``phi_bulk``, the free surface and
  the height profile; a bed without a core region gets a NaN ``phi_core`` *with* a warning
  that says why.

Spheres are measured one at a time and summed: where two spheres overlap, the shared volume is
counted twice. DEM contacts overlap by ~1e-3 of a radius, so the error is of order 1e-6 of the
solid volume and is ignored.

Method and accuracy
-------------------
The height integral ``V = int A(z) dz`` over a sphere of radius ``r`` centred at ``zc`` is taken
in the polar angle ``theta`` with ``z = zc + r sin(theta)`` and slice radius
``rho = r cos(theta)``, ``dz = r cos(theta) dtheta``: the slice radius is then analytic up to the
poles. The slice area ``A(rho)`` is analytic in ``theta`` between breakpoints (where the slice
circle touches a side, reaches a corner of the rectangle, or touches the cylinder wall from
inside or outside); at a breakpoint it behaves like ``|theta - theta_b|^(3/2)``. Each piece
between breakpoints is mapped to ``[0, 1]`` through the smoothstep ``theta = a + L t^2 (3 - 2t)``,
which turns those half-integer powers into analytic functions of ``t``, and integrated with
20-point Gauss-Legendre. The slice area depends on ``|theta|`` only, so the range is folded onto
``[0, pi/2]`` first (the part mirrored about the equator is done once and doubled). Errors,
relative to the sphere's volume: ~1e-15 for centres on faces, edges and corners (where the exact
answer is 1/2, 1/4, 1/8), ~1e-14 typical, at most ~3e-12 in near-tangent configurations
(a side or the wall within 1e-9..1e-3 of a radius of tangency), measured against adaptive
quadrature and against a 64-point rule; caps of a box face match ``pi h^2 (3r - h) / 3`` to
~1e-11 relative to the cap itself even for ``h = 1e-6 r``. Small segments are evaluated as
``a^2 (alpha - sin alpha) / 2`` with a series for ``alpha - sin alpha``, so even a slice that
barely touches a very large cylinder keeps its relative accuracy.

Sources
-------
- Spherical cap of height h of a sphere of radius r: ``V = pi h^2 (3 r - h) / 3``; the volume of a
  sphere between two planes follows by differences. E. W. Weisstein, "Spherical Cap", MathWorld,
  https://mathworld.wolfram.com/SphericalCap.html
- Circular segment with central angle alpha: ``A = r^2 (alpha - sin alpha) / 2``. E. W. Weisstein,
  "Circular Segment", MathWorld, https://mathworld.wolfram.com/CircularSegment.html
- Lens (circle-circle intersection) area of circles with radii R, rho at distance D::

      A = rho^2 acos((D^2 + rho^2 - R^2) / (2 D rho)) + R^2 acos((D^2 + R^2 - rho^2) / (2 D R))
          - sqrt((-D + rho + R)(D + rho - R)(D - rho + R)(D + rho + R)) / 2

  E. W. Weisstein, "Circle-Circle Intersection", MathWorld,
  https://mathworld.wolfram.com/Circle-CircleIntersection.html . Evaluated here as the sum of
  the two circles' segments cut off by the common chord, which is the same quantity.
- Napkin ring (used by the tests): the part of a sphere of radius R outside a coaxial cylinder of
  radius a has volume ``(4/3) pi (R^2 - a^2)^(3/2)``. E. W. Weisstein, "Spherical Ring",
  MathWorld, https://mathworld.wolfram.com/SphericalRing.html
- Gauss-Legendre quadrature: Abramowitz & Stegun, Handbook of Mathematical Functions (1964),
  25.4.29; nodes from :func:`numpy.polynomial.legendre.leggauss`.

Units: SI throughout (positions, radii, planes in metres; volumes in m^3; fractions
dimensionless). Any consistent length unit works.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from meltcast.errors import MeltcastError

__all__ = [
    "slab_volume",
    "box_volume",
    "cylinder_volume",
    "height_profile",
    "radial_profile",
    "measure_packing",
    "PackingMeasurement",
]

# --------------------------------------------------------------------------------------------
# Quadrature rule: n-point Gauss-Legendre on [0, 1] composed with the smoothstep
# g(t) = t^2 (3 - 2 t), g'(t) = 6 t (1 - t). For a piece [a, a + L]:
#     int f(theta) dtheta  ~=  L * sum_k W[k] f(a + L G[k]).
# --------------------------------------------------------------------------------------------
_GL_POINTS = 20


def _smoothstep_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    t = 0.5 * (x + 1.0)
    nodes = t * t * (3.0 - 2.0 * t)
    weights = 0.5 * w * 6.0 * t * (1.0 - t)
    return np.ascontiguousarray(nodes), np.ascontiguousarray(weights)


_G, _W = _smoothstep_rule(_GL_POINTS)

_PI = math.pi

# --------------------------------------------------------------------------------------------
# Scalar helpers (compiled into the kernels that call them).
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _x_minus_sin(x):
    """x - sin(x) without cancellation for small x (Taylor series up to x^19 below 1)."""
    if x >= 1.0:
        return x - math.sin(x)
    x2 = x * x
    # x^3/3! - x^5/5! + ... - x^19/19!, Horner in x^2
    s = -1.0 / 121645100408832000.0
    s = 1.0 / 355687428096000.0 + x2 * s
    s = -1.0 / 1307674368000.0 + x2 * s
    s = 1.0 / 6227020800.0 + x2 * s
    s = -1.0 / 39916800.0 + x2 * s
    s = 1.0 / 362880.0 + x2 * s
    s = -1.0 / 5040.0 + x2 * s
    s = 1.0 / 120.0 + x2 * s
    s = -1.0 / 6.0 + x2 * s
    return -x * x2 * s


@njit(cache=True)
def _slab1(zc, r, z_lo, z_hi):
    """Volume of one sphere between two planes (exact, via the integrated slice area)."""
    a = z_lo - zc
    b = z_hi - zc
    if a < -r:
        a = -r
    if b > r:
        b = r
    if b <= a:
        return 0.0
    if a + b < 0.0:  # mirror to the upper half: same volume, no cancellation below
        a, b = -b, -a
    # int_a^b pi (r^2 - z^2) dz with u = r - a, w = r - b (0 <= w <= u, u + w <= 2 r):
    #   pi (u - w) (3 r (u + w) - (u^2 + u w + w^2)) / 3, a cap of height h (w = 0, u = h)
    #   giving pi h^2 (3 r - h) / 3.
    u = r - a
    w = r - b
    return _PI * (b - a) * (3.0 * r * (u + w) - (u * u + u * w + w * w)) / 3.0


@njit(cache=True)
def _half_plane(d, rho):
    """Area of the disc |X| <= rho beyond the line X = d (the part with X > d)."""
    if d >= rho:
        return 0.0
    if d <= -rho:
        return _PI * rho * rho
    c = math.sqrt((rho - d) * (rho + d))
    return 0.5 * rho * rho * _x_minus_sin(2.0 * math.atan2(c, d))


@njit(cache=True)
def _corner_pos(x, y, rho):
    """Area of the disc beyond X > x and Y > y for x, y >= 0 (triangle + circular segment)."""
    q = rho * rho - x * x - y * y
    if q <= 0.0:
        return 0.0
    xe = math.sqrt(rho * rho - y * y)  # arc meets Y = y at (xe, y)
    ye = math.sqrt(rho * rho - x * x)  # arc meets X = x at (x, ye)
    lx = q / (xe + x)  # xe - x
    ly = q / (ye + y)  # ye - y
    chord = math.sqrt(lx * lx + ly * ly)
    s = 0.5 * chord / rho
    if s > 1.0:
        s = 1.0
    alpha = 2.0 * math.asin(s)
    return 0.5 * lx * ly + 0.5 * rho * rho * _x_minus_sin(alpha)


@njit(cache=True)
def _quadrant(a, b, rho):
    """Area of the disc with X > a and Y > b, any signs of a and b."""
    if a >= 0.0:
        if b >= 0.0:
            return _corner_pos(a, b, rho)
        return _half_plane(a, rho) - _corner_pos(a, -b, rho)
    if b >= 0.0:
        return _half_plane(b, rho) - _corner_pos(-a, b, rho)
    return _PI * rho * rho - _half_plane(-a, rho) - _half_plane(-b, rho) + _corner_pos(-a, -b, rho)


@njit(cache=True)
def _disc_rect(rho, x0, x1, y0, y1):
    """Area of the disc of radius rho at the origin inside [x0, x1] x [y0, y1].

    Inclusion-exclusion over the rectangle's corners:
    ``A = Q(x0, y0) - Q(x1, y0) - Q(x0, y1) + Q(x1, y1)`` with ``Q(a, b)`` the disc's area with
    ``X > a`` and ``Y > b``.
    """
    if rho <= 0.0:
        return 0.0
    a = _quadrant(x0, y0, rho) - _quadrant(x1, y0, rho) - _quadrant(x0, y1, rho)
    a += _quadrant(x1, y1, rho)
    if a < 0.0:
        return 0.0
    return a


@njit(cache=True)
def _lens(rho, big_r, dist):
    """Overlap area of circles of radii rho and big_r whose centres are dist apart."""
    if rho <= 0.0:
        return 0.0
    if dist >= rho + big_r:
        return 0.0
    if dist <= abs(big_r - rho):
        m = min(rho, big_r)
        return _PI * m * m
    # signed distances from each centre to the common chord
    d1 = ((dist - big_r) * (dist + big_r) + rho * rho) / (2.0 * dist)
    d2 = ((dist - rho) * (dist + rho) + big_r * big_r) / (2.0 * dist)
    if rho <= big_r:
        c2 = (rho - d1) * (rho + d1)
    else:
        c2 = (big_r - d2) * (big_r + d2)
    if c2 < 0.0:
        c2 = 0.0
    c = math.sqrt(c2)
    seg1 = 0.5 * rho * rho * _x_minus_sin(2.0 * math.atan2(c, d1))
    seg2 = 0.5 * big_r * big_r * _x_minus_sin(2.0 * math.atan2(c, d2))
    return seg1 + seg2


@njit(cache=True)
def _polar(s, r):
    """Polar angle asin(s / r) of the height s above the centre, clipped to the poles.

    Written as an atan2 of (s, sqrt(r^2 - s^2)) so that it stays well conditioned near the
    poles, where asin and acos lose half the digits.
    """
    if s >= r:
        return 0.5 * _PI
    if s <= -r:
        return -0.5 * _PI
    return math.atan2(s, math.sqrt((r - s) * (r + s)))


@njit(cache=True)
def _folded_range(zc, r, z_lo, z_hi):
    """Fold the polar-angle range of the planes onto [0, pi/2].

    The slice area depends on |theta| only, so ``int_ta^tb f = 2 int_lo^p f + int_p^hi f`` with
    the returned ``(lo, p, hi)``; ``p == lo`` when nothing is doubled (range on one side of the
    equator). Empty range: ``hi <= lo``.
    """
    ta = _polar(z_lo - zc, r)
    tb = _polar(z_hi - zc, r)
    if ta >= 0.0:
        return ta, ta, tb
    if tb <= 0.0:
        return -tb, -tb, -ta
    return 0.0, min(-ta, tb), max(-ta, tb)


@njit(cache=True)
def _add_break(br, m, d, r, lo, hi):
    """Append the angle acos(d / r), where the slice radius equals d, if it lies in (lo, hi)."""
    if d <= 0.0 or d >= r:
        return m
    t = 0.5 * _PI - _polar(d, r)  # acos(d / r)
    if lo < t < hi:
        br[m] = t
        m += 1
    return m


@njit(cache=True)
def _sort_head(br, m):
    """Insertion sort of br[:m] in place (m is at most 11)."""
    for i in range(1, m):
        v = br[i]
        j = i - 1
        while j >= 0 and br[j] > v:
            br[j + 1] = br[j]
            j -= 1
        br[j + 1] = v


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------



@njit(cache=True)
def _pieces(br, m, t_mid, r, gq, wq, kind, a0, a1, a2, a3):
    """Gauss-Legendre sum of slice area x slice radius over the pieces ``br[:m]`` of the folded
    polar range; pieces below ``t_mid`` stand for both hemispheres (weight 2).

    ``kind`` 0: disc-rectangle slices (``a0..a3`` = x0, x1, y0, y1); 1: lens slices against a
    cylinder (``a0`` = its radius, ``a1`` = axis distance)."""
    v = 0.0
    for j in range(m - 1):
        a = br[j]
        length = br[j + 1] - a
        if length <= 0.0:
            continue
        s = 0.0
        for q in range(gq.size):
            rho = r * math.cos(a + length * gq[q])
            area = _disc_rect(rho, a0, a1, a2, a3) if kind == 0 else _lens(rho, a0, a1)
            s += wq[q] * rho * area
        v += length * s * (2.0 if br[j + 1] <= t_mid else 1.0)
    return v

@njit(cache=True)
def _slab_kernel(z, rad, edges):
    """Solid volume of every sphere in each slab [edges[k], edges[k+1]], summed. -> (nb,)"""
    nb = edges.size - 1
    out = np.zeros(nb)
    for i in range(z.size):
        r = rad[i]
        if r <= 0.0:
            continue
        zc = z[i]
        k = np.searchsorted(edges, zc - r, side="right") - 1
        if k < 0:
            k = 0
        while k < nb and edges[k] < zc + r:
            out[k] += _slab1(zc, r, edges[k], edges[k + 1])
            k += 1
    return out


@njit(cache=True)
def _box_kernel(pos, rad, lo, hi, gq, wq):
    """Sum over spheres of the volume inside the box [lo, hi]."""
    total = 0.0
    br = np.empty(11)
    xs = np.empty(2)
    ys = np.empty(2)
    for i in range(rad.size):
        r = rad[i]
        if r <= 0.0:
            continue
        cx = pos[i, 0]
        cy = pos[i, 1]
        cz = pos[i, 2]
        # squared distance from the centre to the box: beyond r the sphere misses it
        dx = max(lo[0] - cx, 0.0, cx - hi[0])
        dy = max(lo[1] - cy, 0.0, cy - hi[1])
        dz = max(lo[2] - cz, 0.0, cz - hi[2])
        if dx * dx + dy * dy + dz * dz >= r * r:
            continue
        if cx - r >= lo[0] and cx + r <= hi[0] and cy - r >= lo[1] and cy + r <= hi[1]:
            total += _slab1(cz, r, lo[2], hi[2])  # laterally inside: closed form
            continue
        t_lo, t_mid, t_hi = _folded_range(cz, r, lo[2], hi[2])
        if t_hi <= t_lo:
            continue
        xs[0] = lo[0] - cx
        xs[1] = hi[0] - cx
        ys[0] = lo[1] - cy
        ys[1] = hi[1] - cy
        # pieces: the folded range, split where the slice circle touches a side or a corner
        br[0] = t_lo
        br[1] = t_mid
        m = 2
        for j in range(2):
            m = _add_break(br, m, abs(xs[j]), r, t_lo, t_hi)
            m = _add_break(br, m, abs(ys[j]), r, t_lo, t_hi)
            for k in range(2):
                m = _add_break(br, m, math.sqrt(xs[j] * xs[j] + ys[k] * ys[k]), r, t_lo, t_hi)
        br[m] = t_hi
        m += 1
        _sort_head(br, m)
        total += _pieces(br, m, t_mid, r, gq, wq, 0, xs[0], xs[1], ys[0], ys[1])
    return total


@njit(cache=True)
def _cylinder_kernel(pos, rad, radii, z_lo, z_hi, ax, ay, gq, wq):
    """Sum over spheres of the volume inside each coaxial cylinder radii[k]. -> (nr,)"""
    nr = radii.size
    out = np.zeros(nr)
    br = np.empty(5)
    for i in range(rad.size):
        r = rad[i]
        if r <= 0.0:
            continue
        cz = pos[i, 2]
        full = _slab1(cz, r, z_lo, z_hi)
        if full <= 0.0:
            continue
        dist = math.hypot(pos[i, 0] - ax, pos[i, 1] - ay)
        t_lo, t_mid, t_hi = _folded_range(cz, r, z_lo, z_hi)
        for k in range(nr):
            big_r = radii[k]
            if big_r <= 0.0 or dist >= big_r + r:
                continue
            if dist + r <= big_r:
                out[k] += full
                continue
            # pieces: the folded range, split where the slice circle touches the wall
            br[0] = t_lo
            br[1] = t_mid
            m = 2
            m = _add_break(br, m, abs(dist - big_r), r, t_lo, t_hi)
            m = _add_break(br, m, dist + big_r, r, t_lo, t_hi)
            br[m] = t_hi
            m += 1
            _sort_head(br, m)
            out[k] += _pieces(br, m, t_mid, r, gq, wq, 1, big_r, dist, 0.0, 0.0)
    return out


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


def _spheres(pos, rad) -> tuple[np.ndarray, np.ndarray]:
    p = np.ascontiguousarray(pos, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MeltcastError(f"pos must have shape (n, 3), got {p.shape}")
    n = p.shape[0]
    r = np.asarray(rad, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,):
        raise MeltcastError(f"rad must have shape ({n},) to match pos, got {r.shape}")
    r = np.ascontiguousarray(r)
    if not np.all(np.isfinite(p)):
        raise MeltcastError("pos contains non-finite values")
    if not np.all(np.isfinite(r)) or (n and r.min() < 0.0):
        raise MeltcastError(f"rad must be finite and >= 0, got min {r.min() if n else 0.0}")
    return p, r


def _interval(lo, hi, what: str) -> tuple[float, float]:
    lo = float(lo)
    hi = float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise MeltcastError(f"{what}: need finite lo <= hi, got [{lo}, {hi}]")
    return lo, hi


def _edges(edges, what: str) -> np.ndarray:
    e = np.ascontiguousarray(edges, dtype=np.float64)
    if e.ndim != 1 or e.size < 2:
        raise MeltcastError(f"{what} must be a 1-D array of at least 2 edges, got shape {e.shape}")
    if not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0.0):
        raise MeltcastError(f"{what} must be finite and strictly increasing")
    return e


def _axis(axis_xy) -> tuple[float, float]:
    a = np.asarray(axis_xy, dtype=np.float64)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise MeltcastError(f"axis_xy must be two finite numbers, got {axis_xy!r}")
    return float(a[0]), float(a[1])


# --------------------------------------------------------------------------------------------
# Public functions
# --------------------------------------------------------------------------------------------


def slab_volume(pos, rad, z_lo: float, z_hi: float) -> float:
    """Solid volume of the spheres between the planes ``z = z_lo`` and ``z = z_hi``.

    The slab is laterally unbounded: use it with periodic x, y boxes, whose cross-section is the
    whole period. Each sphere contributes exactly the part of it between the planes::

        V = int_a^b pi (r^2 - z^2) dz = pi (b - a) (r^2 - (a^2 + a b + b^2) / 3),

    with ``a = max(z_lo - zc, -r)``, ``b = min(z_hi - zc, r)`` (0 when ``b <= a``). A cap of
    height ``h`` (``a = r - h``, ``b = r``) gives ``pi h^2 (3 r - h) / 3`` (Weisstein,
    "Spherical Cap", MathWorld). Overlapping spheres are counted twice (see the module notes).

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Sphere radii, m (>= 0; a scalar is used for every sphere).
    z_lo, z_hi : float
        Heights of the lower and upper plane, m (``z_lo <= z_hi``).

    Returns
    -------
    float
        Solid volume in the slab, m^3.
    """
    p, r = _spheres(pos, rad)
    z_lo, z_hi = _interval(z_lo, z_hi, "slab")
    if z_hi == z_lo or r.size == 0:
        return 0.0
    return float(_slab_kernel(np.ascontiguousarray(p[:, 2]), r, np.array([z_lo, z_hi]))[0])


def box_volume(pos, rad, lo, hi) -> float:
    """Solid volume of the spheres inside the axis-aligned box ``[lo, hi]``.

    Each sphere's intersection with the box is computed separately and the results are summed,
    so where two spheres overlap the overlap is counted twice (DEM overlaps are ~1e-3 of a
    radius; the error is negligible for packing fractions).

    Per sphere (centre ``c``, radius ``r``): a sphere entirely inside the box or entirely outside
    it, or one whose horizontal extent lies within the box's rectangle, is done in closed form
    (see :func:`slab_volume`). Otherwise ``V = int A(rho(z)) dz`` where ``A`` is the area of the
    slice disc of radius ``rho = sqrt(r^2 - (z - c_z)^2)`` inside the rectangle. ``A`` is exact:
    by inclusion-exclusion it is the disc's area minus the four circular segments beyond the
    sides (``rho^2 (alpha - sin alpha) / 2``, Weisstein, "Circular Segment", MathWorld), plus the
    four corner pieces beyond two adjacent sides (a right triangle plus a circular segment). The
    height integral is taken in ``theta`` (``z = c_z + r sin theta``), split where the slice
    circle touches a side or passes a corner, each piece by 20-point Gauss-Legendre after a
    smoothstep change of variable; the error is at most ~3e-12 of the sphere's volume (~1e-15
    when the centre lies on a face, an edge or a corner).

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Sphere radii, m (>= 0; a scalar is used for every sphere).
    lo, hi : (3,) float
        Lower and upper corner of the box, m (``lo <= hi`` componentwise).

    Returns
    -------
    float
        Solid volume in the box, m^3.
    """
    p, r = _spheres(pos, rad)
    lo_a = np.ascontiguousarray(lo, dtype=np.float64)
    hi_a = np.ascontiguousarray(hi, dtype=np.float64)
    if lo_a.shape != (3,) or hi_a.shape != (3,):
        raise MeltcastError(f"lo and hi must have shape (3,), got {lo_a.shape} and {hi_a.shape}")
    for k in range(3):
        _interval(lo_a[k], hi_a[k], f"box axis {k}")
    if r.size == 0 or np.any(hi_a == lo_a):
        return 0.0
    return float(_box_kernel(p, r, lo_a, hi_a, _G, _W))


def cylinder_volume(pos, rad, radius: float, z_lo: float, z_hi: float, axis_xy=(0.0, 0.0)) -> float:
    """Solid volume of the spheres inside a vertical cylinder between ``z_lo`` and ``z_hi``.

    The cylinder's axis is the vertical line through ``axis_xy``. Per sphere, with ``D`` the
    horizontal distance of its centre from the axis: ``D + r <= radius`` gives the slab volume in
    closed form, ``D >= radius + r`` gives 0, and otherwise ``V = int A(rho(z)) dz`` with the
    lens area of the slice circle (radius ``rho``) and the cylinder's circle (radius ``R``)::

        A = rho^2 acos((D^2 + rho^2 - R^2) / (2 D rho)) + R^2 acos((D^2 + R^2 - rho^2) / (2 D R))
            - sqrt((-D + rho + R)(D + rho - R)(D - rho + R)(D + rho + R)) / 2

    (Weisstein, "Circle-Circle Intersection", MathWorld), ``pi min(rho, R)^2`` when one circle
    lies inside the other. It is evaluated as the two circular segments cut off by the common
    chord, which keeps full relative accuracy for very large cylinders. The height integral is
    split where ``rho = |D - R|`` and ``rho = D + R`` and taken as in :func:`box_volume`; the
    error is at most ~3e-12 of the sphere's volume. Overlapping spheres are counted twice.

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Sphere radii, m (>= 0; a scalar is used for every sphere).
    radius : float
        Cylinder radius, m (>= 0).
    z_lo, z_hi : float
        Bottom and top of the cylinder, m (``z_lo <= z_hi``).
    axis_xy : (2,) float, optional
        x, y of the cylinder axis, m. Default the z axis.

    Returns
    -------
    float
        Solid volume in the cylinder, m^3.
    """
    p, r = _spheres(pos, rad)
    z_lo, z_hi = _interval(z_lo, z_hi, "cylinder height")
    radius = float(radius)
    if not math.isfinite(radius) or radius < 0.0:
        raise MeltcastError(f"cylinder radius must be finite and >= 0, got {radius}")
    ax, ay = _axis(axis_xy)
    if r.size == 0 or radius == 0.0 or z_hi == z_lo:
        return 0.0
    return float(_cylinder_kernel(p, r, np.array([radius]), z_lo, z_hi, ax, ay, _G, _W)[0])


def height_profile(pos, rad, z_edges, area: float) -> np.ndarray:
    """Solid fraction in each horizontal slab ``[z_edges[k], z_edges[k+1]]``.

    ``phi_k = V_k / (area * (z_edges[k+1] - z_edges[k]))`` with ``V_k`` the exact slab volume of
    :func:`slab_volume` (spherical caps, closed form). Each sphere only visits the bins it spans.

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Sphere radii, m (>= 0; a scalar is used for every sphere).
    z_edges : (nb + 1,) float
        Bin edges, m, strictly increasing.
    area : float
        Cross-section of the slabs, m^2 (e.g. ``Lx * Ly`` of a periodic box), > 0.

    Returns
    -------
    (nb,) float
        Solid (packing) fraction of each slab, dimensionless.
    """
    p, r = _spheres(pos, rad)
    e = _edges(z_edges, "z_edges")
    area = float(area)
    if not math.isfinite(area) or area <= 0.0:
        raise MeltcastError(f"area must be finite and > 0, got {area}")
    vol = _slab_kernel(np.ascontiguousarray(p[:, 2]), r, e) if r.size else np.zeros(e.size - 1)
    return vol / (area * np.diff(e))


def radial_profile(pos, rad, r_edges, z_lo: float, z_hi: float, axis_xy=(0.0, 0.0)) -> np.ndarray:
    """Solid fraction in each coaxial annulus ``r_edges[k] <= R < r_edges[k+1]``, ``z_lo..z_hi``.

    The annulus volume is the difference of two :func:`cylinder_volume` values (all radii are
    done in one pass; each sphere only visits the radii whose wall it crosses), and the fraction
    is ``V_k / (pi (r_edges[k+1]^2 - r_edges[k]^2) (z_hi - z_lo))``.

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Sphere radii, m (>= 0; a scalar is used for every sphere).
    r_edges : (nb + 1,) float
        Annulus radii, m, strictly increasing, ``r_edges[0] >= 0`` (0 for a central disc).
    z_lo, z_hi : float
        Bottom and top of the measured height range, m (``z_lo < z_hi``).
    axis_xy : (2,) float, optional
        x, y of the common axis, m. Default the z axis.

    Returns
    -------
    (nb,) float
        Solid (packing) fraction of each annulus, dimensionless.
    """
    p, r = _spheres(pos, rad)
    e = _edges(r_edges, "r_edges")
    if e[0] < 0.0:
        raise MeltcastError(f"r_edges must start at >= 0, got {e[0]}")
    z_lo, z_hi = _interval(z_lo, z_hi, "radial profile height")
    if z_hi == z_lo:
        raise MeltcastError(f"radial profile height range is empty: [{z_lo}, {z_hi}]")
    ax, ay = _axis(axis_xy)
    if r.size:
        cyl = _cylinder_kernel(p, r, e, z_lo, z_hi, ax, ay, _G, _W)
    else:
        cyl = np.zeros(e.size)
    shell = _PI * (e[1:] ** 2 - e[:-1] ** 2) * (z_hi - z_lo)
    return np.diff(cyl) / shell


# ------------------------------------------------------------------------------------------------
# A packed bed in its container: phi_core, phi_bulk, the free surface and the height profile
# ------------------------------------------------------------------------------------------------
class PackingMeasurement(NamedTuple):
    """What :func:`measure_packing` finds (SI units; phi are solid volume fractions).

    ``phi_core`` is NaN exactly when the bed has no core region; ``warning`` then says why in
    one line (and is None otherwise), so no NaN reaches a user without its reason.
    """

    phi_core: float
    phi_bulk: float
    z_surf: float
    profile_z: np.ndarray
    profile_phi: np.ndarray
    warning: str | None = None


def _z_surface(pos, rad, container, d_max: float, reach: float = 1.0) -> float:
    """Mean over lateral cells (about 2 d_max wide) of the highest sphere top of the bed.

    A sphere in flight (thrown out by an impact, or not yet landed) is not the surface. A
    sphere that rests on the bed touches one whose centre is lower (or the floor); a cell's
    highest top with nothing lower within ``reach`` times the sum of the two radii is skipped,
    and the next is tried. ``reach`` is 1 for spheres (contact, to round-off) and larger for
    clumps, whose centres can be further apart in contact than the sum of their
    volume-equivalent radii. A bed at rest is measured exactly as by the plain highest top
    (``pack --peek`` reads beds still settling)."""
    top = pos[:, 2] + rad
    if container.kind == "cylinder":
        R = container.size[0] / 2
        lo = np.array([-R, -R])
        span = np.array([2 * R, 2 * R])
    else:
        lo = np.zeros(2)
        span = np.array(container.size[:2], dtype=float)
    periodic = container.kind == "periodic"  # a cube is measured without a free surface
    nc = np.maximum(1, (span // (2 * d_max)).astype(int))
    ij = np.clip(((pos[:, :2] - lo) / span * nc).astype(int), 0, nc - 1)
    cell = ij[:, 0] * nc[1] + ij[:, 1]
    by_cell = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[by_cell], np.arange(nc[0] * nc[1] + 1))
    f = max(1.0, float(reach)) * (1 + 1e-6)
    high = np.argsort(-top, kind="stable")  # every sphere, highest top first
    neg = -top[high]

    def supported(i) -> bool:
        if pos[i, 2] <= rad[i] * (1 + 1e-6):
            return True  # on the floor
        # a body j within f (r_i + r_j) of i, centre lower, has top_j > z_i - f r_i - (f - 1) r_j
        # >= top_i - f d_max: a prefix of ``high``
        j = high[: np.searchsorted(neg, -(top[i] - f * d_max), side="right")]
        d = pos[j] - pos[i]
        if periodic:
            d[:, :2] -= span * np.round(d[:, :2] / span)
        touch = (d * d).sum(axis=1) <= (f * (rad[j] + rad[i])) ** 2
        return bool(np.any(touch & (pos[j, 2] < pos[i, 2])))

    best = []
    for c in range(nc[0] * nc[1]):
        members = by_cell[bounds[c]:bounds[c + 1]]
        if members.size == 0:
            continue
        order = members[np.argsort(-top[members], kind="stable")]
        k = 0
        while k + 1 < order.size and not supported(order[k]):  # in flight: not the surface
            k += 1
        best.append(top[order[k]])
    return float(np.mean(best))


def _no_core(what: str, size: float, margin: float, m: float) -> str:
    return (f"no core region: the {what} ({1e3 * size:.3g} mm) is thinner than 2 x margin "
            f"(2 x {margin:g} largest diameters = {2e3 * m:.3g} mm), so phi_core is undefined; "
            "use more particles, a wider container or a smaller core margin (phi_bulk is still measured)")


def measure_packing(pos, rad, container, *, margin: float = 3.0, n_bins: int | None = None,
                    reach: float = 1.0) -> PackingMeasurement:
    """Packing fractions of a bed in its container (exact solid volumes).

    Parameters
    ----------
    pos : (n, 3) float
        Sphere centres, m.
    rad : (n,) float
        Radii, m.
    container : meltcast.dem.engine.Container
        The container the bed lies in.
    margin : float
        Width of the band left out of the core region next to the floor, the side walls and the
        free surface, in largest diameters.
    n_bins : int, optional
        Bins of the height profile (default: half a largest diameter each).
    reach : float
        A body counts as resting on the bed (not in flight, see :func:`_z_surface`) when a
        lower body's centre is within ``reach`` times the sum of their radii: 1 for spheres
        (default), 2 for clumps (``rad`` is then the volume-equivalent radius).

    Returns
    -------
    PackingMeasurement
        ``phi_core``: solid fraction in the core region ``margin`` largest diameters away from
        the floor, the walls and the free surface (the whole periodic cross-section; or the box
        or cylinder shrunk by the margin). ``phi_bulk``: all solid over the container volume up
        to the free surface ``z_surf``, the mean over lateral cells (2 d_max wide) of the highest
        sphere top. In a fully periodic ``cube`` both are the total solid fraction. The profile:
        solid fraction in horizontal slabs from the floor to ``z_surf``.
    """
    d_max = 2.0 * float(rad.max())
    vol = (4.0 / 3.0) * math.pi * rad**3
    if container.kind == "cube":
        L = container.size[0]
        phi = float(vol.sum() / L**3)
        edges = np.linspace(0, L, (n_bins or max(4, int(L / (d_max / 2)))) + 1)
        wrapped = pos.copy()
        wrapped[:, 2] %= L
        prof = height_profile(wrapped, rad, edges, L * L)
        return PackingMeasurement(phi, phi, L, 0.5 * (edges[1:] + edges[:-1]), prof)
    z_surf = _z_surface(pos, rad, container, d_max, reach)
    m = margin * d_max
    z_lo, z_hi = m, z_surf - m
    A = container.cross_section
    warning = None
    if z_hi <= z_lo:
        phi_core = float("nan")
        warning = _no_core("bed", z_surf, margin, m)
    elif container.kind == "periodic":
        phi_core = slab_volume(pos, rad, z_lo, z_hi) / (A * (z_hi - z_lo))
    elif container.kind == "box":
        Lx, Ly = container.size
        if Lx <= 2 * m or Ly <= 2 * m:
            phi_core = float("nan")
            warning = _no_core("box", min(Lx, Ly), margin, m)
        else:
            lo, hi = np.array([m, m, z_lo]), np.array([Lx - m, Ly - m, z_hi])
            phi_core = box_volume(pos, rad, lo, hi) / float(np.prod(hi - lo))
    else:
        Rc = container.size[0] / 2 - m
        if Rc <= 0:
            phi_core = float("nan")
            warning = _no_core("cylinder", container.size[0], margin, m)
        else:
            phi_core = cylinder_volume(pos, rad, Rc, z_lo, z_hi) / (math.pi * Rc**2 * (z_hi - z_lo))
    phi_bulk = float(vol.sum() / (A * z_surf))
    nb = n_bins or max(4, int(z_surf / (d_max / 2)))
    edges = np.linspace(0.0, z_surf, nb + 1)
    prof = height_profile(pos, rad, edges, A)
    return PackingMeasurement(float(phi_core), phi_bulk, z_surf, 0.5 * (edges[1:] + edges[:-1]), prof, warning)
