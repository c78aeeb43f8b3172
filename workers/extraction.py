"""What the ingestion worker does to a batch of claimed panoramas, between the claim and the
result: keep their leases, decode them, describe them, and time each stage.

- `read_stored_image`: the claimed panorama's stored bytes.
- `LeaseKeeper`: ONE background thread renews the lease of every job of the batch that has no
  outcome yet, and flags the jobs whose lease was lost (another worker took them over).
- `describe_claimed`: all of it for a batch of claimed ids, each mapped to its result or to
  what it raised.
- `decode_panorama`: a stored image -> upright RGB, JPEGs decoded directly at the reduced size
  the extraction needs (`VisionModel.panorama_decode_size_px`), then THE 2:1 check.
- `extract_batch`: the CNN runs ONCE on the batch (`VisionModel.extract_panoramas`; on a GPU
  that is what keeps it busy); should that call fail and the batch hold several panoramas,
  each is described alone, so that a bad panorama fails only its own job. Meanwhile the local
  features (SIFT) are detected on another thread (`local_features_pool`), one at a time.
- `set_worker_threads`: torch's and OpenCV's threads in a worker process;
  `local_features_pool`: the thread the local features are detected on.
- `StageTimes`: seconds per stage (``decode``, ``resize``, ``cnn``, ``windows``, ``local``,
  ``write``), summed over the panoramas a worker processed (`bench/ingest_throughput.py`
  prints them; `IngestMetrics` exports them).
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy import Engine

from app.core.config import Settings
from app.core.db import session_scope
from app.core.files import is_transient_os_error
from app.exceptions import StorageError
from app.jobs import JobQueue
from app.models import Panorama
from app.storage import ImageStore
from app.vision.imageio import decode_image
from app.vision.local.detection import extract_panorama_local
from app.vision.local.features import PanoramaLocalFeatures
from app.vision.panorama import PanoramaFeatures, check_equirectangular

logger = logging.getLogger(__name__)

#: The stages of `StageTimes`, in pipeline order.
STAGES = ("decode", "resize", "cnn", "windows", "local", "write")


@dataclass
class StageTimes:
    """Seconds spent per stage (`STAGES`), summed over panoramas: wall clock (``seconds``)
    and CPU time of the thread that ran the stage (``cpu_seconds``: on a shared machine the
    steadier figure; exact with one torch and OpenCV thread, ``PANOLOC_WORKER_THREADS=1``,
    their pools' other threads are not in it); and how many panoramas. Thread-safe (the
    local features may run on a thread of their own)."""

    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    cpu_seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    panoramas: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, stage: str, seconds: float, cpu_seconds: float) -> None:
        with self._lock:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds
            self.cpu_seconds[stage] = self.cpu_seconds.get(stage, 0.0) + cpu_seconds

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t0, time.thread_time() - c0)


@dataclass
class Extracted:
    """A panorama's descriptors, and its local features when they are stored."""

    features: PanoramaFeatures
    local: PanoramaLocalFeatures | None


class LeaseLost(Exception):
    """Another worker took the job over (our lease expired), or its panorama was deleted:
    drop our result."""


def read_stored_image(engine: Engine, images: ImageStore, panorama_id: int) -> bytes:
    """The stored image bytes of a claimed panorama; `LeaseLost` when its row is gone, a
    `StorageError` when the file is missing (permanent) or unreadable (transient when the
    storage is at fault)."""
    with session_scope(engine) as session:
        row = session.get(Panorama, panorama_id)
        if row is None:
            raise LeaseLost(f"panorama {panorama_id} was deleted")
        image_path = row.image_path
    try:
        return images.read_bytes(image_path)
    except FileNotFoundError as exc:
        raise StorageError(f"the stored image {image_path} is missing from the data "
                           "directory; upload the image again") from exc
    except OSError as exc:
        raise StorageError(f"cannot read the stored image {image_path}: {exc}",
                           transient=is_transient_os_error(exc)) from exc


class LeaseKeeper:
    """Renews the leases of a batch of jobs every ``renew_every_s`` from one thread, until
    each is `release`-d (it has its outcome) or the keeper stops (``with`` block)."""

    def __init__(self, jobs: JobQueue, panorama_ids: Iterable[int], renew_every_s: float):
        self.jobs = jobs
        self.renew_every_s = renew_every_s
        self._open = set(panorama_ids)
        self._lost: set[int] = set()
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lease-renewer", daemon=True)

    def __enter__(self) -> LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._done.set()
        self._thread.join()

    def lost(self, panorama_id: int) -> bool:
        """Whether our lease on this job ran out (another worker may hold it now)."""
        with self._lock:
            return panorama_id in self._lost

    def release(self, panorama_id: int) -> None:
        """Stop renewing this job's lease (its outcome is being recorded)."""
        with self._lock:
            self._open.discard(panorama_id)

    def _run(self) -> None:
        while not self._done.wait(self.renew_every_s):
            with self._lock:
                open_ids = sorted(self._open)
            for pid in open_ids:
                try:
                    if not self.jobs.renew(pid):
                        with self._lock:
                            self._lost.add(pid)
                            self._open.discard(pid)
                except Exception:  # a DB hiccup: try again at the next tick
                    logger.exception("could not renew the lease on panorama %d", pid)


def decode_panorama(data: bytes, model, max_pixels: int, with_local: bool) -> np.ndarray:
    """A stored panorama's bytes -> upright ``H x W x 3`` uint8 RGB, at the reduced size the
    extraction needs when it is a JPEG (EXIF orientation applied, as at the upload), checked
    2:1 (`check_equirectangular`)."""
    decoded = decode_image(data, max_pixels, "PANOLOC_MAX_PANORAMA_PIXELS",
                           min_size_px=model.panorama_decode_size_px(with_local))
    check_equirectangular(decoded.width, decoded.height, model.aspect_tolerance)
    return decoded.rgb


@functools.cache
def local_features_pool() -> ThreadPoolExecutor:
    """The process's one thread for the workers' local features (`extract_batch`): SIFT on
    one core while the CNN runs on the model's thread, one heavy OpenCV call at a time."""
    return ThreadPoolExecutor(1, thread_name_prefix="panoloc-local")


def set_worker_threads(n_threads: int) -> None:
    """Threads of torch (intra-op) and OpenCV for this process; 0 leaves their defaults
    (every core). For a standalone worker process only: the API's would change too."""
    if n_threads > 0:
        import cv2
        import torch

        torch.set_num_threads(n_threads)
        cv2.setNumThreads(n_threads)


def describe_claimed(
    engine: Engine, images: ImageStore, model, panorama_ids: Sequence[int], settings: Settings,
    times: StageTimes, local_pool: Executor,
) -> dict[int, Extracted | Exception]:
    """Read and decode each claimed panorama (`read_stored_image`, `decode_panorama`), then
    `extract_batch` those that decoded; every id maps to its result or to what it raised."""
    with_local = settings.geometric_verification
    out: dict[int, Extracted | Exception] = {}
    decoded = {}
    for pid in panorama_ids:
        try:
            with times.timed("decode"):
                decoded[pid] = decode_panorama(read_stored_image(engine, images, pid), model,
                                               settings.max_panorama_pixels, with_local)
        except Exception as exc:
            out[pid] = exc
    out.update(extract_batch(model, decoded, with_local, times, local_pool))
    return {pid: out[pid] for pid in panorama_ids}


def extract_batch(
    model, images: dict[int, np.ndarray], with_local: bool, times: StageTimes,
    local_pool: Executor,
) -> dict[int, Extracted | Exception]:
    """Descriptors (one CNN call for the batch) and, with ``with_local``, local features of
    each panorama, detected on ``local_pool`` WHILE the CNN runs on the model's thread
    (OpenCV's SIFT and torch each on a core of their own); a panorama whose extraction
    raised maps to the exception (module docstring)."""
    ids = list(images)
    local: dict[int, Future] = {}
    if with_local:
        local = {pid: local_pool.submit(_local_features, model, images[pid], times) for pid in ids}
    out: dict[int, Extracted | Exception] = {}
    for pid, result in zip(ids, _features(model, [images[pid] for pid in ids], times)):
        try:
            features = local[pid].result() if pid in local else None
        except Exception as exc:
            features = exc
        if isinstance(result, Exception) or isinstance(features, Exception):
            out[pid] = result if isinstance(result, Exception) else features
        else:
            out[pid] = Extracted(result, features)
    return out


def _local_features(model, image: np.ndarray, times: StageTimes) -> PanoramaLocalFeatures:
    with times.timed("local"):
        return extract_panorama_local(image, model.local_config)


def _features(model, images: Sequence[np.ndarray],
              times: StageTimes) -> list[PanoramaFeatures | Exception]:
    wall_ms: dict[str, float] = {}
    cpu_ms: dict[str, float] = {}
    try:
        try:
            return list(model.extract_panoramas(images, timings_ms=wall_ms, cpu_timings_ms=cpu_ms))
        finally:
            for stage, ms in wall_ms.items():
                times.add(stage, ms / 1e3, cpu_ms.get(stage, 0.0) / 1e3)
    except Exception as exc:
        if len(images) == 1:
            return [exc]
        logger.warning("a batch of %d panoramas failed (%s: %s); describing them one by one",
                       len(images), type(exc).__name__, exc)
    return [result for image in images for result in _features(model, [image], times)]
