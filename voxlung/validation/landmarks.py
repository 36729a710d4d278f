"""Landmark errors of displacement fields: which lung, region and layer each landmark is in,
and how far each field puts it from its target (a
:class:`~voxlung.validation.tables.ValidationTable`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid, sample_field
from voxlung.io.finite import check_finite
from voxlung.validation.tables import (
    NO_MOTION,
    OUTSIDE,
    ValidationTable,
    region_names,
    tabulate,
)

__all__ = ["landmark_errors", "lungs_from_masks"]


def _field_array(name: str, value, grid: VoxelGrid) -> np.ndarray:
    """The displacement array of one ``fields`` entry, checked against ``grid``."""
    fgrid = None
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], VoxelGrid):
        value, fgrid = value
    elif hasattr(value, "displacement") and isinstance(getattr(value, "grid", None), VoxelGrid):
        value, fgrid = value.displacement, value.grid
    if fgrid is not None:
        try:
            grid.check_same(fgrid, what=f"field {name!r}")
        except ValueError as exc:
            raise InputError(f"{exc}; all fields must live on the landmarks' grid") from None
    u = np.asarray(value)
    if u.dtype.kind not in "biuf":
        raise InputError(f"field {name!r}: dtype {u.dtype} is not a real number type")
    try:
        grid.check_array(u, f"field {name!r}", vector=True)
    except ValueError as exc:
        raise InputError(f"{exc}; a displacement on this grid is grid.shape + (3,) in mm") \
            from None
    check_finite(u, f"field {name!r}")
    return u


def _points(P, name: str) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{name} landmarks must be an (N, 3) array of LPS mm, got shape "
                         f"{P.shape}")
    bad = ~np.all(np.isfinite(P), axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise InputError(f"{name} landmarks: {int(bad.sum())} are not finite (first: row "
                         f"{row + 1}, {P[row].tolist()}); every statistic would be NaN")
    return P


def _lung_masks(lungs, grid: VoxelGrid) -> dict[str, np.ndarray]:
    if not isinstance(lungs, Mapping) or not lungs:
        raise InputError("lungs must be a non-empty mapping name → bool mask (e.g. "
                         "{'left': mask_l, 'right': mask_r})")
    out = {}
    union = np.zeros(grid.shape, dtype=bool)
    for name, m in lungs.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise InputError(f"lung name {name!r} must be a non-empty string without '/'")
        if name in ("all", OUTSIDE):
            raise InputError(f"lung name {name!r} is a group name of the tables; call the lung "
                             "e.g. 'left' or 'right'")
        m = np.asarray(m)
        if m.shape != grid.shape:
            raise InputError(f"lung {name!r}: mask shape {m.shape} differs from the grid's "
                             f"{grid.shape}")
        if m.dtype.kind not in "biu":
            raise InputError(f"lung {name!r}: mask dtype {m.dtype} is not boolean or integer")
        m = m != 0
        if not m.any():
            raise InputError(f"lung {name!r}: the mask is empty; give each lung's voxels or "
                             "leave the lung out")
        if (union & m).any():
            raise InputError(f"lung {name!r} overlaps another lung in {int((union & m).sum())} "
                             "voxels; each voxel may belong to one lung only")
        union |= m
        out[name] = m
    return out


def _split(name: str, m: np.ndarray, grid: VoxelGrid, midline_x: float | None,
           n_layers: int) -> dict:
    """Split planes, medial side and layer edges of one lung (world mm)."""
    P = grid.world_from_index(np.argwhere(m)[:, ::-1].astype(np.float64))
    lo, hi = P.min(0), P.max(0)
    lr_mid, si_mid = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
    centre_x = float(P[:, 0].mean())
    if midline_x is not None:
        medial = "-x" if centre_x > midline_x else "+x"
    elif "left" in name.lower() and "right" not in name.lower():
        medial = "-x"   # the left lung lies at +x (LPS): its medial side faces -x
    elif "right" in name.lower() and "left" not in name.lower():
        medial = "+x"
    else:
        medial = None
    return {"si_mid_mm": float(si_mid), "lr_mid_mm": float(lr_mid), "medial": medial,
            "medial_name": "medial" if medial else "patient-right",
            "lateral_name": "lateral" if medial else "patient-left",
            "z_base_mm": float(lo[2]), "z_apex_mm": float(hi[2]),
            "layer_edges_mm": np.linspace(lo[2], hi[2], n_layers + 1).tolist(),
            "voxels": int(m.sum())}



def lungs_from_masks(masks: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The ``lungs=`` argument from voxlung's mask dicts (:attr:`voxlung.phantom.Phantom.masks`,
    :attr:`voxlung.pipeline.cycle.LungModel.masks`, a segmentation's masks):
    ``{"left": lung_left, "right": lung_right}`` where both are there and non-empty, else
    ``{"lungs": lungs}``.

    Raises
    ------
    InputError
        Neither the two lungs nor ``"lungs"`` are in ``masks``.
    """
    pair = {side: masks.get(f"lung_{side}") for side in ("left", "right")}
    if all(m is not None and np.any(m) for m in pair.values()):
        return {k: np.asarray(m, dtype=bool) for k, m in pair.items()}
    if masks.get("lungs") is not None:
        return {"lungs": np.asarray(masks["lungs"], dtype=bool)}
    raise InputError(f"masks hold neither 'lung_left' and 'lung_right' nor 'lungs' (have: "
                     f"{sorted(masks)})")


def landmark_errors(fields: Mapping[str, Any], grid: VoxelGrid, ref_points_mm,
                    target_points_mm, *, lungs: Mapping[str, np.ndarray], n_layers: int = 4,
                    notes: Mapping | None = None) -> ValidationTable:
    """Landmark error tables of named displacement fields, with the "no motion" baseline.

    Parameters
    ----------
    fields : mapping str → displacement
        Each value is an ndarray ``grid.shape + (3,)`` (mm, LPS components x, y, z, voxel
        centres of the reference grid, mapping ``X`` to ``X + u(X)``), or a pair
        ``(array, VoxelGrid)``, or an object with ``.displacement`` and ``.grid`` (a
        :class:`~voxlung.registration.RegistrationResult`); the grids are checked.
        Sampled trilinearly at the reference landmarks
        (:func:`voxlung.grid.sample_field`).
    grid : VoxelGrid
        The reference (end-exhale) lattice.
    ref_points_mm : array_like ``(N, 3)``, LPS mm
        Landmarks ``X`` in the reference phase; inside the grid's box (voxel faces to faces;
        within half a voxel of the border the field is read at the border voxels' centres).
    target_points_mm : array_like ``(N, 3)``, LPS mm
        The same landmarks ``Y`` in the target phase.
    lungs : mapping str → bool ndarray ``grid.shape``
        The lungs (e.g. ``{"left": ..., "right": ...}``), disjoint and non-empty. A landmark
        belongs to the lung of its nearest voxel.
    n_layers : int
        Equal-thickness SI layers per lung (base → apex).
    notes : mapping, optional
        Metadata kept with the tables (the loads, phases, E a field assumed, ...).

    Returns
    -------
    ValidationTable

    Raises
    ------
    InputError
        A field on another grid, of the wrong shape or with NaN/inf; landmark arrays of
        different lengths, not ``(N, 3)``, non-finite or outside the grid; empty or
        overlapping lungs; a field named like the baseline; ``n_layers < 1``.
    """
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    if not isinstance(fields, Mapping) or not fields:
        raise InputError("fields must be a non-empty mapping name → displacement field")
    if isinstance(n_layers, bool) or not isinstance(n_layers, int | np.integer) or n_layers < 1:
        raise InputError(f"n_layers must be an integer ≥ 1, got {n_layers!r}")
    n_layers = int(n_layers)
    X, Y, idx = _landmarks(ref_points_mm, target_points_mm, grid)
    arrays = _field_arrays(fields, grid)
    masks = _lung_masks(lungs, grid)
    lung_of = _lung_of(idx, masks, grid)
    splits = _splits(masks, grid, n_layers)
    region_of, layer_of = _regions_and_layers(X, lung_of, splits, n_layers)

    errors = {NO_MOTION: X - Y}
    for name, u in arrays.items():
        errors[name] = X + sample_field(u, grid, X) - Y
    table = tabulate(errors, lung_of, region_of, layer_of, splits, n_layers)
    return ValidationTable(fields=tuple(errors), reference_mm=X, target_mm=Y, errors=errors,
                           lung_of=lung_of.astype(str), region_of=region_of.astype(str),
                           layer_of=layer_of, n_layers=n_layers, splits=splits, rows=table,
                           grid=grid.as_dict(), notes=dict(notes or {}))


def _landmarks(ref_points_mm, target_points_mm, grid: VoxelGrid):
    """``X``, ``Y`` (``(N, 3)`` LPS mm) checked, and ``X``'s continuous voxel indices
    ``(N, 3)`` (i, j, k), inside the grid's box."""
    X = _points(ref_points_mm, "reference")
    Y = _points(target_points_mm, "target")
    if X.shape != Y.shape:
        raise InputError(f"reference and target landmarks differ in number: {len(X)} vs "
                         f"{len(Y)}; they must be the same landmarks in the same order")
    if len(X) == 0:
        raise InputError("no landmarks given")
    idx = grid.index_from_world(X)
    n = np.array(grid.shape[::-1], dtype=np.float64)
    out = np.any((idx < -0.5) | (idx > n - 0.5), axis=1)
    if out.any():
        row = int(np.argmax(out))
        raise InputError(f"{int(out.sum())} reference landmarks lie outside the grid (first: "
                         f"row {row + 1}, {X[row].tolist()} mm LPS); are they of this image?")
    return X, Y, idx


def _field_arrays(fields: Mapping, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """Name → displacement array, names and arrays checked."""
    arrays = {}
    for name, value in fields.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise InputError(f"field name {name!r} must be a non-empty string without '/'")
        if name == NO_MOTION:
            raise InputError(f"field name {NO_MOTION!r} is the baseline's; choose another")
        arrays[name] = _field_array(name, value, grid)
    return arrays


def _lung_of(idx, masks: dict, grid: VoxelGrid) -> np.ndarray:
    """The lung of each landmark's nearest voxel (object array, ``""``: in no lung)."""
    ijk = np.clip(np.rint(idx).astype(np.int64), 0, np.array(grid.shape[::-1]) - 1)
    lung_of = np.full(len(idx), "", dtype=object)
    for name, m in masks.items():
        lung_of[m[ijk[:, 2], ijk[:, 1], ijk[:, 0]]] = name
    return lung_of


def _splits(masks: dict, grid: VoxelGrid, n_layers: int) -> dict:
    """Each lung's split planes and layers; the medial side faces the midline between the
    lungs' centres (x) when there are two or more."""
    if len(masks) >= 2:
        centres = [float(grid.world_from_index(np.argwhere(m)[:, ::-1].astype(float))[:, 0]
                         .mean()) for m in masks.values()]
        midline = 0.5 * (min(centres) + max(centres))
    else:
        midline = None
    return {name: _split(name, m, grid, midline, n_layers) for name, m in masks.items()}


def _regions_and_layers(X, lung_of, splits: dict, n_layers: int):
    """The region (object array, ``""`` outside the lungs) and SI layer (1 … ``n_layers``,
    0 outside) of each landmark ``X`` (``(N, 3)`` mm)."""
    region_of = np.full(len(X), "", dtype=object)
    layer_of = np.zeros(len(X), dtype=np.int64)
    for name, sp in splits.items():
        sel = lung_of == name
        up = X[:, 2] >= sp["si_mid_mm"]
        plus = X[:, 0] >= sp["lr_mid_mm"]
        up_p, up_m, lo_p, lo_m = region_names(sp)
        for mask_r, rname in ((up & plus, up_p), (up & ~plus, up_m), (~up & plus, lo_p),
                              (~up & ~plus, lo_m)):
            region_of[sel & mask_r] = rname
        dz = (sp["z_apex_mm"] - sp["z_base_mm"]) / n_layers
        if dz > 0:
            k = np.floor((X[:, 2] - sp["z_base_mm"]) / dz).astype(np.int64)
        else:  # a one-slice lung: every landmark in the first layer
            k = np.zeros(len(X), dtype=np.int64)
        layer_of[sel] = np.clip(k[sel], 0, n_layers - 1) + 1
    return region_of, layer_of
