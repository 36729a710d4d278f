"""Exceptions that name a problem and what to do about it."""

from __future__ import annotations


class VoxlungError(Exception):
    """Base class of errors a user can act on."""


class InputError(VoxlungError, ValueError):
    """Bad input: wrong shape, unreadable file, unphysical parameter."""


class SingularSystemError(VoxlungError):
    """The mechanics system has a floating part (no anchor, no support)."""


class ConvergenceError(VoxlungError):
    """An iterative solver stopped before reaching its tolerance.

    Attributes
    ----------
    history : list of float
        Relative residual per iteration.
    """

    def __init__(self, message: str, history=None):
        super().__init__(message)
        self.history = list(history or [])


class GridMismatchError(InputError):
    """Two images meant for one lattice are on different lattices (shape, spacing, origin or
    direction): resample one onto the other first."""


class UnknownNameError(InputError, KeyError):
    """A name that is not there: a label a label map does not hold, a row a table lacks
    (also a ``KeyError``, as a missing name was before)."""

    __str__ = Exception.__str__  # the message, not KeyError's quoted repr of it


class OutputPathError(InputError):
    """An output location cannot be written (checked before any computation)."""


class OutputWriteError(OutputPathError, OSError):
    """Writing an output failed part-way (a full file system, a quota, a permission, a
    read-only mount, a folder another voxlung command is writing): nothing partial was left
    behind. It is an :class:`OSError` too (``errno`` and ``filename`` set), so code that
    catches the file system's refusals keeps catching it.
    """

    def __init__(self, message: str, *, errno: int | None = None, filename=None):
        OSError.__init__(self, errno, message, None if filename is None else str(filename))
        self.message = message

    def __str__(self) -> str:
        return self.message


class TruncatedFileError(InputError):
    """An input file is cut short or damaged (fewer bytes than its header promises, a gzip
    stream without its end or with a wrong CRC)."""


class NonlinearConvergenceError(ConvergenceError):
    """Newton with load stepping could not carry the load to its full value.

    Attributes
    ----------
    last_converged : NonlinearSolution or None
        The state at the last converged load factor (displacements, reactions, steps).
    load_factor : float
        That load factor (0 when no step converged).
    attempts : tuple of NewtonStep
        Every step tried, the failed ones included (their reasons in ``.reason``).
    """

    def __init__(self, message: str, history=None, *, last_converged=None,
                 load_factor: float = 0.0, attempts=()):
        super().__init__(message, history)
        self.last_converged = last_converged
        self.load_factor = float(load_factor)
        self.attempts = tuple(attempts)
