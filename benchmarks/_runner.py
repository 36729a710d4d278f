"""Common benchmark runner: one way to time, one way to measure memory, JSON out.

Every ``benchmarks/bench_*.py`` builds its cases with the library's factories,
times every tool — voxlung and each peer — through :func:`measure`, measures
memory through :func:`child_peak_rss` (or :func:`process_tree_peak_rss` for a
native peer), and writes one JSON document with :func:`write_json`. Ratios
(:func:`ratio`) are taken only between measurements made in the same run, and
never when a side did not converge.

Benchmark hygiene on these 2-core machines:

* timing: numba is warmed up first (``warmup`` calls, or one call of a small
  ``warmup_fn`` instance of the same case, untimed), then at least 3 repeats;
  the median is reported with min, max and the spread ``(max - min) / median``.
  :func:`measure` refuses to run under :mod:`tracemalloc` (tracing slows Python
  code several-fold and would time the tracer).
* memory: the peak resident set size of a *fresh child process* per case, as
  the growth over the RSS once the case's inputs are loaded: the child warms the
  kernels on a tiny instance, builds the inputs, resets the kernel's high-water
  mark (``/proc/self/clear_refs``), runs the case once and reads ``VmHWM``.
  This counts numba, C and BLAS allocations that :mod:`tracemalloc` misses.
* environment: a benchmark *command* may unset ``OPENBLAS_CORETYPE`` and
  ``OPENBLAS_L2_SIZE`` together for itself (see README); this module never
  changes them, it records them in :func:`machine_info`.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voxlung.io.jsonio import json_default
from voxlung.io.jsonio import write_json as _write_json_strict

#: root of the source checkout (the parent of ``benchmarks/``)
REPO_ROOT = Path(__file__).resolve().parent.parent

#: marker of the child's one-line JSON answer on stdout
_CHILD_MARK = "@@voxlung-bench-child@@"


# --------------------------------------------------------------------------- timing
@dataclass
class Timing:
    """Repeated wall-clock timings of one callable (seconds).

    Attributes
    ----------
    times : list of float
        Wall time of each timed repeat.
    phases : dict of str -> list of float
        Per-repeat phase times reported by the case (``result["phases"]``).
    results : list
        What each timed repeat returned (the last is :attr:`result`).
    warmup : str
        How the kernels were warmed up before timing.
    """

    times: list[float]
    result: Any = field(default=None, repr=False)
    phases: dict = field(default_factory=dict)
    results: list = field(default_factory=list, repr=False)
    warmup: str = ""

    @property
    def median(self) -> float:
        return float(statistics.median(self.times))

    @property
    def spread(self) -> float:
        """(max - min) / median: the noise of this measurement."""
        m = self.median
        return float((max(self.times) - min(self.times)) / m) if m > 0 else 0.0

    def phase_medians(self) -> dict:
        return {k: float(statistics.median(v)) for k, v in self.phases.items()}

    def as_dict(self) -> dict:
        out = {"median_s": self.median, "min_s": min(self.times), "max_s": max(self.times),
               "repeats": len(self.times), "spread": self.spread}
        if self.warmup:
            out["warmup"] = self.warmup
        if self.phases:
            out["phases_median_s"] = self.phase_medians()
        return out


def measure(fn: Callable[[], Any], *, repeat: int = 3, warmup: int = 1,
            warmup_fn: Callable[[], Any] | None = None, min_time: float = 0.0) -> Timing:
    """Time ``fn()`` ``max(3, repeat)`` times after untimed warm-up calls.

    Parameters
    ----------
    fn : callable
        The case. If it returns a dict with a ``"phases"`` dict (seconds per
        phase, e.g. setup and solve), the phases are collected per repeat too.
    repeat : int
        Timed repeats (at least 3 are always made).
    warmup : int
        Untimed calls before timing (of ``warmup_fn`` when given, else of ``fn``).
    warmup_fn : callable, optional
        A cheaper instance of the same case (same code paths, smaller size) used
        for the warm-up: it compiles/loads the numba kernels without paying for a
        full-size run.
    min_time : float
        If one call is shorter than this (s), each repeat loops ``fn`` long enough
        and reports the time per call (micro-benchmarks such as one matvec).

    Raises
    ------
    RuntimeError
        When called under :mod:`tracemalloc` (timings would measure the tracer).
    """
    if tracemalloc.is_tracing():
        raise RuntimeError("measure() refuses to time under tracemalloc: tracing slows "
                           "Python several-fold; stop tracemalloc first")
    w = warmup_fn or fn
    for _ in range(max(0, warmup)):
        w()
    times, results, phases = [], [], {}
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
        results.append(result)
        if isinstance(result, dict) and isinstance(result.get("phases"), dict):
            for k, v in result["phases"].items():
                if v is not None:
                    phases.setdefault(k, []).append(float(v))
    how = ("none" if warmup <= 0 else
           f"{warmup} untimed call(s) of {'a smaller instance' if warmup_fn else 'the case'}")
    return Timing(times, results[-1], phases, results, how)


def convergence(results: list[dict]) -> dict:
    """Convergence over the repeats of a case: every repeat must have converged.

    Each result carries ``result["convergence"] = {"iterations", "final_residual",
    "converged", ...}``; returns the median iterations, the worst final residual,
    and ``converged`` only if all repeats converged.
    """
    conv = [r.get("convergence") or {} for r in results if isinstance(r, dict)]
    if not conv:
        return {"converged": None, "reason": "no convergence record"}
    its = [c.get("iterations") for c in conv if c.get("iterations") is not None]
    res = [c.get("final_residual") for c in conv if c.get("final_residual") is not None]
    flags = [c.get("converged") for c in conv]
    out = {"iterations": int(statistics.median(its)) if its else None,
           "iterations_per_repeat": its,
           "final_residual": float(max(res)) if res else None,
           "converged": bool(all(f is True for f in flags)),
           "rtol": conv[-1].get("rtol")}
    return out


def ratio(num: float | None, den: float | None, *, num_converged: bool | None = True,
          den_converged: bool | None = True, what: str = "") -> dict:
    """``num / den`` as a JSON record, refused (``value: null`` + reason) when unfair.

    A ratio is refused when either side is missing or did not converge (a solver
    that stops early is not faster, it is wrong).
    """
    reasons = []
    if num is None:
        reasons.append("numerator not measured")
    if den is None:
        reasons.append("denominator not measured")
    if num_converged is not True:
        reasons.append("numerator did not converge" if num_converged is False
                       else "numerator's convergence unknown")
    if den_converged is not True:
        reasons.append("denominator did not converge" if den_converged is False
                       else "denominator's convergence unknown")
    if not reasons and not den > 0:
        reasons.append("denominator is not positive")
    out = {"what": what} if what else {}
    if reasons:
        out.update(value=None, reason="; ".join(reasons))
    else:
        out.update(value=float(num) / float(den), numerator=float(num),
                   denominator=float(den))
    return out


def target_row(target_id: str, *, measured: float | None, limit: float, unit: str,
               description: str, coverage_ok: bool = True, reason: str | None = None,
               **context) -> dict:
    """A target row ``{id, target, measured, met}``; ``met`` is null when not measurable.

    ``met`` is computed here from ``measured <= limit``; it is ``None`` (with
    ``reason``) when the value is missing or the measurement does not cover the
    target's range (e.g. the quick mode's small sizes).
    """
    row = {"id": target_id, "target": f"<= {limit:g} {unit}", "limit": limit, "unit": unit,
           "description": description, "measured": measured, **context}
    if measured is None:
        row.update(met=None, reason=reason or "not measured")
    elif not coverage_ok:
        row.update(met=None, reason=reason or "the measurement does not cover the target")
    else:
        row["met"] = bool(measured <= limit)
        if reason:
            row["note"] = reason
    return row


# --------------------------------------------------------------------------- memory
def _proc_status_kb(key: str, pid: int | str = "self") -> int | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _reset_high_water_mark() -> bool:
    """Reset this process's peak RSS (``VmHWM``) to its current RSS (Linux ≥ 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _trim_heap() -> None:
    """Return freed heap to the OS (glibc) so the baseline RSS counts live data only."""
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


#: (label, VmHWM kB, VmRSS kB) recorded by :func:`mark` inside a memory child
_MARKS: list | None = None


def mark(label: str) -> None:
    """Record the peak and current RSS at a phase boundary of a case (memory children only).

    A no-op in the benchmark process; in a memory child the phases' figures come
    back as ``memory["phases"]`` (growth over the loaded inputs), the profile of
    where the memory goes.
    """
    if _MARKS is not None:
        _MARKS.append((label, _proc_status_kb("VmHWM"), _proc_status_kb("VmRSS")))


def _resolve(qualname: str) -> Callable:
    mod, _, name = qualname.partition(":")
    return getattr(importlib.import_module(mod), name)


def _child_main() -> int:
    """Entry point of a memory child (``python -m benchmarks._runner``): spec on stdin."""
    spec = json.loads(sys.stdin.read())
    build, run = _resolve(spec["build"]), _resolve(spec["run"])
    run_kwargs = spec.get("run_kwargs") or {}
    if spec.get("warm_build_kwargs") is not None:  # compile/load kernels on a tiny instance
        run(build(**spec["warm_build_kwargs"]), **run_kwargs)
    _trim_heap()
    inputs = build(**spec["build_kwargs"])
    _trim_heap()
    rss0 = _proc_status_kb("VmRSS")
    reset = _reset_high_water_mark()
    hwm0 = _proc_status_kb("VmHWM")
    runner = importlib.import_module("benchmarks._runner")  # not __main__: the cases' copy
    runner._MARKS = []
    t0 = time.perf_counter()
    out = run(inputs, **run_kwargs)
    wall = time.perf_counter() - t0
    hwm = _proc_status_kb("VmHWM")
    marks = runner._MARKS
    runner._MARKS = None
    keep = {k: v for k, v in (out or {}).items()
            if k in ("dofs", "convergence", "phases", "active_voxels", "note")}
    answer = {"rss_inputs_kB": rss0, "hwm_kB": hwm, "hwm_reset": reset, "hwm_start_kB": hwm0,
              "wall_s": wall, "marks": marks, **keep}
    sys.stdout.write("\n" + _CHILD_MARK + json.dumps(answer, default=json_default) + "\n")
    sys.stdout.flush()
    return 0


def child_env() -> dict:
    """Environment of benchmark children: this one, with the checkout importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + (
        [env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def child_peak_rss(build: str, build_kwargs: dict, run: str, *, run_kwargs: dict | None = None,
                   warm_build_kwargs: dict | None = None, timeout_s: float = 1800) -> dict:
    """Peak RSS growth of one case in a fresh child process.

    The child (``python -m benchmarks._runner``, working directory a temporary
    folder so nothing lands in the checkout) imports ``build`` and ``run``
    (``"module:function"``), optionally runs ``run(build(**warm_build_kwargs))``
    to compile/load the kernels, builds ``inputs = build(**build_kwargs)``,
    records its RSS, resets its high-water mark, calls ``run(inputs, **run_kwargs)``
    once and reads the new peak.

    Returns
    -------
    dict
        ``peak_rss_growth_MB`` (peak minus RSS with the inputs loaded),
        ``inputs_rss_MB``, ``bytes_per_dof`` (growth / ``dofs`` when the case
        reports its DOF count), ``method``, and what the case reported (``dofs``,
        ``convergence``); or ``{"error": ...}`` when the child failed.
    """
    spec = {"build": build, "build_kwargs": build_kwargs, "run": run,
            "run_kwargs": run_kwargs or {}, "warm_build_kwargs": warm_build_kwargs}
    with tempfile.TemporaryDirectory(prefix="voxlung_bench_child_") as tmp:
        try:
            proc = subprocess.run([sys.executable, "-m", "benchmarks._runner"],
                                  input=json.dumps(spec, default=json_default), text=True,
                                  capture_output=True, cwd=tmp, env=child_env(),
                                  timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            return {"error": f"memory child exceeded {timeout_s:g} s"}
    line = next((ln for ln in proc.stdout.splitlines()[::-1] if ln.startswith(_CHILD_MARK)),
                None)
    if proc.returncode != 0 or line is None:
        return {"error": f"memory child failed (exit {proc.returncode}): "
                         f"{(proc.stderr or proc.stdout)[-1500:]}"}
    a = json.loads(line[len(_CHILD_MARK):])
    if a.get("rss_inputs_kB") is None or a.get("hwm_kB") is None:
        return {"error": "no /proc/self/status on this system: memory not measured"}
    base = a["rss_inputs_kB"] if a["hwm_reset"] else 0
    growth_mb = (a["hwm_kB"] - base) / 1024.0
    out = {"peak_rss_growth_MB": growth_mb, "inputs_rss_MB": a["rss_inputs_kB"] / 1024.0,
           "peak_rss_MB": a["hwm_kB"] / 1024.0,
           "method": ("fresh child process: VmHWM after a high-water-mark reset with the "
                      "inputs loaded, minus VmRSS at that point (kernels warmed on a tiny "
                      "instance first)") if a["hwm_reset"] else
                     ("fresh child process: VmHWM since process start (reset unavailable): "
                      "includes imports and input building"),
           "child_wall_s": a.get("wall_s")}
    for k in ("dofs", "convergence", "active_voxels", "note"):
        if k in a:
            out[k] = a[k]
    if a.get("marks") and a["hwm_reset"]:
        out["phases"] = {lab: {"peak_growth_MB": (h - base) / 1024.0,
                               "rss_growth_MB": (r - base) / 1024.0}
                         for lab, h, r in a["marks"] if h is not None and r is not None}
    if a.get("dofs"):
        out["bytes_per_dof"] = growth_mb * 2**20 / a["dofs"]
    return out


def probe_inputs(mb: float) -> np.ndarray:
    """Calibration input of :func:`child_peak_rss`: ``mb`` MB of touched memory."""
    return np.ones(int(mb * 2**20) // 8)


def probe_run(inputs: np.ndarray, *, mb: float) -> dict:
    """Calibration case: allocates and touches ``mb`` MB more, then frees it."""
    extra = np.ones(int(mb * 2**20) // 8)
    s = float(extra[::4096].sum() + inputs[::4096].sum())
    del extra
    return {"dofs": int(mb * 2**20) // 8, "note": f"checksum {s:g}"}


def memory_method_check(mb: float = 64.0) -> dict:
    """Run :func:`child_peak_rss` on a case that allocates exactly ``mb`` MB over inputs
    of ``2 mb`` MB: the measured growth should be ``mb`` (and not count the inputs)."""
    m = child_peak_rss("benchmarks._runner:probe_inputs", {"mb": 2 * mb},
                       "benchmarks._runner:probe_run", run_kwargs={"mb": mb})
    if "error" in m:
        return m
    return {"allocated_MB": mb, "inputs_MB": 2 * mb, "measured_growth_MB":
            m["peak_rss_growth_MB"], "relative_error": m["peak_rss_growth_MB"] / mb - 1.0,
            "method": m["method"]}


def process_tree_peak_rss(proc: subprocess.Popen, *, exe_name: str | None = None,
                          interval_s: float = 0.02, timeout_s: float | None = None) -> dict:
    """Wait for ``proc`` while sampling the peak RSS of it and its descendants.

    Every ``interval_s`` the ``VmHWM`` (each process's own peak RSS) of every
    process in the tree is read; a process's last sample is its peak up to that
    moment. Returns the sum over the processes whose name is ``exe_name`` (all
    when None) — an upper bound of their simultaneous total — and the count.
    Used for native peers (MPI ranks), whose ``ru_maxrss`` would include the
    forking Python parent's size.
    """
    import psutil

    t0 = time.perf_counter()
    peaks: dict[int, int] = {}
    names: dict[int, str] = {}
    root = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            tree = [root] + root.children(recursive=True)
        except psutil.Error:
            tree = []
        for p in tree:
            kb = _proc_status_kb("VmHWM", p.pid)
            if kb is not None:
                peaks[p.pid] = max(peaks.get(p.pid, 0), kb)
                if p.pid not in names:
                    try:
                        names[p.pid] = p.name()
                    except psutil.Error:
                        names[p.pid] = "?"
        if timeout_s is not None and time.perf_counter() - t0 > timeout_s:
            break
        time.sleep(interval_s)
    sel = [pid for pid in peaks if exe_name is None or names.get(pid, "").startswith(
        exe_name[:15])]
    return {"peak_rss_MB": sum(peaks[p] for p in sel) / 1024.0, "processes": len(sel),
            "method": f"sum over {len(sel)} process(es) of their VmHWM sampled every "
                      f"{interval_s * 1000:.0f} ms until exit (an upper bound of the "
                      "simultaneous total)"}


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB (includes everything before)."""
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


# --------------------------------------------------------------------------- output
def machine_info() -> dict:
    import numba

    info = {"python": sys.version.split()[0], "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
            "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE")}
    try:
        info["load_average_1_5_15"] = list(os.getloadavg())
    except OSError:  # pragma: no cover
        pass
    try:
        from threadpoolctl import threadpool_info

        info["blas"] = [{k: d.get(k) for k in ("internal_api", "version", "architecture",
                                                 "num_threads")} for d in threadpool_info()]
    except ImportError:
        pass
    return info


def write_json(path: str | Path | None, name: str, results: dict, *,
               strict: bool = False) -> dict:
    """Write ``{"benchmark": name, "machine": ..., "results": results}`` to ``path``.

    Written atomically. ``strict=True`` goes through the library's strict writer,
    which refuses NaN/inf (naming where) instead of writing invalid JSON.
    """
    doc = {"benchmark": name, "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "machine": machine_info(), "results": results}
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if strict:
            _write_json_strict(path, doc, what=f"{name} benchmark result")
        else:
            from voxlung.io.atomic import write_text_atomic

            write_text_atomic(path, json.dumps(doc, indent=2, default=json_default) + "\n")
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
    if v is None:
        return "-"
    return str(v)


if __name__ == "__main__":
    sys.exit(_child_main())
