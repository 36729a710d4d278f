"""``voxlung scene init PATH``: write a commented scene template."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung scene --help`` (plain text)
DESCRIPTION = """\
Scene files: a scene (TOML) declares the patient or phantom, the material, the loads,
the constraints, the effects, the breathing cycle, the solver, the outputs and, optionally,
the end-to-end chain. `voxlung scene init PATH` writes a commented template.
"""


def _init(args) -> int:
    from voxlung.io.atomic import write_text_atomic
    from voxlung.io.outputs import check_output_file
    from voxlung.scene import scene_template

    path = check_output_file(Path(args.path), what="scene file", overwrite=args.overwrite,
                             overwrite_option="--overwrite")
    write_text_atomic(path, scene_template())
    print(f"wrote {path}: edit it, check it with `voxlung effects {path}`, run it with "
          f"`voxlung run {path} --out RUN`")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scene", help="scene files (scene init: write a commented template)",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ssub = p.add_subparsers(dest="scene_command", metavar="ACTION", required=True,
                            help="what to do with a scene file")
    q = ssub.add_parser("init", help="write a commented scene template",
                        description="Write a commented scene template to PATH: edit it, "
                                    "check it with `voxlung effects PATH`, run it with "
                                    "`voxlung run PATH --out RUN`.")
    q.add_argument("path", help="scene file to write, e.g. my_scene.toml")
    q.add_argument("--overwrite", action="store_true", help="replace an existing file")
    q.set_defaults(func=_init)
