"""The coarse → fine parameter grids of the inverse: regions → blocks of ``k`` voxels → voxels,
and adaptive blocks refined only where the data ask.

A stage with ``n`` parameters sets ``θ = P φ`` (``P`` piecewise constant: ``groups[i]`` is the
parameter of mask voxel ``i``); its gradient is ``Pᵀ ∂J/∂θ``.

**Adaptive blocks** (stage ``"adaptive"``): an octree of blocks. Each mask voxel carries the
edge ``k_v`` (a power of 2, voxels) of the leaf block it belongs to; the leaf is the
``k_v``-block of its label that holds it (:func:`leaf_groups`). After a fit on the leaves,
the refinement indicator of a leaf ``b`` with ``k_b > 1`` is the gradient of the objective
with respect to its 8 children's parameters, ``η_b = (Σ_c G_c² / n_c)^½`` with
``G_c = Σ_{v ∈ c} ∂J/∂θ_v`` over the ``n_c`` voxels of child ``c`` (at the leaf's optimum
``Σ_c G_c ≈ 0``: ``η_b`` measures how much the data ask the children to differ).
Dörfler marking (:func:`mark_leaves`) splits the fewest leaves whose ``η²`` sum to a share
:data:`ADAPTIVE_MARK` of the total.
"""

from __future__ import annotations

import numpy as np

from voxlung.errors import InputError

__all__ = ["STAGES", "DEFAULT_STAGES", "stage_plan", "region_groups", "block_groups",
           "prolong_modulus", "leaf_groups", "child_groups", "leaf_indicator", "mark_leaves",
           "ADAPTIVE_MARK", "ADAPTIVE_MIN_GAIN", "ADAPTIVE_MAX_ROUNDS"]

#: every stage name (``"adaptive"``: blocks refined where the data ask, see the module notes)
STAGES = ("regions", "blocks", "voxels", "adaptive")
#: the stages :func:`~voxlung.inverse.estimate_modulus` runs by default
DEFAULT_STAGES = ("regions", "blocks", "voxels")

#: Dörfler share: the refined leaves carry this share of the total ``Σ η²``
ADAPTIVE_MARK = 0.7
#: the adaptive stage stops when a refinement round lowers the objective by less than this
#: share of the previous round's objective above the noise's own misfit (``½ · 3σ² · Σ w``)
ADAPTIVE_MIN_GAIN = 0.02
#: refinement rounds at most (each one L-BFGS-B fit)
ADAPTIVE_MAX_ROUNDS = 6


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


def leaf_groups(labels_c: np.ndarray, mask_c: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """The leaf parameter of each mask voxel: one per (label, edge ``k_v``, ``k_v``-block).

    Parameters
    ----------
    labels_c, mask_c : ndarray ``shape``
        Region labels and the mask.
    edge : int ndarray ``(n,)``
        ``k_v`` per mask voxel (in ``np.flatnonzero(mask_c)`` order), a power of 2.

    Returns
    -------
    int ndarray ``(n,)``
        Parameter indices ``0 … n_leaves − 1``.
    """
    edge = np.asarray(edge, dtype=np.int64)
    idx = np.argwhere(mask_c) // edge[:, None]
    keys = np.column_stack([labels_c[mask_c].astype(np.int64), edge, idx])
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    return inv.astype(np.int64).ravel()


def child_groups(labels_c: np.ndarray, mask_c: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Each mask voxel's child of its leaf (edge ``max(k_v // 2, 1)``): ``(n,)`` indices."""
    return leaf_groups(labels_c, mask_c, np.maximum(np.asarray(edge) // 2, 1))


def leaf_indicator(grad: np.ndarray, leaves: np.ndarray, children: np.ndarray,
                   edge: np.ndarray) -> np.ndarray:
    """``η_b = (Σ_c G_c² / n_c)^½`` per leaf, ``G_c`` the gradient summed over child ``c`` of
    ``n_c`` voxels; 0 for a leaf of edge 1 (it cannot be split). ``η_b²`` is the squared
    gradient with respect to the children's parameters in the voxel-wise norm of θ (the
    first-order gain of splitting the leaf, per unit step).

    Parameters
    ----------
    grad : ndarray ``(n,)``
        ``∂J/∂θ`` per mask voxel.
    leaves, children : int ndarray ``(n,)``
        :func:`leaf_groups` and :func:`child_groups` of the voxels.
    edge : int ndarray ``(n,)``
        Leaf edge per voxel.

    Returns
    -------
    ndarray ``(n_leaves,)``
    """
    nc = int(children.max()) + 1
    nl = int(leaves.max()) + 1
    G = np.bincount(children, weights=grad, minlength=nc)
    n_c = np.bincount(children, minlength=nc).astype(np.float64)
    leaf_of_child = np.zeros(nc, dtype=np.int64)
    leaf_of_child[children] = leaves
    eta2 = np.bincount(leaf_of_child, weights=G * G / np.maximum(n_c, 1.0), minlength=nl)
    splittable = np.zeros(nl, dtype=bool)
    splittable[leaves] = np.asarray(edge) > 1
    return np.where(splittable, np.sqrt(eta2), 0.0)


def mark_leaves(eta: np.ndarray, share: float = ADAPTIVE_MARK) -> np.ndarray:
    """Dörfler marking: the fewest leaves, largest ``η`` first, whose ``Σ η²`` reaches
    ``share`` of the total. Returns a bool ``(n_leaves,)``; none when every ``η`` is 0."""
    eta2 = np.asarray(eta, dtype=np.float64) ** 2
    out = np.zeros(eta2.size, dtype=bool)
    total = eta2.sum()
    if total <= 0:
        return out
    order = np.argsort(-eta2, kind="stable")
    csum = np.cumsum(eta2[order])
    n = int(np.searchsorted(csum, share * total)) + 1
    out[order[:n]] = True
    return out & (eta2 > 0)


def start_edge(block) -> int:
    """The adaptive stage's first leaf edge: the largest ``block`` rounded up to a power of 2."""
    ks = list(block) if isinstance(block, (list, tuple)) else [block]
    k = max(int(v) for v in ks)
    return 1 << max(k - 1, 0).bit_length()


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
        if s in ("blocks", "adaptive"):
            for k in ks:
                if isinstance(k, bool) or int(k) != k or int(k) < 1:
                    raise InputError(f"block must be an integer >= 1 (voxels per block edge), "
                                     f"got {k!r}")
                if s == "blocks":
                    out.append((s, int(k)))
            if s == "adaptive":
                out.append((s, start_edge(ks)))
        else:
            out.append((s, None))
    if not out:
        raise InputError(f"stages is empty: name at least one of {STAGES}")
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
