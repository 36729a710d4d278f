"""The nonlinear benchmark's quick mode runs and writes every section (no timing assertions),
from an empty working folder with a relative ``--json`` path: nothing but the JSON and its
markdown table appears there."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_nonlinear.py"


def test_nonlinear_benchmark_quick_writes_every_section(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--json", "x.json"],
                          cwd=tmp_path, env=dict(os.environ, MPLBACKEND="Agg"),
                          capture_output=True, text=True, encoding="utf-8", errors="replace",
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert sorted(os.listdir(tmp_path)) == ["x.json", "x.md"]  # + its table
    doc = json.loads((tmp_path / "x.json").read_text(encoding="utf-8"))
    assert doc["benchmark"] == "nonlinear" and {"date", "machine", "results"} <= set(doc)
    r = doc["results"]
    rows = r["newton_vs_load"]["rows"]
    assert all(row["converged"] and row["newton_iterations"] > 0 for row in rows)
    # the nonlinear correction grows with the load
    d = [row["max_difference_mm"] for row in rows]
    assert d == sorted(d) and d[-1] > 10 * d[0]
    # Newton options: EW needs fewer CG iterations, the linear predictor fewer Newton ones
    opts = {(row["linear_peak_strain"], row["predictor"], row["forcing"]): row
            for row in r["newton_options"]["rows"]}
    for (eps, pred, forcing), row in opts.items():
        assert row["final_relative_residual"] <= 1e-8
        if forcing == "ew":
            assert row["cg_iterations"] < opts[eps, pred, "residual"]["cg_iterations"]
        if pred == "linear":
            assert row["newton_iterations"] < opts[eps, "none", forcing]["newton_iterations"]
    none, secant = r["newton_options"]["sequence"]["rows"]
    assert secant["newton_iterations"] < none["newton_iterations"]
    assert all(row["max_difference_mm"] > 0 for row in r["cycle"]["rows"])
    nm = r["newmark_dt"]
    errs = [row["max_error_mm"] for row in nm["rows"]]
    assert errs == sorted(errs, reverse=True)
    for row in nm["bar"]["rows"]:
        assert row["measured_period_error"] == pytest.approx(row["predicted"], rel=0.05)
