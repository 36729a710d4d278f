"""Fusion benchmark: spectral fusion time against one FFT, spatial-τ CG, and the α sweep.

Three parts, all in one process so that every ratio is between measurements of the same run:

* ``spectral``: :func:`voxlung.fusion.fuse` with τ ≡ 1 (fixed α, β) on n³ grids (64³ … 256³)
  against ONE pyfftw transform of a scalar n³ field with a warm plan, same planner flag
  (FFTW_ESTIMATE) and threads (2): the real-to-complex FFT (``rfftn``, the transform real data
  would use), the complex FFT (``fftn``) and the DCT-II (REDFT10) the fusion is made of. The
  fusion of a 3-component field needs 6 DCTs (3 forward, 3 inverse), so ~6× one DCT is its
  floor. Target (issue 10): ≤ 10× one FFT at 256³; ``target_met`` is recorded against the
  r2c FFT (strict) and the c2c FFT. Medians of ≥ 3 after a warm-up call. Also float32.
* ``cg``: spatial τ (1 in a ball of radius 0.3 box, 0.1 outside): time and iterations.
* ``alpha_sweep``: synthetic case (u_model = truth + 2 mm smooth bias, u_dir = truth + 1 mm
  white noise): RMS error vs α, and the α of GCV, the discrepancy principle and the L-curve.
* ``landmarks`` (full mode): the chain's own inputs on the quick phantom — its registration
  (end-exhale → end-inhale) and the calibrated homogeneous model — fused over an α grid:
  landmark error (300 truth landmarks) and the error against the truth field in the lungs vs
  α, and the α each rule picks (the chain's default: discrepancy with noise_mm = voxel/10).

    python benchmarks/bench_fusion.py --json fusion.json          # 64³ … 256³ (minutes)
    python benchmarks/bench_fusion.py --json fusion.json --quick  # ≤ 30 s smoke run
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import machine_info, measure, peak_rss_mb, print_table  # noqa: E402

from voxlung.fusion import fuse, make_fusion_case, spectral_basis  # noqa: E402
from voxlung.grid import VoxelGrid  # noqa: E402
from voxlung.io.jsonio import write_json  # noqa: E402

THREADS = 2
FLAG = "FFTW_ESTIMATE"


def _fft_baselines(n: int, repeat: int) -> dict:
    import pyfftw

    shape = (n, n, n)
    rng = np.random.default_rng(0)
    out = {}
    a = pyfftw.empty_aligned(shape, dtype="float64")
    o = pyfftw.empty_aligned((n, n, n // 2 + 1), dtype="complex128")
    plan = pyfftw.FFTW(a, o, axes=(0, 1, 2), flags=(FLAG,), threads=THREADS)
    a[...] = rng.standard_normal(shape)
    out["rfft"] = measure(plan.execute, repeat=repeat, warmup=1).as_dict()
    del plan, o
    plan = pyfftw.FFTW(a, a, axes=(0, 1, 2), direction=["FFTW_REDFT10"] * 3, flags=(FLAG,),
                       threads=THREADS)
    out["dct"] = measure(plan.execute, repeat=repeat, warmup=1).as_dict()
    del plan, a
    c = pyfftw.empty_aligned(shape, dtype="complex128")
    c[...] = rng.standard_normal(shape)
    plan = pyfftw.FFTW(c, c, axes=(0, 1, 2), flags=(FLAG,), threads=THREADS)
    out["fft_c2c"] = measure(plan.execute, repeat=repeat, warmup=1).as_dict()
    del plan, c
    gc.collect()
    return out


def spectral_case(n: int, *, repeat: int = 3, dtype=np.float64) -> dict:
    """Fusion (τ ≡ 1, α = 5, β = 4 mm²) of random n³ × 3 fields vs one FFT of n³."""
    grid = VoxelGrid((n, n, n), spacing=(0.98, 0.98, 2.0))
    base = _fft_baselines(n, repeat)
    rng = np.random.default_rng(1)
    u_model = rng.standard_normal(grid.shape + (3,)).astype(dtype)
    u_dir = rng.standard_normal(grid.shape + (3,)).astype(dtype)
    t0 = time.perf_counter()
    spectral_basis(grid, dtype=dtype, threads=THREADS)
    plan_s = time.perf_counter() - t0
    timing = measure(lambda: fuse(u_model, u_dir, grid=grid, alpha=5.0, beta=4.0, dtype=dtype,
                                  threads=THREADS).f, repeat=repeat, warmup=1)
    timing.result = None  # the fused field (400 MB at 256³): let it go before the next size
    t = timing.median
    row = {"n": n, "voxels": grid.size, "dtype": np.dtype(dtype).name, "plan_s": plan_s,
           **{f"fusion_{k}": v for k, v in timing.as_dict().items()},
           "rfft_median_s": base["rfft"]["median_s"],
           "fft_c2c_median_s": base["fft_c2c"]["median_s"],
           "dct_median_s": base["dct"]["median_s"],
           "ratio_vs_rfft": t / base["rfft"]["median_s"],
           "ratio_vs_fft_c2c": t / base["fft_c2c"]["median_s"],
           "ratio_vs_dct": t / base["dct"]["median_s"], "baselines": base}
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
    from voxlung.chain import chain_scene, registration_noise_mm, run_chain
    from voxlung.demo import demo_scene
    from voxlung.pipeline import build_model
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


def run_benchmark(path=None, quick: bool = False) -> dict:
    """Run all parts and write the JSON document to ``path`` (if given); return it."""
    repeat = 3
    sizes = [32, 48] if quick else [64, 128, 192, 256]
    spectral = [spectral_case(n, repeat=repeat) for n in sizes]
    spectral.append(spectral_case(sizes[-1], repeat=repeat, dtype=np.float32))
    cg = [cg_case(n, repeat=repeat) for n in ([24] if quick else [32, 64, 128])]
    sweep = alpha_sweep(24 if quick else 48, n_alpha=11 if quick else 25)
    landmarks = None if quick else landmark_sweep()
    top = [r for r in spectral if r["dtype"] == "float64"][-1]
    gc.collect()
    results = {
        "note": "loaded shared 2-core machine; ratios are within this run",
        "threads": THREADS, "planner": FLAG, "spectral": spectral, "cg": cg,
        "alpha_sweep": sweep, "landmarks": landmarks,
        "target": {"n": top["n"], "limit_ratio": 10.0,
                   "ratio_vs_rfft": top["ratio_vs_rfft"],
                   "ratio_vs_fft_c2c": top["ratio_vs_fft_c2c"],
                   "met_vs_rfft": bool(top["ratio_vs_rfft"] <= 10.0),
                   "met_vs_fft_c2c": bool(top["ratio_vs_fft_c2c"] <= 10.0),
                   "applies": top["n"] == 256},
        "peak_rss_mb": peak_rss_mb()}
    doc = {"benchmark": "fusion", "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "machine": machine_info(), "quick": bool(quick), "results": results}
    print_table(spectral, ["n", "dtype", "fusion_median_s", "fusion_spread", "rfft_median_s",
                           "fft_c2c_median_s", "dct_median_s", "ratio_vs_rfft",
                           "ratio_vs_fft_c2c", "ratio_vs_dct"])
    print_table(cg, ["n", "alpha", "iterations", "median_s", "spread"])
    print_table([{"rule": k, **{kk: v[kk] for kk in ("alpha", "rms_error_mm",
                                                     "ratio_to_optimal_alpha")}}
                 for k, v in sweep["rules"].items()],
                ["rule", "alpha", "rms_error_mm", "ratio_to_optimal_alpha"])
    print(f"optimal alpha {sweep['optimal_alpha']:.3g}: rms {sweep['optimal_rms_error_mm']:.3f} mm"
          f" (model {sweep['model_rms_error_mm']:.3f}, registration "
          f"{sweep['registration_rms_error_mm']:.3f})")
    if landmarks is not None:
        print_table(landmarks["rows"], ["alpha", "landmark_error_mm", "rms_vs_truth_mm"])
        print_table([{"rule": k, **v} for k, v in landmarks["rules"].items()],
                    ["rule", "alpha", "landmark_error_mm", "rms_vs_truth_mm"])
    if path is not None:
        write_json(path, doc, what="fusion benchmark")
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None, help="write results here")
    ap.add_argument("--quick", action="store_true", help="small sizes (≤ 30 s smoke run)")
    a = ap.parse_args(argv)
    run_benchmark(a.json, quick=a.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
