"""``voxlung demo``: the main job, on the embedded synthetic phantom (no download).

It solves the static lung model: both lungs of the quick phantom, anchored at
the apex and hilum regions, with the phantom's heterogeneous Young's modulus
(~10 Pa at the apex rising to ~4 kPa at the base, a stiffer tumour) under a
100 Pa drop of pleural pressure, and writes a run folder.

Run folder (``--out``; new or empty, or any folder with ``--overwrite``)::

    results.h5              fields (u in mm LPS, |u|, E in Pa, masks), loads, solver report
    displacement.nii.gz     ITK displacement field (3D Slicer, elastix/transformix)
    displacement_magnitude.png   orthogonal slices of |u|
    youngs_modulus.png      orthogonal slices of E
    summary.md              what was run, with which loads, and what came out
    run.json                completion marker, written LAST: {"status": "complete", version,
                            command options, files, summary}

The output folder is checked before anything is computed. Each file is written
atomically; a folder without ``run.json`` is an unfinished (failed or
interrupted) run. ``--overwrite`` first removes an old ``run.json``, so an
interrupted re-run is never mistaken for a finished one.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.mechanics.problem import MechanicsProblem, StaticSolution

__all__ = ["DemoScene", "demo_scene", "run_demo", "add_commands", "MARKER", "RUN_FILES"]

#: pleural pressure of the demo, Pa: a 100 Pa drop (suction) that inflates the lungs
DEMO_PLEURAL_PRESSURE = -100.0


@dataclass
class DemoScene:
    """The demo's declared problem and the data it was built from."""

    grid: VoxelGrid
    masks: dict
    E: np.ndarray
    problem: MechanicsProblem
    description: str


def demo_scene(size: str = "quick", *, seed: int = 0, nu: float = 0.3,
               pleural_pressure: float = DEMO_PLEURAL_PRESSURE) -> DemoScene:
    """The one factory of the demo problem (used by the CLI, tests and notebooks).

    Parameters
    ----------
    size : {"quick", "full"}
        Phantom size (quick ≈ 2.5 mm voxels).
    seed : int
        Phantom seed.
    nu : float
        Poisson's ratio of parenchyma.
    pleural_pressure : float
        Pa; negative = a drop of pleural pressure (inflation).
    """
    from voxlung.phantom import make_phantom

    ph = make_phantom(size, seed=seed)
    lungs = ph.masks["lungs"]
    anchors = (ph.masks["apex"] | ph.masks["hilum"]) & lungs
    E = np.where(lungs, ph.E, 0.0)
    problem = MechanicsProblem(ph.grid, lungs, E, nu=nu, anchors=anchors,
                               pleural_pressure=pleural_pressure)
    desc = (f"quasi-static linear elasticity of both lungs of the {size} phantom (seed {seed}), "
            f"anchored at apex and hilum, pleural pressure {pleural_pressure:+.0f} Pa "
            "(negative: suction, inflation), no gravity, no chest-wall support")
    return DemoScene(ph.grid, ph.masks, E, problem, desc)


#: the completion marker of a run folder (written last)
MARKER = "run.json"

#: the files of a complete run folder, in the order they are written
RUN_FILES = ("results.h5", "displacement.nii.gz", "displacement_magnitude.png",
             "youngs_modulus.png", "summary.md", MARKER)


def run_demo(out: str | Path, *, size: str = "quick", seed: int = 0, method: str = "gmg",
             rtol: float = 1e-8, progress: bool = True, quiet: bool = False,
             overwrite: bool = False) -> dict:
    """Run the demo and write its run folder (see the module docstring); returns the summary.

    Parameters
    ----------
    out : str or Path
        Run folder: new or empty unless ``overwrite``.
    overwrite : bool
        Reuse a non-empty folder: its old marker is removed first, its run files replaced.

    Raises
    ------
    OutputPathError
        ``out`` is a file, a non-empty folder without ``overwrite``, or not writable
        (checked before anything is computed).
    """
    from voxlung import __version__
    from voxlung.io import save_results, write_image
    from voxlung.io.jsonio import to_json, write_json
    from voxlung.io.outputs import check_output_dir, check_output_file
    from voxlung.report import orthogonal_slices_png, write_summary_md

    out = check_output_dir(out, what="demo --out folder", overwrite=overwrite)
    if out.is_dir():  # --overwrite: each run file must be replaceable (not a folder)
        for name in RUN_FILES:
            check_output_file(out / name, what="demo run file")
        (out / MARKER).unlink(missing_ok=True)  # from here on the folder reads as unfinished
    say = (lambda *a: None) if quiet else print
    t0 = time.perf_counter()
    say(f"voxlung {__version__} demo: building the {size} phantom (seed {seed}) ...")
    scene = demo_scene(size, seed=seed)
    t_build = time.perf_counter() - t0
    prob = scene.problem
    say(f"  grid {scene.grid}")
    say(f"  lungs: {int(prob.mask.sum())} voxels "
        f"({prob.mask.sum() * scene.grid.voxel_volume / 1e6:.2f} L), "
        f"anchors: {int(prob.anchors.sum())} voxels")
    t1 = time.perf_counter()
    sol: StaticSolution = prob.solve(method=method, rtol=rtol, progress=progress)
    t_solve = time.perf_counter() - t1
    mag = sol.magnitude()
    m = prob.mask
    op = prob.system()[0]
    summary = {
        "scene": scene.description,
        "voxels": int(m.sum()),
        "dofs": int(op.n_free),
        "max |u| (mm)": float(mag[m].max()),
        "mean |u| (mm)": float(mag[m].mean()),
        "mean u (mm, LPS x, y, z)": np.round(sol.displacement[m].mean(0), 3).tolist(),
        "lung volume change (mL)": float(_volume_change_ml(sol)),
        "E range in lungs (Pa)": [float(scene.E[m].min()), float(scene.E[m].max())],
        "solver": method,
        "iterations": sol.info.iterations,
        "final relative residual": sol.info.residuals[-1],
        "multigrid levels": len(sol.info.levels),
        "setup (s)": round(sol.info.setup_s, 2),
        "solve (s)": round(t_solve, 2),
        "phantom build (s)": round(t_build, 2),
    }
    loads = prob.load_summary()
    out.mkdir(parents=True, exist_ok=True)
    save_results(out / "results.h5",
                 {"displacement": sol.displacement.astype(np.float32),
                  "displacement_magnitude": mag.astype(np.float32),
                  "youngs_modulus": scene.E.astype(np.float32),
                  "masks": {"lungs": m.astype(np.uint8), "anchors": prob.anchors.astype(np.uint8)},
                  "solver": {"residuals": np.asarray(sol.info.residuals)}},
                 grid=scene.grid,
                 units={"displacement": "mm", "displacement_magnitude": "mm",
                        "youngs_modulus": "Pa", "masks/lungs": "1", "masks/anchors": "1",
                        "solver/residuals": "1"},
                 attrs={"scene": scene.description, "loads": loads,
                        "solver": sol.info.as_dict(), "summary": summary})
    write_image(out / "displacement.nii.gz", sol.displacement.astype(np.float32), scene.grid)
    orthogonal_slices_png(out / "displacement_magnitude.png", mag, scene.grid, mask=m,
                          title="|u| — lungs, 100 Pa pleural pressure drop", units="|u| (mm)")
    orthogonal_slices_png(out / "youngs_modulus.png", scene.E / 1000.0, scene.grid, mask=m,
                          title="Young's modulus E", units="E (kPa)", cmap="magma")
    write_summary_md(out / "summary.md", "voxlung demo", {
        "Scene": scene.description,
        "Loads (what E and u assume)": {k: to_json(v, indent=None) if isinstance(v, list)
                                        else v for k, v in loads.items()},
        "Results": {k: v for k, v in summary.items() if k != "scene"},
        "Files": ", ".join(RUN_FILES) + f" ({MARKER} is written last: a folder without it "
                 "is unfinished)",
    })
    write_json(out / MARKER, {
        "status": "complete", "command": "voxlung demo", "version": __version__,
        "options": {"size": size, "seed": seed, "method": method, "rtol": rtol},
        "files": list(RUN_FILES), "summary": summary}, what="demo run record")
    say(f"  solved: {sol.info.iterations} CG iterations ({method}), "
        f"residual {sol.info.residuals[-1]:.1e}, {t_solve:.1f} s")
    say(f"  max |u| = {summary['max |u| (mm)']:.2f} mm, mean |u| = "
        f"{summary['mean |u| (mm)']:.2f} mm, "
        f"volume change {summary['lung volume change (mL)']:+.1f} mL")
    say(f"  wrote {out}/results.h5, displacement.nii.gz, *.png, summary.md, {MARKER}")
    return summary


def _volume_change_ml(sol: StaticSolution) -> float:
    """Volume change of the mask, mL: ``ΔV = ∮ u · n dA``, computed exactly for the discrete
    field as ``−f₁ · u`` with ``f₁`` the nodal load of a unit pressure on the exposed faces."""
    from voxlung.mechanics.loads import pressure_load

    prob = sol.problem
    lo, hi = prob.crop
    vs = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    f1 = pressure_load(prob.mask[vs], sol.grid.spacing, 1.0)  # mm² per node
    u_lat = sol.grid.vector_to_lattice(sol.nodal_displacement)
    return float(-np.vdot(f1, u_lat) / 1000.0)


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded synthetic phantom",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="voxlung-demo",
                   help="run folder, new or empty (default: ./voxlung-demo)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out folder, replacing its run files")
    p.add_argument("--size", choices=("quick", "full"), default="quick")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", choices=("gmg", "amg", "jacobi", "direct"), default="gmg")
    p.add_argument("--rtol", type=float, default=1e-8)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(a: argparse.Namespace) -> int:
    run_demo(a.out, size=a.size, seed=a.seed, method=a.method, rtol=a.rtol,
             progress=not a.no_progress, overwrite=a.overwrite)
    return 0
