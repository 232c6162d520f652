"""Shared fixtures: every test that writes runs in its own temporary working directory."""

import os
import sys
from pathlib import Path

import pytest

#: most pytest-xdist workers ``-n auto`` starts (pyproject.toml's addopts): each runs its own DEM
#: scenes, Dask clusters and PostgreSQL servers, and more than four buys little on this suite
MAX_WORKERS = 4

ROOT = Path(__file__).resolve().parents[1]
#: the two-class example materials file (1 mm and 0.1 mm glass beads in a wax)
BEADS = ROOT / "examples" / "beads" / "beads.toml"


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core this process may run on (its affinity, which a CI
    container limits, not the host's core count), at most :data:`MAX_WORKERS`. On this project's
    2-core machine kind, two workers ran a fresh clone's suite in 412 s, while its tests' own
    durations add up to 792 s (2026-12-21)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


@pytest.fixture(autouse=True, scope="session")
def _one_numba_thread():
    """Run the DEM kernels on one thread: on a shared 2-core runner, OpenMP threads that wait
    for a busy core slow runs by orders of magnitude. Results do not depend on the thread count
    (tests/dem/test_pack.py checks that with 2 threads explicitly)."""
    import numba

    numba.set_num_threads(1)
    yield


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run the test with a fresh empty working directory (studies/ lands there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def cli_env():
    """Environment for subprocess runs of the console scripts."""
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def script(name: str) -> str:
    """Path of a console script installed beside the running interpreter."""
    p = Path(sys.executable).parent / name
    return str(p) if p.exists() else name
