"""Common benchmark runner: warm-up, repeats, medians, peak memory, JSON out.

Every ``benchmarks/bench_*.py`` builds its cases with the library's factories
and times them through :func:`measure`, then writes one JSON document with
:func:`write_json`. Ratios are always taken between measurements made in the
same process (same run), never against numbers from another day.

Benchmark hygiene on these 2-core machines: warm numba up first (``warmup``
calls are not timed), take the median of at least 3 repeats, and report the
spread. A benchmark *command* may unset OPENBLAS_CORETYPE and
OPENBLAS_L2_SIZE for itself (see README); this module never changes them.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxlung.io.jsonio import json_default  # one JSON encoder for numpy


@dataclass
class Timing:
    """Repeated wall-clock timings of one callable (seconds)."""

    times: list[float]
    result: Any = field(default=None, repr=False)

    @property
    def median(self) -> float:
        return float(statistics.median(self.times))

    @property
    def spread(self) -> float:
        """(max - min) / median: the noise of this measurement."""
        m = self.median
        return float((max(self.times) - min(self.times)) / m) if m > 0 else 0.0

    def as_dict(self) -> dict:
        return {"median_s": self.median, "min_s": min(self.times), "max_s": max(self.times),
                "repeats": len(self.times), "spread": self.spread}


def measure(fn: Callable[[], Any], *, repeat: int = 3, warmup: int = 1,
            min_time: float = 0.0) -> Timing:
    """Time ``fn()`` ``repeat`` times after ``warmup`` untimed calls.

    If one call is shorter than ``min_time`` seconds, each repeat runs ``fn``
    in a loop long enough and reports the time per call.
    """
    result = None
    for _ in range(warmup):
        result = fn()
    times = []
    for _ in range(max(3, repeat)):
        n = 0
        t0 = time.perf_counter()
        while True:
            result = fn()
            n += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time:
                break
        times.append(elapsed / n)
    return Timing(times, result)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB."""
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20
    except ImportError:  # pragma: no cover - Windows
        import psutil

        return psutil.Process().memory_info().peak_wset / 2**20


def current_rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def machine_info() -> dict:
    import numba

    info = {"python": sys.version.split()[0], "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
            "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE")}
    try:
        from threadpoolctl import threadpool_info

        info["blas"] = [{k: d.get(k) for k in ("internal_api", "version", "architecture",
                                                 "num_threads")} for d in threadpool_info()]
    except ImportError:
        pass
    return info


def write_json(path: str | Path | None, name: str, results: dict) -> dict:
    """Write ``{"benchmark": name, "machine": ..., "results": results}`` to ``path``."""
    doc = {"benchmark": name, "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "machine": machine_info(), "results": results}
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=2, default=json_default), encoding="utf-8")
    return doc


def print_table(rows: list[dict], columns: list[str], *, file=None) -> None:
    """Print ``rows`` as a fixed-width text table with the given columns."""
    file = file or sys.stdout
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c)
              for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)), file=file)
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)), file=file)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if (abs(v) < 1e-2 or abs(v) >= 1e4) and v != 0 else f"{v:.3f}"
    return str(v)
