"""Static elasticity against exact answers (formulas in voxlung.mechanics.analytic).

Each test states the problem, solves it through the public API and bounds the
max-abs nodal error. Cases whose FE solution is exact at the nodes must agree
to round-off; the voxelised Lamé shell converges at a fitted rate.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.mechanics import Dirichlet, MechanicsProblem, NodeSet, Pressure
from voxlung.mechanics import analytic as an

EXACT_TOL = 1e-9  # relative, for problems the FE space represents exactly


@pytest.mark.parametrize("method", ["gmg", "amg", "direct"])
def test_patch_test_reproduces_linear_field(method):
    """Any linear u = G X + c prescribed on the boundary of an irregular mask is reproduced
    at every interior node to 1e-10 (relative)."""
    case = an.patch_case()
    sol = case.solve(method=method, rtol=1e-13)
    err, umax = case.nodal_error(sol)
    assert err <= 1e-10 * umax


def test_patch_test_anisotropic_large():
    case = an.patch_case(shape=(14, 16, 12), spacing=(1.0, 1.0, 3.0), seed=4)
    sol = case.solve(method="gmg", rtol=1e-13)
    err, umax = case.nodal_error(sol)
    assert err <= 1e-10 * umax


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.97, 0.97, 2.5)])
def test_uniaxial_stress_cube(spacing):
    """u = ε (−ν x, −ν y, z): exact for trilinear elements."""
    case = an.uniaxial_case(shape=(6, 5, 4), spacing=spacing, nu=0.3)
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert err <= EXACT_TOL * umax


def test_uniaxial_with_oblique_direction():
    """The lattice may be rotated in LPS: the answer rotates with it."""
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    case = an.uniaxial_case(direction=R)
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert err <= EXACT_TOL * umax


def test_block_with_pressure_on_its_top_face():
    """Rollers on x = 0, y = 0, z = 0 and p = 100 Pa on the top face (``Pressure(p, "+z")``):
    uniaxial stress, u = (p/E)(ν x, ν y, −z) exact at the nodes; the reactions total
    +p A along z (N) and balance the applied load to 1e-9."""
    case = an.top_pressure_block_case()
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert err <= EXACT_TOL * umax
    area_m2 = 4 * 1.0 * 5 * 1.2 * 1e-6  # nx hx × ny hy, mm² → m²
    expected = np.array([0.0, 0.0, 100.0 * area_m2])
    assert np.abs(sol.reaction_total - expected).max() <= 1e-9 * expected[2]
    assert np.abs(sol.applied_load_total + expected).max() <= 1e-9 * expected[2]


def test_reactions_balance_self_weight():
    """Confined column under gravity along −z: the bottom rollers carry ρ g V (N)."""
    case = an.self_weight_column_case(nz=10)
    sol = case.solve(method="direct", rtol=1e-12)
    V_m3 = 10 * 2 * 2 * (2.0 * 2.0 * 2.5) * 1e-9
    W = 700.0 * 9.80665 * V_m3
    assert np.isclose(sol.applied_load_total[2], -W, rtol=1e-12, atol=0)
    total = sol.reaction_total + sol.applied_load_total
    assert np.abs(total).max() <= 1e-9 * W
    assert abs(sol.reaction_total[2] - W) <= 1e-9 * W
    # the side rollers push only along their normals: reactions there are x or y only
    R = sol.reactions
    bottom = np.zeros(R.shape[:3], bool)
    bottom[0] = True
    assert np.abs(R[~bottom][..., 2]).max() <= 1e-9 * W
    assert abs(R[bottom][..., 2].sum() - W) <= 1e-9 * W


def test_roller_plane_reproduces_the_symmetric_half():
    """A block symmetric about its mid-plane x = 4 (clamped bottom, pressure on top varying
    with |x − 4|, equal pressures on both x sides, gravity): the half x ≥ 4 with a roller on
    its x = 0 node plane (``Dirichlet.roller(NodeSet.plane("x", 0))``) gives the same nodal
    displacements as the full block, to the solver tolerance."""
    rng = np.random.default_rng(3)
    E_half = rng.uniform(500.0, 2000.0, (4, 3, 4))
    p_half = np.broadcast_to(np.linspace(50.0, 120.0, 4), (4, 3, 4))
    E_full = np.concatenate([E_half[..., ::-1], E_half], axis=-1)
    p_full = np.concatenate([p_half[..., ::-1], p_half], axis=-1)
    kw = dict(nu=0.3, density=500.0, gravity=(0.0, 0.0, -9.8))
    grid_f = an.box_grid((4, 3, 8), (1.0, 1.5, 2.0))
    full = MechanicsProblem(grid_f, np.ones((4, 3, 8), bool), E_full, **kw,
                            fixed_nodes=Dirichlet.clamp("-z"),
                            pressure=[Pressure(p_full, "+z"), Pressure(30.0, "-x"),
                                      Pressure(30.0, "+x")])
    grid_h = an.box_grid((4, 3, 4), (1.0, 1.5, 2.0))
    half = MechanicsProblem(grid_h, np.ones((4, 3, 4), bool), E_half, **kw,
                            fixed_nodes=[Dirichlet.clamp("-z"),
                                         Dirichlet.roller(NodeSet.plane("x", 0))],
                            pressure=[Pressure(p_half, "+z"), Pressure(30.0, "+x")])
    uf = full.solve(method="direct", rtol=1e-13).nodal_displacement
    uh = half.solve(method="direct", rtol=1e-13).nodal_displacement
    scale = np.abs(uf).max()
    assert scale > 0
    assert np.abs(uf[:, :, 4:] - uh).max() <= 1e-10 * scale
    assert np.abs(uf[:, :, 4, 0]).max() <= 1e-10 * scale  # no x motion on the mid-plane


def test_confined_compression():
    """u_z = −p z / M_c under top pressure p with lateral rollers."""
    case = an.confined_compression_case()
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert err <= EXACT_TOL * umax


def test_self_weight_column_exact_at_nodes():
    """u_z = −(ρg/M_c)(H z − z²/2): the consistent body force makes nodal values exact."""
    case = an.self_weight_column_case(nz=20)
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert umax > 0.01  # a real deflection (mm), not a trivial zero
    assert err <= EXACT_TOL * umax


def test_series_laminate():
    """Layers of E = 500, 5000, 50 Pa in series: strain jumps by the modulus ratios."""
    case = an.laminate_case()
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert err <= EXACT_TOL * umax


def test_preconditioners_agree():
    """GMG-CG, AMG-CG and the direct solve give the same displacement on a heterogeneous
    problem (within the CG tolerance)."""
    case = an.lame_shell_case(10)
    sols = {m: case.solve(method=m, rtol=1e-11) for m in ("gmg", "amg", "direct")}
    ref = sols["direct"].nodal_displacement
    scale = np.abs(ref).max()
    for m in ("gmg", "amg"):
        assert np.abs(sols[m].nodal_displacement - ref).max() < 1e-8 * scale


def _lame_errors(ns):
    errs = []
    for n in ns:
        case = an.lame_shell_case(n)
        errs.append(case.rms_error(case.solve(method="gmg", rtol=1e-10)))
    return np.array(errs)


def test_lame_sphere_converges_first_order():
    """Voxelised octant shell (a = 10, b = 20 mm) under inner pressure: the RMS nodal error
    relative to the Lamé solution falls like h^p with p ≥ 0.8 (the staircase boundary limits
    it to first order) and is below 6 % at b/h = 24."""
    ns = np.array([8, 12, 16, 24])
    errs = _lame_errors(ns)
    rate = np.polyfit(np.log(1.0 / ns), np.log(errs), 1)[0]
    assert rate >= 0.8, (rate, errs)
    assert errs[-1] < 0.06, errs
