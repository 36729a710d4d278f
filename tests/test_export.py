"""Exports follow voxlung's conventions: ITK displacement fields map X to X + u(X)."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io import read_image
from voxlung.io.export import (
    displacement_transform,
    write_displacement,
    write_scalar_map,
    write_vtk,
)

ROT = Rotation.from_euler("zyx", [20.0, -10.0, 15.0], degrees=True).as_matrix()


def _grid(oblique=True):
    return VoxelGrid((9, 10, 12), (0.97, 1.1, 2.5), (-40.0, 12.5, 30.0),
                     ROT if oblique else np.eye(3))


def _smooth_u(grid):
    X = grid.voxel_centres()
    return np.stack([2.0 * np.sin(X[..., 1] / 9.0), -1.5 * np.cos(X[..., 2] / 13.0),
                     3.0 + 0.05 * X[..., 0]], axis=-1)


@pytest.mark.parametrize("ext", [".nii.gz", ".nrrd", ".mha"])
def test_itk_displacement_field_maps_X_to_X_plus_u(tmp_path, ext):
    """Read back by SimpleITK as a DisplacementFieldTransform, the file maps every reference
    voxel centre X (oblique, anisotropic grid) to X + u(X), in LPS mm."""
    g = _grid()
    u = _smooth_u(g)
    write_displacement(tmp_path / f"u{ext}", u, g)
    img = sitk.ReadImage(str(tmp_path / f"u{ext}"))
    assert img.GetPixelID() == sitk.sitkVectorFloat64
    T = sitk.DisplacementFieldTransform(img)
    X = g.voxel_centres()
    for k, j, i in [(0, 0, 0), (4, 5, 6), (8, 9, 11), (2, 7, 3)]:
        np.testing.assert_allclose(T.TransformPoint(tuple(X[k, j, i])), X[k, j, i] + u[k, j, i],
                                   atol=1e-9)


def test_resampling_the_target_with_the_field_gives_the_reference():
    """transformix/Slicer convention: target(X + u(X)) resampled on the reference grid is the
    reference image; here target(y) = f(y) analytic, so reference(X) = f(X + u(X))."""
    g = _grid()
    u = _smooth_u(g)
    f = lambda p: np.sin(p[..., 0] / 11.0) + np.cos(p[..., 1] / 7.0) * p[..., 2] / 50.0
    Y = g.voxel_centres() + u
    lo = Y.reshape(-1, 3).min(0) - 3.0
    n = np.ceil((Y.reshape(-1, 3).max(0) + 3.0 - lo) / 0.5).astype(int)
    big = VoxelGrid(tuple(n[::-1]), 0.5, lo)  # target image covering every X + u(X)
    target = sitk.GetImageFromArray(f(big.voxel_centres()).astype(np.float64))
    big.apply_to_sitk(target)
    ref = sitk.GetImageFromArray(np.zeros(g.shape))
    g.apply_to_sitk(ref)
    warped = sitk.GetArrayFromImage(sitk.Resample(target, ref, displacement_transform(u, g),
                                                  sitk.sitkLinear, np.nan))
    expect = f(g.voxel_centres() + u)
    assert np.all(np.isfinite(warped))
    assert np.max(np.abs(warped - expect)) < 0.01  # linear interpolation of a smooth f


def test_scalar_map_is_float32_nifti_on_the_grid(tmp_path, rng):
    g = _grid()
    E = rng.uniform(10, 4000, size=g.shape)
    write_scalar_map(tmp_path / "E.nii.gz", E, g)
    E2, g2 = read_image(tmp_path / "E.nii.gz")
    assert E2.dtype == np.float32 and g2.same_as(g)
    np.testing.assert_allclose(E2, E, rtol=1e-6)
    with pytest.raises(InputError, match="shape"):
        write_scalar_map(tmp_path / "bad.nii.gz", E[0], g)
    with pytest.raises(InputError, match="NaN"):
        write_displacement(tmp_path / "bad.mha", np.full(g.shape + (3,), np.nan), g)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["E.nii.gz"]


# ------------------------------------------------------------------ VTK
def _read_vtk_xml(path):
    """Minimal reader of pyevtk's raw appended VTK XML (UInt64 headers): test-side only."""
    raw = path.read_bytes()
    head, _, tail = raw.partition(b'<AppendedData encoding="raw">')
    start = tail.index(b"_") + 1
    root = ET.fromstring(head.decode() + "</VTKFile>")
    types = {"Float32": np.float32, "Float64": np.float64, "UInt8": np.uint8,
             "Int32": np.int32, "Int64": np.int64}
    arrays = {}
    for da in root.iter("DataArray"):
        off = start + int(da.get("offset"))
        n = int(np.frombuffer(tail[off:off + 8], np.uint64)[0])
        vals = np.frombuffer(tail[off + 8:off + 8 + n], types[da.get("type")])
        nc = int(da.get("NumberOfComponents", "1"))
        arrays[da.get("Name")] = vals.reshape(-1, nc) if nc > 1 else vals
    return root, arrays


def test_vti_holds_geometry_and_values_in_x_fastest_order(tmp_path, rng):
    g = _grid(oblique=False)
    E = rng.uniform(size=g.shape)
    u = _smooth_u(g)
    out = write_vtk(tmp_path / "fields", g, {"E_Pa": E, "u_mm": u, "lungs": E > 0.5})
    assert out.name == "fields.vti"
    root, arrays = _read_vtk_xml(out)
    img = root.find("ImageData")
    assert img.get("WholeExtent").split() == ["0", "11", "0", "9", "0", "8"]
    np.testing.assert_allclose([float(v) for v in img.get("Origin").split()], g.origin)
    np.testing.assert_allclose([float(v) for v in img.get("Spacing").split()], g.spacing)
    np.testing.assert_array_equal(arrays["E_Pa"], E.ravel())  # C order [z, y, x] = x fastest
    np.testing.assert_array_equal(arrays["u_mm"], u.reshape(-1, 3))
    np.testing.assert_array_equal(arrays["lungs"], (E > 0.5).ravel().astype(np.uint8))


def test_oblique_grid_goes_to_structured_grid_with_lps_points(tmp_path):
    g = _grid()
    out = write_vtk(tmp_path / "f.vti", g, {"u": _smooth_u(g)})
    assert out.name == "f.vts" and not (tmp_path / "f.vti").exists()
    root, arrays = _read_vtk_xml(out)
    pts = [a for name, a in arrays.items() if name not in ("u",)]
    P = g.voxel_centres().reshape(-1, 3)
    assert any(a.shape == P.shape and np.allclose(a, P) for a in pts)
    assert re.match(r"0 11 0 9 0 8", root.find("StructuredGrid").get("WholeExtent"))


def test_vtk_refuses_bad_fields_and_writes_nothing(tmp_path):
    g = _grid(oblique=False)
    with pytest.raises(InputError, match="shape"):
        write_vtk(tmp_path / "a", g, {"x": np.zeros((2, 2))})
    with pytest.raises(InputError, match="NaN"):
        write_vtk(tmp_path / "a", g, {"x": np.full(g.shape, np.nan)})
    assert list(tmp_path.iterdir()) == []
