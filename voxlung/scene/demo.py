"""The demo's scenes: embedded declarations, each identical to a file under ``scenes/``.

* :data:`DEMO_SCENE_TOML` (``scenes/full_pipeline.toml``, ``voxlung demo``): the quick
  phantom, whose motion is analytic — not made by any mechanical model. The chain's model
  check fires there: E* is the modulus that brings the model closest to a motion it cannot
  explain, not a material property.
* :data:`MECHANICAL_SCENE_TOML` (``scenes/mechanical_inclusions.toml``,
  ``voxlung demo --scene mechanical``): the quick phantom with the inclusions truth E (a
  gradient, two stiff and two soft balls the CT does not show) whose motion voxlung's forward
  model made on a 2× finer lattice under the physics this scene declares
  (:data:`voxlung.phantom.mechanical.SCENE_PHYSICS`): the model check passes and E* is
  compared with the truth, inclusion by inclusion.

:func:`demo_scene` is the one factory of both, shared by ``voxlung demo``, the tests, the
benchmarks and the notebooks.
"""

from __future__ import annotations

import dataclasses

from voxlung.scene.parse import loads_scene
from voxlung.scene.spec import Scene, SceneError

__all__ = ["DEMO_SCENE_TOML", "MECHANICAL_SCENE_TOML", "DEMO_SCENES", "demo_scene"]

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
# beyond 10 %, but with gravity on the large-deformation cycle meets a limit point with
# either law (St Venant-Kirchhoff in compression under the weight, neo-Hookean at the
# inflation end), so the demo stays linear and its report warns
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


#: the mechanical demo's scene (identical to ``scenes/mechanical_inclusions.toml``, which a
#: test checks)
MECHANICAL_SCENE_TOML = """\
# E recovered where the model is right: the quick phantom (2.5 mm voxels, seed 0) with the
# inclusions truth E - a 500 Pa apex to 1500 Pa base gradient, two stiff (3x) and two soft
# (1/3x) balls of 18 mm radius that the CT does not show - and a motion made by voxlung's
# forward model with that E on a 2x finer lattice (1.25 mm) under the physics declared here:
# apex and hilum anchored, a uniform pleural-pressure drop, no chest-wall springs, no
# gravity, nu 0.35. The chain registers end-exhale (5) to end-inhale (0), calibrates a
# homogeneous 1 kPa model to the registered volume change, fuses, estimates E* on the 5 mm
# lattice (10 mm blocks) and validates; its model check passes, and the report sets E*
# beside the truth with each inclusion's recovered contrast. The cycle: the same physics,
# the breath calibrated to the phases' volume change.
[scene]
name = "mechanical phantom with inclusions"
description = "Quick phantom seed 0, motion from voxlung's forward model with a known E (gradient, stiff and soft inclusions) on a 2x finer lattice: registration, calibrated model, fusion, inverse E* against the truth, inclusion contrasts, landmark validation."

[volume]
source = "phantom"
size = "quick"
seed = 0
motion = "mechanical"
E_truth = "inclusions"

[material]
E = 1000.0
nu = 0.35
density = "hu"

[loading]
waveform = "seed"
calibrate = "phases"

[constraints]
anchors = ["apex", "hilum"]

[effects]
gravity = false
chest_wall = false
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
block = 2
maxiter = 20
regularisation = "h1"
# the posterior of log E around E*: E_std/E_resolution.nii.gz, where E is not identifiable
uncertainty = true
uncertainty_rank = 40

[validation]
si_layers = 5
"""  # noqa: E501

#: the demo's scenes by name (``voxlung demo --scene NAME``): (TOML, sizes allowed)
DEMO_SCENES = {"analytic": (DEMO_SCENE_TOML, ("quick", "full")),
               "mechanical": (MECHANICAL_SCENE_TOML, ("quick", "tiny"))}


def demo_scene(size: str | None = "quick", *, seed: int = 0, method: str = "gmg",
               rtol: float = 1e-8, scene: str = "analytic") -> Scene:
    """The one factory of the demo's scenes (used by the CLI, tests and notebooks).

    Parameters
    ----------
    size : {"tiny", "quick", "full"} or None
        Phantom size (tiny: 5 mm voxels, quick: 2.5 mm); None: the scene's own (quick). The
        analytic scene allows quick and full, the mechanical one quick and tiny (for
        tests; there its inverse works on the CT's own lattice, so that lattice stays
        5 mm).
    seed : int
        Phantom seed.
    method, rtol : the linear solver (see :class:`voxlung.scene.SolverSpec`); ``rtol`` is
        also the Newton tolerance, as in a scene file that declares no ``newton_rtol``.
    scene : {"analytic", "mechanical"}
        :data:`DEMO_SCENE_TOML` or :data:`MECHANICAL_SCENE_TOML`.
    """
    if scene not in DEMO_SCENES:
        raise SceneError(f"demo scene {scene!r}: allowed {', '.join(map(repr, DEMO_SCENES))}")
    toml, sizes = DEMO_SCENES[scene]
    sc = loads_scene(toml)
    size = sc.volume.size if size is None else size
    if size not in sizes:
        raise SceneError(f"demo size {size!r} for the {scene} scene: allowed "
                         f"{', '.join(map(repr, sizes))}")
    chain = sc.chain
    if scene == "mechanical" and size == "tiny":
        chain = dataclasses.replace(chain, inverse_coarsen=1)
    return dataclasses.replace(
        sc, volume=dataclasses.replace(sc.volume, size=size, seed=int(seed)), chain=chain,
        solver=dataclasses.replace(sc.solver, method=method, rtol=float(rtol),
                                   newton_rtol=float(rtol)))


