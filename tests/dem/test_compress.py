"""The compress protocol: the FIRE minimiser (kernels.fire_mix in run_steps) and the jamming
protocol of O'Hern et al. (grow, minimise, bisect) for spheres and clumps."""

import math

import numba
import numpy as np
import pytest

from meltcast.dem import kernels as K
from meltcast.dem.engine import Container, Material, Simulation, _quat_matrix
from meltcast.dem.pack import Protocol, _fire_dt_max, _network_omega, pack

DT = 1e-5


def _state(alpha=K.FIRE_ALPHA0, npos=0.0, dt=DT, steps=0.0):
    return np.array([alpha, npos, dt, steps], dtype=float)


def _mix(vel, force, fs, omega=None, torque=None, quat=None, angmom=None, rigid=None, inertia=None,
         dt_max=10 * DT):
    nb = vel.shape[0]
    omega = np.zeros((nb, 3)) if omega is None else omega
    torque = np.zeros((nb, 3)) if torque is None else torque
    quat = np.tile([1.0, 0, 0, 0], (nb, 1)) if quat is None else quat
    angmom = np.zeros((nb, 3)) if angmom is None else angmom
    rigid = np.zeros(nb, np.int64) if rigid is None else rigid
    inertia = np.ones((nb, 3)) if inertia is None else inertia
    dt = K.fire_mix(vel, omega, quat, angmom, rigid, inertia, force, torque, fs, DT, dt_max)
    return dt, omega, angmom


# --------------------------------------------------------------------------------------------
# the FIRE update
# --------------------------------------------------------------------------------------------
def test_downhill_mixes_the_velocities_toward_the_force():
    v = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    f = np.array([[1.0, 1.0, 0], [0, 2.0, 0]])  # P = 1 + 2 > 0
    v0 = v.copy()
    fs = _state()
    dt, _, _ = _mix(v, f, fs)
    a = K.FIRE_ALPHA0
    np.testing.assert_allclose(v, (1 - a) * v0 + a * np.linalg.norm(v0) / np.linalg.norm(f) * f, rtol=1e-14)
    assert dt == DT and fs[K.FS_NPOS] == 1 and fs[K.FS_ALPHA] == a and fs[K.FS_STEPS] == 1


def test_after_n_delay_downhill_steps_the_step_grows_and_alpha_shrinks_up_to_dt_max():
    fs = _state()
    dts = []
    for _ in range(K.FIRE_N_DELAY + 30):
        dts.append(_mix(np.array([[1.0, 0, 0]]), np.array([[1.0, 0, 0]]), fs, dt_max=2 * DT)[0])
    assert all(d == DT for d in dts[:K.FIRE_N_DELAY])
    assert dts[K.FIRE_N_DELAY] == pytest.approx(K.FIRE_F_INC * DT, rel=1e-14)
    assert max(dts) == 2 * DT and dts[-1] == 2 * DT  # capped
    assert fs[K.FS_ALPHA] == pytest.approx(K.FIRE_ALPHA0 * K.FIRE_F_ALPHA**30, rel=1e-12)


def test_uphill_stops_everything_resets_alpha_and_halves_the_step_after_the_delay():
    fs = _state(alpha=0.05, npos=40, dt=4 * DT, steps=5)
    v = np.array([[1.0, 2.0, 3.0]])
    w = np.array([[4.0, 0, 0]])
    dt, w, _ = _mix(v, np.array([[-1.0, 0, 0]]), fs, omega=w)
    assert dt == 4 * DT  # in the initial delay the step is kept (FIRE 2.0)
    assert not v.any() and not w.any()
    assert fs[K.FS_ALPHA] == K.FIRE_ALPHA0 and fs[K.FS_NPOS] == 0
    for _ in range(10):
        fs[K.FS_STEPS] = K.FIRE_N_DELAY + 1
        dt, _, _ = _mix(np.array([[1.0, 0, 0]]), np.array([[-1.0, 0, 0]]), fs)
    assert dt == pytest.approx(K.FIRE_DT_MIN * DT, rel=1e-14)  # halved each time, floored


def test_no_power_changes_nothing():
    v = np.array([[1.0, 0, 0]])
    fs = _state(alpha=0.1, npos=3)
    before = fs.copy()
    dt, _, _ = _mix(v, np.array([[0.0, 1.0, 0]]), fs)  # force normal to the motion: P = 0
    assert dt == DT and v[0, 0] == 1.0 and fs[K.FS_ALPHA] == before[K.FS_ALPHA]
    assert fs[K.FS_NPOS] == before[K.FS_NPOS]


def test_a_clump_turns_its_angular_momentum_toward_the_torque_in_its_body_frame():
    c, s = math.cos(0.3), math.sin(0.3)
    q = np.array([[c, 0.0, s, 0.0]])  # 0.6 rad about y
    R = _quat_matrix(q[0])
    inertia = np.array([[1.0, 2.0, 3.0]])
    L = np.array([[0.5, 0.2, -0.1]])  # body frame
    omega = (R @ (L[0] / inertia[0]))[None, :]
    torque = np.array([[0.3, 1.0, 0.2]])
    assert float(torque[0] @ omega[0]) > 0
    L0 = L.copy()
    _, omega, L = _mix(np.zeros((1, 3)), np.zeros((1, 3)), _state(), omega=omega.copy(), torque=torque, quat=q,
                       angmom=L, rigid=np.array([1]), inertia=inertia)
    a = K.FIRE_ALPHA0
    tb = R.T @ torque[0]
    np.testing.assert_allclose(L[0], (1 - a) * L0[0] + a * np.linalg.norm(L0) / np.linalg.norm(tb) * tb, rtol=1e-12)
    np.testing.assert_allclose(omega[0], R @ (L[0] / inertia[0]), rtol=1e-12)


# --------------------------------------------------------------------------------------------
# FIRE inside run_steps
# --------------------------------------------------------------------------------------------
def _squeezed_lattice(jitter=0.03, seed=0):
    """27 spheres on a simple cubic lattice in a periodic cube, 2 % overlap, jittered: a
    mechanically stable, compressed packing out of force balance."""
    rng = np.random.default_rng(seed)
    a = 1.0e-3
    g = (np.arange(3) + 0.5) * a
    pos = np.array([(x, y, z) for x in g for y in g for z in g])
    pos += rng.uniform(-jitter * a, jitter * a, pos.shape)
    return Simulation.from_spheres(pos, np.full(27, 0.51e-3), Material(friction=0.0), Container("cube", (3 * a,)),
                                   gravity=0.0)


def _max_force(sim):
    return float(np.abs(sim.force).max())


def test_the_network_frequency_of_one_hertz_pair_is_exact():
    r, d = 0.5e-3, 0.01e-3
    mat = Material(friction=0.0)
    sim = Simulation.from_spheres([[1e-3, 1e-3, 1e-3], [1e-3 + 2 * r - d, 1e-3, 1e-3]], [r, r], mat,
                                  Container("cube", (5e-3,)), gravity=0.0)
    k = 2 * mat.e_star * math.sqrt(r / 2 * d)  # tangent stiffness dF/dd of the Hertz law
    assert _network_omega(sim) == pytest.approx(math.sqrt(2 * k / sim.mass[0]), rel=1e-9)  # k / m*
    sim.pos[1, 0] += 2 * d  # apart: no contact, the largest FIRE step
    sim.scale_radii(1.0)
    assert _network_omega(sim) == 0.0 and _fire_dt_max(sim, 10.0, 0.8) == 10 * sim.dt


def test_fire_brings_a_squeezed_lattice_to_force_balance_faster_than_plain_dynamics():
    fire, plain = _squeezed_lattice(), _squeezed_lattice()
    f0 = _max_force(fire)
    fire.fire[:] = (K.FIRE_ALPHA0, 0, fire.dt, 0)
    dt_max = _fire_dt_max(fire, Protocol._DT_CAP, Protocol._DT_SAFETY)
    assert 1.5 * fire.dt < dt_max < 3 * fire.dt  # 4 % overlaps: stiff contacts, about twice the step
    fire.set_params(fire=1.0, fire_dt_max=dt_max)
    fire.run(1500)
    plain.run(1500)
    assert _max_force(fire) < 1e-6 * f0  # force balance
    assert _max_force(plain) > 100 * _max_force(fire)  # the dashpots alone are far slower
    assert fire.fire[K.FS_DT] > fire.dt and fire.fire[K.FS_STEPS] == 1500
    assert fire.time > plain.time  # the clock ran on with the larger FIRE steps
    assert not plain.fire.any()  # with fire = 0 the state is not touched


def test_fire_results_do_not_depend_on_the_thread_count():
    out = []
    before = numba.get_num_threads()
    try:
        for n in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(n)
            sim = _squeezed_lattice(seed=3)
            sim.fire[:] = (K.FIRE_ALPHA0, 0, sim.dt, 0)
            sim.set_params(fire=1.0, fire_dt_max=2 * sim.dt)
            sim.run(400)
            out.append((sim.pos.copy(), sim.vel.copy(), sim.fire.copy()))
    finally:
        numba.set_num_threads(before)
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------------------------
# the protocol: grow, minimise, bisect
# --------------------------------------------------------------------------------------------
SPHERES = dict(mono_mm=1.0, n_particles=100, friction=0.0, protocol="compress", seed=1)


@pytest.fixture(scope="module")
def jammed():
    return pack(**SPHERES)


def test_compress_ends_at_a_jammed_state_just_above_an_unjammed_one(jammed):
    r = jammed
    h = r.history
    last = h[-1]
    assert last["jammed"] and last["energy_per_particle"] > Protocol._U_ZERO
    assert 0 < last["dphi"] <= Protocol._PHI_TOL  # reached by the last, smallest growth
    assert r.phi_core == pytest.approx(last["phi"], rel=1e-12) and r.phi_core == r.phi_bulk
    # the bracket: an unjammed minimum within two tolerances below the result
    below = max(x["phi"] for x in h if not x["jammed"] and x["phi"] < last["phi"])
    assert last["phi"] * (1 - 2 * Protocol._PHI_TOL) < below < last["phi"]
    # measured 0.6303 (N = 100: smaller packings jam lower than ~0.64; test_pack has N = 120)
    assert 0.615 < r.phi_core < 0.64


def test_the_step_grows_until_the_first_jam_then_halves_at_every_turn(jammed):
    h = jammed.history
    first = next(k for k, x in enumerate(h) if x["jammed"])
    assert all(x["dphi"] == Protocol._DPHI0 and not x["jammed"] for x in h[:first])
    for prev, cur in zip(h[first:], h[first + 1:]):
        turned = (cur["dphi"] > 0) != (prev["dphi"] > 0)
        assert abs(cur["dphi"]) == abs(prev["dphi"]) * (0.5 if turned else 1.0)
        assert (cur["dphi"] < 0) == prev["jammed"]  # shrink after a jammed minimum, grow after an unjammed one
    for x in h:  # zero energy (unjammed) or a finite plateau (jammed)
        assert (x["energy_per_particle"] >= Protocol._U_ZERO) == x["jammed"]


def test_compress_is_reproducible_and_the_budget_ends_it_part_way(jammed):
    again = pack(**SPHERES)
    np.testing.assert_array_equal(again.positions, jammed.positions)
    assert again.history == jammed.history
    short = pack(**{**SPHERES, "max_steps": 3000})
    assert short.n_steps == 3000 and short.phi_core < 0.35  # still a gas: the run stops where it is
    assert short.history == jammed.history[:len(short.history)]


def test_frictional_spheres_jam_looser():
    r = pack(**{**SPHERES, "friction": 0.3})
    assert r.history[-1]["jammed"]
    assert 0.55 < r.phi_core < 0.60  # measured 0.5695 (N = 2,000: see docs/validation.md)


def test_compress_refuses_adhesion_before_any_work():
    from meltcast.errors import MeltcastError

    # adhesive contacts at rest keep an elastic overlap: no zero-energy state, no jamming point
    with pytest.raises(MeltcastError, match="compress protocol jams repulsive contacts"):
        pack(**{**SPHERES, "bond_number": 1.0})


# --------------------------------------------------------------------------------------------
# wide size ranges: the first step's cap, the cube's size, and mass scaling
# --------------------------------------------------------------------------------------------
def _touching_pair(ratio, gap=1e-9):
    """A coarse sphere and a fine one ``ratio`` times smaller, ``gap`` (relative) from touching,
    alone in a periodic cube."""
    R = 0.5e-3
    r = R / ratio
    c = np.array([2e-3, 2e-3, 2e-3])
    pos = np.array([c, c + [(R + r) * (1 + gap), 0, 0]])
    return Simulation.from_spheres(pos, np.array([R, r]), Material(friction=0.0), Container("cube", (8e-3,)),
                                   gravity=0.0)


def test_the_first_growth_overlaps_a_touching_fine_sphere_by_at_most_the_cap():
    from meltcast.dem.pack import RunSettings

    ratio = 50.0
    sim = _touching_pair(ratio)
    proto = Protocol(sim, RunSettings(protocol="compress", max_steps=200))
    dphi = proto.state["dphi"]
    assert dphi == pytest.approx((1 + Protocol._GROWTH_OVERLAP / (1 + ratio)) ** 3 - 1, rel=1e-12)
    assert dphi < Protocol._DPHI0
    r_fine = sim.srad[1]
    proto.step(progress_stub())  # the growth, then FIRE's first chunk
    # the overlap the growth made, over the grown fine radius: the cap (the 2 % step would be 34 %)
    grown = (1 + dphi) ** (1 / 3)
    made = (grown - 1) * (sim.srad[0] / grown + r_fine) / (r_fine * grown)
    assert made == pytest.approx(Protocol._GROWTH_OVERLAP / grown, rel=1e-6)
    while not proto.step(progress_stub()):
        pass  # runs to its budget without the overlap guard stopping it


def progress_stub():
    class _P:
        def advance(self, n):
            pass
    return _P()


def test_a_narrow_size_range_keeps_the_two_percent_first_step():
    from meltcast.dem.pack import RunSettings

    sim = _touching_pair(10.0)  # (1 + 0.1 / 11)^3 - 1 = 2.75 % > 2 %
    assert Protocol(sim, RunSettings(protocol="compress")).state["dphi"] == Protocol._DPHI0


def test_a_compress_cube_too_small_for_its_grown_particles_is_refused_with_the_count_it_needs():
    from meltcast.errors import MeltcastError

    with pytest.raises(MeltcastError, match=r"compress cube for 10 particles .* use about (\d+) particles or more") as e:
        pack(mono_mm=1.0, n_particles=10, protocol="compress")
    need = int(e.value.args[0].split("use about ")[1].split()[0])
    r = pack(mono_mm=1.0, n_particles=need, protocol="compress", max_steps=10)  # the count it names is enough
    assert r.n_particles == need


def test_growing_spheres_past_the_periodic_length_is_refused():
    from meltcast.errors import MeltcastError

    sim = _touching_pair(2.0)
    with pytest.raises(MeltcastError, match="no longer fit the periodic length"):
        sim.scale_radii(4.0)  # a pair of 4 mm coarse spheres reaches 4.1 mm with the skin: past half the 8 mm cube
    assert sim.srad[0] == 0.5e-3  # nothing changed


def test_mass_scaling_changes_nothing_for_equal_spheres(jammed):
    again = pack(**SPHERES, mass_scaling=False)  # on by default
    np.testing.assert_array_equal(again.positions, jammed.positions)
    assert again.history == jammed.history and again.dt == jammed.dt


def test_mass_scaling_gives_every_sphere_the_coarse_ones_period_and_restores_the_masses():
    from meltcast.dem.pack import RunSettings, _phi_cube

    sim = _touching_pair(8.0, gap=0.05)
    m0, i0, dt0 = sim.mass.copy(), sim.inertia.copy(), sim.dt
    phi0 = _phi_cube(sim)
    proto = Protocol(sim, RunSettings(protocol="compress", mass_scaling=True, max_steps=100))
    np.testing.assert_allclose(sim.mass, m0 * [1.0, 64.0], rtol=1e-12)  # (R / r)^2
    np.testing.assert_allclose(sim.inertia, i0 * np.array([[1.0], [64.0]]), rtol=1e-12)
    assert sim.dt == pytest.approx(8.0 * dt0, rel=1e-12)  # Rayleigh's step of the coarse sphere
    assert _phi_cube(sim, proto.true_masses()) == pytest.approx(phi0, rel=1e-12)
    while not proto.step(progress_stub()):
        pass
    grown = (sim.srad[0] / 0.5e-3) ** 3  # the radii grew; the masses follow them, unscaled again
    np.testing.assert_allclose(sim.mass, m0 * grown, rtol=1e-9)
    assert sim.dt == dt0


def test_the_cap_counts_a_clump_member_that_grows_with_its_offset():
    from meltcast.dem.engine import BodyShape
    from meltcast.dem.pack import RunSettings

    # a sphere R with a fine tip (r = R / 20) on a stalk, 2R out: growing the body moves the tip's
    # surface by (s - 1)(2R + r), so two tips touching overlap (s - 1) 2 (2R + r) / r of r
    R = 0.5e-3
    r = R / 20
    vol = 4 / 3 * math.pi * R**3
    tip = BodyShape(np.array([[0.0, 0, 0], [2 * R, 0, 0]]), np.array([R, r]), vol, (0.4 * vol * R**2,) * 3)
    c = np.array([3e-3, 3e-3, 3e-3])
    pos = np.array([c, c + [4 * R + 2 * r * (1 + 1e-9), 0, 0]])
    quat = np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 1]])  # the second turned half round z: tips face
    sim = Simulation.from_bodies(pos, quat, [tip, tip], Material(friction=0.0), Container("cube", (12e-3,)),
                                 gravity=0.0)
    proto = Protocol(sim, RunSettings(protocol="compress", max_steps=300))
    reach = 2 * (2 * R + r) / r
    assert proto.state["dphi"] == pytest.approx((1 + Protocol._GROWTH_OVERLAP / reach) ** 3 - 1, rel=1e-9)
    # the spheres' rule (1 + R / r = 21 here) would allow four times the growth: a 39 % overlap, past the guard
    while not proto.step(progress_stub()):
        pass
