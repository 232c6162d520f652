"""Study settings (validated once), identity and default names; the API's in-memory default;
uncertainty parts and the validated region; datasets that refuse to be written."""

import dataclasses
import math

import numpy as np
import pytest

from meltcast.campaign.dataset import CombinedDataset, Dataset, open_dataset, open_datasets
from meltcast.errors import DataError, MeltcastError
from meltcast.models import CPMModel, get_model
from meltcast.models.calibration import CalibratedModel
from meltcast.resources import SHIPPED_DATASET, shipped_path
from meltcast.study import OptimizeSettings, default_study_name, optimize, study_identity
from meltcast.study.uncertainty import FIDELITY_ERROR, hull_distance, region_note, total_uncertainty

NAMES = ["S-3", "S-2", "S-1"]
X3 = np.array([[0.4, 0.5, 0.1], [0.5, 0.3, 0.2], [0.6, 0.1, 0.3]])
Y3 = np.array([0.7932, 0.8293, 0.7981])


def _name(model=None, **kw):
    model = model or CPMModel()
    return default_study_name(study_identity(OptimizeSettings(**kw), model, NAMES))


@pytest.mark.parametrize("kw, words", [
    ({"solids": 1.2}, "solids content 1.2 must lie in (0, 1)"),
    ({"shear": 0}, "shear rate 0.0 must be > 0"),
    ({"trials": 2.5}, "trials 2.5 must be a whole number >= 0"),
    ({"verify": -1}, "verify -1 must be a whole number >= 0"),
    ({"kappa": -1}, "kappa -1 must be >= 0"),
    ({"objective": "cost"}, "unknown objective 'cost'"),
    ({"viscosity_model": "honey"}, "unknown viscosity model 'honey'"),
    ({"verify_fidelity": "ultra"}, "unknown fidelity 'ultra'"),
])
def test_settings_are_validated_once_at_construction(kw, words):
    with pytest.raises(MeltcastError, match=words.replace("(", r"\(").replace(")", r"\)")):
        OptimizeSettings(**kw)


def test_settings_are_frozen_and_normalised():
    s = OptimizeSettings(solids="0.6", viscosity_model="PAPER", bounds={"S-1": [0, "0.3"]})
    assert s.solids == 0.6 and s.viscosity_model == "paper" and s.bounds == {"S-1": (0.0, 0.3)}
    assert s.trials == 150
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.solids = 0.5
    assert dataclasses.replace(s, kappa=0) == OptimizeSettings(solids=0.6, kappa=0, bounds={"S-1": (0, 0.3)})


def test_every_identity_setting_changes_the_default_name_and_defaults_are_omitted():
    assert _name() == "viscosity-s0.7-g10-cpm"
    assert _name(objective="packing") == "packing-cpm"
    cal = CalibratedModel(CPMModel()).fit(X3, Y3)
    variants = [dict(kappa=0), dict(convention="volume"), dict(viscosity_model="krieger-dougherty"),
                dict(bounds={"S-1": (0, 0.3)}), dict(solids=0.6), dict(shear=5), dict(objective="packing"),
                dict(objective="packing", solids=0.6)]
    names = {_name(**kw) for kw in variants} | {_name(model=cal), _name(model=CalibratedModel(CPMModel(), "bias")
                                                                         .fit(X3, Y3))}
    assert len(names) == len(variants) + 2 and _name() not in names
    # the same measurements give the same name; other measurements another
    assert _name(model=CalibratedModel(CPMModel()).fit(X3, Y3)) == _name(model=cal)
    assert _name(model=CalibratedModel(CPMModel()).fit(X3, Y3 + 0.01)) != _name(model=cal)


def test_api_default_is_in_memory_and_writes_nothing(in_tmp):
    res = optimize(0.7, 10.0, model="cpm", trials=5, polish=False)
    assert res.storage is None and res.n_trials == 5
    assert list(in_tmp.iterdir()) == []
    again = optimize(0.7, 10.0, model="cpm", trials=5, polish=False)
    assert again.n_trials == 5  # a fresh study each call: nothing was stored to resume


def test_api_resume_refuses_a_changed_identity(tmp_path):
    url = f"sqlite:///{tmp_path / 's.db'}"
    optimize(0.7, 10.0, model="cpm", trials=3, polish=False, storage=url, study="x")
    with pytest.raises(MeltcastError, match="was created with convention = 'mass', not 'volume'"):
        optimize(0.7, 10.0, model="cpm", trials=3, polish=False, storage=url, study="x", convention="volume")


def _odd_study(storage):
    """A study with every kind of row the bulk writer encodes: a value of +inf, a failed trial,
    intermediate values (NaN among them), trial and study system attributes."""
    import optuna

    st = optuna.create_study(study_name="odd", storage=storage)
    st.set_user_attr("runs", [{"seed": 0}])
    st._storage.set_study_system_attr(st._study_id, "dashboard:note_ver", 1)
    dist = {"u1": optuna.distributions.FloatDistribution(0, 1), "k": optuna.distributions.IntDistribution(1, 9)}
    for i, (v, state) in enumerate([(0.5, "COMPLETE"), (math.inf, "COMPLETE"), (None, "FAIL"), (-2.0, "COMPLETE")]):
        st.add_trial(optuna.trial.create_trial(
            params={"u1": 0.1 * i, "k": i + 1}, distributions=dist, value=v,
            state=getattr(optuna.trial.TrialState, state), user_attrs={"blend": {"S-1": 0.1 * i}, "mu_r": None},
            system_attrs={"s": i}, intermediate_values={0: 1.0, 1: math.nan} if i == 3 else None))
    return st


def _rows(storage):
    """Everything a storage says about study "odd", apart from row ids."""
    import optuna

    st = optuna.load_study(study_name="odd", storage=storage)
    system = st._storage.get_study_system_attrs(st._study_id)
    return (st.user_attrs, system, [(t.number, t.state, t.values, t.params, t.distributions, t.user_attrs,
                                     t.system_attrs, {k: (None if math.isnan(v) else v)
                                                      for k, v in t.intermediate_values.items()},
                                     t.datetime_start, t.datetime_complete) for t in st.trials])


def test_buffered_study_writes_what_optunas_own_storage_writes(tmp_path, monkeypatch):
    from meltcast.study import storage as S

    urls = {k: f"sqlite:///{tmp_path / (k + '.db')}" for k in ("bulk", "public")}
    for kind, url in urls.items():
        if kind == "public":  # Optuna's own writes: the reference
            monkeypatch.setattr(S, "_bulk_tables", lambda storage: None)
        buf = S.StudyBuffer(url, "odd")
        st = _odd_study(buf.memory)
        assert buf.flush() == 4 and buf.flush() == 0  # nothing new: no write
        st.set_user_attr("note", "later")  # a changed study attribute alone is written too
        assert S.save_study(st) == 0 and _rows(url)[0]["note"] == "later"
        assert _rows(url) == _rows(buf.memory)  # the file holds what the run held, times included
    undated = {k: [t[:-2] for t in _rows(u)[2]] for k, u in urls.items()}
    assert _rows(urls["bulk"])[:2] == _rows(urls["public"])[:2] and undated["bulk"] == undated["public"]
    assert undated["bulk"][1][2] == [math.inf]


def test_buffered_study_resumes_and_writes_only_what_is_new(tmp_path):
    import optuna

    from meltcast.study.storage import StudyBuffer

    url = f"sqlite:///{tmp_path / 's.db'}"
    buf = StudyBuffer(url, "odd")
    _odd_study(buf.memory)
    buf.flush()
    again = StudyBuffer(url, "odd")  # a resumed run: the file's study, copied into memory
    st = optuna.load_study(study_name="odd", storage=again.memory)
    assert len(st.trials) == 4 and st.user_attrs["runs"] == [{"seed": 0}]
    st.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=1.0))
    assert again.flush() == 1
    assert [t.number for t in optuna.load_study(study_name="odd", storage=url).trials] == [0, 1, 2, 3, 4]


def test_api_sqlite_study_is_complete_in_its_file(tmp_path):
    import optuna

    url = f"sqlite:///{tmp_path / 's.db'}"
    res = optimize(0.7, 10.0, model="cpm", trials=6, storage=url, study="x")
    st = optuna.load_study(study_name="x", storage=url)
    assert len(st.trials) == res.n_trials == 7 and st.trials[-1].user_attrs["source"] == "polish"
    assert all({"blend", "phi_m", "mu_r"} <= t.user_attrs.keys() for t in st.trials)
    assert st.user_attrs["solids"] == 0.7 and len(st.user_attrs["runs"]) == 1 and "model_settings" in st.user_attrs


def test_total_uncertainty_parts():
    x = np.array([[0.5, 0.3, 0.2]])
    gp = get_model("gp")
    u = total_uncertainty(gp, x)
    assert u["fidelity"][0] == FIDELITY_ERROR["campaign"] and u["calibration"][0] == 0
    assert u["total"][0] == pytest.approx(math.hypot(u["std"][0], FIDELITY_ERROR["campaign"]))
    cal = CalibratedModel(gp, "bias").fit(X3, Y3)
    c = total_uncertainty(cal, x)
    # a calibration absorbs the fidelity's level error and adds its own (at least its LOO error)
    assert c["fidelity"][0] == 0 and c["total"][0] == pytest.approx(cal.predict(x, return_std=True)[1][0])
    assert c["calibration"][0] >= cal.loo_["bias"] - 1e-12
    assert math.isnan(total_uncertainty(CPMModel(), x)["total"][0])


def test_hull_distance_and_region_note():
    tri = np.eye(3)
    assert hull_distance([0.2, 0.3, 0.5], tri) == pytest.approx(0.0, abs=1e-6)
    seg = np.array([[0.4, 0.5, 0.1], [0.6, 0.1, 0.3]])
    assert hull_distance([0.5, 0.3, 0.2], seg) == pytest.approx(0.0, abs=1e-6)
    assert hull_distance([0.8, 0.1, 0.1], seg) > 0.1
    cal = CalibratedModel(CPMModel(), "bias").fit(X3, Y3)
    assert region_note(cal, np.array([0.5, 0.3, 0.2])) is None
    assert "3 calibration measurement" in region_note(cal, np.array([0.8, 0.1, 0.1]))
    assert region_note(CPMModel(), np.array([0.8, 0.1, 0.1])) is None


def test_shipped_dataset_refuses_appending_and_is_named_by_a_word(tmp_path):
    before = shipped_path(SHIPPED_DATASET).read_bytes()
    ds = open_dataset("shipped")
    assert ds.path == shipped_path(SHIPPED_DATASET) and len(ds.rows()) > 0
    with pytest.raises(DataError, match="read-only"):
        open_dataset("shipped", write=True)
    with pytest.raises(DataError, match="read-only"):
        Dataset(shipped_path(SHIPPED_DATASET)).append({"S-3": 1.0, "S-2": 0.0, "S-1": 0.0})
    assert shipped_path(SHIPPED_DATASET).read_bytes() == before
    own = Dataset(tmp_path / "own.csv")
    row = ds.rows()[0]
    own.append(row)
    both = open_datasets(["shipped", tmp_path / "own.csv"])
    assert isinstance(both, CombinedDataset) and len(both.rows()) == len(ds.rows()) + 1
    assert both.training_data()[0].shape[0] == ds.training_data()[0].shape[0] + 1
    with pytest.raises(DataError, match="reading only"):
        both.append(row)
    with pytest.raises(DataError, match="does not exist"):
        open_datasets(["shipped", tmp_path / "none.csv"]).training_data()
