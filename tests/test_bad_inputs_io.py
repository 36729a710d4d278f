"""Damaged and unusual input files are named errors, never a plausible wrong volume.

Every bad file is made here from a good one (no binary fixtures): truncated NIfTI / MetaImage /
NRRD, NaN and inf voxels in every format, a DICOM series with a missing slice, NaN landmarks.
"""

from __future__ import annotations

import gzip

import numpy as np
import pytest
import SimpleITK as sitk

from voxlung.errors import InputError, TruncatedFileError
from voxlung.grid import VoxelGrid
from voxlung.io import (
    check_finite,
    non_finite_summary,
    read_image,
    read_landmarks,
    write_dicom_series,
    write_image,
)

FORMATS = [".nii.gz", ".nii", ".mha", ".nrrd"]


def _grid():
    return VoxelGrid((10, 12, 14), (0.9, 0.9, 2.5), (-10.0, 4.0, 7.0))


def _volume(g, rng):
    return (rng.normal(size=g.shape) * 300 - 500).astype(np.int16)


def _sitk_write(path, array, g, compress=False):
    img = sitk.GetImageFromArray(array)
    g.apply_to_sitk(img)
    sitk.WriteImage(img, str(path), compress)


# ------------------------------------------------------------------ truncation
@pytest.mark.parametrize("ext", FORMATS)
@pytest.mark.parametrize("cut", ["half", "last_bytes", "last_byte"])
def test_truncated_files_raise_a_named_error(tmp_path, rng, ext, cut):
    """A file cut short (half, its last 8 bytes — the gzip CRC and size —, or one byte) is a
    TruncatedFileError that says so, in every format; ITK alone reads NIfTI as valid with
    zeros and says 'No such file or directory' for MetaImage."""
    g = _grid()
    good = tmp_path / f"good{ext}"
    write_image(good, _volume(g, rng), g)
    raw = good.read_bytes()
    n = {"half": len(raw) // 2, "last_bytes": len(raw) - 8, "last_byte": len(raw) - 1}[cut]
    bad = tmp_path / f"bad{ext}"
    bad.write_bytes(raw[:n])
    with pytest.raises(TruncatedFileError, match="truncated") as info:
        read_image(bad)
    assert str(bad) in str(info.value)
    assert "No such file" not in str(info.value)


@pytest.mark.parametrize("ext", [".mha", ".nrrd", ".nii"])
def test_uncompressed_files_cut_short_say_how_much_is_missing(tmp_path, rng, ext):
    g = _grid()
    p = tmp_path / f"a{ext}"
    write_image(p, _volume(g, rng), g, compress=False)
    p.write_bytes(p.read_bytes()[:-1000])
    with pytest.raises(TruncatedFileError, match=r"truncated.*\b2360 of the 3360 bytes"):
        read_image(p)


def test_plain_nifti_shorter_than_its_header_says(tmp_path, rng):
    """vox_offset + voxels × bytes is checked against the file size."""
    g = _grid()
    p = tmp_path / "a.nii"
    write_image(p, _volume(g, rng), g)
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(TruncatedFileError, match=r"holds \d+ of the 3360 bytes"):
        read_image(p)


def test_gzip_crc_mismatch_is_detected(tmp_path, rng):
    """A flipped byte in the compressed data fails the gzip check (not read as valid)."""
    g = _grid()
    p = tmp_path / "a.nii.gz"
    write_image(p, _volume(g, rng), g)
    data = gzip.decompress(p.read_bytes())
    blob = bytearray(gzip.compress(data))
    blob[-6] ^= 0xFF  # inside the CRC32 trailer
    p.write_bytes(bytes(blob))
    with pytest.raises(TruncatedFileError, match="damaged or truncated"):
        read_image(p)


def test_intact_files_still_read(tmp_path, rng):
    g = _grid()
    a = _volume(g, rng)
    for ext in FORMATS:
        write_image(tmp_path / f"a{ext}", a, g)
        b, _ = read_image(tmp_path / f"a{ext}")
        np.testing.assert_array_equal(a, b)


def test_missing_file_and_mhd_without_its_data_file(tmp_path, rng):
    with pytest.raises(InputError, match="missing.nii.gz: no such file"):
        read_image(tmp_path / "missing.nii.gz")
    g = _grid()
    write_image(tmp_path / "a.mhd", _volume(g, rng), g, compress=False)
    for f in tmp_path.iterdir():
        if f.suffix in (".raw", ".zraw"):
            f.unlink()
    with pytest.raises(InputError, match="does not exist beside it"):
        read_image(tmp_path / "a.mhd")


# ------------------------------------------------------------------ NaN / inf voxels
def _with_non_finite(g, rng):
    a = (rng.normal(size=g.shape) * 300 - 500).astype(np.float32)
    a[2, 3, 4] = np.nan
    a[5, 6, 7] = np.inf
    a[3, 9, 5] = -np.inf
    return a


@pytest.mark.parametrize("ext", FORMATS)
def test_non_finite_voxels_are_refused_alike_in_every_format(tmp_path, rng, ext):
    """NIfTI used to come back with 0 (tissue-like) where the file holds NaN, while MetaImage
    kept NaN: now every format refuses them with count, kinds and index box."""
    g = _grid()
    p = tmp_path / f"a{ext}"
    _sitk_write(p, _with_non_finite(g, rng), g, compress=ext.endswith(".gz"))
    with pytest.raises(InputError, match=r"3 non-finite voxels \(1 NaN, 1 \+inf, 1 -inf\) in "
                       r"the index box z 2\.\.5, y 3\.\.9, x 4\.\.7"):
        read_image(p)


@pytest.mark.parametrize("vector", [False, True], ids=["scalar", "vector"])
def test_non_finite_keep_returns_the_stored_values_in_every_format(tmp_path, rng, vector):
    """With non_finite="keep" every format returns what the file holds (NIfTI's reader alone
    would give 0 there), scalar and vector images, oblique left-handed geometry."""
    from scipy.spatial.transform import Rotation

    d = Rotation.from_euler("xyz", [12, -25, 33], degrees=True).as_matrix()
    d[:, 2] *= -1
    g = VoxelGrid((5, 6, 7), (0.97, 0.97, 2.5), (-120.5, 33.25, -88.0), d)
    a = rng.normal(size=g.shape + ((3,) if vector else ()))
    a[rng.random(a.shape) < 0.05] = np.nan
    a.flat[7], a.flat[9] = np.inf, -np.inf
    got = {}
    for ext in FORMATS:
        img = sitk.GetImageFromArray(a, isVector=vector)
        g.apply_to_sitk(img)
        sitk.WriteImage(img, str(tmp_path / f"a{ext}"))
        got[ext], _ = read_image(tmp_path / f"a{ext}", non_finite="keep")
    for ext in FORMATS:
        np.testing.assert_array_equal(got[ext], a, err_msg=ext)


def test_non_finite_summary_and_check():
    a = np.zeros((4, 5, 6))
    assert non_finite_summary(a) is None
    assert non_finite_summary(a.astype(np.int16)) is None
    a[1, 2, 3] = np.nan
    a[3, 4, 5] = np.inf
    info = non_finite_summary(a)
    assert info == {"voxels": 2, "nan": 1, "posinf": 1, "neginf": 0,
                    "box_zyx": [[1, 2, 3], [3, 4, 5]]}
    v = np.zeros((4, 5, 6, 3))
    v[1, 1, 1, :] = np.nan
    assert non_finite_summary(v)["voxels"] == 1
    with pytest.raises(InputError, match="ct: 2 non-finite voxels"):
        check_finite(a, "ct")
    with pytest.raises(InputError, match="non_finite"):
        read_image("whatever.nii", non_finite="zero")


# ------------------------------------------------------------------ DICOM
def test_dicom_series_with_a_missing_slice_names_the_gap(tmp_path, rng):
    """ITK averaged the spacing (a 5 mm series read as 5.7 mm): refuse and name the gap."""
    g = VoxelGrid((8, 6, 7), (0.9, 0.9, 5.0), (0.0, 0.0, -20.0))
    folder = tmp_path / "ct"
    write_dicom_series(folder, _volume(g, rng), g)
    (folder / "slice0004.dcm").unlink()
    with pytest.raises(InputError, match=r"slice0003\.dcm and slice0005\.dcm are 10\.000 mm "
                       r"apart .* others are 5\.000 mm apart.*about 1 slice\(s\) missing "
                       r"between positions -10\.00 and 0\.00 mm"):
        read_image(folder)


def test_evenly_spaced_dicom_series_still_reads(tmp_path, rng):
    g = VoxelGrid((6, 6, 7), (0.9, 0.9, 2.5), (0.0, 0.0, -20.0))
    write_dicom_series(tmp_path / "ct", _volume(g, rng), g)
    _, g2 = read_image(tmp_path / "ct")
    np.testing.assert_allclose(g2.spacing, g.spacing, rtol=1e-6)


# ------------------------------------------------------------------ landmarks
@pytest.mark.parametrize("name, text", [
    ("a.csv", "label,x_mm,y_mm,z_mm\nA,1,2,3\nB,nan,2,3\n"),
    ("a.fcsv", "# CoordinateSystem = LPS\n# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label"
               "\nn0,1,2,3,0,0,0,1,1,1,0,A\nn1,inf,2,3,0,0,0,1,1,1,0,B\n"),
    ("a.txt", "1 2 3\nnan 2 3\n"),
])
def test_non_finite_landmarks_are_refused_with_file_and_row(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputError, match=rf"{name}.*(row|line) 2.*(nan|inf|NaN)"):
        read_landmarks(p, grid=_grid())


def test_non_finite_markups_json_is_refused(tmp_path):
    p = tmp_path / "a.mrk.json"
    p.write_text('{"markups": [{"type": "Fiducial", "controlPoints": ['
                 '{"position": [1, 2, 3]}, {"position": [1, NaN, 3]}]}]}')
    with pytest.raises(InputError, match=r"a\.mrk\.json.*control point 1.*not finite"):
        read_landmarks(p)
