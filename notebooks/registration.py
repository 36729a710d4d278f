# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Registration of two breathing phases
#
# `voxlung.register` finds the displacement `u` on the fixed (end-exhale) grid, in mm and LPS,
# with `moving(X + u(X)) ≈ fixed(X)`: multiresolution variational optical flow (Gaussian
# pyramid aware of anisotropic spacing, warps per level, Horn–Schunck or TV energy linearised
# by a Taylor expansion, red-black SOR in numba), with sliding at the lung boundary when a
# lung mask is given.
#
# Here we register the phantom's end-exhale phase to its end-inhale phase and compare with the
# phantom's exact motion. `VOXLUNG_SMALL=1` (set by the tests) uses the quick phantom.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from voxlung.phantom import make_phantom
from voxlung.registration import diagnostics as D
from voxlung.registration import register

small = os.environ.get("VOXLUNG_SMALL", "0") == "1"
ph = make_phantom("quick" if small else "full", seed=0)
ref, tgt = ph.reference_phase, 0
fixed, moving = ph.ct[ref], ph.ct[tgt]
lungs = ph.masks["lungs"]
truth = ph.displacement(tgt)
print(ph.grid)

# %% [markdown]
# ## Register, with and without sliding

# %%
res = register((fixed, ph.grid), (moving, ph.grid), mask=lungs,
               fixed_landmarks=ph.landmarks[ref], moving_landmarks=ph.landmarks[tgt])
plain = register((fixed, ph.grid), (moving, ph.grid), sliding=False, mask=lungs)
for name, r in (("sliding", res), ("no sliding", plain)):
    e = D.endpoint_error(r.displacement, truth, lungs)
    print(f"{name:>10}: endpoint error in the lungs {e['mean']:.2f} mm mean, {e['p95']:.2f} p95, "
          f"{r.diagnostics['seconds_total']:.1f} s")
print("before registration:", round(D.endpoint_error(0 * truth, truth, lungs)["mean"], 2), "mm")

# %% [markdown]
# ## The field on slices (SI component) and the error maps

# %%
k = fixed.shape[0] // 2
j = int(np.argmax(lungs.sum(axis=(0, 2))))
err = np.linalg.norm(res.displacement - truth, axis=-1)
err_plain = np.linalg.norm(plain.displacement - truth, axis=-1)
fig, ax = plt.subplots(2, 3, figsize=(12, 7))
panels = [(fixed[:, j], "fixed (coronal)", "gray", None), (truth[:, j, :, 2], "truth u_SI (mm)",
          "RdBu", None), (res.displacement[:, j, :, 2], "registered u_SI (mm)", "RdBu", None),
          (err[:, j], "|error| sliding (mm)", "magma", (0, 3)),
          (err_plain[:, j], "|error| no sliding (mm)", "magma", (0, 3)),
          (res.confidence[:, j], "confidence τ", "viridis", (0, 1))]
for a, (img, title, cmap, lim) in zip(ax.ravel(), panels, strict=True):
    kw = {"vmin": lim[0], "vmax": lim[1]} if lim else {}
    im = a.imshow(img, origin="lower", cmap=cmap, **kw)
    a.set_title(title)
    a.axis("off")
    fig.colorbar(im, ax=a, shrink=0.7)
fig.tight_layout()
fig.savefig("registration_slices.png", dpi=80)

# %% [markdown]
# ## Landmark table (unsnapped: field interpolated at the exact points; snapped: DIR-Lab
# style, points and predictions rounded to voxel centres)

# %%
rows = []
for kind in ("unsnapped", "snapped"):
    lm = res.diagnostics["landmarks"][kind]
    for when, t in (("before", lm["before"]), ("after", lm)):
        rows.append([kind, when, f"{t['magnitude']['mean']:.2f} ± {t['magnitude']['sd']:.2f}"]
                    + [f"{t['per_direction'][d]['mean']:.2f}" for d in ("LR", "AP", "SI")])
print(f"{'':10} {'':7} {'|e| mm':>14} {'LR':>6} {'AP':>6} {'SI':>6}")
for r in rows:
    print(f"{r[0]:10} {r[1]:7} {r[2]:>14} {r[3]:>6} {r[4]:>6} {r[5]:>6}")

# %% [markdown]
# ## Other diagnostics: Jacobian, residual, confidence

# %%
jac = res.diagnostics["jacobian"]
print(f"det J in the lungs: min {jac['min']:.3f}, mean {jac['mean']:.3f}, "
      f"folding {100 * jac['folding_fraction']:.4f} %")
print("residual before/after (rms, normalised):", round(res.diagnostics["residual_before"]["rms"],
      4), round(res.diagnostics["residual_after"]["rms"], 4))
print("mean τ in the lungs:", round(float(res.confidence[lungs].mean()), 3))
assert D.endpoint_error(res.displacement, truth, lungs)["mean"] < 1.5
