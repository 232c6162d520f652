"""Checkpoints of packing runs: a run killed mid-way and resumed gives the uninterrupted result
exactly; checkpoints of other settings, other code or damaged files are refused in one line."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import meltcast.dem.checkpoint as C
from meltcast.cli import main
from meltcast.dem.engine import Simulation
from meltcast.dem.pack import pack
from meltcast.errors import MeltcastError

POUR = dict(mono_mm=1.0, n_particles=300, lateral_mm=6.0, seed=2)
TAP = dict(mono_mm=1.0, n_particles=200, lateral_mm=5.0, seed=2, protocol="tap", max_taps=3, core_margin=1.0)
COMPRESS = dict(mono_mm=1.0, n_particles=100, protocol="compress", friction=0.0, seed=1)  # jams in ~35k steps
CLUMPS = dict(mono_mm=1.0, n_particles=60, shape="ellipsoid:1.25:1:0.8", clump_max_spheres=4, lateral_mm=4.0,
              seed=1, core_margin=1.0, max_steps=4000)
SHORT = dict(mono_mm=1.0, n_particles=100, lateral_mm=5.0, seed=1, max_steps=300)
ADHESIVE = dict(mono_mm=1.0, n_particles=150, lateral_mm=5.0, seed=3, bond_number=30.0, core_margin=1.0,
                protocol="tap", max_taps=2)


class _Killed(BaseException):
    """Stands for SIGKILL: nothing catches it, no checkpoint is written on the way out."""


def _result(r) -> dict:
    d = r.to_dict(with_particles=True)
    d.pop("wall_s"), d.pop("psteps_per_s")  # the only things a resume may change
    d["class_index"] = r.class_index.tolist()
    return d


def _kill_after_write(monkeypatch, when):
    """Make Checkpointer.write raise _Killed right after the first write whose header state
    satisfies ``when(stage, sim)``; returns the list of stages written."""
    orig = C.Checkpointer.write
    stages = []

    def write(self, sim, *, stage, **kw):
        orig(self, sim, stage=stage, **kw)
        stages.append(json.loads(json.dumps(stage)))
        if when(stage, sim):
            raise _Killed

    monkeypatch.setattr(C.Checkpointer, "write", write)
    return stages


def _pour_killed_midway(tmp_path, monkeypatch):
    """The POUR run killed right after a checkpoint write past step 5,000; its checkpoint path."""
    ck = tmp_path / "ck.npz"
    with monkeypatch.context() as m:
        _kill_after_write(m, lambda st, sim: sim.steps > 5000)
        with pytest.raises(_Killed):
            pack(checkpoint=ck, checkpoint_every=0, **POUR)
    return ck


@pytest.fixture(scope="module")
def plain():
    """Uninterrupted runs without a checkpoint, by name."""
    return {}


def _plain(plain, name, kw):
    if name not in plain:
        plain[name] = _result(pack(**kw))
    return plain[name]


@pytest.mark.parametrize("name, kw, when", [
    ("pour", POUR, lambda st, sim: sim.steps > 5000),
    ("tap", TAP, lambda st, sim: st["stage"] == "tap" and st["tap"] == 2 and st["phase"] == "settle"),
    # killed in a FIRE minimisation of the bisection (after the first jammed state)
    ("compress", COMPRESS, lambda st, sim: st["stage"] == "compress" and st["min"] is not None
     and st["jammed_once"] and sim.fire[3] > 0),
    ("clumps", CLUMPS, lambda st, sim: sim.steps > 2000),
    # adhesive spheres, killed while a tap settles (the adhesion travels with the state)
    ("adhesive", ADHESIVE, lambda st, sim: st["stage"] == "tap" and st["phase"] == "settle"),
])
def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch, plain, name, kw, when):
    ref = _plain(plain, name, kw)
    ck = tmp_path / "run.ckpt"
    with monkeypatch.context() as m:
        stages = _kill_after_write(m, when)
        with pytest.raises(_Killed):
            pack(checkpoint=ck, checkpoint_every=0, **kw)
    header, _ = C.read_checkpoint(ck)
    assert not header["done"] and header["stage"] == stages[-1] and header["stage"]["stage"] != "done"
    assert 0 < header["steps"] < ref["n_steps"]  # killed mid-way
    r = pack(checkpoint=ck, checkpoint_every=0, **kw)
    assert r.checkpoint["resumed_step"] == header["steps"] and not r.checkpoint["was_done"]
    assert _result(r) == ref
    assert C.read_checkpoint(ck)[0]["done"]
    assert not (tmp_path / "run.ckpt.partial").exists()


def test_ctrl_c_inside_a_kernel_run_saves_and_resumes(tmp_path, monkeypatch, plain):
    """A Ctrl-C ends a kernel run part-way; the checkpoint written then holds the remaining
    steps of that run, and the resumed run finishes them first."""
    ref = _plain(plain, "tap", TAP)
    ck = tmp_path / "run.ckpt"
    orig = Simulation.run
    calls = []

    def run(self, n, *a, **k):
        calls.append(n)
        if len(calls) == 40 and n > 1:  # in the tap stage, part-way through a kernel run
            orig(self, n // 2, *a, **k)
            raise KeyboardInterrupt
        return orig(self, n, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(Simulation, "run", run)
        with pytest.raises(KeyboardInterrupt):
            pack(checkpoint=ck, checkpoint_every=1e9, **TAP)  # no timed checkpoint: only the Ctrl-C one
    header, _ = C.read_checkpoint(ck)
    assert not header["done"] and header["stage"]["target"] > header["steps"]
    r = pack(checkpoint=ck, checkpoint_every=1e9, **TAP)
    assert _result(r) == ref


def _tap_cli_args(every: str) -> list:
    """The TAP run as a ``meltcast pack`` command with a checkpoint every ``every`` seconds."""
    return ["pack", "--mono", "1", "--n-particles", "200", "--lateral", "5", "--seed", "2", "--protocol", "tap",
            "--max-taps", "3", "--checkpoint", "ck.npz", "--checkpoint-every", every, "--json", "--quiet"]


# --core-margin is not a CLI option: patch its default the same way in both processes
_CHILD = ("import sys, pathlib; import meltcast.dem.pack as P; import meltcast.dem.engine as E; "
          "from meltcast.cli import main; "
          "orig = P.pack; P.pack = lambda **kw: orig(core_margin=1.0, **kw); "
          "run = E.Simulation.run; "
          "E.Simulation.run = lambda self, n, **k: (pathlib.Path('stepping').touch(), run(self, n, **k))[1]; "
          "sys.exit(main(sys.argv[1:]))")  # 'stepping' appears once the engine runs


def _child(tmp_path, args, until: str, stderr=subprocess.DEVNULL):
    """``meltcast pack args`` in a child process (the working directory ``tmp_path``), once
    ``tmp_path / until`` exists (or two minutes passed, or it ended)."""
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, *args], stdout=subprocess.DEVNULL, stderr=stderr,
                            text=True)
    deadline = time.monotonic() + 120
    while not (tmp_path / until).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    return proc


def _rerun_gives(ref, args, monkeypatch, capsys) -> None:
    """The same command, in this process, ends with the uninterrupted result ``ref``."""
    import meltcast.dem.pack as P

    orig = P.pack
    monkeypatch.setattr(P, "pack", lambda **kw: orig(core_margin=1.0, **kw))
    capsys.readouterr()
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    want = {k: v for k, v in ref.items() if k not in ("positions", "radii", "class_index")}
    assert {k: v for k, v in out.items() if k not in ("wall_s", "psteps_per_s")} == want


def test_kill_with_sigkill_and_rerun_the_same_command(tmp_path, monkeypatch, capsys, plain):
    """The CLI end to end: a real SIGKILL once the first checkpoint exists, then the same command."""
    ref = _plain(plain, "tap", TAP)
    args = _tap_cli_args("0")
    monkeypatch.chdir(tmp_path)
    proc = _child(tmp_path, args, until="ck.npz")
    try:
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL  # killed, not finished
    header, _ = C.read_checkpoint(tmp_path / "ck.npz")
    assert not header["done"]
    _rerun_gives(ref, args, monkeypatch, capsys)


@pytest.mark.parametrize("part", ["_pour_plan", "_pour_finish"])
def test_a_ctrl_c_in_the_bookkeeping_waits_for_its_end_and_the_run_is_saved(tmp_path, monkeypatch, part):
    """A Ctrl-C (or SIGTERM) that lands while the protocol's bookkeeping is half done (no
    checkpoint may be written then) is raised once it is whole, so the run still saves its
    state; before, it ended the run with nothing saved (seen as a rare failure of the SIGTERM
    test below)."""
    import meltcast.dem.pack as P

    orig = getattr(P.Protocol, part)
    seen = []

    def interrupted(self):
        if not seen and self.sim.steps > 0:
            seen.append(self.consistent)
            os.kill(os.getpid(), signal.SIGINT)  # Python raises KeyboardInterrupt at once if not held
            seen.append("past the signal")
        return orig(self)

    monkeypatch.setattr(P.Protocol, part, interrupted)
    ck = tmp_path / "ck.npz"
    with pytest.raises(KeyboardInterrupt):
        pack(checkpoint=ck, checkpoint_every=1e9, **POUR)
    assert seen == [False, "past the signal"]  # it landed mid-bookkeeping, which went on to its end
    header, _ = C.read_checkpoint(ck)
    assert not header["done"] and header["steps"] > 0


def test_sigterm_saves_the_run_like_a_ctrl_c_and_exits_143(tmp_path, monkeypatch, capsys, plain):
    """A batch scheduler's stop (SIGTERM) keeps the state a Ctrl-C keeps: with no timed
    checkpoint due, the file that the same command resumes is the one the signal wrote."""
    ref = _plain(plain, "tap", TAP)
    args = _tap_cli_args("1e9")
    monkeypatch.chdir(tmp_path)
    proc = _child(tmp_path, args, until="stepping", stderr=subprocess.PIPE)
    try:
        time.sleep(0.5)  # well into the pour
        assert proc.poll() is None and not (tmp_path / "ck.npz").exists()  # running, nothing written yet
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    header, _ = C.read_checkpoint(tmp_path / "ck.npz")
    assert not header["done"] and header["steps"] > 0
    _rerun_gives(ref, args, monkeypatch, capsys)


def test_a_finished_run_gives_its_result_again_without_stepping(in_tmp, monkeypatch, capsys):
    args = ["pack", "--mono", "1", "--n-particles", "100", "--lateral", "5", "--seed", "1", "--max-steps", "300",
            "--checkpoint", "ck.npz", "--json"]
    assert main(args) == 0
    first = capsys.readouterr()
    assert "checkpoint" not in first.err  # a fresh run says nothing about it
    assert C.read_checkpoint("ck.npz")[0]["done"]

    def no_run(*a, **k):
        raise AssertionError("a finished run stepped again")

    monkeypatch.setattr(Simulation, "run", no_run)
    # other --threads are allowed: results do not depend on them
    assert main(args + ["--threads", "1"]) == 0
    again = capsys.readouterr()
    note = [line for line in again.err.splitlines() if "checkpoint" in line]
    assert len(note) == 1 and "the run had finished" in note[0]
    a, b = json.loads(first.out), json.loads(again.out)
    assert a == b  # wall_s too: the stored run's


def test_other_settings_are_refused_naming_the_setting(in_tmp, capsys):
    pack(checkpoint="ck.npz", **SHORT)
    with pytest.raises(MeltcastError, match=r"written with friction = 0\.5, this run has friction = 0\.3"):
        pack(checkpoint="ck.npz", **{**SHORT, "friction": 0.3})
    rc = main(["pack", "--mono", "1", "--n-particles", "100", "--lateral", "5", "--seed", "7",
               "--max-steps", "300", "--checkpoint", "ck.npz"])
    err = capsys.readouterr().err
    assert rc == 2 and "written with seed = 1, this run has seed = 7" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_other_code_is_refused(in_tmp, monkeypatch):
    pack(checkpoint="ck.npz", **SHORT)
    same = C.code_identity()
    monkeypatch.setattr(C, "code_identity", lambda: {"version": "9.9", "dem_sha256": "0" * 16})
    with pytest.raises(MeltcastError, match=r"written by meltcast .* this is 9\.9 .*not be bit-identical"):
        pack(checkpoint="ck.npz", **SHORT)
    # another version string with the same DEM sources (a commit elsewhere): resumed
    monkeypatch.setattr(C, "code_identity", lambda: {"version": "9.9", "dem_sha256": same["dem_sha256"]})
    assert pack(checkpoint="ck.npz", **SHORT).checkpoint["was_done"]


def test_other_code_resumes_when_asked_and_records_the_lineage(tmp_path, monkeypatch, plain):
    """--resume-any-code: a run of hours survives an edit of the kernels. The sources here are in
    fact the same (only the identity is faked), so the result must still be the uninterrupted
    one; the lineage names both codes, and the next write keeps it."""
    ref = _plain(plain, "pour", POUR)
    ck = _pour_killed_midway(tmp_path, monkeypatch)
    first = C.code_identity()
    monkeypatch.setattr(C, "code_identity", lambda: {"version": "9.9", "dem_sha256": "0" * 16})
    with pytest.raises(MeltcastError, match="--resume-any-code"):
        pack(checkpoint=ck, **POUR)
    r = pack(checkpoint=ck, checkpoint_every=0, resume_any_code=True, **POUR)
    assert r.checkpoint["resumed_step"] > 5000
    assert [c["dem_sha256"] for c in r.checkpoint["lineage"]] == [first["dem_sha256"], "0" * 16]
    got = _result(r)
    assert got["settings"].pop("code_lineage") == r.checkpoint["lineage"]  # in the JSON result too
    assert got == ref
    header, _ = C.read_checkpoint(ck)
    assert [c["version"] for c in header["lineage"]] == [first["version"], "9.9"]


def test_resume_any_code_without_a_checkpoint_is_refused(tmp_path, capsys):
    """The flag alone would do nothing: a one-line error (exit 2) before any run."""
    assert main(["pack", "--mono", "1", "--n-particles", "50", "--resume-any-code"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--checkpoint" in err
    ds = tmp_path / "rows.csv"
    assert main(["campaign", "--dataset", str(ds), "--fidelity", "smoke", "--n-space", "1",
                 "--resume-any-code"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--checkpoint-dir" in err and not ds.exists()


def test_a_peek_into_a_mass_scaled_compress_measures_the_true_sizes(tmp_path, monkeypatch):
    """Mid-way through compress the minimiser's masses are scaled (``mass_scaling``, on by
    default); a peek measures the spheres' true volumes, not the scaled masses."""
    from meltcast.campaign.runs import reduced_classes
    from meltcast.materials import HMX_CLASSES, Blend

    kw = dict(blend=Blend((0.5, 0.3, 0.2), reduced_classes(HMX_CLASSES, 0.2)), n_particles=200,
              protocol="compress", seed=1, max_steps=20_000)
    ck = tmp_path / "poly.npz"
    with monkeypatch.context() as m:
        _kill_after_write(m, lambda st, sim: st["stage"] == "compress" and sim.steps > 1500)
        with pytest.raises(_Killed):
            pack(checkpoint=ck, checkpoint_every=0, **kw)
    _, arrays = C.read_checkpoint(ck)
    assert arrays["srad"].max() / arrays["srad"].min() > 4  # a size range: the masses were scaled
    p = pack(checkpoint=ck, peek=True, **kw)
    L = p.settings["container_size_mm"][0] * 1e-3
    phi = float(np.sum(4 / 3 * math.pi * arrays["srad"] ** 3)) / L**3  # spheres: radii are not scaled
    assert p.phi_core == pytest.approx(phi, rel=1e-9) and 0.25 <= p.phi_core < 0.6


def test_peek_measures_a_running_checkpoint_without_touching_it(tmp_path, monkeypatch, plain, capsys):
    """pack(peek=True): the state a checkpoint holds now, measured, not stepped, not written; the
    run then resumes to the uninterrupted result, and a finished run's peek is its result."""
    ref = _plain(plain, "pour", POUR)
    ck = _pour_killed_midway(tmp_path, monkeypatch)
    before = ck.read_bytes()
    header, arrays = C.read_checkpoint(ck)
    p = pack(checkpoint=ck, peek=True, **POUR)
    assert ck.read_bytes() == before  # nothing written
    info = p.settings["peek"]
    assert not info["finished"] and info["steps"] == header["steps"] == p.n_steps
    assert info["last_reading"] == header["history"][-1]
    np.testing.assert_array_equal(p.positions, arrays["pos"])  # the stored state, not stepped
    assert math.isfinite(p.phi_core) and p.phi_core != ref["phi_core"]  # an unsettled bed
    r = pack(checkpoint=ck, checkpoint_every=0, **POUR)  # the peek did not disturb the run
    assert _result(r) == ref
    done = pack(checkpoint=ck, peek=True, **POUR)
    assert done.settings["peek"]["finished"] and done.phi_core == ref["phi_core"]
    # the command line: a provisional figure is said so in one line; no checkpoint, no peek
    assert main(["pack", "--mono", "1", "--n-particles", "300", "--lateral", "6", "--seed", "2",
                 "--checkpoint", str(ck), "--peek", "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["settings"]["peek"]["finished"] and "peek at checkpoint" in out.err
    assert main(["pack", "--mono", "1", "--n-particles", "300", "--peek"]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert main(["pack", "--mono", "1", "--n-particles", "300", "--checkpoint", str(tmp_path / "none.npz"),
                 "--peek"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing to peek at" in err and not (tmp_path / "none.npz").exists()


def _truncated(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _foreign(path):
    with path.open("wb") as fh:
        np.savez(fh, positions=np.zeros((3, 3)))


def _other_format(path):
    with path.open("wb") as fh:
        np.savez(fh, header=np.array(json.dumps({"format": "something-else"})))


@pytest.mark.parametrize("spoil, words", [
    (lambda p: p.write_bytes(b"not a zip file at all"), "is not a meltcast pack checkpoint"),
    (_truncated, "is not a meltcast pack checkpoint"),
    (_foreign, "(no header)"),
    (_other_format, "(unknown format)"),
])
def test_damaged_or_foreign_files_are_refused_in_one_line(in_tmp, capsys, spoil, words):
    from pathlib import Path

    pack(checkpoint="ck.npz", **SHORT)
    spoil(Path("ck.npz"))
    with pytest.raises(MeltcastError, match=words.replace("(", r"\(").replace(")", r"\)")):
        pack(checkpoint="ck.npz", **SHORT)
    rc = main(["pack", "--mono", "1", "--n-particles", "100", "--lateral", "5", "--seed", "1",
               "--max-steps", "300", "--checkpoint", "ck.npz"])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1


def test_a_failed_write_leaves_the_previous_checkpoint(in_tmp, monkeypatch):
    """Atomic writes: an error while writing (a full disk) keeps the last good checkpoint."""
    pack(checkpoint="ck.npz", **SHORT)
    before = open("ck.npz", "rb").read()

    def full_disk(fh, **kw):
        fh.write(b"PK partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(C.np, "savez", full_disk)
    with pytest.raises(MeltcastError, match="cannot write checkpoint 'ck.npz': No space left on device"):
        C.write_checkpoint("ck.npz", {"format": C.FORMAT}, {})
    assert open("ck.npz", "rb").read() == before
    C.read_checkpoint("ck.npz")  # still a good checkpoint


def test_checkpoint_path_is_checked_before_work(in_tmp, capsys, monkeypatch):
    import meltcast.dem.pack as P

    monkeypatch.setattr(P, "_run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("the run started")))
    rc = main(["pack", "--mono", "1", "--checkpoint", "missing/ck.npz"])
    err = capsys.readouterr().err
    assert rc == 2 and "the folder 'missing' does not exist" in err
    with pytest.raises(MeltcastError, match="checkpoint interval -1 must be"):
        pack(checkpoint="ck.npz", checkpoint_every=-1, **SHORT)
