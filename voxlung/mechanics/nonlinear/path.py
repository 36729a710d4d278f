"""A quasi-static load path solved at a few Chebyshev nodes and interpolated between them.

A breathing cycle asks for the hyperelastic equilibrium at every output time (50 for a 5 s
period at 0.1 s), but a quasi-static elastic state depends only on the load acting, not on
the time or the way it was reached: the dead loads and the follower pressure on a closed
surface are conservative, so the equilibrium is a function ``u(s)`` of the load alone
(on its stable branch). When every combination of the sequence lies on one line of
load-factor space (pleural pressure alone, or pressure with a constant gravity) the path
has one parameter ``s`` and ``u(s)`` is smooth; :func:`solve_nonlinear_path` then solves
only at Chebyshev–Lobatto nodes of ``s`` (each node from the nearest one solved, by the
adaptive load stepping of :func:`~voxlung.mechanics.nonlinear.solve_nonlinear_sequence`,
warm-started by the polynomial through the nearest solved nodes) and evaluates the
polynomial interpolant at every combination.

**Error control.** The interpolant's Chebyshev coefficients ``c_j`` (from the node values by
the discrete cosine transform) decay fast for a smooth ``u(s)``; the estimate of the
interpolation error is ``|c_{n−1}| + |c_{n−2}|``, the largest over the lung's nodes and
components (mm). Above ``tol_mm`` the nodes are doubled (``n → 2n − 1``, nested, so every
solved node is kept) until the estimate passes or ``max_nodes`` is reached; then every
combination is solved one by one (as :func:`solve_nonlinear_sequence` does), never a
result outside the tolerance. Combinations off one line (a gravity ramp under a changing
pressure) are solved one by one too. The record says which way was taken and why
(:attr:`NonlinearPath.mode`, :attr:`NonlinearPath.reason`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.mechanics.nonlinear.newton import (
    LinearSolveCapWarning,
    cg_cap_warning,
    check_cg_cap,
    check_load_stepping,
    follow_load,
)
from voxlung.mechanics.nonlinear.solve import (
    NonlinearSequence,
    check_patterns,
    newton_solver,
    pattern_paths,
    solve_nonlinear_sequence,
)
from voxlung.mechanics.solvers import check_tolerances

__all__ = ["NonlinearPath", "solve_nonlinear_path", "load_line", "lobatto_nodes",
           "chebyshev_tail"]


@dataclass(frozen=True, eq=False)
class NonlinearPath(NonlinearSequence):
    """A :class:`NonlinearSequence` whose states are interpolated along a one-parameter load
    path from equilibria at a few nodes (see the module).

    Attributes
    ----------
    mode : {"interpolated", "every"}
        ``"interpolated"``: the states are the Chebyshev interpolant; ``"every"``: every
        combination was solved (``reason`` says why).
    reason : str
        Why this mode.
    node_parameters : ndarray (m,)
        The path parameter ``s`` of the solved nodes (ascending; empty for ``"every"``).
    error_estimate_mm : float
        The interpolation-error estimate of the accepted interpolant (mm; 0 for
        ``"every"``).
    tol_mm : float
        The tolerance it was held to.
    """

    mode: str = "every"
    reason: str = ""
    node_parameters: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_estimate_mm: float = 0.0
    tol_mm: float = 0.0

    def summary(self) -> dict:
        return {**super().summary(), "path_mode": self.mode, "path_reason": self.reason,
                "path_nodes": int(self.node_parameters.size),
                "path_error_estimate_mm": self.error_estimate_mm, "path_tol_mm": self.tol_mm}


def load_line(F: np.ndarray, *, rtol: float = 1e-9):
    """Whether the load combinations ``F`` (n, patterns) lie on one line of factor space.

    Returns
    -------
    (origin, direction, s) or None
        ``F[k] ≈ origin + s[k] · direction`` (``direction`` of unit length; all ``s`` zero
        when every combination is the same), or None when the combinations span more than a
        line (the second singular value of the centred combinations above ``rtol`` times
        the first).
    """
    F = np.asarray(F, dtype=np.float64)
    origin = F.mean(axis=0)
    C = F - origin
    _, sv, Vt = np.linalg.svd(C, full_matrices=False)
    scale = max(float(np.abs(F).max()), 1e-300)
    if sv.size == 0 or sv[0] <= 1e-14 * scale * math.sqrt(F.shape[0]):
        return origin, np.eye(F.shape[1])[0], np.zeros(F.shape[0])
    if sv.size > 1 and sv[1] > rtol * sv[0]:
        return None
    d = Vt[0]
    return origin, d, C @ d


def lobatto_nodes(a: float, b: float, n: int) -> np.ndarray:
    """``n`` Chebyshev–Lobatto points of ``[a, b]`` in ascending order (``n ≥ 2``; both ends
    included; the points of ``n`` are among those of ``2n − 1``)."""
    j = np.arange(n)
    return 0.5 * (a + b) - 0.5 * (b - a) * np.cos(np.pi * j / (n - 1))


def chebyshev_tail(values: np.ndarray) -> float:
    """``|c_{n−1}| + |c_{n−2}|`` of the Chebyshev interpolant through ``values`` (n, …) at the
    ascending Lobatto points of :func:`lobatto_nodes`: the largest over the trailing axes."""
    v = np.asarray(values, dtype=np.float64)
    n = v.shape[0]
    if n < 3:
        return math.inf
    j = np.arange(n)
    # ascending points x_j = −cos(πj/(n−1)) = cos(π(n−1−j)/(n−1)): reverse to the usual order
    vv = v[::-1].reshape(n, -1)
    w = np.ones(n)
    w[0] = w[-1] = 0.5
    tail = 0.0
    for k in (n - 1, n - 2):
        c = (2.0 / (n - 1)) * ((w * np.cos(np.pi * k * j / (n - 1)))[:, None] * vv).sum(0)
        if k == n - 1:
            c *= 0.5
        tail = tail + np.abs(c)
    return float(np.max(tail)) if tail.size else 0.0


def _lagrange_matrix(nodes: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Barycentric Lagrange basis ``L`` (len(s), len(nodes)) of the Lobatto ``nodes``."""
    n = nodes.size
    w = (-1.0) ** np.arange(n)
    w[0] *= 0.5
    w[-1] *= 0.5
    d = s[:, None] - nodes[None, :]
    hit = np.isclose(d, 0.0, rtol=0.0, atol=1e-13 * max(np.ptp(nodes), 1e-300))
    d = np.where(hit, 1.0, d)
    q = w / d
    L = q / q.sum(axis=1, keepdims=True)
    rows = hit.any(axis=1)
    L[rows] = hit[rows].astype(np.float64)
    return L


def _predict(states: dict, sv: float, order: int = 3):
    """The state at ``sv`` predicted by the polynomial through the (up to) ``order`` solved
    nodes nearest to it (kernel units), None before two nodes are solved: a warm start for
    Newton (:func:`~voxlung.mechanics.nonlinear.newton.follow_load`'s ``guess``)."""
    if len(states) < 2:
        return None
    near = sorted(states, key=lambda q: abs(q - sv))[:order]
    out = 0.0
    for i, qi in enumerate(near):
        li = 1.0
        for j, qj in enumerate(near):
            if j != i:
                li *= (sv - qj) / (qi - qj)
        out = out + li * states[qi]
    return out


def solve_nonlinear_path(systems: dict, factors: dict, *, tol_mm: float = 0.01,
                         nodes: int = 5, max_nodes: int = 17, rtol: float = 1e-8,
                         max_newton: int = 12, min_step: float = 1.0 / 64,
                         max_steps: int = 100, method: str = "gmg", cg_maxiter: int = 500,
                         follower: str | None = None, progress: Callable | None = None,
                         newton_progress: Callable | None = None,
                         cg_cap: str = "retry", forcing: str = "ew",
                         law: str = "svk") -> NonlinearPath:
    """The equilibria of :func:`~voxlung.mechanics.nonlinear.solve_nonlinear_sequence`
    (same arguments, same result) from a few nodes of the load path where that path is one
    line of load-factor space, interpolated to within ``tol_mm`` (see the module).

    Parameters
    ----------
    systems, factors, rtol, max_newton, min_step, max_steps, method, cg_maxiter, follower,
    progress, newton_progress, cg_cap, forcing, law
        As :func:`solve_nonlinear_sequence`. While nodes are solved, ``progress.node(k, n,
        t, step)`` is called instead where ``progress`` has that method (``k`` the nodes
        solved so far, ``n`` the nodes of the current interpolant), else ``progress`` itself
        with those arguments.
    tol_mm : float
        Interpolation-error estimate to reach, mm (> 0). The default 0.01 mm is a tenth of
        the registration noise the chain assumes and far below the lattice's own error.
    nodes : int
        Lobatto nodes to start with (≥ 3).
    max_nodes : int
        The most nodes before every combination is solved instead.

    Returns
    -------
    NonlinearPath
        The states at every combination (``nodal_displacement`` (n, …, 3), mm, LPS),
        ``steps``/``attempts`` per solved node (``mode="interpolated"``) or per combination.

    Raises
    ------
    NonlinearConvergenceError
        A node (or combination) cannot be reached.
    InputError
        Bad tolerances or node counts.
    """
    _check_path_options(tol_mm, nodes, max_nodes)
    rtol, _ = check_tolerances(rtol, 1)
    check_load_stepping("auto", max_newton, min_step, max_steps)
    check_cg_cap(cg_cap)
    t0 = time.perf_counter()
    names, fac, n_t = check_patterns(systems, factors, follower)
    kw = dict(rtol=rtol, max_newton=max_newton, min_step=min_step, max_steps=max_steps,
              method=method, cg_maxiter=cg_maxiter, follower=follower, cg_cap=cg_cap,
              forcing=forcing, law=law)
    line = load_line(np.stack([fac[n] for n in names], axis=1))

    def every(why):
        seq = solve_nonlinear_sequence(systems, factors, progress=progress,
                                       newton_progress=newton_progress, **kw)
        return NonlinearPath(seq.nodal_displacement, seq.steps, seq.attempts, seq.system,
                             time.perf_counter() - t0, seq.volume_change_ml, seq.warnings,
                             mode="every", reason=why, tol_mm=float(tol_mm))

    if line is None:
        return every("the load combinations do not lie on one line of load-factor space "
                     "(e.g. gravity ramped under a changing pressure): each is solved")
    s = line[2]
    distinct = np.unique(np.round(s, 12)).size
    if distinct <= nodes:
        return every(f"{distinct} distinct load combination(s), no more than the "
                     f"{nodes} nodes an interpolant needs: each is solved")
    path = _PathNodes(systems, names, line, kw, progress, newton_progress)
    n = int(nodes)
    while True:
        ss, V, est = path.interpolant(n)
        if est <= tol_mm:
            break
        if 2 * n - 1 > max_nodes or 2 * n - 1 >= distinct:
            return every(f"the interpolant of {n} nodes is off by an estimated {est:.3g} mm "
                         f"> tol_mm={tol_mm:g} and {2 * n - 1} nodes would exceed max_nodes="
                         f"{max_nodes} or the {distinct} distinct combinations: each is solved")
        n = 2 * n - 1
    U = (_lagrange_matrix(ss, s) @ V.reshape(n, -1)).reshape((n_t,) + V.shape[1:])
    warned = cg_cap_warning([st for per in path.steps for st in per], cg_maxiter, rtol)
    if warned:
        warnings.warn(warned, LinearSolveCapWarning, stacklevel=2)
    first = systems[names[0]]
    units = first.units
    return NonlinearPath(first.grid.vector_to_world(units.displacement_to_mm(U)),
                         tuple(path.steps), tuple(path.attempts), first,
                         time.perf_counter() - t0, path.volume_change_ml(U),
                         (warned,) if warned else (), mode="interpolated",
                         reason=f"one-parameter load path: {n} Chebyshev nodes for {n_t} "
                                f"combinations, estimated error {est:.2g} mm ≤ {tol_mm:g} mm",
                         node_parameters=np.asarray(ss), error_estimate_mm=float(est),
                         tol_mm=float(tol_mm))


def _check_path_options(tol_mm, nodes, max_nodes) -> None:
    if not (isinstance(tol_mm, (int, float)) and math.isfinite(tol_mm) and tol_mm > 0):
        raise InputError(f"tol_mm must be a positive number of mm, got {tol_mm!r}")
    if int(nodes) != nodes or nodes < 3 or int(max_nodes) != max_nodes or max_nodes < nodes:
        raise InputError(f"nodes must be an integer ≥ 3 and max_nodes ≥ nodes, got "
                         f"nodes={nodes!r}, max_nodes={max_nodes!r}")


class _PathNodes:
    """The equilibria at nodes ``s`` of a load line ``origin + s · direction`` (kernel
    units): the node nearest the unloaded state is reached from rest, every other from its
    nearest solved neighbour, warm-started by :func:`_predict`."""

    def __init__(self, systems, names, line, kw, progress, newton_progress):
        self.names, (self.origin, self.d, s) = names, line
        self.a, self.b = float(s.min()), float(s.max())
        self.kw, self.progress, self.newton_progress = kw, progress, newton_progress
        first = systems[names[0]]
        follower = kw["follower"]
        self.newton = newton_solver(
            first, None if follower is None else systems[follower], method=kw["method"],
            rtol=kw["rtol"], max_newton=kw["max_newton"], cg_maxiter=kw["cg_maxiter"],
            cg_cap=kw["cg_cap"], forcing=kw["forcing"], law=kw["law"])
        self.loads, self.pres = pattern_paths(systems, names, self.newton, follower)
        self.op, self.units = first.operator, first.units
        self.s_rest = float(np.clip(-(self.origin @ self.d), self.a, self.b))
        self.solved: dict[float, tuple] = {}  # s → (x, f, uD, c)
        self.states: dict[float, np.ndarray] = {}
        self.steps, self.attempts = [], []

    def combo(self, sv):
        """Dead load, prescribed values and follower factor at ``s = sv``."""
        f = self.origin + sv * self.d
        fk = sum(f[i] * self.loads[n] for i, n in enumerate(self.names))
        uk = sum(f[i] * self.pres[n] for i, n in enumerate(self.names))
        fol = self.kw["follower"]
        ck = 0.0 if self.newton.follower is None else float(f[self.names.index(fol)])
        return fk, uk, ck

    def solve(self, sv: float, n: int) -> None:
        """Reach the node ``sv`` (of an ``n``-node interpolant)."""
        zero = np.zeros(self.op.shape)
        if self.solved:
            x, f0, u0, c0 = self.solved[min(self.solved, key=lambda q: abs(q - sv))]
        else:
            x, f0, u0, c0 = zero, zero, zero, 0.0
        fk, uk, ck = self.combo(sv)
        newton, progress, kw = self.newton, self.progress, self.kw
        newton.segment(f0, fk, u0, uk, c0, ck)
        steps, attempts = [], []
        k = len(self.solved)
        start = getattr(progress, "node_start", None)
        if start is not None:
            start(k, n)
        guess = _predict(self.states, sv)
        if guess is not None:
            guess = (guess - uk) * newton.free
        note = getattr(progress, "node", progress)
        cb = None if note is None else (lambda t, rec: note(k, n, t, rec))
        it = None if self.newton_progress is None else (
            lambda t, i, rr: self.newton_progress(k, t, i, rr))
        x, t, why = follow_load(newton, x, auto=True, dt=1.0, min_step=kw["min_step"],
                                max_steps=kw["max_steps"], steps=steps, attempts=attempts,
                                on_attempt=cb, on_iteration=it, guess=guess)
        self.steps.append(tuple(steps))
        self.attempts.append(tuple(attempts))
        if why:
            loads = dict(zip(self.names, (self.origin + sv * self.d).round(6).tolist(),
                             strict=True))
            raise NonlinearConvergenceError(
                f"nonlinear load path stopped at the node s = {sv:.4g} (load factors "
                f"{loads}): {why}", [r for a_ in attempts for r in a_.residuals],
                load_factor=t, attempts=tuple(attempts))
        self.solved[sv] = (x, fk, uk, ck)
        self.states[sv] = newton.displacement(x, 1.0) * self.op.active[..., None]

    def interpolant(self, n: int):
        """Solve the ``n`` Lobatto nodes not solved yet: ``(nodes, states (n, …), error
        estimate in mm)``."""
        ss = lobatto_nodes(self.a, self.b, n)
        tol = 1e-12 * max(self.b - self.a, 1e-300)
        for sv in sorted(ss, key=lambda q: abs(q - self.s_rest)):
            if not any(abs(sv - q) <= tol for q in self.solved):
                self.solve(float(sv), n)
        keys = [min(self.solved, key=lambda q, v=v: abs(q - v)) for v in ss]
        V = np.stack([self.states[q] for q in keys])
        return ss, V, chebyshev_tail(V) * float(self.units.displacement_to_mm(1.0))

    def volume_change_ml(self, U):
        """The enclosed volume change of the follower faces at each state of ``U`` (mL), or
        None without a follower pattern."""
        fol = self.newton.follower
        if fol is None:
            return None
        ml = 1000.0 * self.units.length_per_mm ** 3
        V0 = fol.volume(np.zeros(self.op.shape))
        return np.array([(fol.volume(u) - V0) / ml for u in U])
