"""Inverse test cases with a known Young's modulus (shared by tests, benchmarks, notebooks).

:func:`make_inverse_case` builds two ellipsoid lungs (or the quick phantom) whose data are the
block-averaged displacement of a finer lattice's forward solve with a known heterogeneous E,
so the inverse is judged on data it did not make on its own lattice.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.inverse import KINEMATICS
from voxlung.lattice import block_mean
from voxlung.mechanics.problem import MechanicsProblem
from voxlung.threads import blas_threads

__all__ = ["InverseCase", "make_inverse_case", "INVERSE_CASES", "INCLUSION_SHAPE",
           "inclusion_centre"]


@dataclass(frozen=True, eq=False)
class InverseCase:
    """A test case of the inverse with a known E (see :func:`make_inverse_case`).

    Attributes
    ----------
    kind : str
    problem : MechanicsProblem
        The coarse problem the inverse uses (its E is a uniform start value).
    u_target : ndarray ``grid.shape + (3,)``, mm
        Data: the fine lattice's voxel-centre displacement block-averaged onto the coarse
        voxels (plus noise).
    E_true : ndarray ``grid.shape``, Pa
        The truth on the coarse grid (geometric mean of the sub-voxels' E).
    regions : int ndarray ``grid.shape``
        Region labels of the regions stage.
    weight : ndarray ``grid.shape``
        The fraction of each coarse voxel's sub-voxels inside the fine mask (0 outside).
    noise_mm : float
    refine : int
    info : dict
        The fine solve (shape, time, iterations), the scaled pleural pressure, the peak.
    u_clean : ndarray
        The target before noise.
    truth : MechanicalTruth or None
        The phantom's mechanical truth (``kind="phantom"``), for re-use.
    inclusion : ndarray bool ``grid.shape`` or None
        ``kind="inclusion"``: the coarse voxels whose centre lies in the ball.
    """

    kind: str
    problem: MechanicsProblem
    u_target: np.ndarray
    E_true: np.ndarray
    regions: np.ndarray
    weight: np.ndarray
    noise_mm: float
    refine: int
    info: dict = field(default_factory=dict)
    u_clean: np.ndarray | None = field(default=None, repr=False)
    truth: object = field(default=None, repr=False)
    inclusion: np.ndarray | None = field(default=None, repr=False)

    @property
    def mask(self) -> np.ndarray:
        return self.problem.mask

    def with_noise(self, noise_mm: float, *, seed: int = 0) -> InverseCase:
        """The same case with Gaussian noise of ``noise_mm`` (mm, per component) added to the
        noise-free target inside the mask (no new forward solve)."""
        if not (np.isfinite(noise_mm) and noise_mm >= 0):
            raise InputError(f"noise_mm must be >= 0 mm, got {noise_mm!r}")
        clean = self.u_target if self.u_clean is None else self.u_clean
        rng = np.random.default_rng(seed)
        u = clean + np.where(self.mask[..., None], rng.normal(0.0, noise_mm, clean.shape), 0.0)
        return dataclasses.replace(self, u_target=u, noise_mm=float(noise_mm))

    def relative_error(self, E) -> np.ndarray:
        """``|E − E_true| / E_true`` on the mask voxels (1-D)."""
        m = self.mask
        return np.abs(np.asarray(E)[m] - self.E_true[m]) / self.E_true[m]

    def contrast(self, E) -> float:
        """``mean E in the ball / mean E outside it`` on the mask voxels (``kind="inclusion"``;
        arithmetic means over the coarse voxels of :attr:`inclusion` and the rest of the
        mask). ``contrast(E_true)`` is the truth on this lattice."""
        if self.inclusion is None:
            raise InputError(f"contrast needs kind='inclusion', this case is {self.kind!r}")
        E = np.asarray(E, dtype=np.float64)
        inside = self.inclusion & self.mask
        outside = self.mask & ~self.inclusion
        return float(E[inside].mean() / E[outside].mean())


INVERSE_CASES = ("two-regions", "gradient-nodule", "phantom", "inclusion")

#: ``kind="inclusion"``: the background E (Pa) and the default shape (room for a 25 mm ball)
INCLUSION_BACKGROUND_PA = 1000.0
INCLUSION_SHAPE = (24, 20, 32)


def inclusion_centre(a) -> np.ndarray:
    """The ball's centre ``(x, y, z)`` mm in the left lung (semi-axes ``a``, mm, of
    :func:`_lung_geometry`): the lung's axis, 0.35 ``a_z`` below its centre (away from the
    hilum, which sits 0.6 ``a_x`` medial at z = 0)."""
    ext_x = a[0] / 0.21
    return np.array([+0.25 * ext_x, 0.0, -0.35 * a[2]])


def _check_ball_fits(grid: VoxelGrid, radius: float, hilum_r: float) -> None:
    """Refuse a ball that leaves the left lung or touches its hilum (:class:`InputError`
    with the largest radius that fits)."""
    ext = np.array(grid.shape[::-1], dtype=np.float64) * np.asarray(grid.spacing)
    a = np.array([0.21, 0.42, 0.45]) * ext
    c = inclusion_centre(a)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cx = +0.25 * ext[0]
    hil = np.array([cx - 0.6 * a[0], 0.0, 0.0])

    def fits(r):
        P = c + r * n
        q = ((P[:, 0] - cx) / a[0]) ** 2 + (P[:, 1] / a[1]) ** 2 + (P[:, 2] / a[2]) ** 2
        return bool(np.all(q <= 0.95 ** 2)) and np.linalg.norm(c - hil) - r > hilum_r

    if not fits(radius):
        rs = np.linspace(0.0, radius, 400)
        r_max = max([r for r in rs if fits(r)], default=0.0)
        raise InputError(f"inclusion_radius_mm={radius:g} mm does not fit in the left lung of "
                         f"shape {grid.shape} (largest ~{r_max:.1f} mm): give a smaller radius "
                         f"or a larger shape")


def _lung_geometry(grid: VoxelGrid, extent_xyz, hilum_radius_mm: float):
    """Two ellipsoid lungs (as :func:`voxlung.pipeline.cycle.ellipsoid_lungs`) rasterised at the
    voxel centres of ``grid``: masks ``lungs``, ``hilum`` and the centres X."""
    X = grid.voxel_centres()
    ext = np.asarray(extent_xyz, dtype=np.float64)
    a = np.array([0.21, 0.42, 0.45]) * ext
    lungs = np.zeros(grid.shape, dtype=bool)
    hilum = np.zeros(grid.shape, dtype=bool)
    side = np.zeros(grid.shape, dtype=np.int64)
    for n, cx in enumerate((+0.25 * ext[0], -0.25 * ext[0])):
        r = ((X[..., 0] - cx) / a[0]) ** 2 + (X[..., 1] / a[1]) ** 2 + (X[..., 2] / a[2]) ** 2
        m = r <= 1.0
        lungs |= m
        side[m] = n + 1
        medial = cx - np.sign(cx) * 0.6 * a[0]
        hilum |= m & (np.linalg.norm(X - np.array([medial, 0.0, 0.0]), axis=-1)
                      <= hilum_radius_mm)
    return lungs, hilum, side, X, a


def _truth_E(kind: str, X, side, a, ext, ball=None) -> tuple[np.ndarray, np.ndarray]:
    """E (Pa) at points X and region labels: the analytic truth of a case (``ball``:
    ``(radius_mm, contrast)`` of ``kind="inclusion"``)."""
    z = X[..., 2]
    if kind == "inclusion":
        radius, contrast = ball
        inside = np.linalg.norm(X - inclusion_centre(a), axis=-1) <= radius
        E = np.where(inside, contrast * INCLUSION_BACKGROUND_PA, INCLUSION_BACKGROUND_PA)
        return E, side
    if kind == "two-regions":
        # upper / lower "lobes" of each lung split at z = 0.15 a_z: 1 kPa above, 3 kPa below
        upper = z > 0.15 * a[2]
        E = np.where(upper, 1000.0, 3000.0)
        regions = np.where(side > 0, 2 * side - upper.astype(np.int64), 0)
        return E, regions
    # base-to-apex log-linear 4 kPa → 0.5 kPa, a stiff nodule (5×) in the left lung
    t = np.clip((z + a[2]) / (2 * a[2]), 0.0, 1.0)
    E = np.exp(np.log(4000.0) + t * (np.log(500.0) - np.log(4000.0)))
    c = np.array([+0.25 * ext[0] + 0.1 * a[0], -0.15 * a[1], -0.35 * a[2]])
    nodule = np.linalg.norm(X - c, axis=-1) <= 0.5 * a[0]
    E = np.where(nodule, 5.0 * E, E)
    return E, side


def make_inverse_case(kind: str = "two-regions", *, shape=None, spacing_mm=5.0,
                      refine: int = 2, noise_mm: float = 0.0, seed: int = 0,
                      peak_mm: float | None = 10.0, pleural_pressure_pa: float = -100.0,
                      support_stiffness: float = 0.5,
                      nu: float = 0.3, init_pa: float = 1000.0, rtol: float = 1e-8,
                      coarsen: int = 2, phantom_seed: int = 0, truth=None,
                      phantom=None, kinematics: str = "linear",
                      inclusion_radius_mm: float = 15.0,
                      inclusion_contrast: float = 8.0) -> InverseCase:
    """A two-lung case with a known E whose data come from a ``refine``-times finer lattice.

    The same analytic geometry (two ellipsoid lungs, a hilum ball on each medial face; the toy
    model of :func:`voxlung.pipeline.cycle.ellipsoid_lungs`) and the same analytic E are rasterised
    on the coarse grid (the inverse's) and on the fine one (``refine³`` sub-voxels per voxel,
    :func:`voxlung.phantom.mechanical.refined_grid`); the fine forward solve (pleural pressure,
    hilum anchored, chest-wall springs) is block-averaged onto the coarse voxels as in
    :func:`voxlung.phantom.mechanical.mechanical_motion`. Discretisation, boundary and E differ
    between the two lattices: no inverse crime.

    Parameters
    ----------
    kind : {"two-regions", "gradient-nodule", "phantom", "inclusion"}
        ``"two-regions"``: 1 kPa upper and 3 kPa lower region in each lung (4 region labels).
        ``"gradient-nodule"``: log-linear 4 kPa (base) → 0.5 kPa (apex) with a 5× stiffer ball
        in the lower left lung (2 region labels: the lungs).
        ``"inclusion"``: uniform 1 kPa with one ball of ``inclusion_radius_mm`` and
        ``inclusion_contrast`` × 1 kPa in the lower left lung (:func:`inclusion_centre`; 2
        region labels: the lungs); :attr:`InverseCase.inclusion` and
        :meth:`InverseCase.contrast` judge the estimate.
    shape : tuple of 3 int, optional
        Coarse lattice ``(nz, ny, nx)``; default ``(20, 16, 24)``, for ``"inclusion"``
        ``(24, 20, 32)`` (a ball up to ~20 mm at 5 mm voxels).
    spacing_mm : float
        Coarse voxel size, mm (isotropic).
    refine : int
        Sub-voxels per coarse voxel and axis of the data's lattice (≥ 2 avoids the crime).
    noise_mm : float
        Standard deviation of Gaussian noise added to each displacement component, mm.
    seed : int
        Seed of the noise.
    peak_mm : float or None
        Scale the pleural pressure (linearity makes this exact) so that the largest data
        displacement is ``peak_mm`` (lungs move ~10–15 mm between exhale and inhale); None
        keeps ``pleural_pressure_pa``.
    pleural_pressure_pa, support_stiffness, nu : the loads and material of both lattices.
    init_pa : float
        The coarse problem's (uniform) E: the inverse's default start.
    coarsen, phantom_seed, truth
        ``kind="phantom"`` only: the quick phantom (:func:`voxlung.phantom.make_phantom`,
        2.5 mm, E ~10 Pa at the apex to ~4 kPa at the base, a 20× stiffer tumour) with its
        mechanical truth (:func:`~voxlung.phantom.mechanical.mechanical_motion` on a ``refine``×
        finer lattice, 15 mm peak; pass ``truth`` and ``phantom`` to re-use them); the inverse's
        lattice is the phantom grid downsampled by ``coarsen`` (5 mm by default), its data the
        block averages of the truth. ``shape``, ``spacing_mm``, ``peak_mm``, the pressure and
        the support are the mechanical truth's then (support 0.5 Pa/mm, ν 0.3).
    kinematics : {"linear", "nonlinear"}
        The fine lattice's forward model. ``"nonlinear"``: total-Lagrangian St Venant–Kirchhoff
        with the pleural pressure a follower load (the scene engine's large-deformation
        model); the pressure is still scaled by a linear solve, so the nonlinear peak differs
        from ``peak_mm`` by the nonlinear effect (reported in ``info``). Not for ``"phantom"``.
    inclusion_radius_mm : float
        ``kind="inclusion"``: the ball's radius, mm (it must fit inside the left lung, clear
        of the hilum: :class:`InputError` says the largest that fits).
    inclusion_contrast : float
        ``kind="inclusion"``: the ball's E over the background's (> 0; < 1 a soft ball).
    """
    r = _checked(kind, refine=refine, noise_mm=noise_mm, kinematics=kinematics,
                 peak_mm=peak_mm)
    if kind == "phantom":
        return _phantom_case(refine=r, coarsen=coarsen, noise_mm=noise_mm, seed=seed,
                             init_pa=init_pa, phantom_seed=phantom_seed, truth=truth,
                             phantom=phantom)
    ball = None
    if shape is None:
        shape = INCLUSION_SHAPE if kind == "inclusion" else (20, 16, 24)
    if kind == "inclusion":
        ball = _checked_ball(inclusion_radius_mm, inclusion_contrast, shape, spacing_mm)
    return _lung_pair_case(kind, shape=shape, spacing_mm=spacing_mm, refine=r,
                           noise_mm=noise_mm, seed=seed, peak_mm=peak_mm,
                           pleural_pressure_pa=pleural_pressure_pa,
                           support_stiffness=support_stiffness, nu=nu, init_pa=init_pa,
                           rtol=rtol, kinematics=kinematics, ball=ball)


def _checked_ball(radius, contrast, shape, spacing_mm) -> tuple[float, float]:
    """``(radius_mm, contrast)`` of ``kind="inclusion"``, checked (it fits the left lung)."""
    try:
        radius, contrast = float(radius), float(contrast)
    except (TypeError, ValueError):
        raise InputError(f"inclusion_radius_mm and inclusion_contrast must be numbers, got "
                         f"{radius!r}, {contrast!r}") from None
    if not (np.isfinite(radius) and radius > 0):
        raise InputError(f"inclusion_radius_mm must be > 0 mm, got {radius!r}")
    if not (np.isfinite(contrast) and contrast > 0):
        raise InputError(f"inclusion_contrast must be > 0 (x background), got {contrast!r}")
    h = float(spacing_mm)
    shape = tuple(int(n) for n in shape)
    grid = VoxelGrid(shape, (h, h, h), origin=-(np.array(shape[::-1]) - 1) * h / 2)
    _check_ball_fits(grid, radius, 1.6 * h)
    return radius, contrast


def _checked(kind: str, *, refine, noise_mm, kinematics: str, peak_mm) -> int:
    """The options every case checks before any solve; returns ``refine`` as an int."""
    if kind not in INVERSE_CASES:
        raise InputError(f"kind must be one of {INVERSE_CASES}, got {kind!r}")
    if isinstance(refine, bool) or int(refine) != refine or int(refine) < 1:
        raise InputError(f"refine must be an integer >= 1, got {refine!r}")
    if not (np.isfinite(noise_mm) and noise_mm >= 0):
        raise InputError(f"noise_mm must be >= 0 mm, got {noise_mm!r}")
    if kinematics not in KINEMATICS:
        raise InputError(f"kinematics must be one of {KINEMATICS}, got {kinematics!r}")
    if kind == "phantom" and kinematics != "linear":
        raise InputError("the phantom case's mechanical truth is linear: use "
                         "kinematics='linear' with kind='phantom'")
    if kind != "phantom" and peak_mm is not None and not (np.isfinite(peak_mm) and peak_mm > 0):
        raise InputError(f"peak_mm must be > 0 mm or None, got {peak_mm!r}")
    return int(refine)


def _lung_pair_case(kind, *, shape, spacing_mm, refine, noise_mm, seed, peak_mm,
                    pleural_pressure_pa, support_stiffness, nu, init_pa, rtol,
                    kinematics, ball=None) -> InverseCase:
    """The two-ellipsoid cases: the data from the fine lattice, the problem on the coarse."""
    r = refine
    shape = tuple(int(n) for n in shape)
    h = float(spacing_mm)
    grid = VoxelGrid(shape, (h, h, h), origin=-(np.array(shape[::-1]) - 1) * h / 2)
    ext = np.array(shape[::-1], dtype=np.float64) * h
    hilum_r = 1.6 * h
    rng = np.random.default_rng(seed)
    fine = _fine_solve(kind, grid, r, ext, hilum_r, nu=nu,
                       pleural_pressure_pa=pleural_pressure_pa,
                       support_stiffness=support_stiffness, rtol=rtol, ball=ball)
    lungs, hilum, side, X, a = _lung_geometry(grid, ext, hilum_r)
    frac = block_mean(fine.lungs.astype(np.float64), r)
    U = block_mean(fine.solution.displacement * fine.lungs[..., None], r)
    p = float(pleural_pressure_pa)
    if peak_mm is not None:  # linearity makes the scaled pressure's solution exact
        scale = float(peak_mm) / float(np.linalg.norm(fine.solution.displacement,
                                                      axis=-1).max())
        U, p = U * scale, p * scale
    sol, nl_info = fine.solution, {}
    if kinematics == "nonlinear":
        U, sol, nl_info = _nonlinear_data(fine, p, r, lungs, frac, U)
    U = np.where((lungs & (frac > 0))[..., None], U / np.maximum(frac, 1e-12)[..., None], 0.0)
    U_clean = U
    if noise_mm > 0:
        U = U + np.where(lungs[..., None], rng.normal(0.0, noise_mm, U.shape), 0.0)
    E_true, regions = _coarse_truth(kind, fine, r, frac, lungs, X, side, ext, ball)
    weight = np.where(lungs, frac, 0.0)
    problem = MechanicsProblem(grid, lungs, np.where(lungs, float(init_pa), 0.0), nu=nu,
                               anchors=hilum, pleural_pressure=p,
                               support_stiffness=support_stiffness)
    info = {"pleural_pressure_pa": p, "fine_shape": fine.grid.shape,
            "fine_solve_s": fine.seconds, "fine_iterations": sol.info.iterations,
            "coarse_voxels": int(lungs.sum()),
            "peak_mm": float(np.linalg.norm(U_clean, axis=-1).max()),
            "kinematics": kinematics, **nl_info}
    inclusion = None
    if ball is not None:
        inclusion = lungs & (np.linalg.norm(X - inclusion_centre(a), axis=-1) <= ball[0])
        info.update(inclusion_radius_mm=ball[0], inclusion_contrast=ball[1],
                    inclusion_voxels=int(inclusion.sum()),
                    inclusion_centre_mm=inclusion_centre(a).tolist())
    return InverseCase(kind, problem, U, E_true, regions.astype(np.int64), weight,
                       float(noise_mm), r, info, U_clean, inclusion=inclusion)


@dataclass(frozen=True, eq=False)
class _Fine:
    """The data's lattice: geometry, the true E, the problem and its linear solve."""

    grid: VoxelGrid
    lungs: np.ndarray
    E: np.ndarray
    a: np.ndarray          # the ellipsoids' semi-axes (mm)
    problem: MechanicsProblem
    solution: object
    seconds: float


def _fine_solve(kind, grid: VoxelGrid, r: int, ext, hilum_r: float, *, nu, pleural_pressure_pa,
                support_stiffness, rtol, ball=None) -> _Fine:
    """The case on the ``r``-times finer lattice, solved (linear, the given pressure)."""
    from voxlung.phantom.mechanical import refined_grid

    fine = refined_grid(grid, r)
    lungs_f, hilum_f, side_f, X_f, a = _lung_geometry(fine, ext, hilum_r)
    E_f, _ = _truth_E(kind, X_f, side_f, a, ext, ball)
    E_f = np.where(lungs_f, E_f, 1.0)
    fine_problem = MechanicsProblem(fine, lungs_f, E_f, nu=nu, anchors=hilum_f,
                                    pleural_pressure=pleural_pressure_pa,
                                    support_stiffness=support_stiffness)
    t0 = time.perf_counter()
    with blas_threads(1):
        sol = fine_problem.solve(rtol=rtol)
    return _Fine(fine, lungs_f, E_f, a, fine_problem, sol, time.perf_counter() - t0)


def _nonlinear_data(fine: _Fine, p: float, r: int, lungs, frac, u_lin):
    """The fine lattice's St Venant–Kirchhoff solve at the scaled pressure ``p`` (a follower
    load), block-averaged: ``(U, solution, info)``."""
    from voxlung.mechanics.nonlinear import solve_nonlinear

    t0 = time.perf_counter()
    with blas_threads(1):
        # St Venant–Kirchhoff: the law these cases were built and their tests calibrated
        # with (the neo-Hookean default meets an inflation limit point on them at 62 % load)
        sol = solve_nonlinear(dataclasses.replace(fine.problem, pleural_pressure=p),
                              pressure="follower", law="svk")
    U = block_mean(sol.displacement * fine.lungs[..., None], r)
    info = {"fine_nonlinear_s": time.perf_counter() - t0,
            "fine_newton_iterations": sol.newton_iterations,
            "nonlinear_minus_linear_max_mm": float(np.linalg.norm(
                np.where(lungs[..., None], (U - u_lin) / np.maximum(frac, 1e-12)[..., None],
                         0.0), axis=-1).max())}
    return U, sol, info


def _coarse_truth(kind, fine: _Fine, r: int, frac, lungs, X, side, ext, ball=None):
    """E on the coarse grid (geometric mean of the sub-voxels' E inside the fine lungs; the
    analytic E where no sub-voxel is in the lungs) and the region labels."""
    logE = block_mean(np.where(fine.lungs, np.log(fine.E), 0.0), r)
    E_true = np.where(frac > 0, np.exp(logE / np.maximum(frac, 1e-12)), 0.0)
    E_c, regions = _truth_E(kind, X, side, fine.a, ext, ball)
    E_true = np.where(lungs & (frac > 0), E_true, np.where(lungs, E_c, 0.0))
    return E_true, regions


def _phantom_case(*, refine, coarsen, noise_mm, seed, init_pa, phantom_seed, truth, phantom):
    from voxlung.phantom import make_phantom
    from voxlung.phantom.anatomy import lung_shape_masks
    from voxlung.phantom.mechanical import mechanical_motion

    if isinstance(coarsen, bool) or int(coarsen) != coarsen or int(coarsen) < 1:
        raise InputError(f"coarsen must be an integer >= 1, got {coarsen!r}")
    c = int(coarsen)
    ph = make_phantom("quick", seed=phantom_seed) if phantom is None else phantom
    t0 = time.perf_counter()
    if truth is None:
        with blas_threads(1):
            truth = mechanical_motion(ph.grid, ph.E, refine=refine)
    t_truth = time.perf_counter() - t0
    if any(n % c for n in ph.grid.shape):
        raise InputError(f"coarsen={c} does not divide the phantom grid {ph.grid.shape}")
    grid = ph.grid.downsample(c)
    m_f = ph.masks["lungs"]
    masks = lung_shape_masks(grid)
    lungs = masks["lungs"]
    frac = block_mean(m_f.astype(np.float64), c)
    lungs = lungs & (frac > 0)
    U = block_mean(truth.U * m_f[..., None], c)
    U = np.where(lungs[..., None], U / np.maximum(frac, 1e-12)[..., None], 0.0)
    logE = block_mean(np.where(m_f, np.log(np.where(m_f, ph.E, 1.0)), 0.0), c)
    E_true = np.where(lungs, np.exp(logE / np.maximum(frac, 1e-12)), 0.0)
    regions = np.where(masks["lung_left"], 1, np.where(masks["lung_right"], 2, 0)) * lungs
    problem = MechanicsProblem(grid, lungs, np.where(lungs, float(init_pa), 0.0),
                               nu=truth.info["nu"], anchors=masks["hilum"] & lungs,
                               pleural_pressure=truth.pleural_pressure_pa,
                               support_stiffness=truth.info["support_stiffness_pa_per_mm"])
    U_clean = U
    if noise_mm > 0:
        rng = np.random.default_rng(seed)
        U = U + np.where(lungs[..., None], rng.normal(0.0, noise_mm, U.shape), 0.0)
    apex = masks["apex"] & lungs
    info = {"pleural_pressure_pa": truth.pleural_pressure_pa, "truth_refine": refine,
            "truth_lattice": list(truth.fine_grid.shape), "truth_solve_s": t_truth,
            "phantom_grid": list(ph.grid.shape), "coarsen": c, "coarse_voxels": int(lungs.sum()),
            "anchored_voxels": int(problem.anchors.sum()), "apex_voxels": int(apex.sum()),
            "peak_mm": float(np.linalg.norm(U_clean, axis=-1).max()),
            "E_true_range_pa": [float(E_true[lungs].min()), float(E_true[lungs].max())]}
    return InverseCase("phantom", problem, U, E_true, regions.astype(np.int64),
                       np.where(lungs, frac, 0.0), float(noise_mm), int(refine), info, U_clean,
                       truth)
