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

__all__ = ["Dataset", "SQLDataset", "CombinedDataset", "open_dataset", "open_datasets", "FIELDS"]


FIELDS = ("S-3", "S-2", "S-1", "fidelity", "seed", "status", "phi_m", "phi_core", "phi_bulk",
          "cpm_reduced", "cpm_true", "n_particles", "n_steps", "wall_s", "threads", "version",
          "time_utc", "fidelity_settings", "classes", "error")
_FLOATS = ("S-3", "S-2", "S-1", "phi_m", "phi_core", "phi_bulk", "cpm_reduced", "cpm_true", "wall_s")
_INTS = ("seed", "n_particles", "n_steps", "threads")


def run_key(x: Sequence[float], fidelity: str, seed: int) -> tuple:
    """The identity of a run: its blend (rounded to 1e-6), fidelity name and seed."""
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
        return {run_key((r["S-3"], r["S-2"], r["S-1"]), r["fidelity"], r["seed"])
                for r in self.rows() if r["status"] == "ok"}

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


class CombinedDataset(Dataset):
    """Several datasets read as one (rows in the order given); never written."""

    def __init__(self, parts: Sequence[Dataset]):
        self.parts = list(parts)
        self.path = None
        self.where = " + ".join(p.where for p in self.parts)

    def rows(self) -> list[dict]:
        return [r for p in self.parts for r in p.rows()]

    def check_writable(self) -> None:
        raise DataError(f"datasets {self.where} are combined for reading only; name one --dataset to add runs to")

    def append(self, row: dict) -> None:
        self.check_writable()

    def training_data(self, fidelity: str = "campaign") -> tuple[np.ndarray, np.ndarray]:
        for p in self.parts:  # a missing part is an error, not an empty one
            if p.path is not None and not p.path.exists():
                raise DataError(f"dataset {p.path} does not exist")
        rows = [r for r in self.rows() if r["status"] == "ok" and r["fidelity"] == fidelity
                and math.isfinite(r["phi_m"])]
        if not rows:
            raise DataError(f"{self.where} hold no successful runs at fidelity {fidelity!r}")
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


def open_dataset(spec: str | Path, *, write: bool = False) -> Dataset:
    """A CSV file path, the word ``shipped`` (the installed shipped campaign), or a database URL
    with an optional ``#table`` (see :class:`SQLDataset`).

    ``write=True``: the caller will append runs, so the shipped dataset is refused here, before
    any work (:class:`~meltcast.errors.DataError`, one line).
    """
    s = dataset_path(spec)
    if "://" in s:
        url, _, table = s.partition("#")
        ds = SQLDataset(url, table or "meltcast_campaign")
    else:
        ds = Dataset(s)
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
