"""The fusion operator in real space: the matrix-free reference the solves invert.

``(w + 1 − βΔ_h − γ∇_h∇_h·) g`` on a component-first field ``g`` of shape ``(3,) + shape``
(``w = ατ²``), with the box boundary of :mod:`voxlung.fusion`: mirror (Neumann) faces, the
component normal to a face mirrored oddly when the divergence term is on.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fusion_operator", "COMPONENT_AXIS"]

#: the array axis along which component x, y, z varies (arrays are ``[z, y, x]``)
COMPONENT_AXIS = (2, 1, 0)


def _pad(x: np.ndarray, axis: int, sign: float) -> np.ndarray:
    lo = np.take(x, [0], axis=axis) * sign
    hi = np.take(x, [-1], axis=axis) * sign
    return np.concatenate([lo, x, hi], axis=axis)


def _sl(axis: int, s: slice) -> tuple:
    idx = [slice(None)] * 3
    idx[axis] = s
    return tuple(idx)


def _neg_laplacian(x: np.ndarray, spacing_zyx, odd_axis: int | None) -> np.ndarray:
    out = np.zeros_like(x)
    for a in range(3):
        p = _pad(x, a, -1.0 if a == odd_axis else 1.0)
        out -= (p[_sl(a, slice(2, None))] - 2.0 * x + p[_sl(a, slice(0, -2))]) / spacing_zyx[a] ** 2
    return out


def _divergence(g: np.ndarray, spacing_zyx) -> np.ndarray:
    """Central-difference ``∇_h · g`` (comp-first ``g``), normal components mirrored oddly."""
    q = np.zeros(g.shape[1:])
    for c in range(3):
        a = COMPONENT_AXIS[c]
        p = _pad(g[c], a, -1.0)
        q += (p[_sl(a, slice(2, None))] - p[_sl(a, slice(0, -2))]) / (2.0 * spacing_zyx[a])
    return q


def _divergence_adjoint(q: np.ndarray, spacing_zyx) -> np.ndarray:
    out = np.empty((3,) + q.shape)
    for c in range(3):
        a = COMPONENT_AXIS[c]
        p = _pad(q, a, 1.0)
        out[c] = -(p[_sl(a, slice(2, None))] - p[_sl(a, slice(0, -2))]) / (2.0 * spacing_zyx[a])
    return out


def fusion_operator(g: np.ndarray, *, weight, beta: float, divergence: float,
                    spacing_zyx) -> np.ndarray:
    """Apply ``(w + 1 − βΔ_h − γ∇_h∇_h·)`` to a comp-first field ``g`` (shape ``(3,) + shape``).

    ``weight`` is ``w = α τ²`` (scalar or array of the grid's shape). The matrix-free reference
    of the operator the spectral and CG solves invert (boundary as in the module docstring).
    """
    out = np.empty_like(g)
    for c in range(3):
        odd = COMPONENT_AXIS[c] if divergence > 0 else None
        out[c] = (1.0 + weight) * g[c] + beta * _neg_laplacian(g[c], spacing_zyx, odd)
    if divergence > 0:
        out += divergence * _divergence_adjoint(_divergence(g, spacing_zyx), spacing_zyx)
    return out

