"""Nonlinear-geometry and inertia benchmark: what large deformation and dynamics cost, and buy.

Sections of one JSON document (``{"benchmark": "nonlinear", "machine": …, "results": …}``),
all on the two-ellipsoid toy lungs of :func:`~voxlung.pipeline.cycle.ellipsoid_lungs` (apex and
hilum anchored, pleural pressure on the pleura, E 1 kPa with a base-to-apex gradient):

``newton_vs_load``
    Static St Venant–Kirchhoff solves (:func:`~voxlung.mechanics.nonlinear.solve_nonlinear`,
    adaptive load steps) for pleural-pressure drops that give linear peak strains from ~1 %
    to ~25 %: load steps, cut-backs, Newton iterations, CG iterations per Newton iteration
    (the tangent preconditioned by the *linear* multigrid: how far the tangent drifts from
    the small-strain stiffness), wall time against the linear solve, and the largest
    nonlinear − linear displacement difference (mm).
``cycle``
    Accuracy costs time — linear vs nonlinear: the same calibrated breathing cycle
    (:func:`~voxlung.pipeline.cycle.solve_cycle`) with ``nonlinear_geometry`` off and on, for
    tidal volumes of a few to 30 % of the lung volume (the nonlinear cycle's pleural
    pressure a follower load): cycle time of each and the nonlinear − linear difference in
    mm at every output time.
``newmark_dt``
    Implicit Newmark (:func:`~voxlung.mechanics.dynamics.solve_dynamic`) of the toy lungs
    under a pleural pressure ramped in over one period T₁ (quintic smoothstep; ρ = 250
    kg/m³; T₁ the Rayleigh estimate of the fundamental period), for steps from T₁/4 to
    T₁/128: error in mm against T₁/512 at the output times (every T₁/4 over 1.5 T₁), the
    scheme's predicted period error of the fundamental mode and the wall time — plus the 1-D
    bar's measured period error against ``(ωΔt)²/12 + (kh)²/24``. The lungs' max-norm error
    is pre-asymptotic (about first order) until dt also resolves the higher modes the
    surface load excites (periods down to about h/c); the fundamental's period error is
    second order from the start, as the bar shows. (A suddenly applied load excites every
    lattice mode: the ramp keeps the comparison about the modes that carry the motion.)

``newton_options``
    What Newton's options buy on the same static solves (``rtol`` 1e-8): the starting
    state (from rest, or ``predictor="linear"``: the linear solution, whose multigrid CG
    iterations are counted apart) × the tangent CG's forcing (``"residual"``, the rule of
    earlier versions, or Eisenstat–Walker ``"ew"``): Newton and CG iterations, the final
    relative residual and the largest difference to the first variant; and a sequence of
    four equal pleural-pressure increments with and without ``predictor="secant"``.

``--popi`` adds ``popi``: the cost of every effect (nonlinear geometry and inertia among
them) on the POPI lungs against the linear drained cycle of the same run — the section of
``benchmarks/bench_poro.py`` (:func:`bench_poro.popi_case`; skipped with the reason without
``VOXLUNG_DATA``).

``--quick`` shrinks the lattice and the tables (a smoke run of well under a minute on an
idle machine). Numba is warmed up first (untimed); times are medians of ``--repeat`` runs.

    python benchmarks/bench_nonlinear.py --json nonlinear.json
    python benchmarks/bench_nonlinear.py --json nonlinear.json --quick
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import publish, table, timed  # noqa: E402

SECTIONS = ("newton_vs_load", "newton_options", "cycle", "newmark_dt")


def _model(quick):
    from voxlung.pipeline.cycle import ellipsoid_lungs

    if quick:
        return ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0), E_Pa=1000.0, gradient=0.5)
    return ellipsoid_lungs((24, 20, 28), (5.0, 5.0, 5.0), E_Pa=1000.0, gradient=0.5)


def _problem(model, p_pa, nu=0.3):
    from voxlung.mechanics import MechanicsProblem

    return MechanicsProblem(model.grid, model.lungs, model.E, nu=nu,
                            anchors=model.anchors(("apex", "hilum")), pleural_pressure=p_pa)


def _peak_strain(sol, model):
    from voxlung.scene.breathing import principal_strains, voxel_strain

    lo, hi = sol.problem.crop
    vs = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    u = model.grid.vector_to_lattice(sol.nodal_displacement)
    eps = voxel_strain(u, model.grid.spacing, model.lungs[vs])
    return float(np.percentile(np.abs(principal_strains(eps)).max(axis=1), 99))


# ------------------------------------------------------------------ sections
def newton_vs_load(quick, repeat, say):
    from voxlung.errors import NonlinearConvergenceError
    from voxlung.mechanics.nonlinear import solve_nonlinear

    model = _model(quick)
    unit = _problem(model, -1.0).solve(rtol=1e-10)
    per_pa = _peak_strain(unit, model)
    strains = (0.01, 0.05, 0.15) if quick else (0.01, 0.03, 0.05, 0.1, 0.15, 0.2, 0.25)
    rows = []
    for eps in strains:
        p = -eps / per_pa
        say(f"newton_vs_load: linear peak strain {eps:.2f} (pleural {p:.1f} Pa)")
        prob = _problem(model, p)
        t_lin, lin = timed(lambda prob=prob: prob.solve(rtol=1e-10), repeat)
        row = {"linear_peak_strain": eps, "pleural_pressure_Pa": p,
               "linear_s": t_lin["median_s"], "linear_cg_iterations": lin.info.iterations}
        try:
            t_nl, nl = timed(lambda prob=prob: solve_nonlinear(prob, rtol=1e-8), repeat)
        except NonlinearConvergenceError as exc:
            row.update(converged=False, reached_load_factor=exc.load_factor, error=str(exc))
            rows.append(row)
            continue
        cg = [c for s in nl.attempts for c in s.cg_iterations]
        d = np.linalg.norm(nl.nodal_displacement - lin.nodal_displacement, axis=-1)
        row.update(converged=True, load_steps=len(nl.steps), cut_backs=nl.cut_backs,
                   newton_iterations=nl.newton_iterations,
                   cg_per_newton_mean=float(np.mean(cg)), cg_per_newton_max=int(max(cg)),
                   nonlinear_s=t_nl["median_s"], nonlinear=t_nl,
                   time_ratio=t_nl["median_s"] / t_lin["median_s"],
                   max_difference_mm=float(d.max()),
                   linear_max_displacement_mm=float(np.linalg.norm(
                       lin.nodal_displacement, axis=-1).max()),
                   residuals_first_step=nl.steps[0].residuals)
        rows.append(row)
    return {"lung_voxels": int(model.lungs.sum()), "nu": 0.3, "rows": rows}


def newton_options(quick, repeat, say):
    from voxlung.mechanics.nonlinear import solve_nonlinear, solve_nonlinear_sequence

    model = _model(quick)
    per_pa = _peak_strain(_problem(model, -1.0).solve(rtol=1e-10), model)
    rows = []
    for eps in ((0.05, 0.25) if quick else (0.05, 0.15, 0.25)):
        prob = _problem(model, -eps / per_pa)
        ref = None
        for predictor in (None, "linear"):
            for forcing in ("residual", "ew"):
                say(f"newton_options: strain {eps:.2f}, predictor {predictor}, {forcing}")
                t, sol = timed(lambda prob=prob, p=predictor, f=forcing: solve_nonlinear(
                    prob, rtol=1e-8, predictor=p, forcing=f), repeat)
                u = sol.nodal_displacement
                ref = u if ref is None else ref
                rows.append({"linear_peak_strain": eps, "predictor": predictor or "none",
                             "forcing": forcing, "load_steps": len(sol.steps),
                             "cut_backs": sol.cut_backs,
                             "newton_iterations": sol.newton_iterations,
                             "cg_iterations": sol.cg_iterations,
                             "predictor_cg_iterations": sol.predictor_cg_iterations,
                             "final_relative_residual": sol.steps[-1].residuals[-1],
                             "max_difference_mm": float(np.abs(u - ref).max()),
                             "wall_s": t["median_s"]})
    seq = []
    unit = _problem(model, -1.0).discretise()
    fac = {"p": np.linspace(0.25, 1.0, 4) * 0.2 / per_pa}  # × the −1 Pa pattern
    for predictor in (None, "secant"):
        say(f"newton_options: sequence, predictor {predictor}")
        t, sq = timed(lambda p=predictor: solve_nonlinear_sequence(
            {"p": unit}, fac, rtol=1e-8, predictor=p), repeat)
        seq.append({"predictor": predictor or "none",
                    "newton_iterations": sq.newton_iterations,
                    "cg_iterations": sq.cg_iterations, "cut_backs": sq.cut_backs,
                    "wall_s": t["median_s"]})
    return {"rows": rows, "sequence": {"linear_peak_strain_last": 0.2, "states": 4,
                                       "rows": seq}}


def cycle(quick, repeat, say):
    from voxlung.pipeline.cycle import solve_cycle
    from voxlung.scene import parse_scene

    model = _model(quick)
    V = model.lung_volume_ml
    fractions = (0.05, 0.3) if quick else (0.02, 0.05, 0.1, 0.2, 0.3)
    rows = []
    for frac in fractions:
        doc = {"scene": {"name": "bench nonlinear"}, "volume": {"source": "phantom"},
               "material": {"E": 1000.0, "density": 250.0, "nu": 0.3},
               "loading": {"waveform": "seed", "calibrate": "volume",
                           "target_volume_ml": frac * V},
               "time": {"period_s": 5.0, "inhale_s": 2.0, "dt_s": 1.0 if quick else 0.5},
               "solver": {"rtol": 1e-8},
               "effects": {"gravity": False, "chest_wall": False, "inertia": False}}
        say(f"cycle: tidal volume {frac:.0%} of the lung")
        out = {"tidal_fraction": frac, "tidal_volume_ml": frac * V}
        for name, flag in (("linear", False), ("nonlinear", True)):
            doc["effects"]["nonlinear_geometry"] = flag
            sc = parse_scene(doc)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t, res = timed(lambda sc=sc: solve_cycle(sc, model), repeat)
            out[f"{name}_s"] = t["median_s"]
            out[name] = t
            if flag:
                info = res.stats["nonlinear"]
                out.update(difference_mm_vs_time=info["difference_from_linear_quasistatic_mm"],
                           max_difference_mm=info["max_difference_mm"],
                           newton_iterations=info["newton_iterations"],
                           cg_iterations=info["cg_iterations"], cut_backs=info["cut_backs"],
                           times_s=res.times_s.tolist(), law=sc.material.law,
                           path_mode=info.get("path_mode"), path_nodes=info.get("path_nodes"),
                           path_error_estimate_mm=info.get("path_error_estimate_mm"),
                           newton_per_output=info["newton_iterations"] / res.times_s.size)
            else:
                out["peak_principal_strain_linear"] = res.stats["peak_principal_strain"]
        out["time_ratio"] = out["nonlinear_s"] / out["linear_s"]
        rows.append(out)
    return {"rows": rows}


def newmark_dt(quick, repeat, say):
    from voxlung.mechanics.dynamics import (
        fundamental_frequency,
        lumped_mass,
        newmark_period_error,
        solve_dynamic,
    )

    model = _model(quick)
    rho = np.where(model.lungs, 250.0, 0.0)
    prob = dataclasses.replace(_problem(model, -50.0), density=rho)
    sys_ = prob.discretise()
    vs = tuple(slice(a, b) for a, b in zip(sys_.offset, sys_.stop, strict=True))
    m3 = np.repeat(lumped_mass(rho[vs], model.grid.spacing, units=sys_.units)[..., None], 3, -1)
    w1 = fundamental_frequency(sys_, m3)
    T1 = 2 * math.pi / w1
    t_out = np.arange(7) * (T1 / 4)  # outputs every quarter period over 1.5 T1
    subs = (1, 2, 4) if quick else (1, 2, 4, 8, 16, 32)
    ref_sub = 4 * subs[-1]
    say(f"newmark_dt: T1 = {T1:.4g} s, reference {4 * ref_sub} steps per period")
    def ramp(t):  # quintic smoothstep over one period (s, s', s'' continuous)
        x = min(t / T1, 1.0)
        return x ** 3 * (10.0 - 15.0 * x + 6.0 * x ** 2)

    ref = solve_dynamic(prob, t_out, ramp, substeps=ref_sub, period_error=None, rtol=1e-10,
                        system=sys_)
    rows = []
    for sub in subs:
        dt = T1 / 4 / sub
        t, sol = timed(lambda sub=sub: solve_dynamic(prob, t_out, ramp, substeps=sub,
                                                      period_error=None, rtol=1e-10,
                                                      system=sys_), repeat)
        err = np.linalg.norm(sol.nodal_displacement - ref.nodal_displacement, axis=-1).max()
        rows.append({"steps_per_period": 4 * sub, "dt_s": dt,
                     "predicted_period_error": newmark_period_error(w1 * dt),
                     "max_error_mm": float(err), "wall_s": t["median_s"], "timing": t,
                     "cg_iterations_mean": float(sol.cg_iterations.mean())})
    peak = float(np.linalg.norm(ref.nodal_displacement, axis=-1).max())
    return {"fundamental_Hz": w1 / (2 * math.pi), "T1_s": T1, "peak_displacement_mm": peak,
            "rows": rows, "bar": _bar_periods(quick)}


def _bar_periods(quick):
    """The 1-D bar (ν = 0, fixed–free, 20 voxels) started in its first mode: measured period
    error vs dt against the trapezoidal rule's (ωΔt)²/12 + the lumped mass's (kh)²/24."""
    from voxlung.mechanics import Dirichlet, MechanicsProblem
    from voxlung.mechanics.analytic import box_grid
    from voxlung.mechanics.dynamics import newmark_period_error, solve_dynamic

    n, L = 20, 40.0
    T1 = 4 * L * 1e-3 / 1.0  # E = ρ = 1000: c = 1 m/s
    prob = MechanicsProblem(box_grid((1, 1, n), (L / n, 1.0, 1.0)), np.ones((1, 1, n), bool),
                            1000.0, nu=0.0, density=1000.0,
                            fixed_nodes=(Dirichlet.roller("-x"), Dirichlet.roller("-y"),
                                         Dirichlet.roller("-z")))
    x = np.arange(n + 1) * (L / n)
    u0 = np.zeros((2, 2, n + 1, 3))
    u0[..., 0] = 0.1 * np.sin(np.pi * x / (2 * L))
    rows = []
    for spp in ((10, 20, 40) if quick else (10, 20, 40, 80, 160)):
        t = np.arange(0.0, 3.2 * T1, T1 / spp)
        sol = solve_dynamic(prob, t, lambda _t: 0.0, u0=u0, period_error=None, rtol=1e-12)
        y = sol.nodal_displacement[:, 0, 0, -1, 0]
        i = np.flatnonzero(np.sign(y[:-1]) * np.sign(y[1:]) < 0)
        tc = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
        Tm = 2.0 * float(np.mean(np.diff(tc)))
        rows.append({"steps_per_period": spp, "measured_period_error": Tm / T1 - 1.0,
                     "predicted": newmark_period_error(2 * math.pi / spp)
                     + (math.pi / (2 * n)) ** 2 / 24})
    return {"voxels": n, "f1_exact_Hz": 1.0 / T1, "rows": rows}


# ------------------------------------------------------------------ driver
def _warm_up():
    """Compile the kernels on a tiny case (untimed)."""
    from voxlung.mechanics import Dirichlet, MechanicsProblem
    from voxlung.mechanics.analytic import box_grid
    from voxlung.mechanics.dynamics import solve_dynamic
    from voxlung.mechanics.nonlinear import solve_nonlinear

    p = MechanicsProblem(box_grid((2, 2, 2), (1.0, 1.0, 1.0)), np.ones((2, 2, 2), bool), 1000.0,
                         nu=0.3, density=1000.0, fixed_nodes=(Dirichlet.clamp("-z"),),
                         pressure=-10.0)
    solve_nonlinear(p)
    solve_dynamic(p, np.arange(3) * 1e-4)


def run(quick=False, *, repeat=None, threads=None, verbose=False, sections=SECTIONS,
        popi=False):
    if threads is not None:
        import numba

        numba.set_num_threads(int(threads))
    repeat = repeat if repeat is not None else (1 if quick else 3)
    say = print if verbose else (lambda s: None)
    t0 = time.perf_counter()
    _warm_up()
    out = {"config": {"quick": quick, "repeat": repeat, "sections": list(sections)}}
    for name in SECTIONS:
        if name in sections:
            out[name] = globals()[name](quick, repeat, say)
    if popi:
        import bench_poro

        out["popi"] = bench_poro.popi_case(say=say)
    out["total_s"] = time.perf_counter() - t0
    return out


#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Newton against the load (toy lungs, SVK, adaptive load steps)",
          "newton_vs_load.rows",
          ["linear_peak_strain", "load_steps", "cut_backs", "newton_iterations",
           "cg_per_newton_mean", "nonlinear_s", "linear_s", "time_ratio", "max_difference_mm",
           "reached_load_factor"]),
    table("Newton options: predictor and forcing (toy lungs, SVK, rtol 1e-8)",
          "newton_options.rows",
          ["linear_peak_strain", "predictor", "forcing", "newton_iterations", "cg_iterations",
           "predictor_cg_iterations", "final_relative_residual", "max_difference_mm",
           "wall_s"]),
    table("Newton options: a sequence of 4 pressure increments", "newton_options.sequence.rows",
          ["predictor", "newton_iterations", "cg_iterations", "cut_backs", "wall_s"]),
    table("Linear against nonlinear cycle", "cycle.rows",
          [("tidal_fraction", "tidal_fraction", ".0%"), "linear_s", "nonlinear_s",
           "time_ratio", "max_difference_mm", "newton_iterations"]),
    table("Newmark: error against the step (toy lungs)", "newmark_dt.rows",
          ["steps_per_period", "dt_s", ("predicted_period_error", "predicted_period_error",
                                        ".2%"), "max_error_mm", "wall_s"]),
    table("Newmark: period error of the 1-D bar", "newmark_dt.bar.rows",
          ["steps_per_period", ("measured_period_error", "measured_period_error", ".3%"),
           ("predicted", "predicted", ".3%")]),
    table("Effect costs on the POPI lungs", "popi.sets",
          ["wall_s", "ratio_to_linear_drained", "newton_iterations", "cg_iterations",
           "output_times_reached", "error"], key="set"),
]
DESCRIPTION = __doc__.splitlines()[0]


def run_benchmark(path, quick: bool = False, **kw) -> dict:
    """Run the benchmark; write its JSON document to ``path`` and the markdown beside it
    (``voxlung bench``)."""
    return publish(path, "nonlinear", run(quick, **kw), quick=quick, description=DESCRIPTION,
                   tables=TABLES, echo=False)


def print_summary(r: dict) -> None:
    if "newton_vs_load" in r:
        print("Newton vs load (toy lungs, SVK, adaptive load steps)")
        print(" strain  steps cut  newton  cg/newton  nl_s   lin_s  ratio  max|du| mm")
        for row in r["newton_vs_load"]["rows"]:
            if not row["converged"]:
                print(f" {row['linear_peak_strain']:6.2f}  stopped at load factor "
                      f"{row['reached_load_factor']:.3f}")
                continue
            print(f" {row['linear_peak_strain']:6.2f} {row['load_steps']:6d} "
                  f"{row['cut_backs']:3d} {row['newton_iterations']:7d} "
                  f"{row['cg_per_newton_mean']:10.1f} {row['nonlinear_s']:6.2f} "
                  f"{row['linear_s']:6.2f} {row['time_ratio']:6.1f} "
                  f"{row['max_difference_mm']:10.3f}")
    if "newton_options" in r:
        print("\nNewton options (toy lungs, rtol 1e-8)")
        print(" strain  predictor forcing   newton  cg  (+pred cg)  final res  max|du| mm")
        for row in r["newton_options"]["rows"]:
            print(f" {row['linear_peak_strain']:6.2f}  {row['predictor']:9s} "
                  f"{row['forcing']:8s} {row['newton_iterations']:6d} "
                  f"{row['cg_iterations']:4d} {row['predictor_cg_iterations']:8d} "
                  f"{row['final_relative_residual']:11.1e} {row['max_difference_mm']:10.2e}")
        for row in r["newton_options"]["sequence"]["rows"]:
            print(f" sequence of 4, predictor {row['predictor']}: "
                  f"{row['newton_iterations']} Newton, {row['cg_iterations']} CG")
    if "cycle" in r:
        print("\nlinear vs nonlinear cycle")
        for row in r["cycle"]["rows"]:
            print(f" tidal {row['tidal_fraction']:.0%}: linear {row['linear_s']:.2f} s, "
                  f"nonlinear {row['nonlinear_s']:.2f} s ({row['time_ratio']:.1f}x), max "
                  f"difference {row['max_difference_mm']:.3f} mm, "
                  f"{row['newton_iterations']} Newton its")
    if "newmark_dt" in r:
        nm = r["newmark_dt"]
        print(f"\nNewmark dt (toy lungs, f1 = {nm['fundamental_Hz']:.3g} Hz, peak "
              f"{nm['peak_displacement_mm']:.3g} mm)")
        for row in nm["rows"]:
            print(f" {row['steps_per_period']:6d} steps/T1: error {row['max_error_mm']:.3e} mm,"
                  f" predicted period error {row['predicted_period_error']:.2%}, "
                  f"{row['wall_s']:.2f} s")
        for row in nm["bar"]["rows"]:
            print(f" bar {row['steps_per_period']:4d} steps/T1: period error "
                  f"{row['measured_period_error']:.3%} (predicted {row['predicted']:.3%})")
    if "popi" in r:
        import bench_poro

        print()
        bench_poro.print_effect_costs(r["popi"])
    print(f"\ntotal {r['total_s']:.1f} s")


def _arguments(ap) -> None:
    ap.add_argument("--repeat", type=int, default=None,
                    help="timed runs per case (default 1 quick, 3 full)")
    ap.add_argument("--threads", type=int, default=None, help="numba threads")
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("-v", "--verbose", action="store_true", help="say what runs")
    ap.add_argument("--popi", action="store_true",
                    help="add the effect costs on the POPI lungs (bench_poro's section)")


def main(argv=None) -> int:
    return bench_main("nonlinear", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="small lattice, short tables", arguments=_arguments,
                      after=lambda doc: print_summary(doc["results"]))


if __name__ == "__main__":
    sys.exit(main())
