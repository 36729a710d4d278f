"""Matrix-free geometric multigrid on the voxel hierarchy.

Level 0 is the fine :class:`~voxlung.mechanics.operator.ElasticityOperator`.
Each coarser level halves the number of voxels per axis (2× coarsening,
trilinear prolongation ``P``, restriction ``Pᵀ``). Coarse operators:

``"rediscretise"`` (default)
    Every coarse level is the hex8 operator on voxels of twice the size with
    the arithmetic mean of the 8 child moduli (empty children count 0, so a
    half-filled coarse voxel is half as stiff).
``"galerkin"``
    Level 1 is the exact Galerkin operator ``Pᵀ A₀ P``, applied matrix-free
    through the fine kernel (its diagonal is found by 2×2×2-colour probing).
    Deeper levels are rediscretised.

Measured (``benchmarks/bench_solver.py``, section ``coarse_operator``): at
random 1:10⁴ stiff inclusions (15 vs 15 iterations), on log-uniform random E in
[0.2, 80] kPa (13 vs 14) and on the phantom lungs (24 vs 25), Galerkin level 1
saves at most one CG iteration and costs 1.2–1.4× the time, so
rediscretisation is the default. What limits the iteration count on lung
shapes is geometry (coarse voxels that bridge thin gaps of the mask), not the
modulus contrast.

Coarse Dirichlet DOFs: a coarse DOF is fixed if any fine DOF within one fine
node of its position is fixed (never under-constrains a coarse level). The
coarsest level (≤ ``coarse_nodes`` nodes) is assembled and factorised
(SuperLU). Smoothing: Chebyshev polynomials in ``D⁻¹A`` (Jacobi-preconditioned)
of degree ``degree``, pre and post, on the interval
``[λ_max / smooth_ratio, λ_max]`` with ``λ_max`` from CG-Lanczos; the
V-cycle is symmetric, so it is a valid CG preconditioner. Degree 6 on
``[λ_max/30, λ_max]`` was chosen by measurement: degrees 3…12 cost about the same
time to rtol 1e-8 on the benchmark cube and the POPI lung, and degree 6 needs
~25 % fewer iterations than degree 3 (more robust when a problem is hard).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from voxlung.kernels import transfer as _t
from voxlung.mechanics.operator import ElasticityOperator

__all__ = ["GeometricMultigrid", "coarsen_E"]


def coarsen_E(E: np.ndarray) -> np.ndarray:
    """Arithmetic mean of the 8 children of each coarse voxel (missing children count 0)."""
    nz, ny, nx = E.shape
    pad = [(0, n % 2) for n in E.shape]
    Ep = np.pad(E, pad)
    return Ep.reshape((nz + 1) // 2, 2, (ny + 1) // 2, 2, (nx + 1) // 2, 2).mean(axis=(1, 3, 5))


def _coarsen_fixed(fixed: np.ndarray, coarse_shape) -> np.ndarray:
    grown = ndimage.maximum_filter(fixed, size=(3, 3, 3, 1), mode="constant", cval=False)
    out = np.zeros(tuple(coarse_shape) + (3,), dtype=bool)
    sub = grown[::2, ::2, ::2]
    out[:sub.shape[0], :sub.shape[1], :sub.shape[2]] = sub
    return out


class _GalerkinLevel:
    """``W_c Pᵀ A_f P W_c`` applied matrix-free through the finer operator."""

    def __init__(self, fine, free_c: np.ndarray):
        self.fine = fine
        self.free = free_c
        self.shape = free_c.shape
        self._xf = np.empty(fine.shape)
        self._yf = np.empty(fine.shape)
        self._diag = None

    def apply(self, x, out=None):
        if out is None:
            out = np.empty(self.shape)
        self._xf[...] = 0.0
        _t.prolong_add(x, self.free, self.fine.free, self._xf)
        self.fine.apply_masked(self._xf, self._yf)
        _t.restrict(self._yf, self.fine.free, self.free, out)
        return out

    apply_masked = apply

    def diagonal(self):
        if self._diag is None:
            d = np.zeros(self.shape)
            z = np.zeros(self.shape)
            y = np.empty(self.shape)
            for ck in range(2):
                for cj in range(2):
                    for ci in range(2):
                        for c in range(3):
                            z[...] = 0.0
                            z[ck::2, cj::2, ci::2, c] = 1.0
                            self.apply(z * self.free, y)
                            d[ck::2, cj::2, ci::2, c] = y[ck::2, cj::2, ci::2, c]
            self._diag = d * self.free
        return self._diag


@dataclass
class _Level:
    op: object               # .apply(x, out), .diagonal(), .free, .shape
    dinv: np.ndarray
    lmax: float
    r: np.ndarray
    d: np.ndarray
    t: np.ndarray
    x: np.ndarray | None     # coarse levels only (the finest writes into the caller's array)
    b: np.ndarray | None


class GeometricMultigrid:
    """V-cycle preconditioner on the voxel hierarchy.

    Parameters
    ----------
    op : ElasticityOperator
        Fine operator (kernel units).
    coarse : {"galerkin", "rediscretise"}
        Coarse operator at level 1 (see module docstring).
    degree : int
        Chebyshev smoothing degree (pre and post).
    smooth_ratio : float
        Chebyshev interval ``[λ_max/smooth_ratio, λ_max]``.
    coarse_nodes : int
        Assemble and factorise once a level has at most this many nodes.
    max_levels : int
    """

    def __init__(self, op: ElasticityOperator, *, coarse: str = "rediscretise", degree: int = 6,
                 smooth_ratio: float = 30.0, coarse_nodes: int = 3000, max_levels: int = 12):
        if coarse not in ("galerkin", "rediscretise"):
            raise ValueError(f"coarse must be 'galerkin' or 'rediscretise', got {coarse!r}")
        self.coarse = coarse
        self.degree = int(degree)
        self.smooth_ratio = float(smooth_ratio)
        self.levels: list[_Level] = []
        ops = [op]
        cur = op
        while len(ops) < max_levels and int(np.prod(cur.node_shape)) > coarse_nodes and \
                min(cur.E.shape) >= 2:
            cshape = _t.coarse_node_shape(cur.node_shape)
            Ec = coarsen_E(cur.E)
            fixed_c = _coarsen_fixed(cur.fixed, cshape)
            springs_c = None
            if cur.springs is not None:
                springs_c = np.zeros(tuple(cshape) + (3,))
                ones = np.ones(cur.shape, dtype=np.uint8)
                _t.restrict(cur.springs, ones, np.ones(springs_c.shape, np.uint8), springs_c)
            nxt = ElasticityOperator(Ec, cur.spacing * 2.0, cur.nu, fixed=fixed_c,
                                     springs=springs_c, integration=cur.integration)
            if len(ops) == 1 and coarse == "galerkin":
                ops.append(_GalerkinLevel(cur, nxt.free))
                ops[-1]._redisc = nxt  # geometry for the next coarsening
            else:
                ops.append(nxt)
            cur = nxt
        self._ops = ops
        for i, lvl_op in enumerate(ops[:-1]):
            self.levels.append(self._make_level(lvl_op, finest=(i == 0)))
        self._setup_coarsest(cur if not isinstance(ops[-1], _GalerkinLevel) else ops[-1])

    # --------------------------------------------------------------- setup
    def _make_level(self, op, *, finest: bool = False) -> _Level:
        diag = op.diagonal()
        dinv = np.zeros_like(diag)
        np.divide(1.0, diag, out=dinv, where=diag > 0)
        if hasattr(op, "_diag"):
            op._diag = None  # the operator recomputes it on demand; keep only D⁻¹
        del diag
        lmax = self._lambda_max(op, dinv)
        s = op.shape
        # the finest level smooths into the caller's output and reads the caller's rhs
        xb = (None, None) if finest else (np.zeros(s), np.zeros(s))
        return _Level(op, dinv, lmax, np.zeros(s), np.zeros(s), np.zeros(s), *xb)

    @staticmethod
    def _lambda_max(op, dinv, iters: int = 15) -> float:
        """Largest eigenvalue of ``D⁻¹A`` (× 1.05) from the Lanczos tridiagonal matrix of
        ``iters`` Jacobi-preconditioned CG steps on a random right-hand side.

        CG-Lanczos finds the extreme eigenvalue far faster than power iteration; an
        under-estimate would make the Chebyshev smoother amplify the top of the spectrum.
        """
        rng = np.random.default_rng(0)
        r = rng.standard_normal(op.shape)
        r *= op.free
        z = dinv * r
        p = z.copy()
        q = np.empty(op.shape)
        rz = float(np.vdot(r, z))
        alphas, betas = [], []
        for _ in range(iters):
            if rz <= 0.0:
                break
            op.apply_masked(p, q)
            pq = float(np.vdot(p, q))
            if pq <= 0.0:
                break
            alpha = rz / pq
            r -= alpha * q
            np.multiply(dinv, r, out=z)
            rz_new = float(np.vdot(r, z))
            alphas.append(alpha)
            betas.append(rz_new / rz)
            rz = rz_new
            p *= betas[-1]
            p += z
        if not alphas:
            return 1.0
        k = len(alphas)
        T = np.zeros((k, k))
        for m in range(k):
            T[m, m] = 1.0 / alphas[m] + (betas[m - 1] / alphas[m - 1] if m > 0 else 0.0)
            if m + 1 < k:
                T[m, m + 1] = T[m + 1, m] = np.sqrt(betas[m]) / alphas[m]
        return 1.05 * float(np.linalg.eigvalsh(T).max())

    def _setup_coarsest(self, op) -> None:
        if isinstance(op, _GalerkinLevel):
            # assemble the Galerkin operator by probing is expensive; use its rediscretised twin
            op = op._redisc
        self._coarse_op = op
        A, nodes = op.assemble(compress=True)
        A = sp.csc_matrix(A)
        self._coarse_nodes = nodes
        self._coarse_free = op.free.reshape(-1, 3)[nodes].ravel().astype(bool)
        self._coarse_lu = spla.splu(A)
        self._coarse_shape = op.shape

    @property
    def n_levels(self) -> int:
        return len(self.levels) + 1

    def describe(self) -> list[dict]:
        out = []
        for i, op in enumerate(self._ops):
            kind = "galerkin" if isinstance(op, _GalerkinLevel) else "hex8"
            if i == len(self._ops) - 1:
                kind += "+direct"
            out.append({"level": i, "nodes": int(np.prod(op.shape[:3])),
                        "free_dofs": int(op.free.sum()), "operator": kind})
        return out

    # --------------------------------------------------------------- cycle
    def _smooth(self, L: _Level, x: np.ndarray, b: np.ndarray, zero_guess: bool) -> None:
        """Chebyshev smoothing of ``A x = b`` in place (Saad's three-term recurrence)."""
        lmax = L.lmax
        lmin = lmax / self.smooth_ratio
        theta = 0.5 * (lmax + lmin)
        delta = 0.5 * (lmax - lmin)
        sigma = theta / delta
        rho = 1.0 / sigma
        r, d, t = L.r, L.d, L.t
        if zero_guess:
            r[...] = b
        else:
            L.op.apply_masked(x, t)
            np.subtract(b, t, out=r)
        np.multiply(L.dinv, r, out=d)
        d /= theta
        for it in range(self.degree):
            x += d
            if it == self.degree - 1:
                break
            L.op.apply_masked(d, t)
            r -= t
            rho_new = 1.0 / (2.0 * sigma - rho)
            d *= rho_new * rho
            d += (2.0 * rho_new / delta) * (L.dinv * r)
            rho = rho_new

    def _coarse_solve(self, b: np.ndarray, out: np.ndarray) -> None:
        bv = b.reshape(-1, 3)[self._coarse_nodes].ravel()
        bv = np.where(self._coarse_free, bv, 0.0)
        xv = self._coarse_lu.solve(bv)
        xv = np.where(self._coarse_free, xv, 0.0)
        out[...] = 0.0
        out.reshape(-1, 3)[self._coarse_nodes] = xv.reshape(-1, 3)

    def vcycle(self, b: np.ndarray, out: np.ndarray | None = None, level: int = 0) -> np.ndarray:
        """One V-cycle for ``A x = b`` from ``x = 0`` at ``level``."""
        if level == len(self.levels):
            if out is None:
                out = np.empty(self._coarse_shape)
            self._coarse_solve(b, out)
            return out
        L = self.levels[level]
        x = L.x if out is None else out
        x[...] = 0.0
        self._smooth(L, x, b, zero_guess=True)
        nxt_op = self._ops[level + 1]
        nxt_free = nxt_op.free
        bc = (self.levels[level + 1].b if level + 1 < len(self.levels)
              else np.empty(nxt_op.shape))
        L.op.apply_masked(x, L.t)
        np.subtract(b, L.t, out=L.r)
        _t.restrict(L.r, L.op.free, nxt_free, bc)
        xc = self.vcycle(bc, None, level + 1)
        _t.prolong_add(xc, nxt_free, L.op.free, x)
        self._smooth(L, x, b, zero_guess=False)
        return x

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Preconditioner ``out = M⁻¹ r`` (one V-cycle), nodal shape."""
        return self.vcycle(r.reshape(self._ops[0].shape), out.reshape(self._ops[0].shape), 0)

    def __call__(self, r: np.ndarray) -> np.ndarray:
        """Preconditioner ``z = M⁻¹ r`` (a new array, nodal shape)."""
        r = np.asarray(r).reshape(self._ops[0].shape)
        return self.apply(r, np.empty_like(r))
