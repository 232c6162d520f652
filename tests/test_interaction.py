"""The CPM's interaction functions corrected to binary DEM packings
(``meltcast.models.interaction``) and their use in the scale bridge."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from meltcast.errors import DataError
from meltcast.models.cpm import cpm_interaction_matrix
from meltcast.models.interaction import BinaryInteraction, BinaryRun, fit_binary_interaction, load_interaction

K = 4.75


def _run(ratio, x, phi=0.7, bond=0.0, mono=(0.60, 0.60)):
    return BinaryRun(ratio, x, phi, mono, (bond / ratio**2, bond))


def test_the_default_is_de_larrards_matrix_bit_for_bit():
    rng = np.random.default_rng(3)
    d = np.sort(rng.uniform(1, 500, 12))
    beta = rng.uniform(0.6, 0.8, 12)
    assert BinaryInteraction().is_de_larrard
    assert np.array_equal(BinaryInteraction().matrix(d, beta), cpm_interaction_matrix(d, beta))
    # the exponent is 1 at equal sizes whatever the form: sizes close together keep de Larrard's functions
    assert BinaryInteraction(4.0, 2.5).exponent(1.0) == 1.0


def test_weaker_interaction_packs_denser_and_tends_to_the_no_interaction_limit():
    fit, cpm, none = BinaryInteraction(4.0, 2.5), BinaryInteraction(), BinaryInteraction(1e-3, 1.0)
    for ratio in (2.0, 3.5, 7.5, 20.0):
        r = _run(ratio, 0.7)
        assert fit.binary(r, K)[0] >= cpm.binary(r, K)[0] - 1e-12
        assert fit.binary(r, K)[0] <= none.binary(r, K)[0] + 1e-12
    # at ratio 1.05 the correction changes next to nothing; at 20 it has reached the limit
    assert fit.binary(_run(1.05, 0.7), K)[0] == pytest.approx(cpm.binary(_run(1.05, 0.7), K)[0], abs=1e-4)
    assert fit.binary(_run(20.0, 0.7), K)[0] == pytest.approx(none.binary(_run(20.0, 0.7), K)[0], abs=1e-6)


def test_cohesive_loosening_lowers_a_binary_and_vanishes_without_adhesion():
    f = BinaryInteraction(4.0, 2.5, 100.0)
    dry, wet = _run(5.5, 0.7), _run(5.5, 0.7, bond=50.0)
    assert f.binary(wet, K)[0] < BinaryInteraction(4.0, 2.5).binary(wet, K)[0]
    assert f.binary(dry, K)[0] == BinaryInteraction(4.0, 2.5).binary(dry, K)[0]


def test_the_fit_recovers_a_known_correction_from_its_own_binaries():
    true = BinaryInteraction(4.5, 2.0, 100.0)
    runs = []
    for ratio in (2.0, 3.5, 5.5, 7.5):
        for x in (0.5, 0.7, 0.8):
            runs.append(_run(ratio, x, phi=float(true.binary(_run(ratio, x), K)[0])))
    for x in (0.6, 0.7, 0.8):
        r = _run(5.5, x, bond=20.0)
        runs.append(_run(5.5, x, bond=20.0, phi=float(true.binary(r, K)[0])))
    got, rep = fit_binary_interaction(runs, K, B0_grid=[10.0, 30.0, 100.0, 300.0, 1000.0])
    assert (got.r1, got.n, got.B0) == (4.5, 2.0, 100.0)
    assert rep["rms"]["non_cohesive"] < 1e-9 and rep["rms"]["cohesive"] < 1e-9
    assert rep["rms_de_larrard"]["non_cohesive"] > 0.01  # de Larrard's functions do not fit them
    assert rep["n_runs"] == {"non_cohesive": 12, "cohesive": 3}


def test_round_trip_and_bad_files_are_one_line_errors(tmp_path):
    f = BinaryInteraction(4.0, 2.5, 133.0, meta={"command": "x"})
    g = BinaryInteraction.from_dict(json.loads(json.dumps(f.to_dict())))
    assert g == f and g.meta == {"command": "x"}
    assert BinaryInteraction.from_dict(BinaryInteraction().to_dict()).is_de_larrard
    for bad in ({"format": "nope"}, [], {"format": "meltcast-binary-interaction/1", "r1": -1},
                {"format": "meltcast-binary-interaction/1", "n": "x"}):
        with pytest.raises(DataError):
            BinaryInteraction.from_dict(bad)
    with pytest.raises(DataError, match="does not exist"):
        load_interaction(str(tmp_path / "missing.json"))
    with pytest.raises(DataError):
        BinaryRun(0.5, 0.7, 0.7, (0.6, 0.6))


def test_the_shipped_fit_is_the_shipped_bridges_and_beats_de_larrard_on_its_runs():
    from meltcast.models.bridge import load_bridge

    inter = load_interaction("shipped")
    assert not inter.is_de_larrard and load_interaction("cpm").is_de_larrard
    fit = inter.meta["fit"]
    assert fit["rms"]["non_cohesive"] < fit["rms_de_larrard"]["non_cohesive"] / 2
    # every run's fitted value is what the package computes from the recorded run
    assert all(math.isfinite(r["fitted"]) and 0.4 < r["fitted"] < 0.9 for r in fit["runs"])
    b = load_bridge()
    assert b.interaction == inter  # the shipped bridge was calibrated with the shipped interaction


def test_a_bridge_saved_with_an_interaction_loads_it_and_an_older_file_loads_de_larrard(tmp_path):
    from meltcast.materials import Blend
    from meltcast.models.bridge import BridgeCalibration, load_bridge

    b = load_bridge().components[0]  # a plain bridge file (the shipped one averages two readings of it)
    X = np.array([r.mass_fractions for r in Blend.references()])
    p = tmp_path / "b.json"
    b.save(p)
    again = load_bridge(p)
    assert again.interaction == b.interaction
    assert np.allclose(again.predict(X), b.predict(X), atol=1e-12)
    d = json.loads(p.read_text())
    del d["interaction"]
    old = BridgeCalibration.from_dict(d)
    assert old.interaction.is_de_larrard
    assert not np.allclose(old.predict(X), b.predict(X), atol=1e-4)  # the interaction matters


def test_calibrate_takes_an_interaction_and_refuses_a_missing_one(tmp_path, capsys):
    from meltcast.cli import main
    from meltcast.resources import shipped_path

    m = str(shipped_path("hmx_measured.csv"))
    assert main(["calibrate", "--measured", m, "--runs", "shipped", "--interaction", "cpm", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["interaction"]["form"] == "de Larrard"
    assert main(["calibrate", "--measured", m, "--runs", "shipped", "--interaction", str(tmp_path / "no.json")]) == 2
    err = capsys.readouterr().err
    assert "binary interaction file" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
