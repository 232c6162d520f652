"""Campaigns on a real Dask cluster (scheduler + two workers on loopback), shared studies and
datasets on a real PostgreSQL server. Both services are started by the tests (tests/services.py)."""

import os
import subprocess
import threading
import time

import optuna
import pytest

from meltcast.campaign import Dataset, Fidelity, open_dataset, run_campaign
from meltcast.campaign.executor import DaskExecutor, LocalExecutor, get_executor
from meltcast.errors import MeltcastError

from .conftest import script
from .services import DaskCluster, Postgres

TINY = Fidelity("tiny", size_exponent=0.15, n_particles=300, lateral_dmax=3.0)
BLENDS = [[0.5, 0.3, 0.2], [0.4, 0.5, 0.1], [0.6, 0.1, 0.3], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.2, 0.4, 0.4]]


def _die_always(x):
    os._exit(7)


@pytest.fixture(scope="module")
def pg():
    server = Postgres()
    yield server
    server.stop()


def _summary(ds):
    return sorted((round(r["S-3"], 6), round(r["S-2"], 6), round(r["S-1"], 6), r["seed"], r["status"],
                   round(r["phi_core"], 12)) for r in ds.rows())


def test_dask_campaign_equals_local_and_survives_a_killed_worker(tmp_path):
    local = Dataset(tmp_path / "local.csv")
    run_campaign(local, BLENDS, [1], TINY, LocalExecutor(1))
    cluster = DaskCluster(2)
    try:
        ex = get_executor(cluster.address)
        assert isinstance(ex, DaskExecutor) and ex.workers == 2
        ds = Dataset(tmp_path / "dask.csv")
        killed = {}

        def killer():  # kill one worker as soon as the first run is written
            while not (ds.path.exists() and len(ds.rows()) >= 1):
                time.sleep(0.05)
            cluster.kill_worker(0)
            killed["at_rows"] = len(ds.rows())

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        out = run_campaign(ds, BLENDS, [1], TINY, ex)
        th.join(timeout=30)
        ex.close()
        assert killed and killed["at_rows"] < len(BLENDS)
        assert out["ok"] == len(BLENDS) and out["failed"] == 0
        # every blend once, and the same numbers as the local executor (up to ordering)
        assert _summary(ds) == _summary(local)
    finally:
        cluster.stop()


def test_a_task_that_kills_its_workers_is_retried_once_then_recorded():
    cluster = DaskCluster(2)
    try:
        ex = DaskExecutor(cluster.address)
        res = list(ex.run([("k", _die_always, (0,))]))
        ex.close()
        assert len(res) == 1 and res[0][1] is None and "worker died twice" in res[0][2]
    finally:
        cluster.stop()


def test_unreachable_scheduler_is_one_line(cli_env, tmp_path):
    cmd = [script("meltcast"), "campaign", "--scheduler", "tcp://127.0.0.1:9", "--dataset", str(tmp_path / "x.csv"),
           "--n-space", "0"]
    # a short wait for the scheduler (the default is 10 s)
    out = subprocess.run(cmd, capture_output=True, text=True, env={**cli_env, "MELTCAST_DASK_TIMEOUT": "1"},
                         timeout=120)
    assert out.returncode == 2 and "cannot reach Dask scheduler" in out.stderr and out.stderr.count("\n") == 1
    bad = subprocess.run(cmd, capture_output=True, text=True, env={**cli_env, "MELTCAST_DASK_TIMEOUT": "-3"},
                         timeout=120)
    assert bad.returncode == 2 and "MELTCAST_DASK_TIMEOUT = '-3'" in bad.stderr and bad.stderr.count("\n") == 1
    assert not (tmp_path / "x.csv").exists()


def test_two_optimize_processes_share_one_postgres_study(pg, cli_env, tmp_path):
    cmd = [script("optimize"), "--model", "cpm", "--trials", "15", "--no-polish", "--study", "shared",
           "--storage", pg.url, "--quiet", "--json"]
    procs = [subprocess.Popen(cmd + ["--seed", str(s)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=cli_env, cwd=tmp_path) for s in (1, 2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    st = optuna.load_study(study_name="shared", storage=pg.url)
    nums = [t.number for t in st.trials]
    assert len(nums) == 30 and sorted(nums) == list(range(30))
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in st.trials)


def test_dataset_table_in_the_postgres_database(pg):
    ds = open_dataset(f"{pg.url}#campaign")
    out = run_campaign(ds, BLENDS[:2], [1], TINY, LocalExecutor(1))
    assert out["ok"] == 2
    again = run_campaign(open_dataset(f"{pg.url}#campaign"), BLENDS[:2], [1], TINY, LocalExecutor(1))
    assert again["submitted"] == 0 and len(ds.rows()) == 2


def test_two_optimize_processes_share_one_journal_file(cli_env, tmp_path):
    journal = tmp_path / "shared.log"
    cmd = [script("optimize"), "--model", "cpm", "--trials", "10", "--no-polish", "--study", "j",
           "--storage", str(journal), "--quiet", "--json"]
    procs = [subprocess.Popen(cmd + ["--seed", str(s)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=cli_env, cwd=tmp_path) for s in (1, 2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    st = optuna.load_study(study_name="j", storage=JournalStorage(JournalFileBackend(str(journal))))
    assert sorted(t.number for t in st.trials) == list(range(20))


def test_a_lost_scheduler_stops_the_campaign_and_keeps_its_rows(tmp_path):
    """The runs did not fail, the cluster did: one error, no failed rows, and a rerun resumes."""
    cluster = DaskCluster(2)
    ds = Dataset(tmp_path / "dask.csv")
    try:
        ex = DaskExecutor(cluster.address)

        def killer():  # the scheduler dies as soon as the first run is written
            while not (ds.path.exists() and len(ds.rows()) >= 1):
                time.sleep(0.05)
            cluster.scheduler.kill()

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        with pytest.raises(MeltcastError, match=r"lost the Dask scheduler .* after \d+ of 6 runs"):
            run_campaign(ds, BLENDS, [1], TINY, ex)
        th.join(timeout=30)
        ex.close()
    finally:
        cluster.stop()
    rows = ds.rows()
    assert 1 <= len(rows) < len(BLENDS) and all(r["status"] == "ok" for r in rows)
    again = run_campaign(ds, BLENDS, [1], TINY, LocalExecutor(1))
    assert again["skipped"] == len(rows) and again["ok"] == len(BLENDS) - len(rows)
    local = Dataset(tmp_path / "local.csv")
    run_campaign(local, BLENDS, [1], TINY, LocalExecutor(1))
    assert _summary(ds) == _summary(local)


def test_a_cluster_left_without_workers_is_one_line(cli_env, tmp_path):
    cluster = DaskCluster(2)
    try:
        cluster.kill_worker(0)
        cluster.kill_worker(1)
        cmd = [script("meltcast"), "campaign", "--scheduler", cluster.address, "--dataset",
               str(tmp_path / "x.csv"), "--n-space", "0"]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                             env={**cli_env, "MELTCAST_DASK_WORKER_WAIT": "2"})
        assert out.returncode == 2, out.stderr
        assert "has had no worker for over 2 s" in out.stderr and out.stderr.count("\n") == 1, out.stderr
        assert not (tmp_path / "x.csv").exists() or all(r["status"] == "ok" for r in Dataset(tmp_path / "x.csv").rows())
        bad = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                             env={**cli_env, "MELTCAST_DASK_WORKER_WAIT": "soon"})
        assert bad.returncode == 2 and "MELTCAST_DASK_WORKER_WAIT = 'soon'" in bad.stderr
    finally:
        cluster.stop()


class _FakeFuture:
    def __init__(self, status, value=None, exc=None):
        self.status, self._value, self._exc = status, value, exc

    def result(self):
        if self._exc is not None:
            raise self._exc
        return self._value

    def exception(self):
        return self._exc

    def release(self):
        pass


def test_whose_failure_it_is_comes_from_the_future_s_state(monkeypatch):
    """A task that raised (even an OSError of its own) is a failed run; a finished run whose
    result cannot be fetched (the scheduler died mid-fetch) stops the campaign, recorded as
    nothing. No cluster: the client and ``distributed.wait`` are stand-ins."""
    import distributed

    futures = iter([_FakeFuture("finished", value="row"), _FakeFuture("error", exc=PermissionError("cannot write")),
                    _FakeFuture("finished", exc=OSError("Connection reset by peer"))])
    order = []  # submission order, which the stand-in wait finishes them in

    class Client:
        status = "running"

        def submit(self, fn, *args, **kw):
            order.append(next(futures))
            return order[-1]

        def cancel(self, futs):
            pass

        def close(self, timeout=None):
            pass

    def one_at_a_time(fs, timeout=None, return_when=None):
        first = min(fs, key=order.index)
        return {first}, set(fs) - {first}

    monkeypatch.setattr(distributed, "wait", one_at_a_time)
    ex = DaskExecutor.__new__(DaskExecutor)
    ex.client, ex.address, ex.poll, ex.worker_wait = Client(), "tcp://fake:1", 0.01, 1.0
    gen = ex.run([(k, None, ()) for k in "abc"])
    assert next(gen) == ("a", "row", None)
    assert next(gen) == ("b", None, "PermissionError: cannot write")
    with pytest.raises(MeltcastError, match=r"lost the Dask scheduler tcp://fake:1 \(OSError: Connection reset by "
                                            r"peer\) after 2 of 3 runs"):
        next(gen)
