"""The contact loop's parallel scheme: any thread count gives the same bits, and the list may
store a pair under either of its spheres."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

from meltcast.dem import kernels as K
from meltcast.dem.engine import Container, Material, Simulation

ROOT = Path(__file__).resolve().parents[2]


def frictional_bed(steps=6000):
    """324 polydisperse spheres (radii 0.3-0.5 mm) thrown onto a floor, mu = 0.5, rolling
    friction 0.05: a bed with many sliding and sticking contacts after ``steps`` steps."""
    rng = np.random.default_rng(12)
    L = 0.006
    g = (np.arange(6) + 0.5) * 1.0e-3  # a 6 x 6 x 9 lattice of 1.0 mm cells, jittered
    pos = np.array([(x, y, z) for z in np.arange(9) * 1.0e-3 + 0.55e-3 for y in g for x in g])
    n = pos.shape[0]
    pos[:, :2] += rng.uniform(-0.04e-3, 0.04e-3, (n, 2))
    rad = rng.uniform(0.3e-3, 0.5e-3, n)
    sim = Simulation.from_spheres(pos, rad, Material(friction=0.5, rolling_friction=0.05),
                                  Container("periodic", (L, L)), spatial_sort=True)
    sim.vel[:] = rng.normal(size=(n, 3)) * 0.2
    sim.vel[:, 2] -= 0.4
    sim.run(steps)
    return sim


def digest(sim) -> str:
    h = hashlib.sha256()
    for a in (sim.pos, sim.vel, sim.omega, sim._nl[2], sim.whist):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def on_one_and_two_threads(make):
    """``make()`` run on one thread, then on two (where Numba has them); the caller's count kept."""
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = make()
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = make()
    finally:
        numba.set_num_threads(before)
    return one, two


def test_one_two_and_three_threads_give_bit_identical_beds():
    one, two = on_one_and_two_threads(frictional_bed)
    start, nbr, hist, _ = one._nl
    touching = int(np.count_nonzero(np.any(hist != 0, axis=1)))
    assert touching > one.n_particles  # a bed: more than one spring per sphere
    assert np.abs(one.omega).max() > 0
    np.testing.assert_array_equal(one.pos, two.pos)
    np.testing.assert_array_equal(one.omega, two.omega)
    np.testing.assert_array_equal(hist, two._nl[2])
    # three threads (more than this machine may have cores): a fresh process, since Numba's
    # thread count is fixed when its pool starts
    env = {**os.environ, "NUMBA_NUM_THREADS": "3"}
    code = ("import numba; numba.set_num_threads(3); from tests.dem.test_threads import frictional_bed, digest; "
            "print(numba.get_num_threads(), digest(frictional_bed()))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["3", digest(one)]


def _flip_owners(start, nbr, hist):
    """The same pairs with each one stored under its other sphere (spring seen from there)."""
    ns = start.size - 1
    owner = np.repeat(np.arange(ns), np.diff(start))
    new_owner, partner = nbr, owner
    order = np.lexsort((partner, new_owner))
    counts = np.bincount(new_owner, minlength=ns)
    start2 = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return start2, partner[order].astype(np.int64), -hist[order]


def test_forces_do_not_depend_on_which_sphere_owns_a_pair():
    rng = np.random.default_rng(3)
    n = 80
    pos = rng.random((n, 3)) * 0.004
    rad = rng.uniform(0.25e-3, 0.5e-3, n)
    sim = Simulation.from_spheres(pos, rad, Material(friction=0.4, rolling_friction=0.1),
                                  Container("periodic", (0.012, 0.012)), gravity=0.0, max_overlap=10.0)
    sim.vel[:] = rng.normal(size=(n, 3)) * 0.1
    sim.omega[:] = rng.normal(size=(n, 3)) * 50
    start, nbr, hist, _ = sim._nl
    hist[:] = rng.normal(size=hist.shape) * 1e-7  # springs, some past the Coulomb limit
    out = []
    for s, nb, h in ((start, nbr, hist.copy()), _flip_owners(start, nbr, hist.copy())):
        F = np.zeros((n, 3))
        T = np.zeros((n, 3))
        info = np.zeros(3)
        st = K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega, sim.mass, s, nb, h,
                              K.force_work(s, nb), sim.walls, sim.whist.copy(), sim.params, sim.t, F, T, info)
        out.append((F, T, info.copy(), st))
    (F1, T1, i1, s1), (F2, T2, i2, s2) = out
    assert np.abs(F1).max() > 0 and np.abs(T1).max() > 0
    scale_f = np.abs(F1).max()
    scale_t = np.abs(T1).max()
    np.testing.assert_allclose(F2, F1, rtol=0, atol=1e-12 * scale_f)
    np.testing.assert_allclose(T2, T1, rtol=0, atol=1e-12 * scale_t)
    assert s1 == s2 and i1[1] == i2[1]  # the worst overlap is the same whoever owns the pair


def test_force_work_is_the_transpose_of_the_list():
    start = np.array([0, 2, 3, 3, 4], np.int64)  # 0: 1, 3; 1: 2; 2: -; 3: 2
    nbr = np.array([1, 3, 2, 2], np.int64)
    rstart, rpos, pbuf, touch, sov, ahead = K.force_work(start, nbr)
    assert rstart.tolist() == [0, 0, 1, 3, 4]
    assert not ahead  # a short list: no prefetching
    # buffer rows by partner, in pair order: partner 1: pair 0; partner 2: pairs 2, 3; partner 3: pair 1
    assert rpos.tolist() == [0, 3, 1, 2]
    assert pbuf.shape == (4, K.PAIR_SLOTS) and touch.all() and sov.shape == (4,)


def test_the_governor_keeps_the_cheaper_thread_count_and_probes_the_other():
    from meltcast.dem.engine import ThreadGovernor

    def drive(cost, calls=40):
        g, seq, short = ThreadGovernor(2), [], []
        for _ in range(calls):
            n = g.next_threads()
            seq.append(n)
            short.append(g.probing)  # the engine shortens these calls
            g.record(n, cost(n, len(seq)))
        return seq, short

    def fixed(one, two):
        return lambda n, call: one if n == 1 else two

    busy, short = drive(fixed(1.0, 3.0))  # a busy core: two threads cost three times one
    assert busy[:2] == [2, 1]  # the first probe (second call) finds one thread cheaper ...
    assert set(busy[2:9]) == {1} and busy[9] == 2 and set(busy[10:17]) == {1}  # ... and keeps it
    # short: the first call, the probes, and the call that confirms the change after call 2
    assert [i for i, s in enumerate(short) if s] == [0, 1, 2, 9, 17, 25, 33]
    quiet, short = drive(fixed(1.0, 0.7))
    assert [i for i, n in enumerate(quiet) if n == 1] == [1, 9, 17, 25, 33]  # only the probes
    assert [i for i, s in enumerate(short) if s] == [0, 1, 9, 17, 25, 33]
    # one reading misread by noise decides nothing: two threads read dear once on a quiet
    # machine, or a probe of two threads read cheap once beside a busy process
    noisy, _ = drive(lambda n, call: 1.0 if n == 1 else (2.0 if call == 9 else 0.7))
    assert [i for i, n in enumerate(noisy) if n == 1] == [1, 9, 17, 25, 33]
    lucky, short = drive(lambda n, call: 1.0 if n == 1 else (0.5 if call == 10 else 3.0))
    assert [i for i, n in enumerate(lucky) if n == 2] == [0, 9, 17, 25, 33]  # the short calls only
    # a machine that gets busy is followed: two threads turn dear from call 20 on
    later, _ = drive(lambda n, call: 1.0 if n == 1 else (0.7 if call < 20 else 3.0))
    assert later[2:9] == [2] * 7  # quiet: two threads
    assert all(n == 1 for i, n in enumerate(later) if i >= 22 and i % 8 != 1)  # busy: one, but for probes
    one = ThreadGovernor(1)
    assert {one.next_threads() for _ in range(20)} == {1}


def test_a_run_gives_the_caller_its_thread_count_back():
    import numba

    before = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        want = numba.get_num_threads()
        sim = frictional_bed(steps=0)
        sim.run(200, chunk=10)  # 20 kernel calls: the governor probes (and may switch) inside the run
        assert numba.get_num_threads() == want
        assert sim._governor.calls >= 2  # it did probe the other count at least once
    finally:
        numba.set_num_threads(before)


def test_one_thread_runs_each_parallel_loop_in_one_piece_and_two_in_chunks(monkeypatch):
    """On one thread a claimed chunk is pure cost (~0.3 us each): the kernel calls see chunk size
    0 there, the dynamic chunks on more threads, and the caller's chunk size comes back."""
    seen = []
    real = K.run_steps

    def spy(*args):
        seen.append((numba.get_num_threads(), numba.get_parallel_chunksize()))
        return real(*args)

    monkeypatch.setattr(K, "run_steps", spy)
    before = numba.get_num_threads()
    prev = numba.set_parallel_chunksize(7)
    try:
        sim = frictional_bed(steps=0)
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            sim._governor = None
            sim.run(40, chunk=10)
        assert numba.get_parallel_chunksize() == 7
    finally:
        numba.set_num_threads(before)
        numba.set_parallel_chunksize(prev)
    dynamic = max(K.PAR_CHUNK_MIN, sim.srad.size // K.PAR_CHUNKS)
    assert (1, 0) in seen
    # (whether two threads ran at all is the governor's call: beside a busy core it keeps one)
    assert all(size == (0 if threads == 1 else dynamic) for threads, size in seen)


def clump_bed(steps=12000):
    """80 rods of three spheres and 80 single spheres dropped with random spins into a periodic
    box: rigid-body kicks, free rotation and members on every chunk of the parallel integrator."""
    from meltcast.dem.engine import BodyShape

    rng = np.random.default_rng(5)
    r = 0.4e-3
    c = np.zeros((3, 3))
    c[:, 0] = np.array([-1.0, 0.0, 1.0]) * 0.5e-3
    vol = 3 * 4 / 3 * np.pi * r**3 * 0.9
    rod = BodyShape(c, np.full(3, r), vol, (0.4 * vol * r**2, 1.3 * vol * r**2, 1.6 * vol * r**2))
    ball = BodyShape.sphere(r)
    L = 0.008
    g = (np.arange(4) + 0.5) * 2.0e-3  # cells wider than a rod: nothing overlaps at the start
    pos = np.array([(x, y, z) for z in np.arange(10) * 2.0e-3 + 1.0e-3 for y in g for x in g])
    n = pos.shape[0]
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    shapes = [rod if k % 2 == 0 else ball for k in range(n)]
    sim = Simulation.from_bodies(pos, q, shapes, Material(friction=0.4), Container("periodic", (L, L)),
                                 spatial_sort=True)
    sim.vel[:] = rng.normal(size=(n, 3)) * 0.1
    sim.set_angular_velocity(rng.normal(size=(n, 3)) * 50.0)
    sim.run(steps)
    return sim


def test_clumps_and_spheres_give_the_same_bits_on_one_and_two_threads():
    one, two = on_one_and_two_threads(clump_bed)
    assert np.count_nonzero(np.any(one._nl[2] != 0, axis=1)) > 150  # a bed in contact, not a falling cloud
    assert np.abs(one.angmom).max() > 0
    for a, b in ((one.pos, two.pos), (one.quat, two.quat), (one.angmom, two.angmom), (one.vel, two.vel),
                 (one._nl[2], two._nl[2])):
        np.testing.assert_array_equal(a, b)


def test_the_speed_guard_names_the_last_offending_body_on_any_thread_count():
    """The guard's flags are kept per chunk of bodies and read in chunk order: two runaway bodies
    far apart in the body order (different chunks) report the later one, as one serial loop did,
    on one thread and on two."""
    from meltcast.dem.engine import UnstableSimulationError

    def runaway():
        g = (np.arange(8) + 0.5) * 1.2e-3
        pos = np.array([(x, y, z) for z in np.arange(4) * 1.2e-3 + 0.6e-3 for y in g for x in g])  # 256 spheres
        sim = Simulation.from_spheres(pos, np.full(len(pos), 0.5e-3), Material(), Container("periodic", (9.6e-3, 9.6e-3)))
        v = 2.0 * sim.params.v_max
        sim.vel[10] = (v, 0.0, 0.0)
        sim.vel[200] = (0.0, 1.5 * v, 0.0)
        try:
            sim.run(10)
        except UnstableSimulationError as exc:
            return exc, sim
        raise AssertionError("the speed guard did not stop the run")

    (e1, s1), (e2, s2) = on_one_and_two_threads(runaway)
    for e, s in ((e1, s1), (e2, s2)):
        assert e.particle == 200 and "particle 200 reached" in str(e) and "\n" not in str(e)
        assert e.value > 2.0 * s.params.v_max  # the later body's speed (it started 1.5x the other's)
        assert np.all(np.isfinite(s.pos))


def _stat(path, rows):
    """A /proc/stat of the given per-CPU (user, nice, system, idle, iowait, irq, softirq) ticks."""
    tot = [sum(c) for c in zip(*rows)]
    lines = ["cpu  " + " ".join(map(str, tot)) + " 0 0 0"]
    lines += [f"cpu{i} " + " ".join(map(str, r)) + " 7 0 0" for i, r in enumerate(rows)]
    path.write_text("\n".join(lines + ["intr 12345 0", "ctxt 99"]) + "\n")


def test_the_foreign_load_is_the_busy_time_of_our_cpus_less_our_own(tmp_path):
    from meltcast.dem.engine import ForeignLoad

    f = tmp_path / "stat"
    clock = {"wall": 10.0, "own": 3.0}
    _stat(f, [(100, 0, 10, 500, 5, 0, 0), (200, 1, 20, 400, 5, 1, 1), (50, 0, 0, 900, 0, 0, 0)])
    load = ForeignLoad({0, 1}, path=f, wall=lambda: clock["wall"], own=lambda: clock["own"])
    tick = load.tick
    clock["wall"] += 0.01  # shorter than a reading: nothing read, the interval goes on
    assert load.sample() is None
    # one second on: cpu0 100 more ticks of user, cpu1 50 of system and 10 of irq, cpu2 (not
    # ours) fully busy; idle and iowait move too but are not busy time; we used 0.5 s of CPU
    clock["wall"], clock["own"] = 11.0, 3.5
    _stat(f, [(200, 0, 10, 520, 9, 0, 0), (200, 1, 70, 440, 5, 11, 1), (150, 0, 0, 900, 0, 0, 0)])
    assert load.sample() == pytest.approx(160 * tick - 0.5)
    clock["wall"], clock["own"] = 12.0, 9.0  # our own time above the machine's busy time: 0, not < 0
    assert load.sample() == 0.0


def test_the_foreign_load_sees_a_busy_process():
    import time

    from meltcast.dem.engine import ForeignLoad

    load = ForeignLoad.open()
    assert load is not None  # Linux: /proc/stat is readable
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)  # the hog has started
        load.sample()
        time.sleep(0.6)
        others = load.sample()
    finally:
        hog.kill()
        hog.wait()
    assert others >= 0.5  # the hog had a core (or most of one) while we slept


class _FakeLoad:
    def __init__(self, cpus, others):
        self.cpus, self.others, self.calls = frozenset(range(cpus)), others, 0

    def sample(self):
        self.calls += 1
        return self.others(self.calls)


def test_the_governor_leaves_cores_that_others_keep_busy():
    from meltcast.dem.engine import ThreadGovernor

    def drive(others, cost=lambda n: 1.0 if n == 1 else 0.7, calls=40, threads=2, cpus=2):
        g, seq, short = ThreadGovernor(threads, _FakeLoad(cpus, others)), [], []
        for _ in range(calls):
            n = g.next_threads()
            seq.append(n)
            short.append(g.probing)
            g.record(n, cost(n))
        return seq, short

    quiet, _ = drive(lambda call: 0.05)  # a quiet machine: as without a load reading
    assert [i for i, n in enumerate(quiet) if n == 1] == [1, 9, 17, 25, 33]
    # a busy core from the start: one thread after the first call, and no probes of two,
    # though two threads read cheaper (a reading the load says not to trust)
    busy, short = drive(lambda call: 1.0)
    assert busy[0] == 2 and set(busy[1:]) == {1}
    assert [i for i, s in enumerate(short) if s] == [0, 1]  # the first call and the confirming one
    # the hog stops at call 20: two threads again within the window's median (2 readings)
    freed, short = drive(lambda call: 1.0 if call < 20 else 0.0)
    assert set(freed[1:20]) == {1} and set(freed[21:25]) == {2}
    assert short[21]  # the first call on the freed core is a short one
    # a quarter of a core taken does not count; 16 cores with one taken: 15 threads or one
    assert 1 not in drive(lambda call: 0.25)[0][2:9]
    many, _ = drive(lambda call: 1.0, threads=16, cpus=16)
    assert many[0] == 16 and set(many[2:9]) == {15} and set(many) == {1, 15, 16}


def test_the_sphere_beds_short_integrator_path_gives_the_general_paths_bits():
    """run_steps takes _kick_drift_spheres / _load_kick_spheres where every body is one sphere at
    its centre; on such a bed, both halves of the step give the general path's bits."""
    sim = frictional_bed(steps=3000)
    assert K.sphere_bodies(sim.rigid, sim.sbody, sim.soff, sim.sarm)  # the bed run_steps takes it for
    nb, ns = sim.pos.shape[0], sim.srad.size
    start, nbr, hist, ref = sim._nl
    p = sim.params
    mstart, mlist = K.counting_sort(sim.sbody, ns, nb)
    cb = np.array([(c * nb) // 8 for c in range(9)], np.int64)
    per = np.array([p.per_x, p.per_y, p.per_z])
    L = np.array([p.lx, p.ly, p.lz])
    img = [*K.image_scale(p.lx, p.per_x), *K.image_scale(p.ly, p.per_y), *K.image_scale(p.lz, p.per_z)]
    rng = np.random.default_rng(5)
    sforce, storque = rng.normal(size=(ns, 3)) * 1e-3, rng.normal(size=(ns, 3)) * 1e-7
    dt = sim.dt
    out = []
    for spheres in (True, False):
        a = {k: getattr(sim, k).copy() for k in ("pos", "vel", "omega", "quat", "angmom", "force", "torque",
                                                   "spos", "sarm")}
        a["pos"][0, 0] = -1e-20  # a wrap through the periodic edge
        cmax, cst, clast, cval = np.zeros(8), np.zeros(8, np.int64), np.full(8, -1, np.int64), np.zeros(8)
        K._kick_drift_chunks(cb, cmax, 0.5 * dt, dt, 1 / sim.mass, 1 / sim.inertia[:, 0], sim.rigid, a["pos"],
                             a["vel"], a["omega"], a["quat"], a["angmom"], sim.inertia, a["force"], a["torque"], per,
                             L, mstart, mlist, sim.soff, a["spos"], a["sarm"], ref, *img, spheres)
        K._load_kick_chunks(cb, 0.5 * dt, 3.0, 1e-4, p.gx, p.gy, p.gz, 1 / sim.mass, 1 / sim.inertia[:, 0], sim.rigid,
                            sim.mass, sim.inertia, a["vel"], a["omega"], a["quat"], a["angmom"], a["force"],
                            a["torque"], mstart, mlist, sforce, storque, a["sarm"], cst, clast, cval, spheres)
        out.append((a, cmax, cst, clast, cval))
    (a1, *r1), (a2, *r2) = out
    assert 0.0 <= a1["pos"][0, 0] < L[0]
    assert (r1[2] >= 0).any()  # the tight speed guard tripped somewhere: its flags compared too
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)
    for x, y in zip(r1, r2):
        np.testing.assert_array_equal(x, y)
