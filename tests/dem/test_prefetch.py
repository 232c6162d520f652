"""The contact loop's prefetch hint changes no result: the same bits with it on and off."""

import numpy as np
from numba import njit

from meltcast.dem import kernels as K
from meltcast.dem.prefetch import prefetch_row
from tests.dem.test_threads import frictional_bed


@njit(cache=False)
def _sum_with_hints(a, b, idx):
    s = 0.0
    for k in range(idx.size):
        prefetch_row(a, idx[(k + 4) % idx.size])  # 2-D rows and 1-D elements, int64 and int32 indices
        prefetch_row(b, np.int32(idx[k]))
        s += a[idx[k], 1] * b[idx[k]]
    return s


def test_prefetch_row_compiles_for_rows_and_elements_and_returns_nothing():
    rng = np.random.default_rng(0)
    a, b = rng.random((50, 3)), rng.random(50)
    idx = rng.integers(0, 50, 200)
    assert _sum_with_hints(a, b, idx) == sum(a[i, 1] * b[i] for i in idx)


def test_forces_are_the_same_bits_with_and_without_prefetching():
    sim = frictional_bed(steps=3000)  # sliding and sticking contacts, rolling friction
    sim.sadh[:] = 0.05  # and adhesive pairs, in contact and within reach
    sim.params = sim.params._replace(adh=1.0, adh_reach=2e-6)
    start, nbr, hist, _ = sim._nl
    work = K.force_work(start, nbr)
    assert not work[-1]  # 324 spheres: below the threshold, so the hint is forced on below
    n = sim.srad.size
    out = []
    for ahead in (False, True):
        F, T, info, h, wh = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(3), hist.copy(), sim.whist.copy()
        w = K.force_work(start, nbr)[:-1] + (ahead,)
        for _ in range(3):  # the springs and the touch flags evolve between calls
            st = K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega, sim.mass,
                                  start, nbr, h, w, sim.walls, wh, sim.params, sim.t, F, T, info)
        out.append((F, T, h, wh, w[2], info, st))
    assert np.abs(out[0][0]).max() > 0
    for a, b in zip(*out):
        assert np.array_equal(a, b)
