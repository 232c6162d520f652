"""optimize --verify: direct DEM at the best blends, stored on trials and in the dataset."""

import optuna
import pytest

from meltcast.campaign import Dataset, Fidelity
from meltcast.campaign.executor import LocalExecutor
from meltcast.study import optimize

TINY = Fidelity("tiny", size_exponent=0.15, n_particles=300, lateral_dmax=3.0)


def test_verify_runs_dem_and_records_it(in_tmp):
    ds = in_tmp / "d.csv"
    res = optimize(0.7, 10.0, trials=15, verify=2, verify_fidelity=TINY, dataset=ds, executor=LocalExecutor(1),
                   storage=f"sqlite:///{in_tmp / 's.db'}", study="v")
    assert len(res.verification) == 2
    a, b = res.verification
    assert max(abs(a["blend"][k] - b["blend"][k]) for k in a["blend"]) >= 0.02  # distinct blends
    for v in res.verification:
        assert 0.5 < v["dem_phi_m"] < 0.95 and v["predicted_std"] > 0 and v["dem_fidelity"] == "tiny"
    rows = Dataset(ds).rows()
    assert len(rows) == 2 and {r["fidelity"] for r in rows} == {"tiny"}
    st = optuna.load_study(study_name="v", storage=f"sqlite:///{in_tmp / 's.db'}")
    ver = [t for t in st.trials if t.user_attrs.get("source") == "verify"]
    assert len(ver) == 2
    assert {t.user_attrs["verifies"] for t in ver} == {v["trial"] for v in res.verification}
    assert ver[0].user_attrs["dem_phi_m"] == pytest.approx(
        next(v["dem_phi_m"] for v in res.verification if v["trial"] == ver[0].user_attrs["verifies"]))
    assert st.user_attrs["verification"] == res.verification
    # a verification trial carries the value of the trial it verifies, so it never improves the best:
    # the best value is that of the sampled/polished trials alone, and the result is one of them
    by_number = {t.number: t for t in st.trials}
    assert all(t.value == by_number[t.user_attrs["verifies"]].value for t in ver)
    own = [t for t in st.trials if t.user_attrs.get("source") != "verify"]
    assert st.best_trial.value == min(t.value for t in own)
    assert res.blend.as_dict() == pytest.approx(min(own, key=lambda t: t.value).user_attrs["blend"], abs=1e-12)
    # the verification runs went to the dataset given, and the result says where
    assert {v["dataset"] for v in res.verification} == {str(ds)}


def test_verify_without_a_dataset_writes_no_file(in_tmp):
    # the API default: the runs are kept in the (in-memory) study and the result, nothing on disk
    res = optimize(0.7, 10.0, trials=8, verify=1, verify_fidelity=TINY, executor=LocalExecutor(1), polish=False)
    assert res.storage is None and len(res.verification) == 1 and res.verification[0]["dataset"] is None
    assert 0.5 < res.verification[0]["dem_phi_m"] < 0.95
    assert list(in_tmp.iterdir()) == []


def test_verify_refuses_a_foreign_dataset_before_running(in_tmp):
    bad = in_tmp / "x.csv"
    bad.write_text("a,b\n")
    from meltcast.errors import DataError

    with pytest.raises(DataError):
        optimize(0.7, 10.0, trials=5, verify=1, verify_fidelity=TINY, dataset=bad, executor=LocalExecutor(1),
                 storage=f"sqlite:///{in_tmp / 's.db'}", study="w")
    assert bad.read_text() == "a,b\n"
