"""Scene commands: ``voxlung run``, ``voxlung effects``, ``voxlung scene init``,
``voxlung compare``.

``voxlung run SCENE --out DIR``
    Build the scene's lung model, decide its effects, solve the breathing cycle, run the
    end-to-end chain when the scene declares one (:mod:`voxlung.pipeline.chain`), and write the run
    folder (:mod:`voxlung.report.runfolder`).
``voxlung effects SCENE``
    Print every effect's decision with its number and reason; no solve.
``voxlung scene init PATH``
    Write a commented scene template.
``voxlung compare SCENE --toggle EFFECT --out DIR``
    Solve with the effect on and off; per lung and axis the peak change, per SI layer the
    mean change (:mod:`voxlung.pipeline.compare`).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

__all__ = ["add_commands"]


def _say(s: str) -> None:
    print(f"  {s}", file=sys.stderr)


def _run(args) -> int:
    from voxlung.pipeline.cycle import build_model, solve_cycle
    from voxlung.report.runfolder import check_run_folder, write_cycle
    from voxlung.scene import load_scene

    scene = load_scene(args.scene)
    check_run_folder(args.out, overwrite=args.overwrite, what="run --out folder")
    model = build_model(scene, progress=_say)
    chain = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = solve_cycle(scene, model, progress=not args.no_progress, say=_say)
        if scene.chain is not None:
            from voxlung.pipeline.chain import run_chain

            chain = run_chain(scene, model, cycle=res, progress=not args.no_progress, say=_say)
    for w in caught:
        print(f"voxlung run: warning: {w.message}", file=sys.stderr)
    for d in res.decisions.values():
        print("  " + d.line())
    write_cycle(res, args.out, overwrite=args.overwrite, progress=_say,
                command="voxlung run", options={"scene": str(args.scene)}, chain=chain)
    if chain is not None:
        for line in chain.validation.summary_lines() if chain.validation is not None else []:
            print(f"  landmarks: {line}")
    c, s = res.calibration, res.stats
    print(f"voxlung run: {scene.name}: peak pleural Δp {c['peak_pressure_Pa']:+.1f} Pa, "
          f"tidal volume {c['tidal_volume_ml']:.0f} mL, compliance "
          f"{c['compliance_ml_per_cmh2o']:.0f} mL/cmH2O, base motion "
          f"{s['base_motion_mm']:.1f} mm, peak strain {s['peak_principal_strain']:.3f}; "
          f"{s['solves']} solves; wrote {args.out}")
    return 0


def _effects(args) -> int:
    from voxlung.pipeline.cycle import build_model, scene_numbers
    from voxlung.scene import load_scene
    from voxlung.scene.effects import decide_effects

    scene = load_scene(args.scene)
    model = build_model(scene, progress=_say)
    n = scene_numbers(scene, model)
    print(f"{scene.name}: lung {model.lung_volume_ml:.0f} mL, height {n.length_m * 1000:.0f} "
          f"mm, mean E {n.E_mean_Pa:.0f} Pa (CV {n.E_cv:.2f}), density "
          f"{n.density_kg_m3:.0f} kg/m³, |Δp| ≈ {n.pressure_Pa:.0f} Pa")
    for d in decide_effects(scene, n).values():
        print("  " + d.line())
    return 0


def _init(args) -> int:
    from voxlung.errors import OutputPathError
    from voxlung.io.atomic import write_text_atomic
    from voxlung.io.outputs import check_output_file
    from voxlung.scene import scene_template

    path = Path(args.path)
    if path.exists() and not args.overwrite:
        raise OutputPathError(f"{path} exists; choose another name or pass --overwrite")
    check_output_file(path, what="scene file")
    write_text_atomic(path, scene_template())
    print(f"wrote {path}: edit it, check it with `voxlung effects {path}`, run it with "
          f"`voxlung run {path} --out RUN`")
    return 0


def _compare(args) -> int:
    from voxlung.io.outputs import check_output_dir
    from voxlung.pipeline.compare import compare_effect, write_comparison
    from voxlung.pipeline.cycle import build_model
    from voxlung.scene import load_scene

    scene = load_scene(args.scene)
    check_output_dir(args.out, overwrite=args.overwrite)
    model = build_model(scene, progress=_say)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cmp = compare_effect(scene, model, args.toggle, layer_mm=args.layer_mm, say=_say,
                             progress=not args.no_progress)
    for w in caught:
        print(f"voxlung compare: warning: {w.message}", file=sys.stderr)
    write_comparison(cmp, args.out)
    for lung, axes in cmp["per_lung"].items():
        row = ", ".join(f"{ax} {v['peak_abs_mm']:.2f}" for ax, v in axes.items())
        print(f"  {lung}: peak |Δu| (mm) {row}")
    print(f"voxlung compare: wrote {args.out}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    from voxlung.scene import EFFECTS

    p = sub.add_parser("run", help="solve a scene's breathing cycle and write a run folder",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--out", required=True, help="run folder (new or empty)")
    p.add_argument("--overwrite", action="store_true", help="replace files in a non-empty --out")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)

    p = sub.add_parser("effects", help="show each effect's decision and reason (no solve)")
    p.add_argument("scene", help="scene TOML file")
    p.set_defaults(func=_effects)

    p = sub.add_parser("scene", help="scene files: `voxlung scene init PATH`")
    ssub = p.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    q = ssub.add_parser("init", help="write a commented scene template")
    q.add_argument("path")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=_init)

    p = sub.add_parser("compare", help="toggle one effect and report what it changes")
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--toggle", required=True, choices=EFFECTS)
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--layer-mm", type=float, default=10.0, help="SI layer thickness (mm)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_compare)
