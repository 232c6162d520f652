"""A measured PSD used as given against the lognormal it came from: the three HMX classes written
as binned lognormals (bins spanning +-2.5 to +-3.5 sigma, 40 or 100 bins), CPM and Farr-Groot
Phi_m of the nine reference blends against the lognormal classes' (15 bins over +-2.5 sigma).

    python benchmarks/psd_equivalence.py

The difference at +-2.5 sigma is the binning alone; beyond it, the tails the lognormal path
truncates (1.2 % of the volume) and the CSV keeps.
"""

import numpy as np
from scipy.special import ndtr

from meltcast.materials import HMX_CLASSES, REFERENCE_BLENDS, MeasuredPSD
from meltcast.models import CPMModel, FarrGrootModel

X = np.array(list(REFERENCE_BLENDS.values())) / 100.0
print("span  bins  model        max |Phi_m(CSV) - Phi_m(lognormal)| over G-1..G-9")
for span in (2.5, 3.0, 3.5):
    for nb in (40, 100):
        classes = []
        for c in HMX_CLASSES:
            s = c.sigma_ln
            e = c.d50_um * np.exp(np.linspace(-span * s, span * s, nb + 1))
            f = np.diff(ndtr(np.log(e / c.d50_um) / s))
            classes.append(c.with_(psd=MeasuredPSD(tuple(e), tuple(f / f.sum()))))
        for M in (CPMModel, FarrGrootModel):
            d = np.abs(M().predict(X) - M(classes=tuple(classes)).predict(X)).max()
            print(f"{span:4.1f}  {nb:4d}  {M.__name__:12s} {d:.5f}")
