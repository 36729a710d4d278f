"""Run reports: figures of fields on orthogonal slices and a short markdown summary.

Figures use physical aspect ratios (mm) and radiological labelling: axial
slices are seen from the feet (patient left on the image right), coronal and
sagittal slices have superior up. Every file is written atomically (complete or
absent).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.io.atomic import staging_dir, write_text_atomic

__all__ = ["orthogonal_slices_png", "write_summary_md"]


def centre_of(mask: np.ndarray | None, shape) -> tuple[int, int, int]:
    """Per axis, the slice that cuts the largest area of the mask (the middle if none)."""
    if mask is None or not mask.any():
        return tuple(n // 2 for n in shape)
    out = []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        out.append(int(np.argmax(mask.sum(axis=other))))
    return tuple(out)


def orthogonal_slices_png(path: str | Path, volume: np.ndarray, grid: VoxelGrid, *,
                          mask: np.ndarray | None = None, title: str = "",
                          units: str = "", cmap: str = "viridis", vmax: float | None = None,
                          centre_zyx=None) -> Path:
    """Save axial, coronal and sagittal slices of ``volume`` where they cut most of the mask.

    Parameters
    ----------
    volume : ndarray ``grid.shape``
        Scalar field (e.g. ``|u|`` in mm); shown only inside ``mask`` if given.
    mask : bool ndarray, optional
        Region to show (outline drawn in white).
    units : str
        Colour-bar label.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid.check_array(volume, "volume")
    k, j, i = centre_zyx if centre_zyx is not None else centre_of(mask, grid.shape)
    v = np.where(mask, volume, np.nan) if mask is not None else volume
    vmax = float(np.nanmax(v)) if vmax is None else vmax
    # extents in LPS mm of the voxel faces (lattice axes; exact for identity direction)
    lo = grid.world_from_index([-0.5, -0.5, -0.5])
    hi = grid.world_from_index(np.array(grid.shape[::-1], dtype=float) - 0.5)
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    pos = grid.world_from_index([i, j, k])

    def cut(a):
        return None if mask is None else a

    panels = [
        (f"axial (z = {pos[2]:.0f} mm)", v[k], cut(mask[k] if mask is not None else None),
         (x0, x1, y1, y0), "x (mm, → L)", "y (mm, → P)"),
        (f"coronal (y = {pos[1]:.0f} mm)", v[:, j, :],
         cut(mask[:, j, :] if mask is not None else None), (x0, x1, z0, z1), "x (mm, → L)",
         "z (mm, → S)"),
        (f"sagittal (x = {pos[0]:.0f} mm)", v[:, :, i],
         cut(mask[:, :, i] if mask is not None else None), (y0, y1, z0, z1), "y (mm, → P)",
         "z (mm, → S)"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), constrained_layout=True)
    im = None
    for ax, (name, img, m, extent, xl, yl) in zip(axes, panels, strict=True):
        origin = "upper" if name.startswith("axial") else "lower"
        im = ax.imshow(img, cmap=cmap, vmin=0.0, vmax=vmax, extent=extent, origin=origin,
                       interpolation="nearest")
        if m is not None and m.any():
            ax.contour(m.astype(float), levels=[0.5], colors="w", linewidths=0.6,
                       extent=extent, origin=origin)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_facecolor("0.15")
    fig.colorbar(im, ax=axes, shrink=0.85, label=units)
    if title:
        fig.suptitle(title)
    path = Path(path)
    try:
        with staging_dir(path) as tmp:  # atomic: no half-written PNG on failure
            fig.savefig(tmp / path.name, dpi=110)
    finally:
        plt.close(fig)
    return path


def write_summary_md(path: str | Path, title: str, sections: Mapping[str, Mapping | str]) -> Path:
    """Write a short markdown summary: each section is a key → value table or a paragraph."""
    lines = [f"# {title}", ""]
    for name, body in sections.items():
        lines += [f"## {name}", ""]
        if isinstance(body, str):
            lines += [body, ""]
            continue
        lines += ["| quantity | value |", "|---|---|"]
        for key, val in body.items():
            if isinstance(val, float):
                val = f"{val:.4g}"
            lines.append(f"| {key} | {val} |")
        lines.append("")
    path = Path(path)
    write_text_atomic(path, "\n".join(lines))
    return path
