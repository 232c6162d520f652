"""Particle shapes as closed triangle meshes, for the rigid-clump DEM and for shape statistics.

The DEM engine represents a non-spherical HMX crystal as a rigid clump of overlapping spheres.
Whatever sphere approximation it builds, the clump's mass, centre of mass and inertia tensor must be
those of the *true* crystal shape, and the clump must be filled from a well-defined solid. This
module provides that solid: a closed, consistently oriented, single-body triangle mesh
(:class:`trimesh.Trimesh`), plus its exact mass properties.

What is here
------------
- :func:`load_mesh` -- read an STL/OBJ/PLY file, repair what is safely repairable and reject what
  is not a usable solid with a one-line :class:`ShapeError`.
- :func:`mass_properties` / :class:`MassProperties` -- volume, centre of mass and inertia tensor of
  the polyhedron itself (exact for the mesh; no voxels, no spheres).
- :func:`equivalent_diameter`, :func:`scale_to_equivalent_diameter` -- the volume-equivalent sphere
  diameter ``d_eq = (6 V / pi)^(1/3)``, the size measure laser diffraction reports.
- A shape library built in code: :func:`sphere_mesh`, :func:`ellipsoid_mesh`, :func:`cube_mesh`
  and :func:`hmx_polyhedron_mesh` (an approximation of the beta-HMX crystal habit).
- :func:`shape_from_spec` -- turn a :attr:`meltcast.materials.ParticleClass.shape` string into a
  mesh at unit equivalent diameter, centred at its centre of mass.

Conventions
-----------
Meshes carry no unit: a library shape has ``d_eq = 1`` (so scaling by the particle diameter, in any
unit, gives the particle), a loaded file keeps the file's coordinates. Mass properties are in the
mesh's length unit: volume ``L^3``, inertia per unit density ``L^5`` (times ``density`` otherwise).

Sources
-------
- Volume and inertia of a closed triangle mesh by summing signed tetrahedra (divergence theorem):
  J. Blow and A. Binstock, "How to find the inertia tensor (or other mass properties) of a 3D solid
  body represented by a triangle mesh" (2004); the tetrahedron covariance used below,
  ``int x x^T dV = V/20 (sum_i p_i p_i^T + s s^T)`` with ``s = sum_i p_i``, is the standard simplex
  moment formula (see also F. Tonon, J. Math. Stat. 1 (2005) 8-11).
- Ellipsoid moments ``I_x = m (b^2 + c^2) / 5``: any rigid-body text (e.g. Goldstein, *Classical
  Mechanics*, 3rd ed., 2002).
- beta-HMX habit: see :func:`hmx_polyhedron_mesh`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import HalfspaceIntersection

from meltcast.errors import MeltcastError

__all__ = [
    "ShapeError",
    "MassProperties",
    "MESH_SUFFIXES",
    "SHAPE_KEYWORDS",
    "HMX_CELL",
    "HMX_HABIT",
    "load_mesh",
    "equivalent_diameter",
    "scale_to_equivalent_diameter",
    "mass_properties",
    "sphere_mesh",
    "ellipsoid_mesh",
    "cube_mesh",
    "hmx_polyhedron_mesh",
    "shape_from_spec",
]

#: File types :func:`load_mesh` reads (lower-case suffixes).
MESH_SUFFIXES = (".stl", ".obj", ".ply")

#: Keywords :func:`shape_from_spec` understands (besides ``ellipsoid:a:b:c`` and file paths).
SHAPE_KEYWORDS = ("sphere", "cube", "polyhedron")

#: beta-HMX unit cell used by :func:`hmx_polyhedron_mesh`, space group P2_1/n setting (the
#: P2_1/c cell of the same lattice is a=6.54, b=11.05, c=8.70 A, beta=124.3 deg):
#: ``(a, b, c)`` in angstrom and the monoclinic angle ``beta`` in degrees.
HMX_CELL = (6.54, 11.05, 7.37, 102.7)

#: Face forms ``{hkl}`` (P2_1/n setting) of the approximated beta-HMX habit and their central
#: distances (arbitrary unit, relative to {011}). See :func:`hmx_polyhedron_mesh`.
HMX_HABIT = {(0, 1, 1): 1.00, (1, 1, 0): 1.31, (0, 1, 0): 1.43, (1, 0, 1): 0.97}

_VALID_SPECS = (
    "'sphere', 'cube', 'polyhedron' (beta-HMX habit), 'ellipsoid:a:b:c' (three positive axis "
    "ratios) or the path of an .stl/.obj/.ply file"
)
_MERGE_REL = 1e-9  # vertices closer than this fraction of the bounding-box diagonal are one vertex
_AREA_REL = 1e-12  # a face with |cross| below this times diagonal^2 has no area
_VOLUME_REL = 1e-12  # a solid with |volume| below this times diagonal^3 has no volume


class ShapeError(MeltcastError):
    """A particle shape is unusable: unreadable file, not a closed single solid, or a bad spec."""


def _one_line(text: object) -> str:
    """``text`` as one line (exception texts from readers may span several)."""
    return " ".join(str(text).split())


# --------------------------------------------------------------------------------------------
# Topology of a face list (all numpy/scipy: trimesh's graph repairs need networkx, which is not a
# meltcast dependency, so winding and hole repairs are done here).
# --------------------------------------------------------------------------------------------


def _diagonal(vertices: np.ndarray) -> float:
    if len(vertices) == 0:
        return 0.0
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


def _merge_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Weld vertices that coincide to ``_MERGE_REL`` of the size; return the number removed."""
    diag = _diagonal(vertices)
    quantum = diag * _MERGE_REL if diag > 0 else 1.0
    keys = np.round((vertices - vertices.min(axis=0)) / quantum).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    return vertices[first], inverse[faces], len(vertices) - len(first)


def _drop_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def _degenerate_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces with a repeated vertex or (numerically) zero area."""
    repeated = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    )
    return repeated | _zero_area_mask(vertices, faces, _diagonal(vertices))


def _zero_area_mask(vertices: np.ndarray, faces: np.ndarray, diag: float) -> np.ndarray:
    tri = vertices[faces]
    cross = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return cross <= _AREA_REL * diag**2


def _duplicate_mask(faces: np.ndarray) -> np.ndarray:
    """Faces that repeat an earlier face's vertex set (either orientation)."""
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    mask = np.ones(len(faces), dtype=bool)
    mask[first] = False
    return mask


@dataclass(frozen=True)
class _Edges:
    """Edge bookkeeping of a face list: directed edge ``3 f + j`` runs ``faces[f, j] -> j+1``."""

    directed: np.ndarray  # (3 nf, 2) int
    open_edges: np.ndarray  # indices into ``directed`` of edges used by one face only
    n_nonmanifold: int  # undirected edges used by three or more faces
    pair_a: np.ndarray  # for each edge shared by exactly two faces: one directed copy ...
    pair_b: np.ndarray  # ... and the other
    n_misoriented: int  # shared edges traversed in the same direction by both faces


def _edges(faces: np.ndarray) -> _Edges:
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    lo = directed.min(axis=1)
    hi = directed.max(axis=1)
    n = int(directed.max()) + 1 if len(directed) else 1
    key = lo * n + hi
    order = np.argsort(key, kind="stable")
    _, start, count = np.unique(key[order], return_index=True, return_counts=True)
    open_edges = order[start[count == 1]]
    two = start[count == 2]
    pair_a, pair_b = order[two], order[two + 1]
    misoriented = int(np.count_nonzero(directed[pair_a, 0] == directed[pair_b, 0]))
    return _Edges(
        directed=directed,
        open_edges=open_edges,
        n_nonmanifold=int(np.count_nonzero(count > 2)),
        pair_a=pair_a,
        pair_b=pair_b,
        n_misoriented=misoriented,
    )


def _face_graph(nf: int, e: _Edges):
    fa, fb = e.pair_a // 3, e.pair_b // 3
    data = np.ones(2 * len(fa))
    return coo_matrix((data, (np.r_[fa, fb], np.r_[fb, fa])), shape=(nf, nf)).tocsr()


def _body_count(faces: np.ndarray, e: _Edges) -> int:
    """Number of edge-connected groups of faces (bodies touching at a vertex count apart)."""
    if len(faces) == 0:
        return 0
    n, _ = connected_components(_face_graph(len(faces), e), directed=False)
    return int(n)


def _hole_count(e: _Edges) -> int:
    """Number of separate boundary curves formed by the open edges."""
    if len(e.open_edges) == 0:
        return 0
    ed = e.directed[e.open_edges]
    verts, local = np.unique(ed, return_inverse=True)
    local = local.reshape(-1, 2)
    g = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(len(verts),) * 2)
    n, _ = connected_components(g, directed=False)
    return int(n)


def _orient_consistently(faces: np.ndarray) -> np.ndarray:
    """Flip faces so that every shared edge is traversed in opposite directions by its two faces.

    Breadth-first traversal of the face-adjacency graph (one tree per body): a face keeps or flips
    its orientation relative to the face it was reached from. Only the winding is made consistent;
    whether the result points out is decided afterwards from the sign of the volume.
    """
    nf = len(faces)
    e = _edges(faces)
    fa, fb = e.pair_a // 3, e.pair_b // 3
    same = e.directed[e.pair_a, 0] == e.directed[e.pair_b, 0]
    relation = {}
    for a, b, s in zip(fa.tolist(), fb.tolist(), same.tolist()):
        relation[(a, b)] = s
        relation[(b, a)] = s
    graph = _face_graph(nf, e)
    flip = np.zeros(nf, dtype=bool)
    seen = np.zeros(nf, dtype=bool)
    for root in range(nf):
        if seen[root]:
            continue
        order, pred = breadth_first_order(graph, root, directed=False, return_predecessors=True)
        seen[order] = True
        for f in order[1:].tolist():
            p = int(pred[f])
            flip[f] = flip[p] ^ relation[(p, f)]
    out = faces.copy()
    out[flip] = out[flip][:, ::-1]
    return out


def _fill_small_holes(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Close holes bounded by 3 or 4 edges (a missing triangle or quad); leave larger ones open.

    This is the class of holes ``trimesh.repair.fill_holes`` closes without fans (its
    ``use_fan=False`` path triangulates only triangles and quads); it is done here because the
    trimesh routine needs networkx. The faces must already be consistently wound: a boundary
    loop then runs along its faces' edge directions, and the patch is the loop reversed.
    """
    e = _edges(faces)
    if len(e.open_edges) == 0:
        return faces, 0
    ed = e.directed[e.open_edges]
    nxt: dict[int, int] = {}
    for u, v in ed.tolist():
        if u in nxt:  # a vertex where two holes touch: the boundary is not a simple curve
            return faces, 0
        nxt[u] = v
    diag = _diagonal(vertices)
    new_faces = []
    visited: set[int] = set()
    for start in list(nxt):
        if start in visited:
            continue
        loop = [start]
        visited.add(start)
        u = nxt[start]
        while u != start and u in nxt and u not in visited and len(loop) <= 4:
            loop.append(u)
            visited.add(u)
            u = nxt[u]
        if u != start or len(loop) not in (3, 4):
            continue
        rev = loop[::-1]
        if len(rev) == 3:
            patch = [rev]
        else:  # split the quad along its shorter diagonal
            p = vertices[rev]
            if np.linalg.norm(p[0] - p[2]) <= np.linalg.norm(p[1] - p[3]):
                patch = [[rev[0], rev[1], rev[2]], [rev[0], rev[2], rev[3]]]
            else:
                patch = [[rev[1], rev[2], rev[3]], [rev[1], rev[3], rev[0]]]
        patch = np.asarray(patch, dtype=np.int64)
        if np.any(_zero_area_mask(vertices, patch, diag)):
            continue  # a flat (collinear) boundary: filling would add a zero-area face
        new_faces.append(patch)
    if not new_faces:
        return faces, 0
    return np.vstack([faces, *new_faces]), len(new_faces)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = vertices[faces] - vertices.mean(axis=0)
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _solid_problem(vertices: np.ndarray, faces: np.ndarray, name: str) -> str | None:
    """The first reason why (vertices, faces) is not a closed oriented single solid, or None."""
    if len(faces) == 0:
        return f"{name} has no triangles"
    if not np.all(np.isfinite(vertices)):
        return f"{name} has non-finite vertex coordinates (NaN or inf)"
    e = _edges(faces)
    if e.n_nonmanifold:
        return (
            f"{name} is not a manifold surface: {e.n_nonmanifold} edges are shared by more than "
            "two faces; cannot use it as a solid"
        )
    if len(e.open_edges):
        return (
            f"{name} is not closed: {len(e.open_edges)} open edges (boundary of "
            f"{_hole_count(e)} hole(s)); cannot use it as a solid"
        )
    if e.n_misoriented:
        return (
            f"{name} is not consistently oriented: {e.n_misoriented} edges have both faces wound "
            "the same way"
        )
    bodies = _body_count(faces, e)
    if bodies > 1:
        return f"{name} has {bodies} disconnected bodies; a particle shape must be one solid"
    vol = _signed_volume(vertices, faces)
    if abs(vol) <= _VOLUME_REL * _diagonal(vertices) ** 3:
        return f"{name} encloses no volume (V = {vol:.3g}); it is flat or degenerate"
    if vol < 0:
        return f"{name} is inside out: its faces point inwards (V = {vol:.3g} < 0)"
    return None


def _require_solid(mesh: trimesh.Trimesh, what: str) -> None:
    """Raise ShapeError unless ``mesh`` is a closed, outward-oriented, single-body solid."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise ShapeError(f"{what} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) and np.all(np.isfinite(vertices)):
        vertices, faces, _ = _merge_vertices(vertices, faces)
    problem = _solid_problem(vertices, faces, what)
    if problem:
        raise ShapeError(problem)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def load_mesh(path: str | os.PathLike, *, repair: bool = True) -> trimesh.Trimesh:
    """Read a particle shape from an STL, OBJ or PLY file as a closed, outward-oriented solid.

    The file's coordinates are kept (no centring, no scaling; see
    :func:`scale_to_equivalent_diameter`). Checks, in order: the file exists and is a readable
    mesh with triangles and finite coordinates; no edge is shared by more than two faces; the
    surface is closed (no open edges); the winding is consistent; it is one body; it encloses a
    positive volume.

    Repairs (all with ``repair=True``; the list of what was done, one line each, is stored in
    ``mesh.metadata["repairs"]``, empty for a mesh that needed none, so that callers can tell
    the user what was changed: ``meltcast clump`` and ``meltcast pack`` print it):

    - degenerate faces (a repeated vertex, or zero area) and duplicate faces (same three vertices,
      either orientation) are removed; vertices no face uses are dropped;
    - inconsistent winding is made consistent (faces flipped by breadth-first traversal of the
      face adjacency), and an inside-out mesh (negative volume) is inverted;
    - holes bounded by three or four edges (a single missing triangle or quad: the holes
      ``trimesh.repair.fill_holes`` closes without fans) are filled. Larger holes are **not**
      filled: no patch can be guessed safely, so they are an error.

    Coincident vertices are always welded (to 1e-9 of the bounding-box diagonal), even with
    ``repair=False``: STL stores every triangle with its own copies of its corners, so the
    connectivity cannot be read without it. That is reading, not repairing: the count goes to
    ``mesh.metadata["welded_vertices"]``, not to the repairs.

    Not repaired (always an error): unreadable files, non-finite coordinates, non-manifold edges,
    holes larger than a quad, several disconnected bodies, zero enclosed volume. Self-intersections
    are not detected.

    Parameters
    ----------
    path : str or os.PathLike
        Mesh file; the suffix (``.stl``, ``.obj``, ``.ply``, any case) selects the reader.
    repair : bool, optional
        If False, only weld vertices and validate: any problem above that a repair would fix is
        reported as an error instead.

    Returns
    -------
    trimesh.Trimesh
        The solid, in the file's coordinates and unit.

    Raises
    ------
    ShapeError
        The file is missing, empty, not a mesh, of an unsupported type, or not a usable solid
        (see above); the one-line message says which and what is wrong.
    """
    name = f"mesh {str(path)!r}"
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ShapeError(
            f"{name}: unsupported file type {p.suffix or '(none)'!r}; use one of "
            f"{', '.join(MESH_SUFFIXES)}"
        )
    if not p.is_file():
        raise ShapeError(f"{name} does not exist or is not a file")
    if p.stat().st_size == 0:
        raise ShapeError(f"{name} is an empty file")
    try:
        loaded = trimesh.load(str(p), file_type=suffix[1:], force="mesh", process=False)
    except Exception as exc:  # readers raise anything on garbage input (ValueError, KeyError, ...)
        if isinstance(exc, ImportError):
            # trimesh reaches for an optional text-encoding detector when the bytes are neither
            # a valid binary file nor UTF-8 text: for our purpose that simply means garbage
            why = "neither valid binary data nor readable text"
        else:
            why = f"{type(exc).__name__}: {_one_line(exc)[:200]}"
        raise ShapeError(f"{name} is not a readable {suffix[1:].upper()} mesh ({why})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise ShapeError(f"{name} does not contain a triangle mesh (got {type(loaded).__name__})")
    try:
        vertices = np.asarray(loaded.vertices, dtype=float).reshape(-1, 3)
        faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} has malformed vertex or face arrays ({_one_line(exc)})") from None
    if len(faces) == 0:
        raise ShapeError(f"{name} contains no triangles (not a mesh, or an empty one)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ShapeError(f"{name} has faces that refer to vertices it does not have")
    if not np.all(np.isfinite(vertices)):
        raise ShapeError(f"{name} has non-finite vertex coordinates (NaN or inf)")

    repairs: list[str] = []
    vertices, faces, n_merged = _merge_vertices(vertices, faces)

    degenerate = _degenerate_mask(vertices, faces)
    if degenerate.any():
        if not repair:
            raise ShapeError(
                f"{name} has {int(degenerate.sum())} degenerate (zero-area) faces; load it with "
                "repair=True to remove them"
            )
        faces = faces[~degenerate]
        repairs.append(f"removed {int(degenerate.sum())} degenerate faces")
    if len(faces):
        duplicate = _duplicate_mask(faces)
        if duplicate.any():
            if not repair:
                raise ShapeError(
                    f"{name} has {int(duplicate.sum())} duplicate faces; load it with "
                    "repair=True to remove them"
                )
            faces = faces[~duplicate]
            repairs.append(f"removed {int(duplicate.sum())} duplicate faces")
    if len(faces) == 0:
        raise ShapeError(f"{name} has only degenerate faces; it is not a solid")
    vertices, faces = _drop_unreferenced(vertices, faces)

    if repair:
        e = _edges(faces)
        if e.n_nonmanifold == 0 and e.n_misoriented:
            faces = _orient_consistently(faces)
            repairs.append(f"made the winding consistent ({e.n_misoriented} edges were not)")
        if e.n_nonmanifold == 0 and len(e.open_edges):
            faces, n_filled = _fill_small_holes(vertices, faces)
            if n_filled:
                repairs.append(f"filled {n_filled} small hole(s)")
        e = _edges(faces)
        if e.n_nonmanifold == 0 and e.n_misoriented == 0 and len(e.open_edges) == 0:
            if _signed_volume(vertices, faces) < 0:
                faces = faces[:, ::-1].copy()
                repairs.append("inverted the faces (the mesh was inside out)")

    problem = _solid_problem(vertices, faces, name)
    if problem:
        if not repair and ("inside out" in problem or "consistently oriented" in problem):
            problem += "; load it with repair=True to fix the orientation"
        raise ShapeError(problem)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.metadata["source"] = str(path)
    mesh.metadata["repairs"] = repairs
    mesh.metadata["welded_vertices"] = int(n_merged)
    return mesh


# --------------------------------------------------------------------------------------------
# Size and mass properties
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MassProperties:
    """Mass properties of a solid mesh (the polyhedron itself, exact up to round-off).

    All arrays are read-only. Lengths are in the mesh's unit ``L``; ``density`` is mass per
    ``L^3`` (default 1, so that ``mass == volume`` and the tensors are per unit density).

    Attributes
    ----------
    volume : float
        Enclosed volume, ``L^3`` (> 0).
    density : float
        Density the mass and inertia were computed with.
    mass : float
        ``density * volume``.
    centre_of_mass : (3,) ndarray
        Centre of mass (= centroid of the solid), ``L``.
    inertia : (3, 3) ndarray
        Inertia tensor about the centre of mass, in the mesh's axes:
        ``I = density * int (|r|^2 Id - r r^T) dV`` with ``r`` measured from the centre of mass;
        units ``density * L^5``. Symmetric positive definite.
    principal_moments : (3,) ndarray
        Eigenvalues of ``inertia``, ascending.
    principal_axes : (3, 3) ndarray
        Orthonormal eigenvectors as **columns**, in the order of ``principal_moments``; the
        frame is right-handed (determinant +1) and each of the first two columns has its
        largest-magnitude component positive. ``inertia = R diag(moments) R^T`` with ``R`` this
        matrix.
    """

    volume: float
    density: float
    mass: float
    centre_of_mass: np.ndarray
    inertia: np.ndarray
    principal_moments: np.ndarray
    principal_axes: np.ndarray


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _raw_mass_properties(vertices: np.ndarray, faces: np.ndarray):
    """Volume, centre of mass and the second-moment matrix about it (density 1)."""
    ref = vertices.mean(axis=0)  # work near the body to limit cancellation
    tri = vertices[faces] - ref  # (nf, 3, 3): corners of tetrahedra with apex at ``ref``
    det = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))  # 6 x signed volume
    volume = det.sum() / 6.0
    s = tri.sum(axis=1)  # (nf, 3); the apex is the origin and adds nothing
    first = (det[:, None] * s).sum(axis=0) / 24.0  # int r dV = sum V_t (p1+p2+p3)/4
    outer = np.einsum("fki,fkj->fij", tri, tri) + np.einsum("fi,fj->fij", s, s)
    second = np.einsum("f,fij->ij", det, outer) / 120.0  # sum V_t/20 (sum p p^T + s s^T)
    d = first / volume
    second_cm = second - volume * np.outer(d, d)
    return volume, ref + d, second_cm


def mass_properties(mesh: trimesh.Trimesh, density: float = 1.0) -> MassProperties:
    """Volume, centre of mass and inertia tensor of a closed mesh, from the mesh itself.

    Signed tetrahedra from a reference point to every face are summed (divergence theorem; Blow &
    Binstock 2004), which is exact for the polyhedron, whatever sphere clump later stands for it.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed, outward-oriented solid (as returned by :func:`load_mesh` or the library).
    density : float, optional
        Mass per unit volume (finite, > 0); 1 gives the properties per unit density.

    Returns
    -------
    MassProperties

    Raises
    ------
    ShapeError
        The mesh is not a closed, consistently oriented single solid of positive volume, or the
        density is not a finite positive number.
    """
    density = _positive(density, "density")
    _require_solid(mesh, "mesh")
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    volume, com, second = _raw_mass_properties(vertices, faces)
    inertia = density * (np.trace(second) * np.eye(3) - second)
    inertia = 0.5 * (inertia + inertia.T)
    moments, axes = np.linalg.eigh(inertia)
    for k in range(3):  # deterministic signs: largest component of each axis positive ...
        if axes[np.argmax(np.abs(axes[:, k])), k] < 0:
            axes[:, k] = -axes[:, k]
    if np.linalg.det(axes) < 0:  # ... then right-handed by fixing the third
        axes[:, 2] = -axes[:, 2]
    return MassProperties(
        volume=float(volume),
        density=float(density),
        mass=float(density * volume),
        centre_of_mass=_readonly(com),
        inertia=_readonly(inertia),
        principal_moments=_readonly(moments),
        principal_axes=_readonly(axes),
    )


def equivalent_diameter(mesh: trimesh.Trimesh) -> float:
    """Diameter of the sphere of the same volume, ``d_eq = (6 V / pi)^(1/3)``, in the mesh unit.

    Raises
    ------
    ShapeError
        The mesh is not a closed single solid of positive volume.
    """
    _require_solid(mesh, "mesh")
    v = _signed_volume(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces))
    return (6.0 * v / math.pi) ** (1.0 / 3.0)


def scale_to_equivalent_diameter(mesh: trimesh.Trimesh, d_eq: float) -> trimesh.Trimesh:
    """A copy of ``mesh`` scaled to volume-equivalent diameter ``d_eq``, centre of mass at 0.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed, outward-oriented solid; it is not modified.
    d_eq : float
        Target volume-equivalent sphere diameter (any unit; finite, > 0). The result's volume is
        ``pi d_eq^3 / 6``.

    Returns
    -------
    trimesh.Trimesh
        Uniformly scaled, translated copy; orientation unchanged.

    Raises
    ------
    ShapeError
        ``d_eq`` is not a finite positive number, or the mesh is not a closed solid.
    """
    d_eq = _positive(d_eq, "d_eq")
    _require_solid(mesh, "mesh")
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    volume, com, _ = _raw_mass_properties(vertices, faces)
    factor = float(d_eq) / (6.0 * volume / math.pi) ** (1.0 / 3.0)
    out = trimesh.Trimesh(vertices=(vertices - com) * factor, faces=faces.copy(), process=False)
    out.metadata.update(getattr(mesh, "metadata", {}) or {})
    return out


# --------------------------------------------------------------------------------------------
# Shape library
# --------------------------------------------------------------------------------------------


def _positive(value: float, what: str) -> float:
    if not (isinstance(value, (int, float, np.floating, np.integer))
            and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise ShapeError(f"{what} = {value!r} must be a finite number > 0")
    return float(value)


def _subdivisions(value: int) -> int:
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
            and 0 <= value <= 7):
        raise ShapeError(f"subdivisions = {value!r} must be an integer in 0..7")
    return int(value)


def _finish(vertices: np.ndarray, faces: np.ndarray, d_eq: float | None, kind: str):
    """Build the library mesh, check it is a solid, and scale/centre it (unless d_eq is None)."""
    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, dtype=float),
                           faces=np.asarray(faces, dtype=np.int64), process=False)
    _require_solid(mesh, f"{kind} mesh")
    if d_eq is not None:
        mesh = scale_to_equivalent_diameter(mesh, d_eq)
    mesh.metadata["shape"] = kind
    return mesh


def sphere_mesh(d: float = 1.0, subdivisions: int = 3) -> trimesh.Trimesh:
    """Triangulated sphere (icosphere) of volume-equivalent diameter ``d``, centred at 0.

    Parameters
    ----------
    d : float, optional
        Volume-equivalent diameter (any unit; > 0). The mesh's volume is exactly ``pi d^3 / 6``;
        its vertices therefore sit slightly outside radius ``d/2`` (0.3 % at 3 subdivisions).
    subdivisions : int, optional
        Icosahedron subdivision level, 0..7: ``20 * 4^n`` faces (1280 at the default 3).

    Returns
    -------
    trimesh.Trimesh
    """
    d = _positive(d, "d")
    n = _subdivisions(subdivisions)
    ico = trimesh.creation.icosphere(subdivisions=n, radius=1.0)
    return _finish(ico.vertices, ico.faces, d, "sphere")


def ellipsoid_mesh(
    a: float, b: float, c: float, *, subdivisions: int = 4, d_eq: float | None = 1.0
) -> trimesh.Trimesh:
    """Triangulated ellipsoid with semi-axes proportional to ``a, b, c`` along ``x, y, z``.

    An icosphere whose vertices are stretched onto the ellipsoid, then (by default) scaled to
    volume-equivalent diameter ``d_eq`` and centred at 0.

    Parameters
    ----------
    a, b, c : float
        Semi-axes along x, y and z (> 0): only their ratios matter unless ``d_eq`` is None.
    subdivisions : int, optional
        Icosphere subdivision level, 0..7 (default 4: 5120 faces). The mesh is an affine image
        of an icosphere, whose second moments are isotropic, so at fixed volume its principal
        moments match the smooth ellipsoid's to 2e-7 relative (3e-6 at 3 subdivisions), at any
        aspect ratio.
    d_eq : float or None, optional
        Volume-equivalent diameter of the result (default 1). None keeps ``a, b, c`` as the
        semi-axis lengths (vertices on that ellipsoid).

    Returns
    -------
    trimesh.Trimesh
    """
    axes = np.array([_positive(a, "a"), _positive(b, "b"), _positive(c, "c")])
    n = _subdivisions(subdivisions)
    if d_eq is not None:
        d_eq = _positive(d_eq, "d_eq")
    ico = trimesh.creation.icosphere(subdivisions=n, radius=1.0)
    return _finish(np.asarray(ico.vertices) * axes, ico.faces, d_eq, "ellipsoid")


def cube_mesh(d_eq: float = 1.0) -> trimesh.Trimesh:
    """Axis-aligned cube (12 triangles) of volume-equivalent diameter ``d_eq``, centred at 0.

    The edge is ``(pi/6)^(1/3) d_eq`` (0.806 at ``d_eq = 1``). For validating cube-like clumps:
    its inertia is known in closed form, ``I = m s^2 / 6`` about every axis through the centre.

    Parameters
    ----------
    d_eq : float, optional
        Volume-equivalent diameter (> 0).

    Returns
    -------
    trimesh.Trimesh
    """
    d_eq = _positive(d_eq, "d_eq")
    corners = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=float
    )  # index = 4 ix + 2 iy + iz
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # x = -1/2
            [4, 6, 7], [4, 7, 5],  # x = +1/2
            [0, 4, 5], [0, 5, 1],  # y = -1/2
            [2, 3, 7], [2, 7, 6],  # y = +1/2
            [0, 2, 6], [0, 6, 4],  # z = -1/2
            [1, 5, 7], [1, 7, 3],  # z = +1/2
        ]
    )
    return _finish(corners, faces, d_eq, "cube")


def _monoclinic_reciprocal(a: float, b: float, c: float, beta_deg: float) -> np.ndarray:
    """Rows: reciprocal vectors a*, b*, c* in the frame x || a, y || b, z in the a-c plane."""
    beta = math.radians(beta_deg)
    direct = np.array([[a, 0.0, 0.0], [0.0, b, 0.0], [c * math.cos(beta), 0.0, c * math.sin(beta)]])
    return np.linalg.inv(direct).T


def _form_2m(hkl: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """Faces of the form {hkl} in point group 2/m (2-fold axis along b)."""
    h, k, l = hkl
    return sorted({(h, k, l), (-h, -k, -l), (-h, k, -l), (h, -k, l)})


def _polyhedron_from_planes(normals: np.ndarray, distances: np.ndarray):
    """Vertices and triangles of the convex polyhedron ``{x : n_i . x <= d_i}`` (0 inside)."""
    hs = HalfspaceIntersection(np.hstack([normals, -distances[:, None]]), np.zeros(3))
    pts = hs.intersections
    scale = float(np.abs(pts).max())
    # several planes through one corner give the same corner several times: keep one
    keys = np.round(pts / (scale * 1e-9)).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    verts = pts[np.sort(first)]
    faces = []
    for n, d in zip(normals, distances):
        on = np.nonzero(np.abs(verts @ n - d) <= 1e-9 * scale)[0]
        if len(on) < 3:
            continue  # this plane does not touch the polyhedron in a face
        centre = verts[on].mean(axis=0)
        u = verts[on[0]] - centre
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        ang = np.arctan2((verts[on] - centre) @ w, (verts[on] - centre) @ u)
        ring = on[np.argsort(ang)]  # counter-clockwise seen from outside (n points out)
        faces.extend([ring[0], ring[i], ring[i + 1]] for i in range(1, len(ring) - 1))
    return verts, np.asarray(faces, dtype=np.int64)


def hmx_polyhedron_mesh(d_eq: float = 1.0) -> trimesh.Trimesh:
    """Convex polyhedron approximating the beta-HMX crystal habit, at volume-equivalent ``d_eq``.

    **This is an approximation of a typical solution-grown habit, not a measured crystal.** Real
    HMX grades differ (the medium grade of the study is described as polyhedra with surface
    dendrites), and the habit depends on solvent and supersaturation.

    Crystallography. beta-HMX is monoclinic, space group P2_1/c; the faces below are indexed in
    the P2_1/n setting, with cell ``a = 6.54, b = 11.05, c = 7.37`` angstrom,
    ``beta = 102.7`` deg (:data:`HMX_CELL`; the same lattice as the P2_1/c cell ``a = 6.54,
    b = 11.05, c = 8.70`` A, ``beta = 124.3`` deg of Choi & Boutin, Acta Cryst. B26 (1970) 1235).
    The lattice repeats this cell gives along [100], [001], [101], [10-1] and [010] (0.654,
    0.737, 0.871, 1.088 and 1.105 nm) agree within 0.4 % with the Burgers-vector lengths listed
    by Gallagher et al. (below).

    Habit approximated as the four forms reported on beta-HMX grown from acetone by
    H. G. Gallagher, J. N. Sherwood and R. M. Vrcelj, "Growth and dislocation studies of beta-HMX",
    Chem. Cent. J. 8 (2014) 75 (prismatic, tabular and columnar habits, all bounded by {011},
    {110}, (010) and (101)). The {010} form is the (020) face of attachment-energy
    morphologies. A habit quoted elsewhere as {011}, {110}, {020}, {10-1} (attributed to the
    solvent-morphology work of ter Horst et al.) could not be checked against its source here, so
    its {10-1} form is not used. Each form {hkl} gives the faces related by
    point group 2/m (4 faces for {011} and {110}, 2 for {010} and {101}: 12 faces in all); face
    normals are the reciprocal-lattice directions ``h a* + k b* + l c*`` in the crystal frame
    ``x || a``, ``y || b``, ``z || c*``, and every face of a form lies at the same central distance
    (:data:`HMX_HABIT`, relative to {011}):

    ============  ====================================  ==========  ==================
    form          unit normals (one of each +/- pair)   distance    share of surface
    ============  ====================================  ==========  ==================
    {011}         (0, +-0.545, 0.838)                   1.00        51 %
    {110}         (0.845, +-0.500, 0.190)               1.31        28 %
    {010}         (0, 1, 0)                             1.43        6 %
    {101}         (0.661, 0, 0.750)                     0.97        15 %
    ============  ====================================  ==========  ==================

    The distances were not taken from a paper: they were chosen (least squares) so that the
    extents along the principal axes of inertia are 1.50 : 1 : 0.80 (a thick prismatic habit; the
    ratio is the project's design target, not a measurement), with {011} the largest form and
    every form present.
    The resulting polyhedron has 18 vertices, 12 faces (32 triangles), extents 1.495 : 1 : 0.801
    and sphericity 0.853. It is centrosymmetric, so its centre of mass is the origin of the
    planes; it is returned in the crystal frame (not rotated to its principal axes).

    Parameters
    ----------
    d_eq : float, optional
        Volume-equivalent diameter (> 0).

    Returns
    -------
    trimesh.Trimesh
    """
    d_eq = _positive(d_eq, "d_eq")
    recip = _monoclinic_reciprocal(*HMX_CELL)
    normals, distances = [], []
    for hkl, dist in HMX_HABIT.items():
        for face in _form_2m(hkl):
            g = np.asarray(face, dtype=float) @ recip
            normals.append(g / np.linalg.norm(g))
            distances.append(dist)
    verts, faces = _polyhedron_from_planes(np.array(normals), np.array(distances))
    return _finish(verts, faces, d_eq, "polyhedron")


# --------------------------------------------------------------------------------------------
# Specs
# --------------------------------------------------------------------------------------------


def _bad_spec(spec: object, why: str) -> ShapeError:
    return ShapeError(f"shape spec {spec!r} {why}; valid forms: {_VALID_SPECS}")


def _parse_ratios(spec: str, parts: Iterable[str]) -> tuple[float, float, float]:
    parts = list(parts)
    if len(parts) != 3:
        raise _bad_spec(spec, f"needs three axis ratios after 'ellipsoid:', got {len(parts)}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise _bad_spec(spec, "has an axis ratio that is not a number") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise _bad_spec(spec, "has an axis ratio that is not a finite number > 0")
    return values  # type: ignore[return-value]


def shape_from_spec(spec: str) -> trimesh.Trimesh:
    """The mesh of a :attr:`meltcast.materials.ParticleClass.shape` spec string.

    Every result has volume-equivalent diameter 1 and its centre of mass at the origin (the
    particle size comes from the size distribution, so a file's own scale is discarded).

    Parameters
    ----------
    spec : str
        One of (keywords case-insensitive, surrounding blanks ignored):

        - ``"sphere"`` -- :func:`sphere_mesh` (3 subdivisions);
        - ``"cube"`` -- :func:`cube_mesh`;
        - ``"polyhedron"`` -- :func:`hmx_polyhedron_mesh`, the beta-HMX habit;
        - ``"ellipsoid:a:b:c"`` -- :func:`ellipsoid_mesh` with semi-axis ratios a, b, c along
          x, y, z, e.g. ``"ellipsoid:1.25:1:1"``;
        - a path ending in ``.stl``, ``.obj`` or ``.ply`` -- :func:`load_mesh` (with repairs).

    Returns
    -------
    trimesh.Trimesh

    Raises
    ------
    ShapeError
        The spec is not a string or not one of the forms above (the message lists them), the
        ellipsoid ratios are not positive numbers, or the file cannot be used (see
        :func:`load_mesh`).
    """
    if not isinstance(spec, (str, os.PathLike)):
        raise _bad_spec(spec, f"is of type {type(spec).__name__}, not a string")
    text = os.fspath(spec).strip()
    key = text.lower()
    if key == "sphere":
        return sphere_mesh(1.0)
    if key == "cube":
        return cube_mesh(1.0)
    if key == "polyhedron":
        return hmx_polyhedron_mesh(1.0)
    if key.startswith("ellipsoid:"):
        a, b, c = _parse_ratios(text, text.split(":")[1:])
        return ellipsoid_mesh(a, b, c, d_eq=1.0)
    if Path(text).suffix.lower() in MESH_SUFFIXES:
        return scale_to_equivalent_diameter(load_mesh(text), 1.0)
    if key == "ellipsoid":
        raise _bad_spec(spec, "needs its axis ratios, e.g. 'ellipsoid:1.25:1:1'")
    raise _bad_spec(spec, "is not a known shape or mesh file")
