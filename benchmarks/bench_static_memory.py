"""Static-solve memory benchmark: the peak memory of one ``solve_static`` call, result included.

Issue 25 asks that a static solve on the POPI lungs at 2 mm grow the process by at most
200 bytes per free DOF *including the result it returns* (the solver alone is measured by
``bench_solver.py``'s ``popi`` section). Each case runs in a fresh child process
(:func:`_runner.child_peak_rss`): the child loads the POPI inputs (the lungs segmented from
the 2 mm CT, E from HU, apex and hilum anchored, a pleural pressure: what ``bench_solver``
solves), records its RSS, calls the public API once and reads its peak RSS (VmHWM after a
high-water-mark reset); growth / free DOFs is the figure. Cases:

``call``
    ``sol = solve_static(**inputs)``, the result held while the peak is read (what a call
    costs a caller that keeps its result).
``call_full_field``
    The same, then ``sol.displacement`` (u at voxel centres on the whole input grid,
    float64): what a user who asks for the full-grid field pays on top.
``call_export_float32``
    The same, then the full-grid field as float32 for export
    (``sol.displacement_full(dtype=np.float32)``; recorded as unsupported on a voxlung
    without it).

Each row also records the bytes of the arrays the result stores (``result_stored_MB``).

    python benchmarks/bench_static_memory.py --json bench-results/static-memory.json
    python benchmarks/bench_static_memory.py --quick      # a small phantom-free smoke test
    voxlung bench static-memory --json static-memory.json # the same

``--quick`` solves the two-ellipsoid stand-in of ``bench_solver`` instead of POPI.
Nothing is written but the ``--json`` file and its markdown page; the POPI inputs go to a
temporary folder. POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The
POPI-model, a point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import _popi  # noqa: E402
from benchmarks import _solver_cases as sc  # noqa: E402
from benchmarks._runner import child_peak_rss, mark, publish, table, target_row  # noqa: E402
from benchmarks._runner import main as bench_main  # noqa: E402

#: the issue-25 target: peak growth of the call on the POPI lungs at 2 mm, result included
LIMIT_B_PER_DOF = 200.0

CASES = ("call", "call_full_field", "call_export_float32")

_HERE = "benchmarks.bench_static_memory"


# --------------------------------------------------------------------------- child side
def build(npz: str | None = None, tiny: bool = False) -> dict:
    """The loaded inputs of a case: the saved POPI inputs (``npz``) or a tiny stand-in."""
    if tiny or npz is None:
        return sc.lung_pair_inputs(1)
    return sc.npz_inputs(npz)


def stored_bytes(sol) -> dict:
    """Bytes of the arrays a StaticSolution holds itself (its problem and system aside)."""
    out = {}
    for k, v in vars(sol).items():
        if k in ("problem", "system"):
            continue
        if isinstance(v, np.ndarray):
            out[k] = int(v.nbytes)
    return out


def run_case(inputs: dict, *, case: str = "call") -> dict:
    """One ``solve_static`` call on the loaded inputs, then what ``case`` asks of the result."""
    from voxlung.mechanics import solve_static

    sol = solve_static(**inputs)
    mark("solved")
    note = ""
    extra = None
    if case == "call_full_field":
        extra = sol.displacement
        mark("full-grid displacement")
    elif case == "call_export_float32":
        if not hasattr(sol, "displacement_full"):
            note = "unsupported: this voxlung has no StaticSolution.displacement_full"
        else:
            extra = sol.displacement_full(dtype=np.float32)
            mark("float32 export")
    info = sol.info
    stored = stored_bytes(sol)
    out = {"dofs": int(sol.system.operator.n_free),
           "active_voxels": int(sol.system.operator.n_active_voxels),
           "convergence": {"iterations": int(info.iterations), "converged": bool(info.converged),
                           "final_residual": float(info.residuals[-1]) if info.residuals
                           else None, "rtol": float(info.rtol)},
           "note": (note + "; " if note else "") + "stored arrays (MB): " + ", ".join(
               f"{k} {v / 2**20:.1f}" for k, v in stored.items())
           + (f"; extra array {extra.dtype} {extra.nbytes / 2**20:.1f} MB"
              if extra is not None else "")}
    del sol, extra
    return out


# --------------------------------------------------------------------------- parent side
def _row(case: str, build_kwargs: dict) -> dict:
    m = child_peak_rss(f"{_HERE}:build", build_kwargs, f"{_HERE}:run_case",
                       run_kwargs={"case": case}, warm_build_kwargs={"tiny": True})
    return {"case": case, **m}


def run_benchmark(json_path=None, *, quick: bool = False) -> dict:
    """Run the benchmark and return its document (``json_path``: written with its markdown
    page beside it). ``quick``: the small stand-in instead of POPI (a smoke test)."""
    results: dict = {"cases": {}}
    with tempfile.TemporaryDirectory(prefix="voxlung_bench_static_") as tmp:
        if quick:
            kwargs = {"tiny": True}
            results["input"] = "two-ellipsoid stand-in (benchmarks._solver_cases.lung_pair_inputs)"
        else:
            try:
                path = _popi.ct_path("2mm")
            except _popi.Unavailable as exc:
                results["reason"] = str(exc)
                path = None
            if path is not None:
                inputs, _ = sc.popi_inputs(path, E="hu")
                kwargs = {"npz": str(sc.save_inputs(inputs, Path(tmp) / "popi_hu.npz"))}
                results["input"] = ("POPI phase 00, 2 mm: lungs segmented from HU, E from "
                                    "HU, apex + hilum anchored, pleural pressure -100 Pa")
                del inputs
        if "reason" not in results:
            for case in CASES:
                results["cases"][case] = _row(case, kwargs)
    call = results["cases"].get("call") or {}
    results["targets"] = [target_row(
        "popi_2mm_static_call_bytes_per_dof", measured=call.get("bytes_per_dof"),
        limit=LIMIT_B_PER_DOF, unit="B/DOF", coverage_ok=not quick,
        reason=results.get("reason") or ("quick mode: not the POPI lungs" if quick else None),
        description="peak RSS growth of one solve_static call on the POPI lungs at 2 mm, the "
                    "returned result included, per free DOF (fresh child process)")]
    return publish(json_path, "static-memory", results, quick=quick,
                   description=__doc__.splitlines()[0], tables=TABLES)


TABLES = [table("Peak memory of one static solve (fresh child process)", "cases",
                ["peak_rss_growth_MB", "bytes_per_dof", "dofs", "convergence.iterations",
                 "child_wall_s", "note", "error"], key="case"),
          table("Targets", "targets", ["id", "target", "measured", "met"])]


def main(argv=None) -> int:
    return bench_main("static-memory", run_benchmark, argv,
                      description=__doc__.splitlines()[0],
                      quick_help="a small stand-in problem instead of POPI (a smoke test)")


if __name__ == "__main__":
    sys.exit(main())
