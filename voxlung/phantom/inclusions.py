"""The phantom's "inclusions" truth E: a known heterogeneous modulus the CT does not show.

``make_phantom(..., E_truth="inclusions")`` replaces the default lung modulus (log-linear
10 Pa apex → 4 kPa base) by a milder apex-to-base gradient (:data:`E_GRADIENT_PA`,
log-linear in the same height coordinate, with the phantom's smooth ±15 % texture) and four
balls (:data:`INCLUSIONS`), one stiff and one soft in each lung, whose modulus is the
background's times their contrast. Neither the gradient nor the balls change the CT: the
parenchyma's HU are the default phantom's, so an inverse method cannot read E off the
image (the tumour, visible and 20× stiffer, stays). With ``motion="mechanical"`` the motion
is voxlung's forward solve with this E on the 2× finer lattice under the physics of
:data:`voxlung.phantom.mechanical.SCENE_PHYSICS` (the physics the mechanical demo scene
declares), so the chain's model can explain it and E* can be judged against the truth.

Positions are in the anatomy's reference frame, which on the phantom grid is world LPS mm
(x → patient left, y → posterior, z → superior).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Inclusion", "INCLUSIONS", "E_GRADIENT_PA", "inclusion_masks", "inclusion_table"]

#: the background lung modulus of the inclusions truth, Pa: (apex, base), log-linear between
E_GRADIENT_PA = (500.0, 1500.0)


@dataclass(frozen=True)
class Inclusion:
    """A ball of lung whose modulus is ``contrast`` times the background's.

    Attributes
    ----------
    name : str
    kind : {"stiff", "soft"}
    centre_mm : tuple of 3 float
        Centre, LPS mm ``(x, y, z)``.
    radius_mm : float
    contrast : float
        E inside over the background E at the same point (dimensionless).
    lung : {"left", "right"}
    """

    name: str
    kind: str
    centre_mm: tuple[float, float, float]
    radius_mm: float
    contrast: float
    lung: str

    def as_dict(self) -> dict:
        """JSON-ready (lists for the centre)."""
        d = asdict(self)
        d["centre_mm"] = [float(c) for c in self.centre_mm]
        return d


#: the four inclusions: at least 12 mm of lung around each on the quick phantom, away from
#: the apex region (top 25 mm), the hilum (20 mm ball) and each other
INCLUSIONS = (
    Inclusion("right upper, stiff", "stiff", (-58.0, 5.0, 42.0), 18.0, 3.0, "right"),
    Inclusion("right lower, soft", "soft", (-58.0, 10.0, -18.0), 18.0, 1.0 / 3.0, "right"),
    Inclusion("left upper, soft", "soft", (60.0, 5.0, 40.0), 18.0, 1.0 / 3.0, "left"),
    Inclusion("left lower, stiff", "stiff", (52.0, 34.0, -10.0), 18.0, 3.0, "left"),
)


def inclusion_masks(P: np.ndarray, lung_masks: dict, inclusions=INCLUSIONS) -> list:
    """The voxels of each inclusion: the ball ∩ its lung.

    Parameters
    ----------
    P : ndarray ``shape + (3,)``
        Voxel centres, LPS mm.
    lung_masks : dict
        ``"lung_left"``, ``"lung_right"`` bool arrays ``shape``.
    inclusions : sequence of Inclusion

    Returns
    -------
    list of bool ndarray ``shape``
    """
    out = []
    for inc in inclusions:
        d2 = np.sum((P - np.asarray(inc.centre_mm, float)) ** 2, axis=-1)
        out.append((d2 <= inc.radius_mm ** 2) & lung_masks[f"lung_{inc.lung}"])
    return out


def inclusion_table(inclusions=INCLUSIONS) -> list[dict]:
    """The inclusions as JSON-ready dicts (the phantom's truth record)."""
    return [inc.as_dict() for inc in inclusions]
