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
inverse's lattice. A second table sweeps the knobs (stages / block edge, L-BFGS iterations) on
one case: accuracy against time. A third (``intervals``) asks how far the data constrain the 8×
stiff balls (10 and 15 mm, exact data): the Laplace posterior around each method's E* (rank
40), the 90 % credible interval of the ball's log contrast with a 10 mm shell
(:func:`voxlung.inverse.uncertainty.region_interval`; and with the rest of the lungs), whether
it contains the true contrast and the bound rule's verdict ("bounded below only" where the data
do not shrink the prior's sd of that contrast by 10 %), and the data's own verdict without the
Gaussian: the change of the misfit, in units of the noise model's σ², when E* in the ball is
raised to the true contrast (below 2.71, the 90 % point of χ²₁, the data do not exclude the
truth); and, per ~20 mm block of the lungs (4 × 4 × 4 voxels), the Spearman correlation of the
posterior sd of the block's mean log E with its actual |log error|. One timed run per row (each
is seconds to a minute), after a warm-up estimate.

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


#: the shell of lung a ball's contrast interval compares with, mm (the flagship's)
SHELL_MM = 10.0
#: the posterior of the intervals table: rank and oversampling (the command's defaults)
POST_RANK, POST_OVERSAMPLING = 40, 10
#: the blocks of the sd-against-error correlation: edge in voxels (20 mm at 5 mm)
SD_BLOCK = 4


def _block_regions(mask: np.ndarray, k: int) -> list[np.ndarray]:
    """The mask cut into cubes of ``k`` voxels (those holding ≥ k³/2 mask voxels)."""
    idx = np.indices(mask.shape) // k
    n = [int(np.ceil(s / k)) for s in mask.shape]
    lab = (idx[0] * n[1] + idx[1]) * n[2] + idx[2]
    out = []
    for b in np.unique(lab[mask]):
        r = mask & (lab == b)
        if r.sum() >= k ** 3 / 2:
            out.append(r)
    return out


def intervals(*, radii, contrast: float, maxiter: int, methods=("h1", "tv")) -> dict:
    """The posterior interval of each stiff ball's contrast and the sd-error correlation."""
    from scipy import stats

    from voxlung.inverse.uncertainty import posterior, region_interval

    rows = []
    for radius in radii:
        case = make_inverse_case("inclusion", shape=_shape(radius), inclusion_radius_mm=radius,
                                 inclusion_contrast=contrast)
        sens = sensitivity(case)
        X = case.problem.grid.voxel_centres()
        d = np.linalg.norm(X - np.asarray(case.info["inclusion_centre_mm"]), axis=-1)
        shell = case.mask & ~case.inclusion & (d <= radius + SHELL_MM)  # as the flagship's
        true_c = float(np.exp(np.mean(np.log(case.E_true[case.inclusion]))
                              - np.mean(np.log(case.E_true[shell]))))
        for name in methods:
            est, dt = _estimate(case, _methods(0.0)[name], maxiter)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                post = posterior(case.problem, est, weight=case.weight, regions=case.regions,
                                 rank=min(POST_RANK, est.parameterisation[-1]["n"]),
                                 oversampling=POST_OVERSAMPLING)
            t_post = time.perf_counter() - t0
            iv = region_interval(post, case.inclusion, shell)
            rest = region_interval(post, case.inclusion)  # against both lungs' rest
            lo, hi = iv["contrast_interval"]
            sd, err = [], []
            m = case.mask
            logerr = np.abs(np.log(est.E[m] / case.E_true[m]))
            for r in _block_regions(case.mask, SD_BLOCK):
                sd.append(np.sqrt(post.linear_variance(post.weights_of(r))[0]))
                err.append(abs(float(np.mean(np.log(est.E[r])) - np.mean(np.log(
                    case.E_true[r])))))
            # the data's own verdict on the true contrast (nonlinear, no Gaussian): E* with
            # the ball raised to the true contrast, the misfit's change in units of σ²
            obj = make_objective(case.problem, case.u_target, case.weight)
            sigma = post.info["noise"]["sigma_mm"]
            J0 = obj.misfit(obj.theta_of(est.E))[0]
            up = np.where(case.inclusion, est.E * true_c / iv["contrast"], est.E)
            J1, _, rms1 = obj.misfit(obj.theta_of(up))
            rows.append({"radius_mm": radius, "contrast": contrast, "method": name,
                         "true_geo_contrast": true_c, "posterior_contrast": iv["contrast"],
                         "interval_lo": lo, "interval_hi": hi,
                         "contains_truth": bool(lo <= true_c <= hi),
                         "sd_ratio": iv["sd_ratio"], "bound": iv["bound"],
                         "contrast_sd_log": iv["contrast_sd_log"],
                         "contrast_prior_sd_log": iv["contrast_prior_sd_log"],
                         "vs_rest_interval": rest["contrast_interval"],
                         "vs_rest_sd_ratio": rest["sd_ratio"], "vs_rest_bound": rest["bound"],
                         "parameters": int(post.m_map.size),
                         "sigma_mm": post.info["noise"]["sigma_mm"],
                         "misfit_rms_mm": est.misfit_rms_mm,
                         "misfit_rms_at_true_contrast_mm": rms1,
                         "truth_misfit_rms_mm": sens["misfit_true_mm"],
                         "truth_contrast_div4_misfit_rms_mm": sens["misfit_contrast_div4_mm"],
                         "delta_chi2_at_true_contrast": 2.0 * (J1 - J0) / sigma ** 2,
                         "hessian_products": post.n_hessian_products,
                         "estimate_s": dt, "posterior_s": t_post,
                         "sd_blocks": len(sd),
                         "spearman_sd_error_blocks": float(stats.spearmanr(sd, err)[0]),
                         "spearman_sd_error_voxels": float(stats.spearmanr(
                             post.std_logE[m], logerr)[0])})
            r = rows[-1]
            print(f"interval r={radius} {name}: {r['posterior_contrast']:.2f} "
                  f"[{lo:.2f}, {hi:.2f}] true {true_c:.2f} {r['bound']}; sd-error rho "
                  f"{r['spearman_sd_error_blocks']:.2f} ({len(sd)} blocks)", flush=True)
    return {"rows": rows, "rank": POST_RANK, "oversampling": POST_OVERSAMPLING,
            "sd_block_mm": 5.0 * SD_BLOCK, "level": 0.9}


def run_benchmark(path, *, quick: bool = False) -> dict:
    # warm-up: numba and the solver caches
    warm = make_inverse_case("inclusion", shape=(12, 10, 16), inclusion_radius_mm=5.0)
    _estimate(warm, {"stages": ("regions", "adaptive"), "block": 2, "regularisation": "tv"}, 2)
    if quick:
        results = {"sweep": sweep(radii=(10.0,), contrasts=(0.35, 8.0), noises=(0.0, 0.5),
                                  maxiter=15),
                   "knobs": knobs(radius=10.0, contrast=8.0, maxiters=(15,)),
                   "intervals": intervals(radii=(10.0,), contrast=8.0, maxiter=15,
                                          methods=("h1",))}
    else:
        results = {"sweep": sweep(radii=(5.0, 10.0, 15.0), contrasts=(0.35, 3.0, 8.0),
                                  noises=(0.0, 0.5), maxiter=20),
                   "knobs": knobs(radius=10.0, contrast=8.0, maxiters=(10, 30)),
                   "intervals": intervals(radii=(10.0, 15.0), contrast=8.0, maxiter=20)}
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
          table("How far the data constrain the 8x stiff balls (exact data): posterior 90 % "
                "interval of the ball's geometric contrast with a 10 mm shell",
                "intervals.rows",
                ["radius_mm", "method", "true_geo_contrast", "posterior_contrast",
                 "interval_lo", "interval_hi", "contains_truth", "sd_ratio", "bound",
                 "delta_chi2_at_true_contrast", "sigma_mm", "spearman_sd_error_blocks",
                 "sd_blocks", "posterior_s"]),
          table("Accuracy against time (radius 10 mm, 8x)", "knobs.rows",
                ["grid", "maxiter", "parameters", "recovered_contrast", "true_contrast",
                 "median_error", "solves", "time_s"])]


def main(argv=None) -> int:
    return bench_main("inclusions", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="one radius, two contrasts, one knob setting (minutes)")


if __name__ == "__main__":
    sys.exit(main())
