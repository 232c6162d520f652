"""Ctrl-C during a DEM run: delivered between kernel calls, never inside compiled code.

Before the fix a ``pack`` on two threads interrupted with SIGINT died with a segmentation fault
in about half the tries (the result tuple of the kernel call was corrupt after a
KeyboardInterrupt raised inside Numba's dispatcher).
"""

import os
import select
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from meltcast.dem.engine import Container, Material, Simulation

R = 0.5e-3

# The real CLI, with a marker on stdout once the engine starts stepping (stderr stays the CLI's).
_CLI = r"""
import sys
import meltcast.dem.engine as E
_run = E.Simulation.run
def run(self, *a, **k):
    if not getattr(E, "_told", False):
        E._told = True
        print("stepping", flush=True)
    return _run(self, *a, **k)
E.Simulation.run = run
from meltcast.cli import main
sys.exit(main(sys.argv[1:]))
"""


def small_bed(n=60, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.random(n) * 0.008 + 0.001, rng.random(n) * 0.008 + 0.001,
                           R + np.arange(n) * 1.1 * R])
    return Simulation.from_spheres(pos, np.full(n, R), Material(friction=0.5, rolling_friction=0.05),
                                   Container("periodic", (0.01, 0.01)))


@pytest.fixture(scope="module")
def warm_kernels():
    """Compile (or load) the cached kernels here, so the subprocesses start stepping at once."""
    small_bed(5).run(3)


def test_how_steps_are_split_into_kernel_calls_does_not_change_the_result():
    a, b = small_bed(), small_bed()
    a.run(3000)
    for _ in range(30):
        b.run(100, chunk=7)  # many short calls, of odd lengths
    assert a.steps == b.steps == 3000
    assert np.abs(a.vel).max() > 0
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.omega, b.omega)
    assert a.time == b.time


def test_sigint_in_process_ends_the_run_between_kernel_calls():
    sim = small_bed()
    sim.run(10)
    before = signal.getsignal(signal.SIGINT)
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            sim.run(10**8)
    finally:
        timer.cancel()
    assert signal.getsignal(signal.SIGINT) is before  # the run put the caller's handler back
    assert 10 < sim.steps < 10**8
    # the state is consistent: the run goes on from where it stopped
    steps = sim.steps
    sim.run(20)
    assert sim.steps == steps + 20
    assert np.all(np.isfinite(sim.pos))


@pytest.mark.parametrize("delays", [(0.05, 0.4, 0.9)])
def test_ctrl_c_on_two_threads_exits_130_with_one_line_every_time(warm_kernels, delays, cli_env):
    env = dict(cli_env, PYTHONFAULTHANDLER="1")  # a crash would print a native-level report
    for delay in delays:
        p = subprocess.Popen([sys.executable, "-c", _CLI, "pack", "--mono", "1", "--n-particles", "2000",
                              "--threads", "2", "--quiet"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, env=env, text=True)
        try:
            ready, _, _ = select.select([p.stdout], [], [], 120)
            assert ready, "pack did not start stepping"
            assert p.stdout.readline().strip() == "stepping"
            threading.Event().wait(delay)  # inside the kernels by now
            assert p.poll() is None, "pack finished before it could be interrupted"
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        lines = err.strip().splitlines()
        assert p.returncode == 130, (delay, p.returncode, err[-2000:])
        assert len(lines) == 1 and lines[0].startswith("meltcast: interrupted"), (delay, err)
