"""`meltcast clump` and clumps inside `meltcast pack`."""

import json

import numpy as np
import pytest
import trimesh

from meltcast.cli import main
from meltcast.dem.pack import pack


def test_clump_cli_ellipsoid_acceptance(in_tmp, capsys):
    rc = main(["clump", "--shape", "ellipsoid:1.5:1:1", "--rho", "0.3", "--theta", "160", "--json",
               "--save", "t.json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    res = json.loads(out.out)
    for k in ("n_spheres", "volume_ratio", "rms_deviation", "hausdorff"):
        assert k in res
    assert 0.9 <= res["volume_ratio"] <= 1.05
    assert res["n_spheres"] >= 2 and res["rms_deviation"] < 0.05
    from meltcast.geometry.clumps import ClumpTemplate

    assert ClumpTemplate.load(in_tmp / "t.json").n_spheres == res["n_spheres"]


def test_clump_cli_mesh_with_a_hole_exits_2(in_tmp, capsys):
    m = trimesh.creation.icosphere(subdivisions=2)
    m.faces = m.faces[6:]
    m.export(in_tmp / "holey.stl")
    rc = main(["clump", "--shape", str(in_tmp / "holey.stl")])
    err = capsys.readouterr().err
    assert rc == 2 and "not closed" in err and err.count("\n") == 1


def test_pack_with_clumps_counts_the_sphere_union_volume():
    r = pack(mono_mm=1.0, shape="ellipsoid:1.5:1:1", n_particles=60, lateral_mm=8.0, max_steps=300,
             clump_max_spheres=6)
    info = r.settings["clumps"]["ellipsoid:1.5:1:1"]
    assert 2 <= info["n_spheres"] <= 6
    # reported radii are volume-equivalent to the sphere union the DEM packed
    vr = info["volume_ratio"]
    np.testing.assert_allclose(r.radii, 0.5e-3 * vr ** (1 / 3), rtol=1e-9)
    assert r.settings["phi_counts"] == "sphere-union volume of each clump"
    assert vr < 1 and set(r.settings["phi_true_shape"]) >= {"phi_core", "phi_bulk"}
    assert r.n_steps == 300 and np.all(np.isfinite(r.positions))


def test_compress_refuses_clumps():
    from meltcast.errors import MeltcastError

    with pytest.raises(MeltcastError, match="spheres only"):
        pack(mono_mm=1.0, shape="cube", protocol="compress", n_particles=20)
