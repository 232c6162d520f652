"""Tests of meltcast.geometry.shapes: library meshes, mass properties, mesh loading/repair, shape specs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from meltcast.errors import MeltcastError
from meltcast.geometry.shapes import (
    HMX_HABIT,
    MassProperties,
    ShapeError,
    cube_mesh,
    ellipsoid_mesh,
    equivalent_diameter,
    hmx_polyhedron_mesh,
    load_mesh,
    mass_properties,
    scale_to_equivalent_diameter,
    shape_from_spec,
    sphere_mesh,
)

UNIT_VOLUME = math.pi / 6.0  # volume of the sphere of diameter 1

LIBRARY = {
    "sphere": sphere_mesh,
    "cube": cube_mesh,
    "polyhedron": hmx_polyhedron_mesh,
    "ellipsoid": lambda: ellipsoid_mesh(1.25, 1.0, 1.0),
}


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _export(mesh: trimesh.Trimesh, path) -> str:
    mesh.export(str(path))
    return str(path)


# ------------------------------------------------------------------ library meshes


@pytest.mark.parametrize("name", sorted(LIBRARY))
def test_library_meshes_are_unit_solids(name):
    mesh = LIBRARY[name]()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert equivalent_diameter(mesh) == pytest.approx(1.0, rel=1e-12)
    mp = mass_properties(mesh)
    assert mp.volume == pytest.approx(UNIT_VOLUME, rel=1e-12)
    assert np.allclose(mp.centre_of_mass, 0.0, atol=1e-12)
    assert mesh.body_count == 1


def test_sphere_volume_and_radius():
    mesh = sphere_mesh()
    assert mesh.volume == pytest.approx(UNIT_VOLUME, rel=1e-12)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert r.min() == pytest.approx(0.5, rel=5e-3) and r.max() == pytest.approx(0.5, rel=5e-3)
    mp = mass_properties(mesh)
    # solid sphere: I = m d^2 / 10, the same about every axis
    assert np.allclose(mp.principal_moments, UNIT_VOLUME / 10, rtol=2e-3)
    # a coarser and a larger sphere
    big = sphere_mesh(d=3.0, subdivisions=1)
    assert big.volume == pytest.approx(math.pi / 6 * 27, rel=1e-12)
    assert len(big.faces) == 80


@pytest.mark.parametrize("ratios", [(1.25, 1.0, 1.0), (2.0, 1.0, 0.5), (1.0, 3.0, 1.5)])
def test_ellipsoid_principal_moments_match_analytic(ratios):
    mesh = ellipsoid_mesh(*ratios, subdivisions=3)
    mp = mass_properties(mesh, density=2.0)
    # the smooth ellipsoid of the same ratios and volume
    s = (0.125 / np.prod(ratios)) ** (1 / 3)
    a, b, c = s * np.asarray(ratios)
    m = 2.0 * UNIT_VOLUME
    analytic = m / 5 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    assert mp.mass == pytest.approx(m, rel=1e-12)
    assert np.allclose(mp.principal_moments, np.sort(analytic), rtol=1e-2)
    # axes along x, y, z: the inertia tensor is diagonal in the mesh frame
    assert np.allclose(np.diag(mp.inertia), analytic, rtol=1e-2)
    assert np.allclose(mp.inertia - np.diag(np.diag(mp.inertia)), 0.0, atol=1e-6 * m)


def test_ellipsoid_without_rescaling_keeps_semi_axes():
    mesh = ellipsoid_mesh(3.0, 2.0, 1.0, d_eq=None)
    ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    assert np.allclose(ext, [6.0, 4.0, 2.0], rtol=1e-9)
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * 6.0, rel=1e-2)


def test_hmx_polyhedron_habit():
    mesh = hmx_polyhedron_mesh()
    assert len(mesh.vertices) == 18 and len(mesh.faces) == 32
    assert trimesh.convex.is_convex(mesh)
    mp = mass_properties(mesh)
    proj = mesh.vertices @ mp.principal_axes
    ext = proj.max(axis=0) - proj.min(axis=0)
    # extents along the principal axes (ascending moments -> longest axis first)
    assert ext / ext[1] == pytest.approx([1.5, 1.0, 0.8], abs=0.01)
    # twelve planar faces: the four 2/m forms (4 + 4 + 2 + 2 faces)
    normals = np.unique(np.round(mesh.face_normals, 6), axis=0)
    n_faces = [len({(h, k, l), (-h, -k, -l), (-h, k, -l), (h, -k, l)}) for h, k, l in HMX_HABIT]
    assert n_faces == [4, 4, 2, 2] and len(normals) == 12
    # centrosymmetric
    assert np.allclose(np.sort(mesh.vertices, axis=0), np.sort(-mesh.vertices, axis=0))
    # the same shape at another size
    big = hmx_polyhedron_mesh(d_eq=2.0)
    assert np.allclose(big.vertices, 2.0 * mesh.vertices)


# ------------------------------------------------------------------ mass properties


def test_box_mass_properties_are_analytic():
    lx, ly, lz = 3.0, 2.0, 1.0
    shift = np.array([1.0, -2.0, 0.5])
    box = trimesh.creation.box(extents=(lx, ly, lz))
    box.apply_translation(shift)
    rho = 1905.0
    mp = mass_properties(box, density=rho)
    m = rho * lx * ly * lz
    assert isinstance(mp, MassProperties)
    assert mp.volume == pytest.approx(6.0, rel=1e-12)
    assert mp.mass == pytest.approx(m, rel=1e-12)
    assert np.allclose(mp.centre_of_mass, shift, atol=1e-12)
    analytic = m / 12 * np.array([ly**2 + lz**2, lx**2 + lz**2, lx**2 + ly**2])
    assert np.allclose(mp.inertia, np.diag(analytic), rtol=1e-12, atol=1e-9 * m)
    assert np.allclose(mp.principal_moments, np.sort(analytic), rtol=1e-12)
    # principal axes: columns, right-handed, in the order of the moments (x has the least)
    assert np.linalg.det(mp.principal_axes) == pytest.approx(1.0)
    assert np.allclose(mp.principal_axes, np.eye(3), atol=1e-12)
    assert np.allclose(mp.principal_axes @ np.diag(mp.principal_moments) @ mp.principal_axes.T,
                       mp.inertia, rtol=1e-12, atol=1e-9 * m)
    # immutable
    with pytest.raises(ValueError):
        mp.inertia[0, 0] = 0.0


def test_cube_mass_properties():
    mesh = cube_mesh()
    s = (math.pi / 6) ** (1 / 3)
    assert np.allclose(mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0), s)
    mp = mass_properties(mesh)
    assert np.allclose(mp.principal_moments, mp.mass * s**2 / 6, rtol=1e-12)
    assert np.allclose(mp.inertia, np.eye(3) * mp.mass * s**2 / 6, atol=1e-14)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), shift=st.tuples(*[st.floats(-10, 10)] * 3))
def test_mass_properties_follow_rigid_motions(seed, shift):
    mesh = hmx_polyhedron_mesh()
    ref = mass_properties(mesh)
    rot = _random_rotation(seed)
    moved = trimesh.Trimesh(mesh.vertices @ rot.T + np.asarray(shift), mesh.faces, process=False)
    mp = mass_properties(moved)
    assert mp.volume == pytest.approx(ref.volume, rel=1e-9)
    assert np.allclose(mp.centre_of_mass, shift, atol=1e-9)
    assert np.allclose(mp.inertia, rot @ ref.inertia @ rot.T, atol=1e-9)
    assert np.allclose(mp.principal_moments, ref.principal_moments, rtol=1e-9)
    assert np.linalg.det(mp.principal_axes) == pytest.approx(1.0)


def test_mass_properties_agree_with_trimesh():
    mesh = ellipsoid_mesh(2.0, 1.0, 0.7)
    mesh.apply_translation([0.3, -0.1, 2.0])
    mp = mass_properties(mesh)
    assert np.allclose(mp.centre_of_mass, mesh.center_mass, atol=1e-12)
    assert np.allclose(mp.inertia, mesh.moment_inertia, atol=1e-12)


def test_mass_properties_reject_bad_input():
    open_mesh = trimesh.Trimesh(sphere_mesh().vertices, sphere_mesh().faces[5:], process=False)
    with pytest.raises(ShapeError, match="not closed"):
        mass_properties(open_mesh)
    with pytest.raises(ShapeError, match="density"):
        mass_properties(cube_mesh(), density=-1.0)
    with pytest.raises(ShapeError, match="Trimesh"):
        mass_properties("cube")


# ------------------------------------------------------------------ loading and repair


def test_loads_valid_files_in_every_format(tmp_path):
    ref = hmx_polyhedron_mesh(d_eq=3.0)
    for suffix in (".stl", ".obj", ".ply"):
        mesh = load_mesh(_export(ref, tmp_path / f"hmx{suffix}"))
        assert mesh.is_watertight and mesh.volume == pytest.approx(ref.volume, rel=1e-6)
        assert len(mesh.vertices) == len(ref.vertices)
    # STL stores unwelded triangles: welding is needed (and done) even without repair
    mesh = load_mesh(tmp_path / "hmx.stl", repair=False)
    assert mesh.volume == pytest.approx(ref.volume, rel=1e-6)
    # ... and it is reading, not repairing: counted apart, so a clean file reports no repairs
    assert mesh.metadata["welded_vertices"] == 78 and mesh.metadata["repairs"] == []
    assert load_mesh(tmp_path / "hmx.stl").metadata["repairs"] == []


def test_hole_is_not_closed(tmp_path):
    sphere = sphere_mesh(subdivisions=2)
    # remove the fan of faces around one vertex: a pentagonal/hexagonal hole, too big to fill
    keep = ~np.any(sphere.faces == sphere.faces[0, 0], axis=1)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    path = _export(holed, tmp_path / "holed.stl")
    with pytest.raises(ShapeError, match="not closed") as info:
        load_mesh(path)
    msg = str(info.value)
    assert "\n" not in msg and "holed.stl" in msg and "open edges" in msg
    assert isinstance(info.value, MeltcastError)


def test_small_holes_are_filled(tmp_path):
    sphere = sphere_mesh(subdivisions=2)
    missing_triangle = trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False)
    pair = sphere.face_adjacency[0]
    keep = np.ones(len(sphere.faces), dtype=bool)
    keep[pair] = False
    missing_quad = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    for name, mesh in (("tri", missing_triangle), ("quad", missing_quad)):
        path = _export(mesh, tmp_path / f"{name}.stl")
        fixed = load_mesh(path)
        assert fixed.is_watertight and fixed.is_winding_consistent
        assert fixed.volume == pytest.approx(sphere.volume, rel=1e-5)
        assert any("filled 1 small hole" in r for r in fixed.metadata["repairs"])
        with pytest.raises(ShapeError, match="not closed"):
            load_mesh(path, repair=False)


@pytest.mark.parametrize(
    "content",
    [b"", b"\x00\xff" * 300, bytes(range(256)) * 7, b"solid x\nfacet normal 0 0\nendsolid\n",
     b"hello, this is not a mesh\n"],
)
@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_garbage_files_raise_shape_error(tmp_path, content, suffix):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(content)
    with pytest.raises(ShapeError) as info:
        load_mesh(path)
    assert "\n" not in str(info.value) and "garbage" in str(info.value)


@settings(max_examples=30, deadline=None)
@given(
    content=st.binary(min_size=1, max_size=400),
    suffix=st.sampled_from([".stl", ".obj", ".ply"]),
)
def test_random_bytes_never_escape_as_other_errors(tmp_path_factory, content, suffix):
    path = tmp_path_factory.mktemp("bytes") / f"random{suffix}"
    path.write_bytes(content)
    with pytest.raises(ShapeError):
        load_mesh(path)


def test_missing_and_unsupported_files(tmp_path):
    with pytest.raises(ShapeError, match="does not exist"):
        load_mesh(tmp_path / "absent.stl")
    (tmp_path / "shape.txt").write_text("sphere")
    with pytest.raises(ShapeError, match="unsupported file type"):
        load_mesh(tmp_path / "shape.txt")


def test_inverted_normals_are_repaired(tmp_path):
    sphere = sphere_mesh(subdivisions=2)
    inverted = trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False)
    assert inverted.volume < 0
    path = _export(inverted, tmp_path / "inverted.stl")
    fixed = load_mesh(path)
    assert fixed.volume == pytest.approx(sphere.volume, rel=1e-6)
    assert np.all(np.einsum("ij,ij->i", fixed.face_normals, fixed.triangles_center) > 0)
    assert any("inverted" in r for r in fixed.metadata["repairs"])
    with pytest.raises(ShapeError, match="inside out"):
        load_mesh(path, repair=False)


def test_inconsistent_winding_is_repaired(tmp_path):
    sphere = sphere_mesh(subdivisions=2)
    faces = sphere.faces.copy()
    faces[::3] = faces[::3, ::-1]
    path = _export(trimesh.Trimesh(sphere.vertices, faces, process=False), tmp_path / "mixed.ply")
    fixed = load_mesh(path)
    # (PLY stores float32 coordinates)
    assert fixed.is_winding_consistent and fixed.volume == pytest.approx(sphere.volume, rel=1e-6)
    with pytest.raises(ShapeError, match="not consistently oriented"):
        load_mesh(path, repair=False)


def test_degenerate_and_duplicate_faces_are_removed(tmp_path):
    cube = cube_mesh()
    faces = np.vstack([cube.faces, cube.faces[:2], cube.faces[3:4, ::-1], [[0, 0, 1]]])
    path = _export(trimesh.Trimesh(cube.vertices, faces, process=False), tmp_path / "dirty.ply")
    fixed = load_mesh(path)
    assert len(fixed.faces) == 12 and fixed.volume == pytest.approx(UNIT_VOLUME, rel=1e-6)
    with pytest.raises(ShapeError, match="degenerate"):
        load_mesh(path, repair=False)


def test_two_disjoint_spheres_are_rejected(tmp_path):
    a = sphere_mesh(subdivisions=1)
    b = sphere_mesh(subdivisions=1)
    b.apply_translation([3.0, 0.0, 0.0])
    path = _export(trimesh.util.concatenate([a, b]), tmp_path / "two.obj")
    with pytest.raises(ShapeError, match="2 disconnected bodies"):
        load_mesh(path)


def test_non_manifold_mesh_is_rejected(tmp_path):
    # a cube with an extra fin: one edge shared by three faces
    cube = cube_mesh()
    v = np.vstack([cube.vertices, [[0.0, 0.0, 2.0]]])
    faces = np.vstack([cube.faces, [[1, 3, len(v) - 1]]])  # (1, 3) is an edge of the cube
    path = _export(trimesh.Trimesh(v, faces, process=False), tmp_path / "fin.obj")
    with pytest.raises(ShapeError, match="not a manifold"):
        load_mesh(path)


# ------------------------------------------------------------------ scaling


@settings(max_examples=20, deadline=None)
@given(d_eq=st.floats(1e-6, 1e4), shift=st.tuples(*[st.floats(-100, 100)] * 3))
def test_scale_to_equivalent_diameter(d_eq, shift):
    mesh = hmx_polyhedron_mesh(d_eq=2.5)
    mesh.apply_translation(shift)
    before = mesh.vertices.copy()
    scaled = scale_to_equivalent_diameter(mesh, d_eq)
    assert np.array_equal(mesh.vertices, before)  # the input is not modified
    assert scaled.volume == pytest.approx(math.pi / 6 * d_eq**3, rel=1e-9)
    assert equivalent_diameter(scaled) == pytest.approx(d_eq, rel=1e-9)
    assert np.allclose(mass_properties(scaled).centre_of_mass, 0.0, atol=1e-9 * d_eq)


def test_scale_rejects_bad_diameters():
    for bad in (0.0, -1.0, float("nan"), float("inf"), "1", True):
        with pytest.raises(ShapeError, match="d_eq"):
            scale_to_equivalent_diameter(cube_mesh(), bad)


# ------------------------------------------------------------------ specs


def test_shape_from_spec_keywords():
    assert np.allclose(shape_from_spec("sphere").vertices, sphere_mesh().vertices)
    assert np.allclose(shape_from_spec(" Cube ").vertices, cube_mesh().vertices)
    assert np.allclose(shape_from_spec("polyhedron").vertices, hmx_polyhedron_mesh().vertices)
    ell = shape_from_spec("ellipsoid:1.25:1:1")
    ext = ell.vertices.max(axis=0) - ell.vertices.min(axis=0)
    assert ext[0] / ext[1] == pytest.approx(1.25) and ext[1] == pytest.approx(ext[2])
    for spec in ("sphere", "cube", "polyhedron", "ellipsoid:2:1:0.5", "ELLIPSOID:1:1:1"):
        mesh = shape_from_spec(spec)
        assert equivalent_diameter(mesh) == pytest.approx(1.0, rel=1e-12)
        assert np.allclose(mass_properties(mesh).centre_of_mass, 0.0, atol=1e-12)


def test_shape_from_spec_file_is_normalised(tmp_path):
    big = ellipsoid_mesh(2.0, 1.0, 1.0, d_eq=7.0, subdivisions=2)
    big.apply_translation([5.0, 5.0, 5.0])
    path = _export(big, tmp_path / "grain.STL")
    mesh = shape_from_spec(str(path))
    assert equivalent_diameter(mesh) == pytest.approx(1.0, rel=1e-6)
    assert np.allclose(mass_properties(mesh).centre_of_mass, 0.0, atol=1e-6)


@pytest.mark.parametrize(
    "spec, fragment",
    [
        ("blob", "not a known shape"),
        ("ellipsoid", "needs its axis ratios"),
        ("ellipsoid:1:2", "three axis ratios"),
        ("ellipsoid:1:2:3:4", "three axis ratios"),
        ("ellipsoid:a:1:1", "not a number"),
        ("ellipsoid:-1:1:1", "finite number > 0"),
        ("ellipsoid:0:1:1", "finite number > 0"),
        ("ellipsoid:inf:1:1", "finite number > 0"),
        ("", "not a known shape"),
        (3, "not a string"),
        (None, "not a string"),
    ],
)
def test_bad_specs_are_rejected(spec, fragment):
    with pytest.raises(ShapeError) as info:
        shape_from_spec(spec)
    msg = str(info.value)
    assert fragment in msg and "\n" not in msg
    assert "valid forms" in msg and "'ellipsoid:a:b:c'" in msg and "'sphere'" in msg


def test_spec_with_missing_file():
    with pytest.raises(ShapeError, match="does not exist"):
        shape_from_spec("no/such/grain.stl")


def test_bad_library_arguments():
    with pytest.raises(ShapeError, match="subdivisions"):
        sphere_mesh(subdivisions=9)
    with pytest.raises(ShapeError, match="b = "):
        ellipsoid_mesh(1.0, 0.0, 1.0)
    with pytest.raises(ShapeError, match="d = "):
        sphere_mesh(d=-2.0)
