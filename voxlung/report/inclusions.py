"""Inclusion contrasts: how much of a phantom's stiff and soft inclusions E* recovers.

For each inclusion (a ball: centre in LPS mm, radius in mm) the *contrast* of a modulus map
is the mean E over the ball's lung voxels divided by the mean E over a shell of lung around
it (``radius < d ≤ radius + shell_mm``, the other inclusions' balls excluded). The same
rule applied to the truth and to E* gives the true and the recovered contrast; the fraction
recovered, ``ln(recovered) / ln(true)``, says how much of the inclusion the inverse found
(1: all, 0: none, negative: the wrong sign), alike for stiff and soft inclusions. A map that
is ``c`` inside a ball and constant around it has contrast ``c`` exactly.

Files (:func:`write_inclusions`, in the chain's run folder)::

    inclusions.csv               one row per inclusion: true and recovered contrast, mean E
                                 inside and outside (Pa), voxel counts
    E_inclusions.png             truth E beside E* on a coronal cut through each inclusion
                                 (the balls outlined), one log colour scale
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.inverse.uncertainty import SHELL_MM, inclusion_intervals, inclusion_regions
from voxlung.io.atomic import staging_dir, write_text_atomic

__all__ = ["inclusion_contrasts", "inclusion_intervals", "scale_free_error", "inclusions_markdown",
           "write_inclusions", "chain_inclusions", "chain_inclusion_files",
           "chain_inclusions_md", "INCLUSION_FILES", "SHELL_MM"]

#: files :func:`write_inclusions` writes
INCLUSION_FILES = ("inclusions.csv", "E_inclusions.png")

_COLUMNS = ("name", "kind", "lung", "centre_x_mm", "centre_y_mm", "centre_z_mm", "radius_mm",
            "nominal_contrast", "true_contrast", "recovered_contrast", "recovered_over_true",
            "fraction_recovered",
            "E_true_inside_Pa", "E_true_outside_Pa", "E_star_inside_Pa", "E_star_outside_Pa",
            "voxels_inside", "voxels_outside")


def inclusion_contrasts(E_star: np.ndarray, E_true: np.ndarray, grid: VoxelGrid,
                        lungs: np.ndarray, inclusions, *,
                        shell_mm: float = SHELL_MM) -> list[dict]:
    """The true and recovered contrast of each inclusion.

    Parameters
    ----------
    E_star, E_true : ndarray ``grid.shape``, Pa
        The estimated and the true Young's modulus.
    grid : VoxelGrid
    lungs : bool ndarray ``grid.shape``
        Only lung voxels count.
    inclusions : sequence of dict
        Each with ``name``, ``centre_mm`` (LPS, ``(x, y, z)``), ``radius_mm`` and optionally
        ``kind``, ``lung``, ``contrast`` (the nominal one)
        (:attr:`voxlung.phantom.Phantom.inclusions`).
    shell_mm : float
        Thickness of the comparison shell, mm (> 0).

    Returns
    -------
    list of dict
        Per inclusion: the keys of ``inclusions.csv`` (``true_contrast``,
        ``recovered_contrast``, ``recovered_over_true``, ``fraction_recovered`` =
        ``ln(recovered) / ln(true)``, mean E inside / outside in Pa, voxel counts); contrasts
        are None where the ball or its shell has no lung voxel (the fraction also where the
        true contrast is 1).
    """
    from voxlung.errors import InputError

    if not (np.isfinite(shell_mm) and shell_mm > 0):
        raise InputError(f"shell_mm must be > 0 mm, got {shell_mm!r}")
    lungs = np.asarray(lungs, dtype=bool)
    grid.check_array(E_star, "E_star")
    grid.check_array(E_true, "E_true")
    rows = []
    regions = inclusion_regions(grid, lungs, inclusions, shell_mm)
    for inc, (inside, shell) in zip(inclusions, regions, strict=True):
        c = [float(v) for v in inc["centre_mm"]]
        row = {"name": inc["name"], "kind": inc.get("kind", ""), "lung": inc.get("lung", ""),
               "centre_x_mm": c[0], "centre_y_mm": c[1], "centre_z_mm": c[2],
               "radius_mm": float(inc["radius_mm"]),
               "nominal_contrast": inc.get("contrast"),
               "voxels_inside": int(inside.sum()), "voxels_outside": int(shell.sum())}
        ok = inside.any() and shell.any()
        for tag, E in (("true", E_true), ("star", E_star)):
            E = np.asarray(E, dtype=np.float64)
            row[f"E_{tag}_inside_Pa"] = float(E[inside].mean()) if inside.any() else None
            row[f"E_{tag}_outside_Pa"] = float(E[shell].mean()) if shell.any() else None
        row["true_contrast"] = (row["E_true_inside_Pa"] / row["E_true_outside_Pa"]
                                if ok else None)
        row["recovered_contrast"] = (row["E_star_inside_Pa"] / row["E_star_outside_Pa"]
                                     if ok else None)
        row["recovered_over_true"] = (row["recovered_contrast"] / row["true_contrast"]
                                      if ok else None)
        lt = np.log(row["true_contrast"]) if ok else 0.0
        row["fraction_recovered"] = (float(np.log(row["recovered_contrast"]) / lt)
                                     if ok and lt != 0.0 else None)
        rows.append({k: row[k] for k in _COLUMNS})
    return rows


def scale_free_error(E_star: np.ndarray, E_true: np.ndarray, lungs: np.ndarray) -> dict:
    """E*'s error once its overall scale is taken out (the scale follows the assumed load).

    Returns
    -------
    dict
        ``scale``: ``s = exp(median(log(E_true / E*)))`` over the lungs (dimensionless, the
        factor E* is off by overall); ``median_relative_error``: the median of
        ``|s E* − E_true| / E_true`` over the lungs.
    """
    lungs = np.asarray(lungs, dtype=bool)
    a = np.asarray(E_star, dtype=np.float64)[lungs]
    b = np.asarray(E_true, dtype=np.float64)[lungs]
    s = float(np.exp(np.median(np.log(b / a))))
    return {"scale": s, "median_relative_error": float(np.median(np.abs(s * a - b) / b))}


def _sig(v, nd=3) -> str:
    return "—" if v is None else f"{v:.{nd}g}"


def inclusions_markdown(rows: list[dict], scale_free: dict | None = None,
                        intervals: list[dict] | None = None) -> list[str]:
    """The ``## Inclusions`` section of a report: the contrast table and what it means
    (``intervals``: :func:`inclusion_intervals`, the posterior's, where it was computed)."""
    L = ["## Inclusions", "",
         f"Contrast: mean E over each inclusion's lung voxels over the mean E in a "
         f"{SHELL_MM:g} mm shell of lung around it (other inclusions excluded), for the "
         "phantom's truth and for E* (1 = no contrast). Fraction recovered: ln(recovered) / "
         "ln(true), 1 when the inverse found all of it, 0 when none. Table: inclusions.csv; "
         "figure: E_inclusions.png.", "",
         "| inclusion | centre (mm, LPS) | radius (mm) | true contrast | recovered contrast | "
         "fraction recovered | mean E inside, truth / E* (Pa) | mean E outside, truth / E* "
         "(Pa) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['name']} | ({r['centre_x_mm']:g}, {r['centre_y_mm']:g}, "
                 f"{r['centre_z_mm']:g}) | {r['radius_mm']:g} | {_sig(r['true_contrast'])} | "
                 f"{_sig(r['recovered_contrast'])} | {_sig(r['fraction_recovered'], 2)} | "
                 f"{_sig(r['E_true_inside_Pa'])} / {_sig(r['E_star_inside_Pa'])} | "
                 f"{_sig(r['E_true_outside_Pa'])} / {_sig(r['E_star_outside_Pa'])} |")
    L.append("")
    if intervals:
        from voxlung.inverse.uncertainty import BOUND_RULE

        level = next((v["level"] for v in intervals if v.get("level")), 0.9)
        L += [f"Posterior of each contrast (the Laplace posterior of ln E on the inverse's "
              f"lattice; the geometric contrast exp(mean ln E inside − mean ln E in the "
              f"shell)), its {100 * level:.0f} % credible interval and what the data bound. "
              f"Rule: {BOUND_RULE}.", "",
              f"| inclusion | true contrast | posterior contrast | {100 * level:.0f} % interval "
              "| sd ratio (posterior / prior) | true inside the interval | the data |",
              "|---|---:|---:|---:|---:|---|---|"]
        for r, v in zip(rows, intervals, strict=True):
            ci, t = v.get("contrast_interval"), r.get("true_contrast")
            inside = "—" if ci is None or t is None else ("yes" if ci[0] <= t <= ci[1]
                                                          else "no")
            cis = "—" if ci is None else f"{_sig(ci[0])} – {_sig(ci[1])}"
            L.append(f"| {r['name']} | {_sig(t)} | {_sig(v.get('contrast'))} | {cis} | "
                     f"{_sig(v.get('sd_ratio'), 2)} | {inside} | {v.get('bound') or '—'} |")
        L.append("")
    if scale_free is not None:
        L += [f"With its overall scale taken out (E* × {scale_free['scale']:.3g}: the scale "
              "follows the calibrated pleural pressure, not the data), E*'s median relative "
              f"error against the truth is {100 * scale_free['median_relative_error']:.0f} %.",
              ""]
    return L


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r[k] is None else r[k]) for k in _COLUMNS})
    return buf.getvalue()


def _figure(path: Path, E_star, E_true, grid: VoxelGrid, lungs, inclusions) -> None:
    """Truth E beside E* on the coronal cuts through the inclusions' centres (one row per
    distinct cut)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vals = np.concatenate([np.asarray(E_true)[lungs], np.asarray(E_star)[lungs]])
    vals = vals[vals > 0]
    vmin, vmax = np.log10(np.percentile(vals, 1)), np.log10(np.percentile(vals, 99))
    lo = grid.world_from_index([-0.5, -0.5, -0.5])
    hi = grid.world_from_index(np.array(grid.shape[::-1], dtype=float) - 0.5)
    extent = (lo[0], hi[0], lo[2], hi[2])
    cuts: dict[int, list[str]] = {}
    for inc in inclusions:
        c = np.asarray(inc["centre_mm"], float)
        j = int(np.clip(np.rint(grid.index_from_world(c)[1]), 0, grid.shape[1] - 1))
        cuts.setdefault(j, []).append(str(inc["name"]))
    n = len(cuts)
    fig, axes = plt.subplots(n, 2, figsize=(8.0, 3.3 * n), constrained_layout=True,
                             squeeze=False)
    im = None
    for r, (j, names) in enumerate(cuts.items()):
        m = lungs[:, j, :]
        for k, (label, E) in enumerate((("truth E", E_true), ("E*", E_star))):
            ax = axes[r, k]
            img = np.where(m & (np.asarray(E)[:, j, :] > 0), np.asarray(E)[:, j, :], np.nan)
            im = ax.imshow(np.log10(img), cmap="magma", vmin=vmin, vmax=vmax, extent=extent,
                           origin="lower", interpolation="nearest")
            for other in inclusions:  # every ball this cut crosses
                oc = np.asarray(other["centre_mm"], float)
                dy = abs(oc[1] - grid.world_from_index([0, j, 0])[1])
                rr = float(other["radius_mm"])
                if dy < rr:
                    ax.add_patch(plt.Circle((oc[0], oc[2]), np.sqrt(rr * rr - dy * dy),
                                            fill=False, color="c", lw=0.8))
            ax.set_facecolor("0.15")
            ax.set_title(f"{label}: coronal y = {grid.world_from_index([0, j, 0])[1]:.0f} mm "
                         f"({'; '.join(names)})", fontsize=7)
            ax.set_xlabel("x (mm, → L)", fontsize=8)
            ax.set_ylabel("z (mm, → S)", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="log10 E (Pa)")
    try:
        with staging_dir(path) as tmp:  # atomic: no half-written PNG on failure
            fig.savefig(tmp / path.name, dpi=90)
    finally:
        plt.close(fig)


def write_inclusions(d: str | Path, E_star: np.ndarray, E_true: np.ndarray, grid: VoxelGrid,
                     lungs: np.ndarray, inclusions) -> tuple[list[str], list[dict]]:
    """Write ``inclusions.csv`` and ``E_inclusions.png`` into folder ``d``.

    Parameters are those of :func:`inclusion_contrasts`.

    Returns
    -------
    files : list of str
        The names written.
    rows : list of dict
        :func:`inclusion_contrasts`.
    """
    d = Path(d)
    lungs = np.asarray(lungs, dtype=bool)
    rows = inclusion_contrasts(E_star, E_true, grid, lungs, inclusions)
    write_text_atomic(d / "inclusions.csv", _csv_text(rows))
    _figure(d / "E_inclusions.png", E_star, E_true, grid, lungs, inclusions)
    return list(INCLUSION_FILES), rows


def chain_inclusions(ch) -> list[dict] | None:
    """:func:`inclusion_contrasts` of a chain result whose phantom has inclusions (None when
    it has none or the inverse was off)."""
    model = getattr(ch, "model", None)
    incs = getattr(model, "truth_inclusions", ())
    if not incs or getattr(ch, "E_star", None) is None or model.truth_E is None:
        return None
    return inclusion_contrasts(ch.E_star, model.truth_E, model.grid, model.lungs, incs)


def chain_inclusion_files(ch, d: str | Path) -> list[str]:
    """:func:`write_inclusions` of a chain result (nothing without inclusions)."""
    if chain_inclusions(ch) is None:
        return []
    m = ch.model
    return write_inclusions(d, ch.E_star, m.truth_E, m.grid, m.lungs, m.truth_inclusions)[0]


def chain_inclusions_md(ch) -> list[str]:
    """The ``## Inclusions`` section of the chain's report.md (nothing without inclusions)."""
    rows = chain_inclusions(ch)
    if rows is None:
        return []
    m = ch.model
    intervals = ((getattr(ch, "uncertainty", None) or {}).get("summary") or {}).get(
        "inclusion_intervals")
    return inclusions_markdown(rows, scale_free_error(ch.E_star, m.truth_E, m.lungs),
                               intervals) + [
        "![E_inclusions](E_inclusions.png)", ""]
