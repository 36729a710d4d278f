"""The one boundary between public units and kernel units.

Public surface (DESIGN §2): lengths and displacements in mm, moduli and
pressures in Pa, density in kg/m³, gravity in m/s², body force density in N/m³,
support stiffness in Pa/mm, and **forces in N everywhere** (nodal forces, reactions,
load totals).

Kernels work in one consistent system. The default, :data:`MM_KPA`, is
millimetre / kilopascal / millinewton (1 kPa · mm² = 1 mN), which keeps lung
moduli (10 Pa … 10 kPa) and voxel sizes (0.5 … 5 mm) near unity. :data:`SI`
is kept so a test can prove that a change of units changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UnitSystem", "MM_KPA", "SI"]


@dataclass(frozen=True)
class UnitSystem:
    """A consistent (length, stress) unit pair; force = stress · length².

    Parameters
    ----------
    length_per_mm : float
        Kernel length units in one millimetre (1 for mm, 1e-3 for m).
    stress_per_pa : float
        Kernel stress units in one pascal (1e-3 for kPa, 1 for Pa).
    """

    length_per_mm: float
    stress_per_pa: float
    name: str = ""

    def length(self, mm):
        """mm → kernel length."""
        return np.asarray(mm, dtype=np.float64) * self.length_per_mm

    def stress(self, pa):
        """Pa (modulus, pressure) → kernel stress."""
        return np.asarray(pa, dtype=np.float64) * self.stress_per_pa

    def body_force(self, n_per_m3):
        """Body force density ρ g in N/m³ (= Pa/m) → kernel stress / length."""
        return np.asarray(n_per_m3, dtype=np.float64) * self.stress_per_pa / (
            1000.0 * self.length_per_mm)

    def foundation(self, pa_per_mm):
        """Elastic-foundation stiffness (traction per displacement) Pa/mm → kernel units."""
        return np.asarray(pa_per_mm, dtype=np.float64) * self.stress_per_pa / self.length_per_mm

    def force(self, newton):
        """Force in N → kernel force (stress · length²)."""
        return np.asarray(newton, dtype=np.float64) * (
            self.stress_per_pa * (1000.0 * self.length_per_mm) ** 2)

    def displacement_to_mm(self, u):
        """Kernel length → mm."""
        return np.asarray(u) / self.length_per_mm

    def force_to_newton(self, f):
        """Kernel force (stress · length²) → N."""
        return np.asarray(f, dtype=np.float64) / (
            self.stress_per_pa * (1000.0 * self.length_per_mm) ** 2)


MM_KPA = UnitSystem(1.0, 1e-3, "mm-kPa-mN")
SI = UnitSystem(1e-3, 1.0, "m-Pa-N")
