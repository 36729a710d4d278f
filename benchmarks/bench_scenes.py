"""Scenes benchmark: what a breathing cycle costs, per effect set, solver and output step.

Four sections, one JSON document (``{"benchmark": "scenes", "machine": …, "results": …}``):

``effect_sets``
    The same cycle with effect sets from {pressure only} to {pressure + gravity + chest wall}
    and {heterogeneity off}: load-pattern solves, CG iterations, preconditioner set-up,
    iterations, the rest of :func:`~voxlung.pipeline.cycle.solve_cycle` and the run-folder output
    (:func:`~voxlung.report.runfolder.write_cycle`, into a temporary folder), with the time each set
    saves against the full set — what "only what the scene calls for" saves.
``superposition_vs_stepping``
    The pressure + gravity + chest-wall cycle solved by superposition (one cold solve per
    load pattern; and, side by side, both patterns in one block CG,
    :meth:`~voxlung.mechanics.solvers.LinearSolver.solve_pair`) and by stepping (one full
    solve per output time with the combined load, warm started from the previous step,
    one preconditioner shared by all steps), the largest difference between them (mm) and
    the time ratio; against one cold static solve with the peak load, the issue's target:
    ≤ 3 solves and a cycle ≤ 1.5 × one static solve (plus the output, which both sides
    pay) — recorded as met or missed, with the profile of both sides (set-up, CG seconds
    and iterations, the rest), the ratio the cycle would reach were the later patterns'
    solves free, and the block CG's ratio and the cost of a block iteration against a
    single one. Beside it (``static_calibrated``, not the target's baseline): a static
    analysis of the calibrated scene at its peak solved directly — the calibration solve,
    then the calibrated peak load warm-started from it — and the cycle's ratio to that.
``accuracy``
    Accuracy costs time: ``dt`` (0.5 … 0.05 s; landmark and volume trajectories interpolated
    linearly onto the finest ``dt``'s times, difference in mm and mL) and the CG tolerance
    (1e-4 … 1e-10; difference of u over the whole cycle in mm and of the volume in mL against
    rtol 1e-12), each with its time: error-vs-time tables.
``popi``
    Effect sets on the POPI real CT (``scenes/popi_ct.toml``), only in the full mode and
    only when the sample data is on this machine; otherwise the reason it was skipped.

The full mode models the quick phantom (seed-like patient 1: HU-rule E, HU density, 400 mL
breath); ``--quick`` models the small two-ellipsoid lung of
:func:`~voxlung.pipeline.cycle.ellipsoid_lungs` (a smoke run: well under a minute on an idle
machine). Numba is warmed up first; each case is timed ``--repeat`` times and the median is
reported with the spread (the full mode defaults to one repeat: a cycle of the phantom takes
tens of seconds). Nothing is written outside a temporary folder, the JSON file and its
markdown table beside it (``scenes.md``).

    python benchmarks/bench_scenes.py --json scenes.json                 # full
    python benchmarks/bench_scenes.py --json scenes.json --quick
    voxlung bench scenes --json scenes.json --quick
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _popi  # noqa: E402
from _runner import Timing, print_table, publish, table, timed, values  # noqa: E402
from _runner import main as bench_main  # noqa: E402

#: the issue's target for a linear drained cycle with pressure and gravity
TARGET_MAX_SOLVES = 3
TARGET_MAX_RATIO = 1.5

DTS_S = (0.5, 0.25, 0.1, 0.05)
RTOLS = (1e-4, 1e-6, 1e-8, 1e-10)
RTOL_REF = 1e-12

#: effect sets of the ``effect_sets`` section: name → effects overrides (the rest as the
#: scene declares them; nonlinear_geometry stays off: it is not built yet)
EFFECT_SETS = {
    "pressure only": {"gravity": False, "chest_wall": False, "heterogeneity": True},
    "pressure + chest wall": {"gravity": False, "chest_wall": True, "heterogeneity": True},
    "pressure + gravity + chest wall": {"gravity": True, "chest_wall": True,
                                        "heterogeneity": True},
    "heterogeneity off": {"gravity": True, "chest_wall": True, "heterogeneity": False},
    "as declared (auto)": {},
}
FULL_SET = "pressure + gravity + chest wall"
POPI_SETS = ("pressure only", FULL_SET)

#: the quick phantom scene (seed-like patient 1, written out so that edits of the example
#: scenes do not change the benchmark)
PHANTOM_SCENE = {
    "scene": {"name": "bench: quick phantom"},
    "volume": {"source": "phantom", "size": "quick", "seed": 0},
    "material": {"E": "hu-rule", "E_preset": "gibson-ashby", "nu": 0.35, "density": "hu"},
    "loading": {"waveform": "seed", "calibrate": "volume", "target_volume_ml": 400.0},
    "effects": {"gravity": True, "chest_wall": "auto", "nonlinear_geometry": False},
    "time": {"period_s": 5.0, "inhale_s": 2.0, "dt_s": 0.1},
    "solver": {"method": "gmg", "rtol": 1e-8},
}
#: the toy scene of the quick mode (E and density come from the toy model)
TOY_SCENE = {
    "scene": {"name": "bench: toy ellipsoid lungs"},
    "volume": {"source": "phantom"},
    "material": {"E": 1000.0, "density": 250.0},
    "loading": {"waveform": "seed", "calibrate": "volume", "target_volume_ml": 10.0},
    "effects": {"gravity": True, "chest_wall": "auto", "nonlinear_geometry": False},
    "time": {"period_s": 5.0, "inhale_s": 2.0, "dt_s": 0.5},
    "solver": {"method": "gmg", "rtol": 1e-8},
}
TOY_SHAPE = (14, 12, 16)
TOY_SPACING_MM = (8.0, 8.0, 8.0)


# ------------------------------------------------------------------ small helpers
def _quiet(fn):
    """Call ``fn()`` with warnings recorded; ``(result, [messages])``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    return out, sorted({f"{w.category.__name__}: {w.message}" for w in caught})


def _scene(doc: dict, **sections):
    from voxlung.scene import parse_scene

    d = {k: dict(v) for k, v in doc.items()}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return parse_scene(d)


def _with(scene, *, effects=None, dt_s=None, rtol=None, fields=None):
    s = scene
    if effects:
        s = s.with_effects(**effects)
    if dt_s is not None:
        s = dataclasses.replace(s, time=dataclasses.replace(s.time, dt_s=dt_s))
    if rtol is not None:
        s = dataclasses.replace(s, solver=dataclasses.replace(s.solver, rtol=rtol))
    if fields is not None:
        s = dataclasses.replace(s, output=dataclasses.replace(s.output, fields=fields))
    return s


def _toy_model():
    """The quick mode's lung: two small ellipsoids with a base-to-apex E gradient and
    landmarks (apex, mid and base of each lung)."""
    from voxlung.pipeline.cycle import ellipsoid_lungs

    m = ellipsoid_lungs(TOY_SHAPE, TOY_SPACING_MM, E_Pa=1000.0, gradient=0.8)
    X = m.grid.voxel_centres()
    pts = []
    for name in ("lung_left", "lung_right"):
        P = X[m.masks[name]]
        z = P[:, 2]
        for q in (0.1, 0.5, 0.9):
            band = np.abs(z - np.quantile(z, q)) <= m.grid.spacing[2]
            pts.append(P[band].mean(axis=0))
    return dataclasses.replace(m, landmarks=np.array(pts))


def _cycle(scene, model, out_dir: Path | None, repeat: int, block: bool = False) -> dict:
    """Time solve_cycle (and write_cycle into ``out_dir`` when given): the row of one case,
    medians over the repeats of the wall time and of the solver's set-up and iteration
    times. ``block=True``: the block CG of both patterns instead of one solve per pattern."""
    from voxlung.pipeline.cycle import solve_cycle

    runs = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        res, warns = _quiet(lambda: solve_cycle(scene, model, block=block))
        runs.append((time.perf_counter() - t0, res))
    walls = [w for w, _ in runs]
    solver = [r.stats["solver"].values() for _, r in runs]
    setup = [sum(s["setup_s"] for s in v) for v in solver]
    iters_s = [sum(s["solve_s"] for s in v) for v in solver]
    res = runs[-1][1]
    row = _cycle_row(res)
    cyc = Timing(walls).as_dict()
    row.update(cycle=cyc, cycle_s=cyc["median_s"], setup_s=statistics.median(setup),
               iterations_s=statistics.median(iters_s), warnings=warns)
    # per pattern, in solve order: the first builds the preconditioner, the others re-use it
    row["pattern_cg_s"] = {n: statistics.median(r.stats["solver"][n]["solve_s"]
                                                for _, r in runs)
                           for n in res.stats["solver"]}
    row["rest_of_cycle_s"] = max(row["cycle_s"] - row["setup_s"] - row["iterations_s"], 0.0)
    blk = [s.get("block") for s in res.stats["solver"].values()]
    if blk and blk[0]:  # the patterns were solved together: the block's iterations and time
        row["block_cg"] = {"patterns": list(res.stats["solver"]),
                           "iterations": blk[0]["iterations"],
                           "cg_s": statistics.median(
                               next(iter(r.stats["solver"].values()))["block"]["solve_s"]
                               for _, r in runs)}
    if out_dir is not None:
        from voxlung.report.runfolder import write_cycle

        k = [0]

        def write():
            k[0] += 1
            return write_cycle(res, out_dir / f"run{k[0]}")

        t_out, _ = timed(lambda: _quiet(write), repeat)
        row["output"] = t_out
        row["output_s"] = t_out["median_s"]
        row["total_s"] = row["cycle_s"] + row["output_s"]
    row["_result"] = res
    return row


def _cycle_row(res) -> dict:
    solver = res.stats["solver"]
    return {
        "solves": res.stats["solves"], "patterns": sorted(res.patterns),
        "iterations": {n: s["iterations"] for n, s in solver.items()},
        "iterations_total": int(sum(s["iterations"] for s in solver.values())),
        "output_times": len(res.times_s),
        "effects_on": sorted(k for k, d in res.decisions.items() if d.enabled),
        "tidal_volume_ml": res.calibration["tidal_volume_ml"],
        "amplitude_Pa": res.amplitude_Pa,
        "peak_displacement_mm": res.stats["peak_displacement_mm"],
    }


def _public(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}


def _say(verbose: bool):
    return (lambda s: print(f"[bench scenes] {s}", flush=True)) if verbose else (lambda s: None)


# ------------------------------------------------------------------ sections
def bench_effect_sets(scene, model, tmp: Path, repeat: int, sets=None, say=None) -> dict:
    """Cost of the cycle for each effect set (see :data:`EFFECT_SETS`)."""
    say = say or (lambda s: None)
    rows = {}
    for name, eff in EFFECT_SETS.items():
        if sets is not None and name not in sets:
            continue
        say(f"effect set {name!r}")
        sc = _with(scene, effects=eff)
        rows[name] = _public(_cycle(sc, model, tmp / f"set{len(rows)}", repeat))
    full = rows.get(FULL_SET)
    if full is not None:
        for r in rows.values():
            r["saves_vs_full_set"] = {
                "solves": full["solves"] - r["solves"],
                "iterations": full["iterations_total"] - r["iterations_total"],
                "total_s": full["total_s"] - r["total_s"],
                "fraction_of_time": (1.0 - r["total_s"] / full["total_s"]
                                     if full["total_s"] > 0 else 0.0)}
    return {"reference_set": FULL_SET, "sets": rows,
            "effects": {n: dict(e) for n, e in EFFECT_SETS.items()
                        if sets is None or n in sets}}


def _static_problem(res, k: int):
    """The combined-load problem of output time ``k`` (same operator as the patterns)."""
    a_p = float(res.factors["pressure"][k])
    if "gravity" in res.patterns:
        g = res.patterns["gravity"].problem
        return dataclasses.replace(g, pleural_pressure=a_p,
                                   density=float(res.factors["gravity"][k]) * g.density)
    return dataclasses.replace(res.patterns["pressure"].problem, pleural_pressure=a_p)


def _stepping(res, method: str, rtol: float, maxiter: int) -> dict:
    """One full solve per output time (discretise the combined load, CG warm-started from
    the previous step, one preconditioner for all steps)."""
    solver = None
    prev = None
    iters, t_disc, t_setup, t_solve = [], 0.0, 0.0, 0.0
    max_diff = 0.0
    lungs = res.model.lungs
    t0 = time.perf_counter()
    for k in range(len(res.times_s)):
        s0 = time.perf_counter()
        system = _static_problem(res, k).discretise()
        t_disc += time.perf_counter() - s0
        if solver is None:
            solver = system.solver(method)
        x0 = None if prev is None else system.x0_from(prev)
        x, info = solver.solve(system.rhs, x0=x0, rtol=rtol, maxiter=maxiter)
        sol = system.solution(x, info)
        iters.append(info.iterations)
        t_setup += info.setup_s
        t_solve += info.solve_s
        prev = sol
        d = np.linalg.norm(sol.displacement - res.displacement(k), axis=-1)[lungs]
        max_diff = max(max_diff, float(d.max()))
    wall = time.perf_counter() - t0
    return {"solves": len(iters), "iterations": iters, "iterations_total": int(sum(iters)),
            "discretise_s": t_disc, "setup_s": t_setup, "iterations_s": t_solve,
            "wall_s": wall, "max_difference_mm": max_diff,
            "preconditioner": "built once, shared by all steps; x0 = previous step"}


def _static_calibrated(res, method: str, rtol: float, maxiter: int):
    """A static analysis of the calibrated scene at its peak, solved the direct way: the
    calibration solve (unit pleural pressure, amplitude = target volume / its volume
    change), then the combined peak load (calibrated pressure + gravity) as one solve
    warm-started from the scaled calibration solution; one discretisation of the operator
    and one preconditioner. The second solution and its SolveInfos."""
    from voxlung.pipeline.cycle import unit_pressure_load, volume_change_ml

    k = res.peak_index
    unit = res.patterns["pressure"].problem
    system = unit.discretise()
    solver = system.solver(method)
    x, info_p = solver.solve(system.rhs, rtol=rtol, maxiter=maxiter)
    sol_p = system.solution(x, info_p)
    target = res.calibration.get("target_volume_ml")
    amp = (target / volume_change_ml(sol_p, unit_pressure_load(unit)) if target
           else res.amplitude_Pa)
    a_p = amp * float(res.factors["pressure"][k]) / res.amplitude_Pa
    peak = dataclasses.replace(_static_problem(res, k), pleural_pressure=a_p)
    psys = peak.discretise(operator_of=system)
    x, info = solver.solve(psys.rhs, x0=a_p * x, rtol=rtol, maxiter=maxiter)
    return psys.solution(x, info), [info_p, info]


def bench_superposition_vs_stepping(scene, model, tmp: Path, repeat: int, say=None) -> dict:
    """Superposition (solve_cycle) vs one solve per output time, and the issue's target."""
    say = say or (lambda s: None)
    sc = _with(scene, effects=EFFECT_SETS[FULL_SET])
    say(f"superposition cycle ({sc.time.dt_s} s steps)")
    sup = _cycle(sc, model, tmp / "superposition", repeat)
    res = sup.pop("_result")
    say("the same cycle with both patterns in one block CG")
    blk = _public(_cycle(sc, model, None, repeat, block=True))
    k = res.peak_index
    spec = sc.solver
    say("one cold static solve with the peak load")
    static_runs = []

    def one_static():
        sol = _static_problem(res, k).solve(method=spec.method, rtol=spec.rtol,
                                            maxiter=spec.maxiter)
        static_runs.append(sol.info)
        return sol

    t_static, static = timed(one_static, repeat)
    say("a static analysis of the calibrated scene (calibration solve + peak-load solve)")
    cal_runs = []

    def one_calibrated():
        sol, infos = _static_calibrated(res, spec.method, spec.rtol, spec.maxiter)
        cal_runs.append(infos)
        return sol

    t_cal, cal = timed(one_calibrated, repeat)
    cal_diff = float(np.linalg.norm(cal.displacement - res.displacement(k), axis=-1)[
        model.lungs].max())
    say(f"stepping: {len(res.times_s)} full solves")
    step = _stepping(res, spec.method, spec.rtol, spec.maxiter)
    scale = float(np.linalg.norm(res.displacement(k), axis=-1)[model.lungs].max())
    step["max_difference_relative"] = step["max_difference_mm"] / scale if scale else 0.0
    static_s = t_static["median_s"]
    limit = TARGET_MAX_RATIO * static_s
    target = {
        "rule": f"solves <= {TARGET_MAX_SOLVES} and cycle + output <= {TARGET_MAX_RATIO} x "
                "one static solve + output (output on both sides)",
        "solves": sup["solves"], "cycle_s": sup["cycle_s"], "static_solve_s": static_s,
        "output_s": sup["output_s"], "cycle_over_static": sup["cycle_s"] / static_s,
        "limit_s": limit + sup["output_s"], "measured_s": sup["total_s"],
        "solves_met": sup["solves"] <= TARGET_MAX_SOLVES,
        "time_met": sup["cycle_s"] <= limit,
    }
    target["met"] = bool(target["solves_met"] and target["time_met"])
    target["profile"] = _cycle_profile(sup, static_s, static_runs)
    target["block_cg"] = {
        "cycle_s": blk["cycle_s"], "iterations": blk["iterations"],
        "cycle_over_static": blk["cycle_s"] / static_s,
        "block_over_one_solve_per_pattern": blk["cycle_s"] / sup["cycle_s"],
        "profile": _cycle_profile(blk, static_s, static_runs).get("block")}
    return {
        "dt_s": sc.time.dt_s, "output_times": len(res.times_s),
        "superposition": sup, "superposition_block_cg": blk,
        "static_solve": {"timing": t_static, "static_s": static_s,
                         "iterations": static.info.iterations, "setup_s": static.info.setup_s,
                         "iterations_s": static.info.solve_s, "load": "peak pressure + gravity"},
        "static_calibrated": {
            "timing": t_cal, "static_s": t_cal["median_s"],
            "solves": 2, "iterations": [i.iterations for i in cal_runs[-1]],
            "setup_s": cal_runs[-1][0].setup_s,
            "iterations_s": sum(i.solve_s for i in cal_runs[-1]),
            "cycle_over_static_calibrated": sup["cycle_s"] / t_cal["median_s"],
            "max_difference_mm": cal_diff,
            "max_difference_relative": cal_diff / scale if scale else 0.0,
            "note": "the other reading of 'one static solve' for a calibrated scene: what a "
                    "static analysis of this scene at its peak costs when solved directly "
                    "(calibration solve, then the calibrated peak load). The target above is "
                    "checked against the single cold solve of the given peak load."},
        "stepping": step,
        "stepping_over_superposition": step["wall_s"] / sup["cycle_s"],
        "target": target,
    }


def _cycle_profile(sup: dict, static_s: float, static_infos: list) -> dict:
    """Where the cycle's time goes against the static solve's (medians, seconds).

    ``cycle_s = setup_s + Σ pattern_cg_s + rest_s`` (rest: material, both discretisations,
    calibration, strain statistics, landmarks); ``static_s = setup_s + cg_s + rest_s``
    (rest: one discretisation and the solution). ``ratio_if_later_patterns_free`` is the
    ratio the cycle would reach were every pattern after the first free: the floor no
    initial guess for the later solves can go below; ``later_patterns_budget_s`` is what the
    later CG solves may cost together for the ratio to meet the target."""
    names = list(sup["pattern_cg_s"])
    cg = sup["pattern_cg_s"]
    later = sum(cg[n] for n in names[1:])
    s_setup = statistics.median(i.setup_s for i in static_infos)
    s_cg = statistics.median(i.solve_s for i in static_infos)
    first_part = sup["cycle_s"] - later
    out = {
        "cycle": {"setup_s": sup["setup_s"], "pattern_cg_s": dict(cg),
                  "pattern_iterations": dict(sup["iterations"]),
                  "rest_s": max(sup["cycle_s"] - sup["setup_s"] - sum(cg.values()), 0.0),
                  "output_s": sup.get("output_s")},
        "static": {"setup_s": s_setup, "cg_s": s_cg,
                   "iterations": static_infos[-1].iterations,
                   "rest_s": max(static_s - s_setup - s_cg, 0.0)},
        "seconds_per_cg_iteration": {n: cg[n] / max(sup["iterations"][n], 1) for n in names},
        "later_patterns_over_static": later / static_s,
        "ratio_if_later_patterns_free": first_part / static_s,
        "later_patterns_budget_s": TARGET_MAX_RATIO * static_s - first_part,
    }
    if "block_cg" in sup:  # one block CG for all patterns (its time sits on the first)
        b = sup["block_cg"]
        per_block = b["cg_s"] / max(b["iterations"], 1)
        per_static = s_cg / max(static_infos[-1].iterations, 1)
        out["block"] = {
            **b, "seconds_per_block_iteration": per_block,
            "block_iteration_over_static_iteration": per_block / per_static if per_static else
            None,
            "note": "the patterns share every iteration: 'later patterns free' does not apply; "
                    "the figure that decides the ratio is the cost of a block iteration "
                    "against a single one"}
    return out


def _interp_to(t_from, y_from, t_to):
    """Linear interpolation of ``y_from`` (n_t, ...) onto ``t_to``."""
    flat = y_from.reshape(len(t_from), -1)
    out = np.stack([np.interp(t_to, t_from, flat[:, j]) for j in range(flat.shape[1])], 1)
    return out.reshape((len(t_to),) + y_from.shape[1:])


def bench_dt(scene, model, tmp: Path, repeat: int, say=None) -> list[dict]:
    """Error of the trajectories vs the finest dt, with each dt's cycle + output time."""
    say = say or (lambda s: None)
    runs = {}
    for dt in DTS_S:
        say(f"dt = {dt} s")
        sc = _with(scene, effects=EFFECT_SETS[FULL_SET], dt_s=dt)
        runs[dt] = _cycle(sc, model, tmp / f"dt{dt}", repeat)
    ref = runs[min(DTS_S)]["_result"]
    rows = []
    for dt in DTS_S:
        r = runs[dt]
        res = r["_result"]
        v = _interp_to(res.times_s, res.volume_ml, ref.times_s)
        row = {"dt_s": dt, "output_times": r["output_times"], "cycle_s": r["cycle_s"],
               "output_s": r["output_s"], "total_s": r["total_s"],
               "volume_error_ml": float(np.abs(v - ref.volume_ml).max())}
        if res.landmarks_mm is not None:
            lm = _interp_to(res.times_s, res.landmarks_mm, ref.times_s)
            row["landmark_error_mm"] = float(np.linalg.norm(lm - ref.landmarks_mm,
                                                            axis=-1).max())
            row["landmarks"] = int(res.landmarks_mm.shape[1])
        rows.append(row)
    return rows


def _cycle_field_error(res, ref) -> float:
    """max over output times and lung voxels of |u − u_ref|, mm (same output times)."""
    lungs = ref.model.lungs
    err = 0.0
    for k in range(len(ref.times_s)):
        d = np.linalg.norm(res.displacement(k) - ref.displacement(k), axis=-1)[lungs]
        err = max(err, float(d.max()))
    return err


def bench_rtol(scene, model, repeat: int, say=None) -> list[dict]:
    """Error of u over the cycle vs the rtol 1e-12 answer, with the cycle time."""
    say = say or (lambda s: None)
    runs = {}
    for rtol in (*RTOLS, RTOL_REF):
        say(f"rtol = {rtol:g}")
        sc = _with(scene, effects=EFFECT_SETS[FULL_SET], rtol=rtol)
        runs[rtol] = _cycle(sc, model, None, repeat)
    ref = runs[RTOL_REF]["_result"]
    scale = float(max(np.linalg.norm(ref.displacement(k), axis=-1)[model.lungs].max()
                      for k in range(len(ref.times_s))))
    rows = []
    for rtol in (*RTOLS, RTOL_REF):
        r = runs[rtol]
        res = r["_result"]
        e = _cycle_field_error(res, ref)
        row = {"rtol": rtol, "iterations": r["iterations"],
               "iterations_total": r["iterations_total"], "cycle_s": r["cycle_s"],
               "iterations_s": r["iterations_s"], "max_error_mm": e,
               "max_error_relative": e / scale if scale else 0.0,
               "volume_error_ml": float(np.abs(res.volume_ml - ref.volume_ml).max())}
        if res.landmarks_mm is not None:
            row["landmark_error_mm"] = float(np.linalg.norm(
                res.landmarks_mm - ref.landmarks_mm, axis=-1).max())
        rows.append(row)
    return rows


def bench_popi(tmp: Path, repeat: int, say=None) -> dict:
    """Effect sets on the POPI lungs (scenes/popi_ct.toml), or why they were skipped."""
    try:
        scene, model, build_s = _popi.model(say)
    except _popi.Unavailable as exc:
        return {"skipped": str(exc)}
    out = {"scene": _popi.SCENE.name, "build": Timing([build_s]).as_dict(),
           "lung_voxels": int(model.lungs.sum()), "lung_volume_ml": model.lung_volume_ml,
           "shape_zyx": list(model.grid.shape)}
    out.update(bench_effect_sets(scene, model, tmp / "popi", repeat, sets=POPI_SETS, say=say))
    return out


# ------------------------------------------------------------------ driver
def _warm_up() -> None:
    """Compile the numba kernels (solve, strain, output) on a tiny model, untimed: the
    cycle, and single and block (pair) solves on a multigrid hierarchy of two levels (the
    tiny model alone is factorised directly, which would leave the smoother, transfer and
    coarse-level kernels to compile inside the first timed multi-level solve)."""
    from voxlung.pipeline.cycle import ellipsoid_lungs, scene_problems, solve_cycle

    m = ellipsoid_lungs((8, 8, 10), (10.0, 10.0, 10.0))
    sc = _scene(TOY_SCENE, loading={"target_volume_ml": 0.01 * m.lung_volume_ml},
                time={"dt_s": 2.5}).with_effects(gravity=True, chest_wall=True)
    _quiet(lambda: solve_cycle(sc, m))

    def levels():
        probs = scene_problems(sc, m)
        p = probs["pressure"].discretise()
        g = probs["gravity"].discretise(operator_of=p)
        # box storage: the pair path's (block=True builds that); then the compact default
        solver = p.solver("gmg", {"coarse_nodes": 60, "storage": "box"})
        solver.solve_pair(p.rhs, g.rhs, rtol=1e-6)
        p.solver("gmg", {"coarse_nodes": 60}).solve(g.rhs, rtol=1e-6)
        solver.solve(g.rhs, rtol=1e-6)

    _quiet(levels)


#: the sections of the results, in the order they run
SECTIONS = ("effect_sets", "superposition_vs_stepping", "accuracy", "popi")


def run(quick: bool = False, *, repeat: int | None = None, popi: bool = True,
        threads: int | None = None, verbose: bool = False, sections=SECTIONS) -> dict:
    """Run the ``sections`` (default: all of :data:`SECTIONS`); the ``results`` of the JSON
    document."""
    sections = tuple(sections)
    say = _say(verbose)
    if threads:
        import numba

        numba.set_num_threads(int(threads))
    t_all = time.perf_counter()
    if repeat is None:
        repeat = 3 if quick else 1
    say("warming numba up")
    _warm_up()
    if sections == ("popi",) and not quick:  # nothing needs the phantom
        model, scene, build = None, None, None
    elif quick:
        model = _toy_model()
        scene = _scene(TOY_SCENE, loading={"target_volume_ml": 0.02 * model.lung_volume_ml})
        build = None
    else:
        from voxlung.pipeline.cycle import build_model

        scene = _scene(PHANTOM_SCENE)
        say("building the quick phantom")
        build, model = timed(lambda: build_model(scene), 1)
    config = {"quick": quick, "repeat": repeat, "sections": list(sections),
              "dts_s": list(DTS_S), "rtols": list(RTOLS), "rtol_reference": RTOL_REF,
              "numba_threads": _numba_threads()}
    if model is not None:
        config.update(model=model.description, lung_voxels=int(model.lungs.sum()),
                      lung_volume_ml=model.lung_volume_ml, shape_zyx=list(model.grid.shape),
                      spacing_mm=[float(v) for v in model.grid.spacing],
                      scene=scene.as_dict(), build=build)
    results = {"config": config}
    with tempfile.TemporaryDirectory(prefix="voxlung-bench-scenes-") as d:
        tmp = Path(d)
        if "effect_sets" in sections:
            results["effect_sets"] = bench_effect_sets(scene, model, tmp, repeat, say=say)
        if "superposition_vs_stepping" in sections:
            results["superposition_vs_stepping"] = bench_superposition_vs_stepping(
                scene, model, tmp, repeat, say=say)
            results["targets"] = results["superposition_vs_stepping"]["target"]
        if "accuracy" in sections:
            results["accuracy"] = {
                "dt": bench_dt(scene, model, tmp, repeat, say=say),
                "rtol": bench_rtol(scene, model, repeat, say=say),
                "note": "superposition solves the same load patterns for every dt: dt costs "
                        "output time only; the rtol error is max |u − u(rtol 1e-12)| over "
                        "all output times and lung voxels (the volume is calibrated to the "
                        "target at every rtol, so its error stays tiny)",
            }
        if "popi" in sections:
            if quick or not popi:
                results["popi"] = {"skipped": "quick mode" if quick else "--no-popi"}
            else:
                results["popi"] = bench_popi(tmp, repeat, say=say)
    results["total_s"] = time.perf_counter() - t_all
    return results


def _numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())


_SET_COLUMNS = ["solves", "iterations_total", "setup_s", "iterations_s", "cycle_s", "output_s",
                "total_s"]
#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Effect sets", "effect_sets.sets",
          [*_SET_COLUMNS, ("saves (s)", "saves_vs_full_set.total_s")], key="set"),
    values("Superposition against stepping, and the target", [
        ("output times", "superposition_vs_stepping.output_times"),
        ("superposition cycle (s)", "superposition_vs_stepping.superposition.cycle_s"),
        ("superposition solves", "superposition_vs_stepping.superposition.solves"),
        ("block CG cycle (s)", "superposition_vs_stepping.superposition_block_cg.cycle_s"),
        ("stepping (s)", "superposition_vs_stepping.stepping.wall_s"),
        ("stepping solves", "superposition_vs_stepping.stepping.solves"),
        ("stepping / superposition", "superposition_vs_stepping.stepping_over_superposition"),
        ("stepping max difference (mm)",
         "superposition_vs_stepping.stepping.max_difference_mm"),
        ("one static solve (s)", "superposition_vs_stepping.target.static_solve_s"),
        ("cycle / static solve", "superposition_vs_stepping.target.cycle_over_static"),
        ("static analysis of the calibrated scene (s)",
         "superposition_vs_stepping.static_calibrated.static_s"),
        ("target: solves met", "superposition_vs_stepping.target.solves_met"),
        ("target: time met", "superposition_vs_stepping.target.time_met"),
        ("target met", "superposition_vs_stepping.target.met")]),
    table("Accuracy against dt", "accuracy.dt",
          ["dt_s", "output_times", "cycle_s", "output_s", "total_s", "volume_error_ml",
           "landmark_error_mm"]),
    table("Accuracy against the CG tolerance", "accuracy.rtol",
          ["rtol", "iterations_total", "cycle_s", "max_error_mm", "volume_error_ml"]),
    table("Effect sets on the POPI lungs", "popi.sets", _SET_COLUMNS, key="set"),
]
DESCRIPTION = __doc__.splitlines()[0]


def run_benchmark(path, quick: bool = False, **kw) -> dict:
    """Run the benchmark; write its JSON document to ``path`` and the markdown beside it."""
    return publish(path, "scenes", run(quick, **kw), quick=quick, description=DESCRIPTION,
                   tables=TABLES, echo=False)


def print_summary(results: dict) -> None:
    cols = ["set", "solves", "iterations_total", "setup_s", "iterations_s", "cycle_s",
            "output_s", "total_s"]
    if "effect_sets" in results:
        print_table([{"set": n, **r} for n, r in results["effect_sets"]["sets"].items()], cols)
    if "superposition_vs_stepping" in results:
        sv = results["superposition_vs_stepping"]
        sup, step, t = sv["superposition"], sv["stepping"], sv["target"]
        print(f"\nsuperposition {sup['cycle_s']:.3g} s ({sup['solves']} solves) vs stepping "
              f"{step['wall_s']:.3g} s ({step['solves']} solves): ratio "
              f"{sv['stepping_over_superposition']:.3g}, max difference "
              f"{step['max_difference_mm']:.3g} mm")
        print(f"target: cycle {t['cycle_s']:.3g} s vs 1.5 x static "
              f"{1.5 * t['static_solve_s']:.3g} s, {t['solves']} solves -> "
              f"{'met' if t['met'] else 'missed'}")
        pr = t["profile"]
        c, st = pr["cycle"], pr["static"]
        cg = ", ".join(f"{n} {v:.3g} s ({c['pattern_iterations'][n]} it)"
                       for n, v in c["pattern_cg_s"].items())
        print(f"  cycle: set-up {c['setup_s']:.3g} s, CG {cg}, rest {c['rest_s']:.3g} s; "
              f"static: set-up {st['setup_s']:.3g} s, CG {st['cg_s']:.3g} s "
              f"({st['iterations']} it), rest {st['rest_s']:.3g} s"
              + ("" if "block" in pr else "; ratio were the later patterns free "
                 f"{pr['ratio_if_later_patterns_free']:.3g}"))
        if "block" in pr:
            b = pr["block"]
            print(f"  block CG: {b['iterations']} iterations for {', '.join(b['patterns'])}, "
                  f"{b['cg_s']:.3g} s, a block iteration "
                  f"{b['block_iteration_over_static_iteration']:.3g} x a single one")
        o = t.get("block_cg")
        if o:
            b = o.get("profile") or {}
            print(f"  block CG instead: cycle {o['cycle_s']:.3g} s "
                  f"({o['cycle_over_static']:.3g} x static, "
                  f"{o['block_over_one_solve_per_pattern']:.3g} x one solve per pattern), "
                  f"{b.get('iterations')} block iterations, each "
                  f"{b.get('block_iteration_over_static_iteration') or 0:.3g} x a single one")
        c = sv.get("static_calibrated")
        if c:
            print(f"  static analysis of the calibrated scene (2 solves, {c['iterations']} it): "
                  f"{c['static_s']:.3g} s; cycle / that {c['cycle_over_static_calibrated']:.3g}")
        print()
    if "accuracy" in results:
        print_table(results["accuracy"]["dt"], ["dt_s", "output_times", "cycle_s", "output_s",
                                           "total_s", "volume_error_ml", "landmark_error_mm"])
        print()
        print_table(results["accuracy"]["rtol"], ["rtol", "iterations_total", "cycle_s",
                                             "max_error_mm", "volume_error_ml"])
    popi = results.get("popi")
    if popi is not None and "skipped" in popi:
        print(f"\nPOPI: skipped ({popi['skipped']})")
    elif popi is not None:
        print(f"\nPOPI ({popi['lung_voxels']} lung voxels):")
        print_table([{"set": n, **r} for n, r in popi["sets"].items()], cols)
    print(f"\ntotal {results['total_s']:.1f} s")


def _arguments(ap) -> None:
    ap.add_argument("--repeat", type=int, default=None,
                    help="timed runs per case (default 3 quick, 1 full)")
    ap.add_argument("--no-popi", dest="popi", action="store_false",
                    help="skip the POPI section")
    ap.add_argument("--threads", type=int, default=None,
                    help="numba threads (default: numba's own choice)")
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                    help="run only these sections (default: all)")
    ap.add_argument("-v", "--verbose", action="store_true", help="say what runs")


def main(argv=None) -> int:
    return bench_main("scenes", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="toy two-ellipsoid lungs instead of the quick phantom "
                                 "(smoke run)",
                      arguments=_arguments, after=lambda doc: print_summary(doc["results"]))


if __name__ == "__main__":
    sys.exit(main())
