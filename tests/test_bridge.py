"""The scale bridge (DEM-calibrated CPM) and its Bayesian calibration: ``meltcast.models.bridge``
and the DEM design of ``meltcast.campaign.calibrate``."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from meltcast.errors import DataError, MeltcastError
from meltcast.materials import HMX_CLASSES, Blend
from meltcast.models.base import CPMModel
from meltcast.models.bridge import (GP_STDS, BridgeCalibration, BridgeModel, DiscrepancyPrior, MonoResponse,
                                    bond_number, load_bridge)


def _rows(phi0=0.60, drop=0.15, slope_mu=0.05):
    """A synthetic DEM response: phi falls with log Bo (to a plateau) and with friction."""
    out = []
    for b in (0.0, 10.0, 100.0, 1000.0, 3000.0):
        for m in (0.15, 0.35, 0.6):
            z = min(math.log10(1 + b), 3.0) / 3.0
            out.append({"bond": b, "friction": m, "phi_core": phi0 - drop * z - slope_mu * (m - 0.15)})
    return out


X3 = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3]])


def test_bond_number_matches_jkr_pull_off_over_weight():
    # two equal spheres: F = 3/2 pi (2 gamma) R*, R* = d/4; weight rho g pi d^3 / 6
    d, g, rho = 24.0, 0.043, 1905.0
    F = 1.5 * math.pi * 2 * g * (d * 1e-6 / 4)
    W = rho * 9.81 * math.pi * (d * 1e-6) ** 3 / 6
    assert bond_number(d, g, rho) == pytest.approx(F / W, rel=1e-12)


def test_vectorised_cpm_equals_the_reference_solver():
    from meltcast.models.cpm import cpm_interaction_matrices, cpm_packing_density, cpm_packing_density_many

    rng = np.random.default_rng(0)
    for _ in range(100):
        m = int(rng.integers(2, 30))
        d = np.sort(rng.uniform(1, 1000, m))[::-1]
        B = rng.uniform(0.5, 0.95, (3, m))
        Ms = cpm_interaction_matrices(d, B)
        y = rng.dirichlet(np.ones(m) * rng.uniform(0.1, 2), size=5)
        y[y < 0.01] = 0
        y /= y.sum(axis=1, keepdims=True)
        K = rng.uniform(3, 15)
        got = cpm_packing_density_many(y, B, Ms, K)
        want = np.stack([cpm_packing_density(y, B[j], Ms[j], K) for j in range(3)], axis=1)
        np.testing.assert_allclose(got, want, atol=1e-12, rtol=0)


def test_response_interpolates_and_holds_the_plateau():
    r = MonoResponse(_rows())
    assert r.predict(np.array([0.0]), 0.15)[0] == pytest.approx(0.60, abs=3e-3)
    assert r.predict(np.array([1000.0]), 0.15)[0] == pytest.approx(0.45, abs=3e-3)
    # beyond the largest Bond number run: held at its end, not reverting to the mean
    far = r.predict(np.array([1e6]), 0.15)[0]
    assert far == pytest.approx(r.predict(np.array([3000.0]), 0.15)[0], abs=1e-12)
    mean, sd = r.predict(np.array([30.0, 300.0]), 0.3, return_std=True)
    assert mean.shape == sd.shape == (2,) and np.all(sd >= 0)


def test_saved_response_is_scikit_learn_s_gp_without_importing_it():
    """A response loaded from its theta is evaluated in numpy: the same mean and latent std as
    scikit-learn's regressor with that kernel, and loading the shipped bridge (what ``optimize``
    does) leaves scikit-learn unimported."""
    import subprocess
    import sys

    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    fitted = MonoResponse(_rows(drop=0.2, slope_mu=0.08))
    r = MonoResponse.from_dict(json.loads(json.dumps(fitted.to_dict())))
    np.testing.assert_array_equal(r.theta_, fitted.theta_)
    k = (ConstantKernel() * RBF([1.0, 1.0]) + WhiteKernel()).clone_with_theta(r.theta_)
    gp = GaussianProcessRegressor(k, optimizer=None).fit(r.Z_, np.array([x["phi_core"] for x in r.rows]) - r.mean_)
    rng = np.random.default_rng(3)
    bo, mu = 10.0 ** rng.uniform(-1, 3.4, 50), rng.uniform(0.15, 0.6, 50)
    mean, sd = r.predict(bo, mu, return_std=True)
    m_ref, s_ref = gp.predict(np.stack([np.log10(1 + bo), mu], axis=1), return_std=True)
    np.testing.assert_allclose(mean, m_ref + r.mean_, atol=1e-12)
    np.testing.assert_allclose(sd, np.sqrt(np.maximum(s_ref**2 - r.noise_var_, 0.0)), atol=1e-9)
    assert np.ptp(sd) > 0  # the std is not trivially constant
    code = "import sys; from meltcast.models.bridge import load_bridge; load_bridge(); print('sklearn' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_bridge_without_adhesion_is_the_cpm_with_the_dem_monosized_packing():
    """gamma = 0: every bin packs at phi_DEM(Bo=0, mu); the bridge is then the plain CPM with that
    phi_mono for all classes."""
    r = MonoResponse(_rows())
    mu = 0.35
    phi0 = float(r.predict(np.array([0.0]), mu)[0])
    import dataclasses

    cls = tuple(dataclasses.replace(c, phi_mono=phi0) for c in HMX_CLASSES)
    X = np.array([b.mass_fractions for b in Blend.references()])
    got = BridgeModel(response=r, surface_energy=0.0, friction=mu).predict(X)
    want = CPMModel(classes=cls).predict(X)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_cohesion_loosens_fine_rich_blends_most():
    r = MonoResponse(_rows())
    X = np.array([[0.8, 0.2, 0.0], [0.4, 0.3, 0.3]])
    dry = BridgeModel(response=r, surface_energy=0.0).predict(X)
    wet = BridgeModel(response=r, surface_energy=1e-3).predict(X)
    loss = dry - wet
    assert loss[1] > loss[0] > -1e-9


def test_calibration_recovers_parameters_from_its_own_model():
    """Measurements made by the forward model at known parameters: the posterior must hold them."""
    r = MonoResponse(_rows())
    true_lg, true_mu = -3.5, 0.45
    X = np.array([b.mass_fractions for b in Blend.references()])
    y = BridgeModel(response=r, surface_energy=10**true_lg, friction=true_mu).predict(X)
    m = BridgeCalibration(r, prior=DiscrepancyPrior(bias_std=0.005, gp_std=0.002, noise_std=0.001)).fit(X, y)
    s = m.posterior_summary()
    assert abs(s["params"]["log10_surface_energy"] - true_lg) < 2 * s["std"]["log10_surface_energy"] + 0.1
    assert abs(s["params"]["friction"] - true_mu) < 2 * s["std"]["friction"] + 0.05
    loo = m.loo()
    assert loo["loo_rmse"] < 0.005 and len(loo["loo"]) == 9


def test_prediction_std_includes_parameter_uncertainty():
    r = MonoResponse(_rows())
    m = BridgeCalibration(r).fit(X3, np.array([0.7932, 0.8293, 0.7981]))
    mu, sd = m.predict(X3, return_std=True)
    # at the measured blends the std is at least what the discrepancy leaves (never zero) ...
    assert np.all(sd > 0)
    # ... and far from them (a corner) it is larger than at them
    _, sd_far = m.predict(np.array([[0.0, 0.0, 1.0]]), return_std=True)
    assert sd_far[0] > sd.max()


def test_log_evidence_is_the_prior_average_of_the_gaussian_likelihood():
    """Against a brute force with scipy: the density of y under each grid point's model (offset,
    discrepancy and noise as one Gaussian), averaged over the uniform grid; and it prefers the
    structure the data were made by."""
    from scipy.stats import multivariate_normal

    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    m = BridgeCalibration(r).fit(X3, y)
    C = m._cov(m.X_)
    dens = [multivariate_normal(mean=m.H_[:, j], cov=C).pdf(y) for j in range(m.H_.shape[1])]
    assert m.log_evidence() == pytest.approx(math.log(np.mean(dens)), abs=1e-9)
    # data made by the model at K 4.75 are more probable under K 4.75 than under K 12
    prior = DiscrepancyPrior(bias_std=0.01, gp_std=0.002, noise_std=0.002)
    X = np.array([b.mass_fractions for b in Blend.references()])
    made = BridgeModel(response=r, surface_energy=1e-4, friction=0.4).predict(X)
    z = {K: BridgeCalibration(r, K=K, prior=prior).fit(X, made).log_evidence() for K in (4.75, 12.0)}
    assert z[4.75] > z[12.0] + 1.0


def test_save_load_round_trip(tmp_path):
    r = MonoResponse(_rows())
    m = BridgeCalibration(r).fit(X3, np.array([0.7932, 0.8293, 0.7981]), source="m.csv")
    p = m.save(tmp_path / "b.json")
    m2 = load_bridge(p)
    Xq = np.array([b.mass_fractions for b in Blend.references()])
    np.testing.assert_allclose(m2.predict(Xq), m.predict(Xq), atol=1e-9)
    d = json.loads(p.read_text())
    assert set(d["posterior"]) >= {"params", "std", "correlation"} and d["loo"]["loo_rmse"] >= 0


def test_bad_files_are_one_line_errors(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(DataError, match="cannot read"):
        load_bridge(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(DataError, match="not a meltcast DEM bridge"):
        load_bridge(p)
    with pytest.raises(DataError, match="does not exist"):
        load_bridge(tmp_path / "none.json")
    with pytest.raises(DataError, match=">= 3 runs"):
        MonoResponse(_rows()[:2])
    with pytest.raises(MeltcastError, match="not calibrated"):
        BridgeCalibration(MonoResponse(_rows())).predict(X3)


def test_shipped_bridge_loads_and_ranks_with_std():
    m = load_bridge()
    X = np.array([b.mass_fractions for b in Blend.references()])
    mu, sd = m.predict(X, return_std=True)
    assert np.all((mu > 0.5) & (mu < 0.95)) and np.all(sd > 0)
    assert m.meta_["path"] == "shipped:hmx_dem.json"
    assert m.meta_.get("n_runs", 0) >= 15  # the provenance of the shipped calibration


def test_joint_predictive_moments_and_draws():
    """predict_cov's diagonal is predict's std; the seeded draws have its mean and covariance;
    a new measurement adds the noise on the diagonal only; at a measured blend the draws of the
    model (no noise) stay within a few noise stds of the measurement."""
    m = load_bridge()
    X = np.array([b.mass_fractions for b in Blend.references()])
    mu, sd = m.predict(X, return_std=True)
    mc, C = m.predict_cov(X)
    np.testing.assert_allclose(mc, mu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), sd, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(C) > -1e-12)
    _, Cm = m.predict_cov(X, measurement=True)
    np.testing.assert_allclose(Cm - C, m.prior.noise_std**2 * np.eye(len(X)), atol=1e-15)
    S = m.sample(X, 40000, seed=3)
    assert S.shape == (40000, len(X))
    np.testing.assert_allclose(S.mean(axis=0), mu, atol=4 * sd.max() / math.sqrt(40000) * 3)
    np.testing.assert_allclose(np.cov(S.T), C, atol=0.05 * sd.max() ** 2 * 3)
    np.testing.assert_array_equal(S, m.sample(X, 40000, seed=3))
    i5 = [b.name for b in Blend.references()].index("G-5")
    assert abs(S[:, i5].mean() - 0.8293) < 3 * m.prior.noise_std


def test_shipped_default_averages_the_readings_of_the_spreads_by_evidence():
    """The shipped bridge is the log10 and ln readings averaged at prior odds 3:1, weighted by
    each one's evidence; its mean and std are the mixture's; its leave-one-out refits the
    weights on the other blends; saving and loading keeps it."""
    from meltcast.models.bridge import BridgeMixture

    m = load_bridge()
    assert isinstance(m, BridgeMixture) and m.labels == ["log10", "ln"]
    np.testing.assert_allclose(m.prior_w, [0.75, 0.25])
    assert [c.log_base for c in m.components[1].classes] == [math.e] * 3
    assert m.classes == HMX_CLASSES  # the materials' own reading first
    z = np.array([c.log_evidence() for c in m.components])
    w = m.prior_w * np.exp(z - z.max())
    np.testing.assert_allclose(m.weights_, w / w.sum(), rtol=1e-12)
    assert 0.05 < m.weights_[1] < 0.95  # both readings carry weight
    X = np.array([b.mass_fractions for b in Blend.references()])
    (m0, s0), (m1, s1) = (c.predict(X, return_std=True) for c in m.components)
    mu, sd = m.predict(X, return_std=True)
    w0, w1 = m.weights_
    np.testing.assert_allclose(mu, w0 * m0 + w1 * m1, atol=1e-14)
    np.testing.assert_allclose(sd**2, w0 * (s0**2 + m0**2) + w1 * (s1**2 + m1**2) - mu**2, atol=1e-12)
    mc, C = m.predict_cov(X)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), sd, rtol=1e-9)
    # leave-one-out: G-9 predicted from G-1 and G-5 (and the six below G-5's value), both
    # readings and the weights refitted on them
    loo = m.loo()["loo"][2]
    assert m.below_ is not None and m.components[0].below_without(2)[1].size == 6
    subs = [c.refit(m.X_[:2], m.y_[:2], below=m.below_) for c in m.components]
    zs = np.array([c.log_evidence() for c in subs])
    ws = m.prior_w * np.exp(zs - zs.max())
    ws /= ws.sum()
    assert loo["predicted"] == pytest.approx(sum(wk * c.predict(m.X_[2:])[0] for wk, c in zip(ws, subs)), abs=1e-12)
    assert not np.allclose(ws, m.weights_)  # the weights moved with the data


def test_mixture_save_load_and_bad_priors(tmp_path):
    from meltcast.models.bridge import BridgeMixture

    m = load_bridge()
    X = np.array([b.mass_fractions for b in Blend.references()])
    p = m.save(tmp_path / "mix.json")
    again = load_bridge(p)
    assert isinstance(again, BridgeMixture)
    np.testing.assert_allclose(again.predict(X), m.predict(X), atol=1e-14)
    with pytest.raises(MeltcastError, match="must be > 0"):
        BridgeMixture(m.components, [1.0, 0.0], m.labels)
    with pytest.raises(MeltcastError, match="one prior weight"):
        BridgeMixture(m.components, [1.0], m.labels)


def test_calibrate_ln_prior_zero_is_the_single_reading(tmp_path, capsys):
    from meltcast.cli import main
    from meltcast.resources import shipped_path

    m = str(shipped_path("hmx_measured.csv"))
    assert main(["calibrate", "--measured", m, "--below", str(shipped_path("hmx_below.csv")), "--runs", "shipped",
                 "--ln-prior", "0", "--json", "-o", str(tmp_path / "one.json")]) == 0
    res = json.loads(capsys.readouterr().out)
    one = load_bridge(tmp_path / "one.json")
    from meltcast.models.bridge import AmplitudeAverage

    assert isinstance(one, AmplitudeAverage) and res["readings"] is None  # one reading, its amplitude averaged
    assert res["discrepancy"]["values"] == list(GP_STDS)
    shipped = load_bridge()
    X = np.array([b.mass_fractions for b in Blend.references()])
    np.testing.assert_allclose(one.predict(X), shipped.components[0].predict(X), atol=1e-14)
    from meltcast.models.bridge import HMX_LN_PRIOR

    assert main(["calibrate", "--help"]) == 0
    assert f"P = {HMX_LN_PRIOR:g}, meltcast.models.bridge.HMX_LN_PRIOR" in " ".join(capsys.readouterr().out.split())
    for bad in ("1", "-0.1", "nan"):
        assert main(["calibrate", "--measured", m, "--runs", "shipped", "--ln-prior", bad]) == 2
        err = capsys.readouterr().err
        assert "--ln-prior" in err and "[0, 1)" in err and err.count("\n") == 1


def test_the_readings_to_average_keep_the_materials_own_first():
    from meltcast.cli.data import _readings

    r = _readings(HMX_CLASSES)
    assert list(r) == ["log10", "ln"] and r["log10"] == HMX_CLASSES
    assert [c.log_base for c in r["ln"]] == [math.e] * 3 and [c.sigma for c in r["ln"]] == [c.sigma for c in HMX_CLASSES]
    ln_first = _readings(r["ln"])
    assert list(ln_first) == ["ln", "log10"] and ln_first["log10"] == HMX_CLASSES
    with pytest.raises(MeltcastError, match="different bases"):
        _readings((HMX_CLASSES[0], HMX_CLASSES[1].with_(log_base=math.e), HMX_CLASSES[2]))
    with pytest.raises(MeltcastError, match="use --ln-prior 0"):
        _readings(tuple(c.with_(sigma=0.0) for c in HMX_CLASSES))


def test_refit_keeps_every_setting_and_leaves_the_original_alone():
    # the kriging believer of `suggest` refits the user's calibration: on the same measurements
    # it must be the same model (it once fell back to de Larrard's interaction functions)
    m = load_bridge()
    X = np.array([b.mass_fractions for b in Blend.references()])
    before = m.predict(X)
    r = m.refit(m.X_, m.y_, below=m.below_)  # the censored six are data, given like the measurements
    assert r is not m and r.interaction.describe() == m.interaction.describe()
    assert np.array_equal(r.predict(X), before)
    from meltcast.study.suggest import _refit

    assert np.array_equal(_refit(m, m.X_, m.y_).predict(X), before)
    r2 = m.refit(m.X_[:2], m.y_[:2])
    assert not np.allclose(r2.predict(X), before)
    assert np.array_equal(m.predict(X), before) and m.y_.size == 3


def test_run_log_resumes_and_cuts_a_torn_line(tmp_path):
    from meltcast.campaign.calibrate import RunLog

    log = RunLog(tmp_path / "runs.jsonl")
    log.append({"key": "a", "status": "ok"})
    with open(log.path, "a") as f:
        f.write('{"key": "b", "sta')  # a crash mid-write
    assert [r["key"] for r in log.rows()] == ["a"]
    log.append({"key": "c", "status": "ok"})
    assert log.done() == {"a", "c"}
    bad = tmp_path / "bad.jsonl"
    bad.write_text("hello\n")
    with pytest.raises(DataError, match="not a calibration run"):
        RunLog(bad).rows()


def test_calibrate_smoke_end_to_end_and_resumes(tmp_path, capsys):
    """``meltcast calibrate --fidelity smoke --json``: DEM pours, emulator, posterior, LOO; the keys
    the issue names; a second call reruns no DEM run and gives the same answer."""
    from meltcast.campaign.calibrate import CAL_FIDELITIES, RunLog
    from meltcast.cli import main

    m = tmp_path / "m.csv"
    m.write_text("S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n0.5,0.3,0.2,0.8293\n0.6,0.1,0.3,0.7981\n")
    runs, saved = tmp_path / "runs.jsonl", tmp_path / "dem.json"
    argv = ["calibrate", "--measured", str(m), "--fidelity", "smoke", "--runs", str(runs), "--workers", "1",
            "-o", str(saved), "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"params", "std", "loo_rmse", "loo", "correlation"} <= set(res)
    assert set(res["params"]) >= {"surface_energy", "friction"} and len(res["loo"]) == 3
    fid = CAL_FIDELITIES["smoke"]
    assert res["runs"]["ok"] == len(fid.bonds) * len(fid.frictions) and res["runs"]["failed"] == 0
    rows = [r for r in RunLog(runs).rows() if r["status"] == "ok"]
    phi = {(r["bond"], r["friction"]): r["phi_core"] for r in rows}
    # cohesion loosens a monosized bed (Bo 300 against none, at either friction)
    assert all(phi[(300.0, mu)] < phi[(0.0, mu)] - 0.05 for mu in fid.frictions)
    assert main(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["runs"]["submitted"] == 0 and again["loo_rmse"] == pytest.approx(res["loo_rmse"], rel=1e-9)
    # the saved bridge is a model optimize can use
    assert main(["predict", "--blend", "G-5", "--model", "dem", "--surrogate", str(saved), "--json"]) == 0
    pred = json.loads(capsys.readouterr().out)
    assert pred["phi_m"] == pytest.approx(res["reference_blends"]["G-5"]["phi_m"], rel=1e-9)


def test_calibrate_bad_input_is_one_line(tmp_path, capsys):
    from meltcast.cli import main

    m = tmp_path / "m.csv"
    m.write_text("S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n")
    assert main(["calibrate", "--measured", str(m), "--fidelity", "smoke", "--runs", str(tmp_path / "r.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "needs >= 2" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["calibrate", "--measured", str(m), "--fidelity", "nope"]) == 2
    assert "unknown calibration fidelity" in capsys.readouterr().err
    m.write_text("S-3,S-2,S-1,phi_m\n0.4,0.5,0.1,0.7932\n0.5,0.3,0.2,0.8293\n")
    assert main(["calibrate", "--measured", str(m), "--runs", "shipped", "--compaction-index", "0"]) == 2
    assert "compaction index K = 0.0 must be a finite number > 0" in capsys.readouterr().err


def test_calibrate_on_the_shipped_runs_reproduces_the_shipped_bridge(capsys):
    """``--runs shipped``: no DEM run, and the posterior of the shipped file (same runs, same
    measurements); a design the shipped log lacks is refused before any run."""
    from meltcast.cli import main
    from meltcast.resources import shipped_path

    m = str(shipped_path("hmx_measured.csv"))
    assert main(["calibrate", "--measured", "shipped", "--below", "shipped", "--runs", "shipped", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["runs"]["submitted"] == 0
    assert res["censored"]["p_given_measured"] == pytest.approx(
        json.loads(shipped_path("hmx_dem.json").read_text())["censored"]["p_given_measured"], abs=1e-12)
    shipped = json.loads(shipped_path("hmx_dem.json").read_text())
    assert res["params"]["log10_surface_energy"] == pytest.approx(
        shipped["posterior"]["params"]["log10_surface_energy"], abs=1e-9)
    assert res["loo_rmse"] == pytest.approx(shipped["loo"]["loo_rmse"], abs=1e-9)
    # each reading's amplitude posterior, as shipped; the readings' weights too
    assert res["gp_std"] == {k: "average" for k in shipped["labels"]}
    for k, c in zip(shipped["labels"], shipped["components"]):
        assert res["discrepancy"][k]["weights"] == pytest.approx(c["amplitudes"]["weights"], abs=1e-12)
    assert res["readings"] == pytest.approx(dict(zip(shipped["labels"], shipped["weights"])), abs=1e-12)
    assert main(["calibrate", "--measured", m, "--runs", "shipped", "--fidelity", "smoke"]) == 2
    assert "read-only" in capsys.readouterr().err


# -- censored measurements ("G-5 gave the highest Phi_m of the nine") ---------------------------

ONE_POINT = DiscrepancyPrior(bias_std=0.02, gp_std=0.01, log_gamma=(-4.0, -4.0, 1), friction=(0.4, 0.4, 1))


def test_censored_moments_match_rejection_sampling_of_the_joint_gaussian():
    """At one parameter point the calibrated model is one Gaussian: conditioned on two blends
    measuring below bounds, its probability is the bivariate normal CDF (scipy, Genz), and the
    mean and std at other blends are those of joint draws of (measured values, targets) kept
    where the bounds hold: brute force, with none of the linear conditioning used by the model."""
    from scipy.stats import multivariate_normal

    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    plain = BridgeCalibration(r, prior=ONE_POINT).fit(X3, y)
    Xb = np.array([[0.5, 0.4, 0.1], [0.6, 0.2, 0.2]])
    mb, Sb = plain.predict_cov(Xb, measurement=True)
    ub = mb + np.array([-0.5, 0.3]) * np.sqrt(np.diag(Sb))  # one bound binding hard, one mildly
    m = BridgeCalibration(r, prior=ONE_POINT).fit(X3, y, below=(Xb, ub))
    p = multivariate_normal(mean=mb, cov=Sb).cdf(ub)
    assert m.censored_summary()["p_given_measured"] == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / 16384))
    assert m.log_evidence() == pytest.approx(plain.log_evidence() + math.log(m.censored_summary()["p_given_measured"]))
    Xt = np.array([[0.5, 0.3, 0.2], [0.45, 0.45, 0.1], [0.2, 0.2, 0.6]])
    mean, cov = plain._predict_grid(np.vstack([Xb, Xt]), plain.keep_, plain.X_, plain.alpha_, full=True)
    cov[:2, :2] += plain.prior.noise_std**2 * np.eye(2)  # the censored values are measurements
    z = np.random.default_rng(7).multivariate_normal(mean[:, 0], cov, size=400_000)
    ok = np.all(z[:, :2] < ub, axis=1)
    kept = z[ok, 2:]
    # the censored measured values themselves: below their bounds, distributed as the kept draws
    v = m.sample_censored(20000, seed=1)
    assert np.all(v < ub)
    np.testing.assert_allclose(v.mean(axis=0), z[ok, :2].mean(axis=0), atol=4 * np.sqrt(Sb.max() / 20000))
    mu, sd = m.predict(Xt, return_std=True)
    se = kept.std(axis=0) / math.sqrt(kept.shape[0])
    np.testing.assert_allclose(mu, kept.mean(axis=0), atol=5 * se.max() + 3e-4 * sd.max())
    np.testing.assert_allclose(sd, kept.std(axis=0), rtol=0.03)
    # the binding bound pulls its own blend down and narrows it; unconditioned it was above half the time
    mu_b, sd_b = m.predict(Xb, return_std=True)
    assert mu_b[0] < plain.predict(Xb)[0] and sd_b[0] < np.sqrt(Sb[0, 0])


def test_censored_calibration_saves_loads_and_its_draws_agree_with_its_moments(tmp_path):
    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    Xb = np.array([b.mass_fractions for b in Blend.references() if b.name not in ("G-1", "G-5", "G-9")])
    m = BridgeCalibration(r).fit(X3, y, below=(Xb, np.full(len(Xb), 0.8293)), below_source="b.csv")
    again = load_bridge(m.save(tmp_path / "c.json"))
    X = np.array([b.mass_fractions for b in Blend.references()])
    np.testing.assert_array_equal(again.predict(X), m.predict(X))
    d = json.loads((tmp_path / "c.json").read_text())["censored"]
    assert d["source"] == "b.csv" and len(d["below"]) == 6 and 0 < d["p_given_measured"] <= 1
    mu, C = m.predict_cov(X)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), m.predict(X, return_std=True)[1], rtol=1e-9)
    S = m.sample(X, 40000, seed=2)
    sd = np.sqrt(np.diag(C))
    np.testing.assert_allclose(S.mean(axis=0), mu, atol=4 * sd.max() / math.sqrt(40000))
    np.testing.assert_allclose(np.cov(S.T), C, atol=0.05 * sd.max() ** 2)
    # refitting without them is the plain calibration; suggest's refit keeps them
    np.testing.assert_array_equal(m.refit(X3, y).predict(X), BridgeCalibration(r).fit(X3, y).predict(X))
    from meltcast.study.suggest import _refit

    np.testing.assert_array_equal(_refit(m, X3, y).predict(X), m.predict(X))


def test_a_bound_equal_to_a_measured_value_leaves_with_it_in_the_leave_one_out():
    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    Xb = np.array([[0.4, 0.4, 0.2], [0.6, 0.2, 0.2]])
    m = BridgeCalibration(r).fit(X3, y, below=(Xb, np.array([0.8293, 0.81])))
    assert m.below_without(0)[1].tolist() == [0.8293, 0.81]
    assert m.below_without(1)[1].tolist() == [0.81]  # "below G-5's value" goes when G-5 is left out
    # each left-out prediction is the refit on the others with the bounds that remain
    for i in range(3):
        tr = np.arange(3) != i
        sub = BridgeCalibration(r, prior=replace(m.prior, gp_std=m.gp_std_)).fit(X3[tr], y[tr], below=m.below_without(i))
        assert m.loo()["loo"][i]["predicted"] == pytest.approx(float(sub.predict(X3[i : i + 1])[0]), abs=1e-12)


def test_impossible_or_malformed_bounds_are_one_line_errors(tmp_path, capsys):
    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    with pytest.raises(DataError, match="probability 0"):
        BridgeCalibration(r, prior=ONE_POINT).fit(X3, y, below=(X3[:1], np.array([0.5])))
    with pytest.raises(DataError, match="one bound per censored blend"):
        BridgeCalibration(r).fit(X3, y, below=(X3[:2], np.array([0.8])))
    with pytest.raises(DataError, match=r"must lie in \(0, 1\)"):
        BridgeCalibration(r).fit(X3, y, below=(X3[:1], np.array([1.2])))
    from meltcast.cli import main
    from meltcast.resources import shipped_path

    low = tmp_path / "low.csv"  # G-2 below 0.797: deep in the model's lower tail, a warning, not an error
    low.write_text("S-3,S-2,S-1,below\n0.4,0.4,0.2,0.797\n")
    assert main(["calibrate", "--measured", "shipped", "--below", str(low), "--runs", "shipped"]) == 0
    cap = capsys.readouterr()
    assert "1 blend measured below a bound" in cap.out and "censored moments there are rough" in cap.err
    b = tmp_path / "b.csv"
    b.write_text("S-3,S-2,S-1,phi_m\n0.4,0.4,0.2,0.8293\n")
    assert main(["calibrate", "--measured", str(shipped_path("hmx_measured.csv")), "--below", str(b),
                 "--runs", "shipped"]) == 2
    err = capsys.readouterr().err
    assert "header must be S-3,S-2,S-1,below" in err and err.count("\n") == 1


# -- the discrepancy amplitude integrated out (AmplitudeAverage) --------------------------------

def test_amplitude_average_is_the_evidence_weighted_mixture_of_fixed_amplitudes(tmp_path):
    """One calibration per amplitude, weights prior x evidence (with the censored bounds), the
    mixture's moments; the shared CPM evaluation gives each amplitude's own prediction; saving
    keeps it; refitting leaves the original alone."""
    from meltcast.models.bridge import AmplitudeAverage

    r = MonoResponse(_rows())
    y = np.array([0.7932, 0.8293, 0.7981])
    below = (np.array([[0.5, 0.4, 0.1], [0.6, 0.2, 0.2]]), np.array([0.8293, 0.8293]))
    a = AmplitudeAverage(BridgeCalibration(r)).fit(X3, y, below=below)
    fixed = [BridgeCalibration(r, prior=DiscrepancyPrior(gp_std=g)) for g in GP_STDS]
    for f in fixed:
        f.MAX_POINTS = AmplitudeAverage.POINTS_PER_AMPLITUDE
        f.fit(X3, y, below=below)
    z = np.array([f.log_evidence() for f in fixed])
    w = np.exp(z - z.max())
    np.testing.assert_allclose(a.weights_, w / w.sum(), rtol=1e-12)
    assert a.amplitude_summary()["map"] == GP_STDS[int(np.argmax(z))]
    X = np.array([b.mass_fractions for b in Blend.references()])
    parts = [f.predict(X, return_std=True) for f in fixed]
    np.testing.assert_allclose(a.predict(X), sum(wk * p[0] for wk, p in zip(a.weights_, parts)), atol=1e-13)
    for (m1, s1), (m2, s2) in zip(a._parts(X), parts):  # the shared CPM changes nothing
        np.testing.assert_allclose(m1, m2, atol=1e-13)
        np.testing.assert_allclose(s1, s2, atol=1e-13)
    again = load_bridge(a.save(tmp_path / "a.json"))
    assert isinstance(again, AmplitudeAverage) and again.amplitudes == list(GP_STDS)
    np.testing.assert_array_equal(again.predict(X), a.predict(X))
    d = json.loads((tmp_path / "a.json").read_text())
    assert d["prior"]["gp_std"] == "average" and len(d["amplitudes"]["weights"]) == len(GP_STDS)
    for broken in ({**d, "amplitudes": {**d["amplitudes"], "values": []}},  # no amplitude at all
                   {**d, "censored": {"X": [[0.4, 0.4, 0.2]]}} if "censored" in d else {**d, "amplitudes": None}):
        (tmp_path / "broken.json").write_text(json.dumps(broken))
        with pytest.raises(DataError, match="is malformed"):
            load_bridge(tmp_path / "broken.json")
    before = a.predict(X)
    sub = a.refit(X3[:2], y[:2])
    assert not np.allclose(sub.predict(X), before) and np.array_equal(a.predict(X), before)
    assert a.loo()["loo"][2]["predicted"] == pytest.approx(
        float(a.refit(X3[:2], y[:2], below=below).predict(X3[2:])[0]), abs=1e-12)


def test_shipped_default_integrates_each_reading_s_amplitude_out():
    from meltcast.models.bridge import AmplitudeAverage

    m = load_bridge()
    assert all(isinstance(c, AmplitudeAverage) for c in m.components)
    for c in m.components:
        assert c.amplitudes == list(GP_STDS) and abs(sum(c.weights_) - 1) < 1e-12
        assert max(c.weights_) < 0.9  # three measurements do not pin the amplitude
    from meltcast.resources import shipped_path

    shipped = json.loads(shipped_path("hmx_dem.json").read_text())
    assert m.loo()["loo_rmse"] == pytest.approx(shipped["loo"]["loo_rmse"], abs=1e-12)


def test_calibrate_discrepancy_options(tmp_path, capsys):
    from meltcast.cli import main
    from meltcast.resources import shipped_path

    m = str(shipped_path("hmx_measured.csv"))
    assert main(["calibrate", "--measured", m, "--runs", "shipped", "--ln-prior", "0", "--discrepancy", "auto",
                 "--json", "-o", str(tmp_path / "auto.json")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["discrepancy"] is None and res["gp_std"] in GP_STDS
    assert isinstance(load_bridge(tmp_path / "auto.json"), BridgeCalibration)
    assert main(["calibrate", "--measured", m, "--runs", "shipped", "--ln-prior", "0", "--discrepancy", "0.02",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gp_std"] == 0.02
    for bad in ("0", "-1", "big", "nan"):
        assert main(["calibrate", "--measured", m, "--runs", "shipped", "--discrepancy", bad]) == 2
        err = capsys.readouterr().err
        assert "--discrepancy" in err and err.count("\n") == 1
