"""Initial state of a DEM packing: draw polydisperse sphere diameters and insert them without overlap.

Two steps, both deterministic given a :class:`numpy.random.Generator`:

1. :func:`sample_diameters` turns particle classes (volume-weighted lognormal size distributions,
   :class:`meltcast.materials.ParticleClass`) and the solid-volume fraction of each class into a
   finite set of sphere diameters (SI metres) whose *expected* solid-volume fractions are the
   requested ones.
2. :func:`insert_random` places those spheres by random sequential addition (RSA), largest first,
   without overlap, in a periodic cell, a walled box or a cylinder above the floor ``z = 0``, at a
   loose initial solid fraction ``phi_init`` from which the DEM engine then compacts.

Size distributions
------------------
A class's PSD is lognormal **by volume**: ``ln d ~ Normal(ln d50, s^2)`` with ``s = sigma_ln``.
Particles are drawn one by one, i.e. from the **number**-weighted distribution. For a lognormal,
weighting by ``d^3`` only shifts the location (Hatch & Choate 1929), so the number distribution is
lognormal with the same ``s`` and median ``d50 exp(-3 s^2)``. The volume PSD is truncated at
``+-span`` standard deviations, i.e. to the window ``[d50 e^{-span s}, d50 e^{+span s}]``; the
number distribution is truncated to the *same diameter window*, so the drawn set reproduces the
truncated volume PSD exactly in expectation. A lower cut ``d_min_um`` may narrow the window
further (the sub-resolution fines a DEM cannot afford); what every cut removes is recorded.

Sources
-------
- T. Hatch and S. P. Choate, "Statistical description of the size properties of non-uniform
  particulate substances", J. Franklin Inst. 207 (1929) 369-387 (count/mass median relations of a
  lognormal: ``ln MMD = ln CMD + 3 ln^2 sigma_g``); also W. C. Hinds, *Aerosol Technology*, 2nd
  ed., Wiley 1999, sec. 4.5.
- Random sequential addition of hard spheres: B. Widom, J. Chem. Phys. 44 (1966) 3888; the
  saturation (jamming) density of equal spheres is 0.3841 (S. Torquato, O. U. Uche and
  F. H. Stillinger, Phys. Rev. E 74 (2006) 061308), which bounds the reachable ``phi_init`` for
  narrow size distributions.
- Multi-level cell grid for polydisperse contact search: D. Ogarko and S. Luding, "A fast
  multilevel algorithm for contact detection of arbitrarily polydisperse objects", Comput. Phys.
  Commun. 183 (2012) 931-936; linked cell lists: M. P. Allen and D. J. Tildesley, *Computer
  Simulation of Liquids*, 2nd ed., OUP 2017, sec. 5.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numba import njit

from meltcast.errors import MeltcastError
from meltcast.dem.engine import Container

__all__ = ["ParticleDraw", "sample_diameters", "insert_random"]

_KIND_CODE = {"periodic": 0, "box": 1, "cylinder": 2}
_UM_PER_M = 1e6  # micrometres per metre (divide: 80 / 1e6 is exactly the double 80e-6)
_MAX_LEVELS = 24


# ------------------------------------------------------------------------------------------------
# Size sampling
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParticleDraw:
    """A finite set of sphere diameters drawn from particle classes.

    Attributes
    ----------
    diameters : (n,) float
        Sphere diameters, metres (SI), grouped by class in class order (not sorted by size).
    class_index : (n,) int
        Index of each sphere's class in the ``classes`` given to :func:`sample_diameters`.
    volume_fractions_realised : (k,) float
        Solid-volume fraction of each class in this draw (``sum d^3`` per class over the total).
    truncation : dict
        What the size cuts removed. Keys: ``span_sigma`` (float, the +-span in units of
        ``sigma_ln``), ``d_min_um`` (float or None, the extra lower cut), ``class_names``,
        ``d_lower_um`` and ``d_upper_um`` (per class, the diameter window actually sampled,
        micrometres), ``volume_lost_span`` (per class, fraction of the class's untruncated volume
        PSD outside ``+-span``), ``volume_lost_d_min`` (per class, the further fraction removed by
        ``d_min_um``), ``volume_lost`` (their sum), ``mean_d3_um3`` (per class, the exact
        number-mean of ``d^3`` of the truncated distribution, um^3) and
        ``expected_volume_fractions`` (per class, the volume fractions the integer particle
        counts give in expectation). Per-class entries are tuples in class order.
    n_per_class : (k,) int
        Number of spheres of each class.
    """

    diameters: np.ndarray
    class_index: np.ndarray
    volume_fractions_realised: np.ndarray
    truncation: dict
    n_per_class: np.ndarray

    @property
    def n(self) -> int:
        """Total number of spheres."""
        return int(self.diameters.shape[0])


def _log_mass(a: float, b: float) -> float:
    """``log(Phi(b) - Phi(a))`` for a standard normal, accurate deep in either tail."""
    from scipy.special import log_ndtr

    if b <= a:
        return -math.inf
    if a > 0.0:  # upper tail: mirror to the lower tail, where log_ndtr is accurate
        a, b = -b, -a
    lb = float(log_ndtr(b))
    la = float(log_ndtr(a))
    return lb + math.log1p(-math.exp(la - lb)) if la < lb else -math.inf


def _truncnorm_draw(u: np.ndarray, a: float, b: float) -> np.ndarray:
    """Inverse-CDF draw of a standard normal truncated to ``[a, b]`` from uniforms ``u``.

    Works in log-probabilities (``log_ndtr`` / ``ndtri_exp``) on the lower-tail side of the
    window, so windows far in a tail (the number distribution of a wide PSD sits in the upper tail
    of its own normal) lose no precision.
    """
    from scipy.special import log_ndtr, ndtri_exp

    flip = a > 0.0
    lo, hi = (-b, -a) if flip else (a, b)
    l_lo = float(log_ndtr(lo))
    l_hi = float(log_ndtr(hi))
    ratio = math.exp(l_lo - l_hi)  # Phi(lo)/Phi(hi) in [0, 1]
    with np.errstate(divide="ignore"):
        logp = l_hi + np.log(u + (1.0 - u) * ratio)
    z = ndtri_exp(np.minimum(logp, 0.0))
    z = np.clip(z, lo, hi)
    return -z if flip else z


def _psd_window(psd: Any, d_min_um: float | None) -> dict:
    """Window and exact number moments of a measured volume PSD (bins with volume uniform in
    ``ln d``, :class:`meltcast.materials.MeasuredPSD`), cut below ``d_min_um``.

    In a bin ``[a, b]`` holding volume ``w`` the volume density per ``ln d`` is ``w / ln(b/a)``,
    so the number density per ``d`` is proportional to ``d^-4`` and the bin's number is
    ``w (a^-3 - b^-3) / (3 ln(b/a))`` (in units where a sphere's volume is ``d^3``)."""
    e = np.asarray(psd.edges_um, float)
    w = np.asarray(psd.fractions, float).copy()
    a, b = e[:-1].copy(), e[1:].copy()
    lost = 0.0
    if d_min_um is not None:
        cut = d_min_um > a
        full = d_min_um >= b
        lost = float(w[full].sum())
        part = cut & ~full
        keep_frac = np.log(b[part] / d_min_um) / np.log(b[part] / a[part])
        lost += float((w[part] * (1.0 - keep_frac)).sum())
        w[part] *= keep_frac
        a[part] = d_min_um
        w[full] = 0.0
    ok = w > 0.0
    if not ok.any():
        return {"psd": True, "empty": True, "lo": float(e[-1]), "hi": float(e[-1]), "lost_span": 0.0,
                "lost_dmin": 1.0, "mean_d3": math.nan}
    num = np.where(ok, w * (a ** -3 - b ** -3) / (3.0 * np.log(b / a)), 0.0)
    return {"psd": True, "empty": False, "a": a, "b": b, "num": num, "lo": float(a[ok].min()),
            "hi": float(b[ok].max()), "lost_span": 0.0, "lost_dmin": lost,
            "mean_d3": float(w[ok].sum() / num.sum())}


def _psd_draw(w: dict, n: int, rng) -> np.ndarray:
    """``n`` diameters (um) from :func:`_psd_window`'s number distribution: a bin by its number
    share, then the inverse CDF of ``d^-4`` on it."""
    p = w["num"] / w["num"].sum()
    k = rng.choice(p.size, size=n, p=p)
    u = rng.random(n)
    a3, b3 = w["a"][k] ** -3, w["b"][k] ** -3
    return np.clip((a3 - u * (a3 - b3)) ** (-1.0 / 3.0), w["a"][k], w["b"][k])


def _class_window(cls: Any, span: float, d_min_um: float | None) -> dict:
    """Truncation window and exact moments of one class (diameters in micrometres)."""
    from scipy.special import ndtr

    if getattr(cls, "psd", None) is not None:
        return _psd_window(cls.psd, d_min_um)
    d50 = float(cls.d50_um)
    s = float(cls.sigma_ln)
    if s == 0.0:
        cut = d_min_um is not None and d_min_um > d50
        return {
            "mono": True, "s": 0.0, "d50": d50, "lo": d50, "hi": d50,
            "lost_span": 0.0, "lost_dmin": 1.0 if cut else 0.0, "empty": cut,
            "mean_d3": math.nan if cut else d50**3, "zv_lo": 0.0, "zv_hi": 0.0,
        }
    zv_lo, zv_hi = -span, span  # window in standard units of the VOLUME distribution
    lo, hi = d50 * math.exp(-span * s), d50 * math.exp(span * s)
    lost_span = float(2.0 * ndtr(-span))
    lost_dmin = 0.0
    if d_min_um is not None and d_min_um > lo:
        if d_min_um >= hi:
            return {
                "mono": False, "s": s, "d50": d50, "lo": hi, "hi": hi, "lost_span": lost_span,
                "lost_dmin": 1.0 - lost_span, "empty": True, "mean_d3": math.nan,
                "zv_lo": zv_hi, "zv_hi": zv_hi,
            }
        zv_lo = math.log(d_min_um / d50) / s
        lo = float(d_min_um)
        lost_dmin = float(ndtr(zv_lo) - ndtr(-span))
    # E_number[d^3] on the window: the number density is N(ln d50 - 3 s^2, s^2) in ln d, so
    # E[d^3 1_window] / P(window) = d50^3 e^{-4.5 s^2} * mass_V(window) / mass_N(window), where the
    # number-standardised bounds are the volume ones shifted by +3 s.
    log_ratio = _log_mass(zv_lo, zv_hi) - _log_mass(zv_lo + 3.0 * s, zv_hi + 3.0 * s)
    mean_d3 = d50**3 * math.exp(-4.5 * s * s + log_ratio)
    return {
        "mono": False, "s": s, "d50": d50, "lo": lo, "hi": hi, "lost_span": lost_span,
        "lost_dmin": lost_dmin, "empty": False, "mean_d3": mean_d3, "zv_lo": zv_lo, "zv_hi": zv_hi,
    }


def _allocate(weights: np.ndarray, n: int) -> np.ndarray:
    """Integer counts summing to ``n``, proportional to ``weights`` (largest remainder), with at
    least one particle for every positive weight."""
    pos = weights > 0.0
    ideal = n * weights / weights.sum()
    counts = np.floor(ideal).astype(np.int64)
    counts[pos & (counts == 0)] = 1
    deficit = n - int(counts.sum())
    rem = ideal - counts
    idx = np.flatnonzero(pos)
    while deficit > 0:  # hand out the rest by largest remainder (stable: lower index wins ties)
        order = idx[np.argsort(-rem[idx], kind="stable")]
        take = order[: min(deficit, order.size)]
        counts[take] += 1
        rem[take] -= 1.0
        deficit -= take.size
    while deficit < 0:  # the at-least-one rule over-allocated: take from the most over-served
        cand = idx[counts[idx] > 1]
        j = cand[np.argmin(rem[cand])]
        counts[j] -= 1
        rem[j] += 1.0
        deficit += 1
    return counts


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def sample_diameters(
    classes: Sequence[Any],
    volume_fractions,
    n_particles: int,
    rng,
    span: float = 2.5,
    d_min_um: float | None = None,
) -> ParticleDraw:
    """Draw sphere diameters from particle classes so that the expected solid-volume fractions
    match ``volume_fractions``.

    Parameters
    ----------
    classes : sequence of ParticleClass
        ``k`` classes; each needs ``d50_um`` (volume-median diameter, micrometres), ``sigma_ln``
        (spread of ``ln d``; 0 means monodisperse) and ``name``.
    volume_fractions : (k,) float
        Solid-volume fraction of each class, >= 0, summing to 1 (within 1e-6; not renormalised),
        e.g. :attr:`meltcast.materials.Blend.volume_fractions`.
    n_particles : int
        Total number of spheres, at least the number of classes with a positive fraction.
    rng : numpy.random.Generator
        Source of randomness (an int seed or None is passed through ``np.random.default_rng``).
    span : float
        Truncation of each volume PSD at ``+-span`` standard deviations of ``ln d`` (> 0).
    d_min_um : float or None
        Optional further lower cut, micrometres: no sphere smaller than this is drawn.

    Returns
    -------
    ParticleDraw
        Diameters in metres, class indices, realised volume fractions, the truncation record and
        the count per class.

    Method
    ------
    Per class the volume PSD ``ln d ~ N(ln d50, s^2)`` is truncated to the window
    ``[d50 e^{-span s}, d50 e^{span s}]`` (and ``d >= d_min_um``). The number-weighted distribution
    of a volume-weighted lognormal is lognormal with median ``d50 exp(-3 s^2)`` and the same ``s``
    (Hatch & Choate 1929); it is truncated to the same window and sampled by inverse CDF in
    log-probability space. The exact truncated moment ``E_N[d^3]`` (closed form, see
    :func:`_class_window`) gives the class counts ``n_c ~ v_c / E_N[d^3]_c``, rounded by largest
    remainder with at least one sphere per class with ``v_c > 0``. The realised volume fractions
    therefore match the requested ones in expectation; their scatter shrinks like ``n_c^{-1/2}``.

    Wide classes converge slowly: the volume of a class with large ``s`` is carried by rare coarse
    particles (the number median sits ``3 s`` standard deviations below the volume median), so the
    realised volume PSD of one draw scatters strongly for ``s`` of order 1 (S-1 has ``s = 1.18``:
    a million spheres still give its volume median to only a few per cent). ``d_min_um`` removes
    the fines that cost most particles for least volume; the lost volume is recorded.

    Raises
    ------
    MeltcastError (a ValueError)
        Fractions of the wrong shape, negative, non-finite or not summing to 1; too few particles;
        a class with ``v_c > 0`` entirely removed by ``d_min_um``; bad ``span``.
    """
    classes = tuple(classes)
    k = len(classes)
    v = np.asarray(volume_fractions, dtype=float)
    if k == 0 or v.shape != (k,):
        raise MeltcastError(f"volume_fractions must have shape ({k},) to match the classes, got {v.shape}")
    if not np.all(np.isfinite(v)) or np.any(v < 0.0) or abs(float(v.sum()) - 1.0) > 1e-6:
        raise MeltcastError(
            f"volume_fractions {v.tolist()} must be finite, >= 0 and sum to 1 (sum {float(v.sum()):.9g})"
        )
    if not (isinstance(span, (int, float, np.floating, np.integer)) and math.isfinite(span) and span > 0):
        raise MeltcastError(f"span = {span!r} must be a finite number > 0 (standard deviations)")
    if d_min_um is not None and not (math.isfinite(d_min_um) and d_min_um >= 0.0):
        raise MeltcastError(f"d_min_um = {d_min_um!r} must be None or a finite number >= 0")
    n_pos = int(np.count_nonzero(v > 0.0))
    n_particles = int(n_particles)
    if n_particles < n_pos:
        raise MeltcastError(
            f"n_particles = {n_particles} is below the {n_pos} classes with a positive fraction "
            "(every such class needs at least one sphere)"
        )
    rng = np.random.default_rng(rng)

    wins = [_class_window(c, float(span), d_min_um) for c in classes]
    for c, w, vc in zip(classes, wins, v):
        if vc > 0.0 and w["empty"]:
            raise MeltcastError(
                f"class {getattr(c, 'name', '?')}: d_min_um = {d_min_um:g} removes its whole size "
                f"window (up to {w['hi']:.4g} um) but its volume fraction is {vc:g}"
            )
    weights = np.array([vc / w["mean_d3"] if vc > 0.0 else 0.0 for w, vc in zip(wins, v)])
    counts = _allocate(weights, n_particles)

    parts, idx = [], []
    for ci, (w, nc) in enumerate(zip(wins, counts)):
        nc = int(nc)
        if nc == 0:
            continue
        if w.get("psd"):
            d_um = _psd_draw(w, nc, rng)
        elif w["mono"]:
            d_um = np.full(nc, w["d50"])
        else:
            s = w["s"]
            # number-standardised window: z_N = z_V + 3 s;  d = d50 exp(s (z_N - 3 s))
            z_n = _truncnorm_draw(rng.random(nc), w["zv_lo"] + 3.0 * s, w["zv_hi"] + 3.0 * s)
            d_um = np.clip(w["d50"] * np.exp(s * (z_n - 3.0 * s)), w["lo"], w["hi"])
        parts.append(d_um / _UM_PER_M)
        idx.append(np.full(nc, ci, dtype=np.int64))
    diameters = np.concatenate(parts)
    class_index = np.concatenate(idx)

    vol = np.bincount(class_index, weights=diameters**3, minlength=k)
    realised = vol / vol.sum()
    exp_vol = np.array([nc * w["mean_d3"] if nc > 0 else 0.0 for w, nc in zip(wins, counts)])
    truncation = {
        "span_sigma": float(span),
        "d_min_um": None if d_min_um is None else float(d_min_um),
        "class_names": tuple(str(getattr(c, "name", i)) for i, c in enumerate(classes)),
        "d_lower_um": tuple(float(w["lo"]) for w in wins),
        "d_upper_um": tuple(float(w["hi"]) for w in wins),
        "volume_lost_span": tuple(float(w["lost_span"]) for w in wins),
        "volume_lost_d_min": tuple(float(w["lost_dmin"]) for w in wins),
        "volume_lost": tuple(float(w["lost_span"] + w["lost_dmin"]) for w in wins),
        "mean_d3_um3": tuple(float(w["mean_d3"]) for w in wins),
        "expected_volume_fractions": tuple(float(x) for x in exp_vol / exp_vol.sum()),
    }
    return ParticleDraw(
        diameters=_readonly(diameters),
        class_index=_readonly(class_index),
        volume_fractions_realised=_readonly(realised),
        truncation=truncation,
        n_per_class=_readonly(counts),
    )


# ------------------------------------------------------------------------------------------------
# Random sequential insertion
# ------------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _neighbour_cells(c, n, periodic):
    """First and last cell index of the 3-cell neighbourhood of cell ``c`` along one axis of
    ``n`` cells (periodic: may run past the ends and is wrapped by the caller; fewer than 3
    cells: the whole axis once)."""
    if periodic and n < 3:
        return 0, n - 1
    if periodic:
        return c - 1, c + 1
    return max(c - 1, 0), min(c + 1, n - 1)


@njit(cache=True)
def _rsa_kernel(r, lev, cell_w, n_cell, cell_off, n_cells_total, kind, lx, ly, height,
                max_attempts, seed, pos):  # pragma: no cover - compiled
    """Random sequential addition of spheres ``r`` (sorted descending) into ``pos``.

    ``kind`` 0 periodic in x, y; 1 walled box ``[0, lx] x [0, ly]``; 2 cylinder of diameter ``lx``
    centred at ``(lx/2, lx/2)``. z in ``[0, height]`` with the spheres fully inside. Level ``L`` of
    the grid holds the spheres with ``lev == L``; its cell widths ``cell_w[L]`` are >= twice its
    largest radius, so a candidate no larger than any placed sphere (largest-first order) finds
    every possible overlap among the 27 cells around it on every level. Returns the number of
    spheres placed (``< n`` means sphere ``n_placed`` found no place in ``max_attempts``).
    """
    np.random.seed(seed)
    n = r.shape[0]
    head = np.full(n_cells_total, -1, np.int64)
    nxt = np.full(n, -1, np.int64)
    periodic = kind == 0
    rc = 0.5 * lx
    two_pi = 2.0 * np.pi
    for i in range(n):
        ri = r[i]
        li = lev[i]
        placed = False
        x = 0.0
        y = 0.0
        z = 0.0
        for _att in range(max_attempts):
            if kind == 0:
                x = np.random.random() * lx
                y = np.random.random() * ly
                if x >= lx:  # u * lx can round up to lx
                    x = 0.0
                if y >= ly:
                    y = 0.0
            elif kind == 1:
                x = ri + np.random.random() * (lx - 2.0 * ri)
                y = ri + np.random.random() * (ly - 2.0 * ri)
            else:
                rho = (rc - ri) * np.sqrt(np.random.random())
                th = two_pi * np.random.random()
                x = rc + rho * np.cos(th)
                y = rc + rho * np.sin(th)
            z = ri + np.random.random() * (height - 2.0 * ri)
            hit = False
            for L in range(li + 1):
                ncx = n_cell[L, 0]
                ncy = n_cell[L, 1]
                ncz = n_cell[L, 2]
                cx = min(int(x / cell_w[L, 0]), ncx - 1)
                cy = min(int(y / cell_w[L, 1]), ncy - 1)
                cz = min(int(z / cell_w[L, 2]), ncz - 1)
                x0, x1 = _neighbour_cells(cx, ncx, periodic)
                y0, y1 = _neighbour_cells(cy, ncy, periodic)
                z0 = max(cz - 1, 0)
                z1 = min(cz + 1, ncz - 1)
                for ix in range(x0, x1 + 1):
                    jx = ix % ncx
                    for iy in range(y0, y1 + 1):
                        jy = iy % ncy
                        base = cell_off[L] + (jx * ncy + jy) * ncz
                        for iz in range(z0, z1 + 1):
                            j = head[base + iz]
                            while j >= 0:
                                dx = x - pos[j, 0]
                                dy = y - pos[j, 1]
                                if periodic:
                                    dx -= lx * np.floor(dx / lx + 0.5)
                                    dy -= ly * np.floor(dy / ly + 0.5)
                                dz = z - pos[j, 2]
                                sr = ri + r[j]
                                if dx * dx + dy * dy + dz * dz < sr * sr:
                                    hit = True
                                    break
                                j = nxt[j]
                            if hit:
                                break
                        if hit:
                            break
                    if hit:
                        break
                if hit:
                    break
            if not hit:
                placed = True
                break
        if not placed:
            return i
        pos[i, 0] = x
        pos[i, 1] = y
        pos[i, 2] = z
        cx = min(int(x / cell_w[li, 0]), n_cell[li, 0] - 1)
        cy = min(int(y / cell_w[li, 1]), n_cell[li, 1] - 1)
        cz = min(int(z / cell_w[li, 2]), n_cell[li, 2] - 1)
        c = cell_off[li] + (cx * n_cell[li, 1] + cy) * n_cell[li, 2] + cz
        nxt[i] = head[c]
        head[c] = i
    return n


def _container(container: Container) -> tuple[str, float, float, float]:
    """(kind for the kernel, lx, ly, floor area) of a :class:`~meltcast.dem.engine.Container`.

    A ``cube`` (periodic in x, y and z) is inserted as a periodic cell: insertion fills the
    height it is given and the kernel never wraps z."""
    if not isinstance(container, Container):
        raise MeltcastError(f"container must be a meltcast.dem.engine.Container, got {type(container).__name__}")
    if container.kind == "cylinder":
        D = container.size[0]
        return "cylinder", D, D, math.pi * D * D / 4.0
    if container.kind == "cube":
        L = container.size[0]
        return "periodic", L, L, L * L
    lx, ly = container.size
    return container.kind, lx, ly, lx * ly


def _build_grid(r_sorted: np.ndarray, extent: tuple[float, float, float]):
    """Levels (factor 2 in radius) and per-level cell grids for the RSA kernel."""
    rmax = float(r_sorted[0])
    lev = np.floor(np.log2(rmax / r_sorted)).astype(np.int64)
    np.clip(lev, 0, _MAX_LEVELS - 1, out=lev)
    # compact to the levels that are present (sorted descending => lev is non-decreasing)
    present, lev = np.unique(lev, return_inverse=True)
    lev = lev.astype(np.int64).reshape(-1)
    n_lev = present.size
    counts = np.bincount(lev, minlength=n_lev)
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    ext = np.asarray(extent, dtype=float)
    cell_w = np.empty((n_lev, 3))
    n_cell = np.empty((n_lev, 3), dtype=np.int64)
    offs = np.empty(n_lev, dtype=np.int64)
    total = 0
    for L in range(n_lev):
        h = 2.0 * float(r_sorted[first[L]])  # twice the largest radius of the level
        cap = 4 * int(counts[L]) + 64  # bound memory when a level has few, small spheres
        while True:
            nc = np.maximum(1, np.floor(ext / h)).astype(np.int64)
            if int(np.prod(nc)) <= cap:
                break
            h *= 1.1
        n_cell[L] = nc
        cell_w[L] = ext / nc
        offs[L] = total
        total += int(np.prod(nc))
    return lev, cell_w, n_cell, offs, total


def insert_random(
    diameters,
    container,
    rng,
    phi_init: float = 0.25,
    height: float | None = None,
    max_attempts: int = 20_000,
) -> tuple[np.ndarray, float]:
    """Place spheres at random without overlap (random sequential addition, largest first).

    Parameters
    ----------
    diameters : (n,) float
        Sphere diameters, metres (> 0), e.g. :attr:`ParticleDraw.diameters`.
    container : meltcast.dem.engine.Container
        ``periodic`` (x and y wrap, distances are minimum image, ``0 <= x < Lx``), ``box`` (walls
        at 0 and Lx, 0 and Ly, spheres fully inside), ``cylinder`` (axis along z through (0, 0),
        spheres fully inside radius D/2) or ``cube`` (filled as a periodic cell up to
        ``height``). The floor is ``z = 0``.
    rng : numpy.random.Generator
        Source of randomness (one integer is drawn from it to seed the compiled kernel); an int
        seed or None is passed through ``np.random.default_rng``.
    phi_init : float
        Solid-volume fraction of the insertion volume, in (0, 1); sets the height when ``height``
        is None. Ignored when ``height`` is given.
    height : float or None
        Height of the insertion volume, metres; None: ``sum(pi d^3 / 6) / (phi_init * A)`` with
        ``A`` the floor area of the container.
    max_attempts : int
        Random trial positions per sphere before insertion is declared failed.

    Returns
    -------
    pos : (n, 3) float
        Sphere centres, metres, in the order of ``diameters``. Every sphere lies fully inside
        ``0 <= z <= height`` and inside the container walls (not for the periodic directions).
    height : float
        Height of the insertion volume, metres; the solid fraction of the volume ``A * height`` is
        exactly ``phi_init`` when ``height`` was None.

    Method
    ------
    Spheres are inserted in order of decreasing size (ties in input order), each at uniformly
    random trial positions among those where it fits the container, until one overlaps no sphere
    placed so far (Widom 1966). Overlap search uses a multi-level linked-cell grid (Ogarko &
    Luding 2012): level ``L`` holds the spheres with radius in ``(r_max 2^{-L-1}, r_max 2^{-L}]``
    in cells at least twice its largest radius wide. Because a candidate is never larger than a
    placed sphere, any sphere it can touch on a level lies in the 27 cells around it, so each trial
    costs O(number of levels) and the whole insertion O(n) at fixed ``phi_init``. One Numba kernel
    (``cache=True``) does the work; its random stream is seeded from ``rng``, so the result is
    deterministic given ``rng``.

    RSA jams: equal spheres saturate at a solid fraction of about 0.384 (Torquato, Uche &
    Stillinger 2006), approached as ``t^{-1/3}`` in the number of trials, so with the default
    attempt cap equal spheres stop near 0.33; wide size distributions reach higher. Loose values
    (0.2-0.3) insert in milliseconds per thousand spheres and leave the densification to the DEM.

    Raises
    ------
    MeltcastError (a ValueError)
        A sphere finds no free place in ``max_attempts`` trials (the message names ``phi_init`` and
        suggests lowering it); ``phi_init`` outside (0, 1); spheres that cannot fit the container
        or the height; bad inputs.
    """
    d = np.asarray(diameters, dtype=float)
    if d.ndim != 1 or d.size == 0 or not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        raise MeltcastError("diameters must be a non-empty (n,) array of finite values > 0 (metres)")
    kind, lx, ly, area = _container(container)
    max_attempts = int(max_attempts)
    if max_attempts < 1:
        raise MeltcastError(f"max_attempts = {max_attempts} must be >= 1")
    n = d.size
    d_max = float(d.max())
    v_solid = float(np.sum(d**3)) * math.pi / 6.0
    if height is None:
        if not (math.isfinite(phi_init) and 0.0 < phi_init < 1.0):
            raise MeltcastError(f"phi_init = {phi_init!r} must lie in (0, 1); lower phi_init")
        height = v_solid / (phi_init * area)
        if height < d_max:
            raise MeltcastError(
                f"phi_init = {phi_init:g} gives an insertion height {height:.4g} m below the largest "
                f"diameter {d_max:.4g} m; lower phi_init or use a smaller container"
            )
    else:
        height = float(height)
        if not (math.isfinite(height) and height >= d_max):
            raise MeltcastError(f"height = {height!r} m must be >= the largest diameter {d_max:.4g} m")
    phi = v_solid / (area * height)
    if kind == "periodic" and (lx < d_max or ly < d_max):
        raise MeltcastError(
            f"periodic cell {lx:.4g} x {ly:.4g} m is narrower than the largest diameter {d_max:.4g} m"
        )
    if kind != "periodic" and (lx < d_max or ly < d_max):
        raise MeltcastError(
            f"{kind} of width {min(lx, ly):.4g} m cannot hold the largest diameter {d_max:.4g} m"
        )
    rng = np.random.default_rng(rng)
    seed = int(rng.integers(0, 2**31 - 1))

    order = np.argsort(-d, kind="stable")
    r_sorted = np.ascontiguousarray(0.5 * d[order])
    lev, cell_w, n_cell, offs, total = _build_grid(r_sorted, (lx, ly, height))
    pos_sorted = np.zeros((n, 3))
    n_placed = int(
        _rsa_kernel(r_sorted, lev, cell_w, n_cell, offs, total, _KIND_CODE[kind], lx, ly, height,
                    max_attempts, seed, pos_sorted)
    )
    if n_placed < n:
        raise MeltcastError(
            f"random insertion failed at phi_init = {phi:.4g}: sphere {n_placed + 1} of {n} "
            f"(d = {2.0 * r_sorted[n_placed]:.4g} m) found no free place in {max_attempts} attempts; "
            "lower phi_init (random insertion of equal spheres slows sharply above about 0.3 and jams at 0.38)"
        )
    pos = np.empty_like(pos_sorted)
    pos[order] = pos_sorted
    if kind == "cylinder":
        pos[:, :2] -= 0.5 * lx
    return pos, float(height)
