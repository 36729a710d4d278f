"""Quasi-static Biot poroelasticity (Q1 displacement – P0 pressure, TPFA Darcy) against
Terzaghi, Mandel and Cryer; drained limit; fixed-stress vs monolithic; bad input.

Constants of the issue (Pa, m², Pa·s): G = 3, K_u = 9.76, α = 0.6, M = 16, k = 1.5,
μ_f = 1 → ν = 0.2, ν_u ≈ 0.3606, B ≈ 0.984, c ≈ 13.95 m²/s, p₀ ≈ 0.698 (Terzaghi).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.mechanics import MechanicsProblem
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.loads import FaceSet
from voxlung.mechanics.poro import BiotMaterial, PoroelasticProblem, solve_poroelastic
from voxlung.mechanics.poro_analytic import (
    ISSUE_CONSTANTS,
    BiotConstants,
    consolidation_coefficient,
    cryer_case,
    cryer_pressure,
    mandel_case,
    mandel_pressure,
    mandel_vertical_strain,
    terzaghi_case,
    terzaghi_degree,
    terzaghi_pressure,
    terzaghi_settlement,
)

B = ISSUE_CONSTANTS


# ----------------------------------------------------------------------------- the series
def test_biot_constants_and_consolidation_coefficient_forms():
    assert B.nu == pytest.approx(0.2, abs=1e-12)
    assert B.nu_u == pytest.approx(0.3606, abs=1e-4)
    assert B.B == pytest.approx(0.984, abs=1e-3)
    assert B.c == pytest.approx(13.95, abs=0.01)
    # Cheng & Detournay (1988) and Detournay & Cheng (1993) forms: the same c ...
    nu, nu_u, G, k = B.nu, B.nu_u, B.G, B.kappa
    c_cd = 2 * k * B.B ** 2 * G * (1 - nu) * (1 + nu_u) ** 2 / (9 * (1 - nu_u) * (nu_u - nu))
    c_dc = 2 * k * G * (1 - nu) * (nu_u - nu) / (B.alpha ** 2 * (1 - nu_u) * (1 - 2 * nu) ** 2)
    assert c_cd == pytest.approx(consolidation_coefficient(B), rel=1e-12)
    assert c_dc == pytest.approx(consolidation_coefficient(B), rel=1e-12)
    # ... and (1 − 2ν) in place of (1 − 2ν)² is off by the factor 1 − 2ν
    wrong = 2 * k * G * (1 - nu) * (nu_u - nu) / (B.alpha ** 2 * (1 - nu_u) * (1 - 2 * nu))
    assert wrong / B.c == pytest.approx(1 - 2 * nu, rel=1e-12)


def test_terzaghi_series_known_values():
    assert terzaghi_degree(0.197) == pytest.approx(0.5, abs=1e-3)
    assert terzaghi_degree(0.848) == pytest.approx(0.9, abs=1e-3)
    H = 1.0
    p0 = B.alpha * B.M / (B.K_u + 4 * B.G / 3)
    assert p0 == pytest.approx(0.698, abs=1e-3)
    t_small = 1e-4 * H ** 2 / B.c
    assert terzaghi_pressure(B, 0.0, t_small, H=H) == pytest.approx(p0, rel=1e-6)
    assert terzaghi_pressure(B, H, t_small, H=H) == pytest.approx(0.0, abs=1e-12)
    assert terzaghi_settlement(B, 0.0, H=H) == pytest.approx(-H / (B.K_u + 4 * B.G / 3),
                                                             rel=1e-3)
    assert terzaghi_settlement(B, 1e3, H=H) == pytest.approx(-H / (B.K + 4 * B.G / 3),
                                                             rel=1e-12)


def test_mandel_series_limits_and_overshoot():
    a = 1.0
    p0 = B.B * (1 + B.nu_u) / 3  # F = a: mean stress 1
    x = np.linspace(0, 0.6, 5)
    assert np.max(np.abs(mandel_pressure(B, x, 1e-7, a=a, n=1000) - p0)) < 2e-3 * p0
    assert mandel_vertical_strain(B, 1e-9, a=a) == pytest.approx(-(1 - B.nu_u) / (2 * B.G),
                                                                  rel=1e-3)
    assert mandel_vertical_strain(B, 1e3, a=a) == pytest.approx(-(1 - B.nu) / (2 * B.G),
                                                                 rel=1e-12)
    T = np.linspace(0.005, 0.3, 300)
    pc = mandel_pressure(B, 0.0, T * a ** 2 / B.c, a=a).ravel() / p0
    assert 1.04 < pc.max() < 1.06  # the Mandel–Cryer overshoot, ≈ 1.050 at T ≈ 0.056


def test_cryer_series_limits_and_incompressible_form():
    R = 1.0
    assert np.allclose(cryer_pressure(B, np.array([0.3, 0.6]), 1e-9, R=R, n=800), B.B,
                       rtol=2e-3)
    T = np.linspace(0.002, 0.3, 300)
    pc = cryer_pressure(B, 0.0, T / B.c, R=R).ravel() / B.B
    assert 1.17 < pc.max() < 1.19
    # incompressible constituents: Verruijt (2015) §3.3 series in η = (1 − ν)/(1 − 2ν)
    bi = BiotConstants(3.0, 4.0, 1.0, 1e12, 1.0)
    from voxlung.mechanics.poro_analytic import cryer_roots

    xi = np.sqrt(cryer_roots(bi))
    eta = (1 - bi.nu) / (1 - 2 * bi.nu)
    Ts = np.array([0.01, 0.05, 0.3])
    v = np.sum(eta * (np.sin(xi) - xi) / ((eta - 1) * np.sin(xi) + eta * xi * np.cos(xi) / 2)
               * np.exp(-xi ** 2 * Ts[:, None]), axis=1)
    assert np.allclose(cryer_pressure(bi, 0.0, Ts / bi.c, R=R).ravel(), v, rtol=1e-6)


# ----------------------------------------------------------------------------- Terzaghi
def _terzaghi_times():
    return np.concatenate([[0.0], np.arange(1, 81) * 0.0025, 0.2 + np.arange(1, 121) * 0.005])


@pytest.fixture(scope="module")
def terzaghi():
    case = terzaghi_case(20)
    T = _terzaghi_times()
    return case, T, case.solve(T, scheme="monolithic")


@pytest.mark.parametrize("Tv", [0.05, 0.2, 0.8])
def test_terzaghi_pressure_within_2_percent(terzaghi, Tv):
    """Column of 20 voxels: measured max |p − p_series| / p₀ = 0.86 %, 0.17 %, 0.21 % at
    T_v = 0.05, 0.2, 0.8 (ΔT_v = 0.0025 then 0.005)."""
    case, T, sol = terzaghi
    k = int(np.argmin(np.abs(T - Tv)))
    nz = sol.pressure_cropped.shape[1]
    z = (np.arange(nz) + 0.5) / nz * case.length_m
    exact = terzaghi_pressure(B, z, case.time(T[k]), H=case.length_m)
    p0 = B.alpha * B.M / (B.K_u + 4 * B.G / 3)
    err = np.max(np.abs(sol.pressure_cropped[k, :, 0, 0] - exact))
    assert err <= 0.02 * p0
    assert err <= 0.02 * exact.max()


def test_terzaghi_settlement_undrained_and_drained_limits(terzaghi):
    case, T, sol = terzaghi
    Md, Mu = B.oedometric
    H_mm = case.length_m * 1e3
    uz = sol.nodal_displacement[:, -1, 0, 0, 2]  # top node, mm
    assert uz[0] == pytest.approx(-H_mm / Mu, rel=1e-10)  # undrained: exact on the lattice
    late = case.solve([0.0, 1e3, 1e6, 1e9], scheme="monolithic")  # T_v, BE: fully drained
    assert late.nodal_displacement[-1, -1, 0, 0, 2] == pytest.approx(-H_mm / Md, rel=1e-8)
    assert np.abs(late.pressure_cropped[-1]).max() < 1e-8


def test_no_pressure_oscillation_at_the_first_tiny_step():
    """Undrained limit: the first step (ΔT_v = 1e-6) leaves a boundary layer thinner than a
    voxel. Equal-order Galerkin overshoots p₀ there; Q1–P0 with TPFA stays in [0, p₀] and
    monotone in depth."""
    case = terzaghi_case(20)
    sol = case.solve([0.0, 1e-6], scheme="monolithic")
    p = sol.pressure_cropped[1, :, 0, 0]
    p0 = sol.pressure_cropped[0, 0, 0, 0]
    assert np.all(p >= 0) and np.all(p <= p0 * (1 + 1e-12))
    assert np.all(np.diff(p) <= 1e-14)  # decreasing towards the drained top


def test_no_checkerboard_in_the_undrained_incompressible_limit():
    """A strip footing (load on half the top) in plane strain, incompressible constituents
    (M = 1e12 Pa, ν_u → 0.5): the undrained pressure has no zigzag (no local extremum between
    neighbours larger than 1 % of the peak; measured 0.14 %)."""
    from voxlung.mechanics import Dirichlet, Pressure
    from voxlung.mechanics.analytic import rollers

    n = 16
    grid = box_grid((n, 1, n), (1.0, 1.0, 1.0))
    top = np.zeros((n, 1, n), bool)
    top[-1, 0, :n // 2] = True
    mech = MechanicsProblem(grid, np.ones((n, 1, n), bool), 1000.0, nu=0.3,
                            fixed_nodes=rollers("-x", "+x", "-y", "+y")
                            + (Dirichlet.clamp("-z"),),
                            pressure=Pressure(100.0, on=FaceSet.exposed(top)))
    mat = BiotMaterial(permeability_m2=1e-9, viscosity_Pa_s=1e-3, alpha=1.0,
                       biot_modulus_Pa=1e12)
    sol = solve_poroelastic(PoroelasticProblem(mech, mat, drain_faces=FaceSet.side("+z")),
                            [0.0], scheme="monolithic")
    p = sol.pressure_cropped[0, :, 0, :]
    zig = 0.0
    for ax in (0, 1):
        d = np.diff(p, axis=ax)
        a, b = (d[:-1], d[1:]) if ax == 0 else (d[:, :-1], d[:, 1:])
        zig = max(zig, float(np.where(a * b < 0, np.minimum(abs(a), abs(b)), 0).max()))
    assert zig < 0.01 * p.max()
    assert p.max() == pytest.approx(100.0, rel=0.1)  # the load is carried by the air


# ----------------------------------------------------------------------------- schemes
def test_fixed_stress_agrees_with_monolithic_and_reports_iterations():
    case = terzaghi_case(12)
    T = np.concatenate([[0.0], np.arange(1, 11) * 0.01])
    mono = case.solve(T, scheme="monolithic")
    fs = case.solve(T, scheme="fixed-stress", tol=1e-10, mech_method="gmg")
    dp = np.abs(fs.pressure_cropped - mono.pressure_cropped).max()
    du = np.abs(fs.nodal_displacement - mono.nodal_displacement).max()
    assert dp <= 1e-7 * np.abs(mono.pressure_cropped).max()
    assert du <= 1e-7 * np.abs(mono.nodal_displacement).max()
    assert all(2 <= it <= 60 for it in fs.iterations)
    assert all(h[-1] <= 1e-10 for h in fs.histories)
    # the mechanics solver (its multigrid) was built once for all iterations of all steps
    pre = fs.system.mech_solver().preconditioner.describe()
    assert pre.get("builds", 1) == 1
    assert fs.summary()["iterations_max"] == max(fs.iterations)


def _block_lung(k=1.0e-5):
    """A small 3-D block 'lung' with a hilum voxel on one face, pleural suction."""
    shape = (6, 5, 7)
    grid = box_grid(shape, (2.0, 2.0, 2.0))
    mask = np.ones(shape, bool)
    anchors = np.zeros(shape, bool)
    anchors[:, 2, 0] = True
    hilum = np.zeros(shape, bool)
    hilum[3, 2, 0] = True
    mech = MechanicsProblem(grid, mask, 1000.0, nu=0.3, anchors=anchors, pleural_pressure=-50.0)
    mat = BiotMaterial(permeability_m2=k)
    return mech, mat, hilum


@pytest.mark.parametrize("scheme", ["fixed-stress", "monolithic"])
def test_drained_limit_equals_the_elastic_solve(scheme):
    mech, mat, hilum = _block_lung(k=1e6)
    prob = PoroelasticProblem(mech, mat, drain_voxels=hilum)
    sol = solve_poroelastic(prob, [0.0, 1.0, 2.0], scheme="fixed-stress" if scheme ==
                            "fixed-stress" else "monolithic", tol=1e-12)
    ref = mech.solve(method="direct", rtol=1e-12).nodal_displacement
    err = np.abs(sol.nodal_displacement[-1] - ref).max() / np.abs(ref).max()
    assert err < 1e-6
    assert np.abs(sol.pressure[-1]).max() < 1e-6 * 50.0


def test_air_through_the_hilum_balances_the_volume_change():
    mech, mat, hilum = _block_lung(k=1e-9)
    t = np.linspace(0, 1.0, 11)
    prob = PoroelasticProblem(mech, mat, drain_voxels=hilum,
                              load_factor=lambda s: np.sin(np.pi * s / 2.0) ** 2)
    sol = solve_poroelastic(prob, t, scheme="monolithic")
    dV = sol.volume_change_ml
    air_in = -sol.air_through_drains_ml
    assert dV[-1] > 0
    # the compressed air (p/M, M = K_air/φ) is the only difference: far below 1 %
    assert np.max(np.abs(air_in - dV)) <= 0.01 * np.abs(dV).max()
    assert np.abs(sol.pressure).max() > 0.01  # the air did resist


# ----------------------------------------------------------------------------- Mandel, Cryer
def test_mandel_centre_pressure_overshoot_within_5_percent():
    """Plane-strain quarter slab 16 × 8 voxels: peak centre pressure / p₀ measured 1.048 vs
    the series' 1.050 (at T = 0.054 vs 0.056)."""
    case = mandel_case(16)
    T = np.concatenate([[0.0], np.arange(1, 61) * 0.002])
    sol = case.solve(T, scheme="monolithic")
    a = case.length_m
    h = a / 16
    p0 = B.B * (1 + B.nu_u) / 3
    p = sol.pressure_cropped[:, 0, 0, 0] / p0  # the voxel next to the centre
    exact = mandel_pressure(B, h / 2, case.time(T), a=a, F=a).ravel() / p0
    assert p[0] == pytest.approx(1.0, rel=1e-3)  # undrained (the plate strain from 200 terms)
    assert p.max() > 1.02  # the overshoot is there
    assert abs(p.max() / exact.max() - 1) < 0.05
    assert abs((p.max() - 1) / (exact.max() - 1) - 1) < 0.1  # the overshoot itself, 10 %
    assert np.max(np.abs(p[1:] - exact[1:])) < 0.02


def test_cryer_centre_overshoot_converges_as_voxels_shrink():
    """Octant of a voxelised sphere, n voxels per radius: peak centre pressure vs the series
    (1.179 B): measured errors −4.4 %, −2.6 %, −1.8 % for n = 4, 6, 8 (rate ≈ 1.2)."""
    T = np.concatenate([[0.0], np.arange(1, 33) * 0.0025])
    errs = []
    for n in (4, 6, 8):
        case = cryer_case(n)
        sol = case.solve(T, scheme="monolithic")
        p = sol.pressure_cropped[:, 0, 0, 0]
        assert p[0] == pytest.approx(B.B, rel=1e-9)  # undrained: B · load
        exact = cryer_pressure(B, 0.0, case.time(T), R=case.length_m).ravel()
        errs.append(abs(p.max() / exact.max() - 1))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.03
    rate = np.polyfit(np.log([1 / 4, 1 / 6, 1 / 8]), np.log(errs), 1)[0]
    assert rate > 0.8


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kw, what", [({"permeability_m2": 0.0}, "permeability"),
                                      ({"permeability_m2": -1e-5}, "permeability"),
                                      ({"porosity": 0.0}, "porosity"),
                                      ({"porosity": 1.0}, "porosity"),
                                      ({"porosity": 1.5}, "porosity"),
                                      ({"porosity": -0.2}, "porosity"),
                                      ({"porosity": float("nan")}, "porosity"),
                                      ({"permeability_m2": float("nan")}, "permeability"),
                                      ({"permeability_m2": np.inf}, "permeability"),
                                      ({"viscosity_Pa_s": 0.0}, "viscosity")])
def test_bad_material_is_a_named_error(kw, what):
    with pytest.raises(InputError, match=what):
        BiotMaterial(**kw)


def test_bad_hilum_is_a_named_error():
    mech, mat, hilum = _block_lung()
    with pytest.raises(InputError, match="empty"):
        PoroelasticProblem(mech, mat, drain_voxels=np.zeros_like(hilum))
    mask = mech.mask.copy()
    mask[3, 2, 0] = False
    mech2 = dataclasses.replace(mech, mask=mask, E=np.where(mask, 1000.0, 0.0))
    with pytest.raises(InputError, match="outside the lung"):
        PoroelasticProblem(mech2, mat, drain_voxels=hilum)


def test_time_step_too_large_for_a_periodic_drive_is_refused_before_solving():
    mech, mat, hilum = _block_lung()
    prob = PoroelasticProblem(mech, mat, drain_voxels=hilum, period_s=4.0)
    with pytest.raises(InputError, match="too large"):
        solve_poroelastic(prob, [0.0, 0.5, 1.0, 2.0])  # 1 s > 4 s / 8
    with pytest.raises(InputError, match="increase"):
        solve_poroelastic(prob, [0.0, 0.5, 0.5])


def test_undrained_step_with_incompressible_constituents_needs_the_monolithic_scheme():
    mech, _, hilum = _block_lung()
    mat = BiotMaterial(biot_modulus_Pa=np.inf)
    prob = PoroelasticProblem(mech, mat, drain_voxels=hilum)
    with pytest.raises(InputError, match="monolithic"):
        solve_poroelastic(prob, [0.0, 0.1])


# ----------------------------------------------------------------------------- the scene effect
def _toy_scene(dt_s=0.1, **material):
    from voxlung.scene import parse_scene

    return parse_scene({
        "scene": {"name": "poro-toy"}, "volume": {"source": "phantom"},
        "material": {"E": 1000.0, "density": 250.0, **material},
        "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
        "time": {"dt_s": dt_s, "period_s": 1.0, "inhale_s": 0.4}, "solver": {"rtol": 1e-10},
        "effects": {"nonlinear_geometry": False, "gravity": False, "inertia": False}})


@pytest.fixture(scope="module")
def small_lungs():
    from voxlung.pipeline.cycle import ellipsoid_lungs

    return ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))


def test_seed_parameters_stay_drained_and_poroelasticity_is_built(small_lungs):
    from voxlung.pipeline.cycle import scene_numbers
    from voxlung.scene import parse_scene
    from voxlung.scene.effects import BUILT_EFFECTS, decide_effects

    assert "poroelastic" in BUILT_EFFECTS
    seed = parse_scene({"material": {"E": 1000.0, "density": 700.0}})  # k 1e-5, μ 1.83e-5, 5 s
    assert seed.material.permeability_m2 == 1e-5 and seed.time.period_s == 5.0
    d = decide_effects(seed, scene_numbers(seed, small_lungs))["poroelastic"]
    assert not d.enabled and "drained" in d.reason and d.number < 1e-3


def test_poroelastic_breathing_cycle_air_through_the_hilum_is_the_volume_change(small_lungs):
    """k = 3e-10 m², period 1 s: t_c/T ≈ 0.1 → "auto" turns the effect on. The lung's volume
    lags the drained (calibrated) one and stays below it; the air through the hilum equals
    the volume change within 1 % of the tidal volume at every output (measured 0.3 %; the
    rest is the air's compression p/K_air)."""
    from voxlung.pipeline.cycle import scene_numbers, solve_cycle
    from voxlung.scene.effects import decide_effects

    sc = _toy_scene(permeability_m2=3e-10)
    d = decide_effects(sc, scene_numbers(sc, small_lungs))["poroelastic"]
    assert d.enabled and "cannot leave" in d.reason
    res = solve_cycle(sc, small_lungs)
    po = res.poro
    assert po is not None and res.stats["poroelastic"]["steps"] == len(res.times_s)
    dV = po.volume_change_ml
    air_in = -po.air_through_drains_ml
    assert np.max(np.abs(air_in - dV)) <= 0.01 * np.abs(dV).max()
    drained = res.factors["pressure"] * res.calibration["volume_per_Pa_ml"]
    assert dV.max() < drained.max()  # the air resists ...
    assert res.times_s[np.argmax(dV)] > res.times_s[np.argmax(drained)]  # ... and lags
    assert np.allclose(res.volume_ml, dV)
    assert res.displacement(3).shape == small_lungs.grid.shape + (3,)


def test_poroelastic_scene_refuses_a_too_large_step_before_any_solve(small_lungs, monkeypatch):
    import voxlung.pipeline.cycle as pipeline

    def boom(*a, **k):
        raise AssertionError("solved before checking the time step")

    monkeypatch.setattr(pipeline, "solve_patterns", boom)
    with pytest.raises(InputError, match="too large"):
        pipeline.solve_cycle(_toy_scene(dt_s=0.25, permeability_m2=3e-10), small_lungs)


@pytest.mark.parametrize("hilum, what", [("missing", "has none"), ("empty", "is empty"),
                                         ("outside", "entirely outside the lungs")])
def test_poroelastic_scene_refuses_a_bad_hilum_before_any_solve(small_lungs, monkeypatch,
                                                                hilum, what):
    import voxlung.pipeline.cycle as pipeline

    def boom(*a, **k):
        raise AssertionError("solved before checking the hilum")

    monkeypatch.setattr(pipeline, "solve_patterns", boom)
    masks = dict(small_lungs.masks)
    if hilum == "missing":
        del masks["hilum"]
    elif hilum == "empty":
        masks["hilum"] = np.zeros_like(masks["hilum"])
    else:
        out = ~small_lungs.lungs
        assert out.any()
        masks["hilum"] = out
    model = dataclasses.replace(small_lungs, masks=masks)
    with pytest.raises(InputError, match=what):
        pipeline.solve_cycle(_toy_scene(permeability_m2=3e-10), model)


def test_a_change_of_units_changes_nothing():
    from voxlung.mechanics import SI

    case = terzaghi_case(8)
    T = [0.0, 0.05, 0.1]
    a = case.solve(T, scheme="monolithic")
    mech = dataclasses.replace(case.problem.mechanics, units=SI)
    b = dataclasses.replace(case, problem=dataclasses.replace(case.problem, mechanics=mech))
    b = b.solve(T, scheme="monolithic")
    assert np.allclose(a.pressure, b.pressure, rtol=1e-10, atol=1e-14)
    assert np.allclose(a.nodal_displacement, b.nodal_displacement, rtol=1e-10, atol=1e-16)


def test_heterogeneous_permeability_uses_harmonic_face_means():
    """Two layers of k (top 10× the bottom) in the column: late in the consolidation the
    pressure decays with the slowest mode; the layered column drains slower than the
    uniform column of the top k and faster than the uniform column of the bottom k. Zero k
    outside the mask is allowed, inside it is a named error."""
    case = terzaghi_case(10)
    mask = case.problem.mechanics.mask
    k = np.where(np.arange(10)[:, None, None] >= 5, 15.0, 1.5) * np.ones(mask.shape)
    mat = case.problem.material

    def run(kk):
        m = dataclasses.replace(mat, permeability_m2=kk)
        c = dataclasses.replace(case, problem=dataclasses.replace(case.problem, material=m))
        return np.abs(c.solve([0.0, 0.1, 0.2], scheme="monolithic").pressure).max(
            axis=(1, 2, 3))[-1]

    fast, mid, slow = run(15.0), run(k), run(1.5)
    assert fast < mid < slow
    # the interface transmissibility is the series (harmonic) one: A / (h/2λ₁ + h/2λ₂)
    m = dataclasses.replace(mat, permeability_m2=k)
    sys_ = dataclasses.replace(case.problem, material=m).discretise()
    tz = sys_.t_mob[2][:, 0, 0]
    h = sys_.h[2]
    lam = m.mobility(sys_.units)[:, 0, 0]
    assert tz[4] == pytest.approx(h * h / (h / (2 * lam[4]) + h / (2 * lam[5])), rel=1e-12)
    assert tz[0] == pytest.approx(h * lam[0], rel=1e-12)
    with pytest.raises(InputError, match="inside the lung"):
        bad = dataclasses.replace(mat, permeability_m2=np.where(k > 2, 0.0, k))
        PoroelasticProblem(case.problem.mechanics, bad)


def test_poroelastic_cycle_landmarks_follow_the_stepped_field(small_lungs):
    import dataclasses as dc

    from voxlung.pipeline.cycle import sample_nodal, solve_cycle

    X = small_lungs.grid.world_from_index(np.argwhere(small_lungs.lungs)[::50, ::-1])
    model = dc.replace(small_lungs, landmarks=X)
    res = solve_cycle(_toy_scene(permeability_m2=3e-10), model)
    k = int(np.argmax(res.poro.volume_change_ml))
    shim = type("S", (), {"node_grid": res.poro.node_grid,
                          "nodal_displacement": res.poro.nodal_displacement[k]})()
    assert np.allclose(res.landmarks_mm[k], X + sample_nodal(shim, X), atol=1e-12)


def test_optional_stabilisation_and_amg_flow_solver_agree_with_the_reference():
    """The stabilisation (β = h²/(4(λ + 2G)), O(h²)) keeps Terzaghi within 2 %, and both
    schemes solve the same stabilised system; the AMG-preconditioned flow CG equals the
    factorised flow step."""
    case = terzaghi_case(12, stabilisation=1.0)
    T = np.concatenate([[0.0], np.arange(1, 21) * 0.005])
    mono = case.solve(T, scheme="monolithic")
    fs = case.solve(T, scheme="fixed-stress", tol=1e-10, flow_method="amg")
    assert np.abs(fs.pressure_cropped - mono.pressure_cropped).max() < 1e-7
    z = (np.arange(12) + 0.5) / 12 * case.length_m
    exact = terzaghi_pressure(B, z, case.time(T[-1]), H=case.length_m)
    p0 = B.alpha * B.M / (B.K_u + 4 * B.G / 3)
    assert np.abs(mono.pressure_cropped[-1, :, 0, 0] - exact).max() < 0.02 * p0
