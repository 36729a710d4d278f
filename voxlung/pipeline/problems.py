"""The one scene → mechanics factory: the lung model, its material, its constraints and one
problem per load pattern, shared by the breathing cycle and the end-to-end chain.

* :func:`build_model` turns a :class:`~voxlung.scene.Scene` into a :class:`LungModel` (grid,
  lung mask, anchor regions, E, density, landmarks): images read, lungs segmented, the
  material applied (:func:`apply_material`, the HU rules of :mod:`voxlung.mechanics.material`).
  :func:`ellipsoid_lungs` is a small model without images for tests, benchmarks and notebooks.
* :func:`scene_numbers` measures the scales the "auto" effect decisions need.
* :func:`constraint_terms` gives the :class:`~voxlung.mechanics.MechanicsProblem` keywords of a
  scene's constraints (ν, anchors, chest-wall springs on :func:`support_faces`);
  :func:`pressure_problem` and :func:`gravity_problem` are the two load patterns on them, and
  :func:`pattern_problems` the patterns a scene's effects switch on (:func:`scene_problems` for
  a scene alone).
* :func:`unit_pressure_load` and :func:`volume_change_ml` measure a solution's lung volume
  change, ``ΔV = −f₁ · u`` (exact for the discrete field).

The cycle (:mod:`voxlung.pipeline.cycle`) solves the patterns and superposes them in time; the
chain (:mod:`voxlung.pipeline.chain`) builds its calibrated, fused and inverse models from the
same pieces.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.mechanics.material import hu_to_density, hu_to_E
from voxlung.scene import Scene, SceneError
from voxlung.scene.effects import THRESHOLDS, SceneNumbers, bulk_modulus, decide_effects

__all__ = ["LungModel", "MODEL_MASKS", "build_model", "apply_material", "ellipsoid_lungs",
           "scene_numbers", "target_volume_ml", "check_targets", "inferior_surface",
           "support_faces", "constraint_terms", "pressure_problem", "gravity_problem",
           "pattern_problems", "scene_problems", "unit_pressure_load", "volume_change_ml",
           "UnsupportedGravityError"]

#: the regions of a :class:`LungModel` (``masks``) that a phantom or a segmentation gives
MODEL_MASKS = ("lungs", "lung_left", "lung_right", "apex", "hilum")


class UnsupportedGravityError(InputError):
    """Gravity is on but nothing that can carry the lung's weight is (no chest-wall support)."""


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
    truth_inclusions : tuple of dict
        The phantom's inclusions (``E_truth = "inclusions"``: name, kind, ``centre_mm`` LPS,
        ``radius_mm``, ``contrast``, lung; :attr:`voxlung.phantom.Phantom.inclusions`), or
        empty.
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
    truth_inclusions: tuple = field(default=(), repr=False)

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

    Raises
    ------
    SceneError, InputError
        Missing files, an empty lung, a map on another grid.
    """
    from voxlung.scene.files import check_scene_files

    check_scene_files(scene)  # every file the scene names, before any is read
    say = progress or (lambda s: None)
    v = scene.volume
    model = _phantom_model(v, say) if v.source == "phantom" else _image_model(scene, say)
    if not model.lungs.any():
        raise SceneError("the lung mask is empty: check [labels]")
    return apply_material(scene, dataclasses.replace(model, description=_description(v)))


def _phantom_model(v, say) -> LungModel:
    """The phantom of ``[volume]``: its reference phase, labels, truth E, density, landmarks,
    inhale phase and true displacement; E and density not yet applied (zeros)."""
    from voxlung.phantom import make_phantom

    say(f"building the {v.size} phantom (seed {v.seed}"
        + (f", {v.motion} motion" if v.motion != "analytic" else "")
        + (f", E truth {v.E_truth}" if v.E_truth != "default" else "") + ")")
    ph = make_phantom(v.size, seed=v.seed, motion=v.motion, E_truth=v.E_truth)
    grid = ph.grid
    masks = {k: ph.masks[k].copy() for k in MODEL_MASKS}
    vol = [m.sum() * grid.voxel_volume / 1000.0 for m in ph.lung_masks_phase]
    dV_phases = float(vol[v.inhale_phase] - vol[v.reference_phase])
    truth_u = ph.displacement(v.inhale_phase) - ph.displacement(v.reference_phase)
    return LungModel(grid, masks, np.zeros(grid.shape), np.zeros(grid.shape),
                     ph.ct[v.reference_phase], ph.landmarks[v.reference_phase],
                     ph.landmarks[v.inhale_phase], dV_phases, "", truth_E=ph.E,
                     truth_density=ph.density, ct_inhale=ph.ct[v.inhale_phase],
                     truth_displacement=truth_u, truth_inclusions=tuple(ph.inclusions))


def _image_model(scene: Scene, say) -> LungModel:
    """The CT or 4DCT of ``[volume]``: the reference phase read (or synthesised), its lungs
    labelled, the inhale phase read where the calibration or the chain needs it and, for
    ``calibrate = "phases"``, segmented; E and density not yet applied (zeros)."""
    from voxlung.io import read_image

    v = scene.volume
    paths = [scene.path(v.ct)] if v.source == "ct" else [scene.path(p) for p in v.phases]
    ref_path = paths[0] if v.source == "ct" else paths[v.reference_phase]
    say(f"reading {ref_path}")
    ct, grid = read_image(ref_path, canonical=True)
    if ct.ndim != 3:
        raise SceneError(f"volume: {ref_path} is a vector image, not a CT")
    landmarks = landmarks_inhale = ct_inhale = truth_u = dV_phases = None
    phases = scene.loading.calibrate == "phases"
    if v.source == "4dct" and (phases or scene.chain is not None):
        # read (and checked against the reference grid) before any segmentation
        inh_path = paths[v.inhale_phase]
        say(f"reading {inh_path}")
        ct_inhale, grid_i = read_image(inh_path, canonical=True)
        grid.check_same(grid_i, f"phase {inh_path}")
        if ct_inhale.ndim != 3:
            raise SceneError(f"volume: {inh_path} is a vector image, not a CT")
    if v.synthetic_motion is not None:
        ct, ct_inhale, grid, landmarks, landmarks_inhale, truth_u = _synthetic_phases(
            v.synthetic_motion, ct, grid, say)
    masks = _labels_for(scene, ct, grid, say)
    if v.synthetic_motion is not None and phases:
        say("segmenting the synthetic inhale phase (the CT)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dV_phases = _segmented_volume_change(ct_inhale, grid, "inhale phase (the CT)",
                                                 masks["lungs"], grid)
    if v.source == "4dct" and phases:
        say(f"segmenting {inh_path}")
        dV_phases = _segmented_volume_change(ct_inhale, grid_i, str(inh_path),
                                             masks["lungs"], grid)
    return LungModel(grid, masks, np.zeros(grid.shape), np.zeros(grid.shape), ct, landmarks,
                     landmarks_inhale, dV_phases, "", ct_inhale=ct_inhale,
                     truth_displacement=truth_u)


def _segmented_volume_change(ct_i, grid_i: VoxelGrid, name: str, lungs: np.ndarray,
                             grid: VoxelGrid) -> float:
    """The inhale phase's segmented lung volume minus the reference lungs' volume, mL."""
    from voxlung.segment import segment_lungs

    seg_i = segment_lungs(ct_i, grid_i, name=name)
    return float(seg_i.volumes_ml["lungs"] - lungs.sum() * grid.voxel_volume / 1000.0)


def _description(v) -> str:
    """The model's description line, from ``[volume]``."""
    sm = v.synthetic_motion
    ct_desc = f"CT {v.ct}" if sm is None else (
        f"CT {v.ct} (end-inhale) and its synthetic exhale ({sm.model} motion, "
        f"{sm.base_motion_mm:g} mm, density change {'on' if sm.density_change else 'off'}, "
        f"noise {sm.noise_hu:g} HU, seed {sm.seed}) on a "
        f"{sm.coarsen * sm.source_coarsen}× coarser lattice")
    extra = ", ".join(x for x in ((f"{v.motion} motion" if v.motion != "analytic" else ""),
                                  ("E with inclusions" if v.E_truth == "inclusions" else ""))
                      if x)
    return {"phantom": f"the {v.size} phantom (seed {v.seed}{', ' + extra if extra else ''})",
            "ct": ct_desc,
            "4dct": f"4DCT reference phase {v.phases[v.reference_phase] if v.phases else ''}"
            }[v.source]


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
        E = np.asarray(_scalar_image(scene, "material.E_map", m.E_map, grid),
                       dtype=np.float64)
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
        return {k: seg.masks[k] for k in MODEL_MASKS}
    arr = _label_image(scene, "labels.file", lab.file, grid)
    lungs = np.isin(arr, lab.lung_values)
    if not lab.allow_non_lung_mask:
        from voxlung.segment import check_lung_mask, sidecar_lung_hint

        check_lung_mask(ct, lungs, grid, what=f"labels.file {lab.file} (lung_values "
                        f"{list(lab.lung_values)})",
                        override="set labels.allow_non_lung_mask = true",
                        hint=sidecar_lung_hint(scene.path(lab.file), lab.lung_values))
    masks = {"lungs": lungs}
    if len(lab.lung_values) >= 2:
        masks["lung_left"] = arr == lab.lung_values[0]
        masks["lung_right"] = arr == lab.lung_values[1]
    if lab.regions_file:
        reg = _label_image(scene, "labels.regions_file", lab.regions_file, grid)
        masks["apex"] = (reg == 1) & lungs
        masks["hilum"] = (reg == 2) & lungs
    return masks


def _scalar_image(scene: Scene, key: str, path: str, grid: VoxelGrid) -> np.ndarray:
    """The image a scene key names, read and checked: on ``grid``, one value per voxel."""
    from voxlung.io import read_image

    arr, g = read_image(scene.path(path), canonical=True)
    grid.check_same(g, f"{key} {path}")
    if arr.ndim != 3:
        raise SceneError(f"{key} {path}: a vector image (array shape {arr.shape}); give an "
                         "image with one value per voxel")
    return arr


def _label_image(scene: Scene, key: str, path: str, grid: VoxelGrid) -> np.ndarray:
    """A label image of the scene (integers on ``grid``); a non-integer image is refused
    (rounding it would move voxels between labels without a word)."""
    arr = _scalar_image(scene, key, path, grid)
    if arr.dtype.kind == "f" and not np.array_equal(arr, np.round(arr)):
        raise SceneError(f"{key} {path}: holds non-integer values; give a label image "
                         "(integer labels)")
    return arr.astype(np.int64)


# ------------------------------------------------------------------ scales and targets
def scene_numbers(scene: Scene, model: LungModel) -> SceneNumbers:
    """The physical scales of a scene for the "auto" decisions (SI), with the scene's
    material applied to the model."""
    model = apply_material(scene, model)
    lungs = model.lungs
    length_m = _height_mm(lungs, model.grid) / 1000.0
    E = model.E[lungs]
    E_mean = float(E.mean())
    cv = float(E.std() / E_mean)
    rho = float(model.density[lungs].mean())
    nu = scene.material.nu
    V = model.lung_volume_ml
    target = target_volume_ml(scene, model)

    if target is not None:
        eps_v = target / V
        pressure = bulk_modulus(E_mean, nu) * eps_v
    else:
        eps_v = None
        pressure = abs(scene.loading.amplitude_Pa or 0.0) or 1.0
    g = float(np.linalg.norm(scene.loading.gravity_m_s2))
    return SceneNumbers(length_m, E_mean, cv, rho, nu, pressure, eps_v, g)


def _height_mm(mask: np.ndarray, grid: VoxelGrid) -> float:
    """Extent along world z (SI) of the lattice bounding box of ``mask``, voxel faces to
    faces, mm: the mask's height in any axis order (exact for an axis-aligned grid)."""
    dz = grid.direction[2] * grid.spacing  # world z step per lattice index (i, j, k)
    z = grid.origin[2]
    for a in range(3):  # array axis a is lattice axis 2 - a
        occupied = np.flatnonzero(mask.any(axis=tuple(b for b in range(3) if b != a)))
        ends = np.array([occupied[0], occupied[-1]]) * dz[2 - a]
        z = z + np.array([ends.min(), ends.max()])
    return float(z[1] - z[0] + np.abs(dz).sum())


def target_volume_ml(scene: Scene, model: LungModel) -> float | None:
    """The lung volume change the scene calibrates to, mL (``calibrate = "volume"``: the
    target; ``"phases"``: the phases' segmented change), or None without calibration.

    Raises
    ------
    SceneError
        ``"phases"`` without an inhale phase, or with one no larger than the reference.
    """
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
    target = target_volume_ml(scene, model)
    if target is not None and target >= model.lung_volume_ml:
        raise SceneError(f"loading.target_volume_ml = {target:g}: larger than the lung itself "
                         f"({model.lung_volume_ml:.0f} mL); a tidal volume is a fraction of it "
                         "(quiet breathing 400–600 mL)")


# ------------------------------------------------------------------ constraints and patterns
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


def support_faces(scene: Scene, lungs: np.ndarray, grid: VoxelGrid) -> np.ndarray | None:
    """The voxels whose exposed faces carry the chest wall's springs: ``"costal"`` — every lung
    voxel but the diaphragmatic surface (:func:`inferior_surface`); ``"all"`` — None (every
    exposed face of the mask)."""
    if scene.constraints.chest_wall_faces == "costal":
        return lungs & ~inferior_surface(lungs, grid)
    return None


def constraint_terms(scene: Scene, anchors: np.ndarray, *, chest_wall: bool,
                     support: np.ndarray | None = None) -> dict:
    """The :class:`~voxlung.mechanics.MechanicsProblem` keywords of a scene's material ν and
    constraints on one lattice.

    Parameters
    ----------
    scene : Scene
    anchors : bool ndarray ``grid.shape``
        The clamped voxels (u = 0); none when empty.
    chest_wall : bool
        The ``chest_wall`` effect is on: normal springs of
        ``constraints.chest_wall_stiffness_Pa_per_mm`` (Pa/mm) in the scene's spring mode.
    support : bool ndarray ``grid.shape`` or None
        The voxels whose exposed faces carry the springs (:func:`support_faces`); None: all.

    Returns
    -------
    dict
        ``nu``, ``anchors`` and, with the chest wall, ``support_stiffness``, ``support_mode``
        and ``support_faces``.
    """
    terms = {"nu": scene.material.nu, "anchors": anchors if anchors.any() else None}
    if chest_wall:
        terms["support_stiffness"] = scene.constraints.chest_wall_stiffness_Pa_per_mm
        # default: springs along the smoothed pleural normal, the lung slides along the wall
        terms["support_mode"] = scene.constraints.chest_wall_springs
        if support is not None:
            terms["support_faces"] = support
    return terms


def pressure_problem(grid: VoxelGrid, lungs: np.ndarray, E, terms: dict, *,
                     pressure_Pa: float = 1.0):
    """The pleural-pressure pattern: ``pressure_Pa`` on the exposed faces of the lungs (Pa;
    negative inflates), E in Pa, the constraints ``terms`` (:func:`constraint_terms`)."""
    from voxlung.mechanics import MechanicsProblem

    return MechanicsProblem(grid, lungs, E, pleural_pressure=pressure_Pa, **terms)


def gravity_problem(grid: VoxelGrid, lungs: np.ndarray, E, terms: dict, *,
                    density: np.ndarray, gravity_m_s2):
    """The gravity pattern: the lungs' weight ``ρ g`` (kg/m³, m/s² LPS) as a body force, E in
    Pa, the constraints ``terms`` (:func:`constraint_terms`)."""
    from voxlung.mechanics import MechanicsProblem

    return MechanicsProblem(grid, lungs, E, density=density, gravity=gravity_m_s2, **terms)


def scene_problems(scene: Scene, model: LungModel) -> dict:
    """The static load patterns of a scene as :class:`~voxlung.mechanics.MechanicsProblem`.

    The same problems :func:`~voxlung.pipeline.cycle.solve_cycle` solves (its material, effect
    decisions, anchors and chest-wall support): ``{"pressure": unit pleural pressure (1 Pa),
    "gravity": body force}``, gravity only when that effect is on. For benchmarks and
    studies of one static solve.
    """
    model = apply_material(scene, model)
    numbers = scene_numbers(scene, model)
    return pattern_problems(scene, model, numbers, decide_effects(scene, numbers))


def pattern_problems(scene: Scene, model: LungModel, numbers: SceneNumbers,
                     decisions: dict) -> dict:
    """The load patterns the decided effects switch on, on one operator.

    Parameters
    ----------
    scene : Scene
    model : LungModel
        With the scene's material applied (:func:`apply_material`).
    numbers : SceneNumbers
        :func:`scene_numbers` (the mean E when heterogeneity is off).
    decisions : dict name → EffectDecision

    Returns
    -------
    dict name → MechanicsProblem
        ``"pressure"`` (1 Pa) and, with gravity on, ``"gravity"``; both share E (the model's,
        or its mean over the lungs with heterogeneity off) and the constraints.

    Raises
    ------
    UnsupportedGravityError
        Gravity on, the chest wall off, and the anchors alone would carry the weight with a
        strain ``ρgL/E`` above the small-strain threshold.
    """
    on = {k: d.enabled for k, d in decisions.items()}
    lungs = model.lungs
    E = model.E if on["heterogeneity"] else np.where(lungs, numbers.E_mean_Pa, 0.0)
    anchors = model.anchors(scene.constraints.anchors)
    if on["gravity"] and not on["chest_wall"]:
        _check_weight_carried(scene, numbers)
    support = support_faces(scene, lungs, model.grid) if on["chest_wall"] else None
    terms = constraint_terms(scene, anchors, chest_wall=on["chest_wall"], support=support)
    problems = {"pressure": pressure_problem(model.grid, lungs, E, terms)}
    if on["gravity"]:
        problems["gravity"] = gravity_problem(model.grid, lungs, E, terms,
                                              density=model.density,
                                              gravity_m_s2=scene.loading.gravity_m_s2)
    return problems


def _check_weight_carried(scene: Scene, numbers: SceneNumbers) -> None:
    """Gravity without the chest wall: the anchors alone carry the weight, refused when the
    strain ``ρgL/E`` that takes is beyond small strain."""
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


# ------------------------------------------------------------------ the volume functional
def volume_change_ml(sol, unit_load: np.ndarray) -> float:
    """Volume change of the mask for a solution, mL: ``ΔV = ∮ u·n dA = −f₁ · u`` with
    ``f₁`` the nodal load of a unit pressure on the exposed faces (exact for the discrete
    field); ``unit_load`` in mm² per node along the lattice axes on the solution's node grid."""
    u_lat = sol.grid.vector_to_lattice(sol.nodal_displacement)
    return float(-np.vdot(unit_load, u_lat) / 1000.0)


def unit_pressure_load(problem) -> np.ndarray:
    """The nodal load ``f₁`` of a unit pressure on the exposed faces of a problem's mask, on
    its cropped node grid (mm² per node along the lattice axes): the volume functional of
    :func:`volume_change_ml`."""
    from voxlung.mechanics.loads import pressure_load

    lo, hi = problem.crop
    vs = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    return pressure_load(problem.mask[vs], problem.grid.spacing, 1.0)
