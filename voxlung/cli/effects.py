"""``voxlung effects SCENE``: every effect's decision with its number and reason; no solve."""

from __future__ import annotations

import argparse

from voxlung.cli.common import say

__all__ = ["add_commands", "DESCRIPTION"]

#: ``voxlung effects --help`` (plain text)
DESCRIPTION = """\
Show how a scene's physical effects are decided, without solving.

Builds the scene's lung model and prints its numbers (lung volume and height, mean Young's
modulus and its coefficient of variation, density, pleural pressure change), then one line
per effect (heterogeneity, gravity, chest-wall support, poroelasticity, large deformation,
inertia): on or off, the dimensionless number that decided it, and why. Use it to check a
scene before `voxlung run`.
"""


def _effects(args) -> int:
    from voxlung.pipeline.cycle import build_model, scene_numbers
    from voxlung.scene import load_scene
    from voxlung.scene.effects import decide_effects

    scene = load_scene(args.scene)
    model = build_model(scene, progress=say)
    n = scene_numbers(scene, model)
    print(f"{scene.name}: lung {model.lung_volume_ml:.0f} mL, height {n.length_m * 1000:.0f} "
          f"mm, mean E {n.E_mean_Pa:.0f} Pa (CV {n.E_cv:.2f}), density "
          f"{n.density_kg_m3:.0f} kg/m³, |Δp| ≈ {n.pressure_Pa:.0f} Pa")
    for d in decide_effects(scene, n).values():
        print("  " + d.line())
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("effects", help="show each effect's decision and reason (no solve)",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene TOML file")
    p.set_defaults(func=_effects)
