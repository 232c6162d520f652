"""DEM throughput of meltcast beside LIGGGHTS and YADE on the peers' own settling scenes.

    python benchmarks/dem_throughput.py [--scenes mono2000,mono10000,bi10000,clump2000] [--no-peers] [--yade-full]
                                        [--repeats K]

For each scene the initial cloud comes from the peers' shared generator
(``../shared/peers/common.py``: same seed, same positions as the LIGGGHTS and YADE runs), the
material and stop rule are theirs (E = 5 MPa, nu = 0.3, e = 0.5, mu = 0.5, rho = 1910, dt = 0.2
Rayleigh times, stop when translational KE / sum(m g d) < 1e-5 after t >= 0.05 s, checked every
0.01 s), and phi is measured by their Monte-Carlo core estimator as well as by ours (exact).
meltcast runs on 1 thread (the per-core comparison) and on all threads. Peers run where their
executables are installed (``apt-get install yade liggghts``), one job at a time, in the same
invocation, so the ratios compare like with like on this machine. YADE at N = 10,000 takes
about 11 minutes for a full settle; it runs only with ``--yade-full`` (otherwise it is reported
from its N = 2,000 run alone).

``--repeats K`` runs each scene K rounds, meltcast and LIGGGHTS in turn, and prints the per-core
ratio of each round and their median: on this shared host the speed drifts by 10-40 % between
runs minutes apart, more than a code change, so one round's ratio is one sample.

Writes ``benchmarks/results/dem_throughput.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PEERS = Path(os.environ.get("PEERS_DIR", ROOT.parent / "shared" / "peers"))
sys.path.insert(0, str(PEERS))

#: The peers' scenes (``../shared/peers/README.md``); ``bi10000`` is their ``SCENE=bi N=10000 L=0.006``:
#: size ratio 4, 20 % of the solid volume fines (588 coarse + 9412 fine spheres), 6 mm periodic box.
SCENES = {"mono2000": dict(N=2000), "mono10000": dict(N=10000), "bi10000": dict(N=10000, bi=True, L=0.006),
          "clump2000": dict(N=2000, clump="rod3")}


def _union_inertia(offs, rads, n=400_000, seed=0):
    """Volume and principal inertia per unit density (m^3, m^5) of a union of spheres by Monte
    Carlo, as YADE's grid integration does for clumps; the rod's axes are already principal."""
    rng = np.random.default_rng(seed)
    lo = (offs - rads[:, None]).min(0)
    hi = (offs + rads[:, None]).max(0)
    pts = lo + (hi - lo) * rng.random((n, 3))
    inside = np.zeros(n, bool)
    for o, r in zip(offs, rads):
        inside |= ((pts - o) ** 2).sum(1) < r * r
    box = float(np.prod(hi - lo))
    q = pts[inside]
    vol = box * inside.mean()
    w = vol / len(q)
    inertia = [w * float(np.sum(q[:, (a + 1) % 3] ** 2 + q[:, (a + 2) % 3] ** 2)) for a in range(3)]
    return vol, tuple(inertia)


def meltcast_run(N, threads, seed=1, clump=None, bi=False, L=None):
    import common  # the peers' generator and measurement

    import numba

    from meltcast.dem.engine import BodyShape, Container, Material, Simulation
    from meltcast.dem.measure import measure_packing

    numba.set_num_threads(threads)
    P = common.params()
    d, rho = P["d"], 1910.0
    mat = Material(density=rho, youngs_modulus=P["E"], poisson=P["nu"], restitution=P["e"], friction=P["mu"])
    if clump is None:
        if bi:  # the peers' split of N into coarse and fines (liggghts_settle.py)
            fv, R = P["fines_vol"], P["ratio"]
            Nc = int(round(N * (1 - fv) / ((1 - fv) + fv * R**3)))
            Nf = N - Nc
        else:
            Nc, Nf, R = N, 0, 1.0
        Vs = Nc * math.pi / 6 * d**3 + Nf * math.pi / 6 * (d / R) ** 3
        L = L or common.auto_L(Vs, d)
        H = Vs / (P["phi_init"] * L * L) + d
        pos, rad = common.make_spheres(Nc, Nf, d, R, L, H, seed)

        def build():
            return Simulation.from_spheres(pos, rad, mat, cont, dt_fraction=P["dt_frac"], spatial_sort=True)
    else:
        offs, rads = common.clump_template(clump, d)
        vol, inertia = _union_inertia(offs, rads)
        Vs = N * vol
        L = common.auto_L(Vs, d)
        H = Vs / (P["phi_init"] * L * L) + d
        cen, quat, _, _ = common.make_clumps(N, offs, rads, L, H, seed)
        shapes = [BodyShape(offs, rads, vol, inertia)] * N

        def build():
            return Simulation.from_bodies(cen, quat, shapes, mat, cont, dt_fraction=P["dt_frac"], spatial_sort=True)
    cont = Container("periodic", (L, L))
    sim = build()
    sim.run(10)  # compile / load the cached kernels outside the timing
    sim = build()
    check = max(1, int(round(P["check_dt"] / sim.dt)))
    potref = float(np.sum(sim.mass * 9.81 * d))
    while True:
        sim.run(check)
        ke = 0.5 * float(np.sum(sim.mass * np.sum(sim.vel**2, axis=1)))
        if (sim.time >= P["t_min"] and ke / potref < P["ke_ratio"]) or sim.time >= P["t_max"]:
            break
    phi_mc = common.core_phi(sim.spos, sim.srad, L, d)[0]
    # our exact measure counts spheres, not unions: only for sphere scenes
    phi_exact = measure_packing(sim.pos, sim.srad, cont).phi_core if clump is None else None
    ns = sim.srad.size
    return {"peer": "meltcast", "scene": "clump" if clump else ("bi" if bi else "mono"), "threads": threads, "N": N,
            "n_spheres": ns, "steps": sim.steps, "dt": sim.dt, "wall_s": sim.wall_s,
            "psteps_per_s": N * sim.steps / sim.wall_s, "ssteps_per_s": ns * sim.steps / sim.wall_s,
            "phi": phi_mc, "phi_exact": phi_exact, "rebuilds": sim.rebuilds}


def peer_run(kind, N, extra=None, clump=None, bi=False, L=None):
    scene = dict(SCENE="clump", CLUMP=clump) if clump else dict(SCENE="bi" if bi else "mono")
    if L:
        scene["L"] = str(L)
    env = dict(os.environ, N=str(N), MU="0.5", PEERS_DIR=str(PEERS), **scene, **(extra or {}))
    if kind == "yade":  # YADE is Debian's Python: keep this script's virtual environment out of it
        venv = env.pop("VIRTUAL_ENV", None)
        env.pop("PYTHONPATH", None)
        if venv:
            env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if not p.startswith(venv))
    if kind == "liggghts":
        cmd = [sys.executable if shutil.which("python3") is None else "python3", str(PEERS / "liggghts_settle.py")]
    else:
        cmd = ["yade", "-n", "-x", "-j1", str(PEERS / "yade_settle.py")]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("peer=")]
    if p.returncode != 0 or not line:
        return {"peer": kind, "N": N, "error": (p.stderr or p.stdout)[-300:]}
    kv = dict(t.split("=", 1) for t in line[-1].split())
    return {"peer": kind, "scene": "clump" if clump else ("bi" if bi else "mono"), "threads": 1, "N": N,
            "n_spheres": int(kv["n_spheres"]), "steps": int(kv["steps"]), "dt": float(kv["dt"]),
            "wall_s": float(kv["wall_s"]), "psteps_per_s": float(kv["psteps_per_s"]),
            "ssteps_per_s": float(kv["ssteps_per_s"]),
            "phi": float(kv["phi"]), **({"max_steps": extra["MAX_STEPS"]} if extra and "MAX_STEPS" in extra else {})}


def main():
    from meltcast.hugepages import reexec

    # huge pages for the DEM arrays, as the meltcast commands have (MELTCAST_HUGEPAGES=0: without)
    reexec(sys.argv[1:], script=__file__)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="mono2000,mono10000,bi10000,clump2000")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--yade-full", action="store_true")
    ap.add_argument("--repeats", type=int, default=1,
                    help="rounds per scene (meltcast's runs and LIGGGHTS's in turn); the per-core ratio is "
                         "taken within each round and its median reported (YADE runs in the first only)")
    a = ap.parse_args()
    if a.repeats < 1:
        raise SystemExit(f"dem_throughput.py: --repeats {a.repeats}: must be 1 or more")
    import numba

    out = ROOT / "benchmarks" / "results" / "dem_throughput.json"
    names = a.scenes.split(",")
    rows = []
    for name in names:
        sc = SCENES[name]
        N, kw = sc["N"], {k: sc[k] for k in ("clump", "bi", "L") if k in sc}
        for rnd in range(a.repeats):
            for th in sorted({1, numba.config.NUMBA_NUM_THREADS}):
                rows.append(dict(meltcast_run(N, th, **kw), name=name, round=rnd))
                print(rows[-1], flush=True)
            if not a.no_peers:
                if shutil.which("liggghts"):
                    rows.append(dict(peer_run("liggghts", N, **kw), name=name, round=rnd))
                    print(rows[-1], flush=True)
                if shutil.which("yade") and (N <= 2000 or a.yade_full) and rnd == 0:
                    rows.append(dict(peer_run("yade", N, **kw), name=name, round=rnd))
                    print(rows[-1], flush=True)
    # keep the rows of scenes not rerun this time
    old = json.loads(out.read_text()) if out.exists() else []
    for r in old:
        r.setdefault("name", f"mono{r['N']}")
        r.setdefault("round", 0)
    rows = [r for r in old if r["name"] not in names] + rows
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    print("\n| scene | code | threads | spheres | steps | wall [s] | body-steps/s | sphere-steps/s "
          "| phi core (peer MC) | ratio to meltcast 1 thread (sphere-steps) | per core vs LIGGGHTS | phi - LIGGGHTS |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['name']} | {r['peer']} | - | - | - | - | failed | - | - | - |")
            continue
        ref = _match(rows, r, "meltcast", threads=1)
        ss = r.get("ssteps_per_s", r["psteps_per_s"])
        ss_ref = ref.get("ssteps_per_s", ref["psteps_per_s"])
        lig = _match(rows, r, "liggghts")
        vs = dphi = "-"
        if lig is not None:
            per_core = ss / r["threads"] / lig.get("ssteps_per_s", lig["psteps_per_s"])
            vs, dphi = f"{per_core:.2f}", f"{r['phi'] - lig['phi']:+.4f}"
        print(f"| {r['name']} | {r['peer']} | {r['threads']} | {r.get('n_spheres', r['N'])} | {r['steps']} | "
              f"{r['wall_s']:.1f} | {r['psteps_per_s']:.3g} | {ss:.3g} | {r['phi']:.4f} | {ss / ss_ref:.2f} | {vs} | {dphi} |")
    _summary(rows)


def _match(rows, r, peer, threads=None):
    """The row of ``peer`` in ``r``'s scene and round (the same round first, else any), or None."""
    ok = [x for x in rows if x["peer"] == peer and x["name"] == r["name"] and "error" not in x
          and (threads is None or x["threads"] == threads)]
    same = [x for x in ok if x.get("round", 0) == r.get("round", 0)]
    return (same or ok or [None])[0]


def _summary(rows):
    """Per scene: meltcast's one thread over LIGGGHTS's rank, round by round, and the median (the
    host's speed drifts by more than a code change between runs minutes apart; a ratio within one
    round, the two runs back to back, is what compares)."""
    names = list(dict.fromkeys(r["name"] for r in rows))
    print("\n| scene | per core vs LIGGGHTS, round by round | median | 2 threads over 1, round by round |")
    print("|---|---|---|---|")
    for name in names:
        mine = [r for r in rows if r["name"] == name and r["peer"] == "meltcast" and r["threads"] == 1
                and "error" not in r]
        per, two = [], []
        for r in mine:
            lig = _match(rows, r, "liggghts")
            if lig is not None and lig.get("round", 0) == r.get("round", 0):
                per.append(r["ssteps_per_s"] / lig["ssteps_per_s"])
            t2 = [x for x in rows if x["name"] == name and x["peer"] == "meltcast" and x["threads"] > 1
                  and x.get("round", 0) == r.get("round", 0) and "error" not in x]
            if t2:
                two.append(t2[0]["ssteps_per_s"] / r["ssteps_per_s"])
        med = f"{float(np.median(per)):.2f}" if per else "-"
        print(f"| {name} | {', '.join(f'{x:.2f}' for x in per) or '-'} | {med} | {', '.join(f'{x:.2f}' for x in two) or '-'} |")


if __name__ == "__main__":
    main()
