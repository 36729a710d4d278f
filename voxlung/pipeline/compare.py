"""Toggle one effect of a scene and report what it changes (``voxlung compare``).

Both variants keep every other decision of the base scene (an ``"auto"`` effect
is frozen at its base decision), so the difference is the toggled effect's
alone — the seed study's gravity chapter tables, in form: per lung and per axis
the peak change of the end-inhale displacement, and the mean change per SI
layer.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.pipeline.cycle import CycleResult, solve_cycle
from voxlung.pipeline.problems import LungModel, scene_numbers
from voxlung.scene import EFFECTS, Scene, SceneError
from voxlung.scene.effects import decide_effects

__all__ = ["compare_effect", "write_comparison", "COMPARISON_FILES"]

_AXES = ("LR (x)", "AP (y)", "SI (z)")


def compare_effect(scene: Scene, model: LungModel, effect: str, *, layer_mm: float = 10.0,
                   say=None, progress=False, force: bool = False) -> dict:
    """Solve the scene with ``effect`` on and off; tabulate the change of u at end-inhale.

    Parameters
    ----------
    effect : str
        One of :data:`voxlung.scene.EFFECTS`.
    layer_mm : float
        Thickness of the SI layers of the per-layer table, mm.
    force : bool
        Solve cycles above :data:`voxlung.scene.cost.LIMITS` (else refused before a solve).

    Returns
    -------
    dict with ``"per_lung"`` (lung → axis → peak ``|Δu|`` mm and mean Δu mm), ``"layers"``
    (SI layer centre mm → mean Δu per axis), ``"on"`` / ``"off"`` cycle results.
    """
    if effect not in EFFECTS:
        raise SceneError(f"--toggle {effect!r}: allowed: {', '.join(EFFECTS)}")
    if not (isinstance(layer_mm, (int, float)) and np.isfinite(layer_mm) and layer_mm > 0):
        raise InputError(f"layer_mm = {layer_mm!r}: the SI layer thickness must be a finite "
                         "number of mm > 0")
    base = decide_effects(scene, scene_numbers(scene, model))
    frozen = {k: d.enabled for k, d in base.items()}
    runs: dict[str, CycleResult] = {}
    for state in (True, False):
        eff = dict(frozen, **{effect: state})
        sc = scene.with_effects(**eff)
        (say or (lambda s: None))(f"{effect} {'on' if state else 'off'}")
        runs["on" if state else "off"] = solve_cycle(sc, model, progress=progress, say=say,
                                                      force=force)
    k_on, k_off = runs["on"].peak_index, runs["off"].peak_index
    du = runs["on"].displacement(k_on) - runs["off"].displacement(k_off)
    per_lung = {}
    for name in ("lung_left", "lung_right"):
        m = model.masks.get(name)
        if m is None or not m.any():
            continue
        d = du[m]
        per_lung[name] = {ax: {"peak_abs_mm": float(np.abs(d[:, c]).max()),
                               "mean_mm": float(d[:, c].mean())}
                          for c, ax in enumerate(_AXES)}
        per_lung[name]["magnitude"] = {"peak_abs_mm": float(np.linalg.norm(d, axis=1).max()),
                                       "mean_mm": float(np.linalg.norm(d, axis=1).mean())}
    lungs = model.lungs
    z = model.grid.world_from_index(np.argwhere(lungs)[:, ::-1])[:, 2]
    d = du[lungs]
    edges = np.arange(z.min(), z.max() + layer_mm, layer_mm)
    layers = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (z >= lo) & (z < hi)
        if sel.sum() == 0:
            continue
        layers.append({"z_mm": float(0.5 * (lo + hi)), "voxels": int(sel.sum()),
                       **{ax: float(d[sel, c].mean()) for c, ax in enumerate(_AXES)}})
    return {"effect": effect, "per_lung": per_lung, "layers": layers, "layer_mm": layer_mm,
            "on": runs["on"], "off": runs["off"]}


#: the files of a comparison folder (:func:`write_comparison`)
COMPARISON_FILES = ("comparison.json", "layers.csv", "comparison.md", "layers.png")


def write_comparison(cmp: dict, out: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``comparison.json``, ``layers.csv``, ``comparison.md`` and ``layers.png`` into
    the folder ``out`` as a whole (:func:`voxlung.io.atomic.staged_folder`).

    Parameters
    ----------
    cmp : dict
        :func:`compare_effect`.
    out : str or Path
        A new or empty folder, or (``overwrite``) a comparison folder, whose contents are
        then replaced as a whole.
    overwrite : bool

    Raises
    ------
    OutputPathError
        ``out`` is a file, non-empty without ``overwrite``, holds other files, or another
        command writes it.
    OutputWriteError
        The file system refused a write; ``out`` is as it was.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from voxlung.io.atomic import staged_folder
    from voxlung.io.jsonio import to_json

    out = Path(out)
    eff = cmp["effect"]
    doc = {k: v for k, v in cmp.items() if k not in ("on", "off")}
    doc["on_effects"] = {k: d.as_dict() for k, d in cmp["on"].decisions.items()}
    doc["off_effects"] = {k: d.as_dict() for k, d in cmp["off"].decisions.items()}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["z_mm", "voxels"] + [f"mean_du_{a.split()[0]}_mm" for a in _AXES])
    for r in cmp["layers"]:
        w.writerow([f"{r['z_mm']:.1f}", r["voxels"]] + [f"{r[a]:.4f}" for a in _AXES])
    md = [f"# Effect of {eff} on the end-inhale displacement", "",
          f"Δu = u({eff} on) − u({eff} off); every other effect as in the base scene.", "",
          "| lung | axis | peak abs Δu (mm) | mean Δu (mm) |", "|---|---|---|---|"]
    for lung, axes in cmp["per_lung"].items():
        for ax, v in axes.items():
            md.append(f"| {lung} | {ax} | {v['peak_abs_mm']:.2f} | {v['mean_mm']:+.2f} |")
    md += ["", f"Mean Δu per {cmp['layer_mm']:.0f} mm SI layer: layers.csv, layers.png", ""]
    with staged_folder(out, overwrite=overwrite, what="compare --out folder",
                       allowed=COMPARISON_FILES.__contains__) as tmp:
        (tmp / "comparison.json").write_text(to_json(doc) + "\n", encoding="utf-8")
        (tmp / "layers.csv").write_text(buf.getvalue(), encoding="utf-8")
        (tmp / "comparison.md").write_text("\n".join(md) + "\n", encoding="utf-8")
        fig, ax = plt.subplots(figsize=(5, 5))
        z = [r["z_mm"] for r in cmp["layers"]]
        for a in _AXES:
            ax.plot([r[a] for r in cmp["layers"]], z, marker="o", ms=3, label=a)
        ax.axvline(0, color="0.7", lw=0.8)
        ax.set_xlabel(f"mean Δu ({eff} on − off), mm")
        ax.set_ylabel("SI position z (mm, superior +)")
        ax.legend()
        ax.set_title(f"{eff}: mean change per SI layer")
        fig.tight_layout()
        fig.savefig(tmp / "layers.png", dpi=110)
        plt.close(fig)
    return out
