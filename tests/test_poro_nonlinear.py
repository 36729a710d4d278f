"""Poroelasticity with large deformation: porosity and permeability updated with J.

The fixed-stress split whose mechanics step is the SVK Newton solve
(``PoroelasticProblem(geometry="nonlinear")``), the laws φ(J) and k(φ), and the scene engine
running poroelastic + nonlinear_geometry together.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.mechanics import MechanicsProblem
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.nonlinear import FollowerPressure, solve_nonlinear
from voxlung.mechanics.poro import (
    BiotMaterial,
    PorePressureForce,
    PoroelasticProblem,
    kozeny_carman,
    porosity_of_J,
    pullback_factors,
    solve_poroelastic,
    volume_ratio,
)
from voxlung.pipeline.cycle import LargeStrainWarning


def _block(p_pa=-50.0):
    """The 3-D block 'lung' of tests/test_poro.py: anchored column, hilum voxel, suction."""
    shape = (6, 5, 7)
    grid = box_grid(shape, (2.0, 2.0, 2.0))
    mask = np.ones(shape, bool)
    anchors = np.zeros(shape, bool)
    anchors[:, 2, 0] = True
    hilum = np.zeros(shape, bool)
    hilum[3, 2, 0] = True
    return MechanicsProblem(grid, mask, 1000.0, nu=0.3, anchors=anchors,
                            pleural_pressure=p_pa), hilum


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


# ----------------------------------------------------------------------------- the laws
@pytest.mark.parametrize("phi0", [0.3, 0.9, 0.99])
def test_porosity_and_permeability_laws_exact_at_J1_and_solid_mass_conserved(phi0):
    assert porosity_of_J(1.0, phi0) == phi0
    assert kozeny_carman(phi0, phi0, 2.5e-9) == 2.5e-9
    J = np.random.default_rng(0).uniform(1.0 - phi0 + 0.05, 2.0, 200)
    phi = porosity_of_J(J, phi0)
    # solid volume per reference volume (1 − φ) J stays 1 − φ0
    assert np.abs((1.0 - phi) * J / (1.0 - phi0) - 1.0).max() < 1e-12
    k = kozeny_carman(phi, phi0, 1.0)
    assert np.abs(k / ((phi / phi0) ** 3 * J ** 2) - 1.0).max() < 1e-12
    order = np.argsort(J)
    assert np.all(np.diff(k[order]) > 0)  # an inflated skeleton is more permeable


def test_volume_ratio_is_exact_for_affine_maps_and_sums_to_the_enclosed_volume():
    h = (2.0, 1.5, 1.0)
    nz, ny, nx = 3, 4, 5
    k, j, i = np.meshgrid(np.arange(nz + 1), np.arange(ny + 1), np.arange(nx + 1),
                          indexing="ij")
    X = np.stack([i * h[0], j * h[1], k * h[2]], axis=-1)
    A = np.array([[0.10, 0.03, -0.02], [0.01, -0.05, 0.04], [0.02, 0.00, 0.20]])
    J = volume_ratio(X @ A.T, h)
    assert np.abs(J - np.linalg.det(np.eye(3) + A)).max() < 1e-13
    # J C⁻¹ of a pure stretch diag(a, b, c): (bc/a, ac/b, ab/c)
    S = np.diag([1.2, 0.9, 1.1])
    pb = pullback_factors(X @ (S - np.eye(3)).T, h)
    a, b, c = 1.2, 0.9, 1.1
    assert np.abs(pb - np.array([b * c / a, a * c / b, a * b / c])).max() < 1e-13
    # a non-affine field: Σ J̄ V is the volume the deformed boundary encloses
    # (FollowerPressure.volume: ⅓ ∮ x·n da over the deformed faces, an independent formula)
    sys_ = _block(1.0)[0].discretise()  # volume() takes the faces' side from p > 0
    hk = sys_.operator.spacing
    u = np.random.default_rng(1).normal(0.0, 0.08 * min(hk), sys_.operator.shape)
    fol = FollowerPressure(sys_)
    vol = float(np.prod(hk))
    enclosed = fol.volume(u) - fol.volume(np.zeros_like(u))
    ours = float(np.sum(volume_ratio(u, hk) - 1.0)) * vol
    assert ours == pytest.approx(enclosed, rel=1e-11)


def test_pore_pressure_force_is_the_gradient_of_the_content_and_its_tangent_the_hessian():
    """g(u; p) = ∂/∂u Σ α p V J̄(u): central differences of the content (and of g for the
    tangent) agree to 1e-7; at u = 0 it is the small-strain coupling Bᵀ p (1e-13)."""
    mech, hilum = _block(-1.0)
    s = PoroelasticProblem(mech, BiotMaterial(), drain_voxels=hilum,
                           geometry="nonlinear").discretise()
    rng = np.random.default_rng(3)
    shape = s.mech.operator.shape
    u = rng.normal(0.0, 0.05 * min(s.h), shape)
    p = rng.normal(0.0, 1.0, s.mask.shape)
    pp = PorePressureForce(s.h, s.mask, s.alpha)
    free = s.mech.operator.free
    g0 = pp.force(np.zeros(shape), p)
    assert np.abs((g0 - s.Bt(p)) * free).max() <= 1e-13 * np.abs(g0).max()
    g = pp.force(u, p)
    du = rng.normal(0.0, 1.0, shape)
    eps = 1e-6 * min(s.h)

    def content(v):
        return float(np.sum(p * s.content(v)))

    fd = (content(u + eps * du) - content(u - eps * du)) / (2 * eps)
    assert np.vdot(g, du) == pytest.approx(fd, rel=1e-7)
    Hd = pp.tangent(u, p, du)
    fd_g = (pp.force(u + eps * du, p) - pp.force(u - eps * du, p)) / (2 * eps)
    assert np.abs(Hd - fd_g).max() <= 1e-6 * np.abs(Hd).max()
    dv = rng.normal(0.0, 1.0, shape)  # symmetric
    assert np.vdot(dv, pp.tangent(u, p, du)) == pytest.approx(
        np.vdot(du, pp.tangent(u, p, dv)), rel=1e-10)
    twin = PorePressureForce(s.h, s.mask, s.alpha, engine="numpy")  # the kernels' twin
    assert np.abs(twin.force(u, p) - g).max() <= 1e-12 * np.abs(g).max()
    assert np.abs(twin.tangent(u, p, du) - Hd).max() <= 1e-12 * np.abs(Hd).max()


# ----------------------------------------------------------------------------- the limits
def test_small_load_equals_the_linear_poroelastic_solve():
    """Suction of 5e-5 Pa on E = 1 kPa (strain ~1e-8): the large-deformation solve (SVK
    mechanics, Kozeny–Carman permeability, current-volume fluid content) equals the linear
    one within 1e-6 (measured 3e-8 in u, 8e-8 in p)."""
    mech, hilum = _block(-50.0e-6)
    t = np.linspace(0.0, 1.0, 6)
    kw = dict(drain_voxels=hilum, load_factor=lambda s: s)
    mat = BiotMaterial(permeability_m2=1e-9)
    lin = solve_poroelastic(PoroelasticProblem(mech, mat, **kw), t, tol=1e-10)
    nl = solve_poroelastic(PoroelasticProblem(mech, mat, geometry="nonlinear", **kw), t,
                           tol=1e-10)
    assert nl.system.law == "kozeny-carman" and nl.summary()["newton_iterations"] > 0
    assert _rel(nl.nodal_displacement, lin.nodal_displacement) <= 1e-6
    assert _rel(nl.pressure, lin.pressure) <= 1e-6
    assert np.abs(lin.pressure).max() > 1e-3 * 50e-6  # the air does carry load here


def test_drained_limit_equals_the_nonlinear_elastic_solve():
    """k → ∞ (1e6 m²): the pore pressure vanishes and the state is the SVK equilibrium of
    the same suction (≤ 1e-6), which differs from the linear solve by several %."""
    mech, hilum = _block(-100.0)
    prob = PoroelasticProblem(mech, BiotMaterial(permeability_m2=1e6), drain_voxels=hilum,
                              load_factor=lambda s: min(s, 1.0), geometry="nonlinear")
    sol = solve_poroelastic(prob, [0.0, 1.0, 2.0], tol=1e-12, mech_rtol=1e-12)
    ref = solve_nonlinear(mech, rtol=1e-12).nodal_displacement
    assert _rel(sol.nodal_displacement[-1], ref) <= 1e-6
    assert np.abs(sol.pressure[-1]).max() < 1e-6 * 100.0
    lin = mech.solve(method="direct", rtol=1e-12).nodal_displacement
    assert _rel(lin, ref) > 1e-2  # large deformation matters at this load


@pytest.mark.parametrize("k", [1e-10, 1e-11])
def test_air_through_the_hilum_is_the_current_volume_change_over_a_cycle(k):
    """A breath (seed waveform, 1 s, 10 steps) of 100 Pa suction on the block, pleural
    pressure following the deformed faces, k = 1e-10 and 1e-11 m² (the air lags; at 1e-11
    nearly undrained — where a reference-configuration pore force made the tangent
    indefinite and the run stop): the air volume in through the hilum equals the
    current-configuration volume change — the volume enclosed by the deformed pleura,
    :meth:`FollowerPressure.volume` — plus the air's own compression Σ p V/M, to round-off,
    at every output. That term is 0.1 % of the peak at 1e-10 (so the air equals the volume
    change within 1 %) and 1.1 % at 1e-11 (|p| ~ 70 Pa against K_air = 1 atm). The
    small-strain measure ∫∇·u dV misses the volume change by more than 1 %."""
    from voxlung.scene.breathing import seed_waveform

    mech, hilum = _block(-100.0)
    wave = seed_waveform(1.0, 0.4)
    t = np.round(np.arange(11) * 0.1, 12)
    prob = PoroelasticProblem(mech, BiotMaterial(permeability_m2=k), drain_voxels=hilum,
                              load_factor=lambda s: float(wave(np.array([s]))[0]),
                              period_s=1.0, geometry="nonlinear", pressure="follower")
    sol = solve_poroelastic(prob, t, tol=1e-9)
    s = sol.system
    fol = FollowerPressure(_block(1.0)[0].discretise())  # the pleura; volume() wants p > 0
    ml = (1000.0 * s.units.length_per_mm) ** 3 / 1e6
    dV = np.array([fol.volume(u) - fol.volume(np.zeros_like(u)) for u in sol._u]) / ml
    air_in = -sol.air_through_drains_ml
    peak = np.abs(dV).max()
    assert peak > 0
    compression = np.array([np.sum((s.S * p)[s.mask]) for p in sol._p]) / ml
    assert np.abs(air_in - (dV + compression)).max() <= 1e-8 * peak
    if k >= 1e-10:
        assert np.abs(air_in - dV).max() <= 0.01 * peak
    assert np.abs(sol.volume_change_ml - dV).max() <= 1e-9 * peak
    small = np.array([np.sum(s.B(u)) for u in sol._u]) / ml
    assert np.abs(small - dV).max() > 0.01 * peak
    # the air lags the drive: the volume peaks after end-inhale (0.4 s)
    assert t[np.argmax(dV)] > 0.4 and np.abs(sol.pressure).max() > 0.1 * 100.0


def test_linear_geometry_can_update_the_permeability_with_J():
    """The partial option: small strain, permeability by Kozeny–Carman at the volume ratio
    of the state at each step's start."""
    mech, hilum = _block(-100.0)
    t = np.linspace(0.0, 1.0, 4)
    prob = PoroelasticProblem(mech, BiotMaterial(permeability_m2=1e-9), drain_voxels=hilum,
                              load_factor=lambda s: s, permeability_law="kozeny-carman")
    sol = solve_poroelastic(prob, t, scheme="monolithic")
    s = sol.system
    J = volume_ratio(sol._u[-2], s.h)
    want = kozeny_carman(porosity_of_J(J, 0.99), 0.99, 1.0)
    got = s.mobility / s.mobility0
    assert np.abs(got - want)[s.mask].max() < 1e-12
    assert np.abs(want[s.mask] - 1.0).max() > 1e-2  # it did change


def test_bad_options_are_named_errors():
    mech, hilum = _block()
    mat = BiotMaterial()
    with pytest.raises(InputError, match="geometry"):
        PoroelasticProblem(mech, mat, drain_voxels=hilum, geometry="large")
    with pytest.raises(InputError, match="permeability_law"):
        PoroelasticProblem(mech, mat, drain_voxels=hilum, permeability_law="darcy")
    with pytest.raises(InputError, match="follower"):
        PoroelasticProblem(mech, mat, drain_voxels=hilum, pressure="follower")
    prob = PoroelasticProblem(mech, mat, drain_voxels=hilum, geometry="nonlinear")
    with pytest.raises(InputError, match="fixed-stress"):
        solve_poroelastic(prob, [0.0, 0.1], scheme="monolithic")


# ----------------------------------------------------------------------------- the scene
def _scene(**effects):
    from voxlung.scene import parse_scene

    return parse_scene({
        "scene": {"name": "poro-nl"}, "volume": {"source": "phantom"},
        "material": {"E": 1000.0, "density": 250.0, "permeability_m2": 3e-9},
        "loading": {"calibrate": "volume", "target_volume_ml": 60.0},
        "time": {"dt_s": 0.125, "period_s": 1.0, "inhale_s": 0.4}, "solver": {"rtol": 1e-8},
        "effects": {"gravity": False, "inertia": False, **effects}})


@pytest.fixture(scope="module")
def small_lungs():
    from voxlung.pipeline.cycle import ellipsoid_lungs

    return ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))


def test_scene_runs_poroelastic_with_nonlinear_geometry(small_lungs):
    """A 60-mL breath of the 536-mL toy lungs (peak principal strain ~0.11), t_c/T ≈ 0.01:
    the scene engine runs both effects together — the air balances the current volume
    change (measured 3e-4 of the peak) and the field differs from small strain (~6 %).
    ``nonlinear_geometry = "auto"``: predicted off (ΔV/3V = 0.04), turned on by the measured
    peak strain, and the poroelastic cycle is then re-run with large deformation."""
    from voxlung.pipeline.cycle import solve_cycle

    res = solve_cycle(_scene(poroelastic=True, nonlinear_geometry="auto"), small_lungs)
    d = res.decisions["nonlinear_geometry"]
    assert d.enabled and "measured" in d.reason
    st = res.stats["poroelastic"]
    assert st["geometry"] == "nonlinear" and st["permeability_law"] == "kozeny-carman"
    assert st["newton_iterations"] > 0 and res.transient is None
    dV = res.poro.volume_change_ml
    air_in = np.asarray(st["air_through_hilum_ml"])
    assert np.abs(air_in - dV).max() <= 0.01 * np.abs(dV).max()
    assert np.allclose(res.volume_ml, dV)
    with pytest.warns(LargeStrainWarning):  # the same scene in small strain differs
        lin = solve_cycle(_scene(poroelastic=True, nonlinear_geometry=False), small_lungs)
    assert lin.stats["poroelastic"]["geometry"] == "linear"
    du = np.abs(res.poro.nodal_displacement - lin.poro.nodal_displacement).max()
    assert du > 1e-2 * np.abs(lin.poro.nodal_displacement).max()


def test_inertia_with_poroelasticity_stays_a_named_error_before_any_solve(small_lungs,
                                                                         monkeypatch):
    import voxlung.pipeline.cycle as pipeline
    from voxlung.scene.effects import EffectNotAvailableError

    def boom(*a, **k):
        raise AssertionError("solved before refusing the combination")

    monkeypatch.setattr(pipeline, "solve_patterns", boom)
    with pytest.raises(EffectNotAvailableError, match="poroelastic and inertia") as exc:
        pipeline.solve_cycle(_scene(poroelastic=True, inertia=True,
                                    nonlinear_geometry=False), small_lungs)
    assert "inertia is built alone only" in str(exc.value)
