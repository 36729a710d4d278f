"""Follower pressure: the problem's pressures acting on the deforming faces, ``−p n da``.

The nodal forces of each loaded voxel face (a bilinear quad of the current configuration),
their load stiffness (the tangent) and the volume the faces enclose (the lung volume when
they are the pleura). The force and tangent run in the serial numba kernels of
:mod:`voxlung.kernels.follower` (``engine="numba"``, default) or their NumPy twins; the faces
are a surface, O(N^⅔).
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.errors import InputError
from voxlung.kernels import follower as _k
from voxlung.mechanics.problem import DiscreteSystem

__all__ = ["FollowerPressure"]


class FollowerPressure:
    """The problem's pressures as follower loads: traction ``−p n da`` on the *current*
    faces (kernel units, lattice frame).

    Each loaded voxel face is a bilinear quad with corners ``x_a = X_a + u_a``; with ξ₁, ξ₂
    along its two tangent axes (ordered so that ``e_t1 × e_t2 = e_n``) the nodal forces are
    ``f_a = −p s ∫ N_a (x,₁ × x,₂) dξ`` (2×2 Gauss, exact), ``s`` = ±1 the face's side;
    at ``u = 0`` they equal the dead load of :mod:`voxlung.mechanics.loads`. The load
    stiffness ``∂f/∂u`` is symmetric for a uniform pressure on a closed surface (the
    pleura, or a box closed by symmetry rollers), which CG needs.

    Parameters
    ----------
    system : DiscreteSystem
        The problem's system (its pressures, crop and units).
    engine : {"numba", "numpy"}
        :meth:`force` and :meth:`tangent` by the kernels of :mod:`voxlung.kernels.follower`
        (default) or their NumPy twins (the tests compare them).
    """

    def __init__(self, system: DiscreteSystem, engine: str = "numba"):
        if engine not in ("numba", "numpy"):
            raise InputError(f"engine must be 'numba' or 'numpy', got {engine!r}")
        self.engine = engine
        problem, units = system.problem, system.units
        vs = tuple(slice(a, b) for a, b in zip(system.offset, system.stop, strict=True))
        h = np.asarray(system.operator.spacing, dtype=np.float64)
        self.node_shape = system.operator.node_shape
        nodes, pres, sides = [], [], []
        for q in problem.pressures():
            pk = units.stress(q.value[vs] if np.ndim(q.value) else q.value)
            for (comp, side), face in q.on.select(system.mask, vs).items():
                idx = np.argwhere(face)  # (k, j, i)
                if not idx.size:
                    continue
                t1, t2 = (comp + 1) % 3, (comp + 2) % 3  # lattice components
                corners = []
                for a2 in (0, 1):
                    for a1 in (0, 1):
                        off = np.zeros(3, dtype=np.int64)  # in (x, y, z) components
                        off[comp] = 1 if side > 0 else 0
                        off[t1], off[t2] = a1, a2
                        kji = idx + off[[2, 1, 0]]
                        corners.append(np.ravel_multi_index(kji.T, self.node_shape))
                nodes.append(np.stack(corners, axis=1))  # (nf, 4): (0,0) (1,0) (0,1) (1,1)
                p = pk[face] if np.ndim(pk) else np.full(idx.shape[0], float(pk))
                pres.append(p)
                sides.append(np.full(idx.shape[0], float(side)))
        self.nodes = np.concatenate(nodes) if nodes else np.zeros((0, 4), np.int64)
        self.p_side = (np.concatenate(pres) * np.concatenate(sides)) if nodes else np.zeros(0)
        k, j, i = np.unravel_index(np.arange(int(np.prod(self.node_shape))), self.node_shape)
        self.X = np.stack([i * h[0], j * h[1], k * h[2]], axis=-1)  # lattice coordinates
        g = 1.0 / math.sqrt(3.0)
        s1 = np.array([-1.0, 1.0, -1.0, 1.0])
        s2 = np.array([-1.0, -1.0, 1.0, 1.0])
        # corner order (t1 fastest; t1 = n + 1, t2 = n + 2 cyclic): x,₁ × x,₂ = +e_n at u = 0
        self._N, self._d1, self._d2 = [], [], []
        for x2 in (-g, g):
            for x1 in (-g, g):
                self._N.append(0.25 * (1 + s1 * x1) * (1 + s2 * x2))
                self._d1.append(0.25 * s1 * (1 + s2 * x2))
                self._d2.append(0.25 * (1 + s1 * x1) * s2)
        self._Ng, self._d1g, self._d2g = (np.ascontiguousarray(np.stack(a)) for a in
                                          (self._N, self._d1, self._d2))  # (4 points, 4)
        self.nodes = np.ascontiguousarray(self.nodes, dtype=np.int64)
        self.p_side = np.ascontiguousarray(self.p_side, dtype=np.float64)

    @property
    def empty(self) -> bool:
        return self.nodes.shape[0] == 0

    def _corners(self, u):
        x = self.X + u.reshape(-1, 3)
        return x[self.nodes]  # (nf, 4, 3)

    def _flat(self, v):
        return np.ascontiguousarray(v, dtype=np.float64).reshape(-1, 3)

    def force(self, u) -> np.ndarray:
        """Nodal forces of the pressures on the deformed faces (unit load factor),
        ``node_shape + (3,)``, kernel force."""
        out = np.empty((self.X.shape[0], 3))
        kern = _k.follower_force if self.engine == "numba" else _k.follower_force_ref
        kern(self.nodes, self.p_side, self.X, self._flat(u), self._Ng, self._d1g,
             self._d2g, out)
        return out.reshape(self.node_shape + (3,))

    def volume(self, u) -> float:
        """Volume enclosed by the loaded faces deformed by ``u``, ``⅓ ∮ x·n da`` (kernel
        length³; exact for the bilinear faces with 2×2 Gauss): the lung volume when the faces
        are the whole pleura (a closed surface). ``volume(u) − volume(0)`` is ΔV."""
        xc = self._corners(u)
        side = np.sign(self.p_side)
        if np.any(side == 0):
            raise InputError("volume() needs a nonzero pressure on every face (its side)")
        v = 0.0
        for N, d1, d2 in zip(self._N, self._d1, self._d2, strict=True):
            a = np.cross(np.einsum("a,fac->fc", d1, xc), np.einsum("a,fac->fc", d2, xc))
            x = np.einsum("a,fac->fc", N, xc)
            v += float(np.sum(side * np.einsum("fc,fc->f", x, a)))
        return v / 3.0

    def tangent(self, u, du) -> np.ndarray:
        """``(∂f/∂u) du`` at ``u`` (unit load factor), ``node_shape + (3,)``."""
        out = np.empty((self.X.shape[0], 3))
        kern = _k.follower_tangent if self.engine == "numba" else _k.follower_tangent_ref
        kern(self.nodes, self.p_side, self.X, self._flat(u), self._flat(du), self._Ng,
             self._d1g, self._d2g, out)
        return out.reshape(self.node_shape + (3,))
