"""The breathing cycle of a linear, drained, quasi-static lung: waveforms, superposition,
calibration, volume change and strain.

A linear quasi-static scene is a sum of one solve per independent load pattern,
each scaled by its time function (DESIGN §3):

``u(t) = a_p(t) · u_p + a_g(t) · u_g``

with ``u_p`` the response to a unit (1 Pa) pleural-pressure change, ``u_g`` the
response to full gravity, ``a_p(t)`` the pleural-pressure waveform in Pa and
``a_g(t)`` the gravity ramp (0 → 1). A whole cycle costs two solves.

Calibration: the lung volume change ``ΔV`` is linear in the displacement, so the
amplitude that produces a target tidal volume is ``A = ΔV_target / ΔV(u_p)`` —
one solve, the one the cycle needs anyway.

Units: Pa, mm, mL, s. Nodal fields are on the node grid of the model (LPS
components ``(x, y, z)``, mm).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from voxlung.errors import InputError

__all__ = ["Waveform", "seed_waveform", "sinusoid_waveform", "csv_waveform", "gravity_ramp",
           "superpose", "output_times", "CM_H2O_PA", "compliance_ml_per_cmh2o",
           "voxel_strain", "voxel_strain_ref", "principal_strains", "principal_strains_ref",
           "QUIET_BREATHING"]

#: one centimetre of water, Pa
CM_H2O_PA = 98.0665

#: physiological ranges of quiet breathing (DESIGN §3): tidal volume mL, base motion mm,
#: compliance mL/cmH₂O
QUIET_BREATHING = {"tidal_volume_ml": (400.0, 600.0), "base_motion_mm": (10.0, 20.0),
                   "compliance_ml_per_cmh2o": (100.0, 200.0)}


@dataclass(frozen=True)
class Waveform:
    """A pleural-pressure waveform over one breathing cycle.

    Attributes
    ----------
    name : str
    period_s : float
    times_s, values : ndarray
        Samples of the shape (piecewise linear between them), periodic with ``period_s``.
        ``normalised`` waveforms peak at 1 (scaled by the amplitude in Pa); a measured one
        is in Pa.
    normalised : bool
    """

    name: str
    period_s: float
    times_s: np.ndarray
    values: np.ndarray
    normalised: bool = True

    def __call__(self, t) -> np.ndarray:
        """Value at times ``t`` (s; periodic)."""
        tt = np.mod(np.asarray(t, dtype=np.float64), self.period_s)
        return np.interp(tt, self.times_s, self.values)


def seed_waveform(period_s: float = 5.0, inhale_s: float = 2.0, samples: int = 2001
                  ) -> Waveform:
    """The seed study's breath: half-cosine rise over ``inhale_s``, half-cosine fall over the
    rest; 0 at end-exhale (t = 0), 1 at end-inhale (t = ``inhale_s``)."""
    if not 0.0 < inhale_s < period_s:
        raise InputError(f"inhale_s = {inhale_s} s must lie in (0, period {period_s} s)")
    t = np.linspace(0.0, period_s, samples)
    w = np.where(t <= inhale_s, 0.5 * (1.0 - np.cos(np.pi * t / inhale_s)),
                 0.5 * (1.0 + np.cos(np.pi * (t - inhale_s) / (period_s - inhale_s))))
    return Waveform("seed", period_s, t, w)


def sinusoid_waveform(period_s: float = 5.0, samples: int = 2001) -> Waveform:
    """``(1 − cos 2πt/T)/2``: 0 at end-exhale, 1 at mid-cycle."""
    t = np.linspace(0.0, period_s, samples)
    return Waveform("sinusoid", period_s, t, 0.5 * (1.0 - np.cos(2.0 * np.pi * t / period_s)))


def csv_waveform(path: str | Path, *, period_s: float | None = None) -> Waveform:
    """A measured pleural-pressure change from a CSV file with columns ``time_s, pressure_Pa``
    (a header line is allowed). Times must increase; values must be finite. The pressure is
    taken relative to its first sample (end-exhale)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such waveform file")
    rows = []
    with path.open(encoding="utf-8") as fh:
        for i, row in enumerate(csv.reader(fh), start=1):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                rows.append((float(row[0]), float(row[1])))
            except (ValueError, IndexError):
                if i == 1:
                    continue  # header
                raise InputError(f"{path}, line {i}: expected two numbers time_s, "
                                 f"pressure_Pa, got {row!r}") from None
    if len(rows) < 2:
        raise InputError(f"{path}: a waveform needs at least two samples")
    a = np.asarray(rows)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: sample {int(np.flatnonzero(bad)[0]) + 1} is not finite "
                         "(NaN/inf); fix or remove it")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise InputError(f"{path}: times must strictly increase")
    t = a[:, 0] - a[0, 0]
    T = float(period_s) if period_s is not None else float(t[-1])
    if T <= 0:
        raise InputError(f"{path}: the series spans no time")
    return Waveform("csv", T, t, a[:, 1] - a[0, 1], normalised=False)


def gravity_ramp(t, ramp_s: float) -> np.ndarray:
    """Gravity factor 0 → 1 linearly over ``ramp_s`` seconds, then 1."""
    t = np.asarray(t, dtype=np.float64)
    if ramp_s <= 0:
        return np.ones_like(t)
    return np.clip(t / ramp_s, 0.0, 1.0)


def output_times(period_s: float, dt_s: float, cycles: int = 1) -> np.ndarray:
    """``0, dt, 2 dt, …, cycles · period`` (s), end point included."""
    if not (dt_s > 0 and np.isfinite(dt_s)):
        raise InputError(f"dt_s = {dt_s}: must be a finite time step > 0 s")
    n = int(round(cycles * period_s / dt_s))
    if abs(n * dt_s - cycles * period_s) > 1e-9 * period_s:
        raise InputError(f"dt_s = {dt_s} s does not divide the cycle ({cycles} × {period_s} s) "
                         "into whole steps")
    return np.arange(n + 1) * dt_s


def superpose(patterns: dict[str, np.ndarray], factors: dict[str, np.ndarray]) -> np.ndarray:
    """``u(t_k) = Σ_j factors[j][k] · patterns[j]``.

    Parameters
    ----------
    patterns : dict name → ndarray (any shape S)
        Response to each unit load pattern.
    factors : dict name → ndarray (n_t,)
        Time function of each pattern.

    Returns
    -------
    ndarray, shape ``(n_t,) + S``
    """
    names = list(patterns)
    if set(names) != set(factors):
        raise ValueError(f"patterns {sorted(patterns)} and factors {sorted(factors)} differ")
    nt = len(factors[names[0]])
    out = np.zeros((nt,) + patterns[names[0]].shape, dtype=np.float64)
    for j in names:
        a = np.asarray(factors[j], dtype=np.float64)
        out += a.reshape((nt,) + (1,) * patterns[j].ndim) * patterns[j]
    return out


def compliance_ml_per_cmh2o(volume_ml: float, pressure_Pa: float) -> float:
    """Lung compliance ``ΔV / |Δp|`` in mL/cmH₂O."""
    return abs(volume_ml) / (abs(pressure_Pa) / CM_H2O_PA)


def voxel_strain(u_nodes: np.ndarray, spacing_xyz, mask: np.ndarray) -> np.ndarray:
    """Small-strain tensor at the centres of the mask's voxels.

    Parameters
    ----------
    u_nodes : ndarray ``(nz+1, ny+1, nx+1, 3)``
        Nodal displacement along the lattice axes (x, y, z), mm.
    spacing_xyz : (3,)
        Voxel size, mm.
    mask : bool ``(nz, ny, nx)``

    Returns
    -------
    ndarray ``(n_voxels, 3, 3)``, dimensionless, in the lattice frame.
    """
    h = np.asarray(spacing_xyz, dtype=np.float64)
    nz, ny, nx = mask.shape
    u = np.asarray(u_nodes, dtype=np.float64)[:nz + 1, :ny + 1, :nx + 1]
    where = np.nonzero(mask)
    G = np.empty((len(where[0]), 3, 3))  # G[n, i, j] = ∂u_i/∂x_j at voxel n's centre
    # derivative along lattice axis j (array axis 2 − j) at the centre: the mean of the 4
    # voxel edges along j — the edge differences, then averaged over the other two axes
    for j in range(3):
        d = np.diff(u, axis=2 - j)
        for ax in range(3):
            if ax != 2 - j:
                lo = [slice(None)] * 4
                hi = [slice(None)] * 4
                lo[ax], hi[ax] = slice(0, -1), slice(1, None)
                d = d[tuple(lo)] + d[tuple(hi)]
        G[:, :, j] = d[where] / (4.0 * h[j])
    return 0.5 * (G + np.swapaxes(G, -1, -2))


def voxel_strain_ref(u_nodes: np.ndarray, spacing_xyz, mask: np.ndarray) -> np.ndarray:
    """Reference twin of :func:`voxel_strain`: the signed sum over the 8 corners of every
    voxel for each derivative (the element's centre gradient written out)."""
    h = np.asarray(spacing_xyz, dtype=np.float64)
    nz, ny, nx = mask.shape
    G = np.zeros((nz, ny, nx, 3, 3))
    u = u_nodes
    for j in range(3):
        acc = np.zeros((nz, ny, nx, 3))
        for a in range(8):
            dk, dj, di = a >> 2 & 1, a >> 1 & 1, a & 1
            sign = (di, dj, dk)[j] * 2 - 1
            acc += sign * u[dk:dk + nz, dj:dj + ny, di:di + nx]
        G[..., :, j] = acc / (4.0 * h[j])
    G = G[mask]
    return 0.5 * (G + np.swapaxes(G, -1, -2))


def principal_strains(eps: np.ndarray) -> np.ndarray:
    """Principal strains (ascending) of ``(n, 3, 3)`` symmetric tensors: ``(n, 3)``.

    The closed form of a symmetric 3 × 3 eigenproblem (the trigonometric solution of its
    characteristic cubic: ``λ = q + 2 p cos(φ + 2πk/3)`` with ``q = tr ε / 3``,
    ``p² = ‖ε − q I‖²_F / 6``, ``cos 3φ = det((ε − q I) / p) / 2``), elementwise: ~10 ×
    faster than ``numpy.linalg.eigvalsh`` on lung-sized arrays (7 ms against 85 ms for
    84 k tensors), equal to it to ~1e-14 of the tensor's norm for distinct eigenvalues and
    ~1e-9 where two coincide (the cubic's double root: ``arccos`` near ±1), which a strain
    statistic does not resolve (:func:`principal_strains_ref` is the LAPACK twin).
    """
    e = np.asarray(eps, dtype=np.float64)
    a00, a11, a22 = e[:, 0, 0], e[:, 1, 1], e[:, 2, 2]
    a01, a02, a12 = (0.5 * (e[:, 0, 1] + e[:, 1, 0]), 0.5 * (e[:, 0, 2] + e[:, 2, 0]),
                     0.5 * (e[:, 1, 2] + e[:, 2, 1]))
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
           + a02 * (a01 * a12 - b11 * a02))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(p > 0, det / (2.0 * p ** 3), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    mid = 3.0 * q - hi - lo
    return np.stack([lo, mid, hi], axis=1)


def principal_strains_ref(eps: np.ndarray) -> np.ndarray:
    """Reference twin of :func:`principal_strains`: LAPACK's symmetric eigenvalues."""
    return np.linalg.eigvalsh(eps)
