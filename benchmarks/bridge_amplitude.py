"""How much the shipped bridge's leave-one-out hangs on the ladder its discrepancy amplitude is
averaged over.

    python benchmarks/bridge_amplitude.py

The shipped default (``surrogate/hmx_dem.json``) integrates each reading's discrepancy amplitude
out over the ladder 0.005, 0.01, 0.02, 0.03, 0.05, 0.08 at equal prior weights
(:class:`meltcast.models.bridge.AmplitudeAverage`). The ladder is a prior; this refits the
shipped readings (same response, interaction, readings' prior and data) over other ladders,
geometric ones (log-uniform priors) of other ranges and densities and a linear one (a prior
uniform in the amplitude itself), with and without the censored six, and reports each one's
leave-one-out, its amplitude posterior means and its ranking of the nine. Seconds. Writes
``benchmarks/results/bridge_amplitude.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"

LADDERS = {"shipped 0.005-0.08 (6)": (0.005, 0.01, 0.02, 0.03, 0.05, 0.08),
           "geometric 0.005-0.08 (9)": tuple(np.geomspace(0.005, 0.08, 9)),
           "geometric 0.0025-0.16 (13)": tuple(np.geomspace(0.0025, 0.16, 13)),
           "geometric 0.01-0.04 (5)": tuple(np.geomspace(0.01, 0.04, 5)),
           "linear 0.005-0.08 (6)": tuple(np.linspace(0.005, 0.08, 6))}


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
            comps = [AmplitudeAverage(c.components[0], ladder) for c in m.components]
            mix = BridgeMixture(comps, m.prior_w, m.labels).fit(m.X_, m.y_, source=m.source_, below=below)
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
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "bridge_amplitude.json").write_text(json.dumps({"rows": rows}, indent=1))
    print(f"wrote {RES / 'bridge_amplitude.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
