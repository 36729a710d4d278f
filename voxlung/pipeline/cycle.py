"""The breathing cycle of a scene: decide the effects, solve the load patterns, superpose.

:func:`solve_cycle` takes a scene and its :class:`~voxlung.pipeline.problems.LungModel`
(:func:`~voxlung.pipeline.problems.build_model`), decides the effects, solves the load
patterns of :func:`~voxlung.pipeline.problems.pattern_problems` once each (one operator, one
preconditioner: :func:`solve_patterns`) and superposes them over the cycle's time axis,
calibrated to the scene's tidal volume; the poroelastic, nonlinear or inertial cycle follows
when that effect is on. The run folder is written by :func:`voxlung.report.runfolder.write_cycle`.

The model and the problems come from :mod:`voxlung.pipeline.problems`, the one scene →
mechanics factory; their names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError
from voxlung.mechanics.material import hu_to_density, hu_to_E
from voxlung.pipeline.problems import (
    LungModel,
    UnsupportedGravityError,
    apply_material,
    build_model,
    check_targets,
    ellipsoid_lungs,
    inferior_surface,
    pattern_problems,
    scene_numbers,
    scene_problems,
    target_volume_ml,
    unit_pressure_load,
    volume_change_ml,
)
from voxlung.scene import Scene, SceneError
from voxlung.scene.breathing import (
    QUIET_BREATHING,
    Waveform,
    compliance_ml_per_cmh2o,
    csv_waveform,
    gravity_ramp,
    principal_strains,
    seed_waveform,
    sinusoid_waveform,
    superpose,
    voxel_strain,
)
from voxlung.scene.cost import RunEstimate, check_run_cost, estimate_run
from voxlung.scene.effects import (
    THRESHOLDS,
    EffectDecision,
    SceneNumbers,
    decide_effects,
    require_built,
    revise_nonlinear,
)

__all__ = ["CycleResult", "solve_cycle", "solve_patterns", "waveform_of", "sample_nodal",
           "LargeStrainWarning", "COMBINABLE", "timed", "estimate_cycle",
           # the model and its problems (voxlung.pipeline.problems) and the HU rules
           # (voxlung.mechanics.material), re-exported
           "LungModel", "build_model", "apply_material", "ellipsoid_lungs", "scene_numbers",
           "check_targets", "scene_problems", "unit_pressure_load", "volume_change_ml",
           "inferior_surface", "UnsupportedGravityError", "hu_to_E", "hu_to_density"]


class LargeStrainWarning(UserWarning):
    """The linear model's peak strain exceeds the small-strain threshold."""


class DeflationWarning(UserWarning):
    """The scene's pleural-pressure change deflates the lungs (a rise of pleural pressure):
    what it calls a breath is an exhalation below the reference volume."""


def waveform_of(scene: Scene) -> Waveform:
    """The scene's pleural-pressure waveform."""
    L, T = scene.loading, scene.time
    if L.waveform == "seed":
        return seed_waveform(T.period_s, T.inhale_s)
    if L.waveform == "sinusoid":
        return sinusoid_waveform(T.period_s)
    w = csv_waveform(scene.path(L.waveform_csv), period_s=T.period_s)
    if L.calibrate != "none":  # the calibration sets the amplitude: normalise the shape
        peak = float(np.max(np.abs(w.values)))
        if peak == 0:
            raise SceneError(f"loading.waveform_csv {L.waveform_csv}: the pressure never "
                             "changes; nothing to calibrate")
        w = dataclasses.replace(w, values=w.values / peak, normalised=True)
    return w


# ------------------------------------------------------------------ the cycle
@dataclass
class CycleResult:
    """A solved breathing cycle (superposition of load patterns).

    Attributes
    ----------
    times_s : ndarray (n_t,)
    factors : dict pattern → ndarray (n_t,)
        Time function of each pattern in the motion (pressure in Pa; gravity: the ramp
        0 … 1 with ``loading.gravity_reference = "unloaded"``, 0 with ``"ct"``, where the
        weight's displacement is already in the CT).
    patterns : dict pattern → StaticSolution
        The unit solves (``"pressure"``: 1 Pa pleural pressure; ``"gravity"``: full gravity,
        with ``"ct"`` the sag that the imaged geometry already contains).
    amplitude_Pa : float
        Peak pleural-pressure change (given or calibrated).
    volume_ml : ndarray (n_t,)
        Lung volume change over the cycle.
    decisions : dict name → EffectDecision
    numbers : SceneNumbers
    calibration : dict
    stats : dict
        Peak displacement, base motion, peak principal strain, compliance, and the solver
        report of every pattern.
    landmarks_mm : ndarray (n_t, n, 3) or None
        Landmark positions over the cycle.
    """

    times_s: np.ndarray
    factors: dict
    patterns: dict
    amplitude_Pa: float
    volume_ml: np.ndarray
    decisions: dict
    numbers: SceneNumbers
    calibration: dict
    stats: dict
    model: LungModel = field(repr=False)
    scene: Scene = field(repr=False)
    landmarks_mm: np.ndarray | None = None
    poro: object = None  # PoroSolution of the poroelastic effect (voxlung.mechanics.poro)
    #: the nonlinear (NonlinearSequence) or inertial (DynamicSolution) cycle when that effect
    #: is on: its fields replace the superposition of the linear quasi-static patterns
    transient: object | None = None

    def displacement(self, k: int) -> np.ndarray:
        """u at output time ``k`` on the voxel centres, ``grid.shape + (3,)``, mm, LPS."""
        if self.poro is not None:
            return self.poro.displacement(k)
        if self.transient is not None:
            return self.transient.displacement(k)
        # superposed on the patterns' common box, padded once (patterns store their box)
        box = next(iter(self.patterns.values())).box
        if any(s.box != box for s in self.patterns.values()):
            return superpose({n: s.displacement for n, s in self.patterns.items()},
                             {n: f[k:k + 1] for n, f in self.factors.items()})[0]
        out = np.zeros(self.model.grid.shape + (3,))
        out[box] = superpose({n: s.displacement_box for n, s in self.patterns.items()},
                             {n: f[k:k + 1] for n, f in self.factors.items()})[0]
        return out

    @property
    def peak_index(self) -> int:
        return int(np.argmax(np.abs(self.volume_ml)))


def solve_cycle(scene: Scene, model: LungModel, *, progress=False,
                say: Callable[[str], None] | None = None,
                decisions: dict[str, EffectDecision] | None = None,
                block: bool = False, force: bool = False) -> CycleResult:
    """Solve the linear drained quasi-static cycle of a scene by superposition.

    One solve per enabled load pattern (pleural pressure; gravity when on) with the
    constraints of the enabled effects, then ``u(t) = a_p(t) u_p + a_g(t) u_g``.

    Gravity and the CT (``scene.loading.gravity_reference``):

    * ``"ct"`` (default): the CT geometry is the equilibrium under gravity — the lung was
      imaged hanging under its own weight — and ``u(t)`` is the motion relative to that
      loaded state, so the cycle starts and ends at the CT (``u = 0`` wherever the breath's
      pressure change is 0). In the linear model the gravity displacement ``u_g`` is already
      in the image and the motion is ``a_p(t) u_p``: ``a_g ≡ 0``, no ramp, and the cycle
      with gravity equals the cycle without it (the gravity pattern is still solved: its
      size is reported as the sag the image contains). With large deformation
      (``nonlinear_geometry``) every output time is solved with gravity at full from
      ``t = 0`` (no ramp) and the motion is ``u(t) − u_g``, ``u_g`` the equilibrium under
      full gravity and zero breathing pressure, so gravity changes the motion only through
      the state it acts on (the tangent at ``u_g``). This is a relative-state approximation:
      the stress-free reference is still the CT geometry, and ``u(t) − u_g`` is stored at
      the CT point ``X`` rather than at its loaded position ``X + u_g(X)`` (an error of
      order ``|u_g| · |∇(u − u_g)|``). A prestress formulation (the CT geometry as the
      reference carrying the gravity solve's stress ``S₀``) would need an initial-stress term
      in the SVK residual and tangent kernels, which they do not have. The inertial cycle
      steps only the pressure pattern (the loaded state is at rest). The poroelastic cycle
      with large deformation and gravity is refused with ``"ct"`` (it would need an initial
      state): set ``"unloaded"`` for it.
    * ``"unloaded"``: the CT is the unloaded geometry and gravity is ramped onto it over
      ``loading.gravity_ramp_s`` (the behaviour before this key): the cycle contains the sag
      and does not return to the CT.

    ``block=True`` solves both patterns together by block CG (see :func:`solve_patterns`:
    measured no faster on this machine, so not the default).

    Everything that needs no solve is checked first: the waveform (a CSV file is read and
    checked), the targets, the effects' combinations, and the run's size
    (:func:`voxlung.scene.cost.estimate_run`, said on ``say`` and kept in
    ``stats["estimate"]``): a run above :data:`voxlung.scene.cost.LIMITS` is refused unless
    ``force``. When ``"auto"`` turns large deformation on after the linear solve, the switch
    is said with its reason and estimated cost (and checked against the limits), and the
    large-deformation and inertial cycles say their progress per output time / step.

    Raises
    ------
    RunCostError
        The run exceeds :data:`voxlung.scene.cost.LIMITS` and ``force`` is False.
    EffectNotAvailableError
        An effect is called for (explicitly or by "auto") that this version cannot build.
    UnsupportedGravityError
        Gravity is on, the chest wall off, and the anchors alone would carry the weight with
        a strain ``ρgL/E`` above the small-strain threshold.
    """
    say = say or (lambda s: None)
    wave = waveform_of(scene)  # a CSV file's errors before any solve, not after them
    model = apply_material(scene, model)
    check_targets(scene, model)
    numbers = scene_numbers(scene, model)
    decisions = decisions or decide_effects(scene, numbers)
    _check_before_solving(scene, model, decisions)
    estimate = estimate_cycle(scene, model, decisions, numbers)
    say(estimate.line())
    check_run_cost(estimate, force=force)
    problems = pattern_problems(scene, model, numbers, decisions)
    patterns = solve_patterns(problems, scene.solver, progress=progress, say=say,
                              block=block)
    f1 = unit_pressure_load(problems["pressure"])
    dV = {n: volume_change_ml(s, f1) for n, s in patterns.items()}
    t, factors, amplitude, volume, calibration = _calibrated_factors(scene, model, dV, wave)
    res = CycleResult(t, factors, patterns, amplitude, volume, decisions, numbers, calibration,
                      {}, model, scene)
    res.stats.update(_cycle_stats(res))
    res.stats["estimate"] = estimate.as_dict()
    _after_the_patterns(res, problems, say, force)
    return res


def estimate_cycle(scene: Scene, model: LungModel, decisions: dict | None = None,
                   numbers: SceneNumbers | None = None) -> RunEstimate:
    """The size of a scene's cycle before any solve (:func:`voxlung.scene.cost.estimate_run`):
    output times, uncompressed fields on the lungs' bounding box, solves, Newmark steps
    (ω₁ of the bar estimate of the inertia decision), Newton iterations."""
    if numbers is None:
        model = apply_material(scene, model)
        numbers = scene_numbers(scene, model)
    decisions = decisions or decide_effects(scene, numbers)
    idx = np.argwhere(model.lungs)
    box = int(np.prod(idx.max(0) - idx.min(0) + 1)) if len(idx) else 0
    on = {k: d.enabled for k, d in decisions.items()}
    rho, L = numbers.density_kg_m3, numbers.length_m
    omega1 = (math.pi * math.sqrt(numbers.E_mean_Pa / rho) / (2.0 * L)
              if rho > 0 and L > 0 and numbers.E_mean_Pa > 0 else math.nan)
    nl = decisions["nonlinear_geometry"]
    return estimate_run(scene, box_voxels=box, patterns=1 + int(on["gravity"]),
                        inertia=on["inertia"], nonlinear=on["nonlinear_geometry"],
                        nonlinear_auto=nl.requested == "auto" and not nl.enabled,
                        omega1_rad_s=omega1)


def _check_before_solving(scene: Scene, model: LungModel, decisions: dict) -> None:
    """What can be refused before any solve: effects not built or not combinable, and the
    poroelastic effect's time-step rule and hilum."""
    require_built(decisions)
    _one_transient(decisions)
    if decisions["nonlinear_geometry"].enabled:
        _check_gravity_reference(scene, decisions)
    if decisions["poroelastic"].enabled:  # its time-step rule and hilum, before any solve
        from voxlung.mechanics.poro import check_scene_times, scene_hilum

        check_scene_times(scene)
        scene_hilum(model)


def _check_gravity_reference(scene: Scene, decisions: dict) -> None:
    """The poroelastic cycle with large deformation and gravity has no relative-state form
    (it would need the gravity equilibrium as its initial state): refuse it with
    ``gravity_reference = "ct"``."""
    from voxlung.scene.effects import EffectNotAvailableError

    on = {k: d.enabled for k, d in decisions.items()}
    if on["poroelastic"] and on["nonlinear_geometry"] and on["gravity"] and \
            scene.loading.gravity_reference == "ct":
        raise EffectNotAvailableError(
            "the poroelastic cycle with large deformation and gravity is not built with "
            "loading.gravity_reference = \"ct\" (the CT as the gravity-loaded state needs the "
            "gravity equilibrium as the coupled cycle's initial state): set gravity_reference "
            "= \"unloaded\" (gravity ramped onto the CT geometry), or turn gravity, "
            "poroelastic or nonlinear_geometry off")


def _calibrated_factors(scene: Scene, model: LungModel, dV: dict, wave: Waveform):
    """The time functions of the patterns, the amplitude calibrated to the scene's target
    (or as declared), and the lung volume over the cycle.

    Parameters
    ----------
    dV : dict pattern → float
        Volume change of each unit pattern, mL (``"pressure"``: per Pa).
    wave : Waveform
        The scene's waveform (:func:`waveform_of`, read before the solves).

    Returns
    -------
    times_s, factors (dict pattern → (n_t,)), amplitude_Pa, volume_ml (n_t,), calibration
    """
    target = target_volume_ml(scene, model)
    if target is not None:
        if dV["pressure"] == 0:
            raise InputError("the unit pleural pressure does not change the lung volume; "
                             "check the anchors and the mask")
        amplitude = target / dV["pressure"]
        calibration = {"mode": scene.loading.calibrate, "target_volume_ml": target,
                       "amplitude_Pa": amplitude,
                       "volume_per_Pa_ml": dV["pressure"]}
    else:
        amplitude = float(scene.loading.amplitude_Pa) if wave.normalised else 1.0
        calibration = {"mode": "none", "amplitude_Pa": amplitude,
                       "volume_per_Pa_ml": dV["pressure"]}
    t = scene.time.times()
    factors = {"pressure": amplitude * wave(t)}
    if "gravity" in dV:  # "ct": the weight's displacement is in the image, not in the motion
        factors["gravity"] = (gravity_ramp(t, scene.loading.gravity_ramp_s)
                              if scene.loading.gravity_reference == "unloaded"
                              else np.zeros_like(t))
    volume = sum(factors[n] * dV[n] for n in dV)
    peak_p = float(np.max(np.abs(factors["pressure"])))
    tidal = float(np.max(volume) - np.min(volume)) if "gravity" not in dV else float(
        abs(peak_p * dV["pressure"]))
    calibration["tidal_volume_ml"] = tidal
    calibration["peak_pressure_Pa"] = float(factors["pressure"][np.argmax(
        np.abs(factors["pressure"]))])
    calibration["compliance_ml_per_cmh2o"] = compliance_ml_per_cmh2o(tidal, peak_p)
    # the sign of the breath: the pressure pattern's volume change at the peak pressure
    signed = float(calibration["peak_pressure_Pa"] * dV["pressure"])
    calibration["volume_change_ml"] = signed
    calibration["breath"] = "inflation" if signed >= 0 else "deflation"
    if signed < 0:
        warnings.warn(f"the pleural pressure change {calibration['peak_pressure_Pa']:+.1f} Pa "
                      f"deflates the lungs by {-signed:.0f} mL: this 'breath' is an "
                      "exhalation below the reference volume (a breath in is a pressure "
                      "drop: a negative loading.amplitude_Pa)", DeflationWarning, stacklevel=2)
    return t, factors, amplitude, volume, calibration


def _after_the_patterns(res: CycleResult, problems: dict, say, force: bool = False) -> None:
    """The effects that follow the linear patterns: the poroelastic cycle, the nonlinear
    decision revised by the measured strain (a switch said with its cost, checked against the
    limits), landmarks, the large-strain warning, and the nonlinear or inertial cycle."""
    on = {k: d.enabled for k, d in res.decisions.items()}
    if on["poroelastic"]:  # step the coupled air–tissue cycle (the drained solves calibrate it)
        _poro_cycle(res, problems, on["nonlinear_geometry"], say)
    res.decisions = revise_nonlinear(res.decisions, res.stats["peak_principal_strain"])
    if res.decisions["nonlinear_geometry"].enabled and not on["nonlinear_geometry"]:
        _check_gravity_reference(res.scene, res.decisions)
        _announce_switch(res, say, force)
    if on["poroelastic"] and res.decisions["nonlinear_geometry"].enabled and \
            not on["nonlinear_geometry"]:  # "auto" turned it on: the large-deformation cycle
        _poro_cycle(res, problems, True, say)
    if res.model.landmarks is not None:
        res.landmarks_mm = _landmark_trajectories(res)
    if res.stats["peak_principal_strain"] > THRESHOLDS["nonlinear_geometry"] and not \
            res.decisions["nonlinear_geometry"].enabled:
        warnings.warn(f"peak principal strain {res.stats['peak_principal_strain']:.3f} exceeds "
                      f"the small-strain threshold {THRESHOLDS['nonlinear_geometry']}: the "
                      "linear model is outside its range", LargeStrainWarning, stacklevel=3)
    require_built(res.decisions)
    _transient_cycle(res, say)


#: the large-deformation cycle's wall time over the linear pattern solves', for the estimate
#: said at an automatic switch: with the load-path solver measured 3.8–5.3 × on the toy lungs
#: (2–30 % tidal) and 10 × on the tiny demo phantom (SVK, gravity off); every output time
#: solved, as before the load path, was 13–30 × on the demo scene
NONLINEAR_COST_RANGE = (4.0, 15.0)


def _announce_switch(res: CycleResult, say, force: bool) -> None:
    """``"auto"`` turned large deformation on after the linear solve: say so with the reason
    and the estimated cost (Newton iterations; seconds scaled from the linear solves' wall
    time), record it, and refuse it above the limits unless ``force``."""
    d = res.decisions["nonlinear_geometry"]
    est = dataclasses.replace(RunEstimate(**{k: v for k, v in res.stats["estimate"].items()
                                             if k != "limits"}),
                              newton_iterations=res.stats["estimate"][
                                  "newton_iterations_if_switched"])
    lin_s = sum(i.get("setup_s", 0.0) + i.get("solve_s", 0.0)
                for i in res.stats["solver"].values())
    lo, hi = (f * lin_s for f in NONLINEAR_COST_RANGE)
    res.stats["estimate"] = {**est.as_dict(), "switched": "nonlinear_geometry",
                             "nonlinear_seconds_estimate": [round(lo, 1), round(hi, 1)]}
    say(f"large deformation switched on (nonlinear_geometry = \"auto\"): {d.reason}. The "
        f"St Venant–Kirchhoff cycle replaces the linear one: {len(res.times_s)} output "
        f"times, ~{est.newton_iterations} Newton iterations, estimated {lo:.0f}–{hi:.0f} s "
        f"({NONLINEAR_COST_RANGE[0]:g}–{NONLINEAR_COST_RANGE[1]:g} × the linear solves' "
        f"{lin_s:.1f} s); set effects.nonlinear_geometry = false to keep the linear model")
    check_run_cost(est, force=force, what="the large-deformation cycle switched on by "
                                          "nonlinear_geometry = \"auto\"")


def _poro_cycle(res: CycleResult, problems: dict, nonlinear: bool, say) -> None:
    """Step the coupled air–tissue cycle (the drained solves calibrate it), with small-strain
    or large-deformation (SVK, follower pleural pressure) mechanics."""
    from voxlung.mechanics.poro import scene_cycle

    res.poro = scene_cycle(res.scene, res.model, problems, res.factors, res.times_s, say=say,
                           nonlinear=nonlinear)
    res.volume_ml = res.poro.volume_change_ml
    res.stats["poroelastic"] = {**res.poro.summary(), "air_through_hilum_ml":
                                (-res.poro.air_through_drains_ml).tolist(),
                                "volume_change_ml": res.poro.volume_change_ml.tolist()}


#: transient effects that one run can combine (poroelasticity with large deformation:
#: the fixed-stress split with the SVK Newton solve as its mechanics step)
COMBINABLE = frozenset({"poroelastic", "nonlinear_geometry"})
#: how the cycle's messages name the hyperelastic laws (material.law)
_LAW_NAMES = {"svk": "St Venant–Kirchhoff", "neo-hookean": "neo-Hookean"}


def _one_transient(decisions) -> None:
    """Poroelasticity, nonlinear geometry and inertia each alone, or poroelasticity with
    nonlinear geometry; inertia with either is not built."""
    from voxlung.scene.effects import EffectNotAvailableError

    both = [e for e in ("poroelastic", "nonlinear_geometry", "inertia")
            if e in decisions and decisions[e].enabled]
    if len(both) > 1 and not set(both) <= COMBINABLE:
        raise EffectNotAvailableError(
            f"the scene calls for {' and '.join(both)} together, which this version does not "
            "simulate in one run (inertia is built alone only: Newmark on the linear, drained "
            "lung; poroelastic with nonlinear_geometry is built): set all but one of them to "
            "false")


def _transient_cycle(res: CycleResult, say) -> None:
    """The nonlinear or inertial cycle, when that effect is on (after the linear patterns,
    which calibrate the amplitude and give the comparison). Nonlinear: equilibria of
    ``material.law`` along the load path (:func:`_nonlinear_cycle`; the pleural pressure a
    follower load on the deformed pleura, gravity a dead load). Inertia: Newmark
    per load pattern (linear, so the patterns superpose), substepped to a 1 % period error."""

    on = {k: d.enabled for k, d in res.decisions.items()}
    if not (on["nonlinear_geometry"] or on["inertia"]):
        return
    _one_transient(res.decisions)
    if on["poroelastic"]:  # large deformation is inside the poroelastic cycle
        return
    t = res.times_s
    u_lin = sum(res.factors[n][:, None, None, None, None] * s.nodal_displacement
                for n, s in res.patterns.items())
    if on["nonlinear_geometry"]:

        law = res.scene.material.law
        say(f"solving the nonlinear ({_LAW_NAMES[law]}) cycle: {len(t)} output times "
            "(equilibria at Chebyshev nodes of the load path, interpolated to 0.01 mm, "
            "where the loads lie on one line)")
        notes = _NewtonNotes(say, t)
        loaded = "gravity" in res.patterns and res.scene.loading.gravity_reference == "ct"
        res.transient = _nonlinear_cycle(res, notes, loaded)
        key, info = "nonlinear", res.transient.summary()
        if loaded:
            info["gravity_reference"] = "ct"
            info["gravity_state_newton_iterations"] = int(sum(
                a.newton_iterations for a in res.transient.attempts[0]))
    else:
        from voxlung.mechanics.dynamics import solve_dynamic

        say(f"solving the inertial (Newmark) cycle: {len(res.patterns)} pattern(s), about "
            f"{res.stats['estimate']['newmark_steps']} steps")
        # a pattern with no part in the motion (gravity with "ct": the loaded state is at
        # rest) stays at rest: not stepped
        dyn = {n: solve_dynamic(s.problem, t, (lambda tt, f=res.factors[n]: np.interp(tt, t, f)),
                                density=res.model.density, substeps="auto", system=s.system,
                                rtol=res.scene.solver.rtol,  # linear Newmark steps
                                method=res.scene.solver.method,
                                progress=_StepNotes(say, f"Newmark, {n} pattern"))
               for n, s in res.patterns.items() if np.any(res.factors[n] != 0)}
        first = next(iter(dyn.values()))
        res.transient = dataclasses.replace(
            first, nodal_displacement=sum(d.nodal_displacement for d in dyn.values()),
            velocity=sum(d.velocity for d in dyn.values()))
        key, info = "inertia", {**first.summary(), "patterns": len(dyn),
                                "cg_iterations_total": int(sum(d.cg_iterations.sum()
                                                               for d in dyn.values()))}
    if on["nonlinear_geometry"]:  # the enclosed volume of the deformed pleura
        volume = res.transient.volume_change_ml
    else:  # linear in u: the same functional as the quasi-static cycle's
        from types import SimpleNamespace

        f1 = unit_pressure_load(res.patterns["pressure"].problem)
        g = res.model.grid
        volume = np.array([volume_change_ml(SimpleNamespace(grid=g, nodal_displacement=u), f1)
                           for u in res.transient.nodal_displacement])
    info["volume_change_ml"] = volume.tolist()
    info["tidal_volume_ml"] = float(volume.max() - volume.min())
    info["linear_quasistatic_tidal_volume_ml"] = float(res.volume_ml.max() - res.volume_ml.min())
    res.volume_ml = volume
    diff = np.linalg.norm(res.transient.nodal_displacement - u_lin, axis=-1).max(axis=(1, 2, 3))
    info["difference_from_linear_quasistatic_mm"] = diff.tolist()
    info["max_difference_mm"] = float(diff.max())
    res.stats[key] = info
    if res.model.landmarks is not None:
        from types import SimpleNamespace

        ng = res.transient.system.node_grid
        res.landmarks_mm = res.model.landmarks[None] + np.stack([sample_nodal(
            SimpleNamespace(node_grid=ng, nodal_displacement=u), res.model.landmarks)
            for u in res.transient.nodal_displacement])


def _nonlinear_cycle(res: CycleResult, notes, loaded: bool):
    """The hyperelastic cycle of ``material.law`` (:func:`solve_nonlinear_path`: Chebyshev
    nodes of the load path where the loads lie on one line, every output time otherwise;
    the pleural pressure a follower load). ``loaded`` (gravity on, ``gravity_reference =
    "ct"``): gravity at full at every output time, the equilibrium under full gravity and no
    breath ``u_g`` is combination 0 (solved first: it is the load path's state nearest to
    rest), and the motion ``u(t) − u_g`` (volume change relative to it) is returned; its
    ``steps``/``attempts`` keep that state first."""
    from voxlung.mechanics.nonlinear.path import solve_nonlinear_path

    systems = {n: s.system for n, s in res.patterns.items()}
    kw = dict(follower="pressure", rtol=res.scene.solver.newton_rtol,
              method=res.scene.solver.method, law=res.scene.material.law)
    if not loaded:
        return solve_nonlinear_path(systems, res.factors, progress=notes,
                                    newton_progress=notes.iteration, **kw)
    fac = {n: np.concatenate([[1.0 if n == "gravity" else 0.0],
                              np.ones_like(f) if n == "gravity" else f])
           for n, f in res.factors.items()}

    def progress(k, n, t, step):  # combination 0 is the gravity state, not an output time
        if k == 0:
            if step.converged and t >= 1.0:
                notes.say("large deformation: the equilibrium under full gravity and no "
                          "breath (the state the CT shows) reached")
                notes.steps = notes.cuts = notes.newton = 0
            return
        notes(k - 1, n - 1, t, step)

    progress.node, progress.node_start = notes.node, notes.node_start  # load-path nodes
    seq = solve_nonlinear_path(systems, fac, progress=progress,
                               newton_progress=lambda k, t, i, r: notes.iteration(
                                   max(k - 1, 0), t, i, r), **kw)
    U = seq.nodal_displacement
    dV = seq.volume_change_ml
    return dataclasses.replace(seq, nodal_displacement=U[1:] - U[0],
                               volume_change_ml=None if dV is None else dV[1:] - dV[0])


class _StepNotes:
    """``progress(j, n)`` of a stepped solve as a note every tenth of the steps, with the
    elapsed time and the time left at the pace so far."""

    def __init__(self, say, what: str):
        self.say, self.what, self.t0, self.next = say, what, time.perf_counter(), 0.1

    def __call__(self, j: int, n: int) -> None:
        if j < n and j / n < self.next:
            return
        self.next = math.floor(10.0 * j / n + 1.0) / 10.0
        el = time.perf_counter() - self.t0
        self.say(f"{self.what}: step {j}/{n}, {el:.0f} s elapsed, ~{el * (n - j) / j:.0f} s "
                 "left")


class _NewtonNotes:
    """``progress(k, n, t, step)`` of the large-deformation sequence as a note per output
    time reached (its load steps, cut-backs and Newton iterations, the elapsed time and the
    time left), and a note on the load step tried when the last note is :attr:`QUIET_S` old."""

    #: a load step inside an output interval is said when the last note is this old (s)
    QUIET_S = 10.0

    def __init__(self, say, times_s):
        self.say, self.times, self.t0 = say, times_s, time.perf_counter()
        self.steps = self.cuts = self.newton = 0
        self.last = self.t0

    def __call__(self, k: int, n: int, t: float, step) -> None:
        self.newton += step.newton_iterations
        self.steps += bool(step.converged)
        self.cuts += not step.converged
        now = time.perf_counter()
        done = f"{self.steps} load step(s), {self.cuts} cut back, {self.newton} Newton iterations"
        if not (step.converged and t >= 1.0):  # a step inside the output interval
            if now - self.last >= self.QUIET_S:
                self.last = now
                self.say(f"large deformation: output {k + 1}/{n}, load factor {t:.3g} "
                         f"{'reached' if step.converged else 'cut back'}; {done}; "
                         f"{now - self.t0:.0f} s elapsed")
            return
        self.last = now
        el = now - self.t0
        self.say(f"large deformation: output {k + 1}/{n} (t = {self.times[k]:.3g} s) after "
                 f"{done}; {el:.0f} s elapsed, ~{el * (n - k - 1) / (k + 1):.0f} s left")
        self.steps = self.cuts = self.newton = 0

    def node_start(self, k: int, n: int) -> None:
        """Node ``k`` of an ``n``-node load-path interpolant is solved next."""
        self.what = f"load-path node {k + 1} of {n}"

    def node(self, k: int, n: int, t: float, step) -> None:
        """A load step towards node ``k`` of an ``n``-node load-path interpolant
        (:func:`~voxlung.mechanics.nonlinear.path.solve_nonlinear_path`)."""
        self.newton += step.newton_iterations
        self.steps += bool(step.converged)
        self.cuts += not step.converged
        if step.converged and t >= 1.0:
            el = time.perf_counter() - self.t0
            self.last = time.perf_counter()
            self.say(f"large deformation: load-path node {k + 1} of {n} solved after "
                     f"{self.steps} load step(s), {self.cuts} cut back, {self.newton} Newton "
                     f"iterations; {el:.0f} s elapsed")
            self.steps = self.cuts = self.newton = 0

    def iteration(self, k: int, t: float, i: int, relres: float) -> None:
        """A Newton iteration: said when the last note is :attr:`QUIET_S` old."""
        now = time.perf_counter()
        if now - self.last >= self.QUIET_S:
            self.last = now
            what = getattr(self, "what", None) or f"output {k + 1}/{len(self.times)}"
            self.say(f"large deformation: {what}, load factor "
                     f"{t:.3g}: Newton iteration {i}, relative residual {relres:.1e}; "
                     f"{now - self.t0:.0f} s elapsed")


def solve_patterns(problems: dict, solver_spec, *, progress=False, say=None,
                   block: bool = False) -> dict:
    """Solve load patterns that share one operator (same lattice, E, constraints) with one
    discretisation of the operator and one preconditioner.

    Parameters
    ----------
    problems : dict name → MechanicsProblem
        Problems that differ only in their loads.
    solver_spec : SolverSpec
        Method, rtol, maxiter.
    block : bool
        True: two patterns with the default GMG are solved together by block CG
        (:meth:`~voxlung.mechanics.solvers.LinearSolver.solve_pair`; its multigrid then
        stored in the box, which the pair path needs). Default False: one cold CG solve per
        pattern on the default (compact) V-cycle (faster or as fast, measured below; since
        the compact default, block CG took 1.07–1.18 × the two solves on the quick phantom).

    Returns
    -------
    dict name → StaticSolution

    Notes
    -----
    The first pattern is discretised in full; the others re-use its operator, constraints
    and springs (:meth:`~voxlung.mechanics.MechanicsProblem.discretise` ``operator_of=``)
    when they declare the same operator, and only their loads are discretised. Each pattern
    meets ``rtol`` on its own right-hand side either way.

    Measured on the quick phantom (pressure + gravity + chest wall, rtol 1e-8, 2-core
    machine loaded): one cold solve per pattern, pressure 16 and gravity 18 iterations;
    gravity started from the Galerkin projection onto the pressure solve's 16 A-conjugate
    directions 19, with those directions deflated 16 (at 2 × 16 stored vectors, 272 MB),
    with smooth polynomial fields (degree ≤ 2, 30 vectors) deflated 18 — none pays for
    itself. Block CG (``block=True``): 17 iterations for both, but a block iteration costs
    1.9 × a single one with the machine heavily loaded (load average 6: the whole cycle
    0.90–0.95 × one solve per pattern, medians of 3 interleaved rounds, twice) and 2.2–2.3 ×
    with it less loaded (load 3: 0.95–1.01 ×; one benchmark run 1.13 ×), so it does not
    pay and is not the default. The progress bar shows single solves only.
    """
    from voxlung.mechanics.problem import progress_callback

    say = say or (lambda s: None)
    solver = None
    out = {}
    systems = {}
    first = None
    for name, prob in problems.items():
        reuse = first is not None and prob.same_operator(first.problem)
        systems[name] = prob.discretise(operator_of=first if reuse else None)
        first = first or systems[name]
    names = list(problems)
    pair = (block and len(names) == 2 and solver_spec.method == "gmg"
            and systems[names[1]].operator is first.operator)
    # the pair path runs on box arrays (GeometricMultigrid.supports_pair)
    solver = (first.solver(solver_spec.method, {"storage": "box"} if pair else None)
              if names else None)
    if pair:
        say(f"solving the {' and '.join(names)} patterns together (block CG)")
        xs, infos = solver.solve_pair(*(systems[n].rhs for n in names), rtol=solver_spec.rtol,
                                      maxiter=solver_spec.maxiter)
        return {n: systems[n].solution(x, info) for n, x, info in zip(names, xs, infos,
                                                                      strict=True)}
    for name in names:
        say(f"solving the {name} pattern")
        system = systems[name]
        if system.operator is not solver.operator:
            solver.update(system)
        callback, bar = progress_callback(progress, solver_spec.rtol)
        try:
            x, info = solver.solve(system.rhs, rtol=solver_spec.rtol,
                                   maxiter=solver_spec.maxiter, callback=callback)
        finally:
            if bar is not None:
                bar.close()
        out[name] = system.solution(x, info)
    return out


def _cycle_stats(res: CycleResult) -> dict:
    model, k = res.model, res.peak_index
    lungs = model.lungs
    p = res.patterns["pressure"]
    grid = model.grid
    # breath part of the motion at end-inhale (what a 4DCT pair shows)
    breath = res.factors["pressure"][k] * p.displacement
    mag = np.linalg.norm(breath, axis=-1)[lungs]
    # lung base: the inferior 15 % of the lungs' SI extent (world z, superior +)
    zs = grid.world_from_index(np.argwhere(lungs)[:, ::-1])[:, 2]
    base = zs <= zs.min() + 0.15 * (zs.max() - zs.min())
    si = breath[lungs][base, 2]
    # strain of the whole field at the peak (pressure and gravity)
    u_nodes = sum(res.factors[n][k] * grid.vector_to_lattice(s.nodal_displacement)
                  for n, s in res.patterns.items())
    lo, hi = p.problem.crop
    vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    eps = voxel_strain(u_nodes, grid.spacing, lungs[vs])
    pe = np.abs(principal_strains(eps)).max(axis=1)
    stats = {
        "peak_displacement_mm": float(mag.max()),
        "mean_displacement_mm": float(mag.mean()),
        "base_motion_mm": float(np.percentile(np.abs(si), 95)),
        "base_motion_direction": "inferior" if np.median(si) < 0 else "superior",
        "peak_principal_strain": float(np.percentile(pe, 99)),
        "max_principal_strain": float(pe.max()),
        "solver": {n: s.info.as_dict() for n, s in res.patterns.items()},
        "solves": len(res.patterns),
    }
    if "gravity" in res.patterns:
        g = np.linalg.norm(res.patterns["gravity"].displacement, axis=-1)[lungs]
        stats["gravity_peak_displacement_mm"] = float(g.max())
        stats["gravity_mean_displacement_mm"] = float(g.mean())
        stats["gravity_reference"] = res.scene.loading.gravity_reference
    ranges = QUIET_BREATHING
    stats["in_quiet_breathing_range"] = {
        "tidal_volume_ml": _inside(res.calibration["tidal_volume_ml"],
                                   ranges["tidal_volume_ml"])
        and res.calibration.get("breath", "inflation") == "inflation",
        "base_motion_mm": _inside(stats["base_motion_mm"], ranges["base_motion_mm"]),
        "compliance_ml_per_cmh2o": _inside(res.calibration["compliance_ml_per_cmh2o"],
                                           ranges["compliance_ml_per_cmh2o"]),
    }
    return stats


def _inside(v, rng) -> bool:
    return bool(rng[0] <= v <= rng[1])


def sample_nodal(sol, points_mm: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of a solution's nodal displacement at world points (n, 3) mm."""
    from scipy.ndimage import map_coordinates

    ng = sol.node_grid
    idx = ng.index_from_world(points_mm)  # (n, 3) as (x, y, z) indices
    coords = np.asarray(idx)[:, ::-1].T
    return np.stack([map_coordinates(sol.nodal_displacement[..., c], coords, order=1,
                                     mode="nearest") for c in range(3)], axis=-1)


def _landmark_trajectories(res: CycleResult) -> np.ndarray:
    X = res.model.landmarks
    if res.poro is not None:  # the stepped poroelastic field, not the drained superposition
        return X[None] + res.poro.sample(X)
    per = {n: sample_nodal(s, X) for n, s in res.patterns.items()}
    u = superpose(per, res.factors)
    return X[None] + u


def timed(fn, *a, **k):
    """``(result, seconds)`` of a call."""
    t0 = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0
