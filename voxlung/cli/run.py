"""``voxlung run SCENE --out DIR``: solve a scene and write its run folder.

Builds the scene's lung model, decides its effects, solves the breathing cycle, runs the
end-to-end chain when the scene declares one (:mod:`voxlung.pipeline.chain`), and writes the
run folder (:mod:`voxlung.report.runfolder`). The folder is checked before anything is
computed.
"""

from __future__ import annotations

import argparse
import warnings

from voxlung.cli.common import note_kernel_compilation, print_warnings, say
from voxlung.io.outputs import check_not_inputs

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung run --help`` (plain text; the module docstring is the Sphinx page)
DESCRIPTION = """\
Solve a scene file and write its run folder.

Builds the scene's lung model, decides each physical effect (printed with its number and
reason), solves the breathing cycle whose pleural pressure is calibrated to the scene's
target, runs the end-to-end chain (registration, model, fusion, Young's modulus E*,
landmark validation) when the scene declares one, and writes the run folder: cycle.h5,
volume.csv, figures, the movie, report.json, summary.md (and report.md for a chain) and
run.json, the completion marker, last. The folder is checked before anything is computed.
"""


def _run(args) -> int:
    from voxlung.pipeline.cycle import build_model, solve_cycle
    from voxlung.report.runfolder import check_run_folder, write_cycle
    from voxlung.scene import load_scene

    scene = load_scene(args.scene)
    check_not_inputs([("run --out folder", args.out, True)], {"scene file": args.scene})
    check_run_folder(args.out, overwrite=args.overwrite, what="run --out folder")
    note_kernel_compilation(("hex8", "registration") if scene.chain is not None else ("hex8",))
    model = build_model(scene, progress=say)
    if scene.chain is not None:  # refused before the cycle, not after it
        from voxlung.pipeline.chain import check_chain_scene

        check_chain_scene(scene, model)
    chain = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = solve_cycle(scene, model, progress=not args.no_progress, say=say)
        if scene.chain is not None:
            from voxlung.pipeline.chain import run_chain

            chain = run_chain(scene, model, cycle=res, progress=not args.no_progress, say=say)
    messages = print_warnings("run", caught)
    for d in res.decisions.values():
        print("  " + d.line())
    write_cycle(res, args.out, overwrite=args.overwrite, progress=say,
                command="voxlung run", options={"scene": str(args.scene)}, chain=chain,
                caught_warnings=messages)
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


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="solve a scene's breathing cycle and write a run folder",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene TOML file (write one with `voxlung scene init`)")
    p.add_argument("--out", required=True, help="run folder to write (new or empty)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a run folder's contents as a whole")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (the step notes on stderr stay)")
    p.set_defaults(func=_run)
