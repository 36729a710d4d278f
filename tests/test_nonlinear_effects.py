"""Geometric nonlinearity and inertia as scene effects: "auto" turns them on when the numbers
call for them, the cycle then runs the SVK sequence or Newmark, and the seed's parameters
leave inertia off with the reason.

Also: a sequence of SVK equilibria reached one from another equals each solved from rest
(hyperelastic, so the path does not matter away from instabilities).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.dynamics import DynamicSolution
from voxlung.mechanics.nonlinear import (
    NonlinearSequence,
    solve_nonlinear,
    solve_nonlinear_sequence,
)
from voxlung.pipeline.cycle import ellipsoid_lungs, scene_numbers, solve_cycle
from voxlung.scene import parse_scene
from voxlung.scene.effects import BUILT_EFFECTS, decide_effects

BASE = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
        "material": {"E": 1000.0, "density": 250.0},
        "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
        "time": {"dt_s": 0.5}, "solver": {"rtol": 1e-10},
        "effects": {"gravity": False, "chest_wall": False}}


def _scene(**sections):
    d = {k: dict(v) for k, v in BASE.items()}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return parse_scene(d)


@pytest.fixture(scope="module")
def toy():
    return ellipsoid_lungs(shape_zyx=(12, 10, 14), spacing_mm=(10.0, 10.0, 10.0))


def test_both_effects_are_built():
    assert {"nonlinear_geometry", "inertia"} <= BUILT_EFFECTS


def test_seed_parameters_leave_inertia_off_with_the_reason(toy):
    sc = _scene(material={"E": 1000.0, "density": 700.0}, time={"period_s": 5.0})
    model = dataclasses.replace(toy, density=np.where(toy.lungs, 700.0, 0.0))
    d = decide_effects(sc, scene_numbers(sc, model))["inertia"]
    assert not d.enabled and "quasi-static" in d.reason and d.number < 0.01
    res = solve_cycle(sc, model)
    assert res.transient is None and "inertia" not in res.stats


def test_short_period_calls_for_inertia_and_the_cycle_is_dynamic(toy):
    """E = 1 kPa, ρ = 250 kg/m³, lungs ~0.1 m tall: the first mode (~5 Hz) is near a 0.5 s
    breath, so "auto" keeps inertia; the cycle is then stepped by Newmark (substeps chosen
    for a 1 % period error) and differs from the quasi-static one."""
    sc = _scene(time={"period_s": 0.5, "inhale_s": 0.2, "dt_s": 0.05},
                effects={"inertia": "auto", "nonlinear_geometry": False})
    d = decide_effects(sc, scene_numbers(sc, toy))["inertia"]
    assert d.enabled and "dynamics matter" in d.reason
    res = solve_cycle(sc, toy)
    assert isinstance(res.transient, DynamicSolution)
    info = res.stats["inertia"]
    assert info["period_error"] <= 0.01 and info["max_difference_mm"] > 0
    assert info["tidal_volume_ml"] > 0 and len(res.volume_ml) == res.times_s.size
    u_dyn = res.displacement(5)
    u_qs = res.factors["pressure"][5] * res.patterns["pressure"].displacement
    assert np.abs(u_dyn - u_qs).max() > 0.01 * np.abs(u_qs).max()


def test_large_calibrated_volume_change_calls_for_nonlinearity(toy):
    """A 40 % inflation: the predicted strain ΔV/(3V) ≈ 0.13 > 0.1 turns the nonlinear effect
    on, and the cycle is the SVK sequence (different from the linear one by millimetres)."""
    V = toy.lung_volume_ml
    sc = _scene(loading={"target_volume_ml": 0.4 * V}, time={"dt_s": 1.0},
                effects={"nonlinear_geometry": "auto", "inertia": False})
    d = decide_effects(sc, scene_numbers(sc, toy))["nonlinear_geometry"]
    assert d.enabled and "large strain" in d.reason
    res = solve_cycle(sc, toy)
    assert isinstance(res.transient, NonlinearSequence)
    info = res.stats["nonlinear"]
    assert info["max_difference_mm"] > 1.0 and info["newton_iterations"] > 0
    # the volume is the deformed pleura's: near the calibrated (linear) tidal volume, not equal
    assert len(res.volume_ml) == res.times_s.size and res.volume_ml[0] == 0.0
    lin, nl = info["linear_quasistatic_tidal_volume_ml"], info["tidal_volume_ml"]
    assert lin == pytest.approx(0.4 * V, rel=1e-6) and 0.5 * lin < nl < 2 * lin and nl != lin
    k = res.peak_index
    assert not np.allclose(res.displacement(k), res.factors["pressure"][k]
                           * res.patterns["pressure"].displacement)


def test_small_volume_change_keeps_the_linear_cycle(toy):
    sc = _scene(effects={"nonlinear_geometry": "auto", "inertia": "auto"})
    res = solve_cycle(sc, toy)
    assert not res.decisions["nonlinear_geometry"].enabled and res.transient is None


def _block(**kw):
    shape = (4, 3, 3)
    E = np.random.default_rng(5).uniform(500.0, 2000.0, shape)
    return MechanicsProblem(box_grid(shape, (1.0, 1.0, 1.0)), np.ones(shape, bool), E, nu=0.3,
                            fixed_nodes=(Dirichlet.clamp("-z"),), **kw)


def test_sequence_equals_each_state_solved_from_rest():
    pressure = _block(pressure=Pressure(1.0, on="+z"))
    gravity = _block(density=1000.0, gravity=(0.0, 9.81, 0.0))
    fac = {"p": np.array([0.0, -40.0, -80.0, -20.0]), "g": np.array([0.0, 1.0, 2.0, 2.0])}
    seq = solve_nonlinear_sequence({"p": pressure.discretise(), "g": gravity.discretise()},
                                   fac, rtol=1e-11)
    assert seq.nodal_displacement.shape[0] == 4
    for k in (2, 3):
        direct = solve_nonlinear(_block(pressure=Pressure(fac["p"][k], on="+z"),
                                        density=1000.0 * fac["g"][k], gravity=(0.0, 9.81, 0.0)),
                                 rtol=1e-11)
        ref = np.abs(direct.nodal_displacement).max()
        assert np.abs(seq.nodal_displacement[k] - direct.nodal_displacement).max() <= 1e-8 * ref
    assert np.abs(seq.nodal_displacement[0]).max() == 0.0


def test_time_limit_stops_a_sequence_with_the_named_error_and_the_states_reached():
    from voxlung.errors import NonlinearConvergenceError
    from voxlung.mechanics.nonlinear import time_limit

    pressure = _block(pressure=Pressure(1.0, on="+z"))
    systems = {"p": pressure.discretise()}
    fac = {"p": np.array([0.0, -40.0, -80.0])}
    free = solve_nonlinear_sequence(systems, fac, rtol=1e-10)
    with time_limit(600.0):  # a limit that does not bind changes nothing
        capped = solve_nonlinear_sequence(systems, fac, rtol=1e-10)
    assert np.array_equal(capped.nodal_displacement, free.nodal_displacement)
    timed = [a.elapsed_s for per in capped.attempts for a in per]  # each attempt timed
    assert timed and min(timed) > 0.0
    with pytest.raises(NonlinearConvergenceError, match="time limit of 1e-09 s") as exc:
        with time_limit(1e-9):
            solve_nonlinear_sequence(systems, fac, rtol=1e-10)
    assert exc.value.last_converged.nodal_displacement.shape[0] == 0
    with pytest.raises(NonlinearConvergenceError, match="time limit"):
        with time_limit(1e-9):
            solve_nonlinear(_block(pressure=Pressure(-40.0, on="+z")))
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(InputError, match="time_limit"):
            with time_limit(bad):
                pass


def test_sequence_with_a_follower_pressure_matches_the_closed_form():
    """Hydrostatic box (see test_nonlinear): a follower pressure p gives F = λI with
    (3K/2)(λ² − 1)/λ = −p at every state of the sequence, inflation and compression alike."""
    from voxlung.mechanics.loads import FaceSet

    shape, h = (3, 3, 3), (1.0, 1.2, 0.8)
    unit = MechanicsProblem(box_grid(shape, h), np.ones(shape, bool), 1000.0, nu=0.3,
                            fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z")),
                            pressure=Pressure(1.0, on=FaceSet.exposed()))
    p = np.array([0.0, 50.0, 100.0, -50.0, -100.0])
    seq = solve_nonlinear_sequence({"pressure": unit.discretise()}, {"pressure": p},
                                   rtol=1e-11, follower="pressure", law="svk")
    K = 1000.0 / (3 * (1 - 2 * 0.3))
    lam = 1.0 + seq.nodal_displacement[:, 0, 0, -1, 0] / (3 * h[0])
    assert np.abs(1.5 * K * (lam ** 2 - 1) / lam + p).max() <= 1e-8 * np.abs(p).max()
    with pytest.raises(InputError, match="follower"):
        solve_nonlinear_sequence({"pressure": unit.discretise()}, {"pressure": p},
                                 follower="gravity")


def test_two_transient_effects_together_are_a_named_error_before_any_solve(toy, monkeypatch):
    import voxlung.mechanics.problem as problem
    from voxlung.scene.effects import EffectNotAvailableError

    monkeypatch.setattr(problem.MechanicsProblem, "discretise",
                        lambda self: (_ for _ in ()).throw(AssertionError("solved")))
    sc = _scene(effects={"nonlinear_geometry": True, "inertia": True})
    with pytest.raises(EffectNotAvailableError, match="nonlinear_geometry and inertia"):
        solve_cycle(sc, toy)
