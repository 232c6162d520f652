"""Neighbour search of the DEM engine: the Verlet list and the minimum-image convention.

Pure ``@njit(cache=True)`` functions over flat arrays in SI units, called by
:mod:`meltcast.dem.kernels` (inside the time loop, when some sphere has moved more than half the
skin) and by :mod:`meltcast.dem.engine` (the first build). The list is CSR by sphere: ``start``
``(ns + 1,) int64``, ``nbr`` ``(n_pairs,) int64`` (every pair once, under the larger of its two
spheres, ties under the lower index; neighbours of a sphere by increasing gap at the build, so the
pairs in contact come first), and the
tangential-spring history ``hist`` ``(n_pairs, 3) float64``, carried over from the previous list
for pairs present in both. The force loop relies on the owner being the larger sphere (its
overlap guard divides by the partner's radius).

Neighbours: a Verlet list with skin, found on a multi-level cell grid (Ogarko & Luding, Comput.
Phys. Commun. 183 (2012) 931) so that the build stays O(N) at any size ratio. Spheres are binned
into levels by radius (level ``k`` holds radii in ``[r_min 2^k, r_min 2^(k+1))``, empty levels
dropped); each level has its own grid with cells at least ``2 r_max(level) + skin`` wide. A
sphere searches its own level and every coarser one, each in the few cells that overlap the box
of half-width ``r_i + r_max(level) + skin`` around it (2-3 cells per axis), so a pair between
levels is found once, by its smaller sphere, and a coarse sphere never scans the fine grid. A
pair found from the fine side is then filed under the coarse sphere (its owner), so the list is
the same as a plain search would give. The candidates of a cell are read from copies of the
positions, radii and bodies in cell order (contiguous in memory). The search sweep runs over
chunks of consecutive spheres in parallel, and every row of the list is then sorted, in
parallel over the rows: the list does not depend on the number of threads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

#: The search sweep runs in (at most) this many chunks of consecutive spheres, in parallel; many,
#: because inside a run the engine hands parallel loops to threads in blocks of 128 or more
#: iterations (:data:`meltcast.dem.kernels.PAR_CHUNK_MIN`).
SEARCH_CHUNKS = 2048

#: Rows of up to this many pairs (the usual case) are put in gap order by one insertion sort and
#: find their old springs by a linear scan of the old row; longer ones (a coarse sphere among
#: fines) are sorted by partner and merged with the old row, then sorted by gap.
SHORT_ROW = 16

#: Radius ratio between the levels of the grid (2: Ogarko & Luding's choice, as in
#: :func:`meltcast.dem.insert.insert_random`).
LEVEL_RATIO = 2.0


@njit(cache=True, inline="always")
def image_scale(L, per):
    """``(w, iw)`` of one axis for :func:`_min_image`: ``(L, 1/L)`` if the axis is periodic
    (``per`` non-zero), ``(0, 0)`` if not. Computed once per kernel call, outside its loops."""
    if per != 0.0:
        return L, 1.0 / L
    return 0.0, 0.0


@njit(cache=True, inline="always")
def _min_image(dx, w, iw):
    """The minimum image of a separation ``dx`` along one axis: ``dx - L round(dx / L)`` on a
    periodic axis of length L, ``dx`` itself on a closed one (``(w, iw)`` from
    :func:`image_scale`).

    Branch-free on purpose: the former form (``if periodic: if dx > L/2: dx -= L ...``), inlined
    three times a pair, kept the list sweep of the contact loop at 12 ns a list pair against 4.7
    ns for this one (settled mono bed of 2,000 spheres, 1 thread, 2026-12-21; the results are the
    same to the bit but for a separation within an ulp of L/2, where either image is as near)."""
    return dx - w * np.rint(dx * iw)


@njit(cache=True, inline="always")
def _cell_range(x, reach, lo, hc, n, per):
    """First and last cell (unwrapped along periodic axes) of one axis that overlap
    ``[x - reach, x + reach]``; ``first > last`` when none does."""
    a0 = int(math.floor((x - reach - lo) / hc))
    a1 = int(math.floor((x + reach - lo) / hc))
    if per != 0.0:
        if a1 - a0 + 1 >= n:  # the box covers the whole period: each cell once
            return 0, n - 1
        return a0, a1
    return max(a0, 0), min(a1, n - 1)


@njit(cache=True, inline="always")
def _wrap(c, n):
    """Cell index ``c`` (at most one period out of range) brought into ``[0, n)``; cheaper than
    an integer modulo in the innermost loop."""
    if c < 0:
        return c + n
    if c >= n:
        return c - n
    return c


@njit(cache=True, inline="always")
def counting_sort(keys, n, n_keys):
    """Stable counting sort of ``keys[:n]`` (ints in ``0..n_keys-1``): ``start (n_keys+1,)`` row
    offsets and ``perm (n,)`` the indices of ``keys`` in key order (ties in index order). O(n +
    n_keys); the CSR builds of the cell grid, the pair list and its reverse all use it."""
    start = np.zeros(n_keys + 1, np.int64)
    for k in range(n):
        start[keys[k] + 1] += 1
    for c in range(n_keys):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    perm = np.empty(n, np.int64)
    for k in range(n):
        perm[fill[keys[k]]] = k
        fill[keys[k]] += 1
    return start, perm


@njit(cache=True)
def _grid(spos, srad, sbody, skin, L, per):
    """Levels and their cell grids: per-sphere level and wrapped coordinates, per-level largest
    radius, cell counts and widths, the grids' common origin, and every sphere's cell (CSR
    ``cstart`` over all levels' cells, spheres of a cell in increasing index order)."""
    ns = srad.size
    rmin = srad.min()
    # level of each sphere, compacted to the levels present (finest = 0)
    raw = np.empty(ns, np.int64)
    top = 0
    inv_log = 1.0 / math.log(LEVEL_RATIO)
    for s in range(ns):
        k = int(math.floor(math.log(srad[s] / rmin) * inv_log))
        k = min(max(k, 0), 62)
        raw[s] = k
        top = max(top, k)
    remap = np.full(top + 1, -1, np.int64)
    for s in range(ns):
        remap[raw[s]] = 0
    n_lev = 0
    for k in range(top + 1):
        if remap[k] == 0:
            remap[k] = n_lev
            n_lev += 1
    lev = np.empty(ns, np.int64)
    rlev = np.zeros(n_lev)
    cnt = np.zeros(n_lev, np.int64)
    for s in range(ns):
        l = remap[raw[s]]
        lev[s] = l
        cnt[l] += 1
        if srad[s] > rlev[l]:
            rlev[l] = srad[s]
    # coordinates in the cell frame (periodic axes wrapped into [0, L))
    xw = np.empty((ns, 3))
    lo = np.zeros(3)
    hi = np.zeros(3)
    for a in range(3):
        if per[a] != 0.0:
            for s in range(ns):
                x = spos[s, a]
                xw[s, a] = x - L[a] * math.floor(x / L[a])
            hi[a] = L[a]
        else:
            mn = spos[0, a]
            mx = spos[0, a]
            for s in range(ns):
                x = spos[s, a]
                xw[s, a] = x
                mn = min(mn, x)
                mx = max(mx, x)
            lo[a] = mn - 1e-9 * max(1.0, abs(mn))
            hi[a] = mx
    ncell = np.empty((n_lev, 3), np.int64)
    hcell = np.empty((n_lev, 3))
    coff = np.zeros(n_lev + 1, np.int64)
    for l in range(n_lev):
        h = 2.0 * rlev[l] + skin
        # a level of few spheres in a large domain gets coarser cells: memory O(N), same list
        cap = 4 * cnt[l] + 64
        while True:
            tot = 1
            for a in range(3):
                if per[a] != 0.0:
                    n = max(1, int(L[a] // h))
                    hcell[l, a] = L[a] / n
                else:
                    n = max(1, int((hi[a] - lo[a]) // h) + 1)
                    hcell[l, a] = h
                ncell[l, a] = n
                tot *= n
            if tot <= cap:
                break
            h *= 1.1
        coff[l + 1] = coff[l] + tot
    # counting sort of the spheres by (level, cell); stable, so a cell lists them by index
    flat = np.empty(ns, np.int64)
    for s in range(ns):
        l = lev[s]
        c = 0
        for a in range(3):
            k = int((xw[s, a] - lo[a]) / hcell[l, a])
            k = min(max(k, 0), ncell[l, a] - 1)
            c = c * ncell[l, a] + k
        flat[s] = coff[l] + c
    cstart, order = counting_sort(flat, ns, coff[n_lev])
    # the spheres' data in cell order: a cell's candidates are contiguous in memory
    cpos = np.empty((ns, 3))
    crad = np.empty(ns)
    cbody = np.empty(ns, np.int64)
    for q in range(ns):
        s = order[q]
        cpos[q, 0] = spos[s, 0]
        cpos[q, 1] = spos[s, 1]
        cpos[q, 2] = spos[s, 2]
        crad[q] = srad[s]
        cbody[q] = sbody[s]
    return lev, xw, lo, rlev, ncell, hcell, coff, cstart, order, cpos, crad, cbody


@njit(cache=True)
def _search(spos, srad, sbody, skin, L, per, lev, xw, lo, rlev, ncell, hcell, coff, cstart, order,
            cpos, crad, cbody, i0, i1, own, prt, off, cap):
    """The search sweep over spheres ``i0 <= i < i1``: every pair once as ``(owner, partner)``,
    written to ``own[off:off + cap]`` and ``prt[off:off + cap]`` in the order found. Returns the
    number of pairs found, which may exceed ``cap`` (then only the first ``cap`` are written, and
    the caller searches again with room for all)."""
    n_lev = rlev.size
    w0, iw0 = image_scale(L[0], per[0])
    w1, iw1 = image_scale(L[1], per[1])
    w2, iw2 = image_scale(L[2], per[2])
    n = 0
    for i in range(i0, i1):
        ri = srad[i]
        bi = sbody[i]
        li = lev[i]
        xi0, xi1, xi2 = spos[i, 0], spos[i, 1], spos[i, 2]
        for m in range(li, n_lev):
            # half-width of the search box: the largest partner on level m; the factor keeps a
            # pair exactly at the cut-off inside despite rounding of the cell coordinates
            reach = (ri + rlev[m] + skin) * (1.0 + 1e-9)
            x0, x1 = _cell_range(xw[i, 0], reach, lo[0], hcell[m, 0], ncell[m, 0], per[0])
            y0, y1 = _cell_range(xw[i, 1], reach, lo[1], hcell[m, 1], ncell[m, 1], per[1])
            z0, z1 = _cell_range(xw[i, 2], reach, lo[2], hcell[m, 2], ncell[m, 2], per[2])
            n1 = ncell[m, 1]
            n2 = ncell[m, 2]
            base = coff[m]
            same = m == li
            n0 = ncell[m, 0]
            # the cells of one (cx, cy) column are consecutive in memory: its 2-3 cells along z
            # are one or two runs of candidates, not one loop per cell
            # (the second run, cells 0..zd, is where the range wraps past the last cell)
            if z0 < 0:
                za, zb, zd = z0 + n2, n2 - 1, z1
            elif z1 >= n2:
                za, zb, zd = z0, n2 - 1, z1 - n2
            else:
                za, zb, zd = z0, z1, -1
            for cx in range(x0, x1 + 1):
                ccx = _wrap(cx, n0)
                for cy in range(y0, y1 + 1):
                    row = base + (ccx * n1 + _wrap(cy, n1)) * n2
                    for run in range(2):
                        if run == 0:
                            q0, q1 = cstart[row + za], cstart[row + zb + 1]
                        elif zd >= 0:
                            q0, q1 = cstart[row], cstart[row + zd + 1]
                        else:
                            break
                        for q in range(q0, q1):
                            j = order[q]
                            rj = crad[q]
                            dx = _min_image(xi0 - cpos[q, 0], w0, iw0)
                            dy = _min_image(xi1 - cpos[q, 1], w1, iw1)
                            dz = _min_image(xi2 - cpos[q, 2], w2, iw2)
                            cut = ri + rj + skin
                            # on its own level a sphere files the pairs it owns (partner smaller,
                            # or equal and of higher index); every coarser partner owns the pair.
                            # The tests combined without branches; the slot is written either way
                            # and kept only if the pair is one
                            ok = (dx * dx + dy * dy + dz * dz < cut * cut) & (cbody[q] != bi)
                            if same:
                                ok = ok & ((rj < ri) | ((rj == ri) & (j > i)))
                            if n < cap:
                                if same:
                                    own[off + n] = i
                                    prt[off + n] = j
                                else:
                                    own[off + n] = j
                                    prt[off + n] = i
                            n += ok
    return n


@njit(cache=True, parallel=True)
def _search_parallel(spos, srad, sbody, skin, L, per, lev, xw, lo, rlev, ncell, hcell, coff, cstart, order,
                     cpos, crad, cbody, bounds, offs, caps, own, prt, counts):
    """:func:`_search` over the chunks ``bounds[c] <= i < bounds[c + 1]`` in parallel, chunk ``c``
    into its own slice ``offs[c]`` of ``caps[c]`` rows; ``counts[c]``: the pairs it found."""
    for c in prange(bounds.size - 1):
        counts[c] = _search(spos, srad, sbody, skin, L, per, lev, xw, lo, rlev, ncell, hcell, coff, cstart,
                            order, cpos, crad, cbody, bounds[c], bounds[c + 1], own, prt, offs[c], caps[c])


@njit(cache=True)
def _search_chunks(spos, srad, sbody, skin, L, per, g, expect, k):
    """Every pair once as ``(owner, partner, n)``, found by :func:`_search_parallel` over ``k``
    chunks of consecutive spheres, each with room for 3 times its share of the ``expect`` pairs
    (a chunk that found more is searched again with room for all it found), then gathered in
    chunk order. Which pairs are found does not depend on ``k`` or the thread count (the order
    does, and :func:`build_neighbours` sorts every row)."""
    lev, xw, lo, rlev, ncell, hcell, coff, cstart, order, cpos, crad, cbody = g
    ns = srad.size
    k = min(k, ns)
    bounds = np.empty(k + 1, np.int64)
    for c in range(k + 1):
        bounds[c] = (ns * c) // k
    caps = np.empty(k, np.int64)
    for c in range(k):
        caps[c] = 2 * (expect * (bounds[c + 1] - bounds[c])) // ns + 16
    counts = np.zeros(k, np.int64)
    while True:
        offs = np.zeros(k, np.int64)
        for c in range(1, k):
            offs[c] = offs[c - 1] + caps[c - 1]
        own = np.empty(offs[k - 1] + caps[k - 1], np.int64)
        prt = np.empty(own.size, np.int64)
        _search_parallel(spos, srad, sbody, skin, L, per, lev, xw, lo, rlev, ncell, hcell, coff, cstart, order,
                         cpos, crad, cbody, bounds, offs, caps, own, prt, counts)
        short = False
        for c in range(k):
            if counts[c] > caps[c]:
                short = True
                caps[c] = counts[c]
        if not short:
            break
    n = 0
    for c in range(k):
        for q in range(offs[c], offs[c] + counts[c]):
            own[n] = own[q]
            prt[n] = prt[q]
            n += 1
    return own, prt, n


@njit(cache=True)
def build_neighbours(spos, srad, sbody, p, old_start, old_nbr, old_hist):
    """Verlet list (CSR by sphere) of pairs closer than ``r_i + r_j + skin``.

    Parameters
    ----------
    spos : (ns, 3) float
        Sphere centres, m (periodic axes need not be wrapped).
    srad : (ns,) float
        Radii, m.
    sbody : (ns,) int64
        Body of each sphere; spheres of one body never pair.
    p : Params
        Reads ``skin`` (plus ``adh_reach``, the adhesive range), ``lx, ly, lz`` and ``per_x, per_y, per_z`` (minimum image on periodic
        axes).
    old_start, old_nbr, old_hist : CSR arrays
        The previous list; springs of pairs present in both are carried over (pass a
        ``start`` of another length than ``ns + 1`` for none).

    Returns
    -------
    start : (ns + 1,) int64
    nbr : (n_pairs,) int64
        Each pair once, under the larger sphere (ties: the lower index), each row by increasing
        gap ``|x_i - x_j| - r_i - r_j`` at the build (ties: partner index): pairs in contact
        first.
    hist : (n_pairs, 3) float
        Tangential springs, m.

    Method: the multi-level grid of the module docstring; the search sweep collects the pairs
    as (owner, partner), over chunks of spheres in parallel (buffers sized from the old list), a
    counting sort by owner makes the CSR, then each row is put in gap order and given the springs
    its pairs had in the old row (:func:`_finish_rows`, in parallel over rows).

    Cost (settled mono bed of 10,000 spheres, 45,900 pairs, one thread, 2026-12-25): 5.8-5.9 ms
    a build against 15.3-15.8 ms before the search read each column's cells as runs and tested
    its candidates without branches, and the rows were finished by one insertion sort each, in
    parallel (docs/validation.md, "The list build"). A pour rebuilds every 50-60 steps.
    """
    ns = srad.size
    if ns == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    skin = p.skin + p.adh_reach  # adhesive pairs act before they touch
    L = np.array([p.lx, p.ly, p.lz])
    per = np.array([p.per_x, p.per_y, p.per_z])
    w0, iw0 = image_scale(p.lx, p.per_x)
    w1, iw1 = image_scale(p.ly, p.per_y)
    w2, iw2 = image_scale(p.lz, p.per_z)
    lev, xw, lo, rlev, ncell, hcell, coff, cstart, order, cpos, crad, cbody = _grid(spos, srad, sbody, skin, L, per)
    own, prt, n = _search_chunks(spos, srad, sbody, skin, L, per,
                                 (lev, xw, lo, rlev, ncell, hcell, coff, cstart, order, cpos, crad, cbody),
                                 old_nbr.size + old_nbr.size // 4 + ns + 16, SEARCH_CHUNKS)
    # CSR by owner (counting sort: stable, so a row keeps the order pairs were found in)
    start, perm = counting_sort(own, n, ns)
    nbr = np.empty(n, np.int64)
    for k in range(n):
        nbr[k] = prt[perm[k]]
    hist = np.zeros((nbr.size, 3))
    _finish_rows(old_start.size == ns + 1, spos, srad, start, nbr, hist, old_start, old_nbr, old_hist,
                 w0, iw0, w1, iw1, w2, iw2)
    return start, nbr, hist


@njit(cache=True, inline="always")
def _sort_by(key, idx, m):
    """Sort ``key[:m]`` ascending, ``idx[:m]`` along with it; ties keep their order (insertion
    sort: rows hold a few pairs; long rows, of coarse spheres among many fines, by a stable
    argsort)."""
    if m > 32:
        o = np.argsort(key[:m], kind="mergesort")
        k2 = key[:m][o]
        i2 = idx[:m][o]
        key[:m] = k2
        idx[:m] = i2
        return
    for a in range(1, m):
        kv = key[a]
        iv = idx[a]
        b = a - 1
        while b >= 0 and key[b] > kv:
            key[b + 1] = key[b]
            idx[b + 1] = idx[b]
            b -= 1
        key[b + 1] = kv
        idx[b + 1] = iv


@njit(cache=True, parallel=True)
def _finish_rows(carry, spos, srad, start, nbr, hist, old_start, old_nbr, old_hist, w0, iw0, w1, iw1, w2, iw2):
    """Every row of a new list (``hist`` zeros) put in gap order (ties: partner index), each
    pair with the spring it had in the old list (``carry``), if it was there; in parallel over
    rows, each row its own (the list does not depend on the thread count).

    A short row (up to :data:`SHORT_ROW` pairs, the usual case) is sorted in place by one
    insertion sort, its gaps kept meanwhile in the first column of its own ``hist`` rows, and its
    pairs find their old springs by a scan of the old row; so it needs no scratch memory."""
    for i in prange(start.size - 1):
        s0 = start[i]
        m = start[i + 1] - s0
        a0 = old_start[i] if carry else 0
        mo = old_start[i + 1] - a0 if carry else 0
        if m > SHORT_ROW or mo > SHORT_ROW:
            _finish_long_row(i, s0, m, a0, mo, spos, srad, nbr, hist, old_nbr, old_hist, w0, iw0, w1, iw1, w2, iw2)
            continue
        xi, yi, zi, ri = spos[i, 0], spos[i, 1], spos[i, 2], srad[i]
        for k in range(s0, s0 + m):
            j = nbr[k]
            dx = _min_image(xi - spos[j, 0], w0, iw0)
            dy = _min_image(yi - spos[j, 1], w1, iw1)
            dz = _min_image(zi - spos[j, 2], w2, iw2)
            g = math.sqrt(dx * dx + dy * dy + dz * dz) - ri - srad[j]
            b = k - 1
            while b >= s0 and (hist[b, 0] > g or (hist[b, 0] == g and nbr[b] > j)):
                hist[b + 1, 0] = hist[b, 0]
                nbr[b + 1] = nbr[b]
                b -= 1
            hist[b + 1, 0] = g
            nbr[b + 1] = j
        for q in range(s0, s0 + m):
            j = nbr[q]
            hx = hy = hz = 0.0
            for a in range(a0, a0 + mo):
                if old_nbr[a] == j:
                    hx, hy, hz = old_hist[a, 0], old_hist[a, 1], old_hist[a, 2]
                    break
            hist[q, 0] = hx
            hist[q, 1] = hy
            hist[q, 2] = hz


@njit(cache=True)
def _finish_long_row(i, s0, m, a0, mo, spos, srad, nbr, hist, old_nbr, old_hist, w0, iw0, w1, iw1, w2, iw2):
    """One long row of :func:`_finish_rows`: sorted by partner, merged with the old row
    ``old_nbr[a0:a0 + mo]`` sorted the same way (springs carried; ``mo = 0``: none), then put in
    gap order (ties: partner index)."""
    okey = np.empty(mo, np.int64)  # the old row's partners, sorted, and where each sits
    oidx = np.empty(mo, np.int64)
    gkey = np.empty(m)
    gidx = np.empty(m, np.int64)
    rnbr = np.empty(m, np.int64)
    rhist = np.empty((m, 3))
    seg = nbr[s0:s0 + m]
    seg.sort()
    for k in range(mo):
        okey[k] = old_nbr[a0 + k]
        oidx[k] = a0 + k
    _sort_by(okey, oidx, mo)
    a = 0
    for q in range(s0, s0 + m):
        j = nbr[q]
        while a < mo and okey[a] < j:
            a += 1
        if a < mo and okey[a] == j:
            o = oidx[a]
            hist[q, 0] = old_hist[o, 0]
            hist[q, 1] = old_hist[o, 1]
            hist[q, 2] = old_hist[o, 2]
    if m < 2:
        return
    xi, yi, zi, ri = spos[i, 0], spos[i, 1], spos[i, 2], srad[i]
    for k in range(m):
        j = nbr[s0 + k]
        dx = _min_image(xi - spos[j, 0], w0, iw0)
        dy = _min_image(yi - spos[j, 1], w1, iw1)
        dz = _min_image(zi - spos[j, 2], w2, iw2)
        gkey[k] = math.sqrt(dx * dx + dy * dy + dz * dz) - ri - srad[j]
        gidx[k] = k
    _sort_by(gkey, gidx, m)
    for k in range(m):
        rnbr[k] = nbr[s0 + gidx[k]]
        rhist[k, 0] = hist[s0 + gidx[k], 0]
        rhist[k, 1] = hist[s0 + gidx[k], 1]
        rhist[k, 2] = hist[s0 + gidx[k], 2]
    for k in range(m):
        nbr[s0 + k] = rnbr[k]
        hist[s0 + k, 0] = rhist[k, 0]
        hist[s0 + k, 1] = rhist[k, 1]
        hist[s0 + k, 2] = rhist[k, 2]
