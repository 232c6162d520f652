"""One way to run many independent DEM jobs: campaigns, adaptive sampling and ``optimize --verify``
all submit through :func:`get_executor`.

The driver (the process that owns the dataset and the study) submits picklable tasks
``fn(*args)`` and consumes results as they finish; workers only compute, the driver writes. An
executor yields ``(key, result, error)`` for every task: ``error`` is None on success, otherwise a
one-line reason (the task raised, or its worker died twice: one retry is made for a dead worker,
never for an exception raised by the task itself, which would only raise again).

- ``LocalExecutor``: ``concurrent.futures.ProcessPoolExecutor`` over local cores (default), or
  in-process for one worker (no pickling, easiest to debug and profile).
- ``DaskExecutor``: a Dask distributed cluster (``tcp://HOST:PORT``, or ``local-dask`` for a
  ``LocalCluster`` of one single-threaded worker process per core). Workers need meltcast
  installed. A task whose worker dies is rescheduled by the scheduler; after
  ``distributed.scheduler.allowed-failures`` deaths (meltcast's ``local-dask`` sets it to 1, i.e.
  one retry; set the same on a cluster you run) it fails with ``KilledWorker`` and is recorded as
  failed with that reason. Task exceptions are not retried. A lost scheduler, or a cluster
  left without workers for ``$MELTCAST_DASK_WORKER_WAIT`` seconds (default 300), stops the
  campaign with a one-line error instead: those runs did not fail, the cluster did.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator

from meltcast.errors import MeltcastError, is_interrupt

__all__ = ["LocalExecutor", "get_executor", "drive"]

Task = tuple[Any, Callable, tuple]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _mp_context():
    """Worker processes start from a clean server process ("forkserver"; "spawn" where that is
    missing), never by forking the driver: a driver that has run a DEM kernel holds an OpenMP
    runtime, and a forked child of it aborts ("fork() called from a process already using GNU
    OpenMP")."""
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


class LocalExecutor:
    """Run tasks on ``workers`` local processes (1: in this process)."""

    name = "local"

    def __init__(self, workers: int | None = None):
        n = (os.cpu_count() or 1) if workers is None else workers
        if int(n) != n or n < 1:
            raise MeltcastError(f"workers {workers!r} must be a whole number >= 1")
        self.workers = int(n)

    def describe(self) -> dict:
        return {"executor": self.name, "workers": self.workers}

    def close(self) -> None:
        """Nothing to release: each run() owns its pool."""

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Any, Any, str | None]]:
        tasks = list(tasks)
        if self.workers == 1:
            for key, fn, args in tasks:
                try:
                    res = fn(*args)
                except Exception as exc:  # recorded, not raised: the campaign goes on
                    if is_interrupt(exc):
                        raise KeyboardInterrupt from None
                    yield key, None, _one_line(exc)
                    continue
                yield key, res, None
            return
        tries = {k: 0 for k, _, _ in tasks}
        pending = list(tasks)
        while pending:
            # A worker death breaks the whole pool and fails every task in flight, so the dead
            # worker's task is not known. Tasks caught in a broken pool are retried one at a
            # time in a pool of their own: an innocent one succeeds, the culprit dies again and
            # is recorded as failed.
            fresh = [t for t in pending if tries[t[0]] == 0]
            suspects = [t for t in pending if tries[t[0]] > 0]
            pending = []
            batches = ([fresh] if fresh else []) + [[t] for t in suspects]
            for batch in batches:
                yield from self._run_pool(batch, tries, pending)
        return

    def _run_pool(self, batch, tries, pending):
        from meltcast.hugepages import enable_for_children

        enable_for_children()  # the workers' DEM arrays on huge pages (before their server starts)
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(batch)), mp_context=_mp_context())
        futs = {pool.submit(fn, *args): (key, fn, args) for key, fn, args in batch}
        broken = False
        try:
            not_done = set(futs)
            while not_done:
                done, not_done = wait(not_done, return_when=FIRST_COMPLETED)
                for f in done:
                    key, fn, args = futs[f]
                    try:
                        res = f.result()
                    except BrokenProcessPool as exc:
                        broken = True
                        tries[key] += 1
                        if len(batch) > 1 or tries[key] <= 1:
                            pending.append((key, fn, args))  # not yet known to be the culprit
                        else:
                            yield key, None, f"worker died twice ({_one_line(exc)})"
                        continue
                    except Exception as exc:
                        if is_interrupt(exc):  # Ctrl-C reached the worker too: stop, record nothing
                            raise KeyboardInterrupt from None
                        yield key, None, _one_line(exc)
                        continue
                    yield key, res, None
        finally:
            pool.shutdown(wait=not broken, cancel_futures=True)


class DaskExecutor:
    """Run tasks on a Dask distributed cluster (see the module docstring)."""

    name = "dask"

    def __init__(self, address: str = "local-dask", workers: int | None = None, timeout: float = 10.0,
                 worker_wait: float | None = None, poll: float = 2.0):
        import dask
        from distributed import Client, LocalCluster

        self.address = address
        self.worker_wait = _env_seconds("MELTCAST_DASK_WORKER_WAIT", 300.0) if worker_wait is None else worker_wait
        self.poll = poll
        self._cluster = None
        try:
            if address == "local-dask":
                n = workers or os.cpu_count() or 1
                with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
                    self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                 dashboard_address=None, host="127.0.0.1")
                self.client = Client(self._cluster)
            else:
                self.client = Client(address, timeout=timeout)
        except (OSError, TimeoutError) as exc:
            raise MeltcastError(f"cannot reach Dask scheduler {address!r}: {_one_line(exc)}") from None
        self.workers = len(self.client.scheduler_info().get("workers", {}))

    def describe(self) -> dict:
        return {"executor": self.name, "scheduler": self.address, "workers": self.workers}

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Any, Any, str | None]]:
        """Submit every task and yield results as they finish. Two ways a cluster can stop
        computing are raised (one line, :class:`MeltcastError`) instead of being recorded against
        the runs, so the driver stops with its rows so far intact and a rerun resumes:

        - the scheduler is lost (Dask then cancels every future, or fetching a finished run's
          result fails): only a future in the "error" state is the run's own failure;
        - the cluster has had no worker for ``worker_wait`` seconds while tasks wait (workers that
          ended, say at a batch system's wall time, and none came back). Remaining tasks are
          cancelled on the scheduler."""
        import uuid
        from concurrent.futures import CancelledError

        from distributed import TimeoutError as DaskTimeout
        from distributed import wait as dask_wait

        tag = uuid.uuid4().hex[:8]
        futs = {}
        for i, (key, fn, args) in enumerate(tasks):
            futs[self.client.submit(fn, *args, key=f"meltcast-{tag}-{i}", pure=False)] = key
        pending = set(futs)
        n_done = 0
        no_workers_since = None
        try:
            while pending:
                try:
                    done, pending = dask_wait(pending, timeout=self.poll, return_when="FIRST_COMPLETED")
                except DaskTimeout:  # nothing finished: is anyone still working?
                    no_workers_since = self._check_workers(no_workers_since, n_done, len(futs))
                    continue
                except CancelledError as exc:  # Dask cancels every future when it loses the scheduler
                    raise MeltcastError(self._lost(exc, n_done, len(futs))) from None
                no_workers_since = None
                for fut in done:
                    key = futs[fut]
                    # the future's state says whose failure it is: "error" is the task's own
                    # exception (or KilledWorker); anything raised while fetching a finished or
                    # cancelled one is the cluster's (the scheduler died mid-fetch, say), and
                    # must not be recorded against the run
                    try:
                        if fut.status == "error":
                            res, err = None, fut.exception()
                        else:
                            res, err = fut.result(), None
                    except Exception as exc:
                        raise MeltcastError(self._lost(exc, n_done, len(futs))) from None
                    finally:
                        fut.release()
                    n_done += 1
                    if err is None:
                        yield key, res, None
                    else:
                        one = _one_line(err)
                        yield key, None, (f"worker died twice ({one})" if type(err).__name__ == "KilledWorker"
                                          else one)
        finally:
            if pending:  # stopped early (an error above, Ctrl-C, a consumer that stopped): free the cluster
                try:
                    self.client.cancel(list(pending))
                except Exception:  # the scheduler may be gone; nothing left to free
                    pass

    def _lost(self, exc, n_done, n_all) -> str:
        """The one-line error for a lost scheduler; stops the client's reconnection attempts (they
        would print tracebacks after the error line)."""
        import logging

        text = str(exc)
        reason = text.split("reason:", 1)[1].splitlines()[0].strip(" .") if "reason:" in text else _one_line(exc)
        logging.getLogger("distributed.client").setLevel(logging.CRITICAL)
        try:
            self.client.close(timeout=2)
        except Exception:
            pass
        return (f"lost the Dask scheduler {self.address} ({reason}) after {n_done} of {n_all} runs; "
                f"the rows so far are saved and a rerun resumes")

    def _check_workers(self, since, n_done, n_all):
        """Time since the cluster last had a worker (None while it has one); raises past
        ``worker_wait`` seconds."""
        import time

        try:
            n = len(self.client.nthreads())
        except Exception as exc:  # the scheduler went away between polls
            if self.client.status not in ("running", "connecting"):
                raise MeltcastError(self._lost(exc, n_done, n_all)) from None
            return since
        if n:
            return None
        now = time.monotonic()
        since = now if since is None else since
        if now - since > self.worker_wait:
            raise MeltcastError(f"the Dask cluster {self.address} has had no worker for over "
                                f"{self.worker_wait:g} s (MELTCAST_DASK_WORKER_WAIT) after {n_done} of "
                                f"{n_all} runs; the rows so far are saved and a rerun resumes")
        return since

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def _env_seconds(name: str, default: float) -> float:
    """A positive number of seconds from ``$name`` (``default`` where unset); anything else is a
    one-line error."""
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        t = float(raw)
    except ValueError:
        t = math.nan
    if not (math.isfinite(t) and t > 0):
        raise MeltcastError(f"{name} = {raw!r} must be a number of seconds > 0")
    return t


def _connect_timeout() -> float:
    """Seconds to wait for a remote Dask scheduler: ``$MELTCAST_DASK_TIMEOUT``, default 10."""
    return _env_seconds("MELTCAST_DASK_TIMEOUT", 10.0)


def get_executor(scheduler: str | None = None, workers: int | None = None):
    """The executor for ``scheduler`` (default: ``$MELTCAST_SCHEDULER``, else ``local``):
    ``local`` (processes on this machine), ``local-dask`` or ``tcp://HOST:PORT`` (Dask; waits
    ``$MELTCAST_DASK_TIMEOUT`` seconds, default 10, for a remote scheduler)."""
    scheduler = scheduler or os.environ.get("MELTCAST_SCHEDULER") or "local"
    if scheduler == "local":
        return LocalExecutor(workers)
    if scheduler == "local-dask" or scheduler.startswith(("tcp://", "tls://", "ucx://")):
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise MeltcastError("the Dask executor needs dask[distributed] (pip install 'dask[distributed]')") from None
        return DaskExecutor(scheduler, workers, timeout=_connect_timeout())
    raise MeltcastError(f"unknown scheduler {scheduler!r}; expected local, local-dask or tcp://HOST:PORT")


def drive(executor, tasks: list[Task], append: Callable[[dict], None], failed_row: Callable[[Any, str], dict],
          label: str, *, quiet: bool = True) -> tuple[int, int]:
    """Run ``tasks`` through ``executor`` and hand every result to ``append`` as it arrives (the
    driver alone writes): a success's row, or ``failed_row(key, reason)`` for a failure, with a
    progress bar. Returns ``(ok, failed)``."""
    from meltcast import progress

    n_ok = n_fail = 0
    with progress.bar(len(tasks), label, quiet=quiet, unit="runs") as pb:
        for key, row, err in executor.run(tasks):
            if err is None:
                append(row)
                n_ok += 1
            else:
                append(failed_row(key, err))
                n_fail += 1
            pb.advance()
    return n_ok, n_fail
