"""DEM campaigns: many packing runs over the simplex, their datasets, and the executors that run them.

- :mod:`.runs` -- fidelity levels, designs, :func:`run_blend` (one size-compressed DEM run
  transferred through the CPM) and :func:`run_campaign` (resumable, rows appended by the driver);
- :mod:`.dataset` -- :class:`Dataset` (CSV) and :class:`SQLDataset` (a database table);
- :mod:`.executor` -- one executor interface for many DEM jobs (local process pool or Dask).
"""

from __future__ import annotations

from meltcast.campaign.dataset import FIELDS, Dataset, SQLDataset, open_dataset
from meltcast.campaign.runs import FIDELITIES, Fidelity, design, reduced_classes, run_blend, run_campaign

__all__ = ["Fidelity", "FIDELITIES", "reduced_classes", "run_blend", "Dataset", "SQLDataset", "open_dataset",
           "FIELDS", "design", "run_campaign"]
