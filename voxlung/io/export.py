"""Exports for the tools radiotherapy and biomechanics users exchange data with.

* :func:`write_displacement` — a displacement field as an **ITK displacement field** (vector image
  on the reference grid, float64 components x, y, z in mm, LPS) in NIfTI, NRRD or MetaImage. 3D
  Slicer loads it as a grid transform, elastix/transformix and plastimatch read it. Under voxlung's
  convention (DESIGN §2) the field ``u`` maps the reference point ``X`` to ``X + u(X)`` in the
  target phase; ITK's ``DisplacementFieldTransform`` built from the file does exactly that, so
  resampling the *target* image with it gives the target pulled back onto the reference grid.
* :func:`displacement_transform` — the same as an in-memory ``SimpleITK`` transform.
* :func:`write_scalar_map` — E, ``|u|``, error maps, … as float32 NIfTI (or NRRD/MHA) on the
  CT grid.
* :func:`write_vtk` — point data on the voxel centres for ParaView: VTK XML ImageData (``.vti``)
  for axis-aligned grids, StructuredGrid (``.vts``, explicit LPS coordinates) for oblique ones.

VTK files are written with **pyevtk** (small, pure Python + NumPy, MIT licence, writes VTK's XML
binary formats, maintained by the pyscience-projects group) rather than hand-written XML; the full
``vtk`` wheel (a large download) would bring nothing this export needs, and meshio does not write
image data. pyevtk is imported only when a VTK file is written.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io.atomic import staging_dir
from voxlung.io.images import write_image

__all__ = ["write_displacement", "displacement_transform", "write_scalar_map", "write_vtk"]


def _check_u(u, grid: VoxelGrid, name: str) -> np.ndarray:
    u = np.asarray(u)
    if u.shape != grid.shape + (3,):
        raise InputError(f"{name}: displacement has shape {u.shape}, expected "
                         f"{grid.shape + (3,)} (grid shape + components x, y, z in mm)")
    if not np.all(np.isfinite(u)):
        raise InputError(f"{name}: displacement holds NaN/inf; refusing to export it")
    return u


def write_displacement(path: str | Path, u: np.ndarray, grid: VoxelGrid, *,
                       dtype=np.float64) -> Path:
    """Write ``u`` (mm, LPS, ``grid.shape + (3,)``) as an ITK displacement field file.

    Parameters
    ----------
    path : str or Path
        ``.nii.gz`` / ``.nii`` (3D Slicer, elastix), ``.nrrd`` (3D Slicer's native), ``.mha``.
    u : ndarray
        Displacement on the reference grid's voxel centres: reference ``X`` → ``X + u(X)``.
    grid : VoxelGrid
        The reference (fixed) grid.
    dtype : float64 (default) or float32
        ITK's DisplacementFieldTransform needs float64; float32 halves the file for viewing.
    """
    u = _check_u(u, grid, str(path))
    return write_image(path, u.astype(dtype), grid)


def displacement_transform(u: np.ndarray, grid: VoxelGrid) -> sitk.DisplacementFieldTransform:
    """A ``SimpleITK.DisplacementFieldTransform`` with ``TransformPoint(X) = X + u(X)``
    (trilinear between voxel centres)."""
    u = _check_u(u, grid, "displacement")
    img = sitk.GetImageFromArray(np.ascontiguousarray(u, dtype=np.float64), isVector=True)
    grid.apply_to_sitk(img)
    return sitk.DisplacementFieldTransform(img)


def write_scalar_map(path: str | Path, values: np.ndarray, grid: VoxelGrid, *,
                     dtype=np.float32) -> Path:
    """Write a scalar map (E in Pa, ``|u|`` in mm, an error map, …) on the CT grid, float32 by
    default. NaN/inf raise ``InputError`` (mask them explicitly first)."""
    values = np.asarray(values)
    if values.shape != grid.shape:
        raise InputError(f"{path}: scalar map has shape {values.shape}, expected {grid.shape}")
    return write_image(path, values, grid, dtype=dtype)


def write_vtk(path: str | Path, grid: VoxelGrid, fields: Mapping[str, np.ndarray]) -> Path:
    """Write fields on the voxel centres as VTK XML for ParaView (point data).

    Parameters
    ----------
    path : str or Path
        Destination; the ending is set by the grid: ``.vti`` (ImageData) when the direction is
        the identity, ``.vts`` (StructuredGrid with each point's LPS position) otherwise.
    grid : VoxelGrid
    fields : mapping name → array
        Scalars ``grid.shape`` or vectors ``grid.shape + (3,)`` (x, y, z components, LPS); e.g.
        ``{"E_Pa": E, "u_mm": u, "lungs": mask}``. Booleans are written as uint8.

    Returns
    -------
    Path of the written file (with the ending chosen).
    """
    from pyevtk.hl import gridToVTK, imageToVTK  # a core dependency, imported on first use

    if not fields:
        raise InputError(f"{path}: no fields to write")
    data = {}
    for name, arr in fields.items():
        arr = np.asarray(arr)
        if arr.dtype == bool:
            arr = arr.astype(np.uint8)
        if arr.dtype.kind not in "iuf":
            raise InputError(f"{path}: field {name!r} has non-numeric dtype {arr.dtype}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise InputError(f"{path}: field {name!r} holds NaN/inf; refusing to write it")
        if arr.shape == grid.shape:
            data[name] = np.ascontiguousarray(arr.T)  # (x, y, z), Fortran order == ours
        elif arr.shape == grid.shape + (3,):
            data[name] = tuple(np.ascontiguousarray(arr[..., c].T) for c in range(3))
        else:
            raise InputError(f"{path}: field {name!r} has shape {arr.shape}; expected "
                             f"{grid.shape} or {grid.shape + (3,)}")
    path = Path(path)
    oblique = not np.allclose(grid.direction, np.eye(3), atol=1e-9)
    ext = ".vts" if oblique else ".vti"
    name = path.name
    for e in (".vti", ".vts", ".vtk"):
        if name.lower().endswith(e):
            name = name[: -len(e)]
    final = path.with_name(name + ext)
    with staging_dir(final) as tmp:
        base = str(tmp / name)
        if oblique:
            P = grid.voxel_centres()
            xyz = [np.ascontiguousarray(P[..., c].T) for c in range(3)]
            gridToVTK(base, *xyz, pointData=data)
        else:
            imageToVTK(base, origin=tuple(grid.origin.tolist()),
                       spacing=tuple(grid.spacing.tolist()), pointData=data)
    return final
