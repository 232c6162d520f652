"""DEM packing campaigns over the ternary simplex: fidelity levels, designs, a crash-safe dataset.

The scale problem
-----------------
A literal HMX blend holds ~29,000 fine particles per coarse one (science.md): no desktop DEM run
can hold enough coarse particles for a bulk measurement. A campaign run therefore packs a
**reduced-size-ratio** version of the blend and transfers the result to the true sizes through
the analytic model (a multiscale scheme):

1. Size compression. Every class keeps its mass fraction and PSD *shape*, but sizes are mapped
   ``d -> d_ref (d / d_ref)^c`` with ``0 < c <= 1`` (``d_ref`` the coarse class's d50), i.e. all
   log-size differences, the class medians' ratios and each class's spread ``sigma`` alike, are
   multiplied by ``c``. ``c = 1`` is the real blend.
2. DEM at the reduced sizes: spheres (or each class's clump shape) poured under gravity into a
   periodic box, PSD tails truncated at ``span`` sigma, ``phi_core`` measured away from the floor
   and the free surface (:func:`meltcast.dem.pack.pack`).
3. Transfer: the DEM's departure from de Larrard's CPM at the same reduced sizes is carried over
   to the true sizes, ``Phi_m = CPM(true) + [phi_DEM(c) - CPM(c)]``. The CPM is exact in how
   fractions of sizes combine for ideal spheres; what the DEM adds is what the CPM misses
   (friction, the protocol, shape). ``benchmarks/fidelity.py`` measures how the transferred value
   moves with ``c`` and the particle count, which is the campaign's error bar.

Dataset
-------
One CSV row per DEM run (:data:`FIELDS`): the blend (mass fractions), fidelity settings, seed,
measured and transferred packing fractions, particle count, wall time, code version, status.
Rows are appended one at a time with flush + fsync; a torn last line (a crash mid-write) is
detected on reading and cut off before the next append, so an interrupted campaign resumes and
loses nothing already written. Runs are identified by ``(blend, fidelity, seed)``; a resumed
campaign skips identified runs that already succeeded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from meltcast._version import code_version
from meltcast.errors import MeltcastError
from meltcast.campaign.dataset import Dataset, run_key
from meltcast.materials import HMX_CLASSES, HMX_SURFACE_ENERGY, Blend, ParticleClass

__all__ = ["Fidelity", "FIDELITIES", "reduced_classes", "run_blend", "design", "run_campaign"]

@dataclass(frozen=True)
class Fidelity:
    """How one blend is packed. ``size_exponent`` is ``c`` of the module docstring."""

    name: str
    size_exponent: float = 0.25
    n_particles: int = 2500
    span: float = 2.0
    friction: float = 0.3
    protocol: str = "pour"
    shape: str | None = None  # None: spheres; "classes": each class's clump shape
    clump_max_spheres: int | None = 8
    core_margin: float = 1.5
    lateral_dmax: float = 4.0
    ke_ratio: float = 1e-4
    t_max: float = 1.0
    dt_scale: float = 1.0
    #: adhesion (:class:`meltcast.dem.pack.ContactSettings`): a Bond number at the finest class's
    #: true median size, or a surface energy in J/m^2; None: none. Either is scaled to every
    #: sphere's true size (``size_exponent``).
    bond_number: float | None = None
    surface_energy: float | None = None
    #: rolling resistance coefficient of every contact (:class:`meltcast.dem.pack.ContactSettings`);
    #: 0: none, the campaign's scene
    rolling_friction: float = 0.0
    #: ``tap`` protocol: the USP read schedule (``RunSettings.tap_reads``) and the most taps
    tap_reads: tuple = (10, 500, 1250, 2500)
    max_taps: int = 10_000
    #: contact modulus, Pa; None: pack's default (5 MPa, softened). Scenes of larger size ratios
    #: need a stiffer contact: a coarse sphere landing on fines must not sink past the overlap guard
    youngs_modulus: float | None = None

    def __post_init__(self):
        if not (0.0 < self.size_exponent <= 1.0):
            raise MeltcastError(f"size exponent {self.size_exponent!r} must lie in (0, 1]")
        if int(self.n_particles) != self.n_particles or self.n_particles < 100:
            raise MeltcastError(f"particles per run {self.n_particles!r} must be a whole number >= 100")
        # checked here, before a campaign starts, not in each run (a bad value would fail every run)
        for what, v in (("rolling resistance", self.rolling_friction), ("surface energy", self.surface_energy),
                        ("Bond number", self.bond_number)):
            if v is not None and not (isinstance(v, numbers.Real) and math.isfinite(v) and v >= 0):
                raise MeltcastError(f"{what} {v!r} must be a number >= 0")

    def classes(self, base: Sequence[ParticleClass] = HMX_CLASSES) -> tuple[ParticleClass, ...]:
        return reduced_classes(base, self.size_exponent)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def matches(self, settings: str | dict | None) -> bool:
        """Whether a run recorded with ``settings`` (a row's ``fidelity_settings``, JSON or a
        dict) was made at this level as it is defined now: every field equal, a field the row
        lacks (recorded before the field existed) taken at its default. A row with no readable
        settings matches: nothing says it differs. Used so that a level redefined since (the
        ``fine`` level's contact went from 5 to 50 MPa) is neither taken as done nor trained on."""
        if isinstance(settings, str):
            try:
                settings = json.loads(settings) if settings.strip() else None
            except ValueError:
                settings = None
        if not isinstance(settings, dict):
            return True
        settings = json.loads(json.dumps(settings, default=str))  # tuples as lists, like a stored row
        own = json.loads(json.dumps(self.as_dict()))  # tuples as lists, as a row holds them
        for f in dataclasses.fields(self):
            default = f.default if f.default is not dataclasses.MISSING else None
            if settings.get(f.name, json.loads(json.dumps(default))) != own[f.name]:
                return False
        return True


#: Named levels. ``campaign`` is what the shipped dataset uses (chosen from the fidelity chart).
FIDELITIES = {
    "coarse": Fidelity("coarse", size_exponent=0.15, n_particles=1500),
    "campaign": Fidelity("campaign"),
    # 50 MPa: at the default 5 MPa a coarse sphere landing on fines at c = 0.35 sank past the
    # overlap guard on G-9 (30 % fines), at any time step (docs/validation.md, "Campaign fidelity")
    "fine": Fidelity("fine", size_exponent=0.35, n_particles=6000, youngs_modulus=5e7),
    "campaign-clumps": Fidelity("campaign-clumps", shape="classes"),
    # adhesion at HMX's estimated surface energy, each sphere at its true Bond number (capped
    # where a soft scaled contact cannot hold it; see meltcast.dem.pack.adhesion)
    "campaign-adhesive": Fidelity("campaign-adhesive", surface_energy=HMX_SURFACE_ENERGY),
    # a few seconds a run: for smoke tests of the pipeline, not for data
    "smoke": Fidelity("smoke", size_exponent=0.15, n_particles=300, lateral_dmax=3.0),
}


def is_stale(row: dict) -> bool:
    """Whether a dataset ``row`` was made at a named level of :data:`FIDELITIES` whose definition
    has changed since (its recorded ``fidelity_settings`` differ, :meth:`Fidelity.matches`): such
    a run is neither done nor trained on. Rows of other level names are never stale."""
    fid = FIDELITIES.get(row.get("fidelity"))
    return fid is not None and not fid.matches(row.get("fidelity_settings"))


def reduced_classes(classes: Sequence[ParticleClass], c: float) -> tuple[ParticleClass, ...]:
    """The classes with every log-size difference multiplied by ``c`` about the first (coarse)
    class's d50: ``d50 -> d_ref (d50 / d_ref)^c`` and ``sigma -> c sigma``."""
    ref = classes[0].d50_um
    return tuple(dataclasses.replace(k, d50_um=ref * (k.d50_um / ref) ** c, sigma=k.sigma * c,
                                     psd=None if k.psd is None else k.psd.scaled(ref, c),
                                     source=f"{k.source} [sizes compressed, c = {c:g}]".strip())
                 for k in classes)


def run_blend(fractions: Sequence[float], fidelity: Fidelity, seed: int, threads: int = 1,
              version: str | None = None, classes: Sequence[ParticleClass] | None = None,
              checkpoint: str | None = None, resume_any_code: bool = False, peek: bool = False) -> dict:
    """Pack one blend (mass fractions in class order: the HMX classes, or ``classes``, a materials
    file's) at a fidelity level; a dataset row keyed by the class names. ``version``: the code
    version to record (the driver's, at launch; default this process's). Rows of other classes
    than the HMX ones record the classes' fingerprint in their ``classes`` column.
    ``checkpoint``: a file that keeps the run's state (:func:`meltcast.dem.pack.pack`), so that
    a run killed after hours resumes where it was, to the same result. ``resume_any_code``: resume
    a checkpoint that other DEM sources wrote (the row's ``version`` then lists every code that ran
    it, joined by ``+``, oldest first). ``peek``: the row of the state ``checkpoint`` holds now, not
    stepped (:func:`meltcast.dem.pack.run_pack`); it has a ``peek`` entry and is not for a dataset."""
    from meltcast.dem import pack as P
    from meltcast.models import CPMModel

    if threads:
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
        try:  # a run in the caller's own process must not change its thread count
            return run_blend(fractions, fidelity, seed, 0, version, classes, checkpoint, resume_any_code, peek)
        finally:
            numba.set_num_threads(before)
    x = np.asarray(fractions, dtype=float)
    true = HMX_CLASSES if classes is None else tuple(classes)
    cls = fidelity.classes(true)
    blend = Blend(x, classes=cls)
    t0 = time.perf_counter()
    r = P.pack(blend=blend, n_particles=fidelity.n_particles, friction=fidelity.friction,
               protocol=fidelity.protocol, seed=seed, span=fidelity.span, t_max=fidelity.t_max,
               core_margin=fidelity.core_margin, ke_ratio=fidelity.ke_ratio, shape=fidelity.shape,
               clump_max_spheres=fidelity.clump_max_spheres, lateral_min_dmax=fidelity.lateral_dmax,
               dt_scale=fidelity.dt_scale, size_exponent=fidelity.size_exponent,
               bond_number=fidelity.bond_number, surface_energy=fidelity.surface_energy,
               rolling_friction=fidelity.rolling_friction, tap_reads=tuple(fidelity.tap_reads),
               max_taps=fidelity.max_taps,
               **({} if fidelity.youngs_modulus is None else {"youngs_modulus": fidelity.youngs_modulus}),
               threads=P.current_threads(),  # pack's own default is 1
               checkpoint=checkpoint, resume_any_code=resume_any_code, peek=peek)
    wall = time.perf_counter() - t0
    if not math.isfinite(r.phi_core) and not peek:  # a peek at a bed still forming may have no core yet
        raise MeltcastError(f"blend {x.round(4).tolist()}: the packed bed is too shallow for a core "
                            f"measurement (use more particles than {fidelity.n_particles})")
    cpm_red = float(CPMModel(classes=cls).predict(x[None, :])[0])
    cpm_true = float(CPMModel(classes=true).predict(x[None, :])[0])
    reduced = [{"name": k.name, "d50_um": k.d50_um, "sigma": k.sigma, "log_base": k.log_base, "shape": k.shape}
               for k in cls]
    if true != HMX_CLASSES:
        from meltcast.materials_file import materials_fingerprint

        recorded = json.dumps({"materials": materials_fingerprint(true), "reduced": reduced})
    else:
        recorded = json.dumps(reduced)
    return {**{k.name: float(v) for k, v in zip(true, x)}, "fidelity": fidelity.name,
            "fidelity_settings": json.dumps(fidelity.as_dict(), sort_keys=True),
            "classes": recorded,
            "seed": int(seed), "phi_core": r.phi_core, "phi_bulk": r.phi_bulk,
            "cpm_reduced": cpm_red, "cpm_true": cpm_true, "phi_m": cpm_true + float(r.phi_core) - cpm_red,
            "n_particles": r.n_particles, "n_steps": r.n_steps, "wall_s": wall,
            "threads": r.settings.get("threads"), "version": _lineage(r.checkpoint) or version or code_version(),
            "status": "ok", "error": "", **({"peek": r.settings["peek"]} if peek else {})}


def _lineage(ck: dict) -> str | None:
    """``v1+v2``: the codes that ran a run resumed across DEM sources (None: one code ran it)."""
    codes = (ck or {}).get("lineage") or []
    if len(codes) < 2:
        return None
    return "+".join(f"{c.get('version')}[dem {c.get('dem_sha256')}]" for c in codes)


def design(n_space: int = 28, seed: int = 0, *, references: bool = True, k: int = 3) -> np.ndarray:
    """Blends of a campaign of ``k`` classes: the corners, the midpoint and thirds of every edge,
    the centroid, the nine reference blends (the study's three classes only), and ``n_space``
    space-filling interior points (scrambled Sobol points mapped uniformly onto the simplex,
    :class:`SimplexMap`)."""
    from scipy.stats import qmc

    from meltcast.simplex import SimplexMap

    pts = [np.eye(k)[i] for i in range(k)]
    for i in range(k):
        for j in range(i + 1, k):
            for t in (1 / 3, 0.5, 2 / 3):
                p = np.zeros(k)
                p[i], p[j] = t, 1 - t
                pts.append(p)
    pts.append(np.full(k, 1 / k))
    if references and k == 3:
        pts += [b.mass_fractions for b in Blend.references()]
    if n_space > 0:
        m = int(math.ceil(math.log2(max(n_space, 2))))
        u = qmc.Sobol(k - 1, scramble=True, seed=seed).random_base2(m)[:n_space]
        smap = SimplexMap(names=tuple(f"c{i}" for i in range(k)))
        pts += list(smap.map(u))
    X = np.array(pts)
    X = np.where(np.abs(X) < 1e-12, 0.0, X)
    X = X / X.sum(axis=1, keepdims=True)
    _, idx = np.unique(np.round(X, 6), axis=0, return_index=True)
    return X[np.sort(idx)]


def checkpoint_path(folder, fractions: Sequence[float], fidelity: str, seed: int) -> Path:
    """The checkpoint file of one campaign run in ``folder``: named by fidelity, blend and seed."""
    blend = "-".join(f"{v:.4f}" for v in np.asarray(fractions, float))
    return Path(folder) / f"{fidelity}_{blend}_s{int(seed)}.npz"


def run_campaign(dataset: Dataset, blends: Iterable[Sequence[float]], seeds: Sequence[int],
                 fidelity: Fidelity, executor, *, quiet: bool = True, threads_per_run: int = 1,
                 classes: Sequence[ParticleClass] | None = None, checkpoint_dir=None,
                 resume_any_code: bool = False) -> dict:
    """Run every (blend, seed) not yet in ``dataset`` through ``executor``; rows are appended as
    runs finish (failures too, with the reason). ``classes``: a materials file's (default the
    study's HMX). ``checkpoint_dir``: a folder (shared by the workers) where each run keeps its
    state (:func:`checkpoint_path`), so that a campaign of runs of hours loses at most a few
    minutes of each when it is killed; delete the folder to run afresh. ``resume_any_code``: see
    :func:`run_blend`. Returns counts."""
    from meltcast.campaign.executor import drive

    done = dataset.done(exclude=is_stale)
    stale = sum(1 for r in dataset.rows() if r["status"] == "ok" and r["fidelity"] == fidelity.name and is_stale(r))
    if checkpoint_dir is not None:  # before any run: a folder that cannot be made is refused now
        from meltcast.paths import writable_dir

        writable_dir(checkpoint_dir, "checkpoint folder")
    version = code_version()  # recorded for every run: the code this campaign was launched with
    tasks = []
    for x in blends:
        x = np.asarray(x, float)
        for s in seeds:
            k = run_key(x, fidelity.name, s)
            if k not in done:
                ck = None if checkpoint_dir is None else str(checkpoint_path(checkpoint_dir, x, fidelity.name, s))
                tasks.append((k, run_blend, (x.tolist(), fidelity, int(s), threads_per_run, version,
                                             None if classes is None else tuple(classes), ck,
                                             bool(resume_any_code))))
    names = [c.name for c in (HMX_CLASSES if classes is None else classes)]

    def failed(key, err):
        return {**dict(zip(names, key[:-2])), "fidelity": key[-2], "seed": key[-1],
                "status": "failed", "error": err, "version": version,
                "fidelity_settings": json.dumps(fidelity.as_dict(), sort_keys=True)}

    n_ok, n_fail = drive(executor, tasks, dataset.append, failed, f"campaign {fidelity.name}", quiet=quiet)
    return {"submitted": len(tasks), "ok": n_ok, "failed": n_fail, "skipped": len(done), "stale": stale}
