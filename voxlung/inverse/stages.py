"""The coarse → fine parameter grids of the inverse: regions → blocks of ``k`` voxels → voxels.

A stage with ``n`` parameters sets ``θ = P φ`` (``P`` piecewise constant: ``groups[i]`` is the
parameter of mask voxel ``i``); its gradient is ``Pᵀ ∂J/∂θ``.
"""

from __future__ import annotations

import numpy as np

from voxlung.errors import InputError

__all__ = ["STAGES", "stage_plan", "region_groups", "block_groups", "prolong_modulus"]

STAGES = ("regions", "blocks", "voxels")


def region_groups(labels_c: np.ndarray, mask_c: np.ndarray) -> np.ndarray:
    """One parameter per label present on the mask voxels: ``(n,)`` parameter indices."""
    _, inv = np.unique(labels_c[mask_c], return_inverse=True)
    return inv.astype(np.int64).ravel()


def block_groups(labels_c: np.ndarray, mask_c: np.ndarray, k: int) -> np.ndarray:
    """One parameter per ``k³`` block and label (blocks never straddle two labels): ``(n,)``
    parameter indices of the mask voxels."""
    idx = np.argwhere(mask_c) // k
    keys = np.column_stack([labels_c[mask_c].astype(np.int64), idx])
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    return inv.astype(np.int64).ravel()


def stage_plan(stages, block) -> list[tuple[str, int | None]]:
    """``[(stage, k or None), ...]``: ``stages`` and ``block`` checked, one ``("blocks", k)``
    per block edge.

    Raises
    ------
    InputError
        An unknown stage, a block edge not an integer ≥ 1, no stage.
    """
    if isinstance(stages, str):
        stages = (stages,)
    ks = list(block) if isinstance(block, (list, tuple)) else [block]
    out = []
    for s in stages:
        if s not in STAGES:
            raise InputError(f"stages must be drawn from {STAGES}, got {s!r}")
        if s == "blocks":
            for k in ks:
                if isinstance(k, bool) or int(k) != k or int(k) < 1:
                    raise InputError(f"block must be an integer >= 1 (voxels per block edge), "
                                     f"got {k!r}")
                out.append((s, int(k)))
        else:
            out.append((s, None))
    if not out:
        raise InputError("stages is empty: name at least one of 'regions', 'blocks', 'voxels'")
    return out



def prolong_modulus(E_coarse, factor: int, mask) -> np.ndarray:
    """A modulus on a lattice ``factor`` times coarser
    (:meth:`voxlung.grid.VoxelGrid.downsample`) repeated onto the fine lattice, to start
    :func:`estimate_modulus` there (e.g. a 10 mm estimate starting a ``stages=("voxels",)``
    run on 5 mm). Fine mask voxels whose coarse voxel has no
    modulus get the coarse estimate's geometric mean; 0 outside ``mask``. Pa."""
    Ec = np.asarray(E_coarse, dtype=np.float64)
    f = int(factor)
    mask = np.asarray(mask, dtype=bool)
    if f < 1 or tuple(n * f for n in Ec.shape) != mask.shape:
        raise InputError(f"E_coarse {Ec.shape} times {factor} is not the fine shape "
                         f"{mask.shape}")
    ok = Ec > 0
    if not ok.any():
        raise InputError("E_coarse has no positive modulus")
    E = np.repeat(np.repeat(np.repeat(Ec, f, 0), f, 1), f, 2)
    fill = float(np.exp(np.mean(np.log(Ec[ok]))))
    return np.where(mask, np.where(E > 0, E, fill), 0.0)
