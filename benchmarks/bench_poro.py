"""Poroelasticity benchmark: fixed-stress iterations vs coupling, accuracy vs Δt, cost vs drained.

Three parts, in one process so that every ratio is between measurements of the same run:

* ``coupling``: fixed-stress iterations per step (tol 1e-8) on Terzaghi's column against the
  coupling strength ``τ = α² M / K_dr`` (α = 1, M varied) and the step size ``ΔT_v``; the
  theory: contraction ≈ ``L/(1/M + L)``, ``L = α²/K_dr``, in the undrained limit (small Δt),
  i.e. ``τ/(1 + τ)`` — iterations grow like ``(1 + τ)``.
* ``dt_accuracy``: Terzaghi (20 voxels) with uniform ``ΔT_v``: max ``|p − p_series| / p₀`` at
  ``T_v`` = 0.05, 0.2, 0.8 and the run time, monolithic and fixed-stress — error vs time.
* ``cost_vs_drained``: the toy two-lung model (:func:`voxlung.pipeline.cycle.ellipsoid_lungs`),
  hilum as the airway, pleural suction with the seed waveform over one 1-s cycle
  (10 steps): one drained elastic solve (the linear cycle's whole cost is one such solve by
  superposition) against the poroelastic cycle, fixed-stress (GMG inside, built once) and
  monolithic (one LU per Δt).

* ``popi`` (``--popi``, off by default): the cost of each effect on the POPI lungs (2 mm CT,
  lungs segmented from HU, :file:`scenes/popi_ct.toml`, then coarsened 3× to 6 mm —
  ``--popi-coarsen``) relative to the linear drained cycle
  measured in the same run — the scene's cycle (:func:`voxlung.pipeline.cycle.solve_cycle`) with
  poroelasticity, inertia and nonlinear geometry off, then each one on alone and
  poroelastic + nonlinear together (one timed run
  each after an untimed warm-up of every path on the toy lungs; output every 0.5 s over the
  5-s breath, a step the poroelastic rule accepts; each set's row is printed as it ends).
  Skipped, with the reason, when the data is not on the machine (``VOXLUNG_DATA``). A set
  with nonlinear geometry runs under a wall-clock cap (``--popi-time-limit``, default
  :data:`POPI_TIME_LIMIT_S` = 600 s, :func:`voxlung.mechanics.nonlinear.time_limit`) and,
  when it stops there, records the named error, the output times reached and their rate.

  Measured 2026-12-19, coarsen 3 (6 mm: 25 987 lung voxels, 88 329 DOF), 11 output times,
  one run, loaded shared 2-core machine (ratios within the run)::

      set                               wall s   ratio   iterations
      linear drained                      15.1    1.0    2 pattern solves, 31 CG
      poroelastic                          128    8.5    11 steps, fixed-stress 4.6 mean
                                                         (max 5), 209 mechanics CG
      nonlinear_geometry             stopped at the 600-s cap (658 s): output time 1 in
                                     8 Newton / 199 CG (104 s in a rerun beside a 15.4-s
                                     linear cycle: 6.8× the whole linear cycle per output
                                     time); output time 2 (gravity 0.5 → 1, −13 → −46 Pa)
                                     reached load factor 0.19 after 6 attempts (4
                                     cut-backs, 22 Newton, 1066 CG, ≈ 540 s)
      poroelastic + nonlinear_geometry  stopped at the cap (610 s) at t = 1 s (gravity full)
                                     at load factor 0.125 after 5 attempts (17 Newton,
                                     725 CG)
      inertia                             1050   69.7    330 Newmark steps per pattern (33 per
                                                         output interval: 1 % period error at
                                                         f₁ = 3.6 Hz), 3396 CG; 4.6 mm at most
                                                         from the quasi-static cycle

  Why the large-deformation sets stop: the St Venant–Kirchhoff lung meets its compressive
  limit point once gravity is fully on. The linear strains of that output time reach −0.54
  (1 % of the voxels below −0.21; SVK's uniaxial nominal stress peaks at strain −0.42),
  the tangent turns indefinite (CG on it breaks down at the first Newton iteration of the
  full and the half step), the line search shrinks to 1/8…1/128 and every step is cut back
  — hours without the cap. The same at 8 mm (``--popi-coarsen 4``, 11 017 voxels, cap
  240 s, same load): output time 1 in 10 Newton / 255 CG (83 s beside a 20-s linear
  cycle), output time 2 at load factor 0.125 after 4 attempts — the limit point is the
  material's, not the lattice's. Before 17dab4f the SVK operator also dropped the chest-wall
  normal springs (the lung held by apex and hilum alone): output time 1 failed twice in
  7 min (first Newton step 119 mm median, 2.8 m max; line search at 1/32 for 12 Newton
  iterations) and the run was stopped after 36 min.

    python benchmarks/bench_poro.py --json poro.json          # the toy lungs at 5 mm (minutes)
    python benchmarks/bench_poro.py --json poro.json --quick  # small sizes (≤ 1 min smoke run)
    python benchmarks/bench_poro.py --json popi.json --popi --only-popi   # POPI (~45 min)
    VOXLUNG_DATA=<data folder> nice -n 5 env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE \
        python benchmarks/bench_poro.py --json popi.json --only-popi      # the run above
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _popi  # noqa: E402
from _runner import main as bench_main  # noqa: E402
from _runner import measure, peak_rss_mb, print_table, publish, table  # noqa: E402

from voxlung.mechanics import MechanicsProblem  # noqa: E402
from voxlung.mechanics.poro import BiotMaterial, PoroelasticProblem  # noqa: E402
from voxlung.mechanics.poro_analytic import (  # noqa: E402
    ISSUE_CONSTANTS,
    BiotConstants,
    terzaghi_case,
    terzaghi_pressure,
)


def coupling_case(taus, dts, *, nz: int = 12) -> list[dict]:
    """Fixed-stress iterations vs τ = α²M/K_dr and ΔT_v (Terzaghi, G = 3, K_dr = 4, α = 1)."""
    rows = []
    for tau in taus:
        b = BiotConstants(3.0, 4.0, 1.0, tau * 4.0, 1.5)
        case = terzaghi_case(nz, constants=b)
        for dT in dts:
            T = np.arange(0, 6) * dT
            t0 = time.perf_counter()
            sol = case.solve(T, scheme="fixed-stress", tol=1e-8, mech_method="gmg",
                             maxiter=2000)
            rows.append({"tau": tau, "dT_v": dT, "contraction_theory": tau / (1 + tau),
                         "iterations_undrained_step": sol.iterations[0],
                         "iterations_per_step": float(np.mean(sol.iterations[1:])),
                         "wall_s": time.perf_counter() - t0})
    return rows


def _terzaghi_error(case, sol, T) -> dict:
    b = case.constants
    p0 = b.alpha * b.M / b.oedometric[1]
    nz = sol.pressure_cropped.shape[1]
    z = (np.arange(nz) + 0.5) / nz * case.length_m
    out = {}
    for Tv in (0.05, 0.2, 0.8):
        k = int(np.argmin(np.abs(T - Tv)))
        ex = terzaghi_pressure(b, z, case.time(T[k]), H=case.length_m)
        out[f"Tv_{Tv}"] = float(np.abs(sol.pressure_cropped[k, :, 0, 0] - ex).max() / p0)
    return out


def dt_accuracy_case(dts, *, nz: int = 20, repeat: int = 3) -> list[dict]:
    """Terzaghi error (vs the series) and time for uniform steps ΔT_v."""
    case = terzaghi_case(nz, constants=ISSUE_CONSTANTS)
    rows = []
    for dT in dts:
        T = np.round(np.arange(0, int(round(0.8 / dT)) + 1) * dT, 12)
        for scheme in ("monolithic", "fixed-stress"):
            tm = measure(lambda s=scheme, T=T: case.solve(T, scheme=s, mech_method="direct"),
                         repeat=repeat, warmup=1)
            err = _terzaghi_error(case, tm.result, T)
            rows.append({"dT_v": dT, "steps": len(T) - 1, "scheme": scheme,
                         "max_err_over_p0": max(err.values()), **err, **tm.as_dict()})
    return rows


def cost_case(shape, spacing, *, repeat: int = 3, k: float = 3e-10) -> dict:
    """Drained elastic solve vs the poroelastic cycle on the toy lungs (one 1-s cycle)."""
    from voxlung.pipeline.cycle import ellipsoid_lungs
    from voxlung.scene.breathing import seed_waveform

    model = ellipsoid_lungs(shape, spacing)
    lungs = model.lungs
    anchors = (model.masks["apex"] | model.masks["hilum"]) & lungs
    mech = MechanicsProblem(model.grid, lungs, model.E, nu=0.3, anchors=anchors,
                            pleural_pressure=-1.0)
    wave = seed_waveform(1.0, 0.4)
    t = np.round(np.arange(0, 11) * 0.1, 12)
    amp = 30.0
    prob = PoroelasticProblem(mech, BiotMaterial(permeability_m2=k),
                              drain_voxels=model.masks["hilum"] & lungs,
                              load_factor=lambda s: amp * float(wave(np.array([s]))[0]),
                              period_s=1.0)
    out = {"shape_zyx": list(shape), "spacing_mm": list(spacing),
           "voxels": int(lungs.sum()), "permeability_m2": k, "steps": len(t) - 1}
    drained = measure(lambda: mech.discretise().solve(method="gmg", rtol=1e-8),
                      repeat=repeat, warmup=1)
    out["drained_solve"] = {**drained.as_dict(), "cg_iterations": drained.result.info.iterations}
    out["dofs"] = int(drained.result.system.operator.n_free)
    for scheme, kw in (("fixed-stress", {"mech_method": "gmg", "mech_rtol": 1e-8,
                                         "tol": 1e-6, "maxiter": 500}),
                       ("monolithic", {})):
        if scheme == "monolithic" and out["dofs"] > 40_000:
            out[scheme] = {"skipped": f"{out['dofs']} unknowns: too large for the direct solve"}
            continue
        tm = measure(lambda s=scheme, kw=kw: prob.discretise().run(t, scheme=s, **kw),
                     repeat=repeat, warmup=1)
        sol = tm.result
        out[scheme] = {**tm.as_dict(), "iterations": list(sol.iterations),
                       "ratio_to_drained_solve": tm.median / drained.median,
                       "peak_pressure_Pa": float(np.abs(sol.pressure_cropped).max()),
                       "peak_volume_change_ml": float(sol.volume_change_ml.max())}
    if "median_s" in out.get("monolithic", {}) and "median_s" in out["fixed-stress"]:
        fs = prob.discretise().run(t, scheme="fixed-stress", mech_method="gmg", mech_rtol=1e-10,
                                   tol=1e-8)
        mo = prob.discretise().run(t, scheme="monolithic")
        out["fixed_stress_vs_monolithic_max_dp_Pa"] = float(
            np.abs(fs.pressure_cropped - mo.pressure_cropped).max())
    return out


#: the effect sets of the ``popi`` section: name → the transient effects switched on (the
#: rest of the scene as declared)
POPI_EFFECT_SETS = {
    "linear drained": {},
    "poroelastic": {"poroelastic": True},
    "nonlinear_geometry": {"nonlinear_geometry": True},
    "poroelastic + nonlinear_geometry": {"poroelastic": True, "nonlinear_geometry": True},
    "inertia": {"inertia": True},
}

#: the POPI lungs are segmented on the 2-mm CT (~0.7 M lung voxels) and coarsened this many
#: times for the effect costs (6 mm: ~26 k voxels) — every effect on the full lattice takes
#: hours on the shared 2-core machine
POPI_COARSEN = 3
#: wall-clock cap (s) on the load-stepped SVK solves of a set with nonlinear geometry
#: (:func:`voxlung.mechanics.nonlinear.time_limit`): on the POPI lungs the St Venant–Kirchhoff
#: cycle meets its compressive limit point once gravity is fully on (linear strains down to
#: −0.54 at 6 mm; SVK's uniaxial limit is a stretch of 1/√3, strain −0.42) and would cut its
#: load steps back for hours; the cap stops it with the named error and the rate reached
POPI_TIME_LIMIT_S = 600.0
TRANSIENT = ("poroelastic", "nonlinear_geometry", "inertia")


def _effect_counts(res) -> dict:
    """Solves and iterations of one cycle: the linear patterns plus the effect's own."""
    st = res.stats
    out = {"pattern_solves": st["solves"],
           "pattern_cg_iterations": int(sum(s["iterations"] for s in st["solver"].values()))}
    if "poroelastic" in st:
        p = st["poroelastic"]
        out.update(scheme=p["scheme"], steps=p["steps"],
                   fixed_stress_iterations_mean=p["iterations_mean"],
                   fixed_stress_iterations_max=p["iterations_max"],
                   mech_cg_iterations=p["mech_cg_iterations_total"])
    if "nonlinear" in st:
        n = st["nonlinear"]
        out.update(newton_iterations=n["newton_iterations"], cg_iterations=n["cg_iterations"],
                   cut_backs=n["cut_backs"], max_difference_mm=n["max_difference_mm"])
    if "inertia" in st:
        d = st["inertia"]
        out.update({k: d[k] for k in ("steps", "substeps", "cg_iterations_total",
                                      "max_difference_mm") if k in d})
    return out


def _stopped_counts(exc) -> dict:
    """What a capped or failed large-deformation run reached (from its error)."""
    out = {}
    last = getattr(exc, "last_converged", None)
    if last is not None and hasattr(last, "nodal_displacement") and hasattr(last, "summary"):
        k = int(last.nodal_displacement.shape[0])  # a NonlinearSequence: states 0 … k−1
        done = [a for per in last.attempts[:k] for a in per]
        secs = float(sum(a.elapsed_s for a in done))
        out.update(output_times_reached=k, sequence_s=last.elapsed_s,
                   newton_iterations_reached=int(sum(a.newton_iterations for a in done)),
                   cg_iterations_reached=int(sum(sum(a.cg_iterations) for a in done)),
                   cut_backs_reached=int(sum(not a.converged for a in done)),
                   newton_s_reached=secs)
        if k > 1:  # the first output time is the unloaded state
            out["s_per_output_time_reached"] = secs / (k - 1)
    att = getattr(exc, "attempts", ())
    if att:
        out.update(failed_segment_attempts=len(att),
                   failed_segment_newton_iterations=int(sum(a.newton_iterations for a in att)),
                   failed_segment_cg_iterations=int(sum(sum(a.cg_iterations) for a in att)),
                   failed_segment_load_factor=float(exc.load_factor),
                   failed_segment_s=float(sum(a.elapsed_s for a in att)))
    return out


def effect_costs(scene, model, *, dt_s: float = 0.5, sets=None, say=None,
                 on_row=None, time_limit_s: float | None = POPI_TIME_LIMIT_S) -> dict:
    """Cost of each transient effect against the linear drained cycle of the same scene.

    Every set switches the transient effects (poroelasticity, nonlinear geometry, inertia)
    off except its own; one timed :func:`~voxlung.pipeline.cycle.solve_cycle` each, in this
    process (ratios within one run). A set that stops with a voxlung error is recorded with
    the error instead of a time. ``on_row(name, row)`` is called after each set (partial
    results survive a run cut short). Output every ``dt_s`` = 0.5 s: 11 outputs over the
    5-s breath, within the poroelastic rule (≤ period/8). A set with nonlinear geometry runs
    under :func:`~voxlung.mechanics.nonlinear.time_limit` ``(time_limit_s)`` (None: no cap);
    one that stops there records the error, the output times reached and the seconds per
    output time.
    """
    import contextlib
    import dataclasses
    import warnings

    from voxlung.errors import VoxlungError
    from voxlung.mechanics.nonlinear import time_limit
    from voxlung.pipeline.cycle import solve_cycle

    say = say or (lambda s: None)
    sets = sets or POPI_EFFECT_SETS
    sc0 = dataclasses.replace(scene, time=dataclasses.replace(scene.time, dt_s=dt_s))
    rows = {}
    for name, on in sets.items():
        eff = {e: bool(on.get(e, False)) for e in TRANSIENT}
        sc = sc0.with_effects(**eff)
        say(f"effect set {name!r}")
        cap = time_limit(time_limit_s) if eff["nonlinear_geometry"] and time_limit_s \
            else contextlib.nullcontext()
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings(), cap:
                warnings.simplefilter("ignore")
                res = solve_cycle(sc, model)
        except VoxlungError as exc:
            rows[name] = {"error": f"{type(exc).__name__}: {exc}",
                          "wall_s": time.perf_counter() - t0, **_stopped_counts(exc)}
            if eff["nonlinear_geometry"] and time_limit_s:
                rows[name]["time_limit_s"] = time_limit_s
            if on_row is not None:
                on_row(name, rows[name])
            continue
        rows[name] = {"wall_s": time.perf_counter() - t0,
                      "effects_on": sorted(k for k, d in res.decisions.items() if d.enabled),
                      "tidal_volume_ml": float(res.volume_ml.max() - res.volume_ml.min()),
                      **_effect_counts(res)}
        if on_row is not None:
            on_row(name, rows[name])
    base = rows.get("linear drained", {}).get("wall_s")
    for r in rows.values():
        if base and "error" not in r:
            r["ratio_to_linear_drained"] = r["wall_s"] / base
    return {"dt_s": dt_s, "output_times": len(sc0.time.times()), "time_limit_s": time_limit_s,
            "sets": rows}


def _warm_effect_paths() -> None:
    """Compile every effect path (numba) on the toy lungs, untimed."""
    from voxlung.pipeline.cycle import ellipsoid_lungs
    from voxlung.scene import parse_scene

    model = ellipsoid_lungs((10, 8, 12), (10.0,) * 3)
    doc = {"scene": {"name": "warm-up"}, "volume": {"source": "phantom"},
           "material": {"E": 1000.0, "density": 250.0, "permeability_m2": 1e-9},
           "loading": {"waveform": "seed", "calibrate": "volume", "target_volume_ml": 5.0},
           "time": {"period_s": 5.0, "inhale_s": 2.0, "dt_s": 0.5}}
    effect_costs(parse_scene(doc), model, dt_s=0.5)


def coarsen_model(model, factor: int):
    """The model on a ``factor``-times coarser lattice: lungs by majority of the fine voxels,
    less the face-connected islands under 1 % of them (at 8 and 10 mm the majority vote
    leaves single voxels that touch the lungs by an edge or a corner at most: unsupported,
    the solve stops with SingularSystemError; the 6-mm POPI lungs have none), left/right by
    the larger share, apex and hilum where any fine voxel is (inside the coarse lungs), CT
    (HU) block-averaged over the lung voxels (E and density follow from it through the
    scene's material rule), landmarks dropped."""
    import dataclasses

    from scipy import ndimage

    from voxlung.pipeline.chain import padded_blocks

    f = int(factor)
    if f == 1:
        return model
    grid = model.grid.downsample(f)

    def mean(a):
        return padded_blocks(np.asarray(a, dtype=np.float64), f).mean(axis=(1, 3, 5))

    lung_frac = mean(model.lungs)
    lungs = lung_frac >= 0.5
    lab, n = ndimage.label(lungs)  # face connectivity
    if n > 1:
        size = np.bincount(lab.ravel())
        keep = size >= 0.01 * lungs.sum()
        keep[0] = False
        lungs = keep[lab]
    left = lungs & (mean(model.masks["lung_left"]) >= mean(model.masks["lung_right"]))
    masks = {"lungs": lungs, "lung_left": left, "lung_right": lungs & ~left}
    for name in ("apex", "hilum"):
        if name in model.masks:
            masks[name] = lungs & (mean(model.masks[name]) > 0)
    ct = None
    if model.ct is not None:
        w = mean(model.lungs)
        with np.errstate(invalid="ignore", divide="ignore"):
            ct = np.where(w > 0, mean(np.where(model.lungs, model.ct, 0.0)) / w, mean(model.ct))
    z = np.zeros(grid.shape)
    return dataclasses.replace(model, grid=grid, masks=masks, E=z, density=z.copy(), ct=ct,
                               landmarks=None, landmarks_inhale=None, ct_inhale=None,
                               truth_displacement=None, truth_E=None, truth_density=None)


def popi_case(say=None, coarsen: int = POPI_COARSEN,
              time_limit_s: float | None = POPI_TIME_LIMIT_S) -> dict:
    """:func:`effect_costs` on the POPI lungs (``scenes/popi_ct.toml``, segmented on the
    2-mm CT, coarsened ``coarsen`` times), or why skipped."""
    say = say or (lambda s: None)

    def warm_up():
        say("warming up the effect paths on the toy lungs")
        _warm_effect_paths()

    try:
        scene, fine, build_s = _popi.model(say, before_build=warm_up)
    except _popi.Unavailable as exc:
        return {"skipped": str(exc)}
    t0 = time.perf_counter()
    model = coarsen_model(fine, coarsen)
    out = {"scene": _popi.SCENE.name, "build_s": build_s + time.perf_counter() - t0,
           "segmented_lung_voxels_2mm": int(fine.lungs.sum()), "coarsen": int(coarsen),
           "lung_voxels": int(model.lungs.sum()), "lung_volume_ml": model.lung_volume_ml,
           "shape_zyx": list(model.grid.shape),
           "spacing_mm": [float(x) for x in model.grid.spacing]}
    say(f"coarse POPI model: {out['lung_voxels']} lung voxels on {out['shape_zyx']}")

    def on_row(name, row):
        say(f"{name}: " + json.dumps(row, default=float))

    out.update(effect_costs(scene, model, say=say, on_row=on_row, time_limit_s=time_limit_s))
    return out


def print_effect_costs(r: dict) -> None:
    if "skipped" in r:
        print(f"POPI: skipped ({r['skipped']})")
        return
    print(f"POPI lungs ({r['coarsen']}x coarsened): {r['lung_voxels']} voxels, "
          f"{len(r['sets'])} effect sets, "
          f"{r['output_times']} output times (dt {r['dt_s']} s)")
    rows = []
    for name, x in r["sets"].items():
        its = {k: x[k] for k in ("pattern_cg_iterations", "fixed_stress_iterations_mean",
                                 "mech_cg_iterations", "newton_iterations", "cg_iterations",
                                 "cg_iterations_total", "output_times_reached",
                                 "s_per_output_time_reached", "newton_iterations_reached",
                                 "failed_segment_newton_iterations") if k in x}
        rows.append({"set": name, "wall_s": x["wall_s"],
                     "ratio": x.get("ratio_to_linear_drained", x.get("error", "")[:90]),
                     "solves/its": ", ".join(f"{k}={v:g}" for k, v in its.items())})
    print_table(rows, ["set", "wall_s", "ratio", "solves/its"])


#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Fixed-stress iterations against the coupling strength", "coupling",
          ["tau", "dT_v", "contraction_theory", "iterations_undrained_step",
           "iterations_per_step", "wall_s"]),
    table("Terzaghi: error against the step", "dt_accuracy",
          ["dT_v", "steps", "scheme", "max_err_over_p0", "Tv_0.05", "Tv_0.2", "Tv_0.8",
           "median_s"]),
    table("Cost against one drained solve (toy lungs)", "cost_vs_drained",
          ["median_s", "spread", "ratio_to_drained_solve", "cg_iterations", "skipped"],
          key="what"),
    table("Effect costs on the POPI lungs", "popi.sets",
          ["wall_s", "ratio_to_linear_drained", "pattern_cg_iterations",
           "fixed_stress_iterations_mean", "newton_iterations", "cg_iterations",
           "output_times_reached", "error"], key="set"),
]
DESCRIPTION = __doc__.splitlines()[0]
NOTE = "loaded shared 2-core machine; ratios are within this run"


def run_benchmark(path: Path | None, *, quick: bool = False, popi: bool = False,
                  only_popi: bool = False, popi_coarsen: int = POPI_COARSEN,
                  popi_time_limit_s: float | None = POPI_TIME_LIMIT_S) -> dict:
    """Run the parts; write the JSON document to ``path`` (and its markdown beside it)."""
    if only_popi:
        res = popi_case(say=lambda s: print(f"[bench poro] {s}", flush=True),
                        coarsen=popi_coarsen, time_limit_s=popi_time_limit_s)
        results = {"note": NOTE, "popi": res, "peak_rss_mb": peak_rss_mb()}
        print_effect_costs(res)
        return publish(path, "poro", results, quick=False, description=DESCRIPTION,
                       tables=TABLES, echo=False)
    repeat = 3
    taus = [0.1, 1.0, 10.0] if quick else [0.1, 0.5, 1.0, 4.0, 10.0, 50.0]
    dts = [1e-3, 0.05] if quick else [1e-4, 1e-3, 0.01, 0.05, 0.2]
    coupling = coupling_case(taus, dts)
    acc = dt_accuracy_case([0.02, 0.01] if quick else [0.04, 0.02, 0.01, 0.005, 0.0025],
                           repeat=repeat)
    cost = cost_case((12, 10, 14) if quick else (24, 20, 28), (10.0,) * 3 if quick else
                     (5.0,) * 3, repeat=repeat)
    results = {"note": NOTE, "coupling": coupling, "dt_accuracy": acc,
               "cost_vs_drained": cost}
    if popi:
        results["popi"] = popi_case(coarsen=popi_coarsen, time_limit_s=popi_time_limit_s)
    results["peak_rss_mb"] = peak_rss_mb()
    return publish(path, "poro", results, quick=quick, description=DESCRIPTION,
                   tables=TABLES)


def _arguments(ap) -> None:
    ap.add_argument("--popi", action="store_true",
                    help="add the effect costs on the POPI lungs (needs VOXLUNG_DATA)")
    ap.add_argument("--only-popi", action="store_true", help="run only the POPI section")
    ap.add_argument("--popi-coarsen", type=int, default=POPI_COARSEN,
                    help=f"coarsen the 2-mm POPI lattice this many times (default "
                         f"{POPI_COARSEN}: 6 mm)")
    ap.add_argument("--popi-time-limit", dest="popi_time_limit_s", metavar="SECONDS",
                    type=lambda s: float(s) or None, default=POPI_TIME_LIMIT_S,
                    help=f"cap (s) on the SVK solves of a POPI set with nonlinear geometry "
                         f"(default {POPI_TIME_LIMIT_S:g}; 0: none)")


def main(argv=None) -> int:
    return bench_main("poro", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="small sizes (≤ 1 min smoke run)", arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
