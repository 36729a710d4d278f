"""A static solve's result stores its fields on the mask's bounding box (issue 25).

Checked on two small lung-like problems set in a larger grid (one with a rotated direction
matrix): the whole-grid fields padded on request equal, bit for bit, what the result held
before (recomputed here from the same kernel solution the way the old
``DiscreteSystem.solution`` did); only box-sized arrays are stored; the float32 export is
the float64 field rounded.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.cases.lungs import lung_pair_problem
from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.lattice import corner_mean
from voxlung.mechanics import MechanicsProblem

MARGIN = ((3, 2), (4, 1), (2, 5))  # voxels added around the lungs' box (z, y, x)


def _rotation():
    c, s = np.cos(0.3), np.sin(0.3)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _problem(rotated=False):
    small = lung_pair_problem((8, 10, 14), seed=1)
    pad = lambda a: np.pad(np.asarray(a), MARGIN)  # noqa: E731
    shape = pad(small.mask).shape
    grid = VoxelGrid(shape, small.grid.spacing, (10.0, -4.0, 3.0),
                     _rotation() if rotated else np.eye(3))
    return MechanicsProblem(grid, pad(small.mask), pad(small.E), nu=small.nu,
                            anchors=pad(small.anchors), pleural_pressure=-100.0,
                            gravity=(0.0, 9.81, 0.0), density=300.0, support_stiffness=0.2)


def _old_fields(system, x):
    """The fields of the result as the solution step made them before issue 25:
    ``(displacement on the whole grid, nodal displacement, reactions on the box)``."""
    op = system.operator
    compact = op.storage == "compact"
    u = np.array(x, dtype=np.float64).reshape(op.shape)
    if system.prescribed is not None:
        u += system.prescribed
    if not compact:
        u *= op.active[..., None]
    idx = np.flatnonzero(system.constrained)
    reactions = np.zeros(op.shape)
    reactions.reshape(-1)[idx] = (op.apply(u, constrained=False).reshape(-1)[idx]
                                  - system.constrained_load)
    if compact:
        u, reactions = op.expand(u), op.expand(reactions)
    grid, units = system.grid, system.units
    reactions_n = grid.vector_to_world(units.force_to_newton(reactions))
    u_world = grid.vector_to_world(units.displacement_to_mm(u))
    full = np.zeros(grid.shape + (3,))
    lo, hi = system.offset, system.stop
    full[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = \
        corner_mean(u_world) * system.mask[..., None]
    return full, u_world, reactions_n


@pytest.mark.parametrize("storage", ["box", "compact"])
@pytest.mark.parametrize("rotated", [False, True])
def test_padded_fields_equal_the_old_whole_grid_fields(storage, rotated):
    prob = _problem(rotated)
    system = prob.discretise(storage=storage)
    x, info = system.solver("gmg").solve(rtol=1e-10)
    sol = system.solution(x, info)
    disp, nodal, reactions = _old_fields(system, x)
    assert sol.displacement.shape == prob.grid.shape + (3,)
    assert np.array_equal(sol.displacement, disp)
    assert np.array_equal(sol.nodal_displacement, nodal)
    if rotated:  # the rotation of the reaction rows: the same products, rows taken apart
        assert np.allclose(sol.reactions, reactions, rtol=0.0,
                           atol=1e-14 * np.abs(reactions).max())
    else:
        assert np.array_equal(sol.reactions, reactions)
    assert np.allclose(sol.reaction_total, reactions.reshape(-1, 3).sum(0), rtol=1e-12,
                       atol=1e-15)
    assert np.array_equal(sol.magnitude(), np.linalg.norm(disp, axis=-1))
    assert np.array_equal(sol.reactions_full()[tuple(slice(o, o + n) for o, n in zip(
        sol.node_offset, sol.node_grid.shape, strict=True))], sol.reactions)
    # equilibrium still closes with the stored reactions
    tot = sol.reaction_total + sol.applied_load_total + sol.support_force_total
    assert np.abs(tot).max() <= 1e-6 * np.abs(sol.applied_load_total).max()


def test_only_box_arrays_are_stored():
    prob = _problem()
    sol = prob.solve(rtol=1e-10)
    box = sol.box
    box_shape = tuple(s.stop - s.start for s in box)
    lo = np.argwhere(prob.mask).min(0) - 1  # the bounding box and one voxel around it
    hi = np.argwhere(prob.mask).max(0) + 2
    assert box == tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    assert sol.displacement_box.shape == box_shape + (3,)
    assert sol.displacement_box.dtype == np.float64
    arrays = {k: v for k, v in vars(sol).items()
              if isinstance(v, np.ndarray) and k not in ("problem", "system")}
    grid_bytes = prob.grid.size * 3 * 8
    for k, v in arrays.items():  # nothing on the whole grid, nothing padded on access kept
        assert v.shape[:3] != prob.grid.shape, k
    sol.displacement  # noqa: B018 - padded on access, not cached
    assert "displacement" not in vars(sol)
    n_constrained_nodes = int(np.any(sol.system.constrained, axis=-1).sum())
    assert sol.reaction_nodes.shape == (n_constrained_nodes,)
    assert sol.reaction_forces.shape == (n_constrained_nodes, 3)
    box_bytes = int(np.prod(box_shape)) * 3 * 8
    node_bytes = int(np.prod(sol.node_grid.shape)) * 3 * 8
    assert sol.nbytes == box_bytes + node_bytes + sol.reaction_nodes.nbytes \
        + sol.reaction_forces.nbytes + 2 * 3 * 8  # and the two load totals
    assert sum(v.nbytes for v in arrays.values()) == sol.nbytes
    assert sol.nbytes < 0.6 * 2 * grid_bytes  # the old result: two grid-sized fields and more
    assert sol.info.preconditioner is None  # the result keeps no solver


def test_float32_export_and_regions():
    sol = _problem().solve(rtol=1e-10)
    u = sol.displacement
    f32 = sol.displacement_full(dtype=np.float32)
    assert f32.dtype == np.float32 and f32.shape == u.shape
    assert np.array_equal(f32, u.astype(np.float32))
    n32 = sol.nodal_displacement_full(dtype=np.float32)
    assert n32.dtype == np.float32 and np.array_equal(n32, sol.nodal_displacement_full()
                                                      .astype(np.float32))
    # any region of the input grid, inside, across or outside the stored box
    nz, ny, nx = sol.grid.shape
    for region in (sol.box, (slice(1, nz - 1), slice(0, ny), slice(2, 9)),
                   (slice(0, 2), slice(0, 3), slice(0, 1)), (slice(None),) * 3):
        got = sol.displacement_in(region, dtype=np.float32)
        assert np.array_equal(got, u[region].astype(np.float32)), region
        assert np.array_equal(sol.displacement_in(region), u[region])
    for bad in ((slice(0, 4, 2), slice(None), slice(None)), (slice(None),) * 2, "all"):
        with pytest.raises(InputError):
            sol.displacement_in(bad)
    assert sol.summary()["max_displacement_mm"] == float(np.linalg.norm(
        u, axis=-1)[sol.problem.mask].max())


def test_warm_start_and_nonlinear_results_use_the_box_too():
    from voxlung.mechanics.nonlinear import solve_nonlinear

    prob = _problem()
    sol = prob.solve(rtol=1e-10)
    again = prob.solve(rtol=1e-10, x0=sol)
    assert again.info.iterations <= 1
    small = dataclasses.replace(prob, pleural_pressure=-1e-3, gravity=None, density=None)
    nl = solve_nonlinear(small, rtol=1e-10)
    assert nl.displacement_box.shape == sol.displacement_box.shape
    assert np.array_equal(nl.displacement, nl.system.voxel_centres(nl.nodal_displacement))
    lin = small.solve(rtol=1e-12)
    ref = np.abs(lin.reactions).max()
    assert np.abs(nl.reactions - lin.reactions).max() <= 1e-5 * ref
