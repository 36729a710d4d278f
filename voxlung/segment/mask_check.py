"""Is a lung mask on a CT a mask of the lungs? The median HU under it, against a stated range.

A label file that is off by a label number, or that belongs to another CT, still gives a
mask, and everything downstream runs on it: measured (issue 25) on the phantom, a label file
whose "lungs" are the air outside the body ran ``voxlung run`` to a mean E of 50 Pa and a
density of 6.6 kg/m³ without a word. Aerated lung has a narrow HU signature, so one number
tells a lung mask from most wrong ones: the median HU under the mask.

Measured medians (end-exhale reference of the phantom, end-inhale POPI phase 00 with its
:func:`~voxlung.segment.segment_lungs` mask):

============================================  ===========  ==============
region                                        phantom      POPI (2 mm)
============================================  ===========  ==============
lungs                                         −787 HU      −814 HU
air outside the body                          −1000 HU     −994 HU
body without the lungs (soft tissue, bone)    +40 HU       −48 HU
============================================  ===========  ==============

The accepted range of the median is :data:`LUNG_MEDIAN_HU` = [−950, −400] HU:

* −950 HU is the emphysema threshold of quantitative CT (the "LAA−950" index counts the voxels
  below it as destroyed lung); a mask with more than half of its voxels below it is air —
  outside the body, the trachea, a pneumothorax — rather than lung, whose parenchyma is
  tissue and blood as well as air (the healthy medians above lie 130–160 HU inside).
* −400 HU is the threshold :func:`~voxlung.segment.segment_lungs` separates air from tissue
  with; a mask with more than half of its voxels above it is mostly soft tissue, bone or a
  non-aerated lung — the wrong label numbers (body, heart) or a CT not in HU.

A lung that is mostly consolidated or mostly emphysematous can lie outside the range; the
commands let the user say so (``--allow-non-lung-mask``, the scene's
``labels.allow_non_lung_mask``).
"""

from __future__ import annotations

import numpy as np

from voxlung.errors import InputError

__all__ = ["NotLungMaskError", "LUNG_MEDIAN_HU", "check_lung_mask", "lungs_of_labels",
           "LUNG_LABEL_NAMES", "read_lung_mask", "describe_labels", "sidecar_lung_hint"]

#: the range (HU) the median HU under a lung mask must lie in (see the module notes)
LUNG_MEDIAN_HU = (-950.0, -400.0)


class NotLungMaskError(InputError):
    """The HU under a lung mask are not lung-like (median outside :data:`LUNG_MEDIAN_HU`)."""


def check_lung_mask(ct, mask, grid=None, *, what: str = "the lung mask",
                    override: str | None = None, hint: str = "") -> dict:
    """Refuse a lung mask whose median HU on ``ct`` lies outside :data:`LUNG_MEDIAN_HU`.

    Parameters
    ----------
    ct : ndarray ``(nz, ny, nx)``
        The CT in HU on the mask's grid.
    mask : ndarray bool ``(nz, ny, nx)``
        The lungs (every nonzero voxel).
    grid : VoxelGrid, optional
        The grid: the message then gives the mask's volume (mL).
    what : str
        How the message names the mask (e.g. ``"--mask lungs.nii.gz"``).
    override : str, optional
        How the user accepts such a mask (an option or a scene key), named in the message.
    hint : str
        More for the message (e.g. :func:`sidecar_lung_hint`).

    Returns
    -------
    dict
        ``{"median_hu", "p05_hu", "p95_hu", "range_hu", "voxels"}`` of the mask.

    Raises
    ------
    NotLungMaskError
        The median lies outside the range.
    InputError
        ``ct`` and ``mask`` of different shapes, or an empty mask.
    """
    ct = np.asarray(ct)
    m = np.asarray(mask) != 0
    if ct.shape != m.shape:
        raise InputError(f"{what}: shape {m.shape} differs from the CT's {ct.shape}; "
                         "resample the mask onto the CT's grid")
    if not m.any():
        raise InputError(f"{what} is empty (no nonzero voxel)")
    v = ct[m]
    v = v[np.isfinite(v)] if v.dtype.kind == "f" else v
    if v.size == 0:
        raise InputError(f"{what}: the CT has no finite value under the mask")
    p05, med, p95 = (float(x) for x in np.percentile(v, [5, 50, 95]))
    lo, hi = LUNG_MEDIAN_HU
    facts = {"median_hu": med, "p05_hu": p05, "p95_hu": p95, "range_hu": [lo, hi],
             "voxels": int(m.sum())}
    if lo <= med <= hi:
        return facts
    size = "" if grid is None else f", {m.sum() * grid.voxel_volume / 1000.0:.0f} mL"
    if med < lo:
        why = ("that is air, not lung: the air outside the body, the airways or a "
               "pneumothorax (is the label number right? is it this CT's mask?)")
    else:
        why = ("that is soft tissue or bone, not aerated lung (is the label number right — "
               "body, heart? is it this CT's mask? is the CT in HU?)")
    accept = f"; if it is a lung nonetheless, {override}" if override else ""
    raise NotLungMaskError(
        f"{what} does not cover lung: the median HU under it is {med:.0f} (5-95 % "
        f"{p05:.0f} to {p95:.0f}; {int(m.sum())} voxels{size}), outside the lung range "
        f"{lo:.0f} to {hi:.0f} HU — {why}{hint}{accept}")


#: label names that are lung, in a label image's names (:class:`~voxlung.grid.LabelMap`)
LUNG_LABEL_NAMES = ("lung_left", "lung_right", "lungs", "lung")


def lungs_of_labels(labels) -> tuple[np.ndarray, dict]:
    """The lungs of a label image: its lung labels by name, else every nonzero voxel.

    A :class:`~voxlung.grid.LabelMap` whose names (its sidecar, :func:`voxlung.io.read_labels`)
    include :data:`LUNG_LABEL_NAMES` gives those labels only — a phantom folder's or
    ``voxlung segment``'s ``labels.nii.gz`` holds body, airway and other tissue beside the
    lungs. Without lung names (a binary mask, another tool's labels) every nonzero voxel
    counts.

    Parameters
    ----------
    labels : LabelMap

    Returns
    -------
    mask : ndarray bool ``grid.shape``
    used : dict
        ``{name: value}`` of the labels taken (``{"nonzero": ...}`` when all were).
    """
    arr = np.asarray(labels.array)
    used = {n: int(v) for n, v in labels.names.items() if n in LUNG_LABEL_NAMES}
    if used:
        return np.isin(arr, list(used.values())), used
    return arr != 0, {"nonzero": sorted(int(v) for v in np.unique(arr) if v != 0)}


def read_lung_mask(path, *, what: str = "mask") -> tuple[np.ndarray, object, dict]:
    """Read a lung mask or label image: the lungs by their label names, if it has them.

    :func:`voxlung.io.read_labels` (a scalar integer image and its names sidecar), then
    :func:`lungs_of_labels`: a phantom folder's or ``voxlung segment``'s ``labels.nii.gz``
    gives its lungs only, a binary mask (or a label image without lung names) every nonzero
    voxel, a non-integer image (a soft mask) its positive voxels.

    Parameters
    ----------
    path : str or Path
    what : str
        How messages name the file (e.g. ``"--mask"``).

    Returns
    -------
    mask : ndarray bool ``grid.shape``
    grid : VoxelGrid
    used : dict
        The labels taken, ``{name: value}`` (``{"nonzero": [values]}`` when all were).

    Raises
    ------
    InputError
        A vector image, or no lung voxel.
    """
    import warnings

    from voxlung.io import read_image, read_labels

    arr, grid = read_image(path)
    if arr.ndim != 3:
        raise InputError(f"{what} {path} is a vector image (shape {arr.shape}); give a "
                         "binary mask or a label image")
    if arr.dtype.kind == "f" and np.any(arr != np.round(arr)):
        # a soft mask (a probability map): its positive voxels, as before label names
        mask, used = arr > 0, {"nonzero": ["> 0 (a non-integer image)"]}
    else:
        with warnings.catch_warnings():  # "no label sidecar": the used labels are reported
            warnings.simplefilter("ignore")
            labels = read_labels(path)
        mask, used = lungs_of_labels(labels)
    if not mask.any():
        raise InputError(f"{what} {path} is empty (no lung voxel: labels {used})")
    return mask, grid, used


def describe_labels(used: dict) -> str:
    """``"labels lung_left = 1, lung_right = 2"`` or ``"every nonzero voxel (values 1, 2)"``."""
    if "nonzero" in used:
        vals = used["nonzero"]
        return "every nonzero voxel (value" + ("s " if len(vals) > 1 else " ") + \
            ", ".join(str(v) for v in vals[:8]) + (", …" if len(vals) > 8 else "") + ")"
    return "labels " + ", ".join(f"{n} = {v}" for n, v in used.items())


def sidecar_lung_hint(path, values) -> str:
    """A hint for :func:`check_lung_mask` when a label image's names sidecar puts its lungs at
    other values than ``values`` (e.g. a scene's ``labels.lung_values`` on a phantom folder
    written before the phantom took segment's numbers): ``""`` otherwise."""
    import json

    from voxlung.io.images import label_sidecar_path

    side = label_sidecar_path(path)
    try:
        names = json.loads(side.read_text(encoding="utf-8"))["names"]
        lungs = {n: int(v) for n, v in names.items() if n in LUNG_LABEL_NAMES}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return ""
    if not lungs or set(lungs.values()) == {int(v) for v in values}:
        return ""
    return (f"; its sidecar {side.name} names the lungs "
            + ", ".join(f"{n} = {v}" for n, v in lungs.items())
            + f", not the values {list(values)} given")
