"""Closed-form poroelastic answers: Terzaghi's column, Mandel's slab, Cryer's sphere.

Symbols (any consistent units; the tests use the dimensionless set of the issue:
``G = 3, K_u = 9.76, α = 0.6, M = 16, k = 1.5, μ_f = 1``):

* ``G`` shear modulus, ``K = K_u − α² M`` drained and ``K_u`` undrained bulk modulus,
  ``α`` Biot–Willis coefficient, ``M`` Biot modulus, ``κ = k/μ_f`` mobility;
* ``ν = (3K − 2G)/(2(3K + G))``, ``ν_u`` the same with ``K_u``;
  ``B = α M / K_u`` Skempton's coefficient;
* the (generalised) consolidation coefficient
  ``c = κ M (K + 4G/3) / (K_u + 4G/3)``   — Wang (2000), *Theory of Linear
  Poroelasticity*, eq. (6.33); Detournay & Cheng (1993), *Fundamentals of
  poroelasticity*, eq. (96). The same c governs Terzaghi, Mandel and Cryer. Equivalent
  forms (:func:`consolidation_coefficient` returns the first and the tests check the others):
  ``c = 2 κ B² G (1 − ν)(1 + ν_u)² / (9 (1 − ν_u)(ν_u − ν))``      (Cheng & Detournay 1988)
  ``c = 2 κ G (1 − ν)(ν_u − ν) / (α² (1 − ν_u)(1 − 2ν)²)``           (Detournay & Cheng 1993,
  with the square on ``(1 − 2ν)``: some public codes carry ``(1 − 2ν)`` there, which is
  wrong by the factor ``1 − 2ν`` — 0.6 for ν = 0.2).

Series are summed with enough terms for ``|error| < 1e-10`` at the times the tests use
(``T_v ≥ 1e-3``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

__all__ = ["BiotConstants", "terzaghi_pressure", "terzaghi_degree", "terzaghi_settlement",
           "mandel_roots", "mandel_pressure", "mandel_vertical_strain", "cryer_roots",
           "cryer_pressure", "consolidation_coefficient", "ISSUE_CONSTANTS", "PoroCase",
           "terzaghi_case", "mandel_case", "cryer_case"]


@dataclass(frozen=True)
class BiotConstants:
    """Isotropic Biot constants from ``G, K (drained), α, M, κ``.

    Parameters
    ----------
    G, K : float
        Shear and drained bulk modulus.
    alpha : float
    M : float
        Biot modulus.
    kappa : float
        Mobility ``k / μ_f``.
    """

    G: float
    K: float
    alpha: float
    M: float
    kappa: float

    @classmethod
    def from_undrained(cls, G, K_u, alpha, M, kappa) -> BiotConstants:
        return cls(G, K_u - alpha ** 2 * M, alpha, M, kappa)

    @property
    def K_u(self) -> float:
        return self.K + self.alpha ** 2 * self.M

    @property
    def nu(self) -> float:
        return (3 * self.K - 2 * self.G) / (2 * (3 * self.K + self.G))

    @property
    def nu_u(self) -> float:
        return (3 * self.K_u - 2 * self.G) / (2 * (3 * self.K_u + self.G))

    @property
    def B(self) -> float:
        return self.alpha * self.M / self.K_u

    @property
    def E(self) -> float:
        """Drained Young's modulus ``2G(1 + ν)``."""
        return 2 * self.G * (1 + self.nu)

    @property
    def c(self) -> float:
        return consolidation_coefficient(self)

    @property
    def oedometric(self) -> tuple[float, float]:
        """Drained and undrained constrained moduli ``K + 4G/3``, ``K_u + 4G/3``."""
        return self.K + 4 * self.G / 3, self.K_u + 4 * self.G / 3


def consolidation_coefficient(b: BiotConstants) -> float:
    """``c = κ M (K + 4G/3)/(K_u + 4G/3)`` (Wang 2000 eq. 6.33), length²/time."""
    Kd, Ku = b.oedometric
    return b.kappa * b.M * Kd / Ku


# ----------------------------------------------------------------------------- Terzaghi
def _terzaghi_terms(Tv):
    m = np.arange(200)
    return 2 * m + 1, np.exp(-((2 * m + 1) * np.pi) ** 2 * np.asarray(Tv)[..., None] / 4)


def terzaghi_pressure(b: BiotConstants, z, t, *, H: float, load: float = 1.0):
    """Pore pressure of Terzaghi's column (Wang 2000 §6.5).

    Height ``H``, impermeable bottom ``z = 0``, drained top ``z = H`` where a step load
    ``load`` (compressive) acts from ``t = 0``; laterally confined.
    ``p₀ = α M load / (K_u + 4G/3)`` and, with ``T_v = c t / H²`` and ``ζ = H − z``::

        p = p₀ Σ_{m≥0} 4/((2m+1)π) sin((2m+1)π ζ/(2H)) exp(−(2m+1)² π² T_v / 4)
    """
    p0 = b.alpha * b.M * load / b.oedometric[1]
    Tv = b.c * np.asarray(t, dtype=np.float64) / H ** 2
    m, ex = _terzaghi_terms(Tv)
    zeta = (H - np.asarray(z, dtype=np.float64))[..., None]
    return p0 * np.sum(4 / (m * np.pi) * np.sin(m * np.pi * zeta / (2 * H)) * ex, axis=-1)


def terzaghi_degree(Tv):
    """Degree of consolidation ``U(T_v) = 1 − Σ 8/((2m+1)²π²) exp(−(2m+1)²π² T_v/4)``."""
    m, ex = _terzaghi_terms(np.asarray(Tv, dtype=np.float64))
    return 1.0 - np.sum(8 / (m * np.pi) ** 2 * ex, axis=-1)


def terzaghi_settlement(b: BiotConstants, t, *, H: float, load: float = 1.0):
    """Top displacement (negative: down) ``−load H [1/M_u + (1/M_d − 1/M_u) U(T_v)]`` with
    the constrained moduli ``M_d = K + 4G/3``, ``M_u = K_u + 4G/3``."""
    Md, Mu = b.oedometric
    U = terzaghi_degree(b.c * np.asarray(t, dtype=np.float64) / H ** 2)
    return -load * H * (1 / Mu + (1 / Md - 1 / Mu) * U)


# ----------------------------------------------------------------------------- Mandel
def mandel_roots(b: BiotConstants, n: int = 200) -> np.ndarray:
    """The first ``n`` positive roots of ``tan α = (1 − ν)/(ν_u − ν) α``."""
    C = (1 - b.nu) / (b.nu_u - b.nu)
    f = lambda a: np.sin(a) - C * a * np.cos(a)  # noqa: E731  (tan α = C α without poles)
    roots = []
    eps = 1e-12
    for k in range(n):
        lo, hi = k * np.pi + (eps if k == 0 else 0.0), k * np.pi + np.pi / 2 - eps
        if k > 0:
            lo = k * np.pi + eps
        roots.append(brentq(f, lo, hi, xtol=1e-15))
    return np.array(roots)


def mandel_pressure(b: BiotConstants, x, t, *, a: float, F: float = 1.0, n: int = 200):
    """Pore pressure of Mandel's problem (Cheng & Detournay 1988; Abousleiman et al.
    1996): a plane-strain slab ``|x| ≤ a`` between rigid, frictionless, impermeable plates
    pressed by ``2F`` (force per unit length, so the mean stress is ``F/a``), drained at
    ``x = ±a``::

        p = 2 p₀ Σ_n sin α_n / (α_n − sin α_n cos α_n) (cos(α_n x / a) − cos α_n)
                 exp(−α_n² c t / a²),    p₀ = F B (1 + ν_u) / (3a)

    (``p₀`` is the uniform undrained pressure at ``t = 0⁺``).
    """
    al = mandel_roots(b, n)
    p0 = F * b.B * (1 + b.nu_u) / (3 * a)
    x = np.asarray(x, dtype=np.float64)[..., None]
    ex = np.exp(-al ** 2 * b.c * np.asarray(t, dtype=np.float64)[..., None, None] / a ** 2)
    coef = np.sin(al) / (al - np.sin(al) * np.cos(al))
    return 2 * p0 * np.sum(coef * (np.cos(al * x / a) - np.cos(al)) * ex, axis=-1)


def mandel_vertical_strain(b: BiotConstants, t, *, a: float, F: float = 1.0, n: int = 200):
    """The vertical strain of Mandel's slab (uniform).

    ``ε_zz(t) = u_z / z``::

        ε_zz = −F (1 − ν)/(2 G a) + F (1 − ν_u)/(G a) Σ_n sin α_n cos α_n
                 / (α_n − sin α_n cos α_n) exp(−α_n² c t / a²)
    """
    al = mandel_roots(b, n)
    ex = np.exp(-al ** 2 * b.c * np.asarray(t, dtype=np.float64)[..., None] / a ** 2)
    s = np.sum(np.sin(al) * np.cos(al) / (al - np.sin(al) * np.cos(al)) * ex, axis=-1)
    return -F * (1 - b.nu) / (2 * b.G * a) + F * (1 - b.nu_u) / (b.G * a) * s


# ----------------------------------------------------------------------------- Cryer
def cryer_roots(b: BiotConstants, n: int = 200) -> np.ndarray:
    """The first ``n`` positive roots ``x_n = ξ_n²`` of
    ``tan ξ = 6(ν_u − ν) ξ / (6(ν_u − ν) − (1 − ν)(1 + ν_u) ξ²)`` (Detournay & Cheng 1993
    §6, compressible constituents)."""
    d = 6 * (b.nu_u - b.nu)
    e = (1 - b.nu) * (1 + b.nu_u)
    f = lambda s: (d - e * s * s) * np.sin(s) - d * s * np.cos(s)  # noqa: E731
    roots = []
    s_grid = np.linspace(1e-6, (n + 2) * np.pi, 200 * (n + 2))
    v = f(s_grid)
    idx = np.flatnonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)
    for i in idx[:n]:
        roots.append(brentq(f, s_grid[i], s_grid[i + 1], xtol=1e-15))
    return np.array(roots) ** 2


def cryer_pressure(b: BiotConstants, r, t, *, R: float, load: float = 1.0, n: int = 200):
    """Pore pressure in Cryer's sphere (radius ``R``; a confining pressure ``load`` applied
    at ``t = 0`` on the drained surface; Detournay & Cheng 1993 §6)::

        p = load Σ_n 18 (ν_u − ν)² / (η E_n) (sin(r* √x_n)/(r* sin √x_n) − 1)
                 exp(−x_n c t / R²)
        η = α (1 − 2ν) / (2 (1 − ν)),
        E_n = (1 − ν)² (1 + ν_u)² x_n − 18 (1 + ν)(ν_u − ν)(1 − ν_u)

    with ``r* = r/R`` (at the centre ``sin(r*√x)/(r*) → √x``). At ``t = 0⁺`` the pressure is
    the undrained ``B · load`` everywhere; the centre pressure then rises above it
    (the Mandel–Cryer effect) before it decays.
    """
    x = cryer_roots(b, n)
    s = np.sqrt(x)
    eta = b.alpha * (1 - 2 * b.nu) / (2 * (1 - b.nu))
    En = (1 - b.nu) ** 2 * (1 + b.nu_u) ** 2 * x - 18 * (1 + b.nu) * (b.nu_u - b.nu) * (
        1 - b.nu_u)
    rs = np.asarray(r, dtype=np.float64)[..., None] / R
    with np.errstate(invalid="ignore", divide="ignore"):
        shape = np.where(rs > 1e-12, np.sin(rs * s) / np.where(rs > 1e-12, rs, 1.0), s)
    ex = np.exp(-x * b.c * np.asarray(t, dtype=np.float64)[..., None, None] / R ** 2)
    return load * np.sum(18 * (b.nu_u - b.nu) ** 2 / (eta * En) * (shape / np.sin(s) - 1)
                         * ex, axis=-1)


# ============================================================================= problem factories
#: The issue's dimensionless set (Pa, m², Pa·s): ν = 0.2, ν_u ≈ 0.3606, B ≈ 0.984, c ≈ 13.95.
ISSUE_CONSTANTS = BiotConstants.from_undrained(3.0, 9.76, 0.6, 16.0, 1.5)


@dataclass(frozen=True)
class PoroCase:
    """A poroelastic problem with its exact answer's constants and length scale.

    Attributes
    ----------
    name : str
    problem : PoroelasticProblem
    constants : BiotConstants
        In Pa, m²/(Pa·s) (κ); ``constants.c`` in m²/s.
    length_m : float
        The drainage length of the dimensionless time ``T = c t / L²`` (m).
    """

    name: str
    problem: object
    constants: BiotConstants
    length_m: float

    def time(self, T):
        """Seconds from the dimensionless time ``T = c t / L²``."""
        return np.asarray(T, dtype=np.float64) * self.length_m ** 2 / self.constants.c

    def solve(self, T, **kw):
        from voxlung.mechanics.poro import solve_poroelastic

        return solve_poroelastic(self.problem, self.time(T), **kw)


def _material(b: BiotConstants, mu_f: float = 1.0):
    from voxlung.mechanics.poro import BiotMaterial

    return BiotMaterial(permeability_m2=b.kappa * mu_f, viscosity_Pa_s=mu_f, alpha=b.alpha,
                        biot_modulus_Pa=b.M)


def terzaghi_case(nz: int = 20, *, H_mm: float = 10.0, load: float = 1.0,
                  constants: BiotConstants = ISSUE_CONSTANTS, **poro_kw) -> PoroCase:
    """Terzaghi's column: ``nz`` cubic voxels of a 1-voxel column of height ``H_mm``, rollers on
    the four sides and the bottom, a step pressure ``load`` (Pa) on the top, which is drained
    (``p = 0`` on the top face); exact: :func:`terzaghi_pressure`,
    :func:`terzaghi_settlement` with ``H = H_mm / 1000`` m."""
    from voxlung.mechanics.analytic import box_grid, rollers
    from voxlung.mechanics.loads import FaceSet, Pressure
    from voxlung.mechanics.poro import PoroelasticProblem
    from voxlung.mechanics.problem import MechanicsProblem

    h = H_mm / nz
    grid = box_grid((nz, 1, 1), (h, h, h))
    b = constants
    mech = MechanicsProblem(grid, np.ones((nz, 1, 1), bool), b.E, nu=b.nu,
                            fixed_nodes=rollers("-x", "+x", "-y", "+y", "-z"),
                            pressure=Pressure(load, on="+z"))
    prob = PoroelasticProblem(mech, _material(b), drain_faces=FaceSet.side("+z"), **poro_kw)
    return PoroCase("terzaghi", prob, b, H_mm * 1e-3)


def mandel_case(nx: int = 16, *, nz: int | None = None, a_mm: float = 10.0,
                b_mm: float | None = None, stress: float = 1.0,
                constants: BiotConstants = ISSUE_CONSTANTS, **poro_kw) -> PoroCase:
    """Mandel's slab, the quarter ``0 ≤ x ≤ a``, ``0 ≤ z ≤ b`` in plane strain (one voxel
    along y between rollers): rollers on x = 0 and z = 0, drained ``x = a`` face, the rigid
    frictionless plate at ``z = b`` imposed as its exact uniform displacement
    ``u_z = ε_zz(t) b`` (:func:`mandel_vertical_strain`; displacement-controlled, so the plate's
    force is Mandel's ``2F`` with mean stress ``F/a = stress`` Pa). Exact pressure:
    :func:`mandel_pressure` with ``a = a_mm/1000``, ``F = stress · a``."""
    from voxlung.mechanics.analytic import box_grid, rollers
    from voxlung.mechanics.constraints import Dirichlet
    from voxlung.mechanics.loads import FaceSet
    from voxlung.mechanics.poro import PoroelasticProblem
    from voxlung.mechanics.problem import MechanicsProblem

    nz = nz or nx // 2
    h = a_mm / nx
    b_mm = b_mm or nz * h
    nz = int(round(b_mm / h))
    grid = box_grid((nz, 1, nx), (h, h, h))
    c = constants
    a_m = a_mm * 1e-3

    def strain(t):
        return float(mandel_vertical_strain(c, t, a=a_m, F=stress * a_m))

    mech = MechanicsProblem(grid, np.ones((nz, 1, nx), bool), c.E, nu=c.nu,
                            fixed_nodes=rollers("-x", "-y", "+y", "-z")
                            + (Dirichlet("+z", "z", nz * h),))
    prob = PoroelasticProblem(mech, _material(c), drain_faces=FaceSet.side("+x"),
                              load_factor=strain, **poro_kw)
    return PoroCase("mandel", prob, c, a_m)


def cryer_case(n: int = 8, *, R_mm: float = 10.0, load: float = 1.0,
               constants: BiotConstants = ISSUE_CONSTANTS, **poro_kw) -> PoroCase:
    """Cryer's sphere on the voxel lattice: the octant ``x, y, z ≥ 0`` of a ball of radius
    ``R_mm`` (``n`` voxels along the radius; a voxel belongs to it if its centre does),
    rollers on the three symmetry planes, a step confining pressure ``load`` (Pa) on the
    staircase outer surface, which is drained. Exact: :func:`cryer_pressure`."""
    from voxlung.mechanics.analytic import box_grid
    from voxlung.mechanics.constraints import Dirichlet, NodeSet
    from voxlung.mechanics.loads import FaceSet, Pressure
    from voxlung.mechanics.poro import PoroelasticProblem
    from voxlung.mechanics.problem import MechanicsProblem

    h = R_mm / n
    shape = (n + 1,) * 3
    grid = box_grid(shape, (h, h, h))
    r = np.linalg.norm(grid.voxel_centres(), axis=-1)
    ball = r <= R_mm
    c = constants
    outer = FaceSet.bordering(~ball)
    mech = MechanicsProblem(grid, ball, c.E, nu=c.nu,
                            fixed_nodes=tuple(Dirichlet.roller(NodeSet.plane(ax, 0))
                                              for ax in "xyz"),
                            pressure=Pressure(load, on=outer))
    prob = PoroelasticProblem(mech, _material(c), drain_faces=outer, **poro_kw)
    return PoroCase("cryer", prob, c, R_mm * 1e-3)
