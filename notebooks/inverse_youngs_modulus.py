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
# # The inverse Young's modulus
#
# Which spatially varying stiffness makes the mechanical model move as the images do?
# `voxlung.inverse.estimate_modulus` minimises the misfit between the model's displacement and a
# target field over log E by L-BFGS-B, with the gradient from one adjoint solve, on parameter
# grids from coarse to fine (label regions → blocks of voxels → voxels) and an H¹ penalty on
# log E.
#
# 1. A case with a **known** E: two lungs whose modulus falls log-linearly from base to apex
#    with a stiff nodule. Its data come from a forward solve on a **2× finer lattice**
#    (block-averaged), so the inverse does not invert its own discretisation ("inverse crime").
# 2. The **end-to-end chain** on the quick phantom: registration of its end-exhale and
#    end-inhale CT, a homogeneous model calibrated to the registered volume change, fusion, E*,
#    the model with E*, and the landmark tables.
#
# Displacements fix E only up to the scale of the load: every estimate assumes the pleural
# pressure it was computed with. `VOXLUNG_SMALL=1` (set by the tests) uses smaller settings.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from voxlung.cases.inverse import make_inverse_case
from voxlung.cli.demo import demo_scene
from voxlung.inverse import estimate_modulus
from voxlung.pipeline.chain import chain_scene, run_chain
from voxlung.pipeline.cycle import build_model

small = os.environ.get("VOXLUNG_SMALL", "0") == "1"

# %% [markdown]
# ## 1. A known modulus, data from a finer lattice

# %%
case = make_inverse_case("gradient-nodule", shape=(16, 12, 20) if small else (20, 16, 24))
est = estimate_modulus(case.problem, case.u_target, weight=case.weight, regions=case.regions,
                       stages=("regions", "blocks", "voxels"), maxiter=15 if small else 30)
rel = case.relative_error(est.E)
print(f"median relative error {np.median(rel):.3f}, misfit RMS {est.misfit_rms_mm:.3f} mm, "
      f"{est.n_forward} forward + {est.n_adjoint} adjoint solves, {est.time_s:.1f} s")
print("regularisation:", est.regularisation["kind"], f"{est.regularisation['weight']:.3g}",
      "—", est.regularisation["rule"])

# %%
m = case.mask
j = int(np.argmax(m.sum(axis=(0, 2))))
fig, ax = plt.subplots(1, 3, figsize=(12, 3.8), constrained_layout=True)
vmin, vmax = np.log10(case.E_true[m].min()), np.log10(case.E_true[m].max())
for a, (name, E) in zip(ax[:2], (("truth", case.E_true), ("estimate E*", est.E)), strict=True):
    im = a.imshow(np.log10(np.where(m, E, np.nan))[:, j, :], origin="lower", vmin=vmin,
                  vmax=vmax, cmap="magma")
    a.set_title(f"{name} (coronal)")
fig.colorbar(im, ax=ax[:2], label="log10 E (Pa)")
h = est.history
ax[2].semilogy([r["misfit_rms_mm"] for r in h], "o-", ms=3)
ax[2].set_xlabel("L-BFGS iteration (all stages)")
ax[2].set_ylabel("misfit RMS (mm)")
ax[2].set_title(" → ".join(dict.fromkeys(r["stage"] for r in h)))

# %% [markdown]
# ## 2. The chain on the quick phantom
#
# The phantom's breathing motion comes from its own analytic model, not from this mechanical
# model: E* is the modulus that makes the pressure-loaded model reproduce that motion, not a
# recovery of the phantom's E. The landmark tables say how close each field comes.

# %%
scene = demo_scene()
if small:
    scene = chain_scene(scene, registration_preset="fast", inverse_stages=("regions",),
                        inverse_maxiter=8)
model = build_model(scene)
ch = run_chain(scene, model)
for line in ch.validation.summary_lines():
    print(line)
print({k: round(v, 1) for k, v in ch.timings_s.items()})

# %%
lungs = model.lungs
j = int(np.argmax(lungs.sum(axis=(0, 2))))
fig, ax = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
panels = (("phantom E", model.truth_E), ("E* (estimated)", ch.E_star),
          ("|fused − truth| (mm)", np.linalg.norm(ch.fields["fused"] - model.truth_displacement,
                                                  axis=-1)))
for a, (name, v) in zip(ax, panels, strict=True):
    img = np.where(lungs, v, np.nan)[:, j, :]
    if name.endswith("E") or "E*" in name:
        img = np.log10(img)
    im = a.imshow(img, origin="lower", cmap="magma" if "E" in name else "inferno")
    a.set_title(name)
    fig.colorbar(im, ax=a, shrink=0.8)
