"""Huge pages asked of glibc's malloc for DEM processes (meltcast.hugepages)."""

import os
import subprocess
import sys

import pytest

import meltcast.hugepages as H


@pytest.fixture
def linux_madvise(monkeypatch):
    monkeypatch.setattr(H, "wanted", lambda: True)


def test_the_tunable_is_added_merged_or_left_alone(linux_madvise):
    assert H.environment({})["GLIBC_TUNABLES"] == H.TUNABLE
    # another tunable of the user's is kept, ours appended
    got = H.environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"})["GLIBC_TUNABLES"]
    assert got == "glibc.malloc.arena_max=2:" + H.TUNABLE
    # the user's own choice for the same tunable wins: nothing to change
    assert H.environment({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None


def test_nothing_changes_where_huge_pages_are_not_wanted(monkeypatch):
    monkeypatch.setattr(H, "wanted", lambda: False)
    assert H.environment({}) is None
    monkeypatch.undo()
    monkeypatch.setenv("MELTCAST_HUGEPAGES", "0")
    assert H.wanted() is False  # the switch, whatever the machine


def test_reexec_runs_once(linux_madvise, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "execve", lambda *a: calls.append(a))
    monkeypatch.setenv("MELTCAST_REEXEC", "1")  # already a re-executed process
    H.reexec(["pack"])
    assert calls == []
    monkeypatch.delenv("MELTCAST_REEXEC")
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    H.reexec(["pack", "--mono", "1"])
    (exe, args, env), = calls
    assert exe == sys.executable and args[-3:] == ["pack", "--mono", "1"]
    assert H.TUNABLE in env["GLIBC_TUNABLES"] and env["MELTCAST_REEXEC"] == "1"


@pytest.mark.skipif(not H.wanted(), reason="needs Linux, glibc >= 2.35 and huge pages on request")
def test_a_child_with_the_tunable_gets_huge_pages_for_numba_arrays():
    """The effect itself, where the machine offers it: a Numba-allocated 160 MB array."""
    code = ("import numba, numpy as np\n"
            "@numba.njit\ndef f(n):\n    a = np.empty(n)\n    a[:] = 1.0\n    return a\n"
            "a = f(20_000_000)\n"
            "print([int(l.split()[1]) for l in open('/proc/self/smaps_rollup') if 'AnonHuge' in l][0])")
    env = H.environment()
    got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert int(got.stdout) > 50_000  # kB
