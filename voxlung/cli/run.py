"""``voxlung run SCENE --out DIR``: solve a scene and write its run folder.

Builds the scene's lung model, decides its effects, solves the breathing cycle, runs the
end-to-end chain when the scene declares one (:mod:`voxlung.pipeline.chain`), and writes the
run folder (:mod:`voxlung.report.runfolder`). The folder is checked before anything is
computed, and so is everything else that needs no solve: the scene's files
(:func:`voxlung.scene.files.check_scene_files`), the chain's effects, and the run's size
(:mod:`voxlung.scene.cost`: above its limits only with ``--force``).
"""

from __future__ import annotations

import argparse
import warnings

from voxlung.cli.common import note_kernel_compilation, print_warnings, say
from voxlung.io.outputs import check_not_inputs
from voxlung.scene.cost import LIMITS

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung run --help`` (plain text; the module docstring is the Sphinx page)
DESCRIPTION = f"""\
Solve a scene file and write its run folder.

Builds the scene's lung model, decides each physical effect (printed with its number and
reason), solves the breathing cycle whose pleural pressure is calibrated to the scene's
target, runs the end-to-end chain (registration, model, fusion, Young's modulus E*,
landmark validation) when the scene declares one, and writes the run folder: cycle.h5,
volume.csv, figures, the movie, report.json, summary.md (and report.md for a chain) and
run.json, the completion marker, last. The folder is checked before anything is computed.

Everything that needs no solve is checked first: the scene, every file it names (the
waveform CSV read and checked), the --out folder, the chain's effects, and the run's size.
The size is estimated before any solve (output times, the fields' data, linear solves,
Newmark steps, Newton iterations; printed as "estimate: ...") and a run above the limits
({LIMITS["output_times"]} output times, {LIMITS["field_MB"]:.0f} MB of fields before \
compression, {LIMITS["newmark_steps"]} Newmark steps,
{LIMITS["newton_iterations"]} Newton iterations) is refused unless --force. When
nonlinear_geometry = "auto" turns large deformation on after the linear solve, the run
says so with the reason and the estimated cost, and the large-deformation and inertial
cycles print their progress. Every warning the run prints is also in summary.md,
report.json (report.md for a chain) and run.json.
"""


def _run(args) -> int:
    from voxlung.pipeline.cycle import build_model, solve_cycle, waveform_of
    from voxlung.report.runfolder import check_run_folder, write_cycle
    from voxlung.scene import load_scene
    from voxlung.scene.files import check_scene_files

    scene = load_scene(args.scene)
    inputs = {"scene file": args.scene, **check_scene_files(scene)}
    waveform_of(scene)  # the waveform CSV's errors before any work
    check_not_inputs([("run --out folder", args.out, True)], inputs)
    check_run_folder(args.out, overwrite=args.overwrite, what="run --out folder")
    note_kernel_compilation(("hex8", "registration") if scene.chain is not None else ("hex8",))
    chain = None
    with warnings.catch_warnings(record=True) as caught:  # every warning, the model's too
        warnings.simplefilter("always")
        model = build_model(scene, progress=say)
        if scene.chain is not None:  # refused before the cycle, not after it
            from voxlung.pipeline.chain import check_chain_scene

            check_chain_scene(scene, model)
        res = solve_cycle(scene, model, progress=not args.no_progress, say=say,
                          force=args.force)
        if scene.chain is not None:
            from voxlung.pipeline.chain import run_chain

            chain = run_chain(scene, model, cycle=res, progress=not args.no_progress, say=say)
    messages = print_warnings("run", caught)
    for d in res.decisions.values():
        print("  " + d.line())
    write_cycle(res, args.out, overwrite=args.overwrite, progress=say,
                command="voxlung run", options={"scene": str(args.scene),
                                                "force": bool(args.force)},
                chain=chain, caught_warnings=messages)
    if chain is not None:
        for line in chain.validation.summary_lines() if chain.validation is not None else []:
            print(f"  landmarks: {line}")
    c, s = res.calibration, res.stats
    print(f"voxlung run: {scene.name}: peak pleural Δp {c['peak_pressure_Pa']:+.1f} Pa, "
          f"tidal volume {c['tidal_volume_ml']:.0f} mL, compliance "
          f"{c['compliance_ml_per_cmh2o']:.0f} mL/cmH2O, base motion "
          f"{s['base_motion_mm']:.1f} mm, peak strain {s['peak_principal_strain']:.3f}; "
          f"{s['solves']} solves; wrote {args.out}" +
          (f" ({len(messages)} warning{'s' if len(messages) != 1 else ''}: see summary.md)"
           if messages else ""))
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="solve a scene's breathing cycle and write a run folder",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene TOML file (write one with `voxlung scene init`)")
    p.add_argument("--out", required=True, help="run folder to write (new or empty)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a run folder's contents as a whole")
    p.add_argument("--force", action="store_true",
                   help="run a scene whose estimated size exceeds the limits (output times, "
                        "field data, Newmark steps, Newton iterations; see "
                        "voxlung.scene.cost.LIMITS), which is otherwise refused before it "
                        "starts")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (the step notes on stderr stay)")
    p.set_defaults(func=_run)
