"""``optimize``, ``predict``, ``campaign`` and ``surrogate`` on the command line: the shipped data
stays untouched, default study names follow the settings, and the output says what it means."""

import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from meltcast.campaign import Dataset
from meltcast.cli import main
from meltcast.resources import SHIPPED_DATASET, shipped_path
from meltcast.study.uncertainty import FIDELITY_ERROR

ROOT = shipped_path(SHIPPED_DATASET).parent.parent
MEASURED = "S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n0.5,0.3,0.2,0.8293\n0.6,0.1,0.3,0.7981\n"


def run_json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def _git(cwd, *args):
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True,
                          capture_output=True, text=True).stdout


def test_verify_in_a_clone_leaves_git_status_clean_and_the_shipped_data_unchanged(tmp_path, monkeypatch, capsys):
    # a clone's layout: the tracked shipped CSV at surrogate/, studies/ with its .gitkeep, the .gitignore
    clone = tmp_path / "clone"
    (clone / "surrogate").mkdir(parents=True)
    (clone / "studies").mkdir()
    shutil.copy(ROOT / ".gitignore", clone / ".gitignore")
    shutil.copy(shipped_path(SHIPPED_DATASET), clone / "surrogate" / SHIPPED_DATASET)
    (clone / "studies" / ".gitkeep").write_text("")
    _git(clone, "init", "-q")
    _git(clone, "add", "-A")
    _git(clone, "commit", "-q", "-m", "clone")
    installed = shipped_path(SHIPPED_DATASET).read_bytes()
    monkeypatch.chdir(clone)
    rc = main(["optimize", "--verify", "1", "--verify-fidelity", "smoke", "--trials", "5", "--no-polish",
               "--workers", "1", "--quiet"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert _git(clone, "status", "--porcelain", "--untracked-files=all") == ""
    assert shipped_path(SHIPPED_DATASET).read_bytes() == installed
    rows = Dataset(clone / "studies" / "campaign.csv").rows()
    assert len(rows) == 1 and rows[0]["fidelity"] == "smoke" and rows[0]["status"] == "ok"
    assert "runs appended to studies/campaign.csv" in out.out


@pytest.mark.parametrize("argv", [
    ["optimize", "--verify", "1", "--trials", "3", "--dataset", "shipped"],
    ["optimize", "--verify", "1", "--trials", "3", "--dataset", str(shipped_path(SHIPPED_DATASET))],
    ["campaign", "--dataset", "shipped", "--fidelity", "smoke", "--n-space", "0"],
])
def test_the_shipped_dataset_is_never_opened_for_appending(in_tmp, capsys, argv):
    before = shipped_path(SHIPPED_DATASET).read_bytes()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "shipped with meltcast (read-only)" in err
    assert shipped_path(SHIPPED_DATASET).read_bytes() == before
    assert not (in_tmp / "studies" / "campaign.csv").exists()


def test_surrogate_reads_the_shipped_dataset_anywhere_and_combines_datasets_explicitly(in_tmp, capsys):
    alone = run_json(capsys, ["surrogate", "--json"])  # from an empty folder: the installed data
    shipped_rows = [r for r in Dataset(shipped_path(SHIPPED_DATASET)).rows() if r["status"] == "ok"]
    assert alone["n_runs"] == len(shipped_rows)
    own = Dataset(in_tmp / "studies" / "campaign.csv")
    for r in shipped_rows[:2]:
        own.append({**r, "seed": r["seed"] + 100})
    both = run_json(capsys, ["surrogate", "--dataset", "shipped", "--dataset", "studies/campaign.csv", "--json"])
    assert both["n_runs"] == len(shipped_rows) + 2


def test_default_study_names_follow_every_setting_a_resume_refuses(in_tmp, capsys):
    default = run_json(capsys, ["optimize", "--trials", "3", "--no-polish", "--json"])
    assert default["study"] == "viscosity-s0.7-g10-dem"  # the default run keeps its short name
    names = {default["study"]}
    (in_tmp / "m.csv").write_text(MEASURED)
    for extra in (["--kappa", "0"], ["--convention", "volume"], ["--viscosity-model", "krieger-dougherty"],
                  ["--calibration", "m.csv"], ["--calibration", "m.csv", "--calibration-form", "bias"]):
        res = run_json(capsys, ["optimize", "--trials", "3", "--no-polish", "--json", *extra])
        assert res["study"] not in names, extra  # a study of its own, not a refusal
        names.add(res["study"])
        assert (in_tmp / "studies" / f"{res['study']}.db").is_file()
    # naming a study explicitly still refuses other settings
    assert main(["optimize", "--trials", "3", "--study", default["study"], "--kappa", "0"]) == 2
    assert "was created with kappa = 1.0" in capsys.readouterr().err


def test_a_study_never_mixes_trials_of_two_phi_m_models(in_tmp, capsys):
    """The same model name with other content (a re-fitted shipped bridge, another --surrogate
    file) is another study; an explicit --study of the other model, or a study from before the
    model's content was recorded, is refused, and the study file is left as it was."""
    import optuna

    from meltcast.models.bridge import BridgeCalibration, load_bridge
    from meltcast.models.interaction import BinaryInteraction

    default = run_json(capsys, ["optimize", "--trials", "3", "--no-polish", "--json"])
    b = load_bridge().components[0]  # the shipped file averages two readings (each an amplitude average)
    other = BinaryInteraction(6.0, 2.0, b.interaction.B0)
    alt = BridgeCalibration(b.response, K=b.K, interaction=other).fit(b.X_, b.y_)
    alt.save(in_tmp / "alt.json")
    res = run_json(capsys, ["optimize", "--trials", "3", "--no-polish", "--json", "--surrogate", "alt.json"])
    assert res["study"].startswith(default["study"] + "-m") and res["study"] != default["study"]
    db = in_tmp / "studies" / f"{default['study']}.db"
    before = db.read_bytes()
    assert main(["optimize", "--trials", "3", "--surrogate", "alt.json", "--study", default["study"]]) == 2
    assert "was created with phi_model" in capsys.readouterr().err
    assert db.read_bytes() == before
    # a study from before phi_model was recorded
    storage = optuna.storages.RDBStorage(f"sqlite:///{db}")
    from optuna.storages._rdb import models

    session = storage.scoped_session()
    session.query(models.StudyUserAttributeModel).filter_by(key="phi_model").delete()
    session.commit()
    storage.remove_session()
    storage.engine.dispose()
    before = db.read_bytes()
    # the default command goes on in a study of this model's own, and says so
    res = run_json(capsys, ["optimize", "--trials", "3", "--no-polish", "--json"])
    assert res["study"].startswith(default["study"] + "-m") and res["n_trials"] == 3
    assert main(["optimize", "--trials", "3", "--no-polish"]) == 0
    assert "holds trials of another Phi_m model" in capsys.readouterr().err
    # naming the old study refuses it
    assert main(["optimize", "--trials", "3", "--study", default["study"]]) == 2
    assert "did not record which Phi_m model" in capsys.readouterr().err
    assert db.read_bytes() == before


def test_output_says_what_phi_m_mu_r_and_plus_minus_are(in_tmp, capsys):
    assert main(["optimize", "--trials", "10"]) == 0
    text = capsys.readouterr().out
    assert "maximum packing fraction" in text and "relative viscosity" in text
    assert "+- is one standard deviation" in text and "posterior std" in text
    res = run_json(capsys, ["optimize", "--trials", "10", "--json"])
    # the default (the calibrated DEM bridge): its posterior std is the whole uncertainty
    assert res["total_std"] == pytest.approx(res["std"], rel=1e-9) and res["std"] > 0
    assert f"Phi_m = {res['phi_m']:.4f} +- {res['total_std']:.4f}" in text
    assert main(["optimize", "--trials", "10", "--model", "gp"]) == 0
    text = capsys.readouterr().out
    assert "DEM fidelity error" in text
    res = run_json(capsys, ["optimize", "--trials", "10", "--model", "gp", "--json"])
    # the surrogate: its std and the campaign level's error in quadrature
    assert res["total_std"] == pytest.approx(math.hypot(res["std"], FIDELITY_ERROR["campaign"]), rel=1e-9)
    assert f"Phi_m = {res['phi_m']:.4f} +- {res['total_std']:.4f}" in text
    assert res["uncertainty"]["fidelity_std"] == FIDELITY_ERROR["campaign"]
    # the mean and the lower bound are named apart
    assert res["phi_m_lcb"] == pytest.approx(res["phi_m"] - res["std"]) and res["mu_r_lcb"] > res["mu_r"]
    assert "max_phi_m_lcb" in res and "max_phi_m" not in res
    assert res["max_phi_m_lcb"] >= res["phi_m_lcb"] - 1e-3


def test_predict_and_the_reference_table_agree_on_mu_r(in_tmp, capsys):
    res = run_json(capsys, ["optimize", "--trials", "5", "--no-polish", "--json"])
    g5 = next(r for r in res["references"] if r["name"] == "G-5")
    p = run_json(capsys, ["predict", "--blend", "G-5", "--solids", "0.7", "--shear", "10", "--json"])
    assert p["mu_r"] == pytest.approx(g5["mu_r"], rel=1e-12) and p["phi_m"] == pytest.approx(g5["phi_m"])
    assert p["total_std"] == pytest.approx(g5["total_std"], rel=1e-12)
    assert main(["predict", "--blend", "G-5", "--solids", "0.7"]) == 0
    assert f"mu_r = {g5['mu_r']:,.1f}" in capsys.readouterr().out


def test_a_blend_outside_the_calibrated_region_is_flagged(in_tmp, capsys):
    (in_tmp / "m.csv").write_text(MEASURED)  # three blends on one line of the simplex
    far = run_json(capsys, ["predict", "--blend", "80:10:10", "--calibration", "m.csv", "--json"])
    assert far["region_note"] and "outside the validated region" in far["region_note"]
    on = run_json(capsys, ["predict", "--blend", "G-5", "--calibration", "m.csv", "--json"])
    assert on["region_note"] is None
    assert main(["predict", "--blend", "80:10:10", "--calibration", "m.csv"]) == 0
    assert "Note: outside the validated region" in capsys.readouterr().out
    # the surrogate was trained over the whole simplex (corners and edges)
    assert run_json(capsys, ["predict", "--blend", "80:10:10", "--model", "gp", "--json"])["region_note"] is None
    # the DEM bridge (default) carries a discrepancy fitted at the three measured blends only
    note = run_json(capsys, ["predict", "--blend", "80:10:10", "--json"])["region_note"]
    assert note and "measured blends the DEM bridge was calibrated on" in note


def test_an_analytic_model_has_no_plus_minus(in_tmp, capsys):
    res = run_json(capsys, ["optimize", "--model", "cpm", "--trials", "5", "--no-polish", "--json"])
    assert res["std"] == 0.0 and res["total_std"] is None and res["mu_r"] == res["mu_r_lcb"]
    assert main(["predict", "--blend", "G-5", "--model", "cpm"]) == 0
    out = capsys.readouterr().out
    assert "+-" not in out.splitlines()[0] and "no error estimate" in out


def test_predict_json_is_strict(in_tmp, capsys):
    out = main(["predict", "--blend", "G-1", "--model", "cpm", "--json"])
    text = capsys.readouterr().out
    assert out == 0
    d = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert d["total_std"] is None and np.isfinite(d["phi_m"])
