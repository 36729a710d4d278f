"""Fusion benchmark: spectral fusion time against one FFT, spatial-τ CG, and the α sweep.

Three parts, all in one process so that every ratio is between measurements of the same run:

* ``spectral``: :func:`voxlung.fusion.fuse` with τ ≡ 1 on n³ grids (64³ … 256³), 3-component
  float64 fields, at a fixed α (α = 5, β = 4 mm²: the solve itself) and with α = "auto" (GCV:
  the α curve plus the solve), against ONE pyfftw transform of a scalar n³ float64 field with
  a warm plan, the same planner flag (``--planner``, default FFTW_ESTIMATE, the fusion's
  default) and threads (2): the real-to-complex FFT (``rfftn``, the transform real data would
  use), the complex FFT (``fftn``) and the DCT-II (REDFT10) the fusion is made of. The fusion
  of a 3-component field needs 6 DCTs (3 forward, 3 inverse), so ~6× one DCT is its floor.
  Target (issue 10): ≤ 10× one FFT at 256³; ``target`` records it against the r2c FFT
  (strict) and the c2c FFT. Every tool is timed by the runner's ``measure`` (warm-up call,
  medians of 3) in interleaved rounds (``--rounds``, default 2), ratios per round, their
  median and range reported. Also float32.
* ``cg``: spatial τ (1 in a ball of radius 0.3 box, 0.1 outside): time and iterations.
* ``alpha_sweep``: synthetic case (u_model = truth + 2 mm smooth bias, u_dir = truth + 1 mm
  white noise): RMS error vs α, and the α of GCV, the discrepancy principle and the L-curve.
* ``landmarks`` (full mode): the chain's own inputs on the quick phantom — its registration
  (end-exhale → end-inhale) and the calibrated homogeneous model — fused over an α grid:
  landmark error (300 truth landmarks) and the error against the truth field in the lungs vs
  α, and the α each rule picks (the chain's default: discrepancy with noise_mm = voxel/10).

    python benchmarks/bench_fusion.py --json fusion.json          # 64³ … 256³ (minutes)
    python benchmarks/bench_fusion.py --json fusion.json --quick  # ≤ 30 s smoke run
    python benchmarks/bench_fusion.py --json f.json --parts spectral   # fusion vs FFT only
"""

from __future__ import annotations

import gc
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import main as bench_main  # noqa: E402
from _runner import measure, peak_rss_mb, publish, table, values  # noqa: E402

from voxlung.cases.fusion import make_fusion_case  # noqa: E402
from voxlung.fusion import fuse, spectral_basis  # noqa: E402
from voxlung.grid import VoxelGrid  # noqa: E402

THREADS = 2
FLAG = "FFTW_ESTIMATE"
TARGET_RATIO = 10.0


def _fft_plans(n: int, flag: str):
    """Warm-able pyfftw plans of one scalar n³ float64 field: r2c, c2c and the DCT-II."""
    import pyfftw

    shape = (n, n, n)
    rng = np.random.default_rng(0)
    a = pyfftw.empty_aligned(shape, dtype="float64")
    o = pyfftw.empty_aligned((n, n, n // 2 + 1), dtype="complex128")
    rfft = pyfftw.FFTW(a, o, axes=(0, 1, 2), flags=(flag,), threads=THREADS)
    d = pyfftw.empty_aligned(shape, dtype="float64")
    dct = pyfftw.FFTW(d, d, axes=(0, 1, 2), direction=["FFTW_REDFT10"] * 3, flags=(flag,),
                      threads=THREADS)
    c = pyfftw.empty_aligned(shape, dtype="complex128")
    c2c = pyfftw.FFTW(c, c, axes=(0, 1, 2), flags=(flag,), threads=THREADS)
    a[...] = rng.standard_normal(shape)
    d[...] = a
    c[...] = a
    return {"rfft": rfft.execute, "fft_c2c": c2c.execute, "dct": dct.execute}


def spectral_case(n: int, *, repeat: int = 3, rounds: int = 1, dtype=np.float64,
                  flag: str = FLAG, auto: bool = True) -> dict:
    """Fusion (τ ≡ 1, α = 5, β = 4 mm²; and α = "auto", GCV) of random n³ × 3 fields against
    ONE transform of a scalar n³ float64 field, all timed alike and side by side.

    Every tool is timed by :func:`measure` (warm plans, ``repeat`` ≥ 3 calls, median) in each
    of ``rounds`` interleaved rounds (rfft, c2c, DCT, fusion, auto fusion, then again), so a
    change of the machine's load hits all of them; ratios are taken per round and their
    median reported with the range over rounds.
    """
    grid = VoxelGrid((n, n, n), spacing=(0.98, 0.98, 2.0))
    tools = _fft_plans(n, flag)
    rng = np.random.default_rng(1)
    u_model = rng.standard_normal(grid.shape + (3,)).astype(dtype)
    u_dir = rng.standard_normal(grid.shape + (3,)).astype(dtype)
    t0 = time.perf_counter()
    basis = spectral_basis(grid, dtype=dtype, threads=THREADS, planner_effort=flag)
    basis.batch()
    plan_s = time.perf_counter() - t0
    tools["fusion"] = lambda: fuse(u_model, u_dir, grid=grid, alpha=5.0, beta=4.0, dtype=dtype,
                                   basis=basis, threads=THREADS).f
    if auto:
        tools["fusion_auto"] = lambda: fuse(u_model, u_dir, grid=grid, alpha="auto", beta=4.0,
                                            dtype=dtype, basis=basis, threads=THREADS).f
    per_round = {k: [] for k in tools}
    times = {k: [] for k in tools}
    for r in range(max(1, rounds)):
        for k, fn in tools.items():
            t = measure(fn, repeat=repeat, warmup=1 if r == 0 else 0)
            t.result = None   # the fused field (400 MB at 256³): let it go
            per_round[k].append(t.median)
            times[k].extend(t.times)
            gc.collect()
    med = {k: float(np.median(v)) for k, v in per_round.items()}
    row = {"n": n, "voxels": grid.size, "dtype": np.dtype(dtype).name, "planner": flag,
           "threads": THREADS, "plan_s": plan_s, "rounds": max(1, rounds),
           "repeats_per_round": max(3, repeat)}
    for k in tools:
        row[f"{k}_median_s"] = med[k]
        row[f"{k}_round_medians_s"] = per_round[k]
        row[f"{k}_times_s"] = times[k]
    row["fusion_repeats"] = len(times["fusion"])
    row["fusion_spread"] = (max(times["fusion"]) - min(times["fusion"])) / med["fusion"]
    for k in [t for t in ("fusion", "fusion_auto") if t in tools]:
        for base in ("rfft", "fft_c2c", "dct"):
            rr = [f / b for f, b in zip(per_round[k], per_round[base], strict=True)]
            key = ("ratio" if k == "fusion" else "auto_ratio") + f"_vs_{base}"
            row[key] = float(np.median(rr))
            row[key + "_range"] = [float(min(rr)), float(max(rr))]
    return row


def _ball_tau(shape, radius=0.3, outside=0.1):
    idx = np.indices(shape, dtype=np.float64)
    r2 = sum(((idx[a] - (n - 1) / 2) / n) ** 2 for a, n in enumerate(shape))
    return np.where(r2 < radius**2, 1.0, outside)


def cg_case(n: int, *, repeat: int = 3, alpha: float = 10.0) -> dict:
    """Spatial τ (ball 1 / 0.1 outside): CG time and iterations at α, β = 4 mm², rtol 1e-8."""
    case = make_fusion_case((n, n, n), spacing=(0.98, 0.98, 2.0), seed=2)
    tau = _ball_tau(case.grid.shape)
    timing = measure(lambda: fuse(case.u_model, case.u_dir, grid=case.grid, alpha=alpha,
                                  beta=4.0, tau=tau, rtol=1e-8), repeat=repeat, warmup=1)
    r = timing.result
    return {"n": n, "alpha": alpha, "iterations": r.iterations,
            "final_relative_residual": r.residual_history[-1],
            "preconditioner_alpha": r.preconditioner_alpha, **timing.as_dict()}


def alpha_sweep(n: int, *, n_alpha: int = 25, beta: float = 16.0) -> dict:
    """RMS error of the fused field vs α, and the α each rule picks (τ ≡ 1)."""
    case = make_fusion_case((n, n, n), spacing=(1.0, 1.2, 2.0), noise_mm=1.0, seed=0)

    def rms(f):
        return float(np.sqrt(np.mean((f - case.truth) ** 2)))

    alphas = np.logspace(-2, 3, n_alpha)
    err = [rms(fuse(case.u_model, case.u_dir, grid=case.grid, alpha=a, beta=beta).f)
           for a in alphas]
    i = int(np.argmin(err))
    rules = {}
    for rule in ("gcv", "discrepancy", "lcurve"):
        t0 = time.perf_counter()
        r = fuse(case.u_model, case.u_dir, grid=case.grid, alpha="auto", beta=beta,
                 alpha_rule=rule, noise_mm=case.noise_mm)
        rules[rule] = {"alpha": r.alpha, "rms_error_mm": rms(r.f),
                       "ratio_to_optimal_alpha": r.alpha / float(alphas[i]),
                       "seconds": time.perf_counter() - t0, "curve": r.curve}
    return {"n": n, "beta_mm2": beta, "noise_mm": case.noise_mm, "alpha": alphas.tolist(),
            "rms_error_mm": err, "optimal_alpha": float(alphas[i]),
            "optimal_rms_error_mm": float(err[i]),
            "model_rms_error_mm": rms(case.u_model), "registration_rms_error_mm": rms(case.u_dir),
            "rules": rules}


def landmark_sweep(n_alpha: int = 13) -> dict:
    """α vs landmark error on the quick phantom with the chain's registration and model."""
    from voxlung.cli.demo import demo_scene
    from voxlung.pipeline.chain import chain_scene, registration_noise_mm, run_chain
    from voxlung.pipeline.cycle import build_model
    from voxlung.registration.diagnostics import landmark_error

    scene = chain_scene(demo_scene(), inverse=False)
    model = build_model(scene)
    ch = run_chain(scene, model)
    g, lungs = model.grid, model.lungs
    um, ud = ch.fields["model E0 (homogeneous)"], ch.fields["registration"]
    truth = model.truth_displacement

    def scores(f):
        lm = landmark_error(f, g, model.landmarks, model.landmarks_inhale)["magnitude"]["mean"]
        return lm, float(np.sqrt(np.mean(np.sum((f - truth)[lungs] ** 2, axis=-1))))

    alphas = np.logspace(-1, 3, n_alpha)
    rows = []
    for a in alphas:
        t0 = time.perf_counter()
        f = fuse(um, ud, grid=g, alpha=float(a), beta=scene.chain.fusion_beta_mm2).f
        lm, rms_truth = scores(f)
        rows.append({"alpha": float(a), "landmark_error_mm": lm, "rms_vs_truth_mm": rms_truth,
                     "seconds": time.perf_counter() - t0})
    noise = registration_noise_mm(scene.chain, g)
    rules = {}
    for rule in ("gcv", "discrepancy", "lcurve"):
        r = fuse(um, ud, grid=g, alpha="auto", beta=scene.chain.fusion_beta_mm2,
                 alpha_rule=rule, noise_mm=noise if rule == "discrepancy" else None)
        lm, rms_truth = scores(r.f)
        rules[rule] = {"alpha": r.alpha, "landmark_error_mm": lm, "rms_vs_truth_mm": rms_truth}
    best = min(rows, key=lambda r: r["landmark_error_mm"])
    return {"rows": rows, "rules": rules, "noise_mm": noise, "best": best,
            "registration": dict(zip(("landmark_error_mm", "rms_vs_truth_mm"), scores(ud),
                                     strict=True)),
            "model": dict(zip(("landmark_error_mm", "rms_vs_truth_mm"), scores(um),
                              strict=True))}


def run_benchmark(path=None, quick: bool = False, *, sizes=None, rounds: int | None = None,
                  planner: str = FLAG, parts=("spectral", "cg", "sweep", "landmarks")) -> dict:
    """Run the ``parts``; write the JSON document to ``path`` (if given, and the markdown
    beside it); return it.

    ``sizes`` (cube edges of the spectral part, default 64 … 256, quick 32, 48), ``rounds``
    (interleaved timing rounds of the spectral part, default 2, quick 1) and ``planner`` (FFTW
    flag of the fusion and of the FFT baselines alike) tune the spectral part.
    """
    repeat = 3
    sizes = list(sizes) if sizes else ([32, 48] if quick else [64, 128, 192, 256])
    rounds = rounds or (1 if quick else 2)
    spectral = [spectral_case(n, repeat=repeat, rounds=rounds, flag=planner) for n in sizes]
    spectral.append(spectral_case(sizes[-1], repeat=repeat, rounds=1, dtype=np.float32,
                                  flag=planner, auto=False))
    cg = ([cg_case(n, repeat=repeat) for n in ([24] if quick else [32, 64, 128])]
          if "cg" in parts else [])
    sweep = (alpha_sweep(24 if quick else 48, n_alpha=11 if quick else 25)
             if "sweep" in parts else None)
    landmarks = None if quick or "landmarks" not in parts else landmark_sweep()
    top = [r for r in spectral if r["dtype"] == "float64"][-1]
    gc.collect()
    target = {"n": top["n"], "limit_ratio": TARGET_RATIO, "applies": top["n"] == 256,
              "planner": planner, "threads": THREADS}
    for pre, what in (("", "fixed_alpha"), ("auto_", "auto_alpha")):
        target[what] = {f"ratio_vs_{b}": top[f"{pre}ratio_vs_{b}"]
                        for b in ("rfft", "fft_c2c", "dct")}
        target[what].update({f"ratio_vs_{b}_range": top[f"{pre}ratio_vs_{b}_range"]
                             for b in ("rfft", "fft_c2c")})
        target[what]["met_vs_rfft"] = bool(top[f"{pre}ratio_vs_rfft"] <= TARGET_RATIO)
        target[what]["met_vs_fft_c2c"] = bool(top[f"{pre}ratio_vs_fft_c2c"] <= TARGET_RATIO)
    # the target is the fixed-α solve; kept flat for readers of the older layout
    target.update({k: target["fixed_alpha"][k] for k in
                   ("ratio_vs_rfft", "ratio_vs_fft_c2c", "met_vs_rfft", "met_vs_fft_c2c")})
    results = {
        "note": "loaded shared 2-core machine; ratios are per interleaved round, within this run",
        "threads": THREADS, "planner": planner, "parts": list(parts), "spectral": spectral,
        "cg": cg, "alpha_sweep": sweep, "landmarks": landmarks, "target": target,
        "peak_rss_mb": peak_rss_mb()}
    doc = publish(path, "fusion", results, quick=quick, description=DESCRIPTION,
                  tables=TABLES)
    if sweep is not None:
        print(f"optimal alpha {sweep['optimal_alpha']:.3g}: rms "
              f"{sweep['optimal_rms_error_mm']:.3f} mm (model {sweep['model_rms_error_mm']:.3f},"
              f" registration {sweep['registration_rms_error_mm']:.3f})")
    return doc


#: the tables of the markdown page (:func:`_runner.table`)
TABLES = [
    table("Fusion against one FFT", "spectral",
          ["n", "dtype", "fusion_median_s", "fusion_auto_median_s", "rfft_median_s",
           "fft_c2c_median_s", "dct_median_s", "ratio_vs_rfft", "ratio_vs_fft_c2c",
           "ratio_vs_dct", "auto_ratio_vs_rfft", "auto_ratio_vs_fft_c2c"]),
    values("Target: fused in at most 10 FFTs (fixed α, largest size)", [
        ("size n", "target.n"), ("the target's size (256)", "target.applies"),
        ("fusion / r2c FFT", "target.ratio_vs_rfft"),
        ("fusion / c2c FFT", "target.ratio_vs_fft_c2c"),
        ("met against the r2c FFT", "target.met_vs_rfft"),
        ("met against the c2c FFT", "target.met_vs_fft_c2c"),
        ("α = auto: fusion / r2c FFT", "target.auto_alpha.ratio_vs_rfft")]),
    table("Spatial τ: CG", "cg", ["n", "alpha", "iterations", "median_s", "spread"]),
    table("α rules on the synthetic case", "alpha_sweep.rules",
          ["alpha", "rms_error_mm", "ratio_to_optimal_alpha"], key="rule"),
    values("α sweep: the optimum", [
        ("optimal α", "alpha_sweep.optimal_alpha"),
        ("RMS error at the optimum (mm)", "alpha_sweep.optimal_rms_error_mm"),
        ("model RMS error (mm)", "alpha_sweep.model_rms_error_mm"),
        ("registration RMS error (mm)", "alpha_sweep.registration_rms_error_mm")]),
    table("Landmarks on the quick phantom against α", "landmarks.rows",
          ["alpha", "landmark_error_mm", "rms_vs_truth_mm"]),
    table("Landmarks: the α each rule picks", "landmarks.rules",
          ["alpha", "landmark_error_mm", "rms_vs_truth_mm"], key="rule"),
]
DESCRIPTION = __doc__.splitlines()[0]


def _arguments(ap) -> None:
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="cube edges of the fusion-vs-FFT part (default 64 128 192 256)")
    ap.add_argument("--rounds", type=int, default=None,
                    help="interleaved timing rounds of the fusion-vs-FFT part (default 2)")
    ap.add_argument("--planner", default=FLAG,
                    choices=["FFTW_ESTIMATE", "FFTW_MEASURE", "FFTW_PATIENT"],
                    help="FFTW planner flag of the fusion and the FFT baselines alike")
    ap.add_argument("--parts", nargs="+", default=["spectral", "cg", "sweep", "landmarks"],
                    choices=["spectral", "cg", "sweep", "landmarks"],
                    help="parts to run (the fusion-vs-FFT part always runs); e.g. "
                         "'--parts spectral' for the FFT comparison alone")


def main(argv=None) -> int:
    return bench_main("fusion", run_benchmark, argv, description=DESCRIPTION,
                      quick_help="small sizes (≤ 30 s smoke run)", arguments=_arguments)


if __name__ == "__main__":
    sys.exit(main())
