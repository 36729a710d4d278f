"""Demo-scenes benchmark: where the model is wrong and where it is right (issue 26, item 4).

Runs both demo scenes end to end (``voxlung demo`` and ``voxlung demo --scene mechanical``,
:func:`voxlung.cli.demo.run_demo`, each into a temporary run folder) and records, per scene:
its wall time, the chain's model check (discrepancy ratio, threshold, verdict), E* against the
phantom's truth (median relative error, rank correlation, per third of the height; and with
the overall scale taken out, :func:`voxlung.report.inclusions.scale_free_error`), the
calibrated pleural pressure against the one that made a mechanical motion, the landmark errors
and, for the mechanical scene, each inclusion's true and recovered contrast. The target: the
model check fires on the analytic scene and not on the mechanical one.

The full mode runs both demos at their quick size (minutes each; the mechanical phantom's
forward solve on the 2× finer lattice is part of its time). ``--quick`` runs only the
mechanical scene, at the tiny size with a 3-iteration inverse (a smoke run, still minutes:
the phantom's solve dominates). One repeat (each run takes minutes);
numba is warmed by the first run's own compilation, which its wall time includes — the
``cold`` flag says so.

    python benchmarks/bench_demo_scenes.py --json demo-scenes.json
    voxlung bench demo-scenes --json demo-scenes.json
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import publish, table, target_row  # noqa: E402

TABLES = [
    table("Demo scenes: model check and E* against the truth", "scenes",
          ["size", "wall_s", "model_check_ratio", "explains_motion",
           "E_median_relative_error", "E_rank_correlation", "E_scale",
           "E_median_relative_error_scale_free",
           "pleural_pressure_Pa", "truth_pleural_pressure_Pa", "landmark_registration_mm",
           "landmark_model_E_star_mm"], key="scene"),
    table("Inclusion contrasts (mechanical scene)", "inclusions",
          ["true_contrast", "recovered_contrast", "fraction_recovered",
           "E_true_inside_Pa", "E_star_inside_Pa", "E_true_outside_Pa", "E_star_outside_Pa"],
          key="name"),
    table("Targets", "targets", ["id", "target", "measured", "met"]),
]


def _run_scene(name: str, *, quick: bool, tmp: Path) -> tuple[dict, list]:
    """One demo run; its row and (mechanical) inclusion rows."""
    import warnings

    import voxlung.cli.demo as demo
    from voxlung.pipeline.chain import run_chain
    from voxlung.report.inclusions import chain_inclusions, scale_free_error

    captured = {}

    def keep(*a, **k):  # the demo's own chain call, kept for the measures
        ch = run_chain(*a, **k)
        captured["chain"] = ch
        return ch

    scene_factory = demo.demo_scene
    if quick:
        def small(*a, **k):
            sc = scene_factory(*a, **k)
            return dataclasses.replace(sc, chain=dataclasses.replace(sc.chain,
                                                                     inverse_maxiter=3))
        demo.demo_scene = small
    demo.run_chain = keep
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = demo.run_demo(tmp / name, scene=name, progress=False, quiet=True,
                              size="tiny" if quick else None)
    finally:
        demo.run_chain = run_chain
        demo.demo_scene = scene_factory
    wall = time.perf_counter() - t0
    ch = captured["chain"]
    err = ch.E_error() or {}
    c = ch.model_check or {}
    m = ch.model
    sf = scale_free_error(ch.E_star, m.truth_E, m.lungs) if m.truth_E is not None else {}
    lm = (s.get("chain") or {}).get("landmark_error_mm", {})
    row = {"scene": name, "size": ch.scene.volume.size, "wall_s": wall, "cold": True,
           "model_check_ratio": c.get("ratio"), "threshold": c.get("threshold"),
           "explains_motion": c.get("explains_motion"),
           "E_median_relative_error": err.get("median_relative_error"),
           "E_rank_correlation": err.get("spearman_rank_correlation"),
           "E_error": err, "E_scale": sf.get("scale"),
           "E_median_relative_error_scale_free": sf.get("median_relative_error"),
           "pleural_pressure_Pa": ch.pressure_Pa,
           "landmark_registration_mm": lm.get("registration"),
           "landmark_model_E_star_mm": lm.get("model E*"),
           "timings_s": ch.timings_s}
    if ch.scene.volume.motion == "mechanical":
        row["truth_pleural_pressure_Pa"] = _LAST.get("pressure")
    return row, chain_inclusions(ch) or []


#: the pleural pressure that made the last mechanical phantom's motion, Pa
_LAST: dict = {}


def run_benchmark(json_path=None, *, quick: bool = False) -> dict:
    """Run the benchmark and return its document (``json_path``: written with its markdown
    page beside it)."""
    import voxlung.phantom as vp

    make = vp.make_phantom

    def recording(*a, **k):  # the mechanical phantom's true pressure, for the table
        ph = make(*a, **k)
        if ph.mechanical is not None:
            _LAST["pressure"] = ph.mechanical.get("pleural_pressure_pa")
        return ph

    vp.make_phantom = recording
    results: dict = {"scenes": {}, "inclusions": {}}
    try:
        with tempfile.TemporaryDirectory(prefix="voxlung_bench_demo_") as tmp:
            for name in (("mechanical",) if quick else ("analytic", "mechanical")):
                row, incs = _run_scene(name, quick=quick, tmp=Path(tmp))
                results["scenes"][name] = row
                if incs:
                    results["inclusions"] = {r["name"]: r for r in incs}
    finally:
        vp.make_phantom = make
    a, m = results["scenes"].get("analytic", {}), results["scenes"].get("mechanical", {})
    results["targets"] = [
        target_row("model_check_fires_on_analytic",
                   measured=(2.0 / a["model_check_ratio"]) if a.get("model_check_ratio")
                   else None, limit=1.0, unit="(threshold 2 / ratio)", coverage_ok=not quick,
                   reason="quick mode: no analytic run" if quick else None,
                   description="the analytic demo's discrepancy ratio at or above the "
                               "threshold 2: threshold / ratio <= 1"),
        target_row("model_check_silent_on_mechanical", measured=m.get("model_check_ratio"),
                   limit=2.0, unit="ratio", coverage_ok=True,
                   description="discrepancy ratio of the mechanical demo at most the "
                               "threshold")]
    return publish(json_path, "demo-scenes", results, quick=quick,
                   description=__doc__.splitlines()[0], tables=TABLES)


def main(argv=None) -> int:
    return bench_main("demo-scenes", run_benchmark, argv,
                      description=__doc__.splitlines()[0],
                      quick_help="only the mechanical scene, 3 inverse iterations (a smoke run)")


if __name__ == "__main__":
    raise SystemExit(main())
