"""Analytic thorax anatomy of the synthetic phantom (shapes as functions of position).

All shapes are written in the **reference frame**: LPS millimetres with the centre of the
phantom box at the origin, x → patient left, y → posterior, z → superior, inside the box
``REF_EXTENT = (260, 190, 200)`` mm. Every function takes points of shape ``(..., 3)`` and
returns a boolean (or float) array of shape ``(...)``, so the anatomy can be evaluated at voxel
centres of any lattice *and* at arbitrary moved positions (the motion model needs both).

Shapes (see :func:`lung_side`): two lungs whose cross-sections are superellipses tapering to a
dome at the apex, cut from below by two diaphragm domes (right higher, liver) that fall off
laterally and posteriorly (costophrenic recesses), limited by the inner chest wall, with a
cardiac notch; the right lung is wider. Around them: body outline with a fat layer, chest wall
muscle, ribs sloping down anteriorly, sternum and spine, heart, trachea and main bronchi.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid

__all__ = ["REF_EXTENT", "LUNG_PARAMS", "lung_side", "lungs", "diaphragm_z", "cavity",
           "body", "heart", "ribs", "spine", "sternum", "hilum_point", "apex_depth_mm",
           "hilum_radius_mm", "lung_shape_masks", "reference_points", "CARINA", "TRACHEA_TOP"]

#: size (x, y, z) in mm of the phantom box; the box centre is the origin of the reference frame
REF_EXTENT = np.array([260.0, 190.0, 200.0])

#: per-lung shape parameters (mm): centre (xc, yc), half-widths (ax, ay), apex height z_top,
#: apex dome height h_apex, diaphragm dome height and centre x
LUNG_PARAMS = {
    "right": {"xc": -57.0, "yc": 8.0, "ax": 50.0, "ay": 66.0, "z_top": 86.0, "h_apex": 55.0,
              "dome": 36.0, "dome_xc": -55.0, "sign": -1.0},
    "left": {"xc": 60.0, "yc": 8.0, "ax": 44.0, "ay": 64.0, "z_top": 88.0, "h_apex": 55.0,
             "dome": 30.0, "dome_xc": 58.0, "sign": 1.0},
}
_P_SUPER = 2.6          # superellipse exponent of the lung cross-section
_Z_DIAPH_LOW = -88.0    # diaphragm height far from the domes (mm)
_HEART_C = np.array([22.0, -22.0, -45.0])
_HEART_AX = np.array([48.0, 40.0, 42.0])
CARINA = np.array([0.0, 0.0, 32.0])
TRACHEA_TOP = np.array([0.0, -6.0, 100.0])
apex_depth_mm = 25.0    # the apex region: top 25 mm of each lung
hilum_radius_mm = 20.0  # the hilum region: lung within 20 mm of the hilum point


def _xyz(p):
    p = np.asarray(p, dtype=np.float64)
    return p[..., 0], p[..., 1], p[..., 2]


def diaphragm_z(x, y):
    """Height (mm) of the diaphragm surface above (x, y): two domes, lower at the periphery."""
    z = _Z_DIAPH_LOW - 8.0 * (np.asarray(y) / 70.0)
    for prm in LUNG_PARAMS.values():
        r2 = ((x - prm["dome_xc"]) / 40.0) ** 2 + (np.asarray(y) / 55.0) ** 2
        z = z + prm["dome"] * np.exp(-r2)
    return z


def cavity(p) -> np.ndarray:
    """Inside the inner surface of the chest wall (thoracic cavity footprint), any height."""
    x, y, _ = _xyz(p)
    return (x / 108.0) ** 2 + ((y - 5.0) / 78.0) ** 2 <= 1.0


def cavity_radius(x, y):
    """Elliptic radius of (x, y) relative to the inner chest wall (1 on the wall)."""
    return np.sqrt((x / 108.0) ** 2 + ((y - 5.0) / 78.0) ** 2)


def body(p) -> np.ndarray:
    """Inside the skin: an elliptic cylinder flattened at the back."""
    x, y, _ = _xyz(p)
    return ((x / 124.0) ** 2 + (y / 88.0) ** 2 <= 1.0) & (y <= 84.0)


def heart(p, *, margin: float = 0.0) -> np.ndarray:
    """Heart ellipsoid (above the diaphragm), optionally grown by ``margin`` mm."""
    x, y, z = _xyz(p)
    a = _HEART_AX + margin
    inside = (((x - _HEART_C[0]) / a[0]) ** 2 + ((y - _HEART_C[1]) / a[1]) ** 2
              + ((z - _HEART_C[2]) / a[2]) ** 2) <= 1.0
    return inside & (z > diaphragm_z(x, y))


def lung_side(p, side: str) -> np.ndarray:
    """Inside the named lung (``"left"`` or ``"right"``) of the reference (end-exhale) shape."""
    prm = LUNG_PARAMS[side]
    x, y, z = _xyz(p)
    z0 = prm["z_top"] - prm["h_apex"]
    s = np.where(z > z0, np.sqrt(np.clip(1.0 - ((z - z0) / prm["h_apex"]) ** 2, 0.0, None)), 1.0)
    q = ((np.abs(x - prm["xc"]) / prm["ax"]) ** _P_SUPER
         + (np.abs(y - prm["yc"]) / prm["ay"]) ** _P_SUPER)
    inside = q <= s ** _P_SUPER
    inside &= (z < prm["z_top"]) & (z > diaphragm_z(x, y))
    inside &= cavity_radius(x, y) <= 0.97
    inside &= ~heart(p, margin=4.0)
    inside &= np.hypot(x, y - 58.0) > 22.0  # clear of the spine
    inside &= _segment_distance(p, TRACHEA_TOP, CARINA) > 15.0  # mediastinal trachea
    return inside


def _segment_distance(p, a, b):
    """Distance (mm) from points ``p`` to the segment ``a``–``b``."""
    p = np.asarray(p, dtype=np.float64)
    ab = np.asarray(b, float) - a
    t = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def lungs(p) -> np.ndarray:
    """Inside either lung."""
    return lung_side(p, "left") | lung_side(p, "right")


def hilum_point(side: str) -> np.ndarray:
    """Where the main bronchus and the pulmonary vessels enter the lung (mm, reference frame):
    10 mm inside the medial surface at mid height."""
    prm = LUNG_PARAMS[side]
    medial = prm["xc"] - prm["sign"] * prm["ax"]
    return np.array([medial + prm["sign"] * 10.0, prm["yc"] - 4.0, 12.0])


def ribs(p) -> np.ndarray:
    """Ribs: tubes of 5 mm radius following the chest wall, sloping down anteriorly, with the
    costal-cartilage gap beside the sternum."""
    x, y, z = _xyz(p)
    r = np.sqrt((x / 114.0) ** 2 + ((y - 3.0) / 82.0) ** 2)
    radial = (r - 1.0) * 95.0
    out = np.zeros(np.shape(x), dtype=bool)
    near = np.abs(radial) < 5.0
    if not np.any(near):
        return out
    for z0 in np.arange(-70.0, 101.0, 24.0):
        zc = z0 + 0.28 * y  # anterior (y < 0) lower
        out |= near & (radial ** 2 + (z - zc) ** 2 <= 25.0)
    out &= ~((y < -55.0) & (np.abs(x) < 35.0))
    return out


def spine(p) -> np.ndarray:
    """Vertebral column (cylinder) behind the mediastinum; the spinal canal excluded."""
    x, y, _ = _xyz(p)
    vert = (x ** 2 + (y - 58.0) ** 2) <= 17.0 ** 2
    canal = (x ** 2 + (y - 78.0) ** 2) <= 7.0 ** 2
    process = (np.abs(x) < 5.0) & (y > 78.0) & (y < 84.0)
    return (vert | process) & ~canal


def sternum(p) -> np.ndarray:
    x, y, z = _xyz(p)
    return (np.abs(x) < 13.0) & (y > -82.0) & (y < -70.0) & (z < 80.0) & (z > -60.0)


# ------------------------------------------------------------------ grids
def reference_points(grid: VoxelGrid, *, fit: str = "box") -> np.ndarray:
    """Reference-frame coordinates ``(nz, ny, nx, 3)`` of the voxel centres of ``grid``.

    ``fit="box"`` stretches the phantom box onto the grid's box (lattice axes i, j, k taken as
    L, P, S), so the shapes fill any lattice the same way; ``fit="world"`` uses the grid's world
    (LPS mm) positions directly, the phantom box centred on the world origin.
    """
    if fit == "world":
        return grid.voxel_centres()
    if fit != "box":
        raise ValueError(f"fit must be 'box' or 'world', got {fit!r}")
    axes = [((np.arange(n) + 0.5) / n - 0.5) * e
            for n, e in zip(grid.shape[::-1], REF_EXTENT, strict=True)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x, y, z], axis=-1)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 6-connected piece of ``mask`` (drops slivers cut off by the heart notch)."""
    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def lung_shape_masks(grid: VoxelGrid, *, fit: str = "box") -> dict[str, np.ndarray]:
    """Analytic two-lung shape on any grid: a fast geometry for mechanics demos and tests.

    Parameters
    ----------
    grid : VoxelGrid
        Any lattice. With ``fit="box"`` (default) the phantom box (260 × 190 × 200 mm) is
        stretched onto the grid's box so the lungs fill it whatever its size and spacing (lattice
        axes i, j, k are taken as the patient's L, P, S); with ``fit="world"`` the shapes sit at
        their true millimetre size around the world origin.
    fit : {"box", "world"}

    Returns
    -------
    dict of bool arrays, shape ``grid.shape``
        ``"lungs"``, ``"lung_left"``, ``"lung_right"``, ``"apex"`` (top 25 mm of each lung) and
        ``"hilum"`` (lung within 20 mm of each hilum point); apex and hilum are subsets of lungs.
        Each lung is one connected piece (slivers the shape may cut off on coarse grids are
        dropped).
        On a phantom's own grid these are exactly the phantom's reference masks.
    """
    p = reference_points(grid, fit=fit)
    out = {}
    apex = np.zeros(grid.shape, dtype=bool)
    hilum = np.zeros(grid.shape, dtype=bool)
    for side in ("left", "right"):
        m = _largest_component(lung_side(p, side))
        out[f"lung_{side}"] = m
        apex |= m & (p[..., 2] > LUNG_PARAMS[side]["z_top"] - apex_depth_mm)
        d2 = np.sum((p - hilum_point(side)) ** 2, axis=-1)
        hilum |= m & (d2 <= hilum_radius_mm ** 2)
    out["lungs"] = out["lung_left"] | out["lung_right"]
    out["apex"] = apex
    out["hilum"] = hilum
    return out
