"""Chest-wall springs along the pleural normal (``support_mode="normal"``).

A normal spring on a surface node has the stiffness block ``k A n nᵀ`` (``n`` the unit
outward normal of the smoothed signed distance, ``A`` the node's share of the area): it
holds motion into or away from the wall and lets the body slide along it. The tests state
each problem and its exact answer.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import InputError, SingularSystemError
from voxlung.kernels import hex8 as k_hex8
from voxlung.mechanics import MechanicsProblem, Pressure
from voxlung.mechanics import analytic as an
from voxlung.mechanics.loads import foundation_springs, normal_springs, surface_normals
from voxlung.mechanics.operator import ElasticityOperator

G = 9.80665


def _column(L=6, w=3):
    """A w × w × L column filling its grid laterally, one empty layer below and above.

    The grid ends at the column's sides, so the mask continues there (no side surface): its
    only surfaces are the base (−z) and the top (+z)."""
    mask = np.zeros((L + 2, w, w), bool)
    mask[1:L + 1] = True
    base = np.zeros_like(mask)
    base[1] = True
    return an.box_grid(mask.shape, (2.0, 2.0, 2.5)), mask, base


def _nodal_z(sol):
    """u_z (mm) per node layer of the cropped lattice, with its spread over the layer."""
    uz = sol.nodal_displacement[..., 2]
    act = sol.system.operator.active
    layers = [uz[k][act[k]] for k in range(uz.shape[0]) if act[k].any()]
    return np.array([v.mean() for v in layers]), max(float(np.ptp(v)) for v in layers)


@pytest.mark.parametrize("load", ["pressure", "gravity"])
def test_column_on_normal_springs(load):
    """A column (ν = 0, E) resting on normal springs k at its base, held laterally by rollers
    on −x and −y (the springs alone let it slide). Under a top pressure p:
    u_z(z) = −p/k − p z / E; under its own weight ρ g: u_z(z) = −ρ g L / k − (ρ g / E)
    (L z − z² / 2) — the spring takes the whole load, k × base area. Exact at the nodes."""
    L, E, k, rho, p = 6, 800.0, 40.0, 700.0, 30.0
    grid, mask, base = _column(L)
    kw = dict(pressure=Pressure(p, on="+z")) if load == "pressure" else dict(
        density=rho, gravity=(0.0, 0.0, -G))
    prob = MechanicsProblem(grid, mask, E, nu=0.0, support_stiffness=k, support_faces=base,
                            support_mode="normal", fixed_nodes=an.rollers("-x", "-y"), **kw)
    sol = prob.solve(method="gmg", rtol=1e-13)
    uz, spread = _nodal_z(sol)
    hz = grid.spacing[2]
    z = np.arange(L + 1) * hz  # mm above the base
    if load == "pressure":
        exact = -p / k - p * z / E
        total = p * 6.0 * 6.0 * 1e-6  # N on the 6 × 6 mm top
    else:
        q = rho * G * 1e-3  # Pa per mm of height
        exact = -q * L * hz / k - (q / E) * (L * hz * z - z * z / 2)
        total = q * L * hz * 6.0 * 6.0 * 1e-6
    assert np.max(np.abs(uz - exact)) <= 1e-9 * np.max(np.abs(exact))
    assert spread <= 1e-9 * np.max(np.abs(exact))  # every layer moves as one
    assert np.isclose(sol.support_force_total[2], total, rtol=1e-9)
    assert np.max(np.abs(sol.support_force_total[:2])) <= 1e-12 * total


def test_normal_springs_carry_no_tangential_load():
    """The column under an oblique gravity (g_x, 0, −g_z), held by rollers on −x and −y
    (u_x = 0, u_y = 0 on those sides): the normal springs of the base carry
    exactly the normal part of the weight and nothing along the wall (their x force is 0),
    the rollers all of the tangential part. The axis springs (the scheme before) put springs
    along x on the side faces of the base layer, which take part of the tangential load."""
    L, E, k, rho = 6, 800.0, 40.0, 700.0
    grid, mask, base = _column(L)
    gx, gz = 0.5 * G, -G
    out = {}
    for mode in ("normal", "axis"):
        prob = MechanicsProblem(grid, mask, E, nu=0.0, support_stiffness=k, support_faces=base,
                                support_mode=mode, density=rho, gravity=(gx, 0.0, gz),
                                fixed_nodes=an.rollers("-x", "-y"))
        out[mode] = prob.solve(method="direct", rtol=1e-12)
    weight = rho * mask.sum() * np.prod(grid.spacing) * 1e-9  # kg
    s = out["normal"]
    assert np.isclose(s.support_force_total[2], -weight * gz, rtol=1e-9)
    assert abs(s.support_force_total[0]) <= 1e-12 * weight * G
    assert np.isclose(s.reaction_total[0], -weight * gx, rtol=1e-9)
    assert abs(out["axis"].support_force_total[0]) > 1e-3 * weight * gx


def _tilted_slab(slope=0.5, nx=48, ny=3, nz=34):
    """Voxels below the plane z = 4 + slope · x (voxel units, unit spacing), filling y."""
    k, _, i = np.meshgrid(np.arange(nz) + 0.5, np.arange(ny), np.arange(nx) + 0.5,
                          indexing="ij")
    mask = k < 4.0 + slope * i
    n = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)  # outward normal of the plane
    t = np.array([1.0, 0.0, slope]) / np.hypot(slope, 1.0)  # along the plane, in x–z
    return mask, n, t


def _plane_nodes(nodes, shape, slope, margin=8):
    k, _, i = np.unravel_index(nodes, tuple(s + 1 for s in shape))
    near = np.abs(k - (4.0 + slope * i)) < 1.5
    return near & (i > margin) & (i < shape[2] - margin) & (k > 1)


def test_normal_springs_let_a_tilted_surface_slide():
    """On a staircase plane tilted 26.6° the smoothed normals are the plane's normal (median
    error < 2°), the springs' energy for a translation along the plane is < 1 % of that for
    one along the normal, and the areas sum to the plane's area. The axis springs of every
    staircase face resist sliding almost as much as pushing."""
    slope = 0.5
    mask, n_exact, t = _tilted_slab(slope)
    h = (1.0, 1.0, 1.0)
    nodes, B = normal_springs(mask, h, 1.0)
    sel = _plane_nodes(nodes, mask.shape, slope)
    n = surface_normals(mask, h).reshape(-1, 3)[nodes[sel]]
    ang = np.degrees(np.arccos(np.clip(n @ n_exact, -1, 1)))
    assert np.median(ang) < 2.0 and ang.max() < 6.0
    Bs = B[sel]
    ratio = np.einsum("a,nab,b->", t, Bs, t) / np.einsum("a,nab,b->", n_exact, Bs, n_exact)
    assert ratio < 1e-2
    # area: each column of the plane (one voxel in x and y) has area √(1 + slope²)
    ncols = np.unique(np.unravel_index(nodes[sel], tuple(s + 1 for s in mask.shape))[2]).size
    area = np.trace(Bs, axis1=1, axis2=2).sum() / ncols  # per x column of nodes, ny wide
    assert abs(area / (mask.shape[1] * np.hypot(slope, 1.0)) - 1.0) < 0.1
    s = foundation_springs(mask, h, 1.0).reshape(-1, 3)[nodes[sel]]
    Ba = np.zeros((s.shape[0], 3, 3))
    Ba[:, [0, 1, 2], [0, 1, 2]] = s
    ratio_axis = np.einsum("a,nab,b->", t, Ba, t) / np.einsum("a,nab,b->", n_exact, Ba, n_exact)
    assert ratio_axis > 0.5


def test_springs_matrix_is_symmetric_psd_with_one_rank_per_node():
    """On a voxel sphere: every block is symmetric, PSD and of rank one, the assembled
    springs matrix has rank = number of surface nodes, and the area is 4πR² within 1 %."""
    R, N = 6, 16
    c = N / 2
    z, y, x = np.meshgrid(*(np.arange(N) + 0.5,) * 3, indexing="ij")
    mask = (x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2 < R * R
    nodes, B = normal_springs(mask, (1.0, 1.0, 1.0), 2.0)
    assert np.array_equal(B, np.transpose(B, (0, 2, 1)))
    w = np.linalg.eigvalsh(B)
    assert w.min() >= -1e-12 * w.max()
    assert np.all(w[:, 1] <= 1e-12 * w[:, 2]) and np.all(w[:, 2] > 0)
    S = np.zeros((3 * nodes.size, 3 * nodes.size))
    for m in range(nodes.size):
        S[3 * m:3 * m + 3, 3 * m:3 * m + 3] = B[m]
    assert np.linalg.matrix_rank(S, tol=1e-10 * w.max()) == nodes.size
    assert abs(np.trace(B, axis1=1, axis2=2).sum() / 2.0 / (4 * np.pi * R * R) - 1) < 0.01


def test_block_spring_kernel_matches_numpy_twin(rng):
    x = rng.standard_normal((500, 3))
    nodes = rng.choice(500, 120, replace=False).astype(np.int64)
    B = rng.standard_normal((120, 3, 3))
    a = rng.standard_normal((500, 3))
    b = a.copy()
    k_hex8.node_blocks_add(x, nodes, B, a)
    k_hex8.node_blocks_add_ref(x, nodes, B, b)
    assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b))
    w = (rng.random((500, 3)) < 0.7).astype(np.uint8)
    a = np.zeros((500, 3))
    k_hex8.node_blocks_add_w(x, nodes, B, w, a)
    b = k_hex8.node_blocks_add_ref(x, nodes, B, np.zeros((500, 3))) * w
    assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b))


def _lung_like(shape=(12, 14, 18)):
    z, y, x = np.meshgrid(*(np.arange(s) + 0.5 for s in shape), indexing="ij")
    c = [s / 2 for s in shape]
    mask = sum(((v - m) / (m - 1.5)) ** 2 for v, m in zip((z, y, x), c, strict=True)) < 1
    anchors = np.zeros(shape, bool)
    anchors[shape[0] // 2, shape[1] // 2 - 1:shape[1] // 2 + 1, 2:5] = True
    return an.box_grid(shape, (2.0, 2.0, 2.5)), mask, anchors & mask


def test_apply_equals_assembled_with_normal_springs(rng):
    grid, mask, anchors = _lung_like()
    prob = MechanicsProblem(grid, mask, 1000.0, nu=0.35, anchors=anchors,
                            support_stiffness=50.0, support_mode="normal",
                            pleural_pressure=-10.0)
    op = prob.discretise().operator
    assert op.spring_blocks is not None and op.springs is None
    A, nodes = op.assemble(compress=True)
    x = rng.standard_normal(op.shape) * op.free
    y = op.apply(x)
    ya = (A @ x.reshape(-1, 3)[nodes].ravel()).reshape(-1, 3)
    assert np.max(np.abs(ya - y.reshape(-1, 3)[nodes])) <= 1e-12 * np.max(np.abs(y))
    d = op.diagonal().reshape(-1, 3)[nodes].ravel()
    assert np.allclose(d, A.diagonal() * op.free.reshape(-1, 3)[nodes].ravel(), rtol=1e-13)
    assert np.abs(A - A.T).max() <= 1e-13 * np.abs(A).max()


@pytest.mark.parametrize("coarsening,coarse", [("topology", "galerkin"),
                                               ("topology", "rediscretise"),
                                               ("box", "rediscretise")])
def test_multigrid_with_normal_springs_converges_like_axis_springs(coarsening, coarse):
    """Pleural suction and supine gravity on an anchored ellipsoid on chest-wall springs:
    the multigrid hierarchy carries the block springs (lumped Pᵀ S P on every level), so CG
    agrees with the direct solve in a few more iterations than with the axis springs (the
    sliding modes the normal springs leave free are softer; measured on this case, rtol
    1e-10: topology 7 → 10, box 9 → 13)."""
    grid, mask, anchors = _lung_like()
    its = {}
    for mode in ("axis", "normal"):
        prob = MechanicsProblem(grid, mask, 1000.0, nu=0.35, anchors=anchors,
                                support_stiffness=50.0, support_mode=mode,
                                pleural_pressure=-100.0, density=300.0,
                                gravity=(0.0, G, 0.0))
        sol = prob.solve(method="gmg", rtol=1e-10,
                         mg_options={"coarsening": coarsening, "coarse": coarse,
                                     "coarse_nodes": 100})
        ref = prob.solve(method="direct", rtol=1e-12)
        err = np.abs(sol.nodal_displacement - ref.nodal_displacement).max()
        assert err <= 1e-7 * np.abs(ref.nodal_displacement).max()
        assert sol.info.levels and len(sol.info.levels) >= 2
        its[mode] = sol.info.iterations
        total = sol.reaction_total + sol.applied_load_total + sol.support_force_total
        assert np.max(np.abs(total)) <= 1e-8 * np.max(np.abs(sol.applied_load_total))
    assert its["normal"] <= 1.5 * its["axis"] + 1


def test_normal_springs_alone_let_a_column_slide():
    """Normal springs under a flat base hold z and the tilts, not the sliding: without the
    rollers the check names the three free rigid motions before any solve."""
    grid, mask, base = _column()
    prob = MechanicsProblem(grid, mask, 800.0, support_stiffness=40.0, support_faces=base,
                            support_mode="normal", pressure=Pressure(10.0, on="+z"))
    with pytest.raises(SingularSystemError, match="3 of 6 rigid-body motions"):
        prob.discretise()
    axis = MechanicsProblem(grid, mask, 800.0, support_stiffness=40.0, support_faces=base,
                            support_mode="axis", pressure=Pressure(10.0, on="+z"))
    axis.discretise()  # the axis springs on the base layer's sides hold it


def test_multigrid_update_refuses_other_springs():
    from voxlung.mechanics.multigrid import GeometricMultigrid

    grid, mask, anchors = _lung_like()
    kw = dict(nu=0.35, anchors=anchors, support_mode="normal", pleural_pressure=-10.0)
    op = MechanicsProblem(grid, mask, 1000.0, support_stiffness=50.0, **kw).discretise().operator
    mg = GeometricMultigrid(op, coarse_nodes=100)
    mg.update(op.with_E(op.E * 1.3))
    other = MechanicsProblem(grid, mask, 1000.0, support_stiffness=60.0, **kw).discretise()
    with pytest.raises(InputError, match="springs"):
        mg.update(other.operator)


@pytest.mark.parametrize("bad", [dict(support_mode="tangent"), dict(support_smoothing=0.0),
                                 dict(support_smoothing="wide")])
def test_bad_support_options_are_named_errors(bad):
    grid, mask, anchors = _lung_like()
    with pytest.raises(InputError, match="support_"):
        MechanicsProblem(grid, mask, 1000.0, support_stiffness=5.0, **bad)


def test_block_springs_are_kept_by_with_E():
    grid, mask, anchors = _lung_like()
    op = MechanicsProblem(grid, mask, 1000.0, anchors=anchors, support_stiffness=5.0,
                          support_mode="normal").discretise().operator
    assert isinstance(op, ElasticityOperator)
    op2 = op.with_E(op.E * 2)
    assert all(a is b for a, b in zip(op2.spring_blocks, op.spring_blocks, strict=True))


def test_scene_chooses_the_chest_wall_springs():
    """Scenes put the chest wall on normal springs by default; ``constraints.
    chest_wall_springs = "axis"`` selects the axis springs; other values are named errors."""
    from voxlung.pipeline.cycle import ellipsoid_lungs, solve_cycle
    from voxlung.scene import SceneError, parse_scene

    doc = {"volume": {"source": "phantom"}, "material": {"E": 1000.0, "density": 250.0},
           "loading": {"calibrate": "volume", "target_volume_ml": 10.0},
           "time": {"dt_s": 0.5}, "effects": {"nonlinear_geometry": False, "gravity": True,
                                              "chest_wall": True}}
    model = ellipsoid_lungs()
    default_mode = parse_scene(doc).constraints.chest_wall_springs
    assert default_mode == "normal"
    for springs in ("normal", "axis"):
        sc = parse_scene({**doc, "constraints": {"chest_wall_springs": springs}})
        res = solve_cycle(sc, model)
        op = res.patterns["gravity"].system.operator
        assert (op.spring_blocks is not None) == (springs == "normal")
        assert (op.springs is not None) == (springs == "axis")
    with pytest.raises(SceneError, match="chest_wall_springs"):
        parse_scene({"constraints": {"chest_wall_springs": "tangent"}})


def test_large_deformation_column_on_normal_springs():
    """The St Venant–Kirchhoff solve keeps the normal springs (3 × 3 blocks, not diagonal
    springs): the ν = 0 column under a dead top pressure p has one uniform stretch λ with
    ``λ (λ² − 1)/2 · E = −p`` (nominal stress −p, no lateral strain) on a base that sinks by
    p/k — ``u_z(z) = −p/k + (λ − 1) z``, exact at the nodes. Without the springs the column
    has no vertical support and no equilibrium."""
    from voxlung.mechanics.nonlinear import solve_nonlinear

    L, E, k, p = 6, 800.0, 40.0, 100.0
    grid, mask, base = _column(L)
    prob = MechanicsProblem(grid, mask, E, nu=0.0, support_stiffness=k, support_faces=base,
                            support_mode="normal", fixed_nodes=an.rollers("-x", "-y"),
                            pressure=Pressure(p, on="+z"))
    assert prob.discretise().operator.springs is None  # the blocks alone hold it
    sol = solve_nonlinear(prob, rtol=1e-12)
    lam = float(np.roots([E / 2, 0.0, -E / 2, p])[np.argmin(np.abs(np.roots(
        [E / 2, 0.0, -E / 2, p]) - 1.0))].real)  # the root near 1 (λ ≈ 0.87)
    z = np.arange(L + 1) * grid.spacing[2]
    exact = -p / k + (lam - 1.0) * z
    uz, spread = _nodal_z(sol)
    assert np.max(np.abs(uz - exact)) <= 1e-8 * np.max(np.abs(exact))
    assert spread <= 1e-8 * np.max(np.abs(exact))
    assert abs(lam - 1.0 + p / E) > 0.01  # far from the linear stretch: the check has teeth
    assert np.isclose(sol.support_force_total[2], p * 36e-6, rtol=1e-8)


def test_inertial_operator_keeps_the_normal_springs(rng):
    """Newmark's effective operator ``A + c M`` carries the normal spring blocks of ``A``."""
    from voxlung.mechanics.dynamics import _effective

    grid, mask, base = _column(4)
    prob = MechanicsProblem(grid, mask, 800.0, nu=0.3, support_stiffness=40.0,
                            support_faces=base, support_mode="normal",
                            fixed_nodes=an.rollers("-x", "-y"))
    op = prob.discretise().operator
    assert op.spring_blocks is not None and op.springs is None
    m3 = rng.uniform(1.0, 2.0, op.shape)
    x = rng.normal(size=op.shape) * op.free
    eff = _effective(op, m3, 0.7)
    ref = op.apply(x) + 0.7 * m3 * x * op.free
    assert np.abs(eff.apply(x) - ref).max() <= 1e-12 * np.abs(ref).max()
