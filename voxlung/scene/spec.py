"""Scenes: a typed, validated declaration of what to simulate (DESIGN §6).

A scene is a small TOML file naming the volume, the labels, the material, the
loads, the constraints, the physical effects to include, the time axis, the
solver and the outputs. :func:`load_scene` reads it into frozen dataclasses
and validates every key on load: an error names the key, the value it got and
what is allowed; unknown keys are errors (a typo never silently drops a
setting). :func:`scene_template` writes a commented template
(``voxlung scene init``).

Units in a scene file are those of the public surface, written into the key
names where they could be mistaken: ``*_Pa``, ``*_mm``, ``*_ml``, ``*_s``,
``*_kg_m3``, ``*_m2``, ``*_Pa_s``, ``*_Pa_per_mm``, ``*_m_s2``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxlung.errors import InputError

try:  # Python ≥ 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["Scene", "VolumeSpec", "SyntheticMotionSpec", "LabelsSpec", "MaterialSpec",
           "LoadingSpec", "ConstraintsSpec", "EffectsSpec", "TimeSpec", "SolverSpec", "OutputSpec",
           "ChainSpec", "load_scene", "loads_scene", "parse_scene", "scene_template",
           "SceneError", "EFFECTS", "HU_PRESETS", "CHAIN_SECTIONS"]


class SceneError(InputError):
    """A scene file or declaration is invalid (names the key, the value, what is allowed)."""


#: the physical effects a scene switches on or off (DESIGN §6)
EFFECTS = ("heterogeneity", "gravity", "chest_wall", "poroelastic", "nonlinear_geometry",
           "inertia")

#: HU → Young's modulus rules: ``E = E_ref · (ρ/ρ_ref)^n`` with ``ρ = HU + 1000`` kg/m³
#: (clipped to ``[rho_min, rho_max]``), then clipped to ``[E_min, E_max]`` Pa.
#: ``"gibson-ashby"``: open-cell foam scaling (n = 2) of alveolar parenchyma, 1 kPa at
#: 250 kg/m³ (HU ≈ −750); ``"linear"``: n = 1; ``"seed"``: n = 2 with the seed study's
#: reported range (E from ~0.1 to ~10 kPa across the lung).
HU_PRESETS: dict[str, dict[str, float]] = {
    "gibson-ashby": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 250.0, "n": 2.0, "E_min_Pa": 50.0,
                     "E_max_Pa": 1.0e5, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
    "linear": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 250.0, "n": 1.0, "E_min_Pa": 50.0,
               "E_max_Pa": 1.0e5, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
    "seed": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 200.0, "n": 2.0, "E_min_Pa": 100.0,
             "E_max_Pa": 1.0e4, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
}

_AUTO = "auto"


# ------------------------------------------------------------------ sections
@dataclass(frozen=True)
class SyntheticMotionSpec:
    """A second phase synthesised from a single CT by a known breathing motion
    (``[volume.synthetic_motion]``, :func:`voxlung.phantom.breath.breath_pair`): the CT is taken as
    end-inhale (phase 0), the synthetic phase is its exhale (phase 1, the reference). The
    motion is independent of voxlung's mechanics, so the chain's landmark errors are against
    a truth the model did not make.

    Attributes
    ----------
    model : {"analytic", "large"}
        :data:`voxlung.phantom.breath.BREATHING_MODELS` (the phantom's analytic breathing fitted
        to the CT's lungs, or a steeper profile with asymmetry and shear).
    base_motion_mm : float
        The model's amplitude, the diaphragm excursion, mm.
    density_change : bool
        The exhaled lung's HU follow mass preservation.
    noise_hu : float
        Independent CT noise added to each phase, HU (σ).
    seed : int
        Seeds the motion and the noise.
    landmarks : int
        Number of validation landmarks (lung points with their exact motion).
    coarsen : int
        The phases' lattice: the warp's source lattice block-averaged by this (the warp is
        made on the finer source lattice, so the synthetic phase is not a warp on the lattice
        that is registered).
    source_coarsen : int
        The warp's source lattice: the CT block-averaged by this first (1: the CT's own
        lattice; 2 halves the cost of the synthesis and the resolution, for tests).
    """

    model: str = "analytic"
    base_motion_mm: float = 15.0
    density_change: bool = True
    noise_hu: float = 15.0
    seed: int = 0
    landmarks: int = 300
    coarsen: int = 2
    source_coarsen: int = 1


@dataclass(frozen=True)
class VolumeSpec:
    """Which images the scene models.

    Attributes
    ----------
    source : {"phantom", "ct", "4dct"}
    size : {"tiny", "quick", "full"}
        Phantom size (``source = "phantom"``; "tiny" is the 5-mm phantom for tests).
    seed : int
        Phantom seed.
    ct : str or None
        One CT (NIfTI/NRRD/MHA file or DICOM folder), HU (``source = "ct"``).
    phases : tuple of str
        4DCT phase files or DICOM folders, in phase order (``source = "4dct"``).
    reference_phase : int
        Index of the end-exhale (reference) phase: the model lives on its grid.
    inhale_phase : int
        Index of the end-inhale phase (for calibration to the phases' volume change).
    synthetic_motion : SyntheticMotionSpec or None
        ``source = "ct"`` only: a synthetic exhale phase (1) of the CT (0) with a known motion.
    """

    source: str = "phantom"
    size: str = "quick"
    seed: int = 0
    ct: str | None = None
    phases: tuple[str, ...] = ()
    reference_phase: int = 5
    inhale_phase: int = 0
    synthetic_motion: SyntheticMotionSpec | None = None

    @property
    def two_phases(self) -> bool:
        """The volume has a reference and an inhale phase (phantom, 4DCT, synthetic)."""
        return self.source != "ct" or self.synthetic_motion is not None


@dataclass(frozen=True)
class LabelsSpec:
    """Where the lung mask and the anchor regions come from.

    Attributes
    ----------
    source : {"auto", "file"}
        ``"auto"``: the phantom's labels, or HU segmentation (:mod:`voxlung.segment`) of the
        reference CT. ``"file"``: a label image on the reference grid.
    file : str or None
        Label image (``source = "file"``).
    lung_values : tuple of int
        Label values that form the lungs in ``file``.
    regions_file : str or None
        Label image of anchor regions (1 apex, 2 hilum) for ``source = "file"``.
    """

    source: str = "auto"
    file: str | None = None
    lung_values: tuple[int, ...] = (1, 2)
    regions_file: str | None = None


@dataclass(frozen=True)
class MaterialSpec:
    """Young's modulus, Poisson's ratio, densities and the air-flow parameters.

    Attributes
    ----------
    E : float or {"phantom", "hu-rule", "map"}
        A constant (Pa), the phantom's truth, an HU rule (:data:`HU_PRESETS`) or a map file.
    E_preset : str
        Preset of the HU rule.
    E_map : str or None
        Image of E in Pa on the reference grid (``E = "map"``).
    nu : float
        Poisson's ratio, ``-1 < ν < 0.5``.
    density : float or {"hu", "phantom"}
        Mass density of the lung, kg/m³: a constant, ``ρ = HU + 1000`` from the reference CT,
        or the phantom's.
    permeability_m2, air_viscosity_Pa_s, porosity, air_density_kg_m3 : float
        Darcy flow of air in the parenchyma (DESIGN §3; used by the poroelastic effect and by
        its "auto" decision).
    """

    E: float | str = "phantom"
    E_preset: str = "gibson-ashby"
    E_map: str | None = None
    nu: float = 0.35
    density: float | str = "hu"
    permeability_m2: float = 1.0e-5
    air_viscosity_Pa_s: float = 1.83e-5
    porosity: float = 0.99
    air_density_kg_m3: float = 1.205


@dataclass(frozen=True)
class LoadingSpec:
    """Pleural-pressure waveform and gravity.

    Attributes
    ----------
    waveform : {"seed", "sinusoid", "csv"}
        Shape of the pleural-pressure change over one breath, normalised to peak 1:
        ``"seed"`` — inhale over ``time.inhale_s`` (half-cosine rise), exhale over the rest
        (half-cosine fall); ``"sinusoid"`` — ``(1 − cos 2πt/T)/2``; ``"csv"`` — a measured
        series (``waveform_csv``: columns time_s, pressure_Pa; used as given, not normalised,
        unless calibrated).
    waveform_csv : str or None
    amplitude_Pa : float or None
        Peak pleural-pressure change, Pa (negative: a drop that inflates). Exclusive with
        calibration.
    calibrate : {"none", "volume", "phases"}
        ``"volume"``: choose the amplitude so the lung volume changes by ``target_volume_ml``;
        ``"phases"``: by the volume change between ``volume.reference_phase`` and
        ``volume.inhale_phase`` of the 4DCT (segmented).
    target_volume_ml : float or None
        Tidal volume for ``calibrate = "volume"``, mL (> 0).
    gravity_m_s2 : tuple of 3 floats
        Gravitational acceleration, LPS, m/s²; supine (0, 9.80665, 0) (posterior).
    gravity_ramp_s : float
        Gravity ramps in linearly over this time (s).
    """

    waveform: str = "seed"
    waveform_csv: str | None = None
    amplitude_Pa: float | None = None
    calibrate: str = "volume"
    target_volume_ml: float | None = 500.0
    gravity_m_s2: tuple[float, float, float] = (0.0, 9.80665, 0.0)
    gravity_ramp_s: float = 1.0


@dataclass(frozen=True)
class ConstraintsSpec:
    """Anchors and chest-wall support.

    Attributes
    ----------
    anchors : tuple of str
        Region names clamped (u = 0): ``"apex"``, ``"hilum"``.
    chest_wall_stiffness_Pa_per_mm : float
        Normal springs on the pleural surface (an elastic foundation), Pa/mm (> 0), used when
        the ``chest_wall`` effect is on.
    chest_wall_faces : {"costal", "all"}
        ``"costal"``: springs on the pleura facing the ribs — every lung surface voxel except
        those facing inferior (the diaphragm, which moves with the breath rather than holding
        the lung); ``"all"``: the whole pleural surface.
    chest_wall_springs : {"normal", "axis"}
        ``"normal"`` (default): one spring per pleural node along the smoothed outward normal
        (``k A n nᵀ``), so the lung slides along the wall; ``"axis"``: a spring along the
        axis of each exposed voxel face (the scheme before; on the staircase pleura it also
        resists sliding). See ``MechanicsProblem.support_mode``.
    """

    anchors: tuple[str, ...] = ("apex", "hilum")
    chest_wall_stiffness_Pa_per_mm: float = 50.0
    chest_wall_faces: str = "costal"
    chest_wall_springs: str = "normal"


@dataclass(frozen=True)
class EffectsSpec:
    """Each effect is ``True``, ``False`` or ``"auto"`` (decided from dimensionless numbers)."""

    heterogeneity: bool | str = _AUTO
    gravity: bool | str = True
    chest_wall: bool | str = _AUTO
    poroelastic: bool | str = _AUTO
    nonlinear_geometry: bool | str = _AUTO
    inertia: bool | str = _AUTO

    def requested(self) -> dict[str, bool | str]:
        return {name: getattr(self, name) for name in EFFECTS}


@dataclass(frozen=True)
class TimeSpec:
    """The breathing cycle's time axis (s).

    Attributes
    ----------
    period_s : float
        Breathing period.
    inhale_s : float
        Inhalation time of the ``"seed"`` waveform (< period).
    dt_s : float
        Output interval (> 0, ≤ period).
    cycles : int
        Number of cycles (≥ 1).
    output_times_s : tuple of float
        Explicit output times (s, increasing, within ``[0, cycles · period]``) instead of
        every ``dt_s``; empty: every ``dt_s``.
    """

    period_s: float = 5.0
    inhale_s: float = 2.0
    dt_s: float = 0.1
    cycles: int = 1
    output_times_s: tuple[float, ...] = ()

    def times(self) -> np.ndarray:
        """The output times, s."""
        from voxlung.scene.breathing import output_times

        if self.output_times_s:
            return np.asarray(self.output_times_s, dtype=np.float64)
        return output_times(self.period_s, self.dt_s, self.cycles)


@dataclass(frozen=True)
class SolverSpec:
    """Linear solver: method (``"gmg"``, ``"amg"``, ``"jacobi"``, ``"direct"``), tolerance."""

    method: str = "gmg"
    rtol: float = 1e-8
    maxiter: int = 500


@dataclass(frozen=True)
class OutputSpec:
    """What the run folder gets.

    Attributes
    ----------
    fields : bool
        Displacement fields at every output time into ``cycle.h5`` (chunked, compressed).
    movie : bool
        An MP4 of coronal and axial slices over the cycle (OpenCV).
    landmarks : bool
        Landmark trajectories (phantom truth landmarks) over the cycle.
    """

    fields: bool = True
    movie: bool = True
    landmarks: bool = True


@dataclass(frozen=True)
class ChainSpec:
    """The end-to-end chain (DESIGN §5, §7), present when a scene has any of the sections
    ``[registration]``, ``[fusion]``, ``[inverse]``, ``[validation]``: the reference and
    inhale phases are registered, the forward model with a homogeneous E₀ is calibrated to
    the registered volume change, model and registration are fused, the Young's modulus E*
    is estimated from the fused field, and model, registration, fused field and the model
    with E* are validated on the landmarks.

    Attributes
    ----------
    registration_preset : {"fast", "default", "accurate"}
        :data:`voxlung.registration.PRESETS`.
    sliding : bool
        Smoothness inside and outside the lungs separately (sliding at the pleura).
    fusion_alpha : float or "auto"
        Data weight α of the fusion (dimensionless), or chosen by ``fusion_alpha_rule``.
    fusion_alpha_rule : {"auto", "gcv", "lcurve", "discrepancy"}
        "auto": the discrepancy principle with ``fusion_noise_mm``
        (:func:`voxlung.pipeline.chain.registration_noise_mm`); the rule runs on the exact spectral
        solve (τ ≡ 1).
    fusion_noise_mm : float or "auto"
        The registration's expected error per component, mm (discrepancy rule); "auto": a
        tenth of the mean voxel size.
    fusion_beta_mm2 : float
        Smoothness weight β of the correction, mm².
    fusion_confidence : bool
        Solve the final fused field with the registration's confidence τ in the lungs (CG;
        else τ ≡ 1 over the box, the exact spectral solve).
    inverse : bool
        Estimate E* (off: the chain stops after the fusion).
    inverse_coarsen : int
        The inverse runs on a lattice this many times coarser than the CT's (data block-
        averaged onto it; E* is carried back to the CT lattice for the forward run).
    inverse_stages : tuple of str
        Parameter grids, coarse → fine: ``"regions"``, ``"blocks"``, ``"voxels"``.
    inverse_block : int
        Voxels per block edge of the ``"blocks"`` stage (on the inverse lattice).
    inverse_maxiter : int
        L-BFGS-B iterations per stage.
    inverse_regularisation : {"h1", "tv"}
    inverse_reg_weight : float or "auto"
    validation_layers : int
        SI layers per lung of the landmark tables.
    """

    registration_preset: str = "default"
    sliding: bool = True
    fusion_alpha: float | str = _AUTO
    fusion_alpha_rule: str = _AUTO
    fusion_noise_mm: float | str = _AUTO
    fusion_beta_mm2: float = 4.0
    fusion_confidence: bool = False
    inverse: bool = True
    inverse_coarsen: int = 2
    inverse_stages: tuple[str, ...] = ("regions", "blocks", "voxels")
    inverse_block: int = 4
    inverse_maxiter: int = 30
    inverse_regularisation: str = "h1"
    inverse_reg_weight: float | str = _AUTO
    validation_layers: int = 5


CHAIN_SECTIONS = ("registration", "fusion", "inverse", "validation")


@dataclass(frozen=True)
class Scene:
    """A complete scene declaration (immutable; change it with :func:`dataclasses.replace`)."""

    name: str = "scene"
    description: str = ""
    volume: VolumeSpec = field(default_factory=VolumeSpec)
    labels: LabelsSpec = field(default_factory=LabelsSpec)
    material: MaterialSpec = field(default_factory=MaterialSpec)
    loading: LoadingSpec = field(default_factory=LoadingSpec)
    constraints: ConstraintsSpec = field(default_factory=ConstraintsSpec)
    effects: EffectsSpec = field(default_factory=EffectsSpec)
    time: TimeSpec = field(default_factory=TimeSpec)
    solver: SolverSpec = field(default_factory=SolverSpec)
    output: OutputSpec = field(default_factory=OutputSpec)
    base_dir: str = "."
    chain: ChainSpec | None = None

    def path(self, p: str | None) -> Path | None:
        """A path of the scene file, resolved against the scene file's folder;
        ``"data:NAME"`` names a sample-data file (:mod:`voxlung.io.datasets`)."""
        if p is None:
            return None
        if p.startswith("data:"):
            from voxlung.io.datasets import data_dirs, find_data_file

            found = find_data_file(p[5:])
            if found is None:
                raise SceneError(f"{p!r}: sample data file {p[5:]!r} is not on this machine "
                                 f"(looked in {', '.join(map(str, data_dirs()))}; set "
                                 "$VOXLUNG_DATA)")
            return found
        q = Path(p)
        return q if q.is_absolute() else Path(self.base_dir) / q

    def with_effects(self, **changes) -> Scene:
        """The same scene with some effects changed (``gravity=False``)."""
        for k in changes:
            if k not in EFFECTS:
                raise SceneError(f"effects.{k}: unknown effect; allowed: {', '.join(EFFECTS)}")
        return dataclasses.replace(self, effects=dataclasses.replace(self.effects, **changes))

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("base_dir")
        return d


# ------------------------------------------------------------------ validation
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

    def _bad(self, k: str, v, allowed: str) -> SceneError:
        return SceneError(f"{self.key(k)} = {v!r}: {allowed}")

    def string(self, k, default, *, choices: Sequence[str] | None = None):
        v = self.raw(k, default)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self._bad(k, v, "expected a string" + (
                f", one of {', '.join(map(repr, choices))}" if choices else ""))
        if choices is not None and v not in choices:
            raise self._bad(k, v, f"allowed: {', '.join(map(repr, choices))}")
        return v

    def number(self, k, default, *, lo=None, hi=None, lo_open=False, hi_open=False,
               unit: str = "", allow_none: bool = False):
        v = self.raw(k, default)
        if v is None and allow_none:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self._bad(k, v, f"expected a number{' in ' + unit if unit else ''}")
        v = float(v)
        if not math.isfinite(v):
            raise self._bad(k, v, "must be finite")
        rng = _range_text(lo, hi, lo_open, hi_open, unit)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self._bad(k, v, f"allowed: {rng}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise self._bad(k, v, f"allowed: {rng}")
        return v

    def integer(self, k, default, *, lo=None, hi=None):
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self._bad(k, v, "expected an integer")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self._bad(k, v, f"allowed: {_range_text(lo, hi, False, False, '')}")
        return v

    def boolean(self, k, default):
        v = self.raw(k, default)
        if not isinstance(v, bool):
            raise self._bad(k, v, "expected true or false")
        return v

    def tristate(self, k, default):
        v = self.raw(k, default)
        if isinstance(v, bool) or v == _AUTO:
            return v
        raise self._bad(k, v, 'allowed: true, false or "auto"')

    def strings(self, k, default, *, choices=None):
        v = self.raw(k, default)
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, (list, tuple)) or not all(isinstance(s, str) for s in v):
            raise self._bad(k, v, "expected a list of strings")
        if choices is not None:
            for s in v:
                if s not in choices:
                    raise self._bad(k, v, f"{s!r} is not allowed; allowed: "
                                          f"{', '.join(map(repr, choices))}")
        return tuple(v)

    def integers(self, k, default):
        v = self.raw(k, default)
        if not isinstance(v, (list, tuple)) or not all(
                isinstance(s, int) and not isinstance(s, bool) for s in v):
            raise self._bad(k, v, "expected a list of integers")
        return tuple(v)

    def vector3(self, k, default, unit=""):
        v = self.raw(k, default)
        if (not isinstance(v, (list, tuple)) or len(v) != 3 or not all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s)
                for s in v)):
            raise self._bad(k, v, f"expected three finite numbers [x, y, z]"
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
            raise t._bad(k, v, f"a number in {unit} or one of {', '.join(map(repr, choices))}")
        return v
    t.used.discard(k)
    return t.number(k, default, lo=lo, lo_open=lo_open, unit=unit)


def parse_scene(data: Mapping, *, base_dir: str | Path = ".") -> Scene:
    """Build a validated :class:`Scene` from a mapping (a parsed TOML document).

    Raises
    ------
    SceneError
        Naming the key, the value and what is allowed.
    """
    top = _Table(data, "")
    meta = _sub(top, "scene")
    name = meta.string("name", "scene")
    description = meta.string("description", "") or ""
    meta.finish()

    t = _sub(top, "volume")
    source = t.string("source", "phantom", choices=("phantom", "ct", "4dct"))
    size = t.string("size", "quick", choices=("tiny", "quick", "full"))
    seed = t.integer("seed", 0, lo=0)
    ct = t.string("ct", None)
    phases = t.strings("phases", [])
    synth = _parse_synthetic(t, source)
    ref = t.integer("reference_phase", 5 if source == "phantom" else 1 if synth else 0, lo=0)
    inh = t.integer("inhale_phase", 0, lo=0)
    t.finish()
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
    volume = VolumeSpec(source, size, seed, ct, phases, ref, inh, synth)

    t = _sub(top, "labels")
    labels = LabelsSpec(t.string("source", "auto", choices=("auto", "file")),
                        t.string("file", None), t.integers("lung_values", [1, 2]),
                        t.string("regions_file", None))
    t.finish()
    if labels.source == "file" and not labels.file:
        raise SceneError('labels.file: source = "file" needs a label image (file = "path")')
    if labels.source == "file" and synth is not None:
        raise SceneError('labels.source = "file": with [volume.synthetic_motion] the phases '
                         'live on a cropped, coarsened lattice and the reference is the '
                         'synthetic phase; the lungs are segmented from it (source = "auto")')

    t = _sub(top, "material")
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
    t.finish()
    if E == "map" and not E_map:
        raise SceneError('material.E_map: E = "map" needs an image of E in Pa (E_map = "path")')
    if source != "phantom" and "phantom" in (E, density):
        raise SceneError(f'material: E/density = "phantom" needs volume.source = "phantom" '
                         f"(got {source!r}); use a number, \"hu-rule\"/\"hu\" or a map")
    material = MaterialSpec(E, preset, E_map, nu, density, k, mu, phi, rho_f)

    t = _sub(top, "time")
    period = t.number("period_s", 5.0, lo=0.0, lo_open=True, unit="s")
    inhale = t.number("inhale_s", min(2.0, 0.4 * period), lo=0.0, hi=period, lo_open=True,
                      hi_open=True, unit="s")
    dt = t.number("dt_s", 0.1, lo=0.0, hi=period, lo_open=True, unit="s")
    cycles = t.integer("cycles", 1, lo=1, hi=100)
    outs = t.raw("output_times_s", [])
    if (not isinstance(outs, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in outs)):
        raise t._bad("output_times_s", outs, "expected a list of finite times in s")
    outs = tuple(float(v) for v in outs)
    if outs and (outs[0] < 0 or outs[-1] > cycles * period or any(
            b <= a for a, b in zip(outs[:-1], outs[1:], strict=True))):
        raise t._bad("output_times_s", list(outs), f"times must increase within [0, "
                                                   f"{cycles * period:g}] s (cycles × period)")
    t.finish()
    if not outs:
        n = round(cycles * period / dt)
        if abs(n * dt - cycles * period) > 1e-9 * period:
            raise SceneError(f"time.dt_s = {dt}: does not divide the cycle ({cycles} × "
                             f"{period} s) into whole steps; choose a divisor or give "
                             "output_times_s")
    time = TimeSpec(period, inhale, dt, cycles, outs)

    t = _sub(top, "loading")
    waveform = t.string("waveform", "seed", choices=("seed", "sinusoid", "csv"))
    wcsv = t.string("waveform_csv", None)
    has_amp = t.has("amplitude_Pa")
    amp = t.number("amplitude_Pa", None, unit="Pa", allow_none=True)
    calibrate = t.string("calibrate", "none" if has_amp else "volume",
                         choices=("none", "volume", "phases"))
    target = t.number("target_volume_ml", 500.0 if calibrate == "volume" else None,
                      lo=0.0, lo_open=True, unit="mL", allow_none=True)
    g = t.vector3("gravity_m_s2", [0.0, 9.80665, 0.0], unit="m/s²")
    ramp = t.number("gravity_ramp_s", 1.0, lo=0.0, unit="s")
    t.finish()
    if waveform == "csv" and not wcsv:
        raise SceneError('loading.waveform_csv: waveform = "csv" needs a CSV file with '
                         "columns time_s, pressure_Pa")
    if calibrate == "none" and amp is None and waveform != "csv":
        raise SceneError("loading.amplitude_Pa: give the peak pleural-pressure change in Pa, "
                         'or calibrate = "volume" with target_volume_ml')
    if calibrate != "none" and has_amp:
        raise SceneError(f"loading.amplitude_Pa = {amp}: exclusive with calibrate = "
                         f'"{calibrate}" (the calibration chooses the amplitude)')
    if calibrate == "volume" and target is None:
        raise SceneError('loading.target_volume_ml: calibrate = "volume" needs the tidal '
                         "volume change in mL")
    if calibrate == "phases" and not volume.two_phases:
        raise SceneError('loading.calibrate = "phases": needs two phases (volume.source = '
                         '"4dct" or "phantom", or a [volume.synthetic_motion] of the CT)')
    loading = LoadingSpec(waveform, wcsv, amp, calibrate, target, g, ramp)

    t = _sub(top, "constraints")
    anchors = t.strings("anchors", ["apex", "hilum"], choices=("apex", "hilum"))
    kcw = t.number("chest_wall_stiffness_Pa_per_mm", 50.0, lo=0.0, lo_open=True,
                   unit="Pa/mm")
    faces = t.string("chest_wall_faces", "costal", choices=("costal", "all"))
    springs = t.string("chest_wall_springs", "normal", choices=("normal", "axis"))
    t.finish()
    constraints = ConstraintsSpec(anchors, kcw, faces, springs)

    t = _sub(top, "effects")
    defaults = EffectsSpec()
    effects = EffectsSpec(**{e: t.tristate(e, getattr(defaults, e)) for e in EFFECTS})
    t.finish()

    t = _sub(top, "solver")
    solver = SolverSpec(t.string("method", "gmg", choices=("gmg", "amg", "jacobi", "direct")),
                        t.number("rtol", 1e-8, lo=0.0, hi=0.1, lo_open=True),
                        t.integer("maxiter", 500, lo=1))
    t.finish()

    t = _sub(top, "output")
    output = OutputSpec(t.boolean("fields", True), t.boolean("movie", True),
                        t.boolean("landmarks", True))
    t.finish()
    chain = _parse_chain(top, volume)
    top.finish()
    return Scene(name, description, volume, labels, material, loading, constraints, effects,
                 time, solver, output, str(base_dir), chain)


def _parse_synthetic(vol: _Table, source: str) -> SyntheticMotionSpec | None:
    if not vol.has("synthetic_motion"):
        vol.used.add("synthetic_motion")
        return None
    if source != "ct":
        raise SceneError(f'[volume.synthetic_motion]: synthesises a second phase of one CT; '
                         f'needs volume.source = "ct" (got {source!r})')
    from voxlung.phantom.breath import BREATHING_MODELS

    t = _Table(vol.raw("synthetic_motion", {}), "volume.synthetic_motion")
    d = SyntheticMotionSpec()
    model = t.raw("model", d.model)
    why = {"mechanical": "voxlung's own mechanics made that motion, and the chain would judge "
                         "the model on its own forward model",
           "random": "volume-neutral (about 0 mL), no breath to calibrate to"}
    if model in why:
        raise t._bad("model", model, f"{why[model]}; allowed: "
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
    alpha = _number_or_choice(t, "alpha", _AUTO, (_AUTO,), lo=0.0, unit="(dimensionless)")
    rule = t.string("alpha_rule", _AUTO, choices=(_AUTO, "gcv", "lcurve", "discrepancy"))
    noise = _number_or_choice(t, "noise_mm", _AUTO, (_AUTO,), lo=0.0, lo_open=True, unit="mm")
    beta = t.number("beta_mm2", d.fusion_beta_mm2, lo=0.0, unit="mm²")
    conf = t.boolean("confidence", d.fusion_confidence)
    t.finish()
    t = _sub(top, "inverse")
    enabled = t.boolean("enabled", True)
    coarsen = t.integer("coarsen", d.inverse_coarsen, lo=1, hi=8)
    stages = t.strings("stages", list(d.inverse_stages),
                       choices=("regions", "blocks", "voxels"))
    if not stages:
        raise t._bad("stages", [], 'give at least one of "regions", "blocks", "voxels"')
    block = t.integer("block", d.inverse_block, lo=2, hi=64)
    maxiter = t.integer("maxiter", d.inverse_maxiter, lo=1, hi=1000)
    reg = t.string("regularisation", d.inverse_regularisation, choices=("h1", "tv"))
    w = _number_or_choice(t, "reg_weight", _AUTO, (_AUTO,), lo=0.0, unit="(dimensionless)")
    t.finish()
    t = _sub(top, "validation")
    layers = t.integer("si_layers", d.validation_layers, lo=1, hi=50)
    t.finish()
    return ChainSpec(preset, sliding, alpha, rule, noise, beta, conf, enabled, coarsen, stages,
                     block, maxiter, reg, w, layers)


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


def scene_template() -> str:
    """A commented scene file with every key at its default (``voxlung scene init``)."""
    return _TEMPLATE


_TEMPLATE = '''\
# voxlung scene: what to simulate. Every key is optional; shown are the defaults.
# Units are in the key names (Pa, mm, mL, s, kg_m3, m2, Pa_s, Pa_per_mm, m_s2).
# Each effect is true, false or "auto"; `voxlung effects THIS.toml` shows the decisions.

[scene]
name = "my scene"
description = ""

[volume]
source = "phantom"          # "phantom" (embedded synthetic 4DCT) | "ct" | "4dct"
size = "quick"              # phantom: "tiny" (5 mm) | "quick" (2.5 mm) | "full" (1 x 1 x 2.5 mm)
seed = 0                    # phantom seed
# ct = "ct.nii.gz"          # source = "ct": one CT (file or DICOM folder), HU
# phases = ["p00.nii.gz", "p50.nii.gz"]   # source = "4dct": phase images
reference_phase = 5         # end-exhale: the model lives on this phase's grid
inhale_phase = 0            # end-inhale (calibrate = "phases")
# [volume.synthetic_motion]  # source = "ct": a synthetic exhale phase (1) of the CT (0, taken
# model = "analytic"         # as end-inhale) by a known motion independent of the model:
# base_motion_mm = 15.0      #   "analytic" | "large"; diaphragm excursion, mm
# density_change = true      # exhaled lung HU follow mass preservation
# noise_hu = 15.0            # CT noise added to each phase (sigma)
# seed = 0
# landmarks = 300            # validation landmarks with their exact motion
# coarsen = 2                # the phases' lattice: the warp's source block-averaged by this
# source_coarsen = 1         # the warp's source: the CT block-averaged by this first

[labels]
source = "auto"             # "auto": phantom labels or HU segmentation | "file"
# file = "labels.nii.gz"    # label image on the reference grid
lung_values = [1, 2]        # label values that form the lungs
# regions_file = "regions.nii.gz"   # anchor regions: 1 apex, 2 hilum

[material]
E = "phantom"               # a number (Pa) | "phantom" | "hu-rule" | "map"
E_preset = "gibson-ashby"   # hu-rule preset: "gibson-ashby" | "linear" | "seed"
# E_map = "E.nii.gz"        # E = "map": Young's modulus image, Pa
nu = 0.35                   # Poisson's ratio (-1 < nu <= 0.499)
density = "phantom"         # a number (kg/m3) | "hu" (rho = HU + 1000) | "phantom"
permeability_m2 = 1e-5      # Darcy permeability of parenchyma
air_viscosity_Pa_s = 1.83e-5
porosity = 0.99
air_density_kg_m3 = 1.205

[loading]
waveform = "seed"           # "seed" (inhale 2 s, exhale 3 s) | "sinusoid" | "csv"
# waveform_csv = "pressure.csv"     # columns time_s, pressure_Pa
calibrate = "volume"        # "volume" | "phases" | "none" (then give amplitude_Pa)
target_volume_ml = 500      # tidal volume change (calibrate = "volume"), mL
# amplitude_Pa = -300       # peak pleural-pressure change (negative inflates)
gravity_m_s2 = [0.0, 9.80665, 0.0]  # LPS; supine gravity points posterior (+y)
gravity_ramp_s = 1.0        # gravity ramps in over this time

[constraints]
anchors = ["apex", "hilum"] # clamped regions
chest_wall_stiffness_Pa_per_mm = 50.0   # normal springs on the pleura (chest_wall effect)
chest_wall_faces = "costal" # "costal": all but the diaphragmatic surface | "all"
chest_wall_springs = "normal"  # "normal": along the smoothed pleural normal (the lung slides
                               # along the wall) | "axis": along each voxel face's axis

[effects]
heterogeneity = "auto"      # spatially varying E (off: the lung's mean E)
gravity = true              # body force rho g
chest_wall = "auto"         # pleural springs (on with gravity: they carry the weight)
poroelastic = "auto"        # Darcy air flow coupled to the tissue
nonlinear_geometry = "auto" # large deformation
inertia = "auto"            # dynamics

[time]
period_s = 5.0
inhale_s = 2.0
dt_s = 0.1                  # output interval
cycles = 1
# output_times_s = [0.0, 2.0, 5.0]   # explicit output times instead of every dt_s

[solver]
method = "gmg"              # "gmg" | "amg" | "jacobi" | "direct"
rtol = 1e-8
maxiter = 500

[output]
fields = true               # displacement at every output time (cycle.h5)
movie = true                # MP4 of coronal and axial slices (OpenCV)
landmarks = true            # landmark trajectories (phantom)

# --- The end-to-end chain (optional: any of these sections turns it on; needs two phases).
# Registration of the reference -> inhale phase, a forward model with a homogeneous E0
# calibrated to the registered volume change, fusion, the inverse Young's modulus E*, the
# forward model with E*, and landmark tables (DESIGN 5, 7).
# [registration]
# preset = "default"        # "fast" | "default" | "accurate"
# sliding = true            # smoothness separately inside/outside the lungs
# [fusion]
# alpha = "auto"            # data weight (dimensionless) or "auto"
# alpha_rule = "auto"       # "auto" (discrepancy with noise_mm) | "gcv" | "lcurve"
# noise_mm = "auto"         # registration error per component, mm ("auto": voxel size / 10)
# beta_mm2 = 4.0            # smoothness of the correction, mm2
# confidence = false        # final solve weighted by the registration's confidence tau (CG)
# [inverse]
# enabled = true
# coarsen = 2               # the inverse runs on a 2x coarser lattice
# stages = ["regions", "blocks", "voxels"]
# block = 4                 # voxels per block edge (blocks stage)
# maxiter = 30              # L-BFGS-B iterations per stage
# regularisation = "h1"     # "h1" | "tv"
# reg_weight = "auto"
# [validation]
# si_layers = 5             # SI layers per lung in the landmark tables
'''
