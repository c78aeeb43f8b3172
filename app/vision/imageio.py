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

import cv2
import numpy as np
import simplejpeg
from PIL import Image, UnidentifiedImageError

from app.exceptions import PayloadTooLargeError, UnsupportedMediaError
from app.vision.exif import exif_fov_deg, header_exif
from app.vision.exif import orientation as exif_orientation
from app.vision.png_strips import (
    ALPHA_BACKGROUND,
    STRIP_BYTES_PER_PX,
    STRIP_PIXELS,
    PngHeader,
    Reducer,
    composite_on_background,
    decode_png_strips,
    read_png_header,
    strip_rows,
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
            return _jpeg_scaled_size(self.width, self.height, want_w, want_h)
        if self.format == "JPEG":  # PIL's draft: 1/2, 1/4, 1/8
            scale = 1
            while scale < 8 and -(-self.width // (2 * scale)) >= want_w and \
                    -(-self.height // (2 * scale)) >= want_h:
                scale *= 2
            return -(-self.width // scale), -(-self.height // scale)
        factor = _reduction_factor(self.width, self.height, want_w, want_h)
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


def _jpeg_scaled_size(width: int, height: int, want_w: int, want_h: int) -> tuple[int, int]:
    """libjpeg-turbo's output size at the smallest scaling m/8 (sides rounded up) that keeps
    both sides at least ``want``."""
    for m in range(1, 9):
        w, h = -(-width * m // 8), -(-height * m // 8)
        if w >= want_w and h >= want_h:
            return w, h
    return width, height


def _reduction_factor(width: int, height: int, want_w: int, want_h: int) -> int:
    """The largest integer ``f`` with ``ceil(width / f) >= want_w`` and the same for the
    height: the strip decoders average ``f x f`` blocks."""
    return max(1, min(width // max(1, want_w), height // max(1, want_h)))


def _decode_jpeg_reduced(data: bytes, img: Image.Image, want: tuple[int, int]) -> np.ndarray | None:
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


def _to_rgb(img: Image.Image, grey_scale: float | None = None) -> np.ndarray:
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


def _decode_pil_strips(img: Image.Image, factor: int) -> np.ndarray:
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
        reducer.add(_to_rgb(strip, grey_scale))
    return reducer.out


#: OpenCV's reduced decodes (full-size decode inside, the reduced copy out).
_CV_REDUCED_COLOR = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                     8: cv2.IMREAD_REDUCED_COLOR_8}


def _decode_webp(data: bytes, img: Image.Image, factor: int) -> np.ndarray | None:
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
    both sides at least that (`_decode_jpeg_reduced`); a PNG or WebP averaged over the
    largest ``f x f`` blocks that keep them (`_reduction_factor`), strip by strip. The pixel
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
                rgb = _decode_jpeg_reduced(data, img, want)
                if rgb is None:  # PIL's reductions (1/2, 1/4, 1/8), picked from the stored size
                    img.draft(None, want)
                    img.load()
                    rgb = _to_rgb(img)
            elif header.png is not None and header.png.strip_decodable:
                rgb = decode_png_strips(header.png, _reduction_factor(*img.size, *want))
            elif fmt == "WEBP":
                rgb = _decode_webp(data, img, _reduction_factor(*img.size, *want))
            if rgb is None:
                rgb = _decode_pil_strips(img, _reduction_factor(*img.size, *want))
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
