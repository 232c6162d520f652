"""How much the shipped bridge's leave-one-out hangs on the ladder its discrepancy amplitude is
averaged over.

    python benchmarks/bridge_amplitude.py

The shipped default (``surrogate/hmx_dem.json``) integrates each reading's discrepancy amplitude
out over the ladder 0.005, 0.01, 0.02, 0.03, 0.05, 0.08 at equal prior weights
(:class:`meltcast.models.bridge.AmplitudeAverage`). The ladder is a prior; this refits the
shipped readings (same response, interaction, readings' prior and data) over other ladders,
geometric ones (log-uniform priors) of other ranges and densities and a linear one (a prior
uniform in the amplitude itself), with and without the censored six, and reports each one's
leave-one-out, its amplitude posterior means and its ranking of the nine. It also charts the
steps from the calibration first shipped to the one shipped now (amplitude chosen or averaged,
with or without the censored six): each measured blend's leave-one-out error and std, and the
nine blends' predictions; and the compaction index K (shipped 4.75, de Larrard's for vibration,
fixed a priori) refitted at other values in the shipped structure, by LOO and evidence. Seconds.
Writes ``benchmarks/results/bridge_amplitude.json`` and
``docs/figures/dem_bridge_steps.png``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
FIGS = ROOT / "docs" / "figures"

LADDERS = {"shipped 0.005-0.08 (6)": (0.005, 0.01, 0.02, 0.03, 0.05, 0.08),
           "geometric 0.005-0.08 (9)": tuple(np.geomspace(0.005, 0.08, 9)),
           "geometric 0.0025-0.16 (13)": tuple(np.geomspace(0.0025, 0.16, 13)),
           "geometric 0.01-0.04 (5)": tuple(np.geomspace(0.01, 0.04, 5)),
           "linear 0.005-0.08 (6)": tuple(np.linspace(0.005, 0.08, 6))}


def _refitted(m, make, below):
    """The shipped mixture's readings rebuilt by ``make(reading)`` and fitted to its measurements
    (and ``below``), at its readings' prior."""
    from meltcast.models.bridge import BridgeMixture

    return BridgeMixture([make(a) for a in m.components], m.prior_w, m.labels).fit(m.X_, m.y_, source=m.source_,
                                                                                  below=below)


def _like(a, **settings):
    """A fresh calibration with the settings of reading ``a``'s first amplitude, ``settings``
    (``K``, ``prior``) changed."""
    from meltcast.models.bridge import BridgeCalibration

    c = a.components[0]
    kw = {"K": c.K, "classes": c.classes, "n_bins": c.n_bins, "span": c.span, "interaction": c.interaction, **settings}
    return BridgeCalibration(c.response, **kw)


def main() -> int:
    from meltcast.errors import MeltcastError
    from meltcast.materials import Blend
    from meltcast.models.bridge import AmplitudeAverage, BridgeMixture, load_bridge

    try:
        m = load_bridge()
    except MeltcastError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not (isinstance(m, BridgeMixture) and all(isinstance(c, AmplitudeAverage) for c in m.components)):
        print("error: the shipped bridge is expected to average readings of amplitude averages", file=sys.stderr)
        return 2
    refs = Blend.references()
    XR = np.array([b.mass_fractions for b in refs])
    names = [b.name for b in refs]
    rows = []
    for name, ladder in LADDERS.items():
        for below in (m.below_, None):
            mix = _refitted(m, lambda a: AmplitudeAverage(a.components[0], ladder), below)
            loo = mix.loo()
            mu = mix.predict(XR)
            rows.append({"ladder": name, "values": [float(v) for v in ladder], "censored": below is not None,
                         "loo_rmse": loo["loo_rmse"], "loo_errors": [r["error"] for r in loo["loo"]],
                         "amplitude_mean": {k: c.amplitude_summary()["mean"] for k, c in zip(mix.labels, mix.components)},
                         "weights": dict(zip(mix.labels, map(float, mix.weights_))),
                         "ranking": [names[i] for i in np.argsort(-mu)]})
            r = rows[-1]
            print(f"{name:27s} {'six censored' if r['censored'] else 'three only  '}  LOO {r['loo_rmse']:.4f} "
                  f"({', '.join(f'{e:+.4f}' for e in r['loo_errors'])})  amplitude means "
                  f"{', '.join(f'{k} {v:.4f}' for k, v in r['amplitude_mean'].items())}  ranking {','.join(r['ranking'])}")
    steps = _steps(m, XR, names)
    ks = _compaction(m, XR, names)
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_amplitude.json").write_text(json.dumps({"rows": rows, "steps": steps, "compaction_index": ks},
                                                          indent=1))
    print(f"wrote {RES / 'bridge_amplitude.json'}")
    _chart(steps, names, m.y_)
    return 0


def _steps(m, XR, names) -> dict:
    """The four calibrations from the one first shipped (three measurements, amplitude chosen)
    to the shipped one (six censored, amplitude averaged): LOO and the nine's predictions."""
    from meltcast.models.bridge import AmplitudeAverage, DiscrepancyPrior

    out = {}
    for key, avg, below in (("chosen, three only", False, None), ("chosen, six censored", False, m.below_),
                            ("averaged, three only", True, None), ("averaged, six censored (shipped)", True, m.below_)):
        mix = _refitted(m, lambda a: AmplitudeAverage(a.components[0]) if avg else _like(a, prior=DiscrepancyPrior()),
                        below)
        loo = mix.loo()
        mu, sd = mix.predict(XR, return_std=True)
        out[key] = {"loo_rmse": loo["loo_rmse"], "loo": [{k: r[k] for k in ("predicted", "std", "error")}
                                                         for r in loo["loo"]],
                    "nine": {n: {"mean": float(a), "std": float(b)} for n, a, b in zip(names, mu, sd)}}
        print(f"{key:34s} LOO {loo['loo_rmse']:.4f}")
    return out


def _compaction(m, XR, names) -> list:
    """The shipped structure (readings of amplitude averages, six censored) at other compaction
    indices: LOO, log evidence, P(six below G-5 | three) and the top of the ranking."""
    from meltcast.models.bridge import AmplitudeAverage

    out = []
    for K in (4.1, 4.75, 6.0, 9.0, 12.0):
        mix = _refitted(m, lambda a: AmplitudeAverage(_like(a, K=K)), m.below_)
        loo = mix.loo()
        mu = mix.predict(XR)
        out.append({"K": K, "loo_rmse": loo["loo_rmse"], "loo_errors": [r["error"] for r in loo["loo"]],
                    "log_evidence": mix.log_evidence(), "p_censored_given_three": float(np.exp(mix.log_p_below_)),
                    "ranking": [names[i] for i in np.argsort(-mu)]})
        r = out[-1]
        print(f"K {K:5.2f}: LOO {r['loo_rmse']:.4f} ({', '.join(f'{e:+.4f}' for e in r['loo_errors'])}), log evidence "
              f"{r['log_evidence']:.2f}, P(six below G-5 | three) {r['p_censored_given_three']:.2f}, top "
              f"{','.join(r['ranking'][:4])}")
    return out


def _chart(steps: dict, names, measured) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(steps)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.4), gridspec_kw={"width_ratios": [1, 2]})
    width = 0.8 / len(keys)
    line = ("G-1", "G-5", "G-9")
    for k, key in enumerate(keys):
        x = np.arange(3) + (k - (len(keys) - 1) / 2) * width
        e = [r["error"] for r in steps[key]["loo"]]
        s = [r["std"] for r in steps[key]["loo"]]
        a1.bar(x, e, width, yerr=s, capsize=2)
        x9 = np.arange(len(names)) + (k - (len(keys) - 1) / 2) * width
        a2.errorbar(x9, [steps[key]["nine"][n]["mean"] for n in names],
                    yerr=[steps[key]["nine"][n]["std"] for n in names], fmt="o", ms=3, capsize=2,
                    label=f"{key}: LOO RMS {steps[key]['loo_rmse']:.4f}")
    a1.axhline(0, color="k", lw=0.6)
    a1.set_xticks(range(3), line)
    a1.set_ylabel("leave-one-out error (predicted - measured), +- its std")
    a1.set_title("(a) each measured blend predicted from the other two")
    a2.plot([names.index(n) for n in line], measured, "k*", ms=11, zorder=5, label="measured (science.md)")
    a2.axhline(measured[1], color="k", lw=0.5, ls=":")
    a2.text(len(names) - 0.6, measured[1], "G-5 measured: the six censored below this", fontsize=7, ha="right",
            va="bottom")
    a2.set_xticks(range(len(names)), names)
    a2.set_ylabel("Phi_m, +- 1 std")
    a2.set_title("(b) the nine reference blends")
    a2.legend(fontsize=7, loc="upper left")
    fig.suptitle("The DEM bridge's calibration, step by step (benchmarks/bridge_amplitude.py)", fontsize=10)
    fig.tight_layout()
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / "dem_bridge_steps.png", dpi=120)
    print(f"wrote {FIGS / 'dem_bridge_steps.png'}")


if __name__ == "__main__":
    raise SystemExit(main())
