"""The landmark error tables: statistics per group, and the table that holds them.

:class:`ValidationTable` holds the per-landmark errors of every field and the three tables of
:data:`TABLES` (rows ``(field, lung, group, ErrorStats)``) with their markdown and CSV
renderings; :func:`landmark_groups` and :func:`tabulate` build the rows from each landmark's
lung, region and layer (:func:`voxlung.validation.landmark_errors` assigns them).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import UnknownNameError
from voxlung.io.jsonio import to_json

__all__ = ["ErrorStats", "ValidationTable", "Group", "landmark_groups", "tabulate",
           "region_names", "overall_errors", "NO_MOTION", "TABLES", "DIRECTIONS", "REGIONS",
           "OUTSIDE", "STAT_COLUMNS"]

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

#: the statistics of each group, mm (see :class:`ErrorStats`)
STAT_COLUMNS = tuple(f"{d}_{s}" for d in DIRECTIONS
                      for s in ("mean_abs", "sd_abs", "mean", "sd")) + (
    "magnitude_mean", "magnitude_sd", "magnitude_max")


@dataclass(frozen=True)
class ErrorStats:
    """Landmark error statistics of one group (mm).

    Attributes
    ----------
    n : int
        Number of landmarks.
    values : dict or None
        :data:`STAT_COLUMNS` → mm: ``LR_mean_abs``, ``LR_sd_abs``, ``LR_mean`` (signed),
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
class Group:
    """One row group of a table: its landmarks ``select`` (bool, ``(N,)``)."""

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
        :meth:`voxlung.grid.VoxelGrid.as_dict` of the fields' grid.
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
        raise UnknownNameError(f"no row for field {field_name!r} and group {group!r}; fields: "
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
                          **({c: None for c in STAT_COLUMNS} if s.values is None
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


def region_names(sp: dict) -> tuple[str, str, str, str]:
    """Names of (upper, +x half), (upper, -x half), (lower, +x), (lower, -x)."""
    if sp["medial"] == "+x":
        plus, minus = "medial", "lateral"
    elif sp["medial"] == "-x":
        plus, minus = "lateral", "medial"
    else:
        plus, minus = "patient-left", "patient-right"
    return (f"upper-{plus}", f"upper-{minus}", f"lower-{plus}", f"lower-{minus}")


def landmark_groups(lung_of, region_of, layer_of, splits, n_layers) -> list[Group]:
    """The groups of the three tables, in table order, from each landmark's lung, region and
    layer (see :mod:`voxlung.validation` for the groups)."""
    N = len(lung_of)
    gs = [Group("lungs", "all", "all", np.ones(N, dtype=bool))]
    for name in splits:
        gs.append(Group("lungs", name, name, lung_of == name))
    outside = lung_of == ""
    if outside.any():
        gs.append(Group("lungs", "", OUTSIDE, outside))
    for name, sp in splits.items():
        up_p, up_m, lo_p, lo_m = region_names(sp)
        # upper before lower, medial (or patient-right) before lateral, as in REGIONS
        for r in sorted((up_p, up_m, lo_p, lo_m), key=_region_order):
            gs.append(Group("regions", name, f"{name} {r}", (lung_of == name) & (region_of == r)))
    for name in splits:
        for k in range(1, n_layers + 1):
            gs.append(Group("layers", name, f"{name} layer {k}",
                             (lung_of == name) & (layer_of == k)))
    return gs


def _region_order(r: str) -> tuple[bool, bool]:
    return (r.startswith("lower"), not r.endswith(("medial", "patient-right")))


def tabulate(errors, lung_of, region_of, layer_of, splits, n_layers) -> dict:
    """The rows of :attr:`ValidationTable.rows`: ``(field, lung, group, ErrorStats)`` per group
    and field, errors ``(N, 3)`` mm per field."""
    rows = {t: [] for t in TABLES}
    for g in landmark_groups(lung_of, region_of, layer_of, splits, n_layers):
        for f, e in errors.items():
            rows[g.table].append((f, g.lung, g.group, ErrorStats.of(e[g.select])))
    return rows


def overall_errors(tab) -> dict:
    """Field → {"mean", "sd", "max"} of the 3-D landmark error over all landmarks, mm."""
    out = {}
    for f in tab.fields:
        st = tab.stats(f, "all")
        out[f] = {"mean": st.get("magnitude_mean"), "sd": st.get("magnitude_sd"),
                  "max": st.get("magnitude_max")}
    return out
