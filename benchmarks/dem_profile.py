"""Where a DEM step spends its time (settled bed of the peers' mono scene, 1 thread).

    python benchmarks/dem_profile.py [N] [--no-sort]

Settles the scene, then times each kernel on the settled bed: the contact loop
(``compute_forces``), the member-to-body reduction (``body_loads``), a neighbour-list build, and
a whole ``run_steps`` step, and the integrator's two kernels (on copies, a zero step); what the
step costs beyond the parts timed alone is printed as the rest. A settled bed
rebuilds its list rarely; the pour that made it rebuilt every 50-60 steps, so the build's share
of a pour is also printed. Bodies are sorted by
position as ``pack`` and ``dem_throughput.py`` sort them (``--no-sort``: the generator's order).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent / "shared" / "peers"))


def _best(f, n):
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            f()
        best = min(best, (time.perf_counter() - t) / n)
    return best


def main():
    import common

    from meltcast.dem import kernels as K
    from meltcast.dem.engine import Container, Material, Simulation

    numba.set_num_threads(1)
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    N = int(args[0]) if args else 2000
    sort = "--no-sort" not in sys.argv
    d = 1e-3
    Vs = N * math.pi / 6 * d**3
    L = common.auto_L(Vs, d)
    H = Vs / (0.25 * L * L) + d
    pos, rad = common.make_spheres(N, 0, d, 1.0, L, H, 1)
    sim = Simulation.from_spheres(pos, rad, Material(density=1910.0), Container("periodic", (L, L)),
                                 spatial_sort=sort)
    sim.run(int(0.3 / sim.dt))  # settled
    pour_steps, pour_rebuilds = sim.steps, sim.rebuilds  # the pour that made the bed
    start, nbr, hist, ref = sim._nl
    F = np.zeros((N, 3))
    T = np.zeros((N, 3))
    info = np.zeros(3)
    work = K.force_work(start, nbr)
    t_forces = _best(lambda: K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega,
                                              sim.mass, start, nbr, hist, work, sim.walls, sim.whist, sim.params, sim.t, F, T,
                                              info), 200)
    t_loads = _best(lambda: K.body_loads(F, T, sim.sarm, sim.sbody, sim.mass, sim.params, sim.force, sim.torque), 200)
    t_build = _best(lambda: K.build_neighbours(sim.spos, sim.srad, sim.sbody, sim.params, start, nbr, hist), 10)
    s0, r0 = sim.steps, sim.rebuilds
    t0 = time.perf_counter()
    sim.run(2000)
    t_step = (time.perf_counter() - t0) / 2000
    per_build = (sim.steps - s0) / max(sim.rebuilds - r0, 1)
    n_contacts = int(np.count_nonzero(np.any(hist != 0, axis=1)))
    print(f"N = {N}{'' if sort else ' (unsorted)'}, list pairs = {nbr.size} ({nbr.size / N:.2f} per sphere), touching ~{n_contacts}")
    print(f"whole step        {1e6 * t_step:8.1f} us  ({N / t_step:.3g} particle-steps/s)")
    print(f"contact loop      {1e6 * t_forces:8.1f} us  {100 * t_forces / t_step:5.1f} %")
    print(f"body reduction    {1e6 * t_loads:8.1f} us  {100 * t_loads / t_step:5.1f} %")
    print(f"list build        {1e6 * t_build:8.1f} us  every {per_build:.0f} steps -> "
          f"{100 * t_build / per_build / t_step:5.1f} %")
    pour_every = pour_steps / max(pour_rebuilds, 1)
    print(f"  (in the pour that made this bed: {pour_rebuilds} rebuilds in {pour_steps} steps, one every "
          f"{pour_every:.0f}: at this build's cost {100 * t_build / pour_every / t_step:.1f} % of a settled step)")
    t_kd, t_lk = _integrator_times(sim, F, T)
    print(f"integrator: kick, drift, members {1e6 * t_kd:8.1f} us  {100 * t_kd / t_step:5.1f} %")
    print(f"integrator: loads, kick, checks  {1e6 * t_lk:8.1f} us  {100 * t_lk / t_step:5.1f} %  "
          f"(the member-to-body reduction above is part of it)")
    rest = t_step - t_forces - t_kd - t_lk - t_build / per_build
    print(f"rest              {1e6 * rest:8.1f} us  {100 * rest / t_step:5.1f} %  (the step less the parts timed "
          f"alone: mostly those parts running slower inside a step, where the others have used the caches)")


def _integrator_times(sim, F, T):
    """Best-of times of the integrator's two parallel kernels, on copies of the bed's arrays and
    with a zero step (the same work, nothing moves), taking the path ``run_steps`` takes."""
    from meltcast.dem import kernels as K

    start, nbr, hist, ref = sim._nl
    p = sim.params
    nb, ns = sim.pos.shape[0], sim.srad.size
    spheres = K.sphere_bodies(sim.rigid, sim.sbody, sim.soff, sim.sarm)
    mstart, mlist = K.counting_sort(sim.sbody, ns, nb)
    nch = min(K.STEP_CHUNKS, nb)
    cb = np.array([(c * nb) // nch for c in range(nch + 1)], np.int64)
    cmax, cst, clast, cval = np.zeros(nch), np.zeros(nch, np.int64), np.full(nch, -1, np.int64), np.zeros(nch)
    per = np.array([p.per_x, p.per_y, p.per_z])
    L = np.array([p.lx, p.ly, p.lz])
    img = [*K.image_scale(p.lx, p.per_x), *K.image_scale(p.ly, p.per_y), *K.image_scale(p.lz, p.per_z)]
    a = {k: getattr(sim, k).copy() for k in ("pos", "vel", "omega", "quat", "angmom", "force", "torque", "spos",
                                             "sarm")}
    inv_m, inv_i = 1.0 / sim.mass, 1.0 / sim.inertia[:, 0]

    def kd():
        K._kick_drift_chunks(cb, cmax, 0.0, 0.0, inv_m, inv_i, sim.rigid, a["pos"], a["vel"], a["omega"], a["quat"],
                             a["angmom"], sim.inertia, a["force"], a["torque"], per, L, mstart, mlist, sim.soff,
                             a["spos"], a["sarm"], ref, *img, spheres)

    def lk():
        K._load_kick_chunks(cb, 0.0, p.damp, p.v_max ** 2, p.gx, p.gy, p.gz, inv_m, inv_i, sim.rigid, sim.mass,
                            sim.inertia, a["vel"], a["omega"], a["quat"], a["angmom"], a["force"], a["torque"],
                            mstart, mlist, F, T, a["sarm"], cst, clast, cval, spheres)

    from meltcast.dem.engine import _parallel_chunks

    with _parallel_chunks(ns):
        return _best(kd, 200), _best(lk, 200)


if __name__ == "__main__":
    main()
