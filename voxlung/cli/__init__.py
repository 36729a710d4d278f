"""The ``voxlung`` command line.

One module per command (``voxlung.cli.<command>``, each with an
``add_commands(subparsers)`` function and a plain-text ``--help`` description); this
module only wires them together and dispatches. What the commands share (notes on
stderr, caught warnings, the first-run compile note) is in :mod:`voxlung.cli.common`.
Errors that users can fix (:class:`~voxlung.errors.VoxlungError`: bad input, an
output location that cannot be written, a singular system, a solver that did not
converge) and refusals of the file system (:class:`OSError`, with the file named)
are printed as one clear message with exit status 2. Anything else (a bare
``ValueError`` or ``KeyError`` from inside voxlung) is a bug and keeps its
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys

from voxlung.cli.common import note_kernel_compilation
from voxlung.errors import VoxlungError

__all__ = ["main", "build_parser", "note_kernel_compilation"]

#: modules that add sub-commands (each defines ``add_commands(subparsers)``), in the order
#: ``voxlung --help`` lists them
_COMMAND_MODULES = (
    "voxlung.cli.demo",
    "voxlung.cli.bench",
    "voxlung.cli.phantom",
    "voxlung.cli.register",
    "voxlung.cli.segment",
    "voxlung.cli.run",
    "voxlung.cli.effects",
    "voxlung.cli.scene",
    "voxlung.cli.compare",
    "voxlung.cli.estimate_modulus",
)


def build_parser() -> argparse.ArgumentParser:
    """The ``voxlung`` argument parser with every command's sub-parser."""
    parser = argparse.ArgumentParser(
        prog="voxlung",
        description="Patient-specific lung mechanics on the CT voxel lattice.",
    )
    from voxlung.version import __version__

    parser.add_argument("--version", action="version", version=f"voxlung {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                help="one of the commands below; `voxlung COMMAND --help` "
                                     "tells more")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived: raised where the program is, so that every ``finally``
    (staging folders, temporary files) runs before the command exits with 128 + signal."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        self.name = signal.Signals(signum).name
        super().__init__(self.name)


@contextlib.contextmanager
def _signals_raise():
    """While a command works, SIGTERM and SIGHUP raise :class:`Terminated` (the default
    action kills the process at once and leaves its staging folders behind)."""
    def handler(signum, frame):
        raise Terminated(signum)

    wanted = [s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None))
              if s is not None]
    old = {}
    try:
        for s in wanted:
            old[s] = signal.signal(s, handler)
    except ValueError:  # not the main thread (an embedding application): leave signals alone
        old = {}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _signal_behind(exc: BaseException) -> BaseException | None:
    """The Ctrl-C or :class:`Terminated` that a :class:`SystemError` stands for, if any.

    A signal whose handler raises while a numba kernel returns reaches Python as
    ``SystemError: CPUDispatcher(...) returned a result with an exception set``, the
    signal's exception as its cause; the command stops as for the signal itself."""
    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, (KeyboardInterrupt, Terminated)):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the ``voxlung`` command line; returns the exit status (2: a user error)."""
    for stream in (sys.stdout, sys.stderr):  # units and symbols (µ, ±, →) on any terminal
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError):  # pragma: no cover - redirected streams
            pass
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    from voxlung.io.atomic import unlock_all_folders

    try:
        with _signals_raise():
            try:
                try:
                    return int(args.func(args) or 0)
                except SystemError as exc:  # a signal that arrived inside a compiled kernel
                    stop = _signal_behind(exc)
                    if stop is None:
                        raise
                    raise stop from None
            finally:  # the output folders this command claimed (a failure before writing)
                unlock_all_folders()
    except KeyboardInterrupt:  # Ctrl-C: every staging folder is removed on the way out
        print(f"voxlung {args.command}: interrupted; no partial output was kept",
              file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"voxlung {args.command}: stopped by {exc.name}; no partial output was kept",
              file=sys.stderr)
        return 128 + exc.signum
    except VoxlungError as exc:
        print(f"voxlung {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file system refusal: name the file and the reason, no traceback
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"voxlung {args.command}: error: {where}{exc.strerror or exc}; check the path and "
              "its permissions", file=sys.stderr)
        return 2
    # anything else (ValueError, KeyError, ...) from inside voxlung is a bug: let it show
    # its traceback


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
