"""Where studies live: Optuna storage URLs, opening them safely, and the files beside them.

One module for every storage concern: the default SQLite file of a study, opening a storage
(SQLite, a journal file, PostgreSQL/MySQL with heartbeats; the schema race of processes
creating one file together), finding a saved study from a file, folder or URL, opening it
read-only for reports and dashboards, and the artifact folder beside an SQLite study.
"""

from __future__ import annotations

import re
from pathlib import Path

from meltcast.errors import StudyError

__all__ = ["default_storage", "open_storage", "resolve_storage", "open_study", "read_only_url", "sqlite_path",
           "artifact_dir"]

SQLITE = "sqlite:///"


def sqlite_path(url: str) -> Path | None:
    """The file of a ``sqlite:///`` URL, or None for any other storage."""
    return Path(url[len(SQLITE):].split("?", 1)[0]) if url.startswith(SQLITE) else None


def read_only_url(path: str | Path) -> str:
    """A SQLAlchemy URL that opens an SQLite file read-only (SQLite's ``mode=ro`` URI)."""
    return f"sqlite:///file:{Path(path).resolve().as_posix()}?mode=ro&uri=true"


def default_storage(study: str, root: Path | str | None = None) -> str:
    """``sqlite:///studies/<study>.db`` under ``root`` (default: the working directory)."""
    root = Path.cwd() if root is None else Path(root)
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", study)
    return f"sqlite:///{(root / 'studies' / f'{safe}.db').as_posix()}"


_SCHEMA_RACE = re.compile(r"duplicate key|already exists|UNIQUE constraint failed|database is locked", re.I)


def open_storage(url: str):
    """An Optuna storage for ``url``; one-line :class:`StudyError` where it cannot be opened."""
    import optuna

    if url.startswith("sqlite:///"):
        path = Path(url[len("sqlite:///"):])
        if path.exists() and path.is_file():
            with path.open("rb") as fh:
                head = fh.read(16)
            if head and not head.startswith(b"SQLite format 3"):
                raise StudyError(f"storage {url!r} is not an SQLite database (file exists, unreadable)")
        elif not path.parent.is_dir():
            raise StudyError(f"cannot open storage {url!r}: folder {str(path.parent)!r} does not exist")
    if url.endswith((".log", ".journal")) and "://" not in url:
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        try:
            return JournalStorage(JournalFileBackend(url))
        except Exception as exc:
            raise StudyError(f"cannot open storage {url!r}: {str(exc).splitlines()[0]}") from None
    kw = {"heartbeat_interval": None}
    if not url.startswith("sqlite"):
        # shared server storage: trials of a process that dies are failed after the grace period
        # and re-queued once, so cooperating processes lose no work (Optuna's heartbeat)
        import inspect
        import warnings

        try:  # Optuna >= 4.9 names it RetryHeartbeatStaleTrialCallback (the old name is deprecated)
            from optuna.storages import RetryHeartbeatStaleTrialCallback as Retry
        except ImportError:
            from optuna.storages import RetryFailedTrialCallback as Retry

        cb = "heartbeat_stale_trial_callback"  # Optuna >= 4.9; failed_trial_callback before
        if cb not in inspect.signature(optuna.storages.RDBStorage).parameters:
            cb = "failed_trial_callback"
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning,
                                message=".*(heartbeat|RetryHeartbeatStaleTrialCallback).*")
        kw = {"heartbeat_interval": 60, "grace_period": 180, cb: Retry(max_retry=1)}
    last = None
    for attempt in range(5):
        # Processes (or a reader) opening a new storage together race to create its schema: the
        # loser sees a duplicate key / UNIQUE constraint / "already exists" / a locked SQLite file.
        # The winner's schema is complete once committed, so opening again succeeds.
        try:
            return optuna.storages.RDBStorage(url, **kw)
        except Exception as exc:  # optuna/sqlalchemy raise many types; all mean "cannot open"
            last = exc
            if not _SCHEMA_RACE.search(str(exc)):
                break
            import time

            time.sleep(0.3 * (attempt + 1))
    msg = str(last).splitlines()[0] if str(last) else type(last).__name__
    raise StudyError(f"cannot open storage {url!r}: {msg}") from None


_SQLITE_MAGIC = b"SQLite format 3\x00"


def _sqlite_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.db"), key=lambda p: p.stat().st_mtime, reverse=True)


def resolve_storage(target: str | Path | None) -> tuple[str, Path | None]:
    """``(storage URL, file or None)`` for a study file, a folder of them, or a URL; one-line
    errors for what does not exist or is not a study database."""
    if target is None:
        target = Path("studies")
    t = str(target)
    if "://" in t and not t.startswith("sqlite:///"):
        return t, None
    path = Path(t[len("sqlite:///"):]) if t.startswith("sqlite:///") else Path(t)
    if path.is_dir():
        files = _sqlite_files(path)
        if not files:
            raise StudyError(f"no study files (*.db) in {path}/: run optimize first")
        path = files[0]
    if not path.exists():
        raise StudyError(f"study file {path} does not exist")
    with path.open("rb") as fh:
        head = fh.read(16)
    if head != _SQLITE_MAGIC:
        raise StudyError(f"{path} is not an SQLite study database (corrupted or another kind of file)")
    return f"sqlite:///{path.resolve().as_posix()}", path


def open_study(target: str | Path | None = None, study_name: str | None = None, *, read_only: bool = True):
    """Load a saved study; an SQLite file is opened read-only (SQLite refuses every write, so
    nothing done through the returned study, or a dashboard serving it, changes the file) unless
    ``read_only=False``.

    Returns ``(study, url, path)``. Raises :class:`StudyError` (one line) for a missing or
    corrupted file, a file without studies, several studies and no name, or no completed trial.
    """
    import optuna

    url, path = resolve_storage(target)
    if path is not None and read_only:
        url = read_only_url(path)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    where = path or url
    try:
        storage = optuna.storages.RDBStorage(url, skip_compatibility_check=False)
        summaries = optuna.study.get_all_study_summaries(storage)
    except Exception as exc:  # sqlalchemy/optuna raise many kinds: all mean unreadable
        raise StudyError(f"cannot read {where}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if not summaries:
        raise StudyError(f"{where} holds no study")
    names = [s.study_name for s in summaries]
    if study_name is None:
        if len(names) > 1:
            raise StudyError(f"{where} holds several studies ({', '.join(names)}): name one with --study")
        study_name = names[0]
    elif study_name not in names:
        raise StudyError(f"{where} has no study {study_name!r} (it holds {', '.join(names)})")
    study = optuna.load_study(study_name=study_name, storage=storage)
    if not any(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials):
        raise StudyError(f"study {study_name!r} in {where} has no completed trials")
    return study, url, path


def artifact_dir(storage_url: str) -> Path | None:
    """Where a SQLite study's artifacts live: ``<folder of the .db>/artifacts``."""
    path = sqlite_path(storage_url)
    if path is not None and not path.name.startswith("file:"):
        return path.parent / "artifacts"
    return None
