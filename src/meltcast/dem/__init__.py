"""meltcast's discrete-element engine: Numba kernels, scenes, protocols and measurement.

- :mod:`.kernels` -- ``@njit(cache=True)`` kernels over flat arrays (contact loop, integrator)
- :mod:`.engine` -- :class:`~.engine.Simulation` state, materials, containers, stability guard
- :mod:`.insert` -- particle size draws from PSDs and random loose insertion
- :mod:`.measure` -- exact solid volumes in slabs, boxes and cylinders
- :mod:`.pack` -- the ``pour`` / ``tap`` / ``compress`` protocols and :func:`~.pack.pack`
"""

import os as _os

# Waiting OpenMP threads sleep instead of spinning: on a machine whose cores are busy a spinning
# waiter takes the core from the thread with work, and two threads fell below one (issue 12;
# benchmarks/dem_threads.py). Set before Numba starts its threading layer (its first parallel
# launch reads the environment), and only where the user has not chosen.
if "OMP_WAIT_POLICY" not in _os.environ and "GOMP_SPINCOUNT" not in _os.environ:
    _os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

import numba as _numba  # noqa: E402

# Numba picks its first available threading layer; the portable "workqueue" layer costs about
# 0.7 ms per parallel launch here, ten times a whole contact loop of 2,000 spheres. Prefer OpenMP
# (shipped with numba's wheels on Linux), then TBB, before it.
if getattr(_numba.config, "THREADING_LAYER", "default") == "default":
    _numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
