"""The paper's "G-5 gave the highest Phi_m of the nine" as data: a check of the shipped bridge, and
what conditioning on it would change.

    python benchmarks/bridge_ordering.py [--draws 4000] [--seed 0]

science.md gives three measured tapped densities (G-1, G-5, G-9) and one more measured fact:
among the nine blends, G-5 measured highest. For the six blends held back (G-2, G-3, G-4, G-6,
G-7, G-8) that is an inequality observation, each measured value below G-5's 0.8293, which the
shipped calibration (``meltcast.models.bridge``) does not use. Two things follow from it:

1. **A posterior predictive check** (Gelman, Meng & Stern, Stat. Sin. 6 (1996) 733): the
   probability, under the shipped bridge's own joint predictive distribution (each reading's
   parameter posterior, discrepancy GP and the 0.005 repeatability of a tapped density), that
   all six measure below 0.8293. A model that believed the finding would give it a high
   probability.
2. **Conditioning on it**: the measured values as censored observations (Da Veiga & Marrel,
   "Gaussian process modeling with inequality constraints", Ann. Fac. Sci. Toulouse 21 (2012)
   529: a GP conditioned on inequalities is a truncated Gaussian, its moments by sampling). For
   each grid point of each reading's parameter posterior, joint draws of the six and the targets
   (the same standard normal draws for every grid point, seeded), kept where the six's measured
   values (latent plus noise) lie below 0.8293: the fraction kept multiplies the grid point's
   weight (and, summed, the reading's evidence), the kept draws give the targets' moments. The
   leave-one-out refits each reading on two measurements and applies the constraint only to the
   six, never to the left-out blend (the finding also says G-1 and G-9 are below G-5; that
   would be information about the left-out value); leaving out G-5 drops the constraint.

Since 2026-12-24 the shipped model takes the finding as censored data itself (``meltcast calibrate
--below surrogate/hmx_below.csv``: exact moments by linear conditioning on the truncated
Gaussian, :mod:`meltcast.models.bridge`). This script therefore checks the measured-only model
(the shipped one refitted without the six) and compares the shipped model with its own,
independent rejection-sampling conditioning ("shipped_vs_script"): predictions, stds, weights
and LOO must agree within the sampling error. Writes ``benchmarks/results/bridge_ordering.json``.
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

BLENDS = {"G-1": (40, 50, 10), "G-2": (40, 40, 20), "G-3": (40, 30, 30), "G-4": (50, 40, 10),
          "G-5": (50, 30, 20), "G-6": (50, 20, 30), "G-7": (60, 30, 10), "G-8": (60, 20, 20),
          "G-9": (60, 10, 30)}
HELD_BACK = ("G-2", "G-3", "G-4", "G-6", "G-7", "G-8")


def conditioned(c, X_tr, y_tr, w_full, alpha, Xt, top, draws: int, rng, use: bool = True):
    """Moments at ``Xt`` of reading ``c`` fitted to ``(X_tr, y_tr)`` (grid weights ``w_full``,
    GP weights ``alpha``), conditioned (``use``) on the six held-back blends measuring below
    ``top``. Returns ``(mean, std, p, posterior)``: ``p`` the prior predictive probability of the
    condition, ``posterior`` the parameters' mean before and after."""
    X6 = np.array([BLENDS[k] for k in HELD_BACK], float) / 100.0
    idx = np.flatnonzero(w_full > 1e-8 * w_full.max())
    w = w_full[idx] / w_full[idx].sum()
    Xa = np.vstack([X6, Xt])
    mean, cov = c._predict_grid(Xa, idx, X_tr, alpha, full=True)
    vals, vecs = np.linalg.eigh(cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    E = rng.standard_normal((draws, Xa.shape[0])) @ root.T  # the latent deviations, shared by grid points
    noise = rng.standard_normal((draws, len(HELD_BACK))) * c._p.noise_std
    n6 = len(HELD_BACK)
    P = np.empty(idx.size)
    M1 = np.empty((idx.size, Xt.shape[0]))
    M2 = np.empty_like(M1)
    for g in range(idx.size):
        z = mean[:, g][None, :] + E
        held = np.all(z[:, :n6] + noise < top, axis=1)
        P[g] = held.mean()
        ok = held if use else np.ones(draws, bool)
        zt = z[ok, n6:] if ok.any() else z[:, n6:]
        M1[g] = zt.mean(axis=0)
        M2[g] = (zt**2).mean(axis=0)
    p = float(w @ P)
    w2 = w * P / max(p, 1e-300) if use else w
    m = w2 @ M1
    sd = np.sqrt(np.maximum(w2 @ M2 - m**2, 0.0))
    lg, mu = c.lg[idx], c.mu[idx]
    post = {"log10_surface_energy": [float(w @ lg), float(w2 @ lg)], "friction": [float(w @ mu), float(w2 @ mu)]}
    return m, sd, p, post


def leaves(model, prior: float = 1.0, label: str = ""):
    """``(prior, label, calibration)`` for every :class:`BridgeCalibration` inside a (nested)
    mixture: a mixture of mixtures weighs its leaves by prior x evidence, like one flat mixture."""
    if not hasattr(model, "components"):
        return [(prior, label, model)]
    out = []
    for pk, lk, c in zip(model.prior_w, model.labels, model.components):
        out += leaves(c, prior * float(pk), f"{label}/{lk}" if label else lk)
    return out


def evaluate(mix, draws: int, seed: int, use: bool) -> dict:
    rng = np.random.default_rng(seed)
    X3, y3 = mix.X_, mix.y_
    top = float(y3[1])  # G-5, the measured maximum
    Xall = np.array([BLENDS[k] for k in BLENDS], float) / 100.0
    flat = leaves(mix)
    prior_w = np.array([f[0] for f in flat])
    labels = [f[1] for f in flat]
    cals = [f[2] for f in flat]
    w0 = mix._weights([c.log_evidence() for c in cals], prior_w)  # the unconditioned leaf weights
    parts, ps, posts = [], [], []
    for c in cals:
        m, sd, p, post = conditioned(c, X3, y3, c.w_, c.alpha_, Xall, top, draws, rng, use)
        parts.append((m, sd))
        ps.append(p)
        posts.append(post)
    w = w0 * np.array(ps) if use else w0
    w = w / w.sum()
    m = sum(wk * pk[0] for wk, pk in zip(w, parts))
    sd = np.sqrt(np.maximum(sum(wk * (pk[1] ** 2 + pk[0] ** 2) for wk, pk in zip(w, parts)) - m**2, 0.0))
    loo = []
    for i in range(y3.size):
        tr = np.arange(y3.size) != i
        means, logz = [], []
        for c in cals:
            sub = c.refit(X3[tr], y3[tr])  # the discrepancy amplitude rechosen on two, as the shipped LOO does
            mi, _, pi, _ = conditioned(sub, X3[tr], y3[tr], sub.w_, sub.alpha_, X3[i : i + 1], top, draws, rng,
                                       use and i != 1)
            means.append(float(mi[0]))
            logz.append(sub.log_evidence() + (math.log(max(pi, 1e-300)) if use and i != 1 else 0.0))
        pred = float(mix._weights(logz, prior_w) @ np.array(means))  # prior x evidence (x P(constraint))
        loo.append({"blend": list(BLENDS)[[0, 4, 8][i]], "measured": float(y3[i]), "predicted": pred,
                    "error": pred - float(y3[i])})
    readings = list(dict.fromkeys(lab.split("/")[0] for lab in labels))
    by = {r: np.array([lab.split("/")[0] == r for lab in labels]) for r in readings}
    return {"conditioned": use, "p_six_below_g5": {r: float(w0[b] @ np.array(ps)[b] / w0[b].sum()) for r, b in by.items()},
            "p_six_below_g5_mixture": float(w0 @ np.array(ps)),
            "weights": {r: float(w[b].sum()) for r, b in by.items()}, "leaf_weights": dict(zip(labels, map(float, w))),
            "posterior_mean_before_after": dict(zip(labels, posts)),
            "predictions": {k: {"mean": float(a), "std": float(b)} for k, a, b in zip(BLENDS, m, sd)},
            "ranking": sorted(BLENDS, key=lambda k: -m[list(BLENDS).index(k)]),
            "loo": loo, "loo_rmse": math.sqrt(sum(r["error"] ** 2 for r in loo) / len(loo))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=4000, help="joint draws per grid point")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.draws < 100:
        ap.error(f"--draws {a.draws}: need at least 100 joint draws per grid point")
    from meltcast.errors import MeltcastError

    try:
        from meltcast.models.bridge import load_bridge

        shipped = load_bridge()
        mix = shipped.refit(shipped.X_, shipped.y_, source=shipped.source_)  # the measured values alone
        out = {"draws": a.draws, "seeds": [a.seed, a.seed + 1], "runs": []}
        for seed in (a.seed, a.seed + 1):
            for use in (False, True):
                out["runs"].append({"seed": seed, **evaluate(mix, a.draws, seed, use)})
        Xall = np.array([BLENDS[k] for k in BLENDS], float) / 100.0
        sm, ss = shipped.predict(Xall, return_std=True)
        sloo = shipped.loo()
        mine = [r for r in out["runs"] if r["conditioned"]]
        out["shipped_vs_script"] = {
            "censored_in_shipped": shipped.below_ is not None,
            "shipped": {"predictions": {k: {"mean": float(a), "std": float(b)} for k, a, b in zip(BLENDS, sm, ss)},
                        "weights": dict(zip(shipped.labels, map(float, shipped.weights_))),
                        "loo_rmse": sloo["loo_rmse"], "loo_errors": [r["error"] for r in sloo["loo"]],
                        "p_six_below_g5": shipped.censored_summary()["p_given_measured"] if shipped.below_ is not None
                        else None},
            "max_abs_mean_difference": max(abs(r["predictions"][k]["mean"] - float(a)) for r in mine
                                           for k, a in zip(BLENDS, sm)),
            "max_abs_std_difference": max(abs(r["predictions"][k]["std"] - float(b)) for r in mine
                                          for k, b in zip(BLENDS, ss)),
            "max_abs_loo_difference": max(abs(e["error"] - f["error"]) for r in mine for e, f in zip(r["loo"], sloo["loo"]))}
    except MeltcastError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for r in out["runs"]:
        tag = "conditioned on G-5 highest" if r["conditioned"] else "shipped (unconditioned)   "
        preds = " ".join(f"{k} {v['mean']:.4f}+-{v['std']:.4f}" for k, v in r["predictions"].items() if k in HELD_BACK)
        errs = ", ".join(f"{e['blend']} {e['error']:+.4f}" for e in r["loo"])
        weights = ", ".join(f"{k} {v:.2f}" for k, v in r["weights"].items())
        print(f"seed {r['seed']} {tag}: P(six below G-5) {r['p_six_below_g5_mixture']:.3f}, LOO {r['loo_rmse']:.4f} "
              f"({errs}); weights {weights}")
        print(f"    {preds}; ranking {','.join(r['ranking'])}")
    c = out["shipped_vs_script"]
    print(f"shipped model ({'censored' if c['censored_in_shipped'] else 'measured only'}): LOO "
          f"{c['shipped']['loo_rmse']:.4f}, weights {c['shipped']['weights']}; against this script's conditioning: "
          f"means within {c['max_abs_mean_difference']:.4f}, stds within {c['max_abs_std_difference']:.4f}, "
          f"LOO errors within {c['max_abs_loo_difference']:.4f}")
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_ordering.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {RES / 'bridge_ordering.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
