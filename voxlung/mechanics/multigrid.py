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
:meth:`GeometricMultigrid.update` 4; the coarsest LU 4. Full-resolution POPI (8.4 M DOF),
compact + float32:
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.kernels import agglomerate as _ag
from voxlung.kernels import hex8 as _hex8
from voxlung.kernels import pair as _pair
from voxlung.kernels import transfer as _t
from voxlung.kernels import vector as _v
from voxlung.mechanics import operator as _op
from voxlung.mechanics.element import modal_stiffness, reference_stiffness
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.threads import serial_below

__all__ = ["GeometricMultigrid", "coarsen_E", "COARSENINGS", "STORAGE_CHOICES", "COARSE_DTYPES"]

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

#: Coarse-space constructions (see the module docstring); ``"auto"`` picks one of them.
COARSENINGS = ("auto", "box", "topology")
#: axes the topology hierarchy coarsens (``coarsen_axes=``): ``"auto"`` semi-coarsens
#: anisotropic levels (:func:`coarsening_factors`), ``"all"`` halves every axis
COARSEN_AXES = ("auto", "all")
#: ``coarsen_axes="auto"``: an axis is halved when its spacing is below this fraction of
#: the coarsest axis's
SEMI_RATIO = 0.7

#: Fused numba vector updates in the smoother (False: the NumPy reference path).
_FUSED = True

#: Relative diagonal shift of a factorised Galerkin coarsest level (see ``_setup_coarsest``).
_COARSE_SHIFT = 1e-9

#: Default ``coarse_nodes`` of the topology hierarchy with Galerkin levels (and of the box
#: hierarchy ``coarsening="auto"`` builds on a full lattice), and of the others.
COARSE_NODES_GALERKIN = 600
COARSE_NODES_REDISCRETISED = 3000

#: Storage of the smoothers' inverse diagonals ``D⁻¹`` (preconditioner-only data).
_DINV_DTYPE = np.float32


def _release_free_heap() -> None:
    """Return the C heap's free pages to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    The set-up's temporaries (element matrices, index arrays, Lanczos vectors) are freed
    into heap holes that glibc keeps resident (its mmap threshold rises to the size of the
    largest block freed, up to 32 MB, so later arrays below that come from the heap). On the
    POPI lungs at 2 mm this returned 15 MB after the set-up (resident 251 → 236 MB over the
    loaded inputs); it does not bound the solve's own heap growth. Milliseconds per set-up."""
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC = None


def coarsen_E(E: np.ndarray) -> np.ndarray:
    """Arithmetic mean of the 8 children of each coarse voxel (missing children count 0)."""
    nz, ny, nx = E.shape
    pad = [(0, n % 2) for n in E.shape]
    Ep = np.pad(E, pad)
    return Ep.reshape((nz + 1) // 2, 2, (ny + 1) // 2, 2, (nx + 1) // 2, 2).mean(axis=(1, 3, 5))


def _coarsen_fixed(fixed: np.ndarray, coarse_shape) -> np.ndarray:
    grown = ndimage.maximum_filter(fixed, size=(3, 3, 3, 1), mode="constant", cval=False)
    out = np.zeros(tuple(coarse_shape) + (3,), dtype=bool)
    sub = grown[::2, ::2, ::2]
    out[:sub.shape[0], :sub.shape[1], :sub.shape[2]] = sub
    return out


def _same_springs(a, b) -> bool:
    """The same diagonal and block springs on two operators."""
    def same(x, y):
        return (x is None) == (y is None) and (x is None or np.array_equal(x, y))

    ab, bb = a.spring_blocks, b.spring_blocks
    return same(a.springs, b.springs) and (ab is None) == (bb is None) and (
        ab is None or (np.array_equal(ab[0], bb[0]) and np.array_equal(ab[1], bb[1])))


def _lump_blocks(blocks_f, wf_rows, p_ptr, p_col, p_w):
    """Lumped ``Pᵀ (W_f S W_f) P`` of nodal 3 × 3 spring blocks: each fine block, masked by
    the fine free DOFs, goes to the coarse copies of its prolongation row with the weights of
    ``P`` (row-sum lumping, as for the diagonal springs). Returns ``(rows_c, blocks_c)``."""
    rows, B = blocks_f
    w = wf_rows[rows].astype(np.float64)
    B = B * w[:, :, None] * w[:, None, :]
    cnt = (p_ptr[rows + 1] - p_ptr[rows]).astype(np.int64)
    start = np.repeat(p_ptr[rows].astype(np.int64) - (np.cumsum(cnt) - cnt), cnt)
    e = start + np.arange(int(cnt.sum()))
    src = np.repeat(np.arange(rows.size), cnt)
    cols, inv = np.unique(p_col[e], return_inverse=True)
    Bc = np.zeros((cols.size, 3, 3))
    np.add.at(Bc, inv, p_w[e][:, None, None] * B[src])
    return cols.astype(np.int64), Bc


def _restrict_blocks_box(cur, cshape):
    """Lumped restriction of ``cur``'s block springs to the coarse lattice ``cshape``."""
    nodes, B = cur.spring_blocks
    ones = np.ones(cur.shape, dtype=np.uint8)
    ones_c = np.ones(tuple(cshape) + (3,), dtype=np.uint8)
    Bc = np.zeros(tuple(cshape) + (3, 3))
    for a in range(3):
        fa = np.zeros(cur.shape)
        fa.reshape(-1, 3)[nodes] = B[:, a, :]
        ca = np.zeros(tuple(cshape) + (3,))
        _t.restrict(fa, ones, ones_c, ca)
        Bc[..., a, :] = ca
    Bv = Bc.reshape(-1, 3, 3)
    nodes_c = np.flatnonzero(np.abs(Bv).reshape(-1, 9).max(1) > 0)
    return nodes_c, np.ascontiguousarray(Bv[nodes_c])


class _GalerkinLevel:
    """``W_c Pᵀ A_f P W_c`` applied matrix-free through the finer operator."""

    def __init__(self, fine, free_c: np.ndarray):
        self.fine = fine
        self.free = free_c
        self.shape = free_c.shape
        self._xf = np.empty(fine.shape)
        self._yf = np.empty(fine.shape)
        self._diag = None

    def apply(self, x, out=None):
        if out is None:
            out = np.empty(self.shape)
        self._xf[...] = 0.0
        _t.prolong_add(x, self.free, self.fine.free, self._xf)
        self.fine.apply_masked(self._xf, self._yf)
        _t.restrict(self._yf, self.fine.free, self.free, out)
        return out

    apply_masked = apply

    def diagonal(self):
        if self._diag is None:
            d = np.zeros(self.shape)
            z = np.zeros(self.shape)
            y = np.empty(self.shape)
            for ck in range(2):
                for cj in range(2):
                    for ci in range(2):
                        for c in range(3):
                            z[...] = 0.0
                            z[ck::2, cj::2, ci::2, c] = 1.0
                            self.apply(z * self.free, y)
                            d[ck::2, cj::2, ci::2, c] = y[ck::2, cj::2, ci::2, c]
            self._diag = d * self.free
        return self._diag

# (k, j, i) offsets of the 8 local nodes a = di + 2 dj + 4 dk
_OFF_KJI = np.array([[(a >> 2) & 1, (a >> 1) & 1, a & 1] for a in range(8)], dtype=np.int64)


class _PieceOperator:
    """``W (K + S) W`` on a piece mesh (a composite coarse level, :mod:`.kernels.agglomerate`).

    Vectors are compressed over node copies: shape ``(n_nodes, 3)``.
    """

    def __init__(self, conn, E, layer_ptr, npos, spacing, nu, fixed, springs, integration,
                 blocks=None):
        self.conn = conn
        self.E = E
        self.layer_ptr = layer_ptr
        self.npos = npos
        self.spacing = np.asarray(spacing, dtype=np.float64)
        self.nu = nu
        self.integration = integration
        self.K_ref = reference_stiffness(self.spacing, nu, integration=integration)
        self._modal = modal_stiffness(self.K_ref)
        self.fixed = fixed
        self.free = (~fixed).astype(np.uint8)
        self.springs = springs
        self.blocks = blocks
        self.shape = (npos.shape[0], 3)
        self._sx = None

    def with_E(self, E) -> _PieceOperator:
        return _PieceOperator(self.conn, E, self.layer_ptr, self.npos, self.spacing, self.nu,
                              self.fixed, self.springs, self.integration, self.blocks)

    def apply_masked(self, x, out):
        rows, cols, vals = self._modal
        _ag.piece_apply(x, self.conn, self.E, self.layer_ptr, rows, cols, vals, out)
        if self.springs is not None:
            if self._sx is None:
                self._sx = np.empty(self.shape)
            np.multiply(self.springs, x, out=self._sx)
            out += self._sx
        if self.blocks is not None:
            _hex8.node_blocks_add(x, self.blocks[0], self.blocks[1], out)
        out *= self.free
        return out

    apply = apply_masked

    def diagonal(self):
        return _op.piece_mesh_diagonal(self.conn, self.E, self.K_ref, self.free, self.springs,
                                       self.blocks)

    def assemble(self, compress: bool = True):
        """Constrained BSR matrix (identity rows on fixed DOFs) and ``nodes = arange(n)``."""
        n = self.shape[0]
        dof = (3 * self.conn[:, :, None] + np.arange(3)).reshape(-1, 24)
        vals = self.E[:, None, None] * self.K_ref[None]
        rows = np.broadcast_to(dof[:, :, None], vals.shape).ravel()
        cols = np.broadcast_to(dof[:, None, :], vals.shape).ravel()
        A = sp.coo_matrix((vals.ravel(), (rows, cols)), shape=(3 * n, 3 * n)).tocsr()
        if self.springs is not None:
            A = A + sp.diags(self.springs.ravel())
        if self.blocks is not None:
            rows, B = self.blocks
            r3 = (3 * rows[:, None] + np.arange(3))
            A = A + sp.coo_matrix((B.ravel(), (np.repeat(r3, 3, axis=1).ravel(),
                                               np.tile(r3, (1, 3)).ravel())),
                                  shape=A.shape).tocsr()
        w = self.free.ravel().astype(np.float64)
        W = sp.diags(w)
        A = W @ A @ W + sp.diags(1.0 - w)
        return sp.bsr_matrix(A, blocksize=(3, 3)), np.arange(n)


class _AssembledOperator:
    """Assembled Galerkin level ``W_c Pᵀ A P W_c`` (block CSR, 3 × 3 blocks; identity rows on
    removed DOFs) of the composite hierarchy. Vectors ``(n_nodes, 3)``.

    ``layer_ptr`` given: the matrix is stored by its upper triangle only (``pattern`` from
    :func:`voxlung.kernels.agglomerate.bsr_upper_pattern`, half the memory) and applied by
    :func:`~voxlung.kernels.agglomerate.bsr_sym_apply` over the node copies' lattice layers
    ``layer_ptr``; otherwise every block is stored (the pair path's
    :func:`voxlung.kernels.pair.bsr_apply2` reads full storage)."""

    def __init__(self, pattern, data, free, springs=None, blocks=None, dtype=np.float64,
                 layer_ptr=None):
        self.indptr, self.indices, self.diagpos = pattern
        self.layer_ptr = layer_ptr
        self.symmetric = layer_ptr is not None
        self.free = free
        self.shape = (free.shape[0], 3)
        idx = np.arange(3)
        if springs is not None:  # lumped foundation springs on the diagonal
            data[self.diagpos[:, None], idx, idx] += springs * free
        if blocks is not None:  # lumped block springs W_c (Σ P S_f) W_c on the diagonal
            rows, B = blocks
            w = free[rows].astype(np.float64)
            data[self.diagpos[rows]] += B * w[:, :, None] * w[:, None, :]
        fixed = free == 0
        dd = data[self.diagpos]  # (n, 3, 3) copy
        dd[:, idx, idx] = np.where(fixed, 1.0, dd[:, idx, idx])
        data[self.diagpos] = dd
        self.data = data if data.dtype == dtype else data.astype(dtype)

    def apply_masked(self, x, out):
        if self.symmetric:
            _ag.bsr_sym_apply(self.indptr, self.indices, self.data, self.layer_ptr, x, out)
        else:
            _ag.bsr_apply(self.indptr, self.indices, self.data, x, out)
        return out

    apply = apply_masked

    @property
    def in_place_residual(self) -> bool:
        """True when :meth:`apply_sub` runs in place (upper-triangle storage)."""
        return self.symmetric

    def apply_sub(self, x, out):
        """``out −= A x`` (in place for upper-triangle storage: no vector for ``A x``)."""
        if self.symmetric:
            return _ag.bsr_sym_apply_acc(self.indptr, self.indices, self.data,
                                         self.layer_ptr, x, -1.0, out)
        out -= self.apply_masked(x, np.empty(self.shape))
        return out

    def diagonal(self):
        idx = np.arange(3)
        return self.data[self.diagpos][:, idx, idx].astype(np.float64) * self.free

    def assemble(self, compress: bool = True):
        n = self.shape[0]
        if self.symmetric:
            return _ag.bsr_sym_full(self.indptr, self.indices, self.data), np.arange(n)
        A = sp.bsr_matrix((self.data, self.indices, self.indptr), shape=(3 * n, 3 * n))
        return A, np.arange(n)


class _BoxTransfer:
    """Lattice transfers of the ``"box"`` hierarchy (masked trilinear ``P`` and ``Pᵀ``)."""

    def __init__(self, fine_free, coarse_free):
        self.wf, self.wc = fine_free, coarse_free

    def restrict(self, rf, out):
        _t.restrict(rf, self.wf, self.wc, out)

    def prolong_add(self, xc, out):
        _t.prolong_add(xc, self.wc, self.wf, out)


class _PieceTransfer:
    """Composite transfers (CSR ``P`` and ``Pᵀ`` between node copies). Only the pattern is
    stored (``p = (p_ptr, p_col)``, ``r = (r_ptr, r_row)``): every weight of the trilinear
    ``P`` is ``1 / row length`` (:func:`voxlung.kernels.agglomerate.prolong_add_rows`).

    ``layer_ptr`` given (compact hierarchies: fine rows sorted by lattice layer, no
    ``rowmap``): ``Pᵀ`` is not stored; the restriction scatters ``P``'s rows
    (:func:`voxlung.kernels.agglomerate.restrict_scatter`)."""

    def __init__(self, p, r, rowmap, fine_free, coarse_free, layer_ptr=None):
        self._p, self._rowmap = p[:2], rowmap  # empty: the identity (compact levels)
        self.layer_ptr = layer_ptr
        self._r = None if layer_ptr is not None else r[:2]
        self.wf = fine_free.reshape(-1, 3)
        self.wc = coarse_free

    @property
    def rowmap(self) -> np.ndarray:
        """Row of the fine vector array of each row of ``P`` (a new ``arange`` when the map
        is the identity, which is then not stored)."""
        if self._rowmap.size == 0:
            return np.arange(self._p[0].size - 1, dtype=np.int32)
        return self._rowmap

    @property
    def p(self):
        """``(p_ptr, p_col, p_w)``: CSR of ``P`` by fine row (weights rebuilt, a new array)."""
        return (*self._p, _ag.row_weights(self._p[0]))

    def restrict(self, rf, out):
        if self._r is None:
            _ag.restrict_scatter(self._p[0], self._p[1], self.layer_ptr, rf.reshape(-1, 3),
                                 self.wf, self.wc, out)
            return
        r_ptr, r_row = self._r
        _ag.restrict_rows(r_ptr, r_row, self._p[0], self._rowmap, rf.reshape(-1, 3), self.wf,
                          self.wc, out)

    def prolong_add(self, xc, out):
        p_ptr, p_col = self._p
        _ag.prolong_add_rows(p_ptr, p_col, self._rowmap, xc, self.wc, self.wf,
                             out.reshape(-1, 3))


def _fine_piece_mesh(op: ElasticityOperator):
    """The fine lattice as a piece mesh: elements = active voxels, copies = active nodes."""
    if op.storage == "compact":  # already a piece mesh: rows are the compact node indices
        epos = np.stack(np.unravel_index(op.voxels, op.voxel_shape), axis=1).astype(np.int64)
        npos = np.stack(np.unravel_index(op.nodes, op.node_shape), axis=1).astype(np.int64)
        return epos, op.conn, npos, np.arange(op.nodes.size, dtype=np.int32), None
    vox = np.flatnonzero(op.E.ravel() > 0)
    epos = np.stack(np.unravel_index(vox, op.E.shape), axis=1).astype(np.int64)
    rowmap = np.flatnonzero(op.active.ravel())
    index = np.full(int(np.prod(op.node_shape)), -1, dtype=np.int32)
    index[rowmap] = np.arange(rowmap.size, dtype=np.int32)
    corners = epos[:, None, :] + _OFF_KJI[None]
    flat = np.ravel_multi_index(tuple(corners[..., d] for d in range(3)), op.node_shape)
    conn = index[flat]
    npos = np.stack(np.unravel_index(rowmap, op.node_shape), axis=1).astype(np.int64)
    return epos, conn, npos, rowmap, vox


def coarsening_factors(spacing, rule: str = "auto") -> tuple[int, int, int]:
    """Coarsening factor per lattice axis ``(k, j, i)`` for a level of ``spacing``
    ``(hx, hy, hz)`` (mm or kernel units): ``rule="all"`` halves every axis; ``"auto"``
    halves only the axes finer than ``SEMI_RATIO`` × the coarsest one (semi-coarsening of
    an anisotropic lattice, e.g. 0.98 × 0.98 × 2 mm → the in-plane axes only, giving
    1.95 × 1.95 × 2 mm), every axis when none is."""
    if rule == "all":
        return (2, 2, 2)
    h = np.asarray(spacing, dtype=np.float64)[::-1]  # (hz, hy, hx): lattice axes k, j, i
    fine = h < SEMI_RATIO * h.max()
    if not fine.any():
        return (2, 2, 2)
    return tuple(2 if f else 1 for f in fine)


def _coarsen_piece_mesh(epos, conn, n_nodes, factors=(2, 2, 2)):
    """Composite coarsening with coarse elements sorted by lattice cell and coarse node
    copies by lattice node (memory locality). Returns ``(parent, cpos, cconn, cnpos)``."""
    parent, cpos, cconn, ncn = _ag.coarsen_pieces(epos, conn, n_nodes, *factors)
    order = np.lexsort((cpos[:, 2], cpos[:, 1], cpos[:, 0]))
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    parent = inv[parent]
    cpos = cpos[order]
    cconn = cconn[order]
    cnpos = np.empty((ncn, 3), dtype=np.int64)
    cnpos[cconn.ravel()] = (cpos[:, None, :] + _OFF_KJI[None]).reshape(-1, 3)
    norder = np.lexsort((cnpos[:, 2], cnpos[:, 1], cnpos[:, 0]))
    ninv = np.empty_like(norder)
    ninv[norder] = np.arange(norder.size)
    cconn = ninv[cconn].astype(np.int32)
    return parent, cpos, cconn, cnpos[norder]


def _layer_ptr(cpos):
    nlay = int(cpos[:, 0].max()) + 1 if cpos.size else 0
    return np.searchsorted(cpos[:, 0], np.arange(nlay + 1)).astype(np.int64)


@dataclass
class _Level:
    op: object               # .apply(x, out), .diagonal(), .free, .shape
    transfer: object         # .restrict(r_fine, out_coarse), .prolong_add(x_coarse, out_fine)
    dinv: np.ndarray
    lmax: float
    r: np.ndarray
    d: np.ndarray
    t: np.ndarray | None     # None: the operator updates residuals in place (apply_sub)
    x: np.ndarray | None     # coarse levels only (the finest writes into the caller's array)
    b: np.ndarray | None


class GeometricMultigrid:
    """V-cycle preconditioner on the voxel hierarchy.

    Parameters
    ----------
    op : ElasticityOperator
        Fine operator (kernel units).
    coarsening : {"auto", "topology", "box"}
        ``"topology"``: composite coarse spaces that never tie together voxels the mask
        does not connect; ``"box"``: the plain 2× lattice hierarchy (the scheme before;
        kept for comparison). See the module docstring. ``"auto"`` (default): ``"box"``
        for a mask that fills its lattice (a cube specimen), else ``"topology"``
        (:meth:`auto_coarsening`); ``self.coarsening`` is the one built.
    coarse : {"galerkin", "rediscretise"}, optional
        Coarse operators. Default ``"galerkin"`` with ``"topology"`` (every coarse level the
        exact assembled ``Pᵀ A P``) and ``"rediscretise"`` with ``"box"`` (where
        ``"galerkin"`` means a matrix-free Galerkin level 1 only).
    degree : int
        Chebyshev smoothing degree (pre and post) on the finest level (default 7, with
        ``smooth_ratio`` 60: see the module docstring's table).
    coarse_degree : int, optional
        The same on the coarse levels (default ``degree``).
    smooth_ratio : float
        Chebyshev interval ``[λ_max/smooth_ratio, λ_max]``.
    coarse_nodes : int, optional
        Assemble and factorise once a level has at most this many nodes. Default 600 for
        the exact Galerkin levels of ``coarsening="topology"`` (coarsening further costs no
        iteration there and shrinks the coarsest factorisation), else 3000 (deeper
        rediscretised levels cost iterations). Measured (rtol 1e-8, CG iterations with 3000
        → 600): POPI lungs 2 mm HU / homogeneous E 15 → 15 / 11 → 11, quick phantom 14 →
        14, cubes 32³ / 48³ 12 → 12 / 11 → 11 (box storage and compact alike); the box
        hierarchy on the POPI lungs 30 → 32. On the POPI lungs the coarsest level fell from
        714 to 196 nodes, its SuperLU factors from 8.0 to 1.1 MB, and the compact + float32
        case's child-process peak RSS growth from 155.2 to 140.6 B per DOF (the
        factorisation's workspace counted too).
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
        float64 blocks). Measured on the POPI lungs at 2 mm (default path, CG on the
        compact operator, child-process peak RSS, quiet machine): 193 against 217 B/DOF,
        the same 15 (HU) / 11 (homogeneous) iterations, 9.5 against 9.7 s.
    smoother_dtype : {"auto", "float64", "float32"}
        Storage of every level's smoother vectors (the finest level's residual ``r`` and
        update ``d``, the coarse levels' ``x, b, r, d``; compact storage only): float32
        halves them. The V-cycle's input and output and CG's own vectors, operator and
        residual stay float64, so the solution still meets ``rtol`` in float64; the
        smoothers' products read the float64 moduli (float32 Galerkin blocks with
        ``coarse_dtype``) and compute in float64 (numba's float32-vector specialisations of
        the same kernels), rounding only what they store; the coarsest solve is float64.
        CG then keeps ``A p`` in ``z``'s memory (:func:`~voxlung.mechanics.solvers.pcg`),
        as the float32 residual vector cannot hold it. Measured on the POPI lungs at 2 mm
        (module docstring): the same iterations, 130 instead of 141 B/DOF, CG 1.09–1.15 ×
        slower; on the full-resolution lungs (8.4 M DOF, in one process, second of two
        interleaved rounds, quiet) the same 18 iterations, CG 37.2 against 36.9 s, and
        1237 against 1344 MiB peak RSS growth over the inputs (one fresh child each).
        ``"auto"`` (default): float32 on a compact hierarchy from :data:`SMOOTHER32_DOFS`
        (4 M) free DOFs on — where the vectors are large enough for their memory to matter
        and it costs no time measurably — float64 below.
    coarsen_axes : {"auto", "all"}
        Axes the topology hierarchy halves at each coarsening. ``"auto"`` (default,
        :func:`coarsening_factors`): on an anisotropic lattice only the axes finer than
        ``SEMI_RATIO`` × the coarsest (semi-coarsening), every axis once the level is about
        isotropic — the full-resolution CT's 0.98 × 0.98 × 2 mm voxels coarsen in x and y
        first (1.95 × 1.95 × 2 mm), then in all three; lattices within the ratio (the 2 mm
        CT, cubes, phantoms on cubic voxels) are unchanged. ``"all"``: halve every axis
        (the scheme before, kept for comparison). Measured on the full-resolution POPI
        lungs (HU E, 8.4 M DOF, rtol 1e-8, default path, one fresh child process each,
        quiet 2-core machine): 18 against 24 CG iterations, 71 against 69 s (a level 1 of
        a quarter instead of an eighth of the fine nodes: its Galerkin blocks are twice as
        large), 1344 against 1043 MiB peak RSS growth over the inputs; with float32
        smoother vectors (``smoother_dtype="auto"`` at this size) 18 iterations, 1237 MiB
        growth, 1877 MiB process peak. The full-size phantom (1 × 1 × 2.5 mm voxels, 2.6 M
        DOF, pressure pattern of the demo scene; two interleaved rounds in one process): 15
        against 19 iterations, 18.9–19.6 against 17.9–21.7 s — fewer iterations for about
        the same time.
    """

    def __init__(self, op: ElasticityOperator, *, coarsening: str = "auto",
                 coarse: str | None = None, degree: int = 7, smooth_ratio: float = 60.0,
                 coarse_nodes: int | None = None, max_levels: int = 12,
                 coarse_degree: int | None = None, storage: str = "auto",
                 coarse_dtype: str = "auto", smoother_dtype: str = "auto",
                 coarsen_axes: str = "auto"):
        if coarsening not in COARSENINGS:
            raise ValueError(f"coarsening must be one of {COARSENINGS}, got {coarsening!r}")
        if coarsen_axes not in COARSEN_AXES:
            raise InputError(f"coarsen_axes must be one of {COARSEN_AXES}, got "
                             f"{coarsen_axes!r}")
        self.coarsen_axes = coarsen_axes
        if storage not in STORAGE_CHOICES:
            raise InputError(f"storage must be one of {STORAGE_CHOICES}, got {storage!r}")
        if coarse_dtype not in COARSE_DTYPES:
            raise InputError(f"coarse_dtype must be one of {COARSE_DTYPES}, got "
                             f"{coarse_dtype!r}")
        self.coarse_dtype_requested = coarse_dtype
        if smoother_dtype not in SMOOTHER_DTYPES:
            raise InputError(f"smoother_dtype must be one of {SMOOTHER_DTYPES}, got "
                             f"{smoother_dtype!r}")
        self.smoother_dtype_requested = smoother_dtype
        # "auto" is resolved once the storage is known (float64 until then)
        self.smoother_dtype = np.dtype("float64" if smoother_dtype == "auto" else smoother_dtype)
        self.coarsening_requested = coarsening
        self.storage_requested = storage
        if coarsening == "auto":
            pre = storage
            if storage == "auto":  # only a compact op or a float32 smoother force compact
                pre = ("compact" if getattr(op, "storage", "box") == "compact"
                       or self.smoother_dtype != np.float64 else "box")
            coarsening = self.auto_coarsening(op, storage=pre, coarse=coarse)
        if storage == "auto":
            storage = self.auto_storage(op, coarsening=coarsening, coarse=coarse,
                                        smoother_dtype=self.smoother_dtype)
        self._outer = None  # the box operator whose vectors apply() gathers / scatters
        if storage == "compact" and op.storage == "box":
            self._outer = op
            op = op.compact()
        self.storage = op.storage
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
        if coarse is None:
            coarse = "galerkin" if coarsening == "topology" else "rediscretise"
        if coarse not in ("galerkin", "rediscretise"):
            raise ValueError(f"coarse must be 'galerkin' or 'rediscretise', got {coarse!r}")
        if coarse_nodes is None:  # exact Galerkin levels (or a full lattice) coarsen further
            coarse_nodes = (COARSE_NODES_GALERKIN if (coarsening == "topology"
                                                      and coarse == "galerkin")
                            or (self.coarsening_requested == "auto" and coarsening == "box")
                            else
                            COARSE_NODES_REDISCRETISED)
        self.coarse_nodes = int(coarse_nodes)
        self.coarsening = coarsening
        self.coarse = coarse
        self.degree = int(degree)
        self.coarse_degree = self.degree if coarse_degree is None else int(coarse_degree)
        self.smooth_ratio = float(smooth_ratio)
        self.levels: list[_Level] = []
        if coarsening == "box":
            ops, transfers = self._box_hierarchy(op, coarse, coarse_nodes, max_levels)
        else:
            ops, transfers = self._topology_hierarchy(op, coarse, coarse_nodes, max_levels)
        self._ops = ops
        for i, lvl_op in enumerate(ops[:-1]):
            self.levels.append(self._make_level(lvl_op, transfers[i], finest=(i == 0)))
        last = ops[-1]
        self._setup_coarsest(last._redisc if isinstance(last, _GalerkinLevel) else last)
        # compact in/out vectors of apply() on box vectors: made on the first such call
        # (a solver that runs CG on the compact operator, apply_compact, never needs them)
        self._rc = self._xc = None
        self._compact_for = None  # (box op, its compact copy) for a kept V-cycle
        _release_free_heap()

    @staticmethod
    def auto_coarsening(op, *, storage: str = "box", coarse: str | None = None) -> str:
        """The hierarchy ``coarsening="auto"`` builds for ``op``: ``"box"`` when the mask fills
        its whole lattice (every voxel active; box storage; ``coarse`` not given), else
        ``"topology"``.

        A mask that fills its box has no piece to keep apart and no cut coarse cell, so the
        composite coarsening would build the plain lattice hierarchy anyway, and the exact
        Galerkin levels buy at most one CG iteration there while storing ~25 3 × 3 blocks
        per coarse node. Measured on the random-modulus cubes 32³ … 128³ (solver benchmark,
        rtol 1e-8, quiet 2-core machine, medians of 3, child-process peak RSS; README's
        solver section): box 12–13 iterations against topology's 11–12, 0.55–0.80 × its
        total time and 83–113 against 218–275 B/DOF. On anything else (lungs, phantoms,
        two blocks) ``"topology"``.
        """
        if storage != "box" or coarse is not None or getattr(op, "storage", "box") != "box":
            return "topology"
        E = np.asarray(op.E)
        return "box" if E.size and bool(np.all(E > 0)) else "topology"

    @staticmethod
    def auto_storage(op, *, coarsening: str, coarse: str | None = None,
                     smoother_dtype=np.float64) -> str:
        """The layout ``storage="auto"`` picks: ``"compact"`` for the topology hierarchy on a
        mask that leaves part of its lattice empty (and always for an already compact
        ``op`` or a float32 smoother, which needs it), else ``"box"`` (a mask that fills
        its lattice, the box hierarchy, or rediscretised coarse levels).

        Why: the V-cycle then touches active nodes only, so its vectors, diagonal and
        connectivity shrink with the mask. Measured with the same hierarchy and CG
        iterations (2-core machine, quiet, rtol 1e-8): POPI lungs at 2 mm (35 % of the box
        active, HU E) cold solve 10.7 s against 14.3 s in box storage (medians of 3; compact
        V-cycle with float32 Galerkin matrices: the solver benchmark's ``repeated_solves``),
        the quick phantom (48 % active, chest-wall springs) 2.63 s against 3.06 s for the
        pressure pattern and 1.78 s against 2.01 s for gravity on the same preconditioner
        (medians of 3 interleaved, float64). A full lattice has nothing to drop, and the
        box hierarchy and the two-right-hand-side pair path work on box arrays."""
        if getattr(op, "storage", "box") == "compact" or np.dtype(smoother_dtype) != np.float64:
            return "compact"
        if coarsening != "topology" or coarse not in (None, "galerkin"):
            return "box"
        E = np.asarray(op.E)
        return "compact" if E.size and not bool(np.all(E > 0)) else "box"

    @staticmethod
    def _box_hierarchy(op, coarse, coarse_nodes, max_levels):
        ops = [op]
        cur = op
        while len(ops) < max_levels and int(np.prod(cur.node_shape)) > coarse_nodes and \
                min(cur.E.shape) >= 2:
            cshape = _t.coarse_node_shape(cur.node_shape)
            Ec = coarsen_E(cur.E)
            fixed_c = _coarsen_fixed(cur.fixed, cshape)
            springs_c = None
            if cur.springs is not None:
                springs_c = np.zeros(tuple(cshape) + (3,))
                ones = np.ones(cur.shape, dtype=np.uint8)
                _t.restrict(cur.springs, ones, np.ones(springs_c.shape, np.uint8), springs_c)
            blocks_c = None if cur.spring_blocks is None else _restrict_blocks_box(
                cur, cshape)
            nxt = ElasticityOperator(Ec, cur.spacing * 2.0, cur.nu, fixed=fixed_c,
                                     springs=springs_c, integration=cur.integration,
                                     spring_blocks=blocks_c)
            if len(ops) == 1 and coarse == "galerkin":
                ops.append(_GalerkinLevel(cur, nxt.free))
                ops[-1]._redisc = nxt  # geometry for the next coarsening
            else:
                ops.append(nxt)
            cur = nxt
        transfers = [_BoxTransfer(a.free, b.free) for a, b in zip(ops[:-1], ops[1:], strict=True)]
        return ops, transfers

    def _topology_hierarchy(self, op, coarse, coarse_nodes, max_levels):
        """Composite levels: one coarse node copy per connected piece of its support.

        Builds the E-independent structure (pieces, transfers, sparsity) once into
        ``self._struct``; :meth:`_topology_numerics` fills in what depends on E."""
        epos, conn, npos, rowmap, vox = _fine_piece_mesh(op)
        self._fine_voxels = vox
        galerkin = coarse == "galerkin"
        wf_rows = op.free.reshape(-1, 3)[rowmap]
        fixed_f = op.fixed.reshape(-1, 3)[rowmap]
        springs_f = None if op.springs is None else op.springs.reshape(-1, 3)[rowmap]
        blocks_f = None
        if op.spring_blocks is not None:  # fine block springs on the compressed rows
            blocks_f = (np.searchsorted(rowmap, op.spring_blocks[0]), op.spring_blocks[1])
        spacing = op.spacing
        n = npos.shape[0]
        struct = []
        while len(struct) + 1 < max_levels and n > coarse_nodes:
            factors = coarsening_factors(spacing, self.coarsen_axes)
            parent, cpos, cconn, cnpos = _coarsen_piece_mesh(epos, conn, n, factors)
            ncn = cnpos.shape[0]
            if ncn >= n:
                break
            p_ptr, p_col, p_w, r_ptr, r_row, r_w, _ = _ag.prolongation(
                npos, conn, parent, cpos, cconn, ncn, *factors)
            # the kernel returns a view of its 8-entries-per-row work buffer: keep an exact
            # copy (on the POPI lungs at 2 mm the buffer was 24 MB for 10 MB of pattern)
            p_col = p_col.copy()
            rows = np.repeat(np.arange(n), np.diff(p_ptr))
            if galerkin:  # a coarse DOF is removed only when no free fine DOF feeds it
                free_c = np.stack([np.bincount(p_col, weights=wf_rows[rows, c], minlength=ncn)
                                   > 0 for c in range(3)], axis=1).astype(np.uint8)
            else:  # rediscretised: fixed if any fine DOF within one fine node is fixed
                fixed_c = np.stack([np.bincount(p_col, weights=fixed_f[rows, c], minlength=ncn)
                                    > 0 for c in range(3)], axis=1)
                free_c = (~fixed_c).astype(np.uint8)
            springs_c = None
            if springs_f is not None:  # lumped P^T S P
                springs_c = np.stack([np.bincount(p_col, weights=p_w * springs_f[rows, c],
                                                  minlength=ncn) for c in range(3)], axis=1)
            blocks_c = None if blocks_f is None else _lump_blocks(
                blocks_f, wf_rows, p_ptr, p_col, p_w)
            spacing = spacing * np.array(factors[::-1], dtype=np.float64)  # (hx, hy, hz)
            # kept for update(): int32 indices and int8 child positions (setup structure
            # only; the solve never reads them)
            child_idx = np.argsort(parent, kind="stable").astype(np.int32)
            child_ptr = np.searchsorted(parent[child_idx], np.arange(cpos.shape[0] + 1))
            if child_ptr[-1] < 2**31:
                child_ptr = child_ptr.astype(np.int32)
            child_s = (epos - np.array(factors) * cpos[parent]) @ np.array([4, 2, 1])
            parent = parent.astype(np.int32)
            lvl = {"parent": parent, "cpos": cpos, "conn": cconn, "npos": cnpos,
                   "free": free_c, "springs": springs_c, "blocks": blocks_c,
                   "spacing": spacing,
                   "layer_ptr": _layer_ptr(cpos), "rowmap": rowmap,
                   "p": (p_ptr, p_col), "r": (r_ptr, r_row),  # weights: 1 / row length
                   "child_ptr": child_ptr, "child_idx": child_idx,
                   "child_s": child_s.astype(np.int8), "child_conn": conn,
                   "factors": factors}
            if self._symmetric:  # compact rows sorted by lattice layer: Pᵀ by scatter
                lvl["fine_layer_ptr"] = _layer_ptr(npos)
                lvl["r"] = None
                lvl["rowmap"] = np.zeros(0, np.int32)  # the identity, not stored
                if p_ptr[-1] < 2**31:  # int32 row pointers (half of int64)
                    lvl["p"] = (p_ptr.astype(np.int32), p_col)
            if galerkin:
                lvl["pattern"] = _ag.bsr_pattern(cconn, ncn)
                if self._symmetric:  # upper triangle only: the diagonal block leads each row
                    ptr, ind = _ag.bsr_upper_pattern(*lvl["pattern"][:2])
                    if ptr[-1] < 2**31:
                        ptr = ptr.astype(np.int32)
                    lvl["pattern"] = (ptr, ind, ptr[:-1])
                    lvl["node_layer_ptr"] = _layer_ptr(cnpos)
            struct.append(lvl)
            epos, conn, npos, n = cpos, cconn, cnpos, ncn
            wf_rows = free_c
            fixed_f = (free_c == 0)
            springs_f = springs_c
            blocks_f = blocks_c
            rowmap = np.arange(n, dtype=np.int32)
        for lv in struct:  # kept lattice positions of the copies: int32 (half of int64)
            lv["npos"] = lv["npos"].astype(np.int32)
            if galerkin:  # the Galerkin numerics never read the cells or parents
                del lv["parent"], lv["cpos"]
        self._struct = struct
        ops = [op] + self._topology_numerics(op, coarse)
        transfers = [_PieceTransfer(lv["p"], lv["r"], lv["rowmap"], f.free, c.free,
                                    layer_ptr=lv.get("fine_layer_ptr"))
                     for lv, f, c in zip(struct, ops[:-1], ops[1:], strict=True)]
        for lv in struct:
            lv.pop("r", None)  # the transfers hold what they use
        return ops, transfers

    def _topology_numerics(self, op, coarse):
        """Coarse operators of the composite hierarchy for the fine moduli ``op.E``."""
        struct = self._struct
        Ef = op.E if self._fine_voxels is None else op.E.ravel()[self._fine_voxels]
        out = []
        if not struct:  # small enough to factorise the fine level itself
            return out
        if coarse == "rediscretise":
            for lv in struct:
                Ef = (np.bincount(lv["parent"], weights=Ef, minlength=lv["cpos"].shape[0])
                      / float(np.prod(lv["factors"])))
                out.append(_PieceOperator(lv["conn"], Ef, lv["layer_ptr"], lv["npos"],
                                          lv["spacing"], op.nu, lv["free"] == 0, lv["springs"],
                                          op.integration, lv["blocks"]))
            return out
        Ws = [_ag.local_weights(lv["factors"]) for lv in struct]
        G = _ag.galerkin_reference(op.K_ref, struct[0]["factors"])
        empty = np.zeros((0, 24, 24))
        fine_free = op.free.reshape(-1, 3)

        # identity row maps (compact levels) are not stored: materialised for the set-up only
        rowmaps = [lv["rowmap"] if lv["rowmap"].size else np.arange(
            (fine_free if i == 0 else struct[i - 1]["free"]).shape[0], dtype=np.int32)
            for i, lv in enumerate(struct)]

        def elements(i, lo, hi, K_child, k_off, scale):
            lv = struct[i]
            wf = fine_free if i == 0 else struct[i - 1]["free"]
            res = np.empty((hi - lo, 24, 24))
            _ag.galerkin_elements(lo, hi, lv["child_ptr"], lv["child_idx"], k_off,
                                  lv["child_s"][k_off:], lv["child_conn"][k_off:],
                                  scale, K_child, op.K_ref, G, wf, rowmaps[i],
                                  lv["free"], lv["conn"], Ws[i], res)
            return res

        # accumulated in the storage dtype: a float32 hierarchy never holds a float64 copy
        datas = [np.zeros((lv["pattern"][1].size, 3, 3), dtype=self.coarse_dtype)
                 for lv in struct]

        add_elements = _ag.bsr_add_elements_upper if self._symmetric else _ag.bsr_add_elements

        def add(i, K, lo, hi):
            ip, ind, _ = struct[i]["pattern"]
            add_elements(K, struct[i]["conn"][lo:hi], ip, ind, datas[i])

        n_e1 = struct[0]["conn"].shape[0]
        if len(struct) == 1:
            add(0, elements(0, 0, n_e1, empty, 0, Ef), 0, n_e1)
            K_prev = None
        else:  # levels 1 and 2 streamed by layers: their element matrices are never all
            # stored (level-1 elements of f2 layers make one level-2 layer, level-2 elements
            # of f3 layers one level-3 layer: f = 2, or 1 where the axis k is not coarsened);
            # level 3 and deeper are stored whole
            lp1, lp2 = struct[0]["layer_ptr"], struct[1]["layer_ptr"]
            deep = len(struct) > 2
            f2 = struct[1]["factors"][0]
            f3 = struct[2]["factors"][0] if deep else 2
            K_prev = None
            if deep:
                lp3 = struct[2]["layer_ptr"]
                K_prev = np.empty((struct[2]["conn"].shape[0], 24, 24))
            pending = []  # level-2 element matrices of the current level-3 layer
            for m in range(lp2.size - 1):
                lo2, hi2 = lp2[m], lp2[m + 1]
                lo1 = lp1[min(f2 * m, lp1.size - 1)]
                hi1 = lp1[min(f2 * (m + 1), lp1.size - 1)]
                if hi1 > lo1:
                    K1 = elements(0, lo1, hi1, empty, 0, Ef)
                    add(0, K1, lo1, hi1)
                    K2 = elements(1, lo2, hi2, K1, lo1, Ef)
                    del K1
                    add(1, K2, lo2, hi2)
                    if deep:
                        pending.append(K2)
                    del K2
                if deep and (m % f3 == f3 - 1 or m == lp2.size - 2):
                    q = m // f3
                    lo3, hi3 = lp3[min(q, lp3.size - 1)], lp3[min(q + 1, lp3.size - 1)]
                    if hi3 > lo3:
                        K_prev[lo3:hi3] = elements(2, lo3, hi3, np.concatenate(pending),
                                                   lp2[f3 * q], Ef)
                    pending = []
            if deep:
                add(2, K_prev, 0, K_prev.shape[0])
            for i in range(3, len(struct)):
                K_new = elements(i, 0, struct[i]["conn"].shape[0], K_prev, 0, Ef)
                add(i, K_new, 0, K_new.shape[0])
                K_prev = K_new
        del K_prev
        for i, lv in enumerate(struct):
            out.append(_AssembledOperator(lv["pattern"], datas[i], lv["free"], lv["springs"],
                                          lv["blocks"], dtype=self.coarse_dtype,
                                          layer_ptr=lv.get("node_layer_ptr")))
            datas[i] = None
        return out

    # --------------------------------------------------------------- setup
    def _make_level(self, op, transfer, *, finest: bool = False) -> _Level:
        diag = op.diagonal()
        # D⁻¹ only scales the smoother (a preconditioner): float32 (half its memory) changes
        # the V-cycle to float32 rounding of D and no CG iteration count measured
        dinv = np.zeros(diag.shape, dtype=_DINV_DTYPE)
        np.divide(1.0, diag, out=dinv, where=diag > 0)
        if hasattr(op, "_diag"):
            op._diag = None  # the operator recomputes it on demand; keep only D⁻¹
        del diag
        lmax = self._lambda_max_threads(op, dinv)
        s = op.shape
        # an operator with an in-place residual update (r −= A d) needs no vector for A d
        t = None if getattr(op, "in_place_residual", False) else np.zeros(s)
        # the level's vectors in smoother_dtype (compact storage: t is None on every level,
        # so every product of the smoother reads d and updates r in place)
        dt = self.smoother_dtype if t is None else np.float64
        # the finest level smooths into the caller's output and reads the caller's rhs
        xb = (None, None) if finest else (np.zeros(s, dt), np.zeros(s, dt))
        return _Level(op, transfer, dinv, lmax, np.zeros(s, dt), np.zeros(s, dt), t, *xb)

    @classmethod
    def _lambda_max_threads(cls, op, dinv) -> float:
        """:meth:`_lambda_max` under the V-cycle's thread rule: a level below
        :data:`~voxlung.mechanics.operator.PARALLEL_MIN_DOFS` unknowns on one numba thread
        (profiled on the POPI lungs at 2 mm, loaded 2-core machine, before this rule: the 45
        Lanczos products of the three Galerkin levels took 1.2 s of a 7.8 s set-up, the 15
        of the fine level 1.3 s; the small levels' products ran on a 2-thread team)."""
        with serial_below(int(np.prod(op.shape))):
            return cls._lambda_max(op, dinv)

    @staticmethod
    def _lambda_max(op, dinv, iters: int = 15) -> float:
        """Largest eigenvalue of ``D⁻¹A`` (× 1.05) from the Lanczos tridiagonal matrix of
        ``iters`` Jacobi-preconditioned CG steps on a random right-hand side.

        CG-Lanczos finds the extreme eigenvalue far faster than power iteration; an
        under-estimate would make the Chebyshev smoother amplify the top of the spectrum.
        """
        rng = np.random.default_rng(0)
        r = rng.standard_normal(op.shape)
        r *= op.free
        z = dinv * r
        p = z.copy()
        q = np.empty(op.shape)
        rz = float(np.vdot(r, z))
        alphas, betas = [], []
        rf, zf, pf, qf, df = (v.reshape(-1) for v in (r, z, p, q, dinv))
        for _ in range(iters):
            if rz <= 0.0:
                break
            op.apply_masked(p, q)
            pq = float(np.vdot(p, q))
            if pq <= 0.0:
                break
            alpha = rz / pq
            rz_new = _v.jacobi_residual_step(rf, qf, zf, df, alpha)
            alphas.append(alpha)
            betas.append(rz_new / rz)
            rz = rz_new
            _v.cg_direction(pf, zf, betas[-1])
        if not alphas:
            return 1.0
        k = len(alphas)
        T = np.zeros((k, k))
        for m in range(k):
            T[m, m] = 1.0 / alphas[m] + (betas[m - 1] / alphas[m - 1] if m > 0 else 0.0)
            if m + 1 < k:
                T[m, m + 1] = T[m + 1, m] = np.sqrt(betas[m]) / alphas[m]
        return 1.05 * float(np.linalg.eigvalsh(T).max())

    def _setup_coarsest(self, op) -> None:
        # a Galerkin coarsest level is factorised through its rediscretised twin (probing
        # the Galerkin operator would be expensive)
        self._coarse_op = op
        A, nodes = op.assemble(compress=True)
        A = sp.csc_matrix(A, dtype=np.float64)
        if isinstance(op, _AssembledOperator):
            # A Galerkin level is singular where P has dependent columns (a coarse copy fed
            # only by fine DOFs that feed another, e.g. near anchors on a springs-supported
            # mask). Its null space is null(P): the restricted residual has no component
            # there and prolongation removes whatever the solve puts there, so a relative
            # diagonal shift of 1e-9 makes the factorisation regular and changes nothing else.
            A = (A + _COARSE_SHIFT * sp.diags(A.diagonal())).tocsc()
        self._coarse_nodes = nodes
        self._coarse_free = op.free.reshape(-1, 3)[nodes].ravel().astype(bool)
        self._coarse_lu = spla.splu(A)
        self._coarse_shape = op.shape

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

        Cost, measured on the POPI lungs at 2 mm (HU-derived E, 2.14 M DOF, 2 cores, machine
        otherwise idle) after a random ±30 % per-voxel change of E: ``update`` 3.6 s against
        5.1 s for a fresh build (0.71×: the E-dependent part — the Galerkin element
        matrices, ``λ_max`` and the coarsest factorisation — is most of the setup). The
        first solve took 21.1 s (build 5.3 s + 13 iterations); the second, warm-started from
        the first solution (``x0=``), 11 iterations, and update + solve 0.77× the first
        (cold-started: 13 iterations, 0.86×). The adjoint of a self-adjoint problem re-uses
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
            ops = [op] + self._topology_numerics(op, self.coarse)
        else:
            ops = [op]
            for lvl_op in self._ops[1:]:
                prev = ops[-1]
                fine = prev._redisc if isinstance(prev, _GalerkinLevel) else prev
                red = lvl_op._redisc if isinstance(lvl_op, _GalerkinLevel) else lvl_op
                nxt = red.with_E(coarsen_E(fine.E))
                if isinstance(lvl_op, _GalerkinLevel):
                    g = _GalerkinLevel(prev, nxt.free)
                    g._redisc = nxt
                    nxt = g
                ops.append(nxt)
        self._ops = ops
        for L, lvl_op in zip(self.levels, ops[:-1], strict=True):
            L.op = lvl_op
            diag = lvl_op.diagonal()
            L.dinv[...] = 0.0
            np.divide(1.0, diag, out=L.dinv, where=diag > 0)
            if hasattr(lvl_op, "_diag"):
                lvl_op._diag = None
            L.lmax = self._lambda_max_threads(lvl_op, L.dinv)
        last = ops[-1]
        self._setup_coarsest(last._redisc if isinstance(last, _GalerkinLevel) else last)
        _release_free_heap()
        return self

    @property
    def n_levels(self) -> int:
        return len(self.levels) + 1

    def describe(self) -> list[dict]:
        out = []
        for i, op in enumerate(self._ops):
            kind = "galerkin" if isinstance(op, _GalerkinLevel) else "hex8"
            if isinstance(op, _PieceOperator):
                kind = "composite-hex8"
            elif isinstance(op, _AssembledOperator):
                kind = "composite-galerkin"
            if i == len(self._ops) - 1:
                kind += "+direct"
            row = {"level": i, "nodes": int(np.prod(op.shape[:-1])),
                   "free_dofs": int(op.free.sum()), "operator": kind}
            if i > 0 and self.coarsening == "topology":  # (k, j, i) factors from level i - 1
                row["coarsen_factors"] = tuple(int(f) for f in self._struct[i - 1]["factors"])
            out.append(row)
        return out

    # --------------------------------------------------------------- cycle
    def _smooth(self, L: _Level, x: np.ndarray, b: np.ndarray, zero_guess: bool) -> None:
        """Chebyshev smoothing of ``A x = b`` in place (Saad's three-term recurrence).

        ``zero_guess`` promises ``x = 0`` (it is then overwritten, not read). The vector
        updates of each step run as one fused kernel (:mod:`voxlung.kernels.vector`)."""
        lmax = L.lmax
        lmin = lmax / self.smooth_ratio
        theta = 0.5 * (lmax + lmin)
        delta = 0.5 * (lmax - lmin)
        sigma = theta / delta
        rho = 1.0 / sigma
        degree = self.degree if L is self.levels[0] else self.coarse_degree
        if _FUSED and L.t is None:  # residual updated in place by the operator: no t
            xf, rf, df, dinvf = (v.reshape(-1) for v in (x, L.r, L.d, L.dinv))
            np.copyto(L.r, b)
            if not zero_guess:
                L.op.apply_sub(x, L.r)
            _v.cheb_start_r(xf, rf, df, dinvf, 1.0 / theta, zero_guess)
            for _ in range(1, degree):
                L.op.apply_sub(L.d, L.r)
                rho_new = 1.0 / (2.0 * sigma - rho)
                _v.cheb_step_r(xf, rf, df, dinvf, rho_new * rho, 2.0 * rho_new / delta)
                rho = rho_new
            return
        if L.t is None:  # the reference paths below need the product vector
            L.t = np.zeros(L.r.shape)
        r, d, t = L.r, L.d, L.t
        if not _FUSED:  # NumPy reference path (for comparison and tests)
            if zero_guess:
                x[...] = 0.0
                r[...] = b
            else:
                L.op.apply_masked(x, t)
                np.subtract(b, t, out=r)
            np.multiply(L.dinv, r, out=d)
            d /= theta
            for it in range(degree):
                x += d
                if it == degree - 1:
                    break
                L.op.apply_masked(d, t)
                r -= t
                rho_new = 1.0 / (2.0 * sigma - rho)
                d *= rho_new * rho
                d += (2.0 * rho_new / delta) * (L.dinv * r)
                rho = rho_new
            return
        xf, rf, df, tf, dinvf = (v.reshape(-1) for v in (x, r, d, t, L.dinv))
        if not zero_guess:
            L.op.apply_masked(x, t)
        _v.cheb_start(xf, b.reshape(-1), tf, rf, df, dinvf, 1.0 / theta, zero_guess)
        for _ in range(1, degree):
            L.op.apply_masked(d, t)
            rho_new = 1.0 / (2.0 * sigma - rho)
            _v.cheb_step(xf, rf, df, tf, dinvf, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new

    def _coarse_solve(self, b: np.ndarray, out: np.ndarray) -> None:
        bv = b.reshape(-1, 3)[self._coarse_nodes].ravel()
        bv = np.where(self._coarse_free, bv, 0.0).astype(np.float64, copy=False)
        xv = self._coarse_lu.solve(bv)
        xv = np.where(self._coarse_free, xv, 0.0)
        out[...] = 0.0
        out.reshape(-1, 3)[self._coarse_nodes] = xv.reshape(-1, 3)

    def vcycle(self, b: np.ndarray, out: np.ndarray | None = None, level: int = 0) -> np.ndarray:
        """One V-cycle for ``A x = b`` from ``x = 0`` at ``level``."""
        if level == len(self.levels):
            if out is None:
                out = np.empty(self._coarse_shape)
            self._coarse_solve(b, out)
            return out
        L = self.levels[level]
        x = L.x if out is None else out
        parallel = L.op.shape[0] * int(np.prod(L.op.shape[1:])) >= _op.PARALLEL_MIN_DOFS
        numba.set_num_threads(self._threads if parallel else 1)
        self._smooth(L, x, b, zero_guess=True)
        nxt_op = self._ops[level + 1]
        bc = (self.levels[level + 1].b if level + 1 < len(self.levels)
              else np.empty(nxt_op.shape))
        if L.t is None:  # r = b − A x in place
            np.copyto(L.r, b)
            L.op.apply_sub(x, L.r)
        else:
            L.op.apply_masked(x, L.t)
            np.subtract(b, L.t, out=L.r)
        L.transfer.restrict(L.r, bc)
        xc = self.vcycle(bc, None, level + 1)
        numba.set_num_threads(self._threads if parallel else 1)
        L.transfer.prolong_add(xc, x)
        self._smooth(L, x, b, zero_guess=False)
        return x

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Preconditioner ``out = M⁻¹ r`` (one V-cycle), nodal shape.

        Levels below :data:`voxlung.mechanics.operator.PARALLEL_MIN_DOFS` unknowns run on
        one numba thread (waking the thread team costs more than their work)."""
        self._threads = numba.get_num_threads()
        try:
            if self._outer is not None:  # box vectors outside, compact V-cycle inside
                fine = self._ops[0]
                if self._rc is None:
                    self._rc, self._xc = np.empty(fine.shape), np.empty(fine.shape)
                fine.compress(r, self._rc)
                self.vcycle(self._rc, self._xc, 0)
                return fine.expand(self._xc, out.reshape(fine.box_shape))
            return self.vcycle(r.reshape(self._ops[0].shape), out.reshape(self._ops[0].shape),
                               0)
        finally:
            numba.set_num_threads(self._threads)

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
        self._threads = numba.get_num_threads()
        try:
            return self.vcycle(r, out, 0)
        finally:
            numba.set_num_threads(self._threads)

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

    # --------------------------------------------------------------- pairs
    @property
    def supports_pair(self) -> bool:
        """True when :meth:`apply_pair` can run: the topology hierarchy with assembled
        Galerkin coarse levels on a box-storage fine operator, ``storage="box"`` (the
        default ``"auto"`` stores the V-cycle of a lung-like mask compactly: no pair path)."""
        return (self._outer is None and type(self._ops[0]) is ElasticityOperator
                and all(isinstance(o, _AssembledOperator) for o in self._ops[1:])
                and all(isinstance(L.transfer, _PieceTransfer) for L in self.levels))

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
        if getattr(self, "_pair_levels", None) is None:
            # (r, d, t, x, b) per level; the finest level writes into out2 and reads r2
            self._pair_levels = [tuple(np.zeros(L.op.shape + (2,)) for _ in range(3))
                                 + ((None, None) if i == 0 else
                                    (np.zeros(L.op.shape + (2,)), np.zeros(L.op.shape + (2,))))
                                 for i, L in enumerate(self.levels)]
        self._threads = numba.get_num_threads()
        try:
            shape = self._ops[0].shape + (2,)
            return self._vcycle2(r2.reshape(shape), out2.reshape(shape), 0)
        finally:
            numba.set_num_threads(self._threads)

    def release_pair(self) -> None:
        """Free the pair work vectors of :meth:`apply_pair` (allocated again on next use)."""
        self._pair_levels = None

    def _apply2(self, op, x, out):
        """``out = W A W x`` on a pair for a level operator of the pair path."""
        if isinstance(op, _AssembledOperator):
            return _pair.bsr_apply2(op.indptr, op.indices, op.data, x, out)
        rows, cols, vals = op._modal
        _pair.hex8_apply_w2(x, op.E, rows, cols, vals, op.free, out)
        if op.springs is not None:
            _pair.diag_add2(op.springs.reshape(-1), x.reshape(-1, 2), out.reshape(-1, 2))
        if op.spring_blocks is not None:
            nodes, blocks = op.spring_blocks
            _pair.node_blocks_add_w2(x.reshape(-1, 3, 2), nodes, blocks,
                                     op.free.reshape(-1, 3), out.reshape(-1, 3, 2))
        return out

    def _smooth2(self, i: int, x, b, zero_guess: bool) -> None:
        """:meth:`_smooth` on a pair (fused kernels only)."""
        L = self.levels[i]
        r, d, t = self._pair_levels[i][:3]
        lmax = L.lmax
        lmin = lmax / self.smooth_ratio
        theta = 0.5 * (lmax + lmin)
        delta = 0.5 * (lmax - lmin)
        sigma = theta / delta
        rho = 1.0 / sigma
        degree = self.degree if i == 0 else self.coarse_degree
        xf, rf, df, tf, bf = (v.reshape(-1, 2) for v in (x, r, d, t, b))
        dinvf = L.dinv.reshape(-1)
        if not zero_guess:
            self._apply2(L.op, x, t)
        _pair.cheb_start2(xf, bf, tf, rf, df, dinvf, 1.0 / theta, zero_guess)
        for _ in range(1, degree):
            self._apply2(L.op, d, t)
            rho_new = 1.0 / (2.0 * sigma - rho)
            _pair.cheb_step2(xf, rf, df, tf, dinvf, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new

    def _coarse_solve2(self, b, out) -> None:
        nodes, free = self._coarse_nodes, self._coarse_free
        bv = b.reshape(-1, 3, 2)[nodes].reshape(-1, 2)
        bv = np.where(free[:, None], bv, 0.0)
        xv = self._coarse_lu.solve(bv)
        xv = np.where(free[:, None], xv, 0.0)
        out[...] = 0.0
        out.reshape(-1, 3, 2)[nodes] = xv.reshape(-1, 3, 2)

    def _vcycle2(self, b, out, level: int):
        if level == len(self.levels):
            if out is None:
                out = np.empty(self._coarse_shape + (2,))
            self._coarse_solve2(b, out)
            return out
        L = self.levels[level]
        _, _, t, xb, bb = self._pair_levels[level]
        r = self._pair_levels[level][0]
        x = xb if out is None else out
        parallel = L.op.shape[0] * int(np.prod(L.op.shape[1:])) >= _op.PARALLEL_MIN_DOFS
        numba.set_num_threads(self._threads if parallel else 1)
        self._smooth2(level, x, b, zero_guess=True)
        nxt_op = self._ops[level + 1]
        bc = (self._pair_levels[level + 1][4] if level + 1 < len(self.levels)
              else np.empty(nxt_op.shape + (2,)))
        self._apply2(L.op, x, t)
        np.subtract(b, t, out=r)
        tr = L.transfer
        r_ptr, r_row = tr._r
        p_ptr, p_col = tr._p
        _pair.restrict_rows2(r_ptr, r_row, p_ptr, tr.rowmap, r.reshape(-1, 3, 2), tr.wf, tr.wc,
                             bc)
        xc = self._vcycle2(bc, None, level + 1)
        numba.set_num_threads(self._threads if parallel else 1)
        _pair.prolong_add_rows2(p_ptr, p_col, tr.rowmap, xc, tr.wc, tr.wf, x.reshape(-1, 3, 2))
        self._smooth2(level, x, b, zero_guess=False)
        return x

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
