"""Exceptions raised at meltcast's public boundary.

Kernels never raise: they return status flags, and the API layer turns those (and any bad user
input) into one of the exceptions below. Every exception message is a single line that names the
offending value and the limit it broke, so the CLI can print it verbatim and exit with code 2.
"""

from __future__ import annotations


class MeltcastError(ValueError):
    """Base class of every user-facing meltcast error (a ``ValueError``: the input was wrong)."""


class MeltcastWarning(UserWarning):
    """Something meltcast did to an input that the user should know of (a composition that was
    renormalised, a value that was rounded); the CLI prints it as one line on stderr,
    ``meltcast: warning: ...``."""


class CompositionError(MeltcastError):
    """A blend composition is not a valid point of the simplex (negative, non-finite, sum != 1)."""


class InfeasibleSolidsError(MeltcastError):
    """The solids content is at or beyond the maximum packing density: no flowable suspension.

    Attributes
    ----------
    solids : float
        The requested solids content (in the convention's units, see ``convention``).
    phi_m : float
        The maximum packing density it was compared with.
    max_solids : float
        The largest solids content (mass fraction) that is still below ``phi_m``.
    """

    def __init__(self, message: str, *, solids: float, phi_m: float, max_solids: float):
        super().__init__(message)
        self.solids = solids
        self.phi_m = phi_m
        self.max_solids = max_solids


class StudyError(MeltcastError):
    """A study or its storage cannot be opened, created, or resumed with these settings."""


class DataError(MeltcastError):
    """An input data file is missing, unreadable, or has the wrong columns or values."""


class Terminated(KeyboardInterrupt):
    """A SIGTERM (a batch scheduler's or ``kill``'s stop), raised where a Ctrl-C would be, so that
    whatever a Ctrl-C keeps (a run's checkpoint, a campaign's finished rows) is kept for it too.
    The command line installs the handler (:func:`raise_terminated`) and exits with 143."""


def raise_terminated(signum, frame):
    """The SIGTERM handler of the command line: raise :class:`Terminated`."""
    raise Terminated()


def _chain(exc: BaseException | None):
    """``exc`` and what caused it, each in turn (``__cause__``, else ``__context__``), at most 20."""
    seen = 0
    while exc is not None and seen < 20:
        yield exc
        exc = exc.__cause__ or exc.__context__
        seen += 1


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was caused by, a Ctrl-C. A KeyboardInterrupt raised while compiled
    (Numba) code runs reaches Python as ``SystemError: ... returned a result with an exception
    set``, chained to the KeyboardInterrupt."""
    for e in _chain(exc):
        if isinstance(e, KeyboardInterrupt):
            return True
        # from a worker process: the chained cause is the remote traceback, as text
        if type(e).__name__ == "_RemoteTraceback" and "KeyboardInterrupt" in str(e):
            return True
    return False


def was_terminated(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was caused by, a :class:`Terminated` (a SIGTERM)."""
    return any(isinstance(e, Terminated) for e in _chain(exc))
