"""Common benchmark runner: one way to time, one way to measure memory, JSON out.

Every ``benchmarks/bench_*.py`` builds its cases with the library's factories,
times every tool — voxlung and each peer — through :func:`measure`, measures
memory through :func:`child_peak_rss` (or :func:`process_tree_peak_rss` for a
native peer), and hands its results to :func:`publish`: one JSON document and,
beside it, the markdown page :func:`markdown` makes of it (machine, date,
command, then the tables the benchmark declares with :func:`table` and
:func:`values`). Its command line is :func:`main`, the one driver of every
``bench_*.py`` (``--json`` defaults to the git-ignored ``bench-results/``).
Ratios (:func:`ratio`) are taken only between measurements made in the same
run, and never when a side did not converge. The documentation's benchmark
pages are :func:`markdown` of small committed snapshots (:func:`trim`,
``benchmarks/snapshot.py``).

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

import argparse
import gc
import importlib
import json
import os
import platform
import shlex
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

#: where a benchmark writes when given no ``--json`` (git-ignored: results stay out of git)
RESULTS_DIR = REPO_ROOT / "bench-results"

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


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[dict, Any]:
    """Time ``fn()`` ``max(1, repeat)`` times, no warm-up: for cases of seconds or more.

    Returns
    -------
    (dict, object)
        :meth:`Timing.as_dict` of the wall times (median, min, max, repeats, spread) and
        what the last call returned.
    """
    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return Timing(times).as_dict(), out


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


def command_line() -> str:
    """The command that runs this process, as typed (:data:`sys.orig_argv`).

    The interpreter by its name (``python3``), a script by its path relative to the
    working folder or the checkout, and the console script ``voxlung`` as ``voxlung ...``.
    Environment variables set on the command line are not seen.
    """
    argv = list(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv])
    words = [Path(argv[0]).name, *argv[1:]]
    if len(words) > 1 and Path(words[1]).name == "voxlung":
        return shlex.join(["voxlung", *words[2:]])
    if len(words) > 1 and words[1].endswith(".py"):
        words[1] = _shown(Path(words[1]))
    return shlex.join(words)


def _shown(path: Path) -> str:
    for base in (Path.cwd(), REPO_ROOT):
        try:
            return path.resolve().relative_to(base.resolve()).as_posix()
        except ValueError:
            continue
    return str(path)


def document(name: str, results: dict, *, quick: bool | None = None,
             description: str | None = None, tables: list[dict] | None = None) -> dict:
    """The benchmark's JSON document: name, date, command, machine, mode, results, tables.

    Parameters
    ----------
    name : str
        The benchmark (``"fusion"``, ...).
    results : dict
        What it measured.
    quick : bool, optional
        The smoke-test mode (recorded when given).
    description : str, optional
        One line saying what the benchmark measures (the markdown page's first line).
    tables : list of dict, optional
        The tables of its markdown page (:func:`table`, :func:`values`).
    """
    doc = {"benchmark": name, "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "command": command_line(), "machine": machine_info()}
    if quick is not None:
        doc["quick"] = bool(quick)
    if description:
        doc["description"] = description
    doc["results"] = results
    if tables:
        doc["tables"] = list(tables)
    return doc


def write_json(path: str | Path | None, name: str, results: dict, *,
               strict: bool = False) -> dict:
    """Write ``{"benchmark": name, "machine": ..., "results": results}`` to ``path``.

    Written atomically. ``strict=True`` goes through the library's strict writer,
    which refuses NaN/inf (naming where) instead of writing invalid JSON.
    """
    doc = document(name, results)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if strict:
            _write_json_strict(path, doc, what=f"{name} benchmark result")
        else:
            from voxlung.io.atomic import write_text_atomic

            write_text_atomic(path, json.dumps(doc, indent=2, default=json_default) + "\n")
    return doc


def markdown_path(json_path: str | Path) -> Path:
    """The markdown page written beside a benchmark's JSON: ``x.json`` → ``x.md``."""
    return Path(json_path).with_suffix(".md")


def write_outputs(path: str | Path, doc: dict) -> tuple[Path, Path]:
    """Write ``doc`` as strict JSON to ``path`` (atomically) and :func:`markdown` beside it."""
    from voxlung.io.atomic import write_text_atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_json_strict(path, doc, what=f"{doc.get('benchmark', '?')} benchmark result")
    md = markdown_path(path)
    write_text_atomic(md, markdown(doc))
    return path, md


def publish(path: str | Path | None, name: str, results: dict, *, quick: bool | None = None,
            description: str | None = None, tables: list[dict] | None = None,
            echo: bool = True) -> dict:
    """End of every benchmark: its document, printed as tables and written as JSON + markdown.

    Parameters
    ----------
    path : path or None
        The JSON file (nothing is written when None); the markdown page goes beside it
        (:func:`markdown_path`).
    name, results, quick, description, tables
        As :func:`document`.
    echo : bool
        Print the tables to standard output (:func:`print_tables`).

    Returns
    -------
    dict
        The document.
    """
    doc = document(name, results, quick=quick, description=description, tables=tables)
    if echo:
        print_tables(doc)
    if path is not None:
        write_outputs(path, doc)
    return doc


def main(name: str, run_benchmark: Callable[..., dict], argv: list[str] | None = None, *,
         description: str, quick_help: str,
         arguments: Callable[[argparse.ArgumentParser], None] | None = None,
         after: Callable[[dict], None] | None = None) -> int:
    """The command line of every ``benchmarks/bench_*.py``: parse, run, write, report.

    Every benchmark takes ``--json FILE`` (default ``bench-results/<name>.json`` in the
    checkout, git-ignored; the markdown page goes beside it) and ``--quick`` (its smoke
    test); ``arguments`` adds its own options, whose ``dest`` names are keywords of
    ``run_benchmark(json_path, *, quick, **options)``.

    Parameters
    ----------
    name : str
        The benchmark.
    run_benchmark : callable
        ``run_benchmark(json_path, *, quick, **options) -> document``.
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    description : str
        The ``--help`` text.
    quick_help : str
        What ``--quick`` does.
    arguments : callable, optional
        Adds the benchmark's own options to the parser.
    after : callable, optional
        Called with the document once written (a printed summary).

    Returns
    -------
    int
        The exit status (0).
    """
    ap = argparse.ArgumentParser(description=description,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    default = RESULTS_DIR / f"{name}.json"
    ap.add_argument("--json", type=Path, default=default,
                    help=f"write the results here, and the markdown table beside it "
                         f"(default: {default.relative_to(REPO_ROOT)} in the checkout)")
    ap.add_argument("--quick", action="store_true", help=quick_help)
    if arguments is not None:
        arguments(ap)
    options = vars(ap.parse_args(argv))
    path, quick = options.pop("json"), options.pop("quick")
    doc = run_benchmark(path, quick=quick, **options)
    if after is not None:
        after(doc)
    print(f"wrote {path} and {markdown_path(path)}")
    return 0


# --------------------------------------------------------------------------- tables
def table(title: str, rows: str, columns: list, *, key: str | None = None,
          note: str | None = None) -> dict:
    """A table of a benchmark's markdown page: rows at a path of its results.

    Parameters
    ----------
    title : str
        The table's heading.
    rows : str
        Dotted path in ``results`` (``"sweep.rows"``) of a list of dicts (one row each)
        or of a dict of dicts (one row per key; non-dict values are passed over).
    columns : list
        Each a path inside a row (``"error.median"``; also the header), or
        ``(header, path)``, or ``(header, path, format)`` with a format spec (``".1%"``);
        without one, numbers are rounded by :func:`format_cell`.
    key : str, optional
        For a dict of dicts: the header of the column holding the keys (first column).
    note : str, optional
        A line printed under the table.
    """
    cols = [_column(c) for c in columns]
    if key is not None:
        cols.insert(0, [key, None, None])
    out = {"title": title, "rows": rows, "columns": cols}
    if note:
        out["note"] = note
    return out


def values(title: str, items: list, *, note: str | None = None) -> dict:
    """A two-column table (quantity, value) of single results, e.g. a target.

    ``items`` as the ``columns`` of :func:`table`, paths in ``results``.
    """
    out = {"title": title, "values": [_column(c) for c in items]}
    if note:
        out["note"] = note
    return out


def _column(c) -> list:
    if isinstance(c, str):
        return [c, c, None]
    c = list(c)
    return [c[0], c[1], c[2] if len(c) > 2 else None]


def _keys(obj, path: str) -> list | None:
    """The key sequence of dotted ``path`` in ``obj`` (a key may hold dots: ``"Tv_0.05"``)."""
    if path == "":
        return []
    if isinstance(obj, dict) and path in obj:
        return [path]
    head, dot, rest = path.partition(".")
    if not dot or not isinstance(obj, dict) or head not in obj:
        return None
    tail = _keys(obj[head], rest)
    return None if tail is None else [head, *tail]


def resolve(obj, path: str, default=None):
    """The value at dotted ``path`` in nested dicts ``obj``, or ``default``."""
    keys = _keys(obj, path)
    if keys is None:
        return default
    for k in keys:
        obj = obj[k]
    return obj


def format_cell(v, fmt: str | None = None) -> str:
    """One table cell: ``fmt`` (a format spec) for a number when given; else a float to 3
    significant figures (``0.123``, ``34.7``, ``0.00123``, ``1.23e+07``), all the digits
    before the point from 100 to 10⁶ (``2390``); ``-`` for missing, ``yes``/``no``, a
    two-number list as a range ``lo – hi``."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float, np.integer, np.floating)) and fmt:
        return format(v, fmt)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return f"{v:.0f}" if 100 <= abs(v) < 1e6 else f"{v:.3g}"
    if isinstance(v, (list, tuple)):
        parts = [format_cell(x, fmt) for x in v]
        return " – ".join(parts) if len(parts) == 2 else ", ".join(parts)
    if isinstance(v, dict):
        return ", ".join(f"{k} {format_cell(x, fmt)}" for k, x in v.items())
    return str(v)


def _rendered(doc: dict) -> list[dict]:
    """The tables of ``doc`` as text cells: ``{title, headers, cells, numeric, note}``.

    A table whose rows are missing is left out; one whose section was skipped (a dict with
    ``skipped`` or ``reason`` and no rows) says why in its note.
    """
    results = doc.get("results") or {}
    out = []
    for spec in doc.get("tables") or []:
        if "values" in spec:
            items = [(h, resolve(results, p), f) for h, p, f in spec["values"]]
            items = [(h, v, f) for h, v, f in items if v is not None]
            if not items:
                continue
            raw = [[h, v] for h, v, _ in items]
            cells = [[h, format_cell(v, f)] for h, v, f in items]
            out.append({"title": spec["title"], "headers": ["quantity", "value"],
                        "cells": cells, "numeric": [False, _numeric([r[1] for r in raw])],
                        "note": spec.get("note")})
            continue
        rows = _rows(results, spec)
        cols = spec["columns"]
        if not rows:
            why = _why_not(results, spec["rows"])
            if why:
                out.append({"title": spec["title"], "headers": [], "cells": [], "numeric": [],
                            "note": f"not run: {why[1]}"})
            continue
        raw = [[k if p is None else resolve(r, p) for _, p, _ in cols] for k, r in rows]
        cells = [[format_cell(v, c[2]) for v, c in zip(row, cols, strict=True)] for row in raw]
        out.append({"title": spec["title"], "headers": [c[0] for c in cols], "cells": cells,
                    "numeric": [_numeric([row[i] for row in raw]) for i in range(len(cols))],
                    "note": spec.get("note")})
    return out


def _rows(results: dict, spec: dict) -> list[tuple]:
    """``(key or None, row dict)`` of a :func:`table`: a list's dicts, or a dict's dict
    values when the table has a key column."""
    src = resolve(results, spec["rows"])
    if isinstance(src, list):
        return [(None, r) for r in src if isinstance(r, dict)]
    if isinstance(src, dict) and spec["columns"] and spec["columns"][0][1] is None:
        return [(k, r) for k, r in src.items() if isinstance(r, dict)]
    return []


def _why_not(results: dict, path: str) -> tuple[list, str] | None:
    """Why the rows at ``path`` are missing: ``(key path, reason)`` of the nearest enclosing
    section that says ``skipped`` or ``reason``, or None."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        keys = _keys(results, ".".join(parts[:i]))
        obj = resolve(results, ".".join(parts[:i]))
        if keys is not None and isinstance(obj, dict):
            for k in ("skipped", "reason"):
                if isinstance(obj.get(k), str):
                    return [*keys, k], obj[k]
    return None


def _numeric(vals) -> bool:
    have = [v for v in vals if v is not None]
    return bool(have) and all(isinstance(v, (int, float, np.integer, np.floating))
                              and not isinstance(v, bool) for v in have)


def _md_cell(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("*", "\\*").replace(
        "\n", " ")


def _machine_line(m: dict) -> str:
    parts = [m.get("platform") or "?"]
    if m.get("cpu_count"):
        parts.append(f"{m['cpu_count']} CPUs")
    for label, k in (("Python", "python"), ("NumPy", "numpy"), ("numba", "numba")):
        if m.get(k):
            parts.append(f"{label} {m[k]}")
    if m.get("numba") and m.get("numba_threads"):
        n = m["numba_threads"]
        parts[-1] += f" ({n} thread{'s' if n != 1 else ''})"
    if m.get("load_average_1_5_15"):
        parts.append("load average " + " / ".join(f"{x:.1f}" for x in
                                                   m["load_average_1_5_15"]))
    return ", ".join(parts)


def markdown(doc: dict, *, intro: str | None = None) -> str:
    """A benchmark's JSON document as a markdown page: machine, date, command, tables.

    Parameters
    ----------
    doc : dict
        What :func:`publish` writes (or a :func:`trim` snapshot of it).
    intro : str, optional
        A paragraph placed under the page's heading.

    Returns
    -------
    str
        ``# <name> benchmark``, the description, a list of date, machine, command and
        mode, then one ``##`` section per table of ``doc["tables"]``: numbers rounded
        (:func:`format_cell`), numeric columns right-aligned.
    """
    name = doc.get("benchmark", "?")
    lines = [f"# {name} benchmark", ""]
    if doc.get("description"):
        lines += [doc["description"], ""]
    if intro:
        lines += [intro.strip(), ""]
    command = doc.get("command")
    meta = [("date", doc.get("date")),
            ("machine", _md_cell(_machine_line(doc.get("machine") or {}))),
            ("command", f"`{command}`" if command else None),
            ("mode", {True: "quick", False: "full"}.get(doc.get("quick")))]
    lines += [f"- {k}: {v}" for k, v in meta if v]
    tables = _rendered(doc)
    if not doc.get("tables"):
        lines += ["", "This benchmark declares no tables: its figures are in the JSON."]
    for t in tables:
        lines += ["", f"## {t['title']}", ""]
        if t["headers"]:
            lines.append("| " + " | ".join(_md_cell(h) for h in t["headers"]) + " |")
            lines.append("|" + "|".join("---:" if n else "---" for n in t["numeric"]) + "|")
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in t["cells"]]
        if t["note"]:
            if t["headers"]:
                lines.append("")
            lines.append(_md_cell(t["note"]))
    return "\n".join(lines) + "\n"


def print_tables(doc: dict, *, file=None) -> None:
    """Print the tables of ``doc`` (as :func:`markdown` renders them) as fixed-width text."""
    file = file or sys.stdout
    for t in _rendered(doc):
        print(f"\n{t['title']}", file=file)
        if t["headers"]:
            _print_cells(t["headers"], t["cells"], file)
        if t["note"]:
            print(t["note"], file=file)


def trim(doc: dict) -> dict:
    """A snapshot of ``doc``: its metadata and only the results its tables show.

    The documentation commits such snapshots (``docs/benchmarks/data/``); :func:`markdown`
    renders a snapshot exactly as it renders the full document.
    """
    results = doc.get("results") or {}
    kept: dict = {}
    for spec in doc.get("tables") or []:
        if "values" in spec:
            for _, p, _ in spec["values"]:
                _copy(results, kept, p)
            continue
        rows = _rows(results, spec)
        if not rows:
            why = _why_not(results, spec["rows"])
            if why:
                _put(kept, *why)
            continue
        keys = _keys(results, spec["rows"])
        paths = [p for _, p, _ in spec["columns"] if p is not None]
        new: list | dict
        if rows[0][0] is None:
            new = [_subset(r, paths) for _, r in rows]
        else:
            new = {k: _subset(r, paths) for k, r in rows}
        old = resolve(kept, spec["rows"]) if _keys(kept, spec["rows"]) else None
        if isinstance(old, list) and len(old) == len(new):
            new = [_merge(a, b) for a, b in zip(old, new, strict=True)]
        elif isinstance(old, dict):
            new = {k: _merge(old.get(k, {}), v) for k, v in new.items()}
        _put(kept, keys, new)
    out = {k: v for k, v in doc.items() if k not in ("results",)}
    out["results"] = kept
    return out


def _subset(row: dict, paths: list[str]) -> dict:
    out: dict = {}
    for p in paths:
        _copy(row, out, p)
    return out


def _copy(src: dict, dst: dict, path: str) -> None:
    keys = _keys(src, path)
    if keys is not None:
        v = src
        for k in keys:
            v = v[k]
        _put(dst, keys, v)


def _put(dst: dict, keys: list, value) -> None:
    for k in keys[:-1]:
        dst = dst.setdefault(k, {})
    if isinstance(value, dict) and isinstance(dst.get(keys[-1]), dict):
        dst[keys[-1]] = _merge(dst[keys[-1]], value)
    else:
        dst[keys[-1]] = value


def _merge(a, b):
    if isinstance(a, dict) and isinstance(b, dict):
        out = dict(a)
        for k, v in b.items():
            out[k] = _merge(out[k], v) if k in out else v
        return out
    return b


def print_table(rows: list[dict], columns: list[str], *, file=None) -> None:
    """Print ``rows`` as a fixed-width text table with the given columns."""
    _print_cells(columns, [[format_cell(r.get(c)) if c in r else "" for c in columns]
                           for r in rows], file or sys.stdout)


def _print_cells(headers: list[str], cells: list[list[str]], file) -> None:
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c)
              for i, c in enumerate(headers)]
    print("  ".join(c.rjust(w) for c, w in zip(headers, widths, strict=True)), file=file)
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)), file=file)


if __name__ == "__main__":
    sys.exit(_child_main())
