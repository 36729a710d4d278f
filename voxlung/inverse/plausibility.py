"""Is an estimate to be trusted? The checks on the data before the fit and on the fit after it.

An inverse that is handed no motion, or a motion that the load cannot have caused, still
returns a modulus: L-BFGS-B drives E to a bound (measured on the two-region case: an all-zero
target and a target of inverted sign both give E = 1e6 Pa everywhere, the upper bound, with
every stage "converged"). A fit stopped by its iteration limit returns its last iterate
(3187 Pa for a true 2000 Pa on the quick phantom). None of these raises: each is an
:class:`EstimateWarning`, held by :attr:`ModulusEstimate.warnings
<voxlung.inverse.estimate.ModulusEstimate.warnings>` and issued with :func:`warnings.warn`.

Before the fit (no solve, :func:`check_target`):

* ``negligible_displacement``: the weighted RMS of the target is below
  :data:`NEGLIGIBLE_DISPLACEMENT_MM` — there is no motion to fit.
* ``load_inconsistent``: the work of the load on the measured displacement, ``W = fᵀ x``
  (``f`` the nodal load, ``x`` the target averaged onto the nodes), is ≤ 0. Any elastic body
  moves so that its load does positive work (``W = xᵀ A x > 0`` at equilibrium, whatever its
  E), so a target with ``W ≤ 0`` is not a motion of this load — typically the pleural
  pressure's sign inverted (a negative change inflates) or the displacement field of the
  other direction (exhale → inhale instead of inhale → exhale).

After the fit (:func:`check_fit`):

* ``at_bounds``: more than :data:`AT_BOUND_FRACTION` of the mask voxels have E within 1 % of
  a bound — the data did not fix E there.
* ``iteration_limit``: a stage stopped at its ``maxiter`` (scipy's status 1).
* ``not_converged``: a stage stopped for another reason (scipy's status > 1, e.g. an
  abnormal line search), with scipy's message.
"""

from __future__ import annotations

import warnings

import numpy as np

from voxlung.lattice import scatter_corners

__all__ = ["EstimateWarning", "WARNING_CODES", "NEGLIGIBLE_DISPLACEMENT_MM",
           "AT_BOUND_FRACTION", "check_target", "check_fit", "load_work", "issue_warnings"]

#: a target whose weighted RMS is below this (mm) has no motion to fit
NEGLIGIBLE_DISPLACEMENT_MM = 1e-3
#: an estimate with more than this fraction of its mask voxels at a bound is not fixed by
#: the data
AT_BOUND_FRACTION = 0.1
#: "at a bound": within this factor of it (1 %)
_AT_BOUND_FACTOR = 1.01

#: the codes of :class:`EstimateWarning`, in the order the checks run
WARNING_CODES = ("negligible_displacement", "load_inconsistent", "at_bounds",
                 "iteration_limit", "not_converged")


class EstimateWarning(UserWarning):
    """A reason not to trust a modulus estimate (see :mod:`voxlung.inverse.plausibility`).

    Parameters
    ----------
    code : str
        One of :data:`WARNING_CODES`.
    message : str
        What was found and what to do.
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = str(code)
        self.message = str(message)

    def as_dict(self) -> dict:
        """``{"code", "message"}`` (JSON-ready)."""
        return {"code": self.code, "message": self.message}

    def __str__(self) -> str:
        return self.message


def issue_warnings(found) -> None:
    """Issue each :class:`EstimateWarning` of ``found`` with :func:`warnings.warn`."""
    for w in found:
        warnings.warn(w, stacklevel=3)


def load_work(problem, u_target, *, system=None) -> tuple[float, float]:
    """The work of the problem's load on a target displacement, without a solve.

    Parameters
    ----------
    problem : MechanicsProblem
    u_target : ndarray ``grid.shape + (3,)``, mm, LPS
    system : DiscreteSystem, optional
        ``problem.discretise()`` if already made (box storage).

    Returns
    -------
    work : float
        ``fᵀ x`` in kernel units (mN·mm): ``f`` the nodal load on the free DOFs, ``x`` the
        target averaged from the mask voxels onto their corner nodes.
    cosine : float
        ``fᵀ x / (|f| |x|)`` over the loaded DOFs, in [-1, 1] (0 when either is zero).
    """
    s = problem.discretise() if system is None else system
    if s.storage != "box":
        s = s.box()
    crop = tuple(slice(a, b) for a, b in zip(s.offset, s.stop, strict=True))
    m = s.mask
    d = np.asarray(u_target, dtype=np.float64)[crop]
    direction = np.asarray(problem.grid.direction, dtype=np.float64)
    d_lat = np.where(m[..., None], d, 0.0) @ direction * s.units.length_per_mm
    count = scatter_corners(m.astype(np.float64))
    x = scatter_corners(d_lat) / np.maximum(count, 1.0)[..., None]
    f = s.load * s.operator.free
    work = float(np.sum(f * x))
    loaded = f != 0
    norm = float(np.linalg.norm(f[loaded]) * np.linalg.norm(x[loaded]))
    return work, (work / norm if norm > 0 else 0.0)


def check_target(problem, u_target, weight=None, *, system=None
                 ) -> tuple[list[EstimateWarning], dict]:
    """The checks on the data that need no solve (see the module notes).

    Parameters
    ----------
    problem : MechanicsProblem
    u_target : ndarray ``grid.shape + (3,)``, mm, LPS, finite inside the mask
    weight : ndarray ``grid.shape``, optional
        The misfit weight (default 1 on the mask).
    system : DiscreteSystem, optional
        ``problem.discretise()`` if already made.

    Returns
    -------
    found : list of EstimateWarning
        ``negligible_displacement`` or ``load_inconsistent``; empty when the data pass.
    facts : dict
        ``target_rms_mm`` and (unless negligible) ``load_work`` (mN·mm) and
        ``load_work_cosine`` (:func:`load_work`).
    """
    mask = problem.mask
    u = np.asarray(u_target, dtype=np.float64)
    w = mask.astype(np.float64) if weight is None else np.where(mask, weight, 0.0)
    w_sum = float(w.sum())
    rms = float(np.sqrt(np.sum(w * np.sum(u ** 2, axis=-1)) / w_sum)) if w_sum > 0 else 0.0
    facts = {"target_rms_mm": rms}
    if rms < NEGLIGIBLE_DISPLACEMENT_MM:
        return [EstimateWarning(
            "negligible_displacement",
            f"the target displacement is negligible (weighted RMS {rms:.3g} mm < "
            f"{NEGLIGIBLE_DISPLACEMENT_MM:g} mm): there is no motion to fit, and the "
            "estimate runs to the upper bound of E. Is it the right displacement field (not "
            "an identity registration, not a phase with itself)?")], facts
    work, cosine = load_work(problem, u, system=system)
    facts.update(load_work=work, load_work_cosine=cosine)
    if work > 0:
        return [], facts
    hint = ""
    p = float(getattr(problem, "pleural_pressure", 0.0) or 0.0)
    if p != 0:
        hint = (f" The pleural pressure change is {p:+g} Pa (negative = a drop, which "
                f"inflates): did you mean {-p:+g}? Or is the field of the other direction "
                "(from the target phase to the reference)?")
    return [EstimateWarning(
        "load_inconsistent",
        f"the load does negative work on the measured displacement (cosine {cosine:+.2f} "
        "between load and motion): an elastic body moves so that its load does positive "
        "work, whatever its E, so this displacement is not a motion of this load and the "
        "estimate runs to a bound." + hint)], facts


def check_fit(E, mask, bounds_pa, stages) -> tuple[list[EstimateWarning], dict]:
    """The checks on a finished fit (see the module notes).

    Parameters
    ----------
    E : ndarray ``grid.shape``, Pa
    mask : ndarray bool ``grid.shape``
    bounds_pa : (float, float)
    stages : list of dict
        The stage records (``kind``, ``iterations``, ``status``, ``message``).

    Returns
    -------
    found : list of EstimateWarning
    facts : dict
        ``at_lower_fraction``, ``at_upper_fraction`` (of the mask voxels) and
        ``stages_at_iteration_limit`` (every stage stopped there; only the final one's is
        a warning, an earlier stage only seeds the next).
    """
    lo, hi = bounds_pa
    Em = np.asarray(E, dtype=np.float64)[np.asarray(mask, dtype=bool)]
    f_lo = float(np.mean(Em <= lo * _AT_BOUND_FACTOR)) if Em.size else 0.0
    f_hi = float(np.mean(Em >= hi / _AT_BOUND_FACTOR)) if Em.size else 0.0
    found = []
    if f_lo + f_hi > AT_BOUND_FRACTION:
        found.append(EstimateWarning(
            "at_bounds",
            f"E sits at a bound on {100 * (f_lo + f_hi):.0f} % of the mask voxels "
            f"({100 * f_hi:.0f} % at the upper {hi:g} Pa, {100 * f_lo:.0f} % at the lower "
            f"{lo:g} Pa; more than {100 * AT_BOUND_FRACTION:.0f} % is not an estimate): the "
            "data do not fix E there. Check the displacement field and the load's sign, "
            "or widen the bounds"))
    name = [p["kind"] + (f":{p['k']}" if p.get("k") else "") for p in stages]
    limit = [n for n, p in zip(name, stages, strict=True) if p.get("status") == 1]
    # only the last stage's iterate is the estimate: an earlier stage stopped at its limit
    # merely seeds the next one (recorded in the facts, not a warning)
    if stages and stages[-1].get("status") == 1:
        found.append(EstimateWarning(
            "iteration_limit",
            f"the fit stopped at its iteration limit before converging (final stage "
            f"{name[-1]}: {stages[-1]['iterations']} iterations): the estimate is the last "
            "iterate, not a minimum. Raise --maxiter (maxiter=) or loosen --ftol (ftol=)"))
    other = [(n, p) for n, p in zip(name, stages, strict=True) if (p.get("status") or 0) > 1]
    if other:
        found.append(EstimateWarning(
            "not_converged",
            "L-BFGS-B did not converge: " + "; ".join(f"stage {n}: {p['message']}"
                                                       for n, p in other)
            + ". The estimate is its last iterate; try a smaller --rtol of the solves or "
              "fewer parameters (--stages)"))
    return found, {"at_lower_fraction": f_lo, "at_upper_fraction": f_hi,
                   "stages_at_iteration_limit": limit}
