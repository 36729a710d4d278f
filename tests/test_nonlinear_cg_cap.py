"""Newton never uses a tangent CG that hit its cap without saying so (issue 25).

The case: a cantilever (clamped at −z) under a *follower* pressure on one side face (+x), an
open surface, so the follower load stiffness is not symmetric and CG cannot solve the
tangent to its tolerance. Before the fix the last Newton iteration's CG ran to its cap and
the step was accepted without a word (CG counts …, 36, 54, 500 with ``cg_maxiter=500``;
here ``cg_maxiter=60`` keeps the test quick). The capping tests use the explicit
``cg_cap="warn"``/``"cut"`` and the old residual forcing (``forcing="residual"``, whose
tight inner tolerance is what runs CG to its cap here); the default ``cg_cap="retry"`` and
Eisenstat–Walker forcing are tested in ``test_newton_robust.py``.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.nonlinear import LinearSolveCapWarning, solve_nonlinear

CG_MAXITER = 60


def _open_face_follower(p=10.0, shape=(8, 3, 3)):
    return MechanicsProblem(box_grid(shape, (1.0, 1.0, 1.0)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(p, on="+x"))


def test_capped_cg_in_an_accepted_step_is_recorded_and_warned():
    with pytest.warns(LinearSolveCapWarning, match="cg_maxiter=60") as caught:
        sol = solve_nonlinear(_open_face_follower(), pressure="follower",
                              cg_maxiter=CG_MAXITER, cg_cap="warn", forcing="residual")
    assert sol.load_factor == 1.0
    # every accepted Newton iteration whose CG ran to the cap is recorded as such
    capped = [(s, k) for s in sol.steps for k, n in enumerate(s.cg_iterations)
              if n >= CG_MAXITER]
    assert capped, [s.cg_iterations for s in sol.steps]  # the case does hit the cap
    for s, k in capped:
        assert "cg_maxiter=60 reached" in s.cg_stops[k]
    assert sol.cg_capped == len(capped)
    # recorded in the result and its summary, the same text as the warning
    assert len(sol.warnings) == 1 and sol.warnings[0] == str(caught[0].message)
    summary = sol.summary()
    assert summary["cg_capped"] == len(capped) and summary["warnings"] == list(sol.warnings)
    assert "follower pressure on an open surface" in sol.warnings[0]
    assert all(s.as_dict()["cg_capped"] == s.cg_capped for s in sol.attempts)


def test_cut_policy_refuses_capped_steps():
    """``cg_cap="cut"``: a capped CG fails its attempt (the step is cut back). On this case
    the asymmetry grows with the pressure reached, not the increment, so cutting cannot
    help and the run stops with the named error (with the residual rule's tight inner
    tolerance; Eisenstat–Walker's looser one does not cap here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", LinearSolveCapWarning)
        with pytest.raises(NonlinearConvergenceError) as exc:
            solve_nonlinear(_open_face_follower(), pressure="follower",
                            cg_maxiter=CG_MAXITER, cg_cap="cut", forcing="residual")
    err = exc.value
    assert any("cg_cap='cut'" in a.reason for a in err.attempts)
    assert all(a.cg_capped == 0 for a in err.last_converged.steps)
    assert err.last_converged.warnings == ()


def test_a_closed_surface_follower_solve_has_no_cap_warning():
    """The hydrostatic box (follower pressure on a surface closed by symmetry rollers): a
    symmetric tangent, CG converges, nothing to report."""
    from voxlung.mechanics.loads import FaceSet

    shape = (3, 3, 3)
    prob = MechanicsProblem(box_grid(shape, (1.0, 1.2, 0.8)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                                 Dirichlet.roller("-z")),
                            pressure=Pressure(100.0, on=FaceSet.exposed()))
    with warnings.catch_warnings():
        warnings.simplefilter("error", LinearSolveCapWarning)
        sol = solve_nonlinear(prob, pressure="follower")
    assert sol.cg_capped == 0 and sol.warnings == ()
    assert all(w == "" for s in sol.attempts for w in s.cg_stops)


def test_bad_cg_cap_is_an_input_error():
    with pytest.raises(InputError, match="cg_cap"):
        solve_nonlinear(_open_face_follower(), cg_cap="ignore")


def test_breakdowns_are_recorded_and_warned_only_next_to_the_equilibrium():
    """A CG breakdown (negative curvature) at a step's first iterate is recorded but not
    warned about; at its last Newton iteration (the tangent next to the accepted state) it
    is; a CG run to its cap always is."""
    from voxlung.mechanics.nonlinear.newton import NewtonStep, cg_cap_warning

    broke = "CG broke down after 1 iterations (the operator is not positive definite) " \
            "at relative residual 1.1e-01 > 1.0e-02"
    capped = "cg_maxiter=60 reached at relative residual 2.0e-03 > 1.0e-08"
    first = NewtonStep(1.0, 1.0, [1.0, 0.1, 1e-3, 1e-12], [1, 5, 8], [1.0] * 3,
                       converged=True, cg_stops=[broke, "", ""])
    assert first.cg_breakdowns == 1 and first.cg_capped == 0 and not first.final_breakdown
    assert cg_cap_warning([first], 60, 1e-10) == ""
    last = dataclasses.replace(first, cg_stops=["", "", broke])
    assert last.final_breakdown
    assert "unstable equilibrium" in cg_cap_warning([first, last], 60, 1e-10)
    cap = dataclasses.replace(first, cg_stops=["", capped, ""])
    text = cg_cap_warning([cap], 60, 1e-10)
    assert "cg_maxiter=60" in text and "1 of 3 Newton iterations" in text
    assert cap.as_dict()["cg_capped"] == 1 and cap.as_dict()["cg_breakdowns"] == 0
