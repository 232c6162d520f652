"""Tests of meltcast.dem.measure: exact solid volume of spheres in slabs, boxes and cylinders."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from meltcast.dem.measure import (
    box_volume,
    cylinder_volume,
    height_profile,
    radial_profile,
    slab_volume,
)
from meltcast.errors import MeltcastError

PI = math.pi
REL = 1e-12  # the analytic cases are far more accurate than the 1e-10 the module promises

PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# Monte-Carlo comparisons draw their points from a seed that hypothesis picks; derandomize keeps
# the examples (and so the seeds) fixed, so a 4-sigma test cannot fail by bad luck on some run.
MC = settings(max_examples=25, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow])


def ball(r: float) -> float:
    return 4.0 / 3.0 * PI * r**3


def cap(r: float, h: float) -> float:
    return PI * h * h * (3.0 * r - h) / 3.0


def one(c, r):
    return np.array([c], dtype=float), np.array([r], dtype=float)


# ------------------------------------------------------------------------------------------------
# closed-form cases
# ------------------------------------------------------------------------------------------------


def test_sphere_fully_inside_every_region():
    r = 0.7e-3
    c = (1.0e-3, -2.0e-3, 0.5e-3)
    pos, rad = one(c, r)
    v = ball(r)
    assert slab_volume(pos, rad, -1.0, 1.0) == pytest.approx(v, rel=REL)
    assert box_volume(pos, rad, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]) == pytest.approx(v, rel=REL)
    assert cylinder_volume(pos, rad, 1.0, -1.0, 1.0) == pytest.approx(v, rel=REL)
    assert cylinder_volume(pos, rad, 1e-3, -1.0, 1.0, axis_xy=c[:2]) == pytest.approx(v, rel=REL)
    area = 2.0e-6
    phi = height_profile(pos, rad, [-2e-3, -1e-3, 2e-3, 3e-3], area)
    assert phi.shape == (3,)
    assert phi[0] == 0.0 and phi[2] == 0.0
    assert phi[1] * area * 3e-3 == pytest.approx(v, rel=REL)
    prof = radial_profile(pos, rad, [0.0, 1e-2, 2e-2], -1.0, 1.0)
    assert prof[1] == 0.0
    assert prof[0] * PI * 1e-4 * 2.0 == pytest.approx(v, rel=REL)


def test_sphere_box_touching_faces_from_inside_is_whole():
    # the box's faces touch the sphere: both code paths (closed form and quadrature) agree
    pos, rad = one((0.0, 0.0, 0.0), 1.0)
    for hi_y in (1.0, 2.0):
        got = box_volume(pos, rad, [-1.0, -1.0, -1.0], [1.0, hi_y, 1.0])
        assert got == pytest.approx(ball(1.0), rel=REL)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_plane_through_centre_halves(axis):
    r = 2.0
    pos, rad = one((0.3, -0.2, 0.1), r)
    lo = np.full(3, -10.0)
    hi = np.full(3, 10.0)
    lo[axis] = pos[0, axis]
    assert box_volume(pos, rad, lo, hi) == pytest.approx(ball(r) / 2, rel=REL)
    if axis == 2:
        assert slab_volume(pos, rad, pos[0, 2], 10.0) == pytest.approx(ball(r) / 2, rel=REL)
        assert slab_volume(pos, rad, -10.0, pos[0, 2]) == pytest.approx(ball(r) / 2, rel=REL)
        got = cylinder_volume(pos, rad, 20.0, pos[0, 2], 10.0)
        assert got == pytest.approx(ball(r) / 2, rel=REL)


@pytest.mark.parametrize("h", [1e-6, 1e-3, 0.05, 0.3, 0.5, 1.0, 1.5, 1.99])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_cap_matches_formula(h, axis):
    r = 1.0
    pos, rad = one((0.0, 0.0, 0.0), r)
    exact = cap(r, h)
    lo = np.full(3, -5.0)
    hi = np.full(3, 5.0)
    lo[axis] = r - h  # upper cap
    assert box_volume(pos, rad, lo, hi) == pytest.approx(exact, rel=1e-10)
    lo[axis] = -5.0
    hi[axis] = -(r - h)  # lower cap
    assert box_volume(pos, rad, lo, hi) == pytest.approx(exact, rel=1e-10)
    if axis == 2:
        assert slab_volume(pos, rad, r - h, 5.0) == pytest.approx(exact, rel=1e-12)
        assert slab_volume(pos, rad, -5.0, -(r - h)) == pytest.approx(exact, rel=1e-12)
        assert cylinder_volume(pos, rad, 3.0, r - h, 5.0) == pytest.approx(exact, rel=1e-12)


def test_cap_in_si_units():
    r = 0.25e-3
    h = 0.1e-3
    pos, rad = one((5e-3, 5e-3, 1e-3), r)
    assert slab_volume(pos, rad, 1e-3 + r - h, 1.0) == pytest.approx(cap(r, h), rel=1e-12)


@pytest.mark.parametrize(
    ("lo", "hi", "fraction"),
    [
        ([0, 0, 0], [9, 9, 9], 1 / 8),  # centre on a corner
        ([-9, 0, 0], [9, 9, 9], 1 / 4),  # on an edge parallel to x
        ([0, -9, 0], [9, 9, 9], 1 / 4),  # ... to y
        ([0, 0, -9], [9, 9, 9], 1 / 4),  # ... to z
        ([-9, -9, 0], [9, 9, 9], 1 / 2),  # on a face normal to z
        ([-9, 0, -9], [9, 9, 9], 1 / 2),  # ... normal to y
        ([0, -9, -9], [9, 9, 9], 1 / 2),  # ... normal to x
        ([-9, -9, -9], [0, 0, 0], 1 / 8),  # the opposite corner
        ([-9, -9, -9], [0, 9, 9], 1 / 2),
    ],
)
def test_box_corner_edge_face(lo, hi, fraction):
    r = 1.3
    c = np.array([0.4, -0.7, 2.1])
    pos, rad = one(c, r)
    got = box_volume(pos, rad, c + np.array(lo, float), c + np.array(hi, float))
    assert got == pytest.approx(fraction * ball(r), rel=REL)


@pytest.mark.parametrize("radius_factor", [1.0, 1.5, 3.0])
def test_cylinder_on_axis_wide_enough_is_whole(radius_factor):
    r = 0.4
    pos, rad = one((1.0, 2.0, 0.0), r)
    got = cylinder_volume(pos, rad, radius_factor * r, -1.0, 1.0, axis_xy=(1.0, 2.0))
    assert got == pytest.approx(ball(r), rel=REL)


@pytest.mark.parametrize("a_over_r", [0.5, 1e-3, 0.1, 0.9, 0.999])
def test_cylinder_coaxial_napkin_ring(a_over_r):
    r = 2.0
    a = a_over_r * r
    pos, rad = one((0.0, 0.0, 0.0), r)
    # sphere minus the napkin ring outside the cylinder: (4/3) pi (R^3 - (R^2 - a^2)^(3/2)),
    # with the difference written without cancellation for small a
    exact = ball(r) * -math.expm1(1.5 * math.log1p(-(a_over_r**2)))
    assert cylinder_volume(pos, rad, a, -5.0, 5.0) == pytest.approx(exact, rel=1e-11)


def test_cylinder_half_height_napkin_ring():
    # the upper half of the same solid is half of it (the z range cuts through the centre)
    r, a = 1.0, 0.5
    pos, rad = one((0.0, 0.0, 0.0), r)
    exact = ball(r) * (1.0 - (1.0 - a * a) ** 1.5)
    assert cylinder_volume(pos, rad, a, 0.0, 5.0) == pytest.approx(exact / 2, rel=REL)


@pytest.mark.parametrize("big", [1e4, 1e6, 1e9])
def test_sphere_on_wall_of_huge_cylinder_is_half(big):
    r = 1e-3
    radius = big * r
    pos, rad = one((radius, 0.0, 0.0), r)  # centre exactly on the wall
    got = cylinder_volume(pos, rad, radius, -1.0, 1.0)
    # the wall bends away by y^2 / 2R: first-order deficit pi r^4 / (8 R), relative 3 r / 16 R
    assert got == pytest.approx(ball(r) / 2, rel=0.25 / big)
    assert got < ball(r) / 2
    assert got == pytest.approx(ball(r) / 2 - PI * r**4 / (8 * radius), rel=max(1e-11, 10 / big**2))
    # the same sphere on the wall of a shifted axis
    pos2, _ = one((3.0, 4.0 + radius, 0.0), r)
    got2 = cylinder_volume(pos2, rad, radius, -1.0, 1.0, axis_xy=(3.0, 4.0))
    assert got2 == pytest.approx(ball(r) / 2, rel=0.25 / big)


def test_sphere_outside_every_region_is_zero():
    pos, rad = one((0.0, 0.0, 0.0), 1.0)
    assert slab_volume(pos, rad, 1.0, 2.0) == 0.0
    assert box_volume(pos, rad, [1.0, -2.0, -2.0], [2.0, 2.0, 2.0]) == 0.0
    assert box_volume(pos, rad, [0.71, 0.71, -2.0], [2.0, 2.0, 2.0]) == 0.0  # beyond the corner
    assert cylinder_volume(pos, rad, 1.0, -2.0, 2.0, axis_xy=(2.0, 0.0)) == 0.0
    assert slab_volume(np.zeros((0, 3)), np.zeros(0), 0.0, 1.0) == 0.0


def test_many_spheres_sum_and_scalar_radius():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0.0, 1.0, (50, 3))
    total = 50 * ball(0.01)
    assert box_volume(pos, 0.01, [-1, -1, -1], [2, 2, 2]) == pytest.approx(total, rel=REL)
    assert slab_volume(pos, 0.01, -1, 2) == pytest.approx(total, rel=REL)
    assert cylinder_volume(pos, 0.01, 5.0, -1, 2) == pytest.approx(total, rel=REL)


def test_bad_input_raises():
    pos, rad = one((0.0, 0.0, 0.0), 1.0)
    with pytest.raises(MeltcastError):
        slab_volume(np.zeros((2, 2)), [1.0, 1.0], 0.0, 1.0)
    with pytest.raises(MeltcastError):
        slab_volume(pos, [1.0, 1.0], 0.0, 1.0)
    with pytest.raises(MeltcastError):
        slab_volume(pos, [-1.0], 0.0, 1.0)
    with pytest.raises(MeltcastError):
        slab_volume(pos, rad, 1.0, 0.0)
    with pytest.raises(MeltcastError):
        box_volume(pos, rad, [0, 0, 1], [1, 1, 0])
    with pytest.raises(MeltcastError):
        cylinder_volume(pos, rad, -1.0, 0.0, 1.0)
    with pytest.raises(MeltcastError):
        height_profile(pos, rad, [0.0, 0.0, 1.0], 1.0)
    with pytest.raises(MeltcastError):
        height_profile(pos, rad, [0.0, 1.0], 0.0)
    with pytest.raises(MeltcastError):
        radial_profile(pos, rad, [-1.0, 1.0], 0.0, 1.0)
    with pytest.raises(MeltcastError):
        radial_profile(pos, rad, [0.0, 1.0], 1.0, 1.0)


# ------------------------------------------------------------------------------------------------
# properties
# ------------------------------------------------------------------------------------------------

coord = st.floats(-1.0, 1.0, allow_nan=False)
radius = st.floats(0.05, 1.0, allow_nan=False)
spheres = st.lists(st.tuples(coord, coord, coord, radius), min_size=1, max_size=4).map(
    lambda s: (np.array([t[:3] for t in s], float), np.array([t[3] for t in s], float))
)
frac = st.floats(0.0, 1.0, allow_nan=False)
boxes = st.tuples(
    st.tuples(*[st.floats(-1.5, 1.0, allow_nan=False)] * 3),
    st.tuples(*[st.floats(0.02, 2.5, allow_nan=False)] * 3),
).map(lambda t: (np.array(t[0]), np.array(t[0]) + np.array(t[1])))


def total(rad):
    return float(np.sum(4.0 / 3.0 * PI * rad**3))


@PROPS
@given(spheres, st.floats(-2.0, 2.0), st.floats(0.0, 1.0), st.floats(0.01, 3.0))
def test_slabs_are_additive(sph, z_lo, t, dz):
    pos, rad = sph
    z_hi = z_lo + dz
    z_mid = z_lo + t * dz
    whole = slab_volume(pos, rad, z_lo, z_hi)
    parts = slab_volume(pos, rad, z_lo, z_mid) + slab_volume(pos, rad, z_mid, z_hi)
    assert parts == pytest.approx(whole, abs=1e-13 * total(rad))
    edges = np.linspace(z_lo, z_hi, 7)
    phi = height_profile(pos, rad, edges, 2.0)
    assert np.all(phi >= 0.0)
    assert float(np.sum(phi * 2.0 * np.diff(edges))) == pytest.approx(
        slab_volume(pos, rad, edges[0], edges[-1]), abs=1e-13 * total(rad)
    )


@PROPS
@given(spheres, boxes, st.integers(0, 2), frac)
def test_boxes_are_additive(sph, box, axis, t):
    pos, rad = sph
    lo, hi = box
    cut = lo[axis] + t * (hi[axis] - lo[axis])
    hi_a = hi.copy()
    hi_a[axis] = cut
    lo_b = lo.copy()
    lo_b[axis] = cut
    whole = box_volume(pos, rad, lo, hi)
    parts = box_volume(pos, rad, lo, hi_a) + box_volume(pos, rad, lo_b, hi)
    assert parts == pytest.approx(whole, abs=1e-11 * total(rad))
    assert 0.0 <= whole <= total(rad) * (1 + 1e-12)
    if axis == 2:  # a box wider than every sphere's reach is a slab
        assert box_volume(pos, rad, [-3, -3, lo[2]], [3, 3, hi[2]]) == pytest.approx(
            slab_volume(pos, rad, lo[2], hi[2]), abs=1e-13 * total(rad)
        )


@PROPS
@given(spheres, boxes, st.tuples(*[st.floats(0.0, 0.5)] * 6))
def test_box_volume_is_monotone(sph, box, grow):
    pos, rad = sph
    lo, hi = box
    small = box_volume(pos, rad, lo, hi)
    large = box_volume(pos, rad, lo - np.array(grow[:3]), hi + np.array(grow[3:]))
    assert large >= small - 1e-12 * total(rad)


@PROPS
@given(
    spheres,
    st.lists(st.floats(0.01, 2.5), min_size=2, max_size=6, unique=True),
    st.floats(-1.5, 0.5),
    st.floats(0.05, 2.5),
    st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
)
def test_annuli_sum_to_cylinder_and_grow(sph, radii, z_lo, dz, axis):
    pos, rad = sph
    z_hi = z_lo + dz
    edges = np.sort(np.array(radii))
    edges = np.concatenate([[0.0], edges[edges > 1e-6]])
    phi = radial_profile(pos, rad, edges, z_lo, z_hi, axis_xy=axis)
    assert np.all(phi >= -1e-12)
    shells = phi * PI * np.diff(edges**2) * dz
    cyl = [cylinder_volume(pos, rad, e, z_lo, z_hi, axis_xy=axis) for e in edges]
    assert float(np.sum(shells)) == pytest.approx(cyl[-1], abs=1e-11 * total(rad))
    assert np.all(np.diff(cyl) >= -1e-12 * total(rad))  # monotone in the radius
    # a cylinder wider than every sphere's reach is a slab
    assert cylinder_volume(pos, rad, 10.0, z_lo, z_hi, axis_xy=axis) == pytest.approx(
        slab_volume(pos, rad, z_lo, z_hi), rel=1e-13, abs=1e-15
    )


def _mc_check(pos, rad, exact_each, inside, seed):
    """Compare each sphere's volume in a region with 1e5 points drawn uniformly in that sphere."""
    rng = np.random.default_rng(seed)
    n_pts = 100_000
    est = 0.0
    var = 0.0
    slack = 0.0
    for c, r, v_exact in zip(pos, rad, exact_each):
        u = rng.normal(size=(n_pts, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        pts = c + u * (r * rng.random(n_pts) ** (1.0 / 3.0))[:, None]
        vb = 4.0 / 3.0 * PI * r**3
        est += vb * np.count_nonzero(inside(pts)) / n_pts
        p = min(max(v_exact / vb, 0.0), 1.0)
        var += vb * vb * p * (1.0 - p) / n_pts
        slack += 2.0 * vb / n_pts  # two points' worth: binomial counts near p = 0 or 1
    assert abs(est - float(np.sum(exact_each))) <= 4.0 * math.sqrt(var) + slack


@MC
@given(spheres, boxes, st.integers(0, 2**32 - 1))
def test_box_matches_monte_carlo(sph, box, seed):
    pos, rad = sph
    lo, hi = box
    each = [box_volume(pos[i : i + 1], rad[i : i + 1], lo, hi) for i in range(rad.size)]
    assert box_volume(pos, rad, lo, hi) == pytest.approx(sum(each), rel=1e-12, abs=1e-300)
    _mc_check(pos, rad, each, lambda p: np.all((p >= lo) & (p <= hi), axis=1), seed)


@MC
@given(
    spheres,
    st.floats(0.02, 2.0),
    st.floats(-1.5, 0.5),
    st.floats(0.05, 2.5),
    st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    st.integers(0, 2**32 - 1),
)
def test_cylinder_matches_monte_carlo(sph, big_r, z_lo, dz, axis, seed):
    pos, rad = sph
    z_hi = z_lo + dz
    each = [
        cylinder_volume(pos[i : i + 1], rad[i : i + 1], big_r, z_lo, z_hi, axis)
        for i in range(rad.size)
    ]

    def inside(p):
        d2 = (p[:, 0] - axis[0]) ** 2 + (p[:, 1] - axis[1]) ** 2
        return (d2 <= big_r * big_r) & (p[:, 2] >= z_lo) & (p[:, 2] <= z_hi)

    _mc_check(pos, rad, each, inside, seed)


@MC
@given(spheres, st.floats(-1.5, 1.0), st.floats(0.02, 2.5), st.integers(0, 2**32 - 1))
def test_slab_matches_monte_carlo(sph, z_lo, dz, seed):
    pos, rad = sph
    z_hi = z_lo + dz
    each = [slab_volume(pos[i : i + 1], rad[i : i + 1], z_lo, z_hi) for i in range(rad.size)]
    _mc_check(pos, rad, each, lambda p: (p[:, 2] >= z_lo) & (p[:, 2] <= z_hi), seed)


# --------------------------------------------------------------------------------------------
# measure_packing: a bed in its container
# --------------------------------------------------------------------------------------------


def _lattice_bed(nx: int, nz: int, d: float = 1.0):
    """Simple-cubic spheres of diameter d filling [0, nx d]^2 x [0, nz d] (phi = pi/6)."""
    g = (np.arange(nx) + 0.5) * d
    z = (np.arange(nz) + 0.5) * d
    pos = np.array([[x, y, zz] for x in g for y in g for zz in z])
    return pos, np.full(len(pos), d / 2)


def test_measure_packing_core_of_a_lattice_is_pi_over_6():
    from meltcast.dem.engine import Container
    from meltcast.dem.measure import measure_packing

    pos, rad = _lattice_bed(6, 12)
    m = measure_packing(pos, rad, Container("periodic", (6.0, 6.0)), margin=2.0)
    assert m.warning is None
    assert m.z_surf == pytest.approx(12.0)
    # the core runs from 2 d to 10 d: whole layers, so exactly the lattice's pi/6
    assert m.phi_core == pytest.approx(PI / 6, rel=1e-12)
    assert m.phi_bulk == pytest.approx(PI / 6, rel=1e-12)
    assert m.profile_z.size == m.profile_phi.size > 4


@pytest.mark.parametrize("kind, size, what", [
    ("periodic", (6.0, 6.0), "the bed (4 mm)"),
    ("box", (3.0, 3.0), "the box (3 mm)"),
    ("cylinder", (3.0,), "the cylinder (3 mm)"),
])
def test_measure_packing_without_a_core_says_why(kind, size, what):
    """No core region: phi_core is NaN *and* a one-line warning names the bed or the container,
    the margin, and that phi_bulk is still measured; phi_bulk stays finite."""
    from meltcast.dem.engine import Container
    from meltcast.dem.measure import measure_packing

    n_side = 6 if kind == "periodic" else 3
    pos, rad = _lattice_bed(n_side, 4 if kind == "periodic" else 20, d=1e-3)
    if kind == "cylinder":
        pos[:, :2] -= 1.5e-3
    m = measure_packing(pos, rad, Container(kind, tuple(s * 1e-3 for s in size)), margin=2.0)
    assert math.isnan(m.phi_core) and math.isfinite(m.phi_bulk) and m.phi_bulk > 0
    assert m.warning.startswith("no core region: ") and what in m.warning
    assert "2 x margin (2 x 2 largest diameters = 4 mm)" in m.warning and "phi_bulk" in m.warning
    assert "\n" not in m.warning


def test_a_sphere_in_flight_is_not_the_free_surface():
    """A sphere thrown high above a bed (or a spray of them, apart) does not lift z_surf and
    empty the core; a sphere resting on the bed does (it touches one below)."""
    from meltcast.dem.engine import Container
    from meltcast.dem.measure import measure_packing

    pos, rad = _lattice_bed(6, 12)
    box = Container("periodic", (6.0, 6.0))
    ref = measure_packing(pos, rad, box, margin=2.0)
    fliers = np.array([[3.0, 3.0, 20.0], [1.2, 4.4, 17.5], [4.6, 1.5, 15.0]])  # far apart, near nothing
    m = measure_packing(np.vstack([pos, fliers]), np.concatenate([rad, np.full(3, 0.5)]), box, margin=2.0)
    assert m.z_surf == ref.z_surf == pytest.approx(12.0)
    assert m.phi_core == pytest.approx(ref.phi_core, rel=1e-12)
    # one resting in the hollow of four top spheres (touching them) is the surface of its
    # lateral cell (one of 3 x 3): the mean z_surf rises by a ninth of its height above the bed
    rest = np.array([[3.0, 3.0, 11.5 + math.sqrt(0.5)]])
    m = measure_packing(np.vstack([pos, rest]), np.concatenate([rad, [0.5]]), box, margin=2.0)
    assert m.z_surf == pytest.approx(12.0 + math.sqrt(0.5) / 9)
    # clumps (reach 2: centres in contact may be further apart than the equivalent radii): a
    # body 1.6 radii-sums above the bed still rests, one 3 above is in flight
    near = np.array([[3.0, 3.0, 11.5 + 1.6]])
    far = np.array([[3.0, 3.0, 11.5 + 3.0]])
    for extra, rests in ((near, True), (far, False)):
        m = measure_packing(np.vstack([pos, extra]), np.concatenate([rad, [0.5]]), box, margin=2.0, reach=2.0)
        assert (m.z_surf > 12.0 + 1e-9) == rests
        m = measure_packing(np.vstack([pos, extra]), np.concatenate([rad, [0.5]]), box, margin=2.0)
        assert m.z_surf == pytest.approx(12.0)  # spheres: neither touches the bed
