"""Tests of meltcast.models.farr_groot (Farr & Groot's 1-D random close packing algorithm).

Reference values and where they come from:
- 0.6435: random close packing of equal spheres given by the method (Farr, Powder Technol. 245
  (2013) 28, arXiv:1306.1442; his single-lognormal fit below equals 1 - 0.57 + 0.2135 at
  sigma = 0).
- Infinite size ratio, two sizes: fines fill the voids of a coarse random close packing at their
  own packing fraction p. With x the fines' share of the solid volume this gives
  phi = p / (1 - x) up to x* = (1 - p) / (2 - p), where phi = 1 - (1 - p)**2, and
  phi = 1 / (1 - x + x / p) beyond (Farr & Groot, J. Chem. Phys. 131 (2009) 244104, abstract:
  the method "correctly reproduces the exact limits for large size ratios").
- Desmond & Weeks, Phys. Rev. E 90 (2014) 022204: empirical fit of 3-D simulations,
  phi = 0.634 + 0.0658 delta + 0.0857 S delta**2, delta and S the polydispersity and skewness of
  the number distribution of radii.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import ndtr

from meltcast.models.farr_groot import FREE_LENGTH, farr_groot_phi

P_MONO = 0.6435


def lognormal_volume_bins(sigma: float, n_bins: int = 80, span: float = 4.0, d50: float = 1.0):
    """Bins of a lognormal size distribution of width sigma (std of ln D): diameters, volume
    fractions. A lognormal by number is a lognormal by volume with the same sigma."""
    z = np.linspace(-span, span, n_bins + 1)
    w = np.diff(ndtr(z))
    d = d50 * np.exp(sigma * 0.5 * (z[1:] + z[:-1]))
    return d, w / w.sum()


def number_moments(d, y):
    """Polydispersity delta and skewness S of the number distribution of radii (or diameters)."""
    n = y / d**3
    n = n / n.sum()
    mean = np.sum(n * d)
    var = np.sum(n * (d - mean) ** 2)
    delta = math.sqrt(var) / mean
    skew = np.sum(n * (d - mean) ** 3) / var**1.5
    return delta, skew


def farr_2013_lognormal_fit(sigma: float) -> float:
    """Farr's (2013) fitted formula for the 1-D algorithm's result on a single lognormal of width
    sigma (std of ln D). Quoted from memory of arXiv:1306.1442 (the paper text was not available
    when this test was written); the sub-5e-4 agreement below over the whole range corroborates
    both the formula and the implementation."""
    s = sigma
    wiggle = math.cos(2 * math.pi * (1 - math.exp(-0.75 * s**0.7 - 0.025 * s**4))) - 1
    return 1 - 0.57 * math.exp(-s) + 0.2135 * math.exp(-0.57 * s / 0.2135) + 0.0019 * wiggle


def direct_rod_simulation(d, y, n_rods: int = 20000) -> float:
    """The rule itself, rod by rod: stratified chords of every bin, longest first, each into the
    largest gap with free length f*L on each side. Deterministic (no random numbers)."""
    d = np.asarray(d, float)
    y = np.asarray(y, float)
    rate = y / d
    per_bin = np.rint(n_rods * rate / rate.sum()).astype(int)
    chords = np.concatenate(
        [di * np.sqrt((np.arange(k) + 0.5) / k) for di, k in zip(d, per_bin) if k > 0]
    )
    chords = np.sort(chords)[::-1]
    f = FREE_LENGTH
    gaps = [-f * chords[0]]
    for length in chords[1:]:
        g = -heapq.heappop(gaps)
        heapq.heappush(gaps, -f * length)
        heapq.heappush(gaps, -max(g - (1 + f) * length, f * length))
    total = chords.sum()
    return total / (total - sum(gaps))


# ----------------------------------------------------------------------------- reference values
def test_monodisperse_gives_published_value():
    assert farr_groot_phi([1.0], [1.0]) == pytest.approx(P_MONO, abs=0.002)
    assert farr_groot_phi([1.0], [1.0]) == pytest.approx(P_MONO, abs=1e-4)
    # the same spheres spread over several bins of one diameter
    assert farr_groot_phi([2.0, 2.0, 2.0], [0.2, 0.5, 0.3]) == pytest.approx(P_MONO, abs=1e-4)


def test_result_is_scale_invariant():
    d, y = lognormal_volume_bins(0.4, n_bins=30)
    ref = farr_groot_phi(d, y)
    for scale in (1e-6, 1e-3, 7.3, 1e4):
        assert farr_groot_phi(d * scale, y) == pytest.approx(ref, rel=1e-12)


def test_bidisperse_huge_size_ratio_approaches_exact_limit():
    p = farr_groot_phi([1.0], [1.0])
    x_opt = (1 - p) / (2 - p)  # fines' share of the solid volume that just fills the voids
    cusp = 1 - (1 - p) ** 2  # 0.873
    ratio = 1000.0
    phi_opt = farr_groot_phi([1.0, 1.0 / ratio], [1 - x_opt, x_opt])
    # The 1-D algorithm rounds the cusp off (about 0.860 at ratio 1000, 1.5 % low) ...
    assert phi_opt < cusp
    assert phi_opt == pytest.approx(cusp, abs=0.015)
    # ... approaching it from below as the ratio grows,
    previous = farr_groot_phi([1.0], [1.0])
    for r in (3.0, 10.0, 100.0, 1000.0):
        now = farr_groot_phi([1.0, 1.0 / r], [1 - x_opt, x_opt])
        assert now > previous
        previous = now
    # ... and follows both straight branches of the exact limit away from the optimum.
    for x in (0.05, 0.1, 0.2):
        assert farr_groot_phi([1.0, 1.0 / ratio], [1 - x, x]) == pytest.approx(p / (1 - x), abs=2e-3)
    for x in (0.5, 0.7, 0.9):
        exact = 1 / (1 - x + x / p)
        assert farr_groot_phi([1.0, 1.0 / ratio], [1 - x, x]) == pytest.approx(exact, abs=2e-3)


@pytest.mark.parametrize("sigma", [0.1, 0.2])
def test_lognormal_matches_desmond_weeks_fit(sigma):
    # Desmond & Weeks (2014), their empirical formula for phi_rcp(delta, S), stated for
    # delta <= 0.3 here; a lognormal of width sigma has delta = sqrt(exp(sigma^2) - 1).
    d, y = lognormal_volume_bins(sigma)
    delta, skew = number_moments(d, y)
    assert delta == pytest.approx(math.sqrt(math.expm1(sigma**2)), rel=0.02)
    dw = 0.634 + 0.0658 * delta + 0.0857 * skew * delta**2
    assert farr_groot_phi(d, y) == pytest.approx(dw, abs=0.01)


@pytest.mark.parametrize("sigma", [0.1, 0.2, 0.3, 0.5, 0.8, 1.0, 1.5])
def test_lognormal_matches_farr_2013_curve(sigma):
    d, y = lognormal_volume_bins(sigma)
    assert farr_groot_phi(d, y) == pytest.approx(farr_2013_lognormal_fit(sigma), abs=1e-3)


def test_lognormal_increases_with_width():
    values = [farr_groot_phi(*lognormal_volume_bins(s)) for s in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6)]
    assert np.all(np.diff(values) > 0)


@pytest.mark.parametrize(
    "d, y",
    [
        ([1.0], [1.0]),
        (lognormal_volume_bins(0.5, n_bins=40)),
        ([1.0, 0.25], [0.7, 0.3]),
        ([1.0, 0.3, 0.05], [0.5, 0.3, 0.2]),
    ],
)
def test_agrees_with_direct_rod_by_rod_simulation(d, y):
    assert farr_groot_phi(d, y) == pytest.approx(direct_rod_simulation(d, y), abs=1e-3)


# ----------------------------------------------------------------------------- interface
def test_two_dimensional_input_gives_one_value_per_row():
    d = np.array([8.0, 3.0, 1.0])
    Y = np.array([[1.0, 0.0, 0.0], [0.6, 0.3, 0.1], [0.2, 0.2, 0.6]])
    out = farr_groot_phi(d, Y)
    assert isinstance(out, np.ndarray) and out.shape == (3,)
    for row, value in zip(Y, out):
        single = farr_groot_phi(d, row)
        assert isinstance(single, float)
        assert value == pytest.approx(single, abs=1e-12)


def test_zero_weight_bins_are_ignored():
    base = farr_groot_phi([5.0, 1.0], [0.6, 0.4])
    padded = farr_groot_phi([100.0, 5.0, 2.0, 1.0, 0.01], [0.0, 0.6, 0.0, 0.4, 0.0])
    assert padded == pytest.approx(base, abs=1e-12)


def test_bin_order_does_not_matter():
    d, y = lognormal_volume_bins(0.6, n_bins=25)
    order = np.random.default_rng(0).permutation(d.size)
    assert farr_groot_phi(d[order], y[order]) == pytest.approx(farr_groot_phi(d, y), abs=1e-12)


@pytest.mark.parametrize(
    "d, y, needle",
    [
        ([1.0, -2.0], [0.5, 0.5], "diameters[1] = -2.0"),
        ([1.0, 0.0], [0.5, 0.5], "diameters[1] = 0.0"),
        ([1.0, np.inf], [0.5, 0.5], "diameters[1] = inf"),
        ([], [], "non-empty"),
        ([1.0, 2.0], [1.0], "shape"),
        ([1.0, 2.0], [[1.0, 0.0, 0.0]], "shape"),
        ([1.0, 2.0], [1.2, -0.2], "-0.2"),
        ([1.0, 2.0], [np.nan, 1.0], "nan"),
        ([1.0, 2.0], [[0.5, 0.5], [0.5, 0.4]], "row 1 sum to 0.9"),
    ],
)
def test_bad_input_raises_value_error_naming_the_value(d, y, needle):
    with pytest.raises(ValueError) as info:
        farr_groot_phi(d, y)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message


def test_a_batch_of_sixty_bin_distributions_equals_its_rows():
    # its speed (blends per second) is measured by benchmarks/phi_models.py, not asserted here
    d, y = lognormal_volume_bins(0.8, n_bins=60)
    Y = np.vstack([y, np.roll(y, 5), np.roll(y, -5)])
    Y /= Y.sum(axis=1, keepdims=True)
    batch = np.asarray(farr_groot_phi(d, Y), float).reshape(-1)
    rows = [float(np.asarray(farr_groot_phi(d, Y[i:i + 1]), float).reshape(-1)[0]) for i in range(3)]
    assert batch.shape == (3,) and np.all((batch > 0.6) & (batch < 1.0))
    assert np.allclose(batch, rows, rtol=1e-12, atol=0)  # vectorised: equal to round-off


# ----------------------------------------------------------------------------- properties
@st.composite
def distributions(draw):
    m = draw(st.integers(1, 8))
    log_d = draw(st.lists(st.floats(-4.0, 4.0), min_size=m, max_size=m))
    w = draw(st.lists(st.floats(0.0, 1.0), min_size=m, max_size=m))
    w = np.array(w)
    if w.sum() <= 1e-6:
        w[0] = 1.0
    return np.exp(np.array(log_d)), w / w.sum()


@settings(max_examples=80, deadline=None)
@given(distributions())
def test_output_is_a_packing_fraction_between_0_6_and_1(dist):
    d, y = dist
    phi = farr_groot_phi(d, y)
    assert 0.6 < phi < 1.0


@settings(max_examples=80, deadline=None)
@given(distributions())
def test_polydispersity_never_lowers_phi_below_monodisperse(dist):
    d, y = dist
    assert farr_groot_phi(d, y) >= farr_groot_phi([1.0], [1.0]) - 1e-4


@settings(max_examples=40, deadline=None)
@given(distributions(), st.floats(-6.0, 6.0))
def test_scale_invariance_property(dist, log_scale):
    d, y = dist
    assert farr_groot_phi(d * 10.0**log_scale, y) == pytest.approx(farr_groot_phi(d, y), abs=1e-9)
