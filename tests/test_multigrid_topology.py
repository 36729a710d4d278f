"""Topology-aware (composite) multigrid: coarse DOFs never tie together pieces of the mask
that are not connected, the coarse space holds each piece's rigid modes, the Galerkin levels
are exact, and the kernels agree with their NumPy twins."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from voxlung.cases.lungs import lung_pair_problem
from voxlung.errors import InputError
from voxlung.kernels import agglomerate as k_ag
from voxlung.mechanics import MechanicsProblem
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.element import modal_stiffness, reference_stiffness
from voxlung.mechanics.multigrid import GeometricMultigrid
from voxlung.mechanics.multigrid.hierarchy import coarsen_piece_mesh, fine_piece_mesh
from voxlung.mechanics.solvers import solve_operator

TOPOLOGY = [{"coarsening": "topology", "coarse": "galerkin"},
            {"coarsening": "topology", "coarse": "rediscretise"}]


def _blocks(n=8, gap=1, bridge=True, single=False, E=None):
    """Two n³ blocks along x with a gap (optionally one bridging voxel at mid height), both
    clamped at z = 0, pleural pressure; ``single`` gives one block alone."""
    shape = (n, n, n) if single else (n, n, 2 * n + gap)
    mask = np.zeros(shape, bool)
    mask[:, :, :n] = True
    if not single:
        mask[:, :, n + gap:] = True
        if bridge:
            mask[n // 2, n // 2, n:n + gap] = True
    anchors = np.zeros(shape, bool)
    anchors[0] = mask[0]
    return MechanicsProblem(box_grid(shape, (1.0, 1.0, 1.0)), mask, 5e3 if E is None else E,
                            nu=0.35, anchors=anchors, pleural_pressure=-100.0)


def _P(transfer):
    p_ptr, p_col, p_w = transfer.p
    return sp.csr_matrix((p_w, p_col, p_ptr), shape=(p_ptr.size - 1, transfer.wc.shape[0]))


# --------------------------------------------------------------------------- kernels
def test_piece_kernels_match_numpy_twins(rng):
    E = np.exp(rng.uniform(-2, 2, (5, 4, 6)))
    E[rng.random(E.shape) < 0.3] = 0.0
    from voxlung.mechanics.operator import ElasticityOperator

    op = ElasticityOperator(E, (1.0, 1.2, 2.0), 0.3)
    epos, conn, npos, rowmap, vox = fine_piece_mesh(op)
    Ee = E.ravel()[vox]
    K = reference_stiffness(op.spacing, 0.3)
    rows, cols, vals = modal_stiffness(K)
    u = rng.standard_normal((npos.shape[0], 3))
    lp = np.searchsorted(epos[:, 0], np.arange(E.shape[0] + 1)).astype(np.int64)
    out = np.empty_like(u)
    k_ag.piece_apply(u, conn, Ee, lp, rows, cols, vals, out)
    ref = k_ag.piece_apply_ref(u, conn, Ee, K)
    assert np.max(np.abs(out - ref)) <= 1e-12 * np.max(np.abs(ref))
    A = rng.standard_normal((24, 24))  # not a box element: the generic sparse loop
    k_ag.piece_apply(u, conn, Ee, lp, *modal_stiffness(A @ A.T), out)
    ref_a = k_ag.piece_apply_ref(u, conn, Ee, A @ A.T)
    assert np.max(np.abs(out - ref_a)) <= 1e-12 * np.max(np.abs(ref_a))
    # on the fine lattice it is the hex8 operator restricted to active nodes
    ub = np.zeros(op.shape)
    ub.reshape(-1, 3)[rowmap] = u
    full = op.apply(ub, constrained=False).reshape(-1, 3)[rowmap]
    assert np.max(np.abs(full - ref)) <= 1e-12 * np.max(np.abs(ref))
    free = (rng.random(u.shape) < 0.8).astype(np.uint8)
    d = np.empty_like(u)
    k_ag.piece_diagonal(conn, Ee, np.diag(K).copy(), free, d)
    assert np.allclose(d, k_ag.piece_diagonal_ref(conn, Ee, np.diag(K), free, u.shape[0]))


def test_transfer_and_bsr_kernels_match_numpy_twins(rng):
    op, _, _ = _blocks(n=6).system()
    mg = GeometricMultigrid(op, coarsening="topology", coarse="galerkin", coarse_nodes=10)
    T = mg.levels[0].transfer
    xc = rng.standard_normal(T.wc.shape)
    out = rng.standard_normal(op.shape)
    ref = k_ag.prolong_ref(*T.p, T.rowmap, xc, T.wc, T.wf, out.reshape(-1, 3))
    T.prolong_add(xc, out)
    assert np.allclose(out.reshape(-1, 3), ref, rtol=0, atol=1e-13)
    rf = rng.standard_normal(op.shape)
    got = np.empty(T.wc.shape)
    T.restrict(rf, got)
    assert np.allclose(got, k_ag.restrict_ref(*T.p, T.rowmap, rf.reshape(-1, 3), T.wf, T.wc),
                       rtol=0, atol=1e-12)
    # the weights are 1 / row length (what the stored-pattern kernels assume)
    p_ptr, p_col, p_w, r_ptr, r_row, r_w, _ = k_ag.prolongation(
        *_prolongation_args(op, mg))
    assert np.array_equal(p_w, k_ag.row_weights(p_ptr))
    outw = rng.standard_normal(op.shape).reshape(-1, 3)
    ref_w = outw.copy()
    k_ag.prolong_add_csr(p_ptr, p_col, p_w, T.rowmap, xc, T.wc, T.wf, ref_w)
    k_ag.prolong_add_rows(p_ptr, p_col, T.rowmap, xc, T.wc, T.wf, outw)
    assert np.allclose(outw, ref_w, rtol=0, atol=1e-13)
    rw, rr = np.empty(T.wc.shape), np.empty(T.wc.shape)
    k_ag.restrict_csr(r_ptr, r_row, r_w, T.rowmap, rf.reshape(-1, 3), T.wf, T.wc, rw)
    k_ag.restrict_rows(r_ptr, r_row, p_ptr, T.rowmap, rf.reshape(-1, 3), T.wf, T.wc, rr)
    assert np.allclose(rr, rw, rtol=0, atol=1e-12)
    A1 = mg._ops[1]
    x = rng.standard_normal(A1.shape)
    y = np.empty_like(x)
    A1.apply_masked(x, y)
    assert np.allclose(y.ravel(), A1.assemble()[0] @ x.ravel(), rtol=1e-13, atol=0)


def _prolongation_args(op, mg):
    """Arguments of ``prolongation`` for the fine → level-1 step of ``mg``."""

    epos, conn, npos, _, _ = fine_piece_mesh(op)
    parent, cpos, cconn, cnpos = coarsen_piece_mesh(epos, conn, npos.shape[0])
    return npos, conn, parent, cpos, cconn, cnpos.shape[0]


def test_galerkin_levels_are_exact_triple_products(rng):
    """Every composite Galerkin level equals ``W_c Pᵀ W_f A W_f P W_c`` (scipy), heterogeneous E."""
    op, _, _ = _blocks(n=8).system()
    op = op.with_E(np.where(op.E > 0, np.exp(rng.uniform(-3, 3, op.E.shape)), 0.0))
    mg = GeometricMultigrid(op, coarsening="topology", coarse="galerkin", coarse_nodes=20,
                            coarse_dtype="float64")
    assert mg.n_levels >= 4
    A0, nodes = op.assemble()
    wf = op.free.reshape(-1, 3)[nodes].ravel().astype(float)
    A = A0.tocsr() - sp.diags(1.0 - wf)
    for i, L in enumerate(mg.levels):
        P = sp.kron(_P(L.transfer), sp.eye(3))
        wc = L.transfer.wc.ravel().astype(float)
        Pt = sp.diags(wf) @ P @ sp.diags(wc)
        Ac = Pt.T @ A @ Pt
        mine = mg._ops[i + 1].assemble()[0].tocsr() - sp.diags(1.0 - wc)
        assert abs(Ac - mine).max() <= 1e-12 * abs(Ac).max(), i
        A, wf = Ac, wc


# --------------------------------------------------------------------------- topology
@pytest.mark.parametrize("opts", TOPOLOGY)
def test_vcycle_never_couples_disconnected_blocks(rng, opts):
    """Two separate blocks: a residual on block A gives a correction on block A only. The box
    hierarchy (today's) leaks into block B through coarse voxels spanning the gap."""
    op, _, _ = _blocks(n=8, gap=1, bridge=False).system()
    left = np.zeros(op.shape, bool)
    left[:, :, :9] = True
    r = rng.standard_normal(op.shape) * op.free * left
    z = GeometricMultigrid(op, coarse_nodes=20, **opts)(r)
    assert np.abs(z[~left]).max() == 0.0
    z_box = GeometricMultigrid(op, coarsening="box", coarse_nodes=20)(r)
    assert np.abs(z_box[~left]).max() > 1e-3 * np.abs(z_box[left]).max()


def test_coarse_space_holds_rigid_modes_of_each_piece():
    """``P · (coarse rigid modes of one piece) = fine rigid modes of that piece`` at every level,
    and no coarse copy takes values from both blocks."""
    op, _, _ = _blocks(n=8, gap=1, bridge=False).system()
    mg = GeometricMultigrid(op, coarsening="topology", coarse="galerkin", coarse_nodes=10)
    assert mg.n_levels >= 3
    _, _, npos, _, _ = fine_piece_mesh(op)
    fine_pos, fine_side = npos, npos[:, 2] <= 8  # block A: node columns 0..8
    for lv, L in zip(mg._struct, mg.levels, strict=True):
        P = _P(L.transfer)
        cpos = lv["npos"]
        # each coarse copy is fed by fine copies of one block only
        feeds_a = P.T @ fine_side.astype(float)
        feeds_b = P.T @ (~fine_side).astype(float)
        assert not np.any((feeds_a > 0) & (feeds_b > 0))
        coarse_side = feeds_a > 0
        for side_f, side_c in ((fine_side, coarse_side), (~fine_side, ~coarse_side)):
            Bf = _modes_at(fine_pos).reshape(-1, 3, 6) * side_f[:, None, None]
            Bc = _modes_at(2 * cpos).reshape(-1, 3, 6) * side_c[:, None, None]
            for m in range(6):
                assert np.allclose(P @ Bc[:, :, m], Bf[:, :, m], atol=1e-12), m
        fine_pos, fine_side = cpos, coarse_side


def _modes_at(pos_kji):
    """Rigid-body modes at lattice points (k, j, i), unit spacing: (n * 3, 6)."""
    z, y, x = (pos_kji[:, d].astype(float) for d in range(3))
    n = x.size
    B = np.zeros((n, 3, 6))
    B[:, 0, 0] = B[:, 1, 1] = B[:, 2, 2] = 1.0
    B[:, 1, 3], B[:, 2, 3] = -z, y
    B[:, 0, 4], B[:, 2, 4] = z, -x
    B[:, 0, 5], B[:, 1, 5] = -y, x
    return B.reshape(n * 3, 6)


@pytest.mark.parametrize("opts", TOPOLOGY)
def test_topology_vcycle_is_symmetric_positive_definite(rng, opts):
    shape = (9, 10, 12)
    E = np.exp(rng.uniform(-2, 2, shape))
    mask = rng.random(shape) < 0.8
    springs = 50.0
    prob = MechanicsProblem(box_grid(shape, (1.0, 1.0, 2.0)), mask, np.where(mask, E, 1.0),
                            nu=0.3, support_stiffness=springs, pleural_pressure=-50.0)
    op, _, _ = prob.system()
    mg = GeometricMultigrid(op, coarse_nodes=30, **opts)
    assert mg.n_levels >= 3
    x = rng.standard_normal(op.shape) * op.free
    y = rng.standard_normal(op.shape) * op.free
    Mx, My = mg(x), mg(y)
    assert abs(np.vdot(Mx, y) - np.vdot(x, My)) < 1e-10 * abs(np.vdot(Mx, y))
    assert np.vdot(Mx, x) > 0 and np.vdot(My, y) > 0


def test_bridged_and_separate_blocks_converge_like_one_block():
    """The composite Galerkin hierarchy solves two separate blocks in the iterations of one
    block and two blocks joined by one voxel in at most twice as many; the box hierarchy
    needs three times as many for separate blocks (measured 15 vs 5)."""
    its = {}
    for name, prob in (("single", _blocks(n=12, single=True)),
                       ("apart", _blocks(n=12, gap=1, bridge=False)),
                       ("bridge", _blocks(n=12, gap=1, bridge=True))):
        op, b, _ = prob.system()
        for co in ("box", "topology"):
            _, info = solve_operator(op, b, method="gmg", rtol=1e-8,
                                     mg_options={"coarsening": co, "coarse_nodes": 100,
                                                 "coarse": "galerkin" if co == "topology"
                                                 else "rediscretise"})
            its[name, co] = info.iterations
    assert its["apart", "topology"] <= its["single", "topology"] + 1, its
    # a one-voxel bridge is a weak link the coarse space still ties (measured 10 vs 5 here)
    assert its["bridge", "topology"] <= 2 * its["single", "topology"], its
    assert its["bridge", "box"] >= its["bridge", "topology"] + 3, its
    assert its["apart", "box"] >= 2 * its["apart", "topology"], its


def test_problem_below_coarse_size_is_solved_directly():
    op, b, _ = _blocks(n=3, single=True).system()
    x, info = solve_operator(op, b, method="gmg", rtol=1e-12)
    assert len(info.levels) == 1 and info.iterations <= 2


def test_springs_supported_lungs_with_hilum_anchors_converge():
    """Regression: on a spring-supported phantom-lung mask anchored at the hilum the composite
    Galerkin coarsest level is singular (dependent prolongation columns near the anchors);
    the V-cycle must stay positive definite and CG converge."""
    from voxlung.grid import VoxelGrid
    from voxlung.phantom import lung_shape_masks

    g = VoxelGrid((30, 29, 40), 6.5, origin=(-126.75, -91.0, -97.5))
    m = lung_shape_masks(g)
    prob = MechanicsProblem(g, m["lungs"], 800.0, nu=0.3, anchors=m["hilum"],
                            pleural_pressure=-100.0, support_stiffness=0.5)
    sol = prob.solve(method="gmg", rtol=1e-8)
    assert sol.info.converged and sol.info.iterations <= 20


# --------------------------------------------------------------------------- semi-coarsening
def test_coarsening_factors_halve_the_fine_axes_of_an_anisotropic_lattice():
    """(k, j, i) factors from (hx, hy, hz): the in-plane axes only while z is coarser, every
    axis once the level is near isotropic; "all" always halves every axis."""
    from voxlung.mechanics.multigrid import coarsening_factors

    assert coarsening_factors((0.98, 0.98, 2.0)) == (1, 2, 2)
    assert coarsening_factors((1.96, 1.96, 2.0)) == (2, 2, 2)
    assert coarsening_factors((1.0, 2.0, 4.0)) == (1, 2, 2)
    assert coarsening_factors((2.0, 4.0, 4.0)) == (1, 1, 2)
    assert coarsening_factors((2.0, 1.0, 1.0)) == (2, 2, 1)
    assert coarsening_factors((0.98, 0.98, 2.0), "all") == (2, 2, 2)


def _aniso_lungs(hz: float, seed: int = 0):
    """Two ellipsoids on a lattice with voxels ``1 × 1 × hz`` (z coarser), heterogeneous E,
    anchored at their tops, pleural pressure."""
    return lung_pair_problem((10, 20, 28), spacing=(1.0, 1.0, hz), z_semi=0.48, seed=seed)


@pytest.mark.parametrize("hz", [2.0, 4.0])
def test_semi_coarsened_galerkin_levels_are_exact_and_hold_rigid_modes(hz):
    """With z coarser than x and y the first levels halve x and y only (twice for
    hz = 4, which streams a level-2 layer from one level-1 layer); every Galerkin level is
    still the exact ``W_c Pᵀ W_f A W_f P W_c`` and ``P`` still interpolates linear fields
    (the rigid modes) exactly."""
    op, _, _ = _aniso_lungs(hz).system()
    mg = GeometricMultigrid(op, coarsening="topology", coarse="galerkin", coarse_nodes=20,
                            coarse_dtype="float64", storage="box")
    factors = [lv["factors"] for lv in mg._struct]
    want = [(1, 2, 2), (2, 2, 2)] if hz == 2.0 else [(1, 2, 2), (1, 2, 2), (2, 2, 2)]
    assert factors[:len(want)] == want and mg.n_levels >= 4
    assert [d["coarsen_factors"] for d in mg.describe()[1:]] == factors
    A0, nodes = op.assemble()
    wf = op.free.reshape(-1, 3)[nodes].ravel().astype(float)
    A = A0.tocsr() - sp.diags(1.0 - wf)
    _, _, fine_pos, _, _ = fine_piece_mesh(op)
    for i, L in enumerate(mg.levels):
        P1 = _P(L.transfer)
        P = sp.kron(P1, sp.eye(3))
        wc = L.transfer.wc.ravel().astype(float)
        Pt = sp.diags(wf) @ P @ sp.diags(wc)
        Ac = Pt.T @ A @ Pt
        mine = mg._ops[i + 1].assemble()[0].tocsr() - sp.diags(1.0 - wc)
        assert abs(Ac - mine).max() <= 1e-12 * abs(Ac).max(), i
        cpos = mg._struct[i]["npos"].astype(np.int64)
        Bf = _modes_at(fine_pos).reshape(-1, 3, 6)
        Bc = _modes_at(cpos * np.array(factors[i])).reshape(-1, 3, 6)
        for m in range(6):
            assert np.allclose(P1 @ Bc[:, :, m], Bf[:, :, m], atol=1e-12), (i, m)
        A, wf, fine_pos = Ac, wc, cpos
    # update() on the semi-coarsened hierarchy equals a fresh build
    E2 = op.E * np.random.default_rng(7).uniform(0.7, 1.3, op.E.shape)
    opts = {"coarsening": "topology", "coarse": "galerkin", "coarse_nodes": 20,
            "coarse_dtype": "float64", "storage": "box"}
    fresh = GeometricMultigrid(op.with_E(E2), **opts)
    assert mg.update(op.with_E(E2)) is mg
    r = np.random.default_rng(8).standard_normal(op.shape) * op.free
    a, c = mg(r), fresh(r)
    assert np.max(np.abs(a - c)) <= 1e-12 * np.max(np.abs(c))


def test_semi_coarsening_converges_on_ct_voxels_as_on_cubic_ones(popi_full):
    """A 16 × 64 × 64 block of the full-resolution POPI CT (0.98 × 0.98 × 2 mm voxels, E
    from HU: 0.2–80 kPa), clamped at its bottom, pressure on the rest, rtol 1e-8: the
    default semi-coarsening needs no more CG iterations than the same block on cubic voxels
    and fewer than halving every axis. Measured: 10, cubic 10, all axes 12 (the whole lungs at full
    resolution: the solver benchmark's POPI rows)."""
    from benchmarks._solver_cases import hu_modulus
    from voxlung.io import read_image

    hu, grid = read_image(popi_full)
    assert np.allclose(grid.spacing, (0.9765625, 0.9765625, 2.0))
    sub = np.asarray(hu[36:52, 166:230, 146:210], dtype=np.float64)
    mask = np.ones(sub.shape, bool)
    anchors = np.zeros_like(mask)
    anchors[0] = True

    def its(h, **mgo):
        p = MechanicsProblem(box_grid(sub.shape, h), mask, hu_modulus(sub, mask), nu=0.35,
                             anchors=anchors, pleural_pressure=-100.0)
        op, b, _ = p.system()
        _, info = solve_operator(op, b, rtol=1e-8,
                                 mg_options={"coarsening": "topology", **mgo})
        assert info.converged
        return info.iterations

    ct = (0.9765625, 0.9765625, 2.0)
    semi, full, cubic = its(ct), its(ct, coarsen_axes="all"), its((0.9765625,) * 3)
    assert semi <= cubic and semi < full, (semi, full, cubic)


def test_bad_coarsen_axes_is_a_named_error():
    op, _, _ = _aniso_lungs(2.0).system()
    with pytest.raises(InputError, match="coarsen_axes"):
        GeometricMultigrid(op, coarsen_axes="xy")
