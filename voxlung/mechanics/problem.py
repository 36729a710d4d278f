"""Static linear elasticity on a masked CT lattice: the public entry point.

:class:`MechanicsProblem` gathers a declaration — grid, mask, Young's modulus,
Poisson's ratio, anchors, loads, support — validates it, converts it to kernel
units at one boundary (:mod:`voxlung.mechanics.units`), crops the lattice to
the mask's bounding box, checks that no component floats, and solves.
Displacements come back in mm with LPS components, on voxel centres of the
input grid (and on the voxel corners, where the FE solution lives).

Units at this surface: lengths mm, E and pressures Pa, density kg/m³, gravity
m/s² (LPS vector; supine gravity is ``(0, +9.81, 0)``), support stiffness Pa/mm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.mechanics import loads as _loads
from voxlung.mechanics.constraints import anchor_nodes, check_supported
from voxlung.mechanics.element import check_nu
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.mechanics.solvers import METHODS, SolveInfo, solve_operator
from voxlung.mechanics.units import MM_KPA, UnitSystem

__all__ = ["MechanicsProblem", "StaticSolution", "solve_static", "STANDARD_GRAVITY"]

#: m/s²
STANDARD_GRAVITY = 9.80665


@dataclass
class StaticSolution:
    """Result of a static solve.

    Attributes
    ----------
    grid : VoxelGrid
        The input grid.
    displacement : ndarray, shape ``grid.shape + (3,)``
        u at voxel centres (mean of the 8 corner nodes), mm, LPS components
        ``(x, y, z)``; zero outside the mask.
    node_grid : VoxelGrid
        Grid of the voxel corners of the cropped box where the FE solution lives.
    nodal_displacement : ndarray, shape ``node_grid.shape + (3,)``
        u at the nodes, mm, LPS components; zero at nodes touched by no voxel.
    info : SolveInfo
    problem : MechanicsProblem
    """

    grid: VoxelGrid
    displacement: np.ndarray
    node_grid: VoxelGrid
    nodal_displacement: np.ndarray
    info: SolveInfo
    problem: MechanicsProblem = field(repr=False)

    def magnitude(self) -> np.ndarray:
        """|u| at voxel centres, mm."""
        return np.linalg.norm(self.displacement, axis=-1)

    def summary(self) -> dict:
        m = self.magnitude()[self.problem.mask]
        return {"max_displacement_mm": float(m.max()), "mean_displacement_mm": float(m.mean()),
                **self.info.as_dict()}


class MechanicsProblem:
    """A declared static problem on a voxel mask.

    Parameters
    ----------
    grid : VoxelGrid
    mask : bool ndarray, shape ``grid.shape``
        Voxels that are solid (each a hex8 element).
    E : float or ndarray ``grid.shape``
        Young's modulus, Pa; must be finite and > 0 inside the mask.
    nu : float
        Poisson's ratio, ``-1 < ν < 0.5`` (≤ 0.499 is handled without locking).
    anchors : bool ndarray ``grid.shape``, optional
        Voxels whose 8 corners are clamped (u = 0), e.g. apex and hilum labels.
    pleural_pressure : float or ndarray ``grid.shape``
        Pressure on the exposed mask faces, Pa; traction ``−p n``. Negative
        values (a drop of pleural pressure) inflate.
    pressure_faces : bool ndarray, optional
        Only faces of these voxels carry the pressure (default: all exposed faces).
    pressure_toward : bool ndarray, optional
        Only exposed faces whose outside neighbour is in this region carry pressure
        (e.g. the cavity of a pressurised shell).
    density : float or ndarray ``grid.shape``, optional
        Mass density, kg/m³ (needed with gravity).
    gravity : array_like (3,), optional
        Gravitational acceleration in LPS, m/s²; supine ``(0, 9.80665, 0)``.
    support_stiffness : float or ndarray, optional
        Chest-wall support as normal springs on the exposed faces, Pa/mm.
    support_faces : bool ndarray, optional
        Voxels whose exposed faces get springs (default: all).
    prescribed : tuple (fixed, values), optional
        Extra Dirichlet conditions on the full node grid (``grid.shape + 1``):
        ``fixed`` bool ``(nz+1, ny+1, nx+1, 3)``, ``values`` mm along the lattice
        axes, same shape. For analytic tests and symmetry planes.
    nodal_forces : ndarray ``(nz+1, ny+1, nx+1, 3)``, optional
        Extra nodal forces in N along the lattice axes.
    units : UnitSystem
        Kernel unit system (results do not depend on it).
    integration : {"sri", "full"}
    """

    def __init__(self, grid: VoxelGrid, mask, E, *, nu: float = 0.3, anchors=None,
                 pleural_pressure=0.0, pressure_faces=None, pressure_toward=None,
                 density=None, gravity=None, support_stiffness=None, support_faces=None,
                 prescribed=None, nodal_forces=None, units: UnitSystem = MM_KPA,
                 integration: str = "sri"):
        if not isinstance(grid, VoxelGrid):
            raise InputError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
        self.grid = grid
        self.mask = self._voxel_bool(mask, "mask")
        if not self.mask.any():
            raise InputError("the mask is empty: there is no tissue to model; check the "
                             "segmentation or the label value")
        self.E = self._voxel_field(E, "E (Young's modulus, Pa)")
        Em = self.E[self.mask]
        if not np.all(np.isfinite(Em)):
            raise InputError(f"E has {int((~np.isfinite(Em)).sum())} NaN/inf values inside the "
                             "mask; fill them before solving")
        if np.any(Em <= 0):
            raise InputError(f"E must be > 0 Pa inside the mask; {int((Em <= 0).sum())} voxels "
                             f"have E <= 0 (min {Em.min():g} Pa). Remove them from the mask or "
                             "give them a modulus")
        try:
            check_nu(float(nu))
        except ValueError as exc:
            raise InputError(str(exc)) from None
        self.nu = float(nu)
        self.anchors = None if anchors is None else self._voxel_bool(anchors, "anchors")
        self.pleural_pressure = self._finite(pleural_pressure, "pleural_pressure")
        self.pressure_faces = (None if pressure_faces is None
                               else self._voxel_bool(pressure_faces, "pressure_faces"))
        self.pressure_toward = (None if pressure_toward is None
                                else self._voxel_bool(pressure_toward, "pressure_toward"))
        self.gravity = None
        if gravity is not None:
            g = np.asarray(gravity, dtype=np.float64)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise InputError(f"gravity must be a finite LPS vector (3,) in m/s², got {g}")
            if density is None:
                raise InputError("gravity needs a density (kg/m³): pass density=")
            self.gravity = g
        self.density = None if density is None else self._voxel_field(density, "density")
        if self.density is not None and np.any(self.density[self.mask] < 0):
            raise InputError("density must be >= 0 kg/m³ inside the mask")
        self.support_stiffness = (None if support_stiffness is None
                                  else self._finite(support_stiffness, "support_stiffness"))
        if self.support_stiffness is not None and np.any(np.asarray(self.support_stiffness) < 0):
            raise InputError("support_stiffness must be >= 0 Pa/mm")
        self.support_faces = (None if support_faces is None
                              else self._voxel_bool(support_faces, "support_faces"))
        nshape = tuple(n + 1 for n in grid.shape) + (3,)
        if prescribed is not None:
            fixed, values = prescribed
            fixed = np.asarray(fixed, dtype=bool)
            values = np.broadcast_to(np.asarray(values, dtype=np.float64), nshape)
            if fixed.shape != nshape:
                raise InputError(f"prescribed fixed mask has shape {fixed.shape}, expected "
                                 f"{nshape} (nodes = voxels + 1, components x, y, z)")
            if not np.all(np.isfinite(values[fixed])):
                raise InputError("prescribed displacement values must be finite")
            prescribed = (fixed, values)
        self.prescribed = prescribed
        if nodal_forces is not None:
            nodal_forces = np.asarray(nodal_forces, dtype=np.float64)
            if nodal_forces.shape != nshape:
                raise InputError(f"nodal_forces has shape {nodal_forces.shape}, expected "
                                 f"{nshape}")
        self.nodal_forces = nodal_forces
        self.units = units
        self.integration = integration
        self._system = None

    # ------------------------------------------------------------ checks
    def _voxel_bool(self, a, name):
        a = np.asarray(a)
        if a.shape != self.grid.shape:
            raise InputError(f"{name} has shape {a.shape}, but the grid is {self.grid.shape} "
                             "(z, y, x); resample it onto the grid")
        return a.astype(bool)

    def _voxel_field(self, a, name):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 0:
            return np.full(self.grid.shape, float(a))
        if a.shape != self.grid.shape:
            raise InputError(f"{name} has shape {a.shape}, but the grid is {self.grid.shape} "
                             "(z, y, x)")
        return a

    def _finite(self, a, name):
        arr = np.asarray(a, dtype=np.float64)
        if arr.ndim and arr.shape != self.grid.shape:
            raise InputError(f"{name} has shape {arr.shape}; expected a number or "
                             f"{self.grid.shape}")
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name} must be finite")
        return arr if arr.ndim else float(arr)

    # ------------------------------------------------------------ system
    @property
    def crop(self) -> tuple[np.ndarray, np.ndarray]:
        """Voxel index range ``[lo, hi)`` (z, y, x): the mask's bounding box plus one voxel
        (clipped to the grid), so that faces see their outside neighbours."""
        idx = np.argwhere(self.mask)
        lo = np.maximum(idx.min(0) - 1, 0)
        hi = np.minimum(idx.max(0) + 2, np.array(self.grid.shape))
        return lo, hi

    def system(self):
        """``(operator, rhs, u_prescribed)`` in kernel units on the cropped lattice (cached).

        ``u_prescribed`` is ``None`` when every Dirichlet value is zero."""
        if self._system is not None:
            return self._system
        u = self.units
        lo, hi = self.crop
        vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        ns = tuple(slice(a, b + 1) for a, b in zip(lo, hi, strict=True))
        mask = self.mask[vs]
        h = u.length(self.grid.spacing)  # (hx, hy, hz) lattice axes
        E = np.where(mask, u.stress(self.E[vs]), 0.0)
        fixed = np.zeros(tuple(n + 1 for n in mask.shape) + (3,), dtype=bool)
        values = None
        if self.anchors is not None:
            fixed |= anchor_nodes(self.anchors[vs] & mask)[..., None]
        if self.prescribed is not None:
            pf = self.prescribed[0][ns]
            pv = self.prescribed[1][ns]
            if np.any(pv[pf] != 0):
                values = np.where(pf, u.length(pv), 0.0)
            fixed |= pf
        springs = None
        if self.support_stiffness is not None:
            k = self.support_stiffness
            k = u.foundation(k[vs] if np.ndim(k) else k)
            faces = None if self.support_faces is None else self.support_faces[vs]
            springs = _loads.foundation_springs(mask, h, k, faces=faces)
        op = ElasticityOperator(E, h, self.nu, fixed=fixed, springs=springs,
                                integration=self.integration)
        check_supported(mask, fixed & op.active[..., None], springs, h, grid=self.grid,
                        offset_zyx=tuple(lo))
        f = np.zeros(op.shape)
        p = self.pleural_pressure
        if np.any(np.asarray(p) != 0):
            pk = u.stress(p[vs] if np.ndim(p) else p)
            faces = None if self.pressure_faces is None else self.pressure_faces[vs]
            toward = None if self.pressure_toward is None else self.pressure_toward[vs]
            f += _loads.pressure_load(mask, h, pk, faces=faces, toward=toward)
        if self.gravity is not None:
            g_lat = self.grid.vector_to_lattice(self.gravity)
            rho = self.density[vs]
            bf = u.body_force(rho[..., None] * g_lat)
            f += _loads.gravity_load(mask, h, bf)
        if self.nodal_forces is not None:
            f += self.nodal_forces[ns] * u.stress_per_pa * (1000.0 * u.length_per_mm) ** 2
        if values is not None:
            values *= fixed
            f -= op.apply(values, constrained=False)
        f *= op.free
        self._system = (op, f, values)
        return self._system

    def load_summary(self) -> dict:
        """The loads this problem applies, in public units (for reports)."""
        out = {"pleural_pressure_Pa": (float(np.mean(self.pleural_pressure))
                                       if np.ndim(self.pleural_pressure)
                                       else self.pleural_pressure),
               "gravity_m_s2": None if self.gravity is None else self.gravity.tolist(),
               "density_kg_m3_mean": (None if self.density is None
                                      else float(self.density[self.mask].mean())),
               "support_stiffness_Pa_per_mm": (None if self.support_stiffness is None else
                                               float(np.mean(self.support_stiffness))),
               "anchored_voxels": 0 if self.anchors is None else int(
                   (self.anchors & self.mask).sum())}
        return out

    # ------------------------------------------------------------ solve
    def solve(self, *, method: str = "gmg", rtol: float = 1e-8, maxiter: int = 500,
              progress: bool | Callable = False, mg_options: dict | None = None,
              x0=None) -> StaticSolution:
        """Solve the static problem.

        Parameters
        ----------
        method : {"gmg", "amg", "jacobi", "direct"}
            Preconditioner for CG (or a direct solve); see :mod:`.solvers`.
        rtol : float
            Relative residual tolerance ``‖b − A u‖ / ‖b‖``.
        maxiter : int
        progress : bool or callable
            Show a progress bar (tqdm) of the residual, or call ``progress(k, relres)``.
        mg_options : dict, optional
            Options of :class:`~voxlung.mechanics.multigrid.GeometricMultigrid`.
        x0 : ndarray, optional
            Warm start, nodal kernel-unit array from an earlier solve.

        Raises
        ------
        SingularSystemError
            A component of the mask has no anchor and no support.
        ConvergenceError
            CG did not reach ``rtol`` (the message carries the residual history).
        """
        if method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {method!r}")
        op, f, uD = self.system()
        callback, bar = _progress_callback(progress, rtol)
        try:
            x, info = solve_operator(op, f, method=method, rtol=rtol, maxiter=maxiter, x0=x0,
                                     callback=callback, mg_options=mg_options)
        finally:
            if bar is not None:
                bar.close()
        if uD is not None:
            x += uD
        x *= op.active[..., None]
        u_nodes = x
        if not np.all(np.isfinite(u_nodes)):
            raise InputError("the solve produced non-finite displacements")
        return self._solution(u_nodes, info)

    def _solution(self, u_nodes_kernel: np.ndarray, info: SolveInfo) -> StaticSolution:
        lo, hi = self.crop
        u_mm = self.units.displacement_to_mm(u_nodes_kernel)
        u_world = self.grid.vector_to_world(u_mm)
        node_grid = self.grid.crop(lo, hi).node_grid()
        centres = np.zeros(tuple(int(n) for n in hi - lo) + (3,))
        nz, ny, nx = centres.shape[:3]
        for a in range(8):
            dk, dj, di = a >> 2 & 1, a >> 1 & 1, a & 1
            centres += u_world[dk:dk + nz, dj:dj + ny, di:di + nx]
        centres /= 8.0
        full = np.zeros(self.grid.shape + (3,))
        vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        full[vs] = centres * self.mask[vs][..., None]
        return StaticSolution(self.grid, full, node_grid, u_world, info, self)


def _progress_callback(progress, rtol):
    if callable(progress):
        return progress, None
    if not progress:
        return None, None
    from tqdm.auto import tqdm

    target = max(-np.log10(rtol), 1.0)
    bar = tqdm(total=round(target, 1), desc="CG (digits of residual)", unit="digit",
               bar_format="{desc}: {bar} {n:.1f}/{total:.1f} [{elapsed}]")

    def cb(k, res):
        digits = min(max(-np.log10(max(res, 1e-300)), 0.0), target)
        bar.n = round(digits, 1)
        bar.set_postfix_str(f"it {k}, r={res:.1e}", refresh=False)
        bar.refresh()

    return cb, bar


def solve_static(grid: VoxelGrid, mask, E, *, method: str = "gmg", rtol: float = 1e-8,
                 maxiter: int = 500, progress=False, **problem_kwargs) -> StaticSolution:
    """Build a :class:`MechanicsProblem` and solve it (see its parameters).

    Returns
    -------
    StaticSolution
        ``.displacement``: ``grid.shape + (3,)``, mm, LPS components, voxel centres.
    """
    return MechanicsProblem(grid, mask, E, **problem_kwargs).solve(
        method=method, rtol=rtol, maxiter=maxiter, progress=progress)
