"""Image inverse benchmark: E* from registered images against a known heterogeneous E.

The case is the mechanical flagship's generator (``scenes/mechanical_inclusions.toml``):
the quick phantom (2.5 mm voxels, seed 0) with the inclusions truth E (a 500 → 1500 Pa
apex-to-base gradient with a ±15 % texture, two stiff 3× and two soft 1/3× balls of 18 mm
the CT does not show, the 20× tumour), its end-inhale motion made by voxlung's forward model
with that E on the 2× finer lattice (1.25 mm) under
:data:`voxlung.phantom.mechanical.SCENE_PHYSICS` (apex and hilum anchored, uniform pleural
pressure, no chest-wall springs, ν 0.35), and the phantom's CT texture warped by it with
15 HU of noise in both phases (:func:`voxlung.phantom.make_phantom`, ``motion="mechanical"``).
Then:

1. ``register`` (:func:`voxlung.registration.register`) end-exhale (fixed) to end-inhale
   (moving) with the lung mask; its endpoint error (EPE) against the true motion per region;
2. the registered displacement block-averaged onto the 5 mm inverse lattice (the lungs'
   fraction per voxel as the misfit weight, as the phantom inverse case does);
3. E* (:func:`voxlung.inverse.estimate_modulus` with the command's defaults: regions →
   blocks of 4 → voxels, H¹, ``reg_weight="auto"``, ``ftol`` 1e-7) with the **true load**
   (the pleural pressure that made the motion, the same anchors, ν and no springs);
4. against the truth on the 5 mm lattice (the geometric mean of its 2.5 mm voxels): median
   voxel relative error, Spearman rank correlation of E* with E over the lung voxels, per
   lung third and per inclusion, and each inclusion's contrast
   (:func:`voxlung.report.inclusions.inclusion_contrasts`).

The same inverse on the exact (block-averaged true) displacement is the reference row: what
the images cost. The accuracy knob swept is the registration preset (fast, default,
accurate): registration and inverse time against the error. Nothing is tuned on this case:
every setting is a default. One timed run per row (minutes each), after a warm-up.

Targets (issue 26, "from images"): median voxel error ≤ 10 %, rank correlation ≥ 0.9.

    python benchmarks/bench_image_inverse.py --json image-inverse.json          # ~1 h loaded
    python benchmarks/bench_image_inverse.py --json image-inverse.json --quick  # smoke test

``--quick``: the tiny phantom (5 mm) with its motion on the same lattice (an inverse crime:
a smoke test, not a measurement), the inverse at 10 mm, the default preset only.
    voxlung bench image-inverse --json image-inverse.json                       # the same
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import publish, table, target_row  # noqa: E402

DESCRIPTION = __doc__.splitlines()[0]
#: the registration presets of the sweep (the first is the quick run's)
PRESETS = ("default", "fast", "accurate")
#: the inverse lattice: the phantom's 2.5 mm grid coarsened 2× (the flagship's inverse.coarsen)
COARSEN = 2
#: targets (issue 26)
MEDIAN_LIMIT, SPEARMAN_LIMIT = 0.10, 0.9


def _say(text: str) -> None:
    print(f"bench image-inverse: {text}", file=sys.stderr, flush=True)


def build_case(size: str = "quick", mechanical_refine: int = 2) -> dict:
    """The phantom, its images, the true motion and the inverse problem (true load) on its
    grid coarsened :data:`COARSEN` times (5 mm for ``"quick"``)."""
    from voxlung.lattice import block_mean
    from voxlung.mechanics.problem import MechanicsProblem
    from voxlung.phantom import make_phantom
    from voxlung.phantom.anatomy import lung_shape_masks
    from voxlung.phantom.mechanical import SCENE_PHYSICS

    t0 = time.perf_counter()
    ph = make_phantom(size, seed=0, motion="mechanical", E_truth="inclusions",
                      mechanical_refine=mechanical_refine)
    t_ph = time.perf_counter() - t0
    inh = int(np.argmax(ph.amplitude))
    m_f = ph.masks["lungs"]
    grid = ph.grid.downsample(COARSEN)
    masks = lung_shape_masks(grid)
    frac = block_mean(m_f.astype(np.float64), COARSEN)
    lungs = masks["lungs"] & (frac > 0)
    anchors = np.zeros(grid.shape, bool)
    for a in SCENE_PHYSICS["anchors"]:
        anchors |= masks[a]
    anchors &= lungs
    logE = block_mean(np.where(m_f, np.log(np.where(m_f, ph.E, 1.0)), 0.0), COARSEN)
    E_true = np.where(lungs, np.exp(logE / np.maximum(frac, 1e-12)), 0.0)
    regions = np.where(masks["lung_left"], 1, np.where(masks["lung_right"], 2, 0)) * lungs
    problem = MechanicsProblem(grid, lungs, np.where(lungs, 1000.0, 0.0),
                               nu=SCENE_PHYSICS["nu"], anchors=anchors,
                               pleural_pressure=ph.mechanical["pleural_pressure_pa"])
    return {"phantom": ph, "inhale": inh, "U_true": ph.displacement(inh), "frac": frac,
            "problem": problem, "E_true": E_true, "regions": regions.astype(np.int64),
            "weight": np.where(lungs, frac, 0.0), "phantom_s": t_ph}


def coarse_data(case: dict, u_fine: np.ndarray) -> np.ndarray:
    """A 2.5 mm lung displacement block-averaged onto the inverse lattice (lung voxels
    only, divided by their fraction; 0 outside)."""
    from voxlung.lattice import block_mean

    m_f = case["phantom"].masks["lungs"]
    U = block_mean(u_fine * m_f[..., None], COARSEN)
    lungs = case["problem"].mask
    return np.where(lungs[..., None], U / np.maximum(case["frac"], 1e-12)[..., None], 0.0)


def _regions(grid, lungs, inclusions) -> dict:
    """Lung thirds and inclusion balls (∩ lungs) on a grid."""
    from voxlung.lattice import height_thirds

    out = dict(height_thirds(lungs, grid))
    X = grid.voxel_centres()
    for inc in inclusions:
        ball = np.linalg.norm(X - np.asarray(inc["centre_mm"], float), axis=-1)
        out[inc["name"]] = lungs & (ball <= float(inc["radius_mm"]))
    return out


def register_images(case: dict, preset: str) -> tuple[np.ndarray, dict]:
    """``register`` end-exhale → end-inhale with the preset; the field and its EPE (mm)."""
    from voxlung.registration import register

    ph = case["phantom"]
    lungs = ph.masks["lungs"]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = register(ph.ct[ph.reference_phase], ph.ct[case["inhale"]], grid=ph.grid,
                       mask=lungs, preset=preset)
    dt = time.perf_counter() - t0
    epe = np.linalg.norm(res.displacement - case["U_true"], axis=-1)
    by = {name: {"median_mm": float(np.median(epe[r])), "mean_mm": float(np.mean(epe[r])),
                 "p95_mm": float(np.quantile(epe[r], 0.95))}
          for name, r in _regions(ph.grid, lungs, ph.inclusions).items() if r.any()}
    return res.displacement, {"time_s": dt, "epe_mean_mm": float(np.mean(epe[lungs])),
                              "epe_median_mm": float(np.median(epe[lungs])),
                              "epe_p95_mm": float(np.quantile(epe[lungs], 0.95)),
                              "epe_by_region": by}


def estimate(case: dict, u_coarse: np.ndarray):
    """E* with the command's defaults and the true load; ``(estimate, seconds)``."""
    from voxlung.inverse import estimate_modulus
    from voxlung.scene import SolverSpec

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_modulus(case["problem"], u_coarse, weight=case["weight"],
                               regions=case["regions"], ftol=SolverSpec().inverse_ftol,
                               progress=False)
    return est, time.perf_counter() - t0


def judge(case: dict, E_star: np.ndarray) -> dict:
    """Errors of E* against the truth: overall, per region, the inclusions' contrasts."""
    from scipy import stats

    from voxlung.report.inclusions import inclusion_contrasts

    p, ph = case["problem"], case["phantom"]
    lungs, E_true = p.mask, case["E_true"]
    rel = np.abs(E_star - E_true) / np.where(lungs, E_true, 1.0)
    by = {}
    for name, r in _regions(p.grid, lungs, ph.inclusions).items():
        if r.sum() < 3:
            continue
        by[name] = {"voxels": int(r.sum()), "median_error": float(np.median(rel[r])),
                    "spearman": float(stats.spearmanr(E_star[r], E_true[r])[0]),
                    "median_abs_log_error": float(np.median(np.abs(np.log(
                        E_star[r] / E_true[r]))))}
    inc = inclusion_contrasts(E_star, E_true, p.grid, lungs, ph.inclusions)
    return {"median_error": float(np.median(rel[lungs])),
            "spearman": float(stats.spearmanr(E_star[lungs], E_true[lungs])[0]),
            "by_region": by,
            "inclusions": [{k: r[k] for k in ("name", "kind", "nominal_contrast",
                                              "true_contrast", "recovered_contrast",
                                              "fraction_recovered")} for r in inc]}


def _row(label: str, est, dt: float, judged: dict, reg: dict | None) -> dict:
    row = {"data": label, "median_error": judged["median_error"],
           "spearman": judged["spearman"], "inverse_s": dt,
           "registration_s": None if reg is None else reg["time_s"],
           "epe_mean_mm": None if reg is None else reg["epe_mean_mm"],
           "epe_p95_mm": None if reg is None else reg["epe_p95_mm"],
           "misfit_rms_mm": est.misfit_rms_mm, "solves": est.n_forward + est.n_adjoint,
           "by_region": judged["by_region"], "inclusions": judged["inclusions"]}
    if reg is not None:
        row["epe_by_region"] = reg["epe_by_region"]
    for inc in judged["inclusions"]:
        row[f"contrast {inc['name']}"] = (f"{inc['recovered_contrast']:.2f}/"
                                          f"{inc['true_contrast']:.2f}")
    return row


#: ``--posterior``: the rank of the Laplace posterior (the command's default) and the edge of
#: the blocks of the sd-against-error correlation (voxels: 20 mm at 5 mm)
POST_RANK, SD_BLOCK = 40, 4


def posterior_check(case: dict, est) -> dict:
    """The Laplace posterior around E* (rank :data:`POST_RANK` + 10): Spearman of the
    posterior sd with the actual |log error| per region (thirds and inclusions) and per
    ~20 mm block (the sd of the region's mean log E against the error of that mean), and each
    inclusion's 90 % contrast interval with the bound rule's verdict."""
    from bench_inclusions import _block_regions
    from scipy import stats

    from voxlung.inverse.uncertainty import posterior
    from voxlung.report.inclusions import inclusion_intervals

    p, ph = case["problem"], case["phantom"]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        post = posterior(p, est, weight=case["weight"], regions=case["regions"],
                         rank=POST_RANK, oversampling=10)
    dt = time.perf_counter() - t0
    logE, logT = np.log(np.where(p.mask, est.E, 1.0)), np.log(np.where(p.mask, case["E_true"],
                                                                        1.0))

    def corr(regions):
        sd, err = [], []
        for r in regions:
            sd.append(np.sqrt(post.linear_variance(post.weights_of(r))[0]))
            err.append(abs(float(np.mean(logE[r]) - np.mean(logT[r]))))
        return float(stats.spearmanr(sd, err)[0]), len(sd)

    named = [r for r in _regions(p.grid, p.mask, ph.inclusions).values() if r.any()]
    rho_named, n_named = corr(named)
    rho_blocks, n_blocks = corr(_block_regions(p.mask, SD_BLOCK))
    iv = inclusion_intervals(post, ph.inclusions)
    truth = {}
    for inc, row in zip(ph.inclusions, iv, strict=True):  # the geometric truth, same regions
        X = p.grid.voxel_centres()
        d = np.linalg.norm(X - np.asarray(inc["centre_mm"], float), axis=-1)
        r = float(inc["radius_mm"])
        others = np.zeros(p.mask.shape, bool)
        for o in ph.inclusions:
            others |= np.linalg.norm(X - np.asarray(o["centre_mm"], float), axis=-1) <= float(
                o["radius_mm"])
        inside, shell = p.mask & (d <= r), p.mask & (d > r) & (d <= r + 10.0) & ~others
        truth[inc["name"]] = float(np.exp(np.mean(logT[inside]) - np.mean(logT[shell])))
        row["true_geo_contrast"] = truth[inc["name"]]
        lo, hi = row["contrast_interval"]
        row["contains_truth"] = bool(lo <= truth[inc["name"]] <= hi)
    return {"time_s": dt, "hessian_products": post.n_hessian_products,
            "sigma_mm": post.info["noise"]["sigma_mm"],
            "spearman_sd_error_regions": rho_named, "regions": n_named,
            "spearman_sd_error_blocks": rho_blocks, "blocks": n_blocks,
            "spearman_sd_error_voxels": float(stats.spearmanr(
                post.std_logE[p.mask], np.abs(logE - logT)[p.mask])[0]),
            "inclusion_intervals": [{k: v for k, v in row.items() if k != "level"}
                                    for row in iv]}


def _region_rows(rows: list[dict]) -> list[dict]:
    out = []
    for row in rows:
        for name, r in row["by_region"].items():
            e = (row.get("epe_by_region") or {}).get(name, {})
            out.append({"data": row["data"], "region": name, "voxels": r["voxels"],
                        "median_error": r["median_error"], "spearman": r["spearman"],
                        "epe_mean_mm": e.get("mean_mm"), "epe_p95_mm": e.get("p95_mm")})
    return out


def run_benchmark(path=None, *, quick: bool = False, presets: str | None = None,
                  posterior: bool = False) -> dict:
    from voxlung.cases.inverse import make_inverse_case

    # warm numba (inverse and registration kernels) on tiny cases, untimed
    warm = make_inverse_case("gradient-nodule", shape=(12, 10, 14))
    from voxlung.inverse import estimate_modulus

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        estimate_modulus(warm.problem, warm.u_target, stages=("blocks",), maxiter=2)
    _say("building the mechanical inclusions phantom")
    case = build_case("tiny", 1) if quick else build_case()
    ph = case["phantom"]
    from voxlung.registration import register

    crop = tuple(slice(0, n // 2) for n in ph.grid.shape)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        register(ph.ct[5][crop], ph.ct[0][crop], preset="fast")
    results: dict = {"case": {
        "phantom": ("tiny (5 mm, seed 0), E_truth inclusions, motion mechanical on the same "
                    "lattice (a smoke test: inverse crime)" if quick else
                    "quick (2.5 mm, seed 0), E_truth inclusions, motion mechanical (1.25 mm "
                    "forward solve, SCENE_PHYSICS), CT noise 15 HU"),
        "inverse_lattice": list(case["problem"].grid.shape),
        "inverse_spacing_mm": float(case["problem"].grid.spacing[0]),
        "lung_voxels": int(case["problem"].mask.sum()),
        "pleural_pressure_pa": float(case["problem"].pleural_pressure),
        "peak_motion_mm": float(np.linalg.norm(case["U_true"], axis=-1).max()),
        "phantom_build_s": case["phantom_s"]}}
    _say(f"phantom in {case['phantom_s']:.0f} s; the exact-data reference")
    rows = []
    est, dt = estimate(case, coarse_data(case, case["U_true"]))
    rows.append(_row("exact displacement", est, dt, judge(case, est.E), None))
    _say(f"exact: median {rows[-1]['median_error']:.3f}, rho {rows[-1]['spearman']:.3f}")
    chosen = PRESETS[:1] if quick else PRESETS
    if presets:
        chosen = tuple(x.strip() for x in presets.split(","))
        results["reduced"] = f"presets {list(chosen)}"
    for preset in chosen:
        u, reg = register_images(case, preset)
        est, dt = estimate(case, coarse_data(case, u))
        rows.append(_row(f"registered ({preset})", est, dt, judge(case, est.E), reg))
        if posterior and preset == "default":
            _say("the posterior around the default row's E*")
            results["posterior"] = posterior_check(case, est)
            pc = results["posterior"]
            _say(f"posterior in {pc['time_s']:.0f} s: sd-error rho regions "
                 f"{pc['spearman_sd_error_regions']:.2f}, blocks "
                 f"{pc['spearman_sd_error_blocks']:.2f}")
        r = rows[-1]
        _say(f"{preset}: EPE {reg['epe_mean_mm']:.2f} mm in {reg['time_s']:.0f} s; median "
             f"{r['median_error']:.3f}, rho {r['spearman']:.3f} ({dt:.0f} s)")
    results["rows"] = rows
    results["regions"] = _region_rows(rows)
    results["inclusions"] = [{"data": r["data"], **inc} for r in rows for inc in r["inclusions"]]
    default = next(r for r in rows if r["data"] == "registered (default)")
    why = "quick mode: the tiny phantom, an inverse crime" if quick else None
    results["targets"] = [
        target_row("images_median_voxel_error", measured=default["median_error"],
                   limit=MEDIAN_LIMIT, unit="", coverage_ok=not quick, reason=why,
                   description="median |E*-E|/E over the lung voxels, default registration"),
        target_row("images_one_minus_rank_correlation", measured=1.0 - default["spearman"],
                   limit=1.0 - SPEARMAN_LIMIT, unit="", coverage_ok=not quick, reason=why,
                   description="1 - the Spearman correlation of E* with E over the lung "
                               "voxels, default registration (rank correlation >= 0.9)")]
    return publish(path, "image-inverse", results, quick=quick, description=DESCRIPTION,
                   tables=TABLES)


TABLES = [table("E* from exact and registered displacement (true load)", "rows",
                ["data", "median_error", "spearman", "epe_mean_mm", "epe_p95_mm",
                 "registration_s", "inverse_s", "misfit_rms_mm", "solves"]),
          table("Per region: E* error and registration EPE", "regions",
                ["data", "region", "voxels", "median_error", "spearman", "epe_mean_mm",
                 "epe_p95_mm"]),
          table("Inclusion contrasts (mean E in the ball / in a 10 mm shell)", "inclusions",
                ["data", "name", "true_contrast", "recovered_contrast",
                 "fraction_recovered"]),
          table("Posterior around the default row's E* (--posterior): each inclusion's 90 % "
                "interval of its geometric contrast with its 10 mm shell",
                "posterior.inclusion_intervals",
                ["name", "true_geo_contrast", "contrast", "contrast_interval",
                 "contains_truth", "sd_ratio", "bound"]),
          table("Targets", "targets", ["id", "target", "measured", "met"])]


def _arguments(ap) -> None:
    ap.add_argument("--presets", help="comma-separated registration presets (default "
                                      "default,fast,accurate; quick: default)")
    ap.add_argument("--posterior", action="store_true",
                    help="the Laplace posterior (rank 40) around the default preset's E*: "
                         "sd against the actual error per region and 20 mm block, each "
                         "inclusion's contrast interval")


def main(argv=None) -> int:
    return bench_main("image-inverse", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="the tiny phantom, default preset only (a smoke test)",
                      arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
