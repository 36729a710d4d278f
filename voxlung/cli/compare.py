"""``voxlung compare SCENE --toggle EFFECT --out DIR``: what one effect changes.

Solves the scene with the effect on and off, every other decision frozen at the base
scene's; writes per lung and axis the peak change of the end-inhale displacement and per SI
layer the mean change (:mod:`voxlung.pipeline.compare`).
"""

from __future__ import annotations

import argparse
import warnings

from voxlung.cli.common import note_kernel_compilation, positive_float, print_warnings, say

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung compare --help`` (plain text)
DESCRIPTION = """\
Toggle one physical effect of a scene and report what it changes.

Solves the breathing cycle twice, with the effect on and off; every other effect keeps the
decision it has in the base scene (an "auto" effect is frozen), so the difference is the
toggled effect's alone. Prints and writes per lung and axis (LR, AP, SI) the peak change of
the end-inhale displacement (mm), and per SI layer the mean change (mm).
"""


def _compare(args) -> int:
    from voxlung.io.outputs import check_output_dir
    from voxlung.pipeline.compare import COMPARISON_FILES, compare_effect, write_comparison
    from voxlung.pipeline.cycle import build_model
    from voxlung.scene import load_scene

    scene = load_scene(args.scene)
    check_output_dir(args.out, what="compare --out folder", overwrite=args.overwrite,
                     allowed=COMPARISON_FILES.__contains__, lock=True)
    note_kernel_compilation(("hex8",))
    model = build_model(scene, progress=say)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cmp = compare_effect(scene, model, args.toggle, layer_mm=args.layer_mm, say=say,
                             progress=not args.no_progress, force=args.force)
    print_warnings("compare", caught)
    write_comparison(cmp, args.out, overwrite=args.overwrite)
    for lung, axes in cmp["per_lung"].items():
        row = ", ".join(f"{ax} {v['peak_abs_mm']:.2f}" for ax, v in axes.items())
        print(f"  {lung}: peak |Δu| (mm) {row}")
    print(f"voxlung compare: wrote {args.out}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    from voxlung.scene import EFFECTS

    p = sub.add_parser("compare", help="toggle one effect and report what it changes",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--toggle", required=True, choices=EFFECTS, metavar="EFFECT",
                   help="the effect to switch on and off: " + ", ".join(EFFECTS))
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a comparison folder's contents as a whole")
    p.add_argument("--layer-mm", type=positive_float, default=10.0,
                   help="thickness of the SI layers of the per-layer table, mm (default 10)")
    p.add_argument("--force", action="store_true",
                   help="solve cycles whose estimated size exceeds the limits of `voxlung "
                        "run` (refused otherwise, before any solve)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (the step notes on stderr stay)")
    p.set_defaults(func=_compare)
