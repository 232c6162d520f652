"""Neighbour search of the DEM engine: the Verlet list and the minimum-image convention.

Pure ``@njit(cache=True)`` functions over flat arrays in SI units, called by
:mod:`meltcast.dem.kernels` (inside the time loop, when some sphere has moved more than half the
skin) and by :mod:`meltcast.dem.engine` (the first build). The list is CSR by sphere: ``start``
``(ns + 1,) int64``, ``nbr`` ``(n_pairs,) int64`` (every pair once, under one of its two
spheres, neighbours of a sphere in increasing index order), and the tangential-spring history
``hist`` ``(n_pairs, 3) float64``, carried over from the previous list for pairs present in both.

Neighbours: a Verlet list with skin. To stay O(N) for wide size distributions the build uses one
cell grid sized by the *smallest* spheres and lets each sphere look only for neighbours no larger
than itself, within ``2 r_i + skin``: fines search a few cells, the few coarse spheres search more.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _min_image(dx, L, per):
    if per != 0.0:
        h = 0.5 * L
        if dx > h:
            dx -= L
            if dx > h:
                dx -= L * math.floor(dx / L + 0.5)
        elif dx < -h:
            dx += L
            if dx < -h:
                dx -= L * math.floor(dx / L + 0.5)
    return dx



@njit(cache=True)
def _neighbour_pass(fill, spos, srad, sbody, skin, L, per, lo, ncell, hcell, cidx, cstart, order,
                    counts, start, nbr):
    """One sweep of the list build: count pairs per sphere, or (``fill``) write them."""
    ns = srad.size
    lo_c = np.empty(3, np.int64)
    hi_c = np.empty(3, np.int64)
    kk = np.empty(3, np.int64)
    for i in range(ns):
        ri = srad[i]
        reach = 2.0 * ri + skin
        bi = sbody[i]
        for a in range(3):
            k = int(math.ceil(reach / hcell[a]))
            kk[a] = k
            if per[a] != 0.0 and 2 * k + 1 >= ncell[a]:
                lo_c[a] = 0
                hi_c[a] = ncell[a] - 1
            elif per[a] != 0.0:
                lo_c[a] = cidx[i, a] - k
                hi_c[a] = cidx[i, a] + k
            else:
                lo_c[a] = max(0, cidx[i, a] - k)
                hi_c[a] = min(ncell[a] - 1, cidx[i, a] + k)
        n_found = 0
        w = start[i]
        for cx in range(lo_c[0], hi_c[0] + 1):
            ccx = cx % ncell[0]
            for cy in range(lo_c[1], hi_c[1] + 1):
                ccy = cy % ncell[1]
                for cz in range(lo_c[2], hi_c[2] + 1):
                    ccz = cz % ncell[2]
                    c = (ccx * ncell[1] + ccy) * ncell[2] + ccz
                    for q in range(cstart[c], cstart[c + 1]):
                        j = order[q]
                        rj = srad[j]
                        if rj > ri or (rj == ri and j <= i) or sbody[j] == bi:
                            continue
                        dx = _min_image(spos[i, 0] - spos[j, 0], L[0], per[0])
                        dy = _min_image(spos[i, 1] - spos[j, 1], L[1], per[1])
                        dz = _min_image(spos[i, 2] - spos[j, 2], L[2], per[2])
                        cut = ri + rj + skin
                        if dx * dx + dy * dy + dz * dz < cut * cut:
                            if fill:
                                nbr[w] = j
                                w += 1
                            else:
                                n_found += 1
        if not fill:
            counts[i] = n_found


@njit(cache=True)
def build_neighbours(spos, srad, sbody, p, old_start, old_nbr, old_hist):
    """Verlet list (CSR by sphere) of pairs closer than ``r_i + r_j + skin``.

    Each pair is stored once, under the larger sphere (ties: the lower index), and pairs inside
    one body are skipped. Tangential springs of pairs present in the old list are carried over.
    Returns ``(start (ns+1,), nbr (np,), hist (np, 3))``.
    """
    ns = srad.size
    skin = p.skin
    rmin = srad.min()
    L = np.array([p.lx, p.ly, p.lz])
    per = np.array([p.per_x, p.per_y, p.per_z])
    h = 2.0 * rmin + skin
    lo = np.empty(3)
    ncell = np.empty(3, np.int64)
    hcell = np.empty(3)
    for a in range(3):
        if per[a] != 0.0:
            n = max(1, int(L[a] // h))
            ncell[a] = n
            hcell[a] = L[a] / n
            lo[a] = 0.0
        else:
            mn = spos[:, a].min()
            mx = spos[:, a].max()
            lo[a] = mn - 1e-9
            n = max(1, int((mx - mn) // h) + 1)
            ncell[a] = n
            hcell[a] = h
    total = ncell[0] * ncell[1] * ncell[2]
    while total > 16_000_000:  # a huge domain of tiny spheres: coarser cells, same result
        for a in range(3):
            hcell[a] *= 1.5
            if per[a] != 0.0:
                ncell[a] = max(1, int(L[a] // hcell[a]))
                hcell[a] = L[a] / ncell[a]
            else:
                ncell[a] = max(1, int((spos[:, a].max() - lo[a]) // hcell[a]) + 1)
        total = ncell[0] * ncell[1] * ncell[2]
    cidx = np.empty((ns, 3), np.int64)
    flat = np.empty(ns, np.int64)
    for s in range(ns):
        for a in range(3):
            x = spos[s, a]
            if per[a] != 0.0:
                x = x - L[a] * math.floor(x / L[a])
            c = int((x - lo[a]) / hcell[a])
            if c < 0:
                c = 0
            if c >= ncell[a]:
                c = ncell[a] - 1
            cidx[s, a] = c
        flat[s] = (cidx[s, 0] * ncell[1] + cidx[s, 1]) * ncell[2] + cidx[s, 2]
    cstart = np.zeros(total + 1, np.int64)
    for s in range(ns):
        cstart[flat[s] + 1] += 1
    for c in range(total):
        cstart[c + 1] += cstart[c]
    fill = cstart[:-1].copy()
    order = np.empty(ns, np.int64)
    for s in range(ns):
        order[fill[flat[s]]] = s
        fill[flat[s]] += 1
    counts = np.zeros(ns, np.int64)
    start = np.zeros(ns + 1, np.int64)
    dummy = np.empty(0, np.int64)
    _neighbour_pass(False, spos, srad, sbody, skin, L, per, lo, ncell, hcell, cidx, cstart, order,
                    counts, start, dummy)
    for s in range(ns):
        start[s + 1] = start[s] + counts[s]
    nbr = np.empty(start[ns], np.int64)
    _neighbour_pass(True, spos, srad, sbody, skin, L, per, lo, ncell, hcell, cidx, cstart, order,
                    counts, start, nbr)
    hist = np.zeros((nbr.size, 3))
    carry = old_start.size == ns + 1
    for i in range(ns):
        seg = nbr[start[i]:start[i + 1]]
        seg.sort()
        if not carry:
            continue
        # carry springs: both segments sorted by j -> one merge
        a = old_start[i]
        a_end = old_start[i + 1]
        for q in range(start[i], start[i + 1]):
            j = nbr[q]
            while a < a_end and old_nbr[a] < j:
                a += 1
            if a < a_end and old_nbr[a] == j:
                hist[q, 0] = old_hist[a, 0]
                hist[q, 1] = old_hist[a, 1]
                hist[q, 2] = old_hist[a, 2]
    return start, nbr, hist
