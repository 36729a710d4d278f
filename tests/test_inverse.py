"""The inverse Young's modulus: adjoint gradient, recovery without inverse crime, bad input.

Cases come from :func:`voxlung.cases.inverse.make_inverse_case`: two ellipsoid lungs whose data
are a forward solve on a 2× finer lattice (other boundary, other E sampling) block-averaged onto the
inverse's voxels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.cases.inverse import make_inverse_case
from voxlung.errors import InputError
from voxlung.inverse import (
    ModulusObjective,
    NoLoadError,
    estimate_modulus,
    h1_regulariser,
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
    from voxlung.inverse import neighbour_pairs

    pairs = neighbour_pairs(small_case.mask, small_case.problem.grid.spacing)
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
    says that displacements fix E only up to a scale. Gravity alone (a drained scene's body
    force) is a load."""
    p = dataclasses.replace(small_case.problem, pleural_pressure=0.0)
    with pytest.raises(NoLoadError, match="only up to a scale"):
        estimate_modulus(p, small_case.u_target)
    assert issubclass(NoLoadError, InputError)
    # gravity alone is a load: the estimate runs and reports it
    g = dataclasses.replace(p, density=250.0, gravity=(0.0, 9.81, 0.0))
    est = estimate_modulus(g, small_case.u_target, stages=("regions",), maxiter=1)
    assert est.loads["gravity_m_s2"] == [0.0, 9.81, 0.0]
    assert est.loads["density_kg_m3_mean"] == pytest.approx(250.0)


def test_estimate_reports_loads_regularisation_stages_and_history(small_case):
    """The estimate carries what it assumed and did: the loads (pleural pressure), the
    regulariser and its rule, the stages run with their parameter counts, one history record
    per iteration (also handed to a progress callable), and a JSON-ready summary; E keeps the
    problem's value outside the mask."""
    import json

    seen = []
    est = estimate_modulus(small_case.problem, small_case.u_target, regions=small_case.regions,
                           maxiter=3, progress=seen.append)
    assert seen == est.history  # a callable progress receives each record as it is made
    assert est.solver["cg_iterations"] > 0 and est.solver["preconditioner_refreshes"] >= 1
    assert est.loads["pleural_pressure_pa"] == pytest.approx(small_case.info["pleural_pressure_pa"])
    assert est.loads["pleural_pressure_pa"] < 0
    assert est.regularisation["kind"] == "h1" and est.regularisation["weight"] > 0
    assert "MAP" in est.regularisation["rule"]
    assert [p["kind"] for p in est.parameterisation] == ["regions", "blocks", "voxels"]
    n = [p["n"] for p in est.parameterisation]
    assert n[0] == 2 and n[0] < n[1] < n[2] == int(small_case.mask.sum())
    assert 1 <= len(est.history) <= 9
    assert {"stage", "iteration", "objective", "misfit_rms_mm", "regulariser", "grad_norm",
            "n_solves", "time_s"} <= set(est.history[0])
    assert est.n_forward >= 1 and est.n_adjoint >= 1
    costs = est.solver["solve_costs"]  # every solve is accounted for, the first apart
    n_later = costs["forward"]["n"] + costs["adjoint"]["n"]
    assert n_later + 1 == est.n_forward + est.n_adjoint
    assert costs["first"]["kind"] == "forward" and costs["first"]["iterations"] >= 1
    assert costs["adjoint"]["median_s"] > 0 and costs["forward"]["median_iterations"] >= 1
    json.dumps(est.as_dict())
    out = ~small_case.mask
    assert np.array_equal(est.E[out], small_case.problem.E[out])
    assert np.all(est.E[small_case.mask] > 0)


# ----------------------------------------------------------------------------- recovery
RECOVERY = (16, 12, 18)  # 5 mm voxels, 1184 lung voxels; data from a 32 × 24 × 36 lattice
MAXITER = 15  # L-BFGS iterations per stage (the default 30 gains < 1 % here)


@pytest.fixture(scope="module")
def cases():
    """The two recovery cases (one fine forward solve each), noise-free."""
    return {k: make_inverse_case(k, shape=RECOVERY) for k in ("two-regions", "gradient-nodule")}


@pytest.fixture(scope="module")
def estimated(cases):
    """``estimated(kind, init, regularisation)``: the estimate on the noise-free case, computed
    once per module."""
    done = {}

    def get(kind, init, reg="h1"):
        if (kind, init, reg) not in done:
            case = cases[kind]
            done[kind, init, reg] = estimate_modulus(
                case.problem, case.u_target, weight=case.weight, regions=case.regions,
                init=init, maxiter=MAXITER, regularisation=reg)
        return done[kind, init, reg]

    return get


@pytest.fixture(scope="module", params=["two-regions", "gradient-nodule"])
def recovered(request, cases, estimated):
    """A case, and the estimates from uniform starts of 0.5 kPa and 5 kPa (noise-free data)."""
    return cases[request.param], {init: estimated(request.param, init) for init in (500.0, 5000.0)}


def test_recovery_without_inverse_crime(recovered):
    """Noise-free data from the 2× finer lattice: median relative error of E* ≤ 10 % (measured
    3.7 % for two regions, 4.2 % for the gradient with a nodule)."""
    case, est = recovered
    assert np.median(case.relative_error(est[500.0].E)) <= 0.10


def test_uniqueness_from_different_starts(recovered):
    """Starts at uniform 0.5 kPa and 5 kPa converge to the same E*: median relative difference
    ≤ 5 % (measured < 1e-5: the regions stage lands both at the same point)."""
    _, est = recovered
    a, b = est[500.0].E, est[5000.0].E
    m = est[500.0].mask
    assert np.median(np.abs(a[m] - b[m]) / b[m]) <= 0.05


def test_consistency_forward_with_estimate_reproduces_target(recovered):
    """An independent forward solve with E* (a fresh MechanicsProblem) reproduces the target
    within 0.5 mm RMS over the mask (measured ≈ 0.1 mm, peak motion 10 mm), and agrees with the
    estimate's own reported misfit."""
    case, est = recovered
    e = est[500.0]
    sol = dataclasses.replace(case.problem, E=e.E).solve(rtol=1e-8)
    m = case.mask
    w = case.weight[m]
    r2 = np.sum((sol.displacement[m] - case.u_target[m]) ** 2, axis=-1)
    rms = float(np.sqrt(np.sum(w * r2) / w.sum()))
    assert rms <= 0.5
    assert rms == pytest.approx(e.misfit_rms_mm, rel=1e-3, abs=1e-4)


@pytest.mark.parametrize("kind", ["two-regions", "gradient-nodule"])
def test_recovery_with_displacement_noise(kind, cases):
    """0.5 mm Gaussian noise per displacement component (peak motion 10 mm): median relative
    error ≤ 25 % (measured 13.5 % two regions, 8.0 % gradient-nodule); the noise level is
    estimated from the data within 10 % and sets the H¹ weight."""
    case = cases[kind].with_noise(0.5, seed=1)
    est = estimate_modulus(case.problem, case.u_target, weight=case.weight, regions=case.regions,
                           maxiter=MAXITER)
    assert np.median(case.relative_error(est.E)) <= 0.25
    assert est.noise_mm == pytest.approx(0.5, rel=0.1)


def test_relative_weight_divides_by_the_motion_with_a_floor():
    """``relative_weight``: weight / max(|d|, floor) — a voxel moving 4 mm counts a quarter of
    one moving ≤ 1 mm; a bad floor is refused."""
    from voxlung.inverse import relative_weight

    u = np.zeros((1, 1, 3, 3))
    u[0, 0, 0] = (0.0, 0.0, 0.2)
    u[0, 0, 1] = (0.0, 4.0, 0.0)
    u[0, 0, 2] = (3.0, 0.0, 4.0)
    w = relative_weight(u, np.array([[[1.0, 1.0, 0.5]]]))
    assert np.allclose(w, [[[1.0, 0.25, 0.1]]])
    with pytest.raises(InputError, match="floor_mm"):
        relative_weight(u, np.ones((1, 1, 3)), floor_mm=0.0)


def test_tv_recovers_piecewise_constant_regions_sharper_than_h1(cases, estimated):
    """On the two-region truth (1 kPa above, 3 kPa below a plane) the TV regulariser keeps the
    jump: median error ≤ 5 % (measured 1.7 %), below H¹'s on the same data (measured 3.7 %)."""
    case = cases["two-regions"]
    err = {}
    for reg in ("tv", "h1"):
        est = estimated("two-regions", 500.0, reg)
        assert est.regularisation["kind"] == reg
        err[reg] = float(np.median(case.relative_error(est.E)))
    assert err["tv"] <= 0.05
    assert err["tv"] < err["h1"]


def test_prolong_modulus_repeats_coarse_voxels():
    """A 2 × 1 × 1 coarse E onto a 4 × 2 × 2 lattice: each coarse value fills its 8 sub-voxels
    inside the mask (0 outside; a fine voxel under a coarse 0 gets the geometric mean)."""
    from voxlung.inverse import prolong_modulus

    Ec = np.array([[[100.0]], [[0.0]]])
    mask = np.ones((4, 2, 2), dtype=bool)
    mask[0, 0, 0] = False
    E = prolong_modulus(Ec, 2, mask)
    assert E[0, 0, 0] == 0.0 and np.all(E[:2][mask[:2]] == 100.0)
    assert np.allclose(E[2:], 100.0)
    with pytest.raises(InputError, match="fine shape"):
        prolong_modulus(Ec, 3, mask)
