"""Loads and supports on the voxel lattice: declarations (public units) and nodal forces.

Declarations (used by :class:`~voxlung.mechanics.problem.MechanicsProblem`):

* :class:`FaceSet` — which boundary faces of the mask: all exposed faces (optionally of some
  voxels only), one side of the mask's bounding box (``"+z"``, ``"x-"`` …), the boundary
  shared with a region (a label, a cavity), or faces listed explicitly.
* :class:`Pressure` — a pressure (Pa) on a face set: the traction ``t = −p n`` (``n`` the
  outward unit normal) acts on each face of area ``A``; each of its 4 nodes receives
  ``−p n A / 4``. ``p > 0`` pushes on the surface (compresses), ``p < 0`` pulls it outwards
  (a drop of pleural pressure inflates the lung).

Nodal forces (kernel units, lattice frame; see :mod:`voxlung.mechanics.units`):

* :func:`pressure_load`, :func:`faces_load` — surface pressure;
* :func:`gravity_load` — a body force density ``b`` (``ρ g``): ``b V / 8`` to each node of a
  voxel;
* :func:`foundation_springs` — chest-wall support as springs on exposed faces along the
  voxel face's axis (an elastic foundation of stiffness ``k``, traction per displacement):
  each face adds ``k A / 4`` to the axis component of its 4 nodes — a diagonal term of the
  operator (``support_mode="axis"``). On a staircase surface that is not normal to a lattice
  axis this also resists sliding along the surface.
* :func:`normal_springs` — the same support along the smooth surface normal
  (``support_mode="normal"``): one 3 × 3 block ``k A n nᵀ`` per surface node, ``n`` the unit
  outward normal from a Gaussian-smoothed signed distance of the mask, ``A`` the node's share
  of the surface area. The lung slides freely along the chest wall.

Directions ``x, y, z`` of sides and components are the grid's lattice axes (i, j, k) — the
LPS axes when the grid direction is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voxlung.errors import InputError
from voxlung.lattice import (
    COMPONENT_AXIS,
    FACE_SIDES,
    as_mask,
    face_to_nodes,
    parse_side,
    scatter_corners,
)

__all__ = ["FaceSet", "Pressure", "exposed_faces", "pressure_load", "faces_load",
           "gravity_load", "foundation_springs", "normal_springs", "surface_normals"]

Faces = dict  # {(component, sign): bool (nz, ny, nx)}


def exposed_faces(mask: np.ndarray, toward=None) -> Faces:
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
    for comp, side in FACE_SIDES:
        ax = COMPONENT_AXIS[comp]
        face = m & ~np.roll(m, -side, axis=ax)
        if t is not None:
            face &= np.roll(t, -side, axis=ax)
        out[(comp, side)] = face[core]
    return out


def _face_area(spacing, comp: int) -> float:
    h = np.asarray(spacing, dtype=np.float64)
    return float(np.prod([h[c] for c in range(3) if c != comp]))


# --------------------------------------------------------------------------- declarations
def _bool_voxels(a, name: str) -> np.ndarray:
    out = np.array(as_mask(a, name), dtype=bool)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class FaceSet:
    """A set of boundary faces of the mask (a declaration; resolved when discretised).

    Build it with one of the constructors: :meth:`exposed`, :meth:`side`,
    :meth:`bordering`, :meth:`explicit`.
    """

    kind: str
    side_name: str | None = None
    region: np.ndarray | None = None
    faces: np.ndarray | None = None

    @classmethod
    def exposed(cls, voxels=None) -> FaceSet:
        """Every exposed face of the mask (a face whose neighbour voxel is outside the mask),
        or only those of ``voxels`` (bool, grid shape) — e.g. the pleura without the hilum."""
        return cls("exposed", region=None if voxels is None else _bool_voxels(voxels, "voxels"))

    @classmethod
    def side(cls, name: str) -> FaceSet:
        """The exposed faces on one side of the mask's bounding box: ``"+z"`` (or ``"z+"``)
        is the faces with outward normal +z lying in the box's top plane."""
        parse_side(name)  # InputError for a name that is no side
        return cls("side", side_name=str(name))

    @classmethod
    def bordering(cls, region) -> FaceSet:
        """The boundary the mask shares with ``region`` (bool, grid shape): exposed faces
        whose outside neighbour voxel is in the region (a neighbouring label, a cavity)."""
        return cls("bordering", region=_bool_voxels(region, "region"))

    @classmethod
    def explicit(cls, faces) -> FaceSet:
        """Faces listed explicitly: bool ``grid.shape + (6,)``, the last axis in the order
        ``-x, +x, -y, +y, -z, +z`` (:data:`voxlung.lattice.FACE_SIDES`). Every listed face
        must be an exposed face of a mask voxel."""
        f = np.asarray(faces)
        if f.dtype != bool or f.ndim != 4 or f.shape[-1] != 6:
            raise InputError(f"explicit faces must be a bool array of shape grid.shape + (6,) "
                             f"(-x, +x, -y, +y, -z, +z), got {f.dtype} {f.shape}")
        f = np.array(f, dtype=bool)
        f.setflags(write=False)
        return cls("explicit", faces=f)

    def check(self, grid_shape) -> None:
        """Raise :class:`InputError` if arrays do not match the grid."""
        for name, a, shape in (("region", self.region, tuple(grid_shape)),
                               ("faces", self.faces, tuple(grid_shape) + (6,))):
            if a is not None and a.shape != shape:
                raise InputError(f"FaceSet.{self.kind}: {name} has shape {a.shape}, "
                                 f"expected {shape} (z, y, x) for this grid")

    def select(self, mask: np.ndarray, vs: tuple[slice, ...]) -> Faces:
        """The faces on the cropped lattice: ``mask`` is the cropped mask, ``vs`` the crop of
        the grid (slices z, y, x)."""
        if self.kind == "exposed":
            faces = exposed_faces(mask)
            if self.region is not None:
                r = self.region[vs]
                faces = {k: v & r for k, v in faces.items()}
            return faces
        if self.kind == "bordering":
            return exposed_faces(mask, self.region[vs])
        if self.kind == "side":
            comp, sign = parse_side(self.side_name)
            ax = COMPONENT_AXIS[comp]
            faces = {k: np.zeros(mask.shape, dtype=bool) for k in FACE_SIDES}
            idx = np.nonzero(mask.any(axis=tuple(a for a in range(3) if a != ax)))[0]
            plane = idx.max() if sign > 0 else idx.min()
            f = exposed_faces(mask)[(comp, sign)]
            sl = [slice(None)] * 3
            sl[ax] = plane
            faces[(comp, sign)][tuple(sl)] = f[tuple(sl)]
            return faces
        if self.kind == "explicit":
            ex = exposed_faces(mask)
            out = {}
            for n, key in enumerate(FACE_SIDES):
                want = self.faces[vs + (n,)]
                bad = want & ~ex[key]
                if bad.any():
                    raise InputError(
                        f"FaceSet.explicit lists {int(bad.sum())} faces on side "
                        f"{'-+'[key[1] > 0]}{'xyz'[key[0]]} that are not exposed faces of the "
                        "mask (interior faces, or faces of voxels outside the mask); list only "
                        "boundary faces")
                out[key] = want
            outside = self.faces.copy()
            outside[vs] = False
            if outside.any():
                raise InputError("FaceSet.explicit lists faces of voxels outside the mask")
            return out
        raise AssertionError(self.kind)  # pragma: no cover

    def describe(self) -> str:
        if self.kind == "side":
            return f"side {self.side_name}"
        if self.kind == "exposed":
            return "exposed faces" + ("" if self.region is None else " of selected voxels")
        if self.kind == "bordering":
            return "boundary shared with a region"
        return "explicit faces"


@dataclass(frozen=True, eq=False)
class Pressure:
    """A surface pressure on a face set (declaration, public units).

    Parameters
    ----------
    value : float or ndarray ``grid.shape``
        Pressure ``p``, Pa (per voxel: the value of the voxel owning the face); the traction
        is ``−p n``: ``p > 0`` pushes on the surface.
    on : FaceSet or str
        The loaded faces; a string names a side of the mask's bounding box (``"+z"``) or
        ``"exposed"`` (every exposed face).
    """

    value: float | np.ndarray
    on: FaceSet | str = "exposed"

    def __post_init__(self):
        v = np.asarray(self.value, dtype=np.float64)
        if not np.all(np.isfinite(v)):
            raise InputError(f"pressure must be finite (Pa); it has "
                             f"{int((~np.isfinite(v)).sum())} NaN/inf values")
        if v.ndim:
            v = v.copy()
            v.setflags(write=False)
            object.__setattr__(self, "value", v)
        else:
            object.__setattr__(self, "value", float(v))
        on = self.on
        if isinstance(on, str):
            on = FaceSet.exposed() if on == "exposed" else FaceSet.side(on)
        if not isinstance(on, FaceSet):
            raise InputError(f"Pressure(on=...) takes a FaceSet or a side name such as '+z', "
                             f"got {type(on).__name__}")
        object.__setattr__(self, "on", on)

    def check(self, grid_shape) -> None:
        self.on.check(grid_shape)
        if np.ndim(self.value) and np.shape(self.value) != tuple(grid_shape):
            raise InputError(f"pressure value has shape {np.shape(self.value)}; expected a "
                             f"number or the grid shape {tuple(grid_shape)}")


# --------------------------------------------------------------------------- nodal forces
def faces_load(faces: Faces, spacing, pressure) -> np.ndarray:
    """Nodal forces of a pressure on the given faces.

    Parameters
    ----------
    faces : dict ``{(component, sign): bool (nz, ny, nx)}``
    spacing : (hx, hy, hz), kernel length
    pressure : float or ndarray (nz, ny, nx)
        Pressure ``p`` (kernel stress) on the faces of each voxel; traction ``−p n``.

    Returns
    -------
    f : ndarray (nz+1, ny+1, nx+1, 3), kernel force
    """
    shape = next(iter(faces.values())).shape
    f = np.zeros(tuple(n + 1 for n in shape) + (3,))
    for (comp, side), face in faces.items():
        if face.any():
            f[..., comp] += face_to_nodes(face, comp, side,
                                          -pressure * side * _face_area(spacing, comp))
    return f


def pressure_load(mask, spacing, pressure, *, faces=None, toward=None) -> np.ndarray:
    """Nodal forces of a pressure on the exposed faces of ``mask``.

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
    ex = exposed_faces(np.asarray(mask, dtype=bool), toward)
    if faces is not None:
        ex = {k: v & faces for k, v in ex.items()}
    return faces_load(ex, spacing, pressure)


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
    return scatter_corners(np.where(mask[..., None], b, 0.0) * (vol / 8.0))


def foundation_springs(mask, spacing, stiffness, *, faces=None) -> np.ndarray:
    """Diagonal nodal stiffness of normal springs on the exposed faces of ``mask``.

    Parameters
    ----------
    stiffness : float or ndarray (nz, ny, nx)
        Foundation modulus ``k`` (kernel stress per length): traction ``−k (u·n) n``.
    faces : bool (nz, ny, nx), optional
        Only faces of these voxels get springs.

    Returns
    -------
    s : ndarray (nz+1, ny+1, nx+1, 3), kernel force per length
    """
    mask = np.asarray(mask, dtype=bool)
    s = np.zeros(tuple(n + 1 for n in mask.shape) + (3,))
    for (comp, side), face in exposed_faces(mask).items():
        if faces is not None:
            face = face & faces
        s[..., comp] += face_to_nodes(face, comp, side, stiffness * _face_area(spacing, comp))
    return s


def surface_normals(mask, spacing, *, smoothing: float = 1.5) -> np.ndarray:
    """Unit outward normals at the nodes of ``mask`` from its smoothed signed distance.

    The signed distance ``φ`` (mm or any length unit of ``spacing``; < 0 inside) of the
    voxel centres is smoothed by a Gaussian of ``smoothing`` voxels per axis and
    differentiated at each node from its 8 surrounding voxel centres (the trilinear
    gradient of the dual cell); ``n = ∇φ / |∇φ|``. The mask is continued beyond its array by
    replication: a mask cut by the array's border (a grid that ends inside the body)
    continues there; pad it with False to close it.

    Parameters
    ----------
    mask : bool (nz, ny, nx)
    spacing : (hx, hy, hz)
    smoothing : float
        Gaussian σ in voxels (> 0). A larger σ brings the normals of a smooth surface
        closer to the exact ones (the staircase of the voxel faces is averaged out) but
        rounds edges and corners over about 2σ. Default 1.5.

    Returns
    -------
    n : ndarray (nz+1, ny+1, nx+1, 3)
        Lattice components (x, y, z); zero where ``|∇φ|`` vanishes (far from the surface, or
        a thin structure whose two sides cancel).
    """
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    h = np.asarray(spacing, dtype=np.float64).reshape(3)
    sig = float(smoothing)
    if not (np.isfinite(sig) and sig > 0):
        raise InputError(f"support smoothing must be a number of voxels > 0, got {smoothing!r}")
    P = max(2, int(np.ceil(4 * sig)) + 1)
    mp = np.pad(m, P, mode="edge")
    samp = (h[2], h[1], h[0])
    phi = (ndimage.distance_transform_edt(~mp, sampling=samp)
           - ndimage.distance_transform_edt(mp, sampling=samp))
    phi = ndimage.gaussian_filter(phi, sigma=sig, mode="nearest")
    nz, ny, nx = m.shape
    f = phi[P - 1:P + nz + 1, P - 1:P + ny + 1, P - 1:P + nx + 1]  # (nz+2, ny+2, nx+2)

    def mean4(a, axes):  # mean over the two voxel layers on each side along two axes
        for ax in axes:
            a = 0.5 * (np.take(a, range(a.shape[ax] - 1), axis=ax)
                       + np.take(a, range(1, a.shape[ax]), axis=ax))
        return a

    gx = mean4(np.diff(f, axis=2) / h[0], (0, 1))
    gy = mean4(np.diff(f, axis=1) / h[1], (0, 2))
    gz = mean4(np.diff(f, axis=0) / h[2], (1, 2))
    g = np.stack([gx, gy, gz], axis=-1)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    return np.divide(g, norm, out=np.zeros_like(g), where=norm > 1e-6)


def normal_springs(mask, spacing, stiffness, *, faces=None, smoothing: float = 1.5,
                   normals=None):
    """Springs along the surface normal on the exposed faces of ``mask``: 3 × 3 nodal blocks.

    Each surface node gets ``K_n = k A n nᵀ`` with ``n`` from :func:`surface_normals` and
    ``A = Σ_faces (a_f / 4) |n · e_f|`` its share of the surface area: a voxel face of area
    ``a_f`` and axis ``e_f`` touching the node, projected on the normal, so that the areas of
    the staircase faces of a plane sum to the plane's area (``Σ_c |n_c| · |n_c| = 1``). The
    traction is ``−k (u·n) n``: the springs resist motion into or away from the wall, never
    along it. Where ``n`` is undefined (``|∇φ| ≈ 0``) the node falls back to the axis
    springs of :func:`foundation_springs`.

    Parameters
    ----------
    mask : bool (nz, ny, nx)
    spacing : (hx, hy, hz)
        Kernel length units.
    stiffness : float or ndarray (nz, ny, nx)
        Foundation modulus ``k`` (kernel stress per length), per voxel.
    faces : bool (nz, ny, nx), optional
        Only exposed faces of these voxels get springs.
    smoothing : float
        Gaussian σ of the signed distance, voxels.
    normals : ndarray (nz+1, ny+1, nx+1, 3), optional
        Nodal unit normals (lattice components) to use instead of :func:`surface_normals`.

    Returns
    -------
    nodes : ndarray int64 (m,)
        Flat indices into the node lattice ``(nz+1, ny+1, nx+1)``, increasing.
    blocks : ndarray (m, 3, 3)
        Symmetric, rank one (``k A n nᵀ``) or diagonal (fallback), kernel force per length.
    """
    mask = np.asarray(mask, dtype=bool)
    n = surface_normals(mask, spacing, smoothing=smoothing) if normals is None else \
        np.asarray(normals, dtype=np.float64)
    kA = np.zeros(n.shape)  # per node and axis: Σ k a_f / 4 of the faces of that axis
    for (comp, side), face in exposed_faces(mask).items():
        if faces is not None:
            face = face & faces
        kA[..., comp] += face_to_nodes(face, comp, side, stiffness * _face_area(spacing, comp))
    A = (kA * np.abs(n)).sum(-1)
    nodes = np.flatnonzero(kA.reshape(-1, 3).sum(1) > 0)
    nn = n.reshape(-1, 3)[nodes]
    a = A.reshape(-1)[nodes]
    blocks = a[:, None, None] * (nn[:, :, None] * nn[:, None, :])  # exactly symmetric
    bad = np.linalg.norm(nn, axis=1) < 0.5
    if bad.any():  # no normal: the axis springs of these nodes
        idx = np.arange(3)
        blocks[bad] = 0.0
        blocks[np.flatnonzero(bad)[:, None], idx, idx] = kA.reshape(-1, 3)[nodes[bad]]
    keep = np.abs(blocks).reshape(-1, 9).max(1) > 0
    return nodes[keep].astype(np.int64), np.ascontiguousarray(blocks[keep])
