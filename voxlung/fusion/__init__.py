"""Tikhonov fusion of a model displacement and a registration displacement (DESIGN §5).

The fused field ``f`` minimises, over the lattice of a :class:`~voxlung.grid.VoxelGrid`,

.. math::

    J(f) = \\frac{\\alpha}{2}\\|\\tau (f - u_{dir})\\|^2 + \\frac{1}{2}\\|f - u_{model}\\|^2
         + \\frac{\\beta}{2}\\|\\nabla_h (f - u_{model})\\|^2
         + \\frac{\\gamma}{2}\\|\\nabla_h \\cdot (f - u_{model})\\|^2 ,

norms being plain sums over voxels and components (the voxel volume is a common factor and
drops out). With ``g = f − u_model`` and ``d = u_dir − u_model`` its Euler–Lagrange equation is

.. math::  (\\alpha\\tau^2 + 1 - \\beta\\Delta_h)\\, g - \\gamma\\,\\nabla_h(\\nabla_h\\cdot g)
           = \\alpha\\tau^2 d .

Discretisation and boundary (the lattice box, not the lung: data weight and mask only enter
through ``τ``):

* ``Δ_h`` is the 7-point Laplacian with the **physical** (anisotropic) spacing and a mirror
  (Neumann) condition at the box faces: the ghost value beyond a face equals the face voxel,
  i.e. ``−Δ_h = D⁺ᵀD⁺`` with ``D⁺`` the forward differences between neighbouring voxels.
  Its eigenvectors are the DCT-II cosines, eigenvalues
  ``λ_k = Σ_a (4/h_a²) sin²(π k_a / (2 N_a))``. The constant-coefficient problem (``τ`` constant)
  is therefore solved *exactly* by a DCT-II (FFTW ``REDFT10``), a division per mode and the
  inverse DCT (``REDFT01``). A periodic FFT would wrap the field around the box (the left face
  sees the right one); zero padding changes the problem near the faces and doubles the size.
  ``tests/test_fusion.py`` shows the DCT solve equals the dense Neumann solve to 1e-10 and the
  periodic FFT does not.
* With ``γ > 0`` (the divergence term) the divergence is the central difference of the
  component along its own axis; for the per-mode system to be exact the component normal to a
  face is mirrored *oddly* there (``g·n = 0`` half a voxel outside the face: "free slip" of the
  correction ``g``, i.e. ``f·n = u_model·n`` at the box), the tangential components evenly. Each
  component then has its own basis (DST-II along its own axis, DCT-II along the others), the
  divergence maps all three onto the DCT-II basis, and each mode is a 3 × 3 system
  ``diag(1 + α + βλ_c) + γ s sᵀ`` (``s_a = sin(π k_a/N_a)/h_a``), solved exactly by
  Sherman–Morrison.
* With a spatial ``τ`` (the registration's confidence map) the operator has variable
  coefficients: preconditioned CG on the SPD operator, the preconditioner being the exact
  constant-coefficient spectral solve with ``α`` replaced by ``α · q₁₀(τ²)``, the 10th
  percentile of τ² (on a τ = 1 ball in a τ = 0.1 box it needs no more CG iterations than
  ``α · mean(τ²)`` at small α and fewer at large α; a shift at the low end of ``ατ²`` keeps
  the preconditioned spectrum above 1 with few outliers, the percentile rather than the
  minimum keeps a few τ ≈ 0 voxels from pulling it to zero). Any constant shift leaves a
  condition number of about ``(1 + α max τ²)/(1 + α min τ²)``, so the count grows slowly
  with α; the fusion benchmark (``benchmarks/bench_fusion.py``, part ``cg``) tables it on
  such a τ.

Transforms are pyfftw's multi-dimensional real-to-real FFTW plans (``pyfftw.FFTW`` with
``direction=['FFTW_REDFT10'] * 3``: ``pyfftw.builders.dct`` only offers 1-D transforms, and one
3-D r2r plan is faster than three 1-D passes), built once per (shape, spacing, dtype) and cached
in a :class:`SpectralBasis` (the last two are kept, like ``pyfftw.interfaces.cache``; pass
``basis=`` to hold one yourself). Without the divergence term the τ-constant solve is
``f = u_model + IDCT(T · DCT(u_dir − u_model))`` with ``T = α/(1 + α + βλ)`` (the FFTW
normalisation folded in, kept per (α, β)): the difference is written by one numba pass
(``voxlung.kernels.fusion``) straight into a component-first aligned buffer ``(3,) + shape``,
one batched in-place plan pair (``howmany = 3``) transforms it, and one pass adds ``u_model``
back; with ``alpha="auto"`` the α curve is built from the same DCT and the final solve only
needs the inverse transforms.

Layout, by role: :mod:`~voxlung.fusion.tikhonov` (the public :func:`fuse`: checks, α, the final
solve, :class:`FusionResult`), :mod:`~voxlung.fusion.spectral` (the exact per-wavenumber solve
and α curve, :class:`SpectralBasis`), :mod:`~voxlung.fusion.cg` (the τ-weighted CG and its α
curve), :mod:`~voxlung.fusion.alpha` (the rules: discrepancy, GCV, L-curve),
:mod:`~voxlung.fusion.operator` (the real-space operator, the reference of both solves). Its
test case with a known answer is :func:`voxlung.cases.fusion.make_fusion_case`.
"""

from __future__ import annotations

from voxlung.fusion.alpha import ALPHA_RULES
from voxlung.fusion.operator import fusion_operator
from voxlung.fusion.spectral import SpectralBasis, spectral_basis
from voxlung.fusion.tikhonov import FusionResult, fuse

__all__ = ["fuse", "FusionResult", "SpectralBasis", "spectral_basis", "fusion_operator",

           "ALPHA_RULES"]
