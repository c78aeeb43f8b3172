"""Decoding uploads into ``H x W x 3`` uint8 RGB, safely, and reading the FOV from EXIF.

Only JPEG (including MPO, the multi-picture JPEG some phones write), PNG and WebP are
accepted. The pixel count is checked from the header, before any pixel is decoded, so a
small file that claims a huge size (a "decompression bomb") costs nothing.

Memory per decode is bounded by the OUTPUT, not by the stored size, wherever the format lets
it: a JPEG is decoded by libjpeg-turbo directly at a reduced DCT scale; a non-interlaced PNG
of 1 to 16 bits is decoded in strips of rows (`_decode_png_strips`: its filtered rows are
inflated a strip at a time and unfiltered by PIL, each strip turned into 8-bit RGB and
reduced before the next one), so neither a 16-bit nor a full-size RGBA copy ever exists.
A WebP, an interlaced PNG and a 16-bit RGB(A) PNG are decoded by PIL at full size (8 bits a
channel, 4 bytes a pixel) and then converted and reduced in strips. `ImageInfo.decode_bytes`
estimates the peak from the header (the admission budget, `app.services.admission`, reserves
it before decoding). Measured peaks: ``bench/request_memory.py``.

PIL's own guard (``Image.MAX_IMAGE_PIXELS``) is set to a hard ceiling far above any limit the
settings allow (``HARD_MAX_PIXELS``): the limits that matter are ours, checked with a message
that names the setting; PIL's guard only remains as a backstop so that no code path can ever
decode a gigapixel image, and its warning below that ceiling is silenced inside this module.
"""

from __future__ import annotations

import io
import logging
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from app.exceptions import PayloadTooLargeError, UnsupportedMediaError
from app.vision.exif import exif_fov_deg, header_exif
from app.vision.exif import orientation as exif_orientation
from app.vision.png_strips import (
    STRIP_BYTES_PER_PX,
    STRIP_PIXELS,
    PngHeader,
    decode_png_strips,
    read_png_header,
)
from app.vision.reduced_decode import (
    decode_jpeg_reduced,
    decode_pil_strips,
    decode_webp,
    jpeg_scaled_size,
    reduction_factor,
    to_rgb,
)

logger = logging.getLogger(__name__)

#: Beyond this PIL itself refuses to open an image (it raises at 2x ``MAX_IMAGE_PIXELS``).
HARD_MAX_PIXELS = 1 << 30
Image.MAX_IMAGE_PIXELS = HARD_MAX_PIXELS // 2

#: PIL format names we accept -> the name we report.
SUPPORTED_FORMATS = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG", "WEBP": "WEBP"}

#: Bytes per stored pixel of PIL's full-size decode (PIL keeps RGB in 4 bytes a pixel) and
#: of OpenCV's WebP decode (measured on 6000 x 6000: +111 MB lossy and opaque, reduced on the
#: way out; +250 to +276 MB with alpha or lossless: libwebp's ARGB frame beside the BGRA copy).
_PIL_BYTES_PER_PX = {"1": 1, "L": 1, "P": 1, "I;16": 2, "I;16B": 2, "I;16L": 2}
_WEBP_LOSSY_OPAQUE_BYTES_PER_PX = 3.5
_WEBP_BYTES_PER_PX = 8

def _webp_lossy_opaque(data: bytes) -> bool:
    """A WebP whose image is a lossy VP8 frame without an alpha chunk (RIFF chunks)."""
    kinds, pos = set(), 12
    while pos + 8 <= len(data) and len(kinds) < 16:
        kind = data[pos:pos + 4]
        kinds.add(kind)
        if kind in (b"VP8 ", b"VP8L"):
            break
        pos += 8 + ((int.from_bytes(data[pos + 4:pos + 8], "little") + 1) & ~1)
    return b"VP8 " in kinds and b"ALPH" not in kinds and b"ANMF" not in kinds


@dataclass(frozen=True)
class ImageInfo:
    """What the header says: size as stored (before EXIF orientation), format, PIL mode, the
    EXIF orientation (1-8; 1 = upright or none), the horizontal FOV from EXIF (of the upright
    image, or None), for a PNG whether it is decoded in strips, for a WebP whether it is lossy
    without alpha (libwebp then needs no full-size ARGB frame)."""

    width: int
    height: int
    format: str
    mode: str
    orientation: int = 1
    exif_fov_deg: float | None = None
    png_strips: bool = False
    webp_lossy_opaque: bool = False

    @property
    def upright_size(self) -> tuple[int, int]:
        """``(width, height)`` as displayed: orientations 5-8 swap the axes (`decode_image`
        turns the pixels the same way)."""
        if self.orientation in (5, 6, 7, 8):
            return self.height, self.width
        return self.width, self.height

    def stored_want(self, min_size_px: tuple[int, int] | None) -> tuple[int, int]:
        """``min_size_px`` (as displayed; None: the full size) in the stored axes, each side
        at least 1 and at most the stored one."""
        if min_size_px is None:
            return self.width, self.height
        want_w, want_h = (max(1, int(n)) for n in min_size_px)
        if self.orientation in (5, 6, 7, 8):
            want_w, want_h = want_h, want_w
        return min(want_w, self.width), min(want_h, self.height)

    def decoded_size(self, min_size_px: tuple[int, int] | None) -> tuple[int, int]:
        """``(width, height)`` as stored of what `decode_image` returns for ``min_size_px``."""
        want_w, want_h = self.stored_want(min_size_px)
        if self.format == "JPEG" and self.mode in ("RGB", "L"):
            return jpeg_scaled_size(self.width, self.height, want_w, want_h)
        if self.format == "JPEG":  # PIL's draft: 1/2, 1/4, 1/8
            scale = 1
            while scale < 8 and -(-self.width // (2 * scale)) >= want_w and \
                    -(-self.height // (2 * scale)) >= want_h:
                scale *= 2
            return -(-self.width // scale), -(-self.height // scale)
        factor = reduction_factor(self.width, self.height, want_w, want_h)
        return -(-self.width // factor), -(-self.height // factor)

    def decode_bytes(self, min_size_px: tuple[int, int] | None = None) -> int:
        """An upper estimate (bytes) of the memory `decode_image` holds at its peak for this
        header and ``min_size_px``, beyond the encoded bytes: what the admission budget
        reserves before decoding."""
        out_w, out_h = self.decoded_size(min_size_px)
        turned = 2 if self.orientation != 1 else 1  # the upright copy
        out_bytes = out_w * out_h * 3 * turned
        strip_bytes = min(self.width * self.height, STRIP_PIXELS + self.width) * STRIP_BYTES_PER_PX
        if self.format == "JPEG" and self.mode in ("RGB", "L"):
            return out_bytes + out_w * 64  # libjpeg-turbo's row buffers
        if self.format == "JPEG":  # CMYK & co.: PIL at the draft size, 4 + 4 + 3 bytes a pixel
            return out_w * out_h * 11 * turned
        if self.png_strips:
            return out_bytes + strip_bytes
        if self.format == "WEBP":
            per_px = (_WEBP_LOSSY_OPAQUE_BYTES_PER_PX if self.webp_lossy_opaque
                      else _WEBP_BYTES_PER_PX)
        else:
            per_px = _PIL_BYTES_PER_PX.get(self.mode, 4)
        return int(self.width * self.height * per_px) + out_bytes + strip_bytes


@dataclass
class DecodedImage:
    """A decoded upload: ``rgb`` is ``height x width x 3`` uint8, EXIF orientation applied.

    ``exif_fov_deg`` is the horizontal FOV of the decoded (upright) image from EXIF, or None.
    """

    rgb: np.ndarray
    width: int
    height: int
    exif_fov_deg: float | None
    format: str


def _open(data: bytes) -> Image.Image:
    """Open lazily (header only); raise our errors for anything that is not a supported image."""
    if not data:
        raise UnsupportedMediaError("the upload is empty (0 bytes); send a JPEG, PNG or WebP image")
    try:
        with warnings.catch_warnings():
            # Our own pixel limit is checked right after; PIL's warning would only be noise.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as exc:
        raise PayloadTooLargeError(
            f"the image is larger than {HARD_MAX_PIXELS} pixels, far above any allowed size",
            limit=HARD_MAX_PIXELS,
        ) from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise UnsupportedMediaError(
            "the upload is not a readable image; send a JPEG, PNG or WebP file"
        ) from exc
    if img.format not in SUPPORTED_FORMATS:
        raise UnsupportedMediaError(
            f"image format {img.format or 'unknown'} is not supported; send JPEG, PNG or WebP"
        )
    return img


@dataclass(frozen=True)
class _Header:
    img: Image.Image
    info: ImageInfo
    exif: Image.Exif
    png: PngHeader | None


def _read_header(data: bytes) -> _Header:
    img = _open(data)
    fmt = SUPPORTED_FORMATS[img.format]
    png = read_png_header(data) if fmt == "PNG" else None
    exif = header_exif(img, png)
    orientation = exif_orientation(exif)
    fov = exif_fov_deg(exif, img.width, img.height, orientation)
    if fov is not None and not 1.0 <= fov < 179.0:
        logger.info("ignoring implausible EXIF FOV %.1f°", fov)
        fov = None
    info = ImageInfo(
        width=img.width, height=img.height, format=fmt, mode=img.mode, orientation=orientation,
        exif_fov_deg=fov, png_strips=png is not None and png.strip_decodable,
        webp_lossy_opaque=fmt == "WEBP" and _webp_lossy_opaque(data),
    )
    return _Header(img, info, exif, png)


def probe_image(data: bytes) -> ImageInfo:
    """Read size, format, mode, EXIF orientation and FOV from the header only (no pixel is
    decoded)."""
    return _read_header(data).info


def check_pixels(width: int, height: int, max_pixels: int, limit_setting: str) -> None:
    """413 (`PayloadTooLargeError`, naming ``limit_setting``) for more than ``max_pixels``."""
    pixels = width * height
    if pixels > max_pixels:
        raise PayloadTooLargeError(
            f"the image has {width}x{height} = {pixels} pixels, more than the limit of "
            f"{max_pixels} pixels (setting {limit_setting}); send a smaller image",
            limit=max_pixels,
            actual=pixels,
        )


#: EXIF orientation -> the numpy turn that makes the stored pixels upright (as PIL's
#: ``ImageOps.exif_transpose``: 2 mirror, 3 rotate 180, 4 flip, 5 transpose, 6 rotate 90
#: clockwise, 7 transverse, 8 rotate 90 counter-clockwise).
_UPRIGHT = {
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),
    8: lambda a: np.rot90(a, 1),
}


def _upright(rgb: np.ndarray, orientation: int) -> np.ndarray:
    turn = _UPRIGHT.get(orientation)
    return np.ascontiguousarray(turn(rgb)) if turn else rgb


def decode_image(
    data: bytes, max_pixels: int, limit_setting: str = "PANOLOC_MAX_QUERY_PIXELS",
    min_size_px: tuple[int, int] | None = None,
) -> DecodedImage:
    """Decode an upload to upright RGB uint8, refusing oversize images by their header.

    ``limit_setting`` names the setting behind ``max_pixels`` (``PANOLOC_MAX_PANORAMA_PIXELS``
    or ``PANOLOC_MAX_QUERY_PIXELS``) for the error message. ``min_size_px`` ``(width,
    height)``, as displayed: what the caller needs at least (None: the full size). The image
    is decoded at reduced scale from the start (`ImageInfo.decoded_size`): a JPEG at the
    smallest of libjpeg-turbo's scalings 1/8, 2/8, ..., 8/8 (sides rounded up) that keeps
    both sides at least that (`decode_jpeg_reduced`); a PNG or WebP averaged over the
    largest ``f x f`` blocks that keep them (`reduction_factor`), strip by strip. The pixel
    limit and the EXIF FOV are judged on the full size.
    """
    header = _read_header(data)
    img, info = header.img, header.info
    check_pixels(img.width, img.height, max_pixels, limit_setting)
    fmt, orientation = info.format, info.orientation
    want = info.stored_want(min_size_px)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            rgb = None
            if fmt == "JPEG":
                rgb = decode_jpeg_reduced(data, img, want)
                if rgb is None:  # PIL's reductions (1/2, 1/4, 1/8), picked from the stored size
                    img.draft(None, want)
                    img.load()
                    rgb = to_rgb(img)
            elif header.png is not None and header.png.strip_decodable:
                rgb = decode_png_strips(header.png, reduction_factor(*img.size, *want))
            elif fmt == "WEBP":
                rgb = decode_webp(data, img, reduction_factor(*img.size, *want))
            if rgb is None:
                rgb = decode_pil_strips(img, reduction_factor(*img.size, *want))
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise UnsupportedMediaError(f"the {fmt} image could not be decoded: {exc}") from exc
    rgb = _upright(rgb, orientation)
    height, width = rgb.shape[:2]
    return DecodedImage(rgb=rgb, width=width, height=height, exif_fov_deg=info.exif_fov_deg,
                        format=fmt)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """``H x W x 3`` uint8 RGB -> JPEG bytes."""
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"expected an H x W x 3 uint8 RGB image, got {arr.shape} {arr.dtype}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
