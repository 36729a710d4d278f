"""Static-solver benchmark: speed, memory and accuracy-vs-time of the mechanics core.

Sections (all measured in this one process, side by side):

``cubes``
    ``random_modulus_cube(N)`` (log-uniform E in [0.2, 80] kPa, seeded, ν 0.35,
    clamped bottom, axial compression of the top, rtol 1e-8) for each N: DOF,
    active voxels, setup s, solve s, CG iterations, matvec s and M elements/s,
    peak traced memory and bytes/DOF; next to it the naive node-gather kernel
    (``benchmarks/naive_hex8.py``), pyamg smoothed aggregation on the assembled
    BSR matrix (up to ``--pyamg-max``), and ParOSol through ``parosol-py`` with
    2 MPI ranks on the same E field (up to ``--parosol-max``; full integration
    on both sides, as ParOSol integrates fully).
``popi``
    The POPI lungs at 2 mm (skipped when the sample CT is absent).
``coarse_operator``
    Galerkin vs rediscretised level-1 operator on hard cases.
``accuracy``
    Lamé shell at several voxel sizes × tolerances: RMS error vs time table and a
    Pareto PNG.

Run: ``python benchmarks/bench_solver.py --json bench-results/solver.json`` (or
``voxlung bench solver --json FILE``). For BLAS-heavy peers the command may unset
OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE together for itself; this script never does.
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._runner import measure, peak_rss_mb, print_table, write_json  # noqa: E402
from benchmarks.naive_hex8 import naive_apply  # noqa: E402
from voxlung.mechanics import analytic as an  # noqa: E402
from voxlung.mechanics.cases import ct_lung_problem, random_modulus_cube  # noqa: E402
from voxlung.mechanics.solvers import solve_operator  # noqa: E402


def _traced(fn):
    """Run ``fn()`` and return (result, peak traced numpy/Python bytes during it)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak


def bench_matvec(op, repeat: int = 5) -> dict:
    x = np.random.default_rng(0).standard_normal(op.shape) * op.free
    y = np.empty(op.shape)
    fast = measure(lambda: op.apply_masked(x, y), repeat=repeat, warmup=2, min_time=0.05)
    naive = measure(lambda: naive_apply(x, op.E, op.free, op.K_ref, y), repeat=repeat,
                    warmup=1, min_time=0.05)
    n_el = op.n_active_voxels
    return {"matvec_s": fast.median, "matvec_spread": fast.spread,
            "matvec_Melem_per_s": n_el / fast.median / 1e6,
            "naive_matvec_s": naive.median, "naive_spread": naive.spread,
            "speedup_vs_naive": naive.median / fast.median}


def bench_gmg(problem, *, rtol=1e-8, repeat=3, mg_options=None) -> dict:
    problem._system = None
    t0 = time.perf_counter()
    (sysinfo, peak) = _traced(lambda: _build_and_solve(problem, rtol, mg_options))
    first_total = time.perf_counter() - t0
    op, b, info = sysinfo
    times, setups, iters = [info.solve_s], [info.setup_s], [info.iterations]
    for _ in range(max(0, repeat - 1)):
        _, info2 = solve_operator(op, b, method="gmg", rtol=rtol, mg_options=mg_options)
        times.append(info2.solve_s)
        setups.append(info2.setup_s)
        iters.append(info2.iterations)
    return {"dofs": op.n_free, "active_voxels": op.n_active_voxels,
            "setup_s": float(np.median(setups)), "solve_s": float(np.median(times)),
            "total_s": float(np.median(setups) + np.median(times)),
            "iterations": int(np.median(iters)),
            "convergence_factor": info.convergence_factor,
            "levels": len(info.levels), "first_call_total_s": first_total,
            "peak_traced_MB": peak / 2**20, "bytes_per_dof": peak / op.n_free,
            "solves": len(times), "spread": float((max(times) - min(times)) / np.median(times))}


def _build_and_solve(problem, rtol, mg_options):
    op, b, _ = problem.system()
    _, info = solve_operator(op, b, method="gmg", rtol=rtol, mg_options=mg_options)
    return op, b, info


def bench_pyamg(problem, *, rtol=1e-8) -> dict:
    op, b, _ = problem.system()
    t0 = time.perf_counter()
    (res, peak) = _traced(lambda: solve_operator(op, b, method="amg", rtol=rtol,
                                                 maxiter=500, raise_on_failure=False))
    _, info = res
    return {"pyamg_setup_s": info.setup_s, "pyamg_solve_s": info.solve_s,
            "pyamg_total_s": time.perf_counter() - t0, "pyamg_iterations": info.iterations,
            "pyamg_converged": info.converged, "pyamg_peak_traced_MB": peak / 2**20,
            "pyamg_bytes_per_dof": peak / op.n_free}


def bench_parosol(n: int, *, rtol=1e-8, ranks=2) -> dict:
    from benchmarks import _parosol

    if not _parosol.available():
        return {"parosol": "not installed (pip install parosol-py, the bench extra)"}
    prob = random_modulus_cube(n)
    E = prob.E.astype(np.float32).astype(np.float64)  # ParOSol stores float32
    res = _parosol.run_parosol(E, (1.0, 1.0, 1.0), nu=prob.nu, tol=rtol, ranks=ranks)
    full = random_modulus_cube(n)
    full.E = E
    full.integration = "full"
    vox = bench_gmg(full, rtol=rtol, repeat=1)
    out = {"parosol_wall_s": res.get("wall_s"), "parosol_solve_s": res.get("solve_s"),
           "parosol_setup_s": res.get("setup_s"), "parosol_iterations": res.get("iterations"),
           "parosol_ranks": ranks, "voxlung_full_total_s": vox["total_s"],
           "voxlung_full_iterations": vox["iterations"]}
    if res.get("displacement") is not None:
        ufull = full.solve(method="gmg", rtol=1e-10).nodal_displacement
        d = res["displacement"]
        if d.shape == ufull.shape:
            out["max_rel_difference"] = float(np.abs(d - ufull).max() / np.abs(ufull).max())
    inner = (res.get("solve_s") or 0.0) + (res.get("setup_s") or 0.0)
    out["time_ratio_voxlung_over_parosol_wall"] = vox["total_s"] / max(res.get("wall_s") or
                                                                       1e-9, 1e-9)
    if inner > 0:
        out["time_ratio_voxlung_over_parosol_solver"] = vox["total_s"] / inner
    return out


def section_cubes(sizes, *, pyamg_max, parosol_max, repeat) -> list[dict]:
    rows = []
    for n in sizes:
        prob = random_modulus_cube(n)
        row = {"N": n}
        row.update(bench_gmg(prob, repeat=repeat))
        row.update(bench_matvec(prob.system()[0]))
        if n <= pyamg_max:
            row.update(bench_pyamg(prob))
            row["pyamg_over_gmg_time"] = row["pyamg_total_s"] / row["total_s"]
        if n <= parosol_max:
            try:
                row.update(bench_parosol(n))
            except Exception as exc:  # a peer tool failing must not hide our figures
                row["parosol"] = f"failed: {type(exc).__name__}: {exc}"[:300]
        row["peak_rss_MB"] = peak_rss_mb()
        rows.append(row)
        print_table([row], ["N", "dofs", "iterations", "setup_s", "solve_s", "matvec_s",
                            "matvec_Melem_per_s", "speedup_vs_naive", "bytes_per_dof"])
        sys.stdout.flush()
    return rows


def section_popi(repeat: int) -> dict | None:
    from voxlung.datasets import popi_ct

    path = popi_ct("2mm")
    if path is None:
        return None
    prob, grid = ct_lung_problem(path)
    out = {"grid": grid.as_dict()}
    out.update(bench_gmg(prob, repeat=repeat))
    out.update(bench_matvec(prob.system()[0], repeat=3))
    return out


def section_coarse_operator() -> list[dict]:
    rng = np.random.default_rng(0)
    blocks = rng.random((8, 8, 8)) < 0.3
    E_inc = np.where(np.kron(blocks, np.ones((4, 4, 4), bool)), 1e4 * 200.0, 200.0)
    inc = random_modulus_cube(32)
    inc.E = E_inc
    cases = {"random_cube_32": random_modulus_cube(32), "inclusions_1e4_32": inc}
    try:
        from voxlung.demo import demo_scene

        cases["phantom_lungs_quick"] = demo_scene().problem
    except Exception as exc:  # pragma: no cover
        print("phantom case skipped:", exc)
    rows = []
    for name, prob in cases.items():
        for coarse in ("rediscretise", "galerkin"):
            r = bench_gmg(prob, repeat=2, mg_options={"coarse": coarse})
            rows.append({"case": name, "coarse": coarse, "iterations": r["iterations"],
                         "setup_s": r["setup_s"], "solve_s": r["solve_s"]})
    print_table(rows, ["case", "coarse", "iterations", "setup_s", "solve_s"])
    return rows


def section_accuracy(ns, rtols, png: Path | None) -> list[dict]:
    rows = []
    for n in ns:
        case = an.lame_shell_case(n)
        op, b, _ = case.problem.system()
        for rtol in rtols:
            t = measure(lambda c=case, r=rtol: c.solve(method="gmg", rtol=r), repeat=3,
                        warmup=1)
            sol = t.result
            err, umax = case.nodal_error(sol)
            rows.append({"b_over_h": n, "rtol": rtol, "dofs": op.n_free,
                         "rms_rel_error": case.rms_error(sol), "max_rel_error": err / umax,
                         "time_s": t.median, "iterations": sol.info.iterations})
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


def run_benchmark(json_path=None, *, quick: bool = False, sizes=None, pyamg_max: int = 64,
                  parosol_max: int = 64, repeat: int = 3, popi: bool = True,
                  png=None) -> dict:
    """Run all sections and write JSON; ``quick`` uses small sizes (for smoke tests)."""
    if sizes is None:
        sizes = [16, 24] if quick else [32, 48, 64, 96, 128]
    if quick:
        pyamg_max, parosol_max, repeat = min(pyamg_max, 16), min(parosol_max, 16), 1
    if png is None and json_path is not None:
        png = Path(json_path).with_suffix(".pareto.png")
    results = {"cubes": section_cubes(sizes, pyamg_max=pyamg_max, parosol_max=parosol_max,
                                      repeat=repeat)}
    it = [r["iterations"] for r in results["cubes"]]
    results["iterations_spread_vs_smallest"] = float(max(it) / min(it) - 1.0)
    results["popi"] = section_popi(repeat) if popi and not quick else None
    results["coarse_operator"] = [] if quick else section_coarse_operator()
    ns, rtols = ([6, 8], [1e-4, 1e-8]) if quick else ([8, 12, 16, 24, 32],
                                                        [1e-4, 1e-6, 1e-8, 1e-10])
    results["accuracy"] = section_accuracy(ns, rtols, Path(png) if png else None)
    return write_json(json_path, "solver", results)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="bench-results/solver.json")
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    ap.add_argument("--sizes", type=int, nargs="*")
    ap.add_argument("--pyamg-max", type=int, default=64)
    ap.add_argument("--parosol-max", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-popi", action="store_true")
    a = ap.parse_args(argv)
    run_benchmark(a.json, quick=a.quick, sizes=a.sizes, pyamg_max=a.pyamg_max,
                  parosol_max=a.parosol_max, repeat=a.repeat, popi=not a.no_popi)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
