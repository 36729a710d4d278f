"""Problems with exact answers: one factory each, shared by tests, benchmarks and notebooks.

Every factory returns an :class:`AnalyticCase`: the declared
:class:`~voxlung.mechanics.problem.MechanicsProblem` (posed with the public loads and
constraints: :class:`~voxlung.mechanics.loads.Pressure` on face sets,
:class:`~voxlung.mechanics.constraints.Dirichlet` on node sets) and the exact
displacement as a function of position. Coordinates: the box's corner node
``[0, 0, 0]`` sits at the world origin, identity direction unless a factory
says otherwise, so world x, y, z equal the lattice coordinates in mm.

With ``M_c = E (1 − ν) / ((1 + ν)(1 − 2ν))`` (the constrained, P-wave modulus):

* patch test: any linear field prescribed on the boundary is reproduced;
* uniaxial stress: ``u = ε (−ν x, −ν y, z)`` under a top displacement ``ε H``;
* a block on rollers with a pressure ``p`` on its top face (uniaxial stress):
  ``u = (p / E)(ν x, ν y, −z)``, reaction ``p A`` on the bottom;
* symmetry: a half block on a roller plane reproduces the symmetric full block;
* confined compression: ``u_z = −p z / M_c`` under top pressure ``p``;
* confined self-weight column: ``u_z = −(ρ g / M_c)(H z − z²/2)``;
* series laminate (confined): ``u_z(z) = −p Σ_layers dz_i / M_i``;
* Lamé thick sphere under inner pressure ``p`` (inner radius a, outer b):
  ``u_r = p a³ / (E (b³ − a³)) · ((1 − 2ν) r + (1 + ν) b³ / (2 r²))``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid
from voxlung.mechanics.constraints import Dirichlet, NodeSet
from voxlung.mechanics.loads import FaceSet, Pressure
from voxlung.mechanics.problem import MechanicsProblem, StaticSolution

__all__ = ["AnalyticCase", "constrained_modulus", "patch_case", "uniaxial_case",
           "top_pressure_block_case", "confined_compression_case", "self_weight_column_case",
           "laminate_case", "lame_shell_case", "box_grid", "rollers"]


def constrained_modulus(E, nu):
    """``M_c = E (1 − ν) / ((1 + ν)(1 − 2ν))``, units of E."""
    return E * (1.0 - nu) / ((1.0 + nu) * (1.0 - 2.0 * nu))


@dataclass(frozen=True)
class AnalyticCase:
    """A problem and its exact solution ``exact(points_mm) -> u_mm`` (both ``(..., 3)``)."""

    name: str
    problem: MechanicsProblem
    exact: Callable[[np.ndarray], np.ndarray]
    length_mm: float = 1.0

    def replace(self, **changes) -> AnalyticCase:
        """The same case with the problem changed (``dataclasses.replace`` of the problem:
        e.g. ``units=``, ``integration=``; the exact answer must not depend on them)."""
        return dataclasses.replace(self, problem=dataclasses.replace(self.problem, **changes))

    def solve(self, **kw) -> StaticSolution:
        return self.problem.solve(**kw)

    def _exact_at_nodes(self, sol: StaticSolution):
        idx = np.stack(np.meshgrid(*(np.arange(n) for n in sol.node_grid.shape),
                                   indexing="ij"), axis=-1)[..., ::-1]
        return self.exact(sol.node_grid.world_from_index(idx)), sol.system.operator.active

    def nodal_error(self, sol: StaticSolution, *, where: np.ndarray | None = None
                    ) -> tuple[float, float]:
        """``(max |u_h − u| over active nodes and components, max |u|)`` in mm."""
        ue, active = self._exact_at_nodes(sol)
        sel = active if where is None else (active & where)
        err = np.abs(sol.nodal_displacement - ue)[sel]
        return float(err.max()), float(np.abs(ue[sel]).max())

    def rms_error(self, sol: StaticSolution) -> float:
        """RMS of ``|u_h − u|`` over the active nodes relative to the RMS of ``|u|``."""
        ue, active = self._exact_at_nodes(sol)
        d = np.linalg.norm(sol.nodal_displacement - ue, axis=-1)[active]
        un = np.linalg.norm(ue, axis=-1)[active]
        return float(np.sqrt(np.mean(d ** 2) / np.mean(un ** 2)))


def box_grid(shape_zyx, spacing_xyz, *, direction=None) -> VoxelGrid:
    """Grid whose corner node ``[0, 0, 0]`` is at the world origin."""
    spacing = np.asarray(spacing_xyz, dtype=np.float64)
    direction = np.eye(3) if direction is None else np.asarray(direction)
    origin = direction @ (spacing / 2.0)
    return VoxelGrid(tuple(shape_zyx), spacing, origin, direction)


def rollers(*sides: str) -> tuple[Dirichlet, ...]:
    """Rollers (normal component held) on the named sides of the mask's bounding box."""
    return tuple(Dirichlet.roller(s) for s in sides)


def _confine() -> tuple[Dirichlet, ...]:
    """Rollers on the four side faces and the bottom (normal components held)."""
    return rollers("-x", "+x", "-y", "+y", "-z")


def patch_case(shape=(9, 10, 11), spacing=(1.0, 1.3, 2.1), *, E=1000.0, nu=0.3,
               seed: int = 0) -> AnalyticCase:
    """Patch test on an irregular (random blob) mask with a homogeneous E.

    A linear field ``u = G X + c`` is prescribed on every node of an exposed
    face; interior nodes are free, no load. The FE solution must equal the
    linear field at every node (to round-off). (E must be homogeneous: with
    a jump in E a linear field is not in equilibrium.)
    """
    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5)
    mask = noise > np.quantile(noise, 0.35)
    lab, n = ndimage.label(mask)
    if n > 1:
        sizes = ndimage.sum(mask, lab, range(1, n + 1))
        mask = lab == (1 + int(np.argmax(sizes)))
    grid = box_grid(shape, spacing)
    Ef = np.full(shape, float(E))
    G = rng.uniform(-0.01, 0.01, (3, 3))
    c = rng.uniform(-0.1, 0.1, 3)

    def exact(X):
        return X @ G.T + c

    prob = MechanicsProblem(grid, mask, Ef, nu=nu,
                            fixed_nodes=Dirichlet(NodeSet.boundary(), "xyz", exact))
    return AnalyticCase("patch", prob, exact, float(np.max(grid.extent)))


def uniaxial_case(shape=(6, 5, 4), spacing=(1.0, 1.0, 1.0), *, E=1000.0, nu=0.3,
                  strain=0.01, direction=None) -> AnalyticCase:
    """Uniaxial stress in a box: rollers on x=0, y=0, z=0, top displaced by ``strain · H``.

    Exact: ``u = strain · (−ν x, −ν y, z)`` (homogeneous stress σ_zz = E · strain).
    """
    grid = box_grid(shape, spacing, direction=direction)
    H = shape[0] * spacing[2]

    def exact_lattice(X):
        return strain * np.stack([-nu * X[..., 0], -nu * X[..., 1], X[..., 2]], axis=-1)

    def exact(P):  # world points → world displacement
        X = grid.vector_to_lattice(P)
        return grid.vector_to_world(exact_lattice(X))

    prob = MechanicsProblem(grid, np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=rollers("-x", "-y", "-z")
                            + (Dirichlet("+z", "z", strain * H),))
    return AnalyticCase("uniaxial", prob, exact, float(H))


def top_pressure_block_case(shape=(6, 5, 4), spacing=(1.0, 1.2, 0.8), *, E=1000.0, nu=0.3,
                            pressure=100.0) -> AnalyticCase:
    """A block on rollers (x = 0, y = 0, z = 0) with a pressure ``p`` (Pa) on its top face.

    Uniaxial stress ``σ_zz = −p``: exact ``u = (p / E)(ν x, ν y, −z)``; the bottom's
    reaction is ``+p A`` along z (A the top area), the other totals zero.
    """
    grid = box_grid(shape, spacing)
    H = shape[0] * spacing[2]

    def exact(X):
        return (pressure / E) * np.stack([nu * X[..., 0], nu * X[..., 1], -X[..., 2]], axis=-1)

    prob = MechanicsProblem(grid, np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=rollers("-x", "-y", "-z"),
                            pressure=Pressure(pressure, on="+z"))
    return AnalyticCase("top_pressure", prob, exact, float(H))


def confined_compression_case(shape=(8, 3, 3), spacing=(1.0, 1.0, 1.0), *, E=1000.0, nu=0.3,
                              pressure=100.0) -> AnalyticCase:
    """Confined (oedometric) compression by a top pressure ``p`` (Pa).

    Exact: ``u_z = −p z / M_c``, ``u_x = u_y = 0``.
    """
    grid = box_grid(shape, spacing)
    Mc = constrained_modulus(E, nu)

    def exact(X):
        out = np.zeros_like(X)
        out[..., 2] = -pressure * X[..., 2] / Mc
        return out

    prob = MechanicsProblem(grid, np.ones(shape, bool), E, nu=nu, fixed_nodes=_confine(),
                            pressure=Pressure(pressure, on="+z"))
    return AnalyticCase("confined", prob, exact, shape[0] * spacing[2])


def self_weight_column_case(nz=16, *, width=2, spacing=(2.0, 2.0, 2.5), E=1000.0, nu=0.3,
                            rho=700.0, g=9.80665) -> AnalyticCase:
    """Laterally confined column under its own weight, clamped (normal) at the bottom.

    Gravity acts along −z. Exact at the nodes:
    ``u_z = −(ρ g / M_c)(H z − z²/2)``, with H the column height.
    """
    shape = (nz, width, width)
    grid = box_grid(shape, spacing)
    H = nz * spacing[2]
    Mc = constrained_modulus(E, nu)  # Pa
    q = rho * g / Mc * 1e-3  # (N/m³)/Pa = 1/m → 1/mm

    def exact(X):
        out = np.zeros_like(X)
        z = X[..., 2]
        out[..., 2] = -q * (H * z - 0.5 * z * z)
        return out

    prob = MechanicsProblem(grid, np.ones(shape, bool), E, nu=nu, density=rho,
                            gravity=(0.0, 0.0, -g), fixed_nodes=_confine())
    return AnalyticCase("self_weight", prob, exact, H)


def laminate_case(layers=((3, 500.0), (2, 5000.0), (4, 50.0)), *, width=2,
                  spacing=(1.0, 1.0, 1.5), nu=0.3, pressure=50.0) -> AnalyticCase:
    """Series laminate: layers ``(voxels, E_Pa)`` stacked along z, confined, top pressure p.

    Exact: ``u_z(z) = −p ∫₀^z dz' / M_c(z')`` (piecewise linear, kinks at the interfaces).
    """
    nz = sum(n for n, _ in layers)
    shape = (nz, width, width)
    grid = box_grid(shape, spacing)
    E = np.concatenate([np.full(n, e) for n, e in layers])
    Ez = np.broadcast_to(E[:, None, None], shape).copy()
    bounds = np.concatenate([[0.0], np.cumsum([n for n, _ in layers]) * spacing[2]])
    Ms = np.array([constrained_modulus(e, nu) for _, e in layers])

    def exact(X):
        z = X[..., 2]
        uz = np.zeros_like(z)
        for i in range(len(layers)):
            dz = np.clip(z - bounds[i], 0.0, bounds[i + 1] - bounds[i])
            uz -= pressure * dz / Ms[i]
        out = np.zeros_like(X)
        out[..., 2] = uz
        return out

    prob = MechanicsProblem(grid, np.ones(shape, bool), Ez, nu=nu, fixed_nodes=_confine(),
                            pressure=Pressure(pressure, on="+z"))
    return AnalyticCase("laminate", prob, exact, float(bounds[-1]))


def lame_shell_case(n: int = 12, *, a: float = 10.0, b: float = 20.0, E: float = 1000.0,
                    nu: float = 0.3, pressure: float = 100.0, spacing_ratio=(1.0, 1.0, 1.0)
                    ) -> AnalyticCase:
    """Octant of a thick spherical shell (radii a < b, mm) under inner pressure ``p`` (Pa).

    Voxelised: a voxel belongs to the shell if its centre radius is in [a, b];
    ``n`` voxels span ``b`` along x. Symmetry planes x=0, y=0, z=0 carry rollers
    (``Dirichlet.roller(NodeSet.plane(axis, 0))``); the pressure acts on the boundary the
    shell shares with the cavity (``FaceSet.bordering``) (a staircase
    whose projected areas equal those of the sphere). Exact:
    ``u_r = p a³ ((1 − 2ν) r + (1 + ν) b³ / (2 r²)) / (E (b³ − a³))``.
    The voxel boundary makes the error O(h): fit the rate over several ``n``.
    """
    ratio = np.asarray(spacing_ratio, dtype=np.float64)
    h = b / n * ratio
    shape = tuple(int(np.ceil(b / hh)) + 1 for hh in h[::-1])
    grid = box_grid(shape, h)
    c = grid.voxel_centres()
    r = np.linalg.norm(c, axis=-1)
    shell = (r >= a) & (r <= b)
    cavity = r < a
    coef = pressure / (E * (b ** 3 - a ** 3)) * a ** 3

    def exact(X):
        rr = np.maximum(np.linalg.norm(X, axis=-1), 1e-12)
        ur = coef * ((1 - 2 * nu) * rr + (1 + nu) * b ** 3 / (2 * rr ** 2))
        return X * (ur / rr)[..., None]

    symmetry = tuple(Dirichlet.roller(NodeSet.plane(ax, 0)) for ax in "xyz")
    prob = MechanicsProblem(grid, shell, E, nu=nu, fixed_nodes=symmetry,
                            pressure=Pressure(pressure, on=FaceSet.bordering(cavity)))
    return AnalyticCase("lame", prob, exact, b)
