"""Region functionals of the Laplace posterior (voxlung.inverse.uncertainty): the variance of
a region's mean log E and of a log contrast against the dense posterior covariance, and the
"bounded below only" rule of :func:`region_interval` on toys where it must and must not fire."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from voxlung.cases.inverse import make_inverse_case
from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.inverse import ModulusEstimate, ModulusObjective
from voxlung.inverse.stages import block_groups
from voxlung.inverse.uncertainty import (
    BOUND_SD_RATIO,
    laplace_prior_precision,
    lowrank_posterior,
    posterior,
    region_interval,
)

SMALL = (12, 10, 14)  # 5 mm voxels, 536 lung voxels; blocks of 4: 31 parameters
NOISE = 0.1  # mm


def test_region_variance_matches_the_dense_posterior_on_a_small_mechanics_case():
    """Blocks of 4 on the small gradient-nodule case (31 parameters), rank = p (the low-rank
    form is then exact): ``var(wᵀm)`` of a region's mean log E and of a log contrast equal
    ``wᵀ (H + Γ_pr⁻¹)⁻¹ w`` with the dense GN Hessian built column by column, and the prior
    variance ``wᵀ Γ_pr w``; ``weights_of`` gives the region's voxel mean of the MAP."""
    case = make_inverse_case("gradient-nodule", shape=SMALL)
    est = ModulusEstimate(E=case.E_true, loads={"kinematics": "linear"},
                          regularisation={"kind": "h1", "weight": 0.01, "rule": "given"},
                          parameterisation=[{"kind": "blocks", "k": 4}], history=[],
                          misfit_rms_mm=0.0, n_forward=0, n_adjoint=0, time_s=0.0,
                          mask=case.mask, noise_mm=0.0)
    obj = ModulusObjective(case.problem, case.u_target, case.weight, rtol=1e-12)
    g = block_groups(ndimage.label(case.mask)[0][obj.crop], obj.mask_c, 4)
    p = int(g.max()) + 1
    post = posterior(case.problem, est, weight=case.weight, rank=p, oversampling=0,
                     noise_mm=NOISE, rtol=1e-12)
    obj.linearise(post.m_map[g])
    H = np.empty((p, p))
    for j in range(p):
        e = np.zeros(p)
        e[j] = 1.0
        H[:, j] = np.bincount(g, weights=obj.gn_hessian_product(e[g]), minlength=p) / NOISE ** 2
    Q = post.prior_precision.toarray()
    cov = np.linalg.inv(0.5 * (H + H.T) + Q)
    X = case.problem.grid.voxel_centres()
    region = case.mask & (np.linalg.norm(X - X[6, 5, 9], axis=-1) <= 8.0)
    w_in = post.weights_of(region)
    assert w_in.sum() == pytest.approx(1.0)
    assert w_in @ post.m_map == pytest.approx(float(np.mean(post.on_grid(post.m_map)[region])),
                                              rel=1e-12)
    w = w_in - post.weights_of(case.mask & ~region)
    for ww in (w_in, w):
        v, v_pr = post.linear_variance(ww)
        assert v == pytest.approx(float(ww @ cov @ ww), rel=1e-6)
        assert v_pr == pytest.approx(float(ww @ np.linalg.solve(Q, ww)), rel=1e-10)
        assert v < v_pr
    out = region_interval(post, region)
    assert out["contrast_sd_log"] == pytest.approx(np.sqrt(w @ cov @ w), rel=1e-6)
    assert out["contrast"] == pytest.approx(np.exp(w @ post.m_map), rel=1e-12)
    lo, hi = out["contrast_interval"]
    assert lo < out["contrast"] < hi
    assert np.log(hi / out["contrast"]) == pytest.approx(1.6448536 * out["contrast_sd_log"],
                                                         rel=1e-6)
    with pytest.raises(InputError, match="no voxel"):
        post.weights_of(np.zeros(case.mask.shape, bool))


def _line_posterior(informed, m_map, *, strength=1e4):
    """A 1-D lattice of 40 voxels (one parameter each), a chain prior, data (precision
    ``strength``) on the voxels ``informed`` only."""
    p = 40
    grid = VoxelGrid((1, 1, p), (5.0, 5.0, 5.0))
    mask = np.ones((1, 1, p), bool)
    i = np.arange(p - 1)
    Q = laplace_prior_precision(np.arange(p), (i, i + 1, np.ones(p - 1)), p, coupling=4.0)
    H = np.zeros((p, p))
    H[informed, informed] = strength
    return lowrank_posterior(lambda X: H @ X, Q, m_map, rank=min(len(informed), p),
                             oversampling=5, groups=np.arange(p), mask=mask, grid=grid)


def _region(a, b):
    r = np.zeros((1, 1, 40), bool)
    r[0, 0, a:b] = True
    return r


SHELL = _region(20, 25) | _region(35, 40)  # the region's surroundings


def test_bounded_below_only_fires_where_the_data_do_not_inform_a_stiff_region():
    """Data on voxels 0–9 only; the region 25–34 is 1 (log) stiffer than its shell (20–24,
    35–39) at the MAP: the data do not shrink the prior sd of its log contrast (ratio ≥ 0.9):
    "bounded below only"; the same region softer: "bounded above only"."""
    m = np.zeros(40)
    m[25:35] = 1.0
    post = _line_posterior(list(range(10)), m)
    out = region_interval(post, _region(25, 35), SHELL)
    assert out["sd_ratio"] >= BOUND_SD_RATIO
    assert out["bound"] == "bounded below only"
    assert out["contrast"] > 1.0
    soft = region_interval(_line_posterior(list(range(10)), -m), _region(25, 35), SHELL)
    assert soft["bound"] == "bounded above only"


def test_bounded_below_only_does_not_fire_where_the_data_fix_the_region():
    """Data on the region and its shell (voxels 20–39): the log contrast's sd falls far
    below its prior sd and the rule says "bounded"; the interval holds the MAP's e."""
    m = np.zeros(40)
    m[25:35] = 1.0
    post = _line_posterior(list(range(20, 40)), m)
    out = region_interval(post, _region(25, 35), SHELL)
    assert out["sd_ratio"] < 0.1
    assert out["bound"] == "bounded"
    lo, hi = out["contrast_interval"]
    assert lo < np.e < hi


def test_inclusion_intervals_and_their_table():
    """:func:`inclusion_intervals` on the line toy: a ball of 22 mm around x = 150 mm (voxels
    26–34) against its 10 mm shell (24–25, 35–36) is :func:`region_interval` of those voxels;
    with no data there it is "bounded below only", and the report's table says so and
    whether the true contrast lies inside the interval."""
    from voxlung.report.inclusions import inclusion_intervals, inclusions_markdown

    m = np.zeros(40)
    m[26:35] = np.log(2.0)
    post = _line_posterior(list(range(10)), m)
    inc = [{"name": "ball", "centre_mm": (150.0, 0.0, 0.0), "radius_mm": 22.0}]
    (row,) = inclusion_intervals(post, inc)
    ref = region_interval(post, _region(26, 35), _region(24, 26) | _region(35, 37))
    assert row["voxels_inside"] == 9 and row["voxels_outside"] == 4
    assert row["contrast"] == pytest.approx(2.0, rel=1e-12)
    assert row["contrast_interval"] == pytest.approx(ref["contrast_interval"], rel=1e-12)
    assert row["bound"] == "bounded below only"
    lo, hi = row["contrast_interval"]
    table = {"name": "ball", "centre_x_mm": 150.0, "centre_y_mm": 0.0, "centre_z_mm": 0.0,
             "radius_mm": 22.0, "true_contrast": 8.0, "recovered_contrast": 2.0,
             "fraction_recovered": 1 / 3, "E_true_inside_Pa": 8e3, "E_star_inside_Pa": 2e3,
             "E_true_outside_Pa": 1e3, "E_star_outside_Pa": 1e3}
    text = "\n".join(inclusions_markdown([table], intervals=[row]))
    assert "bounded below only" in text
    assert ("| yes |" if lo <= 8.0 <= hi else "| no |") in text
