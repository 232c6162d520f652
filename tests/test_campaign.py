"""Campaigns: size-reduced classes, the design, the crash-safe dataset, resume, the executor."""

import json
import math
import os
import subprocess

import numpy as np
import pytest

from meltcast.campaign import Dataset, Fidelity, design, reduced_classes, run_blend, run_campaign
from meltcast.errors import DataError, MeltcastError
from meltcast.campaign.executor import LocalExecutor, get_executor
from meltcast.materials import HMX_CLASSES, Blend

from .conftest import BEADS, script

TINY = Fidelity("tiny", size_exponent=0.15, n_particles=300, lateral_dmax=3.0)


def test_reduced_classes_scale_every_log_size_difference():
    same = reduced_classes(HMX_CLASSES, 1.0)
    assert [c.d50_um for c in same] == pytest.approx([c.d50_um for c in HMX_CLASSES])
    red = reduced_classes(HMX_CLASSES, 0.25)
    true_ratio = HMX_CLASSES[0].d50_um / HMX_CLASSES[2].d50_um
    assert red[0].d50_um / red[2].d50_um == pytest.approx(true_ratio**0.25)
    assert red[2].sigma == pytest.approx(0.25 * HMX_CLASSES[2].sigma)
    assert red[0].d50_um == HMX_CLASSES[0].d50_um


def test_design_holds_corners_edges_references_and_is_distinct():
    X = design(28, seed=0)
    assert np.allclose(X.sum(axis=1), 1) and np.all(X >= 0)
    assert len(np.unique(X.round(6), axis=0)) == len(X) >= 40
    for b in [np.eye(3)[i] for i in range(3)] + [r.mass_fractions for r in Blend.references()]:
        assert np.any(np.all(np.abs(X - b) < 1e-9, axis=1))
    assert np.array_equal(design(28, seed=0), X)  # reproducible


def _row(i, status="ok"):
    return {"S-3": 0.5, "S-2": 0.3, "S-1": 0.2, "fidelity": "tiny", "seed": i, "status": status,
            "phi_m": 0.8 + i * 1e-3, "phi_core": 0.6, "phi_bulk": 0.58, "n_particles": 300, "version": "x"}


def test_dataset_round_trip_and_torn_last_line(tmp_path):
    ds = Dataset(tmp_path / "d.csv")
    ds.append(_row(1))
    ds.append(_row(2))
    assert [r["seed"] for r in ds.rows()] == [1, 2]
    # a crash in the middle of a write leaves a torn line: it is ignored, then cut before appending
    with open(ds.path, "a") as f:
        f.write("0.5,0.3,0.2,tiny,3,ok,0.8")
    assert [r["seed"] for r in ds.rows()] == [1, 2]
    ds.append(_row(4))
    assert [r["seed"] for r in ds.rows()] == [1, 2, 4]
    assert ds.path.read_text().count("\n") == 4
    X, y = ds.training_data("tiny")
    assert X.shape == (3, 3) and y[0] == pytest.approx(0.801)


def test_foreign_file_is_refused_and_left_alone(tmp_path):
    p = tmp_path / "other.csv"
    p.write_text("a,b\n1,2\n")
    before = p.read_bytes()
    with pytest.raises(DataError, match="not a meltcast campaign dataset"):
        Dataset(p).append(_row(1))
    assert p.read_bytes() == before


def _boom(x):
    raise MeltcastError(f"bad blend {x}")


def _die(x):
    os._exit(3)


def _ok(x):
    return x * 2


def test_executor_records_failures_and_retries_dead_workers():
    res = {k: (r, e) for k, r, e in LocalExecutor(1).run([(0, _ok, (2,)), (1, _boom, (5,))])}
    assert res[0] == (4, None)
    assert res[1][0] is None and "bad blend 5" in res[1][1]
    res = {k: (r, e) for k, r, e in LocalExecutor(2).run([(0, _ok, (3,)), (1, _die, (0,)), (2, _ok, (4,))])}
    assert res[1][0] is None and "died twice" in res[1][1]
    # the tasks that shared the broken pool were rerun and their results kept, once
    assert res[0] == (6, None) and res[2] == (8, None)
    with pytest.raises(MeltcastError):
        get_executor("ftp://nowhere:1")


def test_campaign_runs_resumes_and_never_duplicates(tmp_path):
    ds = Dataset(tmp_path / "c.csv")
    blends = [[0.5, 0.3, 0.2], [0.0, 0.0, 1.0]]
    out = run_campaign(ds, blends, [1], TINY, LocalExecutor(1))
    assert out["ok"] == 2 and out["failed"] == 0
    rows = ds.rows()
    assert {r["fidelity"] for r in rows} == {"tiny"} and all(r["status"] == "ok" for r in rows)
    r = rows[0]
    assert 0.4 < r["phi_core"] < 0.75
    assert r["phi_m"] == pytest.approx(r["cpm_true"] + r["phi_core"] - r["cpm_reduced"])
    assert json.loads(r["fidelity_settings"])["size_exponent"] == 0.15
    again = run_campaign(ds, blends, [1], TINY, LocalExecutor(1))
    assert again["submitted"] == 0 and again["skipped"] == 2
    assert len(ds.rows()) == 2
    # the same seed gives the same DEM result
    assert run_blend(blends[0], TINY, 1)["phi_core"] == pytest.approx(r["phi_core"], abs=0)


def test_campaign_cli_bad_input_and_json(tmp_path, cli_env):
    out = subprocess.run([script("meltcast"), "campaign", "--fidelity", "nope", "--dataset",
                          str(tmp_path / "x.csv")], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 2 and "unknown fidelity" in out.stderr and out.stderr.count("\n") == 1
    out = subprocess.run([script("meltcast"), "campaign", "--seeds", "a,b"], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 2 and "seeds" in out.stderr
    bad = tmp_path / "foreign.csv"
    bad.write_text("a,b\n")
    out = subprocess.run([script("meltcast"), "campaign", "--dataset", str(bad)], capture_output=True,
                         text=True, env=cli_env)
    assert out.returncode == 2 and "not a meltcast campaign dataset" in out.stderr
    assert bad.read_text() == "a,b\n"
    out = subprocess.run([script("meltcast"), "campaign", "--fidelity", "smoke", "--dataset", str(tmp_path / "y.csv"),
                          "--checkpoint-dir", str(bad)], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 2 and "checkpoint folder" in out.stderr and out.stderr.count("\n") == 1
    assert not (tmp_path / "y.csv").exists() or "smoke" not in (tmp_path / "y.csv").read_text()


def test_campaign_runs_keep_checkpoints_and_give_the_same_rows(tmp_path):
    from meltcast.campaign.runs import checkpoint_path

    blends = [[0.5, 0.3, 0.2]]
    plain = Dataset(tmp_path / "plain.csv")
    run_campaign(plain, blends, [1], TINY, LocalExecutor(1))
    kept = Dataset(tmp_path / "kept.csv")
    out = run_campaign(kept, blends, [1], TINY, LocalExecutor(1), checkpoint_dir=tmp_path / "ck")
    assert out["ok"] == 1
    ck = checkpoint_path(tmp_path / "ck", blends[0], "tiny", 1)
    assert ck.is_file()  # the finished run's state, kept
    a, b = plain.rows()[0], kept.rows()[0]
    assert a["phi_core"] == b["phi_core"] and a["n_steps"] == b["n_steps"]  # a checkpointed run: the same bits
    # the finished checkpoint gives the result again without stepping
    assert run_blend(blends[0], TINY, 1, checkpoint=str(ck))["phi_core"] == a["phi_core"]


def test_sql_dataset_has_the_same_interface(tmp_path):
    from meltcast.campaign import SQLDataset, open_dataset

    ds = open_dataset(f"sqlite:///{tmp_path / 'study.db'}#camp")
    assert isinstance(ds, SQLDataset) and ds.table == "camp"
    ds.append(_row(1))
    ds.append(_row(2, status="failed"))
    rows = ds.rows()
    assert [r["seed"] for r in rows] == [1, 2] and rows[0]["phi_m"] == pytest.approx(0.801)
    assert len(ds.done()) == 1
    X, y = ds.training_data("tiny")
    assert X.shape == (1, 3)
    with pytest.raises(MeltcastError):
        open_dataset(f"sqlite:///{tmp_path / 'study.db'}#bad-name")


def test_adaptive_campaign_cli_adds_runs_where_the_surrogate_is_unsure(tmp_path, cli_env):
    from meltcast.campaign import FIDELITIES

    ds = Dataset(tmp_path / "a.csv")
    run_campaign(ds, [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.4, 0.4, 0.2]], [1], FIDELITIES["smoke"], LocalExecutor(1))
    out = subprocess.run([script("meltcast"), "campaign", "--dataset", str(ds.path), "--fidelity", "smoke",
                          "--adaptive", "1", "--workers", "1", "--json"], capture_output=True, text=True, env=cli_env)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["ok"] == 1 and d["blends"] == 1
    rows = ds.rows()
    assert len(rows) == 5
    new = np.array([rows[-1]["S-3"], rows[-1]["S-2"], rows[-1]["S-1"]])
    assert min(np.abs(new - np.array(x)).max() for x in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0.4, 0.4, 0.2])) > 0.1


def test_local_pool_never_forks_the_driver(tmp_path):
    """A forked child of a process holding an OpenMP runtime hangs or aborts (seen in
    benchmarks/executors.py after an in-process run on two threads): workers must come from a
    clean process. Reproducing the hang itself costs minutes, so the start method is checked and
    a pool is run after an in-process DEM run."""
    from meltcast.campaign import FIDELITIES
    from meltcast.campaign.executor import _mp_context

    assert _mp_context().get_start_method() in ("forkserver", "spawn")
    run_blend([1, 0, 0], FIDELITIES["smoke"], 1)
    ds = Dataset(tmp_path / "p.csv")
    out = run_campaign(ds, [[0, 1, 0], [0, 0, 1]], [1], FIDELITIES["smoke"], LocalExecutor(2))
    assert out["ok"] == 2 and out["failed"] == 0, ds.rows()


def test_killed_campaign_resumes_and_loses_nothing(tmp_path, cli_env):
    """SIGKILL mid-campaign, then the same command: every blend once, the rows written before the
    kill untouched. The two-class beads example keeps it to five blends of about a second each."""
    import signal
    import time

    path = tmp_path / "k.csv"
    cmd = [script("meltcast"), "campaign", "--materials", str(BEADS), "--dataset", str(path), "--fidelity", "smoke",
           "--n-space", "0", "--seeds", "1", "--workers", "1", "--quiet"]
    p = subprocess.Popen(cmd, env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while not (path.exists() and len(Dataset(path).rows()) >= 2):
        assert p.poll() is None and time.time() - t0 < 120
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)  # no chance to clean up: the worst case
    p.wait()
    kept = Dataset(path).rows()
    assert 2 <= len(kept) < 5
    out = subprocess.run(cmd + ["--json"], env=cli_env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["skipped"] == len(kept) and d["ok"] == 5 - len(kept)
    rows = Dataset(path).rows()
    keys = {(r["coarse-1mm"], r["fine-0.1mm"]) for r in rows}
    assert len(rows) == len(keys) == 5
    assert rows[: len(kept)] == kept  # what was written before the kill is untouched


def test_ctrl_c_stops_a_campaign_with_exit_130(tmp_path, cli_env):
    import signal
    import time

    path = tmp_path / "c.csv"
    p = subprocess.Popen([script("meltcast"), "campaign", "--dataset", str(path), "--fidelity", "smoke",
                          "--n-space", "0", "--seeds", "1", "--workers", "1", "--quiet"],
                         env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (path.exists() and len(Dataset(path).rows()) >= 1):
        assert p.poll() is None and time.time() - t0 < 120
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "saved" in err and "Traceback" not in err, err
    assert len(Dataset(path).rows()) >= 1


def test_interrupt_detection_through_compiled_code_and_workers():
    from meltcast.errors import is_interrupt

    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as k:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from k
    except SystemError as exc:
        assert is_interrupt(exc)
    assert not is_interrupt(ValueError("x"))


def test_an_adhesive_fidelity_packs_looser_and_records_its_surface_energy():
    """A fidelity with HMX's surface energy passes it to the DEM (every sphere at its true Bond
    number): the same blend and seed pack looser than without adhesion."""
    import dataclasses

    from meltcast.campaign import FIDELITIES
    from meltcast.campaign.runs import run_blend
    from meltcast.materials import HMX_SURFACE_ENERGY

    adh = dataclasses.replace(FIDELITIES["smoke"], name="smoke-adhesive", surface_energy=HMX_SURFACE_ENERGY)
    with_adh = run_blend([0.5, 0.3, 0.2], adh, 1)
    without = run_blend([0.5, 0.3, 0.2], FIDELITIES["smoke"], 1)
    assert json.loads(with_adh["fidelity_settings"])["surface_energy"] == HMX_SURFACE_ENERGY
    assert with_adh["phi_core"] < without["phi_core"] - 0.05
    assert FIDELITIES["campaign-adhesive"].surface_energy == HMX_SURFACE_ENERGY


def test_a_level_with_rolling_resistance_runs_it_and_records_it():
    import dataclasses

    from meltcast.campaign import FIDELITIES
    from meltcast.campaign.runs import run_blend

    plain = FIDELITIES["smoke"]
    rolling = dataclasses.replace(plain, name="smoke-rolling", rolling_friction=0.3)
    a = run_blend([0.5, 0.3, 0.2], rolling, 1)
    b = run_blend([0.5, 0.3, 0.2], plain, 1)
    assert json.loads(a["fidelity_settings"])["rolling_friction"] == 0.3
    # the same seed and cloud, only the contact differs: rolling resistance props the bed open
    # (0.585 against 0.626 here when written)
    assert a["phi_core"] < b["phi_core"] - 0.01
    # a row recorded before the field existed is a run without rolling resistance
    older = {k: v for k, v in plain.as_dict().items() if k != "rolling_friction"}
    assert plain.matches(older) and not dataclasses.replace(plain, rolling_friction=0.3).matches(older)
    for field, bad in (("rolling_friction", -0.1), ("rolling_friction", math.nan), ("surface_energy", -1e-4),
                       ("bond_number", -5.0)):
        with pytest.raises(MeltcastError, match=r"must be a number >= 0"):
            dataclasses.replace(plain, **{field: bad})


def test_runs_of_a_redefined_level_are_neither_done_nor_trained_on(tmp_path):
    from meltcast.campaign import FIDELITIES
    from meltcast.campaign.runs import is_stale

    fid = FIDELITIES["smoke"]
    now = fid.as_dict()
    before = {**now, "youngs_modulus": 5e6}  # the level as it was once defined (another contact)
    older = {k: v for k, v in now.items() if k != "youngs_modulus"}  # recorded before the field existed
    assert fid.matches(json.dumps(now)) and fid.matches(older) and fid.matches("")
    assert not fid.matches(json.dumps(before))
    ds = Dataset(tmp_path / "d.csv")
    for seed, settings in ((1, now), (2, before), (3, older)):
        ds.append({**_row(seed), "fidelity": "smoke", "fidelity_settings": json.dumps(settings)})
    assert {k[-1] for k in ds.done(exclude=is_stale)} == {1, 3} and len(ds.done()) == 3
    X, y = ds.training_data("smoke", exclude=is_stale)
    assert y.tolist() == pytest.approx([0.801, 0.803])  # seed 2 left out
    only_old = Dataset(tmp_path / "old.csv")
    only_old.append({**_row(2), "fidelity": "smoke", "fidelity_settings": json.dumps(before)})
    with pytest.raises(DataError, match="earlier settings"):
        only_old.training_data("smoke", exclude=is_stale)
    # a level that is not a named one ('tiny' here) is never stale
    ds.append({**_row(4), "fidelity_settings": json.dumps(before)})
    assert (0.5, 0.3, 0.2, "tiny", 4) in ds.done(exclude=is_stale)
