"""One preconditioner protocol and a registry of the methods.

Every preconditioner is built the same way, ``build(name, operator, **options)``, and
offers the same three methods on nodal arrays (kernel units, shape ``operator.shape``)
(and optionally ``work_vector()``: a vector ``apply`` overwrites before reading, which CG
may use as its ``A p`` vector — one nodal vector less; GMG lends its finest smoother's):

``apply(r, out)``
    ``out = M⁻¹ r`` (``M`` symmetric positive definite; zero on removed DOFs).
``describe() -> dict``
    What was built: ``method``, ``builds`` (how many times the expensive set-up ran),
    ``updates``, ``setup_s`` (seconds of the last set-up) and ``levels`` (hierarchy).
``update(operator)``
    Follow a new operator on the same lattice and constraints (e.g. another E): re-uses what
    does not depend on E where the method can, rebuilds the rest.

Registry (:data:`REGISTRY`, names in :data:`METHODS`):

``"gmg"``
    :class:`~voxlung.mechanics.multigrid.GeometricMultigrid` (matrix-free V-cycle; options
    are its keyword arguments). ``update`` calls ``GeometricMultigrid.update`` where it
    exists, otherwise rebuilds the hierarchy.
``"amg"``
    pyamg smoothed aggregation on the assembled BSR matrix with the six rigid-body modes as
    near-null space (options ``max_coarse``, ``theta``, ``cycle``). ``update`` re-assembles
    and rebuilds the hierarchy (pyamg has no in-place refresh).
``"jacobi"``
    Diagonal scaling; ``update`` recomputes the diagonal.
``"direct"``
    SuperLU factorisation of the assembled matrix used as ``M⁻¹`` = ``A⁻¹``: CG then
    converges in one or two iterations *and* the residual is computed and checked against
    ``rtol`` like every other method. ``update`` refactorises. Small problems only
    (fill-in grows like n^(4/3)).

A :class:`~voxlung.mechanics.solvers.LinearSolver` holds one preconditioner, so set-up reuse
across solves (time stepping, Newton, adjoints, several load cases) works alike for all.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable

import numpy as np

from voxlung.errors import InputError, SingularSystemError
from voxlung.mechanics.operator import ElasticityOperator

__all__ = ["Preconditioner", "REGISTRY", "METHODS", "build", "register",
           "GMGPreconditioner", "AMGPreconditioner", "JacobiPreconditioner",
           "DirectPreconditioner", "rigid_modes_compressed"]


class Preconditioner:
    """Base of the protocol: ``apply``, ``describe``, ``update`` (see the module docstring)."""

    method = "none"

    def __init__(self, operator: ElasticityOperator, **options):
        self.options = dict(options)
        self.builds = 0
        self.updates = 0
        self.setup_s = 0.0
        self.operator = operator
        self._timed_build(operator)

    # -- to implement
    def _build(self, operator) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def _levels(self) -> list:
        return []

    # -- shared
    def _timed_build(self, operator) -> None:
        t0 = time.perf_counter()
        self._build(operator)
        self.builds += 1
        self.setup_s = time.perf_counter() - t0

    def _check_same_lattice(self, operator) -> None:
        old = self.operator
        if operator.shape != old.shape or not np.array_equal(operator.free, old.free):
            raise InputError(
                "update() needs an operator on the same lattice with the same constraints "
                f"(shape {old.shape}, {old.n_free} free DOFs); got shape {operator.shape} with "
                f"{operator.n_free} free DOFs: build a new solver instead")

    def check_update(self, operator: ElasticityOperator) -> None:
        """Refuse an operator this preconditioner cannot serve, without refreshing it (what
        :meth:`update` checks first; :class:`~voxlung.mechanics.solvers.LinearSolver`'s
        ``refresh="lazy"`` keeps the preconditioner after this check)."""
        self._check_same_lattice(operator)

    def update(self, operator: ElasticityOperator) -> None:
        """Follow ``operator`` (same lattice and constraints): default is a rebuild."""
        self._check_same_lattice(operator)
        self.operator = operator
        self._timed_build(operator)
        self.updates += 1

    def work_vector(self) -> np.ndarray | None:
        """A nodal vector that :meth:`apply` overwrites before reading (free for the Krylov
        loop between applications), or ``None`` (the default: none to lend)."""
        return None

    def compact_view(self, operator: ElasticityOperator | None = None):
        """``(compact operator, apply, work)``: a compact form of ``operator`` (default: the
        one this preconditioner was built or updated for; another E on the same structure
        when it was kept, ``refresh="lazy"``) with every vector over active nodes only, and
        the preconditioner on such vectors — or ``None`` (the default: no compact form).
        GMG returns the compact fine operator of its compact V-cycle,
        :meth:`~voxlung.mechanics.multigrid.GeometricMultigrid.apply_compact` and its work
        vector; :class:`~voxlung.mechanics.solvers.LinearSolver` then runs CG there."""
        return None

    def describe(self) -> dict:
        return {"method": self.method, "builds": self.builds, "updates": self.updates,
                "setup_s": self.setup_s, "options": dict(self.options),
                "levels": self._levels()}

    def __call__(self, r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=np.float64).reshape(self.operator.shape)
        return self.apply(r, np.empty_like(r))


class GMGPreconditioner(Preconditioner):
    """Geometric multigrid V-cycle (wraps
    :class:`~voxlung.mechanics.multigrid.GeometricMultigrid`)."""

    method = "gmg"

    def _build(self, operator) -> None:
        from voxlung.mechanics.multigrid import GeometricMultigrid

        self.mg = GeometricMultigrid(operator, **self.options)

    def check_update(self, operator) -> None:
        self._check_same_lattice(operator)
        if hasattr(self.mg, "check_update"):
            self.mg.check_update(operator)

    def update(self, operator) -> None:
        self._check_same_lattice(operator)
        self.operator = operator
        if hasattr(self.mg, "update"):  # a real refresh where multigrid.py offers one
            t0 = time.perf_counter()
            self.mg.update(operator)
            self.setup_s = time.perf_counter() - t0
        else:
            self._timed_build(operator)
        self.updates += 1

    def apply(self, r, out):
        return self.mg.apply(r, out)

    def work_vector(self):
        return self.mg.work_vector()

    def compact_view(self, operator=None):
        if getattr(self.mg, "compact_operator", None) is None:
            return None
        cop = self.mg.compact_operator_for(self.operator if operator is None else operator)
        return cop, self.mg.apply_compact, self.mg.compact_work_vector()

    def _levels(self) -> list:
        return self.mg.describe()


def rigid_modes_compressed(op: ElasticityOperator, nodes: np.ndarray) -> np.ndarray:
    """Rigid-body modes on the kept nodes, zero on removed DOFs: ``(3 m, 6)``."""
    B = op.rigid_body_modes().reshape(-1, 3, 6)[nodes]
    B = B * op.free.reshape(-1, 3)[nodes][:, :, None]
    return np.ascontiguousarray(B.reshape(-1, 6))


class _Assembled(Preconditioner):
    """Shared gather/scatter between nodal arrays and the compressed assembled system."""

    def _assemble(self, operator):
        A, nodes = operator.assemble(compress=True)
        self._nodes = nodes
        self._free = operator.free.reshape(-1, 3)[nodes].ravel().astype(np.float64)
        return A

    def _solve_compressed(self, rv: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def apply(self, r, out):
        rv = r.reshape(-1, 3)[self._nodes].ravel() * self._free
        zv = self._solve_compressed(rv) * self._free
        out[...] = 0.0
        out.reshape(-1, 3)[self._nodes] = zv.reshape(-1, 3)
        return out


class AMGPreconditioner(_Assembled):
    """pyamg smoothed aggregation with the rigid-body modes (one V-cycle per application)."""

    method = "amg"

    def _build(self, operator) -> None:
        import pyamg

        opts = {"max_coarse": 300, "theta": 0.0, "cycle": "V"}
        unknown = set(self.options) - set(opts)
        if unknown:
            raise InputError(f"unknown amg options {sorted(unknown)}; allowed: {sorted(opts)}")
        opts.update(self.options)
        A = self._assemble(operator)
        B = rigid_modes_compressed(operator, self._nodes)
        self.ml = pyamg.smoothed_aggregation_solver(
            A, B=B, strength=("symmetric", {"theta": opts["theta"]}), smooth="jacobi",
            presmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
            postsmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
            max_coarse=opts["max_coarse"])
        self._M = self.ml.aspreconditioner(cycle=opts["cycle"])

    def _solve_compressed(self, rv):
        return self._M @ rv

    def _levels(self) -> list:
        return [{"level": i, "dofs": int(lv.A.shape[0]), "nnz": int(lv.A.nnz)}
                for i, lv in enumerate(self.ml.levels)]


class DirectPreconditioner(_Assembled):
    """SuperLU of the assembled matrix as ``M⁻¹``."""

    method = "direct"

    def _build(self, operator) -> None:
        import scipy.sparse.linalg as spla

        if self.options:
            raise InputError(f"the direct method takes no options, got {sorted(self.options)}")
        A = self._assemble(operator)
        try:
            self.lu = spla.splu(A.tocsc())
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise SingularSystemError(
                f"direct: the assembled system is singular ({exc}); anchor every component "
                "or add support") from None
        self._dofs = int(A.shape[0])

    def _solve_compressed(self, rv):
        return self.lu.solve(rv)

    def _levels(self) -> list:
        return [{"level": 0, "dofs": self._dofs,
                 "nnz_factors": int(self.lu.L.nnz + self.lu.U.nnz)}]


class JacobiPreconditioner(Preconditioner):
    """Diagonal scaling ``M = diag(A)``."""

    method = "jacobi"

    def _build(self, operator) -> None:
        if self.options:
            raise InputError(f"the jacobi method takes no options, got {sorted(self.options)}")
        d = operator.diagonal()
        self.dinv = np.zeros_like(d)
        np.divide(1.0, d, out=self.dinv, where=d > 0)

    def apply(self, r, out):
        return np.multiply(self.dinv, r.reshape(self.dinv.shape), out=out.reshape(self.dinv.shape))


#: name → builder ``(operator, **options) -> Preconditioner``
REGISTRY: dict[str, Callable[..., Preconditioner]] = {
    "gmg": GMGPreconditioner,
    "amg": AMGPreconditioner,
    "jacobi": JacobiPreconditioner,
    "direct": DirectPreconditioner,
}
METHODS = tuple(REGISTRY)


def register(name: str, builder: Callable[..., Preconditioner]) -> None:
    """Add a preconditioner builder under ``name`` (it must honour the protocol)."""
    global METHODS
    REGISTRY[str(name)] = builder
    METHODS = tuple(REGISTRY)


def build(name: str, operator: ElasticityOperator, **options) -> Preconditioner:
    """Build the preconditioner ``name`` for ``operator``.

    Raises
    ------
    InputError
        Unknown name, or options the method does not take.
    """
    if name not in REGISTRY:
        raise InputError(f"method must be one of {tuple(REGISTRY)}, got {name!r}")
    if name == "gmg" and options:
        from voxlung.mechanics.multigrid import GeometricMultigrid

        allowed = set(inspect.signature(GeometricMultigrid).parameters) - {"op"}
        unknown = set(options) - allowed
        if unknown:
            raise InputError(f"unknown gmg options {sorted(unknown)}; allowed: {sorted(allowed)}")
    return REGISTRY[name](operator, **options)
