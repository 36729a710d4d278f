"""Hard cases (DESIGN §9): converge with bounded error, or stop with a named error."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import ConvergenceError, InputError, SingularSystemError
from voxlung.grid import VoxelGrid
from voxlung.mechanics import analytic as an
from voxlung.mechanics import solve_static
from voxlung.mechanics.problem import MechanicsProblem


def _lame_rms(n, nu, integration="sri", spacing_ratio=(1.0, 1.0, 1.0)):
    case = an.lame_shell_case(n, nu=nu, spacing_ratio=spacing_ratio).replace(
        integration=integration)
    return case.rms_error(case.solve(method="gmg", rtol=1e-10))


@pytest.mark.parametrize("nu", [0.45, 0.49, 0.499])
def test_near_incompressible_exact_cases(nu):
    """Uniaxial stress and confined compression stay exact as ν → 0.5 (no locking)."""
    for case in (an.uniaxial_case(nu=nu), an.confined_compression_case(nu=nu)):
        sol = case.solve(method="gmg", rtol=1e-12)
        err, umax = case.nodal_error(sol)
        assert err <= 1e-8 * umax


def test_no_volumetric_locking_lame_shell():
    """Lamé shell at b/h = 12: with selective-reduced integration the RMS error stays within
    15 % for ν = 0.45 … 0.499; full integration locks (≥ 2× the SRI error at ν = 0.499)."""
    errs = {nu: _lame_rms(12, nu) for nu in (0.45, 0.49, 0.499)}
    assert max(errs.values()) < 0.15, errs
    assert _lame_rms(12, 0.499, "full") > 2.0 * errs[0.499]


def test_anisotropic_spacing_1x1x3():
    """Voxels 1 × 1 × 3 (relative): exact cases exact, Lamé error bounded and decreasing."""
    case = an.uniaxial_case(spacing=(1.0, 1.0, 3.0))
    err, umax = case.nodal_error(case.solve(method="gmg", rtol=1e-12))
    assert err <= 1e-9 * umax
    coarse = _lame_rms(12, 0.3, spacing_ratio=(1.0, 1.0, 3.0))
    fine = _lame_rms(24, 0.3, spacing_ratio=(1.0, 1.0, 3.0))
    assert fine < 0.12 and fine < 0.6 * coarse


def test_contrast_1e4_laminate_exact():
    """Layers with E = 1 Pa and 10⁴ Pa in series: GMG-CG converges and stays exact."""
    case = an.laminate_case(layers=((4, 1.0), (4, 1e4), (4, 1.0), (4, 1e4)), pressure=0.01)
    sol = case.solve(method="gmg", rtol=1e-12)
    err, umax = case.nodal_error(sol)
    assert sol.info.converged and err <= 1e-8 * umax


def test_contrast_1e4_inclusions_converge():
    """Random stiff blocks (10⁴ : 1) in a soft matrix: GMG-CG converges in few iterations
    and matches the direct solve."""
    rng = np.random.default_rng(0)
    blocks = rng.random((4, 4, 4)) < 0.3
    E = np.where(np.kron(blocks, np.ones((4, 4, 4), bool)), 1e4, 1.0)
    grid = an.box_grid(E.shape, (1.0, 1.0, 1.0))
    anchors = np.zeros(E.shape, bool)
    anchors[0] = True
    kw = dict(nu=0.35, anchors=anchors, density=1000.0, gravity=(0.0, 0.0, -9.8))
    g = solve_static(grid, np.ones(E.shape, bool), E, method="gmg", rtol=1e-10, **kw)
    d = solve_static(grid, np.ones(E.shape, bool), E, method="direct", **kw)
    assert g.info.iterations < 60
    scale = np.abs(d.nodal_displacement).max()
    assert np.abs(g.nodal_displacement - d.nodal_displacement).max() < 1e-6 * scale


def test_single_voxel_bridge():
    """Two blocks joined by a one-voxel column; only the lower one is anchored. Gravity on the
    upper one flows through the bridge: converges, agrees with the direct solve, and the
    bridge carries the whole weight (the upper block moves far more than the lower)."""
    mask = np.zeros((13, 6, 6), bool)
    mask[:5] = True
    mask[8:] = True
    mask[5:8, 2, 2] = True
    anchors = np.zeros_like(mask)
    anchors[0] = True
    grid = an.box_grid(mask.shape, (1.0, 1.0, 1.0))
    kw = dict(nu=0.3, anchors=anchors, density=1000.0, gravity=(0.0, 0.0, -9.8))
    g = solve_static(grid, mask, 1000.0, method="gmg", rtol=1e-10, **kw)
    d = solve_static(grid, mask, 1000.0, method="direct", **kw)
    scale = np.abs(d.displacement).max()
    assert np.abs(g.displacement - d.displacement).max() < 1e-6 * scale
    uz = g.displacement[..., 2]
    assert np.abs(uz[10]).mean() > 5 * np.abs(uz[3]).mean()


def test_floating_component_is_named():
    mask = np.zeros((10, 8, 8), bool)
    mask[:4] = True
    mask[6:9, 2:5, 3:6] = True  # 27 voxels, no anchor
    anchors = np.zeros_like(mask)
    anchors[0] = True
    grid = VoxelGrid(mask.shape, (1.0, 1.0, 2.0), origin=(-10.0, 5.0, 100.0))
    with pytest.raises(SingularSystemError) as exc:
        solve_static(grid, mask, 1000.0, anchors=anchors, pleural_pressure=10.0)
    msg = str(exc.value)
    assert "27 voxels" in msg and "no anchor" in msg
    assert "mm" in msg and "112.0" in msg  # bounding box in LPS mm (z = 100 + 6·2)


def test_partially_supported_component_is_named():
    """Rollers on one plane leave in-plane translations and a rotation free."""
    mask = np.ones((4, 4, 4), bool)
    nshape = (5, 5, 5, 3)
    fixed = np.zeros(nshape, bool)
    fixed[0, :, :, 2] = True
    grid = an.box_grid(mask.shape, (1.0, 1.0, 1.0))
    with pytest.raises(SingularSystemError, match="3 of 6 rigid-body motions"):
        solve_static(grid, mask, 1.0, prescribed=(fixed, 0.0), pleural_pressure=1.0)


def test_support_springs_remove_singularity():
    """A floating block held only by chest-wall springs is solvable."""
    mask = np.zeros((8, 8, 8), bool)
    mask[2:6, 2:6, 2:6] = True
    grid = an.box_grid(mask.shape, (1.0, 1.0, 1.0))
    sol = solve_static(grid, mask, 1000.0, support_stiffness=10.0, density=1000.0,
                       gravity=(0.0, 9.8, 0.0), method="gmg")
    assert sol.info.converged
    uy = sol.displacement[..., 1][mask]
    assert np.all(uy > 0)  # sags along gravity (+y, posterior)


@pytest.mark.parametrize("bad, match", [
    (dict(mask=np.zeros((4, 4, 4), bool)), "mask is empty"),
    (dict(E=np.full((4, 4, 4), np.nan)), "NaN"),
    (dict(E=-5.0), "E must be > 0"),
    (dict(nu=0.5), "outside"),
    (dict(nu=0.7), "outside"),
    (dict(E=np.ones((3, 4, 4))), "shape"),
    (dict(anchors=np.ones((4, 4, 5), bool)), "shape"),
    (dict(gravity=(0, 9.8, 0)), "density"),
])
def test_bad_input_named_value_errors(bad, match):
    grid = an.box_grid((4, 4, 4), (1.0, 1.0, 1.0))
    kw = dict(mask=np.ones((4, 4, 4), bool), E=1000.0, nu=0.3,
              anchors=np.pad(np.ones((1, 4, 4), bool), ((0, 3), (0, 0), (0, 0))))
    kw.update(bad)
    with pytest.raises(InputError, match=match):
        MechanicsProblem(grid, kw.pop("mask"), kw.pop("E"), **kw)
    assert issubclass(InputError, ValueError)


def test_non_convergence_is_reported_not_silent():
    case = an.lame_shell_case(12)
    with pytest.raises(ConvergenceError) as exc:
        case.solve(method="jacobi", rtol=1e-12, maxiter=5)
    assert len(exc.value.history) == 6 and "maxiter=5" in str(exc.value)
