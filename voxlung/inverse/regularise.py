"""Regularisers of log E over face-neighbour voxel pairs, and the rule for their weight β.

``R(θ)`` acts on ``θ = log E`` over the face-neighbour pairs of the mask voxels, each pair
weighted ``(h_min / h_axis)²`` (anisotropic spacing): :func:`h1_regulariser` (smooth E) and
:func:`tv_regulariser` (piecewise-constant E). :func:`auto_reg_weight` is the ``"auto"`` β.
"""

from __future__ import annotations

import numpy as np

__all__ = ["neighbour_pairs", "h1_regulariser", "tv_regulariser", "REGULARISERS",
           "auto_reg_weight", "PRIOR_LOG_JUMP"]

#: The prior scale of the jump of log E between face neighbours used by the ``"auto"`` weight
#: rule (:func:`auto_reg_weight`): 0.1 = a 10 % change of E from one voxel to the next.
PRIOR_LOG_JUMP = 0.1

#: the share of the data's RMS that floors σ in :func:`auto_reg_weight`
DATA_RMS_FLOOR = 0.01


def neighbour_pairs(mask: np.ndarray, spacing_xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face-neighbour pairs ``(i, j)`` of mask voxels (indices into ``np.flatnonzero(mask)``)
    and their weights ``(h_min / h_axis)²`` (anisotropic spacing)."""
    index = -np.ones(mask.shape, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    h = np.asarray(spacing_xyz, dtype=np.float64)[::-1]  # (hz, hy, hx) for array axes
    I, J, W = [], [], []
    for ax in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[ax], b[ax] = slice(0, -1), slice(1, None)
        both = mask[tuple(a)] & mask[tuple(b)]
        I.append(index[tuple(a)][both])
        J.append(index[tuple(b)][both])
        W.append(np.full(int(both.sum()), (h.min() / h[ax]) ** 2))
    return np.concatenate(I), np.concatenate(J), np.concatenate(W)


def h1_regulariser(theta, pairs) -> tuple[float, np.ndarray]:
    """``R = ½ Σ_(i,j) w_ij (θ_i − θ_j)²`` over face-neighbour pairs, and ``∂R/∂θ``."""
    i, j, w = pairs
    d = theta[i] - theta[j]
    g = np.zeros_like(theta)
    wd = w * d
    np.add.at(g, i, wd)
    np.subtract.at(g, j, wd)
    return 0.5 * float(np.dot(wd, d)), g


def tv_regulariser(theta, pairs, eps: float = 0.02) -> tuple[float, np.ndarray]:
    """Smoothed anisotropic total variation ``R = Σ_(i,j) w_ij (√((θ_i − θ_j)² + ε²) − ε)``
    (ε in log E: jumps well above ε cost their size, not its square), and ``∂R/∂θ``."""
    i, j, w = pairs
    d = theta[i] - theta[j]
    s = np.sqrt(d * d + eps * eps)
    g = np.zeros_like(theta)
    wd = w * d / s
    np.add.at(g, i, wd)
    np.subtract.at(g, j, wd)
    return float(np.sum(w * (s - eps))), g


#: the regulariser of each ``regularisation`` name
REGULARISERS = {"h1": h1_regulariser, "tv": tv_regulariser}


def auto_reg_weight(noise_mm: float, data_rms_mm: float, *,
                    prior_log_jump: float = PRIOR_LOG_JUMP,
                    data_rms_floor: float = DATA_RMS_FLOOR) -> tuple[float, str]:
    """The ``"auto"`` H¹/TV weight: ``β = σ² / s²`` (a MAP weight).

    With Gaussian data noise σ per component and Gaussian increments of log E between face
    neighbours of scale ``s`` (:data:`PRIOR_LOG_JUMP`), the negative log posterior is
    ``(1/σ²) [½ Σ w |u − d|² + (σ²/s²) · ½ Σ (θ_i − θ_j)²]``. σ is the target's noise level
    (:func:`~voxlung.inverse.data.noise_level`) floored at ``data_rms_floor`` (default 1 %,
    :data:`DATA_RMS_FLOOR`) of the data's RMS (the discretisation error of a model fitted to
    data from another lattice: noiseless data still need some smoothing).

    Parameters
    ----------
    noise_mm : float
        Noise level σ of the target per component (mm).
    data_rms_mm : float
        Weighted RMS of the target displacement (mm).
    prior_log_jump : float
        ``s``, the prior scale of ``θ_i − θ_j`` (log E).
    data_rms_floor : float
        σ's floor as a share of ``data_rms_mm``.

    Returns
    -------
    beta : float
        The weight β (mm²).
    rule : str
        How β was found, with the numbers (for the report).
    """
    sigma = max(float(noise_mm), data_rms_floor * float(data_rms_mm))
    beta = sigma ** 2 / prior_log_jump ** 2
    rule = (f"MAP: beta = sigma^2 / s^2 with sigma = max(noise estimate {noise_mm:.3g} mm, "
            f"{100 * data_rms_floor:g} % of the data RMS {data_rms_mm:.3g} mm) = {sigma:.3g} mm "
            f"and s = "
            f"{prior_log_jump:g} (prior log-E jump between neighbours)")
    return beta, rule

