"""Perspective views rendered from stored panoramas (to show a person what matched), and the
small LRU cache of decoded, resized panoramas that views and query re-ranking share."""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict

import cv2
import numpy as np
from sqlalchemy.orm import Session

from app.exceptions import InvalidInputError, NotFoundError, StorageError
from app.models import Panorama
from app.vision.imageio import decode_image, encode_jpeg
from app.vision.projection import render_perspective

logger = logging.getLogger(__name__)

#: Views are rendered from the panorama resized to at most this width (px): enough detail
#: for a 1280 px wide view at 110° FOV, a fraction of the memory of an 8K original.
VIEW_PANO_MAX_WIDTH_PX = 4096
VIEW_ASPECT = 4 / 3
VIEW_JPEG_QUALITY = 85


class PanoramaCache:
    """Decoded panoramas resized to a given width, least recently used dropped first.

    Thread-safe; decoding happens outside the lock (two threads may decode the same image
    once each, rarely, instead of serialising every miss).
    """

    def __init__(self, image_store, max_items: int = 8, max_pixels: int = 1 << 30):
        self.image_store = image_store
        self.max_items = max_items
        self.max_pixels = max_pixels
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, image_path: str, width_px: int) -> np.ndarray:
        """The panorama at ``image_path`` (relative to the data dir), resized to
        ``width_px x width_px/2`` (never upscaled beyond the original)."""
        key = (image_path, int(width_px))
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        try:
            data = self.image_store.read_bytes(image_path)
        except OSError as exc:
            raise StorageError(
                f"the stored image {image_path} cannot be read ({exc.strerror or exc}); "
                "delete the panorama and upload it again"
            ) from exc
        rgb = decode_image(data, self.max_pixels, "PANOLOC_MAX_PANORAMA_PIXELS").rgb
        target_w = int(width_px)
        if rgb.shape[1] != target_w:
            target_h = max(1, target_w // 2)
            interp = cv2.INTER_AREA if target_w < rgb.shape[1] else cv2.INTER_LINEAR
            rgb = cv2.resize(rgb, (target_w, target_h), interpolation=interp)  # HxWx3
        with self._lock:
            self._items[key] = rgb
            self._items.move_to_end(key)
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)
        return rgb

    def drop(self, image_path: str) -> None:
        with self._lock:
            for key in [k for k in self._items if k[0] == image_path]:
                del self._items[key]

    def __len__(self) -> int:
        return len(self._items)


def view_url(panorama_id: int, heading_deg: float, fov_deg: float) -> str:
    return f"/panoramas/{panorama_id}/view?heading_deg={heading_deg:.1f}&fov_deg={fov_deg:.1f}"


def yaw_for_heading(panorama: Panorama, heading_deg: float) -> float:
    """Compass heading -> yaw relative to the panorama's centre column, in [-180, 180)."""
    yaw = (heading_deg - (panorama.heading_deg or 0.0)) % 360.0
    return yaw - 360.0 if yaw >= 180.0 else yaw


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
) -> bytes:
    """JPEG of the panorama seen at a compass heading (4:3, ``width_px`` wide, at most
    ``max_width_px``: the rendering's work and memory grow with its pixels)."""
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
    height_px = max(1, round(width_px / VIEW_ASPECT))
    pano_w = min(VIEW_PANO_MAX_WIDTH_PX, panorama.width_px)
    pano = cache.get(panorama.image_path, pano_w)
    rgb = render_perspective(pano, yaw_for_heading(panorama, heading_deg), pitch_deg, fov_deg,
                             width_px, height_px)
    return encode_jpeg(rgb, quality=VIEW_JPEG_QUALITY)
