"""Calibration of Phi_m models to measured blends: the CSV, the forms, leave-one-out choice."""

import json
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meltcast.models.calibration import CalibratedModel, load_measured_csv
from meltcast.errors import DataError
from meltcast.models import CPMModel

from .conftest import script

MEASURED = "S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n0.5,0.3,0.2,0.8293\n0.6,0.1,0.3,0.7981\n"


def _write(tmp_path, text, name="m.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_the_science_md_blends(tmp_path):
    X, y = load_measured_csv(_write(tmp_path, MEASURED))
    assert X.shape == (3, 3) and np.allclose(y, [0.7932, 0.8293, 0.7981])


@pytest.mark.parametrize("text, match", [
    ("a,b,c,d\n0.4,0.5,0.1,0.79\n", "header must be"),
    ("S-3,S-2,S-1,phi_m\n0.4,0.5,0.2,0.79\n", "sum to 1"),
    ("S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,1.2\n", "must lie in"),
    ("S-3,S-2,S-1,phi_m\n0.4,x,0.1,0.7\n", "not four numbers"),
    ("S-3,S-2,S-1,phi_m\n", "no measurements"),
])
def test_bad_csv_is_refused(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        load_measured_csv(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_measured_csv(tmp_path / "none.csv")


def _synthetic(form):
    X = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3], [0.3, 0.3, 0.4], [0.7, 0.2, 0.1]])
    s = CPMModel().predict(X)
    y = {"bias": s - 0.02, "affine": 0.1 + 0.85 * s, "fines": s + 0.01 - 0.15 * X[:, 2]}[form]
    return X, y


@pytest.mark.parametrize("form", ["bias", "affine", "fines"])
def test_leave_one_out_finds_the_true_form(form):
    X, y = _synthetic(form)
    m = CalibratedModel(CPMModel()).fit(X, y)
    assert m.form_ == form
    assert m.loo_[form] < 1e-9
    assert np.allclose(m.predict(X), y, atol=1e-9)


def _smooth_departure(X):
    # a departure no parametric form holds: a bump centred on the middle of the simplex
    return -0.03 + 0.04 * np.exp(-np.sum((X - [0.5, 0.3, 0.2]) ** 2, axis=1) / (2 * 0.15**2))


def _simplex_points(n, seed):
    return np.random.default_rng(seed).dirichlet([2.0, 2.0, 2.0], size=n)


def test_gp_form_is_chosen_for_a_smooth_departure_and_predicts_held_out_blends():
    X = _simplex_points(15, 1)
    s = CPMModel().predict(X)
    noise = np.random.default_rng(2).normal(0, 0.002, X.shape[0])
    m = CalibratedModel(CPMModel(), noise=0.002).fit(X, s + _smooth_departure(X) + noise)
    assert m.form_ == "gp" and m.loo_["gp"] < min(m.loo_[f] for f in ("bias", "affine", "fines"))
    T = _simplex_points(200, 3)
    T = T[np.min(np.linalg.norm(T[:, None] - X[None], axis=2), axis=1) < 0.25]  # inside the data
    truth = CPMModel().predict(T) + _smooth_departure(T)
    mean, sd = m.predict(T, return_std=True)
    bias_only = CalibratedModel(CPMModel(), form="bias").fit(X, s + _smooth_departure(X) + noise)
    rmse = np.sqrt(np.mean((mean - truth) ** 2))
    assert rmse < 0.5 * np.sqrt(np.mean((bias_only.predict(T) - truth) ** 2))
    assert np.sqrt(np.mean(((mean - truth) / sd) ** 2)) < 2.0  # its std is honest where it has data


def test_gp_form_std_grows_away_from_the_measurements():
    X = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3]])
    y = CPMModel().predict(X) + np.array([0.02, 0.03, -0.01])
    m = CalibratedModel(CPMModel(), form="gp").fit(X, y)
    _, sd_near = m.predict(X, return_std=True)
    _, sd_far = m.predict(np.array([[0.05, 0.05, 0.9]]), return_std=True)
    assert np.all(sd_near < 0.8 * sd_far[0])
    assert np.allclose(m.predict(X), y, atol=3 * m.noise)  # close to the measurements, not exact
    assert m.describe()["gp"]["length_scale"] in (0.1, 0.15, 0.2, 0.3, 0.5, 1.0)


def test_std_includes_the_calibration_error():
    X, y = _synthetic("fines")
    y = y + np.array([0.004, -0.003, 0.002, -0.004, 0.001])
    m = CalibratedModel(CPMModel(), form="bias").fit(X, y)
    _, sd = m.predict(X, return_std=True)
    assert np.allclose(sd, m.loo_["bias"]) and sd[0] > 0.005


def test_too_few_measurements_for_a_form():
    X, y = _synthetic("bias")
    with pytest.raises(DataError, match="at least 3"):
        CalibratedModel(CPMModel(), form="affine").fit(X[:2], y[:2])
    m = CalibratedModel(CPMModel()).fit(X[:2], y[:2])  # auto falls back to bias
    assert m.form_ == "bias"


def test_predict_cli_with_calibration(tmp_path, cli_env):
    p = _write(tmp_path, MEASURED)
    out = subprocess.run([script("meltcast"), "predict", "--blend", "40:40:20", "--model", "cpm",
                          "--calibration", str(p), "--json"], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert 0.7 < d["phi_m"] < 0.9 and d["std"] > 0
    assert d["calibration"]["form"] in ("bias", "affine", "fines", "gp")
    bad = _write(tmp_path, "x,y\n1,2\n", "bad.csv")
    out = subprocess.run([script("meltcast"), "predict", "--blend", "G-5", "--calibration", str(bad)],
                         capture_output=True, text=True, env=cli_env)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "header" in out.stderr


def test_optimize_api_calibrates_from_a_csv(tmp_path):
    from meltcast.study import optimize

    p = _write(tmp_path, MEASURED)
    res = optimize(0.7, 10.0, model="cpm", trials=15, calibration=p, calibration_form="fines",
                   storage=f"sqlite:///{tmp_path / 's.db'}", study="cal", polish=False)
    cal = CalibratedModel.from_csv(CPMModel(), p, "fines")
    assert res.model_settings["form"] == "fines" and res.model_settings["source"] == str(p)
    assert res.phi_m == pytest.approx(float(cal.predict(res.blend.mass_fractions[None, :])[0]))


@settings(max_examples=15, deadline=None)
@given(shift=st.floats(-0.05, 0.05), perm=st.permutations(range(5)))
def test_gp_form_is_shift_equivariant_and_ignores_row_order(shift, perm):
    X = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3], [0.3, 0.3, 0.4], [0.7, 0.2, 0.1]])
    y = CPMModel().predict(X) + _smooth_departure(X)
    T = _simplex_points(20, 5)
    a = CalibratedModel(CPMModel(), form="gp").fit(X, y)
    b = CalibratedModel(CPMModel(), form="gp").fit(X[list(perm)], y[list(perm)] + shift)
    ma, sa = a.predict(T, return_std=True)
    mb, sb = b.predict(T, return_std=True)
    assert b.gp_length_ == a.gp_length_
    assert np.allclose(mb, ma + shift, atol=1e-9) and np.allclose(sb, sa, atol=1e-9)


def test_one_measurement_gives_strict_json_and_at_least_the_measurement_std(tmp_path, cli_env):
    p = _write(tmp_path, "S-3,S-2,S-1,phi_m\n0.5,0.3,0.2,0.8293\n")
    out = subprocess.run([script("meltcast"), "predict", "--blend", "G-1", "--model", "cpm", "--calibration", str(p),
                          "--json"], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 0, out.stderr

    def refuse(c):
        raise ValueError(f"not JSON: {c}")

    d = json.loads(out.stdout, parse_constant=refuse)
    assert d["calibration"]["form"] == "bias" and d["calibration"]["loo_rmse"] == {"bias": None}
    assert d["std"] >= 0.005  # one measurement cannot make the prediction surer than it is


def test_cli_offers_exactly_the_calibration_forms():
    from meltcast.models.calibration import FORMS
    from meltcast.cli.common import CALIBRATION_FORMS

    assert CALIBRATION_FORMS == ("auto", *FORMS)


def test_a_study_rebuilds_its_calibration_with_the_same_noise():
    from meltcast.report.core import _model_from_settings

    X, y = _synthetic("bias")
    m = CalibratedModel(CPMModel(), form="bias", noise=0.02).fit(X, y)  # noise above the LOO error
    again = _model_from_settings(m.describe())
    T = _simplex_points(5, 7)
    assert np.allclose(again.predict(T, return_std=True), m.predict(T, return_std=True))
    assert m.predict(T, return_std=True)[1].min() >= 0.02
