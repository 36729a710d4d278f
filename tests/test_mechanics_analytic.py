"""Static elasticity against exact answers (formulas in voxlung.mechanics.analytic).

Each test states the problem, solves it through the public API and bounds the
max-abs nodal error. Cases whose FE solution is exact at the nodes must agree
to round-off; the voxelised Lamé shell converges at a fitted rate.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.mechanics import analytic as an
from voxlung.mechanics.units import SI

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


def test_change_of_units_changes_nothing():
    """Solving in SI kernel units (m, Pa, N) gives the same mm displacement as mm-kPa-mN."""
    a = an.self_weight_column_case(nz=8)
    b = an.self_weight_column_case(nz=8)
    b.problem.units = SI
    ua = a.solve(method="direct").nodal_displacement
    ub = b.solve(method="direct").nodal_displacement
    assert np.abs(ua - ub).max() < 1e-10 * np.abs(ua).max()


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
