"""Content-addressed images (copied or adopted), atomic descriptor files (with local features),
the descriptor cache."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os

import numpy as np
import pytest

from app.exceptions import StorageError
from app.storage import DescriptorCache, DescriptorStore, ImageStore
from app.vision.local.features import LocalFeatureConfig, PanoramaLocalFeatures
from app.vision.panorama import PanoramaFeatures
from app.vision.windows import WindowSet
from tests.support import make_test_settings


def fake_features(n_windows: int = 12, dim: int = 16, seed: int = 0) -> PanoramaFeatures:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n_windows, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    windows = WindowSet(
        descriptors=desc,
        yaw_deg=np.linspace(-180, 180, n_windows, endpoint=False),
        fov_deg=np.full(n_windows, 90.0),
        width_cells=np.full(n_windows, 2),
        start_cell=np.arange(n_windows),
    )
    return PanoramaFeatures(
        band=rng.normal(size=(dim, 3, 8)).astype(np.float32), band_top_cell=1,
        map_height_cells=4, map_width_cells=8, windows=windows, width_px=256, height_px=128,
    )


@pytest.fixture
def settings(tmp_path):
    return make_test_settings(tmp_path / "data")


def test_images_are_content_addressed_and_deduplicated(settings):
    store = ImageStore(settings.data_dir)
    data = b"\x89PNG fake image bytes" * 1000
    sha, rel = store.save_stream(io.BytesIO(data), ".PNG")
    assert sha == hashlib.sha256(data).hexdigest()
    assert rel == f"images/{sha[:2]}/{sha}.png"
    assert store.path(rel).read_bytes() == data
    assert store.save_stream(data, "png") == (sha, rel)  # bytes, same content: same file
    src = settings.data_dir / "src.bin"
    src.write_bytes(data)
    assert store.save_stream(src, "png") == (sha, rel)  # a path too
    assert os.listdir(settings.uploads_tmp_dir) == []  # no temporary file left behind
    store.delete(rel)
    assert not store.path(rel).exists()
    store.delete(rel)  # missing is fine


def test_adopt_renames_the_staged_file_into_place(settings):
    store = ImageStore(settings.data_dir)
    data = b"\xff\xd8 staged jpeg bytes" * 1000
    sha = hashlib.sha256(data).hexdigest()
    settings.uploads_tmp_dir.mkdir(parents=True, exist_ok=True)
    staged = settings.uploads_tmp_dir / "upload-1.part"
    staged.write_bytes(data)
    inode = staged.stat().st_ino
    rel = store.adopt(staged, sha, "jpg")
    assert rel == f"images/{sha[:2]}/{sha}.jpg" and not staged.exists()
    assert store.path(rel).stat().st_ino == inode  # renamed, not copied
    # The same content again: the stored file is kept, the staged one dropped.
    again = settings.uploads_tmp_dir / "upload-2.part"
    again.write_bytes(data)
    assert store.adopt(again, sha, "jpg") == rel
    assert not again.exists() and store.path(rel).stat().st_ino == inode


def test_adopt_failure_is_a_storage_error_and_consumes_the_staged_file(settings):
    store = ImageStore(settings.data_dir)
    settings.images_dir.parent.mkdir(parents=True, exist_ok=True)
    settings.images_dir.write_bytes(b"a file where the images directory should be")
    settings.uploads_tmp_dir.mkdir(parents=True, exist_ok=True)
    staged = settings.uploads_tmp_dir / "upload.part"
    staged.write_bytes(b"bytes")
    with pytest.raises(StorageError, match="could not store the image.*PANOLOC_DATA_DIR"):
        store.adopt(staged, hashlib.sha256(b"bytes").hexdigest(), "png")
    assert not staged.exists()


def test_image_paths_cannot_escape_the_data_dir(settings):
    with pytest.raises(StorageError):
        ImageStore(settings.data_dir).path("../../etc/passwd")


def test_descriptors_round_trip(settings):
    store = DescriptorStore(settings.data_dir)
    features = fake_features()
    fingerprint = {"backbone": "tiny-test", "pooling": "gem", "pooling_conf": {"p": 3.0}}
    rel = store.save(7, features, fingerprint)
    assert rel == "descriptors/7.npz" and store.exists(7)
    loaded = store.load(7)
    # int8 windows, 4-bit band on disk (tests/storage/test_descriptor_format.py: how close)
    np.testing.assert_allclose(loaded.windows.descriptors, features.windows.descriptors, atol=3e-3)
    np.testing.assert_allclose(loaded.windows.yaw_deg, features.windows.yaw_deg, atol=1e-4)
    np.testing.assert_array_equal(loaded.windows.start_cell, features.windows.start_cell)
    assert loaded.band.shape == features.band.shape
    cos = np.sum(loaded.band * features.band, 0) / np.linalg.norm(loaded.band, axis=0) \
        / np.linalg.norm(features.band, axis=0)
    assert cos.min() > 0.97  # 16 channels here; 0.98 at the model's 320
    assert loaded.band.dtype == np.float32
    assert loaded.meta == {"band_top_cell": 1, "map_height_cells": 4, "map_width_cells": 8,
                           "width_px": 256, "height_px": 128}
    assert loaded.fingerprint == fingerprint
    assert loaded.to_features().map_width_cells == 8
    store.delete(7)
    with pytest.raises(StorageError, match="missing"):
        store.load(7)


def test_corrupt_descriptor_file_is_a_storage_error(settings):
    store = DescriptorStore(settings.data_dir)
    store.save(3, fake_features(), {})
    store.path(3).write_bytes(b"not a zip")
    with pytest.raises(StorageError, match="corrupt"):
        store.load(3)


def test_unwritable_data_dir_is_a_clear_storage_error_and_leaves_nothing(settings):
    store = DescriptorStore(settings.data_dir)
    store.save(1, fake_features(), {})
    before = store.path(1).read_bytes()
    # A file where the tmp directory should be: fails even for root (unlike chmod).
    os.rmdir(settings.uploads_tmp_dir)
    settings.uploads_tmp_dir.write_bytes(b"")
    with pytest.raises(StorageError, match="writable"):
        store.save(1, fake_features(seed=5), {})
    assert store.path(1).read_bytes() == before  # the old file is intact


def test_disk_full_is_a_storage_error(settings, monkeypatch):
    store = DescriptorStore(settings.data_dir)

    def full(*_args, **_kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(StorageError, match="No space left"):
        store.save(2, fake_features(), {})
    assert not store.exists(2)
    assert os.listdir(settings.uploads_tmp_dir) == []


def test_descriptor_cache_serves_from_memory_until_forgotten(settings):
    store = DescriptorStore(settings.data_dir)
    store.save(1, fake_features(seed=1), {})
    store.save(2, fake_features(seed=2), {})
    cache = DescriptorCache(store, max_items=1)
    first = cache.load(1)
    assert cache.load(1) is first  # cached
    store.save(1, fake_features(seed=3), {})
    assert cache.load(1) is first  # the cache does not look at the file again...
    cache.forget(1)
    reread = cache.load(1)  # ...until told it changed
    np.testing.assert_allclose(reread.windows.descriptors, fake_features(seed=3).windows.descriptors,
                               atol=3e-3)  # int8 on disk
    cache.load(2)  # max_items=1: panorama 1 is evicted
    assert cache.load(1) is not reread
    cache.clear()
    store.delete(2)
    with pytest.raises(StorageError, match="missing"):
        cache.load(2)


# --- local features (geometric verification) ---------------------------------------------------


def fake_local(n: int = 40, seed: int = 0) -> PanoramaLocalFeatures:
    rng = np.random.default_rng(seed)
    lonlat = np.column_stack([rng.uniform(-180, 180, n), rng.uniform(-50, 50, n)])
    return PanoramaLocalFeatures(lonlat, rng.integers(0, 256, (n, 128)))


def test_local_features_round_trip_in_the_descriptor_file(settings):
    store = DescriptorStore(settings.data_dir)
    local = fake_local()
    store.save(1, fake_features(), {"m": 1}, local)
    stored = store.load(1)
    assert stored.local_features is not None and len(stored.local_features) == 40
    np.testing.assert_array_equal(stored.local_features.descriptors, local.descriptors)
    # lon/lat are stored as float16: within 0.125 deg at |lon| <= 180
    np.testing.assert_allclose(stored.local_features.lonlat_deg, local.lonlat_deg, atol=0.07)
    assert store.has_current_local_features(1)
    with np.load(store.path(1)) as data:  # the config that made them travels with them
        assert json.loads(data["local_config"].item()) == dataclasses.asdict(LocalFeatureConfig())


def test_absent_or_stale_local_features_load_as_none(settings):
    store = DescriptorStore(settings.data_dir)
    store.save(1, fake_features(), {})  # none (e.g. stored before they existed)
    assert store.load(1).local_features is None and not store.has_current_local_features(1)
    other = DescriptorStore(settings.data_dir, LocalFeatureConfig(max_keypoints=100))
    other.save(2, fake_features(), {}, fake_local())  # another detection config: stale
    assert other.load(2).local_features is not None
    assert store.load(2).local_features is None and not store.has_current_local_features(2)
    assert not store.has_current_local_features(3)  # no file at all


def test_local_features_are_added_in_place_keeping_the_descriptors(settings):
    store = DescriptorStore(settings.data_dir)
    store.save(1, fake_features(seed=4), {"m": 1})
    before = store.load(1)
    store.add_local_features(1, fake_local(seed=2))
    after = store.load(1)
    assert len(after.local_features) == 40 and after.fingerprint == {"m": 1}
    np.testing.assert_array_equal(after.windows.descriptors, before.windows.descriptors)
    np.testing.assert_array_equal(after.band, before.band)
    store.add_local_features(1, fake_local(n=7, seed=3))  # replaced, not appended
    assert len(store.load(1).local_features) == 7
    with pytest.raises(StorageError, match="missing"):
        store.add_local_features(9, fake_local())
    assert os.listdir(settings.uploads_tmp_dir) == []
