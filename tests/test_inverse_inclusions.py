"""Inclusions found, not smoothed away: TV on log E, adaptive blocks, the discrepancy rule.

* TV (:func:`voxlung.inverse.tv_regulariser`): its gradient against central differences; on a
  piecewise-constant θ it equals the jump × the interface's face count (closed form); in a
  1-D denoising problem it keeps a log(8) step sharp where H¹ smears it.
* Adaptive blocks (:mod:`voxlung.inverse.stages`): Dörfler marking, the leaf partition and
  the indicator against brute force; on the inclusion case the refinement concentrates at the
  ball and the recovered contrast at least matches uniform blocks with more parameters.
* ``reg_weight="discrepancy"``: with known added noise σ the misfit RMS lands within the
  stated tolerance of ``τ σ √3``.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import ndimage, optimize

from voxlung.cases.inverse import make_inverse_case
from voxlung.errors import InputError
from voxlung.inverse import estimate_modulus, h1_regulariser, neighbour_pairs, tv_regulariser
from voxlung.inverse.estimate import DISCREPANCY_RTOL
from voxlung.inverse.stages import (
    child_groups,
    leaf_groups,
    leaf_indicator,
    mark_leaves,
    stage_plan,
)

SPACING = (5.0, 5.0, 5.0)


def _box_pairs(shape=(4, 5, 6)):
    mask = np.ones(shape, dtype=bool)
    return mask, neighbour_pairs(mask, SPACING)


# ------------------------------------------------------------------------------- TV
@pytest.mark.parametrize("eps", [0.02, 0.2])
def test_tv_gradient_matches_central_differences(eps):
    mask, pairs = _box_pairs()
    rng = np.random.default_rng(1)
    theta = rng.normal(0.0, 1.0, int(mask.sum()))
    _, g = tv_regulariser(theta, pairs, eps)
    h = 1e-6
    fd = np.empty_like(theta)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        fd[i] = (tv_regulariser(theta + e, pairs, eps)[0]
                 - tv_regulariser(theta - e, pairs, eps)[0]) / (2 * h)
    assert np.max(np.abs(g - fd)) <= 1e-6 * max(1.0, np.max(np.abs(fd)))


def test_tv_of_a_step_is_jump_times_interface():
    """θ = 0 for x < 3, Δ = log 8 beyond: R = n_faces (√(Δ² + ε²) − ε), n_faces = nz·ny, and
    within ε·n_faces of the sharp TV Δ·n_faces; H¹ is ½ Δ² n_faces."""
    shape = (4, 5, 6)
    mask, pairs = _box_pairs(shape)
    x = np.indices(shape)[2][mask]
    jump = np.log(8.0)
    theta = np.where(x >= 3, jump, 0.0)
    n_faces = shape[0] * shape[1]
    eps = 0.02
    R, _ = tv_regulariser(theta, pairs, eps)
    assert R == pytest.approx(n_faces * (np.hypot(jump, eps) - eps), rel=1e-12)
    assert abs(R - n_faces * jump) <= eps * n_faces
    assert h1_regulariser(theta, pairs)[0] == pytest.approx(0.5 * jump ** 2 * n_faces)


def _denoise(reg, y, pairs, lam):
    def f(t):
        R, gR = reg(t, pairs)
        return 0.5 * np.sum((t - y) ** 2) + lam * R, (t - y) + lam * gR
    return optimize.minimize(f, y.copy(), jac=True, method="L-BFGS-B",
                             options={"maxiter": 2000, "gtol": 1e-12, "ftol": 1e-15}).x


def test_tv_keeps_a_step_sharper_than_h1():
    """1-D chain of 40 voxels, a log(8) step in the middle, min ½|θ − y|² + λR, λ = 1.

    Exact TV lowers each half by λ / 20 (the step shrinks by 0.1 to ~1.98 and stays one voxel
    wide); smoothed TV (ε = 0.02) acts quadratically (weight λ/ε) on the small differences
    beside it and keeps ~85 % of the step in one voxel; H¹ spreads it over ~√λ voxels each
    side (largest neighbour difference about Δ / √(1 + 4λ) ≈ 0.45 Δ). A 'TV' with ε = 10
    above the jump is H¹ of weight λ/ε: with λ = 10 it fails the TV bound — ε in log units
    must stay well below the jumps."""
    mask = np.ones((1, 1, 40), dtype=bool)
    pairs = neighbour_pairs(mask, SPACING)
    jump = np.log(8.0)
    y = np.where(np.arange(40) >= 20, jump, 0.0)
    tv = _denoise(lambda t, p: tv_regulariser(t, p, 0.02), y, pairs, 1.0)
    h1 = _denoise(h1_regulariser, y, pairs, 1.0)
    quad = _denoise(lambda t, p: tv_regulariser(t, p, 10.0), y, pairs, 10.0)
    step = lambda t: np.max(np.abs(np.diff(t)))  # noqa: E731
    assert step(tv) >= 0.8 * jump
    assert np.sum(np.abs(np.diff(tv)) > 0.05 * jump) == 1  # one voxel wide
    assert step(h1) <= 0.6 * jump
    assert step(quad) < 0.8 * jump  # the failure mode the first bound guards against


# ------------------------------------------------------------------------------- adaptive
def test_mark_leaves_is_doerfler():
    eta = np.array([0.0, 3.0, 1.0, 2.0, 0.5])
    # η² = 0, 9, 1, 4, 0.25 (total 14.25): 9 < 0.5·14.25 = 7.125? no -> one leaf suffices
    assert mark_leaves(eta, 0.5).tolist() == [False, True, False, False, False]
    # 0.7 · 14.25 = 9.975 > 9: the next largest joins
    assert mark_leaves(eta, 0.7).tolist() == [False, True, False, True, False]
    assert not mark_leaves(np.zeros(3)).any()


def test_leaves_nest_and_indicator_matches_brute_force():
    shape = (8, 6, 8)
    mask = np.ones(shape, dtype=bool)
    mask[0, 0, :3] = False
    labels = np.where(np.indices(shape)[2] < 5, 1, 2)
    n = int(mask.sum())
    edge = np.full(n, 4)
    leaves = leaf_groups(labels, mask, edge)
    children = child_groups(labels, mask, edge)
    # every child lies in one leaf, and no leaf straddles a label
    for c in np.unique(children):
        assert np.unique(leaves[children == c]).size == 1
    lab = labels[mask]
    for b in np.unique(leaves):
        assert np.unique(lab[leaves == b]).size == 1
    rng = np.random.default_rng(0)
    g = rng.normal(size=n)
    eta = leaf_indicator(g, leaves, children, edge)
    for b in np.unique(leaves):
        cs = np.unique(children[leaves == b])
        ref = np.sqrt(sum(g[children == c].sum() ** 2 / np.sum(children == c) for c in cs))
        assert eta[b] == pytest.approx(ref, rel=1e-12)
    assert not leaf_indicator(g, leaves, children, np.ones(n, int)).any()


def test_adaptive_stage_plan_and_errors():
    assert stage_plan(("regions", "adaptive"), 6) == [("regions", None), ("adaptive", 8)]
    assert stage_plan(("adaptive",), (8, 4)) == [("adaptive", 8)]
    with pytest.raises(InputError):
        stage_plan(("adaptive",), 0)
    with pytest.raises(InputError):
        stage_plan(("bogus",), 4)


@pytest.fixture(scope="module")
def ball():
    return make_inverse_case("inclusion", shape=(18, 14, 24), inclusion_radius_mm=10.0,
                             inclusion_contrast=8.0)


def test_inclusion_case_refuses_a_ball_that_does_not_fit():
    with pytest.raises(InputError, match="largest"):
        make_inverse_case("inclusion", shape=(18, 14, 24), inclusion_radius_mm=40.0)
    with pytest.raises(InputError):
        make_inverse_case("inclusion", inclusion_contrast=-1.0)


def _fit(case, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate_modulus(case.problem, case.u_target, weight=case.weight,
                                regions=case.regions, regularisation="tv", reg_weight=0.04,
                                tv_eps=0.1, maxiter=15, **kw)


def test_adaptive_refines_at_the_inclusion_and_beats_uniform_blocks(ball):
    c = ball
    assert c.contrast(c.E_true) > 4.0  # the ball is resolved on this lattice
    est = _fit(c, stages=("regions", "adaptive"), block=4)
    edge = est.leaf_edge
    assert edge is not None and edge[~c.mask].max() == 0
    voxels = (edge == 1) & c.mask
    near = ndimage.binary_dilation(c.inclusion, iterations=2) & c.mask
    # refined to voxels: most of the ball and its 2-voxel rim, at least twice as densely as
    # the rest of the lungs (measured: 0.89 against 0.34)
    dens_near = voxels[near].mean()
    dens_far = voxels[c.mask & ~near].mean()
    print(f"voxel leaves: near the ball {dens_near:.2f}, elsewhere {dens_far:.2f}")
    assert dens_near >= 0.6
    assert dens_near >= 2.0 * dens_far
    n_adaptive = est.parameterisation[-1]["n"]
    uni = _fit(c, stages=("regions", "blocks"), block=2)
    n_uniform = uni.parameterisation[-1]["n"]
    print(f"adaptive {n_adaptive} parameters contrast {c.contrast(est.E):.2f} median error "
          f"{np.median(c.relative_error(est.E)):.3f}; uniform {n_uniform}: "
          f"{c.contrast(uni.E):.2f}, {np.median(c.relative_error(uni.E)):.3f}; true "
          f"{c.contrast(c.E_true):.2f}")
    # measured: adaptive 999 parameters, contrast 4.18; uniform blocks of 2, 356 parameters,
    # 3.04 (true 6.95); the mask has ~2850 voxels, so adaptive uses a third of a voxel grid
    assert n_adaptive < 0.5 * int(c.mask.sum())
    assert c.contrast(est.E) >= c.contrast(uni.E) + 0.5


# ------------------------------------------------------------------------------- discrepancy
def test_discrepancy_rule_reaches_tau_sigma(ball):
    sigma = 0.5
    c = ball.with_noise(sigma, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_modulus(c.problem, c.u_target, weight=c.weight, regions=c.regions,
                               stages=("regions", "blocks"), block=4, maxiter=15,
                               reg_weight="discrepancy", noise_mm=sigma)
    r = est.regularisation
    target = 1.1 * sigma * np.sqrt(3.0)
    assert r["target_misfit_rms_mm"] == pytest.approx(target)
    assert r["reached"] is True
    assert abs(r["achieved_misfit_rms_mm"] / target - 1) <= DISCREPANCY_RTOL
    assert r["weight"] == r["trials"][[t["beta"] for t in r["trials"]].index(r["weight"])]["beta"]
    with pytest.raises(InputError):
        estimate_modulus(c.problem, c.u_target, reg_weight="discrepancy", noise_mm=-1.0)
    with pytest.raises(InputError):
        estimate_modulus(c.problem, c.u_target, reg_weight="discrepancy",
                         discrepancy_tau=0.5)


# ------------------------------------------------------------------------------- command line
def test_cli_adaptive_stage_and_discrepancy_rule_in_the_report(tmp_path):
    """``estimate-modulus --stages regions,adaptive --reg-weight discrepancy --noise-mm σ``:
    the JSON report carries the rule, β, the target τσ√3 and the misfit reached, and the
    adaptive stage's rounds."""
    import json

    from voxlung.cli import main
    from voxlung.io import write_image

    sigma = 0.3
    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0,
                          refine=1).with_noise(sigma, seed=2)
    g = c.problem.grid
    files = {k: tmp_path / f"{k}.nii.gz" for k in ("mask", "u", "anchors", "regions")}
    write_image(files["mask"], c.mask.astype(np.uint8), g)
    write_image(files["u"], c.u_target, g)
    write_image(files["anchors"], c.problem.anchors.astype(np.uint8), g)
    write_image(files["regions"], c.regions.astype(np.int16), g)
    rep = tmp_path / "report.json"
    argv = ["estimate-modulus", "--no-progress", "--mask", str(files["mask"]),
            "--displacement", str(files["u"]), "--anchors", str(files["anchors"]),
            "--regions", str(files["regions"]),
            "--pleural-pressure", repr(float(c.problem.pleural_pressure)), "--nu", "0.3",
            "--chest-wall", "0.5", "--stages", "regions,adaptive", "--block", "2",
            "--maxiter", "10", "--reg-weight", "discrepancy", "--noise-mm", str(sigma),
            "--allow-unconverged", "--threads", "1", "-o", str(tmp_path / "E.nii.gz"),
            "--json", str(rep)]
    assert main(argv) == 0
    r = json.loads(rep.read_text(encoding="utf-8"))
    reg = r["estimate"]["regularisation"]
    assert reg["rule"].startswith("discrepancy principle")
    assert reg["target_misfit_rms_mm"] == pytest.approx(1.1 * sigma * np.sqrt(3.0))
    assert reg["trials"] and reg["weight"] in [t["beta"] for t in reg["trials"]]
    assert reg["reached"] == (abs(reg["achieved_misfit_rms_mm"] / reg["target_misfit_rms_mm"]
                                  - 1) <= 0.05 + 1e-12)
    last = r["estimate"]["parameterisation"][-1]
    assert last["kind"] == "adaptive" and last["rounds"]
    assert r["options"]["noise_mm"] == sigma and r["options"]["stages"] == ["regions",
                                                                            "adaptive"]


def test_scene_inverse_stages_accept_adaptive():
    from voxlung.scene import SceneError, loads_scene

    s = loads_scene("[inverse]\nstages = ['regions', 'adaptive']")
    assert s.chain.inverse_stages == ("regions", "adaptive")
    with pytest.raises(SceneError, match="adaptive"):  # the message lists what is allowed
        loads_scene("[inverse]\nstages = ['lobes']")
