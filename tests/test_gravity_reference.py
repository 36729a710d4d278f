"""``loading.gravity_reference``: the CT as the gravity-loaded state ("ct") or as the unloaded
geometry gravity is ramped onto ("unloaded", the behaviour before the key).

With "ct" the cycle's motion is relative to the loaded state, so it starts and ends at the CT;
in the linear model the gravity displacement is already in the image and the motion with
gravity is exactly the motion without it (superposition: ``u(t) − u_g = a_p(t) u_p``). With
large deformation the motion is ``u(t) − u_g`` and gravity acts only through the state it
loads (the tangent at ``u_g``). "unloaded" reproduces the numbers of the code before the key.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from voxlung.pipeline.cycle import ellipsoid_lungs, sample_nodal, solve_cycle
from voxlung.scene import GravityReferenceError, SceneError, parse_scene
from voxlung.scene.breathing import gravity_ramp

BASE = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
        "material": {"E": 1000.0, "density": 250.0},
        "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
        "time": {"dt_s": 0.5}, "solver": {"rtol": 1e-10},
        # the chest wall on in every variant: the same operator with gravity on and off
        "effects": {"gravity": True, "chest_wall": True, "nonlinear_geometry": False}}


def _scene(reference: str | None = None, **sections):
    d = {k: dict(v) for k, v in BASE.items()}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    if reference is not None:
        d["loading"]["gravity_reference"] = reference
    return parse_scene(d)


@pytest.fixture(scope="module")
def model():
    """Two 5 mm ellipsoid lungs (16 × 12 × 16 voxels) with three landmarks in the lungs."""
    m = ellipsoid_lungs((16, 12, 16), (5.0, 5.0, 5.0), gradient=0.8)
    X = m.grid.world_from_index(np.argwhere(m.lungs)[:, ::-1])
    return dataclasses.replace(m, landmarks=X[[0, len(X) // 2, len(X) - 1]])


def _cycle(scene, model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the toy's large strain, deflation notes
        return solve_cycle(scene, model)


# ------------------------------------------------------------------ the key
def test_default_is_ct_and_a_bad_value_is_a_named_scene_error():
    assert parse_scene({}).loading.gravity_reference == "ct"
    assert _scene("unloaded").loading.gravity_reference == "unloaded"
    with pytest.raises(GravityReferenceError, match="'loaded'.*\"ct\".*\"unloaded\""):
        _scene("loaded")
    with pytest.raises(GravityReferenceError):
        _scene(1)
    assert issubclass(GravityReferenceError, SceneError)


def test_a_ramp_with_the_ct_reference_is_refused():
    """``gravity_ramp_s`` only means something when gravity is ramped onto the CT."""
    with pytest.raises(GravityReferenceError, match="gravity_ramp_s = 2.*unloaded"):
        _scene(loading={"gravity_ramp_s": 2.0})
    assert _scene("unloaded", loading={"gravity_ramp_s": 2.0}).loading.gravity_ramp_s == 2.0


# ------------------------------------------------------------------ linear
def test_ct_cycle_starts_and_ends_at_the_ct_and_equals_the_cycle_without_gravity(model):
    """Linear consequence of "the CT is the loaded state": u_g is in the image, the motion is
    a_p(t) u_p, equal to the cycle with gravity off (same operator: the chest wall on) to the
    solver's tolerance, while the sag it leaves out is over a millimetre."""
    ct = _cycle(_scene("ct"), model)
    off = _cycle(_scene(effects={"gravity": False}), model)
    assert "gravity" in ct.patterns and ct.stats["gravity_peak_displacement_mm"] > 1.0
    assert ct.stats["gravity_reference"] == "ct"
    np.testing.assert_array_equal(ct.factors["gravity"], 0.0)  # no ramp, no part in the motion
    n = len(ct.times_s) - 1
    assert ct.times_s[n] == pytest.approx(ct.scene.time.period_s)
    for k in (0, n):  # closes at t = 0 and at the end of the period
        assert np.abs(ct.displacement(k)).max() <= 1e-9
        np.testing.assert_allclose(ct.landmarks_mm[k], model.landmarks, rtol=0, atol=1e-9)
    scale = np.abs(off.displacement(off.peak_index)).max()
    assert scale > 1.0
    for k in range(n + 1):
        assert np.abs(ct.displacement(k) - off.displacement(k)).max() <= 1e-8 * scale
    np.testing.assert_allclose(ct.volume_ml, off.volume_ml, rtol=0, atol=1e-9)
    assert ct.amplitude_Pa == pytest.approx(off.amplitude_Pa, rel=1e-9)


#: the cycle of this scene with gravity (then always ramped onto the CT) before
#: ``gravity_reference`` existed (main at b25ddf9): max |u| (mm) and Σ u_y over the voxels
#: (mm) at output times 1, 3, 6, 10 and the volume change (mL) at every time
OLD_MAX_U = {1: 2.786030918891919, 3: 5.799353718077118, 6: 5.7573731279738976,
             10: 5.453322798023039}
OLD_SUM_UY = {1: 774.5264098748727, 3: 1549.0528197497972, 6: 1549.0528197497877,
              10: 1549.0528197497179}
OLD_VOLUME = [0.0, 2.1966991411008925, 7.499999999999997, 12.803300858899105, 15.0,
              13.99519052838329, 11.249999999999998, 7.499999999999999, 3.750000000000001,
              1.0048094716167086, 0.0]


def test_unloaded_reproduces_the_cycle_before_the_key(model):
    """Regression: "unloaded" is the old behaviour (gravity ramped in over 1 s onto the CT),
    numbers recorded with the code before this key; the cycle does not close there."""
    res = _cycle(_scene("unloaded"), model)
    np.testing.assert_array_equal(res.factors["gravity"], gravity_ramp(res.times_s, 1.0))
    for k, v in OLD_MAX_U.items():
        u = res.displacement(k)
        assert float(np.abs(u).max()) == pytest.approx(v, rel=1e-7)
        assert float(u[..., 1].sum()) == pytest.approx(OLD_SUM_UY[k], rel=1e-7)
    np.testing.assert_allclose(res.volume_ml, OLD_VOLUME, rtol=1e-7, atol=1e-9)
    assert np.abs(res.displacement(len(res.times_s) - 1)).max() > 5.0  # the sag stays


# ------------------------------------------------------------------ large deformation
@pytest.fixture(scope="module")
def nonlinear(model):
    t = {"dt_s": 1.0}
    return (_cycle(_scene("ct", time=t, effects={"nonlinear_geometry": True}), model),
            _cycle(_scene(time=t, effects={"nonlinear_geometry": True, "gravity": False}),
                   model))


def test_nonlinear_ct_cycle_closes_at_the_ct(nonlinear):
    """u(t) − u_g: 0 at t = 0 (the same loads as u_g) and, to Newton's tolerance, at the
    end of the period (the same loads again, reached along the cycle)."""
    ct, _ = nonlinear
    assert ct.transient is not None and ct.stats["nonlinear"]["gravity_reference"] == "ct"
    assert ct.stats["nonlinear"]["states"] == len(ct.times_s)
    n = len(ct.times_s) - 1
    assert np.abs(ct.transient.nodal_displacement[0]).max() == 0.0
    assert np.abs(ct.transient.nodal_displacement[n]).max() <= 1e-9
    assert abs(ct.volume_ml[0]) == 0.0 and abs(ct.volume_ml[n]) <= 1e-9


def test_nonlinear_ct_motion_is_the_state_difference_and_gravity_acts_through_it(nonlinear):
    """The peak motion equals u(full gravity, a_p) − u(full gravity, 0), each solved
    separately (gravity at full from rest, no ramp), and differs from the motion without
    gravity by more than the solver tolerance: the tangent at u_g is not the tangent at 0."""
    from voxlung.mechanics.nonlinear import solve_nonlinear_sequence

    ct, off = nonlinear
    k = ct.peak_index
    systems = {n: s.system for n, s in ct.patterns.items()}
    seq = solve_nonlinear_sequence(
        systems, {"pressure": [0.0, ct.factors["pressure"][k]], "gravity": [1.0, 1.0]},
        follower="pressure", rtol=1e-10)
    direct = seq.nodal_displacement[1] - seq.nodal_displacement[0]
    got = ct.transient.nodal_displacement[k]
    scale = np.abs(direct).max()
    assert scale > 1.0
    assert np.abs(got - direct).max() <= 1e-6 * scale
    diff = np.abs(got - off.transient.nodal_displacement[k]).max()
    # measured: St Venant–Kirchhoff (the default law) 0.85 of 3.16 mm (27 %), neo-Hookean
    # (softer in tension) 2.40 of 3.42 mm (70 %): gravity's sag changes the tangent a lot
    assert 1e-3 * scale < diff < scale
    # the landmarks follow the same relative motion
    X = ct.model.landmarks
    ng = ct.transient.system.node_grid
    from types import SimpleNamespace

    u_lm = sample_nodal(SimpleNamespace(node_grid=ng, nodal_displacement=got), X)
    np.testing.assert_allclose(ct.landmarks_mm[k], X + u_lm, rtol=0, atol=1e-12)


def test_poroelastic_large_deformation_with_the_ct_reference_is_refused_before_solving(
        model, monkeypatch):
    """That cycle would need the gravity equilibrium as its initial state: a named error
    that says what to set, before any solve."""
    import voxlung.pipeline.cycle as cycle
    from voxlung.scene.effects import EffectNotAvailableError

    def boom(*a, **k):
        raise AssertionError("solved before refusing")

    monkeypatch.setattr(cycle, "solve_patterns", boom)
    sc = _scene("ct", time={"period_s": 1.0, "inhale_s": 0.4, "dt_s": 0.1},
                effects={"poroelastic": True, "nonlinear_geometry": True, "inertia": False})
    with pytest.raises(EffectNotAvailableError, match='gravity_reference = "unloaded"'):
        cycle.solve_cycle(sc, model)
