"""Perspective views rendered from stored panoramas (to show a person what matched), and the
cache of decoded, downscaled panoramas that views and query re-ranking share.

Bounded memory: a view is rendered from the panorama downscaled to about what the view
needs (`view_pano_width_px`: its centre's pixels per degree times 360, rounded up to one of
a few widths so that views share cache entries, at most ``VIEW_PANO_MAX_WIDTH_PX``), decoded
at reduced scale from the start (`app.vision.imageio.decode_image`), once per panorama and
width however many clients ask at once. The decode and the rendering reserve their bytes from
the memory budget that queries use (`app.services.admission.MemoryBudget`), and the cache
holds at most ``view_cache_mb``. At most one view per two CPU cores is decoded and rendered
at once (`RenderSlots`; the others wait), so that views leave the CPU to queries.

A view's URL does not name the panorama's version: a PATCH of ``heading_deg`` (or a new
panorama under a reused id) changes the image at the same URL. Views are therefore sent with
an ETag made of what determines the pixels (the image's SHA-256, the heading, the request's
parameters) and ``Cache-Control: private, no-cache``: a client revalidates, and a 304 costs
no rendering.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import cv2
import numpy as np
from sqlalchemy.orm import Session

from app.exceptions import (
    InvalidInputError,
    NotFoundError,
    OverloadedError,
    StorageError,
)
from app.models import Panorama
from app.services.admission import MemoryBudget
from app.vision.imageio import decode_image, encode_jpeg, probe_image
from app.vision.projection import render_perspective

logger = logging.getLogger(__name__)

#: Views are rendered from the panorama resized to at most this width (px): enough detail
#: for a 1280 px wide view at 110° FOV, a fraction of the memory of an 8K original.
VIEW_PANO_MAX_WIDTH_PX = 4096
#: The widths (px) a panorama is downscaled to for views: a view takes the smallest that
#: gives it the pixels per degree it needs, so that views of one panorama share a few entries.
VIEW_PANO_WIDTHS_PX = (512, 768, 1024, 1536, 2048, 3072, 4096)
VIEW_ASPECT = 4 / 3
VIEW_JPEG_QUALITY = 85
#: Bytes a view's rendering holds per output pixel beyond the panorama (the output, the JPEG,
#: a band of ray maps; measured ~8 B/px on 2048 x 1536) and the antialiasing copy it may make.
RENDER_BYTES_PER_PX = 16
#: Bumped when the rendering changes: part of the views' ETag.
VIEW_RENDER_VERSION = 2


class PanoramaCache:
    """Decoded panoramas downscaled to a given width, least recently used dropped first
    beyond ``max_bytes``.

    Thread-safe. A miss is decoded once however many threads ask for it at once (the others
    wait for it); different panoramas decode in parallel, outside the cache's lock.
    """

    def __init__(self, image_store, max_bytes: int = 256 << 20, max_pixels: int = 1 << 30):
        self.image_store = image_store
        self.max_bytes = max_bytes
        self.max_pixels = max_pixels
        self.nbytes = 0
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._loading: dict[tuple[str, int], threading.Lock] = {}
        self._lock = threading.Lock()

    def _cached(self, key: tuple[str, int]) -> np.ndarray | None:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        return None

    def get(self, image_path: str, width_px: int, budget: MemoryBudget | None = None) -> np.ndarray:
        """The panorama at ``image_path`` (relative to the data dir), resized to
        ``width_px x width_px/2`` (never upscaled beyond the original). With ``budget``, a
        miss reserves its decode's bytes from it first (`OverloadedError` when they do not
        fit)."""
        key = (image_path, int(width_px))
        hit = self._cached(key)
        if hit is not None:
            return hit
        with self._lock:
            loading = self._loading.setdefault(key, threading.Lock())
        with loading:  # one decode per key; the others find it cached
            hit = self._cached(key)
            if hit is not None:
                return hit
            try:
                rgb = self._load(image_path, int(width_px), budget)
            finally:
                with self._lock:
                    self._loading.pop(key, None)
            self._put(key, rgb)
        return rgb

    def _load(self, image_path: str, width_px: int, budget: MemoryBudget | None) -> np.ndarray:
        try:
            data = self.image_store.read_bytes(image_path)
        except OSError as exc:
            raise StorageError(
                f"the stored image {image_path} cannot be read ({exc.strerror or exc}); "
                "delete the panorama and upload it again"
            ) from exc
        target_w, target_h = width_px, max(1, width_px // 2)
        need = (target_w, target_h)
        if budget is None:
            return self._decode(data, need)
        nbytes = len(data) + probe_image(data).decode_bytes(need) + target_w * target_h * 3 * 2
        with budget.reserve(nbytes, "view"):
            return self._decode(data, need)

    def _decode(self, data: bytes, need: tuple[int, int]) -> np.ndarray:
        rgb = decode_image(data, self.max_pixels, "PANOLOC_MAX_PANORAMA_PIXELS",
                           min_size_px=need).rgb
        target_w, target_h = need
        if rgb.shape[1] != target_w or rgb.shape[0] != target_h:
            interp = cv2.INTER_AREA if target_w < rgb.shape[1] else cv2.INTER_LINEAR
            rgb = cv2.resize(rgb, (target_w, target_h), interpolation=interp)  # HxWx3
        return rgb

    def _put(self, key: tuple[str, int], rgb: np.ndarray) -> None:
        if rgb.nbytes > self.max_bytes:
            return  # served, not kept
        with self._lock:
            if key in self._items:
                self.nbytes -= self._items[key].nbytes
            self._items[key] = rgb
            self._items.move_to_end(key)
            self.nbytes += rgb.nbytes
            while self.nbytes > self.max_bytes:
                _, dropped = self._items.popitem(last=False)
                self.nbytes -= dropped.nbytes

    def drop(self, image_path: str) -> None:
        with self._lock:
            for key in [k for k in self._items if k[0] == image_path]:
                self.nbytes -= self._items.pop(key).nbytes

    def __len__(self) -> int:
        return len(self._items)


class RenderSlots:
    """At most ``n`` views decoded and rendered at once; up to ``max_waiting`` others wait, up
    to ``wait_s`` each, and the rest get `OverloadedError` (503) at once: a waiting view holds
    one of the request threads that queries need too. 16 clients rendering at once on 2
    cores left a concurrent query 15 s of waiting for the CPU (0.12 s idle)."""

    def __init__(self, n: int, wait_s: float = 30.0, max_waiting: int = 16):
        if n < 1 or max_waiting < 0:
            raise ValueError(f"n >= 1 and max_waiting >= 0 needed, got {n}, {max_waiting}")
        self.n, self.wait_s, self.max_waiting = n, wait_s, max_waiting
        self.waiting = 0
        self._semaphore = threading.BoundedSemaphore(n)
        self._lock = threading.Lock()

    def _refusal(self, why: str) -> OverloadedError:
        return OverloadedError(
            f"too many views being rendered: {self.n} at once (one per two CPU cores) and "
            f"{why}; retry in a few seconds", retry_after_s=5)

    @contextmanager
    def slot(self) -> Iterator[None]:
        if not self._semaphore.acquire(blocking=False):
            with self._lock:
                if self.waiting >= self.max_waiting:
                    raise self._refusal(f"{self.waiting} waiting")
                self.waiting += 1
            try:
                admitted = self._semaphore.acquire(timeout=self.wait_s)
            finally:
                with self._lock:
                    self.waiting -= 1
            if not admitted:
                raise self._refusal(f"this one waited {self.wait_s:g} s")
        try:
            yield
        finally:
            self._semaphore.release()


def view_url(panorama_id: int, heading_deg: float, fov_deg: float) -> str:
    return f"/panoramas/{panorama_id}/view?heading_deg={heading_deg:.1f}&fov_deg={fov_deg:.1f}"


def yaw_for_heading(panorama: Panorama, heading_deg: float) -> float:
    """Compass heading -> yaw relative to the panorama's centre column, in [-180, 180)."""
    yaw = (heading_deg - (panorama.heading_deg or 0.0)) % 360.0
    return yaw - 360.0 if yaw >= 180.0 else yaw


def view_pano_width_px(width_px: int, fov_deg: float, panorama_width_px: int) -> int:
    """The panorama width (px) a ``width_px`` wide view of ``fov_deg`` is rendered from: the
    view's pixels per degree at its centre (``width/2 / tan(fov/2)`` per radian) over 360°,
    rounded up to one of `VIEW_PANO_WIDTHS_PX`, at most the panorama's own width."""
    centre_px_per_deg = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0) * math.pi / 180
    need_px = math.ceil(360.0 * centre_px_per_deg)
    width = next((w for w in VIEW_PANO_WIDTHS_PX if w >= need_px), VIEW_PANO_WIDTHS_PX[-1])
    return max(1, min(width, panorama_width_px))


@dataclass(frozen=True)
class RenderedView:
    """A view's ETag (quoted) and its JPEG; ``jpeg`` is None when the client's
    ``If-None-Match`` already names this ETag (answer 304)."""

    etag: str
    jpeg: bytes | None


def view_etag(panorama: Panorama, heading_deg: float, fov_deg: float, pitch_deg: float,
              width_px: int) -> str:
    """A strong ETag of everything the view's pixels depend on."""
    text = (f"{VIEW_RENDER_VERSION}|{panorama.sha256}|{panorama.heading_deg!r}|{heading_deg!r}|"
            f"{fov_deg!r}|{pitch_deg!r}|{width_px}")
    return '"' + hashlib.sha256(text.encode()).hexdigest()[:32] + '"'


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    if not if_none_match:
        return False
    sent = [tag.strip() for tag in if_none_match.split(",")]
    return "*" in sent or etag in sent or f"W/{etag}" in sent


def render_view(
    session: Session,
    cache: PanoramaCache,
    panorama_id: int,
    *,
    heading_deg: float,
    fov_deg: float,
    pitch_deg: float,
    width_px: int,
    max_width_px: int = 2048,
    budget: MemoryBudget | None = None,
    slots: RenderSlots | None = None,
    if_none_match: str | None = None,
) -> RenderedView:
    """JPEG of the panorama seen at a compass heading (4:3, ``width_px`` wide, at most
    ``max_width_px``: the rendering's work and memory grow with its pixels), rendered from
    the panorama downscaled to `view_pano_width_px`; its decode and rendering reserve their
    bytes from ``budget`` (`OverloadedError` when they do not fit), and it waits for one of
    the ``slots``. Not rendered when ``if_none_match`` names the current ETag."""
    for name, value in (("heading_deg", heading_deg), ("fov_deg", fov_deg),
                        ("pitch_deg", pitch_deg)):
        if not math.isfinite(value):
            raise InvalidInputError(f"{name} must be a finite number, got {value}", field=name)
    if width_px > max_width_px:
        raise InvalidInputError(
            f"width must be at most {max_width_px} pixels (setting PANOLOC_MAX_VIEW_WIDTH_PX), "
            f"got {width_px}",
            field="width",
        )
    panorama = session.get(Panorama, panorama_id)
    if panorama is None:
        raise NotFoundError(f"panorama {panorama_id} does not exist")
    etag = view_etag(panorama, heading_deg, fov_deg, pitch_deg, width_px)
    if _etag_matches(if_none_match, etag):
        return RenderedView(etag=etag, jpeg=None)
    height_px = max(1, round(width_px / VIEW_ASPECT))
    pano_w = view_pano_width_px(width_px, fov_deg, min(VIEW_PANO_MAX_WIDTH_PX, panorama.width_px))
    with slots.slot() if slots is not None else nullcontext():
        pano = cache.get(panorama.image_path, pano_w, budget)
        yaw_deg = yaw_for_heading(panorama, heading_deg)
        render_bytes = width_px * height_px * RENDER_BYTES_PER_PX
        with budget.reserve(render_bytes, "view") if budget is not None else nullcontext():
            rgb = render_perspective(pano, yaw_deg, pitch_deg, fov_deg, width_px, height_px)
            return RenderedView(etag=etag, jpeg=encode_jpeg(rgb, quality=VIEW_JPEG_QUALITY))
