"""The misfit of a modulus and its adjoint gradient: linear and large-deformation forward models.

:class:`ModulusObjective` holds a problem's discretised system, one linear solver shared by
the forward and the adjoint solve, and the last solutions (warm starts); ``misfit(θ)`` is
``½ Σ w |u(e^θ) − d|²`` with its gradient by one forward and one adjoint solve.
:class:`NonlinearModulusObjective` puts the St Venant–Kirchhoff model in place of
``A(E) x = b``. See :mod:`voxlung.inverse` for the equations.
"""

from __future__ import annotations

import time

import numpy as np

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels.hex8 import hex8_apply
from voxlung.kernels.sensitivity import hex8_sensitivity
from voxlung.lattice import corner_mean, scatter_corners
from voxlung.mechanics.element import modal_stiffness
from voxlung.mechanics.problem import MechanicsProblem
from voxlung.mechanics.solvers import SolveInfo, pcg, pcg_with
from voxlung.threads import run_kernel

__all__ = ["ModulusObjective", "NonlinearModulusObjective", "make_objective", "KINEMATICS",
           "WARM_NEWTON"]

KINEMATICS = ("linear", "nonlinear")

#: Newton iterations allowed from the last equilibrium before a trial counts as having none
#: (quadratic convergence from a nearby state takes only a few at the inverse's tolerance)
WARM_NEWTON = 6


class ModulusObjective:
    """The misfit ``½ Σ w |u(e^θ) − d|²`` of a problem and a target, with its adjoint gradient.

    Holds the discretised system and one :class:`~voxlung.mechanics.solvers.LinearSolver`
    (preconditioner refreshed for each new E, shared by the forward and the adjoint solve) and
    the last solutions (warm starts). ``θ`` is ``log E`` (E in Pa) on the mask voxels, in the
    order of ``np.flatnonzero(problem.mask)``.

    Parameters
    ----------
    problem : MechanicsProblem
    u_target : ndarray ``grid.shape + (3,)``, mm, LPS
    weight : ndarray ``grid.shape``, optional
        Non-negative misfit weight per voxel (default: 1 on the mask).
    method : str
        Preconditioner of the solves (``"gmg"``).
    rtol : float
        Relative residual of every linear solve.

    Attributes
    ----------
    crop : tuple of slice
        The box of the discretised system inside the grid (``grid.shape``); arrays of the
        grid's shape, cropped with it, line up with ``mask_c``.
    mask_c : ndarray of bool
        The mask inside ``crop``; ``θ`` lists its voxels in C order.
    d, w : ndarray
        Target ``(n, 3)`` (mm) and weight ``(n,)`` on the mask voxels; ``w_sum = Σ w``.
    """

    def __init__(self, problem: MechanicsProblem, u_target, weight=None, *,
                 method: str = "gmg", rtol: float = 1e-8, maxiter: int = 1000):
        self.problem = problem
        self.rtol, self.maxiter = float(rtol), int(maxiter)
        self.system = problem.discretise()
        s = self.system
        self.solver = s.solver(method)
        self.crop = tuple(slice(a, b) for a, b in zip(s.offset, s.stop, strict=True))
        self.mask_c = s.mask  # cropped mask
        self.n = int(self.mask_c.sum())
        d = np.asarray(u_target, dtype=np.float64)[self.crop]
        self.d = d[self.mask_c]  # (n, 3) world mm
        w = np.ones(problem.grid.shape) if weight is None else np.asarray(weight, float)
        self.w = w[self.crop][self.mask_c]
        self.w_sum = float(self.w.sum())
        self.direction = np.asarray(problem.grid.direction, dtype=np.float64)
        self.to_mm = 1.0 / s.units.length_per_mm
        self.stress_per_pa = s.units.stress_per_pa
        self.rows, self.cols, self.vals = modal_stiffness(s.operator.K_ref)
        self._x = None
        self._lam = None
        self.n_forward = 0
        self.n_adjoint = 0
        self.last_info = None
        self._fresh_its = None
        self.n_refresh = 0
        self.cg_iterations = 0
        #: one record per linear solve: ``kind`` ("forward" / "adjoint"), ``iterations``,
        #: ``seconds`` (CG, any preconditioner refresh and, for a forward solve, the new E's
        #: system: ``system_s``), ``refresh_s``, ``warm`` (x0 given)
        self.solve_log: list[dict] = []
        #: start each solve from the best multiple of the last solution (zero when that
        #: multiple is ≤ 0): :func:`~voxlung.mechanics.solvers.pcg`'s ``guard_x0``
        self.guard_warm_start = True
        self._lin_sys = None  # the state held by linearise()

    # ---------------------------------------------------------------- pieces
    def E_full(self, theta) -> np.ndarray:
        """E on the whole grid (Pa): ``exp(θ)`` on the mask, the problem's E elsewhere."""
        E = np.array(self.problem.E, dtype=np.float64)
        Ec = E[self.crop]
        Ec[self.mask_c] = np.exp(theta)
        return E

    def theta_of(self, E) -> np.ndarray:
        """``log E`` on the mask voxels (the parameter vector) from a grid-shaped E."""
        return np.log(np.asarray(E, dtype=np.float64)[self.crop][self.mask_c])

    def _C(self, x) -> np.ndarray:
        """Voxel-centre displacement (n, 3) world mm of a nodal kernel-unit field."""
        c = corner_mean(x)[self.mask_c]  # lattice components, kernel length
        return (c @ self.direction.T) * self.to_mm

    def _Ct(self, y) -> np.ndarray:
        """Adjoint of :meth:`_C`: (n, 3) → nodal field."""
        v = np.zeros(self.mask_c.shape + (3,))
        v[self.mask_c] = (np.asarray(y) @ self.direction) * self.to_mm / 8.0
        return scatter_corners(v)

    def _system(self, theta):
        return self.system.with_E(self.E_full(theta))

    def _solve(self, sys_, b, x0, kind: str = "forward"):
        """Solve ``A(E) x = b`` by CG with the held preconditioner, refreshed lazily.

        The preconditioner built for an earlier E stays SPD, so CG still converges with it,
        only in more iterations; it is refreshed (``LinearSolver.update``) when a solve needs
        more than ``max(2 n₀, n₀ + 10)`` iterations, ``n₀`` the count right after the last
        refresh (and on the first solve). Each solve appends its cost to :attr:`solve_log`."""
        t0 = time.perf_counter()
        op = sys_.operator
        b = np.asarray(b, dtype=np.float64).reshape(op.shape) * op.free
        warm = x0 is not None
        x0 = None if x0 is None else x0 * op.free
        its = 0
        if self._fresh_its is not None:
            limit = max(2 * self._fresh_its, self._fresh_its + 10)
            x, info = pcg_with(op, self.solver.preconditioner, b, x0=x0,
                               rtol=self.rtol, maxiter=min(limit, self.maxiter),
                               info=SolveInfo(self.solver.method), raise_on_failure=False,
                               guard_x0=self.guard_warm_start)
            warm = info.warm_start
            its = info.iterations
            if info.converged:
                self.last_info = info
                self.cg_iterations += info.iterations
                self._log(kind, its, t0, 0.0, warm)
                return x * op.free
            x0 = x  # continue from there after the refresh
        t_ref = time.perf_counter()
        self.solver.update(sys_)
        refresh_s = time.perf_counter() - t_ref
        self.n_refresh += 1
        x, info = pcg_with(op, self.solver.preconditioner, b, x0=x0,
                           rtol=self.rtol, maxiter=self.maxiter,
                           info=SolveInfo(self.solver.method), guard_x0=self.guard_warm_start)
        warm = warm and info.warm_start
        self._fresh_its = max(info.iterations, 1)
        self.last_info = info
        self.cg_iterations += info.iterations
        # the first solve builds the preconditioner (on first access above): counted in it
        self._log(kind, its + info.iterations, t0, refresh_s, warm)
        return x * op.free

    def _log(self, kind, its, t0, refresh_s, warm) -> None:
        self.solve_log.append({"kind": kind, "iterations": int(its),
                               "seconds": time.perf_counter() - t0,
                               "refresh_s": float(refresh_s), "warm": bool(warm)})

    def solve_costs(self) -> dict:
        """Medians of :attr:`solve_log` per kind, the first solve (which builds the
        preconditioner) apart: ``{"first": {...}, "forward": {...}, "adjoint": {...}}``,
        each with ``n``, ``median_s``, ``median_iterations``, ``refreshes`` and
        ``warm_starts`` (solves that started from a positive multiple of the last solution;
        the others started from zero: the last solution pointed away)."""
        out = {}
        if self.solve_log:
            f = self.solve_log[0]
            out["first"] = {"kind": f["kind"], "seconds": f["seconds"],
                            "iterations": f["iterations"]}
        for kind in ("forward", "adjoint"):
            rows = [r for r in self.solve_log[1:] if r["kind"] == kind]
            if rows:
                out[kind] = {"n": len(rows),
                             "median_s": float(np.median([r["seconds"] for r in rows])),
                             "median_iterations": float(np.median([r["iterations"]
                                                                   for r in rows])),
                             "refreshes": sum(r["refresh_s"] > 0 for r in rows),
                             "warm_starts": sum(r["warm"] for r in rows)}
        return out

    def _total(self, sys_, x):
        return x if sys_.prescribed is None else x + sys_.prescribed

    def forward(self, theta) -> tuple[np.ndarray, object]:
        """Voxel-centre displacement (n, 3) mm at ``θ`` and the system (one solve)."""
        t0 = time.perf_counter()
        sys_ = self._system(theta)
        t_sys = time.perf_counter() - t0
        x = self._solve(sys_, sys_.rhs, self._x)
        self.solve_log[-1]["seconds"] += t_sys  # the new E's system belongs to the forward
        self.solve_log[-1]["system_s"] = t_sys
        self._x = x
        self.n_forward += 1
        return self._C(self._total(sys_, x)), sys_

    def displacement(self, theta) -> np.ndarray:
        """The model's voxel-centre displacement on the grid, ``grid.shape + (3,)``, mm."""
        u, _ = self.forward(theta)
        out = np.zeros(self.problem.grid.shape + (3,))
        oc = out[self.crop]
        oc[self.mask_c] = u
        return out

    def _sensitivity(self, sys_, lam, u_tot) -> np.ndarray:
        """``−E_e λ_eᵀ K⁰ u_e`` on the mask voxels: ∂(λᵀ b − λᵀ A u)/∂θ."""
        Ek = sys_.operator.E
        g = np.empty(Ek.shape)
        args = (np.ascontiguousarray(lam), np.ascontiguousarray(u_tot), Ek, self.rows,
                self.cols, self.vals, g)
        run_kernel(hex8_sensitivity, lam.size, *args)
        return -(Ek * g)[self.mask_c]

    def misfit(self, theta) -> tuple[float, np.ndarray, float]:
        """``(J, ∂J/∂θ, rms)``: misfit (mm²), its gradient (n,) and the weighted RMS (mm).
        One forward and one adjoint solve."""
        u, sys_ = self.forward(theta)
        r = u - self.d
        wr = self.w[:, None] * r
        J = 0.5 * float(np.sum(wr * r))
        b = self._Ct(wr) * sys_.operator.free
        lam = self._adjoint_solve(sys_, b, self._lam)
        self._lam = lam
        self.n_adjoint += 1
        g = self._gradient(sys_, lam)
        rms = float(np.sqrt(2.0 * J / self.w_sum))
        return J, g, rms

    # the three model-specific pieces (the nonlinear objective overrides them)
    def _adjoint_solve(self, sys_, b, x0) -> np.ndarray:
        """``A(E)ᵀ λ = b`` (``A`` symmetric: the forward solve's operator)."""
        return self._solve(sys_, b, x0, kind="adjoint")

    def _gradient(self, sys_, lam) -> np.ndarray:
        """``−λᵀ ∂R/∂θ`` on the mask voxels at the last forward state."""
        return self._sensitivity(sys_, lam, self._total(sys_, self._x))

    def _dR(self, sys_, dtheta) -> np.ndarray:
        """``(∂R/∂θ) δθ`` at the last forward state (nodal, kernel force, unconstrained)."""
        op = sys_.operator
        dA_u = np.empty(op.shape)  # raw kernel: δE may be negative (with_E would drop it)
        hex8_apply(np.ascontiguousarray(self._total(sys_, self._x)),
                   op.E * _on_box(dtheta, self.mask_c), self.rows, self.cols, self.vals, dA_u)
        return dA_u

    # ------------------------------------------- linearisation at the last forward state
    def linearise(self, theta) -> np.ndarray:
        """Solve the forward model at ``θ`` once and hold that state for :meth:`tangent`,
        :meth:`tangent_adjoint` and :meth:`gn_hessian_product`; returns ``u(θ)`` (n, 3) mm."""
        u, sys_ = self.forward(theta)
        self._lin_sys = sys_
        return u

    def _lin_state(self):
        sys_ = self._lin_sys
        if sys_ is None:
            raise InputError("call linearise(theta) before tangent products")
        return sys_

    def tangent(self, dtheta) -> np.ndarray:
        """``J δθ = (∂u/∂θ) δθ`` (n, 3) mm at the :meth:`linearise` state: one solve."""
        sys_ = self._lin_state()
        dx = self._adjoint_solve(sys_, -self._dR(sys_, dtheta) * sys_.operator.free, None)
        return self._C(dx)

    def tangent_adjoint(self, y) -> np.ndarray:
        """``Jᵀ y`` (n,) for ``y`` (n, 3) mm at the :meth:`linearise` state: one solve."""
        sys_ = self._lin_state()
        lam = self._adjoint_solve(sys_, self._Ct(y) * sys_.operator.free, None)
        return self._gradient(sys_, lam)

    def gn_hessian_product(self, dtheta) -> np.ndarray:
        """The Gauss–Newton Hessian of the misfit times ``δθ``, ``Jᵀ W J δθ`` (n,), mm², at
        the :meth:`linearise` state: one tangent and one adjoint solve."""
        return self.tangent_adjoint(self.w[:, None] * self.tangent(dtheta))

    # ------------------------------------------------------ linearisation (tests)
    def linearised(self, theta, dtheta) -> np.ndarray:
        """``δu = (∂u/∂θ) δθ`` (n, 3) mm: ``A δx = −(∂A/∂θ · δθ) u``."""
        _, sys_ = self.forward(theta)
        dx = self._adjoint_solve(sys_, -self._dR(sys_, dtheta) * sys_.operator.free, None)
        return self._C(dx)

    def adjoint(self, theta, y) -> np.ndarray:
        """``(∂u/∂θ)ᵀ y`` (n,) for ``y`` (n, 3) mm."""
        _, sys_ = self.forward(theta)
        lam = self._adjoint_solve(sys_, self._Ct(y) * sys_.operator.free, None)
        return self._gradient(sys_, lam)


class NonlinearModulusObjective(ModulusObjective):
    """:class:`ModulusObjective` with a large-deformation forward model (total-Lagrangian
    St Venant–Kirchhoff, :mod:`voxlung.mechanics.nonlinear`).

    The forward model is the equilibrium ``R(u; θ) = f_int(u; e^θ) + S u − f_ext(u) = 0`` on
    the free DOFs (``f_ext`` the pleural pressure — a follower load on the deformed pleura by
    default, as the scene engine's nonlinear cycle applies it — plus the dead body force),
    solved by Newton with line search from the previous evaluation's equilibrium (load
    stepping from rest when that fails). The internal force is linear in E,
    ``f_int(u; E) = Σ_e E_e f_e(u)``, so with the tangent ``K_T = ∂R/∂u`` at the solution::

        K_Tᵀ λ = Cᵀ W (C u − d),        ∂J/∂θ_e = −E_e λ_eᵀ f_e(u)

    (the operator's ``sensitivity``). ``K_T`` is symmetric (the law's Hessian plus
    springs, and the follower load stiffness of a uniform pressure on a closed surface), so
    the adjoint is one CG solve on the forward's last tangent, preconditioned by the linear
    multigrid of the current E (refreshed for every forward evaluation).

    Parameters
    ----------
    problem, u_target, weight, method, rtol, maxiter
        As :class:`ModulusObjective`; ``rtol`` is the adjoint's CG tolerance.
    pressure : {"follower", "dead"}
        How the pleural pressure acts (see :func:`~voxlung.mechanics.nonlinear.solve_nonlinear`).
    newton_rtol : float
        Newton tolerance of every forward solve (relative residual).
    max_newton : int
        Newton iterations per attempt before the load is stepped from rest.
    law : {"svk", "neo-hookean"}
        The hyperelastic law of the forward model
        (:func:`~voxlung.mechanics.nonlinear.hyperelastic_operator`).
    """

    def __init__(self, problem: MechanicsProblem, u_target, weight=None, *,
                 method: str = "gmg", rtol: float = 1e-8, maxiter: int = 1000,
                 pressure: str = "follower", newton_rtol: float = 1e-10, max_newton: int = 12,
                 law: str = "svk"):
        from voxlung.mechanics.nonlinear import FollowerPressure
        from voxlung.mechanics.nonlinear.laws import check_law

        if pressure not in ("follower", "dead"):
            raise InputError(f"pressure must be 'follower' or 'dead', got {pressure!r}")
        self.law = check_law(law)
        super().__init__(problem, u_target, weight, method=method, rtol=rtol, maxiter=maxiter)
        self.pressure = pressure
        self.newton_rtol, self.max_newton = float(newton_rtol), int(max_newton)
        fol = FollowerPressure(self.system) if pressure == "follower" else None
        self.follower = None if fol is None or fol.empty else fol
        self._svk = None
        self._newton = None
        self._u = None
        self.newton_iterations = 0
        self.load_stepped = 0

    def _refresh(self, sys_):
        from voxlung.mechanics.nonlinear import NewtonSolver, hyperelastic_operator

        self.solver.update(sys_)
        self.n_refresh += 1
        self._svk = hyperelastic_operator(sys_.operator, self.law)
        self._newton = NewtonSolver(sys_, self._svk, self.solver.preconditioner,
                               rtol=self.newton_rtol, max_newton=self.max_newton,
                               cg_maxiter=self.maxiter, follower=self.follower)
        return self._newton

    def forward(self, theta, *, from_rest: bool = False) -> tuple[np.ndarray, object]:
        """Voxel-centre displacement (n, 3) mm at ``θ`` and the system (one Newton solve).

        Newton starts from the last equilibrium. When that fails, the load is carried from
        rest with adaptive steps only on the first solve or with ``from_rest``; otherwise
        :class:`~voxlung.errors.NonlinearConvergenceError` is raised at once (a line-search
        trial far from the last iterate: the optimiser then backtracks, see
        :func:`~voxlung.inverse.estimate_modulus`), which costs one Newton attempt instead of a
        load path."""
        from voxlung.mechanics.nonlinear import follow_load

        sys_ = self._system(theta)
        newton = self._refresh(sys_)
        first = self._x is None
        x0 = np.zeros(sys_.operator.shape) if first else self._x
        if not first:  # from a nearby equilibrium Newton converges in a few steps, or not
            newton.max_newton = min(self.max_newton, WARM_NEWTON)
        x, rec = newton.solve(x0, 1.0, 1.0)
        newton.max_newton = self.max_newton
        attempts = [rec]
        if not rec.converged and not (first or from_rest):
            self.newton_iterations += rec.newton_iterations
            self.cg_iterations += int(sum(rec.cg_iterations))
            raise NonlinearConvergenceError(
                f"no equilibrium reached from the last one ({rec.reason})", rec.residuals,
                attempts=(rec,))
        if not rec.converged:  # carry the load from rest
            self.load_stepped += 1
            x, t, why = follow_load(newton, np.zeros(sys_.operator.shape), auto=True, dt=1.0,
                                min_step=1.0 / 256, max_steps=200, steps=[],
                                attempts=attempts)
            if why:
                raise NonlinearConvergenceError(
                    f"the nonlinear forward model of the inverse did not converge ({why}) at a "
                    f"modulus between {float(np.exp(theta.min())):.3g} and "
                    f"{float(np.exp(theta.max())):.3g} Pa: the load is too large for these "
                    f"moduli{_LIMIT_NOTE.get(self.law, '')}. Narrow bounds_pa, start "
                    "from a stiffer init, or use kinematics='linear'",
                    [r for s_ in attempts for r in s_.residuals], load_factor=t,
                    attempts=tuple(attempts))
        self.newton_iterations += sum(s_.newton_iterations for s_ in attempts)
        self.cg_iterations += int(sum(sum(s_.cg_iterations) for s_ in attempts))
        self._x = x
        self._u = newton.displacement(x, 1.0)
        self.n_forward += 1
        return self._C(self._u), sys_

    def _adjoint_solve(self, sys_, b, x0) -> np.ndarray:
        """CG on the tangent ``K_T(u)`` at the last forward solution (symmetric)."""
        svk, fol, free, u = self._svk, self.follower, sys_.operator.free, self._u

        def apply_A(v, out):
            svk.tangent(u, v, out)
            if fol is not None:
                out -= fol.tangent(u, v)
            out *= free
            return out

        b = np.asarray(b, dtype=np.float64).reshape(u.shape) * free
        x, info = pcg(apply_A, b, self.solver.preconditioner.apply,
                      x0=None if x0 is None else x0 * free, rtol=self.rtol,
                      maxiter=self.maxiter, info=SolveInfo("svk-tangent"))
        self.last_info = info
        self.cg_iterations += info.iterations
        return x * free

    def _gradient(self, sys_, lam) -> np.ndarray:
        op = self._svk
        return -(op.E * op.sensitivity(lam, self._u))[self.mask_c]

    def _dR(self, sys_, dtheta) -> np.ndarray:
        op = self._svk  # f_int is linear in E: (∂R/∂θ) δθ = f_int(u; E δθ)
        return op.force_at_modulus(self._u, op.E * _on_box(dtheta, self.mask_c))


#: why a forward model may have no equilibrium, by law (the error of :meth:`forward`)
_LIMIT_NOTE = {"svk": " (St Venant–Kirchhoff has a limit point)",
              "neo-hookean": " (or the tangent is indefinite: a buckling-like instability)"}


def _on_box(values, mask):
    out = np.zeros(mask.shape)
    out[mask] = values
    return out



def make_objective(problem: MechanicsProblem, u_target, weight=None, *,
                   kinematics: str = "linear", pressure: str = "follower", method: str = "gmg",
                   rtol: float = 1e-8, law: str = "svk") -> ModulusObjective:
    """The misfit objective of a problem for a forward model: :class:`ModulusObjective`
    (``"linear"``) or :class:`NonlinearModulusObjective` (``"nonlinear"``, with the
    hyperelastic ``law``; the linear model has one law: the laws agree at small strain)."""
    if kinematics not in KINEMATICS:
        raise InputError(f"kinematics must be one of {KINEMATICS}, got {kinematics!r}")
    if kinematics == "linear":
        return ModulusObjective(problem, u_target, weight, method=method, rtol=rtol)
    return NonlinearModulusObjective(problem, u_target, weight, method=method, rtol=rtol,
                                     pressure=pressure, law=law)

