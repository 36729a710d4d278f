"""The uncertainty of E*: the Laplace approximation around the MAP estimate.

The estimate minimises ``½ Σ w |u(e^θ) − d|² + β R(θ)`` over ``θ = log E``
(:func:`~voxlung.inverse.estimate_modulus`). Read as a negative log posterior it says:

- **noise**: Gaussian, independent per displacement component, variance ``σ² / w_v`` at voxel
  ``v`` (σ in mm: ``noise_mm`` when given; else the σ the ``"auto"`` weight rule used,
  ``σ = s √β`` with ``s`` = :data:`~voxlung.inverse.regularise.PRIOR_LOG_JUMP`; else the
  larger of the target's noise level and the fit's RMS per component, ``rms / √3``);
- **prior**: Gaussian on the parameters ``m`` (``θ = P m``, ``P`` the piecewise-constant map of
  the stage: voxels, blocks or regions) with the precision ::

      Γ_pr⁻¹ = (β / σ²) Pᵀ L P  +  Pᵀ P / (n_vox · s_mean²)

  ``L`` the Hessian of ``R`` at θ*: the weighted graph Laplacian of the face-neighbour pairs
  (H¹: the pair weights; TV: ``w ε² / (Δθ² + ε²)^{3/2}``), and the mass term ``PᵀP`` (voxels per
  parameter) that makes it invertible: it gives the mean of log E over the mask a prior
  standard deviation ``s_mean`` (``prior_mean_sd``, default 1: the loads, not the prior, fix
  the scale of E).

The posterior is then approximated by a Gaussian around θ* with the Gauss–Newton Hessian of
the misfit, ``H = Pᵀ Jᵀ W J P / σ²`` (``J = ∂u/∂θ``; each product one tangent and one adjoint
linear solve with the objective's operator and preconditioner,
:meth:`~voxlung.inverse.objective.ModulusObjective.gn_hessian_product`). The generalised
eigenproblem ``H v = λ Γ_pr⁻¹ v`` (the prior-preconditioned Hessian) is solved to rank ``r`` by
a randomised double-pass eigensolver (``r + oversampling`` random directions, Halko, Martinsson
& Tropp 2011; the prior-weighted variant as in hIPPYlib), ``2 (r + oversampling)`` Hessian
products in all; with ``Vᵀ Γ_pr⁻¹ V = I`` ::

    Γ_post ≈ Γ_pr − V D Vᵀ,    D = diag(λ / (1 + λ))

(Sherman–Morrison–Woodbury), the per-parameter variance ``diag(Γ_pr) − Σ_i D_i V_i²`` and the
model resolution matrix ``R = Γ_post H ≈ V D Vᵀ Γ_pr⁻¹`` (its column ``j``: how a unit change of
parameter ``j`` is smeared by the estimate; no solves). ``diag(Γ_pr)`` is exact (a dense
Cholesky inverse) up to :data:`EXACT_DIAG_MAX` parameters, and beyond that the prior's 32
smallest-eigenvalue modes exactly plus a Hutchinson probing estimate of the rest
(:attr:`Posterior.diag_method` says which). Eigenvalues ``λ ≪ 1`` are directions the data do
not inform; ``Σ λ / (1 + λ)`` (the trace of ``R``) counts the parameters the data determine.

The approximation is local and linearised: parameters at their bounds, or a misfit far from
its noise level, make it optimistic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, ndimage, sparse, stats
from scipy.sparse import linalg as splinalg

from voxlung.errors import InputError
from voxlung.inverse.objective import make_objective
from voxlung.inverse.regularise import PRIOR_LOG_JUMP, neighbour_pairs
from voxlung.inverse.stages import block_groups, region_groups

__all__ = ["inclusion_regions", "inclusion_intervals", "SHELL_MM",
           "Posterior", "posterior", "lowrank_posterior", "laplace_prior_precision",
           "RankError", "PriorVarianceError", "ResolutionPointError", "EXACT_DIAG_MAX",
           "MAX_MEMORY_BYTES", "NONIDENTIFIABLE_SD_RATIO", "NONIDENTIFIABLE_RESOLUTION",
           "parameter_count", "check_request", "not_identifiable", "identifiability_summary",
           "RESOLUTION_SCALE_MM", "NONIDENTIFIABLE_SCALE_RESOLUTION", "region_interval",
           "BOUND_SD_RATIO", "BOUND_RULE"]

#: parameters up to which diag(Γ_pr) is computed exactly (dense Cholesky inverse)
EXACT_DIAG_MAX = 3000
#: the memory the eigensolver's blocks may take before :class:`RankError` (bytes)
MAX_MEMORY_BYTES = 2 * 1024 ** 3
#: the rule "E is not identifiable here" (:func:`not_identifiable`): the data shrink the
#: prior's sd of log E by less than 10 %: posterior sd ≥ NONIDENTIFIABLE_SD_RATIO × prior sd
NONIDENTIFIABLE_SD_RATIO = 0.9
#: ... or the diagonal of the model resolution matrix (the share of the estimate at a
#: parameter that its own true value determines, 0..1) is below NONIDENTIFIABLE_RESOLUTION
NONIDENTIFIABLE_RESOLUTION = 0.1
#: On a grid the resolution rule is judged at a scale, not per parameter (whose diagonal of R
#: is small on every voxel under a smoothing prior, whatever the data): the response of the
#: estimate at a voxel to a unit change of log E over a box about RESOLUTION_SCALE_MM wide
#: around it (:meth:`Posterior.scale_resolution`; the share of a ~20 mm inclusion's log
#: contrast the estimate recovers there) ...
RESOLUTION_SCALE_MM = 20.0
#: ... below NONIDENTIFIABLE_SCALE_RESOLUTION (less than half of it recovered) is "not
#: identifiable at that scale"
NONIDENTIFIABLE_SCALE_RESOLUTION = 0.5
#: the "bounded below only" rule of a region's log contrast (:func:`region_interval`): the data
#: leave the contrast open when they shrink the prior's sd of the region's log contrast by less
#: than 10 %: posterior sd >= BOUND_SD_RATIO x prior sd of the same linear functional
BOUND_SD_RATIO = 0.9
BOUND_RULE = (f"the log contrast c = mean log E inside - mean log E outside: if its posterior "
              f"sd >= {BOUND_SD_RATIO} x its prior sd the data do not bound it (the interval "
              "is the prior's); then a stiffer-than-surroundings estimate (c* > 0) is "
              "'bounded below only' (the fit found it stiffer; how much stiffer the data "
              "cannot tell: a stiff region barely moves whatever its E), a softer one "
              "'bounded above only'; else 'bounded' (the data fix both ends)")
#: probes of the Hutchinson estimate of diag(Γ_pr) above EXACT_DIAG_MAX, and deflated modes
_N_PROBES, _N_DEFLATE = 100, 32


class RankError(InputError):
    """The requested rank does not fit the problem: larger than the parameter count, below 1,
    or blocks larger than the memory allowed."""


class PriorVarianceError(InputError):
    """The prior has a zero, negative or non-finite variance (or precision)."""


class ResolutionPointError(InputError):
    """A point-spread point outside the grid or outside the estimated mask."""


# ====================================================================== the posterior
@dataclass(frozen=True, eq=False)
class Posterior:
    """The Laplace approximation of the posterior of ``m = log E`` (see the module notes).

    Attributes
    ----------
    m_map : ndarray ``(p,)``
        The MAP estimate per parameter, log(Pa).
    eigenvalues : ndarray ``(r,)``
        The largest eigenvalues of the prior-preconditioned Gauss–Newton Hessian, descending.
    eigenvectors : ndarray ``(p, r)``
        Their eigenvectors ``V``, ``Vᵀ Γ_pr⁻¹ V = I``.
    prior_precision : sparse ``(p, p)``
        ``Γ_pr⁻¹``.
    prior_var : ndarray ``(p,)``
        ``diag(Γ_pr)``, (log Pa)².
    diag_method : str
        How ``prior_var`` was found (``"exact"`` or ``"deflated-probing"``).
    n_hessian_products : int
        Gauss–Newton Hessian products made (each two linear solves in the mechanics case).
    oversampling : int
    groups : ndarray ``(n_vox,)`` of int, optional
        The parameter of each mask voxel (``np.flatnonzero(mask)`` order).
    mask : ndarray ``grid.shape`` of bool, optional
    grid : VoxelGrid, optional
    info : dict
        The noise model, the prior and the solves (for :meth:`as_dict`).
    """

    m_map: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray = field(repr=False)
    prior_precision: sparse.spmatrix = field(repr=False)
    prior_var: np.ndarray = field(repr=False)
    diag_method: str
    n_hessian_products: int
    oversampling: int
    groups: np.ndarray | None = field(default=None, repr=False)
    mask: np.ndarray | None = field(default=None, repr=False)
    grid: object = field(default=None, repr=False)
    info: dict = field(default_factory=dict)

    @property
    def rank(self) -> int:
        return int(self.eigenvalues.size)

    @property
    def variance(self) -> np.ndarray:
        """Posterior variance per parameter ``(p,)``, (log Pa)²."""
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        v = self.prior_var - (self.eigenvectors ** 2) @ d
        return np.maximum(v, 1e-300)

    @property
    def std(self) -> np.ndarray:
        """Posterior standard deviation of log E per parameter ``(p,)``."""
        return np.sqrt(self.variance)

    @property
    def std_logE(self) -> np.ndarray:
        """Posterior standard deviation of log E, ``grid.shape``; NaN outside the mask
        (``(p,)`` per parameter when the posterior has no grid)."""
        return self._on_grid(self.std)

    @property
    def prior_std(self) -> np.ndarray:
        """Prior standard deviation of log E per parameter ``(p,)``."""
        return np.sqrt(self.prior_var)

    @property
    def resolution(self) -> np.ndarray:
        """Diagonal of the model resolution matrix ``R ≈ V D Vᵀ Γ_pr⁻¹`` per parameter ``(p,)``,
        0..1: how much of the estimate at a parameter its own true value determines (1: the
        data fix it alone; 0: the prior does). Sums to :attr:`data_determined`."""
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        V = self.eigenvectors
        QV = np.asarray(self.prior_precision @ V)
        return np.clip(np.sum(V * QV * d[None, :], axis=1), 0.0, 1.0)

    def scale_resolution(self, scale_mm: float = RESOLUTION_SCALE_MM) -> np.ndarray:
        """The estimate's response at each parameter to a unit change of log E over a box
        about ``scale_mm`` wide around it: ``Σ_k R_jk`` over the parameters ``k`` of the
        mask voxels in the box (a parameter counted by the share of its voxels inside), per
        parameter ``(p,)`` (the mean over its voxels), dimensionless. 1: a change of that
        size is recovered in full; 0: not seen. Needs the grid (without one: the diagonal,
        :attr:`resolution`). Costs ``r`` box filters of the grid (``r`` the rank), no solves.

        The box has ``2 round(scale / (2 h)) + 1`` voxels along an axis of spacing ``h``
        (at least 1): 25 mm at 5 mm voxels for the default 20 mm.
        """
        if self.mask is None or self.grid is None or self.rank == 0:
            return self.resolution
        from scipy import ndimage

        h = np.asarray(self.grid.spacing, float)[::-1]  # array axes (k, j, i)
        size = tuple(int(2 * round(float(scale_mm) / (2.0 * hi)) + 1) for hi in h)
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        W = np.asarray(self.prior_precision @ self.eigenvectors)  # (p, r): (Vᵀ Γ_pr⁻¹)ᵀ
        count = np.bincount(self.groups, minlength=self.m_map.size).astype(float)
        per_voxel = 1.0 / np.maximum(count[self.groups], 1.0)
        vol = float(np.prod(size))
        g = self.groups
        acc = np.zeros(g.size)
        img = np.zeros(self.mask.shape)
        for i in range(self.rank):
            img[self.mask] = W[g, i] * per_voxel  # R's row weights spread over the voxels
            box = ndimage.uniform_filter(img, size=size, mode="constant") * vol
            acc += d[i] * self.eigenvectors[g, i] * box[self.mask]
        return np.bincount(g, weights=acc, minlength=self.m_map.size) / np.maximum(count, 1.0)

    @property
    def data_determined(self) -> float:
        """``Σ λ / (1 + λ)``: the trace of the resolution matrix, the number of parameter
        combinations the data determine (of ``p``)."""
        return float(np.sum(self.eigenvalues / (1.0 + self.eigenvalues)))

    def interval_log(self, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
        """Central credible interval of log E per parameter, ``(lo, hi)`` each ``(p,)``."""
        z = _z(level)
        s = self.std
        return self.m_map - z * s, self.m_map + z * s

    def interval(self, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
        """Central credible interval of E, ``(lo, hi)`` Pa maps of ``grid.shape`` (NaN
        outside the mask; ``(p,)`` when the posterior has no grid). ``level`` in (0, 1)."""
        lo, hi = self.interval_log(level)
        return self._on_grid(np.exp(lo)), self._on_grid(np.exp(hi))

    def covariance_apply(self, x) -> np.ndarray:
        """``Γ_post x`` for ``x`` of shape ``(p,)`` or ``(p, k)`` (a sparse solve and the
        low-rank update)."""
        x = np.asarray(x, dtype=np.float64)
        lu = splinalg.splu(sparse.csc_matrix(self.prior_precision))
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        V = self.eigenvectors
        upd = V @ (d[:, None] * (V.T @ x.reshape(x.shape[0], -1)))
        return lu.solve(x.reshape(x.shape[0], -1)).reshape(x.shape) - upd.reshape(x.shape)

    def weights_of(self, region) -> np.ndarray:
        """The weights ``w`` ``(p,)`` of the mean of log E over the mask voxels of ``region``
        (bool ``grid.shape``): ``wᵀ m`` is that mean (a parameter counted by its voxels in
        the region). Raises :class:`InputError` when the region holds no mask voxel."""
        if self.mask is None:
            raise InputError("weights_of needs a posterior on a grid")
        sel = np.asarray(region, bool)
        if sel.shape != self.mask.shape:
            raise InputError(f"region shape {sel.shape} is not the grid's {self.mask.shape}")
        sel = sel[self.mask]
        if not sel.any():
            raise InputError("the region holds no voxel of the estimated mask")
        return np.bincount(self.groups[sel], minlength=self.m_map.size) / float(sel.sum())

    def linear_variance(self, w) -> tuple[float, float]:
        """Posterior and prior variance of the linear functional ``wᵀ m`` ((log Pa)²):
        ``wᵀ Γ_pr w − Σ_i D_i (V_iᵀ w)²`` and ``wᵀ Γ_pr w`` (one sparse solve).

        Parameters
        ----------
        w : ndarray ``(p,)``
            E.g. :meth:`weights_of` (a region's mean of log E) or a difference of two
            (a log contrast).
        """
        w = np.asarray(w, dtype=np.float64).ravel()
        if w.size != self.m_map.size or not np.all(np.isfinite(w)):
            raise InputError(f"w must be {self.m_map.size} finite weights, got {w.size}")
        lu = splinalg.splu(sparse.csc_matrix(self.prior_precision))
        prior = float(w @ lu.solve(w))
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        post = prior - float(np.sum(d * (self.eigenvectors.T @ w) ** 2))
        return max(post, 0.0), prior

    def parameter_of(self, *, voxel=None, world_mm=None, parameter=None) -> int:
        """The parameter index of a voxel ``(k, j, i)`` (array order), of a world point
        ``(x, y, z)`` mm (LPS, nearest voxel) or given directly.

        Raises
        ------
        ResolutionPointError
            The point is outside the grid or the mask, or the index out of range.
        """
        if sum(a is not None for a in (voxel, world_mm, parameter)) != 1:
            raise ResolutionPointError("give exactly one of voxel=, world_mm=, parameter=")
        p = self.m_map.size
        if parameter is not None:
            j = int(parameter)
            if not 0 <= j < p:
                raise ResolutionPointError(f"parameter {parameter} is not in [0, {p})")
            return j
        if self.mask is None:
            raise ResolutionPointError("this posterior has no grid: give parameter=")
        if world_mm is not None:
            ijk = np.rint(self.grid.index_from_world(np.asarray(world_mm, float)))
            voxel = tuple(int(v) for v in ijk[::-1])
        voxel = tuple(int(v) for v in voxel)
        if len(voxel) != 3 or any(not 0 <= v < n for v, n in zip(voxel, self.mask.shape,
                                                                 strict=True)):
            raise ResolutionPointError(f"point {voxel} (voxel k, j, i) is outside the grid "
                                       f"{self.mask.shape}")
        if not self.mask[voxel]:
            raise ResolutionPointError(f"voxel {voxel} is outside the estimated mask: E has "
                                       "no uncertainty there; choose a point inside the lungs")
        order = np.cumsum(self.mask.ravel()) - 1
        return int(self.groups[order[np.ravel_multi_index(voxel, self.mask.shape)]])

    def point_spread(self, voxel=None, *, world_mm=None, parameter=None) -> np.ndarray:
        """Column ``j`` of the model resolution matrix ``R ≈ V D Vᵀ Γ_pr⁻¹``: the change of
        the estimate (log E) caused by a unit change of log E at parameter ``j``; ``grid.shape``
        (NaN outside the mask; ``(p,)`` without a grid). A well-resolved point gives a spike
        near 1; a smeared one a low, wide blob. See :meth:`parameter_of` for the point."""
        j = self.parameter_of(voxel=voxel, world_mm=world_mm, parameter=parameter)
        e = np.zeros(self.m_map.size)
        e[j] = 1.0
        d = self.eigenvalues / (1.0 + self.eigenvalues)
        V = self.eigenvectors
        col = V @ (d * (V.T @ (self.prior_precision @ e)))
        return self._on_grid(col)

    def on_grid(self, values) -> np.ndarray:
        """Per-parameter ``values`` ``(p,)`` as a ``grid.shape`` map, NaN outside the mask."""
        return self._on_grid(values)

    def _on_grid(self, values) -> np.ndarray:
        if self.mask is None:
            return np.asarray(values)
        out = np.full(self.mask.shape, np.nan)
        out[self.mask] = np.asarray(values)[self.groups]
        return out

    def as_dict(self) -> dict:
        """JSON-ready summary: eigenvalues, solves, the noise and prior models, the posterior
        sd of log E (quantiles over the parameters) and the data-determined count."""
        q = np.quantile(self.std, [0.0, 0.05, 0.5, 0.95, 1.0])
        lam = self.eigenvalues
        return {"rank": self.rank, "oversampling": int(self.oversampling),
                "n_parameters": int(self.m_map.size),
                "eigenvalues": [float(v) for v in lam],
                "n_hessian_products": int(self.n_hessian_products),
                "data_determined": self.data_determined,
                "truncation_eigenvalue": float(lam[-1]) if lam.size else None,
                "truncation_note": "the rank captures the data's information when the last "
                                   "eigenvalue is well below 1",
                "rank_captures_data": bool(lam.size == 0 or lam[-1] < 1.0),
                "std_logE_quantiles": dict(zip(("min", "p05", "median", "p95", "max"),
                                               (float(v) for v in q), strict=True)),
                "resolution_trace": float(np.sum(self.resolution)),
                "not_identifiable_rule": _rule(self),
                "not_identifiable_parameter_fraction": float(np.mean(not_identifiable(self))),
                "unconstrained_parameter_fraction": float(np.mean(
                    self.std >= NONIDENTIFIABLE_SD_RATIO * self.prior_std)),
                "unresolved_parameter_fraction": float(np.mean(_unresolved(self))),
                "diag_method": self.diag_method, **_jsonable(self.info)}


_RULE = (f"posterior sd of log E >= {NONIDENTIFIABLE_SD_RATIO} x prior sd, or model "
         f"resolution (diagonal of R) < {NONIDENTIFIABLE_RESOLUTION}")
_GRID_RULE = (f"posterior sd of log E >= {NONIDENTIFIABLE_SD_RATIO} x prior sd, or a change "
              f"of log E over a box ~{RESOLUTION_SCALE_MM:g} mm wide recovered at less than "
              f"{NONIDENTIFIABLE_SCALE_RESOLUTION} (the row of R summed over the box)")


def _rule(post: Posterior) -> str:
    return _RULE if post.mask is None or post.grid is None else _GRID_RULE


def _unresolved(post: Posterior) -> np.ndarray:
    """Per parameter: the resolution part of :func:`not_identifiable`."""
    if post.mask is None or post.grid is None:
        return post.resolution < NONIDENTIFIABLE_RESOLUTION
    return post.scale_resolution() < NONIDENTIFIABLE_SCALE_RESOLUTION


def not_identifiable(post: Posterior) -> np.ndarray:
    """Per parameter ``(p,)`` of bool: E is not identifiable there — the data shrink the
    prior's sd by less than ``1 − NONIDENTIFIABLE_SD_RATIO``, or the data do not resolve it:
    on a grid, a change of log E over a box about :data:`RESOLUTION_SCALE_MM` wide is
    recovered at less than :data:`NONIDENTIFIABLE_SCALE_RESOLUTION`
    (:meth:`Posterior.scale_resolution`); without a grid, the diagonal of R is below
    :data:`NONIDENTIFIABLE_RESOLUTION`."""
    return ((post.std >= NONIDENTIFIABLE_SD_RATIO * post.prior_std) | _unresolved(post))


def identifiability_summary(post: Posterior, regions: dict | None = None) -> dict:
    """The fraction of lung voxels where E is not identifiable (:func:`not_identifiable`),
    over the mask and per region.

    Parameters
    ----------
    post : Posterior
        With a grid (``mask``, ``groups``).
    regions : dict, optional
        name → ``grid.shape`` bool (e.g. lung and third); voxels outside the mask ignored.

    Returns
    -------
    dict
        ``rule``, ``fraction`` (of the mask's voxels), ``voxels``, ``by_region``: name →
        ``fraction``, ``voxels``, ``std_logE_median``, ``resolution_median``.
    """
    if post.mask is None:
        raise InputError("identifiability_summary needs a posterior on a grid")
    unres = _unresolved(post)
    bad = ((post.std >= NONIDENTIFIABLE_SD_RATIO * post.prior_std) | unres)[post.groups]
    sd, res = post.std[post.groups], post.resolution[post.groups]
    scale_res = post.scale_resolution()[post.groups]
    loose = sd >= NONIDENTIFIABLE_SD_RATIO * post.prior_std[post.groups]
    blurred = unres[post.groups]
    out = {"rule": _rule(post), "fraction": float(np.mean(bad)), "voxels": int(bad.size),
           "unconstrained_fraction": float(np.mean(loose)),
           "unresolved_fraction": float(np.mean(blurred)),
           "resolution_scale_mm": RESOLUTION_SCALE_MM,
           "note": "the diagonal of R (E_resolution) is per parameter: on voxels under a "
                   "smoothing prior it is small everywhere (the estimate at a voxel is a "
                   "local average), so resolution is judged at a scale: the estimate's "
                   "response to a change over a box about resolution_scale_mm wide; "
                   "unconstrained_fraction counts where the data do not shrink the prior's sd",
           "by_region": {}}
    for name, reg in (regions or {}).items():
        sel = np.asarray(reg, bool)[post.mask]
        if not sel.any():
            continue
        out["by_region"][name] = {"fraction": float(np.mean(bad[sel])), "voxels": int(sel.sum()),
                                  "unconstrained_fraction": float(np.mean(loose[sel])),
                                  "unresolved_fraction": float(np.mean(blurred[sel])),
                                  "std_logE_median": float(np.median(sd[sel])),
                                  "resolution_median": float(np.median(res[sel])),
                                  "scale_resolution_median": float(np.median(
                                      scale_res[sel]))}
    return out


def region_interval(post: Posterior, inside, outside=None, *, level: float = 0.9) -> dict:
    """The posterior of a region's mean log E and of its log contrast with its surroundings,
    and whether the data bound the contrast (the rule :data:`BOUND_RULE`).

    Parameters
    ----------
    post : Posterior
        On a grid.
    inside : bool ndarray ``grid.shape``
        The region (e.g. an inclusion's ball ∩ the lungs).
    outside : bool ndarray ``grid.shape``, optional
        What it is compared with (e.g. a shell around it); default the rest of the mask.
    level : float
        Of the central credible intervals, in (0, 1).

    Returns
    -------
    dict
        ``mean_logE`` (MAP of the region's mean of log E, log Pa), ``mean_sd``,
        ``mean_prior_sd``, ``mean_E_interval_pa`` (``[lo, hi]`` of exp(mean log E), Pa);
        ``contrast`` (``exp(c*)``, the MAP's geometric-mean contrast), ``contrast_sd_log``,
        ``contrast_prior_sd_log``, ``sd_ratio`` (posterior over prior sd of ``c``),
        ``contrast_interval`` (``[lo, hi]`` of ``exp(c)``), ``bound``: ``"bounded"``,
        ``"bounded below only"``, ``"bounded above only"``; ``level``, ``rule``.
    """
    z = _z(level)
    w_in = post.weights_of(inside)
    out = ~np.asarray(inside, bool) if outside is None else np.asarray(outside, bool)
    w = w_in - post.weights_of(out)
    m_mean = float(w_in @ post.m_map)
    v_mean, v_mean_pr = post.linear_variance(w_in)
    c = float(w @ post.m_map)
    v, v_pr = post.linear_variance(w)
    sd, sd_pr = np.sqrt(v), np.sqrt(v_pr)
    ratio = float(sd / sd_pr) if sd_pr > 0 else 1.0
    if ratio < BOUND_SD_RATIO:
        bound = "bounded"
    else:
        bound = "bounded below only" if c > 0 else "bounded above only"
    return {"level": float(level), "mean_logE": m_mean, "mean_sd": float(np.sqrt(v_mean)),
            "mean_prior_sd": float(np.sqrt(v_mean_pr)),
            "mean_E_interval_pa": [float(np.exp(m_mean - z * np.sqrt(v_mean))),
                                   float(np.exp(m_mean + z * np.sqrt(v_mean)))],
            "contrast": float(np.exp(c)), "contrast_sd_log": float(sd),
            "contrast_prior_sd_log": float(sd_pr), "sd_ratio": ratio,
            "contrast_interval": [float(np.exp(c - z * sd)), float(np.exp(c + z * sd))],
            "bound": bound, "rule": BOUND_RULE}


def _z(level) -> float:
    if not (np.isfinite(level) and 0 < level < 1):
        raise InputError(f"level must be in (0, 1), got {level!r}")
    return float(stats.norm.ppf(0.5 + 0.5 * level))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


# ====================================================================== the prior
def laplace_prior_precision(groups, pairs, n_params: int, *, coupling: float,
                            prior_mean_sd: float = 1.0, pair_weights=None) -> sparse.csr_matrix:
    """``Γ_pr⁻¹ = c Pᵀ L P + Pᵀ P / (n_vox s_mean²)`` on the parameters (module notes).

    Parameters
    ----------
    groups : ndarray ``(n_vox,)`` of int
        The parameter of each mask voxel.
    pairs : (i, j, w)
        Face-neighbour voxel pairs and weights
        (:func:`~voxlung.inverse.regularise.neighbour_pairs`).
    n_params : int
    coupling : float
        ``c = β / σ²`` (1/mm² · mm² = dimensionless), ≥ 0.
    prior_mean_sd : float
        ``s_mean`` > 0, the prior sd of the mean of log E over the mask.
    pair_weights : ndarray, optional
        Weights replacing ``w`` (the TV regulariser's Hessian at θ*).

    Raises
    ------
    PriorVarianceError
        ``coupling`` < 0 or ``prior_mean_sd`` ≤ 0 or either not finite.
    """
    if not (np.isfinite(coupling) and coupling >= 0):
        raise PriorVarianceError(f"the prior's coupling beta/sigma^2 must be finite and >= 0, "
                                 f"got {coupling!r}: check reg_weight and noise_mm")
    if not (np.isfinite(prior_mean_sd) and prior_mean_sd > 0):
        raise PriorVarianceError(f"prior_mean_sd must be > 0 (log E), got {prior_mean_sd!r}: "
                                 "a zero or negative prior variance has no Gaussian")
    groups = np.asarray(groups, dtype=np.int64)
    n_vox = groups.size
    i, j, w = pairs
    w = np.asarray(w if pair_weights is None else pair_weights, dtype=np.float64)
    gi, gj = groups[i], groups[j]
    off = gi != gj  # pairs inside one parameter do not couple it
    gi, gj, w = gi[off], gj[off], w[off]
    A = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([gi, gj]),
                                                    np.concatenate([gj, gi]))),
                          shape=(n_params, n_params)).tocsr()
    lap = sparse.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    counts = np.bincount(groups, minlength=n_params).astype(np.float64)
    mass = sparse.diags(counts / (n_vox * prior_mean_sd ** 2))
    return sparse.csr_matrix(coupling * lap + mass)


def _prior_diag(Q, lu) -> tuple[np.ndarray, str]:
    """``diag(Q⁻¹)``: exact (dense Cholesky) up to EXACT_DIAG_MAX, else the smallest modes of
    ``Q`` exactly plus a Hutchinson estimate of the rest."""
    p = Q.shape[0]
    if p <= EXACT_DIAG_MAX:
        try:
            c = linalg.cho_factor(Q.toarray(), lower=True)
        except linalg.LinAlgError as exc:
            raise PriorVarianceError("the prior precision is not positive definite") from exc
        return np.diag(linalg.cho_solve(c, np.eye(p))).copy(), "exact"
    k = min(_N_DEFLATE, p - 2)
    mu, U = splinalg.eigsh(Q, k=k, sigma=0.0, which="LM")
    if np.any(mu <= 0):
        raise PriorVarianceError("the prior precision is not positive definite")
    diag = (U ** 2) @ (1.0 / mu)
    rng = np.random.default_rng(12345)
    Z = rng.choice([-1.0, 1.0], size=(p, _N_PROBES))
    R = lu.solve(Z) - U @ ((U.T @ Z) / mu[:, None])  # the remainder Q⁻¹ − U μ⁻¹ Uᵀ
    return diag + np.mean(Z * R, axis=1), f"deflated-probing ({k} modes, {_N_PROBES} probes)"


def _check_prior(Q) -> sparse.csc_matrix:
    Q = sparse.csc_matrix(Q, dtype=np.float64)
    d = Q.diagonal()
    if Q.shape[0] != Q.shape[1] or not np.all(np.isfinite(Q.data)) or np.any(d <= 0):
        raise PriorVarianceError("the prior precision must be square, finite and have a "
                                 "positive diagonal (a zero or negative prior variance has "
                                 "no Gaussian)")
    if abs(Q - Q.T).max() > 1e-10 * abs(Q).max():
        raise PriorVarianceError("the prior precision is not symmetric")
    return Q


# ====================================================================== the eigensolver
def check_rank(rank, oversampling, n_params: int, *, max_memory_bytes=MAX_MEMORY_BYTES):
    """``(r, l)``: the rank and the block width ``l = min(r + oversampling, p)``.

    Raises
    ------
    RankError
        ``rank`` not an integer in ``[1, p]``, ``oversampling`` < 0, or the eigensolver's
        blocks (5 of ``p × l`` floats, plus ``p²`` for an exact prior diagonal) above
        ``max_memory_bytes``; the message says the memory it would take.
    """
    if isinstance(oversampling, bool) or int(oversampling) != oversampling or oversampling < 0:
        raise RankError(f"oversampling must be an integer >= 0, got {oversampling!r}")
    if isinstance(rank, bool) or int(rank) != rank or not 1 <= int(rank) <= n_params:
        extra = ""
        if isinstance(rank, (int, np.integer)) and rank > n_params:
            asked = 8 * (5 * n_params * (int(rank) + int(oversampling)))
            extra = (f"; its {int(rank) + int(oversampling)} directions would take "
                     f"{asked / 2 ** 20:.1f} MiB, but only {n_params} eigenpairs exist")
        raise RankError(f"rank must be an integer in [1, {n_params}] (the parameter count), "
                        f"got {rank!r}{extra}")
    r = int(rank)
    l_ = min(r + int(oversampling), n_params)
    need = 8 * (5 * n_params * l_ + (n_params ** 2 if n_params <= EXACT_DIAG_MAX else 0))
    if need > max_memory_bytes:
        raise RankError(f"rank {r} + oversampling {oversampling} on {n_params} parameters "
                        f"needs about {need / 2 ** 30:.2f} GiB, above the limit "
                        f"{max_memory_bytes / 2 ** 30:.2f} GiB: lower the rank or use "
                        "coarser blocks")
    return r, l_


def _q_orthonormal(Y, Q) -> np.ndarray:
    """Columns spanning ``Y`` with ``Zᵀ Q Z = I`` (Gram eigen-decomposition, twice)."""
    Z = Y
    for _ in range(2):
        G = Z.T @ (Q @ Z)
        s, W = linalg.eigh(0.5 * (G + G.T))
        if s.size == 0 or not s.max() > 0:  # H Ω = 0: the data inform nothing
            return np.zeros((Y.shape[0], 0))
        keep = s > 1e-13 * float(s.max())
        Z = Z @ (W[:, keep] / np.sqrt(s[keep]))
    return Z


def lowrank_posterior(hessian, prior_precision, m_map, *, rank: int, oversampling: int = 10,
                      power_iterations: int = 0, seed: int = 0,
                      max_memory_bytes: float = MAX_MEMORY_BYTES, **attrs) -> Posterior:
    """The low-rank Laplace posterior from a Hessian operator and a sparse prior precision.

    Randomised double pass on ``H v = λ Γ_pr⁻¹ v``: ``Y = Γ_pr H Ω`` for ``l = r + oversampling``
    Gaussian directions ``Ω``, ``Z`` its ``Γ_pr⁻¹``-orthonormal basis, the eigenpairs of
    ``Zᵀ H Z`` (``2 l`` Hessian products in all), the ``r`` largest kept. ``power_iterations``
    ``q`` > 0 multiplies ``Ω`` by ``(Γ_pr H)^(q+1)`` (``(q + 2) l`` products): eigenvalues
    accurate to many more digits where the spectrum decays slowly.

    Parameters
    ----------
    hessian : callable
        ``hessian(X)`` → ``H X`` for ``X`` of shape ``(p, k)`` (the data misfit's Gauss–Newton
        Hessian, already divided by σ²).
    prior_precision : sparse or ndarray ``(p, p)``
        ``Γ_pr⁻¹``, symmetric positive definite.
    m_map : ndarray ``(p,)``
        The MAP point.
    rank, oversampling, seed, max_memory_bytes
        See :func:`check_rank`; ``seed`` of ``Ω``.
    power_iterations : int
        Subspace iterations ``q`` ≥ 0 before the Rayleigh–Ritz step.
    **attrs
        Passed to :class:`Posterior` (``groups``, ``mask``, ``grid``, ``info``).

    Returns
    -------
    Posterior

    Raises
    ------
    RankError, PriorVarianceError
    """
    m_map = np.asarray(m_map, dtype=np.float64).ravel()
    p = m_map.size
    Q = _check_prior(prior_precision)
    if Q.shape[0] != p:
        raise InputError(f"prior precision {Q.shape} does not match {p} parameters")
    r, l_ = check_rank(rank, oversampling, p, max_memory_bytes=max_memory_bytes)
    lu = splinalg.splu(Q)
    prior_var, how = _prior_diag(Q, lu)
    if np.any(~np.isfinite(prior_var)) or np.any(prior_var <= 0):
        raise PriorVarianceError("the prior has a non-positive variance: its precision is "
                                 "not positive definite")
    Z = np.random.default_rng(seed).standard_normal((p, l_))
    n_products = 0
    for _ in range(int(power_iterations) + 1):  # Y = (Γ_pr H)^(q+1) Ω, re-orthonormalised
        Y = lu.solve(np.asarray(hessian(Z), dtype=np.float64))
        n_products += Z.shape[1]
        Z = _q_orthonormal(Y, Q)
    HZ = np.asarray(hessian(Z), dtype=np.float64)
    T = Z.T @ HZ
    lam, U = linalg.eigh(0.5 * (T + T.T))
    order = np.argsort(lam)[::-1][:r]
    lam = np.maximum(lam[order], 0.0)  # a GN Hessian is positive semi-definite
    V = Z @ U[:, order]
    return Posterior(m_map=m_map, eigenvalues=lam, eigenvectors=V, prior_precision=Q.tocsr(),
                     prior_var=prior_var, diag_method=how,
                     n_hessian_products=n_products + Z.shape[1],
                     oversampling=int(oversampling), **attrs)


# ====================================================================== mechanics
def _noise_sigma(estimate, noise_mm) -> tuple[float, str]:
    """σ (mm) of the noise model and the rule that gave it (module notes)."""
    if noise_mm is not None:
        if not (np.isfinite(noise_mm) and noise_mm > 0):
            raise PriorVarianceError(f"noise_mm must be > 0 mm, got {noise_mm!r}")
        return float(noise_mm), "given"
    reg = estimate.regularisation or {}
    if str(reg.get("rule", "")).startswith("MAP") and reg.get("weight", 0) > 0:
        return (float(np.sqrt(reg["weight"]) * PRIOR_LOG_JUMP),
                "the auto weight's sigma: sqrt(beta) * PRIOR_LOG_JUMP")
    sigma = max(float(estimate.noise_mm or 0.0), float(estimate.misfit_rms_mm) / np.sqrt(3))
    if not sigma > 0:
        raise PriorVarianceError("the noise level is zero (an exact fit, no noise estimate): "
                                 "give noise_mm")
    return sigma, "max(target noise level, fit RMS / sqrt 3)"


def _stage_groups(estimate, obj, stage, block, regions) -> tuple[np.ndarray, str]:
    last = (estimate.parameterisation or [{"kind": "voxels"}])[-1]
    stage = stage or last["kind"]
    if stage == "voxels":
        return np.arange(obj.n, dtype=np.int64), "voxels"
    if stage == "blocks":
        k = int(block or last.get("k", 4))
        labels = ndimage.label(obj.problem.mask)[0] if regions is None else regions
        return block_groups(np.asarray(labels)[obj.crop], obj.mask_c, k), f"blocks:{k}"
    if stage == "regions":
        labels = ndimage.label(obj.problem.mask)[0] if regions is None else regions
        return region_groups(np.asarray(labels)[obj.crop], obj.mask_c), "regions"
    raise InputError(f"stage must be 'voxels', 'blocks' or 'regions', got {stage!r}")


def _crop_to_mask(mask) -> tuple[slice, ...]:
    """The objective's crop (:attr:`MechanicsProblem.crop`: the mask's bounding box plus one
    voxel, clipped), on which the blocks are laid."""
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(0) - 1, 0)
    hi = np.minimum(idx.max(0) + 2, np.array(mask.shape))
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def parameter_count(mask, stage: str, *, block: int | None = 4, regions=None) -> int:
    """The number of parameters of a stage on ``mask`` (no solve): voxels, blocks of edge
    ``block`` inside the mask's bounding box (per label of ``regions``, default the mask's
    connected components) or regions."""
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise InputError("the mask is empty: no parameters")
    if stage == "voxels":
        return int(mask.sum())
    crop = _crop_to_mask(mask)
    labels = ndimage.label(mask)[0] if regions is None else np.asarray(regions)
    if stage == "blocks":
        return int(block_groups(labels[crop], mask[crop], int(block or 4)).max()) + 1
    if stage == "regions":
        return int(region_groups(labels[crop], mask[crop]).max()) + 1
    raise InputError(f"stage must be 'voxels', 'blocks' or 'regions', got {stage!r}")


def check_request(mask, grid, *, stage: str, block: int | None = 4, regions=None,
                  rank: int = 50, oversampling: int = 10, prior_mean_sd: float = 1.0,
                  noise_mm: float | None = None, points_mm=(),
                  max_memory_bytes: float = MAX_MEMORY_BYTES) -> dict:
    """Every check of a posterior request that needs no solve (call it before the estimate).

    Parameters
    ----------
    mask : ndarray ``grid.shape`` of bool
    grid : VoxelGrid
    stage, block, regions
        The parametrisation the posterior will use (the estimate's last stage).
    rank, oversampling, prior_mean_sd, noise_mm
        As :func:`posterior`.
    points_mm : sequence of ``(x, y, z)``
        Point-spread points, world mm (LPS).

    Returns
    -------
    dict
        ``n_parameters``, ``hessian_products`` (``2 (rank + oversampling)``), ``voxels``: the
        ``(k, j, i)`` voxel of each point.

    Raises
    ------
    RankError
        Rank not in ``[1, p]`` or blocks above ``max_memory_bytes`` (the memory it would take).
    PriorVarianceError
        ``prior_mean_sd`` or ``noise_mm`` zero, negative or not finite.
    ResolutionPointError
        A point outside the image or the mask (the message gives the mask's extent in mm).
    """
    if not (np.isfinite(prior_mean_sd) and prior_mean_sd > 0):
        raise PriorVarianceError(f"the prior sd of log E must be > 0, got {prior_mean_sd!r}: "
                                 "a zero or negative prior variance has no Gaussian")
    if noise_mm is not None and not (np.isfinite(noise_mm) and noise_mm > 0):
        raise PriorVarianceError(f"the noise sd must be > 0 mm, got {noise_mm!r}")
    mask = np.asarray(mask, bool)
    p = parameter_count(mask, stage, block=block, regions=regions)
    _, l_ = check_rank(rank, oversampling, p, max_memory_bytes=max_memory_bytes)
    lo, hi = grid.bounding_box_mm(mask)
    where = (f"the mask's voxel centres span x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}.."
             f"{hi[1]:.1f}, z {lo[2]:.1f}..{hi[2]:.1f} mm (LPS)")
    voxels = []
    for pt in points_mm:
        pt = np.asarray(pt, dtype=np.float64)
        if pt.shape != (3,) or not np.all(np.isfinite(pt)):
            raise ResolutionPointError(f"a resolution point needs 3 finite coordinates x,y,z "
                                       f"(mm), got {pt.tolist()}")
        ijk = np.rint(grid.index_from_world(pt))
        if np.any(ijk < 0) or np.any(ijk >= np.asarray(grid.shape[::-1])):
            e0, e1 = grid.bounding_box_mm(np.ones(grid.shape, bool))
            raise ResolutionPointError(
                f"resolution point {_fmt(pt)} mm is outside the image (voxel centres x "
                f"{e0[0]:.1f}..{e1[0]:.1f}, y {e0[1]:.1f}..{e1[1]:.1f}, z {e0[2]:.1f}..{e1[2]:.1f}"
                f" mm, LPS); {where}")
        vox = tuple(int(v) for v in ijk[::-1])
        if not mask[vox]:
            raise ResolutionPointError(f"resolution point {_fmt(pt)} mm (voxel z,y,x {vox}) is "
                                       f"outside the mask: E has no uncertainty there; {where}")
        voxels.append(vox)
    return {"n_parameters": p, "hessian_products": 2 * l_, "voxels": voxels}


def _fmt(pt) -> str:
    return ",".join(f"{v:g}" for v in pt)


def _pair_weights(estimate, theta, pairs, stage) -> tuple[float, np.ndarray | None, str]:
    """β of the stage, the Hessian weights of R at θ* (None: the pairs' own, H¹) and a note."""
    reg = estimate.regularisation or {}
    beta = 0.0 if stage == "regions" else float(reg.get("weight", 0.0))
    if reg.get("kind") == "tv":
        i, j, w = pairs
        eps = float(reg.get("eps", 0.02))
        d = theta[i] - theta[j]
        return beta, w * eps ** 2 / (d * d + eps * eps) ** 1.5, "TV Hessian at theta*"
    return beta, None, "H1 graph Laplacian"


def posterior(problem, estimate, *, weight=None, rank: int = 50, oversampling: int = 10,
              noise_mm: float | None = None, seed: int = 0, power_iterations: int = 0,
              stage: str | None = None,
              block: int | None = None, regions=None, prior_mean_sd: float = 1.0,
              rtol: float = 1e-10, method: str = "gmg",
              max_memory_bytes: float = MAX_MEMORY_BYTES) -> Posterior:
    """The Laplace posterior of log E around an estimate (see the module notes).

    Parameters
    ----------
    problem : MechanicsProblem
        The problem the estimate was made on.
    estimate : ModulusEstimate
        The MAP estimate (its E, regulariser, β, kinematics, noise level).
    weight : ndarray ``grid.shape``, optional
        The misfit weight the estimate used (default 1 on the mask).
    rank : int
        Eigenpairs kept, ``1 ≤ rank ≤ p``; ``2 (rank + oversampling)`` Hessian products.
    oversampling : int
        Extra random directions (≥ 0).
    noise_mm : float, optional
        σ of the data per component, mm (default: see the module notes).
    seed : int
        Seed of the random directions.
    power_iterations : int
        Subspace iterations (:func:`lowrank_posterior`).
    stage, block, regions
        The parametrisation (default: the estimate's last stage): ``"voxels"``, ``"blocks"``
        with edge ``block`` (voxels) or ``"regions"`` with labels ``regions``
        (``grid.shape``; default the mask's connected components).
    prior_mean_sd : float
        Prior sd of the mean of log E over the mask (> 0).
    rtol : float
        Relative residual of the tangent and adjoint solves.
    method : str
        Preconditioner of the solves.
    max_memory_bytes : float
        The eigensolver's memory limit (:class:`RankError` above it).

    Returns
    -------
    Posterior
        With ``std_logE``, ``interval``, ``point_spread``; ``info`` holds the noise model,
        the prior and the solves.

    Raises
    ------
    RankError, PriorVarianceError, InputError
        Before any solve.
    """
    kin = (estimate.loads or {}).get("kinematics", "linear")
    obj = make_objective(problem, np.zeros(problem.grid.shape + (3,)), weight, kinematics=kin,
                         pressure=(estimate.loads or {}).get("pressure", "follower"),
                         method=method, rtol=rtol)
    groups, stage_name = _stage_groups(estimate, obj, stage, block, regions)
    p = int(groups.max()) + 1
    check_rank(rank, oversampling, p, max_memory_bytes=max_memory_bytes)
    sigma, noise_rule = _noise_sigma(estimate, noise_mm)
    theta = obj.theta_of(estimate.E)
    counts = np.bincount(groups, minlength=p).astype(np.float64)
    m_map = np.bincount(groups, weights=theta, minlength=p) / counts
    pairs = neighbour_pairs(obj.mask_c, problem.grid.spacing)
    beta, pw, reg_note = _pair_weights(estimate, theta, pairs, stage_name.split(":")[0])
    Q = laplace_prior_precision(groups, pairs, p, coupling=beta / sigma ** 2,
                                prior_mean_sd=prior_mean_sd, pair_weights=pw)
    obj.linearise(m_map[groups])

    def hessian(X):
        out = np.empty_like(X)
        for c in range(X.shape[1]):
            hv = obj.gn_hessian_product(X[:, c][groups])
            out[:, c] = np.bincount(groups, weights=hv, minlength=p) / sigma ** 2
        return out

    info = {"noise": {"sigma_mm": sigma, "rule": noise_rule,
                      "model": "Gaussian, independent per component, variance sigma^2 / w"},
            "prior": {"precision": "(beta / sigma^2) P^T L P + P^T P / (n_vox s_mean^2)",
                      "L": reg_note, "beta": beta, "prior_mean_sd": float(prior_mean_sd)},
            "parametrisation": {"stage": stage_name, "n": p}, "kinematics": kin}
    post = lowrank_posterior(hessian, Q, m_map, rank=rank, oversampling=oversampling,
                             seed=seed, power_iterations=power_iterations,
                             max_memory_bytes=max_memory_bytes, groups=groups,
                             mask=problem.mask.copy(), grid=problem.grid, info=info)
    info["solves"] = {"forward": 1, "tangent_and_adjoint": 2 * post.n_hessian_products,
                      "cg_iterations": int(obj.cg_iterations)}
    return post


#: the thickness of the shell of lung around an inclusion that its contrast compares with, mm
SHELL_MM = 10.0


def inclusion_regions(grid, lungs: np.ndarray, inclusions, shell_mm: float = SHELL_MM):
    """Per inclusion (dicts with ``centre_mm`` (3,) world mm and ``radius_mm``) the
    ``(inside, shell)`` lung voxels (bool, ``grid.shape``): the ball, and the lung within
    ``shell_mm`` of its surface outside every inclusion."""
    X = grid.voxel_centres()
    d = [np.sqrt(np.sum((X - np.asarray(inc["centre_mm"], float)) ** 2, axis=-1))
         for inc in inclusions]
    any_ball = np.zeros(grid.shape, dtype=bool)
    for inc, di in zip(inclusions, d, strict=True):
        any_ball |= di <= float(inc["radius_mm"])
    out = []
    for inc, di in zip(inclusions, d, strict=True):
        r = float(inc["radius_mm"])
        out.append((lungs & (di <= r), lungs & (di > r) & (di <= r + shell_mm) & ~any_ball))
    return out


def inclusion_intervals(post, inclusions, *, level: float = 0.9,
                        shell_mm: float = SHELL_MM) -> list[dict]:
    """Each inclusion's posterior interval of its contrast and whether the data bound it.

    The contrast here is the geometric one, ``exp(mean ln E inside − mean ln E in the
    shell)`` (the posterior is Gaussian in ln E), with the ball and shell of
    :func:`voxlung.report.inclusions.inclusion_contrasts` on the posterior's grid
    (:func:`region_interval`; the rule
    :data:`~voxlung.inverse.uncertainty.BOUND_RULE`).

    Parameters
    ----------
    post : Posterior
        On a grid (``post.grid``, ``post.mask``).
    inclusions : sequence of dict
        As :func:`voxlung.report.inclusions.inclusion_contrasts`.
    level : float
        Of the credible interval.
    shell_mm : float
        Thickness of the comparison shell, mm.

    Returns
    -------
    list of dict
        Per inclusion ``name`` and the keys of ``region_interval`` (``contrast``,
        ``contrast_interval``, ``sd_ratio``, ``bound``, ...); None values where the ball or
        its shell holds no voxel of the posterior's mask.
    """
    rows = []
    for inc, (inside, shell) in zip(inclusions, inclusion_regions(post.grid, post.mask, inclusions,
                                                       shell_mm), strict=True):
        row = {"name": inc["name"], "voxels_inside": int(inside.sum()),
               "voxels_outside": int(shell.sum())}
        if inside.any() and shell.any():
            row.update(region_interval(post, inside, shell, level=level))
            row.pop("rule")
        else:
            row.update(contrast=None, contrast_interval=None, sd_ratio=None, bound=None)
        rows.append(row)
    return rows
