"""A zero load has the zero solution, whatever the warm start (mechanics.solvers.pcg)."""

from __future__ import annotations

import numpy as np

from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.solvers import pcg


def test_pcg_of_a_zero_right_hand_side_returns_zero_not_the_warm_start():
    A = np.diag([1.0, 2.0, 3.0])
    x0 = np.array([0.3, -1.0, 2.0])
    x, info = pcg(lambda v, out: np.dot(A, v, out=out), np.zeros(3), lambda r, out: np.copyto(
        out, r), x0=x0, rtol=1e-10, maxiter=10)
    assert info.converged and np.all(x == 0.0)
    assert np.all(x0 == np.array([0.3, -1.0, 2.0]))  # the warm start itself is untouched


def test_a_warm_started_solve_of_an_unloaded_problem_is_at_rest():
    """The breathing cycle's last output time has no load: a solve warm-started from the
    previous (loaded) state must come back to rest (it returned the warm start)."""
    shape = (3, 3, 4)
    loaded = MechanicsProblem(box_grid(shape, (5.0, 5.0, 5.0)), np.ones(shape, bool), 1000.0,
                              nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                              pressure=Pressure(-50.0, on="+z"))
    prev = loaded.solve(rtol=1e-10)
    assert np.abs(prev.displacement).max() > 0.1
    rest = MechanicsProblem(loaded.grid, loaded.mask, 1000.0, nu=0.3,
                            fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(0.0, on="+z")).discretise()
    x, info = rest.solver("gmg").solve(rest.rhs, x0=rest.x0_from(prev), rtol=1e-10)
    assert np.abs(rest.solution(x, info).displacement).max() == 0.0
