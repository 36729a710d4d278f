"""Smoke test of the fusion benchmark's quick mode (no wall-clock assertions)."""

from __future__ import annotations

import json

from voxlung.cli.bench import load_benchmark


def _load():
    """``benchmarks/bench_fusion.py``, imported as ``voxlung bench fusion`` imports it."""
    return load_benchmark("fusion")


def test_quick_benchmark_writes_complete_json(tmp_path):
    """``main(['--json', F, '--quick'])`` writes strict JSON with the three parts: spectral
    timings against one FFT (ratios positive), CG iterations, and the α sweep with each rule."""
    out = tmp_path / "fusion.json"
    assert _load().main(["--json", str(out), "--quick"]) == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["benchmark"] == "fusion" and doc["quick"] is True
    res = doc["results"]
    assert {r["dtype"] for r in res["spectral"]} == {"float64", "float32"}
    for r in res["spectral"]:
        assert r["fusion_repeats"] >= 3 and r["ratio_vs_rfft"] > 0 and r["ratio_vs_fft_c2c"] > 0
        lo, hi = r["ratio_vs_rfft_range"]
        assert lo <= r["ratio_vs_rfft"] <= hi
        # the ratio is the fusion's median over the FFT's, both timed in the same round
        assert r["planner"] == res["planner"] and r["threads"] == res["threads"]
        if r["dtype"] == "float64":   # the α = "auto" path is timed beside the fixed α
            assert r["auto_ratio_vs_rfft"] > 0 and len(r["fusion_auto_times_s"]) >= 3
    target = res["target"]
    assert target["applies"] is False  # quick sizes are not the 256³ target
    assert set(target["fixed_alpha"]) >= {"ratio_vs_rfft", "ratio_vs_fft_c2c", "ratio_vs_dct",
                                          "met_vs_rfft", "met_vs_fft_c2c"}
    assert target["ratio_vs_rfft"] == target["fixed_alpha"]["ratio_vs_rfft"]
    assert target["auto_alpha"]["ratio_vs_rfft"] > 0
    assert all(0 < c["iterations"] < 50 for c in res["cg"])
    sweep = res["alpha_sweep"]
    assert len(sweep["alpha"]) == len(sweep["rms_error_mm"])
    assert set(sweep["rules"]) == {"gcv", "discrepancy", "lcurve"}
    assert sweep["optimal_rms_error_mm"] < sweep["registration_rms_error_mm"]
