"""Material rules from CT: Young's modulus and mass density from Hounsfield units.

The one place of the HU → E and HU → ρ rules and their presets. A scene names a preset
(``material.E_preset``, validated against :data:`HU_PRESETS`); the pipeline applies it to the
reference CT; the command line uses :func:`hu_to_density` for its density map.

Both rules start from the CT's mass density ``ρ = HU + 1000`` kg/m³ (water 1000, air ≈ 0).
"""

from __future__ import annotations

import numpy as np

from voxlung.errors import InputError

__all__ = ["HU_PRESETS", "hu_to_E", "hu_to_density", "DENSITY_RANGE_KG_M3"]

#: HU → Young's modulus rules: ``E = E_ref · (ρ/ρ_ref)^n`` with ``ρ = HU + 1000`` kg/m³
#: (clipped to ``[rho_min, rho_max]``), then clipped to ``[E_min, E_max]`` Pa.
#: ``"gibson-ashby"``: open-cell foam scaling (n = 2) of alveolar parenchyma, 1 kPa at
#: 250 kg/m³ (HU ≈ −750); ``"linear"``: n = 1; ``"seed"``: n = 2 with the seed study's
#: reported range (E from ~0.1 to ~10 kPa across the lung).
HU_PRESETS: dict[str, dict[str, float]] = {
    "gibson-ashby": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 250.0, "n": 2.0, "E_min_Pa": 50.0,
                     "E_max_Pa": 1.0e5, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
    "linear": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 250.0, "n": 1.0, "E_min_Pa": 50.0,
               "E_max_Pa": 1.0e5, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
    "seed": {"E_ref_Pa": 1000.0, "rho_ref_kg_m3": 200.0, "n": 2.0, "E_min_Pa": 100.0,
             "E_max_Pa": 1.0e4, "rho_min_kg_m3": 20.0, "rho_max_kg_m3": 1100.0},
}

#: the range :func:`hu_to_density` clips ρ to, kg/m³ (air at sea level … dense bone)
DENSITY_RANGE_KG_M3 = (1.2, 2000.0)


def hu_to_density(hu: np.ndarray) -> np.ndarray:
    """Mass density from HU: ``ρ = HU + 1000`` clipped to :data:`DENSITY_RANGE_KG_M3`.

    Parameters
    ----------
    hu : array_like
        CT values, HU (any shape).

    Returns
    -------
    ndarray, float64, kg/m³
        The same shape as ``hu``.
    """
    lo, hi = DENSITY_RANGE_KG_M3
    return np.clip(np.asarray(hu, dtype=np.float64) + 1000.0, lo, hi)


def hu_to_E(hu: np.ndarray, preset: str = "gibson-ashby") -> np.ndarray:
    """Young's modulus from HU by a named rule of :data:`HU_PRESETS`.

    ``E = E_ref (ρ/ρ_ref)^n`` with ``ρ = HU + 1000`` kg/m³ clipped to
    ``[rho_min, rho_max]``, then E clipped to ``[E_min, E_max]``.

    Parameters
    ----------
    hu : array_like
        CT values, HU (any shape).
    preset : str
        A key of :data:`HU_PRESETS`.

    Returns
    -------
    ndarray, float64, Pa
        The same shape as ``hu``.

    Raises
    ------
    InputError
        An unknown preset (the message lists the allowed ones).
    """
    if preset not in HU_PRESETS:
        raise InputError(f"unknown HU rule preset {preset!r}; allowed: {sorted(HU_PRESETS)}")
    p = HU_PRESETS[preset]
    rho = np.clip(np.asarray(hu, dtype=np.float64) + 1000.0, p["rho_min_kg_m3"],
                  p["rho_max_kg_m3"])
    E = p["E_ref_Pa"] * (rho / p["rho_ref_kg_m3"]) ** p["n"]
    return np.clip(E, p["E_min_Pa"], p["E_max_Pa"])
