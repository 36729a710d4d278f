"""Spectral Tikhonov fusion (voxlung.fusion): exact solves, limits, transfer function, α rules.

Notation: ``g = f − u_model``, ``d = u_dir − u_model``; the Euler–Lagrange equation is
``(ατ² + 1 − βΔ_h − γ∇_h∇_h·) g = ατ² d`` on the lattice with mirror (Neumann) box faces
(the normal component mirrored oddly when γ > 0).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from voxlung.cases.fusion import make_fusion_case
from voxlung.errors import ConvergenceError, InputError
from voxlung.fusion import fuse
from voxlung.grid import VoxelGrid
from voxlung.io.jsonio import to_json

SPACING = (0.9, 1.3, 2.5)  # (x, y, z) mm: anisotropic on purpose


# ---------------------------------------------------------------- dense reference (independent)
def _lap1d(n: int, h: float, odd: bool) -> sp.csr_matrix:
    """−d²/dx² with a mirror ghost (g[−1] = ±g[0], g[n] = ±g[n−1])."""
    main = np.full(n, 2.0)
    main[0] += -1.0 if not odd else 1.0
    main[-1] += -1.0 if not odd else 1.0
    return sp.diags([main, -np.ones(n - 1), -np.ones(n - 1)], [0, 1, -1]) / h**2


def _cdiff1d(n: int, h: float) -> sp.csr_matrix:
    """Central difference with an odd ghost (g[−1] = −g[0], g[n] = −g[n−1])."""
    D = sp.lil_matrix((n, n))
    for i in range(n):
        if i + 1 < n:
            D[i, i + 1] += 1.0
        else:
            D[i, i] -= 1.0
        if i - 1 >= 0:
            D[i, i - 1] -= 1.0
        else:
            D[i, i] += 1.0
    return D.tocsr() / (2.0 * h)


def _kron_axis(op1d, axis, shape):
    mats = [sp.identity(n) for n in shape]
    mats[axis] = op1d
    return sp.kron(sp.kron(mats[0], mats[1]), mats[2]).tocsr()


def _dense_fusion(u_model, u_dir, grid, alpha, beta, tau2=None, gamma=0.0):
    """Assemble the operator as a sparse matrix and solve it directly (comp-first unknowns)."""
    shape, (hz, hy, hx) = grid.shape, grid.spacing_zyx
    n = grid.size
    hs = (hz, hy, hx)
    comp_axis = (2, 1, 0)
    w = alpha * (np.ones(n) if tau2 is None else tau2.ravel())
    blocks, divs = [], []
    for c in range(3):
        L = sum(_kron_axis(_lap1d(shape[a], hs[a], gamma > 0 and a == comp_axis[c]), a, shape)
                for a in range(3))
        blocks.append(sp.diags(1.0 + w) + beta * L)
        divs.append(_kron_axis(_cdiff1d(shape[comp_axis[c]], hs[comp_axis[c]]),
                               comp_axis[c], shape))
    A = sp.block_diag(blocks).tocsr()
    if gamma > 0:
        G = sp.hstack(divs).tocsr()
        A = A + gamma * (G.T @ G)
    d = np.concatenate([(u_dir[..., c] - u_model[..., c]).ravel() for c in range(3)])
    g = spla.spsolve(A.tocsc(), np.tile(w, 3) * d)
    return u_model + np.stack([g[c * n:(c + 1) * n].reshape(shape) for c in range(3)], axis=-1)


@pytest.fixture(scope="module")
def case12():
    return make_fusion_case((12, 12, 12), spacing=SPACING, noise_mm=0.5, seed=3)


def _ball_tau(shape, radius_frac=0.3, outside=0.1):
    z, y, x = np.indices(shape)
    c = [(n - 1) / 2 for n in shape]
    r2 = ((z - c[0]) / shape[0]) ** 2 + ((y - c[1]) / shape[1]) ** 2 + ((x - c[2]) / shape[2]) ** 2
    tau = np.full(shape, outside)
    tau[r2 < radius_frac**2] = 1.0
    return tau


# ---------------------------------------------------------------- exactness
@pytest.mark.parametrize("gamma", [0.0, 3.0])
def test_spectral_equals_dense_solve(case12, gamma):
    """τ ≡ 1 on a 12³ anisotropic grid: the DCT (γ = 0) or mixed DST/DCT 3×3-block (γ > 0)
    solve equals the sparse direct solve of the discrete Euler–Lagrange system within 1e-10."""
    c = case12
    r = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=2.0, beta=3.0, divergence=gamma)
    ref = _dense_fusion(c.u_model, c.u_dir, c.grid, 2.0, 3.0, gamma=gamma)
    assert r.method == "spectral" and r.iterations == 0
    assert np.max(np.abs(r.f - ref)) < 1e-10


@pytest.mark.parametrize("gamma", [0.0, 3.0])
def test_cg_with_spatial_tau_equals_dense_solve(case12, gamma):
    """Spatial τ (ball of 1, 0.1 outside): preconditioned CG at rtol 1e-13 equals the dense
    solve of ``(ατ² + 1 − βΔ_h − γ∇∇·) g = ατ² d`` within 1e-10."""
    c = case12
    tau = _ball_tau(c.grid.shape)
    r = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=5.0, beta=2.0, tau=tau, divergence=gamma,
             rtol=1e-13)
    ref = _dense_fusion(c.u_model, c.u_dir, c.grid, 5.0, 2.0, tau2=tau**2, gamma=gamma)
    assert r.method == "cg" and r.iterations > 1
    assert np.max(np.abs(r.f - ref)) < 1e-10


def test_periodic_fft_would_not_solve_the_neumann_problem(case12):
    """Why the DCT: the same per-mode division with a periodic FFT (wrap-around) differs from
    the dense Neumann solve by far more than 1e-10, while the DCT matches it (test above)."""
    c = case12
    alpha, beta = 2.0, 3.0
    ref = _dense_fusion(c.u_model, c.u_dir, c.grid, alpha, beta)
    lam = 0.0
    for a, (n, h) in enumerate(zip(c.grid.shape, c.grid.spacing_zyx, strict=True)):
        k = np.fft.fftfreq(n) * n
        shp = [1, 1, 1]
        shp[a] = n
        lam = lam + ((4 / h**2) * np.sin(np.pi * k / n) ** 2).reshape(shp)
    d = c.u_dir - c.u_model
    g = np.fft.ifftn(np.fft.fftn(d, axes=(0, 1, 2)) * (alpha / (1 + alpha + beta * lam))[..., None],
                     axes=(0, 1, 2)).real
    assert np.max(np.abs(c.u_model + g - ref)) > 1e-3


def test_cg_matches_spectral_for_constant_tau(case12):
    """τ ≡ 0.5 is a constant coefficient (α τ² = α/4): CG and the spectral solve agree."""
    c = case12
    tau = np.full(c.grid.shape, 0.5)
    a = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=4.0, beta=1.0, tau=tau)
    b = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=1.0, beta=1.0)
    cg = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=1.0, beta=1.0, method="cg", rtol=1e-13)
    assert a.method == "spectral"
    assert np.max(np.abs(a.f - b.f)) < 1e-12
    assert np.max(np.abs(cg.f - b.f)) < 1e-10 and cg.iterations <= 1


def test_float32_spectral_close_to_float64(case12):
    """dtype=float32 (memory option) agrees with float64 to single precision."""
    c = case12
    a = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=2.0, beta=3.0)
    b = fuse(c.u_model.astype(np.float32), c.u_dir.astype(np.float32), grid=c.grid, alpha=2.0,
             beta=3.0, dtype=np.float32)
    assert b.f.dtype == np.float32
    assert np.max(np.abs(a.f - b.f)) < 1e-4 * np.max(np.abs(a.f))


# ---------------------------------------------------------------- limits and transfer function
def test_alpha_limits(case12):
    """α → 0: f = u_model (the data carry no weight); α → ∞: f = u_dir wherever τ = 1
    (τ ≡ 1, and a masked τ: 1 in a ball, 0 outside). Errors O(α) and O(1/α)."""
    c = case12
    scale = np.max(np.abs(c.u_dir - c.u_model))
    f0 = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=1e-12, beta=2.0).f
    assert np.max(np.abs(f0 - c.u_model)) < 1e-10 * scale
    finf = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=1e12, beta=2.0).f
    assert np.max(np.abs(finf - c.u_dir)) < 1e-8 * scale
    ball = _ball_tau(c.grid.shape, outside=0.0) == 1.0
    fm = fuse(c.u_model, c.u_dir, grid=c.grid, alpha=1e10, beta=2.0, mask=ball, rtol=1e-14,
              maxiter=500).f
    assert np.max(np.abs(fm - c.u_dir)[ball]) < 1e-6 * scale
    assert np.max(np.abs(fm - c.u_dir)[~ball]) > 1e-2 * scale  # outside: smooth continuation


@pytest.mark.parametrize("k", [(0, 0, 0), (1, 0, 0), (0, 3, 0), (2, 5, 7), (11, 11, 11)])
def test_each_cosine_mode_damped_by_transfer_function(k):
    """d = a DCT-II mode ``cos(π k_z (i+½)/N_z) cos(π k_y (j+½)/N_y) cos(π k_x (l+½)/N_x)`` in
    one component: g = α/(1 + α + βλ_k) d exactly, with
    ``λ_k = Σ_a (4/h_a²) sin²(π k_a/(2N_a))`` (anisotropic spacing)."""
    shape = (12, 14, 16)
    grid = VoxelGrid(shape, spacing=SPACING)
    alpha, beta = 3.0, 2.5
    mode = 1.0
    lam = 0.0
    for a, (n, h) in enumerate(zip(shape, grid.spacing_zyx, strict=True)):
        i = np.arange(n)
        shp = [1, 1, 1]
        shp[a] = n
        mode = mode * np.cos(np.pi * k[a] * (i + 0.5) / n).reshape(shp)
        lam += 4 / h**2 * np.sin(np.pi * k[a] / (2 * n)) ** 2
    u_model = np.zeros(shape + (3,))
    u_dir = np.zeros(shape + (3,))
    u_dir[..., 1] = mode
    f = fuse(u_model, u_dir, grid=grid, alpha=alpha, beta=beta).f
    assert np.max(np.abs(f[..., 1] - alpha / (1 + alpha + beta * lam) * mode)) < 1e-12
    assert np.max(np.abs(f[..., [0, 2]])) < 1e-12


def test_cg_iterations_bounded_for_masked_tau():
    """τ = 1 in a ball, 0.1 outside, on 32³ (anisotropic): the spectral preconditioner shifted
    by α·q₁₀(τ²) keeps CG to rtol 1e-8 under 25 iterations for α ≤ 10 and 1000 and under 35 at
    the worst α = 100 (a constant shift leaves a condition number ~ (1 + α)/(1 + 0.01 α))."""
    case = make_fusion_case((32, 32, 32), spacing=SPACING, seed=1)
    tau = _ball_tau(case.grid.shape)
    for alpha, bound in ((0.1, 25), (1.0, 25), (10.0, 25), (100.0, 35), (1000.0, 25)):
        r = fuse(case.u_model, case.u_dir, grid=case.grid, alpha=alpha, beta=4.0, tau=tau)
        assert r.iterations < bound, (alpha, r.iterations)
        assert r.residual_history[-1] <= 1e-8


def test_cg_iteration_bound_raises_convergence_error(case12):
    """maxiter too small for rtol: ConvergenceError carrying the residual history."""
    c = case12
    with pytest.raises(ConvergenceError) as e:
        fuse(c.u_model, c.u_dir, grid=c.grid, alpha=100.0, beta=2.0, tau=_ball_tau(c.grid.shape),
             maxiter=2, rtol=1e-12)
    assert len(e.value.history) == 2


# ---------------------------------------------------------------- α rules
@pytest.fixture(scope="module")
def synthetic32():
    """u_model = truth + smooth bias (2 mm), u_dir = truth + white noise σ = 1 mm."""
    case = make_fusion_case((32, 32, 32), spacing=(1.0, 1.2, 2.0), noise_mm=1.0, seed=0)
    beta = 16.0
    alphas = np.logspace(-1, 2.5, 43)
    err = [np.sqrt(np.mean((fuse(case.u_model, case.u_dir, grid=case.grid, alpha=a,
                                 beta=beta).f - case.truth) ** 2)) for a in alphas]
    return case, beta, float(alphas[int(np.argmin(err))]), float(min(err))


@pytest.mark.parametrize("rule", ["gcv", "discrepancy"])
def test_alpha_rule_near_error_optimal_alpha(synthetic32, rule):
    """GCV and the discrepancy principle (σ known) pick α within a factor 3 of the α that
    minimises the true RMS error ‖f − truth‖, and the fused field beats both inputs."""
    case, beta, a_opt, e_opt = synthetic32
    r = fuse(case.u_model, case.u_dir, grid=case.grid, alpha="auto", beta=beta, alpha_rule=rule,
             noise_mm=case.noise_mm)
    assert r.alpha_rule == rule
    assert a_opt / 3 <= r.alpha <= 3 * a_opt, (r.alpha, a_opt)
    err = np.sqrt(np.mean((r.f - case.truth) ** 2))
    for u in (case.u_model, case.u_dir):
        assert err < np.sqrt(np.mean((u - case.truth) ** 2))
    curve = r.curve
    assert len(curve["alpha"]) == len(curve["residual_norm"]) == len(curve["seminorm"])
    assert np.all(np.diff(curve["residual_norm"]) <= 1e-9)  # residual falls as α grows
    assert np.all(np.diff(curve["seminorm"]) >= -1e-9)      # the correction grows
    if rule == "discrepancy":
        assert curve["bracketed"]
        assert abs(curve["chosen"]["residual_norm"] - curve["target"]) < 1e-3 * curve["target"]


def test_gcv_curve_matches_definition(case12):
    """The analytic per-mode GCV equals ``n ‖d − g‖² / (n − tr H)²`` with ``tr H`` from the
    dense influence matrix's diagonal probed by unit vectors (small grid, γ = 0 and γ > 0)."""
    grid = VoxelGrid((4, 3, 5), spacing=SPACING)
    rng = np.random.default_rng(0)
    um, ud = rng.normal(size=grid.shape + (3,)), rng.normal(size=grid.shape + (3,))
    n = 3 * grid.size
    for gamma in (0.0, 2.0):
        r = fuse(um, ud, grid=grid, alpha="auto", beta=1.5, divergence=gamma, alpha_rule="gcv",
                 alphas=[0.5, 1.0, 2.0])
        a = r.curve["alpha"][1]
        trace = 0.0
        for i in range(n):
            e = np.zeros(n)
            e[i] = 1.0
            trace += fuse(np.zeros_like(um), e.reshape(grid.shape + (3,)), grid=grid, alpha=a,
                          beta=1.5, divergence=gamma).f.ravel()[i]
        f = fuse(um, ud, grid=grid, alpha=a, beta=1.5, divergence=gamma).f
        res2 = np.sum((ud - f) ** 2)
        assert r.curve["gcv"][1] == pytest.approx(n * res2 / (n - trace) ** 2, rel=1e-10)
        assert r.curve["residual_norm"][1] == pytest.approx(np.sqrt(res2), rel=1e-10)


def test_lcurve_and_spatial_tau_rules(case12):
    """Spatial τ: the L-curve and discrepancy rules run by CG solves and report their curves;
    GCV is refused (its trace is not analytic there)."""
    c = case12
    tau = _ball_tau(c.grid.shape)
    r = fuse(c.u_model, c.u_dir, grid=c.grid, alpha="auto", beta=2.0, tau=tau,
             alphas=np.logspace(-1, 2, 7))
    assert r.alpha_rule == "lcurve" and r.method == "cg" and r.alpha in r.curve["alpha"]
    r = fuse(c.u_model, c.u_dir, grid=c.grid, alpha="auto", beta=2.0, tau=tau,
             noise_mm=c.noise_mm, alphas=np.logspace(-2, 3, 6))
    assert r.alpha_rule == "discrepancy" and r.curve["bracketed"]
    assert r.curve["chosen"]["residual_norm"] == pytest.approx(r.curve["target"], rel=1e-3)
    doc = json.loads(to_json(r.as_dict()))  # strict JSON a report can plot
    assert doc["curve"]["alpha"] == list(np.logspace(-2, 3, 6)) and doc["iterations"] > 0
    with pytest.raises(InputError, match="gcv"):
        fuse(c.u_model, c.u_dir, grid=c.grid, alpha="auto", beta=2.0, tau=tau, alpha_rule="gcv")


def test_curve_rtol_is_the_alpha_curves_tolerance(case12):
    """Spatial τ, ``alpha="auto"``: the curve's CG solves run to ``curve_rtol`` (default 1e-5,
    whatever the final ``rtol``); the final solve to ``rtol``. A looser curve moves the chosen
    α a little, the default and an explicit 1e-5 agree to the bit."""
    c = case12
    tau = _ball_tau(c.grid.shape)
    kw = dict(grid=c.grid, alpha="auto", beta=2.0, tau=tau, alphas=np.logspace(-1, 2, 7))
    a = fuse(c.u_model, c.u_dir, rtol=1e-6, **kw)
    b = fuse(c.u_model, c.u_dir, rtol=1e-6, curve_rtol=1e-5, **kw)
    loose = fuse(c.u_model, c.u_dir, rtol=1e-6, curve_rtol=1e-1, **kw)
    assert a.alpha == b.alpha and np.array_equal(a.f, b.f)
    assert a.curve["seminorm"] == b.curve["seminorm"]
    assert loose.curve["seminorm"] != a.curve["seminorm"]
    assert loose.residual_history[-1] <= 1e-6


# ---------------------------------------------------------------- bad input
def _bad(case12, **kw):
    c = case12
    args = dict(u_model=c.u_model, u_dir=c.u_dir, grid=c.grid, alpha=1.0, beta=1.0)
    args.update(kw)
    um, ud = args.pop("u_model"), args.pop("u_dir")
    return lambda: fuse(um, ud, **args)


@pytest.mark.parametrize("kw, match", [
    ({"u_dir": np.zeros((12, 12, 11, 3))}, "u_dir has shape"),
    ({"u_model": np.zeros((12, 12, 12))}, "not a vector field"),
    ({"u_model": np.zeros((12, 12, 12, 2))}, "not a vector field"),
    ({"alpha": -1.0}, "alpha"),
    ({"alpha": float("nan")}, "alpha"),
    ({"alpha": "big"}, "alpha"),
    ({"beta": -0.5}, "beta"),
    ({"tau": np.zeros((12, 12, 12))}, "zero everywhere"),
    ({"tau": np.full((12, 12, 12), 1.5)}, r"\[0, 1\]"),
    ({"tau": np.full((12, 12, 12), -0.1)}, r"\[0, 1\]"),
    ({"tau": np.ones((12, 12))}, "tau has shape"),
    ({"alpha": "auto", "alpha_rule": "discrepancy"}, "noise_mm"),
    ({"alpha": "auto", "alpha_rule": "magic"}, "alpha_rule"),
    ({"method": "spectral", "tau": np.linspace(0.1, 1, 12**3).reshape(12, 12, 12)}, "constant"),
    ({"dir_grid": VoxelGrid((12, 12, 12), spacing=1.0)}, "another grid"),
    ({"mask": np.zeros((12, 12, 12), bool)}, "mask is empty"),
    ({"curve_rtol": 0.0}, "curve_rtol"),
    ({"curve_rtol": 1.0}, "curve_rtol"),
    ({"curve_rtol": float("nan")}, "curve_rtol"),
    ({"curve_rtol": "loose"}, "curve_rtol"),
])
def test_bad_input_named(case12, kw, match):
    """Each bad input raises InputError naming the problem."""
    with pytest.raises(InputError, match=match):
        _bad(case12, **kw)()


def test_nan_in_field_named(case12):
    """A NaN in u_dir is refused with its count."""
    ud = case12.u_dir.copy()
    ud[3, 4, 5, 1] = np.nan
    with pytest.raises(InputError, match="u_dir holds 1 NaN"):
        _bad(case12, u_dir=ud)()


@pytest.mark.parametrize("buf_dtype", [np.float64, np.float32])
def test_fusion_kernels_match_numpy_twins(buf_dtype):
    """Each numba pass of the τ-constant solve (difference into the component-first buffer,
    add-back, mode power, the α-curve sums) equals its NumPy twin on a random 5×6×7 lattice
    (elementwise passes exactly, sums to 1e-12 relative)."""
    from voxlung.kernels import fusion as kf

    rng = np.random.default_rng(4)
    shape = (5, 6, 7)
    ud, um = rng.standard_normal((2,) + shape + (3,))
    got = kf.difference_cf(ud, um, np.empty((3,) + shape, dtype=buf_dtype))
    ref = kf.difference_cf_ref(ud, um, np.empty((3,) + shape, dtype=buf_dtype))
    assert np.array_equal(got, ref) and not np.array_equal(got[0], got[1])
    got_f = kf.add_back(um, got, np.empty(shape + (3,), dtype=buf_dtype))
    ref_f = kf.add_back_ref(um, ref, np.empty(shape + (3,), dtype=buf_dtype))
    assert np.array_equal(got_f, ref_f)
    np.testing.assert_allclose(got_f, ud.astype(buf_dtype), rtol=1e-6 if buf_dtype is np.float32
                               else 1e-13, atol=1e-6)
    w = [rng.uniform(0.5, 1.5, n) for n in shape]
    p = kf.mode_power(got, *w, np.empty(shape))
    p_ref = kf.mode_power_ref(ref, *w, np.empty(shape))
    np.testing.assert_allclose(p, p_ref, rtol=1e-14)
    eig = [np.sort(rng.uniform(0.0, 4.0, n)) for n in shape]
    for round32 in (False, True):
        for a, beta in ((0.3, 4.0), (50.0, 0.0), (1e-3, 16.0)):
            s = kf.curve_sums(p, *eig, a, beta, round32)
            s_ref = kf.curve_sums_ref(p, *eig, a, beta, round32)
            np.testing.assert_allclose(s, s_ref, rtol=1e-12)
            assert np.all(s > 0)
