"""The breathing cycle's load path from a few Chebyshev nodes (mechanics.nonlinear.path)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.mechanics.nonlinear import (
    NonlinearPath,
    solve_nonlinear_path,
    solve_nonlinear_sequence,
)
from voxlung.mechanics.nonlinear.path import (
    _lagrange_matrix,
    chebyshev_tail,
    load_line,
    lobatto_nodes,
)
from voxlung.pipeline.cycle import ellipsoid_lungs, solve_cycle
from voxlung.scene import parse_scene


def test_chebyshev_tail_is_the_last_two_coefficients():
    x = lobatto_nodes(-1.0, 1.0, 5)
    assert chebyshev_tail(x ** 2) == pytest.approx(0.0, abs=1e-15)  # degree 2 < 3
    assert chebyshev_tail(x ** 4) == pytest.approx(1 / 8, rel=1e-13)  # x⁴ = (T₄ + …)/8
    assert chebyshev_tail(x ** 3) == pytest.approx(1 / 4, rel=1e-13)  # x³ = (T₃ + 3T₁)/4
    T4 = 8 * x ** 4 - 8 * x ** 2 + 1
    assert chebyshev_tail(np.stack([T4, 2 * T4], axis=1)) == pytest.approx(2.0, rel=1e-13)
    # nested: the 5 nodes are among the 9, and both ends are kept
    x9 = lobatto_nodes(2.0, 5.0, 9)
    assert x9[0] == 2.0 and x9[-1] == 5.0
    assert np.allclose(lobatto_nodes(2.0, 5.0, 5), x9[::2], atol=1e-14)


def test_lagrange_matrix_interpolates_polynomials_exactly():
    x = lobatto_nodes(-3.0, 1.0, 6)
    s = np.concatenate([np.linspace(-3.0, 1.0, 17), x])
    L = _lagrange_matrix(x, s)
    p = lambda v: 0.3 * v ** 5 - v ** 2 + 2.0  # noqa: E731 - degree 5 through 6 nodes
    assert np.abs(L @ p(x) - p(s)).max() <= 1e-12
    assert np.allclose(L.sum(axis=1), 1.0)


def test_load_line_finds_one_line_and_refuses_two():
    t = np.linspace(0.0, 1.0, 7)
    origin, d, s = load_line(np.c_[-400.0 * np.sin(np.pi * t) ** 2, np.ones(7)])
    F = origin + s[:, None] * d
    assert np.allclose(F[:, 1], 1.0) and abs(d[1]) < 1e-12  # gravity constant
    assert load_line(np.c_[-400.0 * t, t ** 2]) is None     # a gravity ramp under a pressure
    _, _, s0 = load_line(np.ones((4, 2)))
    assert np.all(s0 == 0.0)


@pytest.fixture(scope="module")
def breath():
    """The toy lungs breathing 30 % of their volume (peak strain ≈ 0.3): the pleural
    pressure's cycle at 21 output times, a follower load."""
    toy = ellipsoid_lungs(shape_zyx=(12, 10, 14), spacing_mm=(10.0, 10.0, 10.0))
    sc = parse_scene({"scene": {"name": "toy"}, "volume": {"source": "phantom"},
                      "material": {"E": 1000.0, "density": 250.0},
                      "loading": {"calibrate": "volume",
                                  "target_volume_ml": 0.3 * toy.lung_volume_ml},
                      "time": {"dt_s": 0.25}, "solver": {"rtol": 1e-10},
                      "effects": {"gravity": False, "chest_wall": False,
                                  "nonlinear_geometry": False, "inertia": False}})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the linear cycle warns about its large strain
        res = solve_cycle(sc, toy)
    systems = {n: s.system for n, s in res.patterns.items()}
    seq = solve_nonlinear_sequence(systems, res.factors, follower="pressure", rtol=1e-9)
    return systems, res.factors, seq, sc, toy


def test_path_equals_the_sequence_within_its_tolerance_for_fewer_newton_iterations(breath):
    systems, factors, seq, _, _ = breath
    path = solve_nonlinear_path(systems, factors, follower="pressure", rtol=1e-9)
    assert isinstance(path, NonlinearPath) and path.mode == "interpolated"
    err = np.abs(path.nodal_displacement - seq.nodal_displacement).max()
    assert np.abs(seq.nodal_displacement).max() > 5.0  # a large deformation (mm)
    assert err <= path.error_estimate_mm <= path.tol_mm == 0.01  # the estimate is an upper bound
    assert path.node_parameters.size < factors["pressure"].size
    assert path.newton_iterations < 0.7 * seq.newton_iterations
    assert np.abs(path.volume_change_ml - seq.volume_change_ml).max() <= 1e-3
    assert path.nodal_displacement[0].max() == pytest.approx(0.0, abs=1e-9)  # rest at t = 0
    s = path.summary()
    assert s["path_mode"] == "interpolated" and s["path_nodes"] == path.node_parameters.size


def test_a_tighter_tolerance_takes_more_nodes_and_a_looser_fewer(breath):
    systems, factors, seq, _, _ = breath
    loose = solve_nonlinear_path(systems, factors, follower="pressure", rtol=1e-9, tol_mm=1.0)
    tight = solve_nonlinear_path(systems, factors, follower="pressure", rtol=1e-9,
                                 tol_mm=1e-3)
    assert loose.node_parameters.size < tight.node_parameters.size
    for p in (loose, tight):
        err = np.abs(p.nodal_displacement - seq.nodal_displacement).max()
        assert err <= p.error_estimate_mm <= p.tol_mm
    assert np.abs(tight.nodal_displacement - seq.nodal_displacement).max() < \
        np.abs(loose.nodal_displacement - seq.nodal_displacement).max()


def test_loads_off_one_line_are_solved_one_by_one(breath):
    systems, factors, seq, _, _ = breath
    n = factors["pressure"].size
    two = dict(systems, again=systems["pressure"])  # a second pattern off the line
    fac = {"pressure": factors["pressure"], "again": 0.2 * np.linspace(0.0, 1.0, n) ** 2
           * factors["pressure"].min()}
    path = solve_nonlinear_path(two, fac, follower="pressure", rtol=1e-9)
    ref = solve_nonlinear_sequence(two, fac, follower="pressure", rtol=1e-9)
    assert path.mode == "every" and "one line" in path.reason
    assert np.array_equal(path.nodal_displacement, ref.nodal_displacement)


def test_an_unreachable_tolerance_solves_every_combination(breath):
    systems, factors, seq, _, _ = breath
    path = solve_nonlinear_path(systems, factors, follower="pressure", rtol=1e-9,
                                tol_mm=1e-9, max_nodes=9)
    assert path.mode == "every" and "max_nodes=9" in path.reason
    assert np.abs(path.nodal_displacement - seq.nodal_displacement).max() == 0.0


def test_the_nonlinear_cycle_uses_the_path(breath):
    _, _, seq, sc, toy = breath
    sc = dataclasses.replace(sc, effects=dataclasses.replace(sc.effects,
                                                             nonlinear_geometry=True))
    res = solve_cycle(sc, toy)
    assert isinstance(res.transient, NonlinearPath)
    info = res.stats["nonlinear"]
    assert info["path_mode"] == "interpolated" and info["path_nodes"] < res.times_s.size
    assert np.abs(res.transient.nodal_displacement - seq.nodal_displacement).max() <= 0.01


@pytest.mark.parametrize("kw, match", [({"tol_mm": 0.0}, "tol_mm"),
                                       ({"tol_mm": float("nan")}, "tol_mm"),
                                       ({"nodes": 2}, "nodes"),
                                       ({"nodes": 9, "max_nodes": 5}, "max_nodes")])
def test_bad_path_options_are_named(breath, kw, match):
    systems, factors, _, _, _ = breath
    with pytest.raises(InputError, match=match):
        solve_nonlinear_path(systems, factors, follower="pressure", **kw)
