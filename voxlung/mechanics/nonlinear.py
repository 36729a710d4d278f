"""Geometric nonlinearity: total-Lagrangian St Venant–Kirchhoff on the voxel lattice.

The same declaration as the linear solve (:class:`~voxlung.mechanics.MechanicsProblem`:
lattice, E, ν, Dirichlet conditions, pressure, body force, chest-wall springs) is solved with
large-deformation kinematics (DESIGN §3): Green–Lagrange strain ``E = ½(FᵀF − I)``, second
Piola–Kirchhoff stress ``S = λ tr(E) I + 2μ E`` (St Venant–Kirchhoff), equilibrium in the
reference configuration

    R(u) = f_int(u) + S_springs u − t f_ext = 0     on the free DOFs,

for the load factor ``t`` stepped from 0 to 1. Every load of the problem is scaled by
``t``: prescribed displacements, pressures, body force and nodal forces.

**Loads.** By default every load is a dead load: pressure tractions act on the
*reference* faces with the reference normal and area (``−p N dA₀``), the body force per
reference volume. ``pressure="follower"`` makes the pressures follow the deforming faces
(``−p n da``, :class:`FollowerPressure`, with its load stiffness in the tangent); the
difference is of the order of the strain times the load (a hydrostatic test has both
closed forms). Body forces stay dead. In a sequence (:func:`solve_nonlinear_sequence`)
one load pattern may follow (the breathing cycle's pleural pressure does).

**Integration (locking).** The shear energy ``μ E:E`` is integrated at the 2×2×2 Gauss
points, the volumetric energy ``½ λ (tr E)²`` at the voxel centre only (selective-reduced
integration). In the small-strain limit this is exactly the linear SRI element of
:mod:`voxlung.mechanics.element`, which does not lock as ν → 0.5 (full 2×2×2 integration of
the λ term locks the hex8 for ν ≳ 0.45); the shear part stays fully integrated, so no
hourglass modes appear. ``integration="full"`` follows the problem's choice.

**Solver.** Newton–Raphson with a backtracking (Armijo) line search on ``‖R‖``, each linear
solve by CG on the exact tangent ``K_T(u)``, preconditioned by the *linear-elastic*
multigrid of the problem (built once: the tangent at moderate strain is spectrally close to
the small-strain stiffness). The inner tolerance follows the Newton residual
(``η_k = min(10⁻², max(0.1 ‖R_k‖/‖R_ref‖, 10⁻⁸))``), which keeps the convergence
quadratic down to the round-off level. Load stepping is adaptive: a step that fails (too
many Newton iterations, a stalled line search, an indefinite tangent, a NaN) is cut in half
and retried from the last converged state; a run whose step would fall below ``min_step``
stops with :class:`~voxlung.errors.NonlinearConvergenceError`, which carries the last
converged state. :func:`solve_nonlinear_sequence` follows a sequence of load combinations
(a breathing cycle's output times), each from the previous equilibrium.

**Limits of the material.** St Venant–Kirchhoff softens in compression: the uniaxial
nominal stress has its extreme ``−E/(3√3)`` at the stretch ``1/√3``, and a strong lateral
contraction makes the tangent indefinite (measured: a uniaxial stretch of 1.5 at ν = 0.49,
lateral stretch 0.62, stops near load factor 0.99; 1.3 converges). Such runs stop with the
named error, never a wrong answer. Lung strains of a breath (≲ 20 %) are far from this.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels import svk as _k
from voxlung.lattice import corner_mean
from voxlung.mechanics.element import GAUSS, lame, node_offsets, shape_gradients
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.mechanics.problem import DiscreteSystem, MechanicsProblem, StaticSolution
from voxlung.mechanics.solvers import SolveInfo, check_tolerances, pcg
from voxlung.threads import run_kernel

__all__ = ["SVKOperator", "FollowerPressure", "NewtonStep", "NonlinearSolution", "solve_nonlinear",
           "integration_rule", "NonlinearConvergenceError", "svk_uniaxial",
           "NonlinearSequence", "solve_nonlinear_sequence", "time_limit"]


# ============================================================================ closed form
def svk_uniaxial(stretch, E, nu):
    """Homogeneous uniaxial St Venant–Kirchhoff response, lateral faces traction-free.

    With ``F = diag(λ₁, λ₂, λ₂)`` and ``S₂₂ = 0``: ``E₂₂ = −ν E₁₁``, ``S₁₁ = E E₁₁`` with
    ``E₁₁ = (λ₁² − 1)/2``, so ``λ₂ = √(1 − 2ν E₁₁)`` and the nominal (first Piola–Kirchhoff)
    stress ``P₁₁ = λ₁ E E₁₁`` (units of ``E``). In compression ``P₁₁`` has its extreme
    ``−E/(3√3)`` at ``λ₁ = 1/√3``: a larger dead load has no equilibrium.

    Returns
    -------
    lateral_stretch, P11 : float
    """
    E11 = 0.5 * (stretch ** 2 - 1.0)
    return math.sqrt(1.0 - 2.0 * nu * E11), stretch * E * E11


# ============================================================================ the operator
def integration_rule(spacing, integration: str = "sri"):
    """Points and weights of the SVK element: ``(G, wmu, wlam)``.

    ``G`` (9, 8, 3): shape-function gradients at the 8 Gauss points (±1/√3) and the centre;
    ``wmu`` / ``wlam`` (9,): the volume weights of the shear and the volumetric energy at
    each point. ``"sri"``: shear on the Gauss points, volumetric on the centre;
    ``"full"``: both on the Gauss points.
    """
    if integration not in ("sri", "full"):
        raise InputError(f"integration must be 'sri' or 'full', got {integration!r}")
    h = np.asarray(spacing, dtype=np.float64).reshape(3)
    vol = float(np.prod(h))
    pts = [(2.0 * p - 1.0) * GAUSS for p in node_offsets()] + [np.zeros(3)]
    G = np.ascontiguousarray(np.stack([shape_gradients(np.asarray(x, float), h) for x in pts]))
    wmu = np.array([vol / 8.0] * 8 + [0.0])
    wlam = np.array([0.0] * 8 + [vol]) if integration == "sri" else wmu.copy()
    return G, wmu, wlam


class SVKOperator:
    """SVK internal force, tangent product and energy on a lattice (kernel units, lattice
    frame), with the constraints and springs of an :class:`ElasticityOperator`.

    Parameters
    ----------
    linear : ElasticityOperator
        The small-strain operator of the same problem (E, spacing, ν, free DOFs, springs).
    engine : {"numba", "numpy"}
        The kernels or their NumPy twins (tests compare them).
    """

    def __init__(self, linear: ElasticityOperator, *, engine: str = "numba"):
        if engine not in ("numba", "numpy"):
            raise InputError(f"engine must be 'numba' or 'numpy', got {engine!r}")
        self.linear = linear
        self.E = linear.E
        self.free = linear.free
        self.springs = linear.springs
        #: the chest-wall springs, diagonal and 3 × 3 blocks (``S u``, linear in u): the
        #: normal springs of ``support_mode="normal"`` are blocks, not ``springs``
        self.has_springs = linear.has_springs
        self.shape = linear.shape
        self.engine = engine
        lam1, mu1 = lame(1.0, linear.nu)
        self.lam1, self.mu1 = float(lam1), float(mu1)
        self.G, self.wmu, self.wlam = integration_rule(linear.spacing, linear.integration)

    def _run(self, kernel, *args):
        return run_kernel(kernel, self.shape[0] * self.shape[1] * self.shape[2] * 3, *args)

    def force(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Unconstrained ``f_int(u) + S u`` on the nodes (kernel force)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        args = (self.E, self.lam1, self.mu1, self.G, self.wmu, self.wlam)
        if self.engine == "numpy":
            f = _k.svk_force_ref(u, *args)
            if out is None:
                out = f
            else:
                out[...] = f
        else:
            if out is None:
                out = np.empty(self.shape)
            self._run(_k.svk_force, u, *args, out)
        if self.has_springs:
            out += self.linear.spring_force(u)
        return out

    def tangent(self, u: np.ndarray, du: np.ndarray, out: np.ndarray | None = None
                ) -> np.ndarray:
        """Unconstrained ``(K_T(u) + S) du`` (kernel force)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        du = np.ascontiguousarray(du, dtype=np.float64).reshape(self.shape)
        args = (self.E, self.lam1, self.mu1, self.G, self.wmu, self.wlam)
        if self.engine == "numpy":
            f = _k.svk_tangent_ref(u, du, *args)
            if out is None:
                out = f
            else:
                out[...] = f
        else:
            if out is None:
                out = np.empty(self.shape)
            self._run(_k.svk_tangent, u, du, *args, out)
        if self.has_springs:
            out += self.linear.spring_force(du)
        return out

    def energy(self, u: np.ndarray) -> float:
        """Strain energy (SVK) plus spring energy at ``u`` (kernel energy)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        args = (self.E, self.lam1, self.mu1, self.G, self.wmu, self.wlam)
        if self.engine == "numpy":
            w = _k.svk_energy_ref(u, *args)
        else:
            w = float(self._run(_k.svk_energy, u, *args))
        if self.has_springs:
            w += 0.5 * float(np.vdot(u, self.linear.spring_force(u)))
        return w


# ============================================================================ follower pressure
class FollowerPressure:
    """The problem's pressures as follower loads: traction ``−p n da`` on the *current*
    faces (kernel units, lattice frame; NumPy — faces are a surface, O(N^⅔)).

    Each loaded voxel face is a bilinear quad with corners ``x_a = X_a + u_a``; with ξ₁, ξ₂
    along its two tangent axes (ordered so that ``e_t1 × e_t2 = e_n``) the nodal forces are
    ``f_a = −p s ∫ N_a (x,₁ × x,₂) dξ`` (2×2 Gauss, exact), ``s`` = ±1 the face's side;
    at ``u = 0`` they equal the dead load of :mod:`voxlung.mechanics.loads`. The load
    stiffness ``∂f/∂u`` is symmetric for a uniform pressure on a closed surface (the
    pleura, or a box closed by symmetry rollers), which CG needs.
    """

    def __init__(self, system: DiscreteSystem):
        problem, units = system.problem, system.units
        vs = tuple(slice(a, b) for a, b in zip(system.offset, system.stop, strict=True))
        h = np.asarray(system.operator.spacing, dtype=np.float64)
        self.node_shape = system.operator.node_shape
        nodes, pres, sides = [], [], []
        for q in problem._pressures():
            pk = units.stress(q.value[vs] if np.ndim(q.value) else q.value)
            for (comp, side), face in q.on.select(system.mask, vs).items():
                idx = np.argwhere(face)  # (k, j, i)
                if not idx.size:
                    continue
                t1, t2 = (comp + 1) % 3, (comp + 2) % 3  # lattice components
                corners = []
                for a2 in (0, 1):
                    for a1 in (0, 1):
                        off = np.zeros(3, dtype=np.int64)  # in (x, y, z) components
                        off[comp] = 1 if side > 0 else 0
                        off[t1], off[t2] = a1, a2
                        kji = idx + off[[2, 1, 0]]
                        corners.append(np.ravel_multi_index(kji.T, self.node_shape))
                nodes.append(np.stack(corners, axis=1))  # (nf, 4): (0,0) (1,0) (0,1) (1,1)
                p = pk[face] if np.ndim(pk) else np.full(idx.shape[0], float(pk))
                pres.append(p)
                sides.append(np.full(idx.shape[0], float(side)))
        self.nodes = np.concatenate(nodes) if nodes else np.zeros((0, 4), np.int64)
        self.p_side = (np.concatenate(pres) * np.concatenate(sides)) if nodes else np.zeros(0)
        k, j, i = np.unravel_index(np.arange(int(np.prod(self.node_shape))), self.node_shape)
        self.X = np.stack([i * h[0], j * h[1], k * h[2]], axis=-1)  # lattice coordinates
        g = 1.0 / math.sqrt(3.0)
        s1 = np.array([-1.0, 1.0, -1.0, 1.0])
        s2 = np.array([-1.0, -1.0, 1.0, 1.0])
        # corner order (t1 fastest; t1 = n + 1, t2 = n + 2 cyclic): x,₁ × x,₂ = +e_n at u = 0
        self._N, self._d1, self._d2 = [], [], []
        for x2 in (-g, g):
            for x1 in (-g, g):
                self._N.append(0.25 * (1 + s1 * x1) * (1 + s2 * x2))
                self._d1.append(0.25 * s1 * (1 + s2 * x2))
                self._d2.append(0.25 * (1 + s1 * x1) * s2)

    @property
    def empty(self) -> bool:
        return self.nodes.shape[0] == 0

    def _corners(self, u):
        x = self.X + u.reshape(-1, 3)
        return x[self.nodes]  # (nf, 4, 3)

    def _scatter(self, fe):
        out = np.zeros((int(np.prod(self.node_shape)), 3))
        np.add.at(out, self.nodes.ravel(), fe.reshape(-1, 3))
        return out.reshape(self.node_shape + (3,))

    def force(self, u) -> np.ndarray:
        """Nodal forces of the pressures on the deformed faces (unit load factor)."""
        xc = self._corners(u)
        fe = np.zeros(xc.shape)
        for N, d1, d2 in zip(self._N, self._d1, self._d2, strict=True):
            a = np.cross(np.einsum("a,fac->fc", d1, xc), np.einsum("a,fac->fc", d2, xc))
            fe -= (self.p_side[:, None] * a)[:, None, :] * N[None, :, None]
        return self._scatter(fe)

    def volume(self, u) -> float:
        """Volume enclosed by the loaded faces deformed by ``u``, ``⅓ ∮ x·n da`` (kernel
        length³; exact for the bilinear faces with 2×2 Gauss): the lung volume when the faces
        are the whole pleura (a closed surface). ``volume(u) − volume(0)`` is ΔV."""
        xc = self._corners(u)
        side = np.sign(self.p_side)
        if np.any(side == 0):
            raise InputError("volume() needs a nonzero pressure on every face (its side)")
        v = 0.0
        for N, d1, d2 in zip(self._N, self._d1, self._d2, strict=True):
            a = np.cross(np.einsum("a,fac->fc", d1, xc), np.einsum("a,fac->fc", d2, xc))
            x = np.einsum("a,fac->fc", N, xc)
            v += float(np.sum(side * np.einsum("fc,fc->f", x, a)))
        return v / 3.0

    def tangent(self, u, du) -> np.ndarray:
        """``(∂f/∂u) du`` at ``u`` (unit load factor)."""
        xc, dxc = self._corners(u), du.reshape(-1, 3)[self.nodes]
        fe = np.zeros(xc.shape)
        for N, d1, d2 in zip(self._N, self._d1, self._d2, strict=True):
            x1, x2 = np.einsum("a,fac->fc", d1, xc), np.einsum("a,fac->fc", d2, xc)
            dx1, dx2 = np.einsum("a,fac->fc", d1, dxc), np.einsum("a,fac->fc", d2, dxc)
            da = np.cross(dx1, x2) + np.cross(x1, dx2)
            fe -= (self.p_side[:, None] * da)[:, None, :] * N[None, :, None]
        return self._scatter(fe)


# ============================================================================ results
@dataclass(frozen=True)
class NewtonStep:
    """One load step (converged or not).

    Attributes
    ----------
    load_factor : float
        The load factor ``t`` this step aimed at.
    increment : float
        ``Δt`` of the step.
    residuals : list of float
        ``‖R_k‖ / ‖R_ref‖`` before each Newton iteration (index 0 = the step's start), with
        ``‖R_ref‖ = max(‖R_0‖, t ‖f_ext‖)``.
    cg_iterations : list of int
        CG iterations of each Newton iteration.
    line_search : list of float
        Accepted step length α of each Newton iteration.
    converged : bool
    reason : str
        Why a step failed ("" when it converged).
    elapsed_s : float
        Wall-clock seconds of the attempt (set by the load stepping; 0 when not timed).
    """

    load_factor: float
    increment: float
    residuals: list = field(default_factory=list)
    cg_iterations: list = field(default_factory=list)
    line_search: list = field(default_factory=list)
    converged: bool = False
    reason: str = ""
    elapsed_s: float = 0.0

    @property
    def newton_iterations(self) -> int:
        return len(self.cg_iterations)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self) | {"newton_iterations": self.newton_iterations}


@dataclass(frozen=True, eq=False)
class NonlinearSolution(StaticSolution):
    """A :class:`~voxlung.mechanics.StaticSolution` of the SVK problem (mm, N, LPS), with
    the load-stepping record. ``reactions`` are the nonlinear ones
    (``f_int(u) + S u − t f`` on the constrained DOFs).

    Attributes
    ----------
    load_factor : float
        The load factor reached (1.0 for a complete solve; less in the ``last_converged`` of
        a :class:`~voxlung.errors.NonlinearConvergenceError`).
    steps : tuple of NewtonStep
        Converged steps, in order.
    attempts : tuple of NewtonStep
        Every attempted step, the failed (cut-back) ones included.
    """

    load_factor: float = 1.0
    steps: tuple = ()
    attempts: tuple = ()
    elapsed_s: float = 0.0

    @property
    def newton_iterations(self) -> int:
        """Newton iterations of all attempts (failed ones included)."""
        return sum(s.newton_iterations for s in self.attempts)

    @property
    def cg_iterations(self) -> int:
        """CG iterations of all attempts."""
        return sum(sum(s.cg_iterations) for s in self.attempts)

    @property
    def cut_backs(self) -> int:
        """Failed (cut-back) attempts."""
        return sum(not s.converged for s in self.attempts)

    def summary(self) -> dict:
        m = self.magnitude()[self.problem.mask]
        return {"max_displacement_mm": float(m.max()) if m.size else 0.0,
                "load_factor": self.load_factor, "load_steps": len(self.steps),
                "cut_backs": self.cut_backs, "newton_iterations": self.newton_iterations,
                "cg_iterations": self.cg_iterations, "elapsed_s": self.elapsed_s,
                "reaction_total_N": self.reaction_total.tolist()}


# ============================================================================ the solver
#: A relative residual this small counts as converged when the line search finds no
#: decrease (round-off of the internal force: a tighter rtol cannot be reached).
_ROUND_OFF = 1e-13

class NewtonSolver:
    """Newton with line search at one load factor (private: :func:`solve_nonlinear`)."""

    def __init__(self, system: DiscreteSystem, svk: SVKOperator, M, *, rtol, max_newton,
                 cg_maxiter, follower: FollowerPressure | None = None):
        self.system, self.svk, self.M = system, svk, M
        op = system.operator
        self.free = op.free.astype(np.float64)
        f_ext = system.load * self.free
        self.follower = follower
        if follower is not None:  # the dead part is what is not pressure
            f_ext = f_ext - follower.force(np.zeros(op.shape)) * self.free
        uD = (np.zeros(op.shape) if system.prescribed is None
              else np.asarray(system.prescribed, dtype=np.float64))
        self.rtol, self.max_newton, self.cg_maxiter = rtol, max_newton, cg_maxiter
        self.fol_norm = 0.0 if follower is None else float(np.linalg.norm(
            follower.force(np.zeros(op.shape)) * self.free))
        self._f = np.empty(op.shape)
        #: an optional displacement-dependent force along the path (the pore pressure of
        #: :mod:`voxlung.mechanics.poro`): ``.force(u, t)``, ``.tangent(u, du, t)`` (its
        #: symmetric derivative) and ``.norm(t)``; the residual is ``… − extra.force(u, t)``
        self.extra = None
        self.segment(np.zeros(op.shape), f_ext, np.zeros(op.shape), uD)

    def segment(self, f_a, f_b, uD_a, uD_b, c_a=0.0, c_b=1.0) -> None:
        """Follow the load path ``f(t) = f_a + t (f_b − f_a)``, ``u_D(t)`` and the follower
        pressure's factor ``c(t)`` alike, t ∈ [0, 1] (free-DOF forces and prescribed values,
        kernel units)."""
        self.c_a, self.dc = float(c_a), float(c_b) - float(c_a)
        self.f_a, self.df = f_a, f_b - f_a
        self.uD_a, self.duD = uD_a, uD_b - uD_a
        self.fa_norm = float(np.linalg.norm(f_a))
        self.f_norm = float(np.linalg.norm(f_b))

    def displacement(self, x, t):
        """Full nodal displacement at path parameter ``t`` (free part ``x``)."""
        return x + self.uD_a + t * self.duD

    def residual(self, x, t):
        u = self.displacement(x, t)
        R = self.svk.force(u, self._f) - self.f_a - t * self.df
        if self.follower is not None:
            R -= (self.c_a + t * self.dc) * self.follower.force(u)
        if self.extra is not None:
            R -= self.extra.force(u, t)
        R *= self.free
        return R, float(np.linalg.norm(R))

    def solve(self, x0, t, dt) -> tuple[np.ndarray, NewtonStep]:
        x = x0.copy()
        R, r = self.residual(x, t)
        c = self.c_a + t * self.dc
        ref = max(r, (1.0 - t) * self.fa_norm + t * self.f_norm, abs(c) * self.fol_norm,
                  0.0 if self.extra is None else self.extra.norm(t), 1e-300)
        res, cgits, alphas = [r / ref], [], []

        def fail(why):
            return x0, NewtonStep(t, dt, res, cgits, alphas, False, why)

        if not math.isfinite(r):
            return fail("the residual is not finite")
        svk, free = self.svk, self.free
        for _ in range(self.max_newton):
            if r <= self.rtol * ref:
                return x, NewtonStep(t, dt, res, cgits, alphas, True, "")
            u = self.displacement(x, t)

            def apply_A(v, out, u=u, c=c, fol=self.follower, ext=self.extra):
                svk.tangent(u, v, out)
                if fol is not None:
                    out -= c * fol.tangent(u, v)
                if ext is not None:
                    out -= ext.tangent(u, v, t)
                out *= free
                return out

            eta = min(1e-2, max(0.1 * r / ref, 1e-8))
            try:
                du, info = pcg(apply_A, -R, self.M.apply, rtol=eta, maxiter=self.cg_maxiter,
                               info=SolveInfo("newton-cg"), raise_on_failure=False)
            except (FloatingPointError, ValueError) as exc:  # pragma: no cover - defensive
                return fail(f"the linear solve failed: {exc}")
            cgits.append(info.iterations)
            if not info.converged:
                last = info.residuals[-1] if info.residuals else math.nan
                if not (last < 0.5):
                    return fail(f"CG on the tangent failed (relative residual {last:.2e} after "
                                f"{info.iterations} iterations: an indefinite or singular "
                                "tangent — a limit point or buckling)")
            du *= free
            alpha = 1.0
            while True:
                xt = x + alpha * du
                Rt, rt = self.residual(xt, t)
                if math.isfinite(rt) and rt <= (1.0 - 1e-4 * alpha) * r:
                    break
                alpha *= 0.5
                if alpha < 1.0 / 64:
                    if r <= _ROUND_OFF * ref:  # nothing left to decrease: round-off level
                        return x, NewtonStep(t, dt, res, cgits, alphas, True, "")
                    alphas.append(alpha)
                    return fail("the line search stalled (no decrease of the residual)")
            alphas.append(alpha)
            x, R, r = xt, Rt, rt
            res.append(r / ref)
        if r <= self.rtol * ref:
            return x, NewtonStep(t, dt, res, cgits, alphas, True, "")
        return fail(f"no convergence in max_newton={self.max_newton} iterations "
                    f"(relative residual {r / ref:.2e} > rtol {self.rtol:.1e})")


def _check_options(load_steps, max_newton, min_step, max_steps):
    if isinstance(load_steps, str):
        if load_steps != "auto":
            raise InputError(f"load_steps must be 'auto' or an integer >= 1, got {load_steps!r}")
    elif isinstance(load_steps, bool) or not isinstance(load_steps, (int, np.integer)) \
            or load_steps < 1:
        raise InputError(f"load_steps must be 'auto' or an integer >= 1, got {load_steps!r}")
    for name, v in (("max_newton", max_newton), ("max_steps", max_steps)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be an integer >= 1, got {v!r}")
    if not (isinstance(min_step, (int, float)) and 0.0 < min_step <= 1.0):
        raise InputError(f"min_step must be a load-factor increment in (0, 1], got {min_step!r}")


def solve_nonlinear(problem: MechanicsProblem, *, load_steps: int | str = "auto",
                    rtol: float = 1e-10, max_newton: int = 12, min_step: float = 1.0 / 256,
                    max_steps: int = 200, method: str = "gmg", cg_maxiter: int = 500,
                    progress: bool | Callable = False, engine: str = "numba",
                    pressure: str = "dead", system: DiscreteSystem | None = None
                    ) -> NonlinearSolution:
    """Solve ``problem`` with total-Lagrangian St Venant–Kirchhoff kinematics.

    Parameters
    ----------
    problem : MechanicsProblem
        The declaration (public units: mm, Pa, N). Every load (pressure — a dead load on
        the reference faces —, body force, nodal forces, prescribed displacements) is
        applied in full at load factor 1.
    load_steps : "auto" or int
        ``"auto"``: start with the full load and adapt — halve a step that fails, double the
        next one after a step that took ≤ 4 Newton iterations. An integer ``n``: ``n`` equal
        steps (a failing one is still cut back).
    rtol : float
        Newton tolerance ``‖R‖ ≤ rtol · max(‖R_0‖, t ‖f_ext‖)`` per step, in (0, 1).
    max_newton : int
        Newton iterations per attempt before the step is cut back.
    min_step : float
        Smallest load-factor increment; a step that must be cut below it stops the run.
    max_steps : int
        Attempts in all (converged and failed) before the run stops.
    method : str
        Preconditioner of the tangent CG, built once on the linear operator ("gmg").
    cg_maxiter : int
        CG iterations per Newton iteration.
    progress : bool or callable
        ``True``: a tqdm bar of the load factor; a callable gets ``(t, NewtonStep)``.
    engine : {"numba", "numpy"}
        Kernels or their NumPy twins.
    pressure : {"dead", "follower"}
        ``"dead"``: pressures act on the reference faces (default). ``"follower"``: on the
        deformed faces, ``−p n da`` (:class:`FollowerPressure`; its load stiffness is
        symmetric — as CG needs — for a uniform pressure on a closed surface such as the
        pleura, or one closed by symmetry rollers).
    system : DiscreteSystem, optional
        ``problem.discretise()`` when already at hand.

    Returns
    -------
    NonlinearSolution
        Displacements like :class:`~voxlung.mechanics.StaticSolution` (mm, LPS) and the
        Newton record per step.

    Raises
    ------
    NonlinearConvergenceError
        The load could not be carried to 1 (``.last_converged`` holds the
        :class:`NonlinearSolution` at the last converged load factor, ``.attempts`` every
        step tried).
    InputError
        Bad options.
    """
    rtol, _ = check_tolerances(rtol, 1)
    check_tolerances(1e-8, cg_maxiter)
    _check_options(load_steps, max_newton, min_step, max_steps)
    if pressure not in ("dead", "follower"):
        raise InputError(f"pressure must be 'dead' or 'follower', got {pressure!r}")
    t0 = time.perf_counter()
    sys_ = problem.discretise() if system is None else system
    svk = SVKOperator(sys_.operator, engine=engine)
    M = sys_.solver(method).preconditioner
    fol = None
    if pressure == "follower":
        fol = FollowerPressure(sys_)
        fol = None if fol.empty else fol
    newton = NewtonSolver(sys_, svk, M, rtol=rtol, max_newton=max_newton, cg_maxiter=cg_maxiter,
                     follower=fol)
    auto = load_steps == "auto"
    steps, attempts = [], []
    cb, bar = _progress(progress)
    try:
        x, t, why = follow_load(newton, np.zeros(sys_.operator.shape), auto=auto,
                            dt=1.0 if auto else 1.0 / int(load_steps), min_step=min_step,
                            max_steps=max_steps, steps=steps, attempts=attempts, callback=cb)
    finally:
        if bar is not None:
            bar.close()
    if why:
        raise _stop(why, sys_, svk, newton, x, t, steps, attempts, t0)
    return _solution(sys_, svk, newton, x, t, steps, attempts, t0)


#: (deadline on time.perf_counter(), seconds) of the innermost :func:`time_limit`, or None
_DEADLINE: contextvars.ContextVar = contextvars.ContextVar("voxlung_svk_deadline", default=None)


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """A wall-clock cap on every load-stepped SVK solve inside the block.

    :func:`solve_nonlinear`, :func:`solve_nonlinear_sequence` and the large-deformation
    mechanics of :mod:`voxlung.mechanics.poro` check it before each load-step attempt and stop
    with :class:`~voxlung.errors.NonlinearConvergenceError` ("the time limit of … s ran out",
    the states reached in ``.last_converged`` where the solver keeps them) once ``seconds``
    have passed since the block was entered; an attempt under way when the time runs out
    finishes first (at most ``max_newton`` Newton iterations of ``cg_maxiter`` CG each).
    For benchmarks and batch runs: a scene beyond the material's range (St Venant–Kirchhoff
    near its compressive limit point, where every step is cut back) stops with a named
    reason and a rate instead of running for hours.
    Nested blocks: the earlier deadline holds.
    """
    if not (isinstance(seconds, (int, float)) and not isinstance(seconds, bool)
            and seconds > 0 and math.isfinite(seconds)):
        raise InputError(f"time_limit needs a finite number of seconds > 0, got {seconds!r}")
    now = time.perf_counter()
    outer = _DEADLINE.get()
    new = (now + float(seconds), float(seconds))
    token = _DEADLINE.set(new if outer is None or new[0] < outer[0] else outer)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def follow_load(newton: NewtonSolver, x, *, auto, dt, min_step, max_steps, steps, attempts,
            callback=None):
    """Carry the current load segment of ``newton`` from t = 0 to 1 with adaptive steps.

    Returns ``(x, t, why)``: the last converged state and ``why`` = "" on success, else the
    reason the run stops (``x`` at ``t`` < 1 then)."""
    t = 0.0
    deadline = _DEADLINE.get()
    while t < 1.0 - 1e-12:
        dt = min(dt, 1.0 - t)
        if len(attempts) >= max_steps:
            return x, t, f"reached max_steps={max_steps} attempts at load factor {t:.4g}"
        if deadline is not None and time.perf_counter() >= deadline[0]:
            return x, t, (f"the time limit of {deadline[1]:g} s (time_limit) ran out at load "
                          f"factor {t:.4g} after {len(attempts)} attempts")
        t_new = 1.0 if abs(t + dt - 1.0) < 1e-12 else t + dt
        t_att = time.perf_counter()
        x_new, rec = newton.solve(x, t_new, dt)
        rec = dataclasses.replace(rec, elapsed_s=time.perf_counter() - t_att)
        attempts.append(rec)
        if rec.converged:
            x, t = x_new, t_new
            steps.append(rec)
            if callback is not None:
                callback(t, rec)
            if auto and rec.newton_iterations <= 4:
                dt *= 2.0
        else:
            dt *= 0.5
            if dt < min_step * (1.0 - 1e-12):
                return x, t, (f"the step from load factor {t:.4g} failed ({rec.reason}) and "
                              f"would need an increment below min_step={min_step:g}")
    return x, 1.0, ""


def _stop(why, sys_, svk, newton, x, t, steps, attempts, t0):
    last = _solution(sys_, svk, newton, x, t, steps, attempts, t0)
    history = [r for s in attempts for r in s.residuals]
    return NonlinearConvergenceError(
        f"nonlinear solve stopped: {why}. The last converged state (load factor {t:.4g}) is "
        "in .last_converged. Try more load steps, a smaller load, a larger max_newton, or "
        "check for a physical limit point (St Venant–Kirchhoff softens in compression: a "
        "uniaxial dead load above E/(3√3) has no equilibrium)", history,
        last_converged=last, load_factor=t, attempts=tuple(attempts))


def _solution(sys_: DiscreteSystem, svk: SVKOperator, newton: NewtonSolver, x, t, steps, attempts,
              t0) -> NonlinearSolution:
    info = SolveInfo("svk-newton", iterations=sum(s.newton_iterations for s in attempts),
                     converged=bool(steps) or t == 0.0,
                     residuals=[r for s in steps for r in s.residuals], rtol=newton.rtol)
    # DiscreteSystem.solution adds the full prescribed values: hand it u − u_D
    u = newton.displacement(x, t)
    base = sys_.solution(u - (0.0 if sys_.prescribed is None else sys_.prescribed), info)
    op = sys_.operator
    idx = np.flatnonzero(sys_.constrained)
    reactions = np.zeros(op.shape)
    f = svk.force(u)
    if newton.follower is not None:  # the constrained part of the pressure follows too
        f -= t * (newton.follower.force(u) - newton.follower.force(np.zeros_like(u)))
    reactions.reshape(-1)[idx] = f.reshape(-1)[idx] - t * sys_.constrained_load
    units, grid = sys_.units, sys_.grid
    reactions_n = grid.vector_to_world(units.force_to_newton(reactions))
    support = np.zeros(3)
    if op.has_springs:
        support = grid.vector_to_world(units.force_to_newton(
            -op.spring_force(u)).reshape(-1, 3).sum(0))
    fields = {f_.name: getattr(base, f_.name) for f_ in dataclasses.fields(StaticSolution)}
    fields.update(reactions=reactions_n, support_force_total=support,
                  applied_load_total=t * base.applied_load_total)
    return NonlinearSolution(**fields, load_factor=float(t), steps=tuple(steps),
                             attempts=tuple(attempts), elapsed_s=time.perf_counter() - t0)


# ============================================================================ sequences
@dataclass(frozen=True, eq=False)
class NonlinearSequence:
    """SVK equilibria along a sequence of load combinations (e.g. a breathing cycle's
    output times), each reached from the previous one (public units: mm, LPS).

    Attributes
    ----------
    nodal_displacement : ndarray ``(n, *node_shape, 3)``
        u at the nodes of the cropped lattice for every load combination, mm, LPS.
    steps : tuple of tuple of NewtonStep
        The converged load steps that reached each combination from the previous one.
    attempts : tuple of tuple of NewtonStep
        Every step tried, per combination.
    system : DiscreteSystem
        The first pattern's system (lattice, crop, units).
    """

    nodal_displacement: np.ndarray
    steps: tuple
    attempts: tuple
    system: DiscreteSystem = field(repr=False)
    elapsed_s: float = 0.0
    #: change of the volume enclosed by the follower pattern's faces (the pleura), mL,
    #: exact for the deformed faces (:meth:`FollowerPressure.volume`); None without follower
    volume_change_ml: np.ndarray | None = None

    @property
    def newton_iterations(self) -> int:
        return sum(a.newton_iterations for per in self.attempts for a in per)

    @property
    def cg_iterations(self) -> int:
        return sum(sum(a.cg_iterations) for per in self.attempts for a in per)

    @property
    def cut_backs(self) -> int:
        return sum(not a.converged for per in self.attempts for a in per)

    def displacement(self, k: int) -> np.ndarray:
        """u at voxel centres for combination ``k``, ``grid.shape + (3,)``, mm, LPS."""
        s = self.system
        full = np.zeros(s.grid.shape + (3,))
        sl = tuple(slice(a, b) for a, b in zip(s.offset, s.stop, strict=True))
        full[sl] = corner_mean(self.nodal_displacement[k]) * s.mask[..., None]
        return full

    def summary(self) -> dict:
        return {"states": int(self.nodal_displacement.shape[0]),
                "newton_iterations": self.newton_iterations,
                "cg_iterations": self.cg_iterations, "cut_backs": self.cut_backs,
                "elapsed_s": self.elapsed_s}


def solve_nonlinear_sequence(systems: dict, factors: dict, *, rtol: float = 1e-8,
                             max_newton: int = 12, min_step: float = 1.0 / 64,
                             max_steps: int = 100, method: str = "gmg",
                             cg_maxiter: int = 500, follower: str | None = None
                             ) -> NonlinearSequence:
    """SVK equilibria for the load combinations ``Σ_p factors[p][k] · load_p``, k = 0 … n−1,
    each reached from the previous one by adaptive load steps (a quasi-static path: the
    loads are dead loads, every pattern's loads scaled by its factor).

    Parameters
    ----------
    systems : dict name → DiscreteSystem
        Load patterns on one lattice with the same E, constraints and springs (e.g. the
        unit pleural pressure and full gravity of a scene).
    factors : dict name → ndarray (n,)
        Each pattern's factor at every combination (Pa for a unit-pressure pattern).
    rtol, max_newton, min_step, method, cg_maxiter
        As :func:`solve_nonlinear`; ``max_steps`` counts attempts per combination.
    follower : str, optional
        The pattern whose pressures follow the deforming faces (``pressure="follower"`` of
        :func:`solve_nonlinear`), e.g. ``"pressure"``; the others stay dead loads.

    Raises
    ------
    NonlinearConvergenceError
        A combination cannot be reached; ``.last_converged`` is the sequence up to the last
        reached combination, ``.load_factor`` the fraction of the failed segment reached.
    """
    rtol, _ = check_tolerances(rtol, 1)
    _check_options("auto", max_newton, min_step, max_steps)
    t0 = time.perf_counter()
    if not systems or set(systems) != set(factors):
        raise InputError("systems and factors must name the same load patterns")
    names = list(systems)
    first = systems[names[0]]
    op = first.operator
    for n in names[1:]:
        o = systems[n].operator
        if o.shape != op.shape or not np.array_equal(o.free, op.free) \
                or not np.array_equal(o.E, op.E):
            raise InputError(f"pattern {n!r} is on another lattice, E or constraints than "
                             f"{names[0]!r}: a sequence needs one operator")
    fac = {n: np.asarray(factors[n], dtype=np.float64).reshape(-1) for n in names}
    n_t = fac[names[0]].size
    if any(f.size != n_t or not np.all(np.isfinite(f)) for f in fac.values()):
        raise InputError("every pattern needs one finite factor per combination")
    if follower is not None and follower not in systems:
        raise InputError(f"follower names no pattern: {follower!r} (have {names})")
    svk = SVKOperator(op)
    M = first.solver(method).preconditioner
    fol = None if follower is None else FollowerPressure(systems[follower])
    fol = None if fol is None or fol.empty else fol
    newton = NewtonSolver(first, svk, M, rtol=rtol, max_newton=max_newton, cg_maxiter=cg_maxiter,
                     follower=fol)
    free = newton.free
    loads = {n: systems[n].load * free for n in names}
    if fol is not None:
        loads[follower] = loads[follower] - fol.force(np.zeros(op.shape)) * free
    c_prev = 0.0
    pres = {n: (np.zeros(op.shape) if systems[n].prescribed is None
                else np.asarray(systems[n].prescribed)) for n in names}
    units, grid = first.units, first.grid
    U = np.empty((n_t,) + op.shape)
    dV = None if fol is None else np.zeros(n_t)
    V0 = 0.0 if fol is None else fol.volume(np.zeros(op.shape))
    ml = 1000.0 * units.length_per_mm ** 3  # kernel length³ per mL
    x = np.zeros(op.shape)
    f_prev, uD_prev = np.zeros(op.shape), np.zeros(op.shape)
    all_steps, all_attempts = [], []
    for k in range(n_t):
        f_k = sum(fac[n][k] * loads[n] for n in names)
        uD_k = sum(fac[n][k] * pres[n] for n in names)
        c_k = 0.0 if fol is None else float(fac[follower][k])
        newton.segment(f_prev, f_k, uD_prev, uD_k, c_prev, c_k)
        steps, attempts = [], []
        x, t, why = follow_load(newton, x, auto=True, dt=1.0, min_step=min_step,
                            max_steps=max_steps, steps=steps, attempts=attempts)
        all_steps.append(tuple(steps))
        all_attempts.append(tuple(attempts))
        if why:
            part = NonlinearSequence(
                grid.vector_to_world(units.displacement_to_mm(U[:k])), tuple(all_steps[:k]),
                tuple(all_attempts), first, time.perf_counter() - t0)
            raise NonlinearConvergenceError(
                f"nonlinear sequence stopped at combination {k} of {n_t}: {why}. The states "
                f"reached are in .last_converged", [r for a in attempts for r in a.residuals],
                last_converged=part, load_factor=t, attempts=tuple(attempts))
        U[k] = newton.displacement(x, 1.0) * op.active[..., None]
        if dV is not None:
            dV[k] = (fol.volume(U[k]) - V0) / ml
        f_prev, uD_prev, c_prev = f_k, uD_k, c_k
    return NonlinearSequence(grid.vector_to_world(units.displacement_to_mm(U)),
                             tuple(all_steps), tuple(all_attempts), first,
                             time.perf_counter() - t0, dV)


def _progress(progress):
    if callable(progress):
        return progress, None
    if not progress:
        return None, None
    from tqdm.auto import tqdm

    bar = tqdm(total=1.0, desc="SVK load factor", bar_format="{desc}: {bar} {n:.3f} "
               "[{elapsed}] {postfix}")

    def cb(t, rec):
        bar.n = round(t, 3)
        bar.set_postfix_str(f"{rec.newton_iterations} Newton its", refresh=False)
        bar.refresh()

    return cb, bar

