"""Geometric multigrid: a symmetric positive preconditioner whose convergence factor is
bounded and does not grow with the grid (pyamg-style convergence-factor checks)."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.cases.lungs import random_modulus_cube
from voxlung.mechanics.multigrid import GeometricMultigrid
from voxlung.mechanics.multigrid.smoothers import lambda_max
from voxlung.mechanics.solvers import solve_operator


def test_lanczos_lambda_max_brackets_the_true_value():
    op, _, _ = random_modulus_cube(6).system()
    A, nodes = op.assemble()
    A = A.toarray()
    free = op.free.reshape(-1, 3)[nodes].ravel().astype(bool)
    Af = A[np.ix_(free, free)]
    d = np.diag(Af)
    true = np.linalg.eigvalsh(Af / np.sqrt(np.outer(d, d))).max()
    dinv = np.zeros(op.shape)
    diag = op.diagonal()
    np.divide(1.0, diag, out=dinv, where=diag > 0)
    est = lambda_max(op, dinv)
    assert true <= est <= 1.15 * true


def test_vcycle_is_symmetric_positive_definite(rng):
    op, _, _ = random_modulus_cube(12).system()
    mg = GeometricMultigrid(op, coarse_nodes=100)
    assert mg.n_levels >= 3
    x = rng.standard_normal(op.shape) * op.free
    y = rng.standard_normal(op.shape) * op.free
    Mx, My = mg(x), mg(y)
    assert abs(np.vdot(Mx, y) - np.vdot(x, My)) < 1e-10 * abs(np.vdot(Mx, y))
    assert np.vdot(Mx, x) > 0 and np.vdot(My, y) > 0


@pytest.mark.parametrize("coarse", ["rediscretise", "galerkin"])
def test_convergence_factor_bounded_and_grid_independent(coarse):
    """Random log-uniform E (contrast 400, uncorrelated voxel to voxel): the mean CG residual
    reduction per iteration stays below 0.45 and the iteration count grows by at most 30 %
    from 12³ to 32³."""
    its, factors = [], []
    for n in (12, 20, 32):
        op, b, _ = random_modulus_cube(n).system()
        _, info = solve_operator(op, b, method="gmg", rtol=1e-8,
                                 mg_options={"coarse": coarse, "coarse_nodes": 300})
        its.append(info.iterations)
        factors.append(info.convergence_factor)
    assert max(factors) < 0.45, factors
    assert its[-1] <= 1.3 * its[0] + 1, its


@pytest.mark.parametrize("opts", [{"coarsening": "topology", "coarse": "galerkin"},
                                  {"coarsening": "topology", "coarse": "rediscretise"},
                                  {"coarsening": "box", "coarse": "rediscretise"},
                                  {"coarsening": "box", "coarse": "galerkin"}])
def test_update_equals_a_fresh_build(rng, opts):
    """``update(op with E')`` gives the preconditioner a fresh build on E' gives."""
    op, _, _ = random_modulus_cube(10).system()
    E2 = op.E * rng.uniform(0.7, 1.3, op.E.shape)
    mg = GeometricMultigrid(op, coarse_nodes=40, **opts)
    assert mg.n_levels >= 3
    op2 = op.with_E(E2)
    fresh = GeometricMultigrid(op2, coarse_nodes=40, **opts)
    assert mg.update(op2) is mg
    for _ in range(2):
        r = rng.standard_normal(op.shape) * op.free
        a, b = mg(r), fresh(r)
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b))


def test_update_refuses_another_shape_or_non_finite_moduli(rng):
    from voxlung.errors import InputError

    op, _, _ = random_modulus_cube(6).system()
    mg = GeometricMultigrid(op, coarse_nodes=40)
    other, _, _ = random_modulus_cube(7).system()
    with pytest.raises(InputError, match="shape"):
        mg.update(other)
    E = op.E.copy()
    E[2, 2, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        mg.update(op.with_E(E))
    E = op.E.copy()
    E[1, 1, 1] = 0.0
    with pytest.raises(InputError, match="active voxels"):
        mg.update(op.with_E(E))


def test_auto_coarsening_builds_the_box_hierarchy_only_for_a_mask_that_fills_its_lattice():
    """``coarsening="auto"`` (the default): a cube specimen gets the plain lattice hierarchy
    (nothing to keep apart, no cut cell), a mask with a hole or a gap the topology one;
    an explicit ``coarse`` or compact storage keeps topology. Both solve the cube alike."""
    op, b, _ = random_modulus_cube(12).system()
    assert GeometricMultigrid(op).coarsening == "box"
    assert GeometricMultigrid(op).coarsening_requested == "auto"
    assert GeometricMultigrid(op, coarse="galerkin").coarsening == "topology"
    assert GeometricMultigrid(op, storage="compact").coarsening == "topology"
    holed = op.with_E(np.where(np.arange(op.E.size).reshape(op.E.shape) == 100, 0.0, op.E))
    assert GeometricMultigrid(holed).coarsening == "topology"
    with pytest.raises(ValueError, match="coarsening"):
        GeometricMultigrid(op, coarsening="lattice")
    x_auto, i_auto = solve_operator(op, b, method="gmg", rtol=1e-10)
    x_top, i_top = solve_operator(op, b, method="gmg", rtol=1e-10,
                                  mg_options={"coarsening": "topology"})
    assert i_auto.converged and i_top.converged
    assert np.linalg.norm(x_auto - x_top) <= 1e-8 * np.linalg.norm(x_top)
    assert i_auto.iterations <= i_top.iterations + 2
