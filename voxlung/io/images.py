"""Read and write 3D images with their geometry (SimpleITK underneath).

Conventions (DESIGN §2, :mod:`voxlung.grid`):

* arrays are ``[z, y, x]``; the geometry comes back as a :class:`~voxlung.grid.VoxelGrid`
  (spacing in mm, origin in mm LPS, direction cosines);
* vector images (e.g. displacement fields) are arrays of shape ``grid.shape + (3,)`` whose last
  axis holds the **world (LPS) components (x, y, z)** in mm — the ITK displacement-field
  convention, which 3D Slicer, elastix/transformix and plastimatch read;
* formats: anything SimpleITK reads — NIfTI (``.nii``, ``.nii.gz``), MetaImage (``.mha``,
  ``.mhd``), NRRD (``.nrrd``, ``.nhdr``) — and a DICOM series given as its **folder**.

Label maps (:func:`read_labels`, :func:`write_labels`) keep their names in a JSON sidecar
beside the image: ``lungs.nii.gz`` → ``lungs.json``
(``{"format": "voxlung-labels", "version": 1, "names": {"lung_left": 1, ...}}``).
A sidecar works with every image format and is readable by a person or any tool.

Writers are atomic: files appear complete or not at all.
"""

from __future__ import annotations

import errno
import gzip
import json
import shutil
import time
import warnings
import zlib
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from voxlung.errors import InputError, OutputPathError, OutputWriteError, TruncatedFileError
from voxlung.grid import LabelMap, VoxelGrid
from voxlung.io._integrity import metaimage_diagnosis, nifti_check, nrrd_check
from voxlung.io.atomic import staging_dir, write_text_atomic
from voxlung.io.finite import check_finite

__all__ = ["read_image", "write_image", "write_dicom_series", "read_labels", "write_labels",
           "label_sidecar_path", "check_image_name", "IMAGE_SUFFIXES"]

#: file endings voxlung writes (longest first so ``.nii.gz`` wins over ``.gz``)
IMAGE_SUFFIXES = (".nii.gz", ".nii", ".mha", ".mhd", ".nrrd", ".nhdr")
_HELP_FORMATS = ("voxlung reads NIfTI (.nii, .nii.gz), MetaImage (.mha, .mhd), NRRD (.nrrd, "
                 ".nhdr) and DICOM series (pass the folder)")


def _suffix(path: Path) -> str | None:
    name = path.name.lower()
    for s in IMAGE_SUFFIXES:
        if name.endswith(s):
            return s
    return None


def check_image_name(path: str | Path | None, what: str = "output image") -> None:
    """Refuse an output image name whose ending :func:`write_image` cannot write, before any
    computation (``None``: an output not asked for, accepted).

    Raises
    ------
    OutputPathError
        The name ends in none of :data:`IMAGE_SUFFIXES`.
    """
    if path is not None and _suffix(Path(path)) is None:
        raise OutputPathError(f"{what} {path}: unknown image file ending; use one of "
                              f"{', '.join(IMAGE_SUFFIXES)}")


# --------------------------------------------------------------------------- reading
def _slice_positions(files) -> tuple[np.ndarray, np.ndarray] | None:
    """Position of each slice along the slice normal (mm) and the normal, from
    ImagePositionPatient / ImageOrientationPatient, or None if a file lacks them."""
    reader = sitk.ImageFileReader()
    pos, normal = [], None
    for f in files:
        reader.SetFileName(str(f))
        try:
            reader.ReadImageInformation()
        except RuntimeError:
            return None
        if not (reader.HasMetaDataKey("0020|0032") and reader.HasMetaDataKey("0020|0037")):
            return None
        try:
            p = np.array([float(v) for v in reader.GetMetaData("0020|0032").split("\\")])
            o = np.array([float(v) for v in reader.GetMetaData("0020|0037").split("\\")])
        except ValueError:
            return None
        if p.shape != (3,) or o.shape != (6,):
            return None
        if normal is None:
            normal = np.cross(o[:3], o[3:])
        pos.append(float(p @ normal))
    return np.array(pos), normal


def _check_slice_spacing(folder: Path, files) -> None:
    """Raise InputError if the slices of a series are not evenly spaced (a missing or
    duplicated slice): ITK would silently average the spacing."""
    got = _slice_positions(files)
    if got is None or len(got[0]) < 3:
        return
    s, _ = got
    order = np.argsort(s)
    s = s[order]
    d = np.diff(s)
    step = float(np.median(d))
    tol = max(0.01 * abs(step), 1e-3)
    bad = np.nonzero(np.abs(d - step) > tol)[0]
    if not bad.size:
        return
    names = [Path(files[i]).name for i in order]
    k = int(bad[0])
    gap = float(d[k])
    if step <= tol or gap <= tol:
        what = "two slices at the same position (a duplicated slice?)"
    elif gap > step:
        missing = int(round(gap / step)) - 1
        what = (f"about {missing} slice(s) missing between positions {s[k]:.2f} and "
                f"{s[k + 1]:.2f} mm")
    else:
        what = "slices closer than the others (an extra slice?)"
    raise InputError(
        f"{folder}: the DICOM series is not evenly spaced: slices {names[k]} and "
        f"{names[k + 1]} are {gap:.3f} mm apart along the slice normal where the others are "
        f"{step:.3f} mm apart ({len(bad)} uneven gap(s)); {what}. voxlung does not average the "
        "spacing (volumes would be wrong): restore the missing files or resample the series "
        "onto a regular grid first")


def _read_dicom_folder(folder: Path) -> sitk.Image:
    reader = sitk.ImageSeriesReader()
    try:
        series = reader.GetGDCMSeriesIDs(str(folder))
    except RuntimeError as exc:  # pragma: no cover - GDCM failure on a folder
        raise InputError(f"{folder}: cannot scan the folder for DICOM files ({exc})") from exc
    if not series:
        raise InputError(f"{folder}: folder holds no DICOM series; {_HELP_FORMATS}")
    if len(series) > 1:
        raise InputError(f"{folder}: folder holds {len(series)} DICOM series ({', '.join(series)});"
                         " put each series in its own folder")
    files = reader.GetGDCMSeriesFileNames(str(folder), series[0])
    if len(files) < 2:
        raise InputError(f"{folder}: the DICOM series has a single slice; voxlung needs a 3D "
                         "volume (a series of slices)")
    _check_slice_spacing(folder, files)
    reader.SetFileNames(files)
    try:
        return reader.Execute()
    except RuntimeError as exc:
        raise InputError(f"{folder}: cannot read the DICOM series ({exc})") from exc


def _read_sitk(path: str | Path) -> tuple[sitk.Image, Path, np.ndarray | None]:
    """The image, its path and (NIfTI with float voxels) the raw stored values."""
    path = Path(path)
    if path.is_dir():
        return _read_dicom_folder(path), path, None
    if not path.exists():
        raise InputError(f"{path}: no such file; check the path")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file")
    suffix = _suffix(path)
    raw = None
    if suffix in (".nii", ".nii.gz"):
        checked = nifti_check(path)  # raises TruncatedFileError
        raw = None if checked is None else checked[1]
    elif suffix == ".nrrd":
        nrrd_check(path)
    try:
        return sitk.ReadImage(str(path)), path, raw
    except RuntimeError as exc:
        why = metaimage_diagnosis(path) if suffix in (".mha", ".mhd") else None
        if why is None:
            lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
            why = lines[-1] if lines else "unknown reason"
            if "No such file or directory" in why:  # ITK's errno, misleading here
                why = "SimpleITK cannot parse it: damaged, or cut short?"
            elif any(m in why for m in ("fread got only", "data not read completely",
                                           "but received")):
                raise TruncatedFileError(f"{path}: the file is truncated: its voxel data end "
                                         f"early ({why}); copy the file again") from None
            why = f"cannot read as an image ({why}); {_HELP_FORMATS}"
        if "truncated" in why:
            raise TruncatedFileError(f"{path}: {why}") from None
        raise InputError(f"{path}: {why}") from None


def _restore_non_finite(array: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """Put back the NaN/inf that ITK's NIfTI reader turned into 0 (same voxel order: the
    raw block is ``[components..., z, y, x]``)."""
    bad = ~np.isfinite(raw)
    if not bad.any():
        return array
    r = np.asarray(raw, dtype=np.float64).reshape((-1,) + raw.shape[-3:])
    b = bad.reshape(r.shape)
    out = np.array(array, dtype=np.result_type(array.dtype, np.float32), copy=True)
    if out.ndim == 3:
        out[b[0]] = r[0][b[0]]
    else:
        rv, bv = np.moveaxis(r, 0, -1), np.moveaxis(b, 0, -1)
        out[bv] = rv[bv]
    return out


def _grid_and_array(image: sitk.Image, path: Path) -> tuple[np.ndarray, VoxelGrid]:
    dim = image.GetDimension()
    if dim != 3:
        hint = ("store each phase as its own 3D file" if dim == 4
                else "voxlung needs a 3D volume; for a DICOM series pass the folder, not a slice")
        raise InputError(f"{path}: image is {dim}D (size {image.GetSize()}); {hint}")
    if min(image.GetSize()) < 2:
        raise InputError(f"{path}: image has size {image.GetSize()} (x, y, z): a single slice is "
                         "not a volume; voxlung needs at least 2 voxels along each axis")
    ncomp = image.GetNumberOfComponentsPerPixel()
    if ncomp not in (1, 3):
        raise InputError(f"{path}: {ncomp} components per voxel; voxlung reads scalar images "
                         "and 3-component vector images (displacement fields)")
    try:
        grid = VoxelGrid.from_sitk(image)
    except ValueError as exc:
        raise InputError(f"{path}: unusable geometry ({exc})") from exc
    array = sitk.GetArrayFromImage(image)
    return array, grid


def read_image(path: str | Path, *, non_finite: str = "raise",
               canonical: bool = False) -> tuple[np.ndarray, VoxelGrid]:
    """Read a 3D image file, or a DICOM series folder, with its geometry.

    Parameters
    ----------
    path : str or Path
        An image file (NIfTI, MetaImage, NRRD, anything SimpleITK reads) or a folder holding
        one DICOM series.
    non_finite : {"raise", "keep"}
        What to do with NaN/inf voxels (the same for every format, see
        :mod:`voxlung.io.finite`): ``"raise"`` refuses the image with their count and index
        box; ``"keep"`` returns them as stored (also from NIfTI, whose reader would turn them
        into 0).
    canonical : bool
        Return the voxels on the image's canonical lattice
        (:meth:`~voxlung.grid.VoxelGrid.canonical`: the array axes permuted and flipped, no
        resampling, so that the direction is the identity for any axis-aligned image; vector
        components stay world ``(x, y, z)``) instead of in the order the file stores them.
        Two images of one lattice stored in different axis orders then come back on one
        grid.

    Returns
    -------
    array : ndarray
        ``[z, y, x]`` voxel values in the file's pixel type (DICOM: rescaled to HU, int16 when
        the rescale is integral). A vector image comes back as shape ``grid.shape + (3,)`` with
        world (LPS) components ``(x, y, z)`` as the last axis (mm for a displacement field).
    grid : VoxelGrid
        Spacing (mm), origin (mm, LPS) and direction of the lattice (the canonical lattice
        with ``canonical=True``).

    Raises
    ------
    InputError
        Missing or unreadable file, a 2D / 4D image or a single slice, a pixel with a number of
        components other than 1 or 3, a folder without exactly one DICOM series, a DICOM
        series whose slices are not evenly spaced (a missing slice), or non-finite voxels
        (with ``non_finite="raise"``).
    TruncatedFileError
        A file cut short: a gzip stream without its end or with a wrong CRC, or fewer voxel
        bytes than the header promises (NIfTI, MetaImage, NRRD).
    """
    if non_finite not in ("raise", "keep"):
        raise InputError(f"non_finite must be 'raise' or 'keep', got {non_finite!r}")
    image, path, raw = _read_sitk(path)
    array, grid = _grid_and_array(image, path)
    if raw is not None:
        array = _restore_non_finite(array, raw)
    if non_finite == "raise":
        check_finite(array, str(path))
    if canonical:
        order = grid.canonical()
        return order.apply(array), order.grid
    return array, grid


# --------------------------------------------------------------------------- writing
def _check_field(array: np.ndarray, grid: VoxelGrid, name: str) -> bool:
    """Return True if ``array`` is a vector field on ``grid``; raise InputError if it is neither
    a scalar nor a vector image of this grid, or holds NaN/inf."""
    shape = np.shape(array)
    if shape == grid.shape:
        vector = False
    elif shape == grid.shape + (3,):
        vector = True
    else:
        raise InputError(f"{name}: array shape {shape} fits neither a scalar image {grid.shape} "
                         f"nor a vector image {grid.shape + (3,)} of the grid; arrays are "
                         "[z, y, x] (+ components x, y, z as last axis)")
    arr = np.asarray(array)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise InputError(f"{name}: {bad} NaN/inf values; refusing to write them (fix the field or "
                         "replace them explicitly first)")
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{name}: dtype {arr.dtype} is not a numeric image type")
    return vector


def _to_sitk(array: np.ndarray, grid: VoxelGrid, vector: bool) -> sitk.Image:
    arr = np.asarray(array)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    image = sitk.GetImageFromArray(np.ascontiguousarray(arr), isVector=vector)
    grid.apply_to_sitk(image)
    return image


def write_image(path: str | Path, array: np.ndarray, grid: VoxelGrid, *, dtype=None,
                compress: bool = True) -> Path:
    """Write a scalar or vector image with its geometry, atomically.

    Parameters
    ----------
    path : str or Path
        Destination; the format follows the ending (``.nii.gz``, ``.nii``, ``.mha``, ``.mhd``,
        ``.nrrd``, ``.nhdr``). For a DICOM series use :func:`write_dicom_series`.
    array : ndarray, shape ``grid.shape`` or ``grid.shape + (3,)``
        ``[z, y, x]`` values. A last axis of 3 makes a vector image whose components are world
        (LPS) ``(x, y, z)``; holding displacements in mm, it *is* an ITK displacement field
        (see :func:`voxlung.io.export.write_displacement`). Booleans are written as uint8.
    grid : VoxelGrid
        Geometry of the lattice.
    dtype : numpy dtype, optional
        Cast to this type before writing (e.g. ``np.float32`` to halve the file).
    compress : bool
        Compress the pixel data where the format allows it.

    Returns
    -------
    Path of the written image.

    Raises
    ------
    InputError
        Wrong shape, non-numeric dtype, NaN/inf values, or an unknown file ending.
    """
    path = Path(path)
    if _suffix(path) is None:
        raise InputError(f"{path}: unknown image file ending; use one of "
                         f"{', '.join(IMAGE_SUFFIXES)}")
    vector = _check_field(array, grid, str(path))
    arr = np.asarray(array) if dtype is None else np.asarray(array).astype(dtype)
    if dtype is not None and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: values overflow dtype {np.dtype(dtype)}")
    image = _to_sitk(arr, grid, vector)
    with staging_dir(path, what="image") as tmp:
        try:
            sitk.WriteImage(image, str(tmp / path.name), compress)
        except RuntimeError as exc:
            raise _refused(path, tmp / path.name, " ".join(str(exc).split())) from exc
        problem = _written_incomplete(tmp / path.name, arr.nbytes)
        if problem:  # ITK's NIfTI writer reports a full disk on stderr only, and goes on
            raise _refused(path, tmp / path.name, problem)
    return path


def _refused(path: Path, written: Path, detail: str) -> OutputWriteError:
    """The error for an image ITK could not write: a full file system (the usual cause)
    named as such, anything else as it came."""
    try:
        free = shutil.disk_usage(written.parent).free
    except OSError:  # pragma: no cover
        free = None
    if free is not None and free < (1 << 20):
        err = OutputWriteError(f"cannot write image {path}: the file system is full "
                               f"({free / 1e6:.1f} MB free; {detail}); free some space or "
                               "choose another location; nothing partial was kept",
                               errno=errno.ENOSPC, filename=written)
        err.detail = f"No space left on device; {detail}"
    else:
        err = OutputWriteError(f"cannot write image {path}: the written file is incomplete "
                               f"({detail}); check the location; nothing partial was kept",
                               errno=errno.EIO, filename=written)
        err.detail = f"the written file is incomplete: {detail}"
    return err


def _written_incomplete(path: Path, data_bytes: int) -> str | None:
    """What is wrong with an image file just written (None: complete): its data shorter
    than the array's, a gzip stream cut short, a truncated MetaImage or NRRD."""
    name = path.name.lower()
    try:
        if name.endswith(".nii.gz"):
            size = 0
            with gzip.open(path, "rb") as f:  # read to the end: length and CRC checked
                while b := f.read(1 << 22):
                    size += len(b)
            return None if size >= data_bytes else (
                f"its gzip stream holds {size} of at least {data_bytes} bytes")
        if name.endswith(".nii"):
            size = path.stat().st_size
            return None if size >= data_bytes else (
                f"the file holds {size} of at least {data_bytes} bytes")
        if name.endswith((".mha", ".mhd")):  # ITK's MetaImage reader refuses a short file
            sitk.ReadImage(str(path))
        if name.endswith(".nrrd"):
            nrrd_check(path)
    except (EOFError, gzip.BadGzipFile, zlib.error, TruncatedFileError, RuntimeError) as exc:
        return " ".join(str(exc).split())[:300]
    return None


# --------------------------------------------------------------------------- DICOM
_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"


def _uid(root: str, *parts: int) -> str:
    return ".".join([root, *(str(p) for p in parts)])[:64]


def _ds(x: float) -> str:
    """A DICOM decimal string (at most 16 characters)."""
    for digits in range(10, 0, -1):
        s = f"{x:.{digits}g}"
        if len(s) <= 16:
            return s
    return f"{x:.0f}"[:16]  # pragma: no cover


def write_dicom_series(folder: str | Path, array: np.ndarray, grid: VoxelGrid, *,
                       patient_name: str = "VOXLUNG^PHANTOM", patient_id: str = "VOXLUNG",
                       series_description: str = "voxlung", rescale_intercept: float = 0.0,
                       rescale_slope: float = 1.0) -> Path:
    """Write a CT volume in HU as a DICOM series (one file per slice) that keeps its geometry.

    Each slice ``k`` carries ImagePositionPatient = world position of voxel ``(0, 0, k)``,
    ImageOrientationPatient = the first two direction columns (row and column directions),
    PixelSpacing = ``(sy, sx)``, SliceThickness and SpacingBetweenSlices = ``sz``, and the
    pixels as int16 stored values with RescaleSlope / RescaleIntercept so that
    ``HU = stored * slope + intercept``. :func:`read_image` on the folder returns the same grid
    and the HU values rounded to the stored precision.

    Parameters
    ----------
    folder : str or Path
        Destination folder (created; must not already hold ``.dcm`` files).
    array : ndarray, shape ``grid.shape``
        HU values ``[z, y, x]``.
    grid : VoxelGrid
        Geometry. Its direction must be right-handed (det = +1): DICOM takes the slice normal
        as row × column direction.
    rescale_intercept, rescale_slope : float
        Stored-value mapping; the default (0, 1) stores integral HU.

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, values that do not fit int16 after rescaling, a left-handed
        direction, or a folder that already holds DICOM files.
    """
    folder = Path(folder)
    if _check_field(array, grid, str(folder)):
        raise InputError(f"{folder}: DICOM CT series hold scalar images, got a vector field")
    if np.linalg.det(grid.direction) < 0:
        raise InputError(f"{folder}: the grid's direction is left-handed (det = -1); DICOM takes "
                         "the slice axis as row x column direction. Flip the z axis first "
                         "(array[::-1] with the matching grid) or write NIfTI/NRRD instead")
    if rescale_slope <= 0:
        raise InputError(f"{folder}: rescale_slope must be positive, got {rescale_slope}")
    stored = np.rint((np.asarray(array, dtype=np.float64) - rescale_intercept) / rescale_slope)
    info = np.iinfo(np.int16)
    if stored.min() < info.min or stored.max() > info.max:
        raise InputError(f"{folder}: values {float(np.min(array))}..{float(np.max(array))} HU do "
                         "not fit int16 stored values; choose rescale_slope/rescale_intercept")
    hu_q = (stored * rescale_slope + rescale_intercept).astype(np.float32)
    if folder.exists() and any(folder.glob("*.dcm")):
        raise InputError(f"{folder}: folder already holds .dcm files; write into an empty folder")

    stamp = int(time.time() * 1000) % 10**12
    root = "1.2.826.0.1.3680043.10.1472"  # voxlung-generated UIDs
    study_uid = _uid(root, 1, stamp)
    series_uid = _uid(root, 2, stamp)
    frame_uid = _uid(root, 3, stamp)
    d = grid.direction
    iop = "\\".join(_ds(v) for v in (*d[:, 0], *d[:, 1]))
    sx, sy, sz = grid.spacing
    date, tod = time.strftime("%Y%m%d"), time.strftime("%H%M%S")
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    nz = grid.shape[0]
    # folder may be new: stage inside the parent, then move the whole folder into place
    parent = folder.parent
    parent.mkdir(parents=True, exist_ok=True)
    with staging_dir(parent / (folder.name + ".dicomstage"), what="DICOM series") as tmp:
        out = tmp / "series"
        out.mkdir()
        for k in range(nz):
            # GDCM applies the rescale tags when it converts float pixels to int16 stored values
            sl = sitk.GetImageFromArray(hu_q[k])
            sl.SetSpacing((float(sx), float(sy)))
            pos = grid.world_from_index([0.0, 0.0, float(k)])
            tags = {
                "0008|0008": "DERIVED\\SECONDARY\\AXIAL",
                "0008|0016": _CT_IMAGE_STORAGE,
                "0008|0018": _uid(root, 4, stamp, k + 1),
                "0008|0020": date, "0008|0030": tod, "0008|0021": date, "0008|0031": tod,
                "0008|0060": "CT",
                "0008|103e": series_description,
                "0010|0010": patient_name, "0010|0020": patient_id,
                "0018|0050": _ds(sz), "0018|0088": _ds(sz),
                "0020|000d": study_uid, "0020|000e": series_uid, "0020|0052": frame_uid,
                "0020|0011": "1", "0020|0013": str(k + 1),
                "0020|0032": "\\".join(_ds(v) for v in pos),
                "0020|0037": iop,
                "0020|1041": _ds(float(pos @ np.cross(d[:, 0], d[:, 1]))),
                "0028|0030": f"{_ds(sy)}\\{_ds(sx)}",
                "0028|0100": "16", "0028|0101": "16", "0028|0102": "15", "0028|0103": "1",
                "0028|1052": _ds(rescale_intercept), "0028|1053": _ds(rescale_slope),
                "0028|1054": "HU",
            }
            for key, value in tags.items():
                sl.SetMetaData(key, value)
            writer.SetFileName(str(out / f"slice{k + 1:04d}.dcm"))
            try:
                writer.Execute(sl)
            except RuntimeError as exc:  # pragma: no cover - GDCM failure
                raise _refused(folder, out, f"slice {k}: {' '.join(str(exc).split())}"
                               ) from exc
        folder.mkdir(parents=True, exist_ok=True)
        from voxlung.io.atomic import staged_files

        names = sorted(f.name for f in out.iterdir())
        with staged_files([folder / n for n in names], what="DICOM series") as st:
            for n in names:
                (out / n).replace(st[folder / n])
        out.rmdir()
    return folder


# --------------------------------------------------------------------------- labels
def label_sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar that holds a label image's names: image ending replaced by ``.json``."""
    path = Path(path)
    suf = _suffix(path)
    stem = path.name[: -len(suf)] if suf else path.stem
    return path.with_name(stem + ".json")


def write_labels(path: str | Path, labels: LabelMap) -> Path:
    """Write a :class:`LabelMap` as an integer image plus its JSON names sidecar.

    The image is uint8 when every value fits, else int16/int32; the sidecar
    (:func:`label_sidecar_path`) holds ``{"format": "voxlung-labels", "version": 1,
    "names": {name: value}}``. Both files appear together or not at all
    (:func:`voxlung.io.atomic.staged_files`).
    """
    path = Path(path)
    if not isinstance(labels, LabelMap):
        raise InputError(f"{path}: write_labels takes a LabelMap (array, grid and names), got "
                         f"{type(labels).__name__}; for a plain array use write_image")
    arr = np.asarray(labels.array)
    lo, hi = (int(arr.min()), int(arr.max())) if arr.size else (0, 0)
    for dt in (np.uint8, np.int16, np.int32):
        if np.iinfo(dt).min <= lo and hi <= np.iinfo(dt).max:
            break
    for name, value in labels.names.items():
        if not isinstance(name, str) or not isinstance(value, int | np.integer):
            raise InputError(f"{path}: label names must map str -> int, got {name!r}: {value!r}")
    doc = {"format": "voxlung-labels", "version": 1,
           "names": {str(k): int(v) for k, v in labels.names.items()}}
    from voxlung.io.atomic import staged_files

    side = label_sidecar_path(path)
    with staged_files([path, side], what="label map") as st:  # both, or neither
        write_image(st[path], arr.astype(dt), labels.grid)
        write_text_atomic(st[side], json.dumps(doc, indent=2) + "\n")
    return path


def read_labels(path: str | Path) -> LabelMap:
    """Read a label image and its names sidecar into a :class:`LabelMap`.

    Without a sidecar (e.g. a label map made by another tool) every non-zero value ``v`` is
    named ``"label_v"`` and a warning says so.

    Raises
    ------
    InputError
        Unreadable image, a vector or non-integer image, or a malformed sidecar.
    """
    array, grid = read_image(path)
    path = Path(path)
    if array.ndim != 3:
        raise InputError(f"{path}: a label map must be a scalar image, got a vector image")
    if array.dtype.kind == "f":
        if not np.all(array == np.round(array)):
            raise InputError(f"{path}: label image holds non-integer values; is it a label map?")
        array = array.astype(np.int32)
    side = label_sidecar_path(path)
    if side.is_file():
        try:
            doc = json.loads(side.read_text(encoding="utf-8"))
            names = {str(k): int(v) for k, v in doc["names"].items()}
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise InputError(f"{side}: malformed label sidecar ({exc}); expected "
                             '{"names": {"lung_left": 1, ...}}') from exc
    else:
        values = [int(v) for v in np.unique(array) if v != 0]
        names = {f"label_{v}": v for v in values}
        warnings.warn(f"{path}: no label sidecar {side.name}; naming values label_N",
                      stacklevel=2)
    return LabelMap(array, grid, names)
