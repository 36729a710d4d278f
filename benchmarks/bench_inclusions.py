"""Inclusions benchmark: how much of a stiff or soft ball the inverse recovers, and at what cost.

On :func:`voxlung.cases.inverse.make_inverse_case` ``kind="inclusion"`` (two ellipsoid lungs,
uniform 1 kPa, one ball of a given radius and contrast in the lower left lung; data from the
2× finer lattice, no inverse crime; optional Gaussian noise per component), each method
estimates E and the table gives the recovered contrast (mean E in the ball / mean E outside,
:meth:`InverseCase.contrast`) against the truth on the inverse's lattice, the median voxel
error, the misfit, the solves and the time. Methods:

``h1``
    The default: regions → blocks of 4 → voxels, H¹, ``reg_weight="auto"``.
``tv``
    regions → blocks of 2, TV on log E (ε = 0.1), β = 0.1 × the ``"auto"`` β.
``tv-adaptive``
    regions → ``"adaptive"`` blocks from edge 4, TV (ε = 0.1), the same β.
``tv-discrepancy`` (noisy data only)
    As ``tv`` with ``reg_weight="discrepancy"`` (τ = 1.1, σ the added noise).
``tv-discrepancy-1.02`` (noisy data only)
    As ``tv-discrepancy`` with τ = 1.02: with ~10⁴ data the
    noise's own misfit varies by ~1.5 %, and τ = 1.1 (21 % in the squared misfit) leaves a
    ball's signal unexplained.

Each case also records the data's sensitivity to the ball: the misfit RMS of the true E and
of the true E with the ball's contrast divided by 4 (8× → 2×), both forward solves on the
inverse's lattice. A second table sweeps the knobs (stages / block edge, L-BFGS iterations)
on one case: accuracy against time. One timed run per row (each is seconds to a minute),
after a warm-up estimate.

    python benchmarks/bench_inclusions.py --json inclusions.json          # ~20 min, 2 cores
    python benchmarks/bench_inclusions.py --json inclusions.json --quick  # a few minutes
    voxlung bench inclusions --json inclusions.json                       # the same
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import publish, table  # noqa: E402

from voxlung.cases.inverse import INCLUSION_SHAPE, make_inverse_case  # noqa: E402
from voxlung.inverse import estimate_modulus, make_objective  # noqa: E402

DESCRIPTION = __doc__.splitlines()[0]
SHAPE = (18, 14, 24)          # 5 mm voxels: balls up to ~10 mm radius fit the left lung
#: (beyond 10 mm the factory's default (24, 20, 32), up to ~19 mm)
TV_EPS = 0.1
TV_BETA_FACTOR = 0.1
#: "recovered": the estimated contrast within 50 % of the true one (on log scale: the ratio
#: of the recovered to the true contrast in [1/1.5, 1.5])
RECOVERED = 0.5


def _methods(noise: float) -> dict:
    m = {"h1": {},
         "tv": {"stages": ("regions", "blocks"), "block": 2, "regularisation": "tv",
                "tv_eps": TV_EPS, "reg_weight": "auto*0.1"},
         "tv-adaptive": {"stages": ("regions", "adaptive"), "block": 4,
                         "regularisation": "tv", "tv_eps": TV_EPS, "reg_weight": "auto*0.1"}}
    if noise > 0:
        m["tv-discrepancy"] = {"stages": ("regions", "blocks"), "block": 2,
                               "regularisation": "tv", "tv_eps": TV_EPS,
                               "reg_weight": "discrepancy", "noise_mm": noise}
        m["tv-discrepancy-1.02"] = {
            "stages": ("regions", "blocks"), "block": 2, "regularisation": "tv",
            "tv_eps": TV_EPS, "reg_weight": "discrepancy", "noise_mm": noise,
            "discrepancy_tau": 1.02}
    return m


def _auto_beta(case) -> float:
    """The ``"auto"`` β of the case (from a one-iteration regions fit's report)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_modulus(case.problem, case.u_target, weight=case.weight,
                               regions=case.regions, stages=("regions",), maxiter=1)
    return float(est.regularisation["weight"])


def _estimate(case, kw: dict, maxiter: int):
    kw = dict(kw)
    if kw.get("reg_weight") == "auto*0.1":
        kw["reg_weight"] = TV_BETA_FACTOR * _auto_beta(case)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_modulus(case.problem, case.u_target, weight=case.weight,
                               regions=case.regions, maxiter=maxiter, **kw)
    return est, time.perf_counter() - t0


def _row(case, est, dt: float, **extra) -> dict:
    true = case.contrast(case.E_true)
    got = case.contrast(est.E)
    return {**extra, "true_contrast": true, "recovered_contrast": got,
            "contrast_ratio": got / true,
            "recovered": bool(abs(np.log(got / true)) <= np.log(1 + RECOVERED)),
            "median_error": float(np.median(case.relative_error(est.E))),
            "misfit_rms_mm": est.misfit_rms_mm, "parameters": est.parameterisation[-1]["n"],
            "solves": est.n_forward + est.n_adjoint, "time_s": dt,
            "beta": est.regularisation["weight"],
            "rule": est.regularisation["rule"][:40]}


def sensitivity(case) -> dict:
    """Misfit RMS (mm) of the true E and of the true E with the ball's contrast / 4."""
    obj = make_objective(case.problem, case.u_target, case.weight)
    E = case.E_true
    E4 = np.where(case.inclusion, E / 4.0, E)
    r_true = obj.misfit(obj.theta_of(E))[2]
    r_4 = obj.misfit(obj.theta_of(E4))[2]
    return {"misfit_true_mm": r_true, "misfit_contrast_div4_mm": r_4,
            "misfit_uniform_mm": obj.misfit(obj.theta_of(np.where(case.mask, 1000.0, 0.0)))[2]}


def _shape(radius: float) -> tuple:
    """The lattice of a ball: :data:`SHAPE` up to 10 mm, the factory's larger default beyond."""
    return SHAPE if radius <= 10.0 else INCLUSION_SHAPE


def sweep(*, radii, contrasts, noises, maxiter: int) -> dict:
    rows, cases = [], []
    for radius in radii:
        for contrast in contrasts:
            base = make_inverse_case("inclusion", shape=_shape(radius),
                                     inclusion_radius_mm=radius, inclusion_contrast=contrast)
            s = sensitivity(base)
            cases.append({"radius_mm": radius, "contrast": contrast,
                          "shape": list(_shape(radius)),
                          "ball_voxels": int(base.inclusion.sum()),
                          "true_contrast_on_lattice": base.contrast(base.E_true), **s})
            for noise in noises:
                case = base.with_noise(noise, seed=1) if noise > 0 else base
                for name, kw in _methods(noise).items():
                    est, dt = _estimate(case, kw, maxiter)
                    rows.append(_row(case, est, dt, radius_mm=radius, contrast=contrast,
                                     noise_mm=noise, method=name))
                    r = rows[-1]
                    print(f"r={radius} c={contrast} noise={noise} {name}: "
                          f"{r['recovered_contrast']:.2f}/{r['true_contrast']:.2f} "
                          f"med {r['median_error']:.3f} {dt:.1f}s", flush=True)
    smallest = []
    for noise in noises:
        for name in sorted({r["method"] for r in rows}):
            ok = [r["radius_mm"] for r in rows if r["noise_mm"] == noise
                  and r["method"] == name and r["recovered"]
                  and all(q["recovered"] for q in rows if q["noise_mm"] == noise
                          and q["method"] == name and q["radius_mm"] == r["radius_mm"])]
            if any(r["method"] == name and r["noise_mm"] == noise for r in rows):
                smallest.append({"noise_mm": noise, "method": name,
                                 "smallest_radius_recovered_mm": min(ok) if ok else None})
    return {"rows": rows, "cases": cases, "smallest": smallest}


def knobs(*, radius: float, contrast: float, maxiters) -> dict:
    case = make_inverse_case("inclusion", shape=SHAPE, inclusion_radius_mm=radius,
                             inclusion_contrast=contrast)
    grids = {"tv regions+blocks4": {"stages": ("regions", "blocks"), "block": 4},
             "tv regions+blocks2": {"stages": ("regions", "blocks"), "block": 2},
             "tv regions+blocks4+voxels": {"stages": ("regions", "blocks", "voxels"),
                                           "block": 4},
             "tv regions+adaptive4": {"stages": ("regions", "adaptive"), "block": 4}}
    rows = []
    for name, g in grids.items():
        for m in maxiters:
            kw = {**g, "regularisation": "tv", "tv_eps": TV_EPS, "reg_weight": "auto*0.1"}
            est, dt = _estimate(case, kw, m)
            rows.append(_row(case, est, dt, grid=name, maxiter=m))
    return {"radius_mm": radius, "contrast": contrast, "rows": rows}


def run_benchmark(path, *, quick: bool = False) -> dict:
    # warm-up: numba and the solver caches
    warm = make_inverse_case("inclusion", shape=(12, 10, 16), inclusion_radius_mm=5.0)
    _estimate(warm, {"stages": ("regions", "adaptive"), "block": 2, "regularisation": "tv"}, 2)
    if quick:
        results = {"sweep": sweep(radii=(10.0,), contrasts=(0.35, 8.0), noises=(0.0, 0.5),
                                  maxiter=15),
                   "knobs": knobs(radius=10.0, contrast=8.0, maxiters=(15,))}
    else:
        results = {"sweep": sweep(radii=(5.0, 10.0, 15.0), contrasts=(0.35, 3.0, 8.0),
                                  noises=(0.0, 0.5), maxiter=20),
                   "knobs": knobs(radius=10.0, contrast=8.0, maxiters=(10, 30))}
    results["shape"] = {"radius <= 10 mm": list(SHAPE), "radius > 10 mm": list(INCLUSION_SHAPE)}
    results["spacing_mm"] = 5.0
    results["note"] = (f"TV eps {TV_EPS}, beta {TV_BETA_FACTOR} x the auto beta; recovered = "
                       f"estimated contrast within {RECOVERED:.0%} of the true one")
    return publish(path, "inclusions", results, quick=quick, description=DESCRIPTION,
                   tables=TABLES)


TABLES = [table("Recovered contrast per ball, noise and method", "sweep.rows",
                ["radius_mm", "contrast", "noise_mm", "method", "true_contrast",
                 "recovered_contrast", "contrast_ratio", "median_error", "misfit_rms_mm",
                 "parameters", "solves", "time_s"]),
          table("Data sensitivity to the ball (misfit RMS, mm)", "sweep.cases",
                ["radius_mm", "contrast", "shape", "ball_voxels", "true_contrast_on_lattice",
                 "misfit_true_mm", "misfit_contrast_div4_mm", "misfit_uniform_mm"]),
          table("Smallest ball recovered within 50 % of its contrast (every contrast)",
                "sweep.smallest", ["noise_mm", "method", "smallest_radius_recovered_mm"]),
          table("Accuracy against time (radius 10 mm, 8x)", "knobs.rows",
                ["grid", "maxiter", "parameters", "recovered_contrast", "true_contrast",
                 "median_error", "solves", "time_s"])]


def main(argv=None) -> int:
    return bench_main("inclusions", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="one radius, two contrasts, one knob setting (minutes)")


if __name__ == "__main__":
    sys.exit(main())
