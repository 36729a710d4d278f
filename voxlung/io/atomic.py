"""Write files and folders so that nothing partial is left behind when something fails.

* :func:`staging_dir` / :func:`write_text_atomic`: one file is written inside a private
  temporary folder beside its destination and moved into place with ``os.replace`` (atomic
  on one file system).
* :func:`staged_files`: several files of one command (a displacement field, its confidence
  map, its report) appear together or not at all: each is written into a staging folder
  beside its destination, and only when all of them are complete are they moved into place
  (an earlier file of the same name is restored if a later move fails).
* :func:`staged_folder`: a command's output folder (a run, a phantom, a comparison) is
  written complete into a hidden staging folder beside it, then swapped in as a whole: a
  new folder is renamed into place, an existing one (``overwrite``) is exchanged with it in
  one atomic step (``renameat2(RENAME_EXCHANGE)`` where the system has it, else two renames
  with the old folder restored on failure) and then removed. The folder therefore holds
  either the complete old contents or the complete new ones, never a mix, and never a file
  of an earlier run.
* :func:`lock_folder`: while a command works towards an output folder it holds a lock file
  beside it (``.NAME.voxlung-lock``, an exclusive ``flock`` holding pid, host, start time and
  command), so a second command aimed at the same folder is refused at once with a named
  error that names the first; the kernel releases the lock when its process dies, so a lock
  left by a killed command is taken over.

Every failure of the file system while writing (a full disk, a quota, a permission, a
read-only mount) becomes one :class:`~voxlung.errors.OutputWriteError` naming the output
and the reason; the staging folders are removed in ``finally`` (and therefore also on
Ctrl-C, SIGTERM and SIGHUP, which the command line turns into exceptions). The final moves
run with those signals blocked, so a signal never lands between the two renames of a swap.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import errno as _errno
import json
import os
import shutil
import signal
import socket
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from voxlung.errors import OutputPathError, OutputWriteError

__all__ = ["staging_dir", "write_text_atomic", "staged_files", "staged_folder", "check_folder",
           "lock_folder", "unlock_folder", "unlock_all_folders", "lock_path",
           "output_errors", "write_error", "deferred_signals", "LOCK_SUFFIX"]

#: the ending of the lock file beside an output folder being written (``.NAME`` + this)
LOCK_SUFFIX = ".voxlung-lock"

#: what the file system's refusals mean, for the message
_REASONS = {
    _errno.ENOSPC: "the file system is full",
    _errno.EDQUOT: "the disk quota is exceeded",
    _errno.EACCES: "permission denied",
    _errno.EPERM: "permission denied",
    _errno.EROFS: "the file system is read-only",
    _errno.EFBIG: "the file is too large for this file system",
    _errno.EIO: "an input/output error of the device",
    _errno.ENAMETOOLONG: "the file name is too long",
    _errno.EMFILE: "too many open files",
    _errno.ENFILE: "too many open files",
}
_SPACE = (_errno.ENOSPC, _errno.EDQUOT, _errno.EFBIG)

_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
                 if s is not None)


# ------------------------------------------------------------------ errors
def _nearest_existing(path: Path) -> Path:
    p = Path(os.path.abspath(path))
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def _free_text(path: Path) -> str:
    try:
        free = shutil.disk_usage(_nearest_existing(path)).free
    except OSError:
        return ""
    return f"; {free / 1e6:.1f} MB free there"


def write_error(exc: OSError, destination: str | Path, *, what: str = "output"
                ) -> OutputWriteError:
    """The named error for a file system refusal ``exc`` met while writing ``destination``.

    Parameters
    ----------
    exc : OSError
    destination : str or Path
        What the user asked for (the output file or folder), named in the message; the file
        the system refused (``exc.filename``, maybe a staging file) is named too.
    what : str
        How the message names the output (``"run --out folder"``).

    Returns
    -------
    OutputWriteError
        With ``errno`` and ``filename`` of ``exc``; raise it ``from exc``.
    """
    if isinstance(exc, OutputWriteError):
        return exc
    destination = Path(destination)
    code = getattr(exc, "errno", None)
    reason = _REASONS.get(code, "the file system refused the write")
    detail = exc.strerror or str(exc) or type(exc).__name__
    detail = " ".join(str(detail).split())  # one line (HDF5 and ITK messages span several)
    name = Path(exc.filename).name if getattr(exc, "filename", None) else None
    where = f" ({name}: {detail})" if name and name != destination.name else f" ({detail})"
    if code in _SPACE:
        advice = (f"{_free_text(destination)}; free some space or choose another location")
    elif code in (_errno.EACCES, _errno.EPERM, _errno.EROFS):
        advice = "; choose a location you can write"
    else:
        advice = "; check the location and try again"
    err = OutputWriteError(f"cannot write {what} {destination}: {reason}{where}{advice}; "
                           "nothing partial was kept", errno=code,
                           filename=getattr(exc, "filename", None) or destination)
    err.detail = detail
    return err


def _renamed(err: OutputWriteError, staging: Path, base: Path, named: Path, what: str
             ) -> OutputWriteError:
    """``err`` named after what the user asked for (``named``; the staging folder's files
    as if they were in ``base``) when it names a file of the staging folder, which the user
    never saw."""
    name = str(err.filename or "")
    if not getattr(err, "detail", None) or not name.startswith(str(staging) + os.sep):
        return err
    inner = OSError(err.errno, err.detail, str(base / Path(name).relative_to(staging)))
    return write_error(inner, named, what=what)


@contextlib.contextmanager
def output_errors(destination: str | Path, *, what: str = "output") -> Iterator[None]:
    """Turn a file system refusal (:class:`OSError` with an ``errno``) inside the block into
    :func:`write_error`'s named error (other exceptions pass unchanged)."""
    try:
        yield
    except OutputWriteError:
        raise
    except OSError as exc:
        if exc.errno is None:
            raise
        raise write_error(exc, destination, what=what) from exc


# ------------------------------------------------------------------ signals
@contextlib.contextmanager
def deferred_signals() -> Iterator[Callable[[], None]]:
    """Hold SIGINT, SIGTERM and SIGHUP while the block runs; yield ``check()``.

    A signal that arrives is remembered, not acted on, until the block calls ``check()``
    (which delivers it at once: the handlers in force before the block raise their
    exception there) or ends (it is delivered then). Use it around code in which an
    exception raised at an arbitrary point would do harm: inside HDF5's callbacks a
    ``KeyboardInterrupt`` is swallowed, or leaves the library with a file it can neither
    write nor close. Outside the main thread the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    got: list[int] = []
    old = {}

    def hold(signum, frame):
        got.append(signum)

    for s in _SIGNALS:
        old[s] = signal.signal(s, hold)

    def restore_and_deliver():
        for s, h in old.items():
            signal.signal(s, h)
        old.clear()
        if got:
            signal.raise_signal(got[0])

    def check():
        if got:
            restore_and_deliver()

    try:
        yield check
    finally:
        if old:
            restore_and_deliver()


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """Block SIGINT, SIGTERM and SIGHUP at the OS level (the renames of a commit run to
    their end; a signal that came meanwhile is delivered afterwards)."""
    if not hasattr(signal, "pthread_sigmask") or \
            threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


# ------------------------------------------------------------------ single files
def _mkdtemp(prefix: str, parent: Path, mode_like: Path | None = None) -> Path:
    """A private folder in ``parent``; its mode that of ``mode_like`` (an existing folder it
    will replace) or a new folder's (``0o777`` less the umask), not ``mkdtemp``'s 0700."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=parent))
    try:
        if mode_like is not None and mode_like.is_dir():
            mode = stat.S_IMODE(mode_like.stat().st_mode)
        else:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o777 & ~umask
        os.chmod(tmp, mode | stat.S_IRWXU)
    except OSError:  # pragma: no cover - a file system without modes
        pass
    return tmp


@contextlib.contextmanager
def staging_dir(destination: str | Path, *, what: str = "output file") -> Iterator[Path]:
    """Yield a temporary folder beside ``destination``; its files move to the destination's
    folder (same names) when the block ends without error, and are deleted otherwise.

    Raises
    ------
    OutputWriteError
        The file system refused a write inside the block or a move (disk full, quota,
        permission); the temporary folder is gone then.
    """
    destination = Path(destination)
    parent = destination.parent
    with output_errors(destination, what=what):
        parent.mkdir(parents=True, exist_ok=True)
        tmp = _mkdtemp(f".{destination.name}.", parent)
        try:
            try:
                yield tmp
            except OutputWriteError as exc:
                raise _renamed(exc, tmp, parent, destination, what) from exc
            with _signals_blocked():
                for f in sorted(tmp.iterdir()):
                    os.replace(f, parent / f.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str, *, what: str = "output file") -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`staging_dir`)."""
    path = Path(path)
    with staging_dir(path, what=what) as tmp:
        with open(tmp / path.name, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())  # a quota or a network file system may refuse only here


@contextlib.contextmanager
def staged_files(destinations: Iterable[str | Path | None], *, what: str = "output"
                 ) -> Iterator[dict[Path, Path]]:
    """Write several files of one command together: all appear, or none.

    Yields ``{destination: staging path}``; write each output to its staging path (any
    writer, atomic or not). When the block ends without error every staged file that exists
    replaces its destination; an error inside the block (or a failed move) leaves every
    destination as it was: a file that was already moved is put back (the earlier file of
    that name restored) and the staging folders are removed.

    Parameters
    ----------
    destinations : iterable of str, Path or None
        The output files (``None`` entries are skipped).
    what : str
        How a write error names the outputs.

    Raises
    ------
    OutputWriteError
        The file system refused a write or a move.
    """
    dests = [Path(d) for d in destinations if d is not None]
    stages: dict[Path, Path] = {}
    mapping: dict[Path, Path] = {}
    try:
        with output_errors(dests[0] if dests else Path("."), what=what):
            for d in dests:
                parent = d.parent
                parent.mkdir(parents=True, exist_ok=True)
                if parent not in stages:
                    stages[parent] = _mkdtemp(f".{d.name}.", parent)
                mapping[d] = stages[parent] / f"{len(mapping):02d}.{d.name}"
            try:
                yield dict(mapping)
            except OSError as exc:  # named after the output, not its staging file
                if exc.errno is None and not isinstance(exc, OutputWriteError):
                    raise
                raise _name_staged(exc, mapping, what) from exc
            with _signals_blocked():
                _commit_files(mapping, stages)
    finally:
        for s in stages.values():
            shutil.rmtree(s, ignore_errors=True)


def _name_staged(exc: OSError, mapping: dict[Path, Path], what: str) -> OutputWriteError:
    """The error of a write into a staged file, naming the destination it stands for."""
    name = str(exc.filename or "")
    for dest, staged in mapping.items():
        if name == str(staged) or name.startswith(str(staged.parent / f".{staged.name}.")):
            detail = getattr(exc, "detail", None) or exc.strerror or str(exc)
            return write_error(OSError(exc.errno, detail, str(dest)), dest, what=what)
    return write_error(exc, next(iter(mapping), Path(".")), what=what)


def _commit_files(mapping: dict[Path, Path], stages: dict[Path, Path]) -> None:
    """Move each staged file onto its destination; on a failure undo the moves made."""
    done: list[tuple[Path, Path | None]] = []  # (destination, backup of the earlier file)
    try:
        for dest, staged in mapping.items():
            if not staged.exists():
                continue
            backup = None
            if dest.exists() or dest.is_symlink():
                backup = stages[dest.parent] / f"old.{len(done):02d}.{dest.name}"
                os.rename(dest, backup)
            done.append((dest, backup))
            os.rename(staged, dest)
    except BaseException:
        for dest, backup in reversed(done):
            with contextlib.suppress(OSError):
                if backup is not None:
                    os.replace(backup, dest)
                else:
                    dest.unlink(missing_ok=True)
        raise


# ------------------------------------------------------------------ folder locks
def lock_path(folder: str | Path) -> Path:
    """The lock file of an output folder: ``.NAME.voxlung-lock`` beside it."""
    folder = Path(os.path.abspath(folder))
    return folder.parent / f".{folder.name}{LOCK_SUFFIX}"


def _key(folder: str | Path) -> Path:
    return Path(folder).resolve()


#: the locks this process holds: resolved folder -> (lock file, open descriptor)
_HELD: dict[Path, tuple[Path, int]] = {}
_ATEXIT: list[bool] = []


def _describe(lock: Path) -> str:
    try:
        info = json.loads(lock.read_text(encoding="utf-8") or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "a command that is just starting"
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started "
            f"{info.get('started', '?')}: {info.get('command', '?')}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, owned by someone else
        return True
    return True


def _try_lock(fd: int, lock: Path) -> bool:
    """Take the exclusive lock of ``fd``; False when another process holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - no flock: the pid in the file decides
        try:
            info = json.loads(os.read(fd, 4096).decode("utf-8") or "{}")
        except ValueError:
            info = {}
        pid = info.get("pid")
        return not (isinstance(pid, int) and pid != os.getpid()
                    and info.get("host") == socket.gethostname() and _pid_alive(pid))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def lock_folder(folder: str | Path, *, what: str = "output folder") -> Path:
    """Claim ``folder`` for this process until :func:`unlock_folder` (or the process ends).

    A second claim by the same process is a no-op. The lock file beside the folder holds
    pid, host, start time and command line; the lock itself is the kernel's (``flock``), so
    the lock of a process that was killed is free again and is taken over.

    Returns
    -------
    Path
        The lock file.

    Raises
    ------
    OutputWriteError
        Another command holds the lock (the message names it), or the lock file cannot be
        created (the folder's parent is not writable).
    """
    key = _key(folder)
    if key in _HELD:
        return _HELD[key][0]
    lock = lock_path(key)
    info = {"pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z"),
            "command": " ".join(["voxlung", *sys.argv[1:]])[:300], "folder": str(key)}
    with output_errors(lock, what=f"lock file of the {what}"):
        lock.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(20):
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
            if not _try_lock(fd, lock):
                os.close(fd)
                raise OutputWriteError(
                    f"{what} {folder} is being written by another voxlung command "
                    f"({_describe(lock)}); wait for it to finish or choose another folder "
                    f"(if no such command runs, remove {lock})", errno=_errno.EBUSY,
                    filename=lock)
            try:  # the file we locked may have been removed by its last holder meanwhile
                same = os.path.samestat(os.fstat(fd), os.stat(lock))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode("utf-8"), 0)
            if not _ATEXIT:
                atexit.register(unlock_all_folders)  # no lock file outlives its process
                _ATEXIT.append(True)
            _HELD[key] = (lock, fd)
            return lock
    raise OutputWriteError(f"{what} {folder}: its lock file {lock} keeps changing; is another "
                           "command starting there?", errno=_errno.EBUSY, filename=lock)


def unlock_folder(folder: str | Path) -> None:
    """Release this process's lock of ``folder`` (no-op when it holds none) and remove the
    lock file."""
    held = _HELD.pop(_key(folder), None)
    if held is None:
        return
    lock, fd = held
    with contextlib.suppress(OSError):
        if os.path.samestat(os.fstat(fd), os.stat(lock)):
            os.unlink(lock)
    with contextlib.suppress(OSError):
        os.close(fd)


def unlock_all_folders() -> None:
    """Release every folder lock this process holds (the command line's ``finally``)."""
    for key in list(_HELD):
        unlock_folder(key)


# ------------------------------------------------------------------ whole folders
def check_folder(out: str | Path, *, overwrite: bool = False, what: str = "output folder",
                 allowed: Callable[[str], bool] | None = None,
                 overwrite_option: str | None = "--overwrite") -> None:
    """Check that the folder ``out`` may be written now: absent, empty, or (``overwrite``)
    a folder whose every entry is a file ``allowed`` accepts (default: any).

    Raises
    ------
    OutputPathError
        A file, a non-empty folder without ``overwrite``, a folder holding a sub-folder or
        a file ``allowed`` refuses (named: overwriting would delete it).
    """
    out = Path(out)
    if out.is_symlink() and not out.is_dir():
        raise OutputPathError(f"{what} {out} is a broken symbolic link; remove it or choose "
                              "another folder")
    if not out.exists():
        return
    if not out.is_dir():
        raise OutputPathError(f"{what} {out} is a file; give a folder name")
    entries = sorted(os.listdir(out))
    if not entries:
        return
    if not overwrite:
        hint = f" or pass {overwrite_option}" if overwrite_option else ""
        raise OutputPathError(f"{what} {out} exists and is not empty; choose a new "
                              f"folder{hint}")
    if allowed is None:
        return
    foreign = [n for n in entries if not allowed(n)]
    folders = [n for n in entries if n not in foreign and (out / n).is_dir()]
    if folders:
        raise OutputPathError(f"{what} {out}: {out / folders[0]} is a folder, not one of "
                              "voxlung's files; remove it or choose another folder")
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise OutputPathError(
            f"{what} {out} holds files voxlung did not write there ({', '.join(foreign[:3])}"
            f"{more}): {overwrite_option or 'overwriting'} replaces the folder as a whole and "
            "would delete them; move them away or choose another folder")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    system or the file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    r = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if r == 0:
        return True
    code = ctypes.get_errno()
    if code in (_errno.EINVAL, _errno.ENOSYS, _errno.ENOTSUP, _errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _swap_in(tmp: Path, out: Path, *, overwrite: bool, what: str) -> None:
    """Put the complete folder ``tmp`` at ``out`` (new, empty or, with ``overwrite``,
    replaced as a whole)."""
    if not overwrite or not out.exists() or not any(out.iterdir()):
        try:  # onto nothing or an empty folder; atomically refused onto a non-empty one
            os.rename(tmp, out)
        except OSError as exc:
            if exc.errno not in (_errno.ENOTEMPTY, _errno.EEXIST):
                raise
            raise OutputPathError(f"{what} {out} was filled by another program while this "
                                  "command worked; its files are kept and this command's "
                                  "are not; choose another folder") from None
        return
    if _exchange(tmp, out):  # tmp now holds the old contents; the caller removes it
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
    os.rmdir(old)
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    os.rename(old, tmp)  # removed with the staging folder


@contextlib.contextmanager
def staged_folder(out: str | Path, *, overwrite: bool = False, what: str = "output folder",
                  allowed: Callable[[str], bool] | None = None,
                  overwrite_option: str | None = "--overwrite") -> Iterator[Path]:
    """Write the folder ``out`` as a whole: yield a hidden staging folder beside it, then
    swap it in complete when the block ends without error.

    The folder is locked (:func:`lock_folder`) while the block runs, and its state is checked
    again under the lock, before and after the block: absent or empty, or with
    ``overwrite`` a folder whose every entry is a file ``allowed`` accepts (this command's
    own files), whose contents are then replaced as a whole: files of the earlier run that
    this one does not write are gone, and an interrupted swap leaves the old complete folder.

    Parameters
    ----------
    out : str or Path
    overwrite : bool
        Whether a non-empty folder may be replaced.
    what : str
        How the messages name the folder (``"run --out folder"``).
    allowed : callable ``str -> bool``, optional
        The names an overwritten folder may hold (default: any; give it, so that
        ``--overwrite`` on a folder of somebody's other files is refused, not deleted).
    overwrite_option : str or None
        The option that allows overwriting, for the messages.

    Raises
    ------
    OutputPathError
        The folder is a file, non-empty without ``overwrite``, holds foreign files.
    OutputWriteError
        Another command writes it, or the file system refused a write; nothing is left
        behind (the staging folder is removed; ``out`` is as it was).
    """
    out = Path(os.path.realpath(out))  # a link to a folder: the folder is replaced, not it
    lock_folder(out, what=what)
    try:
        check_folder(out, overwrite=overwrite, what=what, allowed=allowed,
                     overwrite_option=overwrite_option)
        with output_errors(out, what=what):
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = _mkdtemp(f".{out.name}.", out.parent, mode_like=out)
            try:
                try:
                    yield tmp
                except OutputWriteError as exc:
                    raise _renamed(exc, tmp, out, out, what) from exc
                check_folder(out, overwrite=overwrite, what=what, allowed=allowed,
                             overwrite_option=overwrite_option)
                with _signals_blocked():
                    _swap_in(tmp, out, overwrite=overwrite, what=what)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    finally:
        unlock_folder(out)
