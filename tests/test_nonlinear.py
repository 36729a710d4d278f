"""Total-Lagrangian St Venant–Kirchhoff: kernels against their twins, Newton against closed
forms.

Problems (each test states its exact answer):

* kernels: the numba force / tangent / energy equal the NumPy twins; the tangent is the
  derivative of the force and the force the gradient of the energy (finite differences);
  at u = 0 the tangent is the linear hex8 stiffness (SRI and full);
* homogeneous uniaxial stretch of a box (rollers on x = 0, y = 0, z = 0, the +x face
  displaced, lateral faces free): ``λ₂ = √(1 − 2ν E₁₁)``, reaction ``λ₁ E E₁₁ A₀``;
* the small-load limit equals the linear solve;
* Newton converges quadratically, ν = 0.49 converges, a failing step is cut back, and a
  dead compressive load beyond SVK's limit point ``E/(3√3)`` stops with the named error
  carrying the last converged state.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels import svk as K
from voxlung.mechanics import Dirichlet, ElasticityOperator, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.nonlinear import (
    SVKOperator,
    integration_rule,
    svk_uniaxial,
)
from voxlung.mechanics.nonlinear import solve_nonlinear as _solve_nonlinear

# this file verifies St Venant–Kirchhoff (its closed forms and its limit point); the
# neo-Hookean default has its own tests (tests/test_neohookean.py)
solve_nonlinear = functools.partial(_solve_nonlinear, law="svk")

SPACING = (1.0, 1.2, 0.8)


def _random_state(seed=0, shape=(3, 4, 5)):
    rng = np.random.default_rng(seed)
    E = rng.uniform(0.5, 2.0, shape)
    E[0, 0, 0] = 0.0  # an inactive voxel
    nodes = tuple(n + 1 for n in shape) + (3,)
    return E, 0.1 * rng.normal(size=nodes), rng.normal(size=nodes)


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_kernels_agree_with_numpy_twins(integration):
    E, u, du = _random_state()
    G, wmu, wlam = integration_rule(SPACING, integration)
    args = (E, 0.7, 0.4, G, wmu, wlam)
    f = K.svk_force(u, *args, np.empty_like(u))
    f_ref = K.svk_force_ref(u, *args)
    assert np.abs(f - f_ref).max() <= 1e-13 * np.abs(f_ref).max()
    t = K.svk_tangent(u, du, *args, np.empty_like(u))
    t_ref = K.svk_tangent_ref(u, du, *args)
    assert np.abs(t - t_ref).max() <= 1e-13 * np.abs(t_ref).max()
    assert K.svk_energy(u, *args) == pytest.approx(K.svk_energy_ref(u, *args), rel=1e-13)


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_sensitivity_kernel_agrees_with_twin_and_is_the_modulus_derivative(integration):
    E, u, lam = _random_state(3)
    G, wmu, wlam = integration_rule(SPACING, integration)
    rest = (0.7, 0.4, G, wmu, wlam)
    g = K.svk_sensitivity(lam, u, E, *rest, np.empty(E.shape))
    g_ref = K.svk_sensitivity_ref(lam, u, E, *rest)
    assert np.abs(g - g_ref).max() <= 1e-13 * np.abs(g_ref).max()
    assert g[0, 0, 0] == 0.0  # the inactive voxel
    # the force is linear in E: Σ_e δE_e g_e = λ · f_int(u; δE) for any δE on the active voxels
    dE = np.where(E > 0, np.random.default_rng(4).normal(size=E.shape), 0.0)
    assert float(np.sum(dE * g)) == pytest.approx(
        float(np.vdot(lam, K.svk_force_ref(u, dE, *rest))), rel=1e-12)


def test_tangent_is_the_derivative_of_the_force_and_force_the_gradient_of_energy():
    E, u, du = _random_state(1)
    G, wmu, wlam = integration_rule(SPACING)
    args = (E, 0.7, 0.4, G, wmu, wlam)
    eps = 1e-6
    fd = (K.svk_force_ref(u + eps * du, *args) - K.svk_force_ref(u - eps * du, *args)) / (2 * eps)
    t = K.svk_tangent_ref(u, du, *args)
    assert np.abs(fd - t).max() <= 1e-8 * np.abs(t).max()
    dW = (K.svk_energy_ref(u + eps * du, *args) - K.svk_energy_ref(u - eps * du, *args)) / (2 * eps)
    assert dW == pytest.approx(float(np.vdot(K.svk_force_ref(u, *args), du)), rel=1e-8)
    # the tangent is symmetric (it is the Hessian of the energy)
    v = np.random.default_rng(2).normal(size=u.shape)
    assert np.vdot(v, t) == pytest.approx(np.vdot(du, K.svk_tangent_ref(u, v, *args)), rel=1e-12)


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_tangent_at_rest_is_the_linear_stiffness(integration):
    E, _, du = _random_state(3)
    lin = ElasticityOperator(E, SPACING, 0.45, integration=integration)
    svk = SVKOperator(lin)
    ref = lin.apply(du, constrained=False)
    out = svk.tangent(np.zeros_like(du), du)
    assert np.abs(out - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.abs(svk.force(du * 1e-7) - lin.apply(du * 1e-7, constrained=False)).max() \
        <= 1e-6 * np.abs(ref).max() * 1e-7


def _uniaxial(stretch, nu, shape=(3, 3, 4), E=1000.0):
    L = shape[2] * SPACING[0]
    return MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z"),
                                         Dirichlet("+x", "x", (stretch - 1.0) * L)))


def _check_uniaxial(sol, stretch, nu, E=1000.0, shape=(3, 3, 4)):
    lat, P11 = svk_uniaxial(stretch, E, nu)
    u = sol.nodal_displacement  # (z, y, x, LPS) mm; world = lattice here
    hy, hz = SPACING[1], SPACING[2]
    Ly, Lz = shape[1] * hy, shape[0] * hz
    assert np.abs(1.0 + u[:, -1, :, 1] / Ly - lat).max() <= 1e-8
    assert np.abs(1.0 + u[-1, :, :, 2] / Lz - lat).max() <= 1e-8
    Fx = sol.reactions[:, :, -1, 0].sum()  # N on the +x face
    A0 = Ly * Lz * 1e-6  # m²
    assert Fx == pytest.approx(P11 * A0, rel=1e-8)


@pytest.mark.parametrize("stretch", [1.5, 0.7])
def test_uniaxial_large_stretch_matches_closed_form(stretch):
    sol = solve_nonlinear(_uniaxial(stretch, 0.3))
    assert sol.load_factor == 1.0
    _check_uniaxial(sol, stretch, 0.3)
    # far from the linear answer: the check has teeth
    lat_lin = 1.0 - 0.3 * (stretch - 1.0)
    assert abs(svk_uniaxial(stretch, 1000.0, 0.3)[0] - lat_lin) > 0.01


def test_nearly_incompressible_converges():
    """ν = 0.49: the SRI element does not lock; Newton converges in a bounded number of
    iterations and matches the closed form (stretch 1.2: the lateral stretch 0.887)."""
    sol = solve_nonlinear(_uniaxial(1.2, 0.49))
    _check_uniaxial(sol, 1.2, 0.49)
    assert sol.newton_iterations <= 12
    # a heterogeneous block under pressure at ν = 0.49 converges too
    shape = (4, 4, 4)
    E = np.random.default_rng(0).uniform(500.0, 2000.0, shape)
    prob = MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), E, nu=0.49,
                            fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(100.0, on="+z"))
    sol = solve_nonlinear(prob)
    assert sol.load_factor == 1.0 and np.all(np.isfinite(sol.displacement))


def _lung_like(scale, nu=0.3):
    shape = (5, 4, 4)
    E = np.random.default_rng(4).uniform(500.0, 3000.0, shape)
    return MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(100.0 * scale, on="+z"),
                            density=300.0, gravity=(0.0, 9.81 * scale, 0.0),
                            support_stiffness=5.0)


def test_small_load_limit_equals_linear_solve():
    prob = _lung_like(1e-6)  # strains ~1e-7: the nonlinear terms are ~1e-7 relative
    lin = prob.solve(rtol=1e-12)
    nl = solve_nonlinear(prob, rtol=1e-12)
    ref = np.abs(lin.nodal_displacement).max()
    assert np.abs(nl.nodal_displacement - lin.nodal_displacement).max() <= 1e-6 * ref
    assert np.abs(nl.reactions - lin.reactions).max() <= 1e-6 * np.abs(lin.reactions).max()
    # and at a finite load the two differ (by about the strain)
    big = _lung_like(1.0)
    d = solve_nonlinear(big).nodal_displacement - big.solve(rtol=1e-10).nodal_displacement
    assert np.abs(d).max() > 1e-3 * np.abs(big.solve().nodal_displacement).max()


@pytest.mark.parametrize("forcing", ["residual", "ew"])
def test_newton_converges_quadratically(forcing):
    sol = solve_nonlinear(_lung_like(1.0), load_steps=1, rtol=1e-11, forcing=forcing)
    r = np.array(sol.steps[0].residuals)
    assert r[-1] <= 1e-11 and len(r) >= 4
    # asymptotic phase: each residual below 1e-2 is followed by about its square (with
    # Eisenstat–Walker but for the last iteration: its inner tolerance is floored at a
    # tenth of Newton's target, which it then meets without squaring)
    floor = 1e-11 if forcing == "ew" else 1e-14
    pairs = [(a, b) for a, b in zip(r[:-1], r[1:], strict=True) if a < 1e-2 and b > floor]
    assert pairs, r
    for a, b in pairs:
        assert math.log(b) / math.log(a) > 1.7, r
    assert all(a == 1.0 for a in sol.steps[0].line_search)


@pytest.mark.parametrize(("forcing", "max_newton"), [("residual", 3), ("ew", 4)])
def test_failing_step_is_cut_back(forcing, max_newton):
    """max_newton = 3 (4 with Eisenstat–Walker, whose first iteration of a step solves the
    tangent only to 0.1: a prescribed stretch takes one more iteration even for a small
    step) cannot carry a 50 % stretch in one step: the first attempt fails and is halved;
    the run still reaches the full load and the closed form."""
    sol = solve_nonlinear(_uniaxial(1.5, 0.3), max_newton=max_newton, forcing=forcing)
    assert not sol.attempts[0].converged and "max_newton" in sol.attempts[0].reason
    assert sol.cut_backs >= 1
    assert sol.steps[0].increment < 1.0
    assert sol.load_factor == 1.0 and len(sol.steps) >= 2
    _check_uniaxial(sol, 1.5, 0.3)


def test_load_beyond_the_limit_point_stops_with_the_last_converged_state():
    """A dead compressive traction 0.25 E on a uniaxial bar exceeds SVK's largest compressive
    nominal stress E/(3√3) ≈ 0.192 E: no equilibrium exists beyond t* = 0.192/0.25."""
    E, p = 1000.0, 250.0
    shape = (3, 3, 4)
    prob = MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), E, nu=0.3,
                            fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z")),
                            pressure=Pressure(p, on="+x"))
    with pytest.raises(NonlinearConvergenceError) as exc:
        solve_nonlinear(prob, min_step=1e-3)
    err = exc.value
    t_star = E / (3.0 * math.sqrt(3.0)) / p
    last = err.last_converged
    assert 0.5 * t_star < err.load_factor <= t_star
    assert last.load_factor == err.load_factor and any(not a.converged for a in err.attempts)
    # the saved state is a converged equilibrium: its stretch carries the traction t·p
    stretch = 1.0 + last.nodal_displacement[0, 0, -1, 0] / (shape[2] * SPACING[0])
    assert svk_uniaxial(stretch, E, 0.3)[1] == pytest.approx(-err.load_factor * p, rel=1e-8)


@pytest.mark.parametrize("kw", [{"load_steps": 0}, {"load_steps": "many"}, {"max_newton": 0},
                                {"rtol": 2.0}, {"min_step": 0.0}, {"engine": "cuda"}])
def test_bad_options_are_input_errors(kw):
    with pytest.raises(InputError):
        solve_nonlinear(_uniaxial(1.1, 0.3), **kw)


def test_numpy_engine_gives_the_same_answer():
    a = solve_nonlinear(_uniaxial(1.3, 0.3, shape=(2, 2, 3)), engine="numpy")
    b = solve_nonlinear(_uniaxial(1.3, 0.3, shape=(2, 2, 3)))
    assert np.abs(a.nodal_displacement - b.nodal_displacement).max() <= 1e-10


def _hydrostatic(p):
    shape = (3, 3, 3)
    from voxlung.mechanics.loads import FaceSet

    return MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), 1000.0, nu=0.3,
                            fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z")),
                            pressure=Pressure(p, on=FaceSet.exposed()))


def test_follower_pressure_force_and_tangent():
    """At rest the follower load is the dead load; its tangent is its derivative."""
    from voxlung.mechanics.nonlinear import FollowerPressure

    s = _hydrostatic(100.0).discretise()
    fol = FollowerPressure(s)
    f0 = fol.force(np.zeros(s.operator.shape))
    assert np.abs(f0 * s.operator.active_dofs - s.load).max() <= 1e-14 * np.abs(s.load).max()
    rng = np.random.default_rng(0)
    u, du = 0.1 * rng.normal(size=f0.shape), rng.normal(size=f0.shape)
    eps = 1e-6
    fd = (fol.force(u + eps * du) - fol.force(u - eps * du)) / (2 * eps)
    t = fol.tangent(u, du)
    assert np.abs(fd - t).max() <= 1e-8 * np.abs(t).max()


@pytest.mark.parametrize("p", [100.0, -100.0])
def test_hydrostatic_pressure_dead_and_follower_match_closed_forms(p):
    """A box (symmetry rollers on three sides) under a uniform pressure p on its outer faces
    stretches uniformly, F = λI, S = 3K E: a dead load gives P = λ S = −p, i.e.
    ``(3K/2) λ (λ² − 1) = −p``; a follower load gives σ = S/λ = −p, i.e.
    ``(3K/2)(λ² − 1)/λ = −p`` (K = E/(3(1 − 2ν)))."""
    K = 1000.0 / (3 * (1 - 2 * 0.3))
    L = 3 * SPACING[0]
    for mode, law in (("dead", lambda lam: 1.5 * K * lam * (lam ** 2 - 1)),
                      ("follower", lambda lam: 1.5 * K * (lam ** 2 - 1) / lam)):
        sol = solve_nonlinear(_hydrostatic(p), pressure=mode, rtol=1e-11)
        u = sol.nodal_displacement
        lam = 1.0 + u[0, 0, -1, 0] / L
        assert law(lam) == pytest.approx(-p, rel=1e-9)
        assert 1.0 + u[0, -1, 0, 1] / (3 * SPACING[1]) == pytest.approx(lam, rel=1e-12)
        assert 1.0 + u[-1, 0, 0, 2] / (3 * SPACING[2]) == pytest.approx(lam, rel=1e-12)
    with pytest.raises(InputError, match="pressure"):
        solve_nonlinear(_hydrostatic(p), pressure="moving")


def test_enclosed_volume_of_a_homogeneous_stretch_is_exact():
    """u = (λ − 1) X on a box: the volume enclosed by the deformed pleura is λ³ V₀ exactly;
    for a small u, ΔV is the linear functional −f₁·u of the unit pressure's load."""
    from voxlung.mechanics.nonlinear import FollowerPressure

    shape = (3, 4, 5)
    prob = MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), 1000.0, nu=0.3,
                            fixed_nodes=(Dirichlet.clamp("-z"),), pleural_pressure=1.0)
    s = prob.discretise()
    fol, op = FollowerPressure(s), s.operator
    k, j, i = np.meshgrid(*[np.arange(n) for n in op.node_shape], indexing="ij")
    X = np.stack([i * SPACING[0], j * SPACING[1], k * SPACING[2]], axis=-1)
    V0 = fol.volume(np.zeros(op.shape))
    assert V0 == pytest.approx(np.prod(shape) * np.prod(SPACING), rel=1e-14)
    assert fol.volume(0.2 * X) - V0 == pytest.approx((1.2 ** 3 - 1) * V0, rel=1e-13)
    w = 1e-5 * np.random.default_rng(0).normal(size=op.shape)
    f1 = fol.force(np.zeros(op.shape)) / s.units.stress(1.0)  # per unit pressure, mm²
    assert fol.volume(w) - V0 == pytest.approx(-np.vdot(f1, w), rel=1e-4)
