"""Solving the hyperelastic problem (``law="svk"`` or ``"neo-hookean"``): one load
(:func:`solve_nonlinear`) or a sequence of load combinations each reached from the previous
equilibrium (:func:`solve_nonlinear_sequence`), with their results
(:class:`NonlinearSolution`, :class:`NonlinearSequence`).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.mechanics.nonlinear.follower import FollowerPressure
from voxlung.mechanics.nonlinear.laws import check_law, hyperelastic_operator
from voxlung.mechanics.nonlinear.newton import (
    LinearSolveCapWarning,
    NewtonSolver,
    cg_cap_warning,
    check_cg_cap,
    check_load_stepping,
    follow_load,
)
from voxlung.mechanics.problem import DiscreteSystem, MechanicsProblem, StaticSolution
from voxlung.mechanics.solvers import SolveInfo, check_tolerances

__all__ = ["NonlinearSolution", "solve_nonlinear", "NonlinearSequence",
           "solve_nonlinear_sequence"]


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
    warnings : tuple of str
        What the solve warned about
        (:class:`~voxlung.mechanics.nonlinear.newton.LinearSolveCapWarning`: accepted
        steps whose tangent CG stopped short of its tolerance), also in :meth:`summary`.
    """

    load_factor: float = 1.0
    steps: tuple = ()
    attempts: tuple = ()
    elapsed_s: float = 0.0
    warnings: tuple = ()
    #: CG iterations of the linear solve of ``predictor="linear"`` (0 without)
    predictor_cg_iterations: int = 0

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

    @property
    def cg_capped(self) -> int:
        """Newton iterations of the accepted steps whose tangent CG ran to its cap
        (inexact directions; :attr:`warnings` says so)."""
        return sum(s.cg_capped for s in self.steps)

    @property
    def cg_breakdowns(self) -> int:
        """Newton iterations of the accepted steps whose tangent CG broke down."""
        return sum(s.cg_breakdowns for s in self.steps)

    @property
    def cg_retries(self) -> int:
        """Newton iterations (all attempts) whose capped CG was solved again with a larger
        cap (``cg_cap="retry"``)."""
        return sum(s.cg_retries for s in self.attempts)

    @property
    def cg_cap_cuts(self) -> int:
        """Attempts that failed because the tangent CG ran to its cap (cut back)."""
        return _cap_cuts(self.attempts)

    def summary(self) -> dict:
        m = self.magnitude_box()[self.system.mask]
        return {"max_displacement_mm": float(m.max()) if m.size else 0.0,
                "load_factor": self.load_factor, "load_steps": len(self.steps),
                "cut_backs": self.cut_backs, "newton_iterations": self.newton_iterations,
                "cg_iterations": self.cg_iterations, "cg_capped": self.cg_capped,
                "cg_breakdowns": self.cg_breakdowns, "cg_retries": self.cg_retries,
                "cg_cap_cuts": self.cg_cap_cuts,
                "predictor_cg_iterations": self.predictor_cg_iterations,
                "elapsed_s": self.elapsed_s,
                "reaction_total_N": self.reaction_total.tolist(),
                "warnings": list(self.warnings)}



def _cap_cuts(attempts) -> int:
    return sum(not a.converged and ("ran to its cap" in a.reason or "cg_cap='cut'" in a.reason)
               for a in attempts)


def solve_nonlinear(problem: MechanicsProblem, *, load_steps: int | str = "auto",
                    rtol: float = 1e-10, max_newton: int = 12, min_step: float = 1.0 / 256,
                    max_steps: int = 200, method: str = "gmg", cg_maxiter: int = 500,
                    progress: bool | Callable = False, engine: str = "numba",
                    pressure: str = "dead", system: DiscreteSystem | None = None,
                    cg_cap: str = "retry", x0=None, predictor: str | None = None,
                    forcing: str = "ew", law: str = "svk") -> NonlinearSolution:
    """Solve ``problem`` with total-Lagrangian hyperelasticity (St Venant–Kirchhoff by
    default, or the compressible neo-Hookean law).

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
    cg_cap : {"retry", "warn", "cut"}
        A tangent CG that runs to ``cg_maxiter`` short of its tolerance: ``"retry"``
        (default) solves that Newton iteration again with a 4× larger cap (counted in
        ``summary()["cg_retries"]``) and, if that is capped too, fails the attempt so the
        load step is cut back (``summary()["cg_cap_cuts"]``; a step that cannot be cut
        further raises NonlinearConvergenceError naming the cap); ``"warn"`` uses a capped
        direction below a relative residual of 0.5 as an inexact Newton direction — a step
        is still accepted only when Newton's residual meets ``rtol`` — and warns
        (:class:`~voxlung.mechanics.nonlinear.newton.LinearSolveCapWarning`, recorded in
        ``.warnings`` and ``summary()``); ``"cut"`` fails that attempt at once.
    x0 : ndarray or StaticSolution, optional
        A warm start: a nodal displacement (mm, LPS) on the cropped node lattice or the
        input grid's (as :meth:`DiscreteSystem.x0_from
        <voxlung.mechanics.DiscreteSystem.x0_from>`; its prescribed values are replaced by
        the problem's). The first attempt is the full load from it; when that fails the
        load stepping starts from the unloaded state.
    predictor : {None, "linear"}
        ``"linear"``: ``x0`` is the linear-elastic solution of the same problem (one
        multigrid solve with the preconditioner Newton uses anyway; not with ``x0``).
    forcing : {"ew", "residual"}
        The tangent CG's tolerance per Newton iteration
        (:func:`~voxlung.mechanics.nonlinear.newton.forcing_term`): Eisenstat–Walker
        (default; fewer CG iterations) or the residual rule of earlier versions.
    law : {"svk", "neo-hookean"}
        The hyperelastic law (:data:`~voxlung.mechanics.nonlinear.laws.LAWS`): St
        Venant–Kirchhoff (default: it carries the project's breathing and inverse cases,
        but has a limit point in compression) or the compressible neo-Hookean law (no
        compressive limit point, but an inflation instability under follower suction on
        the phantom's 400 mL breath: see :mod:`voxlung.mechanics.nonlinear`).

    Returns
    -------
    NonlinearSolution
        Displacements like :class:`~voxlung.mechanics.StaticSolution` (mm, LPS) and the
        Newton record per step.

    Warns
    -----
    LinearSolveCapWarning
        Accepted steps used tangent CG solves that hit ``cg_maxiter`` (``cg_cap="warn"``),
        or whose last Newton iteration's CG broke down (an indefinite tangent next to the
        equilibrium).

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
    check_load_stepping(load_steps, max_newton, min_step, max_steps)
    if pressure not in ("dead", "follower"):
        raise InputError(f"pressure must be 'dead' or 'follower', got {pressure!r}")
    check_cg_cap(cg_cap)
    if predictor not in (None, "linear"):
        raise InputError(f"predictor must be None or 'linear', got {predictor!r}")
    if predictor is not None and x0 is not None:
        raise InputError("give x0 or predictor, not both")
    check_law(law)
    t0 = time.perf_counter()
    sys_ = problem.discretise() if system is None else system
    guess = None if x0 is None else sys_.x0_from(x0)
    lin = sys_.solver(method)
    newton = newton_solver(sys_, sys_ if pressure == "follower" else None, method=method,
                     engine=engine, rtol=rtol, max_newton=max_newton, cg_maxiter=cg_maxiter,
                     cg_cap=cg_cap, forcing=forcing, solver=lin, law=law)
    n_pred = 0
    if predictor == "linear":  # the free part of the linear solution, kernel units
        guess, info = lin.solve(sys_.rhs, rtol=1e-6, maxiter=cg_maxiter,
                                raise_on_failure=False)  # only a guess: Newton checks it
        n_pred = info.iterations
        guess = guess if np.all(np.isfinite(guess)) else None
    del lin
    auto = load_steps == "auto"
    steps, attempts = [], []
    cb, bar = _progress(progress)
    try:
        x, t, why = follow_load(newton, np.zeros(sys_.operator.shape), auto=auto,
                                dt=1.0 if auto else 1.0 / int(load_steps), min_step=min_step,
                                max_steps=max_steps, steps=steps, attempts=attempts,
                                callback=cb, guess=guess)
    finally:
        if bar is not None:
            bar.close()
    if why:
        raise _stop(why, sys_, newton, x, t, steps, attempts, t0)
    sol = dataclasses.replace(_solution(sys_, newton, x, t, steps, attempts, t0),
                              predictor_cg_iterations=n_pred)
    for w in sol.warnings:
        warnings.warn(w, LinearSolveCapWarning, stacklevel=2)
    return sol


def newton_solver(system: DiscreteSystem, follower_system: DiscreteSystem | None, *, method, rtol,
            max_newton, cg_maxiter, engine="numba", cg_cap="retry", forcing="ew",
            solver=None, law="svk") -> NewtonSolver:
    """The Newton solver of ``system``: the operator of ``law``, the linear preconditioner
    ``method`` built once (that of ``solver`` when given), and the follower pressures of
    ``follower_system`` (None: every load dead; a system without pressures: none
    follows)."""
    svk = hyperelastic_operator(system.operator, law, engine=engine)
    M = (system.solver(method) if solver is None else solver).preconditioner
    fol = None if follower_system is None else FollowerPressure(follower_system,
                                                                engine=engine)
    fol = None if fol is None or fol.empty else fol
    return NewtonSolver(system, svk, M, rtol=rtol, max_newton=max_newton,
                        cg_maxiter=cg_maxiter, follower=fol, cg_cap=cg_cap, forcing=forcing)


def _stop(why, sys_, newton, x, t, steps, attempts, t0):
    last = _solution(sys_, newton, x, t, steps, attempts, t0)
    history = [r for s in attempts for r in s.residuals]
    hint = ("check for a physical limit point (St Venant–Kirchhoff softens in compression: "
            "a uniaxial dead load above E/(3√3) has no equilibrium; law='neo-hookean' has "
            "no such limit)" if newton.svk.law == "svk" else
            "check for inverted voxels (J ≤ 0, where the neo-Hookean law is undefined) or a "
            "structural instability such as buckling")
    return NonlinearConvergenceError(
        f"nonlinear solve stopped: {why}. The last converged state (load factor {t:.4g}) is "
        f"in .last_converged. Try more load steps, a smaller load, a larger max_newton, or "
        f"{hint}", history,
        last_converged=last, load_factor=t, attempts=tuple(attempts))


def _solution(sys_: DiscreteSystem, newton: NewtonSolver, x, t, steps, attempts,
              t0) -> NonlinearSolution:
    svk = newton.svk
    info = SolveInfo("svk-newton", iterations=sum(s.newton_iterations for s in attempts),
                     converged=bool(steps) or t == 0.0,
                     residuals=[r for s in steps for r in s.residuals], rtol=newton.rtol)
    # DiscreteSystem.solution adds the full prescribed values: hand it u − u_D
    u = newton.displacement(x, t)
    base = sys_.solution(u - (0.0 if sys_.prescribed is None else sys_.prescribed), info)
    op = sys_.operator
    idx = np.flatnonzero(sys_.constrained)
    f = svk.force(u)
    if newton.follower is not None:  # the constrained part of the pressure follows too
        f -= t * (newton.follower.force(u) - newton.follower.force(np.zeros_like(u)))
    nodes, forces = sys_.node_forces(idx, f.reshape(-1)[idx] - t * sys_.constrained_load)
    del f
    units, grid = sys_.units, sys_.grid
    support = np.zeros(3)
    if op.has_springs:
        support = grid.vector_to_world(units.force_to_newton(
            -op.spring_force(u)).reshape(-1, 3).sum(0))
    fields = {f_.name: getattr(base, f_.name) for f_ in dataclasses.fields(StaticSolution)}
    fields.update(reaction_nodes=nodes, reaction_forces=forces, support_force_total=support,
                  applied_load_total=t * base.applied_load_total)
    warned = cg_cap_warning(steps, newton.cg_maxiter, newton.rtol)
    return NonlinearSolution(**fields, load_factor=float(t), steps=tuple(steps),
                             attempts=tuple(attempts), elapsed_s=time.perf_counter() - t0,
                             warnings=(warned,) if warned else ())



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
    #: what the solve warned about (:class:`LinearSolveCapWarning` of
    #: :mod:`~voxlung.mechanics.nonlinear.newton`), also in :meth:`summary`
    warnings: tuple = ()

    @property
    def newton_iterations(self) -> int:
        return sum(a.newton_iterations for per in self.attempts for a in per)

    @property
    def cg_iterations(self) -> int:
        return sum(sum(a.cg_iterations) for per in self.attempts for a in per)

    @property
    def cut_backs(self) -> int:
        return sum(not a.converged for per in self.attempts for a in per)

    @property
    def cg_capped(self) -> int:
        """Newton iterations of the accepted steps whose tangent CG ran to its cap."""
        return sum(s.cg_capped for per in self.steps for s in per)

    @property
    def cg_breakdowns(self) -> int:
        """Newton iterations of the accepted steps whose tangent CG broke down."""
        return sum(s.cg_breakdowns for per in self.steps for s in per)

    def displacement(self, k: int) -> np.ndarray:
        """u at voxel centres for combination ``k``, ``grid.shape + (3,)``, mm, LPS."""
        return self.system.voxel_centres(self.nodal_displacement[k])

    def summary(self) -> dict:
        return {"states": int(self.nodal_displacement.shape[0]),
                "newton_iterations": self.newton_iterations,
                "cg_iterations": self.cg_iterations, "cut_backs": self.cut_backs,
                "cg_capped": self.cg_capped, "cg_breakdowns": self.cg_breakdowns,
                "cg_retries": sum(a.cg_retries for per in self.attempts for a in per),
                "cg_cap_cuts": sum(_cap_cuts(per) for per in self.attempts),
                "elapsed_s": self.elapsed_s, "warnings": list(self.warnings)}



def solve_nonlinear_sequence(systems: dict, factors: dict, *, rtol: float = 1e-8,
                             max_newton: int = 12, min_step: float = 1.0 / 64,
                             max_steps: int = 100, method: str = "gmg",
                             cg_maxiter: int = 500, follower: str | None = None,
                             progress: Callable | None = None,
                             newton_progress: Callable | None = None,
                             cg_cap: str = "retry", predictor: str | None = None,
                             forcing: str = "ew", law: str = "svk"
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
    progress : callable, optional
        ``progress(k, n, t, step)`` after every load step tried: combination ``k`` of ``n``
        (0-based), the load factor ``t`` tried within it (1 and ``step.converged``: the
        combination is reached), the :class:`~voxlung.mechanics.nonlinear.newton.NewtonStep`
        (its Newton iterations; not converged: the step is cut back).
    newton_progress : callable, optional
        ``newton_progress(k, t, i, relres)`` after every Newton iteration ``i`` of a load
        step at load factor ``t`` of combination ``k`` (relres: the relative residual).
    cg_cap : {"retry", "warn", "cut"}
        As :func:`solve_nonlinear` (a warning recorded in ``.warnings`` and ``summary()``).
    predictor : {None, "secant"}
        ``"secant"``: each combination's first attempt starts from the linear
        extrapolation of the two previous equilibria, ``u_{k−1} + s (u_{k−1} − u_{k−2})``
        (``s`` the projection of the factor increment on the previous one; the unloaded
        state before the first), and falls back to the load stepping from ``u_{k−1}`` when
        it fails. None: from ``u_{k−1}``.
    forcing : {"ew", "residual"}
        As :func:`solve_nonlinear`.
    law : {"svk", "neo-hookean"}
        The hyperelastic law, as :func:`solve_nonlinear`.

    Warns
    -----
    LinearSolveCapWarning
        Accepted steps used tangent CG solves that hit ``cg_maxiter`` (``cg_cap="warn"``),
        or whose last Newton iteration's CG broke down (an indefinite tangent next to the
        equilibrium).

    Raises
    ------
    NonlinearConvergenceError
        A combination cannot be reached; ``.last_converged`` is the sequence up to the last
        reached combination, ``.load_factor`` the fraction of the failed segment reached.
    """
    rtol, _ = check_tolerances(rtol, 1)
    check_load_stepping("auto", max_newton, min_step, max_steps)
    check_cg_cap(cg_cap)
    if predictor not in (None, "secant"):
        raise InputError(f"predictor must be None or 'secant', got {predictor!r}")
    check_law(law)
    t0 = time.perf_counter()
    names, fac, n_t = check_patterns(systems, factors, follower)
    first = systems[names[0]]
    op = first.operator
    newton = newton_solver(first, None if follower is None else systems[follower], method=method,
                     rtol=rtol, max_newton=max_newton, cg_maxiter=cg_maxiter, cg_cap=cg_cap,
                     forcing=forcing, law=law)
    fol = newton.follower
    loads, pres = pattern_paths(systems, names, newton, follower)
    units, grid = first.units, first.grid
    U = np.empty((n_t,) + op.shape)
    dV = None if fol is None else np.zeros(n_t)
    V0 = 0.0 if fol is None else fol.volume(np.zeros(op.shape))
    ml = 1000.0 * units.length_per_mm ** 3  # kernel length³ per mL
    x = np.zeros(op.shape)
    f_prev, uD_prev, c_prev = np.zeros(op.shape), np.zeros(op.shape), 0.0
    all_steps, all_attempts = [], []
    for k in range(n_t):
        f_k = sum(fac[n][k] * loads[n] for n in names)
        uD_k = sum(fac[n][k] * pres[n] for n in names)
        c_k = 0.0 if fol is None else float(fac[follower][k])
        newton.segment(f_prev, f_k, uD_prev, uD_k, c_prev, c_k)
        steps, attempts = [], []
        cb = None if progress is None else (
            lambda t, rec, k=k: progress(k, n_t, t, rec))
        it = None if newton_progress is None else (
            lambda t, i, rr, k=k: newton_progress(k, t, i, rr))
        guess = None
        if predictor == "secant":
            guess = _secant(U, k, fac, names, newton.free, uD_k)
        x, t, why = follow_load(newton, x, auto=True, dt=1.0, min_step=min_step,
                                max_steps=max_steps, steps=steps, attempts=attempts,
                                on_attempt=cb, on_iteration=it, guess=guess)
        all_steps.append(tuple(steps))
        all_attempts.append(tuple(attempts))
        if why:
            warned = cg_cap_warning([s for per in all_steps[:k] for s in per], cg_maxiter, rtol)
            part = NonlinearSequence(
                grid.vector_to_world(units.displacement_to_mm(U[:k])), tuple(all_steps[:k]),
                tuple(all_attempts), first, time.perf_counter() - t0,
                warnings=(warned,) if warned else ())
            raise NonlinearConvergenceError(
                f"nonlinear sequence stopped at combination {k} of {n_t}: {why}. The states "
                f"reached are in .last_converged", [r for a in attempts for r in a.residuals],
                last_converged=part, load_factor=t, attempts=tuple(attempts))
        U[k] = newton.displacement(x, 1.0) * op.active[..., None]
        if dV is not None:
            dV[k] = (fol.volume(U[k]) - V0) / ml
        f_prev, uD_prev, c_prev = f_k, uD_k, c_k
    warned = cg_cap_warning([s for per in all_steps for s in per], cg_maxiter, rtol)
    if warned:
        warnings.warn(warned, LinearSolveCapWarning, stacklevel=2)
    return NonlinearSequence(grid.vector_to_world(units.displacement_to_mm(U)),
                             tuple(all_steps), tuple(all_attempts), first,
                             time.perf_counter() - t0, dV, (warned,) if warned else ())


def _secant(U, k, fac, names, free, uD_k):
    """The free part at the end of combination ``k`` of ``u_{k−1} + s (u_{k−1} − u_{k−2})``
    (kernel units; ``u_{−1}`` = 0 at zero factors), ``s`` the factor increment ``k`` projected
    on increment ``k − 1``; None for the first combination or a zero previous increment."""
    if k < 1:
        return None
    phi = np.array([[fac[n][j] if j >= 0 else 0.0 for n in names] for j in (k - 2, k - 1, k)])
    d_prev, d_new = phi[1] - phi[0], phi[2] - phi[1]
    den = float(d_prev @ d_prev)
    if den == 0.0:
        return None
    s = float(d_new @ d_prev) / den
    u_prev2 = U[k - 2] if k >= 2 else 0.0
    return (U[k - 1] + s * (U[k - 1] - u_prev2) - uD_k) * free


def check_patterns(systems: dict, factors: dict, follower: str | None):
    """The load patterns of a sequence share one operator and have one finite factor per
    combination: ``(names, factors as float arrays, number of combinations)``."""
    if not systems or set(systems) != set(factors):
        raise InputError("systems and factors must name the same load patterns")
    names = list(systems)
    op = systems[names[0]].operator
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
    return names, fac, n_t


def pattern_paths(systems: dict, names: list, newton: NewtonSolver, follower: str | None):
    """Each pattern's dead free-DOF load (the follower pattern's without its reference
    pressure, which follows) and prescribed values at unit factor: ``(loads, prescribed)``."""
    op = systems[names[0]].operator
    free, fol = newton.free, newton.follower
    loads = {n: systems[n].load * free for n in names}
    if fol is not None:
        loads[follower] = loads[follower] - fol.force(np.zeros(op.shape)) * free
    pres = {n: (np.zeros(op.shape) if systems[n].prescribed is None
                else np.asarray(systems[n].prescribed)) for n in names}
    return loads, pres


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

