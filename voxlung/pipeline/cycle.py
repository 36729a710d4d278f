"""From a scene to a run folder: build the lung model, decide the effects, solve the cycle.

:func:`build_model` turns a :class:`~voxlung.scene.Scene` into a :class:`LungModel`
(grid, lung mask, anchors, E, density, landmarks) — the one factory shared by
the ``run``, ``effects`` and ``compare`` commands, the tests, the benchmarks and
the notebooks. :func:`scene_numbers` measures the scales the "auto" decisions
need; :func:`solve_cycle` builds only the operators of the enabled effects and
solves the linear drained cycle by superposition;
:func:`voxlung.report.runfolder.write_cycle` writes the run folder.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.scene import HU_PRESETS, Scene, SceneError
from voxlung.scene.breathing import (
    QUIET_BREATHING,
    Waveform,
    compliance_ml_per_cmh2o,
    csv_waveform,
    gravity_ramp,
    principal_strains,
    seed_waveform,
    sinusoid_waveform,
    superpose,
    voxel_strain,
)
from voxlung.scene.effects import (
    THRESHOLDS,
    EffectDecision,
    SceneNumbers,
    decide_effects,
    require_built,
    revise_nonlinear,
)

__all__ = ["LungModel", "build_model", "apply_material", "ellipsoid_lungs", "scene_numbers",
           "hu_to_E", "hu_to_density", "CycleResult", "solve_cycle", "UnsupportedGravityError",
           "LargeStrainWarning", "volume_change_ml", "solve_patterns", "inferior_surface"]


class UnsupportedGravityError(InputError):
    """Gravity is on but nothing that can carry the lung's weight is (no chest-wall support)."""


class LargeStrainWarning(UserWarning):
    """The linear model's peak strain exceeds the small-strain threshold."""


# ------------------------------------------------------------------ material rules
def hu_to_density(hu: np.ndarray) -> np.ndarray:
    """Mass density from HU, kg/m³: ``ρ = HU + 1000`` (water 1000, air ≈ 0), clipped to
    [1.2, 2000]."""
    return np.clip(np.asarray(hu, dtype=np.float64) + 1000.0, 1.2, 2000.0)


def hu_to_E(hu: np.ndarray, preset: str = "gibson-ashby") -> np.ndarray:
    """Young's modulus from HU by a named rule of :data:`voxlung.scene.HU_PRESETS`, Pa:
    ``E = E_ref (ρ/ρ_ref)^n`` with ``ρ = HU + 1000`` kg/m³ clipped, E clipped."""
    if preset not in HU_PRESETS:
        raise InputError(f"unknown HU rule preset {preset!r}; allowed: {sorted(HU_PRESETS)}")
    p = HU_PRESETS[preset]
    rho = np.clip(np.asarray(hu, dtype=np.float64) + 1000.0, p["rho_min_kg_m3"],
                  p["rho_max_kg_m3"])
    E = p["E_ref_Pa"] * (rho / p["rho_ref_kg_m3"]) ** p["n"]
    return np.clip(E, p["E_min_Pa"], p["E_max_Pa"])


# ------------------------------------------------------------------ the model
@dataclass(frozen=True)
class LungModel:
    """The lung a scene models, on the reference (end-exhale) grid.

    Attributes
    ----------
    grid : VoxelGrid
    masks : dict of bool arrays ``grid.shape``
        ``"lungs"`` (the mechanics domain), ``"lung_left"``, ``"lung_right"``, ``"apex"``,
        ``"hilum"`` (subsets of the lungs).
    E : ndarray, Pa
        Young's modulus as declared (0 outside the lungs).
    density : ndarray, kg/m³
    ct : ndarray or None
        Reference CT, HU.
    landmarks : ndarray ``(n, 3)`` or None
        Reference landmark positions, LPS mm (the phantom's truth, or a synthetic phase's:
        ``[volume.synthetic_motion]``, :mod:`voxlung.phantom.breath`).
    landmarks_inhale : ndarray ``(n, 3)`` or None
        The same landmarks at end-inhale (the same truth), for comparison.
    phase_volume_change_ml : float or None
        Lung volume change between the reference and the inhale phase (segmented), mL.
    description : str
    truth_E, truth_density : ndarray or None
        The phantom's true E (Pa) and density (kg/m³), when the model is a phantom.
    ct_inhale : ndarray or None
        The inhale phase's CT (HU) on the same grid, when the volume has one (the chain
        registers it).
    truth_displacement : ndarray ``grid.shape + (3,)`` or None
        The true reference → inhale displacement (mm, LPS) of the phantom or of a synthetic
        phase.
    """

    grid: VoxelGrid
    masks: dict
    E: np.ndarray
    density: np.ndarray
    ct: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    landmarks_inhale: np.ndarray | None = None
    phase_volume_change_ml: float | None = None
    description: str = ""
    truth_E: np.ndarray | None = field(default=None, repr=False)
    truth_density: np.ndarray | None = field(default=None, repr=False)
    ct_inhale: np.ndarray | None = field(default=None, repr=False)
    truth_displacement: np.ndarray | None = field(default=None, repr=False)

    @property
    def lungs(self) -> np.ndarray:
        return self.masks["lungs"]

    @property
    def lung_volume_ml(self) -> float:
        return float(self.lungs.sum() * self.grid.voxel_volume / 1000.0)

    def anchors(self, names) -> np.ndarray:
        """Union of the named anchor regions, restricted to the lungs."""
        a = np.zeros(self.grid.shape, dtype=bool)
        for n in names:
            if n not in self.masks:
                raise SceneError(f"constraints.anchors: region {n!r} is not available for this "
                                 f"volume (have: {sorted(self.masks)})")
            a |= self.masks[n]
        a &= self.lungs
        if names and not a.any():
            raise SceneError(f"constraints.anchors = {list(names)}: the regions are empty "
                             "inside the lungs; check the labels")
        return a


def ellipsoid_lungs(shape_zyx=(24, 20, 28), spacing_mm=(5.0, 5.0, 5.0), *,
                    E_Pa: float | np.ndarray = 1000.0, density_kg_m3: float = 250.0,
                    gradient: float = 0.0) -> LungModel:
    """A small two-lung model for tests, benchmarks and notebooks (no image needed).

    Two ellipsoids side by side (left lung at +x, LPS), each with its apex (the top 12 % of
    its SI extent) and a hilum (a small ball on its medial face at mid height), and a
    synthetic CT consistent with the density (``HU = ρ − 1000`` in the lungs, air outside),
    so that HU-rule materials apply too.

    Parameters
    ----------
    shape_zyx : tuple of 3 int
        Lattice size ``(nz, ny, nx)``.
    spacing_mm : (3,)
        Voxel size ``(x, y, z)``, mm.
    E_Pa : float or ndarray
        Young's modulus; with ``gradient`` ≠ 0 it varies base → apex as
        ``E (1 + gradient (z − z̄)/H)`` (H the lung height).
    density_kg_m3 : float
    """
    grid = VoxelGrid(tuple(shape_zyx), spacing_mm,
                     origin=-(np.array(shape_zyx[::-1]) - 1) * np.asarray(spacing_mm) / 2)
    X = grid.voxel_centres()
    ext = np.array(shape_zyx[::-1]) * np.asarray(spacing_mm)
    a = np.array([0.21, 0.42, 0.45]) * ext            # semi-axes x, y, z
    masks = {}
    for name, cx in (("lung_left", +0.25 * ext[0]), ("lung_right", -0.25 * ext[0])):
        r = ((X[..., 0] - cx) / a[0]) ** 2 + (X[..., 1] / a[1]) ** 2 + (X[..., 2] / a[2]) ** 2
        masks[name] = r <= 1.0
    lungs = masks["lung_left"] | masks["lung_right"]
    z = X[..., 2]
    apex = np.zeros_like(lungs)
    hilum = np.zeros_like(lungs)
    for name, cx in (("lung_left", +0.25 * ext[0]), ("lung_right", -0.25 * ext[0])):
        m = masks[name]
        zt = z[m].max()
        apex |= m & (z >= zt - 0.12 * (zt - z[m].min()))
        medial = cx - np.sign(cx) * 0.6 * a[0]
        hilum |= m & (np.linalg.norm(X - np.array([medial, 0.0, 0.0]), axis=-1)
                      <= 1.6 * max(spacing_mm))
    masks.update(lungs=lungs, apex=apex, hilum=hilum)
    E = np.broadcast_to(np.asarray(E_Pa, dtype=np.float64), grid.shape).copy()
    if gradient:
        H = z[lungs].max() - z[lungs].min()
        E = E * (1.0 + gradient * (z - z[lungs].mean()) / H)
    E = np.where(lungs, E, 0.0)
    rho = np.where(lungs, float(density_kg_m3), 0.0)
    ct = np.where(lungs, rho - 1000.0, -1000.0)  # HU consistent with ρ = HU + 1000
    return LungModel(grid, masks, E, rho, ct, None, None, None,
                     f"two ellipsoid lungs {shape_zyx[::-1]} voxels", truth_E=E,
                     truth_density=rho)


def build_model(scene: Scene, *, progress: Callable[[str], None] | None = None) -> LungModel:
    """Build the :class:`LungModel` of a scene (reads images, segments, applies the material).

    With ``[volume.synthetic_motion]`` the CT is phase 0 (end-inhale) and a synthetic exhale
    (:func:`voxlung.phantom.breath.breath_pair`) the reference phase 1: the model lives on the
    CT's lung crop coarsened by ``coarsen × source_coarsen``, its lungs segmented from the
    synthetic phase, with the synthesis's landmarks and true displacement (no truth E).
    Measured (POPI 2 mm CT, ``coarsen = 2``, 2 shared cores, loaded): the whole model 44 s
    CPU (132 s wall); with ``source_coarsen = 2`` 5 s CPU.

    Raises
    ------
    SceneError, InputError
        Missing files, an empty lung, a map on another grid.
    """
    say = progress or (lambda s: None)
    v = scene.volume
    ct = landmarks = landmarks_inhale = ct_inhale = truth_u = None
    dV_phases = None
    if v.source == "phantom":
        from voxlung.phantom import make_phantom

        say(f"building the {v.size} phantom (seed {v.seed})")
        ph = make_phantom(v.size, seed=v.seed)
        grid = ph.grid
        masks = {k: ph.masks[k].copy() for k in ("lungs", "lung_left", "lung_right", "apex",
                                                 "hilum")}
        ct = ph.ct[v.reference_phase]
        landmarks = ph.landmarks[v.reference_phase]
        landmarks_inhale = ph.landmarks[v.inhale_phase]
        vol = [m.sum() * grid.voxel_volume / 1000.0 for m in ph.lung_masks_phase]
        dV_phases = float(vol[v.inhale_phase] - vol[v.reference_phase])
        E_phantom, rho_phantom = ph.E, ph.density
        ct_inhale = ph.ct[v.inhale_phase]
        truth_u = ph.displacement(v.inhale_phase) - ph.displacement(v.reference_phase)
    else:
        from voxlung.io import read_image

        paths = [scene.path(v.ct)] if v.source == "ct" else [scene.path(p) for p in v.phases]
        ref_path = paths[0] if v.source == "ct" else paths[v.reference_phase]
        say(f"reading {ref_path}")
        ct, grid = read_image(ref_path)
        if ct.ndim != 3:
            raise SceneError(f"volume: {ref_path} is a vector image, not a CT")
        if v.synthetic_motion is not None:
            ct, ct_inhale, grid, landmarks, landmarks_inhale, truth_u = _synthetic_phases(
                v.synthetic_motion, ct, grid, say)
        masks = _labels_for(scene, ct, grid, say)
        if v.synthetic_motion is not None and scene.loading.calibrate == "phases":
            from voxlung.segment import segment_lungs

            say("segmenting the synthetic inhale phase (the CT)")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                seg_i = segment_lungs(ct_inhale, grid, name="inhale phase (the CT)")
            dV_phases = float(seg_i.volumes_ml["lungs"]
                              - masks["lungs"].sum() * grid.voxel_volume / 1000.0)
        if v.source == "4dct" and (scene.loading.calibrate == "phases"
                                   or scene.chain is not None):
            inh_path = paths[v.inhale_phase]
            say(f"reading {inh_path}")
            ct_i, grid_i = read_image(inh_path)
            grid.check_same(grid_i, f"phase {inh_path}")
            if ct_i.ndim != 3:
                raise SceneError(f"volume: {inh_path} is a vector image, not a CT")
            ct_inhale = ct_i
        if v.source == "4dct" and scene.loading.calibrate == "phases":
            from voxlung.segment import segment_lungs

            say(f"segmenting {inh_path}")
            seg_i = segment_lungs(ct_i, grid_i, name=str(inh_path))
            dV_phases = float(seg_i.volumes_ml["lungs"]
                              - masks["lungs"].sum() * grid.voxel_volume / 1000.0)
        E_phantom = rho_phantom = None
    lungs = masks["lungs"]
    if not lungs.any():
        raise SceneError("the lung mask is empty: check [labels]")
    model = LungModel(grid, masks, np.zeros(grid.shape), np.zeros(grid.shape), ct, landmarks,
                      landmarks_inhale, dV_phases, "", truth_E=E_phantom,
                      truth_density=rho_phantom, ct_inhale=ct_inhale,
                      truth_displacement=truth_u)
    sm = v.synthetic_motion
    ct_desc = f"CT {v.ct}" if sm is None else (
        f"CT {v.ct} (end-inhale) and its synthetic exhale ({sm.model} motion, "
        f"{sm.base_motion_mm:g} mm, density change {'on' if sm.density_change else 'off'}, "
        f"noise {sm.noise_hu:g} HU, seed {sm.seed}) on a "
        f"{sm.coarsen * sm.source_coarsen}× coarser lattice")
    desc = {"phantom": f"the {v.size} phantom (seed {v.seed})", "ct": ct_desc,
            "4dct": f"4DCT reference phase {v.phases[v.reference_phase] if v.phases else ''}"
            }[v.source]
    return apply_material(scene, dataclasses.replace(model, description=desc))


def _synthetic_phases(sm, ct: np.ndarray, grid: VoxelGrid, say):
    """The two phases of ``[volume.synthetic_motion]`` (:func:`voxlung.phantom.breath.breath_pair`):
    the synthetic exhale (reference) and the CT (inhale) on the CT's lung crop coarsened by
    ``sm.coarsen``, the landmarks in both, and the true reference → inhale displacement."""
    from voxlung.phantom.breath import breath_pair, breath_source

    say(f"synthesising the exhale phase: {sm.model} motion, {sm.base_motion_mm:g} mm "
        f"(segmenting the CT, warping it on a {sm.source_coarsen}× coarsened lattice, then "
        f"{sm.coarsen}× block average)")
    src = breath_source(ct, grid, source_factor=sm.source_coarsen, factor=sm.coarsen)
    pair = breath_pair(src, sm.model, density=sm.density_change,
                       amplitude_mm=sm.base_motion_mm, noise_hu=sm.noise_hu, seed=sm.seed)
    X_inhale, X_exhale = pair.landmarks(sm.landmarks, seed=sm.seed)
    truth_u = pair.inverse_truth()
    return (pair.moving.astype(np.float64), pair.fixed.astype(np.float64), pair.grid,
            X_exhale, X_inhale, truth_u)


def apply_material(scene: Scene, model: LungModel) -> LungModel:
    """The model with E and density as the scene's material declares them (Pa, kg/m³; zero
    outside the lungs). A constant, the phantom's truth (``model.truth_E``), an HU rule on
    ``model.ct``, or a map file.

    Raises
    ------
    SceneError
        The material needs what the model lacks (an HU rule without a CT), or a map with
        non-finite or non-positive values in the lungs.
    """
    m, grid, lungs = scene.material, model.grid, model.lungs
    if isinstance(m.E, float):
        E = np.full(grid.shape, m.E)
    elif m.E == "phantom":
        if model.truth_E is None:
            raise SceneError('material.E = "phantom": this model has no truth E')
        E = np.asarray(model.truth_E, dtype=np.float64)
    elif m.E == "hu-rule":
        if model.ct is None:
            raise SceneError('material.E = "hu-rule": this model has no CT')
        E = hu_to_E(model.ct, m.E_preset)
    else:
        from voxlung.io import read_image

        E, g = read_image(scene.path(m.E_map))
        grid.check_same(g, f"material.E_map {m.E_map}")
        E = np.asarray(E, dtype=np.float64)
        bad = lungs & ~(np.isfinite(E) & (E > 0))
        if bad.any():
            raise SceneError(f"material.E_map {m.E_map}: {int(bad.sum())} lung voxels have a "
                             "non-finite or non-positive modulus")
    if isinstance(m.density, float):
        rho = np.full(grid.shape, m.density)
    elif m.density == "phantom":
        if model.truth_density is None:
            raise SceneError('material.density = "phantom": this model has no truth density')
        rho = np.asarray(model.truth_density, dtype=np.float64)
    else:
        if model.ct is None:
            raise SceneError('material.density = "hu": this model has no CT')
        rho = hu_to_density(model.ct)
    return dataclasses.replace(model, E=np.where(lungs, E, 0.0),
                               density=np.where(lungs, rho, 0.0))


def _labels_for(scene: Scene, ct, grid, say) -> dict:
    lab = scene.labels
    if lab.source == "auto":
        from voxlung.segment import segment_lungs

        say("segmenting the lungs (HU threshold)")
        seg = segment_lungs(ct, grid, name="reference CT")
        return {k: seg.masks[k] for k in ("lungs", "lung_left", "lung_right", "apex", "hilum")}
    from voxlung.io import read_image

    arr, g = read_image(scene.path(lab.file))
    grid.check_same(g, f"labels.file {lab.file}")
    arr = np.rint(np.nan_to_num(arr, nan=0.0)).astype(np.int64)
    lungs = np.isin(arr, lab.lung_values)
    masks = {"lungs": lungs}
    if len(lab.lung_values) >= 2:
        masks["lung_left"] = arr == lab.lung_values[0]
        masks["lung_right"] = arr == lab.lung_values[1]
    if lab.regions_file:
        reg, g2 = read_image(scene.path(lab.regions_file))
        grid.check_same(g2, f"labels.regions_file {lab.regions_file}")
        reg = np.rint(np.nan_to_num(reg, nan=0.0)).astype(np.int64)
        masks["apex"] = (reg == 1) & lungs
        masks["hilum"] = (reg == 2) & lungs
    return masks


def inferior_surface(mask: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Voxels of ``mask`` whose inferior neighbour (world −z, along the lattice axis closest
    to SI) is outside the mask: the diaphragmatic surface of a lung."""
    col = np.abs(grid.direction[2])          # world z component of each lattice axis (x, y, z)
    lat = int(np.argmax(col))                 # lattice axis closest to SI
    ax = 2 - lat                              # array axis (z, y, x order)
    up = np.sign(grid.direction[2, lat])      # +1: index grows superior
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    below = np.roll(m, int(up), axis=ax)      # value of the inferior neighbour
    return (m & ~below)[1:-1, 1:-1, 1:-1]


def scene_numbers(scene: Scene, model: LungModel) -> SceneNumbers:
    """The physical scales of a scene for the "auto" decisions (SI), with the scene's
    material applied to the model."""
    model = apply_material(scene, model)
    lungs = model.lungs
    z = np.flatnonzero(lungs.any(axis=(1, 2)))
    length_m = (z[-1] - z[0] + 1) * model.grid.spacing[2] / 1000.0
    E = model.E[lungs]
    E_mean = float(E.mean())
    cv = float(E.std() / E_mean)
    rho = float(model.density[lungs].mean())
    nu = scene.material.nu
    V = model.lung_volume_ml
    target = _target_volume_ml(scene, model)
    from voxlung.scene.effects import bulk_modulus

    if target is not None:
        eps_v = target / V
        pressure = bulk_modulus(E_mean, nu) * eps_v
    else:
        eps_v = None
        pressure = abs(scene.loading.amplitude_Pa or 0.0) or 1.0
    g = float(np.linalg.norm(scene.loading.gravity_m_s2))
    return SceneNumbers(length_m, E_mean, cv, rho, nu, pressure, eps_v, g)


def _target_volume_ml(scene: Scene, model: LungModel) -> float | None:
    L = scene.loading
    if L.calibrate == "volume":
        return float(L.target_volume_ml)
    if L.calibrate == "phases":
        if model.phase_volume_change_ml is None:
            raise SceneError('loading.calibrate = "phases": the volume has no inhale phase '
                             "to measure the volume change from")
        if model.phase_volume_change_ml <= 0:
            raise SceneError(f"loading.calibrate = \"phases\": the inhale phase is not larger "
                             f"than the reference ({model.phase_volume_change_ml:+.0f} mL); "
                             "check volume.reference_phase / inhale_phase")
        return float(model.phase_volume_change_ml)
    return None


def check_targets(scene: Scene, model: LungModel) -> None:
    """Calibration targets that cannot be met: negative, or larger than the lung."""
    target = _target_volume_ml(scene, model)
    if target is not None and target >= model.lung_volume_ml:
        raise SceneError(f"loading.target_volume_ml = {target:g}: larger than the lung itself "
                         f"({model.lung_volume_ml:.0f} mL); a tidal volume is a fraction of it "
                         "(quiet breathing 400–600 mL)")


def waveform_of(scene: Scene) -> Waveform:
    """The scene's pleural-pressure waveform."""
    L, T = scene.loading, scene.time
    if L.waveform == "seed":
        return seed_waveform(T.period_s, T.inhale_s)
    if L.waveform == "sinusoid":
        return sinusoid_waveform(T.period_s)
    w = csv_waveform(scene.path(L.waveform_csv), period_s=T.period_s)
    if L.calibrate != "none":  # the calibration sets the amplitude: normalise the shape
        peak = float(np.max(np.abs(w.values)))
        if peak == 0:
            raise SceneError(f"loading.waveform_csv {L.waveform_csv}: the pressure never "
                             "changes; nothing to calibrate")
        w = dataclasses.replace(w, values=w.values / peak, normalised=True)
    return w


# ------------------------------------------------------------------ the cycle
@dataclass
class CycleResult:
    """A solved breathing cycle (superposition of load patterns).

    Attributes
    ----------
    times_s : ndarray (n_t,)
    factors : dict pattern → ndarray (n_t,)
        Time function of each pattern (pressure in Pa, gravity 0 … 1).
    patterns : dict pattern → StaticSolution
        The unit solves (``"pressure"``: 1 Pa pleural pressure; ``"gravity"``: full gravity).
    amplitude_Pa : float
        Peak pleural-pressure change (given or calibrated).
    volume_ml : ndarray (n_t,)
        Lung volume change over the cycle.
    decisions : dict name → EffectDecision
    numbers : SceneNumbers
    calibration : dict
    stats : dict
        Peak displacement, base motion, peak principal strain, compliance, and the solver
        report of every pattern.
    landmarks_mm : ndarray (n_t, n, 3) or None
        Landmark positions over the cycle.
    """

    times_s: np.ndarray
    factors: dict
    patterns: dict
    amplitude_Pa: float
    volume_ml: np.ndarray
    decisions: dict
    numbers: SceneNumbers
    calibration: dict
    stats: dict
    model: LungModel = field(repr=False)
    scene: Scene = field(repr=False)
    landmarks_mm: np.ndarray | None = None
    poro: object = None  # PoroSolution of the poroelastic effect (voxlung.mechanics.poro)
    #: the nonlinear (NonlinearSequence) or inertial (DynamicSolution) cycle when that effect
    #: is on: its fields replace the superposition of the linear quasi-static patterns
    transient: object | None = None

    def displacement(self, k: int) -> np.ndarray:
        """u at output time ``k`` on the voxel centres, ``grid.shape + (3,)``, mm, LPS."""
        if self.poro is not None:
            return self.poro.displacement(k)
        if self.transient is not None:
            return self.transient.displacement(k)
        return superpose({n: s.displacement for n, s in self.patterns.items()},
                         {n: f[k:k + 1] for n, f in self.factors.items()})[0]

    @property
    def peak_index(self) -> int:
        return int(np.argmax(np.abs(self.volume_ml)))


def volume_change_ml(sol, unit_load: np.ndarray) -> float:
    """Volume change of the mask for a solution, mL: ``ΔV = ∮ u·n dA = −f₁ · u`` with
    ``f₁`` the nodal load of a unit pressure on the exposed faces (exact for the discrete
    field); ``unit_load`` in mm² per node along the lattice axes on the solution's node grid."""
    u_lat = sol.grid.vector_to_lattice(sol.nodal_displacement)
    return float(-np.vdot(unit_load, u_lat) / 1000.0)


def unit_pressure_load(problem) -> np.ndarray:
    from voxlung.mechanics.loads import pressure_load

    lo, hi = problem.crop
    vs = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    return pressure_load(problem.mask[vs], problem.grid.spacing, 1.0)


def scene_problems(scene: Scene, model: LungModel) -> dict:
    """The static load patterns of a scene as :class:`~voxlung.mechanics.MechanicsProblem`.

    The same problems :func:`solve_cycle` solves (its material, effect decisions, anchors and
    chest-wall support): ``{"pressure": unit pleural pressure (1 Pa), "gravity": body force}``,
    gravity only when that effect is on. For benchmarks and studies of one static solve.
    """
    model = apply_material(scene, model)
    numbers = scene_numbers(scene, model)
    return _pattern_problems(scene, model, numbers, decide_effects(scene, numbers))


def _pattern_problems(scene: Scene, model: LungModel, numbers, decisions) -> dict:
    from voxlung.mechanics import MechanicsProblem

    on = {k: d.enabled for k, d in decisions.items()}
    lungs = model.lungs
    E = model.E if on["heterogeneity"] else np.where(lungs, numbers.E_mean_Pa, 0.0)
    anchors = model.anchors(scene.constraints.anchors)
    if on["gravity"] and not on["chest_wall"]:
        hang = numbers.density_kg_m3 * numbers.gravity_m_s2 * numbers.length_m / \
            numbers.E_mean_Pa
        if hang > THRESHOLDS["nonlinear_geometry"]:
            names = ", ".join(scene.constraints.anchors) or "none"
            raise UnsupportedGravityError(
                f"gravity is on but the chest wall is off: the anchors ({names}) alone would "
                "carry the lung's weight "
                f"with a strain ρgL/E ≈ {hang:.2f} (ρ {numbers.density_kg_m3:.0f} kg/m³, L "
                f"{numbers.length_m * 1000:.0f} mm, E {numbers.E_mean_Pa:.0f} Pa) — far beyond "
                "small strain. Turn effects.chest_wall on (or \"auto\"), or gravity off")
    common = dict(nu=scene.material.nu, anchors=anchors if anchors.any() else None)
    if on["chest_wall"]:
        common["support_stiffness"] = scene.constraints.chest_wall_stiffness_Pa_per_mm
        # default: springs along the smoothed pleural normal, the lung slides along the wall
        common["support_mode"] = scene.constraints.chest_wall_springs
        if scene.constraints.chest_wall_faces == "costal":
            common["support_faces"] = lungs & ~inferior_surface(lungs, model.grid)
    problems = {"pressure": MechanicsProblem(model.grid, lungs, E, pleural_pressure=1.0,
                                             **common)}
    if on["gravity"]:
        problems["gravity"] = MechanicsProblem(model.grid, lungs, E, density=model.density,
                                               gravity=scene.loading.gravity_m_s2, **common)
    return problems


def solve_cycle(scene: Scene, model: LungModel, *, progress=False,
                say: Callable[[str], None] | None = None,
                decisions: dict[str, EffectDecision] | None = None,
                block: bool = False) -> CycleResult:
    """Solve the linear drained quasi-static cycle of a scene by superposition.

    One solve per enabled load pattern (pleural pressure; gravity when on) with the
    constraints of the enabled effects, then ``u(t) = a_p(t) u_p + a_g(t) u_g``.
    ``block=True`` solves both patterns together by block CG (see :func:`solve_patterns`:
    measured no faster on this machine, so not the default).

    Raises
    ------
    EffectNotAvailableError
        An effect is called for (explicitly or by "auto") that this version cannot build.
    UnsupportedGravityError
        Gravity is on, the chest wall off, and the anchors alone would carry the weight with
        a strain ``ρgL/E`` above the small-strain threshold.
    """
    say = say or (lambda s: None)
    model = apply_material(scene, model)
    check_targets(scene, model)
    numbers = scene_numbers(scene, model)
    decisions = decisions or decide_effects(scene, numbers)
    require_built(decisions)
    _one_transient(decisions)
    if decisions["poroelastic"].enabled:  # its time-step rule and hilum, before any solve
        from voxlung.mechanics.poro import check_scene_times, scene_hilum

        check_scene_times(scene)
        scene_hilum(model)
    on = {k: d.enabled for k, d in decisions.items()}
    problems = _pattern_problems(scene, model, numbers, decisions)
    patterns = solve_patterns(problems, scene.solver, progress=progress, say=say,
                              block=block)
    p_prob = problems["pressure"]
    f1 = unit_pressure_load(p_prob)
    dV = {n: volume_change_ml(s, f1) for n, s in patterns.items()}
    target = _target_volume_ml(scene, model)
    wave = waveform_of(scene)
    if target is not None:
        if dV["pressure"] == 0:
            raise InputError("the unit pleural pressure does not change the lung volume; "
                             "check the anchors and the mask")
        amplitude = target / dV["pressure"]
        calibration = {"mode": scene.loading.calibrate, "target_volume_ml": target,
                       "amplitude_Pa": amplitude,
                       "volume_per_Pa_ml": dV["pressure"]}
    else:
        amplitude = float(scene.loading.amplitude_Pa) if wave.normalised else 1.0
        calibration = {"mode": "none", "amplitude_Pa": amplitude,
                       "volume_per_Pa_ml": dV["pressure"]}
    t = scene.time.times()
    factors = {"pressure": amplitude * wave(t)}
    if "gravity" in patterns:
        factors["gravity"] = gravity_ramp(t, scene.loading.gravity_ramp_s)
    volume = sum(factors[n] * dV[n] for n in patterns)
    peak_p = float(np.max(np.abs(factors["pressure"])))
    tidal = float(np.max(volume) - np.min(volume)) if "gravity" not in patterns else float(
        abs(peak_p * dV["pressure"]))
    calibration["tidal_volume_ml"] = tidal
    calibration["peak_pressure_Pa"] = float(factors["pressure"][np.argmax(
        np.abs(factors["pressure"]))])
    calibration["compliance_ml_per_cmh2o"] = compliance_ml_per_cmh2o(tidal, peak_p)
    res = CycleResult(t, factors, patterns, amplitude, volume, decisions, numbers, calibration,
                      {}, model, scene)
    res.stats.update(_cycle_stats(res))
    if on["poroelastic"]:  # step the coupled air–tissue cycle (the drained solves calibrate it)
        _poro_cycle(res, problems, on["nonlinear_geometry"], say)
    res.decisions = revise_nonlinear(decisions, res.stats["peak_principal_strain"])
    if on["poroelastic"] and res.decisions["nonlinear_geometry"].enabled and \
            not on["nonlinear_geometry"]:  # "auto" turned it on: the large-deformation cycle
        _poro_cycle(res, problems, True, say)
    if model.landmarks is not None:
        res.landmarks_mm = _landmark_trajectories(res)
    if res.stats["peak_principal_strain"] > THRESHOLDS["nonlinear_geometry"] and not \
            res.decisions["nonlinear_geometry"].enabled:
        warnings.warn(f"peak principal strain {res.stats['peak_principal_strain']:.3f} exceeds "
                      f"the small-strain threshold {THRESHOLDS['nonlinear_geometry']}: the "
                      "linear model is outside its range", LargeStrainWarning, stacklevel=2)
    require_built(res.decisions)
    _transient_cycle(res, say)
    return res


def _poro_cycle(res: CycleResult, problems: dict, nonlinear: bool, say) -> None:
    """Step the coupled air–tissue cycle (the drained solves calibrate it), with small-strain
    or large-deformation (SVK, follower pleural pressure) mechanics."""
    from voxlung.mechanics.poro import scene_cycle

    res.poro = scene_cycle(res.scene, res.model, problems, res.factors, res.times_s, say=say,
                           nonlinear=nonlinear)
    res.volume_ml = res.poro.volume_change_ml
    res.stats["poroelastic"] = {**res.poro.summary(), "air_through_hilum_ml":
                                (-res.poro.air_through_drains_ml).tolist(),
                                "volume_change_ml": res.poro.volume_change_ml.tolist()}


#: transient effects that one run can combine (poroelasticity with large deformation:
#: the fixed-stress split with the SVK Newton solve as its mechanics step)
COMBINABLE = frozenset({"poroelastic", "nonlinear_geometry"})


def _one_transient(decisions) -> None:
    """Poroelasticity, nonlinear geometry and inertia each alone, or poroelasticity with
    nonlinear geometry; inertia with either is not built."""
    from voxlung.scene.effects import EffectNotAvailableError

    both = [e for e in ("poroelastic", "nonlinear_geometry", "inertia")
            if e in decisions and decisions[e].enabled]
    if len(both) > 1 and not set(both) <= COMBINABLE:
        raise EffectNotAvailableError(
            f"the scene calls for {' and '.join(both)} together, which this version does not "
            "simulate in one run (inertia is built alone only: Newmark on the linear, drained "
            "lung; poroelastic with nonlinear_geometry is built): set all but one of them to "
            "false")


def _transient_cycle(res: CycleResult, say) -> None:
    """The nonlinear or inertial cycle, when that effect is on (after the linear patterns,
    which calibrate the amplitude and give the comparison). Nonlinear: SVK equilibria at
    every output time, each load-stepped from the previous (the pleural pressure a follower
    load on the deformed pleura, gravity a dead load). Inertia: Newmark
    per load pattern (linear, so the patterns superpose), substepped to a 1 % period error."""

    on = {k: d.enabled for k, d in res.decisions.items()}
    if not (on["nonlinear_geometry"] or on["inertia"]):
        return
    _one_transient(res.decisions)
    if on["poroelastic"]:  # large deformation is inside the poroelastic cycle
        return
    t = res.times_s
    u_lin = sum(res.factors[n][:, None, None, None, None] * s.nodal_displacement
                for n, s in res.patterns.items())
    if on["nonlinear_geometry"]:
        from voxlung.mechanics.nonlinear import solve_nonlinear_sequence

        say("solving the nonlinear (St Venant–Kirchhoff) cycle")
        res.transient = solve_nonlinear_sequence(  # the pleural pressure follows the pleura
            {n: s.system for n, s in res.patterns.items()}, res.factors, follower="pressure",
            rtol=max(res.scene.solver.rtol, 1e-10), method=res.scene.solver.method)
        key, info = "nonlinear", res.transient.summary()
    else:
        from voxlung.mechanics.dynamics import solve_dynamic

        say("solving the inertial (Newmark) cycle")
        dyn = {n: solve_dynamic(s.problem, t, (lambda tt, f=res.factors[n]: np.interp(tt, t, f)),
                                density=res.model.density, substeps="auto", system=s.system,
                                rtol=max(res.scene.solver.rtol, 1e-10),
                                method=res.scene.solver.method)
               for n, s in res.patterns.items()}
        first = next(iter(dyn.values()))
        res.transient = dataclasses.replace(
            first, nodal_displacement=sum(d.nodal_displacement for d in dyn.values()),
            velocity=sum(d.velocity for d in dyn.values()))
        key, info = "inertia", {**first.summary(), "patterns": len(dyn),
                                "cg_iterations_total": int(sum(d.cg_iterations.sum()
                                                               for d in dyn.values()))}
    if on["nonlinear_geometry"]:  # the enclosed volume of the deformed pleura
        volume = res.transient.volume_change_ml
    else:  # linear in u: the same functional as the quasi-static cycle's
        from types import SimpleNamespace

        f1 = unit_pressure_load(res.patterns["pressure"].problem)
        g = res.model.grid
        volume = np.array([volume_change_ml(SimpleNamespace(grid=g, nodal_displacement=u), f1)
                           for u in res.transient.nodal_displacement])
    info["volume_change_ml"] = volume.tolist()
    info["tidal_volume_ml"] = float(volume.max() - volume.min())
    info["linear_quasistatic_tidal_volume_ml"] = float(res.volume_ml.max() - res.volume_ml.min())
    res.volume_ml = volume
    diff = np.linalg.norm(res.transient.nodal_displacement - u_lin, axis=-1).max(axis=(1, 2, 3))
    info["difference_from_linear_quasistatic_mm"] = diff.tolist()
    info["max_difference_mm"] = float(diff.max())
    res.stats[key] = info
    if res.model.landmarks is not None:
        from types import SimpleNamespace

        ng = res.transient.system.node_grid
        res.landmarks_mm = res.model.landmarks[None] + np.stack([sample_nodal(
            SimpleNamespace(node_grid=ng, nodal_displacement=u), res.model.landmarks)
            for u in res.transient.nodal_displacement])


def solve_patterns(problems: dict, solver_spec, *, progress=False, say=None,
                   block: bool = False) -> dict:
    """Solve load patterns that share one operator (same lattice, E, constraints) with one
    discretisation of the operator and one preconditioner.

    Parameters
    ----------
    problems : dict name → MechanicsProblem
        Problems that differ only in their loads.
    solver_spec : SolverSpec
        Method, rtol, maxiter.
    block : bool
        True: two patterns with the default GMG are solved together by block CG
        (:meth:`~voxlung.mechanics.solvers.LinearSolver.solve_pair`; its multigrid then
        stored in the box, which the pair path needs). Default False: one cold CG solve per
        pattern on the default (compact) V-cycle (faster or as fast, measured below; since
        the compact default, block CG took 1.07–1.18 × the two solves on the quick phantom).

    Returns
    -------
    dict name → StaticSolution

    Notes
    -----
    The first pattern is discretised in full; the others re-use its operator, constraints
    and springs (:meth:`~voxlung.mechanics.MechanicsProblem.discretise` ``operator_of=``)
    when they declare the same operator, and only their loads are discretised. Each pattern
    meets ``rtol`` on its own right-hand side either way.

    Measured on the quick phantom (pressure + gravity + chest wall, rtol 1e-8, 2-core
    machine loaded): one cold solve per pattern, pressure 16 and gravity 18 iterations;
    gravity started from the Galerkin projection onto the pressure solve's 16 A-conjugate
    directions 19, with those directions deflated 16 (at 2 × 16 stored vectors, 272 MB),
    with smooth polynomial fields (degree ≤ 2, 30 vectors) deflated 18 — none pays for
    itself. Block CG (``block=True``): 17 iterations for both, but a block iteration costs
    1.9 × a single one with the machine heavily loaded (load average 6: the whole cycle
    0.90–0.95 × one solve per pattern, medians of 3 interleaved rounds, twice) and 2.2–2.3 ×
    with it less loaded (load 3: 0.95–1.01 ×; one benchmark run 1.13 ×), so it does not
    pay and is not the default. The progress bar shows single solves only.
    """
    from voxlung.mechanics.problem import progress_callback

    say = say or (lambda s: None)
    solver = None
    out = {}
    systems = {}
    first = None
    for name, prob in problems.items():
        reuse = first is not None and prob.same_operator(first.problem)
        systems[name] = prob.discretise(operator_of=first if reuse else None)
        first = first or systems[name]
    names = list(problems)
    pair = (block and len(names) == 2 and solver_spec.method == "gmg"
            and systems[names[1]].operator is first.operator)
    # the pair path runs on box arrays (GeometricMultigrid.supports_pair)
    solver = (first.solver(solver_spec.method, {"storage": "box"} if pair else None)
              if names else None)
    if pair:
        say(f"solving the {' and '.join(names)} patterns together (block CG)")
        xs, infos = solver.solve_pair(*(systems[n].rhs for n in names), rtol=solver_spec.rtol,
                                      maxiter=solver_spec.maxiter)
        return {n: systems[n].solution(x, info) for n, x, info in zip(names, xs, infos,
                                                                      strict=True)}
    for name in names:
        say(f"solving the {name} pattern")
        system = systems[name]
        if system.operator is not solver.operator:
            solver.update(system)
        callback, bar = progress_callback(progress, solver_spec.rtol)
        try:
            x, info = solver.solve(system.rhs, rtol=solver_spec.rtol,
                                   maxiter=solver_spec.maxiter, callback=callback)
        finally:
            if bar is not None:
                bar.close()
        out[name] = system.solution(x, info)
    return out


def _cycle_stats(res: CycleResult) -> dict:
    model, k = res.model, res.peak_index
    lungs = model.lungs
    p = res.patterns["pressure"]
    grid = model.grid
    # breath part of the motion at end-inhale (what a 4DCT pair shows)
    breath = res.factors["pressure"][k] * p.displacement
    mag = np.linalg.norm(breath, axis=-1)[lungs]
    # lung base: the inferior 15 % of the lungs' SI extent (world z, superior +)
    zs = grid.world_from_index(np.argwhere(lungs)[:, ::-1])[:, 2]
    base = zs <= zs.min() + 0.15 * (zs.max() - zs.min())
    si = breath[lungs][base, 2]
    # strain of the whole field at the peak (pressure and gravity)
    u_nodes = sum(res.factors[n][k] * grid.vector_to_lattice(s.nodal_displacement)
                  for n, s in res.patterns.items())
    lo, hi = p.problem.crop
    vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    eps = voxel_strain(u_nodes, grid.spacing, lungs[vs])
    pe = np.abs(principal_strains(eps)).max(axis=1)
    stats = {
        "peak_displacement_mm": float(mag.max()),
        "mean_displacement_mm": float(mag.mean()),
        "base_motion_mm": float(np.percentile(np.abs(si), 95)),
        "base_motion_direction": "inferior" if np.median(si) < 0 else "superior",
        "peak_principal_strain": float(np.percentile(pe, 99)),
        "max_principal_strain": float(pe.max()),
        "solver": {n: s.info.as_dict() for n, s in res.patterns.items()},
        "solves": len(res.patterns),
    }
    if "gravity" in res.patterns:
        g = np.linalg.norm(res.patterns["gravity"].displacement, axis=-1)[lungs]
        stats["gravity_peak_displacement_mm"] = float(g.max())
        stats["gravity_mean_displacement_mm"] = float(g.mean())
    ranges = QUIET_BREATHING
    stats["in_quiet_breathing_range"] = {
        "tidal_volume_ml": _inside(res.calibration["tidal_volume_ml"],
                                   ranges["tidal_volume_ml"]),
        "base_motion_mm": _inside(stats["base_motion_mm"], ranges["base_motion_mm"]),
        "compliance_ml_per_cmh2o": _inside(res.calibration["compliance_ml_per_cmh2o"],
                                           ranges["compliance_ml_per_cmh2o"]),
    }
    return stats


def _inside(v, rng) -> bool:
    return bool(rng[0] <= v <= rng[1])


def sample_nodal(sol, points_mm: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of a solution's nodal displacement at world points (n, 3) mm."""
    from scipy.ndimage import map_coordinates

    ng = sol.node_grid
    idx = ng.index_from_world(points_mm)  # (n, 3) as (x, y, z) indices
    coords = np.asarray(idx)[:, ::-1].T
    return np.stack([map_coordinates(sol.nodal_displacement[..., c], coords, order=1,
                                     mode="nearest") for c in range(3)], axis=-1)


def _landmark_trajectories(res: CycleResult) -> np.ndarray:
    X = res.model.landmarks
    if res.poro is not None:  # the stepped poroelastic field, not the drained superposition
        return X[None] + res.poro.sample(X)
    per = {n: sample_nodal(s, X) for n, s in res.patterns.items()}
    u = superpose(per, res.factors)
    return X[None] + u


def timed(fn, *a, **k):
    """``(result, seconds)`` of a call."""
    t0 = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0
