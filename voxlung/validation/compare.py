"""Contrasts between fields of landmark tables: ``b − a`` group by group, paired per landmark."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from voxlung.errors import InputError
from voxlung.validation.tables import (
    DIRECTIONS,
    NO_MOTION,
    TABLES,
    ValidationTable,
    landmark_groups,
)

__all__ = ["Comparison", "compare_tables"]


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
    for g in landmark_groups(t.lung_of, t.region_of, t.layer_of, t.splits, t.n_layers):
        if g.table == table and g.group == group:
            return g.select
    raise KeyError(group)  # groups come from the same table: a bug if reached

