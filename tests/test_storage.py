"""Opening study storage: processes that open a new storage at the same moment all succeed."""

import multiprocessing as mp

import pytest


def _open(url, barrier, q):
    from meltcast.errors import MeltcastError
    from meltcast.study.storage import open_storage as _open_storage

    barrier.wait()
    try:
        _open_storage(url)
        q.put("ok")
    except MeltcastError as exc:
        q.put(str(exc))


@pytest.mark.parametrize("rep", range(3))
def test_processes_opening_a_new_sqlite_storage_together_all_succeed(tmp_path, rep):
    # the race CI once hit: `optimize` creating studies/NAME.db while a reader opened it too,
    # and the loser failed on "UNIQUE constraint failed: alembic_version.version_num"
    url = f"sqlite:///{tmp_path / 'race.db'}"
    ctx = mp.get_context("spawn")
    n = 6
    barrier, q = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_open, args=(url, barrier, q)) for _ in range(n)]
    for p in procs:
        p.start()
    results = [q.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert results == ["ok"] * n, results
