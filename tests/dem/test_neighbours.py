"""The Verlet list (meltcast.dem.neighbours) against a brute-force O(N^2) pair search."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meltcast.dem.engine import kernel_params
from meltcast.dem.neighbours import build_neighbours

NONE = (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))


def params(L, per, skin):
    return kernel_params(skin=skin, lx=L[0], ly=L[1], lz=L[2], per_x=per[0], per_y=per[1], per_z=per[2])


def brute_pairs(spos, srad, sbody, L, per, skin):
    """Every pair of spheres of different bodies closer than r_i + r_j + skin (minimum image on
    periodic axes), as a set of (owner, partner): owner the larger, ties the lower index."""
    d = spos[:, None, :] - spos[None, :, :]
    for a in range(3):
        if per[a]:
            d[..., a] -= L[a] * np.round(d[..., a] / L[a])
    r2 = np.sum(d * d, axis=2)
    cut = srad[:, None] + srad[None, :] + skin
    close = (r2 < cut * cut) & (sbody[:, None] != sbody[None, :])
    i, j = np.nonzero(np.triu(close, 1))
    swap = (srad[j] > srad[i])  # i < j here, so an equal pair stays under i (the lower index)
    own = np.where(swap, j, i)
    prt = np.where(swap, i, j)
    return set(zip(own.tolist(), prt.tolist()))


def listed_pairs(start, nbr):
    own = np.repeat(np.arange(start.size - 1), np.diff(start))
    return list(zip(own.tolist(), nbr.tolist()))


def gaps(start, nbr, spos, srad, L, per):
    """Each listed pair's gap |x_i - x_j| - r_i - r_j (minimum image on periodic axes)."""
    own = np.repeat(np.arange(start.size - 1), np.diff(start))
    d = spos[own] - spos[nbr]
    for a in range(3):
        if per[a]:
            d[:, a] -= L[a] * np.round(d[:, a] / L[a])
    return np.sqrt(np.sum(d * d, axis=1)) - srad[own] - srad[nbr]


def assert_list_is(start, nbr, want, spos, srad, L, per):
    """The CSR list holds exactly the pairs ``want`` (owner, partner), each once, every row in
    gap order (ties: partner index), so the pairs in contact lead."""
    got = listed_pairs(start, nbr)
    assert len(got) == len(set(got))  # no pair twice under one owner ...
    assert set(got) == want  # ... nor under both: the set holds each pair with its owner
    assert start[0] == 0 and np.all(np.diff(start) >= 0) and start[-1] == nbr.size
    g = gaps(start, nbr, spos, srad, L, per)
    long_rows = 0
    for i in range(start.size - 1):
        a, b = start[i], start[i + 1]
        dg, dj = np.diff(g[a:b]), np.diff(nbr[a:b])
        assert np.all((dg > 0) | ((dg == 0) & (dj > 0)))
        long_rows += b - a > 32  # the argsort path of the row sort
    return long_rows


def scene(ratio, n, per, seed, clumps=False, phi=0.3):
    """Random overlapping spheres, radii log-uniform in [1, ratio] (both ends present), in a box
    with the given periodic axes, sized for solid fraction ``phi`` but at least the engine's
    periodic limit (period > 2 (2 r_max + skin))."""
    rng = np.random.default_rng(seed)
    r = ratio ** rng.random(n)
    r[:2] = (1.0, ratio)
    skin = 0.4  # the engine's 0.2 * 2 r_min
    side = max((np.sum(4.19 * r**3) / phi) ** (1 / 3), 2.05 * (2 * ratio + skin))
    L = np.array([side, side, side])
    spos = rng.random((n, 3)) * L
    if clumps:  # bodies of 1-4 spheres placed close together, as clump members are
        sbody = np.sort(rng.integers(0, n // 2, n))
        first = np.searchsorted(sbody, sbody)
        spos = spos[first] + rng.normal(scale=0.5, size=(n, 3)) * r[:, None]
    else:
        sbody = np.arange(n, dtype=np.int64)
    return spos, r, sbody.astype(np.int64), L, skin


CASES = [(ratio, per, clumps) for ratio in (1.0, 7.5, 42.0)
         for per in ((0, 0, 0), (1, 1, 0), (1, 1, 1)) for clumps in (False, True)]


@pytest.mark.parametrize("ratio, per, clumps", CASES)
def test_list_is_the_brute_force_pair_set_once_each_rows_in_gap_order(ratio, per, clumps):
    spos, r, sbody, L, skin = scene(ratio, 1200, per, seed=int(ratio * 10) + sum(per), clumps=clumps)
    start, nbr, hist = build_neighbours(spos, r, sbody, params(L, per, skin), *NONE)
    assert start.shape == (r.size + 1,) and start.dtype == np.int64 and nbr.dtype == np.int64
    assert hist.shape == (nbr.size, 3) and not hist.any()
    want = brute_pairs(spos, r, sbody, L, per, skin)
    assert len(want) > 200  # the scene has pairs to find
    assert_list_is(start, nbr, want, spos, r, L, per)
    if clumps:
        assert not np.any(sbody[np.repeat(np.arange(r.size), np.diff(start))] == sbody[nbr])


@pytest.mark.parametrize("per", [(0, 0, 0), (1, 1, 0)])
def test_positions_outside_the_cell_and_off_origin(per):
    """Periodic axes take unwrapped positions (clump members stick out of the cell); walled
    axes any origin."""
    spos, r, sbody, L, skin = scene(7.5, 800, per, seed=5)
    shift = np.array([-3.0, 2.5, -1.0]) * L  # whole periods on periodic axes, any shift elsewhere
    moved = spos + np.where(np.array(per) == 1, np.round(shift / L) * L, 0.37 * L)
    start, nbr, _ = build_neighbours(moved, r, sbody, params(L, per, skin), *NONE)
    assert_list_is(start, nbr, brute_pairs(spos, r, sbody, L, per, skin), spos, r, L, per)


def test_two_cells_per_period_and_a_sparse_domain():
    """A period only a little above the engine's limit (the coarse level has 2 cells per axis),
    and a large walled domain of few spheres (grids capped to coarser cells): same pairs."""
    spos, r, sbody, L, skin = scene(42.0, 300, (1, 1, 1), seed=7, phi=50.0)  # the least period
    assert L[0] < 3 * (2 * r.max() + skin)
    start, nbr, _ = build_neighbours(spos, r, sbody, params(L, (1, 1, 1), skin), *NONE)
    assert_list_is(start, nbr, brute_pairs(spos, r, sbody, L, (1, 1, 1), skin), spos, r, L, (1, 1, 1))
    rng = np.random.default_rng(8)
    n = 400
    r = np.where(rng.random(n) < 0.5, 1.0, 20.0)
    spos = rng.random((n, 3)) * 3000.0
    spos[n // 2:] = spos[:n // 2] + rng.normal(scale=10.0, size=(n // 2, 3))  # some close pairs
    L = np.array([3000.0, 3000.0, 3000.0])
    sbody = np.arange(n, dtype=np.int64)
    start, nbr, _ = build_neighbours(spos, r, sbody, params(L, (0, 0, 0), 0.4), *NONE)
    want = brute_pairs(spos, r, sbody, L, (0, 0, 0), 0.4)
    assert len(want) > 20
    assert_list_is(start, nbr, want, spos, r, L, (0, 0, 0))


def test_a_coarse_sphere_among_many_fines_has_its_long_row_in_gap_order():
    """Rows longer than the insertion sort's limit (a ratio-20 sphere among fines) take the
    stable argsort: same pairs, gap order, and springs carried through it."""
    rng = np.random.default_rng(3)
    n = 1500
    L = np.array([60.0, 60.0, 60.0])
    spos = rng.random((n, 3)) * L
    r = np.ones(n)
    r[0] = 20.0
    spos[0] = 0.5 * L
    sbody = np.arange(n, dtype=np.int64)
    p = params(L, (1, 1, 1), 0.4)
    start, nbr, hist = build_neighbours(spos, r, sbody, p, *NONE)
    assert assert_list_is(start, nbr, brute_pairs(spos, r, sbody, L, (1, 1, 1), 0.4), spos, r, L, (1, 1, 1)) >= 1
    hist = rng.normal(size=hist.shape)
    spring = dict(zip(listed_pairs(start, nbr), map(tuple, hist)))
    moved = spos + rng.normal(scale=0.05, size=spos.shape)
    s2, n2, h2 = build_neighbours(moved, r, sbody, p, start, nbr, hist)
    pairs2 = listed_pairs(s2, n2)
    kept = [k for k, pr in enumerate(pairs2) if pr in spring and pr[0] == 0]
    assert len(kept) > 32
    np.testing.assert_array_equal(h2[kept], np.array([spring[pairs2[k]] for k in kept]))


def test_springs_carry_over_for_pairs_that_persist():
    spos, r, sbody, L, skin = scene(7.5, 1500, (1, 1, 0), seed=11)
    p = params(L, (1, 1, 0), skin)
    start, nbr, hist = build_neighbours(spos, r, sbody, p, *NONE)
    rng = np.random.default_rng(12)
    hist = rng.normal(size=hist.shape)  # a distinct spring per pair
    spring = dict(zip(listed_pairs(start, nbr), map(tuple, hist)))
    moved = spos + rng.normal(scale=0.3, size=spos.shape)  # some pairs part, some meet
    s2, n2, h2 = build_neighbours(moved, r, sbody, p, start, nbr, hist)
    pairs2 = listed_pairs(s2, n2)
    kept = [k for k, pr in enumerate(pairs2) if pr in spring]
    new = [k for k, pr in enumerate(pairs2) if pr not in spring]
    assert len(kept) > 100 and len(new) > 10 and len(spring) - len(kept) > 10
    np.testing.assert_array_equal(h2[kept], np.array([spring[pairs2[k]] for k in kept]))
    assert not h2[new].any()
    # the same positions again: the same list, every spring kept
    s3, n3, h3 = build_neighbours(moved, r, sbody, p, s2, n2, h2)
    np.testing.assert_array_equal(s3, s2)
    np.testing.assert_array_equal(n3, n2)
    np.testing.assert_array_equal(h3, h2)


@pytest.mark.parametrize("k", [1, 3, 64])
def test_chunks_without_room_search_again_and_find_every_pair(k):
    """The parallel search over chunks of spheres: a chunk with too little room (no old list to
    size it from, ``expect`` 0) is searched again; the pairs found are the brute-force set
    whatever the number of chunks."""
    from meltcast.dem import neighbours as Nb

    rng = np.random.default_rng(4)
    n = 400
    L = np.array([4.0, 4.0, 4.0])
    per = np.array([1.0, 1.0, 0.0])
    spos = rng.uniform(0, 4.0, (n, 3))
    srad = rng.uniform(0.15, 0.3, n)
    sbody = np.arange(n)
    skin = 0.1
    g = Nb._grid(spos, srad, sbody, skin, L, per)
    own, prt, m = Nb._search_chunks(spos, srad, sbody, skin, L, per, g, 0, k)
    got = list(zip(own[:m].tolist(), prt[:m].tolist()))
    want = brute_pairs(spos, srad, sbody, L, per, skin)
    assert len(got) == len(set(got)) == len(want) > 64 * 3  # k = 1, 3: more than the first room allowed
    assert set(got) == want


@settings(max_examples=300, deadline=None)
@given(dx=st.floats(-3.0, 3.0), L=st.floats(0.1, 10.0))
def test_the_minimum_image_is_the_nearest_image_and_a_closed_axis_keeps_the_separation(dx, L):
    from meltcast.dem.neighbours import _min_image, image_scale

    dx *= L
    w, iw = image_scale(L, 1.0)
    m = _min_image(dx, w, iw)
    k = (dx - m) / L
    assert abs(k - round(k)) < 1e-9  # moved by whole periods only
    assert abs(m) <= 0.5 * L * (1 + 1e-12)  # to the nearest image
    w, iw = image_scale(L, 0.0)
    assert _min_image(dx, w, iw) == dx  # a closed axis: unchanged, to the bit
