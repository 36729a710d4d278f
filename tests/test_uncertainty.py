"""The Laplace posterior of log E (voxlung.inverse.uncertainty): the low-rank eigensolver against
the dense prior-preconditioned Hessian, a linear-Gaussian toy problem against its closed form,
calibration on draws from the prior, the Gauss–Newton product against a finite difference of
the adjoint gradient, and bad input as named errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg, ndimage, sparse

import voxlung.inverse.uncertainty as unc
from voxlung.cases.inverse import make_inverse_case
from voxlung.errors import InputError
from voxlung.inverse import ModulusEstimate, ModulusObjective
from voxlung.inverse.stages import block_groups
from voxlung.inverse.uncertainty import (
    PriorVarianceError,
    RankError,
    ResolutionPointError,
    laplace_prior_precision,
    lowrank_posterior,
    posterior,
)

SMALL = (12, 10, 14)  # 5 mm voxels, 536 lung voxels; blocks of 4: 31 parameters
NOISE = 0.1  # mm


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def case():
    return make_inverse_case("gradient-nodule", shape=SMALL)


def _estimate(case, *, k=4, rule="given", beta=0.01):
    """A hand-made estimate at the true E (the posterior needs E, β and the stage only)."""
    return ModulusEstimate(E=case.E_true, loads={"kinematics": "linear"},
                           regularisation={"kind": "h1", "weight": beta, "rule": rule},
                           parameterisation=[{"kind": "blocks", "k": k}], history=[],
                           misfit_rms_mm=0.0, n_forward=0, n_adjoint=0, time_s=0.0,
                           mask=case.mask, noise_mm=0.0)


@pytest.fixture(scope="module")
def block_post(case):
    return posterior(case.problem, _estimate(case), weight=case.weight, rank=5,
                     oversampling=15, power_iterations=2, noise_mm=NOISE, rtol=1e-12)


def _chain_prior(p, coupling=4.0):
    """The prior of a 1-D chain of p parameters (neighbour pairs of weight 1)."""
    i = np.arange(p - 1)
    return laplace_prior_precision(np.arange(p), (i, i + 1, np.ones(p - 1)), p,
                                   coupling=coupling, prior_mean_sd=1.0)


def _toy(p=40, n=12, sigma=0.1, seed=1):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((n, p)) / np.sqrt(p)
    Q = _chain_prior(p)
    H = G.T @ G / sigma ** 2
    return G, Q, H, sigma


# ------------------------------------------------------------- (a) against the dense
def test_low_rank_eigenvalues_match_the_dense_prior_preconditioned_hessian(case, block_post):
    """The dense GN Hessian built column by column (one product per parameter) and the
    generalised eigenproblem ``H v = λ Γ_pr⁻¹ v``: the randomised eigenvalues (rank 5,
    oversampling 15, two power iterations) agree to 1e-6 relative."""
    obj = ModulusObjective(case.problem, case.u_target, case.weight, rtol=1e-12)
    g = block_groups(ndimage.label(case.mask)[0][obj.crop], obj.mask_c, 4)
    p = int(g.max()) + 1
    np.testing.assert_allclose(block_post.m_map, np.bincount(
        g, weights=obj.theta_of(case.E_true), minlength=p) / np.bincount(g), rtol=1e-12)
    obj.linearise(block_post.m_map[g])
    H = np.empty((p, p))
    for j in range(p):
        e = np.zeros(p)
        e[j] = 1.0
        H[:, j] = np.bincount(g, weights=obj.gn_hessian_product(e[g]), minlength=p) / NOISE ** 2
    assert np.abs(H - H.T).max() <= 1e-10 * np.abs(H).max()  # symmetric to the solves' rtol
    lam = linalg.eigh(0.5 * (H + H.T), block_post.prior_precision.toarray(),
                      eigvals_only=True)[::-1]
    np.testing.assert_allclose(block_post.eigenvalues, lam[:5], rtol=1e-6)
    assert block_post.n_hessian_products == 4 * 20
    assert block_post.info["solves"]["tangent_and_adjoint"] == 2 * 80


# ------------------------------------------------------------- (b) linear-Gaussian toy
def test_toy_posterior_matches_the_closed_form():
    """Explicit forward matrix ``G`` (12 × 40), Gaussian noise and prior: the module's
    posterior sd, covariance product and resolution column equal ``(GᵀG/σ² + Γ_pr⁻¹)⁻¹``
    (exact here: rank(G) = 12 ≤ the rank kept)."""
    G, Q, H, _ = _toy()
    post = lowrank_posterior(lambda X: H @ X, Q, np.zeros(40), rank=12, oversampling=5)
    cov = np.linalg.inv(H + Q.toarray())
    np.testing.assert_allclose(post.std, np.sqrt(np.diag(cov)), rtol=1e-8)
    np.testing.assert_allclose(post.prior_var, np.diag(np.linalg.inv(Q.toarray())), rtol=1e-10)
    x = np.random.default_rng(0).standard_normal(40)
    np.testing.assert_allclose(post.covariance_apply(x), cov @ x, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(post.point_spread(parameter=7), (cov @ H)[:, 7], atol=1e-9)
    assert post.data_determined == pytest.approx(np.trace(cov @ H), rel=1e-8)
    assert 0 < post.data_determined < 12


def test_toy_truncated_rank_is_conservative():
    """Kept below rank(G), the posterior sd lies between the exact one and the prior's."""
    G, Q, H, _ = _toy()
    post = lowrank_posterior(lambda X: H @ X, Q, np.zeros(40), rank=4, oversampling=10)
    exact = np.sqrt(np.diag(np.linalg.inv(H + Q.toarray())))
    assert np.all(post.std >= exact * (1 - 1e-9))
    assert np.all(post.std <= np.sqrt(post.prior_var) * (1 + 1e-12))


# ------------------------------------------------------------- (c) calibration
def test_toy_90_percent_intervals_are_calibrated_on_draws_from_the_prior():
    """Truths drawn from the prior, data with noise, the closed-form MAP: the 90 % intervals
    contain the truth for 85–95 % of the 40 × 30 parameters."""
    G, Q, H, sigma = _toy()
    rng = np.random.default_rng(7)
    Lq = np.linalg.cholesky(Q.toarray())  # Q = Lq Lqᵀ: m = Lq⁻ᵀ z has covariance Q⁻¹
    cov = np.linalg.inv(H + Q.toarray())
    hits = []
    for s in range(30):
        m_true = linalg.solve_triangular(Lq.T, rng.standard_normal(40), lower=False)
        d = G @ m_true + sigma * rng.standard_normal(G.shape[0])
        m_map = cov @ (G.T @ d) / sigma ** 2
        post = lowrank_posterior(lambda X: H @ X, Q, m_map, rank=12, oversampling=5, seed=s)
        lo, hi = post.interval_log(0.9)
        hits.append((lo <= m_true) & (m_true <= hi))
    frac = float(np.mean(hits))
    assert 0.85 <= frac <= 0.95, frac


# ------------------------------------------------------------- (d) GN vs finite difference
def test_gn_hessian_product_is_the_derivative_of_the_adjoint_gradient(case, rng):
    """At zero residual (target = the model's own motion) the misfit's Hessian is the
    Gauss–Newton one: ``H v`` equals the central difference of the adjoint gradient
    ``(g(θ + h v) − g(θ − h v)) / 2h`` (h = 1e-4, voxel parameters, linear kinematics) to
    1e-5 relative (2-norm); the tangent and its adjoint pass the dot-product test."""
    obj = ModulusObjective(case.problem, case.u_target, case.weight, rtol=1e-12)
    theta = obj.theta_of(case.E_true)
    u0 = obj.displacement(theta)
    obj = ModulusObjective(case.problem, u0, case.weight, rtol=1e-12)
    v = rng.standard_normal(obj.n)
    obj.linearise(theta)
    hv = obj.gn_hessian_product(v)
    y = rng.standard_normal((obj.n, 3))
    lhs, rhs = float(np.sum(obj.tangent(v) * y)), float(np.dot(v, obj.tangent_adjoint(y)))
    assert abs(lhs - rhs) <= 1e-8 * max(abs(lhs), abs(rhs))
    h = 1e-4
    gp = obj.misfit(theta + h * v)[1]
    gm = obj.misfit(theta - h * v)[1]
    fd = (gp - gm) / (2 * h)
    assert np.linalg.norm(hv - fd) <= 1e-5 * np.linalg.norm(hv)


def test_tangent_products_need_a_linearised_state(case):
    obj = ModulusObjective(case.problem, case.u_target, case.weight)
    with pytest.raises(InputError, match="linearise"):
        obj.tangent(np.zeros(obj.n))


# ------------------------------------------------------------- maps, points, summary
def test_maps_intervals_and_point_spread_on_the_grid(case, block_post):
    """``std_logE`` and the interval are grid maps, NaN outside the mask; E* lies inside its
    interval; the point-spread of a voxel is the column of its block; a world point gives the
    same column as its voxel; as_dict is JSON-ready."""
    import json

    sd = block_post.std_logE
    assert sd.shape == case.mask.shape
    assert np.all(np.isnan(sd[~case.mask])) and np.all(sd[case.mask] > 0)
    lo, hi = block_post.interval(0.9)
    E = case.E_true[case.mask]
    Em = np.exp(block_post.m_map[block_post.groups])
    assert np.all(lo[case.mask] < Em) and np.all(Em < hi[case.mask])
    assert np.all(np.isnan(lo[~case.mask]))
    assert np.all(np.isfinite(E))
    vox = tuple(int(a) for a in np.argwhere(case.mask)[len(E) // 2])
    ps = block_post.point_spread(vox)
    j = block_post.parameter_of(voxel=vox)
    assert block_post.groups[np.flatnonzero(case.mask.ravel()) == np.ravel_multi_index(
        vox, case.mask.shape)][0] == j
    col = block_post.point_spread(parameter=j)
    np.testing.assert_array_equal(ps, col)
    assert np.all(np.isnan(ps[~case.mask])) and np.all(np.isfinite(ps[case.mask]))
    world = case.problem.grid.world_from_index(np.array(vox[::-1], float))
    np.testing.assert_array_equal(block_post.point_spread(world_mm=world), ps)
    d = json.loads(json.dumps(block_post.as_dict()))
    assert d["n_parameters"] == 31 and d["rank"] == 5 and d["diag_method"] == "exact"
    assert d["noise"]["sigma_mm"] == NOISE and d["noise"]["rule"] == "given"


def test_auto_weight_gives_the_noise_model(case):
    """An estimate whose β came from the ``"auto"`` rule implies σ = s √β."""
    est = _estimate(case, rule="MAP: beta = sigma^2 / s^2 ...", beta=0.04)
    post = posterior(case.problem, est, weight=case.weight, rank=2, oversampling=2)
    assert post.info["noise"]["sigma_mm"] == pytest.approx(0.02)


def test_probing_diagonal_agrees_with_the_exact_one(monkeypatch):
    """Above EXACT_DIAG_MAX the prior diagonal is the deflated probing estimate: within 10 %
    of the exact diagonal on a 3-D block of 8×8×8 parameters."""
    mask = np.ones((8, 8, 8), bool)
    from voxlung.inverse.regularise import neighbour_pairs

    pairs = neighbour_pairs(mask, (1.0, 1.0, 1.0))
    Q = laplace_prior_precision(np.arange(512), pairs, 512, coupling=25.0)
    exact = np.diag(np.linalg.inv(Q.toarray()))
    monkeypatch.setattr(unc, "EXACT_DIAG_MAX", 100)
    post = lowrank_posterior(lambda X: np.zeros_like(X), Q, np.zeros(512), rank=2,
                             oversampling=0)
    assert post.diag_method.startswith("deflated-probing")
    np.testing.assert_allclose(post.prior_var, exact, rtol=0.1)


# ------------------------------------------------------------- (e) bad input
def test_bad_rank_memory_prior_and_point_are_named_errors(case, block_post):
    est = _estimate(case)
    kw = dict(weight=case.weight, noise_mm=NOISE)
    for rank in (32, 0, 2.5):
        with pytest.raises(RankError, match=r"\[1, 31\]"):
            posterior(case.problem, est, rank=rank, **kw)
    with pytest.raises(RankError, match="GiB"):
        posterior(case.problem, est, rank=5, max_memory_bytes=1000, **kw)
    with pytest.raises(RankError, match="oversampling"):
        posterior(case.problem, est, rank=5, oversampling=-1, **kw)
    for sd in (0.0, -1.0, np.nan):
        with pytest.raises(PriorVarianceError, match="prior_mean_sd"):
            posterior(case.problem, est, rank=5, prior_mean_sd=sd, **kw)
    with pytest.raises(PriorVarianceError, match="noise_mm"):
        posterior(case.problem, est, rank=5, weight=case.weight, noise_mm=0.0)
    with pytest.raises(PriorVarianceError, match="coupling"):
        laplace_prior_precision(np.arange(3), (np.array([0]), np.array([1]), np.ones(1)), 3,
                                coupling=-1.0)
    Qbad = sparse.diags([1.0, 0.0, 1.0])
    with pytest.raises(PriorVarianceError, match="positive diagonal"):
        lowrank_posterior(lambda X: X, Qbad, np.zeros(3), rank=1)
    Qindef = sparse.csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(PriorVarianceError, match="positive definite"):
        lowrank_posterior(lambda X: X, Qindef, np.zeros(2), rank=1)
    outside = tuple(int(a) for a in np.argwhere(~case.mask)[0])
    with pytest.raises(ResolutionPointError, match="outside the estimated mask"):
        block_post.point_spread(outside)
    with pytest.raises(ResolutionPointError, match="outside the grid"):
        block_post.point_spread((100, 0, 0))
    with pytest.raises(ResolutionPointError, match="outside the grid"):
        block_post.point_spread(world_mm=(1e4, 0.0, 0.0))
    with pytest.raises(InputError, match="level"):
        block_post.interval(1.5)
    for cls in (RankError, PriorVarianceError, ResolutionPointError):
        assert issubclass(cls, InputError)


# ------------------------------------------------------------- (f) sd against the actual error
def test_posterior_sd_ranks_the_actual_error_per_lung_third():
    """Issue 26: the regions where E* is less certain are those where it is further off. On
    the gradient-nodule case (log-linear 4 kPa → 0.5 kPa, a 5× nodule, data from the 2×
    finer lattice, 0.2 mm noise) E* by the default stages and the auto weight, the posterior
    at rank 20 + 10: per lung third (6 regions) the median posterior sd of log E and the
    median |log(E*/E_true)| have Spearman ≥ 0.5 (measured 0.77; with means at rank 40 on
    noise seeds 2–4: 0.77, 0.77, 0.89). Per block of 4 voxels it is 0.28–0.44 and per voxel
    about 0.2 (seeds 1–4), and on the
    two-regions case (a 3× jump the H¹ prior smooths) it is negative (-0.54): there the
    error is the regulariser's bias, which a Laplace sd does not measure."""
    import warnings

    from scipy import stats

    from voxlung.inverse import estimate_modulus

    c = make_inverse_case("gradient-nodule", shape=SMALL, noise_mm=0.2, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_modulus(c.problem, c.u_target, weight=c.weight, regions=c.regions,
                               maxiter=30, progress=False)
    post = posterior(c.problem, est, weight=c.weight, rank=20, oversampling=10,
                     regions=c.regions)
    m = c.mask
    err = np.abs(np.log(est.E[m] / c.E_true[m]))
    sd = post.std_logE[m]
    lung = ndimage.label(m)[0][m] - 1
    z = c.problem.grid.world_from_index(np.argwhere(m)[:, ::-1].astype(float))[:, 2]
    third = np.digitize(z, np.quantile(z, [1 / 3, 2 / 3]))
    region = 3 * lung + third
    assert np.bincount(region).size == 6 and np.all(np.bincount(region) > 20)
    s6 = [np.median(sd[region == r]) for r in range(6)]
    e6 = [np.median(err[region == r]) for r in range(6)]
    rho = stats.spearmanr(s6, e6)[0]
    assert rho >= 0.5, (rho, s6, e6)


def test_the_not_identifiable_rule_on_a_toy_with_known_answers():
    """Independent unit-variance priors, data (σ = 0.1) on the first 10 of 40 parameters
    only: those have resolution λ/(1+λ) > 0.9 and sd far below the prior's (identifiable),
    the other 30 keep the prior's sd and resolution 0 (not identifiable); the summary's
    fractions count them (30/40) and name the rule's constants."""
    rng = np.random.default_rng(3)
    G = np.zeros((10, 40))
    G[:, :10] = np.eye(10) + 0.1 * rng.standard_normal((10, 10))
    H = G.T @ G / 0.1 ** 2
    post = lowrank_posterior(lambda X: H @ X, sparse.identity(40, format="csr"), np.zeros(40),
                             rank=10, oversampling=5)
    res, ratio = post.resolution, post.std / post.prior_std
    exact = np.diag(np.linalg.inv(H + np.eye(40)) @ H)
    np.testing.assert_allclose(res, exact, atol=1e-9)
    assert np.all(res[:10] > 0.9) and np.all(ratio[:10] < 0.5)
    assert np.all(res[10:] < 1e-9) and np.allclose(ratio[10:], 1.0)
    bad = unc.not_identifiable(post)
    assert not bad[:10].any() and bad[10:].all()
    d = post.as_dict()
    assert d["not_identifiable_parameter_fraction"] == pytest.approx(0.75)
    assert d["unconstrained_parameter_fraction"] == pytest.approx(0.75)
    assert str(unc.NONIDENTIFIABLE_SD_RATIO) in d["not_identifiable_rule"]
    assert str(unc.NONIDENTIFIABLE_RESOLUTION) in d["not_identifiable_rule"]
    assert sum(res) == pytest.approx(post.data_determined, rel=1e-9)


def test_scale_resolution_is_the_row_of_r_summed_over_the_box(case, block_post):
    """:meth:`Posterior.scale_resolution` against a brute-force twin: the dense resolution
    matrix ``R = V D Vᵀ Γ_pr⁻¹`` and, for each mask voxel, the box of
    ``2 round(s / 2h) + 1`` voxels around it, each parameter ``k`` counted by the share of
    its voxels inside; averaged over the voxels of each parameter. A box holding the whole
    mask gives the row sums of R."""
    post = block_post
    d = post.eigenvalues / (1.0 + post.eigenvalues)
    V = post.eigenvectors
    R = V @ (d[:, None] * np.asarray(post.prior_precision @ V).T)  # (p, p)
    idx = np.argwhere(case.mask)
    g = post.groups
    count = np.bincount(g).astype(float)
    h = np.asarray(case.problem.grid.spacing, float)[::-1]
    for scale in (10.0, 20.0):
        half = np.array([round(scale / (2 * hi)) for hi in h])
        acc = np.zeros(g.size)
        for v, (pos, j) in enumerate(zip(idx, g, strict=True)):
            inside = np.all(np.abs(idx - pos) <= half, axis=1)
            share = np.bincount(g[inside], minlength=count.size) / count
            acc[v] = R[j] @ share
        want = np.bincount(g, weights=acc) / count
        np.testing.assert_allclose(post.scale_resolution(scale), want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(post.scale_resolution(1e4), R.sum(axis=1), rtol=1e-10,
                               atol=1e-12)
    # the rule judges resolution at the scale on a grid, not by the diagonal
    assert "20 mm" in unc.identifiability_summary(post)["rule"]
    np.testing.assert_array_equal(
        unc.not_identifiable(post),
        (post.std >= unc.NONIDENTIFIABLE_SD_RATIO * post.prior_std)
        | (post.scale_resolution() < unc.NONIDENTIFIABLE_SCALE_RESOLUTION))
