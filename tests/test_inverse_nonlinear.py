"""The inverse Young's modulus with a large-deformation forward model (St Venant–Kirchhoff).

Cases from :func:`voxlung.cases.inverse.make_inverse_case` with ``kinematics="nonlinear"``: two
ellipsoid lungs whose data are a *nonlinear* forward solve (follower pleural pressure, ~9 mm
peak, 1.2–1.7 mm away from the linear answer) on a 2× finer lattice, block-averaged onto the
inverse's 5-mm voxels — no inverse crime. The nonlinear objective's gradient passes the adjoint
dot-product and Taylor tests; the nonlinear inverse recovers E within 10 % where the linear
inverse on the same data, blind to the large-deformation effect, is off by more.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.cases.inverse import make_inverse_case
from voxlung.errors import InputError
from voxlung.inverse import (
    NonlinearModulusObjective,
    estimate_modulus,
    make_objective,
)

SMALL = (12, 10, 14)  # 5 mm voxels: 536 lung voxels, data from a 24 × 20 × 28 lattice


@pytest.fixture(scope="module")
def case():
    return make_inverse_case("gradient-nodule", shape=SMALL, kinematics="nonlinear")


@pytest.fixture(scope="module")
def objective(case):
    return NonlinearModulusObjective(case.problem, case.u_target, case.weight, rtol=1e-12,
                                     law="svk")  # the law that made the case


def test_case_data_are_nonlinear(case):
    """The data differ from the linear solve of the same load by more than a voxel's worth of
    the estimate's sensitivity (≥ 0.5 mm; measured 1.2 mm at a 9 mm peak)."""
    assert case.info["kinematics"] == "nonlinear"
    assert case.info["nonlinear_minus_linear_max_mm"] >= 0.5
    assert 5.0 <= case.info["peak_mm"] <= 15.0


def test_adjoint_dot_product(objective, rng):
    """``⟨F δθ, y⟩ = ⟨δθ, Fᵀ y⟩`` with ``F = ∂u/∂θ`` through the SVK tangent (to rtol 1e-12):
    relative mismatch ≤ 1e-8 (measured 4e-12)."""
    theta = objective.theta_of(objective.problem.E) + 0.2 * rng.standard_normal(objective.n)
    dtheta = rng.standard_normal(objective.n)
    y = rng.standard_normal((objective.n, 3))
    lhs = float(np.sum(objective.linearised(theta, dtheta) * y))
    rhs = float(np.dot(dtheta, objective.adjoint(theta, y)))
    assert abs(lhs - rhs) <= 1e-8 * max(abs(lhs), abs(rhs))


def test_taylor_misfit(objective, rng):
    """Taylor test of the nonlinear misfit: remainders of slope 1 and 2 in h (h = 2⁻³…2⁻⁸,
    δθ of 0.1 per voxel)."""
    theta = objective.theta_of(objective.problem.E) + 0.2 * rng.standard_normal(objective.n)
    dtheta = 0.1 * rng.standard_normal(objective.n)
    J0, g, _ = objective.misfit(theta)
    hs = 2.0 ** -np.arange(3, 9)
    fs = np.array([objective.misfit(theta + h * dtheta)[0] for h in hs])
    s1 = np.polyfit(np.log(hs), np.log(np.abs(fs - J0)), 1)[0]
    s2 = np.polyfit(np.log(hs), np.log(np.abs(fs - J0 - hs * float(g @ dtheta))), 1)[0]
    assert 0.9 <= s1 <= 1.1
    assert 1.9 <= s2 <= 2.1


def test_nonlinear_inverse_recovers_what_the_linear_one_misses(case):
    """Noise-free nonlinear data: the nonlinear inverse's median relative error ≤ 10 %
    (measured 7.2 %), the linear inverse's on the same data ≥ 1.5× that (measured 17.9 %: it
    explains the large-deformation motion with a wrong E); the nonlinear fit reproduces the
    data within 0.5 mm RMS (measured 0.20 mm) and the estimate reports its model."""
    kw = dict(weight=case.weight, regions=case.regions, init=500.0, maxiter=15)
    nl = estimate_modulus(case.problem, case.u_target, kinematics="nonlinear", law="svk", **kw)
    lin = estimate_modulus(case.problem, case.u_target, **kw)
    e_nl = float(np.median(case.relative_error(nl.E)))
    e_lin = float(np.median(case.relative_error(lin.E)))
    assert e_nl <= 0.10
    assert e_lin >= 1.5 * e_nl
    assert nl.misfit_rms_mm <= 0.5
    assert nl.loads["kinematics"] == "nonlinear" and nl.loads["pressure"] == "follower"
    assert nl.solver["newton_iterations"] > 0
    assert np.all(np.isfinite(nl.E[case.mask])) and np.all(nl.E[case.mask] > 0)


def test_bad_kinematics_and_pressure_are_named(case):
    with pytest.raises(InputError, match="kinematics"):
        estimate_modulus(case.problem, case.u_target, kinematics="large")
    with pytest.raises(InputError, match="pressure"):
        estimate_modulus(case.problem, case.u_target, kinematics="nonlinear", pressure="up")
    with pytest.raises(InputError, match="kinematics"):
        make_objective(case.problem, case.u_target, kinematics="svk")
    with pytest.raises(InputError, match="linear"):
        make_inverse_case("phantom", kinematics="nonlinear")


def test_a_load_no_start_can_carry_stops_with_a_named_error(case):
    """A pleural pressure 30× the case's on a 50 Pa start has no St Venant–Kirchhoff
    equilibrium (the limit point): the estimate stops with NonlinearConvergenceError naming
    what to change, instead of returning the start as if it had converged."""
    import dataclasses

    from voxlung.errors import NonlinearConvergenceError

    p = case.problem
    big = dataclasses.replace(p, pleural_pressure=30.0 * float(p.pleural_pressure))
    with pytest.raises(NonlinearConvergenceError, match="bounds_pa|kinematics='linear'"):
        estimate_modulus(big, case.u_target, weight=case.weight, regions=case.regions,
                         init=50.0, maxiter=3, stages=("regions",), kinematics="nonlinear",
                         law="svk")
