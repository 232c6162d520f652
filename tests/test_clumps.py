"""Sphere-clump templates: bubble-pack and greedy generators, fidelity metrics, body frame, I/O."""

import json
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from meltcast.geometry.clumps import (
    ClumpTemplate,
    clump_metrics,
    greedy_inscribed_clump,
    intersection_angle,
    medial_axis_clump,
    principal_frame,
    rho_theta_grid,
)
from meltcast.errors import DataError, MeltcastError

AXES = (1.5, 1.0, 1.0)


def ellipsoid(a, b, c, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    m.vertices = m.vertices * np.array([a, b, c])
    return m


@pytest.fixture(scope="module")
def ell():
    return ellipsoid(*AXES)


@pytest.fixture(scope="module")
def ball():
    return trimesh.creation.icosphere(subdivisions=3)


@pytest.fixture(scope="module")
def ell_clump(ell):
    return medial_axis_clump(ell, rho=0.3, theta=160.0)


@pytest.fixture(scope="module")
def grid(ell):
    return rho_theta_grid(ell, [0.6, 0.45, 0.3], [120.0, 140.0, 160.0, 170.0])


def one_line(exc_info):
    msg = str(exc_info.value)
    assert msg and "\n" not in msg
    return msg


# ---------------------------------------------------------------------------------------------


def test_intersection_angle_convention():
    c0, c1 = np.zeros(3), np.array([2.0, 0.0, 0.0])
    assert intersection_angle(c0, 1.0, c1, 1.0) == pytest.approx(0.0, abs=1e-9)  # touching
    assert intersection_angle(c0, 1.0, 3 * c1, 1.0) == pytest.approx(0.0, abs=1e-9)  # disjoint
    assert intersection_angle(c0, 1.0, c1, 3.0) == pytest.approx(180.0)  # internally tangent
    assert intersection_angle(c0, 0.5, c1, 3.0) == pytest.approx(180.0)  # nested
    d = math.sqrt(2.0)  # radii meet at a right angle
    assert intersection_angle(c0, 1.0, np.array([d, 0, 0]), 1.0) == pytest.approx(90.0)
    assert intersection_angle(c0, 2.0, np.array([1.0, 0, 0]), 1.0) == pytest.approx(180.0)  # internal
    # more overlap -> larger angle
    angles = [float(intersection_angle(c0, 1.0, np.array([x, 0, 0]), 1.0)) for x in (1.9, 1.5, 1.0, 0.5)]
    assert angles == sorted(angles)


def test_sphere_gives_single_sphere(ball):
    t = medial_axis_clump(ball)
    assert t.n_spheres == 1 or t.radii[0] > 3 * t.radii[1:].max()
    inradius = 1.0 * math.cos(math.radians(3.0))  # icosphere(3) faces lie within ~0.5 % of r = 1
    assert t.radii[0] >= inradius - 0.01
    assert np.linalg.norm(t.centres[0]) < 0.01
    m = t.metrics
    assert 0.97 <= m["volume_ratio"] <= 1.0 + 3 * m["volume_ratio_stderr"]
    assert m["rms_deviation"] < 0.005 and m["hausdorff"] < 0.01
    assert m["max_protrusion"] <= 1e-12


def test_volume_estimator_against_exact_sphere(ball):
    r = 0.9
    m = clump_metrics((np.zeros((1, 3)), np.array([r])), ball, seed=3)
    exact = 4.0 / 3.0 * math.pi * r**3 / ball.volume
    assert m["volume_ratio_stderr"] < 2e-3
    assert abs(m["volume_ratio"] - exact) < max(4 * m["volume_ratio_stderr"], 1e-3)
    d_eq = (6 * ball.volume / math.pi) ** (1 / 3)
    # gap between the r = 0.9 sphere and the icosphere lies in [inradius - 0.9, 1 - 0.9]
    assert 0.094 / d_eq <= m["hausdorff"] <= 0.1 / d_eq + 1e-9
    assert 0.094 / d_eq <= m["rms_deviation"] <= 0.1 / d_eq + 1e-9
    assert m["n_spheres"] == 1


def test_ellipsoid_acceptance(ell_clump):
    m = ell_clump.metrics
    assert 0.9 <= m["volume_ratio"] <= 1.05
    assert m["rms_deviation"] < 0.05
    assert m["hausdorff"] < 0.1
    assert m["max_protrusion"] <= 1e-12
    assert ell_clump.n_spheres >= 3
    s = ell_clump.settings
    assert s["method"] == "medial_axis" and s["rho"] == 0.3 and s["theta"] == 160.0
    # the radius-ratio rule holds
    assert ell_clump.radii.min() >= 0.3 * ell_clump.radii.max() * (1 - 1e-9)
    # the angle rule holds between every pair
    c, r = ell_clump.centres, ell_clump.radii
    ang = intersection_angle(c[:, None, :], r[:, None], c[None, :, :], r[None, :])
    assert ang[~np.eye(len(r), dtype=bool)].max() <= 160.0 + 1e-9


def test_sphere_count_grows_with_theta_and_fidelity_holds(grid):
    rows = {(g["rho"], g["theta"]): g for g in grid}
    for rho in (0.6, 0.45, 0.3):
        seq = [rows[(rho, th)] for th in (120.0, 140.0, 160.0, 170.0)]
        n = [g["n_spheres"] for g in seq]
        assert n == sorted(n) and n[-1] > n[0]
        for prev, nxt in zip(seq, seq[1:]):
            assert nxt["volume_ratio"] >= prev["volume_ratio"] - 0.01
            assert nxt["rms_deviation"] <= prev["rms_deviation"] + 0.005
    for th in (120.0, 140.0, 160.0, 170.0):  # lower rho only adds smaller spheres
        seq = [rows[(rho, th)] for rho in (0.6, 0.45, 0.3)]
        assert [g["n_spheres"] for g in seq] == sorted(g["n_spheres"] for g in seq)
        for prev, nxt in zip(seq, seq[1:]):
            assert nxt["volume_ratio"] >= prev["volume_ratio"] - 0.005
    assert 0.9 <= rows[(0.3, 160.0)]["volume_ratio"] <= 1.05


def test_grid_matches_single_generator(grid, ell_clump):
    row = next(g for g in grid if g["rho"] == 0.3 and g["theta"] == 160.0)
    assert row["n_spheres"] == ell_clump.n_spheres
    assert row["volume_ratio"] == pytest.approx(ell_clump.metrics["volume_ratio"], abs=1e-12)


def test_greedy_agrees_with_medial(ell, ell_clump):
    g = greedy_inscribed_clump(ell)
    assert g.settings["method"] == "greedy_inscribed"
    assert abs(g.metrics["volume_ratio"] - ell_clump.metrics["volume_ratio"]) < 0.03
    assert g.metrics["rms_deviation"] < 0.05
    assert g.metrics["max_protrusion"] <= 1e-12
    assert g.radii.min() >= 0.3 * g.radii.max() * (1 - 1e-9)
    assert np.allclose(g.inertia, ell_clump.inertia) and g.volume == ell_clump.volume
    capped = greedy_inscribed_clump(ell, n_spheres=2, metrics=False)
    assert capped.n_spheres == 2 and capped.metrics == {}


def test_greedy_single_sphere(ball):
    g = greedy_inscribed_clump(ball, resolution=32)
    assert g.n_spheres == 1 and g.metrics["volume_ratio"] > 0.97


def test_body_frame_and_inertia():
    R = Rotation.from_euler("xyz", [30.0, 50.0, 70.0], degrees=True).as_matrix()
    m = ellipsoid(*AXES)
    m.vertices = m.vertices @ R.T + np.array([3.0, -2.0, 1.0])
    t = medial_axis_clump(m, max_spheres=6)
    assert np.allclose(t.origin, [3.0, -2.0, 1.0], atol=1e-9)
    assert np.allclose(t.rotation.T @ t.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(t.rotation) == pytest.approx(1.0)
    # the long axis of the ellipsoid is the first body axis
    assert abs(t.rotation[:, 0] @ R[:, 0]) == pytest.approx(1.0, abs=1e-9)
    # inertia is diagonal in the body frame and equals the stored principal moments
    body = trimesh.Trimesh((m.vertices - t.origin) @ t.rotation, m.faces, process=False)
    inertia = trimesh.triangles.mass_properties(body.triangles, density=1.0).inertia
    assert np.abs(inertia - np.diag(np.diag(inertia))).max() < 1e-10 * np.abs(inertia).max()
    assert np.allclose(np.diag(inertia), t.inertia, rtol=1e-10)
    assert np.allclose(body.center_mass, 0.0, atol=1e-12)
    # analytic ellipsoid of the same volume: I_x = V (b^2 + c^2) / 5, ...
    s = (t.volume / (4.0 / 3.0 * math.pi * np.prod(AXES))) ** (1 / 3)
    a, b, c = (s * x for x in AXES)
    analytic = np.array([b * b + c * c, a * a + c * c, a * a + b * b]) * t.volume / 5.0
    assert np.allclose(t.inertia, np.sort(analytic), rtol=2e-5)
    assert t.d_eq == pytest.approx((6 * t.volume / math.pi) ** (1 / 3))
    # clump spheres spread along the long body axis, centred on the centre of mass
    assert np.ptp(t.centres[:, 0]) > np.ptp(t.centres[:, 1:])
    assert principal_frame(m)[2] == pytest.approx(t.inertia)
    # metrics read the template in its own frame: the same spheres given in the mesh frame agree
    # (up to the sampling error: the QMC box is oriented differently)
    m_body = clump_metrics(t, m)
    m_mesh = clump_metrics((t.origin + t.centres @ t.rotation.T, t.radii), m)
    tol = 4 * math.hypot(m_body["volume_ratio_stderr"], m_mesh["volume_ratio_stderr"]) + 1e-3
    assert abs(m_body["volume_ratio"] - m_mesh["volume_ratio"]) < tol
    assert m_body["rms_deviation"] == pytest.approx(m_mesh["rms_deviation"], rel=0.05)


def test_save_load_roundtrip(ell_clump, tmp_path):
    p = ell_clump.save(tmp_path / "ell.json")
    back = ClumpTemplate.load(p)
    assert back == ell_clump
    for name in ("centres", "radii", "inertia", "origin", "rotation"):
        assert np.array_equal(getattr(back, name), getattr(ell_clump, name))
    assert back.volume == ell_clump.volume and back.d_eq == ell_clump.d_eq
    assert back.settings == ell_clump.settings and back.metrics == ell_clump.metrics
    assert back.n_spheres == ell_clump.n_spheres
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataError) as e:
        ClumpTemplate.load(tmp_path / "bad.json")
    one_line(e)
    (tmp_path / "other.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(DataError) as e:
        ClumpTemplate.load(tmp_path / "other.json")
    one_line(e)
    with pytest.raises(DataError) as e:
        ClumpTemplate.load(tmp_path / "missing.json")
    one_line(e)


def test_template_is_frozen(ell_clump):
    with pytest.raises(Exception):
        ell_clump.volume = 1.0
    with pytest.raises(ValueError):
        ell_clump.radii[0] = 1.0


def test_scaled_laws(ell, ell_clump):
    s = 2.5
    t = ell_clump.scaled(s * ell_clump.d_eq)
    assert t.d_eq == pytest.approx(s * ell_clump.d_eq)
    assert np.allclose(t.radii, s * ell_clump.radii, rtol=1e-14)
    assert np.allclose(t.centres, s * ell_clump.centres, rtol=1e-14)
    assert t.volume == pytest.approx(s**3 * ell_clump.volume, rel=1e-14)
    assert np.allclose(t.inertia, s**5 * ell_clump.inertia, rtol=1e-14)
    assert np.allclose(t.rotation, ell_clump.rotation)
    assert t.metrics == ell_clump.metrics and t.n_spheres == ell_clump.n_spheres
    # the scaled template still fits the (internally rescaled) mesh equally well
    again = clump_metrics(t, ell)
    assert again["volume_ratio"] == pytest.approx(ell_clump.metrics["volume_ratio"], abs=1e-9)
    back = t.scaled(ell_clump.d_eq)
    assert np.allclose(back.radii, ell_clump.radii, rtol=1e-13)
    with pytest.raises(MeltcastError) as e:
        ell_clump.scaled(-1.0)
    one_line(e)


def test_max_spheres_cap_is_a_prefix(ell, ell_clump):
    t = medial_axis_clump(ell, rho=0.3, theta=160.0, max_spheres=3, metrics=False)
    assert t.n_spheres == 3
    assert np.array_equal(t.radii, ell_clump.radii[:3])
    assert np.array_equal(t.centres, ell_clump.centres[:3])
    one = medial_axis_clump(ell, max_spheres=1, metrics=False)
    assert one.n_spheres == 1


def test_deterministic(ell, ell_clump):
    again = medial_axis_clump(ell, rho=0.3, theta=160.0)
    assert again == ell_clump
    other = medial_axis_clump(ell, rho=0.3, theta=160.0, seed=5)
    assert 0.9 <= other.metrics["volume_ratio"] <= 1.05


@pytest.mark.parametrize("rho", [0.0, -0.1, 1.5, float("nan"), "x", None])
def test_bad_rho(ell, rho):
    with pytest.raises(MeltcastError) as e:
        medial_axis_clump(ell, rho=rho)
    assert "rho" in one_line(e)
    with pytest.raises(MeltcastError) as e:
        greedy_inscribed_clump(ell, rho=rho)
    assert "rho" in one_line(e)


@pytest.mark.parametrize("theta", [0.0, 180.0, 200.0, -5.0, float("inf")])
def test_bad_theta(ell, theta):
    with pytest.raises(MeltcastError) as e:
        medial_axis_clump(ell, theta=theta)
    assert "theta" in one_line(e)
    with pytest.raises(MeltcastError) as e:
        rho_theta_grid(ell, [0.3], [theta])
    assert "theta" in one_line(e)


def test_bad_other_arguments(ell):
    for kwargs in ({"max_spheres": 0}, {"max_spheres": 2.5}, {"n_surface": 3}):
        with pytest.raises(MeltcastError) as e:
            medial_axis_clump(ell, **kwargs)
        one_line(e)
    for kwargs in ({"n_spheres": 0}, {"resolution": 4}, {"resolution": 1000}, {"min_gain": 2.0}):
        with pytest.raises(MeltcastError) as e:
            greedy_inscribed_clump(ell, **kwargs)
        one_line(e)
    open_mesh = trimesh.Trimesh(ell.vertices, ell.faces[:-5], process=False)
    with pytest.raises(MeltcastError) as e:
        medial_axis_clump(open_mesh)
    assert "watertight" in one_line(e)
    with pytest.raises(MeltcastError) as e:
        medial_axis_clump("not a mesh")
    one_line(e)
    with pytest.raises(MeltcastError) as e:
        clump_metrics((np.zeros((2, 3)), np.array([1.0])), ell)
    one_line(e)


def test_template_validation():
    ok = dict(centres=[[0.0, 0.0, 0.0]], radii=[1.0], volume=4.0, inertia=[1.0, 1.0, 1.0], d_eq=2.0)
    ClumpTemplate(**ok)
    for bad in ({"radii": [-1.0]}, {"radii": [1.0, 2.0]}, {"centres": [[0.0, 0.0]]},
                {"volume": 0.0}, {"inertia": [1.0, -1.0, 1.0]}, {"rotation": np.ones((3, 3))},
                {"settings": {"x": object()}}):
        with pytest.raises(MeltcastError) as e:
            ClumpTemplate(**{**ok, **bad})
        one_line(e)


def test_inverted_mesh_is_handled(ell, ell_clump):
    inv = ell.copy()
    inv.invert()
    t = medial_axis_clump(inv, rho=0.3, theta=160.0, metrics=False)
    assert t.volume == pytest.approx(ell_clump.volume)
    assert t.n_spheres == ell_clump.n_spheres


def test_box_crystal_like_shape():
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.8])
    t = medial_axis_clump(box, rho=0.3, theta=140.0)
    assert t.n_spheres >= 2
    assert 0.7 <= t.metrics["volume_ratio"] <= 1.0 + 3 * t.metrics["volume_ratio_stderr"]
    assert t.metrics["max_protrusion"] <= 1e-12


def test_one_mass_properties_path(ell):
    """The body frame and the template's mass properties come from shapes.mass_properties (the
    one mesh mass-properties path), to the bit."""
    from meltcast.geometry.shapes import mass_properties

    mp = mass_properties(ell)
    origin, rotation, moments = principal_frame(ell)
    np.testing.assert_array_equal(origin, mp.centre_of_mass)
    np.testing.assert_array_equal(rotation, mp.principal_axes)
    np.testing.assert_array_equal(moments, mp.principal_moments)
    t = medial_axis_clump(ell, max_spheres=3, metrics=False)
    assert t.volume == mp.volume
    np.testing.assert_array_equal(t.inertia, mp.principal_moments)


def test_template_records_what_load_mesh_repaired(tmp_path):
    from meltcast.geometry.shapes import load_mesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 1.0))
    keep = ~np.all(np.isclose(box.vertices[box.faces][:, :, 2], 0.5), axis=1)
    trimesh.Trimesh(box.vertices, box.faces[keep], process=False).export(tmp_path / "open.stl")
    mesh = load_mesh(tmp_path / "open.stl")
    t = medial_axis_clump(mesh, max_spheres=3)
    assert t.metrics["repairs"] == ["filled 1 small hole(s)"]
    assert ClumpTemplate.from_dict(json.loads(json.dumps(t.to_dict()))).metrics["repairs"] == t.metrics["repairs"]
    g = greedy_inscribed_clump(mesh, n_spheres=3, metrics=False)
    assert g.metrics == {"repairs": ["filled 1 small hole(s)"]}
    clean = medial_axis_clump(trimesh.creation.box(extents=(1.0, 2.0, 1.0)), max_spheres=3)
    assert "repairs" not in clean.metrics
