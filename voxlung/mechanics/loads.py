"""Loads and supports on the voxel lattice (kernel units, lattice frame).

* Pleural pressure: on every exposed face of the mask (a face whose neighbour
  voxel is outside the mask or outside the box), the traction ``t = −p n``
  (``n`` the outward unit normal) acts on the face area ``A``; each of the 4
  face nodes receives ``−p n A / 4``. ``p > 0`` pushes on the surface
  (compresses), ``p < 0`` (a drop of pleural pressure) pulls it outwards and
  inflates the lung.
* Gravity: body force ``ρ g`` per voxel, ``ρ g V / 8`` to each of its nodes.
* Chest-wall support: normal springs on the exposed faces (an elastic
  foundation of stiffness ``k`` traction per displacement); voxel faces are
  axis-aligned, so each face adds ``k A / 4`` to the normal component of its
  4 nodes — a diagonal term of the operator.
"""

from __future__ import annotations

import numpy as np

__all__ = ["exposed_faces", "pressure_load", "gravity_load", "foundation_springs"]

# (array axis, component) for lattice directions x, y, z
_AXIS = {0: 2, 1: 1, 2: 0}


def exposed_faces(mask: np.ndarray, toward=None) -> dict[tuple[int, int], np.ndarray]:
    """Exposed voxel faces of ``mask`` (optionally only those facing the region ``toward``).

    Returns
    -------
    dict
        ``{(component, side): bool array (nz, ny, nx)}`` for component 0, 1, 2
        (lattice x, y, z) and side ±1: True where the voxel is in the mask and
        its neighbour in direction ``side · e_component`` is not.
    """
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    t = None if toward is None else np.pad(np.asarray(toward, dtype=bool), 1)
    out = {}
    core = (slice(1, -1),) * 3
    for comp in range(3):
        ax = _AXIS[comp]
        for side in (-1, 1):
            face = m & ~np.roll(m, -side, axis=ax)
            if t is not None:
                face &= np.roll(t, -side, axis=ax)
            out[(comp, side)] = face[core]
    return out


def _face_to_nodes(face: np.ndarray, comp: int, side: int, value) -> np.ndarray:
    """Spread ``value`` (per face) equally to the 4 nodes of each face: nodal (N+1) scalar."""
    nz, ny, nx = face.shape
    out = np.zeros((nz + 1, ny + 1, nx + 1))
    w = np.where(face, value, 0.0) / 4.0
    ax = _AXIS[comp]
    shift = 1 if side > 0 else 0
    others = [a for a in range(3) if a != ax]
    for o1 in (0, 1):
        for o2 in (0, 1):
            start = [0, 0, 0]
            start[ax] = shift
            start[others[0]] = o1
            start[others[1]] = o2
            sl = tuple(slice(s, s + n) for s, n in zip(start, (nz, ny, nx), strict=True))
            out[sl] += w
    return out


def _face_area(spacing, comp: int) -> float:
    h = np.asarray(spacing, dtype=np.float64)
    return float(np.prod([h[c] for c in range(3) if c != comp]))


def pressure_load(mask, spacing, pressure, *, faces=None, toward=None) -> np.ndarray:
    """Nodal forces of a uniform surface pressure on the exposed faces of ``mask``.

    Parameters
    ----------
    mask : bool (nz, ny, nx)
    spacing : (hx, hy, hz), kernel length
    pressure : float or ndarray (nz, ny, nx)
        Pressure ``p`` (kernel stress) on the faces of each voxel; traction ``−p n``.
    faces : bool (nz, ny, nx), optional
        Only faces of these voxels are loaded (e.g. the pleural surface without
        the hilum cut).
    toward : bool (nz, ny, nx), optional
        Only faces whose outside neighbour voxel is in this region (e.g. a cavity).

    Returns
    -------
    f : ndarray (nz+1, ny+1, nx+1, 3), kernel force
    """
    mask = np.asarray(mask, dtype=bool)
    f = np.zeros(tuple(n + 1 for n in mask.shape) + (3,))
    for (comp, side), face in exposed_faces(mask, toward).items():
        if faces is not None:
            face = face & faces
        f[..., comp] += _face_to_nodes(face, comp, side, -pressure * side
                                       * _face_area(spacing, comp))
    return f


def gravity_load(mask, spacing, body_force) -> np.ndarray:
    """Nodal forces of a body force density on the voxels of ``mask``.

    Parameters
    ----------
    body_force : array_like (3,) or (nz, ny, nx, 3)
        ``ρ g`` in kernel force per volume, lattice components.
    """
    mask = np.asarray(mask, dtype=bool)
    vol = float(np.prod(spacing))
    b = np.broadcast_to(np.asarray(body_force, dtype=np.float64), mask.shape + (3,))
    fe = np.where(mask[..., None], b, 0.0) * (vol / 8.0)
    nz, ny, nx = mask.shape
    f = np.zeros((nz + 1, ny + 1, nx + 1, 3))
    for a in range(8):
        dk, dj, di = a >> 2 & 1, a >> 1 & 1, a & 1
        f[dk:dk + nz, dj:dj + ny, di:di + nx] += fe
    return f


def foundation_springs(mask, spacing, stiffness, *, faces=None) -> np.ndarray:
    """Diagonal nodal stiffness of normal springs on the exposed faces of ``mask``.

    Parameters
    ----------
    stiffness : float or ndarray (nz, ny, nx)
        Foundation modulus ``k`` (kernel stress per length): traction ``−k (u·n) n``.

    Returns
    -------
    s : ndarray (nz+1, ny+1, nx+1, 3), kernel force per length
    """
    mask = np.asarray(mask, dtype=bool)
    s = np.zeros(tuple(n + 1 for n in mask.shape) + (3,))
    for (comp, side), face in exposed_faces(mask).items():
        if faces is not None:
            face = face & faces
        s[..., comp] += _face_to_nodes(face, comp, side, stiffness * _face_area(spacing, comp))
    return s
