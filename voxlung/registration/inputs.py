"""What :func:`voxlung.register` checks before any work: images and their grids, the mask,
landmarks and the intensity convention; and the map of both images to a common scale."""

from __future__ import annotations

import warnings

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.io.finite import check_finite

__all__ = ["as_image", "check_mask", "check_landmarks", "check_landmark_pair",
           "intensity_convention", "check_conventions", "normalize_intensities"]


def as_image(image, grid: VoxelGrid | None, name: str) -> tuple[np.ndarray, VoxelGrid]:
    """``(array, grid)`` from an array (+ ``grid``), an ``(array, VoxelGrid)`` tuple or a
    SimpleITK image: a numeric 3D image ``[z, y, x]``, at least 2 voxels per axis, finite,
    not constant (else :class:`~voxlung.errors.InputError`); unit spacing without a grid."""
    if isinstance(image, tuple) and len(image) == 2 and isinstance(image[1], VoxelGrid):
        arr, g = image
    elif hasattr(image, "GetSize") and hasattr(image, "GetSpacing"):
        import SimpleITK as sitk

        g = VoxelGrid.from_sitk(image)
        arr = sitk.GetArrayFromImage(image)
    else:
        arr, g = image, grid
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise InputError(f"{name} must be a 3D scalar image [z, y, x], got shape {arr.shape}")
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{name}: dtype {arr.dtype} is not numeric")
    if g is None:
        g = VoxelGrid(arr.shape, 1.0)
    try:
        g.check_array(arr, name)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if min(arr.shape) < 2:
        raise InputError(f"{name}: every axis needs at least 2 voxels, got shape {arr.shape}")
    check_finite(arr, f"{name} image")
    lo, hi = float(arr.min()), float(arr.max())
    if not hi > lo:
        raise InputError(f"{name} image is constant (every voxel = {lo:g}): it carries no "
                         "information to register; check the file (an empty or failed export?)")
    return arr, g


def _percentiles(a: np.ndarray) -> tuple[float, float]:
    sample = np.asarray(a).ravel()[:: max(1, np.size(a) // 200000)]
    lo, hi = np.percentile(sample, [1, 99])
    return float(lo), float(hi)


def intensity_convention(image: np.ndarray) -> str:
    """``"ct"`` if ``image`` looks like CT in Hounsfield units — its 1st percentile below
    −500 (air) and its 99th above −200 (tissue) — else ``"other"``."""
    lo, hi = _percentiles(image)
    return "ct" if (lo < -500.0 and hi > -200.0) else "other"


def check_conventions(F: np.ndarray, M: np.ndarray, normalize: str) -> list[str]:
    """Apply the intensity-convention rule of :func:`~voxlung.register` to the raw fixed and
    moving images; return the texts of the warnings it found (implausible HU).

    Raises
    ------
    InputError
        One image looks like CT in HU and the other does not; ``normalize="hu"`` with an
        image that fails the HU plausibility check.
    """
    if normalize == "none":
        return []
    conv = {"fixed": intensity_convention(F), "moving": intensity_convention(M)}
    if conv["fixed"] != conv["moving"]:
        ct, other = ("fixed", "moving") if conv["fixed"] == "ct" else ("moving", "fixed")
        lo_c, _ = _percentiles(F if ct == "fixed" else M)
        lo_o, hi_o = _percentiles(M if ct == "fixed" else F)
        shifted = lo_o - 1024.0 < -500.0 and hi_o - 1024.0 > -200.0
        hint = " (a phase stored without its rescale intercept, HU + 1024?)" if shifted else ""
        raise InputError(
            f"the {ct} image looks like CT in HU (1st percentile {lo_c:.0f}) but the {other} "
            f"image does not (1st / 99th percentile {lo_o:.0f} / {hi_o:.0f}){hint}: the two "
            "phases do not share an intensity convention, so no displacement can match them; "
            "convert both to HU (stored * slope + intercept) first")
    found: list[str] = []
    if conv["fixed"] == "ct" or normalize == "hu":
        from voxlung.segment import check_hu

        for name, a in (("fixed", F), ("moving", M)):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                ok = check_hu(a, f"{name} image")
            if not ok:
                text = "; ".join(str(w.message) for w in caught) or f"{name} image is not HU"
                if normalize == "hu":
                    raise InputError(f"normalize='hu' but {text}")
                found.append(text)
    return found


def normalize_intensities(fixed: np.ndarray, moving: np.ndarray, *, method: str = "auto",
                          dtype=np.float32) -> tuple[np.ndarray, np.ndarray, str]:
    """Map both images to a common scale of order 1; returns ``(F, M, method_used)``.

    * ``"hu"``: CT in Hounsfield units → density-like ``clip(HU + 1000, 0, 1200) / 1000``
      (air 0, water 1), the scale on which mass preservation holds;
    * ``"minmax"``: joint 0.5–99.5 percentile window to [0, 1];
    * ``"none"``: as given;
    * ``"auto"``: ``"hu"`` if the images look like CT (joint minimum below −500 and maximum
      above −200), else ``"minmax"``.

    Non-finite voxels are refused (:class:`~voxlung.errors.InputError` with their count and
    box, the rule of :mod:`voxlung.io.finite`): the map would turn them into a plausible
    intensity (``+inf`` bone-like after the HU clip). The same map is applied to both images.
    """
    check_finite(fixed, "fixed image")
    check_finite(moving, "moving image")
    F = np.asarray(fixed, dtype=dtype)
    M = np.asarray(moving, dtype=dtype)
    if method == "auto":
        lo = min(float(np.nanmin(F)), float(np.nanmin(M)))
        hi = max(float(np.nanmax(F)), float(np.nanmax(M)))
        method = "hu" if (lo < -500 and hi > -200) else "minmax"
    if method == "hu":
        F = np.clip(F + 1000.0, 0.0, 1200.0) / 1000.0
        M = np.clip(M + 1000.0, 0.0, 1200.0) / 1000.0
    elif method == "minmax":
        both = np.concatenate([F[::2, ::2, ::2].ravel(), M[::2, ::2, ::2].ravel()])
        both = both[np.isfinite(both)]
        lo, hi = (np.percentile(both, [0.5, 99.5]) if both.size else (0.0, 1.0))
        if not hi > lo:
            lo, hi = (float(both.min()), float(both.max())) if both.size else (0.0, 1.0)
        scale = 1.0 / (hi - lo) if hi > lo else 1.0
        F = np.clip((F - lo) * scale, -0.5, 1.5)
        M = np.clip((M - lo) * scale, -0.5, 1.5)
    elif method != "none":
        raise InputError(f"normalize must be 'auto', 'hu', 'minmax' or 'none', got {method!r}")
    return (np.ascontiguousarray(F, dtype=dtype), np.ascontiguousarray(M, dtype=dtype), method)




def check_landmarks(points, name: str) -> np.ndarray:
    """``(N, 3)`` float64 landmarks (LPS mm), every row finite, else
    :class:`~voxlung.errors.InputError` (with the first bad row)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{name}: landmarks must have shape (N, 3) (LPS mm), got {pts.shape}")
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise InputError(f"{name}: {int(bad.sum())} landmarks are not finite (first: row "
                         f"{row + 1} of {len(pts)}, {pts[row].tolist()}); every statistic "
                         "would be NaN — fix or remove them (and their partners)")
    return pts


def check_mask(mask, grid: VoxelGrid) -> np.ndarray:
    """A bool mask on ``grid`` from an array or a ``(array, VoxelGrid)`` tuple; refuses
    another lattice and an empty mask (:class:`~voxlung.errors.InputError`)."""
    if isinstance(mask, tuple) and len(mask) == 2 and isinstance(mask[1], VoxelGrid):
        try:
            grid.check_same(mask[1], "mask")
        except ValueError as exc:
            raise InputError(str(exc)) from None
        mask = mask[0]
    mask = np.asarray(mask)
    try:
        grid.check_array(mask, "mask")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    mask = mask.astype(bool)
    if not mask.any():
        raise InputError("mask is empty")
    return mask


def check_landmark_pair(fixed_points, moving_points):
    """Both landmark sets checked (:func:`check_landmarks`) and of one length, or both None
    (:class:`~voxlung.errors.InputError` when only one is given)."""
    if (fixed_points is None) != (moving_points is None):
        raise InputError("give both fixed_landmarks and moving_landmarks")
    if fixed_points is None:
        return None, None
    fixed_points = check_landmarks(fixed_points, "fixed_landmarks")
    moving_points = check_landmarks(moving_points, "moving_landmarks")
    if fixed_points.shape != moving_points.shape:
        raise InputError(f"fixed_landmarks ({len(fixed_points)}) and moving_landmarks "
                         f"({len(moving_points)}) must correspond one to one")
    return fixed_points, moving_points
