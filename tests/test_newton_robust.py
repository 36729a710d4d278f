"""Newton that earns its result (issue 27 item 2): warm starts and predictors, inexact
Newton with Eisenstat–Walker forcing, a capped tangent CG retried or cut (never accepted
silently), and the follower-pressure kernels against their NumPy twins.

Cases: a column of 10×4×4 voxels (5 mm, E 1 kPa, ν 0.3) clamped at −z and pulled by a
dead suction on +z (peak displacement ≈ 5.9 mm over 50 mm: ~12 % strain); the quick
two-ellipsoid toy lungs of the nonlinear benchmark at a linear peak strain of ~25 %.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels import follower as fk
from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.loads import FaceSet
from voxlung.mechanics.nonlinear import (
    FollowerPressure,
    LinearSolveCapWarning,
)
from voxlung.mechanics.nonlinear import solve_nonlinear as _solve
from voxlung.mechanics.nonlinear import solve_nonlinear_sequence as _sequence
from voxlung.mechanics.nonlinear.newton import EW_ETA_MAX, EW_FLOOR, forcing_term

# Newton's options are law-agnostic; these cases and their measured counts are St
# Venant–Kirchhoff's (the neo-Hookean default has tests/test_neohookean.py)
solve_nonlinear = functools.partial(_solve, law="svk")
solve_nonlinear_sequence = functools.partial(_sequence, law="svk")


def _column(p=-150.0, shape=(10, 4, 4)):
    return MechanicsProblem(box_grid(shape, (5.0, 5.0, 5.0)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(p, on="+z"))


def _toy_lungs(p=-294.0):
    """The benchmark's quick toy lungs; −294 Pa gives a linear peak strain of ~25 %."""
    from voxlung.pipeline.cycle import ellipsoid_lungs

    m = ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0), E_Pa=1000.0, gradient=0.5)
    return MechanicsProblem(m.grid, m.lungs, m.E, nu=0.3, anchors=m.anchors(("apex", "hilum")),
                            pleural_pressure=p)


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.fixture(scope="module")
def column_solution():
    return solve_nonlinear(_column(), rtol=1e-10)


# ------------------------------------------------------------------ warm starts
def test_x0_at_the_solution_needs_at_most_one_newton_iteration(column_solution):
    ref = column_solution
    assert ref.newton_iterations >= 3  # the case is nonlinear
    sol = solve_nonlinear(_column(), rtol=1e-10, x0=ref.nodal_displacement)
    assert sol.newton_iterations <= 1 and len(sol.attempts) == 1
    assert sol.attempts[0].predicted and sol.cut_backs == 0
    assert _rel(sol.nodal_displacement, ref.nodal_displacement) < 1e-9


def test_a_bad_x0_falls_back_to_the_load_stepping_from_rest(column_solution):
    """A guess Newton cannot converge from is one failed attempt; the solve then steps from
    the unloaded state and reaches the same equilibrium."""
    ref = column_solution
    sol = solve_nonlinear(_column(), rtol=1e-10, x0=-3.0 * ref.nodal_displacement,
                          max_newton=4)
    assert sol.attempts[0].predicted and not sol.attempts[0].converged
    assert sol.load_factor == 1.0
    assert _rel(sol.nodal_displacement, ref.nodal_displacement) < 1e-8


@pytest.mark.parametrize("prob", [_column, _toy_lungs], ids=["column", "toy-lungs"])
def test_linear_predictor_saves_newton_iterations(prob):
    base = solve_nonlinear(prob(), rtol=1e-10)
    pred = solve_nonlinear(prob(), rtol=1e-10, predictor="linear")
    assert pred.load_factor == 1.0 and len(pred.steps) == 1 and pred.steps[0].predicted
    assert pred.newton_iterations < base.newton_iterations
    assert pred.predictor_cg_iterations > 0
    assert _rel(pred.nodal_displacement, base.nodal_displacement) < 1e-8


def test_predictor_options_are_checked():
    with pytest.raises(InputError, match="predictor"):
        solve_nonlinear(_column(), predictor="quadratic")
    with pytest.raises(InputError, match="x0 or predictor"):
        solve_nonlinear(_column(), predictor="linear", x0=np.zeros((11, 5, 5, 3)))
    with pytest.raises(InputError, match="forcing"):
        solve_nonlinear(_column(), forcing="loose")


def test_secant_predictor_of_a_sequence_reaches_the_same_states_in_fewer_iterations():
    s = _column(p=-1.0).discretise()
    factors = {"p": np.array([40.0, 80.0, 120.0, 160.0])}
    base = solve_nonlinear_sequence({"p": s}, factors, rtol=1e-10)
    sec = solve_nonlinear_sequence({"p": s}, factors, rtol=1e-10, predictor="secant")
    assert _rel(sec.nodal_displacement, base.nodal_displacement) < 1e-8
    # the first combination has no secant; the others start from the extrapolation
    assert not sec.attempts[0][0].predicted
    assert all(per[0].predicted and per[0].converged for per in sec.attempts[1:])
    assert sec.newton_iterations < base.newton_iterations


# ------------------------------------------------------------------ forcing
def test_eisenstat_walker_forcing_term_and_its_safeguards():
    # first iteration of a step: η_max, or ‖R_0‖/‖R_ref‖ where smaller (a small step)
    assert forcing_term("ew", 1.0, 1.0, 1e-10) == EW_ETA_MAX
    assert forcing_term("ew", 1e-3, 1.0, 1e-10) == pytest.approx(1e-3)
    # choice 2: 0.9 (r/r_prev)^2
    assert forcing_term("ew", 1e-2, 1.0, 1e-10, r_prev=1e-1, eta_prev=1e-2) == \
        pytest.approx(0.9e-2)
    # safeguard: η_{k-1} = 0.5 -> γ η² = 0.225 > 0.1 keeps η from dropping (then η_max)
    assert forcing_term("ew", 1e-4, 1.0, 1e-10, r_prev=1.0, eta_prev=0.5) == EW_ETA_MAX
    # floor: no linear residual below a tenth of Newton's target rtol·ref
    eta = forcing_term("ew", 1e-7, 1.0, 1e-8, r_prev=1e-3, eta_prev=1e-2)
    assert eta == pytest.approx(EW_FLOOR * 1e-8 / 1e-7)
    assert forcing_term("residual", 1e-3, 1.0, 1e-10) == pytest.approx(1e-4)


@pytest.mark.parametrize("prob", [_column, _toy_lungs], ids=["column", "toy-lungs"])
def test_eisenstat_walker_reaches_the_same_equilibrium_with_fewer_cg_iterations(prob):
    old = solve_nonlinear(prob(), rtol=1e-10, forcing="residual")
    ew = solve_nonlinear(prob(), rtol=1e-10, forcing="ew")
    assert ew.load_factor == 1.0 and old.load_factor == 1.0
    assert _rel(ew.nodal_displacement, old.nodal_displacement) < 1e-8
    assert ew.steps[-1].residuals[-1] <= 1e-10 and old.steps[-1].residuals[-1] <= 1e-10
    assert ew.cg_iterations < old.cg_iterations


# ------------------------------------------------------------------ capped CG
def test_a_capped_tangent_cg_is_retried_never_accepted(column_solution):
    """cg_maxiter=3 is below what some Newton iterations need: the default retries them with
    a 4× cap, counts it, and no accepted direction is a capped one (the code before this
    accepted it with a warning: cg_capped > 0)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", LinearSolveCapWarning)
        sol = solve_nonlinear(_column(), rtol=1e-10, cg_maxiter=3)
    assert sol.cg_retries >= 1 and sol.summary()["cg_retries"] == sol.cg_retries
    assert sol.cg_capped == 0 and sol.warnings == ()
    assert all(w == "" for s in sol.steps for w in s.cg_stops)
    assert _rel(sol.nodal_displacement, column_solution.nodal_displacement) < 1e-8


def test_a_cg_capped_even_when_retried_cuts_the_step_then_raises_naming_the_cap():
    """cg_maxiter=1 (4 when retried) cannot meet the residual rule's tight tolerance: each
    attempt fails on the cap, the step is cut to min_step, and the error names the cap."""
    with pytest.raises(NonlinearConvergenceError, match=r"cg_maxiter=1 reached and again"
                       ) as exc:
        solve_nonlinear(_column(), rtol=1e-10, cg_maxiter=1, forcing="residual",
                        min_step=1.0 / 16)
    err = exc.value
    capped = [a for a in err.attempts if "cg_cap='retry'" in a.reason]
    assert capped and all(a.cg_retries >= 1 for a in capped)
    assert err.last_converged.cg_capped == 0
    assert err.last_converged.summary()["cg_cap_cuts"] >= 1


def test_a_sequence_retries_capped_cgs_too(column_solution):
    s = _column(p=-1.0).discretise()
    with warnings.catch_warnings():
        warnings.simplefilter("error", LinearSolveCapWarning)
        seq = solve_nonlinear_sequence({"p": s}, {"p": np.array([75.0, 150.0])}, rtol=1e-10,
                                       cg_maxiter=3)
    summary = seq.summary()
    assert summary["cg_retries"] >= 1 and summary["cg_capped"] == 0 and seq.warnings == ()
    assert _rel(seq.nodal_displacement[-1], column_solution.nodal_displacement) < 1e-8


def test_the_warn_route_stays_an_explicit_option():
    with pytest.warns(LinearSolveCapWarning, match="cg_maxiter=1"):
        sol = solve_nonlinear(_column(), rtol=1e-8, cg_maxiter=1, cg_cap="warn",
                              forcing="residual")
    assert sol.cg_capped > 0 and sol.cg_retries == 0


# ------------------------------------------------------------------ follower kernels
def _follower_system():
    shape = (4, 3, 5)
    rng = np.random.default_rng(7)
    prob = MechanicsProblem(box_grid(shape, (5.0, 4.0, 6.0)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                                 Dirichlet.roller("-z")),
                            pressure=Pressure(rng.uniform(50.0, 150.0, shape),
                                              on=FaceSet.exposed()))
    return prob.discretise(), rng


def test_follower_kernels_agree_with_their_numpy_twins():
    s, rng = _follower_system()
    a, b = FollowerPressure(s), FollowerPressure(s, engine="numpy")
    assert a.engine == "numba" and not a.empty
    u = 0.5 * rng.normal(size=s.operator.shape)
    du = rng.normal(size=u.shape)
    fa, fb = a.force(u), b.force(u)
    assert np.abs(fa - fb).max() <= 1e-13 * np.abs(fb).max()
    ta, tb = a.tangent(u, du), b.tangent(u, du)
    assert np.abs(ta - tb).max() <= 1e-13 * np.abs(tb).max()
    # raw kernels on (n, 3) views, out overwritten (not accumulated)
    out = np.full((a.X.shape[0], 3), 7.0)
    fk.follower_force(a.nodes, a.p_side, a.X, u.reshape(-1, 3), a._Ng, a._d1g, a._d2g, out)
    assert np.array_equal(out.reshape(fa.shape), fa)


def test_follower_tangent_is_the_derivative_of_the_force():
    """The face force is quadratic in u (x,₁ × x,₂ of bilinear faces), so the central
    difference is exact up to rounding."""
    s, rng = _follower_system()
    fol = FollowerPressure(s)
    u = 0.5 * rng.normal(size=s.operator.shape)
    du = rng.normal(size=u.shape)
    h = 1e-3
    fd = (fol.force(u + h * du) - fol.force(u - h * du)) / (2 * h)
    t = fol.tangent(u, du)
    assert np.abs(fd - t).max() <= 1e-9 * np.abs(t).max()
