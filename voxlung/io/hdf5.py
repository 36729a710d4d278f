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
"""

from __future__ import annotations

import json
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io.atomic import staging_dir
from voxlung.io.jsonio import to_json

__all__ = ["save_results", "load_results", "Results", "UNSPECIFIED_UNITS", "open_h5",
           "h5_text"]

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

    with staging_dir(path) as tmp:
        with h5py.File(tmp / path.name, "w") as f:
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
