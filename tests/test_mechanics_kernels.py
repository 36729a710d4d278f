"""Numba kernels agree with their NumPy twins; the element has the right null space."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.kernels import hex8 as k_hex8
from voxlung.kernels import transfer as k_transfer
from voxlung.mechanics.element import (
    element_B,
    hadamard8,
    hex8_matrices,
    modal_stiffness,
    reference_stiffness,
)
from voxlung.mechanics.operator import ElasticityOperator, rigid_body_modes


def _random_problem(rng, shape=(5, 6, 7), spacing=(1.0, 1.3, 2.5)):
    E = np.exp(rng.uniform(-3, 3, shape))
    E[rng.random(shape) < 0.25] = 0.0
    nshape = tuple(n + 1 for n in shape) + (3,)
    u = rng.standard_normal(nshape)
    free = (rng.random(nshape) < 0.85).astype(np.uint8)
    return E, u, free, spacing


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.45, 0.499])
@pytest.mark.parametrize("integration", ["sri", "full"])
def test_hex8_apply_matches_numpy_twin(rng, nu, integration):
    E, u, free, spacing = _random_problem(rng)
    K = reference_stiffness(spacing, nu, integration=integration)
    rows, cols, vals = modal_stiffness(K)
    out = np.empty_like(u)
    k_hex8.hex8_apply(u, E, rows, cols, vals, out)
    ref = k_hex8.hex8_apply_ref(u, E, K)
    assert np.max(np.abs(out - ref)) <= 1e-12 * np.max(np.abs(ref))
    k_hex8.hex8_apply_w(u, E, rows, cols, vals, free, out)  # the mask fused in
    assert np.max(np.abs(out - ref * free)) <= 1e-12 * np.max(np.abs(ref))
    # the constrained operator W A W through the public operator
    op = ElasticityOperator(E, spacing, nu, fixed=free.astype(bool) == 0,
                            integration=integration)
    w = op.free
    assert np.max(np.abs(op.apply(u) - k_hex8.hex8_apply_ref(u * w, E, K) * w)) <= (
        1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("generic", [False, True])
def test_hex8_apply_sub_matches_numpy_twin(rng, generic):
    """``out = W (out − A u)`` in place, box-unrolled and generic element paths."""
    E, u, free, spacing = _random_problem(rng)
    K = _non_box_matrix(rng) if generic else reference_stiffness(spacing, 0.3)
    rows, cols, vals = modal_stiffness(K)
    r0 = rng.standard_normal(u.shape)
    out = r0.copy()
    k_hex8.hex8_apply_sub_w(u, E, rows, cols, vals, free, out)
    ref = k_hex8.hex8_apply_sub_w_ref(u, E, K, free, r0)
    assert np.max(np.abs(out - ref)) <= 1e-12 * np.max(np.abs(ref))
    assert np.all(out[free == 0] == 0.0)


@pytest.mark.parametrize("springs", ["none", "axis", "normal"])
def test_operator_apply_sub_is_the_masked_residual_update(rng, springs):
    """The box operator's in-place residual update equals ``r − apply_masked(x)`` for a
    residual and a vector in the free subspace, with diagonal or block springs too."""
    E, _, free, spacing = _random_problem(rng)
    nshape = free.shape
    kw = {}
    if springs == "axis":
        kw["springs"] = rng.uniform(0.1, 1.0, nshape)
    elif springs == "normal":
        nodes = np.unique(rng.integers(0, int(np.prod(nshape[:-1])), 40))
        a = rng.standard_normal((nodes.size, 3, 3))
        kw["spring_blocks"] = (nodes, np.einsum("mab,mcb->mac", a, a))
    op = ElasticityOperator(E, spacing, 0.3, fixed=free == 0, **kw)
    x = rng.standard_normal(nshape) * op.free
    r = rng.standard_normal(nshape) * op.free
    want = r - op.apply_masked(x, np.empty(nshape))
    got = op.apply_sub(x, r.copy())
    assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))


def _non_box_matrix(rng):
    """A symmetric 24 × 24 element matrix with modal entries outside the box pattern."""
    A = rng.standard_normal((24, 24))
    return A @ A.T


def test_hex8_apply_generic_path_matches_twin(rng):
    """A matrix that does not fit the box pattern takes the sparse loop, and agrees too."""
    E, u, free, _ = _random_problem(rng)
    K = _non_box_matrix(rng)
    rows, cols, vals = modal_stiffness(K)
    assert not k_hex8._box_dense(rows, cols, vals)[1]
    out = np.empty_like(u)
    ref = k_hex8.hex8_apply_ref(u, E, K)
    k_hex8.hex8_apply(u, E, rows, cols, vals, out)
    assert np.max(np.abs(out - ref)) <= 1e-12 * np.max(np.abs(ref))
    k_hex8.hex8_apply_w(u, E, rows, cols, vals, free, out)
    assert np.max(np.abs(out - ref * free)) <= 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.98, 0.98, 2.0), (3.0, 1.2, 0.7)])
@pytest.mark.parametrize("integration", ["sri", "full"])
def test_box_elements_fit_the_unrolled_pattern(spacing, integration):
    """Every box element's modal matrix lies on ``BOX_GROUPS`` (so it takes the unrolled
    product), and the pattern is no larger than needed: each group holds a nonzero."""
    used = np.zeros((24, 24), dtype=bool)
    for nu in (0.0, 0.3, 0.499):
        rows, cols, vals = modal_stiffness(reference_stiffness(spacing, nu,
                                                               integration=integration))
        assert k_hex8._box_dense(rows, cols, vals)[1]
        used[rows, cols] = True
    assert not np.any(used & ~k_hex8.box_pattern())
    groups = k_hex8.BOX_GROUPS if integration == "full" else [
        g for g in k_hex8.BOX_GROUPS if g not in ((9, 20), (10, 17), (15, 19))]
    for g in groups:
        assert used[np.ix_(g, g)][np.diag_indices(len(g))].all()


def test_hex8_diagonal_matches_numpy_twin(rng):
    E, _, free, spacing = _random_problem(rng)
    K = reference_stiffness(spacing, 0.3)
    out = np.empty(tuple(n + 1 for n in E.shape) + (3,))
    k_hex8.hex8_diagonal(E, free, np.diag(K).copy(), out)
    assert np.max(np.abs(out - k_hex8.hex8_diagonal_ref(E, free, np.diag(K)))) < 1e-12


def test_modal_form_is_exact_and_sparse():
    """K = Tᵀ K_c T / 64 with T = H ⊗ I₃, and K_c keeps ≤ 48 of 576 entries on a box."""
    K = reference_stiffness((0.9, 1.1, 2.5), 0.35)
    rows, cols, vals = modal_stiffness(K)
    T = np.kron(hadamard8(), np.eye(3))
    Kc = np.zeros((24, 24))
    Kc[rows, cols] = vals
    assert np.max(np.abs(T.T @ Kc @ T - K)) < 1e-13 * np.abs(K).max()
    assert len(vals) <= 48
    H = hadamard8()
    assert np.allclose(H @ H.T, 8 * np.eye(8))


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_element_null_space_is_rigid_motion(integration):
    """K_ref is symmetric, PSD, and its null space is exactly the 6 rigid-body modes."""
    K = reference_stiffness((1.0, 1.5, 3.0), 0.3, integration=integration)
    assert np.allclose(K, K.T, atol=1e-14)
    w = np.linalg.eigvalsh(K)
    assert w.min() > -1e-12 * w.max()
    assert np.sum(w < 1e-10 * w.max()) == 6
    B = rigid_body_modes((2, 2, 2), (1.0, 1.5, 3.0))
    assert np.max(np.abs(K @ B)) < 1e-12 * np.abs(K).max()


def test_element_energy_of_uniform_strain():
    """½ uᵀ K u for u = ε·X equals ½ ε:C:ε · V (exact for a constant strain)."""
    h = np.array([1.2, 0.8, 2.0])
    nu, E = 0.3, 2.0
    eps = np.array([[1e-2, 3e-3, 0.0], [3e-3, -2e-3, 1e-3], [0.0, 1e-3, 4e-3]])
    off = np.array([[a & 1, a >> 1 & 1, a >> 2 & 1] for a in range(8)]) * h
    u = (off @ eps.T).ravel()
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    w_exact = 0.5 * (lam * np.trace(eps) ** 2 + 2 * mu * np.sum(eps * eps)) * h.prod()
    for integ in ("sri", "full"):
        K = E * reference_stiffness(h, nu, integration=integ)
        assert abs(0.5 * u @ K @ u - w_exact) < 1e-12 * w_exact
    Kmu, Klam = hex8_matrices(h)
    assert np.allclose(Klam, Klam.T) and np.allclose(Kmu, Kmu.T)
    # B reproduces the strain of a linear field at any point (Voigt, engineering shear)
    voigt = np.array([eps[0, 0], eps[1, 1], eps[2, 2], 2 * eps[1, 2], 2 * eps[0, 2], 2 * eps[0, 1]])
    assert np.allclose(element_B([0.3, -0.7, 0.1], h) @ u, voigt)


def test_assembled_matrix_matches_matrix_free(rng):
    E, _, _, spacing = _random_problem(rng)
    fixed = rng.random(tuple(n + 1 for n in E.shape) + (3,)) < 0.1
    springs = rng.random(fixed.shape)
    op = ElasticityOperator(E, spacing, 0.3, fixed=fixed, springs=springs)
    A, nodes = op.assemble()
    x = rng.standard_normal(op.shape) * op.free
    y = op.apply(x).reshape(-1, 3)[nodes].ravel()
    assert np.max(np.abs(A @ x.reshape(-1, 3)[nodes].ravel() - y)) < 1e-12 * np.abs(y).max()
    assert abs(A - A.T).max() < 1e-12 * abs(A).max()
    d = op.diagonal().reshape(-1, 3)[nodes].ravel()
    w = op.free.reshape(-1, 3)[nodes].ravel()
    assert np.max(np.abs(d - A.diagonal() * w)) < 1e-12 * d.max()


def test_rigid_body_modes_in_null_space():
    """A @ B ≈ 0 for the unconstrained operator on an irregular mask."""
    rng = np.random.default_rng(3)
    E = np.where(rng.random((6, 7, 5)) < 0.7, 1.0 + rng.random((6, 7, 5)), 0.0)
    op = ElasticityOperator(E, (1.0, 1.2, 2.5), 0.45)
    B = op.rigid_body_modes()
    scale = np.abs(op.apply(rng.standard_normal(op.shape), constrained=False)).max()
    for m in range(6):
        y = op.apply(B[:, m].reshape(op.shape), constrained=False)
        assert np.abs(y).max() < 1e-12 * scale * np.abs(B).max()


@pytest.mark.parametrize("fine", [(9, 8, 7), (8, 6, 5), (3, 4, 5)])
def test_transfers_match_numpy_twins(rng, fine):
    coarse = k_transfer.coarse_node_shape(fine)
    xc = rng.standard_normal(coarse + (3,))
    wc = (rng.random(coarse + (3,)) < 0.8).astype(np.uint8)
    wf = (rng.random(fine + (3,)) < 0.8).astype(np.uint8)
    out = np.zeros(fine + (3,))
    k_transfer.prolong_add(xc, wc, wf, out)
    assert np.allclose(out, k_transfer.prolong_ref(xc, wc, wf, fine), atol=1e-14)
    rf = rng.standard_normal(fine + (3,))
    rc = np.empty(coarse + (3,))
    k_transfer.restrict(rf, wf, wc, rc)
    assert np.allclose(rc, k_transfer.restrict_ref(rf, wf, wc), atol=1e-13)
    # restriction is the transpose of prolongation
    assert np.isclose(np.vdot(out, rf), np.vdot(xc, rc))


def test_prolongation_reproduces_linear_fields():
    fine = (9, 7, 5)
    coarse = k_transfer.coarse_node_shape(fine)
    K, J, I = np.meshgrid(*(np.arange(n) * 2.0 for n in coarse), indexing="ij")
    xc = np.stack([I + 2 * J, J - K, 3 * K], -1)
    out = np.zeros(fine + (3,))
    ones_c, ones_f = np.ones(coarse + (3,), np.uint8), np.ones(fine + (3,), np.uint8)
    k_transfer.prolong_add(xc, ones_c, ones_f, out)
    k, j, i = np.meshgrid(*(np.arange(n, dtype=float) for n in fine), indexing="ij")
    assert np.allclose(out, np.stack([i + 2 * j, j - k, 3 * k], -1))


def test_fused_vector_kernels_match_numpy_twins(rng):
    from voxlung.kernels import vector as k_vec

    n = 1001
    vecs = [rng.standard_normal(n) for _ in range(6)]
    for zero_guess in (True, False):
        a = [v.copy() for v in vecs]
        b = [v.copy() for v in vecs]
        k_vec.cheb_start(a[0], a[1], a[2], a[3], a[4], a[5], 0.7, zero_guess)
        k_vec.cheb_start_ref(b[0], b[1], b[2], b[3], b[4], b[5], 0.7, zero_guess)
        assert all(np.allclose(u, v, rtol=1e-14, atol=1e-14) for u, v in zip(a, b, strict=True))
    a = [v.copy() for v in vecs]
    b = [v.copy() for v in vecs]
    k_vec.cheb_step(a[0], a[1], a[2], a[3], a[4], 0.3, -1.2)
    k_vec.cheb_step_ref(b[0], b[1], b[2], b[3], b[4], 0.3, -1.2)
    assert all(np.allclose(u, v, rtol=1e-14, atol=1e-14) for u, v in zip(a, b, strict=True))
    a = [v.copy() for v in vecs]
    b = [v.copy() for v in vecs]
    ra = k_vec.cg_step(a[0], a[1], a[2], a[3], 0.37)
    rb = k_vec.cg_step_ref(b[0], b[1], b[2], b[3], 0.37)
    assert np.isclose(ra, rb, rtol=1e-12)
    assert all(np.allclose(u, v, rtol=1e-14, atol=1e-14) for u, v in zip(a, b, strict=True))
    k_vec.cg_direction(a[2], a[4], 0.8)
    k_vec.cg_direction_ref(b[2], b[4], 0.8)
    assert np.allclose(a[2], b[2], rtol=1e-14, atol=1e-14)
    ra = k_vec.jacobi_residual_step(a[0], a[1], a[2], a[3], 0.21)
    rb = k_vec.jacobi_residual_step_ref(b[0], b[1], b[2], b[3], 0.21)
    assert np.isclose(ra, rb, rtol=1e-12)
    assert all(np.allclose(u, v, rtol=1e-14, atol=1e-14) for u, v in zip(a, b, strict=True))
    assert np.isclose(k_vec.dot(a[0], a[1]), k_vec.dot_ref(a[0], a[1]), rtol=1e-12)


@pytest.mark.parametrize("preconditioned", [True, False])
def test_pcg_fused_engine_equals_numpy_engine(preconditioned):
    """CG with the fused numba updates takes the same iterates as the NumPy/BLAS path (to
    rounding): the same iteration count, residual history and solution."""
    from voxlung.cases.lungs import random_modulus_cube
    from voxlung.mechanics.preconditioners import build
    from voxlung.mechanics.solvers import pcg

    op, b, _ = random_modulus_cube(8).system()
    M = build("gmg", op, coarse_nodes=50).apply if preconditioned else None
    maxiter = 500 if preconditioned else 2000
    out = {e: pcg(op.apply_masked, b, M, rtol=1e-9, maxiter=maxiter, engine=e)
           for e in ("numba", "numpy")}
    (xa, ia), (xb, ib) = out["numba"], out["numpy"]
    assert ia.converged and ib.converged
    assert abs(ia.iterations - ib.iterations) <= (0 if preconditioned else 3)
    m = 20  # plain CG on a 1:1000 contrast runs hundreds of steps: rounding grows late
    assert np.allclose(ia.residuals[:m], ib.residuals[:m], rtol=1e-6, atol=0)
    assert np.max(np.abs(xa - xb)) <= 1e-7 * np.max(np.abs(xb))


def test_pcg_unknown_engine_is_a_named_error():
    from voxlung.errors import InputError
    from voxlung.mechanics.solvers import pcg

    with pytest.raises(InputError, match="engine"):
        pcg(lambda v, o: o, np.ones(3), engine="blas")


@pytest.mark.parametrize("coarsening", ["topology", "box"])
def test_fused_smoother_and_thread_fallback_change_nothing(rng, monkeypatch, coarsening):
    """The V-cycle with fused numba updates equals the NumPy path, with or without the
    single-thread fallback for small levels."""
    import voxlung.mechanics.multigrid as mgm
    import voxlung.mechanics.multigrid.smoothers as smm
    import voxlung.threads as opm
    from voxlung.cases.lungs import random_modulus_cube

    op, _, _ = random_modulus_cube(10).system()
    r = rng.standard_normal(op.shape) * op.free
    out = {}
    for fused, thr in ((False, 0), (True, 0), (True, 1 << 30)):
        monkeypatch.setattr(smm, "_FUSED", fused)
        monkeypatch.setattr(opm, "PARALLEL_MIN_DOFS", thr)
        # a fresh hierarchy each time: the NumPy path gives in-place levels a product vector
        mg = mgm.GeometricMultigrid(op, coarsening=coarsening, coarse_nodes=50)
        if fused and coarsening == "box":  # box levels update their residuals in place
            assert all(L.t is None for L in mg.levels)
        out[fused, thr] = mg(r)
    ref = out[False, 0]
    for z in out.values():
        assert np.max(np.abs(z - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_pcg_guarded_warm_start_scales_or_drops_the_guess():
    """``guard_x0`` starts from the energy-optimal multiple γ x0: a guess twice the solution
    starts exact (γ = ½, converged at once), the solution's negative is dropped (γ < 0: the
    same iterations as a cold start), and a guess of the right direction but wrong size
    needs fewer iterations than the unscaled one."""
    from voxlung.cases.lungs import random_modulus_cube
    from voxlung.mechanics.preconditioners import build
    from voxlung.mechanics.solvers import pcg

    op, b, _ = random_modulus_cube(8).system()
    M = build("gmg", op, coarse_nodes=50).apply
    x, cold = pcg(op.apply_masked, b, M, rtol=1e-10)
    _, twice = pcg(op.apply_masked, b, M, x0=2.0 * x, rtol=1e-8, guard_x0=True)
    assert twice.warm_start and twice.warm_start_scale == pytest.approx(0.5, rel=1e-8)
    assert twice.iterations == 0 and twice.residuals[0] <= 1e-8
    _, neg = pcg(op.apply_masked, b, M, x0=-x, rtol=1e-8, guard_x0=True)
    _, cold8 = pcg(op.apply_masked, b, M, rtol=1e-8)
    assert not neg.warm_start and neg.iterations == cold8.iterations
    _, plain = pcg(op.apply_masked, b, M, x0=3.0 * x, rtol=1e-8)  # unguarded: 2x* off
    assert plain.warm_start and plain.iterations >= cold8.iterations - 1


@pytest.mark.parametrize("start", ["cold", "warm", "guarded", "dropped"])
def test_pcg_in_lent_memory_gives_the_same_iterates(start):
    """``overwrite_b`` (the residual in ``b``'s memory) and ``vectors`` (z and p in memory
    the caller lends) change where CG's vectors live, not what they hold: bit-identical
    iterates for cold, warm, guarded and dropped (γ < 0) starts; ``b`` destroyed only when
    asked, the lent vectors written, and a vector that does not fit ignored."""
    from voxlung.cases.lungs import random_modulus_cube
    from voxlung.mechanics.preconditioners import build
    from voxlung.mechanics.solvers import pcg

    op, b, _ = random_modulus_cube(8).system()
    M = build("gmg", op, coarse_nodes=50).apply
    xs, _ = pcg(op.apply_masked, b, M, rtol=1e-4)
    x0 = {"cold": None, "warm": 0.7 * xs, "guarded": 0.7 * xs, "dropped": -xs}[start]
    guard = start in ("guarded", "dropped")
    ref, iref = pcg(op.apply_masked, b.copy(), M, x0=x0, rtol=1e-10, guard_x0=guard)
    bb = b.copy()
    lent = (np.full(op.shape, 7.0), np.full(op.shape, 7.0), np.empty(5))
    x, info = pcg(op.apply_masked, bb, M, x0=x0, rtol=1e-10, guard_x0=guard,
                  overwrite_b=True, vectors=lent)
    assert np.array_equal(x, ref) and info.residuals == iref.residuals
    assert info.warm_start == iref.warm_start
    assert info.warm_start_scale == iref.warm_start_scale
    assert not np.array_equal(bb, b)  # the residual lived there
    assert not np.any(lent[0] == 7.0) and not np.any(lent[1] == 7.0)
    kept = b.copy()
    pcg(op.apply_masked, kept, M, x0=x0, rtol=1e-10, guard_x0=guard)
    assert np.array_equal(kept, b)  # not asked: b untouched
