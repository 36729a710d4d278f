"""What the run folder shows people: the movie's views, numbers' rounding, the headline.

The movie is decoded with OpenCV and read back on a volume whose halves differ (superior,
anterior and patient-left halves brighter): its coronal view must have superior up, its
axial view anterior up (as the PNGs, seen from the feet), patient left on the right of
both, and its colour bar must run from dark (0) at the bottom to bright (vmax) at the top.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.grid import VoxelGrid
from voxlung.report.headline import final_field, percent, sig


def _asymmetric():
    """An ellipsoid on a 3 mm lattice; the field is brighter in the superior (z up),
    anterior (y down: y → posterior in LPS) and patient-left (x up) halves."""
    g = VoxelGrid((24, 20, 28), (3.0, 3.0, 3.0), (0.0, 0.0, 0.0))
    nz, ny, nx = g.shape
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    c = (np.array(g.shape) - 1) / 2
    mask = (((z - c[0]) / (0.45 * nz)) ** 2 + ((y - c[1]) / (0.45 * ny)) ** 2
            + ((x - c[2]) / (0.45 * nx)) ** 2) < 1
    vol = 0.1 + 0.3 * (z > c[0]) + 0.3 * (y < c[1]) + 0.3 * (x > c[2])
    return g, mask, vol


def _brightness(img):
    return img.astype(float).sum(axis=-1)


def _halves(box_img, axis):
    """Mean brightness of the lit pixels in the first and the second half along ``axis``."""
    b = _brightness(box_img)
    n = b.shape[axis]
    first, second = np.split(b, [n // 2], axis=axis)
    return first[first > 30].mean(), second[second > 30].mean()


def test_the_movie_shows_its_views_as_the_pngs_do(tmp_path):
    cv2 = pytest.importorskip("cv2")
    from voxlung.report.movie import frame_layout, movie_codec, write_slice_movie

    g, mask, vol = _asymmetric()
    path = write_slice_movie(tmp_path / "m.mp4", lambda k: vol, 3, g, mask, vmax=1.0,
                             labels=["t = 0.0 s"] * 3)
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read()
    cap.release()
    assert ok, f"the movie ({movie_codec()}) cannot be decoded"
    lay = frame_layout(g)
    assert frame.shape[:2] == lay["frame"][2:]
    for view in ("coronal", "axial"):
        r, c, h, w = lay[view]
        img = frame[r:r + h, c:c + w]
        top, bottom = _halves(img, 0)
        left, right = _halves(img, 1)
        # coronal: superior up; axial: anterior up (seen from the feet, like the PNGs)
        assert top > bottom + 40, (view, top, bottom)
        assert right > left + 40, (view, left, right)  # patient left on the image right
        outside = frame[r:r + 3, c:c + 3]  # the box's corner lies outside the ellipsoid
        assert outside.max() < 40
    r, c, h, w = lay["colorbar"]
    bar = _brightness(frame[r:r + h, c:c + w])
    assert bar[: h // 10].mean() > bar[-h // 10:].mean() + 200  # bright (vmax) on top
    # view names and direction letters are drawn (white text) above each view
    for view in ("coronal", "axial"):
        r, c, h, w = lay[view]
        assert (frame[r - 34:r - 2, c - 16:c + w + 16] > 200).all(axis=-1).any(), view


def test_the_codec_is_probed_in_order_and_falls_back():
    pytest.importorskip("cv2")
    from voxlung.report import movie

    assert movie.CODECS[0] == "avc1" and movie.CODECS[-1] == "mp4v"
    assert movie.movie_codec() in movie.CODECS
    # a codec the build cannot encode is skipped for the next one; none at all: None
    assert movie.movie_codec(("zzzz", "mp4v")) == "mp4v"
    assert movie.movie_codec(("zzzz",)) is None


def test_numbers_are_rounded_to_three_significant_figures():
    assert sig(0.43712891) == "0.437"
    assert sig(2926.4) == "2930"
    assert sig(400.0) == "400"
    assert sig(9.80665) == "9.81"
    assert sig(999.6) == "1000"
    assert sig(2.1e-6) == "2.1e-06"
    assert sig(-221.6) == "-222" and sig(3.0, sign=True) == "+3"
    assert sig(None) == "—"
    assert percent(0.000281) == "0.0281 %" and percent(2.47) == "247 %"


def test_the_final_field_is_the_last_of_the_chain():
    assert final_field(["no motion", "registration", "fused", "model E*"]) == "model E*"
    assert final_field(["registration", "fused"]) == "fused"
    assert final_field(["no motion"]) is None
