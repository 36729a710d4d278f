"""The demo's scene: one embedded declaration (identical to ``scenes/full_pipeline.toml``).

The one factory of the flagship scene, shared by ``voxlung demo``, the tests, the
benchmarks and the notebooks.
"""

from __future__ import annotations

import dataclasses

from voxlung.scene.parse import loads_scene
from voxlung.scene.spec import Scene, SceneError

__all__ = ["DEMO_SCENE_TOML", "demo_scene"]

#: the demo's scene (identical to ``scenes/full_pipeline.toml``, which a test checks)
DEMO_SCENE_TOML = """\
# The full pipeline on seed-like patient 1: the quick phantom (seed 0). The chain registers
# end-exhale (phase 5) to end-inhale (phase 0), calibrates a homogeneous model to the
# registered volume change, fuses, estimates E* and validates on the landmarks. The cycle:
# heterogeneous E from its CT by the Gibson-Ashby HU rule, anchored at apex and hilum,
# supine gravity carried by the costal chest wall, breath calibrated to a 400 mL tidal
# volume (seed waveform: inhale 2 s, exhale 3 s).
[scene]
name = "full pipeline, seed-like patient 1"
description = "Quick phantom seed 0: registration, calibrated model, fusion, inverse E*, landmark validation; breathing cycle with HU-rule E, 400 mL, supine gravity with costal chest-wall support."

[volume]
source = "phantom"
size = "quick"
seed = 0

[material]
E = "hu-rule"
E_preset = "gibson-ashby"
nu = 0.35
density = "hu"

[loading]
waveform = "seed"
calibrate = "volume"
target_volume_ml = 400

[effects]
gravity = true
chest_wall = "auto"
# the linear model is requested explicitly: a 400 mL breath strains parts of this small lung
# beyond 10 %; the large-deformation cycle (nonlinear_geometry = true) costs 13-30x the
# linear one, so the demo stays linear and its report warns
nonlinear_geometry = false

[time]
period_s = 5.0
inhale_s = 2.0
dt_s = 0.1

[registration]
preset = "default"
sliding = true

[fusion]
alpha = "auto"
beta_mm2 = 4.0
confidence = false

[inverse]
coarsen = 2
stages = ["regions", "blocks"]
block = 4
maxiter = 20
regularisation = "h1"

[validation]
si_layers = 5
"""  # noqa: E501


def demo_scene(size: str = "quick", *, seed: int = 0, method: str = "gmg",
               rtol: float = 1e-8) -> Scene:
    """The one factory of the demo's scene (used by the CLI, tests and notebooks).

    Parameters
    ----------
    size : {"quick", "full"}
        Phantom size (quick: 2.5 mm voxels).
    seed : int
        Phantom seed.
    method, rtol : the linear solver (see :class:`voxlung.scene.SolverSpec`); ``rtol`` is
        also the Newton tolerance, as in a scene file that declares no ``newton_rtol``.
    """
    scene = loads_scene(DEMO_SCENE_TOML)
    if size not in ("quick", "full"):
        raise SceneError(f"demo size {size!r}: allowed 'quick', 'full'")
    return dataclasses.replace(
        scene, volume=dataclasses.replace(scene.volume, size=size, seed=int(seed)),
        solver=dataclasses.replace(scene.solver, method=method, rtol=float(rtol),
                                   newton_rtol=float(rtol)))


