"""Local features of panoramas and queries: positions, budget, storage arrays, bearings."""

from __future__ import annotations

import io
import math

import cv2
import numpy as np
import pytest

from app.exceptions import InvalidInputError
from app.vision.local.detection import (
    extract_panorama_local,
    extract_query_local,
    mercator_band,
    query_detect_size_px,
    sector_top,
)
from app.vision.local.features import (
    ARRAY_KEYS,
    LocalFeatureConfig,
    PanoramaLocalFeatures,
    lonlat_to_bearing,
    pixel_bearings,
    rootsift,
)
from app.vision.projection import render_perspective
from tests.support.images import synthetic_panorama

WIDTH = 1152  # the default detection width: no resize in most tests


@pytest.fixture(scope="module")
def pano():
    return synthetic_panorama(1, WIDTH // 2)


@pytest.fixture(scope="module")
def features(pano):
    return extract_panorama_local(pano)


def _blobs_panorama(points_deg: list[tuple[float, float]], width: int = WIDTH) -> np.ndarray:
    """Grey panorama with a dark disc (radius 3° on the sphere) at each (lon, lat)."""
    height = width // 2
    lon = (np.arange(width) + 0.5) / width * 360.0 - 180.0
    lat = 90.0 - (np.arange(height) + 0.5) / height * 180.0
    rays = lonlat_to_bearing(np.stack(np.meshgrid(lon, lat), axis=-1).reshape(-1, 2))
    img = np.full(height * width, 200, np.uint8)
    for p in points_deg:
        centre = lonlat_to_bearing(np.array([p]))[0]
        img[rays @ centre > math.cos(math.radians(3.0))] = 40
    return np.repeat(img.reshape(height, width)[:, :, None], 3, axis=2)


@pytest.mark.parametrize("finest_octave", [False, True], ids=["halved", "finest-octave"])
def test_keypoints_land_where_the_blobs_are_including_across_the_seam(finest_octave):
    # Halved (the default): detected on the band at half size, positions mapped back to the
    # detection grid; they must land on the blobs as the full-size detection's do.
    points = [(0.0, 0.0), (60.0, 30.0), (-100.0, -40.0), (179.5, 10.0)]
    config = LocalFeatureConfig(panorama_finest_octave=finest_octave)
    feats = extract_panorama_local(_blobs_panorama(points), config)
    for lon, lat in points:
        centre = lonlat_to_bearing(np.array([[lon, lat]]))[0]
        d = np.degrees(np.arccos(np.clip(feats.bearings() @ centre, -1, 1)))
        assert d.min() < 0.5, f"no keypoint within 0.5° of ({lon}, {lat}); nearest {d.min():.2f}°"


def test_panorama_features_are_bounded_in_count_band_and_bytes(features):
    config = LocalFeatureConfig()
    assert 100 < len(features) <= config.max_keypoints
    assert np.all(np.abs(features.lonlat_deg[:, 1]) <= config.band_lat_deg + 0.5)
    assert np.all((features.lonlat_deg[:, 0] >= -180) & (features.lonlat_deg[:, 0] < 180))
    assert features.nbytes <= config.max_keypoints * (128 + 4) <= 64_000
    assert features.descriptors.dtype == np.uint8


def test_budget_is_spread_over_headings():
    # Half the panorama is busy, half nearly plain: the plain half keeps its share.
    busy = synthetic_panorama(3, WIDTH // 2)
    plain = cv2.GaussianBlur(synthetic_panorama(4, WIDTH // 2), (0, 0), 6)
    img = np.concatenate([busy[:, : WIDTH // 2], plain[:, WIDTH // 2 :]], axis=1)
    config = LocalFeatureConfig(max_keypoints=120, n_sectors=8)
    feats = extract_panorama_local(img, config)
    right = np.count_nonzero(feats.lonlat_deg[:, 0] >= 0)
    everything = extract_panorama_local(img, LocalFeatureConfig(max_keypoints=10_000))
    right_all = np.count_nonzero(everything.lonlat_deg[:, 0] >= 0)
    assert right >= min(right_all, 50)


def test_sector_top_takes_each_sectors_strongest_then_the_rest():
    lon = np.array([-170.0, -160.0, -150.0, 10.0, 20.0, 30.0])
    response = np.array([9.0, 8.0, 7.0, 1.0, 2.0, 0.5])
    assert sector_top(lon, response, 4, 2).tolist() == [0, 1, 3, 4]
    assert sector_top(lon, response, 10, 2).tolist() == list(range(6))


def test_arrays_round_trip(features):
    arrays = features.to_arrays()
    assert set(arrays) == set(ARRAY_KEYS)
    assert arrays[ARRAY_KEYS[0]].dtype == np.float16 and arrays[ARRAY_KEYS[1]].dtype == np.uint8
    back = PanoramaLocalFeatures.from_arrays(arrays)
    np.testing.assert_array_equal(back.descriptors, features.descriptors)
    np.testing.assert_allclose(back.lonlat_deg, features.lonlat_deg, atol=0.07)
    buf = io.BytesIO()  # as the storage layer will keep them: next to the windows in an .npz
    np.savez(buf, windows=np.zeros(3), **arrays)
    with np.load(io.BytesIO(buf.getvalue())) as npz:
        np.testing.assert_array_equal(PanoramaLocalFeatures.from_arrays(npz).descriptors, features.descriptors)
    with pytest.raises(KeyError, match="local_sift"):
        PanoramaLocalFeatures.from_arrays({ARRAY_KEYS[0]: arrays[ARRAY_KEYS[0]]})


def test_mercator_band_samples_the_latitude_of_each_row():
    img = np.tile(np.arange(512, dtype=np.float32)[:, None], (1, 1024))  # value = equirect row
    band, y_top = mercator_band(img, 55.0)
    px_per_rad = 1024 / (2 * math.pi)
    assert band.shape == (math.ceil(2 * y_top * px_per_rad), 1024)
    for lat_deg in (0.0, 30.0, -50.0):
        y = math.log(math.tan(math.pi / 4 + math.radians(lat_deg) / 2))
        row = (y_top - y) * px_per_rad - 0.5
        expected = (90.0 - lat_deg) / 180.0 * 512 - 0.5  # equirect row of that latitude
        got = np.interp(row, np.arange(band.shape[0]), band[:, 0])
        assert got == pytest.approx(expected, abs=0.6)


def test_query_bearings_follow_the_pinhole():
    # OpenCV coordinates (pixel centres at integers): the image centre, and the right border.
    px = np.array([[319.5, 239.5], [639.5, 239.5]])
    b = pixel_bearings(px, 640, 480, 90.0)
    np.testing.assert_allclose(b[0], [0, 0, 1], atol=1e-9)
    assert math.degrees(math.atan2(b[1, 0], b[1, 2])) == pytest.approx(45.0)


def test_query_is_detected_at_the_panoramas_scale_never_enlarged():
    config = LocalFeatureConfig()
    w, h = query_detect_size_px(640, 480, 90.0, config)
    focal = w / 2 / math.tan(math.radians(45))
    assert focal == pytest.approx(config.detect_px_per_deg * 180 / math.pi, rel=0.01)
    assert h == round(w * 0.75)
    assert query_detect_size_px(120, 90, 90.0, config) == (120, 90)
    assert max(query_detect_size_px(4000, 3000, 170.0, config)) <= config.max_side_px


def test_query_features_are_rootsift_bearings(pano):
    view = render_perspective(pano, 30.0, 0.0, 80.0, 640, 480)
    q = extract_query_local(view, 80.0)
    assert 20 < len(q) <= LocalFeatureConfig().max_query_keypoints
    np.testing.assert_allclose(np.linalg.norm(q.bearings, axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(q.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(q.bearings[:, 2] > math.cos(math.radians(60)))  # inside the FOV


def test_textureless_images_give_no_features():
    flat = np.full((512, 1024, 3), 128, np.uint8)
    assert len(extract_panorama_local(flat)) == 0
    assert len(extract_query_local(flat[:240, :320], 70.0)) == 0


def test_rootsift_is_unit_norm_and_zero_safe():
    x = np.array([[0] * 128, [1] * 128], dtype=np.uint8)
    r = rootsift(x)
    assert np.all(r[0] == 0) and np.linalg.norm(r[1]) == pytest.approx(1.0)


def test_bad_input_is_refused():
    with pytest.raises(InvalidInputError, match="H x W x 3"):
        extract_panorama_local(np.zeros((10, 20, 4), np.uint8))
    with pytest.raises(ValueError, match="fov_deg"):
        extract_query_local(np.zeros((48, 64, 3), np.uint8), 190.0)
    with pytest.raises(ValueError, match="detect_width_px"):
        LocalFeatureConfig(detect_width_px=33)
    with pytest.raises(ValueError, match="band_lat_deg"):
        LocalFeatureConfig(band_lat_deg=95)
