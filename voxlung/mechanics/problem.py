"""Static linear elasticity on a masked CT lattice: the public entry point.

:class:`MechanicsProblem` is an immutable declaration — grid, mask, Young's modulus,
Poisson's ratio, Dirichlet conditions, loads, support — validated and normalised when it is
made and changed with :func:`dataclasses.replace`. :meth:`MechanicsProblem.discretise`
converts it to kernel units at one boundary (:mod:`voxlung.mechanics.units`), crops the
lattice to the mask's bounding box, checks that no component floats and returns a
:class:`DiscreteSystem` (operator, right-hand side, prescribed values, bookkeeping).
A :class:`~voxlung.mechanics.solvers.LinearSolver` on that system holds the preconditioner;
:class:`StaticSolution` carries displacements (mm, LPS) on voxel centres and nodes and the
reaction forces (N) on the constrained nodes.

Units at this surface: lengths and displacements mm, E and pressures Pa, density kg/m³,
gravity m/s² (LPS vector; supine gravity is ``(0, +9.81, 0)``), body force density N/m³,
support stiffness Pa/mm, forces N.

Example — a block under a pressure on its top face, on rollers (uniaxial stress)::

    from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
    prob = MechanicsProblem(grid, mask, 1000.0, nu=0.3,
                            fixed_nodes=[Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z")],
                            pressure=Pressure(100.0, on="+z"))
    sol = prob.solve()
    sol.reaction_total   # (0, 0, +100 Pa × top area) in N
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field
from functools import cached_property

import numpy as np

from voxlung.errors import ConvergenceError, InputError
from voxlung.grid import VoxelGrid
from voxlung.lattice import as_mask, gather_corners
from voxlung.mechanics import loads as _loads
from voxlung.mechanics.constraints import Dirichlet, NodeSet, check_supported
from voxlung.mechanics.element import check_nu
from voxlung.mechanics.loads import FaceSet, Pressure
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.mechanics.solvers import METHODS, LinearSolver, SolveInfo, check_tolerances
from voxlung.mechanics.units import MM_KPA, UnitSystem

__all__ = ["MechanicsProblem", "DiscreteSystem", "StaticSolution", "solve_static",
           "STANDARD_GRAVITY", "NU_WARN", "NU_MAX", "SUPPORT_MODES", "SYSTEM_STORAGES"]

#: m/s²
STANDARD_GRAVITY = 9.80665

#: Poisson's ratios above NU_WARN are accepted with a warning of the cost, above NU_MAX refused.
#: With SRI hex8 and GMG-CG the iteration count grows like (1 − 2ν)^(−0.9) as ν → 0.5 (Lamé
#: octant shell) for no change of the answer: reduced integration does not lock, so above
#: NU_WARN only the cost grows (warned), up to NU_MAX.
NU_WARN = 0.499
NU_MAX = 0.4995

#: Chest-wall spring models (``MechanicsProblem.support_mode``).
SUPPORT_MODES = ("axis", "normal")

#: Storages of a :class:`DiscreteSystem` (``MechanicsProblem.discretise(storage=)``).
SYSTEM_STORAGES = ("box", "compact", "auto")


# =============================================================================== solution
@dataclass(frozen=True, eq=False)
class StaticSolution:
    """Result of a static solve (public units: mm, N, LPS components).

    The fields are stored on the mask's bounding box (:attr:`box`: the crop of the
    :class:`DiscreteSystem`, one voxel wider than the mask), where the FE solution lives;
    the whole-grid forms (:attr:`displacement`, :meth:`displacement_full`,
    :meth:`nodal_displacement_full`, :meth:`reactions_full`) are padded with zeros when
    asked for, into a new array each time. They are not cached: the result never grows
    after the solve, at the price of one pass over the grid per access (keep the array if
    you use it repeatedly; a cached copy would keep the whole-grid float64 field —
    ``grid.shape`` × 24 bytes — for the result's life, which is what this storage avoids).
    On lungs, which fill a small part of the CT, the result is then a fraction of the
    whole-grid field (``benchmarks/bench_static_memory.py``).

    Attributes
    ----------
    grid : VoxelGrid
        The input grid.
    displacement_box : ndarray, shape ``box_shape + (3,)``, float64
        u at the voxel centres of :attr:`box` (mean of the 8 corner nodes), mm, LPS
        components ``(x, y, z)``; zero outside the mask. The stored field.
    node_grid : VoxelGrid
        Grid of the voxel corners of the cropped box where the FE solution lives
        (see :meth:`nodal_displacement_full` for the input grid's nodes).
    nodal_displacement : ndarray, shape ``node_grid.shape + (3,)``
        u at the nodes, mm, LPS components; zero at nodes touched by no voxel.
    info : SolveInfo
        The linear solve (a result of :meth:`MechanicsProblem.solve` keeps no reference to
        the preconditioner it built: hold a :class:`~voxlung.mechanics.solvers.LinearSolver`
        to re-use one).
    problem : MechanicsProblem
    reaction_nodes : ndarray of int, shape ``(n,)``
        Flat indices (C order of ``node_grid``) of the nodes with a constrained DOF.
    reaction_forces : ndarray, shape ``(n, 3)``
        The reaction force on each of those nodes, N, LPS components (:attr:`reactions`
        is the same on the whole node box).
    system : DiscreteSystem
    applied_load_total, support_force_total : ndarray (3,)
        Sums of the applied loads and of the chest-wall spring forces, N, LPS.
    """

    grid: VoxelGrid
    displacement_box: np.ndarray
    node_grid: VoxelGrid
    nodal_displacement: np.ndarray
    info: SolveInfo
    problem: MechanicsProblem = field(repr=False)
    reaction_nodes: np.ndarray | None = field(default=None, repr=False)
    reaction_forces: np.ndarray | None = field(default=None, repr=False)
    system: DiscreteSystem | None = field(default=None, repr=False)
    applied_load_total: np.ndarray | None = None
    support_force_total: np.ndarray | None = None

    # ------------------------------------------------------------ where the fields live
    @property
    def box(self) -> tuple[slice, slice, slice]:
        """The voxels of the input grid where :attr:`displacement_box` lives: slices
        ``(z, y, x)`` of the mask's bounding box and one voxel around it, clipped to the
        grid (:attr:`MechanicsProblem.crop`; ``grid.shape`` indices)."""
        return _slices(self.system.offset, self.system.stop)

    @property
    def node_offset(self) -> tuple[int, int, int]:
        """Index (z, y, x) of ``node_grid``'s first node in the input grid's node lattice."""
        return tuple(int(v) for v in self.system.offset)

    @property
    def input_node_grid(self) -> VoxelGrid:
        """The node lattice of the input grid (``grid.shape + 1``)."""
        return self.grid.node_grid()

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays this result stores (its problem and system aside)."""
        return sum(int(v.nbytes) for v in vars(self).values() if isinstance(v, np.ndarray))

    # ------------------------------------------------------------ whole-grid fields
    @property
    def displacement(self) -> np.ndarray:
        """u at the voxel centres of the whole input grid, ``grid.shape + (3,)``, float64,
        mm, LPS components; zero outside the mask. Padded from :attr:`displacement_box`
        into a new array on every access (``grid.shape`` × 24 bytes): inside voxlung, and
        wherever the box suffices, use :attr:`displacement_box` or :meth:`displacement_in`."""
        return self.displacement_full()

    def displacement_full(self, dtype=np.float64) -> np.ndarray:
        """:attr:`displacement` in ``dtype`` (``np.float32`` for export: half the bytes,
        about 1e-7 relative rounding; no float64 whole-grid array is made on the way)."""
        return self.displacement_in(tuple(slice(0, n) for n in self.grid.shape), dtype)

    def displacement_in(self, region, dtype=np.float64) -> np.ndarray:
        """u at the voxel centres of ``region`` of the input grid, mm, LPS.

        Parameters
        ----------
        region : tuple of 3 slices
            Voxels ``(z, y, x)`` of the input grid (step 1, within ``grid.shape``), e.g. the
            lungs' bounding box of a run folder.
        dtype : numpy dtype
            Of the returned array (float64 or float32).

        Returns
        -------
        ndarray, shape ``region's shape + (3,)``
            A new array; zero outside the stored :attr:`box`.
        """
        return _box_to(self.displacement_box, self.system.offset, region, self.grid.shape,
                       dtype)

    def magnitude(self) -> np.ndarray:
        """``|u|`` at the voxel centres of the whole input grid, mm (padded: a new array)."""
        full = np.zeros(self.grid.shape)
        full[self.box] = self.magnitude_box()
        return full

    def magnitude_box(self) -> np.ndarray:
        """``|u|`` at the voxel centres of :attr:`box`, mm."""
        return np.linalg.norm(self.displacement_box, axis=-1)

    def _embed(self, a: np.ndarray, dtype=np.float64) -> np.ndarray:
        full = np.zeros(tuple(n + 1 for n in self.grid.shape) + a.shape[3:], dtype=dtype)
        lo = self.node_offset
        full[tuple(slice(o, o + n) for o, n in zip(lo, a.shape[:3], strict=True))] = a
        return full

    def nodal_displacement_full(self, dtype=np.float64) -> np.ndarray:
        """u at every node of the input grid, ``(nz+1, ny+1, nx+1, 3)``, mm, LPS; zero at
        nodes touched by no mask voxel (a new array, in ``dtype``: float32 for export)."""
        return self._embed(self.nodal_displacement, dtype)

    # ------------------------------------------------------------ reactions
    @property
    def reactions(self) -> np.ndarray:
        """Reaction force of the Dirichlet constraints on each node of ``node_grid``,
        ``node_grid.shape + (3,)``, N, LPS components (``(K + S) u − f`` on the constrained
        DOFs, rotated to LPS; zero elsewhere). Made from :attr:`reaction_forces` on every
        access (a new array)."""
        out = np.zeros(tuple(self.node_grid.shape) + (3,))
        if self.reaction_nodes is not None:
            out.reshape(-1, 3)[self.reaction_nodes] = self.reaction_forces
        return out

    def reactions_full(self) -> np.ndarray:
        """:attr:`reactions` on every node of the input grid, N, LPS."""
        return self._embed(self.reactions)

    @property
    def reaction_total(self) -> np.ndarray:
        """Sum of the reaction forces, N, LPS ``(3,)``. In equilibrium
        ``reaction_total + applied_load_total + support_force_total = 0``."""
        if self.reaction_forces is None:
            return np.zeros(3)
        return self.reaction_forces.reshape(-1, 3).sum(axis=0)

    def summary(self) -> dict:
        m = self.magnitude_box()[self.system.mask]
        return {"max_displacement_mm": float(m.max()), "mean_displacement_mm": float(m.mean()),
                "reaction_total_N": self.reaction_total.tolist(),
                "applied_load_total_N": self.applied_load_total.tolist(),
                **self.info.as_dict()}


def _box_to(a: np.ndarray, offset, region, shape, dtype) -> np.ndarray:
    """The voxel field ``a`` (stored on the box starting at voxel ``offset``) on ``region``
    (3 slices of a grid of ``shape``), zero outside the box: a new ``dtype`` array."""
    if not (isinstance(region, tuple) and len(region) == 3
            and all(isinstance(r, slice) for r in region)):
        raise InputError("region must be a tuple of 3 slices (z, y, x) of the input grid")
    rs = []
    for r, n in zip(region, shape, strict=True):
        start, stop, step = r.indices(n)
        if step != 1:
            raise InputError("region's slices must have step 1")
        rs.append((start, max(stop, start)))
    out = np.zeros(tuple(b - a_ for a_, b in rs) + a.shape[3:], dtype=dtype)
    src, dst = [], []
    for (r0, r1), o, m in zip(rs, offset, a.shape[:3], strict=True):
        lo, hi = max(r0, int(o)), min(r1, int(o) + m)
        if hi <= lo:
            return out
        src.append(slice(lo - int(o), hi - int(o)))
        dst.append(slice(lo - r0, hi - r0))
    out[tuple(dst)] = a[tuple(src)]
    return out


def _to_world(grid: VoxelGrid, v: np.ndarray) -> np.ndarray:
    """``grid.vector_to_world(v)`` for a float64 ``v``; ``v`` itself (no copy) when the
    direction is the identity (the same values: the rotation is exact then)."""
    if np.array_equal(grid.direction, np.eye(3)):
        return v
    return grid.vector_to_world(v)


# =============================================================================== system
@dataclass(frozen=True, eq=False)
class DiscreteSystem:
    """A discretised problem on the cropped lattice (kernel units, lattice frame).

    Two storages (:attr:`storage`, :meth:`MechanicsProblem.discretise` ``storage=``):
    ``"box"`` — nodal vectors, moduli and masks over the cropped bounding box (what every
    solver and model of voxlung reads); ``"compact"`` — over the active nodes and voxels only
    (:class:`~voxlung.mechanics.operator.CompactElasticityOperator`; nodal vectors
    ``(n_nodes, 3)``), for one large static solve: :meth:`solve` and :meth:`solution` give
    the same :class:`StaticSolution` (box arrays), :meth:`with_E`, :meth:`x0_from` and
    :attr:`load` work alike; :meth:`box` makes the box form. On lungs, which fill only part
    of their box, the compact form's operator and right-hand side take much less memory per
    free DOF than the box form's.

    Attributes
    ----------
    operator : ElasticityOperator or CompactElasticityOperator
        ``A`` on the cropped box (or on its active nodes).
    rhs : ndarray ``operator.shape``
        Right-hand side on the free DOFs: ``W (f − A u_D)``.
    prescribed : ndarray or None
        Dirichlet values ``u_D`` (kernel length, lattice components; zero elsewhere;
        ``operator.shape``), None when all are zero.
    constrained_load : ndarray, 1-D
        External nodal forces on the constrained DOFs (``np.flatnonzero(constrained)``
        order), kernel force: what the reactions balance there (the full load is
        :attr:`load`; only this part is stored, to keep one nodal vector per system).
    load_total : ndarray (3,)
        Sum of the external nodal forces on active nodes, kernel force, lattice components.
    offset, stop : tuple of int
        Crop ``[offset, stop)`` of the input grid's voxels (z, y, x); the node lattice starts
        at the input node ``offset``.
    grid : VoxelGrid
        The input grid.
    node_grid : VoxelGrid
        The cropped node lattice.
    mask : ndarray bool
        Cropped mask.
    units : UnitSystem
    problem : MechanicsProblem
    """

    operator: ElasticityOperator
    rhs: np.ndarray
    prescribed: np.ndarray | None
    constrained_load: np.ndarray
    load_total: np.ndarray
    offset: tuple
    stop: tuple
    grid: VoxelGrid
    node_grid: VoxelGrid
    mask: np.ndarray
    units: UnitSystem
    problem: MechanicsProblem = field(repr=False)

    @property
    def storage(self) -> str:
        """``"box"`` or ``"compact"`` (the operator's storage)."""
        return self.operator.storage

    @property
    def constrained(self) -> np.ndarray:
        """Dirichlet DOFs of active nodes, bool ``operator.shape``."""
        op = self.operator
        if op.storage == "compact":  # every stored node is active
            return op.fixed
        return op.fixed & op.active[..., None]

    def compact(self) -> DiscreteSystem:
        """This system over the active nodes and voxels only (``storage="compact"``; itself
        if it already is): operator :meth:`ElasticityOperator.compact
        <voxlung.mechanics.operator.ElasticityOperator.compact>`, right-hand side and
        prescribed values gathered (the constrained loads keep their order: compact nodes
        ascend in the box's flat order)."""
        if self.storage == "compact":
            return self
        oc = self.operator.compact()
        pre = None if self.prescribed is None else oc.compress(self.prescribed)
        return dataclasses.replace(self, operator=oc, rhs=oc.compress(self.rhs),
                                   prescribed=pre)

    def box(self) -> DiscreteSystem:
        """This system in box storage (itself if it already is; else rebuilt from the
        problem, with this system's moduli)."""
        if self.storage == "box":
            return self
        return self.problem.discretise()

    @property
    def load(self) -> np.ndarray:
        """External nodal forces ``f`` (pressure, body force, nodal forces) on the active
        DOFs, kernel force, ``operator.shape`` (rebuilt from ``rhs``: a new array)."""
        op = self.operator
        f = self.rhs.copy()
        if self.prescribed is not None:
            f += op.apply(self.prescribed, constrained=False) * op.free
        f.reshape(-1)[np.flatnonzero(self.constrained)] = self.constrained_load
        return f

    def solver(self, method: str = "gmg", options: dict | None = None) -> LinearSolver:
        """A :class:`~voxlung.mechanics.solvers.LinearSolver` on this system (holds the
        preconditioner: build once, solve many times)."""
        return LinearSolver(self, method, options)

    def with_E(self, E) -> DiscreteSystem:
        """The same lattice, constraints and loads with another Young's modulus (Pa, a number
        or ``grid.shape``); the right-hand side is refreshed where it depends on E
        (prescribed displacements). For repeated solves on a changing E."""
        Ef = _voxel_field(E, self.grid.shape, "E (Young's modulus, Pa)")
        _check_modulus(Ef, self.problem.mask)
        vs = _slices(self.offset, self.stop)
        Ek = np.where(self.mask, self.units.stress(Ef[vs]), 0.0)
        op = self.operator.with_E(Ek)  # a compact operator reads Ek on its active voxels
        rhs = self.rhs
        if self.prescribed is not None:  # W (f − A' u_D) = rhs + W (A − A') u_D
            rhs = rhs + (self.operator.apply(self.prescribed, constrained=False)
                         - op.apply(self.prescribed, constrained=False)) * op.free
        return dataclasses.replace(self, operator=op, rhs=rhs,
                                   problem=dataclasses.replace(self.problem, E=Ef))

    def x0_from(self, x0) -> np.ndarray:
        """A warm start in kernel units from a StaticSolution or a nodal displacement in mm
        (LPS) on the cropped node lattice or on the input grid's node lattice."""
        if isinstance(x0, StaticSolution):
            x0 = x0.nodal_displacement
        u = np.asarray(x0, dtype=np.float64)
        full = tuple(n + 1 for n in self.grid.shape) + (3,)
        op = self.operator
        box = op.box_shape if op.storage == "compact" else op.shape
        if u.shape == full:
            u = u[_slices(self.offset, tuple(b + 1 for b in self.stop))]
        if u.shape != box:
            raise InputError(f"x0 has shape {u.shape}: give a StaticSolution or a nodal "
                             f"displacement (mm, LPS) of shape {box} or {full}")
        if not np.all(np.isfinite(u)):
            raise InputError("x0 has NaN/inf values")
        x = self.units.length(self.grid.vector_to_lattice(u))
        if op.storage == "compact":
            x = op.compress(x)
        if self.prescribed is not None:
            x = x - self.prescribed
        return x * self.operator.free

    def solve(self, *, method: str = "gmg", rtol: float = 1e-8, maxiter: int = 500,
              options: dict | None = None, x0=None, callback: Callable | None = None,
              solver: LinearSolver | None = None, refresh: str = "always") -> StaticSolution:
        """Solve with ``solver`` (re-used; updated first if it was built for another
        operator, e.g. before :meth:`with_E`, with ``refresh`` as in
        :meth:`LinearSolver.update <voxlung.mechanics.solvers.LinearSolver.update>`: the
        preconditioner refreshed now, or ``"lazy"``: kept while CG converges with it) or a
        new :class:`LinearSolver` (``method``, ``options``); ``x0`` as in :meth:`x0_from`.
        A solver made here is dropped before the result is made (its
        ``info.preconditioner`` is None: pass ``solver=`` to re-use one)."""
        check_tolerances(rtol, maxiter)
        own = solver is None
        solver = solver or self.solver(method, options)
        if solver.operator is not self.operator:
            solver.update(self, refresh=refresh)
        xk = None if x0 is None else self.x0_from(x0)
        x, info = solver.solve(self.rhs, x0=xk, rtol=rtol, maxiter=maxiter, callback=callback)
        if own:  # the preconditioner made here is freed before the result is made
            info.preconditioner = None
            del solver
        return self.solution(x, info)

    def solution(self, x: np.ndarray, info: SolveInfo) -> StaticSolution:
        """Public :class:`StaticSolution` from the free-DOF solution ``x`` (kernel units;
        not modified): its fields on the cropped box, the reactions on the constrained
        nodes only. Made with one nodal vector on the box and one voxel field on the box
        beyond what the result keeps (no whole-grid array)."""
        op = self.operator
        compact = op.storage == "compact"
        u = np.array(x, dtype=np.float64).reshape(op.shape)
        if self.prescribed is not None:
            u += self.prescribed
        if not compact:  # every compact node is active
            u *= op.active[..., None]
        if not np.all(np.isfinite(u)):
            raise ConvergenceError(
                f"{info.method}: the solve produced {int((~np.isfinite(u)).sum())} non-finite "
                "displacements (a solver failure, not bad input): try method='direct' on a "
                "small problem or 'amg', check the range of E (contrast, tiny or huge values) "
                "and the constraints", info.residuals)
        units, grid = self.units, self.grid
        idx = np.flatnonzero(self.constrained)
        r = op.apply(u, constrained=False).reshape(-1)[idx] - self.constrained_load
        nodes, forces = self.node_forces(idx, r)
        to_n = units.force_to_newton
        load_total = grid.vector_to_world(to_n(self.load_total))
        support = np.zeros(3)
        if op.has_springs:
            support = grid.vector_to_world(to_n(-op.spring_force(u)).reshape(-1, 3).sum(0))
        if compact:  # the solution is reported on the box
            u = op.expand(u)
        u /= units.length_per_mm  # kernel length → mm, in place
        u_world = _to_world(grid, u)
        return StaticSolution(grid, self.voxel_centres_box(u_world), self.node_grid, u_world,
                              info, self.problem, nodes, forces, self, load_total, support)

    def node_forces(self, idx: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kernel forces ``values`` on the DOFs ``idx`` (flat, ``operator.shape``) as
        ``(nodes, forces)``: the flat box indices (``node_grid``) of the nodes they touch
        and their force there, N, LPS ``(n, 3)`` (the storage of
        :attr:`StaticSolution.reaction_forces`)."""
        op = self.operator
        rows, col = np.divmod(np.asarray(idx, dtype=np.int64), 3)
        nodes, pos = np.unique(rows, return_inverse=True)
        f = np.zeros((nodes.size, 3))
        f[pos, col] = values
        if op.storage == "compact":
            nodes = np.asarray(op.nodes, dtype=np.int64)[nodes]
        f = self.grid.vector_to_world(self.units.force_to_newton(f))
        return nodes, f

    def voxel_centres_box(self, u_nodal: np.ndarray) -> np.ndarray:
        """A nodal vector field on the cropped lattice (``node_grid``, e.g. u in mm, LPS:
        ``(nz+1, ny+1, nx+1, 3)``) at the voxel centres of the cropped box: the mean of
        each voxel's 8 corners inside the mask, zero outside; ``mask.shape + (3,)``."""
        c = gather_corners(u_nodal)
        c /= 8.0
        c *= self.mask[..., None]
        return c

    def voxel_centres(self, u_nodal: np.ndarray) -> np.ndarray:
        """:meth:`voxel_centres_box` on the whole input grid (zero outside the box),
        ``grid.shape + (3,)``."""
        full = np.zeros(self.grid.shape + (3,))
        full[_slices(self.offset, self.stop)] = self.voxel_centres_box(u_nodal)
        return full


def _slices(lo, hi):
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


# =============================================================================== checks
def _readonly(a, dtype):
    if isinstance(a, np.ndarray) and a.dtype == dtype and not a.flags.writeable:
        return a
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


def _voxel_mask(a, shape, name):
    m = as_mask(a, name)
    if m.shape != tuple(shape):
        raise InputError(f"{name} has shape {m.shape}, but the grid is {tuple(shape)} "
                         "(z, y, x); resample it onto the grid")
    return _readonly(m, bool)


def _voxel_field(a, shape, name):
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or an array of the grid shape") from None
    if arr.ndim == 0:
        arr = np.full(tuple(shape), float(arr))
    elif arr.shape != tuple(shape):
        raise InputError(f"{name} has shape {arr.shape}, but the grid is {tuple(shape)} "
                         "(z, y, x)")
    return _readonly(arr, np.float64)


def _scalar_or_field(a, shape, name, *, nonneg=False):
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or an array of the grid shape") from None
    if arr.ndim and arr.shape != tuple(shape):
        raise InputError(f"{name} has shape {arr.shape}; expected a number or {tuple(shape)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite; it has {int((~np.isfinite(arr)).sum())} "
                         "NaN/inf values")
    if nonneg and np.any(arr < 0):
        raise InputError(f"{name} must be >= 0")
    return _readonly(arr, np.float64) if arr.ndim else float(arr)


def _check_modulus(E, mask):
    Em = E[mask]
    if not np.all(np.isfinite(Em)):
        raise InputError(f"E has {int((~np.isfinite(Em)).sum())} NaN/inf values inside the "
                         "mask; fill them before solving")
    if np.any(Em <= 0):
        raise InputError(f"E must be > 0 Pa inside the mask; {int((Em <= 0).sum())} voxels "
                         f"have E <= 0 (min {Em.min():g} Pa). Remove them from the mask or "
                         "give them a modulus")


def _check_poisson(nu) -> float:
    try:
        nu = float(nu)
        check_nu(nu)
    except (TypeError, ValueError) as exc:
        raise InputError(str(exc)) from None
    if nu > NU_MAX:
        raise InputError(
            f"Poisson's ratio nu={nu} is above {NU_MAX}: the hex8 element with selective-"
            "reduced integration gives the same answer as at 0.499, but multigrid-CG needs of "
            "the order of (1 - 2 nu)^-0.9 iterations (measured on a 24-voxel shell: 995 at "
            "0.4999, 115 at 0.499). Use nu <= 0.499 for near-incompressible tissue")
    if nu > NU_WARN:
        warnings.warn(
            f"Poisson's ratio nu={nu} > {NU_WARN}: expect about "
            f"{(1 - 2 * nu) / (1 - 2 * NU_WARN):.2f}^-0.9 = "
            f"{((1 - 2 * nu) / (1 - 2 * NU_WARN)) ** -0.9:.1f}x the CG iterations of "
            f"nu={NU_WARN} (raise maxiter), for a displacement that differs by < 0.1 %",
            UserWarning, stacklevel=4)
    return nu


def _as_tuple(x, kind, name):
    if x is None:
        return ()
    if isinstance(x, kind):
        return (x,)
    try:
        items = tuple(x)
    except TypeError:
        raise InputError(f"{name} must be a {kind.__name__} or a sequence of them, got "
                         f"{type(x).__name__}") from None
    for it in items:
        if not isinstance(it, kind):
            raise InputError(f"{name} must hold {kind.__name__} objects, got "
                             f"{type(it).__name__}")
    return items


# =============================================================================== problem
@dataclass(frozen=True, eq=False)
class MechanicsProblem:
    """A declared static problem on a voxel mask (immutable; change it with
    :func:`dataclasses.replace`, which validates again).

    Parameters
    ----------
    grid : VoxelGrid
    mask : bool ndarray, shape ``grid.shape``
        Voxels that are solid (each a hex8 element). Boolean, or numeric with values 0/1
        only: NaN (a float mask with NaN background) or other labels are refused — threshold
        explicitly (:func:`voxlung.lattice.as_mask`).
    E : float or ndarray ``grid.shape``
        Young's modulus, Pa; must be finite and > 0 inside the mask.
    nu : float
        Poisson's ratio, ``-1 < ν ≤ 0.4995``; ν ≤ 0.499 is handled without locking or extra
        cost, ``0.499 < ν ≤ 0.4995`` warns of the iteration cost (see :data:`NU_MAX`).
    anchors : bool ndarray ``grid.shape``, optional
        Voxels whose 8 corners are clamped (u = 0), e.g. apex and hilum labels.
    fixed_nodes : Dirichlet or sequence of Dirichlet, optional
        Prescribed displacement components on node sets (planes, sides, rollers, clamps),
        mm along the lattice axes (:class:`~voxlung.mechanics.constraints.Dirichlet`).
    prescribed : tuple (fixed, values), optional
        Raw Dirichlet arrays on the full node grid (``grid.shape + 1``): ``fixed`` bool
        ``(nz+1, ny+1, nx+1, 3)``, ``values`` mm along the lattice axes (broadcastable).
    pressure : float, ndarray, Pressure or sequence of Pressure, optional
        Surface pressures, Pa (:class:`~voxlung.mechanics.loads.Pressure` on a
        :class:`~voxlung.mechanics.loads.FaceSet`: a side of the bounding box, the boundary
        shared with a label, explicit faces, all exposed faces). A bare number or voxel
        array is a pressure on every exposed face.
    pleural_pressure : float or ndarray ``grid.shape``
        The lung case: pressure on the exposed mask faces (the pleura), Pa; traction
        ``−p n``. Negative values (a drop of pleural pressure) inflate.
    pressure_faces : bool ndarray, optional
        Only faces of these voxels carry the pleural pressure (default: all exposed faces).
    density : float or ndarray ``grid.shape``, optional
        Mass density, kg/m³ (needed with gravity); finite and ≥ 0 inside the mask.
    gravity : array_like (3,), optional
        Gravitational acceleration in LPS, m/s²; supine ``(0, 9.80665, 0)``. The body force
        is ``density × gravity``.
    body_force : array_like (3,) or ``grid.shape + (3,)``, optional
        A body force density given directly, N/m³ (= Pa/m), LPS components (added to
        ``density × gravity``).
    support_stiffness : float or ndarray, optional
        Chest-wall support as springs on the exposed faces (an elastic foundation), Pa/mm.
    support_faces : bool ndarray, optional
        Voxels whose exposed faces get springs (default: all).
    support_mode : {"axis", "normal"}
        ``"axis"`` (default): each exposed voxel face gets a spring along
        its own lattice axis (a diagonal term; on a staircase surface it also resists sliding
        along the wall). ``"normal"``: one spring per surface node along the smooth outward
        normal, stiffness block ``k A n nᵀ`` (``n`` from the Gaussian-smoothed signed distance
        of the mask, ``A`` the node's share of the surface area): the lung slides freely
        along the chest wall (:func:`~voxlung.mechanics.loads.normal_springs`).
    support_smoothing : float
        ``"normal"`` mode: σ of the Gaussian smoothing of the signed distance, in voxels
        (> 0; default 1.5; see :func:`~voxlung.mechanics.loads.surface_normals`).
    nodal_forces : ndarray ``(nz+1, ny+1, nx+1, 3)``, optional
        Extra nodal forces in N along the lattice axes.
    units : UnitSystem
        Kernel unit system (results do not depend on it).
    integration : {"sri", "full"}
        Volumetric integration of the hex8 element: ``"sri"`` (selective-reduced, the
        default) does not lock as ν → 0.5 and is exact for the uniform-strain cases;
        ``"full"`` (2×2×2 Gauss for all terms) is the textbook element of micro-FE codes
        (ParOSol), for comparisons with them; it locks (too stiff) for ν ≳ 0.45.
    """

    grid: VoxelGrid
    mask: np.ndarray
    E: np.ndarray
    _: KW_ONLY
    nu: float = 0.3
    anchors: np.ndarray | None = None
    fixed_nodes: tuple = ()
    prescribed: tuple | None = None
    pressure: tuple = ()
    pleural_pressure: float | np.ndarray = 0.0
    pressure_faces: np.ndarray | None = None
    density: float | np.ndarray | None = None
    gravity: np.ndarray | None = None
    body_force: np.ndarray | None = None
    support_stiffness: float | np.ndarray | None = None
    support_faces: np.ndarray | None = None
    nodal_forces: np.ndarray | None = None
    units: UnitSystem = MM_KPA
    integration: str = "sri"
    support_mode: str = "axis"
    support_smoothing: float = 1.5

    def __post_init__(self):
        grid = self.grid
        if not isinstance(grid, VoxelGrid):
            raise InputError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
        shape = grid.shape
        nshape = tuple(n + 1 for n in shape) + (3,)
        # frozen: every field is normalised once, here (object.__setattr__)
        self._declare_tissue(shape)
        self._declare_constraints(shape, nshape)
        self._declare_loads(shape)
        self._declare_support(shape)
        self._declare_nodal_forces(nshape)
        self._declare_options()

    def _set(self, name, value) -> None:
        object.__setattr__(self, name, value)

    def _declare_tissue(self, shape) -> None:
        """The mask, E, ν and the anchors."""
        mask = _voxel_mask(self.mask, shape, "mask")
        if not mask.any():
            raise InputError("the mask is empty: there is no tissue to model; check the "
                             "segmentation or the label value")
        self._set("mask", mask)
        E = _voxel_field(self.E, shape, "E (Young's modulus, Pa)")
        _check_modulus(E, mask)
        self._set("E", E)
        self._set("nu", _check_poisson(self.nu))
        if self.anchors is not None:
            self._set("anchors", _voxel_mask(self.anchors, shape, "anchors"))

    def _declare_constraints(self, shape, nshape) -> None:
        """The Dirichlet conditions and the prescribed ``(fixed, values)`` pair."""
        fixed_nodes = _as_tuple(self.fixed_nodes, Dirichlet, "fixed_nodes")
        for d in fixed_nodes:
            d.check(shape)
        self._set("fixed_nodes", fixed_nodes)
        if self.prescribed is None:
            return
        try:
            fixed, values = self.prescribed
        except (TypeError, ValueError):
            raise InputError("prescribed must be a pair (fixed, values)") from None
        fixed = as_mask(fixed, "prescribed fixed mask")
        if fixed.shape != nshape:
            raise InputError(f"prescribed fixed mask has shape {fixed.shape}, expected "
                             f"{nshape} (nodes = voxels + 1, components x, y, z)")
        try:
            values = np.broadcast_to(np.asarray(values, dtype=np.float64), nshape)
        except ValueError:
            raise InputError(f"prescribed values must broadcast to {nshape}") from None
        if not np.all(np.isfinite(values[fixed])):
            raise InputError("prescribed displacement values must be finite")
        self._set("prescribed", (_readonly(fixed, bool), _readonly(values, np.float64)))

    def _declare_loads(self, shape) -> None:
        """Pressures (a number or array is one pressure on the exposed faces), the pleural
        pressure and its faces, density, gravity and the body force."""
        p = self.pressure
        if p is None or (isinstance(p, tuple) and not p):
            p = ()
        elif isinstance(p, (int, float, np.ndarray)) and not isinstance(p, bool):
            p = (Pressure(p, "exposed"),)
        p = _as_tuple(p, Pressure, "pressure")
        for q in p:
            q.check(shape)
        self._set("pressure", p)
        self._set("pleural_pressure", _scalar_or_field(self.pleural_pressure, shape,
                                                       "pleural_pressure"))
        if self.pressure_faces is not None:
            self._set("pressure_faces", _voxel_mask(self.pressure_faces, shape,
                                                    "pressure_faces"))
        if self.density is not None:
            rho = _voxel_field(self.density, shape, "density (kg/m³)")
            rm = rho[self.mask]
            if not np.all(np.isfinite(rm)):
                raise InputError(f"density has {int((~np.isfinite(rm)).sum())} NaN/inf values "
                                 "inside the mask; fill them (kg/m³) before solving")
            if np.any(rm < 0):
                raise InputError("density must be >= 0 kg/m³ inside the mask")
            self._set("density", rho)
        if self.gravity is not None:
            g = np.asarray(self.gravity, dtype=np.float64)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise InputError(f"gravity must be a finite LPS vector (3,) in m/s², got {g}")
            if self.density is None:
                raise InputError("gravity needs a density (kg/m³): pass density=")
            self._set("gravity", _readonly(g, np.float64))
        if self.body_force is not None:
            b = np.asarray(self.body_force, dtype=np.float64)
            if b.shape not in ((3,), shape + (3,)):
                raise InputError(f"body_force has shape {b.shape}; expected (3,) or "
                                 f"{shape + (3,)} (N/m³, LPS components)")
            if not np.all(np.isfinite(b[self.mask] if b.ndim == 4 else b)):
                raise InputError("body_force must be finite inside the mask (N/m³)")
            self._set("body_force", _readonly(b, np.float64))

    def _declare_support(self, shape) -> None:
        """The chest-wall spring stiffness and the faces it acts on."""
        if self.support_stiffness is not None:
            self._set("support_stiffness", _scalar_or_field(
                self.support_stiffness, shape, "support_stiffness (Pa/mm)", nonneg=True))
        if self.support_faces is not None:
            self._set("support_faces", _voxel_mask(self.support_faces, shape,
                                                   "support_faces"))

    def _declare_nodal_forces(self, nshape) -> None:
        if self.nodal_forces is None:
            return
        f = np.asarray(self.nodal_forces, dtype=np.float64)
        if f.shape != nshape:
            raise InputError(f"nodal_forces has shape {f.shape}, expected {nshape}")
        if not np.all(np.isfinite(f)):
            raise InputError("nodal_forces must be finite (N)")
        self._set("nodal_forces", _readonly(f, np.float64))

    def _declare_options(self) -> None:
        """Units, integration rule, spring model and its smoothing."""
        if not isinstance(self.units, UnitSystem):
            raise InputError(f"units must be a UnitSystem, got {type(self.units).__name__}")
        if self.integration not in ("sri", "full"):
            raise InputError(f"integration must be 'sri' or 'full', got {self.integration!r}")
        if self.support_mode not in SUPPORT_MODES:
            raise InputError(f"support_mode must be one of {SUPPORT_MODES}, got "
                             f"{self.support_mode!r}")
        try:
            sm = float(self.support_smoothing)
        except (TypeError, ValueError):
            sm = float("nan")
        if not (np.isfinite(sm) and sm > 0):
            raise InputError("support_smoothing must be a number of voxels > 0, got "
                             f"{self.support_smoothing!r}")
        self._set("support_smoothing", sm)

    # ------------------------------------------------------------ system
    @property
    def crop(self) -> tuple[np.ndarray, np.ndarray]:
        """Voxel index range ``[lo, hi)`` (z, y, x): the mask's bounding box plus one voxel
        (clipped to the grid), so that faces see their outside neighbours."""
        idx = np.argwhere(self.mask)
        lo = np.maximum(idx.min(0) - 1, 0)
        hi = np.minimum(idx.max(0) + 2, np.array(self.grid.shape))
        return lo, hi

    def same_operator(self, other: MechanicsProblem) -> bool:
        """True when ``other`` declares the same operator (grid, mask, E, ν, constraints,
        support, integration, units): the two differ at most in their loads, so one
        discretisation's operator serves both (:meth:`discretise` ``operator_of=``)."""
        def same(a, b):
            if a is b:
                return True
            if a is None or b is None:
                return False
            if isinstance(a, tuple) or isinstance(b, tuple):
                return (isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b)
                        and all(same(x, y) for x, y in zip(a, b, strict=True)))
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                return np.shape(a) == np.shape(b) and bool(np.array_equal(a, b))
            return a == b

        if not isinstance(other, MechanicsProblem):
            return False
        names = ("mask", "E", "nu", "anchors", "prescribed", "support_stiffness",
                 "support_faces", "support_mode", "support_smoothing", "integration")
        same_grid = self.grid is other.grid or (
            self.grid == other.grid
            and np.array_equal(self.grid.spacing, other.grid.spacing))
        return (same_grid and self.units == other.units
                and all(same(getattr(self, n), getattr(other, n)) for n in names)
                and len(self.fixed_nodes) == len(other.fixed_nodes)
                and all(a is b or a == b for a, b in zip(self.fixed_nodes, other.fixed_nodes,
                                                         strict=True)))

    def discretise(self, *, operator_of: DiscreteSystem | None = None,
                   storage: str = "box") -> DiscreteSystem:
        """A new :class:`DiscreteSystem` (kernel units, cropped lattice).

        Parameters
        ----------
        operator_of : DiscreteSystem, optional
            The discretisation of a problem with the same operator (:meth:`same_operator`:
            another load pattern of one scene): its operator, constraints and springs are
            re-used and only this problem's loads are discretised (a fraction of the cost
            of discretising the whole problem).
            A compact one gives a compact system whatever ``storage`` says.
        storage : {"box", "compact", "auto"}
            ``"box"`` (default): arrays over the cropped bounding box, what every model of
            voxlung reads. ``"compact"``: over the active nodes and voxels only
            (:meth:`DiscreteSystem.compact`; the box form is made and dropped).
            ``"auto"``: :meth:`auto_storage`.

        Raises
        ------
        SingularSystemError
            A component of the mask has no anchor and no support.
        InputError
            Dirichlet conditions that select no node or contradict each other;
            ``operator_of`` from a problem with another operator; an unknown ``storage``.
        """
        if storage not in SYSTEM_STORAGES:
            raise InputError(f"storage must be one of {SYSTEM_STORAGES}, got {storage!r}")
        if storage == "auto":
            storage = self.auto_storage()
        if storage == "compact" and operator_of is None:
            return self.discretise().compact()
        u = self.units
        lo, hi = self.crop
        vs = _slices(lo, hi)
        ns = _slices(lo, hi + 1)
        mask = self.mask[vs]
        h = u.length(self.grid.spacing)  # (hx, hy, hz) lattice axes
        if operator_of is not None:
            if not self.same_operator(operator_of.problem):
                raise InputError("discretise(operator_of=...): that system's problem declares "
                                 "another operator (mask, E, nu, constraints or support "
                                 "differ); discretise this problem on its own")
            op = operator_of.operator
            out = self._with_loads(op, operator_of.constrained, operator_of.prescribed,
                                   lo, hi, vs, ns, mask, h)
            return out.compact() if storage == "compact" else out
        E = np.where(mask, u.stress(self.E[vs]), 0.0)
        fixed, values = self._dirichlet(mask, lo, hi, ns)
        springs, blocks = self._springs(mask, vs, h)
        op = ElasticityOperator(E, h, self.nu, fixed=fixed, springs=springs,
                                integration=self.integration, spring_blocks=blocks)
        check_supported(mask, fixed & op.active[..., None], springs, h, grid=self.grid,
                        offset_zyx=tuple(lo), spring_blocks=op.spring_blocks)
        constrained = fixed & op.active[..., None]
        prescribed = None
        if values is not None and np.any(values[constrained] != 0):
            prescribed = u.length(np.where(constrained, values, 0.0))
        return self._with_loads(op, constrained, prescribed, lo, hi, vs, ns, mask, h)

    def _dirichlet(self, mask, lo, hi, ns):
        """``(fixed, values)`` on the cropped node lattice: the anchors' nodes, then each
        Dirichlet condition and the prescribed pair in turn (values in mm; ``None`` when no
        condition gives any). Raises InputError where two conditions prescribe different
        values on one DOF."""
        fixed = np.zeros(tuple(n + 1 for n in mask.shape) + (3,), dtype=bool)
        values = None  # prescribed values, mm, only where a condition gives some
        if self.anchors is not None:
            fixed |= NodeSet.voxels(self.anchors).select(self.grid.shape, mask, lo, hi)[..., None]
        conditions = [(d.describe(), *d.resolve(self.grid, mask, lo, hi))
                      for d in self.fixed_nodes]
        if self.prescribed is not None:
            conditions.append(("prescribed", self.prescribed[0][ns],
                               np.where(self.prescribed[0][ns], self.prescribed[1][ns], 0.0)))
        for what, fx, val in conditions:
            if values is None:
                values = np.zeros(fixed.shape)
            clash = fixed & fx & ~np.isclose(values, val, rtol=1e-12, atol=1e-12)
            if clash.any():
                raise InputError(f"Dirichlet condition '{what}' prescribes other values on "
                                 f"{int(clash.sum())} DOFs that an earlier condition (or an "
                                 "anchor) already fixes")
            values = np.where(fx, val, values)
            fixed |= fx
        return fixed, values

    def _springs(self, mask, vs, h):
        """``(springs, blocks)``: the chest-wall springs (kernel units) of
        ``support_mode`` — diagonal axis springs or the normal springs' 3 × 3 blocks —
        or ``(None, None)`` without support."""
        springs = blocks = None
        if self.support_stiffness is not None:
            k = self.support_stiffness
            k = self.units.foundation(k[vs] if np.ndim(k) else k)
            faces = None if self.support_faces is None else self.support_faces[vs]
            if self.support_mode == "normal":
                blocks = _loads.normal_springs(mask, h, k, faces=faces,
                                               smoothing=self.support_smoothing)
            else:
                springs = _loads.foundation_springs(mask, h, k, faces=faces)
        return springs, blocks

    def _with_loads(self, op, constrained, prescribed, lo, hi, vs, ns, mask, h):
        """The :class:`DiscreteSystem` of this problem's loads on the operator ``op``."""
        u = self.units
        compact = op.storage == "compact"
        f = np.zeros(op.node_shape + (3,))  # loads are assembled on the box
        for q in self.pressures():
            pk = u.stress(q.value[vs] if np.ndim(q.value) else q.value)
            f += _loads.faces_load(q.on.select(mask, vs), h, pk)
        bf = np.zeros(3) if self.body_force is None or self.body_force.ndim == 4 else \
            np.array(self.body_force)
        if self.gravity is not None:
            bf = bf + self.density[vs][..., None] * self.gravity
        if self.body_force is not None and self.body_force.ndim == 4:
            bf = bf + self.body_force[vs]
        if np.any(bf != 0):
            f += _loads.gravity_load(mask, h, u.body_force(self.grid.vector_to_lattice(bf)))
        if self.nodal_forces is not None:
            f += u.force(self.nodal_forces[ns])
        f *= op.active[..., None]
        if compact:
            f = op.compress(f)
        load_total = f.reshape(-1, 3).sum(0)
        constrained_load = f.reshape(-1)[np.flatnonzero(constrained)].copy()
        if prescribed is not None:
            f -= op.apply(prescribed, constrained=False)
        f *= op.free  # rhs = W (f − A u_D), in place: one nodal vector
        node_grid = self.grid.crop(lo, hi).node_grid()
        return DiscreteSystem(op, f, prescribed, constrained_load, load_total,
                              tuple(int(v) for v in lo), tuple(int(v) for v in hi), self.grid,
                              node_grid, mask, u, self)

    def pressures(self) -> tuple[Pressure, ...]:
        """Every pressure load of the declaration: ``pressure`` and, when nonzero, the
        pleural pressure on the exposed faces (``pressure_faces``)."""
        out = list(self.pressure)
        p = self.pleural_pressure
        if np.any(np.asarray(p) != 0):
            out.append(Pressure(p, FaceSet.exposed(self.pressure_faces)))
        return tuple(out)

    @cached_property
    def _discrete(self) -> DiscreteSystem:
        # computed once per (immutable) declaration; dataclasses.replace makes a new one
        return self.discretise()

    @cached_property
    def _discrete_compact(self) -> DiscreteSystem:
        # the compact form for solve(); the box form is not kept alongside
        if "_discrete" in self.__dict__:
            return self._discrete.compact()
        return self.discretise(storage="compact")

    def auto_storage(self, method: str = "gmg", options: dict | None = None) -> str:
        """The storage :meth:`solve` (``storage="auto"``) discretises in: ``"compact"`` for
        ``method="gmg"`` on a mask that leaves part of its cropped box empty (every lung,
        where GMG's V-cycle and CG run compactly anyway:
        :meth:`GeometricMultigrid.auto_storage
        <voxlung.mechanics.multigrid.GeometricMultigrid.auto_storage>`) unless ``options``
        ask for a box V-cycle (``storage``, ``coarsening="box"``,
        ``coarse="rediscretise"``); ``"box"`` otherwise (a full block, other methods)."""
        opts = options or {}
        if method != "gmg" or opts.get("storage", "auto") == "box" or \
                opts.get("coarsening", "auto") == "box" or \
                opts.get("coarse", "galerkin") == "rediscretise":
            return "box"
        lo, hi = self.crop
        return "box" if bool(self.mask[_slices(lo, hi)].all()) else "compact"

    def system(self):
        """``(operator, rhs, u_prescribed)`` of this declaration's discretisation (computed
        once; :meth:`discretise` returns a new :class:`DiscreteSystem` every call).

        ``u_prescribed`` is ``None`` when every Dirichlet value is zero."""
        s = self._discrete
        return s.operator, s.rhs, s.prescribed

    def load_summary(self) -> dict:
        """The loads and constraints this problem applies, in public units (for reports)."""
        p = self.pleural_pressure
        return {"pleural_pressure_Pa": float(np.mean(p)) if np.ndim(p) else p,
                "pressures": [{"faces": q.on.describe(), "pressure_Pa_mean":
                               float(np.mean(q.value))} for q in self.pressure],
                "gravity_m_s2": None if self.gravity is None else self.gravity.tolist(),
                "density_kg_m3_mean": (None if self.density is None
                                       else float(self.density[self.mask].mean())),
                "body_force_N_m3": (None if self.body_force is None else
                                    np.asarray(self.body_force).reshape(-1, 3).mean(0).tolist()),
                "support_stiffness_Pa_per_mm": (None if self.support_stiffness is None else
                                                float(np.mean(self.support_stiffness))),
                "support_mode": None if self.support_stiffness is None else self.support_mode,
                "nodal_force_total_N": (None if self.nodal_forces is None else
                                        self.nodal_forces.reshape(-1, 3).sum(0).tolist()),
                "anchored_voxels": 0 if self.anchors is None else int(
                    (self.anchors & self.mask).sum()),
                "dirichlet": [d.describe() for d in self.fixed_nodes]
                + (["prescribed arrays"] if self.prescribed is not None else [])}

    # ------------------------------------------------------------ solve
    def solve(self, *, method: str = "gmg", rtol: float = 1e-8, maxiter: int = 500,
              progress: bool | Callable = False, mg_options: dict | None = None,
              options: dict | None = None, x0=None, storage: str = "auto") -> StaticSolution:
        """Solve the static problem.

        Parameters
        ----------
        method : {"gmg", "amg", "jacobi", "direct"}
            Preconditioner for CG (see :mod:`.preconditioners`); ``"direct"`` is CG with an
            exact factorisation, its residual checked like the others.
        rtol : float
            Relative residual tolerance ``‖b − A u‖ / ‖b‖``, in (0, 1).
        maxiter : int
            ≥ 1.
        progress : bool or callable
            Show a progress bar (tqdm) of the residual, or call ``progress(k, relres)``.
        mg_options : dict, optional
            Options of :class:`~voxlung.mechanics.multigrid.GeometricMultigrid` (gmg).
        options : dict, optional
            Options of the preconditioner of any method (amg: ``max_coarse``, ``theta``,
            ``cycle``).
        x0 : StaticSolution or ndarray, optional
            Warm start: an earlier solution, or a nodal displacement in mm (LPS) on its
            ``node_grid`` or on the input grid's nodes.
        storage : {"auto", "box", "compact"}
            Storage of the system solved (:meth:`discretise`); ``"auto"`` (default):
            :meth:`auto_storage` — compact on lung-like masks with GMG. The solution is the
            same (box arrays); ``solution.system`` has this storage
            (:meth:`DiscreteSystem.box` gives the box form). On lungs the compact system
            needs less memory per free DOF (the ``popi`` section of
            ``benchmarks/bench_solver.py``).

        Raises
        ------
        InputError
            rtol, maxiter or x0 unusable, unknown method, options or storage.
        SingularSystemError
            A component of the mask has no anchor and no support.
        ConvergenceError
            CG did not reach ``rtol`` (the message carries the residual history), or the
            solution is not finite.
        """
        if method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {method!r}")
        check_tolerances(rtol, maxiter)
        opts = dict(options or {})
        if mg_options:
            if method != "gmg":
                raise InputError(f"mg_options are options of method='gmg', not {method!r}; "
                                 "use options=")
            opts.update(mg_options)
        if storage not in SYSTEM_STORAGES:
            raise InputError(f"storage must be one of {SYSTEM_STORAGES}, got {storage!r}")
        if storage == "auto":
            storage = self.auto_storage(method, opts)
        system = self._discrete_compact if storage == "compact" else self._discrete
        callback, bar = progress_callback(progress, rtol)
        try:
            return system.solve(method=method, rtol=rtol, maxiter=maxiter, options=opts,
                                x0=x0, callback=callback)
        finally:
            if bar is not None:
                bar.close()


def progress_callback(progress, rtol):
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
                 maxiter: int = 500, progress=False, mg_options: dict | None = None,
                 options: dict | None = None, x0=None, **problem_kwargs) -> StaticSolution:
    """Build a :class:`~voxlung.mechanics.MechanicsProblem` and solve it (see its parameters
    and :meth:`~voxlung.mechanics.MechanicsProblem.solve` for the solver options).

    Returns
    -------
    StaticSolution
        ``.displacement``: ``grid.shape + (3,)``, mm, LPS components, voxel centres;
        ``.reactions`` (N) on the constrained nodes.
    """
    return MechanicsProblem(grid, mask, E, **problem_kwargs).solve(
        method=method, rtol=rtol, maxiter=maxiter, progress=progress, mg_options=mg_options,
        options=options, x0=x0)
