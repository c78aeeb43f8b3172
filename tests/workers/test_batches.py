"""Batches of claimed panoramas (`workers.extraction`): one CNN call, per-job outcomes, the
same descriptors as one job at a time; and JPEGs decoded at a reduced size describe a real
panorama as the full decode does."""

from __future__ import annotations

import io
import time

import cv2
import numpy as np
import pytest
from PIL import Image

from app.core.db import session_scope
from app.exceptions import InvalidInputError
from app.models import Panorama, PanoramaStatus
from app.services.model import VisionModel
from app.storage import DescriptorStore
from app.vision.imageio import decode_image
from tests.support import REPO_ROOT, insert_panorama, make_test_settings
from tests.support.images import encode, textured_rgb
from workers.extraction import STAGES, LeaseKeeper, decode_panorama
from workers.ingest import Worker

SHARED = REPO_ROOT.parent / "shared" / "data" / "cc0-panoramas"


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return VisionModel.from_settings(make_test_settings(tmp_path_factory.mktemp("m")))


def statuses(engine, ids):
    with session_scope(engine) as session:
        return [session.get(Panorama, pid).status for pid in ids]


class _FailsOnDark:
    """The real model, except that a CNN call holding a dark panorama raises (as a bug that
    only one image triggers would)."""

    def __init__(self, model):
        self.model = model
        self.calls: list[int] = []

    def __getattr__(self, name):
        return getattr(self.model, name)

    def extract_panoramas(self, images, timings_ms=None, cpu_timings_ms=None):
        self.calls.append(len(images))
        if any(image.mean() < 20 for image in images):
            raise RuntimeError("kernel crashed on this image (simulated)")
        return self.model.extract_panoramas(images, timings_ms, cpu_timings_ms)


def test_a_batch_runs_the_cnn_once_and_stores_what_one_at_a_time_stores(
    db_settings, db_engine, queue_panorama, model
):
    ids = [queue_panorama(seed) for seed in (31, 32, 33)]
    batched = db_settings.model_copy(update={"worker_batch_size": 3})
    counting = _FailsOnDark(model)
    worker = Worker(batched, worker_id="b", engine=db_engine, model=counting)
    assert worker.run_once() and worker.run_once() is False
    assert counting.calls == [3]  # one CNN call for the three
    assert statuses(db_engine, ids) == [PanoramaStatus.READY.value] * 3
    assert worker.stage_times.panoramas == 3 and set(STAGES) <= set(worker.stage_times.seconds)
    assert all(worker.stage_times.seconds[s] > 0 for s in ("decode", "cnn", "local", "write"))
    store = DescriptorStore(db_settings.data_dir)
    for pid in ids:  # the same as describing each alone
        rgb = decode_panorama((db_settings.data_dir / _image_path(db_engine, pid)).read_bytes(),
                              model, db_settings.max_panorama_pixels, with_local=True)
        single = model.extract_panoramas([rgb])[0]
        stored = store.load(pid)
        # int8 windows, 4-bit band on disk (tests/storage/test_descriptor_format.py)
        np.testing.assert_allclose(stored.windows.descriptors, single.windows.descriptors, atol=3e-3)
        cos = np.sum(stored.band * single.band, 0) / np.linalg.norm(stored.band, axis=0) \
            / np.linalg.norm(single.band, axis=0)
        assert cos.min() > 0.97
        np.testing.assert_array_equal(stored.local_features.descriptors,
                                      model.extract_panorama_local(rgb).descriptors)


def _image_path(engine, pid):
    with session_scope(engine) as session:
        return session.get(Panorama, pid).image_path


def test_one_bad_panorama_fails_only_its_own_job_in_a_batch(db_settings, db_engine, model):
    good = [insert_panorama(db_settings, db_engine, encode(textured_rgb(128, 64, s), "PNG"))
            for s in (41, 42)]
    dark = insert_panorama(db_settings, db_engine, encode(np.full((64, 128, 3), 5, np.uint8), "PNG"))
    broken = insert_panorama(db_settings, db_engine, b"not an image", ext="jpg")
    settings = db_settings.model_copy(update={"worker_batch_size": 4, "worker_max_attempts": 1})
    flaky = _FailsOnDark(model)
    worker = Worker(settings, worker_id="b", engine=db_engine, model=flaky)
    assert worker.run_once()
    # The broken file failed at decode; the batch call failed on the dark one, then each of
    # the three decoded panoramas was described alone.
    assert flaky.calls == [3, 1, 1, 1]
    assert statuses(db_engine, good) == [PanoramaStatus.READY.value] * 2
    assert statuses(db_engine, [dark, broken]) == [PanoramaStatus.FAILED.value] * 2
    with session_scope(db_engine) as session:
        assert "kernel crashed" in session.get(Panorama, dark).error
        assert session.get(Panorama, broken).error
    assert worker.backoff_until == 0.0  # not a storage failure: no pause


def test_the_lease_keeper_renews_open_jobs_and_flags_lost_ones():
    class Jobs:
        def __init__(self):
            self.renewed: list[int] = []

        def renew(self, pid):
            self.renewed.append(pid)
            return pid != 2  # another worker took job 2 over

    jobs = Jobs()
    with LeaseKeeper(jobs, [1, 2, 3], renew_every_s=0.01) as leases:
        leases.release(3)  # finished: no longer renewed
        time.sleep(0.1)
        assert leases.lost(2) and not leases.lost(1)
    assert 3 not in jobs.renewed and jobs.renewed.count(2) == 1 and jobs.renewed.count(1) > 1


def test_decode_panorama_asks_for_the_size_the_extraction_needs(model):
    # Test model: 256 x 128 panoramas; local features detected at 1152 x 576.
    assert model.panorama_decode_size_px(with_local=False) == (256, 128)
    assert model.panorama_decode_size_px(with_local=True) == (1152, 576)
    jpeg = encode(textured_rgb(2400, 1200, 7), "JPEG")
    # libjpeg reduces by 1/2, 1/4 or 1/8: the largest that keeps at least that size.
    assert decode_panorama(jpeg, model, 1 << 26, with_local=False).shape == (150, 300, 3)
    assert decode_panorama(jpeg, model, 1 << 26, with_local=True).shape == (600, 1200, 3)
    with pytest.raises(InvalidInputError, match="2:1"):
        decode_panorama(encode(textured_rgb(2400, 1500, 7), "JPEG"), model, 1 << 26, True)


@pytest.mark.slow
def test_a_real_panorama_decoded_at_a_reduced_size_has_the_same_descriptors():
    """The bundled Lite0 on a shared panorama as a 4096 x 2048 JPEG: decoded at 3/8, the CNN's
    1536 x 768 (what the worker does), against the full decode resized to it (INTER_AREA)."""
    path = SHARED / "humus_yokohama3.jpg"
    if not path.exists():
        pytest.skip(f"shared panoramas not found at {SHARED}")
    from app.core.config import Settings

    real = VisionModel.from_settings(Settings(_env_file=None))
    src = np.asarray(Image.open(path).convert("RGB"))
    buf = io.BytesIO()
    Image.fromarray(cv2.resize(src, (4096, 2048), interpolation=cv2.INTER_CUBIC)).save(
        buf, "JPEG", quality=92)
    data = buf.getvalue()
    full = decode_image(data, 1 << 26).rgb
    reduced = decode_panorama(data, real, 1 << 26, with_local=True)
    assert reduced.shape == (768, 1536, 3)
    a, b = real.extract_panoramas([full, reduced])
    cosine = np.sum(a.windows.descriptors * b.windows.descriptors, axis=1)
    assert cosine.min() > 0.99, cosine.min()  # measured 0.998
    band_cosine = float(np.sum(a.band * b.band) / np.linalg.norm(a.band) / np.linalg.norm(b.band))
    assert band_cosine > 0.99, band_cosine  # measured 0.996
    la, lb = real.extract_panorama_local(full), real.extract_panorama_local(reduced)
    gap_deg = np.abs(la.lonlat_deg[:, None] - lb.lonlat_deg[None]).max(axis=2).min(axis=1)
    # Fewer than the budget (480) on this panorama, and not exactly as many: 428 vs 411.
    assert abs(len(lb) - len(la)) <= 0.1 * len(la), (len(la), len(lb))
    assert (gap_deg < 0.2).mean() > 0.8, (gap_deg < 0.2).mean()  # measured 0.94 (0.87 with SIFT's finest octave)
