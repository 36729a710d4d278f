"""Phantom benchmark: generation time and peak memory of the quick and full phantoms.

Each size is built in a fresh child process (so peak memory is that of one build, not of the
benchmark): the child reports its peak RSS growth and the traced NumPy peak (tracemalloc), and
the wall time of ``make_phantom`` (median of ``--repeat`` builds in that child, after a warm-up
build that is not timed; ``--quick``: one). Also reported: the voxel count, lung volume and
the segmentation Dice against the truth labels for each size.

    python benchmarks/bench_phantom.py --json phantom.json             # quick and full
    python benchmarks/bench_phantom.py --quick --json phantom.json     # quick size only
    voxlung bench phantom --quick --json phantom.json                  # the same

No peer tools. The children build phantoms in memory only: nothing is written but the
``--json`` file and its markdown table (``phantom.md``).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import sys
import time
import traceback
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import Timing, measure, peak_rss_mb, publish, table  # noqa: E402
from _runner import main as bench_main  # noqa: E402


def _case(size: str, repeat: int, out_q) -> None:
    try:
        out_q.put(_measure_case(size, repeat))
    except Exception:  # report to the parent, never leave it waiting
        out_q.put({"size": size, "error": traceback.format_exc(limit=3)})


def _measure_case(size: str, repeat: int) -> dict:
    from voxlung.phantom import make_phantom
    from voxlung.segment import dice, segment_lungs

    rss0 = peak_rss_mb()
    tracemalloc.start()
    ph = make_phantom(size, seed=0)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_peak = peak_rss_mb() - rss0
    del ph
    if repeat >= 3:
        timing = measure(lambda: make_phantom(size, seed=0), repeat=repeat, warmup=0)
    else:  # --quick: one timed build (the traced build above was the warm-up)
        t0 = time.perf_counter()
        built = make_phantom(size, seed=0)
        timing = Timing([time.perf_counter() - t0], built)
    ph = timing.result
    seg = segment_lungs(ph.ct[ph.reference_phase], ph.grid)
    return {"size": size, "voxels": ph.grid.size, "spacing_mm": ph.grid.spacing.tolist(),
            "lungs_ml": float(ph.masks["lungs"].sum() * ph.grid.voxel_volume / 1000.0),
            **timing.as_dict(), "peak_rss_growth_mb": rss_peak,
            "traced_peak_mb": traced_peak / 2**20,
            "segment_dice": dice(seg.masks["lungs"], ph.masks["lungs"])}


def run(sizes, repeat: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    rows = []
    for size in sizes:
        q = ctx.Queue()
        p = ctx.Process(target=_case, args=(size, repeat, q))
        p.start()
        while True:
            try:
                rows.append(q.get(timeout=2.0))
                break
            except queue.Empty:
                if not p.is_alive() and q.empty():  # killed (out of memory, a signal)
                    rows.append({"size": size,
                                 "error": f"child process died (exit code {p.exitcode})"})
                    break
        p.join()
    return rows


#: the table of the markdown page (:func:`_runner.table`)
TABLES = [table("Phantom generation", "cases",
                ["size", "voxels", "median_s", "spread", "peak_rss_growth_mb", "traced_peak_mb",
                 "lungs_ml", "segment_dice", "error"])]
DESCRIPTION = __doc__.splitlines()[0]


def run_benchmark(json_path=None, *, quick: bool = False, sizes=None, repeat: int = 3) -> dict:
    """Run the benchmark and return its document; ``json_path`` (when given) is written as
    strict JSON, atomically, with the markdown table beside it. ``quick`` (a smoke test): the
    quick size only, one timed build."""
    if sizes is None:
        sizes = ["quick"] if quick else ["quick", "full"]
    if quick:
        repeat = 1
    rows = run(sizes, repeat)
    doc = publish(json_path, "phantom", {"cases": rows}, quick=quick, description=DESCRIPTION,
                  tables=TABLES)
    failed = [r for r in rows if "error" in r]
    if failed:  # recorded in the JSON; a failed build is a bug, not a result
        raise RuntimeError("phantom benchmark: " + "; ".join(
            f"{r['size']}: {r['error'].strip().splitlines()[-1]}" for r in failed))
    return doc


def _arguments(ap) -> None:
    ap.add_argument("--sizes", nargs="+", default=None, choices=["quick", "full"],
                    help="default: quick and full (quick only with --quick)")
    ap.add_argument("--repeat", type=int, default=3, help="timed builds per size (>= 3)")


def main(argv=None) -> int:
    return bench_main("phantom", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="the quick size only, one timed build (a smoke test)",
                      arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
