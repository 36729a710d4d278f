"""Lung segmentation of a chest CT from Hounsfield units, with apex and hilum regions.

Steps of :func:`segment_lungs` (on the CT's canonical lattice, :meth:`VoxelGrid.canonical
<voxlung.grid.VoxelGrid.canonical>`: the same voxels with array axis 0 along SI, so a CT stored
with permuted or flipped axes gets the same answer; world positions via the grid; the labels
and masks come back on the CT's own lattice):

1. **HU check**: a CT whose air is not near −1000 HU (e.g. stored values without the rescale
   intercept, or an MR image) gets a :class:`NotHUWarning` that says why.
2. **Body**: the largest connected region above ``threshold_hu``, holes filled per axial slice
   (removes the air outside the patient and the table).
3. **Air inside the body** below ``threshold_hu`` (default −400 HU), small pieces dropped.
4. **Airways**: grown from the trachea (found in the top slices as a small, round air region
   near the body's LR centre) with a threshold lowered step by step until the grown volume stops
   exploding into the parenchyma (explosion control); removed from the lungs.
5. **Left / right**: the two largest remaining components, assigned by their LPS x (x > 0 is
   the patient's left); lungs joined at the anterior junction are split by erosion into two
   seeds that are then grown back within the mask.
6. **Filling**: vessels and other holes are filled (3D and per axial slice, then a small
   closing), so each lung is the whole organ (the mechanics domain).
7. **Regions**: ``apex`` = the top 25 mm of each lung (along world +z, superior); ``hilum`` =
   the lung within 20 mm of where the airway tree enters it (fallback: the lung's most medial
   point at mid height).

The result is a :class:`LungSegmentation` with a :class:`~voxlung.grid.LabelMap`
(``lung_left`` = 1, ``lung_right`` = 2, ``airway`` = 3; the phantom's labels use the same
numbers) and masks for the regions.

A lung mask a user brings is checked against its CT by :func:`check_lung_mask`
(:mod:`voxlung.segment.mask_check`: the median HU under it must be lung-like), and
:func:`lungs_of_labels` takes the lungs of a label image by their names.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import LabelMap, VoxelGrid
from voxlung.io.finite import check_finite
from voxlung.segment.mask_check import (
    LUNG_LABEL_NAMES,
    LUNG_MEDIAN_HU,
    NotLungMaskError,
    check_lung_mask,
    describe_labels,
    lungs_of_labels,
    read_lung_mask,
    sidecar_lung_hint,
)

__all__ = ["segment_lungs", "LungSegmentation", "NotHUWarning", "check_hu", "dice",
           "SEGMENT_LABELS", "check_lung_mask", "NotLungMaskError", "LUNG_MEDIAN_HU",
           "lungs_of_labels", "LUNG_LABEL_NAMES", "read_lung_mask", "describe_labels",
           "sidecar_lung_hint",
           "THRESHOLD_RANGE_HU", "check_threshold_hu"]

SEGMENT_LABELS = {"lung_left": 1, "lung_right": 2, "airway": 3}
#: the air/tissue thresholds :func:`segment_lungs` accepts, HU (the range of CT values)
THRESHOLD_RANGE_HU = (-1024.0, 3071.0)
APEX_DEPTH_MM = 25.0
HILUM_RADIUS_MM = 20.0


class NotHUWarning(UserWarning):
    """The image does not look like a CT in Hounsfield units."""


@dataclass
class LungSegmentation:
    """Result of :func:`segment_lungs`.

    Attributes
    ----------
    labels : LabelMap
        ``lung_left`` 1, ``lung_right`` 2, ``airway`` 3 (trachea and bronchi found).
    masks : dict of bool arrays
        ``"lungs"``, ``"lung_left"``, ``"lung_right"``, ``"apex"``, ``"hilum"``, ``"airway"``,
        ``"body"`` (apex, hilum ⊂ lungs).
    hilum_points : dict side → (3,) LPS mm
    volumes_ml : dict
        Volume of each lung and of both, millilitres.
    """

    labels: LabelMap
    masks: dict
    hilum_points: dict
    volumes_ml: dict


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice overlap ``2|A ∩ B| / (|A| + |B|)`` of two masks."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    s = a.sum() + b.sum()
    return float(2.0 * np.logical_and(a, b).sum() / s) if s else 1.0


def check_hu(ct: np.ndarray, name: str = "image") -> bool:
    """Warn (:class:`NotHUWarning`) and return False if ``ct`` does not look like HU.

    A chest CT in HU has air near −1000 (the 1st percentile below −900) and a range that
    reaches soft tissue (the 99th percentile above −200) and stays below ~4000.
    """
    sample = np.asarray(ct).ravel()[:: max(1, np.size(ct) // 200000)]
    sample = sample[np.isfinite(sample)] if sample.dtype.kind == "f" else sample
    if sample.size == 0:
        warnings.warn(f"{name} does not look like a CT in HU: it holds no finite value",
                      NotHUWarning, stacklevel=3)
        return False
    lo, hi = np.percentile(sample, [1, 99])
    reasons = []
    if lo > -900:
        reasons.append(f"its 1st percentile is {lo:.0f}, but the air around a patient is about "
                       "-1000 HU (stored values without the rescale intercept, e.g. 0..4095, or "
                       "not a CT?)")
    if hi < -200:
        reasons.append(f"its 99th percentile is {hi:.0f}: no soft tissue")
    if np.max(sample) > 6000:
        reasons.append(f"values reach {np.max(sample):.0f}, beyond CT HU")
    if reasons:
        warnings.warn(f"{name} does not look like a CT in HU: " + "; ".join(reasons),
                      NotHUWarning, stacklevel=3)
        return False
    return True


def _largest(mask: np.ndarray, n: int = 1, structure=None) -> list[np.ndarray]:
    lab, count = ndimage.label(mask, structure=structure)
    if count == 0:
        return []
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    order = np.argsort(sizes)[::-1][:n]
    return [lab == i for i in order if sizes[i] > 0]


def _fill_slices(mask: np.ndarray) -> np.ndarray:
    out = np.empty_like(mask)
    for k in range(mask.shape[0]):
        out[k] = ndimage.binary_fill_holes(mask[k])
    return out


def _ball(radius_mm: float, grid: VoxelGrid) -> np.ndarray:
    r = np.maximum(np.floor(radius_mm / grid.spacing_zyx).astype(int), 0)
    zz, yy, xx = np.ogrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1, -r[2]:r[2] + 1]
    s = grid.spacing_zyx
    return (zz * s[0]) ** 2 + (yy * s[1]) ** 2 + (xx * s[2]) ** 2 <= radius_mm ** 2 + 1e-9


def _find_trachea(air: np.ndarray, body: np.ndarray, grid: VoxelGrid,
                  P: np.ndarray) -> np.ndarray | None:
    """Seed voxels of the trachea: in the top 40 % of the air region, the first axial slice
    (from the top) with a compact 1–12 cm² air blob near the body's LR centre. ``P``: world
    positions of the voxel centres."""
    zw = P[..., 2]
    ks = np.argsort([-zw[k].mean() for k in range(air.shape[0])])  # superior first
    has = [k for k in ks if air[k].any()]
    if not has:
        return None
    area_px = grid.spacing[0] * grid.spacing[1]
    body_x = P[..., 0][body].mean()
    for k in has[: max(3, int(0.4 * len(has)))]:
        lab, n = ndimage.label(air[k])
        for i in range(1, n + 1):
            blob = lab == i
            area = blob.sum() * area_px / 100.0  # cm²
            if not 0.8 <= area <= 12.0:
                continue
            cx = P[k][..., 0][blob].mean()
            if abs(cx - body_x) > 30.0:
                continue
            seed = np.zeros(air.shape, bool)
            seed[k] = blob
            return seed
    return None


def _grow_airway(hu, candidate, seed, grid, *, max_ml: float = 300.0,
                 max_jump_ml: float = 100.0) -> np.ndarray:
    """Airway from ``seed``: voxels connected to it below a threshold that rises from −1000 HU
    in 10 HU steps, up to the 5th percentile of the air region's HU (darker than nearly all
    parenchyma), until the grown volume explodes into the parenchyma (a jump of more than
    ``max_jump_ml`` or of more than 50 % past 10 mL in one step, or more than ``max_ml`` in
    all); the last volume before that."""
    vox_ml = grid.voxel_volume / 1000.0
    best = seed & candidate
    prev_ml = 0.0
    cap = float(np.percentile(hu[candidate], 5))
    for thr in range(-1000, int(cap) + 1, 10):
        region = (hu < thr) & candidate
        lab, _ = ndimage.label(region)
        ids = np.unique(lab[seed & region])
        ids = ids[ids > 0]
        if ids.size == 0:
            continue
        grown = np.isin(lab, ids)
        ml = grown.sum() * vox_ml
        if ml > max_ml or ml - prev_ml > max_jump_ml or (prev_ml >= 10.0 and ml > 1.5 * prev_ml):
            break
        best, prev_ml = grown, ml
    return ndimage.binary_dilation(best, iterations=1) & candidate


def _airway_entries(airway, seed, lungs: dict, max_steps: int = 400) -> dict:
    """Walk the airway from the trachea seed one voxel layer at a time; for each lung, the
    airway voxels that first touch it (the main bronchus entering at the hilum)."""
    if seed is None or not airway.any():
        return {}
    box = ndimage.find_objects(ndimage.binary_dilation(airway, iterations=2).astype(np.uint8))[0]
    aw = airway[box]
    near = {s: ndimage.binary_dilation(m[box], iterations=1) for s, m in lungs.items()
            if m.any()}
    reached = seed[box] & aw
    if not reached.any():
        reached = ndimage.binary_dilation(seed[box], iterations=2) & aw
    found = {}
    for _ in range(max_steps):
        for side, nm in near.items():
            if side not in found and np.any(reached & nm):
                full = np.zeros(airway.shape, bool)
                full[box] = reached & nm
                found[side] = full
        if len(found) == len(near):
            break
        grown = ndimage.binary_dilation(reached) & aw
        if grown.sum() == reached.sum():
            break
        reached = grown
    return found


def _split_two(mask: np.ndarray, max_iter: int = 12) -> list[np.ndarray]:
    """Split a joined lung mask into two pieces: erode until two large seeds appear, then grow
    them back inside the mask (nearest seed)."""
    er = mask
    for _ in range(max_iter):
        er = ndimage.binary_erosion(er)
        parts = _largest(er, 2)
        if len(parts) == 2 and parts[1].sum() > 0.1 * parts[0].sum():
            seeds = np.zeros(mask.shape, np.int8)
            seeds[parts[0]] = 1
            seeds[parts[1]] = 2
            idx = ndimage.distance_transform_edt(seeds == 0, return_distances=False,
                                                 return_indices=True)
            near = seeds[tuple(idx)]
            return [mask & (near == 1), mask & (near == 2)]
    return [mask]


def check_threshold_hu(value) -> float:
    """``value`` as a float if it is an air/tissue threshold in :data:`THRESHOLD_RANGE_HU`.

    Raises
    ------
    InputError
        Not a number, not finite, or outside the range of CT values.
    """
    lo, hi = THRESHOLD_RANGE_HU
    ok = isinstance(value, int | float | np.number) and not isinstance(value, bool | np.bool_)
    if not ok or not (np.isfinite(value) and lo <= value <= hi):
        raise InputError(f"threshold {value!r} HU: must be a finite number in [{lo:g}, {hi:g}] "
                         "HU (the air/tissue threshold, e.g. -400)")
    return float(value)


def segment_lungs(ct: np.ndarray, grid: VoxelGrid, *, threshold_hu: float = -400.0,
                  min_lung_ml: float = 100.0, name: str = "CT") -> LungSegmentation:
    """Segment the left and right lungs (vessels filled), the airways, apex and hilum regions.

    Parameters
    ----------
    ct : ndarray, shape ``grid.shape``
        CT in Hounsfield units ``[z, y, x]``.
    grid : VoxelGrid
        Its geometry (LPS; +x is the patient's left, +z superior). Any axis order: the CT is
        segmented on its canonical lattice (:meth:`~voxlung.grid.VoxelGrid.canonical`) and
        the labels and masks returned on ``grid``. An oblique direction is segmented with
        its axial slices along the lattice axis nearest to SI.
    threshold_hu : float
        Air/parenchyma threshold in HU (−400 by default).
    min_lung_ml : float
        Smallest air region (mL) accepted as a lung.
    name : str
        Used in messages.

    Raises
    ------
    InputError
        Wrong shape, NaN/inf voxels (count and index box; see :mod:`voxlung.io.finite`), or no
        lung found (no air region of ``min_lung_ml`` inside the body).
    """
    threshold_hu = check_threshold_hu(threshold_hu)
    if not (isinstance(min_lung_ml, int | float) and np.isfinite(min_lung_ml)
            and min_lung_ml > 0):
        raise InputError(f"min_lung_ml = {min_lung_ml!r}: must be a volume > 0 mL")
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"{name}: grid must be the CT's VoxelGrid (as read_image returns it), "
                         f"got {type(grid).__name__}")
    ct = np.asarray(ct)
    if ct.shape != grid.shape:
        raise InputError(f"{name}: CT shape {ct.shape} does not match the grid {grid.shape}")
    check_finite(ct, name)
    check_hu(ct, name)
    order = grid.canonical()
    if order.identity:
        return _segment_canonical(ct, grid, threshold_hu, min_lung_ml, name)
    seg = _segment_canonical(order.apply(ct), order.grid, threshold_hu, min_lung_ml, name)
    labels = LabelMap(order.undo(seg.labels.array), grid, dict(seg.labels.names))
    masks = {k: order.undo(m) for k, m in seg.masks.items()}
    return LungSegmentation(labels, masks, seg.hilum_points, seg.volumes_ml)


def _segment_canonical(ct: np.ndarray, grid: VoxelGrid, threshold_hu: float,
                       min_lung_ml: float, name: str) -> LungSegmentation:
    """:func:`segment_lungs` on a canonical lattice (array axis 0 along SI, as near as the
    lattice allows: axial slices are ``ct[k]``)."""
    hu = ct.astype(np.float32, copy=False)
    body, candidate = _body_and_air(hu, grid, threshold_hu, min_lung_ml, name)
    P = grid.voxel_centres()
    seed = _find_trachea(candidate, body, grid, P)
    airway = (_grow_airway(hu, candidate, seed, grid) if seed is not None
              else np.zeros(grid.shape, bool))
    sides = _left_and_right(candidate & ~airway, body, grid, P, min_lung_ml, name)
    filled = _filled_lungs(sides, body, grid)
    lung_left = filled.get("left", np.zeros(grid.shape, bool))
    lung_right = filled.get("right", np.zeros(grid.shape, bool))
    lungs = lung_left | lung_right
    airway &= ~lungs
    apex, hilum, hilum_points = _regions(lung_left, lung_right, airway, seed, grid, P)

    arr = np.zeros(grid.shape, np.uint8)
    arr[airway] = SEGMENT_LABELS["airway"]
    arr[lung_right] = SEGMENT_LABELS["lung_right"]
    arr[lung_left] = SEGMENT_LABELS["lung_left"]
    labels = LabelMap(arr, grid, dict(SEGMENT_LABELS))
    masks = {"lungs": lungs, "lung_left": lung_left, "lung_right": lung_right, "apex": apex,
             "hilum": hilum, "airway": airway, "body": body}
    vox_ml = grid.voxel_volume / 1000.0
    volumes = {"lung_left": float(lung_left.sum() * vox_ml),
               "lung_right": float(lung_right.sum() * vox_ml),
               "lungs": float(lungs.sum() * vox_ml)}
    return LungSegmentation(labels, masks, hilum_points, volumes)


def _body_and_air(hu: np.ndarray, grid: VoxelGrid, threshold_hu: float, min_lung_ml: float,
                  name: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps 2 and 3: the body (largest region above ``threshold_hu``, holes filled per
    slice) and the lung candidates in it (its up to three largest air regions of at least
    ``min_lung_ml``)."""
    vox_ml = grid.voxel_volume / 1000.0
    dense = hu > threshold_hu
    parts = _largest(dense, 1)
    if not parts:
        raise InputError(f"{name}: no body found (nothing above {threshold_hu} HU)")
    body = _fill_slices(parts[0])
    air = ~dense & body
    air = ndimage.binary_opening(air, iterations=1) | (air & (hu < -950))
    cands = [c for c in _largest(air, 3) if c.sum() * vox_ml >= min_lung_ml]
    if not cands:
        raise InputError(f"{name}: no lung found: no air region of at least {min_lung_ml:.0f} mL "
                         f"below {threshold_hu:.0f} HU inside the body (is it a chest CT in HU?)")
    candidate = np.zeros(grid.shape, bool)
    for c in cands:
        candidate |= c
    return body, candidate


def _left_and_right(lungs_air: np.ndarray, body: np.ndarray, grid: VoxelGrid, P: np.ndarray,
                    min_lung_ml: float, name: str) -> dict:
    """Step 5: side → mask of the two largest air pieces once the airways are removed
    (``lungs_air``), split by erosion when joined, named by their LPS x against the body's
    (x > 0 is the patient's left)."""
    vox_ml = grid.voxel_volume / 1000.0
    lungs_air = ndimage.binary_opening(lungs_air, iterations=1)
    pieces = [p for p in _largest(lungs_air, 2) if p.sum() * vox_ml >= min_lung_ml / 2]
    if not pieces:
        raise InputError(f"{name}: no lung found once the airways were removed")
    if len(pieces) == 1:
        pieces = _split_two(pieces[0])
    if len(pieces) == 1:
        warnings.warn(f"{name}: found one lung region only; it is labelled by its side",
                      stacklevel=3)
    P_x = P[..., 0]
    sides = {}
    for p in pieces:
        side = "left" if P_x[p].mean() > P_x[body].mean() else "right"
        if side in sides:
            side = "right" if side == "left" else "left"
        sides[side] = p
    return sides


def _filled_lungs(sides: dict, body: np.ndarray, grid: VoxelGrid) -> dict:
    """Step 6: each lung with its vessels and holes filled (a closing by a ball of twice the
    largest spacing, 3D and per-slice hole filling), inside the body; a voxel in both goes
    to the left lung where it was the left's air, else to the right."""
    ball = _ball(2.0 * float(grid.spacing.max()), grid)
    pad = max(ball.shape) // 2 + 1
    filled = {}
    for side, p in sides.items():
        box = ndimage.find_objects(p.astype(np.uint8))[0]
        m = np.pad(p[box], pad)
        m = ndimage.binary_closing(m, structure=ball)[pad:-pad, pad:-pad, pad:-pad]
        m = _fill_slices(ndimage.binary_fill_holes(m))
        full = np.zeros(grid.shape, bool)
        full[box] = m
        filled[side] = full & body
    if len(filled) == 2:
        overlap = filled["left"] & filled["right"]
        filled["left"] &= ~overlap | sides["left"]
        filled["right"] &= ~filled["left"]
    return filled


def _regions(lung_left: np.ndarray, lung_right: np.ndarray, airway: np.ndarray, seed,
             grid: VoxelGrid, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Step 7: ``(apex, hilum, hilum_points)``: the top :data:`APEX_DEPTH_MM` of each lung,
    and the lung within :data:`HILUM_RADIUS_MM` of where the airway from the trachea first
    reaches it (fallback: its most medial point at mid height)."""
    apex = np.zeros(grid.shape, bool)
    hilum = np.zeros(grid.shape, bool)
    hilum_points = {}
    entries = _airway_entries(airway, seed, {"left": lung_left, "right": lung_right})
    for side, m in (("left", lung_left), ("right", lung_right)):
        if not m.any():
            continue
        z = P[..., 2][m]
        apex |= m & (P[..., 2] > z.max() - APEX_DEPTH_MM)
        if side in entries:  # where the airway from the trachea first reaches this lung
            point = P[entries[side]].mean(0)
        else:  # most medial lung point at mid height
            mid = m & (np.abs(P[..., 2] - np.median(z)) < 2 * grid.spacing.max())
            xs = P[..., 0][mid]
            medial = np.argmax(xs) if side == "right" else np.argmin(xs)
            point = P[mid][medial] if mid.any() else P[m].mean(0)
        hilum_points[side] = point
        hilum |= m & (np.sum((P - point) ** 2, axis=-1) <= HILUM_RADIUS_MM ** 2)
    return apex, hilum, hilum_points
