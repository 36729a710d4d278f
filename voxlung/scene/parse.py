"""Reading a scene: TOML → :class:`~voxlung.scene.spec.Scene`, every key validated.

:func:`load_scene` reads a file, :func:`loads_scene` a string, :func:`parse_scene` a parsed
mapping. Each TOML section has its own reader (``_parse_volume``, ``_parse_material``, …);
an error names the key, the value it got and what is allowed, and unknown keys are errors
(a typo never silently drops a setting).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from voxlung.inverse.stages import STAGES
from voxlung.mechanics.nonlinear.laws import LAWS
from voxlung.scene.spec import (
    AUTO,
    BREATHING_MODELS,
    CHAIN_SECTIONS,
    EFFECTS,
    GRAVITY_REFERENCES,
    HU_PRESETS,
    TOLERANCE_MAX,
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

try:  # Python ≥ 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["load_scene", "loads_scene", "parse_scene", "SOLVER_METHODS"]

#: the linear solvers a scene may name (``solver.method``)
SOLVER_METHODS = ("gmg", "amg", "jacobi", "direct")


class _Table:
    """One TOML table being read: typed getters that name the key, and unknown-key checks."""

    def __init__(self, data: Any, where: str):
        if not isinstance(data, Mapping):
            raise SceneError(f"[{where}] must be a table (key = value lines), got "
                             f"{type(data).__name__} {data!r}")
        self.data = dict(data)
        self.where = where
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default):
        self.used.add(k)
        return self.data.get(k, default)

    def bad(self, k: str, v, allowed: str) -> SceneError:
        return SceneError(f"{self.key(k)} = {v!r}: {allowed}")

    def string(self, k, default, *, choices: Sequence[str] | None = None):
        v = self.raw(k, default)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.bad(k, v, "expected a string" + (
                f", one of {', '.join(map(repr, choices))}" if choices else ""))
        if choices is not None and v not in choices:
            raise self.bad(k, v, f"allowed: {', '.join(map(repr, choices))}")
        return v

    def number(self, k, default, *, lo=None, hi=None, lo_open=False, hi_open=False,
               unit: str = "", allow_none: bool = False):
        v = self.raw(k, default)
        if v is None and allow_none:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.bad(k, v, f"expected a number{' in ' + unit if unit else ''}")
        v = float(v)
        if not math.isfinite(v):
            raise self.bad(k, v, "must be finite")
        rng = _range_text(lo, hi, lo_open, hi_open, unit)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.bad(k, v, f"allowed: {rng}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise self.bad(k, v, f"allowed: {rng}")
        return v

    def integer(self, k, default, *, lo=None, hi=None):
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.bad(k, v, "expected an integer")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.bad(k, v, f"allowed: {_range_text(lo, hi, False, False, '')}")
        return v

    def boolean(self, k, default):
        v = self.raw(k, default)
        if not isinstance(v, bool):
            raise self.bad(k, v, "expected true or false")
        return v

    def tristate(self, k, default):
        v = self.raw(k, default)
        if isinstance(v, bool) or v == AUTO:
            return v
        raise self.bad(k, v, 'allowed: true, false or "auto"')

    def strings(self, k, default, *, choices=None):
        v = self.raw(k, default)
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, (list, tuple)) or not all(isinstance(s, str) for s in v):
            raise self.bad(k, v, "expected a list of strings")
        if choices is not None:
            for s in v:
                if s not in choices:
                    raise self.bad(k, v, f"{s!r} is not allowed; allowed: "
                                          f"{', '.join(map(repr, choices))}")
        return tuple(v)

    def integers(self, k, default):
        v = self.raw(k, default)
        if not isinstance(v, (list, tuple)) or not all(
                isinstance(s, int) and not isinstance(s, bool) for s in v):
            raise self.bad(k, v, "expected a list of integers")
        return tuple(v)

    def vector3(self, k, default, unit=""):
        v = self.raw(k, default)
        if (not isinstance(v, (list, tuple)) or len(v) != 3 or not all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s)
                for s in v)):
            raise self.bad(k, v, f"expected three finite numbers [x, y, z]"
                                  f"{' in ' + unit if unit else ''} (LPS)")
        return tuple(float(s) for s in v)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            allowed = ", ".join(sorted(self.used))
            raise SceneError(f"unknown key {self.key(unknown[0])!r}"
                             f"{' (and ' + ', '.join(unknown[1:]) + ')' if unknown[1:] else ''}; "
                             f"allowed in [{self.where or 'top level'}]: {allowed}")


def _range_text(lo, hi, lo_open, hi_open, unit) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"{lo} {'<' if lo_open else '≤'} value {'<' if hi_open else '≤'} {hi}{u}"
    if lo is not None:
        return f"value {'>' if lo_open else '≥'} {lo}{u}"
    return f"value {'<' if hi_open else '≤'} {hi}{u}"


def _sub(top: _Table, name: str) -> _Table:
    return _Table(top.raw(name, {}), name)


def _number_or_choice(t: _Table, k, default, choices, *, lo=None, lo_open=False, unit=""):
    v = t.raw(k, default)
    if isinstance(v, str):
        if v not in choices:
            raise t.bad(k, v, f"a number in {unit} or one of {', '.join(map(repr, choices))}")
        return v
    t.used.discard(k)
    return t.number(k, default, lo=lo, lo_open=lo_open, unit=unit)


def _tolerance(t: _Table, k: str, default) -> float:
    """A tolerance key under the one rule of :data:`~voxlung.scene.spec.TOLERANCE_MAX`."""
    return t.number(k, default, lo=0.0, hi=TOLERANCE_MAX, lo_open=True)


def parse_scene(data: Mapping, *, base_dir: str | Path = ".") -> Scene:
    """Build a validated :class:`Scene` from a mapping (a parsed TOML document).

    Raises
    ------
    SceneError
        Naming the key, the value and what is allowed.
    """
    top = _Table(data, "")
    name, description = _parse_meta(_sub(top, "scene"))
    volume = _parse_volume(_sub(top, "volume"))
    labels = _parse_labels(_sub(top, "labels"), volume)
    material = _parse_material(_sub(top, "material"), volume)
    time = _parse_time(_sub(top, "time"))
    loading = _parse_loading(_sub(top, "loading"), volume)
    constraints = _parse_constraints(_sub(top, "constraints"))
    effects = _parse_effects(_sub(top, "effects"))
    solver = _parse_solver(_sub(top, "solver"))
    output = _parse_output(_sub(top, "output"))
    chain = _parse_chain(top, volume)
    top.finish()
    return Scene(name, description, volume, labels, material, loading, constraints, effects,
                 time, solver, output, str(base_dir), chain)


def _parse_meta(meta: _Table) -> tuple[str, str]:
    name = meta.string("name", "scene")
    description = meta.string("description", "") or ""
    meta.finish()
    return name, description


def _parse_volume(t: _Table) -> VolumeSpec:
    source = t.string("source", "phantom", choices=("phantom", "ct", "4dct"))
    size = t.string("size", "quick", choices=("tiny", "quick", "full"))
    seed = t.integer("seed", 0, lo=0)
    ct = t.string("ct", None)
    phases = t.strings("phases", [])
    synth = _parse_synthetic(t, source)
    ref = t.integer("reference_phase", 5 if source == "phantom" else 1 if synth else 0, lo=0)
    inh = t.integer("inhale_phase", 0, lo=0)
    motion = t.string("motion", "analytic", choices=("analytic", "mechanical"))
    E_truth = t.string("E_truth", "default", choices=("default", "inclusions"))
    t.finish()
    if source != "phantom" and (motion, E_truth) != ("analytic", "default"):
        raise SceneError(f'volume.motion / volume.E_truth: options of the phantom (source = '
                         f'"phantom"), not of source = {source!r}; leave them out')
    if synth is not None and (ref, inh) != (1, 0):
        raise SceneError(f"volume.reference_phase = {ref}, inhale_phase = {inh}: with "
                         "[volume.synthetic_motion] the CT is phase 0 (end-inhale) and the "
                         "synthetic exhale phase 1 (the reference); leave both out")
    if source == "ct" and not ct:
        raise SceneError('volume.ct: source = "ct" needs the CT file or DICOM folder '
                         '(ct = "path")')
    if source == "4dct":
        if len(phases) < 2:
            raise SceneError(f'volume.phases = {list(phases)!r}: source = "4dct" needs at '
                             'least two phase files')
        for k, v in (("reference_phase", ref), ("inhale_phase", inh)):
            if v >= len(phases):
                raise SceneError(f"volume.{k} = {v}: allowed 0 … {len(phases) - 1} (the "
                                 "index into volume.phases)")
    if source == "phantom":
        for k, v in (("reference_phase", ref), ("inhale_phase", inh)):
            if v > 9:
                raise SceneError(f"volume.{k} = {v}: the phantom has phases 0 … 9")
    return VolumeSpec(source, size, seed, ct, phases, ref, inh, synth, motion, E_truth)


def _parse_labels(t: _Table, volume: VolumeSpec) -> LabelsSpec:
    labels = LabelsSpec(t.string("source", "auto", choices=("auto", "file")),
                        t.string("file", None), t.integers("lung_values", [1, 2]),
                        t.string("regions_file", None),
                        t.boolean("allow_non_lung_mask", False))
    t.finish()
    if labels.source == "file" and not labels.file:
        raise SceneError('labels.file: source = "file" needs a label image (file = "path")')
    if labels.source == "file" and volume.synthetic_motion is not None:
        raise SceneError('labels.source = "file": with [volume.synthetic_motion] the phases '
                         'live on a cropped, coarsened lattice and the reference is the '
                         'synthetic phase; the lungs are segmented from it (source = "auto")')
    return labels


def _parse_material(t: _Table, volume: VolumeSpec) -> MaterialSpec:
    source = volume.source
    E = _number_or_choice(t, "E", "phantom" if source == "phantom" else "hu-rule",
                          ("phantom", "hu-rule", "map"), lo=0.0, lo_open=True, unit="Pa")
    preset = t.string("E_preset", "gibson-ashby", choices=tuple(HU_PRESETS))
    E_map = t.string("E_map", None)
    nu = t.number("nu", 0.35, lo=-1.0, hi=0.499, lo_open=True)
    density = _number_or_choice(t, "density", "phantom" if source == "phantom" else "hu",
                                ("hu", "phantom"), lo=0.0, lo_open=True, unit="kg/m³")
    k = t.number("permeability_m2", 1.0e-5, lo=0.0, lo_open=True, unit="m²")
    mu = t.number("air_viscosity_Pa_s", 1.83e-5, lo=0.0, lo_open=True, unit="Pa·s")
    phi = t.number("porosity", 0.99, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    rho_f = t.number("air_density_kg_m3", 1.205, lo=0.0, unit="kg/m³")
    law = t.string("law", "svk", choices=LAWS)
    t.finish()
    if E == "map" and not E_map:
        raise SceneError('material.E_map: E = "map" needs an image of E in Pa (E_map = "path")')
    if source != "phantom" and "phantom" in (E, density):
        raise SceneError(f'material: E/density = "phantom" needs volume.source = "phantom" '
                         f"(got {source!r}); use a number, \"hu-rule\"/\"hu\" or a map")
    return MaterialSpec(E, preset, E_map, nu, density, k, mu, phi, rho_f, law)


def _parse_time(t: _Table) -> TimeSpec:
    period = t.number("period_s", 5.0, lo=0.0, lo_open=True, unit="s")
    inhale = t.number("inhale_s", min(2.0, 0.4 * period), lo=0.0, hi=period, lo_open=True,
                      hi_open=True, unit="s")
    dt = t.number("dt_s", 0.1, lo=0.0, hi=period, lo_open=True, unit="s")
    cycles = t.integer("cycles", 1, lo=1, hi=100)
    outs = t.raw("output_times_s", [])
    if (not isinstance(outs, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in outs)):
        raise t.bad("output_times_s", outs, "expected a list of finite times in s")
    outs = tuple(float(v) for v in outs)
    if outs and (outs[0] < 0 or outs[-1] > cycles * period or any(
            b <= a for a, b in zip(outs[:-1], outs[1:], strict=True))):
        raise t.bad("output_times_s", list(outs), f"times must increase within [0, "
                                                  f"{cycles * period:g}] s (cycles × period)")
    t.finish()
    if not outs:
        n = round(cycles * period / dt)
        if abs(n * dt - cycles * period) > 1e-9 * period:
            raise SceneError(f"time.dt_s = {dt}: does not divide the cycle ({cycles} × "
                             f"{period} s) into whole steps; choose a divisor or give "
                             "output_times_s")
    return TimeSpec(period, inhale, dt, cycles, outs)


def _parse_loading(t: _Table, volume: VolumeSpec) -> LoadingSpec:
    waveform = t.string("waveform", "seed", choices=("seed", "sinusoid", "csv"))
    wcsv = t.string("waveform_csv", None)
    has_amp = t.has("amplitude_Pa")
    amp = t.number("amplitude_Pa", None, unit="Pa", allow_none=True)
    calibrate = t.string("calibrate", "none" if has_amp else "volume",
                         choices=("none", "volume", "phases"))
    target = t.number("target_volume_ml", 500.0 if calibrate == "volume" else None,
                      lo=0.0, lo_open=True, unit="mL", allow_none=True)
    g = t.vector3("gravity_m_s2", [0.0, 9.80665, 0.0], unit="m/s²")
    ramp_given = t.has("gravity_ramp_s")
    ramp = t.number("gravity_ramp_s", 1.0, lo=0.0, unit="s")
    reference = t.raw("gravity_reference", "ct")
    if reference not in GRAVITY_REFERENCES:
        raise GravityReferenceError(
            f"loading.gravity_reference = {reference!r}: allowed \"ct\" (the CT is the "
            "equilibrium under gravity: the cycle starts and ends at the CT) or \"unloaded\" "
            "(the CT is the unloaded geometry: gravity is ramped onto it over gravity_ramp_s)")
    t.finish()
    if ramp_given and reference == "ct":
        raise GravityReferenceError(
            f"loading.gravity_ramp_s = {ramp:g}: with gravity_reference = \"ct\" (the "
            "default: the CT already hangs under its weight) gravity is not ramped in; remove "
            "gravity_ramp_s, or set gravity_reference = \"unloaded\" to ramp gravity onto "
            "the CT geometry")
    if waveform == "csv" and not wcsv:
        raise SceneError('loading.waveform_csv: waveform = "csv" needs a CSV file with '
                         "columns time_s, pressure_Pa")
    if calibrate == "none" and amp is None and waveform != "csv":
        raise SceneError("loading.amplitude_Pa: give the peak pleural-pressure change in Pa, "
                         'or calibrate = "volume" with target_volume_ml')
    if amp is not None and amp == 0:
        raise SceneError("loading.amplitude_Pa = 0: a breath needs a nonzero pleural-pressure "
                         "change (negative inflates, e.g. -100 Pa), or use calibrate = \"volume\"")
    if calibrate != "none" and has_amp:
        raise SceneError(f"loading.amplitude_Pa = {amp}: exclusive with calibrate = "
                         f'"{calibrate}" (the calibration chooses the amplitude)')
    if calibrate == "volume" and target is None:
        raise SceneError('loading.target_volume_ml: calibrate = "volume" needs the tidal '
                         "volume change in mL")
    if calibrate == "phases" and not volume.two_phases:
        raise SceneError('loading.calibrate = "phases": needs two phases (volume.source = '
                         '"4dct" or "phantom", or a [volume.synthetic_motion] of the CT)')
    return LoadingSpec(waveform, wcsv, amp, calibrate, target, g, ramp, reference)


def _parse_constraints(t: _Table) -> ConstraintsSpec:
    anchors = t.strings("anchors", ["apex", "hilum"], choices=("apex", "hilum"))
    kcw = t.number("chest_wall_stiffness_Pa_per_mm", 50.0, lo=0.0, lo_open=True,
                   unit="Pa/mm")
    faces = t.string("chest_wall_faces", "costal", choices=("costal", "all"))
    springs = t.string("chest_wall_springs", "normal", choices=("normal", "axis"))
    t.finish()
    return ConstraintsSpec(anchors, kcw, faces, springs)


def _parse_effects(t: _Table) -> EffectsSpec:
    defaults = EffectsSpec()
    effects = EffectsSpec(**{e: t.tristate(e, getattr(defaults, e)) for e in EFFECTS})
    t.finish()
    return effects


def _parse_solver(t: _Table) -> SolverSpec:
    """``[solver]``: every tolerance under one rule; ``newton_rtol`` defaults to ``rtol``."""
    d = SolverSpec()
    method = t.string("method", d.method, choices=SOLVER_METHODS)
    rtol = _tolerance(t, "rtol", d.rtol)
    solver = SolverSpec(
        method, rtol, t.integer("maxiter", d.maxiter, lo=1),
        newton_rtol=_tolerance(t, "newton_rtol", rtol),
        inverse_rtol=_tolerance(t, "inverse_rtol", d.inverse_rtol),
        inverse_ftol=_tolerance(t, "inverse_ftol", d.inverse_ftol),
        fusion_rtol=_tolerance(t, "fusion_rtol", d.fusion_rtol),
        fusion_maxiter=t.integer("fusion_maxiter", d.fusion_maxiter, lo=1),
        calibration_rtol=_tolerance(t, "calibration_rtol", d.calibration_rtol),
        calibration_maxiter=t.integer("calibration_maxiter", d.calibration_maxiter, lo=1))
    t.finish()
    return solver


def _parse_output(t: _Table) -> OutputSpec:
    output = OutputSpec(t.boolean("fields", True), t.boolean("movie", True),
                        t.boolean("landmarks", True))
    t.finish()
    return output


def _parse_synthetic(vol: _Table, source: str) -> SyntheticMotionSpec | None:
    if not vol.has("synthetic_motion"):
        vol.used.add("synthetic_motion")
        return None
    if source != "ct":
        raise SceneError(f'[volume.synthetic_motion]: synthesises a second phase of one CT; '
                         f'needs volume.source = "ct" (got {source!r})')
    t = _Table(vol.raw("synthetic_motion", {}), "volume.synthetic_motion")
    d = SyntheticMotionSpec()
    model = t.raw("model", d.model)
    why = {"mechanical": "voxlung's own mechanics made that motion, and the chain would judge "
                         "the model on its own forward model",
           "random": "volume-neutral (about 0 mL), no breath to calibrate to"}
    if model in why:
        raise t.bad("model", model, f"{why[model]}; allowed: "
                     f"{', '.join(map(repr, BREATHING_MODELS))}")
    model = t.string("model", d.model, choices=BREATHING_MODELS)
    spec = SyntheticMotionSpec(
        model, t.number("base_motion_mm", d.base_motion_mm, lo=0.0, hi=40.0, lo_open=True,
                        unit="mm"),
        t.boolean("density_change", d.density_change),
        t.number("noise_hu", d.noise_hu, lo=0.0, hi=500.0, unit="HU"),
        t.integer("seed", d.seed, lo=0),
        t.integer("landmarks", d.landmarks, lo=10, hi=10000),
        t.integer("coarsen", d.coarsen, lo=1, hi=8),
        t.integer("source_coarsen", d.source_coarsen, lo=1, hi=8))
    t.finish()
    return spec


def _parse_chain(top: _Table, volume: VolumeSpec) -> ChainSpec | None:
    if not any(top.has(k) for k in CHAIN_SECTIONS):
        for k in CHAIN_SECTIONS:
            top.used.add(k)
        return None
    if not volume.two_phases:
        raise SceneError('[registration]/[fusion]/[inverse]: the chain registers two phases; '
                         'volume.source = "ct" has one (use "4dct" or "phantom", or add a '
                         '[volume.synthetic_motion] table)')
    d = ChainSpec()
    t = _sub(top, "registration")
    preset = t.string("preset", d.registration_preset, choices=("fast", "default", "accurate"))
    sliding = t.boolean("sliding", d.sliding)
    t.finish()
    t = _sub(top, "fusion")
    alpha = _number_or_choice(t, "alpha", AUTO, (AUTO,), lo=0.0, unit="(dimensionless)")
    rule = t.string("alpha_rule", AUTO, choices=(AUTO, "gcv", "lcurve", "discrepancy"))
    noise = _number_or_choice(t, "noise_mm", AUTO, (AUTO,), lo=0.0, lo_open=True, unit="mm")
    beta = t.number("beta_mm2", d.fusion_beta_mm2, lo=0.0, unit="mm²")
    conf = t.boolean("confidence", d.fusion_confidence)
    t.finish()
    t = _sub(top, "inverse")
    enabled = t.boolean("enabled", True)
    coarsen = t.integer("coarsen", d.inverse_coarsen, lo=1, hi=8)
    stages = t.strings("stages", list(d.inverse_stages), choices=STAGES)
    if not stages:
        raise t.bad("stages", [], "give at least one of " + ", ".join(f'"{s}"' for s in STAGES))
    block = t.integer("block", d.inverse_block, lo=2, hi=64)
    maxiter = t.integer("maxiter", d.inverse_maxiter, lo=1, hi=1000)
    reg = t.string("regularisation", d.inverse_regularisation, choices=("h1", "tv"))
    w = _number_or_choice(t, "reg_weight", AUTO, (AUTO,), lo=0.0, unit="(dimensionless)")
    unc = t.boolean("uncertainty", d.inverse_uncertainty)
    unc_rank = t.integer("uncertainty_rank", d.inverse_uncertainty_rank, lo=1, hi=500)
    if unc and not enabled:
        raise t.bad("uncertainty", True, "the posterior of E needs the inverse: set "
                    "enabled = true or uncertainty = false")
    t.finish()
    t = _sub(top, "validation")
    layers = t.integer("si_layers", d.validation_layers, lo=1, hi=50)
    t.finish()
    return ChainSpec(preset, sliding, alpha, rule, noise, beta, conf, enabled, coarsen, stages,
                     block, maxiter, reg, w, layers, inverse_uncertainty=unc,
                     inverse_uncertainty_rank=unc_rank)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file (paths inside resolve against its folder).

    Raises
    ------
    SceneError
        The file is missing, not TOML, or a key is invalid (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file (write one with `voxlung scene init "
                         f"{path}`)")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not a valid TOML file: {exc}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a UTF-8 text file") from None
    try:
        return parse_scene(data, base_dir=path.resolve().parent)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None


def loads_scene(text: str, *, base_dir: str | Path = ".") -> Scene:
    """Parse and validate a scene from TOML text (paths resolve against ``base_dir``)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"not valid TOML: {exc}") from None
    return parse_scene(data, base_dir=base_dir)
