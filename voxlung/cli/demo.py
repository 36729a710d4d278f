"""``voxlung demo``: the main job, on the embedded synthetic phantom (no download).

It runs the demo scene — the same declaration as ``scenes/full_pipeline.toml``,
embedded here so that an installed package needs no file — in two parts. The phantom's
motion there is analytic, made by no mechanical model: the chain's model check fires and the
report says that E* is not a material property.

``voxlung demo --scene mechanical`` runs ``scenes/mechanical_inclusions.toml`` instead (see
:mod:`voxlung.scene.demo`): the quick phantom with a known E — a gradient and stiff and soft
inclusions the CT does not show — whose motion voxlung's forward model made on a 2× finer
lattice under the physics the scene declares. The model check passes there, and the report
sets E* beside the truth with each inclusion's recovered contrast (``inclusions.csv``,
``E_inclusions.png``).

**The end-to-end chain** (:mod:`voxlung.pipeline.chain`): the phantom's end-exhale and end-inhale
CT phases are registered; a forward model with a homogeneous E₀ is calibrated to the
registered volume change; model and registration are fused; the Young's modulus E* is
estimated from the fused field; the model with E* is solved; and registration, model,
fused field and model with E* are validated on the phantom's 300 landmarks (per lung, per
region, per SI layer). The report (``report.md`` with figures and tables) is the chain's.

**The breathing cycle** (:mod:`voxlung.pipeline.cycle`): both lungs of the
quick phantom, heterogeneous Young's modulus from its CT by the Gibson–Ashby HU
rule, density from HU, anchored at the apex and hilum regions, supine gravity
carried by chest-wall springs on the costal pleura, and one breathing cycle
(inhale 2 s, exhale 3 s) whose pleural-pressure amplitude is **calibrated** so
that the lungs take in 400 mL — a quiet breath. Poroelasticity and inertia are
decided "auto" (drained, quasi-static: the report says why); the linear model
is requested explicitly, and the report warns where its peak strain leaves the
small-strain range.

Run folder (``--out``; new or empty, or any folder with ``--overwrite``): the
files of :mod:`voxlung.report.runfolder` — ``cycle.h5``, ``displacement_peak.nii.gz``,
``volume.csv``, ``landmarks.csv``, ``breathing.png``, ``displacement_peak.png``,
``cycle.mp4``, ``report.json``, ``summary.md`` and ``run.json``, the completion
marker, written LAST (``{"status": "complete", ...}``). The folder is checked
before anything is computed; a folder without ``run.json`` is an unfinished
run, and ``--overwrite`` replaces the folder's contents as a whole (an interrupted
re-run leaves the earlier complete run).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from voxlung.cli.common import note_kernel_compilation, positive_float, print_warnings, seed_int
from voxlung.pipeline.chain import run_chain
from voxlung.pipeline.cycle import LungModel, build_model, solve_cycle
from voxlung.report.headline import percent
from voxlung.report.runfolder import (
    MARKER,
    RUN_FILES,
    chain_headline,
    check_run_folder,
    run_summary,
    write_cycle,
)
from voxlung.scene import Scene
from voxlung.scene.demo import DEMO_SCENE_TOML, demo_scene

__all__ = ["demo_scene", "demo_model", "run_demo", "add_commands", "MARKER", "RUN_FILES",
           "DEMO_SCENE_TOML", "DESCRIPTION"]

#: ``voxlung demo --help`` (plain text; the module docstring is the Sphinx page)
DESCRIPTION = """\
Run the main job on the embedded synthetic phantom (no download).

The demo scene is the declaration of scenes/full_pipeline.toml, embedded in the package.
It runs in two parts. Its phantom's motion is analytic (made by no mechanical model): the
chain's model check fires and the report says that E* is not a material property there.
--scene mechanical runs scenes/mechanical_inclusions.toml instead: the quick phantom with a
known E (a gradient, stiff and soft inclusions the CT does not show) and a motion made by
voxlung's forward model with it; the model check passes and the report sets E* beside the
truth with each inclusion's recovered contrast.

The end-to-end chain: the phantom's end-exhale and end-inhale CT phases are registered; a
forward model with a homogeneous Young's modulus E0 is calibrated to the registered volume
change; model and registration are fused; the Young's modulus E* is estimated from the
fused field; the model with E* is solved; and every field is validated on the phantom's
300 landmarks (per lung, per region, per SI layer).

The breathing cycle: both lungs of the phantom, Young's modulus from the CT by the
Gibson-Ashby HU rule, density from HU, anchored at the apex and hilum, supine gravity
carried by chest-wall springs, one breath (inhale 2 s, exhale 3 s) whose pleural pressure
is calibrated so that the lungs take in 400 mL. Poroelasticity and inertia are decided
automatically (drained, quasi-static); the report warns where the peak strain leaves the
small-strain range.

Run folder (--out, new or empty, or any folder with --overwrite): cycle.h5,
displacement_peak.nii.gz, volume.csv, landmarks.csv, breathing.png,
displacement_peak.png, cycle.mp4, report.json, summary.md, the chain's fields, figures
and report.md, and run.json, the completion marker, written last. The folder is checked
before anything is computed; a folder without run.json is an unfinished run.
"""

def demo_model(scene: Scene) -> LungModel:
    """The demo's lung model (the phantom of the scene)."""
    return build_model(scene)


def run_demo(out: str | Path, *, size: str | None = None, seed: int = 0,
             method: str = "gmg", rtol: float = 1e-8, progress: bool = True,
             quiet: bool = False, overwrite: bool = False, scene: str = "analytic") -> dict:
    """Run the demo and write its run folder (see the module docstring).

    Parameters
    ----------
    out : str or Path
        Run folder: new or empty unless ``overwrite``.
    size : str or None
        Phantom size; None: the scene's own (quick;
        :func:`voxlung.scene.demo.demo_scene`).
    scene : {"analytic", "mechanical"}
        Which demo scene (:data:`voxlung.scene.demo.DEMO_SCENES`).
    overwrite : bool
        Replace a run folder's contents as a whole (staged, then swapped in).

    Returns
    -------
    dict
        The run summary (also in ``run.json``).

    Raises
    ------
    OutputPathError
        ``out`` is a file, a non-empty folder without ``overwrite``, or not writable
        (checked before anything is computed).
    """
    from voxlung.version import __version__

    out = check_run_folder(out, overwrite=overwrite, what="demo --out folder")
    say = (lambda *a: None) if quiet else print
    note = (lambda s: None) if quiet else (lambda s: print(f"  {s}", file=sys.stderr))
    t0 = time.perf_counter()
    name = scene
    scene = demo_scene(size, seed=seed, method=method, rtol=rtol, scene=name)
    size = scene.volume.size
    say(f"voxlung {__version__} demo: {scene.name} — {scene.description}")
    if not quiet:
        note_kernel_compilation(("hex8", "registration"))
    with warnings.catch_warnings(record=True) as caught:  # every warning, the model's too
        warnings.simplefilter("always")
        model = demo_model(scene)
        say(f"  {model.description}: lungs {model.lung_volume_ml:.0f} mL "
            f"({int(model.lungs.sum())} voxels), grid {model.grid}")
        res = solve_cycle(scene, model, progress=progress, say=note)
        chain = run_chain(scene, model, cycle=res, progress=progress, say=note)
    messages = print_warnings("demo", caught)
    for d in res.decisions.values():
        say("  " + d.line())
    files = write_cycle(res, out, overwrite=overwrite, progress=note, command="voxlung demo",
                        options={"size": size, "seed": seed, "method": method, "rtol": rtol,
                                 "scene": name},
                        chain=chain, caught_warnings=messages)
    s = run_summary(res)
    s["warnings"] = list(messages)  # as in run.json
    s["wall_s"] = round(time.perf_counter() - t0, 1)
    if chain is not None:
        s["chain"] = chain_headline(chain)
    _say_results(say, res, s, out, files)
    if chain is not None:
        _say_truth(say, chain)
    return s


def _say_results(say, res, s: dict, out: Path, files: list[str]) -> None:
    """The demo's closing lines: the chain's numbers, the breath, the solves, the files."""
    h = s.get("chain")
    if h is not None:
        say(f"  chain: registration → model (E0 {h['E0_Pa']:.0f} Pa, Δp "
            f"{h['pleural_pressure_Pa']:+.1f} Pa) → fusion (α {h['fusion_alpha']:.3g}) → E*" +
            (f" (median relative error vs the phantom's E "
             f"{percent(h['E_star_median_relative_error_vs_truth'])})"
             if "E_star_median_relative_error_vs_truth" in h else ""))
        for n, v in h.get("landmark_error_mm", {}).items():
            say(f"    landmark error {n:<45s} {v:6.2f} mm")
    c = res.calibration
    its = ", ".join(f"{n} {i['iterations']}" for n, i in res.stats["solver"].items())
    say(f"  calibrated breath: pleural Δp {c['peak_pressure_Pa']:+.1f} Pa → tidal volume "
        f"{c['tidal_volume_ml']:.0f} mL, compliance {c['compliance_ml_per_cmh2o']:.0f} "
        f"mL/cmH2O, base motion {s['base_motion_mm']:.1f} mm, peak |u| "
        f"{s['peak_displacement_mm']:.1f} mm, peak principal strain "
        f"{s['peak_principal_strain']:.3f}")
    say(f"  {s['solves']} solves (CG iterations: {its}) for {len(res.times_s)} output times; "
        f"{s['wall_s']:.0f} s")
    say(f"  wrote {out}/: {', '.join(files)}")


def _say_truth(say, chain) -> None:
    """The model check's ratio, E* against the truth and, with inclusions, their contrasts."""
    from voxlung.report.inclusions import chain_inclusions

    c = chain.model_check
    if c is not None:
        say(f"  model check: discrepancy ratio {c['ratio']:.2f} (threshold "
            f"{c['threshold']:g}): " + ("the model explains the motion" if c["explains_motion"]
                                        else "the model does NOT explain the motion; E* is "
                                        "not a material property here"))
    err = chain.E_error()
    if err is not None:
        rho = err["spearman_rank_correlation"]
        say(f"  E* against the phantom's E: median relative error "
            f"{percent(err['median_relative_error'])}, rank correlation "
            + ("—" if rho is None else f"{rho:.2f}"))
    for r in chain_inclusions(chain) or []:
        say(f"    inclusion {r['name']:<20s} true contrast {r['true_contrast']:.2f}, recovered "
            f"{r['recovered_contrast']:.2f}")


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded synthetic phantom",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="voxlung-demo",
                   help="run folder, new or empty (default: ./voxlung-demo)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a run folder's contents as a whole")
    p.add_argument("--scene", choices=("analytic", "mechanical"), default="analytic",
                   help="analytic (default): scenes/full_pipeline.toml, the quick phantom "
                        "whose motion no mechanical model made (the model check fires); "
                        "mechanical: scenes/mechanical_inclusions.toml, the quick phantom "
                        "with stiff and soft inclusions and a motion voxlung's forward model "
                        "made (E* against the truth, inclusion contrasts)")
    p.add_argument("--size", choices=("tiny", "quick", "full"), default=None,
                   help="phantom size: the scene's own by default (analytic: quick, 2.5 mm "
                        "voxels, or full, 1 x 1 x 2.5 mm; mechanical: quick, or tiny, 5 mm)")
    p.add_argument("--seed", type=seed_int, default=0,
                   help="random seed of the phantom's anatomy and texture (default 0)")
    p.add_argument("--method", choices=("gmg", "amg", "jacobi", "direct"), default="gmg",
                   help="preconditioner of the mechanics' conjugate gradients: gmg, "
                        "geometric multigrid (default); amg, algebraic multigrid (pyamg); "
                        "jacobi, diagonal scaling; direct, a SuperLU factorisation (small "
                        "grids only)")
    p.add_argument("--rtol", type=positive_float, default=1e-8,
                   help="relative residual at which each linear solve stops (default 1e-8)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (the step notes on stderr stay)")
    p.set_defaults(func=_run)


def _run(a: argparse.Namespace) -> int:
    run_demo(a.out, size=a.size, seed=a.seed, method=a.method, rtol=a.rtol,
             progress=not a.no_progress, overwrite=a.overwrite, scene=a.scene)
    return 0

