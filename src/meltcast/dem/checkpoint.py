"""Checkpoints of long packing runs: the whole state on disk, resumed bit-for-bit.

``meltcast pack ... --checkpoint FILE`` (:func:`meltcast.dem.pack.run_pack` with
``checkpoint=``) writes a checkpoint every ``every_s`` seconds of wall time, at the points
between two of the protocol's kernel runs, and when a Ctrl-C ends the run; the same command run
again continues from it and ends with the result an uninterrupted run gives (the same
``phi_core``, ``n_steps``, histories and particles; only ``wall_s`` and the rate differ).

What is stored
--------------
One NumPy ``.npz`` file (written with ``allow_pickle=False`` and read the same way):

- ``sim.<name>``: the engine state, :meth:`meltcast.dem.engine.Simulation.state_arrays` (body
  positions, velocities, quaternions and angular momenta, the forces of the last step, member
  spheres, the neighbour list with its tangential-spring history *and its reference
  positions*, since the rebuild schedule depends on them, the wall-contact history, the kernel
  parameters, the clock and the step counters);
- ``header``: one JSON text with the file format, the code identity (the version and a hash of
  the DEM sources), every setting of the run (:func:`settings_identity`), the random generator's
  state after the scene was built, the protocol's stage (which stage of pour / tap / compress,
  its counters and stop-rule record) and the history so far, and ``done`` once the run ended.

The scene's constant part (particle sizes, clump shapes, materials) is not stored: a resume
rebuilds the scene from the seed, as the first run did, checks that the random stream ended in
the recorded state, and then overwrites the state with the stored arrays. No random numbers
are drawn after the scene is built.

Writes are atomic: the file is written to ``FILE.partial``, flushed to disk (``fsync``) and
renamed over ``FILE`` (``os.replace``), so a run killed at any moment leaves either the
previous checkpoint or the new one, never a broken file.

Refusals (one line each, :class:`~meltcast.errors.MeltcastError`, exit 2 from the CLI): a file
that is not a checkpoint or cannot be read; a checkpoint written by other DEM code (the
sources of :mod:`meltcast.dem`, hashed: a resumed run would not be bit-identical; a commit that
leaves them alone only changes the version string and does not block a resume) unless the
caller accepts that (``any_code``, ``--resume-any-code``: a run of hours survives an edit of
the kernels; the state is physical either way, the result is then not the bits an
uninterrupted run of either code gives, and every code that wrote the file is listed in its
``lineage``, which the result records); a checkpoint of a run with other settings, naming the
first setting that differs. ``threads`` is not part of a run's identity (results do not depend on it),
so a run may resume on more or fewer threads.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from meltcast._version import code_version
from meltcast.errors import MeltcastError

__all__ = ["Checkpointer", "read_checkpoint", "write_checkpoint", "settings_identity", "code_identity",
           "FORMAT", "FORMAT_VERSION", "DEFAULT_EVERY_S"]

FORMAT = "meltcast-pack-checkpoint"
FORMAT_VERSION = 1

#: Default wall time between two checkpoints, s.
DEFAULT_EVERY_S = 300.0

#: Settings that do not change a run's result (and so may differ when it resumes).
NOT_IDENTITY = ("threads",)

_SIM = "sim."


@functools.lru_cache(maxsize=1)
def code_identity() -> dict:
    """``{"version": code_version(), "dem_sha256": ...}``: the version string, and a hash of the
    DEM package's sources (a checkout with uncommitted edits keeps its version string, so the
    hash is what tells two such trees apart)."""
    h = hashlib.sha256()
    for p in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return {"version": code_version(), "dem_sha256": h.hexdigest()[:16]}


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if hasattr(v, "as_dict") and callable(v.as_dict):  # a Blend: its mass fractions by class
        return _jsonable(v.as_dict())
    return v


def settings_identity(*settings) -> dict:
    """Every field of the given settings dataclasses (scene, contact, run) as one flat JSON-ready
    dict, less :data:`NOT_IDENTITY`: what must be equal for a checkpoint to resume."""
    out = {}
    for s in settings:
        for f in dataclasses.fields(s):
            if f.name not in NOT_IDENTITY:
                out[f.name] = _jsonable(getattr(s, f.name))
    return json.loads(json.dumps(out))  # as a header read back gives it (tuples as lists)


# --------------------------------------------------------------------------------------------
# the file
# --------------------------------------------------------------------------------------------
def write_checkpoint(path, header: dict, arrays: dict) -> None:
    """Write ``header`` (JSON-ready) and ``arrays`` (name -> ndarray) to ``path`` atomically:
    temporary file ``path.partial``, fsync, ``os.replace``, fsync of the folder.

    Raises
    ------
    MeltcastError
        ``cannot write checkpoint '<path>': <reason>`` (the previous checkpoint is left as it was).
    """
    p = Path(path)
    tmp = p.with_name(p.name + ".partial")
    payload = {_SIM + k: np.asarray(v, order="C") for k, v in arrays.items()}  # (ascontiguousarray makes 0-d 1-d)
    payload["header"] = np.array(json.dumps(header, allow_nan=True))
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, allow_pickle=False, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
        try:  # the rename itself on disk (POSIX); not possible everywhere, and not needed for safety
            fd = os.open(p.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
    except OSError as exc:
        raise MeltcastError(f"cannot write checkpoint {str(p)!r}: {exc.strerror or exc}") from None


def read_checkpoint(path) -> tuple[dict, dict]:
    """``(header, arrays)`` of a checkpoint file; a one-line error if it is not one.

    Raises
    ------
    MeltcastError
        ``checkpoint '<path>' is not a meltcast pack checkpoint (<why>); ...`` for a file that
        cannot be read, a damaged file, or another program's file.
    """
    p = Path(path)

    def bad(why):
        return MeltcastError(f"checkpoint {str(p)!r} is not a meltcast pack checkpoint ({why}); "
                             "delete it or give another --checkpoint file")

    try:
        with np.load(p, allow_pickle=False) as z:
            if "header" not in z.files:
                raise bad("no header")
            header = json.loads(str(z["header"][()]))
            arrays = {k[len(_SIM):]: z[k] for k in z.files if k.startswith(_SIM)}
    except MeltcastError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        # json.JSONDecodeError is a ValueError; a truncated zip member raises BadZipFile or EOFError
        raise bad(f"{type(exc).__name__}: {exc}".splitlines()[0][:160]) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise bad("unknown format")
    if header.get("format_version") != FORMAT_VERSION:
        raise bad(f"format version {header.get('format_version')!r}, this meltcast reads {FORMAT_VERSION}")
    for key in ("code", "settings", "stage", "history", "rng", "done"):
        if key not in header:
            raise bad(f"no {key!r} in its header")
    return header, arrays


def _show(v) -> str:
    return json.dumps(v) if not isinstance(v, str) else repr(v)


def check_compatible(path, header: dict, identity: dict, any_code: bool = False) -> None:
    """Refuse (one line) a checkpoint written by other code (unless ``any_code``) or with other
    settings.

    The message names the first setting that differs, with both values."""
    code = code_identity()
    # the DEM sources decide the bits (the scene is rebuilt from the settings and compared below);
    # a commit elsewhere in the package, which changes the version string, does not block a resume
    if header["code"].get("dem_sha256") != code["dem_sha256"] and not any_code:
        old = header["code"]
        raise MeltcastError(
            f"checkpoint {str(path)!r} was written by meltcast {old.get('version')} (DEM code "
            f"{old.get('dem_sha256')}), this is {code['version']} (DEM code {code['dem_sha256']}): "
            "a resumed run would not be bit-identical; finish it with that version, resume it anyway with "
            "--resume-any-code, or delete the checkpoint")
    saved = header["settings"]
    for name in sorted(set(saved) | set(identity)):
        if saved.get(name, "<unset>") != identity.get(name, "<unset>"):
            raise MeltcastError(
                f"checkpoint {str(path)!r} was written with {name} = {_show(saved.get(name))}, this run has "
                f"{name} = {_show(identity.get(name))}: rerun with the checkpoint's settings, or give "
                "another --checkpoint file")


# --------------------------------------------------------------------------------------------
# the writer a run uses
# --------------------------------------------------------------------------------------------
class Checkpointer:
    """When and what a run writes to its checkpoint file.

    Parameters
    ----------
    path : str or os.PathLike
        The checkpoint file (any name; one run at a time per file).
    every_s : float
        Wall time between two checkpoints, s, >= 0 (0: at every point between two kernel runs
        of the protocol, for tests). Counted from the start (or resume) of the run.
    identity : dict
        :func:`settings_identity` of the run.
    any_code : bool
        Resume a checkpoint that other DEM sources wrote (see the module docstring).

    Attributes
    ----------
    loaded : dict or None
        The header found at ``path`` when the run started (None: a fresh run).
    arrays : dict or None
        Its engine state.
    written : int
        Checkpoints written by this run.
    lineage : list of dict
        The code identities that wrote the state, oldest first, this code last (one entry for a
        run that one code ran throughout).
    """

    def __init__(self, path, every_s: float, identity: dict, any_code: bool = False, read_only: bool = False):
        from meltcast import validation as V
        from meltcast.paths import writable_file

        V.check("checkpoint interval", every_s, V.Interval(0, None))
        self.path = Path(path)
        self.every_s = float(every_s)
        self.identity = identity
        self.loaded = self.arrays = None
        self.written = 0
        self.lineage = [code_identity()]
        if self.path.exists() and not self.path.is_dir():
            header, arrays = read_checkpoint(self.path)
            check_compatible(self.path, header, identity, any_code)
            self.loaded, self.arrays = header, arrays
            old = header.get("lineage") or [header["code"]]
            self.lineage = old + ([] if old[-1].get("dem_sha256") == code_identity()["dem_sha256"]
                                  else [code_identity()])
        self.read_only = bool(read_only)  # a peek (pack --peek): the file is read, never written
        if not self.read_only:
            # before any work: a folder that is missing or read-only is refused now, not in an hour
            writable_file(self.path, "checkpoint file")
            writable_file(self.path.with_name(self.path.name + ".partial"), "checkpoint file")
        self._last = time.monotonic()

    def due(self) -> bool:
        """Whether ``every_s`` has passed since the last write (or the start)."""
        return time.monotonic() - self._last >= self.every_s

    def write(self, sim, *, stage: dict, history: list, rng_state: dict, done: bool) -> None:
        """Write the run's state now (atomically; see :func:`write_checkpoint`)."""
        if self.read_only:
            raise RuntimeError(f"checkpoint {str(self.path)!r} was opened read-only")
        header = {"format": FORMAT, "format_version": FORMAT_VERSION, "code": code_identity(),
                  "lineage": self.lineage, "settings": self.identity, "stage": stage, "history": history,
                  "rng": rng_state,
                  "done": bool(done), "steps": int(sim.steps), "t": float(sim.t),
                  "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        write_checkpoint(self.path, header, sim.state_arrays())
        self.written += 1
        self._last = time.monotonic()
