"""The checks of :func:`~voxlung.inverse.estimate_modulus`: every input refused before any solve."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.inverse.objective import KINEMATICS, ModulusObjective
from voxlung.inverse.regularise import REGULARISERS
from voxlung.mechanics.problem import MechanicsProblem

__all__ = ["NoLoadError", "PRESSURES", "check_model_options", "check_inputs", "check_bounds",
           "check_regularisation", "check_iterations", "check_load"]

#: how the pleural pressure acts in the nonlinear model
PRESSURES = ("follower", "dead")


class NoLoadError(InputError):
    """The problem applies no load: displacements alone fix E only up to a scale."""



def check_model_options(*, ftol, kinematics: str, pressure: str) -> None:
    """L-BFGS-B's ``ftol`` in (0, 1), the forward model and how its pressure acts."""
    if not (math.isfinite(ftol) and 0 < ftol < 1):
        raise InputError(f"ftol must be a number in (0, 1), got {ftol!r}")
    if kinematics not in KINEMATICS:
        raise InputError(f"kinematics must be one of {KINEMATICS}, got {kinematics!r}")
    if pressure not in PRESSURES:
        raise InputError(f"pressure must be 'follower' or 'dead', got {pressure!r}")


def check_inputs(problem, u_target, weight, init, bounds_pa, regions):
    """The problem, the target, the weight, the start, the bounds and the region labels.

    Returns
    -------
    u : ndarray ``grid.shape + (3,)``
        The target, float64 (mm).
    w : ndarray ``grid.shape``
        The weight, 0 outside the mask.
    E0 : ndarray ``grid.shape``
        The start modulus (Pa).
    bounds : (float, float)
        ``(low, high)`` of E (Pa).
    labels : int ndarray ``grid.shape``
        The regions stage's labels (default: the mask's connected components).
    """
    if not isinstance(problem, MechanicsProblem):
        raise InputError(f"problem must be a MechanicsProblem, got {type(problem).__name__}")
    u = _target(u_target, problem)
    w = _weight(weight, problem)
    lo, hi = check_bounds(bounds_pa)
    E0 = _start(init, problem)
    labels = _labels(regions, problem)
    return u, w, E0, (lo, hi), labels


def _target(u_target, problem: MechanicsProblem) -> np.ndarray:
    shape, mask = problem.grid.shape, problem.mask
    u = np.asarray(u_target, dtype=np.float64) if not isinstance(u_target, np.ndarray) \
        else u_target.astype(np.float64, copy=False)
    if u.shape != shape + (3,):
        raise InputError(f"u_target has shape {u.shape}; expected {shape + (3,)} (the "
                         "voxel-centre displacement on the problem's grid, mm, LPS components "
                         "x, y, z last): resample the displacement field onto the mask's grid")
    bad = ~np.isfinite(u[mask])
    if bad.any():
        raise InputError(f"u_target has {int(bad.any(axis=-1).sum())} voxels with NaN/inf "
                         "inside the mask; fill them or exclude them with weight=0 and a "
                         "finite value")
    return u


def _weight(weight, problem: MechanicsProblem) -> np.ndarray:
    shape, mask = problem.grid.shape, problem.mask
    if weight is None:
        w = mask.astype(np.float64)
    else:
        w = np.asarray(weight)
        if w.shape != shape:
            raise InputError(f"weight has shape {w.shape}; expected the grid shape {shape}")
        w = w.astype(np.float64)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError("weight must be finite and >= 0 (a bool mask or per-voxel "
                             "weights of the misfit)")
        w = np.where(mask, w, 0.0)
    if not np.any(w > 0):
        raise InputError("weight is zero on every voxel of the mask: there is no data to fit; "
                         "give weight > 0 where the displacement is known")
    return w


def _start(init, problem: MechanicsProblem) -> np.ndarray:
    shape = problem.grid.shape
    if init is None:
        E0 = np.array(problem.E, dtype=np.float64)
    else:
        try:
            E0 = np.asarray(init, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("init must be a number or an array of the grid shape (Pa)") \
                from None
        if E0.ndim == 0:
            E0 = np.full(shape, float(E0))
        elif E0.shape != shape:
            raise InputError(f"init has shape {E0.shape}; expected a number or {shape} (Pa)")
        E0 = np.array(E0)
    Em = E0[problem.mask]
    if not np.all(np.isfinite(Em)) or np.any(Em <= 0):
        raise InputError("init must be a finite modulus > 0 Pa inside the mask (the "
                         "estimate works on log E)")
    return E0


def _labels(regions, problem: MechanicsProblem) -> np.ndarray:
    shape = problem.grid.shape
    if regions is None:
        lab, _ = ndimage.label(problem.mask)
        return lab
    lab = np.asarray(regions)
    if lab.shape != shape:
        raise InputError(f"regions has shape {lab.shape}; expected a label array of the "
                         f"grid shape {shape}")
    if not np.issubdtype(lab.dtype, np.integer) and lab.dtype != bool:
        if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
            raise InputError("regions must hold integer labels")
    return lab.astype(np.int64)


def check_bounds(bounds_pa) -> tuple[float, float]:
    """``(low, high)`` in Pa with ``0 < low < high < inf``."""
    try:
        lo, hi = (float(v) for v in bounds_pa)
    except (TypeError, ValueError):
        raise InputError(f"bounds_pa must be a pair (low, high) in Pa, got {bounds_pa!r}") \
            from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise InputError(f"bounds_pa must satisfy 0 < low < high < inf (Pa), got {bounds_pa!r}")
    return lo, hi



def check_regularisation(regularisation: str, reg_weight) -> float | None:
    """The regulariser's name and its weight β (mm²): the number, or None for a rule
    (``"auto"``, ``"discrepancy"``)."""
    if regularisation not in REGULARISERS:
        raise InputError(f"regularisation must be one of {tuple(REGULARISERS)}, got "
                         f"{regularisation!r}")
    if isinstance(reg_weight, str) and reg_weight in ("auto", "discrepancy"):
        return None
    try:
        beta = float(reg_weight)
    except (TypeError, ValueError):
        raise InputError(f"reg_weight must be a number >= 0, 'auto' or 'discrepancy', got "
                         f"{reg_weight!r}") from None
    if not (np.isfinite(beta) and beta >= 0):
        raise InputError(f"reg_weight must be a finite number >= 0, 'auto' or 'discrepancy', "
                         f"got {reg_weight!r}")
    return beta


def check_iterations(maxiter, rtol) -> None:
    """L-BFGS-B iterations per stage (an integer ≥ 1) and the solves' ``rtol`` in (0, 1)."""
    if isinstance(maxiter, bool) or int(maxiter) != maxiter or int(maxiter) < 1:
        raise InputError(f"maxiter must be an integer >= 1, got {maxiter!r}")
    if not (0.0 < float(rtol) < 1.0):
        raise InputError(f"rtol must be in (0, 1), got {rtol!r}")


def check_load(objective: ModulusObjective) -> None:
    """Refuse a problem without load (:class:`NoLoadError`): E would be fixed only up to a scale."""
    s = objective.system
    if not np.any(s.load):
        what = ("only prescribed displacements" if s.prescribed is not None else
                "no pressure, no gravity, no body force and no nodal force")
        raise NoLoadError(
            f"the problem applies {what}: displacements alone fix E only up to a scale "
            "(E and 2E move alike under prescribed displacements; with no force nothing moves). "
            "Give the load the motion answers to — the pleural pressure change "
            "(pleural_pressure=, Pa) and/or gravity with a density — so that E is fixed "
            "relative to it")
