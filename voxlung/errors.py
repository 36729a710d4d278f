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


class OutputPathError(InputError):
    """An output location cannot be written (checked before any computation)."""


class TruncatedFileError(InputError):
    """An input file is cut short or damaged (fewer bytes than its header promises, a gzip
    stream without its end or with a wrong CRC)."""
