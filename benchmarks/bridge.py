"""The scale bridge on evidence: the DEM response it is built on, what it predicts for the nine
reference blends, leave-one-out against the measurements, and a binary DEM check at the true
S-3/S-2 size ratio.

    python benchmarks/bridge.py binary --coarse 0.7 --n-coarse 120   # one binary DEM run (minutes; --checkpoint F resumable)
    python benchmarks/bridge.py report                               # numbers + chart
    python benchmarks/bridge.py ceiling                              # what shapes the bridge can make
    python benchmarks/bridge.py sensitivity                          # four more mechanisms against LOO
    python benchmarks/bridge.py binaries                             # the CPM fitted to the binary DEM
    python benchmarks/bridge.py ladder [--levels 0.25,0.4,0.45]       # DEM on the G-1/G-5/G-9 line vs c
    python benchmarks/bridge.py spread-base                          # log10 or ln spreads: the evidence

``report`` reads the shipped calibration runs (``surrogate/hmx_calibration_runs.jsonl``, made by
``meltcast calibrate``) and the binary runs (``benchmarks/results/bridge_binary.jsonl``); writes
``benchmarks/results/bridge.json`` and ``docs/figures/dem_bridge.png``:

(a) the DEM's monosized packing against Bond number at three frictions (the runs, and the
    emulator the bridge uses), at the calibration's 50 MPa contact and at the default 5 MPa;
(b) the nine reference blends: the plain CPM (phi_mono assumed per class), the bridge at the
    posterior mean parameters (the DEM-decided shape, no discrepancy term), the calibrated
    prediction (+- std) and the three measurements;
(c) leave-one-out error over the three measured blends against the compaction index K;
(d) binary S-3/S-2 spheres at the true ratio 7.5: DEM pours against the CPM with the DEM's
    monosized packing (the check of the CPM's interaction functions at a true ratio).

``ceiling`` asks which shapes the bridge can make at all. G-1, G-5 and G-9 lie on one line of the
simplex, evenly spaced, so two numbers describe any model's shape there: the curvature
``Phi(G-5) - (Phi(G-1) + Phi(G-9))/2`` (how sharp the peak at 20 % fines is) and the slope
``Phi(G-9) - Phi(G-1)``. A smooth discrepancy term learnt from two of the three cannot add
curvature that the physics lacks, so the leave-one-out error of G-5 is about the curvature
missing. It maps both over every surface energy and friction of the prior, for compaction indices
4.1-20 and both readings of the paper's spreads (log10, ln), writes
``benchmarks/results/bridge_ceiling.json`` and ``docs/figures/dem_bridge_ceiling.png``.

``ladder`` asks the DEM itself, with the size ratios less compressed (design (b) of issue 14):
the three measured blends packed at size exponents ``c`` of 0.25-0.45 (ratios S-3/S-1 of 42^c;
the fines would percolate through the coarse windows from c ~ 0.5, which needs some 22,000
spheres a run to keep ~40 coarse ones in G-9; at 50 MPa that scene failed the overlap guard,
see docs/validation.md: ``--youngs-modulus`` runs a stiffer contact as its own fidelity,
``--blends`` a subset, ``--checkpoint-dir`` keeps each run resumable), spheres, no adhesion, the
campaign's pour with a 50 MPa contact in a periodic box 3 coarse diameters wide (at 5 MPa a coarse sphere landing on fines sinks past the
overlap guard at c = 0.4; the calibration design's stiffness, under which the packing moved by
less than 0.011). Each level has enough spheres for 50-200 coarse ones (:data:`LADDER_N`). Rows go to
``benchmarks/results/bridge_ladder.csv`` (a campaign dataset: resumable, crash-safe); the
report compares the DEM's curvature and slope along the line with the CPM's at the same
compressed sizes.

``spread-base`` asks which reading of the paper's lognormal spreads the measurements support.
science.md leaves the base of sigma open (log10: S-1 spans about two decades; ln: about one).
The shipped bridge (its DEM response, interaction, K and prior) is calibrated under each reading.
Each reading's log evidence (:meth:`BridgeCalibration.log_evidence`) and LOO are reported, also at
equal discrepancy amplitudes. Bayesian model averaging over the two readings is reported with
its leave-one-out: each measured blend predicted from the other two, with the weights refitted
on those two. The prior on the reading comes in two versions: even odds, and 1:3 against ln
(the paper's mu values read as log10 are near its d50 values, as ln they are an order of
magnitude off). Writes ``benchmarks/results/bridge_spread_base.json`` and
``docs/figures/dem_bridge_spread_base.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
FIGS = ROOT / "docs" / "figures"
BINARY = RES / "bridge_binary.jsonl"
MEASURED = {"G-1": 0.7932, "G-5": 0.8293, "G-9": 0.7981}  # science.md (tapped)


def _measured() -> tuple[np.ndarray, np.ndarray]:
    """The measured line as arrays: ``(X (3, 3) mass fractions, y (3,) tapped Phi_m)``."""
    from meltcast.materials import Blend

    return np.array([Blend.parse(n).mass_fractions for n in MEASURED]), np.array(list(MEASURED.values()))


def shipped_reading(label: str = "log10"):
    """The shipped bridge under one reading of the classes' spreads. ``surrogate/hmx_dem.json``
    averages the log10 and ln readings (:class:`meltcast.models.bridge.BridgeMixture`); the
    checks in this script study the bridge one reading at a time, the log10 one unless said."""
    from meltcast.models.bridge import BridgeMixture, load_bridge

    b = load_bridge(ROOT / "surrogate" / "hmx_dem.json")
    if isinstance(b, BridgeMixture):
        return b.components[b.labels.index(label)]
    if label != "log10":
        raise RuntimeError(f"the shipped bridge holds one reading; {label!r} is not in it")
    return b


def binary(xc: float, n_coarse: int, ratio: float, t_max: float, E: float, seed: int,
           bond: float | None = None, rolling: float | None = None, lateral_mm: float = 4.0,
           taps: int = 0, checkpoint: Path | None = None) -> dict:
    """Monosized coarse (1 mm) and fine (1/ratio mm) spheres, coarse volume fraction ``xc``, poured
    into a periodic box ``lateral_mm`` wide (default 4 mm) (friction 0.3, rolling resistance 0.1 where ``bond`` is given); phi_core
    1 coarse diameter from floor and surface. ``bond``: the fines' Bond number (one surface energy
    for both sizes, so the coarse get ``bond / ratio^2``); None: no adhesion. ``rolling``: rolling
    resistance (default 0.1 with adhesion, else 0). ``taps`` > 0: then tapped ``taps`` times
    (3 mm drops at 250 taps/min, :func:`meltcast.dem.pack.pack`'s ``tap`` protocol, no early
    stop); the row gains ``taps`` and the ``tap_curve`` (tap 0: the poured bed). ``checkpoint``:
    a file that keeps the run's state every few minutes (:func:`meltcast.dem.pack.pack`); the same
    call resumes it, and the row's ``wall_s`` is then the last leg's."""
    import dataclasses

    from meltcast.dem.pack import pack
    from meltcast.materials import HMX_CLASSES, Blend

    c3 = dataclasses.replace(HMX_CLASSES[0], sigma=0.0, shape="sphere", d50_um=1000.0)
    c2 = dataclasses.replace(HMX_CLASSES[1], sigma=0.0, shape="sphere", d50_um=1000.0 / ratio)
    nf = int(round(n_coarse * (1 - xc) / xc * ratio**3))
    rolling = rolling if rolling is not None else (0.1 if bond else 0.0)
    t0 = time.perf_counter()
    r = pack(blend=Blend(np.array([xc, 1 - xc]), classes=(c3, c2)), n_particles=n_coarse + nf, friction=0.3,
             seed=seed, t_max=t_max, lateral_mm=lateral_mm, core_margin=1.0, youngs_modulus=E,
             phi_init=0.2, bond_number=bond or None,
             rolling_friction=rolling, checkpoint=None if checkpoint is None else str(checkpoint),
             **_tap_settings(taps))
    # the coarse share of the solid in the core slab (1 coarse diameter from floor and surface):
    # fines that percolate through the coarse skeleton during the pour change it from xc
    from meltcast.dem.measure import slab_volume

    z_lo, z_hi = 1e-3, r.z_surf - 1e-3
    big = r.class_index == 0
    v_c = slab_volume(r.positions[big], r.radii[big], z_lo, z_hi) if z_hi > z_lo else math.nan
    v_all = slab_volume(r.positions, r.radii, z_lo, z_hi) if z_hi > z_lo else math.nan
    return {"xc": xc, "ratio": ratio, "n_coarse": n_coarse, "N": n_coarse + nf, "bond": bond,
            "rolling_friction": rolling, "phi_core": r.phi_core, "xc_core": v_c / v_all,
            "phi_bulk": r.phi_bulk, "steps": r.n_steps, "wall_s": time.perf_counter() - t0, "E": E,
            "seed": seed, "lateral_mm": lateral_mm, "warnings": r.warnings, "version": r.version,
            **({"taps": r.n_taps, "tap_curve": r.tap_curve} if taps else {})}


def _tap_settings(taps: int) -> dict:
    """``pack`` keywords of exactly ``taps`` 3 mm drops (no early stop; none: a pour)."""
    if not taps:
        return {"protocol": "pour"}
    return {"protocol": "tap", "tap_height_mm": 3.0, "tap_reads": (taps,), "tap_tol": 0.0, "max_taps": taps}


def _rank(v):
    from scipy.stats import rankdata

    return rankdata(-np.asarray(v))


def report(runs: Path, interaction: str = "shipped") -> int:
    """The shipped design of the bridge, calibrated to the three measurements as meltcast ships it
    (``interaction``: the binary interaction, :func:`meltcast.models.interaction.load_interaction`):
    ``benchmarks/results/bridge.json`` and ``docs/figures/dem_bridge.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import spearmanr

    from meltcast.campaign.calibrate import CAL_FIDELITIES, RunLog, training_rows
    from meltcast.materials import Blend
    from meltcast.models import CPMModel
    from meltcast.models.bridge import BridgeCalibration, MonoResponse
    from meltcast.models.cpm import cpm_interaction_matrix, cpm_packing_density
    from meltcast.models.interaction import load_interaction

    inter = load_interaction(interaction)
    log = RunLog(runs)
    refs = Blend.references()
    XR = np.array([b.mass_fractions for b in refs])
    names = [b.name for b in refs]
    Xm, ym = _measured()
    out: dict = {"runs": str(runs.relative_to(ROOT)) if runs.is_relative_to(ROOT) else str(runs)}

    stiff = training_rows(log, "campaign")
    resp = MonoResponse(stiff)
    cal = BridgeCalibration(resp, interaction=inter).fit(Xm, ym, source="science.md")
    post = cal.posterior_summary()
    loo = cal.loo()
    mean, sd = cal.predict(XR, return_std=True)
    # the DEM-decided shape: the bridge at the posterior's parameter points, no discrepancy
    w = cal.keep_w_
    model_only = cal.grid.predict(cal._mass_to_volume(XR), prepared=cal._at(cal.keep_)) @ w
    cpm = CPMModel().predict(XR)
    dep = model_only - cpm
    out.update(posterior=post, loo=loo, K=cal.K, interaction=inter.describe())
    out["nine"] = {n: {"cpm": float(c), "dem_bridge": float(b), "calibrated": float(m), "std": float(s)}
                   for n, c, b, m, s in zip(names, cpm, model_only, mean, sd)}
    out["departure_from_cpm"] = {"min": float(dep.min()), "max": float(dep.max()), "std": float(dep.std(ddof=1)),
                                 "note": "DEM bridge (posterior-mean mixture, no discrepancy) minus the plain CPM "
                                         "(science.md phi_mono assumptions), nine reference blends"}
    out["ranking"] = {"dem_bridge": [names[i] for i in np.argsort(-model_only)],
                      "calibrated": [names[i] for i in np.argsort(-mean)],
                      "cpm": [names[i] for i in np.argsort(-cpm)],
                      "spearman_calibrated_vs_dem": float(spearmanr(mean, model_only).statistic),
                      "spearman_cpm_vs_dem": float(spearmanr(cpm, model_only).statistic)}
    # the optimum on a simplex grid (packing objective, mean)
    g = np.linspace(0, 1, 51)
    G = np.array([(a, b, 1 - a - b) for a in g for b in g if a + b <= 1 + 1e-9])
    G = np.clip(G, 0, 1)
    G /= G.sum(axis=1, keepdims=True)
    pg = cal.predict(G)
    out["grid_optimum"] = {"blend": G[int(np.argmax(pg))].round(3).tolist(), "phi_m": float(pg.max())}
    # the shipped default: this reading and the ln reading averaged by evidence, prior odds 3:1
    from meltcast.models.bridge import HMX_LN_PRIOR, BridgeMixture

    cal_ln = BridgeCalibration(resp, interaction=inter, classes=_hmx(math.e)).fit(Xm, ym, source="science.md")
    plain = BridgeMixture([cal, cal_ln], [1.0 - HMX_LN_PRIOR, HMX_LN_PRIOR], ["log10", "ln"]).fit(Xm, ym,
                                                                                                 source="science.md")
    # since 2026-12-24 the shipped default also takes "G-5 gave the highest Phi_m of the nine" as
    # censored data: the other six measured below G-5's value (surrogate/hmx_below.csv)
    from meltcast.models.calibration import load_measured_csv
    from meltcast.resources import shipped_path

    below = load_measured_csv(shipped_path("hmx_below.csv"), column="below")
    # ... and integrates each reading's discrepancy amplitude out (calibrate --discrepancy average)
    from meltcast.models.bridge import AmplitudeAverage

    avg = BridgeMixture([AmplitudeAverage(cal), AmplitudeAverage(cal_ln)], [1.0 - HMX_LN_PRIOR, HMX_LN_PRIOR],
                        ["log10", "ln"]).fit(Xm, ym, source="science.md", below=below, below_source="hmx_below.csv")
    pl_m = plain.predict(XR)
    out["measured_only_average"] = {
        "note": "the shipped average without the censored six and with each reading's amplitude chosen "
                "(the default shipped until the re-ships of 2026-12-24)",
        "weights": dict(zip(plain.labels, map(float, plain.weights_))), "loo": plain.loo(),
        "nine": dict(zip(names, map(float, pl_m))), "ranking": [names[i] for i in np.argsort(-pl_m)],
        "grid_optimum": {"blend": G[int(np.argmax(plain.predict(G)))].round(3).tolist(),
                         "phi_m": float(plain.predict(G).max())}}
    am, asd = avg.predict(XR, return_std=True)
    def dem_shape(model):
        """The bridge without its discrepancy at the posterior's carried points (nested mixtures
        weighted through)."""
        if hasattr(model, "components"):
            return sum(wk * dem_shape(c) for wk, c in zip(model.weights_, model.components))
        return model.grid.predict(model._mass_to_volume(XR), prepared=model._at(model.keep_)) @ model.keep_w_

    shape = dem_shape(avg)
    adep = shape - cpm
    apg = avg.predict(G)
    out["shipped_average"] = {
        "note": "the shipped default (surrogate/hmx_dem.json): the log10 reading above and the ln reading, "
                "averaged by evidence at prior odds 3:1 for log10, each with its discrepancy amplitude integrated "
                "out, conditioned on the six held-back blends measuring below G-5 (censored); dem_bridge = the "
                "weighted DEM shapes",
        "weights": dict(zip(avg.labels, map(float, avg.weights_))), "posterior": avg.posterior_summary(),
        "censored": {k: v for k, v in avg.censored_summary().items() if k not in ("X", "below")},
        "loo": avg.loo(),
        "nine": {n: {"dem_bridge": float(b), "calibrated": float(m), "std": float(s)}
                 for n, b, m, s in zip(names, shape, am, asd)},
        "departure_from_cpm": {"min": float(adep.min()), "max": float(adep.max()), "std": float(adep.std(ddof=1))},
        "ranking": {"dem_bridge": [names[i] for i in np.argsort(-shape)],
                    "calibrated": [names[i] for i in np.argsort(-am)],
                    "spearman_calibrated_vs_dem": float(spearmanr(am, shape).statistic),
                    "spearman_cpm_vs_dem": float(spearmanr(cpm, shape).statistic)},
        "grid_optimum": {"blend": G[int(np.argmax(apg))].round(3).tolist(), "phi_m": float(apg.max())}}
    # (c) the compaction index: LOO at each K
    ks = (4.1, 4.75, 6.0, 9.0, 12.0)
    out["loo_vs_K"] = []
    for K in ks:
        c = BridgeCalibration(resp, K=K, interaction=inter).fit(Xm, ym)
        out["loo_vs_K"].append({"K": K, "loo_rmse": c.loo()["loo_rmse"],
                                "top": names[int(np.argmax(c.predict(XR)))]})
    soft = [r for r in log.rows() if r.get("status") == "ok" and r.get("fidelity") == "soft"]
    if len(soft) >= 3:
        cs = BridgeCalibration(MonoResponse(soft), interaction=inter).fit(Xm, ym)
        out["soft_contact"] = {"loo_rmse": cs.loo()["loo_rmse"], "posterior": cs.posterior_summary(),
                               "top": names[int(np.argmax(cs.predict(XR)))]}
    # (d) binary at the true ratio
    brows = [json.loads(s) for s in BINARY.read_text().splitlines() if s.strip()] if BINARY.exists() else []
    ok = [r for r in brows if r.get("phi_core") is not None and math.isfinite(r["phi_core"])]
    crows = [r for r in ok if r.get("bond") is not None]  # the calibration's contact (rolling 0.1)
    brows = [r for r in ok if r.get("bond") is None]
    # cohesive binaries: the CPM with the calibration response (same contact: friction 0.3,
    # rolling resistance 0.1, 50 MPa) at each size's Bond number
    out["binary_cohesive"] = []
    for r in crows:
        dd = np.array([1000.0, 1000.0 / r["ratio"]])
        ph = resp.predict(np.array([r["bond"] / r["ratio"] ** 2, r["bond"]]), 0.3)  # coarse, fine
        row = {**{k: r[k] for k in ("xc", "ratio", "bond", "N", "n_coarse", "phi_core", "phi_bulk", "wall_s")},
               "dem_mono": ph.tolist()}
        for K in (4.75, 9.0):
            beta = ph * (1 + K) / K
            row[f"cpm_K{K:g}"] = float(cpm_packing_density(np.array([[r["xc"], 1 - r["xc"]]]), beta,
                                                           cpm_interaction_matrix(dd, beta), K)[0])
        out["binary_cohesive"].append(row)
    # the binaries have no rolling resistance: compare them with the monosized pour of the same
    # contact (1 mm spheres, friction 0.3, benchmarks/dem_cohesion.py bond, Bo 0, seed 0)
    mono0 = _mono0()
    xs = np.linspace(0.4, 1.0, 61)
    bcurves = {}
    for K in (4.75, 9.0):
        beta = np.full(2, mono0 * (1 + K) / K)
        d = np.array([1000.0, 1000.0 / 7.5])
        bcurves[K] = cpm_packing_density(np.stack([xs, 1 - xs], 1), beta, cpm_interaction_matrix(d, beta), K)
    fcurve = inter.binary(_run({"ratio": 7.5, "xc": 0.7, "phi_core": 0.7}, resp, mono0), cal.K, xs)
    out["binary"] = {"runs": brows, "dem_mono_phi_mu0.3_no_rolling": mono0,
                     "cpm_at_runs": [{"xc": r["xc"], **{f"K{K:g}": float(np.interp(r["xc"], xs, bcurves[K]))
                                                       for K in bcurves}} for r in brows]}
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge.json").write_text(json.dumps(out, indent=1, default=float))

    fig, axs = plt.subplots(1, 4, figsize=(18, 4.2))
    ax = axs[0]
    bo = np.logspace(0, 5, 80)
    for i, mu in enumerate(CAL_FIDELITIES["campaign"].frictions):
        pts = [(r["bond"], r["phi_core"]) for r in stiff if abs(r["friction"] - mu) < 1e-9]
        ax.plot([max(b, 0.3) for b, _ in pts], [p for _, p in pts], "o", color=f"C{i}", label=f"DEM 50 MPa, mu {mu:g}")
        ax.plot(bo, resp.predict(bo, mu), "-", color=f"C{i}", lw=1)
        sp = [(r["bond"], r["phi_core"]) for r in soft if abs(r["friction"] - mu) < 1e-9]
        if sp:
            ax.plot([max(b, 0.3) for b, _ in sp], [p for _, p in sp], "x", color=f"C{i}", label=f"DEM 5 MPa, mu {mu:g}")
    ax.set_xscale("log")
    ax.set_xlabel("Bond number (Bo = 0 plotted at 0.3)")
    ax.set_ylabel("monosized poured phi_core")
    ax.set_title("(a) DEM response behind every size bin", fontsize=9)
    ax.legend(fontsize=6)
    ax = axs[1]
    xi = np.arange(9)
    ax.plot(xi, cpm, "s", color="grey", label="CPM (assumed phi_mono)")
    ax.plot(xi, model_only, "o", color="C0", label="DEM bridge (posterior, no discrepancy)")
    it = inter.describe()
    fig.suptitle("DEM bridge as shipped; interaction: " + ("de Larrard's" if inter.is_de_larrard else
                 f"DEM-fitted, ratio exponent 1 + ((r - 1)/{it['r1']:g})^{it['n']:g}, B0 {it['B0'] or float('inf'):.3g}"),
                 fontsize=8)
    ax.errorbar(xi, mean, yerr=sd, fmt="D", color="C3", ms=4, capsize=2, label="calibrated +- std")
    for n, v in MEASURED.items():
        ax.plot(names.index(n), v, "*", color="k", ms=10)
    ax.plot([], [], "*", color="k", label="measured (tapped)")
    ax.set_xticks(xi, names, fontsize=7)
    ax.set_ylabel("Phi_m")
    ax.set_title("(b) nine reference blends", fontsize=9)
    ax.set_ylim(min(model_only.min(), cpm.min()) - 0.03, max(cpm.max(), (mean + sd).max()) + 0.005)
    ax.legend(fontsize=6, loc="lower right", framealpha=0.8)
    ax = axs[2]
    ax.plot([r["K"] for r in out["loo_vs_K"]], [r["loo_rmse"] for r in out["loo_vs_K"]], "o-")
    for r in out["loo_vs_K"]:
        ax.annotate(r["top"], (r["K"], r["loo_rmse"]), fontsize=6, xytext=(2, 3), textcoords="offset points")
    ax.axhline(0.012, color="C3", ls="--", lw=1, label="goal 0.012")
    ax.set_xlabel("compaction index K (CPM)")
    ax.set_ylabel("LOO RMS error, 3 measured blends")
    ax.set_title("(c) leave-one-out against K, interaction held (labels: top blend)", fontsize=9)
    ax.legend(fontsize=6)
    ax = axs[3]
    for K, cv in bcurves.items():
        ax.plot(xs, cv, "-", label=f"CPM, DEM phi_mono {mono0:.3f}, K {K:g}")
    if not inter.is_de_larrard:
        ax.plot(xs, fcurve, "-", color="C3", label="CPM with the DEM-fitted interaction, K 4.75")
    if brows:
        ax.plot([r["xc"] for r in brows], [r["phi_core"] for r in brows], "o", color="k", label="DEM pour, core")
        ax.plot([r["xc"] for r in brows], [r["phi_bulk"] for r in brows], "o", mfc="none", color="k",
                label="DEM pour, whole bed")
    ax.set_xlabel("coarse volume fraction")
    ax.set_ylabel("phi")
    ax.set_title("(d) binary spheres at the true S-3/S-2 ratio 7.5", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge.png", dpi=120)
    print(json.dumps({k: out[k] for k in ("departure_from_cpm", "ranking", "grid_optimum", "loo_vs_K")}, indent=1))
    print("LOO", round(loo["loo_rmse"], 4), "posterior", post["params"], post["std"])
    for key in ("measured_only_average", "shipped_average"):
        sa = out[key]
        print(f"{key}: LOO {sa['loo']['loo_rmse']:.4f}, weights {sa['weights']}, grid optimum {sa['grid_optimum']}")
    sa = out["shipped_average"]
    print(json.dumps({k: sa[k] for k in ("departure_from_cpm", "ranking", "censored")}, indent=1))
    return 0


def ceiling() -> int:
    """Curvature and slope of the bridge along the G-1, G-5, G-9 line over the prior (docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meltcast.models.bridge import BridgeCalibration, BridgeGrid

    b = shipped_reading()
    X = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3]])
    V = b._mass_to_volume(X)
    y = np.array([MEASURED["G-1"], MEASURED["G-5"], MEASURED["G-9"]])
    meas = {"curvature": float(y[1] - (y[0] + y[2]) / 2), "slope": float(y[2] - y[0])}
    lg, mu = b.lg, b.mu
    cases = []
    for base_name, base in (("log10", 10.0), ("ln", math.e)):
        classes = _hmx(base)
        for K in (4.1, 4.75, 9.0, 20.0):
            P = BridgeGrid(b.response, classes, K).predict(V, 10.0**lg, mu)  # (3, grid)
            curv = P[1] - (P[0] + P[2]) / 2
            slope = P[2] - P[0]
            cal = BridgeCalibration(b.response, K=K, classes=classes).fit(X, y)
            loo = cal.loo()
            cases.append({"spread": base_name, "K": K, "curvature_max": float(curv.max()),
                          "curvature_min": float(curv.min()), "slope_min": float(slope.min()),
                          "slope_max": float(slope.max()), "loo_rmse": loo["loo_rmse"],
                          "loo_errors": [e["error"] for e in loo["loo"]], "gp_std": cal.gp_std_,
                          "points": np.stack([curv, slope], 1)[::3].tolist()})
            print(f"{base_name:5s} K {K:5.2f}: curvature {curv.min():+.3f}..{curv.max():+.3f}  slope "
                  f"{slope.min():+.3f}..{slope.max():+.3f}  LOO {loo['loo_rmse']:.4f}")
    print(f"measured: curvature {meas['curvature']:+.4f}  slope {meas['slope']:+.4f}")
    loosen = _loosening_scan(b, V)
    out = {"measured": meas, "cases": cases, "cohesive_loosening": loosen, "grid": {"log10_gamma": [float(lg.min()), float(lg.max())],
                                                      "friction": [float(mu.min()), float(mu.max())]}}
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_ceiling.json").write_text(json.dumps(out, indent=1))
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
    for i, base_name in enumerate(("log10", "ln")):
        ax = axs[i]
        for j, c in enumerate(cc for cc in cases if cc["spread"] == base_name):
            pts = np.array(c["points"])
            ax.plot(pts[:, 1], pts[:, 0], ".", ms=3, color=f"C{j}", label=f"K {c['K']:g} (LOO {c['loo_rmse']:.3f})")
        ax.plot(meas["slope"], meas["curvature"], "*", ms=14, color="k", label="measured (tapped)")
        ax.set_xlabel("slope  Phi(G-9) - Phi(G-1)")
        ax.set_ylabel("curvature  Phi(G-5) - mean(G-1, G-9)")
        ax.set_title(f"bridge over the prior, spreads read as {base_name}", fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_ceiling.png", dpi=120)
    return 0


def _scaled_grid_class():
    from meltcast.models.bridge import BridgeGrid

    class ScaledGrid(BridgeGrid):
        """The bridge's bins, ``beta`` read from the monosized packings at compaction index
        ``k_beta`` (default: the prediction's) and scaled per class by ``factors``: a (3,) array
        (S-3, S-2, S-1), or a function of the ``p`` frictions giving (p, 3)."""

        k_beta: float | None = None
        factors = np.ones(3)

        def betas(self, gammas, frictions):
            kb = self.K if self.k_beta is None else self.k_beta
            base = super().betas(gammas, frictions) * (1.0 + kb) / kb * self.K / (1.0 + self.K)
            f = self.factors
            f = np.atleast_2d(f(np.asarray(frictions, float).reshape(-1)) if callable(f) else np.asarray(f, float))
            return base * f[:, np.argmax(self.W, axis=0)]

    return ScaledGrid


def _calibrated_on_grid(cal, grid) -> dict:
    """Fit ``cal`` (a :class:`BridgeCalibration`) on the measured three with its bins replaced by
    ``grid``: LOO, the top three of the nine, the posterior surface energy."""
    from meltcast.materials import Blend

    Xm, ym = _measured()
    refs = Blend.references()
    XR = np.array([b.mass_fractions for b in refs])
    cal.grid, cal._prepared = grid, grid.prepare(10.0**cal.lg, cal.mu)
    cal.fit(Xm, ym)
    loo, m = cal.loo(), cal.predict(XR)
    return {"loo_rmse": loo["loo_rmse"], "loo_errors": [e["error"] for e in loo["loo"]],
            "top": [refs[i].name for i in np.argsort(-m)[:3]],
            "log10_gamma": cal.posterior_summary()["params"]["log10_surface_energy"],
            "nine": {r.name: float(v) for r, v in zip(refs, m)}}


def scaled_calibration(resp, interaction, K: float, k_beta=None, factors=(1.0, 1.0, 1.0)) -> dict:
    """The shipped calibration (grid posterior, discrepancy prior) of the bridge with the DEM
    response ``resp`` and ``interaction``, blends predicted at compaction index ``K``, each
    class's residual packing scaled by ``factors`` (see :func:`_scaled_grid_class`) and read at
    ``k_beta``: its LOO over the measured three and its nine predictions."""
    from meltcast.models.bridge import BridgeCalibration

    cal = BridgeCalibration(resp, K=K, interaction=interaction)
    g = _scaled_grid_class()(resp, cal.classes, K, cal.n_bins, cal.span, interaction)
    g.k_beta, g.factors = k_beta, factors
    return _calibrated_on_grid(cal, g)


def sensitivity() -> int:
    """Four mechanisms, each a plausible source of the peak at G-5 the bridge lacks, put into the
    shipped bridge one at a time and calibrated as shipped (posterior grid, discrepancy prior), to
    see whether any of them lowers the leave-one-out error (docs/validation.md, "The fines-rich
    side, and four more mechanisms"). None is fitted to the measurements; each is scanned over a plausible range:

    - **Pour against tap.** De Larrard's compaction index belongs to the protocol (K 4.1 for a
      pour, 4.75 for vibration, 9 for vibration under load) and his virtual packing ``beta`` to
      the material. The DEM beds are pours, the measurements tapped: here the interaction is
      refitted to the binaries and ``beta`` read from the monosized pours at K 4.1, then the
      blends are predicted at K 4.1, 4.75 or 9 (the shipped bridge uses 4.75 for all three).
    - **Particle shapes.** The response is of spheres; the study's S-3 is ellipsoidal (which packs
      denser: 0.717 against 0.638 for our frictionless ellipsoid clumps), its S-2 a dendritic
      polyhedron (looser, the CPM default assumes 0.60 against 0.64). Each class's residual
      packing scaled by a factor, S-3 by 1-1.10, S-2 by 0.90-1.05.
    - **A cohesive wall effect.** The shipped interaction lets cohesive fines loosen a coarser
      size (``B0``) but leaves the coarse grains' wall effect on a cohesive fine matrix as for
      free fines. Here the wall effect of a coarser size on a bin of Bond number ``Bo`` becomes
      ``b + (1 - b) Bo/(Bo + Bw)``, ``Bw`` 30 to infinity (none); the fines-rich binary DEM at
      ratio 5.5 and Bo 100 (``bridge.py binary --coarse 0.3 --n-coarse 60 --bond-number 100``)
      says which ``Bw`` the DEM supports.
    - **Cohesive fines compacted by the coarse grains they carry.** Where the fines are the
      skeleton (the dominant bin of the CPM), the coarse grains dispersed in them weigh on them,
      as a tap does; where the coarse form the skeleton, the fines in its voids are sheltered.
      The residual packing of a bin *in its own dominant-class formula* (its row of the
      interaction matrix, its share of the compaction sum) rises from its cohesive value toward
      its non-cohesive one by ``kappa Y``, ``Y`` the blend's volume share of bins more than twice
      its size; ``kappa`` 0-2, ``B0`` refitted to the cohesive binaries at each ``kappa``.

    Writes ``benchmarks/results/bridge_sensitivity.json`` and
    ``docs/figures/dem_bridge_sensitivity.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meltcast.models.bridge import BridgeCalibration, BridgeGrid
    from meltcast.models.interaction import BinaryInteraction, fit_binary_interaction, load_interaction

    shipped = shipped_reading()
    resp, K = shipped.response, shipped.K
    inter = load_interaction("shipped")
    rows, mono0 = _binary_rows()
    runs = [_run(r, resp, mono0) for r in rows]

    class CohesiveWall(BinaryInteraction):
        """The shipped interaction plus the cohesive wall effect of :func:`sensitivity`."""

        Bw = math.inf

        def matrices(self, d, betas, bos=None):
            M = super().matrices(d, betas, bos)
            if bos is None or math.isinf(self.Bw):
                return M
            d = np.asarray(d, float)
            B = np.atleast_2d(np.asarray(betas, float))
            coarser = d[None, :] > d[:, None]
            bo = np.atleast_2d(np.asarray(bos, float))
            w = (bo / (bo + self.Bw))[:, :, None]  # the dominant (finer) bin i's own Bond number
            # for coarser j, M_ij = 1 - b_i + b b_i (1 - 1/b_j): raising b by (1 - b) w adds
            # w (1 - b) b_i (1 - 1/b_j) = w (1 - M_ij - b_i/b_j), read off the matrix itself
            extra = w * (1.0 - M - B[:, :, None] / B[:, None, :])
            return M + np.where(coarser[None], extra, 0.0)

    class CarriedGrid(BridgeGrid):
        """The bridge's bins with the cohesive-compaction mechanism (non-cohesive packings kept
        beside the cohesive ones in the prepared ``beta``)."""

        kappa = 0.0

        def prepare(self, gammas, frictions):
            Bq = self.betas(gammas, frictions)
            B0q = self.betas(np.zeros_like(np.asarray(gammas, float)), frictions)
            return np.concatenate([Bq, B0q], axis=1), self.interaction.matrices(self.d, Bq, self.bonds(gammas))

        def predict(self, V, gammas=None, frictions=None, prepared=None):
            BB, Ms = prepared if prepared is not None else self.prepare(gammas, frictions)
            m = self.d.size
            return np.stack([carried_phi(y, BB[:, :m], BB[:, m:], Ms, self.d, self.kappa, self.K)
                             for y in np.atleast_2d(V) @ self.W])

    def carried_binary(r, interaction, kappa) -> float:
        run = _run(r, resp, mono0)
        beta = np.array(run.phi_mono) * (1.0 + K) / K
        beta0 = resp.predict(np.zeros(2), 0.3) * (1.0 + K) / K
        d = np.array([1.0, 1.0 / run.ratio])
        M = interaction.matrix(d, beta, np.array(run.bond))
        return float(carried_phi(np.array([run.x_coarse, 1.0 - run.x_coarse]), beta[None], beta0[None], M[None], d,
                             kappa, K)[0])

    def calibrated(interaction, k_pred=K, k_beta=None, factors=(1.0, 1.0, 1.0), kappa=None) -> dict:
        if kappa is None:
            return scaled_calibration(resp, interaction, k_pred, k_beta, factors)
        cal = BridgeCalibration(resp, K=k_pred, interaction=interaction)
        g = CarriedGrid(resp, cal.classes, k_pred, cal.n_bins, cal.span, interaction)
        g.kappa = kappa
        return _calibrated_on_grid(cal, g)

    def show(name, r):
        errs = ", ".join(f"{e:+.3f}" for e in r["loo_errors"])
        print(f"  {name:34s} LOO {r['loo_rmse']:.4f} ({errs})  top {', '.join(r['top'])}  "
              f"log10 gamma {r['log10_gamma']:+.2f}")

    out: dict = {"measured": MEASURED, "shipped": calibrated(inter)}
    show("shipped", out["shipped"])
    print("pour against tap (interaction and beta at K 4.1):")
    pour, rep = fit_binary_interaction(runs, 4.1)
    out["pour_vs_tap"] = {"interaction_at_4.1": {**pour.describe(), "rms": rep["rms"]}, "cases": []}
    for kt in (4.1, 4.75, 9.0):
        r = {"K_predict": kt, **calibrated(pour, kt, 4.1)}
        out["pour_vs_tap"]["cases"].append(r)
        show(f"predicted at K {kt:g}", r)
    print("particle shapes (residual packing of S-3, S-2 scaled):")
    out["shapes"] = []
    for f3 in (1.0, 1.05, 1.10):
        for f2 in (0.90, 0.95, 1.0, 1.05):
            r = {"S-3": f3, "S-2": f2, **calibrated(inter, factors=(f3, f2, 1.0))}
            out["shapes"].append(r)
            show(f"S-3 x {f3:.2f}, S-2 x {f2:.2f}", r)
    print("cohesive wall effect:")
    out["cohesive_wall"] = []
    fines_rich = [r for r in rows if r["xc"] <= 0.4]
    for bw in (math.inf, 1000.0, 300.0, 100.0, 30.0):
        it = CohesiveWall(inter.r1, inter.n, inter.B0)
        it.Bw = bw
        binaries = []
        for r in fines_rich:
            run = _run(r, resp, mono0)
            binaries.append({"ratio": r["ratio"], "xc_core": run.x_coarse, "bond": r.get("bond"),
                             "seed": r["seed"], "dem": r["phi_core"], "cpm": float(it.binary(run, K)[0])})
        res = {"Bw": None if math.isinf(bw) else bw, **calibrated(it), "fines_rich_binaries": binaries}
        out["cohesive_wall"].append(res)
        show(f"Bw {bw:g}", res)
        for b in binaries:
            print(f"      binary ratio {b['ratio']:g}, core {b['xc_core']:.3f} coarse, Bo {b['bond'] or 0:g}: "
                  f"DEM {b['dem']:.4f}, CPM {b['cpm']:.4f}")
    print("cohesive fines compacted by the coarse grains they carry (B0 refitted to the cohesive binaries):")
    out["carried_compaction"] = []
    coh = [r for r in rows if r.get("bond")]
    for kappa in (0.0, 0.5, 1.0, 1.5, 2.0):
        fits = []
        for B0 in np.logspace(0, 4, 33):
            it = BinaryInteraction(inter.r1, inter.n, float(B0))
            e = np.array([carried_binary(r, it, kappa) - r["phi_core"] for r in coh])
            fits.append((float(np.sqrt(np.mean(e**2))), float(B0), e))
        rms, B0, e = min(fits, key=lambda f: f[0])
        res = {"kappa": kappa, "B0": B0, "binary_rms_cohesive": rms,
               "binary_errors": [{"ratio": r["ratio"], "xc": r["xc"], "bond": r["bond"], "seed": r["seed"],
                                  "error": float(v)} for r, v in zip(coh, e)],
               **calibrated(BinaryInteraction(inter.r1, inter.n, B0), kappa=kappa)}
        out["carried_compaction"].append(res)
        show(f"kappa {kappa:g} (B0 {B0:.3g}, binaries RMS {rms:.4f})", res)
        for r, v in zip(coh, e):
            if r["xc"] <= 0.4:
                print(f"      binary ratio {r['ratio']:g}, {r['xc']:g} coarse, Bo {r['bond']:g}: CPM - DEM {v:+.4f}")
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_sensitivity.json").write_text(json.dumps(out, indent=1))
    fig, axs = plt.subplots(1, 4, figsize=(15, 3.8), sharey=True)
    goal, base = 0.012, out["shipped"]["loo_rmse"]
    c = out["pour_vs_tap"]["cases"]
    axs[0].plot([v["K_predict"] for v in c], [v["loo_rmse"] for v in c], "o-")
    axs[0].set_xlabel("K of the prediction (interaction, beta at K 4.1)")
    for f3 in (1.0, 1.05, 1.10):
        c = [v for v in out["shapes"] if v["S-3"] == f3]
        axs[1].plot([v["S-2"] for v in c], [v["loo_rmse"] for v in c], "o-", label=f"S-3 x {f3:.2f}")
    axs[1].set_xlabel("S-2 residual packing factor")
    axs[1].legend(fontsize=7)
    c = out["cohesive_wall"]
    axs[2].semilogx([v["Bw"] or 1e5 for v in c], [v["loo_rmse"] for v in c], "o-")
    axs[2].set_xlabel("Bw of the cohesive wall effect (1e5: none)")
    c = out["carried_compaction"]
    axs[3].plot([v["kappa"] for v in c], [v["loo_rmse"] for v in c], "o-", label="LOO")
    axs[3].plot([v["kappa"] for v in c], [v["binary_rms_cohesive"] for v in c], "s--", color="C3",
                label="cohesive binaries RMS")
    axs[3].set_xlabel("kappa, compaction of carrying cohesive fines")
    axs[3].legend(fontsize=7)
    for ax in axs:
        ax.axhline(base, color="0.5", ls=":", label="shipped")
        ax.axhline(goal, color="k", ls="--", label="goal 0.012")
    axs[0].set_ylabel("LOO RMS over G-1, G-5, G-9")
    axs[0].legend(fontsize=7)
    fig.suptitle("Four more mechanisms in the shipped bridge: none brings the LOO error down", fontsize=10)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_sensitivity.png", dpi=120)
    return 0


def modified_matrix(d, beta, bo, p: float = 1.0, B0: float = math.inf) -> np.ndarray:
    """The CPM's interaction matrix with the two corrections the binary DEM points at: the size
    ratios in both interaction functions raised to an exponent (p > 1 makes the interactions fade
    faster with size ratio, so that fines fill voids better, while equal sizes still interact
    fully), then cohesive fines loosening a coarser bin as if they were its size, ``a_ij -> a_ij +
    (1 - a_ij) Bo_j / (Bo_j + B0)`` (``bo`` the bins' Bond numbers; ``B0`` = inf: no such term).
    ``p = (r1, n)``: the ratio-dependent exponent meltcast ships
    (:class:`meltcast.models.interaction.BinaryInteraction`); a number: one exponent at every
    ratio, the form the binaries reject. p = 1, B0 = inf is the CPM."""
    from meltcast.models.cpm import cpm_interaction_matrix
    from meltcast.models.interaction import BinaryInteraction

    if isinstance(p, tuple):
        return BinaryInteraction(p[0], p[1], B0).matrix(d, beta, bo)
    bo = np.asarray(bo, float)
    return cpm_interaction_matrix(d, beta, ratio_exponent=lambda x: np.full_like(x, p),
                                  loosening=bo / (bo + B0) if math.isfinite(B0) else None)


def _loosening_scan(b, V) -> list[dict]:
    """A flexible extra physics the bridge lacks, tried on the same line: cohesive fines loosen a
    coarser bin as if they were its size, ``a_ij -> a_ij + (1 - a_ij) Bo_j / (Bo_j + B0)`` in the
    CPM's loosening effect (the cohesive binaries above loosen 2-3 times faster than the CPM).
    Over log10 gamma, B0 and K: the largest curvature with the measured slope (|slope| < 0.01).

    Each scan is repeated with the size ratios in both interaction functions raised to ``p`` =
    1, 1.5 and 2.5 (:func:`modified_matrix`): the binary DEM at the true ratios fills voids better
    than de Larrard's functions allow (``python benchmarks/bridge.py binaries`` fits p), so this
    asks whether that sharper filling, with the cohesive loosening, makes the peak. ``B0`` = inf is the scan without the cohesive term."""
    from meltcast.models.bridge import BridgeGrid
    from meltcast.models.cpm import cpm_packing_density_many

    out = []
    for base_name, base in (("log10", 10.0), ("ln", math.e)):
        classes = _hmx(base)
        for K in (4.75, 9.0):
            g = BridgeGrid(b.response, classes, K)
            d = g.d
            for pw in (1.0, 1.5, 2.5):
                best = {"spread": base_name, "K": K, "ratio_exponent": pw, "curvature": -1.0}
                for lg in np.linspace(-6, -2, 17):
                    B = g.betas([10**lg], [0.37])[0]
                    bo = g.bonds([10**lg])[0]
                    for B0 in (1, 3, 10, 30, 100, 300, 1000, 1e4, math.inf):
                        M = modified_matrix(d, B, bo, pw, B0)
                        P = cpm_packing_density_many(V @ g.W, B[None], M[None], K)[:, 0]
                        c, sl = float(P[1] - (P[0] + P[2]) / 2), float(P[2] - P[0])
                        if abs(sl) < 0.01 and c > best["curvature"]:
                            best.update(curvature=c, slope=sl, log10_gamma=float(lg), B0=B0 if math.isfinite(B0) else None,
                                        G5=float(P[1]))
                out.append(best)
                print(f"cohesive loosening, {base_name:5s} K {K:4.2f} p {pw:.1f}: largest curvature with "
                      f"|slope| < 0.01: {best['curvature']:+.4f} (log10 gamma "
                      f"{best.get('log10_gamma', float('nan')):.2f}, B0 {best.get('B0') if best.get('B0') is not None else 'none'})")
    return out


def _binary_rows() -> tuple[list[dict], float]:
    """The trustworthy binary DEM rows (4 mm boxes, beds at least :data:`MIN_SOLID_MM` of solid
    tall) and the monosized packing of the non-adhesive binaries' contact (1 mm spheres, friction
    0.3, no rolling resistance)."""
    rows = [json.loads(s) for s in BINARY.read_text().splitlines() if s.strip()] if BINARY.exists() else []
    rows = [r for r in rows if r.get("lateral_mm", 4.0) == 4.0 and _solid_mm(r) >= MIN_SOLID_MM
            and r.get("phi_core") is not None and math.isfinite(r["phi_core"])]
    # a run repeated (to record its core composition) counts once: the latest row
    last = {(r["ratio"], r["xc"], r.get("bond"), r.get("rolling_friction", 0.0), r["seed"]): r for r in rows}
    rows = list(last.values())
    return rows, _mono0()


# A binary bed's solid volume over its box's floor, mm: the 40-coarse beds (1.5-2.2 mm, a core of
# one thin slice) are left out, the 120-coarse ones (4.4-7.9 mm) and fines-rich beds of 60 coarse
# spheres (6.5 mm at 30 % coarse) are kept.
MIN_SOLID_MM = 4.0


def _solid_mm(r: dict) -> float:
    return r["n_coarse"] * math.pi / 6.0 / r["xc"] / r.get("lateral_mm", 4.0) ** 2


def _mono0() -> float:
    """The monosized pour of the non-adhesive binaries' contact: 1 mm spheres, friction 0.3, no
    rolling resistance (``benchmarks/dem_cohesion.py bond``, Bo 0, seed 0)."""
    coh = [json.loads(s) for s in (RES / "dem_cohesion.jsonl").read_text().splitlines() if s.strip()]
    return float(next(r["phi_core"] for r in coh if r["key"] == {"kind": "bond", "B": 0.0, "n": 2000, "seed": 0}))


def _run(r: dict, resp, mono0: float):
    """Binary DEM row ``r`` as the package's :class:`meltcast.models.interaction.BinaryRun`: both
    sizes at their own DEM monosized packing (the calibration response at each size's Bond number
    where the row has the calibration's contact, rolling resistance 0.1; ``mono0`` for the
    plain-contact rows), at the coarse share measured in its core (``xc_core``; rows made before it
    was recorded: the nominal ``xc``)."""
    from meltcast.models.interaction import BinaryRun

    ratio = r["ratio"]
    if r.get("bond") is None:
        ph, bo = np.full(2, mono0), np.zeros(2)
    else:
        bo = np.array([r["bond"] / ratio**2, r["bond"]])
        ph = resp.predict(bo, 0.3)
    x = r.get("xc_core")
    x = r["xc"] if x is None or not math.isfinite(x) else x
    return BinaryRun(ratio, float(x), float(r["phi_core"]), tuple(map(float, ph)), tuple(map(float, bo)))


def _binary_cpm(r: dict, resp, mono0: float, K: float, pw: float = 1.0, B0: float = math.inf) -> float:
    """The CPM (with :func:`modified_matrix`) of binary DEM row ``r``: both sizes at their own DEM
    monosized packing (the calibration response at each size's Bond number where the row has the
    calibration's contact, rolling resistance 0.1; ``mono0`` for the plain-contact rows), at the
    coarse share the row measured in its core (``xc_core``; rows made before it was recorded:
    the nominal ``xc``)."""
    from meltcast.models.cpm import cpm_packing_density

    run = _run({**r, "phi_core": r.get("phi_core", 0.5)}, resp, mono0)  # its sizes, packings, composition
    d = np.array([1000.0, 1000.0 / run.ratio])
    beta = np.array(run.phi_mono) * (1 + K) / K
    x = run.x_coarse
    return float(cpm_packing_density(np.array([[x, 1 - x]]), beta,
                                     modified_matrix(d, beta, np.array(run.bond), pw, B0), K)[0])


def binaries(ship: bool = False, markdown: bool = False) -> int:
    """Design (a) of issue 14 on the binaries we have: fit the CPM's two interaction corrections
    (:func:`modified_matrix`) to the binary DEM at the true ratios, then see what the fitted CPM
    makes of the measured line and of the calibration (docs/validation.md, "The binaries' CPM").

    ``p`` is fitted to the non-cohesive binaries (S-3/S-2 at 7.5, S-2/S-1 at 5.5), then ``B0`` to
    the cohesive ones with ``p`` held: least squares on a grid, at the bridge's K. Writes
    ``benchmarks/results/bridge_binaries.json`` and ``docs/figures/dem_bridge_binaries.png``; with
    ``ship``, also ``surrogate/hmx_interaction.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import spearmanr

    from meltcast._version import code_version
    from meltcast.materials import Blend
    from meltcast.models.bridge import BridgeCalibration, BridgeGrid
    from meltcast.models.interaction import BinaryInteraction, fit_binary_interaction
    from meltcast.paths import save_json

    b = shipped_reading()
    resp, K = b.response, b.K
    rows, mono0 = _binary_rows()
    plain = [r for r in rows if not r.get("bond")]
    coh = [r for r in rows if r.get("bond")]

    def rms(rr, pw, B0):
        return float(np.sqrt(np.mean([(_binary_cpm(r, resp, mono0, K, pw, B0) - r["phi_core"]) ** 2 for r in rr])))

    S = np.round(np.arange(0.5, 8.001, 0.1), 2)
    s_rms = [rms(plain, v, math.inf) for v in S]
    single = float(S[int(np.argmin(s_rms))])
    # the exponent each size ratio asks for on its own: one exponent fits only if these agree
    by_ratio = []
    for ratio in sorted({r["ratio"] for r in plain}):
        rr = [r for r in plain if r["ratio"] == ratio]
        e = [rms(rr, v, math.inf) for v in S]
        by_ratio.append({"ratio": ratio, "n_rows": len(rr), "p": float(S[int(np.argmin(e))]), "rms": min(e),
                         "rms_plain_cpm": rms(rr, 1.0, math.inf)})
        print(f"  ratio {ratio:g} alone ({len(rr)} rows): p = {by_ratio[-1]['p']:.1f} (RMS {min(e):.4f}, plain CPM "
              f"{by_ratio[-1]['rms_plain_cpm']:.4f})")
    B0s = np.logspace(0, 4, 33)
    b_rms = [rms(coh, single, v) for v in B0s] if coh else []
    B0 = float(B0s[int(np.argmin(b_rms))]) if coh else math.inf
    forms = {"single exponent": {"p": single, "B0": B0, "rms_non_cohesive": min(s_rms),
                                 "rms_cohesive": min(b_rms) if coh else None}}
    # the ratio-dependent exponent 1 + ((r - 1) / r1)^n, fitted by the package (what meltcast ships)
    inter, rep = fit_binary_interaction([_run(r, resp, mono0) for r in rows], K, B0_grid=B0s)
    forms["ratio-dependent exponent"] = {"p": (inter.r1, inter.n), "B0": inter.B0,
                                         "rms_non_cohesive": rep["rms"]["non_cohesive"],
                                         "rms_cohesive": rep["rms"]["cohesive"]}
    for name, v in forms.items():
        print(f"  {name}: p {v['p']} (RMS {v['rms_non_cohesive']:.4f}); B0 {v['B0']:.3g} with p held (RMS "
              f"{v['rms_cohesive'] or float('nan'):.4f})")
    # the compaction index is the bridge's, not fitted here: how well the binaries are fitted at others
    k_scan = []
    for Kq in (4.75, 6.0, 9.0, 12.0):
        fq, rq = fit_binary_interaction([_run(r, resp, mono0) for r in plain], Kq)
        k_scan.append({"K": Kq, "r1": fq.r1, "n": fq.n, "rms_non_cohesive": rq["rms"]["non_cohesive"],
                       "rms_de_larrard": rq["rms_de_larrard"]["non_cohesive"]})
        print(f"  refitted at K {Kq:g}: r1 {fq.r1:g}, n {fq.n:g}, RMS {rq['rms']['non_cohesive']:.4f} "
              f"(de Larrard {rq['rms_de_larrard']['non_cohesive']:.4f})")
    s_fit, B0_fit = forms["ratio-dependent exponent"]["p"], forms["ratio-dependent exponent"]["B0"]
    fits = {"K": K, "forms": {k: {**v, "B0": v["B0"] if math.isfinite(v["B0"]) else None} for k, v in forms.items()},
            "p_by_ratio": by_ratio,
            "rms_plain_cpm": {"non_cohesive": rms(plain, 1.0, math.inf), "cohesive": rms(coh, 1.0, math.inf) if coh else None},
            "K_scan": k_scan,
            "n_rows": {"non_cohesive": len(plain), "cohesive": len(coh)}}
    fits["rows"] = [{"ratio": r["ratio"], "xc": r["xc"], "xc_core": r.get("xc_core"), "bond": r.get("bond"),
                     "seed": r["seed"], "N": r["N"], "wall_s": r["wall_s"], "dem": r["phi_core"],
                     "cpm": _binary_cpm(r, resp, mono0, K), "fitted": _binary_cpm(r, resp, mono0, K, s_fit, B0_fit)}
                    for r in rows]
    print(f"binary DEM rows: {len(plain)} non-cohesive, {len(coh)} cohesive; K {K:g}; plain CPM RMS "
          f"{fits['rms_plain_cpm']['non_cohesive']:.4f} / {fits['rms_plain_cpm']['cohesive'] or float('nan'):.4f}")
    for r in fits["rows"]:
        print(f"  ratio {r['ratio']:g} coarse {r['xc']:.2f} (core {r['xc_core'] or float('nan'):.3f}) Bo "
              f"{r['bond'] if r['bond'] is not None else '-'} seed {r['seed']}: DEM {r['dem']:.3f}  CPM {r['cpm']:.3f}  "
              f"fitted {r['fitted']:.3f}")

    class FittedGrid(BridgeGrid):
        """The bridge's bins with the fitted interaction corrections."""

        form = (1.0, math.inf)

        def prepare(self, gammas, frictions):
            B = self.betas(gammas, frictions)
            pw, B0 = self.form
            Ms = np.stack([modified_matrix(self.d, Bq, bo, pw, B0) for Bq, bo in zip(B, self.bonds(gammas))])
            return B, Ms

    X = np.array(LINE)
    y = np.array([MEASURED["G-1"], MEASURED["G-5"], MEASURED["G-9"]])
    refs = Blend.references()
    XR = np.array([r.mass_fractions for r in refs])
    names = [r.name for r in refs]
    out = {"fits": fits, "schemes": []}
    schemes = [("bridge (CPM functions)", None)] + [(f"binary-fitted, {k}", (v["p"], v["B0"])) for k, v in forms.items()]
    for label, form in schemes:
        if form is None or isinstance(form[0], tuple):  # de Larrard's or the shipped form: the package's bridge
            cal = BridgeCalibration(resp, K=K, interaction=None if form is None else inter)
        else:  # one exponent at every ratio: a form the package does not offer
            cal = BridgeCalibration(resp, K=K)
            cal.grid = FittedGrid(resp, cal.classes, K, cal.n_bins, cal.span)
            cal.grid.form = form
            cal._prepared = cal.grid.prepare(10.0**cal.lg, cal.mu)
        cal.fit(X, y)
        loo = cal.loo()
        P = cal.grid.predict(cal._mass_to_volume(X), prepared=cal._prepared)  # (3, grid)
        curv, slope = P[1] - (P[0] + P[2]) / 2, P[2] - P[0]
        dem_only = cal.grid.predict(cal._mass_to_volume(XR), prepared=cal._at(cal.keep_)) @ cal.keep_w_
        mean = cal.predict(XR)
        row = {"scheme": label, "loo_rmse": loo["loo_rmse"], "loo_errors": [e["error"] for e in loo["loo"]],
               "posterior": cal.posterior_summary()["params"],
               "curvature": [float(curv.min()), float(curv.max())], "slope": [float(slope.min()), float(slope.max())],
               "dem_only": dict(zip(names, dem_only.round(4).tolist())),
               "calibrated": dict(zip(names, mean.round(4).tolist())),
               "top_dem_only": names[int(np.argmax(dem_only))], "top_calibrated": names[int(np.argmax(mean))],
               "spearman_calibrated_vs_dem": float(spearmanr(mean, dem_only).statistic)}
        out["schemes"].append(row)
        print(f"  {label}: LOO {row['loo_rmse']:.4f} ({', '.join(f'{e:+.3f}' for e in row['loo_errors'])}); "
              f"curvature {curv.min():+.3f}..{curv.max():+.3f}, slope {slope.min():+.3f}..{slope.max():+.3f}; "
              f"DEM-only top {row['top_dem_only']}, calibrated top {row['top_calibrated']}, "
              f"Spearman {row['spearman_calibrated_vs_dem']:.2f}")
    out["ternary_dem_check"] = {k: _ladder_check(mono0, K, v["p"], k) for k, v in forms.items()}
    out["published"] = _mcgeary_check(inter)
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_binaries.json").write_text(json.dumps(out, indent=1))
    # the fitted form as meltcast ships it (surrogate/hmx_interaction.json), with its provenance
    shipped = out["schemes"][-1]
    meta = {"fit": rep, "runs_file": "benchmarks/results/" + BINARY.name,
            "scene": "binary pours of 1 mm spheres (120; 60 in the fines-rich beds of 20-30 % coarse) and fines at the given ratio, 4 mm periodic box, "
                     "friction 0.3 (rolling 0.1 with adhesion), E 50 MPa, phi_core (benchmarks/bridge.py binary)",
            "mono_packing": {"non_cohesive": mono0, "cohesive": "the bridge's MonoResponse at friction 0.3"},
            "ternary_dem_check": [{k: r[k] for k in ("c", "provisional", "cpm_rms", "fitted_rms")}
                                  for r in out["ternary_dem_check"]["ratio-dependent exponent"]],
            "measured_line": {k: shipped[k] for k in ("loo_rmse", "top_dem_only", "spearman_calibrated_vs_dem")},
            "command": "python benchmarks/bridge.py binaries", "version": code_version()}
    if ship:
        meta["command"] += " --ship"
        save_json(ROOT / "surrogate" / "hmx_interaction.json",
                  BinaryInteraction(inter.r1, inter.n, inter.B0, meta=meta).to_dict())
        print("wrote surrogate/hmx_interaction.json (refit the bridge: meltcast calibrate --measured "
              "surrogate/hmx_measured.csv --runs surrogate/hmx_calibration_runs.jsonl -o surrogate/hmx_dem.json)")

    if markdown:  # the table of docs/validation.md, "The CPM fitted to the binaries"
        print("| ratio | fines' Bo (rolling 0.1) | coarse vol. fraction (core) | seed | spheres | DEM | CPM | fitted CPM | wall |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in sorted(fits["rows"], key=lambda r: (-r["ratio"], r["bond"] is not None, r["bond"] or 0, r["xc"], r["seed"])):
            core = f" ({r['xc_core']:.3f})" if r["xc_core"] is not None and abs(r["xc_core"] - r["xc"]) > 0.005 else ""
            bo = "- (no rolling)" if r["bond"] is None else f"{r['bond']:g}"
            print(f"| {r['ratio']:g} | {bo} | {r['xc']:g}{core} | {r['seed']} | {r['N']:,} | {r['dem']:.3f} | "
                  f"{r['cpm']:.3f} | {r['fitted']:.3f} | {r['wall_s']:,.0f} s |")
    groups = sorted({(r["ratio"], r.get("bond")) for r in rows}, key=lambda k: (k[0], k[1] or 0))
    fig, axs = plt.subplots(1, 3, figsize=(16, 4.2))
    xs = np.linspace(0.45, 0.97, 40)
    for gi, (ratio, bond) in enumerate(groups):
        rr = sorted((r for r in rows if r["ratio"] == ratio and r.get("bond") == bond), key=lambda r: r["xc"])
        ax = axs[0] if ratio > 6 else axs[1]
        c = f"C{gi}"
        tag = "no adhesion" if bond is None else f"fines' Bo {bond:g}"
        ax.plot([r.get("xc_core") or r["xc"] for r in rr], [r["phi_core"] for r in rr], "o", color=c,
                label=f"DEM, {tag}")
        proto = dict(rr[0])
        for s_, B_, ls, what in ((1.0, math.inf, ":", "CPM"), (s_fit, B0_fit, "-", "fitted CPM")):
            ax.plot(xs, [_binary_cpm({**proto, "xc": x, "xc_core": None}, resp, mono0, K, s_, B_) for x in xs], ls,
                    color=c, lw=1,
                    label=f"{what}, {tag}")
    for ax, t in zip(axs, ("S-3/S-2 = 7.5 (spheres, friction 0.3)",
                           "S-2/S-1 = 5.5; ratios 2, 3.5 at Bo 0 (rolling 0.1)")):
        ax.set_xlabel("coarse volume fraction")
        ax.set_ylabel("phi_core")
        ax.set_title(f"binary DEM at {t}", fontsize=9)
        ax.legend(fontsize=5.5, loc="lower left", ncol=2, framealpha=0.7)
    # (c) the binary maximum against size ratio, as a share of the gain to the no-interaction limit
    # phi + (1 - phi) phi (Furnas), so that beds of different monosized packing compare
    ax = axs[2]

    def share(peak, mono):
        return (peak - mono) / ((1 - mono) * mono)

    from meltcast.models.interaction import BinaryInteraction as _BI, BinaryRun as _BR

    ratios = np.logspace(0, 2, 41)
    xg = np.linspace(0.5, 0.95, 181)
    for Kq, ls in ((4.75, "-"), (9.0, "--")):
        for f, c, what in ((_BI(), "grey", "de Larrard"), (inter, "C3", "DEM-fitted")):
            pk = [f.binary(_BR(float(r_), 0.7, 0.7, (0.625, 0.625)), Kq, xg).max() for r_ in ratios]
            ax.plot(ratios, [share(v, 0.625) for v in pk], ls, color=c, lw=1, label=f"CPM {what}, K {Kq:g}")
    dem_max = {}
    for r in plain:
        dem_max[r["ratio"]] = max(dem_max.get(r["ratio"], 0.0), r["phi_core"])
    ax.plot(list(dem_max), [share(v, mono0) for v in dem_max.values()], "o", color="k",
            label=f"DEM binaries (max over composition, mono {mono0:.3f})")
    ax.plot([7.0, 40.0], [share(0.860, 0.625)] * 2, "-", color="C0", lw=3, alpha=0.6,
            label="McGeary 1961: 0.860 flat from ratio 7 (second hand)")
    ax.plot([77.5], [share(0.847, 0.625)], "s", color="C0", label="McGeary 1961: 0.847 at 77.5 (tungsten fines)")
    ax.set_xscale("log")
    ax.set_xlabel("size ratio (coarse / fine diameter)")
    ax.set_ylabel("(phi_max - phi_mono) / ((1 - phi_mono) phi_mono)")
    ax.set_title("binary maximum against size ratio (1: fines fill voids undisturbed)", fontsize=9)
    ax.legend(fontsize=5.5, loc="lower right", framealpha=0.7)
    fig.suptitle(f"CPM (dotted) and CPM with fitted interaction corrections (ratio exponent 1 + ((r - 1) / "
                 f"{s_fit[0]:.2f})^{s_fit[1]:g}, B0 {B0_fit:.3g}; solid), K {K:g}", fontsize=9)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_binaries.png", dpi=120)
    return 0


def _mcgeary_check(inter) -> list[dict]:
    """The fitted interaction beside McGeary's vibrated steel-shot binaries (J. Am. Ceram. Soc. 44
    (1961) 513, read second hand: ``benchmarks/data/binary_refs.json``): monosized 0.625, the binary
    maximum flat at 0.860 (~72.7 % coarse) for every ratio above ~7, 0.847 at 77.5. McGeary filtered
    the fines into a coarse bed vibrated to its densest, a protocol no K of ours is fitted to, so
    what is compared is the shape in size ratio: how much of the gain between a ratio of 7.5 and
    77.5 is already there at 7.5 (McGeary: all of it), by the CPM with both sizes at 0.625."""
    from meltcast.models.interaction import BinaryInteraction, BinaryRun

    xs = np.linspace(0.5, 0.95, 451)
    out = []
    for Kq in (4.75, 9.0):
        for name, f in (("de Larrard", BinaryInteraction()), ("DEM-fitted", inter)):
            peak = {}
            for ratio in (7.5, 77.5):
                P = f.binary(BinaryRun(ratio, 0.7, 0.7, (0.625, 0.625)), Kq, xs)
                i = int(np.argmax(P))
                peak[ratio] = (float(P[i]), float(xs[i]))
            share = (peak[7.5][0] - 0.625) / (peak[77.5][0] - 0.625)
            out.append({"K": Kq, "interaction": name, "max_7.5": peak[7.5][0], "xc_7.5": peak[7.5][1],
                        "max_77.5": peak[77.5][0], "xc_77.5": peak[77.5][1], "share_of_gain_at_7.5": share})
            print(f"  McGeary's binaries (0.860 flat from ratio 7, 0.847 at 77.5), CPM K {Kq:g} {name}: maximum "
                  f"{peak[7.5][0]:.3f} at ratio 7.5 ({peak[7.5][1]:.2f} coarse), {peak[77.5][0]:.3f} at 77.5; "
                  f"{100 * share:.0f} % of the gain reached at 7.5")
    return out


def _ladder_check(mono0: float, K: float, pw, label: str = "") -> list[dict]:
    """The direct ternary check of a corrected CPM: the ladder's ternary DEM (G-1, G-5, G-9 at
    size exponents c, no adhesion, friction 0.3; complete levels from ``bridge_ladder.json``, the
    latest peek of each blend at c = 0.5, provisional) against the CPM at the same compressed
    sizes (PSD cut at 2 sigma as the DEM's) with every bin at the DEM's monosized packing
    ``mono0``, plain (p = 1) and with the ratio exponent ``pw``."""
    from meltcast.campaign.runs import reduced_classes
    from meltcast.materials import HMX_CLASSES
    from meltcast.models.base import _class_grid
    from meltcast.models.cpm import cpm_packing_density

    levels = {r["c"]: {"dem": r["dem"], "provisional": False}
              for r in json.loads((RES / "bridge_ladder.json").read_text())
              if r.get("complete") and _plain_level(r) and "-E" not in r["fidelity"]}
    peek = RES / "bridge_ladder_peek.jsonl"
    if peek.exists():
        last = {}
        for line in peek.read_text().splitlines():
            r = json.loads(line)
            if r.get("fidelity", "").startswith("ladder-c0.5") and math.isfinite(r.get("phi_core", math.nan)):
                last[(r["S-3"], r["S-2"], r["S-1"])] = r["phi_core"]
        keys = [tuple(b) for b in LINE]
        if all(k in last for k in keys):
            levels[0.5] = {"dem": [last[k] for k in keys], "provisional": True}
    X = np.array(LINE)
    out = []
    for c, lv in sorted(levels.items()):
        d, _, W = _class_grid(reduced_classes(HMX_CLASSES, c), 15, 2.0)
        beta = np.full(d.size, mono0 * (1 + K) / K)
        dem = np.array(lv["dem"])
        row = {"c": c, "provisional": lv["provisional"], "dem": dem.tolist()}
        for tag, e in (("cpm", 1.0), ("fitted", pw)):
            P = cpm_packing_density(X @ W, beta, modified_matrix(d, beta, np.zeros(d.size), e), K)
            row[tag] = P.tolist()
            row[f"{tag}_rms"] = float(np.sqrt(np.mean((P - dem) ** 2)))
        out.append(row)
        print(f"  ternary DEM at c = {c:g}{' (provisional)' if lv['provisional'] else ''}: DEM "
              f"{' / '.join(f'{v:.3f}' for v in dem)}; CPM (DEM mono {mono0:.3f}) RMS {row['cpm_rms']:.3f}, "
              f"{label or 'fitted'} RMS {row['fitted_rms']:.3f}")
    return out


def carried_phi(y, Bq, B0q, Ms, d, kappa, k):
    """:func:`sensitivity`'s cohesive fines compacted by the coarse grains they carry: (q,) Phi of
    grading ``y`` (m,) under ``q`` residual packings ``Bq`` (their non-cohesive values ``B0q``)
    and matrices ``Ms``, each bin's own row and compaction share taken at
    ``Bq + kappa Y (B0q - Bq)``, ``Y`` the grading's share of bins more than twice its size."""
    from meltcast.models.cpm import cpm_packing_density_many

    m = y.size
    Y = np.array([y[d > 2.0 * d[i]].sum() for i in range(m)])
    Bp = Bq + kappa * Y[None, :] * np.maximum(B0q - Bq, 0.0)
    r = (Bp / Bq)[:, :, None]
    coarser = (d[None, :] > d[:, None])[None]
    # row i of M holds beta_i linearly: 1 - b_i + b b_i (1 - 1/b_j) (coarser j), 1 - a b_i/b_j (finer)
    Mp = np.where(coarser, 1.0 - Bp[:, :, None] + (Ms - 1.0 + Bq[:, :, None]) * r, 1.0 - (1.0 - Ms) * r)
    Mp[:, np.arange(m), np.arange(m)] = 0.0
    # the per-bin packings are this grading's own, so it is solved alone
    return cpm_packing_density_many(y[None, :], Bp, Mp, k)[0]


def ladder_bridge(c: float, surface_energy: float | None, rolling: float, mono0: float = 0.602,
                  interaction: str = "shipped", span: float = 2.0, n_bins: int = 15,
                  kappa: float = 0.0, B0: float | None = None, log_base: float = 10.0,
                  blends=None) -> np.ndarray:
    """What the shipped bridge predicts for the ladder's scene at level ``c`` (G-1, G-5, G-9, or
    ``blends`` (n, 3); volume = mass fractions, the classes have one density): the CPM at the scene's compressed sizes (PSD cut at ``span`` sigma
    as the DEM's), every bin's residual packing from the bridge's DEM response at the Bond number
    that bin has at its *true* size (the scene gives each sphere that Bond number, friction 0.3),
    and the interaction (``shipped`` or ``cpm``) with its cohesive loosening at the same Bond
    numbers. A scene without rolling resistance (``rolling`` 0) has no response (the response is of
    the calibration contact, rolling 0.1): every bin is then at ``mono0``, the plain contact's
    monosized pour, as in the non-cohesive ternary check. ``B0``: the interaction's cohesive
    loosening replaced (inf: none). ``kappa`` > 0: with :func:`carried_phi`'s compaction of
    cohesive fines by the coarse they carry (pass the ``B0`` refitted to the cohesive binaries at
    that ``kappa``). ``log_base``: the base the classes' spreads are read in (the scene's)."""
    from meltcast.campaign.runs import reduced_classes
    from meltcast.errors import MeltcastError
    from meltcast.materials import HMX_CLASSES
    from meltcast.models.bridge import BridgeGrid, bond_number
    from meltcast.models.cpm import cpm_packing_density
    from meltcast.models.interaction import BinaryInteraction, load_interaction

    shipped = shipped_reading()
    inter = load_interaction(interaction)
    if B0 is not None:
        inter = BinaryInteraction(inter.r1, inter.n, B0)
    if kappa and not rolling:
        raise MeltcastError("the compaction of carried fines needs the DEM response (rolling 0.1)")
    grid = BridgeGrid(shipped.response, reduced_classes(_hmx(log_base), c), shipped.K, n_bins, span, inter)
    ref = HMX_CLASSES[0].d50_um
    d_true = ref * (grid.d / ref) ** (1.0 / c)  # the bins' true sizes: their Bond numbers
    bo = bond_number(d_true, surface_energy, grid.rho) if surface_energy else np.zeros(grid.d.size)
    if rolling:
        beta = grid.betas_at(bo[None, :], 0.3)[0]
    elif surface_energy:
        raise MeltcastError("the bridge's DEM response is of rolling resistance 0.1; a cohesive scene "
                            "without it has no prediction")
    else:
        beta = np.full(grid.d.size, mono0 * (1.0 + shipped.K) / shipped.K)
    M = inter.matrices(grid.d, beta[None, :], bo[None, :])[0]
    Y = np.array(LINE if blends is None else blends, float) @ grid.W
    if not kappa:
        return cpm_packing_density(Y, beta, M, shipped.K)
    beta0 = grid.betas_at(np.zeros((1, grid.d.size)), 0.3)[0]
    return np.array([carried_phi(y, beta[None], beta0[None], M[None], grid.d, kappa, shipped.K)[0] for y in Y])


#: size exponent -> spheres a run: G-9 (the fewest coarse spheres) keeps 200 / 68 / 50 / ~40 coarse
#: ones at c = 0.25 / 0.4 / 0.45 / 0.5 (``insert.sample_diameters`` counts)
LADDER_N = {0.25: 2500, 0.4: 6000, 0.45: 9000, 0.5: 22000, 0.55: 30000}
LADDER = RES / "bridge_ladder.csv"
#: the ladder with the paper's spreads read as ln (other classes: a dataset of their own)
LADDER_LN = RES / "bridge_ladder_ln.csv"


def _hmx(log_base: float = 10.0):
    """The study's HMX classes with their spreads read in ``log_base`` (10: as shipped)."""
    from meltcast.materials import HMX_CLASSES

    return HMX_CLASSES if log_base == 10.0 else tuple(c.with_(log_base=log_base) for c in HMX_CLASSES)
LINE = ((0.4, 0.5, 0.1), (0.5, 0.3, 0.2), (0.6, 0.1, 0.3))
LADDER_E = 5e7  #: the ladder's contact modulus, Pa (the calibration design's)


def ladder_fidelity(c: float, youngs_modulus: float = LADDER_E, surface_energy: float | None = None,
                    rolling: float = 0.0, log_base: float = 10.0):
    """The ladder's level ``c``: named ``ladder-c<c>``, plus ``-E<modulus>`` for a contact other
    than the default 50 MPa (so rows of two stiffnesses never mix), ``-g<gamma>`` for adhesion
    (the surface energy in J/m^2, every sphere at its true size's Bond number) and ``-r<coef>``
    for rolling resistance, ``-ln`` for spreads read as ln."""
    from meltcast.campaign import Fidelity

    n = LADDER_N.get(c) or int(2500 * (c / 0.25) ** 3)
    name = (f"ladder-c{c:g}" + ("" if youngs_modulus == LADDER_E else f"-E{youngs_modulus:.0e}")
            + ("" if surface_energy is None else f"-g{surface_energy:.2g}") + (f"-r{rolling:g}" if rolling else "")
            + ("" if log_base == 10.0 else "-ln" if log_base == math.e else f"-b{log_base:g}"))
    # a narrower periodic box (3 coarse diameters) for a deeper bed: at 4, G-9 (30 % fines,
    # the fewest coarse spheres) was too shallow for a core at c = 0.4 with 5,000 spheres
    return Fidelity(name, size_exponent=c, n_particles=n, youngs_modulus=youngs_modulus, lateral_dmax=3.0,
                    surface_energy=surface_energy, rolling_friction=rolling)


def _plain_level(level: dict) -> bool:
    """Whether a row of the ladder's table is of the plain scene (no adhesion, no rolling
    resistance, as its runs recorded them; a table written before those keys: plain)."""
    return not level.get("surface_energy") and not level.get("rolling_friction")


def _level(fidelity_name: str) -> float:
    return float(re.search(r"-c([0-9.]+)", fidelity_name).group(1))


def ladder(levels, seeds, workers, youngs_modulus=LADDER_E, checkpoint_dir=None, blends=None,
           resume_any_code=False, surface_energy=None, rolling=0.0, log_base=10.0) -> int:
    from meltcast.campaign import run_campaign
    from meltcast.campaign.dataset import Dataset
    from meltcast.campaign.executor import get_executor

    for x in blends or ():
        if not any(np.allclose(b, x) for b in LINE):
            raise SystemExit(f"bridge.py: blend {x} is not one of the line's {list(LINE)}")
    todo = [np.array(b) for b in LINE if blends is None or any(np.allclose(b, x) for x in blends)]
    ds = Dataset(LADDER if log_base == 10.0 else LADDER_LN)
    ex = get_executor("local", workers)
    try:
        for c in levels:
            fid = ladder_fidelity(c, youngs_modulus, surface_energy, rolling, log_base)
            out = run_campaign(ds, todo, seeds, fid, ex, quiet=False, checkpoint_dir=checkpoint_dir,
                               resume_any_code=resume_any_code,
                               classes=None if log_base == 10.0 else _hmx(log_base))
            print(f"c = {c:g}: {out}")
    finally:
        ex.close()
    return ladder_report()


def ladder_peek(levels, seeds, youngs_modulus, checkpoint_dir, blends=None, surface_energy=None,
                rolling=0.0) -> int:
    """The ladder's runs still in progress, measured from their checkpoints without stepping
    (``pack --peek``): provisional rows, printed and appended to ``bridge_ladder_peek.jsonl``
    (never to the ladder's dataset), with the simulated time and the stop rule's last reading."""
    from meltcast.campaign.runs import checkpoint_path, run_blend

    todo = [np.array(b) for b in LINE if blends is None or any(np.allclose(b, x) for x in blends)]
    out = RES / "bridge_ladder_peek.jsonl"
    found = 0
    for c in levels:
        fid = ladder_fidelity(c, youngs_modulus, surface_energy, rolling)
        for b in todo:
            for s in seeds:
                path = checkpoint_path(checkpoint_dir, b, fid.name, s)
                if not path.exists():
                    continue
                row = run_blend(b, fid, s, threads=1, checkpoint=str(path), peek=True)
                pk = row["peek"]
                row = {k: row[k] for k in ("S-3", "S-2", "S-1", "fidelity", "seed", "phi_core", "phi_bulk",
                                           "cpm_reduced", "cpm_true", "phi_m", "n_particles", "n_steps")}
                row.update(peek=pk, read_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
                with open(out, "a") as f:
                    f.write(json.dumps(row) + "\n")
                found += 1
                last = pk.get("last_reading") or {}
                print(f"{fid.name} {b.tolist()} seed {s}: phi_core {row['phi_core']:.4f} (transferred "
                      f"{row['phi_m']:.4f}; CPM same sizes {row['cpm_reduced']:.4f}) at t = {pk['t']:.3f} s, "
                      f"{'finished' if pk['finished'] else 'unfinished'}, last ke_ratio "
                      f"{last.get('ke_ratio', float('nan')):.2g}")
    if not found:
        print(f"bridge.py: no checkpoint of these runs in {checkpoint_dir}", file=sys.stderr)
        return 1
    return 0


def ladder_report() -> int:
    from meltcast.campaign.dataset import Dataset

    rows = [r for r in Dataset(LADDER).rows() if r["status"] == "ok"] if LADDER.exists() else []
    from meltcast.resources import SHIPPED_DATASET, shipped_path

    if not any(r["fidelity"] == "ladder-c0.25" for r in rows):  # the shipped campaign level (5 MPa, 4 dmax)
        rows += [dict(r, fidelity="ladder-c0.25") for r in Dataset(shipped_path(SHIPPED_DATASET)).rows()
                 if r["status"] == "ok" and r["fidelity"] == "campaign"]
    table = []
    for fid in sorted({r["fidelity"] for r in rows}, key=lambda f: (_level(f), f)):
        per = []
        for b in LINE:
            rr = [r for r in rows if r["fidelity"] == fid and all(abs(r[k] - v) < 1e-6
                                                                  for k, v in zip(("S-3", "S-2", "S-1"), b))]
            per.append(rr)
        if not per[1] or not (per[0] or per[2]):
            continue  # nothing to compare with G-5 yet
        mean = lambda rr, k: float(np.mean([r[k] for r in rr])) if rr else None  # noqa: E731
        d = [mean(rr, "phi_core") for rr in per]
        c = [mean(rr, "cpm_reduced") for rr in per]
        t = [mean(rr, "phi_m") for rr in per]
        whole = all(per)  # curvature and slope need all three; a level still running has G-5 and one more
        settings = json.loads(per[1][0].get("fidelity_settings") or "{}")  # the scene, as its runs recorded it
        r = {"c": _level(fid), "fidelity": fid, "surface_energy": settings.get("surface_energy"),
             "rolling_friction": settings.get("rolling_friction", 0.0), "n_seeds": [len(rr) for rr in per],
             "dem": d, "dem_seeds": [[float(r["phi_core"]) for r in rr] for rr in per], "cpm": c,
             "transferred": t, "complete": whole,
             "dem_curvature": d[1] - (d[0] + d[2]) / 2 if whole else None,
             "dem_slope": d[2] - d[0] if whole else None,
             "cpm_curvature": c[1] - (c[0] + c[2]) / 2 if whole else None,
             "cpm_slope": c[2] - c[0] if whole else None,
             # G-5 over G-9 (measured +0.031): the half of the peak a level without G-1 already shows
             "dem_g5_minus_g9": d[1] - d[2] if per[2] else None,
             "cpm_g5_minus_g9": c[1] - c[2] if per[2] else None,
             "wall_s": float(np.mean([r["wall_s"] for rr in per for r in rr])),
             "n_particles": int(per[1][0]["n_particles"])}
        table.append(r)
        fmt = lambda v: "  n/a  " if v is None else f"{v:+.4f}"  # noqa: E731
        print(f"c {r['c']:.2f} {fid} (N {r['n_particles']}, seeds {r['n_seeds']}): DEM "
              f"{[None if v is None else round(v, 4) for v in d]} curvature {fmt(r['dem_curvature'])} slope "
              f"{fmt(r['dem_slope'])} G-5 - G-9 {fmt(r['dem_g5_minus_g9'])} | CPM same sizes curvature "
              f"{fmt(r['cpm_curvature'])} slope {fmt(r['cpm_slope'])} G-5 - G-9 {fmt(r['cpm_g5_minus_g9'])} | "
              f"{r['wall_s']:.0f} s a run")
    (RES / "bridge_ladder.json").write_text(json.dumps(table, indent=1))
    # the line: the plain scene's 50 MPa levels
    default = [r for r in table if "-E" not in r["fidelity"] and _plain_level(r) and r["complete"]]
    if len(default) >= 2:
        _ladder_chart(default, [r for r in table if "-E" in r["fidelity"] and _plain_level(r)])
    cohesive = cohesive_check([r for r in table if not _plain_level(r)])
    transfer_check([r for r in table if not _plain_level(r) and r["complete"]], cohesive)
    return 0


def cohesive_check(table: list[dict]) -> list[dict]:
    """The ternary check of the bridge's cohesive part: each ladder level run with rolling
    resistance (and adhesion, every sphere at its true size's Bond number) against
    :func:`ladder_bridge` at the same scene, with the shipped interaction and with de Larrard's.
    Writes ``bridge_ladder_cohesive.json`` and ``docs/figures/dem_bridge_ladder_cohesive.png``."""
    out = []
    for r in table:
        g, roll = r["surface_energy"], r["rolling_friction"]
        if g and not roll:
            print(f"cohesive ternary check {r['fidelity']}: no prediction (the bridge's DEM response is of "
                  "rolling resistance 0.1)")
            continue
        row = {"fidelity": r["fidelity"], "c": r["c"], "surface_energy": g, "rolling_friction": roll,
               "n_seeds": r["n_seeds"], "dem": r["dem"], "complete": r["complete"], "wall_s": r["wall_s"]}
        dem = np.array([np.nan if v is None else v for v in r["dem"]])
        for tag, kw in (("shipped", {}), ("cpm", {"interaction": "cpm"}), ("no_loosening", {"B0": math.inf})):
            P = ladder_bridge(r["c"], g, roll, **kw)
            ok = np.isfinite(dem)
            row[tag] = P.tolist()
            row[f"{tag}_error"] = (P - dem).tolist()
            row[f"{tag}_rms"] = float(np.sqrt(np.mean((P[ok] - dem[ok]) ** 2)))
            # the shape alone: the error less its mean over the line (a level offset is what the
            # calibration's offset takes up)
            e = P[ok] - dem[ok]
            row[f"{tag}_shape_rms"] = float(np.sqrt(np.mean((e - e.mean()) ** 2)))
            row[f"{tag}_curvature"] = float(P[1] - (P[0] + P[2]) / 2)
            row[f"{tag}_slope"] = float(P[2] - P[0])
        row["dem_curvature"], row["dem_slope"] = r["dem_curvature"], r["dem_slope"]
        out.append(row)
        fmt = lambda v: "  n/a  " if v is None else f"{v:+.4f}"  # noqa: E731
        shown = " / ".join("-" if not np.isfinite(v) else f"{v:.3f}" for v in dem)
        print(f"cohesive ternary check {r['fidelity']}: DEM {shown} "
              f"(curvature {fmt(row['dem_curvature'])}, slope {fmt(row['dem_slope'])}) | shipped bridge "
              f"{' / '.join(f'{v:.3f}' for v in row['shipped'])} RMS {row['shipped_rms']:.3f} (curvature "
              f"{row['shipped_curvature']:+.4f}, slope {row['shipped_slope']:+.4f}; shape {row['shipped_shape_rms']:.3f}) "
              f"| de Larrard's functions RMS {row['cpm_rms']:.3f} (shape {row['cpm_shape_rms']:.3f}) | shipped without "
              f"the cohesive loosening RMS {row['no_loosening_rms']:.3f} (shape {row['no_loosening_shape_rms']:.3f})")
    if out:
        (RES / "bridge_ladder_cohesive.json").write_text(json.dumps(out, indent=1))
        _cohesive_chart(out)
    return out


def _scene_label(r: dict) -> str:
    """A rolling ladder level in a legend: its compression, adhesion and rolling resistance."""
    g = r["surface_energy"]
    return (f"c {r['c']:g}, " + ("no adhesion" if not g else f"gamma {g:.2g} J/m^2")
            + f", rolling {r['rolling_friction']:g}")


def transfer_check(table: list[dict], cohesive: list[dict], n_boot: int = 1000, seed: int = 0) -> list[dict]:
    """What-if of design (b) with the bridge as the carrier: the measured line's leave-one-out
    error of the shipped calibration when the bridge's shape at G-1, G-5 and G-9 is corrected by
    its miss on the cohesive ternary DEM of one ladder level,

        Phi(true) = bridge(true; theta) + delta,   delta = DEM(c) - bridge(c)   (each blend),

    with ``bridge(c)`` the bridge at the scene (:func:`ladder_bridge`, its recorded adhesion and
    rolling resistance). This is the campaign's transfer (CPM(true) + DEM(c) - CPM(c)) with the
    bridge, which carries the Bond numbers and the void filling of the true sizes, in the place
    of the plain CPM; it assumes that the bridge's miss at level c is its miss at the true sizes,
    and ``delta`` is known only at the ladder's three blends (so nothing here can be shipped: the
    nine blends and the simplex would need the scene run there). ``delta`` does not depend on the
    parameters, so the corrected model's leave-one-out equals that of the calibration fitted to
    ``measured - delta``, which is how it is computed (the same fit, discrepancy GP and its
    ``gp_std`` choice, as the shipped calibration). The seeds' scatter is carried by a bootstrap
    (each blend's seeds resampled with replacement; ``n_boot`` draws, seeded): the 16-84 %
    range of the LOO RMS. Writes ``bridge_transfer.json`` and ``docs/figures/dem_bridge_transfer.png``."""
    pred = {r["fidelity"]: np.array(r["shipped"]) for r in cohesive}
    todo = [r for r in table if r["fidelity"] in pred]
    if not todo:
        return []
    Xm, ym = _measured()
    shipped = shipped_reading()

    def loo(shift):
        out = shipped.refit(Xm, ym - shift).loo()
        return out["loo_rmse"], [e["error"] for e in out["loo"]]

    base, base_err = loo(np.zeros(3))
    rng = np.random.default_rng(seed)
    out = []
    for r in todo:
        seeds = [np.array(v) for v in r["dem_seeds"]]
        dem = np.array([v.mean() for v in seeds])
        se = np.array([v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else math.nan for v in seeds])
        delta = dem - pred[r["fidelity"]]
        rmse, err = loo(delta)
        boot = [loo(np.array([rng.choice(v, v.size).mean() for v in seeds]) - pred[r["fidelity"]])[0]
                for _ in range(n_boot if min(v.size for v in seeds) > 1 else 0)]
        row = {"fidelity": r["fidelity"], "c": r["c"], "surface_energy": r["surface_energy"],
               "rolling_friction": r["rolling_friction"], "n_seeds": [int(v.size) for v in seeds],
               "dem": dem.tolist(), "dem_se": se.tolist(), "bridge_at_scene": pred[r["fidelity"]].tolist(),
               "delta": delta.tolist(), "delta_curvature": float(delta[1] - (delta[0] + delta[2]) / 2),
               "delta_slope": float(delta[2] - delta[0]), "loo_rmse": rmse, "loo_errors": err,
               "loo_rmse_boot_16_84": [float(np.percentile(boot, 16)), float(np.percentile(boot, 84))] if boot else None}
        out.append(row)
        band = ("" if not boot else f" (seeds' bootstrap 16-84 %: {row['loo_rmse_boot_16_84'][0]:.4f}-"
                f"{row['loo_rmse_boot_16_84'][1]:.4f})")
        print(f"transfer what-if {r['fidelity']} (seeds {row['n_seeds']}): delta "
              f"{' / '.join(f'{v:+.4f}' for v in delta)} (curvature {row['delta_curvature']:+.4f}, slope "
              f"{row['delta_slope']:+.4f}) -> LOO {rmse:.4f}{band}, errors {' / '.join(f'{v:+.4f}' for v in err)}; "
              f"shipped LOO {base:.4f}")
    (RES / "bridge_transfer.json").write_text(json.dumps({"shipped_loo_rmse": base, "shipped_loo_errors": base_err,
                                                          "levels": out, "n_boot": n_boot, "seed": seed}, indent=1))
    _transfer_chart(out, base, base_err)
    return out


def _transfer_chart(out: list[dict], base: float, base_err: list[float]) -> None:
    """The LOO error at each measured blend, shipped against corrected by each level's delta
    (left), and the deltas with the seeds' standard errors (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(3)
    names = ["G-1 40:50:10", "G-5 50:30:20", "G-9 60:10:30"]
    fig, axs = plt.subplots(1, 2, figsize=(12, 6.2))
    n = len(out) + 1
    wdt = 0.8 / n
    axs[0].bar(x - 0.4 + wdt / 2, base_err, wdt, color="0.5", label=f"shipped bridge (LOO {base:.4f})")
    for k, r in enumerate(sorted(out, key=lambda r: (r["c"], r["surface_energy"] or 0.0))):
        lab = f"{_scene_label(r)}, seeds {min(r['n_seeds'])}"
        band = r["loo_rmse_boot_16_84"]
        tag = f" (LOO {r['loo_rmse']:.4f}" + (f", {band[0]:.3f}-{band[1]:.3f}" if band else "") + ")"
        axs[0].bar(x - 0.4 + (k + 1.5) * wdt, r["loo_errors"], wdt, color=f"C{k}", label=lab + tag)
        se = np.nan_to_num(np.array(r["dem_se"], float))
        axs[1].errorbar(x + 0.05 * (k - len(out) / 2), r["delta"], yerr=se, fmt="o-", color=f"C{k}", capsize=3,
                        label=lab)
    axs[0].axhspan(-0.012, 0.012, color="g", alpha=0.08, label="+-0.012 (the LOO goal, as RMS)")
    axs[0].set_ylabel("leave-one-out error (predicted - measured)")
    axs[0].set_title("each measured blend predicted from the other two", fontsize=9)
    axs[1].axhline(0.0, color="k", lw=0.8)
    axs[1].set_ylabel("delta = DEM(c) - bridge(c)")
    axs[1].set_title("the bridge's miss on the rolling ternary DEM (+- the seeds' standard error)", fontsize=9)
    for ax in axs:
        ax.set_xticks(x, names)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    fig.suptitle("What-if: the shipped calibration with its shape corrected by the ternary DEM's miss", fontsize=10)
    fig.tight_layout()
    fig.savefig(FIGS / "dem_bridge_transfer.png", dpi=120)


def _cohesive_chart(out: list[dict]) -> None:
    """DEM (markers) against the shipped bridge (dashed) and de Larrard's functions (dotted) on
    the measured line, one colour per scene; the measured tapped densities for the shape."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(3)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    for k, r in enumerate(sorted(out, key=lambda r: (r["c"], r["surface_energy"] or 0.0))):
        lab = _scene_label(r)
        col = f"C{k}"
        dem = np.array([np.nan if v is None else v for v in r["dem"]])
        axs[0].plot(x, dem, "o-", color=col, label=f"DEM: {lab}")
        axs[0].plot(x, r["shipped"], "--", color=col, label="shipped bridge, same scene")
        axs[0].plot(x, r["cpm"], ":", color=col)
        axs[1].plot(x, dem - np.nanmean(dem), "o-", color=col, label=f"DEM: {lab}")
        axs[1].plot(x, np.array(r["shipped"]) - np.mean(r["shipped"]), "--", color=col)
    meas = np.array([MEASURED["G-1"], MEASURED["G-5"], MEASURED["G-9"]])
    axs[1].plot(x, meas - meas.mean(), "kD-", label="measured (tapped), true sizes")
    for ax in axs:
        ax.set_xticks(x, ["G-1 40:50:10", "G-5 50:30:20", "G-9 60:10:30"])
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("phi (core)")
    axs[0].set_title("ternary DEM (markers), shipped bridge (dashed), de Larrard's functions (dotted)", fontsize=9)
    axs[1].set_ylabel("phi minus the line's mean")
    axs[1].set_title("the shape along the line", fontsize=9)
    axs[0].legend(fontsize=7)
    axs[1].legend(fontsize=7)
    fig.suptitle("Cohesion in a ternary DEM on the measured line: does the bridge's cohesive part hold?", fontsize=10)
    fig.tight_layout()
    fig.savefig(FIGS / "dem_bridge_ladder_cohesive.png", dpi=120)


def _ladder_chart(table, stiffer=()) -> None:
    """The ladder at the default modulus as lines; levels run with another modulus (``stiffer``,
    e.g. c = 0.5 at 500 MPa, where 50 MPa failed the overlap guard) as open markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meltcast.models import CPMModel

    t = CPMModel().predict(np.array(LINE))
    meas = [MEASURED["G-1"], MEASURED["G-5"], MEASURED["G-9"]]
    c = [r["c"] for r in table]
    fig, axs = plt.subplots(1, 4, figsize=(18, 4.2))
    for ax, key, lab, m, tr in ((axs[0], "curvature", "curvature  Phi(G-5) - mean(G-1, G-9)",
                                 meas[1] - (meas[0] + meas[2]) / 2, t[1] - (t[0] + t[2]) / 2),
                                (axs[1], "slope", "slope  Phi(G-9) - Phi(G-1)", meas[2] - meas[0], t[2] - t[0]),
                                (axs[3], "g5_minus_g9", "Phi(G-5) - Phi(G-9)", meas[1] - meas[2], t[1] - t[2])):
        ax.plot(c, [r[f"dem_{key}"] for r in table], "o-", label="DEM pour (spheres, no adhesion)")
        ax.plot(c, [r[f"cpm_{key}"] for r in table], "s--", label="CPM at the same compressed sizes")
        for r in stiffer:
            if r[f"dem_{key}"] is None:  # a level still running (G-1 missing)
                continue
            e = r["fidelity"].split("-E")[1]
            ax.plot([r["c"]], [r[f"dem_{key}"]], "o", mfc="none", color="C0", ms=9, label=f"DEM, E = {e} Pa")
            ax.plot([r["c"]], [r[f"cpm_{key}"]], "s", color="C1")  # the CPM knows no modulus
        ax.plot([1.0], [tr], "D", color="C1", label="CPM at the true sizes (c = 1)")
        ax.axhline(m, color="k", lw=1, ls=":", label="measured (tapped)")
        ax.set_xlabel("size exponent c (S-3/S-1 ratio 42^c)")
        ax.set_ylabel(lab)
        ax.set_xlim(0.2, 1.05)
        ax.legend(fontsize=7)
    for i, (name, col) in enumerate(zip(("G-1", "G-5", "G-9"), ("C0", "C3", "C2"))):
        axs[2].plot(c, [r["dem"][i] for r in table], "o-", color=col, label=f"{name} DEM")
        axs[2].plot(c, [r["cpm"][i] for r in table], "s--", color=col, alpha=0.6, label=f"{name} CPM")
        for r in stiffer:
            if r["dem"][i] is None:
                continue
            axs[2].plot([r["c"]], [r["dem"][i]], "o", mfc="none", color=col, ms=9)
            axs[2].plot([r["c"]], [r["cpm"][i]], "s", color=col, alpha=0.6)
    axs[2].set_xlabel("size exponent c")
    axs[2].set_ylabel("phi (core)")
    axs[2].legend(fontsize=7, ncol=2)
    axs[2].set_title("the three blends", fontsize=9)
    fig.suptitle("The measured line at less compressed sizes: does the DEM's peak sharpen faster than the CPM's?",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(FIGS / "dem_bridge_ladder.png", dpi=120)


def _line_means(rows, fid):
    """Mean phi_core and the seeds' values of G-1, G-5, G-9 for one fidelity's rows."""
    per = [[float(r["phi_core"]) for r in rows if r["fidelity"] == fid
            and all(abs(float(r[k]) - v) < 1e-6 for k, v in zip(("S-3", "S-2", "S-1"), b))] for b in LINE]
    return [float(np.mean(v)) if v else None for v in per], per


def spread_ladder_check() -> list[dict]:
    """The ternary DEM of the ladder with the spreads read as ln beside the same scene read as
    log10: the DEM's difference against the bridge's (``bridge_ladder_ln_predictions.txt`` holds
    the expectation, committed before the runs)."""
    from meltcast.campaign.dataset import Dataset

    if not LADDER_LN.exists():
        return []
    ln_rows = [r for r in Dataset(LADDER_LN).rows() if r["status"] == "ok"]
    rows = [r for r in Dataset(LADDER).rows() if r["status"] == "ok"]
    out = []
    for fid in sorted({r["fidelity"] for r in ln_rows}):
        base_fid = fid.removesuffix("-ln")
        d_ln, s_ln = _line_means(ln_rows, fid)
        d10, s10 = _line_means(rows, base_fid)
        settings = json.loads(next(r for r in ln_rows if r["fidelity"] == fid).get("fidelity_settings") or "{}")
        c, g, rr = settings["size_exponent"], settings.get("surface_energy"), settings.get("rolling_friction", 0.0)
        b10, bln = ladder_bridge(c, g, rr), ladder_bridge(c, g, rr, log_base=math.e)
        dem_diff = [None if a is None or b is None else a - b for a, b in zip(d_ln, d10)]
        br_diff = (bln - b10).tolist()
        miss = [None if v is None else v - w for v, w in zip(dem_diff, br_diff)]
        out.append({"fidelity": fid, "c": c, "surface_energy": g, "rolling_friction": rr,
                    "dem_ln": d_ln, "dem_ln_seeds": s_ln, "dem_log10": d10, "dem_log10_seeds": s10,
                    "bridge_ln": bln.tolist(), "bridge_log10": b10.tolist(), "dem_difference": dem_diff,
                    "bridge_difference": br_diff, "difference_miss": miss,
                    "within_0.005": all(m is not None and abs(m) <= 0.005 for m in miss)})
        f = lambda v: "  n/a  " if v is None else f"{v:+.4f}"  # noqa: E731
        print(f"{fid}: DEM ln - log10 {' / '.join(f(v) for v in dem_diff)}   bridge {' / '.join(f(v) for v in br_diff)}"
              f"   seeds {[len(v) for v in s_ln]}")
    return out


def _mixture(parts, weights):
    """Mean and std of a mixture of Gaussians ``parts = [(mean, std), ...]`` (arrays alike)."""
    m = sum(w * p[0] for p, w in zip(parts, weights))
    v = sum(w * (p[1] ** 2 + p[0] ** 2) for p, w in zip(parts, weights)) - m**2
    return m, np.sqrt(np.maximum(v, 0.0))


def _weights(logz: list[float], prior: list[float]) -> list[float]:
    """The readings' weights, prior times evidence (``BridgeMixture``'s rule)."""
    from meltcast.models.bridge import BridgeMixture

    p = np.asarray(prior, float)
    return BridgeMixture._weights(logz, p / p.sum()).tolist()


def spread_base() -> int:
    """log10 against ln spreads under the shipped bridge (module docstring)."""
    import dataclasses

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meltcast.materials import Blend
    from meltcast.models.bridge import GP_STDS, BridgeCalibration

    shipped = shipped_reading()
    Xm, ym = _measured()
    refs = Blend.references()
    XR = np.array([r.mass_fractions for r in refs])
    names = [r.name for r in refs]
    readings = {"log10": 10.0, "ln": math.e}

    def calibration(base, X, y, prior=None, K=None):
        return BridgeCalibration(shipped.response, K=shipped.K if K is None else K, prior=prior or shipped.prior,
                                 classes=_hmx(base),
                                 n_bins=shipped.n_bins, span=shipped.span,
                                 interaction=shipped.interaction).fit(X, y, source="science.md")

    cals = {k: calibration(b, Xm, ym) for k, b in readings.items()}
    if abs(cals["log10"].loo()["loo_rmse"] - shipped.loo()["loo_rmse"]) > 1e-12:
        _fail("the log10 reading does not reproduce the shipped bridge's LOO; the shipped file is stale")
    out: dict = {"note": "the shipped bridge (response, interaction, K, prior) calibrated to G-1, G-5, G-9 with the "
                         "paper's spreads read as log10 (shipped) and as ln", "readings": {}}
    nine = {k: cal.predict(XR, return_std=True) for k, cal in cals.items()}  # (mean, std) a reading
    for k, cal in cals.items():
        loo = cal.loo()
        mean, sd = nine[k]
        shape = cal.grid.predict(cal._mass_to_volume(XR), prepared=cal._at(cal.keep_)) @ cal.keep_w_
        g = np.linspace(0, 1, 51)
        G = np.array([(a, b, 1 - a - b) for a in g for b in g if a + b <= 1 + 1e-9]).clip(0, 1)
        pg = cal.predict(G)
        out["readings"][k] = {
            "posterior": cal.posterior_summary(), "gp_std": cal.gp_std_, "log_evidence": cal.log_evidence(),
            "loo_rmse": loo["loo_rmse"], "loo": [e["error"] for e in loo["loo"]],
            "nine": {n: {"phi_m": float(m), "std": float(s)} for n, m, s in zip(names, mean, sd)},
            "ranking_calibrated": [names[i] for i in np.argsort(-mean)],
            "ranking_dem_shape": [names[i] for i in np.argsort(-shape)],
            "grid_optimum_mean": {"blend": G[int(np.argmax(pg))].round(3).tolist(), "phi_m": float(pg.max())}}
    out["equal_gp_std"] = []
    for gs in GP_STDS[:4]:
        row = {"gp_std": gs}
        for k, b in readings.items():
            c = calibration(b, Xm, ym, dataclasses.replace(shipped.prior, gp_std=gs))
            row[k] = {"log_evidence": c.log_evidence(), "loo_rmse": c.loo()["loo_rmse"]}
        row["bayes_factor_ln"] = math.exp(row["ln"]["log_evidence"] - row["log10"]["log_evidence"])
        out["equal_gp_std"].append(row)
    z = [cals[k].log_evidence() for k in readings]
    out["bayes_factor_ln"] = math.exp(z[1] - z[0])
    # robustness: both readings over the compaction indices of the tapping protocols
    out["by_K"] = []
    for K in (4.1, 4.75, 6.0, 9.0):
        row = {"K": K}
        for k, b in readings.items():
            c = calibration(b, Xm, ym, K=K)
            row[k] = {"loo_rmse": c.loo()["loo_rmse"], "log_evidence": c.log_evidence(), "gp_std": c.gp_std_}
        out["by_K"].append(row)
    # model averaging, and its leave-one-out: the weights and both calibrations refitted on two
    held = []  # per left-out blend: each reading refitted on the other two (its log evidence, prediction)
    for i in range(ym.size):
        tr = np.arange(ym.size) != i
        sub = [cals[k].refit(Xm[tr], ym[tr]) for k in readings]
        held.append(([c.log_evidence() for c in sub], [c.predict(Xm[i : i + 1], return_std=True) for c in sub]))
    out["averaged"] = []
    for prior_ln in (0.5, 0.25):
        prior = [1 - prior_ln, prior_ln]
        w = _weights(z, prior)
        m, sd = _mixture([nine[k] for k in readings], w)
        errs, nested_w = [], []
        for i, (logz, parts) in enumerate(held):
            wi = _weights(logz, prior)
            mi, _ = _mixture(parts, wi)
            errs.append(float(mi[0] - ym[i]))
            nested_w.append(wi[1])
        out["averaged"].append({"prior_ln": prior_ln, "weight_ln": w[1],
                                "nine": {n: {"phi_m": float(a), "std": float(b)} for n, a, b in zip(names, m, sd)},
                                "loo": errs, "loo_rmse": float(np.sqrt(np.mean(np.square(errs)))),
                                "loo_weight_ln": nested_w})
    out["ladder_check"] = spread_ladder_check()
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_spread_base.json").write_text(json.dumps(out, indent=1))
    for k, r in out["readings"].items():
        print(f"{k:5s}: log evidence {r['log_evidence']:.3f} (gp_std {r['gp_std']:g})  LOO {r['loo_rmse']:.4f} "
              f"({', '.join(f'{e:+.4f}' for e in r['loo'])})  optimum {r['grid_optimum_mean']['blend']}")
    print(f"Bayes factor ln : log10 = {out['bayes_factor_ln']:.2f}")
    for row in out["equal_gp_std"]:
        print(f"  gp_std {row['gp_std']:<5g}: log10 {row['log10']['log_evidence']:.3f} / LOO {row['log10']['loo_rmse']:.4f}"
              f"   ln {row['ln']['log_evidence']:.3f} / LOO {row['ln']['loo_rmse']:.4f}   BF {row['bayes_factor_ln']:.2f}")
    for row in out["by_K"]:
        print(f"  K {row['K']:<4g}: LOO log10 {row['log10']['loo_rmse']:.4f} (log evidence {row['log10']['log_evidence']:.2f})"
              f"   ln {row['ln']['loo_rmse']:.4f} ({row['ln']['log_evidence']:.2f})")
    for a in out["averaged"]:
        print(f"averaged, prior P(ln) {a['prior_ln']:g}: weight of ln {a['weight_ln']:.2f}; LOO {a['loo_rmse']:.4f} "
              f"({', '.join(f'{e:+.4f}' for e in a['loo'])}; ln's weight on two {', '.join(f'{v:.2f}' for v in a['loo_weight_ln'])})")
    # chart: (a) the nine blends under each reading and averaged, (b) the LOO errors
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axs[0]
    xs = np.arange(len(names))
    series = [(f"log10 (shipped; LOO {out['readings']['log10']['loo_rmse']:.3f})", out["readings"]["log10"]["nine"]),
              (f"ln (LOO {out['readings']['ln']['loo_rmse']:.3f}, the reading picked on all three)",
               out["readings"]["ln"]["nine"]),
              (f"averaged, even prior (LOO {out['averaged'][0]['loo_rmse']:.3f}, weights refitted on two)",
               out["averaged"][0]["nine"])]
    for j, (lab, d) in enumerate(series):
        ax.errorbar(xs + (j - 1) * 0.2, [d[n]["phi_m"] for n in names], yerr=[d[n]["std"] for n in names],
                    fmt="o", ms=4, capsize=2, label=lab)
    mi = [names.index(n) for n in MEASURED]
    ax.plot(mi, list(MEASURED.values()), "k*", ms=11, label="measured (tapped)")
    ax.set_xticks(xs, names)
    ax.set_ylabel("Phi_m (calibrated, +- std)")
    ax.set_title("(a) the nine blends by the reading of the spreads", fontsize=9)
    ax.legend(fontsize=7)
    ax = axs[1]
    bars = [("log10", out["readings"]["log10"]["loo"]), ("ln (picked on all three)", out["readings"]["ln"]["loo"]),
            ("averaged, even prior", out["averaged"][0]["loo"]), ("averaged, 1:3 against ln", out["averaged"][1]["loo"])]
    for j, (lab, e) in enumerate(bars):
        ax.bar(np.arange(3) + (j - 1.5) * 0.2, e, width=0.2, label=lab)
    ax.axhline(0, color="k", lw=0.6)
    for v in (0.012, -0.012):
        ax.axhline(v, color="grey", ls=":", lw=0.8)
    ax.set_xticks(range(3), list(MEASURED))
    ax.set_ylabel("leave-one-out error (predicted - measured)")
    ax.set_title("(b) each measured blend predicted from the other two", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_spread_base.png", dpi=120)
    return 0


def _fail(message: str) -> None:
    """Bad input: one line on stderr and exit status 2, as the meltcast commands give it."""
    print(f"bridge.py: {message}", file=sys.stderr)
    sys.exit(2)


def main() -> int:
    from meltcast.hugepages import reexec

    # huge pages for the DEM arrays, as the meltcast commands have (MELTCAST_HUGEPAGES=0: without)
    reexec(sys.argv[1:], script=__file__)
    import signal

    # Ctrl-C (SIGINT) stops a run cleanly, its checkpoint written, even where the shell started
    # this script in the background with SIGINT ignored (as the meltcast campaign command does)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    b = sub.add_parser("binary")
    b.add_argument("--coarse", type=float, required=True, help="coarse volume fraction")
    b.add_argument("--n-coarse", type=int, default=120)
    b.add_argument("--ratio", type=float, default=7.5)
    b.add_argument("--t-max", type=float, default=0.3)
    b.add_argument("--youngs-modulus", type=float, default=5e7)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--bond-number", type=float, default=None, help="the fines' Bond number (default: no adhesion)")
    b.add_argument("--rolling-friction", type=float, default=None, help="default 0.1 with adhesion, else 0")
    b.add_argument("--lateral-mm", type=float, default=4.0, help="width of the periodic box, mm")
    b.add_argument("--taps", type=int, default=0, help="then tap this many times (3 mm drops; default 0: poured)")
    b.add_argument("--checkpoint", type=Path, default=None,
                   help="keep the run's state in this file every few minutes; the same command resumes it")
    sub.add_parser("ceiling")
    sub.add_parser("sensitivity")
    sub.add_parser("spread-base")
    bs = sub.add_parser("binaries")
    bs.add_argument("--ship", action="store_true",
                    help="also write the fitted interaction to surrogate/hmx_interaction.json (what meltcast ships)")
    bs.add_argument("--markdown", action="store_true", help="also print the runs' table for docs/validation.md")
    lad = sub.add_parser("ladder")
    lad.add_argument("--levels", default="0.25,0.4,0.45")
    lad.add_argument("--seeds", default="1")
    lad.add_argument("--workers", type=int, default=2)
    lad.add_argument("--report", action="store_true", help="only the table of the runs so far")
    lad.add_argument("--youngs-modulus", type=float, default=LADDER_E, help="contact modulus, Pa (default 50 MPa)")
    lad.add_argument("--blends", default=None, help="only these of G-1, G-5, G-9, e.g. '0.6:0.1:0.3'")
    lad.add_argument("--checkpoint-dir", type=Path, default=None,
                     help="keep each run's state here (a killed run resumes where it was)")
    lad.add_argument("--peek", action="store_true",
                     help="measure the runs in --checkpoint-dir as they stand (provisional; nothing is stepped)")
    lad.add_argument("--surface-energy", type=float, default=None,
                     help="adhesion, J/m^2 (every sphere at its true size's Bond number; default none)")
    lad.add_argument("--rolling-friction", type=float, default=0.0, help="rolling resistance (default 0)")
    lad.add_argument("--log-base", type=float, default=10.0,
                     help="read the paper's spreads in this base (default 10; 2.718281828459045 for ln: "
                          "rows go to benchmarks/results/bridge_ladder_ln.csv)")
    lad.add_argument("--resume-any-code", action="store_true",
                     help="resume checkpoints that other DEM sources wrote (the rows' version lists the codes)")
    r = sub.add_parser("report")
    r.add_argument("--runs", type=Path, default=ROOT / "surrogate" / "hmx_calibration_runs.jsonl")
    r.add_argument("--interaction", default="shipped", help="shipped (default), cpm (de Larrard's) or FILE.json")
    a = ap.parse_args()
    if a.what == "binary":
        try:
            row = binary(a.coarse, a.n_coarse, a.ratio, a.t_max, a.youngs_modulus, a.seed, a.bond_number,
                         a.rolling_friction, a.lateral_mm, a.taps, a.checkpoint)
        except KeyboardInterrupt:
            if a.checkpoint is None:
                kept = "nothing was kept (no --checkpoint)"
            elif a.checkpoint.is_file():
                kept = f"{a.checkpoint} holds the run so far, the same command resumes it"
            else:
                kept = f"nothing was kept (interrupted before the first write of {a.checkpoint})"
            print(f"bridge.py: interrupted; {kept}", file=sys.stderr)
            return 130
        RES.mkdir(parents=True, exist_ok=True)
        with open(BINARY, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row))
        return 0
    if a.what == "ceiling":
        return ceiling()
    if a.what == "sensitivity":
        return sensitivity()
    if a.what == "spread-base":
        return spread_base()
    if a.what == "binaries":
        return binaries(ship=a.ship, markdown=a.markdown)
    if a.what == "ladder":
        if a.report:
            return ladder_report()
        if a.resume_any_code and not a.checkpoint_dir:
            _fail("--resume-any-code resumes the checkpoints of a --checkpoint-dir DIR; none was given")
        blends = None if a.blends is None else [[float(v) for v in b.split(":")] for b in a.blends.split(",")]
        levels, seeds = [float(v) for v in a.levels.split(",")], [int(v) for v in a.seeds.split(",")]
        if a.peek:
            if a.log_base != 10.0:
                _fail("--peek reads the ladder's log10 scenes only")
            if not a.checkpoint_dir:
                _fail("--peek reads the checkpoints of a --checkpoint-dir DIR; none was given")
            return ladder_peek(levels, seeds, a.youngs_modulus, a.checkpoint_dir, blends, a.surface_energy,
                               a.rolling_friction)
        if a.log_base not in (10.0, math.e):
            _fail(f"--log-base {a.log_base!r} must be 10 or e (2.718281828459045)")
        return ladder(levels, seeds, a.workers, a.youngs_modulus, a.checkpoint_dir, blends, a.resume_any_code,
                      a.surface_energy, a.rolling_friction, a.log_base)
    return report(a.runs, a.interaction)


if __name__ == "__main__":
    from meltcast.errors import MeltcastError

    try:
        sys.exit(main())
    except MeltcastError as e:  # bad input: one line, as the meltcast commands give it; nothing written
        _fail(str(e))
