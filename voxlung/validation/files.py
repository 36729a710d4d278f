"""The validation files: HDF5, CSV and markdown written together (all or none, a full disk
included: :func:`voxlung.io.atomic.staged_files`, :func:`voxlung.io.hdf5.create_h5`), and
the HDF5 read back."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.io.atomic import staged_files
from voxlung.io.hdf5 import create_h5, h5_text, open_h5
from voxlung.io.jsonio import to_json
from voxlung.io.outputs import check_output_file
from voxlung.validation.compare import Comparison
from voxlung.validation.tables import STAT_COLUMNS, TABLES, ErrorStats, ValidationTable

__all__ = ["write_validation", "read_validation", "FORMAT", "FORMAT_VERSION"]

#: the ``format`` attribute of a validation file, and its version
FORMAT = "voxlung-validation"
FORMAT_VERSION = 1


def _output_names(stem: str, comparisons) -> list[str]:
    names = [f"{stem}.h5", f"{stem}.md"] + [f"{stem}_{t}.csv" for t in TABLES]
    if comparisons:
        names.append(f"{stem}_contrasts.csv")
    return names


def write_validation(table: ValidationTable, folder: str | Path, *, stem: str = "validation",
                     comparisons: Sequence[Comparison] = (), overwrite: bool = True
                     ) -> dict[str, Path]:
    """Write the tables as HDF5, CSV and markdown into ``folder``, all or nothing.

    Files: ``<stem>.h5`` (see :func:`read_validation`: one dataset per table under
    ``/tables``, per-landmark errors under ``/errors``, attributes for units, splits, grid and
    notes), ``<stem>_<table>.csv`` per table (tidy long format, mm), ``<stem>_contrasts.csv``
    (with ``comparisons``) and ``<stem>.md`` (:meth:`ValidationTable.to_markdown` followed by
    each comparison's markdown).

    Parameters
    ----------
    table : ValidationTable
    folder : str or Path
        Created if needed; may hold other files (a report folder).
    stem : str
        File name stem.
    comparisons : sequence of Comparison
    overwrite : bool
        Whether existing files of these names may be replaced.

    Returns
    -------
    dict
        ``"h5"``, ``"md"``, ``"csv_<table>"`` (and ``"csv_contrasts"``) → path.

    Raises
    ------
    OutputPathError
        The folder cannot be written or a file exists without ``overwrite`` (checked first).
    InputError
        A bad stem or a non-finite number in the notes; nothing is written then.
    """
    if not isinstance(table, ValidationTable):
        raise InputError(f"table must be a ValidationTable, got {type(table).__name__}")
    if not isinstance(stem, str) or not stem or "/" in stem or stem.startswith("."):
        raise InputError(f"stem {stem!r} must be a plain file name stem")
    comparisons = tuple(comparisons)
    for c in comparisons:
        if not isinstance(c, Comparison):
            raise InputError(f"comparisons must be Comparison objects, got {type(c).__name__}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        from voxlung.errors import OutputPathError

        raise OutputPathError(f"validation folder {folder} is a file; give a folder name")
    names = _output_names(stem, comparisons)
    for nm in names:
        check_output_file(folder / nm, what="validation output", overwrite=overwrite)
    # everything that can fail on content is prepared before the first byte is written
    md = table.to_markdown()
    for c in comparisons:
        md += "\n" + c.to_markdown()
    csvs = table.csv_tables()
    attrs_json = {"splits": to_json(table.splits, indent=None, what="validation splits"),
                  "grid": to_json(table.grid, indent=None, what="validation grid"),
                  "notes": to_json(table.notes, indent=None, what="validation notes"),
                  "comparisons": to_json([c.as_dict() for c in comparisons], indent=None,
                                         what="validation comparisons")}
    paths = {"h5": folder / f"{stem}.h5", "md": folder / f"{stem}.md"}
    for t in csvs:
        paths[f"csv_{t}"] = folder / f"{stem}_{t}.csv"
    if comparisons:
        paths["csv_contrasts"] = folder / f"{stem}_contrasts.csv"
    with staged_files(paths.values(), what="validation output") as st:
        _write_h5(st[paths["h5"]], table, attrs_json, destination=paths["h5"])
        st[paths["md"]].write_text(md, encoding="utf-8")
        for t, text in csvs.items():
            st[paths[f"csv_{t}"]].write_text(text, encoding="utf-8")
        if comparisons:
            text = "".join(c.csv_text() if i == 0 else c.csv_text().split("\n", 1)[1]
                           for i, c in enumerate(comparisons))
            st[paths["csv_contrasts"]].write_text(text, encoding="utf-8")
    return paths


def _table_dtype():
    import h5py

    s = h5py.string_dtype("utf-8")
    return np.dtype([("field", s), ("lung", s), ("group", s), ("n", np.int64)]
                    + [(c, np.float64) for c in STAT_COLUMNS])


def _write_h5(path: Path, table: ValidationTable, attrs_json: dict, *,
              destination: Path | None = None) -> None:
    import h5py

    from voxlung.version import __version__

    dt = _table_dtype()
    with create_h5(path, destination=destination, what="validation file") as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["voxlung"] = __version__
        f.attrs["units"] = "mm"
        f.attrs["n_layers"] = table.n_layers
        f.attrs["fields"] = json.dumps(list(table.fields))
        for k, v in attrs_json.items():
            f.attrs[k] = v
        g = f.create_group("tables")
        for t in TABLES:
            arr = np.zeros(len(table.rows[t]), dtype=dt)
            for i, (fn, lung, grp, s) in enumerate(table.rows[t]):
                arr[i]["field"] = fn
                arr[i]["lung"] = lung
                arr[i]["group"] = grp
                arr[i]["n"] = s.n
                for c in STAT_COLUMNS:
                    arr[i][c] = s.get(c)
            ds = g.create_dataset(t, data=arr)
            ds.attrs["units"] = json.dumps({"n": "1", **{c: "mm" for c in STAT_COLUMNS}})
            ds.attrs["empty_groups"] = "rows with n = 0 hold NaN statistics"
        lm = f.create_group("landmarks")
        for name, arr in (("reference_mm", table.reference_mm), ("target_mm", table.target_mm)):
            ds = lm.create_dataset(name, data=arr)
            ds.attrs["units"] = "mm"
            ds.attrs["frame"] = "LPS"
        sdt = h5py.string_dtype("utf-8")
        lm.create_dataset("lung", data=np.array(list(table.lung_of), dtype=object), dtype=sdt)
        lm.create_dataset("region", data=np.array(list(table.region_of), dtype=object),
                          dtype=sdt)
        lm.create_dataset("layer", data=table.layer_of)
        eg = f.create_group("errors")
        for i, (name, e) in enumerate(table.errors.items()):
            ds = eg.create_dataset(f"{i:03d}", data=e)
            ds.attrs["field"] = name
            ds.attrs["units"] = "mm"
            ds.attrs["components"] = "LR (x), AP (y), SI (z): X + u(X) - target"


def read_validation(path: str | Path) -> ValidationTable:
    """Read a ``<stem>.h5`` written by :func:`write_validation` back into a table.

    Raises
    ------
    InputError
        Missing file, not HDF5, or not a voxlung validation file.
    """
    path = Path(path)
    with open_h5(path, what="validation") as f:
        if f.attrs.get("format") != FORMAT:
            raise InputError(f"{path}: not a voxlung validation file (format attribute "
                             f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
        fields = tuple(json.loads(f.attrs["fields"]))
        splits = json.loads(f.attrs["splits"])
        grid = json.loads(f.attrs["grid"])
        notes = json.loads(f.attrs["notes"])
        n_layers = int(f.attrs["n_layers"])
        rows = {}
        for t in TABLES:
            arr = f["tables"][t][()]
            rows[t] = []
            for r in arr:
                n = int(r["n"])
                vals = None if n == 0 else {c: float(r[c]) for c in STAT_COLUMNS}
                rows[t].append((h5_text(r["field"]), h5_text(r["lung"]), h5_text(r["group"]),
                                ErrorStats(n, vals)))
        X = f["landmarks/reference_mm"][()]
        Y = f["landmarks/target_mm"][()]
        lung_of = np.array([h5_text(s) for s in f["landmarks/lung"][()]], dtype=str)
        region_of = np.array([h5_text(s) for s in f["landmarks/region"][()]], dtype=str)
        layer_of = f["landmarks/layer"][()].astype(np.int64)
        errors = {}
        for key in sorted(f["errors"]):
            ds = f["errors"][key]
            name = ds.attrs["field"]
            errors[h5_text(name)] = ds[()]
    return ValidationTable(fields=fields, reference_mm=X, target_mm=Y, errors=errors,
                           lung_of=lung_of, region_of=region_of, layer_of=layer_of,
                           n_layers=n_layers, splits=splits, rows=rows, grid=grid, notes=notes)

