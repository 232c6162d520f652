"""Physics invariants of the DEM engine (spheres)."""

import math

import numpy as np
import pytest

from meltcast.dem import kernels as K
from meltcast.dem.engine import Container, Material, Simulation, UnstableSimulationError, rayleigh_time

BOX = Container("periodic", (0.01, 0.01))
R = 0.5e-3


def drop(material, v0=0.5, steps=3000):
    sim = Simulation.from_spheres(np.array([[0.005, 0.005, R * 1.6]]), np.array([R]), material, BOX, gravity=0.0)
    sim.vel[0, 2] = -v0
    sim.run(steps)
    return sim


@pytest.mark.parametrize("law, e, tol", [("hertz", 0.5, 0.01), ("hertz", 0.9, 0.01), ("hertz", 0.3, 0.015),
                                         ("linear", 0.5, 0.01), ("linear", 0.3, 0.015)])
def test_sphere_on_floor_rebounds_with_the_set_restitution(law, e, tol):
    sim = drop(Material(restitution=e, friction=0.0, law=law))
    assert sim.vel[0, 2] / 0.5 == pytest.approx(e, abs=tol)


def test_rebound_under_gravity_is_independent_of_drop_height_for_hertz():
    m = Material(restitution=0.5, friction=0.0)
    es = []
    for v0 in (0.1, 0.5, 1.0):
        es.append(drop(m, v0).vel[0, 2] / v0)
    assert max(es) - min(es) < 0.03  # Tsuji damping: e independent of v (to the step error)


def two_spheres(material, b=0.0, v=0.4, dt_scale=1.0):
    """Head-on (b = 0) or oblique (impact parameter b, in radii) collision, no gravity."""
    pos = np.array([[0.0135, 0.015, 0.015], [0.0165, 0.015 + b * R, 0.015]])
    rad = np.array([R, 0.8 * R])
    sim = Simulation.from_spheres(pos, rad, material, Container("cube", (0.03,)), gravity=0.0,
                                  dt_scale=dt_scale)
    sim.vel[0, 0] = v
    sim.vel[1, 0] = -v
    return sim


@pytest.mark.parametrize("b", [0.0, 0.9])
def test_undamped_collision_conserves_energy_and_momentum(b):
    # at a quarter of the default step the Verlet energy error of one Hertz contact is ~1e-5
    sim = two_spheres(Material(restitution=1.0, friction=0.0), b=b, dt_scale=0.25)
    p0 = (sim.mass[:, None] * sim.vel).sum(axis=0)
    e0 = sim.kinetic_energy()
    sim.run(6000)  # 2.1 mm gap at 0.8 m/s: contact near step 1240, one collision only
    assert np.abs(sim.vel).max() > 0
    p1 = (sim.mass[:, None] * sim.vel).sum(axis=0)
    np.testing.assert_allclose(p1, p0, atol=1e-12 * np.abs(sim.mass * 0.4).max())
    assert sim.kinetic_energy() == pytest.approx(e0, rel=2e-4)
    assert sim.vel[0, 0] < 0 or abs(sim.vel[0, 1]) > 0.05  # they collided (bounced or deflected)


def test_frictional_oblique_collision_conserves_momentum_and_angular_momentum():
    sim = two_spheres(Material(restitution=0.7, friction=0.5), b=1.0)
    def L_total(s):
        r = s.pos
        return (np.cross(r, s.mass[:, None] * s.vel) + s.inertia * s.omega).sum(axis=0)
    p0 = (sim.mass[:, None] * sim.vel).sum(axis=0)
    L0 = L_total(sim)
    sim.run(3000)
    assert np.abs(sim.omega).max() > 0  # friction spun them
    np.testing.assert_allclose((sim.mass[:, None] * sim.vel).sum(axis=0), p0, atol=1e-15)
    np.testing.assert_allclose(L_total(sim), L0, atol=1e-15)


def test_forces_are_equal_and_opposite_and_torques_balance():
    rng = np.random.default_rng(0)
    n = 60
    L = 0.004
    pos = rng.random((n, 3)) * L
    rad = rng.uniform(0.3e-3, 0.5e-3, n)
    sim = Simulation.from_spheres(pos, rad, Material(friction=0.5, rolling_friction=0.1),
                                  Container("cube", (0.012,)), gravity=0.0, max_overlap=10.0)
    sim.vel[:] = rng.normal(size=(n, 3)) * 0.1
    sim.omega[:] = rng.normal(size=(n, 3)) * 50
    start, nbr, hist, _ = sim._nl
    hist[:] = rng.normal(size=hist.shape) * 1e-6
    F = np.zeros((n, 3))
    T = np.zeros((n, 3))
    K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega, sim.mass, start, nbr, hist,
                     K.force_work(start, nbr), sim.walls, sim.whist, sim.params, sim.t, F, T, np.zeros(3))
    assert np.abs(F).max() > 0
    scale = np.abs(F).max()
    np.testing.assert_allclose(F.sum(axis=0), 0.0, atol=1e-12 * scale * n)
    total_torque = (np.cross(sim.spos, F) + T).sum(axis=0)
    np.testing.assert_allclose(total_torque, 0.0, atol=1e-12 * scale * n * 0.01)


@pytest.mark.parametrize("tilt_deg, mu", [(20.0, 0.5), (40.0, 0.1)])
def test_sphere_on_an_incline_rolls_or_slides_as_coulomb_says(tilt_deg, mu):
    # gravity tilted by theta on a horizontal floor == an incline. A solid sphere rolls without
    # slipping (a = 5/7 g sin) while tan(theta) <= 7/2 mu, and slides (a = g (sin - mu cos))
    # beyond it.
    th = math.radians(tilt_deg)
    g = 9.81
    m = Material(friction=mu, restitution=0.5)
    sim = Simulation.from_spheres(np.array([[0.002, 0.005, R * 0.999]]), np.array([R]), m,
                                  Container("periodic", (0.02, 0.01)), gravity=g)
    sim.set_params(gx=g * math.sin(th), gz=-g * math.cos(th))
    sim.run(500)  # settle the normal contact
    x0, v0, t0 = sim.pos[0, 0], sim.vel[0, 0], sim.time
    sim.run(2000)
    dt = sim.time - t0
    a = 2 * (sim.pos[0, 0] - x0 - v0 * dt) / dt**2
    if math.tan(th) <= 3.5 * mu:
        assert a == pytest.approx(5 / 7 * g * math.sin(th), rel=0.02)
        # no slip: v = omega x r at the contact
        assert sim.vel[0, 0] == pytest.approx(sim.omega[0, 1] * R, rel=0.02)
    else:
        assert a == pytest.approx(g * (math.sin(th) - mu * math.cos(th)), rel=0.02)
        assert sim.vel[0, 0] > 1.1 * sim.omega[0, 1] * R


def test_sphere_at_rest_on_floor_stays_at_rest():
    sim = Simulation.from_spheres(np.array([[0.005, 0.005, R]]), np.array([R]), Material(), BOX)
    sim.run(20000)
    # static overlap of Hertz: d = (3 m g / (4 E* sqrt(R)))^(2/3)
    mat = Material()
    d = (3 * sim.mass[0] * 9.81 / (4 * mat.e_star * math.sqrt(R))) ** (2 / 3)
    assert sim.pos[0, 2] == pytest.approx(R - d, rel=1e-3)
    assert abs(sim.vel[0, 2]) < 1e-6


def test_time_step_follows_the_rayleigh_bound():
    m = Material()
    sim = Simulation.from_spheres(np.array([[0.005, 0.005, 0.003], [0.005, 0.005, 0.001]]),
                                  np.array([R, R / 4]), m, BOX, dt_scale=0.5)
    assert sim.dt == pytest.approx(0.5 * 0.2 * rayleigh_time(R / 4, m))
    # peers: 1.07e-5 s for d = 1 mm with rho 1910 (ours 1905)
    assert 0.2 * rayleigh_time(R, Material(density=1910.0)) == pytest.approx(1.07e-5, rel=0.01)


def _crush_time(dt_scale):
    """A 1 mm sphere thrown down at 0.5 m/s onto a 20 um one lying on the floor: the fine
    sphere, pinned, is crushed past the overlap guard. The simulated time the guard stops it."""
    pos = np.array([[0.015, 0.015, 10e-6], [0.015, 0.015, 20e-6 + 0.5e-3 + 5e-6]])
    sim = Simulation.from_spheres(pos, np.array([10e-6, 0.5e-3]), Material(friction=0.0),
                                  Container("periodic", (0.03, 0.03)), gravity=0.0, dt_scale=dt_scale)
    sim.vel[1, 2] = -0.5
    with pytest.raises(UnstableSimulationError) as ei:
        sim.run(200_000)
    return sim.time, str(ei.value)


def test_an_overloaded_contact_is_told_apart_from_a_long_step():
    # the guard stops the crush at the same instant whatever the step: the load, not the step
    t1, msg = _crush_time(1.0)
    t2, _ = _crush_time(0.5)
    assert t2 == pytest.approx(t1, rel=0.02)
    assert "overloaded" in msg and "sizes 50 times apart" in msg and "\n" not in msg


def test_too_large_a_step_is_stopped_by_the_guard():
    sim = two_spheres(Material(restitution=0.5, friction=0.0), v=2.0)
    sim.set_params(dt=20 * sim.dt)
    with pytest.raises(UnstableSimulationError) as ei:
        sim.run(4000)
    msg = str(ei.value)
    assert "unstable simulation" in msg and "stable step is" in msg and "\n" not in msg
    assert ei.value.stable_dt == pytest.approx(sim.dt_stable)
    assert np.all(np.isfinite(sim.pos))


def test_periodic_box_must_be_wider_than_the_particles():
    from meltcast.errors import MeltcastError

    with pytest.raises(MeltcastError, match="too small"):
        Simulation.from_spheres(np.array([[0.001, 0.001, 0.001]]), np.array([1e-3]), Material(),
                                Container("periodic", (0.003, 0.003)))
