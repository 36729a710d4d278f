"""Check output locations before any computation starts.

A command that computes for minutes and then fails to write its result is the
worst kind of failure. Every command calls :func:`check_output_file` /
:func:`check_output_dir` for each output it will write, before it reads or
computes anything: the location must be creatable and writable, a file output
must not name a folder, a folder output must not name a file, and existing
results are only replaced when the user says so.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from voxlung.errors import OutputPathError

__all__ = ["check_output_file", "check_output_dir", "check_not_inputs", "check_output_files",
           "OutputPathError"]


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def _probe_writable(folder: Path, what: str, target: Path) -> None:
    """Create and delete a file in ``folder`` (or its nearest existing ancestor):
    permission bits alone do not tell (root, read-only mounts)."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputPathError(f"{what} {target}: {base} is a file, not a folder; choose another "
                              "location")
    try:
        fd, name = tempfile.mkstemp(prefix=".voxlung-write-probe.", dir=base)
    except OSError as exc:
        raise OutputPathError(f"{what} {target}: cannot write into {base} "
                              f"({exc.strerror or exc}); choose a writable location") from None
    os.close(fd)
    os.unlink(name)


def check_output_file(path: str | Path, *, what: str = "output file",
                      overwrite: bool = True, overwrite_option: str | None = None) -> Path:
    """Check that ``path`` can be written as a file.

    Parameters
    ----------
    path : str or Path
    what : str
        How the message names the output (``"--json report"``).
    overwrite : bool
        Whether an existing file may be replaced.
    overwrite_option : str or None
        The command's option that allows replacing it, named in the message (None: the
        message names none).

    Returns
    -------
    Path

    Raises
    ------
    OutputPathError
        ``path`` is a folder, exists and may not be replaced, or its folder cannot
        be created or written.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{what} {path} is a folder; give a file name")
    if path.exists() and not overwrite:
        hint = f", or pass {overwrite_option}" if overwrite_option else ""
        raise OutputPathError(f"{what} {path} exists; remove it or choose another name{hint}")
    _probe_writable(path.parent, what, path)
    return path


def check_output_dir(path: str | Path, *, what: str = "output folder",
                     overwrite: bool = False, overwrite_option: str | None = "--overwrite",
                     allowed=None, lock: bool = False) -> Path:
    """Check that ``path`` can be used as a new (or empty) output folder.

    Parameters
    ----------
    path : str or Path
    what : str
    overwrite : bool
        Allow a non-empty existing folder (its contents are replaced as a whole when the
        command writes it, :func:`voxlung.io.atomic.staged_folder`).
    overwrite_option : str or None
        The command's option that allows it, named in the message (None: the command has
        none).
    allowed : callable ``str -> bool``, optional
        The names a folder to overwrite may hold (the command's own files); a folder with
        other entries is refused, not emptied. Default: any.
    lock : bool
        Also claim the folder for this process (:func:`voxlung.io.atomic.lock_folder`), so
        that a second command aimed at it is refused now rather than after its work; the
        lock is released when the folder is written or the process ends.

    Raises
    ------
    OutputPathError
        ``path`` is a file, is a non-empty folder without ``overwrite``, holds files that
        ``allowed`` refuses, cannot be created or written, or (``lock``) another command
        is writing it.
    """
    from voxlung.io.atomic import check_folder, lock_folder

    path = Path(path)
    check_folder(path, overwrite=overwrite, what=what, allowed=allowed,
                 overwrite_option=overwrite_option)
    _probe_writable(path.parent if not path.exists() else path, what, path)
    if path.is_dir():  # its contents are moved aside as a whole: the parent must take it
        _probe_writable(path.parent, what, path)
    if lock:
        lock_folder(path, what=what)
        check_folder(path, overwrite=overwrite, what=what, allowed=allowed,
                     overwrite_option=overwrite_option)  # again, now that it is ours
    return path


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name one file: the same resolved path, or (both existing) the same
    inode — hard links and two names through symbolic links included."""
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist: no inode to share
        return False


def _contains(folder: Path, path: Path) -> bool:
    """``path`` lies inside ``folder`` (resolved)."""
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def check_not_inputs(outputs, inputs) -> None:
    """Refuse any output that would overwrite an input (checked before any computation).

    Parameters
    ----------
    outputs : mapping of str to path, or iterable of (str, path, bool)
        What the command will write: ``{what: path}`` for files, or triples
        ``(what, path, is_folder)``; a folder output collides with every input inside it
        (its contents are replaced as a whole).
    inputs : mapping of str to path
        What the command reads (``None`` values are skipped).

    Raises
    ------
    OutputPathError
        An output names an input file (the same path, a hard link, or another name through
        a symbolic link), or an output folder holds an input; the message names both.
    """
    items = ([(w, p, False) for w, p in outputs.items()] if hasattr(outputs, "items")
             else list(outputs))
    ins = [(w, Path(p)) for w, p in inputs.items() if p is not None]
    for what, out, is_folder in items:
        if out is None:
            continue
        out = Path(out)
        for in_what, inp in ins:
            if _same_file(out, inp):
                raise OutputPathError(f"{what} {out} is the {in_what} {inp}: voxlung never "
                                      "overwrites an input; choose another name")
            if is_folder and _contains(out, inp):
                raise OutputPathError(f"{what} {out} holds the {in_what} {inp}: the folder's "
                                      "contents are replaced as a whole; choose a folder "
                                      "that holds no input")


def check_output_files(outputs, inputs) -> None:
    """A command's output files, before it reads anything: each its own file, each location
    writable (:func:`check_output_file`), none of them an input (:func:`check_not_inputs`).

    Parameters
    ----------
    outputs : mapping of str to path or None
        ``{how the message names it: path}``; ``None`` (an output not asked for) is skipped.
    inputs : mapping of str to path or None
        The files the command reads.

    Raises
    ------
    OutputPathError
        Two outputs name one file, a location cannot be written, or an output is an input.
    """
    seen: dict[Path, str] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise OutputPathError(f"{what} {path} is also the {seen[key]}; give each output "
                                  "its own file")
        seen[key] = what
        check_output_file(path, what=what)
    check_not_inputs(outputs, inputs)
