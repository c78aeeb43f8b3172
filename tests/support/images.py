"""Synthetic images for the tests: panoramas, photos, and odd or malicious uploads.

Small on purpose (panoramas 256 x 128 unless a test asks for more): the tests are about the service, not about the model.
"""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
from PIL import Image

from tests.support import PANO_HEIGHT_PX


def synthetic_panorama(seed: int, height_px: int = PANO_HEIGHT_PX) -> np.ndarray:
    """A 2:1 colour panorama (``H x 2H x 3`` uint8), different per seed: smooth colour blobs at
    two scales plus random filled circles, rectangles and lines, continuous across the seam
    (drawn on three copies side by side, the middle one kept). Structure at every scale: the
    CNN's cells see the blobs and shapes, SIFT the shapes' corners."""
    rng = np.random.default_rng(seed)
    width = 2 * height_px
    out = np.zeros((height_px, width, 3), np.float32)
    for cells, weight in ((8, 0.6), (32, 0.4)):
        small = rng.uniform(0, 255, (cells // 2, cells, 3)).astype(np.float32)
        tiled = np.concatenate([small] * 3, axis=1)  # interpolate circularly, keep the middle
        big = cv2.resize(tiled, (3 * width, height_px), interpolation=cv2.INTER_CUBIC)
        out += weight * big[:, width : 2 * width]
    canvas = np.clip(out, 0, 255).astype(np.uint8)
    canvas = np.concatenate([canvas] * 3, axis=1).copy()  # draw on 3 copies, keep the middle
    for _ in range(140):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(height_px // 8, height_px * 7 // 8))
        size = int(rng.integers(height_px // 40, height_px // 8))
        kind = rng.integers(0, 3)
        dx, dy = (int(v) for v in rng.integers(-2 * size, 2 * size, 2))
        for shift in (0, width, 2 * width):
            cx = x + shift
            if kind == 0:
                cv2.circle(canvas, (cx, y), size, colour, -1, cv2.LINE_AA)
            elif kind == 1:
                cv2.rectangle(canvas, (cx - size, y - size // 2), (cx + size, y + size), colour, -1)
            else:
                cv2.line(canvas, (cx, y), (cx + dx, y + dy), colour, max(2, size // 4), cv2.LINE_AA)
    return np.ascontiguousarray(canvas[:, width : 2 * width])


def textured_rgb(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture (so CNN features are not constant), ``H x W x 3`` uint8."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(max(2, height // 8), max(2, width // 8), 3), dtype=np.uint8)
    img = Image.fromarray(coarse).resize((width, height), Image.BILINEAR)
    arr = np.asarray(img, dtype=np.int16)
    arr = arr + rng.integers(-12, 13, size=arr.shape, dtype=np.int16)
    return np.clip(arr, 0, 255).astype(np.uint8)


#: The ways `spoiled` takes the signal out of a query view (what verification must survive).
SPOILS = ("tiny", "blurred", "textureless")


def spoiled(view: np.ndarray, spoil: str) -> np.ndarray:
    """``view`` with no local-feature signal left: ``tiny`` (40x30 px), ``blurred`` (sigma 12)
    or ``textureless`` (flat grey)."""
    if spoil == "tiny":
        return cv2.resize(view, (40, 30), interpolation=cv2.INTER_AREA)
    if spoil == "blurred":
        return cv2.GaussianBlur(view, (0, 0), 12)
    if spoil == "textureless":
        return np.full_like(view, 120)
    raise ValueError(f"unknown spoil {spoil!r}")


def encode(image: np.ndarray | Image.Image, fmt: str = "JPEG", **params) -> bytes:
    """``image`` (an RGB array or a PIL image) as a file of format ``fmt``; ``params`` go to
    PIL's ``save`` (``quality=90``, ``exif=...``)."""
    if isinstance(image, np.ndarray):
        image = Image.fromarray(image)
    buf = io.BytesIO()
    image.save(buf, format=fmt, **params)
    return buf.getvalue()


def pano_jpeg(seed: int = 0, width: int = 2 * PANO_HEIGHT_PX, height: int = PANO_HEIGHT_PX,
              **kwargs) -> bytes:
    return encode(textured_rgb(width, height, seed), "JPEG", quality=90, **kwargs)


def photo_jpeg(seed: int = 100, width: int = 160, height: int = 120, **kwargs) -> bytes:
    return encode(textured_rgb(width, height, seed), "JPEG", quality=90, **kwargs)


def image_in_mode(mode: str, width: int, height: int, seed: int = 0) -> tuple[bytes, str]:
    """An image stored in an unusual mode -> (bytes, file suffix)."""
    rgb = Image.fromarray(textured_rgb(width, height, seed))
    if mode == "CMYK":
        return encode(rgb.convert("CMYK"), "JPEG", quality=90), ".jpg"
    if mode == "L":
        return encode(rgb.convert("L"), "PNG"), ".png"
    if mode == "I;16":
        grey = np.asarray(rgb.convert("L"), dtype=np.uint16) * 257
        return png_from_rows(grey, bit_depth=16, color_type=0), ".png"
    if mode == "RGB16":
        # 16 bits per channel RGB PNG: PIL cannot write it; build it by hand.
        arr = np.asarray(rgb, dtype=np.uint16) * 257
        return png_from_rows(arr, bit_depth=16, color_type=2), ".png"
    if mode == "RGBA":
        rgba = rgb.convert("RGBA")
        rgba.putalpha(Image.fromarray(np.full((height, width), 128, dtype=np.uint8)))
        return encode(rgba, "PNG"), ".png"
    if mode == "LA":
        return encode(rgb.convert("LA"), "PNG"), ".png"
    if mode == "P":
        return encode(rgb.convert("P", palette=Image.ADAPTIVE), "PNG"), ".png"
    if mode == "WEBP-RGBA":
        return encode(rgb.convert("RGBA"), "WEBP", quality=80), ".webp"
    raise ValueError(f"unknown mode {mode!r}")


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF))


def png_from_rows(arr: np.ndarray, bit_depth: int, color_type: int) -> bytes:
    """A PNG from an ``H x W [x C]`` array (big-endian samples), filter 0 on every row."""
    height, width = arr.shape[:2]
    raw = arr.astype(">u2" if bit_depth == 16 else "u1").reshape(height, -1).tobytes()
    row_len = len(raw) // height
    rows = b"".join(b"\x00" + raw[i * row_len:(i + 1) * row_len] for i in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(rows)) + _png_chunk(b"IEND", b""))


def png_bomb_header(width: int = 40_000, height: int = 20_000) -> bytes:
    """A tiny PNG whose header claims ``width x height`` RGB pixels (a decompression bomb:
    its IDAT is a few rows of a zlib stream that would inflate to gigabytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    row = b"\x00" + b"\x00" * (3 * width)
    idat = zlib.compress(row * 4, 9)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
            + _png_chunk(b"IEND", b""))


def jpeg_with_orientation(rgb: np.ndarray, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(rgb, "JPEG", quality=92, exif=exif.tobytes())


def jpeg_ending_early(width: int = 2 * PANO_HEIGHT_PX, height: int = PANO_HEIGHT_PX,
                      kept_rows: int | None = None, seed: int = 0,
                      how: str = "header claims more rows") -> bytes:
    """A JPEG whose entropy-coded data ends before the last row its header claims, with a
    proper end marker, so no decoder error is raised (libjpeg only warns and fills the rest
    with grey). ``how``: "header claims more rows" (a ``kept_rows`` tall image whose frame
    header says ``height``) or "cut with an end marker" (the file cut in its scan data, an end
    marker appended, as some tools "repair" a truncated download)."""
    if how == "header claims more rows":
        data = encode(textured_rgb(width, kept_rows or height // 2, seed), "JPEG", quality=90)
        pos = 2
        while data[pos + 1] not in (0xC0, 0xC1, 0xC2):  # walk the markers to the frame header
            pos += 2 + struct.unpack(">H", data[pos + 2:pos + 4])[0]
        return data[:pos + 5] + struct.pack(">H", height) + data[pos + 7:]
    if how == "cut with an end marker":
        data = encode(textured_rgb(width, height, seed), "JPEG", quality=90)
        return data[: len(data) * 2 // 3] + b"\xff\xd9"
    raise ValueError(how)
