"""Hyperelastic laws on the lattice: closed forms, the integration rule and the operators.

Two laws (:data:`LAWS`), total Lagrangian, ``F = I + H``:

* ``"svk"`` — St Venant–Kirchhoff: Green–Lagrange strain ``E = ½(FᵀF − I)``, second
  Piola–Kirchhoff stress ``S = λ tr(E) I + 2μ E`` (:class:`SVKOperator`, kernels
  :mod:`voxlung.kernels.svk`). It softens in compression (a uniaxial limit point at the
  stretch 1/√3).
* ``"neo-hookean"`` — compressible neo-Hookean with the Ciarlet–Geymonat volumetric term,
  ``W = ½ μ (I₁ − 3 − 2 ln J) + ¼ λ (J² − 1 − 2 ln J)`` (:class:`NeoHookeanOperator`,
  kernels :mod:`voxlung.kernels.neohookean`): polyconvex, ``W → ∞`` as ``J → 0``, so it is
  well posed in compression; at small strain it is linear elasticity with the same λ, μ.

Both split their energy into a shear part on the 2×2×2 Gauss points and a volumetric part at
the voxel centre (:func:`integration_rule`, selective-reduced by default), so both equal the
linear SRI element in the small-strain limit. :func:`hyperelastic_operator` builds either by
name. :func:`svk_uniaxial`, :func:`neo_hookean_uniaxial` and :func:`neo_hookean_confined` are
the homogeneous closed forms the tests check against.
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.errors import InputError
from voxlung.kernels import neohookean as _neo
from voxlung.kernels import svk as _k
from voxlung.mechanics.element import GAUSS, lame, node_offsets, shape_gradients
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.threads import run_kernel

__all__ = ["LAWS", "check_law", "svk_uniaxial", "neo_hookean_uniaxial", "neo_hookean_confined",
           "integration_rule", "HyperelasticOperator", "SVKOperator", "NeoHookeanOperator",
           "hyperelastic_operator"]

#: the hyperelastic laws by name (:func:`hyperelastic_operator`, ``law=`` of the solvers,
#: the scene key ``material.law``)
LAWS = ("svk", "neo-hookean")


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



def _check_closed_form(stretch, E, nu):
    if not (math.isfinite(stretch) and stretch > 0.0):
        raise InputError(f"stretch must be a finite number > 0, got {stretch!r}")
    if not (math.isfinite(E) and E > 0.0):
        raise InputError(f"E must be a finite modulus > 0, got {E!r}")
    if not (0.0 <= nu < 0.5):
        raise InputError(f"Poisson's ratio nu must lie in [0, 0.5) for the neo-Hookean law "
                         f"(NeoHookeanOperator says why), got {nu!r}")


def neo_hookean_uniaxial(stretch, E, nu):
    """Homogeneous uniaxial neo-Hookean response, lateral faces traction-free.

    ``W = ½ μ (I₁ − 3 − 2 ln J) + ¼ λ (J² − 1 − 2 ln J)``, ``P = μ (F − F⁻ᵀ) +
    ½ λ (J² − 1) F⁻ᵀ``. With ``F = diag(λ₁, λ₂, λ₂)``, ``J = λ₁ λ₂²``, the lateral condition
    ``P₂₂ = 0`` reads ``μ (y − 1) + ½ λ (λ₁² y² − 1) = 0`` for ``y = λ₂²``: a quadratic, whose
    positive root is taken in the cancellation-free form
    ``y = 2c / (μ + √(μ² + 2 λ λ₁² c))``, ``c = μ + λ/2`` (exact; no iteration needed). Then
    ``P₁₁ = μ (λ₁ − 1/λ₁) + ½ λ (J² − 1)/λ₁`` (units of ``E``); it is monotone in ``λ₁``
    (no limit point, unlike :func:`svk_uniaxial`).

    Parameters
    ----------
    stretch : float
        ``λ₁ > 0``.
    E, nu : float
        Young's modulus (> 0, any stress unit) and Poisson's ratio in [0, 0.5).

    Returns
    -------
    lateral_stretch, P11 : float
    """
    _check_closed_form(stretch, E, nu)
    lam, mu = (float(v) for v in lame(E, nu))
    c = mu + 0.5 * lam
    y = 2.0 * c / (mu + math.sqrt(mu * mu + 2.0 * lam * stretch ** 2 * c))
    J = stretch * y
    return math.sqrt(y), mu * (stretch - 1.0 / stretch) + 0.5 * lam * (J * J - 1.0) / stretch


def neo_hookean_confined(stretch, E, nu):
    """Homogeneous confined (oedometric) neo-Hookean compression or extension,
    ``F = diag(λ₁, 1, 1)``, ``J = λ₁``.

    ``P₁₁ = μ (λ₁ − 1/λ₁) + ½ λ (λ₁² − 1)/λ₁`` and the lateral stress (confining the sides)
    ``P₂₂ = P₃₃ = ½ λ (λ₁² − 1)`` (units of ``E``). Arguments as
    :func:`neo_hookean_uniaxial`.

    Returns
    -------
    P11, P22 : float
    """
    _check_closed_form(stretch, E, nu)
    lam, mu = (float(v) for v in lame(E, nu))
    a = float(stretch)
    return mu * (a - 1.0 / a) + 0.5 * lam * (a * a - 1.0) / a, 0.5 * lam * (a * a - 1.0)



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




class HyperelasticOperator:
    """Internal force, tangent product, energy and inverse sensitivities of one hyperelastic
    law on a lattice (kernel units, lattice frame), with the constraints and springs of an
    :class:`ElasticityOperator`: the base of :class:`SVKOperator` and
    :class:`NeoHookeanOperator` (each names its kernels; build one by name with
    :func:`hyperelastic_operator`).

    Parameters
    ----------
    linear : ElasticityOperator
        The small-strain operator of the same problem (E, spacing, ν, free DOFs, springs).
    engine : {"numba", "numpy"}
        The kernels or their NumPy twins (tests compare them).
    """

    #: the law's name (an entry of :data:`LAWS`)
    law = ""
    #: (force, tangent, energy, sensitivity) kernels and their NumPy twins, in that order
    _kernels: tuple = ()
    #: the Poisson's ratios the law accepts: ``[_nu_min, 0.5)`` (open at −1)
    _nu_min, _nu_range, _nu_why = -1.0, "(-1, 0.5)", ""

    def __init__(self, linear: ElasticityOperator, *, engine: str = "numba"):
        if engine not in ("numba", "numpy"):
            raise InputError(f"engine must be 'numba' or 'numpy', got {engine!r}")
        nu = float(linear.nu)
        lo_ok = nu > -1.0 if self._nu_min == -1.0 else nu >= self._nu_min
        if not (lo_ok and nu < 0.5):
            raise InputError(f"Poisson's ratio nu must lie in {self._nu_range} for the "
                             f"{self.law} law, got {linear.nu!r}{self._nu_why}")
        Ev = np.asarray(linear.E)
        if not np.all(np.isfinite(Ev)) or np.any(Ev < 0.0):
            raise InputError(f"E must be finite and > 0 on the active voxels (0 = inactive) "
                             f"for the {self.law} law; {int(np.sum(~(Ev >= 0.0)))} voxels "
                             "are negative or not finite")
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
        (:func:`voxlung.threads.run_kernel`): a kernel of this law or one with the same
        arrays."""
        return run_kernel(kernel, self.shape[0] * self.shape[1] * self.shape[2] * 3, *args)

    #: the former private name of :meth:`run_kernel` (kept for callers that still use it)
    _run = run_kernel

    def _material(self, E=None):
        return (self.E if E is None else E, self.lam1, self.mu1, self.G, self.wmu, self.wlam)

    def _nodal(self, which, fields, out, E=None):
        """A nodal field of kernel ``which`` (0 force, 1 tangent; or its NumPy twin) at
        ``fields``, into ``out`` when given."""
        kernel, twin = self._kernels[which], self._kernels[4 + which]
        args = (*fields, *self._material(E))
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

    def _field(self, u):
        return np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)

    def force(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Unconstrained ``f_int(u) + S u`` on the nodes (kernel force)."""
        u = self._field(u)
        out = self._nodal(0, (u,), out)
        if self.has_springs:
            out += self.linear.spring_force(u)
        return out

    def tangent(self, u: np.ndarray, du: np.ndarray, out: np.ndarray | None = None
                ) -> np.ndarray:
        """Unconstrained ``(K_T(u) + S) du`` (kernel force)."""
        u, du = self._field(u), self._field(du)
        out = self._nodal(1, (u, du), out)
        if self.has_springs:
            out += self.linear.spring_force(du)
        return out

    def energy(self, u: np.ndarray) -> float:
        """Strain energy of the law plus spring energy at ``u`` (kernel energy)."""
        u = self._field(u)
        args = (u, *self._material())
        if self.engine == "numpy":
            w = self._kernels[6](*args)
        else:
            w = float(self.run_kernel(self._kernels[2], *args))
        if self.has_springs:
            w += 0.5 * float(np.vdot(u, self.linear.spring_force(u)))
        return w

    def force_at_modulus(self, u: np.ndarray, E_field: np.ndarray,
                         out: np.ndarray | None = None) -> np.ndarray:
        """``f_int(u; E_field)``: the law's internal force with the voxel moduli
        ``E_field`` ``(nz, ny, nx)`` (kernel stress; 0 = no contribution) instead of
        the operator's ``E``, without springs (kernel force, ``shape``).

        The internal force is linear in E (λ, μ ∝ E), so with ``E_field = E δθ`` this is
        the derivative of the residual in ``θ = log E`` along ``δθ``."""
        E_field = np.ascontiguousarray(E_field, dtype=np.float64).reshape(self.E.shape)
        return self._nodal(0, (self._field(u),), out, E=E_field)

    def sensitivity(self, lam: np.ndarray, u: np.ndarray,
                    out: np.ndarray | None = None) -> np.ndarray:
        """``out[e] = λ_eᵀ f_e(u)``: each active voxel's internal force at unit modulus
        contracted with the adjoint field ``lam`` (kernel force × the units of ``lam``;
        ``E.shape``, 0 on inactive voxels), i.e. ``∂(λᵀ f_int(u; E))/∂E_e``."""
        args = (self._field(lam), self._field(u), *self._material())
        if self.engine == "numpy":
            g = self._kernels[7](*args)
            if out is None:
                return g
            out[...] = g
            return out
        if out is None:
            out = np.empty(self.E.shape)
        self.run_kernel(self._kernels[3], *args, out)
        return out


class SVKOperator(HyperelasticOperator):
    """SVK internal force, tangent product and energy on a lattice (kernel units, lattice
    frame), with the constraints and springs of an :class:`ElasticityOperator`.

    Parameters
    ----------
    linear : ElasticityOperator
        The small-strain operator of the same problem (E, spacing, ν, free DOFs, springs).
    engine : {"numba", "numpy"}
        The kernels or their NumPy twins (tests compare them).
    """

    law = "svk"
    _kernels = (_k.svk_force, _k.svk_tangent, _k.svk_energy, _k.svk_sensitivity,
                _k.svk_force_ref, _k.svk_tangent_ref, _k.svk_energy_ref,
                _k.svk_sensitivity_ref)


class NeoHookeanOperator(HyperelasticOperator):
    """Compressible neo-Hookean internal force, tangent product and energy on a lattice
    (kernel units, lattice frame), with the constraints and springs of an
    :class:`ElasticityOperator`; the same interface as :class:`SVKOperator`.

    ``W = ½ μ (I₁ − 3 − 2 ln J) + ¼ λ (J² − 1 − 2 ln J)`` (:mod:`voxlung.kernels.neohookean`).
    Where ``J ≤ 0`` at an integration point (an inverted voxel) the force, tangent and energy
    are NaN, which Newton's line search refuses (the step is cut back);
    :meth:`min_jacobian` says how close a state is. Poisson's ratio must lie in [0, 0.5): a
    negative ν makes λ < 0 and the law lose polyconvexity.

    Parameters
    ----------
    linear : ElasticityOperator
        The small-strain operator of the same problem (E, spacing, ν, free DOFs, springs).
    engine : {"numba", "numpy"}
        The kernels or their NumPy twins (tests compare them).
    """

    law = "neo-hookean"
    _nu_min, _nu_range = 0.0, "[0, 0.5)"
    _nu_why = (": with ν < 0 the Lamé λ is negative and the volumetric term "
               "¼ λ (J² − 1 − 2 ln J) concave, so the law is not polyconvex (no lateral "
               "equilibrium exists in uniaxial tension at large stretch)")
    _kernels = (_neo.neo_force, _neo.neo_tangent, _neo.neo_energy, _neo.neo_sensitivity,
                _neo.neo_force_ref, _neo.neo_tangent_ref, _neo.neo_energy_ref,
                _neo.neo_sensitivity_ref)

    def min_jacobian(self, u: np.ndarray) -> float:
        """The smallest ``J = det F`` over the integration points of the active voxels at
        ``u`` (``≤ 0``: an inverted voxel, where the law is undefined)."""
        args = (self._field(u), self.E, self.G, self.wmu, self.wlam)
        if self.engine == "numpy":
            return float(_neo.neo_min_jacobian_ref(*args))
        return float(self.run_kernel(_neo.neo_min_jacobian, *args))


_OPERATORS = {"svk": SVKOperator, "neo-hookean": NeoHookeanOperator}


def check_law(law) -> str:
    """``law`` if it names one of :data:`LAWS`; :class:`~voxlung.errors.InputError` naming
    the choices otherwise."""
    if not isinstance(law, str) or law not in _OPERATORS:
        raise InputError(f"law must be one of {LAWS} (the hyperelastic material law), "
                         f"got {law!r}")
    return law


def hyperelastic_operator(linear: ElasticityOperator, law: str = "svk", *,
                          engine: str = "numba") -> HyperelasticOperator:
    """The operator of the hyperelastic ``law`` (one of :data:`LAWS`) on the problem of the
    small-strain operator ``linear``: :class:`SVKOperator` or :class:`NeoHookeanOperator`.

    Raises
    ------
    InputError
        An unknown law (the message names the choices), a bad engine, ν outside (−1, 0.5)
        or a negative / non-finite E.
    """
    return _OPERATORS[check_law(law)](linear, engine=engine)
