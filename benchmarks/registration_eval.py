"""Registration evaluation on realistic breathing motion (issue 12): voxlung vs demons vs elastix.

The pairs are :mod:`benchmarks._eval_pairs` (POPI real texture warped by four independent motion
models, each with and without density-driven intensity change, CT noise, the user's segmented
mask). Every method registers every pair in ONE run, in a forked child with 2 threads:

* ``sitk-demons``: SimpleITK fast symmetric-forces demons, 3 levels (the registration
  benchmark's :func:`bench_registration.sitk_demons`), on the HU images;
* ``elastix``: itk-elastix B-spline, a lung parameter map (:func:`elastix_lung_map`:
  normalised correlation, 4 resolutions, final control-point grid 2.5 voxels, adaptive
  stochastic gradient descent, 200 iterations per resolution), the same user lung mask
  (dilated 2 voxels) as fixed mask (skipped cleanly when itk-elastix is not installed);
* ``voxlung-fast`` / ``voxlung-default`` / ``voxlung-accurate``: :func:`voxlung.register` with
  ``mask=`` the user mask.

Scores (inside the truth lungs, airway lumen excluded; see :func:`_eval_pairs.score`): EPE mean /
p95 / max per pair and per region (distance to the pleura, base / middle / apex, motion
magnitude), folding (% det J ≤ 0), time (one timed run after an untimed warm-up of voxlung's
kernels on a small pair; ``--repeat N`` for medians of N), and for voxlung the Spearman rank
correlation of the confidence τ with the error. Targets of the issue are checked per pair
against demons of the same run. The JSON (``--json``, default
``bench-results/registration-eval.json``) and the markdown page of its tables beside it are
written by :func:`_runner.publish`.

    python benchmarks/registration_eval.py                                     # 3.9 mm, 8 pairs
    voxlung bench registration-eval --quick --json eval.json                   # 7.8 mm smoke run
    python benchmarks/registration_eval.py --pairs analytic+density --methods voxlung-default

Sizes: the default evaluation lattice is the POPI 2 mm CT cropped to the lungs and
block-averaged 2× (3.9 × 3.9 × 4 mm, 91 × 73 × 71 voxels); ``--quick`` uses 7.8 × 7.8 × 8 mm
(46 × 37 × 35) and the two ``analytic`` pairs. Without the POPI data the benchmark records that
it was skipped and writes its JSON.

POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a
point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import functools
import os
import sys
import tempfile
import time
from pathlib import Path

# every method runs in a forked child (see bench_registration)
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the checkout: benchmarks.*
from benchmarks import bench_registration as BR  # noqa: E402
from benchmarks._eval_pairs import (  # noqa: E402
    MODELS,
    REGIONS,
    eval_pair,
    popi_available,
    score,
)
from benchmarks._runner import main as bench_main  # noqa: E402
from benchmarks._runner import markdown_path, peak_rss_mb, publish, table, values  # noqa: E402
from voxlung.io.outputs import check_output_file  # noqa: E402
from voxlung.registration.options import PRESETS as _OPTIONS  # noqa: E402

THREADS = BR.THREADS
PRESETS = tuple(_OPTIONS)  # the names of voxlung.registration.PRESETS
PEERS = ("sitk-demons", "elastix")


# ------------------------------------------------------------------------ methods
def _voxlung(preset: str, **kw):
    def run(pair):
        from voxlung.registration import register

        r = register((pair.fixed, pair.grid), (pair.moving, pair.grid), mask=pair.user_mask,
                     preset=preset, diagnostics=False, **kw)
        return {"u": r.displacement, "tau": r.confidence}
    return run


def _demons(pair):
    case = {"fixed": pair.fixed, "moving": pair.moving, "grid": pair.grid}
    return {"u": BR.sitk_demons(case)}


def elastix_lung_map(itk, grid_spacing_mm: float, iterations: int = 200):
    """A lung B-spline parameter map: 4 resolutions, normalised correlation (insensitive to
    the global density change), adaptive stochastic gradient descent, random samples inside
    the fixed mask. Chosen on the quick analytic+density pair (7.8 mm, 100 iterations): NCC
    1.77 mm mean EPE, mean squares 2.94, Mattes MI 2.88 (the mask dilated by 2 voxels; the
    undilated mask, which cuts off the pleural edge, gave 6.2 mm with MI)."""
    po = itk.ParameterObject.New()
    pm = po.GetDefaultParameterMap("bspline", 4, grid_spacing_mm)
    pm["Metric"] = ["AdvancedNormalizedCorrelation"]
    pm["ImageSampler"] = ["RandomCoordinate"]
    pm["NumberOfSpatialSamples"] = ["3000"]
    pm["NewSamplesEveryIteration"] = ["true"]
    pm["MaximumNumberOfIterations"] = [str(iterations)]
    pm["Optimizer"] = ["AdaptiveStochasticGradientDescent"]
    pm["ErodeMask"] = ["false"]
    pm["WriteResultImage"] = ["false"]
    po.AddParameterMap(pm)
    return po


def _elastix(pair, iterations: int = 200):
    import itk

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(THREADS)
    g = pair.grid

    def img(a, dtype=np.float32):
        im = itk.image_from_array(np.ascontiguousarray(a, dtype))
        im.SetSpacing(tuple(g.spacing.tolist()))
        im.SetOrigin(tuple(g.origin.tolist()))
        return im

    F, M = img(pair.fixed), img(pair.moving)
    from scipy import ndimage

    # the user's lung mask, dilated by 2 voxels so that the pleural edge drives the metric
    fmask = img(ndimage.binary_dilation(pair.user_mask, iterations=2), np.uint8)
    po = elastix_lung_map(itk, 2.5 * float(g.spacing.max()), iterations)
    with tempfile.TemporaryDirectory(prefix="voxlung-elastix-") as work:
        _, params = itk.elastix_registration_method(F, M, parameter_object=po,
                                                    fixed_mask=fmask, log_to_console=False,
                                                    output_directory=work + os.sep)
        field = itk.transformix_deformation_field(M, params, output_directory=work + os.sep)
    return {"u": np.asarray(itk.array_from_image(field), dtype=np.float32)}


def methods_available(names, *, quick: bool = False) -> tuple[dict, dict]:
    """``{name: fn}`` of the methods that can run, and ``{name: status}`` of all asked."""
    fns, status = {}, {}
    for name in names:
        if name.startswith("voxlung-"):
            fns[name] = _voxlung(name.split("-", 1)[1])
            status[name] = {"available": True}
            continue
        module = {"sitk-demons": "SimpleITK", "elastix": "itk"}[name]
        try:
            __import__(module)
            if name == "elastix":
                import itk

                itk.ParameterObject  # noqa: B018 - itk-elastix, not only itk
        except (ImportError, AttributeError):
            status[name] = {"available": False,
                            "note": f"{module} not installed (pip install 'voxlung[bench]')"}
            continue
        if name == "sitk-demons":
            fns[name] = _demons
            status[name] = {"available": True}
        else:
            its = 100 if quick else 200
            fns[name] = functools.partial(_elastix, iterations=its)
            status[name] = {"available": True, "iterations_per_resolution": its}
    return fns, status


def _warm(pair):
    """Untimed: loads voxlung's compiled kernels (numba cache) on a tiny crop of the pair."""
    from voxlung.registration import register

    sl = tuple(slice(0, min(n, 16)) for n in pair.grid.shape)
    g = pair.grid.crop([0, 0, 0], [s.stop for s in sl])
    m = np.zeros(g.shape, bool)
    m[4:12, 4:12, 4:12] = True
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a toy problem: only the kernels matter
        for preset in PRESETS:
            register((pair.fixed[sl], g), (pair.moving[sl], g), mask=m, preset=preset,
                     diagnostics=False)


def _child(conn, fn, pair, repeat):
    import shutil
    import traceback

    work = tempfile.mkdtemp(prefix="voxlung-eval-")
    try:
        os.chdir(work)  # whatever a method writes into "." lands here and is removed
        import numba

        numba.set_num_threads(min(THREADS, numba.config.NUMBA_NUM_THREADS))
        _warm(pair)
        base = peak_rss_mb()
        times, out = [], None
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            out = fn(pair)
            times.append(time.perf_counter() - t0)
        out["times"] = times
        out["peak_mb"] = peak_rss_mb() - base
        conn.send(out)
    except Exception:  # report, never hang the parent
        conn.send({"error": traceback.format_exc(limit=3)})
    finally:
        conn.close()
        shutil.rmtree(work, ignore_errors=True)


def _run_one(fn, pair, repeat: int) -> dict:
    """``fn(pair)`` in a forked child (2 threads, kernels warmed untimed): field, times, RSS."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    a, b = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(b, fn, pair, repeat))
    p.start()
    b.close()
    try:
        out = a.recv()
    except EOFError:  # the child died (a crash inside a peer's C++ code, a signal)
        out = {"error": "child process died"}
    p.join()
    if p.exitcode not in (0, None) and "error" not in out:
        out["error"] = f"child exit code {p.exitcode}"
    return out


# ------------------------------------------------------------------------ targets
def targets(rows: list[dict]) -> list[dict]:
    """The issue's targets per pair for each voxlung preset, against demons of the same run."""
    out = []
    by = {(r["pair"], r["method"]): r for r in rows if "epe" in r}
    for (pair, method), r in by.items():
        if not method.startswith("voxlung-"):
            continue
        d = by.get((pair, "sitk-demons"))
        t = {"pair": pair, "method": method,
             "max_le_2x_motion": r["max_over_motion"] <= 2.0,
             "folding_lt_0.1pct": r["folding_pct"] < 0.1}
        if d is not None:
            t["mean_le_0.8x_demons"] = r["epe"]["mean"] <= 0.8 * d["epe"]["mean"]
            t["p95_le_demons"] = r["epe"]["p95"] <= d["epe"]["p95"]
            t["mean_vs_demons"] = r["epe"]["mean"] / d["epe"]["mean"]
            t["time_vs_demons"] = r["time_s"] / d["time_s"]
            if method == "voxlung-default":
                t["time_le_0.5x_demons"] = t["time_vs_demons"] <= 0.5
        out.append(t)
    return out


def region_means(rows: list[dict]) -> dict:
    """``{method: {region: mean EPE (mm) averaged over the pairs}}`` (None where unscored)."""
    out: dict = {}
    for method in dict.fromkeys(r["method"] for r in rows if "epe" in r):
        mine = [r for r in rows if r["method"] == method and "epe" in r]
        out[method] = {}
        for reg in REGIONS:
            v = [r["regions"][reg].get("mean") for r in mine if reg in r["regions"]]
            v = [x for x in v if x is not None]
            out[method][reg] = float(np.mean(v)) if v else None
    return out


# ------------------------------------------------------------------------ driver
def run_benchmark(json_path=None, *, quick: bool = True, pairs=None, methods=None,
                  repeat: int = 1, source_factor: int | None = None) -> dict:
    """Build the set, run every method on every pair (one run), score; write the JSON and the
    markdown page beside it (:func:`_runner.publish`); return the document."""
    os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))
    if json_path is not None:  # both outputs checked before the minutes of work
        check_output_file(json_path, what="benchmark JSON")
        check_output_file(markdown_path(json_path), what="benchmark markdown page")
    names = list(methods or (["sitk-demons", "elastix"] + [f"voxlung-{p}" for p in PRESETS]))
    fns, status = methods_available(names, quick=quick)
    notes = []
    results = {"rows": [], "notes": notes, "threads": THREADS, "methods": status, "pairs": {}}
    if not popi_available():
        notes.append("POPI sample CT not found (shared/data or $VOXLUNG_DATA): evaluation set "
                     "skipped")
        results["skipped"] = notes[-1]
        print(notes[-1])
    else:
        if source_factor is None:
            source_factor = 2 if quick else 1
        wanted = pairs or (["analytic+density"] if quick
                           else [f"{m}{s}" for m in MODELS for s in ("", "+density")])
        for pname in wanted:
            model, _, dens = pname.partition("+")
            pair = eval_pair(model, density=bool(dens), source_factor=source_factor)
            results["pairs"][pair.name] = pair.info
            print(f"built {pair.name}: {pair.grid.shape}, {pair.info['build_seconds']:.1f} s, "
                  f"max motion {pair.max_motion_mm:.1f} mm, user-mask Dice "
                  f"{pair.info['user_mask_dice_vs_truth']:.3f}", flush=True)
            for name, fn in fns.items():
                out = _run_one(fn, pair, repeat)
                row = {"pair": pair.name, "method": name}
                if "error" in out:
                    row["error"] = out["error"].strip().splitlines()[-1]
                    print(f"  {name}: FAILED {row['error']}", flush=True)
                    results["rows"].append(row)
                    continue
                row.update(score(pair, out["u"], tau=out.get("tau")))
                row["time_s"] = float(np.median(out["times"]))
                row["repeats"] = len(out["times"])
                row["peak_mb"] = out["peak_mb"]
                results["rows"].append(row)
                e = row["epe"]
                tau = (f", tau rho {row['tau_spearman']:+.2f}"
                       if row.get("tau_spearman") is not None else "")
                print(f"  {name:>17}: EPE {e['mean']:.3f} / {e['p95']:.2f} / {e['max']:.1f} mm,"
                      f" fold {row['folding_pct']:.3f} %, {row['time_s']:.1f} s{tau}", flush=True)
        results["targets"] = targets(results["rows"])
        results["region_means"] = region_means(results["rows"])
    return publish(json_path, "registration-eval", results, quick=quick,
                   description=DESCRIPTION, tables=TABLES)


#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table(f"EPE inside the truth lungs without the airway lumen (mm), folding (% det J ≤ 0), "
          f"time (s, {THREADS} threads)", "rows",
          ["pair", "method", ("EPE mean", "epe.mean"), ("EPE p95", "epe.p95"),
           ("EPE max", "epe.max"), "max_over_motion", "folding_pct", "tau_spearman", "time_s",
           "repeats", "peak_mb", "error"],
          note="tau_spearman: Spearman rank correlation of voxlung's confidence τ with the "
               "error (negative: τ is high where the error is low)."),
    table("Mean EPE (mm) per region, averaged over the pairs", "region_means", REGIONS,
          key="method"),
    table("The issue's targets, against demons of the same run", "targets",
          ["pair", "method", "mean_le_0.8x_demons", "p95_le_demons", "max_le_2x_motion",
           "folding_lt_0.1pct", "time_le_0.5x_demons", "mean_vs_demons", "time_vs_demons"]),
    table("Pairs", "pairs", ["shape_zyx", "spacing_xyz_mm", "max_motion_mm",
                             "user_mask_dice_vs_truth", "scored_voxels", "build_seconds"],
          key="pair"),
    table("Methods", "methods", ["available", "iterations_per_resolution", "note"],
          key="method"),
    values("The evaluation set", [("not run", "skipped")]),
]
DESCRIPTION = __doc__.splitlines()[0]


def _arguments(ap) -> None:
    ap.add_argument("--pairs", nargs="*", default=None,
                    help="e.g. analytic analytic+density large+density")
    ap.add_argument("--methods", nargs="*", default=None,
                    help="sitk-demons elastix voxlung-fast voxlung-default voxlung-accurate")
    ap.add_argument("--repeat", type=int, default=1, help="timed runs per method and pair")
    ap.add_argument("--source-factor", type=int, default=None,
                    help="1: build on the 2 mm CT (default), 2: on 3.9 mm (quick)")


def main(argv=None) -> int:
    return bench_main("registration-eval", run_benchmark, argv, description=__doc__,
                      quick_help="7.8 mm lattice, the analytic+density pair",
                      arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
