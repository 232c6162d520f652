"""The command line, end to end: results, resume, interruption, and every bad input."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from meltcast.cli import main, optimize_main
from meltcast.models import CPMModel, get_model
from meltcast.rheology import relative_viscosity

from .conftest import script


def run_json(capsys, argv, entry=main):
    rc = entry(argv)
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def test_optimize_console_script_end_to_end(in_tmp, cli_env):
    t = time.perf_counter()
    p = subprocess.run([script("optimize"), "--solids", "0.7", "--shear", "10", "--json"],
                       capture_output=True, text=True, env=cli_env, timeout=120)
    wall = time.perf_counter() - t
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    for key in ("blend", "phi_m", "mu_r", "solids", "shear", "objective", "model", "study", "storage", "n_trials"):
        assert key in res
    assert set(res["blend"]) == {"S-3", "S-2", "S-1"}
    assert sum(res["blend"].values()) == pytest.approx(1.0, abs=1e-9)
    assert res["model"] == "gp" and res["objective"] == "viscosity" and res["kappa"] == 1.0
    # phi_m and its std are the shipped surrogate's prediction for the reported blend ...
    x = np.array([[res["blend"][k] for k in ("S-3", "S-2", "S-1")]])
    mean, sd = get_model("gp").predict(x, return_std=True)
    assert res["phi_m"] == pytest.approx(mean[0], rel=1e-9) and res["std"] == pytest.approx(sd[0], rel=1e-6)
    # ... and mu_r is the default viscosity model at the lower bound phi_m - 1 std
    assert res["mu_r"] == pytest.approx(relative_viscosity(0.7, mean[0] - sd[0], 10.0), rel=1e-6)
    # the optimum is no worse than any reference blend
    assert all(r["mu_r"] is None or res["mu_r"] <= r["mu_r"] for r in res["references"])
    assert (in_tmp / "studies" / f"{res['study']}.db").is_file()
    assert wall < 15.0, f"optimize took {wall:.1f} s"
    assert p.stderr == ""  # no progress bar when not on a terminal


def test_meltcast_optimize_is_optimize(in_tmp, capsys):
    a = run_json(capsys, ["optimize", "--trials", "15", "--json", "--study", "a"])
    b = run_json(capsys, ["--trials", "15", "--json", "--study", "b"], entry=optimize_main)
    assert a["blend"] == b["blend"] and a["mu_r"] == b["mu_r"]


def test_resume_adds_trials_and_keeps_settings(in_tmp, capsys):
    first = run_json(capsys, ["optimize", "--trials", "12", "--json"])
    second = run_json(capsys, ["optimize", "--trials", "8", "--json"])
    assert first["n_trials"] == 13  # 12 sampled + 1 polish
    assert second["n_trials"] == 13 + 9
    assert second["study"] == first["study"] and second["storage"] == first["storage"]
    assert second["mu_r"] <= first["mu_r"] + 1e-12
    import optuna

    st = optuna.load_study(study_name=first["study"], storage=first["storage"])
    assert len(st.user_attrs["runs"]) == 2 and st.user_attrs["solids"] == 0.7
    sampled = [t for t in st.trials if t.user_attrs.get("source") != "polish"]
    assert len(sampled) == 20
    # the resumed sampler did not repeat earlier points (polish trials may meet at the optimum)
    assert len({(t.params["u1"], t.params["u2"]) for t in sampled}) == len(sampled)


def test_resume_with_other_settings_is_refused(in_tmp, capsys):
    run_json(capsys, ["optimize", "--trials", "5", "--json", "--study", "s"])
    rc = main(["optimize", "--trials", "5", "--study", "s", "--solids", "0.6"])
    err = capsys.readouterr().err
    assert rc == 2 and "was created with solids = 0.7" in err


def test_packing_objective_maximises_phi_m(in_tmp, capsys):
    res = run_json(capsys, ["optimize", "--objective", "packing", "--model", "cpm", "--trials", "40", "--json"])
    grid = CPMModel().predict(np.random.default_rng(0).dirichlet([1, 1, 1], 5000))
    assert res["phi_m"] >= grid.max() - 1e-4
    assert res["objective"] == "packing"
    # with the surrogate the objective is the lower bound: no grid blend has a higher one
    res = run_json(capsys, ["optimize", "--objective", "packing", "--trials", "40", "--json"])
    X = np.random.default_rng(0).dirichlet([1, 1, 1], 5000)
    mean, sd = get_model("gp").predict(X, return_std=True)
    assert res["phi_m"] - res["std"] >= (mean - sd).max() - 1e-4


def test_kappa_zero_optimises_the_mean_and_bad_kappa_is_refused(in_tmp, capsys):
    res = run_json(capsys, ["optimize", "--objective", "packing", "--kappa", "0", "--trials", "40", "--json"])
    X = np.random.default_rng(0).dirichlet([1, 1, 1], 5000)
    assert res["phi_m"] >= get_model("gp").predict(X).max() - 1e-4
    assert main(["optimize", "--kappa", "-1"]) == 2
    assert "kappa -1 must be >= 0" in capsys.readouterr().err


def test_calibrated_optimize(in_tmp, capsys):
    (in_tmp / "m.csv").write_text("S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n0.5,0.3,0.2,0.8293\n0.6,0.1,0.3,0.7981\n")
    res = run_json(capsys, ["optimize", "--calibration", "m.csv", "--trials", "20", "--json"])
    assert res["model"] == "gp+cal" and res["model_settings"]["form"] in ("bias", "affine", "fines", "gp")
    assert len(res["model_settings"]["measurements"]) == 3
    res = run_json(capsys, ["optimize", "--calibration", "m.csv", "--calibration-form", "bias", "--trials", "20",
                            "--study", "cal-bias", "--json"])
    assert res["model_settings"]["form"] == "bias"


def test_bounds_are_respected(in_tmp, capsys):
    res = run_json(capsys, ["optimize", "--max-fine", "0.25", "--min-medium", "0.1", "--trials", "30", "--json"])
    assert res["blend"]["S-1"] <= 0.25 + 1e-9 and res["blend"]["S-2"] >= 0.1 - 1e-9
    assert "S-1max0.25" in res["study"]


def test_human_output_lists_best_and_references(in_tmp, capsys):
    assert main(["optimize", "--trials", "10"]) == 0
    out = capsys.readouterr().out
    assert "Best blend" in out and "G-5" in out and "G-9" in out and "Saved: sqlite:///" in out


BAD = [
    (["--solids", "1.5"], "solids content 1.5"),
    (["--solids", "0"], "solids content 0"),
    (["--solids", "abc"], "not a number"),
    (["--solids", "0.95"], "largest feasible solids content is below"),
    (["--shear", "0"], "shear rate 0"),
    (["--shear", "-3"], "shear rate -3"),
    (["--objective", "cost"], "unknown objective 'cost'"),
    (["--min-coarse", "0.6", "--min-fine", "0.5"], "bounds leave no feasible blend"),
    (["--max-fine", "1.5"], "must be 3 numbers in [0, 1]"),
    (["--storage", "sqlite:////no/such/dir/x.db"], "does not exist"),
    (["--storage", "nosuchdb://x"], "cannot open storage"),
    (["--model", "dem"], "unknown Phi_m model"),
    (["--calibration-form", "gp"], "--calibration-form gp needs --calibration CSV"),
]


@pytest.mark.parametrize("args, words", BAD)
def test_bad_input_is_one_line_exit_2(in_tmp, capsys, args, words):
    rc = main(["optimize", "--trials", "3", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert words in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_bad_input_through_the_real_script(in_tmp, cli_env):
    p = subprocess.run([script("optimize"), "--solids", "0.9"], capture_output=True, text=True,
                       env=cli_env, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and p.stderr.count("\n") == 1
    import re

    assert re.search(r"largest feasible solids content is below 0\.[67]\d{3}$", p.stderr.strip())


def test_corrupt_storage_file_is_reported_and_left_alone(in_tmp, capsys):
    (in_tmp / "studies").mkdir()
    bad = in_tmp / "studies" / "junk.db"
    bad.write_bytes(b"this is not sqlite" * 10)
    before = bad.read_bytes()
    rc = main(["optimize", "--trials", "3", "--study", "junk"])
    assert rc == 2 and "not an SQLite database" in capsys.readouterr().err
    assert bad.read_bytes() == before


def test_ctrl_c_keeps_completed_trials(in_tmp, cli_env):
    p = subprocess.Popen([script("optimize"), "--trials", "100000", "--study", "long", "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=cli_env)
    db = in_tmp / "studies" / "long.db"
    import optuna

    deadline = time.time() + 60
    n_done = 0
    while time.time() < deadline:
        time.sleep(0.5)
        if db.exists():
            try:
                st = optuna.load_study(study_name="long", storage=f"sqlite:///{db}")
                n_done = len([t for t in st.trials if t.state.name == "COMPLETE"])
            except Exception:
                n_done = 0
            if n_done >= 5:
                break
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    st = optuna.load_study(study_name="long", storage=f"sqlite:///{db}")
    complete = [t for t in st.trials if t.state.name == "COMPLETE"]
    assert len(complete) >= n_done >= 5
    assert all("phi_m" in t.user_attrs for t in complete)


def test_fit_cli_json(in_tmp, capsys):
    from meltcast.rheology import evaluate

    rng = np.random.default_rng(2)
    rows = ["solids,phi_m,shear_rate,mu_r"]
    for pm in (0.79, 0.83):
        for w in (0.3, 0.5, 0.6, 0.7, 0.75):
            for g in (0.1, 1, 10, 100):
                y = evaluate("modified", w, pm, g, mu=2.5, n=0.6, N=4.0) * np.exp(0.02 * rng.standard_normal())
                rows.append(f"{w},{pm},{g},{y}")
    (in_tmp / "m.csv").write_text("\n".join(rows) + "\n")
    res = run_json(capsys, ["fit", "m.csv", "--fix", "mu=2.5,N=4", "--json"])
    for key in ("params", "stderr", "r", "r2", "models"):
        assert key in res
    assert res["params"]["mu"] == 2.5 and res["params"]["N"] == 4.0
    assert res["params"]["n"] == pytest.approx(0.6, abs=0.02)
    assert {m["model"] for m in res["models"]} >= {"einstein", "maron-pierce", "eilers", "krieger-dougherty",
                                                    "chong", "nzihou", "modified", "paper"}
    rc = main(["fit", "missing.csv"])
    assert rc == 2 and "not found" in capsys.readouterr().err
    rc = main(["fit", "m.csv", "--fix", "x=1"])
    assert rc == 2 and "unknown parameter" in capsys.readouterr().err


def test_predict_cli(in_tmp, capsys):
    res = run_json(capsys, ["predict", "--blend", "50:30:20", "--model", "cpm", "--solids", "0.7", "--json"])
    assert res["phi_m"] == pytest.approx(CPMModel().predict(np.array([[0.5, 0.3, 0.2]]))[0])
    assert res["std"] == 0.0 and res["mu_r"] > 1
    rc = main(["predict", "--blend", "50:30:30"])
    assert rc == 2 and "sums to 110" in capsys.readouterr().err


def test_import_is_fast_and_compiles_nothing():
    code = ("import time, sys; t = time.perf_counter(); import meltcast; "
            "print(time.perf_counter() - t); print('numba' in sys.modules, 'optuna' in sys.modules)")
    best = min(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
                     .stdout.split()[0]) for _ in range(3))
    flags = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.split()[1:]
    assert best < 1.5
    assert flags == ["False", "False"]
