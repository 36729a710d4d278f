"""Scenes: typed, frozen declarations of one simulation (DESIGN §6).

:mod:`voxlung.scene.spec` holds the frozen dataclasses, :mod:`voxlung.scene.parse` the TOML
reader and its validation, :mod:`voxlung.scene.template` the commented template,
:mod:`voxlung.scene.effects` the effect decisions from dimensionless numbers,
:mod:`voxlung.scene.breathing` the pleural-pressure waveforms and breathing numbers,
:mod:`voxlung.scene.demo` the flagship demo scene.
"""

from voxlung.scene.parse import load_scene, loads_scene, parse_scene
from voxlung.scene.spec import (
    CHAIN_SECTIONS,
    EFFECTS,
    GRAVITY_REFERENCES,
    HU_PRESETS,
    ChainSpec,
    ConstraintsSpec,
    EffectsSpec,
    GravityReferenceError,
    LabelsSpec,
    LoadingSpec,
    MaterialSpec,
    OutputSpec,
    Scene,
    SceneError,
    SolverSpec,
    SyntheticMotionSpec,
    TimeSpec,
    VolumeSpec,
)
from voxlung.scene.template import scene_template

__all__ = [
    "Scene",
    "VolumeSpec",
    "SyntheticMotionSpec",
    "LabelsSpec",
    "MaterialSpec",
    "LoadingSpec",
    "ConstraintsSpec",
    "EffectsSpec",
    "TimeSpec",
    "SolverSpec",
    "OutputSpec",
    "ChainSpec",
    "load_scene",
    "loads_scene",
    "parse_scene",
    "scene_template",
    "SceneError",
    "GravityReferenceError",
    "GRAVITY_REFERENCES",
    "EFFECTS",
    "HU_PRESETS",
    "CHAIN_SECTIONS",
]
