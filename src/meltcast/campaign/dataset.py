"""Campaign datasets: one row per DEM run, appended crash-safely, in a CSV file or a database table.

Rows are appended one at a time with flush + fsync; a torn last line (a crash mid-write) is
detected on reading and cut off before the next append, so an interrupted campaign resumes and
loses nothing already written. Runs are identified by ``(blend, fidelity, seed)``.

The dataset shipped with meltcast (:func:`meltcast.resources.shipped_path`) is read-only input:
:func:`open_dataset` names it by the word ``shipped``, refuses to open it for writing
(``write=True``) and :meth:`Dataset.append` refuses it too, so new runs always land in a user
dataset (:data:`meltcast.resources.DEFAULT_USER_DATASET` by default). :func:`open_datasets`
reads several datasets as one (e.g. the shipped runs plus the user's own).
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from meltcast.errors import DataError, MeltcastError
from meltcast.resources import DEFAULT_USER_DATASET, dataset_path, is_shipped

__all__ = ["Dataset", "SQLDataset", "CombinedDataset", "open_dataset", "open_datasets", "FIELDS", "fields"]

#: The default classes' columns (the study's S-3, S-2, S-1), then what every run records.
CLASS_COLUMNS = ("S-3", "S-2", "S-1")
_RUN_FIELDS = ("fidelity", "seed", "status", "phi_m", "phi_core", "phi_bulk",
               "cpm_reduced", "cpm_true", "n_particles", "n_steps", "wall_s", "threads", "version",
               "time_utc", "fidelity_settings", "classes", "error")
FIELDS = (*CLASS_COLUMNS, *_RUN_FIELDS)
_RUN_FLOATS = ("phi_m", "phi_core", "phi_bulk", "cpm_reduced", "cpm_true", "wall_s")
_FLOATS = (*CLASS_COLUMNS, *_RUN_FLOATS)
_INTS = ("seed", "n_particles", "n_steps", "threads")


def fields(names: Sequence[str] = CLASS_COLUMNS) -> tuple[str, ...]:
    """The columns of a dataset whose blends have the classes ``names`` (a materials file's)."""
    return (*names, *_RUN_FIELDS)


def run_key(x: Sequence[float], fidelity: str, seed: int) -> tuple:
    """The identity of a run: its blend (rounded to 1e-6), fidelity name and seed."""
    return (*(round(float(v), 6) for v in x), fidelity, int(seed))


def row_materials(row: dict) -> str | None:
    """The materials fingerprint a row was run for (None: the study's HMX classes, rows written
    before fingerprints were recorded or for the default classes)."""
    import json

    try:
        c = json.loads(row.get("classes") or "null")
    except ValueError:
        return None
    return c.get("materials") if isinstance(c, dict) else None


class Dataset:
    """A campaign dataset: one CSV file of :func:`fields` (the class names, then the run's
    record), appended crash-safely. ``names``: the classes of the blends; an existing file's
    header says which it holds (and must agree with ``names`` if given)."""

    def __init__(self, path: str | Path, names: Sequence[str] | None = None):
        self.path = Path(path)
        self.where = str(self.path)
        self.names = tuple(names) if names is not None else None

    @property
    def columns(self) -> tuple[str, ...]:
        return fields(self.names or CLASS_COLUMNS)

    def _floats(self) -> tuple[str, ...]:
        return (*(self.names or CLASS_COLUMNS), *_RUN_FLOATS)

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
        head = tuple(rd.fieldnames or ())
        k = len(head) - len(_RUN_FIELDS)
        if not (2 <= k <= 5 and head[k:] == _RUN_FIELDS):
            raise DataError(f"{self.path} is not a meltcast campaign dataset (header {rd.fieldnames})")
        if self.names is not None and head[:k] != self.names:
            raise DataError(f"{self.path} holds blends of {', '.join(head[:k])}, not of {', '.join(self.names)} "
                            f"(another materials file's campaign; use another --dataset)")
        self.names = head[:k]
        out = []
        for i, row in enumerate(rd, start=2):
            try:
                for k in self._floats():
                    row[k] = float(row[k]) if row[k] != "" else math.nan
                for k in _INTS:
                    row[k] = int(row[k]) if row[k] != "" else None
            except ValueError:
                raise DataError(f"{self.path}, line {i}: malformed values") from None
            out.append(row)
        return out

    def done(self, exclude=None) -> set:
        """Keys (:func:`run_key`) of the successful runs, less the rows ``exclude(row)`` is true
        for (:func:`meltcast.campaign.runs.is_stale`: runs of a level redefined since, which a
        campaign runs again)."""
        rows = self.rows()
        names = self.names or CLASS_COLUMNS
        return {run_key([r[n] for n in names], r["fidelity"], r["seed"]) for r in rows
                if r["status"] == "ok" and not (exclude and exclude(r))}

    def check_writable(self) -> None:
        """Refuse (one line) a dataset that must not be written: the shipped one."""
        if is_shipped(self.path):
            raise DataError(f"{self.path} is the dataset shipped with meltcast (read-only); new runs go to a "
                            f"dataset of your own, e.g. --dataset {DEFAULT_USER_DATASET} (the default)")

    def append(self, row: dict) -> None:
        """Write one row and fsync it; first cut a torn last line left by a crash."""
        self.check_writable()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:
            with open(self.path, "rb+") as f:
                data = f.read()
                self._parse(data)  # refuses a foreign or broken file before touching it
                if not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
        names = self.names or CLASS_COLUMNS
        if any(n not in row for n in names):
            raise DataError(f"a run of classes {sorted(k for k in row if k not in _RUN_FIELDS)} cannot join {self.path}, "
                            f"whose blends are of {', '.join(names)}")
        cols = self.columns
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        if new:
            w.writeheader()
        full = {k: row.get(k, "") for k in cols}
        full["time_utc"] = full["time_utc"] or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        for k in self._floats():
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

    def training_data(self, fidelity: str = "campaign", materials: str | None = None, exclude=None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """``X (n, k)`` mass fractions and ``y (n,)`` transferred Phi_m of the successful runs;
        ``materials``: the fingerprint the runs must have been made for (None: the study's HMX);
        ``exclude(row)``: rows to leave out (:func:`meltcast.campaign.runs.is_stale`)."""
        if self.path is not None and not self.path.exists():
            raise DataError(f"dataset {self.path} does not exist")
        return _training(self.rows(), self.names or CLASS_COLUMNS, fidelity, materials, self.where, exclude)


def _training(rows, names, fidelity, materials, where, exclude=None):
    rows = [r for r in rows if r["status"] == "ok" and r["fidelity"] == fidelity and math.isfinite(r["phi_m"])]
    if exclude is not None:  # a redefined level trains on what it means now
        kept = [r for r in rows if not exclude(r)]
        n_stale, rows = len(rows) - len(kept), kept
    else:
        n_stale = 0
    if n_stale and not rows:
        raise DataError(f"{where} holds {n_stale} runs at fidelity {fidelity!r}, all made at its earlier settings "
                        f"(the level has been redefined since); run them again with meltcast campaign")
    other = sorted({str(row_materials(r)) for r in rows if row_materials(r) != materials})
    if other:
        raise DataError(f"{where} holds runs of other materials (fingerprint {other[0]}) than those asked for "
                        f"({materials or 'the study HMX'}); give --materials to match, or a dataset of one material")
    if not rows:
        raise DataError(f"{where} holds no successful runs at fidelity {fidelity!r}")
    X = np.array([[r[n] for n in names] for r in rows])
    return X, np.array([r["phi_m"] for r in rows])


class CombinedDataset(Dataset):
    """Several datasets read as one (rows in the order given); never written."""

    def __init__(self, parts: Sequence[Dataset]):
        self.parts = list(parts)
        self.path = None
        self.where = " + ".join(p.where for p in self.parts)
        self.names = None

    def rows(self) -> list[dict]:
        return [r for p in self.parts for r in p.rows()]

    def check_writable(self) -> None:
        raise DataError(f"datasets {self.where} are combined for reading only; name one --dataset to add runs to")

    def append(self, row: dict) -> None:
        self.check_writable()

    def training_data(self, fidelity: str = "campaign", materials: str | None = None, exclude=None
                      ) -> tuple[np.ndarray, np.ndarray]:
        for p in self.parts:  # a missing part is an error, not an empty one
            if p.path is not None and not p.path.exists():
                raise DataError(f"dataset {p.path} does not exist")
        rows = self.rows()
        names = {p.names or CLASS_COLUMNS for p in self.parts}
        if len(names) > 1:
            raise DataError(f"datasets {self.where} hold blends of different classes: {sorted(names)}")
        return _training(rows, names.pop(), fidelity, materials, self.where, exclude)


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
        self.names = CLASS_COLUMNS  # database tables hold the study's classes (a materials file's: CSV)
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

    def check_writable(self) -> None:
        return None  # a database table is never the shipped file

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


def open_dataset(spec: str | Path, *, write: bool = False, names: Sequence[str] | None = None) -> Dataset:
    """A CSV file path, the word ``shipped`` (the installed shipped campaign), or a database URL
    with an optional ``#table`` (see :class:`SQLDataset`). ``names``: the class names of the
    blends (a materials file's; default the study's S-3, S-2, S-1); database tables take only
    the default classes.

    ``write=True``: the caller will append runs, so the shipped dataset is refused here, before
    any work (:class:`~meltcast.errors.DataError`, one line).
    """
    s = dataset_path(spec)
    if "://" in s:
        url, _, table = s.partition("#")
        if names is not None and tuple(names) != CLASS_COLUMNS:
            raise MeltcastError(f"a database dataset ({url}) holds the study's classes only; give a CSV "
                                f"--dataset for the classes {', '.join(names)}")
        ds = SQLDataset(url, table or "meltcast_campaign")
    else:
        ds = Dataset(s, names)
    if write:
        ds.check_writable()
    return ds


def open_datasets(specs: Sequence[str | Path]) -> Dataset:
    """One dataset for reading from one or several specs (see :func:`open_dataset`); several are
    read as a :class:`CombinedDataset`."""
    parts = [open_dataset(s) for s in specs]
    if not parts:
        raise MeltcastError("give at least one dataset")
    return parts[0] if len(parts) == 1 else CombinedDataset(parts)
