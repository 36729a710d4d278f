"""The honest evaluation set (issue 12): its factory, a regression bound, the benchmark command.

The pairs come from :mod:`benchmarks._eval_pairs` (POPI real texture, independent motion
models, density change, noise, the user's segmented mask) — the same factory the benchmark
uses. Here the small size: the POPI 2 mm CT block-averaged to 3.9 mm as source and a
7.8 × 7.8 × 8 mm evaluation lattice (46 × 37 × 35), built in seconds. The tests skip when the
POPI sample data are absent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from voxlung.cli.bench import benchmarks_dir

sys.path.insert(0, str(benchmarks_dir().parent))
from benchmarks import _eval_pairs as EP  # noqa: E402


@pytest.fixture(scope="module")
def small_pair(popi_2mm):
    return EP.eval_pair("analytic", density=True, source_factor=2)


def test_eval_pair_is_what_it_claims(small_pair):
    """The truth slides at the pleura, the user mask is voxlung's segmentation (not the truth
    mask, yet close to it), the density variant makes the exhaled (contracted) lung denser,
    and the scored region avoids the airway lumen."""
    p = small_pair
    assert p.fixed.shape == p.moving.shape == p.grid.shape == p.truth.shape[:3]
    assert 10.0 < p.max_motion_mm < 25.0
    assert not np.array_equal(p.user_mask, p.lungs)
    assert 0.9 < p.info["user_mask_dice_vs_truth"] < 1.0
    assert p.score_mask.sum() > 5000 and not (p.score_mask & ~p.lungs).any()
    # exhale: the lungs contract, so mass preservation makes the moving lung denser
    plain = EP.eval_pair("analytic", density=False, source_factor=2)
    lung = p.score_mask
    assert np.median(p.moving[lung]) > np.median(plain.moving[lung]) + 5.0
    assert np.array_equal(p.truth, plain.truth)
    # region bins partition the scored voxels
    for group in ("pleura", "motion"):
        total = sum(int(r.sum()) for k, r in p.regions.items() if k.startswith(group))
        assert total == int(lung.sum()), group
    assert sum(int(p.regions[k].sum()) for k in ("base", "middle", "apex")) == int(lung.sum())


def test_score_of_the_truth_is_zero(small_pair):
    s = EP.score(small_pair, small_pair.truth)
    assert s["epe"]["max"] < 1e-6 and s["folding_pct"] == 0.0
    rng = np.random.default_rng(0)
    noisy = small_pair.truth + rng.normal(0, 0.5, small_pair.truth.shape).astype(np.float32)
    s = EP.score(small_pair, noisy, tau=rng.random(small_pair.grid.shape))
    assert abs(s["tau_spearman"]) < 0.1  # random τ carries no information
    zero = EP.score(small_pair, np.zeros_like(small_pair.truth))
    assert zero["epe"]["mean"] > 3.0


def test_default_preset_regression_on_the_small_density_pair(small_pair):
    """voxlung's default on the small analytic+density pair (7.8 mm voxels, 15 mm motion,
    lung density change, CT noise, segmented mask). Measured: mean 1.58 mm, p95 2.88 mm,
    max 12.9 mm, no folding, τ rank correlation −0.23. This coarse pair is *worse* with the
    finest-level ring, α 0.003 and the 24 mm density window that won on the 3.9 mm set
    (before them: 1.35 / 3.22 / 10.6 mm, −0.30; the 24 mm window alone 1.63 mm), a cost
    stated in the README; the α = 0.02, ζ = 0.05 default of before gave 1.32 / 2.59 / 9.1 mm,
    the presets of before issue 12 3.10 / 6.28 / 13.5 mm here. The bounds leave ~20 %
    margin."""
    from voxlung.registration import register

    p = small_pair
    r = register((p.fixed, p.grid), (p.moving, p.grid), mask=p.user_mask, diagnostics=False)
    s = EP.score(p, r.displacement, tau=r.confidence)
    assert s["epe"]["mean"] < BOUND_MEAN, s["epe"]
    assert s["epe"]["p95"] < BOUND_P95, s["epe"]
    assert s["epe"]["max"] < 2.0 * p.max_motion_mm
    assert s["folding_pct"] < 0.1
    assert s["tau_spearman"] < -0.2  # τ is high where the error is low


#: measured on the small pair (1.58 / 2.88 mm), ~20 % margin
BOUND_MEAN = 1.90
BOUND_P95 = 3.5


def test_default_preset_regression_on_the_small_random_pair(popi_2mm):
    """The random-field pair (independent smooth lung and wall fields, a sliding discontinuity
    at the pleura no breathing template has) at the small size: the pair where the grown mask
    with its robust ring pays most. Measured: mean 0.879 mm, p95 1.73 mm, max 3.9 mm (the
    default before it: 0.993 / 2.01 / 4.4 mm, which fails these bounds); ~8 % margin.
    (τ carries little information on this small pair, −0.05, so it is not asserted here.)"""
    from voxlung.registration import register

    p = EP.eval_pair("random", density=False, source_factor=2)
    r = register((p.fixed, p.grid), (p.moving, p.grid), mask=p.user_mask, diagnostics=False)
    s = EP.score(p, r.displacement)
    assert s["epe"]["mean"] < 0.95, s["epe"]
    assert s["epe"]["p95"] < 1.9, s["epe"]
    assert s["epe"]["max"] < 2.0 * p.max_motion_mm
    assert s["folding_pct"] < 0.1


def test_mask_that_misses_lung_is_reported(small_pair):
    """A mask eroded by 2 voxels in the lower third (the base missed, as a poor segmentation
    does): lung-like voxels just outside it move unlike the lung beside them. Measured: 390
    voxels (4.3 % of the mask) and a warning; 39 (0.4 %) and none with the segmented mask.
    (The default grows the mask by one voxel on the finest level, which absorbs one of the
    two eroded layers: without that ring 1132 voxels, 12.5 %, and 161 with the segmented
    mask.)"""
    from scipy import ndimage

    from voxlung.registration import register

    p = small_pair
    bad = p.user_mask.copy()
    third = p.grid.shape[0] // 3
    bad[:third] = ndimage.binary_erosion(p.user_mask, iterations=2)[:third]
    with pytest.warns(UserWarning, match="mask disagrees with the image"):
        r = register((p.fixed, p.grid), (p.moving, p.grid), mask=bad)
    mc = r.diagnostics["mask_check"]
    assert mc["fraction_of_mask"] > 0.03 and mc["moving_unlike_lung"] > 300, mc


def _load_eval(monkeypatch):
    """``benchmarks/registration_eval.py``, imported here without changing this process's
    numba threading layer (the benchmark picks its own)."""
    import numba

    from voxlung.cli.bench import load_benchmark

    monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)
    monkeypatch.setattr(numba.config, "THREADING_LAYER", numba.config.THREADING_LAYER)
    monkeypatch.setattr(sys, "path", list(sys.path))
    return load_benchmark("registration-eval")


def test_eval_tables_show_the_rows_the_region_means_and_the_targets(monkeypatch):
    """The markdown page of the evaluation, from made-up rows (no POPI needed): one row per
    pair and method, each region's mean EPE over the pairs, the targets against demons."""
    from benchmarks import _runner

    ev = _load_eval(monkeypatch)

    def row(pair, method, mean, time_s):
        return {"pair": pair, "method": method,
                "epe": {"n": 9, "mean": mean, "p95": 2 * mean, "max": 4 * mean},
                "regions": {r: {"n": 3, "mean": mean} for r in EP.REGIONS},
                "folding_pct": 0.0, "max_over_motion": 0.25, "time_s": time_s, "repeats": 1,
                "peak_mb": 12.0, "tau_spearman": -0.3 if method.startswith("voxlung") else None}

    rows = [row("a", "sitk-demons", 2.0, 4.0), row("a", "voxlung-default", 1.0, 1.0),
            row("b", "voxlung-default", 3.0, 1.0), {"pair": "b", "method": "elastix",
                                                   "error": "RuntimeError: boom"}]
    means = ev.region_means(rows)
    assert list(means) == ["sitk-demons", "voxlung-default"]
    assert means["voxlung-default"] == dict.fromkeys(EP.REGIONS, 2.0)
    results = {"rows": rows, "notes": [], "threads": 2, "methods": {}, "pairs": {},
               "targets": ev.targets(rows), "region_means": means}
    md = _runner.markdown(_runner.document("registration-eval", results, quick=True,
                                           tables=ev.TABLES))
    lines = md.splitlines()
    assert "| a | voxlung-default | 1 | 2 | 4 | 0.25 | 0 | -0.3 | 1 | 1 | 12 | - |" in lines
    assert "| b | elastix | - | - | - | - | - | - | - | - | - | RuntimeError: boom |" in lines
    i = next(k for k, line in enumerate(lines) if line.startswith("## Mean EPE"))
    assert lines[i + 2] == "| method | " + " | ".join(EP.REGIONS) + " |"
    assert lines[i + 5] == "| voxlung-default | " + " | ".join(["2"] * len(EP.REGIONS)) + " |"
    target = next(t for t in results["targets"] if t["pair"] == "a")
    assert target["mean_le_0.8x_demons"] and target["time_le_0.5x_demons"]
    assert "| a | voxlung-default | yes | yes | yes | yes | yes | 0.5 | 0.25 |" in lines
    skipped = _runner.markdown(_runner.document(
        "registration-eval", {"rows": [], "skipped": "no POPI here"}, tables=ev.TABLES))
    assert "| not run | no POPI here |" in skipped.splitlines()


def test_bench_registration_eval_quick(tmp_path, popi_2mm):
    """`voxlung bench registration-eval --quick` runs and writes its JSON and its markdown
    page (and nothing else into the working folder)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "voxlung.cli", "bench", "registration-eval",
                           "--quick", "--json", "x.json"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, encoding="utf-8", errors="replace",
                          timeout=1800)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    doc = json.loads((tmp_path / "x.json").read_text(encoding="utf-8"))
    assert doc["benchmark"] == "registration-eval"
    r = doc["results"]
    assert set(r["pairs"]) == {"analytic+density"}
    methods = {row["method"] for row in r["rows"]}
    assert {"voxlung-fast", "voxlung-default", "voxlung-accurate"} <= methods
    for row in r["rows"]:
        assert "error" not in row, row
        assert set(row["regions"]) >= {"base", "middle", "apex", "pleura 0-2 mm"}
    assert set(r["region_means"]) == methods
    assert sorted(os.listdir(tmp_path)) == ["x.json", "x.md"]
    md = (tmp_path / "x.md").read_text(encoding="utf-8")
    assert md.startswith("# registration-eval benchmark") and "\n## Mean EPE (mm)" in md
    assert "| analytic+density | voxlung-default |" in md
