"""Transparent huge pages for the DEM's large arrays (Linux with glibc 2.35 or later).

The kernels' big arrays (the neighbour list, its spring history, the per-pair reaction buffer:
about 1 kB a sphere) are allocated by Numba's runtime through ``malloc``. Where the kernel hands
out transparent huge pages only on request (``/sys/kernel/mm/transparent_hugepage/enabled`` set to
``madvise``, the usual default), ``malloc`` does not ask, so those arrays sit on 4 kB pages. A bed
of 10^5 spheres then spans far more memory than the TLB maps, and the contact loop waits on page
walks. NumPy asks for huge pages for its own large arrays; Numba's allocator does not.

glibc's tunable ``glibc.malloc.hugetlb=1`` makes ``malloc`` ask (``madvise(MADV_HUGEPAGE)``) for
the memory it maps (glibc manual, "Memory Allocation Tunables"). glibc reads tunables once, when
a process starts, so this module

- adds it to the environment of processes meltcast starts (:func:`enable_for_children`: the
  campaign's worker processes), and
- lets the ``meltcast`` command re-execute itself once with it before any work, for the commands
  that run DEM, and the DEM benchmark scripts likewise (:func:`reexec`).

Measured (``benchmarks/dem_scaling.py --skip-poly``, with and without the tunable alternated,
2026-12-19): one thread ran 1.54 and 1.63e6 particle-steps/s at N = 200,000 against 1.24 and
1.29e6 without, and was faster at N = 18,000 and 50,000 in every pair (docs/validation.md,
"Scale"). Set ``MELTCAST_HUGEPAGES=0`` to leave the environment alone. A tunable the user already
set for ``glibc.malloc.hugetlb`` is kept as it is.
"""

from __future__ import annotations

import os
import platform
import sys

__all__ = ["TUNABLE", "wanted", "environment", "enable_for_children", "reexec"]

TUNABLE = "glibc.malloc.hugetlb=1"
_KEY = "glibc.malloc.hugetlb"
_THP = "/sys/kernel/mm/transparent_hugepage/enabled"
#: set in the environment of a process that meltcast re-executed (no second re-exec)
_MARK = "MELTCAST_REEXEC"


def wanted() -> bool:
    """Whether asking for huge pages would change anything here: Linux, glibc >= 2.35, the kernel
    giving huge pages on request (``madvise``), and ``MELTCAST_HUGEPAGES`` not ``0``."""
    if os.environ.get("MELTCAST_HUGEPAGES", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    lib, ver = platform.libc_ver()
    try:
        major, minor = (int(v) for v in ver.split(".")[:2])
    except ValueError:
        return False
    if lib != "glibc" or (major, minor) < (2, 35):
        return False
    try:
        with open(_THP) as fh:
            return "[madvise]" in fh.read()
    except OSError:
        return False


def environment(env=None) -> dict | None:
    """``env`` (default ``os.environ``) with the tunable added, or None when nothing is to change
    (not :func:`wanted`, or ``glibc.malloc.hugetlb`` already set)."""
    env = dict(os.environ if env is None else env)
    have = env.get("GLIBC_TUNABLES", "")
    if not wanted() or any(t.split("=")[0] == _KEY for t in have.split(":") if t):
        return None
    env["GLIBC_TUNABLES"] = f"{have}:{TUNABLE}" if have else TUNABLE
    return env


def enable_for_children() -> None:
    """Put the tunable in ``os.environ``, so that processes started from now on have it."""
    env = environment()
    if env is not None:
        os.environ["GLIBC_TUNABLES"] = env["GLIBC_TUNABLES"]


def reexec(argv, script: str | None = None) -> None:
    """Replace this process, once, by itself with the tunable set: ``python -c
    'meltcast.cli.main()' ARGV`` (the ``meltcast`` command), or ``python SCRIPT ARGV`` (the
    benchmark scripts that run DEM in their own process). Nothing when the tunable is set
    already, not :func:`wanted`, or this process is a re-execution."""
    env = environment()
    if env is None or os.environ.get(_MARK):
        return
    env[_MARK] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    code = "import sys; from meltcast.cli import main; sys.exit(main())"
    head = [sys.executable, script] if script else [sys.executable, "-c", code]
    try:
        os.execve(sys.executable, [*head, *argv], env)
    except OSError:  # no interpreter to re-execute (an embedded Python): run without
        return
