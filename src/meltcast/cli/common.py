"""What the sub-commands share: the parser with one-line errors, exit codes, argument types,
calibration arguments and the Phi_m model that ``--model/--surrogate/--calibration`` name.

Argument types are built from :mod:`meltcast.validation` constraints (:func:`~meltcast.validation.argtype`),
and ``choices=`` come from its tuples, so the command line and the API refuse the same values in
the same words.
"""

from __future__ import annotations

import argparse
import math
import sys

from meltcast import validation as V
from meltcast.errors import MeltcastError
from meltcast.validation import Interval, argtype

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143  #: 128 + SIGTERM, as a shell reports a process that SIGTERM ended


def stopped(exc: BaseException) -> tuple[str, int]:
    """How a KeyboardInterrupt ended a command: ``("terminated (SIGTERM)", 143)`` for a
    :class:`~meltcast.errors.Terminated` (or one it caused), else ``("interrupted", 130)``."""
    from meltcast.errors import was_terminated

    if was_terminated(exc):
        return "terminated (SIGTERM)", EXIT_TERMINATED
    return "interrupted", EXIT_INTERRUPTED


def report_stop(exc: BaseException, kept: str | None = None) -> int:
    """Say in one line on stderr that the command was interrupted or terminated, and what was
    ``kept``; the exit code (130 or 143)."""
    word, code = stopped(exc)
    print(f"meltcast: {word}" + (f"; {kept}" if kept else ""), file=sys.stderr)
    return code


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit code 2."""

    def error(self, message):  # noqa: D401 - argparse hook
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


class _VersionAction(argparse.Action):
    """``--version``: print ``meltcast <version>`` and exit 0. The version (with the git commit
    in a checkout, as saved results record it) is looked up only when asked for."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0,
                         help=help or "print meltcast's version and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from meltcast._version import code_version

        print(f"meltcast {code_version()}")
        parser.exit(0)


def _add_version(p: argparse.ArgumentParser) -> None:
    p.add_argument("--version", action=_VersionAction)


#: Any finite number (the layer that takes it checks its range, naming the parameter).
_fraction = argtype(Interval(None, None), float, "a number")
#: A number > 0.
_positive = argtype(Interval(0.0, None, closed="neither"), float, "a number")
#: A whole number >= 1.
_count = argtype(Interval(1, None, integer=True), int, "a whole number")

#: ``auto`` and :data:`meltcast.validation.CALIBRATION_FORMS` (the forms of
#: :mod:`meltcast.models.calibration`; validation holds them so the parser need not import numpy).
CALIBRATION_FORMS = ("auto", *V.CALIBRATION_FORMS)


def _add_calibration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", default=None, metavar="CSV",
                   help="measured Phi_m (header S-3,S-2,S-1,phi_m) to calibrate the model to")
    p.add_argument("--calibration-form", default="auto", choices=CALIBRATION_FORMS,
                   help="correction to the measurements (default auto: the lowest leave-one-out error)")


def _fmt_mu(mu) -> str:
    return "not flowable" if mu is None or not math.isfinite(mu) else f"{mu:,.1f}"


def _json_safe(o):
    """``o`` with every non-finite float (nan, +-inf) replaced by None, recursively: JSON has no
    such numbers, and a figure that is undefined (a correlation of a constant prediction) is
    honestly ``null``."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if hasattr(o, "item") and getattr(o, "ndim", None) == 0:  # a numpy scalar
        return _json_safe(o.item())
    return o


def _add_materials_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--materials", default=None, metavar="FILE.toml",
                   help="the matrix and the 2-5 particle classes (default: the shipped HMX/DNAN of the study; "
                        "format in the README, 'Your own powders')")


def _materials(a):
    """The :class:`~meltcast.materials_file.Materials` that ``--materials`` names (or the default)."""
    from meltcast.materials_file import load_materials

    return load_materials(getattr(a, "materials", None))


def _phi_model(a, materials=None):
    """The Phi_m model the arguments name (``--model``, ``--surrogate``, ``--calibration``,
    ``--materials``)."""
    from meltcast.models import get_model

    mat = materials if materials is not None else _materials(a)
    name = a.model.strip().lower()
    surrogate = getattr(a, "surrogate", None)
    if surrogate and name not in ("gp", "dem"):
        raise MeltcastError(f"--surrogate applies to --model dem or gp, not {a.model!r}")
    measured = None
    if a.calibration_form != "auto" and not a.calibration:
        raise MeltcastError(f"--calibration-form {a.calibration_form} needs --calibration CSV")
    if a.calibration:
        from meltcast.models.calibration import load_measured_csv

        measured = load_measured_csv(a.calibration, mat.names)  # a bad file fails before any model loads
    model = get_model(name, materials=mat, path=surrogate) if name in ("gp", "dem") else get_model(name, materials=mat)
    if measured is not None:
        from meltcast.models.calibration import CalibratedModel

        model = CalibratedModel.from_csv(model, a.calibration, a.calibration_form, measured)
    return model


_SEED = Interval(0, None, integer=True)


def _seeds(text: str) -> list[int]:
    """``"1,2,3"`` -> ``[1, 2, 3]``: whole numbers >= 0 (numpy refuses negative seeds)."""
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds {text!r} must be whole numbers separated by commas") from None
    if not out:
        raise argparse.ArgumentTypeError("give at least one seed")
    try:
        for v in out:
            V.check("seed", v, _SEED)
    except MeltcastError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return out
