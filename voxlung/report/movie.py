"""Movies of a field over the breathing cycle, written with OpenCV (``VideoWriter``, MP4).

Each frame shows a coronal slice (superior up, patient left on the right) and an
axial slice (seen from the feet) of a scalar field — by default ``|u|`` in mm — in
physical aspect ratio, with a fixed colour scale over the whole cycle and a line
of text with the time and the pleural pressure.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid

__all__ = ["write_slice_movie", "slice_frame"]


def _resize_physical(img: np.ndarray, spacing_rc: tuple[float, float], px_per_mm: float):
    import cv2

    h = max(2, int(round(img.shape[0] * spacing_rc[0] * px_per_mm)))
    w = max(2, int(round(img.shape[1] * spacing_rc[1] * px_per_mm)))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)


def slice_frame(volume: np.ndarray, grid: VoxelGrid, mask: np.ndarray, centre_zyx,
                *, vmax: float, text: str = "", px_per_mm: float = 2.0) -> np.ndarray:
    """One BGR uint8 frame: coronal | axial slices of ``volume`` (outside ``mask`` black)."""
    import cv2

    k, j, _ = centre_zyx
    sx, sy, sz = grid.spacing
    v = np.where(mask, volume, np.nan)
    cor = v[:, j, :][::-1]          # z up (superior), x to the right (patient left)
    axi = v[k][::-1]                # y (posterior) down after flip: anterior up
    panels = []
    for img, sp in ((cor, (sz, sx)), (axi, (sy, sx))):
        scaled = np.nan_to_num(np.clip(img / max(vmax, 1e-12), 0.0, 1.0), nan=-1.0)
        u8 = np.where(scaled < 0, 0, (scaled * 254 + 1)).astype(np.uint8)
        colour = cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS)
        colour[scaled < 0] = 0
        panels.append(_resize_physical(colour, sp, px_per_mm))
    hmax = max(p.shape[0] for p in panels)
    panels = [cv2.copyMakeBorder(p, 0, hmax - p.shape[0], 0, 8, cv2.BORDER_CONSTANT, value=0)
              for p in panels]
    frame = np.concatenate(panels, axis=1)
    frame = cv2.copyMakeBorder(frame, 28, 0, 0, 0, cv2.BORDER_CONSTANT, value=(0, 0, 0))
    cv2.putText(frame, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    # even dimensions for the codec
    h, w = frame.shape[:2]
    return frame[:h - h % 2, :w - w % 2]


def write_slice_movie(path: str | Path, frames_fn: Callable[[int], np.ndarray], n: int,
                      grid: VoxelGrid, mask: np.ndarray, *, labels: Sequence[str] = (),
                      vmax: float | None = None, fps: float = 10.0) -> Path:
    """Write an MP4 of ``n`` frames; ``frames_fn(k)`` returns the scalar field of frame k.

    Parameters
    ----------
    frames_fn : callable ``k -> ndarray grid.shape``
        The field (e.g. ``|u(t_k)|`` in mm); evaluated twice per frame at most.
    labels : sequence of str
        Text per frame (time, pressure).
    vmax : float, optional
        Top of the colour scale (default: the maximum over all frames inside ``mask``).
    fps : float
        Frames per second (10 → real time for 0.1 s outputs).

    Raises
    ------
    InputError
        OpenCV cannot open an MP4 writer here.
    """
    import cv2

    from voxlung.report.figures import centre_of

    path = Path(path)
    centre = centre_of(mask, grid.shape)
    if vmax is None:
        vmax = max(float(np.max(frames_fn(k)[mask])) for k in range(n))
    first = slice_frame(frames_fn(0), grid, mask, centre, vmax=vmax,
                        text=labels[0] if labels else "")
    h, w = first.shape[:2]
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise InputError(f"{path}: OpenCV cannot write MP4 here (no mp4v encoder); set "
                         "output.movie = false")
    try:
        writer.write(first)
        for k in range(1, n):
            writer.write(slice_frame(frames_fn(k), grid, mask, centre, vmax=vmax,
                                     text=labels[k] if k < len(labels) else ""))
    finally:
        writer.release()
    tmp.replace(path)
    return path
