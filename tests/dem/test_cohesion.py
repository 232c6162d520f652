"""The adhesive contact (kernels' "Adhesion"): pull-off, sticking, energy, a resting cohesive bed,
determinism, and the true-size Bond numbers of scaled scenes."""

from __future__ import annotations

import json
import math

import numba
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from meltcast.cli import main
from meltcast.dem import kernels as K
from meltcast.dem.engine import Container, Material, Simulation
from meltcast.dem.pack import ContactSettings, SceneSettings, adhesion, pack
from meltcast.errors import MeltcastError

R = 0.5e-3  # sphere radius, m
GAMMA = 0.01  # surface energy, J/m^2
CUBE = Container("cube", (0.01,))


def _pair(v=0.0, gap=0.0, e=0.5, gamma=GAMMA, r2=R):
    """Two spheres on the x axis, ``gap`` apart (negative: overlapping), closing at ``v``."""
    mat = Material(density=1905, youngs_modulus=5e6, poisson=0.3, restitution=e, friction=0.3)
    x0 = 0.005 - (R + r2 + gap) / 2
    pos = np.array([[x0, 0.005, 0.005], [x0 + R + r2 + gap, 0.005, 0.005]])
    sim = Simulation.from_spheres(pos, [R, r2], mat, CUBE, gravity=0.0)
    sim.set_adhesion(gamma)
    sim.vel[0, 0], sim.vel[1, 0] = v / 2, -v / 2
    return sim


def _normal_force(sim) -> float:
    """Force on sphere 0 along the line towards sphere 1 (N; < 0: attraction pulls it there)."""
    start, nbr, hist, _ = sim._nl
    F, T, info = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(3)
    K.sphere_positions(sim.pos, sim.quat, sim.sbody, sim.soff, sim.spos, sim.sarm)
    K.compute_forces(sim.spos, sim.sarm, sim.srad, sim.sbody, sim.sadh, sim.vel, sim.omega, sim.mass, start, nbr,
                     hist.copy(), K.force_work(start, nbr), sim.walls, sim.whist.copy(), sim.params, sim.t, F, T, info)
    i = int(np.argmin(sim.pos[:, 0]))  # the left sphere (the engine may reorder bodies)
    return -float(F[i, 0])


def _jkr_pull_off(r1, r2, g1=GAMMA, g2=GAMMA):
    Rs = r1 * r2 / (r1 + r2)
    return 1.5 * math.pi * 2.0 * math.sqrt(g1 * g2) * Rs


@pytest.mark.parametrize("r2", [R, 0.2e-3])
def test_pull_off_force_is_the_jkr_value(r2):
    """The largest tensile force over overlaps and gaps equals 3/2 pi W R* (JKR)."""
    F_po = _jkr_pull_off(R, r2)
    forces = []
    for gap in np.linspace(-3e-6, 3e-6, 121):
        sim = _pair(gap=gap, r2=r2)
        forces.append(_normal_force(sim))
    forces = np.array(forces)
    # repulsion (positive) for deep overlaps, the pull-off at touch, nothing beyond the range
    assert forces.max() > 0 and forces[-1] == 0.0
    assert -forces.min() == pytest.approx(F_po, rel=1e-9)
    # continuous across the edge of the range: the force fades to zero linearly
    tail = forces[(np.linspace(-3e-6, 3e-6, 121) > 0) & (forces < 0)]
    assert np.all(np.diff(tail) > 0)


def test_a_sphere_at_rest_on_an_adhesive_floor_holds_its_weight_plus_the_pull_off():
    mat = Material(density=1905, youngs_modulus=5e6, poisson=0.3, restitution=0.3, friction=0.3)
    sim = Simulation.from_spheres(np.array([[0.002, 0.002, R * 1.0001]]), [R], mat, Container("box", (0.004, 0.004)))
    sim.set_adhesion(GAMMA)
    sim.run(40000)
    F_po = 1.5 * math.pi * 2 * GAMMA * R  # wall: R* = R, W = 2 gamma
    # at rest the elastic force balances pull-off plus weight: overlap from Hertz
    mg = sim.mass[0] * 9.81
    A = 4.0 / 3.0 * mat.e_star
    d = ((F_po + mg) / (A * math.sqrt(R))) ** (2 / 3)
    assert R - sim.pos[0, 2] == pytest.approx(d, rel=1e-3)
    assert abs(sim.vel[0, 2]) < 1e-6


def _critical_velocity_reference(e=0.5):
    """Head-on sticking velocity of the documented law, by an independent ODE integration
    (scipy) of the overlap d(t) of two like spheres: Hertz with Tsuji damping in contact, minus
    F_po; the linear tail outside. Bisection on the approach speed."""
    mat = Material(density=1905, youngs_modulus=5e6, poisson=0.3, restitution=e, friction=0.3)
    m = 1905 * 4 / 3 * math.pi * R**3
    ms = m / 2
    Rs = R / 2
    F_po = 1.5 * math.pi * 2 * GAMMA * Rs
    A = 4 / 3 * mat.e_star
    dpo = (F_po / (A * math.sqrt(Rs))) ** (2 / 3)
    beta = mat.beta

    def rhs(t, y):
        d, v = y  # overlap, its rate (closing speed)
        if d > 0:
            Sn = 2 * mat.e_star * math.sqrt(Rs * d)
            gn = -2 * math.sqrt(5 / 6) * beta * math.sqrt(Sn * ms)
            f = A * math.sqrt(Rs) * d**1.5 + gn * v - F_po
        elif -d < dpo:
            f = -F_po * (1 + d / dpo)
        else:
            f = 0.0
        return [v, -f / ms]

    def escaped(t, y):  # the gap has opened past the adhesive range: the pair is apart for good
        return y[0] + dpo

    def recaptured(t, y):  # separating, the pull of the adhesive tail turns the pair back
        return y[1]

    escaped.terminal, escaped.direction = True, -1
    # once turned back inside the range it can never leave: the tail is conservative and the
    # contact only dissipates, so the next bounce starts with less energy than this one
    recaptured.terminal, recaptured.direction = True, 1

    def sticks(v0):
        sol = solve_ivp(rhs, (0, 2e-3), [-dpo * 0.999, v0], max_step=2e-7, rtol=1e-9, atol=1e-14,
                        events=(escaped, recaptured))
        return sol.t_events[0].size == 0  # never escaped: bound

    # 16 halvings of the log-bracket pin v_c to 0.015 % (the test probes 0.85 and 1.2 v_c)
    lo, hi = 1e-4, 1.0
    for _ in range(16):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if sticks(mid) else (lo, mid)
    return math.sqrt(lo * hi), dpo


def test_slow_pairs_stick_and_fast_ones_rebound_at_the_model_s_critical_velocity():
    v_c, dpo = _critical_velocity_reference()
    assert 1e-3 < v_c < 0.5  # a finite sticking velocity
    for factor, bound in ((0.85, True), (1.2, False)):
        # start just inside the range, closing at factor * v_c (the reference's start)
        sim = _pair(v=factor * v_c, gap=dpo * 0.999)
        sim.run(int(2e-3 / sim.dt))
        sep = abs(sim.pos[1, 0] - sim.pos[0, 0]) - 2 * R
        assert bool(sep < dpo) == bound, (factor, sep, dpo)


def test_the_adhesive_energy_is_bounded_and_accounted():
    """Without damping (e = 1) kinetic + elastic + adhesive energy is conserved through a
    capture-free bounce, and the well is F_po (d_po/2 + 3/5 d_po) deep."""
    F_po = _jkr_pull_off(R, R)
    A = 4 / 3 * Material(youngs_modulus=5e6, poisson=0.3).e_star
    dpo = (F_po / (A * math.sqrt(R / 2))) ** (2 / 3)
    well = F_po * (0.5 * dpo + 0.6 * dpo)
    # the well depth: the pair at rest at its equilibrium overlap
    el, ad = _pair(gap=-dpo).contact_energy()
    assert el + ad == pytest.approx(-well, rel=1e-9)
    # a bounce through the well: closing from inside the range at 0.02 m/s
    sim = _pair(v=0.02, gap=0.5 * dpo, e=1.0)
    e0 = sim.kinetic_energy() + sum(sim.contact_energy())
    total, adhesive = [], []
    for _ in range(300):
        sim.run(10)
        el, ad = sim.contact_energy()
        total.append(sim.kinetic_energy() + el + ad)
        adhesive.append(ad)
    assert min(adhesive) < -0.5 * F_po * dpo  # it went through contact
    # bounded: once apart beyond the range the pair keeps no adhesive energy, and the kinetic
    # energy it leaves with is what it brought in (the well gave back what it took)
    assert adhesive[-1] == 0.0 and sim.kinetic_energy() == pytest.approx(e0, rel=1e-2)
    assert np.abs(np.array(total) - e0).max() < 1e-2 * (sim.kinetic_energy() + well)


def _cohesive_bed(threads=1):
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        return pack(mono_mm=1.0, n_particles=200, friction=0.3, bond_number=30, seed=4, lateral_mm=5.0,
                    core_margin=1.0, threads=threads)
    finally:
        numba.set_num_threads(before)


def test_a_resting_cohesive_bed_is_stable_and_any_thread_count_gives_the_same_bed():
    one = _cohesive_bed(1)
    assert one.settings["adhesion"]["bond_number"] == pytest.approx(30)
    two = _cohesive_bed(min(2, numba.config.NUMBA_NUM_THREADS))
    np.testing.assert_array_equal(one.positions, two.positions)
    # rebuild the rested bed and run it on: it stays put at the chosen step
    sim_pos = one.positions
    again = pack(mono_mm=1.0, n_particles=200, friction=0.3, bond_number=30, seed=4, lateral_mm=5.0,
                 core_margin=1.0, t_min=one.n_steps * one.dt + 0.05)
    moved = np.abs(again.positions - sim_pos).max()
    assert moved < 0.02e-3  # 2 % of a diameter over 0.05 s more at rest
    assert again.phi_core == pytest.approx(one.phi_core, abs=2e-3)


def test_bond_number_sets_the_surface_energy_at_the_true_size_and_scaled_scenes_keep_it():
    rho = 1905.0
    contact = ContactSettings(bond_number=100.0, density=rho)
    mono = SceneSettings(mono_mm=0.1)
    d = np.full(3, 1e-4)
    gam, rec = adhesion(mono, contact, d, np.zeros(3, np.int64))
    assert rec["bond_number"] == pytest.approx(100.0)
    assert gam[0] == pytest.approx(100 * 2 * rho * 9.81 * 1e-8 / 9)
    # a compressed blend: every sphere keeps the Bond number of its true size
    from meltcast.campaign.runs import reduced_classes
    from meltcast.materials import HMX_CLASSES, Blend

    c = 0.25
    scene = SceneSettings(blend=Blend([0.5, 0.3, 0.2], classes=reduced_classes(HMX_CLASSES, c)), size_exponent=c)
    d_sim = np.array([600e-6, 300e-6, 200e-6])
    stiff = ContactSettings(surface_energy=0.04, density=rho, youngs_modulus=5e10)  # no cap
    gam, rec = adhesion(scene, stiff, d_sim, np.array([0, 1, 2]))
    d_ref = HMX_CLASSES[0].d50_um * 1e-6
    d_true = d_ref * (d_sim / d_ref) ** (1 / c)
    bond_sim = 9 * gam / (2 * rho * 9.81 * d_sim**2)
    bond_true = 9 * 0.04 / (2 * rho * 9.81 * d_true**2)
    np.testing.assert_allclose(bond_sim, bond_true, rtol=1e-12)
    assert rec["capped"]["n"] == 0
    # soft (5 MPa) contacts: the spheres whose adhesive overlap would pass 5 % of the radius
    # keep exactly that overlap; the others their true Bond number
    soft = ContactSettings(surface_energy=0.04, density=rho)
    gs, rs = adhesion(scene, soft, d_sim, np.array([0, 1, 2]))
    assert rs["capped"]["n"] >= 1 and rs["capped"]["by_class"]["S-1"] == 1
    r = d_sim / 2
    A = 4 / 3 * soft.material().e_star
    d_po = (1.5 * math.pi * gs * r / (A * np.sqrt(r / 2))) ** (2 / 3)  # like pair
    capped = gs < gam * (1 - 1e-12)
    np.testing.assert_allclose(d_po[capped] / r[capped], 0.05, rtol=1e-9)
    np.testing.assert_allclose(gs[~capped], gam[~capped], rtol=1e-12)
    assert rec["bond_reference_um"] == pytest.approx(HMX_CLASSES[2].d50_um, rel=1e-9)
    assert rec["bond_per_class"]["S-1"] > rec["bond_per_class"]["S-2"] > rec["bond_per_class"]["S-3"]


def test_adhesion_input_errors_are_one_line(capsys):
    with pytest.raises(MeltcastError, match="not both"):
        ContactSettings(surface_energy=0.05, bond_number=10)
    with pytest.raises(MeltcastError, match="surface_energy"):
        ContactSettings(surface_energy=-0.1)
    rc = main(["pack", "--mono", "1", "--bond-number", "10", "--surface-energy", "0.05"])
    assert rc == 2
    rc = main(["pack", "--mono", "1", "--bond-number", "-1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--bond-number" in err


def test_pack_json_records_bond_number_and_surface_energy(capsys):
    rc = main(["pack", "--mono", "1", "--n-particles", "60", "--friction", "0.3", "--bond-number", "10",
               "--lateral", "4", "--max-steps", "3000", "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    d = json.loads(out)
    assert d["bond_number"] == pytest.approx(10.0)
    assert d["surface_energy"] == pytest.approx(10 * 2 * 1905 * 9.81 * 1e-6 / 9)
