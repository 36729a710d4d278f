"""Total-Lagrangian compressible neo-Hookean law: kernels against their twins and the
mathematics, Newton against closed forms.

``W = ½ μ (I₁ − 3 − 2 ln J) + ¼ λ (J² − 1 − 2 ln J)``, ``P = μ (F − F⁻ᵀ) + ½ λ (J² − 1) F⁻ᵀ``.
Problems (each test states its exact answer):

* kernels: numba force / tangent / energy / sensitivity / min J equal the NumPy twins
  (written with ``det`` and ``inv``, an independent route); Taylor tests of force (energy
  gradient) and tangent (force derivative) have remainder slope 2; the tangent is symmetric;
* small strain: the tangent at rest is the linear SRI (and full) stiffness; a tiny
  displacement gives the linear force;
* objectivity: a rigid rotation of a deformed state leaves the energy and rotates the force;
* homogeneous blocks at stretches 0.5 and 1.5: uniaxial stress
  (:func:`neo_hookean_uniaxial`) and confined compression (:func:`neo_hookean_confined`),
  lateral stretch and reactions to ≤ 1e-10 relative;
* a dead uniaxial compression to stretch 0.5 converges with the neo-Hookean law and stops
  with the named error under SVK (no SVK equilibrium past the nominal stress E/(3√3));
* J ≤ 0 gives NaN, never a finite answer (a load step that inverts voxels is cut back);
  bad names and material constants are named errors;
* a thick sphere under inner pressure against the 1-D radial reference (``solve_bvp``);
* ``material.law`` reaches the scene's nonlinear cycle (refused where the chain and the
  poroelastic cycle are SVK-only), and the nonlinear inverse's gradient with the law passes
  the adjoint and Taylor tests.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels import neohookean as K
from voxlung.mechanics import Dirichlet, ElasticityOperator, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.nonlinear import (
    LAWS,
    NeoHookeanOperator,
    SVKOperator,
    hyperelastic_operator,
    integration_rule,
    neo_hookean_confined,
    neo_hookean_uniaxial,
    solve_nonlinear,
    solve_nonlinear_sequence,
    svk_uniaxial,
)

SPACING = (1.0, 1.2, 0.8)
LAM1, MU1 = 0.7, 0.4


def _random_state(seed=0, shape=(3, 4, 5), scale=0.1):
    rng = np.random.default_rng(seed)
    E = rng.uniform(0.5, 2.0, shape)
    E[0, 0, 0] = 0.0  # an inactive voxel
    nodes = tuple(n + 1 for n in shape) + (3,)
    return E, scale * rng.normal(size=nodes), rng.normal(size=nodes)


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_kernels_agree_with_numpy_twins(integration):
    E, u, du = _random_state()
    G, wmu, wlam = integration_rule(SPACING, integration)
    args = (E, LAM1, MU1, G, wmu, wlam)
    assert _rel(K.neo_force(u, *args, np.empty_like(u)), K.neo_force_ref(u, *args)) <= 1e-13
    assert _rel(K.neo_tangent(u, du, *args, np.empty_like(u)),
                K.neo_tangent_ref(u, du, *args)) <= 1e-13
    assert K.neo_energy(u, *args) == pytest.approx(K.neo_energy_ref(u, *args), rel=1e-13)
    g = K.neo_sensitivity(du, u, *args, np.empty(E.shape))
    assert _rel(g, K.neo_sensitivity_ref(du, u, *args)) <= 1e-13
    assert g[0, 0, 0] == 0.0  # the inactive voxel
    mj = K.neo_min_jacobian(u, E, G, wmu, wlam)
    assert 0.0 < mj < 1.0
    assert mj == pytest.approx(K.neo_min_jacobian_ref(u, E, G, wmu, wlam), rel=1e-13)


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_taylor_force_is_energy_gradient_and_tangent_force_derivative(integration):
    """``|W(u + h v) − W(u) − h f·v| = O(h²)`` and ``‖f(u + h v) − f(u) − h K v‖ = O(h²)``:
    fitted slopes in [1.9, 2.1] over h = 10⁻² … 10⁻⁴; the tangent is symmetric."""
    E, u, v = _random_state(1, scale=0.15)
    G, wmu, wlam = integration_rule(SPACING, integration)
    args = (E, LAM1, MU1, G, wmu, wlam)
    W0, f0 = K.neo_energy_ref(u, *args), K.neo_force_ref(u, *args)
    Kv = K.neo_tangent_ref(u, v, *args)
    hs = np.logspace(-2, -4, 5)
    rW = [abs(K.neo_energy_ref(u + h * v, *args) - W0 - h * np.vdot(f0, v)) for h in hs]
    rf = [np.linalg.norm(K.neo_force_ref(u + h * v, *args) - f0 - h * Kv) for h in hs]
    for r in (rW, rf):
        slope = np.polyfit(np.log(hs), np.log(r), 1)[0]
        assert 1.9 <= slope <= 2.1, (slope, r)
    w = np.random.default_rng(5).normal(size=u.shape)
    assert np.vdot(w, Kv) == pytest.approx(np.vdot(v, K.neo_tangent_ref(u, w, *args)), rel=1e-12)


@pytest.mark.parametrize("integration", ["sri", "full"])
def test_small_strain_limit_is_the_linear_operator(integration):
    """At rest the tangent is the linear hex8 stiffness (SRI or full), to round-off; a
    displacement of 10⁻⁷ gives the linear force within 10⁻⁶ relative (the nonlinear terms are
    of the order of the strain)."""
    E, _, du = _random_state(3)
    lin = ElasticityOperator(E, SPACING, 0.45, integration=integration)
    for engine in ("numba", "numpy"):
        neo = NeoHookeanOperator(lin, engine=engine)
        ref = lin.apply(du, constrained=False)
        assert _rel(neo.tangent(np.zeros_like(du), du), ref) <= 1e-12
        small = 1e-7 * du
        assert _rel(neo.force(small), lin.apply(small, constrained=False)) <= 1e-6
        assert neo.energy(small) == pytest.approx(lin.energy(small), rel=1e-6)


def _nodes_xyz(node_shape):
    k, j, i = np.meshgrid(*[np.arange(n) for n in node_shape[:3]], indexing="ij")
    return np.stack([i * SPACING[0], j * SPACING[1], k * SPACING[2]], axis=-1)


def test_objectivity():
    """``x ↦ R x`` on a deformed state, ``u' = R (X + u) − X``: the energy is unchanged and
    each nodal force rotates, ``f' = R f`` (P' = R P); 10⁻¹² relative."""
    E, u, _ = _random_state(7, scale=0.2)
    G, wmu, wlam = integration_rule(SPACING)
    args = (E, LAM1, MU1, G, wmu, wlam)
    X = _nodes_xyz(u.shape)
    a, b = 0.7, -1.1
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    R = Rz @ Rx
    u2 = (X + u) @ R.T - X
    W1, W2 = K.neo_energy(u, *args), K.neo_energy(u2, *args)
    assert W2 == pytest.approx(W1, rel=1e-12)
    f1 = K.neo_force(u, *args, np.empty_like(u))
    f2 = K.neo_force(u2, *args, np.empty_like(u))
    assert _rel(f2, f1 @ R.T) <= 1e-12
    # the rotation is large: SVK's Green–Lagrange strain is objective too, but the
    # small-strain (linear) energy is not, so the check has teeth
    lin = ElasticityOperator(E, SPACING, LAM1 / (2 * (LAM1 + MU1)))
    assert abs(lin.energy(u2) - lin.energy(u)) > 0.1 * lin.energy(u)


def test_sensitivity_is_the_modulus_derivative():
    """The force is linear in E: ``Σ_e δE_e g_e = λ · f_int(u; δE)`` (10⁻¹²) and equals the
    finite difference of ``λ · f_int(u; E)`` along δE (10⁻⁸); the operator's
    ``force_at_modulus`` and ``sensitivity`` are the kernels'."""
    E, u, lam = _random_state(3)
    lin = ElasticityOperator(E, SPACING, 0.3)
    dE = np.where(E > 0, np.random.default_rng(4).normal(size=E.shape), 0.0)
    for engine in ("numba", "numpy"):
        op = NeoHookeanOperator(lin, engine=engine)
        g = op.sensitivity(lam, u)
        lhs = float(np.sum(dE * g))
        assert lhs == pytest.approx(float(np.vdot(lam, op.force_at_modulus(u, dE))), rel=1e-12)
        eps = 1e-4
        fd = (np.vdot(lam, op.force_at_modulus(u, E + eps * dE))
              - np.vdot(lam, op.force_at_modulus(u, E - eps * dE))) / (2 * eps)
        assert fd == pytest.approx(lhs, rel=1e-8)
        assert _rel(op.force_at_modulus(u, E), op.force(u)) <= 1e-14  # no springs here
    # the SVK operator has the same two methods
    svk = SVKOperator(lin)
    assert float(np.sum(dE * svk.sensitivity(lam, u))) == pytest.approx(
        float(np.vdot(lam, svk.force_at_modulus(u, dE))), rel=1e-12)


def test_inverted_voxel_gives_nan_never_a_finite_answer():
    """Fold one voxel (J < 0 at its points): energy NaN, its nodes' force and tangent NaN,
    its sensitivity NaN, min J < 0 — in the kernels and the twins."""
    E, u, du = _random_state(2, scale=0.0)
    E[...] = 1.0
    G, wmu, wlam = integration_rule(SPACING)
    args = (E, LAM1, MU1, G, wmu, wlam)
    u[2, 2, 2, 0] = -3.0 * SPACING[0]  # node (i=2, j=2, k=2) pushed 3 voxels along −x
    assert K.neo_min_jacobian(u, E, G, wmu, wlam) < 0.0
    assert K.neo_min_jacobian_ref(u, E, G, wmu, wlam) < 0.0
    assert math.isnan(K.neo_energy(u, *args)) and math.isnan(K.neo_energy_ref(u, *args))
    for f in (K.neo_force(u, *args, np.empty_like(u)), K.neo_force_ref(u, *args),
              K.neo_tangent(u, du, *args, np.empty_like(u)), K.neo_tangent_ref(u, du, *args)):
        assert np.isnan(f[2, 2, 2]).all()
        assert np.isfinite(f[0, 0, 0]).all()  # far voxels keep their numbers
    g = K.neo_sensitivity(du, u, *args, np.empty(E.shape))
    assert np.isnan(g[1, 1, 1]) and np.isnan(K.neo_sensitivity_ref(du, u, *args)[1, 1, 1])
    assert np.isfinite(g[0, 0, 0])


# ---------------------------------------------------------------- homogeneous closed forms
def _block(shape, E, nu, fixed, pressure=None):
    return MechanicsProblem(box_grid(shape, SPACING), np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=fixed, pressure=pressure)


SHAPE = (2, 2, 3)
E0, NU = 1000.0, 0.3


def _uniaxial_problem(stretch):
    L = SHAPE[2] * SPACING[0]
    return _block(SHAPE, E0, NU, (Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                  Dirichlet.roller("-z"),
                                  Dirichlet("+x", "x", (stretch - 1.0) * L)))


@pytest.mark.parametrize("stretch", [0.5, 1.5])
def test_uniaxial_stress_matches_closed_form(stretch):
    """Rollers on x = 0, y = 0, z = 0, the +x face displaced to the stretch λ₁, the lateral
    faces free: the lateral stretch is the root of ``μ (y − 1) + ½ λ (λ₁² y² − 1) = 0``
    (y = λ₂²) and the +x reaction is ``P₁₁ A₀`` (10⁻¹⁰ relative)."""
    sol = solve_nonlinear(_uniaxial_problem(stretch), law="neo-hookean", rtol=1e-13)
    lat, P11 = neo_hookean_uniaxial(stretch, E0, NU)
    u = sol.nodal_displacement
    Ly, Lz = SHAPE[1] * SPACING[1], SHAPE[0] * SPACING[2]
    assert np.abs(1.0 + u[:, -1, :, 1] / Ly - lat).max() <= 1e-10 * lat
    assert np.abs(1.0 + u[-1, :, :, 2] / Lz - lat).max() <= 1e-10 * lat
    A0 = Ly * Lz * 1e-6  # m²
    assert sol.reactions[:, :, -1, 0].sum() == pytest.approx(P11 * A0, rel=1e-10)
    # far from SVK's and from linear elasticity's answers: the check has teeth
    assert abs(P11 - E0 * (stretch - 1.0)) > 0.05 * E0
    if stretch < 1.0:  # the full prescribed step inverts the voxels beside the +x face (its
        # nodes move 1.5 voxels while their neighbours rest): NaN residual → cut back
        bad = [a for a in sol.attempts if not a.converged]
        assert bad and all(a.reason == "the residual is not finite" for a in bad)
    if stretch > 1.0:
        assert abs(svk_uniaxial(stretch, E0, NU)[1] - P11) > 0.1 * E0


@pytest.mark.parametrize("stretch", [0.5, 1.5])
def test_confined_compression_matches_closed_form(stretch):
    """Rollers on all four lateral faces and x = 0, the +x face displaced: F = diag(λ₁, 1, 1),
    reactions ``P₁₁ A_x`` on +x and ``P₂₂ A_y`` on +y (10⁻¹⁰ relative)."""
    L = SHAPE[2] * SPACING[0]
    prob = _block(SHAPE, E0, NU, (Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                  Dirichlet.roller("+y"), Dirichlet.roller("-z"),
                                  Dirichlet.roller("+z"),
                                  Dirichlet("+x", "x", (stretch - 1.0) * L)))
    sol = solve_nonlinear(prob, law="neo-hookean", rtol=1e-13)
    P11, P22 = neo_hookean_confined(stretch, E0, NU)
    Ly, Lz = SHAPE[1] * SPACING[1], SHAPE[0] * SPACING[2]
    Fx = sol.reactions[:, :, -1, 0].sum()
    Fy = sol.reactions[:, -1, :, 1].sum()
    assert Fx == pytest.approx(P11 * Ly * Lz * 1e-6, rel=1e-10)
    assert Fy == pytest.approx(P22 * L * Lz * 1e-6, rel=1e-10)
    u = sol.nodal_displacement
    X = _nodes_xyz(u.shape)[..., 0]
    assert np.abs(u[..., 0] - (stretch - 1.0) * X).max() <= 1e-10 * L


def test_closed_forms_are_consistent():
    """The uniaxial closed form has a traction-free side (P₂₂ from the law at the returned
    λ₂ is 0) and both are linear elasticity at small strain (E ε₁₁, λ ε₁₁ / (λ + 2μ)…)."""
    lamL, muL = E0 * NU / ((1 + NU) * (1 - 2 * NU)), E0 / (2 * (1 + NU))
    for a in (0.3, 0.5, 1.5, 3.0):
        b, _ = neo_hookean_uniaxial(a, E0, NU)
        J = a * b * b
        assert abs(muL * (b - 1 / b) + 0.5 * lamL * (J * J - 1) / b) <= 1e-12 * E0
    eps = 1e-7
    assert neo_hookean_uniaxial(1 + eps, E0, NU)[1] == pytest.approx(E0 * eps, rel=1e-6)
    assert neo_hookean_uniaxial(1 + eps, E0, NU)[0] == pytest.approx(1 - NU * eps, rel=1e-12)
    assert neo_hookean_confined(1 + eps, E0, NU)[0] == pytest.approx((lamL + 2 * muL) * eps,
                                                                       rel=1e-6)


# The homogeneous state under this dead compression is an equilibrium (the closed form) but
# an unstable one of the block: the tangent at stretch 0.5 has negative eigenvalues (measured:
# smallest −0.036 × the largest; it is positive definite at 0.7). Newton along the symmetric
# load path reaches it; the last iteration's CG may then break down on a negative curvature
# at round-off level, which the solver reports as a LinearSolveCapWarning (not an error).
@pytest.mark.filterwarnings("ignore::voxlung.mechanics.nonlinear.LinearSolveCapWarning")
def test_dead_load_compression_to_half_converges_where_svk_has_no_equilibrium():
    """A dead traction ``p = −P₁₁(0.5)`` (≈ 0.57 E) on the +x face: the neo-Hookean block
    reaches the stretch 0.5 (10⁻⁸), the SVK block cannot pass its limit point
    E/(3√3) ≈ 0.19 E and stops with NonlinearConvergenceError; a sequence through half and
    the full load reaches both closed-form states."""
    lat, P11 = neo_hookean_uniaxial(0.5, E0, NU)
    fixed = (Dirichlet.roller("-x"), Dirichlet.roller("-y"), Dirichlet.roller("-z"))
    prob = _block(SHAPE, E0, NU, fixed, Pressure(-P11, on="+x"))
    assert -P11 > 2.5 * E0 / (3 * math.sqrt(3))
    sol = solve_nonlinear(prob, law="neo-hookean", rtol=1e-12)
    L = SHAPE[2] * SPACING[0]
    stretch = 1.0 + sol.nodal_displacement[..., -1, 0] / L
    assert np.abs(stretch - 0.5).max() <= 1e-8
    assert 1.0 + sol.nodal_displacement[0, -1, 0, 1] / (SHAPE[1] * SPACING[1]) == \
        pytest.approx(lat, rel=1e-8)
    with pytest.raises(NonlinearConvergenceError):
        solve_nonlinear(prob, law="svk", min_step=1.0 / 64)
    s = prob.discretise()
    seq = solve_nonlinear_sequence({"p": s}, {"p": np.array([0.5, 1.0])}, law="neo-hookean",
                                   rtol=1e-12)
    st = 1.0 + seq.nodal_displacement[:, 0, 0, -1, 0] / L
    assert st[1] == pytest.approx(0.5, rel=1e-8)
    assert neo_hookean_uniaxial(st[0], E0, NU)[1] == pytest.approx(0.5 * P11, rel=1e-8)


def test_numpy_engine_gives_the_same_solution():
    a = solve_nonlinear(_uniaxial_problem(0.6), law="neo-hookean", engine="numpy")
    b = solve_nonlinear(_uniaxial_problem(0.6), law="neo-hookean")
    assert np.abs(a.nodal_displacement - b.nodal_displacement).max() <= 1e-10


# ---------------------------------------------------------------- names and bad input
def test_factory_and_bad_input_are_named():
    E, _, _ = _random_state()
    lin = ElasticityOperator(E, SPACING, 0.3)
    assert LAWS == ("svk", "neo-hookean")
    assert isinstance(hyperelastic_operator(lin, "neo-hookean"), NeoHookeanOperator)
    assert isinstance(hyperelastic_operator(lin), SVKOperator)
    with pytest.raises(InputError, match="neo-hookean") as exc:
        hyperelastic_operator(lin, "mooney-rivlin")
    assert "svk" in str(exc.value)
    with pytest.raises(InputError, match="law"):
        solve_nonlinear(_uniaxial_problem(0.9), law="neohooke")
    with pytest.raises(InputError, match="law"):
        solve_nonlinear_sequence({"p": _uniaxial_problem(0.9).discretise()},
                                 {"p": [1.0]}, law="ogden")
    with pytest.raises(InputError, match="nu"):  # the problem refuses ν = 0.5 …
        _block(SHAPE, E0, 0.5, (Dirichlet.clamp("-x"),))
    with pytest.raises(InputError, match="nu"):  # … and so does the operator
        NeoHookeanOperator(SimpleNamespace(nu=0.5, E=E))
    with pytest.raises(InputError, match="polyconvex"):  # ν < 0: λ < 0, not polyconvex
        NeoHookeanOperator(ElasticityOperator(E, SPACING, -0.2))
    assert SVKOperator(ElasticityOperator(E, SPACING, -0.2)).lam1 < 0  # SVK takes it
    with pytest.raises(InputError, match="E must"):
        NeoHookeanOperator(ElasticityOperator(np.where(E > 0, -E, 0.0), SPACING, 0.3))
    with pytest.raises(InputError, match="engine"):
        NeoHookeanOperator(lin, engine="cuda")
    for bad in ((0.5, 1000.0, 0.5), (0.5, 1000.0, -0.2), (0.5, 0.0, 0.3),
                (0.0, 1000.0, 0.3)):
        with pytest.raises(InputError):
            neo_hookean_uniaxial(*bad)
        with pytest.raises(InputError):
            neo_hookean_confined(*bad)


def test_scene_material_law_is_parsed_and_checked():
    from voxlung.scene import SceneError, parse_scene

    sc = parse_scene({"material": {"law": "neo-hookean"}})
    assert sc.material.law == "neo-hookean"
    assert parse_scene({}).material.law == "svk"  # the default (see nonlinear/__init__)
    with pytest.raises(SceneError, match="material.law") as exc:
        parse_scene({"material": {"law": "hooke"}})
    assert "neo-hookean" in str(exc.value)


# ---------------------------------------------------------------- the scene's cycle
_CYCLE = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
          "material": {"E": 1000.0, "density": 250.0},
          "loading": {"calibrate": "volume"}, "time": {"dt_s": 1.25},
          "solver": {"rtol": 1e-10},
          "effects": {"gravity": False, "chest_wall": False, "inertia": False}}


def _cycle_scene(law, target_ml=15.0, **effects):
    from voxlung.scene import parse_scene

    d = {k: dict(v) for k, v in _CYCLE.items()}
    d["material"]["law"] = law
    d["loading"]["target_volume_ml"] = target_ml
    d["effects"].update(effects)
    return parse_scene(d)


def test_scene_law_reaches_the_nonlinear_cycle():
    """``material.law = "neo-hookean"`` runs the cycle's large-deformation sequence with the
    neo-Hookean law (said on ``say``). The laws share λ, μ at small strain and differ at
    first order in the strain: the peak displacement of the neo-Hookean cycle minus the SVK
    cycle's, relative to the peak, scales with the inflation — 0.3 % → 1 % of the lung
    volume multiplies it by 10/3 (measured 0.20 % → 0.68 %: × 3.30; bound 2.8 … 3.8)."""
    from voxlung.pipeline.cycle import ellipsoid_lungs, solve_cycle

    toy = ellipsoid_lungs(shape_zyx=(10, 8, 12), spacing_mm=(12.0, 12.0, 12.0))
    rel = []
    for frac in (0.003, 0.01):
        u = {}
        for law in LAWS:
            said = []
            res = solve_cycle(_cycle_scene(law, frac * toy.lung_volume_ml,
                                           nonlinear_geometry=True), toy, say=said.append)
            u[law] = res.displacement(res.peak_index)
            name = "neo-Hookean" if law == "neo-hookean" else "St Venant"
            assert any(name in s_ and "nonlinear" in s_ for s_ in said)
        rel.append(np.abs(u["neo-hookean"] - u["svk"]).max() / np.abs(u["svk"]).max())
    assert 0.0 < rel[0] < 0.01
    assert 2.8 < rel[1] / rel[0] < 3.8, rel


def test_poroelastic_large_deformation_takes_the_scene_law():
    """The poroelastic cycle with large deformation builds its mechanics with
    ``material.law`` (neo-Hookean by default); the two laws' cycles differ, at the size of
    the strain times the displacement, and both complete."""
    from voxlung.pipeline.cycle import ellipsoid_lungs, solve_cycle

    toy = ellipsoid_lungs(shape_zyx=(10, 8, 12), spacing_mm=(12.0, 12.0, 12.0))
    u = {}
    for law in LAWS:
        sc = _cycle_scene(law, 0.05 * toy.lung_volume_ml, nonlinear_geometry=True,
                          poroelastic=True)
        sc = dataclasses.replace(sc, time=dataclasses.replace(sc.time, dt_s=0.625))
        res = solve_cycle(sc, toy)
        assert res.poro is not None
        u[law] = res.displacement(res.peak_index)
    peak = np.abs(u["svk"]).max()
    assert 0.0 < np.abs(u["neo-hookean"] - u["svk"]).max() < 0.1 * peak


def test_chain_forward_solves_take_the_scene_law(monkeypatch):
    """The chain's large-deformation forward model is solved with ``material.law``
    (:func:`voxlung.pipeline.chain._solve_model`): no refusal any more, and the law reaches
    ``solve_nonlinear``."""
    import voxlung.mechanics.nonlinear as nl
    from voxlung.pipeline import chain
    from voxlung.scene import parse_scene

    on = SimpleNamespace(enabled=True, reason="")
    off = SimpleNamespace(enabled=False, reason="")
    decisions = {"nonlinear_geometry": on, "poroelastic": off, "inertia": off,
                 "chest_wall": off}
    assert chain.chain_kinematics(decisions) == "nonlinear"
    seen = []
    real = nl.solve_nonlinear

    def spy(problem, **kw):
        seen.append(kw.get("law"))
        return real(problem, **kw)

    monkeypatch.setattr(nl, "solve_nonlinear", spy)
    shape = (3, 3, 4)
    prob = MechanicsProblem(box_grid(shape, (5.0, 5.0, 5.0)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(-50.0, on="+z"))
    s = parse_scene({}).solver
    u = {law: chain._solve_model(prob, "nonlinear", s, None, law=law).displacement
         for law in LAWS}
    assert seen == list(LAWS)
    assert np.abs(u["neo-hookean"] - u["svk"]).max() > 1e-3 * np.abs(u["svk"]).max()


# ---------------------------------------------------------------- the nonlinear inverse
def test_nonlinear_objective_with_neo_hookean_passes_adjoint_and_taylor_tests():
    """:class:`NonlinearModulusObjective` with ``law="neo-hookean"`` (its gradient through the
    operator's ``sensitivity``, its linearisation through ``force_at_modulus``): the adjoint
    dot product ``⟨F δθ, y⟩ = ⟨δθ, Fᵀ y⟩`` to 10⁻⁸ and Taylor remainders of slope 1 and 2, on
    a block pulled by a dead 150 Pa traction (strains ~10 %) whose data are a neo-Hookean solve
    with another E; the SVK objective's misfit at the same θ differs."""
    from voxlung.inverse import NonlinearModulusObjective, make_objective

    shape = (4, 3, 5)
    rng = np.random.default_rng(11)
    E_true = rng.uniform(800.0, 1600.0, shape)

    def block(E):
        return MechanicsProblem(box_grid(shape, (5.0, 5.0, 5.0)), np.ones(shape, bool), E,
                                nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                                pressure=Pressure(-150.0, on="+z"))

    data = solve_nonlinear(block(E_true), law="neo-hookean").displacement
    prob = block(np.full(shape, 1000.0))
    obj = NonlinearModulusObjective(prob, data, pressure="dead", rtol=1e-12,
                                    law="neo-hookean")
    theta = obj.theta_of(prob.E) + 0.1 * rng.standard_normal(obj.n)
    dtheta = rng.standard_normal(obj.n)
    y = rng.standard_normal((obj.n, 3))
    lhs = float(np.sum(obj.linearised(theta, dtheta) * y))
    rhs = float(np.dot(dtheta, obj.adjoint(theta, y)))
    assert abs(lhs - rhs) <= 1e-8 * max(abs(lhs), abs(rhs))
    J0, g, _ = obj.misfit(theta)
    dtheta *= 0.1
    hs = 2.0 ** -np.arange(3, 8)
    fs = np.array([obj.misfit(theta + h * dtheta)[0] for h in hs])
    s1 = np.polyfit(np.log(hs), np.log(np.abs(fs - J0)), 1)[0]
    s2 = np.polyfit(np.log(hs), np.log(np.abs(fs - J0 - hs * float(g @ dtheta))), 1)[0]
    assert 0.9 <= s1 <= 1.1 and 1.9 <= s2 <= 2.1, (s1, s2)
    svk = make_objective(prob, data, kinematics="nonlinear", pressure="dead", rtol=1e-12,
                         law="svk")
    assert abs(svk.misfit(theta)[0] - J0) > 1e-3 * J0
    with pytest.raises(InputError, match="law"):
        NonlinearModulusObjective(prob, data, pressure="dead", law="hooke")


# ---------------------------------------------------------------- thick sphere
def _radial_sphere(a, b, E, nu, p):
    """The neo-Hookean thick sphere under a dead inner pressure ``p`` as a 1-D boundary
    value problem for the deformed radius ``r(R)``: ``λ_r = r'``, ``λ_θ = r/R``,
    ``P_rr = μ (λ_r − 1/λ_r) + ½ λ (λ_r λ_θ⁴ − 1/λ_r)``,
    ``P_θθ = μ (λ_θ − 1/λ_θ) + ½ λ (λ_r² λ_θ³ − 1/λ_θ)``, equilibrium
    ``P_rr' + 2 (P_rr − P_θθ)/R = 0``, ``P_rr(a) = −p``, ``P_rr(b) = 0`` (scipy's
    ``solve_bvp`` to 10⁻¹⁰, from the linear Lamé solution)."""
    from scipy.integrate import solve_bvp

    from voxlung.mechanics.element import lame

    lam, mu = (float(v) for v in lame(E, nu))

    def Prr(lr, lt):
        return mu * (lr - 1 / lr) + 0.5 * lam * (lr * lt ** 4 - 1 / lr)

    def Ptt(lr, lt):
        return mu * (lt - 1 / lt) + 0.5 * lam * (lr ** 2 * lt ** 3 - 1 / lt)

    def f(R, y):
        r, rp = y
        lt = r / R
        num = -(2 / R) * (Prr(rp, lt) - Ptt(rp, lt)) - 2 * lam * rp * lt ** 3 * (rp - lt) / R
        return np.vstack([rp, num / (mu * (1 + 1 / rp ** 2) + 0.5 * lam * (lt ** 4 + 1 / rp ** 2))])

    def bc(ya, yb):
        return np.array([Prr(ya[1], ya[0] / a) + p, Prr(yb[1], yb[0] / b)])

    R = np.linspace(a, b, 201)
    c = p * a ** 3 / (E * (b ** 3 - a ** 3))
    guess = np.vstack([R + c * ((1 - 2 * nu) * R + (1 + nu) * b ** 3 / (2 * R ** 2)),
                       1 + c * ((1 - 2 * nu) - (1 + nu) * b ** 3 / R ** 3)])
    sol = solve_bvp(f, bc, R, guess, tol=1e-10, max_nodes=100000)
    assert sol.success, sol.message

    def exact(X):  # u = (r(R) − R) X/R; staircase nodes outside [a, b] extrapolate linearly
        rr = np.maximum(np.linalg.norm(X, axis=-1), 1e-12)
        Rc = np.clip(rr, a, b)
        y = sol.sol(Rc)
        ur = (y[0] - Rc) + (y[1] - 1.0) * (rr - Rc)
        return X * (ur / rr)[..., None]

    return sol, exact


def test_thick_sphere_matches_the_radial_reference():
    """Octant of a voxelised shell (a = 10, b = 20 mm, E = 1 kPa, ν = 0.3) under a dead inner
    pressure of 300 Pa (hoop stretch 1.24 at the cavity). The 1-D reference at small load
    is Lamé's solution (10⁻³ relative at p = 1 Pa). The FE error against the 1-D reference
    falls at first order (the staircase; fitted rate ≥ 0.8 over b/h = 8, 12, 16, measured
    0.94), is at most 1.15× the linear element's error against Lamé at the same b/h (measured
    1.01–1.06×) and below 10 % at b/h = 16 (measured 8.9 %), while the same FE solution is
    ≥ 1.5× farther from the linear Lamé answer (measured 17 %): the check has teeth."""
    a, b, E, nu = 10.0, 20.0, 1000.0, 0.3
    small, _ = _radial_sphere(a, b, E, nu, 1.0)
    R = np.linspace(a, b, 7)
    c = 1.0 * a ** 3 / (E * (b ** 3 - a ** 3))
    ur_lin = c * ((1 - 2 * nu) * R + (1 + nu) * b ** 3 / (2 * R ** 2))
    assert np.abs(small.sol(R)[0] - R - ur_lin).max() <= 1e-3 * ur_lin.max()
    from voxlung.mechanics.analytic import AnalyticCase, lame_shell_case

    _, exact = _radial_sphere(a, b, E, nu, 300.0)
    ns = np.array([8, 12, 16])
    err, lin_err, far = [], [], []
    for n in ns:
        case = lame_shell_case(int(n), a=a, b=b, E=E, nu=nu, pressure=300.0)
        sol = solve_nonlinear(case.problem, law="neo-hookean", rtol=1e-10)
        err.append(AnalyticCase("neo-hookean sphere", case.problem, exact, b).rms_error(sol))
        lin_err.append(case.rms_error(case.solve(method="gmg", rtol=1e-10)))
        far.append(case.rms_error(sol))
    err, lin_err = np.array(err), np.array(lin_err)
    rate = np.polyfit(np.log(1.0 / ns), np.log(err), 1)[0]
    assert rate >= 0.8, (rate, err)
    assert np.all(err <= 1.15 * lin_err), (err, lin_err)
    assert err[-1] < 0.10 and far[-1] >= 1.5 * err[-1], (err, far)
