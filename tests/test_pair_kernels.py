"""Two right-hand sides at once: the pair kernels agree with their NumPy twins, the pair
V-cycle equals two single V-cycles, block CG equals two single CG solves, and a second load
pattern re-uses the first one's operator."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.kernels import pair as kp
from voxlung.mechanics import MechanicsProblem
from voxlung.mechanics.element import modal_stiffness, reference_stiffness
from voxlung.mechanics.solvers import block_pcg2
from voxlung.pipeline.cycle import ellipsoid_lungs


@pytest.fixture(scope="module")
def lung_problems():
    """Pleural pressure and gravity on two small ellipsoid lungs on normal chest-wall
    springs, anchored at the hilum (a GMG hierarchy of three levels)."""
    m = ellipsoid_lungs(gradient=0.8)
    common = dict(nu=0.35, anchors=m.masks["hilum"], support_stiffness=2.0,
                  support_mode="normal")
    p = MechanicsProblem(m.grid, m.lungs, m.E, pleural_pressure=1.0, **common)
    g = MechanicsProblem(m.grid, m.lungs, m.E, density=m.density, gravity=(0, 9.81, 0),
                         **common)
    return p, g


@pytest.fixture(scope="module")
def lung_systems(lung_problems):
    p, g = lung_problems
    sp_ = p.discretise()
    sg = g.discretise(operator_of=sp_)
    # three levels on this small lung; the pair path needs box storage
    solver = sp_.solver("gmg", {"coarse_nodes": 300, "storage": "box"})
    return sp_, sg, solver


def _close(a, b, tol=1e-12):
    return np.max(np.abs(a - b)) <= tol * max(np.max(np.abs(b)), 1e-300)


def test_hex8_pair_apply_matches_twin(rng):
    shape = (5, 6, 7)
    E = np.exp(rng.uniform(-3, 3, shape))
    E[rng.random(shape) < 0.25] = 0.0
    nshape = tuple(n + 1 for n in shape) + (3,)
    u = rng.standard_normal(nshape + (2,))
    w = (rng.random(nshape) < 0.85).astype(np.uint8)
    K = reference_stiffness((1.0, 1.3, 2.5), 0.35)
    out = np.empty_like(u)
    kp.hex8_apply_w2(u, E, *modal_stiffness(K), w, out)
    assert _close(out, kp.hex8_apply_w2_ref(u, E, K, w))
    A = rng.standard_normal((24, 24))  # not a box element: the generic sparse loop
    kp.hex8_apply_w2(u, E, *modal_stiffness(A @ A.T), w, out)
    assert _close(out, kp.hex8_apply_w2_ref(u, E, A @ A.T, w))


def test_small_pair_kernels_match_twins(rng):
    n = 50
    nodes = rng.choice(n, 20, replace=False).astype(np.int64)
    A = rng.standard_normal((20, 3, 3))
    blocks = A @ A.transpose(0, 2, 1)
    x = rng.standard_normal((n, 3, 2))
    w = (rng.random((n, 3)) < 0.8).astype(np.uint8)
    base = rng.standard_normal((n, 3, 2))
    assert _close(kp.node_blocks_add_w2(x, nodes, blocks, w, base.copy()),
                  kp.node_blocks_add_w2_ref(x, nodes, blocks, w, base.copy()))
    s = rng.random(3 * n)
    xf, bf = x.reshape(-1, 2), base.reshape(-1, 2)
    assert _close(kp.diag_add2(s, xf, bf.copy()), kp.diag_add2_ref(s, xf, bf.copy()))
    # the vector kernels: Chebyshev steps, Gram matrix, block CG updates
    N = 3 * n
    v = [rng.standard_normal((N, 2)) for _ in range(4)]
    dinv = rng.random(N)
    for zero in (True, False):
        a_, b_ = [u.copy() for u in v], [u.copy() for u in v]
        kp.cheb_start2(a_[0], v[1], v[2], a_[3], a_[1], dinv, 0.7, zero)
        kp.cheb_start2_ref(b_[0], v[1], v[2], b_[3], b_[1], dinv, 0.7, zero)
        assert all(_close(p, q) for p, q in zip(a_, b_, strict=True))
    a_, b_ = [u.copy() for u in v], [u.copy() for u in v]
    kp.cheb_step2(*a_, dinv, 0.3, 0.9)
    kp.cheb_step2_ref(*b_, dinv, 0.3, 0.9)
    assert all(_close(p, q) for p, q in zip(a_, b_, strict=True))
    assert _close(kp.gram2(v[0], v[1], np.empty((2, 2))), kp.gram2_ref(v[0], v[1],
                                                                        np.empty((2, 2))))
    alpha = rng.standard_normal((2, 2))
    a_, b_ = [u.copy() for u in v], [u.copy() for u in v]
    rr_a, rr_b = np.empty(2), np.empty(2)
    kp.block_step2(a_[0], a_[1], v[2], v[3], alpha, rr_a)
    kp.block_step2_ref(b_[0], b_[1], v[2], v[3], alpha, rr_b)
    assert _close(a_[0], b_[0]) and _close(a_[1], b_[1]) and _close(rr_a, rr_b)
    p_a, p_b = v[0].copy(), v[0].copy()
    assert _close(kp.block_direction2(p_a, v[1], alpha), kp.block_direction2_ref(p_b, v[1],
                                                                                 alpha))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_bsr_and_transfer_pair_kernels_match_twins_on_a_real_hierarchy(rng, lung_systems,
                                                                       dtype):
    _, _, solver = lung_systems
    mg = solver.preconditioner.mg
    lvl = mg._ops[1]
    x = rng.standard_normal(lvl.shape + (2,))
    out = np.empty_like(x)
    data = lvl.data.astype(dtype)
    kp.bsr_apply2(lvl.indptr, lvl.indices, data, x, out)
    assert _close(out, kp.bsr_apply2_ref(lvl.indptr, lvl.indices, data, x))
    tr = mg.levels[0].transfer
    (p_ptr, p_col), (r_ptr, r_row) = tr._p, tr._r
    nf = tr.wf.shape[0]
    rf = rng.standard_normal((nf, 3, 2))
    out = np.empty(lvl.shape + (2,))
    kp.restrict_rows2(r_ptr, r_row, p_ptr, tr.rowmap, rf, tr.wf, tr.wc, out)
    assert _close(out, kp.restrict_rows2_ref(p_ptr, p_col, tr.rowmap, rf, tr.wf, tr.wc))
    xc = rng.standard_normal(lvl.shape + (2,))
    base = rng.standard_normal((nf, 3, 2))
    got = kp.prolong_add_rows2(p_ptr, p_col, tr.rowmap, xc, tr.wc, tr.wf, base.copy())
    assert _close(got, kp.prolong_add_rows2_ref(p_ptr, p_col, tr.rowmap, xc, tr.wc, tr.wf,
                                                base.copy()))


def test_pair_vcycle_equals_two_single_vcycles(rng, lung_systems):
    sp_, _, solver = lung_systems
    mg = solver.preconditioner.mg
    assert mg.supports_pair and mg.n_levels >= 3
    op = sp_.operator
    r2 = rng.standard_normal(op.shape + (2,)) * op.free[..., None]
    out2 = np.empty_like(r2)
    mg.apply_pair(r2, out2)
    for j in range(2):
        assert _close(out2[..., j], mg(np.ascontiguousarray(r2[..., j])), 1e-12)
    a2 = np.empty_like(r2)
    mg.pair_product(op, r2, a2)
    assert _close(a2[..., 1], op.apply_masked(np.ascontiguousarray(r2[..., 1]),
                                              np.empty(op.shape)))


def test_block_cg_equals_two_single_solves(lung_systems):
    sp_, sg, solver = lung_systems
    rtol = 1e-10
    xs, infos = solver.solve_pair(sp_.rhs, sg.rhs, rtol=rtol)
    for x, b, info in zip(xs, (sp_.rhs, sg.rhs), infos, strict=True):
        x1, single = solver.solve(b, rtol=rtol)
        # both are within rtol of the exact answer: they agree to a small multiple of it
        assert np.abs(x - x1).max() <= 100 * rtol * np.abs(x1).max()
        r = b - sp_.operator.apply_masked(x, np.empty(x.shape))
        assert np.linalg.norm(r) <= rtol * np.linalg.norm(b) * (1 + 1e-6)
        assert info.converged and info.block["columns"] == 2
        assert info.iterations <= single.iterations + 2
    assert infos[0].solve_s > 0 and infos[1].solve_s == 0.0


def test_block_cg_with_proportional_right_hand_sides_finishes_each_column(lung_systems):
    """b₁ = 3 b₀: the block directions are dependent from the first iteration; the block
    loop stops and each column is finished by single CG, to rtol."""
    sp_, _, solver = lung_systems
    xs, infos = solver.solve_pair(sp_.rhs, 3.0 * sp_.rhs, rtol=1e-9)
    assert all(i.converged for i in infos)
    assert np.abs(xs[1] - 3.0 * xs[0]).max() <= 1e-7 * np.abs(xs[1]).max()


def test_block_pcg2_refuses_a_zero_column(lung_systems):
    sp_, _, solver = lung_systems
    mg = solver.preconditioner.mg
    b = np.stack([sp_.rhs, np.zeros_like(sp_.rhs)], axis=-1)
    with pytest.raises(InputError, match="nonzero"):
        block_pcg2(lambda x, o: mg.pair_product(sp_.operator, x, o), b, mg.apply_pair)
    # the solver object takes the single path for a zero right-hand side
    xs, infos = solver.solve_pair(sp_.rhs, np.zeros_like(sp_.rhs), rtol=1e-8)
    assert not np.any(xs[1]) and infos[1].block is None


def test_second_pattern_reuses_the_operator_and_gets_the_same_system(lung_problems,
                                                                     lung_systems):
    _, g = lung_problems
    sp_, sg, _ = lung_systems
    full = g.discretise()
    assert sg.operator is sp_.operator
    assert np.array_equal(sg.rhs, full.rhs)
    assert np.array_equal(sg.constrained_load, full.constrained_load)
    assert np.array_equal(sg.load_total, full.load_total)
    other = MechanicsProblem(g.grid, g.mask, 2.0 * g.E, density=g.density, gravity=g.gravity,
                             nu=g.nu, anchors=g.anchors, support_stiffness=2.0,
                             support_mode="normal")
    assert not other.same_operator(sp_.problem)
    with pytest.raises(InputError, match="another operator"):
        other.discretise(operator_of=sp_)
