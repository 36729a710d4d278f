"""Inertia: implicit Newmark time stepping of the linear problem (average acceleration).

The semi-discrete equations on the free DOFs of a :class:`~voxlung.mechanics.MechanicsProblem`
are ``M ü + A u = s(t) b``: ``A`` the elasticity operator (with chest-wall springs), ``b``
its right-hand side (pressure, body force, nodal forces and prescribed displacements, all
scaled by the load function ``s(t)``), ``M`` the mass matrix from the density.

**Scheme.** Newmark with β = 1/4, γ = 1/2 (the trapezoidal / average-acceleration rule):
unconditionally stable, second-order accurate, no numerical damping, and — for a linear
undamped system — it conserves ``½ u̇ᵀ M u̇ + ½ uᵀ A u`` exactly. Each step solves

    (A + 4/Δt² M) u_{n+1} = s_{n+1} b + M (4/Δt² u_n + 4/Δt u̇_n + ü_n),

then ``ü_{n+1} = 4/Δt² (u_{n+1} − u_n) − 4/Δt u̇_n − ü_n`` and
``u̇_{n+1} = u̇_n + Δt/2 (ü_n + ü_{n+1})``.

**Mass: lumped.** Each voxel's mass ``ρ_e V_e`` is shared equally by its 8 corners (the
row-sum lumping of the trilinear consistent mass). Why lumped: (1) it is diagonal, so
``A + 4/Δt² M`` is again an :class:`~voxlung.mechanics.ElasticityOperator` whose diagonal
"springs" hold the mass term — the effective operator gets its *own* geometric multigrid
(the hierarchy restricts diagonal springs already; no change to the operator or multigrid
code), instead of being preconditioned by a multigrid of ``A`` alone, which would be poor
once ``4/Δt² M`` dominates; (2) prescribed (moving) Dirichlet DOFs do not couple to the free
ones through ``M``; (3) its frequency error on the Q1 lattice is
``−(kh)²/24`` (consistent: ``+(kh)²/24``), far below the time-stepping error at the step
sizes used. The trapezoidal rule lengthens periods by about ``(ω Δt)²/12``.

**Step size.** Stability never limits Δt; accuracy does. :func:`solve_dynamic` estimates the
fundamental angular frequency ``ω₁`` by a Rayleigh quotient of the static deflection under
uniform acceleration (one solve per lattice direction, the lowest kept) and refuses a step
whose period error ``(ω₁ Δt)²/12`` exceeds ``period_error`` (1 % by default, i.e. about 18
steps per fundamental period).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.mechanics.problem import DiscreteSystem, MechanicsProblem, StaticSolution
from voxlung.mechanics.solvers import LinearSolver, check_tolerances
from voxlung.mechanics.units import UnitSystem

__all__ = ["lumped_mass", "DynamicSolution", "solve_dynamic", "newmark_period_error",
           "fundamental_frequency"]


# ============================================================================ mass
def mass_per_kg(units: UnitSystem) -> float:
    """Kernel mass units in one kilogram (force / acceleration with time in s)."""
    return units.stress_per_pa * 1000.0 * units.length_per_mm


def lumped_mass(density_kg_m3: np.ndarray, spacing_mm, *, units: UnitSystem | None = None
                ) -> np.ndarray:
    """Lumped nodal mass of the voxel lattice: ``m_n = Σ_{e ∋ n} ρ_e V_e / 8``.

    Parameters
    ----------
    density_kg_m3 : ndarray (nz, ny, nx)
        Density per voxel, kg/m³; 0 outside the solid.
    spacing_mm : (hx, hy, hz)
        Voxel size, mm.
    units : UnitSystem, optional
        Return kernel mass units; default kg.

    Returns
    -------
    ndarray (nz+1, ny+1, nx+1)
        Nodal mass (kg, or kernel units).
    """
    rho = np.asarray(density_kg_m3, dtype=np.float64)
    V = float(np.prod(np.asarray(spacing_mm, dtype=np.float64))) * 1e-9  # m³
    me = rho * (V / 8.0)
    out = np.zeros(tuple(n + 1 for n in rho.shape))
    nz, ny, nx = rho.shape
    for a in range(8):
        di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
        out[dk:dk + nz, dj:dj + ny, di:di + nx] += me
    if units is not None:
        out *= mass_per_kg(units)
    return out


def newmark_period_error(omega_dt: float) -> float:
    """Relative period elongation of the average-acceleration rule, ``T_h/T − 1``.

    Exact for the undamped oscillator: ``ω_h Δt = 2 arctan(ω Δt / 2)``; ≈ ``(ωΔt)²/12``.
    """
    return omega_dt / (2.0 * math.atan(omega_dt / 2.0)) - 1.0


# ============================================================================ results
@dataclass(frozen=True, eq=False)
class DynamicSolution:
    """Result of :func:`solve_dynamic` (public units: mm, s, J; LPS components).

    Attributes
    ----------
    times_s : ndarray (n,)
    nodal_displacement : ndarray ``(n, *node_grid.shape, 3)``
        u at the nodes of the cropped lattice at every time, mm, LPS.
    velocity : ndarray ``(*node_grid.shape, 3)``
        u̇ at the last time, mm/s, LPS.
    kinetic_energy_J, strain_energy_J : ndarray (n,)
        ``½ u̇ᵀ M u̇`` (free DOFs) and ``½ uᵀ (K + S) u``, J.
    external_work_J : ndarray (n,)
        Work of the loads since the start (trapezoidal in time), J; with
        ``kinetic + strain − external_work`` constant for the undamped scheme.
    cg_iterations : ndarray of int (steps,)
        CG iterations of every Newmark step (``substeps`` per output interval).
    dt_s : float
        The Newmark step (output interval / substeps).
    omega1_rad_s : float
        Rayleigh estimate of the fundamental angular frequency.
    period_error : float
        The scheme's period elongation of that mode at ``dt_s``.
    grid, node_grid : VoxelGrid
    system : DiscreteSystem
    """

    times_s: np.ndarray
    nodal_displacement: np.ndarray
    velocity: np.ndarray
    kinetic_energy_J: np.ndarray
    strain_energy_J: np.ndarray
    external_work_J: np.ndarray
    cg_iterations: np.ndarray
    dt_s: float
    omega1_rad_s: float
    period_error: float
    grid: VoxelGrid
    node_grid: VoxelGrid
    system: DiscreteSystem = field(repr=False)
    elapsed_s: float = 0.0

    @property
    def total_energy_J(self) -> np.ndarray:
        """Kinetic plus strain energy, J."""
        return self.kinetic_energy_J + self.strain_energy_J

    def displacement(self, i: int) -> np.ndarray:
        """u at voxel centres at time index ``i``, ``grid.shape + (3,)``, mm, LPS."""
        return self.system.voxel_centres(self.nodal_displacement[i])

    def summary(self) -> dict:
        m = np.linalg.norm(self.nodal_displacement, axis=-1)
        return {"steps": int(self.cg_iterations.size), "dt_s": self.dt_s,
                "fundamental_Hz": self.omega1_rad_s / (2 * math.pi),
                "period_error": self.period_error,
                "max_displacement_mm": float(m.max()),
                "cg_iterations_total": int(self.cg_iterations.sum()),
                "elapsed_s": self.elapsed_s}


# ============================================================================ solver
def _effective(op: ElasticityOperator, m3: np.ndarray, c: float) -> ElasticityOperator:
    springs = c * m3 if op.springs is None else op.springs + c * m3
    return ElasticityOperator(op.E, op.spacing, op.nu, fixed=op.fixed, springs=springs,
                              integration=op.integration, spring_blocks=op.spring_blocks)


def fundamental_frequency(system: DiscreteSystem, m3: np.ndarray, *, method: str = "gmg",
                          solver: LinearSolver | None = None) -> float:
    """Rayleigh estimate of the lowest angular frequency ω₁ (rad/s) of ``M ü + A u = 0``.

    For each lattice direction d the static deflection ``y`` under the inertial load
    ``M e_d`` gives ``ω² ≈ yᵀ A y / yᵀ M y = yᵀ M e_d / yᵀ M y`` (an upper bound of the
    lowest mode it excites, within a few per cent for the fundamental); the lowest over the
    three directions is returned. ``m3`` is the nodal mass per DOF (kernel units).
    """
    op = system.operator
    solver = solver or LinearSolver(op, method)
    free = op.free.astype(np.float64)
    best = math.inf
    for d in range(3):
        load = np.zeros(op.shape)
        load[..., d] = m3[..., d]
        load *= free
        if not np.any(load):
            continue
        y, _ = solver.solve(load, rtol=1e-8, maxiter=1000)
        yMy = float(np.vdot(y, m3 * y))
        if yMy > 0:
            best = min(best, math.sqrt(max(float(np.vdot(y, load)), 0.0) / yMy))
    return best


def _times(times_s):
    try:
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("times_s must be a 1-D array of times in s") from None
    if t.size < 2 or not np.all(np.isfinite(t)):
        raise InputError("times_s needs at least two finite times (s)")
    d = np.diff(t)
    if np.any(d <= 0):
        raise InputError(f"times_s must increase: the time step dt must be > 0 s (got a step "
                         f"of {d.min():g} s)")
    dt = float(d.mean())
    if np.abs(d - dt).max() > 1e-9 * max(dt, 1e-300) + 1e-12 * abs(t).max():
        raise InputError("times_s must be uniformly spaced (one dt: the effective operator "
                         "and its multigrid are built once per dt)")
    return t, dt


def solve_dynamic(problem: MechanicsProblem, times_s, load_fn: Callable | None = None, *,
                  u0=None, v0=None, density=None, rtol: float = 1e-10, maxiter: int = 500,
                  method: str = "gmg", period_error: float | None = 0.01,
                  substeps: int | str = 1, system: DiscreteSystem | None = None,
                  progress: Callable[[int, int], None] | None = None) -> DynamicSolution:
    """Integrate ``M ü + (K + S) u = s(t) f`` in time with implicit Newmark (β = ¼, γ = ½).

    Parameters
    ----------
    problem : MechanicsProblem
        The linear problem (lattice, E, ν, constraints, springs, loads). Its loads
        (pressures, body force, nodal forces, prescribed displacements) at full value are
        the load pattern ``f``.
    times_s : array_like (n,)
        Uniformly spaced, increasing output/step times, s; ``dt = times_s[1] − times_s[0]``.
    load_fn : callable ``t -> float``, optional
        Load factor ``s(t)`` (dimensionless); default 1 (a suddenly applied constant load).
    u0 : StaticSolution or ndarray, optional
        Initial displacement, mm (LPS, nodal on the cropped or the input node lattice, as
        :meth:`DiscreteSystem.x0_from`); default 0.
    v0 : ndarray, optional
        Initial velocity, mm/s, same shapes as ``u0``; default 0.
    density : float or ndarray ``grid.shape``, optional
        kg/m³; default ``problem.density``. Must be > 0 in the mask.
    rtol, maxiter : CG tolerance and iteration limit per step.
    method : str
        Preconditioner of the effective operator (default: its own geometric multigrid).
    period_error : float or None
        Largest accepted period elongation ``(ω₁Δt)²/12`` of the fundamental mode (ω₁ by a
        Rayleigh estimate); ``None`` skips the check (and the estimate).
    substeps : int or "auto"
        Newmark steps per output interval (``Δt = (times_s[1] − times_s[0]) / substeps``);
        ``"auto"``: the fewest that meet ``period_error`` (a breathing scene's 0.1 s outputs
        with a fundamental period of a fraction of a second).
    progress : callable ``(j, n) -> None``, optional
        Called after Newmark step ``j`` of ``n`` (1-based).

    Returns
    -------
    DynamicSolution

    Raises
    ------
    InputError
        dt ≤ 0, non-uniform times, no or non-positive density, dt too large for
        ``period_error``, bad initial state.
    """
    t_start = time.perf_counter()
    t, dt_out = _times(times_s)
    check_tolerances(rtol, maxiter)
    rho = _density(problem, density)
    if period_error is not None and not (0.0 < float(period_error) < 1.0):
        raise InputError(f"period_error must be in (0, 1) or None, got {period_error!r}")
    sys_ = problem.discretise() if system is None else system
    op, units = sys_.operator, sys_.units
    vs = tuple(slice(a, b) for a, b in zip(sys_.offset, sys_.stop, strict=True))
    m = lumped_mass(np.where(sys_.mask, rho[vs], 0.0), problem.grid.spacing, units=units)
    m3 = np.repeat(m[..., None], 3, axis=-1)
    free = op.free.astype(np.float64)
    _check_substeps(substeps, period_error)
    dt, substeps, omega1, perr = _time_step(sys_, m3, dt_out, substeps, period_error, method)
    c = 4.0 / dt ** 2
    solver = LinearSolver(_effective(op, m3, c), method)
    s = (lambda _t: 1.0) if load_fn is None else load_fn

    def load_factor(tt):
        val = float(s(tt))
        if not math.isfinite(val):
            raise InputError(f"load_fn({tt:g}) = {val!r} is not finite")
        return val

    x = np.zeros(op.shape) if u0 is None else sys_.x0_from(u0) * free
    v = np.zeros(op.shape) if v0 is None else _velocity(sys_, v0) * free
    U, v, ek, es, wext, its = _newmark(sys_, solver, m3 * free, t, dt, substeps, x, v,
                                       load_factor, rtol=rtol, maxiter=maxiter,
                                       progress=progress)
    grid = sys_.grid
    U_world = grid.vector_to_world(units.displacement_to_mm(U * op.active[..., None]))
    v_world = grid.vector_to_world(units.displacement_to_mm(v))
    return DynamicSolution(t, U_world, v_world, ek, es, wext, its, dt, omega1, perr, grid,
                           sys_.node_grid, sys_, time.perf_counter() - t_start)


def _density(problem: MechanicsProblem, density) -> np.ndarray:
    """The density field (kg/m³, ``grid.shape``) of the inertia: ``density`` or the
    problem's, finite and > 0 in the mask (InputError otherwise)."""
    rho = problem.density if density is None else density
    if rho is None:
        raise InputError("inertia needs a density (kg/m³): set density= on the problem or "
                         "pass density= to solve_dynamic")
    rho = np.broadcast_to(np.asarray(rho, dtype=np.float64), problem.grid.shape)
    rm = rho[problem.mask]
    if not np.all(np.isfinite(rm)) or np.any(rm <= 0):
        raise InputError(f"density must be finite and > 0 kg/m³ inside the mask for inertia "
                         f"(min {np.nanmin(rm):g}): a massless voxel has no dynamics")
    return rho


def _check_substeps(substeps, period_error) -> None:
    if isinstance(substeps, str):
        if substeps != "auto" or period_error is None:
            raise InputError(f"substeps must be an integer >= 1 or 'auto' (with a "
                             f"period_error), got {substeps!r}")
    elif isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) \
            or substeps < 1:
        raise InputError(f"substeps must be an integer >= 1 or 'auto', got {substeps!r}")


def _time_step(sys_: DiscreteSystem, m3, dt_out: float, substeps, period_error, method):
    """``(dt, substeps, ω₁, period error)`` of the Newmark steps within output intervals of
    ``dt_out``: ``substeps`` ("auto": the fewest that meet ``period_error``), checked against
    ``period_error`` with the Rayleigh ω₁ (NaN for both without a check)."""
    if period_error is None:
        return dt_out / substeps, substeps, math.nan, math.nan
    omega1 = fundamental_frequency(sys_, m3, method=method)
    if substeps == "auto":
        substeps = max(1, math.ceil(dt_out / _dt_for(period_error, omega1) - 1e-9))
    dt = dt_out / substeps
    perr = newmark_period_error(omega1 * dt)
    if perr > period_error:
        dt_max = _dt_for(period_error, omega1)
        raise InputError(
            f"dt = {dt:g} s is too large for the fundamental mode (Rayleigh estimate "
            f"f₁ = {omega1 / (2 * math.pi):.4g} Hz, period {2 * math.pi / omega1:.4g} s, "
            f"{2 * math.pi / omega1 / dt:.1f} steps per period): the average-acceleration "
            f"scheme is stable for any dt but lengthens that period by {perr:.2%} > "
            f"{period_error:.2%}. Use dt <= {dt_max:.4g} s (or substeps='auto'), or raise "
            "period_error")
    return dt, substeps, omega1, perr


def _newmark(sys_: DiscreteSystem, solver: LinearSolver, mf, t, dt, substeps, x, v,
             load_factor, *, rtol, maxiter, progress=None):
    """Average-acceleration Newmark steps from ``(x, v)`` (free DOFs, kernel units) at
    ``t[0]``, ``substeps`` per output interval, each a CG solve of ``(A + 4/Δt² M) x = …``
    with ``solver``. Returns ``(U, v, kinetic J, strain J, external work J, CG iterations)``
    at the output times (``U`` nodal, kernel units, prescribed part included)."""
    op, units = sys_.operator, sys_.units
    c = 4.0 / dt ** 2
    b = sys_.rhs
    uD = np.zeros(op.shape) if sys_.prescribed is None else sys_.prescribed
    free = op.free.astype(np.float64)
    s0 = load_factor(t[0])
    Ax = np.empty(op.shape)
    op.apply_masked(x, Ax)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_m = np.where(mf > 0, 1.0 / mf, 0.0)
    a = (s0 * b - Ax) * inv_m
    n = t.size
    U = np.empty((n,) + op.shape)
    ek, es, wext = np.zeros(n), np.zeros(n), np.zeros(n)
    e_to_J = 1.0 / (units.force(1.0) * units.length(1000.0))  # kernel energy → J
    f_full = sys_.load * free  # external forces on the free DOFs (for the work)

    def record(i, x, v, sv):
        u = x + sv * uD
        U[i] = u
        ek[i] = 0.5 * float(np.vdot(v, mf * v)) * e_to_J
        es[i] = op.energy(u) * e_to_J

    record(0, x, v, s0)
    rhs = np.empty(op.shape)
    s_prev = s0
    its = np.zeros((n - 1) * substeps, dtype=np.int64)
    w = 0.0
    for j in range(1, (n - 1) * substeps + 1):
        tj = t[0] + j * dt if j % substeps else t[j // substeps]
        si = load_factor(tj)
        rhs[...] = si * b + mf * (c * x + (4.0 / dt) * v + a)
        guess = x + dt * v + 0.25 * dt ** 2 * a
        x_new, info = solver.solve(rhs, x0=guess, rtol=rtol, maxiter=maxiter)
        its[j - 1] = info.iterations
        a_new = (c * (x_new - x) - (4.0 / dt) * v - a) * (mf > 0)
        v_new = v + 0.5 * dt * (a + a_new)
        w += 0.5 * (s_prev + si) * float(np.vdot(f_full, x_new - x)) * e_to_J
        x, v, a, s_prev = x_new, v_new, a_new, si
        if progress is not None:
            progress(j, (n - 1) * substeps)
        if j % substeps == 0:
            wext[j // substeps] = w
            record(j // substeps, x, v, si)
    return U, v, ek, es, wext, its


def _dt_for(period_error: float, omega1: float) -> float:
    lo, hi = 0.0, 2.0
    for _ in range(60):  # bisection on ω Δt of newmark_period_error
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if newmark_period_error(mid) <= period_error else (lo, mid)
    return lo / omega1


def _velocity(sys_: DiscreteSystem, v0) -> np.ndarray:
    if isinstance(v0, StaticSolution):
        raise InputError("v0 is a velocity field (mm/s), not a StaticSolution")
    vv = np.asarray(v0, dtype=np.float64)
    full = tuple(n + 1 for n in sys_.grid.shape) + (3,)
    if vv.shape == full:
        vv = vv[tuple(slice(a, b + 1) for a, b in zip(sys_.offset, sys_.stop, strict=True))]
    if vv.shape != sys_.operator.shape or not np.all(np.isfinite(vv)):
        raise InputError(f"v0 must be a finite nodal velocity (mm/s, LPS) of shape "
                         f"{sys_.operator.shape} or {full}")
    return sys_.units.length(sys_.grid.vector_to_lattice(vv))
