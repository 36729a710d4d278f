# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Exploring the volumes: the synthetic 4DCT phantom and the POPI chest CT
#
# Orthogonal slices, HU histograms, label overlays, landmarks, the Young's modulus map and the
# motion truth of the quick phantom; then the same look at the POPI sample CT with its lung
# segmentation (skipped when the sample data are not on this machine).
#
# Conventions: arrays are `[z, y, x]`; world coordinates are LPS mm (x → patient left,
# y → posterior, z → superior); axial images are shown in radiological layout (patient left on
# the right of the image, anterior at the top).
#
# POPI data: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a point-validated
# pixel-based breathing thorax model", ICCR, Toronto, 2007.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.io import read_image
from voxlung.io.datasets import popi_ct
from voxlung.phantom import make_phantom
from voxlung.segment import dice, segment_lungs

SMALL = os.environ.get("VOXLUNG_SMALL") == "1"
ph = make_phantom("quick", seed=0)
g = ph.grid
print(g)
print({k: f"{v.sum() * g.voxel_volume / 1000:.0f} mL" for k, v in ph.masks.items()})


# %%
def slices(volume, grid, k=None, j=None, i=None):
    """Axial, coronal, sagittal slices through voxel (k, j, i) and their mm extents."""
    nz, ny, nx = grid.shape
    k = nz // 2 if k is None else k
    j = ny // 2 if j is None else j
    i = nx // 2 if i is None else i
    ex, ey, ez = grid.extent
    return [("axial", volume[k], (0, ex, ey, 0)),
            ("coronal", volume[:, j, :][::-1], (0, ex, 0, ez)),
            ("sagittal", volume[:, :, i][::-1], (0, ey, 0, ez))]


def show(volume, grid, title, overlay=None, **kw):
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    ov = slices(overlay, grid) if overlay is not None else [None] * 3
    for ax, (name, img, ext), o in zip(axes, slices(volume, grid), ov, strict=True):
        ax.imshow(img, extent=ext, **kw)
        if o is not None:
            ax.contour(o[1], levels=np.arange(0.5, o[1].max() + 1), extent=o[2],
                       origin="upper", linewidths=0.8, cmap="tab10")
        ax.set_title(f"{title}: {name}")
        ax.set_xlabel("mm")
    fig.tight_layout()
    return fig


ref = ph.ct[ph.reference_phase]
show(ref, g, "phantom end-exhale", cmap="gray", vmin=-1000, vmax=400)
show(ph.ct[0], g, "phantom end-inhale", cmap="gray", vmin=-1000, vmax=400)

# %% [markdown]
# ## HU histograms per tissue and label overlays

# %%
fig, ax = plt.subplots(figsize=(7, 4))
for name in ("lung_left", "lung_right", "vessel", "tumour", "bone", "body"):
    ax.hist(ref[ph.labels.mask(name)], bins=120, range=(-1100, 900), histtype="step",
            density=True, label=name)
ax.set_xlabel("HU")
ax.legend()
show(ref, g, "labels", overlay=ph.labels.array, cmap="gray", vmin=-1000, vmax=400)

# %% [markdown]
# ## Landmarks (vessel bifurcations first, then spread points) and the E map

# %%
X = ph.landmarks[ph.reference_phase]
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
axes[0].scatter(X[:100, 0], X[:100, 2], s=8, label="bifurcations")
axes[0].scatter(X[100:, 0], X[100:, 2], s=8, label="spread")
axes[0].set_xlabel("x (mm, → L)")
axes[0].set_ylabel("z (mm, → S)")
axes[0].legend()
axes[0].set_title("landmarks, coronal projection")
E = np.where(ph.masks["lungs"], ph.E, np.nan)
j = g.shape[1] // 2
im = axes[1].imshow(np.log10(E[:, j, :][::-1]), extent=(0, g.extent[0], 0, g.extent[2]),
                    cmap="viridis")
fig.colorbar(im, ax=axes[1], label="log10 E (Pa)")
axes[1].set_title("Young's modulus in the lungs (coronal)")
print(f"E in the lungs: mean {ph.E[ph.masks['lungs']].mean():.0f} Pa, "
      f"apex median {np.median(ph.E[ph.masks['apex']]):.0f} Pa")

# %% [markdown]
# ## Motion truth at end-inhale: coronal quiver of (u_x, u_z) and |u|

# %%
u = ph.displacement(0)
step = 4
sl = u[::step, j, ::step]
P = g.voxel_centres()[::step, j, ::step]
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
axes[0].imshow(ref[:, j, :], cmap="gray", vmin=-1000, vmax=400, origin="lower",
               extent=(P[..., 0].min(), P[..., 0].max(), P[..., 2].min(), P[..., 2].max()))
axes[0].quiver(P[..., 0], P[..., 2], sl[..., 0], sl[..., 2], color="tab:orange",
               angles="xy", scale_units="xy", scale=0.5)
axes[0].set_title("u (x, z) at end-inhale, arrows × 2")
im = axes[1].imshow(np.linalg.norm(u[:, j, :], axis=-1), origin="lower", cmap="magma")
fig.colorbar(im, ax=axes[1], label="|u| (mm)")
axes[1].set_title("|u|: the lung slides, the chest wall stays")
J = ph.jacobian_determinant(0, "lungs")[ph.masks["lungs"]]
print(f"max |u| {np.abs(u).max():.1f} mm, det J in the lungs {J.min():.3f} .. {J.max():.3f}")

# %% [markdown]
# ## The POPI chest CT and its lung segmentation (skipped without the sample data)

# %%
path = popi_ct("2mm")
if path is None:
    print("POPI sample CT not found: skipping this part")
else:
    ct, pg = read_image(path)
    if SMALL:  # every second voxel: a quick look on small machines
        ct = ct[::2, ::2, ::2]
        pg = VoxelGrid(ct.shape, pg.spacing * 2, pg.origin, pg.direction)
    seg = segment_lungs(ct, pg, name=path.name)
    print(pg, {k: f"{v:.0f} mL" for k, v in seg.volumes_ml.items()})
    show(ct, pg, "POPI", overlay=seg.labels.array, cmap="gray", vmin=-1000, vmax=400)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(ct[seg.masks["lungs"]], bins=120, range=(-1100, 200), histtype="step",
            label="lungs")
    ax.hist(ct[seg.masks["body"] & ~seg.masks["lungs"]], bins=120, range=(-1100, 200),
            histtype="step", label="rest of the body")
    ax.set_xlabel("HU")
    ax.legend()

# %% [markdown]
# ## The segmentation on the phantom, against its truth

# %%
seg_ph = segment_lungs(ref, g)
print(f"phantom lung Dice {dice(seg_ph.masks['lungs'], ph.masks['lungs']):.3f}")
