"""The mechanics API: an immutable declaration, its discrete system, loads and constraints on
chosen face and node sets, reactions, one unit system, one preconditioner protocol, and
inputs refused before they become a silent wrong answer."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from voxlung.errors import ConvergenceError, InputError, SingularSystemError
from voxlung.mechanics import (
    MM_KPA,
    SI,
    Dirichlet,
    DiscreteSystem,
    FaceSet,
    LinearSolver,
    MechanicsProblem,
    NodeSet,
    Pressure,
    UnitSystem,
    solve_static,
)
from voxlung.mechanics import analytic as an
from voxlung.mechanics import preconditioners as pre


def _block(shape=(5, 4, 6), spacing=(1.0, 1.3, 2.1), **kw):
    grid = an.box_grid(shape, spacing)
    kw.setdefault("fixed_nodes", Dirichlet.clamp("-z"))
    return MechanicsProblem(grid, np.ones(shape, bool), kw.pop("E", 1000.0), **kw)


# --------------------------------------------------------------------------- declaration
def test_problem_is_an_immutable_declaration():
    mask = np.ones((4, 4, 4), bool)
    E = np.full(mask.shape, 1000.0)
    prob = MechanicsProblem(an.box_grid(mask.shape, (1.0, 1.0, 1.0)), mask, E,
                            fixed_nodes=Dirichlet.clamp("-z"), pressure=Pressure(10.0, "+z"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        prob.nu = 0.2
    mask[:] = False  # the caller's arrays are copied: the declaration does not change
    E[:] = -1.0
    assert prob.mask.all() and np.all(prob.E == 1000.0)
    assert not prob.mask.flags.writeable and not prob.E.flags.writeable
    softer = dataclasses.replace(prob, E=500.0)
    u1 = prob.solve(method="direct").nodal_displacement
    u2 = softer.solve(method="direct").nodal_displacement
    assert np.abs(u2 - 2.0 * u1).max() < 1e-9 * np.abs(u2).max()
    with pytest.raises(InputError, match="outside"):
        dataclasses.replace(prob, nu=0.7)  # replace validates again


def test_discretise_returns_a_fresh_system_and_system_is_computed_once():
    prob = _block(pressure=Pressure(5.0, "+x"))
    s1, s2 = prob.discretise(), prob.discretise()
    assert isinstance(s1, DiscreteSystem) and s1 is not s2
    assert np.array_equal(s1.rhs, s2.rhs)
    op, rhs, uD = prob.system()
    assert prob.system()[0] is op and uD is None
    assert s1.offset == (0, 0, 0) and s1.units is MM_KPA
    assert s1.node_grid.shape == tuple(n + 1 for n in prob.grid.shape)


# --------------------------------------------------------------------------- loads
def test_side_explicit_and_bordering_face_sets_agree():
    """Pressure on the top side, the same faces listed explicitly, and the boundary shared
    with a 'lid' label above the block give the same nodal load."""
    shape = (6, 4, 5)
    mask = np.zeros(shape, bool)
    mask[1:5, 1:3, 1:4] = True
    lid = np.zeros(shape, bool)
    lid[5] = True
    faces = np.zeros(shape + (6,), bool)
    faces[4, 1:3, 1:4, 5] = True
    grid = an.box_grid(shape, (1.0, 1.0, 2.0))
    loads = []
    for on in ("+z", "z+", FaceSet.explicit(faces), FaceSet.bordering(lid)):
        prob = MechanicsProblem(grid, mask, 1e3, anchors=mask, pressure=Pressure(40.0, on))
        loads.append(prob.discretise().load)
    for f in loads[1:]:
        assert np.array_equal(f, loads[0])
    # total: −p A along z, in kernel units (mN for mm-kPa): 40 Pa × 6 mm² = 0.24 mN
    assert np.isclose(loads[0][..., 2].sum(), -40.0 * 3 * 2 * 1e-3)


def test_face_set_errors_are_named():
    grid = an.box_grid((3, 3, 3), (1.0, 1.0, 1.0))
    mask = np.ones((3, 3, 3), bool)
    with pytest.raises(InputError, match="side"):
        Pressure(1.0, on="top")
    interior = np.zeros((3, 3, 3, 6), bool)
    interior[1, 1, 1, 5] = True
    prob = MechanicsProblem(grid, mask, 1e3, anchors=mask,
                            pressure=Pressure(1.0, FaceSet.explicit(interior)))
    with pytest.raises(InputError, match="not exposed"):
        prob.discretise()
    with pytest.raises(InputError, match="finite"):
        Pressure(np.nan, "+z")


def test_pleural_pressure_is_the_exposed_face_pressure():
    mask = np.zeros((6, 6, 6), bool)
    mask[1:5, 1:5, 1:5] = True
    grid = an.box_grid(mask.shape, (1.0, 1.0, 1.0))
    a = MechanicsProblem(grid, mask, 1e3, support_stiffness=1.0, pleural_pressure=-20.0)
    b = MechanicsProblem(grid, mask, 1e3, support_stiffness=1.0,
                         pressure=Pressure(-20.0, FaceSet.exposed()))
    c = MechanicsProblem(grid, mask, 1e3, support_stiffness=1.0, pressure=-20.0)
    assert np.array_equal(a.discretise().load, b.discretise().load)
    assert np.array_equal(a.discretise().load, c.discretise().load)


def test_body_force_equals_density_times_gravity():
    rho, g = 800.0, np.array([0.0, 9.8, -3.0])
    a = _block(density=rho, gravity=g)
    b = _block(body_force=rho * g)  # N/m³
    assert np.allclose(a.discretise().load, b.discretise().load, rtol=1e-14, atol=0)


# --------------------------------------------------------------------------- constraints
def test_dirichlet_node_plane_per_component_and_values():
    """A plane x = 2 (node index) held along x only at 0.01 mm: exactly those DOFs fixed,
    the prescribed value appears in the solution, the other components are free."""
    prob = _block(fixed_nodes=[Dirichlet.clamp("-x"),
                               Dirichlet(NodeSet.plane("x", 2), "x", 0.01)])
    s = prob.discretise()
    fixed = s.operator.fixed
    assert fixed[:, :, 2, 0].all() and not fixed[:, :, 2, 1:].any()
    sol = prob.solve(method="direct", rtol=1e-12)
    assert np.allclose(sol.nodal_displacement[:, :, 2, 0], 0.01, rtol=1e-12)
    assert np.abs(sol.nodal_displacement[:, :, 2, 2]).max() > 1e-5  # Poisson: z moves


def test_dirichlet_errors_are_named():
    with pytest.raises(InputError, match="no node"):
        _block(fixed_nodes=Dirichlet(NodeSet.explicit(np.zeros((6, 5, 7), bool)))).discretise()
    with pytest.raises(InputError, match="outside the node lattice"):
        _block(fixed_nodes=Dirichlet(NodeSet.plane("z", 9)))
    clash = [Dirichlet.clamp("-z"), Dirichlet(NodeSet.plane("z", 0), "z", 0.1)]
    with pytest.raises(InputError, match="other values"):
        _block(fixed_nodes=clash).discretise()
    with pytest.raises(InputError, match="components"):
        Dirichlet("-z", "w")
    with pytest.raises(SingularSystemError, match="rigid-body"):
        _block(fixed_nodes=Dirichlet.roller("-z")).discretise()


def test_nodal_displacement_on_the_input_node_grid():
    """A mask away from the grid's corner: the solution is cropped, the full nodal field sits
    at the crop offset of the input grid's node lattice and is zero outside the mask."""
    shape = (10, 9, 8)
    mask = np.zeros(shape, bool)
    mask[4:8, 3:6, 2:6] = True
    grid = an.box_grid(shape, (1.0, 1.0, 1.5))
    sol = solve_static(grid, mask, 1e3, method="direct", anchors=mask & (np.arange(10) == 4)
                       [:, None, None], pressure=Pressure(50.0, "+z"))
    full = sol.nodal_displacement_full()
    assert full.shape == (11, 10, 9, 3) and sol.node_offset == (3, 2, 1)
    assert sol.input_node_grid.shape == (11, 10, 9)
    k, j, i = sol.node_offset
    n = sol.nodal_displacement.shape
    assert np.array_equal(full[k:k + n[0], j:j + n[1], i:i + n[2]], sol.nodal_displacement)
    assert np.isclose(np.abs(full).sum(), np.abs(sol.nodal_displacement).sum(), rtol=1e-13)
    top = full[8, 3:7, 2:7, 2]  # node plane z = 8 (top of the mask): pushed down
    assert np.all(top < 0)
    assert sol.reactions_full().shape == full.shape


# --------------------------------------------------------------------------- units
UNIT_SYSTEMS = [MM_KPA, SI, UnitSystem(0.37, 3.1e2, "odd"), UnitSystem(25.0, 1e-6, "tiny")]


def _all_loads_problem(units):
    """Pressure, springs, nodal forces, non-zero prescribed displacement, gravity and a body
    force on an anisotropic, heterogeneous block."""
    rng = np.random.default_rng(7)
    shape = (5, 4, 6)
    E = rng.uniform(300.0, 3000.0, shape)
    forces = np.zeros((6, 5, 7, 3))
    forces[5, 2, 3] = (1e-4, -2e-4, 3e-4)  # N
    support = np.zeros(shape, bool)
    support[:, :, -1] = True
    return _block(shape, (0.9, 1.3, 2.1), E=E, nu=0.35, units=units,
                  fixed_nodes=[Dirichlet.clamp("-z"), Dirichlet("+z", "z", -0.02)],
                  pressure=[Pressure(rng.uniform(10, 60, shape), "-x"), Pressure(25.0, "+y")],
                  support_stiffness=4.0, support_faces=support, nodal_forces=forces,
                  density=rng.uniform(200, 900, shape), gravity=(0.0, 9.80665, 0.0),
                  body_force=(120.0, 0.0, -40.0))


def test_change_of_units_changes_nothing():
    """The same problem in four kernel unit systems (mm-kPa-mN, SI, and two with non-unit
    length scales) gives the same displacements (mm) and reactions (N) to 1e-10, max-abs
    relative; and reactions + applied loads + spring forces balance."""
    sols = [_all_loads_problem(u).solve(method="direct", rtol=1e-13) for u in UNIT_SYSTEMS]
    ref = sols[0]
    assert np.abs(ref.reactions).max() > 0 and np.abs(ref.support_force_total).max() > 0
    for s in sols[1:]:
        for a, b in ((s.nodal_displacement, ref.nodal_displacement),
                     (s.displacement, ref.displacement), (s.reactions, ref.reactions)):
            assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max()
    for s in sols:
        total = s.reaction_total + s.applied_load_total + s.support_force_total
        assert np.abs(total).max() <= 1e-9 * np.abs(s.reactions).sum()


# --------------------------------------------------------------------------- solvers
def test_registry_builds_every_method_with_one_protocol():
    s = _block(pressure=Pressure(5.0, "+z")).discretise()
    r = np.random.default_rng(0).standard_normal(s.operator.shape) * s.operator.free
    for name in pre.METHODS:
        M = pre.build(name, s.operator)
        z = M.apply(r, np.empty_like(r))
        assert np.vdot(r, z) > 0 and np.all(z[s.operator.free == 0] == 0)
        d = M.describe()
        assert d["method"] == name and d["builds"] == 1
    with pytest.raises(InputError, match="method must be one of"):
        pre.build("ilu", s.operator)
    with pytest.raises(InputError, match="unknown amg options"):
        pre.build("amg", s.operator, smoother="x")
    with pytest.raises(InputError, match="unknown gmg options"):
        pre.build("gmg", s.operator, degre=3)


def test_amg_hierarchy_is_built_once_for_many_solves(monkeypatch):
    import pyamg

    calls = []
    real = pyamg.smoothed_aggregation_solver

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(pyamg, "smoothed_aggregation_solver", counting)
    s = _block(pressure=Pressure(5.0, "+z")).discretise()
    solver = LinearSolver(s, "amg")
    x1, i1 = solver.solve(rtol=1e-10)
    x2, i2 = solver.solve(2.0 * s.rhs, rtol=1e-10)
    assert len(calls) == 1 and i2.preconditioner_info["builds"] == 1
    assert i1.setup_s > 0 and i2.setup_s == 0.0
    assert np.abs(x2 - 2.0 * x1).max() < 1e-8 * np.abs(x2).max()


@pytest.mark.parametrize("method", ["gmg", "amg", "jacobi", "direct"])
def test_solver_update_follows_a_new_modulus(method):
    """u ∝ 1/E for pure loads: after ``update(system.with_E(2 E))`` the same solver object
    gives half the displacement; an operator of another lattice is refused."""
    prob = _block(pressure=Pressure(5.0, "+z"))
    s = prob.discretise()
    solver = s.solver(method)
    u1 = s.solve(solver=solver, rtol=1e-11).nodal_displacement
    stiffer = s.with_E(2000.0)
    solver.update(stiffer)
    u2 = stiffer.solve(solver=solver, rtol=1e-11).nodal_displacement
    assert np.abs(u2 - 0.5 * u1).max() < 1e-8 * np.abs(u1).max()
    assert solver.preconditioner.updates == 1 and np.all(stiffer.problem.E == 2000.0)
    # a solver handed a system it was not built for follows it (never the stale operator)
    u3 = s.with_E(4000.0).solve(solver=solver, rtol=1e-11).nodal_displacement
    assert np.abs(u3 - 0.25 * u1).max() < 1e-8 * np.abs(u1).max()
    assert solver.preconditioner.updates == 2
    other = _block((4, 4, 4), pressure=Pressure(5.0, "+z")).discretise()
    with pytest.raises(InputError, match="same lattice"):
        solver.update(other)


def test_lazy_update_keeps_the_preconditioner_until_it_goes_stale():
    """``refresh="lazy"``: after a ±30 % per-voxel change of E the kept multigrid converges
    within the limit (no refresh, the fresh solver's answer to rtol); after a change of E's
    pattern (a 1000 × stiffer half, a 1000:1 checkerboard) it reaches the limit
    ``max(2 n₀, n₀ + 10)``, is refreshed, and CG finishes from there with the right answer.
    Unknown ``refresh`` values and another lattice are named errors."""
    rng = np.random.default_rng(3)
    shape = (12, 12, 16)
    opts = {"coarse_nodes": 60}
    s = _block(shape, (1.0, 1.0, 1.0), pressure=Pressure(5.0, "+z")).discretise()
    solver = s.solver("gmg", opts)
    first = s.solve(solver=solver, rtol=1e-10)
    n0 = first.info.iterations
    assert len(first.info.levels) >= 3 and first.info.lazy is None

    def fresh(sys_):
        return sys_.solve(method="gmg", options=opts, rtol=1e-10).nodal_displacement

    noisy = s.with_E(1000.0 * (1.0 + rng.uniform(-0.3, 0.3, shape)))
    kept = noisy.solve(solver=solver, rtol=1e-10, refresh="lazy")
    assert solver.preconditioner.updates == 0 and solver.preconditioner.builds == 1
    assert kept.info.lazy == {"limit": max(2 * n0, n0 + 10),
                              "kept_iterations": kept.info.iterations, "refreshed": False,
                              "refresh_s": 0.0}
    assert kept.info.converged and kept.info.as_dict()["lazy"]["refreshed"] is False
    u = fresh(noisy)
    assert np.abs(kept.nodal_displacement - u).max() < 1e-8 * np.abs(u).max()
    x = np.arange(shape[2])[None, None, :]
    patterns = {"half": np.where(x < 8, 1e6, 1e3) * np.ones(shape),
                "checkerboard": np.where((np.indices(shape) // 2).sum(0) % 2 == 0, 1e6, 1e3)}
    for k, E in enumerate(patterns.values(), start=1):
        stiff = s.with_E(E)
        out = stiff.solve(solver=solver, rtol=1e-10, refresh="lazy")
        limit = out.info.lazy["limit"]
        assert out.info.lazy["refreshed"] and out.info.lazy["kept_iterations"] == limit
        assert solver.preconditioner.updates == k and out.info.iterations > limit
        assert out.info.converged and len(out.info.residuals) == out.info.iterations + 1
        u = fresh(stiff)
        assert np.abs(out.nodal_displacement - u).max() < 1e-8 * np.abs(u).max()
    back = solver.preconditioner.operator  # the E it was last refreshed for: not stale
    solver.update(back, refresh="lazy")
    _, info = solver.solve(s.rhs, rtol=1e-10)
    assert info.lazy is None and info.converged
    with pytest.raises(InputError, match="refresh must be one of"):
        solver.update(noisy, refresh="sometimes")
    other = _block((4, 4, 4), pressure=Pressure(5.0, "+z")).discretise()
    with pytest.raises(InputError, match="same lattice"):
        solver.update(other, refresh="lazy")


def test_direct_checks_its_residual():
    """'direct' reports the residual it computed and fails honestly when it cannot reach
    rtol (it used to claim convergence unconditionally)."""
    prob = _block(pressure=Pressure(5.0, "+z"))
    sol = prob.solve(method="direct", rtol=1e-10)
    assert sol.info.converged and len(sol.info.residuals) >= 2
    assert sol.info.residuals[-1] <= 1e-10
    with pytest.raises(ConvergenceError, match="maxiter=1"):
        prob.solve(method="direct", rtol=1e-300, maxiter=1)


def test_solve_static_passes_solver_options_and_warm_start():
    kw = dict(fixed_nodes=Dirichlet.clamp("-z"), pressure=Pressure(5.0, "+z"))
    grid = an.box_grid((8, 8, 8), (1.0, 1.0, 1.0))
    mask = np.ones((8, 8, 8), bool)
    one = solve_static(grid, mask, 1e3, mg_options={"coarse_nodes": 10}, rtol=1e-10, **kw)
    assert len(one.info.levels) >= 3
    big = solve_static(grid, mask, 1e3, mg_options={"coarse_nodes": 10**6}, rtol=1e-10, **kw)
    assert len(big.info.levels) == 1
    warm = solve_static(grid, mask, 1e3, x0=one, rtol=1e-8, **kw)
    assert warm.info.iterations == 0
    warm_full = solve_static(grid, mask, 1e3, x0=one.nodal_displacement_full(), rtol=1e-8, **kw)
    assert warm_full.info.iterations == 0
    with pytest.raises(InputError, match="x0 has shape"):
        solve_static(grid, mask, 1e3, x0=np.zeros(3), **kw)
    with pytest.raises(InputError, match="mg_options"):
        solve_static(grid, mask, 1e3, method="amg", mg_options={"degree": 2}, **kw)


# --------------------------------------------------------------------------- bad input (§2)
def _grid4():
    return an.box_grid((4, 4, 4), (1.0, 1.0, 1.0))


def test_float_mask_with_nan_background_is_refused():
    m = np.full((4, 4, 4), np.nan)
    m[1:3, 1:3, 1:3] = 1.0
    with pytest.raises(InputError, match="NaN"):
        solve_static(_grid4(), m, 1e3, support_stiffness=1.0, pleural_pressure=-10.0)
    labels = np.zeros((4, 4, 4), int)
    labels[1:3] = 2
    with pytest.raises(InputError, match="other than 0 and 1"):
        MechanicsProblem(_grid4(), labels, 1e3)
    ok = MechanicsProblem(_grid4(), np.nan_to_num(m) > 0.5, 1e3)
    assert ok.mask.sum() == 8
    assert MechanicsProblem(_grid4(), np.nan_to_num(m), 1e3).mask.sum() == 8  # 0/1 floats


def test_nan_density_inside_the_mask_is_refused():
    rho = np.full((4, 4, 4), 500.0)
    rho[2, 2, 2] = np.nan
    with pytest.raises(InputError, match="density has 1 NaN"):
        solve_static(_grid4(), np.ones((4, 4, 4), bool), 1e3, anchors=np.ones((4, 4, 4), bool),
                     density=rho, gravity=(0, 9.8, 0))


@pytest.mark.parametrize("rtol, maxiter", [(np.nan, 10), (-1e-8, 10), (0.0, 10), (1.5, 10),
                                           (1e-8, 0), (1e-8, 2.5), (1e-8, -3)])
def test_bad_solver_tolerances_are_input_errors(rtol, maxiter):
    prob = _block(pressure=Pressure(5.0, "+z"))
    with pytest.raises(InputError, match="rtol|maxiter"):
        prob.solve(rtol=rtol, maxiter=maxiter)
    with pytest.raises(InputError, match="rtol|maxiter"):
        LinearSolver(prob.discretise(), "jacobi").solve(rtol=rtol, maxiter=maxiter)


def test_non_finite_solution_is_a_solver_failure(monkeypatch):
    prob = _block(pressure=Pressure(5.0, "+z"))

    def broken(self, b=None, **kw):
        x = np.full(self.operator.shape, np.nan)
        from voxlung.mechanics.solvers import SolveInfo
        return x, SolveInfo(self.method, converged=True, residuals=[1.0, 0.0])

    monkeypatch.setattr(LinearSolver, "solve", broken)
    with pytest.raises(ConvergenceError, match="non-finite.*solver failure"):
        prob.solve()


def test_poisson_ratio_limits():
    """ν ≤ 0.499 is accepted silently; up to 0.4995 with a warning of the iteration cost;
    0.4999 (about 1000 CG iterations for the same answer) is refused."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _block(nu=0.499)
    with pytest.warns(UserWarning, match="CG iterations"):
        _block(nu=0.4995)
    with pytest.raises(InputError, match="0.499"):
        _block(nu=0.4999)


def test_with_E_refreshes_the_right_hand_side_of_prescribed_displacements():
    """Displacement-driven axial test: scaling E leaves u unchanged and scales the
    reactions (the right-hand side −A u_D depends on E and is rebuilt)."""
    from voxlung.cases.lungs import random_modulus_cube

    s = random_modulus_cube(4).discretise()
    a = s.solve(method="direct", rtol=1e-12)
    b = s.with_E(3.0 * np.asarray(s.problem.E)).solve(method="direct", rtol=1e-12)
    assert np.abs(b.nodal_displacement - a.nodal_displacement).max() <= \
        1e-10 * np.abs(a.nodal_displacement).max()
    assert np.abs(b.reactions - 3.0 * a.reactions).max() <= 1e-9 * np.abs(b.reactions).max()
    assert abs(a.reaction_total[2]) <= 1e-9 * np.abs(a.reactions[..., 2]).max()  # self-equilibrated
    with pytest.raises(InputError, match="NaN"):
        s.with_E(np.full(s.grid.shape, np.nan))
