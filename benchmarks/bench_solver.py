"""Static-solver benchmark: every tool timed alike, memory by child-process RSS, targets.

Every timing — voxlung GMG (each named multigrid variant), pyamg, the naive
kernel and ParOSol — goes through :func:`benchmarks._runner.measure` (kernels
warmed up, at least 3 repeats, median and spread, never under tracemalloc);
every memory figure is the peak RSS growth of a fresh child process per case
over its loaded inputs (:func:`benchmarks._runner.child_peak_rss`), or for
ParOSol the sampled peak RSS of its rank processes. Each peer's convergence
is recorded and a ratio against a peer that did not converge is refused
(``null`` + reason). What voxlung times is *from the loaded inputs to the
solution*: declare the problem, discretise, build the preconditioner, solve
(phases reported apart); a fresh problem per repeat, through the public API
(:mod:`benchmarks._mech`).

Sections:

``cubes``
    ``random_modulus_cube(N)`` (log-uniform E in [0.2, 80] kPa, axial test,
    rtol 1e-8): each GMG variant (SRI element), the naive node-gather kernel vs
    the fast one (one matvec), pyamg smoothed aggregation (assembly, setup, solve
    apart) and ParOSol (2 MPI ranks) beside voxlung on ParOSol's discrete problem
    (full integration, E as ParOSol stores it). Two ParOSol ratios: against its
    wall time (writing its input, process start, reading its output included)
    and against its own reported "Overall" time.
``popi``
    The POPI lungs at 2 mm (apex + hilum anchored, pleural pressure −100 Pa) with
    HU-derived and homogeneous E, each GMG variant; and ``popi_parosol``:
    ParOSol's axial test on the lung voxels (:func:`_solver_cases.axial_slab_inputs`)
    beside voxlung on the same problem (full integration).
``popi_full``
    The POPI lungs at full resolution (0.98 × 0.98 × 2 mm, ~9 M DOF; HU-derived E, the
    same loads), each GMG variant run once in a fresh memory child (peak RSS, growth
    over the loaded inputs, CG iterations, the child's wall time of the one run — too
    slow for repeats). Not in the default sections (``--sections popi_full``); use the
    compact variant, e.g. ``--variant compact='{"storage": "compact", "coarse_dtype":
    "float32"}'``.
``phantom``, ``two_blocks``
    The phantom's lungs (the demo problem) and two blocks joined by one voxel,
    each GMG variant.
``repeated_solves``
    Cold solve, adjoint solve (same preconditioner), a second load pattern
    (gravity) on the same preconditioner, and a solve after a random ±30 % change
    of E (warm start, preconditioner updated or rebuilt); beside them the inverse's own
    inner loop (``inverse_loop``: the forward and adjoint solves of L-BFGS evaluations,
    warm-started, against a cold solve).
``accuracy``
    Lamé shell: RMS error vs time (and a Pareto PNG next to the JSON).
``targets``
    Issue 8's targets, each with the measured value, the limit and met/missed.

GMG variants are named ``mg_options`` (default: ``default``, no options — what a user
gets: ``coarsening="auto"``, the box hierarchy on a cube, the topology one on lungs —
``box`` and ``topology`` coarsening, and ``compact``: topology coarsening with the whole
system stored over the active nodes and float32 Galerkin matrices — the variant issue 8's
memory target is met with); e.g. the Galerkin-vs-rediscretised comparison of the multigrid
docstring is ``--variant redisc='{"coarse": "rediscretise"}' --variant
galerkin='{"coarse": "galerkin"}'``.

The ``quick`` mode (``run_benchmark(path, quick=True)``, ``voxlung bench solver
--quick``) uses tiny sizes, no real data and no peer but pyamg: a smoke test in
well under a minute. Nothing is written outside the JSON's folder and a
temporary folder (numba's kernel cache aside).

Run: ``python benchmarks/bench_solver.py --json bench-results/solver.json`` (or
``voxlung bench solver --json FILE``). For BLAS-heavy peers the command may unset
OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE together for itself
(``env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python benchmarks/bench_solver.py``);
this script never does.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import _mech, _popi  # noqa: E402
from benchmarks import _solver_cases as sc  # noqa: E402
from benchmarks._runner import (  # noqa: E402
    child_peak_rss,
    convergence,
    measure,
    memory_method_check,
    print_table,
    publish,
    ratio,
    table,
    target_row,
    values,
)
from benchmarks._runner import main as bench_main  # noqa: E402
from benchmarks.naive_hex8 import naive_apply  # noqa: E402

#: Named multigrid variants (``mg_options`` of ``GeometricMultigrid``); a variant
#: whose options this voxlung does not accept is recorded as unsupported.
DEFAULT_VARIANTS = {"default": {}, "box": {"coarsening": "box"},
                    "topology": {"coarsening": "topology"},
                    "compact": {"storage": "compact", "coarse_dtype": "float32"}}

CASES = "benchmarks._solver_cases"


class _Config:
    def __init__(self, *, variants, repeat, rtol, memory, tmp: Path, quick: bool,
                 parosol_ranks: int):
        self.variants = variants
        self.repeat = max(3, int(repeat))
        self.rtol = rtol
        self.memory = memory
        self.tmp = tmp
        self.quick = quick
        self.parosol_ranks = parosol_ranks
        self.unsupported: dict[str, str] = {}


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --------------------------------------------------------------------------- one case
def _gmg_rows(cfg: _Config, case: str, inputs: dict, *, build: str, build_kwargs: dict,
              warm_inputs: dict, warm_build_kwargs: dict, element: str,
              keep_solution: bool = False, memory: bool | None = None) -> dict:
    """Time (and memory-measure) voxlung GMG for every variant on one case."""
    rows = {}
    for name, opts in cfg.variants.items():
        if name in cfg.unsupported:
            rows[name] = {"supported": False, "reason": cfg.unsupported[name],
                          "mg_options": opts}
            continue
        _, note = _mech.effective_mg_options(opts)
        row = {"case": case, "tool": "voxlung GMG-PCG", "variant": name, "mg_options": opts,
               "element": element}
        if note:
            row["note"] = note
        try:
            t = measure(lambda o=opts: sc.gmg_case(inputs, mg_options=o, rtol=cfg.rtol,
                                                  keep_solution=keep_solution),
                        repeat=cfg.repeat, warmup=1,
                        warmup_fn=lambda o=opts: sc.gmg_case(warm_inputs, mg_options=o,
                                                             rtol=cfg.rtol))
        except _mech.Unsupported as exc:
            cfg.unsupported[name] = str(exc)
            rows[name] = {"supported": False, "reason": str(exc), "mg_options": opts}
            _log(f"{case}: variant {name!r} unsupported: {exc}")
            continue
        row.update(supported=True, dofs=t.result["dofs"],
                   active_voxels=t.result.get("active_voxels"), levels=t.result.get("levels"),
                   timing=t.as_dict(), convergence=convergence(t.results))
        if keep_solution:
            row["_solution"] = t.result.get("solution")
        if cfg.memory if memory is None else memory:
            row["memory"] = child_peak_rss(build, build_kwargs, f"{CASES}:gmg_case",
                                           run_kwargs={"mg_options": opts, "rtol": cfg.rtol},
                                           warm_build_kwargs=warm_build_kwargs)
        rows[name] = row
        _log(f"{case} [{name}]: {row['dofs']} DOF, {row['convergence']['iterations']} it, "
             f"median {row['timing']['median_s']:.3f} s (spread {row['timing']['spread']:.0%})"
             + (f", {row['memory'].get('bytes_per_dof', float('nan')):.0f} B/DOF"
                if "memory" in row else ""))
    return rows


def _first_supported(rows: dict) -> tuple[str | None, dict | None]:
    for name, r in rows.items():
        if r.get("supported"):
            return name, r
    return None, None


def _median(row: dict | None, phase: str | None = None) -> float | None:
    if not row or not row.get("timing"):
        return None
    if phase is None:
        return row["timing"]["median_s"]
    return row["timing"].get("phases_median_s", {}).get(phase)


def _converged(row: dict | None) -> bool | None:
    if not row or "convergence" not in row:
        return None
    return row["convergence"].get("converged")


def _strip_solutions(rows: dict) -> None:
    for r in rows.values():
        if isinstance(r, dict):
            r.pop("_solution", None)


# --------------------------------------------------------------------------- peers
def bench_matvec(op, cfg: _Config) -> dict:
    """One operator product: the fast kernel vs the naive node-gather kernel (same element)."""
    x = np.random.default_rng(0).standard_normal(op.shape) * op.free
    y = np.empty(op.shape)
    fast = measure(lambda: op.apply_masked(x, y), repeat=cfg.repeat, warmup=2, min_time=0.05)
    naive = measure(lambda: naive_apply(x, op.E, op.free, op.K_ref, y), repeat=cfg.repeat,
                    warmup=1, min_time=0.05)
    n_el = op.n_active_voxels
    return {"element": sc.ELEMENT[op.integration], "fast": fast.as_dict(),
            "naive": naive.as_dict(), "fast_Melem_per_s": n_el / fast.median / 1e6,
            "speedup_vs_naive": ratio(naive.median, fast.median, what="naive / fast")}


def bench_pyamg(cfg: _Config, case: str, inputs: dict, *, build: str, build_kwargs: dict,
                warm_inputs: dict, memory: bool) -> dict:
    row = {"case": case, "tool": "pyamg SA-PCG (assembled BSR)", "element":
           sc.ELEMENT[inputs.get("integration", "sri")]}
    try:
        t = measure(lambda: sc.amg_case(inputs, rtol=cfg.rtol), repeat=cfg.repeat, warmup=1,
                    warmup_fn=lambda: sc.amg_case(warm_inputs, rtol=cfg.rtol))
    except Exception as exc:  # a peer failing must not hide our figures
        return {**row, "available": False, "reason": f"failed: {type(exc).__name__}: {exc}"}
    row.update(available=True, dofs=t.result["dofs"], levels=t.result["levels"],
               timing=t.as_dict(), convergence=convergence(t.results))
    if memory:
        row["memory"] = child_peak_rss(build, build_kwargs, f"{CASES}:amg_case",
                                       run_kwargs={"rtol": cfg.rtol})
    return row


def _parosol_available() -> tuple[bool, str]:
    try:
        from benchmarks import _parosol
    except Exception as exc:  # noqa: BLE001
        return False, f"benchmarks._parosol does not import: {exc}"
    if not _parosol.available():
        return False, "parosol-py not installed or its executable does not run " \
                      "(pip install parosol-py, in the bench extra)"
    return True, ""


def bench_parosol(cfg: _Config, case: str, p_inputs: dict, *, warm_inputs: dict,
                  vox_build: str, vox_build_kwargs: dict, vox_warm_build_kwargs: dict,
                  memory: bool) -> dict:
    """ParOSol's axial test and voxlung on the same discrete problem, side by side."""
    ok, why = _parosol_available()
    out: dict = {"element": {"parosol": sc.PAROSOL_ELEMENT, "voxlung": sc.ELEMENT["full"]}}
    if not ok:
        return {**out, "available": False, "reason": why}
    try:
        t = measure(lambda: sc.parosol_case(p_inputs, rtol=cfg.rtol, ranks=cfg.parosol_ranks,
                                            keep_solution=True),
                    repeat=cfg.repeat, warmup=1,
                    warmup_fn=lambda: sc.parosol_case(warm_inputs, rtol=cfg.rtol,
                                                      ranks=cfg.parosol_ranks))
    except Exception as exc:  # noqa: BLE001 - a peer failing must not hide our figures
        return {**out, "available": True,
                "reason": f"failed: {type(exc).__name__}: {exc}"[:500],
                "traceback": traceback.format_exc()[-1500:]}
    conv = convergence(t.results)
    par = {"tool": f"ParOSol ({cfg.parosol_ranks} MPI ranks, via parosol-py)",
           "timing": t.as_dict(), "convergence": conv, "dofs": t.result["dofs"],
           "wall_includes": "writing its HDF5 input, process (MPI) start, its run, reading "
                            "its output back", "own_time": "its reported 'Overall' "
                            "(Constant: read, mesh, matrix, preconditioner, output; + "
                            "Solving: the PCG iterations)"}
    if memory:
        try:
            m = sc.parosol_case(p_inputs, rtol=cfg.rtol, ranks=1, poll_memory=True)["memory"]
            b = sc.parosol_case(warm_inputs, rtol=cfg.rtol, ranks=1, poll_memory=True)["memory"]
            growth = m["peak_rss_MB"] - b["peak_rss_MB"]
            par["memory"] = {"peak_rss_MB": m["peak_rss_MB"],
                             "runtime_baseline_MB": b["peak_rss_MB"],
                             "peak_rss_growth_MB": growth,
                             "bytes_per_dof": growth * 2**20 / t.result["dofs"],
                             "method": "1 MPI rank; " + m["method"] + "; growth over the "
                                       "same run on a tiny case (runtime baseline)"}
        except Exception as exc:  # noqa: BLE001
            par["memory"] = {"error": f"{type(exc).__name__}: {exc}"}
    out["parosol"] = par
    vox = _gmg_rows(cfg, case + "_parosol_problem", p_inputs, build=vox_build,
                    build_kwargs=vox_build_kwargs, warm_inputs=warm_inputs,
                    warm_build_kwargs=vox_warm_build_kwargs, element=sc.ELEMENT["full"],
                    keep_solution=True, memory=memory)
    d = t.result.get("solution")
    for r in vox.values():
        if not r.get("supported"):
            continue
        u = r.pop("_solution", None)
        if d is not None and u is not None and d.shape == u.shape:
            r["max_rel_difference_vs_parosol"] = float(np.abs(d - u).max()
                                                       / max(np.abs(u).max(), 1e-300))
        vc, pc = _converged(r), conv.get("converged")
        r["ratio_vs_parosol_wall"] = ratio(
            _median(r), t.median, num_converged=vc, den_converged=pc,
            what="voxlung total (declare+discretise+setup+solve) / ParOSol wall")
        r["ratio_vs_parosol_own_time"] = ratio(
            _median(r), t.phase_medians().get("parosol_overall_s"), num_converged=vc,
            den_converged=pc, what="voxlung total / ParOSol's own reported Overall time")
        r["ratio_iterations_only"] = ratio(
            _median(r, "solve_s"), t.phase_medians().get("parosol_solving_s"),
            num_converged=vc, den_converged=pc,
            what="voxlung CG phase / ParOSol's reported Solving phase")
    out["voxlung"] = vox
    out["available"] = True
    return out


# --------------------------------------------------------------------------- sections
def section_cubes(sizes, cfg: _Config, *, pyamg_max: int, parosol_max: int,
                  pyamg_memory: bool) -> list[dict]:
    out = []
    # warm-up instances: 14^3 has two levels, so it runs every kernel of the V-cycle
    wn = 6 if cfg.quick else 14
    warm = sc.cube_inputs(wn)
    warm_full = sc.cube_inputs(wn, integration="full", parosol=True)
    for n in sizes:
        _log(f"cube {n}^3")
        inputs = sc.cube_inputs(n)
        entry: dict = {"N": n}
        mem = cfg.memory and (not cfg.quick or n == sizes[0])
        entry["gmg"] = _gmg_rows(cfg, f"cube_{n}", inputs, build=f"{CASES}:cube_inputs",
                                 build_kwargs={"n": n}, warm_inputs=warm,
                                 warm_build_kwargs={"n": wn}, element=sc.ELEMENT["sri"],
                                 memory=mem)
        op = _mech.discretise(_mech.make_problem(inputs))[0]
        entry["matvec"] = bench_matvec(op, cfg)
        del op
        if n <= pyamg_max:
            entry["pyamg"] = bench_pyamg(cfg, f"cube_{n}", inputs, build=f"{CASES}:cube_inputs",
                                         build_kwargs={"n": n}, warm_inputs=warm,
                                         memory=pyamg_memory and cfg.memory)
            name, g = _first_supported(entry["gmg"])
            if name is not None:
                entry["pyamg"]["ratio_pyamg_over_gmg_" + name] = ratio(
                    _median(entry["pyamg"]), _median(g),
                    num_converged=_converged(entry["pyamg"]), den_converged=_converged(g),
                    what="pyamg total / voxlung GMG total")
        else:
            entry["pyamg"] = {"available": None, "reason": f"not run above {pyamg_max}^3"}
        if n <= parosol_max:
            _log(f"cube {n}^3: ParOSol")
            entry["parosol"] = bench_parosol(
                cfg, f"cube_{n}", sc.cube_inputs(n, integration="full", parosol=True),
                warm_inputs=warm_full, vox_build=f"{CASES}:cube_inputs",
                vox_build_kwargs={"n": n, "integration": "full", "parosol": True},
                vox_warm_build_kwargs={"n": wn, "integration": "full", "parosol": True},
                memory=cfg.memory and not cfg.quick)
        else:
            entry["parosol"] = {"available": None, "reason": f"not run above {parosol_max}^3"}
        out.append(entry)
    rows = []
    for e in out:
        for name, r in e["gmg"].items():
            if r.get("supported"):
                rows.append({"N": e["N"], "variant": name, "dofs": r["dofs"],
                             "it": r["convergence"]["iterations"],
                             "median_s": r["timing"]["median_s"],
                             "B/DOF": (r.get("memory") or {}).get("bytes_per_dof"),
                             "x ParOSol": ((e["parosol"].get("voxlung") or {}).get(name, {})
                                           .get("ratio_vs_parosol_own_time", {}).get("value"))})
    print_table(rows, ["N", "variant", "dofs", "it", "median_s", "B/DOF", "x ParOSol"])
    return out


def section_lungs(cfg: _Config, case: str, npz: Path, *, warm_npz: Path,
                  memory: bool | None = None) -> dict:
    inputs = sc.npz_inputs(str(npz))
    warm = sc.npz_inputs(str(warm_npz))
    return {"element": sc.ELEMENT[inputs.get("integration", "sri")],
            "gmg": _gmg_rows(cfg, case, inputs, build=f"{CASES}:npz_inputs",
                             build_kwargs={"path": str(npz)}, warm_inputs=warm,
                             warm_build_kwargs={"path": str(warm_npz)},
                             element=sc.ELEMENT[inputs.get("integration", "sri")],
                             memory=memory)}


def section_popi_full(cfg: _Config, npz: Path, *, warm_npz: Path) -> dict:
    """Full-resolution POPI: one run per variant in a fresh memory child (see the module
    docstring); the 2 mm comparison is made in :func:`compute_targets`."""
    out: dict = {"case": "popi_full_hu", "variants": {}}
    for name, opts in cfg.variants.items():
        _log(f"POPI full resolution [{name}]")
        m = child_peak_rss(f"{CASES}:npz_inputs", {"path": str(npz)}, f"{CASES}:gmg_case",
                           run_kwargs={"mg_options": opts, "rtol": cfg.rtol},
                           warm_build_kwargs={"path": str(warm_npz)}, timeout_s=7200)
        out["variants"][name] = {"mg_options": opts, "memory": m,
                                 "convergence": m.get("convergence"), "dofs": m.get("dofs"),
                                 "wall_s_one_run": m.get("child_wall_s")}
        _log(f"POPI full [{name}]: {m.get('dofs')} DOF, "
             f"{(m.get('convergence') or {}).get('iterations')} it, peak RSS "
             f"{m.get('peak_rss_MB', float('nan')):.0f} MB ({m.get('error', 'ok')})")
    return out


def section_repeated(cfg: _Config, case: str, inputs: dict, density, *,
                     warm_inputs: dict, seed: int = 1) -> dict:
    """Cold / adjoint / second load pattern / E changed ±30 %, per supported variant."""
    rng = np.random.default_rng(seed)
    E2 = inputs["E"] * (1.0 + rng.uniform(-0.3, 0.3, inputs["E"].shape))
    grav = {"pleural_pressure": 0.0, "density": density, "gravity": sc.SUPINE_GRAVITY}
    wr = np.random.default_rng(seed)
    wE2 = warm_inputs["E"] * (1.0 + wr.uniform(-0.3, 0.3, warm_inputs["E"].shape))
    wgrav = {"pleural_pressure": 0.0, "density": np.where(warm_inputs["mask"], 300.0, 0.0),
             "gravity": sc.SUPINE_GRAVITY}
    out = {"case": case, "E_change": "E x (1 + U(-0.3, 0.3)) per voxel, seed 1",
           "adjoint_rhs": "g = u (gradient of 0.5 |u|^2), forward preconditioner reused",
           "second_pattern": "gravity (density from HU, supine g) on the forward "
                             "preconditioner", "variants": {}}
    for name, opts in cfg.variants.items():
        if name in cfg.unsupported:
            out["variants"][name] = {"supported": False, "reason": cfg.unsupported[name]}
            continue
        try:
            t = measure(lambda o=opts: sc.sequence_case(inputs, E2=E2, gravity_inputs=grav,
                                                        mg_options=o, rtol=cfg.rtol),
                        repeat=cfg.repeat, warmup=1,
                        warmup_fn=lambda o=opts: sc.sequence_case(
                            warm_inputs, E2=wE2, gravity_inputs=wgrav, mg_options=o,
                            rtol=cfg.rtol))
        except _mech.Unsupported as exc:
            cfg.unsupported[name] = str(exc)
            out["variants"][name] = {"supported": False, "reason": str(exc)}
            continue
        ph = t.phase_medians()
        subs = {k: convergence([{"convergence": r["sub_convergence"][k]} for r in t.results])
                for k in ("cold", "adjoint", "pattern2", "second", "second_lazy")}
        ok = {k: v["converged"] for k, v in subs.items()}
        row = {"supported": True, "dofs": t.result["dofs"], "timing": t.as_dict(),
               "convergence": subs, "preconditioner_refresh": t.result["preconditioner_refresh"],
               "second_over_first": ratio(ph["second_s"], ph["cold_s"],
                                          num_converged=ok["second"], den_converged=ok["cold"],
                                          what="solve after E change (total) / cold solve"),
               "second_lazy_over_first": ratio(
                   ph["second_lazy_s"], ph["cold_s"], num_converged=ok["second_lazy"],
                   den_converged=ok["cold"],
                   what="solve after E change, preconditioner kept (refresh='lazy'; "
                        "total) / cold solve"),
               "second_lazy": t.result.get("second_lazy"),
               "adjoint_over_cold": ratio(ph["adjoint_s"], ph["cold_s"],
                                          num_converged=ok["adjoint"], den_converged=ok["cold"],
                                          what="adjoint solve / cold solve"),
               "pattern2_over_cold": ratio(ph["pattern2_s"], ph["cold_s"],
                                           num_converged=ok["pattern2"],
                                           den_converged=ok["cold"],
                                           what="second load pattern (rhs + solve) / cold"),
               "two_patterns_over_one": ratio(ph["cold_s"] + ph["pattern2_s"], ph["cold_s"],
                                              num_converged=ok["pattern2"] and ok["cold"],
                                              den_converged=ok["cold"],
                                              what="pressure + gravity / pressure alone")}
        out["variants"][name] = row
        _log(f"{case} repeated [{name}]: cold {ph['cold_s']:.2f} s, adjoint "
             f"{ph['adjoint_s']:.2f} s, pattern2 {ph['pattern2_s']:.2f} s, second "
             f"{ph['second_s']:.2f} s ({row['preconditioner_refresh']}), second kept "
             f"{ph['second_lazy_s']:.2f} s ({subs['second_lazy'].get('iterations')} it)")
    # the inverse's own inner loop (default GMG): forward and adjoint solves of L-BFGS
    # evaluations, warm-started, on one lazily refreshed preconditioner, against a cold solve
    try:
        loop = sc.inverse_loop_case(inputs, E_true=E2, rtol=cfg.rtol,
                                    cold_repeat=max(cfg.repeat, 3))
        loop["what"] = ("estimate_modulus blocks stage (8 voxels per edge), 3 L-BFGS "
                        "iterations, data from E2; medians over the evaluations after the "
                        "first; cold = declare + discretise + build + solve, median of 3")
        out["inverse_loop"] = loop
        _log(f"{case} inverse loop: cold {loop['phases']['cold_s']:.2f} s, forward "
             f"{loop['phases']['forward_s']:.2f} s ({loop['forward_over_cold']:.2f}x), "
             f"adjoint {loop['phases']['adjoint_s']:.2f} s ({loop['adjoint_over_cold']:.2f}x)")
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not stop
        out["inverse_loop"] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def section_accuracy(ns, rtols, png: Path | None, cfg: _Config) -> list[dict]:
    from voxlung.mechanics import analytic as an

    rows = []
    warm = sc.problem_inputs(an.lame_shell_case(4).problem)
    for n in ns:
        case = an.lame_shell_case(n)
        inputs = sc.problem_inputs(case.problem)
        for rtol in rtols:
            t = measure(lambda i=inputs, r=rtol: sc.gmg_case(i, rtol=r), repeat=cfg.repeat,
                        warmup=1, warmup_fn=lambda r=rtol: sc.gmg_case(warm, rtol=r))
            sol = case.problem.solve(method="gmg", rtol=rtol)  # errors from one public solve
            err, umax = case.nodal_error(sol)
            rows.append({"b_over_h": n, "rtol": rtol, "dofs": t.result["dofs"],
                         "rms_rel_error": case.rms_error(sol), "max_rel_error": err / umax,
                         "time_s": t.median, "spread": t.spread,
                         "iterations": t.result["convergence"]["iterations"],
                         "element": sc.ELEMENT[case.problem.integration]})
    print_table(rows, ["b_over_h", "rtol", "dofs", "iterations", "rms_rel_error", "time_s"])
    if png is not None:
        _pareto_png(rows, png)
    return rows


def _pareto_png(rows, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6), constrained_layout=True)
    rtols = sorted({r["rtol"] for r in rows})
    for rtol in rtols:
        sel = [r for r in rows if r["rtol"] == rtol]
        ax.loglog([r["time_s"] for r in sel], [r["rms_rel_error"] for r in sel], "o-",
                  label=f"rtol {rtol:g}")
    pts = sorted((r["time_s"], r["rms_rel_error"]) for r in rows)
    front, best = [], np.inf
    for t, e in pts:
        if e < best:
            front.append((t, e))
            best = e
    ax.loglog(*zip(*front, strict=True), "k--", lw=1, label="Pareto front")
    for r in rows:
        if r["rtol"] == rtols[0]:
            ax.annotate(f"b/h={r['b_over_h']}", (r["time_s"], r["rms_rel_error"]), fontsize=7)
    ax.set_xlabel("time to solution (s)")
    ax.set_ylabel("RMS relative nodal error vs Lamé")
    ax.set_title("Lamé shell: accuracy costs time")
    ax.legend(fontsize=8)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- targets
def _rows_of(section) -> dict:
    return (section or {}).get("gmg", {}) if isinstance(section, dict) else {}


def compute_targets(results: dict) -> list[dict]:
    """Issue 8's targets from the measurements (nothing here is hard-coded but the limits)."""
    rows = []
    full_range = (32, 128)
    # --- POPI 2 mm
    popi = results.get("popi") or {}
    for ev in ("hu", "homogeneous"):
        sec = popi.get(ev) if isinstance(popi, dict) else None
        vrows = _rows_of(sec)
        if not vrows:
            for tid, lim, unit in (("popi_2mm_iterations", 15, "iterations"),
                                   ("popi_2mm_bytes_per_dof", 150, "B/DOF"),
                                   ("popi_2mm_time", 15, "s")):
                rows.append(target_row(tid, measured=None, limit=lim, unit=unit,
                                       description=f"POPI lungs 2 mm, {ev} E",
                                       reason=(popi.get("reason") if isinstance(popi, dict)
                                               else None) or "POPI not run", E=ev))
            continue
        for name, r in vrows.items():
            ctx = {"E": ev, "variant": name}
            if not r.get("supported"):
                rows.append(target_row("popi_2mm_iterations", measured=None, limit=15,
                                       unit="iterations", description="POPI lungs 2 mm",
                                       reason=r.get("reason"), **ctx))
                continue
            conv = r["convergence"]
            rows.append(target_row("popi_2mm_iterations", measured=conv["iterations"],
                                   limit=15, unit="iterations", coverage_ok=conv["converged"],
                                   reason=None if conv["converged"] else "did not converge",
                                   description="POPI lungs 2 mm, CG iterations to rtol 1e-8",
                                   **ctx))
            mem = r.get("memory") or {}
            rows.append(target_row("popi_2mm_bytes_per_dof", measured=mem.get("bytes_per_dof"),
                                   limit=150, unit="B/DOF", reason=mem.get("error"),
                                   description="POPI lungs 2 mm, child-process peak RSS growth "
                                               "over the loaded inputs per DOF", **ctx))
            rows.append(target_row("popi_2mm_time", measured=_median(r), limit=15, unit="s",
                                   coverage_ok=conv["converged"],
                                   description="POPI lungs 2 mm, median total (declare + "
                                               "discretise + setup + solve) on this machine",
                                   **ctx))
    full = results.get("popi_full") or {}
    if not full.get("variants"):
        rows.append(target_row("popi_full_resolution", measured=None, limit=2, unit="GB",
                               description="full-resolution POPI lungs solved, <= 2 GB peak, "
                                           "iterations within 20 % of 2 mm",
                               reason=full.get("reason") or "not run (--sections popi_full)"))
    for name, r in (full.get("variants") or {}).items():
        mem, conv = r.get("memory") or {}, r.get("convergence") or {}
        peak = mem.get("peak_rss_MB")
        ok = bool(conv.get("converged"))
        rows.append(target_row("popi_full_peak_rss", variant=name,
                               measured=None if peak is None else peak / 1024.0, limit=2,
                               unit="GB", coverage_ok=ok,
                               reason=mem.get("error") or (None if ok else "did not converge"),
                               description="full-resolution POPI lungs (HU E), peak RSS of the "
                                           "child process (inputs included)"))
        popi_hu = (results.get("popi") or {}).get("hu")
        two = _rows_of(popi_hu).get(name)  # the 2 mm run of the same variant
        it2 = ((two or {}).get("convergence") or {}).get("iterations")
        ratio = (conv["iterations"] / it2 if ok and it2 else None)
        rows.append(target_row("popi_full_iterations_vs_2mm", variant=name, measured=ratio,
                               limit=1.2, unit="x", coverage_ok=ok,
                               reason=None if ratio is not None else
                               "needs the converged 2 mm run of the same variant (popi section)",
                               description="CG iterations full resolution / 2 mm, same "
                                           "variant, HU E"))
    # --- repeated solves
    rep = results.get("repeated_solves") or {}
    variants = (rep.get("variants") or {}) if isinstance(rep, dict) else {}
    case = rep.get("case") if isinstance(rep, dict) else None
    real = case is not None and case.startswith("popi")
    for name, r in (variants.items() if variants else [(None, {})]):
        for tid, key, lim, desc in (
                ("second_solve_after_E_change", "second_over_first", 0.6,
                 "solve after a random ±30 % E change / first solve (total times), "
                 "preconditioner refreshed (update)"),
                ("second_solve_after_E_change_lazy", "second_lazy_over_first", 0.6,
                 "the same with the preconditioner kept (LinearSolver.update("
                 "refresh='lazy'), refreshed only if CG needs more than max(2 n0, n0 + 10) "
                 "iterations)"),
                ("adjoint_solve", "adjoint_over_cold", 0.5, "adjoint solve / cold solve")):
            rr = (r or {}).get(key) or {}
            rows.append(target_row(tid, measured=rr.get("value"), limit=lim, unit="x",
                                   description=desc, coverage_ok=real,
                                   reason=rr.get("reason") or (
                                       None if real else f"measured on {case}, not on the "
                                       "POPI lungs") if r else "not run",
                                   variant=name, case=case))
    # --- cubes
    cubes = results.get("cubes") or []
    sizes = [e["N"] for e in cubes]
    cover = bool(sizes) and min(sizes) <= full_range[0] and max(sizes) >= full_range[1]
    why = None if cover else f"sizes {sizes} do not cover {full_range[0]}^3-{full_range[1]}^3"
    in_range = [e for e in cubes if full_range[0] <= e["N"] <= full_range[1]] or cubes
    names = list(dict.fromkeys(n for e in cubes for n in e["gmg"]))
    for name in names:
        rs = [(e["N"], e["gmg"].get(name, {})) for e in in_range]
        sup = [(n, r) for n, r in rs if r.get("supported")]
        if not sup:
            rows.append(target_row("cubes_iterations", measured=None, limit=15,
                                   unit="iterations", description="cubes", variant=name,
                                   reason=(rs[0][1].get("reason") if rs else "not run")))
            continue
        its = [r["convergence"]["iterations"] for _, r in sup]
        allconv = all(r["convergence"]["converged"] for _, r in sup)
        rows.append(target_row("cubes_iterations", measured=max(its), limit=15,
                               unit="iterations", coverage_ok=cover and allconv,
                               reason=why or (None if allconv else "a size did not converge"),
                               description="cubes: max CG iterations over the sizes "
                                           "(flatness: see per_size)",
                               per_size=dict(zip([n for n, _ in sup], its, strict=True)),
                               spread_vs_smallest=max(its) / max(min(its), 1) - 1.0,
                               variant=name))
        bpd = [(n, (r.get("memory") or {}).get("bytes_per_dof")) for n, r in sup]
        have = [b for _, b in bpd if b is not None]
        rows.append(target_row("cubes_bytes_per_dof", measured=max(have) if have else None,
                               limit=115, unit="B/DOF", coverage_ok=cover, reason=why,
                               description="cubes: max child-process RSS growth per DOF",
                               per_size=dict(bpd), variant=name))
        for key, tid in (("ratio_vs_parosol_own_time", "cubes_vs_parosol_own_time"),
                         ("ratio_vs_parosol_wall", "cubes_vs_parosol_wall")):
            vals, reasons = {}, []
            for e in in_range:
                pv = ((e.get("parosol") or {}).get("voxlung") or {}).get(name) or {}
                rec = pv.get(key) or {}
                vals[e["N"]] = rec.get("value")
                if rec.get("value") is None:
                    reasons.append(f"{e['N']}^3: " + (rec.get("reason") or (
                        e.get("parosol") or {}).get("reason") or pv.get("reason")
                        or "not measured"))
            have = [v for v in vals.values() if v is not None]
            rows.append(target_row(tid, measured=max(have) if have else None, limit=0.5,
                                   unit="x", coverage_ok=cover and not reasons,
                                   reason="; ".join(filter(None, [why] + reasons)) or None,
                                   description="cubes: worst voxlung/ParOSol time ratio over "
                                               "the sizes (" + key + ")", per_size=vals,
                                   variant=name))
    return rows


# --------------------------------------------------------------------------- driver
def _prepare_lungs(tmp: Path, cfg: _Config, popi: bool, phantom: bool) -> dict:
    """Build the real-geometry inputs once and save them for the memory children."""
    prepared: dict = {}
    # the warm-up instance of the lung-like cases: small, but with two multigrid levels
    warm = sc.two_blocks_inputs(6) if cfg.quick else sc.lung_pair_inputs(1)
    prepared["warm_npz"] = sc.save_inputs(warm, tmp / "warm_lungs.npz")
    if popi:
        try:
            path = _popi.ct_path("2mm")
        except _popi.Unavailable as exc:
            prepared["popi"] = {"reason": str(exc)}
        else:
            _log("POPI: reading and segmenting")
            inputs, hu = sc.popi_inputs(path, E="hu")
            prepared["popi_hu"] = sc.save_inputs(inputs, tmp / "popi_hu.npz")
            hom = {**inputs, "E": np.where(inputs["mask"], 1000.0, 0.0)}
            prepared["popi_homogeneous"] = sc.save_inputs(hom, tmp / "popi_homogeneous.npz")
            prepared["popi_density"] = sc.tissue_density(hu, inputs["mask"])
            slab, desc = sc.axial_slab_inputs(inputs["mask"], inputs["E"], h=2.0,
                                              nu=inputs["nu"])
            prepared["popi_slab"] = sc.save_inputs(slab, tmp / "popi_slab.npz")
            prepared["popi_slab_desc"] = desc
            prepared["popi_grid"] = inputs["grid"].as_dict()
    if phantom:
        from voxlung.cli.demo import demo_model, demo_scene
        from voxlung.pipeline.cycle import scene_problems

        _log("phantom: building the demo scene")
        scene = demo_scene("quick")
        prob = scene_problems(scene, demo_model(scene))["pressure"]
        prepared["phantom"] = sc.save_inputs(sc.problem_inputs(prob), tmp / "phantom.npz")
    return prepared


def _popi_full(tmp: Path, cfg: _Config, warm_npz: Path, wanted: bool) -> dict:
    if not wanted:
        return {"reason": "skipped (quick mode or --no-popi)"}
    try:
        path = _popi.ct_path("full")
    except _popi.Unavailable as exc:
        return {"reason": str(exc)}
    _log("POPI full resolution: reading and segmenting")
    inputs, _ = sc.popi_inputs(path, E="hu")
    npz = sc.save_inputs(inputs, tmp / "popi_full_hu.npz")
    del inputs
    return section_popi_full(cfg, npz, warm_npz=warm_npz)


def run_benchmark(json_path=None, *, quick: bool = False, sizes=None, pyamg_max: int = 64,
                  parosol_max: int = 128, repeat: int = 3, popi: bool = True,
                  phantom: bool = True, popi_parosol: bool = True,
                  variants: dict | None = None, memory: bool = True,
                  sections=None, png=None, rtol: float = 1e-8, parosol_ranks: int = 2) -> dict:
    """Run the sections; write the JSON and the markdown beside it (``quick``: a smoke test,
    well under a minute).

    Parameters
    ----------
    json_path : path, optional
        Output JSON; its markdown table (``.md``) and the Pareto PNG go next to it.
        Nothing else is written outside a temporary folder.
    quick : bool
        Tiny sizes, no real data, no ParOSol above 8³, one memory child, one numba
        thread (a smoke test of every code path, not a measurement).
    variants : dict name -> mg_options, optional
        GMG variants (default :data:`DEFAULT_VARIANTS`).
    sections : iterable of str, optional
        Subset of ``cubes, popi, phantom, two_blocks, repeated_solves, accuracy``.
    """
    if quick:
        # a smoke test: one numba thread keeps it well under a minute even on a loaded
        # 2-core machine, where a 2-thread team can be many times slower (issue 8 item 4)
        import numba

        threads = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            return _run_benchmark(json_path, quick=True, sizes=sizes, pyamg_max=pyamg_max,
                                  parosol_max=parosol_max, repeat=repeat, popi=popi,
                                  phantom=phantom, popi_parosol=popi_parosol,
                                  variants=variants, memory=memory, sections=sections,
                                  png=png, rtol=rtol, parosol_ranks=parosol_ranks)
        finally:
            numba.set_num_threads(threads)
    return _run_benchmark(json_path, quick=False, sizes=sizes, pyamg_max=pyamg_max,
                          parosol_max=parosol_max, repeat=repeat, popi=popi, phantom=phantom,
                          popi_parosol=popi_parosol, variants=variants, memory=memory,
                          sections=sections, png=png, rtol=rtol, parosol_ranks=parosol_ranks)


def _run_benchmark(json_path, *, quick, sizes, pyamg_max, parosol_max, repeat, popi, phantom,
                   popi_parosol, variants, memory, sections, png, rtol, parosol_ranks) -> dict:
    import numba

    t_start = time.perf_counter()
    variants = dict(DEFAULT_VARIANTS if variants is None else variants)
    all_sections = ("cubes", "popi", "phantom", "two_blocks", "repeated_solves", "accuracy")
    sections = set(all_sections if sections is None else sections)  # + "popi_full" on request
    if quick:
        sizes = sizes or [8, 14]  # 14^3 has two multigrid levels
        pyamg_max, parosol_max = min(pyamg_max, 14), min(parosol_max, 8)
        popi = phantom = False
    sizes = sizes or [32, 48, 64, 96, 128]
    if png is None and json_path is not None:
        png = Path(json_path).with_suffix(".pareto.png")
    results: dict = {"mode": "quick" if quick else "full", "rtol": rtol,
                     "numba_threads": numba.get_num_threads(),
                     "variants": variants,
                     "timing_method": "median of >= 3 repeats after untimed warm-up (a smaller "
                                      "instance of the same case), never under tracemalloc",
                     "voxlung_timed": "from loaded inputs: declare the problem, discretise, "
                                      "build the preconditioner, solve (fresh problem per "
                                      "repeat)"}
    with tempfile.TemporaryDirectory(prefix="voxlung_bench_solver_") as tmpd:
        tmp = Path(tmpd)
        cfg = _Config(variants=variants, repeat=repeat, rtol=rtol, memory=memory, tmp=tmp,
                      quick=quick, parosol_ranks=parosol_ranks)
        if memory:
            results["memory_method_check"] = memory_method_check(32.0)
        prepared = _prepare_lungs(tmp, cfg, popi and ("popi" in sections
                                                       or "repeated_solves" in sections),
                                  phantom and "phantom" in sections)
        warm_npz = prepared["warm_npz"]
        if "popi_full" in sections:
            results["popi_full"] = _popi_full(tmp, cfg, warm_npz, popi and not quick)
        if "cubes" in sections:
            results["cubes"] = section_cubes(sizes, cfg, pyamg_max=pyamg_max,
                                             parosol_max=parosol_max,
                                             pyamg_memory=not quick)
        if "two_blocks" in sections:
            n = 6 if quick else 16
            npz = sc.save_inputs(sc.two_blocks_inputs(n), tmp / "two_blocks.npz")
            results["two_blocks"] = {"n": n, **section_lungs(cfg, f"two_blocks_{n}", npz,
                                                             warm_npz=warm_npz,
                                                             memory=cfg.memory and not quick)}
        if "popi" in sections:
            if "popi_hu" not in prepared:
                results["popi"] = {"reason": prepared.get("popi", {}).get("reason")
                                   or ("skipped in quick mode" if quick else "not requested")}
            else:
                results["popi"] = {"grid": prepared["popi_grid"],
                                   "E_models": {"hu": sc.hu_modulus.__doc__.split("\n")[0],
                                                "homogeneous": "1 kPa"}}
                for ev in ("hu", "homogeneous"):
                    _log(f"POPI {ev} E")
                    results["popi"][ev] = section_lungs(cfg, f"popi_2mm_{ev}",
                                                        prepared[f"popi_{ev}"],
                                                        warm_npz=warm_npz)
            if "popi_hu" in prepared and not popi_parosol:
                results["popi_parosol"] = {"reason": "not requested (--no-popi-parosol)"}
            elif "popi_hu" in prepared:
                _log("POPI: ParOSol axial test on the lung voxels")
                slab = sc.npz_inputs(str(prepared["popi_slab"]))
                results["popi_parosol"] = {
                    "problem": prepared["popi_slab_desc"],
                    **bench_parosol(cfg, "popi_axial", slab,
                                    warm_inputs=sc.cube_inputs(6, integration="full",
                                                               parosol=True),
                                    vox_build=f"{CASES}:npz_inputs",
                                    vox_build_kwargs={"path": str(prepared["popi_slab"])},
                                    vox_warm_build_kwargs={"path": str(warm_npz)},
                                    memory=cfg.memory)}
        if "phantom" in sections:
            if "phantom" in prepared:
                results["phantom"] = section_lungs(cfg, "phantom_quick", prepared["phantom"],
                                                   warm_npz=warm_npz)
            else:
                results["phantom"] = {"reason": "skipped in quick mode" if quick
                                      else "not requested"}
        if "repeated_solves" in sections:
            warm = sc.npz_inputs(str(warm_npz))
            if "popi_hu" in prepared:
                inputs = sc.npz_inputs(str(prepared["popi_hu"]))
                results["repeated_solves"] = section_repeated(
                    cfg, "popi_2mm_hu", inputs, prepared["popi_density"], warm_inputs=warm)
            else:  # no real data: a small lung-like stand-in (labelled as such)
                inputs, name = ((sc.two_blocks_inputs(6), "two_blocks_6") if quick else
                                (sc.lung_pair_inputs(3), "lung_pair_x3"))
                dens = np.where(inputs["mask"], 300.0, 0.0)
                results["repeated_solves"] = section_repeated(cfg, name, inputs, dens,
                                                              warm_inputs=warm)
        if "accuracy" in sections:
            ns, rtols = ([6, 8], [1e-4, 1e-8]) if quick else ([8, 12, 16, 24, 32],
                                                                [1e-4, 1e-6, 1e-8, 1e-10])
            results["accuracy"] = section_accuracy(ns, rtols, Path(png) if png else None, cfg)
    results["unsupported_variants"] = cfg.unsupported
    results["targets"] = compute_targets(results)
    results["wall_s"] = time.perf_counter() - t_start
    return publish(json_path, "solver", results, quick=quick, description=DESCRIPTION,
                   tables=TABLES)


def _parse_variant(text: str) -> tuple[str, dict]:
    name, _, js = text.partition("=")
    try:
        opts = json.loads(js) if js else {}
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--variant {text!r}: options must be JSON ({exc})") from None
    if not isinstance(opts, dict):
        raise SystemExit(f"--variant {text!r}: options must be a JSON object")
    return name, opts


def _arguments(ap) -> None:
    ap.add_argument("--sizes", type=int, nargs="*", help="cube edges (default 32 … 128)")
    ap.add_argument("--pyamg-max", type=int, default=64, help="largest cube for pyamg")
    ap.add_argument("--parosol-max", type=int, default=128, help="largest cube for ParOSol")
    ap.add_argument("--parosol-ranks", type=int, default=2, help="ParOSol's MPI ranks")
    ap.add_argument("--repeat", type=int, default=3, help="timed repeats (>= 3)")
    ap.add_argument("--rtol", type=float, default=1e-8, help="CG tolerance of every solver")
    ap.add_argument("--no-popi", dest="popi", action="store_false",
                    help="skip the POPI lungs")
    ap.add_argument("--no-phantom", dest="phantom", action="store_false",
                    help="skip the phantom's lungs")
    ap.add_argument("--no-popi-parosol", dest="popi_parosol", action="store_false",
                    help="skip ParOSol's axial test on the POPI lungs (minutes per run)")
    ap.add_argument("--no-memory", dest="memory", action="store_false",
                    help="skip the memory children")
    ap.add_argument("--sections", nargs="*", help="subset of sections to run")
    ap.add_argument("--variant", dest="variants", action="append", type=_parse_variant,
                    metavar="NAME=JSON",
                    help='GMG variant, e.g. topology=\'{"coarsening": "topology"}\' '
                         "(repeatable; default: default, box, topology and compact)")


def _variant_columns(title: str, rows: str) -> dict:
    return table(title, rows, [("DOF", "dofs"), ("iterations", "convergence.iterations"),
                               ("converged", "convergence.converged"),
                               ("median_s", "timing.median_s"), ("spread", "timing.spread"),
                               ("B/DOF", "memory.bytes_per_dof"), "reason"], key="variant")


#: the tables of the markdown page (:func:`benchmarks._runner.table`), for the default
#: variants (a variant named otherwise shows in the JSON)
TABLES = [
    table("Cubes: voxlung GMG variants, pyamg and the naive kernel", "cubes",
          ["N", ("DOF", "gmg.default.dofs"),
           ("default it", "gmg.default.convergence.iterations"),
           ("default s", "gmg.default.timing.median_s"), ("box s", "gmg.box.timing.median_s"),
           ("topology s", "gmg.topology.timing.median_s"),
           ("compact s", "gmg.compact.timing.median_s"),
           ("compact B/DOF", "gmg.compact.memory.bytes_per_dof"),
           ("pyamg s", "pyamg.timing.median_s"),
           ("naive / fast matvec", "matvec.speedup_vs_naive.value")]),
    _variant_columns("Two blocks joined by one voxel", "two_blocks.gmg"),
    _variant_columns("Phantom lungs", "phantom.gmg"),
    _variant_columns("POPI lungs at 2 mm, E from HU", "popi.hu.gmg"),
    _variant_columns("POPI lungs at 2 mm, homogeneous E", "popi.homogeneous.gmg"),
    table("Repeated solves (ratios to a cold solve)", "repeated_solves.variants",
          [("after E change", "second_over_first.value"),
           ("after E change, preconditioner kept", "second_lazy_over_first.value"),
           ("adjoint", "adjoint_over_cold.value"),
           ("second load pattern", "pattern2_over_cold.value"), "reason"], key="variant"),
    values("The inverse's inner loop (ratios to a cold solve)", [
        ("evaluations", "repeated_solves.inverse_loop.evaluations"),
        ("forward solve", "repeated_solves.inverse_loop.forward_over_cold"),
        ("adjoint solve", "repeated_solves.inverse_loop.adjoint_over_cold"),
        ("error", "repeated_solves.inverse_loop.error")]),
    table("Accuracy costs time: Lamé shell", "accuracy",
          ["b_over_h", "rtol", "dofs", "iterations", "rms_rel_error", "max_rel_error",
           "time_s"]),
    table("Targets (issue 8)", "targets", ["id", "variant", "E", "measured", "target", "met",
                                           "reason"]),
]
DESCRIPTION = __doc__.splitlines()[0]


def main(argv=None) -> int:
    return bench_main("solver", run_benchmark, argv, description=__doc__,
                      quick_help="tiny sizes (a smoke test)", arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
