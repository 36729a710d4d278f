"""Write the run folder of a breathing cycle (``voxlung run``).

Run folder::

    cycle.h5                 times, pressure and gravity factors, lung volume, landmark
                             trajectories, the unit load patterns, and u(t) at every output
                             time (chunked, gzip, quantised to 1 µm; cropped to the lungs'
                             bounding box, float32)
    displacement_peak.nii.gz ITK displacement field at end-inhale (mm, LPS, X → X + u(X))
    volume.csv               t, pleural pressure, gravity factor, lung volume change
    landmarks.csv            landmark trajectories (phantom), one row per time and point
    breathing.png            pressure, volume and landmark SI motion over the cycle
    displacement_peak.png    |u| at end-inhale on orthogonal slices
    cycle.mp4                coronal and axial |u(t)| over the cycle (OpenCV)
    report.json              scene, effect decisions with numbers and reasons, loads,
                             calibration, results
    summary.md               the same, for people
    run.json                 completion marker, written LAST: {"status": "complete",
                             command, version, options, files, summary}

A scene with a chain (``[registration]``, ``[fusion]``, ``[inverse]``) adds the chain's files
(:data:`voxlung.report.chain.CHAIN_FILES`: fields, E*, landmark tables, figures and
``report.md``) and its headline numbers to ``report.json``, ``summary.md`` and the marker.

The folder is checked before anything is computed (by the commands). Everything is
written into a staging folder first and moved into place at the end, the marker last, so a
failure leaves no partial file behind and a folder without ``run.json`` is unfinished.
``overwrite`` first removes an old ``run.json``, so an interrupted re-run is never mistaken
for a finished one.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from voxlung.pipeline.cycle import CycleResult
from voxlung.scene.breathing import CM_H2O_PA, QUIET_BREATHING

__all__ = ["write_cycle", "MARKER", "RUN_FILES", "check_run_folder"]

#: the completion marker of a run folder (written last)
MARKER = "run.json"

#: the files of a complete run folder (``landmarks.csv`` and ``cycle.mp4`` only when the
#: scene has landmarks and asks for a movie), the marker last
RUN_FILES = ("cycle.h5", "volume.csv", "landmarks.csv", "displacement_peak.nii.gz",
             "displacement_peak.png", "breathing.png", "cycle.mp4", "report.json",
             "summary.md", MARKER)


def _all_files() -> tuple[str, ...]:
    from voxlung.report.chain import CHAIN_FILES

    return RUN_FILES[:-1] + CHAIN_FILES + (MARKER,)


def _bbox(mask: np.ndarray) -> tuple[slice, ...]:
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0) + 1
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def check_run_folder(out: str | Path, *, overwrite: bool = False,
                     what: str = "--out folder") -> Path:
    """Check a run folder before computing: new or empty, or (``overwrite``) a folder whose
    run files can all be replaced; with ``overwrite`` the old marker is removed at once, so
    the folder reads as unfinished until the new run completes.

    Raises
    ------
    OutputPathError
    """
    from voxlung.io.outputs import check_output_dir, check_output_file

    out = check_output_dir(out, what=what, overwrite=overwrite)
    if out.is_dir() and overwrite:
        for name in _all_files():
            check_output_file(out / name, what="run file")
        (out / MARKER).unlink(missing_ok=True)
    return out


def write_cycle(res: CycleResult, out: str | Path, *, overwrite: bool = False,
                progress=None, command: str = "voxlung run", options: dict | None = None,
                chain=None) -> list[str]:
    """Write the run folder of a solved cycle (see the module docstring).

    Parameters
    ----------
    res : CycleResult
    out : str or Path
        New (or empty) folder; an existing non-empty one only with ``overwrite``.
    overwrite : bool
    progress : callable ``str -> None``, optional
    command, options : recorded in the marker.
    chain : ChainResult, optional
        The end-to-end chain of the same scene (:func:`voxlung.pipeline.chain.run_chain`): its files
        join the folder, its numbers the reports.

    Returns
    -------
    list of str
        The files written, the marker last.
    """
    from voxlung import __version__
    from voxlung.io.jsonio import write_json

    out = check_run_folder(out, overwrite=overwrite)
    say = progress or (lambda s: None)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _write_all(res, tmp, say, chain)
        if chain is not None:
            from voxlung.report.chain import write_chain

            write_chain(chain, tmp, say)
        out.mkdir(parents=True, exist_ok=True)
        files = [n for n in _all_files() if (tmp / n).is_file()]
        for name in files:
            os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    files.append(MARKER)
    summary = run_summary(res)
    if chain is not None:
        summary["chain"] = chain_headline(chain)
    write_json(out / MARKER, {"status": "complete", "command": command,
                              "version": __version__, "options": options or {},
                              "files": files, "summary": summary},
               what="run record")
    return files


def chain_headline(chain) -> dict:
    """The chain's headline numbers (landmark error per field, E* error, times)."""
    h = {"pleural_pressure_Pa": chain.pressure_Pa, "E0_Pa": chain.E0_Pa,
         "fusion_alpha": chain.fusion.alpha, "timings_s": chain.timings_s}
    if chain.validation is not None:
        from voxlung.validation import overall_errors

        h["landmark_error_mm"] = {n: v["mean"] for n, v in
                                  overall_errors(chain.validation).items()}
    err = chain.E_error()
    if err is not None:
        h["E_star_median_relative_error_vs_truth"] = err["median_relative_error"]
    if chain.estimate is not None:
        h["inverse_misfit_rms_mm"] = chain.estimate.misfit_rms_mm
    return h


def run_summary(res: CycleResult) -> dict:
    """The headline numbers of a run (for the marker and the command line)."""
    c, s = res.calibration, res.stats
    return {"scene": res.scene.name, "peak_pleural_pressure_Pa": c["peak_pressure_Pa"],
            "tidal_volume_ml": c["tidal_volume_ml"],
            "compliance_ml_per_cmh2o": c["compliance_ml_per_cmh2o"],
            "base_motion_mm": s["base_motion_mm"],
            "peak_displacement_mm": s["peak_displacement_mm"],
            "peak_principal_strain": s["peak_principal_strain"],
            "solves": s["solves"], "solver": res.scene.solver.as_dict(),
            "in_quiet_breathing_range": s["in_quiet_breathing_range"],
            "effects_on": [k for k, d in res.decisions.items() if d.enabled]}


def _write_all(res: CycleResult, d: Path, say, chain=None) -> None:
    import h5py

    from voxlung import __version__
    from voxlung.io.export import write_displacement
    from voxlung.io.jsonio import to_json, write_json
    from voxlung.report.figures import orthogonal_slices_png

    model, scene = res.model, res.scene
    grid, lungs = model.grid, model.lungs
    t = res.times_s
    nt = len(t)
    bb = _bbox(lungs)
    k_peak = res.peak_index
    report = run_report(res)
    if chain is not None:
        report["chain"] = chain.summary()
    say(f"writing {nt} output times")
    opts = dict(compression="gzip", compression_opts=4, shuffle=True)
    with h5py.File(d / "cycle.h5", "w") as h:
        h.attrs["format"] = "voxlung-cycle"
        h.attrs["version"] = __version__
        h.attrs["report"] = to_json(report, indent=None)
        h.attrs["grid"] = to_json(grid.as_dict(), indent=None)
        h.attrs["convention"] = ("u maps reference (end-exhale) X to X + u(X); components "
                                 "(x, y, z) LPS mm; fields cropped to [bbox] of the lungs")
        h.attrs["bbox_zyx"] = np.array([[s.start, s.stop] for s in bb])
        h.create_dataset("times", data=t).attrs["units"] = "s"
        for n, f in res.factors.items():
            h.create_dataset(f"factors/{n}", data=f).attrs["units"] = (
                "Pa" if n == "pressure" else "1")
        h.create_dataset("volume_change", data=res.volume_ml).attrs["units"] = "mL"
        for n, s in res.patterns.items():
            ds = h.create_dataset(f"patterns/{n}", data=s.displacement[bb].astype(np.float32),
                                  **opts)
            ds.attrs["units"] = "mm per Pa" if n == "pressure" else "mm"
        h.create_dataset("masks/lungs", data=lungs[bb].astype(np.uint8), **opts)
        h.create_dataset("youngs_modulus", data=model.E[bb].astype(np.float32),
                         **opts).attrs["units"] = "Pa"
        if res.landmarks_mm is not None:
            h.create_dataset("landmarks", data=res.landmarks_mm).attrs["units"] = "mm (LPS)"
        if scene.output.fields:
            shp = (nt,) + lungs[bb].shape + (3,)
            # quantised to 1 µm (HDF5 scale-offset filter) before gzip: half the size
            ds = h.create_dataset("displacement", shape=shp, dtype=np.float32,
                                  chunks=(1,) + shp[1:], scaleoffset=3, **opts)
            ds.attrs["units"] = "mm"
            ds.attrs["precision"] = "0.001 mm"
            for k in range(nt):
                ds[k] = res.displacement(k)[bb].astype(np.float32)
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["time_s", "pleural_pressure_Pa", "gravity_factor", "volume_change_mL"])
    g = res.factors.get("gravity", np.zeros(nt))
    for k in range(nt):
        w.writerow([f"{t[k]:.6g}", f"{res.factors['pressure'][k]:.6g}", f"{g[k]:.6g}",
                    f"{res.volume_ml[k]:.6g}"])
    (d / "volume.csv").write_text(rows.getvalue(), encoding="utf-8")
    if res.landmarks_mm is not None and scene.output.landmarks:
        rows = io.StringIO()
        w = csv.writer(rows)
        w.writerow(["time_s", "landmark", "x_mm", "y_mm", "z_mm"])
        for k in range(nt):
            for i, p in enumerate(res.landmarks_mm[k]):
                w.writerow([f"{t[k]:.6g}", i, f"{p[0]:.4f}", f"{p[1]:.4f}", f"{p[2]:.4f}"])
        (d / "landmarks.csv").write_text(rows.getvalue(), encoding="utf-8")
    u_peak = res.displacement(k_peak)
    write_displacement(d / "displacement_peak.nii.gz", u_peak, grid)
    orthogonal_slices_png(d / "displacement_peak.png", np.linalg.norm(u_peak, axis=-1), grid,
                          mask=lungs, units="|u| (mm)",
                          title=f"|u| at end-inhale (t = {t[k_peak]:.1f} s)")
    _breathing_png(res, d / "breathing.png")
    if scene.output.movie:
        from voxlung.report.movie import write_slice_movie

        say("writing the movie")
        labels = [f"t = {t[k]:.1f} s   p = {res.factors['pressure'][k]:+.0f} Pa   "
                  f"dV = {res.volume_ml[k]:+.0f} mL" for k in range(nt)]
        write_slice_movie(d / "cycle.mp4",
                          lambda k: np.linalg.norm(res.displacement(k), axis=-1), nt, grid,
                          lungs, labels=labels, fps=1.0 / scene.time.dt_s)
    write_json(d / "report.json", report)
    md = summary_markdown(report)
    if chain is not None:
        md += _chain_summary_md(chain)
    (d / "summary.md").write_text(md, encoding="utf-8")


def _chain_summary_md(chain) -> str:
    h = chain_headline(chain)
    lines = ["## End-to-end chain (details: report.md)", "",
             f"- registration → homogeneous model E₀ = {h['E0_Pa']:.0f} Pa, calibrated "
             f"pleural Δp {h['pleural_pressure_Pa']:+.1f} Pa to the registered volume change",
             f"- fusion α = {h['fusion_alpha']:.3g}"]
    if "inverse_misfit_rms_mm" in h:
        lines.append(f"- inverse E*: misfit RMS {h['inverse_misfit_rms_mm']:.2f} mm" + (
            f", median relative error against the phantom's E "
            f"{h['E_star_median_relative_error_vs_truth']:.2f}"
            if "E_star_median_relative_error_vs_truth" in h else ""))
    for n, v in h.get("landmark_error_mm", {}).items():
        lines.append(f"- landmark error, {n}: {v:.2f} mm")
    return "\n".join(lines) + "\n"


def run_report(res: CycleResult) -> dict:
    """The run's report as a JSON-ready dict (scene, effects, loads, calibration, results)."""
    from voxlung import __version__

    n = res.numbers
    return {
        "voxlung": __version__,
        "scene": res.scene.as_dict(),
        "model": {"description": res.model.description,
                  "lung_volume_ml": res.model.lung_volume_ml,
                  "lung_voxels": int(res.model.lungs.sum()),
                  "spacing_mm": res.model.grid.spacing.tolist()},
        "effects": {k: d.as_dict() for k, d in res.decisions.items()},
        "numbers": {"lung_height_mm": n.length_m * 1000, "E_mean_Pa": n.E_mean_Pa,
                    "E_cv": n.E_cv, "density_mean_kg_m3": n.density_kg_m3, "nu": n.nu},
        "loads": {
            "pleural_pressure_peak_Pa": res.calibration["peak_pressure_Pa"],
            "pleural_pressure_waveform": res.scene.loading.waveform,
            "gravity": ("gravity" in res.patterns),
            "gravity_m_s2": list(res.scene.loading.gravity_m_s2) if "gravity" in res.patterns
            else None,
            "density": ("per voxel from " + str(res.scene.material.density)
                        if isinstance(res.scene.material.density, str)
                        else f"{res.scene.material.density} kg/m³"),
            "chest_wall_support_Pa_per_mm": (
                res.scene.constraints.chest_wall_stiffness_Pa_per_mm
                if res.decisions["chest_wall"].enabled else None),
            "anchors": list(res.scene.constraints.anchors),
        },
        "calibration": res.calibration,
        "results": {k: v for k, v in res.stats.items() if k != "solver"},
        "quiet_breathing_ranges": QUIET_BREATHING,
        "solver": res.stats["solver"],
        "times_s": {"start": float(res.times_s[0]), "end": float(res.times_s[-1]),
                    "dt": res.scene.time.dt_s, "outputs": int(len(res.times_s))},
    }


def summary_markdown(r: dict) -> str:
    """A short markdown summary of :func:`run_report`."""
    c, s, lo = r["calibration"], r["results"], r["loads"]
    ok = s["in_quiet_breathing_range"]
    mark = {True: "inside", False: "**outside**"}
    rng = r["quiet_breathing_ranges"]
    lines = [f"# voxlung run: {r['scene']['name']}", "",
             r["scene"]["description"] or "", "",
             f"Model: {r['model']['description']}, lungs {r['model']['lung_volume_ml']:.0f} mL "
             f"({r['model']['lung_voxels']} voxels).", "",
             "## Effects", "", "| effect | on | requested | number | reason |",
             "|---|---|---|---|---|"]
    for k, d in r["effects"].items():
        num = "–" if d["number"] is None else f"{d['number']:.3g}"
        lines.append(f"| {k} | {'yes' if d['enabled'] else 'no'} | {d['requested']} | {num} | "
                     f"{d['reason']} |")
    lines += ["", "## Loads (every result assumes these)", "",
              f"- pleural pressure: peak change {lo['pleural_pressure_peak_Pa']:+.1f} Pa "
              f"({lo['pleural_pressure_peak_Pa'] / CM_H2O_PA:+.2f} cmH₂O), waveform "
              f"{lo['pleural_pressure_waveform']}" +
              (f", calibrated to {c['target_volume_ml']:.0f} mL ({c['mode']})"
               if c["mode"] != "none" else ""),
              f"- gravity: {'on, ' + str(lo['gravity_m_s2']) + ' m/s²' if lo['gravity'] else 'off'}"
              f"; density {lo['density']}",
              f"- chest-wall support: "
              f"{str(lo['chest_wall_support_Pa_per_mm']) + ' Pa/mm' if lo['chest_wall_support_Pa_per_mm'] else 'none'}",  # noqa: E501
              f"- anchors: {', '.join(lo['anchors']) or 'none'}",
              "", "## Results", "",
              f"- tidal volume change: {c['tidal_volume_ml']:.0f} mL "
              f"({mark[ok['tidal_volume_ml']]} the quiet-breathing range "
              f"{rng['tidal_volume_ml'][0]:.0f}–"
              f"{rng['tidal_volume_ml'][1]:.0f} mL)",
              f"- base motion (95th percentile SI, inferior 15 % of the lungs): "
              f"{s['base_motion_mm']:.1f} mm {s['base_motion_direction']} "
              f"({mark[ok['base_motion_mm']]} {rng['base_motion_mm'][0]:.0f}–"
              f"{rng['base_motion_mm'][1]:.0f} mm)",
              f"- compliance: {c['compliance_ml_per_cmh2o']:.0f} mL/cmH₂O "
              f"({mark[ok['compliance_ml_per_cmh2o']]} {rng['compliance_ml_per_cmh2o'][0]:.0f}–"
              f"{rng['compliance_ml_per_cmh2o'][1]:.0f})",
              f"- peak displacement {s['peak_displacement_mm']:.1f} mm, mean "
              f"{s['mean_displacement_mm']:.1f} mm (end-inhale)",
              f"- peak principal strain {s['peak_principal_strain']:.3f} (99th percentile; max "
              f"{s['max_principal_strain']:.3f})"]
    if "gravity_peak_displacement_mm" in s:
        lines.append(f"- gravity alone: peak {s['gravity_peak_displacement_mm']:.2f} mm, mean "
                     f"{s['gravity_mean_displacement_mm']:.2f} mm")
    lines += ["", "## Solver", ""]
    for n, info in r["solver"].items():
        lines.append(f"- {n}: {info['method']}, {info['iterations']} iterations, residual "
                     f"{info['final_residual']:.1e}, setup {info['setup_s']:.2f} s, solve "
                     f"{info['solve_s']:.2f} s")
    lines += [f"- {s['solves']} solves for {r['times_s']['outputs']} output times "
              "(superposition)", ""]
    return "\n".join(lines) + "\n"


def _breathing_png(res: CycleResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.times_s
    n_ax = 3 if res.landmarks_mm is not None else 2
    fig, ax = plt.subplots(n_ax, 1, figsize=(7, 2.2 * n_ax), sharex=True)
    ax[0].plot(t, res.factors["pressure"], color="tab:blue")
    ax[0].set_ylabel("pleural Δp (Pa)")
    ax[1].plot(t, res.volume_ml, color="tab:green")
    ax[1].set_ylabel("ΔV (mL)")
    if res.landmarks_mm is not None:
        dz = res.landmarks_mm[..., 2] - res.landmarks_mm[0, :, 2][None]
        order = np.argsort(res.landmarks_mm[0, :, 2])
        for i in np.concatenate([order[:5], order[-5:]]):
            ax[2].plot(t, dz[:, i], lw=0.8,
                       color="tab:red" if i in order[:5] else "tab:purple")
        ax[2].set_ylabel("landmark SI (mm)")
        ax[2].set_title("5 lowest (red) and 5 highest (purple) landmarks", fontsize=8)
    ax[-1].set_xlabel("time (s)")
    fig.suptitle(f"{res.scene.name}: breathing cycle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
