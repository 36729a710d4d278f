"""Implicit Newmark (average acceleration) for the linear lattice problem.

The bar: ``n`` voxels along x (length L = 40 mm, 1 × 1 mm section), ν = 0, rollers on the
x = 0, y = 0 and z = 0 faces (fixed–free along x, lateral motion free of stress). With ν = 0
the hex8 lattice carries exactly the 1-D bar ``ρ ü = E u''``, so the first longitudinal
mode has ``f₁ = c/(4L)``, ``c = √(E/ρ)``: E = 1000 Pa, ρ = 1000 kg/m³ give c = 1 m/s,
f₁ = 6.25 Hz, period 0.16 s. Started in the (continuum) first mode shape
``u = A sin(πx/2L)``, the free end oscillates as ``A cos(2π f₁ t)``; the period is measured
from the zero crossings. Errors: lumped mass ``≈ +(kh)²/24`` in period, the trapezoidal rule
``≈ (ωΔt)²/12``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.dynamics import lumped_mass, newmark_period_error, solve_dynamic

L, E, RHO = 40.0, 1000.0, 1000.0
T1 = 4.0 * (L * 1e-3) / math.sqrt(E / RHO)  # s


def _bar(n, **kw):
    shape = (1, 1, n)
    return MechanicsProblem(box_grid(shape, (L / n, 1.0, 1.0)), np.ones(shape, bool), E, nu=0.0,
                            density=RHO, fixed_nodes=(Dirichlet.roller("-x"),
                                                      Dirichlet.roller("-y"),
                                                      Dirichlet.roller("-z")), **kw)


def _mode(n, amplitude=0.1):
    x = np.arange(n + 1) * (L / n)
    u0 = np.zeros((2, 2, n + 1, 3))
    u0[..., 0] = amplitude * np.sin(np.pi * x / (2 * L))
    return u0


def _period(sol):
    y, t = sol.nodal_displacement[:, 0, 0, -1, 0], sol.times_s
    i = np.flatnonzero(np.sign(y[:-1]) * np.sign(y[1:]) < 0)
    tc = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
    assert tc.size >= 4
    return 2.0 * float(np.mean(np.diff(tc)))


def _free_vibration(n, steps_per_period, periods=3.2):
    dt = T1 / steps_per_period
    return solve_dynamic(_bar(n), np.arange(0.0, periods * T1, dt), lambda t: 0.0, u0=_mode(n))


def test_first_longitudinal_frequency_of_a_bar():
    sol = _free_vibration(20, 40)
    err = _period(sol) / T1 - 1.0
    assert abs(err) < 0.02
    assert abs(err) < 0.005  # measured 0.23 %


def test_period_converges_in_dt_and_in_mesh():
    # dt: second order, the error follows the trapezoidal elongation (ωΔt)²/12
    e_dt = [_period(_free_vibration(20, s)) / T1 - 1.0 for s in (20, 40, 80)]
    assert e_dt[0] > e_dt[1] > e_dt[2] > 0
    rate = np.polyfit(np.log([20, 40, 80]), np.log(e_dt), 1)[0]
    assert -2.3 < rate < -1.4
    assert e_dt[0] == pytest.approx(newmark_period_error(2 * math.pi / 20) + (
        math.pi / 40) ** 2 / 24, rel=0.1)
    # mesh: lumped mass lengthens the period by ≈ (kh)²/24, second order in h
    e_h = [_period(_free_vibration(n, 200)) / T1 - 1.0 for n in (5, 10, 20)]
    assert e_h[0] > e_h[1] > e_h[2] > 0
    assert e_h[0] == pytest.approx((math.pi / 10) ** 2 / 24 + newmark_period_error(
        2 * math.pi / 200), rel=0.1)


def test_undamped_scheme_conserves_energy():
    """A heterogeneous clamped block with a random initial state: kinetic + strain energy
    stays constant over 400 steps to the solver tolerance (the trapezoidal rule conserves it
    exactly for a linear undamped system)."""
    shape = (4, 3, 5)
    rng = np.random.default_rng(0)
    prob = MechanicsProblem(box_grid(shape, (1.0, 1.2, 0.8)), np.ones(shape, bool),
                            rng.uniform(500.0, 5000.0, shape), nu=0.3,
                            density=rng.uniform(200.0, 1000.0, shape),
                            fixed_nodes=(Dirichlet.clamp("-z"),), support_stiffness=2.0)
    nodes = tuple(n + 1 for n in shape) + (3,)
    sol = solve_dynamic(prob, np.arange(401) * 2e-3, lambda t: 0.0,
                        u0=0.01 * rng.normal(size=nodes), v0=rng.normal(size=nodes),
                        rtol=1e-12, period_error=None)
    Et = sol.total_energy_J
    assert sol.kinetic_energy_J.min() < 0.5 * Et[0] and sol.strain_energy_J.min() < 0.5 * Et[0]
    assert np.abs(Et - Et[0]).max() <= 1e-9 * Et[0]


def test_suddenly_applied_end_load_doubles_the_static_deflection():
    """A step load on an undamped bar: the continuum free end follows a triangle wave up to
    twice the static deflection at t = T₁/2. The lattice's peak approaches 2 from below as
    mesh and dt refine (the corner of the wave converges slowly: 1.960 with 20 voxels and
    T₁/200, 1.975 with 40 and T₁/400); the energy balance kinetic + strain = work of the
    load holds to the solver tolerance."""
    peaks = []
    for n, steps in ((20, 200), (40, 400)):
        prob = _bar(n, pressure=Pressure(-50.0, on="+x"))  # a pull on the free end
        static = prob.solve(rtol=1e-12).nodal_displacement[0, 0, -1, 0]
        sol = solve_dynamic(prob, np.arange(0.0, 0.7 * T1, T1 / steps), rtol=1e-12)
        end = sol.nodal_displacement[:, 0, 0, -1, 0]
        peaks.append(end.max() / static)
        assert sol.times_s[end.argmax()] / T1 == pytest.approx(0.5, abs=0.02)
        balance = sol.total_energy_J - sol.external_work_J
        assert np.abs(balance).max() <= 1e-8 * sol.external_work_J.max()
    assert 1.95 < peaks[0] < peaks[1] < 2.0


def test_lumped_mass_is_the_total_mass():
    rho = np.random.default_rng(1).uniform(100.0, 900.0, (3, 4, 5))
    m = lumped_mass(rho, (1.0, 2.0, 3.0))
    assert m.sum() == pytest.approx(rho.sum() * 6e-9, rel=1e-13)


@pytest.mark.parametrize("times", [[0.0, 0.0, 0.01], [0.0, -0.01], [0.0], [0.0, 0.01, 0.03]])
def test_bad_times_are_input_errors(times):
    with pytest.raises(InputError):
        solve_dynamic(_bar(5), times)


def test_too_large_dt_is_refused_with_the_reason():
    with pytest.raises(InputError, match="steps per period") as exc:
        solve_dynamic(_bar(10), np.arange(6) * T1 / 4)
    assert "dt <=" in str(exc.value) and "stable for any dt" in str(exc.value)


@pytest.mark.parametrize("density", [0.0, -100.0, None])
def test_bad_density_is_an_input_error(density):
    prob = MechanicsProblem(box_grid((1, 1, 4), (1.0, 1.0, 1.0)), np.ones((1, 1, 4), bool), E,
                            nu=0.0, fixed_nodes=(Dirichlet.clamp("-x"),))
    with pytest.raises(InputError, match="density"):
        solve_dynamic(prob, np.arange(5) * 1e-3, density=density)


def test_auto_substeps_subdivide_coarse_output_times():
    """Outputs 4 per period: substeps='auto' steps at the largest dt meeting the 1 % period
    error and records every output time — the same as stepping the fine times directly."""
    coarse = np.arange(9) * T1 / 4
    sol = solve_dynamic(_bar(10), coarse, lambda t: 0.0, u0=_mode(10), substeps="auto",
                        rtol=1e-12)
    m = round((coarse[1] - coarse[0]) / sol.dt_s)
    assert m >= 5 and sol.period_error <= 0.01 and sol.cg_iterations.size == 8 * m
    fine = solve_dynamic(_bar(10), np.arange(8 * m + 1) * sol.dt_s, lambda t: 0.0,
                         u0=_mode(10), rtol=1e-12)
    assert np.abs(sol.nodal_displacement - fine.nodal_displacement[::m]).max() <= 1e-9
    with pytest.raises(InputError, match="substeps"):
        solve_dynamic(_bar(10), coarse, substeps=0)
