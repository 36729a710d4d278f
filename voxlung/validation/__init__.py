"""Landmark validation tables: how far a displacement field puts each landmark from its target.

The seed study's tables 4-2 (per lung and direction), 5-1 (per region) and 6-1 (per SI layer)
in form, for any number of named fields (model, registration, fused, model with E*,
homogeneous vs heterogeneous E, with vs without gravity) and the "no motion" baseline
``u = 0``:

* :func:`landmark_errors` samples each field at the reference landmarks and tabulates the
  error ``e = X + u(X) − Y`` (``X`` reference/end-exhale landmark, ``Y`` its target-phase
  position) → :class:`ValidationTable`.
* :func:`compare_tables` contrasts pairs of fields (of one table or of two) group by group.
* :func:`write_validation` writes HDF5, CSV and markdown atomically; :func:`read_validation`
  reads the HDF5 back.

Conventions (DESIGN §2): fields ``grid.shape + (3,)`` in mm, LPS components ``(x, y, z)``,
voxel-centre samples on the reference grid; points ``(N, 3)`` LPS mm. Directions: **LR** is
x (+ = patient left), **AP** is y (+ = posterior), **SI** is z (+ = superior).

Groups
------
``lungs`` table
    ``all`` landmarks, each lung, and ``outside lungs`` (landmarks whose nearest voxel is in
    no lung; only when there are any).
``regions`` table
    Each lung split at the midpoints of its SI (z) and LR (x) extent (voxel centres, world
    mm) into ``upper-medial``, ``upper-lateral``, ``lower-medial``, ``lower-lateral``; the
    medial side faces the other lung(s) (with a single lung: its name says the side, ``left``
    lungs lie at +x, so their medial side is −x; otherwise the halves are named ``patient-left``
    / ``patient-right``).
``layers`` table
    Each lung's SI extent cut into ``n_layers`` equal-thickness layers, numbered from the base
    (1, inferior) to the apex (``n_layers``); landmarks beyond the extent join the end layers.

A landmark on a split plane or a layer boundary joins the upper / +x / more superior side.

Statistics per group (mm): for LR, AP and SI the mean and sd of the absolute error and the
mean and sd of the signed error (the bias); for the magnitude ``|e|`` the mean, sd and max.
The sd is the population sd (``ddof=0``). A group without landmarks keeps its row with
``n = 0`` and no statistics (None in :meth:`ValidationTable.as_dict`, NaN in HDF5, empty in CSV,
"—" in markdown).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid, sample_field
from voxlung.io.atomic import staging_dir
from voxlung.io.finite import check_finite
from voxlung.io.jsonio import to_json
from voxlung.io.outputs import check_output_file

__all__ = ["landmark_errors", "overall_errors", "lungs_from_masks", "ValidationTable", "ErrorStats",
           "Comparison", "compare_tables", "write_validation", "read_validation", "NO_MOTION",
           "TABLES", "DIRECTIONS", "REGIONS"]

#: name of the baseline row (``u = 0``)
NO_MOTION = "no motion"
#: the tables of a :class:`ValidationTable`, in order
TABLES = ("lungs", "regions", "layers")
#: directions and the LPS axis of each
DIRECTIONS = ("LR", "AP", "SI")
#: the four regions of each lung
REGIONS = ("upper-medial", "upper-lateral", "lower-medial", "lower-lateral")
#: group name of landmarks in no lung
OUTSIDE = "outside lungs"

_STAT_COLUMNS = tuple(f"{d}_{s}" for d in DIRECTIONS
                      for s in ("mean_abs", "sd_abs", "mean", "sd")) + (
    "magnitude_mean", "magnitude_sd", "magnitude_max")
_FORMAT = "voxlung-validation"
_FORMAT_VERSION = 1


# ------------------------------------------------------------------ statistics
@dataclass(frozen=True)
class ErrorStats:
    """Landmark error statistics of one group (mm).

    Attributes
    ----------
    n : int
        Number of landmarks.
    values : dict or None
        :data:`_STAT_COLUMNS` → mm: ``LR_mean_abs``, ``LR_sd_abs``, ``LR_mean`` (signed),
        ``LR_sd`` (signed), the same for AP and SI, ``magnitude_mean``, ``magnitude_sd``,
        ``magnitude_max``. None when ``n == 0``.
    """

    n: int
    values: dict | None

    @classmethod
    def of(cls, e: np.ndarray) -> ErrorStats:
        """Statistics of signed errors ``e`` ``(n, 3)`` mm (components LR, AP, SI)."""
        e = np.asarray(e, dtype=np.float64).reshape(-1, 3)
        if len(e) == 0:
            return cls(0, None)
        v = {}
        for a, d in enumerate(DIRECTIONS):
            ea = np.abs(e[:, a])
            v[f"{d}_mean_abs"] = float(ea.mean())
            v[f"{d}_sd_abs"] = float(ea.std())
            v[f"{d}_mean"] = float(e[:, a].mean())
            v[f"{d}_sd"] = float(e[:, a].std())
        mag = np.linalg.norm(e, axis=1)
        v["magnitude_mean"] = float(mag.mean())
        v["magnitude_sd"] = float(mag.std())
        v["magnitude_max"] = float(mag.max())
        return cls(int(len(e)), v)

    def get(self, column: str) -> float:
        """One statistic (NaN for an empty group)."""
        return float("nan") if self.values is None else self.values[column]


@dataclass(frozen=True)
class _Group:
    table: str
    lung: str
    group: str
    select: np.ndarray  # bool (N,)


@dataclass(frozen=True, eq=False)
class ValidationTable:
    """Landmark error tables of named displacement fields (see the module doc for the groups).

    Attributes
    ----------
    fields : tuple of str
        Field names, :data:`NO_MOTION` first.
    reference_mm, target_mm : ndarray ``(N, 3)``, LPS mm
        The landmarks ``X`` and their targets ``Y``.
    errors : dict of str → ndarray ``(N, 3)``
        Per-landmark signed error ``X + u(X) − Y`` (mm; LR, AP, SI) of each field.
    lung_of : ndarray of str ``(N,)``
        Lung of each landmark (``""``: in no lung).
    region_of : ndarray of str ``(N,)``
        Region (:data:`REGIONS`) of each landmark (``""`` outside the lungs).
    layer_of : ndarray of int ``(N,)``
        SI layer (1 = base … ``n_layers`` = apex; 0 outside the lungs).
    n_layers : int
    splits : dict
        Per lung: ``si_mid_mm``, ``lr_mid_mm`` (the region split planes), ``medial`` (``"+x"``
        or ``"-x"``, None if unknown), ``lateral_name``/``medial_name`` (the names used),
        ``z_base_mm``, ``z_apex_mm``, ``layer_edges_mm`` (``n_layers + 1`` values, base → apex),
        ``voxels``.
    rows : dict of str → list of (field, lung, group, ErrorStats)
        The three tables :data:`TABLES`.
    grid : dict
        :meth:`VoxelGrid.as_dict` of the fields' grid.
    notes : dict
        Free metadata the caller passed (loads, phases, E used …), kept in every output.
    """

    fields: tuple
    reference_mm: np.ndarray
    target_mm: np.ndarray
    errors: dict
    lung_of: np.ndarray
    region_of: np.ndarray
    layer_of: np.ndarray
    n_layers: int
    splits: dict
    rows: dict
    grid: dict
    notes: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of landmarks."""
        return int(len(self.reference_mm))

    @property
    def lungs(self) -> tuple:
        """Lung names, in the order given."""
        return tuple(self.splits)

    def stats(self, field_name: str, group: str = "all", *, table: str | None = None
              ) -> ErrorStats:
        """The statistics of ``field_name`` for ``group`` (e.g. ``"all"``, ``"right"``,
        ``"right upper-lateral"``, ``"right layer 1"``); ``table`` disambiguates."""
        for t in ([table] if table else TABLES):
            for f, _lung, g, s in self.rows[t]:
                if f == field_name and g == group:
                    return s
        groups = sorted({g for t in TABLES for _f, _l, g, _s in self.rows[t]})
        raise KeyError(f"no row for field {field_name!r} and group {group!r}; fields: "
                       f"{list(self.fields)}; groups: {groups}")

    def summary_lines(self, group: str = "all") -> list[str]:
        """One line per field for ``group``: mean ± sd of the 3D error and per direction, mm
        (for a command's or a report's summary)."""
        out = []
        for f in self.fields:
            s = self.stats(f, group)
            if s.values is None:
                out.append(f"{f}: no landmarks in {group}")
                continue
            v = s.values
            out.append(f"{f}: {v['magnitude_mean']:.2f} ± {v['magnitude_sd']:.2f} mm (n={s.n}; "
                       + ", ".join(f"{d} {v[f'{d}_mean_abs']:.2f}" for d in DIRECTIONS) + ")")
        return out

    def as_dict(self) -> dict:
        """Plain, strict-JSON-serialisable data (empty groups: statistics None)."""
        tables = {}
        for t in TABLES:
            tables[t] = [{"field": f, "lung": lung, "group": g, "n": s.n,
                          **({c: None for c in _STAT_COLUMNS} if s.values is None
                             else dict(s.values))}
                         for f, lung, g, s in self.rows[t]]
        return {"units": "mm", "n_landmarks": self.n, "fields": list(self.fields),
                "lungs": list(self.lungs), "n_layers": self.n_layers,
                "error": "X + u(X) - target; LR = x (+left), AP = y (+posterior), "
                         "SI = z (+superior), LPS mm",
                "splits": self.splits, "tables": tables, "grid": self.grid,
                "notes": self.notes}

    def to_markdown(self, *, title: str = "Landmark errors") -> str:
        """Readable markdown: one table per :data:`TABLES` entry, cells ``mean ± sd`` of the
        absolute error per direction and of the magnitude, in mm."""
        lines = [f"# {title}", "",
                 f"{self.n} landmarks; error = X + u(X) − target (mm): mean ± sd of |error| "
                 "per direction (LR = x, AP = y, SI = z, LPS) and of the 3D magnitude; "
                 f"\"{NO_MOTION}\" is u = 0.", ""]
        if self.notes:
            lines += [f"- {k}: {_short(v)}" for k, v in self.notes.items()] + [""]
        heads = {"lungs": "Per lung", "regions": "Per region (split at each lung's SI and LR "
                 "midpoints)", "layers": f"Per SI layer ({self.n_layers} per lung, 1 = base)"}
        for t in TABLES:
            lines += [f"## {heads[t]}", "",
                      "| group | field | n | LR | AP | SI | 3D | max 3D |",
                      "|---|---|---:|---:|---:|---:|---:|---:|"]
            for f, _lung, g, s in _by_group(self.rows[t]):
                lines.append(f"| {g} | {f} | {s.n} | " + " | ".join(_cells(s)) + " |")
            lines.append("")
        lines += ["## Region split planes and layers (mm)", "",
                  "| lung | SI midpoint z | LR midpoint x | medial side | base z | apex z |",
                  "|---|---:|---:|---|---:|---:|"]
        for lung, sp in self.splits.items():
            lines.append(f"| {lung} | {sp['si_mid_mm']:.1f} | {sp['lr_mid_mm']:.1f} | "
                         f"{sp['medial'] or 'unknown'} | {sp['z_base_mm']:.1f} | "
                         f"{sp['z_apex_mm']:.1f} |")
        return "\n".join(lines) + "\n"

    def csv_tables(self) -> dict[str, str]:
        """Tidy long CSV text per table: one row per (field, group, statistic)."""
        out = {}
        for t in TABLES:
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["table", "field", "lung", "group", "n", "direction", "mean_abs_mm",
                        "sd_abs_mm", "mean_mm", "sd_mm", "max_mm"])
            for f, lung, g, s in self.rows[t]:
                for d in DIRECTIONS:
                    w.writerow([t, f, lung, g, s.n, d] + [_num(s, f"{d}_{c}") for c in
                                                          ("mean_abs", "sd_abs", "mean", "sd")]
                               + [""])
                w.writerow([t, f, lung, g, s.n, "magnitude", _num(s, "magnitude_mean"),
                            _num(s, "magnitude_sd"), "", "", _num(s, "magnitude_max")])
            out[t] = buf.getvalue()
        return out


def _short(v) -> str:
    s = v if isinstance(v, str) else to_json(v, indent=None, what="validation notes")
    return s if len(s) <= 200 else s[:197] + "..."


def _num(s: ErrorStats, c: str) -> str:
    return "" if s.values is None else repr(s.values[c])


def _cells(s: ErrorStats) -> list[str]:
    if s.values is None:
        return ["—"] * 5
    v = s.values
    return ([f"{v[f'{d}_mean_abs']:.2f} ± {v[f'{d}_sd_abs']:.2f}" for d in DIRECTIONS]
            + [f"{v['magnitude_mean']:.2f} ± {v['magnitude_sd']:.2f}",
               f"{v['magnitude_max']:.2f}"])


def _by_group(rows):
    """Rows ordered by group (first appearance), fields in their order within a group."""
    order = {}
    for _f, _l, g, _s in rows:
        order.setdefault(g, len(order))
    return sorted(rows, key=lambda r: order[r[2]])


# ------------------------------------------------------------------ input checks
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


def _region_names(sp: dict) -> tuple[str, str, str, str]:
    """Names of (upper, +x half), (upper, -x half), (lower, +x), (lower, -x)."""
    if sp["medial"] == "+x":
        plus, minus = "medial", "lateral"
    elif sp["medial"] == "-x":
        plus, minus = "lateral", "medial"
    else:
        plus, minus = "patient-left", "patient-right"
    return (f"upper-{plus}", f"upper-{minus}", f"lower-{plus}", f"lower-{minus}")


# ------------------------------------------------------------------ public API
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
        (:func:`voxlung.registration.diagnostics.sample_field`).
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
    arrays = {}
    for name, value in fields.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise InputError(f"field name {name!r} must be a non-empty string without '/'")
        if name == NO_MOTION:
            raise InputError(f"field name {NO_MOTION!r} is the baseline's; choose another")
        arrays[name] = _field_array(name, value, grid)
    masks = _lung_masks(lungs, grid)

    # -- assignment of landmarks to lungs, regions and layers
    ijk = np.clip(np.rint(idx).astype(np.int64), 0, np.array(grid.shape[::-1]) - 1)
    lung_of = np.full(len(X), "", dtype=object)
    for name, m in masks.items():
        lung_of[m[ijk[:, 2], ijk[:, 1], ijk[:, 0]]] = name
    if len(masks) >= 2:
        centres = [float(grid.world_from_index(np.argwhere(m)[:, ::-1].astype(float))[:, 0]
                         .mean()) for m in masks.values()]
        midline = 0.5 * (min(centres) + max(centres))
    else:
        midline = None
    splits = {name: _split(name, m, grid, midline, n_layers) for name, m in masks.items()}
    region_of = np.full(len(X), "", dtype=object)
    layer_of = np.zeros(len(X), dtype=np.int64)
    for name, sp in splits.items():
        sel = lung_of == name
        up = X[:, 2] >= sp["si_mid_mm"]
        plus = X[:, 0] >= sp["lr_mid_mm"]
        up_p, up_m, lo_p, lo_m = _region_names(sp)
        for mask_r, rname in ((up & plus, up_p), (up & ~plus, up_m), (~up & plus, lo_p),
                              (~up & ~plus, lo_m)):
            region_of[sel & mask_r] = rname
        dz = (sp["z_apex_mm"] - sp["z_base_mm"]) / n_layers
        if dz > 0:
            k = np.floor((X[:, 2] - sp["z_base_mm"]) / dz).astype(np.int64)
        else:  # a one-slice lung: every landmark in the first layer
            k = np.zeros(len(X), dtype=np.int64)
        layer_of[sel] = np.clip(k[sel], 0, n_layers - 1) + 1

    errors = {NO_MOTION: X - Y}
    for name, u in arrays.items():
        errors[name] = X + sample_field(u, grid, X) - Y
    table = _tabulate(errors, lung_of, region_of, layer_of, splits, n_layers)
    return ValidationTable(fields=tuple(errors), reference_mm=X, target_mm=Y, errors=errors,
                           lung_of=lung_of.astype(str), region_of=region_of.astype(str),
                           layer_of=layer_of, n_layers=n_layers, splits=splits, rows=table,
                           grid=grid.as_dict(), notes=dict(notes or {}))


def _groups(lung_of, region_of, layer_of, splits, n_layers) -> list[_Group]:
    N = len(lung_of)
    gs = [_Group("lungs", "all", "all", np.ones(N, dtype=bool))]
    for name in splits:
        gs.append(_Group("lungs", name, name, lung_of == name))
    outside = lung_of == ""
    if outside.any():
        gs.append(_Group("lungs", "", OUTSIDE, outside))
    for name, sp in splits.items():
        up_p, up_m, lo_p, lo_m = _region_names(sp)
        # upper before lower, medial (or patient-right) before lateral, as in REGIONS
        for r in sorted((up_p, up_m, lo_p, lo_m), key=_region_order):
            gs.append(_Group("regions", name, f"{name} {r}", (lung_of == name) & (region_of == r)))
    for name in splits:
        for k in range(1, n_layers + 1):
            gs.append(_Group("layers", name, f"{name} layer {k}",
                             (lung_of == name) & (layer_of == k)))
    return gs


def _region_order(r: str) -> tuple[bool, bool]:
    return (r.startswith("lower"), not r.endswith(("medial", "patient-right")))


def _tabulate(errors, lung_of, region_of, layer_of, splits, n_layers) -> dict:
    rows = {t: [] for t in TABLES}
    for g in _groups(lung_of, region_of, layer_of, splits, n_layers):
        for f, e in errors.items():
            rows[g.table].append((f, g.lung, g.group, ErrorStats.of(e[g.select])))
    return rows


# ------------------------------------------------------------------ comparisons
@dataclass(frozen=True)
class Comparison:
    """Differences ``b − a`` of landmark errors between pairs of fields, group by group.

    Attributes
    ----------
    pairs : tuple of (label, field_a, field_b)
    rows : list of dict
        Per pair and group (of every table): ``label``, ``table``, ``group``, ``n``,
        ``d_<LR|AP|SI>_mean_abs`` and ``d_magnitude_mean`` (mm; negative = ``b`` is better),
        and when both tables share their landmarks, the paired ``paired_mean`` / ``paired_sd``
        of ``|e_b| − |e_a|`` per landmark, and ``b_better`` (landmarks where ``|e_b| < |e_a|``).
    paired : bool
        Whether the two tables hold the same landmarks (paired statistics available).
    """

    pairs: tuple
    rows: list
    paired: bool

    def as_dict(self) -> dict:
        return {"units": "mm", "difference": "b - a (negative: b has the smaller error)",
                "pairs": [list(p) for p in self.pairs], "paired": self.paired,
                "rows": self.rows}

    def to_markdown(self, *, title: str = "Contrasts") -> str:
        lines = [f"# {title}", "",
                 "Difference b − a of the mean |error| (mm; negative: b is better)"
                 + ("; paired: mean ± sd of |e_b| − |e_a| per landmark and the count where b "
                    "is better." if self.paired else "."), ""]
        for label, fa, fb in self.pairs:
            lines += [f"## {label}: {fb} − {fa}", "",
                      "| table | group | n | ΔLR | ΔAP | ΔSI | Δ3D |"
                      + (" paired Δ3D | b better |" if self.paired else ""),
                      "|---|---|---:|---:|---:|---:|---:|" + ("---:|---:|" if self.paired else "")]
            for r in self.rows:
                if r["label"] != label:
                    continue
                cells = [_signed(r[f"d_{d}_mean_abs"]) for d in DIRECTIONS]
                cells.append(_signed(r["d_magnitude_mean"]))
                if self.paired:
                    cells.append("—" if r["paired_mean"] is None else
                                 f"{r['paired_mean']:+.2f} ± {r['paired_sd']:.2f}")
                    cells.append(f"{r['b_better']}/{r['n']}")
                lines.append(f"| {r['table']} | {r['group']} | {r['n']} | "
                             + " | ".join(cells) + " |")
            lines.append("")
        return "\n".join(lines) + "\n"

    def csv_text(self) -> str:
        cols = ["label", "field_a", "field_b", "table", "group", "n"] + [
            f"d_{d}_mean_abs_mm" for d in DIRECTIONS] + ["d_magnitude_mean_mm"]
        if self.paired:
            cols += ["paired_mean_mm", "paired_sd_mm", "b_better"]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for r in self.rows:
            vals = [r["label"], r["field_a"], r["field_b"], r["table"], r["group"], r["n"]]
            vals += [_opt(r[f"d_{d}_mean_abs"]) for d in DIRECTIONS]
            vals.append(_opt(r["d_magnitude_mean"]))
            if self.paired:
                vals += [_opt(r["paired_mean"]), _opt(r["paired_sd"]), r["b_better"]]
            w.writerow(vals)
        return buf.getvalue()


def _signed(v) -> str:
    return "—" if v is None else f"{v:+.2f}"


def _opt(v) -> str:
    return "" if v is None else repr(v)


def _pairs(names, a: ValidationTable, b: ValidationTable) -> list[tuple[str, str, str]]:
    if names is None:
        common = [f for f in a.fields if f in b.fields and f != NO_MOTION]
        if a is b:
            raise InputError("compare_tables(t, t) needs names: pairs (field_a, field_b) of "
                             f"the table's fields {list(a.fields)}")
        names = common
    if isinstance(names, Mapping):
        items = [(str(k), *v) for k, v in names.items()]
    else:
        items = []
        for p in names:
            if isinstance(p, str):
                items.append((p, p, p))
            else:
                fa, fb = p
                items.append((f"{fb} vs {fa}", fa, fb))
    for label, fa, fb in items:
        for f, t, which in ((fa, a, "a"), (fb, b, "b")):
            if f not in t.fields:
                raise InputError(f"comparison {label!r}: table {which} has no field {f!r}; "
                                 f"it has {list(t.fields)}")
    if not items:
        raise InputError("no fields to compare: the tables share no field")
    return items


def _same_landmarks(a: ValidationTable, b: ValidationTable) -> bool:
    return (a.n == b.n and np.array_equal(a.reference_mm, b.reference_mm)
            and np.array_equal(a.target_mm, b.target_mm)
            and np.array_equal(a.lung_of, b.lung_of) and np.array_equal(a.region_of, b.region_of)
            and np.array_equal(a.layer_of, b.layer_of))


def compare_tables(a: ValidationTable, b: ValidationTable, names=None) -> Comparison:
    """Contrast fields group by group: ``b − a`` of the mean absolute errors.

    The seed's contrasts are one table holding both variants, compared with itself:
    ``compare_tables(t, t, [("homogeneous", "heterogeneous"), ("no gravity", "gravity")])``.
    Two tables of two runs compare their like-named fields: ``compare_tables(run1, run2)``.

    Parameters
    ----------
    a, b : ValidationTable
        May be the same table. Groups are matched by name; a group missing from ``b`` is
        skipped.
    names : None, sequence or mapping
        ``None``: every field both tables hold (not the baseline; ``a`` and ``b`` must differ).
        A sequence of field names (the same field in both) and/or pairs ``(field_a,
        field_b)``; or a mapping ``label → (field_a, field_b)``.

    Returns
    -------
    Comparison
        With paired per-landmark statistics when both tables hold the same landmarks.

    Raises
    ------
    InputError
        A named field is missing from its table, or there is nothing to compare.
    """
    pairs = _pairs(names, a, b)
    paired = _same_landmarks(a, b)
    rows = []
    for label, fa, fb in pairs:
        for t in TABLES:
            stats_b = {g: s for f, _l, g, s in b.rows[t] if f == fb}
            for f, _lung, g, sa in a.rows[t]:
                if f != fa or g not in stats_b:
                    continue
                sb = stats_b[g]
                r = {"label": label, "field_a": fa, "field_b": fb, "table": t, "group": g,
                     "n": sa.n if paired else min(sa.n, sb.n)}
                empty = sa.values is None or sb.values is None
                for c in [f"{d}_mean_abs" for d in DIRECTIONS] + ["magnitude_mean"]:
                    r[f"d_{c}"] = None if empty else sb.values[c] - sa.values[c]
                if paired:
                    sel = _group_select(a, t, g)
                    d = (np.linalg.norm(b.errors[fb][sel], axis=1)
                         - np.linalg.norm(a.errors[fa][sel], axis=1))
                    r["paired_mean"] = float(d.mean()) if d.size else None
                    r["paired_sd"] = float(d.std()) if d.size else None
                    r["b_better"] = int(np.count_nonzero(d < 0))
                rows.append(r)
    return Comparison(tuple(pairs), rows, paired)


def _group_select(t: ValidationTable, table: str, group: str) -> np.ndarray:
    for g in _groups(t.lung_of, t.region_of, t.layer_of, t.splits, t.n_layers):
        if g.table == table and g.group == group:
            return g.select
    raise KeyError(group)  # groups come from the same table: a bug if reached


# ------------------------------------------------------------------ writers
def _output_names(stem: str, comparisons) -> list[str]:
    names = [f"{stem}.h5", f"{stem}.md"] + [f"{stem}_{t}.csv" for t in TABLES]
    if comparisons:
        names.append(f"{stem}_contrasts.csv")
    return names


def write_validation(table: ValidationTable, folder: str | Path, *, stem: str = "validation",
                     comparisons: Sequence[Comparison] = (), overwrite: bool = True
                     ) -> dict[str, Path]:
    """Write the tables as HDF5, CSV and markdown into ``folder``, all or nothing.

    Files: ``<stem>.h5`` (see :func:`read_validation`: one dataset per table under
    ``/tables``, per-landmark errors under ``/errors``, attributes for units, splits, grid and
    notes), ``<stem>_<table>.csv`` per table (tidy long format, mm), ``<stem>_contrasts.csv``
    (with ``comparisons``) and ``<stem>.md`` (:meth:`ValidationTable.to_markdown` followed by
    each comparison's markdown).

    Parameters
    ----------
    table : ValidationTable
    folder : str or Path
        Created if needed; may hold other files (a report folder).
    stem : str
        File name stem.
    comparisons : sequence of Comparison
    overwrite : bool
        Whether existing files of these names may be replaced.

    Returns
    -------
    dict
        ``"h5"``, ``"md"``, ``"csv_<table>"`` (and ``"csv_contrasts"``) → path.

    Raises
    ------
    OutputPathError
        The folder cannot be written or a file exists without ``overwrite`` (checked first).
    InputError
        A bad stem or a non-finite number in the notes; nothing is written then.
    """
    if not isinstance(table, ValidationTable):
        raise InputError(f"table must be a ValidationTable, got {type(table).__name__}")
    if not isinstance(stem, str) or not stem or "/" in stem or stem.startswith("."):
        raise InputError(f"stem {stem!r} must be a plain file name stem")
    comparisons = tuple(comparisons)
    for c in comparisons:
        if not isinstance(c, Comparison):
            raise InputError(f"comparisons must be Comparison objects, got {type(c).__name__}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        from voxlung.errors import OutputPathError

        raise OutputPathError(f"validation folder {folder} is a file; give a folder name")
    names = _output_names(stem, comparisons)
    for nm in names:
        check_output_file(folder / nm, what="validation output", overwrite=overwrite)
    # everything that can fail on content is prepared before the first byte is written
    md = table.to_markdown()
    for c in comparisons:
        md += "\n" + c.to_markdown()
    csvs = table.csv_tables()
    attrs_json = {"splits": to_json(table.splits, indent=None, what="validation splits"),
                  "grid": to_json(table.grid, indent=None, what="validation grid"),
                  "notes": to_json(table.notes, indent=None, what="validation notes"),
                  "comparisons": to_json([c.as_dict() for c in comparisons], indent=None,
                                         what="validation comparisons")}
    paths = {"h5": folder / f"{stem}.h5", "md": folder / f"{stem}.md"}
    with staging_dir(folder / f"{stem}.h5") as tmp:
        _write_h5(tmp / f"{stem}.h5", table, attrs_json)
        (tmp / f"{stem}.md").write_text(md, encoding="utf-8")
        for t, text in csvs.items():
            (tmp / f"{stem}_{t}.csv").write_text(text, encoding="utf-8")
            paths[f"csv_{t}"] = folder / f"{stem}_{t}.csv"
        if comparisons:
            text = "".join(c.csv_text() if i == 0 else c.csv_text().split("\n", 1)[1]
                           for i, c in enumerate(comparisons))
            (tmp / f"{stem}_contrasts.csv").write_text(text, encoding="utf-8")
            paths["csv_contrasts"] = folder / f"{stem}_contrasts.csv"
    return paths


def _table_dtype():
    import h5py

    s = h5py.string_dtype("utf-8")
    return np.dtype([("field", s), ("lung", s), ("group", s), ("n", np.int64)]
                    + [(c, np.float64) for c in _STAT_COLUMNS])


def _write_h5(path: Path, table: ValidationTable, attrs_json: dict) -> None:
    import h5py

    from voxlung.version import __version__

    dt = _table_dtype()
    with h5py.File(path, "w") as f:
        f.attrs["format"] = _FORMAT
        f.attrs["format_version"] = _FORMAT_VERSION
        f.attrs["voxlung"] = __version__
        f.attrs["units"] = "mm"
        f.attrs["n_layers"] = table.n_layers
        f.attrs["fields"] = json.dumps(list(table.fields))
        for k, v in attrs_json.items():
            f.attrs[k] = v
        g = f.create_group("tables")
        for t in TABLES:
            arr = np.zeros(len(table.rows[t]), dtype=dt)
            for i, (fn, lung, grp, s) in enumerate(table.rows[t]):
                arr[i]["field"] = fn
                arr[i]["lung"] = lung
                arr[i]["group"] = grp
                arr[i]["n"] = s.n
                for c in _STAT_COLUMNS:
                    arr[i][c] = s.get(c)
            ds = g.create_dataset(t, data=arr)
            ds.attrs["units"] = json.dumps({"n": "1", **{c: "mm" for c in _STAT_COLUMNS}})
            ds.attrs["empty_groups"] = "rows with n = 0 hold NaN statistics"
        lm = f.create_group("landmarks")
        for name, arr in (("reference_mm", table.reference_mm), ("target_mm", table.target_mm)):
            ds = lm.create_dataset(name, data=arr)
            ds.attrs["units"] = "mm"
            ds.attrs["frame"] = "LPS"
        sdt = h5py.string_dtype("utf-8")
        lm.create_dataset("lung", data=np.array(list(table.lung_of), dtype=object), dtype=sdt)
        lm.create_dataset("region", data=np.array(list(table.region_of), dtype=object),
                          dtype=sdt)
        lm.create_dataset("layer", data=table.layer_of)
        eg = f.create_group("errors")
        for i, (name, e) in enumerate(table.errors.items()):
            ds = eg.create_dataset(f"{i:03d}", data=e)
            ds.attrs["field"] = name
            ds.attrs["units"] = "mm"
            ds.attrs["components"] = "LR (x), AP (y), SI (z): X + u(X) - target"


def read_validation(path: str | Path) -> ValidationTable:
    """Read a ``<stem>.h5`` written by :func:`write_validation` back into a table.

    Raises
    ------
    InputError
        Missing file, not HDF5, or not a voxlung validation file.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such validation file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not an HDF5 file ({exc})") from None
    with f:
        if f.attrs.get("format") != _FORMAT:
            raise InputError(f"{path}: not a voxlung validation file (format attribute "
                             f"{f.attrs.get('format')!r}, expected {_FORMAT!r})")
        fields = tuple(json.loads(f.attrs["fields"]))
        splits = json.loads(f.attrs["splits"])
        grid = json.loads(f.attrs["grid"])
        notes = json.loads(f.attrs["notes"])
        n_layers = int(f.attrs["n_layers"])
        rows = {}
        for t in TABLES:
            arr = f["tables"][t][()]
            rows[t] = []
            for r in arr:
                n = int(r["n"])
                vals = None if n == 0 else {c: float(r[c]) for c in _STAT_COLUMNS}
                rows[t].append((_dec(r["field"]), _dec(r["lung"]), _dec(r["group"]),
                                ErrorStats(n, vals)))
        X = f["landmarks/reference_mm"][()]
        Y = f["landmarks/target_mm"][()]
        lung_of = np.array([_dec(s) for s in f["landmarks/lung"][()]], dtype=str)
        region_of = np.array([_dec(s) for s in f["landmarks/region"][()]], dtype=str)
        layer_of = f["landmarks/layer"][()].astype(np.int64)
        errors = {}
        for key in sorted(f["errors"]):
            ds = f["errors"][key]
            name = ds.attrs["field"]
            errors[_dec(name)] = ds[()]
    return ValidationTable(fields=fields, reference_mm=X, target_mm=Y, errors=errors,
                           lung_of=lung_of, region_of=region_of, layer_of=layer_of,
                           n_layers=n_layers, splits=splits, rows=rows, grid=grid, notes=notes)


def _dec(v) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def overall_errors(tab) -> dict:
    """Field → {"mean", "sd", "max"} of the 3-D landmark error over all landmarks, mm."""
    out = {}
    for f in tab.fields:
        st = tab.stats(f, "all")
        out[f] = {"mean": st.get("magnitude_mean"), "sd": st.get("magnitude_sd"),
                  "max": st.get("magnitude_max")}
    return out
