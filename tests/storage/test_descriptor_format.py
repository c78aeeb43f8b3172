"""The descriptor file's two formats: format 2 written and read back within tolerance,
format-1 files (float32 windows, float16 band) still read as they were, sizes bounded."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.exceptions import StorageError
from app.storage import DescriptorStore
from app.storage.descriptors import DESCRIPTOR_FORMAT_VERSION
from app.vision.local.features import LocalFeatureConfig, PanoramaLocalFeatures
from app.vision.panorama import PanoramaFeatures
from app.vision.windows import WindowSet
from tests.support import make_test_settings

#: The default model's shapes: 3 FOVs x 48 windows of 320 dimensions, a 320 x 16 x 48 band.
N_WINDOWS, DIM, BAND_ROWS, MAP_WIDTH = 144, 320, 16, 48
FINGERPRINT = {"backbone": "tiny-test", "pooling": "gem", "pooling_conf": {"p": 3.0}}


def features(seed: int = 0) -> PanoramaFeatures:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(N_WINDOWS, DIM)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    windows = WindowSet(
        descriptors=desc,
        yaw_deg=np.tile(np.linspace(-180, 180, 48, endpoint=False), 3).astype(np.float32),
        fov_deg=np.repeat([60.0, 90.0, 120.0], 48).astype(np.float32),
        width_cells=np.repeat([8, 12, 16], 48),
        start_cell=np.tile(np.arange(48), 3),
    )
    band = (rng.normal(size=(DIM, BAND_ROWS, MAP_WIDTH)) * 3).astype(np.float32)
    return PanoramaFeatures(band=band, band_top_cell=4, map_height_cells=24,
                            map_width_cells=MAP_WIDTH, windows=windows, width_px=1536, height_px=768)


def local(n: int = LocalFeatureConfig().max_keypoints, seed: int = 0) -> PanoramaLocalFeatures:
    rng = np.random.default_rng(seed)
    lonlat = np.column_stack([rng.uniform(-180, 180, n), rng.uniform(-50, 50, n)])
    return PanoramaLocalFeatures(lonlat, rng.integers(0, 256, (n, 128)))


def write_format_1(store: DescriptorStore, panorama_id: int, feats: PanoramaFeatures,
                   fingerprint: dict) -> None:
    """A file as `DescriptorStore.save` wrote it before format 2 (the arrays of that code)."""
    w = feats.windows
    store.descriptors_dir.mkdir(parents=True, exist_ok=True)
    np.savez(
        store.path(panorama_id),
        format_version=np.int32(1),
        descriptors=np.asarray(w.descriptors, dtype=np.float32),
        yaw_deg=np.asarray(w.yaw_deg, dtype=np.float32),
        fov_deg=np.asarray(w.fov_deg, dtype=np.float32),
        width_cells=np.asarray(w.width_cells, dtype=np.int32),
        start_cell=np.asarray(w.start_cell, dtype=np.int32),
        band=np.asarray(feats.band, dtype=np.float16),
        band_top_cell=np.int32(feats.band_top_cell),
        map_height_cells=np.int32(feats.map_height_cells),
        map_width_cells=np.int32(feats.map_width_cells),
        width_px=np.int32(feats.width_px),
        height_px=np.int32(feats.height_px),
        fingerprint=np.array(json.dumps(fingerprint, sort_keys=True, default=str)),
    )


def cell_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    return (a * b).sum(0) / np.linalg.norm(a, axis=0) / np.linalg.norm(b, axis=0)


@pytest.fixture
def store(tmp_path):
    return DescriptorStore(make_test_settings(tmp_path / "data").data_dir)


def test_format_2_round_trip_within_tolerance(store):
    feats = features()
    store.save(5, feats, FINGERPRINT, local())
    with np.load(store.path(5)) as data:
        assert int(data["format_version"]) == DESCRIPTOR_FORMAT_VERSION == 2
        assert data["window_codes"].dtype == np.int8 and data["band_codes"].dtype == np.uint8
        assert "descriptors" not in data.files and "band" not in data.files
    loaded = store.load(5)
    assert loaded.windows.descriptors.dtype == np.float32 and loaded.band.dtype == np.float32
    np.testing.assert_allclose(loaded.windows.descriptors, feats.windows.descriptors, atol=2e-3)
    assert loaded.band.shape == feats.band.shape
    cos = cell_cosines(feats.band, loaded.band)
    assert cos.mean() > 0.99 and cos.min() > 0.98
    np.testing.assert_array_equal(loaded.windows.fov_deg, feats.windows.fov_deg)
    np.testing.assert_array_equal(loaded.windows.start_cell, feats.windows.start_cell)
    assert loaded.meta == {"band_top_cell": 4, "map_height_cells": 24, "map_width_cells": 48,
                           "width_px": 1536, "height_px": 768}
    assert loaded.fingerprint == FINGERPRINT
    assert len(loaded.local_features) == LocalFeatureConfig().max_keypoints
    # Saving what was read loses little more (a rewrite does not drift).
    store.save(6, loaded.to_features(), FINGERPRINT)
    again = store.load(6)
    np.testing.assert_allclose(again.windows.descriptors, feats.windows.descriptors, atol=3e-3)
    assert cell_cosines(feats.band, again.band).min() > 0.98


def test_a_format_1_file_reads_as_before(store):
    feats = features(seed=1)
    write_format_1(store, 3, feats, FINGERPRINT)
    loaded = store.load(3)
    np.testing.assert_array_equal(loaded.windows.descriptors, feats.windows.descriptors)
    np.testing.assert_array_equal(loaded.band, feats.band.astype(np.float16).astype(np.float32))
    assert loaded.fingerprint == FINGERPRINT and loaded.local_features is None
    # Adding local features keeps the file's format and its arrays as they were.
    store.add_local_features(3, local(n=30))
    with np.load(store.path(3)) as data:
        assert int(data["format_version"]) == 1 and data["band"].dtype == np.float16
    after = store.load(3)
    np.testing.assert_array_equal(after.windows.descriptors, feats.windows.descriptors)
    np.testing.assert_array_equal(after.band, loaded.band)
    assert len(after.local_features) == 30


def test_upgrade_format_re_encodes_a_format_1_file_keeping_its_local_features(store):
    feats, loc = features(seed=3), local(n=50)
    write_format_1(store, 8, feats, FINGERPRINT)
    store.add_local_features(8, loc)
    old_size = store.path(8).stat().st_size
    assert store.upgrade_format(8) is True
    with np.load(store.path(8)) as data:
        assert int(data["format_version"]) == 2 and "band" not in data.files
    assert store.path(8).stat().st_size < old_size / 3
    up = store.load(8)
    assert up.fingerprint == FINGERPRINT and store.has_current_local_features(8)
    np.testing.assert_array_equal(up.local_features.descriptors, loc.descriptors)
    np.testing.assert_allclose(up.windows.descriptors, feats.windows.descriptors, atol=2e-3)
    assert cell_cosines(feats.band, up.band).min() > 0.98
    assert store.upgrade_format(8) is False  # current already: left alone
    with pytest.raises(StorageError, match="missing"):
        store.upgrade_format(77)


def test_a_file_of_an_unknown_format_is_a_storage_error(store):
    store.save(4, features(), FINGERPRINT)
    with np.load(store.path(4)) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(store.path(4), **{**arrays, "format_version": np.int32(99)})
    with pytest.raises(StorageError, match="format 99.*reads formats 1, 2"):
        store.load(4)


def test_a_panorama_of_the_default_model_takes_at_most_256_kib(store):
    feats, loc = features(seed=2), local()  # the most keypoints the detector keeps
    store.save(1, feats, FINGERPRINT, loc)
    write_format_1(store, 2, feats, FINGERPRINT)
    store.add_local_features(2, loc)
    new, old = store.path(1).stat().st_size, store.path(2).stat().st_size
    assert new <= 256 * 1024, new
    assert old > 700_000  # format 1: about 740 KB
    with np.load(store.path(1)) as data:
        part = {k: data[k].nbytes for k in data.files}
    assert part["band_codes"] == DIM * BAND_ROWS * MAP_WIDTH // 2  # 4 bits a value
    assert part["window_codes"] == N_WINDOWS * DIM  # 1 byte a value
