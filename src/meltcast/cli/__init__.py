"""Command-line interface: ``meltcast <command>`` and the ``optimize`` shortcut.

Every user error ends in one line on stderr (``meltcast: error: ...``) and exit code 2, never a
traceback; Ctrl-C ends with exit code 130 after saying what was kept. ``--json`` output goes to
stdout alone (progress bars, if any, go to stderr). A :class:`~meltcast.errors.MeltcastWarning`
(e.g. a blend renormalised from ``33.3:33.3:33.3``) is one ``meltcast: warning: ...`` line on stderr.
"""

from __future__ import annotations

import sys
import warnings
from typing import Sequence

from meltcast.cli.common import CALIBRATION_FORMS, EXIT_INTERRUPTED, EXIT_USAGE, _add_version, _Parser
from meltcast.errors import MeltcastError, MeltcastWarning, is_interrupt

__all__ = ["main", "optimize_main", "build_parser", "CALIBRATION_FORMS", "EXIT_USAGE", "EXIT_INTERRUPTED"]

#: sub-command modules, in the order ``meltcast --help`` lists them
_MODULES = ("optimize", "data", "dem", "report", "lab")


def build_parser():
    """The ``meltcast`` parser; ``args.run`` is the chosen sub-command's runner."""
    import importlib

    p = _Parser(prog="meltcast", description="Inverse design of low-viscosity HMX/DNAN melt-cast blends.")
    _add_version(p)
    sub = p.add_subparsers(dest="command", parser_class=_Parser, required=True)
    for name in _MODULES:
        for cmd, run in importlib.import_module(f"meltcast.cli.{name}").register(sub).items():
            sub.choices[cmd].set_defaults(run=run)
    return p


def _ignore_further_interrupts() -> None:
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _guarded(fn, args) -> int:
    before = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        # a MeltcastWarning is one line for the user; any other warning goes where it went before
        if issubclass(category, MeltcastWarning):
            print(f"meltcast: warning: {message}", file=sys.stderr)
        else:
            before(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():  # restores the filters and showwarning afterwards
        warnings.simplefilter("always", MeltcastWarning)  # every renormalised blend, not the first only
        warnings.showwarning = show
        return _run(fn, args)


def _run(fn, args) -> int:
    try:
        return fn(args)
    except MeltcastError as exc:
        print(f"meltcast: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        _ignore_further_interrupts()  # a second Ctrl-C while we say goodbye must not traceback
        print("meltcast: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemError as exc:  # Ctrl-C inside a compiled kernel (see errors.is_interrupt)
        if not is_interrupt(exc):
            raise
        print("meltcast: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader (e.g. `| head`) went away: stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


#: commands that run DEM kernels: the ``meltcast`` command re-executes itself once for them with
#: huge pages asked of malloc (:mod:`meltcast.hugepages`)
DEM_COMMANDS = ("pack", "campaign", "calibrate")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``meltcast``."""
    if argv is None and len(sys.argv) > 1 and sys.argv[1] in DEM_COMMANDS:  # the command, not a caller's main([...])
        from meltcast.hugepages import reexec

        reexec(sys.argv[1:])
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    return _guarded(args.run, args)


def optimize_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``optimize`` (the same as ``meltcast optimize``)."""
    p = _Parser(prog="optimize", description="Find the best blend of the particle classes (Optuna study).")
    from meltcast.cli.optimize import _add_optimize_args, _run_optimize

    _add_version(p)
    _add_optimize_args(p)
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return _guarded(_run_optimize, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
