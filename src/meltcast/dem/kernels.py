"""Numba kernels of the DEM engine: the contact loop, the member-to-body reduction and the integrator.

Everything here is a pure ``@njit(cache=True)`` function over flat float64/int64 arrays in SI
units and one :class:`Params` tuple of named settings. Nothing imports the API layer, nothing
raises: problems come back as status bits (:data:`ST_NONFINITE`, :data:`ST_OVERLAP`,
:data:`ST_SPEED`) with the offending sphere and value in an ``info`` array, and
:mod:`meltcast.dem.engine` turns them into exceptions.

Model
-----
Particles are rigid **bodies** made of one or more member **spheres** (a plain sphere is a body
of one member at its centre). The contact loop runs over member spheres of different bodies and
applies one scalar contact law (:func:`contact_law`) to every sphere-sphere and sphere-wall
contact, with the same scalar kinematics (:func:`point_velocity`, :func:`arm_torque`) and
rolling torque (:func:`rolling_torque`) in the pair loop and the wall loop; member forces are then
summed to body forces and torques about the body's centre of mass. One loop therefore serves
spheres and clumps.

Contact laws (``Params.law``):

0. Hertz-Mindlin with "tangential history" (Di Renzo & Di Maio, Chem. Eng. Sci. 59 (2004) 525;
   the damping of Tsuji et al., Powder Technol. 71 (1992) 239, in the form used by LIGGGHTS'
   ``hertz tangential history``)::

       S_n = 2 E* sqrt(R* d),  k_n = 2/3 S_n,  S_t = 8 G* sqrt(R* d),  k_t = S_t
       g_n = -2 sqrt(5/6) b sqrt(S_n m*),  g_t = -2 sqrt(5/6) b sqrt(S_t m*),
       b = ln e / sqrt(ln^2 e + pi^2)

1. Linear spring-dashpot: ``k_n`` given, ``k_t = kt_ratio k_n``, ``g = -2 b sqrt(m* k)`` (the
   exact restitution ``e`` of a linear oscillator).

Normal force ``F_n = k_n d - g_n v_n``, not clamped at zero: the dashpot may pull while a pair
separates, as in LIGGGHTS' default, which keeps the linear law's restitution exactly ``e``
(:func:`contact_law`); tangential spring ``xi`` (history,
kept in the tangent plane), ``F_t = -k_t xi - g_t v_t`` limited by Coulomb ``|F_t| <= mu F_n``;
optional constant-torque rolling resistance ``M_r = -mu_r R* F_n w_rel/|w_rel|`` (the "CDT"
model of Ai et al., Powder Technol. 206 (2011) 269).

Adhesion (optional, per sphere): a constant pull-off force in contact with a short attractive
tail outside it, the form of van der Waals adhesion between spheres with a minimum separation
(Yang, Zou & Yu, Phys. Rev. E 62 (2000) 3900: the attraction is largest at contact and fades
over a short range) at the magnitude of JKR theory::

    F_po = (3/2) pi W R*,  W = 2 sqrt(gamma_i gamma_j)   (J/m^2; gamma: surface energy)
    in contact (d >= 0):   F_n = F_contact(d) - F_po
    apart by s < d_po:     F_n = -F_po (1 - s / d_po)   (no tangential force)

``d_po`` is the overlap at which the elastic force alone equals ``F_po`` (Hertz
``(F_po / (4/3 E* sqrt R*))^(2/3)``), so the well's depth and width follow the contact's own
stiffness: no extra length parameter, and the soft contacts of a scaled DEM resolve it in a
few steps. Pull-off (the largest tensile force a pair holds) is exactly ``F_po`` (the JKR
value, Johnson, Kendall & Roberts, Proc. R. Soc. Lond. A 324 (1971) 301; 3/4 of DMT's
``2 pi W R*``). The Coulomb limit and rolling resistance use the repulsive contact force, so
an adhesive contact at rest (``F_contact = F_po``) resists sliding with ``mu F_po`` (as JKR's
``mu (F_n + 2 F_c)`` of Thornton & Yin, Powder Technol. 65 (1991) 153, does at zero external
load). Mixed pairs by the geometric mean ``W = 2 sqrt(gamma_i gamma_j)`` (Berthelot's rule,
which Fowkes' dispersive combination gives); walls adhere with the sphere's own
``gamma`` (``W = 2 gamma_i``, a wall of the same surface). The energy is bounded: separating
an adhesive pair at rest takes ``F_po (d_po / 2 + 3/5 d_po)`` (:func:`contact_energy`).
The sphere-pair range ``d_po`` widens the neighbour search by ``Params.adh_reach``.

Integrator: velocity Verlet (kick-drift-kick) on body translation and rotation.

Neighbours: a Verlet list with skin (:mod:`meltcast.dem.neighbours`), rebuilt only when some
sphere has moved more than half the skin since the last build; each pair is stored once, under
either of its spheres.

Threads: :func:`compute_forces` is parallel over spheres with no shared accumulator: each pair is
evaluated by the thread of its owner sphere, which keeps its own force in registers and writes
the partner's reaction to a per-pair buffer laid out by partner (the transposed list,
:func:`force_work`, built once per list); then every sphere reads its run of reactions in
sequence and adds its walls, in a fixed order. Results are bit-identical for any thread count
and any scheduling (the engine schedules the loops dynamically, in chunks).

Memory: on long lists (:data:`PREFETCH_MIN_PAIRS`) the pair loop prefetches the partner rows of
the pair :data:`PREFETCH_AHEAD` places ahead (:mod:`meltcast.dem.prefetch`), which the hardware
cannot predict through the list's indirection; a hint only, the results are the same bits.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from meltcast.dem.neighbours import _min_image, build_neighbours, counting_sort, image_scale
from meltcast.dem.prefetch import prefetch_row

ST_OK = 0
ST_NONFINITE = 1
ST_OVERLAP = 2
ST_SPEED = 4

LAW_HERTZ, LAW_LINEAR = 0.0, 1.0  # values of ``Params.law``


class Params(NamedTuple):
    """Named settings the kernels read, all float64 in SI units (build with ``Params(**fields)``
    through :func:`meltcast.dem.engine.kernel_params`, which casts every field to ``float``: one
    field typed ``int`` would make Numba compile, and cache, a second copy of every kernel).

    A tuple, not an array: Numba passes it by value, so the fields live in registers and the
    contact loop reads no parameter memory; the engine replaces it (``_replace``) to change one.
    """

    dt: float  #: time step, s
    law: float  #: LAW_HERTZ or LAW_LINEAR
    e_star: float  #: effective Young's modulus E* of two like bodies, Pa (Hertz)
    g_star: float  #: effective shear modulus G*, Pa (Hertz)
    beta: float  #: ln e / sqrt(ln^2 e + pi^2), <= 0
    kn: float  #: normal stiffness of the linear law, N/m
    kt_ratio: float  #: k_t / k_n of the linear law
    mu: float  #: sliding friction between particles
    mu_wall: float  #: sliding friction against walls
    mu_roll: float  #: rolling resistance coefficient (0: none)
    gx: float  #: gravity, m/s^2
    gy: float
    gz: float
    damp: float  #: viscous damping rate of body velocities, 1/s (0: none)
    skin: float  #: Verlet skin, m
    max_overlap: float  #: overlap guard, fraction of the smaller radius
    v_max: float  #: speed guard, m/s
    lx: float  #: domain lengths, m (the period along periodic axes)
    ly: float
    lz: float
    per_x: float  #: 1.0 where the axis is periodic, else 0.0
    per_y: float
    per_z: float
    vib_amp: float  #: wall vibration amplitude, m: z_wall = A sin(omega (t - t0))
    vib_omega: float  #: wall vibration angular frequency, rad/s
    vib_t0: float  #: time the vibration started, s
    adh: float  #: 1.0 when some sphere is adhesive (``sadh > 0``), else 0.0: the adhesion branches
    adh_reach: float  #: bound on the adhesive range of any pair, m (extends the neighbour search)
    # FIRE energy minimisation (:func:`fire_mix`; used by the ``compress`` protocol)
    fire: float  #: 1.0: FIRE velocity mixing and time-step adaptation in run_steps; 0.0: plain dynamics
    fire_dt_max: float  #: largest FIRE time step, s (the step falls to 0.02 dt, never below)


# Wall rows: type (0 plane, 1 inner cylinder along z), point (3), normal (3), radius.
W_PLANE, W_CYL = 0, 1


@njit(cache=True, inline="always")
def point_velocity(vel, omega, b, cx, cy, cz):
    """Velocity ``v_b + w_b x c`` of the point at arm ``c`` from body ``b``'s centre of mass."""
    w0, w1, w2 = omega[b, 0], omega[b, 1], omega[b, 2]
    return (vel[b, 0] + w1 * cz - w2 * cy,
            vel[b, 1] + w2 * cx - w0 * cz,
            vel[b, 2] + w0 * cy - w1 * cx)


@njit(cache=True, inline="always")
def arm_torque(a, nx, ny, nz, fx, fy, fz):
    """Moment ``(-a n) x f`` about a sphere's centre of a force ``f`` at the contact point, which
    lies at ``-a n`` from the centre (``n`` points from the contact partner to the sphere)."""
    return -a * (ny * fz - nz * fy), -a * (nz * fx - nx * fz), -a * (nx * fy - ny * fx)


@njit(cache=True, inline="always")
def rolling_torque(rx, ry, rz, R, fn, mu_roll):
    """Constant-torque rolling resistance on i, ``-mu_r R* F_n w_rel / |w_rel|`` (Ai et al.
    2011), for the angular velocity ``w_rel`` of i relative to j (or to a wall at rest).

    Returns zero while the pair does not roll (``w_rel = 0``); the caller skips the call when
    ``mu_roll = 0``.
    """
    wr = math.sqrt(rx * rx + ry * ry + rz * rz)
    if wr > 0.0:
        s = mu_roll * R * fn / wr
        return -(s * rx), -(s * ry), -(s * rz)
    return 0.0, 0.0, 0.0


@njit(cache=True, inline="always")
def _member_position(s, b, bpos, bquat, soff, spos, sarm):
    """World position of member sphere ``s`` of body ``b`` and its world-frame offset ``sarm``
    from the body's centre of mass (rotation by the unit quaternion w, x, y, z)."""
    ox, oy, oz = soff[s, 0], soff[s, 1], soff[s, 2]
    if ox == 0.0 and oy == 0.0 and oz == 0.0:
        ax = ay = az = 0.0
    else:
        w, x, y, z = bquat[b, 0], bquat[b, 1], bquat[b, 2], bquat[b, 3]
        # v' = v + 2 w (q x v) + 2 q x (q x v)
        cx = y * oz - z * oy
        cy = z * ox - x * oz
        cz = x * oy - y * ox
        ax = ox + 2.0 * (w * cx + y * cz - z * cy)
        ay = oy + 2.0 * (w * cy + z * cx - x * cz)
        az = oz + 2.0 * (w * cz + x * cy - y * cx)
    sarm[s, 0] = ax
    sarm[s, 1] = ay
    sarm[s, 2] = az
    spos[s, 0] = bpos[b, 0] + ax
    spos[s, 1] = bpos[b, 1] + ay
    spos[s, 2] = bpos[b, 2] + az


@njit(cache=True)
def sphere_positions(bpos, bquat, sbody, soff, spos, sarm):
    """World positions of member spheres, and their world-frame offsets ``sarm`` from the
    body's centre of mass (rotation by the unit quaternion w, x, y, z)."""
    for s in range(sbody.size):
        _member_position(s, sbody[s], bpos, bquat, soff, spos, sarm)


# Work arrays of the contact loop (:func:`force_work`): the reverse (transposed) pair list, the
# per-pair reaction buffer and the per-sphere worst overlap. Pairs are split over threads by
# their owner sphere and every pair is written by exactly one thread, then each sphere gathers
# its reactions in a fixed order, so any thread count gives the same bits (no shared
# accumulators, no fixed number of chunks).
PAIR_SLOTS = 6  #: per pair: force on the owner (3), torque on the partner (3)
#: The contact loop prefetches partner data this many list pairs ahead ...
PREFETCH_AHEAD = 16
#: ... on lists longer than this (about 13,000 spheres of a packed bed), where the bed's data
#: outgrow the caches. Settled mono beds, contact loop alone, one thread (docs/validation.md,
#: "Prefetching the partners"): 1.23x at 200,000 spheres, 1.15x at 50,000, 1.0x at 10,000;
#: 0.95x at 2,000 when it was on there, hence the threshold.
PREFETCH_MIN_PAIRS = 60_000

#: LLVM fast-math flags of the contact loop: fused multiply-add, ``x / y`` as ``x * (1 / y)``
#: and no signed zeros, about 7 % of the loop. Not ``nnan``/``ninf`` (the guards must see NaN
#: and inf) nor ``reassoc`` (keeps every sum in the written order). Deterministic: one compiled
#: loop, whatever the thread count.
FAST_MATH = {"contract", "arcp", "nsz"}

#: Dynamic scheduling of the parallel loops (set by the engine around a kernel call with
#: ``numba.set_parallel_chunksize``; inside a kernel it would keep the kernel from being
#: cached): spheres go to threads in chunks of ``max(PAR_CHUNK_MIN, ns // PAR_CHUNKS)``, claimed
#: as threads come free, so a thread the OS has put aside (another process on its core) holds
#: up one chunk, not half the loop. Which thread takes which chunk never changes a result
#: (every row is written by one thread). On one thread the loops run in one piece (chunk size
#: 0): each chunk claimed costs about 0.3 us, 20 us a step at 2,000 spheres. On two threads a
#: chunk holds at least 128 spheres (16 chunks at 2,000; the mono 2,000 pour there: median of
#: five 12.2e6 sphere-steps/s against 10.0e6 in chunks of 32; docs/validation.md, "DEM speed").
PAR_CHUNKS = 64
PAR_CHUNK_MIN = 128


@njit(cache=True, inline="always")
def law_coefficients(p):
    """Constants of the contact law, hoisted out of the pair loop.

    Both laws take one form, ``k_n = A s``, ``k_t = B s``, ``g_n = C sqrt(s m*)``,
    ``g_t = c_t g_n``, with ``s = sqrt(R* d)`` for Hertz (``A = 4/3 E*``, ``B = 8 G*``,
    ``C = -2 sqrt(5/6) beta sqrt(2 E*)``, ``c_t = sqrt(S_t / S_n) = 2 sqrt(G*/E*)``) and
    ``s = 1`` for the linear law (``A = k_n``, ``B = kt_ratio k_n``, ``C = -2 beta sqrt(k_n)``,
    ``c_t = sqrt(kt_ratio)``): the same equations as the module docstring, rearranged.
    Returns ``(hertz, A, B, C, c_t)`` with ``hertz`` a bool.
    """
    if p.law == LAW_HERTZ:
        return (True, (4.0 / 3.0) * p.e_star, 8.0 * p.g_star,
                -1.8257418583505538 * p.beta * math.sqrt(2.0 * p.e_star),  # 2 sqrt(5/6)
                2.0 * math.sqrt(p.g_star / p.e_star) if p.e_star > 0.0 else 0.0)
    return (False, p.kn, p.kt_ratio * p.kn, -2.0 * p.beta * math.sqrt(p.kn), math.sqrt(p.kt_ratio))


@njit(cache=True, inline="always")
def pull_off(g, R):
    """JKR pull-off force ``F_po = 3 pi g R = (3/2) pi W R`` (N) for ``g = sqrt(gamma_i gamma_j)``
    (J/m^2) and effective radius ``R`` (m): the work of adhesion ``W = 2 sqrt(gamma_i gamma_j)``
    (Johnson, Kendall & Roberts, Proc. R. Soc. Lond. A 324 (1971) 301)."""
    return 9.42477796076938 * g * R  # 3 pi


@njit(cache=True, inline="always")
def adhesive_range(F, R, hertz, A):
    """``delta_po`` (m): the overlap at which the elastic force alone equals the pull-off force
    ``F`` (Hertz ``A sqrt(R) d^1.5``, linear ``A d``: ``A`` from :func:`law_coefficients`), which
    is also the range of the attraction outside contact (module docstring, "Adhesion")."""
    if hertz:
        return math.pow(F / (A * math.sqrt(R)), 2.0 / 3.0)
    return F / A


@njit(cache=True, inline="always")
def adhesive_tail(d, g, R, hertz, A):
    """The attraction of a pair apart by ``-d > 0`` (``d`` the overlap, m), N, >= 0:
    ``F_po (1 + d / delta_po)`` within the range ``delta_po``, zero beyond it (module docstring,
    "Adhesion"). In contact the attraction is the constant :func:`pull_off`, subtracted from the
    contact force where it is computed (one fused multiply-add, no power function)."""
    F = pull_off(g, R)
    dpo = adhesive_range(F, R, hertz, A)
    if -d < dpo:
        return F * (1.0 + d / dpo)
    return 0.0


@njit(cache=True, inline="always")
def wall_contact(spos, i, ri, walls, w, wz):
    """Overlap of sphere ``i`` (radius ``ri``) with wall ``w`` (negative: a gap), the unit normal
    from the wall to the sphere and the effective radius: ``(d, nx, ny, nz, R)``. ``wz`` is the
    walls' vertical displacement (vibration). Plane: ``R = ri``; inner cylinder wall: the
    concave ``ri Rc / (Rc - ri)``."""
    if walls[w, 0] == W_PLANE:
        nx, ny, nz = walls[w, 4], walls[w, 5], walls[w, 6]
        gap = ((spos[i, 0] - walls[w, 1]) * nx + (spos[i, 1] - walls[w, 2]) * ny
               + (spos[i, 2] - walls[w, 3] - wz) * nz)
        return ri - gap, nx, ny, nz, ri
    rx = spos[i, 0] - walls[w, 1]
    ry = spos[i, 1] - walls[w, 2]
    rho = math.sqrt(rx * rx + ry * ry)
    Rc = walls[w, 7]
    if rho > 0.0:
        nx, ny, nz = -rx / rho, -ry / rho, 0.0
    else:
        nx, ny, nz = 1.0, 0.0, 0.0
    return ri + rho - Rc, nx, ny, nz, (ri * Rc / (Rc - ri) if Rc > ri else ri)


@njit(cache=True, inline="always", fastmath=FAST_MATH)
def contact_law(d, nx, ny, nz, vx, vy, vz, R, m, hist, row, dt, hertz, A, B, C, ct, mu):
    """One contact: force on sphere i from j (or a wall), updating the tangential spring.

    ``d`` overlap (> 0), ``n`` unit normal from j to i, ``v`` velocity of i relative to j at
    the contact point (:func:`point_velocity`), ``R``, ``m`` effective radius and mass,
    ``hist[row]`` the spring, ``dt`` the step, ``(hertz, A, B, C, ct)`` from
    :func:`law_coefficients`, ``mu`` the sliding friction of this pair (particles or wall).
    Returns ``(Fn, Ftx, Fty, Ftz)``: normal magnitude along n and the tangential force
    (Coulomb-capped).
    """
    s = math.sqrt(R * d) if hertz else 1.0
    kn = A * s
    kt = B * s
    gn = C * math.sqrt(s * m)
    gt = ct * gn
    vn = vx * nx + vy * ny + vz * nz
    # No clamp at zero: the dashpot may pull while the spheres separate, which is what makes the
    # restitution of the linear law exactly e (a clamp raises it; Schwager & Poeschel, Phys.
    # Rev. E 75 (2007) 051304). LIGGGHTS' default behaves the same way.
    fn = kn * d - gn * vn
    if mu <= 0.0:
        hist[row, 0] = 0.0
        hist[row, 1] = 0.0
        hist[row, 2] = 0.0
        return fn, 0.0, 0.0, 0.0
    tx = vx - vn * nx
    ty = vy - vn * ny
    tz = vz - vn * nz
    # keep the spring in the current tangent plane, with its length
    hx, hy, hz = hist[row, 0], hist[row, 1], hist[row, 2]
    hn = hx * nx + hy * ny + hz * nz
    old2 = hx * hx + hy * hy + hz * hz
    hx -= hn * nx
    hy -= hn * ny
    hz -= hn * nz
    new2 = hx * hx + hy * hy + hz * hz
    if new2 > 0.0:
        sc = math.sqrt(old2 / new2)
        hx *= sc
        hy *= sc
        hz *= sc
    hx += tx * dt
    hy += ty * dt
    hz += tz * dt
    fx = -kt * hx - gt * tx
    fy = -kt * hy - gt * ty
    fz = -kt * hz - gt * tz
    ft2 = fx * fx + fy * fy + fz * fz
    lim = mu * fn
    # Coulomb: compare squares first, the square root only for sliding contacts
    if ft2 > lim * lim or lim < 0.0:
        ft = math.sqrt(ft2)
        if ft > lim:
            if ft > 0.0:
                sc = lim / ft
                fx *= sc
                fy *= sc
                fz *= sc
            if kt > 0.0:
                ik = 1.0 / kt
                hx = -(fx + gt * tx) * ik
                hy = -(fy + gt * ty) * ik
                hz = -(fz + gt * tz) * ik
    hist[row, 0] = hx
    hist[row, 1] = hy
    hist[row, 2] = hz
    return fn, fx, fy, fz


@njit(cache=True, inline="always")
def _put_reaction(pbuf, r, fx, fy, fz, jx, jy, jz):
    """A pair's row of the reaction buffer (row ``r``, the partner's order): the force on the
    owner and the torque on the partner, ``PAIR_SLOTS`` values."""
    pbuf[r, 0] = fx
    pbuf[r, 1] = fy
    pbuf[r, 2] = fz
    pbuf[r, 3] = jx
    pbuf[r, 4] = jy
    pbuf[r, 5] = jz


@njit(cache=True)
def force_work(start, nbr):
    """Work arrays of :func:`compute_forces` for one neighbour list, built once per list build.

    Returns ``(rstart (ns+1,) int64, rpos (n_pairs,) int64, pbuf (n_pairs, PAIR_SLOTS) float,
    touch (n_pairs,) uint8, sov (ns,) float, ahead bool)``: the transpose of the CSR list, as row
    offsets ``rstart`` (the reactions on sphere ``j`` are ``pbuf[rstart[j]:rstart[j+1]]``, in increasing
    pair order) and ``rpos[q]``, the row of pair ``q`` in that buffer; whether each pair touched
    at the last call (a pair apart whose rows are already zero is not written again); and the
    per-sphere worst overlap; whether the contact loop prefetches partners (a list longer than
    :data:`PREFETCH_MIN_PAIRS`; a hint that changes no result). O(n_pairs) (a counting sort).

    The buffer is in partner order, not pair order: the owner's pass scatters each reaction to
    its row (stores, which do not stall the loop) and the partner's pass reads its rows in
    sequence (a gather of scattered rows stalled on every load: 1.2x on the whole loop of a
    200,000-sphere bed, docs/validation.md).
    """
    ns = start.size - 1
    npairs = nbr.size
    rstart, rpair = counting_sort(nbr, npairs, ns)  # stable: a sphere's reverse pairs in pair order
    rpos = np.empty(npairs, np.int64)
    for k in range(npairs):
        rpos[rpair[k]] = k
    # touch = 1 everywhere: the first call clears the rows of every pair not in contact
    return (rstart, rpos, np.empty((npairs, PAIR_SLOTS)), np.ones(npairs, np.uint8), np.empty(ns),
            npairs > PREFETCH_MIN_PAIRS)


# error_model="numpy": no zero test before each division (every divisor here is guarded or
# positive); 2-3 % of the loop, the same bits (docs/validation.md, "DEM speed")
@njit(cache=True, parallel=True, fastmath=FAST_MATH, error_model="numpy")
def compute_forces(spos, sarm, srad, sbody, sadh, bvel, bomega, bmass, start, nbr, hist, work, walls, whist,
                   p, t, sforce, storque, info):
    """Contact forces on member spheres: pairs and walls, in parallel over spheres.

    ``sadh`` (ns,) the square root of each sphere's surface energy, sqrt(J/m^2) (zeros: no
    adhesion). ``work`` the tuple :func:`force_work` made for this ``(start, nbr)``; ``p`` the
    :class:`Params`, ``t`` the time (it moves vibrating walls). ``sforce``/``storque`` (ns, 3)
    are overwritten: force on each sphere and torque about the sphere's own centre. Both loops
    apply the same scalar pieces: :func:`point_velocity`, :func:`contact_law`,
    :func:`arm_torque` and :func:`rolling_torque`. Returns a status (bit set) with details in
    ``info``: ``info[0]`` sphere index, ``info[1]`` overlap / smaller radius.

    Two passes, each parallel over spheres and each writing only its own rows: (1) every pair
    under its owner sphere ``i`` (the list stores each pair once, under either sphere): the
    force and torque on ``i`` summed in registers, the reaction on the partner ``j`` stored in
    row ``rpos[q]`` of ``pbuf``; (2) every sphere adds its own run of rows
    ``pbuf[rstart[j]:rstart[j+1]]`` (the reactions of the pairs it is partner of, in pair order)
    and its wall contacts. The summation order of every
    sphere is fixed by the list alone, so the result does not depend on the thread count.
    """
    rstart, rpos, pbuf, touch, sov, ahead = work
    ns = srad.size
    w0, iw0 = image_scale(p.lx, p.per_x)
    w1, iw1 = image_scale(p.ly, p.per_y)
    w2, iw2 = image_scale(p.lz, p.per_z)
    mu = p.mu
    muroll = p.mu_roll
    dt = p.dt
    hertz, cA, cB, cC, ct = law_coefficients(p)
    adh = p.adh != 0.0
    reach = p.adh_reach
    npairs = nbr.size
    for i in prange(ns):
        ri = srad[i]
        bi = sbody[i]
        sai = sadh[i]
        xi, yi, zi = spos[i, 0], spos[i, 1], spos[i, 2]
        aix, aiy, aiz = sarm[i, 0], sarm[i, 1], sarm[i, 2]
        mi = bmass[bi]
        fxi = fyi = fzi = 0.0
        txi = tyi = tzi = 0.0
        worst = 0.0
        for q in range(start[i], start[i + 1]):
            qa = q + PREFETCH_AHEAD
            if ahead and qa < npairs:  # the partner's rows of a pair ahead (a hint: no result changes)
                ja = nbr[qa]
                ba = sbody[ja]
                prefetch_row(spos, ja)
                prefetch_row(sarm, ja)
                prefetch_row(srad, ja)
                prefetch_row(bvel, ba)
                prefetch_row(bomega, ba)
                prefetch_row(bmass, ba)
            j = nbr[q]
            rj = srad[j]
            dx = _min_image(xi - spos[j, 0], w0, iw0)
            dy = _min_image(yi - spos[j, 1], w1, iw1)
            dz = _min_image(zi - spos[j, 2], w2, iw2)
            r2 = dx * dx + dy * dy + dz * dz
            rs = ri + rj
            if not (r2 < rs * rs):
                g = sai * sadh[j] if adh else 0.0
                if g > 0.0 and r2 < (rs + reach) * (rs + reach):
                    # apart but within reach: the attraction along the centre line
                    dist = math.sqrt(r2)
                    fa = adhesive_tail(rs - dist, g, ri * rj / rs, hertz, cA)
                    if fa > 0.0:
                        fa = -fa / dist  # times (dx, dy, dz): along n
                        touch[q] = 1
                        hist[q, 0] = 0.0
                        hist[q, 1] = 0.0
                        hist[q, 2] = 0.0
                        fx = fa * dx
                        fy = fa * dy
                        fz = fa * dz
                        fxi += fx
                        fyi += fy
                        fzi += fz
                        _put_reaction(pbuf, rpos[q], fx, fy, fz, 0.0, 0.0, 0.0)
                        continue
                # apart (about half the list): no square root, and no store unless the pair
                # touched at the last call (stores, not arithmetic, dominate this branch)
                if touch[q] != 0:
                    touch[q] = 0
                    hist[q, 0] = 0.0
                    hist[q, 1] = 0.0
                    hist[q, 2] = 0.0
                    _put_reaction(pbuf, rpos[q], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                continue
            touch[q] = 1  # a store, not a load and a branch: 3 % of the loop on one thread
            dist = math.sqrt(r2)
            if dist <= 0.0:  # coincident centres: no normal; flagged below
                worst = math.inf
                _put_reaction(pbuf, rpos[q], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                continue
            d = rs - dist
            inv = 1.0 / dist
            nx, ny, nz = dx * inv, dy * inv, dz * inv
            rmin = min(ri, rj)
            if d > worst * rmin:  # a new worst overlap (rare): only then divide
                worst = d / rmin
            bj = sbody[j]
            # contact point arms from each body's centre of mass
            ai = ri - 0.5 * d
            aj = rj - 0.5 * d
            uix, uiy, uiz = point_velocity(bvel, bomega, bi, aix - ai * nx, aiy - ai * ny, aiz - ai * nz)
            ujx, ujy, ujz = point_velocity(bvel, bomega, bj, sarm[j, 0] + aj * nx, sarm[j, 1] + aj * ny,
                                           sarm[j, 2] + aj * nz)
            R = ri * rj / rs
            mj = bmass[bj]
            m = mi * mj / (mi + mj)
            fn, ftx, fty, ftz = contact_law(d, nx, ny, nz, uix - ujx, uiy - ujy, uiz - ujz, R, m, hist, q,
                                            dt, hertz, cA, cB, cC, ct, mu)
            fa = fn - pull_off(sai * sadh[j], R) if adh else fn  # constant pull-off while in contact
            fx = fa * nx + ftx
            fy = fa * ny + fty
            fz = fa * nz + ftz
            fxi += fx
            fyi += fy
            fzi += fz
            # torque about each sphere's centre (arm_i = -ai n, arm_j = +aj n): only the
            # tangential force has a moment about a member's own centre
            mx, my, mz = arm_torque(ai, nx, ny, nz, ftx, fty, ftz)
            txi += mx
            tyi += my
            tzi += mz
            jx, jy, jz = arm_torque(aj, nx, ny, nz, ftx, fty, ftz)
            if muroll > 0.0:
                mx, my, mz = rolling_torque(bomega[bi, 0] - bomega[bj, 0], bomega[bi, 1] - bomega[bj, 1],
                                            bomega[bi, 2] - bomega[bj, 2], R, fn, muroll)
                txi += mx
                tyi += my
                tzi += mz
                jx -= mx
                jy -= my
                jz -= mz
            _put_reaction(pbuf, rpos[q], fx, fy, fz, jx, jy, jz)
        sforce[i, 0] = fxi
        sforce[i, 1] = fyi
        sforce[i, 2] = fzi
        storque[i, 0] = txi
        storque[i, 1] = tyi
        storque[i, 2] = tzi
        sov[i] = worst
    # pass 2: reactions from the reverse list, then walls (each sphere touches few)
    nw = walls.shape[0]
    amp = p.vib_amp
    om = p.vib_omega
    ph = om * (t - p.vib_t0)
    wz = amp * math.sin(ph)
    wvz = amp * om * math.cos(ph)
    muw = p.mu_wall
    for i in prange(ns):
        fxi, fyi, fzi = sforce[i, 0], sforce[i, 1], sforce[i, 2]
        txi, tyi, tzi = storque[i, 0], storque[i, 1], storque[i, 2]
        for k in range(rstart[i], rstart[i + 1]):  # this sphere's reactions, in pair order
            fxi -= pbuf[k, 0]
            fyi -= pbuf[k, 1]
            fzi -= pbuf[k, 2]
            txi += pbuf[k, 3]
            tyi += pbuf[k, 4]
            tzi += pbuf[k, 5]
        ri = srad[i]
        bi = sbody[i]
        worst = sov[i]
        gw = sadh[i] * sadh[i] if adh else 0.0  # walls adhere with the sphere's own gamma
        for w in range(nw):
            d, nx, ny, nz, R = wall_contact(spos, i, ri, walls, w, wz)
            row = i * nw + w
            if d <= 0.0:
                whist[row, 0] = 0.0
                whist[row, 1] = 0.0
                whist[row, 2] = 0.0
                if gw > 0.0:  # within the adhesive range of the wall: pulled towards it
                    fa = -adhesive_tail(d, gw, R, hertz, cA)
                    fxi += fa * nx
                    fyi += fa * ny
                    fzi += fa * nz
                continue
            ratio = d / ri
            if ratio > worst:
                worst = ratio
            a = ri - 0.5 * d
            cx = sarm[i, 0] - a * nx
            cy = sarm[i, 1] - a * ny
            cz = sarm[i, 2] - a * nz
            # the wall: a body of infinite mass that translates along z at wvz and does not spin
            uix, uiy, uiz = point_velocity(bvel, bomega, bi, cx, cy, cz)
            fn, ftx, fty, ftz = contact_law(d, nx, ny, nz, uix, uiy, uiz - wvz, R, bmass[bi], whist, row,
                                            dt, hertz, cA, cB, cC, ct, muw)
            fa = fn - pull_off(gw, R) if adh else fn
            fx = fa * nx + ftx
            fy = fa * ny + fty
            fz = fa * nz + ftz
            fxi += fx
            fyi += fy
            fzi += fz
            # n x (Fn n) is zero but for round-off; the wall loop takes the moment of the whole
            # force, as it always has
            mx, my, mz = arm_torque(a, nx, ny, nz, fx, fy, fz)
            txi += mx
            tyi += my
            tzi += mz
            if muroll > 0.0:
                mx, my, mz = rolling_torque(bomega[bi, 0], bomega[bi, 1], bomega[bi, 2], R, fn, muroll)
                txi += mx
                tyi += my
                tzi += mz
        sforce[i, 0] = fxi
        sforce[i, 1] = fyi
        sforce[i, 2] = fzi
        storque[i, 0] = txi
        storque[i, 1] = tyi
        storque[i, 2] = tzi
        sov[i] = worst
    # the worst overlap, scanned in sphere order (the first sphere wins a tie: reproducible)
    status = ST_OK
    wmax = 0.0
    imax = -1
    for i in range(ns):
        if sov[i] > wmax:
            wmax = sov[i]
            imax = i
    if wmax == math.inf:  # coincident centres
        status |= ST_NONFINITE
        info[0] = imax
        wmax = 0.0
        for i in range(ns):
            if sov[i] > wmax and sov[i] < math.inf:
                wmax = sov[i]
    elif wmax > p.max_overlap:
        info[0] = imax
    info[1] = wmax
    if wmax > p.max_overlap:
        status |= ST_OVERLAP
    return status


@njit(cache=True)
def contact_energy(spos, srad, sadh, start, nbr, walls, p, t):
    """Potential energy of the contacts, J: ``(elastic, adhesive)`` over the pair list and walls.

    Elastic: ``(2/5) A sqrt(R) d^(5/2)`` (Hertz) or ``k_n d^2 / 2`` (linear) per overlapping
    contact. Adhesive (<= 0, zero for separated spheres beyond the range): ``-F_po (d +
    delta_po / 2)`` in contact and ``-F_po (delta_po - s)^2 / (2 delta_po)`` at a separation
    ``s < delta_po`` (the integrals of the force laws of :func:`compute_forces`), so kinetic +
    gravitational + these two is conserved by the undamped law. Serial; the protocols call it at
    their checks, not every step.
    """
    hertz, cA, cB, cC, ct = law_coefficients(p)
    adh = p.adh != 0.0
    el = 0.0
    ad = 0.0
    w0, iw0 = image_scale(p.lx, p.per_x)
    w1, iw1 = image_scale(p.ly, p.per_y)
    w2, iw2 = image_scale(p.lz, p.per_z)
    for i in range(srad.size):
        ri = srad[i]
        for q in range(start[i], start[i + 1]):
            j = nbr[q]
            dx = _min_image(spos[i, 0] - spos[j, 0], w0, iw0)
            dy = _min_image(spos[i, 1] - spos[j, 1], w1, iw1)
            dz = _min_image(spos[i, 2] - spos[j, 2], w2, iw2)
            rs = ri + srad[j]
            d = rs - math.sqrt(dx * dx + dy * dy + dz * dz)
            R = ri * srad[j] / rs
            e_el, e_ad = _pair_energy(d, R, sadh[i] * sadh[j] if adh else 0.0, hertz, cA)
            el += e_el
            ad += e_ad
    wz = p.vib_amp * math.sin(p.vib_omega * (t - p.vib_t0))
    for i in range(srad.size):
        ri = srad[i]
        for w in range(walls.shape[0]):
            d, _, _, _, R = wall_contact(spos, i, ri, walls, w, wz)
            e_el, e_ad = _pair_energy(d, R, sadh[i] * sadh[i] if adh else 0.0, hertz, cA)
            el += e_el
            ad += e_ad
    return el, ad


@njit(cache=True, inline="always")
def _pair_energy(d, R, g, hertz, A):
    """(elastic, adhesive) energy of one contact at overlap ``d`` (negative: a gap)."""
    el = 0.0
    if d > 0.0:
        el = 0.4 * A * math.sqrt(R) * d ** 2.5 if hertz else 0.5 * A * d * d
    ad = 0.0
    if g > 0.0:
        F = pull_off(g, R)
        dpo = adhesive_range(F, R, hertz, A)
        if d > 0.0:
            ad = -F * (d + 0.5 * dpo)
        elif -d < dpo:
            ad = -F * (dpo + d) ** 2 / (2.0 * dpo)
    return el, ad


@njit(cache=True)
def body_loads(sforce, storque, sarm, sbody, bmass, p, bforce, btorque):
    """Sum member forces into body force and torque about the centre of mass; add gravity."""
    for b in range(bmass.size):
        _gravity_load(b, bmass, p.gx, p.gy, p.gz, bforce, btorque)
    for s in range(sbody.size):
        _add_member_load(s, sbody[s], sforce, storque, sarm, bforce, btorque)


@njit(cache=True, inline="always")
def _gravity_load(b, bmass, gx, gy, gz, bforce, btorque):
    """Start body ``b``'s load: its weight, and no torque (members add theirs)."""
    bforce[b, 0] = bmass[b] * gx
    bforce[b, 1] = bmass[b] * gy
    bforce[b, 2] = bmass[b] * gz
    btorque[b, 0] = 0.0
    btorque[b, 1] = 0.0
    btorque[b, 2] = 0.0


@njit(cache=True, inline="always")
def _add_member_load(s, b, sforce, storque, sarm, bforce, btorque):
    """Add member ``s``'s force, and its moment about body ``b``'s centre, to the body's load."""
    fx, fy, fz = sforce[s, 0], sforce[s, 1], sforce[s, 2]
    bforce[b, 0] += fx
    bforce[b, 1] += fy
    bforce[b, 2] += fz
    ax, ay, az = sarm[s, 0], sarm[s, 1], sarm[s, 2]
    btorque[b, 0] += ay * fz - az * fy + storque[s, 0]
    btorque[b, 1] += az * fx - ax * fz + storque[s, 1]
    btorque[b, 2] += ax * fy - ay * fx + storque[s, 2]


@njit(cache=True, inline="always")
def _qrot(w, x, y, z, vx, vy, vz, inverse):
    """Rotate v by the unit quaternion (w, x, y, z), or by its inverse."""
    if inverse:
        x, y, z = -x, -y, -z
    cx = y * vz - z * vy
    cy = z * vx - x * vz
    cz = x * vy - y * vx
    return (vx + 2.0 * (w * cx + y * cz - z * cy),
            vy + 2.0 * (w * cy + z * cx - x * cz),
            vz + 2.0 * (w * cz + x * cy - y * cx))


@njit(cache=True, inline="always")
def _axis_turn(b, k, i1, i2, h, bquat, bangmom, binertia):
    """One exact sub-rotation of :func:`_free_rotation`: body ``b`` turned for a time ``h`` about
    its principal axis ``k`` (``i1``, ``i2`` the other two, in cyclic order)."""
    phi = h * bangmom[b, k] / binertia[b, k]
    c = math.cos(0.5 * phi)
    sn = math.sin(0.5 * phi)
    # body-frame angular momentum turns by -phi about axis k (cos and sin of phi from the half
    # angle's: two calls of the maths library instead of four)
    cp = (c - sn) * (c + sn)
    sp = 2.0 * sn * c
    a1 = bangmom[b, i1]
    a2 = bangmom[b, i2]
    bangmom[b, i1] = cp * a1 + sp * a2
    bangmom[b, i2] = -sp * a1 + cp * a2
    # q <- q (x) (cos(phi/2), sin(phi/2) e_k)
    w, x, y, z = bquat[b, 0], bquat[b, 1], bquat[b, 2], bquat[b, 3]
    ex = sn if k == 0 else 0.0
    ey = sn if k == 1 else 0.0
    ez = sn if k == 2 else 0.0
    bquat[b, 0] = w * c - x * ex - y * ey - z * ez
    bquat[b, 1] = w * ex + x * c + y * ez - z * ey
    bquat[b, 2] = w * ey - x * ez + y * c + z * ex
    bquat[b, 3] = w * ez + x * ey - y * ex + z * c


@njit(cache=True, error_model="numpy")
def _free_rotation(b, bquat, bangmom, binertia, h):
    """Rotate rigid body ``b`` freely for a time ``h`` (body-frame angular momentum ``bangmom``).

    Symmetric splitting of the free rotor into exact rotations about the principal axes,
    x(h/2) y(h/2) z(h) y(h/2) x(h/2) (the NO_SQUISH scheme of Miller, Eleftheriou, Pattnaik,
    Ndirango, Newns & Martyna, J. Chem. Phys. 116 (2002) 8649): each sub-step is an exact
    rotation, so |L| is conserved exactly and the energy error stays bounded (symplectic, no
    drift), and the intermediate-axis instability is reproduced.
    """
    _axis_turn(b, 0, 1, 2, 0.5 * h, bquat, bangmom, binertia)
    _axis_turn(b, 1, 2, 0, 0.5 * h, bquat, bangmom, binertia)
    _axis_turn(b, 2, 0, 1, h, bquat, bangmom, binertia)
    _axis_turn(b, 1, 2, 0, 0.5 * h, bquat, bangmom, binertia)
    _axis_turn(b, 0, 1, 2, 0.5 * h, bquat, bangmom, binertia)
    # renormalise (round-off only)
    inq = 1.0 / math.sqrt(bquat[b, 0] ** 2 + bquat[b, 1] ** 2 + bquat[b, 2] ** 2 + bquat[b, 3] ** 2)
    for a in range(4):
        bquat[b, a] *= inq


@njit(cache=True, error_model="numpy")
def _rigid_kick(b, bquat, bangmom, binertia, bomega, btorque, h):
    """pi += h R^T T (body frame), then the world angular velocity omega = R (pi / I)."""
    w, x, y, z = bquat[b, 0], bquat[b, 1], bquat[b, 2], bquat[b, 3]
    tx, ty, tz = _qrot(w, x, y, z, btorque[b, 0], btorque[b, 1], btorque[b, 2], True)
    bangmom[b, 0] += h * tx
    bangmom[b, 1] += h * ty
    bangmom[b, 2] += h * tz
    ox, oy, oz = _qrot(w, x, y, z, bangmom[b, 0] / binertia[b, 0], bangmom[b, 1] / binertia[b, 1],
                       bangmom[b, 2] / binertia[b, 2], False)
    bomega[b, 0] = ox
    bomega[b, 1] = oy
    bomega[b, 2] = oz


# FIRE (Fast Inertial Relaxation Engine): Bitzek, Bitzek, Koskinen, Gumbsch & Moseler, Phys. Rev.
# Lett. 97 (2006) 170201, with the parameter values of FIRE 2.0 (Guenole, Noehring, Vaid, Houlle,
# Xie, Prakash & Bitzek, Comput. Mater. Sci. 175 (2020) 109584, Table 1). Slots of the state array
# ``fstate`` run_steps carries between calls (the engine's ``Simulation.fire``):
FS_ALPHA, FS_NPOS, FS_DT, FS_STEPS = 0, 1, 2, 3  #: mixing alpha, steps since P <= 0, current dt (s), steps
FIRE_N_DELAY = 20  #: N_delay: positive-power steps before dt grows and alpha shrinks
FIRE_F_INC = 1.1  #: dt growth factor
FIRE_F_DEC = 0.5  #: dt reduction factor on an uphill step
FIRE_ALPHA0 = 0.25  #: alpha_start
FIRE_F_ALPHA = 0.99  #: alpha reduction factor
FIRE_DT_MIN = 0.02  #: dt_min as a fraction of the nominal ``Params.dt``


@njit(cache=True)
def fire_mix(bvel, bomega, bquat, bangmom, brigid, binertia, bforce, btorque, fstate, dt0, dt_max):
    """One FIRE update after a velocity-Verlet step; returns the time step of the next step (s).

    The power ``P = sum_b F_b . v_b + T_b . w_b`` (W) of the body forces and torques decides:

    * ``P > 0`` (downhill): velocities are turned toward the force,
      ``v <- (1 - alpha) v + alpha |v| F / |F|``, and angular momenta toward the torque,
      ``L <- (1 - alpha) L + alpha |L| T / |T|`` (``L = I w`` of a sphere, the body-frame momentum
      of a clump with the torque in the body frame; ``|.|`` the norms over all bodies); after
      ``FIRE_N_DELAY`` such steps in a row dt grows by ``FIRE_F_INC`` up to ``dt_max`` and alpha
      shrinks by ``FIRE_F_ALPHA``.
    * ``P < 0`` (uphill): every velocity and angular momentum is set to zero, alpha back to
      ``FIRE_ALPHA0`` and dt falls by ``FIRE_F_DEC`` (not below ``FIRE_DT_MIN dt0``, and not in the
      first ``FIRE_N_DELAY`` steps: FIRE 2.0's initial delay).
    * ``P = 0`` (bodies at rest, or no force on any moving body): nothing changes.

    The sums run serially in body order, so the result does not depend on the thread count.
    ``fstate`` (slots ``FS_*``) is updated in place.
    """
    nb = bvel.shape[0]
    pw = 0.0
    v2 = 0.0
    f2 = 0.0
    l2 = 0.0
    t2 = 0.0
    for b in range(nb):
        for a in range(3):
            pw += bforce[b, a] * bvel[b, a] + btorque[b, a] * bomega[b, a]
            v2 += bvel[b, a] * bvel[b, a]
            f2 += bforce[b, a] * bforce[b, a]
            t2 += btorque[b, a] * btorque[b, a]
        if brigid[b] != 0:
            l2 += bangmom[b, 0] * bangmom[b, 0] + bangmom[b, 1] * bangmom[b, 1] + bangmom[b, 2] * bangmom[b, 2]
        else:
            ib = binertia[b, 0]
            l2 += ib * ib * (bomega[b, 0] * bomega[b, 0] + bomega[b, 1] * bomega[b, 1] + bomega[b, 2] * bomega[b, 2])
    fstate[FS_STEPS] += 1.0
    dt = fstate[FS_DT]
    if pw > 0.0:
        alpha = fstate[FS_ALPHA]
        keep = 1.0 - alpha
        cv = alpha * math.sqrt(v2 / f2) if f2 > 0.0 else 0.0
        cl = alpha * math.sqrt(l2 / t2) if t2 > 0.0 else 0.0
        for b in range(nb):
            for a in range(3):
                bvel[b, a] = keep * bvel[b, a] + cv * bforce[b, a]
            if brigid[b] != 0:
                w, x, y, z = bquat[b, 0], bquat[b, 1], bquat[b, 2], bquat[b, 3]
                tx, ty, tz = _qrot(w, x, y, z, btorque[b, 0], btorque[b, 1], btorque[b, 2], True)
                bangmom[b, 0] = keep * bangmom[b, 0] + cl * tx
                bangmom[b, 1] = keep * bangmom[b, 1] + cl * ty
                bangmom[b, 2] = keep * bangmom[b, 2] + cl * tz
                ox, oy, oz = _qrot(w, x, y, z, bangmom[b, 0] / binertia[b, 0], bangmom[b, 1] / binertia[b, 1],
                                   bangmom[b, 2] / binertia[b, 2], False)
                bomega[b, 0] = ox
                bomega[b, 1] = oy
                bomega[b, 2] = oz
            else:
                ci = cl / binertia[b, 0]
                for a in range(3):
                    bomega[b, a] = keep * bomega[b, a] + ci * btorque[b, a]
        fstate[FS_NPOS] += 1.0
        if fstate[FS_NPOS] > FIRE_N_DELAY:
            dt = min(dt * FIRE_F_INC, dt_max)
            fstate[FS_ALPHA] = alpha * FIRE_F_ALPHA
    elif pw < 0.0:
        for b in range(nb):
            for a in range(3):
                bvel[b, a] = 0.0
                bomega[b, a] = 0.0
                bangmom[b, a] = 0.0
        fstate[FS_NPOS] = 0.0
        fstate[FS_ALPHA] = FIRE_ALPHA0
        if fstate[FS_STEPS] > FIRE_N_DELAY:
            dt = max(dt * FIRE_F_DEC, FIRE_DT_MIN * dt0)
    fstate[FS_DT] = dt
    return dt


@njit(cache=True, inline="always")
def _periodic(x, per, L):
    """Coordinate ``x`` put back in [0, L) on a periodic axis (``per != 0``); as it is otherwise."""
    if per != 0.0:
        if x >= L:
            x -= L
        elif x < 0.0:
            x += L
        if x >= L or x < 0.0:  # moved more than a period in a step: wrap fully
            x -= L * math.floor(x / L)
    return x


@njit(cache=True, inline="always")
def _moved2(spos, ref, s, w0, iw0, w1, iw1, w2, iw2):
    """Squared displacement of sphere ``s`` since the list build (``ref``), minimum image."""
    dx = _min_image(spos[s, 0] - ref[s, 0], w0, iw0)
    dy = _min_image(spos[s, 1] - ref[s, 1], w1, iw1)
    dz = _min_image(spos[s, 2] - ref[s, 2], w2, iw2)
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, inline="always")
def _speed_guard(v2, vmax2, b, fl, last, val):
    """The energy-growth guard on body ``b`` of squared speed ``v2``: the status bits, the last
    body over ``vmax2`` and its speed, updated (a nan trips it as non-finite)."""
    if not (v2 < vmax2):
        fl |= ST_SPEED if math.isfinite(v2) else ST_NONFINITE
        last = b
        val = math.sqrt(v2) if math.isfinite(v2) else v2
    return fl, last, val


@njit(cache=True, inline="always")
def sphere_bodies(brigid, sbody, soff, sarm):
    """Whether every body is one sphere at its centre (body ``b`` is sphere ``b``, not rigid, with
    zero offset and arm): then :func:`run_steps` takes the integrator's short path."""
    if sbody.size != brigid.size:
        return False
    for b in range(brigid.size):
        if (brigid[b] != 0 or sbody[b] != b or soff[b, 0] != 0.0 or soff[b, 1] != 0.0 or soff[b, 2] != 0.0
                or sarm[b, 0] != 0.0 or sarm[b, 1] != 0.0 or sarm[b, 2] != 0.0):
            return False
    return True


@njit(cache=True, inline="always")
def _kick_drift(lo, hi, half, dt, inv_m, inv_i, brigid, bpos, bvel, bomega, bquat, bangmom, binertia, bforce,
                btorque, per, L, mstart, mlist, soff, spos, sarm, ref, w0, iw0, w1, iw1, w2, iw2):
    """First half kick and drift of bodies ``lo..hi-1``, their members placed; returns the largest
    squared displacement of those members since the list build (``ref``)."""
    m2 = 0.0
    for b in range(lo, hi):
        im = inv_m[b]
        ii = inv_i[b]
        rigid = brigid[b] != 0
        if rigid:
            _rigid_kick(b, bquat, bangmom, binertia, bomega, btorque, half)
            _free_rotation(b, bquat, bangmom, binertia, dt)
        for a in range(3):
            bvel[b, a] += half * bforce[b, a] * im
            if not rigid:
                bomega[b, a] += half * btorque[b, a] * ii
            x = _periodic(bpos[b, a] + dt * bvel[b, a], per[a], L[a])
            bpos[b, a] = x
        for k in range(mstart[b], mstart[b + 1]):
            s = mlist[k]
            _member_position(s, b, bpos, bquat, soff, spos, sarm)
            d2 = _moved2(spos, ref, s, w0, iw0, w1, iw1, w2, iw2)
            if d2 > m2:
                m2 = d2
    return m2


@njit(cache=True, inline="always")
def _load_kick(c, lo, hi, half, damp, vmax2, gx, gy, gz, inv_m, inv_i, brigid, bmass, binertia, bvel, bomega,
               bquat, bangmom, bforce, btorque, mstart, mlist, sforce, storque, sarm, cst, clast, cval):
    """Loads of bodies ``lo..hi-1`` (gravity plus their members' forces, in sphere order, as
    :func:`body_loads`), damping and the second half kick; the status bits, the last body over
    the speed guard and its speed go to ``cst[c]``, ``clast[c]`` (-1: none), ``cval[c]``."""
    fl = ST_OK
    last = -1
    val = 0.0
    for b in range(lo, hi):
        _gravity_load(b, bmass, gx, gy, gz, bforce, btorque)
        for k in range(mstart[b], mstart[b + 1]):
            _add_member_load(mlist[k], b, sforce, storque, sarm, bforce, btorque)
        im = inv_m[b]
        ii = inv_i[b]
        v2 = 0.0
        rigid = brigid[b] != 0
        for a in range(3):
            if damp > 0.0:
                bforce[b, a] -= damp * bmass[b] * bvel[b, a]
                btorque[b, a] -= damp * binertia[b, a if rigid else 0] * bomega[b, a]
            bvel[b, a] += half * bforce[b, a] * im
            if not rigid:
                bomega[b, a] += half * btorque[b, a] * ii
            v2 += bvel[b, a] * bvel[b, a]
        if rigid:
            _rigid_kick(b, bquat, bangmom, binertia, bomega, btorque, half)
        fl, last, val = _speed_guard(v2, vmax2, b, fl, last, val)
    cst[c] = fl
    clast[c] = last
    cval[c] = val


@njit(cache=True, inline="always")
def _kick_drift_spheres(lo, hi, half, dt, inv_m, inv_i, bpos, bvel, bomega, bforce, btorque, per, L, spos, ref,
                        w0, iw0, w1, iw1, w2, iw2):
    """:func:`_kick_drift` where every body is one sphere at its centre (body ``b`` is sphere ``b``,
    not rigid, no offset, ``sarm`` zero): the same arithmetic, without the member lists, the
    rotation and the offset tests (they held a third of a 2,000-sphere step's integrator time)."""
    m2 = 0.0
    for b in range(lo, hi):
        im = inv_m[b]
        ii = inv_i[b]
        for a in range(3):
            bvel[b, a] += half * bforce[b, a] * im
            bomega[b, a] += half * btorque[b, a] * ii
            x = _periodic(bpos[b, a] + dt * bvel[b, a], per[a], L[a])
            bpos[b, a] = x
            spos[b, a] = x + 0.0  # as _member_position with a zero arm (-0.0 becomes 0.0 alike)
        d2 = _moved2(spos, ref, b, w0, iw0, w1, iw1, w2, iw2)
        if d2 > m2:
            m2 = d2
    return m2


@njit(cache=True, inline="always")
def _load_kick_spheres(c, lo, hi, half, damp, vmax2, gx, gy, gz, inv_m, inv_i, bmass, binertia, bvel, bomega,
                       bforce, btorque, sforce, storque, cst, clast, cval):
    """:func:`_load_kick` where every body is one sphere at its centre (as
    :func:`_kick_drift_spheres`): the load is the weight plus the sphere's force, summed in the
    same order; the torque is the sphere's own (its arm is zero)."""
    fl = ST_OK
    last = -1
    val = 0.0
    for b in range(lo, hi):
        m = bmass[b]
        im = inv_m[b]
        ii = inv_i[b]
        i0 = binertia[b, 0]
        v2 = 0.0
        for a in range(3):
            g = gx if a == 0 else (gy if a == 1 else gz)
            f = m * g + sforce[b, a]
            tq = 0.0 + storque[b, a]
            if damp > 0.0:
                f -= damp * m * bvel[b, a]
                tq -= damp * i0 * bomega[b, a]
            bforce[b, a] = f
            btorque[b, a] = tq
            v = bvel[b, a] + half * f * im
            bvel[b, a] = v
            bomega[b, a] += half * tq * ii
            v2 += v * v
        fl, last, val = _speed_guard(v2, vmax2, b, fl, last, val)
    cst[c] = fl
    clast[c] = last
    cval[c] = val


@njit(cache=True, parallel=True, error_model="numpy")
def _kick_drift_chunks(cb, cmax, half, dt, inv_m, inv_i, brigid, bpos, bvel, bomega, bquat, bangmom, binertia, bforce,
                       btorque, per, L, mstart, mlist, soff, spos, sarm, ref, w0, iw0, w1, iw1, w2, iw2, spheres):
    """:func:`_kick_drift` over the chunks of bodies ``cb[c]..cb[c+1]-1`` in parallel, each chunk's
    largest squared displacement to ``cmax[c]`` (``spheres``: :func:`_kick_drift_spheres`)."""
    for c in prange(cb.size - 1):
        if spheres:
            cmax[c] = _kick_drift_spheres(cb[c], cb[c + 1], half, dt, inv_m, inv_i, bpos, bvel, bomega, bforce,
                                          btorque, per, L, spos, ref, w0, iw0, w1, iw1, w2, iw2)
        else:
            cmax[c] = _kick_drift(cb[c], cb[c + 1], half, dt, inv_m, inv_i, brigid, bpos, bvel, bomega, bquat,
                                  bangmom, binertia, bforce, btorque, per, L, mstart, mlist, soff, spos, sarm, ref,
                                  w0, iw0, w1, iw1, w2, iw2)


@njit(cache=True, parallel=True, error_model="numpy")
def _load_kick_chunks(cb, half, damp, vmax2, gx, gy, gz, inv_m, inv_i, brigid, bmass, binertia, bvel, bomega, bquat,
                      bangmom, bforce, btorque, mstart, mlist, sforce, storque, sarm, cst, clast, cval, spheres):
    """:func:`_load_kick` over the chunks of bodies in parallel (chunk ``c``'s flags to slot ``c``;
    ``spheres``: :func:`_load_kick_spheres`)."""
    for c in prange(cb.size - 1):
        if spheres:
            _load_kick_spheres(c, cb[c], cb[c + 1], half, damp, vmax2, gx, gy, gz, inv_m, inv_i, bmass, binertia,
                               bvel, bomega, bforce, btorque, sforce, storque, cst, clast, cval)
        else:
            _load_kick(c, cb[c], cb[c + 1], half, damp, vmax2, gx, gy, gz, inv_m, inv_i, brigid, bmass, binertia,
                       bvel, bomega, bquat, bangmom, bforce, btorque, mstart, mlist, sforce, storque, sarm, cst, clast,
                       cval)


#: fixed chunks of bodies the integrator's parallel loops run over (each chunk reduces its own
#: largest displacement and its status flags, then the chunks are read in order)
STEP_CHUNKS = 64


@njit(cache=True)
def run_steps(n_steps, bpos, bvel, bomega, bquat, bangmom, brigid, bmass, binertia, sbody, soff, srad, sadh,
              spos, sarm, start, nbr, hist, ref, walls, whist, p, t, bforce, btorque, info, fstate):
    """Advance ``n_steps`` velocity-Verlet steps from time ``t``; stop early on a status flag.

    Bodies with ``brigid[b] == 0`` are isotropic spheres (``binertia[b, 0]`` is the moment of
    inertia, ``bomega`` integrated directly); rigid clumps (``brigid[b] == 1``) carry their
    body-frame angular momentum ``bangmom`` in the principal frame of ``binertia`` and rotate by
    :func:`_free_rotation` between the two half kicks. State arrays are updated in place; the
    neighbour list may be rebuilt, so the current ``(start, nbr, hist)`` are returned with
    ``(status, steps_done, n_rebuilds, t)``.

    Checks each step: non-finite positions, overlap above ``p.max_overlap`` of the smaller
    radius, any body faster than ``p.v_max`` (a sign of energy growth).

    With ``p.fire = 1`` the steps are FIRE minimisation steps: :func:`fire_mix` after each step
    mixes the velocities and adapts the time step, which starts from and is kept in
    ``fstate[FS_DT]`` (0: ``p.dt``); ``p.dt`` stays the nominal step (``dt_min`` is a fraction of
    it) and ``t`` advances by the steps taken. With ``p.fire = 0`` ``fstate`` is not touched.

    The integrator's loops run in parallel over :data:`STEP_CHUNKS` fixed chunks of bodies
    (:func:`_kick_drift_chunks`, :func:`_load_kick_chunks`); every body's arithmetic is the same
    whatever the thread count, and so are the bits.
    """
    nb = bpos.shape[0]
    ns = srad.size
    fire = p.fire != 0.0
    dt0 = p.dt
    dt = dt0
    if fire:
        if fstate[FS_DT] > 0.0:
            dt = fstate[FS_DT]
        else:
            fstate[FS_DT] = dt
        p = Params(dt, *p[1:])  # the contact loop's dt (tangential springs) follows the FIRE step
    half = 0.5 * dt
    skin = p.skin
    damp = p.damp
    vmax2 = p.v_max * p.v_max
    L = np.array([p.lx, p.ly, p.lz])
    per = np.array([p.per_x, p.per_y, p.per_z])
    w0, iw0 = image_scale(p.lx, p.per_x)
    w1, iw1 = image_scale(p.ly, p.per_y)
    w2, iw2 = image_scale(p.lz, p.per_z)
    sforce = np.zeros((ns, 3))
    storque = np.zeros((ns, 3))
    status = ST_OK
    rebuilds = 0
    step = 0
    inv_m = 1.0 / bmass
    inv_i = 1.0 / binertia[:, 0]
    work = force_work(start, nbr)
    # the members of each body, in sphere order (so a body's load sums them in the order
    # body_loads does), and the bodies' chunks
    mstart, mlist = counting_sort(sbody, ns, nb)
    spheres = sphere_bodies(brigid, sbody, soff, sarm)  # sphere beds: the integrator's short path
    nch = min(STEP_CHUNKS, max(nb, 1))
    cb = np.empty(nch + 1, np.int64)
    for c in range(nch + 1):
        cb[c] = (c * nb) // nch
    cmax = np.zeros(nch)
    cst = np.zeros(nch, np.int64)
    clast = np.full(nch, -1, np.int64)
    cval = np.zeros(nch)
    gx, gy, gz = p.gx, p.gy, p.gz
    for step in range(n_steps):
        # kick (half) and drift, members placed, largest displacement since the list build
        _kick_drift_chunks(cb, cmax, half, dt, inv_m, inv_i, brigid, bpos, bvel, bomega, bquat, bangmom, binertia,
                           bforce, btorque, per, L, mstart, mlist, soff, spos, sarm, ref, w0, iw0, w1, iw1, w2, iw2,
                           spheres)
        dmax2 = 0.0
        for c in range(nch):
            if cmax[c] > dmax2:
                dmax2 = cmax[c]
        # Verlet list: rebuild when any sphere moved more than half the skin
        if math.sqrt(dmax2) > 0.5 * skin:
            start, nbr, hist = build_neighbours(spos, srad, sbody, p, start, nbr, hist)
            work = force_work(start, nbr)
            for s in range(ns):
                ref[s, 0] = spos[s, 0]
                ref[s, 1] = spos[s, 1]
                ref[s, 2] = spos[s, 2]
            rebuilds += 1
        t += dt
        st = compute_forces(spos, sarm, srad, sbody, sadh, bvel, bomega, bmass, start, nbr, hist, work, walls,
                            whist, p, t, sforce, storque, info)
        # body loads, kick (half), damping, checks; each chunk keeps its flags and its last
        # offending body, read in chunk order below (the last offender wins, as in one loop)
        _load_kick_chunks(cb, half, damp, vmax2, gx, gy, gz, inv_m, inv_i, brigid, bmass, binertia, bvel, bomega,
                          bquat, bangmom, bforce, btorque, mstart, mlist, sforce, storque, sarm, cst, clast, cval, spheres)
        for c in range(nch):
            if clast[c] >= 0:
                st |= cst[c]
                info[0] = clast[c]
                info[2] = cval[c]
        if st != ST_OK:
            status = st
            return start, nbr, hist, status, step + 1, rebuilds, t
        if fire:
            dtn = fire_mix(bvel, bomega, bquat, bangmom, brigid, binertia, bforce, btorque, fstate, dt0,
                           p.fire_dt_max if p.fire_dt_max > 0.0 else dt0)
            if dtn != dt:
                dt = dtn
                half = 0.5 * dt
                p = Params(dt, *p[1:])
    return start, nbr, hist, status, n_steps, rebuilds, t
