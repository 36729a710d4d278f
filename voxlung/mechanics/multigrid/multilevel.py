"""The multigrid preconditioner object: :class:`GeometricMultigrid`.

It builds the hierarchy (:mod:`.hierarchy`: levels, transfers, coarse operators), the
smoother of each level (:mod:`.smoothers`) and the coarsest factorisation (:mod:`.levels`),
and applies the V-cycle
(:mod:`voxlung.mechanics.multigrid.cycle`). See :mod:`voxlung.mechanics.multigrid` for the
constructions and the reasons for them.
"""

from __future__ import annotations

import numba
import numpy as np

from voxlung.errors import InputError
from voxlung.mechanics import operator as _op
from voxlung.mechanics.multigrid.cycle import pair_product, pair_vectors, vcycle, vcycle_pair
from voxlung.mechanics.multigrid.hierarchy import (
    COARSEN_AXES,
    COARSENINGS,
    auto_coarsening,
    auto_storage,
    box_hierarchy,
    default_coarse_nodes,
    refresh_box,
    release_free_heap,
    topology_numerics,
    topology_structure,
    topology_transfers,
)
from voxlung.mechanics.multigrid.levels import AssembledOperator, CoarsestSolve, geometry
from voxlung.mechanics.multigrid.smoothers import Chebyshev, Level, make_level, refresh_level
from voxlung.mechanics.multigrid.transfers import PieceTransfer
from voxlung.mechanics.operator import ElasticityOperator

__all__ = ["GeometricMultigrid", "COARSE_DTYPES", "SMOOTHER_DTYPES", "SMOOTHER32_DOFS",
           "STORAGE_CHOICES"]

#: the ``coarse_dtype`` values :class:`GeometricMultigrid` takes ("auto": float32 where the
#: V-cycle is stored compactly, float64 in box storage)
COARSE_DTYPES = ("auto", "float64", "float32")
#: storages of the smoothers' vectors (``smoother_dtype=``)
SMOOTHER_DTYPES = ("auto", "float64", "float32")
#: ``smoother_dtype="auto"``: float32 smoother vectors on a compact hierarchy from this many
#: free fine DOFs on (see :class:`GeometricMultigrid`)
SMOOTHER32_DOFS = 4_000_000

#: the ``storage`` values :class:`GeometricMultigrid` takes ("auto":
#: :meth:`GeometricMultigrid.auto_storage`)
STORAGE_CHOICES = ("auto",) + _op.STORAGES


class GeometricMultigrid:
    """V-cycle preconditioner on the voxel hierarchy.

    Parameters
    ----------
    op : ElasticityOperator
        Fine operator (kernel units).
    coarsening : {"auto", "topology", "box"}
        ``"topology"``: composite coarse spaces that never tie together voxels the mask
        does not connect; ``"box"``: the plain 2× lattice hierarchy (kept for
        comparison). See the module docstring. ``"auto"`` (default): ``"box"``
        for a mask that fills its lattice (a cube specimen), else ``"topology"``
        (:meth:`auto_coarsening`); ``self.coarsening`` is the one built.
    coarse : {"galerkin", "rediscretise"}, optional
        Coarse operators. Default ``"galerkin"`` with ``"topology"`` (every coarse level the
        exact assembled ``Pᵀ A P``) and ``"rediscretise"`` with ``"box"`` (where
        ``"galerkin"`` means a matrix-free Galerkin level 1 only).
    degree : int
        Chebyshev smoothing degree (pre and post) on the finest level (default 7, with
        ``smooth_ratio`` 60: see the module docstring).
    coarse_degree : int, optional
        The same on the coarse levels (default ``degree``).
    smooth_ratio : float
        Chebyshev interval ``[λ_max/smooth_ratio, λ_max]``.
    coarse_nodes : int, optional
        Assemble and factorise once a level has at most this many nodes. Default 600 for
        the exact Galerkin levels of ``coarsening="topology"`` (coarsening further costs no
        iteration there and shrinks the coarsest factorisation, its factors and its
        workspace), else 3000 (deeper rediscretised levels cost iterations).
    max_levels : int
    storage : {"auto", "box", "compact"}
        Layout of the finest level's arrays (smoother vectors, Jacobi diagonal, moduli,
        connectivity). ``"auto"`` (default, :meth:`auto_storage`): ``"compact"`` wherever the
        hierarchy is the topology one and the mask leaves part of its lattice empty (lungs,
        phantoms), ``"box"`` on a mask that fills its lattice, with
        ``coarse="rediscretise"`` or when the box hierarchy is asked for. ``"box"``: the
        operator as given.
        ``"compact"``: the V-cycle runs on
        :meth:`op.compact() <voxlung.mechanics.operator.ElasticityOperator.compact>` —
        vectors over the active nodes only — and :meth:`apply` gathers / scatters the box
        vectors of a box ``op`` at its ends. An ``op`` that is already a
        :class:`~voxlung.mechanics.operator.CompactElasticityOperator` is always compact
        (``apply`` then takes compact vectors). Topology coarsening only.
    coarse_dtype : {"auto", "float64", "float32"}
        Storage of the assembled Galerkin coarse matrices (topology + galerkin): float32
        halves their memory (the element matrices are computed in float64 and summed into
        the float32 blocks; products accumulate in float64; the coarsest level is
        factorised in float64). ``"auto"`` (default): float32 where the V-cycle is stored
        compactly (every lung), float64 in box storage (the pair path's kernels read
        float64 blocks). The CG iteration counts do not change (see the solver benchmark
        tables in ``docs/benchmarks``).
    smoother_dtype : {"auto", "float64", "float32"}
        Storage of every level's smoother vectors (the finest level's residual ``r`` and
        update ``d``, the coarse levels' ``x, b, r, d``; compact storage only): float32
        halves them. The V-cycle's input and output and CG's own vectors, operator and
        residual stay float64, so the solution still meets ``rtol`` in float64; the
        smoothers' products read the float64 moduli (float32 Galerkin blocks with
        ``coarse_dtype``) and compute in float64 (numba's float32-vector specialisations of
        the same kernels), rounding only what they store; the coarsest solve is float64.
        CG then keeps ``A p`` in ``z``'s memory (:func:`~voxlung.mechanics.solvers.pcg`),
        as the float32 residual vector cannot hold it. The CG iteration counts do not
        change; on small lattices the saved memory costs some CG time. ``"auto"``
        (default): float32 on a compact hierarchy from :data:`SMOOTHER32_DOFS` (4 M) free
        DOFs on — where the vectors are large enough for their memory to matter
        and it costs no time measurably — float64 below.
    coarsen_axes : {"auto", "all"}
        Axes the topology hierarchy halves at each coarsening. ``"auto"`` (default,
        :func:`coarsening_factors`): on an anisotropic lattice only the axes finer than
        ``SEMI_RATIO`` × the coarsest (semi-coarsening), every axis once the level is about
        isotropic — the full-resolution CT's 0.98 × 0.98 × 2 mm voxels coarsen in x and y
        first (1.95 × 1.95 × 2 mm), then in all three; lattices within the ratio (the 2 mm
        CT, cubes, phantoms on cubic voxels) are unchanged. ``"all"``: halve every axis
        (kept for comparison). Semi-coarsening keeps the CG iteration count on anisotropic
        voxels close to that of cubic ones, for about the same time and more memory (its
        level 1 keeps a quarter instead of an eighth of the fine nodes, so its Galerkin
        blocks are twice as many); see the solver benchmark tables in ``docs/benchmarks``.
    """

    def __init__(self, op: ElasticityOperator, *, coarsening: str = "auto",
                 coarse: str | None = None, degree: int = 7, smooth_ratio: float = 60.0,
                 coarse_nodes: int | None = None, max_levels: int = 12,
                 coarse_degree: int | None = None, storage: str = "auto",
                 coarse_dtype: str = "auto", smoother_dtype: str = "auto",
                 coarsen_axes: str = "auto"):
        _check_choices(coarsening=coarsening, coarsen_axes=coarsen_axes, storage=storage,
                       coarse_dtype=coarse_dtype, smoother_dtype=smoother_dtype)
        self.coarsen_axes = coarsen_axes
        self.coarse_dtype_requested = coarse_dtype
        self.smoother_dtype_requested = smoother_dtype
        # "auto" is resolved once the storage is known (float64 until then)
        self.smoother_dtype = np.dtype("float64" if smoother_dtype == "auto" else smoother_dtype)
        self.coarsening_requested = coarsening
        self.storage_requested = storage
        coarsening, storage = self._resolve_layout(op, coarsening, coarse, storage)
        self._outer = None  # the box operator whose vectors apply() gathers / scatters
        if storage == "compact" and op.storage == "box":
            self._outer = op
            op = op.compact()
        self.storage = op.storage
        self._resolve_dtypes(op, coarsening, coarse_dtype, smoother_dtype)
        if coarse is None:
            coarse = "galerkin" if coarsening == "topology" else "rediscretise"
        if coarse not in ("galerkin", "rediscretise"):
            raise ValueError(f"coarse must be 'galerkin' or 'rediscretise', got {coarse!r}")
        if coarse_nodes is None:  # exact Galerkin levels (or a full lattice) coarsen further
            coarse_nodes = default_coarse_nodes(coarsening, coarse, self.coarsening_requested)
        self.coarse_nodes = int(coarse_nodes)
        self.coarsening = coarsening
        self.coarse = coarse
        self.degree = int(degree)
        self.coarse_degree = self.degree if coarse_degree is None else int(coarse_degree)
        self.smooth_ratio = float(smooth_ratio)
        self.smoother = Chebyshev(self.degree, self.coarse_degree, self.smooth_ratio)
        self._build(op, coarse_nodes, max_levels)
        # compact in/out vectors of apply() on box vectors: made on the first such call
        # (a solver that runs CG on the compact operator, apply_compact, never needs them)
        self._rc = self._xc = None
        self._compact_for = None  # (box op, its compact copy) for a kept V-cycle
        self._pair_levels = None
        release_free_heap()

    def _resolve_layout(self, op, coarsening, coarse, storage) -> tuple[str, str]:
        """The hierarchy and storage that ``"auto"`` stands for: ``(coarsening, storage)``."""
        if coarsening == "auto":
            pre = storage
            if storage == "auto":  # only a compact op or a float32 smoother force compact
                pre = ("compact" if getattr(op, "storage", "box") == "compact"
                       or self.smoother_dtype != np.float64 else "box")
            coarsening = self.auto_coarsening(op, storage=pre, coarse=coarse)
        if storage == "auto":
            storage = self.auto_storage(op, coarsening=coarsening, coarse=coarse,
                                        smoother_dtype=self.smoother_dtype)
        return coarsening, storage

    def _resolve_dtypes(self, op, coarsening, coarse_dtype, smoother_dtype) -> None:
        """The storage dtypes of the Galerkin blocks and smoother vectors, once the V-cycle's
        storage is known; refuses the combinations that cannot run."""
        if coarse_dtype == "auto":  # float32 Galerkin blocks where the V-cycle is compact
            coarse_dtype = "float32" if self.storage == "compact" else "float64"
        self.coarse_dtype = np.dtype(coarse_dtype)
        # compact storage keeps the Galerkin matrices by their upper triangle (half the
        # memory); box storage keeps full blocks for the pair path (kernels.pair.bsr_apply2)
        self._symmetric = self.storage == "compact"
        if self.storage == "compact" and coarsening == "box":
            raise InputError("storage='compact' needs coarsening='topology' (the box "
                             "hierarchy works on bounding-box arrays)")
        if smoother_dtype == "auto" and self.storage == "compact" and \
                int(op.n_free) >= SMOOTHER32_DOFS:  # memory over speed at this size
            self.smoother_dtype = np.dtype(np.float32)
        if self.smoother_dtype != np.float64 and self.storage != "compact":
            raise InputError("smoother_dtype='float32' needs storage='compact' (the "
                             "compact finest level's in-place residual update); use "
                             "storage='compact' or smoother_dtype='float64'")

    def _build(self, op, coarse_nodes, max_levels) -> None:
        """The level operators, transfers, smoother levels and the coarsest solve."""
        if self.coarsening == "box":
            ops, transfers = box_hierarchy(op, self.coarse, coarse_nodes, max_levels)
        else:
            self._struct, self._fine_voxels = topology_structure(
                op, coarse=self.coarse, coarse_nodes=coarse_nodes, max_levels=max_levels,
                coarsen_axes=self.coarsen_axes, symmetric=self._symmetric)
            ops = [op] + self._coarse_operators(op)
            transfers = topology_transfers(self._struct, ops)
        self._ops = ops
        self.levels: list[Level] = [
            make_level(lvl_op, transfers[i], finest=(i == 0),
                       smoother_dtype=self.smoother_dtype)
            for i, lvl_op in enumerate(ops[:-1])]
        self.coarsest = CoarsestSolve(geometry(ops[-1]))

    def _coarse_operators(self, op) -> list:
        """The composite hierarchy's coarse operators for the moduli of ``op``."""
        return topology_numerics(op, self._struct, self._fine_voxels, self.coarse,
                                 self.coarse_dtype, self._symmetric)

    @staticmethod
    def auto_coarsening(op, *, storage: str = "box", coarse: str | None = None) -> str:
        """The hierarchy ``coarsening="auto"`` builds for ``op``: ``"box"`` when the mask fills
        its whole lattice (every voxel active; box storage; ``coarse`` not given), else
        ``"topology"``.

        A mask that fills its box has no piece to keep apart and no cut coarse cell, so the
        composite coarsening would build the plain lattice hierarchy anyway, and the exact
        Galerkin levels buy at most about one CG iteration there while storing ~25 3 × 3
        blocks per coarse node, so the box hierarchy costs less time and memory (the
        ``cubes`` section of ``benchmarks/bench_solver.py``). On anything else (lungs,
        phantoms, two blocks) ``"topology"``.
        """
        return auto_coarsening(op, storage=storage, coarse=coarse)

    @staticmethod
    def auto_storage(op, *, coarsening: str, coarse: str | None = None,
                     smoother_dtype=np.float64) -> str:
        """The layout ``storage="auto"`` picks: ``"compact"`` for the topology hierarchy on a
        mask that leaves part of its lattice empty (and always for an already compact
        ``op`` or a float32 smoother, which needs it), else ``"box"`` (a mask that fills
        its lattice, the box hierarchy, or rediscretised coarse levels).

        Why: the V-cycle then touches active nodes only, so its vectors, diagonal and
        connectivity shrink with the mask: with the same hierarchy and CG iterations, a
        solve on lungs or phantoms (which leave much of their box empty) is faster than in
        box storage (see the solver benchmark tables in ``docs/benchmarks``). A full
        lattice has nothing to drop, and the box hierarchy and the two-right-hand-side pair
        path work on box arrays."""
        return auto_storage(op, coarsening=coarsening, coarse=coarse,
                            smoother_dtype=smoother_dtype)

    # --------------------------------------------------------------- update
    def check_update(self, op: ElasticityOperator) -> None:
        """Refuse an operator this hierarchy cannot serve (:meth:`update`'s checks, without
        the refresh): another storage or lattice, non-finite or negative moduli, another
        set of active voxels, other constraints or springs.

        Raises
        ------
        InputError
            Naming what differs and what to do.
        """
        old = self._ops[0] if self._outer is None else self._outer
        if getattr(op, "storage", "box") != old.storage:
            raise InputError(f"update: the multigrid was built for a {old.storage}-storage "
                             f"operator, got a {getattr(op, 'storage', '?')}-storage one")
        E = getattr(op, "E", None)
        if E is None or np.shape(E) != old.E.shape:
            raise InputError(f"update: E has shape {np.shape(E)}, but the multigrid was built "
                             f"for {old.E.shape}; build a new GeometricMultigrid for another "
                             "lattice")
        if not np.all(np.isfinite(E)):
            raise InputError(f"update: E has {int((~np.isfinite(E)).sum())} NaN/inf values; "
                             "fill them before solving")
        if np.any(E < 0):
            raise InputError("update: E must be >= 0 (0 marks voxels outside the mask)")
        if not np.array_equal(E > 0, old.E > 0):
            raise InputError("update: the set of active voxels (E > 0) changed; a new mask "
                             "needs a new GeometricMultigrid")
        if not np.array_equal(op.free, old.free) or not _same_springs(op, old):
            raise InputError("update: the constraints or springs changed; build a new "
                             "GeometricMultigrid")

    def update(self, op: ElasticityOperator) -> GeometricMultigrid:
        """Refresh the hierarchy for ``op``: the same lattice, mask, constraints and springs
        with new moduli ``op.E`` (e.g. ``old_op.with_E(E_new)``), in place.

        Re-used (built once, independent of E): the composite pieces and their
        connectivity, the transfer operators, the coarse Dirichlet masks, the block sparsity
        of the Galerkin levels and every work vector. Refreshed: the coarse operators
        (Galerkin element matrices or coarse moduli), the Jacobi diagonals, the smoother
        bounds ``λ_max`` and the coarsest factorisation (SuperLU has no numeric-only
        refactorisation). The result equals a fresh build on ``op``.

        Cost: an ``update`` saves only part of a fresh build, since the E-dependent part —
        the Galerkin element matrices, ``λ_max`` and the coarsest factorisation — is most
        of the set-up; a solve after it takes fewer iterations when warm-started from the
        previous solution (``x0=``; the ``repeated_solves`` section of
        ``benchmarks/bench_solver.py``).
        The adjoint of a self-adjoint problem re-uses
        the same preconditioner unchanged (pass it as ``preconditioner=``).

        Raises
        ------
        InputError
            ``op.E`` has another shape, non-finite or negative values, or another set of
            active voxels, or the constraints differ: build a new preconditioner instead.
        """
        self.check_update(op)
        self._compact_for = None
        if self._outer is not None:  # box operator outside, compact V-cycle inside
            self._outer = op
            op = self._ops[0].with_E(op.E.ravel()[self._ops[0].voxels])
        if self.coarsening == "topology":
            ops = [op] + self._coarse_operators(op)
        else:
            ops = refresh_box(self._ops, op)
        self._ops = ops
        for L, lvl_op in zip(self.levels, ops[:-1], strict=True):
            refresh_level(L, lvl_op)
        self.coarsest = CoarsestSolve(geometry(ops[-1]))
        release_free_heap()
        return self

    @property
    def n_levels(self) -> int:
        return len(self.levels) + 1

    def describe(self) -> list[dict]:
        """One dict per level: its nodes, free DOFs, operator kind (``"hex8"``,
        ``"galerkin"``, ``"composite-hex8"``, ``"composite-galerkin"``; ``"+direct"`` on the
        coarsest) and, on the topology hierarchy, the coarsening factors from the level
        above."""
        out = []
        for i, op in enumerate(self._ops):
            kind = getattr(op, "level_kind", "hex8")
            if i == len(self._ops) - 1:
                kind += "+direct"
            row = {"level": i, "nodes": int(np.prod(op.shape[:-1])),
                   "free_dofs": int(op.free.sum()), "operator": kind}
            if i > 0 and self.coarsening == "topology":  # (k, j, i) factors from level i - 1
                row["coarsen_factors"] = tuple(int(f) for f in self._struct[i - 1]["factors"])
            out.append(row)
        return out

    # --------------------------------------------------------------- cycle
    def vcycle(self, b: np.ndarray, out: np.ndarray | None = None, level: int = 0) -> np.ndarray:
        """One V-cycle for ``A x = b`` from ``x = 0`` at ``level``
        (:func:`~voxlung.mechanics.multigrid.cycle.vcycle`, on the current numba thread
        count)."""
        return vcycle(self.levels, self.coarsest, self.smoother, b, out, level,
                      numba.get_num_threads())

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Preconditioner ``out = M⁻¹ r`` (one V-cycle), nodal shape.

        Levels below :data:`voxlung.threads.PARALLEL_MIN_DOFS` unknowns run on one numba
        thread (waking the thread team costs more than their work)."""
        threads = numba.get_num_threads()
        fine = self._ops[0]
        if self._outer is not None:  # box vectors outside, compact V-cycle inside
            if self._rc is None:
                self._rc, self._xc = np.empty(fine.shape), np.empty(fine.shape)
            fine.compress(r, self._rc)
            vcycle(self.levels, self.coarsest, self.smoother, self._rc, self._xc, 0, threads)
            return fine.expand(self._xc, out.reshape(fine.box_shape))
        return vcycle(self.levels, self.coarsest, self.smoother, r.reshape(fine.shape),
                      out.reshape(fine.shape), 0, threads)

    @property
    def compact_operator(self):
        """The compact fine operator the V-cycle runs on under a box operator
        (:class:`~voxlung.mechanics.operator.CompactElasticityOperator` of the current E),
        or ``None`` when :meth:`apply` takes the vectors of its own operator (box
        storage, or a compact operator passed in). A Krylov solver may run on it with
        :meth:`apply_compact` (no gather and scatter per application, every CG vector
        over active nodes only): what :class:`~voxlung.mechanics.solvers.LinearSolver`
        does."""
        return None if self._outer is None else self._ops[0]

    def compact_operator_for(self, op: ElasticityOperator):
        """:attr:`compact_operator` for the box operator ``op`` CG solves with: the
        V-cycle's own when ``op`` is the one it was built or updated for, else (a V-cycle
        kept for an operator with another E: ``LinearSolver.update(refresh="lazy")``) the
        same compact structure with ``op``'s moduli (made once per ``op``; the caller has
        checked ``op`` with :meth:`check_update`). ``None`` without a compact V-cycle under
        a box operator."""
        if self._outer is None:
            return None
        if op is self._outer:
            return self._ops[0]
        if self._compact_for is None or self._compact_for[0] is not op:
            self._compact_for = None  # drop the old copy before making the new one
            self._compact_for = (op, self._ops[0].with_E(np.asarray(op.E)))
        return self._compact_for[1]

    def apply_compact(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """One V-cycle on vectors of :attr:`compact_operator` (``(n_nodes, 3)``)."""
        if self._outer is None:
            raise InputError("apply_compact needs a compact V-cycle under a box operator "
                             "(storage='compact' or 'auto' on a lung-like mask); use apply()")
        return vcycle(self.levels, self.coarsest, self.smoother, r, out, 0,
                      numba.get_num_threads())

    def compact_work_vector(self) -> np.ndarray | None:
        """As :meth:`work_vector`, for a Krylov loop on :attr:`compact_operator`'s vectors
        (``None`` without a compact V-cycle under a box operator)."""
        return None if self._outer is None else self._finest_scratch()

    def _finest_scratch(self) -> np.ndarray | None:
        """The finest smoother's vector that :meth:`vcycle` overwrites before reading (the
        residual when it updates residuals in place, else the product vector), if float64."""
        if not self.levels:
            return None
        L = self.levels[0]
        v = L.r if L.t is None else L.t
        return v if v.dtype == np.float64 else None

    def work_vector(self) -> np.ndarray | None:
        """A vector of the caller's shape that :meth:`apply` only ever overwrites before it
        reads it (the finest smoother's product vector), so a Krylov loop may keep its
        ``A p`` there between applications (:func:`voxlung.mechanics.solvers.pcg`'s
        ``work``): one nodal vector less at the solve's peak (the residual vector when
        the finest level updates residuals in place, else the product vector ``A d``).
        ``None`` when :meth:`apply`
        gathers box vectors into a compact V-cycle (other shapes), the finest smoother's
        vectors are float32 (``smoother_dtype``) or there is no level."""
        # (a float32 r cannot hold CG's A p)
        return None if self._outer is not None else self._finest_scratch()

    def __call__(self, r: np.ndarray) -> np.ndarray:
        """Preconditioner ``z = M⁻¹ r`` (a new array, nodal shape)."""
        outer = self._ops[0] if self._outer is None else self._outer
        r = np.asarray(r).reshape(outer.shape)
        return self.apply(r, np.empty_like(r))

    # --------------------------------------------------------------- pairs
    @property
    def supports_pair(self) -> bool:
        """True when :meth:`apply_pair` can run: the topology hierarchy with assembled
        Galerkin coarse levels on a box-storage fine operator, ``storage="box"`` (the
        default ``"auto"`` stores the V-cycle of a lung-like mask compactly: no pair path)."""
        return (self._outer is None and type(self._ops[0]) is ElasticityOperator
                and all(isinstance(o, AssembledOperator) for o in self._ops[1:])
                and all(isinstance(L.transfer, PieceTransfer) for L in self.levels))

    def apply_pair(self, r2: np.ndarray, out2: np.ndarray) -> np.ndarray:
        """Two preconditioner applications at once: ``out2[..., j] = M⁻¹ r2[..., j]`` for
        the pair ``r2`` (nodal shape + ``(2,)``), one V-cycle whose every operator,
        transfer, smoother and coarse solve treats both columns in one pass
        (:mod:`voxlung.kernels.pair`); each column equals :meth:`apply` of it to rounding.
        The first call allocates three pair work vectors per level (and two more on the
        coarse levels); :meth:`release_pair` frees them.

        Raises
        ------
        InputError
            The hierarchy has no pair path (:attr:`supports_pair` is False).
        """
        if not self.supports_pair:
            raise InputError("apply_pair needs the topology hierarchy in box storage "
                             "(coarsening='topology', coarse='galerkin', storage='box'); "
                             "apply each column instead")
        if self._pair_levels is None:
            self._pair_levels = pair_vectors(self.levels)
        shape = self._ops[0].shape + (2,)
        return vcycle_pair(self.levels, self._pair_levels, self.coarsest, self.smoother,
                           r2.reshape(shape), out2.reshape(shape), 0, numba.get_num_threads())

    def pair_product(self, op, x2: np.ndarray, out2: np.ndarray) -> np.ndarray:
        """``out2 = W A W x2`` on a pair for ``op``, the fine operator of a hierarchy with
        :attr:`supports_pair` (the product block CG of
        :meth:`~voxlung.mechanics.solvers.LinearSolver.solve_pair` runs)."""
        return pair_product(op, x2, out2)

    def release_pair(self) -> None:
        """Free the pair work vectors of :meth:`apply_pair` (allocated again on next use)."""
        self._pair_levels = None


def _check_choices(*, coarsening, coarsen_axes, storage, coarse_dtype, smoother_dtype) -> None:
    """The named options of :class:`GeometricMultigrid` take one of their listed values."""
    if coarsening not in COARSENINGS:
        raise ValueError(f"coarsening must be one of {COARSENINGS}, got {coarsening!r}")
    for name, value, choices in (("coarsen_axes", coarsen_axes, COARSEN_AXES),
                                 ("storage", storage, STORAGE_CHOICES),
                                 ("coarse_dtype", coarse_dtype, COARSE_DTYPES),
                                 ("smoother_dtype", smoother_dtype, SMOOTHER_DTYPES)):
        if value not in choices:
            raise InputError(f"{name} must be one of {choices}, got {value!r}")


def _same_springs(a, b) -> bool:
    """The same diagonal and block springs on two operators."""
    def same(x, y):
        return (x is None) == (y is None) and (x is None or np.array_equal(x, y))

    ab, bb = a.spring_blocks, b.spring_blocks
    return same(a.springs, b.springs) and (ab is None) == (bb is None) and (
        ab is None or (np.array_equal(ab[0], bb[0]) and np.array_equal(ab[1], bb[1])))
