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
reading of the paper's spreads. The shipped bridge (:class:`meltcast.models.bridge.BridgeMixture`)
averages the log10 and ln readings at prior odds 3:1 for log10; each reading alone, the two
averaged at even odds, and the shipped average each give a set of predictions, scored against
draws from each of them.

Writes ``benchmarks/results/bridge_outlook.json`` and ``docs/figures/dem_bridge_outlook.png``.
The check itself is the one thing this cannot replace: a predictive distribution fitted to
three collinear blends is only as honest as its discrepancy prior off that line.
"""

from __future__ import annotations

import argparse
import json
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
            "p_g5_top": float(np.mean(np.argmax(truth, axis=1) == list(NAMES).index("G-5")))}


def main() -> int:
    from bridge import MEASURED

    from meltcast.materials import Blend
    from meltcast.models.bridge import BridgeMixture, load_bridge

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.draws < 100:
        print(f"bridge_outlook.py: --draws {a.draws} must be at least 100", file=sys.stderr)
        return 2
    shipped = load_bridge()
    if not isinstance(shipped, BridgeMixture) or shipped.labels != ["log10", "ln"]:
        raise RuntimeError("the shipped bridge is expected to average the log10 and ln readings")
    refs = Blend.references()
    if tuple(r.name for r in refs) != NAMES:
        raise RuntimeError(f"the reference blends are {[r.name for r in refs]}, this script expects {NAMES}")
    XR = np.array([r.mass_fractions for r in refs])
    ym = shipped.y_
    i6 = [NAMES.index(n) for n in HELD_BACK]
    i3 = [NAMES.index(n) for n in MEASURED]
    if not np.allclose(shipped.X_, XR[i3]):
        raise RuntimeError("the shipped bridge was not calibrated on G-1, G-5 and G-9")
    cals = dict(zip(shipped.labels, shipped.components))
    even = BridgeMixture(shipped.components, [0.5, 0.5], shipped.labels).weigh()
    models = {**cals, "averaged 1:1": even, "shipped 3:1": shipped}
    preds = {k: c.predict(XR) for k, c in models.items()}
    def six(c, seed):
        """Draws of the six's measured values: where the model holds them as censored data ("below
        G-5's value", the shipped default since 2026-12-24), those measurements themselves,
        truncated; otherwise new measurements."""
        if getattr(c, "below_", None) is not None:
            if not np.allclose(c.below_[0], XR[i6]):
                raise RuntimeError("the censored blends are expected to be the six held back, in order")
            return c.sample_censored(a.draws, seed=seed)
        return c.sample(XR[i6], a.draws, seed=seed, measurement=True)

    draws = {k: six(c, a.seed + j) for j, (k, c) in enumerate(models.items())}
    w_ln, w_ln13 = float(even.weights_[1]), float(shipped.weights_[1])
    out = {"note": "the shipped bridge's chance of passing the held-out check (MAE <= 0.012 over G-2, G-3, G-4, G-6, "
                   "G-7, G-8; Spearman >= 0.8 over the nine), by its own predictive distribution; rows: the "
                   "predictions scored (each reading alone, and the two averaged by evidence at even prior odds and at "
                   "3:1 for log10, the shipped default), columns: the model the draws come from",
           "draws": a.draws, "seed": a.seed, "weight_ln": w_ln, "weight_ln_prior_1to3": w_ln13, "noise_std": shipped.prior.noise_std,
           "predictions": {k: dict(zip(NAMES, map(float, v))) for k, v in preds.items()},
           "predictive_std_six": {k: dict(zip(HELD_BACK, map(float, np.sqrt(np.diag(c.predict_cov(XR[i6], True)[1])))))
                                  for k, c in models.items()},
           "scores": {}}
    for pk, pv in preds.items():
        out["scores"][pk] = {}
        for tk, dv in draws.items():
            out["scores"][pk][tk] = score(pv, dv, ym, i6, i3)
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_outlook.json").write_text(json.dumps(out, indent=1))
    print(f"weight of the ln reading by evidence: {w_ln:.2f} at even prior odds, {w_ln13:.2f} at 3:1 for log10 (shipped)")
    print("predictions scored | draws from | MAE median (16-84 %) | P(MAE<=0.012) | P(MAE<=0.006) | "
          "Spearman median | P(rho>=0.8) | P(both) | P(G-5 top)")
    for pk, row in out["scores"].items():
        for tk, s in row.items():
            print(f"{pk:12s} | {tk:12s} | {s['mae_median']:.4f} ({s['mae_16_84'][0]:.4f}-{s['mae_16_84'][1]:.4f}) | "
                  f"{s['p_mae_pass']:.2f} | {s['p_mae_goal']:.2f} | {s['rho_median']:.2f} | {s['p_rho_pass']:.2f} | "
                  f"{s['p_pass']:.2f} | {s['p_g5_top']:.2f}")
    _chart(out)
    return 0


def _chart(out: dict) -> None:
    """For each model the six are drawn from (groups), each set of predictions (bars): the
    chance of the MAE part, the Spearman part and both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    preds = list(out["scores"])
    truths = list(out["scores"][preds[0]])
    fig, axs = plt.subplots(1, 3, figsize=(13, 4.0), sharey=True)
    for ax, key, title in zip(axs, ("p_mae_pass", "p_rho_pass", "p_pass"),
                              (f"(a) P(MAE over the six <= {MAE_PASS})", f"(b) P(Spearman over the nine >= {RHO_PASS})",
                               "(c) P(both: the held-out check passes)")):
        width = 0.8 / len(preds)
        for k, pk in enumerate(preds):
            ax.bar(np.arange(len(truths)) + (k - (len(preds) - 1) / 2) * width,
                   [out["scores"][pk][tk][key] for tk in truths], width=width, label=f"predictions: {pk}")
        ax.set_xticks(range(len(truths)), [f"six drawn from\n{tk}" for tk in truths], fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.set_ylim(0, 1)
    axs[0].set_ylabel("probability, by the draws' model")
    axs[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"The held-out check by the bridge's own predictive distribution ({out['draws']} draws, seed "
                 f"{out['seed']})", fontsize=10)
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
