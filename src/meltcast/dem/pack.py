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
    Pour, then tap as the standard tapped-density methods do (USP <616> Method I, ISO 3953,
    ASTM B527): each tap drops the container 3 mm onto an anvil (every particle meets the
    stopped floor at ``sqrt(2 g h)``) and lets the bed come back to rest (at most one tap period
    at 250 taps/min); the volume is read after 10, 500, 1250, 2500, ... taps and tapping stops
    when two reads differ by less than 2 %. The tap curve (phi_core and phi_bulk after every
    tap) and the stopping tap are in the result; ``tap_mode="shake"`` taps by one cycle of
    vertical wall vibration instead. See :class:`RunSettings` for every parameter.
``compress``
    No gravity, fully periodic cube: the jamming protocol of O'Hern, Silbert, Liu & Nagel,
    Phys. Rev. E 68 (2003) 011306. From the loose gas, every radius is changed by a step (at
    fixed centres; phi by 2 % at first) and the elastic energy is minimised by FIRE (Bitzek et
    al., Phys. Rev. Lett. 97 (2006) 170201, parameters of FIRE 2.0, Guenole et al., Comput.
    Mater. Sci. 175 (2020) 109584; translations and rotations, so clumps too). A minimum of
    zero energy (below 1e-15 per particle in units of two spheres overlapping by a radius)
    is unjammed: grow; one of finite energy (a plateau) is jammed: shrink; the step halves
    at every change of direction once a jammed state was seen, and the run ends at a jammed
    state reached by a growth of phi below 1e-4 (relative): that packing, just past the jamming
    point, is the result (``history``: one row per minimisation). The cheapest route to an
    intrinsic Phi_m: no walls, no free surface. Over a wide size range two things keep it
    workable: the first step is capped so that it overlaps a touching fine sphere by at most a
    tenth of its radius (:meth:`Protocol._growth_cap`), and by default the masses are scaled
    while minimising (``RunSettings.mass_scaling``: every body gets the largest one's vibration
    period, so the step grows by the size ratio). Frictionless monodisperse spheres jam at random
    close packing (0.635-0.645); with friction the minimisation stops in the first mechanically
    stable state it reaches, a looser one.

Measurement
-----------
``phi_core``: solid fraction in a core region ``core_margin`` largest diameters away from floor,
walls and free surface (whole periodic cross-section; or the cylinder/box shrunk by the margin).
``phi_bulk``: all solid volume over the container volume up to the free surface, as a container
measurement sees it. The free surface ``z_surf`` is the mean over lateral cells (2 d_max wide)
of the highest sphere top. In a fully periodic cube both equal the total solid fraction. A bed
with no core region (thinner than twice the margin) has ``phi_core`` NaN and says so in
:attr:`PackResult.warnings` (JSON: ``phi_core`` null beside a ``warnings`` list).

Checkpoints
-----------
``checkpoint=FILE`` (``meltcast pack --checkpoint FILE``) makes a long run survive a kill: the
whole state (the engine's arrays, contact and wall history, neighbour list, clock, and the
protocol's stage as a :class:`Protocol` keeps it) is written atomically every
``checkpoint_every`` seconds of wall time, when a Ctrl-C ends the run, and at the end (marked
done). The same call with the same settings resumes from it and gives the result an
uninterrupted run gives, bit for bit (``wall_s`` counts the time of every part). Once a run has
finished, the same call again returns its result from the checkpoint's final state without
stepping (delete the file to run afresh). A checkpoint of other settings or other DEM code is
refused in one line; only ``threads`` may change. See :mod:`meltcast.dem.checkpoint`.

Threads
-------
A run uses one Numba thread unless ``threads`` asks for more, and gives the caller's thread
count back afterwards: on a machine whose cores are busy a second thread gains nothing
(``benchmarks/dem_threads.py``), and results are identical for any thread count.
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
from meltcast.dem.checkpoint import DEFAULT_EVERY_S
from meltcast.dem.engine import (G_EARTH, Container, Material, Simulation, UnstableSimulationError,
                                  _DeferredInterrupt)
from meltcast.dem.measure import PackingMeasurement, measure_packing

__all__ = ["pack", "run_pack", "PackResult", "SceneSettings", "ContactSettings", "RunSettings",
           "Protocol", "PROTOCOLS", "CONTAINERS", "check_save_path", "clump_template", "measure_packing"]

PROTOCOLS = V.PROTOCOLS
CONTAINERS = V.CONTAINERS
SAVE_FORMATS = (".npz", ".vtk", ".xyz")

#: Default wall time between two checkpoints of a run, s (see "Checkpoints").
DEFAULT_CHECKPOINT_EVERY_S = DEFAULT_EVERY_S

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

    Adhesion (the law of :mod:`meltcast.dem.kernels`), at most one of:

    ``surface_energy``
        gamma, J/m^2: one value, or one per class of the blend. The material's physical value:
        in a scene whose sizes are compressed (``SceneSettings.size_exponent`` < 1) each sphere
        gets ``gamma (d / d_true)^2``, which keeps the Bond number it has at its true size
        (:func:`adhesion`); at true sizes it applies as given.
    ``bond_number``
        B, dimensionless: the Bond number ``F_po / (m g) = 9 gamma / (2 rho g d^2)`` of a sphere
        of the finest class's median true size (or the ``mono`` size) pulled off a like sphere;
        gamma follows from it, the same for every class (one material).
    """

    friction: float = 0.5
    restitution: float = 0.5
    rolling_friction: float = 0.0
    wall_friction: float | None = None
    youngs_modulus: float = 5e6
    poisson: float = 0.3
    density: float | None = None
    law: str = "hertz"
    surface_energy: float | tuple | None = None
    bond_number: float | None = None

    def __post_init__(self):
        _check({"wall_friction": [None, _NON_NEGATIVE], "density": _OPTIONAL_POSITIVE,
                "law": V.Options(*V.CONTACT_LAWS), "bond_number": [None, _NON_NEGATIVE]}, self)
        if self.surface_energy is not None and self.bond_number is not None:
            raise MeltcastError("give --surface-energy or --bond-number, not both")
        g = self.surface_energy
        if g is not None:
            vals = (g,) if isinstance(g, (int, float, np.integer, np.floating)) else tuple(g)
            for v in vals:
                V.check_params({"surface_energy": v}, {"surface_energy": _NON_NEGATIVE})
            object.__setattr__(self, "surface_energy", float(vals[0]) if len(vals) == 1 else tuple(map(float, vals)))
        self.material()  # the Material checks the rest, once, here

    @property
    def adhesive(self) -> bool:
        """Whether the contacts adhere (a surface energy or Bond number above zero)."""
        g = self.surface_energy
        return bool((self.bond_number or 0) > 0 or (g is not None and max(np.atleast_1d(g)) > 0))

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
    size_exponent : float
        In (0, 1]: the blend's classes are true sizes compressed by ``c`` (campaign scenes,
        :func:`meltcast.campaign.runs.reduced_classes`): a diameter ``d`` stands for the true
        ``d_ref (d / d_ref)^(1/c)`` (``d_ref`` the first class's d50). Used only to give each
        sphere the adhesion of its true size (``ContactSettings``); 1 (default): true sizes.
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
    size_exponent: float = 1.0

    def __post_init__(self):
        if (self.mono_mm is None) == (self.blend is None):
            raise MeltcastError("give exactly one of --mono D_MM or --blend S3:S2:S1")
        _check({"mono_mm": _OPTIONAL_POSITIVE, "n_particles": V.Interval(2, None, integer=True),
                "container": V.Options(*CONTAINERS), "lateral_min_dmax": _POSITIVE,
                "phi_init": V.Interval(0.01, 0.5), "span": _POSITIVE, "d_min_um": [None, _NON_NEGATIVE],
                "clump_max_spheres": [None, V.Interval(1, None, integer=True)],
                "size_exponent": V.Interval(0, 1, closed="right")}, self)
        _check_size_mm("container_diameter_mm", self.container_diameter_mm, ("cylinder",), self.container)
        _check_size_mm("lateral_mm", self.lateral_mm, ("periodic", "box"), self.container)
        if isinstance(self.blend, str):
            object.__setattr__(self, "blend", Blend.parse(self.blend))
        object.__setattr__(self, "n_particles", int(self.n_particles))

    @property
    def clumps(self) -> bool:
        """Whether the particles are clumps (any shape but a sphere)."""
        return self.shape not in (None, "sphere")

    def class_medians(self) -> tuple[list, np.ndarray]:
        """Class names and median diameters as simulated, m (``["mono"]`` and its size for a
        monodisperse scene)."""
        if self.mono_mm is not None:
            return ["mono"], np.array([self.mono_mm * 1e-3])
        return [k.name for k in self.blend.classes], np.array([k.d50_um * 1e-6 for k in self.blend.classes])

    def true_diameter(self, d) -> np.ndarray:
        """The true diameter (m) that a simulated diameter ``d`` (m) stands for:
        ``d_ref (d / d_ref)^(1/c)`` with ``c = size_exponent`` and ``d_ref`` the first class's
        median (the inverse of :func:`meltcast.campaign.runs.reduced_classes`)."""
        d_ref = self.class_medians()[1][0]
        return d_ref * (np.asarray(d, float) / d_ref) ** (1.0 / self.size_exponent)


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
    tap_mode : {"drop", "shake"}
        ``tap``: how a tap moves the container. ``drop`` (default): the tapped-density methods'
        tap, the filled cylinder falls ``tap_height_mm`` and stops on an anvil (USP <616>
        Method I and ASTM B527 / ISO 3953: 3 mm; USP Method II: 14 mm); ``shake``: one cycle of
        vertical wall vibration ``A sin(2 pi f t)`` of peak acceleration ``tap_intensity`` g at
        ``tap_frequency`` Hz.
    tap_height_mm, tap_rate
        Drop height, mm (default 3, USP <616> Method I), and taps per minute (default 250,
        USP Method I's nominal rate): a tap is simulated until the bed is at rest again, at most
        one tap period ``60 / tap_rate`` s.
    tap_reads, tap_tol, max_taps
        The stopping rule of USP <616>: the volume is read after the taps in ``tap_reads``
        (default 10, 500, 1250, 2500, then every 1250 more: the last increment repeated) and
        tapping stops at the first read whose volume differs from the previous read's by less
        than ``tap_tol`` (default 0.02, USP's 2 mL taken as 2 % of the volume; ISO 3953 and
        ASTM B527 tap to no further change), or at ``max_taps``. The tap curve (phi after every
        tap) and the stopping tap are in the result.
    cylinder_mm : float
        Diameter of the measuring cylinder the result's wall correction is for (default 50 mm,
        the study's 5 cm x 10 cm cylinder): ``phi_cylinder`` in the settings.
    core_margin : float
        Band left out of the core region next to the floor, walls and free surface, in largest
        diameters.
    mass_scaling : bool
        ``compress`` only (default on): minimise with every body's mass and inertia multiplied by
        ``(R_max / R)^2`` (``R`` its bounding radius), which gives every body the largest one's
        vibration period and lets the step grow by the size ratio (see
        :meth:`Protocol._compress_scale_masses`). A frictionless jammed state is an energy
        minimum, which masses do not move; they only change the path FIRE takes to it (with
        friction the state depends on the path). Measured in ``benchmarks/dem_compress.py``.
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
    tap_mode: str = "drop"
    tap_height_mm: float = 3.0
    tap_rate: float = 250.0
    tap_reads: tuple = (10, 500, 1250, 2500)
    tap_tol: float = 0.02
    max_taps: int = 10_000
    tap_intensity: float = 2.0
    tap_frequency: float = 30.0
    cylinder_mm: float = 50.0
    core_margin: float = 3.0
    mass_scaling: bool = True

    def __post_init__(self):
        import numba

        whole = V.Interval(1, None, integer=True)
        _check({"protocol": V.Options(*PROTOCOLS), "seed": V.Interval(0, None, integer=True),
                "threads": [None, V.Interval(1, numba.config.NUMBA_NUM_THREADS, integer=True)],
                "dt_scale": _POSITIVE, "max_steps": whole, "max_overlap": _POSITIVE,
                "ke_ratio": _POSITIVE, "t_min": _NON_NEGATIVE, "t_max": _POSITIVE,
                "tap_mode": V.Options(*V.TAP_MODES), "tap_height_mm": _POSITIVE, "tap_rate": _POSITIVE,
                "tap_intensity": _POSITIVE, "tap_frequency": _POSITIVE, "tap_tol": _NON_NEGATIVE,
                "max_taps": whole, "cylinder_mm": _POSITIVE,
                "core_margin": _NON_NEGATIVE}, self)
        reads = tuple(self.tap_reads) if not isinstance(self.tap_reads, (int, np.integer)) else (self.tap_reads,)
        for r in reads:
            V.check_params({"tap_reads": r}, {"tap_reads": whole})
        if list(reads) != sorted(set(reads)):
            raise MeltcastError(f"tap reads {', '.join(map(str, reads))} must increase")
        object.__setattr__(self, "tap_reads", tuple(int(r) for r in reads))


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
    if run.protocol == "compress" and contact.adhesive:
        # an adhesive contact at rest keeps an elastic overlap, so the minimised energy is never
        # zero and compress would shrink the particles without end
        raise MeltcastError("the compress protocol jams repulsive contacts; with adhesion (surface energy or "
                            "Bond number) use pour or tap")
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
    #: With a checkpoint: its ``path``, ``resumed_step`` (None: a fresh run), ``was_done`` (the
    #: run had finished before) and ``written`` (checkpoints this call wrote). Not part of the
    #: result (:meth:`to_dict`): a resumed run's result equals an uninterrupted one's.
    checkpoint: dict = field(default_factory=dict, repr=False)

    @property
    def tap_curve(self) -> list:
        """``phi_core`` and ``phi_bulk`` after every tap (tap 0: the poured bed); empty unless
        the protocol was ``tap``."""
        return [h for h in self.history if "tap" in h]

    def to_dict(self, with_particles: bool = False) -> dict:
        """JSON-ready dict; values that are not finite (``phi_core`` without a core) are None."""
        adh = self.settings.get("adhesion") or {}
        d = {"phi_core": self.phi_core, "phi_bulk": self.phi_bulk, "n_particles": self.n_particles,
             "n_steps": self.n_steps, "dt": self.dt, "wall_s": self.wall_s,
             "psteps_per_s": self.psteps_per_s, "protocol": self.protocol, "seed": self.seed,
             "z_surf": self.z_surf, "n_taps": self.n_taps,
             "tap_curve": self.tap_curve if self.protocol == "tap" else None,
             "stopping_tap": self.n_taps if self.protocol == "tap" else None,
             "surface_energy": adh.get("surface_energy", 0.0), "bond_number": adh.get("bond_number", 0.0),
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
        # a random loose gas at phi_init in the final cube (phi of the insertion spheres: the
        # bounding spheres of clumps); growing the particles brings it to jamming
        vol = float(np.sum(math.pi / 6 * d_ins**3))
        L = (vol / scene.phi_init) ** (1 / 3)
        # the particles grow at fixed centres, by at most (1 / phi_init)^(1/3) (to phi = 1), and the
        # minimum-image convention needs the cube wider than twice a pair's reach (the engine's
        # check, made here for the grown size; its Verlet skin is 0.2 smallest diameters): about a
        # solid volume above (2 d_max)^3, whatever phi_init
        need = 2.0 * (float(d_ins.max()) * scene.phi_init ** (-1 / 3) + 0.2 * float(d_ins.min())) * 1.001
        if L <= need:
            n = d_ins.size
            raise MeltcastError(
                f"the compress cube for {n} particles ({L * 1e3:.3g} mm wide at phi_init {scene.phi_init:g}) must "
                f"stay wider than two of the largest particles ({d_ins.max() * 1e3:.3g} mm) as they grow: use about "
                f"{math.ceil(1.05 * n * (need / L) ** 3):d} particles or more (--n-particles), or a narrower size "
                f"range (--span, --d-min)")
        return Container("cube", (L,))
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


def adhesion(scene: SceneSettings, contact: ContactSettings, diam: np.ndarray, cls_idx: np.ndarray
             ) -> tuple[np.ndarray, dict]:
    """Surface energy of each particle at its simulated size (J/m^2) and the record of it.

    A sphere of diameter ``d`` standing for a true ``d_true`` gets ``gamma (d / d_true)^2``: its
    Bond number ``9 gamma / (2 rho g d^2)`` is then the one it has at its true size. The record:
    ``surface_energy`` (the physical gamma, one per class), ``bond_number`` (at the reference
    size), ``bond_reference_um`` (that size, true), ``bond_per_class`` (at each class's true
    median) and ``rule`` (mixed pairs).
    """
    rho = contact.material().density
    names, d50_sim = scene.class_medians()
    true_size = scene.true_diameter
    d50_true = true_size(d50_sim)
    ref = int(np.argmin(d50_true))

    def bond(gamma, d):
        return 9.0 * gamma / (2.0 * rho * G_EARTH * d**2)

    if contact.bond_number is not None:
        gam = np.full(len(names), contact.bond_number * 2.0 * rho * G_EARTH * d50_true[ref] ** 2 / 9.0)
    else:
        g = np.atleast_1d(np.asarray(contact.surface_energy if contact.surface_energy is not None else 0.0, float))
        if g.size not in (1, len(names)):
            raise MeltcastError(f"--surface-energy takes one value or one per class ({len(names)}: "
                                f"{', '.join(names)}), got {g.size}")
        gam = np.broadcast_to(g, (len(names),)).astype(float)
    per_body = gam[cls_idx] * (np.asarray(diam, float) / true_size(diam)) ** 2
    # The soft contacts of a scaled DEM cannot hold any adhesion: a like pair's equilibrium
    # overlap d_po grows as (Bo rho g r / E*)^(2/3). Each sphere's surface energy is capped where
    # d_po reaches ADHESION_OVERLAP_CAP of its radius (the spheres so capped are in the record and
    # a warning); a stiffer --youngs-modulus lifts the cap.
    r = 0.5 * np.asarray(diam, float)
    mat = contact.material()
    A = (4.0 / 3.0) * mat.e_star
    cap = ADHESION_OVERLAP_CAP
    if mat.law == "hertz":
        gmax = A * np.sqrt(r / 2) * (cap * r) ** 1.5 / (1.5 * math.pi * r)
    else:
        kn = Simulation._linear_kn(r, mat)
        gmax = np.full(r.size, kn * cap / (1.5 * math.pi))
    capped = per_body > gmax
    per_body = np.minimum(per_body, gmax)
    record = {"surface_energy": gam.tolist() if len(names) > 1 else float(gam[0]),
              "bond_number": float(bond(gam[ref], d50_true[ref])),
              "bond_reference_um": float(d50_true[ref] * 1e6),
              "bond_per_class": {n: float(bond(gm, d)) for n, gm, d in zip(names, gam, d50_true)},
              "size_exponent": scene.size_exponent,
              "capped": {"n": int(capped.sum()), "fraction": float(capped.mean()),
                         "overlap_cap": cap, "max_bond_kept": float(np.max(bond(gmax, 2 * r))),
                         "by_class": {n: int(np.sum(capped & (cls_idx == k))) for k, n in enumerate(names)}},
              "rule": "W = 2 sqrt(gamma_i gamma_j), F_po = 1.5 pi W R* (JKR); walls: the sphere's gamma"}
    return per_body, record


#: Largest equilibrium overlap of an adhesive like pair, as a fraction of the radius, that a
#: scene's adhesion may ask for (:func:`adhesion`): below the 25 % overlap guard with room for
#: impacts, and where Hertz theory still holds.
ADHESION_OVERLAP_CAP = 0.05

#: de Larrard's wall-effect coefficient (Concrete Mixture Proportioning, 1999, section 1.2.5).
K_WALL = 0.88


def wall_correction(scene: SceneSettings, phi: float, cylinder_mm: float) -> dict:
    """``phi`` (a wall-free core value) as a cylinder of ``cylinder_mm`` would read it.

    A layer half a grain thick along the wall packs looser: de Larrard (1999, section 1.2.5;
    after Ben Aim, 1970) multiplies a class's packing by ``1 - (1 - k_w) f`` with the perturbed
    volume ``f = 1 - (1 - d / D)^2`` of a cylinder of diameter ``D`` and ``k_w = 0.88``. Here it
    is applied to the whole packing with the volume-weighted ``f`` of the classes at their true
    median sizes (first order in ``d / D``; the floor's layer, ``d / 2H``, is left out: the
    study's cylinder is filled 10 cm high). Returns the record the result's settings keep.
    """
    D = cylinder_mm * 1e-3
    d = scene.true_diameter(scene.class_medians()[1])
    v = np.array([1.0]) if scene.mono_mm is not None else np.asarray(scene.blend.volume_fractions, float)
    f = 1.0 - (1.0 - np.minimum(d / D, 1.0)) ** 2
    factor = float(1.0 - (1.0 - K_WALL) * np.sum(v * f))
    return {"cylinder_mm": cylinder_mm, "k_w": K_WALL, "factor": factor, "phi_cylinder": phi * factor,
            "source": "de Larrard 1999, section 1.2.5 (wall effect), applied to phi_core"}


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
def simulate(sim: Simulation, run: RunSettings, *, quiet: bool = True, protocol: "Protocol | None" = None,
             checkpoint=None, rng_state: dict | None = None) -> tuple[list, int]:
    """Run the protocol on ``sim``; returns (history, number of taps).

    ``protocol`` is a :class:`Protocol` to continue (from a checkpoint; default: a fresh one).
    With a :class:`~meltcast.dem.checkpoint.Checkpointer` the state is written whenever its
    interval has passed (between two kernel runs of the protocol), when a Ctrl-C ends the run
    (then re-raised), and at the end with ``done`` set; ``rng_state`` goes into the file.
    """
    proto = protocol if protocol is not None else Protocol(sim, run)

    def save(done):
        checkpoint.write(sim, stage=proto.state, history=proto.history, rng_state=rng_state, done=done)

    with progress.bar(None, f"{run.protocol} {sim.n_particles} particles", quiet=quiet, unit="steps") as pb:
        try:
            while not proto.step(pb):
                if checkpoint is not None and checkpoint.due():
                    save(False)
        except KeyboardInterrupt:
            if checkpoint is not None and proto.consistent:
                save(False)  # the steps done so far are kept; the same command continues them
            raise
    if checkpoint is not None and not (checkpoint.loaded or {}).get("done"):
        save(True)
    return proto.history, int(proto.state["n_taps"])


# --------------------------------------------------------------------------------------------
# Step 5: measure, and the whole run
# --------------------------------------------------------------------------------------------
def current_threads() -> int:
    """Numba's thread count in this thread now."""
    import numba

    return int(numba.get_num_threads())


def run_pack(scene: SceneSettings, contact: ContactSettings | None = None, run: RunSettings | None = None,
             *, quiet: bool = True, checkpoint=None,
             checkpoint_every: float = DEFAULT_CHECKPOINT_EVERY_S, resume_any_code: bool = False,
             peek: bool = False) -> PackResult:
    """Run one DEM packing from its settings and measure it (see the module docstring).

    Parameters
    ----------
    checkpoint : str or os.PathLike, optional
        Checkpoint file (see the module docstring's "Checkpoints"): written every
        ``checkpoint_every`` seconds of wall time (0: between every two kernel runs of the
        protocol), on Ctrl-C and at the end; if it exists, the run resumes from it, and a
        finished run's checkpoint gives its result again without stepping. Checked before
        any work: a damaged file, one from other code or other settings is refused (one line).
    checkpoint_every : float
        Seconds, >= 0 (default 300).
    resume_any_code : bool
        Resume a checkpoint that other DEM sources wrote (refused by default: the result is then
        not bit-identical to an uninterrupted run); ``result.checkpoint["lineage"]`` lists the
        codes that ran it.
    peek : bool
        Measure the state that ``checkpoint`` holds now, without stepping and without writing
        it: the packing of a long run still in progress (another process may be running it;
        the file is replaced atomically). The result's ``settings["peek"]`` says so and, for an
        unfinished run, gives the simulated time and the last stop-rule reading: a provisional
        figure, not the run's result. Any DEM code may peek (nothing is continued).
    """
    import numba

    contact = contact if contact is not None else ContactSettings()
    run = run if run is not None else RunSettings()
    scene, contact, run = settings_from_keywords(scene, contact, run)  # the combined checks
    ckpt = None
    if peek and checkpoint is None:
        raise MeltcastError("peek reads a checkpoint file; none was given")
    if checkpoint is not None:
        from meltcast.dem.checkpoint import Checkpointer, settings_identity

        ckpt = Checkpointer(checkpoint, checkpoint_every, settings_identity(scene, contact, run),
                            any_code=resume_any_code or peek, read_only=peek)
        if peek and ckpt.loaded is None:
            raise MeltcastError(f"checkpoint {str(checkpoint)!r} does not exist: nothing to peek at")
    before = numba.get_num_threads()
    numba.set_num_threads(run.threads or 1)
    try:
        return _run(scene, contact, run, quiet, ckpt, peek)
    finally:
        numba.set_num_threads(before)  # the caller's thread count, whatever happened


def _resume(sim: Simulation, run: RunSettings, ckpt, rng_state: dict) -> "Protocol | None":
    """The protocol to continue from ``ckpt``'s state, loaded into ``sim`` (None: a fresh run)."""
    if ckpt is None or ckpt.loaded is None:
        return None
    h = ckpt.loaded
    # The scene is rebuilt from the seed; the random stream's end state and the body order say
    # it is the checkpoint's scene (other code would have been refused already: this is the
    # last line of defence before positions are overwritten).
    order = ckpt.arrays.get("order")
    if h["rng"] != rng_state or order is None or not np.array_equal(order, sim.order):
        raise MeltcastError(f"checkpoint {str(ckpt.path)!r}: the scene rebuilt from its settings is not the "
                            "checkpoint's (random stream or particle order differ); delete it to run afresh")
    sim.load_state(ckpt.arrays)
    return Protocol(sim, run, state=h["stage"], history=h["history"])


def _run(scene: SceneSettings, contact: ContactSettings, run: RunSettings, quiet: bool, ckpt=None,
         peek: bool = False) -> PackResult:
    rng = np.random.default_rng(run.seed)  # one stream, drawn in this order: sizes, insertion, orientations
    diam, cls_idx, draw_info = draw_sizes(scene, rng)
    bodies = build_bodies(scene, diam, cls_idx)
    draw_info.update(bodies.info)
    cont = scene_container(scene, run, diam, bodies.d_insert)
    pos = insert_scene(scene, cont, bodies.d_insert, rng)
    radii = 0.5 * diam
    sim = build_simulation(bodies, pos, radii, contact, run, cont, rng)
    adh = None
    adh_warnings = []
    if contact.adhesive:
        gam, adh = adhesion(scene, contact, diam, cls_idx)
        sim.set_adhesion(gam)
        cp = adh["capped"]
        if cp["n"]:
            adh_warnings.append(
                f"adhesion of {cp['n']} of {diam.size} particles ({100 * cp['fraction']:.1f} %) capped where the "
                f"adhesive overlap reaches {100 * cp['overlap_cap']:g} % of the radius (Bond number "
                f"<= {cp['max_bond_kept']:.3g} kept at this Young's modulus; a stiffer --youngs-modulus lifts it)")
    cls_idx = cls_idx[sim.order]
    # no random number is drawn after this point: the checkpoint records where the stream ended
    rng_state = json.loads(json.dumps(rng.bit_generator.state))
    proto = _resume(sim, run, ckpt, rng_state)
    ck_info = {} if ckpt is None else {"path": str(ckpt.path), "resumed_step": None if proto is None else sim.steps,
                                       "was_done": bool(proto is not None and proto.done)}
    if peek:  # the stored state as it is: no step, no write
        history, n_taps = proto.history, int(proto.state["n_taps"])
    else:
        history, n_taps = simulate(sim, run, quiet=quiet, protocol=proto, checkpoint=ckpt, rng_state=rng_state)
    if ckpt is not None:
        ck_info["written"] = ckpt.written
        ck_info["lineage"] = ckpt.lineage  # more than one entry: resumed across DEM code
    pos_out = sim.pos.copy()
    # a peek into a compress run mid-way sees the minimiser's scaled masses: measure the true ones
    rad_out = _body_radii(sim, proto.true_masses() if peek else None)
    reach = _reach(sim)
    if bodies.shapes is not None:
        # The DEM packs the sphere union, so phi counts the union's volume (the true shape's
        # times the template's volume ratio); phi of the true shapes is recorded beside it.
        true = measure_packing(pos_out, rad_out, cont, margin=run.core_margin, reach=reach)
        draw_info["phi_true_shape"] = {"phi_core": true.phi_core, "phi_bulk": true.phi_bulk,
                                       "note": "true-shape volume at the packed positions: "
                                               "overestimates phi where clumps undershoot the shape"}
        rad_out = rad_out * np.cbrt(bodies.union_ratio[sim.order])
        draw_info["phi_counts"] = "sphere-union volume of each clump"
    m: PackingMeasurement = measure_packing(pos_out, rad_out, cont, margin=run.core_margin, reach=reach)
    wall = sim.wall_s
    settings = {"protocol": run.protocol, "container": scene.container if run.protocol != "compress" else "cube",
                "container_size_mm": [s * 1e3 for s in cont.size], "n_particles": int(radii.size),
                "phi_init": scene.phi_init, "ke_ratio": run.ke_ratio, "t_min": run.t_min, "t_max": run.t_max,
                "max_steps": run.max_steps, "dt_scale": run.dt_scale, "core_margin_dmax": run.core_margin,
                "threads": current_threads(), **draw_info, **sim.settings()}
    settings["adhesion"] = adh
    if ckpt is not None and len(ckpt.lineage) > 1:  # resumed across DEM sources: every code that ran it
        settings["code_lineage"] = ckpt.lineage
    if peek:
        last = history[-1] if history else {}
        settings["peek"] = {"finished": bool(proto.done), "t": float(sim.t), "steps": int(sim.steps),
                            "last_reading": last, "written": ckpt.loaded.get("written"),
                            "note": "the checkpoint's state when read" + (
                                "" if proto.done else ": an unfinished run, a provisional figure")}
    if run.protocol == "tap":
        tap = {"mode": run.tap_mode, "reads": list(run.tap_reads), "tol": run.tap_tol, "max_taps": run.max_taps,
               "rule": "USP <616>: stop at the first read (from the third on) within tol of the previous read's volume"}
        if run.tap_mode == "drop":
            tap.update(height_mm=run.tap_height_mm, rate_per_min=run.tap_rate,
                       impact_m_s=math.sqrt(2 * G_EARTH * run.tap_height_mm * 1e-3))
        else:
            tap.update(intensity_g=run.tap_intensity, frequency_hz=run.tap_frequency)
        settings["tap"] = tap
    if run.protocol != "compress" and math.isfinite(m.phi_core):
        settings["wall_correction"] = wall_correction(scene, m.phi_core, run.cylinder_mm)
    if run.protocol == "compress":
        settings["compress"] = {"method": "FIRE minimisation after each growth step, bisection to jamming "
                                          "(O'Hern et al. 2003)",
                                "first_dphi": abs(history[0]["dphi"]) if history else None,
                                "first_dphi_rule": f"{Protocol._DPHI0:g}, or less where a touching pair of the largest "
                                                   f"and smallest spheres would overlap by more than "
                                                   f"{Protocol._GROWTH_OVERLAP:g} of the small radius",
                                "phi_tol": Protocol._PHI_TOL, "zero_energy_per_particle": Protocol._U_ZERO,
                                "mass_scaling": "masses times (R_max / R)^2 while minimising" if run.mass_scaling
                                else "off: true masses"}
    warnings = list(bodies.warnings) + adh_warnings + ([m.warning] if m.warning else [])
    return PackResult(
        phi_core=m.phi_core, phi_bulk=m.phi_bulk, profile_z=m.profile_z, profile_phi=m.profile_phi,
        n_particles=int(radii.size), n_steps=sim.steps, dt=sim.dt, wall_s=wall,
        psteps_per_s=radii.size * sim.steps / wall if wall > 0 else float("nan"),
        protocol=run.protocol, seed=run.seed, settings=settings, positions=pos_out, radii=rad_out,
        class_index=cls_idx, z_surf=m.z_surf, n_taps=n_taps, history=history, version=code_version(),
        warnings=warnings, checkpoint=ck_info)


def pack(*, scene: SceneSettings | None = None, contact: ContactSettings | None = None,
         run: RunSettings | None = None, quiet: bool = True, checkpoint=None,
         checkpoint_every: float = DEFAULT_CHECKPOINT_EVERY_S, resume_any_code: bool = False, peek: bool = False,
         **kw) -> PackResult:
    """Run one DEM packing and measure it: a keyword front end to :func:`run_pack`.

    Every keyword is a field of :class:`SceneSettings` (``mono_mm``, ``blend``,
    ``n_particles``, ``container``, ``container_diameter_mm``, ``lateral_mm``,
    ``lateral_min_dmax``, ``phi_init``, ``span``, ``d_min_um``, ``shape``, ``clump_rho``,
    ``clump_theta``, ``clump_max_spheres``, ``size_exponent``), :class:`ContactSettings` (``friction``,
    ``restitution``, ``rolling_friction``, ``wall_friction``, ``youngs_modulus``, ``poisson``,
    ``density``, ``law``, ``surface_energy``, ``bond_number``) or :class:`RunSettings` (``protocol``, ``seed``, ``threads``,
    ``dt_scale``, ``max_steps``, ``max_overlap``, ``ke_ratio``, ``t_min``, ``t_max``,
    ``tap_mode``, ``tap_height_mm``, ``tap_rate``, ``tap_reads``, ``tap_tol``, ``max_taps``,
    ``tap_intensity``, ``tap_frequency``, ``cylinder_mm``,
    ``core_margin``); see those classes for meanings and defaults. Keywords
    override the fields of settings objects given as ``scene``, ``contact`` or ``run``.

    ``threads`` defaults to one Numba thread; the caller's thread count is restored afterwards.
    ``checkpoint``, ``checkpoint_every``, ``resume_any_code`` and ``peek``: see :func:`run_pack`.

    Examples
    --------
    >>> r = pack(mono_mm=1.0, n_particles=500, friction=0.3, seed=1)  # doctest: +SKIP
    >>> r.phi_core, r.warnings  # doctest: +SKIP
    """
    scene, contact, run = settings_from_keywords(scene, contact, run, **kw)
    return run_pack(scene, contact, run, quiet=quiet, checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                    resume_any_code=resume_any_code, peek=peek)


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


def _reach(sim) -> float:
    """``measure_packing``'s reach: 1 for a bed of spheres, 2 where bodies are clumps."""
    return 1.0 if sim.sbody.size == sim.pos.shape[0] else 2.0


def _body_radii(sim, mass=None) -> np.ndarray:
    """Volume-equivalent radius of each body's true shape (the radius, for spheres), from the
    bodies' true masses ``mass`` (default ``sim.mass``; :meth:`Protocol.true_masses`)."""
    return np.cbrt(3.0 * (sim.mass if mass is None else mass) / (4.0 * math.pi * sim.material.density))


class Protocol:
    """A run's protocol (pour, tap or compress) as a resumable state machine.

    Each :meth:`step` makes one kernel run of the protocol (a rest check's worth of ``pour``
    steps, one tap cycle, one FIRE chunk of ``compress``) and the bookkeeping around it.
    All the protocol knows between two steps is in :attr:`state`, a JSON-ready dict (its
    stage, counters, stop-rule record and the step count its current kernel run ends at), and
    :attr:`history`; with the :class:`Simulation`'s arrays that is the whole run, which is what
    a checkpoint stores (:mod:`meltcast.dem.checkpoint`) and a resumed run continues from.

    A kernel run is planned first (its end step ``state["target"]`` and any change to the
    simulation, such as the walls' vibration or an inflation, made at once) and judged after
    it ends; a run cut short by a Ctrl-C finishes its remaining steps when resumed, and how a
    run's steps are split does not change the result. :attr:`consistent` is False only while
    the bookkeeping is half done (then no checkpoint may be written); a Ctrl-C or SIGTERM that
    lands there is held back until it is whole, so an interrupted run can always save its state.

    Stages: ``pour`` (``state["pour"]``: the rest criterion's reference energies and clock),
    ``tap`` (tap number, phase ``shake`` or ``settle``, phi_core after each tap, the settle's
    own pour record), ``compress`` (step size and direction, the minimisation in progress) and
    ``done``.
    """

    def __init__(self, sim: Simulation, run: RunSettings, state: dict | None = None,
                 history: list | None = None):
        self.sim, self.run = sim, run
        self.history = [] if history is None else history
        self.consistent = True
        if state is None:
            self.state = {"stage": None, "target": None, "n_taps": 0}
            if run.protocol == "compress":
                self._compress_begin()
            else:
                self.state.update(stage="pour", pour=self._pour_begin(run.t_min, run.t_max, keep=True))
        else:
            self.state = state

    @property
    def done(self) -> bool:
        return self.state["stage"] == "done"

    def step(self, pb) -> bool:
        """One kernel run of the protocol (or a stage change without one); True when done."""
        s, sim = self.state, self.sim
        if self.done:
            return True
        if s["target"] is None:
            with _DeferredInterrupt():  # a Ctrl-C or SIGTERM here is raised once the bookkeeping is whole
                self.consistent = False
                planned = getattr(self, f"_{s['stage']}_plan")()
                self.consistent = True
            if not planned:
                return self.done
        n = s["target"] - sim.steps
        if n > 0:
            sim.run(n)
            pb.advance(n)
        with _DeferredInterrupt():
            self.consistent = False
            s["target"] = None
            getattr(self, f"_{s['stage']}_finish")()
            self.consistent = True
        return self.done

    # -- pour: settle under gravity until at rest ------------------------------------------
    def _pour_begin(self, t_min, t_max, keep) -> dict:
        sim = self.sim
        e0 = sim.kinetic_energy() + sim.potential_energy()
        releasable = max(e0 - float(np.sum(sim.mass * sim.gravity * _body_radii(sim))), 1e-300)
        return {"check": max(1, int(round(0.01 / sim.dt))), "scale_ke": sim.energy_scale(), "e0": e0,
                "releasable": releasable, "t_begin": sim.time, "t_end": sim.time + t_max, "t_min": t_min,
                "keep": keep}

    def _pour_step_plan(self, p) -> bool:
        n = min(p["check"], self.run.max_steps - self.sim.steps)
        if n <= 0:
            return False
        self.state["target"] = self.sim.steps + n
        return True

    def _pour_step_finish(self, p) -> bool:
        """Whether the pour ended (at rest after ``t_min``, or at ``t_max``)."""
        sim = self.sim
        _check_energy(sim, p["e0"], p["releasable"])
        ratio = sim.kinetic_energy() / p["scale_ke"]
        if p["keep"]:
            self.history.append({"t": sim.time, "ke_ratio": ratio})
        return (ratio < self.run.ke_ratio and sim.time - p["t_begin"] >= p["t_min"]) or sim.time >= p["t_end"]

    def _pour_plan(self) -> bool:
        if self._pour_step_plan(self.state["pour"]):
            return True
        self._pour_end()
        return False

    def _pour_finish(self) -> None:
        if self._pour_step_finish(self.state["pour"]):
            self._pour_end()

    def _pour_end(self) -> None:
        s = self.state
        del s["pour"]
        if self.run.protocol != "tap":
            s["stage"] = "done"
            return
        core, bulk = self._measure()
        self.history.append({"tap": 0, "phi_core": core, "phi_bulk": bulk})
        s.update(stage="tap", tap=1, phase=self.run.tap_mode, read=[0, bulk, 0])  # last read: tap, phi_bulk, count

    # -- tap: one tap (a drop onto the anvil, or a vibration cycle), then settle; USP's rule --
    def _tap_plan(self) -> bool:
        s, run, sim = self.state, self.run, self.sim
        if s["phase"] == "drop":
            # The cylinder and its bed fall together (no relative motion: nothing to simulate)
            # and the cylinder stops dead on the anvil: in its frame every particle moves down
            # at the impact speed sqrt(2 g h).
            sim.vel[:, 2] -= math.sqrt(2.0 * sim.gravity * run.tap_height_mm * 1e-3)
            s.update(phase="settle", pour=self._pour_begin(0.002, 60.0 / run.tap_rate, keep=False))
        elif s["phase"] == "shake":
            omega = 2 * math.pi * run.tap_frequency
            amp = run.tap_intensity * sim.gravity / omega**2
            sim.set_vibration(amp, run.tap_frequency)  # one whole cycle: the walls end at rest position
            s["target"] = sim.steps + max(1, int(round(1.0 / run.tap_frequency / sim.dt)))
            return True
        if self._pour_step_plan(s["pour"]):
            return True
        self._tap_settled()
        return False

    def _tap_finish(self) -> None:
        s = self.state
        if s["phase"] == "shake":
            self.sim.set_vibration(0.0, self.run.tap_frequency)
            s.update(phase="settle", pour=self._pour_begin(0.01, 0.5, keep=False))
        elif self._pour_step_finish(s["pour"]):
            self._tap_settled()

    def _measure(self) -> tuple[float, float]:
        m = measure_packing(self.sim.pos, _body_radii(self.sim), self.sim.container, margin=self.run.core_margin,
                            reach=_reach(self.sim))
        return float(m.phi_core), float(m.phi_bulk)

    def next_read(self, last: int) -> int:
        """The tap count of the volume read after ``last`` (USP <616>'s schedule)."""
        reads = self.run.tap_reads
        later = [r for r in reads if r > last]
        if later:
            return later[0]
        step = reads[-1] - reads[-2] if len(reads) > 1 else reads[-1]
        return last + step

    def _tap_settled(self) -> None:
        s, run = self.state, self.run
        del s["pour"]
        n = s["tap"]
        core, bulk = self._measure()
        self.history.append({"tap": n, "phi_core": core, "phi_bulk": bulk})
        stop = self.sim.steps >= run.max_steps or n >= run.max_taps
        if n == self.next_read(s["read"][0]):
            # the volume read: V ~ 1 / phi_bulk (the cylinder's reading)
            # (USP compares from the third read on: V1250 against V500, V10 is only recorded)
            change = abs(s["read"][1] / bulk - 1.0) if bulk > 0 else math.inf
            stop = stop or (s["read"][2] >= 2 and change < run.tap_tol)
            s["read"] = [n, bulk, s["read"][2] + 1]
        if stop:
            s.update(stage="done", n_taps=n)
            for k in ("tap", "phase", "read"):
                del s[k]
        else:
            s.update(tap=n + 1, phase=run.tap_mode)

    # -- compress: grow the spheres, minimise the energy, bisect on jamming ----------------
    # The jamming protocol of O'Hern, Silbert, Liu & Nagel, Phys. Rev. E 68 (2003) 011306
    # (Sec. II): change every radius by a step (at fixed centres), minimise the elastic energy,
    # grow again while the minimum is zero (no overlaps: unjammed) and shrink when it is not
    # (a contact network carries load: jammed), halving the step at every change of direction
    # from the first jammed state on. The energy is minimised by FIRE (Bitzek et al., Phys.
    # Rev. Lett. 97 (2006) 170201; the kernel side is :func:`meltcast.dem.kernels.fire_mix`).
    # State: ``dphi`` (the relative change of phi per step), ``dir`` (+1 grow, -1 shrink),
    # ``jammed_once``, ``phi_unjammed`` / ``phi_jammed`` (the latest of each) and ``min``
    # (the minimisation in progress, None between two: its first step, next check length, and
    # the energy at the start of the current plateau window). ``history`` gets one row per
    # minimisation: ``step``, ``phi`` (:func:`_phi_cube`), ``energy_per_particle``,
    # ``jammed``, ``dphi`` (signed: the step that led there) and ``min_steps``.
    _DPHI0 = 0.02  #: first step, relative change of phi (at most :meth:`_growth_cap`)
    _GROWTH_OVERLAP = 0.1  #: a growth step overlaps two touching spheres by at most this x the smaller radius
    _PHI_TOL = 1e-4  #: stop at a jammed state reached by a growth step at most this (relative)
    _U_ZERO = 1e-15  #: energy per particle (units of _energy_unit) below which it counts as zero
    _PLATEAU_STEPS = 1000  #: a jammed minimum: the energy fell by less than _PLATEAU_REL over this
    _PLATEAU_REL = 0.01
    _MIN_BUDGET = 300_000  #: steps of one minimisation at most (then judged by its energy)
    _CHECK0, _CHECK_MAX = 25, 200  #: steps between two checks: from _CHECK0, doubling up to _CHECK_MAX
    _DT_CAP = 10.0  #: FIRE's largest step, in nominal steps (FIRE 2.0's dt_max / dt_MD)
    _DT_SAFETY = 0.8  #: FIRE's step at most this times 2 / omega_max (:func:`_network_omega`)

    def _compress_begin(self) -> None:
        self.state.update(stage="compress", dphi=min(self._DPHI0, self._growth_cap()), dir=1, jammed_once=False,
                          phi_unjammed=None, phi_jammed=None, min=None, dt_true=self.sim.dt)
        if self.run.mass_scaling:
            self._compress_scale_masses(1.0)
        self.sim.set_params(damp=0.0, fire=1.0, fire_dt_max=self._DT_CAP * self.sim.dt)

    def true_masses(self) -> np.ndarray:
        """The bodies' physical masses, kg: ``sim.mass`` unless a compress minimisation has them
        scaled (``RunSettings.mass_scaling``, from the start of the stage to its end)."""
        if self.run.mass_scaling and self.state.get("stage") == "compress":
            return self.sim.mass / self._mass_factors()
        return self.sim.mass

    def _mass_factors(self) -> np.ndarray:
        """Per body, ``(R_max / R)^2`` with ``R`` the body's bounding radius (member offset plus
        radius): the same at every stage of the growth, which scales all lengths alike."""
        sim = self.sim
        bound = np.zeros(sim.n_particles)
        np.maximum.at(bound, sim.sbody, sim.member_reach())
        return (bound.max() / bound) ** 2

    def _compress_scale_masses(self, power: float) -> None:
        """Multiply masses and inertias by the mass factors to ``power`` (1: on, -1: off) and set
        the nominal step to match.

        Density scaling is the quasi-static DEM's standard device (Thornton, Geotechnique 50
        (2000) 43-53, scaled the density of every particle alike to lengthen the step). Here it
        is per body: a sphere of radius ``r`` has the Hertz contact frequency ``omega ~ sqrt(k /
        m) ~ 1 / r`` (``k ~ E* r``, ``m ~ rho r^3``), so with HMX at its true sizes the fines
        vibrate 52 times faster than the coarse crystals and set a step 52 times shorter than
        the coarse network's relaxation needs. A mass ``m (R_max / r)^2`` gives every sphere the
        largest one's frequency, and the step (Rayleigh's, 0.2 of it: each member's radius
        times the square root of its body's factor, the smallest over members) grows by the size
        ratio. With ``power`` -1 the true masses and step come back (at the end of the run).
        """
        sim = self.sim
        f = self._mass_factors() ** power
        sim.mass *= f
        sim.inertia *= f[:, None]
        if power > 0:
            r = sim.srad
            dt = self.state["dt_true"] * float(np.min(np.sqrt(f[sim.sbody]) * r) / r.min())
        else:
            dt = self.state["dt_true"]
        sim.set_params(dt=dt)

    def _growth_cap(self) -> float:
        """The largest first step (relative change of phi) that overlaps a touching pair of the
        largest and the smallest sphere by at most ``_GROWTH_OVERLAP`` of the small one's radius.

        Every radius grows by the same factor ``s``, so two touching spheres of radii ``r < R``
        overlap by ``(s - 1)(r + R)`` afterwards: relative to ``r`` that is ``(s - 1)(1 + R / r)``,
        1 + ratio times the relative growth. A minimised unjammed state leaves many pairs just
        touching, so with a wide size range (HMX at its true sizes: R / r = 52) the 2 % first
        step (0.66 % in radius) would push a fine 35 % of its radius into a coarse one, past the
        engine's overlap guard (25 %); at size ratios below about 14 the cap is above 2 % and
        changes nothing. The step only halves after that, so capping the first caps them all.

        A clump's member grows with its offset, its surface moving by ``(s - 1)(|offset| + r)``:
        the bound uses ``b = |offset| + r`` of the farthest-reaching member and of the smallest
        one, ``(s - 1)(b_max + b_small) / r_small`` (for spheres the ``1 + R / r`` above).
        """
        sim = self.sim
        b = sim.member_reach()
        k = int(np.argmin(sim.srad))
        reach = float((b.max() + b[k]) / sim.srad[k])  # 1 + R / r for spheres
        return (1.0 + self._GROWTH_OVERLAP / reach) ** 3 - 1.0

    def _compress_energy(self) -> float:
        """Elastic energy per particle in units of :func:`_energy_unit` (dimensionless)."""
        sim = self.sim
        return sim.contact_energy()[0] / (sim.n_particles * _energy_unit(sim))

    def _compress_plan(self) -> bool:
        from meltcast.dem.kernels import FIRE_ALPHA0

        s, sim = self.state, self.sim
        m = s["min"]
        if m is None:  # a new step: change the radii, then minimise
            if sim.steps >= self.run.max_steps:
                self._compress_end()
                return False
            sim.scale_radii((1.0 + s["dir"] * s["dphi"]) ** (1.0 / 3.0))
            sim.vel[:] = 0.0
            sim.omega[:] = 0.0
            sim.angmom[:] = 0.0
            sim.fire[:] = (FIRE_ALPHA0, 0.0, sim.dt, 0.0)  # FIRE from rest, at the nominal step
            m = s["min"] = {"start": sim.steps, "check": self._CHECK0, "ref_step": None, "ref_u": None}
            u = self._compress_energy()
            if u < self._U_ZERO:  # no overlap to remove: already at the minimum
                self._compress_judge(False, u)
                return False
        n = min(m["check"], self.run.max_steps - sim.steps)
        if n <= 0:
            self._compress_end()
            return False
        sim.set_params(fire_dt_max=_fire_dt_max(sim, self._DT_CAP, self._DT_SAFETY))
        m["check"] = min(2 * m["check"], self._CHECK_MAX)
        s["target"] = sim.steps + n
        return True

    def _compress_finish(self) -> None:
        s, sim = self.state, self.sim
        m = s["min"]
        u = self._compress_energy()
        if u < self._U_ZERO:
            self._compress_judge(False, u)
        elif sim.steps - m["start"] >= self._MIN_BUDGET:
            self._compress_judge(True, u)
        elif m["ref_step"] is None:
            m["ref_step"], m["ref_u"] = sim.steps, u
        elif sim.steps - m["ref_step"] >= self._PLATEAU_STEPS:
            if m["ref_u"] - u < self._PLATEAU_REL * u:
                self._compress_judge(True, u)  # a minimum of finite energy: jammed
            else:
                m["ref_step"], m["ref_u"] = sim.steps, u
        if s["stage"] == "compress" and s["min"] is not None and sim.steps >= self.run.max_steps:
            self._compress_end()  # the step budget ends the run part-way through a minimisation

    def _compress_judge(self, jammed: bool, u: float) -> None:
        """Record a finished minimisation and choose the next step (or stop)."""
        s, sim = self.state, self.sim
        phi = _phi_cube(sim, self.true_masses())
        self.history.append({"step": sim.steps, "phi": phi, "energy_per_particle": u, "jammed": jammed,
                             "dphi": s["dir"] * s["dphi"], "min_steps": sim.steps - s["min"]["start"]})
        s["min"] = None
        s["phi_jammed" if jammed else "phi_unjammed"] = phi
        if jammed and s["dir"] > 0 and s["dphi"] <= self._PHI_TOL:
            self._compress_end()  # jammed, and within _PHI_TOL of an unjammed state
            return
        new_dir = -1 if jammed else 1
        s["jammed_once"] = s["jammed_once"] or jammed
        if s["jammed_once"] and new_dir != s["dir"]:
            s["dphi"] *= 0.5
        s["dir"] = new_dir

    def _compress_end(self) -> None:
        sim = self.sim
        if self.run.mass_scaling:
            self._compress_scale_masses(-1.0)
        sim.set_params(fire=0.0, fire_dt_max=0.0, damp=0.0)
        sim.vel[:] = 0.0
        sim.omega[:] = 0.0
        sim.angmom[:] = 0.0
        sim.fire[:] = 0.0
        s = self.state
        s["stage"] = "done"
        for k in ("dphi", "dir", "jammed_once", "phi_unjammed", "phi_jammed", "min", "dt_true"):
            s.pop(k, None)  # dt_true: absent from checkpoints of earlier code


def _energy_unit(sim) -> float:
    """Elastic energy of two median spheres overlapping by one radius r, J: Hertz
    ``(8/15) E* sqrt(r / 2) r^(5/2)``, linear ``k_n r^2 / 2``. Energies per particle in this
    unit are about ``(z / 2) (d / r)^(5/2)`` (Hertz) for ``z`` contacts of overlap ``d``."""
    from meltcast.dem.kernels import LAW_HERTZ

    r = float(np.median(sim.srad))
    p = sim.params
    if p.law == LAW_HERTZ:
        return (8.0 / 15.0) * p.e_star * math.sqrt(r / 2) * r**2.5
    return 0.5 * p.kn * r * r


def _phi_cube(sim, mass=None) -> float:
    """Solid fraction of the periodic cube: the bodies' volumes, their true masses ``mass``
    (default ``sim.mass``; :meth:`Protocol.true_masses`) over the density, over L^3."""
    L = sim.container.size[0]
    return float(np.sum(sim.mass if mass is None else mass) / sim.material.density / L**3)


def _network_omega(sim) -> float:
    """Upper estimate of the highest vibration frequency of the contact network, rad/s.

    Each overlapping pair of member spheres is a spring of the contact law's tangent stiffness
    (Hertz ``k_n = 2 E* sqrt(R* d)``, ``k_t = 8 G* sqrt(R* d)``; linear ``k_n``, ``k_t``; the
    tangential one only with friction) acting at a point of each body with the inverse mass
    ``1/m + a^2 / I_min`` (``a`` the arm of the force about the centre of mass: the member's
    offset for the normal force, plus its radius for the tangential one). Gershgorin's theorem
    bounds the largest eigenvalue of the mass-weighted stiffness matrix by the largest row
    sum, here ``max_b sum_c k_c (w_b + w_other)`` over body b's contacts c; velocity Verlet is
    stable below ``dt = 2 / omega_max`` (undamped). 0 without contacts.
    """
    from meltcast.dem.kernels import LAW_HERTZ

    start, nbr = sim._nl[0], sim._nl[1]
    p = sim.params
    ns = sim.srad.size
    i = np.repeat(np.arange(ns), np.diff(start))
    j = np.asarray(nbr)
    if j.size == 0:
        return 0.0
    dx = sim.spos[i] - sim.spos[j]
    for a, (L, per) in enumerate(((p.lx, p.per_x), (p.ly, p.per_y), (p.lz, p.per_z))):
        if per:
            dx[:, a] -= L * np.round(dx[:, a] / L)
    r = sim.srad
    d = r[i] + r[j] - np.sqrt(np.einsum("ij,ij->i", dx, dx))
    touch = d > 0
    if not np.any(touch):
        return 0.0
    i, j, d = i[touch], j[touch], d[touch]
    R = r[i] * r[j] / (r[i] + r[j])
    if p.law == LAW_HERTZ:
        s = np.sqrt(R * d)
        kn, kt = 2.0 * p.e_star * s, 8.0 * p.g_star * s
    else:
        kn = np.full(d.size, p.kn)
        kt = p.kt_ratio * kn
    b = sim.sbody
    rigid = sim.rigid[b] != 0
    i_min = sim.inertia.min(axis=1)[b]
    arm = np.sqrt(np.einsum("ij,ij->i", sim.sarm, sim.sarm))
    w = 1.0 / sim.mass[b] + np.where(rigid, arm**2 / i_min, 0.0)
    lam = kn * (w[i] + w[j])
    if p.mu > 0:
        wt = 1.0 / sim.mass[b] + (arm + r) ** 2 / i_min
        lam = lam + kt * (wt[i] + wt[j])
    nb = sim.n_particles
    row = np.bincount(b[i], lam, nb) + np.bincount(b[j], lam, nb)
    return float(math.sqrt(row.max()))


def _fire_dt_max(sim, cap: float, safety: float) -> float:
    """FIRE's largest time step for the current contacts, s: ``safety * 2 / omega_max``
    (:func:`_network_omega`), at most ``cap`` nominal steps and at least one. Small overlaps
    are soft Hertz springs, so the step can grow as the packing relaxes."""
    om = _network_omega(sim)
    dt = sim.dt
    if om <= 0.0:
        return cap * dt
    return float(min(cap * dt, max(dt, safety * 2.0 / om)))
