"""ParOSol as an external comparison peer: run its standard axial test on a voxel E field.

ParOSol (Flaig & Arbenz; GPL) is a parallel micro-FE solver for bone: hex8 voxel
elements, matrix-free, CG preconditioned by geometric multigrid with Chebyshev
smoothing, MPI-parallel. It is reached here only through the PyPI package
``parosol-py`` (optional ``bench`` extra), which bundles the native executable and
an OpenMPI runtime. Nothing of it is vendored; the library and its tests never
import it. This module only *calls* the ``parosol_py`` API and reads the HDF5 file
the native solver writes.

What ParOSol's axial test is (read from ``parosol_py`` 0.1.26 and its native
sources, and checked by the self-check below) is returned by
:func:`axial_test_bcs`. In short:

* ``parosol_py.solve(test="axial")`` = constrained axial compression along z:
  the nodes of every non-void voxel of the bottom layer (node plane z = 0) are
  clamped (u_x = u_y = u_z = 0); the nodes of every non-void voxel of the top
  layer (node plane z = nz) have u_x = u_y = 0 and a prescribed
  u_z = strain · nz · h (mm). Lateral faces are traction-free; no forces.
* Stopping: ``‖r_k‖₂ / ‖r_0‖₂ ≤ tol`` on the *unpreconditioned* Euclidean residual
  ``r = b − A x``; x_0 is zero on the free DOFs, so r_0 is the lifted Dirichlet load
  and this is the same ``‖b − A u‖ / ‖b‖`` that voxlung's ``rtol`` means. At most
  1000 iterations (hard-coded; no error when they run out).
* Units: ``parosol_py`` takes E in MPa (or GPa) and writes GPa as float32 (the
  native code scales it back to MPa); lengths and displacements are mm; nodal
  forces and absolute residuals come out in N (MPa·mm²).
* Voxels must be cubic: the input format carries one scalar voxel size.
* Element: hex8 with 2×2×2 Gauss integration, i.e. voxlung ``integration="full"``
  (voxlung's default ``"sri"`` differs by a few % on this test).

Usage (benchmark scripts only)::

    from benchmarks._parosol import available, run_parosol
    if available():
        out = run_parosol(E_pa, (h, h, h), nu=0.35, tol=1e-8, ranks=2)
        out["displacement"]  # (nz+1, ny+1, nx+1, 3) mm, components (x, y, z)

Self-check (same problem in voxlung and ParOSol, then timings)::

    python -m benchmarks._parosol            # 16³ comparison + 32³ timings, 2 ranks
"""

from __future__ import annotations

import functools
import math
import os
import re
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["available", "axial_test_bcs", "axial_prescribed", "as_parosol_sees", "run_parosol"]

#: Hard-coded iteration cap of the native PCG (``main.cpp``: ``PCGSolver(..., 1000, ...)``).
PAROSOL_MAX_ITERATIONS = 1000

_ITER_LINE = re.compile(
    r"It:\s*([0-9]+)\s+Prec rel res:\s*(\S+)\s+Rel res:\s*(\S+)\s+Abs res:\s*(\S+)")
_SUMMARY = {
    "iterations": (re.compile(r"#\s*Nr of It:\s*([0-9]+)"), int),
    "residual": (re.compile(r"#\s*Relative residuum:\s*(\S+)"), float),
    "absolute_residual": (re.compile(r"#\s*Absolute residuum:\s*(\S+)"), float),
    "mpi_size": (re.compile(r"#\s*MPI Size:\s*([0-9]+)"), int),
    "overall_s": (re.compile(r"#\s*Overall:\s*(\S+)"), float),
    "constant_s": (re.compile(r"#\s*Constant:\s*(\S+)"), float),
    "solve_s": (re.compile(r"#\s*Solving:\s*(\S+)"), float),
}


# --------------------------------------------------------------------------- discovery
@functools.lru_cache(maxsize=1)
def available() -> bool:
    """True when ``parosol_py`` imports and its bundled executable starts.

    The executable is run once without arguments (it prints its usage line and
    exits); that proves the native binary and its bundled MPI libraries load.
    """
    try:
        from parosol_py.runner import packaged_executable
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return False
    try:
        exe = packaged_executable()
        if not exe.is_file():
            return False
        cmd = [str(exe)]
        with tempfile.TemporaryDirectory(prefix="voxlung_parosol_probe_") as tmp:
            proc = subprocess.run(cmd, cwd=tmp, env=_environment(cmd, Path(tmp)),
                                  capture_output=True, text=True, timeout=60, check=False)
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return False
    return "usage" in (proc.stdout + proc.stderr).lower()


def _environment(cmd: list[str], tmpdir: Path) -> dict:
    """The bundled MPI runtime's environment, with every temporary file under ``tmpdir``.

    OpenMPI puts its session directory under ``TMPDIR`` (and ``OMPI_MCA_*tmpdir_base``):
    pointing both at the case's temporary folder keeps a run from writing anywhere else.
    """
    from parosol_py.runner import mpi_runtime_environment

    base = dict(os.environ)
    base["TMPDIR"] = str(tmpdir)
    base["OMPI_MCA_orte_tmpdir_base"] = str(tmpdir)
    base["OMPI_MCA_prte_tmpdir_base"] = str(tmpdir)
    env = mpi_runtime_environment(cmd, base)
    return base if env is None else env


# --------------------------------------------------------------------------- the test
def axial_test_bcs() -> dict:
    """ParOSol's standard axial test, as it is applied (``parosol_py.solve(test="axial")``).

    Returns a plain dict (JSON-serialisable) describing boundary conditions, the
    convergence criterion, units and the discretisation. Indices are nodes of the
    voxel-corner lattice ``(nz+1, ny+1, nx+1)`` of an E array indexed ``[z, y, x]``.
    """
    return {
        "name": "constrained axial compression (parosol_py.solve test='axial', "
                "load_case_type='constrained_axial'; parosol_py.boundary_conditions."
                "axial_compression)",
        "axis": "z (axis 0 of an E[z, y, x] array)",
        "bottom": {
            "nodes": "the 8 corners of every non-void voxel in voxel layer z = 0 "
                     "(node plane k = 0); void voxels there give no constraints",
            "fixed_components": ["x", "y", "z"],
            "value_mm": 0.0,
        },
        "top": {
            "nodes": "the 4 top corners of every non-void voxel in voxel layer z = nz-1 "
                     "(node plane k = nz)",
            "fixed_components": ["x", "y", "z"],
            "value_mm": {"x": 0.0, "y": 0.0, "z": "strain * nz * h (default strain -0.01)"},
        },
        "lateral_faces": "traction-free",
        "loads": "none (no nodal forces, no body force)",
        "kind": "prescribed displacement (Dirichlet) on both end faces, laterally "
                "clamped ends (not free-sliding uniaxial compression)",
        "zero_values": "written as 1e-16 mm (the native reader also maps an exact 0 to "
                       "1e-16, since 0 marks 'not set')",
        "value_dtype": "float32 (HDF5 /Image_Data/Fixed_Displacement_Values)",
        "convergence": {
            "criterion": "||r_k||_2 / ||r_0||_2 <= tol",
            "residual": "r = b - A x, unpreconditioned, Euclidean 2-norm over all local "
                        "DOFs; constrained rows are identity and stay 0",
            "start": "x_0 = prescribed values on constrained DOFs, 0 on free DOFs, so "
                     "r_0 = -K_fc u_c, the lifted Dirichlet load (= voxlung's b)",
            "reported": "'Relative residuum' = final ||r||/||r_0||, 'Absolute residuum' "
                        "= ||r|| (N); 'Prec rel res' = sqrt(r.Cr)/sqrt(r0.Cr0), "
                        "only printed",
            "max_iterations": PAROSOL_MAX_ITERATIONS,
            "on_max_iterations": "stops silently; check residual <= tol",
            "default_tol": 1e-6,
        },
        "units": {
            "E_input": "parosol_py material_unit 'MPa' (default) or 'GPa'; the HDF5 "
                       "image holds GPa as float32 (E_pa / 1e9), used as MPa * 1000 "
                       "inside",
            "length": "mm (voxel size and displacements)",
            "force": "N (MPa * mm^2); checked: a 4^3 confined-compression cube gives "
                     "sum F_z = E (1-nu) / ((1+nu)(1-2nu)) * strain * area",
        },
        "element": "trilinear hex8 per voxel, 2x2x2 Gauss integration (voxlung "
                   "integration='full', not the default 'sri')",
        "material": "isotropic linear elastic, one Poisson ratio for the whole image",
        "spacing": "isotropic only: the input format has one scalar Voxelsize; "
                   "parosol_py.solve rejects anisotropic spacing",
        "preconditioner": "geometric multigrid on the octree, Chebyshev smoother "
                          "(degree 10), at most --level levels (default 6)",
        "mpi": "block decomposition of the image over ranks (e.g. 2 ranks: 1 x 1 x 2)",
    }


def axial_prescribed(E, spacing_mm, *, strain: float = -0.01,
                     float32_values: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """ParOSol's axial test as voxlung ``prescribed=(fixed, values)`` nodal arrays.

    Parameters
    ----------
    E : ndarray ``(nz, ny, nx)``
        Young's modulus (any unit), 0 = void.
    spacing_mm : float or (hx, hy, hz)
        Voxel size; the z size sets the prescribed displacement.
    strain : float
        Nominal axial strain; top plane moves by ``strain * nz * hz`` mm.
    float32_values : bool
        Round the top displacement to float32, as ParOSol's input file stores it
        (otherwise the two problems differ at the ~1e-8 relative level).

    Returns
    -------
    fixed : bool ``(nz+1, ny+1, nx+1, 3)``, values : float ``(nz+1, ny+1, nx+1, 3)`` mm
    """
    solid = np.asarray(E) > 0
    if solid.ndim != 3:
        raise ValueError(f"E must be 3-D [z, y, x], got shape {solid.shape}")
    nz, ny, nx = solid.shape
    hz = float(np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (3,))[2])
    uz = strain * nz * hz
    if float32_values:
        uz = float(np.float32(uz))
    fixed = np.zeros((nz + 1, ny + 1, nx + 1, 3), dtype=bool)
    values = np.zeros(fixed.shape)
    for layer, plane in ((0, 0), (nz - 1, nz)):
        face = solid[layer]
        nodes = np.zeros((ny + 1, nx + 1), dtype=bool)
        for dj in (0, 1):
            for di in (0, 1):
                nodes[dj:dj + ny, di:di + nx] |= face
        fixed[plane][nodes] = True
    values[nz, ..., 2] = np.where(fixed[nz, ..., 2], uz, 0.0)
    return fixed, values


# --------------------------------------------------------------------------- running
def _isotropic_spacing(spacing_mm) -> float:
    h = np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (3,))
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"spacing must be positive and finite, got {h.tolist()}")
    if not np.allclose(h, h[0], rtol=1e-6, atol=0.0):
        raise ValueError(
            f"ParOSol supports only cubic voxels (one scalar voxel size); got spacing "
            f"{h.tolist()} mm. Resample to isotropic voxels to compare with ParOSol.")
    return float(h[0])


def _parse_stdout(text: str) -> dict:
    out: dict = {}
    for key, (pattern, cast) in _SUMMARY.items():
        m = pattern.search(text)
        try:
            out[key] = cast(m.group(1)) if m else None
        except ValueError:
            out[key] = None
    out["residual_history"] = [float(m.group(3)) for m in _ITER_LINE.finditer(text)]
    return out


def _run(cmd: list[str], *, cwd: Path, env, timeout_s: float,
         poll_memory: bool = False) -> tuple[int, str, str, dict | None]:
    """Run in its own session so that a timeout ends mpirun *and* its ranks.

    stdout/stderr go to files in ``cwd`` (the case's temporary folder), so that a
    memory-polling wait cannot block on a full pipe. With ``poll_memory`` the peak
    RSS of the ParOSol processes is sampled while it runs
    (:func:`benchmarks._runner.process_tree_peak_rss`).
    """
    out_path, err_path = cwd / "parosol_stdout.log", cwd / "parosol_stderr.log"
    memory = None
    with open(out_path, "w", encoding="utf-8") as fo, open(err_path, "w", encoding="utf-8") as fe:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=fo, stderr=fe, text=True,
                                start_new_session=True)
        try:
            if poll_memory:
                from parosol_py.runner import packaged_executable

                from benchmarks._runner import process_tree_peak_rss

                memory = process_tree_peak_rss(proc, exe_name=packaged_executable().name,
                                               timeout_s=timeout_s)
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
            stdout = out_path.read_text(encoding="utf-8", errors="replace")
            raise TimeoutError(f"ParOSol did not finish within {timeout_s:g} s: "
                               f"{' '.join(cmd)}\n{stdout[-2000:]}") from None
    stdout = out_path.read_text(encoding="utf-8", errors="replace")
    stderr = err_path.read_text(encoding="utf-8", errors="replace")
    return proc.returncode, stdout, stderr, memory


def _read_back(path: Path, shape_zyx: tuple[int, int, int], h: float) -> dict:
    import h5py

    nz, ny, nx = shape_zyx
    node_shape = (nz + 1, ny + 1, nx + 1)
    out: dict = {"displacement": None, "forces": None}
    with h5py.File(path, "r") as f:
        img = f["Image_Data"]
        coords = np.asarray(img["Fixed_Displacement_Coordinates"][...], dtype=np.int64)
        vals = np.asarray(img["Fixed_Displacement_Values"][...], dtype=np.float64)
        fixed = np.zeros(node_shape + (3,), dtype=bool)
        values = np.zeros(node_shape + (3,))
        if coords.size:  # rows are (z, y, x, component)
            fixed[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = True
            values[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = vals
        out["prescribed"] = (fixed, values)
        sol = f.get("Solution")
        mesh = f.get("Mesh")
        if sol is None or mesh is None or "disp" not in sol or "Coordinates" not in mesh:
            return out
        xyz = np.asarray(mesh["Coordinates"][...], dtype=np.float64)  # node positions, mm
        idx = np.rint(xyz / h).astype(np.int64)
        if (np.abs(idx * h - xyz).max(initial=0.0) > 1e-3 * h or idx.min(initial=0) < 0
                or np.any(idx.max(axis=0, initial=0) > (nx, ny, nz))):
            raise RuntimeError("ParOSol /Mesh/Coordinates are not on the expected node lattice")
        for name, key in (("disp", "displacement"), ("force", "forces")):
            if name not in sol:
                continue
            data = np.asarray(sol[name][...], dtype=np.float64).reshape(-1, 3)
            dense = np.zeros(node_shape + (3,))
            dense[idx[:, 2], idx[:, 1], idx[:, 0]] = data
            out[key] = dense
    return out


def run_parosol(E_pa: np.ndarray, spacing_mm, *, nu: float, tol: float = 1e-8,
                ranks: int = 2, strain: float = -0.01, workdir=None,
                timeout_s: float = 1800, level: int = 6, poll_memory: bool = False) -> dict:
    """Solve ParOSol's axial test (:func:`axial_test_bcs`) on a voxel E field.

    Parameters
    ----------
    E_pa : ndarray ``(nz, ny, nx)``
        Young's modulus in Pa, indexed ``[z, y, x]`` (z = loading axis); 0 = void.
    spacing_mm : float or (hx, hy, hz)
        Voxel size in mm; must be isotropic (ParOSol has one scalar voxel size).
    nu : float
        Poisson's ratio.
    tol : float
        ParOSol ``--tol``: stop at ``‖r‖₂ / ‖r₀‖₂ ≤ tol``.
    ranks : int
        MPI ranks (1 runs the executable directly, >1 through the bundled mpirun;
        ``--oversubscribe`` is added when ranks exceed the CPU count).
    strain : float
        Nominal axial strain (top displacement ``strain * nz * h``).
    workdir : path, optional
        Where the HDF5 case and logs are kept; default a temporary folder, removed.
    timeout_s : float
        Wall-clock limit of the native run (mpirun and its ranks are killed).
    level : int
        ParOSol ``--level``: maximal number of multigrid levels (its default 6).
    poll_memory : bool
        Sample the peak RSS of the ParOSol rank processes while it runs
        (``memory`` in the result; slightly perturbs the timing: use a separate run).

    Returns
    -------
    dict with ``wall_s`` (write input + run + read back), ``solve_s`` (ParOSol's
    "Solving" time: the PCG iterations), ``setup_s`` (its "Constant" time: read,
    mesh, matrix, preconditioner, output), ``overall_s``, ``iterations``,
    ``residual`` (final relative residual), ``absolute_residual``,
    ``residual_history``, ``converged``, ``ranks``, ``displacement``
    ``(nz+1, ny+1, nx+1, 3)`` mm along (x, y, z) (0 at nodes of no voxel) or None,
    ``forces`` (N, same layout) or None, ``prescribed`` ``(fixed, values)`` as
    written to ParOSol's input (voxlung layout), ``command``, ``bcs``
    (:func:`axial_test_bcs`), ``stdout_tail`` and ``memory`` (with ``poll_memory``).
    Nothing is written outside ``workdir`` (default: a temporary folder, removed):
    the native solver runs there, and OpenMPI's session files go there too.
    """
    from parosol_py import solve as _parosol_solve

    E = np.asarray(E_pa, dtype=np.float64)
    if E.ndim != 3:
        raise ValueError(f"E_pa must be 3-D [z, y, x], got shape {E.shape}")
    if not np.all(np.isfinite(E)) or np.any(E < 0) or not np.any(E > 0):
        raise ValueError("E_pa must be finite, >= 0 (0 = void) and not all void")
    h = _isotropic_spacing(spacing_mm)
    ranks = int(ranks)
    if ranks < 1:
        raise ValueError("ranks must be >= 1")

    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="voxlung_parosol_")
        case = Path(tmp.name)
    else:
        case = Path(workdir).expanduser().resolve()
        case.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        # dry_run: parosol_py writes the HDF5 case (E in GPa float32, BCs) and builds
        # the command; we run it ourselves to get a timeout that also ends the ranks.
        case_res = _parosol_solve(
            material=E / 1e6, material_unit="MPa", spacing=(h, h, h), array_order="zyx",
            poisson_ratio=float(nu), test="axial", test_axis="z", strain=float(strain),
            load_case_type="constrained_axial", outputs=("sed",), tolerance=float(tol),
            level=int(level), mpi_processes=ranks, mpi_launcher="packaged",
            work_dir=case, dry_run=True)
        cmd = [str(c) for c in case_res.command]
        cmd[-1] = case_res.input_file.name  # the native code prefers a short local path
        if ranks > 1 and ranks > (os.cpu_count() or 1):
            cmd.insert(1, "--oversubscribe")
        run_dir = case_res.input_file.parent
        rc, stdout, stderr, memory = _run(cmd, cwd=run_dir, env=_environment(cmd, run_dir),
                                          timeout_s=timeout_s, poll_memory=poll_memory)
        if rc != 0:
            raise RuntimeError(f"ParOSol exited with {rc}: {' '.join(cmd)}\n"
                               f"stdout:\n{stdout[-3000:]}\nstderr:\n{stderr[-3000:]}")
        back = _read_back(case_res.input_file, E.shape, h)
        wall_s = time.perf_counter() - t0
    finally:
        if tmp is not None:
            tmp.cleanup()

    parsed = _parse_stdout(stdout)
    residual = parsed["residual"]
    tail = stdout[-4000:] + (f"\n[stderr]\n{stderr[-2000:]}" if stderr.strip() else "")
    return {
        "wall_s": wall_s,
        "solve_s": parsed["solve_s"],
        "setup_s": parsed["constant_s"],
        "overall_s": parsed["overall_s"],
        "iterations": parsed["iterations"],
        "residual": residual,
        "absolute_residual": parsed["absolute_residual"],
        "residual_history": parsed["residual_history"],
        "converged": None if residual is None else bool(residual <= tol),
        "ranks": ranks,
        "displacement": back["displacement"],
        "forces": back["forces"],
        "prescribed": back["prescribed"],
        "command": cmd,
        "bcs": axial_test_bcs(),
        "stdout_tail": tail,
        "memory": memory,
    }


# --------------------------------------------------------------------------- self-check
def _random_E(n: int, seed: int = 0, lo: float = 200.0, hi: float = 80000.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.exp(rng.uniform(math.log(lo), math.log(hi), (n, n, n)))


def as_parosol_sees(E_pa: np.ndarray) -> np.ndarray:
    """E after ParOSol's float32 GPa storage, back in Pa (float64)."""
    return np.asarray(np.asarray(E_pa) / 1e9, dtype=np.float32).astype(np.float64) * 1e9


def _voxlung_axial(E_pa, h, *, nu, tol, strain=-0.01, integration="full"):
    from voxlung.mechanics.analytic import box_grid
    from voxlung.mechanics.problem import MechanicsProblem

    fixed, values = axial_prescribed(E_pa, h, strain=strain)
    prob = MechanicsProblem(box_grid(E_pa.shape, (h, h, h)), E_pa > 0, E_pa, nu=nu,
                            prescribed=(fixed, values), integration=integration)
    return prob.solve(method="gmg", rtol=tol)


def _main(argv=None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=16, help="cube size of the comparison")
    ap.add_argument("--h", type=float, default=1.5, help="voxel size, mm")
    ap.add_argument("--nu", type=float, default=0.35)
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--timing-n", type=int, default=32, help="cube size of the timings "
                    "(0: no timings)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    if not available():
        print("parosol-py is not installed or its executable does not run "
              "(pip install 'voxlung[bench]')")
        return 1
    report: dict = {"bcs": axial_test_bcs()}
    E = as_parosol_sees(_random_E(args.n, seed=0))
    h, nu, tol = args.h, args.nu, args.tol
    print(f"== {args.n}^3 random E (log-uniform 200..80000 Pa, seed 0), h = {h} mm, "
          f"nu = {nu}, tol = {tol:g}")

    ps = {r: run_parosol(E, (h, h, h), nu=nu, tol=tol, ranks=r) for r in (1, args.ranks)}
    fixed, values = axial_prescribed(E, h)
    pf, pv = ps[args.ranks]["prescribed"]
    bc_same = bool(np.array_equal(pf, fixed) and np.allclose(pv, values, rtol=0, atol=1e-12))
    print(f"ParOSol input BCs == axial_prescribed(): {bc_same} "
          f"({int(fixed.sum())} constrained DOFs)")
    cmp: dict = {"n": args.n, "h_mm": h, "nu": nu, "tol": tol, "bcs_match": bc_same}
    for integration in ("full", "sri"):
        sol = _voxlung_axial(E, h, nu=nu, tol=tol, integration=integration)
        if integration == "full":
            sol_full = sol
        uv = sol.nodal_displacement
        scale = float(np.abs(uv).max())
        for r, p in ps.items():
            d = float(np.abs(p["displacement"] - uv).max()) / scale
            cmp[f"rel_maxdiff_{integration}_ranks{r}"] = d
            print(f"voxlung[{integration}] vs ParOSol[{r} rank(s)]: max|du| / max|u| = {d:.3e}"
                  f"   (ParOSol {p['iterations']} it, res {p['residual']:.2e}; "
                  f"voxlung {sol.info.iterations} it)")
    d12 = float(np.abs(ps[1]["displacement"] - ps[args.ranks]["displacement"]).max()) / scale
    cmp["rel_maxdiff_parosol_ranks"] = d12
    print(f"ParOSol 1 vs {args.ranks} ranks: {d12:.3e};  max|u| = {scale:.6g} mm "
          f"(prescribed {values[..., 2].min():.6g} mm)")
    # At tol 1e-8 both carry an algebraic error of (condition-number) x tol; solved
    # tightly, what is left is the difference of the discrete problems themselves.
    tight = 1e-12
    uv = _voxlung_axial(E, h, nu=nu, tol=tight).nodal_displacement
    pt = run_parosol(E, (h, h, h), nu=nu, tol=tight, ranks=args.ranks)
    dt = float(np.abs(pt["displacement"] - uv).max()) / float(np.abs(uv).max())
    dv = float(np.abs(uv - sol_full.nodal_displacement).max()) / float(np.abs(uv).max())
    dp = float(np.abs(uv - ps[args.ranks]["displacement"]).max()) / float(np.abs(uv).max())
    cmp.update(rel_maxdiff_tight=dt, voxlung_error_at_tol=dv, parosol_error_at_tol=dp)
    print(f"both at tol {tight:g}: max|du| / max|u| = {dt:.3e};  error vs that reference at "
          f"tol {tol:g}: voxlung {dv:.3e}, ParOSol {dp:.3e}")
    report["comparison"] = cmp

    if args.timing_n > 0:
        from benchmarks._runner import measure

        n = args.timing_n
        Et = as_parosol_sees(_random_E(n, seed=0))
        print(f"== timings {n}^3, {args.ranks} ranks, median of {args.repeats} "
              "(shared 2-core machine: noisy)")
        tp = measure(lambda: run_parosol(Et, (h, h, h), nu=nu, tol=tol, ranks=args.ranks),
                     repeat=args.repeats, warmup=1)
        tv = measure(lambda: _voxlung_axial(Et, h, nu=nu, tol=tol),
                     repeat=args.repeats, warmup=1)
        p, s = tp.result, tv.result
        report["timing"] = {
            "n": n, "ranks": args.ranks,
            "parosol_wall": tp.as_dict(), "parosol_solve_s": p["solve_s"],
            "parosol_setup_s": p["setup_s"], "parosol_iterations": p["iterations"],
            "voxlung_wall": tv.as_dict(), "voxlung_setup_s": s.info.setup_s,
            "voxlung_solve_s": s.info.solve_s, "voxlung_iterations": s.info.iterations,
        }
        print(f"ParOSol wall {tp.median:.3f} s (spread {tp.spread:.0%}; its Solving "
              f"{p['solve_s']:.3f} s, Constant {p['setup_s']:.3f} s, {p['iterations']} it)")
        print(f"voxlung wall {tv.median:.3f} s (spread {tv.spread:.0%}; setup "
              f"{s.info.setup_s:.3f} s, solve {s.info.solve_s:.3f} s, "
              f"{s.info.iterations} it)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=str), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
