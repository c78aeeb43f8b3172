"""Gnomonic rendering: directions follow the conventions, the seam is invisible."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision.projection import gnomonic_views, render_perspective


def _random_pano(height: int = 180, width: int = 360, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def _smooth_pano(height: int = 180, width: int = 360, seed: int = 0) -> np.ndarray:
    """Smooth but non-repetitive; circularly continuous across the seam."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (height // 10, width // 10, 3), dtype=np.uint8)
    tiled = np.concatenate([small, small, small], axis=1)  # blur circularly, crop the middle
    big = cv2.resize(tiled, (3 * width, height), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[:, width : 2 * width])


@pytest.mark.parametrize("yaw_deg, pitch_deg", [(37.5, 0.5), (-120.5, 19.5), (90.5, -30.5), (179.5, 0.5)])
def test_centre_pixel_looks_at_yaw_and_pitch(yaw_deg, pitch_deg):
    pano = _random_pano()  # 1 px per degree: these angles are pixel centres
    view = render_perspective(pano, yaw_deg, pitch_deg, 60.0, 121, 91)
    col = (yaw_deg + 180.0) / 360.0 * 360 - 0.5
    row = (90.0 - pitch_deg) / 180.0 * 180 - 0.5
    assert col == pytest.approx(round(col)) and row == pytest.approx(round(row))
    col, row = round(col), round(row)
    np.testing.assert_array_equal(view[45, 60], pano[row, col])


def test_positive_yaw_turns_right_and_positive_pitch_looks_up():
    pano = np.zeros((180, 360, 3), np.uint8)
    pano[:, 180 + 20 : 180 + 40] = (255, 0, 0)  # a red stripe at yaw 20..40
    pano[40:60, :] = (0, 255, 0)  # a green band at pitch 30..50
    view = render_perspective(pano, 0.0, 0.0, 120.0, 101, 101)
    assert view[50, 50 + 20, 0] == 255 and view[50, 50 - 20, 0] == 0  # red on the right
    view = render_perspective(pano, 0.0, 40.0, 30.0, 31, 31)
    assert tuple(view[15, 15]) == (0, 255, 0)


def test_seam_is_seamless():
    pano = _smooth_pano()
    rolled = np.roll(pano, 180, axis=1)  # rolled yaw 0 = original yaw 180
    at_seam = render_perspective(pano, 180.0, 0.0, 90.0, 256, 192).astype(int)
    at_centre = render_perspective(rolled, 0.0, 0.0, 90.0, 256, 192).astype(int)
    assert np.abs(at_seam - at_centre).max() <= 1
    np.testing.assert_array_equal(
        at_seam, render_perspective(pano, -180.0, 0.0, 90.0, 256, 192).astype(int)
    )
    # Half a pixel past the last column blends it with the first: no border colour.
    between = render_perspective(pano, 180.0, 0.5, 10.0, 1, 1, antialias=False).astype(int)[0, 0]
    assert np.abs(between - (pano[89, -1].astype(int) + pano[89, 0]) / 2).max() <= 1


def test_straight_vertical_line_stays_straight():
    pano = np.zeros((360, 720, 3), np.uint8)
    pano[:, 360 + 60 : 360 + 62] = 255  # meridian at yaw 30: a vertical line in any level view
    view = render_perspective(pano, 0.0, 0.0, 100.0, 201, 151)
    cols = [np.flatnonzero(view[r, :, 0] > 128).mean() for r in range(0, 151, 10)]
    assert np.ptp(cols) < 1.0


def test_antialiasing_of_a_dense_panorama_averages_instead_of_aliasing():
    pano = _random_pano(720, 1440)  # 4 px/deg of pure noise; the 64 px view has ~0.56 px/deg
    small = cv2.resize(pano, (360, 180), interpolation=cv2.INTER_AREA)
    expected = render_perspective(small, 20.0, 5.0, 90.0, 64, 48, antialias=False).astype(int)
    smooth = render_perspective(pano, 20.0, 5.0, 90.0, 64, 48).astype(int)
    aliased = render_perspective(pano, 20.0, 5.0, 90.0, 64, 48, antialias=False).astype(int)
    assert np.abs(smooth - expected).mean() < 0.5 * np.abs(aliased - expected).mean()


def test_gnomonic_views_yaws_and_sizes():
    pano = _smooth_pano()
    views = gnomonic_views(pano, 4, 90.0, 32)
    assert [yaw for yaw, _ in views] == [-180.0, -90.0, 0.0, 90.0]
    assert all(v.shape == (32, 32, 3) for _, v in views)
    views = gnomonic_views(pano, 8, 90.0, (40, 30))
    assert [yaw for yaw, _ in views] == [-180.0 + 45.0 * i for i in range(8)]
    assert views[2][1].shape == (30, 40, 3)
    np.testing.assert_array_equal(views[2][1], render_perspective(pano, -90.0, 0.0, 90.0, 40, 30))


def test_bad_arguments():
    with pytest.raises(ValueError, match="fov_deg"):
        render_perspective(_random_pano(), 0, 0, 180.0, 10, 10)
    with pytest.raises(ValueError, match="n_views"):
        gnomonic_views(_random_pano(), 0)


def test_a_view_rendered_in_bands_of_rows_equals_one_rendered_at_once(monkeypatch):
    """The ray maps are computed a band of rows at a time (their ~80 bytes a pixel made a
    2048 x 1536 view cost +241 MB); the pixels must not depend on the bands."""
    import app.vision.projection as projection

    pano = np.random.default_rng(5).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    monkeypatch.setattr(projection, "RAY_BAND_PX", 1 << 30)
    whole = projection.render_perspective(pano, 33.0, 12.0, 80.0, 50, 37)
    monkeypatch.setattr(projection, "RAY_BAND_PX", 50 * 4 + 7)  # 4 rows a band, 37 = 9*4 + 1
    banded = projection.render_perspective(pano, 33.0, 12.0, 80.0, 50, 37)
    np.testing.assert_array_equal(banded, whole)
