"""A user's materials as data: a TOML file of the matrix and 2-5 particle classes.

Read with the standard library's :mod:`tomllib`. Every command takes it as ``--materials FILE``
and the API as :func:`load_materials`; the study's HMX/DNAN is the shipped default file
(``hmx_dnan.toml`` in the shipped data, :func:`default_materials`), which gives exactly
:data:`meltcast.materials.HMX_CLASSES` and :data:`meltcast.materials.DNAN`.

Format (units: densities kg/m^3, sizes micrometres, surface energy J/m^2)::

    [matrix]
    name = "DNAN"
    density = 1340            # the melt at the casting temperature
    [[class]]                 # 2 to 5 of these, coarsest first (the blend order)
    name = "S-3"
    density = 1905
    shape = "ellipsoid:1.25:1:1"   # sphere | cube | polyhedron | ellipsoid:A:B:C | path to STL/OBJ/PLY
    d50_um = 999              # a lognormal by volume median and spread ...
    sigma = 0.143
    log_base = 10             # the base sigma is in (default 10)
    [[class]]
    name = "fine"
    density = 1905
    psd = "fine_psd.csv"      # ... or a measured distribution (path relative to this file)
    surface_energy = 0.05     # optional

Optional per class: ``role`` (default by position: coarse, medium, fine; 4-5 classes
``class-1`` ... ), ``phi_mono`` (the packing fraction of the monosized shape that the analytic
models use; default 0.64 for spheres, random close packing, Scott & Kilgour 1969, and 0.60 for
any other shape, an assumption to replace with a measured value), ``mu`` and ``source`` (for
the record); optional for the matrix: ``viscosity`` (Pa s), ``temperature_c``, ``source``.

Measured size distributions (laser-diffraction exports): a CSV with a header naming the size
column ``size_um`` and one of ``volume_percent`` (differential: the percent of the volume in the
bin that ends at this size, i.e. between the previous row's size and this one; the first row
starts the first bin, so its value must be 0) or ``cumulative_percent`` (the percent of the
volume finer than this size). Sizes strictly increasing, positive; the percentages must total
100 within +-2 (then renormalised). The distribution is used as given (no lognormal is fitted):
by the CPM and Farr-Groot on geometric bins over its support
(:meth:`~meltcast.materials.MeasuredPSD.size_bins`) and by the DEM's size draws
(:func:`meltcast.dem.insert.sample_diameters`).

Every problem ends in one :class:`MaterialsError` line naming the file, the key and the problem.

A **fingerprint** (:func:`materials_fingerprint`) hashes what the physics sees: each class's
name, role, density, shape (and a shape file's content), size distribution, phi_mono and
surface energy, and the matrix's density. Fitted models record it and refuse other materials.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

from meltcast.errors import DataError
from meltcast.materials import DNAN, HMX_CLASSES, Matrix, MeasuredPSD, ParticleClass

__all__ = ["Materials", "MaterialsError", "load_materials", "default_materials", "read_psd_csv",
           "materials_fingerprint", "classes_record", "classes_from_record", "DEFAULT_MATERIALS_FILE",
           "MIN_CLASSES", "MAX_CLASSES"]

DEFAULT_MATERIALS_FILE = "hmx_dnan.toml"
MIN_CLASSES, MAX_CLASSES = 2, 5
#: Tolerance on the total of a measured PSD, percent.
PSD_TOTAL_TOLERANCE = 2.0
_ROLES = {2: ("coarse", "fine"), 3: ("coarse", "medium", "fine")}
_SHAPE_WORDS = ("sphere", "cube", "polyhedron")


class MaterialsError(DataError):
    """A materials or size-distribution file that cannot be used (one line: file, key, problem)."""


@dataclass(frozen=True)
class Materials:
    """The matrix and the particle classes (blend order) of one materials file."""

    matrix: Matrix
    classes: tuple[ParticleClass, ...]
    path: str | None = None

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @cached_property
    def fingerprint(self) -> str:
        """Of the whole file (classes and matrix density): what a study records."""
        return materials_fingerprint(self.classes, self.matrix)

    @cached_property
    def classes_fingerprint(self) -> str:
        """Of the classes alone: what a fitted Phi_m model records and is checked against."""
        return materials_fingerprint(self.classes)

    @property
    def is_default(self) -> bool:
        return self.fingerprint == default_materials().fingerprint

    def to_dict(self) -> dict:
        """What a study records: the file, its fingerprint and the classes in plain numbers."""
        return {"path": self.path, "fingerprint": self.fingerprint, "classes_fingerprint": self.classes_fingerprint,
                "matrix": {"name": self.matrix.name, "density": self.matrix.density},
                "classes": [_class_record(c) for c in self.classes]}

    @classmethod
    def from_dict(cls, d: dict) -> "Materials":
        """The materials a study recorded (:meth:`to_dict`), rebuilt without the original files."""
        m = d["matrix"]
        return cls(Matrix(m["name"], density=m["density"]), _classes_from_records(d["classes"]), d.get("path"))


def _classes_from_records(records) -> tuple[ParticleClass, ...]:
    """The classes of :func:`_class_record` records, rebuilt without the original files."""
    out = []
    for r in records:
        psd = MeasuredPSD(tuple(r["psd"]["edges_um"]), tuple(r["psd"]["fractions"])) if r.get("psd") else None
        out.append(ParticleClass(r["name"], r["role"], d50_um=r["d50_um"], sigma=r["sigma"], log_base=r["log_base"],
                                 density=r["density"], shape=r["shape"], phi_mono=r["phi_mono"], psd=psd,
                                 surface_energy=r.get("surface_energy")))
    return tuple(out)


def classes_record(classes) -> dict:
    """What a fitted model's file says about the classes it was fitted on: their names, their
    fingerprint and their full records (:func:`classes_from_record` reads it back)."""
    return {"classes": [c.name for c in classes], "materials_fingerprint": materials_fingerprint(classes),
            "class_records": [_class_record(c) for c in classes]}


def classes_from_record(d: dict, what: str) -> tuple[tuple[ParticleClass, ...], str]:
    """``(classes, fingerprint)`` of a saved model's :func:`classes_record` fields. Files written
    before fingerprints were recorded hold the study's HMX classes, whose names must match;
    ``what`` names the file's kind in that message."""
    hmx = materials_fingerprint(HMX_CLASSES)
    fp = d.get("materials_fingerprint") or hmx
    if fp != hmx:  # fitted for a user's materials: their classes are in the file
        return _classes_from_records(d["class_records"]), fp
    names = [c.name for c in HMX_CLASSES]
    if d.get("classes") != names:
        raise DataError(f"{what} classes {d.get('classes')} do not match {names}")
    return HMX_CLASSES, fp


def _class_record(c: ParticleClass) -> dict:
    d = {"name": c.name, "role": c.role, "density": c.density, "shape": c.shape, "phi_mono": c.phi_mono,
         "d50_um": round(c.d50_um, 9), "sigma": round(c.sigma, 9), "log_base": c.log_base,
         "surface_energy": c.surface_energy}
    if c.psd is not None:
        d["psd"] = {"edges_um": [round(v, 9) for v in c.psd.edges_um],
                    "fractions": [round(v, 12) for v in c.psd.fractions]}
    return d


def materials_fingerprint(classes, matrix: Matrix | None = None) -> str:
    """12 hex digits of SHA-256 over the physics of the classes and, if given, the matrix's density
    (module docstring); a shape given as a file contributes the file's bytes. Fitted Phi_m models
    record the classes' fingerprint (``matrix=None``: Phi_m does not depend on the matrix); a
    study records the whole file's."""
    recs = []
    for c in classes:
        r = _class_record(c)
        p = Path(c.shape)
        if c.shape.strip().lower().split(":")[0] not in _SHAPE_WORDS + ("ellipsoid",) and p.is_file():
            r["shape"] = {"file": p.name, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        recs.append(r)
    doc = {"classes": recs}
    if matrix is not None:
        doc["matrix_density"] = float(matrix.density)
    blob = json.dumps(doc, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def read_psd_csv(path: str | Path, where: str = "") -> MeasuredPSD:
    """A :class:`~meltcast.materials.MeasuredPSD` from a laser-diffraction CSV (module
    docstring). ``where`` prefixes the messages (the materials file and key that named it)."""
    path = Path(path)
    pre = f"{where}: " if where else ""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise MaterialsError(f"{pre}cannot read size distribution {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise MaterialsError(f"{pre}{path} is not a text CSV") from None
    rows = [r for r in rows if r and any(x.strip() for x in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise MaterialsError(f"{pre}{path} is empty")
    head = [h.strip().lower() for h in rows[0]]
    if "size_um" not in head or not ({"volume_percent", "cumulative_percent"} & set(head)):
        raise MaterialsError(f"{pre}{path}: header {rows[0]} must name size_um and volume_percent or "
                             f"cumulative_percent")
    kind = "volume_percent" if "volume_percent" in head else "cumulative_percent"
    i_s, i_v = head.index("size_um"), head.index(kind)
    sizes, vals = [], []
    for n, r in enumerate(rows[1:], start=2):
        try:
            s, v = float(r[i_s]), float(r[i_v])
        except (ValueError, IndexError):
            raise MaterialsError(f"{pre}{path} line {n}: {r} is not two numbers (size_um, {kind})") from None
        if not (math.isfinite(s) and s > 0):
            raise MaterialsError(f"{pre}{path} line {n}: size_um {s:g} must be > 0")
        if not (math.isfinite(v) and v >= 0):
            raise MaterialsError(f"{pre}{path} line {n}: {kind} {v:g} must be >= 0")
        if sizes and s <= sizes[-1]:
            raise MaterialsError(f"{pre}{path} line {n}: size_um {s:g} must be above the previous {sizes[-1]:g} "
                                 f"(sizes strictly increasing)")
        sizes.append(s)
        vals.append(v)
    if len(sizes) < 2:
        raise MaterialsError(f"{pre}{path}: a size distribution needs at least 2 rows, got {len(sizes)}")
    if kind == "volume_percent":
        if vals[0] > 0:
            raise MaterialsError(f"{pre}{path}: volume_percent of the first row is {vals[0]:g}; it must be 0 "
                                 f"(the first size starts the first bin)")
        parts = vals[1:]
        total = sum(parts)
    else:
        bad = [j for j in range(1, len(vals)) if vals[j] < vals[j - 1]]
        if bad:
            raise MaterialsError(f"{pre}{path} line {bad[0] + 2}: cumulative_percent {vals[bad[0]]:g} falls below "
                                 f"{vals[bad[0] - 1]:g} (it must not decrease)")
        parts = [vals[j] - vals[j - 1] for j in range(1, len(vals))]
        total = vals[-1] - vals[0]
        if vals[0] > PSD_TOTAL_TOLERANCE:
            raise MaterialsError(f"{pre}{path}: cumulative_percent starts at {vals[0]:g}; the volume below the "
                                 f"smallest size must be at most {PSD_TOTAL_TOLERANCE:g} %")
    if not abs(total - 100.0) <= PSD_TOTAL_TOLERANCE:
        raise MaterialsError(f"{pre}{path}: the volume percentages total {total:.4g}, not 100 "
                             f"(+-{PSD_TOTAL_TOLERANCE:g})")
    fr = tuple(p / total for p in parts)
    return MeasuredPSD(tuple(sizes), fr)


def _num(tab: dict, key: str, where: str, *, low: float | None = 0.0, strict: bool = True,
         high: float | None = None, default=None, required: bool = True):
    if key not in tab:
        if required and default is None:
            raise MaterialsError(f"{where}: missing key {key!r}")
        return default
    v = tab[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MaterialsError(f"{where}: {key} = {v!r} must be a finite number")
    v = float(v)
    if low is not None and (v <= low if strict else v < low):
        raise MaterialsError(f"{where}: {key} = {v:g} must be {'>' if strict else '>='} {low:g}")
    if high is not None and v >= high:
        raise MaterialsError(f"{where}: {key} = {v:g} must be < {high:g}")
    return v


def _shape(tab: dict, where: str, base: Path) -> str:
    spec = tab.get("shape", "sphere")
    if not isinstance(spec, str) or not spec.strip():
        raise MaterialsError(f"{where}: shape = {spec!r} must be a shape word or a mesh file path")
    word = spec.strip().lower().split(":")[0]
    if word in _SHAPE_WORDS:
        return spec.strip().lower()
    if word == "ellipsoid":
        try:
            a = [float(t) for t in spec.split(":")[1:]]
        except ValueError:
            a = []
        if len(a) != 3 or not all(math.isfinite(t) and t > 0 for t in a):
            raise MaterialsError(f"{where}: shape {spec!r} must be ellipsoid:A:B:C with three positive ratios")
        return spec.strip().lower()
    p = Path(spec)
    p = p if p.is_absolute() else base / p
    if p.suffix.lower() not in (".stl", ".obj", ".ply", ".off"):
        raise MaterialsError(f"{where}: shape {spec!r} is neither sphere, cube, polyhedron, ellipsoid:A:B:C nor a "
                             f"mesh file (.stl, .obj, .ply, .off)")
    if not p.is_file():
        raise MaterialsError(f"{where}: shape file {p} does not exist")
    from meltcast.errors import MeltcastError
    from meltcast.geometry.shapes import load_mesh

    try:
        load_mesh(p, repair=False)
    except MeltcastError as exc:
        raise MaterialsError(f"{where}: shape file {p}: {exc}") from None
    return str(p)


def _class(tab, i: int, k: int, where0: str, base: Path) -> ParticleClass:
    if not isinstance(tab, dict):
        raise MaterialsError(f"{where0}: [[class]] number {i + 1} is not a table")
    name = tab.get("name")
    if not isinstance(name, str) or not name.strip() or ":" in name or "=" in name or "," in name:
        raise MaterialsError(f"{where0}: class {i + 1}: name = {name!r} must be a non-empty text without ':', '=' "
                             f"or ','")
    where = f"{where0}: class {name!r}"
    known = {"name", "role", "density", "shape", "d50_um", "sigma", "log_base", "psd", "phi_mono",
             "surface_energy", "mu", "source"}
    extra = sorted(set(tab) - known)
    if extra:
        raise MaterialsError(f"{where}: unknown key {extra[0]!r} (expected {', '.join(sorted(known))})")
    density = _num(tab, "density", where)
    shape = _shape(tab, where, base)
    roles = _ROLES.get(k, tuple(f"class-{j + 1}" for j in range(k)))
    role = tab.get("role", roles[i])
    if not isinstance(role, str) or not role.strip():
        raise MaterialsError(f"{where}: role = {role!r} must be a non-empty text")
    phi_mono = _num(tab, "phi_mono", where, high=1.0, default=0.64 if shape == "sphere" else 0.60)
    gamma = _num(tab, "surface_energy", where, low=0.0, strict=False, required=False)
    mu = _num(tab, "mu", where, low=None, required=False)
    source = str(tab.get("source", f"materials file {where0}"))
    if "psd" in tab:
        if "d50_um" in tab or "sigma" in tab:
            raise MaterialsError(f"{where}: give either psd or d50_um and sigma, not both")
        if not isinstance(tab["psd"], str):
            raise MaterialsError(f"{where}: psd = {tab['psd']!r} must be a CSV path")
        p = Path(tab["psd"])
        psd = read_psd_csv(p if p.is_absolute() else base / p, where=f"{where} psd")
        base_log = _num(tab, "log_base", where, low=1.0, default=10.0)
        sigma = psd.sigma_ln / math.log(base_log)
        return ParticleClass(name.strip(), role.strip(), d50_um=psd.d50_um, sigma=sigma, log_base=base_log,
                             density=density, shape=shape, phi_mono=phi_mono, mu=mu, source=source, psd=psd,
                             surface_energy=gamma)
    d50 = _num(tab, "d50_um", where)
    sigma = _num(tab, "sigma", where, strict=False)
    base_log = _num(tab, "log_base", where, low=1.0, default=10.0)
    return ParticleClass(name.strip(), role.strip(), d50_um=d50, sigma=sigma, log_base=base_log, density=density,
                         shape=shape, phi_mono=phi_mono, mu=mu, source=source, surface_energy=gamma)


def load_materials(path: str | Path | None = None) -> Materials:
    """The materials of a TOML file (module docstring); ``None``: the shipped default."""
    if path is None:
        return default_materials()
    path = Path(path)
    w = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise MaterialsError(f"cannot read materials file {w}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise MaterialsError(f"{w} is not a text TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise MaterialsError(f"{w} is not valid TOML: {exc}") from None
    extra = sorted(set(data) - {"matrix", "class"})
    if extra:
        raise MaterialsError(f"{w}: unknown key {extra[0]!r} (expected [matrix] and [[class]] tables)")
    m = data.get("matrix")
    if not isinstance(m, dict):
        raise MaterialsError(f"{w}: missing [matrix] table")
    mname = m.get("name")
    if not isinstance(mname, str) or not mname.strip():
        raise MaterialsError(f"{w}: matrix: name = {mname!r} must be a non-empty text")
    matrix = Matrix(mname.strip(), density=_num(m, "density", f"{w}: matrix"),
                    viscosity=_num(m, "viscosity", f"{w}: matrix", required=False),
                    temperature_c=_num(m, "temperature_c", f"{w}: matrix", low=None, default=float("nan"),
                                       required=False),
                    source=str(m.get("source", f"materials file {w}")))
    cl = data.get("class")
    if not isinstance(cl, list) or not (MIN_CLASSES <= len(cl) <= MAX_CLASSES):
        n = len(cl) if isinstance(cl, list) else 0
        raise MaterialsError(f"{w}: {n} [[class]] tables; give {MIN_CLASSES} to {MAX_CLASSES}")
    classes = tuple(_class(t, i, len(cl), w, path.parent) for i, t in enumerate(cl))
    for key in ("name", "role"):
        vals = [getattr(c, key) for c in classes]
        dup = sorted({v for v in vals if vals.count(v) > 1})
        if dup:
            raise MaterialsError(f"{w}: two classes share the {key} {dup[0]!r}; every class needs its own")
    return Materials(matrix, classes, str(path))


@lru_cache(maxsize=1)
def default_materials() -> Materials:
    """The shipped HMX/DNAN file (equal to :data:`~meltcast.materials.HMX_CLASSES` and
    :data:`~meltcast.materials.DNAN`; a test checks it)."""
    from meltcast.resources import shipped_path

    p = shipped_path(DEFAULT_MATERIALS_FILE)
    return load_materials(p) if p.is_file() else Materials(DNAN, HMX_CLASSES, None)
