"""Registration benchmark: voxlung presets against SimpleITK demons, elastix and scikit-image.

Cases (same pairs for every method): the quick phantom (end-exhale → end-inhale), the full
phantom (``--full``), and a real-texture pair made from the POPI 2 mm CT with phantom-style
motion (when the sample data are present; not in the ``--quick`` smoke test). Metrics:
endpoint error inside the lungs (mean, p95, max, mm), landmark error (phantoms), folding % of
lung voxels, median time of repeats, peak memory (RSS growth of a forked child that runs the
method, MB). All methods run with 2 threads. A Pareto sweep over levels × warps × iterations
× α writes a table and a PNG.

    python benchmarks/bench_registration.py                  # quick phantom + POPI
    python benchmarks/bench_registration.py --full           # + full phantom, bigger sweep
    python benchmarks/bench_registration.py --quick          # smoke test: no POPI
    voxlung bench registration --quick --json reg.json       # the same smoke test
    python benchmarks/bench_registration.py --memory         # 512 x 512 x 141 peak RSS only
    python benchmarks/bench_registration.py --popi-full default  # full-resolution POPI only

The results go to ``--json`` (default ``bench-results/registration.json``; ``--memory`` and
``--popi-full`` default to ``registration-memory.json`` and ``registration-popi-full.json``)
with the markdown page of their tables beside it (:func:`_runner.publish`).

Peers are optional (the ``bench`` extra); a missing one is skipped, and recorded in the JSON
(``results.peers``: available or not, and why). They are imported here only, never by the
library. Every method runs in a forked child whose working folder is a fresh temporary folder
(elastix/transformix also get an explicit temporary output folder), so the benchmark writes
nothing but the ``--json`` file, its markdown page and its ``*_pareto.png`` beside it.

POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a
point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

# every method runs in a forked child; GNU OpenMP (numba's default threading layer here) cannot
# survive a fork once used, so the benchmark uses numba's fork-safe workqueue layer
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba.np.ufunc import parallel as _numba_parallel  # noqa: E402

if not _numba_parallel._is_initialized:
    # `voxlung bench` imports numba (through the library) before this file: the environment
    # variable came too late for numba's configuration, so set the layer it will launch too
    numba.config.THREADING_LAYER = os.environ["NUMBA_THREADING_LAYER"]

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _popi  # noqa: E402
from _runner import (  # noqa: E402
    RESULTS_DIR,
    markdown_path,
    measure,
    peak_rss_mb,
    publish,
    table,
    values,
)
from _runner import main as bench_main  # noqa: E402

from voxlung.grid import VoxelGrid  # noqa: E402
from voxlung.io.atomic import staging_dir  # noqa: E402
from voxlung.io.outputs import check_output_file  # noqa: E402
from voxlung.registration import PRESETS, register  # noqa: E402
from voxlung.registration import diagnostics as D  # noqa: E402

THREADS = 2


# ------------------------------------------------------------------------- cases
def _phantom_case(size: str) -> dict:
    from voxlung.phantom import make_phantom

    ph = make_phantom(size, seed=0)
    ref, tgt = ph.reference_phase, 0
    return {"name": f"phantom-{size}", "fixed": ph.ct[ref], "moving": ph.ct[tgt],
            "grid": ph.grid, "truth": ph.displacement(tgt), "mask": ph.masks["lungs"],
            "landmarks": (ph.landmarks[ref], ph.landmarks[tgt]),
            "note": "phantom end-exhale -> end-inhale, analytic motion with sliding"}


def _popi_case(amplitude_mm: float = 15.0) -> dict:
    """The real-texture pair of the POPI 2 mm CT; :class:`_popi.Unavailable` without it."""
    from voxlung.io import read_image

    ct, grid = read_image(_popi.ct_path("2mm"))
    from voxlung.phantom import real_texture_pair

    fixed, moving, truth, mask = real_texture_pair(ct, grid, seed=0, amplitude_mm=amplitude_mm)
    return {"name": "popi-2mm-real-texture", "fixed": fixed, "moving": moving, "grid": grid,
            "truth": truth, "mask": mask, "landmarks": None,
            "note": "voxlung.phantom.real_texture_pair"}


# ------------------------------------------------------------------------ methods
def voxlung_method(preset: str, **kw):
    def run(case):
        r = register((case["fixed"], case["grid"]), (case["moving"], case["grid"]),
                     mask=case["mask"], preset=preset, diagnostics=False, **kw)
        return r.displacement
    return run


def sitk_demons(case, iterations=(50, 50, 50), sigma_mm=1.5):
    """SimpleITK FastSymmetricForcesDemons, 3 levels (shrink 4, 2, 1)."""
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(THREADS)
    g = case["grid"]

    def img(a):
        im = sitk.GetImageFromArray(np.asarray(a, np.float32))
        g.apply_to_sitk(im)
        return im

    F, M = img(case["fixed"]), img(case["moving"])
    field = None
    for shrink, its in zip((4, 2, 1), iterations, strict=True):
        f = sitk.Shrink(sitk.SmoothingRecursiveGaussian(F, 0.5 * shrink * g.spacing.min()),
                        [shrink] * 3) if shrink > 1 else F
        m = sitk.Shrink(sitk.SmoothingRecursiveGaussian(M, 0.5 * shrink * g.spacing.min()),
                        [shrink] * 3) if shrink > 1 else M
        demons = sitk.FastSymmetricForcesDemonsRegistrationFilter()
        demons.SetNumberOfIterations(int(its))
        demons.SetStandardDeviations(sigma_mm)
        if field is None:
            field = demons.Execute(f, m)
        else:
            init = sitk.Resample(field, f, sitk.Transform(), sitk.sitkLinear, 0.0,
                                 field.GetPixelID())
            field = demons.Execute(f, m, init)
    return sitk.GetArrayFromImage(field).astype(np.float32)


def elastix_bspline(case, grid_spacing_mm=10.0, iterations=250, resolutions=4):
    """elastix B-spline (itk-elastix), mean squares, 2 threads."""
    import itk

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(THREADS)
    g = case["grid"]

    def img(a):
        im = itk.image_from_array(np.ascontiguousarray(a, np.float32))
        im.SetSpacing(tuple(g.spacing.tolist()))
        im.SetOrigin(tuple(g.origin.tolist()))
        if not np.allclose(g.direction, np.eye(3)):
            im.SetDirection(itk.matrix_from_array(np.ascontiguousarray(g.direction)))
        return im

    F, M = img(case["fixed"]), img(case["moving"])
    # elastix and transformix write logs, parameter files and deformationField.nii into their
    # output folder (the current folder by default): give them a temporary one
    with tempfile.TemporaryDirectory(prefix="voxlung-elastix-") as work:
        return _elastix_in(F, M, work + os.sep, grid_spacing_mm, iterations, resolutions)


def _elastix_in(F, M, work, grid_spacing_mm, iterations, resolutions):
    import itk

    po = itk.ParameterObject.New()
    pm = po.GetDefaultParameterMap("bspline", resolutions, grid_spacing_mm)
    pm["Metric"] = ["AdvancedMeanSquares"]
    pm["MaximumNumberOfIterations"] = [str(iterations)]
    pm["WriteResultImage"] = ["false"]
    po.AddParameterMap(pm)
    _, params = itk.elastix_registration_method(F, M, parameter_object=po,
                                                log_to_console=False, output_directory=work)
    field = itk.transformix_deformation_field(M, params, output_directory=work)
    return np.asarray(itk.array_from_image(field), dtype=np.float32)


def skimage_ilk(case, radius=4, num_warp=10):
    """scikit-image optical_flow_ilk on intensities scaled to [0, 1] (voxel units -> mm)."""
    from skimage.registration import optical_flow_ilk

    from voxlung.registration import normalize_intensities

    F, M, _ = normalize_intensities(case["fixed"], case["moving"])
    flow = optical_flow_ilk(F, M, radius=radius, num_warp=num_warp, prefilter=True)
    g = case["grid"]
    u = np.stack([flow[2], flow[1], flow[0]], axis=-1) * g.spacing
    return u.astype(np.float32)


PEERS = {"sitk-demons-fsf": ("SimpleITK", sitk_demons),
         "elastix-bspline": ("itk", elastix_bspline),
         "skimage-ilk": ("skimage", skimage_ilk)}


# ------------------------------------------------------------------------ running
def _child(conn, fn, case, repeat, warmup):
    work = tempfile.mkdtemp(prefix="voxlung-bench-")
    try:
        os.chdir(work)  # whatever a method writes into "." lands here and is removed
        import numba

        numba.set_num_threads(min(THREADS, numba.config.NUMBA_NUM_THREADS))
        base = peak_rss_mb()
        t = measure(lambda: fn(case), repeat=repeat, warmup=warmup)
        conn.send({"times": t.times, "u": t.result, "peak_mb": peak_rss_mb() - base})
    except Exception:  # report, never hang the parent
        conn.send({"error": traceback.format_exc(limit=3)})
    finally:
        conn.close()
        import shutil

        shutil.rmtree(work, ignore_errors=True)


def run_isolated(fn, case, *, repeat=3, warmup=1) -> dict:
    """Run ``fn(case)`` in a forked child: times (warm-up untimed), field, peak RSS growth."""
    ctx = mp.get_context("fork")
    a, b = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(b, fn, case, repeat, warmup))
    p.start()
    b.close()
    try:
        out = a.recv()
    except EOFError:  # the child died (a crash inside a peer's C++ code, a signal)
        p.join()
        out = {"error": f"child process died (exit code {p.exitcode})"}
    p.join()
    if p.exitcode not in (0, None) and "error" not in out:
        out["error"] = f"child exit code {p.exitcode}"
    return out


def evaluate(case, u) -> dict:
    g, mask = case["grid"], case["mask"]
    e = D.endpoint_error(u, case["truth"], mask)
    row = {"epe_mean": e["mean"], "epe_p95": e["p95"], "epe_max": e["max"],
           "folding_pct": 100 * D.jacobian_stats(u, g, mask)["folding_fraction"]}
    if case.get("landmarks") is not None:
        X, Y = case["landmarks"]
        row["tre_mean"] = D.landmark_error(u, g, X, Y)["magnitude"]["mean"]
    return row


def sweep(case, *, quick=True) -> list[dict]:
    """Accuracy vs time over levels × warps × iterations × α (one timed run each, warm)."""
    if quick:
        grid = {"levels": [3, 5], "warps": [2, 4], "iterations": [30], "alpha": [0.02]}
    else:
        grid = {"levels": [3, 4, 5], "warps": [2, 4, 6], "iterations": [10, 30, 60],
                "alpha": [0.01, 0.02, 0.05]}
    register((case["fixed"], case["grid"]), (case["moving"], case["grid"]), levels=2, warps=1,
             iterations=1)  # warm numba
    rows = []
    for lv, w, it, al in itertools.product(*grid.values()):
        t0 = time.perf_counter()
        r = register((case["fixed"], case["grid"]), (case["moving"], case["grid"]),
                     mask=case["mask"], levels=lv, warps=w, iterations=it, alpha=al,
                     finest_level=0, diagnostics=False)
        dt = time.perf_counter() - t0
        rows.append({"levels": lv, "warps": w, "iterations": it, "alpha": al, "time_s": dt,
                     **evaluate(case, r.displacement)})
    front, best = [], np.inf
    for r in sorted(rows, key=lambda r: r["time_s"]):
        if r["epe_mean"] < best:
            best = r["epe_mean"]
            front.append(r)
    for r in rows:
        r["pareto"] = r in front
    return rows


def pareto_png(rows, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    t = [r["time_s"] for r in rows]
    e = [r["epe_mean"] for r in rows]
    ax.scatter(t, e, c=[r["alpha"] for r in rows], cmap="viridis", s=18, label="settings")
    fr = [r for r in rows if r["pareto"]]
    ax.plot([r["time_s"] for r in fr], [r["epe_mean"] for r in fr], "r-o", ms=4, label="Pareto")
    ax.set_xscale("log")
    ax.set_xlabel("time (s, 2 threads)")
    ax.set_ylabel("mean endpoint error in lungs (mm)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    try:
        with staging_dir(path) as tmp:
            fig.savefig(tmp / path.name, dpi=100)
    finally:
        plt.close(fig)


def run_benchmark(json_path=None, *, quick: bool = True, full: bool | None = None,
                  peers: bool = True, pareto: bool = True, popi: bool | None = None,
                  memory: bool = False, popi_full: str | None = None) -> dict:
    """Run the registration benchmark; write its JSON, the markdown page and
    ``*_pareto.png`` beside it.

    Parameters
    ----------
    json_path : path, optional
        The JSON document (strict: no NaN; written atomically); nothing is written without.
    quick : bool
        The smoke test: the quick phantom, no POPI (``voxlung bench registration --quick``).
    full : bool, optional
        The full phantom too, 3 timed runs per peer, the big sweep; default ``not quick``
        (so ``voxlung bench registration`` without ``--quick`` is the full run). Without
        ``quick`` or ``full``: the quick phantom and the POPI case.
    peers, pareto : bool
        Run the installed peers; the Pareto sweep (table and PNG).
    popi : bool, optional
        Add the POPI real-texture case (default ``not quick``; skipped with a note when the
        sample CT is missing).
    memory : bool
        Only :func:`memory_check` (the document ``registration-memory``).
    popi_full : str, optional
        Only :func:`popi_full_check` with this preset (the document
        ``registration-popi-full``).

    Returns
    -------
    dict
        The document (:func:`_runner.publish`).
    """
    if full is None:
        full = not quick
    if quick and full:
        raise ValueError("--quick and --full contradict each other: choose one")
    os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))
    if popi is None:
        popi = not quick
    png = None
    if json_path is not None:  # every output checked before the minutes of work
        check_output_file(json_path, what="benchmark JSON")
        check_output_file(markdown_path(json_path), what="benchmark markdown page")
        png = Path(json_path).with_suffix("").as_posix() + "_pareto.png"
        if pareto and not (memory or popi_full):
            check_output_file(png, what="Pareto figure")
    if popi_full:
        return publish(json_path, "registration-popi-full", popi_full_check(popi_full),
                       description=POPI_FULL_DESCRIPTION, tables=POPI_FULL_TABLES)
    if memory:
        return publish(json_path, "registration-memory", memory_check(),
                       description=MEMORY_DESCRIPTION, tables=MEMORY_TABLES)
    cases = [_phantom_case("quick")]
    if full:
        cases.append(_phantom_case("full"))
    notes, popi_skipped = [], None
    if popi:
        try:
            c = _popi_case()
        except _popi.Unavailable as exc:
            popi_skipped = f"{exc}: real-texture case skipped"
            notes.append(popi_skipped)
        else:
            cases.append(c)
            notes.append(f"POPI case: {c['note']}")
    methods = {f"voxlung-{p}": voxlung_method(p) for p in PRESETS}
    peer_methods, peer_status = _peers(peers, notes)
    methods.update(peer_methods)
    rows = _timed_rows(cases, methods, quick=not full, repeat=3)
    results = {"rows": rows, "notes": notes, "threads": THREADS, "peers": peer_status,
               "cases": {c["name"]: {"shape_zyx": list(c["grid"].shape),
                                     "spacing_xyz_mm": c["grid"].spacing.tolist(),
                                     "note": c["note"]} for c in cases}}
    if popi_skipped:
        results["popi_skipped"] = popi_skipped
    if pareto:
        sw = sweep(cases[0], quick=not full)
        results["sweep"] = {"case": cases[0]["name"], "rows": sw}
        if png is not None:
            pareto_png(sw, png, f"voxlung registration, {cases[0]['name']}")
            results["sweep"]["png"] = png
    return publish(json_path, "registration", results, quick=not full,
                   description=DESCRIPTION, tables=TABLES)


def _peers(peers: bool, notes: list) -> tuple[dict, dict]:
    """The peer methods that can run here, and each peer's status (a note when missing)."""
    methods, status = {}, {}
    for name, (module, fn) in PEERS.items():
        if not peers:
            status[name] = {"module": module, "available": None, "ran": False,
                            "note": "peers not requested"}
            continue
        try:
            __import__(module)
        except ImportError:
            status[name] = {"module": module, "available": False, "ran": False,
                            "note": f"{module} not installed (pip install 'voxlung[bench]')"}
            notes.append(f"{name} skipped: {module} not installed (pip install "
                         "'voxlung[bench]')")
            continue
        status[name] = {"module": module, "available": True, "ran": True}
        methods[name] = fn
    return methods, status


def _timed_rows(cases: list, methods: dict, *, quick: bool, repeat: int) -> list:
    """One row per case and method: errors, median time, peak memory; with elastix in the
    run, each row's time and error against its on the same case."""
    rows = []
    for case in cases:
        for name, fn in methods.items():
            is_vox = name.startswith("voxlung")
            out = run_isolated(fn, case, repeat=repeat if is_vox or quick is False else 1,
                               warmup=1 if is_vox else 0)
            row = {"case": case["name"], "method": name}
            if "error" in out:
                row["error"] = out["error"].strip().splitlines()[-1]
                rows.append(row)
                print(f"{case['name']} {name}: FAILED {row['error']}", flush=True)
                continue
            row.update(evaluate(case, out["u"]))
            row["time_s"] = float(np.median(out["times"]))
            row["repeats"] = len(out["times"])
            row["peak_mb"] = out["peak_mb"]
            rows.append(row)
            print(f"{case['name']:>22} {name:>18}: epe {row['epe_mean']:.3f} mm, "
                  f"{row['time_s']:.1f} s", flush=True)
        # ratios against elastix, same case, same run
        ref = next((r for r in rows if r["case"] == case["name"]
                    and r["method"] == "elastix-bspline" and "time_s" in r), None)
        if ref:
            for r in rows:
                if r["case"] == case["name"] and "time_s" in r:
                    r["time_vs_elastix"] = r["time_s"] / ref["time_s"]
                    r["epe_vs_elastix"] = r["epe_mean"] / ref["epe_mean"]
    return rows


def memory_check(shape=(141, 512, 512), spacing=(0.977, 0.977, 2.0), preset="default",
                 warps=1, iterations=5) -> dict:
    """Peak RSS of registering a POPI-sized pair (synthetic texture, smooth motion) at full
    resolution (``finest_level=0``). Memory does not depend on the sweep counts, so few
    are used; the time reported is therefore not that of the preset."""
    from voxlung.cases.registration import textured_volume, warp_image

    g = VoxelGrid(shape, spacing)
    moving = textured_volume(shape, seed=0)
    z = np.linspace(0, 1, shape[0], dtype=np.float32)[:, None, None]
    u = np.zeros(shape + (3,), np.float32)
    u[..., 2] = -10.0 * z**1.5
    fixed = warp_image(moving, g, u)
    case = {"fixed": fixed, "moving": moving, "grid": g, "mask": None}
    del u
    out = run_isolated(lambda c: register((c["fixed"], c["grid"]), (c["moving"], c["grid"]),
                                          preset=preset, warps=warps, iterations=iterations,
                                          finest_level=0, diagnostics=True).displacement[:1],
                       case, repeat=1, warmup=0)
    return {"shape_zyx": list(shape), "preset": preset, "peak_mb_above_inputs": out.get("peak_mb"),
            "time_s": out.get("times"), "error": out.get("error")}


def _si_warp_mm(nz: int) -> np.ndarray:
    """The full-resolution check's test warp: its SI (LPS z) component per slice, mm."""
    z = np.linspace(0.0, 1.0, nz)
    return -10.0 * z ** 1.5


def _popi_full_child(conn, case, preset):
    """In a forked child (the pair already loaded by the parent): register with ``preset``'s
    own counts at full resolution; send the time, the child's peak RSS and its growth over
    the loaded pair, and the EPE inside the lungs (the analytic warp, slice by slice)."""
    try:
        import numba

        numba.set_num_threads(min(THREADS, numba.config.NUMBA_NUM_THREADS))
        base = peak_rss_mb()
        t0 = time.perf_counter()
        res = register((case["fixed"], case["grid"]), (case["moving"], case["grid"]),
                       mask=case["mask"], preset=preset, finest_level=0)
        dt = time.perf_counter() - t0
        peak = peak_rss_mb()
        u, m, tz = res.displacement, case["mask"], _si_warp_mm(case["grid"].shape[0])
        err = np.concatenate([np.sqrt(u[k, ..., 0] ** 2 + u[k, ..., 1] ** 2
                                      + (u[k, ..., 2] - tz[k]) ** 2)[m[k]]
                              for k in range(m.shape[0])])
        conn.send({"time_s": dt, "peak_rss_mb": peak, "peak_mb_above_inputs": peak - base,
                   "epe_mean_mm": float(err.mean()),
                   "epe_p95_mm": float(np.percentile(err, 95)),
                   "lung_voxels": int(m.sum())})
    except Exception:  # report, never hang the parent
        conn.send({"error": traceback.format_exc(limit=3)})
    finally:
        conn.close()


def popi_full_check(preset: str = "default") -> dict:
    """Issue 12's full-resolution target: the POPI CT (512 × 512 × 141) registered to itself
    warped by a smooth SI field (10 mm at the base, :func:`_si_warp_mm`), with ``preset``'s
    own levels, warps and sweeps and the lung-CT terms (HU images, the segmented mask). The
    pair is read, segmented and warped here; one forked child then runs only the
    registration: wall time, peak RSS of that child (the pair's ~0.35 GB included) and its
    growth over the loaded pair, EPE in the lungs."""
    import gc

    from voxlung.io import read_image
    from voxlung.registration.warp import warp_image
    from voxlung.segment import segment_lungs

    try:
        path = _popi.ct_path("full")
    except _popi.Unavailable as exc:
        return {"reason": str(exc)}
    hu, g = read_image(path)
    lungs = segment_lungs(hu, g).masks["lungs"]
    hu = hu.astype(np.float32)
    truth = np.zeros(g.shape + (3,), np.float32)
    truth[..., 2] = _si_warp_mm(g.shape[0]).astype(np.float32)[:, None, None]
    case = {"fixed": warp_image(hu, g, truth), "moving": hu, "grid": g, "mask": lungs}
    del truth
    gc.collect()
    ctx = mp.get_context("fork")
    a, b = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_popi_full_child, args=(b, case, preset))
    p.start()
    b.close()
    try:
        out = a.recv()
    except EOFError:
        out = {"error": "child process died"}
    p.join()
    return {"preset": preset, "shape_zyx": list(g.shape), "repeats": 1,
            "load_average_1_5_15": list(os.getloadavg()), **out}


#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Registration against the truth (EPE and TRE in mm, folding in %, time in s)",
          "rows", ["case", "method", "epe_mean", "epe_p95", "epe_max", "tre_mean",
                   "folding_pct", "time_s", "repeats", "time_vs_elastix", "epe_vs_elastix",
                   "peak_mb", "error"]),
    table("Pareto sweep of voxlung's levels × warps × iterations × α (first case)",
          "sweep.rows", ["levels", "warps", "iterations", "alpha", "time_s", "epe_mean",
                         "epe_p95", "folding_pct", "pareto"]),
    table("Cases", "cases", ["shape_zyx", "spacing_xyz_mm", "note"], key="case"),
    table("Peers", "peers", ["module", "available", "ran", "note"], key="peer"),
    values("The POPI real-texture case", [("not run", "popi_skipped")]),
]
DESCRIPTION = __doc__.splitlines()[0]

MEMORY_DESCRIPTION = ("Peak memory of registering a POPI-sized pair (512 × 512 × 141, "
                      "synthetic texture) at full resolution")
MEMORY_TABLES = [
    values("Peak memory at full resolution", [
        ("shape (z, y, x)", "shape_zyx"), ("preset", "preset"),
        ("peak RSS above the inputs (MB)", "peak_mb_above_inputs"),
        ("time (s; few sweeps, not the preset's)", "time_s"), ("error", "error")]),
]
POPI_FULL_DESCRIPTION = ("The full-resolution POPI CT registered to itself warped by a smooth "
                         "SI field, with a preset's own counts")
POPI_FULL_TABLES = [
    values("Full-resolution POPI pair", [
        ("preset", "preset"), ("shape (z, y, x)", "shape_zyx"), ("time (s)", "time_s"),
        ("peak RSS of the child (MB)", "peak_rss_mb"),
        ("peak RSS above the loaded pair (MB)", "peak_mb_above_inputs"),
        ("EPE mean in the lungs (mm)", "epe_mean_mm"),
        ("EPE p95 in the lungs (mm)", "epe_p95_mm"), ("lung voxels", "lung_voxels"),
        ("load average (1, 5, 15 min)", "load_average_1_5_15"), ("not run", "reason"),
        ("error", "error")]),
]


class _OwnDocument(argparse.Action):
    """``--memory`` / ``--popi-full``: a check of its own, whose default ``--json`` is its own
    ``bench-results/registration-<check>.json`` (the benchmark's results are kept)."""

    def __call__(self, parser, namespace, value, option_string=None):
        setattr(namespace, self.dest, True if self.nargs == 0 else value)
        if namespace.json == RESULTS_DIR / "registration.json":
            namespace.json = RESULTS_DIR / f"registration-{self.dest.replace('_', '-')}.json"


def _arguments(ap) -> None:
    ap.add_argument("--full", action="store_true",
                    help="full phantom too, 3 repeats for peers, bigger sweep (without "
                         "--quick or --full: the quick phantom and the POPI case)")
    ap.add_argument("--no-peers", dest="peers", action="store_false",
                    help="voxlung's presets only (no SimpleITK, elastix, scikit-image)")
    ap.add_argument("--no-pareto", dest="pareto", action="store_false",
                    help="skip the sweep of voxlung's settings (its table and PNG)")
    ap.add_argument("--no-popi", dest="popi", action="store_const", const=False, default=None,
                    help="skip the POPI real-texture case")
    ap.add_argument("--memory", action=_OwnDocument, nargs=0, default=False,
                    help="only the 512x512x141 memory check (default --json "
                         "bench-results/registration-memory.json)")
    ap.add_argument("--popi-full", action=_OwnDocument, default=None, metavar="PRESET",
                    help="only the full-resolution POPI pair with PRESET's own counts "
                         "(time, peak RSS, EPE; minutes; default --json "
                         "bench-results/registration-popi-full.json)")


def main(argv=None) -> int:
    return bench_main("registration", run_benchmark, argv, description=__doc__,
                      quick_help="smoke test: the quick phantom, no POPI",
                      arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
