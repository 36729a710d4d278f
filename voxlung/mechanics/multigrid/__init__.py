"""Geometric multigrid on the voxel hierarchy, with coarse spaces that respect the mask.

Level 0 is the fine :class:`~voxlung.mechanics.operator.ElasticityOperator` (matrix-free).
Each coarser level halves the lattice per axis (2× coarsening, trilinear prolongation
``P``, restriction ``Pᵀ``). Two constructions of the coarse spaces (``coarsening=``), and
the default's choice between them:

``"topology"`` (default on a mask that does not fill its lattice) — composite coarsening
    The children of a coarse cell that are connected through shared nodes form one coarse
    element; a coarse node gets one *copy* per connected piece of the fine voxels in its
    support (the 8 cells around it), so a coarse basis function never spans two pieces of
    the mask that only the bounding box joins (two lungs, a fissure, a vessel gap). On a
    mask without gaps this is the plain lattice hierarchy. ``P`` reproduces the rigid-body
    modes of every piece. Coarse vectors are stored over node copies only (compact).
    Coarse operators (``coarse=``): ``"galerkin"`` (default) — every level is the exact
    ``W_c Pᵀ A P W_c``, assembled element by element (3 × 3 block CSR, the level-1 element
    matrices streamed layer by layer, never all stored) and applied by a numba block-CSR
    product; a coarse DOF is removed only when no free fine DOF feeds it. ``"rediscretise"``
    — hex8 on the coarse pieces with the sum of the children's moduli / 8 (cheap, no
    assembly; Dirichlet as in ``"box"``). See :mod:`voxlung.kernels.agglomerate`.
``"auto"`` (default) — ``"box"`` for a mask that fills its whole lattice, else ``"topology"``
    A cube specimen has no piece to keep apart and no cut coarse cell: the composite
    coarsening would build the plain lattice anyway, and its exact Galerkin levels buy at
    most about one CG iteration there for ~25 stored 3 × 3 blocks per coarse node. So the
    default builds the box hierarchy with rediscretised levels down to ≤ 600 nodes on it
    (:meth:`GeometricMultigrid.auto_coarsening`; the solver benchmark's ``cubes`` tables).
Semi-coarsening (``coarsen_axes="auto"``, the default of ``"topology"``): a level whose
    voxels are anisotropic halves only its fine axes (:func:`coarsening_factors`; e.g. the
    full-resolution CT's 0.98 × 0.98 × 2 mm voxels → 1.95 × 1.95 × 2 mm, then every axis). The
    in-plane couplings of such voxels are stronger than the ones along z, so the point smoother
    leaves errors that are smooth in x and y only, and a level halved along z as well (1.95 ×
    1.95 × 4 mm cells) cannot represent them: halving every axis costs more CG iterations on
    anisotropic voxels than on cubic ones, and semi-coarsening brings the count back close to
    that of cubic voxels (see ``coarsen_axes``). The transfers stay trilinear (factor-1 axes
    interpolate nothing) and every Galerkin level exact. A modulus-weighted prolongation (each
    fine copy on a coarse edge, face or cell interpolating its neighbours in proportion to the
    moduli of the fine edges between them, Dendy's collapsed-stencil weights in scalar form)
    does not help: with the element-local pattern of the trilinear ``P`` — what keeps the
    coarse stencil at 27 points — the only weights that interpolate the rigid rotations
    exactly are the trilinear ones, and giving rotations up costs more than the contrast
    gains.
``"box"`` — the plain lattice hierarchy (kept for comparison)
    Coarse voxels are the 2 × 2 × 2 boxes of the bounding box, whatever the mask inside:
    they bridge thin gaps. ``coarse="rediscretise"`` (its default): hex8 on voxels of twice
    the size with the arithmetic mean of the 8 child moduli (empty children count 0);
    ``"galerkin"``: level 1 is ``Pᵀ A₀ P`` applied matrix-free through the fine kernel,
    deeper levels rediscretised. Coarse Dirichlet DOFs: fixed if any fine DOF within one
    fine node is fixed.

What limits the box hierarchy on lungs is mostly the cut coarse cells at the irregular
boundary and heterogeneous moduli (composite rediscretised levels alone gain little): the
exact Galerkin levels fix both, and the composite pieces keep them from coupling what the
mask separates, so the topology hierarchy with Galerkin levels takes far fewer CG iterations
on lungs, phantoms and separated blocks. Hence the default. Cost: the Galerkin levels store
~25 3 × 3 blocks per coarse node, plus the transfers, and their set-up is longer than the box
hierarchy's; the solve phase is shorter wherever the iterations drop. The iteration counts
and times of the hierarchies are in the solver benchmark's tables
(``benchmarks/bench_solver.py``, ``docs/benchmarks``).

Storage (``storage=``, ``coarse_dtype=``; defaults ``"auto"``: see below). ``"auto"``
(:meth:`GeometricMultigrid.auto_storage`) stores the V-cycle compactly on the topology
hierarchy of a mask that leaves part of its lattice empty — every lung — and in the box
otherwise (full lattices, the box hierarchy). With
``storage="compact"`` the finest level runs on
:class:`~voxlung.mechanics.operator.CompactElasticityOperator` (moduli, connectivity, masks,
Jacobi diagonal and smoother vectors over active voxels and nodes only, the product over
active voxels only); a compact operator passed in keeps CG's vectors compact too.
``coarse_dtype="float32"`` halves the Galerkin matrices. The composite transfers store only
their pattern (every trilinear weight is 1 / row length). A compact hierarchy also stores
each Galerkin level by its upper triangle (applied by a layer-parity symmetric product,
:func:`~voxlung.kernels.agglomerate.bsr_sym_apply_acc`), restricts by scattering ``P``'s
rows (no ``Pᵀ`` stored), updates its smoothers' residuals in place (``r −= A d``: no vector
for ``A d`` on any level) and lends CG its finest residual vector for ``A p``
(:meth:`GeometricMultigrid.work_vector`); on every hierarchy the smoothers' ``D⁻¹`` is
float32 (preconditioner-only data; it changes no iteration count).

Where the memory goes. The arrays at a solve's peak are CG's vectors and right-hand side,
the finest smoother's two vectors and ``D⁻¹``, the level-1 Galerkin upper triangle (the
largest coarse item) and the deeper levels, the fine connectivity, moduli, node indices and
mask, the transfers, the coarse levels' vectors, the structure kept for
:meth:`~voxlung.mechanics.multigrid.GeometricMultigrid.update` and the coarsest LU. Beyond
the arrays, the process keeps glibc heap resident that no array holds (numba-made arrays,
SuperLU); :func:`~voxlung.mechanics.multigrid.hierarchy.release_free_heap` returns the free
part after the set-up, and ``MALLOC_MMAP_THRESHOLD_`` in the environment (not set by
voxlung) makes large blocks always go back to the OS. The memory per DOF of each layout is
in the solver benchmark's tables.

The coarsest level and a mixed-precision smoother. The topology hierarchy with Galerkin
levels coarsens to ≤ 600 nodes (``coarse_nodes``; 3000 for the other hierarchies): one
level more and a much smaller coarsest level and SuperLU factorisation, for the same CG
iterations (the factorisation's workspace stays resident in the C heap, so the saving is
more than the factors). ``smoother_dtype="float32"`` (every level's smoother vectors in
float32; CG, its operator and its residual in float64) saves memory for the same
iterations and the same solution to rounding, but not time: the element product is
compute-bound, not memory-bound, so with float32 vectors it only gains conversions, and
the fused vector updates it speeds up are a small part of an iteration. So float64 is the
default below :data:`SMOOTHER32_DOFS` free DOFs, and float32 an option where memory binds.

What is compact by default. The system a caller holds
(:meth:`MechanicsProblem.discretise <voxlung.mechanics.problem.MechanicsProblem.discretise>`)
stays in the box: its operator, right-hand side and everything the inverse, poroelastic and
nonlinear solvers read. The V-cycle of a lung-like mask is compact (``storage="auto"``),
with float32 Galerkin blocks (``coarse_dtype="auto"``), and
:class:`~voxlung.mechanics.solvers.LinearSolver` runs CG on the V-cycle's compact fine
operator (``cg_storage="auto"``: :attr:`GeometricMultigrid.compact_operator`,
:meth:`GeometricMultigrid.apply_compact`, :func:`~voxlung.mechanics.solvers.pcg_with`):
the right-hand side is gathered onto the active nodes once per solve (CG's residual then
lives in it), CG's iterate and two of its vectors live in the box solution's memory, and
the iterate is scattered over the box in place at the end. Compressing the whole system
before the solve and dropping the box system
(:meth:`ElasticityOperator.compact <voxlung.mechanics.operator.ElasticityOperator.compact>`,
the solver benchmark's ``compact`` variant) saves the box system itself on top (right-hand
side, moduli and masks over the box). The two-right-hand-side pair path
(:meth:`GeometricMultigrid.apply_pair`) needs box storage.

Chest-wall springs enter every coarse level lumped: the diagonal (axis) springs as
``Σ_f P_fc s_f`` per coarse DOF, the 3 × 3 nodal blocks of the normal springs
(``k A n nᵀ``) as ``Σ_f P_fc W_f S_f W_f`` on the coarse node's diagonal block (row-sum
lumping of ``Pᵀ S P``; exact for rigid translations). Normal springs can take a few more
CG iterations than axis springs: the sliding they leave free is softer.

Smoothing: Chebyshev polynomials in ``D⁻¹A`` (Jacobi-preconditioned) of degree
``degree``, pre and post, on ``[λ_max / smooth_ratio, λ_max]`` with ``λ_max`` from
CG-Lanczos; the V-cycle is symmetric, so it is a valid CG preconditioner. Each V-cycle
costs ``2 · degree`` fine products, CG one more. The default, degree 7 on
``[λ_max/60, λ_max]``, was chosen on the topology hierarchy (the solver benchmark's POPI
case) as the best trade between CG iterations and fine products per solve: a wider
interval smooths more of the spectrum at no cost, a higher degree buys fewer iterations
with more products, and lowering the coarse levels' degree costs iterations. The
smoother's vector updates are fused numba kernels (:mod:`voxlung.kernels.vector`), and
levels with fewer than
:data:`~voxlung.mechanics.operator.PARALLEL_MIN_DOFS` unknowns run on one thread. The
coarsest level (≤ ``coarse_nodes`` nodes: by default 600 on the topology hierarchy with
Galerkin levels, 3000 otherwise) is assembled and factorised (SuperLU).

Repeated solves: :meth:`GeometricMultigrid.update` refreshes the hierarchy for new moduli
on the same mask and constraints, re-using all the structure (see its docstring for the
cost).

Layout of the package (the roles of pyamg's ``multilevel`` / ``relaxation`` split):

- :mod:`.hierarchy` — coarsening, coarse constraints and springs, the composite pieces and
  the Galerkin set-up (what is built once, and what new moduli refresh);
- :mod:`.levels` — the coarse levels' operators and the coarsest factorisation;
- :mod:`.transfers` — prolongation and restriction;
- :mod:`.smoothers` — Chebyshev / Jacobi relaxation and its ``λ_max`` estimate;
- :mod:`.cycle` — the V-cycle (one vector or a pair);
- :mod:`.multilevel` — :class:`GeometricMultigrid`, the preconditioner object that holds
  them.
"""

from voxlung.mechanics.multigrid.hierarchy import (
    COARSE_NODES_GALERKIN,
    COARSE_NODES_REDISCRETISED,
    COARSEN_AXES,
    COARSENINGS,
    SEMI_RATIO,
    coarsen_E,
    coarsening_factors,
)
from voxlung.mechanics.multigrid.multilevel import (
    COARSE_DTYPES,
    SMOOTHER32_DOFS,
    SMOOTHER_DTYPES,
    STORAGE_CHOICES,
    GeometricMultigrid,
)

__all__ = ["GeometricMultigrid", "coarsen_E", "COARSENINGS", "STORAGE_CHOICES", "COARSE_DTYPES",
           "SMOOTHER_DTYPES", "SMOOTHER32_DOFS", "COARSEN_AXES", "SEMI_RATIO",
           "COARSE_NODES_GALERKIN", "COARSE_NODES_REDISCRETISED", "coarsening_factors"]
