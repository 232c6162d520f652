"""Rigid clumps in the DEM: free rotation, and the shared contact loop."""

import numpy as np
import pytest

from meltcast.dem.engine import BodyShape, Container, Material, Simulation

R = 0.5e-3


def rod(n=3, spacing=0.5e-3):
    """n spheres on the x axis; principal moments distinct on purpose (I1 < I2 < I3)."""
    c = np.zeros((n, 3))
    c[:, 0] = (np.arange(n) - (n - 1) / 2) * spacing
    vol = n * 4 / 3 * np.pi * R**3 * 0.9
    return BodyShape(c, np.full(n, R), vol, (0.4 * vol * R**2, 1.3 * vol * R**2, 1.6 * vol * R**2))


def free(shape, omega, steps):
    sim = Simulation.from_bodies(np.array([[0.01, 0.01, 0.01]]), None, [shape], Material(),
                                 Container("cube", (0.02,)), gravity=0.0)
    sim.set_angular_velocity(np.array([omega]))
    e0, l0 = sim.kinetic_energy(), sim.angular_momentum()
    hist = []
    for _ in range(steps // 100):
        sim.run(100)
        hist.append(sim.omega[0].copy())
    return sim, e0, l0, np.array(hist)


def test_free_tumbling_conserves_energy_and_angular_momentum():
    sim, e0, l0, _ = free(rod(), [30.0, 50.0, -20.0], 10000)
    assert sim.kinetic_energy() == pytest.approx(e0, rel=1e-6)
    np.testing.assert_allclose(sim.angular_momentum(), l0, rtol=1e-6, atol=1e-6 * np.abs(l0).max())
    assert abs(np.linalg.norm(sim.quat[0]) - 1) < 1e-12


def test_intermediate_axis_is_unstable_the_others_are_not():
    # spin mostly about the principal axis k, with a tiny perturbation on the others
    shape = rod()
    flips = {}
    for k in range(3):
        w_body = np.full(3, 0.01)
        w_body[k] = 200.0
        sim, _, _, _ = free(shape, w_body, 20000)
        # what is left of the body-frame spin about axis k after 20,000 steps
        flips[k] = sim.angmom[0, k] / sim.inertia[0, k] / 200.0
    assert flips[0] == pytest.approx(1.0, abs=0.05)  # smallest-moment axis: stable
    assert flips[2] == pytest.approx(1.0, abs=0.05)  # largest-moment axis: stable
    assert flips[1] < 0.9  # intermediate axis: the spin has tumbled away


def test_one_sphere_clump_is_the_sphere_engine():
    pos = np.array([[0.005, 0.005, 0.002], [0.0052, 0.0051, 0.0035]])
    m = Material()
    a = Simulation.from_spheres(pos, [R, R], m, Container("periodic", (0.01, 0.01)))
    one = BodyShape(np.zeros((1, 3)), np.array([R]), 4 / 3 * np.pi * R**3, (0.4 * 4 / 3 * np.pi * R**5,) * 3)
    b = Simulation.from_bodies(pos, None, [one, one], m, Container("periodic", (0.01, 0.01)))
    a.run(3000)
    b.run(3000)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.omega, b.omega)


def test_clump_rests_on_a_floor_with_balanced_torque():
    shape = rod()
    sim = Simulation.from_bodies(np.array([[0.005, 0.005, 0.0012]]), [[np.cos(0.2), 0, np.sin(0.2), 0]],
                                 [shape], Material(friction=0.5), Container("periodic", (0.01, 0.01)))
    sim.run(60000)
    assert sim.kinetic_energy() < 1e-12
    # lying flat: the rod axis (body x) is horizontal
    from meltcast.dem.engine import _quat_matrix

    axis = _quat_matrix(sim.quat[0]) @ np.array([1.0, 0, 0])
    assert abs(axis[2]) < 1e-3
    assert np.abs(sim.torque[0]).max() < 1e-9 * sim.mass[0] * 9.81 * R


def test_a_free_rotation_keeps_the_length_of_l_and_turns_by_the_exact_angle():
    """The five sub-rotations of NO_SQUISH take cos and sin of each angle from the half angle's
    (two library calls, not four): each must stay an exact rotation, even at large angles."""
    from meltcast.dem import kernels as K

    inertia = np.array([[1.0, 2.0, 3.0]])
    rng = np.random.default_rng(5)
    for h in (1e-6, 1e-2, 0.7, 2.9):  # angles from 1e-6 to ~9 rad a call
        quat = np.array([[1.0, 0.0, 0.0, 0.0]])
        angmom = rng.normal(size=(1, 3)) * 3.0
        n0 = np.linalg.norm(angmom)
        for _ in range(50):
            K._free_rotation(0, quat, angmom, inertia, h)
        assert np.linalg.norm(angmom) == pytest.approx(n0, rel=1e-13)
        assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-14)
    # about one principal axis alone: a rotation by phi = h L / I, exactly
    quat = np.array([[1.0, 0.0, 0.0, 0.0]])
    angmom = np.array([[0.0, 0.0, 6.0]])
    K._free_rotation(0, quat, angmom, inertia, 0.4)  # phi = 0.8 rad about z
    np.testing.assert_allclose(quat[0], [np.cos(0.4), 0.0, 0.0, np.sin(0.4)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(angmom[0], [0.0, 0.0, 6.0], rtol=0, atol=1e-15)
