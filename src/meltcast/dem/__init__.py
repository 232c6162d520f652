"""meltcast's discrete-element engine: Numba kernels, scenes, protocols and measurement.

- :mod:`.kernels` -- ``@njit(cache=True)`` kernels over flat arrays (contact loop, integrator)
- :mod:`.engine` -- :class:`~.engine.Simulation` state, materials, containers, stability guard
- :mod:`.insert` -- particle size draws from PSDs and random loose insertion
- :mod:`.measure` -- exact solid volumes in slabs, boxes and cylinders
- :mod:`.pack` -- the ``pour`` / ``tap`` / ``compress`` protocols and :func:`~.pack.pack`
"""

# OpenMP's wait policy is left at GNU's default (spin a while, then sleep): measured with
# benchmarks/dem_threads.py on this project's 2-core machine kind, sleeping waiters
# (OMP_WAIT_POLICY=PASSIVE) lost the 2-thread gain on a quiet machine (a step holds several
# parallel launches, each paying a wake-up) and gained nothing beside a busy process, where the
# dynamic scheduling of the force loop (engine.Simulation.run) is what keeps 2 threads near 1.
import numba as _numba

# Numba picks its first available threading layer; the portable "workqueue" layer costs about
# 0.7 ms per parallel launch here, ten times a whole contact loop of 2,000 spheres. Prefer OpenMP
# (shipped with numba's wheels on Linux), then TBB, before it.
if getattr(_numba.config, "THREADING_LAYER", "default") == "default":
    _numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
