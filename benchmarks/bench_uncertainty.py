"""Uncertainty benchmark: the cost of E* and its Laplace posterior, and the error of the rank.

On the POPI lungs at 4 mm (:func:`voxlung.cases.lungs.ct_lung_problem` with ``downsample=2``:
the lungs segmented from the 2 mm CT, apex and hilum anchored, a pleural pressure of
-100 Pa), a synthetic truth — log E linear along SI from 4 kPa (base) to 0.5 kPa (apex), as
the ``gradient-nodule`` inverse case — gives the data (its forward solve plus Gaussian noise
of :data:`NOISE_MM` per component). Then, in one process after a warm-up on a tiny case:

* ``estimate``: E* (:func:`voxlung.inverse.estimate_modulus`, blocks then voxels), its time
  and solves;
* ``ranks``: the posterior (:func:`voxlung.inverse.uncertainty.posterior`) at each rank of
  :data:`RANKS` (oversampling 10): time, Hessian products, solves, the trace of R, and its
  error against the largest rank (relative change of the eigenvalues they share, median and
  95th percentile of |sd_r / sd_max − 1| over the lung voxels), the coverage of the 90 %
  interval of the truth (a check of scale, not a calibration: the truth is no draw from the
  prior) and the Spearman correlation of the posterior sd with |log(E*/E_true)| per lung
  third.

Targets (issue 26): E* + posterior at the default rank ≤ 10 min on 2 cores and ≤ 100 Hessian
products. One timed run per setting (each is minutes): ``repeats: 1``.

    python benchmarks/bench_uncertainty.py --json bench-results/uncertainty.json
    python benchmarks/bench_uncertainty.py --quick     # a small phantom-free smoke test
    voxlung bench uncertainty --json uncertainty.json  # the same

``--quick`` runs the two-ellipsoid inverse case (5 mm) instead of POPI, ranks 5 and 10.
Nothing is written but the ``--json`` file and its markdown page. POPI data citation:
J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a point-validated
pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import _popi  # noqa: E402
from benchmarks._runner import main as bench_main  # noqa: E402
from benchmarks._runner import peak_rss_mb, publish, table, target_row  # noqa: E402

#: ranks of the sweep (oversampling :data:`OVERSAMPLING`); the last is the reference and the
#: command's default (2 (40 + 10) = 100 Hessian products)
RANKS = (10, 25, 40)
OVERSAMPLING = 10
#: noise of the synthetic data per component, mm
NOISE_MM = 0.2
#: targets: E* + posterior at the default rank on 2 cores, and its Hessian products
TIME_LIMIT_S = 600.0
PRODUCTS_LIMIT = 100


def _truth(grid, mask) -> np.ndarray:
    """log-linear along SI: 4 kPa at the lungs' base to 0.5 kPa at their apex (Pa)."""
    idx = np.argwhere(mask)
    z = grid.world_from_index(idx[:, ::-1].astype(float))[:, 2]
    t = (z - z.min()) / max(z.max() - z.min(), 1e-9)
    E = np.zeros(mask.shape)
    E[tuple(idx.T)] = np.exp(np.log(4000.0) + t * (np.log(500.0) - np.log(4000.0)))
    return E


def _case(quick: bool, seed: int = 0, downsample: int = 2):
    """``(problem at E0 = 1 kPa, u_data, E_true, label)``; ``downsample`` of the 2 mm CT."""
    from voxlung.cases.lungs import ct_lung_problem

    if quick:
        from voxlung.cases.inverse import make_inverse_case

        c = make_inverse_case("gradient-nodule", shape=(12, 10, 14), noise_mm=NOISE_MM,
                              seed=seed)
        return c.problem, c.u_target, c.E_true, "inverse case gradient-nodule (5 mm, 536 voxels)"
    path = _popi.ct_path("2mm")
    problem, grid = ct_lung_problem(path, downsample=downsample)
    E_true = _truth(grid, problem.mask)
    truth = dataclasses.replace(problem, E=E_true)
    u = truth.solve(rtol=1e-10).displacement
    rng = np.random.default_rng(seed)
    u = np.where(problem.mask[..., None], u + NOISE_MM * rng.standard_normal(u.shape), 0.0)
    p0 = dataclasses.replace(problem, E=np.where(problem.mask, 1000.0, 0.0))
    return p0, u, E_true, (f"POPI phase 00 at {2 * downsample} mm: {int(problem.mask.sum())} "
                           "lung voxels, "
                           "apex + hilum anchored, -100 Pa, E log-linear SI 4 kPa -> 0.5 kPa, "
                           f"noise {NOISE_MM} mm")


def _thirds(grid, mask) -> list[np.ndarray]:
    idx = np.argwhere(mask)
    z = grid.world_from_index(idx[:, ::-1].astype(float))[:, 2]
    cuts = np.linspace(z.min(), z.max(), 4)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        sel = (z >= a) & ((z < b) if b < cuts[-1] else (z <= b))
        m = np.zeros(mask.shape, bool)
        m[tuple(idx[sel].T)] = True
        out.append(m)
    return out


def _say(text: str) -> None:
    print(f"bench uncertainty: {text}", file=sys.stderr, flush=True)


def _posterior_row(problem, est, E_true, rank, ref=None) -> tuple[dict, object]:
    from scipy import stats

    from voxlung.inverse.uncertainty import identifiability_summary, posterior

    t0, c0 = time.perf_counter(), time.process_time()
    post = posterior(problem, est, rank=rank, oversampling=OVERSAMPLING, rtol=1e-8)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    mask = problem.mask
    sd = post.std_logE[mask]
    err = np.abs(np.log(est.E[mask] / E_true[mask]))
    z = 1.6448536269514722
    row = {"rank": rank, "oversampling": OVERSAMPLING, "time_s": dt, "cpu_s": cpu,
           "n_parameters": int(post.m_map.size),
           "hessian_products": post.n_hessian_products,
           "tangent_solves": post.n_hessian_products, "adjoint_solves": post.n_hessian_products,
           "cg_iterations": post.info["solves"]["cg_iterations"],
           "trace_R": post.data_determined, "lambda_max": float(post.eigenvalues[0]),
           "lambda_min": float(post.eigenvalues[-1]),
           "sd_logE_median": float(np.median(sd)),
           "coverage_90": float(np.mean(err <= z * sd)),
           "not_identifiable_fraction": identifiability_summary(post)["fraction"],
           "diag_method": post.diag_method}
    thirds = _thirds(problem.grid, mask)
    s3 = [float(np.median(post.std_logE[t])) for t in thirds]
    e3 = [float(np.median(np.abs(np.log(est.E[t] / E_true[t])))) for t in thirds]
    row["sd_by_third"], row["abs_log_error_by_third"] = s3, e3
    row["spearman_sd_error_thirds"] = float(stats.spearmanr(s3, e3)[0])
    row["spearman_sd_error_voxels"] = float(stats.spearmanr(sd, err)[0])
    if ref is not None:
        k = min(rank, ref.rank)
        lam_err = np.abs(post.eigenvalues[:k] / ref.eigenvalues[:k] - 1.0)
        sd_err = np.abs(sd / ref.std_logE[mask] - 1.0)
        row.update(eig_rel_change_max=float(lam_err.max()),
                   sd_rel_change_median=float(np.median(sd_err)),
                   sd_rel_change_p95=float(np.quantile(sd_err, 0.95)))
    return row, post


def run_benchmark(json_path=None, *, quick: bool = False, threads: int = 2,
                  ranks: str | None = None, downsample: int = 2) -> dict:
    """Run the benchmark and return its document (``json_path``: written with its markdown
    page beside it). ``quick``: the small inverse case instead of POPI (a smoke test);
    ``ranks``: comma-separated ranks instead of :data:`RANKS` (a reduced run);
    ``downsample``: of the 2 mm CT (2: the 4 mm target lattice; 4: 8 mm, a reduced run)."""
    import os

    import numba

    from voxlung.inverse import estimate_modulus

    results: dict = {"threads": threads, "repeats": 1,
                     "load_average_at_start": list(os.getloadavg())}
    if ranks:
        ranks = tuple(sorted(int(r) for r in ranks.split(",")))
        results["reduced"] = f"ranks {ranks} instead of {RANKS}"
    else:
        ranks = (5, 10) if quick else RANKS
    try:
        problem, u, E_true, label = _case(quick, downsample=downsample)
        if downsample != 2 and not quick:
            results["reduced"] = (results.get("reduced", "") + f"; {2 * downsample} mm "
                                  "instead of 4 mm").lstrip("; ")
    except _popi.Unavailable as exc:
        results["reason"] = str(exc)
        problem = None
    if problem is not None:
        results["input"] = label
        _say(label)
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        # warm numba on the tiny case (not timed)
        wp, wu, wE, _ = _case(True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            west = estimate_modulus(wp, wu, stages=("blocks",), maxiter=2, progress=False)
        _posterior_row(wp, west, wE, 2)
        _say("warm; estimating E*")
        t0, c0 = time.perf_counter(), time.process_time()
        from voxlung.scene import SolverSpec

        # the command's stage tolerance (estimate-modulus --ftol), not the library's 1e-10
        est = estimate_modulus(problem, u, stages=("blocks", "voxels"), maxiter=30,
                               ftol=SolverSpec().inverse_ftol, progress=False,
                               threads=threads)
        t_est = time.perf_counter() - t0
        results["estimate"] = {"time_s": t_est, "cpu_s": time.process_time() - c0,
                               "forward_solves": est.n_forward,
                               "adjoint_solves": est.n_adjoint,
                               "misfit_rms_mm": est.misfit_rms_mm,
                               "median_abs_log_error": float(np.median(np.abs(np.log(
                                   est.E[problem.mask] / E_true[problem.mask])))),
                               "warnings": [w.code for w in est.warnings]}
        rows, ref = {}, None
        _say(f"E* in {t_est:.0f} s ({est.n_forward} forward solves)")
        for rank in sorted(ranks, reverse=True):  # the reference (largest rank) first
            row, post = _posterior_row(problem, est, E_true, rank, ref)
            _say(f"rank {rank}: {row['time_s']:.0f} s, {row['hessian_products']} products")
            ref = ref or post
            rows[str(rank)] = row
        results["ranks"] = {str(r): rows[str(r)] for r in ranks}
        results["peak_rss_MB"] = peak_rss_mb()
        default = rows[str(ranks[-1])]
        results["total_default_s"] = t_est + default["time_s"]
        results["total_default_cpu_s"] = results["estimate"]["cpu_s"] + default["cpu_s"]
        results["load_average_at_end"] = list(os.getloadavg())
        results["default_hessian_products"] = default["hessian_products"]
    results["targets"] = [
        target_row("popi_4mm_estimate_plus_posterior_s", measured=results.get("total_default_s"),
                   limit=TIME_LIMIT_S, unit="s",
                   coverage_ok=(not quick and downsample == 2
                                and ranks[-1] == RANKS[-1]),
                   reason=results.get("reason") or ("quick mode: not the POPI lungs"
                                                    if quick else results.get("reduced")),
                   description=f"E* + posterior at rank {ranks[-1]} on the POPI lungs at "
                               f"{2 * downsample} mm, {threads} threads"),
        target_row("posterior_hessian_products", measured=results.get(
            "default_hessian_products"), limit=PRODUCTS_LIMIT, unit="products",
            reason=results.get("reason"),
            description=f"Gauss-Newton Hessian products at rank {ranks[-1]} + oversampling "
                        f"{OVERSAMPLING}")]
    return publish(json_path, "uncertainty", results, quick=quick,
                   description=__doc__.splitlines()[0], tables=TABLES)


TABLES = [table("Posterior against its rank (error: change against the largest rank)", "ranks",
                ["time_s", "hessian_products", "trace_R", "lambda_min", "sd_logE_median",
                 "eig_rel_change_max", "sd_rel_change_median", "sd_rel_change_p95",
                 "coverage_90", "spearman_sd_error_thirds", "not_identifiable_fraction"],
                key="rank"),
          table("Targets", "targets", ["id", "target", "measured", "met"])]


def _arguments(ap) -> None:
    ap.add_argument("--threads", type=int, default=2, help="numba threads (default 2)")
    ap.add_argument("--downsample", type=int, default=2,
                    help="of the 2 mm CT (default 2: 4 mm; 4: 8 mm, a reduced run)")
    ap.add_argument("--ranks", help="comma-separated ranks (default 10,25,40; the largest is "
                                    "the reference)")


def main(argv=None) -> int:
    return bench_main("uncertainty", run_benchmark, argv,
                      description=__doc__.splitlines()[0],
                      quick_help="the small inverse case instead of POPI (a smoke test)",
                      arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
