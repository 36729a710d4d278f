"""``voxlung bench NAME --json FILE``: run a benchmark of the source checkout.

Benchmarks live in ``benchmarks/bench_*.py`` beside the package (they compare
against peer tools of the optional ``bench`` extra, which the library never
imports), so this command needs a source checkout (an editable install). Each
defines ``run_benchmark(json_path, *, quick)``; ``--quick`` is its smoke-test
size. A peer that is not installed is skipped and recorded as unavailable in the
JSON. The ``--json`` location is checked before the benchmark starts; a benchmark
writes only that file and figures beside it (its peers run in temporary folders).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from voxlung.errors import InputError
from voxlung.io.outputs import check_output_file

BENCHMARKS = {"solver": "bench_solver.py", "registration": "bench_registration.py",
              "phantom": "bench_phantom.py", "scenes": "bench_scenes.py",
              "fusion": "bench_fusion.py", "poro": "bench_poro.py",
              "inverse": "bench_inverse.py", "nonlinear": "bench_nonlinear.py",
              "registration-eval": "registration_eval.py",
              "static-memory": "bench_static_memory.py",
              "inclusions": "bench_inclusions.py",
              "uncertainty": "bench_uncertainty.py",
              "image-inverse": "bench_image_inverse.py",
              "demo-scenes": "bench_demo_scenes.py",
              "gravity-reference": "bench_gravity_reference.py"}


#: ``voxlung bench --help`` (plain text; the module docstring is the Sphinx page)
DESCRIPTION = """\
Run a benchmark of the source checkout and write its JSON report.

Benchmarks live in benchmarks/bench_*.py beside the package (they compare against peer
tools of the optional "bench" extra, which the library never imports), so this command
needs a source checkout (an editable install). --quick is the benchmark's smoke-test size.
A peer that is not installed is skipped and recorded as unavailable in the JSON. The
--json location is checked before the benchmark starts; a benchmark writes only that file
and figures beside it.
"""


def benchmarks_dir() -> Path:
    """The checkout's ``benchmarks/`` folder; :class:`InputError` if this is no checkout."""
    d = Path(__file__).resolve().parents[2] / "benchmarks"
    if not (d / "_runner.py").is_file():
        raise InputError("the benchmarks ship with the source checkout, not with an installed "
                         "wheel: clone the repository and `pip install -e .[bench]`")
    return d


def load_benchmark(name: str):
    """Import ``benchmarks/bench_<name>.py`` as a module."""
    if name not in BENCHMARKS:
        raise InputError(f"unknown benchmark {name!r}; choose one of {sorted(BENCHMARKS)}")
    d = benchmarks_dir()
    root = str(d.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    # under its real dotted name, registered: a child process started with "spawn" (the phantom
    # benchmark) unpickles its target function by importing this name again
    modname = f"benchmarks.{Path(BENCHMARKS[name]).stem}"
    spec = importlib.util.spec_from_file_location(modname, d / BENCHMARKS[name])
    module = importlib.util.module_from_spec(spec)
    sys.modules[modname] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[modname]
        raise
    return module


def _run(args) -> int:
    out = check_output_file(args.json, what="bench --json report")  # before the benchmark runs
    module = load_benchmark(args.name)
    module.run_benchmark(out, quick=args.quick)
    print(f"wrote {out}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark (source checkout) and write JSON",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=sorted(BENCHMARKS), metavar="NAME",
                   help="the benchmark: " + ", ".join(sorted(BENCHMARKS)))
    p.add_argument("--json", required=True, help="output JSON file")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    p.set_defaults(func=_run)
