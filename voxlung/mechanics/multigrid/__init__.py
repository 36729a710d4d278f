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
    most one CG iteration there for ~25 stored 3 × 3 blocks per coarse node. So the default
    builds the box hierarchy with rediscretised levels down to ≤ 600 nodes on it
    (:meth:`GeometricMultigrid.auto_coarsening`; measured below and in the README).
Semi-coarsening (``coarsen_axes="auto"``, the default of ``"topology"``): a level whose
    voxels are anisotropic halves only its fine axes (:func:`coarsening_factors`; e.g. the
    full-resolution CT's 0.98 × 0.98 × 2 mm voxels → 1.95 × 1.95 × 2 mm, then every axis). The
    in-plane couplings of such voxels are stronger than the ones along z, so the point smoother
    leaves errors that are smooth in x and y only, and a level halved along z as well (1.95 ×
    1.95 × 4 mm cells) cannot represent them: on the full-resolution POPI lungs (HU E) 24 CG
    iterations against 15 on the 2 mm CT, with homogeneous E 14 against 11; a 40 × 80 × 80 crop
    of them (clamped on its cut faces) took 20 (HU) and 10 (homogeneous) iterations, the same
    crop on cubic voxels 15 and 7, and semi-coarsened 15 and 7. On the whole lungs
    semi-coarsening gives 18 (see ``coarsen_axes``). The transfers stay trilinear (factor-1 axes
    interpolate nothing) and every Galerkin level exact. A modulus-weighted prolongation (each
    fine copy on a coarse edge, face or cell interpolating its neighbours in proportion to the
    moduli of the fine edges between them, Dendy's collapsed-stencil weights in scalar form) was
    tried on the same crop and gave 22 instead of 20 (HU) and 9 instead of 10 (homogeneous):
    with the element-local pattern of the trilinear ``P`` — what keeps the coarse stencil at 27
    points — the only weights that interpolate the rigid rotations exactly are the trilinear
    ones, and giving rotations up costs more than the contrast gains.
``"box"`` — the plain lattice hierarchy (the scheme before, kept for comparison)
    Coarse voxels are the 2 × 2 × 2 boxes of the bounding box, whatever the mask inside:
    they bridge thin gaps. ``coarse="rediscretise"`` (its default): hex8 on voxels of twice
    the size with the arithmetic mean of the 8 child moduli (empty children count 0);
    ``"galerkin"``: level 1 is ``Pᵀ A₀ P`` applied matrix-free through the fine kernel,
    deeper levels rediscretised. Coarse Dirichlet DOFs: fixed if any fine DOF within one
    fine node is fixed.

Measured (smoother then degree 6 on ``[λ_max/30, λ_max]``; rtol 1e-8, pleural pressure
−100 Pa, anchors apex | hilum; CG iterations, the
2-core machine shared with other jobs, so seconds are indicative only; ``/tmp/mg`` scripts
of the study are quoted in the merge report):

=================================  ========  ==================  ==================
case (free DOFs)                   box       topology, redisc.   topology, Galerkin
=================================  ========  ==================  ==================
POPI lungs 2 mm, E = 5 kPa (2.1M)  25        23                  12
POPI lungs 2 mm, E from HU (2.1M)  27        24                  13
phantom lungs "quick" (0.44 M)     27        27                  13
two 16³ blocks, 1-voxel bridge     15        10                  7
two 16³ blocks apart               14        7                   5
one 16³ block                      7         7                   5
cubes 32³ / 48³ / 64³              14/12/13  14/12/13            13/12/12
=================================  ========  ==================  ==================

What limits the box hierarchy on lungs is mostly the cut coarse cells at the irregular
boundary and heterogeneous moduli (on the phantom the composite rediscretised levels gain
nothing, pyamg smoothed aggregation needs 26): the exact Galerkin levels fix both, and the
composite pieces keep them from coupling what the mask separates. Hence the default.
Cost: the Galerkin levels store ~25 3 × 3 blocks per coarse node — on the POPI lungs
240 MB, 112 B per fine DOF (level 1: 204 MB), plus 24 B per fine DOF of transfers — and
their setup measured 1.2× (POPI), 1.8× (phantom) and 2.0× (cubes 48³, 64³) the box setup;
the solve phase is shorter wherever the iterations drop.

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
float32 (preconditioner-only data; no iteration count changed: POPI 2 mm and full
resolution, test lungs).

Measured on the POPI lungs at 2 mm (HU E, 2.14 M DOF, rtol 1e-8; child-process peak RSS
growth over the loaded inputs, loaded machine): box 486 B/DOF; compact operator + compact
V-cycle 262; + float32 Galerkin 215; with the compact layout above 154.5 (HU and
homogeneous E alike, 4 runs within 0.1; 17 and 12 CG iterations, the same final residuals
to 8 digits; set-up peak 267 MB, solve peak 316 MB over the inputs). Of that RSS, the
arrays (tracemalloc at the first CG iteration) are 262 MB = 128 B/DOF; the rest is glibc
heap kept resident and untraced (numba-made arrays, SuperLU): with
``MALLOC_MMAP_THRESHOLD_=1048576`` in the environment (large blocks always returned to the
OS; not set by voxlung) the case measured 133 B/DOF one step before the last index
savings. The
arrays at the peak, per DOF: CG's four vectors 32 and the right-hand side 8; the finest
smoother's two vectors and float32 ``D⁻¹`` 20; the level-1 Galerkin upper triangle 25
(float32 blocks + indices) and the deeper levels 4; the fine connectivity, moduli, node
indices and mask 15; the transfers 7; the coarse levels' vectors 6; the structure kept for
:meth:`~voxlung.mechanics.multigrid.GeometricMultigrid.update` 4; the coarsest LU 4.
Full-resolution POPI (8.4 M DOF) compact + float32:
1.71 GB process peak (0.64 GB of it the loaded inputs), 1.08 GB growth = 134 B/DOF, 27
iterations — before this layout 2.29 GB peak, 1.65 GB growth, 27 iterations (box storage:
4.95 GB process peak). By phase (growth retained / peak): discretised 332 / 686 MB (the box
system before compression), preconditioner built 717 / 915 MB, solve peak 1075 MB.

The coarsest level and a mixed-precision smoother (POPI lungs 2 mm, compact + float32
Galerkin matrices, the solver benchmark's protocol: child-process peak RSS growth over the
loaded inputs, timings loaded, 2026-12-20). The topology hierarchy with Galerkin levels now
coarsens to ≤ 600 nodes (``coarse_nodes``; 3000 before and for the other hierarchies): one
level more, a coarsest level of 196 node copies instead of 714, SuperLU factors of 1.1 MB
instead of 8.0 MB, the same CG iterations (15 HU, 11 homogeneous) and 140.6 / 140.7 B per
DOF instead of 155.0 / 155.0 (more than the factors: the factorisation's workspace stayed
resident in the C heap). ``smoother_dtype="float32"`` on top (every level's smoother
vectors in float32; CG, its operator and its residual in float64): 129.8 / 129.8 B/DOF,
the same iterations, final residuals equal to 7 digits, solutions 4e-15 apart — but a
slower CG phase (in one process on one system, hierarchies built in turn, medians of 3
interleaved rounds: see the README's mechanics section), because the element product is
compute-bound, not memory-bound: with float32 vectors it only gains conversions (the finest
in-place product 1.06–1.10 × the float64 one's time; float32 moduli and element matrix as
well: 1.06 ×), while the fused vector updates, 7 % of an iteration, ran 1.7–1.9 × faster. So
float64 stays the default and float32 is an option where memory binds.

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
the iterate is scattered over the box in place at the end. Measured on the POPI lungs at
2 mm (HU E, 2.14 M DOF; solver benchmark, child-process peak RSS growth over the loaded
inputs, quiet 2-core machine, 2026-12-22): CG in the box under the compact V-cycle 311
B/DOF; CG on the compact operator 217; + float32 Galerkin blocks 193; + the lent memory
185 (10.2 s, 15 iterations; homogeneous E 8.5 s, 11) — against 140 when the whole system
is compressed before the solve and the box system dropped (the benchmark's ``compact``
variant, :meth:`ElasticityOperator.compact
<voxlung.mechanics.operator.ElasticityOperator.compact>`: 10.1 s). The difference is the
box system itself (right-hand side, moduli and masks over the box: 104 MB = 48 B/DOF by
tracemalloc). The full-resolution lungs (8.4 M DOF) on the default path: 1990 MiB process
peak (640 MiB of it the loaded inputs), 24 iterations. The two-right-hand-side pair path
(:meth:`GeometricMultigrid.apply_pair`) needs box storage.

Chest-wall springs enter every coarse level lumped: the diagonal (axis) springs as
``Σ_f P_fc s_f`` per coarse DOF, the 3 × 3 nodal blocks of the normal springs
(``k A n nᵀ``) as ``Σ_f P_fc W_f S_f W_f`` on the coarse node's diagonal block (row-sum
lumping of ``Pᵀ S P``; exact for rigid translations). Measured on the quick phantom
(demo scene, rtol 1e-8): CG iterations pressure 17 → 16, gravity 18 → 18 from axis to
normal springs; on an anchored 24 × 28 × 36 ellipsoid 5 → 7 (topology) and 7 → 11 (box) —
the sliding the normal springs leave free is softer.

Smoothing: Chebyshev polynomials in ``D⁻¹A`` (Jacobi-preconditioned) of degree
``degree``, pre and post, on ``[λ_max / smooth_ratio, λ_max]`` with ``λ_max`` from
CG-Lanczos; the V-cycle is symmetric, so it is a valid CG preconditioner. Degree 7 on
``[λ_max/60, λ_max]`` (the default since the solver benchmark's POPI case; before: degree 6
on ``[λ_max/30, λ_max]``) was chosen by measurement on the topology hierarchy (run with
compact storage + float32 Galerkin matrices, which keep box storage's iteration counts;
rtol 1e-8; CG iterations with HU / homogeneous E on the solver benchmark's POPI 2 mm case;
each V-cycle costs ``2 · degree`` fine products, CG one more):

==============================  ===========  ============================================
degree / interval ratio         iterations   fine products per solve (HU)
==============================  ===========  ============================================
6 / 30 (the old default)        17 / 12      221
6 / 60, 6 / 100                 16 / 11      208
5 / 60                          17 / –       187
7 / 60 (default)                15 / 11      225
7 / 100                         15 / –       225
8 / 30                          15 / 11      255
8 / 60                          14 / 10      238
6 / 60, coarse degree 4; 3      18; 19 (HU)  –
==============================  ===========  ============================================

so 7 / 60 is the cheapest setting with ≤ 15 iterations, at the old default's work (the
wider interval smooths more of the spectrum at no cost; lowering the coarse levels' degree
costs iterations). On the benchmark's random-modulus cubes 32³ / 48³ / 64³ (topology
coarsening, box storage) it took 12 / 11 / 11 iterations against 13 / 12 / 12, the same
time within the noise of the loaded machine. Earlier, on the box hierarchy, degrees 3…12
had cost about the same time to rtol 1e-8. The smoother's vector updates are fused numba
kernels (:mod:`voxlung.kernels.vector`), and levels with fewer than
:data:`~voxlung.mechanics.operator.PARALLEL_MIN_DOFS` unknowns run on one thread. The
coarsest level (≤ ``coarse_nodes`` nodes: by default 600 on the topology hierarchy with
Galerkin levels, 3000 otherwise) is assembled and factorised (SuperLU).

Repeated solves: :meth:`GeometricMultigrid.update` refreshes the hierarchy for new moduli
on the same mask and constraints, re-using all the structure (see its docstring for the
measured cost).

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
