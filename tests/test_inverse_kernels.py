"""The sensitivity kernel of the inverse Young's modulus against its NumPy twin."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.kernels.sensitivity import hex8_sensitivity, hex8_sensitivity_ref
from voxlung.mechanics.element import modal_stiffness, reference_stiffness


@pytest.mark.parametrize("integration", ["sri", "full"])
@pytest.mark.parametrize("shape", [(3, 4, 5), (1, 1, 1), (6, 2, 3)])
def test_sensitivity_kernel_matches_numpy_twin(integration, shape, rng):
    """``λ_eᵀ K_ref u_e`` per element: the modal numba kernel equals the dense NumPy twin
    (max-abs difference ≤ 1e-12 of the scale) on random fields, anisotropic voxels and a modulus
    with inactive voxels (which give exactly 0)."""
    K = reference_stiffness((0.8, 1.1, 2.5), 0.37, integration=integration)
    rows, cols, vals = modal_stiffness(K)
    nshape = tuple(n + 1 for n in shape) + (3,)
    lam, u = rng.standard_normal(nshape), rng.standard_normal(nshape)
    E = rng.uniform(0.5, 2.0, shape) * (rng.random(shape) > 0.3)
    out = np.full(shape, np.nan)
    hex8_sensitivity(lam, u, E, rows, cols, vals, out)
    ref = hex8_sensitivity_ref(lam, u, E, K)
    scale = np.abs(ref).max() or 1.0
    assert np.max(np.abs(out - ref)) <= 1e-12 * scale
    assert np.all(out[E == 0] == 0.0)


def test_sensitivity_is_the_derivative_of_the_energy(rng):
    """``Σ_e δE_e g_e`` with ``g = sensitivity(u, u)`` equals ``uᵀ (Σ δE_e K_e) u`` — the
    directional derivative of ``uᵀ K(E) u`` — computed by the operator's own product."""
    from voxlung.kernels.hex8 import hex8_apply_ref

    K = reference_stiffness((1.0, 1.0, 1.0), 0.3)
    shape = (3, 3, 4)
    u = rng.standard_normal(tuple(n + 1 for n in shape) + (3,))
    dE = rng.standard_normal(shape)
    g = hex8_sensitivity_ref(u, u, np.ones(shape), K)
    expect = float(np.vdot(u, hex8_apply_ref(u, dE, K)))
    assert abs(float(np.sum(dE * g)) - expect) <= 1e-10 * abs(expect)
