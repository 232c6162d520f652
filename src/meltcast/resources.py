"""Where the data shipped with meltcast lives once installed, and where the user's own goes.

The repository's ``surrogate/`` folder (campaign datasets, the fitted GP surrogate, their README)
installs as the package ``meltcast.shipped``. Shipped files are read-only input: nothing in
meltcast writes to them. New DEM runs (``meltcast campaign``, ``optimize --verify``) go to a user
dataset, by default :data:`DEFAULT_USER_DATASET` under the working directory, and the word
:data:`SHIPPED` names the installed campaign wherever meltcast is installed (``meltcast
surrogate --dataset shipped --dataset studies/campaign.csv`` combines both).
This module sits below every other layer and imports nothing of meltcast.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["SHIPPED_DATASET", "SHIPPED_SURROGATE", "SHIPPED", "DEFAULT_USER_DATASET", "shipped_path",
           "is_shipped", "dataset_path"]

#: The shipped campaign dataset (DEM rows) and the surrogate fitted to it.
SHIPPED_DATASET = "hmx_campaign.csv"
SHIPPED_SURROGATE = "hmx_gp.json"
#: The word that names the installed shipped campaign dataset in ``--dataset``.
SHIPPED = "shipped"
#: Where new DEM runs go unless ``--dataset`` says otherwise (relative to the working directory,
#: beside the default study files in ``studies/``).
DEFAULT_USER_DATASET = "studies/campaign.csv"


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


def dataset_path(spec: str | Path, name: str = SHIPPED_DATASET) -> str:
    """``spec`` with the word :data:`SHIPPED` replaced by the installed path of the shipped file
    ``name`` (default the campaign dataset); anything else, a path or a database URL, is returned
    as given."""
    s = str(spec)
    return str(shipped_path(name)) if s.strip().lower() == SHIPPED else s
