"""The only places where the solver benchmark touches voxlung's mechanics API.

Written against today's public surface — the :class:`MechanicsProblem`
constructor, :meth:`MechanicsProblem.system`, :class:`GeometricMultigrid` and
:func:`voxlung.mechanics.solvers.solve_operator` — and kept in this one small
module so that the frozen-declaration API of issue 7 (``discretise()``,
``dataclasses.replace``, a preconditioner registry with ``build(operator)``)
is adopted by editing these functions only:

* :func:`make_problem`        ``MechanicsProblem(**inputs)`` (a fresh declaration per repeat;
  no private cache is ever reset),
* :func:`discretise`          ``problem.system()`` → ``problem.discretise(storage=)``,
* :func:`default_storage`     the storage ``problem.solve()`` picks (``auto_storage``),
* :func:`build_gmg` / :func:`update_gmg`   GMG with named ``mg_options``; an option this
  version does not know is reported as :class:`Unsupported`, not raised,
* :func:`build_amg`           pyamg smoothed aggregation, same settings as ``solve_operator``,
* :func:`solve`               PCG through ``solve_operator`` with a given preconditioner,
* :func:`nodal_mm`            kernel-unit solution → nodal displacement in mm.
"""

from __future__ import annotations

import inspect
import time

import numpy as np

from voxlung.mechanics.multigrid import GeometricMultigrid
from voxlung.mechanics.problem import MechanicsProblem
from voxlung.mechanics.solvers import pcg, rigid_modes_compressed, solve_operator

#: option values that equal what a GMG without that option does (so the named
#: variant stays comparable before and after the option exists)
IMPLICIT_MG_OPTIONS = {"coarsening": "box"}


class Unsupported(Exception):
    """A GMG variant whose options this voxlung version does not accept."""


def make_problem(inputs: dict) -> MechanicsProblem:
    """A fresh problem declaration from the loaded inputs (keyword arguments)."""
    return MechanicsProblem(**inputs)


def discretise(problem: MechanicsProblem, storage: str = "box"):
    """``(operator, rhs, prescribed_values_or_None)`` in kernel units (a fresh system, in
    ``storage``: ``"box"`` or ``"compact"``, the latter's arrays over active nodes)."""
    s = problem.discretise() if storage == "box" else problem.discretise(storage=storage)
    return s.operator, s.rhs, s.prescribed


def default_storage(problem: MechanicsProblem, mg_options: dict | None = None) -> str:
    """The storage ``problem.solve(method="gmg", mg_options=...)`` discretises in."""
    if not hasattr(problem, "auto_storage"):  # a voxlung before compact systems
        return "box"
    return problem.auto_storage("gmg", mg_options)


def _gmg_parameters() -> set:
    return set(inspect.signature(GeometricMultigrid.__init__).parameters) - {"self", "op"}



def effective_mg_options(mg_options: dict | None) -> tuple[dict, str | None]:
    """Drop options whose value is the implicit behaviour of a GMG lacking them."""
    opts = dict(mg_options or {})
    known = _gmg_parameters()
    notes = []
    for k, v in IMPLICIT_MG_OPTIONS.items():
        if k in opts and k not in known and opts[k] == v:
            del opts[k]
            notes.append(f"{k}={v!r} is what this GMG does (it has no {k!r} option)")
    return opts, "; ".join(notes) or None


def build_gmg(op, mg_options: dict | None):
    """The GMG preconditioner of the registry (``build("gmg", op, **mg_options)``);
    :class:`Unsupported` for options this version does not know."""
    from voxlung.errors import InputError
    from voxlung.mechanics import preconditioners as pre

    opts, _ = effective_mg_options(mg_options)
    try:
        return pre.build("gmg", op, **opts)
    except (TypeError, InputError) as exc:  # an option (or value) this version does not have
        if set(opts) - {"coarse", "degree", "smooth_ratio", "coarse_nodes", "max_levels"}:
            raise Unsupported(f"GeometricMultigrid rejects {opts}: {exc}") from None
        raise


def update_gmg(mg, op, mg_options: dict | None):
    """Refresh ``mg`` for a new operator (new E) with the protocol's ``update``; returns
    ``(mg, how)``: a real refresh when ``GeometricMultigrid.update`` exists, else a rebuild."""
    real = callable(getattr(mg.mg, "update", None))
    mg.update(op)
    return mg, ("GeometricMultigrid.update" if real
                else "rebuild (GeometricMultigrid has no update())")


def solve_lazy(preconditioner, op_built, op, b, *, fresh_iterations: int, rtol: float,
               maxiter: int = 500, x0=None):
    """PCG on ``op`` with ``preconditioner`` (built for ``op_built``, an earlier E) kept by
    ``LinearSolver.update(op, refresh="lazy")``, whose yardstick is ``fresh_iterations``
    (a solve with the fresh preconditioner). ``(x, info, info.lazy)``; never raises on
    non-convergence."""
    from voxlung.mechanics.solvers import LinearSolver

    solver = LinearSolver(op_built, "gmg", preconditioner=preconditioner)
    solver.fresh_iterations = int(fresh_iterations)  # the count measured with it
    solver.update(op, refresh="lazy")
    x, info = solver.solve(b, x0=x0, rtol=rtol, maxiter=maxiter, raise_on_failure=False)
    return x, info, info.lazy


def solve(op, b, *, preconditioner, rtol: float, maxiter: int = 500, x0=None):
    """PCG with a built GMG preconditioner; never raises on non-convergence."""
    return solve_operator(op, b, method="gmg", rtol=rtol, maxiter=maxiter, x0=x0,
                          preconditioner=preconditioner, raise_on_failure=False)


def build_amg(op):
    """Assemble the BSR matrix and build pyamg SA, timed apart.

    Same settings as ``solve_operator(method="amg")`` (voxlung.mechanics.solvers).
    The setup includes pyamg's coarsest-level pseudo-inverse, which it would
    otherwise compute inside the first iteration.
    Returns ``(A, nodes, ml, assembly_s, setup_s)``.
    """
    import pyamg

    t0 = time.perf_counter()
    A, nodes = op.assemble(compress=True)
    t1 = time.perf_counter()
    B = rigid_modes_compressed(op, nodes)
    ml = pyamg.smoothed_aggregation_solver(
        A, B=B, strength=("symmetric", {"theta": 0.0}), smooth="jacobi",
        presmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
        postsmoother=("block_gauss_seidel", {"sweep": "symmetric"}), max_coarse=300)
    # pyamg factorises its coarsest level lazily, at the first V-cycle: do it here so
    # that it counts as setup (one V-cycle on a zero vector)
    ml.aspreconditioner(cycle="V") @ np.zeros(A.shape[0])
    t2 = time.perf_counter()
    return A, nodes, ml, t1 - t0, t2 - t1


def amg_solve(A, nodes, ml, b, *, rtol: float, maxiter: int = 500):
    """PCG on the assembled matrix with one AMG V-cycle as preconditioner."""
    M = ml.aspreconditioner(cycle="V")
    bv = np.asarray(b).reshape(-1, 3)[nodes].ravel()

    def into(f):
        def g(v, out):
            out[...] = f(v)
            return out
        return g

    return pcg(into(lambda v: A @ v), bv, into(lambda v: M @ v), rtol=rtol, maxiter=maxiter,
               raise_on_failure=False)


def nodal_mm(problem: MechanicsProblem, x, u_prescribed=None) -> np.ndarray:
    """Kernel-unit nodal solution (+ prescribed values) → mm along the lattice axes."""
    u = np.array(x, dtype=np.float64, copy=True)
    if u_prescribed is not None:
        u += u_prescribed
    return problem.units.displacement_to_mm(u)
