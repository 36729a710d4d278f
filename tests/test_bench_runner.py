"""The benchmark measuring helpers: fair timing, child-process memory, refused ratios.

No wall-clock assertions: these check what is timed and reported, not how fast.
"""

from __future__ import annotations

import json
import os
import sys
import tracemalloc

import numpy as np
import pytest

from voxlung.cli.bench import benchmarks_dir

sys.path.insert(0, str(benchmarks_dir().parent))

from benchmarks import _mech, _runner  # noqa: E402
from benchmarks import _solver_cases as sc  # noqa: E402


def test_measure_refuses_to_time_under_tracemalloc():
    tracemalloc.start()
    try:
        with pytest.raises(RuntimeError, match="tracemalloc"):
            _runner.measure(lambda: None)
    finally:
        tracemalloc.stop()


def test_measure_warms_up_untimed_repeats_at_least_three_times_and_collects_phases():
    calls = {"case": 0, "warm": 0}

    def case():
        calls["case"] += 1
        return {"phases": {"setup_s": 1.0, "solve_s": float(calls["case"])},
                "convergence": {"iterations": 5, "converged": True, "final_residual": 1e-9}}

    def warm():
        calls["warm"] += 1

    t = _runner.measure(case, repeat=1, warmup=1, warmup_fn=warm)
    assert calls == {"case": 3, "warm": 1}
    assert len(t.times) == 3
    assert t.phase_medians() == {"setup_s": 1.0, "solve_s": 2.0}
    d = t.as_dict()
    assert d["repeats"] == 3 and "smaller instance" in d["warmup"]
    assert _runner.convergence(t.results)["converged"] is True


def test_convergence_is_false_when_any_repeat_failed():
    res = [{"convergence": {"iterations": 10, "converged": True, "final_residual": 1e-9}},
           {"convergence": {"iterations": 500, "converged": False, "final_residual": 1e-3}}]
    c = _runner.convergence(res)
    assert c["converged"] is False and c["final_residual"] == 1e-3


def test_ratio_is_refused_when_a_side_did_not_converge_or_is_missing():
    ok = _runner.ratio(1.0, 4.0)
    assert ok["value"] == 0.25
    bad = _runner.ratio(1.0, 4.0, den_converged=False)
    assert bad["value"] is None and "did not converge" in bad["reason"]
    unknown = _runner.ratio(1.0, 4.0, num_converged=None)
    assert unknown["value"] is None and "unknown" in unknown["reason"]
    missing = _runner.ratio(None, 4.0)
    assert missing["value"] is None and "not measured" in missing["reason"]


def test_target_row_is_computed_and_null_when_coverage_is_incomplete():
    assert _runner.target_row("t", measured=12, limit=15, unit="it", description="")["met"]
    assert not _runner.target_row("t", measured=16, limit=15, unit="it", description="")["met"]
    row = _runner.target_row("t", measured=12, limit=15, unit="it", description="",
                             coverage_ok=False, reason="sizes 8..14 only")
    assert row["met"] is None and row["reason"] == "sizes 8..14 only"
    assert _runner.target_row("t", measured=None, limit=1, unit="x",
                              description="")["met"] is None


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="Linux /proc only")
def test_child_memory_counts_the_case_not_its_inputs():
    """64 MB allocated over 128 MB of inputs: the growth is ~64 MB, not 192."""
    m = _runner.memory_method_check(64.0)
    assert "error" not in m, m
    assert abs(m["measured_growth_MB"] - 64.0) < 8.0


def test_unknown_gmg_option_is_unsupported_not_a_crash():
    op, _, _ = _mech.discretise(_mech.make_problem(sc.cube_inputs(4)))
    with pytest.raises(_mech.Unsupported):
        _mech.build_gmg(op, {"no_such_option": 1})


def test_box_coarsening_is_the_implicit_behaviour_of_a_gmg_without_the_option():
    opts, note = _mech.effective_mg_options({"coarsening": "box", "degree": 6})
    if "coarsening" in _mech._gmg_parameters():
        assert opts == {"coarsening": "box", "degree": 6} and note is None
    else:
        assert opts == {"degree": 6} and "no 'coarsening' option" in note


def test_gmg_case_builds_a_fresh_problem_each_call_and_reports_phases():
    inputs = sc.cube_inputs(6)
    a = sc.gmg_case(inputs, keep_solution=True)
    b = sc.gmg_case(inputs, keep_solution=True)
    assert set(a["phases"]) == {"discretise_s", "setup_s", "solve_s"}
    assert a["convergence"]["converged"] and a["dofs"] > 0
    np.testing.assert_allclose(a["solution"], b["solution"], rtol=0, atol=1e-12)


def test_axial_slab_keeps_only_constrained_pieces():
    mask = np.zeros((6, 8, 12), bool)
    mask[0:6, 1:7, 1:5] = True        # spans the slab
    mask[1:6, 1:7, 7:11] = True       # second big piece, starts one layer higher
    mask[3, 3, 6] = False
    E = np.where(mask, 1000.0, 0.0)
    inputs, desc = sc.axial_slab_inputs(mask, E, h=2.0, nu=0.3)
    assert desc["z_slab_voxels"] == [1, 6]   # the common z-range of both pieces
    assert inputs["integration"] == "full"
    fixed = inputs["prescribed"][0]
    assert fixed[0].any() and fixed[-1].any()
    sol = _mech.make_problem(inputs).solve(rtol=1e-8)   # well posed: no floating piece
    assert np.isfinite(sol.nodal_displacement).all()


def test_inputs_round_trip_through_npz(tmp_path):
    inputs = sc.two_blocks_inputs(4)
    back = sc.npz_inputs(str(sc.save_inputs(inputs, tmp_path / "x.npz")))
    assert back["grid"] == inputs["grid"]
    assert set(back) == set(inputs)
    np.testing.assert_array_equal(back["mask"], inputs["mask"])
    assert back["pleural_pressure"] == inputs["pleural_pressure"]


def test_quick_benchmark_writes_only_its_json(tmp_path, monkeypatch):
    """Issue 7: a benchmark writes into its output folder or a temporary folder only."""
    bench = __import__("voxlung.cli.bench", fromlist=["load_benchmark"]).load_benchmark("solver")
    work = tmp_path / "cwd"
    out = tmp_path / "out"
    work.mkdir()
    monkeypatch.chdir(work)
    doc = bench.run_benchmark(out / "solver.json", quick=True,
                              sections=["two_blocks", "repeated_solves"], memory=False)
    assert sorted(p.name for p in out.iterdir()) == ["solver.json", "solver.md"]
    assert list(work.iterdir()) == []
    data = json.loads((out / "solver.json").read_text(encoding="utf-8"))
    assert data["results"]["mode"] == "quick"
    ids = {r["id"] for r in doc["results"]["targets"]}
    assert {"second_solve_after_E_change", "adjoint_solve", "popi_2mm_iterations"} <= ids
    rep = data["results"]["repeated_solves"]["variants"]
    assert any(v.get("supported") for v in rep.values())


def test_parosol_cube_inputs_declare_one_consistent_axial_test():
    """ParOSol's Dirichlet data replace the cube's own (they differ by float32 rounding of
    the top displacement, which the declaration would refuse as two clashing conditions):
    bottom clamped, top held laterally and pressed by 1 % of the height."""
    inp = sc.cube_inputs(4, integration="full", parosol=True)
    assert "fixed_nodes" not in inp
    op, b, uD = _mech.discretise(_mech.make_problem(inp))
    fixed, values = inp["prescribed"]
    assert fixed[0].all() and fixed[-1].all() and not fixed[1:-1].any()
    assert np.all(values[0] == 0.0) and np.all(values[-1, ..., :2] == 0.0)
    assert np.allclose(values[-1, ..., 2], -0.01 * 4 * inp["grid"].spacing[2], rtol=1e-6)
    assert op.n_free == 3 * 5 * 5 * 3  # the three inner node planes


def test_full_resolution_iteration_target_reads_the_2mm_run_of_the_same_variant():
    """``popi_full_iterations_vs_2mm`` = full-resolution / 2 mm CG iterations of the same
    variant (HU E): computed, met at ≤ 1.2 ×, refused when the 2 mm run is missing."""
    from benchmarks.bench_solver import compute_targets

    def results(it_full, it_2mm):
        conv = {"converged": True, "rtol": 1e-8}
        popi = {"hu": {"gmg": {"default": {"supported": True, "memory": {},
                                           "timing": {"median_s": 10.0},
                                           "convergence": {**conv, "iterations": it_2mm}}}}}
        full = {"variants": {"default": {"memory": {"peak_rss_MB": 1900.0},
                                         "convergence": {**conv, "iterations": it_full}}}}
        return {"popi": popi, "popi_full": full}

    def row(res):
        return next(r for r in compute_targets(res) if r["id"] == "popi_full_iterations_vs_2mm")

    assert row(results(18, 15))["measured"] == pytest.approx(1.2) and row(results(18, 15))["met"]
    assert row(results(19, 15))["met"] is False
    missing = results(18, 15)
    del missing["popi"]
    assert row(missing)["measured"] is None and "2 mm" in row(missing)["reason"]


def _small_doc() -> dict:
    return {
        "benchmark": "demo", "date": "2026-12-25T08:00:00", "command": "python bench_demo.py",
        "machine": {"platform": "Linux-x", "cpu_count": 2, "python": "3.11.7"}, "quick": True,
        "results": {
            "rows": [{"n": 8, "median_s": 0.123456, "ratio": 12345.678, "met": True,
                      "error": {"median": 0.04567}},
                     {"n": 16, "median_s": None, "ratio": 0.0012345, "met": False,
                      "error": {"median": 0.5}, "extra": [1.0, 2.0]}],
            "sets": {"a|b": {"median_s": 2.0}, "c": {"median_s": 3.5}, "note": "not a row"},
            "target": {"value": 0.25, "limit": 10},
            "popi": {"skipped": "no data here"},
        },
        "tables": [
            _runner.table("Rows", "rows", ["n", "median_s", "ratio", "met",
                                           ("median error", "error.median", ".1%")]),
            _runner.table("Sets", "sets", ["median_s"], key="set"),
            _runner.values("Target", [("value", "target.value"), ("limit", "target.limit"),
                                      ("missing", "target.nothing")]),
            _runner.table("POPI", "popi.sets", ["median_s"], key="set"),
            _runner.table("Never run", "absent.rows", ["x"]),
        ],
    }


def test_markdown_renders_columns_rounding_keys_and_skipped_sections():
    """The JSON → markdown function of every benchmark's ``.md`` and of the docs pages."""
    md = _runner.markdown(_small_doc())
    lines = md.splitlines()
    assert lines[0] == "# demo benchmark"
    assert lines[2:6] == ["- date: 2026-12-25T08:00:00",
                          "- machine: Linux-x, 2 CPUs, Python 3.11.7",
                          "- command: `python bench_demo.py`", "- mode: quick"]
    i = lines.index("## Rows")
    # header, alignment (numbers right, booleans left), rounding to 3 significant figures
    # (every digit before the point from 100 on), the column's own format, '-' for missing
    assert lines[i + 2:i + 6] == ["| n | median_s | ratio | met | median error |",
                                  "|---:|---:|---:|---|---:|",
                                  "| 8 | 0.123 | 12346 | yes | 4.6% |",
                                  "| 16 | - | 0.00123 | no | 50.0% |"]
    i = lines.index("## Sets")  # a dict of rows: its keys in the key column, '|' escaped
    assert lines[i + 2:i + 6] == ["| set | median_s |", "|---|---:|", "| a\\|b | 2 |",
                                  "| c | 3.5 |"]
    i = lines.index("## Target")  # single values; a missing one is left out
    assert lines[i + 2:i + 6] == ["| quantity | value |", "|---|---:|", "| value | 0.25 |",
                                  "| limit | 10 |"]
    assert "not run: no data here" in lines[lines.index("## POPI") + 2]
    assert "## Never run" not in lines  # rows that are not there and no reason: no table
    assert [_runner.format_cell(x) for x in (12345678.0, 2389.719, 34.713, 0.0, [1.0, 2.5],
                                             np.float32(0.5), 7)] == [
        "1.23e+07", "2390", "34.7", "0", "1 – 2.5", "0.5", "7"]


def test_trim_keeps_only_what_the_tables_show_and_renders_the_same():
    doc = _small_doc()
    snap = _runner.trim(doc)
    assert _runner.markdown(snap) == _runner.markdown(doc)
    assert "extra" not in snap["results"]["rows"][1] and "note" not in snap["results"]["sets"]
    assert snap["results"]["popi"] == {"skipped": "no data here"}
    assert {k: snap[k] for k in ("benchmark", "date", "command", "machine", "quick")} == {
        k: doc[k] for k in ("benchmark", "date", "command", "machine", "quick")}


def test_publish_writes_strict_json_and_the_markdown_beside_it(tmp_path):
    doc = _runner.publish(tmp_path / "out" / "demo.json", "demo", {"rows": [{"n": 1}]},
                          quick=True, tables=[_runner.table("Rows", "rows", ["n"])],
                          echo=False)
    back = json.loads((tmp_path / "out" / "demo.json").read_text(encoding="utf-8"))
    assert back["results"] == {"rows": [{"n": 1}]} and back["quick"] is True
    assert {"date", "command", "machine", "tables"} <= set(back)
    assert (tmp_path / "out" / "demo.md").read_text(encoding="utf-8") == _runner.markdown(doc)
    with pytest.raises(Exception, match="NaN|nan|finite"):  # strict: no NaN written
        _runner.publish(tmp_path / "bad.json", "demo", {"x": float("nan")}, echo=False)


def test_docs_extension_writes_one_page_per_snapshot_and_drops_stale_ones(tmp_path):
    import importlib.util

    path = benchmarks_dir().parent / "docs" / "_ext" / "benchtables.py"
    spec = importlib.util.spec_from_file_location("benchtables", path)
    ext = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ext)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "demo.json").write_text(json.dumps(_runner.trim(_small_doc())),
                                                 encoding="utf-8")
    stale = tmp_path / "old.md"
    stale.write_text(ext.MARK.format(name="old") + "\n", encoding="utf-8")
    (tmp_path / "index.md").write_text("# Benchmarks\n", encoding="utf-8")
    assert ext.write_pages(tmp_path) == [tmp_path / "demo.md"]
    page = (tmp_path / "demo.md").read_text(encoding="utf-8")
    assert "# demo benchmark" in page and "docs/benchmarks/data/demo.json" in page
    assert "| 8 | 0.123 | 12346 | yes | 4.6% |" in page
    assert not stale.exists() and (tmp_path / "index.md").exists()


def test_command_line_is_recorded_as_typed(monkeypatch):
    monkeypatch.chdir(_runner.REPO_ROOT)
    monkeypatch.setattr(sys, "orig_argv", ["/usr/bin/python3",
                                           str(_runner.REPO_ROOT / "benchmarks" / "bench_x.py"),
                                           "--quick", "--json", "a b.json"], raising=False)
    assert _runner.command_line() == "python3 benchmarks/bench_x.py --quick --json 'a b.json'"
    monkeypatch.setattr(sys, "orig_argv", ["/usr/bin/python3", "/usr/local/bin/voxlung",
                                           "bench", "fusion", "--quick"], raising=False)
    assert _runner.command_line() == "voxlung bench fusion --quick"
