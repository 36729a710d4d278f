"""Analytic breathing motion of the phantom: a model independent of voxlung's solver.

The displacement at breathing amplitude ``a`` (0 at end-exhale, 1 at end-inhale) is
``u(X) = a · U(X)`` with ``U`` piecewise smooth:

* inside the lungs, ``U_L``: diaphragm-driven superior–inferior motion
  ``U_z = −D(x) · t^1.6`` with ``t`` the normalised depth below the apex (``D`` ≈ 16 mm right,
  13 mm left at the base, fading to 0 at the apex), and rib-driven expansion
  ``U_x = A_lr · x/100``, ``U_y = −A_ap (95 − y)/190`` (3–5 mm laterally and anteriorly at the
  chest wall, the spine fixed), both a little larger at the base;
* outside the lungs, ``U_W``: the same (continuous) LR/AP components, so the pleural surfaces
  stay in contact, but an SI component that is the diaphragm's own motion, fading below it into
  the abdomen and above it into the mediastinum, and vanishing in the chest wall and spine. The lung
  therefore **slides** along the chest wall: the SI component jumps at the pleura.

Both fields are smooth (C¹ where it matters), their Jacobian determinants are positive, and
each maps its region one-to-one (tests check ``min det J > 0``). Lung intensities follow mass
preservation ``HU_phase + 1000 = (HU_exhale + 1000) / J`` with ``J = det(I + a ∇U_L)``.

Breathing amplitude over the cycle (Lujan's cos^4 model): ``a(p) = cos⁴(π (p / 10 − f_inhale))``
for phase ``p = 0..9`` (0 %…90 %): phase 0 is end-inhale, phase 5 end-exhale (the reference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voxlung.lattice import smoothstep as _smoothstep
from voxlung.phantom.anatomy import cavity_radius, diaphragm_z

__all__ = ["AnalyticMotion", "breathing_amplitude", "N_PHASES", "REFERENCE_PHASE"]

N_PHASES = 10
REFERENCE_PHASE = 5


def breathing_amplitude(phase: int | np.ndarray) -> np.ndarray:
    """Breathing amplitude ``a ∈ [0, 1]`` of phase index 0..9 (1 = end-inhale at phase 0,
    0 = end-exhale at phase 5)."""
    t = np.asarray(phase, dtype=np.float64) / N_PHASES
    a = np.cos(np.pi * t) ** 4
    return np.where(np.isclose(t % 1.0, 0.5), 0.0, a)  # exactly 0 at end-exhale


@dataclass(frozen=True)
class AnalyticMotion:
    """The phantom's analytic motion model at full inhale (amplitude 1), in the reference frame.

    Parameters (mm): ``D_right``, ``D_left`` diaphragm excursion at the lung base,
    ``A_lr`` lateral and ``A_ap`` anterior rib-driven expansion at the chest wall.
    """

    D_right: float = 16.0
    D_left: float = 13.0
    A_lr: float = 4.0
    A_ap: float = 4.5
    z_apex: float = 88.0
    z_base: float = -90.0
    x_mid: float = 0.0
    x_half: float = 100.0
    y_post: float = 95.0
    y_depth: float = 190.0

    @classmethod
    def from_seed(cls, rng: np.random.Generator) -> AnalyticMotion:
        """Amplitudes varied by ±10 % (diaphragm) and ±15 % (ribs) around the defaults."""
        r = rng.uniform(-1.0, 1.0, size=4)
        return cls(D_right=16.0 * (1 + 0.1 * r[0]), D_left=13.0 * (1 + 0.1 * r[1]),
                   A_lr=4.0 * (1 + 0.15 * r[2]), A_ap=4.5 * (1 + 0.15 * r[3]))

    # ---------------------------------------------------------------- pieces
    def _t(self, z):
        return np.clip((self.z_apex - z) / (self.z_apex - self.z_base), 0.0, 1.0)

    def _D(self, x):
        s = 0.5 * (1.0 + np.tanh((np.asarray(x) - self.x_mid) / 25.0))
        return self.D_right * (1.0 - s) + self.D_left * s

    def _rib_xy(self, x, y, f):
        w = 0.6 + 0.4 * f
        ux = self.A_lr * ((x - self.x_mid) / self.x_half) * w
        uy = -self.A_ap * ((self.y_post - y) / self.y_depth) * w
        return ux, uy

    def lung_field(self, p) -> np.ndarray:
        """``U_L(p)``: the lung motion at full inhale, mm, shape ``p.shape``."""
        p = np.asarray(p, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        f = self._t(z) ** 1.6
        ux, uy = self._rib_xy(x, y, f)
        uz = -self._D(x) * f
        return np.stack([ux, uy, uz], axis=-1)

    def wall_field(self, p) -> np.ndarray:
        """``U_W(p)``: the motion outside the lungs at full inhale, mm, shape ``p.shape``."""
        p = np.asarray(p, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        zd = diaphragm_z(x, y)
        fd = self._t(zd) ** 1.6
        # footprint of the diaphragm's pull: the cavity, not the chest wall, not the spine
        m = 1.0 - _smoothstep(0.88, 1.0, cavity_radius(x, y))
        m = m * _smoothstep(22.0, 40.0, np.hypot(x, y - 58.0))
        s = z - zd
        g = np.where(s < 0.0, np.exp(np.minimum(s, 0.0) / 70.0),
                     np.exp(-np.maximum(s, 0.0) / 60.0))
        ux, uy = self._rib_xy(x, y, self._t(z) ** 1.6)
        uz = -self._D(x) * fd * m * g
        return np.stack([ux, uy, uz], axis=-1)

    # ---------------------------------------------------------------- maps
    @staticmethod
    def invert(field, y: np.ndarray, a: float, *, tol_mm: float = 1e-4,
               max_iter: int = 30, newton_iter: int = 20, h_mm: float = 0.25) -> np.ndarray:
        """Points ``X`` with ``X + a·field(X) = y``.

        First fixed-point iteration ``X ← y − a·field(X)``, which converges geometrically
        where the field is a contraction (``a·‖∇U‖ < 1``; the analytic fields have
        ``a·‖∇U‖ < 0.5``), for at most ``max_iter`` iterations, each point stopping once it
        moves by less than ``tol_mm``. The points left are finished by Newton's method on
        ``r(X) = X + a·field(X) − y`` with the Jacobian ``I + a·∇U`` by central differences
        (step ``h_mm``) and step halving, at most ``newton_iter`` steps; a Newton solution is
        accepted only where ``det(I + a·∇U) > 0`` (an orientation-preserving local inverse).
        Newton is what a strongly *stretching* field needs: the mechanical truth's soft apex
        (``det J ≈ 2``, ``‖∇U‖ ≈ 0.95``) makes the fixed-point iteration's contraction factor
        ≈ 0.95 and it stalls in a cycle there (mm-size residuals after hundreds of
        iterations), while Newton converges in about five steps.

        Rule for points that do not converge: every point whose residual
        ``|X + a·field(X) − y|`` (max norm, mm) still exceeds ``tol_mm`` (or is not finite)
        makes the call raise :class:`~voxlung.errors.ConvergenceError` with their count and
        the largest residual — unconverged points are never returned silently.

        Raises
        ------
        ConvergenceError
            Some points did not converge (the map ``X + a·field(X)`` is not one-to-one there,
            e.g. it folds or reverses orientation, or ``y`` holds NaN/inf).
        """
        y = np.asarray(y, dtype=np.float64)
        X = np.array(y, dtype=np.float64, copy=True)
        if a == 0.0 or X.size == 0:
            return X
        shape = X.shape
        X = X.reshape(-1, 3)
        yf = y.reshape(-1, 3)
        _fixed_point(field, X, yf, a, tol_mm=tol_mm, max_iter=max_iter)
        _newton(field, X, yf, a, tol_mm=tol_mm, newton_iter=newton_iter, h_mm=h_mm)
        res_all = _residual(field, a, X, yf)
        bad = ~(res_all <= tol_mm)
        if bad.any():
            from voxlung.errors import ConvergenceError

            worst = float(np.nanmax(res_all)) if np.isfinite(res_all).any() else float("nan")
            raise ConvergenceError(
                f"AnalyticMotion.invert: {int(bad.sum())} of {bad.size} points did not "
                f"converge in {max_iter} iterations (largest residual {worst:.3g} mm > "
                f"tol {tol_mm:g} mm; {int(np.sum(~np.isfinite(res_all)))} not finite; then "
                f"{newton_iter} Newton steps): the map X + a·field(X) is not one-to-one "
                f"(or not orientation-preserving) at amplitude {a} there; lower the "
                "amplitude, smooth the field, or raise max_iter / newton_iter")
        return X.reshape(shape)


def _residual(field, a: float, Xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """``|X + a·field(X) − y|`` (max norm per point, mm)."""
    return np.max(np.abs(Xs + a * field(Xs) - ys), axis=-1)


def _fixed_point(field, X: np.ndarray, yf: np.ndarray, a: float, *, tol_mm: float,
                 max_iter: int) -> None:
    """``X ← y − a·field(X)`` in place (``X``, ``yf``: ``(n, 3)``, mm), each point until it
    moves by less than ``tol_mm``, at most ``max_iter`` sweeps."""
    active = np.arange(len(X))
    for _ in range(max_iter):
        X_new = yf[active] - a * field(X[active])
        step = np.max(np.abs(X_new - X[active]), axis=-1)
        X[active] = X_new
        active = active[~(step < tol_mm)]
        if active.size == 0:
            break


def _map_jacobian(field, Xa: np.ndarray, a: float, h_mm: float) -> np.ndarray:
    """``I + a·∇U`` at the points ``Xa`` ``(n, 3)`` by central differences (step ``h_mm``):
    ``(n, 3, 3)``."""
    A = np.empty(Xa.shape + (3,))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h_mm
        A[:, :, j] = a * (field(Xa + e) - field(Xa - e)) / (2.0 * h_mm)
    A += np.eye(3)
    return A


def _newton(field, X: np.ndarray, yf: np.ndarray, a: float, *, tol_mm: float,
            newton_iter: int, h_mm: float) -> None:
    """Newton steps with step halving, in place, on the points whose residual exceeds
    ``tol_mm`` (or is not finite); a point is dropped where ``det(I + a·∇U) ≤ 0`` (no
    orientation-preserving local inverse) and kept only where a step lowers its residual."""
    # every point: a small last fixed-point step need not mean a small residual
    res = _residual(field, a, X, yf)
    active = np.flatnonzero(~(res <= tol_mm))
    res = res[active]
    for _ in range(newton_iter):
        ok = np.isfinite(res)
        active, res = active[ok], res[ok]
        if active.size == 0:
            break
        Xa, ya = X[active], yf[active]
        r = Xa + a * field(Xa) - ya
        A = _map_jacobian(field, Xa, a, h_mm)
        good = np.linalg.det(A) > 0.0  # a folding / orientation-reversing map has no inverse
        active, res, Xa, ya, r, A = (active[good], res[good], Xa[good], ya[good],
                                     r[good], A[good])
        if active.size == 0:
            break
        dx = np.linalg.solve(A, r[..., None])[..., 0]
        t = np.ones(len(Xa))
        for _halve in range(8):
            trial = _residual(field, a, Xa - t[:, None] * dx, ya)
            worse = ~(trial < res)
            if not worse.any():
                break
            t = np.where(worse, 0.5 * t, t)
        X_new = Xa - t[:, None] * dx
        res_new = _residual(field, a, X_new, ya)
        better = res_new < res
        X[active[better]] = X_new[better]
        res = np.where(better, res_new, res)
        done = res <= tol_mm
        active, res = active[~done], res[~done]
