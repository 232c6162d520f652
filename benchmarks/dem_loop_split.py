"""Where the contact loop's time goes, by taking pieces out of it (settled mono bed, 1 thread).

    python benchmarks/dem_loop_split.py [N] [--reps 15]

``benchmarks/dem_profile.py`` times whole kernels; this splits :func:`meltcast.dem.kernels.
compute_forces` itself. It settles the peers' mono scene once (cached in a temporary folder),
then times the shipped loop beside variants compiled from its own source with one piece
removed, alternated call batch by call batch (the minimum of ``--reps`` batches of 100 calls):

``reactions only``  pass 1 skipped (every row empty): pass 2 (reverse gather of the reactions
                    and the wall contacts) and the call's fixed cost;
``distances only``  pass 1 stops at the contact test (a touching pair adds its ``r2`` to a sum
                    and goes on): the list sweep, minimum images and the apart branch;
``no spring rescale`` the tangential spring keeps its length unchanged when rotated into the
                    tangent plane (the one division and square root of the spring update);
``branchy image``   the contact loop's minimum image in its former form (``if periodic: if dx >
                    L/2: dx -= L ...``, before 2026-12-21) instead of the branch-free one;
``rows by index``   the shipped loop on the same list with every row in partner-index order
                    instead of the shipped gap order (touching pairs first): what the gap order
                    saves on the contact test's branch.

The variants are for timing only (their forces are wrong, but for the last, which sums the same
forces in another order). Nothing here is
shipped; it tells which part of the loop a change would have to take down.
"""

from __future__ import annotations

import importlib.util
import math
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent / "shared" / "peers"))
KERNELS = ROOT / "src" / "meltcast" / "dem" / "kernels.py"
TMP = Path(tempfile.gettempdir()) / "meltcast_loop_split"

#: (name, [(old, new), ...]) source substitutions of each variant
VARIANTS = [
    ("reactions only", [("        worst = 0.0\n        for q in range(start[i], start[i + 1]):\n",
                         "        worst = 0.0\n        for q in range(start[i], start[i]):\n")]),
    ("distances only", [("            dist = math.sqrt(r2)\n            if dist <= 0.0:",
                         "            fxi += r2\n            continue\n            dist = math.sqrt(r2)\n            if dist <= 0.0:")]),
    ("no spring rescale", [("        sc = math.sqrt(old2 / new2)", "        sc = 1.0")]),
    ("branchy image", [("            dx = _min_image(xi - spos[j, 0], w0, iw0)\n"
                        "            dy = _min_image(yi - spos[j, 1], w1, iw1)\n"
                        "            dz = _min_image(zi - spos[j, 2], w2, iw2)",
                        "            dx = _branchy_image(xi - spos[j, 0], p.lx, p.per_x)\n"
                        "            dy = _branchy_image(yi - spos[j, 1], p.ly, p.per_y)\n"
                        "            dz = _branchy_image(zi - spos[j, 2], p.lz, p.per_z)"),
                       ("\n@njit(cache=True)\ndef force_work(",
                        "\n@njit(cache=True, inline=\"always\")\ndef _branchy_image(dx, L, per):\n"
                        "    if per != 0.0:\n        h = 0.5 * L\n        if dx > h:\n            dx -= L\n"
                        "            if dx > h:\n                dx -= L * math.floor(dx / L + 0.5)\n"
                        "        elif dx < -h:\n            dx += L\n            if dx < -h:\n"
                        "                dx -= L * math.floor(dx / L + 0.5)\n    return dx\n\n\n"
                        "@njit(cache=True)\ndef force_work(")]),
]


def _variant(name: str, subs) -> object:
    src = KERNELS.read_text()
    for old, new in subs:
        if old not in src:
            raise SystemExit(f"dem_loop_split.py: the loop changed; variant {name!r} no longer applies")
        src = src.replace(old, new)
    TMP.mkdir(exist_ok=True)
    f = TMP / f"kvar_{abs(hash(name)) % 10**8}.py"
    f.write_text(src)
    spec = importlib.util.spec_from_file_location(f.stem, f)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _bed(N: int) -> dict:
    f = TMP / f"bed{N}.pkl"
    if f.exists():
        return pickle.loads(f.read_bytes())
    import common

    from meltcast.dem.engine import Container, Material, Simulation

    d = 1e-3
    Vs = N * math.pi / 6 * d**3
    L = common.auto_L(Vs, d)
    H = Vs / (0.25 * L * L) + d
    pos, rad = common.make_spheres(N, 0, d, 1.0, L, H, 1)
    sim = Simulation.from_spheres(pos, rad, Material(density=1910.0), Container("periodic", (L, L)))
    sim.run(int(0.3 / sim.dt))  # settled, as dem_profile.py
    start, nbr, hist, _ = sim._nl
    st = dict(spos=sim.spos, sarm=sim.sarm, srad=sim.srad, sbody=sim.sbody, sadh=sim.sadh, vel=sim.vel,
              omega=sim.omega, mass=sim.mass, start=start, nbr=nbr, hist=hist, walls=sim.walls, whist=sim.whist,
              params=sim.params, t=sim.t)
    TMP.mkdir(exist_ok=True)
    f.write_bytes(pickle.dumps(st))
    return st


def _rows_by_index(st: dict):
    """The list with every row in partner-index order (springs moved along), and the share of
    pairs in contact."""
    start, nbr, hist, spos, srad, p = st["start"], st["nbr"], st["hist"], st["spos"], st["srad"], st["params"]
    L = np.array([p.lx, p.ly, p.lz])
    per = np.array([p.per_x, p.per_y, p.per_z])
    owner = np.repeat(np.arange(srad.size), np.diff(start))
    dx = spos[owner] - spos[nbr]
    dx -= per * L * np.round(dx / L)
    gap = np.sqrt((dx**2).sum(1)) - (srad[owner] + srad[nbr])
    nbr2, hist2 = nbr.copy(), hist.copy()
    for i in range(srad.size):
        a, b = start[i], start[i + 1]
        o = np.argsort(nbr[a:b], kind="stable")
        nbr2[a:b] = nbr[a:b][o]
        hist2[a:b] = hist[a:b][o]
    return nbr2, hist2, float((gap < 0).mean())


def main() -> int:
    from meltcast.dem import kernels as K

    numba.set_num_threads(1)
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    N = int(args[0]) if args else 2000
    reps = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 15
    st = _bed(N)
    nbr2, hist2, touching = _rows_by_index(st)

    def caller(mod, nbr, hist):
        work = mod.force_work(st["start"], nbr)
        F, T, info = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros(3)
        hist, whist = hist.copy(), st["whist"].copy()

        def f():
            mod.compute_forces(st["spos"], st["sarm"], st["srad"], st["sbody"], st["sadh"], st["vel"], st["omega"],
                               st["mass"], st["start"], nbr, hist, work, st["walls"], whist, st["params"], st["t"],
                               F, T, info)
        return f

    calls = {"shipped loop": caller(K, st["nbr"], st["hist"])}
    for name, subs in VARIANTS:
        calls[name] = caller(_variant(name, subs), st["nbr"], st["hist"].copy())
    calls["rows by index"] = caller(K, nbr2, hist2)
    for f in calls.values():
        f()  # compile / warm
    times = {k: [] for k in calls}
    for _ in range(reps):
        for k, f in calls.items():
            t = time.perf_counter()
            for _ in range(100):
                f()
            times[k].append((time.perf_counter() - t) / 100)
    npairs = st["nbr"].size
    base = min(times["shipped loop"])
    print(f"N = {N}, {npairs} list pairs, {touching:.0%} touching; minimum of {reps} x 100 calls, 1 thread")
    print("| variant | us per call | of the shipped loop |\n|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {1e6 * min(v):.1f} | {min(v) / base:.2f} |")
    r, dist = min(times["reactions only"]), min(times["distances only"])
    print(f"split: reactions + walls + call {r / base:.0%}, list sweep and contact test {(dist - r) / base:.0%} "
          f"({1e9 * (dist - r) / npairs:.1f} ns a list pair), contact law and stores {(base - dist) / base:.0%} "
          f"({1e9 * (base - dist) / (touching * npairs):.1f} ns a touching pair)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
