"""Every benchmark entry point runs quickly through `voxlung bench NAME --quick --json FILE`.

Each runs in its own process (as a user runs it; numba's threading layer is chosen per
process, and the registration benchmark forks), from an empty working folder given a
relative ``--json`` path: the JSON holds the benchmark's top-level sections, and nothing but
that JSON, its markdown table (``x.md``) and its figures appears in the folder. Peer tools of
the ``bench`` extra are not needed: a missing one is recorded as unavailable.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


def _bench(name: str, cwd) -> dict:
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "voxlung.cli", "bench", name, "--quick",
                           "--json", "x.json"], cwd=cwd, env=env, capture_output=True,
                          text=True, encoding="utf-8", errors="replace", timeout=1800)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    doc = json.loads((cwd / "x.json").read_text(encoding="utf-8"))
    assert doc["benchmark"] == name
    assert {"date", "machine", "results"} <= set(doc)
    return doc


def _only(cwd, *allowed):
    left = sorted(os.listdir(cwd))
    assert set(left) <= {"x.json", "x.md", *allowed}, \
        f"benchmark left {left} in its working folder"


def _markdown(cwd, name: str) -> str:
    """The markdown page written beside the JSON: the benchmark, its machine and a table."""
    text = (cwd / "x.md").read_text(encoding="utf-8")
    assert text.startswith(f"# {name} benchmark") and "\n- machine: " in text
    assert "\n|---" in text
    return text


def test_solver_quick(tmp_path):
    r = _bench("solver", tmp_path)["results"]
    assert {"cubes", "accuracy", "popi", "targets", "repeated_solves"} <= set(r)
    assert r["cubes"] and all(v["convergence"]["iterations"] > 0 and v["convergence"]["converged"]
                              for c in r["cubes"] for v in c["gmg"].values() if v["supported"])
    loop = r["repeated_solves"]["inverse_loop"]  # the inverse's inner loop, measured
    assert "error" not in loop, loop
    assert loop["convergence"]["converged"] and loop["evaluations"] >= 2
    costs = loop["solve_costs"]
    assert costs["forward"]["n"] >= 1 and costs["adjoint"]["n"] >= 1
    assert loop["forward_over_cold"] > 0 and loop["adjoint_over_cold"] > 0
    assert "## Targets" in _markdown(tmp_path, "solver")
    _only(tmp_path, "x.pareto.png")


def test_registration_quick(tmp_path):
    r = _bench("registration", tmp_path)["results"]
    assert {"rows", "notes", "peers", "cases", "sweep"} <= set(r)
    assert list(r["cases"]) == ["phantom-quick"]  # quick: no POPI even when the data are here
    methods = {row["method"]: row for row in r["rows"]}
    for preset in ("fast", "default", "accurate"):
        row = methods[f"voxlung-{preset}"]
        assert "error" not in row and row["epe_mean"] < 2.0, row
    for name, peer in r["peers"].items():  # installed peers ran, missing ones are recorded
        available = importlib.util.find_spec(peer["module"]) is not None
        assert peer["available"] is available and peer["ran"] is available, (name, peer)
        assert (name in methods) is available
    assert any(row["pareto"] for row in r["sweep"]["rows"])
    md = _markdown(tmp_path, "registration")
    assert "## Registration against the truth" in md and "| phantom-quick | voxlung-default |" in md
    _only(tmp_path, "x_pareto.png")


def test_registration_modes_and_their_default_json(monkeypatch):
    """``--quick`` (smoke test), no option (quick phantom + POPI), ``--full``; ``--memory`` and
    ``--popi-full`` write their own documents, by default not over the benchmark's results."""
    import numba

    from voxlung.cli.bench import load_benchmark

    # the benchmark picks numba's threading layer for itself: keep that out of this process
    monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)
    monkeypatch.setattr(numba.config, "THREADING_LAYER", numba.config.THREADING_LAYER)
    monkeypatch.setattr(sys, "path", list(sys.path))
    bench = load_benchmark("registration")
    with pytest.raises(ValueError, match="contradict"):
        bench.run_benchmark(None, quick=True, full=True)
    seen = []
    monkeypatch.setattr(bench, "run_benchmark",
                        lambda path, **kw: seen.append((path.name, kw)) or {})
    for argv in ([], ["--quick"], ["--full", "--no-popi"], ["--memory"],
                 ["--popi-full", "fast"], ["--json", "m.json", "--memory"]):
        assert bench.main(argv) == 0
    base = {"quick": False, "full": False, "peers": True, "pareto": True, "popi": None,
            "memory": False, "popi_full": None}
    assert seen == [("registration.json", base),
                    ("registration.json", {**base, "quick": True}),
                    ("registration.json", {**base, "full": True, "popi": False}),
                    ("registration-memory.json", {**base, "memory": True}),
                    ("registration-popi-full.json", {**base, "popi_full": "fast"}),
                    ("m.json", {**base, "memory": True})]


def test_phantom_quick(tmp_path):
    r = _bench("phantom", tmp_path)["results"]
    assert [c["size"] for c in r["cases"]] == ["quick"]
    case = r["cases"][0]
    assert "error" not in case and case["median_s"] > 0 and case["segment_dice"] > 0.95
    assert "## Phantom generation" in _markdown(tmp_path, "phantom")
    _only(tmp_path)


def test_static_memory_quick(tmp_path):
    """The static-solve memory benchmark (issue 25): each case in a fresh child process,
    the result's stored arrays on the box, the POPI target not covered in quick mode."""
    r = _bench("static-memory", tmp_path)["results"]
    assert set(r["cases"]) == {"call", "call_full_field", "call_export_float32"}
    for case in r["cases"].values():
        assert "error" not in case and case["bytes_per_dof"] > 0 and case["dofs"] > 0
        assert "displacement_box" in case["note"]
    assert "extra array float32" in r["cases"]["call_export_float32"]["note"]
    target = r["targets"][0]
    assert target["id"] == "popi_2mm_static_call_bytes_per_dof" and target["met"] is None
    assert "## Peak memory of one static solve" in _markdown(tmp_path, "static-memory")
    _only(tmp_path)


def test_inclusions_quick(tmp_path):
    """The inclusions benchmark (issue 26): one ball radius, two contrasts, two noise levels,
    every method; the recovered contrast and the data's sensitivity to the ball per case."""
    r = _bench("inclusions", tmp_path)["results"]
    rows = r["sweep"]["rows"]
    assert {row["method"] for row in rows} == {"h1", "tv", "tv-adaptive", "tv-discrepancy",
                                               "tv-discrepancy-1.02"}
    assert all(row["recovered_contrast"] > 0 and row["solves"] > 0 for row in rows)
    for case in r["sweep"]["cases"]:
        assert case["misfit_contrast_div4_mm"] > case["misfit_true_mm"]
    assert r["knobs"]["rows"]
    (iv,) = r["intervals"]["rows"]  # quick: the 10 mm 8x ball, H1
    lo, hi = iv["interval_lo"], iv["interval_hi"]
    assert 0 < lo < iv["posterior_contrast"] < hi and iv["hessian_products"] == 100
    assert iv["bound"] in ("bounded", "bounded below only", "bounded above only")
    assert iv["contains_truth"] == (lo <= iv["true_geo_contrast"] <= hi)
    assert "## Recovered contrast per ball" in _markdown(tmp_path, "inclusions")
    _only(tmp_path)


def test_uncertainty_quick(tmp_path):
    """The uncertainty benchmark (issue 26): E* and the posterior at two ranks on the small
    inverse case, the smaller rank's error against the larger, the POPI time target not
    covered in quick mode, the Hessian products counted."""
    r = _bench("uncertainty", tmp_path)["results"]
    assert set(r["ranks"]) == {"5", "10"}
    small, big = r["ranks"]["5"], r["ranks"]["10"]
    assert small["hessian_products"] == 30 and big["hessian_products"] == 40
    assert 0 <= small["eig_rel_change_max"] and "eig_rel_change_max" not in big
    assert 0 < small["trace_R"] <= big["trace_R"] + 1e-9
    time_target, products = r["targets"]
    assert time_target["met"] is None and products["met"] is True
    assert "## Posterior against its rank" in _markdown(tmp_path, "uncertainty")
    _only(tmp_path)


def test_image_inverse_quick(tmp_path):
    """The image inverse benchmark (issue 26, "from images"): the tiny mechanical inclusions
    phantom registered with the default preset, E* from the exact and from the registered
    displacement with the true load; EPE, errors, the inclusions' contrasts per row, the
    targets not covered in quick mode."""
    r = _bench("image-inverse", tmp_path)["results"]
    exact, reg = r["rows"]
    assert exact["data"] == "exact displacement" and reg["data"] == "registered (default)"
    assert exact["epe_mean_mm"] is None and reg["epe_mean_mm"] > 0
    for row in r["rows"]:
        assert 0 <= row["median_error"] and -1 <= row["spearman"] <= 1
        assert len(row["inclusions"]) == 4 and row["solves"] > 0
    assert {"base", "middle", "apex"} <= {x["region"] for x in r["regions"]}
    assert all(t["met"] is None for t in r["targets"])
    assert "posterior" not in r  # only with --posterior
    assert "## E* from exact and registered displacement" in _markdown(tmp_path,
                                                                         "image-inverse")
    _only(tmp_path)
