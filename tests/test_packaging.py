"""The package list in pyproject.toml covers every package under src/, and the shipped data."""

import tomllib

from .conftest import ROOT


def test_every_package_is_listed_and_the_data_ships():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(p.parent.relative_to(ROOT / "src").parts) for p in (ROOT / "src").rglob("__init__.py")}
    assert set(cfg["packages"]) == found | {"meltcast.shipped"}
    assert cfg["package-dir"]["meltcast.shipped"] == "surrogate"
    globs = cfg["package-data"]["meltcast.shipped"]
    shipped = [p.name for p in (ROOT / "surrogate").iterdir() if p.is_file() and p.suffix in (".csv", ".json")]
    assert {"hmx_campaign.csv", "hmx_gp.json"} <= set(shipped)
    assert all(any(n.endswith(g.lstrip("*")) for g in globs) for n in shipped)
