"""Compact storage (arrays over active voxels and nodes, no bounding box): the compact
operator, the compact multigrid and a float32 Galerkin hierarchy give the bounding-box
results — operator products, diagonal, solutions — to rounding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.cases.lungs import lung_pair_problem
from voxlung.errors import InputError
from voxlung.mechanics import MechanicsProblem
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.element import modal_stiffness
from voxlung.mechanics.multigrid import GeometricMultigrid
from voxlung.mechanics.operator import CompactElasticityOperator
from voxlung.mechanics.solvers import solve_operator

SUPPORTS = [{}, {"support_stiffness": 0.5}, {"support_stiffness": 0.5, "support_mode": "normal"}]


def _lungs(support: dict, seed: int = 0) -> MechanicsProblem:
    """Two ellipsoids in a box (29 % of it active at this size), heterogeneous E, anchored at
    their tops, pleural pressure, optionally on chest-wall springs."""
    return lung_pair_problem((12, 14, 20), seed=seed, **support)


@pytest.mark.parametrize("support", SUPPORTS)
def test_compact_operator_equals_box_operator(rng, support):
    """apply (constrained, unconstrained), diagonal, springs and the assembled matrix of the
    compact operator are the box operator's on the active DOFs, and zero is all it drops."""
    op, b, _ = _lungs(support).system()
    oc = op.compact()
    assert isinstance(oc, CompactElasticityOperator) and oc.storage == "compact"
    assert oc.shape == (int(op.active.sum()), 3) and oc.n_free == op.n_free
    assert np.array_equal(oc.expand(oc.compress(b)), b)  # b is zero off the active nodes
    x = rng.standard_normal(op.shape)
    for constrained in (True, False):
        y = op.apply(x, constrained=constrained)
        yc = oc.apply(oc.compress(x), constrained=constrained)
        assert np.max(np.abs(oc.compress(y) - yc)) <= 1e-12 * np.max(np.abs(y))
        assert np.array_equal(oc.expand(yc) != 0, y != 0)
    d = op.diagonal()
    assert np.max(np.abs(oc.compress(d) - oc.diagonal())) <= 1e-13 * d.max()
    assert np.allclose(oc.compress(op.spring_force(x)), oc.spring_force(oc.compress(x)),
                       rtol=0, atol=1e-13 * (1 + np.abs(op.spring_force(x)).max()))
    A, nodes = op.assemble()
    Ac, nc = oc.assemble()
    assert np.array_equal(nodes, oc.nodes) and np.array_equal(nc, np.arange(oc.nodes.size))
    assert abs(A - Ac).max() <= 1e-12 * abs(A).max()
    assert np.allclose(oc.expand_E(), op.E, rtol=0, atol=0)


@pytest.mark.parametrize("support", SUPPORTS)
def test_compact_solves_equal_box_solves(support):
    """The same CG iterates to rounding: box operator + box multigrid, box operator +
    compact V-cycle (``storage="compact"``), compact operator + compact multigrid."""
    op, b, _ = _lungs(support).system()
    oc = op.compact()
    mgo = {"coarse_nodes": 40}
    xb, ib = solve_operator(op, b, rtol=1e-10, mg_options=mgo)
    xm, im = solve_operator(op, b, rtol=1e-10, mg_options={**mgo, "storage": "compact"})
    xc, ic = solve_operator(oc, oc.compress(b), rtol=1e-10, mg_options=mgo)
    assert ib.levels[0]["nodes"] > 10 * ib.levels[-1]["nodes"]  # a real hierarchy
    scale = np.max(np.abs(xb))
    assert ib.iterations == im.iterations == ic.iterations
    assert np.max(np.abs(xm - xb)) <= 1e-10 * scale
    assert np.max(np.abs(oc.expand(xc) - xb)) <= 1e-10 * scale


def test_float32_coarse_matrices_keep_the_iterations(rng):
    """Galerkin matrices stored in float32: the same CG iteration count and a solution within
    the solver tolerance of the float64 hierarchy's; the stored matrices are the float64
    ones to float32 rounding (summed in float32: a few ulps)."""
    op, b, _ = _lungs({"support_stiffness": 0.5, "support_mode": "normal"}).system()
    oc = op.compact()
    bc = oc.compress(b)
    x64, i64 = solve_operator(oc, bc, rtol=1e-10,
                              mg_options={"coarse_nodes": 40, "coarse_dtype": "float64"})
    mg32 = GeometricMultigrid(oc, coarse_dtype="float32", coarse_nodes=40)
    mg64 = GeometricMultigrid(oc, coarse_nodes=40, coarse_dtype="float64")
    assert mg64.n_levels >= 3
    # "auto" (the default): float32 where the V-cycle is compact, float64 in the box
    assert GeometricMultigrid(oc, coarse_nodes=40).coarse_dtype == np.float32
    assert GeometricMultigrid(op, coarse_nodes=40).coarse_dtype == np.float32
    assert GeometricMultigrid(op, coarse_nodes=40, storage="box").coarse_dtype == np.float64
    for a, c in zip(mg32._ops[1:], mg64._ops[1:], strict=True):
        assert a.data.dtype == np.float32 and c.data.dtype == np.float64
        assert np.max(np.abs(a.data - c.data)) <= 1e-6 * np.max(np.abs(c.data))
    x32, i32 = solve_operator(oc, bc, rtol=1e-10,
                              mg_options={"coarse_dtype": "float32", "coarse_nodes": 40})
    assert i32.iterations == i64.iterations
    assert np.max(np.abs(x32 - x64)) <= 1e-9 * np.max(np.abs(x64))


@pytest.mark.parametrize("outer", ["box", "compact"])
def test_compact_update_equals_a_fresh_build(rng, outer):
    """``update`` of a compact multigrid (box or compact operator outside) for new moduli
    gives what a fresh build gives."""
    op, _, _ = _lungs({"support_stiffness": 0.5}).system()
    E2 = op.E * rng.uniform(0.7, 1.3, op.E.shape)
    if outer == "box":
        op1, op2 = op, op.with_E(E2)
    else:
        op1 = op.compact()
        op2 = op1.with_E(E2)
    mg = GeometricMultigrid(op1, storage="compact", coarse_nodes=40)
    assert mg.n_levels >= 3
    fresh = GeometricMultigrid(op2, storage="compact", coarse_nodes=40)
    assert mg.update(op2) is mg
    r = rng.standard_normal(op1.shape) * op1.free
    a, c = mg(r), fresh(r)
    assert np.max(np.abs(a - c)) <= 1e-12 * np.max(np.abs(c))


def test_compact_storage_bad_options_are_named_errors():
    op, _, _ = _lungs({}).system()
    with pytest.raises(InputError, match="storage must be"):
        GeometricMultigrid(op, storage="sparse")
    with pytest.raises(InputError, match="coarsening='topology'"):
        GeometricMultigrid(op, storage="compact", coarsening="box")
    with pytest.raises(InputError, match="coarse_dtype"):
        GeometricMultigrid(op, coarse_dtype="float16")
    mg = GeometricMultigrid(op.compact())
    with pytest.raises(InputError, match="compact-storage"):
        mg.update(op)
    with pytest.raises(ValueError, match="with_E"):
        op.compact().with_E(np.ones(3))


@pytest.mark.parametrize("method", ["jacobi", "direct", "amg"])
def test_every_method_solves_the_compact_system(method):
    """The preconditioner registry works on a compact operator: the solution is the box
    solution (its assembled form is the box operator's restricted to active nodes)."""
    op, b, _ = _lungs({"support_stiffness": 0.5, "support_mode": "normal"}).system()
    oc = op.compact()
    xb, _ = solve_operator(op, b, method="direct", rtol=1e-10)
    xc, info = solve_operator(oc, oc.compress(b), method=method, rtol=1e-10, maxiter=3000)
    assert info.converged
    assert np.max(np.abs(oc.expand(xc) - xb)) <= 1e-8 * np.max(np.abs(xb))


def test_benchmark_case_in_compact_storage_gives_the_box_solution():
    """The solver benchmark's compact variant (the system compressed before the
    preconditioner) solves the same problem: same DOFs, iterations and displacements."""
    from benchmarks import _solver_cases as sc

    inputs = sc.two_blocks_inputs(6)
    box = sc.gmg_case(inputs, mg_options={"coarse_nodes": 40}, keep_solution=True,
                      storage="box")
    cmp_ = sc.gmg_case(inputs, mg_options={"coarse_nodes": 40, "storage": "compact",
                                           "coarse_dtype": "float32"}, keep_solution=True)
    auto = sc.gmg_case(inputs, mg_options={"coarse_nodes": 40}, keep_solution=True)
    assert (box["system_storage"], cmp_["system_storage"], auto["system_storage"]) == (
        "box", "compact", "compact")  # the default path discretises a partial mask compactly
    assert np.max(np.abs(auto["solution"] - cmp_["solution"])) <= 1e-12 * np.max(
        np.abs(cmp_["solution"]))
    assert cmp_["dofs"] == box["dofs"]
    assert cmp_["convergence"]["iterations"] == box["convergence"]["iterations"]
    u, v = box["solution"], cmp_["solution"]
    # two solves to rtol 1e-8 of a bridged (ill-conditioned) problem: measured 1.5e-7 apart
    # (float32 coarse matrices; 1e-10 with float64 ones)
    assert u.shape == v.shape and np.max(np.abs(u - v)) <= 1e-6 * np.max(np.abs(u))


def test_compact_hierarchy_stores_half_the_galerkin_matrix_and_no_transpose(rng):
    """Compact storage keeps each Galerkin level by its upper triangle (diagonal block first
    in every row) and restricts without ``Pᵀ``: the symmetric product equals its NumPy twin
    and the box hierarchy's full-storage level; the scatter restriction equals ``Pᵀ`` of the
    box hierarchy's transfer; and they store fewer than 0.6 × the blocks."""
    from voxlung.kernels import agglomerate as k_ag

    op, _, _ = _lungs({"support_stiffness": 0.5, "support_mode": "normal"}).system()
    mgc = GeometricMultigrid(op.compact(), coarse_nodes=40, coarse_dtype="float64")
    mgb = GeometricMultigrid(op, coarse_nodes=40, storage="box")
    assert mgc.n_levels == mgb.n_levels >= 3
    for c, b in zip(mgc._ops[1:], mgb._ops[1:], strict=True):
        assert c.symmetric and not b.symmetric
        rows = np.repeat(np.arange(c.shape[0]), np.diff(c.indptr))
        assert np.all(c.indices >= rows) and np.array_equal(c.indices[c.indptr[:-1]],
                                                            np.arange(c.shape[0]))
        assert c.data.shape[0] < 0.6 * b.data.shape[0]
        x = rng.standard_normal(c.shape)
        y = c.apply(x, np.empty(c.shape))
        scale = np.max(np.abs(y))
        assert np.max(np.abs(y - k_ag.bsr_sym_apply_ref(c.indptr, c.indices, c.data, x))) \
            <= 1e-13 * scale
        assert np.max(np.abs(y - b.apply(x, np.empty(b.shape)))) <= 1e-13 * scale
        r = rng.standard_normal(c.shape)  # the in-place residual update r −= A x
        assert c.in_place_residual and not b.in_place_residual
        assert np.max(np.abs(c.apply_sub(x, r.copy()) - (r - y))) <= 1e-13 * scale
        Ac, Ab = c.assemble()[0], b.assemble()[0]
        a_max = abs(Ab).max()  # the diagonal blocks are symmetric to rounding only
        assert abs(Ac - Ac.T).max() <= 1e-13 * a_max and abs(Ac - Ab).max() <= 1e-13 * a_max
    for i, (Lc, Lb) in enumerate(zip(mgc.levels, mgb.levels, strict=True)):
        # no vector for A d in the compact smoother; in the box one only on the matrix-free
        # finest level (its full-storage Galerkin levels keep one)
        assert Lc.t is None and (Lb.t is None) == (i == 0)
        assert Lc.transfer._r is None and Lb.transfer._r is not None
        assert Lc.transfer._rowmap.size == 0  # the identity row map is not stored
        nf = Lc.transfer.wf.shape[0]
        rf = rng.standard_normal((nf, 3))
        rb = np.zeros(Lb.op.shape)  # the finest box level has box-shaped vectors
        rb.reshape(-1, 3)[Lb.transfer.rowmap] = rf
        got, want = np.empty(Lc.transfer.wc.shape), np.empty(Lb.transfer.wc.shape)
        Lc.transfer.restrict(rf, got)
        Lb.transfer.restrict(rb, want)
        assert np.max(np.abs(got - want)) <= 1e-13 * np.max(np.abs(want))
        assert np.max(np.abs(got - k_ag.restrict_ref(*Lc.transfer.p, Lc.transfer.rowmap, rf,
                                                      Lc.transfer.wf, Lc.transfer.wc))) \
            <= 1e-13 * np.max(np.abs(want))


def test_float32_inverse_diagonal_keeps_the_iterations(monkeypatch):
    """The smoothers' D⁻¹ in float32 (preconditioner-only data) against float64: CG needs the
    same iterations within 1 and reaches the same solution within the solver tolerance."""
    import voxlung.mechanics.multigrid.smoothers as mgm

    op, b, _ = _lungs({"support_stiffness": 0.5}).system()
    oc = op.compact()
    bc = oc.compress(b)
    opts = {"coarse_nodes": 40}
    x32, i32 = solve_operator(oc, bc, rtol=1e-10, mg_options=opts)
    assert i32.preconditioner.mg.levels[0].dinv.dtype == np.float32
    monkeypatch.setattr(mgm, "_DINV_DTYPE", np.float64)
    x64, i64 = solve_operator(oc, bc, rtol=1e-10, mg_options=opts)
    assert i64.preconditioner.mg.levels[0].dinv.dtype == np.float64
    assert abs(i32.iterations - i64.iterations) <= 1
    assert np.max(np.abs(x32 - x64)) <= 1e-9 * np.max(np.abs(x64))


def test_cg_keeps_its_product_in_the_vcycle_scratch(monkeypatch):
    """CG's ``A p`` lives in the finest smoother's product vector (one nodal vector less):
    the iterates are exactly those of CG without it, which keeps ``A p`` in ``z``'s memory
    (``z`` is dead between the direction update and the next preconditioner application);
    a box operator outside a compact V-cycle lends nothing (other shapes)."""
    from voxlung.mechanics.multigrid import GeometricMultigrid as GMG

    op, b, _ = _lungs({}).system()
    oc = op.compact()
    bc = oc.compress(b)
    x1, i1 = solve_operator(oc, bc, rtol=1e-10, mg_options={"coarse_nodes": 40})
    mg = i1.preconditioner.mg
    L = mg.levels[0]  # the compact finest level updates residuals in place: no t to lend
    assert L.t is None and mg.work_vector() is L.r and L.r.shape == oc.shape
    assert GMG(op, storage="compact", coarse_nodes=40).work_vector() is None
    monkeypatch.setattr(GMG, "work_vector", lambda self: None)
    x2, i2 = solve_operator(oc, bc, rtol=1e-10, mg_options={"coarse_nodes": 40})
    assert i1.iterations == i2.iterations and np.array_equal(x1, x2)
    from voxlung.mechanics.solvers import pcg  # a work vector that does not fit is ignored

    x3, i3 = pcg(oc.apply_masked, bc, mg.apply, rtol=1e-10, work=np.empty(7))
    assert i3.iterations == i1.iterations and np.array_equal(x3, x1)


def test_compact_operator_derives_its_masks_and_uses_int32_indices():
    """``fixed`` and ``active_dofs`` of a compact operator are derived from ``free`` and the
    voxel indices from the connectivity (not stored), and the flat box indices are int32
    below 2³¹ box nodes."""
    op, _, _ = _lungs({}).system()
    oc = op.compact()
    assert oc.nodes.dtype == oc.voxels.dtype == np.int32
    assert np.array_equal(oc.fixed, op.fixed.reshape(-1, 3)[oc.nodes] & True)
    assert np.array_equal(oc.free, op.free.reshape(-1, 3)[oc.nodes])
    assert oc.active_dofs.shape == oc.shape and np.all(oc.active_dofs == 1)
    assert "fixed" not in vars(oc) and "active_dofs" not in vars(oc)
    assert "voxels" not in vars(oc) and np.array_equal(oc.voxels, np.flatnonzero(op.E > 0))
    assert np.array_equal(oc.with_E(2 * oc.E).voxels, oc.voxels)


@pytest.mark.parametrize("support", SUPPORTS)
def test_in_place_residual_updates_match_their_twins(rng, support, monkeypatch):
    """``apply_sub`` (``r −= W A W d`` in place: the hex8 part, axis and block springs) and
    the Chebyshev updates without ``A d`` equal their NumPy twins and ``r − apply(d)``; the
    compact V-cycle built on them equals the NumPy reference smoother to rounding."""
    import voxlung.mechanics.multigrid.smoothers as mgm
    from voxlung.kernels import agglomerate as k_ag
    from voxlung.kernels import vector as k_v

    op, _, _ = _lungs(support).system()
    oc = op.compact()
    d = rng.standard_normal(oc.shape) * oc.free
    r = rng.standard_normal(oc.shape)
    want = r - oc.apply_masked(d, np.empty(oc.shape))
    got = oc.apply_sub(d, r.copy())
    scale = np.max(np.abs(want))
    assert np.max(np.abs(got - want)) <= 1e-13 * scale
    rows, cols, vals = oc._modal
    y = k_ag.piece_apply_sub_w(d, oc.conn, oc.E, oc.layer_ptr, rows, cols, vals, oc.free,
                               r.copy())
    assert np.max(np.abs(y - k_ag.piece_apply_sub_w_ref(d, oc.conn, oc.E, oc.K_ref, oc.free,
                                                         r))) <= 1e-13 * scale
    A = rng.standard_normal((24, 24))  # not a box element: the generic sparse loop
    y = k_ag.piece_apply_sub_w(d, oc.conn, oc.E, oc.layer_ptr, *modal_stiffness(A @ A.T),
                               oc.free, r.copy())
    want_a = k_ag.piece_apply_sub_w_ref(d, oc.conn, oc.E, A @ A.T, oc.free, r)
    assert np.max(np.abs(y - want_a)) <= 1e-12 * np.max(np.abs(want_a))
    held = k_ag.held_entries(oc.free)
    assert held.size == int((oc.free == 0).sum()) > 0
    for Km in (oc.K_ref, A @ A.T):  # the mask given by its zeros: the same update
        y = k_ag.piece_apply_sub_held(d, oc.conn, oc.E, oc.layer_ptr, *modal_stiffness(Km),
                                      held, r.copy())
        want_h = k_ag.piece_apply_sub_held_ref(d, oc.conn, oc.E, Km, held, r)
        assert np.max(np.abs(y - want_h)) <= 1e-12 * np.max(np.abs(want_h))
        assert np.array_equal(y.reshape(-1)[held], r.reshape(-1)[held])  # held rows untouched
        assert np.max(np.abs(want_h - k_ag.piece_apply_sub_w_ref(
            d, oc.conn, oc.E, Km, oc.free, r))) <= 1e-13 * np.max(np.abs(want_h))
    nodes = np.array([1, 5, 9])
    B = rng.standard_normal((3, 3, 3))
    s = rng.uniform(0, 1, oc.shape)
    y = k_ag.springs_sub_w(s, d, oc.free, nodes, B, r.copy())
    assert np.max(np.abs(y - k_ag.springs_sub_w_ref(s, d, oc.free, nodes, B, r))) <= 1e-13 * (
        1 + np.max(np.abs(r)))
    dinv = rng.uniform(0.5, 2, r.size).astype(np.float32)
    for zero in (True, False):
        a = [rng.standard_normal(r.size) for _ in range(3)]  # x, r, d
        b = [v.copy() for v in a]
        k_v.cheb_start_r(a[0], a[1], a[2], dinv, 0.7, zero)
        k_v.cheb_start_r_ref(b[0], b[1], b[2], dinv, 0.7, zero)
        k_v.cheb_step_r(a[0], a[1], a[2], dinv, 0.3, 1.1)
        k_v.cheb_step_r_ref(b[0], b[1], b[2], dinv, 0.3, 1.1)
        for u, v in zip(a, b, strict=True):
            assert np.max(np.abs(u - v)) <= 1e-14 * np.max(np.abs(v))
    mg = GeometricMultigrid(oc, coarse_nodes=40)
    assert mg.levels[0].t is None
    rr = rng.standard_normal(oc.shape) * oc.free
    z = mg(rr)
    monkeypatch.setattr(mgm, "_FUSED", False)
    zref = mg(rr)
    assert np.max(np.abs(z - zref)) <= 1e-12 * np.max(np.abs(zref))


def test_upper_pattern_and_upper_assembly_match_their_twins(rng):
    """:func:`~voxlung.kernels.agglomerate.bsr_upper_pattern` and
    :func:`~voxlung.kernels.agglomerate.bsr_add_elements_upper` against their NumPy twins on
    a piece mesh's pattern and random symmetric element matrices."""
    from voxlung.kernels import agglomerate as k_ag

    op, _, _ = _lungs({}).system()
    oc = op.compact()
    conn, n = oc.conn[:400], oc.nodes.size
    ip, ind, _ = k_ag.bsr_pattern(conn, n)
    up, ui = k_ag.bsr_upper_pattern(ip, ind)
    rp, ri = k_ag.bsr_upper_pattern_ref(ip, ind)
    assert np.array_equal(up, rp) and np.array_equal(ui, ri)
    K = rng.standard_normal((conn.shape[0], 24, 24))
    K = K + K.transpose(0, 2, 1)
    got = k_ag.bsr_add_elements_upper(K, conn, up, ui, np.zeros((ui.size, 3, 3)))
    want = k_ag.bsr_add_elements_upper_ref(K, conn, up, ui, n)
    assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))


@pytest.mark.parametrize("support", SUPPORTS)
def test_float32_smoother_kernels_match_their_float64_twins(rng, support):
    """The float32-vector specialisations the ``smoother_dtype="float32"`` V-cycle runs —
    the in-place residual update (float32 ``d`` or float64 ``x`` into a float32 ``r``, the
    hex8 part and the springs), the Chebyshev updates (float32 ``r, d``, float64 ``x``) and
    the restriction of a float32 residual — against the float64 NumPy twins fed with the
    same (float32-rounded) inputs. Tolerance: every entry of a float32 output is rounded
    once per element or spring that adds into it (≤ 9 roundings of 2⁻²⁴ of a partial sum)
    and once when stored: ≤ 1e-6 of the largest partial sum (``|r| + |A d|``)."""
    from voxlung.kernels import agglomerate as k_ag
    from voxlung.kernels import vector as k_v

    op, _, _ = _lungs(support).system()
    oc = op.compact()
    f32 = np.float32
    r32 = rng.standard_normal(oc.shape).astype(f32)
    d64 = rng.standard_normal(oc.shape) * oc.free
    for d in (d64.astype(f32), d64):  # a float32 d (smoother steps) or float64 x (residual)
        dd = d.astype(np.float64)
        want = r32.astype(np.float64) - oc.apply_masked(dd, np.empty(oc.shape))
        scale = np.max(np.abs(r32)) + np.max(np.abs(want - r32))
        got = oc.apply_sub(d, r32.copy())
        assert got.dtype == f32
        assert np.max(np.abs(got - want)) <= 1e-6 * scale
        rows, cols, vals = oc._modal
        held = oc.held
        got = k_ag.piece_apply_sub_held(d, oc.conn, oc.E, oc.layer_ptr, rows, cols, vals,
                                        held, r32.copy())
        want_h = k_ag.piece_apply_sub_held_ref(dd, oc.conn, oc.E, oc.K_ref, held,
                                               r32.astype(np.float64))
        assert np.max(np.abs(got - want_h)) <= 1e-6 * scale
        assert np.array_equal(got.reshape(-1)[held], r32.reshape(-1)[held])
    nodes = np.array([1, 5, 9])
    B = rng.standard_normal((3, 3, 3))
    s = rng.uniform(0, 1, oc.shape)
    d = d64.astype(f32)
    got = k_ag.springs_sub_w(s, d, oc.free, nodes, B, r32.copy())
    want = k_ag.springs_sub_w_ref(s, d.astype(np.float64), oc.free, nodes, B,
                                  r32.astype(np.float64))
    assert got.dtype == f32 and np.max(np.abs(got - want)) <= 1e-6 * np.max(np.abs(want))
    dinv = rng.uniform(0.5, 2, r32.size).astype(f32)
    for zero in (True, False):
        x = rng.standard_normal(r32.size)
        rv = rng.standard_normal(r32.size).astype(f32)
        dv = rng.standard_normal(r32.size).astype(f32)
        a = [x.copy(), rv.copy(), dv.copy()]
        b = [x.copy(), rv.astype(np.float64), dv.astype(np.float64)]
        k_v.cheb_start_r(a[0], a[1], a[2], dinv, 0.7, zero)
        k_v.cheb_start_r_ref(b[0], b[1], b[2], dinv, 0.7, zero)
        k_v.cheb_step_r(a[0], a[1], a[2], dinv, 0.3, 1.1)
        k_v.cheb_step_r_ref(b[0], b[1], b[2], dinv, 0.3, 1.1)
        assert a[0].dtype == np.float64 and a[2].dtype == f32
        for u, v in zip(a, b, strict=True):
            assert np.max(np.abs(u - v)) <= 1e-6 * np.max(np.abs(v))
    mg = GeometricMultigrid(oc, coarse_nodes=40, coarse_dtype="float32")
    tr = mg.levels[0].transfer
    assert tr.layer_ptr is not None  # the compact restriction: P's rows scattered
    rf = rng.standard_normal(oc.shape).astype(f32)
    nc = mg._ops[1].shape
    got = np.empty(nc)
    tr.restrict(rf, got)
    want = np.empty(nc)
    tr.restrict(rf.astype(np.float64), want)
    p_ptr, p_col, p_w = tr.p
    ref = k_ag.restrict_ref(p_ptr, p_col, p_w, np.arange(oc.shape[0]), rf.astype(np.float64),
                            tr.wf, tr.wc)
    assert np.max(np.abs(got - want)) <= 1e-13 * np.max(np.abs(want))
    assert np.max(np.abs(got - ref.reshape(nc))) <= 1e-12 * np.max(np.abs(ref))
    got32 = np.empty(nc, f32)  # a float32 coarse residual (coarse vectors in float32)
    tr.restrict(rf, got32)
    assert np.max(np.abs(got32 - ref.reshape(nc))) <= 1e-6 * np.max(np.abs(ref))
    xc = rng.standard_normal(nc).astype(f32)  # prolongation of a float32 coarse correction
    for out_dt in (f32, np.float64):
        base = rng.standard_normal(oc.shape).astype(out_dt)
        got = base.copy()
        tr.prolong_add(xc, got)
        want = k_ag.prolong_ref(p_ptr, p_col, p_w, np.arange(oc.shape[0]),
                                xc.astype(np.float64), tr.wc, tr.wf,
                                base.astype(np.float64))
        assert got.dtype == out_dt
        assert np.max(np.abs(got - want)) <= 1e-6 * np.max(np.abs(want))
    A = mg._ops[1]  # a float32 coarse level in upper-triangle storage on float32 vectors
    assert A.symmetric and A.data.dtype == f32
    x32 = rng.standard_normal(nc).astype(f32)
    r0 = rng.standard_normal(nc).astype(f32)
    got = A.apply_sub(x32, r0.copy())
    want = r0 - k_ag.bsr_sym_apply_ref(A.indptr, A.indices, A.data, x32.astype(np.float64))
    scale = np.max(np.abs(r0)) + np.max(np.abs(want - r0))
    assert got.dtype == f32 and np.max(np.abs(got - want)) <= 1e-6 * scale


@pytest.mark.parametrize("support", SUPPORTS)
def test_float32_smoother_vectors_keep_the_iterations(support):
    """``smoother_dtype="float32"`` (the finest smoother's ``r`` and ``d`` in float32): the
    same CG iteration count as float64 vectors, a float64 solution meeting the tolerance
    (its residual recomputed here), within the tolerance of the float64 smoother's; CG keeps
    ``A p`` in ``z`` (no work vector lent); ``update`` equals a fresh build."""
    op, b, _ = _lungs(support).system()
    oc = op.compact()
    bc = oc.compress(b)
    base = {"coarse_nodes": 40, "coarse_dtype": "float32"}
    x64, i64 = solve_operator(oc, bc, rtol=1e-10, mg_options=base)
    x32, i32 = solve_operator(oc, bc, rtol=1e-10, mg_options={**base,
                                                               "smoother_dtype": "float32"})
    mg = i32.preconditioner.mg
    assert all(v.dtype == np.float32 for L in mg.levels for v in (L.r, L.d))
    assert all(L.x.dtype == L.b.dtype == np.float32 for L in mg.levels[1:])
    assert mg.work_vector() is None
    assert x32.dtype == np.float64 and i32.iterations == i64.iterations
    res = np.linalg.norm(bc - oc.apply(x32)) / np.linalg.norm(bc)
    assert res <= 1e-10
    assert np.max(np.abs(x32 - x64)) <= 1e-9 * np.max(np.abs(x64))
    E2 = oc.E * np.random.default_rng(3).uniform(0.7, 1.3, oc.E.shape)
    fresh = GeometricMultigrid(oc.with_E(E2), smoother_dtype="float32", **base)
    assert mg.update(oc.with_E(E2)) is mg
    r = np.random.default_rng(4).standard_normal(oc.shape) * oc.free
    a, c = mg(r), fresh(r)
    assert np.max(np.abs(a - c)) <= 1e-12 * np.max(np.abs(c))


def test_float32_smoother_bad_options_are_named_errors():
    op, _, _ = _lungs({}).system()
    with pytest.raises(InputError, match="smoother_dtype='float32' needs storage='compact'"):
        GeometricMultigrid(op, smoother_dtype="float32", storage="box")
    assert GeometricMultigrid(op, smoother_dtype="float32").storage == "compact"  # auto
    with pytest.raises(InputError, match="smoother_dtype must be"):
        GeometricMultigrid(op.compact(), smoother_dtype="float16")
    mg = GeometricMultigrid(op, storage="compact", smoother_dtype="float32")  # box outside
    assert mg.levels[0].r.dtype == np.float32 and mg.work_vector() is None


def test_auto_smoother_dtype_is_float32_on_large_compact_hierarchies(monkeypatch):
    """``smoother_dtype="auto"`` (default): float32 vectors on a compact hierarchy from
    ``SMOOTHER32_DOFS`` free DOFs on (lowered here to the test lungs' size), float64 below
    it and in box storage whatever the size; with float32 the same iterations and the same
    solution to the tolerance as float64."""
    import voxlung.mechanics.multigrid.multilevel as mgm

    op, b, _ = _lungs({}).system()
    oc = op.compact()
    bc = oc.compress(b)
    assert GeometricMultigrid(oc).levels[0].r.dtype == np.float64  # 4 M DOFs: far above
    monkeypatch.setattr(mgm, "SMOOTHER32_DOFS", int(oc.n_free))
    mg = GeometricMultigrid(oc)
    assert mg.smoother_dtype == np.float32 and mg.levels[0].r.dtype == np.float32
    assert GeometricMultigrid(op, storage="box").levels[0].r.dtype == np.float64
    monkeypatch.setattr(mgm, "SMOOTHER32_DOFS", int(oc.n_free) + 1)
    assert GeometricMultigrid(oc).smoother_dtype == np.float64
    monkeypatch.setattr(mgm, "SMOOTHER32_DOFS", 1)
    x32, i32 = solve_operator(oc, bc, rtol=1e-10, mg_options={"coarse_nodes": 40})
    x64, i64 = solve_operator(oc, bc, rtol=1e-10, mg_options={"coarse_nodes": 40,
                                                               "smoother_dtype": "float64"})
    assert i32.preconditioner.mg.smoother_dtype == np.float32
    assert i32.iterations == i64.iterations
    assert np.max(np.abs(x32 - x64)) <= 1e-9 * np.max(np.abs(x64))


def test_compact_route_keeps_cg_in_memory_it_owns(monkeypatch):
    """The compact route lends CG the box solution's memory (iterate, z, p) and the
    gathered right-hand side (residual): the solution returned is the array that held the
    iterate, and nothing else of box size is made for it."""
    import voxlung.mechanics.solvers as solvers

    seen = {}
    real = solvers.pcg

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(solvers, "pcg", spy)
    system = _lungs({}).discretise()
    x, info = solvers.LinearSolver(system, "gmg", {"coarse_nodes": 40}).solve(rtol=1e-10)
    assert info.cg_storage == "compact" and seen["overwrite_b"] is True
    lent = [seen["x_out"], *seen["vectors"]]
    # as many compact vectors as the box holds, up to three (here 1707 of 4095 nodes: two)
    assert len(lent) == min(3, x.size // lent[0].size) == 2
    assert all(np.shares_memory(v, x) for v in lent)
    assert not any(np.shares_memory(a, b) for i, a in enumerate(lent) for b in lent[i + 1:])


@pytest.mark.parametrize("support", SUPPORTS)
def test_linear_solver_runs_cg_on_the_compact_vcycle_operator(support):
    """On a lung-like mask the default LinearSolver runs CG over active nodes only (the
    compact V-cycle's fine operator): the same iterations and solution as CG in the box
    (``cg_storage="box"``) to rounding, box arrays in and out, the box vectors of the
    V-cycle never made; warm starts, updates and the lazy path take the same route."""
    from voxlung.mechanics.solvers import CG_STORAGES, LinearSolver

    system = _lungs(support).discretise()
    op = system.operator
    mgo = {"coarse_nodes": 40}
    auto = LinearSolver(system, "gmg", mgo)
    box = LinearSolver(system, "gmg", mgo, cg_storage="box")
    xa, ia = auto.solve(rtol=1e-10)
    xb, ib = box.solve(rtol=1e-10)
    assert ia.cg_storage == "compact" and ib.cg_storage == "box"
    assert ia.as_dict()["cg_storage"] == "compact"
    mg = auto.preconditioner.mg
    assert mg.compact_operator is mg._ops[0] and mg._rc is None  # no box gather vectors
    assert xa.shape == op.shape and not np.any(xa[op.free == 0])
    scale = np.max(np.abs(xb))
    assert ia.iterations == ib.iterations
    assert np.max(np.abs(xa - xb)) <= 1e-10 * scale
    assert np.max(np.abs(op.apply_masked(xa, np.empty_like(xa)) - system.rhs)) <= \
        1e-8 * np.max(np.abs(system.rhs))
    # a warm start from the solution converges at once, in either storage
    _, iw = auto.solve(rtol=1e-10, x0=xa)
    assert iw.iterations <= 1
    # another E: refreshed and lazy updates solve the new system on the compact operator
    E2 = system.problem.E * np.random.default_rng(1).uniform(0.7, 1.3, system.problem.E.shape)
    s2 = system.with_E(E2)
    ref, _ = LinearSolver(s2, "gmg", mgo, cg_storage="box").solve(rtol=1e-10)
    for refresh in ("always", "lazy"):
        solver = LinearSolver(system, "gmg", mgo)
        solver.solve(rtol=1e-10)
        solver.update(s2, refresh=refresh)
        x2, i2 = solver.solve(rtol=1e-10, x0=xa)
        assert i2.cg_storage == "compact" and (i2.lazy is not None) == (refresh == "lazy")
        assert np.max(np.abs(x2 - ref)) <= 1e-9 * np.max(np.abs(ref)), refresh
        mg2 = solver.preconditioner.mg  # CG's operator has the new E, the V-cycle's is kept
        assert np.array_equal(mg2.compact_operator_for(s2.operator).E, s2.operator.compact().E)
        assert (mg2.compact_operator is mg2.compact_operator_for(s2.operator)) == \
            (refresh == "always")
    # a box V-cycle has no compact view: CG stays in the box
    xs, is_ = LinearSolver(system, "gmg", {**mgo, "storage": "box"}).solve(rtol=1e-10)
    assert is_.cg_storage == "box" and np.max(np.abs(xs - xb)) <= 1e-10 * scale
    assert CG_STORAGES == ("auto", "box")
    with pytest.raises(InputError, match="cg_storage"):
        LinearSolver(system, "gmg", cg_storage="compact")
    with pytest.raises(InputError, match="apply_compact"):
        GeometricMultigrid(op, storage="box").apply_compact(np.zeros(op.shape), None)


@pytest.mark.parametrize("fill", [0.05, 0.31, 0.9, 1.0])
def test_in_place_expansion_matches_its_twin(rng, fill):
    """Scattering a compact field held at the front of a box array over that array, in
    place: the numba kernel equals its NumPy twin (and a plain expand) exactly, for sparse
    and dense active sets, first and last node included or not."""
    from voxlung.kernels import vector as k_v

    m = 5000
    for nodes in (np.flatnonzero(rng.random(m) < fill),
                  np.r_[0, np.flatnonzero(rng.random(m - 2) < fill) + 1, m - 1]):
        for idx in (nodes.astype(np.int32), nodes.astype(np.int64)):
            n = idx.size
            v = rng.standard_normal((n, 3))
            want = np.zeros((m, 3))
            want[idx] = v
            bufs = [rng.standard_normal(3 * m) for _ in range(2)]
            for buf in bufs:
                buf[:3 * n] = v.ravel()
            k_v.expand_in_place(bufs[0], idx, n)
            k_v.expand_in_place_ref(bufs[1], idx, n)
            assert np.array_equal(bufs[0].reshape(m, 3), want)
            assert np.array_equal(bufs[1].reshape(m, 3), want)


def _lungs_loaded(support: dict) -> MechanicsProblem:
    """:func:`_lungs` with gravity and a non-zero prescribed displacement of the anchored
    tops (0.05 mm along z): every term of the right-hand side and of the reactions."""
    p = _lungs(support)
    top = np.zeros(tuple(n + 1 for n in p.mask.shape), bool)
    for a in range(8):
        k, j, i = (a >> 2) & 1, (a >> 1) & 1, a & 1
        top[k:k + p.mask.shape[0], j:j + p.mask.shape[1], i:i + p.mask.shape[2]] |= p.anchors
    values = np.zeros(top.shape + (3,))
    values[..., 2] = 0.05
    return dataclasses.replace(p, anchors=None, density=1000.0,
                               gravity=np.array([0.0, 9.81, 0.0]),
                               prescribed=(np.repeat(top[..., None], 3, axis=-1), values))


@pytest.mark.parametrize("support", SUPPORTS)
def test_compact_system_gives_the_direct_box_solution(support):
    """``MechanicsProblem.solve`` discretises lung-like masks compactly by default; its
    solution (nodal and voxel displacements, reactions, totals) is the box system's direct
    solution, with gravity, pressure, springs and prescribed non-zero displacements."""
    p = _lungs_loaded(support)
    assert p.auto_storage() == "compact" and p.auto_storage("direct") == "box"
    ref = p.solve(method="direct", rtol=1e-12)
    sol = p.solve(rtol=1e-11)
    assert ref.system.storage == "box" and sol.system.storage == "compact"
    assert sol.system.rhs.shape == sol.system.operator.shape == (sol.system.operator.nodes.size,
                                                                  3)
    scale = np.abs(ref.nodal_displacement).max()
    assert scale > 0.04  # the prescribed 0.05 mm and the loads move it
    assert np.abs(sol.nodal_displacement - ref.nodal_displacement).max() <= 1e-8 * scale
    assert np.abs(sol.displacement - ref.displacement).max() <= 1e-8 * scale
    rs = np.abs(ref.reactions).max()
    assert rs > 0 and np.abs(sol.reactions - ref.reactions).max() <= 1e-7 * rs
    assert np.allclose(sol.applied_load_total, ref.applied_load_total, rtol=1e-12, atol=0)
    assert np.allclose(sol.reaction_total, ref.reaction_total, rtol=1e-7,
                       atol=1e-7 * np.abs(ref.reaction_total).max())
    box = p.solve(storage="box", rtol=1e-11)  # the box route of the same solver
    assert box.info.iterations == sol.info.iterations
    assert np.abs(box.nodal_displacement - sol.nodal_displacement).max() <= 1e-10 * scale


def test_compact_system_load_with_E_x0_and_patterns_match_the_box_system(rng):
    """What a compact system offers besides solve(): the load vector, another E (with the
    prescribed-displacement term of the right-hand side refreshed), a warm start from a
    solution, another load pattern on its operator, and the box form."""
    p = _lungs_loaded({"support_stiffness": 0.5, "support_mode": "normal"})
    sb = p.discretise()
    sc = p.discretise(storage="compact")
    oc = sc.operator
    assert sc.storage == "compact" and p.discretise(storage="auto").storage == "compact"
    assert np.array_equal(oc.expand(sc.rhs), sb.rhs)
    assert np.array_equal(oc.expand(sc.load), sb.load)
    assert np.array_equal(oc.expand(sc.prescribed), sb.prescribed)
    assert np.array_equal(sc.constrained_load, sb.constrained_load)
    assert np.array_equal(oc.expand(sc.constrained), sb.constrained)
    E2 = p.E * rng.uniform(0.7, 1.3, p.E.shape)
    b2, c2 = sb.with_E(E2), sc.with_E(E2)
    assert c2.storage == "compact"
    assert np.allclose(oc.expand(c2.rhs), b2.rhs, rtol=0, atol=1e-12 * np.abs(b2.rhs).max())
    ref = b2.solve(method="direct", rtol=1e-12)
    sol = c2.solve(rtol=1e-10)
    scale = np.abs(ref.nodal_displacement).max()
    assert np.abs(sol.nodal_displacement - ref.nodal_displacement).max() <= 1e-7 * scale
    warm = c2.solve(rtol=1e-10, x0=sol)
    assert warm.info.iterations <= 1 < sol.info.iterations
    assert np.array_equal(c2.x0_from(sol), oc.compress(b2.x0_from(sol)))
    grav = dataclasses.replace(p, prescribed=None, anchors=_lungs({}).anchors,
                               pleural_pressure=0.0)
    with pytest.raises(InputError, match="another operator"):
        grav.discretise(operator_of=sc)
    pb = dataclasses.replace(p, pleural_pressure=-300.0)  # same operator, other loads
    pat_c = pb.discretise(operator_of=sc)
    pat_b = pb.discretise(operator_of=sb)
    assert pat_c.storage == "compact" and pat_c.operator is oc
    assert np.array_equal(oc.expand(pat_c.rhs), pat_b.rhs)
    assert pb.discretise(operator_of=sb, storage="compact").storage == "compact"
    assert sc.box().storage == "box" and np.array_equal(sc.box().rhs, sb.rhs)


def test_auto_storage_follows_the_mask_method_and_options():
    """Box for a full block, for methods other than GMG and when the options ask for a
    box V-cycle; compact for a lung-like mask; a bad storage is a named error."""
    p = _lungs({})
    assert p.auto_storage() == "compact"
    for opts in ({"storage": "box"}, {"coarsening": "box"}, {"coarse": "rediscretise"}):
        assert p.auto_storage("gmg", opts) == "box"
    assert p.auto_storage("amg") == "box"
    full = np.ones((4, 5, 6), bool)
    block = MechanicsProblem(box_grid(full.shape, (1.0, 1.0, 1.0)), full, 1000.0,
                             anchors=full & (np.arange(4) == 0)[:, None, None],
                             pleural_pressure=-10.0)
    assert block.auto_storage() == "box" and block.solve().system.storage == "box"
    with pytest.raises(InputError, match="storage must be"):
        p.discretise(storage="sparse")
    with pytest.raises(InputError, match="storage must be"):
        p.solve(storage="sparse")
