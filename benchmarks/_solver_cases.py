"""Inputs and cases of the solver benchmark (importable by its memory children).

*Input builders* return the loaded inputs of a case: a dict of
:class:`~voxlung.mechanics.problem.MechanicsProblem` keyword arguments (arrays
in public units). Large real-data inputs (POPI, phantom) are built once by the
benchmark and saved to ``.npz`` in its temporary folder (:func:`save_inputs`),
so that a memory child only loads them (:func:`npz_inputs`).

*Case runners* ``run(inputs, **options) -> dict`` do the timed work — from the
loaded inputs to a solution, through the public API only (:mod:`._mech`) — and
return ``{"phases": {...}, "convergence": {...}, "dofs": ...}``; the same function
is timed in the benchmark process and memory-measured in a child.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks import _mech
from benchmarks._runner import mark

#: Element of each ``integration`` setting, for the labels of every column.
ELEMENT = {"sri": "hex8, selective reduced integration (voxlung default 'sri')",
           "full": "hex8, full 2x2x2 Gauss integration (voxlung 'full')"}
PAROSOL_ELEMENT = "hex8, full 2x2x2 Gauss integration (ParOSol; = voxlung 'full')"

#: Supine gravity in LPS (+y is posterior), m/s².
SUPINE_GRAVITY = (0.0, 9.80665, 0.0)


# --------------------------------------------------------------------------- inputs
def problem_inputs(problem) -> dict:
    """The constructor arguments of a factory-made problem (the fields of its frozen
    declaration that are set)."""
    import dataclasses

    return {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)
            if f.init and getattr(problem, f.name) is not None}


def cube_inputs(n: int, *, integration: str = "sri", seed: int = 0,
                parosol: bool = False) -> dict:
    """``random_modulus_cube(n)`` (log-uniform E, axial test) as inputs.

    ``parosol=True``: E rounded as ParOSol stores it (float32 GPa) and the Dirichlet
    data of ParOSol's axial test (:func:`benchmarks._parosol.axial_prescribed`), so
    both tools solve the same discrete problem.
    """
    from voxlung.cases.lungs import random_modulus_cube

    inp = problem_inputs(random_modulus_cube(int(n), seed=seed))
    inp["integration"] = integration
    if parosol:
        from benchmarks._parosol import as_parosol_sees, axial_prescribed

        inp["E"] = as_parosol_sees(inp["E"])
        # ParOSol's Dirichlet data replace the cube's own axial test: the same nodes, but
        # the top displacement rounded to float32 (the problem declaration refuses two
        # conditions that disagree on a node)
        inp.pop("fixed_nodes", None)
        inp["prescribed"] = axial_prescribed(inp["E"], inp["grid"].spacing)
    return inp


def two_blocks_inputs(n: int = 8, *, E: float = 1000.0, nu: float = 0.3,
                      pressure: float = -100.0) -> dict:
    """Two ``n³`` blocks joined by one voxel; only the first is anchored (at its base).

    The second block hangs on a one-voxel bridge: coarse voxels that bridge the gap
    tie the blocks together, so this is the smallest test of topology-aware coarsening.
    """
    from voxlung.mechanics.analytic import box_grid

    g = 2
    shape = (n + 2, n + 2, 2 * n + g + 2)
    mask = np.zeros(shape, bool)
    mask[1:n + 1, 1:n + 1, 1:n + 1] = True
    mask[1:n + 1, 1:n + 1, n + 1 + g:2 * n + 1 + g] = True
    c = 1 + n // 2
    mask[c, c, n + 1:n + 1 + g] = True  # the bridge
    anchors = np.zeros(shape, bool)
    anchors[1, 1:n + 1, 1:n + 1] = True
    return {"grid": box_grid(shape, (1.0, 1.0, 1.0)), "mask": mask,
            "E": np.where(mask, E, 0.0), "nu": nu, "anchors": anchors,
            "pleural_pressure": pressure}


def lung_pair_inputs(scale: int = 1, *, nu: float = 0.35, pressure: float = -100.0,
                     seed: int = 0) -> dict:
    """Two ellipsoidal 'lungs' in a small box, anchored at their top slices, heterogeneous E
    (:func:`voxlung.cases.lungs.lung_pair_problem`, as inputs).

    A cheap stand-in of the lung cases for the quick mode (two components, curved
    boundary, pressure on the outside). ``scale`` multiplies the size (base 16 × 20 × 28).
    """
    from voxlung.cases.lungs import lung_pair_problem

    p = lung_pair_problem((16 * scale, 20 * scale, 28 * scale), anchor_slices=scale + 1,
                          seed=seed, nu=nu, pleural_pressure=pressure)
    return {"grid": p.grid, "mask": np.array(p.mask), "E": np.array(p.E), "nu": nu,
            "anchors": np.array(p.anchors), "pleural_pressure": pressure}


def hu_modulus(hu: np.ndarray, mask: np.ndarray, *, E_ref: float = 1000.0,
               hu_ref: float = -850.0, exponent: float = 2.0, E_min: float = 200.0,
               E_max: float = 80e3) -> np.ndarray:
    """Young's modulus from CT numbers (Pa): a power law of the tissue fraction.

    Tissue fraction ``f = (HU + 1000) / 1000`` (air 0, water/tissue 1);
    ``E = E_ref (f / f_ref)^exponent`` with ``f_ref`` at ``hu_ref`` (parenchyma),
    clipped to ``[E_min, E_max]`` — the cellular-solid scaling ``E ∝ ρ²``. At the
    defaults: −918 HU → 0.3 kPa, −850 HU → 1 kPa, −634 HU → 6 kPa, vessels → 44 kPa.
    A benchmark modulus (realistic contrast and spatial correlation), not a
    calibrated material law.
    """
    f = np.clip((np.asarray(hu, np.float64) + 1000.0) / 1000.0, 1e-3, 1.0)
    f_ref = (hu_ref + 1000.0) / 1000.0
    E = np.clip(E_ref * (f / f_ref) ** exponent, E_min, E_max)
    return np.where(mask, E, 0.0)


def popi_inputs(path, *, E: str = "hu", nu: float = 0.35, pleural_pressure: float = -100.0,
                homogeneous_E: float = 1000.0) -> tuple[dict, np.ndarray]:
    """POPI lungs (segmented as ``ct_lung_problem`` does), apex + hilum anchored, pressure.

    ``E``: ``"hu"`` (:func:`hu_modulus`) or ``"homogeneous"`` (``homogeneous_E`` Pa).
    Returns ``(inputs, hu)``.
    """
    from voxlung.io import read_image
    from voxlung.segment import segment_lungs

    hu, grid = read_image(path)
    seg = segment_lungs(hu, grid)
    mask = seg.masks["lungs"]
    anchors = (seg.masks["apex"] | seg.masks["hilum"]) & mask
    Ev = hu_modulus(hu, mask) if E == "hu" else np.where(mask, homogeneous_E, 0.0)
    return ({"grid": grid, "mask": mask, "E": Ev, "nu": nu, "anchors": anchors,
             "pleural_pressure": pleural_pressure}, hu)


def tissue_density(hu: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """kg/m³ from HU (``1000 + HU``, clipped to [1, 1100]) inside the mask."""
    return np.where(mask, np.clip(1000.0 + np.asarray(hu, np.float64), 1.0, 1100.0), 0.0)


def axial_slab_inputs(mask: np.ndarray, E: np.ndarray, *, h: float, nu: float) -> tuple[dict,
                                                                                        dict]:
    """ParOSol's axial test on the voxels of a (lung) mask, where it can be posed.

    ParOSol clamps the voxels of the bottom layer and prescribes the top layer of
    its image, on cubic voxels only. On a lung mask: keep the z-slab that every
    large component spans (so each lung is compressed end to end), drop pieces of
    that slab that touch neither end layer (they would float), crop to the kept
    voxels, take isotropic voxels of ``h`` mm for both tools, E as ParOSol stores
    it (float32 GPa), and the Dirichlet data of ParOSol's test for voxlung with
    full integration (ParOSol's element).

    Returns ``(inputs, description)``.
    """
    from scipy import ndimage

    from benchmarks._parosol import as_parosol_sees, axial_prescribed
    from voxlung.mechanics.analytic import box_grid

    lab, n = ndimage.label(mask)
    sizes = ndimage.sum(mask, lab, range(1, n + 1))
    big = [i + 1 for i, s in enumerate(sizes) if s >= 0.01 * mask.sum()]
    zr = [np.nonzero(np.any(lab == i, axis=(1, 2)))[0] for i in big]
    zlo, zhi = max(z.min() for z in zr), min(z.max() for z in zr)
    slab = mask[zlo:zhi + 1]
    lab2, n2 = ndimage.label(slab)
    ends = set(np.unique(lab2[0])) | set(np.unique(lab2[-1]))
    ends.discard(0)
    kept = np.isin(lab2, sorted(ends))
    idx = np.argwhere(kept)
    lo, hi = idx.min(0), idx.max(0) + 1
    vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    kept = kept[vs]
    Es = as_parosol_sees(np.where(kept, E[zlo:zhi + 1][vs], 0.0))
    inputs = {"grid": box_grid(kept.shape, (h, h, h)), "mask": kept, "E": Es, "nu": nu,
              "prescribed": axial_prescribed(Es, (h, h, h)), "integration": "full"}
    desc = {"z_slab_voxels": [int(zlo), int(zhi) + 1], "components_spanning": len(big),
            "voxels_kept": int(kept.sum()), "voxels_of_mask": int(mask.sum()),
            "pieces_dropped_floating": int(n2 - len(ends)),
            "voxels_dropped_floating": int(slab.sum() - kept.sum()),
            "voxels_outside_slab": int(mask.sum() - slab.sum()),
            "shape_zyx": list(kept.shape), "isotropic_voxel_mm": h,
            "bcs": "ParOSol axial test: nodes of bottom-layer voxels clamped, top-layer voxel "
                   "nodes u_x = u_y = 0, u_z = -1 % of the height; lateral faces free"}
    return inputs, desc


def save_inputs(inputs: dict, path: Path) -> Path:
    """Save inputs (arrays, scalars, the grid, prescribed pairs) to ``.npz``."""
    arrays = {}
    for k, v in inputs.items():
        if k == "grid":
            g = v.as_dict()
            arrays["grid__shape"] = np.asarray(g["shape_zyx"])
            arrays["grid__spacing"] = np.asarray(g["spacing_xyz_mm"])
            arrays["grid__origin"] = np.asarray(g["origin_xyz_mm"])
            arrays["grid__direction"] = np.asarray(g["direction"])
        elif k == "prescribed":
            arrays["prescribed__fixed"], arrays["prescribed__values"] = v
        elif isinstance(v, str):
            arrays["str__" + k] = np.asarray(v)
        else:
            arrays[k] = np.asarray(v)
    path = Path(path)
    np.savez(path, **arrays)
    return path


def npz_inputs(path: str) -> dict:
    """Inverse of :func:`save_inputs`. The arrays come back read-only, as loaded inputs are
    (a :class:`~voxlung.mechanics.problem.MechanicsProblem` then keeps them instead of
    copying: on the full-resolution POPI case E alone is 296 MB)."""
    from voxlung.grid import VoxelGrid

    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    for v in d.values():
        v.setflags(write=False)
    out = {"grid": VoxelGrid.from_dict({
        "shape_zyx": d.pop("grid__shape").tolist(), "spacing_xyz_mm": d.pop("grid__spacing"),
        "origin_xyz_mm": d.pop("grid__origin"), "direction": d.pop("grid__direction")})}
    if "prescribed__fixed" in d:
        out["prescribed"] = (d.pop("prescribed__fixed"), d.pop("prescribed__values"))
    for k, v in d.items():
        if k.startswith("str__"):
            out[k[5:]] = str(v)
        else:
            out[k] = v if v.ndim else v.item()
    return out


# --------------------------------------------------------------------------- cases
def _conv(info) -> dict:
    return {"iterations": int(info.iterations), "converged": bool(info.converged),
            "final_residual": float(info.residuals[-1]) if info.residuals else None,
            "rtol": float(info.rtol)}


def gmg_case(inputs: dict, *, mg_options: dict | None = None, rtol: float = 1e-8,
             maxiter: int = 500, keep_solution: bool = False, storage: str | None = None) -> dict:
    """Declare, discretise, build GMG, solve: loaded inputs → solution (timed as a whole).

    ``storage`` of the discretised system: ``"compact"`` — over the active nodes only
    (the box arrays are made and dropped before the preconditioner is built, so CG, the
    V-cycle and every vector live over active voxels and nodes only; the compression counts
    as discretisation); ``"box"``; default (None): ``"compact"`` when ``mg_options`` ask
    for a compact V-cycle, else what :meth:`MechanicsProblem.solve
    <voxlung.mechanics.problem.MechanicsProblem.solve>` discretises in
    (:meth:`~voxlung.mechanics.problem.MechanicsProblem.auto_storage`: compact on lung-like
    masks, box on full blocks) — the default path."""
    t0 = time.perf_counter()
    problem = _mech.make_problem(inputs)
    if storage is None:
        storage = ("compact" if (mg_options or {}).get("storage") == "compact"
                   else _mech.default_storage(problem, mg_options))
    op, b, uD = _mech.discretise(problem, storage=storage)
    t1 = time.perf_counter()
    mark("discretised")
    mg = _mech.build_gmg(op, mg_options)
    t2 = time.perf_counter()
    mark("preconditioner built")
    x, info = _mech.solve(op, b, preconditioner=mg, rtol=rtol, maxiter=maxiter)
    t3 = time.perf_counter()
    mark("solved")
    out = {"phases": {"discretise_s": t1 - t0, "setup_s": t2 - t1, "solve_s": t3 - t2},
           "convergence": _conv(info), "dofs": op.n_free,
           "active_voxels": op.n_active_voxels, "levels": len(info.levels),
           "system_storage": op.storage}
    if keep_solution:
        if op.storage == "compact":
            x = op.expand(x)
            uD = None if uD is None else op.expand(uD)
        out["solution"] = _mech.nodal_mm(problem, x, uD)
    return out


def amg_case(inputs: dict, *, rtol: float = 1e-8, maxiter: int = 500) -> dict:
    """Declare, discretise, assemble, pyamg setup, PCG (phases timed apart)."""
    t0 = time.perf_counter()
    problem = _mech.make_problem(inputs)
    op, b, _ = _mech.discretise(problem)
    t1 = time.perf_counter()
    mark("discretised")
    A, nodes, ml, t_asm, t_setup = _mech.build_amg(op)
    t2 = time.perf_counter()
    mark("assembled + AMG set up")
    _, info = _mech.amg_solve(A, nodes, ml, b, rtol=rtol, maxiter=maxiter)
    t3 = time.perf_counter()
    mark("solved")
    return {"phases": {"discretise_s": t1 - t0, "assembly_s": t_asm, "setup_s": t_setup,
                       "solve_s": t3 - t2},
            "convergence": _conv(info), "dofs": op.n_free, "levels": len(ml.levels)}


def parosol_case(inputs: dict, *, rtol: float = 1e-8, ranks: int = 2,
                 keep_solution: bool = False, poll_memory: bool = False) -> dict:
    """ParOSol's axial test on ``inputs["E"]`` (wall time = measured by the caller)."""
    from benchmarks._parosol import run_parosol

    h = float(np.asarray(inputs["grid"].spacing)[0])
    res = run_parosol(np.asarray(inputs["E"]), (h, h, h), nu=float(inputs["nu"]), tol=rtol,
                      ranks=ranks, poll_memory=poll_memory)
    from voxlung.mechanics.operator import active_nodes

    fixed = np.asarray(inputs["prescribed"][0])
    active = active_nodes(np.asarray(inputs["E"]))
    dofs = int((active[..., None] & ~fixed).sum())
    out = {"phases": {"parosol_wall_s": res["wall_s"], "parosol_solving_s": res["solve_s"],
                      "parosol_constant_s": res["setup_s"],
                      "parosol_overall_s": res["overall_s"]},
           "convergence": {"iterations": res["iterations"], "converged": res["converged"],
                           "final_residual": res["residual"], "rtol": rtol},
           "dofs": dofs, "ranks": ranks}
    if poll_memory:
        out["memory"] = res.get("memory")
    if keep_solution:
        out["solution"] = res["displacement"]
    return out


def sequence_case(inputs: dict, *, E2, gravity_inputs: dict, mg_options: dict | None = None,
                  rtol: float = 1e-8, maxiter: int = 500) -> dict:
    """Repeated solves: cold, adjoint, a second load pattern, then a solve after E changes.

    1. *cold*: declare, discretise, build GMG, solve (pressure).
    2. *adjoint*: same operator, right-hand side ``g = u`` (the gradient of ½‖u‖²),
       reusing the forward preconditioner; no warm start.
    3. *second load pattern*: gravity (density × g) as a second right-hand side on
       the same operator and preconditioner (its discretisation is timed too).
    4. *E changed*: a new declaration with ``E2``, CG warm-started from the cold solution,
       two ways on the same new system: ``second_lazy`` keeps the preconditioner
       (``LinearSolver.update(refresh="lazy")``: refreshed only if CG needs more than
       ``max(2 n₀, n₀ + 10)`` iterations with it, ``n₀`` the second pattern's count), then
       ``second`` updates the GMG (``GeometricMultigrid.update``) or rebuilds it. Both
       totals count the new system's discretisation.
    """
    t0 = time.perf_counter()
    p1 = _mech.make_problem(inputs)
    op, b, _ = _mech.discretise(p1)
    t1 = time.perf_counter()
    mg = _mech.build_gmg(op, mg_options)
    t2 = time.perf_counter()
    x1, i1 = _mech.solve(op, b, preconditioner=mg, rtol=rtol, maxiter=maxiter)
    t3 = time.perf_counter()
    g = x1 * op.free
    _, ia = _mech.solve(op, g, preconditioner=mg, rtol=rtol, maxiter=maxiter)
    t4 = time.perf_counter()
    pg = _mech.make_problem({**inputs, **gravity_inputs})
    _, bg, _ = _mech.discretise(pg)
    if bg.shape != b.shape:
        raise RuntimeError("the gravity pattern was discretised on another lattice")
    t5 = time.perf_counter()
    _, ig = _mech.solve(op, bg, preconditioner=mg, rtol=rtol, maxiter=maxiter)
    t6 = time.perf_counter()
    p2 = _mech.make_problem({**inputs, "E": E2})
    op2, b2, _ = _mech.discretise(p2)
    t7 = time.perf_counter()
    _, il, lazy = _mech.solve_lazy(mg, op, op2, b2, fresh_iterations=ig.iterations,
                                   rtol=rtol, maxiter=maxiter, x0=x1)
    t7b = time.perf_counter()
    mg2, how = _mech.update_gmg(mg, op2, mg_options)
    t8 = time.perf_counter()
    _, i2 = _mech.solve(op2, b2, preconditioner=mg2, rtol=rtol, maxiter=maxiter, x0=x1)
    t9 = time.perf_counter()
    return {"phases": {"cold_s": t3 - t0, "cold_discretise_s": t1 - t0,
                       "cold_setup_s": t2 - t1, "cold_solve_s": t3 - t2,
                       "adjoint_s": t4 - t3, "pattern2_s": t6 - t4,
                       "pattern2_discretise_s": t5 - t4, "pattern2_solve_s": t6 - t5,
                       "second_s": (t7 - t6) + (t9 - t8 + t8 - t7b),
                       "second_discretise_s": t7 - t6,
                       "second_update_s": t8 - t7b, "second_solve_s": t9 - t8,
                       "second_lazy_s": t7b - t6, "second_lazy_solve_s": t7b - t7},
            "convergence": _conv(i1),
            "sub_convergence": {"cold": _conv(i1), "adjoint": _conv(ia),
                                "pattern2": _conv(ig), "second": _conv(i2),
                                "second_lazy": _conv(il)},
            "second_lazy": lazy,
            "preconditioner_refresh": how, "dofs": op.n_free}


def inverse_loop_case(inputs: dict, *, E_true, block: int = 8, maxiter: int = 3,
                      rtol: float = 1e-8, cold_repeat: int = 3) -> dict:
    """The inverse's inner loop: the forward and adjoint solves of L-BFGS evaluations, each
    against a cold solve of the same problem.

    The data are the voxel displacements of ``E_true`` (e.g. the start E changed ±30 % per
    voxel); :func:`~voxlung.inverse.estimate_modulus` runs its ``"blocks"`` stage (``block``
    voxels per edge) from the inputs' E for ``maxiter`` L-BFGS iterations on the default GMG.
    Each evaluation's E differs from the last by the optimiser's step; its forward solve is
    warm-started from the last forward solution and its adjoint from the last adjoint, on one
    preconditioner refreshed only when a solve needs twice the iterations of the last
    refresh (:meth:`~voxlung.inverse.ModulusObjective.solve_costs`). ``cold_s`` is one
    declare + discretise + build + solve of the inputs (``MechanicsProblem.solve``, the
    default path of :func:`gmg_case`: default options and storage), the median of
    ``cold_repeat`` runs."""
    from voxlung.inverse import estimate_modulus

    truth = _mech.make_problem({**inputs, "E": E_true}).solve(method="gmg", rtol=rtol)
    colds = []
    for _ in range(cold_repeat):
        t0 = time.perf_counter()
        cold = _mech.make_problem(inputs).solve(method="gmg", rtol=rtol)
        colds.append(time.perf_counter() - t0)
    est = estimate_modulus(_mech.make_problem(inputs), truth.displacement,
                           stages=("blocks",), block=block, maxiter=maxiter, rtol=rtol,
                           blas_threads=None)
    costs = est.solver["solve_costs"]
    cold_s = float(np.median(colds))
    fwd = costs.get("forward", {}).get("median_s", float("nan"))
    adj = costs.get("adjoint", {}).get("median_s", float("nan"))
    return {"phases": {"cold_s": cold_s, "forward_s": fwd, "adjoint_s": adj},
            "cold_runs_s": colds, "convergence": _conv(cold.info),
            "solve_costs": costs, "evaluations": int(est.n_forward),
            "refreshes": int(est.solver["preconditioner_refreshes"]),
            "forward_over_cold": fwd / cold_s, "adjoint_over_cold": adj / cold_s}
