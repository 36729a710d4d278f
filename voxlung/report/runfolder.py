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
    cycle.mp4                coronal and axial |u(t)| over the cycle, as the PNGs show them
                             (OpenCV; H.264 where the build has it, else MPEG-4 Part 2)
    report.json              scene, effect decisions with numbers and reasons, loads,
                             calibration, results, the warnings the command printed
    summary.md               the same, for people: the five-line headline
                             (:mod:`voxlung.report.headline`), then model, effects, loads,
                             results and solver
    run.json                 completion marker, written LAST: {"status": "complete",
                             command, version, options, files, summary}

A scene with a chain (``[registration]``, ``[fusion]``, ``[inverse]``) adds the chain's files
(:data:`voxlung.report.chain.CHAIN_FILES`: fields, E*, landmark tables, figures and
``report.md``) and its headline numbers to ``report.json``, ``summary.md`` and the marker.

The folder is checked, and claimed with a lock beside it (``.NAME.voxlung-lock``), before
anything is computed (by the commands): a second command aimed at the same folder is
refused at once, naming the first. Everything, the marker last, is written into a hidden
staging folder beside ``out``, which is then swapped in as a whole
(:func:`voxlung.io.atomic.staged_folder`): a failure (a full disk, a signal) leaves no
partial file behind and ``out`` as it was, and ``overwrite`` replaces the folder's contents
as a whole, so a complete run folder holds only this run's files (an interrupted re-run
leaves the earlier complete run).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from voxlung.pipeline.cycle import CycleResult
from voxlung.report.headline import chain_headline, headline_lines, percent, sig
from voxlung.scene.breathing import CM_H2O_PA, QUIET_BREATHING

__all__ = ["write_cycle", "MARKER", "RUN_FILES", "check_run_folder", "run_report",
           "run_summary", "summary_markdown", "chain_headline"]

#: the completion marker of a run folder (written last)
MARKER = "run.json"

#: the files of a complete run folder (``landmarks.csv`` and ``cycle.mp4`` only when the
#: scene has landmarks and asks for a movie), the marker last
RUN_FILES = ("cycle.h5", "volume.csv", "landmarks.csv", "displacement_peak.nii.gz",
             "displacement_peak.png", "breathing.png", "cycle.mp4", "report.json",
             "summary.md", MARKER)


def _all_files() -> tuple[str, ...]:
    from voxlung.report.chain import CHAIN_FILES, UNCERTAINTY_FILES
    from voxlung.report.inclusions import INCLUSION_FILES  # a phantom with inclusions

    return RUN_FILES[:-1] + CHAIN_FILES + UNCERTAINTY_FILES + INCLUSION_FILES + (MARKER,)


def _bbox(mask: np.ndarray) -> tuple[slice, ...]:
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0) + 1
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def _is_run_file(name: str) -> bool:
    return name in _all_files()


def check_run_folder(out: str | Path, *, overwrite: bool = False,
                     what: str = "--out folder") -> Path:
    """Check a run folder before computing, and claim it for this process.

    It must be new or empty, or (``overwrite``) a folder of run files only (a run folder
    of voxlung's): its contents are replaced as a whole when the run completes, so a folder
    holding other files is refused rather than emptied. The folder is locked
    (:func:`voxlung.io.atomic.lock_folder`) until :func:`write_cycle` has written it or
    the process ends, so that a second command aimed at it is refused now, not after its
    work.

    Raises
    ------
    OutputPathError
        A file, a non-empty folder without ``overwrite``, a folder holding other files, an
        unwritable location, or a folder another command is writing.
    """
    from voxlung.io.outputs import check_output_dir

    return check_output_dir(out, what=what, overwrite=overwrite, allowed=_is_run_file,
                            lock=True)


def write_cycle(res: CycleResult, out: str | Path, *, overwrite: bool = False,
                progress=None, command: str = "voxlung run", options: dict | None = None,
                chain=None, caught_warnings: list[str] | None = None) -> list[str]:
    """Write the run folder of a solved cycle (see the module docstring).

    Parameters
    ----------
    res : CycleResult
    out : str or Path
        New (or empty) folder; an existing non-empty one only with ``overwrite``.
    overwrite : bool
        Replace a run folder's contents as a whole.
    progress : callable ``str -> None``, optional
    command, options : recorded in the marker.
    chain : ChainResult, optional
        The end-to-end chain of the same scene (:func:`voxlung.pipeline.chain.run_chain`):
        its files join the folder, its numbers the reports.
    caught_warnings : list of str, optional
        The warnings the command caught while solving (their count opens the reports and
        ``report.json`` lists them; None: not collected).

    Returns
    -------
    list of str
        The files written, the marker last.

    Raises
    ------
    OutputPathError
        See :func:`check_run_folder`.
    OutputWriteError
        The file system refused a write (a full disk, a quota): nothing is left behind and
        ``out`` is as it was.
    """
    from voxlung.io.atomic import staged_folder
    from voxlung.io.jsonio import write_json
    from voxlung.version import __version__

    out = check_run_folder(out, overwrite=overwrite)
    say = progress or (lambda s: None)
    report = run_report(res)
    if chain is not None:
        report["chain"] = chain.summary()
    if caught_warnings is not None:
        report["warnings"] = list(caught_warnings)
    headline = headline_lines(report, chain, command=command, caught_warnings=caught_warnings)
    summary = run_summary(res)
    if chain is not None:
        summary["chain"] = chain_headline(chain)
    if caught_warnings is not None:  # every warning the run printed is also in its record
        summary["warnings"] = list(caught_warnings)
    with staged_folder(out, overwrite=overwrite, what="run folder", allowed=_is_run_file
                       ) as tmp:
        _write_all(res, tmp, say, report)
        if chain is not None:
            from voxlung.report.chain import write_chain

            write_chain(chain, tmp, say, headline=headline, warnings=caught_warnings)
        _write_reports(report, tmp, chain, headline)
        files = [n for n in _all_files() if (tmp / n).is_file()] + [MARKER]
        write_json(tmp / MARKER, {"status": "complete", "command": command,
                                  "version": __version__, "options": options or {},
                                  "files": files, "summary": summary},
                   what="run record")
    return files


def run_summary(res: CycleResult) -> dict:
    """The headline numbers of a run (for the marker and the command line)."""
    c, s = res.calibration, res.stats
    return {"scene": res.scene.name, "peak_pleural_pressure_Pa": c["peak_pressure_Pa"],
            "tidal_volume_ml": c["tidal_volume_ml"],
            "volume_change_ml": c.get("volume_change_ml"), "breath": c.get("breath"),
            "compliance_ml_per_cmh2o": c["compliance_ml_per_cmh2o"],
            "base_motion_mm": s["base_motion_mm"],
            "peak_displacement_mm": s["peak_displacement_mm"],
            "peak_principal_strain": s["peak_principal_strain"],
            "solves": s["solves"], "solver": res.scene.solver.as_dict(),
            "in_quiet_breathing_range": s["in_quiet_breathing_range"],
            "effects_on": [k for k, d in res.decisions.items() if d.enabled],
            "estimate": s.get("estimate")}


def _write_all(res: CycleResult, d: Path, say, report: dict) -> None:
    """The cycle's data files and figures (not its reports) into the staging folder ``d``."""
    say(f"writing {len(res.times_s)} output times")
    _write_h5(res, d / "cycle.h5", report)
    _write_volume_csv(res, d / "volume.csv")
    if res.landmarks_mm is not None and res.scene.output.landmarks:
        _write_landmarks_csv(res, d / "landmarks.csv")
    _write_peak(res, d)
    _breathing_png(res, d / "breathing.png")
    if res.scene.output.movie:
        say("writing the movie")
        report["movie"] = {"file": "cycle.mp4", "codec": _write_movie(res, d / "cycle.mp4")}


def _write_h5(res: CycleResult, path: Path, report: dict) -> None:
    """``cycle.h5``: times, factors, volume, patterns, masks, E, landmarks and u(t)."""
    from voxlung.io.hdf5 import create_h5
    from voxlung.io.jsonio import to_json
    from voxlung.version import __version__

    model, lungs, t = res.model, res.model.lungs, res.times_s
    nt, bb = len(t), _bbox(lungs)
    opts = dict(compression="gzip", compression_opts=4, shuffle=True)
    with create_h5(path, what="cycle file") as h:
        h.attrs["format"] = "voxlung-cycle"
        h.attrs["version"] = __version__
        h.attrs["report"] = to_json(report, indent=None)
        h.attrs["grid"] = to_json(model.grid.as_dict(), indent=None)
        h.attrs["convention"] = ("u maps reference (end-exhale) X to X + u(X); components "
                                 "(x, y, z) LPS mm; fields cropped to [bbox] of the lungs")
        h.attrs["bbox_zyx"] = np.array([[s.start, s.stop] for s in bb])
        h.create_dataset("times", data=t).attrs["units"] = "s"
        for n, f in res.factors.items():
            h.create_dataset(f"factors/{n}", data=f).attrs["units"] = (
                "Pa" if n == "pressure" else "1")
        h.create_dataset("volume_change", data=res.volume_ml).attrs["units"] = "mL"
        for n, s in res.patterns.items():
            ds = h.create_dataset(f"patterns/{n}", data=s.displacement_in(bb, np.float32),
                                  **opts)
            ds.attrs["units"] = "mm per Pa" if n == "pressure" else "mm"
        h.create_dataset("masks/lungs", data=lungs[bb].astype(np.uint8), **opts)
        h.create_dataset("youngs_modulus", data=model.E[bb].astype(np.float32),
                         **opts).attrs["units"] = "Pa"
        if res.landmarks_mm is not None:
            h.create_dataset("landmarks", data=res.landmarks_mm).attrs["units"] = "mm (LPS)"
        if res.scene.output.fields:
            shp = (nt,) + lungs[bb].shape + (3,)
            # quantised to 1 µm (HDF5 scale-offset filter) before gzip: the noise digits
            # below 1 µm no longer reach gzip, which then compresses far better
            ds = h.create_dataset("displacement", shape=shp, dtype=np.float32,
                                  chunks=(1,) + shp[1:], scaleoffset=3, **opts)
            ds.attrs["units"] = "mm"
            ds.attrs["precision"] = "0.001 mm"
            for k in range(nt):
                ds[k] = res.displacement(k)[bb].astype(np.float32)
                h.check()  # a full disk stops the loop at the first refused frame
        h.check()


def _write_volume_csv(res: CycleResult, path: Path) -> None:
    t, nt = res.times_s, len(res.times_s)
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["time_s", "pleural_pressure_Pa", "gravity_factor", "volume_change_mL"])
    g = res.factors.get("gravity", np.zeros(nt))
    for k in range(nt):
        w.writerow([f"{t[k]:.6g}", f"{res.factors['pressure'][k]:.6g}", f"{g[k]:.6g}",
                    f"{res.volume_ml[k]:.6g}"])
    path.write_text(rows.getvalue(), encoding="utf-8")


def _write_landmarks_csv(res: CycleResult, path: Path) -> None:
    t = res.times_s
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["time_s", "landmark", "x_mm", "y_mm", "z_mm"])
    for k in range(len(t)):
        for i, p in enumerate(res.landmarks_mm[k]):
            w.writerow([f"{t[k]:.6g}", i, f"{p[0]:.4f}", f"{p[1]:.4f}", f"{p[2]:.4f}"])
    path.write_text(rows.getvalue(), encoding="utf-8")


def _write_peak(res: CycleResult, d: Path) -> None:
    """``displacement_peak.nii.gz`` and ``displacement_peak.png`` at end-inhale."""
    from voxlung.io.export import write_displacement
    from voxlung.report.figures import orthogonal_slices_png

    k = res.peak_index
    u_peak = res.displacement(k)
    write_displacement(d / "displacement_peak.nii.gz", u_peak, res.model.grid)
    orthogonal_slices_png(d / "displacement_peak.png", np.linalg.norm(u_peak, axis=-1),
                          res.model.grid, mask=res.model.lungs,
                          units="displacement magnitude |u| (mm)",
                          title=f"|u| at end-inhale (t = {res.times_s[k]:.1f} s)")


def _write_movie(res: CycleResult, path: Path) -> str | None:
    """``cycle.mp4``; returns the codec used (FourCC)."""
    from voxlung.report.movie import movie_codec, write_slice_movie

    t, nt = res.times_s, len(res.times_s)
    labels = [f"t = {t[k]:.1f} s   p = {res.factors['pressure'][k]:+.0f} Pa   "
              f"dV = {res.volume_ml[k]:+.0f} mL" for k in range(nt)]
    codec = movie_codec()
    write_slice_movie(path, lambda k: np.linalg.norm(res.displacement(k), axis=-1), nt,
                      res.model.grid, res.model.lungs, labels=labels,
                      fps=1.0 / res.scene.time.dt_s, codec=codec)
    return codec


def _write_reports(report: dict, d: Path, chain, headline: list[str]) -> None:
    """``report.json`` and ``summary.md``."""
    from voxlung.io.jsonio import write_json

    write_json(d / "report.json", report)
    md = summary_markdown(report, headline=headline, chain=chain)
    (d / "summary.md").write_text(md, encoding="utf-8")


def _chain_summary_md(chain) -> list[str]:
    h = chain_headline(chain)
    lines = ["## End-to-end chain (details: report.md)", "",
             f"- registration → homogeneous model E₀ = {sig(h['E0_Pa'])} Pa, calibrated "
             f"pleural Δp {h['pleural_pressure_Pa']:+.1f} Pa to the registered volume change",
             f"- fusion weight α = {sig(h['fusion_alpha'])} (dimensionless)"]
    if "inverse_misfit_rms_mm" in h:
        lines.append(f"- inverse E*: RMS misfit {sig(h['inverse_misfit_rms_mm'])} mm" + (
            f", median relative error against the phantom's E "
            f"{percent(h['E_star_median_relative_error_vs_truth'])}"
            if "E_star_median_relative_error_vs_truth" in h else ""))
    check = h.get("model_check")
    if check is not None:
        from voxlung.pipeline.chain import model_check_message

        verdict = "explains" if check["explains_motion"] else "does **not** explain"
        lines.append(f"- model check: the model with E* {verdict} the registered motion: "
                     + model_check_message(check))
    for n, v in h.get("landmark_error_mm", {}).items():
        lines.append(f"- landmark error, {n}: {v:.2f} mm")
    return lines + [""]


def run_report(res: CycleResult) -> dict:
    """The run's report as a JSON-ready dict (scene, effects, loads, calibration, results)."""
    from voxlung.version import __version__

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
            "gravity_reference": (res.scene.loading.gravity_reference
                                  if "gravity" in res.patterns else None),
            "density": ("per voxel from " + str(res.scene.material.density)
                        if isinstance(res.scene.material.density, str)
                        else f"{res.scene.material.density} kg/m³"),
            "chest_wall_support_Pa_per_mm": (
                res.scene.constraints.chest_wall_stiffness_Pa_per_mm
                if res.decisions["chest_wall"].enabled else None),
            "anchors": list(res.scene.constraints.anchors),
        },
        "calibration": res.calibration,
        "results": {k: v for k, v in res.stats.items() if k not in ("solver", "estimate")},
        "estimate": res.stats.get("estimate"),
        "quiet_breathing_ranges": QUIET_BREATHING,
        "solver": res.stats["solver"],
        "times_s": {"start": float(res.times_s[0]), "end": float(res.times_s[-1]),
                    "dt": res.scene.time.dt_s, "outputs": int(len(res.times_s))},
    }


def summary_markdown(r: dict, *, headline: list[str] | None = None, chain=None) -> str:
    """The run's ``summary.md``: the headline, then effects, loads, results and solver.

    Parameters
    ----------
    r : dict
        :func:`run_report`.
    headline : list of str, optional
        The five headline lines (:func:`voxlung.report.headline.headline_lines`); default:
        made from ``r`` and ``chain``.
    chain : ChainResult, optional
        Adds the chain's section and the pointer to ``report.md``.
    """
    if headline is None:
        headline = headline_lines(r, chain, caught_warnings=r.get("warnings"))
    lines = [f"# voxlung run: {r['scene']['name']}", ""]
    if r["scene"]["description"]:
        lines += [r["scene"]["description"], ""]
    lines += headline + [""]
    if chain is not None:
        lines += ["The end-to-end chain (every step, the Young's modulus E*, the landmark "
                  "tables and the figures) is explained in report.md, which opens with the "
                  "same headline.", ""]
    m = r["model"]
    lines += ["## Model", "",
              f"{m['description']}: lungs {sig(m['lung_volume_ml'])} mL ({m['lung_voxels']} "
              f"voxels of {' × '.join(sig(v) for v in m['spacing_mm'])} mm).", ""]
    lines += _effects_md(r) + _loads_md(r) + _results_md(r) + _solver_md(r)
    if chain is not None:
        lines += _chain_summary_md(chain)
    if r.get("warnings"):
        lines += ["## Warnings", ""] + [f"- {w}" for w in r["warnings"]] + [""]
    return "\n".join(lines)


def _effects_md(r: dict) -> list[str]:
    lines = ["## Effects", "",
             "| effect | on | requested | deciding number (dimensionless) | reason |",
             "|---|---|---|---:|---|"]
    for k, d in r["effects"].items():
        req = str(d["requested"]).lower() if isinstance(d["requested"], bool) else d["requested"]
        lines.append(f"| {k} | {'yes' if d['enabled'] else 'no'} | {req} | "
                     f"{sig(d['number']) if d['number'] is not None else '–'} | "
                     f"{d['reason']} |")
    return lines + [""]


def _loads_md(r: dict) -> list[str]:
    c, lo = r["calibration"], r["loads"]
    dp = lo["pleural_pressure_peak_Pa"]
    g = lo["gravity_m_s2"]
    ref = {"ct": "the CT is the loaded state (the motion is relative to it)",
           "unloaded": "ramped onto the CT geometry"}.get(lo.get("gravity_reference"))
    gravity = "off"
    if lo["gravity"]:
        gravity = f"on, g = ({', '.join(sig(v) for v in g)}) m/s² (LPS)" + (
            f", {ref}" if ref else "")
    k = lo["chest_wall_support_Pa_per_mm"]
    return ["## Loads (every result assumes these)", "",
            f"- pleural pressure: peak change {dp:+.1f} Pa ({sig(dp / CM_H2O_PA, sign=True)} "
            f"cmH₂O), waveform {lo['pleural_pressure_waveform']}" +
            (f", calibrated to {sig(c['target_volume_ml'])} mL ({c['mode']})"
             if c["mode"] != "none" else ""),
            f"- gravity: {gravity}; density {lo['density']}",
            f"- chest-wall support: {sig(k) + ' Pa/mm' if k else 'none'}",
            f"- anchors: {', '.join(lo['anchors']) or 'none'}", ""]


def _results_md(r: dict) -> list[str]:
    c, s = r["calibration"], r["results"]
    ok = s["in_quiet_breathing_range"]
    mark = {True: "inside", False: "**outside**"}
    rng = r["quiet_breathing_ranges"]
    lines = ["## Results", "",
             f"- tidal volume change: {sig(c['tidal_volume_ml'])} mL "
             f"({mark[ok['tidal_volume_ml']]} the quiet-breathing range "
             f"{sig(rng['tidal_volume_ml'][0])}–{sig(rng['tidal_volume_ml'][1])} mL)",
             f"- base motion (95th percentile SI, inferior 15 % of the lungs): "
             f"{sig(s['base_motion_mm'])} mm {s['base_motion_direction']} "
             f"({mark[ok['base_motion_mm']]} {sig(rng['base_motion_mm'][0])}–"
             f"{sig(rng['base_motion_mm'][1])} mm)",
             f"- compliance: {sig(c['compliance_ml_per_cmh2o'])} mL/cmH₂O "
             f"({mark[ok['compliance_ml_per_cmh2o']]} "
             f"{sig(rng['compliance_ml_per_cmh2o'][0])}–"
             f"{sig(rng['compliance_ml_per_cmh2o'][1])} mL/cmH₂O)",
             f"- displacement at end-inhale: peak {sig(s['peak_displacement_mm'])} mm, mean "
             f"{sig(s['mean_displacement_mm'])} mm",
             f"- peak principal strain {percent(s['peak_principal_strain'])} (99th "
             f"percentile; max {percent(s['max_principal_strain'])})"]
    if "gravity_peak_displacement_mm" in s:
        lines.append(f"- gravity alone: peak {sig(s['gravity_peak_displacement_mm'])} mm, "
                     f"mean {sig(s['gravity_mean_displacement_mm'])} mm")
    return lines + [""]


def _solver_md(r: dict) -> list[str]:
    lines = ["## Solver", ""]
    for n, info in r["solver"].items():
        lines.append(f"- {n}: {info['method']}, {info['iterations']} iterations, relative "
                     f"residual {info['final_residual']:.1e}, set-up {sig(info['setup_s'])} s, "
                     f"solve {sig(info['solve_s'])} s")
    lines.append(f"- {r['results']['solves']} solves for {r['times_s']['outputs']} output "
                 "times (superposition)")
    e = r.get("estimate")
    if e:
        lines.append(_estimate_md(e))
    return lines + [""]


def _estimate_md(e: dict) -> str:
    """The run's size as estimated before it started (:mod:`voxlung.scene.cost`)."""
    parts = [f"{e['output_times']} output times", f"{e['linear_solves']} linear solves"]
    if e.get("field_MB"):
        parts.append(f"fields {sig(e['field_MB'])} MB before compression")
    if e.get("newmark_steps"):
        parts.append(f"{e['newmark_steps']} Newmark steps")
    if e.get("newton_iterations"):
        parts.append(f"~{e['newton_iterations']} Newton iterations")
    line = "- estimated before the start: " + ", ".join(parts)
    if e.get("switched"):
        lo, hi = e["nonlinear_seconds_estimate"]
        line += (f"; large deformation switched on by \"auto\" after the linear solve "
                 f"(estimated {sig(lo)}–{sig(hi)} s)")
    lim = e.get("limits", {})
    if lim:
        line += (f" (limits without --force: {lim['output_times']} output times, "
                 f"{sig(lim['field_MB'])} MB, {lim['newmark_steps']} Newmark steps, "
                 f"{lim['newton_iterations']} Newton iterations)")
    return line


def _breathing_png(res: CycleResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.times_s
    n_ax = 3 if res.landmarks_mm is not None else 2
    fig, ax = plt.subplots(n_ax, 1, figsize=(7, 2.2 * n_ax), sharex=True)
    ax[0].plot(t, res.factors["pressure"], color="tab:blue")
    ax[0].set_ylabel("pleural pressure\nchange Δp (Pa)")
    ax[1].plot(t, res.volume_ml, color="tab:green")
    ax[1].set_ylabel("lung volume\nchange ΔV (mL)")
    if res.landmarks_mm is not None:
        dz = res.landmarks_mm[..., 2] - res.landmarks_mm[0, :, 2][None]
        order = np.argsort(res.landmarks_mm[0, :, 2])
        for i in np.concatenate([order[:5], order[-5:]]):
            ax[2].plot(t, dz[:, i], lw=0.8,
                       color="tab:red" if i in order[:5] else "tab:purple")
        ax[2].set_ylabel("landmark SI\ndisplacement (mm, + = S)")
        ax[2].set_title("5 most inferior (red) and 5 most superior (purple) landmarks",
                        fontsize=8)
    ax[-1].set_xlabel("time (s)")
    fig.suptitle(f"{res.scene.name}: breathing cycle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
