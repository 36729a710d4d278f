"""Smoke test of the poroelasticity benchmark's quick mode (no wall-clock assertions)."""

from __future__ import annotations

import json

import numpy as np

from voxlung.cli.bench import load_benchmark


def _load():
    """``benchmarks/bench_poro.py``, imported as ``voxlung bench poro`` imports it."""
    return load_benchmark("poro")


def test_quick_benchmark_writes_complete_json(tmp_path):
    """Three parts: fixed-stress iterations grow with the coupling strength τ, the Terzaghi
    error falls with Δt and both schemes agree, and the cycle's cost is set against one
    drained solve."""
    out = tmp_path / "poro.json"
    assert _load().main(["--json", str(out), "--quick"]) == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["benchmark"] == "poro" and doc["quick"] is True
    res = doc["results"]
    by_tau = {}
    for r in res["coupling"]:
        by_tau.setdefault(r["tau"], []).append(r["iterations_per_step"])
    taus = sorted(by_tau)
    assert max(by_tau[taus[0]]) < min(by_tau[taus[-1]])
    acc = res["dt_accuracy"]
    errs = [r["max_err_over_p0"] for r in acc if r["scheme"] == "monolithic"]
    assert errs == sorted(errs, reverse=True) and errs[-1] < 0.05
    for a, b in zip(acc[::2], acc[1::2], strict=True):
        assert abs(a["max_err_over_p0"] - b["max_err_over_p0"]) < 1e-5
    cost = res["cost_vs_drained"]
    assert cost["drained_solve"]["median_s"] > 0
    assert cost["fixed-stress"]["ratio_to_drained_solve"] > 0
    assert cost["fixed_stress_vs_monolithic_max_dp_Pa"] < 1e-3 * cost["monolithic"][
        "peak_pressure_Pa"]


def test_popi_section_skips_cleanly_without_the_data(monkeypatch):
    import voxlung.io.datasets as datasets

    monkeypatch.setattr(datasets, "popi_ct", lambda resolution="2mm": None)
    res = _load().popi_case()
    assert set(res) == {"skipped"} and "VOXLUNG_DATA" in res["skipped"]


def test_coarsened_model_keeps_the_lungs_and_the_hilum():
    """The POPI section's 3× coarsening on the toy lungs: lung volume within 10 %, the
    hilum and apex stay inside the coarse lungs and non-empty."""
    from voxlung.pipeline.cycle import ellipsoid_lungs

    fine = ellipsoid_lungs((24, 20, 28), (5.0, 5.0, 5.0))
    coarse = _load().coarsen_model(fine, 3)
    assert coarse.grid.shape == (8, 7, 10)
    assert abs(coarse.lung_volume_ml / fine.lung_volume_ml - 1) < 0.1
    for name in ("hilum", "apex"):
        m = coarse.masks[name]
        assert m.any() and not (m & ~coarse.lungs).any()
    assert not (coarse.masks["lung_left"] & coarse.masks["lung_right"]).any()


def test_coarsening_drops_islands_of_single_voxels():
    """A fine voxel cluster that the majority vote turns into a lone coarse voxel (touching
    the lungs by a corner at most) is dropped; the lungs themselves stay."""
    import dataclasses

    from voxlung.pipeline.cycle import ellipsoid_lungs

    fine = ellipsoid_lungs((24, 20, 28), (5.0, 5.0, 5.0))
    ref = _load().coarsen_model(fine, 3)
    lungs = fine.lungs.copy()
    lungs[:3, :3, :3] = True  # one coarse block of lung, alone in a corner of the grid
    assert not ref.lungs[0, 0, 0]
    masks = dict(fine.masks, lungs=lungs, lung_left=fine.masks["lung_left"] | lungs & ~fine.lungs)
    coarse = _load().coarsen_model(dataclasses.replace(fine, masks=masks), 3)
    assert not coarse.lungs[0, 0, 0]
    assert np.array_equal(coarse.lungs, ref.lungs)
