"""Tests of meltcast.dem.insert: diameter sampling from volume-weighted lognormal classes and
random sequential insertion without overlap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats
from scipy.spatial import cKDTree
from scipy.special import ndtr

from meltcast.dem.engine import Container
from meltcast.dem.insert import _allocate, insert_random, sample_diameters
from meltcast.errors import MeltcastError
from meltcast.materials import S1, S2, S3, ParticleClass

# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _poly_diameters(n: int, seed: int, ratio: float = 10.0, d_small: float = 1e-4) -> np.ndarray:
    """Log-uniform diameters spanning ``ratio`` (metres), shuffled."""
    rng = np.random.default_rng(seed)
    d = d_small * np.exp(rng.uniform(0.0, math.log(ratio), n))
    d[0], d[1] = d_small, d_small * ratio  # pin the extremes
    return rng.permutation(d)


def _container_for(d: np.ndarray, kind: str, phi: float = 0.25, aspect: float = 3.0) -> Container:
    """A container whose insertion height is about ``aspect`` times its width at ``phi``."""
    vol = math.pi / 6.0 * float(np.sum(d**3)) / phi
    if kind == "cylinder":
        D = (4.0 * vol / (math.pi * aspect)) ** (1.0 / 3.0)
        return Container(kind, (D,))
    L = (vol / aspect) ** (1.0 / 3.0)
    return Container(kind, (L, L))


def _max_overlap(pos: np.ndarray, d: np.ndarray, container: Container) -> float:
    """Largest ``(r_i + r_j) - dist_ij`` over all pairs closer than ``d.max()`` (-inf if none);
    periodic distances through cKDTree's ``boxsize``."""
    if container.kind in ("periodic", "cube"):
        lx, ly = (container.size * 2)[:2]
        zspan = float(pos[:, 2].max() + d.max()) * 4.0  # no wrap in z
        p = pos.copy()
        p[:, 0] %= lx
        p[:, 1] %= ly
        tree = cKDTree(p, boxsize=[lx, ly, zspan])
        pairs = tree.query_pairs(float(d.max()), output_type="ndarray")
        if len(pairs) == 0:
            return -math.inf
        dx = p[pairs[:, 0]] - p[pairs[:, 1]]
        dx[:, 0] -= lx * np.round(dx[:, 0] / lx)
        dx[:, 1] -= ly * np.round(dx[:, 1] / ly)
    else:
        tree = cKDTree(pos)
        pairs = tree.query_pairs(float(d.max()), output_type="ndarray")
        if len(pairs) == 0:
            return -math.inf
        dx = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    dist = np.linalg.norm(dx, axis=1)
    return float(np.max(0.5 * (d[pairs[:, 0]] + d[pairs[:, 1]]) - dist))


def _area(container: Container) -> float:
    if container.kind == "cylinder":
        return math.pi * container.size[0] ** 2 / 4.0
    lx, ly = (container.size * 2)[:2]
    return lx * ly


def _check_inside(pos, d, container, height):
    r = 0.5 * d
    tol = 1e-12 * height
    assert np.all(pos[:, 2] - r >= -tol), "sphere below the floor"
    assert np.all(pos[:, 2] + r <= height + tol), "sphere above the insertion volume"
    kind = container.kind
    if kind == "box":
        lx, ly = container.size
        assert np.all(pos[:, 0] - r >= -tol) and np.all(pos[:, 0] + r <= lx + tol)
        assert np.all(pos[:, 1] - r >= -tol) and np.all(pos[:, 1] + r <= ly + tol)
    elif kind == "cylinder":
        R = 0.5 * container.size[0]
        rho = np.hypot(pos[:, 0], pos[:, 1])
        assert np.all(rho + r <= R * (1.0 + 1e-12))
    else:
        lx, ly = (container.size * 2)[:2]
        assert np.all((pos[:, 0] >= 0) & (pos[:, 0] < lx) & (pos[:, 1] >= 0) & (pos[:, 1] < ly))


def _volume_median(d: np.ndarray) -> float:
    s = np.sort(d)
    c = np.cumsum(s**3)
    return float(s[np.searchsorted(c, 0.5 * c[-1])])


# --------------------------------------------------------------------------------------------
# insert_random
# --------------------------------------------------------------------------------------------


def test_overlap_checker_sees_overlaps():
    """The checker itself: a planted overlap (also across the periodic seam) is reported."""
    d = np.array([1.0, 1.0, 1.0])
    pos = np.array([[0.1, 5.0, 1.0], [9.5, 5.0, 1.0], [5.0, 5.0, 1.0]])
    per = Container("periodic", (10.0, 10.0))
    assert _max_overlap(pos, d, per) == pytest.approx(0.4)
    assert _max_overlap(pos, d, Container("box", (10.0, 10.0))) == -math.inf


@pytest.mark.parametrize("kind", ["periodic", "box", "cylinder"])
def test_polydisperse_no_overlap_inside_and_phi(kind):
    d = _poly_diameters(4000, seed=11)
    cont = _container_for(d, kind)
    pos, height = insert_random(d, cont, np.random.default_rng(5), phi_init=0.25)
    assert pos.shape == (d.size, 3) and pos.dtype == float
    assert _max_overlap(pos, d, cont) <= 1e-12 * d.max()
    _check_inside(pos, d, cont, height)
    phi = math.pi / 6.0 * float(np.sum(d**3)) / (_area(cont) * height)
    assert phi == pytest.approx(0.25, rel=1e-12)


def test_monodisperse_periodic_and_explicit_height():
    d = np.full(3000, 2e-4)
    cont = _container_for(d, "periodic", phi=0.3)
    pos, height = insert_random(d, cont, np.random.default_rng(1), phi_init=0.3)
    assert _max_overlap(pos, d, cont) <= 1e-12 * d.max()
    _check_inside(pos, d, cont, height)
    # an explicit height overrides phi_init
    pos2, h2 = insert_random(d, cont, np.random.default_rng(1), phi_init=0.9, height=2.0 * height)
    assert h2 == 2.0 * height
    assert _max_overlap(pos2, d, cont) <= 1e-12 * d.max()
    _check_inside(pos2, d, cont, h2)


def test_positions_follow_input_order():
    """Sphere i of the output belongs to diameters[i]: a large sphere stays clear of all others
    by its own radius, which fails if the order were mixed up."""
    d = _poly_diameters(1500, seed=3, ratio=8.0)
    cont = _container_for(d, "box")
    pos, _ = insert_random(d, cont, np.random.default_rng(9))
    big = int(np.argmax(d))
    dist = np.linalg.norm(pos - pos[big], axis=1)
    dist[big] = np.inf
    assert np.all(dist >= 0.5 * (d + d[big]) * (1 - 1e-12))


def test_insert_deterministic_given_seed():
    d = _poly_diameters(1500, seed=2)
    cont = _container_for(d, "cylinder")
    a, ha = insert_random(d, cont, np.random.default_rng(42))
    b, hb = insert_random(d, cont, np.random.default_rng(42))
    c, _ = insert_random(d, cont, np.random.default_rng(43))
    assert ha == hb
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_impossible_phi_init_raises_one_line():
    d = np.full(1500, 1e-4)
    cont = _container_for(d, "periodic", phi=0.6, aspect=1.0)
    with pytest.raises(ValueError, match="phi_init") as exc:
        insert_random(d, cont, np.random.default_rng(0), phi_init=0.6, max_attempts=2000)
    msg = str(exc.value)
    assert "\n" not in msg and "lower phi_init" in msg and "0.6" in msg


@pytest.mark.parametrize(
    "kind, size, match",
    [
        ("sphere", 1.0, "kind 'sphere' is not one of periodic, box, cylinder, cube"),
        ("box", 1.0, "pair"),
        ("cylinder", (1e-3, 1e-3), "inner diameter"),
        ("periodic", (0.0, 1.0), "must be > 0"),
        ("cube", (float("nan"),), "must be > 0"),
    ],
)
def test_container_checks_its_size_once(kind, size, match):
    with pytest.raises(MeltcastError, match=match) as exc:
        Container(kind, size)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "container, kwargs, match",
    [
        (Container("box", (1e-5, 1.0)), {}, "largest diameter"),
        (Container("cylinder", 1e-3), {"phi_init": 1.2}, "phi_init"),
        (Container("cylinder", 1e-3), {"height": 1e-5}, "height"),
        ({"kind": "cylinder", "size": 1e-3}, {}, "must be a meltcast.dem.engine.Container, got dict"),
    ],
)
def test_insert_bad_inputs(container, kwargs, match):
    d = np.full(10, 1e-4)
    with pytest.raises(ValueError, match=match):
        insert_random(d, container, np.random.default_rng(0), **kwargs)


def test_one_container_type_for_insertion_engine_and_measurement():
    """The engine's Container is what insertion takes: a bare cylinder diameter is its one-tuple,
    and a cube is filled as a periodic cell (what compress inserts into)."""
    assert Container("cylinder", 3e-3).size == (3e-3,)
    d = np.full(200, 2e-4)
    cyl = Container("cylinder", 3e-3)
    pos, h = insert_random(d, cyl, np.random.default_rng(0))
    _check_inside(pos, d, cyl, h)
    cube = Container("cube", (2e-3,))
    pos, h = insert_random(d, cube, np.random.default_rng(0), height=2e-3)
    assert h == 2e-3 and _max_overlap(pos, d, cube) <= 1e-12 * d.max()
    _check_inside(pos, d, cube, h)


# --------------------------------------------------------------------------------------------
# sample_diameters
# --------------------------------------------------------------------------------------------

_A = ParticleClass("A", "coarse", d50_um=100.0, sigma=0.05)
_B = ParticleClass("B", "medium", d50_um=50.0, sigma=0.05)
_C = ParticleClass("C", "fine", d50_um=25.0, sigma=0.05)


def test_realised_volume_fractions_close_to_requested():
    v = np.array([0.5, 0.3, 0.2])
    draw = sample_diameters((_A, _B, _C), v, 5000, np.random.default_rng(7))
    assert draw.diameters.shape == (5000,) and draw.class_index.shape == (5000,)
    assert int(draw.n_per_class.sum()) == 5000
    np.testing.assert_allclose(draw.volume_fractions_realised, v, rtol=0.05)
    np.testing.assert_allclose(draw.truncation["expected_volume_fractions"], v, rtol=0.01)
    assert draw.volume_fractions_realised.sum() == pytest.approx(1.0)


def test_diameters_in_metres_inside_truncation_window():
    v = np.array([0.5, 0.3, 0.2])
    draw = sample_diameters((S3, S2, S1), v, 4000, np.random.default_rng(1), span=2.0, d_min_um=5.0)
    tr = draw.truncation
    assert tr["span_sigma"] == 2.0 and tr["d_min_um"] == 5.0
    for k, c in enumerate((S3, S2, S1)):
        s = c.sigma_ln
        lo = max(c.d50_um * math.exp(-2.0 * s), 5.0)
        hi = c.d50_um * math.exp(2.0 * s)
        assert tr["d_lower_um"][k] == pytest.approx(lo) and tr["d_upper_um"][k] == pytest.approx(hi)
        dk = draw.diameters[draw.class_index == k]
        assert dk.size == draw.n_per_class[k] >= 1
        assert np.all(dk >= lo * 1e-6 * (1 - 1e-12)) and np.all(dk <= hi * 1e-6 * (1 + 1e-12))
    # lost volume: erfc(span/sqrt 2) outside +-span, plus the d_min cut of the fine class only
    np.testing.assert_allclose(tr["volume_lost_span"], math.erfc(2.0 / math.sqrt(2.0)))
    z = math.log(5.0 / S1.d50_um) / S1.sigma_ln
    assert tr["volume_lost_d_min"][2] == pytest.approx(float(ndtr(z) - ndtr(-2.0)))
    assert tr["volume_lost_d_min"][:2] == (0.0, 0.0)
    assert tr["volume_lost"][2] == pytest.approx(tr["volume_lost_span"][2] + tr["volume_lost_d_min"][2])


@pytest.mark.parametrize("cls", [S3, S2])
def test_volume_weighted_median_is_d50(cls):
    draw = sample_diameters((cls,), [1.0], 200_000, np.random.default_rng(3))
    assert _volume_median(draw.diameters) == pytest.approx(cls.d50_um * 1e-6, rel=0.02)


def test_number_median_hatch_choate():
    s = S2.sigma_ln
    # wide span: truncation negligible, the number median is d50 exp(-3 s^2)
    draw = sample_diameters((S2,), [1.0], 100_000, np.random.default_rng(4), span=8.0)
    assert np.median(draw.diameters) == pytest.approx(S2.d50_um * 1e-6 * math.exp(-3 * s * s), rel=0.02)
    # default span: the median of the number lognormal truncated to the volume window
    draw = sample_diameters((S2,), [1.0], 100_000, np.random.default_rng(4))
    a, b = -2.5 + 3 * s, 2.5 + 3 * s
    z_med = stats.truncnorm.median(a, b)
    expect = S2.d50_um * 1e-6 * math.exp(-3 * s * s + s * z_med)
    assert np.median(draw.diameters) == pytest.approx(expect, rel=0.02)


@pytest.mark.parametrize("cls, d_min", [(S1, None), (S1, 8.0), (S2, None), (S3, 700.0)])
def test_mean_d3_matches_quadrature(cls, d_min):
    """The closed-form truncated E_N[d^3] against direct quadrature of the number density."""
    draw = sample_diameters((cls,), [1.0], 10, np.random.default_rng(0), d_min_um=d_min)
    lo, hi = draw.truncation["d_lower_um"][0], draw.truncation["d_upper_um"][0]
    s, mu_n = cls.sigma_ln, math.log(cls.d50_um) - 3 * cls.sigma_ln**2

    def pdf(x):  # number density of x = ln d
        return math.exp(-0.5 * ((x - mu_n) / s) ** 2)

    num = integrate.quad(lambda x: math.exp(3 * x) * pdf(x), math.log(lo), math.log(hi), limit=200)[0]
    den = integrate.quad(pdf, math.log(lo), math.log(hi), limit=200)[0]
    assert draw.truncation["mean_d3_um3"][0] == pytest.approx(num / den, rel=1e-8)


def test_monodisperse_class_and_zero_fraction():
    mono = ParticleClass("M", "coarse", d50_um=80.0, sigma=0.0)
    draw = sample_diameters((mono, _C), [1.0, 0.0], 50, np.random.default_rng(0))
    np.testing.assert_array_equal(draw.diameters, np.full(50, 80e-6))
    assert draw.n_per_class.tolist() == [50, 0]
    assert draw.truncation["volume_lost"][0] == 0.0


def test_sample_deterministic_given_seed():
    v = [0.4, 0.4, 0.2]
    a = sample_diameters((S3, S2, S1), v, 3000, np.random.default_rng(8), d_min_um=10.0)
    b = sample_diameters((S3, S2, S1), v, 3000, np.random.default_rng(8), d_min_um=10.0)
    c = sample_diameters((S3, S2, S1), v, 3000, np.random.default_rng(9), d_min_um=10.0)
    np.testing.assert_array_equal(a.diameters, b.diameters)
    np.testing.assert_array_equal(a.class_index, b.class_index)
    assert not np.array_equal(a.diameters, c.diameters)


@pytest.mark.parametrize(
    "classes, v, n, kwargs, match",
    [
        ((_A, _B), [0.5, 0.6], 10, {}, "sum to 1"),
        ((_A, _B), [1.0], 10, {}, "shape"),
        ((_A, _B, _C), [0.5, 0.3, 0.2], 2, {}, "n_particles"),
        ((_A, _C), [0.5, 0.5], 10, {"d_min_um": 40.0}, "d_min_um"),
        ((_A,), [1.0], 10, {"span": 0.0}, "span"),
    ],
)
def test_sample_bad_inputs(classes, v, n, kwargs, match):
    with pytest.raises(ValueError, match=match):
        sample_diameters(classes, v, n, np.random.default_rng(0), **kwargs)


@settings(max_examples=60, deadline=None)
@given(
    w=st.lists(st.floats(0.0, 1e6, allow_nan=False), min_size=1, max_size=6).filter(lambda x: sum(x) > 0),
    extra=st.integers(0, 500),
)
def test_allocate_counts(w, extra):
    w = np.array(w)
    n = int(np.count_nonzero(w > 0)) + extra
    counts = _allocate(w, n)
    assert counts.sum() == n
    assert np.all(counts[w > 0] >= 1) and np.all(counts[w == 0] == 0)
    # never further than one particle (plus the at-least-one rule) from the ideal share
    ideal = n * w / w.sum()
    assert np.all(np.abs(counts - ideal) <= 1.0 + np.count_nonzero(w > 0))


def test_narrow_periodic_column():
    """Periodic cell barely wider than the largest sphere: fewer than three cells across, so the
    grid search wraps onto the same cells; still no overlap through the seams."""
    d = _poly_diameters(1500, seed=5, ratio=4.0)
    L = 1.2 * float(d.max())
    cont = Container("periodic", (L, L))
    pos, height = insert_random(d, cont, np.random.default_rng(0), phi_init=0.25)
    assert _max_overlap(pos, d, cont) <= 1e-12 * d.max()
    _check_inside(pos, d, cont, height)
