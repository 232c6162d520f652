"""Command-line interface: ``meltcast <command>`` and the ``optimize`` shortcut.

Every user error ends in one line on stderr (``meltcast: error: ...``) and exit code 2, never a
traceback; Ctrl-C ends with exit code 130 after saying what was kept, and SIGTERM (``kill``, a
batch scheduler's stop) is taken the same way, with exit code 143. ``--json`` output goes to
stdout alone (progress bars, if any, go to stderr). A :class:`~meltcast.errors.MeltcastWarning`
(e.g. a blend renormalised from ``33.3:33.3:33.3``) is one ``meltcast: warning: ...`` line on stderr.
"""

from __future__ import annotations

import sys
import warnings
from typing import Sequence

from meltcast.cli.common import CALIBRATION_FORMS, EXIT_INTERRUPTED, EXIT_USAGE, _add_version, _Parser, report_stop
from meltcast.errors import MeltcastError, MeltcastWarning, is_interrupt, raise_terminated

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
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # restored by _sigterm_as_interrupt on the way out


def _guarded(fn, args) -> int:
    before = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        # a MeltcastWarning is one line for the user; any other warning goes where it went before
        if issubclass(category, MeltcastWarning):
            print(f"meltcast: warning: {message}", file=sys.stderr)
        else:
            before(message, category, filename, lineno, file, line)

    with warnings.catch_warnings(), _sigterm_as_interrupt():  # restores the filters and showwarning afterwards
        warnings.simplefilter("always", MeltcastWarning)  # every renormalised blend, not the first only
        warnings.showwarning = show
        return _run(fn, args)


class _sigterm_as_interrupt:
    """Within: a SIGTERM raises :class:`~meltcast.errors.Terminated` (a KeyboardInterrupt), in the
    main thread only, where the OS default would kill the process with nothing kept; the DEM
    engine defers it past a running kernel as it does a Ctrl-C."""

    def __enter__(self):
        import signal
        import threading

        self.old = None
        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
                self.old = signal.signal(signal.SIGTERM, raise_terminated)
        return self

    def __exit__(self, *exc):
        import signal

        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)
        return False


def _run(fn, args) -> int:
    try:
        return fn(args)
    except MeltcastError as exc:
        print(f"meltcast: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        _ignore_further_interrupts()  # a second Ctrl-C while we say goodbye must not traceback
        return report_stop(exc)
    except SystemError as exc:  # Ctrl-C inside a compiled kernel (see errors.is_interrupt)
        if not is_interrupt(exc):
            raise
        return report_stop(exc)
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
