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


def _clear_stale_kernel_caches(package_dir=None, cache_dir=None) -> list:
    """Drop this package's Numba caches when any of its sources changed.

    Numba keys a cached kernel on the content of the kernel's own file only (extending the key
    to the files it calls is numba/numba#8396, still open): after a change to
    ``neighbours.py``, ``kernels.run_steps`` (which builds the list inside the time loop) would
    load its cached machine code and keep running the old neighbour search. One stamp over every
    source of this package, kept beside the caches, makes any change recompile every kernel
    once. Caches elsewhere (``NUMBA_CACHE_DIR``) are cleared the same way; where neither is
    writable Numba caches in the user's cache directory, which this does not reach.
    ``package_dir`` (default: this package) and ``cache_dir`` (default: Numba's
    ``NUMBA_CACHE_DIR``) are for tests. Returns the cache folders it cleared.
    """
    import hashlib
    import os
    from pathlib import Path

    here = Path(package_dir) if package_dir else Path(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for f in sorted(here.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    stamp_text = h.hexdigest()
    dirs = [here / "__pycache__"]
    user = cache_dir if cache_dir is not None else _numba.config.CACHE_DIR
    if user:  # numba's subfolder there for this package's files
        dirs.append(Path(user) / f"{here.name}_{hashlib.sha1(str(here).encode()).hexdigest()}")
    cleared = []
    for d in dirs:
        stamp = d / "meltcast-dem-sources.sha256"
        try:
            if stamp.read_text() == stamp_text:
                continue
        except OSError:
            pass
        try:
            for f in d.glob("*.nb[ic]"):
                f.unlink(missing_ok=True)  # numba treats a cache file gone under it as a miss
            d.mkdir(parents=True, exist_ok=True)
            tmp = d / f"{stamp.name}.{os.getpid()}"
            tmp.write_text(stamp_text)
            os.replace(tmp, stamp)
            cleared.append(d)
        except OSError:  # read-only install: nothing cached there to go stale
            pass
    return cleared


_clear_stale_kernel_caches()
