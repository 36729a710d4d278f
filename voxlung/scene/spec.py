"""Scenes: the frozen declarations of what to simulate (DESIGN §6).

A scene names the volume, the labels, the material, the loads, the constraints, the
physical effects to include, the time axis, the solver and the outputs, one frozen
dataclass per TOML section (change one with :func:`dataclasses.replace`).
:mod:`voxlung.scene.parse` reads and validates a TOML file into them
(:func:`~voxlung.scene.parse.load_scene`), :mod:`voxlung.scene.template` writes the
commented template (``voxlung scene init``).

Units in a scene file are those of the public surface, written into the key
names where they could be mistaken: ``*_Pa``, ``*_mm``, ``*_ml``, ``*_s``,
``*_kg_m3``, ``*_m2``, ``*_Pa_s``, ``*_Pa_per_mm``, ``*_m_s2``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.mechanics.material import HU_PRESETS

__all__ = ["Scene", "VolumeSpec", "SyntheticMotionSpec", "LabelsSpec", "MaterialSpec",
           "LoadingSpec", "ConstraintsSpec", "EffectsSpec", "TimeSpec", "SolverSpec", "OutputSpec",
           "ChainSpec", "SceneError", "EFFECTS", "HU_PRESETS", "CHAIN_SECTIONS", "AUTO",
           "TOLERANCE_MAX", "TOLERANCES", "check_tolerance", "BREATHING_MODELS"]

#: the phantom's motion models (:data:`voxlung.phantom.breath.MOTION_MODELS`) a scene's
#: synthetic phase may use: those independent of voxlung's mechanics (``random`` is
#: volume-neutral, ~0 mL: no breath to calibrate to; ``mechanical`` is voxlung's own model)
BREATHING_MODELS = ("analytic", "large")


class SceneError(InputError):
    """A scene file or declaration is invalid (names the key, the value, what is allowed)."""


class GravityReferenceError(SceneError):
    """``loading.gravity_reference`` is not one of :data:`GRAVITY_REFERENCES`, or contradicts
    another loading key (a gravity ramp with the CT as the loaded state)."""


#: what the CT geometry is with respect to the lung's weight (``loading.gravity_reference``):
#: ``"ct"`` the gravity-loaded equilibrium, ``"unloaded"`` the geometry gravity is ramped onto
GRAVITY_REFERENCES = ("ct", "unloaded")

#: the physical effects a scene switches on or off (DESIGN §6)
EFFECTS = ("heterogeneity", "gravity", "chest_wall", "poroelastic", "nonlinear_geometry",
           "inertia")

#: the value of a key that the engine decides (an effect, the fusion's α, …)
AUTO = "auto"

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
        :data:`voxlung.scene.spec.BREATHING_MODELS` (the phantom's analytic breathing fitted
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
    motion : {"analytic", "mechanical"}
        ``source = "phantom"``: the phantom's motion (:func:`voxlung.phantom.make_phantom`).
    E_truth : {"default", "inclusions"}
        ``source = "phantom"``: the phantom's true E (``"inclusions"``: a gradient and stiff
        and soft balls the CT does not show, :mod:`voxlung.phantom.inclusions`).
    """

    source: str = "phantom"
    size: str = "quick"
    seed: int = 0
    ct: str | None = None
    phases: tuple[str, ...] = ()
    reference_phase: int = 5
    inhale_phase: int = 0
    synthetic_motion: SyntheticMotionSpec | None = None
    motion: str = "analytic"
    E_truth: str = "default"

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
    allow_non_lung_mask : bool
        Accept a ``file`` whose lungs are not lung-like on the CT. By default the median HU
        under them must lie in :data:`voxlung.segment.LUNG_MEDIAN_HU` (−950 to −400 HU;
        :func:`voxlung.segment.check_lung_mask`), which refuses the wrong label numbers or
        another CT's labels.
    """

    source: str = "auto"
    file: str | None = None
    lung_values: tuple[int, ...] = (1, 2)
    regions_file: str | None = None
    allow_non_lung_mask: bool = False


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
    law : {"svk", "neo-hookean"}
        The hyperelastic law of the large-deformation model (effect ``nonlinear_geometry``):
        St Venant–Kirchhoff (default) or the compressible neo-Hookean law (no compressive
        limit point; an inflation instability on large breaths)
        (:data:`voxlung.mechanics.nonlinear.LAWS`); both are linear elasticity with E, ν at
        small strain.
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
    law: str = "svk"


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
        With ``gravity_reference = "unloaded"``: gravity ramps in linearly over this time
        (s). Not used (and refused when given) with ``"ct"``.
    gravity_reference : {"ct", "unloaded"}
        What the CT geometry is with respect to the lung's weight. ``"ct"`` (default): the
        CT is the equilibrium under gravity (it was imaged hanging under its own weight), so
        the cycle's motion is relative to the gravity-loaded state: it starts and ends at the
        CT, and gravity changes the motion only through the state it acts on (linear model:
        not at all; large deformation: the tangent at the gravity equilibrium; see
        :func:`voxlung.pipeline.cycle.solve_cycle`). ``"unloaded"``: the CT is the
        unloaded geometry and gravity is ramped onto it over ``gravity_ramp_s`` (the
        behaviour before this key: the cycle then includes the sag and does not close).
    """

    waveform: str = "seed"
    waveform_csv: str | None = None
    amplitude_Pa: float | None = None
    calibrate: str = "volume"
    target_volume_ml: float | None = 500.0
    gravity_m_s2: tuple[float, float, float] = (0.0, 9.80665, 0.0)
    gravity_ramp_s: float = 1.0
    gravity_reference: str = "ct"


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

    heterogeneity: bool | str = AUTO
    gravity: bool | str = True
    chest_wall: bool | str = AUTO
    poroelastic: bool | str = AUTO
    nonlinear_geometry: bool | str = AUTO
    inertia: bool | str = AUTO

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


#: the one range rule of every tolerance of ``[solver]``: ``0 < tol ≤ TOLERANCE_MAX``
TOLERANCE_MAX = 0.1
#: the tolerances of :class:`SolverSpec` (each a relative tolerance, dimensionless)
TOLERANCES = ("rtol", "newton_rtol", "inverse_rtol", "inverse_ftol", "fusion_rtol",
              "calibration_rtol")


def check_tolerance(key: str, value) -> float:
    """``value`` as a float, if it obeys the tolerance rule ``0 < value ≤ TOLERANCE_MAX``.

    Raises
    ------
    SceneError
        Naming ``key``, the value and the rule.
    """
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and 0.0 < float(value) <= TOLERANCE_MAX)
    if not ok:
        raise SceneError(f"{key} = {value!r}: allowed: 0.0 < value ≤ {TOLERANCE_MAX} "
                         "(a relative tolerance)")
    return float(value)


@dataclass(frozen=True)
class SolverSpec:
    """Every solver setting and tolerance a run uses (``[solver]``), each stated, none
    replaced on the way down.

    All tolerances are relative and obey one rule, ``0 < tol ≤`` :data:`TOLERANCE_MAX`
    (:func:`check_tolerance`, checked on construction); iteration limits are ``≥ 1``.

    Attributes
    ----------
    method : {"gmg", "amg", "jacobi", "direct"}
        Linear solver (preconditioner) of every mechanics solve.
    rtol : float
        Relative residual of the linear solves (cycle patterns, Newmark steps, the chain's
        linear models).
    maxiter : int
        Iteration limit of the linear solves.
    newton_rtol : float
        Relative residual of the large-deformation Newton solves (the nonlinear cycle and
        the chain's nonlinear models); in a scene file it defaults to ``rtol``.
    inverse_rtol : float
        Relative residual of the inverse's forward and adjoint solves.
    inverse_ftol : float
        Change of the inverse's objective (scaled by the misfit of no motion) per L-BFGS-B
        iteration that ends a stage. 1e-7: at 1e-6 the voxel stage of the gradient-nodule
        case stopped after one iteration (median error 11.8 % against 1.99 % at 1e-7, which
        converges in 28 iterations), as the scaled objective is ~1e-3 there.
    fusion_rtol : float
        Relative residual of the fusion's CG solve with the registration's confidence.
    fusion_maxiter : int
        Iteration limit of that CG solve.
    calibration_rtol : float
        The chain's large-deformation calibration stops when the model's volume change is
        within this fraction of the registered one.
    calibration_maxiter : int
        Nonlinear solves that calibration may take.
    """

    method: str = "gmg"
    rtol: float = 1e-8
    maxiter: int = 500
    newton_rtol: float = 1e-8
    inverse_rtol: float = 1e-6
    inverse_ftol: float = 1e-7
    fusion_rtol: float = 1e-6
    fusion_maxiter: int = 500
    calibration_rtol: float = 0.01
    calibration_maxiter: int = 6

    def __post_init__(self):
        for k in TOLERANCES:
            check_tolerance(f"solver.{k}", getattr(self, k))
        for k in ("maxiter", "fusion_maxiter", "calibration_maxiter"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SceneError(f"solver.{k} = {v!r}: allowed: an integer ≥ 1")

    def as_dict(self) -> dict:
        """The settings as a JSON-ready dict (written into ``report.json`` and ``run.json``)."""
        return dataclasses.asdict(self)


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
    inverse_uncertainty : bool
        After E*, the Laplace posterior of log E (:mod:`voxlung.inverse.uncertainty`): the
        chain writes E_std.nii.gz and E_resolution.nii.gz and reports where E is not
        identifiable (``[inverse] uncertainty = true``; off by default).
    inverse_uncertainty_rank : int
        Its rank (``[inverse] uncertainty_rank``; 2 (rank + 10) Hessian products).
    """

    registration_preset: str = "default"
    sliding: bool = True
    fusion_alpha: float | str = AUTO
    fusion_alpha_rule: str = AUTO
    fusion_noise_mm: float | str = AUTO
    fusion_beta_mm2: float = 4.0
    fusion_confidence: bool = False
    inverse: bool = True
    inverse_coarsen: int = 2
    inverse_stages: tuple[str, ...] = ("regions", "blocks", "voxels")
    inverse_block: int = 4
    inverse_maxiter: int = 30
    inverse_regularisation: str = "h1"
    inverse_reg_weight: float | str = AUTO
    validation_layers: int = 5
    inverse_uncertainty: bool = False
    inverse_uncertainty_rank: int = 40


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
