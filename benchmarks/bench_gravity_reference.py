"""Gravity-reference benchmark: the demo's breathing cycle with gravity, the CT as the loaded
state against the CT as the unloaded geometry (issue 27, item 4).

Runs the cycle of the analytic demo scene (``voxlung demo``, :func:`voxlung.scene.demo.
demo_scene`, supine gravity carried by the costal chest wall, 400 mL, linear) three times on
one model: ``loading.gravity_reference = "ct"`` (the CT is the equilibrium under gravity: the
motion is relative to it), ``"unloaded"`` (gravity ramped onto the CT geometry over 1 s, the
behaviour before the key) and gravity off (the chest wall kept on, so the operator is the
same). For each it records the landmark error of the cycle's end-inhale field against the
phantom's end-inhale landmarks (:func:`voxlung.validation.landmark_errors`: magnitude mean,
median, p95 and max, mm), beside "no motion", and how far the cycle is from closing (max |u|
at the end of the period, mm). ``--nonlinear`` adds the same three with large deformation
(St Venant–Kirchhoff, follower pleural pressure: minutes each at the tiny size); a cycle
that does not converge is recorded with the solver's reason.

The full mode uses the demo's quick phantom (2.5 mm voxels); ``--quick`` the tiny phantom
(5 mm) of the same scene. One run each (no timing is compared; wall times are recorded).

    python benchmarks/bench_gravity_reference.py --json gravity-reference.json
    voxlung bench gravity-reference --json gravity-reference.json
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import publish, table  # noqa: E402

COLUMNS = ["geometry", "gravity_reference", "mean_mm", "median_mm", "p95_mm", "max_mm",
           "closure_mm", "peak_pressure_Pa", "wall_s", "failed"]
TABLES = [table("Landmark error of the cycle's end-inhale field (magnitude, mm)", "rows",
                COLUMNS, key="case",
                note="closure_mm: max |u| at the end of the period (0 = the cycle returns "
                     "to the CT); failed: a large-deformation cycle that did not converge")]


def _errors(e: np.ndarray) -> dict:
    m = np.linalg.norm(e, axis=1)
    return {"mean_mm": float(m.mean()), "median_mm": float(np.median(m)),
            "p95_mm": float(np.percentile(m, 95)), "max_mm": float(m.max()), "n": int(m.size)}


def _case(scene, model, reference: str | None, nonlinear: bool) -> tuple[dict, np.ndarray]:
    """One cycle: its row and end-inhale field (``reference`` None: gravity off)."""
    from voxlung.pipeline.cycle import solve_cycle

    eff = {"chest_wall": True, "nonlinear_geometry": nonlinear}
    if reference is None:
        sc = scene.with_effects(gravity=False, **eff)
    else:
        sc = dataclasses.replace(scene.with_effects(gravity=True, **eff), loading=dataclasses.
                                 replace(scene.loading, gravity_reference=reference))
    from voxlung.errors import NonlinearConvergenceError

    row = {"geometry": "nonlinear" if nonlinear else "linear",
           "gravity_reference": reference or "gravity off"}
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the demo's large-strain warning
            res = solve_cycle(sc, model)
    except NonlinearConvergenceError as exc:  # recorded, the other cases still run
        return {**row, "failed": str(exc), "wall_s": time.perf_counter() - t0}, None
    wall = time.perf_counter() - t0
    k, n = res.peak_index, len(res.times_s) - 1
    row = {**row, "closure_mm": float(np.abs(res.displacement(n)).max()),
           "peak_pressure_Pa": res.calibration["peak_pressure_Pa"], "peak_index": k,
           "peak_time_s": float(res.times_s[k]), "wall_s": wall,
           "gravity_peak_displacement_mm": res.stats.get("gravity_peak_displacement_mm")}
    return row, res.displacement(k)


def run_benchmark(json_path=None, *, quick: bool = False, nonlinear: bool = False) -> dict:
    """Run the benchmark and return its document (``json_path``: written with its markdown
    page beside it)."""
    from voxlung.pipeline.cycle import build_model
    from voxlung.scene.demo import demo_scene
    from voxlung.validation import landmark_errors

    scene = demo_scene("quick")
    if quick:  # the same scene on the tiny (5 mm) phantom
        scene = dataclasses.replace(scene, volume=dataclasses.replace(scene.volume,
                                                                      size="tiny"))
    model = build_model(scene)
    rows, fields = {}, {}
    for nl in ((False, True) if nonlinear else (False,)):
        for ref in ("ct", "unloaded", None):
            row, u = _case(scene, model, ref, nl)
            name = f"{row['geometry']}, {row['gravity_reference']}"
            rows[name] = row
            if u is not None:
                fields[name] = u
    table_ = landmark_errors(fields, model.grid, model.landmarks, model.landmarks_inhale,
                             lungs={"left": model.masks["lung_left"],
                                    "right": model.masks["lung_right"]})
    out = {"no motion": {"geometry": "-", "gravity_reference": "-",
                         **_errors(table_.errors["no motion"])}}
    for name, row in rows.items():
        out[name] = {**row, **(_errors(table_.errors[name]) if name in fields else {})}
    results = {"scene": scene.name, "size": scene.volume.size,
               "spacing_mm": model.grid.spacing.tolist(), "landmarks": int(len(model.landmarks)),
               "rows": out}
    return publish(json_path, "gravity-reference", results, quick=quick,
                   description=__doc__.splitlines()[0], tables=TABLES)


def _arguments(ap) -> None:
    ap.add_argument("--nonlinear", action="store_true",
                    help="also the large-deformation cycles (minutes at the quick size)")


def main(argv=None) -> int:
    return bench_main("gravity-reference", run_benchmark, argv,
                      description=__doc__.splitlines()[0],
                      quick_help="the tiny (5 mm) phantom instead of the quick one",
                      arguments=_arguments)


if __name__ == "__main__":
    raise SystemExit(main())
