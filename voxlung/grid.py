"""The voxel lattice and its place in patient space.

Conventions (DESIGN §2), enforced here and only here:

* Arrays are numpy, C-order, indexed ``[z, y, x]`` (``[k, j, i]``), as
  ``SimpleITK.GetArrayFromImage`` returns them.
* A *lattice index* is written in ITK order ``(i, j, k)`` = (x-index, y-index,
  z-index), as the last axis of an array, possibly fractional.
* Physical space is patient **LPS in millimetres**: x → Left, y → Posterior,
  z → Superior.
* Vector fields (displacements) are stored with their components ``(x, y, z)``
  in mm as the **last** axis: ``u.shape == grid.shape + (3,)``.
* ``spacing`` and ``origin`` are in ITK order ``(x, y, z)``; ``direction`` is
  the 3 × 3 matrix whose *columns* are the world directions of the lattice axes
  i, j, k (ITK's row-major 9-tuple reshaped to 3 × 3).

``world = origin + direction @ (spacing * index)``.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import GridMismatchError, InputError, UnknownNameError

__all__ = ["VoxelGrid", "LabelMap", "LatticeReorder", "sample_field"]


def _as_vec3(value, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be 3 numbers (x, y, z), got {value!r}") from None
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise InputError(f"{name} must have 3 entries (x, y, z), got {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Geometry of a 3D image lattice in patient LPS coordinates.

    Parameters
    ----------
    shape : tuple of int
        Array shape ``(nz, ny, nx)``.
    spacing : array_like, shape (3,)
        Voxel size ``(sx, sy, sz)`` in mm, ITK order. May be anisotropic.
    origin : array_like, shape (3,), optional
        World position (mm, LPS) of the centre of voxel ``[0, 0, 0]``.
    direction : array_like, shape (3, 3), optional
        Orthonormal matrix whose columns are the world directions of the
        lattice axes i, j, k. Identity by default.

    Examples
    --------
    >>> g = VoxelGrid((4, 5, 6), spacing=(1.0, 1.0, 2.5))
    >>> g.world_from_index([1, 0, 2]).tolist()
    [1.0, 0.0, 5.0]
    """

    shape: tuple[int, int, int]
    spacing: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        try:
            shape = tuple(int(n) for n in self.shape)
            whole = all(not isinstance(n, bool) and float(n) == int(n) for n in self.shape)
        except (TypeError, ValueError):
            shape, whole = (), False
        if len(shape) != 3 or min(shape, default=0) < 1 or not whole:
            raise InputError(f"shape must be 3 positive integers (nz, ny, nx), got "
                             f"{tuple(self.shape) if np.iterable(self.shape) else self.shape}")
        spacing = _as_vec3(self.spacing, "spacing")
        if np.any(spacing <= 0):
            raise InputError(f"spacing must be positive (mm), got {spacing.tolist()}")
        origin = _as_vec3(self.origin, "origin")
        try:
            direction = np.asarray(self.direction, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"direction must be a 3 x 3 matrix of numbers, got "
                             f"{self.direction!r}") from None
        if direction.size == 9:
            direction = direction.reshape(3, 3)
        if direction.shape != (3, 3):
            raise InputError(f"direction must be 3 x 3, got shape {direction.shape}")
        if not (np.all(np.isfinite(direction))
                and np.allclose(direction.T @ direction, np.eye(3), atol=1e-6)):
            raise InputError("direction must be an orthonormal matrix "
                             "(columns = lattice axes in LPS)")
        for name, value in (("shape", shape), ("spacing", spacing), ("origin", origin),
                            ("direction", direction)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ basics
    @property
    def ndim(self) -> int:
        return 3

    @property
    def size(self) -> int:
        """Number of voxels."""
        return int(np.prod(self.shape))

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel in mm³."""
        return float(np.prod(self.spacing))

    @property
    def spacing_zyx(self) -> np.ndarray:
        """Spacing in array-axis order ``(sz, sy, sx)`` (mm)."""
        return self.spacing[::-1].copy()

    @property
    def extent(self) -> np.ndarray:
        """Physical size ``(x, y, z)`` of the lattice box, voxel faces to faces, in mm."""
        return self.spacing * np.array(self.shape[::-1], dtype=np.float64)

    def __eq__(self, other: object) -> bool:
        """Same lattice within :meth:`same_as`'s default tolerances (shape exactly)."""
        if not isinstance(other, VoxelGrid):
            return NotImplemented
        return self.same_as(other)

    def __hash__(self) -> int:
        # Equality tolerates tiny differences of spacing, origin and direction, so the hash may
        # only use what equality compares exactly: the shape. (Rounding the floats would put two
        # equal grids on either side of a rounding boundary into different hash buckets.)
        return hash(self.shape)

    def same_as(self, other: VoxelGrid, *, rtol: float = 1e-6, atol_mm: float = 1e-4) -> bool:
        """True if both grids describe the same lattice (shape, spacing, origin, direction)."""
        return (
            self.shape == other.shape
            and np.allclose(self.spacing, other.spacing, rtol=rtol)
            and np.allclose(self.origin, other.origin, atol=atol_mm)
            and np.allclose(self.direction, other.direction, atol=1e-6)
        )

    def check_same(self, other: VoxelGrid, what: str = "image") -> None:
        """Raise :class:`~voxlung.errors.GridMismatchError` (a ``ValueError``) naming the
        difference if ``other`` is another lattice."""
        if self.shape != other.shape:
            raise GridMismatchError(f"{what}: shape {other.shape} differs from the reference "
                                    f"{self.shape}; resample first")
        if not np.allclose(self.spacing, other.spacing, rtol=1e-6):
            raise GridMismatchError(f"{what}: spacing {other.spacing.tolist()} mm differs from "
                                    f"the reference {self.spacing.tolist()} mm; resample first")
        if not np.allclose(self.origin, other.origin, atol=1e-4):
            raise GridMismatchError(f"{what}: origin {other.origin.tolist()} mm differs from "
                                    f"the reference {self.origin.tolist()} mm; resample first")
        if not np.allclose(self.direction, other.direction, atol=1e-6):
            raise GridMismatchError(f"{what}: direction differs from the reference; resample "
                                    "first")

    def check_array(self, array: np.ndarray, name: str = "array", *, vector: bool = False) -> None:
        """Raise :class:`~voxlung.errors.InputError` (a ``ValueError``) if ``array`` does not
        live on this grid."""
        expect = self.shape + ((3,) if vector else ())
        if np.shape(array) != expect:
            raise InputError(f"{name} has shape {np.shape(array)}, expected {expect} for this grid"
                             + (" (vector components x, y, z as the last axis)" if vector else ""))

    # ------------------------------------------------------------ coordinates
    def world_from_index(self, index) -> np.ndarray:
        """Map lattice indices ``(..., 3)`` in (i, j, k) order to LPS mm ``(..., 3)``."""
        index = np.asarray(index, dtype=np.float64)
        return self.origin + (index * self.spacing) @ self.direction.T

    def index_from_world(self, point) -> np.ndarray:
        """Map LPS points ``(..., 3)`` in mm to continuous lattice indices (i, j, k)."""
        point = np.asarray(point, dtype=np.float64)
        return ((point - self.origin) @ self.direction) / self.spacing

    def vector_to_world(self, v) -> np.ndarray:
        """Rotate vectors ``(..., 3)`` given along the lattice axes (i, j, k) into LPS."""
        return np.asarray(v, dtype=np.float64) @ self.direction.T

    def vector_to_lattice(self, v) -> np.ndarray:
        """Rotate LPS vectors ``(..., 3)`` into components along the lattice axes (i, j, k)."""
        return np.asarray(v, dtype=np.float64) @ self.direction

    def voxel_centres(self) -> np.ndarray:
        """World coordinates of all voxel centres, shape ``(nz, ny, nx, 3)``, mm."""
        k, j, i = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in self.shape), indexing="ij")
        return self.world_from_index(np.stack([i, j, k], axis=-1))

    def axis_coordinates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lattice-frame coordinates (mm from voxel 0's centre) along x, y, z as 1D arrays."""
        return tuple(np.arange(n) * s for n, s in zip(self.shape[::-1], self.spacing, strict=True))

    def bounding_box_mm(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box (min corner, max corner) of the voxel centres where ``mask``."""
        self.check_array(mask, "mask")
        idx = np.argwhere(mask)
        if idx.size == 0:
            raise InputError("mask is empty: no bounding box")
        lo, hi = idx.min(0)[::-1], idx.max(0)[::-1]
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                            for c in (lo[2], hi[2])], dtype=np.float64)
        w = self.world_from_index(corners)
        return w.min(0), w.max(0)

    # ------------------------------------------------------------- derived
    def node_grid(self) -> VoxelGrid:
        """Grid of voxel *corners* (the mechanics nodes): shape + 1, origin shifted half a voxel."""
        return VoxelGrid(tuple(n + 1 for n in self.shape), self.spacing,
                         self.world_from_index([-0.5, -0.5, -0.5]), self.direction)

    def crop(self, lo_zyx, hi_zyx) -> VoxelGrid:
        """Sub-grid of voxels ``[lo:hi]`` per array axis (z, y, x), same world positions."""
        lo = np.asarray(lo_zyx, dtype=int)
        hi = np.asarray(hi_zyx, dtype=int)
        if np.any(lo < 0) or np.any(hi > np.array(self.shape)) or np.any(hi <= lo):
            raise InputError(f"crop [{lo.tolist()}, {hi.tolist()}) outside shape {self.shape}")
        return VoxelGrid(tuple((hi - lo).tolist()), self.spacing,
                         self.world_from_index(lo[::-1].astype(float)), self.direction)

    def downsample(self, factor: int | tuple[int, int, int]) -> VoxelGrid:
        """Grid of ``factor``-times coarser voxels covering the same box (block averaging)."""
        try:
            f = np.broadcast_to(np.asarray(factor, dtype=int), (3,))[::-1]  # zyx -> xyz order
        except (TypeError, ValueError):
            f = np.zeros(3, int)
        if np.any(f < 1):
            raise InputError(f"downsample factor must be 1 or 3 integers >= 1, got {factor!r}")
        shape = tuple(int(-(-n // ff)) for n, ff in zip(self.shape, f[::-1], strict=True))
        spacing = self.spacing * f
        origin = self.world_from_index((f - 1) / 2.0)
        return VoxelGrid(shape, spacing, origin, self.direction)

    def with_spacing_origin(self, spacing=None, origin=None) -> VoxelGrid:
        return VoxelGrid(self.shape, self.spacing if spacing is None else spacing,
                         self.origin if origin is None else origin, self.direction)

    def as_dict(self) -> dict:
        """Plain-data description (for HDF5 attributes, JSON and reports)."""
        return {"shape_zyx": list(self.shape), "spacing_xyz_mm": self.spacing.tolist(),
                "origin_xyz_mm": self.origin.tolist(),
                "direction": self.direction.reshape(-1).tolist(), "frame": "LPS"}

    @classmethod
    def from_dict(cls, d: Mapping) -> VoxelGrid:
        return cls(tuple(d["shape_zyx"]), d["spacing_xyz_mm"], d["origin_xyz_mm"],
                   np.asarray(d["direction"]).reshape(3, 3))

    # ------------------------------------------------------------ axis order
    @property
    def axis_aligned(self) -> bool:
        """True if the direction is a signed permutation: every lattice axis runs along one
        world axis (LPS x, y or z), forwards or backwards."""
        return bool(np.allclose(np.abs(self.direction).max(axis=0), 1.0, atol=1e-6))

    def canonical(self) -> LatticeReorder:
        """The same voxels reordered so that the direction is as close to the identity as an
        exact permutation and flips of the array axes can bring it (no resampling).

        Array axis 0 of the canonical lattice runs as near world +z (superior) as the lattice
        allows, axis 1 near +y (posterior), axis 2 near +x (left). For an axis-aligned grid
        (:attr:`axis_aligned`) the canonical direction is the identity exactly; for an
        oblique grid the rotation that remains is the smallest one a reordering leaves.

        Returns
        -------
        LatticeReorder
            The canonical grid (``.grid``) and the reordering, with
            :meth:`~LatticeReorder.apply` and :meth:`~LatticeReorder.undo` for arrays on this
            grid.

        Examples
        --------
        >>> g = VoxelGrid((4, 5, 6), 2.0, direction=[[0, 0, 1], [0, -1, 0], [1, 0, 0]])
        >>> c = g.canonical()
        >>> c.grid.shape, c.grid.direction.tolist() == np.eye(3).tolist()
        ((6, 5, 4), True)
        """
        D = self.direction
        # lattice axis (ITK order) that becomes canonical lattice axis c: the assignment of
        # world axes to lattice axes with the largest total alignment (3! candidates)
        perm = max(itertools.permutations(range(3)),
                   key=lambda p: sum(abs(D[c, p[c]]) for c in range(3)))
        axes = tuple(2 - perm[2 - a] for a in range(3))
        flips = tuple(bool(D[2 - a, perm[2 - a]] < 0) for a in range(3))
        return self.reorder(axes, flips)

    def reorder(self, axes, flips=(False, False, False)) -> LatticeReorder:
        """This grid's voxels stored in another order: array axis ``a`` of the new lattice is
        array axis ``axes[a]`` of this one, run backwards where ``flips[a]``; the direction,
        spacing and origin follow, so every voxel keeps its world position.

        Parameters
        ----------
        axes : tuple of 3 int
            A permutation of ``(0, 1, 2)`` (array axes ``z, y, x`` of this grid).
        flips : tuple of 3 bool

        Returns
        -------
        LatticeReorder
            ``source`` this grid, ``grid`` the reordered one.
        """
        axes = tuple(int(a) for a in axes)
        flips = tuple(bool(f) for f in flips)
        if sorted(axes) != [0, 1, 2] or len(flips) != 3:
            raise InputError(f"axes must be a permutation of (0, 1, 2) and flips 3 booleans, "
                             f"got {axes}, {flips}")
        if axes == (0, 1, 2) and not any(flips):
            return LatticeReorder(self, self, axes, flips)
        src = [2 - axes[2 - c] for c in range(3)]  # source lattice axis of new lattice axis c
        signs = np.array([-1.0 if flips[2 - c] else 1.0 for c in range(3)])
        n_xyz = np.array(self.shape[::-1])
        first = np.zeros(3)  # source lattice index (i, j, k) of the new voxel 0
        for c in range(3):
            if signs[c] < 0:
                first[src[c]] = n_xyz[src[c]] - 1
        grid = VoxelGrid(tuple(self.shape[a] for a in axes), self.spacing[src],
                         self.world_from_index(first), self.direction[:, src] * signs)
        return LatticeReorder(self, grid, axes, flips)

    # ------------------------------------------------------------ SimpleITK
    @classmethod
    def from_sitk(cls, image) -> VoxelGrid:
        """Geometry of a 3D ``SimpleITK.Image``."""
        if image.GetDimension() != 3:
            raise ValueError(f"expected a 3D image, got {image.GetDimension()}D; "
                             "voxlung works on volumes")
        size = image.GetSize()
        return cls(tuple(size[::-1]), image.GetSpacing(), image.GetOrigin(),
                   np.asarray(image.GetDirection()).reshape(3, 3))

    def apply_to_sitk(self, image) -> None:
        """Copy this grid's spacing, origin and direction onto ``image`` (in place)."""
        if tuple(image.GetSize()[::-1]) != self.shape:
            raise ValueError(f"image size {image.GetSize()} does not match grid {self.shape[::-1]}")
        image.SetSpacing(tuple(self.spacing.tolist()))
        image.SetOrigin(tuple(self.origin.tolist()))
        image.SetDirection(tuple(self.direction.reshape(-1).tolist()))

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:g}" for s in self.spacing)
        org = ", ".join(f"{o:g}" for o in self.origin)
        ident = np.allclose(self.direction, np.eye(3))
        return (f"VoxelGrid(shape(z,y,x)={self.shape}, spacing(x,y,z)=({sp}) mm, "
                f"origin=({org}) mm LPS{'' if ident else ', oblique direction'})")


@dataclass(frozen=True, eq=False)
class LatticeReorder:
    """An exact reordering of a grid's voxels (permuted and flipped array axes), made by
    :meth:`VoxelGrid.canonical` or :meth:`VoxelGrid.reorder`.

    The reordering changes no voxel value and no world position: ``apply`` and ``undo`` move
    arrays between the two lattices. Vector fields keep their components, which are world
    (LPS) ``(x, y, z)`` on every grid.

    Attributes
    ----------
    source : VoxelGrid
        The grid as stored (e.g. as the file was written).
    grid : VoxelGrid
        The reordered grid (for :meth:`VoxelGrid.canonical`: direction the identity when
        ``source`` is axis aligned).
    axes : tuple of 3 int
        Array axis of ``source`` that becomes array axis ``a`` of ``grid``.
    flips : tuple of 3 bool
        Whether canonical array axis ``a`` runs backwards through ``source``.
    """

    source: VoxelGrid
    grid: VoxelGrid
    axes: tuple[int, int, int]
    flips: tuple[bool, bool, bool]

    @property
    def identity(self) -> bool:
        """True if nothing is reordered (apply and undo return their argument)."""
        return self.axes == (0, 1, 2) and not any(self.flips)

    def apply(self, array: np.ndarray) -> np.ndarray:
        """An array on ``source`` (its first three axes ``[z, y, x]``: a scalar, label, vector
        or any per-voxel array) reordered onto ``grid`` (C-contiguous; ``array`` itself
        when :attr:`identity`).

        Also works on per-node arrays of ``source.node_grid()`` (they map onto
        ``grid.node_grid()``)."""
        array = np.asarray(array)
        if self.identity:
            return array
        rest = tuple(range(3, array.ndim))
        out = np.transpose(array, self.axes + rest)
        index = tuple(slice(None, None, -1) if f else slice(None) for f in self.flips)
        return np.ascontiguousarray(out[index])

    def undo(self, array: np.ndarray) -> np.ndarray:
        """An array on ``grid`` put back onto ``source`` (the inverse of :meth:`apply`)."""
        array = np.asarray(array)
        if self.identity:
            return array
        index = tuple(slice(None, None, -1) if f else slice(None) for f in self.flips)
        back = tuple(int(np.argsort(self.axes)[a]) for a in range(3))
        rest = tuple(range(3, array.ndim))
        return np.ascontiguousarray(np.transpose(array[index], back + rest))

    def index_to_canonical(self, index_zyx) -> np.ndarray:
        """Integer array indices ``(..., 3)`` in ``[z, y, x]`` order on ``source`` → the same
        voxels' indices on ``grid``."""
        idx = np.asarray(index_zyx)
        out = idx[..., list(self.axes)].copy()
        n = np.array(self.grid.shape)
        for a in range(3):
            if self.flips[a]:
                out[..., a] = n[a] - 1 - out[..., a]
        return out


@dataclass
class LabelMap:
    """An integer label volume on a grid, with names for its values.

    Parameters
    ----------
    array : ndarray of int, shape ``grid.shape``
        Label value per voxel; 0 is background.
    grid : VoxelGrid
    names : dict of str → int
        e.g. ``{"lung_left": 1, "lung_right": 2, "apex": 3}``.
    """

    array: np.ndarray
    grid: VoxelGrid
    names: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.grid.check_array(self.array, "label array")
        if not np.issubdtype(np.asarray(self.array).dtype, np.integer):
            raise InputError(f"labels must be integers, got dtype {self.array.dtype}")

    def mask(self, *names: str) -> np.ndarray:
        """Boolean mask of the union of the named labels."""
        out = np.zeros(self.grid.shape, dtype=bool)
        for n in names:
            if n not in self.names:
                raise UnknownNameError(f"no label named {n!r}; known labels: "
                                       f"{sorted(self.names)}")
            out |= self.array == self.names[n]
        return out

    def volume_ml(self, *names: str) -> float:
        """Volume of the named labels in millilitres (cm³)."""
        return float(self.mask(*names).sum() * self.grid.voxel_volume / 1000.0)

def sample_field(u: np.ndarray, grid: VoxelGrid, points) -> np.ndarray:
    """Trilinear samples of field ``u`` at LPS points ``(N, 3)`` mm (clamped at the border)."""
    from scipy import ndimage

    grid.check_array(u, "displacement", vector=True)
    idx = grid.index_from_world(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    coords = idx[:, ::-1].T  # (k, j, i)
    return np.stack([ndimage.map_coordinates(np.asarray(u[..., c], dtype=np.float64), coords,
                                             order=1, mode="nearest") for c in range(3)], axis=-1)
