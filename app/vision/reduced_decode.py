"""The decodes at reduced size from the start (`app.vision.imageio.decode_image` picks one):
a JPEG by libjpeg-turbo at its m/8 scalings, a WebP through OpenCV's libwebp, anything else
PIL decodes converted and shrunk a strip at a time (a PNG's own strip decoder:
`app.vision.png_strips`), each to ``H x W x 3`` uint8 RGB on `ALPHA_BACKGROUND`."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import simplejpeg
from PIL import Image

from app.vision.png_strips import (
    ALPHA_BACKGROUND,
    Reducer,
    composite_on_background,
    strip_rows,
)

logger = logging.getLogger(__name__)


def jpeg_scaled_size(width: int, height: int, want_w: int, want_h: int) -> tuple[int, int]:
    """libjpeg-turbo's output size at the smallest scaling m/8 (sides rounded up) that keeps
    both sides at least ``want``."""
    for m in range(1, 9):
        w, h = -(-width * m // 8), -(-height * m // 8)
        if w >= want_w and h >= want_h:
            return w, h
    return width, height


def reduction_factor(width: int, height: int, want_w: int, want_h: int) -> int:
    """The largest integer ``f`` with ``ceil(width / f) >= want_w`` and the same for the
    height: the strip decoders average ``f x f`` blocks."""
    return max(1, min(width // max(1, want_w), height // max(1, want_h)))


def decode_jpeg_reduced(data: bytes, img: Image.Image, want: tuple[int, int]) -> np.ndarray | None:
    """A YCbCr or grey JPEG decoded by libjpeg-turbo (``simplejpeg``) at the smallest of its
    scalings m/8 whose stored size is at least ``want`` ``(width, height)`` (8/8: the full
    size, into the output array and nothing else); None where PIL should decode it instead
    (CMYK, or anything libjpeg-turbo refuses: PIL then decodes it or says why not). PIL's
    own reductions are 1/2, 1/4 and 1/8 only: a 4096 x 2048 panorama that the CNN needs at
    1536 x 768 was decoded at 2048 x 1024 and resized (INTER_AREA); at 3/8 it is decoded at
    1536 x 768 directly: decode and resize 57-61 -> 32-37 ms CPU in the workers (README,
    Speed)."""
    if img.mode not in ("RGB", "L"):
        return None
    try:
        return simplejpeg.decode_jpeg(data, "RGB", min_width=want[0], min_height=want[1])
    except ValueError as exc:
        logger.debug("libjpeg-turbo did not decode the JPEG (%s): PIL decodes it", exc)
        return None


def to_rgb(img: Image.Image, grey_scale: float | None = None) -> np.ndarray:
    """Any PIL mode -> ``H x W x 3`` uint8 RGB. ``grey_scale`` divides 32-bit integer or
    float grey (decided once for the whole image, not per strip)."""
    mode = img.mode
    if mode.startswith("I;16") or mode in ("I", "F"):
        # PIL's convert() would CLIP 16-bit values to 255 instead of scaling them.
        arr = np.asarray(img).astype(np.float64)
        arr = arr / (257.0 if mode.startswith("I;16") else (grey_scale or 1.0))
        grey = np.clip(np.rint(arr), 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    has_alpha = mode in ("RGBA", "LA", "PA", "RGBa", "La") or (
        mode in ("P", "L", "RGB") and "transparency" in img.info
    )
    if has_alpha:
        rgba = img.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (*ALPHA_BACKGROUND, 255))
        img = Image.alpha_composite(background, rgba)
    rgb = np.asarray(img if img.mode == "RGB" else img.convert("RGB"), dtype=np.uint8)
    return np.ascontiguousarray(rgb)


def decode_pil_strips(img: Image.Image, factor: int) -> np.ndarray:
    """PIL decodes at full size (the one full-size buffer); its rows are then converted to
    RGB and reduced a strip at a time, so no full-size converted copy is made."""
    img.load()
    grey_scale = None
    if img.mode in ("I", "F"):  # 0..65535 or 0..1 -> 0..255, from the whole image's maximum
        top = float(img.getextrema()[1])
        grey_scale = (257.0 if top > 255 else 1.0) if img.mode == "I" else (
            1 / 255.0 if top <= 1.0 else 1.0)
    width, height = img.size
    reducer = Reducer(width, height, factor)
    step = strip_rows(width, factor)
    for top_row in range(0, height, step):
        strip = img.crop((0, top_row, width, min(height, top_row + step)))
        reducer.add(to_rgb(strip, grey_scale))
    return reducer.out


#: OpenCV's reduced decodes (full-size decode inside, the reduced copy out).
_CV_REDUCED_COLOR = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                     8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_webp(data: bytes, img: Image.Image, factor: int) -> np.ndarray | None:
    """A WebP through OpenCV's libwebp: into one full-size 8-bit buffer (BGR, or BGRA with
    alpha), about half of what PIL's decoder holds (measured: +247 vs +555 MB for 6000 x
    6000 RGBA); opaque ones reduced by OpenCV by the largest power of two in ``factor``
    first. libwebp can scale while decoding, but neither binding lets us ask for it. None:
    OpenCV could not decode it (PIL then decodes it or says why not)."""
    encoded = np.frombuffer(data, np.uint8)
    power = max((p for p in _CV_REDUCED_COLOR if p <= factor), default=1)
    with_alpha = img.mode not in ("RGB", "L")
    flag = cv2.IMREAD_UNCHANGED if with_alpha or power == 1 else _CV_REDUCED_COLOR[power]
    bgr = cv2.imdecode(encoded, flag)
    if bgr is None or bgr.ndim != 3 or bgr.dtype != np.uint8:
        return None
    factor = factor if flag == cv2.IMREAD_UNCHANGED else max(1, factor // power)
    height, width = bgr.shape[:2]
    reducer = Reducer(width, height, factor)
    step = strip_rows(width, factor)
    for top_row in range(0, height, step):
        strip = bgr[top_row:top_row + step]
        rgb = np.ascontiguousarray(strip[:, :, 2::-1])
        reducer.add(composite_on_background(rgb, strip[:, :, 3] if strip.shape[2] == 4 else None))
    return reducer.out
