"""DEM cost against N (monodisperse) and at the true HMX size ratios (issue 12, item 3).

    python benchmarks/dem_scaling.py [--quick] [--sizes 2000,8000,18000,50000,200000] [--poly-n 10000,100000]
                                     [--steps 2000] [--min-psteps 1e8] [--repeats 2] [--threads 1]
                                     [--skip-mono] [--skip-poly]

(a) **Monodisperse scaling.** The peers' frictional pour scene (``../shared/peers``: d = 1 mm,
    E = 5 MPa, nu = 0.3, e = 0.5, mu = 0.5, rho = 1910 kg/m^3, dt = 0.2 Rayleigh times, a
    periodic cell sized for a settled bed 1.5 times as tall as wide) is poured once at
    N = 2,000 and settled to rest by the peers' rule; each N = 2,000 k^2 is that bed tiled k x k
    across a k times wider periodic cell, so every N has the same depth, contacts and list pairs
    per particle, and ``--steps`` timed steps of it (or more: at least ``--min-psteps``
    particle-steps, so that a small bed is timed for as long as a large one) measure the cost of
    N alone, ``--repeats`` times, up and down the sizes in turn, the fastest kept. Each N runs in
    its own process under ``/usr/bin/time -v``, whose "Maximum resident set size" gives the peak
    memory; the table shows it per particle, and the marginal memory per particle above the
    smallest N (what a particle costs, without the interpreter and the compiled kernels).
(b) **True size ratios.** Loose clouds (random sequential addition at phi = 0.3, in a periodic
    cell at least 2.3 largest diameters wide; the cloud at least two largest diameters tall) of
    - ``poly``: the HMX classes at their true sizes (S-3/S-2 = 7.5, S-2/S-1 = 5.5 in median
      diameter), blend G-5 (50:30:20 by mass), each class's PSD truncated at +-2.5 sigma and
      **S-1 cut below d = 24 um** (its volume median: the fine half of S-1 would multiply the
      particle count for 10 % of the solid volume; largest/smallest diameter about 52);
    - ``bi7.5``, ``bi42``: 1 mm spheres and fines 7.5 and 42 times smaller, 20 % of the solid
      volume fines (the peers' ``bi`` split of N);
    - ``mono``: 1 mm spheres, the same cloud,
    each at the same N. Measured: a neighbour-list build (best of a few) and ``--steps`` steps
    (list rebuilds included), per particle; the ratio to ``mono`` at the same N (goal: within
    1.5x). A cloud this loose has few contacts: the pair loop costs more in a packed bed, for
    mono and poly alike, while the list build is what the size ratio can make non-O(N).
    **Steps to settle**: the settling time of a measured pour (mono, N = 2,000, the peers' rest
    rule: kinetic energy below 1e-5 of sum(m g d) after at least 0.05 s) scaled by the
    free-fall time sqrt(2 H / g) of each cloud's height, over the scene's time step (set by its
    smallest sphere); with the mean cost per particle-step of that pour (times the scene's cost
    ratio to mono, where above 1) this gives a wall time on one thread.

Runs on the thread count given (default 1: the per-core figure). Writes
``benchmarks/results/dem_scaling.json`` (a part skipped with ``--skip-mono`` or ``--skip-poly``
keeps its rows from the file; each part records its date, code and settings in ``mono_run`` /
``poly_run``) and prints markdown tables. ``--quick`` is a smoke run (N = 2,000 and 8,000, few
steps), printed and not written. The full run (N up to 200,000) takes tens of minutes: run it
on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "dem_scaling.json"
D = 1e-3  # coarse (mono) diameter, m
D_MIN_UM = 24.0  # the fine-tail cut of the true-ratio scene: S-1's volume median
BLEND = "50:30:20"  # G-5, mass fractions S-3:S-2:S-1
FINES_VOL = 0.2  # bidisperse scenes: volume fraction of fines
BASE_N = 2000  # the settled mono bed that the scaling runs tile


def material():
    from meltcast.dem.engine import Material

    return Material(density=1910.0, youngs_modulus=5e6, poisson=0.3, restitution=0.5, friction=0.5)


def diameters(kind: str, n: int, rng) -> np.ndarray:
    """(n,) diameters, m, of a scene kind: ``mono``, ``biR`` (ratio R) or ``poly``."""
    if kind == "mono":
        return np.full(n, D)
    if kind.startswith("bi"):
        R = float(kind[2:])
        nc = max(1, int(round(n * (1 - FINES_VOL) / ((1 - FINES_VOL) + FINES_VOL * R**3))))
        return np.r_[np.full(nc, D), np.full(n - nc, D / R)]
    if kind == "poly":
        from meltcast.dem.insert import sample_diameters
        from meltcast.materials import Blend

        b = Blend.parse(BLEND)
        draw = sample_diameters(b.classes, b.volume_fractions, n, rng, span=2.5, d_min_um=D_MIN_UM)
        return np.asarray(draw.diameters, float)
    raise SystemExit(f"unknown scene kind {kind!r}")


def build_scene(kind: str, n: int, seed: int, phi_init: float, pour: bool):
    """A Simulation of a loose cloud. ``pour``: the peers' mono pour cell (a settled bed 1.5 times
    as tall as wide); otherwise a cell at least 2.3 largest diameters wide, the cloud at least two
    largest diameters tall. Returns ``(sim, cloud_height)``."""
    from meltcast.dem.engine import Container, Simulation
    from meltcast.dem.insert import insert_random

    rng = np.random.default_rng(seed)
    d = diameters(kind, n, rng)
    vol = float(np.sum(math.pi / 6 * d**3))
    dmax = float(d.max())
    if pour:  # the peers' auto_L: whole diameters, at least 8
        L = max(8.0, round((vol / (0.62 * 1.5)) ** (1 / 3) / dmax)) * dmax
    else:
        L = max((vol / (0.62 * 1.5)) ** (1 / 3), 2.3 * dmax)
    cont = Container("periodic", (L, L))
    H = max(vol / (L * L * phi_init), 2.0 * dmax)
    pos, _ = insert_random(d, cont, rng, height=H)
    return Simulation.from_spheres(pos, 0.5 * d, material(), cont, spatial_sort=True), H


def _timed_run(sim, steps: int) -> float:
    t = time.perf_counter()
    sim.run(steps)
    return time.perf_counter() - t


# --------------------------------------------------------------------------------------------
# workers (one process per measurement, so that peak RSS belongs to one N)
# --------------------------------------------------------------------------------------------
def settle_to_rest(sim) -> None:
    """Run until the peers' rest rule holds: translational KE below 1e-5 of sum(m g d), checked
    every 0.01 s, after at least 0.05 s (at most 1 s)."""
    check = max(1, int(round(0.01 / sim.dt)))
    potref = float(np.sum(sim.mass * 9.81 * D))
    while True:
        sim.run(check)
        ke = 0.5 * float(np.sum(sim.mass * np.sum(sim.vel**2, axis=1)))
        if (sim.time >= 0.05 and ke / potref < 1e-5) or sim.time >= 1.0:
            break


def worker_base(path: str, seed: int) -> dict:
    """Settle the peers' mono pour (N = 2,000) to rest by their rule and save the bed to ``path``."""
    sim, _ = build_scene("mono", BASE_N, seed, 0.25, pour=True)
    settle_to_rest(sim)
    L = float(sim.container.size[0])
    np.savez(path, pos=sim.pos, rad=sim.srad, L=L)
    return {"N": BASE_N, "steps": sim.steps, "t": sim.time, "L": L}


def worker_mono(n: int, steps: int, threads: int, base: str) -> dict:
    """``steps`` timed steps of the settled base bed tiled k x k across the periodic cell
    (N = 2,000 k^2): every N has the same bed depth, contacts and rebuild rate per particle, so
    the per-particle throughput compares like with like."""
    import numba

    from meltcast.dem.engine import Container, Simulation

    numba.set_num_threads(threads)
    z = np.load(base)
    k = int(round(math.sqrt(n / BASE_N)))
    if k * k * BASE_N != n:
        raise SystemExit(f"N = {n} is not 2,000 k^2 (the settled 2,000-sphere bed tiled k x k)")
    L = float(z["L"])
    shifts = np.array([(ix * L, iy * L, 0.0) for ix in range(k) for iy in range(k)])
    pos = (z["pos"][None, :, :] + shifts[:, None, :]).reshape(-1, 3)
    rad = np.tile(z["rad"], k * k)
    sim = Simulation.from_spheres(pos, rad, material(), Container("periodic", (k * L, k * L)), spatial_sort=True)
    sim.run(200)  # contacts found again (their springs start at zero), kernels loaded: untimed
    r0 = sim.rebuilds
    wall = _timed_run(sim, steps)
    start, nbr, hist, _ = sim._nl
    return {"N": n, "tiles": k * k, "threads": threads, "steps": steps, "wall_s": wall,
            "psteps_per_s": n * steps / wall, "psteps_per_s_per_thread": n * steps / wall / threads,
            "rebuilds": sim.rebuilds - r0, "list_pairs_per_particle": nbr.size / n,
            "touching_per_particle": 2.0 * int(np.count_nonzero(np.any(hist != 0, axis=1))) / n}


def worker_scene(kind: str, n: int, steps: int, threads: int, seed: int) -> dict:
    import numba

    from meltcast.dem import kernels as K

    numba.set_num_threads(threads)
    t0 = time.perf_counter()
    sim, H = build_scene(kind, n, seed, 0.3, pour=False)
    t_setup = time.perf_counter() - t0
    start, nbr, hist, _ = sim._nl
    best = math.inf
    for _ in range(3 if n > 20000 else 5):
        t = time.perf_counter()
        K.build_neighbours(sim.spos, sim.srad, sim.sbody, sim.params, start, nbr, hist)
        best = min(best, time.perf_counter() - t)
    sim.run(10)
    r0 = sim.rebuilds
    wall = _timed_run(sim, steps)
    d = 2.0 * sim.srad
    return {"kind": kind, "N": n, "threads": threads, "steps": steps, "wall_s": wall, "setup_s": t_setup,
            "s_per_particle_step": wall / (n * steps), "build_s": best, "build_s_per_particle": best / n,
            "rebuilds": sim.rebuilds - r0, "list_pairs_per_particle": sim._nl[1].size / n,
            "d_min_um": 1e6 * float(d.min()), "d_max_um": 1e6 * float(d.max()),
            "size_ratio": float(d.max() / d.min()), "dt_s": sim.dt, "cloud_height_m": H,
            "cell_m": float(sim.params.lx)}


def worker_settle(seed: int) -> dict:
    """Settling time of the mono pour (N = 2,000) by the peers' rest rule."""
    import numba

    numba.set_num_threads(1)
    sim, H = build_scene("mono", 2000, seed, 0.25, pour=True)
    settle_to_rest(sim)
    return {"t_settle_s": sim.time, "steps": sim.steps, "dt_s": sim.dt, "cloud_height_m": H,
            "s_per_particle_step": sim.wall_s / (sim.steps * 2000)}


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------
def _spawn(args: list[str]) -> dict:
    """Run this script as a worker, under ``/usr/bin/time -v`` where it exists; its result with
    ``peak_rss_kb``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", *args]
    timer = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)
    if timer:
        cmd = [timer, "-v", *cmd]
    p = subprocess.run(cmd, capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        raise SystemExit(f"worker {' '.join(args)} failed:\n{p.stderr[-2000:]}")
    out = json.loads(line[-1][len("RESULT "):])
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    out["peak_rss_kb"] = int(m.group(1)) if m else None
    return out


def run_mono(sizes, steps, threads, seed, min_psteps=0.0, repeats=1):
    """One process per N and repeat; each N runs ``steps`` steps or enough for ``min_psteps``
    particle-steps, whichever is more. The repeats go up and down the sizes in turn (a drift of
    the machine then reaches small and large N alike), and each N keeps its fastest repeat."""
    import tempfile

    runs = {n: [] for n in sizes}
    with tempfile.TemporaryDirectory() as tmp:
        base = str(Path(tmp) / "bed.npz")
        b = _spawn(["base", base, str(seed)])  # also compiles / caches the kernels outside the runs
        print(f"  settled base bed: {b['N']} spheres, {b['steps']} steps, t = {b['t']:.3f} s", flush=True)
        for rep in range(repeats):
            for n in (sizes if rep % 2 == 0 else sizes[::-1]):
                k = max(steps, math.ceil(min_psteps / n))
                r = _spawn(["mono", str(n), str(k), str(threads), base])
                runs[n].append(r)
                print(f"  mono N={n}: {r['psteps_per_s_per_thread']:.3g} particle-steps/s/thread "
                      f"({k} steps), peak RSS {r['peak_rss_kb']} kB", flush=True)
    rows = []
    for n in sizes:
        r = dict(max(runs[n], key=lambda x: x["psteps_per_s_per_thread"]))
        r["psteps_per_s_per_thread_repeats"] = [x["psteps_per_s_per_thread"] for x in runs[n]]
        rows.append(r)
    ref = rows[0]
    for r in rows:
        r["throughput_vs_smallest"] = r["psteps_per_s_per_thread"] / ref["psteps_per_s_per_thread"]
        if r["peak_rss_kb"] is not None:
            r["rss_bytes_per_particle"] = 1024.0 * r["peak_rss_kb"] / r["N"]
            if r is not ref and ref["peak_rss_kb"] is not None:
                r["marginal_rss_bytes_per_particle"] = 1024.0 * (r["peak_rss_kb"] - ref["peak_rss_kb"]) / (r["N"] - ref["N"])
    return rows


def run_poly(sizes, steps, threads, seed, kinds=("mono", "poly", "bi7.5", "bi42")):
    settle = _spawn(["settle", str(seed)])
    print(f"  mono pour N=2000 settles in {settle['t_settle_s']:.3f} s ({settle['steps']} steps)", flush=True)
    rows = []
    for n in sizes:
        mono = None
        for kind in kinds:
            r = _spawn(["scene", kind, str(n), str(steps), str(threads), str(seed)])
            if kind == "mono":
                mono = r
            r["cost_vs_mono"] = r["s_per_particle_step"] / mono["s_per_particle_step"]
            r["build_vs_mono"] = r["build_s_per_particle"] / mono["build_s_per_particle"]
            # free-fall scaling of the measured settling time to this cloud's height
            t_settle = settle["t_settle_s"] * math.sqrt(r["cloud_height_m"] / settle["cloud_height_m"])
            r["t_settle_est_s"] = t_settle
            r["steps_to_settle_est"] = int(round(t_settle / r["dt_s"]))
            # at the mono pour's mean cost (loose and packed phases) times this scene's ratio to
            # mono in the cloud, where that is above 1
            r["wall_to_settle_est_s"] = (r["steps_to_settle_est"] * n * settle["s_per_particle_step"]
                                         * max(1.0, r["cost_vs_mono"]))
            rows.append(r)
            print(f"  {kind} N={n}: {1e9 * r['s_per_particle_step']:.0f} ns/particle-step "
                  f"({r['cost_vs_mono']:.2f}x mono), build {1e9 * r['build_s_per_particle']:.0f} ns/particle "
                  f"({r['build_vs_mono']:.2f}x mono)", flush=True)
    return {"settle_reference": settle, "rows": rows}


def print_tables(res):
    if res.get("mono"):
        print("\n| N | particle-steps/s per thread | vs smallest N | list pairs / particle | rebuilds "
              "| peak RSS [MB] | RSS / particle [B] | marginal RSS / particle [B] |")
        print("|---|---|---|---|---|---|---|---|")
        for r in res["mono"]:
            rss = r.get("peak_rss_kb")
            print(f"| {r['N']} | {r['psteps_per_s_per_thread']:.3g} | {r['throughput_vs_smallest']:.2f} "
                  f"| {r['list_pairs_per_particle']:.2f} | {r['rebuilds']} | {rss / 1024 if rss else float('nan'):.0f} "
                  f"| {r.get('rss_bytes_per_particle', float('nan')):.0f} "
                  f"| {r.get('marginal_rss_bytes_per_particle', float('nan')):.0f} |")
    if res.get("poly"):
        print("\n| scene | N | d max/min | ns / particle-step | vs mono | list build ns / particle | vs mono "
              "| dt [s] | steps to settle (est.) | wall to settle (est.) [h] |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in res["poly"]["rows"]:
            print(f"| {r['kind']} | {r['N']} | {r['size_ratio']:.1f} | {1e9 * r['s_per_particle_step']:.0f} "
                  f"| {r['cost_vs_mono']:.2f} | {1e9 * r['build_s_per_particle']:.0f} | {r['build_vs_mono']:.2f} "
                  f"| {r['dt_s']:.3g} | {r['steps_to_settle_est']:.3g} | {r['wall_to_settle_est_s'] / 3600:.2g} |")


def main():
    from meltcast.hugepages import reexec

    # huge pages for the DEM arrays, as the meltcast commands have (MELTCAST_HUGEPAGES=0: without)
    reexec(sys.argv[1:], script=__file__)
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        what, args = sys.argv[2], sys.argv[3:]
        if what == "mono":
            out = worker_mono(int(args[0]), int(args[1]), int(args[2]), args[3])
        elif what == "base":
            out = worker_base(args[0], int(args[1]))
        elif what == "scene":
            out = worker_scene(args[0], *map(int, args[1:]))
        else:
            out = worker_settle(int(args[0]))
        print("RESULT " + json.dumps(out), flush=True)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: mono N = 2,000 and 8,000, poly 10,000, few steps; printed, not written")
    ap.add_argument("--sizes", default="2000,8000,18000,50000,200000",
                    help="monodisperse N, each 2,000 k^2 (the settled bed tiled k x k; comma-separated)")
    ap.add_argument("--poly-n", default="10000,100000", help="N of the true-size-ratio scenes")
    ap.add_argument("--steps", type=int, default=2000, help="timed steps per run (at least)")
    ap.add_argument("--min-psteps", type=float, default=1e8,
                    help="mono: timed particle-steps per run at least (small N run more steps)")
    ap.add_argument("--repeats", type=int, default=2, help="mono: runs per N, up and down the sizes; the fastest kept")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-mono", action="store_true")
    ap.add_argument("--skip-poly", action="store_true")
    a = ap.parse_args()
    sizes = [int(x) for x in a.sizes.split(",")]
    poly_n = [int(x) for x in a.poly_n.split(",")]
    steps = a.steps
    if a.quick:
        sizes, poly_n, steps = [2000, 8000], [10000], 200
    import datetime

    from meltcast._version import code_version

    # a part not rerun (--skip-mono, --skip-poly) keeps its rows from the saved file; each part
    # records when, by which code and with which settings it ran
    res = json.loads(OUT.read_text()) if OUT.exists() else {}
    res.update(machine={"cpus": os.cpu_count(), "python": sys.version.split()[0]}, d_min_um_poly=D_MIN_UM,
               blend_poly=BLEND)
    run = {"date": datetime.date.today().isoformat(), "code_version": code_version(), "threads": a.threads,
           "steps": steps, "seed": a.seed, "quick": a.quick, "min_psteps": a.min_psteps, "repeats": a.repeats}
    if not a.skip_mono:
        print("monodisperse scaling", flush=True)
        res["mono"] = run_mono(sizes, steps, a.threads, a.seed, 0.0 if a.quick else a.min_psteps,
                               1 if a.quick else a.repeats)
        res["mono_run"] = run
    if not a.skip_poly:
        print("true size ratios", flush=True)
        res["poly"] = run_poly(poly_n, steps, a.threads, a.seed)
        res["poly_run"] = run
    print_tables(res)
    if a.quick:  # a smoke run's figures are not kept
        return
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2))
    print(f"\nwritten {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
