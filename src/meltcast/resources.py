"""Where the data shipped with meltcast lives once installed.

The repository's ``surrogate/`` folder (campaign datasets, the fitted GP surrogate, their README)
installs as the package ``meltcast.shipped``. Shipped files are read-only input: nothing in
meltcast writes to them (new DEM runs go to a user dataset, see :mod:`meltcast.campaign`).
This module sits below every other layer and imports nothing of meltcast.
"""

from __future__ import annotations

from pathlib import Path

#: The shipped campaign dataset (DEM rows) and the surrogate fitted to it.
SHIPPED_DATASET = "hmx_campaign.csv"
SHIPPED_SURROGATE = "hmx_gp.json"


def shipped_path(name: str) -> Path:
    """Path of a file shipped in the repository's ``surrogate/`` folder (installed as the
    package ``meltcast.shipped``)."""
    from importlib.resources import files

    return Path(str(files("meltcast.shipped").joinpath(name)))


def is_shipped(path: str | Path) -> bool:
    """Whether ``path`` is (or resolves to) a file of the shipped data folder."""
    try:
        return Path(path).resolve().parent == shipped_path(SHIPPED_DATASET).resolve().parent
    except OSError:
        return False
