"""Quasi-static Biot poroelasticity with Darcy flow on the voxel lattice (DESIGN §3).

Equations (small strain, quasi-static; ``u`` displacement, ``p`` pore (air) pressure above
the airway reference, σ' the drained elastic stress of the skeleton)::

    ∇·(σ'(u) − α p I) + f = 0                                  (equilibrium)
    ∂/∂t (p / M + α ∇·u) − ∇·((k / μ_f) ∇p) = 0                (fluid mass, Darcy)

with the Biot–Willis coefficient ``α``, the Biot modulus ``M``
(``1/M = φ/K_f + (α − φ)/K_s``; ``φ`` porosity, ``K_f`` the fluid's and ``K_s`` the
grains' bulk modulus), permeability ``k`` (m²) and fluid viscosity ``μ_f`` (Pa·s). The
drained bulk modulus is ``K_dr = E / (3 (1 − 2ν))``, the undrained one
``K_u = K_dr + α² M``.

The pore pressure is measured from the reference (end-exhale) state, in which the air is
at rest; the air's own weight (``ρ_f g`` in Darcy's law, DESIGN §3: 1.2 kg/m³ · 9.81 m/s² ·
0.2 m ≈ 2.4 Pa over a lung) is part of that hydrostatic reference and is not modelled as a
change — not built in this version.

Boundary conditions: the mechanics problem's loads and Dirichlet conditions (a
:class:`~voxlung.mechanics.problem.MechanicsProblem`, scaled in time by ``load_factor``);
for the flow, ``p = p_in(t)`` on the *drains* — voxels (the hilum: the airway opening, a
stress-free inlet: the air pressure there acts on the skeleton, no traction is added) and/or
boundary faces (a drained surface, e.g. the top of a Terzaghi column); every other boundary
face is impermeable (no flux through the pleura).

Discretisation — Q1 displacement / P0 pressure
----------------------------------------------
Displacement on the voxel corners (hex8, selective-reduced integration, the existing
:class:`~voxlung.mechanics.operator.ElasticityOperator`), **pressure one value per voxel**.
The coupling ``(B u)_e = α_e V ∇·u|_centre`` is the hex8 divergence row at the voxel centre
— the same one-point rule the SRI elasticity uses for its volumetric part, so the
undrained limit (``p = −α M ∇·u``) is exactly the SRI elasticity with ``λ_u = λ + α² M``
(locking-free). Darcy flow is a cell-centred finite volume with two-point fluxes (TPFA)
between face-neighbour voxels, transmissibility ``t_ef = A / (h/(2λ_e) + h/(2λ_f))``
(``λ = k/μ_f`` the mobility; harmonic mean across a jump of k); a drained face adds
``2 λ_e A / h`` to its voxel's diagonal. Why this pairing: on a voxel lattice the TPFA
Darcy operator is the natural, locally mass-conservative flow discretisation (the air
volume through the hilum balances the lung's volume change to round-off), and P0 pressure
needs no pressure nodes on the pleura. Q1–P0 is not uniformly inf–sup stable: in the
undrained, nearly incompressible limit (the lung: ``α² M / K_dr`` ≈ 60) it can show
checkerboard pressures; here it does not (the undrained footing at ν_u → 0.5
and Terzaghi's first tiny step stay monotone and free of zigzags: ``tests/test_poro.py``),
so the stabilisation is off by default. The optional stabilisation adds to the mass balance the
perturbation ``−β ∇·∇(∂p/∂t)`` with ``β = h² / (4 (λ + 2G))`` (Aguilar, Gaspar, Lisbona &
Rodrigo, IJNME 75 (2008) 1282; Rodrigo, Gaspar, Hu & Zikatanov, CMAME 298 (2016) 183),
discretised with the same TPFA stencil; it is O(h²) consistent and vanishes as h → 0.

Time stepping — backward Euler (unconditionally stable), each step::

    A u − Bᵀ p = f(t)
    −B u − (S + Δt T + β L) p = −(B u_n + (S + β L) p_n) + (fluxes from the drains)

with ``S = diag(V / M)`` and ``T`` the TPFA matrix. The first output time is the undrained
response (a step with Δt = 0) to the loads at that time, from rest.

Solvers:

* ``"fixed-stress"`` split (Kim, Tchelepi & Juanes 2011; Mikelić & Wheeler 2013): the flow
  step with the extra diagonal ``L = α²/K_dr`` (per voxel, times V), then the mechanics with
  the new pressure — the multigrid-preconditioned CG of
  :class:`~voxlung.mechanics.solvers.LinearSolver`, built **once** and re-used (warm
  started) by every iteration of every step. Iterates until the relative change of both
  ``p`` and ``B u`` is below ``tol``; iterations per step are reported. Converges for any
  Δt; the contraction factor is about ``L / (1/M + L)`` in the undrained limit, so it slows
  when the coupling strength ``α² M / K_dr`` is large and Δt small.
* ``"monolithic"``: the block system assembled sparsely
  (:meth:`ElasticityOperator.assemble` for the elasticity block) and factorised once per
  Δt — the reference for small problems.

Large deformation — porosity and permeability updated with J
------------------------------------------------------------
``PoroelasticProblem(geometry="nonlinear")`` (the scene's ``poroelastic`` and
``nonlinear_geometry`` effects together), fixed-stress split only:

* the **mechanics step** of every fixed-stress iteration is the total-Lagrangian
  St Venant–Kirchhoff equilibrium ``f_int(u) = f(t) + g(u; p)`` of
  :mod:`voxlung.mechanics.nonlinear` (Newton with line search, the linear multigrid as the
  tangent's preconditioner, adaptive load steps from the previous iterate; pressures dead
  or following the deformed faces, ``pressure=``). The pore pressure acts on the
  *deformed* skeleton — first Piola stress ``−α p J F⁻ᵀ``, :class:`PorePressureForce`,
  with its tangent in Newton; ``g(0; p) = Bᵀ p``. (A reference-configuration coupling
  ``Bᵀ p`` is not frame-indifferent, so with the pleural pressure a follower load the
  tangent loses definiteness in the undrained limit and CG stops on an indefinite
  tangent; the consistent force converges.)
  The fixed-stress stabilisation ``L = α²/K_dr`` keeps the reference ``K_dr``.
* the **fluid content** of a voxel is its current volume change ``α V (J̄ − 1)``
  (:func:`volume_ratio`: the exact volume of the deformed hexahedron, 2×2×2 Gauss) in
  place of ``α V ∇·u``, so the air through the hilum balances the *current* lung volume
  change (to the air's own compression ``p/M``), as the mass balance of the air requires;
  it is the potential of ``g`` (``g = ∂/∂u Σ α p V J̄``), so coupling and content stay
  adjoint. ``1/M`` stays at its reference value.
* the **permeability** follows the deformation: ``φ(J) = 1 − (1 − φ₀)/J``
  (:func:`porosity_of_J`: the solid incompressible, its volume conserved) and the
  Kozeny–Carman law ``k = k₀ (φ/φ₀)³ ((1 − φ₀)/(1 − φ))²`` (:func:`kozeny_carman`),
  pulled back to the reference lattice by ``(J C⁻¹)_aa`` per axis
  (:func:`pullback_factors`), evaluated at the state at the **start of each step** (lagged
  one step: the flow operator is refactorised once per step, not per iteration — an O(Δt)
  error like backward Euler's own). ``permeability_law="kozeny-carman"`` alone updates
  the permeability in the small-strain solver too (``J̄`` from the same formula).

Tests (``tests/test_poro_nonlinear.py``): a small load equals the linear solve (≤ 1e-6),
``k → ∞`` equals the SVK elastic solve (≤ 1e-6), the laws are exact at ``J = 1`` and
conserve the solid, and over a breath the air through the hilum equals the volume enclosed
by the deformed pleura plus the air's compression ``Σ p V/M`` to round-off (within 1 % without
that term while ``|p| ≲ 10 Pa``). Not built: inertia with poroelasticity,
and the monolithic scheme for large deformation.

Units: public surface mm, Pa, s, m² (permeability), Pa·s (viscosity); kernel units those of
the mechanics problem (:mod:`voxlung.mechanics.units`), the mobility ``k/μ_f`` converted at
one place (:meth:`BiotMaterial.mobility`).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from voxlung.errors import ConvergenceError, InputError, NonlinearConvergenceError
from voxlung.kernels import darcy as _kd
from voxlung.lattice import FACE_SIDES, as_mask
from voxlung.mechanics.loads import FaceSet
from voxlung.mechanics.problem import DiscreteSystem, MechanicsProblem
from voxlung.mechanics.solvers import LinearSolver, pcg
from voxlung.mechanics.units import UnitSystem
from voxlung.threads import run_kernel

__all__ = ["BiotMaterial", "PoroelasticProblem", "PoroSystem", "PoroSolution", "DarcyOperator",
           "AIR_BULK_MODULUS_PA", "MIN_STEPS_PER_PERIOD", "solve_poroelastic", "scene_cycle",
           "check_scene_times", "scene_hilum", "MONOLITHIC_MAX_DOFS", "PERMEABILITY_LAWS",
           "porosity_of_J", "kozeny_carman", "volume_ratio", "pullback_factors",
           "NEWTON_MIN_RTOL", "SCENE_MECH_RTOL_MAX", "ToleranceFloorWarning"]

#: Isothermal bulk modulus of air at one atmosphere, Pa (``K_f = p_atm``).
AIR_BULK_MODULUS_PA = 101325.0

#: A periodic drive needs at least this many backward-Euler steps per period (see
#: :meth:`PoroelasticProblem.check_times`).
MIN_STEPS_PER_PERIOD = 8

#: :func:`scene_cycle` factorises the block system directly up to this many displacement
#: unknowns, and uses the fixed-stress split with the multigrid above.
MONOLITHIC_MAX_DOFS = 3000

#: Default of ``newton_min_rtol`` (:meth:`PoroSystem.run`): the smallest Newton tolerance of
#: the large-deformation mechanics step, relative to the load (round-off of the SVK internal
#: force is about 1e-12 of it, and CG on the tangent fails on a round-off residual below
#: this tolerance).
NEWTON_MIN_RTOL = 1e-10

#: :func:`scene_cycle`'s default mechanics tolerance is the scene's linear ``rtol`` but at
#: most this: the fixed-stress split stops on the relative change of ``B u``, which needs
#: the mechanics solved tighter than a static solve's usual 1e-6 … 1e-8.
SCENE_MECH_RTOL_MAX = 1e-8


class ToleranceFloorWarning(UserWarning):
    """A declared tolerance is below what the solver can reach; the floor is used instead
    (and recorded in the result)."""

#: :func:`scene_cycle` factorises the flow step (a 7-point scalar operator) up to this many
#: cells and preconditions its CG with pyamg smoothed aggregation above.
FLOW_DIRECT_MAX_CELLS = 200_000


def _time_function(f, name):
    if f is None:
        return lambda t: 1.0
    if callable(f):
        return f
    try:
        v = float(f)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or a function of time t (s)") from None
    if not np.isfinite(v):
        raise InputError(f"{name} must be finite, got {f!r}")
    return lambda t: v


def _dt_key(dt: float) -> float:
    """Time steps equal to 12 digits share one factorisation (linspace steps differ in the
    last bits)."""
    return float(f"{dt:.12g}")


# =============================================================================== material
@dataclass(frozen=True)
class BiotMaterial:
    """Biot parameters of the porous lung (public units).

    Parameters
    ----------
    permeability_m2 : float or ndarray ``grid.shape``
        Intrinsic permeability ``k`` (m²), > 0 in the lung. DESIGN §3: 1e-5 m².
    viscosity_Pa_s : float
        Fluid (air) dynamic viscosity ``μ_f`` (Pa·s), > 0. Air: 1.83e-5.
    porosity : float
        ``φ`` in (0, 1). Air in parenchyma: 0.99.
    alpha : float
        Biot–Willis coefficient ``α`` in (0, 1]; 1 for incompressible grains.
    fluid_bulk_modulus_Pa : float
        ``K_f`` (Pa); isothermal air 101 325 Pa.
    solid_bulk_modulus_Pa : float
        ``K_s`` (Pa); ``inf`` for incompressible grains.
    biot_modulus_Pa : float, optional
        ``M`` (Pa) given directly (overrides φ, K_f, K_s); ``inf`` for incompressible
        constituents.
    """

    permeability_m2: float | np.ndarray = 1.0e-5
    viscosity_Pa_s: float = 1.83e-5
    porosity: float = 0.99
    alpha: float = 1.0
    fluid_bulk_modulus_Pa: float = AIR_BULK_MODULUS_PA
    solid_bulk_modulus_Pa: float = np.inf
    biot_modulus_Pa: float | None = None

    def __post_init__(self):
        k = np.asarray(self.permeability_m2, dtype=np.float64)
        if not np.all(np.isfinite(k)) or np.any(k < 0) or (k.ndim == 0 and k <= 0):
            raise InputError(f"permeability must be > 0 m² and finite (got min "
                             f"{float(np.min(k)):g}); the parenchyma's is about 1e-5 m²")
        if not (np.isfinite(self.viscosity_Pa_s) and self.viscosity_Pa_s > 0):
            raise InputError(f"viscosity must be > 0 Pa·s, got {self.viscosity_Pa_s!r} "
                             "(air: 1.83e-5)")
        if not (0.0 < self.porosity < 1.0):
            raise InputError(f"porosity must lie in (0, 1), got {self.porosity!r} "
                             "(parenchyma: 0.99)")
        if not (0.0 < self.alpha <= 1.0):
            raise InputError(f"Biot coefficient alpha must lie in (0, 1], got {self.alpha!r}")
        if not (self.fluid_bulk_modulus_Pa > 0):
            raise InputError("fluid_bulk_modulus_Pa must be > 0")
        if not (self.solid_bulk_modulus_Pa > 0):
            raise InputError("solid_bulk_modulus_Pa must be > 0 (inf: incompressible grains)")
        if self.biot_modulus_Pa is not None and not (self.biot_modulus_Pa > 0):
            raise InputError(f"biot_modulus_Pa must be > 0, got {self.biot_modulus_Pa!r}")
        if self.alpha < self.porosity and self.biot_modulus_Pa is None:
            raise InputError(f"alpha = {self.alpha} < porosity = {self.porosity}: then "
                             "1/M = φ/K_f + (α − φ)/K_s can be negative; give biot_modulus_Pa")

    @property
    def inverse_biot_modulus(self) -> float:
        """``1/M`` (1/Pa): ``φ/K_f + (α − φ)/K_s``, or ``1/biot_modulus_Pa``."""
        if self.biot_modulus_Pa is not None:
            return 1.0 / self.biot_modulus_Pa
        return (self.porosity / self.fluid_bulk_modulus_Pa
                + (self.alpha - self.porosity) / self.solid_bulk_modulus_Pa)

    def mobility(self, units: UnitSystem) -> np.ndarray:
        """``k / μ_f`` in kernel units (length² / (stress · s)): m² → kernel length², Pa·s →
        kernel stress · s."""
        per_m = 1000.0 * units.length_per_mm
        return np.asarray(self.permeability_m2, dtype=np.float64) * per_m ** 2 / (
            self.viscosity_Pa_s * units.stress_per_pa)


# =============================================================================== J-dependent laws
#: permeability laws of :class:`PoroelasticProblem` (``permeability_law``)
PERMEABILITY_LAWS = ("constant", "kozeny-carman")


def porosity_of_J(J, phi0):
    """Porosity of the deformed skeleton, ``φ(J) = 1 − (1 − φ₀)/J``.

    The solid is taken as incompressible (α = 1, ``K_s`` → ∞): the solid volume per
    reference volume, ``(1 − φ) J``, stays ``1 − φ₀`` — the solid mass is conserved. ``J``
    is the volume ratio (deformed / reference, > 0); ``φ(1) = φ₀``; ``φ`` → 1 as the
    skeleton expands and reaches 0 at ``J = 1 − φ₀`` (the pores closed).

    Parameters
    ----------
    J : float or ndarray, dimensionless, > 0
    phi0 : float in (0, 1), the reference porosity

    Returns
    -------
    ndarray like ``J``
    """
    J = np.asarray(J, dtype=np.float64)
    return (phi0 + (J - 1.0)) / J  # = 1 − (1 − φ₀)/J, exactly φ₀ at J = 1


def kozeny_carman(phi, phi0, k0):
    """The Kozeny–Carman permeability relative to a reference state:
    ``k(φ) = k₀ (φ/φ₀)³ ((1 − φ₀)/(1 − φ))²``.

    Kozeny–Carman's law ``k ∝ φ³ / ((1 − φ)² S²)`` (Carman, Trans. Inst. Chem. Eng. 15
    (1937) 150; the specific surface ``S`` per solid volume held fixed) taken relative to
    ``k(φ₀) = k₀``. With :func:`porosity_of_J`, ``(1 − φ₀)/(1 − φ) = J``, so
    ``k = k₀ (φ/φ₀)³ J²``: the parenchyma (φ₀ = 0.99) inflated by 10 % in volume is ~21 %
    more permeable.

    Parameters
    ----------
    phi : float or ndarray in (0, 1)
    phi0 : float in (0, 1)
    k0 : float or ndarray, m² (any unit: the result has it)
    """
    phi = np.asarray(phi, dtype=np.float64)
    return k0 * (phi / phi0) ** 3 * ((1.0 - phi0) / (1.0 - phi)) ** 2


def _gradient_at(u, h, s):
    """``∂u_i/∂X_j`` at the local point ``s = (s_x, s_y, s_z)`` ∈ [0, 1]³ of every voxel of
    a nodal field ``u`` (nz+1, ny+1, nx+1, 3) on spacing ``h = (h_x, h_y, h_z)``: the
    trilinear (hex8) interpolation; ``(nz, ny, nx, 3, 3)``."""
    nz, ny, nx = (n - 1 for n in u.shape[:3])
    G = np.zeros((nz, ny, nx, 3, 3))
    for a in range(8):
        d = (a & 1, (a >> 1) & 1, (a >> 2) & 1)  # (x, y, z) corner offsets
        ua = u[d[2]:d[2] + nz, d[1]:d[1] + ny, d[0]:d[0] + nx]
        for j in range(3):
            w = (2 * d[j] - 1) / h[j]
            for m in range(3):
                if m != j:
                    w *= s[m] if d[m] else 1.0 - s[m]
            G[..., :, j] += w * ua
    return G


_GP = (0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0))


def volume_ratio(u, h) -> np.ndarray:
    """Deformed over reference volume of every voxel, ``J̄ = (1/V) ∫ det(I + ∇u) dV``, for a
    nodal displacement ``u`` (nz+1, ny+1, nx+1, 3) on spacing ``h = (h_x, h_y, h_z)`` (any
    length unit, the same for both).

    The 2×2×2 Gauss rule is exact: ``det F`` of the trilinear map is of degree ≤ 2 in each
    local coordinate. ``Σ J̄ V`` over a region is the volume of its deformed hexahedra —
    the volume the deformed boundary encloses. Returns ``(nz, ny, nx)``.
    """
    u = np.asarray(u, dtype=np.float64)
    J = np.zeros(tuple(n - 1 for n in u.shape[:3]))
    eye = np.eye(3)
    for sz in _GP:
        for sy in _GP:
            for sx in _GP:
                J += np.linalg.det(eye + _gradient_at(u, h, (sx, sy, sz)))
    return J / 8.0


def pullback_factors(u, h) -> np.ndarray:
    """Diagonal of ``J C⁻¹`` at every voxel centre (``C = FᵀF``, ``F = I + ∇u``):
    ``(nz, ny, nx, 3)`` along the lattice axes (x, y, z).

    Darcy's law on the deformed lung, ``w = −(k/μ) ∇ₓp``, pulled back to the reference
    lattice is ``W = −(k/μ) J C⁻¹ ∇_X p`` (the flux through reference faces); the two-point
    fluxes along lattice axis ``a`` carry the factor ``(J C⁻¹)_aa`` (its off-diagonal
    part, zero for a deformation along the lattice axes, is dropped, as TPFA drops
    any non-orthogonal part).
    """
    F = np.eye(3) + _gradient_at(np.asarray(u, dtype=np.float64), h, (0.5, 0.5, 0.5))
    J = np.linalg.det(F)
    Finv = np.linalg.inv(F)
    Cinv = Finv @ np.swapaxes(Finv, -1, -2)
    return J[..., None] * np.diagonal(Cinv, axis1=-2, axis2=-1)


class PorePressureForce:
    """The pore pressure's nodal force on the deformed skeleton (large deformation):
    ``g_a(u) = ∂/∂u_a Σ_e α p_e V J̄_e(u) = Σ_e α p_e (V/8) Σ_g J_g F_g⁻ᵀ ∇N_a(X_g)``
    (2×2×2 Gauss), the first Piola stress ``−α p J F⁻ᵀ`` of the pressure (Nanson: the
    pressure on the *current* faces). It is the gradient of the fluid content
    ``α V (J̄ − 1)`` of :meth:`PoroSystem.content`, so coupling and content stay adjoint at
    every deformation, and a uniform ``p`` balances the same pleural pressure following the
    deformed pleura exactly. At ``u = 0`` it is ``Bᵀ p``.

    On the cropped lattice (kernel units): ``u`` ``(nz+1, ny+1, nx+1, 3)``, ``p``
    ``(nz, ny, nx)``. ``engine="numba"``: the kernels
    :func:`voxlung.kernels.darcy.pore_pressure_corners` and ``gather_corners``;
    ``"numpy"``: the readable twin (keeps the Gauss-point ``F⁻¹`` and ``J`` of the last
    ``u``; much slower).
    """

    def __init__(self, h, mask, alpha, *, engine: str = "numba"):
        if engine not in ("numba", "numpy"):
            raise InputError(f"engine must be 'numba' or 'numpy', got {engine!r}")
        self.engine = engine
        self.h = tuple(float(x) for x in h)
        self.mask = np.asarray(mask, dtype=bool)
        self.scale = alpha * float(np.prod(self.h)) / 8.0
        self.points = [(sx, sy, sz) for sz in _GP for sy in _GP for sx in _GP]
        # ∇N_a at each Gauss point: (8 points, 8 corners, 3), corner a = (a&1, a>>1&1, a>>2&1)
        self.dN = np.zeros((8, 8, 3))
        for g, s_ in enumerate(self.points):
            for a in range(8):
                d = (a & 1, (a >> 1) & 1, (a >> 2) & 1)
                for j in range(3):
                    w = (2 * d[j] - 1) / self.h[j]
                    for m in range(3):
                        if m != j:
                            w *= s_[m] if d[m] else 1.0 - s_[m]
                    self.dN[g, a, j] = w
        self._key = None
        self._kin = None

    def _kinematics(self, u):
        if self._key is not u:
            eye = np.eye(3)
            kin = []
            for s_ in self.points:
                F = eye + _gradient_at(u, self.h, s_)
                Finv = np.linalg.inv(F)
                kin.append((Finv, np.linalg.det(F)))
            self._key, self._kin = u, kin
        return self._kin

    def _scatter(self, q, stress):
        """Nodal forces ``Σ_g q P_g ∇N_a(g)`` of per-point tensors ``P_g`` (…, 3, 3)."""
        nz, ny, nx = self.mask.shape
        out = np.zeros((nz + 1, ny + 1, nx + 1, 3))
        for g, P in enumerate(stress):
            P = P * q[..., None, None]
            for a in range(8):
                di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
                out[dk:dk + nz, dj:dj + ny, di:di + nx] += P @ self.dN[g, a]
        return out

    def _q(self, p):
        return np.where(self.mask, p, 0.0) * self.scale

    def _numba(self, u, du, p, tangent):
        q = np.ascontiguousarray(self._q(p))
        fe = np.empty(q.shape + (8, 3))
        u = np.ascontiguousarray(u, dtype=np.float64)
        du = u if du is None else np.ascontiguousarray(du, dtype=np.float64)
        run_kernel(_kd.pore_pressure_corners, u.size, u, du, q, self.dN, tangent, fe)
        out = np.empty(u.shape)
        run_kernel(_kd.gather_corners, u.size, fe, out)
        return out

    def force(self, u, p) -> np.ndarray:
        """``g(u)`` for pore pressure ``p`` (kernel units)."""
        if self.engine == "numba":
            return self._numba(u, None, p, False)
        kin = self._kinematics(u)
        return self._scatter(self._q(p), [J[..., None, None] * np.swapaxes(Finv, -1, -2)
                                          for Finv, J in kin])

    def tangent(self, u, p, du) -> np.ndarray:
        """``(∂g/∂u) du``: with ``A = F⁻¹ dF``, ``d(J F⁻ᵀ) = J (tr A · F⁻ᵀ − (A F⁻¹)ᵀ)``
        (symmetric: the Hessian of ``Σ α p V J̄``)."""
        if self.engine == "numba":
            return self._numba(u, du, p, True)
        kin = self._kinematics(u)
        out = []
        for s_, (Finv, J) in zip(self.points, kin, strict=True):
            A = Finv @ _gradient_at(du, self.h, s_)
            tr = np.trace(A, axis1=-2, axis2=-1)
            out.append(J[..., None, None] * (tr[..., None, None] * np.swapaxes(Finv, -1, -2)
                                             - np.swapaxes(A @ Finv, -1, -2)))
        return self._scatter(self._q(p), out)


class _PorePath:
    """The pore-pressure force along a Newton load path ``p(t) = p_a + t (p_b − p_a)``."""

    def __init__(self, pp: PorePressureForce, p_a, p_b, free, norm_b):
        self.pp, self.p_a, self.dp, self.free = pp, p_a, p_b - p_a, free
        self.norm_a, self.norm_b = float(np.linalg.norm(pp.force(np.zeros(free.shape), p_a)
                                                         * free)), norm_b

    def force(self, u, t):
        return self.pp.force(u, self.p_a + t * self.dp)

    def tangent(self, u, du, t):
        return self.pp.tangent(u, self.p_a + t * self.dp, du) * self.free

    def norm(self, t):
        return (1.0 - t) * self.norm_a + t * self.norm_b


# =============================================================================== flow operator
class DarcyOperator:
    """The TPFA Darcy operator on the voxels of a (cropped) lattice, matrix-free.

    ``apply(p) = W (D + T) W p`` where ``T`` is the two-point flux operator with face
    transmissibilities ``tx, ty, tz`` (see :mod:`voxlung.kernels.darcy`), ``D`` a cell
    diagonal and ``W`` the 0/1 mask of free (unknown) cells.

    Parameters
    ----------
    tx, ty, tz : ndarray
        Face transmissibilities, shapes ``(nz, ny, nx−1)``, ``(nz, ny−1, nx)``,
        ``(nz−1, ny, nx)`` (kernel length³ / (stress · s) for Darcy; any consistent unit).
    diag : ndarray ``(nz, ny, nx)``
    free : ndarray of bool ``(nz, ny, nx)``
    """

    def __init__(self, tx, ty, tz, diag, free):
        self.tx, self.ty, self.tz = (np.ascontiguousarray(t, np.float64) for t in (tx, ty, tz))
        self.diag = np.ascontiguousarray(diag, np.float64)
        self.free = np.asarray(free, dtype=bool)
        self.w = self.free.astype(np.float64)
        self.shape = self.diag.shape

    @property
    def n_free(self) -> int:
        return int(self.free.sum())

    def apply(self, p, out=None, *, constrained: bool = True):
        """``out = W (D + T) W p`` (or the unconstrained ``(D + T) p``)."""
        p = np.asarray(p, dtype=np.float64).reshape(self.shape)
        if constrained:
            p = p * self.w
        if out is None:
            out = np.empty(self.shape)
        run_kernel(_kd.tpfa_apply, p.size, p, self.tx, self.ty, self.tz, self.diag, out)
        if constrained:
            out *= self.w
        return out

    def apply_masked(self, p, out):
        return self.apply(p, out)

    def assemble(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """The constrained operator on the free cells as CSR ``(n, n)`` and the flat cell
        indices of the ``n`` free cells (in order)."""
        cells = np.flatnonzero(self.free)
        new = -np.ones(self.free.size, dtype=np.int64)
        new[cells] = np.arange(cells.size)
        idx = np.arange(self.free.size).reshape(self.shape)
        rows, cols, vals = [new[cells]], [new[cells]], [self.diag.reshape(-1)[cells]]
        dg = np.zeros(self.shape)
        for t, ax in ((self.tx, 2), (self.ty, 1), (self.tz, 0)):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax] = slice(0, -1)
            hi[ax] = slice(1, None)
            a, b = idx[tuple(lo)].ravel(), idx[tuple(hi)].ravel()
            tv = t.ravel()
            dg[tuple(lo)] += t
            dg[tuple(hi)] += t
            ok = (tv != 0) & self.free.reshape(-1)[a] & self.free.reshape(-1)[b]
            rows += [new[a[ok]], new[b[ok]]]
            cols += [new[b[ok]], new[a[ok]]]
            vals += [-tv[ok], -tv[ok]]
        rows.append(new[cells])
        cols.append(new[cells])
        vals.append(dg.reshape(-1)[cells])
        n = cells.size
        M = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n, n))
        return M, cells


def _face_transmissibility(coef, mask, h):
    """Harmonic-mean TPFA transmissibilities of a per-voxel coefficient ``coef`` (mobility):
    ``A / (h/(2 c_e) + h/(2 c_f))``, zero where either voxel is outside ``mask``. ``coef``
    ``(nz, ny, nx)``, or ``(nz, ny, nx, 3)`` for one coefficient per lattice axis (x, y, z)."""
    out = []
    for comp, ax in ((0, 2), (1, 1), (2, 0)):
        area = float(np.prod([h[c] for c in range(3) if c != comp]))
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax] = slice(0, -1)
        hi[ax] = slice(1, None)
        c = coef[..., comp] if coef.ndim == 4 else coef
        ce, cf = c[tuple(lo)], c[tuple(hi)]
        both = mask[tuple(lo)] & mask[tuple(hi)]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(both, 2.0 * area * ce * cf / (h[comp] * (ce + cf)), 0.0)
        out.append(np.nan_to_num(t))
    return out


# =============================================================================== declaration
@dataclass(frozen=True, eq=False)
class PoroelasticProblem:
    """A quasi-static poroelastic problem (an immutable declaration; public units).

    Parameters
    ----------
    mechanics : MechanicsProblem
        Grid, lung mask, E (Pa), ν (the *drained* Poisson's ratio), anchors and Dirichlet
        conditions, loads. Its loads and prescribed displacements are scaled by
        ``load_factor(t)``.
    material : BiotMaterial
    drain_voxels : ndarray of bool ``grid.shape``, optional
        Voxels where the pore pressure is prescribed, ``p = inlet_pressure(t)``: the hilum
        (airway opening). Must be non-empty and inside the mask.
    drain_faces : FaceSet, optional
        Boundary faces with ``p = inlet_pressure(t)`` (a drained surface).
    load_factor : callable ``t (s) -> float`` or float, optional
        Time function of the mechanics loads (default 1 at all times).
    inlet_pressure : callable ``t -> Pa`` or float
        Air pressure at the drains (relative to the reference state), Pa. Default 0.
    extra_loads : tuple of (MechanicsProblem, time function)
        Further load patterns on the same lattice and constraints (e.g. gravity with its
        ramp); their loads add ``factor(t) ·`` their load.
    stabilisation : float
        Multiplier of the optional pressure stabilisation ``β = h²/(4(λ + 2G))``; 0 (the
        default) turns it off — Q1–P0 with TPFA showed no oscillation in the tests
        (``tests/test_poro.py``: undrained incompressible footing, Terzaghi's first step).
    period_s : float, optional
        Period of a periodic drive; then every time step must be ≤ period / 8.
    geometry : {"linear", "nonlinear"}
        ``"nonlinear"``: large deformation — the mechanics of every fixed-stress iteration
        is the total-Lagrangian St Venant–Kirchhoff Newton solve of
        :mod:`voxlung.mechanics.nonlinear`, the fluid content the current volume change
        (see the module docstring, "Large deformation"). Fixed-stress scheme only.
    permeability_law : {"auto", "constant", "kozeny-carman"}
        ``"kozeny-carman"``: the permeability follows the deformation, ``k(φ(J))`` by
        :func:`kozeny_carman` and :func:`porosity_of_J` with ``J`` the voxel's volume ratio
        (:func:`volume_ratio`) at the start of each step. ``"auto"``: Kozeny–Carman with
        ``geometry="nonlinear"``, constant otherwise.
    pressure : {"dead", "follower"}
        With ``geometry="nonlinear"``: the mechanics problem's pressures act on the
        reference faces (``"dead"``) or follow the deformed faces (``"follower"``, as the
        nonlinear breathing cycle's pleural pressure does).
    hyperelastic_law : {"svk", "neo-hookean"}
        With ``geometry="nonlinear"``: the law of the mechanics
        (:data:`~voxlung.mechanics.nonlinear.laws.LAWS`; the scene's ``material.law``).
    """

    mechanics: MechanicsProblem
    material: BiotMaterial
    _: KW_ONLY
    drain_voxels: np.ndarray | None = None
    drain_faces: FaceSet | None = None
    load_factor: Callable | float | None = None
    inlet_pressure: Callable | float = 0.0
    extra_loads: tuple = ()
    stabilisation: float = 0.0
    period_s: float | None = None
    geometry: str = "linear"
    permeability_law: str = "auto"
    pressure: str = "dead"
    hyperelastic_law: str = "svk"

    def __post_init__(self):
        if self.geometry not in ("linear", "nonlinear"):
            raise InputError(f"geometry must be 'linear' or 'nonlinear', got {self.geometry!r}")
        if self.permeability_law not in ("auto",) + PERMEABILITY_LAWS:
            raise InputError(f"permeability_law must be one of auto, "
                             f"{', '.join(PERMEABILITY_LAWS)}; got {self.permeability_law!r}")
        if self.pressure not in ("dead", "follower"):
            raise InputError(f"pressure must be 'dead' or 'follower', got {self.pressure!r}")
        from voxlung.mechanics.nonlinear.laws import check_law

        check_law(self.hyperelastic_law)
        if self.pressure == "follower" and self.geometry != "nonlinear":
            raise InputError("pressure='follower' needs geometry='nonlinear' (in small strain "
                             "a pressure acts on the reference faces)")
        if not isinstance(self.mechanics, MechanicsProblem):
            raise InputError("mechanics must be a MechanicsProblem")
        if not isinstance(self.material, BiotMaterial):
            raise InputError("material must be a BiotMaterial")
        mask = self.mechanics.mask
        k = np.asarray(self.material.permeability_m2)
        if k.ndim and k.shape != mask.shape:
            raise InputError(f"permeability has shape {k.shape}; expected a number or "
                             f"{mask.shape} (z, y, x)")
        if k.ndim and np.any(k[mask] <= 0):
            raise InputError(f"permeability must be > 0 m² inside the lung: "
                             f"{int((k[mask] <= 0).sum())} voxels have k ≤ 0")
        if self.drain_voxels is not None:
            d = as_mask(self.drain_voxels, "drain_voxels (hilum)")
            if d.shape != mask.shape:
                raise InputError(f"drain_voxels (hilum) has shape {d.shape}, but the grid is "
                                 f"{mask.shape}")
            if not d.any():
                raise InputError("the hilum (drain_voxels) is empty: the air needs an opening "
                                 "where its pressure is prescribed; check the hilum label")
            out = d & ~mask
            if out.any():
                raise InputError(f"the hilum (drain_voxels) has {int(out.sum())} of "
                                 f"{int(d.sum())} voxels outside the lung mask: the airway "
                                 "opening must be lung voxels (intersect the label with the "
                                 "lungs)")
            object.__setattr__(self, "drain_voxels", np.array(d, dtype=bool))
        if self.drain_faces is not None:
            if not isinstance(self.drain_faces, FaceSet):
                raise InputError("drain_faces must be a FaceSet")
            self.drain_faces.check(mask.shape)
        if not (np.isfinite(self.stabilisation) and self.stabilisation >= 0):
            raise InputError(f"stabilisation must be >= 0, got {self.stabilisation!r}")
        if self.period_s is not None and not (self.period_s > 0):
            raise InputError(f"period_s must be > 0 s, got {self.period_s!r}")
        for item in self.extra_loads:
            if not (isinstance(item, tuple) and len(item) == 2
                    and isinstance(item[0], MechanicsProblem)):
                raise InputError("extra_loads must be pairs (MechanicsProblem, time function)")

    def check_times(self, times) -> np.ndarray:
        """Validate the output times (s): finite, strictly increasing; with a period, no step
        longer than ``period / MIN_STEPS_PER_PERIOD``.

        Why the limit: backward Euler is unconditionally stable but first order — it damps
        and delays a periodic drive. For the airflow driven at ``ω = 2π/T`` its error is
        about ``ω Δt / 2``: 8 steps per period (``ω Δt = π/4``) is a ~40 % phase error of
        the flow already (measured in ``benchmarks/bench_poro.py``); a longer step cannot
        represent the waveform at all (an inhale of 2 s in one step), so it is refused
        rather than returning a smooth but wrong cycle.
        """
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if t.size < 1 or not np.all(np.isfinite(t)):
            raise InputError("times must be a non-empty array of finite times (s)")
        dt = np.diff(t)
        if np.any(dt <= 0):
            raise InputError("times must increase strictly (a time step dt ≤ 0 s)")
        if self.period_s is not None and dt.size:
            lim = self.period_s / MIN_STEPS_PER_PERIOD
            if dt.max() > lim * (1 + 1e-12):
                raise InputError(
                    f"time step {dt.max():g} s is too large for backward Euler on a periodic "
                    f"drive of period {self.period_s:g} s: use dt ≤ period/"
                    f"{MIN_STEPS_PER_PERIOD} = {lim:g} s (the scheme is stable for any dt, "
                    "but first order: it smears the waveform and lags the airflow by about "
                    "ω·dt/2)")
        return t

    @property
    def law(self) -> str:
        """The permeability law in use (``"auto"`` resolved)."""
        if self.permeability_law == "auto":
            return "kozeny-carman" if self.geometry == "nonlinear" else "constant"
        return self.permeability_law

    def discretise(self) -> PoroSystem:
        """The discrete system (kernel units, cropped lattice)."""
        return PoroSystem(self)


# =============================================================================== system
class PoroSystem:
    """Discrete Q1–P0 Biot system of a :class:`PoroelasticProblem` (kernel units, lattice
    frame, the mechanics problem's cropped lattice). Holds the mechanics
    :class:`LinearSolver` (built once) and the flow factorisations (one per Δt)."""

    def __init__(self, problem: PoroelasticProblem):
        self.problem = problem
        mech: DiscreteSystem = problem.mechanics.discretise()
        self.mech = mech
        self.units = u = mech.units
        op = mech.operator
        self.h = h = op.spacing
        self.vol = float(np.prod(h))
        mask = mech.mask
        self.mask = mask
        vs = tuple(slice(a, b) for a, b in zip(mech.offset, mech.stop, strict=True))
        self.vs = vs
        mat = problem.material
        # loads: (rhs, prescribed, factor)
        self.loads = [(mech.rhs, mech.prescribed,
                       _time_function(problem.load_factor, "load_factor"))]
        self.load_systems = [mech]
        for mp, f in problem.extra_loads:
            s = mp.discretise()
            if s.operator.shape != op.shape or np.any(s.operator.free != op.free):
                raise InputError("extra_loads must share the lattice and constraints of the "
                                 "mechanics problem (same mask, anchors, Dirichlet nodes)")
            self.loads.append((s.rhs, s.prescribed, _time_function(f, "extra load factor")))
            self.load_systems.append(s)
        self.nonlinear = problem.geometry == "nonlinear"
        self.law = problem.law
        self.phi0 = mat.porosity
        self.inlet = _time_function(problem.inlet_pressure, "inlet_pressure")
        self.inlet_kernel = lambda t: float(u.stress(self.inlet(t)))
        # cells
        k = np.asarray(mat.permeability_m2, dtype=np.float64)
        mob = np.broadcast_to(mat.mobility(u) if k.ndim == 0 else
                              BiotMaterial.mobility(mat, u)[vs], mask.shape)
        mob = np.where(mask, mob, 0.0)
        self.mobility0 = mob  # the reference (undeformed) mobility
        fixed = np.zeros(mask.shape, dtype=bool)
        if problem.drain_voxels is not None:
            fixed = problem.drain_voxels[vs] & mask
        self.fixed = fixed
        self.free = mask & ~fixed
        self._drain_faces = (None if problem.drain_faces is None
                             else problem.drain_faces.select(mask, vs))
        self._set_mobility(mob)
        E = op.E
        nu = op.nu
        lam = E * nu / ((1 + nu) * (1 - 2 * nu))
        G = E / (2 * (1 + nu))
        self.K_dr = np.where(mask, lam + 2.0 * G / 3.0, 0.0)
        Mc = lam + 2 * G
        self.alpha = mat.alpha
        self.S = np.where(mask, self.vol * mat.inverse_biot_modulus / u.stress_per_pa, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.L_fs = np.where(mask, self.vol * mat.alpha ** 2 / self.K_dr, 0.0)
        # stabilisation β L: face coefficient V · 2/(Mc_e + Mc_f) / 4, times the multiplier
        self.t_stab = []
        for ax in (2, 1, 0):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax] = slice(0, -1)
            hi[ax] = slice(1, None)
            both = mask[tuple(lo)] & mask[tuple(hi)]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(both, problem.stabilisation * self.vol * 0.5
                             / (Mc[tuple(lo)] + Mc[tuple(hi)]), 0.0)
            self.t_stab.append(np.nan_to_num(s))
        self._mech_solver: LinearSolver | None = None
        self._flow = {}
        self._mono = {}
        self.mech_solve_info = []
        self.newton_iterations = 0
        self._newton = None
        self._nl_prev = None  # (f, u_D, follower factor) of the last mechanics solve

    # ------------------------------------------------------------------ mobility
    def _set_mobility(self, mob):
        """Face transmissibilities and drained-face coefficients of a mobility field
        ``(nz, ny, nx)`` or, per lattice axis, ``(nz, ny, nx, 3)`` (kernel units); the flow
        factorisations of the previous field are dropped."""
        self.mobility = mob
        h = self.h
        self.t_mob = _face_transmissibility(mob, self.mask, h)
        g = np.zeros(self.mask.shape)
        if self._drain_faces is not None:
            for comp, side in FACE_SIDES:
                area = float(np.prod([h[c] for c in range(3) if c != comp]))
                m = mob[..., comp] if mob.ndim == 4 else mob
                g += self._drain_faces[(comp, side)] * (2.0 * m * area / h[comp])
        self.g_drain = np.where(self.mask, g, 0.0)
        self._flow = {}
        self._mono = {}

    @property
    def updates_flow(self) -> bool:
        """Whether the mobility follows the deformation (a J-dependent law or large
        deformation)."""
        return self.nonlinear or self.law != "constant"

    def update_mobility(self, u_all: np.ndarray, t: float = 0.0) -> None:
        """Mobility at the deformation ``u_all`` (kernel units, cropped lattice): the
        permeability law at ``φ(J̄)`` (:func:`volume_ratio`) and, for large deformation,
        the pull-back ``(J C⁻¹)_aa`` per lattice axis (:func:`pullback_factors`).

        Raises
        ------
        ConvergenceError
            The deformation closes a voxel's pores (``J̄ ≤ 1 − φ₀``) or inverts it.
        """
        J = volume_ratio(u_all, self.h)
        Jm = J[self.mask]
        if Jm.size and Jm.min() <= 1.0 - self.phi0:
            raise ConvergenceError(
                f"at t = {t:g} s a voxel is compressed to J = {Jm.min():.3g} ≤ 1 − φ₀ = "
                f"{1.0 - self.phi0:.3g}: its pores are closed and the porosity law has no "
                "meaning; reduce the load or the time step")
        mob = self.mobility0
        if self.law == "kozeny-carman":
            Jc = np.where(self.mask, J, 1.0)
            mob = kozeny_carman(porosity_of_J(Jc, self.phi0), self.phi0, mob)
        if self.nonlinear:
            pb = pullback_factors(u_all, self.h)
            mob = mob[..., None] * np.where(self.mask[..., None], pb, 1.0)
        self._set_mobility(np.where(self.mask[..., None] if mob.ndim == 4 else self.mask,
                                    mob, 0.0))

    def content(self, u_all: np.ndarray) -> np.ndarray:
        """Fluid content change per voxel from the skeleton, kernel length³: ``(B u)_e``
        (small strain) or, for large deformation, ``α V (J̄_e − 1)`` — the current
        volume change of the voxel (:func:`volume_ratio`)."""
        if not self.nonlinear:
            return self.B(u_all)
        out = volume_ratio(u_all, self.h) - 1.0
        out *= self.alpha * self.vol
        return out * self.mask

    # ------------------------------------------------------------------ coupling
    def B(self, u_all: np.ndarray) -> np.ndarray:
        """``(B u)_e = α V ∇·u`` per voxel (kernel length³), zero outside the mask."""
        out = np.empty(self.mask.shape)
        run_kernel(_kd.voxel_divergence, u_all.size, np.ascontiguousarray(u_all), *self.h, out)
        out *= self.alpha * self.vol
        out *= self.mask
        return out

    def Bt(self, p: np.ndarray) -> np.ndarray:
        """``Bᵀ p``: nodal force ``α V p_e ∂N_a/∂x`` (kernel force), on the free DOFs."""
        op = self.mech.operator
        out = np.empty(op.shape)
        q = np.ascontiguousarray(np.where(self.mask, p, 0.0) * (self.alpha * self.vol))
        run_kernel(_kd.divergence_transpose, out.size, q, *self.h, out)
        out *= op.free
        return out

    def mech_rhs(self, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Mechanics right-hand side ``W (f(t) − A u_D(t))`` and ``u_D(t)`` (or None)."""
        rhs = np.zeros(self.mech.operator.shape)
        uD = None
        for r, pres, f in self.loads:
            a = float(f(t))
            if a:
                rhs += a * r
                if pres is not None:
                    uD = a * pres if uD is None else uD + a * pres
        return rhs, uD

    def mech_solver(self, method="gmg", options=None) -> LinearSolver:
        if self._mech_solver is None:
            self._mech_solver = LinearSolver(self.mech, method, options)
        return self._mech_solver

    # ------------------------------------------------------------------ flow step
    def flow_operator(self, dt: float, *, fixed_stress: bool) -> DarcyOperator:
        """Step operator ``S (+ L) + Δt (T + G_drain) + β L_h`` on the free cells."""
        t = [dt * a + b for a, b in zip(self.t_mob, self.t_stab, strict=True)]
        diag = self.S + dt * self.g_drain
        if fixed_stress:
            diag = diag + self.L_fs
        return DarcyOperator(*t, diag, self.free)

    def _flow_solver(self, dt, method):
        key = (_dt_key(dt), method)
        if key not in self._flow:
            op = self.flow_operator(dt, fixed_stress=True)
            t0 = time.perf_counter()
            M, cells = op.assemble()
            if method == "direct":
                lu = spla.splu(M.tocsc())

                def prec(r, out, lu=lu, cells=cells):
                    out[...] = 0.0
                    out.reshape(-1)[cells] = lu.solve(r.reshape(-1)[cells])
                    return out
            else:
                import pyamg

                ml = pyamg.smoothed_aggregation_solver(M.tocsr(), max_coarse=500)
                Mp = ml.aspreconditioner()

                def prec(r, out, Mp=Mp, cells=cells):
                    out[...] = 0.0
                    out.reshape(-1)[cells] = Mp @ r.reshape(-1)[cells]
                    return out
            self._flow[key] = (op, prec, time.perf_counter() - t0)
        return self._flow[key]

    def drain_pressure(self, t: float) -> np.ndarray:
        """Cell field with ``p_in(t)`` on the drain voxels, zero elsewhere (kernel)."""
        return np.where(self.fixed, self.inlet_kernel(t), 0.0)

    def flow_rhs(self, dt, t, u_n, p_n):
        """The step's flow right-hand side without the ``−B u`` term (free cells): storage,
        stabilisation memory and the drains' contributions (kernel length³)."""
        p_fix = self.drain_pressure(t)
        stab = DarcyOperator(*self.t_stab, np.zeros(self.mask.shape), self.mask)
        noL = self.flow_operator(dt, fixed_stress=False)
        rhs = self.S * p_n + self.content(u_n) + stab.apply(p_n, constrained=False)
        rhs -= noL.apply(p_fix, constrained=False)
        rhs += dt * self.g_drain * self.inlet_kernel(t)
        return rhs * self.free

    def outflow(self, dt, t, p_all, p_n):
        """Fluid volume leaving the free cells over the step (to the drain voxels and through
        the drained faces), kernel length³: ``Σ_free [Δt (T + G) p − Δt g p_in + β L Δp]``."""
        T = DarcyOperator(*self.t_mob, self.g_drain, self.mask)
        stab = DarcyOperator(*self.t_stab, np.zeros(self.mask.shape), self.mask)
        q = dt * (T.apply(p_all, constrained=False) - self.g_drain * self.inlet_kernel(t))
        q += stab.apply(p_all - p_n, constrained=False)
        return float(np.sum(q[self.free]))

    # ------------------------------------------------------------------ steps
    def step_fixed_stress(self, dt, t, u_n, p_n, x_prev, *, tol, maxiter, mech_method,
                          mech_options, mech_rtol, flow_method, newton_rtol=None):
        """One backward-Euler step by the fixed-stress split (mechanics CG to ``mech_rtol``;
        with large deformation Newton to ``newton_rtol``). Returns
        ``(u_all, p_all, x, iterations, history)``."""
        if dt == 0.0 and np.any(self.S[self.free] <= 0):
            raise InputError(
                "the fixed-stress split cannot take the undrained (Δt = 0) step with "
                "incompressible constituents (1/M = 0: its contraction factor is 1); use "
                "scheme='monolithic', or start the times from rest with zero load")
        op, prec, _ = self._flow_solver(dt, flow_method)
        solver = None if self.nonlinear else self.mech_solver(mech_method, mech_options)
        rhs_base = self.flow_rhs(dt, t, u_n, p_n)
        frhs, uD = self.mech_rhs(t)
        p_fix = self.drain_pressure(t)
        x = x_prev.copy()
        u_all = x + (uD if uD is not None else 0.0)
        p = np.where(self.free, p_n, 0.0) + p_fix
        hist = []
        for it in range(1, maxiter + 1):
            Bu = self.content(u_all)
            r = rhs_base - Bu * self.free + self.L_fs * np.where(self.free, p, 0.0) * self.free
            if flow_method == "direct":  # the factorisation is exact: no CG around it
                pf = prec(r, np.empty(self.mask.shape))
            else:
                pf, _ = pcg(op.apply_masked, r, prec, x0=np.where(self.free, p, 0.0),
                            rtol=min(1e-12, tol * 1e-3), maxiter=200)
            p_new = pf * self.free + p_fix
            if self.nonlinear:
                x, u_new = self.mech_newton(x, p_new, t, mech_method, mech_options,
                                            newton_rtol)
            else:
                b = frhs + self.Bt(p_new)
                x, minfo = solver.solve(b, x0=x, rtol=mech_rtol, maxiter=1000)
                self.mech_solve_info.append(minfo.iterations)
                u_new = x + (uD if uD is not None else 0.0)
            Bn = self.content(u_new)
            dp = np.linalg.norm((p_new - p)[self.mask])
            db = np.linalg.norm((Bn - Bu)[self.mask])
            sp_ = max(np.linalg.norm(p_new[self.mask]), 1e-300)
            sb = max(np.linalg.norm(Bn[self.mask]), 1e-300)
            err = max(dp / sp_ if dp else 0.0, db / sb if db else 0.0)
            hist.append(err)
            p, u_all = p_new, u_new
            if err <= tol:
                return u_all, p, x, it, hist
        raise ConvergenceError(
            f"fixed-stress split: no convergence in {maxiter} iterations at t = {t:g} s "
            f"(relative change {hist[-1]:.2e} > tol {tol:.1e}); the coupling "
            "α²M/K_dr is strong for this Δt: take a larger Δt, a larger maxiter, or "
            "scheme='monolithic' on a small problem", hist)

    def mech_newton(self, x, p, t, mech_method, mech_options, rtol):
        """Large-deformation mechanics of one fixed-stress iteration: the SVK equilibrium
        ``f_int(u) = f(t) + g(u; p)`` (total Lagrangian, :mod:`voxlung.mechanics.nonlinear`;
        ``g`` the pore pressure on the deformed skeleton, :class:`PorePressureForce`, with
        its tangent; the loads' pressures dead or following the faces) by Newton with line
        search from the previous iterate, the load path from the previous iteration's
        forces and pore pressure, cut back when a step fails.

        Newton's tolerance is ``rtol`` relative to the load (:meth:`run` passes its
        ``newton_rtol``, never below the declared floor ``newton_min_rtol``).

        Returns ``(x, u_all)``: free part and full displacement (kernel units).

        Raises
        ------
        NonlinearConvergenceError
            The load step cannot be carried (``.last_converged`` is None: the last
            converged poroelastic state is the previous time step of the run).
        """
        from voxlung.mechanics.nonlinear import (
            FollowerPressure,
            NewtonSolver,
            follow_load,
            hyperelastic_operator,
        )

        op = self.mech.operator
        if self._newton is None:
            fol = None
            if self.problem.pressure == "follower":
                fol = FollowerPressure(self.mech)
                fol = None if fol.empty else fol
            M = self.mech_solver(mech_method, mech_options).preconditioner
            law = hyperelastic_operator(op, self.problem.hyperelastic_law)
            self._newton = NewtonSolver(self.mech, law, M, rtol=rtol, max_newton=12,
                                        cg_maxiter=500, follower=fol)
            free = self._newton.free
            self._dead = [s_.load * free for s_ in self.load_systems]
            if fol is not None:  # the follower's reference part is not a dead load
                self._dead[0] = self._dead[0] - fol.force(np.zeros(op.shape)) * free
            self._pres = [np.zeros(op.shape) if s_.prescribed is None
                          else np.asarray(s_.prescribed, np.float64) for s_ in self.load_systems]
            self._pore = PorePressureForce(self.h, self.mask, self.alpha)
            self._nl_prev = (np.zeros(op.shape), np.zeros(op.shape), 0.0,
                             np.zeros(self.mask.shape))
        newton = self._newton
        if newton.rtol != rtol:  # a later run() with another tolerance
            newton.set_rtol(rtol)
        a = [float(f(t)) for _, _, f in self.loads]
        f_new = sum(ai * d for ai, d in zip(a, self._dead, strict=True))
        uD_new = sum(ai * d for ai, d in zip(a, self._pres, strict=True))
        c_new = a[0] if newton.follower is not None else 0.0
        f_a, uD_a, c_a, p_a = self._nl_prev
        p_b = np.where(self.mask, p, 0.0)
        newton.segment(f_a, f_new, uD_a, uD_new, c_a, c_new,
                       extra=_PorePath(self._pore, p_a, p_b, newton.free,
                                       float(np.linalg.norm(self.Bt(p_b)))))
        steps, attempts = [], []
        x, reached, why = follow_load(newton, x, auto=True, dt=1.0, min_step=1.0 / 64,
                                      max_steps=100, steps=steps, attempts=attempts)
        self.newton_iterations += sum(s_.newton_iterations for s_ in attempts)
        self.mech_solve_info.append(int(sum(sum(s_.cg_iterations) for s_ in attempts)))
        if why:
            raise NonlinearConvergenceError(
                f"poroelastic large-deformation mechanics at t = {t:g} s: {why}. The states "
                "up to the previous time step converged; reduce the load or the time step",
                [r for s_ in attempts for r in s_.residuals], load_factor=reached,
                attempts=tuple(attempts))
        self._nl_prev = (f_new, uD_new, c_new, p_b)
        return x, newton.displacement(x, 1.0)

    def _monolithic_factor(self, dt):
        key = _dt_key(dt)
        if key in self._mono:
            return self._mono[key]
        op = self.mech.operator
        A, nodes = op.assemble(compress=True)
        A = A.tocsr()
        nn = int(np.prod(op.node_shape))
        new = -np.ones(nn, dtype=np.int64)
        new[nodes] = np.arange(nodes.size)
        cells = np.flatnonzero(self.free)
        nz, ny, nx = self.mask.shape
        kk, jj, ii = np.unravel_index(cells, self.mask.shape)
        freed = op.free.reshape(nn, 3)
        rows, cols, vals = [], [], []
        c = self.alpha * self.vol * 0.25 / np.asarray(self.h)
        for a in range(8):
            di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
            node = np.ravel_multi_index((kk + dk, jj + dj, ii + di), op.node_shape)
            for comp, s in ((0, 2 * di - 1), (1, 2 * dj - 1), (2, 2 * dk - 1)):
                ok = freed[node, comp] > 0
                rows.append(np.arange(cells.size)[ok])
                cols.append(3 * new[node[ok]] + comp)
                vals.append(np.full(int(ok.sum()), s * c[comp]))
        Bm = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(cells.size, 3 * nodes.size))
        C, cells2 = self.flow_operator(dt, fixed_stress=False).assemble()
        assert np.array_equal(cells, cells2)
        K = sp.bmat([[A, -Bm.T], [-Bm, -C]], format="csc")
        lu = spla.splu(K)
        self._mono[key] = (lu, nodes, cells)
        return self._mono[key]

    def step_monolithic(self, dt, t, u_n, p_n):
        """One backward-Euler step of the assembled block system (direct solve)."""
        lu, nodes, cells = self._monolithic_factor(dt)
        op = self.mech.operator
        frhs, uD = self.mech_rhs(t)
        p_fix = self.drain_pressure(t)
        bu = (frhs + self.Bt(p_fix)).reshape(-1, 3)[nodes].reshape(-1)
        fr = self.flow_rhs(dt, t, u_n, p_n)
        if uD is not None:
            fr = fr - self.B(uD) * self.free
        rhs = np.concatenate([bu, -fr.reshape(-1)[cells]])
        sol = lu.solve(rhs)
        x = np.zeros(op.shape)
        x.reshape(-1, 3)[nodes] = sol[:3 * nodes.size].reshape(-1, 3)
        x *= op.free
        p = p_fix.copy()
        p.reshape(-1)[cells] = sol[3 * nodes.size:]
        u_all = x + (uD if uD is not None else 0.0)
        return u_all, p, x

    # ------------------------------------------------------------------ run
    def run(self, times, *, scheme="fixed-stress", tol=1e-8, maxiter=200, mech_method="gmg",
            mech_options=None, mech_rtol=None, flow_method="direct", progress=None,
            newton_min_rtol: float = NEWTON_MIN_RTOL) -> PoroSolution:
        """Step through ``times`` (s); see :func:`solve_poroelastic`."""
        if scheme not in ("fixed-stress", "monolithic"):
            raise InputError(f"scheme must be 'fixed-stress' or 'monolithic', got {scheme!r}")
        if flow_method not in ("direct", "amg"):
            raise InputError(f"flow_method must be 'direct' or 'amg', got {flow_method!r}")
        if not (0 < tol < 1):
            raise InputError(f"tol must be in (0, 1), got {tol!r}")
        if not (isinstance(newton_min_rtol, (int, float)) and not isinstance(newton_min_rtol, bool)
                and 0.0 < newton_min_rtol < 1.0):
            raise InputError(f"newton_min_rtol must be a relative residual in (0, 1), got "
                             f"{newton_min_rtol!r}")
        if self.nonlinear and scheme != "fixed-stress":
            raise InputError("geometry='nonlinear' is solved by the fixed-stress split only "
                             "(its mechanics step is the SVK Newton solve): use "
                             "scheme='fixed-stress'")
        t_all = self.problem.check_times(times)
        declared = mech_rtol
        mech_rtol = mech_rtol or min(1e-10, tol * 1e-2)
        newton_rtol = (self.newton_tolerance(mech_rtol, newton_min_rtol,
                                             declared=declared is not None)
                       if self.nonlinear else None)
        op = self.mech.operator
        u_n = np.zeros(op.shape)
        p_n = np.zeros(self.mask.shape)
        x = np.zeros(op.shape)
        us, ps, iters, hists, out_vol = [], [], [], [], []
        cum = 0.0
        t_prev = None
        t0 = time.perf_counter()
        for n, t in enumerate(t_all):
            dt = 0.0 if t_prev is None else float(t - t_prev)
            if self.updates_flow and n:  # the permeability of the state at the step's start
                self.update_mobility(u_n, float(t))
            if scheme == "fixed-stress":
                u_all, p, x, it, hist = self.step_fixed_stress(
                    dt, float(t), u_n, p_n, x, tol=tol, maxiter=maxiter,
                    mech_method=mech_method, mech_options=mech_options, mech_rtol=mech_rtol,
                    flow_method=flow_method, newton_rtol=newton_rtol)
            else:
                u_all, p, x = self.step_monolithic(dt, float(t), u_n, p_n)
                it, hist = 1, []
            cum += self.outflow(dt, float(t), p, p_n)
            us.append(u_all * op.active[..., None])
            ps.append(np.where(self.mask, p, 0.0))
            iters.append(it)
            hists.append(hist)
            out_vol.append(cum)
            u_n, p_n, t_prev = u_all, p, t
            if progress is not None:
                progress(n, float(t), it)
        return PoroSolution(self, t_all, np.array(us), np.array(ps), iters, hists,
                            np.array(out_vol), scheme, time.perf_counter() - t0,
                            tol if scheme == "fixed-stress" else None, newton_rtol)

    @staticmethod
    def newton_tolerance(rtol: float, floor: float, *, declared: bool) -> float:
        """Newton's tolerance of the large-deformation mechanics for the mechanics tolerance
        ``rtol``: ``rtol`` itself when it is at least ``floor`` (``newton_min_rtol``: what
        CG on the SVK tangent can reach above the internal force's round-off), else
        ``floor``. A declared ``rtol`` below the floor is not replaced silently: a
        :class:`ToleranceFloorWarning` names both (the tolerance used is
        :attr:`PoroSolution.newton_rtol`); the default ``min(1e-10, tol/100)`` is meant to
        sit at the floor and gives no warning."""
        if rtol >= floor:
            return float(rtol)
        if declared:
            warnings.warn(ToleranceFloorWarning(
                f"mech_rtol={rtol:g} is below newton_min_rtol={floor:g}, the smallest Newton "
                "tolerance of the large-deformation mechanics (the SVK force's round-off is "
                "~1e-12 of the load and CG on the tangent breaks down on a residual of "
                f"round-off alone): Newton stops at {floor:g} (PoroSolution.newton_rtol); "
                "pass a lower newton_min_rtol to insist"), stacklevel=3)
        return float(floor)


# =============================================================================== solution
@dataclass(eq=False)
class PoroSolution:
    """Result of a poroelastic run.

    Attributes
    ----------
    times_s : ndarray (n_t,)
    iterations : list of int
        Fixed-stress iterations per step (1 for the monolithic scheme).
    histories : list of list of float
        Fixed-stress relative change per iteration, per step.
    scheme : str
    wall_s : float
    tol : float or None
        The fixed-stress tolerance (relative change of ``p`` and ``B u``); None for the
        monolithic scheme.
    newton_rtol : float or None
        Newton's tolerance of the large-deformation mechanics (relative to the load,
        :meth:`PoroSystem.newton_tolerance`); None for small strain.
    """

    system: PoroSystem = field(repr=False)
    times_s: np.ndarray
    _u: np.ndarray = field(repr=False)
    _p: np.ndarray = field(repr=False)
    iterations: list
    histories: list = field(repr=False)
    _outflow: np.ndarray = field(repr=False)
    scheme: str = "fixed-stress"
    wall_s: float = 0.0
    tol: float | None = None
    newton_rtol: float | None = None

    @property
    def grid(self):
        return self.system.mech.grid

    @property
    def node_grid(self):
        return self.system.mech.node_grid

    @property
    def pressure(self) -> np.ndarray:
        """Pore pressure per voxel, Pa, ``(n_t,) + grid.shape`` (zero outside the mask)."""
        s = self.system
        out = np.zeros((len(self.times_s),) + s.mech.grid.shape)
        out[(slice(None),) + s.vs] = self._p / s.units.stress_per_pa
        return out

    @property
    def pressure_cropped(self) -> np.ndarray:
        """Pore pressure, Pa, on the cropped lattice ``(n_t,) + system.mask.shape``."""
        return self._p / self.system.units.stress_per_pa

    @property
    def nodal_displacement(self) -> np.ndarray:
        """u at the nodes of :attr:`node_grid`, mm, LPS components, ``(n_t, …, 3)``."""
        s = self.system
        return s.mech.grid.vector_to_world(s.units.displacement_to_mm(self._u))

    def displacement(self, k: int) -> np.ndarray:
        """u at output time ``k`` on the voxel centres of the input grid, ``grid.shape + (3,)``,
        mm, LPS (mean of the 8 corners; zero outside the mask)."""
        s = self.system
        return s.mech.voxel_centres(s.mech.grid.vector_to_world(
            s.units.displacement_to_mm(self._u[k])))

    def sample(self, points_mm: np.ndarray) -> np.ndarray:
        """u at world points over time: trilinear interpolation of the nodal field, mm, LPS,
        shape ``(n_t, n, 3)`` for ``points_mm`` of shape ``(n, 3)`` (LPS mm)."""
        from scipy.ndimage import map_coordinates

        idx = np.asarray(self.node_grid.index_from_world(points_mm))[:, ::-1].T
        U = self.nodal_displacement
        return np.stack([np.stack([map_coordinates(U[k, ..., c], idx, order=1, mode="nearest")
                                   for c in range(3)], axis=-1) for k in range(len(U))])

    @property
    def volume_change_ml(self) -> np.ndarray:
        """Lung (skeleton) volume change over time, mL ``(n_t,)``: ``∫ ∇·u dV`` (small
        strain) or the current-configuration ``∫ (J − 1) dV`` (large deformation)."""
        s = self.system
        v = [np.sum(s.content(u)) / s.alpha for u in self._u]
        return np.array(v) / (1000.0 * s.units.length_per_mm) ** 3 * 1e6

    @property
    def air_outflow_ml(self) -> np.ndarray:
        """Cumulative air volume that left the free voxels through the drains, mL ``(n_t,)``
        (negative: inflow). With the drain voxels' own content change (see
        :attr:`air_through_drains_ml`)."""
        return self._outflow / (1000.0 * self.system.units.length_per_mm) ** 3 * 1e6

    @property
    def air_through_drains_ml(self) -> np.ndarray:
        """Cumulative air volume out through the airway (the drains), mL ``(n_t,)``: flux out
        of the free voxels minus what the drain voxels themselves stored
        (``α ∇·u + p/M`` of the drain voxels)."""
        s = self.system
        stored = np.array([np.sum((s.content(u) + s.S * p)[s.fixed]) for u, p in
                           zip(self._u, self._p, strict=True)])
        # the rest state stores nothing, so the content change is the content itself
        return (self._outflow - stored) / (1000.0 * s.units.length_per_mm) ** 3 * 1e6

    def summary(self) -> dict:
        it = np.asarray(self.iterations)
        s = self.system
        return {"scheme": self.scheme, "steps": len(self.times_s), "tol": self.tol,
                "newton_rtol": self.newton_rtol,
                "geometry": s.problem.geometry, "permeability_law": s.law,
                "newton_iterations": s.newton_iterations,
                "iterations_mean": float(it.mean()), "iterations_max": int(it.max()),
                "wall_s": self.wall_s,
                "peak_pressure_Pa": float(np.abs(self.pressure_cropped).max()),
                "mech_cg_iterations_total": int(sum(self.system.mech_solve_info)),
                "mech_cg_iterations_max": int(max(self.system.mech_solve_info, default=0))}


def check_scene_times(scene) -> None:
    """The poroelastic time-step rule (:meth:`PoroelasticProblem.check_times`) on a scene's
    output times — called before any solve. Raises :class:`~voxlung.errors.InputError`."""
    t = np.asarray(scene.time.times(), dtype=np.float64)
    lim = scene.time.period_s / MIN_STEPS_PER_PERIOD
    dt = np.diff(t)
    if dt.size and dt.max() > lim * (1 + 1e-12):
        raise InputError(
            f"time: the poroelastic effect steps through the output times, and a step of "
            f"{dt.max():g} s is too large for backward Euler on a period of "
            f"{scene.time.period_s:g} s: use time.dt_s ≤ period/{MIN_STEPS_PER_PERIOD} = "
            f"{lim:g} s (the scheme is stable for any step but first order: it smears the "
            "waveform and lags the airflow by about ω·dt/2)")


def scene_hilum(model) -> np.ndarray:
    """The airway opening of a scene's lungs: the ``"hilum"`` region intersected with the
    lungs (a label that spills over the lung boundary keeps its lung voxels). Called before
    any solve (:func:`voxlung.pipeline.cycle.solve_cycle`).

    Raises
    ------
    InputError
        No hilum region, an empty one, or one with no voxel inside the lungs.
    """
    hilum = model.masks.get("hilum")
    if hilum is None:
        raise InputError("the poroelastic effect needs a hilum region (the airway opening) in "
                         "the labels; this volume has none: add a hilum label, or set "
                         "effects.poroelastic = false")
    hilum = np.asarray(hilum, dtype=bool)
    if not hilum.any():
        raise InputError("the hilum region (the airway opening of the poroelastic effect) is "
                         "empty: the air needs an opening where its pressure is prescribed; "
                         "check the hilum label or set effects.poroelastic = false")
    inside = hilum & model.lungs
    if not inside.any():
        raise InputError(f"the hilum region ({int(hilum.sum())} voxels) lies entirely outside "
                         "the lungs: the airway opening must be lung voxels; check that the "
                         "hilum label and the lung mask belong to the same volume")
    return inside


def scene_cycle(scene, model, problems: dict, factors: dict, times, *,
                say: Callable[[str], None] | None = None, nonlinear: bool = False,
                mech_rtol: float | None = None) -> PoroSolution:
    """The poroelastic breathing cycle of a scene (the hook of
    :func:`voxlung.pipeline.cycle.solve_cycle` when the ``poroelastic`` effect is on).

    Parameters
    ----------
    scene : voxlung.scene.Scene
        Its material gives ``k`` (m²), ``μ_air`` (Pa·s) and ``φ``; α = 1 (incompressible
        tissue), ``K_f`` the isothermal air (:data:`AIR_BULK_MODULUS_PA`).
    model : voxlung.pipeline.cycle.LungModel
        Its ``"hilum"`` region (:func:`scene_hilum`: its lung voxels) is the airway
        opening, ``p = 0`` there.
    problems : dict name → MechanicsProblem
        The drained load patterns (``"pressure"`` for a unit pleural pressure, optionally
        ``"gravity"``), all on the same lattice and constraints.
    factors : dict name → ndarray (n_t,)
        Each pattern's time function at ``times``.
    times : ndarray (n_t,), s
    nonlinear : bool
        Large deformation (the ``nonlinear_geometry`` effect on too): the fixed-stress
        split with the SVK Newton mechanics, the pleural pressure following the pleura, the
        permeability by Kozeny–Carman (``geometry="nonlinear"`` of
        :class:`PoroelasticProblem`).
    mech_rtol : float, optional
        The mechanics tolerance (CG; Newton's with ``nonlinear``): default the scene's
        ``solver.rtol`` but at most :data:`SCENE_MECH_RTOL_MAX` (1e-8).

    The monolithic scheme is used up to :data:`MONOLITHIC_MAX_DOFS` displacement unknowns
    (exact, one factorisation per Δt), the fixed-stress split with the scene's multigrid
    above.
    """
    say = say or (lambda s: None)
    hilum = scene_hilum(model)
    m = scene.material
    mat = BiotMaterial(permeability_m2=m.permeability_m2, viscosity_Pa_s=m.air_viscosity_Pa_s,
                       porosity=m.porosity)
    times = np.asarray(times, dtype=np.float64)

    def factor(name):
        f = np.asarray(factors[name], dtype=np.float64)
        return lambda s: float(np.interp(s, times, f))

    prob = PoroelasticProblem(problems["pressure"], mat, drain_voxels=hilum,
                              load_factor=factor("pressure"),
                              extra_loads=tuple((problems[n], factor(n)) for n in problems
                                                if n != "pressure"),
                              period_s=scene.time.period_s,
                              geometry="nonlinear" if nonlinear else "linear",
                              hyperelastic_law=scene.material.law,
                              pressure="follower" if nonlinear else "dead")
    prob.check_times(times)
    system = prob.discretise()
    scheme = ("monolithic" if system.mech.operator.n_free <= MONOLITHIC_MAX_DOFS
              and not nonlinear else "fixed-stress")
    say(f"poroelastic cycle: {len(times)} backward-Euler steps ({scheme}"
        f"{', large deformation' if nonlinear else ''})")
    flow = "direct" if int(system.free.sum()) <= FLOW_DIRECT_MAX_CELLS else "amg"
    if mech_rtol is None:
        mech_rtol = min(scene.solver.rtol, SCENE_MECH_RTOL_MAX)
    return system.run(times, scheme=scheme, mech_method=scene.solver.method,
                      mech_rtol=mech_rtol, maxiter=500, flow_method=flow)


def solve_poroelastic(problem: PoroelasticProblem, times, *, scheme: str = "fixed-stress",
                      tol: float = 1e-8, maxiter: int = 200, mech_method: str = "gmg",
                      mech_options: dict | None = None, mech_rtol: float | None = None,
                      flow_method: str = "direct", progress=None,
                      newton_min_rtol: float = NEWTON_MIN_RTOL) -> PoroSolution:
    """Solve a poroelastic problem at the output ``times``.

    Parameters
    ----------
    problem : PoroelasticProblem
    times : array_like (n_t,), s
        Strictly increasing. The state at ``times[0]`` is the undrained response (Δt = 0)
        to the loads at that time; then one backward-Euler step per interval.
    scheme : {"fixed-stress", "monolithic"}
        ``problem.geometry == "nonlinear"`` needs ``"fixed-stress"`` (its mechanics step is
        the SVK Newton solve; the monolithic block system is linear).
    tol : float
        Fixed-stress stop: relative change of ``p`` and of ``B u`` per iteration.
    maxiter : int
        Fixed-stress iterations per step (:class:`~voxlung.errors.ConvergenceError` beyond).
    mech_method, mech_options, mech_rtol
        The mechanics :class:`~voxlung.mechanics.solvers.LinearSolver` (built once) and its
        CG tolerance (default ``min(1e-10, tol/100)``); with ``geometry="nonlinear"`` also
        Newton's tolerance relative to the load, not below ``newton_min_rtol``.
    flow_method : {"direct", "amg"}
        Preconditioner of the flow CG: a sparse LU (exact) or pyamg smoothed aggregation.
    newton_min_rtol : float
        The smallest Newton tolerance of the large-deformation mechanics, in (0, 1)
        (default :data:`NEWTON_MIN_RTOL` = 1e-10: the SVK internal force's round-off is
        about 1e-12 of the load). A declared ``mech_rtol`` below it warns
        (:class:`ToleranceFloorWarning`) and Newton stops at the floor; the tolerance used
        is ``PoroSolution.newton_rtol``.

    Returns
    -------
    PoroSolution
    """
    return problem.discretise().run(times, scheme=scheme, tol=tol, maxiter=maxiter,
                                    mech_method=mech_method, mech_options=mech_options,
                                    mech_rtol=mech_rtol, flow_method=flow_method,
                                    progress=progress, newton_min_rtol=newton_min_rtol)
