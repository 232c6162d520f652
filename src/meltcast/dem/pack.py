"""Packing runs: scenes, the pour / tap / compress protocols, and the measured packing fraction.

:func:`pack` is the public entry point (also behind ``meltcast pack``). It draws particles from
a monodisperse size or a blend of particle classes, inserts them as a random loose assembly,
runs a protocol, and measures the packing fraction exactly (solid volume of spheres cut by the
measurement region's planes and cylinders, :mod:`meltcast.dem.measure`).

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
of the highest sphere top. In a fully periodic cube both equal the total solid fraction.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meltcast import progress
from meltcast._version import code_version
from meltcast.errors import MeltcastError
from meltcast.materials import HMX_CLASSES, Blend
from meltcast.dem.engine import G_EARTH, Container, Material, Simulation, UnstableSimulationError

__all__ = ["pack", "PackResult", "PROTOCOLS", "CONTAINERS"]

PROTOCOLS = ("pour", "tap", "compress")
CONTAINERS = ("periodic", "box", "cylinder")
SAVE_FORMATS = (".npz", ".vtk", ".xyz")


def check_save_path(path) -> Path:
    """The path as a Path if :meth:`PackResult.save` can write it; else a one-line error."""
    p = Path(path)
    if p.suffix.lower() not in SAVE_FORMATS:
        raise MeltcastError(f"cannot save to {str(p)!r}: use a .npz, .vtk or .xyz file name")
    return p


@dataclass
class PackResult:
    """Outcome of one packing run (SI units; phi are solid volume fractions)."""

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

    def to_dict(self, with_particles: bool = False) -> dict:
        d = {"phi_core": self.phi_core, "phi_bulk": self.phi_bulk, "n_particles": self.n_particles,
             "n_steps": self.n_steps, "dt": self.dt, "wall_s": self.wall_s,
             "psteps_per_s": self.psteps_per_s, "protocol": self.protocol, "seed": self.seed,
             "z_surf": self.z_surf, "n_taps": self.n_taps,
             "profile": {"z": self.profile_z.tolist(), "phi": self.profile_phi.tolist()},
             "history": self.history, "settings": self.settings, "version": self.version}
        if with_particles:
            d["positions"] = self.positions.tolist()
            d["radii"] = self.radii.tolist()
        return d

    def save(self, path) -> Path:
        """Write particles to ``.npz`` (all data), ``.vtk`` (ParaView) or ``.xyz`` (OVITO)."""
        p = check_save_path(path)
        ext = p.suffix.lower()
        if ext == ".npz":
            import json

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
        return p


def _z_surface(pos, rad, container: Container, d_max: float) -> float:
    """Mean over lateral cells (about 2 d_max wide) of the highest sphere top."""
    top = pos[:, 2] + rad
    if container.kind == "cylinder":
        R = container.size[0] / 2
        lo = np.array([-R, -R])
        span = np.array([2 * R, 2 * R])
    else:
        lo = np.zeros(2)
        span = np.array(container.size[:2], dtype=float)
    nc = np.maximum(1, (span // (2 * d_max)).astype(int))
    ij = np.clip(((pos[:, :2] - lo) / span * nc).astype(int), 0, nc - 1)
    cell = ij[:, 0] * nc[1] + ij[:, 1]
    best = np.full(nc[0] * nc[1], -np.inf)
    np.maximum.at(best, cell, top)
    return float(np.mean(best[np.isfinite(best)]))


def measure(pos, rad, container: Container, *, margin: float = 3.0, n_bins: int | None = None):
    """(phi_core, phi_bulk, z_surf, profile_z, profile_phi) of a packing (exact volumes)."""
    from meltcast.dem import measure as M

    d_max = 2.0 * float(rad.max())
    vol = (4.0 / 3.0) * math.pi * rad**3
    if container.kind == "cube":
        L = container.size[0]
        phi = float(vol.sum() / L**3)
        edges = np.linspace(0, L, (n_bins or max(4, int(L / (d_max / 2)))) + 1)
        wrapped = pos.copy()
        wrapped[:, 2] %= L
        prof = M.height_profile(wrapped, rad, edges, L * L)
        return phi, phi, L, 0.5 * (edges[1:] + edges[:-1]), prof
    z_surf = _z_surface(pos, rad, container, d_max)
    z_lo, z_hi = margin * d_max, z_surf - margin * d_max
    A = container.cross_section
    if z_hi <= z_lo:
        phi_core = float("nan")
    elif container.kind == "periodic":
        phi_core = M.slab_volume(pos, rad, z_lo, z_hi) / (A * (z_hi - z_lo))
    elif container.kind == "box":
        Lx, Ly = container.size
        m = margin * d_max
        if Lx <= 2 * m or Ly <= 2 * m:
            phi_core = float("nan")
        else:
            lo, hi = np.array([m, m, z_lo]), np.array([Lx - m, Ly - m, z_hi])
            phi_core = M.box_volume(pos, rad, lo, hi) / float(np.prod(hi - lo))
    else:
        Rc = container.size[0] / 2 - margin * d_max
        if Rc <= 0:
            phi_core = float("nan")
        else:
            phi_core = M.cylinder_volume(pos, rad, Rc, z_lo, z_hi) / (math.pi * Rc**2 * (z_hi - z_lo))
    phi_bulk = float(vol.sum() / (A * z_surf))
    nb = n_bins or max(4, int(z_surf / (d_max / 2)))
    edges = np.linspace(0.0, z_surf, nb + 1)
    prof = M.height_profile(pos, rad, edges, A)
    return float(phi_core), phi_bulk, z_surf, 0.5 * (edges[1:] + edges[:-1]), prof


def _draw(mono_mm, blend, n_particles, rng, span, d_min_um):
    from meltcast.dem.insert import sample_diameters

    if mono_mm is not None:
        if not (math.isfinite(mono_mm) and mono_mm > 0):
            raise MeltcastError(f"--mono diameter {mono_mm!r} mm must be > 0")
        d = np.full(n_particles, mono_mm * 1e-3)
        return d, np.zeros(n_particles, np.int64), {"mono_mm": mono_mm}
    if isinstance(blend, str):
        blend = Blend.parse(blend)
    draw = sample_diameters(blend.classes, blend.volume_fractions, n_particles, rng, span=span, d_min_um=d_min_um)
    info = {"blend": blend.as_dict(), "volume_fractions_realised": list(map(float, draw.volume_fractions_realised)),
            "n_per_class": list(map(int, draw.n_per_class)), "truncation": draw.truncation}
    return np.asarray(draw.diameters, float), np.asarray(draw.class_index, np.int64), info


def clump_template(spec: str, *, rho: float = 0.3, theta: float = 160.0, max_spheres: int | None = None,
                   method: str = "medial"):
    """ClumpTemplate at unit equivalent diameter for a shape spec (cached per settings)."""
    return _clump_template(spec, float(rho), float(theta), max_spheres, method)


@functools.lru_cache(maxsize=32)
def _clump_template(spec, rho, theta, max_spheres, method):
    from meltcast.geometry import clumps, shapes

    mesh = shapes.shape_from_spec(spec)
    if method == "medial":
        return clumps.medial_axis_clump(mesh, rho=rho, theta=theta, max_spheres=max_spheres)
    if method == "greedy":
        return clumps.greedy_inscribed_clump(mesh, n_spheres=max_spheres or 100, rho=rho)
    raise MeltcastError(f"unknown clump method {method!r}; expected medial or greedy")


def _body_shapes(diam, cls_idx, shape, classes, rho, theta, max_spheres):
    """One BodyShape per particle: plain spheres, or clumps scaled to each equivalent diameter."""
    from meltcast.dem.engine import BodyShape

    specs = ([c.shape for c in classes] if shape == "classes" else None)
    shapes_out, info, union = [], {}, []
    for d, k in zip(diam, cls_idx):
        spec = specs[k] if specs is not None else shape
        if spec in (None, "sphere"):
            shapes_out.append(BodyShape.sphere(0.5 * float(d)))
            union.append(1.0)
            continue
        t = clump_template(spec, rho=rho, theta=theta, max_spheres=max_spheres)
        info.setdefault(spec, {"n_spheres": t.n_spheres, **{k2: t.metrics.get(k2) for k2 in
                                ("volume_ratio", "rms_deviation", "hausdorff")}})
        sc = float(d) / t.d_eq
        shapes_out.append(BodyShape(t.centres * sc, t.radii * sc, t.volume * sc**3,
                                    tuple(np.asarray(t.inertia) * sc**5)))
        union.append(float(t.metrics.get("volume_ratio", 1.0)))
    return shapes_out, info, np.array(union)


def _random_quaternions(n, rng):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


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


def pack(*, mono_mm: float | None = None, blend: Blend | str | None = None, n_particles: int = 2000,
         friction: float = 0.5, restitution: float = 0.5, rolling_friction: float = 0.0,
         wall_friction: float | None = None, youngs_modulus: float = 5e6, poisson: float = 0.3,
         density: float | None = None, law: str = "hertz", protocol: str = "pour",
         container: str = "periodic", container_diameter_mm: float | None = None,
         lateral_mm: float | None = None, seed: int = 0, dt_scale: float = 1.0,
         phi_init: float = 0.25, ke_ratio: float = 1e-5, t_min: float = 0.05, t_max: float = 5.0,
         max_steps: int = 5_000_000, span: float = 2.5, d_min_um: float | None = None,
         tap_intensity: float = 2.0, tap_frequency: float = 30.0, tap_tol: float = 0.002,
         tap_window: int = 3, max_taps: int = 30, jam_overlap: float = 1e-3,
         core_margin: float = 3.0, max_overlap: float = 0.25, shape: str | None = None,
         clump_rho: float = 0.3, clump_theta: float = 160.0, clump_max_spheres: int | None = None,
         lateral_min_dmax: float = 8.0, quiet: bool = True) -> PackResult:
    """Run one DEM packing and measure it. See the module docstring for the protocols.

    Parameters (all keyword)
    ------------------------
    mono_mm : float
        Monodisperse spheres of this diameter (mm); or ``blend`` (a :class:`Blend` or text such as
        ``"50:30:20"``) to draw from the HMX classes' PSDs, truncated at ``span`` sigma (and
        below ``d_min_um``), the truncation recorded in ``settings``.
    n_particles : int
    friction, restitution, rolling_friction, wall_friction, youngs_modulus, poisson, density, law
        Contact material (:class:`~meltcast.dem.engine.Material`); density defaults to HMX's.
    protocol : {"pour", "tap", "compress"}
    container : {"periodic", "box", "cylinder"}
        ``compress`` always uses a fully periodic cube.
    container_diameter_mm, lateral_mm : float
        Cylinder diameter, or the lateral size of a periodic/box container (default: automatic,
        the settled bed about 1.5 times as tall as wide, at least ``lateral_min_dmax`` (8)
        largest diameters; fewer make a taller bed of the same particles).
    seed : int
        Seeds the particle draw and the insertion; the same seed gives the same result.
    dt_scale : float
        Multiplies the stable time step (0.2 Rayleigh times of the smallest sphere).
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
    if protocol not in PROTOCOLS:
        raise MeltcastError(f"unknown protocol {protocol!r}; expected pour, tap or compress")
    if container not in CONTAINERS:
        raise MeltcastError(f"unknown container {container!r}; expected periodic, box or cylinder")
    if protocol == "compress" and shape not in (None, "sphere"):
        raise MeltcastError("the compress protocol packs spheres only; use pour or tap for clumps")
    if (mono_mm is None) == (blend is None):
        raise MeltcastError("give exactly one of --mono D_MM or --blend S3:S2:S1")
    if int(n_particles) != n_particles or n_particles < 2:
        raise MeltcastError(f"n_particles {n_particles!r} must be a whole number >= 2")
    if not (0.01 <= phi_init <= 0.5):
        raise MeltcastError(f"initial solid fraction {phi_init!r} must lie in [0.01, 0.5]")
    rng = np.random.default_rng(seed)
    diam, cls_idx, draw_info = _draw(mono_mm, blend, int(n_particles), rng, span, d_min_um)
    if density is None:
        density = HMX_CLASSES[0].density
    mat = Material(density=density, youngs_modulus=youngs_modulus, poisson=poisson,
                   restitution=restitution, friction=friction, rolling_friction=rolling_friction,
                   wall_friction=wall_friction, law=law)
    from meltcast.dem.insert import insert_random

    bshapes = None
    d_ins = diam  # what insertion keeps apart: spheres, or clumps' bounding spheres
    if shape not in (None, "sphere"):
        classes = blend.classes if isinstance(blend, Blend) else (Blend.parse(blend).classes if blend else ())
        bshapes, draw_info["clumps"], union_ratio = _body_shapes(diam, cls_idx, shape, classes, clump_rho,
                                                                 clump_theta, clump_max_spheres)
        draw_info["shape"] = shape
        d_ins = np.array([2.0 * b.bounding_radius for b in bshapes])
    if protocol == "compress":
        # a random loose gas at phi_init in the final cube; inflation brings it to jamming
        vol = float(np.sum(math.pi / 6 * diam**3))
        L = (vol / phi_init) ** (1 / 3)
        cont = Container("cube", (L,))
        pos, _ = insert_random(d_ins, {"kind": "periodic", "size": (L, L)}, rng,
                               height=max(L, 2.0 * float(d_ins.max())))
        radii = 0.5 * diam
        gravity = 0.0
    else:
        if container == "cylinder":
            D = (container_diameter_mm * 1e-3 if container_diameter_mm
                 else _auto_lateral(d_ins, "cylinder", min_dmax=lateral_min_dmax))
            if not D > 2 * d_ins.max():
                raise MeltcastError(f"cylinder diameter {D * 1e3:g} mm is not larger than two particle diameters")
            cont = Container("cylinder", (D,))
            spec = {"kind": "cylinder", "size": D}
        else:
            L = lateral_mm * 1e-3 if lateral_mm else _auto_lateral(d_ins, container, min_dmax=lateral_min_dmax)
            cont = Container(container, (L, L))
            spec = {"kind": container, "size": (L, L)}
        # cloud height for phi_init, but at least two largest diameters (few particles in a wide
        # container would otherwise give a cloud thinner than one particle)
        vol = float(np.sum(math.pi / 6 * d_ins**3))
        height = max(vol / (cont.cross_section * phi_init), 2.0 * float(d_ins.max()))
        pos, _ = insert_random(d_ins, spec, rng, height=height)
        radii = 0.5 * diam
        gravity = G_EARTH
    if bshapes is None:
        sim = Simulation.from_spheres(pos, radii, mat, cont, dt_scale=dt_scale, gravity=gravity,
                                      max_overlap=max_overlap, spatial_sort=True)
    else:
        quat = _random_quaternions(diam.size, rng)
        sim = Simulation.from_bodies(pos, quat, bshapes, mat, cont, dt_scale=dt_scale, gravity=gravity,
                                     max_overlap=max_overlap, spatial_sort=True)
    cls_idx = cls_idx[sim.order]
    history: list = []
    n_taps = 0
    with progress.bar(None, f"{protocol} {radii.size} particles", quiet=quiet, unit="steps") as pb:
        if protocol == "compress":
            _compress(sim, pb, jam_overlap=jam_overlap, max_steps=max_steps, history=history)
        else:
            _pour(sim, pb, ke_ratio=ke_ratio, t_min=t_min, t_max=t_max, max_steps=max_steps, history=history)
            if protocol == "tap":
                n_taps = _tap(sim, pb, cont, intensity=tap_intensity, frequency=tap_frequency,
                              tol=tap_tol, window=tap_window, max_taps=max_taps, ke_ratio=ke_ratio,
                              max_steps=max_steps, history=history, margin=core_margin)
    pos_out = sim.pos.copy()
    rad_out = _body_radii(sim)
    if bshapes is not None:
        # The DEM packs the sphere union, so phi counts the union's volume (the true shape's
        # times the template's volume ratio); phi of the true shapes is recorded beside it.
        true = measure(pos_out, rad_out, cont, margin=core_margin)
        draw_info["phi_true_shape"] = {"phi_core": true[0], "phi_bulk": true[1],
                                       "note": "true-shape volume at the packed positions: "
                                               "overestimates phi where clumps undershoot the shape"}
        rad_out = rad_out * np.cbrt(union_ratio[sim.order])
        draw_info["phi_counts"] = "sphere-union volume of each clump"
    phi_core, phi_bulk, z_surf, pz, pphi = measure(pos_out, rad_out, cont, margin=core_margin)
    wall = sim.wall_s
    settings = {"protocol": protocol, "container": container if protocol != "compress" else "cube",
                "container_size_mm": [s * 1e3 for s in cont.size], "n_particles": int(radii.size),
                "phi_init": phi_init, "ke_ratio": ke_ratio, "t_min": t_min, "t_max": t_max,
                "max_steps": max_steps, "dt_scale": dt_scale, "core_margin_dmax": core_margin,
                "threads": _threads(), **draw_info, **sim.settings()}
    if protocol == "tap":
        settings.update(tap_intensity_g=tap_intensity, tap_frequency_hz=tap_frequency, tap_tol=tap_tol)
    if protocol == "compress":
        settings.update(jam_overlap=jam_overlap)
    return PackResult(
        phi_core=phi_core, phi_bulk=phi_bulk, profile_z=pz, profile_phi=pphi,
        n_particles=int(radii.size), n_steps=sim.steps, dt=sim.dt, wall_s=wall,
        psteps_per_s=radii.size * sim.steps / wall if wall > 0 else float("nan"),
        protocol=protocol, seed=seed, settings=settings, positions=pos_out, radii=rad_out,
        class_index=cls_idx, z_surf=z_surf, n_taps=n_taps, history=history, version=code_version())


def _threads() -> int:
    import numba

    return int(numba.get_num_threads())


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
    phis = [measure(sim.pos, rad, cont, margin=margin)[0]]
    n = 0
    for n in range(1, max_taps + 1):
        sim.set_vibration(amp, frequency)  # one whole cycle: the walls end at rest position
        sim.run(cycle)
        sim.set_vibration(0.0, frequency)
        pb.advance(cycle)
        _pour(sim, pb, ke_ratio=ke_ratio, t_min=0.01, t_max=0.5, max_steps=max_steps, history=[])
        phis.append(measure(sim.pos, rad, cont, margin=margin)[0])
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
    from meltcast.dem import kernels as K

    sim.prm[K.P_DAMP] = 1.0 / (50.0 * sim.dt)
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
    sim.prm[K.P_DAMP] = 0.0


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
