"""What a run will cost, estimated before it starts, and the limits beyond which it asks
for ``--force``.

A scene can ask for far more than it looks: ``time.dt_s = 0.0001`` is 50 001 output times
(each a field in ``cycle.h5`` and a frame of the movie), ``inertia = true`` is a Newmark
solve per substep per load pattern, and large deformation is a Newton solve (each a CG
solve on the whole lung) per load step per output time. :func:`estimate_run` counts these
before any solve, from the scene and the size of the lungs' bounding box;
:func:`check_run_cost` refuses, with :class:`RunCostError`, a run that exceeds one of the
:data:`LIMITS` unless it is forced. The estimate is written into ``report.json`` and
``run.json``.

The counts (all before any solve):

``output_times``
    ``n_t``: the time axis of ``[time]``.
``field_MB``
    The displacement fields ``u(t)`` of ``cycle.h5`` before compression: ``n_t`` × the
    lungs' bounding-box voxels × 3 components × 4 bytes (float32); 0 with
    ``output.fields = false``. The staging folder holds them while the run writes.
``linear_solves``
    One per load pattern (pleural pressure; gravity when on).
``newmark_steps``
    With inertia on: patterns × ``(n_t − 1)`` × substeps, the substeps the fewest that keep
    the Newmark period error of the first mode below 1 % (``ω₁Δt ≤ √0.12``), ``ω₁ = π c/(2L)``
    the bar estimate of :mod:`voxlung.scene.effects` (the solver measures ω₁ on the
    lattice, so the real count may differ by a small factor).
``newton_iterations``
    With large deformation on: ``min(n_t, 17)`` × :data:`NEWTON_PER_OUTPUT` — one load
    step per solved state, a few Newton iterations each (cut-backs add more); the cycle
    solves at most 17 Chebyshev nodes of its load path when the loads lie on one line
    (:func:`~voxlung.mechanics.nonlinear.path.solve_nonlinear_path`), every output time
    otherwise (then the estimate is low by ``n_t / 17``). With
    ``nonlinear_geometry = "auto"`` the linear solve may turn it on (measured strain above
    0.1): ``newton_iterations_if_switched`` is that cost, checked when it happens.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from voxlung.errors import InputError

__all__ = ["RunEstimate", "RunCostError", "LIMITS", "NEWTON_PER_OUTPUT", "estimate_run",
           "check_run_cost", "newmark_substeps"]

#: the largest run that starts without ``--force`` (see the module docstring): output times,
#: uncompressed field data (MB), Newmark steps over all patterns, Newton iterations
LIMITS = {"output_times": 2000, "field_MB": 4000.0, "newmark_steps": 2000,
          "newton_iterations": 1000}

#: Newton iterations per output time of the large-deformation cycle assumed by the estimate
#: (one load step of a few iterations; the run records the real count)
NEWTON_PER_OUTPUT = 4

#: the Newmark period error the inertial cycle keeps (``solve_dynamic(period_error=0.01)``)
_PERIOD_ERROR = 0.01


class RunCostError(InputError):
    """A run would exceed a limit of :data:`LIMITS`; it runs only when forced (``--force``)."""


@dataclass(frozen=True)
class RunEstimate:
    """The estimated size of a run (see the module docstring for each count).

    Attributes
    ----------
    output_times : int
    field_MB : float
        Uncompressed float32 displacement fields of ``cycle.h5``, MB (10⁶ bytes).
    movie_frames : int
    linear_solves : int
    newmark_steps : int
        0 without inertia.
    newton_iterations : int
        0 without large deformation.
    newton_iterations_if_switched : int
        The large-deformation cost should ``"auto"`` turn it on after the linear solve.
    box_voxels : int
        Voxels of the lungs' bounding box.
    """

    output_times: int
    field_MB: float
    movie_frames: int
    linear_solves: int
    newmark_steps: int
    newton_iterations: int
    newton_iterations_if_switched: int
    box_voxels: int

    def exceeded(self) -> list[str]:
        """The counts above their limit, as ``"name VALUE > LIMIT"`` phrases."""
        out = []
        for k, lim in LIMITS.items():
            v = getattr(self, k)
            if v > lim:
                out.append(f"{k.replace('_', ' ')} {_num(v)} > {_num(lim)}")
        return out

    def line(self) -> str:
        """One line for the terminal: what the run will do."""
        parts = [f"{self.output_times} output times",
                 f"{self.linear_solves} linear solve{'s' if self.linear_solves != 1 else ''}"]
        if self.field_MB:
            parts.append(f"fields {_num(self.field_MB)} MB before compression")
        if self.newmark_steps:
            parts.append(f"{self.newmark_steps} Newmark steps")
        if self.newton_iterations:
            parts.append(f"~{self.newton_iterations} Newton iterations (large deformation)")
        elif self.newton_iterations_if_switched:
            parts.append(f"~{self.newton_iterations_if_switched} Newton iterations should the "
                         "measured strain turn large deformation on")
        return "estimate: " + ", ".join(parts)

    def as_dict(self) -> dict:
        """JSON-ready, with the limits it was checked against."""
        return {**asdict(self), "limits": dict(LIMITS)}


def _num(v) -> str:
    return f"{v:.0f}" if isinstance(v, float) else str(v)


def newmark_substeps(dt_out_s: float, omega1_rad_s: float,
                     period_error: float = _PERIOD_ERROR) -> int:
    """Newmark steps per output interval that keep the first mode's period error below
    ``period_error``: ``ceil(dt_out / Δt_max)``, ``ω₁ Δt_max = √(12 · period_error)`` (the
    small-step form of the average-acceleration rule's elongation ``(ωΔt)²/12``)."""
    if not (omega1_rad_s > 0 and math.isfinite(omega1_rad_s)):
        return 1
    dt_max = math.sqrt(12.0 * period_error) / omega1_rad_s
    return max(1, math.ceil(dt_out_s / dt_max - 1e-9))


def estimate_run(scene, *, box_voxels: int, patterns: int, inertia: bool, nonlinear: bool,
                 nonlinear_auto: bool, omega1_rad_s: float | None = None) -> RunEstimate:
    """Estimate a run's size before any solve.

    Parameters
    ----------
    scene : Scene
    box_voxels : int
        Voxels of the lungs' bounding box (the fields' extent in ``cycle.h5``).
    patterns : int
        Load patterns (1: pleural pressure; 2: with gravity).
    inertia, nonlinear : bool
        Whether the inertial or large-deformation cycle is on.
    nonlinear_auto : bool
        Large deformation is ``"auto"`` and off: the linear solve may turn it on.
    omega1_rad_s : float, optional
        First-mode angular frequency (rad/s) for the Newmark substeps (inertia only).

    Returns
    -------
    RunEstimate
    """
    t = scene.time.times()
    n_t = int(t.size)
    field = n_t * int(box_voxels) * 3 * 4 / 1e6 if scene.output.fields else 0.0
    steps = 0
    if inertia and n_t > 1:
        dt_out = float(t[1] - t[0])
        steps = patterns * (n_t - 1) * newmark_substeps(dt_out, omega1_rad_s or 0.0)
    newton = min(n_t, 17) * NEWTON_PER_OUTPUT
    return RunEstimate(n_t, round(field, 1), n_t if scene.output.movie else 0, int(patterns),
                       int(steps), newton if nonlinear else 0,
                       newton if nonlinear_auto else 0, int(box_voxels))


def check_run_cost(est: RunEstimate, *, force: bool = False, what: str = "the run") -> None:
    """Refuse a run above :data:`LIMITS` unless ``force``.

    Raises
    ------
    RunCostError
        Naming each count above its limit and how to go on (``--force``, or a coarser
        time axis, or the effect off).
    """
    over = est.exceeded()
    if not over or force:
        return
    hints = []
    if est.output_times > LIMITS["output_times"] or est.field_MB > LIMITS["field_MB"]:
        hints.append("a larger time.dt_s or fewer output_times_s (or output.fields = false)")
    if est.newmark_steps > LIMITS["newmark_steps"]:
        hints.append("effects.inertia = false or fewer output times")
    if est.newton_iterations > LIMITS["newton_iterations"]:
        hints.append("effects.nonlinear_geometry = false or fewer output times")
    raise RunCostError(f"{what} would exceed the stated limits ({'; '.join(over)}; "
                       f"{est.line()}): pass --force (force=True) to run it anyway, or "
                       f"choose {' or '.join(hints)}")
