"""The inverse Young's modulus: adjoint gradient, recovery without inverse crime, bad input.

Cases come from :func:`voxlung.inverse.make_inverse_case`: two ellipsoid lungs whose data are a
forward solve on a 2× finer lattice (other boundary, other E sampling) block-averaged onto the
inverse's voxels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.inverse import (
    ModulusObjective,
    NoLoadError,
    estimate_modulus,
    h1_regulariser,
    make_inverse_case,
    tv_regulariser,
)

SMALL = (12, 10, 14)  # 5 mm voxels: 536 lung voxels, a 2× finer data lattice


@pytest.fixture(scope="module")
def small_case():
    return make_inverse_case("gradient-nodule", shape=SMALL)


@pytest.fixture(scope="module")
def objective(small_case):
    return ModulusObjective(small_case.problem, small_case.u_target, small_case.weight,
                            rtol=1e-12)


# ----------------------------------------------------------------------------- gradient
def test_adjoint_dot_product(objective, rng):
    """``⟨F δθ, y⟩ = ⟨δθ, Fᵀ y⟩`` for the linearised forward map ``F = ∂u/∂θ`` (one solve
    each side, to rtol 1e-12): relative mismatch ≤ 1e-8."""
    theta = objective.theta_of(objective.problem.E) + 0.3 * rng.standard_normal(objective.n)
    dtheta = rng.standard_normal(objective.n)
    y = rng.standard_normal((objective.n, 3))
    lhs = float(np.sum(objective.linearised(theta, dtheta) * y))
    rhs = float(np.dot(dtheta, objective.adjoint(theta, y)))
    assert abs(lhs - rhs) <= 1e-8 * max(abs(lhs), abs(rhs))


def _slopes(f0, fs, gd, hs):
    r1 = np.abs(np.array(fs) - f0)
    r2 = np.abs(np.array(fs) - f0 - hs * gd)
    s1 = np.polyfit(np.log(hs), np.log(r1), 1)[0]
    s2 = np.polyfit(np.log(hs), np.log(r2), 1)[0]
    return s1, s2


def test_taylor_misfit(objective, rng):
    """Taylor test of the misfit ``J(θ)``: the remainder ``|J(θ + h δθ) − J(θ)|`` falls with
    slope 1 in h, ``|J(θ + h δθ) − J(θ) − h ∇J·δθ|`` with slope 2 (fitted over h = 2⁻¹…2⁻⁶,
    δθ of 0.1 per voxel)."""
    theta = objective.theta_of(objective.problem.E) + 0.2 * rng.standard_normal(objective.n)
    dtheta = 0.1 * rng.standard_normal(objective.n)
    J0, g, _ = objective.misfit(theta)
    hs = 2.0 ** -np.arange(1, 7)
    fs = [objective.misfit(theta + h * dtheta)[0] for h in hs]
    s1, s2 = _slopes(J0, fs, float(g @ dtheta), hs)
    assert 0.9 <= s1 <= 1.1
    assert 1.9 <= s2 <= 2.1


@pytest.mark.parametrize("reg", [h1_regulariser, tv_regulariser])
def test_taylor_regularisers(reg, small_case, rng):
    """Both regularisers' gradients pass the Taylor test (slope 2 of the first-order
    remainder) on the case's mask."""
    from voxlung.inverse import _neighbour_pairs

    pairs = _neighbour_pairs(small_case.mask, small_case.problem.grid.spacing)
    theta = rng.standard_normal(int(small_case.mask.sum()))
    d = rng.standard_normal(theta.size)
    R0, g = reg(theta, pairs)
    hs = 2.0 ** -np.arange(5, 11)
    s1, s2 = _slopes(R0, [reg(theta + h * d, pairs)[0] for h in hs], float(g @ d), hs)
    assert 0.9 <= s1 <= 1.1 and 1.9 <= s2 <= 2.1


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_are_named_before_any_solve(small_case):
    """Each unusable input raises an InputError naming it (no solve is made: these return
    at once)."""
    p, u = small_case.problem, small_case.u_target
    with pytest.raises(InputError, match="u_target has shape"):
        estimate_modulus(p, u[..., :2])
    bad = u.copy()
    bad[np.argwhere(p.mask)[0][0], np.argwhere(p.mask)[0][1], np.argwhere(p.mask)[0][2]] = np.nan
    with pytest.raises(InputError, match="NaN"):
        estimate_modulus(p, bad)
    with pytest.raises(InputError, match="weight is zero"):
        estimate_modulus(p, u, weight=np.zeros(p.grid.shape))
    with pytest.raises(InputError, match="weight must be finite"):
        estimate_modulus(p, u, weight=-np.ones(p.grid.shape))
    for init in (0.0, -5.0, np.nan):
        with pytest.raises(InputError, match="init must be"):
            estimate_modulus(p, u, init=init)
    for b in ((0.0, 1e3), (1e3, 10.0), (1.0, np.inf), "x"):
        with pytest.raises(InputError, match="bounds_pa"):
            estimate_modulus(p, u, bounds_pa=b)
    with pytest.raises(InputError, match="stages"):
        estimate_modulus(p, u, stages=("lobes",))
    with pytest.raises(InputError, match="block"):
        estimate_modulus(p, u, block=0)
    with pytest.raises(InputError, match="regularisation"):
        estimate_modulus(p, u, regularisation="l1")
    with pytest.raises(InputError, match="reg_weight"):
        estimate_modulus(p, u, reg_weight=-1.0)


def test_no_load_is_refused_with_the_scale_explanation(small_case):
    """Without a pleural pressure (or any other load) the estimate is refused: the message
    says that displacements fix E only up to a scale."""
    p = dataclasses.replace(small_case.problem, pleural_pressure=0.0)
    with pytest.raises(NoLoadError, match="only up to a scale"):
        estimate_modulus(p, small_case.u_target)
    assert issubclass(NoLoadError, InputError)


def test_estimate_reports_loads_regularisation_stages_and_history(small_case):
    """The estimate carries what it assumed and did: the loads (pleural pressure), the
    regulariser and its rule, the stages run with their parameter counts, one history record
    per iteration, and a JSON-ready summary; E keeps the problem's value outside the mask."""
    import json

    est = estimate_modulus(small_case.problem, small_case.u_target, regions=small_case.regions,
                           maxiter=3)
    assert est.loads["pleural_pressure_pa"] == pytest.approx(-100.0)
    assert est.regularisation["kind"] == "h1" and est.regularisation["weight"] > 0
    assert "MAP" in est.regularisation["rule"]
    assert [p["kind"] for p in est.parameterisation] == ["regions", "blocks", "voxels"]
    n = [p["n"] for p in est.parameterisation]
    assert n[0] == 2 and n[0] < n[1] < n[2] == int(small_case.mask.sum())
    assert 1 <= len(est.history) <= 9
    assert {"stage", "iteration", "objective", "misfit_rms_mm", "regulariser", "grad_norm",
            "n_solves", "time_s"} <= set(est.history[0])
    assert est.n_forward >= 1 and est.n_adjoint >= 1
    json.dumps(est.as_dict())
    out = ~small_case.mask
    assert np.array_equal(est.E[out], small_case.problem.E[out])
    assert np.all(est.E[small_case.mask] > 0)
