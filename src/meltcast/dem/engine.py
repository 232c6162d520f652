"""The DEM engine's state and stepping, between the Numba kernels and the protocols.

A :class:`Simulation` owns flat arrays (bodies, member spheres, neighbour list, springs), the
named kernel parameters (:class:`~meltcast.dem.kernels.Params`, built by :func:`kernel_params`
and changed by :meth:`Simulation.set_params`), the clock and the walls; :meth:`Simulation.run`
advances it in chunks of kernel steps and turns a kernel status flag into
:class:`UnstableSimulationError`, so a run never returns NaN or a silently exploded packing.

Ctrl-C
------
SIGINT (and SIGTERM, which the command line turns into :class:`~meltcast.errors.Terminated`) is
held back (``pthread_sigmask``) while a kernel runs and delivered between two kernel
calls, where the state is consistent, as a plain :class:`KeyboardInterrupt`: a signal that lands
inside Numba's dispatcher or an OpenMP parallel region could otherwise leave an exception set
under compiled code (a ``SystemError``) or crash a threaded run. Kernel calls last about
:data:`INTERRUPT_LATENCY_S` each, so an interrupt is answered that fast.

Units: SI throughout (m, kg, s, Pa). Materials: :class:`Material`. Containers:
:class:`Container` (``periodic`` in x and y with a floor, ``box`` with side walls, ``cylinder``,
or ``cube`` periodic in all three axes for ``compress``).

Time step
---------
``dt = dt_scale * dt_fraction * T_R`` with the Rayleigh time of the smallest sphere
``T_R = pi r sqrt(rho / G) / (0.1631 nu + 0.8766)`` (Li, Xu & Thornton, Powder Technol. 160
(2005) 219; the usual DEM stability bound) and ``dt_fraction = 0.2`` as in the peer scripts; for
the linear law the bound is ``T_c / 50`` with ``T_c = pi sqrt(m_min / k_n)``.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from meltcast.errors import MeltcastError, is_interrupt
from meltcast.dem import kernels as K

__all__ = ["Material", "Container", "BodyShape", "Simulation", "UnstableSimulationError", "rayleigh_time",
           "kernel_params"]

G_EARTH = 9.81

#: Wall time a kernel call aims at, s: how long a Ctrl-C may wait for the kernel to return.
INTERRUPT_LATENCY_S = 0.2


def kernel_params(**fields) -> K.Params:
    """The kernels' :class:`~meltcast.dem.kernels.Params`, every field a ``float`` (the one place
    they are built: a field given as an ``int`` or a NumPy scalar would make Numba compile and
    cache another copy of every kernel). Fields not given are 0.0.

    Raises
    ------
    MeltcastError
        For a name that is not a field, or a value that is not a finite number.
    """
    unknown = sorted(set(fields) - set(K.Params._fields))
    if unknown:
        raise MeltcastError(f"unknown kernel parameter {unknown[0]!r}; known: {', '.join(K.Params._fields)}")
    values = {}
    for name in K.Params._fields:
        v = fields.get(name, 0.0)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise MeltcastError(f"kernel parameter {name} = {v!r} is not a number") from None
        if not math.isfinite(v):
            raise MeltcastError(f"kernel parameter {name} = {v!r} must be finite")
        values[name] = v
    return K.Params(**values)


class _DeferredInterrupt:
    """Ctrl-C (and SIGTERM) deferred to the gaps between kernel calls (see the module's "Ctrl-C"
    note).

    Within ``with _DeferredInterrupt() as di:`` a SIGINT or SIGTERM only records itself (a Python
    handler that raises nothing, so no exception can be set while Numba's dispatcher boxes a
    kernel's result), ``with di.held():`` blocks them on this thread around one kernel call, and
    :meth:`check` calls the handler that was installed before (Python's default for SIGINT
    raises :class:`KeyboardInterrupt`; the command line's for SIGTERM raises
    :class:`~meltcast.errors.Terminated`) once the state is consistent. A no-op off the main
    thread, and for a signal not handled by a Python function (ignored, or the OS default).
    """

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self._hit = None
        self._old = {}  # signal -> the Python handler it had, for the signals taken over

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self._SIGNALS:
                old = signal.getsignal(sig)
                if callable(old):
                    self._old[sig] = old
                    signal.signal(sig, self._record)
        return self

    def _restore(self) -> dict:
        old, self._old = self._old, {}
        for sig, handler in old.items():
            signal.signal(sig, handler)
        return old

    def __exit__(self, *exc):
        self.check()  # an interrupt that came during the last call
        self._restore()
        return False

    def _record(self, signum, frame):
        if self._hit is None:
            self._hit = (signum, frame)

    @contextlib.contextmanager
    def held(self):
        """Block the signals taken over on this thread for one kernel call. Threads Numba starts
        inside (its OpenMP pool on the first parallel launch) inherit the mask and never take them
        either."""
        if not (self._old and hasattr(signal, "pthread_sigmask")):
            yield
            return
        old = signal.pthread_sigmask(signal.SIG_BLOCK, set(self._old))
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)  # a pending signal is recorded now

    def check(self) -> None:
        """Act on a recorded signal: call its previous handler (raises KeyboardInterrupt or
        Terminated)."""
        hit, self._hit = self._hit, None
        if hit is not None and hit[0] in self._old:
            handler = self._restore()[hit[0]]
            handler(*hit)


def _check_periodic_fit(rmax: float, skin: float, lengths, periodic, grown: bool = False) -> None:
    """The minimum-image convention: along each periodic axis the length must exceed twice a
    pair's reach (two bodies of bounding radius ``rmax`` plus the Verlet skin), or a contact
    would be counted through one image only. ``grown``: the bodies reached ``rmax`` by growing
    (:meth:`Simulation.scale_radii`), which the message says."""
    for L, per in zip(lengths, periodic):
        if per and 2 * rmax + skin >= 0.5 * L:
            need = f"(needs more than {2e3 * (2 * rmax + skin):.3g} mm)"
            if grown:
                raise MeltcastError(f"particles grown to diameter {2e3 * rmax:.3g} mm no longer fit the periodic "
                                    f"length {L * 1e3:.3g} mm {need}")
            raise MeltcastError(f"periodic length {L * 1e3:.3g} mm is too small for particles of diameter "
                                f"{2e3 * rmax:.3g} mm {need}")


def morton_key(cells) -> np.ndarray:
    """Z-curve keys of ``(n, 3) int`` non-negative cell indices (21 bits an axis), ``(n,) uint64``:
    bit ``b`` of axis ``a`` goes to bit ``3 b + a``, so nearby cells get nearby keys."""
    c = np.asarray(cells, dtype=np.uint64)
    key = np.zeros(c.shape[0], dtype=np.uint64)
    one = np.uint64(1)
    for b in range(21):
        for a in range(3):
            key |= ((c[:, a] >> np.uint64(b)) & one) << np.uint64(3 * b + a)
    return key


class ForeignLoad:
    """Cores that other processes keep busy, read from Linux's ``/proc/stat`` between two calls.

    ``/proc/stat`` counts, per CPU, the time spent busy (user, nice, system, irq and softirq
    columns; see ``proc(5)``) in clock ticks of ``os.sysconf("SC_CLK_TCK")`` s. Over the CPUs
    this process may run on (``os.sched_getaffinity``), that busy time less this process's own
    CPU time (``time.process_time``, all threads, spinning OpenMP waiters included) over the same
    wall interval is what other processes took, in cores. Ticks are sampled, so a reading over
    0.2 s is good to about 0.1 core; :meth:`sample` reads nothing over intervals shorter than
    :attr:`min_interval_s`. :meth:`open` gives ``None`` where the file cannot be read (not Linux).
    """

    #: shortest interval read, s (a few ticks on every CPU)
    min_interval_s = 0.05

    def __init__(self, cpus, path="/proc/stat", wall=time.perf_counter, own=time.process_time):
        self.cpus = frozenset(int(c) for c in cpus)
        self.path = path
        self.tick = 1.0 / os.sysconf("SC_CLK_TCK")
        self._wall, self._own = wall, own  # clocks: wall time and this process's CPU time, s
        self.restart()

    @classmethod
    def open(cls) -> "ForeignLoad | None":
        try:
            return cls(os.sched_getaffinity(0))
        except (AttributeError, OSError, ValueError):
            return None

    def _read(self):
        busy = 0
        with open(self.path, "rb") as f:
            for line in f:
                if not line.startswith(b"cpu"):
                    break
                name, *cols = line.split()
                if name != b"cpu" and int(name[3:]) in self.cpus:
                    c = [int(x) for x in cols[:7]]  # user nice system idle iowait irq softirq
                    busy += c[0] + c[1] + c[2] + c[5] + c[6]
        return self._wall(), busy * self.tick, self._own()

    def restart(self) -> None:
        """Read from now on (the time since the last reading, e.g. between two runs, is dropped)."""
        self._last = self._read()

    def sample(self) -> "float | None":
        """Cores other processes kept busy since the last reading (``None``: too short to read)."""
        now = self._read()
        wall = now[0] - self._last[0]
        if wall < self.min_interval_s:
            return None
        others = ((now[1] - self._last[1]) - (now[2] - self._last[2])) / wall
        self._last = now
        return max(0.0, others)


class ThreadGovernor:
    """Chooses, kernel call by kernel call, between the requested thread count (fewer where
    other processes keep cores busy) and one thread.

    Measured on this project's 2-core machine kind (``benchmarks/dem_threads.py``), two threads
    run 1.4x one thread on a quiet machine but fall to 0.4-0.5x beside one busy process (a
    descheduled thread holds up every parallel launch of a step). Since results are identical
    for any thread count, the run may switch at any call.

    Two readings decide. Where the machine's load can be read (``load``, a
    :class:`ForeignLoad`), the cores that other processes keep busy (the median of the latest
    :attr:`window` readings; a core counts from :attr:`busy_core` of one) are not used: the
    count is capped at the free cores, and with one free core there is nothing to probe. Under
    that cap, the second call and every :attr:`probe_every`-th after it run with the other count,
    and the count with the lower per-step cost (the median of its latest :attr:`window` readings)
    is kept, which catches what the load does not show (a bed too small to share, a slow core).
    Probes are short calls (:attr:`probe_fraction` of one), and so are the first call and the
    first after a change, so that a probe misread by noise costs little.
    """

    probe_every = 8
    #: a probe call runs this fraction of a normal call's steps, so that probing the slower
    #: count costs about 1/64 of the run rather than 1/8 (estimated: with one thread at half
    #: the speed of two, full-length probes every 8th call cost two threads about 11 %)
    probe_fraction = 0.125

    #: each count's cost is the median of its latest readings (a single reading misread by
    #: noise, e.g. a probe that ran while a competing process happened to sleep, decides nothing)
    window = 3

    #: a core counts as taken by others from this fraction of it on (spinning waiters stall a
    #: parallel launch whenever the core they share is given to the other process)
    busy_core = 0.3

    def __init__(self, threads: int, load: "ForeignLoad | None" = None):
        self.threads = int(threads)
        self.top = self.threads  # the larger count in play: the requested one, or fewer where cores are taken
        self.current = self.threads
        self.calls = 0
        self.probing = False
        self.readings: dict[int, list[float]] = {}
        self.load = load if self.threads > 1 else None
        self.others: list[float] = []
        self.steps_on: dict[int, int] = {}
        self._confirm = False

    @property
    def cost(self) -> dict[int, float]:
        """Per-step cost of each count read so far, s: the median of its latest readings."""
        return {n: float(np.median(r)) for n, r in self.readings.items()}

    def next_threads(self) -> int:
        """Thread count for the next kernel call (:attr:`probing` says whether it is a short one).

        Short calls: the first (the requested count), the probes, and the first call after a
        change (a wrong change then costs a short call, not a whole one)."""
        self.probing = False
        if self.threads <= 1:
            return 1
        self.calls += 1
        if self.calls == 1 or self._confirm:
            self._confirm = False
            self.probing = True
            return self.current
        if self.top > 1 and self.calls % self.probe_every == 2:  # probe the count not in use (first on call 2)
            self.probing = True
            return 1 if self.current == self.top else self.top
        return self.current

    def record(self, threads: int, seconds_per_step: float, steps: int = 0) -> None:
        """Cost of the call just made (and the load beside it); keep the cheaper count allowed.
        ``steps``: how many it ran, added to :attr:`steps_on` (steps run on each count so far)."""
        self.steps_on[threads] = self.steps_on.get(threads, 0) + int(steps)
        r = self.readings.setdefault(threads, [])
        r.append(seconds_per_step)
        del r[:-self.window]
        if self.load is not None:
            o = self.load.sample()
            if o is not None:
                self.others.append(o)
                del self.others[:-self.window]
                free = len(self.load.cpus) - float(np.median(self.others))
                top = max(1, min(self.threads, int(free + 1.0 - self.busy_core)))
                if top != self.top:  # the load changed: go to the new top at once (freed cores are tried)
                    for n in [n for n in self.readings if n > 1]:
                        del self.readings[n]  # read under another load: stale
                    self._confirm = top != self.current
                    self.top = self.current = top
                    return
        if self.top > 1 and 1 in self.readings and self.top in self.readings:
            cost = self.cost
            best = 1 if cost[1] < cost[self.top] else self.top
            if best != self.current:
                self._confirm = True
            self.current = best


@contextlib.contextmanager
def _threads_restored(n: int):
    """Give the caller back ``n`` Numba threads, whatever the governor chose meanwhile."""
    import numba

    try:
        yield
    finally:
        if numba.get_num_threads() != n:
            numba.set_num_threads(n)


def _chunk_size(ns: int, threads: int) -> int:
    """The chunk size of the kernels' parallel loops over ``ns`` spheres on ``threads`` threads:
    dynamic chunks (:data:`~meltcast.dem.kernels.PAR_CHUNKS`) on more than one, one piece (0)
    on one, where a claimed chunk is pure cost (~0.3 us each)."""
    return max(K.PAR_CHUNK_MIN, ns // K.PAR_CHUNKS) if threads > 1 else 0


@contextlib.contextmanager
def _parallel_chunks(ns: int):
    """The chunk size of :func:`_chunk_size` for the current thread count while inside (a
    caller that changes the count inside sets it again); the caller's chunk size comes back after."""
    import numba

    prev = numba.set_parallel_chunksize(_chunk_size(ns, numba.get_num_threads()))
    try:
        yield
    finally:
        numba.set_parallel_chunksize(prev)


class UnstableSimulationError(MeltcastError):
    """The simulation went unstable: a non-finite value, an excessive overlap, or energy growth.

    Attributes: ``particle`` (sphere/body index), ``value`` (overlap ratio or speed), ``step``,
    ``dt`` and ``stable_dt`` (a step that would be stable).
    """

    def __init__(self, message, *, particle=-1, value=float("nan"), step=0, dt=float("nan"),
                 stable_dt=float("nan")):
        super().__init__(message)
        self.particle, self.value, self.step, self.dt, self.stable_dt = particle, value, step, dt, stable_dt


@dataclass(frozen=True)
class Material:
    """Contact material of particles and walls (one material per scene).

    Parameters
    ----------
    density : float
        Particle density, kg/m^3 (HMX: 1905).
    youngs_modulus : float
        E, Pa. Softened far below the crystal's (~15 GPa) as is usual for packing: a packing's
        geometry barely depends on E once overlaps stay below ~1 % of a radius, while the time
        step grows as E^-1/2. Default 5 MPa, the peer scripts' value.
    poisson : float
        nu.
    restitution : float
        Normal (and tangential) coefficient of restitution e, in (0, 1].
    friction : float
        Sliding friction coefficient between particles, mu >= 0.
    rolling_friction : float
        Rolling resistance coefficient mu_r >= 0 (0: none).
    wall_friction : float or None
        Sliding friction against walls (None: same as ``friction``).
    law : {"hertz", "linear"}
    kn : float or None
        Normal stiffness of the linear law, N/m (default: the Hertz stiffness of two smallest
        spheres at 1 % overlap).
    kt_ratio : float
        k_t / k_n of the linear law (2/7 gives equal normal and tangential periods for spheres).
    """

    density: float = 1905.0
    youngs_modulus: float = 5e6
    poisson: float = 0.3
    restitution: float = 0.5
    friction: float = 0.5
    rolling_friction: float = 0.0
    wall_friction: float | None = None
    law: str = "hertz"
    kn: float | None = None
    kt_ratio: float = 2.0 / 7.0

    def __post_init__(self):
        checks = [("density", self.density > 0), ("youngs_modulus", self.youngs_modulus > 0),
                  ("poisson", -1 < self.poisson < 0.5), ("restitution", 0 < self.restitution <= 1),
                  ("friction", self.friction >= 0), ("rolling_friction", self.rolling_friction >= 0)]
        for name, ok in checks:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
                raise MeltcastError(f"material {name} = {v!r} is out of range")
        if self.law not in ("hertz", "linear"):
            raise MeltcastError(f"contact law {self.law!r}: expected 'hertz' or 'linear'")

    @property
    def shear_modulus(self) -> float:
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson))

    @property
    def e_star(self) -> float:
        """Effective modulus of two like bodies, E* = E / (2 (1 - nu^2))."""
        return self.youngs_modulus / (2.0 * (1.0 - self.poisson**2))

    @property
    def g_star(self) -> float:
        """Effective shear modulus of two like bodies, G* = E / (4 (2 - nu)(1 + nu))."""
        return self.youngs_modulus / (4.0 * (2.0 - self.poisson) * (1.0 + self.poisson))

    @property
    def beta(self) -> float:
        """ln e / sqrt(ln^2 e + pi^2) (<= 0)."""
        le = math.log(self.restitution)
        return le / math.sqrt(le * le + math.pi**2)


def rayleigh_time(radius: float, material: Material) -> float:
    """Rayleigh wave time ``pi r sqrt(rho/G) / (0.1631 nu + 0.8766)``, s."""
    nu = material.poisson
    return math.pi * radius * math.sqrt(material.density / material.shear_modulus) / (0.1631 * nu + 0.8766)


@dataclass(frozen=True)
class BodyShape:
    """A rigid body's member spheres in its principal frame, with the true mass properties.

    ``centres (m, 3)`` and ``radii (m,)`` in metres; ``volume`` (m^3) and principal ``inertia``
    (3,) per unit density (m^5) of the *true* shape, so that overlapping members do not count
    mass twice. A single sphere at the origin is integrated as an isotropic sphere.
    """

    centres: np.ndarray
    radii: np.ndarray
    volume: float
    inertia: tuple

    @classmethod
    def sphere(cls, r: float) -> "BodyShape":
        v = 4.0 / 3.0 * math.pi * r**3
        i = 0.4 * v * r * r
        return cls(np.zeros((1, 3)), np.array([r]), v, (i, i, i))

    @property
    def is_sphere(self) -> bool:
        return self.radii.size == 1 and not np.any(self.centres)

    @property
    def bounding_radius(self) -> float:
        return float(np.max(np.linalg.norm(self.centres, axis=1) + self.radii))


def _quat_matrix(q) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z): body -> world."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class Container:
    """Where particles pack: the one description of a container, read by insertion
    (:func:`meltcast.dem.insert.insert_random`), the engine (walls, periodic lengths) and the
    measurement (:func:`meltcast.dem.measure.measure_packing`).

    Parameters
    ----------
    kind : {"periodic", "box", "cylinder", "cube"}
        ``periodic``: x and y periodic with period ``size = (Lx, Ly)``, floor at z = 0.
        ``box``: walls at x = 0, Lx and y = 0, Ly, floor at z = 0. ``cylinder``: inner wall of
        diameter ``size[0]`` around the z axis, floor at z = 0. ``cube``: periodic in x, y, z
        with side ``size[0]`` (no walls, no gravity; for ``compress``).
    size : tuple of float
        Metres: ``(Lx, Ly)`` for ``periodic`` and ``box``; ``(D,)`` for ``cylinder`` and ``(L,)``
        for ``cube`` (a bare number stands for that one-tuple). Stored as a tuple of floats.
    """

    kind: str
    size: tuple

    #: The kinds of container (not a dataclass field: no annotation).
    KINDS = ("periodic", "box", "cylinder", "cube")

    def __post_init__(self):
        if self.kind not in self.KINDS:
            raise MeltcastError(f"container kind {self.kind!r} is not one of {', '.join(self.KINDS)}")
        pair = self.kind in ("periodic", "box")
        what = ("a pair (Lx, Ly)" if pair else
                "its inner diameter (D,)" if self.kind == "cylinder" else "its side (L,)")
        raw = self.size
        if not pair and isinstance(raw, (int, float, np.integer, np.floating)):
            raw = (raw,)
        try:
            size = tuple(float(s) for s in raw)
        except (TypeError, ValueError):
            raise MeltcastError(f"{self.kind} size must be {what} in metres, got {self.size!r}") from None
        if len(size) != (2 if pair else 1):
            raise MeltcastError(f"{self.kind} size must be {what} in metres, got {self.size!r}")
        if not all(math.isfinite(s) and s > 0 for s in size):
            raise MeltcastError(f"{self.kind} size {self.size!r} must be > 0 (metres)")
        object.__setattr__(self, "size", size)

    @property
    def periodic_axes(self) -> tuple[bool, bool, bool]:
        return {"periodic": (True, True, False), "box": (False, False, False),
                "cylinder": (False, False, False), "cube": (True, True, True)}[self.kind]

    @property
    def cross_section(self) -> float:
        """Horizontal area, m^2."""
        if self.kind == "cylinder":
            return math.pi * (self.size[0] / 2) ** 2
        if self.kind == "cube":
            return self.size[0] ** 2
        return self.size[0] * self.size[1]

    def walls(self) -> np.ndarray:
        """(nw, 8) float rows for the kernels (type, point, normal, radius)."""
        rows = []
        if self.kind != "cube":
            rows.append([K.W_PLANE, 0, 0, 0, 0, 0, 1, 0])
        if self.kind == "box":
            Lx, Ly = self.size
            rows += [[K.W_PLANE, 0, 0, 0, 1, 0, 0, 0], [K.W_PLANE, Lx, 0, 0, -1, 0, 0, 0],
                     [K.W_PLANE, 0, 0, 0, 0, 1, 0, 0], [K.W_PLANE, 0, Ly, 0, 0, -1, 0, 0]]
        if self.kind == "cylinder":
            rows.append([K.W_CYL, 0, 0, 0, 0, 0, 1, self.size[0] / 2])
        return np.array(rows, dtype=float).reshape(-1, 8)

    def lengths(self, height: float) -> tuple[float, float, float]:
        if self.kind == "cube":
            return (self.size[0],) * 3
        if self.kind == "cylinder":
            return (self.size[0], self.size[0], height)
        return (self.size[0], self.size[1], height)


@dataclass
class Simulation:
    """Mutable DEM state of spheres (bodies of one member) plus its settings.

    Build one with :meth:`from_spheres`; :meth:`run` advances it.
    """

    pos: np.ndarray  # (nb, 3) body centres of mass
    vel: np.ndarray
    omega: np.ndarray
    quat: np.ndarray  # (nb, 4) w, x, y, z
    mass: np.ndarray  # (nb,)
    inertia: np.ndarray  # (nb, 3) principal moments
    sbody: np.ndarray  # (ns,) int64
    soff: np.ndarray  # (ns, 3) body-frame offsets
    srad: np.ndarray  # (ns,)
    material: Material
    container: Container
    params: K.Params
    walls: np.ndarray
    dt_stable: float
    gravity: float = G_EARTH
    steps: int = 0
    rebuilds: int = 0
    wall_s: float = 0.0
    spos: np.ndarray = field(default=None)
    sarm: np.ndarray = field(default=None)
    order: np.ndarray = field(default=None)
    angmom: np.ndarray = field(default=None)  # (nb, 3) body-frame angular momentum of clumps
    rigid: np.ndarray = field(default=None)  # (nb,) int64: 1 for clumps, 0 for spheres
    sadh: np.ndarray = field(default=None)  # (ns,) sqrt(surface energy), sqrt(J/m^2); zeros: no adhesion
    #: (4,) FIRE minimiser state (alpha, positive-power steps, current dt in s, steps; slots
    #: ``kernels.FS_*``), read and written by run() while ``params.fire`` is 1; an array, so
    #: checkpoints carry it
    fire: np.ndarray = field(default=None)
    t: float = 0.0  # simulated time, s
    _nl: tuple = field(default=None, repr=False)
    _steps_per_call: int = field(default=100, repr=False)  # adapted by run()
    _governor: "ThreadGovernor | None" = field(default=None, repr=False)  # set by run()

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_spheres(cls, pos, radii, material: Material, container: Container, **kw):
        """Spheres at ``pos`` (n, 3) with ``radii`` (n,), at rest (see :meth:`from_bodies`)."""
        pos = np.ascontiguousarray(pos, dtype=float).reshape(-1, 3)
        r = np.ascontiguousarray(radii, dtype=float).ravel()
        if pos.shape[0] != r.size or r.size == 0:
            raise MeltcastError(f"need one radius per position, got {pos.shape[0]} positions, {r.size} radii")
        shapes = [BodyShape.sphere(float(x)) for x in r]
        return cls.from_bodies(pos, None, shapes, material, container, **kw)

    @classmethod
    def from_bodies(cls, pos, quat, shapes, material: Material, container: Container, *, dt_scale=1.0,
                    dt_fraction=0.2, gravity=G_EARTH, skin_fraction=0.2, max_overlap=0.25,
                    v_max=None, height=None, spatial_sort=False):
        """Rigid bodies (spheres or clumps) at rest.

        Parameters
        ----------
        pos : (nb, 3) float
            Centres of mass, m.
        quat : (nb, 4) float or None
            Orientations (unit quaternions w, x, y, z; body frame = principal frame of the
            shape); None for identity.
        shapes : sequence of :class:`BodyShape`
            One per body (the same object may be shared).
        spatial_sort : bool
            Reorder bodies by position (faster for large N); ``sim.order[k]`` is then the input
            index of internal body ``k``.
        """
        pos = np.ascontiguousarray(pos, dtype=float).reshape(-1, 3)
        nb = pos.shape[0]
        if nb == 0 or len(shapes) != nb:
            raise MeltcastError(f"need one shape per body, got {nb} positions and {len(shapes)} shapes")
        quat = np.tile([1.0, 0, 0, 0], (nb, 1)) if quat is None else np.array(quat, dtype=float).reshape(nb, 4)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise MeltcastError("positions and orientations must be finite")
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        if not (math.isfinite(dt_scale) and dt_scale > 0):
            raise MeltcastError(f"dt scale {dt_scale!r} must be > 0")
        order = np.arange(nb)
        if spatial_sort:
            # Neighbouring particles adjacent in memory, so the contact loop's gathers hit cache:
            # cells of two diameters in Morton (Z-curve) order, which keeps neighbours in all three
            # directions close; a row-by-row order puts a wide bed's vertical neighbours a whole
            # layer apart (benchmarks/dem_scaling.py).
            h = 2.0 * max(sh.bounding_radius for sh in shapes)
            c = np.floor((pos - pos.min(axis=0)) / h).astype(np.int64)
            order = np.argsort(morton_key(c), kind="stable")
            pos, quat = pos[order], quat[order]
            shapes = [shapes[i] for i in order]
        counts = np.array([sh.radii.size for sh in shapes])
        sbody = np.repeat(np.arange(nb, dtype=np.int64), counts)
        soff = np.concatenate([sh.centres for sh in shapes]).astype(float)
        r = np.concatenate([sh.radii for sh in shapes]).astype(float)
        if not (np.all(np.isfinite(r)) and np.all(r > 0)):
            raise MeltcastError("sphere radii must be positive")
        mass = np.array([material.density * sh.volume for sh in shapes])
        inertia = np.array([material.density * np.asarray(sh.inertia, float) for sh in shapes])
        rigid = np.array([0 if sh.is_sphere else 1 for sh in shapes], dtype=np.int64)
        dt_ok = cls._stable_dt(r, np.repeat(mass, counts), material, dt_fraction)
        reach = np.array([sh.bounding_radius for sh in shapes])
        H = height if height is not None else max(float((pos[:, 2] + reach).max()), 1e-12)
        L = container.lengths(H)
        per = container.periodic_axes
        rmax = float(reach.max())
        skin = skin_fraction * 2.0 * float(r.min())
        _check_periodic_fit(rmax, skin, L, per)
        if v_max is None:
            # free fall from the top of the domain, with a generous margin
            v_max = 20.0 * math.sqrt(2.0 * max(gravity, 1.0) * max(H, 10 * rmax)) + 1.0
        params = kernel_params(
            dt=dt_scale * dt_ok, law=K.LAW_HERTZ if material.law == "hertz" else K.LAW_LINEAR,
            e_star=material.e_star, g_star=material.g_star, beta=material.beta,
            kn=cls._linear_kn(r, material), kt_ratio=material.kt_ratio,
            mu=material.friction, mu_roll=material.rolling_friction,
            mu_wall=material.friction if material.wall_friction is None else material.wall_friction,
            gz=-gravity, skin=skin, max_overlap=max_overlap, v_max=v_max,
            lx=L[0], ly=L[1], lz=L[2], per_x=per[0], per_y=per[1], per_z=per[2])
        sim = cls(pos=pos.copy(), vel=np.zeros((nb, 3)), omega=np.zeros((nb, 3)), quat=quat,
                  mass=mass, inertia=inertia, sbody=sbody, soff=soff, srad=r.copy(),
                  material=material, container=container, params=params, walls=container.walls(),
                  dt_stable=dt_ok, gravity=gravity)
        sim.order = order
        sim.angmom = np.zeros((nb, 3))
        sim.rigid = rigid
        sim.sadh = np.zeros(r.size)
        sim.fire = np.zeros(4)
        sim._reset_lists()
        return sim

    def set_adhesion(self, surface_energy) -> None:
        """Make bodies adhesive: ``surface_energy`` (J/m^2), one value or one per body (in the
        caller's order, before any spatial sort), applied to all member spheres of a body (the
        adhesion law of :mod:`meltcast.dem.kernels`). Zeros switch adhesion off.

        Raises
        ------
        MeltcastError
            For a negative or non-finite value.
        """
        gam = np.broadcast_to(np.asarray(surface_energy, dtype=float), (self.n_particles,))
        if not np.all(np.isfinite(gam)) or np.any(gam < 0):
            bad = gam[~(np.isfinite(gam) & (gam >= 0))][0]
            raise MeltcastError(f"surface energy {bad!r} J/m^2 must be a finite number >= 0")
        gam = gam[self.order]  # internal body order
        self.sadh = np.sqrt(gam)[self.sbody].copy()
        on = bool(np.any(self.sadh > 0))
        reach = 0.0
        if on:
            # the widest range of any pair: the largest g and R* <= the larger radius
            hertz, A = K.law_coefficients(self.params)[:2]
            r = float(self.srad.max())
            reach = float(K.adhesive_range(K.pull_off(float(self.sadh.max()) ** 2, r), r, hertz, A))
        self.set_params(adh=1.0 if on else 0.0, adh_reach=reach)
        self._reset_lists()

    def contact_energy(self) -> tuple[float, float]:
        """``(elastic, adhesive)`` potential energy of the current contacts, J (adhesive <= 0)."""
        start, nbr, _, _ = self._nl
        el, ad = K.contact_energy(self.spos, self.srad, self.sadh, start, nbr, self.walls, self.params, self.t)
        return float(el), float(ad)

    def set_angular_velocity(self, omega) -> None:
        """Set world angular velocities ``(nb, 3)`` (rad/s), keeping clumps' momenta consistent."""
        self.omega[:] = np.asarray(omega, dtype=float).reshape(-1, 3)
        for b in np.nonzero(self.rigid)[0]:
            R = _quat_matrix(self.quat[b])
            self.angmom[b] = self.inertia[b] * (R.T @ self.omega[b])

    def angular_momentum(self) -> np.ndarray:
        """(3,) float: total angular momentum about the origin, kg m^2/s (spin + orbital)."""
        spin = np.zeros(3)
        for b in range(self.n_particles):
            if self.rigid[b]:
                spin += _quat_matrix(self.quat[b]) @ self.angmom[b]
            else:
                spin += self.inertia[b, 0] * self.omega[b]
        return spin + np.cross(self.pos, self.mass[:, None] * self.vel).sum(axis=0)

    @staticmethod
    def _linear_kn(r, material):
        if material.kn is not None:
            return float(material.kn)
        rmin = float(r.min())
        R = rmin / 2
        return (4.0 / 3.0) * material.e_star * math.sqrt(R * 0.01 * rmin)

    @staticmethod
    def _stable_dt(r, mass, material, dt_fraction):
        if material.law == "hertz":
            return dt_fraction * rayleigh_time(float(r.min()), material)
        kn = Simulation._linear_kn(r, material)
        m = float(mass.min()) / 2
        return math.pi * math.sqrt(m / kn) / 50.0 * (dt_fraction / 0.2)

    def _reset_lists(self):
        ns = self.srad.size
        self.spos = np.empty((ns, 3))
        self.sarm = np.empty((ns, 3))
        K.sphere_positions(self.pos, self.quat, self.sbody, self.soff, self.spos, self.sarm)
        start, nbr, hist = K.build_neighbours(self.spos, self.srad, self.sbody, self.params,
                                              np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
        self._nl = (start, nbr, hist, self.spos.copy())
        self.whist = np.zeros((ns * max(self.walls.shape[0], 1), 3))  # row = sphere * n_walls + wall
        self.force = np.zeros_like(self.pos)
        self.torque = np.zeros_like(self.pos)
        info = np.zeros(3)
        sforce = np.zeros((ns, 3))
        storque = np.zeros((ns, 3))
        with _DeferredInterrupt() as interrupt, interrupt.held():  # the first parallel launch
            K.compute_forces(self.spos, self.sarm, self.srad, self.sbody, self.sadh, self.vel, self.omega, self.mass,
                             start, nbr, hist, K.force_work(start, nbr), self.walls, self.whist, self.params,
                             self.t, sforce, storque, info)
        K.body_loads(sforce, storque, self.sarm, self.sbody, self.mass, self.params, self.force, self.torque)

    def scale_radii(self, factor: float) -> None:
        """Inflate every sphere (and body offset) by ``factor`` at fixed centres; masses and
        inertias follow; the neighbour list is rebuilt (springs of surviving pairs kept)."""
        p = self.params
        _check_periodic_fit(factor * float(self.member_reach().max()), p.skin, (p.lx, p.ly, p.lz),
                            (p.per_x, p.per_y, p.per_z), grown=True)  # the constructor's check, grown
        self.srad *= factor
        self.soff *= factor
        self.mass *= factor**3
        self.inertia *= factor**5
        start, nbr, hist, ref = self._nl
        K.sphere_positions(self.pos, self.quat, self.sbody, self.soff, self.spos, self.sarm)
        start, nbr, hist = K.build_neighbours(self.spos, self.srad, self.sbody, self.params, start, nbr, hist)
        self._nl = (start, nbr, hist, self.spos.copy())

    def set_params(self, **changes) -> None:
        """Change kernel parameters by name (fields of :class:`~meltcast.dem.kernels.Params`,
        e.g. ``damp=``, ``gx=``, ``dt=``); the rest keep their values."""
        self.params = kernel_params(**{**self.params._asdict(), **changes})

    # -- properties ------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.params.dt

    @property
    def time(self) -> float:
        return float(self.t)

    def member_reach(self) -> np.ndarray:
        """Per member sphere, m: its offset from its body's centre plus its radius (the radius,
        for a sphere body); a body's bounding radius is the largest over its members."""
        return np.linalg.norm(self.soff, axis=1) + self.srad

    @property
    def n_particles(self) -> int:
        return int(self.pos.shape[0])

    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy, J."""
        trans = 0.5 * np.sum(self.mass * np.sum(self.vel**2, axis=1))
        sph = self.rigid == 0
        rot = 0.5 * np.sum(self.inertia[sph, 0] * np.sum(self.omega[sph] ** 2, axis=1))
        rot += 0.5 * np.sum(self.angmom[~sph] ** 2 / self.inertia[~sph])
        return float(trans + rot)

    def potential_energy(self) -> float:
        """Gravitational potential energy relative to z = 0, plus the adhesive energy of the
        contacts (<= 0, :meth:`contact_energy`; zero without adhesion), J. Elastic energy is left
        out (small at rest, and the energy-growth check wants a lower bound)."""
        e = float(np.sum(self.mass * self.gravity * self.pos[:, 2]))
        if self.params.adh:
            e += self.contact_energy()[1]
        return e

    def energy_scale(self) -> float:
        """sum(m g d): the peers' normaliser of the kinetic-energy rest criterion, J."""
        r_eq = np.cbrt(3.0 * self.mass / (4.0 * math.pi * self.material.density))
        return float(np.sum(self.mass * max(self.gravity, 1e-300) * 2.0 * r_eq))

    def set_vibration(self, amplitude: float, frequency: float) -> None:
        """Move all walls vertically as ``A sin(2 pi f (t - t_now))`` from now on (``amplitude``
        m, ``frequency`` Hz); ``amplitude = 0`` stops them (at rest position after whole cycles)."""
        self.set_params(vib_amp=amplitude, vib_omega=2.0 * math.pi * frequency, vib_t0=self.t)

    # -- checkpoints (meltcast.dem.checkpoint) ---------------------------------------------
    def state_arrays(self) -> dict:
        """The whole state :meth:`run` reads and writes, as named arrays (copies).

        Every array attribute (so a buffer added later is carried too), the neighbour list
        ``_nl.0`` ... ``_nl.3`` (CSR start, neighbours, spring history, reference positions of
        the rebuild test), each kernel parameter as ``params.<name>`` and the numeric
        attributes (clock ``t``, ``steps``, ``rebuilds``, ``wall_s``, ...) as 0-d arrays.
        :meth:`load_state` puts them back into a simulation built the same way.
        """
        out = {}
        for name, v in vars(self).items():
            if isinstance(v, np.ndarray):
                out[name] = v.copy()
            elif isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                out[name] = np.asarray(v)
        for i, a in enumerate(self._nl):
            out[f"_nl.{i}"] = np.array(a)
        for name, v in self.params._asdict().items():
            out[f"params.{name}"] = np.asarray(float(v))
        return out

    def load_state(self, arrays: dict) -> None:
        """Put back a :meth:`state_arrays` record; :meth:`run` then continues bit-for-bit.

        Arrays of the same shape are copied into the existing ones (views the engine keeps of
        them stay valid); others (the neighbour list) replace them.

        Raises
        ------
        MeltcastError
            When the record does not have exactly this simulation's names (another engine).
        """
        own = set(self.state_arrays())
        if set(arrays) != own:
            diff = sorted(own.symmetric_difference(arrays))
            raise MeltcastError(f"checkpoint state does not match this engine (differs in {', '.join(diff[:4])})")
        params = {}
        nl = [None] * len(self._nl)
        for name, a in arrays.items():
            if name.startswith("params."):
                params[name[len("params."):]] = float(a)
            elif name.startswith("_nl."):
                nl[int(name[len("_nl."):])] = np.ascontiguousarray(a)
            else:
                cur = getattr(self, name)
                if isinstance(cur, np.ndarray):
                    if cur.shape == a.shape and cur.dtype == a.dtype:
                        cur[...] = a
                    else:
                        setattr(self, name, np.ascontiguousarray(a))
                else:
                    setattr(self, name, int(a) if isinstance(cur, (int, np.integer)) else float(a))
        self._nl = tuple(nl)
        self.params = kernel_params(**params)

    # -- stepping --------------------------------------------------------------------------
    def run(self, n_steps: int, chunk: int = 2000) -> None:
        """Advance ``n_steps``; raise :class:`UnstableSimulationError` on a kernel flag.

        The steps go to the kernel in calls of at most ``chunk`` steps, fewer where a call would
        take longer than :data:`INTERRUPT_LATENCY_S` (how the steps are split does not change
        the result). A Ctrl-C during the run ends it between two calls, with the state
        consistent, as a :class:`KeyboardInterrupt`.
        """
        import numba

        start, nbr, hist, ref = self._nl
        info = np.zeros(3)
        done = 0
        t0 = time.perf_counter()
        requested = numba.get_num_threads()
        if self._governor is None or self._governor.threads != requested:
            self._governor = ThreadGovernor(requested, ForeignLoad.open())
        gov = self._governor
        if gov.load is not None:
            gov.load.restart()
        with _DeferredInterrupt() as interrupt, _parallel_chunks(self.srad.size), _threads_restored(requested):
            while done < n_steps:
                k = min(chunk, n_steps - done, self._steps_per_call)
                nth = gov.next_threads()
                if gov.probing:
                    k = max(1, int(k * gov.probe_fraction))
                if nth != numba.get_num_threads():
                    numba.set_num_threads(nth)
                numba.set_parallel_chunksize(_chunk_size(self.srad.size, nth))
                tc = time.perf_counter()
                try:
                    with interrupt.held():
                        start, nbr, hist, status, did, rb, t = K.run_steps(
                            k, self.pos, self.vel, self.omega, self.quat, self.angmom, self.rigid, self.mass,
                            self.inertia, self.sbody, self.soff, self.srad, self.sadh, self.spos, self.sarm, start, nbr,
                            hist, ref, self.walls, self.whist, self.params, self.t, self.force, self.torque,
                            info, self.fire)
                except SystemError as exc:
                    # off the main thread a Ctrl-C inside compiled code can still surface as
                    # "returned a result with an exception set": give the KeyboardInterrupt it means
                    if is_interrupt(exc):
                        raise KeyboardInterrupt from None
                    raise
                self.t = t
                done += did
                self.steps += did
                self.rebuilds += rb
                self._nl = (start, nbr, hist, ref)
                if status != K.ST_OK:
                    self.wall_s += time.perf_counter() - t0
                    raise self._instability(status, info)
                # the next call's length: about INTERRUPT_LATENCY_S of work
                per_step = (time.perf_counter() - tc) / max(did, 1)
                gov.record(nth, per_step, did)
                self._steps_per_call = max(1, min(chunk, int(INTERRUPT_LATENCY_S / max(per_step, 1e-9))))
                interrupt.check()
        self.wall_s += time.perf_counter() - t0

    def _instability(self, status, info) -> UnstableSimulationError:
        i = int(info[0])
        dt = self.dt
        # A step that would be stable: the stability bound itself, or half the current step
        # when the run already used it (then the overlap guard or stiffness is the problem).
        stable = self.dt_stable if dt > self.dt_stable * 1.0000001 else dt / 2
        hint = (f"a stable step is {stable:.3g} s (dt scale {stable / self.dt_stable:.3g} of the "
                f"Rayleigh bound)")
        where = f"step {self.steps}, t = {self.time:.4g} s, dt = {dt:.3g} s"
        if status & K.ST_NONFINITE:
            msg = f"unstable simulation: non-finite state at particle {i} ({where}); {hint}"
            value = float("nan")
        elif status & K.ST_OVERLAP:
            value = float(info[1])
            # A step too long and a contact overloaded read the same to the guard; only a rerun
            # tells them apart (a shorter step that stops at the same instant: the load). Beds of
            # very unequal spheres meet the second: a coarse sphere landing on a pinned fine one
            # crushes it past any guard at a soft modulus (docs/validation.md, "Steps to settle").
            ratio = float(self.srad.max() / self.srad.min()) if self.srad.size else 1.0
            sizes = f" (sphere sizes {ratio:.0f} times apart here)" if ratio >= 3.0 else ""
            msg = (f"unstable simulation: overlap {100 * value:.1f} % of the smaller radius at "
                   f"particle {i}, above the {100 * self.params.max_overlap:.0f} % guard ({where}); {hint}; "
                   f"if a shorter step stops at the same instant, the contact is overloaded, not "
                   f"under-resolved{sizes}: stiffen the material or soften the fall")
        else:
            value = float(info[2])
            msg = (f"unstable simulation: particle {i} reached {value:.3g} m/s, above the "
                   f"{self.params.v_max:.3g} m/s energy-growth guard ({where}); {hint}")
        return UnstableSimulationError(msg, particle=i, value=value, step=self.steps, dt=dt, stable_dt=stable)

    def settings(self) -> dict:
        return {"material": asdict(self.material), "geometry": {"kind": self.container.kind,
                "size_m": list(self.container.size)}, "dt": self.dt, "dt_stable": self.dt_stable,
                "skin_m": self.params.skin, "max_overlap": self.params.max_overlap,
                "gravity": self.gravity}
