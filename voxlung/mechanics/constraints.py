"""Dirichlet anchors and the check that no part of the mask floats.

A face-connected component of the mask (6-connectivity: voxels that share only
an edge or a corner form a hinge, not a rigid joint) needs constraints that
remove all six rigid-body motions. Its constrained DOFs (Dirichlet or spring)
are tested by the rank of the 6 × 6 Gram matrix of the rigid-body modes
restricted to them; a component whose rank is below 6 makes the system
singular, and :func:`check_supported` names it before any solve starts.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.errors import SingularSystemError
from voxlung.grid import VoxelGrid

__all__ = ["anchor_nodes", "check_supported", "mask_components"]


def anchor_nodes(anchor_mask: np.ndarray) -> np.ndarray:
    """Nodal mask ``(nz+1, ny+1, nx+1)`` of all corners of the voxels in ``anchor_mask``."""
    a = np.asarray(anchor_mask, dtype=bool)
    nz, ny, nx = a.shape
    out = np.zeros((nz + 1, ny + 1, nx + 1), dtype=bool)
    for c in range(8):
        dk, dj, di = c >> 2 & 1, c >> 1 & 1, c & 1
        out[dk:dk + nz, dj:dj + ny, di:di + nx] |= a
    return out


def mask_components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Face-connected components of ``mask``: (labels, count)."""
    return ndimage.label(np.asarray(mask, dtype=bool))


def check_supported(mask, fixed, springs, spacing, *, grid: VoxelGrid | None = None,
                    offset_zyx=(0, 0, 0)) -> int:
    """Raise :class:`SingularSystemError` if a component of ``mask`` can move rigidly.

    Parameters
    ----------
    mask : bool (nz, ny, nx)
        Active voxels.
    fixed : bool (nz+1, ny+1, nx+1, 3)
        Dirichlet DOFs.
    springs : ndarray (nz+1, ny+1, nx+1, 3) or None
        Foundation springs per DOF (positive = supported).
    spacing : (hx, hy, hz)
        Voxel size (any length unit; only used for the geometry of the test).
    grid : VoxelGrid, optional
        Grid of the (possibly cropped) mask, for naming positions in mm.
    offset_zyx : tuple of int
        Index of ``mask[0, 0, 0]`` in ``grid`` when the mask is a crop.

    Returns
    -------
    int
        Number of components (all supported).
    """
    mask = np.asarray(mask, dtype=bool)
    labels, n = mask_components(mask)
    if n == 0:
        raise SingularSystemError("the mask is empty: nothing to solve")
    # node label: the label of any voxel touching the node (hinge nodes go to one of them)
    nz, ny, nx = mask.shape
    node_label = np.zeros((nz + 1, ny + 1, nx + 1), dtype=labels.dtype)
    for c in range(8):
        dk, dj, di = c >> 2 & 1, c >> 1 & 1, c & 1
        view = node_label[dk:dk + nz, dj:dj + ny, di:di + nx]
        np.maximum(view, labels, out=view)
    constrained = np.asarray(fixed, dtype=bool).copy()
    if springs is not None:
        constrained |= np.asarray(springs) > 0
    h = np.asarray(spacing, dtype=np.float64)
    kk, jj, ii, cc = np.nonzero(constrained & (node_label[..., None] > 0))
    lab = node_label[kk, jj, ii]
    # geometry relative to each component's centroid, scaled by its size
    vox_idx = np.nonzero(labels)
    vl = labels[vox_idx]
    counts = np.bincount(vl, minlength=n + 1).astype(np.float64)
    cen = np.stack([np.bincount(vl, weights=(vox_idx[2 - d] + 0.5) * h[d], minlength=n + 1)
                    for d in range(3)], axis=1) / np.maximum(counts, 1)[:, None]
    size = np.cbrt(np.maximum(counts, 1) * np.prod(h))
    x = np.stack([ii * h[0], jj * h[1], kk * h[2]], axis=1) - cen[lab]
    x /= size[lab][:, None]
    # rigid-mode row of each constrained DOF: translation e_c and rotations (ω × x)_c
    R = np.zeros((lab.size, 6))
    R[np.arange(lab.size), cc] = 1.0
    # rotation about x: (0, -z, y); about y: (z, 0, -x); about z: (-y, x, 0)
    R[:, 3] = np.where(cc == 1, -x[:, 2], np.where(cc == 2, x[:, 1], 0.0))
    R[:, 4] = np.where(cc == 0, x[:, 2], np.where(cc == 2, -x[:, 0], 0.0))
    R[:, 5] = np.where(cc == 0, -x[:, 1], np.where(cc == 1, x[:, 0], 0.0))
    G = np.zeros((n + 1, 6, 6))
    for p in range(6):
        for q in range(p, 6):
            G[:, p, q] = G[:, q, p] = np.bincount(lab, weights=R[:, p] * R[:, q],
                                                  minlength=n + 1)
    bad = []
    for comp in range(1, n + 1):
        w = np.linalg.eigvalsh(G[comp])
        scale = max(float(counts[comp]) ** (2.0 / 3.0), 1.0)
        free_modes = int(np.sum(w < 1e-8 * scale))
        if free_modes:
            bad.append((comp, free_modes))
    if bad:
        lines = []
        for comp, free_modes in bad[:5]:
            idx = np.argwhere(labels == comp)
            lo, hi = idx.min(0), idx.max(0)
            where = f"voxels z,y,x {(lo + offset_zyx).tolist()}..{(hi + offset_zyx).tolist()}"
            if grid is not None:
                cm = np.zeros(grid.shape, dtype=bool)
                sl = tuple(slice(o + a, o + b + 1) for o, a, b in zip(offset_zyx, lo, hi,
                                                                        strict=True))
                cm[sl] = True
                bmin, bmax = grid.bounding_box_mm(cm)
                where = (f"bounding box {np.round(bmin, 1).tolist()} .. "
                         f"{np.round(bmax, 1).tolist()} mm (LPS)")
            kind = ("no anchor and no support" if free_modes == 6 else
                    f"{free_modes} of 6 rigid-body motions unconstrained")
            lines.append(f"component {comp} of {n}: {int(counts[comp])} voxels, {where}: {kind}")
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise SingularSystemError(
            "the system is singular: " + "; ".join(lines) + more
            + ". Anchor each component (e.g. an apex or hilum label), add chest-wall support "
            "(support_stiffness), or remove the component from the mask.")
    return n
