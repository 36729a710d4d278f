"""``voxlung scene init PATH``: write a commented scene template; ``voxlung scene check
SCENE``: check a scene and every file it names, without building or solving anything."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung scene --help`` (plain text)
DESCRIPTION = """\
Scene files: a scene (TOML) declares the patient or phantom, the material, the loads,
the constraints, the effects, the breathing cycle, the solver, the outputs and, optionally,
the end-to-end chain. `voxlung scene init PATH` writes a commented template;
`voxlung scene check SCENE` checks a scene's keys and every file it names (the waveform CSV
read and checked) without building the model or solving anything.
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


def _check(args) -> int:
    from voxlung.pipeline.cycle import waveform_of
    from voxlung.scene import load_scene
    from voxlung.scene.files import check_scene_files

    scene = load_scene(args.scene)
    files = check_scene_files(scene)
    waveform_of(scene)
    named = f"; files: {', '.join(f'{k} {p}' for k, p in files.items())}" if files else ""
    print(f"{args.scene}: scene \u201c{scene.name}\u201d is valid{named}. `voxlung effects "
          f"{args.scene}` shows the effect decisions; `voxlung run` estimates its size "
          "before it starts")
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
    c = ssub.add_parser("check", help="check a scene and the files it names (no solve)",
                        description="Check a scene file: every key, every file it names "
                                    "(CT, phases, labels, E map, waveform CSV: the CSV read "
                                    "and checked), without building the model or solving.")
    c.add_argument("scene", help="scene TOML file")
    c.set_defaults(func=_check)
