"""Movies of a field over the breathing cycle, written with OpenCV (``VideoWriter``, MP4).

Each frame shows, like the run folder's PNGs (:func:`voxlung.report.figures.orthogonal_slices_png`),
a coronal slice seen from the front (superior up, patient left on the image right) and an
axial slice seen from the feet (anterior up, patient left on the image right) of a scalar
field — by default ``|u|`` in mm — in physical aspect ratio, each labelled with its view and the
patient directions at its edges (S/I, A/P, R/L). A fixed colour scale over the whole cycle
is drawn as a colour bar with its unit, a scale bar gives millimetres, and a line of text
gives the time and the pleural pressure.

The codec is the first of :data:`CODECS` that this OpenCV build can encode (probed once by
opening a writer on a temporary file): H.264 (``avc1``), which every browser plays, where
the build has an encoder for it, else MPEG-4 Part 2 (``mp4v``), which desktop players
(VLC, mpv, QuickTime with a plug-in) play but browsers do not.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid

__all__ = ["write_slice_movie", "slice_frame", "frame_layout", "movie_codec", "CODECS"]

#: codecs tried in order: H.264 (browsers play it), then MPEG-4 Part 2
CODECS = ("avc1", "mp4v")

_TOP = 28        # px: the line of text (time, pressure)
_HEAD = 18       # px: the view's name above it
_MARGIN = 16     # px: around each view, for the direction letters
_GAP = 24        # px: between views
_SCALE = 26      # px: the scale bar under the views
_BAR_W = 14      # px: the colour bar's width
_BAR_COLUMN = 96  # px: the colour bar with its tick labels
_WHITE = (255, 255, 255)
_FONT = 0        # cv2.FONT_HERSHEY_SIMPLEX

#: (name, the views' header, letters at the top, bottom, left, right)
_VIEWS = (("coronal", "coronal (from the front)", "S", "I", "R", "L"),
          ("axial", "axial (from the feet)", "A", "P", "R", "L"))


def _view_sizes(grid: VoxelGrid, px_per_mm: float) -> dict[str, tuple[int, int]]:
    """(height, width) in pixels of each view of ``grid`` at ``px_per_mm``."""
    nz, ny, nx = grid.shape
    sx, sy, sz = grid.spacing
    w = max(2, int(round(nx * sx * px_per_mm)))
    return {"coronal": (max(2, int(round(nz * sz * px_per_mm))), w),
            "axial": (max(2, int(round(ny * sy * px_per_mm))), w)}


def frame_layout(grid: VoxelGrid, px_per_mm: float = 2.0) -> dict[str, tuple[int, int, int, int]]:
    """Where each part of a frame of :func:`slice_frame` lies.

    Parameters
    ----------
    grid : VoxelGrid
    px_per_mm : float
        Pixels per millimetre of the views.

    Returns
    -------
    dict
        ``"coronal"``, ``"axial"`` and ``"colorbar"`` → ``(row, column, height, width)`` of
        the box in pixels, row 0 at the top of the frame; ``"frame"`` → ``(0, 0, height,
        width)`` of the whole frame (even sizes, as the codecs ask).
    """
    sizes = _view_sizes(grid, px_per_mm)
    hmax = max(h for h, _ in sizes.values())
    row = _TOP + _HEAD + _MARGIN
    boxes, col = {}, 0
    for name, *_ in _VIEWS:
        h, w = sizes[name]
        boxes[name] = (row, col + _MARGIN, h, w)
        col += w + 2 * _MARGIN + _GAP
    boxes["colorbar"] = (row, col + 8, hmax, _BAR_W)
    height = row + hmax + _MARGIN + _SCALE
    width = col + _BAR_COLUMN
    boxes["frame"] = (0, 0, height - height % 2, width - width % 2)
    return boxes


def _text(img, s: str, org, scale: float = 0.45, colour=_WHITE, centre: bool = False) -> None:
    import cv2

    if centre:
        (tw, th), _ = cv2.getTextSize(s, _FONT, scale, 1)
        org = (int(org[0] - tw / 2), int(org[1] + th / 2))
    cv2.putText(img, s, (int(org[0]), int(org[1])), _FONT, scale, colour, 1, cv2.LINE_AA)


def _colour(scaled: np.ndarray) -> np.ndarray:
    """BGR viridis of values in [0, 1]; NaN (outside the mask) black."""
    import cv2

    inside = np.isfinite(scaled)
    u8 = np.where(inside, np.clip(np.nan_to_num(scaled), 0.0, 1.0) * 254 + 1, 0).astype(np.uint8)
    out = cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS)
    out[~inside] = 0
    return out


def _scale_bar_mm(width_mm: float) -> int:
    """The longest of 10, 20, 50, 100 mm that fits in 40 % of a view's width."""
    fits = [L for L in (10, 20, 50, 100) if L <= 0.4 * width_mm]
    return fits[-1] if fits else 10


def slice_frame(volume: np.ndarray, grid: VoxelGrid, mask: np.ndarray, centre_zyx,
                *, vmax: float, text: str = "", px_per_mm: float = 2.0,
                units: str = "|u| (mm)") -> np.ndarray:
    """One BGR uint8 frame: coronal and axial slices of ``volume``, outside ``mask`` black.

    Parameters
    ----------
    volume : ndarray ``grid.shape``
        The scalar field (e.g. ``|u|`` in mm).
    mask : bool ndarray ``grid.shape``
    centre_zyx : tuple of int
        The slices: axial index ``k`` (z) and coronal index ``j`` (y).
    vmax : float
        Top of the colour scale (its bottom is 0).
    text : str
        The frame's line of text (ASCII).
    px_per_mm : float
    units : str
        The colour bar's label (ASCII).

    Returns
    -------
    ndarray, shape ``(height, width, 3)``, uint8
        Laid out as :func:`frame_layout` says.
    """
    import cv2

    k, j, _ = centre_zyx
    v = np.where(mask, volume, np.nan) / max(vmax, 1e-12)
    # rows of the images, top first: coronal z descending (superior up), axial y ascending
    # (y → posterior in LPS, so anterior up); columns x ascending (patient left on the right)
    views = {"coronal": v[:, j, :][::-1], "axial": v[k]}
    lay = frame_layout(grid, px_per_mm)
    _, _, H, W = lay["frame"]
    frame = np.zeros((H + 2, W + 2, 3), np.uint8)
    for name, head, top, bottom, left, right in _VIEWS:
        r, c, h, w = lay[name]
        frame[r:r + h, c:c + w] = cv2.resize(_colour(views[name]), (w, h),
                                             interpolation=cv2.INTER_NEAREST)
        _text(frame, head, (c, r - _MARGIN - 5))
        _text(frame, top, (c + w / 2, r - _MARGIN / 2), centre=True)
        _text(frame, bottom, (c + w / 2, r + h + _MARGIN / 2), centre=True)
        _text(frame, left, (c - _MARGIN / 2, r + h / 2), centre=True)
        _text(frame, right, (c + w + _MARGIN / 2, r + h / 2), centre=True)
    # scale bar under the coronal view
    r, c, h, w = lay["coronal"]
    L = _scale_bar_mm(w / px_per_mm)
    y = r + h + _MARGIN + 8
    cv2.line(frame, (c, y), (c + int(round(L * px_per_mm)), y), _WHITE, 3)
    _text(frame, f"{L} mm", (c + int(round(L * px_per_mm)) + 6, y + 5))
    # colour bar
    r, c, h, w = lay["colorbar"]
    ramp = np.linspace(1.0, 0.0, h)[:, None].repeat(w, axis=1)
    frame[r:r + h, c:c + w] = _colour(ramp)
    for frac in (0.0, 0.5, 1.0):
        yy = r + int(round((1.0 - frac) * (h - 1)))
        cv2.line(frame, (c + w, yy), (c + w + 3, yy), _WHITE, 1)
        _text(frame, f"{frac * vmax:.3g}", (c + w + 6, yy + 4), scale=0.4)
    _text(frame, units, (c - 4, r - _MARGIN / 2 - 4), scale=0.4)
    _text(frame, text, (6, 20), scale=0.5)
    return np.ascontiguousarray(frame[:H, :W])


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2 (FFmpeg prints its refusals there, not through Python)."""
    try:
        saved = os.dup(2)
    except OSError:  # pragma: no cover - no stderr to silence
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


@functools.cache
def movie_codec(candidates: tuple[str, ...] = CODECS) -> str | None:
    """The first codec (FourCC) of ``candidates`` this OpenCV build can write into an MP4.

    Probed once per process by opening a ``VideoWriter`` on a temporary file and writing
    one frame; None when none can.
    """
    import cv2

    with tempfile.TemporaryDirectory(prefix="voxlung-codec-") as d, _quiet_stderr():
        for cc in candidates:
            w = cv2.VideoWriter(os.path.join(d, f"probe-{cc}.mp4"),
                                cv2.VideoWriter_fourcc(*cc), 10.0, (64, 48))
            try:
                if w.isOpened():
                    w.write(np.zeros((48, 64, 3), np.uint8))
                    return cc
            finally:
                w.release()
    return None


def write_slice_movie(path: str | Path, frames_fn: Callable[[int], np.ndarray], n: int,
                      grid: VoxelGrid, mask: np.ndarray, *, labels: Sequence[str] = (),
                      vmax: float | None = None, fps: float = 10.0,
                      units: str = "|u| (mm)", codec: str | None = None) -> Path:
    """Write an MP4 of ``n`` frames; ``frames_fn(k)`` returns the scalar field of frame k.

    Parameters
    ----------
    frames_fn : callable ``k -> ndarray grid.shape``
        The field (e.g. ``|u(t_k)|`` in mm); evaluated twice per frame at most.
    labels : sequence of str
        Text per frame (time, pressure; ASCII).
    vmax : float, optional
        Top of the colour scale (default: the maximum over all frames inside ``mask``).
    fps : float
        Frames per second (10 → real time for 0.1 s outputs).
    units : str
        The colour bar's label (ASCII).
    codec : str, optional
        FourCC of the codec (default :func:`movie_codec`).

    Raises
    ------
    InputError
        OpenCV cannot open an MP4 writer here.
    """
    import cv2

    from voxlung.report.figures import centre_of

    path = Path(path)
    codec = codec or movie_codec()
    if codec is None:
        raise InputError(f"{path}: OpenCV cannot write MP4 here (no {' or '.join(CODECS)} "
                         "encoder); set output.movie = false")
    centre = centre_of(mask, grid.shape)
    if vmax is None:
        vmax = max(float(np.max(frames_fn(k)[mask])) for k in range(n))
    first = slice_frame(frames_fn(0), grid, mask, centre, vmax=vmax,
                        text=labels[0] if labels else "", units=units)
    h, w = first.shape[:2]
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    try:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*codec), float(fps), (w, h))
        if not writer.isOpened():
            _raise_if_refused(path, tmp)
            raise InputError(f"{path}: OpenCV cannot write MP4 here (no {codec} encoder); set "
                             "output.movie = false")
        try:
            writer.write(first)
            for k in range(1, n):
                writer.write(slice_frame(frames_fn(k), grid, mask, centre, vmax=vmax,
                                         text=labels[k] if k < len(labels) else "",
                                         units=units))
        finally:
            writer.release()
        _check_movie(path, tmp, n)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _raise_if_refused(path: Path, tmp: Path) -> None:
    """OpenCV says nothing when the file system refuses: try the file ourselves."""
    from voxlung.io.atomic import write_error

    probe = tmp.with_name(tmp.name + ".probe")
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 65536)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise write_error(exc, path, what="movie") from exc
    finally:
        probe.unlink(missing_ok=True)


def _check_movie(path: Path, tmp: Path, n: int) -> None:
    """The movie just written holds its ``n`` frames (OpenCV drops the frames it cannot
    write, a full disk included, without a word)."""
    import cv2

    from voxlung.errors import OutputWriteError

    cap = cv2.VideoCapture(str(tmp))
    try:
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if frames < n:  # a full disk is named as such; a count off by a frame or two is not
        _raise_if_refused(path, tmp)  # ours to judge (containers differ), an empty one is
    if frames == 0:
        raise OutputWriteError(f"cannot write movie {path}: it holds {frames} of its {n} "
                               "frames (is the file system full?); nothing partial was kept",
                               errno=errno.EIO, filename=path)
