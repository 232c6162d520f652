"""Packing runs: scenes, the pour / tap / compress protocols, and the measured packing fraction.

:func:`pack` is the public entry point (also behind ``meltcast pack``). It draws particles from
a monodisperse size or a blend of particle classes, inserts them as a random loose assembly,
runs a protocol, and measures the packing fraction exactly (solid volume of spheres cut by the
measurement region's planes and cylinders, :mod:`meltcast.dem.measure`).

Settings
--------
A run is described by three small frozen settings objects, each checked once when it is made:
:class:`SceneSettings` (what is packed and where: particles, sizes, shape, container),
:class:`ContactSettings` (the contact material) and :class:`RunSettings` (protocol, time step,
limits, seed, threads, core margin). :func:`run_pack` takes them; :func:`pack` builds them from
keywords (each keyword is a field of one of them) for callers that prefer keywords. A run goes
through five steps: draw sizes (:func:`draw_sizes`), build bodies (:func:`build_bodies`),
insert them (:func:`insert_scene`), simulate (:func:`simulate`) and measure.

Protocols
---------
``pour``
    Settle under gravity until the kinetic energy is below ``ke_ratio * sum(m g d)`` (and at
    least ``t_min`` has passed), as in the peer scripts.
``tap``
    Pour, then tap: each tap shakes every wall vertically for one cycle of ``A sin(2 pi f t)``
    (peak acceleration ``tap_intensity`` g) and lets the bed come back to rest; taps stop when
    phi_core changed by less than ``tap_tol`` over ``tap_window`` taps, or at ``max_taps``. This
    is the measured tapped density's protocol in miniature.
``compress``
    No gravity, fully periodic cube, particles grown from a loose gas (radii scaled every step)
    with viscous damping; growth halves whenever the mean overlap passes ``jam_overlap`` and the
    run ends when the packing holds that overlap at rest (jammed). The cheapest route to an
    intrinsic Phi_m: no walls, no free surface.

Measurement
-----------
``phi_core``: solid fraction in a core region ``core_margin`` largest diameters away from floor,
walls and free surface (whole periodic cross-section; or the cylinder/box shrunk by the margin).
``phi_bulk``: all solid volume over the container volume up to the free surface, as a container
measurement sees it. The free surface ``z_surf`` is the mean over lateral cells (2 d_max wide)
of the highest sphere top. In a fully periodic cube both equal the total solid fraction. A bed
with no core region (thinner than twice the margin) has ``phi_core`` NaN and says so in
:attr:`PackResult.warnings` (JSON: ``phi_core`` null beside a ``warnings`` list).

Threads
-------
A run uses one Numba thread unless ``threads`` asks for more, and gives the caller's thread
count back afterwards: on a machine whose cores are busy, OpenMP threads that wait by spinning
make a small run a hundred times slower, and results are identical for any thread count.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meltcast import progress
from meltcast import validation as V
from meltcast._version import code_version
from meltcast.errors import MeltcastError
from meltcast.materials import HMX_CLASSES, Blend
from meltcast.paths import writable_file
from meltcast.dem.engine import G_EARTH, Container, Material, Simulation, UnstableSimulationError
from meltcast.dem.measure import PackingMeasurement, measure_packing

__all__ = ["pack", "run_pack", "PackResult", "SceneSettings", "ContactSettings", "RunSettings",
           "PROTOCOLS", "CONTAINERS", "check_save_path", "clump_template", "measure_packing"]

PROTOCOLS = V.PROTOCOLS
CONTAINERS = V.CONTAINERS
SAVE_FORMATS = (".npz", ".vtk", ".xyz")

#: The scene-level measurement under its former name here (kept for callers and benchmarks).
measure = measure_packing

_POSITIVE = V.Interval(0, None, closed="neither")
_NON_NEGATIVE = V.Interval(0, None)
_OPTIONAL_POSITIVE = [None, _POSITIVE]


def check_save_path(path) -> Path:
    """The path as a Path if :meth:`PackResult.save` can write it; else a one-line error.

    Checked before any work: the suffix names a format, the folder exists and a file can be
    created there (a path such as ``/proc/nope/bed.vtk`` is refused here, not after the run).
    """
    p = Path(path)
    if p.suffix.lower() not in SAVE_FORMATS:
        raise MeltcastError(f"cannot save to {str(p)!r}: use a .npz, .vtk or .xyz file name")
    return writable_file(p, "particle file")


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------
def _check(constraints: dict, obj) -> None:
    V.check_params({k: getattr(obj, k) for k in constraints}, constraints)


def _check_size_mm(name: str, value, applies_to: tuple, container: str) -> None:
    if value is None:
        return
    if not (isinstance(value, (int, float, np.integer, np.floating)) and math.isfinite(value) and value > 0):
        raise MeltcastError(f"{name} {V.format_value(value)} mm must be > 0 "
                            "(leave it out for an automatic size)")
    if container not in applies_to:
        raise MeltcastError(f"{name} applies to a {' or '.join(applies_to)} container, not {container!r}")


@dataclass(frozen=True)
class ContactSettings:
    """The contact material of particles and walls (:class:`~meltcast.dem.engine.Material`).

    ``density`` None means HMX's (the first of :data:`meltcast.materials.HMX_CLASSES`);
    ``wall_friction`` None means ``friction``. Moduli in Pa, density in kg/m^3.
    """

    friction: float = 0.5
    restitution: float = 0.5
    rolling_friction: float = 0.0
    wall_friction: float | None = None
    youngs_modulus: float = 5e6
    poisson: float = 0.3
    density: float | None = None
    law: str = "hertz"

    def __post_init__(self):
        _check({"wall_friction": [None, _NON_NEGATIVE], "density": _OPTIONAL_POSITIVE,
                "law": V.Options(*V.CONTACT_LAWS)}, self)
        self.material()  # the Material checks the rest, once, here

    def material(self) -> Material:
        density = HMX_CLASSES[0].density if self.density is None else self.density
        return Material(density=density, youngs_modulus=self.youngs_modulus, poisson=self.poisson,
                        restitution=self.restitution, friction=self.friction,
                        rolling_friction=self.rolling_friction, wall_friction=self.wall_friction,
                        law=self.law)


@dataclass(frozen=True)
class SceneSettings:
    """What is packed, and where.

    Parameters
    ----------
    mono_mm : float, optional
        Monodisperse spheres of this diameter (mm); or ``blend`` (a :class:`Blend` or text such as
        ``"50:30:20"``, parsed here) to draw from the HMX classes' PSDs, truncated at ``span``
        sigma (and below ``d_min_um``), the truncation recorded in the result's settings.
        Exactly one of the two.
    n_particles : int
        At least 2.
    container : {"periodic", "box", "cylinder"}
        ``compress`` always uses a fully periodic cube.
    container_diameter_mm, lateral_mm : float, optional
        Cylinder diameter, or the lateral size of a periodic/box container, > 0 (default:
        automatic, the settled bed about 1.5 times as tall as wide, at least ``lateral_min_dmax``
        (8) largest diameters; fewer make a taller bed of the same particles).
    phi_init : float
        Solid fraction of the random loose insertion, in [0.01, 0.5].
    shape : str, optional
        Particle shape for every particle (``"ellipsoid:1.5:1:1"``, ``"polyhedron"``, ``"cube"``,
        a mesh file), or ``"classes"`` for each class's own shape; non-spheres become rigid
        clumps (:mod:`meltcast.geometry.clumps`, settings ``clump_rho``, ``clump_theta``,
        ``clump_max_spheres``), sized to each particle's volume-equivalent diameter. Packing
        fractions then count each clump's **sphere-union volume** (what the DEM packs: the true
        shape's volume times the template's volume ratio), placed for the cuts of the
        measurement region as a volume-equivalent sphere at its centre of mass (exact away from
        the region's boundaries, where ``phi_core`` lives); ``settings["phi_true_shape"]``
        records the same measurement with the true-shape volume.
    """

    mono_mm: float | None = None
    blend: Blend | str | None = None
    n_particles: int = 2000
    container: str = "periodic"
    container_diameter_mm: float | None = None
    lateral_mm: float | None = None
    lateral_min_dmax: float = 8.0
    phi_init: float = 0.25
    span: float = 2.5
    d_min_um: float | None = None
    shape: str | None = None
    clump_rho: float = 0.3
    clump_theta: float = 160.0
    clump_max_spheres: int | None = None

    def __post_init__(self):
        if (self.mono_mm is None) == (self.blend is None):
            raise MeltcastError("give exactly one of --mono D_MM or --blend S3:S2:S1")
        _check({"mono_mm": _OPTIONAL_POSITIVE, "n_particles": V.Interval(2, None, integer=True),
                "container": V.Options(*CONTAINERS), "lateral_min_dmax": _POSITIVE,
                "phi_init": V.Interval(0.01, 0.5), "span": _POSITIVE, "d_min_um": [None, _NON_NEGATIVE],
                "clump_max_spheres": [None, V.Interval(1, None, integer=True)]}, self)
        _check_size_mm("container_diameter_mm", self.container_diameter_mm, ("cylinder",), self.container)
        _check_size_mm("lateral_mm", self.lateral_mm, ("periodic", "box"), self.container)
        if isinstance(self.blend, str):
            object.__setattr__(self, "blend", Blend.parse(self.blend))
        object.__setattr__(self, "n_particles", int(self.n_particles))

    @property
    def clumps(self) -> bool:
        """Whether the particles are clumps (any shape but a sphere)."""
        return self.shape not in (None, "sphere")


@dataclass(frozen=True)
class RunSettings:
    """How the scene is run and measured.

    Parameters
    ----------
    protocol : {"pour", "tap", "compress"}
    seed : int
        Seeds the particle draw, the insertion and the orientations; the same seed gives the same
        result, whatever the thread count.
    threads : int, optional
        Numba threads for the run (default None: one; see the module docstring).
    dt_scale : float
        Multiplies the stable time step (0.2 Rayleigh times of the smallest sphere).
    max_steps, max_overlap : int, float
        Step budget, and the overlap guard (fraction of the smaller radius).
    ke_ratio, t_min, t_max : float
        Rest criterion of ``pour`` (kinetic over ``sum(m g d)``), its least and most time, s.
    tap_intensity, tap_frequency, tap_tol, tap_window, max_taps
        ``tap``: peak acceleration in g, frequency in Hz, the phi_core change that counts as
        settled over ``tap_window`` taps, and the most taps.
    jam_overlap : float
        ``compress``: the mean overlap per particle that counts as jammed.
    core_margin : float
        Band left out of the core region next to the floor, walls and free surface, in largest
        diameters.
    """

    protocol: str = "pour"
    seed: int = 0
    threads: int | None = None
    dt_scale: float = 1.0
    max_steps: int = 5_000_000
    max_overlap: float = 0.25
    ke_ratio: float = 1e-5
    t_min: float = 0.05
    t_max: float = 5.0
    tap_intensity: float = 2.0
    tap_frequency: float = 30.0
    tap_tol: float = 0.002
    tap_window: int = 3
    max_taps: int = 30
    jam_overlap: float = 1e-3
    core_margin: float = 3.0

    def __post_init__(self):
        import numba

        whole = V.Interval(1, None, integer=True)
        _check({"protocol": V.Options(*PROTOCOLS), "seed": V.Interval(0, None, integer=True),
                "threads": [None, V.Interval(1, numba.config.NUMBA_NUM_THREADS, integer=True)],
                "dt_scale": _POSITIVE, "max_steps": whole, "max_overlap": _POSITIVE,
                "ke_ratio": _POSITIVE, "t_min": _NON_NEGATIVE, "t_max": _POSITIVE,
                "tap_intensity": _POSITIVE, "tap_frequency": _POSITIVE, "tap_tol": _NON_NEGATIVE,
                "tap_window": whole, "max_taps": whole, "jam_overlap": _POSITIVE,
                "core_margin": _NON_NEGATIVE}, self)


_SETTINGS = (SceneSettings, ContactSettings, RunSettings)
_FIELD_OWNER = {f.name: cls for cls in _SETTINGS for f in dataclasses.fields(cls)}


def settings_from_keywords(scene: SceneSettings | None = None, contact: ContactSettings | None = None,
                           run: RunSettings | None = None, **kw) -> tuple[SceneSettings, ContactSettings, RunSettings]:
    """The three settings objects from keywords (each a field of one of them), on top of the
    given objects (or the defaults). An unknown keyword is a TypeError, as for any function."""
    unknown = sorted(set(kw) - set(_FIELD_OWNER))
    if unknown:
        raise TypeError(f"pack() got unexpected keyword argument(s) {', '.join(map(repr, unknown))}")
    out = []
    for cls, given in zip(_SETTINGS, (scene, contact, run)):
        own = {k: v for k, v in kw.items() if _FIELD_OWNER[k] is cls}
        if given is None:
            out.append(cls(**own))
        elif not isinstance(given, cls):
            raise TypeError(f"expected a {cls.__name__}, got {type(given).__name__}")
        else:
            out.append(dataclasses.replace(given, **own) if own else given)
    scene, contact, run = out
    if run.protocol == "compress" and scene.clumps:
        raise MeltcastError("the compress protocol packs spheres only; use pour or tap for clumps")
    return scene, contact, run


# --------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------
def _json_ready(obj):
    """NaN and infinities as None (JSON has no NaN), recursively."""
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return None
    return obj


@dataclass
class PackResult:
    """Outcome of one packing run (SI units; phi are solid volume fractions).

    ``phi_core`` is NaN only when the bed has no core region; ``warnings`` then says why (it
    also lists meshes repaired on load).
    """

    phi_core: float
    phi_bulk: float
    profile_z: np.ndarray
    profile_phi: np.ndarray
    n_particles: int
    n_steps: int
    dt: float
    wall_s: float
    psteps_per_s: float
    protocol: str
    seed: int
    settings: dict
    positions: np.ndarray = field(repr=False)
    radii: np.ndarray = field(repr=False)
    class_index: np.ndarray = field(repr=False)
    z_surf: float = float("nan")
    n_taps: int = 0
    history: list = field(default_factory=list, repr=False)
    version: str = ""
    warnings: list = field(default_factory=list)

    def to_dict(self, with_particles: bool = False) -> dict:
        """JSON-ready dict; values that are not finite (``phi_core`` without a core) are None."""
        d = {"phi_core": self.phi_core, "phi_bulk": self.phi_bulk, "n_particles": self.n_particles,
             "n_steps": self.n_steps, "dt": self.dt, "wall_s": self.wall_s,
             "psteps_per_s": self.psteps_per_s, "protocol": self.protocol, "seed": self.seed,
             "z_surf": self.z_surf, "n_taps": self.n_taps,
             "profile": {"z": self.profile_z.tolist(), "phi": self.profile_phi.tolist()},
             "history": self.history, "settings": self.settings, "version": self.version,
             "warnings": list(self.warnings)}
        if with_particles:
            d["positions"] = self.positions.tolist()
            d["radii"] = self.radii.tolist()
        return _json_ready(d)

    def save(self, path) -> Path:
        """Write particles to ``.npz`` (all data), ``.vtk`` (ParaView) or ``.xyz`` (OVITO)."""
        p = check_save_path(path)
        try:
            self._write(p)
        except OSError as exc:
            raise MeltcastError(f"cannot write {str(p)!r}: {exc.strerror or exc}") from None
        return p

    def _write(self, p: Path) -> None:
        ext = p.suffix.lower()
        if ext == ".npz":
            np.savez_compressed(p, positions=self.positions, radii=self.radii, class_index=self.class_index,
                                result=json.dumps(self.to_dict()))
        elif ext == ".vtk":
            n = self.radii.size
            with p.open("w") as fh:
                fh.write("# vtk DataFile Version 3.0\nmeltcast packing\nASCII\nDATASET POLYDATA\n")
                fh.write(f"POINTS {n} double\n")
                np.savetxt(fh, self.positions, fmt="%.9g")
                fh.write(f"VERTICES {n} {2 * n}\n")
                np.savetxt(fh, np.column_stack([np.ones(n, int), np.arange(n)]), fmt="%d")
                fh.write(f"POINT_DATA {n}\nSCALARS radius double 1\nLOOKUP_TABLE default\n")
                np.savetxt(fh, self.radii, fmt="%.9g")
                fh.write("SCALARS class int 1\nLOOKUP_TABLE default\n")
                np.savetxt(fh, self.class_index, fmt="%d")
        elif ext == ".xyz":
            n = self.radii.size
            with p.open("w") as fh:
                fh.write(f"{n}\nProperties=pos:R:3:radius:R:1:class:I:1 phi_core={self.phi_core:.6f}\n")
                np.savetxt(fh, np.column_stack([self.positions, self.radii, self.class_index]),
                           fmt=["%.9g", "%.9g", "%.9g", "%.9g", "%d"])


# --------------------------------------------------------------------------------------------
# Step 1: sizes
# --------------------------------------------------------------------------------------------
def draw_sizes(scene: SceneSettings, rng) -> tuple[np.ndarray, np.ndarray, dict]:
    """Diameters (m), class indices and the draw's record (``mono_mm``, or the blend, realised
    volume fractions, counts per class and truncation)."""
    from meltcast.dem.insert import sample_diameters

    n = scene.n_particles
    if scene.mono_mm is not None:
        d = np.full(n, scene.mono_mm * 1e-3)
        return d, np.zeros(n, np.int64), {"mono_mm": scene.mono_mm}
    blend = scene.blend
    draw = sample_diameters(blend.classes, blend.volume_fractions, n, rng, span=scene.span, d_min_um=scene.d_min_um)
    info = {"blend": blend.as_dict(), "volume_fractions_realised": list(map(float, draw.volume_fractions_realised)),
            "n_per_class": list(map(int, draw.n_per_class)), "truncation": draw.truncation}
    return np.asarray(draw.diameters, float), np.asarray(draw.class_index, np.int64), info


# --------------------------------------------------------------------------------------------
# Step 2: bodies
# --------------------------------------------------------------------------------------------
def clump_template(spec: str, *, rho: float = 0.3, theta: float = 160.0, max_spheres: int | None = None,
                   method: str = "medial"):
    """ClumpTemplate at unit equivalent diameter for a shape spec (cached per settings).

    Its ``metrics["repairs"]`` lists what was repaired when a mesh file was loaded (empty
    otherwise)."""
    V.check("clump method", method, V.Options(*V.CLUMP_METHODS))
    return _clump_template(spec, float(rho), float(theta), max_spheres, method)


@functools.lru_cache(maxsize=32)
def _clump_template(spec, rho, theta, max_spheres, method):
    from meltcast.geometry import clumps, shapes

    mesh = shapes.shape_from_spec(spec)
    if method == "medial":
        return clumps.medial_axis_clump(mesh, rho=rho, theta=theta, max_spheres=max_spheres)
    return clumps.greedy_inscribed_clump(mesh, n_spheres=max_spheres or 100, rho=rho)


def repair_warning(spec: str, repairs) -> str | None:
    """The one-line warning for a mesh repaired on load (None when nothing was repaired)."""
    if not repairs:
        return None
    return f"shape {spec!r}: the mesh was repaired on load ({'; '.join(repairs)}); check that it is the intended shape"


@dataclass(frozen=True)
class Bodies:
    """Step 2's output: what the DEM moves.

    ``shapes`` is None for plain spheres; ``d_insert`` the diameters insertion keeps apart
    (spheres, or clumps' bounding spheres); ``union_ratio`` each particle's sphere-union volume
    over its true volume (1 for spheres); ``info`` the clumps' record; ``warnings`` what the
    user should know (repaired meshes)."""

    shapes: list | None
    d_insert: np.ndarray
    union_ratio: np.ndarray | None
    info: dict
    warnings: tuple


def build_bodies(scene: SceneSettings, diam: np.ndarray, cls_idx: np.ndarray) -> Bodies:
    """Plain spheres, or one clump per particle scaled to its equivalent diameter."""
    if not scene.clumps:
        return Bodies(None, diam, None, {}, ())
    from meltcast.dem.engine import BodyShape

    classes = scene.blend.classes if scene.blend is not None else ()
    specs = [c.shape for c in classes] if scene.shape == "classes" else None
    shapes_out, clumps, union, warnings = [], {}, [], []
    for d, k in zip(diam, cls_idx):
        spec = specs[k] if specs is not None else scene.shape
        if spec in (None, "sphere"):
            shapes_out.append(BodyShape.sphere(0.5 * float(d)))
            union.append(1.0)
            continue
        t = clump_template(spec, rho=scene.clump_rho, theta=scene.clump_theta, max_spheres=scene.clump_max_spheres)
        if spec not in clumps:
            repairs = list(t.metrics.get("repairs", []))
            clumps[spec] = {"n_spheres": t.n_spheres, **{k2: t.metrics.get(k2) for k2 in
                            ("volume_ratio", "rms_deviation", "hausdorff")}}
            if repairs:
                clumps[spec]["repairs"] = repairs
                warnings.append(repair_warning(spec, repairs))
        sc = float(d) / t.d_eq
        shapes_out.append(BodyShape(t.centres * sc, t.radii * sc, t.volume * sc**3,
                                    tuple(np.asarray(t.inertia) * sc**5)))
        union.append(float(t.metrics.get("volume_ratio", 1.0)))
    d_ins = np.array([2.0 * b.bounding_radius for b in shapes_out])
    return Bodies(shapes_out, d_ins, np.array(union), {"clumps": clumps, "shape": scene.shape}, tuple(warnings))


# --------------------------------------------------------------------------------------------
# Step 3: container and insertion
# --------------------------------------------------------------------------------------------
def _auto_lateral(diam, kind, aspect=1.5, phi=0.62, min_dmax=8.0):
    """Lateral size (m) so that the settled bed is about ``aspect`` times as tall (at least
    ``min_dmax`` largest diameters)."""
    vol = float(np.sum(math.pi / 6 * diam**3))
    d_max = float(diam.max())
    if kind == "cylinder":
        # pi D^2/4 * aspect D * phi = vol
        D = (4 * vol / (math.pi * aspect * phi)) ** (1 / 3)
        return max(D, min_dmax * d_max)
    L = (vol / (phi * aspect)) ** (1 / 3)
    return max(round(L / d_max), min_dmax) * d_max


def scene_container(scene: SceneSettings, run: RunSettings, diam: np.ndarray, d_ins: np.ndarray) -> Container:
    """The container of the run: the periodic cube of ``compress`` at ``phi_init``, or the
    scene's periodic cell, box or cylinder (given or automatic size)."""
    if run.protocol == "compress":
        # a random loose gas at phi_init in the final cube; inflation brings it to jamming
        vol = float(np.sum(math.pi / 6 * diam**3))
        return Container("cube", ((vol / scene.phi_init) ** (1 / 3),))
    if scene.container == "cylinder":
        D = (scene.container_diameter_mm * 1e-3 if scene.container_diameter_mm is not None
             else _auto_lateral(d_ins, "cylinder", min_dmax=scene.lateral_min_dmax))
        if not D > 2 * d_ins.max():
            raise MeltcastError(f"cylinder diameter {D * 1e3:g} mm is not larger than two particle diameters")
        return Container("cylinder", (D,))
    L = (scene.lateral_mm * 1e-3 if scene.lateral_mm is not None
         else _auto_lateral(d_ins, scene.container, min_dmax=scene.lateral_min_dmax))
    return Container(scene.container, (L, L))


def insert_scene(scene: SceneSettings, cont: Container, d_ins: np.ndarray, rng) -> np.ndarray:
    """Random loose positions of the bodies in the container (random sequential addition)."""
    from meltcast.dem.insert import insert_random

    if cont.kind == "cube":
        L = cont.size[0]
        pos, _ = insert_random(d_ins, cont, rng, height=max(L, 2.0 * float(d_ins.max())))
        return pos
    # cloud height for phi_init, but at least two largest diameters (few particles in a wide
    # container would otherwise give a cloud thinner than one particle)
    vol = float(np.sum(math.pi / 6 * d_ins**3))
    height = max(vol / (cont.cross_section * scene.phi_init), 2.0 * float(d_ins.max()))
    pos, _ = insert_random(d_ins, cont, rng, height=height)
    return pos


def _random_quaternions(n, rng):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def build_simulation(bodies: Bodies, pos, radii, contact: ContactSettings, run: RunSettings,
                     cont: Container, rng) -> Simulation:
    """The engine's state at rest (clumps at random orientations drawn from ``rng``)."""
    gravity = 0.0 if cont.kind == "cube" else G_EARTH
    mat = contact.material()
    if bodies.shapes is None:
        return Simulation.from_spheres(pos, radii, mat, cont, dt_scale=run.dt_scale, gravity=gravity,
                                       max_overlap=run.max_overlap, spatial_sort=True)
    quat = _random_quaternions(radii.size, rng)
    return Simulation.from_bodies(pos, quat, bodies.shapes, mat, cont, dt_scale=run.dt_scale, gravity=gravity,
                                  max_overlap=run.max_overlap, spatial_sort=True)


# --------------------------------------------------------------------------------------------
# Step 4: simulate
# --------------------------------------------------------------------------------------------
def simulate(sim: Simulation, run: RunSettings, *, quiet: bool = True) -> tuple[list, int]:
    """Run the protocol on ``sim``; returns (history, number of taps)."""
    history: list = []
    n_taps = 0
    with progress.bar(None, f"{run.protocol} {sim.n_particles} particles", quiet=quiet, unit="steps") as pb:
        if run.protocol == "compress":
            _compress(sim, pb, jam_overlap=run.jam_overlap, max_steps=run.max_steps, history=history)
        else:
            _pour(sim, pb, ke_ratio=run.ke_ratio, t_min=run.t_min, t_max=run.t_max, max_steps=run.max_steps,
                  history=history)
            if run.protocol == "tap":
                n_taps = _tap(sim, pb, sim.container, intensity=run.tap_intensity, frequency=run.tap_frequency,
                              tol=run.tap_tol, window=run.tap_window, max_taps=run.max_taps,
                              ke_ratio=run.ke_ratio, max_steps=run.max_steps, history=history,
                              margin=run.core_margin)
    return history, n_taps


# --------------------------------------------------------------------------------------------
# Step 5: measure, and the whole run
# --------------------------------------------------------------------------------------------
def current_threads() -> int:
    """Numba's thread count in this thread now."""
    import numba

    return int(numba.get_num_threads())


def run_pack(scene: SceneSettings, contact: ContactSettings | None = None, run: RunSettings | None = None,
             *, quiet: bool = True) -> PackResult:
    """Run one DEM packing from its settings and measure it (see the module docstring)."""
    import numba

    contact = contact if contact is not None else ContactSettings()
    run = run if run is not None else RunSettings()
    scene, contact, run = settings_from_keywords(scene, contact, run)  # the combined checks
    before = numba.get_num_threads()
    numba.set_num_threads(run.threads or 1)
    try:
        return _run(scene, contact, run, quiet)
    finally:
        numba.set_num_threads(before)  # the caller's thread count, whatever happened


def _run(scene: SceneSettings, contact: ContactSettings, run: RunSettings, quiet: bool) -> PackResult:
    rng = np.random.default_rng(run.seed)  # one stream, drawn in this order: sizes, insertion, orientations
    diam, cls_idx, draw_info = draw_sizes(scene, rng)
    bodies = build_bodies(scene, diam, cls_idx)
    draw_info.update(bodies.info)
    cont = scene_container(scene, run, diam, bodies.d_insert)
    pos = insert_scene(scene, cont, bodies.d_insert, rng)
    radii = 0.5 * diam
    sim = build_simulation(bodies, pos, radii, contact, run, cont, rng)
    cls_idx = cls_idx[sim.order]
    history, n_taps = simulate(sim, run, quiet=quiet)
    pos_out = sim.pos.copy()
    rad_out = _body_radii(sim)
    if bodies.shapes is not None:
        # The DEM packs the sphere union, so phi counts the union's volume (the true shape's
        # times the template's volume ratio); phi of the true shapes is recorded beside it.
        true = measure_packing(pos_out, rad_out, cont, margin=run.core_margin)
        draw_info["phi_true_shape"] = {"phi_core": true.phi_core, "phi_bulk": true.phi_bulk,
                                       "note": "true-shape volume at the packed positions: "
                                               "overestimates phi where clumps undershoot the shape"}
        rad_out = rad_out * np.cbrt(bodies.union_ratio[sim.order])
        draw_info["phi_counts"] = "sphere-union volume of each clump"
    m: PackingMeasurement = measure_packing(pos_out, rad_out, cont, margin=run.core_margin)
    wall = sim.wall_s
    settings = {"protocol": run.protocol, "container": scene.container if run.protocol != "compress" else "cube",
                "container_size_mm": [s * 1e3 for s in cont.size], "n_particles": int(radii.size),
                "phi_init": scene.phi_init, "ke_ratio": run.ke_ratio, "t_min": run.t_min, "t_max": run.t_max,
                "max_steps": run.max_steps, "dt_scale": run.dt_scale, "core_margin_dmax": run.core_margin,
                "threads": current_threads(), **draw_info, **sim.settings()}
    if run.protocol == "tap":
        settings.update(tap_intensity_g=run.tap_intensity, tap_frequency_hz=run.tap_frequency, tap_tol=run.tap_tol)
    if run.protocol == "compress":
        settings.update(jam_overlap=run.jam_overlap)
    warnings = list(bodies.warnings) + ([m.warning] if m.warning else [])
    return PackResult(
        phi_core=m.phi_core, phi_bulk=m.phi_bulk, profile_z=m.profile_z, profile_phi=m.profile_phi,
        n_particles=int(radii.size), n_steps=sim.steps, dt=sim.dt, wall_s=wall,
        psteps_per_s=radii.size * sim.steps / wall if wall > 0 else float("nan"),
        protocol=run.protocol, seed=run.seed, settings=settings, positions=pos_out, radii=rad_out,
        class_index=cls_idx, z_surf=m.z_surf, n_taps=n_taps, history=history, version=code_version(),
        warnings=warnings)


def pack(*, scene: SceneSettings | None = None, contact: ContactSettings | None = None,
         run: RunSettings | None = None, quiet: bool = True, **kw) -> PackResult:
    """Run one DEM packing and measure it: a keyword front end to :func:`run_pack`.

    Every keyword is a field of :class:`SceneSettings` (``mono_mm``, ``blend``,
    ``n_particles``, ``container``, ``container_diameter_mm``, ``lateral_mm``,
    ``lateral_min_dmax``, ``phi_init``, ``span``, ``d_min_um``, ``shape``, ``clump_rho``,
    ``clump_theta``, ``clump_max_spheres``), :class:`ContactSettings` (``friction``,
    ``restitution``, ``rolling_friction``, ``wall_friction``, ``youngs_modulus``, ``poisson``,
    ``density``, ``law``) or :class:`RunSettings` (``protocol``, ``seed``, ``threads``,
    ``dt_scale``, ``max_steps``, ``max_overlap``, ``ke_ratio``, ``t_min``, ``t_max``,
    ``tap_intensity``, ``tap_frequency``, ``tap_tol``, ``tap_window``, ``max_taps``,
    ``jam_overlap``, ``core_margin``); see those classes for meanings and defaults. Keywords
    override the fields of settings objects given as ``scene``, ``contact`` or ``run``.

    ``threads`` defaults to one Numba thread; the caller's thread count is restored afterwards.

    Examples
    --------
    >>> r = pack(mono_mm=1.0, n_particles=500, friction=0.3, seed=1)  # doctest: +SKIP
    >>> r.phi_core, r.warnings  # doctest: +SKIP
    """
    scene, contact, run = settings_from_keywords(scene, contact, run, **kw)
    return run_pack(scene, contact, run, quiet=quiet)


# --------------------------------------------------------------------------------------------
# Protocols
# --------------------------------------------------------------------------------------------
def _check_energy(sim: Simulation, e0: float, scale: float) -> None:
    e = sim.kinetic_energy() + sim.potential_energy()
    if e - e0 > 0.05 * scale:
        raise UnstableSimulationError(
            f"unstable simulation: energy grew by {100 * (e - e0) / scale:.0f} % of the releasable "
            f"energy (step {sim.steps}, dt = {sim.dt:.3g} s); a stable step is {sim.dt_stable:.3g} s",
            step=sim.steps, dt=sim.dt, stable_dt=sim.dt_stable, value=(e - e0) / scale)


def _pour(sim: Simulation, pb, *, ke_ratio, t_min, t_max, max_steps, history):
    check = max(1, int(round(0.01 / sim.dt)))
    scale_ke = sim.energy_scale()
    e0 = sim.kinetic_energy() + sim.potential_energy()
    r_eq = _body_radii(sim)
    releasable = max(e0 - float(np.sum(sim.mass * sim.gravity * r_eq)), 1e-300)
    t_end = sim.time + t_max
    t_begin = sim.time
    while True:
        n = min(check, max_steps - sim.steps)
        if n <= 0:
            break
        sim.run(n)
        pb.advance(n)
        _check_energy(sim, e0, releasable)
        ratio = sim.kinetic_energy() / scale_ke
        history.append({"t": sim.time, "ke_ratio": ratio})
        if (ratio < ke_ratio and sim.time - t_begin >= t_min) or sim.time >= t_end:
            break


def _body_radii(sim) -> np.ndarray:
    """Volume-equivalent radius of each body's true shape (the radius, for spheres)."""
    return np.cbrt(3.0 * sim.mass / (4.0 * math.pi * sim.material.density))


def _tap(sim, pb, cont, *, intensity, frequency, tol, window, max_taps, ke_ratio, max_steps, history, margin):
    omega = 2 * math.pi * frequency
    amp = intensity * sim.gravity / omega**2
    cycle = max(1, int(round(1.0 / frequency / sim.dt)))
    rad = _body_radii(sim)
    phis = [measure_packing(sim.pos, rad, cont, margin=margin).phi_core]
    n = 0
    for n in range(1, max_taps + 1):
        sim.set_vibration(amp, frequency)  # one whole cycle: the walls end at rest position
        sim.run(cycle)
        sim.set_vibration(0.0, frequency)
        pb.advance(cycle)
        _pour(sim, pb, ke_ratio=ke_ratio, t_min=0.01, t_max=0.5, max_steps=max_steps, history=[])
        phis.append(measure_packing(sim.pos, rad, cont, margin=margin).phi_core)
        history.append({"tap": n, "phi_core": phis[-1]})
        if len(phis) > window and max(phis[-window - 1:]) - min(phis[-window - 1:]) < tol:
            break
        if sim.steps >= max_steps:
            break
    return n


def _compress(sim, pb, *, jam_overlap, max_steps, history):
    """Inflate and relax until jammed (a quasi-static compression).

    Each cycle inflates all radii by a factor (at fixed centres) and relaxes the packing under
    strong viscous damping until its kinetic energy has died away. The overlap that remains per
    particle is zero while the packing can still rearrange and finite once a contact network
    carries load. The inflation step is halved whenever a residual overlap appears, and the run
    stops when the residual exceeds ``jam_overlap`` with a step below 1e-3 of phi (so the
    result is within ~1e-3 relative of the jamming density). Energy-minimisation route of O'Hern et al.,
    Phys. Rev. E 68 (2003) 011306, carried out with damped dynamics.
    """
    sim.set_params(damp=1.0 / (50.0 * sim.dt))
    dphi = 0.02  # relative inflation of phi per cycle
    chunk = 200
    while sim.steps < max_steps:
        sim.scale_radii((1.0 + dphi) ** (1.0 / 3.0))
        for _ in range(50):  # relax: until the kinetic energy is negligible, at most 10k steps
            sim.run(chunk)
            pb.advance(chunk)
            if sim.kinetic_energy() < 1e-12 * _elastic_scale(sim):
                break
        ov = _mean_overlap(sim)
        history.append({"step": sim.steps, "phi": _phi_cube(sim), "overlap_per_particle": ov, "dphi": dphi})
        if ov > jam_overlap:
            if dphi < 1e-3:
                break
            # jammed past the point: deflate back, then approach in smaller steps
            sim.scale_radii((1.0 + dphi) ** (-1.0 / 3.0))
            dphi *= 0.5
        elif ov > 0.01 * jam_overlap and dphi > 1e-3:
            dphi *= 0.5  # a load-bearing network is forming: slow down
    sim.set_params(damp=0.0)


def _elastic_scale(sim) -> float:
    """Energy of a Hertz contact at 1 % overlap of the median sphere (J): relaxation yardstick."""
    r = float(np.median(sim.srad))
    m = sim.material
    return (8.0 / 15.0) * m.e_star * math.sqrt(r / 2) * (0.01 * r) ** 2.5 * sim.n_particles


def _phi_cube(sim) -> float:
    L = sim.container.size[0]
    return float(np.sum(4 / 3 * math.pi * sim.srad**3) / L**3)


def _mean_overlap(sim) -> float:
    """Sum over touching pairs of overlap / smaller radius, per particle (0 if none).

    A pressure proxy: in a dilute gas the few colliding pairs contribute little per particle,
    while a jammed packing (about three contacts per particle) holds it at rest.
    """
    from scipy.spatial import cKDTree

    L = sim.container.size[0]
    p = sim.pos % L
    r = sim.srad
    tree = cKDTree(p, boxsize=L)
    pairs = tree.query_pairs(2 * r.max(), output_type="ndarray")
    if pairs.size == 0:
        return 0.0
    d = p[pairs[:, 0]] - p[pairs[:, 1]]
    d -= L * np.round(d / L)
    dist = np.sqrt((d**2).sum(1))
    ov = r[pairs[:, 0]] + r[pairs[:, 1]] - dist
    touch = ov > 0
    rmin = np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
    return float(np.sum(ov[touch] / rmin[touch]) / r.size)
