"""The choice of the data weight α: discrepancy principle, GCV and L-curve.

Every rule reads an α *curve*: an object whose ``evaluate(α)`` returns the data residual
``‖τ(u_dir − f_α)‖`` (mm), the seminorm ``(‖g‖² + β‖∇g‖² + γ‖∇·g‖²)^½`` (mm) and the GCV
function (mm², NaN where the influence-matrix trace is unknown) of the fused field at α —
:class:`~voxlung.fusion.spectral.SpectralCurve` (τ constant, exact per mode) or
:class:`~voxlung.fusion.cg.CGCurve` (spatial τ, CG solves). :func:`choose_alpha` evaluates it
on a logarithmic grid, picks the grid point of the rule and refines it between the neighbours:

* ``"discrepancy"``: the smallest α whose residual reaches ``σ √(3 Σ τ²)`` (``σ`` the
  registration's noise per component), refined by Brent's method in ``log₁₀ α``;
* ``"gcv"``: the minimum of ``n ‖τ(d − g)‖² / (n − tr H)²``, refined by a bounded scalar
  minimisation in ``log₁₀ α`` (τ constant only);
* ``"lcurve"``: the grid point of largest curvature of ``(log ‖r‖, log seminorm)`` in
  ``log α``.
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.errors import InputError

__all__ = ["ALPHA_RULES", "pick_alpha_rule", "alpha_grid", "discrepancy_target", "choose_alpha"]

ALPHA_RULES = ("gcv", "discrepancy", "lcurve")


def pick_alpha_rule(rule: str | None, *, noise_mm: float | None, spatial: bool) -> str:
    """The rule of ``alpha="auto"``: ``rule`` checked, or the default — ``"discrepancy"`` when
    the noise σ (mm) is known, else ``"gcv"`` (τ constant) or ``"lcurve"`` (spatial τ).

    Raises
    ------
    InputError
        An unknown rule, the discrepancy rule without ``noise_mm``, GCV for a spatial τ.
    """
    rule = rule or ("discrepancy" if noise_mm is not None else
                    ("lcurve" if spatial else "gcv"))
    if rule not in ALPHA_RULES:
        raise InputError(f"alpha_rule must be one of {ALPHA_RULES}, got {rule!r}")
    if rule == "discrepancy" and noise_mm is None:
        raise InputError("alpha_rule='discrepancy' needs noise_mm (the registration's noise "
                         "σ per component, mm)")
    if rule == "gcv" and spatial:
        raise InputError("alpha_rule='gcv' needs a constant τ (the influence-matrix trace is "
                         "analytic only then); give noise_mm for the discrepancy rule, use "
                         "alpha_rule='lcurve', or a number for alpha")
    return rule


def alpha_grid(alphas) -> np.ndarray:
    """The α grid of the curve: ``alphas`` checked (≥ 3 increasing positive numbers) or the
    default ``logspace(-3, 4, 29)`` (dimensionless)."""
    grid_alphas = (np.logspace(-3, 4, 29) if alphas is None
                   else np.asarray(alphas, dtype=np.float64))
    if grid_alphas.ndim != 1 or len(grid_alphas) < 3 or np.any(grid_alphas <= 0) \
            or np.any(np.diff(grid_alphas) <= 0):
        raise InputError("alphas must be ≥ 3 increasing positive numbers")
    return grid_alphas


def discrepancy_target(noise_mm: float | None, t2, n_voxels: int) -> float | None:
    """The residual ``‖τ(u_dir − f)‖`` (mm) the discrepancy rule aims at: ``σ √(3 Σ τ²)``,
    ``σ = noise_mm`` per component; ``t2`` is τ² (an array, or a constant over ``n_voxels``
    voxels). None without a noise level."""
    if noise_mm is None:
        return None
    wsum = 3.0 * (float(np.sum(t2)) if isinstance(t2, np.ndarray) else t2 * n_voxels)
    return noise_mm * math.sqrt(wsum)


def choose_alpha(curve, rule: str, alphas: np.ndarray, *, target: float | None):
    """Evaluate ``curve`` on ``alphas``, pick α by ``rule`` and refine it.

    Parameters
    ----------
    curve : SpectralCurve or CGCurve
        ``evaluate(α) → (residual mm, seminorm mm, GCV mm²)``.
    rule : {"gcv", "discrepancy", "lcurve"}
    alphas : ndarray, shape (m,)
        Increasing positive α grid, ``m ≥ 3``.
    target : float or None
        Residual of the discrepancy rule (mm; :func:`discrepancy_target`).

    Returns
    -------
    alpha : float
        The chosen α.
    curve : dict
        ``rule``, ``alpha``, ``residual_norm``, ``seminorm`` (lists over the grid), ``gcv``
        (where finite), ``target`` / ``curvature`` by rule, ``bracketed`` (the choice lies
        inside the grid) and ``chosen`` (α and the curve's values there).
    """
    vals = np.array([curve.evaluate(float(a)) for a in alphas])
    res, semi, gcv = vals[:, 0], vals[:, 1], vals[:, 2]
    out = {"rule": rule, "alpha": alphas.tolist(), "residual_norm": res.tolist(),
           "seminorm": semi.tolist()}
    if np.isfinite(gcv).all():
        out["gcv"] = gcv.tolist()
    la = np.log10(alphas)
    if rule == "gcv":
        chosen = _gcv_alpha(curve, gcv, la, out)
    elif rule == "discrepancy":
        chosen = _discrepancy_alpha(curve, res, alphas, la, target, out)
    else:
        chosen = _lcurve_alpha(res, semi, alphas, la, out)
    r, s, gv = curve.evaluate(chosen)
    out["chosen"] = {"alpha": chosen, "residual_norm": r, "seminorm": s,
                     "gcv": gv if math.isfinite(gv) else None}
    return chosen, out


def _gcv_alpha(curve, gcv, la, out: dict) -> float:
    """Minimum of the GCV function, refined between the grid neighbours of the smallest."""
    from scipy.optimize import minimize_scalar

    i = int(np.argmin(gcv))
    lo, hi = la[max(i - 1, 0)], la[min(i + 1, len(la) - 1)]
    opt = minimize_scalar(lambda x: curve.evaluate(10.0**x)[2], bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-3})
    out["bracketed"] = 0 < i < len(la) - 1
    return 10.0 ** float(opt.x)


def _discrepancy_alpha(curve, res, alphas, la, target, out: dict) -> float:
    """The first crossing of the residual through ``target``, refined by Brent's method; the
    grid end closest to the target when the whole curve lies on one side."""
    from scipy.optimize import brentq

    out["target"] = target
    phi = res - target                      # decreasing in α
    sign_change = np.nonzero((phi[:-1] > 0) & (phi[1:] <= 0))[0]
    if len(sign_change):
        i = int(sign_change[0])
        out["bracketed"] = True
        return 10.0 ** brentq(lambda x: curve.evaluate(10.0**x)[0] - target,
                              la[i], la[i + 1], xtol=1e-4)
    out["bracketed"] = False
    return float(alphas[0] if phi[0] <= 0 else alphas[-1])


def _lcurve_alpha(res, semi, alphas, la, out: dict) -> float:
    """Maximum curvature of ``(log ‖r‖, log seminorm)`` in ``log α`` (inner grid points)."""
    x, y = np.log(np.maximum(res, 1e-300)), np.log(np.maximum(semi, 1e-300))
    dx, dy = np.gradient(x, la), np.gradient(y, la)
    ddx, ddy = np.gradient(dx, la), np.gradient(dy, la)
    kappa = (dx * ddy - ddx * dy) / np.maximum((dx**2 + dy**2) ** 1.5, 1e-300)
    out["curvature"] = kappa.tolist()
    i = int(np.argmax(kappa[1:-1])) + 1
    out["bracketed"] = True
    return float(alphas[i])
