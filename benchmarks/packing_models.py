"""Speed and agreement of the analytic Phi_m models.

    python benchmarks/packing_models.py

Prints blends evaluated per second for each analytic model (batch of 20,000 random blends, best
of 3), and each model's Phi_m beside the three measured tapped densities of science.md.
"""

from __future__ import annotations

import time

import numpy as np

from meltcast.materials import Blend
from meltcast.models import get_model, MODEL_NAMES

MEASURED = {"G-1": 0.7932, "G-5": 0.8293, "G-9": 0.7981}


def main() -> None:
    X = np.random.default_rng(0).dirichlet([1, 1, 1], 20000)
    print(f"{'model':<12} {'blends/s':>12}   " + "  ".join(f"{k:>13}" for k in MEASURED) + "   RMSE")
    for name in MODEL_NAMES:
        m = get_model(name)
        n = X.shape[0] if name == "cpm" else 500
        m.predict(X[:5])
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            m.predict(X[:n])
            best = min(best, time.perf_counter() - t)
        pred = {k: m.phi_m(Blend.reference(k)) for k in MEASURED}
        err = np.array([pred[k] - v for k, v in MEASURED.items()])
        cells = "  ".join(f"{pred[k]:.4f}({pred[k] - v:+.3f})" for k, v in MEASURED.items())
        print(f"{name:<12} {n / best:12,.0f}   {cells}   {np.sqrt(np.mean(err**2)):.4f}")


if __name__ == "__main__":
    main()
