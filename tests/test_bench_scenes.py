"""The scenes benchmark's quick mode runs and writes every section (no timing assertions).

Run in its own process from an empty working folder with a relative ``--json`` path, as a
user runs it: nothing but that JSON and its markdown table may appear in the folder (run
folders go to a temporary directory).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_scenes.py"


def test_scenes_benchmark_quick_writes_every_section(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--repeat", "1",
                           "--json", "x.json"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, encoding="utf-8", errors="replace", timeout=1800)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert sorted(os.listdir(tmp_path)) == ["x.json", "x.md"]  # + its table
    doc = json.loads((tmp_path / "x.json").read_text(encoding="utf-8"))
    assert doc["benchmark"] == "scenes"
    assert {"date", "machine", "results"} <= set(doc)
    r = doc["results"]
    assert {"config", "effect_sets", "superposition_vs_stepping", "accuracy", "popi",
            "targets", "total_s"} <= set(r)
    assert r["config"]["quick"] is True
    assert r["popi"] == {"skipped": "quick mode"}

    sets = r["effect_sets"]["sets"]
    assert sets["pressure only"]["solves"] == 1
    assert sets["pressure only"]["patterns"] == ["pressure"]
    full_set = sets["pressure + gravity + chest wall"]
    assert full_set["solves"] == 2
    assert "heterogeneity" not in sets["heterogeneity off"]["effects_on"]
    for row in sets.values():
        assert row["iterations_total"] > 0 and "saves_vs_full_set" in row

    sv = r["superposition_vs_stepping"]
    assert sv["stepping"]["solves"] == sv["output_times"] == sv["superposition"]["output_times"]
    assert sv["stepping"]["max_difference_relative"] < 1e-6  # same cycle, both at rtol 1e-8
    assert set(sv["target"]) >= {"solves_met", "time_met", "met", "cycle_s", "static_solve_s"}
    assert r["targets"] == sv["target"]
    pr = sv["target"]["profile"]  # where the time goes: parts add up to the walls measured
    cyc = pr["cycle"]
    assert list(cyc["pattern_cg_s"]) == ["pressure", "gravity"]  # solve order: first builds
    assert cyc["pattern_iterations"] == full_set["iterations"] == sv["superposition"][
        "iterations"]
    assert cyc["setup_s"] + sum(cyc["pattern_cg_s"].values()) <= sv["superposition"][
        "cycle_s"] + 1e-9
    st = pr["static"]
    assert st["setup_s"] + st["cg_s"] <= sv["target"]["static_solve_s"] + 1e-9  # one repeat
    assert st["iterations"] == sv["static_solve"]["iterations"]
    assert pr["ratio_if_later_patterns_free"] <= sv["target"]["cycle_over_static"] + 1e-12
    cal = sv["static_calibrated"]  # the calibrated static analysis: 2 solves, same peak
    assert cal["solves"] == 2 and len(cal["iterations"]) == 2
    assert cal["max_difference_relative"] < 1e-6
    assert cal["cycle_over_static_calibrated"] == pytest.approx(
        sv["superposition"]["cycle_s"] / cal["static_s"])

    dts = [row["dt_s"] for row in r["accuracy"]["dt"]]
    assert dts == [0.5, 0.25, 0.1, 0.05]
    assert r["accuracy"]["dt"][-1]["landmark_error_mm"] == 0.0  # the reference itself
    assert r["accuracy"]["dt"][0]["landmark_error_mm"] > 0.0
    rt = r["accuracy"]["rtol"]
    assert [row["rtol"] for row in rt] == [1e-4, 1e-6, 1e-8, 1e-10, 1e-12]
    assert rt[-1]["max_error_mm"] == 0.0
    assert rt[0]["max_error_mm"] >= rt[-2]["max_error_mm"]  # looser tolerance, larger error
