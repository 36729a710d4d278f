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
# # A breathing cycle: gravity, and the stiffness of the lung
#
# A linear, drained, quasi-static lung is a sum of one solve per load pattern — a unit
# pleural-pressure change and gravity — scaled by their time functions (the seed study's breath:
# inhale 2 s, exhale 3 s; gravity ramped in over the first second).
# `voxlung.pipeline.cycle.solve_cycle` does that for a scene; here we
#
# 1. follow landmarks over a cycle with and without gravity (the breath calibrated to the same
#    tidal volume in both, the chest wall carrying the weight), and
# 2. compare the phantom's heterogeneous E with uniform E of 800, 8 000 and 80 000 Pa under the
#    same pleural-pressure change, at an apex and a base point (the seed's figure 3-6, in form);
# 3. switch on poroelastic air flow and large deformation where their numbers call for them.
#
# `VOXLUNG_SMALL=1` (set by the tests) uses a coarser time axis.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from voxlung.pipeline.compare import compare_effect
from voxlung.pipeline.cycle import build_model, solve_cycle
from voxlung.scene import parse_scene

small = os.environ.get("VOXLUNG_SMALL", "0") == "1"
dt = 0.25 if small else 0.1
base = {"scene": {"name": "breathing notebook"},
        "volume": {"source": "phantom", "size": "quick", "seed": 0},
        "material": {"E": "hu-rule", "density": "hu"},
        "loading": {"calibrate": "volume", "target_volume_ml": 400.0},
        "effects": {"gravity": True, "chest_wall": True, "nonlinear_geometry": False},
        "time": {"dt_s": dt}}
scene = parse_scene(base)
model = build_model(scene)
print(f"{model.description}: lungs {model.lung_volume_ml:.0f} mL, "
      f"{len(model.landmarks)} landmarks")

# %% [markdown]
# ## 1. With and without gravity
#
# `compare_effect` freezes every other decision of the scene, so the two runs differ by gravity
# alone; both breaths are calibrated to 400 mL.

# %%
cmp = compare_effect(scene, model, "gravity")
on, off = cmp["on"], cmp["off"]
t = on.times_s
z0 = model.landmarks[:, 2]
lo, hi = np.argmin(z0), np.argmax(z0)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
for i, name in ((lo, "lowest landmark (base)"), (hi, "highest landmark (apex)")):
    for res, style, lab in ((on, "-", "gravity"), (off, "--", "no gravity")):
        d = res.landmarks_mm[:, i] - res.landmarks_mm[0, i]
        ax[0].plot(t, d[:, 2], style, label=f"{name}, {lab}")
        ax[1].plot(t, d[:, 1], style, label=f"{name}, {lab}")
ax[0].set_ylabel("SI displacement (mm)")
ax[1].set_ylabel("AP displacement (mm, posterior +)")
for a in ax:
    a.set_xlabel("time (s)")
ax[0].legend(fontsize=7)
fig.tight_layout()

# %%
for lung, axes in cmp["per_lung"].items():
    print(lung, {k: round(v["peak_abs_mm"], 2) for k, v in axes.items()})

# %% [markdown]
# ## 2. Heterogeneous vs uniform E under the same pressure
#
# The same pleural-pressure change (the amplitude the calibrated heterogeneous run found) on
# uniform lungs of 800, 8 000 and 80 000 Pa: in a linear model u scales as 1/E, and the
# heterogeneous lung moves most where it is soft.

# %%
amp = off.calibration["peak_pressure_Pa"]
runs = {}
for label, E in (("heterogeneous (HU rule)", "hu-rule"), ("800 Pa", 800.0),
                 ("8 000 Pa", 8000.0), ("80 000 Pa", 80000.0)):
    sc = parse_scene({**base, "material": {"E": E, "density": "hu"},
                      "loading": {"calibrate": "none", "amplitude_Pa": amp},
                      "effects": {"gravity": False, "chest_wall": False,
                                  "nonlinear_geometry": False}})
    runs[label] = solve_cycle(sc, model)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
for (i, name), a in zip(((hi, "apex point"), (lo, "base point")), ax, strict=True):
    for label, res in runs.items():
        d = np.linalg.norm(res.landmarks_mm[:, i] - res.landmarks_mm[0, i], axis=-1)
        a.semilogy(res.times_s[1:], d[1:], label=label)
    a.set_title(name)
    a.set_xlabel("time (s)")
    a.set_ylabel("|u| (mm)")
ax[0].legend(fontsize=7)
fig.tight_layout()

# %%
for label, res in runs.items():
    print(f"{label:>24}: tidal volume {res.calibration['tidal_volume_ml']:7.1f} mL, "
          f"base motion {res.stats['base_motion_mm']:6.2f} mm")
# linear scaling: uniform E ten times stiffer moves ten times less
r = runs["800 Pa"].calibration["tidal_volume_ml"] / runs["8 000 Pa"].calibration[
    "tidal_volume_ml"]
assert abs(r - 10.0) < 1e-6 * 10, r

# %% [markdown]
# ## 3. Poroelastic air flow and large deformation
#
# Two effects the seed's parameters leave off, switched on where their numbers call for them
# (on the small two-lung toy model, so that the comparison runs in seconds):
#
# * **poroelastic**: with a permeability of 3e-10 m² (≈ 30 000× below the seed's) and a 1 s
#   breath, the consolidation time is not ≪ the period: air must flow out through the hilum,
#   so the lung's volume lags the drained (elastic) response and stays below it;
# * **nonlinear geometry**: a breath of 40 % of the lung volume strains it beyond the
#   small-strain range; the total-Lagrangian St Venant–Kirchhoff cycle (pressure following
#   the deformed pleura) differs from the linear one by millimetres.

# %%
from voxlung.pipeline.cycle import ellipsoid_lungs  # noqa: E402

toy = ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))
toy_base = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
            "material": {"E": 1000.0, "density": 250.0},
            "effects": {"gravity": False, "inertia": False}}
poro_scene = parse_scene({**toy_base,
                          "material": {"E": 1000.0, "density": 250.0, "permeability_m2": 3e-10},
                          "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
                          "time": {"period_s": 1.0, "inhale_s": 0.4, "dt_s": 0.1},
                          "effects": {"gravity": False, "inertia": False,
                                      "nonlinear_geometry": False, "poroelastic": "auto"}})
poro = solve_cycle(poro_scene, toy)
print(poro.decisions["poroelastic"].line())
drained = poro.factors["pressure"] * poro.calibration["volume_per_Pa_ml"]
big = 0.4 * toy.lung_volume_ml
nl_scene = parse_scene({**toy_base, "loading": {"calibrate": "volume", "target_volume_ml": big},
                        "time": {"dt_s": 1.0 if small else 0.5},
                        "effects": {"gravity": False, "inertia": False, "poroelastic": False,
                                    "nonlinear_geometry": "auto"}})
nl = solve_cycle(nl_scene, toy)
print(nl.decisions["nonlinear_geometry"].line())
k = nl.peak_index
lin = nl.factors["pressure"][k] * nl.patterns["pressure"].displacement
diff = np.linalg.norm(nl.displacement(k) - lin, axis=-1)[toy.lungs]
print(f"nonlinear vs linear at end-inhale: max {diff.max():.2f} mm, mean {diff.mean():.2f} mm")

fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
ax[0].plot(poro.times_s, drained, "--", label="drained (elastic)")
ax[0].plot(poro.times_s, poro.volume_ml, "-", label="poroelastic")
ax[0].plot(poro.times_s, -poro.poro.air_through_drains_ml, ":", label="air in through the hilum")
ax[0].set_xlabel("time (s)")
ax[0].set_ylabel("ΔV (mL)")
ax[0].legend(fontsize=7)
ax[1].plot(nl.times_s, nl.factors["pressure"] * nl.calibration["volume_per_Pa_ml"], "--",
           label="linear")
ax[1].plot(nl.times_s, nl.volume_ml, "-", label="St Venant–Kirchhoff")
ax[1].set_xlabel("time (s)")
ax[1].set_ylabel("ΔV (mL)")
ax[1].legend(fontsize=7)
fig.tight_layout()
