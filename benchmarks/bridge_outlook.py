"""How likely the shipped bridge is to pass the held-out check, by its own predictive distribution.

    python benchmarks/bridge_outlook.py [--draws 20000] [--seed 0]

Issue 14 will be judged on six measured blends we do not have (G-2, G-3, G-4, G-6, G-7, G-8):
a mean absolute error of at most 0.012 over the six (goal 0.006) and a Spearman coefficient of
at least 0.8 over all nine (the three measured ones at their measured values). The calibrated
bridge (``meltcast.models.bridge.BridgeCalibration``) gives a joint predictive distribution for
the six, conditioned on the three: the posterior mixture over the parameters and the
discrepancy GP's conditional covariance (``BridgeCalibration.sample``), plus the repeatability
of a tapped density (the prior's ``noise_std``, 0.005) for a measured value. Drawing the six
measurements from it and scoring the point predictions against each draw gives the probability
of passing *if that distribution is right*. Nothing here changes a prediction, and nothing is
fitted to the draws; it says how much the check is in doubt, and how much of the doubt is the
reading of the paper's spreads (log10, shipped; ln; the two averaged by their evidence at even
prior odds, as ``bridge.py spread-base`` weighs them): each reading's predictions are scored
against each reading's draws.

Writes ``benchmarks/results/bridge_outlook.json`` and ``docs/figures/dem_bridge_outlook.png``.
The check itself is the one thing this cannot replace: a predictive distribution fitted to
three collinear blends is only as honest as its discrepancy prior off that line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
FIGS = ROOT / "docs" / "figures"
sys.path.insert(0, str(ROOT / "benchmarks"))

HELD_BACK = ("G-2", "G-3", "G-4", "G-6", "G-7", "G-8")
MAE_PASS, MAE_GOAL, RHO_PASS = 0.012, 0.006, 0.8


def spearman_rows(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Spearman's coefficient of ``pred (k,)`` against every row of ``truth (n, k)`` (no ties:
    continuous draws), from the rank correlation formula 1 - 6 sum d^2 / (k (k^2 - 1))."""
    k = pred.size
    rp = np.argsort(np.argsort(pred)).astype(float)
    rt = np.argsort(np.argsort(truth, axis=1), axis=1).astype(float)
    return 1.0 - 6.0 * ((rt - rp) ** 2).sum(axis=1) / (k * (k * k - 1))


def score(pred9: np.ndarray, draws6: np.ndarray, measured3: np.ndarray, i6, i3) -> dict:
    """The check's two numbers for each draw of the six, and their summary."""
    mae = np.abs(draws6 - pred9[i6]).mean(axis=1)
    truth = np.empty((draws6.shape[0], pred9.size))
    truth[:, i6] = draws6
    truth[:, i3] = measured3
    rho = spearman_rows(pred9, truth)
    return {"mae_median": float(np.median(mae)), "mae_16_84": np.percentile(mae, [16, 84]).tolist(),
            "p_mae_pass": float(np.mean(mae <= MAE_PASS)), "p_mae_goal": float(np.mean(mae <= MAE_GOAL)),
            "rho_median": float(np.median(rho)), "p_rho_pass": float(np.mean(rho >= RHO_PASS)),
            "p_pass": float(np.mean((mae <= MAE_PASS) & (rho >= RHO_PASS))),
            "p_g5_top": float(np.mean(np.argmax(truth, axis=1) == list(NAMES).index("G-5"))),
            "_mae": mae, "_rho": rho}


def main() -> int:
    from bridge import MEASURED, _hmx, _measured, _weights

    from meltcast.materials import Blend
    from meltcast.models.bridge import BridgeCalibration, load_bridge

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.draws < 100:
        print(f"bridge_outlook.py: --draws {a.draws} must be at least 100", file=sys.stderr)
        return 2
    shipped = load_bridge()
    Xm, ym = _measured()
    refs = Blend.references()
    if tuple(r.name for r in refs) != NAMES:
        raise RuntimeError(f"the reference blends are {[r.name for r in refs]}, this script expects {NAMES}")
    XR = np.array([r.mass_fractions for r in refs])
    i6 = [NAMES.index(n) for n in HELD_BACK]
    i3 = [NAMES.index(n) for n in MEASURED]
    cals = {"log10": shipped,
            "ln": BridgeCalibration(shipped.response, K=shipped.K, prior=shipped.prior, classes=_hmx(math.e),
                                    n_bins=shipped.n_bins, span=shipped.span,
                                    interaction=shipped.interaction).fit(Xm, ym, source="science.md")}
    z = [cals["log10"].log_evidence(), cals["ln"].log_evidence()]
    w_ln = _weights(z, [0.5, 0.5])[1]
    w_ln13 = _weights(z, [0.75, 0.25])[1]  # 1:3 against ln, as spread-base's second prior
    preds = {k: c.predict(XR) for k, c in cals.items()}
    preds["averaged"] = (1 - w_ln) * preds["log10"] + w_ln * preds["ln"]
    preds["averaged 1:3"] = (1 - w_ln13) * preds["log10"] + w_ln13 * preds["ln"]
    draws = {k: c.sample(XR[i6], a.draws, seed=a.seed + j, measurement=True) for j, (k, c) in enumerate(cals.items())}
    pick = np.random.default_rng(a.seed + 99).random(a.draws) < w_ln
    draws["averaged"] = np.where(pick[:, None], draws["ln"], draws["log10"])
    out = {"note": "the shipped bridge's chance of passing the held-out check (MAE <= 0.012 over G-2, G-3, G-4, G-6, "
                   "G-7, G-8; Spearman >= 0.8 over the nine), by its own predictive distribution; rows: the "
                   "predictions scored (the two readings, and averaged by evidence at even prior odds and at 1:3 against ln), "
                   "columns: the reading the draws come from (averaged: at even odds)",
           "draws": a.draws, "seed": a.seed, "weight_ln": w_ln, "weight_ln_prior_1to3": w_ln13, "noise_std": shipped.prior.noise_std,
           "predictions": {k: dict(zip(NAMES, map(float, v))) for k, v in preds.items()},
           "predictive_std_six": {k: dict(zip(HELD_BACK, map(float, np.sqrt(np.diag(c.predict_cov(XR[i6], True)[1])))))
                                  for k, c in cals.items()},
           "scores": {}}
    curves = {}
    for pk, pv in preds.items():
        out["scores"][pk] = {}
        for tk, dv in draws.items():
            s = score(pv, dv, ym, i6, i3)
            curves[(pk, tk)] = (s.pop("_mae"), s.pop("_rho"))
            out["scores"][pk][tk] = s
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_outlook.json").write_text(json.dumps(out, indent=1))
    print(f"weight of the ln reading by evidence: {w_ln:.2f} at even prior odds, {w_ln13:.2f} at 1:3 against ln")
    print("predictions scored | draws from | MAE median (16-84 %) | P(MAE<=0.012) | P(MAE<=0.006) | "
          "Spearman median | P(rho>=0.8) | P(both) | P(G-5 top)")
    for pk, row in out["scores"].items():
        for tk, s in row.items():
            print(f"{pk:12s} | {tk:9s} | {s['mae_median']:.4f} ({s['mae_16_84'][0]:.4f}-{s['mae_16_84'][1]:.4f}) | "
                  f"{s['p_mae_pass']:.2f} | {s['p_mae_goal']:.2f} | {s['rho_median']:.2f} | {s['p_rho_pass']:.2f} | "
                  f"{s['p_pass']:.2f} | {s['p_g5_top']:.2f}")
    _chart(curves, out)
    return 0


def _chart(curves: dict, out: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    for tk, ls in (("log10", "-"), ("ln", "--"), ("averaged", ":")):
        mae, rho = curves[("log10", tk)]
        s = out["scores"]["log10"][tk]
        axs[0].hist(mae, bins=80, histtype="step", ls=ls, density=True,
                    label=f"six drawn from the {tk} reading: P(MAE <= {MAE_PASS}) = {s['p_mae_pass']:.2f}")
        axs[1].hist(rho, bins=np.linspace(-0.2, 1.0, 61), histtype="step", ls=ls, density=True,
                    label=f"{tk}: P(rho >= {RHO_PASS}) = {s['p_rho_pass']:.2f}")
    for v, lab in ((MAE_PASS, "pass"), (MAE_GOAL, "goal")):
        axs[0].axvline(v, color="grey", ls=":", lw=0.8)
        axs[0].text(v, axs[0].get_ylim()[1] * 0.95, f" {lab}", fontsize=7, color="grey")
    axs[1].axvline(RHO_PASS, color="grey", ls=":", lw=0.8)
    axs[0].set_xlabel("mean absolute error of the shipped predictions over the six held-back blends")
    axs[1].set_xlabel("Spearman coefficient over the nine (three at their measured values)")
    axs[0].set_title("(a) the shipped (log10) bridge's error, by its own predictive draws", fontsize=9)
    axs[1].set_title("(b) its ranking of the nine", fontsize=9)
    for ax in axs:
        ax.set_ylabel("density")
        ax.legend(fontsize=7)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_outlook.png", dpi=120)


NAMES = ("G-1", "G-2", "G-3", "G-4", "G-5", "G-6", "G-7", "G-8", "G-9")

if __name__ == "__main__":
    from meltcast.errors import MeltcastError

    try:
        sys.exit(main())
    except MeltcastError as e:
        print(f"bridge_outlook.py: {e}", file=sys.stderr)
        sys.exit(2)
