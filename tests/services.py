"""Real services for the distributed tests, started on loopback by the tests themselves:
a PostgreSQL server (Debian's ``postgresql`` package) and a Dask scheduler with two workers.

Neither is ever skipped: without the PostgreSQL binaries the tests fail and say what to install
(``tests/system-deps.sh`` installs it; ``.ci/run`` runs that)."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_bin() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if found:
        return Path(found[-1]).parent
    exe = shutil.which("initdb")
    if exe:
        return Path(exe).parent
    pytest.fail("PostgreSQL server binaries (initdb, pg_ctl) not found: run tests/system-deps.sh "
                "(installs Debian's postgresql package)")


class Postgres:
    """A throwaway PostgreSQL cluster in a temporary folder, listening on 127.0.0.1 only."""

    def __init__(self):
        self.bin = _pg_bin()
        self.dir = Path(tempfile.mkdtemp(prefix="meltcast-pg-"))
        self.port = free_port()
        self.as_user = []
        if os.geteuid() == 0:  # initdb refuses to run as root: use the package's postgres user
            os.chmod(self.dir, 0o777)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        data = self.dir / "data"
        self._run([str(self.bin / "initdb"), "-D", str(data), "-U", "meltcast", "--auth=trust", "-E", "UTF8"])
        self._run([str(self.bin / "pg_ctl"), "-D", str(data), "-w", "-l", str(self.dir / "log"), "-o",
                   f"-h 127.0.0.1 -p {self.port} -k {self.dir}", "start"])
        self._run([str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "meltcast", "meltcast"])
        self.url = f"postgresql://meltcast@127.0.0.1:{self.port}/meltcast"  # as the README writes it

    def _run(self, cmd):
        p = subprocess.run(self.as_user + cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-500:]}")

    def stop(self):
        subprocess.run(self.as_user + [str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", "immediate",
                                       "stop"], capture_output=True)
        shutil.rmtree(self.dir, ignore_errors=True)


class DaskCluster:
    """``dask scheduler`` and two ``dask worker`` processes (one thread each) on loopback."""

    def __init__(self, n_workers: int = 2):
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="1",
                   PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                   NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
        dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
        self.scheduler = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", str(self.port),
                                                  "--dashboard-address", ":0"],
                                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.workers = [self._worker(env, i) for i in range(n_workers)]
        self.env = env
        self.wait_for(n_workers)

    def _worker(self, env, i):
        cmd = [sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1",
               "--nworkers", "1", "--name", f"w{i}", "--dashboard-address", ":0", "--no-nanny"]
        return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)

    def wait_for(self, n, timeout=60.0):
        from distributed import Client

        t0 = time.time()
        with Client(self.address, timeout=timeout) as c:
            while len(c.scheduler_info()["workers"]) < n:
                if time.time() - t0 > timeout:
                    raise RuntimeError(f"only {len(c.scheduler_info()['workers'])} of {n} Dask workers came up")
                time.sleep(0.2)

    def kill_worker(self, i=0):
        os.killpg(self.workers[i].pid, 9)
        self.workers[i].wait()

    def stop(self):
        for w in self.workers:
            if w.poll() is None:
                os.killpg(w.pid, 9)
        self.scheduler.terminate()
        self.scheduler.wait(timeout=20)
