"""The inverse says when its estimate is not to be trusted, without raising (issue 25).

On the tiny two-region case (true E 1 and 3 kPa, data from the same lattice): an all-zero
target, a target of inverted sign and a fit stopped at its iteration limit each give an
:class:`~voxlung.inverse.EstimateWarning` in ``est.warnings`` (and through ``warnings.warn``);
the old code gave E = 1e6 Pa everywhere with ``converged=True`` for the first two, and no word
for the third.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from voxlung.cases.inverse import make_inverse_case
from voxlung.inverse import (
    EstimateWarning,
    check_fit,
    check_target,
    estimate_modulus,
    load_work,
)


@pytest.fixture(scope="module")
def case():
    return make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=1)


def _estimate(c, u, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_modulus(c.problem, u, regions=c.regions, threads=1,
                               **{"stages": ("regions",), **kw})
    issued = [w.message.code for w in caught if isinstance(w.message, EstimateWarning)]
    return est, issued


def test_a_good_fit_has_no_warning(case):
    est, issued = _estimate(case, case.u_target)
    assert est.converged and est.ok and est.warnings == () and issued == []
    assert est.checks["load_work_cosine"] > 0.5
    assert est.as_dict()["warnings"] == []


def test_all_zero_target(case):
    est, issued = _estimate(case, np.zeros_like(case.u_target))
    codes = [w.code for w in est.warnings]
    assert codes == ["negligible_displacement", "at_bounds"] and issued == codes
    assert not est.ok and est.checks["at_upper_fraction"] == 1.0


def test_inverted_target(case):
    est, issued = _estimate(case, -case.u_target)
    assert [w.code for w in est.warnings] == ["load_inconsistent", "at_bounds"]
    assert "did you mean" in est.warnings[0].message
    assert est.checks["load_work"] < 0


def test_iteration_limit(case):
    est, _ = _estimate(case, case.u_target, maxiter=1, stages=("regions", "voxels"))
    assert not est.converged and not est.ok
    assert [w.code for w in est.warnings] == ["iteration_limit"]
    assert est.checks["stages_at_iteration_limit"] == ["regions", "voxels"]
    assert [p["status"] for p in est.parameterisation] == [1, 1]


def test_check_target_needs_no_solve(case):
    """The checks before the fit: the load's work on the data has the data's sign, and an
    inverted pressure is found the same way as an inverted field."""
    found, facts = check_target(case.problem, case.u_target)
    assert found == [] and facts["load_work"] > 0
    w, cos = load_work(case.problem, -case.u_target)
    assert w == pytest.approx(-facts["load_work"]) and cos < 0
    import dataclasses

    flipped = dataclasses.replace(case.problem,
                                  pleural_pressure=-case.problem.pleural_pressure)
    found, _ = check_target(flipped, case.u_target)
    assert [x.code for x in found] == ["load_inconsistent"]


def test_check_fit_reports_scipy_status():
    mask = np.ones((2, 2, 2), bool)
    E = np.full(mask.shape, 2000.0)
    stages = [{"kind": "regions", "iterations": 4, "status": 0, "message": "CONVERGENCE"},
              {"kind": "blocks", "k": 4, "iterations": 9, "status": 2,
               "message": "ABNORMAL_TERMINATION_IN_LNSRCH"}]
    found, facts = check_fit(E, mask, (1.0, 1e6), stages)
    assert [w.code for w in found] == ["not_converged"]
    assert "blocks:4: ABNORMAL_TERMINATION_IN_LNSRCH" in found[0].message
    E[0] = 1e6
    found, facts = check_fit(E, mask, (1.0, 1e6), stages[:1])
    assert [w.code for w in found] == ["at_bounds"] and facts["at_upper_fraction"] == 0.5


def test_an_earlier_stage_at_its_limit_only_seeds_the_next():
    """The blocks stage of the default coarse-to-fine fit often stops at --maxiter while the
    voxel stage converges: that is no warning (its iterate only seeds the voxel stage), but
    the final stage at its limit is."""
    import numpy as np

    from voxlung.inverse.plausibility import check_fit

    mask = np.ones((3, 3, 3), bool)
    E = np.full(mask.shape, 1000.0)
    seeded = [{"kind": "regions", "iterations": 7, "status": 0},
              {"kind": "blocks", "k": 4, "iterations": 30, "status": 1},
              {"kind": "voxels", "iterations": 22, "status": 0}]
    found, facts = check_fit(E, mask, (1.0, 1e6), seeded)
    assert found == [] and facts["stages_at_iteration_limit"] == ["blocks:4"]
    seeded[-1]["status"] = 1
    found, _ = check_fit(E, mask, (1.0, 1e6), seeded)
    assert [w.code for w in found] == ["iteration_limit"] and "voxels" in found[0].message


def test_the_default_stage_tolerance_lets_the_voxel_stage_work():
    """The scene's and the command's default ``inverse_ftol`` must not end the voxel stage
    before it starts: L-BFGS-B compares the change of the scaled objective (~1e-3 of the
    misfit of no motion at that stage) with ftol absolutely. At 1e-6 (the old default) the
    voxel stage of the gradient-nodule case stopped after 1 iteration with a median error of
    11.8 %; at 1e-7 it converges in 28 iterations (of 30) at 1.99 %."""
    from voxlung.scene import SolverSpec

    c = make_inverse_case("gradient-nodule")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_modulus(c.problem, c.u_target, weight=c.weight, threads=1,
                               stages=("regions", "blocks", "voxels"),
                               ftol=SolverSpec().inverse_ftol, maxiter=30)
    issued = [w.message.code for w in caught if isinstance(w.message, EstimateWarning)]
    voxels = est.parameterisation[-1]
    assert voxels["kind"] == "voxels" and voxels["iterations"] > 5
    assert "iteration_limit" not in issued
    err = np.abs(est.E[c.mask] / c.E_true[c.mask] - 1.0)
    assert np.median(err) < 0.04
