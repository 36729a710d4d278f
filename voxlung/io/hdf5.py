"""Results files: fields with their grid, units and run metadata in one HDF5 file.

Layout of a file written by :func:`save_results`::

    /                       attrs: format="voxlung-results", format_version=1,
                                   user attributes (scalars natively, dicts/lists as JSON text;
                                   the names of JSON-encoded ones are listed in "_json_attrs"),
                                   "versions" (JSON: voxlung, numpy, h5py, SimpleITK, python)
    /grid                   attrs: shape_zyx, spacing_xyz_mm, origin_xyz_mm, direction, frame
                            (exactly :meth:`VoxelGrid.as_dict`)
    /fields/<name>          one dataset per array, attr "units" (e.g. "mm", "Pa", "1")
    /fields/<group>/<name>  nested dicts become groups

Vector fields keep the voxlung layout ``grid.shape + (3,)`` (components x, y, z, LPS).
The file is written to a temporary name and renamed, so a failure leaves nothing behind;
NaN or inf in any field is refused (``InputError``) rather than stored silently.

Every HDF5 file voxlung writes is created with :func:`create_h5`. HDF5 itself never meets a
failed write there: it writes through a Python file object that, once the file system
refuses (a full disk, a quota), keeps the rest of the file in memory, so that the library
can still finish and close the file cleanly; the refusal is raised afterwards as a named
error. (Written directly, a disk that fills up leaves HDF5 with a file it can neither write
nor close, and the process dies in a segmentation fault at exit.) Ctrl-C, SIGTERM and SIGHUP
are held while HDF5 works and delivered between datasets.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io.atomic import deferred_signals, staging_dir, write_error
from voxlung.io.jsonio import to_json

__all__ = ["save_results", "load_results", "Results", "UNSPECIFIED_UNITS", "open_h5",
           "h5_text", "create_h5"]

FORMAT = "voxlung-results"
FORMAT_VERSION = 1
#: the ``units`` attribute of a dataset whose caller gave no units
UNSPECIFIED_UNITS = "unspecified"


@dataclass
class Results:
    """What :func:`load_results` returns.

    Attributes
    ----------
    fields : dict
        Nested dict of arrays (groups → dicts), as saved.
    grid : VoxelGrid
    attrs : dict
        User attributes (JSON ones decoded) plus ``"versions"``.
    units : dict
        ``"group/name"`` → units string for every dataset.
    """

    fields: dict
    grid: VoxelGrid
    attrs: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)

    def __getitem__(self, key: str):
        """``results["a/b"]`` → the array at that path in :attr:`fields`."""
        node = self.fields
        for part in key.strip("/").split("/"):
            node = node[part]
        return node


def _versions() -> dict:
    import SimpleITK as sitk

    from voxlung.version import __version__

    return {"voxlung": __version__, "numpy": np.__version__, "h5py": h5py.__version__,
            "SimpleITK": sitk.Version.VersionString(), "python": platform.python_version()}


def _flatten(fields: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in fields.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise InputError(f"field name {key!r} (under {prefix or '/'}) must be a non-empty "
                             "string without '/'; nest dicts for groups")
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "/"))
            continue
        arr = np.asarray(value)
        if arr.dtype == object or arr.dtype.kind not in "biufc":
            raise InputError(f"field {name!r}: dtype {arr.dtype} is not numeric; store text as "
                             "an attribute")
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
            raise InputError(f"field {name!r}: {bad} NaN/inf values of {arr.size}; refusing to "
                             "write them (a solver or registration went wrong upstream)")
        out[name] = arr
    return out


def _attr_value(name: str, value):
    """Return (stored value, is_json)."""
    if isinstance(value, str | bool | int | float | np.integer | np.floating | np.bool_):
        if isinstance(value, float | np.floating) and not np.isfinite(value):
            raise InputError(f"attribute {name!r} is {value}; refusing to write NaN/inf")
        return value, False
    try:  # a NaN/inf inside is refused by to_json with its location
        return to_json(value, indent=None, what=f"attribute {name!r}"), True
    except TypeError as exc:
        raise InputError(f"attribute {name!r} is not JSON-serialisable ({exc})") from exc




def save_results(path: str | Path, fields: Mapping, *, grid: VoxelGrid,
                 attrs: Mapping | None = None, units: Mapping | None = None,
                 compression: str | None = "gzip") -> Path:
    """Save fields, their grid, units and metadata to an HDF5 results file, atomically.

    Parameters
    ----------
    path : str or Path
        Destination ``.h5`` file (replaced if it exists).
    fields : mapping
        ``name → array`` or ``name → mapping`` (a group). Arrays on the grid are ``[z, y, x]``
        (+ ``(3,)`` for vectors, LPS components); other arrays (landmark tables, histories) are
        allowed too.
    grid : VoxelGrid
        The lattice of the fields; stored as attributes of ``/grid``.
    attrs : mapping, optional
        Run metadata: scalars and strings are stored natively, dicts and lists as JSON text
        (e.g. ``{"scene": {...}, "load": "pleural 100 Pa"}``). ``"versions"`` is added.
    units : mapping, optional
        ``"name"`` or ``"group/name"`` → units string (``"mm"``, ``"Pa"``, ``"kg/m^3"``, ``"1"``).
        A dataset without one gets ``units = "unspecified"``.
    compression : str or None
        h5py compression filter for the datasets.

    Raises
    ------
    InputError
        NaN/inf in a field, a non-numeric field, a bad name, a units key that names no field, or
        attributes that cannot be serialised. Nothing is written then.
    """
    path = Path(path)
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"{path}: grid must be a VoxelGrid, got {type(grid).__name__}")
    flat = _flatten(fields)
    units = dict(units or {})
    unknown = sorted(set(units) - set(flat))
    if unknown:
        raise InputError(f"{path}: units given for {unknown}, which are not fields "
                         f"(fields: {sorted(flat)})")
    user_attrs = dict(attrs or {})
    user_attrs.setdefault("versions", _versions())
    stored_attrs = {}
    json_names = []
    for name, value in user_attrs.items():
        if name in ("format", "format_version", "_json_attrs"):
            raise InputError(f"{path}: attribute name {name!r} is reserved")
        stored, is_json = _attr_value(name, value)
        stored_attrs[name] = stored
        if is_json:
            json_names.append(name)

    with staging_dir(path, what="results file") as tmp:
        with create_h5(tmp / path.name, destination=path, what="results file") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            for name, value in stored_attrs.items():
                f.attrs[name] = value
            f.attrs["_json_attrs"] = json.dumps(json_names)
            g = f.create_group("grid")
            for key, value in grid.as_dict().items():
                g.attrs[key] = np.asarray(value) if isinstance(value, list) else value
            fg = f.create_group("fields")
            for name, arr in flat.items():
                comp = compression if arr.size > 1 else None
                ds = fg.create_dataset(name, data=arr, compression=comp)
                ds.attrs["units"] = str(units.get(name, UNSPECIFIED_UNITS))
                f.check()
    return path


def load_results(path: str | Path) -> Results:
    """Load a file written by :func:`save_results`.

    Returns
    -------
    Results
        ``fields`` (nested dict of arrays), ``grid``, ``attrs`` (JSON decoded), ``units``.

    Raises
    ------
    InputError
        Missing file, not HDF5, or not a voxlung results file.
    """
    path = Path(path)
    with open_h5(path, what="results") as f:
        if f.attrs.get("format") != FORMAT or "grid" not in f or "fields" not in f:
            raise InputError(f"{path}: not a voxlung results file (no format={FORMAT!r} "
                             "attribute or no /grid, /fields)")
        ga = f["grid"].attrs
        grid = VoxelGrid.from_dict({k: (ga[k].tolist() if hasattr(ga[k], "tolist") else ga[k])
                                    for k in ga})
        json_names = set(json.loads(f.attrs.get("_json_attrs", "[]")))
        attrs = {}
        for name, value in f.attrs.items():
            if name in ("format", "format_version", "_json_attrs"):
                continue
            if isinstance(value, bytes):
                value = value.decode()
            attrs[name] = json.loads(value) if name in json_names else _plain(value)
        fields: dict = {}
        units: dict = {}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                node = fields
                parts = name.split("/")
                for p in parts[:-1]:
                    node = node.setdefault(p, {})
                node[parts[-1]] = obj[()]
                u = obj.attrs.get("units", UNSPECIFIED_UNITS)
                units[name] = h5_text(u)

        f["fields"].visititems(visit)
    return Results(fields, grid, attrs, units)


class _Sink(io.RawIOBase):
    """The file object HDF5 writes through (h5py's ``fileobj`` driver).

    Writes go to the file at ``path`` until the file system refuses one; from then on (and
    after an exception of any kind inside a call, a signal included) they go to memory, so
    HDF5 sees only successful writes and can finish and close the file. The first refusal is
    kept in :attr:`error`.
    """

    def __init__(self, path: Path):
        super().__init__()
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        self.path = path
        self.pos = 0
        self.size = 0
        self.error: BaseException | None = None
        self.memory: dict[int, bytes] = {}

    def readable(self):
        return True

    def writable(self):
        return True

    def seekable(self):
        return True

    def seek(self, offset, whence=os.SEEK_SET):
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self.pos, os.SEEK_END: self.size}[whence]
        self.pos = base + offset
        return self.pos

    def tell(self):
        return self.pos

    def write(self, b):
        data = bytes(b)
        if self.error is None:
            try:
                view, at = memoryview(data), self.pos
                while view:
                    n = os.pwrite(self.fd, view, at)
                    view, at = view[n:], at + n
            except BaseException as exc:  # noqa: BLE001 - HDF5 must never see it
                self.error = exc
        if self.error is not None:  # newest last: a later write wins where they overlap
            self.memory.pop(self.pos, None)
            self.memory[self.pos] = data
        self.pos += len(data)
        self.size = max(self.size, self.pos)
        return len(data)

    def readinto(self, buf):
        out = memoryview(buf).cast("B")
        n = len(out)
        got = 0
        try:
            got = len(data := os.pread(self.fd, n, self.pos))
            out[:got] = data
        except BaseException as exc:  # noqa: BLE001 - HDF5 must never see it
            self.error = self.error or exc
        out[got:] = bytes(n - got)
        for at, data in self.memory.items():
            lo, hi = max(at, self.pos), min(at + len(data), self.pos + n)
            if lo < hi:
                out[lo - self.pos:hi - self.pos] = data[lo - at:hi - at]
        n = max(0, min(n, self.size - self.pos))
        self.pos += n
        return n

    def truncate(self, size=None):
        size = self.pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
            except BaseException as exc:  # noqa: BLE001 - HDF5 must never see it
                self.error = exc
        self.size = size
        return size

    def flush(self):
        pass

    def finish(self) -> None:
        """Close the file; a refusal then (a quota or a network file system may report
        only there) becomes :attr:`error` too."""
        if self.fd < 0:
            return
        try:
            os.close(self.fd)
        except OSError as exc:
            self.error = self.error or exc
        self.fd = -1


class _H5Output(h5py.File):
    """An HDF5 file being written by :func:`create_h5`; :meth:`check` raises at once what
    went wrong so far (a refused write, a held signal)."""

    def __init__(self, sink: _Sink, check_signals):
        super().__init__(sink, "w")
        self._voxlung_sink = sink
        self._voxlung_signals = check_signals

    def check(self) -> None:
        """Raise a refusal of the file system or a held signal now (call it between
        datasets: a loop over many frames stops at the first refused one)."""
        self._voxlung_signals()
        if self._voxlung_sink.error is not None:
            raise self._voxlung_sink.error


@contextlib.contextmanager
def create_h5(path: str | Path, *, destination: str | Path | None = None,
              what: str = "HDF5 file") -> Iterator[h5py.File]:
    """Create the HDF5 file ``path`` for writing, safely (see the module docstring).

    Use it as ``with create_h5(tmp / "x.h5", destination=out / "x.h5") as f: ...``; the
    yielded :class:`h5py.File` has a ``check()`` method that raises a refusal met so far
    (call it between datasets). Write into a staging folder
    (:func:`voxlung.io.atomic.staging_dir`): on an error the file is incomplete and must not
    be moved into place.

    Parameters
    ----------
    path : str or Path
        The file to create (replaced).
    destination : str or Path, optional
        What the user asked for, named in the error (default ``path``).
    what : str
        How the error names it.

    Raises
    ------
    OutputWriteError
        The file system refused a write (disk full, quota, permission): raised after HDF5
        closed the file cleanly.
    """
    path = Path(path)
    dest = Path(destination) if destination is not None else path
    with deferred_signals() as check_signals:
        try:
            sink = _Sink(path)
        except OSError as exc:
            raise write_error(exc, dest, what=what) from exc
        try:
            with _H5Output(sink, check_signals) as f:
                yield f
        except BaseException as exc:
            sink.finish()
            if exc is sink.error:
                _raise_refusal(exc, path, dest, what)
            raise
        sink.finish()
        if sink.error is not None:
            _raise_refusal(sink.error, path, dest, what)


def _raise_refusal(err: BaseException, path: Path, dest: Path, what: str):
    """Raise what the sink met: a file system refusal as the named error, else itself."""
    if isinstance(err, OSError) and err.errno is not None:
        if not err.filename:
            err.filename = str(path)
        raise write_error(err, dest, what=what) from err
    raise err


def open_h5(path: str | Path, *, what: str) -> h5py.File:
    """Open an HDF5 file for reading (use it as a context manager).

    Parameters
    ----------
    path : str or Path
    what : str
        The kind of file, for the messages (``"results"``: "no such results file").

    Raises
    ------
    InputError
        ``path`` is not a file, or not an HDF5 file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what} file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not an HDF5 file ({exc})") from exc


def h5_text(value) -> str:
    """A string attribute or element as h5py returns it (``bytes`` or ``str``) as ``str``."""
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    return value
