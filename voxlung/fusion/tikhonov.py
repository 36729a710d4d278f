"""The public :func:`fuse`: checks, the choice of α, the final solve (see :mod:`voxlung.fusion`).

:func:`fuse` reads as its three steps: :func:`_checked` turns the arguments into one
:class:`_Inputs` (every check before any transform is planned), :func:`_auto_alpha` builds
the α curve of ``alpha="auto"`` (:mod:`~voxlung.fusion.alpha`) and :func:`_final_solve`
solves at the chosen α — exactly per mode (:mod:`~voxlung.fusion.spectral`) or by CG
(:mod:`~voxlung.fusion.cg`) — and returns the :class:`FusionResult`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.fusion.alpha import (
    alpha_grid,
    choose_alpha,
    discrepancy_target,
    pick_alpha_rule,
)
from voxlung.fusion.cg import CGCurve, cg_solve
from voxlung.fusion.spectral import (
    SpectralBasis,
    SpectralCurve,
    forward_difference,
    spectral_basis,
    spectral_finish,
    spectral_fuse,
)
from voxlung.grid import VoxelGrid

__all__ = ["fuse", "FusionResult"]

#: the range of ``curve_rtol``: open interval
CURVE_RTOL_RANGE = (0.0, 1.0)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused displacement and how it was obtained.

    Attributes
    ----------
    f : ndarray, shape ``grid.shape + (3,)``
        Fused displacement (mm, LPS components ``(x, y, z)`` last).
    alpha : float
        Data weight α used (dimensionless).
    beta : float
        Smoothness weight β (mm²).
    divergence : float
        Divergence weight γ (mm²).
    method : str
        ``"spectral"`` (exact per-mode solve) or ``"cg"`` (preconditioned CG).
    iterations : int
        CG iterations of the final solve (0 for the spectral solve).
    residual_history : tuple of float
        Relative residual ``‖r‖/‖b‖`` per CG iteration of the final solve.
    alpha_rule : str or None
        ``"gcv"``, ``"discrepancy"``, ``"lcurve"`` when α was chosen automatically, else None.
    curve : dict or None
        The α curve of the rule: ``alpha`` (grid), ``residual_norm`` (mm, ``‖τ(u_dir − f)‖``),
        ``seminorm`` (mm, ``(‖g‖² + β‖∇g‖² + γ‖∇·g‖²)^½``), ``gcv`` (mm², where computed), the
        ``target`` of the discrepancy rule and the chosen point; lists, ready to plot.
    boundary : str
        The boundary handling used (see the module docstring).
    """

    f: np.ndarray = field(repr=False)
    alpha: float
    beta: float
    divergence: float
    method: str
    iterations: int = 0
    residual_history: tuple = ()
    alpha_rule: str | None = None
    curve: dict | None = field(default=None, repr=False)
    boundary: str = ""
    preconditioner_alpha: float | None = None

    def as_dict(self) -> dict:
        """JSON-ready summary (everything but the field)."""
        return {"alpha": self.alpha, "beta": self.beta, "divergence": self.divergence,
                "method": self.method, "iterations": self.iterations,
                "residual_history": list(self.residual_history), "alpha_rule": self.alpha_rule,
                "curve": self.curve, "boundary": self.boundary,
                "preconditioner_alpha": self.preconditioner_alpha}


# ----------------------------------------------------------------------------- public
def fuse(u_model, u_dir, *, grid: VoxelGrid, alpha="auto", beta: float = 4.0, tau=None,
         mask=None, divergence: float = 0.0, noise_mm: float | None = None,
         alpha_rule: str | None = None, alphas=None, rtol: float = 1e-8,
         curve_rtol: float = 1e-5, maxiter: int = 200,
         method: str = "auto", dtype=np.float64, basis: SpectralBasis | None = None,
         threads: int = 2, model_grid: VoxelGrid | None = None,
         dir_grid: VoxelGrid | None = None) -> FusionResult:
    """Fuse a model displacement with a registration displacement (Tikhonov, DESIGN §5).

    Minimises ``α/2 ‖τ(f − u_dir)‖² + ½‖f − u_model‖² + β/2 ‖∇(f − u_model)‖²
    (+ γ/2 ‖∇·(f − u_model)‖²)`` over ``f`` on the lattice of ``grid`` (see the module
    docstring for the discretisation and the boundary).

    Parameters
    ----------
    u_model : ndarray, shape ``grid.shape + (3,)``
        Forward-model displacement ``u_model`` (mm, LPS components ``(x, y, z)`` last).
    u_dir : ndarray, shape ``grid.shape + (3,)``
        Registration (DIR) displacement ``u_dir`` (mm, same convention).
    grid : VoxelGrid
        The lattice of both fields; the gradient uses its physical (anisotropic) spacing.
    alpha : float or "auto"
        Data weight α (dimensionless: the weight of the registration relative to the model).
        ``"auto"`` chooses it by ``alpha_rule``.
    beta : float
        Smoothness weight β of the correction ``g = f − u_model`` (mm²): corrections shorter
        than about ``√β`` mm are damped.
    tau : ndarray of shape ``grid.shape``, float or None
        Registration confidence τ (dimensionless, in [0, 1]); None means τ ≡ 1.
    mask : ndarray of bool, shape ``grid.shape``, optional
        Where the registration is used at all: τ is set to 0 outside (τ = mask if ``tau`` is
        None). The regulariser acts on the whole box.
    divergence : float
        Divergence weight γ (mm²); changes the boundary of the normal components (module doc).
    noise_mm : float, optional
        Noise σ of each component of ``u_dir`` (mm), e.g. from the registration's diagnostics;
        selects the discrepancy rule ``‖τ(u_dir − f)‖² = σ² · 3 Σ τ²``.
    alpha_rule : {"gcv", "discrepancy", "lcurve"}, optional
        Rule of ``alpha="auto"``: default "discrepancy" when ``noise_mm`` is given, else "gcv"
        (τ constant; the influence-matrix trace is analytic per mode) or "lcurve" (spatial τ).
    alphas : array_like, optional
        α grid of the curve (default ``logspace(-3, 4, 29)``).
    rtol, maxiter : float, int
        CG tolerance on ``‖r‖/‖b‖`` and iteration bound (spatial τ); exceeding the bound raises
        :class:`~voxlung.errors.ConvergenceError`.
    curve_rtol : float
        CG tolerance of each solve along the α curve (``alpha="auto"`` with a spatial τ), in
        (0, 1): the rules need the curve's residual and seminorm to a few digits, not to the
        final solve's ``rtol``, which the chosen α is then solved to.
    method : {"auto", "spectral", "cg"}
        "auto": spectral when τ is constant, else CG.
    dtype : float64 or float32
        Working precision of the spectral solve (float32 halves the memory of every field
        and buffer it holds).
    basis : SpectralBasis, optional
        Plans to reuse (default: the cached :func:`spectral_basis` of ``grid``).
    threads : int
        FFTW threads.
    model_grid, dir_grid : VoxelGrid, optional
        Grids the fields came on; refused unless they equal ``grid``.

    Returns
    -------
    FusionResult

    Raises
    ------
    InputError
        Fields not vector fields on ``grid`` / on different grids, NaN in a field, α < 0 or NaN,
        β < 0, τ outside [0, 1] or all zero, ``rtol`` ≤ 0, ``curve_rtol`` outside (0, 1), an
        unknown rule, GCV asked for a spatial τ, the discrepancy rule without ``noise_mm``.
    ConvergenceError
        CG exceeded ``maxiter``.

    Notes
    -----
    Cost with τ ≡ 1 and no divergence term: three forward and three inverse 3-D DCTs of the
    field and two numba passes (the difference in, ``u_model`` back); ``alpha="auto"`` adds
    one-pass evaluations of the α curve (its grid, then the refinement between neighbours)
    on the same coefficients and no transform.
    ``benchmarks/bench_fusion.py --parts spectral`` measures it against one FFT of the field.
    """
    p = _checked(u_model, u_dir, grid=grid, alpha=alpha, beta=beta, tau=tau, mask=mask,
                 divergence=divergence, noise_mm=noise_mm, rtol=rtol, curve_rtol=curve_rtol,
                 maxiter=maxiter, method=method, dtype=dtype, basis=basis, threads=threads,
                 model_grid=model_grid, dir_grid=dir_grid)
    choice = None if p.alpha is not None else _auto_alpha(p, alpha_rule, alphas)
    return _final_solve(p, choice)


# ----------------------------------------------------------------------------- checks
@dataclass(frozen=True, eq=False)
class _Inputs:
    """The checked arguments of :func:`fuse`."""

    grid: VoxelGrid
    u_model: np.ndarray
    u_dir: np.ndarray
    alpha: float | None       # None: "auto"
    beta: float
    gamma: float
    noise_mm: float | None
    t2: float | np.ndarray | None   # τ²: None (τ ≡ 1), a constant or a spatial map
    rtol: float
    curve_rtol: float
    maxiter: int
    use_cg: bool
    dtype: np.dtype
    basis: SpectralBasis

    @property
    def spatial(self) -> bool:
        return isinstance(self.t2, np.ndarray)

    @property
    def t2c(self):
        """τ² with None read as 1."""
        return 1.0 if self.t2 is None else self.t2

    @property
    def boundary(self) -> str:
        return ("mirror (Neumann) at the box faces, DCT-II" if self.gamma == 0 else
                "tangential components mirrored, normal component odd (g·n = 0), DCT/DST-II")


def _checked(u_model, u_dir, *, grid, alpha, beta, tau, mask, divergence, noise_mm, rtol,
             curve_rtol, maxiter, method, dtype, basis, threads, model_grid,
             dir_grid) -> _Inputs:
    """Every check of :func:`fuse`, in the order of its parameters' roles, and the basis."""
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    for name, g in (("u_model", model_grid), ("u_dir", dir_grid)):
        if g is not None and not grid.same_as(g):
            raise InputError(f"{name} lives on another grid ({g!r}) than the fusion grid "
                             f"({grid!r}); resample it onto one grid first")
    u_model = _check_field(u_model, grid, "u_model")
    u_dir = _check_field(u_dir, grid, "u_dir")
    beta = _check_number(beta, "beta", "mm²")
    gamma = _check_number(divergence, "divergence", "mm²")
    if rtol <= 0 or not math.isfinite(rtol):
        raise InputError(f"rtol must be a positive number, got {rtol!r}")
    curve_rtol = _check_curve_rtol(curve_rtol)
    if int(maxiter) < 1:
        raise InputError(f"maxiter must be ≥ 1, got {maxiter!r}")
    auto = isinstance(alpha, str)
    if auto and alpha != "auto":
        raise InputError(f"alpha must be a number ≥ 0 or 'auto', got {alpha!r}")
    if not auto:
        alpha = _check_number(alpha, "alpha", "dimensionless")
    if noise_mm is not None:
        noise_mm = _check_number(noise_mm, "noise_mm", "mm")
    t2 = _check_tau(tau, mask, grid)
    spatial = isinstance(t2, np.ndarray)
    if method not in ("auto", "spectral", "cg"):
        raise InputError(f"method must be 'auto', 'spectral' or 'cg', got {method!r}")
    if method == "spectral" and spatial:
        raise InputError("method='spectral' needs a constant τ; a spatial τ is solved by CG "
                         "(method='auto' or 'cg')")
    use_cg = spatial or method == "cg"
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
        raise InputError(f"dtype must be float64 or float32, got {dtype}")
    if use_cg:
        dtype = np.dtype(np.float64)
    if basis is None:
        basis = spectral_basis(grid, dtype=dtype, divergence=gamma > 0, threads=threads)
    elif not basis.matches(grid.shape, grid.spacing_zyx, dtype, gamma > 0):
        raise InputError("basis was built for another grid, dtype or divergence setting")
    return _Inputs(grid=grid, u_model=u_model, u_dir=u_dir, alpha=None if auto else alpha,
                   beta=beta, gamma=gamma, noise_mm=noise_mm, t2=t2, rtol=rtol,
                   curve_rtol=curve_rtol, maxiter=maxiter, use_cg=use_cg, dtype=dtype,
                   basis=basis)


def _check_field(u, grid: VoxelGrid, name: str) -> np.ndarray:
    u = np.asarray(u)
    expect = grid.shape + (3,)
    if u.ndim != 4 or u.shape[-1] != 3:
        raise InputError(f"{name} is not a vector field: shape {u.shape}, expected {expect} "
                         "(components (x, y, z) in mm as the last axis)")
    if u.shape != expect:
        raise InputError(f"{name} has shape {u.shape} but the grid is {grid.shape}: expected "
                         f"{expect}; resample both fields onto one grid first")
    if not np.issubdtype(u.dtype, np.floating):
        u = u.astype(np.float64)
    if not np.isfinite(np.sum(u)) and not np.isfinite(u).all():
        bad = int(np.count_nonzero(~np.isfinite(u)))
        raise InputError(f"{name} holds {bad} NaN/inf values; fill or mask them (give τ = 0 "
                         "there) before fusing")
    return u


def _check_number(value, name: str, unit: str, *, positive_ok_zero=True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise InputError(f"{name} must be finite and ≥ 0 ({unit}), got {value!r}")
    return v


def _check_curve_rtol(value) -> float:
    lo, hi = CURVE_RTOL_RANGE
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"curve_rtol must be a number in ({lo:g}, {hi:g}), got {value!r}") \
            from None
    if not lo < v < hi:
        raise InputError(f"curve_rtol must be a number in ({lo:g}, {hi:g}), got {value!r}")
    return v


def _check_tau(tau, mask, grid: VoxelGrid):
    """τ² as a scalar (constant τ) or an array; None means τ ≡ 1."""
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != grid.shape:
            raise InputError(f"mask has shape {mask.shape}, expected the grid's {grid.shape}")
        mask = mask.astype(bool)
        if not mask.any():
            raise InputError("mask is empty: no voxel would carry registration data")
    if tau is None and mask is None:
        return None
    t = np.ones(grid.shape) if tau is None else np.asarray(tau, dtype=np.float64)
    if t.ndim == 0:
        t = np.full(grid.shape, float(t))
    if t.shape != grid.shape:
        raise InputError(f"tau has shape {t.shape}, expected the grid's {grid.shape} "
                         "(one confidence per voxel) or a scalar")
    if not np.isfinite(t).all():
        raise InputError("tau holds NaN/inf values; it must be a confidence in [0, 1]")
    if t.min() < 0 or t.max() > 1:
        raise InputError(f"tau must lie in [0, 1] (a confidence), got values in "
                         f"[{t.min():.3g}, {t.max():.3g}]")
    if mask is not None:
        t = np.where(mask, t, 0.0)
    if not t.any():
        raise InputError("tau is zero everywhere" + (" inside the mask" if mask is not None
                                                      else "") +
                         ": the registration would carry no weight; give a confidence > 0")
    t2 = t * t
    if np.all(t2 == t2.flat[0]):
        return float(t2.flat[0])
    return t2



# ----------------------------------------------------------------------------- α and the solve
@dataclass(frozen=True)
class _AlphaChoice:
    alpha: float
    rule: str
    curve: dict
    dct_held: bool   # the DCT of u_dir − u_model waits in basis.batch()'s buffer


def _auto_alpha(p: _Inputs, rule: str | None, alphas) -> _AlphaChoice:
    """α of ``alpha="auto"``: the rule and grid checked, the curve built and read."""
    rule = pick_alpha_rule(rule, noise_mm=p.noise_mm, spatial=p.spatial)
    grid_alphas = alpha_grid(alphas)
    dct_held = not p.spatial and not p.use_cg and p.gamma == 0
    if dct_held:   # d̂ = DCT(u_dir − u_model) stays in the batched buffer for the end
        forward_difference(p.basis, p.u_model, p.u_dir)
        d = None
    else:
        d = _difference(p)
    target = discrepancy_target(p.noise_mm, p.t2c, p.grid.size)
    if p.spatial:  # the curve needs residual and seminorm to a few digits, not the final rtol
        curve = CGCurve(d, p.t2, beta=p.beta, gamma=p.gamma, basis=p.basis,
                        spacing_zyx=p.grid.spacing_zyx, rtol=p.curve_rtol, maxiter=p.maxiter)
    else:
        curve = SpectralCurve(p.basis, d, p.t2c, p.beta, p.gamma)
    alpha, curve_out = choose_alpha(curve, rule, grid_alphas, target=target)
    return _AlphaChoice(alpha, rule, curve_out, dct_held)


def _difference(p: _Inputs) -> np.ndarray:
    """``d = u_dir − u_model``, component first ``(3,) + shape``, float64."""
    return np.stack([p.u_dir[..., c] - p.u_model[..., c] for c in range(3)]).astype(np.float64)


def _final_solve(p: _Inputs, choice: _AlphaChoice | None) -> FusionResult:
    """The fused field at α (given or chosen), with what the solve reports."""
    alpha = p.alpha if choice is None else choice.alpha
    found = {} if choice is None else {"alpha_rule": choice.rule, "curve": choice.curve}
    if not p.use_cg:
        if choice is not None and choice.dct_held:
            f = spectral_finish(p.u_model, p.basis, alpha * p.t2c, p.beta, p.dtype)
        else:
            f = spectral_fuse(p.u_model, p.u_dir, p.basis, alpha * p.t2c, p.beta, p.gamma,
                              p.dtype)
        return FusionResult(f=f, alpha=float(alpha), beta=p.beta, divergence=p.gamma,
                            method="spectral", boundary=p.boundary, **found)
    t2a = p.t2 if p.spatial else np.full(p.grid.shape, p.t2c)
    g, it, hist, pa = cg_solve(_difference(p), t2a, alpha, beta=p.beta, gamma=p.gamma,
                               basis=p.basis, spacing_zyx=p.grid.spacing_zyx, rtol=p.rtol,
                               maxiter=p.maxiter)
    f = np.empty(p.u_model.shape, dtype=np.float64)
    for c in range(3):
        np.add(p.u_model[..., c], g[c], out=f[..., c])
    return FusionResult(f=f, alpha=float(alpha), beta=p.beta, divergence=p.gamma, method="cg",
                        iterations=it, residual_history=tuple(hist), boundary=p.boundary,
                        preconditioner_alpha=pa, **found)
