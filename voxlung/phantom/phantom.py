"""The synthetic 4DCT lung phantom with exact ground truth (:func:`make_phantom`).

One factory builds it for the demo, tests, benchmarks, notebooks and the command line.
Everything is deterministic by ``seed``.

Frames and units: the phantom grid has identity direction and its box centred on the world
origin, so world LPS millimetres *are* the anatomy's reference frame
(:mod:`voxlung.phantom.anatomy`). HU for CT values, Pa for E, kg/m³ for density, mm for
displacements and landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import LabelMap, VoxelGrid
from voxlung.lattice import nearest_fill
from voxlung.mechanics.material import hu_to_density
from voxlung.phantom import anatomy as A
from voxlung.phantom.motion import (
    N_PHASES,
    REFERENCE_PHASE,
    AnalyticMotion,
    breathing_amplitude,
)
from voxlung.phantom.trees import grow_tree, sample_points, tube_signed_distance
from voxlung.segment import SEGMENT_LABELS

__all__ = ["Phantom", "make_phantom", "phantom_grid", "LABELS", "N_LANDMARKS", "SIZES"]

#: lattice of each size: (shape z, y, x), spacing (x, y, z) mm
SIZES = {
    "tiny": ((40, 38, 52), (5.0, 5.0, 5.0)),
    "quick": ((80, 76, 104), (2.5, 2.5, 2.5)),
    "full": ((80, 190, 260), (1.0, 1.0, 2.5)),
}
#: tissue labels of :attr:`Phantom.labels` (exclusive; drawn body, bone, heart, lungs,
#: airway, vessel, tumour, later ones over earlier ones). The lungs and the airway carry
#: :func:`~voxlung.segment.segment_lungs`' numbers (``SEGMENT_LABELS``: lung_left 1,
#: lung_right 2, airway 3), so a phantom folder's ``labels.nii.gz`` and a segmentation select
#: the same lungs by number. Before 2026-12 they were body 1, bone 2, heart 3, lung_right 4,
#: lung_left 5, airway 6: a folder of that time names them in its ``labels.json`` sidecar,
#: which every reader by name follows (:func:`voxlung.io.read_labels`).
LABELS = {**SEGMENT_LABELS, "body": 4, "bone": 5, "heart": 6, "vessel": 7, "tumour": 8}
#: region labels of :attr:`Phantom.regions` (subsets of the lungs)
REGION_LABELS = {"apex": 1, "hilum": 2}
N_LANDMARKS = 300

# HU of the tissues (clean reference, end-exhale)
HU = {"air": -1000.0, "fat": -100.0, "muscle": 40.0, "abdomen": 55.0, "heart": 40.0,
      "rib": 650.0, "spine": 450.0, "blood": 40.0, "airway": -1000.0, "tumour": 30.0,
      "parenchyma": -790.0}
# Young's modulus (Pa): lung from ~10 Pa at the apex to ~4 kPa at the base, log-linear
E_APEX, E_BASE, E_TUMOUR_FACTOR = 10.0, 4000.0, 20.0
E_OTHER = {"body": 1.0e4, "heart": 1.0e4, "bone": 1.0e7}


def phantom_grid(size: str = "quick") -> VoxelGrid:
    """The lattice of a phantom size: ``"tiny"`` (5 mm isotropic, 52 × 38 × 40 voxels, for
    tests), ``"quick"`` (2.5 mm isotropic, 104 × 76 × 80) or ``"full"`` (1 × 1 × 2.5 mm,
    260 × 190 × 80); box 260 × 190 × 200 mm centred on the origin."""
    if size not in SIZES:
        raise InputError(f"phantom size must be one of {sorted(SIZES)}, got {size!r}")
    shape, spacing = SIZES[size]
    spacing = np.asarray(spacing, float)
    extent = spacing * np.array(shape[::-1])
    if not np.allclose(extent, A.REF_EXTENT):
        raise AssertionError("phantom size table does not match the anatomy box")
    return VoxelGrid(shape, spacing, origin=-extent / 2.0 + spacing / 2.0)


@dataclass
class Phantom:
    """A synthetic 4DCT with its ground truth (see :func:`make_phantom`).

    Attributes
    ----------
    grid : VoxelGrid
        The reference (end-exhale) lattice of every field.
    ct : list of 10 float32 arrays ``[z, y, x]``
        HU per phase, phase ``p`` at ``10 p`` % of the cycle (0 = end-inhale).
    reference_phase : int
        The end-exhale phase (5): ``displacement(reference_phase) == 0``.
    labels : LabelMap
        Exclusive tissue labels :data:`LABELS` (``lung_*`` = parenchyma not covered by the
        airway, vessel or tumour labels).
    regions : LabelMap
        ``apex`` and ``hilum`` regions (:data:`REGION_LABELS`).
    masks : dict of bool arrays
        ``"lungs"``, ``"lung_left"``, ``"lung_right"`` (whole lungs, embedded vessels, airways
        and tumour included — the mechanics domain), ``"apex"``, ``"hilum"``, ``"tumour"``,
        ``"vessel"``, ``"airway"``, ``"bone"``, ``"body"`` (inside the skin). They may overlap.
    E : float64 array, Pa
        Young's modulus: heterogeneous in the lungs (log-linear ~10 Pa at the apex to ~4 kPa at
        the base with a smooth ±15 % random texture), tumour 20× the parenchyma it replaces;
        1e4 Pa soft tissue, 1e7 Pa bone, 0 outside the body (no material).
    density : float64 array, kg/m³
        From the clean end-exhale HU: ``max(HU + 1000, 1.2)`` (lung parenchyma ≈ 170–250).
    landmarks : float64 array ``(10, 300, 3)``, LPS mm
        Truth positions in every phase (vessel bifurcations first, then points spread through
        both lungs); ``landmarks[p] = X + u_p(X)`` with ``X = landmarks[reference_phase]``.
    lung_masks_phase : list of 10 bool arrays
        The lungs as they lie in each phase image.
    hu_clean : float32 array
        The noise-free end-exhale CT.
    amplitude : ndarray (10,)
        Breathing amplitude per phase (1 end-inhale, 0 end-exhale).
    seed, size, motion, E_truth : the factory's arguments.
    inclusions : list of dict
        ``E_truth="inclusions"``: each inclusion's ``name``, ``kind`` (stiff / soft),
        ``centre_mm`` (LPS), ``radius_mm``, ``contrast`` (E over the background E) and
        ``lung`` (:data:`voxlung.phantom.inclusions.INCLUSIONS`), plus ``voxels`` (the ball
        ∩ its lung, tumour excluded, on :attr:`grid`); empty otherwise.
    mechanical : dict or None
        ``motion="mechanical"``: the forward solve's record (refine, anchors, ν, chest-wall
        springs, the pleural pressure that made the end-inhale motion, Pa; solver report).
    """

    grid: VoxelGrid
    ct: list
    reference_phase: int
    labels: LabelMap
    regions: LabelMap
    masks: dict
    E: np.ndarray
    density: np.ndarray
    landmarks: np.ndarray
    lung_masks_phase: list
    hu_clean: np.ndarray
    amplitude: np.ndarray
    seed: int
    size: str
    motion: str
    _U: np.ndarray = field(repr=False)
    _lung_field: object = field(repr=False, default=None)
    E_truth: str = "default"
    inclusions: list = field(default_factory=list)
    mechanical: dict | None = None

    @property
    def n_phases(self) -> int:
        return len(self.ct)

    @property
    def phase_fractions(self) -> np.ndarray:
        """Position of each phase in the cycle, 0.0 … 0.9."""
        return np.arange(self.n_phases) / self.n_phases

    def _check_phase(self, phase: int) -> int:
        if not (0 <= int(phase) < self.n_phases) or int(phase) != phase:
            raise InputError(f"phase must be an integer 0..{self.n_phases - 1}, got {phase!r}")
        return int(phase)

    def displacement(self, phase: int) -> np.ndarray:
        """Truth displacement of ``phase`` on the reference grid.

        Returns
        -------
        u : float64 array, shape ``grid.shape + (3,)``, mm, LPS components (x, y, z)
            Maps the reference (end-exhale) voxel centre ``X`` to ``X + u(X)`` in ``phase``.
            Lung voxels follow the lung motion, all others the chest-wall/abdomen motion: the
            field jumps tangentially at the pleura (sliding).
        """
        p = self._check_phase(phase)
        return self.amplitude[p] * self._U

    def jacobian_determinant(self, phase: int, region: str = "lungs") -> np.ndarray:
        """``det(I + ∇u)`` of ``phase`` on the reference grid, from the smooth field of
        ``region`` (``"lungs"``: lung motion, ``"wall"``: the motion outside the lungs)
        evaluated everywhere (central differences, h = 0.25 mm). Dimensionless."""
        p = self._check_phase(phase)
        if self._lung_field is None:  # mechanical truth: differences on the grid
            lungs = self.masks["lungs"]
            inside = lungs if region == "lungs" else ~lungs
            u = np.stack([nearest_fill(self._U[..., c], inside) for c in range(3)], axis=-1)
            G = np.stack([np.stack(np.gradient(self.amplitude[p] * u[..., c],
                                               *self.grid.spacing_zyx)[::-1], axis=-1)
                          for c in range(3)], axis=-2)
            return np.linalg.det(np.eye(3) + G)
        model = self._lung_field
        fieldfn = {"lungs": model.lung_field, "wall": model.wall_field}[region]
        return _jacobian_det(fieldfn, self.grid.voxel_centres(), self.amplitude[p])


def _jacobian_det(fieldfn, X: np.ndarray, a: float, h: float = 0.25) -> np.ndarray:
    """det(I + a ∇U) at points ``X`` (..., 3) by central differences of the analytic field."""
    G = np.empty(X.shape[:-1] + (3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        G[..., :, j] = (fieldfn(X + e) - fieldfn(X - e)) / (2.0 * h)
    F = np.eye(3) + a * G
    return np.linalg.det(F)


# --------------------------------------------------------------------------- building blocks
def _random_field(shape, sigma_vox, rng) -> np.ndarray:
    g = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_vox,
                                mode="wrap")
    return g / max(float(g.std()), 1e-12)


def _sample(image: np.ndarray, grid: VoxelGrid, X: np.ndarray) -> np.ndarray:
    """Trilinear samples of ``image`` at world points ``X`` (..., 3)."""
    idx = grid.index_from_world(X)
    coords = [idx[..., 2].ravel(), idx[..., 1].ravel(), idx[..., 0].ravel()]
    vals = ndimage.map_coordinates(image, coords, order=1, mode="nearest")
    return vals.reshape(X.shape[:-1])


def _continue_harmonic(values: np.ndarray, mask: np.ndarray, spacing_zyx, band: np.ndarray,
                       *, rtol: float = 1e-6) -> np.ndarray:
    """``values`` (``mask.shape`` or ``mask.shape + (C,)``) inside ``mask``, continued outside
    it *smoothly*: harmonic (discrete Laplace, spacing-weighted 7-point stencil) in
    ``band & ~mask`` with the mask's values and, beyond ``band``, the nearest-mask copy of
    :func:`nearest_fill` as Dirichlet data (Neumann at the array border).

    Why not :func:`nearest_fill` alone: the nearest-voxel copy jumps where the nearest mask voxel
    changes (between the lungs, above the apex), so a motion field continued that way folds
    outside the lungs (``|∇U|`` up to 4.4 on the mechanical truth of the ``"quick"`` phantom)
    and ``X + U(X) = y`` has no solution there; the harmonic continuation is smooth (there
    ``|∇U| < 1``). Solved by Jacobi-preconditioned CG, one solve per component (seconds).
    """
    from scipy import sparse
    from scipy.sparse.linalg import cg

    idx = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    out = np.asarray(values, dtype=np.float64)[tuple(idx)]
    vec = out.reshape(mask.shape + (-1,))  # view: (..., C)
    unk = np.flatnonzero(band & ~mask)
    n = unk.size
    if n == 0:
        return out
    num = np.full(mask.size, -1, dtype=np.int64)
    num[unk] = np.arange(n)
    coords = np.unravel_index(unk, mask.shape)
    flat = vec.reshape(mask.size, -1)
    diag = np.zeros(n)
    rhs = np.zeros((n, flat.shape[1]))
    rows, cols, vals = [], [], []
    for ax in range(3):
        w = 1.0 / float(spacing_zyx[ax]) ** 2
        stride = int(np.prod(mask.shape[ax + 1:]))
        for s in (-1, 1):
            ok = (coords[ax] + s >= 0) & (coords[ax] + s < mask.shape[ax])
            i_ok = np.flatnonzero(ok)
            nb = unk[ok] + s * stride
            j = num[nb]
            diag[i_ok] += w
            inner = j >= 0
            rows.append(i_ok[inner])
            cols.append(j[inner])
            vals.append(np.full(int(inner.sum()), -w))
            rhs[i_ok[~inner]] += w * flat[nb[~inner]]  # Dirichlet neighbours
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(diag)
    A = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n, n))
    M = sparse.diags(1.0 / diag)
    for c in range(flat.shape[1]):
        x, info = cg(A, rhs[:, c], x0=flat[unk, c], rtol=rtol, maxiter=5000, M=M)
        if info != 0:  # pragma: no cover - an SPD system: CG converges
            from voxlung.errors import ConvergenceError

            raise ConvergenceError(f"harmonic continuation of the lung field: CG did not "
                                   f"converge in 5000 iterations (info {info})")
        flat[unk, c] = x
    return out


def _farthest_points(cands: np.ndarray, chosen: np.ndarray, n: int,
                     rng: np.random.Generator) -> np.ndarray:
    """Add ``n`` points of ``cands`` one by one, each the farthest from all chosen so far."""
    d = np.full(len(cands), np.inf)
    for c in chosen:
        d = np.minimum(d, np.sum((cands - c) ** 2, axis=1))
    picked = []
    if len(chosen) == 0:
        first = int(rng.integers(len(cands)))
        picked.append(first)
        d = np.minimum(d, np.sum((cands - cands[first]) ** 2, axis=1))
    while len(picked) < n:
        i = int(np.argmax(d))
        picked.append(i)
        d = np.minimum(d, np.sum((cands - cands[i]) ** 2, axis=1))
    return cands[np.array(picked[:n], dtype=int)]


# --------------------------------------------------------------------------- factory
def make_phantom(size: str = "quick", *, seed: int = 0, motion: str = "analytic",
                 noise_hu: float = 15.0, mechanical_refine: int = 2,
                 E_truth: str = "default") -> Phantom:
    """Build the synthetic 4DCT lung phantom with exact motion, labels, E, density, landmarks.

    Parameters
    ----------
    size : {"tiny", "quick", "full"}
        ``"quick"``: 2.5 mm voxels, 104 × 76 × 80 (≈ 0.63 M voxels), a few seconds — the demo and
        test default. ``"full"``: 1 × 1 × 2.5 mm, 260 × 190 × 80 (≈ 4 M voxels), for benchmarks.
        ``"tiny"``: 5 mm voxels, 52 × 38 × 40 (79 k voxels), for tests that need a whole
        phantom cheaply (the mechanical one with ``mechanical_refine=1``: ≈ 18 s on a loaded
        2-core machine); vessels and airways are only partial-volume blur at this size.
    seed : int
        Seeds everything random: vessel and airway trees, tumour position and size, parenchyma
        texture, E texture, motion amplitudes (±10–15 %), CT noise.
    motion : {"analytic", "mechanical"}
        ``"analytic"`` (default): the solver-independent model of
        :mod:`voxlung.phantom.motion` — diaphragm-driven SI motion (≈ 13–16 mm at the base,
        fading to the apex), rib-driven LR/AP expansion (3–5 mm), sliding at the pleura, an
        invertible map (det J > 0) and mass-preserving lung intensities.
        ``"mechanical"``: motion from voxlung's own forward solve
        (:func:`voxlung.phantom.mechanical.mechanical_motion`). **Inverse-crime risk**: a
        phantom made by the same discretisation that an inverse method then uses flatters that
        method; prefer ``"analytic"`` for registration and validation claims.
        The forward solve runs on a ``mechanical_refine``-times finer lattice (2 by default:
        22 min for ``"quick"`` measured on a heavily loaded 2-core machine) loaded by a
        pleural-pressure drop scaled so that the peak motion is 15 mm; outside the lungs the
        motion is zero. The phases are built by inverting the lung map with the lung field
        continued *smoothly* outside the lungs (harmonic; a nearest-voxel copy folds there)
        and Newton steps where the soft apex stretches (``det J ≈ 2``), see
        :meth:`~voxlung.phantom.motion.AnalyticMotion.invert`.
    noise_hu : float
        Standard deviation of the white CT noise added to every phase (HU).
    mechanical_refine : int
        Sub-voxels per voxel and axis of the mechanical solve.
    E_truth : {"default", "inclusions"}
        The lungs' true E. ``"default"``: log-linear ~10 Pa apex → ~4 kPa base with a
        ±15 % texture, the tumour 20× stiffer. ``"inclusions"``
        (:mod:`voxlung.phantom.inclusions`): a 500 Pa apex → 1500 Pa base gradient with the
        same texture, two stiff (3×) and two soft (1/3×) balls of 18 mm radius the CT does not
        show, the tumour 20× stiffer; with ``motion="mechanical"`` the motion is then solved
        under :data:`voxlung.phantom.mechanical.SCENE_PHYSICS` (apex and hilum anchored,
        uniform pleural pressure, no chest-wall springs, ν 0.35), the physics the mechanical
        demo scene declares (the default E keeps the hilum anchor and 0.5 Pa/mm springs).
        Its milder contrast keeps the solve well conditioned: the ``"quick"`` inclusions
        phantom with its mechanical motion took about 1.5 min more than the analytic one
        (loaded 2 cores), not the 22 min of the default E.

    Returns
    -------
    Phantom
    """
    if motion not in ("analytic", "mechanical"):
        raise InputError(f"motion must be 'analytic' or 'mechanical', got {motion!r}")
    if E_truth not in ("default", "inclusions"):
        raise InputError(f"E_truth must be 'default' or 'inclusions', got {E_truth!r}")
    if not np.isfinite(noise_hu) or noise_hu < 0:
        raise InputError(f"noise_hu must be a finite value >= 0 HU, got {noise_hu}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    grid = phantom_grid(size)
    # one random stream, drawn in a fixed order: trees, tumour, CT texture, E texture,
    # motion amplitudes, landmarks
    rng = np.random.default_rng([int(seed), 3])
    P = grid.voxel_centres()  # world == anatomy reference frame on the phantom grid

    T = _tissues(grid, P, rng, inclusions=E_truth == "inclusions")
    hu = _clean_ct(grid, P, T, rng)
    labels, regions = _label_maps(grid, T)
    masks = T.masks
    masks.update({"tumour": T.tumour, "vessel": T.vessel, "airway": T.airway, "bone": T.bone,
                  "body": T.body | T.lungs, "heart": T.heart})
    E, inclusions = _young_modulus(grid, P, T, rng, inclusions=E_truth == "inclusions")
    density = hu_to_density(hu)  # ρ = HU + 1000 (the clean CT stays below the upper clip)

    # -- motion truth
    lungs = T.lungs
    amplitude = breathing_amplitude(np.arange(N_PHASES))
    mech = None
    if motion == "analytic":
        model = AnalyticMotion.from_seed(rng)
        U = np.where(lungs[..., None], model.lung_field(P), model.wall_field(P))
    else:
        from voxlung.phantom.mechanical import SCENE_PHYSICS, mechanical_motion

        model = None
        physics = ({"anchors": SCENE_PHYSICS["anchors"], "nu": SCENE_PHYSICS["nu"],
                    "support_stiffness": SCENE_PHYSICS["support_stiffness"]}
                   if E_truth == "inclusions" else {})
        truth = mechanical_motion(grid, E, refine=mechanical_refine, **physics)
        U = truth.U
        mech = dict(truth.info)
    ct, lung_phase = _make_phases(grid, P, hu, lungs, U, model, amplitude, noise_hu, seed)

    # -- landmarks: vessel bifurcations, then spread points
    X = _choose_landmarks(grid, P, masks, T.bifurcations, rng, model)
    if model is not None:
        UX = model.lung_field(X)
    else:  # the lung field continued outwards, so sampling does not mix in the wall's zero
        UX = np.stack([_sample(nearest_fill(U[..., c], lungs), grid, X) for c in range(3)], axis=-1)
    landmarks = X[None] + amplitude[:, None, None] * UX[None]

    return Phantom(grid=grid, ct=ct, reference_phase=REFERENCE_PHASE, labels=labels,
                   regions=regions, masks=masks, E=E, density=density, landmarks=landmarks,
                   lung_masks_phase=lung_phase, hu_clean=hu, amplitude=amplitude, seed=int(seed),
                   size=size, motion=motion, _U=U, _lung_field=model, E_truth=E_truth,
                   inclusions=inclusions, mechanical=mech)


@dataclass
class _Tissue:
    """The phantom's anatomy on its grid (bool masks ``grid.shape``; distances in mm)."""

    masks: dict              # lungs, lung_left, lung_right, apex, hilum
    body: np.ndarray
    ribs: np.ndarray
    spine: np.ndarray
    sternum: np.ndarray
    bone: np.ndarray
    heart: np.ndarray
    abdomen: np.ndarray
    zd: np.ndarray           # diaphragm height under every voxel, mm
    vessel_sd: np.ndarray    # signed distance to the vessel tubes, mm
    airway_sd: np.ndarray    # signed distance to the airway tubes, mm
    vessel: np.ndarray
    airway: np.ndarray
    trachea_wall: np.ndarray
    bifurcations: np.ndarray  # (n, 3) vessel bifurcation points, mm
    tumour: np.ndarray

    @property
    def lungs(self) -> np.ndarray:
        return self.masks["lungs"]


def _tissues(grid: VoxelGrid, P: np.ndarray, rng: np.random.Generator, *,
             inclusions: bool = False) -> _Tissue:
    """Body, bones, heart, abdomen and lungs; the vessel and airway trees; the tumour (kept
    clear of the inclusions with ``inclusions``)."""
    masks = A.lung_shape_masks(grid)
    lungs = masks["lungs"]
    body = A.body(P)
    ribs, spine, sternum = A.ribs(P), A.spine(P), A.sternum(P)
    bone = (ribs | spine | sternum) & body
    heart = A.heart(P) & ~lungs
    zd = A.diaphragm_z(P[..., 0], P[..., 1])
    abdomen = body & (P[..., 2] < zd) & (A.cavity_radius(P[..., 0], P[..., 1]) < 1.0) & ~lungs
    vessel_sd, airway_sd, central_sd, bifurcations = _trees(grid, P, rng)
    vessel = (vessel_sd <= 0) & lungs
    airway = (airway_sd <= 0) & (lungs | body) & ~vessel
    trachea_wall = (central_sd > 0) & (central_sd <= 2.0) & ~lungs
    tumour = _tumour(grid, P, masks, rng, avoid_inclusions=inclusions)
    return _Tissue(masks, body, ribs, spine, sternum, bone, heart, abdomen, zd, vessel_sd,
                   airway_sd, vessel, airway, trachea_wall, bifurcations, tumour)


def _trees(grid: VoxelGrid, P: np.ndarray, rng: np.random.Generator):
    """The vessel and airway trees of both lungs (reference frame == world here), the
    trachea and main bronchi: signed distances (vessels, airways, central airways; mm) and
    the vessel bifurcations ``(n, 3)``."""
    h = float(grid.spacing.mean())
    lo, hi = -A.REF_EXTENT / 2, A.REF_EXTENT / 2
    vessel_sd = np.full(grid.shape, np.inf)
    airway_sd = np.full(grid.shape, np.inf)
    bifurcations = []
    for side in ("right", "left"):
        inside = lambda q, s=side: A.lung_side(q, s)
        root = A.hilum_point(side)
        vpts = sample_points(inside, lo, hi, 2500, rng)
        vt = grow_tree(root, vpts, r0=5.0, max_gen=8)
        keep = vt.radii >= 0.6
        tube_signed_distance(grid, P, vt.segments[keep], vt.radii[keep], out=vessel_sd)
        bifurcations.append(vt.bifurcations)
        apts = sample_points(inside, lo, hi, 1500, rng)
        at = grow_tree(root, apts, r0=4.5, max_gen=5)
        tube_signed_distance(grid, P, at.segments, at.radii, out=airway_sd)
    # trachea and main bronchi (outside the lungs)
    central = [np.array([A.TRACHEA_TOP, A.CARINA])]
    radii = [8.0]
    for side, r in (("right", 6.0), ("left", 5.5)):
        central.append(np.array([A.CARINA, A.hilum_point(side)]))
        radii.append(r)
    central_sd = tube_signed_distance(grid, P, np.array(central), np.array(radii),
                                      reach=4.0 * h)
    airway_sd = np.minimum(airway_sd, central_sd)
    return vessel_sd, airway_sd, central_sd, np.concatenate(bifurcations)


def _tumour(grid: VoxelGrid, P: np.ndarray, masks: dict, rng: np.random.Generator, *,
            avoid_inclusions: bool = False):
    """A ball of radius 9-13 mm in the right lower lung, away from the pleura (and, with
    ``avoid_inclusions``, 5 mm clear of every inclusion)."""
    lungs = masks["lungs"]
    r_t = float(rng.uniform(9.0, 13.0))
    depth = ndimage.distance_transform_edt(masks["lung_right"], sampling=grid.spacing_zyx)
    ok = (depth >= r_t + 8.0) & (P[..., 2] < 0.0) & masks["lung_right"]
    if avoid_inclusions:
        from voxlung.phantom.inclusions import INCLUSIONS

        for inc in INCLUSIONS:
            d2 = np.sum((P - np.asarray(inc.centre_mm)) ** 2, axis=-1)
            ok &= d2 > (inc.radius_mm + r_t + 5.0) ** 2
    cand = np.argwhere(ok)
    if len(cand) == 0:  # pragma: no cover - the anatomy always leaves room
        cand = np.argwhere(depth >= depth.max() * 0.8)
    centre = P[tuple(cand[rng.integers(len(cand))])]
    return (np.sum((P - centre) ** 2, axis=-1) <= r_t ** 2) & lungs


def _clean_ct(grid: VoxelGrid, P: np.ndarray, T: _Tissue, rng: np.random.Generator):
    """The clean end-exhale CT, HU (float32): tissue values, parenchyma texture and its AP
    gradient, partial-volume tubes, the tumour."""
    h = float(grid.spacing.mean())
    lungs, body = T.lungs, T.body
    hu = np.full(grid.shape, HU["air"], dtype=np.float32)
    skin_depth = ndimage.distance_transform_edt(body, sampling=grid.spacing_zyx)
    hu[body] = HU["muscle"]
    hu[body & (skin_depth <= 10.0)] = HU["fat"]
    hu[T.abdomen] = HU["abdomen"]
    hu[T.heart] = HU["heart"]
    hu[T.ribs & body] = HU["rib"]
    hu[(T.spine | T.sternum) & body] = HU["spine"]
    hu[T.trachea_wall & body] = HU["muscle"]
    yc = A.LUNG_PARAMS["right"]["yc"]
    texture = _random_field(grid.shape, 1.5 / grid.spacing_zyx, rng)
    paren = HU["parenchyma"] + 35.0 * (P[..., 1] - yc) / 66.0 + 30.0 * texture
    hu[lungs] = paren[lungs]
    # partial-volume blending of tubes (vessels in the lungs, airways everywhere)
    fv = np.clip(0.5 - T.vessel_sd / h, 0.0, 1.0) * lungs
    hu = (1 - fv) * hu + fv * HU["blood"]
    fa = np.clip(0.5 - T.airway_sd / h, 0.0, 1.0) * (lungs | (body & ~T.bone))
    hu = ((1 - fa) * hu + fa * HU["airway"]).astype(np.float32)
    hu[T.tumour] = HU["tumour"] + 10.0 * texture[T.tumour]
    return hu


def _label_maps(grid: VoxelGrid, T: _Tissue) -> tuple[LabelMap, LabelMap]:
    """The tissue labels (:data:`LABELS`, later ones drawn over earlier ones) and the anchor
    regions (:data:`REGION_LABELS`)."""
    masks = T.masks
    lab = np.zeros(grid.shape, dtype=np.uint8)
    lab[T.body] = LABELS["body"]
    lab[T.bone] = LABELS["bone"]
    lab[T.heart] = LABELS["heart"]
    lab[masks["lung_right"]] = LABELS["lung_right"]
    lab[masks["lung_left"]] = LABELS["lung_left"]
    lab[T.airway] = LABELS["airway"]
    lab[T.vessel] = LABELS["vessel"]
    lab[T.tumour] = LABELS["tumour"]
    reg = np.zeros(grid.shape, dtype=np.uint8)
    reg[masks["apex"]] = REGION_LABELS["apex"]
    reg[masks["hilum"]] = REGION_LABELS["hilum"]
    return LabelMap(lab, grid, dict(LABELS)), LabelMap(reg, grid, dict(REGION_LABELS))


def _young_modulus(grid: VoxelGrid, P: np.ndarray, T: _Tissue, rng: np.random.Generator,
                   *, inclusions: bool = False) -> tuple[np.ndarray, list]:
    """The true E, Pa: the chest tissues' constants; in the lungs log-linear from
    :data:`E_APEX` to :data:`E_BASE` with a smooth texture; the tumour
    :data:`E_TUMOUR_FACTOR` times stiffer. With ``inclusions`` the inclusions truth
    (:mod:`voxlung.phantom.inclusions`): the gradient of
    :data:`~voxlung.phantom.inclusions.E_GRADIENT_PA` with the same texture, each inclusion
    (its ball ∩ its lung, tumour excluded) ``contrast`` × that background, the tumour
    :data:`E_TUMOUR_FACTOR` × it. Returns ``(E, records)``: the records of the inclusions
    (dicts, with their ``voxels``; empty without)."""
    lungs = T.lungs
    E = np.zeros(grid.shape)
    E[T.body] = E_OTHER["body"]
    E[T.heart] = E_OTHER["heart"]
    E[T.bone] = E_OTHER["bone"]
    t_si = _height_fraction(P, T)
    E_tex = np.exp(0.15 * _random_field(grid.shape, 8.0 / grid.spacing_zyx, rng))
    records: list = []
    if not inclusions:
        E_paren = E_APEX * (E_BASE / E_APEX) ** t_si * E_tex
        E[lungs] = E_paren[lungs]
    else:
        from voxlung.phantom.inclusions import E_GRADIENT_PA, INCLUSIONS, inclusion_masks

        e_apex, e_base = E_GRADIENT_PA
        E_paren = e_apex * (e_base / e_apex) ** t_si * E_tex
        E[lungs] = E_paren[lungs]
        for inc, m in zip(INCLUSIONS, inclusion_masks(P, T.masks), strict=True):
            m = m & ~T.tumour
            E[m] = inc.contrast * E_paren[m]
            records.append({**inc.as_dict(), "voxels": int(m.sum())})
    E[T.tumour] = E_TUMOUR_FACTOR * E_paren[T.tumour]
    return E, records


def _height_fraction(P: np.ndarray, T: _Tissue) -> np.ndarray:
    """0 at each lung's top, 1 at the diaphragm under it (clipped), 0 outside the lungs."""
    t_si = np.zeros(P.shape[:-1])
    for side in ("left", "right"):
        m = T.masks[f"lung_{side}"]
        top = A.LUNG_PARAMS[side]["z_top"]
        t_si[m] = np.clip((top - P[..., 2][m]) / (top - T.zd[m]), 0.0, 1.0)
    return t_si


def _make_phases(grid, P, hu, lungs, U, model, amplitude, noise_hu, seed):
    """Warp the clean end-exhale CT into every phase with sliding and mass preservation."""
    hu_lung = nearest_fill(hu, lungs)    # lung intensities continued outwards (no wall mixing)
    hu_wall = nearest_fill(hu, ~lungs)   # wall intensities continued into the lungs
    # distances (mm) to decide where each inverse map is needed at all
    d_out = ndimage.distance_transform_edt(~lungs, sampling=grid.spacing_zyx)
    d_in = ndimage.distance_transform_edt(lungs, sampling=grid.spacing_zyx)
    u_max = float(np.sqrt(np.max(np.sum(U * U, axis=-1))))
    margin = 2.0 * float(grid.spacing.max())
    if model is not None:
        lung_fn, wall_fn, inside = model.lung_field, model.wall_field, A.lungs
    else:
        lung_fn = _mechanical_lung_field(U, lungs, grid, d_out=d_out)
        U_wall = np.stack([nearest_fill(U[..., c], ~lungs) for c in range(3)], axis=-1)

        def wall_fn(X):
            return np.stack([_sample(U_wall[..., c], grid, X) for c in range(3)], axis=-1)

        lungs_f = lungs.astype(np.float32)

        def inside(X):
            return _sample(lungs_f, grid, X) >= 0.5

    clean = {}  # amplitude -> (clean warped image, lungs in that phase); phases share them
    ct, lung_phase = [], []
    for p, a in enumerate(amplitude):
        key = round(float(a), 12)
        if key not in clean:
            clean[key] = warp_clean(grid, P, hu, lungs, hu_lung, hu_wall, lung_fn, wall_fn,
                                     inside, float(a), d_out, d_in, a * u_max + margin)
        img, lp = clean[key]
        if noise_hu > 0:
            noise_rng = np.random.default_rng([int(seed), 1000 + p])
            img = img + noise_rng.normal(0.0, noise_hu, size=grid.shape).astype(np.float32)
        ct.append(img.astype(np.float32))
        lung_phase.append(lp.copy())
    return ct, lung_phase


def _mechanical_lung_field(U: np.ndarray, lungs: np.ndarray, grid: VoxelGrid, *,
                           d_out: np.ndarray | None = None):
    """The mechanical truth's lung field ``U_L`` as a callable on world points (trilinear):
    ``U`` inside the lungs, continued smoothly outwards (:func:`_continue_harmonic`) as far as
    the inversion ``X + a U_L(X) = y`` can reach — a point within ``u_max + margin`` of the
    lungs whose iterates move by at most ``u_max`` (a nearest-voxel copy there folds and
    the inversion failed, issue 12)."""
    if d_out is None:
        d_out = ndimage.distance_transform_edt(~lungs, sampling=grid.spacing_zyx)
    u_max = float(np.sqrt(np.max(np.sum(U * U, axis=-1))))
    margin = 2.0 * float(grid.spacing.max())
    U_lung = _continue_harmonic(U, lungs, grid.spacing_zyx, d_out <= 2.0 * (u_max + margin))

    def lung_fn(X):
        return np.stack([_sample(U_lung[..., c], grid, X) for c in range(3)], axis=-1)

    return lung_fn


def warp_clean(grid, P, hu, lungs, hu_lung, hu_wall, lung_fn, wall_fn, inside, a, d_out, d_in,
                reach):
    """The clean CT and lung mask at amplitude ``a``: every voxel centre ``y`` takes the lung
    value at ``X_L`` (``X_L + a U_L(X_L) = y``) if that point is lung, else the wall value at
    ``X_W``. Lung values are scaled by ``1/J`` (mass preservation)."""
    if a == 0.0:
        return hu.copy(), lungs.copy()
    need_L = d_out <= reach            # only there can a lung point arrive
    need_W = d_in <= reach             # deeper inside, the wall map cannot reach
    XL = AnalyticMotion.invert(lung_fn, P[need_L], a)
    XW = AnalyticMotion.invert(wall_fn, P[need_W], a)
    in_lung = np.zeros(grid.shape, dtype=bool)
    in_lung[need_L] = inside(XL)
    in_wall_pre = np.ones(grid.shape, dtype=bool)
    in_wall_pre[need_W] = inside(XW)
    lp = in_lung | in_wall_pre  # overlap → lung; a gap left by the lung → lung too
    img = np.empty(grid.shape, dtype=np.float64)
    wall_here = need_W & ~lp
    img[wall_here] = _sample(hu_wall, grid, XW[wall_here[need_W]])
    sel = lp[need_L]
    XLs = XL[sel]
    J = _jacobian_det(lung_fn, XLs, a)
    img[lp] = (_sample(hu_lung, grid, XLs) + 1000.0) / J - 1000.0
    return img.astype(np.float32), lp


def _choose_landmarks(grid, P, masks, bifs, rng, model):
    lungs = masks["lungs"]
    depth = ndimage.distance_transform_edt(lungs, sampling=grid.spacing_zyx)
    idx = np.rint(grid.index_from_world(bifs)).astype(int)
    hi = np.array(grid.shape[::-1]) - 1
    ok = np.all((idx >= 0) & (idx <= hi), axis=1)
    bifs, idx = bifs[ok], idx[ok]
    ok = (depth[idx[:, 2], idx[:, 1], idx[:, 0]] >= 4.0) & A.lungs(bifs)
    bifs = bifs[ok]
    n_bif = min(len(bifs), 2 * N_LANDMARKS // 3)
    chosen = _farthest_points(bifs, np.empty((0, 3)), n_bif, rng) if n_bif else bifs[:0]
    cand = P[(depth >= 5.0) & ~masks["tumour"]]
    if len(cand) > 60000:
        cand = cand[rng.choice(len(cand), 60000, replace=False)]
    cand = cand + rng.uniform(-0.4, 0.4, size=cand.shape) * grid.spacing
    cand = cand[A.lungs(cand)]
    fill = _farthest_points(cand, chosen, N_LANDMARKS - n_bif, rng)
    return np.concatenate([chosen, fill])
