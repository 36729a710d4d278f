"""The St Venant–Kirchhoff law on the lattice: its closed form, integration rule and operator.

Green–Lagrange strain ``E = ½(FᵀF − I)``, second Piola–Kirchhoff stress
``S = λ tr(E) I + 2μ E``; the internal force, its tangent and the energy on the voxel lattice
(:class:`SVKOperator`, numba kernels of :mod:`voxlung.kernels.svk` or their NumPy twins),
integrated by :func:`integration_rule` (selective-reduced by default: the shear energy at the
2×2×2 Gauss points, the volumetric energy at the voxel centre). :func:`svk_uniaxial` is the
homogeneous uniaxial closed form the tests check against.
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.errors import InputError
from voxlung.kernels import svk as _k
from voxlung.mechanics.element import GAUSS, lame, node_offsets, shape_gradients
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.threads import run_kernel

__all__ = ["svk_uniaxial", "integration_rule", "SVKOperator"]


def svk_uniaxial(stretch, E, nu):
    """Homogeneous uniaxial St Venant–Kirchhoff response, lateral faces traction-free.

    With ``F = diag(λ₁, λ₂, λ₂)`` and ``S₂₂ = 0``: ``E₂₂ = −ν E₁₁``, ``S₁₁ = E E₁₁`` with
    ``E₁₁ = (λ₁² − 1)/2``, so ``λ₂ = √(1 − 2ν E₁₁)`` and the nominal (first Piola–Kirchhoff)
    stress ``P₁₁ = λ₁ E E₁₁`` (units of ``E``). In compression ``P₁₁`` has its extreme
    ``−E/(3√3)`` at ``λ₁ = 1/√3``: a larger dead load has no equilibrium.

    Returns
    -------
    lateral_stretch, P11 : float
    """
    E11 = 0.5 * (stretch ** 2 - 1.0)
    return math.sqrt(1.0 - 2.0 * nu * E11), stretch * E * E11



def integration_rule(spacing, integration: str = "sri"):
    """Points and weights of the SVK element: ``(G, wmu, wlam)``.

    ``G`` (9, 8, 3): shape-function gradients at the 8 Gauss points (±1/√3) and the centre;
    ``wmu`` / ``wlam`` (9,): the volume weights of the shear and the volumetric energy at
    each point. ``"sri"``: shear on the Gauss points, volumetric on the centre;
    ``"full"``: both on the Gauss points.
    """
    if integration not in ("sri", "full"):
        raise InputError(f"integration must be 'sri' or 'full', got {integration!r}")
    h = np.asarray(spacing, dtype=np.float64).reshape(3)
    vol = float(np.prod(h))
    pts = [(2.0 * p - 1.0) * GAUSS for p in node_offsets()] + [np.zeros(3)]
    G = np.ascontiguousarray(np.stack([shape_gradients(np.asarray(x, float), h) for x in pts]))
    wmu = np.array([vol / 8.0] * 8 + [0.0])
    wlam = np.array([0.0] * 8 + [vol]) if integration == "sri" else wmu.copy()
    return G, wmu, wlam




class SVKOperator:
    """SVK internal force, tangent product and energy on a lattice (kernel units, lattice
    frame), with the constraints and springs of an :class:`ElasticityOperator`.

    Parameters
    ----------
    linear : ElasticityOperator
        The small-strain operator of the same problem (E, spacing, ν, free DOFs, springs).
    engine : {"numba", "numpy"}
        The kernels or their NumPy twins (tests compare them).
    """

    def __init__(self, linear: ElasticityOperator, *, engine: str = "numba"):
        if engine not in ("numba", "numpy"):
            raise InputError(f"engine must be 'numba' or 'numpy', got {engine!r}")
        self.linear = linear
        self.E = linear.E
        self.free = linear.free
        self.springs = linear.springs
        #: the chest-wall springs, diagonal and 3 × 3 blocks (``S u``, linear in u): the
        #: normal springs of ``support_mode="normal"`` are blocks, not ``springs``
        self.has_springs = linear.has_springs
        self.shape = linear.shape
        self.engine = engine
        lam1, mu1 = lame(1.0, linear.nu)
        self.lam1, self.mu1 = float(lam1), float(mu1)
        self.G, self.wmu, self.wlam = integration_rule(linear.spacing, linear.integration)

    def run_kernel(self, kernel, *args):
        """``kernel(*args)`` under the thread policy of this lattice's size
        (:func:`voxlung.threads.run_kernel`): an SVK kernel of :mod:`voxlung.kernels.svk`
        or one with the same arrays (the inverse's sensitivity)."""
        return run_kernel(kernel, self.shape[0] * self.shape[1] * self.shape[2] * 3, *args)

    #: the former private name of :meth:`run_kernel` (kept for callers that still use it)
    _run = run_kernel

    def _material(self):
        return (self.E, self.lam1, self.mu1, self.G, self.wmu, self.wlam)

    def _nodal(self, kernel, twin, fields, out):
        """A nodal field of the kernel ``kernel`` (or its NumPy ``twin``) at ``fields``,
        into ``out`` when given."""
        args = (*fields, *self._material())
        if self.engine == "numpy":
            f = twin(*args)
            if out is None:
                return f
            out[...] = f
            return out
        if out is None:
            out = np.empty(self.shape)
        self.run_kernel(kernel, *args, out)
        return out

    def force(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Unconstrained ``f_int(u) + S u`` on the nodes (kernel force)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        out = self._nodal(_k.svk_force, _k.svk_force_ref, (u,), out)
        if self.has_springs:
            out += self.linear.spring_force(u)
        return out

    def tangent(self, u: np.ndarray, du: np.ndarray, out: np.ndarray | None = None
                ) -> np.ndarray:
        """Unconstrained ``(K_T(u) + S) du`` (kernel force)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        du = np.ascontiguousarray(du, dtype=np.float64).reshape(self.shape)
        out = self._nodal(_k.svk_tangent, _k.svk_tangent_ref, (u, du), out)
        if self.has_springs:
            out += self.linear.spring_force(du)
        return out

    def energy(self, u: np.ndarray) -> float:
        """Strain energy (SVK) plus spring energy at ``u`` (kernel energy)."""
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        args = (u, *self._material())
        if self.engine == "numpy":
            w = _k.svk_energy_ref(*args)
        else:
            w = float(self.run_kernel(_k.svk_energy, *args))
        if self.has_springs:
            w += 0.5 * float(np.vdot(u, self.linear.spring_force(u)))
        return w
