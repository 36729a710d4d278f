"""The public Newton solver of the SVK equilibrium and its adaptive load stepping.

- :class:`NewtonSolver` — Newton–Raphson with a backtracking (Armijo) line search on ``‖R‖``
  at one load factor of a load path (:meth:`NewtonSolver.segment`), each linear solve by CG
  on the exact tangent ``K_T(u)``, preconditioned by a linear-elastic preconditioner, the
  inner tolerance ``η_k`` by Eisenstat–Walker (:func:`forcing_term`; ``forcing="residual"``:
  ``min(10⁻², max(0.1 ‖R_k‖/‖R_ref‖, 10⁻⁸))``, the rule of earlier versions);
- :func:`follow_load` — carry a load segment from t = 0 to 1 by adaptive steps (a failing
  step is halved and retried from the last converged state), optionally first trying the
  whole segment from a predicted state (a warm start);
- :func:`time_limit` — a wall-clock cap on every load-stepped solve inside a block;
- :class:`NewtonStep` — the record of one attempted load step;
- :class:`LinearSolveCapWarning` — raised (as a warning) by the solvers of this package when
  an accepted step used a tangent CG that stopped short of its tolerance
  (:func:`cg_cap_warning`).

A tangent CG that stops short of its tolerance is never used silently. With a relative
residual ≥ 0.5 the direction is useless and the attempt fails (the load step is cut back).
Below that the direction is an *inexact* Newton direction — still a descent direction of
``‖R‖``, and the line search keeps only a decrease, so a step is accepted only once Newton's
own residual meets ``rtol``: the equilibrium is as solved as any other — and what happens
depends on why CG stopped:

- it ran to its cap ``cg_maxiter``: ``cg_cap="retry"`` (default) solves that Newton
  iteration again with a cap :data:`CG_RETRY_FACTOR` (4) times larger, warm-started from the
  capped iterate (:attr:`NewtonStep.cg_retries`); capped again, the attempt fails and the
  load step is cut back, and a step that cannot be cut further stops the solve with
  :class:`~voxlung.errors.NonlinearConvergenceError` naming the cap. ``cg_cap="warn"``
  (explicit only) uses the capped direction, records it (:attr:`NewtonStep.cg_stops`) and
  the solver warns once per solve (:class:`LinearSolveCapWarning`, also in the result's
  ``warnings``); ``cg_cap="cut"`` fails the attempt at once. The usual cause of a capped CG
  is a follower pressure on an open surface: its load stiffness is not symmetric
  (proportional to the pressure reached, not to the increment), which CG — a method for
  symmetric operators — may not solve to a tight tolerance at any load step. With the
  Eisenstat–Walker tolerance (loose far from the solution) the test case of
  ``tests/test_nonlinear_cg_cap.py`` no longer caps at all (330 CG iterations against 533
  with the residual rule and ``"warn"``);
- it broke down on a direction of negative curvature (the tangent not positive definite):
  recorded, and warned about only when it happens at the last Newton iteration of an
  accepted step — the tangent next to the equilibrium is then indefinite, which may be an
  unstable equilibrium (a limit point). At the first iterate of a step (the previous
  equilibrium under the new load) it is common and harmless: a pleural suction that follows
  the surface softens the tangent there, and the following iterations converge
  quadratically (measured on the chain's large-deformation scene).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.mechanics.nonlinear.follower import FollowerPressure
from voxlung.mechanics.nonlinear.laws import SVKOperator
from voxlung.mechanics.problem import DiscreteSystem
from voxlung.mechanics.solvers import SolveInfo, check_tolerances, pcg

__all__ = ["NewtonStep", "NewtonSolver", "follow_load", "time_limit", "check_load_stepping",
           "ROUND_OFF", "CG_CAP_POLICIES", "CG_RETRY_FACTOR", "FORCING", "LinearSolveCapWarning",
           "cg_cap_warning", "forcing_term"]

#: what Newton does with a tangent CG that ran to its cap (``cg_cap`` of
#: :class:`NewtonSolver`): ``"retry"`` solves that Newton iteration again with a cap
#: :data:`CG_RETRY_FACTOR` times larger (warm-started from the capped iterate) and fails the
#: attempt (the load step is cut back) when that too runs to its cap; ``"warn"`` uses the
#: inexact direction (relative residual below 0.5) and reports it; ``"cut"`` fails the
#: attempt at once
CG_CAP_POLICIES = ("retry", "warn", "cut")

#: the retried CG's cap is this many times ``cg_maxiter`` (``cg_cap="retry"``)
CG_RETRY_FACTOR = 4

#: the inner tolerance ``η_k`` of the tangent CG (``forcing`` of :class:`NewtonSolver`,
#: :func:`forcing_term`)
FORCING = ("ew", "residual")

#: Eisenstat–Walker choice 2: ``η_k = γ (‖R_k‖/‖R_{k−1}‖)^α``, at most ``η_max``
EW_GAMMA, EW_ALPHA, EW_ETA_MAX = 0.9, 2.0, 0.1

#: ... and at least ``EW_FLOOR · rtol · ‖R_ref‖ / ‖R_k‖``: the linear residual need not go
#: far below Newton's target (the classical 0.5 lands the last iterate just above the target
#: when the line search or the nonlinear remainder adds to it)
EW_FLOOR = 0.1

#: how :attr:`NewtonStep.cg_stops` entries begin
_CAPPED, _BROKE = "cg_maxiter=", "CG broke down"


class LinearSolveCapWarning(UserWarning):
    """Accepted Newton steps used tangent directions whose CG ran to its cap
    ``cg_maxiter`` (or broke down next to the accepted state): the equilibrium meets
    Newton's ``rtol``, but the tangent is likely not symmetric positive definite (a follower
    pressure on an open surface; a state near a limit point) and the solve cost more."""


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
    cg_stops : list of str
        Per Newton iteration: ``""`` where its CG reached its tolerance, else why it stopped
        short (``"cg_maxiter=… reached …"`` or ``"CG broke down …"``, with the relative
        residual reached): the direction was then an inexact one or the attempt failed.
    cg_retries : int
        Newton iterations whose capped CG was solved again with a larger cap
        (``cg_cap="retry"``; their ``cg_iterations`` count both solves).
    predicted : bool
        The attempt started from a predicted state (a warm start), not an equilibrium.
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
    cg_stops: list = field(default_factory=list)
    cg_retries: int = 0
    predicted: bool = False

    @property
    def newton_iterations(self) -> int:
        return len(self.cg_iterations)

    @property
    def cg_capped(self) -> int:
        """Newton iterations whose CG ran to its cap ``cg_maxiter`` short of its tolerance."""
        return sum(w.startswith(_CAPPED) for w in self.cg_stops)

    @property
    def cg_breakdowns(self) -> int:
        """Newton iterations whose CG broke down (a tangent not positive definite)."""
        return sum(w.startswith(_BROKE) for w in self.cg_stops)

    @property
    def final_breakdown(self) -> bool:
        """The last Newton iteration's CG broke down: the tangent next to this step's
        state is not positive definite."""
        return bool(self.cg_stops) and self.cg_stops[-1].startswith(_BROKE)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self) | {"newton_iterations": self.newton_iterations,
                                           "cg_capped": self.cg_capped,
                                           "cg_breakdowns": self.cg_breakdowns}




#: A relative residual this small counts as converged when the line search finds no
#: decrease (round-off of the internal force: a tighter rtol cannot be reached).
ROUND_OFF = 1e-13


class NewtonSolver:
    """Newton with line search at one load factor of a load path (kernel units).

    The residual at path parameter ``t`` and free displacement ``x`` is

        R(x, t) = W (f_int(u) + S u − f(t) − c(t) g(u) − h(u, t)),   u = x + u_D(t),

    with ``f(t)`` the dead load, ``g`` the follower pressure at unit factor, ``h`` an
    optional displacement-dependent force (``extra`` of :meth:`segment`: the pore pressure of
    :mod:`voxlung.mechanics.poro`) and ``W`` the free-DOF mask. :meth:`solve` stops at
    ``‖R‖ ≤ rtol · ‖R_ref‖``, ``‖R_ref‖ = max(‖R_0‖, ‖f(t)‖, |c(t)| ‖W g(0)‖, ‖h‖(t))``.

    Parameters
    ----------
    system : DiscreteSystem
        The problem's discrete system: its load and prescribed values are the path's end
        (``t = 1``) until :meth:`segment` sets another.
    svk : SVKOperator
        Internal force and tangent.
    M : Preconditioner
        Of the tangent CG (``M.apply(r, out)``): the linear-elastic one of the problem.
    rtol : float
        Newton tolerance relative to ``‖R_ref‖``, in (0, 1).
    max_newton : int
        Newton iterations per :meth:`solve` before it reports failure (the load stepping
        then cuts the step back); :meth:`solve` takes another for one solve.
    cg_maxiter : int
        CG iterations per Newton iteration.
    follower : FollowerPressure, optional
        The pressures that follow the faces (their reference part is then not a dead load).
    cg_cap : {"retry", "warn", "cut"}
        A tangent CG that runs to ``cg_maxiter``: ``"retry"`` (default) solves it again
        with a cap :data:`CG_RETRY_FACTOR` times larger, warm-started from the capped
        iterate (counted in :attr:`NewtonStep.cg_retries`), and fails the attempt — the
        load step is cut back — when that too runs to its cap; ``"warn"`` uses a capped
        direction with a relative residual below 0.5 as an inexact one, recorded in
        :attr:`NewtonStep.cg_stops` (the callers warn: :func:`cg_cap_warning`); ``"cut"``
        fails the attempt at once. A relative residual ≥ 0.5 always fails it. See the
        module's notes.
    forcing : {"ew", "residual"}
        The tangent CG's tolerance ``η_k`` (:func:`forcing_term`): Eisenstat–Walker
        (default) or ``min(10⁻², max(0.1 ‖R_k‖/‖R_ref‖, 10⁻⁸))``.
    """

    def __init__(self, system: DiscreteSystem, svk: SVKOperator, M, *, rtol, max_newton,
                 cg_maxiter, follower: FollowerPressure | None = None, cg_cap: str = "retry",
                 forcing: str = "ew"):
        check_cg_cap(cg_cap)
        check_forcing(forcing)
        self.cg_cap, self.forcing = cg_cap, forcing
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
        self.segment(np.zeros(op.shape), f_ext, np.zeros(op.shape), uD)

    def set_rtol(self, rtol: float) -> None:
        """Newton's tolerance for the following solves (validated: in (0, 1))."""
        self.rtol, _ = check_tolerances(rtol, 1)

    def segment(self, f_a, f_b, uD_a, uD_b, c_a=0.0, c_b=1.0, extra=None) -> None:
        """Follow the load path ``f(t) = f_a + t (f_b − f_a)``, ``u_D(t)`` and the follower
        pressure's factor ``c(t)`` alike, t ∈ [0, 1] (free-DOF forces and prescribed values,
        kernel units).

        ``extra``: an optional displacement-dependent force along the path (the pore
        pressure of :mod:`voxlung.mechanics.poro`) with ``.force(u, t)``,
        ``.tangent(u, du, t)`` (its symmetric derivative) and ``.norm(t)``; the residual is
        ``… − extra.force(u, t)``."""
        self.c_a, self.dc = float(c_a), float(c_b) - float(c_a)
        self.f_a, self.df = f_a, f_b - f_a
        self.uD_a, self.duD = uD_a, uD_b - uD_a
        self.fa_norm = float(np.linalg.norm(f_a))
        self.f_norm = float(np.linalg.norm(f_b))
        self.extra = extra

    def displacement(self, x, t):
        """Full nodal displacement at path parameter ``t`` (free part ``x``)."""
        return x + self.uD_a + t * self.duD

    def residual(self, x, t):
        """``(R, ‖R‖)`` at free displacement ``x`` and path parameter ``t``."""
        u = self.displacement(x, t)
        R = self.svk.force(u, self._f) - self.f_a - t * self.df
        if self.follower is not None:
            R -= (self.c_a + t * self.dc) * self.follower.force(u)
        if self.extra is not None:
            R -= self.extra.force(u, t)
        R *= self.free
        return R, float(np.linalg.norm(R))

    def _tangent(self, u, c, t):
        """``v ↦ W (K_T(u) + S − c ∂g/∂u − ∂h/∂u) v`` as a CG operator ``(v, out)``."""
        svk, free, fol, ext = self.svk, self.free, self.follower, self.extra

        def apply_A(v, out):
            svk.tangent(u, v, out)
            if fol is not None:
                out -= c * fol.tangent(u, v)
            if ext is not None:
                out -= ext.tangent(u, v, t)
            out *= free
            return out

        return apply_A

    def _direction(self, x, R, eta, c, t):
        """The Newton direction ``du`` by CG on the tangent to the relative tolerance
        ``eta``: ``(du, cg iterations, stop, why, retried)``; ``stop`` non-empty when CG
        stopped short of its tolerance (the direction is then inexact), ``why`` non-empty
        (and ``du`` None) when the attempt must fail, ``retried`` True when a capped CG was
        solved again with a larger cap (``cg_cap="retry"``)."""
        apply_A = self._tangent(self.displacement(x, t), c, t)

        def cg(maxiter, x0=None):
            return pcg(apply_A, -R, self.M.apply, x0=x0, rtol=eta, maxiter=maxiter,
                       info=SolveInfo("newton-cg"), raise_on_failure=False)

        try:
            du, info = cg(self.cg_maxiter)
            its, retried = info.iterations, False
            if self.cg_cap == "retry" and not info.converged and not info.failure:
                retried = True
                du, info = cg(CG_RETRY_FACTOR * self.cg_maxiter, du)
                its += info.iterations
        except (FloatingPointError, ValueError) as exc:  # pragma: no cover - defensive
            return None, None, "", f"the linear solve failed: {exc}", False
        stop = ""
        if not info.converged:
            last = info.residuals[-1] if info.residuals else math.nan
            cap = CG_RETRY_FACTOR * self.cg_maxiter if retried else self.cg_maxiter
            how = (f"CG broke down after {info.iterations} iterations ({info.failure})"
                   if info.failure else f"cg_maxiter={self.cg_maxiter} reached" + (
                       f" and again when retried with a cap of {cap}" if retried else ""))
            stop = f"{how} at relative residual {last:.2e} > {eta:.1e}"
            if retried and not info.failure:
                return None, its, stop, (
                    f"CG on the tangent ran to its cap ({stop}; cg_cap='retry'): raise "
                    "cg_maxiter, or see LinearSolveCapWarning for why a tangent CG cannot "
                    "solve"), retried
            if not (last < 0.5):
                return None, its, stop, (
                    f"CG on the tangent failed (relative residual {last:.2e} after "
                    f"{its} iterations: an indefinite or singular tangent — a "
                    "limit point or buckling)"), retried
            if self.cg_cap == "cut" and not info.failure:
                return None, its, stop, (
                    f"CG on the tangent stopped short of its tolerance ({stop}; "
                    "cg_cap='cut')"), retried
        du *= self.free
        return du, its, stop, "", retried

    def _line_search(self, x, du, r, t):
        """Backtracking on ``‖R‖`` (Armijo, halving from α = 1): ``(α, x + α du, R, ‖R‖)``,
        or ``(α, None, None, None)`` once α falls below 1/64 (a stalled search)."""
        alpha = 1.0
        while True:
            xt = x + alpha * du
            Rt, rt = self.residual(xt, t)
            if math.isfinite(rt) and rt <= (1.0 - 1e-4 * alpha) * r:
                return alpha, xt, Rt, rt
            alpha *= 0.5
            if alpha < 1.0 / 64:
                return alpha, None, None, None

    def solve(self, x0, t, dt, *, max_newton: int | None = None, on_iteration=None,
              predicted: bool = False) -> tuple[np.ndarray, NewtonStep]:
        """Newton from the free displacement ``x0`` at path parameter ``t`` (a load step of
        increment ``dt``, for the record), at most ``max_newton`` iterations (default the
        solver's). ``on_iteration(t, i, relres)`` follows every Newton iteration ``i``
        (1-based; the relative residual reached). Returns ``(x, step)``: the converged
        state, or ``x0`` with ``step.converged`` False and the reason. ``predicted``: ``x0``
        is a predicted state (recorded in the step)."""
        max_newton = self.max_newton if max_newton is None else int(max_newton)
        x = x0.copy()
        R, r = self.residual(x, t)
        c = self.c_a + t * self.dc
        ref = max(r, (1.0 - t) * self.fa_norm + t * self.f_norm, abs(c) * self.fol_norm,
                  0.0 if self.extra is None else self.extra.norm(t), 1e-300)
        res, cgits, alphas, stops = [r / ref], [], [], []
        retries, r_prev, eta = 0, None, None

        def done(ok, why=""):
            return (x if ok else x0), NewtonStep(t, dt, res, cgits, alphas, ok, why,
                                                 cg_stops=stops, cg_retries=retries,
                                                 predicted=predicted)

        if not math.isfinite(r):
            return done(False, "the residual is not finite")
        for _ in range(max_newton):
            if r <= self.rtol * ref:
                return done(True)
            eta = forcing_term(self.forcing, r, ref, self.rtol, r_prev, eta)
            du, its, stop, why, retried = self._direction(x, R, eta, c, t)
            retries += retried
            if its is not None:
                cgits.append(its)
                stops.append(stop)
            if why:
                return done(False, why)
            alpha, xt, Rt, rt = self._line_search(x, du, r, t)
            if xt is None:
                if r <= ROUND_OFF * ref:  # nothing left to decrease: round-off level
                    return done(True)
                alphas.append(alpha)
                return done(False, "the line search stalled (no decrease of the residual)")
            alphas.append(alpha)
            r_prev = r
            x, R, r = xt, Rt, rt
            res.append(r / ref)
            if on_iteration is not None:
                on_iteration(t, len(res) - 1, r / ref)
        if r <= self.rtol * ref:
            return done(True)
        return done(False, f"no convergence in max_newton={max_newton} iterations "
                           f"(relative residual {r / ref:.2e} > rtol {self.rtol:.1e})")


def check_load_stepping(load_steps, max_newton, min_step, max_steps) -> None:
    """Validate the load-stepping options of
    :func:`~voxlung.mechanics.nonlinear.solve_nonlinear` (``load_steps`` "auto" or an integer
    ≥ 1, ``max_newton`` and ``max_steps`` integers ≥ 1, ``min_step`` in (0, 1]); InputError
    otherwise."""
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


def forcing_term(forcing: str, r: float, ref: float, rtol: float, r_prev: float | None = None,
                 eta_prev: float | None = None) -> float:
    """The tangent CG's relative tolerance ``η_k`` at a Newton iterate with residual
    ``r = ‖R_k‖`` (``ref`` = ``‖R_ref‖``, Newton's target ``rtol · ref``).

    ``"residual"``: ``min(10⁻², max(0.1 r/ref, 10⁻⁸))``. ``"ew"``: Eisenstat–Walker choice
    2, ``η_k = γ (r/r_prev)^α`` (γ = 0.9, α = 2; ``min(η_max, r/ref)`` at a step's first
    iteration, ``r_prev`` None: a small step starts tighter), with their safeguard
    ``η_k ≥ γ η_{k−1}^α`` where that is above 0.1 (no sudden tightening after a lucky
    step), at most ``η_max`` = 0.1 and at least ``EW_FLOOR · rtol · ref / r`` (the linear
    residual need not go below a tenth of Newton's target).
    """
    if forcing == "residual":
        return min(1e-2, max(0.1 * r / ref, 1e-8))
    if r_prev is None or eta_prev is None or r_prev <= 0.0:
        eta = min(EW_ETA_MAX, r / ref)
    else:
        eta = EW_GAMMA * (r / r_prev) ** EW_ALPHA
        safe = EW_GAMMA * eta_prev ** EW_ALPHA
        if safe > 0.1:
            eta = max(eta, safe)
    return float(min(EW_ETA_MAX, max(eta, EW_FLOOR * rtol * ref / max(r, 1e-300), 1e-14)))


def check_forcing(forcing) -> None:
    """``forcing`` must be one of :data:`FORCING`; InputError otherwise."""
    if not isinstance(forcing, str) or forcing not in FORCING:
        raise InputError(f"forcing must be one of {FORCING}, got {forcing!r}")


def check_cg_cap(cg_cap) -> None:
    """``cg_cap`` must be one of :data:`CG_CAP_POLICIES`; InputError otherwise."""
    if not isinstance(cg_cap, str) or cg_cap not in CG_CAP_POLICIES:
        raise InputError(f"cg_cap must be one of {CG_CAP_POLICIES}, got {cg_cap!r}")


def cg_cap_warning(steps, cg_maxiter: int, rtol: float) -> str:
    """The warning text for accepted ``steps`` (NewtonStep) that used a tangent CG run to its
    cap, or whose last Newton iteration's CG broke down; ``""`` when none did (a breakdown at
    an earlier iteration is only recorded: see the module's notes)."""
    capped = [w for s in steps for w in s.cg_stops if w.startswith(_CAPPED)]
    final = [s.cg_stops[-1] for s in steps if s.final_breakdown]
    if not capped and not final:
        return ""
    n_its = sum(s.newton_iterations for s in steps)
    what = []
    if capped:
        what.append(f"{len(capped)} of {n_its} Newton iterations of the accepted load steps "
                    f"ran the tangent CG to its cap (cg_maxiter={cg_maxiter}) short of its "
                    f"tolerance (first: {capped[0]})")
    if final:
        what.append(f"in {len(final)} accepted load step(s) the last Newton iteration's CG "
                    f"broke down (first: {final[0]}): the tangent next to that equilibrium "
                    "is not positive definite, which may be an unstable equilibrium")
    return ("; ".join(what) + f". The equilibrium meets Newton's rtol={rtol:.1e} (its "
            "residual is checked), but those Newton directions were inexact and the solve "
            "cost more. A tangent CG cannot solve usually means a tangent that is not "
            "symmetric positive definite: a follower pressure on an open surface (its load "
            "stiffness is symmetric only on a closed surface or one closed by symmetry "
            "rollers), or a state near a limit point (St Venant–Kirchhoff softens in "
            "compression). Use pressure='dead' or close the loaded surface, raise "
            "cg_maxiter, or pass cg_cap='cut' to refuse capped steps")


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


def step_growth(newton_iterations: int) -> float:
    """The factor of the next load increment after a converged step of ``auto`` load
    stepping: 2 after a step of at most 4 Newton iterations, else 1."""
    return 2.0 if newton_iterations <= 4 else 1.0


def follow_load(newton: NewtonSolver, x, *, auto, dt, min_step, max_steps, steps, attempts,
                callback=None, on_attempt=None, on_iteration=None, guess=None):
    """Carry the current load segment of ``newton`` from t = 0 to 1 with adaptive steps.

    ``guess``: a predicted free displacement at t = 1 (a warm start, a predictor); the
    first attempt is then the whole segment from it, and when it fails the stepping starts
    from ``x`` at t = 0 as without it (with at most half the segment when ``auto``): the
    last converged state stays an equilibrium.

    ``callback(t, step)`` follows every converged step, ``on_attempt(t_new, step)`` every
    step tried (converged or cut back), ``on_iteration`` every Newton iteration
    (:meth:`NewtonSolver.solve`); the last two for progress notes.

    Returns ``(x, t, why)``: the last converged state and ``why`` = "" on success, else the
    reason the run stops (``x`` at ``t`` < 1 then)."""
    t = 0.0
    deadline = _DEADLINE.get()
    if guess is not None and max_steps >= 1 and (
            deadline is None or time.perf_counter() < deadline[0]):
        t_att = time.perf_counter()
        x_new, rec = newton.solve(guess, 1.0, 1.0, on_iteration=on_iteration, predicted=True)
        rec = dataclasses.replace(rec, elapsed_s=time.perf_counter() - t_att)
        attempts.append(rec)
        if on_attempt is not None:
            on_attempt(1.0, rec)
        if rec.converged:
            steps.append(rec)
            if callback is not None:
                callback(1.0, rec)
            return x_new, 1.0, ""
        if auto:
            dt = min(dt, 0.5)
    while t < 1.0 - 1e-12:
        dt = min(dt, 1.0 - t)
        if len(attempts) >= max_steps:
            return x, t, f"reached max_steps={max_steps} attempts at load factor {t:.4g}"
        if deadline is not None and time.perf_counter() >= deadline[0]:
            return x, t, (f"the time limit of {deadline[1]:g} s (time_limit) ran out at load "
                          f"factor {t:.4g} after {len(attempts)} attempts")
        t_new = 1.0 if abs(t + dt - 1.0) < 1e-12 else t + dt
        t_att = time.perf_counter()
        x_new, rec = newton.solve(x, t_new, dt, on_iteration=on_iteration)
        rec = dataclasses.replace(rec, elapsed_s=time.perf_counter() - t_att)
        attempts.append(rec)
        if on_attempt is not None:
            on_attempt(t_new, rec)
        if rec.converged:
            x, t = x_new, t_new
            steps.append(rec)
            if callback is not None:
                callback(t, rec)
            if auto:
                dt *= step_growth(rec.newton_iterations)
        else:
            dt *= 0.5
            if dt < min_step * (1.0 - 1e-12):
                return x, t, (f"the step from load factor {t:.4g} failed ({rec.reason}) and "
                              f"would need an increment below min_step={min_step:g}")
    return x, 1.0, ""

