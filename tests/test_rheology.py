
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from meltcast.errors import DataError, InfeasibleSolidsError, MeltcastError
from meltcast.materials import mass_to_volume_fraction
from meltcast.rheology import (MODELS, ModifiedModelFit, compare_models, evaluate, load_viscosity_csv,
                               parse_fixed, relative_viscosity)

# Hand-computed at phi = 0.5, phi_m = 0.7: Phi = 5/7, 1 - Phi = 2/7, Phi/(1 - Phi) = 2.5
HAND = {
    "maron-pierce": 12.25,                 # (2/7)^-2 = 49/4
    "eilers": 10.16015625,                 # (1 + 1.25*0.5*7/2)^2 = (1 + 2.1875)^2
    "krieger-dougherty": 8.956102959935553,  # (2/7)^(-2.5*0.7)
    "chong": 8.265625,                     # (1 + 0.75*2.5)^2 = 2.875^2
    "einstein": 2.25,                      # 1 + 2.5*0.5
}


@pytest.mark.parametrize("name, value", HAND.items())
def test_models_against_hand_values(name, value):
    assert evaluate(name, 0.5, 0.7) == pytest.approx(value, rel=1e-12)


def test_paper_model_hand_values():
    # (1 + 2.5/10^0.67 * 2.5)^4 at 10 1/s; at 1 1/s (1 + 6.25)^4 = 2762.81640625
    assert evaluate("paper", 0.5, 0.7, 10.0) == pytest.approx(29.789254798730695, rel=1e-12)
    assert evaluate("paper", 0.5, 0.7, 1.0) == pytest.approx(2762.81640625, rel=1e-12)
    assert evaluate("nzihou", 0.5, 0.7, 1.0, D=2.5, n=0.3, B=4) == pytest.approx(2762.81640625)


def test_krieger_dougherty_equals_maron_pierce_at_phi_m_08():
    phi = np.linspace(0, 0.79, 50)
    np.testing.assert_allclose(evaluate("krieger-dougherty", phi, 0.8, intrinsic=2.5),
                               evaluate("maron-pierce", phi, 0.8), rtol=1e-12)


@pytest.mark.parametrize("name", ["einstein", "krieger-dougherty", "maron-pierce"])
def test_dilute_slope_is_einstein_for_the_consistent_models(name):
    h = 1e-6
    slope = (evaluate(name, h, 0.8) - 1.0) / h
    expected = 2.5 if name != "maron-pierce" else 2.0 / 0.8  # MP: d/dphi = 2/phi_m
    assert slope == pytest.approx(expected, rel=1e-4)


def test_every_model_is_inf_at_and_beyond_phi_m():
    phi = np.array([0.3, 0.8, 0.9])
    for name, m in MODELS.items():
        kw = {"D": 1.0, "n": 0.5, "B": 3.0} if name == "nzihou" else {}
        mu = m(phi, 0.8, np.full(3, 10.0), **kw)
        assert np.isfinite(mu[0]) and np.isinf(mu[1]) and np.isinf(mu[2]), name


def test_scalar_api_raises_a_clear_error_at_phi_m():
    with pytest.raises(InfeasibleSolidsError) as ei:
        relative_viscosity(0.85, 0.8293, 10)
    msg = str(ei.value)
    assert "0.85" in msg and "0.8293" in msg and "below 0.8293" in msg and "\n" not in msg
    assert ei.value.max_solids == pytest.approx(0.8293)


def test_array_api_returns_inf_instead():
    mu = relative_viscosity(np.array([0.5, 0.85]), 0.8293, 10.0)
    assert np.isfinite(mu[0]) and np.isinf(mu[1])


def test_volume_convention_converts_the_mass_fraction():
    phi_v = mass_to_volume_fraction(0.7)
    assert relative_viscosity(0.7, 0.83, 10, convention="volume") == pytest.approx(
        evaluate("paper", phi_v, 0.83, 10))
    # volume convention: the feasible limit is the mass fraction that has phi_v = phi_m
    with pytest.raises(InfeasibleSolidsError, match="below 0.87"):
        relative_viscosity(0.9, 0.83, 10, convention="volume")


@pytest.mark.parametrize("args, words", [
    ((1.2, 0.8, 10), "solids content 1.2"), ((0.5, 0.0, 10), "Phi_m 0.0"),
    ((0.5, 0.8, 0.0), "shear rate 0.0"), ((0.5, 0.8, -1.0), "shear rate -1.0"),
])
def test_bad_scalar_input(args, words):
    with pytest.raises(MeltcastError, match=words):
        relative_viscosity(*args)


def test_unknown_model_and_convention():
    with pytest.raises(MeltcastError, match="viscosity model 'nope' must be one of einstein, "):
        relative_viscosity(0.5, 0.8, model="nope")
    with pytest.raises(MeltcastError, match="solids convention 'weight' must be one of mass, volume"):
        relative_viscosity(0.5, 0.8, convention="weight")


def test_array_input_names_the_first_bad_element():
    with pytest.raises(MeltcastError, match=r"^solids content 1\.5 must lie in \[0, 1\)$"):
        relative_viscosity(np.array([0.5, 1.5, 2.0]), 0.8)
    with pytest.raises(MeltcastError, match=r"^Phi_m nan must lie in \(0, 1\]$"):
        relative_viscosity(0.5, np.array([0.8, np.nan]))
    with pytest.raises(MeltcastError, match=r"^shear rate -1\.0 must be > 0$"):
        relative_viscosity(np.array([0.5, 0.6]), 0.8, np.array([10.0, -1.0]))
    # a shear-independent model does not look at the shear rate
    assert np.isfinite(relative_viscosity(0.5, 0.8, -1.0, model="maron-pierce"))


def test_max_castable_solids_refuses_a_limit_at_or_below_the_melt():
    from meltcast.rheology import max_castable_solids

    with pytest.raises(MeltcastError, match=r"mu_max 1\.0 must be > 1"):
        max_castable_solids(0.8, 1.0)


phis = st.floats(0.0, 0.78)
pms = st.floats(0.5, 0.95)
gam = st.floats(0.1, 100.0)


@settings(max_examples=60, deadline=None)
@given(phis, phis, pms, gam)
def test_viscosity_increases_with_solids(a, b, pm, g):
    lo, hi = sorted((a, b))
    for name in ("maron-pierce", "eilers", "krieger-dougherty", "chong", "paper", "einstein"):
        assert evaluate(name, lo, pm, g) <= evaluate(name, hi, pm, g) * (1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 0.6), pms, pms, gam)
def test_viscosity_falls_as_phi_m_rises(phi, a, b, g):
    lo, hi = sorted((a, b))
    for name in ("maron-pierce", "eilers", "chong", "paper"):
        assert evaluate(name, phi, hi, g) <= evaluate(name, phi, lo, g) * (1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 0.6), pms, gam, gam)
def test_paper_model_is_shear_thinning(phi, pm, g1, g2):
    lo, hi = sorted((g1, g2))
    assert evaluate("paper", phi, pm, hi) <= evaluate("paper", phi, pm, lo) * (1 + 1e-12)


def _synthetic(seed=1, mu=2.5, n=0.55, N=3.7, noise=0.03):
    rng = np.random.default_rng(seed)
    phi_m = np.repeat([0.79, 0.83, 0.80], 60)
    w = np.tile(np.repeat([0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.72], 6), 3)[: phi_m.size]
    g = np.tile(np.logspace(-1, 2, 6), 30)
    y = evaluate("modified", w, phi_m, g, mu=mu, n=n, N=N) * np.exp(noise * rng.standard_normal(w.size))
    return w, phi_m, g, y


def test_fit_recovers_known_parameters_from_noisy_data():
    w, pm, g, y = _synthetic()
    f = ModifiedModelFit().fit(w, pm, g, y)
    for k, true in (("mu", 2.5), ("n", 0.55), ("N", 3.7)):
        assert abs(f.params_[k] - true) < 4 * f.stderr_[k] + 1e-9, (k, f.params_[k], f.stderr_[k])
        assert 0 < f.stderr_[k] < 0.2 * true
    assert f.rmse_log_ == pytest.approx(0.03, rel=0.25)
    assert f.r_ > 0.99 and f.r2_ > 0.98


def test_fit_with_fixed_parameters_keeps_them():
    w, pm, g, y = _synthetic(mu=2.5, n=0.67, N=4.0)
    f = ModifiedModelFit(fixed={"mu": 2.5, "N": 4.0}).fit(w, pm, g, y)
    assert f.params_["mu"] == 2.5 and f.params_["N"] == 4.0 and f.stderr_["mu"] == 0.0
    assert f.params_["n"] == pytest.approx(0.67, abs=4 * f.stderr_["n"])
    assert f.free_ == ("n",)


def test_comparison_table_ranks_the_true_model_first():
    w, pm, g, y = _synthetic()
    rows = {r["model"]: r for r in compare_models(w, pm, g, y)}
    assert set(rows) == set(MODELS)
    best = min(rows.values(), key=lambda r: r["rmse_log"])
    assert best["model"] in ("modified", "nzihou")
    assert rows["maron-pierce"]["rmse_log"] > 3 * rows["modified"]["rmse_log"]


def test_csv_loading_and_errors(tmp_path):
    good = tmp_path / "d.csv"
    good.write_text("solids,phi_m,shear_rate,mu_r\n0.5,0.8,10,20\n0.6,0.8,1,80\n")
    cols = load_viscosity_csv(good)
    assert [c.tolist() for c in cols] == [[0.5, 0.6], [0.8, 0.8], [10.0, 1.0], [20.0, 80.0]]
    bad = tmp_path / "b.csv"
    bad.write_text("solid,phi_m,shear,mu\n0.5,0.8,10,20\n")
    with pytest.raises(DataError, match="header"):
        load_viscosity_csv(bad)
    with pytest.raises(DataError, match="not found"):
        load_viscosity_csv(tmp_path / "none.csv")
    bad.write_text("solids,phi_m,shear_rate,mu_r\n0.9,0.8,10,20\n0.5,0.8,10,2\n")
    with pytest.raises(DataError, match="row 1"):
        ModifiedModelFit().fit(*load_viscosity_csv(bad))


def test_parse_fixed():
    assert parse_fixed("mu=2.5, N=4") == {"mu": 2.5, "N": 4.0}
    for bad in ("mu", "x=1", "mu=abc"):
        with pytest.raises(MeltcastError):
            parse_fixed(bad)
    with pytest.raises(MeltcastError, match=r"^--fix mu 'abc' is not a number$"):
        parse_fixed("mu=abc")
    with pytest.raises(MeltcastError, match=r"^--fix N nan must lie in \[0\.001, 50\]$"):
        parse_fixed("N=nan")
    with pytest.raises(MeltcastError, match=r"^--fix mu 0\.0 must lie in \[1e-06, 1000\]$"):
        parse_fixed("mu=0")


def _one_condition_data(shears=(10.0,), n_rep=3):
    """Replicates at a single solids content and Phi_m: what one blend measured at one solids gives."""
    g = np.repeat(np.asarray(shears, float), n_rep)
    y = evaluate("paper", 0.7, 0.8, g) * np.exp(0.01 * np.arange(g.size))
    return np.full(g.size, 0.7), np.full(g.size, 0.8), g, y


def test_fit_refuses_parameters_the_data_cannot_determine():
    with pytest.raises(DataError, match=r"cannot fit n: every measurement is at shear rate 10 1/s"):
        ModifiedModelFit().fit(*_one_condition_data())
    with pytest.raises(DataError, match=r"cannot fit mu, N: the data hold 1 distinct condition\(s\)"):
        ModifiedModelFit(fixed={"n": 0.67}).fit(*_one_condition_data())
    with pytest.raises(DataError, match=r"cannot fit mu, n, N: the data hold 2 distinct"):
        ModifiedModelFit().fit(*_one_condition_data((1.0, 10.0)))


def test_fit_at_one_solids_content_is_honest_about_what_is_undefined():
    w, pm, g, y = _one_condition_data((1.0, 10.0))
    f = ModifiedModelFit(fixed={"n": 0.67, "N": 4.0}).fit(w, pm, g, y)
    assert f.free_ == ("mu",) and np.isfinite(f.stderr_["mu"]) and f.stderr_["mu"] > 0
    rows = {r["model"]: r for r in compare_models(w, pm, g, y, fit=f)}
    # a constant prediction has no correlation with the data
    assert np.isnan(rows["einstein"]["r"])
    # Nzihou's three constants cannot come from two conditions: said, not invented
    assert rows["nzihou"]["params"] is None and rows["nzihou"]["rmse_log"] is None
    assert rows["nzihou"]["note"].startswith("not fitted: cannot fit mu, n, N")


def test_fit_with_no_residual_degree_of_freedom_has_undefined_stderr():
    w, pm, g, y = (np.array([0.5, 0.6]), np.array([0.8, 0.8]), np.array([10.0, 10.0]), np.array([20.0, 80.0]))
    f = ModifiedModelFit(fixed={"n": 0.67}).fit(w, pm, g, y)
    assert np.isnan(f.stderr_["mu"]) and np.isnan(f.stderr_["N"])
    assert f.rmse_log_ < 1e-6  # two conditions, two parameters: an exact fit
