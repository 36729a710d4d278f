"""Index arithmetic of the voxel lattice shared by every stage: voxels ↔ corner nodes, faces.

A voxel array has shape ``(nz, ny, nx)``; its corner nodes form the array
``(nz+1, ny+1, nx+1)``. Voxel ``[k, j, i]`` has the 8 corners
``[k + dk, j + dj, i + di]`` with ``(dk, dj, di)`` ∈ {0, 1}³ (:data:`CORNERS`, local node
``a = di + 2 dj + 4 dk`` as in :mod:`voxlung.mechanics.element`). Trailing axes (vector
components) are carried along unchanged.

Faces: the face of voxel ``[k, j, i]`` on side ``s`` = ±1 of lattice component ``c``
(0, 1, 2 = x, y, z) has its 4 nodes on the node plane ``index_c + (s > 0)``.
:data:`FACE_SIDES` names the six sides in the order used by arrays of shape ``(..., 6)``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError

__all__ = ["as_mask", "CORNERS", "FACE_SIDES", "COMPONENT_AXIS", "parse_side", "scatter_corners",
           "height_thirds",
           "voxel_corner_nodes", "gather_corners", "corner_mean", "face_to_nodes", "smoothstep",
           "block_mean", "nearest_fill", "jacobian_determinant"]

#: corner offsets (dk, dj, di) of local node a = di + 2 dj + 4 dk
CORNERS = tuple((a >> 2 & 1, a >> 1 & 1, a & 1) for a in range(8))

#: the six sides of a voxel as (component, sign), in the order of ``(..., 6)`` face arrays
FACE_SIDES = ((0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1))
_SIDE_NAMES = ("-x", "+x", "-y", "+y", "-z", "+z")

#: array axis of lattice component c (x → axis 2, y → axis 1, z → axis 0)
COMPONENT_AXIS = {0: 2, 1: 1, 2: 0}


def as_mask(a, name: str = "mask") -> np.ndarray:
    """A voxel (or node) mask as a bool array, by one documented rule.

    Accepted: a bool array, or a numeric array whose values are all exactly 0 or 1
    (an integer label image of one label, a float 0/1 mask). Anything else — NaN (a float mask
    with NaN background), other labels, fractional values — is refused with
    :class:`~voxlung.errors.InputError`: threshold it explicitly (``labels == k``,
    ``np.nan_to_num(m) > 0.5``) so that no value is silently taken as tissue.
    """
    arr = np.asarray(a)
    if arr.dtype == bool:
        return arr
    if not (np.issubdtype(arr.dtype, np.number)):
        raise InputError(f"{name} must be a boolean array, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.inexact):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise InputError(
                f"{name} has {int(bad.sum())} NaN/inf values: a mask must be boolean (or 0/1); "
                "NaN would count as tissue. Threshold it explicitly, e.g. "
                "np.nan_to_num(m) > 0.5")
    other = (arr != 0) & (arr != 1)
    if other.any():
        vals = np.unique(arr[other])[:5]
        raise InputError(
            f"{name} has {int(other.sum())} values other than 0 and 1 (e.g. {vals.tolist()}); "
            "a mask must be boolean or 0/1. Select a label explicitly, e.g. labels == k")
    return arr.astype(bool)


def parse_side(name: str) -> tuple[int, int]:
    """``"+z"``, ``"z+"``, ``"-x"``, ``"x-"`` … → ``(component, sign)``.

    Raises
    ------
    InputError
        For any other name (a ``ValueError`` too).
    """
    s = str(name).strip().lower()
    if len(s) == 2 and s[0] in "+-" and s[1] in "xyz":
        sign, axis = s[0], s[1]
    elif len(s) == 2 and s[1] in "+-" and s[0] in "xyz":
        axis, sign = s[0], s[1]
    else:
        raise InputError(f"side {name!r} is not one of {', '.join(_SIDE_NAMES)} "
                         "(or 'x+', 'z-', …)")
    return "xyz".index(axis), (1 if sign == "+" else -1)


def scatter_corners(values: np.ndarray, *, op=np.add, out: np.ndarray | None = None
                    ) -> np.ndarray:
    """Combine each voxel's value into its 8 corner nodes with the ufunc ``op``.

    Parameters
    ----------
    values : ndarray ``(nz, ny, nx, ...)``
    op : numpy ufunc
        ``np.add`` (sum over the adjacent voxels), ``np.logical_or``, ``np.maximum`` …
    out : ndarray ``(nz+1, ny+1, nx+1, ...)``, optional
        Accumulated into (zeros / False of ``values``' dtype by default).
    """
    v = np.asarray(values)
    nz, ny, nx = v.shape[:3]
    if out is None:
        out = np.zeros((nz + 1, ny + 1, nx + 1) + v.shape[3:], dtype=v.dtype)
    for dk, dj, di in CORNERS:
        view = out[dk:dk + nz, dj:dj + ny, di:di + nx]
        op(view, v, out=view)
    return out


def voxel_corner_nodes(voxels: np.ndarray) -> np.ndarray:
    """Nodal bool mask ``(nz+1, ny+1, nx+1)`` of all corners of the voxels in ``voxels``."""
    return scatter_corners(np.asarray(voxels, dtype=bool), op=np.logical_or)


def gather_corners(nodal: np.ndarray) -> np.ndarray:
    """Sum of the 8 corner values of every voxel: nodal ``(nz+1, ny+1, nx+1, ...)`` → voxel
    ``(nz, ny, nx, ...)``."""
    a = np.asarray(nodal)
    nz, ny, nx = (n - 1 for n in a.shape[:3])
    out = np.zeros((nz, ny, nx) + a.shape[3:], dtype=np.result_type(a.dtype, np.float64))
    for dk, dj, di in CORNERS:
        out += a[dk:dk + nz, dj:dj + ny, di:di + nx]
    return out


def corner_mean(nodal: np.ndarray) -> np.ndarray:
    """Mean of the 8 corner values of every voxel (a trilinear field at the voxel centre)."""
    return gather_corners(nodal) / 8.0


def face_to_nodes(face: np.ndarray, component: int, sign: int, value) -> np.ndarray:
    """Spread a per-face quantity equally onto the 4 nodes of each face.

    Parameters
    ----------
    face : bool ndarray ``(nz, ny, nx)``
        Voxels whose face on side ``sign`` of lattice ``component`` carries ``value``.
    component : int
        0, 1, 2 for the lattice x, y, z axes.
    sign : int
        +1 or −1.
    value : float or ndarray ``(nz, ny, nx)``
        The face's total (e.g. a force = traction × area); each node gets ``value / 4``.

    Returns
    -------
    ndarray ``(nz+1, ny+1, nx+1)``
    """
    face = np.asarray(face, dtype=bool)
    nz, ny, nx = face.shape
    out = np.zeros((nz + 1, ny + 1, nx + 1))
    w = np.where(face, value, 0.0) / 4.0
    ax = COMPONENT_AXIS[component]
    others = [a for a in range(3) if a != ax]
    for o1 in (0, 1):
        for o2 in (0, 1):
            start = [0, 0, 0]
            start[ax] = 1 if sign > 0 else 0
            start[others[0]] = o1
            start[others[1]] = o2
            sl = tuple(slice(s, s + n) for s, n in zip(start, (nz, ny, nx), strict=True))
            out[sl] += w
    return out


def smoothstep(e0: float, e1: float, x):
    """Hermite smoothstep: 0 for ``x ≤ e0``, 1 for ``x ≥ e1``, ``3t² − 2t³`` in between."""
    t = np.clip((np.asarray(x) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def block_mean(a: np.ndarray, f: int) -> np.ndarray:
    """Mean of ``f × f × f`` blocks of ``a`` (``[z, y, x]`` or ``[z, y, x, c]``; the axes
    trimmed to multiples of ``f``)."""
    nz, ny, nx = (n // f for n in a.shape[:3])
    a = a[: nz * f, : ny * f, : nx * f]
    return a.reshape(nz, f, ny, f, nx, f, *a.shape[3:]).mean(axis=(1, 3, 5))


def nearest_fill(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``values`` inside ``mask``, the value of the nearest ``mask`` voxel outside it."""
    idx = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return values[tuple(idx)]


def jacobian_determinant(u: np.ndarray, grid) -> np.ndarray:
    """``det(I + ∇u)`` per voxel of the map ``X → X + u(X)``; < 0 means folding.

    ``u``: ``grid.shape + (3,)`` mm in LPS components (x, y, z) on the
    :class:`~voxlung.grid.VoxelGrid` ``grid``; central differences in the lattice's own
    frame (the determinant does not depend on the frame).
    """
    grid.check_array(u, "displacement", vector=True)
    from voxlung.kernels import registration as _kr

    ul = np.ascontiguousarray(grid.vector_to_lattice(u).astype(u.dtype))
    out = np.empty(grid.shape, dtype=np.result_type(u.dtype, np.float32))
    _kr.jacobian_det(ul, *map(float, grid.spacing), out)
    return out


def height_thirds(mask: np.ndarray, grid) -> dict[str, np.ndarray]:
    """The inferior, middle and superior thirds of a mask's extent along world z (patient
    superior), ``"base"``, ``"middle"``, ``"apex"``: the regions the chain's and
    estimate-modulus's reports give per third.

    Parameters
    ----------
    mask : bool ndarray ``grid.shape``
    grid : VoxelGrid
        Its direction maps voxel indices to LPS mm (z: superior).

    Returns
    -------
    dict name → bool ndarray ``grid.shape``
        Each a subset of ``mask``; empty thirds are left out.
    """
    mask = np.asarray(mask, dtype=bool)
    idx = np.argwhere(mask)
    out: dict[str, np.ndarray] = {}
    if idx.size == 0:
        return out
    zs = grid.world_from_index(idx[:, ::-1].astype(float))[:, 2]
    lo, hi = zs.min(), zs.max()
    third = (hi - lo) / 3.0
    for name, sel in (("base", zs < lo + third),
                      ("middle", (zs >= lo + third) & (zs < hi - third)),
                      ("apex", zs >= hi - third)):
        if sel.any():
            r = np.zeros(mask.shape, dtype=bool)
            r[tuple(idx[sel].T)] = True
            out[name] = r
    return out
