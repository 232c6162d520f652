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

import csv
import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ._version import code_version
from .errors import DataError, MeltcastError
from .materials import HMX_CLASSES, Blend, ParticleClass

__all__ = ["Fidelity", "FIDELITIES", "reduced_classes", "run_blend", "Dataset", "SQLDataset", "open_dataset", "FIELDS",
           "design", "run_campaign", "shipped_path", "DEFAULT_DATASET"]

DEFAULT_DATASET = "hmx_campaign.csv"


def shipped_path(name: str) -> Path:
    """Path of a file shipped in the repository's ``surrogate/`` folder (installed as the
    package ``meltcast.shipped``)."""
    from importlib.resources import files

    return Path(str(files("meltcast.shipped").joinpath(name)))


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

    def __post_init__(self):
        if not (0.0 < self.size_exponent <= 1.0):
            raise MeltcastError(f"size exponent {self.size_exponent!r} must lie in (0, 1]")
        if int(self.n_particles) != self.n_particles or self.n_particles < 100:
            raise MeltcastError(f"particles per run {self.n_particles!r} must be a whole number >= 100")

    def classes(self, base: Sequence[ParticleClass] = HMX_CLASSES) -> tuple[ParticleClass, ...]:
        return reduced_classes(base, self.size_exponent)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Named levels. ``campaign`` is what the shipped dataset uses (chosen from the fidelity chart).
FIDELITIES = {
    "coarse": Fidelity("coarse", size_exponent=0.15, n_particles=1500),
    "campaign": Fidelity("campaign"),
    "fine": Fidelity("fine", size_exponent=0.35, n_particles=6000),
    "campaign-clumps": Fidelity("campaign-clumps", shape="classes"),
    # a few seconds a run: for smoke tests of the pipeline, not for data
    "smoke": Fidelity("smoke", size_exponent=0.15, n_particles=300, lateral_dmax=3.0),
}


def reduced_classes(classes: Sequence[ParticleClass], c: float) -> tuple[ParticleClass, ...]:
    """The classes with every log-size difference multiplied by ``c`` about the first (coarse)
    class's d50: ``d50 -> d_ref (d50 / d_ref)^c`` and ``sigma -> c sigma``."""
    ref = classes[0].d50_um
    return tuple(dataclasses.replace(k, d50_um=ref * (k.d50_um / ref) ** c, sigma=k.sigma * c,
                                     source=f"{k.source} [sizes compressed, c = {c:g}]".strip())
                 for k in classes)


def run_blend(fractions: Sequence[float], fidelity: Fidelity, seed: int, threads: int = 1,
              version: str | None = None) -> dict:
    """Pack one blend (mass fractions in HMX class order) at a fidelity level; a dataset row.
    ``version``: the code version to record (the driver's, at launch; default this process's)."""
    from .dem import pack as P
    from .packing import CPMModel

    if threads:
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
        try:  # a run in the caller's own process must not change its thread count
            return run_blend(fractions, fidelity, seed, 0, version)
        finally:
            numba.set_num_threads(before)
    x = np.asarray(fractions, dtype=float)
    cls = fidelity.classes()
    blend = Blend(x, classes=cls)
    t0 = time.perf_counter()
    r = P.pack(blend=blend, n_particles=fidelity.n_particles, friction=fidelity.friction,
               protocol=fidelity.protocol, seed=seed, span=fidelity.span, t_max=fidelity.t_max,
               core_margin=fidelity.core_margin, ke_ratio=fidelity.ke_ratio, shape=fidelity.shape,
               clump_max_spheres=fidelity.clump_max_spheres, lateral_min_dmax=fidelity.lateral_dmax,
               dt_scale=fidelity.dt_scale)
    wall = time.perf_counter() - t0
    if not math.isfinite(r.phi_core):
        raise MeltcastError(f"blend {x.round(4).tolist()}: the packed bed is too shallow for a core "
                            f"measurement (use more particles than {fidelity.n_particles})")
    cpm_red = float(CPMModel(classes=cls).predict(x[None, :])[0])
    cpm_true = float(CPMModel().predict(x[None, :])[0])
    return {"S-3": float(x[0]), "S-2": float(x[1]), "S-1": float(x[2]), "fidelity": fidelity.name,
            "fidelity_settings": json.dumps(fidelity.as_dict(), sort_keys=True),
            "classes": json.dumps([{"name": k.name, "d50_um": k.d50_um, "sigma": k.sigma,
                                    "log_base": k.log_base, "shape": k.shape} for k in cls]),
            "seed": int(seed), "phi_core": r.phi_core, "phi_bulk": r.phi_bulk,
            "cpm_reduced": cpm_red, "cpm_true": cpm_true, "phi_m": cpm_true + float(r.phi_core) - cpm_red,
            "n_particles": r.n_particles, "n_steps": r.n_steps, "wall_s": wall,
            "threads": r.settings.get("threads"), "version": version or code_version(), "status": "ok", "error": ""}


FIELDS = ("S-3", "S-2", "S-1", "fidelity", "seed", "status", "phi_m", "phi_core", "phi_bulk",
          "cpm_reduced", "cpm_true", "n_particles", "n_steps", "wall_s", "threads", "version",
          "time_utc", "fidelity_settings", "classes", "error")
_FLOATS = ("S-3", "S-2", "S-1", "phi_m", "phi_core", "phi_bulk", "cpm_reduced", "cpm_true", "wall_s")
_INTS = ("seed", "n_particles", "n_steps", "threads")


def _key(x: Sequence[float], fidelity: str, seed: int) -> tuple:
    return (round(float(x[0]), 6), round(float(x[1]), 6), round(float(x[2]), 6), fidelity, int(seed))


class Dataset:
    """A campaign dataset: one CSV file of :data:`FIELDS`, appended crash-safely."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.where = str(self.path)

    def rows(self) -> list[dict]:
        """Every complete row (a torn last line is ignored), typed."""
        if not self.path.exists():
            return []
        return self._parse(self.path.read_bytes())

    def _parse(self, data: bytes) -> list[dict]:
        text = data.decode("utf-8", errors="replace")
        if not text:
            return []
        if not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
        rd = csv.DictReader(io.StringIO(text))
        if rd.fieldnames is None or tuple(rd.fieldnames) != FIELDS:
            raise DataError(f"{self.path} is not a meltcast campaign dataset (header {rd.fieldnames})")
        out = []
        for i, row in enumerate(rd, start=2):
            try:
                for k in _FLOATS:
                    row[k] = float(row[k]) if row[k] != "" else math.nan
                for k in _INTS:
                    row[k] = int(row[k]) if row[k] != "" else None
            except ValueError:
                raise DataError(f"{self.path}, line {i}: malformed values") from None
            out.append(row)
        return out

    def done(self) -> set:
        return {_key((r["S-3"], r["S-2"], r["S-1"]), r["fidelity"], r["seed"])
                for r in self.rows() if r["status"] == "ok"}

    def append(self, row: dict) -> None:
        """Write one row and fsync it; first cut a torn last line left by a crash."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:
            with open(self.path, "rb+") as f:
                data = f.read()
                self._parse(data)  # refuses a foreign or broken file before touching it
                if not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=FIELDS, extrasaction="ignore", lineterminator="\n")
        if new:
            w.writeheader()
        full = {k: row.get(k, "") for k in FIELDS}
        full["time_utc"] = full["time_utc"] or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        for k in _FLOATS:
            if isinstance(full[k], (float, np.floating)):
                full[k] = repr(float(full[k])) if math.isfinite(full[k]) else ""
        for k in _INTS:
            if isinstance(full[k], np.integer):
                full[k] = int(full[k])
        w.writerow(full)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(buf.getvalue())
            f.flush()
            os.fsync(f.fileno())

    def training_data(self, fidelity: str = "campaign") -> tuple[np.ndarray, np.ndarray]:
        """``X (n, 3)`` mass fractions and ``y (n,)`` transferred Phi_m of the successful runs."""
        if self.path is not None and not self.path.exists():
            raise DataError(f"dataset {self.path} does not exist")
        rows = [r for r in self.rows() if r["status"] == "ok" and r["fidelity"] == fidelity
                and math.isfinite(r["phi_m"])]
        if not rows:
            raise DataError(f"{self.path} holds no successful runs at fidelity {fidelity!r}")
        X = np.array([[r["S-3"], r["S-2"], r["S-1"]] for r in rows])
        return X, np.array([r["phi_m"] for r in rows])


class SQLDataset(Dataset):
    """A campaign dataset as a table of a database (any SQLAlchemy URL: SQLite, PostgreSQL),
    e.g. in the same database as the study. One transaction a row: crash-safe by the database's
    own atomicity; a half-written row never exists."""

    def __init__(self, url: str, table: str = "meltcast_campaign"):
        import re as _re

        if not _re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", table):
            raise MeltcastError(f"dataset table name {table!r} must be a plain SQL identifier")
        self.url, self.table, self.where = url, table, f"{url}#{table}"
        self.path = None
        self._engine = None
        self._table = None

    def _meta(self):
        import sqlalchemy as sa

        if self._engine is None:
            try:
                self._engine = sa.create_engine(self.url)
            except ModuleNotFoundError as exc:
                raise DataError(f"cannot open dataset database {self.url!r}: no driver ({exc.name}); "
                                f"for PostgreSQL pip install 'meltcast[postgres]'") from None
            except Exception as exc:
                raise DataError(f"cannot open dataset database {self.url!r}: {str(exc).splitlines()[0]}") from None
        md = sa.MetaData()
        cols = [sa.Column("row_id", sa.Integer, primary_key=True, autoincrement=True)]
        for k in FIELDS:
            typ = sa.Float if k in _FLOATS else sa.Integer if k in _INTS else sa.Text
            cols.append(sa.Column(k, typ))
        tab = sa.Table(self.table, md, *cols)
        return md, tab

    def _ensure(self):
        import sqlalchemy as sa

        if self._table is not None:  # checked (or created) once per object
            return self._table
        md, tab = self._meta()
        try:
            insp = sa.inspect(self._engine)
            if insp.has_table(self.table):
                have = [c["name"] for c in insp.get_columns(self.table)]
                if have != ["row_id", *FIELDS]:
                    raise DataError(f"table {self.table!r} in {self.url} is not a meltcast campaign dataset")
            else:
                md.create_all(self._engine)
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"cannot open dataset database {self.url!r}: {str(exc).splitlines()[0]}") from None
        self._table = tab
        return tab

    def rows(self) -> list[dict]:
        import sqlalchemy as sa

        tab = self._ensure()
        with self._engine.connect() as c:
            res = c.execute(sa.select(tab).order_by(tab.c.row_id)).mappings().all()
        out = []
        for r in res:
            d = {k: r[k] for k in FIELDS}
            for k in _FLOATS:
                d[k] = math.nan if d[k] is None else float(d[k])
            for k in FIELDS:
                if k not in _FLOATS and k not in _INTS and d[k] is None:
                    d[k] = ""
            out.append(d)
        return out

    def append(self, row: dict) -> None:
        tab = self._ensure()
        full = {k: row.get(k) for k in FIELDS}
        full["time_utc"] = full["time_utc"] or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        for k in _FLOATS:
            v = full[k]
            full[k] = None if v in (None, "") or not math.isfinite(float(v)) else float(v)
        for k in _INTS:
            full[k] = None if full[k] in (None, "") else int(full[k])
        for k in FIELDS:
            if k not in _FLOATS and k not in _INTS:
                full[k] = "" if full[k] is None else str(full[k])
        with self._engine.begin() as c:  # one transaction: the row is there entirely or not at all
            c.execute(tab.insert().values(**full))


def open_dataset(spec: str | Path) -> Dataset:
    """A CSV file path, or a database URL with an optional ``#table`` (see :class:`SQLDataset`)."""
    s = str(spec)
    if "://" in s:
        url, _, table = s.partition("#")
        return SQLDataset(url, table or "meltcast_campaign")
    return Dataset(s)


def design(n_space: int = 28, seed: int = 0, *, references: bool = True) -> np.ndarray:
    """Blends of a campaign: the 3 corners, the 3 edge midpoints and the 6 edge thirds, the
    centroid, the nine reference blends, and ``n_space`` space-filling interior points
    (scrambled Sobol points mapped uniformly onto the simplex, :class:`SimplexMap`)."""
    from scipy.stats import qmc

    from .simplex import SimplexMap

    pts = [np.eye(3)[i] for i in range(3)]
    for i in range(3):
        for j in range(i + 1, 3):
            for t in (1 / 3, 0.5, 2 / 3):
                p = np.zeros(3)
                p[i], p[j] = t, 1 - t
                pts.append(p)
    pts.append(np.full(3, 1 / 3))
    if references:
        pts += [b.mass_fractions for b in Blend.references()]
    if n_space > 0:
        m = int(math.ceil(math.log2(max(n_space, 2))))
        u = qmc.Sobol(2, scramble=True, seed=seed).random_base2(m)[:n_space]
        smap = SimplexMap()
        pts += [smap(a, b) for a, b in u]
    X = np.array(pts)
    X = np.where(np.abs(X) < 1e-12, 0.0, X)
    X = X / X.sum(axis=1, keepdims=True)
    _, idx = np.unique(np.round(X, 6), axis=0, return_index=True)
    return X[np.sort(idx)]


def run_campaign(dataset: Dataset, blends: Iterable[Sequence[float]], seeds: Sequence[int],
                 fidelity: Fidelity, executor, *, quiet: bool = True, threads_per_run: int = 1) -> dict:
    """Run every (blend, seed) not yet in ``dataset`` through ``executor``; rows are appended as
    runs finish (failures too, with the reason). Returns counts."""
    from . import progress

    done = dataset.done()
    version = code_version()  # recorded for every run: the code this campaign was launched with
    tasks = []
    for x in blends:
        x = np.asarray(x, float)
        for s in seeds:
            k = _key(x, fidelity.name, s)
            if k not in done:
                tasks.append((k, run_blend, (x.tolist(), fidelity, int(s), threads_per_run, version)))
    n_ok = n_fail = 0
    with progress.bar(len(tasks), f"campaign {fidelity.name}", quiet=quiet, unit="runs") as pb:
        for key, row, err in executor.run(tasks):
            if err is None:
                dataset.append(row)
                n_ok += 1
            else:
                dataset.append({"S-3": key[0], "S-2": key[1], "S-1": key[2], "fidelity": key[3],
                                "seed": key[4], "status": "failed", "error": err,
                                "fidelity_settings": json.dumps(fidelity.as_dict(), sort_keys=True),
                                "version": version})
                n_fail += 1
            pb.advance()
    return {"submitted": len(tasks), "ok": n_ok, "failed": n_fail, "skipped": len(done)}
