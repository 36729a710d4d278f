"""Inverse Young's modulus benchmark: accuracy costs time, and the quick-phantom target.

Two parts, in one process:

* ``sweep``: on :func:`voxlung.cases.inverse.make_inverse_case` ("gradient-nodule": log-linear
  4 kPa → 0.5 kPa with a 5× nodule, data from a 2× finer lattice), the parameter grid (regions
  only → + blocks of k voxels → + voxels) and the L-BFGS iterations per stage against the
  median relative E error and the time (median of ≥ 3 repeats after a warm-up).
* ``phantom`` (full mode): E* on the quick phantom (2.5 mm, E ~10 Pa at the apex to ~4 kPa at
  the base, a 20× tumour) from its mechanical truth (:func:`mechanical_motion`, ``refine=2``:
  a solve on 1.25 mm voxels, minutes) block-averaged onto the inverse's lattice (10 mm and
  5 mm); median relative error overall, by SI third (base / middle / apex), per lung, in the
  anchored hilum and the tumour, against the truth on the inverse's lattice and on the 2.5 mm
  phantom grid; with 1 and 2 numba threads. Target (issue 10): median error ≤ 10 % in ≤ 60 s
  on 2 cores. One timed run per setting (each is tens of seconds): ``repeats: 1``.

    python benchmarks/bench_inverse.py --json inverse.json            # minutes
    python benchmarks/bench_inverse.py --json inverse.json --quick    # ≤ 1 min smoke run
    python benchmarks/bench_inverse.py --json inverse.json --truth-cache truth.npz
    python benchmarks/bench_inverse.py --json kin.json --only-kinematics   # linear vs SVK

* ``kinematics`` (``--only-kinematics``): linear vs large-deformation (St Venant–Kirchhoff)
  inverse on data from a nonlinear forward solve on the 2× finer lattice, against L-BFGS
  iterations (:func:`kinematics_part`).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import measure, peak_rss_mb, publish, table, target_row  # noqa: E402

from voxlung.cases.inverse import make_inverse_case  # noqa: E402
from voxlung.inverse import (  # noqa: E402
    estimate_modulus,
    prolong_modulus,
    relative_weight,
)

ERROR_LIMIT = 0.10
TIME_LIMIT_S = 60.0


# --------------------------------------------------------------------------- sweep
def _sweep_configs(quick: bool) -> list[dict]:
    grids = [{"name": "regions", "stages": ("regions",), "block": 4},
             {"name": "regions+blocks8", "stages": ("regions", "blocks"), "block": 8},
             {"name": "regions+blocks4", "stages": ("regions", "blocks"), "block": 4},
             {"name": "regions+blocks2", "stages": ("regions", "blocks"), "block": 2},
             {"name": "regions+blocks4+voxels", "stages": ("regions", "blocks", "voxels"),
              "block": 4},
             {"name": "voxels only", "stages": ("voxels",), "block": 4}]
    iters = [3, 10] if quick else [5, 10, 20, 40]
    if quick:
        grids = [g for g in grids if g["name"] in ("regions", "regions+blocks4",
                                                   "regions+blocks4+voxels")]
    return [{**g, "maxiter": m} for g in grids for m in iters]


def sweep(shape, *, quick: bool, repeat: int = 3) -> dict:
    """Median E error and time per parameter grid × L-BFGS iterations."""
    case = make_inverse_case("gradient-nodule", shape=shape)
    rows = []
    for cfg in _sweep_configs(quick):
        def run(cfg=cfg):
            return estimate_modulus(case.problem, case.u_target, weight=case.weight,
                                    regions=case.regions, stages=cfg["stages"],
                                    block=cfg["block"], maxiter=cfg["maxiter"])
        timing = measure(run, repeat=repeat, warmup=1 if not rows else 0)
        est = timing.result
        err = case.relative_error(est.E)
        rows.append({"grid": cfg["name"], "maxiter": cfg["maxiter"],
                     "parameters": est.parameterisation[-1]["n"],
                     "median_error": float(np.median(err)),
                     "p90_error": float(np.percentile(err, 90)),
                     "misfit_rms_mm": est.misfit_rms_mm, "solves": est.n_forward + est.n_adjoint,
                     **{f"time_{k}": v for k, v in timing.as_dict().items()}})
    return {"case": "gradient-nodule", "shape": list(shape),
            "lung_voxels": int(case.mask.sum()), "fine_lattice": case.info["fine_shape"],
            "peak_mm": case.info["peak_mm"], "rows": rows}


# --------------------------------------------------------------------------- kinematics
def kinematics_part(shape=(12, 10, 14), *, maxiters=(5, 15)) -> dict:
    """Linear vs large-deformation inverse on data from a *nonlinear* forward solve (the
    factory's ``kinematics="nonlinear"``: SVK, follower pleural pressure, 2× finer lattice):
    median E error, misfit, time and Newton/CG work per kinematics × L-BFGS iterations. One
    timed run each (tens of seconds; the first of each kind after a warm-up call)."""
    out = {"shape": list(shape), "cases": {}}
    for kind in ("two-regions", "gradient-nodule"):
        case = make_inverse_case(kind, shape=shape, kinematics="nonlinear")
        rows = []
        for kin in ("linear", "nonlinear"):
            for m in maxiters:
                kw = dict(weight=case.weight, regions=case.regions, init=500.0, maxiter=m,
                          kinematics=kin)
                if not rows or rows[-1]["kinematics"] != kin:  # warm-up (numba, caches)
                    estimate_modulus(case.problem, case.u_target, **{**kw, "maxiter": 1,
                                                                     "stages": ("regions",)})
                t0 = time.perf_counter()
                est = estimate_modulus(case.problem, case.u_target, **kw)
                dt = time.perf_counter() - t0
                err = case.relative_error(est.E)
                rows.append({"kinematics": kin, "maxiter": m, "time_s": dt,
                             "median_error": float(np.median(err)),
                             "p90_error": float(np.percentile(err, 90)),
                             "misfit_rms_mm": est.misfit_rms_mm,
                             "forward_solves": est.n_forward,
                             "newton_iterations": est.solver.get("newton_iterations"),
                             "cg_iterations": est.solver["cg_iterations"],
                             "trials_without_equilibrium":
                                 est.solver.get("forward_without_equilibrium")})
        out["cases"][kind] = {"lung_voxels": int(case.mask.sum()),
                              "peak_mm": case.info["peak_mm"],
                              "nonlinear_minus_linear_data_max_mm":
                                  case.info["nonlinear_minus_linear_max_mm"], "rows": rows}
    return out


# --------------------------------------------------------------------------- phantom
def _truth(cache: Path | None, refine: int):
    from voxlung.phantom import make_phantom, phantom_grid
    from voxlung.phantom.mechanical import MechanicalTruth, mechanical_motion, refined_grid

    if cache is not None and Path(cache).is_file():
        z = np.load(cache)
        if int(z["refine"]) == refine:
            info = {"nu": float(z["nu"]), "support_stiffness_pa_per_mm": float(z["support"]),
                    "refine": refine, "cached": str(cache)}
            g = phantom_grid("quick")
            return MechanicalTruth(z["U"], float(z["p"]), refined_grid(g, refine), info), 0.0
    ph = make_phantom("quick")
    t0 = time.perf_counter()
    from voxlung.threads import blas_threads

    with blas_threads(1):
        truth = mechanical_motion(ph.grid, ph.E, refine=refine)
    dt = time.perf_counter() - t0
    if cache is not None:
        np.savez(cache, U=truth.U, p=truth.pleural_pressure_pa, refine=refine,
                 nu=truth.info["nu"], support=truth.info["support_stiffness_pa_per_mm"])
    return truth, dt


def _error_table(case, E, phantom) -> dict:
    """Median relative error by SI third, lung, anchors, tumour (inverse lattice), and against
    the 2.5 mm phantom truth (E* repeated onto the phantom's voxels)."""
    m = case.mask
    err = np.zeros(m.shape)
    err[m] = case.relative_error(E)
    z = np.nonzero(m)[0]
    zlo, zhi = z.min(), z.max()
    zz = np.broadcast_to(np.arange(m.shape[0])[:, None, None], m.shape)
    anch = case.problem.anchors & m
    out = {"median": float(np.median(err[m])), "p75": float(np.percentile(err[m], 75)),
           "p90": float(np.percentile(err[m], 90)),
           "median_not_anchored": float(np.median(err[m & ~anch])),
           "median_anchored": float(np.median(err[anch])) if anch.any() else None}
    thirds = {}
    for name, lo, hi in (("base", 0.0, 1 / 3), ("middle", 1 / 3, 2 / 3), ("apex", 2 / 3, 1.01)):
        sel = m & (zz >= zlo + lo * (zhi - zlo)) & (zz < zlo + hi * (zhi - zlo))
        ratio = E[sel] / case.E_true[sel]
        thirds[name] = {"voxels": int(sel.sum()), "median_error": float(np.median(err[sel])),
                        "median_ratio_estimate_to_truth": float(np.median(ratio)),
                        "E_true_median_pa": float(np.median(case.E_true[sel])),
                        "displacement_median_mm": float(np.median(
                            np.linalg.norm(case.u_target[sel], axis=-1)))}
    out["si_thirds"] = thirds
    out["lungs"] = {name: float(np.median(err[m & (case.regions == lab)]))
                    for name, lab in (("left", 1), ("right", 2)) if np.any(case.regions == lab)}
    c = case.info["coarsen"]
    Ef = np.repeat(np.repeat(np.repeat(E, c, 0), c, 1), c, 2)
    mf = phantom.masks["lungs"] & (np.repeat(np.repeat(np.repeat(m, c, 0), c, 1), c, 2))
    ef = np.abs(Ef[mf] - phantom.E[mf]) / phantom.E[mf]
    out["median_vs_phantom_grid"] = float(np.median(ef))
    tum = phantom.masks["tumour"] & mf
    if tum.any():
        out["tumour_median_vs_phantom_grid"] = float(np.median(
            np.abs(Ef[tum] - phantom.E[tum]) / phantom.E[tum]))
    return out


def _run_record(label, case, est, phantom, *, time_s, threads, extra=None):
    return {"protocol": label, "coarsen": case.info["coarsen"],
            "spacing_mm": float(case.problem.grid.spacing[0]),
            "lung_voxels": case.info["coarse_voxels"], "threads": threads, "time_s": time_s,
            "repeats": 1, "misfit_rms_mm": est.misfit_rms_mm, "n_forward": est.n_forward,
            "n_adjoint": est.n_adjoint, "regularisation": est.regularisation,
            "stages": [{k: p[k] for k in ("kind", "n", "iterations", "time_s")}
                       for p in est.parameterisation],
            "error": _error_table(case, est.E, phantom),
            "load_average_1_5_15": list(os.getloadavg()), **(extra or {})}


def phantom_part(*, refine: int = 2, threads: int = 1, cache: Path | None = None,
                 fine_maxiter: int = 20, fine_rtol: float = 1e-6,
                 weights=("fraction", "relative"), full_5mm: bool = True) -> dict:
    """Three protocols on the quick phantom's mechanical truth:

    * ``10 mm``: the three stages on the phantom grid downsampled 4×;
    * ``5 mm``: the three stages on the grid downsampled 2×;
    * ``10 mm → 5 mm``: the 10 mm estimate repeated onto the 5 mm lattice starts a voxels
      stage there (``fine_maxiter`` iterations, solves to ``fine_rtol``); its time is the sum;

    each with two misfit weights: ``fraction`` (the share of each voxel inside the truth's
    lungs) and ``relative`` (that over ``max(|d|, 1 mm)``,
    :func:`voxlung.inverse.relative_weight`).
    """
    from voxlung.phantom import make_phantom

    truth, truth_s = _truth(cache, refine)
    phantom = make_phantom("quick")
    c4 = make_inverse_case("phantom", refine=refine, coarsen=4, truth=truth, phantom=phantom)
    c2 = make_inverse_case("phantom", refine=refine, coarsen=2, truth=truth, phantom=phantom)
    runs = []
    kw = {"threads": threads}
    for wname in weights:
        def w(case, wname=wname):
            return case.weight if wname == "fraction" else relative_weight(case.u_target,
                                                                           case.weight)
        extra = {"weight": wname}
        e4 = estimate_modulus(c4.problem, c4.u_target, weight=w(c4), regions=c4.regions, **kw)
        runs.append(_run_record("10 mm", c4, e4, phantom, time_s=e4.time_s, threads=threads,
                                extra=extra))
        if full_5mm:
            e2 = estimate_modulus(c2.problem, c2.u_target, weight=w(c2), regions=c2.regions,
                                  **kw)
            runs.append(_run_record("5 mm", c2, e2, phantom, time_s=e2.time_s,
                                    threads=threads, extra=extra))
        t0 = time.perf_counter()
        init = prolong_modulus(e4.E, 2, c2.mask)
        e42 = estimate_modulus(c2.problem, c2.u_target, weight=w(c2), regions=c2.regions,
                               init=init, stages=("voxels",), maxiter=fine_maxiter,
                               rtol=fine_rtol, **kw)
        t42 = e4.time_s + (time.perf_counter() - t0)
        runs.append(_run_record("10 mm -> 5 mm", c2, e42, phantom, time_s=t42, threads=threads,
                                extra={**extra, "coarse_time_s": e4.time_s,
                                       "fine_time_s": e42.time_s, "fine_maxiter": fine_maxiter,
                                       "fine_rtol": fine_rtol}))
    return {"truth_refine": refine, "truth_lattice_mm": 2.5 / refine, "truth_solve_s": truth_s,
            "pleural_pressure_pa": truth.pleural_pressure_pa, "runs": runs}


# --------------------------------------------------------------------------- driver
_KIN_COLUMNS = ["kinematics", "maxiter", "time_s", "median_error", "p90_error",
                "misfit_rms_mm", "forward_solves", "newton_iterations", "cg_iterations"]
#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Accuracy costs time: parameter grid and L-BFGS iterations (gradient-nodule case)",
          "sweep.rows", ["grid", "maxiter", "parameters", "median_error", "p90_error",
                         "misfit_rms_mm", "solves", "time_median_s"]),
    table("E* on the quick phantom", "phantom.runs",
          ["protocol", "weight", "threads", "time_s", ("median", "error.median"),
           ("base", "error.si_thirds.base.median_error"),
           ("middle", "error.si_thirds.middle.median_error"),
           ("apex", "error.si_thirds.apex.median_error"),
           ("vs_2.5mm", "error.median_vs_phantom_grid")]),
    table("Targets", "targets", ["id", "measured", "target", "met", "reason"]),
    table("Linear against large-deformation inverse: two regions",
          "kinematics.cases.two-regions.rows", _KIN_COLUMNS),
    table("Linear against large-deformation inverse: gradient and nodule",
          "kinematics.cases.gradient-nodule.rows", _KIN_COLUMNS),
]
DESCRIPTION = __doc__.splitlines()[0]
NOTE = ("loaded shared 2-core machine: times are of this run; OpenBLAS runs single-threaded "
        "inside estimate_modulus")


def run_benchmark(path=None, quick: bool = False, *, truth_cache: Path | None = None,
                  refine: int = 2, threads: int = 1, sweep_part: bool = True,
                  only_kinematics: bool = False) -> dict:
    """Run the parts; write the JSON document to ``path`` (if given, and the markdown beside
    it); return it."""
    results = {"note": NOTE}
    if only_kinematics:
        results["kinematics"] = kinematics_part()
        for kind, c in results["kinematics"]["cases"].items():
            print(f"{kind}: {c['lung_voxels']} voxels, data {c['peak_mm']:.1f} mm peak, "
                  f"{c['nonlinear_minus_linear_data_max_mm']:.2f} mm from linear")
        return publish(path, "inverse", results, quick=False, description=DESCRIPTION,
                       tables=TABLES)
    results["sweep"] = (sweep((12, 10, 14) if quick else (16, 12, 18), quick=quick)
                        if sweep_part or quick else {"rows": []})
    if quick:
        results["phantom"] = None
        rows = [target_row("inverse-phantom-median-error", measured=None, limit=ERROR_LIMIT,
                           unit="relative", description="E* on the quick phantom",
                           reason="quick mode does not run the phantom"),
                target_row("inverse-phantom-time", measured=None, limit=TIME_LIMIT_S, unit="s",
                           description="E* on the quick phantom, 2 cores",
                           reason="quick mode does not run the phantom")]
    else:
        ph = phantom_part(cache=truth_cache, refine=refine, threads=threads)
        results["phantom"] = ph
        rows = []
        for r in ph["runs"]:
            what = (f"{r['protocol']}, {r['weight']} weight ({r['lung_voxels']} lung voxels), "
                    f"data from the "
                    f"{ph['truth_lattice_mm']:g} mm mechanical truth, {r['threads']} thread(s)")
            tag = f"{r['protocol']}, {r['weight']}"
            rows.append(target_row(f"inverse-phantom-median-error [{tag}]",
                                   measured=r["error"]["median"], limit=ERROR_LIMIT,
                                   unit="relative", description="median |E* - E| / E, " + what))
            rows.append(target_row(f"inverse-phantom-time [{tag}]",
                                   measured=r["time_s"], limit=TIME_LIMIT_S, unit="s",
                                   description="estimate_modulus wall time, " + what))
    results["targets"] = rows
    results["peak_rss_mb"] = peak_rss_mb()
    return publish(path, "inverse", results, quick=quick, description=DESCRIPTION,
                   tables=TABLES)


def _arguments(ap) -> None:
    ap.add_argument("--truth-cache", type=Path, default=None,
                    help="npz file: re-use (or save) the phantom's mechanical truth")
    ap.add_argument("--refine", type=int, default=2,
                    help="sub-voxels per phantom voxel of the mechanical truth (2: 1.25 mm)")
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the estimates")
    ap.add_argument("--skip-sweep", dest="sweep_part", action="store_false",
                    help="only the phantom part")
    ap.add_argument("--only-kinematics", action="store_true",
                    help="only linear vs large-deformation inverse on nonlinear data (minutes)")


def main(argv=None) -> int:
    return bench_main("inverse", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="small sizes (≤ 1 min smoke run)", arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
