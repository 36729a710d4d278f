"""Landmark (point set) files: DIR-Lab text, 3D Slicer markups, CSV in mm.

In memory, landmarks are an ``(N, 3)`` float array of **LPS world positions in mm**
(optionally with ``N`` text labels). The file formats:

* **DIR-Lab text** (``.txt``, ``.pts``): one landmark per line, ``i j k`` separated by blanks or
  tabs — the lattice indices along x (column), y (row), z (slice), **1-based**, integers, as in
  the DIR-Lab 4DCT/COPDgene reference sets. They refer to a lattice, so reading and writing
  need the image's :class:`~voxlung.grid.VoxelGrid`: ``world = grid.world_from_index(ijk - 1)``.
  Writing rounds to the nearest voxel centre (an error of at most half a voxel per axis) unless
  ``integer=False`` (fractional indices, a voxlung extension other tools may not read). The
  indices are those of the volume *as voxlung reads it*: if a DIR-Lab volume was converted with
  its slice order reversed, its landmark ``k`` must be reversed too — check with an overlay.
* **3D Slicer markups JSON** (``.mrk.json``): a ``Fiducial`` markup whose control points carry
  ``position`` in mm; written with ``coordinateSystem: "LPS"``; ``"RAS"`` files are converted
  on reading.
* **3D Slicer fiducial CSV** (``.fcsv``): ``# CoordinateSystem = LPS`` header (``RAS`` / ``0``
  and ``LPS`` / ``1`` understood on reading), columns ``id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,
  desc,associatedNodeID``.
* **CSV in mm** (``.csv``): header ``label,x_mm,y_mm,z_mm``, LPS world positions.

A file that does not fit (bad rows, NaN/inf coordinates, a point outside the grid, a count
other than ``expected_count``) raises :class:`~voxlung.errors.InputError` naming the file and line;
writers are atomic.
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io.atomic import write_text_atomic

__all__ = ["read_landmarks", "write_landmarks", "read_dirlab", "write_dirlab",
           "read_markups_json", "write_markups_json", "read_fcsv", "write_fcsv",
           "read_csv_mm", "write_csv_mm", "landmark_format"]

_RAS_FLIP = np.array([-1.0, -1.0, 1.0])
_MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                   "Markups/Resources/Schema/markups-schema-v1.0.3.json#")


def landmark_format(path: str | Path) -> str:
    """``"dirlab"``, ``"mrk.json"``, ``"fcsv"`` or ``"csv"`` from the file ending."""
    name = Path(path).name.lower()
    if name.endswith(".mrk.json") or name.endswith(".json"):
        return "mrk.json"
    if name.endswith(".fcsv"):
        return "fcsv"
    if name.endswith(".csv"):
        return "csv"
    if name.endswith(".txt") or name.endswith(".pts"):
        return "dirlab"
    raise InputError(f"{path}: unknown landmark file ending; use .txt/.pts (DIR-Lab), .mrk.json, "
                     ".fcsv or .csv")


def _check_points(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{name}: landmarks must have shape (N, 3) (LPS mm), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{name}: landmarks hold NaN/inf; refusing to write them")
    return pts


def _check_count(pts: np.ndarray, expected_count: int | None, path) -> None:
    if expected_count is not None and len(pts) != expected_count:
        raise InputError(f"{path}: {len(pts)} landmarks, expected {expected_count} (is it the "
                         "landmark file of this case / phase?)")


def _labels(labels, n: int, name: str) -> list[str]:
    if labels is None:
        return [f"L-{i + 1}" for i in range(n)]
    labels = [str(s) for s in labels]
    if len(labels) != n:
        raise InputError(f"{name}: {len(labels)} labels for {n} landmarks")
    return labels


def _check_row(path, lineno: int, row: int, vals) -> None:
    """Refuse a landmark whose coordinates are not finite (NaN/inf make every statistic NaN
    and the JSON report invalid)."""
    if not all(np.isfinite(v) for v in vals):
        raise InputError(f"{path}:{lineno}: landmark row {row} (line {lineno}) holds a value "
                         f"that is not finite: {[float(v) for v in vals]}; nan/inf are not "
                         "positions — fix or remove that landmark (and its partner)")


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise InputError(f"{path}: no such landmark file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text landmark file ({exc})") from exc


# ------------------------------------------------------------------ DIR-Lab
def read_dirlab(path: str | Path, grid: VoxelGrid, *, expected_count: int | None = None
                ) -> np.ndarray:
    """Read DIR-Lab 1-based voxel indices ``i j k`` and return LPS mm positions ``(N, 3)``.

    Raises ``InputError`` for rows that are not three numbers, or for indices outside
    ``1..n`` of the grid along any axis (a landmark file of another image).
    """
    path = Path(path)
    rows = []
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise InputError(f"{path}:{lineno}: expected three numbers 'i j k', got {line!r}"
                             ) from exc
        if len(vals) != 3:
            raise InputError(f"{path}:{lineno}: expected three numbers 'i j k', got {line!r}")
        _check_row(path, lineno, len(rows) + 1, vals)
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: no landmarks in the file")
    ijk1 = np.array(rows)
    n = np.array(grid.shape[::-1], dtype=float)
    outside = np.any((ijk1 < 0.5) | (ijk1 > n + 0.5), axis=1)
    if np.any(outside):
        first = int(np.argmax(outside))
        raise InputError(f"{path}: {int(outside.sum())} landmarks outside the image lattice "
                         f"1..{n.astype(int).tolist()} (first: row {first + 1}, "
                         f"{ijk1[first].tolist()}); is it the landmark file of this image?")
    pts = grid.world_from_index(ijk1 - 1.0)
    _check_count(pts, expected_count, path)
    return pts


def write_dirlab(path: str | Path, points, grid: VoxelGrid, *, integer: bool = True) -> Path:
    """Write LPS mm positions as DIR-Lab 1-based indices (rounded unless ``integer=False``)."""
    path = Path(path)
    pts = _check_points(points, str(path))
    ijk1 = grid.index_from_world(pts) + 1.0
    n = np.array(grid.shape[::-1], dtype=float)
    if np.any((ijk1 < 0.5) | (ijk1 > n + 0.5)):
        raise InputError(f"{path}: some landmarks lie outside the grid; DIR-Lab indices cannot "
                         "hold them")
    if integer:
        lines = ["\t".join(str(int(v)) for v in row) for row in np.rint(ijk1).astype(int)]
    else:
        lines = ["\t".join(f"{v:.4f}" for v in row) for row in ijk1]
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ Slicer JSON
def write_markups_json(path: str | Path, points, labels=None, *, name: str = "landmarks"
                       ) -> Path:
    """Write a 3D Slicer ``Fiducial`` markups file (``.mrk.json``) in LPS mm."""
    path = Path(path)
    pts = _check_points(points, str(path))
    labs = _labels(labels, len(pts), str(path))
    cps = [{"id": str(i + 1), "label": lab, "description": "", "associatedNodeID": "",
            "position": [float(v) for v in p],
            "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
           for i, (p, lab) in enumerate(zip(pts, labs, strict=True))]
    doc = {"@schema": _MARKUPS_SCHEMA,
           "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "locked": False, "fixedNumberOfControlPoints": False,
                        "labelFormat": "%N-%d", "lastUsedControlPointNumber": len(pts),
                        "name": name, "controlPoints": cps}]}
    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")
    return path


def read_markups_json(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read the control points of every markup in a Slicer ``.mrk.json`` → (LPS mm, labels)."""
    path = Path(path)
    try:
        doc = json.loads(_read_text(path))
        markups = doc["markups"]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a 3D Slicer markups JSON file ({exc})") from exc
    pts, labs = [], []
    for m in markups:
        system = str(m.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise InputError(f"{path}: unknown coordinateSystem {system!r} (LPS or RAS)")
        units = m.get("coordinateUnits", "mm")
        if units != "mm":
            raise InputError(f"{path}: coordinateUnits {units!r}; voxlung expects mm")
        for i, cp in enumerate(m.get("controlPoints", [])):
            try:
                p = np.array(cp["position"], dtype=float)
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"{path}: control point {i} has no valid position") from exc
            if p.shape != (3,):
                raise InputError(f"{path}: control point {i} position is not 3D")
            if not np.all(np.isfinite(p)):
                raise InputError(f"{path}: control point {i} (label "
                                 f"{cp.get('label', '?')!r}) position {p.tolist()} is not "
                                 "finite; fix or remove that landmark")
            pts.append(p * _RAS_FLIP if system == "RAS" else p)
            labs.append(str(cp.get("label", f"L-{len(labs) + 1}")))
    if not pts:
        raise InputError(f"{path}: no control points in the markups file")
    return np.array(pts), labs


# ------------------------------------------------------------------ Slicer fcsv
_FCSV_COLUMNS = "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"


def write_fcsv(path: str | Path, points, labels=None) -> Path:
    """Write a 3D Slicer fiducial CSV (``.fcsv``, version 4.11 layout) in LPS mm."""
    path = Path(path)
    pts = _check_points(points, str(path))
    labs = _labels(labels, len(pts), str(path))
    buf = io.StringIO()
    buf.write("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n")
    buf.write(f"# columns = {_FCSV_COLUMNS}\n")
    w = csv.writer(buf, lineterminator="\n")
    for i, (p, lab) in enumerate(zip(pts, labs, strict=True)):
        w.writerow([f"vtkMRMLMarkupsFiducialNode_{i}", *(repr(float(v)) for v in p),
                    0, 0, 0, 1, 1, 1, 0, lab, "", ""])
    write_text_atomic(path, buf.getvalue())
    return path


def read_fcsv(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read a Slicer ``.fcsv`` → (LPS mm ``(N, 3)``, labels)."""
    path = Path(path)
    text = _read_text(path)
    system, columns = "RAS", _FCSV_COLUMNS.split(",")  # Slicer's default before 4.11 is RAS
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.startswith("#"):
            m = re.match(r"#\s*CoordinateSystem\s*=\s*(\S+)", line)
            if m:
                system = {"0": "RAS", "1": "LPS"}.get(m.group(1), m.group(1).upper())
            m = re.match(r"#\s*columns\s*=\s*(.+)", line)
            if m:
                columns = [c.strip() for c in m.group(1).split(",")]
            continue
        if line.strip():
            rows.append((lineno, next(csv.reader([line]))))
    if system not in ("RAS", "LPS"):
        raise InputError(f"{path}: unknown CoordinateSystem {system!r} (RAS/0 or LPS/1)")
    try:
        ix, iy, iz = (columns.index(c) for c in ("x", "y", "z"))
    except ValueError as exc:
        raise InputError(f"{path}: the columns header has no x, y, z") from exc
    il = columns.index("label") if "label" in columns else None
    pts, labs = [], []
    for lineno, row in rows:
        try:
            p = np.array([float(row[ix]), float(row[iy]), float(row[iz])])
        except (IndexError, ValueError) as exc:
            raise InputError(f"{path}:{lineno}: no numeric x, y, z in {row!r}") from exc
        _check_row(path, lineno, len(pts) + 1, p)
        pts.append(p * _RAS_FLIP if system == "RAS" else p)
        labs.append(row[il] if il is not None and il < len(row) else f"L-{len(labs) + 1}")
    if not pts:
        raise InputError(f"{path}: no landmarks in the file")
    return np.array(pts), labs


# ------------------------------------------------------------------ CSV mm
def write_csv_mm(path: str | Path, points, labels=None) -> Path:
    """Write ``label,x_mm,y_mm,z_mm`` rows (LPS world positions)."""
    path = Path(path)
    pts = _check_points(points, str(path))
    labs = _labels(labels, len(pts), str(path))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["label", "x_mm", "y_mm", "z_mm"])
    for p, lab in zip(pts, labs, strict=True):
        w.writerow([lab, *(repr(float(v)) for v in p)])
    write_text_atomic(path, buf.getvalue())
    return path


def read_csv_mm(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read a CSV with ``x_mm, y_mm, z_mm`` (or ``x, y, z``) columns in LPS mm; ``label``
    optional."""
    path = Path(path)
    reader = csv.reader(io.StringIO(_read_text(path)))
    try:
        header = [h.strip().lower() for h in next(reader)]
    except StopIteration as exc:
        raise InputError(f"{path}: empty CSV") from exc

    def col(*names):
        for n in names:
            if n in header:
                return header.index(n)
        raise InputError(f"{path}: CSV header {header} lacks a column {names[0]!r}")

    ix, iy, iz = col("x_mm", "x"), col("y_mm", "y"), col("z_mm", "z")
    il = header.index("label") if "label" in header else None
    pts, labs = [], []
    for lineno, row in enumerate(reader, start=2):
        if not row or not "".join(row).strip():
            continue
        try:
            p = [float(row[ix]), float(row[iy]), float(row[iz])]
        except (IndexError, ValueError) as exc:
            raise InputError(f"{path}:{lineno}: no numeric x, y, z in {row!r}") from exc
        _check_row(path, lineno, len(pts) + 1, p)
        pts.append(p)
        labs.append(row[il] if il is not None else f"L-{len(labs) + 1}")
    if not pts:
        raise InputError(f"{path}: no landmarks in the file")
    return np.array(pts, dtype=float), labs


# ------------------------------------------------------------------ dispatch
def read_landmarks(path: str | Path, *, grid: VoxelGrid | None = None,
                   expected_count: int | None = None, return_labels: bool = False):
    """Read landmarks from any supported file (format from the ending) as LPS mm ``(N, 3)``.

    Parameters
    ----------
    path : str or Path
    grid : VoxelGrid, optional
        Required for DIR-Lab text (voxel indices). For the other formats, when given, points
        outside the grid's box raise ``InputError`` (a file of another image).
    expected_count : int, optional
        Raise ``InputError`` unless the file holds this many landmarks.
    return_labels : bool
        Also return the list of labels (DIR-Lab files: ``"L-1"``, ...).
    """
    fmt = landmark_format(path)
    if fmt == "dirlab":
        if grid is None:
            raise InputError(f"{path}: DIR-Lab files hold voxel indices; pass the image grid")
        pts = read_dirlab(path, grid, expected_count=expected_count)
        labs = _labels(None, len(pts), str(path))
    else:
        reader = {"mrk.json": read_markups_json, "fcsv": read_fcsv, "csv": read_csv_mm}[fmt]
        pts, labs = reader(path)
        _check_count(pts, expected_count, path)
        if grid is not None:
            idx = grid.index_from_world(pts)
            n = np.array(grid.shape[::-1], dtype=float)
            out = np.any((idx < -0.5) | (idx > n - 0.5), axis=1)
            if np.any(out):
                raise InputError(f"{path}: {int(out.sum())} landmarks lie outside the image "
                                 "grid; is it the landmark file of this image?")
    return (pts, labs) if return_labels else pts


def write_landmarks(path: str | Path, points, *, grid: VoxelGrid | None = None, labels=None,
                    integer: bool = True) -> Path:
    """Write LPS mm landmarks ``(N, 3)``; the format follows the ending (see module doc)."""
    fmt = landmark_format(path)
    if fmt == "dirlab":
        if grid is None:
            raise InputError(f"{path}: DIR-Lab files hold voxel indices; pass the image grid")
        return write_dirlab(path, points, grid, integer=integer)
    writer = {"mrk.json": write_markups_json, "fcsv": write_fcsv, "csv": write_csv_mm}[fmt]
    return writer(path, points, labels)
