"""What the sub-commands share: the parser with one-line errors, exit codes, argument types,
calibration arguments and the Phi_m model that ``--model/--surrogate/--calibration`` name."""

from __future__ import annotations

import argparse
import math

from meltcast.errors import MeltcastError

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit code 2."""

    def error(self, message):  # noqa: D401 - argparse hook
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    return v


#: ``auto`` and :data:`meltcast.models.calibration.FORMS` (spelt out: the parser must not import numpy).
CALIBRATION_FORMS = ("auto", "bias", "affine", "fines", "gp")


def _add_calibration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", default=None, metavar="CSV",
                   help="measured Phi_m (header S-3,S-2,S-1,phi_m) to calibrate the model to")
    p.add_argument("--calibration-form", default="auto", choices=CALIBRATION_FORMS,
                   help="correction to the measurements (default auto: the lowest leave-one-out error)")


def _fmt_mu(mu) -> str:
    return "not flowable" if mu is None or not math.isfinite(mu) else f"{mu:,.1f}"


def _nan_to_none(o):
    return None


def _phi_model(a):
    """The Phi_m model the arguments name (``--model``, ``--surrogate``, ``--calibration``)."""
    from meltcast.models import get_model

    name = a.model.strip().lower()
    surrogate = getattr(a, "surrogate", None)
    if surrogate and name != "gp":
        raise MeltcastError(f"--surrogate applies to --model gp, not {a.model!r}")
    measured = None
    if a.calibration_form != "auto" and not a.calibration:
        raise MeltcastError(f"--calibration-form {a.calibration_form} needs --calibration CSV")
    if a.calibration:
        from meltcast.models.calibration import load_measured_csv

        measured = load_measured_csv(a.calibration)  # a bad file fails before any model loads
    model = get_model(name, path=surrogate) if name == "gp" else get_model(name)
    if measured is not None:
        from meltcast.models.calibration import CalibratedModel

        model = CalibratedModel.from_csv(model, a.calibration, a.calibration_form, measured)
    return model


def _seeds(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds {text!r} must be whole numbers separated by commas") from None
    if not out:
        raise argparse.ArgumentTypeError("give at least one seed")
    return out
