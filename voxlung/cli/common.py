"""What the commands share: progress notes on stderr, the warnings a run caught, and the
note that numba is compiling its kernels on a first run.

numba compiles the kernels on their first use and caches the machine code beside their
source (``voxlung/kernels/__pycache__/*.nbi`` index and ``*.nbc`` data files), in
``NUMBA_CACHE_DIR`` when that is set, or in the user's cache folder when the package folder
cannot be written. A first run therefore starts with a long compilation, every
progress bar at 0; :func:`note_kernel_compilation` says so beforehand when no index file of
the kernels a command uses exists in any of those places.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import sys
from collections.abc import Iterable
from pathlib import Path

__all__ = ["say", "print_warnings", "kernel_cache_dirs", "kernels_cached",
           "note_kernel_compilation", "COMPILE_NOTE", "MAIN_KERNELS", "positive_float", "seed_int",
           "check_image_names"]

#: the line printed (on stderr) before a first run compiles the kernels
COMPILE_NOTE = "compiling numba kernels (first run only, cached afterwards)..."

#: the kernel modules whose compilation dominates a first run: the mechanics operator
#: (every solve) and the registration (``demo``, ``register``, a scene with a chain)
MAIN_KERNELS = ("hex8", "registration")


def say(line: str) -> None:
    """Print one indented progress note on stderr."""
    print(f"  {line}", file=sys.stderr)


def print_warnings(command: str, caught: Iterable) -> list[str]:
    """Print each caught warning as ``voxlung COMMAND: warning: ...`` on stderr.

    Parameters
    ----------
    command : str
        The sub-command's name, e.g. ``"run"``.
    caught : iterable of warnings.WarningMessage
        What ``warnings.catch_warnings(record=True)`` recorded.

    Returns
    -------
    list of str
        The warning messages, in order (for the report's warning count).
    """
    messages = [str(w.message) for w in caught]
    for m in messages:
        print(f"voxlung {command}: warning: {m}", file=sys.stderr)
    return messages


def kernel_cache_dirs() -> list[Path]:
    """The folders where numba may keep the cache of ``voxlung.kernels``, most specific first.

    ``NUMBA_CACHE_DIR/<folder>_<sha1 of the folder path>`` when the variable is set, the
    kernels' own ``__pycache__`` folder, and the user-wide cache folder numba falls back to
    (``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``, same sub-folder rule).
    """
    spec = importlib.util.find_spec("voxlung.kernels")
    if spec is None or not spec.submodule_search_locations:  # pragma: no cover - broken install
        return []
    src = os.path.abspath(next(iter(spec.submodule_search_locations)))
    sub = f"{os.path.basename(src)}_{hashlib.sha1(src.encode()).hexdigest()}"
    dirs = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        dirs.append(Path(os.environ["NUMBA_CACHE_DIR"]) / sub)
    dirs.append(Path(src) / "__pycache__")
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba"
    dirs.append(user / sub)
    return dirs


def kernels_cached(modules: Iterable[str] = MAIN_KERNELS) -> bool:
    """Whether numba's cache holds compiled code of every kernel module in ``modules``.

    The test is cheap and conservative: a module counts as cached when one of its index
    files (``<module>.<function>-<line>.py<ver>.nbi``) exists in a folder of
    :func:`kernel_cache_dirs`. An index written by an older source may still be rebuilt
    (numba checks the source's hash on use); a missing index always means compiling.
    """
    dirs = [d for d in kernel_cache_dirs() if d.is_dir()]
    return all(any(next(d.glob(f"{m}.*.nbi"), None) is not None for d in dirs)
               for m in modules)


def note_kernel_compilation(modules: Iterable[str] = MAIN_KERNELS, *, stream=None) -> bool:
    """Print :data:`COMPILE_NOTE` on stderr when the kernel cache is cold.

    Call it before a command's first heavy phase (``demo``, ``run``, ``register``,
    ``estimate-modulus``), so that a first run does not look frozen.

    Parameters
    ----------
    modules : iterable of str
        The kernel modules (``voxlung.kernels.<name>``) the command compiles first.
    stream : file, optional
        Where to print (default ``sys.stderr``).

    Returns
    -------
    bool
        True when the note was printed (the cache is cold).
    """
    if kernels_cached(modules):
        return False
    print(COMPILE_NOTE, file=stream or sys.stderr, flush=True)
    return True


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (``nan``, ``inf``, 0 and negatives are refused
    with a one-line message and exit status 2)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text} must be a finite number > 0")
    return v


def seed_int(text: str) -> int:
    """argparse type: a random seed, an integer ≥ 0."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text}: a seed is an integer >= 0")
    return v


def check_image_names(outputs: dict) -> None:
    """Refuse, before any work, an image output whose name has no image file ending (the
    writer would refuse it only after the computation).

    Parameters
    ----------
    outputs : dict
        ``{how the message names it: path or None}`` (None: not asked for).

    Raises
    ------
    OutputPathError
        Naming the option, the path and the endings allowed
        (:data:`voxlung.io.images.IMAGE_SUFFIXES`).
    """
    from voxlung.io.images import check_image_name

    for what, path in outputs.items():
        check_image_name(path, what)
