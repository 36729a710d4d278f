"""Dirichlet conditions (node sets, anchors) and the check that no part of the mask floats.

Declarations (used by :class:`~voxlung.mechanics.problem.MechanicsProblem`):

* :class:`NodeSet` — nodes of the lattice: a node plane, one side of the mask's bounding box,
  the corners of some voxels (anchors), the nodes on the mask's boundary, or an explicit
  nodal mask;
* :class:`Dirichlet` — prescribed displacement components (mm) on a node set: a clamp
  (all components), a roller (the normal component of a plane, e.g. a symmetry plane), or
  any subset of ``x, y, z`` with values.

Components and values are along the grid's lattice axes (i, j, k) — the LPS x, y, z axes
when the grid direction is the identity.

A face-connected component of the mask (6-connectivity: voxels that share only
an edge or a corner form a hinge, not a rigid joint) needs constraints that
remove all six rigid-body motions. Its constrained DOFs (Dirichlet or spring)
are tested by the rank of the 6 × 6 Gram matrix of the rigid-body modes
restricted to them; a component whose rank is below 6 makes the system
singular, and :func:`check_supported` names it before any solve starts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError, SingularSystemError
from voxlung.grid import VoxelGrid
from voxlung.lattice import (
    COMPONENT_AXIS,
    as_mask,
    parse_side,
    scatter_corners,
    voxel_corner_nodes,
)

__all__ = ["NodeSet", "Dirichlet", "anchor_nodes", "check_supported", "mask_components"]


def anchor_nodes(anchor_mask: np.ndarray) -> np.ndarray:
    """Nodal mask ``(nz+1, ny+1, nx+1)`` of all corners of the voxels in ``anchor_mask``."""
    return voxel_corner_nodes(anchor_mask)


def _readonly_bool(a, name):
    out = np.array(as_mask(a, name), dtype=bool)
    out.setflags(write=False)
    return out


def _axis_index(axis) -> int:
    if isinstance(axis, str) and axis.lower() in ("x", "y", "z"):
        return "xyz".index(axis.lower())
    if axis in (0, 1, 2):
        return int(axis)
    raise InputError(f"axis must be 'x', 'y' or 'z' (lattice axes), got {axis!r}")


@dataclass(frozen=True, eq=False)
class NodeSet:
    """A set of lattice nodes (a declaration; resolved when discretised).

    Build it with one of the constructors: :meth:`plane`, :meth:`side`, :meth:`voxels`,
    :meth:`boundary`, :meth:`explicit`. Only nodes of mask voxels take part.
    """

    kind: str
    axis: int | None = None
    index: int | None = None
    side_name: str | None = None
    region: np.ndarray | None = None

    @classmethod
    def plane(cls, axis, index: int) -> NodeSet:
        """The node plane ``index`` (0 … n, negative from the end) normal to lattice ``axis``
        (``"x"``, ``"y"``, ``"z"``) of the input grid's node lattice (shape + 1)."""
        if int(index) != index:
            raise InputError(f"node plane index must be an integer, got {index!r}")
        return cls("plane", axis=_axis_index(axis), index=int(index))

    @classmethod
    def side(cls, name: str) -> NodeSet:
        """The node plane on one side of the mask's bounding box (``"-z"`` = its bottom)."""
        parse_side(name)  # InputError for a name that is no side
        return cls("side", side_name=str(name))

    @classmethod
    def voxels(cls, region) -> NodeSet:
        """The 8 corners of every mask voxel in ``region`` (bool, grid shape): anchors."""
        return cls("voxels", region=_readonly_bool(region, "region"))

    @classmethod
    def boundary(cls) -> NodeSet:
        """The nodes on the mask's exposed faces."""
        return cls("boundary")

    @classmethod
    def explicit(cls, nodes) -> NodeSet:
        """An explicit nodal mask, bool ``(nz+1, ny+1, nx+1)`` of the input grid."""
        return cls("explicit", region=_readonly_bool(nodes, "nodes"))

    def check(self, grid_shape) -> None:
        node_shape = tuple(n + 1 for n in grid_shape)
        want = {"voxels": tuple(grid_shape), "explicit": node_shape}.get(self.kind)
        if want is not None and self.region.shape != want:
            raise InputError(f"NodeSet.{self.kind} has shape {self.region.shape}, expected "
                             f"{want} (z, y, x) for this grid")
        if self.kind == "plane":
            n = node_shape[COMPONENT_AXIS[self.axis]]
            if not -n <= self.index < n:
                raise InputError(f"NodeSet.plane({'xyz'[self.axis]!r}, {self.index}) is outside "
                                 f"the node lattice (0 … {n - 1})")

    def select(self, grid_shape, mask: np.ndarray, lo, hi) -> np.ndarray:
        """Nodal bool mask on the cropped node lattice (crop ``[lo, hi)`` of the voxels,
        ``mask`` the cropped mask)."""
        cshape = tuple(int(b - a) + 1 for a, b in zip(lo, hi, strict=True))
        out = np.zeros(cshape, dtype=bool)
        if self.kind == "plane":
            ax = COMPONENT_AXIS[self.axis]
            idx = self.index % (grid_shape[ax] + 1) - int(lo[ax])
            if 0 <= idx < cshape[ax]:
                sl = [slice(None)] * 3
                sl[ax] = idx
                out[tuple(sl)] = True
        elif self.kind == "side":
            comp, sign = parse_side(self.side_name)
            ax = COMPONENT_AXIS[comp]
            occ = np.nonzero(mask.any(axis=tuple(a for a in range(3) if a != ax)))[0]
            sl = [slice(None)] * 3
            sl[ax] = occ.max() + 1 if sign > 0 else occ.min()
            out[tuple(sl)] = True
        elif self.kind == "voxels":
            vs = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
            out = voxel_corner_nodes(self.region[vs] & mask)
        elif self.kind == "boundary":
            from voxlung.mechanics.loads import foundation_springs

            out = foundation_springs(mask, (1.0, 1.0, 1.0), 1.0).sum(-1) > 0
        elif self.kind == "explicit":
            ns = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi, strict=True))
            out = self.region[ns].copy()
        return out & voxel_corner_nodes(mask)

    def describe(self) -> str:
        if self.kind == "plane":
            return f"node plane {'xyz'[self.axis]} = {self.index}"
        if self.kind == "side":
            return f"side {self.side_name}"
        return {"voxels": "corners of voxels", "boundary": "boundary nodes",
                "explicit": "explicit nodes"}[self.kind]


def _components(components) -> tuple[int, ...]:
    if isinstance(components, str):
        s = components.lower()
        if not s or any(c not in "xyz" for c in s) or len(set(s)) != len(s):
            raise InputError(f"components must be a subset of 'xyz', got {components!r}")
        return tuple(sorted("xyz".index(c) for c in s))
    comps = tuple(sorted(_axis_index(c) for c in components))
    if not comps or len(set(comps)) != len(comps):
        raise InputError(f"components must be a non-empty subset of x, y, z, got {components!r}")
    return comps


@dataclass(frozen=True, eq=False)
class Dirichlet:
    """Prescribed displacement components on a node set (a declaration, public units).

    Parameters
    ----------
    nodes : NodeSet or str
        The constrained nodes; a string names a side of the mask's bounding box (``"-z"``).
    components : str or sequence
        Constrained lattice components, e.g. ``"xyz"`` (clamp), ``"z"`` (a roller on a z
        plane), ``"xy"``.
    value : float, array_like or callable
        Prescribed displacement, mm, along the lattice axes: a number (every constrained
        component), one number per constrained component, a nodal array
        ``(nz+1, ny+1, nx+1, 3)`` of the input grid, or a callable
        ``value(points) -> u`` taking LPS node positions ``(..., 3)`` in mm and returning
        ``(..., 3)`` mm.
    """

    nodes: NodeSet | str
    components: str | tuple = "xyz"
    value: float | np.ndarray | Callable = 0.0

    def __post_init__(self):
        nodes = self.nodes
        if isinstance(nodes, str):
            nodes = NodeSet.side(nodes)
        if not isinstance(nodes, NodeSet):
            raise InputError(f"Dirichlet nodes must be a NodeSet or a side name such as '-z', "
                             f"got {type(nodes).__name__}")
        object.__setattr__(self, "nodes", nodes)
        comps = _components(self.components)
        object.__setattr__(self, "components", comps)
        v = self.value
        if not callable(v):
            v = np.asarray(v, dtype=np.float64)
            if v.ndim == 1 and v.shape != (len(comps),) or v.ndim not in (0, 1, 4):
                raise InputError(f"Dirichlet value must be a number, one number per component "
                                 f"({len(comps)}), a nodal array (nz+1, ny+1, nx+1, 3) or a "
                                 f"callable; got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise InputError("Dirichlet values must be finite (mm)")
            v = v.copy()
            v.setflags(write=False)
            object.__setattr__(self, "value", v)

    @classmethod
    def clamp(cls, nodes) -> Dirichlet:
        """All three components held at zero."""
        return cls(nodes, "xyz", 0.0)

    @classmethod
    def roller(cls, plane) -> Dirichlet:
        """The normal component held at zero on a node plane (a symmetry plane or a
        frictionless support): ``plane`` is a side name (``"-x"``) or ``NodeSet.plane``."""
        ns = NodeSet.side(plane) if isinstance(plane, str) else plane
        if ns.kind == "side":
            comp = parse_side(ns.side_name)[0]
        elif ns.kind == "plane":
            comp = ns.axis
        else:
            raise InputError("Dirichlet.roller needs a plane: a side name or NodeSet.plane")
        return cls(ns, "xyz"[comp], 0.0)

    def check(self, grid_shape) -> None:
        self.nodes.check(grid_shape)
        if not callable(self.value) and self.value.ndim == 4:
            want = tuple(n + 1 for n in grid_shape) + (3,)
            if self.value.shape != want:
                raise InputError(f"Dirichlet value array has shape {self.value.shape}, "
                                 f"expected {want}")

    def resolve(self, grid: VoxelGrid, mask: np.ndarray, lo, hi):
        """``(fixed, values)`` on the cropped node lattice: bool and mm, ``(..., 3)``."""
        nodes = self.nodes.select(grid.shape, mask, lo, hi)
        if not nodes.any():
            raise InputError(f"Dirichlet on {self.nodes.describe()} selects no node of the "
                             "mask: check the plane index or side")
        fixed = np.zeros(nodes.shape + (3,), dtype=bool)
        for c in self.components:
            fixed[..., c] = nodes
        v = self.value
        if callable(v):
            cg = grid.crop(lo, hi).node_grid()
            k, j, i = np.nonzero(nodes)
            pts = cg.world_from_index(np.stack([i, j, k], axis=-1).astype(float))
            vals = np.asarray(v(pts), dtype=np.float64)
            if vals.shape != pts.shape or not np.all(np.isfinite(vals)):
                raise InputError("a Dirichlet value callable must return finite (..., 3) mm")
            values = np.zeros(fixed.shape)
            values[k, j, i] = vals
        elif v.ndim == 4:
            ns = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi, strict=True))
            values = np.array(v[ns])
        elif v.ndim == 1:
            values = np.zeros(fixed.shape)
            for c, val in zip(self.components, v, strict=True):
                values[..., c] = val
        else:
            values = np.full(fixed.shape, float(v))
        return fixed, np.where(fixed, values, 0.0)

    def describe(self) -> str:
        return f"{''.join('xyz'[c] for c in self.components)} on {self.nodes.describe()}"


def mask_components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Face-connected components of ``mask``: (labels, count)."""
    return ndimage.label(np.asarray(mask, dtype=bool))


def _block_gram(spring_blocks, node_label, cen, size, h, n):
    """``Σ_nodes R_nᵀ B̂_n R_n`` per component: the rigid modes a block spring holds (``B̂``
    the block divided by its trace, so each node weighs like one constrained DOF)."""
    nodes, blocks = spring_blocks
    kk, jj, ii = np.unravel_index(np.asarray(nodes), node_label.shape)
    lab = node_label[kk, jj, ii]
    ok = lab > 0
    kk, jj, ii, lab, B = kk[ok], jj[ok], ii[ok], lab[ok], np.asarray(blocks)[ok]
    tr = np.trace(B, axis1=1, axis2=2)
    B = B / np.where(tr > 0, tr, 1.0)[:, None, None]
    x = np.stack([ii * h[0], jj * h[1], kk * h[2]], axis=1) - cen[lab]
    x /= size[lab][:, None]
    R = np.zeros((lab.size, 3, 6))  # component c of rigid mode q at the node
    R[:, 0, 0] = R[:, 1, 1] = R[:, 2, 2] = 1.0
    R[:, 1, 3], R[:, 2, 3] = -x[:, 2], x[:, 1]
    R[:, 0, 4], R[:, 2, 4] = x[:, 2], -x[:, 0]
    R[:, 0, 5], R[:, 1, 5] = -x[:, 1], x[:, 0]
    Gn = np.einsum("nci,ncd,ndj->nij", R, B, R)
    G = np.zeros((n + 1, 6, 6))
    np.add.at(G, lab, Gn)
    return G


def check_supported(mask, fixed, springs, spacing, *, grid: VoxelGrid | None = None,
                    offset_zyx=(0, 0, 0), spring_blocks=None) -> int:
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
    spring_blocks : tuple (nodes, blocks), optional
        Nodal 3 × 3 spring blocks (flat node indices, ``(m, 3, 3)``): a normal spring
        ``k A n nᵀ`` holds only the motion along ``n``, so a body of revolution on normal
        springs alone is held against spinning about its axis only by the small errors of
        its normals (an ill-conditioned system): anchor it.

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
    node_label = scatter_corners(labels, op=np.maximum)
    constrained = np.asarray(fixed, dtype=bool).copy()
    if springs is not None:
        constrained |= np.asarray(springs) > 0
    h = np.asarray(spacing, dtype=np.float64)
    G, counts, cen, size = _rigid_gram(labels, n, node_label, constrained, h)
    if spring_blocks is not None and len(spring_blocks[0]):
        G += _block_gram(spring_blocks, node_label, cen, size, h, n)
    bad = []
    for comp in range(1, n + 1):
        w = np.linalg.eigvalsh(G[comp])
        scale = max(float(counts[comp]) ** (2.0 / 3.0), 1.0)
        free_modes = int(np.sum(w < 1e-8 * scale))
        if free_modes:
            bad.append((comp, free_modes))
    if bad:
        raise _singular(bad, labels, counts, n, grid, offset_zyx)
    return n


def _rigid_gram(labels, n, node_label, constrained, h):
    """Per component, the 6 × 6 Gram matrix ``Σ R_iᵀ R_i`` of the rigid-body modes over its
    constrained DOFs (translations and rotations about its centroid, lengths scaled by its
    size): ``(G (n+1, 6, 6), voxel counts, centroids, sizes)``, index 0 unused."""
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
    return G, counts, cen, size


def _singular(bad, labels, counts, n, grid, offset_zyx) -> SingularSystemError:
    """The error naming the unsupported components ``bad`` ((label, free modes), the first
    five): their voxels' index range, or bounding box in mm with a ``grid``."""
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
    return SingularSystemError(
        "the system is singular: " + "; ".join(lines) + more
        + ". Anchor each component (e.g. an apex or hilum label), add chest-wall support "
        "(support_stiffness), or remove the component from the mask.")
