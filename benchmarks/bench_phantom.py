"""Phantom benchmark: generation time and peak memory of the quick and full phantoms.

Each size is built in a fresh child process (so peak memory is that of one build, not of the
benchmark): the child reports its peak RSS growth and the traced NumPy peak (tracemalloc), and
the wall time of ``make_phantom`` (median of ``--repeat`` builds in that child, after a warm-up
build that is not timed). Also reported: the voxel count, lung volume and the segmentation
Dice against the truth labels for each size.

    python benchmarks/bench_phantom.py --json phantom.json             # quick and full
    python benchmarks/bench_phantom.py --sizes quick --repeat 3
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import measure, peak_rss_mb, print_table, write_json  # noqa: E402


def _case(size: str, repeat: int, queue) -> None:
    from voxlung.phantom import make_phantom
    from voxlung.segment import dice, segment_lungs

    rss0 = peak_rss_mb()
    tracemalloc.start()
    ph = make_phantom(size, seed=0)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_peak = peak_rss_mb() - rss0
    del ph
    timing = measure(lambda: make_phantom(size, seed=0), repeat=repeat, warmup=0)
    ph = timing.result
    seg = segment_lungs(ph.ct[ph.reference_phase], ph.grid)
    queue.put({"size": size, "voxels": ph.grid.size, "spacing_mm": ph.grid.spacing.tolist(),
               "lungs_ml": float(ph.masks["lungs"].sum() * ph.grid.voxel_volume / 1000.0),
               **timing.as_dict(), "peak_rss_growth_mb": rss_peak,
               "traced_peak_mb": traced_peak / 2**20,
               "segment_dice": dice(seg.masks["lungs"], ph.masks["lungs"])})


def run(sizes, repeat: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    rows = []
    for size in sizes:
        q = ctx.Queue()
        p = ctx.Process(target=_case, args=(size, repeat, q))
        p.start()
        rows.append(q.get())
        p.join()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["quick", "full"], choices=["quick", "full"])
    ap.add_argument("--repeat", type=int, default=3, help="timed builds per size (>= 3)")
    ap.add_argument("--json", type=Path, default=None, help="write results here")
    a = ap.parse_args(argv)
    rows = run(a.sizes, a.repeat)
    print_table(rows, ["size", "voxels", "median_s", "spread", "peak_rss_growth_mb",
                       "traced_peak_mb", "lungs_ml", "segment_dice"])
    write_json(a.json, "phantom", {"cases": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
