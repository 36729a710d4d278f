"""I/O keeps geometry and values: image formats, DICOM series, labels, HDF5 results, landmarks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from voxlung.errors import InputError
from voxlung.grid import LabelMap, VoxelGrid
from voxlung.io import (
    load_results,
    read_image,
    read_labels,
    read_landmarks,
    save_results,
    write_dicom_series,
    write_image,
    write_labels,
    write_landmarks,
)
from voxlung.io.images import label_sidecar_path

ROT = Rotation.from_euler("xyz", [12.0, -25.0, 33.0], degrees=True).as_matrix()
FORMATS = [".nii.gz", ".nii", ".mha", ".mhd", ".nrrd"]


def _grid(handed: int = 1) -> VoxelGrid:
    """Anisotropic, oblique (orthonormal) and off-origin: what real CTs look like."""
    d = ROT.copy()
    d[:, 2] *= handed
    return VoxelGrid((5, 6, 7), (0.97, 0.97, 2.5), (-120.5, 33.25, -88.0), d)


def _assert_same_grid(a: VoxelGrid, b: VoxelGrid) -> None:
    assert a.shape == b.shape
    np.testing.assert_allclose(a.spacing, b.spacing, rtol=1e-6)
    np.testing.assert_allclose(a.origin, b.origin, atol=1e-4)
    np.testing.assert_allclose(a.direction, b.direction, atol=1e-6)


# ------------------------------------------------------------------ images
@pytest.mark.parametrize("handed", [1, -1], ids=["right-handed", "left-handed"])
@pytest.mark.parametrize("ext", FORMATS)
def test_scalar_and_vector_round_trip_keep_grid_and_values(tmp_path, rng, ext, handed):
    """Every format returns the same lattice (anisotropic, oblique, shifted) and exact values,
    scalar and 3-vector (components as last axis)."""
    g = _grid(handed)
    a = rng.normal(size=g.shape).astype(np.float32) * 500
    u = rng.normal(size=g.shape + (3,))
    write_image(tmp_path / f"a{ext}", a, g)
    write_image(tmp_path / f"u{ext}", u, g)
    a2, ga = read_image(tmp_path / f"a{ext}")
    u2, gu = read_image(tmp_path / f"u{ext}")
    _assert_same_grid(ga, g)
    _assert_same_grid(gu, g)
    assert a2.dtype == np.float32 and u2.shape == g.shape + (3,)
    np.testing.assert_array_equal(a2, a)
    np.testing.assert_array_equal(u2, u)


def test_vector_image_is_what_sitk_sees_as_lps_components(tmp_path):
    """The last axis is (x, y, z): voxel [k, j, i] of component c is the ITK pixel (i, j, k)[c]."""
    g = _grid()
    u = np.zeros(g.shape + (3,))
    u[1, 2, 3] = (1.0, 2.0, 3.0)
    write_image(tmp_path / "u.mha", u, g)
    img = sitk.ReadImage(str(tmp_path / "u.mha"))
    assert img.GetPixel(3, 2, 1) == (1.0, 2.0, 3.0)
    assert img.GetNumberOfComponentsPerPixel() == 3


def test_dicom_series_round_trip_keeps_oblique_geometry_and_hu(tmp_path, rng):
    """A DICOM series folder written by voxlung reads back with the same grid and int16 HU."""
    g = _grid()
    hu = rng.integers(-1024, 2000, size=g.shape).astype(np.float32)
    write_dicom_series(tmp_path / "ct", hu, g)
    assert len(list((tmp_path / "ct").glob("*.dcm"))) == g.shape[0]
    hu2, g2 = read_image(tmp_path / "ct")
    _assert_same_grid(g2, g)
    np.testing.assert_array_equal(hu2, hu)
    one = sitk.ReadImage(str(sorted((tmp_path / "ct").glob("*.dcm"))[0]))
    assert one.GetMetaData("0028|1053").strip() == "1"
    assert one.GetMetaData("0008|0060").strip() == "CT"


def test_dicom_rescale_stores_out_of_range_values(tmp_path):
    """With slope 2 and intercept -1024, values outside int16 of HU/1 still round-trip."""
    g = VoxelGrid((3, 4, 5), (1.0, 1.0, 2.0))
    hu = np.full(g.shape, 40000.0)
    hu[0] = -1024.0
    write_dicom_series(tmp_path / "ct", hu, g, rescale_slope=2.0, rescale_intercept=-1024.0)
    hu2, _ = read_image(tmp_path / "ct")
    np.testing.assert_allclose(hu2, hu)


def test_dicom_refuses_left_handed_and_overflow_and_writes_nothing(tmp_path):
    g = _grid(-1)
    with pytest.raises(InputError, match="left-handed"):
        write_dicom_series(tmp_path / "ct", np.zeros(g.shape), g)
    g = _grid()
    with pytest.raises(InputError, match="int16"):
        write_dicom_series(tmp_path / "ct2", np.full(g.shape, 1e6), g)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_image(tmp_path / "missing.nii.gz")
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"this is not an image")
    with pytest.raises(InputError, match="bad.nii.gz"):
        read_image(bad)
    flat = tmp_path / "flat.nii.gz"
    sitk.WriteImage(sitk.Image(8, 9, sitk.sitkInt16), str(flat))
    with pytest.raises(InputError, match="2D"):
        read_image(flat)
    one = tmp_path / "one.mha"
    sitk.WriteImage(sitk.Image(8, 9, 1, sitk.sitkInt16), str(one))
    with pytest.raises(InputError, match="single slice"):
        read_image(one)
    four = tmp_path / "four.nii"
    sitk.WriteImage(sitk.Image([4, 4, 4, 3], sitk.sitkFloat32), str(four))
    with pytest.raises(InputError, match="4D"):
        read_image(four)
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(InputError, match="no DICOM series"):
        read_image(empty)


def test_write_errors_leave_nothing(tmp_path):
    g = _grid()
    with pytest.raises(InputError, match="shape"):
        write_image(tmp_path / "a.nii.gz", np.zeros((5, 6)), g)
    with pytest.raises(InputError, match="shape"):
        write_image(tmp_path / "a.nii.gz", np.zeros(g.shape + (2,)), g)
    nan = np.zeros(g.shape)
    nan[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        write_image(tmp_path / "a.nii.gz", nan, g)
    with pytest.raises(InputError, match="ending"):
        write_image(tmp_path / "a.png", np.zeros(g.shape), g)
    assert list(tmp_path.iterdir()) == []


def test_labels_round_trip_with_names_sidecar(tmp_path, rng):
    g = _grid()
    arr = rng.integers(0, 4, size=g.shape)
    lm = LabelMap(arr, g, {"lung_left": 1, "lung_right": 2, "tumour": 3})
    write_labels(tmp_path / "labels.nii.gz", lm)
    side = label_sidecar_path(tmp_path / "labels.nii.gz")
    assert side.name == "labels.json"
    assert json.loads(side.read_text(encoding="utf-8"))["names"]["tumour"] == 3
    lm2 = read_labels(tmp_path / "labels.nii.gz")
    assert lm2.names == lm.names
    _assert_same_grid(lm2.grid, g)
    np.testing.assert_array_equal(lm2.array, arr)
    side.unlink()
    with pytest.warns(UserWarning, match="no label sidecar"):
        lm3 = read_labels(tmp_path / "labels.nii.gz")
    assert set(lm3.names) <= {"label_1", "label_2", "label_3"}


# ------------------------------------------------------------------ HDF5
def test_hdf5_round_trip_fields_grid_units_attrs(tmp_path, rng):
    g = _grid()
    u = rng.normal(size=g.shape + (3,))
    E = rng.uniform(10, 4000, size=g.shape)
    mask = E > 500
    scene = {"loads": {"pleural_pa": 100.0}, "effects": ["gravity"]}
    p = save_results(tmp_path / "run.h5", {"u": u, "material": {"E": E, "mask": mask}}, grid=g,
                     attrs={"scene": scene, "note": "phantom", "alpha": 0.5},
                     units={"u": "mm", "material/E": "Pa", "material/mask": "1"})
    r = load_results(p)
    _assert_same_grid(r.grid, g)
    np.testing.assert_array_equal(r.fields["u"], u)
    np.testing.assert_array_equal(r["material/E"], E)
    assert r["material/mask"].dtype == bool
    assert r.units == {"u": "mm", "material/E": "Pa", "material/mask": "1"}
    assert r.attrs["scene"] == scene and r.attrs["note"] == "phantom" and r.attrs["alpha"] == 0.5
    assert "voxlung" in r.attrs["versions"]


def test_hdf5_refuses_nan_and_keeps_the_previous_file(tmp_path):
    g = _grid()
    path = tmp_path / "run.h5"
    save_results(path, {"E": np.ones(g.shape)}, grid=g, units={"E": "Pa"})
    before = path.read_bytes()
    bad = np.ones(g.shape)
    bad[2, 2, 2] = np.inf
    with pytest.raises(InputError, match="NaN/inf"):
        save_results(path, {"E": np.ones(g.shape), "u": bad}, grid=g)
    with pytest.raises(InputError, match="not fields"):
        save_results(path, {"E": np.ones(g.shape)}, grid=g, units={"F": "Pa"})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]
    assert load_results(path).units == {"E": "Pa"}


def test_hdf5_rejects_other_files(tmp_path):
    (tmp_path / "x.h5").write_text("not hdf5", encoding="utf-8")
    with pytest.raises(InputError, match="not an HDF5"):
        load_results(tmp_path / "x.h5")


# ------------------------------------------------------------------ landmarks
@pytest.mark.parametrize("name", ["pts.mrk.json", "pts.fcsv", "pts.csv"])
def test_world_landmark_formats_round_trip(tmp_path, rng, name):
    pts = rng.normal(size=(7, 3)) * 50
    labels = [f"bif-{i}" for i in range(7)]
    write_landmarks(tmp_path / name, pts, labels=labels)
    pts2, labels2 = read_landmarks(tmp_path / name, return_labels=True)
    np.testing.assert_allclose(pts2, pts, rtol=0, atol=1e-9)
    assert labels2 == labels


def test_dirlab_is_one_based_voxel_index(tmp_path):
    """DIR-Lab '1 1 1' is the centre of voxel [0, 0, 0] (the grid origin); 'i j k' is x, y, z."""
    g = _grid()
    (tmp_path / "lm.txt").write_text("1 1 1\n7\t2\t3\n", encoding="utf-8")
    pts = read_landmarks(tmp_path / "lm.txt", grid=g)
    np.testing.assert_allclose(pts[0], g.origin)
    np.testing.assert_allclose(pts[1], g.world_from_index([6, 1, 2]))


def test_dirlab_round_trip_integer_and_fractional(tmp_path, rng):
    g = _grid()
    idx = rng.integers(0, 5, size=(10, 3)).astype(float)
    pts = g.world_from_index(idx)
    write_landmarks(tmp_path / "a.txt", pts, grid=g)
    np.testing.assert_allclose(read_landmarks(tmp_path / "a.txt", grid=g), pts, atol=1e-9)
    frac = g.world_from_index(idx + 0.3)
    write_landmarks(tmp_path / "b.txt", frac, grid=g, integer=False)
    np.testing.assert_allclose(read_landmarks(tmp_path / "b.txt", grid=g), frac, atol=1e-3)


def test_slicer_ras_files_are_converted_to_lps(tmp_path):
    (tmp_path / "r.fcsv").write_text("# Markups fiducial file version = 4.10\n"
                                     "# CoordinateSystem = 0\n"
                                     "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,"
                                     "associatedNodeID\n"
                                     "vtkMRMLMarkupsFiducialNode_0,1,2,3,0,0,0,1,1,1,0,F-1,,\n")
    np.testing.assert_allclose(read_landmarks(tmp_path / "r.fcsv"), [[-1, -2, 3]])
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "RAS",
                        "controlPoints": [{"label": "a", "position": [1, 2, 3]}]}]}
    (tmp_path / "r.mrk.json").write_text(json.dumps(doc), encoding="utf-8")
    np.testing.assert_allclose(read_landmarks(tmp_path / "r.mrk.json"), [[-1, -2, 3]])


def test_mismatched_landmark_files_raise(tmp_path):
    g = _grid()
    (tmp_path / "far.txt").write_text("1 1 1\n500 2 2\n", encoding="utf-8")
    with pytest.raises(InputError, match="outside the image lattice"):
        read_landmarks(tmp_path / "far.txt", grid=g)
    (tmp_path / "bad.txt").write_text("1 1\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"bad.txt:1"):
        read_landmarks(tmp_path / "bad.txt", grid=g)
    write_landmarks(tmp_path / "p.csv", np.zeros((4, 3)))
    with pytest.raises(InputError, match="expected 300"):
        read_landmarks(tmp_path / "p.csv", expected_count=300)
    write_landmarks(tmp_path / "far.csv", [[1e4, 0, 0]])
    with pytest.raises(InputError, match="outside the image grid"):
        read_landmarks(tmp_path / "far.csv", grid=g)
    with pytest.raises(InputError, match="pass the image grid"):
        read_landmarks(tmp_path / "far.txt")
    with pytest.raises(InputError, match="NaN"):
        write_landmarks(tmp_path / "n.csv", [[np.nan, 0, 0]])
    assert not (tmp_path / "n.csv").exists()
