"""Which physical effects a scene needs, decided from dimensionless numbers (DESIGN §6).

Every effect of :data:`voxlung.scene.EFFECTS` is ``True``, ``False`` or
``"auto"``. For ``"auto"`` the engine estimates the effect's size with one
number and a threshold, keeps it when the number says it matters and drops it
otherwise, and says why — the run report lists every effect, on or off, with
its number and its reason.

The numbers (SI inside, from the scene's public units):

``heterogeneity``
    Coefficient of variation of E over the lung, ``CV = sd(E)/mean(E)``. On when
    ``CV > 0.1``; off means the lung's mean E everywhere.
``gravity``
    Weight against the breathing load, ``G = ρ g L / |Δp|`` (gravity strain ρgL/E over
    pressure strain Δp/E). On when ``G > 0.05``.
``chest_wall``
    On when gravity is on (the pleura carries the weight of a real lung; apex and hilum
    anchors alone would let it hang by metres: strain ``ρ g L / E``).
``poroelastic``
    Consolidation time of the air in the parenchyma over the breathing period,
    ``t_c / T`` with ``t_c = L_d² μ / (k E_oed)``, ``E_oed = E(1 − ν)/((1 + ν)(1 − 2ν))``,
    ``L_d`` the drainage length (half the lung height: air leaves at the hilum). Drained,
    hence off, when ``t_c / T < 0.01``.
``inertia``
    The first longitudinal mode of the lung as a bar clamped at one end, ``ω₁ = π c/(2L)``
    with ``c = √(E/ρ)``, against the breathing frequency ``ω = 2π/T``: the quasi-static
    response is amplified by ``1/(1 − (ω/ω₁)²)``, so the relative effect is
    ``r = (ω/ω₁)² / (1 − (ω/ω₁)²)``. On when ``r > 0.01``.
``nonlinear_geometry``
    Predicted peak strain against the small-strain threshold 0.1 (linear kinematics err by
    about the strain itself: 10 % is the tolerance). Before a solve the
    prediction is the calibrated volume strain ``ΔV/(3V)`` (or ``|Δp|/E_bulk``); after the
    solve the measured peak principal strain (99th percentile over the lung) replaces it.

Effects that are called for but not built in this version raise
:class:`EffectNotAvailableError` — never silently dropped. Of the transient effects,
``poroelastic`` and ``nonlinear_geometry`` run together (the fixed-stress split with the SVK
Newton mechanics, porosity and permeability updated with J:
:mod:`voxlung.mechanics.poro`); ``inertia`` with either of them is refused with that reason
before any solve (:func:`voxlung.pipeline.cycle.solve_cycle`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from voxlung.errors import InputError
from voxlung.scene import EFFECTS, Scene

__all__ = ["EffectDecision", "SceneNumbers", "decide_effects", "EffectNotAvailableError",
           "BUILT_EFFECTS", "THRESHOLDS", "require_built", "revise_nonlinear"]

#: effects this version can simulate
BUILT_EFFECTS = frozenset({"heterogeneity", "gravity", "chest_wall", "nonlinear_geometry",
                           "inertia"})

#: thresholds of the "auto" decisions (see module docstring)
THRESHOLDS = {"heterogeneity": 0.1, "gravity": 0.05, "poroelastic": 0.01, "inertia": 0.01,
              "nonlinear_geometry": 0.1}

G_STANDARD = 9.80665

#: the poroelastic effect: quasi-static Biot, :mod:`voxlung.mechanics.poro`
BUILT_EFFECTS = BUILT_EFFECTS | {"poroelastic"}


class EffectNotAvailableError(InputError):
    """A scene calls for an effect (explicitly or by "auto") that this version cannot build."""


@dataclass(frozen=True)
class SceneNumbers:
    """The physical scales the decisions need (SI units).

    Attributes
    ----------
    length_m : float
        Lung height along SI (m).
    E_mean_Pa, E_cv : float
        Mean Young's modulus over the lung (Pa) and its coefficient of variation.
    density_kg_m3 : float
        Mean lung density.
    nu : float
    pressure_Pa : float
        Magnitude of the pleural-pressure change (given, or estimated for a calibrated scene).
    volume_strain : float or None
        Calibrated ``ΔV/V`` when known before solving.
    gravity_m_s2 : float
        Magnitude of gravity.
    """

    length_m: float
    E_mean_Pa: float
    E_cv: float
    density_kg_m3: float
    nu: float
    pressure_Pa: float
    volume_strain: float | None
    gravity_m_s2: float = G_STANDARD


@dataclass(frozen=True)
class EffectDecision:
    """One effect's decision: requested value, outcome, the number and the reason."""

    name: str
    requested: bool | str
    enabled: bool
    number: float | None
    threshold: float | None
    reason: str

    def as_dict(self) -> dict:
        return {"requested": self.requested, "enabled": self.enabled, "number": self.number,
                "threshold": self.threshold, "reason": self.reason}

    def line(self) -> str:
        state = "ON " if self.enabled else "off"
        req = f'"{self.requested}"' if isinstance(self.requested, str) else str(
            self.requested).lower()
        return f"{self.name:<19} {state}  (requested {req}) {self.reason}"


def bulk_modulus(E: float, nu: float) -> float:
    """``K = E / (3(1 − 2ν))``, Pa."""
    return E / (3.0 * (1.0 - 2.0 * nu))


def oedometric_modulus(E: float, nu: float) -> float:
    """``E(1 − ν)/((1 + ν)(1 − 2ν))``, Pa."""
    return E * (1.0 - nu) / ((1.0 + nu) * (1.0 - 2.0 * nu))


def decide_effects(scene: Scene, n: SceneNumbers) -> dict[str, EffectDecision]:
    """Decide every effect of the scene (see the module docstring for the numbers).

    Returns
    -------
    dict name → :class:`EffectDecision`, in :data:`voxlung.scene.EFFECTS` order.
    """
    req = scene.effects.requested()
    T = scene.time.period_s
    out: dict[str, EffectDecision] = {}

    def put(name, number, threshold, above_means_on, explain_on, explain_off):
        r = req[name]
        auto_on = number is not None and (number > threshold) == above_means_on
        enabled = auto_on if r == "auto" else bool(r)
        why = explain_on if auto_on else explain_off
        if r != "auto":
            why = ("requested" + ("" if enabled == auto_on else
                                  f" against the estimate ({why})") +
                   ("" if enabled != auto_on else f"; {why}"))
        out[name] = EffectDecision(name, r, enabled, number, threshold, why)

    cv = n.E_cv
    put("heterogeneity", cv, THRESHOLDS["heterogeneity"], True,
        f"E varies across the lung: CV = {cv:.2f} > 0.1",
        f"E is nearly uniform: CV = {cv:.2f} ≤ 0.1 (mean E {n.E_mean_Pa:.0f} Pa used)")

    G = n.density_kg_m3 * n.gravity_m_s2 * n.length_m / max(n.pressure_Pa, 1e-30)
    put("gravity", G, THRESHOLDS["gravity"], True,
        f"weight matters: ρgL/|Δp| = {G:.2f} > 0.05 (ρ {n.density_kg_m3:.0f} kg/m³, "
        f"L {n.length_m * 1000:.0f} mm, |Δp| {n.pressure_Pa:.0f} Pa)",
        f"weight negligible: ρgL/|Δp| = {G:.3f} ≤ 0.05")

    hang = n.density_kg_m3 * n.gravity_m_s2 * n.length_m / n.E_mean_Pa
    gravity_on = out["gravity"].enabled
    r = req["chest_wall"]
    cw_auto = gravity_on
    cw = cw_auto if r == "auto" else bool(r)
    if cw_auto:
        why = (f"gravity is on: the pleura carries the weight (hanging from the anchors alone "
               f"the strain would be ρgL/E = {hang:.2f})")
    else:
        why = "gravity is off: nothing for the chest wall to carry"
    if r != "auto":
        why = "requested" + ("" if cw == cw_auto else f" against the estimate ({why})")
    out["chest_wall"] = EffectDecision("chest_wall", r, cw, hang, None, why)

    k = scene.material.permeability_m2
    mu = scene.material.air_viscosity_Pa_s
    Ld = 0.5 * n.length_m
    tc = Ld ** 2 * mu / (k * oedometric_modulus(n.E_mean_Pa, n.nu))
    put("poroelastic", tc / T, THRESHOLDS["poroelastic"], True,
        f"air cannot leave in time: consolidation t_c = {tc:.3g} s vs period {T:g} s "
        f"(t_c/T = {tc / T:.3g} > 0.01)",
        f"drained: consolidation t_c = L²μ/(kE) = {tc:.2g} s ≪ period {T:g} s "
        f"(t_c/T = {tc / T:.2g} ≤ 0.01)")

    c = math.sqrt(n.E_mean_Pa / n.density_kg_m3)
    w1 = math.pi * c / (2.0 * n.length_m)
    w = 2.0 * math.pi / T
    q = (w / w1) ** 2
    amp = q / (1.0 - q) if q < 1.0 else math.inf
    put("inertia", amp, THRESHOLDS["inertia"], True,
        f"dynamics matter: first mode {w1 / (2 * math.pi):.3g} Hz near the breathing "
        f"{1 / T:.3g} Hz (quasi-static error {amp:.1%})",
        f"quasi-static: elastic transit L·√(ρ/E) = {n.length_m / c:.3g} s ≪ period {T:g} s "
        f"(inertial correction {amp:.2%} ≤ 1 %)")

    strain = _predicted_strain(n)
    put("nonlinear_geometry", strain, THRESHOLDS["nonlinear_geometry"], True,
        f"large strain expected: {strain:.3f} > {THRESHOLDS['nonlinear_geometry']}",
        f"small strain expected: {strain:.3f} ≤ {THRESHOLDS['nonlinear_geometry']} "
        "(predicted before solving; the run "
        "checks the measured peak)")
    return {e: out[e] for e in EFFECTS}


def _predicted_strain(n: SceneNumbers) -> float:
    if n.volume_strain is not None:
        return abs(n.volume_strain) / 3.0
    return n.pressure_Pa / bulk_modulus(n.E_mean_Pa, n.nu) / 3.0


def revise_nonlinear(decisions: dict[str, EffectDecision], peak_strain: float
                     ) -> dict[str, EffectDecision]:
    """After a linear solve: replace the predicted strain by the measured peak.

    An ``"auto"`` nonlinear effect whose measured peak strain exceeds the threshold is
    turned on (and :func:`require_built` then refuses the linear result).
    """
    d = decisions["nonlinear_geometry"]
    thr = THRESHOLDS["nonlinear_geometry"]
    big = peak_strain > thr
    if d.requested == "auto":
        enabled = big
        why = (f"measured peak principal strain {peak_strain:.3f} "
               f"{'>' if big else '≤'} {thr} (99th percentile over the lung)")
    else:
        enabled = bool(d.requested)
        why = f"requested; measured peak principal strain {peak_strain:.3f}"
    out = dict(decisions)
    out["nonlinear_geometry"] = EffectDecision(d.name, d.requested, enabled, peak_strain, thr,
                                               why)
    return out


def require_built(decisions: dict[str, EffectDecision]) -> None:
    """Raise :class:`EffectNotAvailableError` for an enabled effect this version cannot build."""
    missing = [d for d in decisions.values() if d.enabled and d.name not in BUILT_EFFECTS]
    if missing:
        lines = "; ".join(f"{d.name} ({d.reason})" for d in missing)
        raise EffectNotAvailableError(
            f"the scene calls for {', '.join(d.name for d in missing)}, which this version of "
            f"voxlung does not simulate yet: {lines}. Set it to false in [effects] to accept "
            "the model without it, or change the scene so the effect is not needed")
