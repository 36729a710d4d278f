"""Smoke test of the inverse benchmark's quick mode (no wall-clock assertions)."""

from __future__ import annotations

import json

from voxlung.cli.bench import load_benchmark


def _load():
    """``benchmarks/bench_inverse.py``, imported as ``voxlung bench inverse`` imports it."""
    return load_benchmark("inverse")


def test_quick_benchmark_writes_complete_json(tmp_path):
    """``main(['--json', F, '--quick'])`` writes strict JSON: the sweep's rows (grid,
    iterations, parameters, median error, time), finer grids with more parameters, the voxel
    grid at least as accurate as regions alone, and the phantom targets left unmeasured."""
    out = tmp_path / "inverse.json"
    assert _load().main(["--json", str(out), "--quick"]) == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["benchmark"] == "inverse" and doc["quick"] is True
    md = out.with_suffix(".md").read_text(encoding="utf-8")  # its table, beside the JSON
    assert md.startswith("# inverse benchmark") and "\n|---" in md
    rows = doc["results"]["sweep"]["rows"]
    assert {r["grid"] for r in rows} == {"regions", "regions+blocks4", "regions+blocks4+voxels"}
    for r in rows:
        assert r["time_repeats"] >= 3 and r["time_median_s"] > 0 and r["median_error"] >= 0
    by = {(r["grid"], r["maxiter"]): r for r in rows}
    assert by[("regions", 10)]["parameters"] < by[("regions+blocks4", 10)]["parameters"] < \
        by[("regions+blocks4+voxels", 10)]["parameters"]
    assert by[("regions+blocks4+voxels", 10)]["median_error"] < by[("regions", 10)]["median_error"]
    assert all(t["met"] is None for t in doc["results"]["targets"])


def test_registered_as_voxlung_bench_inverse():
    from voxlung.cli.bench import BENCHMARKS

    assert BENCHMARKS["inverse"] == "bench_inverse.py"
