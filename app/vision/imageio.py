"""Decoding uploads into ``H x W x 3`` uint8 RGB, safely, and reading the FOV from EXIF.

Only JPEG (including MPO, the multi-picture JPEG some phones write), PNG and WebP are
accepted. The pixel count is checked from the header, before any pixel is decoded, so a
small file that claims a huge size (a "decompression bomb") costs nothing.

PIL's own guard (``Image.MAX_IMAGE_PIXELS``) is set to a hard ceiling far above any limit the
settings allow (``HARD_MAX_PIXELS``): the limits that matter are ours, checked with a message
that names the setting; PIL's guard only remains as a backstop so that no code path can ever
decode a gigapixel image, and its warning below that ceiling is silenced inside this module.
"""

from __future__ import annotations

import io
import logging
import math
import warnings
from dataclasses import dataclass

import numpy as np
import simplejpeg
from PIL import Image, ImageOps, UnidentifiedImageError

from app.exceptions import PayloadTooLargeError, UnsupportedMediaError

logger = logging.getLogger(__name__)

#: Beyond this PIL itself refuses to open an image (it raises at 2x ``MAX_IMAGE_PIXELS``).
HARD_MAX_PIXELS = 1 << 30
Image.MAX_IMAGE_PIXELS = HARD_MAX_PIXELS // 2

#: PIL format names we accept -> the name we report.
SUPPORTED_FORMATS = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG", "WEBP": "WEBP"}

#: Diagonal of the 36 x 24 mm film frame; "35 mm equivalent" focal lengths refer to it.
FILM_35MM_DIAGONAL_MM = math.hypot(36.0, 24.0)

# EXIF tags (numbers from the EXIF 2.32 standard).
_TAG_ORIENTATION = 0x0112
_IFD_EXIF = 0x8769
_TAG_FOCAL_LENGTH = 0x920A
_TAG_FOCAL_LENGTH_35MM = 0xA405
_TAG_FOCAL_PLANE_X_RES = 0xA20E
_TAG_FOCAL_PLANE_Y_RES = 0xA20F
_TAG_FOCAL_PLANE_UNIT = 0xA210
#: FocalPlaneResolutionUnit -> millimetres per unit (2 = inch is the default of the standard).
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}

#: Background that transparent pixels are composited on (RGB).
ALPHA_BACKGROUND = (255, 255, 255)


@dataclass(frozen=True)
class ImageInfo:
    """What the header says: size as stored (before EXIF orientation), format, PIL mode, and
    the EXIF orientation (1-8; 1 = upright or none)."""

    width: int
    height: int
    format: str
    mode: str
    orientation: int = 1

    @property
    def upright_size(self) -> tuple[int, int]:
        """``(width, height)`` as displayed: orientations 5-8 swap the axes (`decode_image`
        turns the pixels the same way)."""
        if self.orientation in (5, 6, 7, 8):
            return self.height, self.width
        return self.width, self.height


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


def _header_orientation(img: Image.Image) -> int:
    """The EXIF orientation from the EXIF block PIL read while opening, or 1. (Not
    ``getexif()``: for a PNG without the block in its header it decodes the whole image.)"""
    raw = img.info.get("exif")
    if not raw:
        return 1
    try:
        exif = Image.Exif()
        exif.load(raw)
        orientation = int(exif.get(_TAG_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - a malformed EXIF block is ignored, as decode_image does
        return 1
    return orientation if 1 <= orientation <= 8 else 1


def probe_image(data: bytes) -> ImageInfo:
    """Read size, format, mode and EXIF orientation from the header only (no pixel is
    decoded)."""
    img = _open(data)
    return ImageInfo(
        width=img.width, height=img.height, format=SUPPORTED_FORMATS[img.format], mode=img.mode,
        orientation=_header_orientation(img),
    )


def _check_pixels(width: int, height: int, max_pixels: int, limit_setting: str) -> None:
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


def _decode_jpeg_reduced(data: bytes, img: Image.Image, want: tuple[int, int],
                         orientation: int) -> np.ndarray | None:
    """A YCbCr or grey JPEG decoded by libjpeg-turbo (``simplejpeg``) at the smallest of its
    scalings m/8 whose stored size is at least ``want`` ``(width, height)``, then turned
    upright; None where PIL should decode it instead (CMYK, or anything libjpeg-turbo
    refuses: PIL then decodes it or says why not). PIL's own reductions are 1/2, 1/4 and
    1/8 only: a 4096 x 2048 panorama that the CNN needs at 1536 x 768 was decoded at 2048 x
    1024 and resized (INTER_AREA); at 3/8 it is decoded at 1536 x 768 directly: decode and
    resize 57-61 -> 32-37 ms CPU in the workers (README, Speed)."""
    if img.mode not in ("RGB", "L"):
        return None
    try:
        rgb = simplejpeg.decode_jpeg(data, "RGB", min_width=want[0], min_height=want[1])
    except ValueError as exc:
        logger.debug("libjpeg-turbo did not decode the JPEG (%s): PIL decodes it", exc)
        return None
    turn = _UPRIGHT.get(orientation)
    return np.ascontiguousarray(turn(rgb)) if turn else rgb


def _to_rgb(img: Image.Image) -> np.ndarray:
    """Any PIL mode -> ``H x W x 3`` uint8 RGB."""
    mode = img.mode
    if mode.startswith("I;16") or mode in ("I", "F"):
        # PIL's convert() would CLIP 16-bit values to 255 instead of scaling them.
        arr = np.asarray(img).astype(np.float64)
        if mode.startswith("I;16"):
            arr = arr / 257.0
        elif mode == "I":
            arr = arr / 257.0 if arr.max(initial=0) > 255 else arr
        else:  # float: 0..1 if it looks normalised, else 0..255
            arr = arr * 255.0 if arr.max(initial=0) <= 1.0 else arr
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


def _ratio(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return out if math.isfinite(out) and out > 0 else None


def exif_fov_deg(
    exif: Image.Exif, stored_width: int, stored_height: int, orientation: int = 1
) -> float | None:
    """Horizontal FOV (degrees) of the UPRIGHT image from its EXIF, or None.

    ``stored_width/height`` are the pixel dimensions as stored in the file (before the EXIF
    orientation); orientations 5-8 swap the axes, so the upright image's horizontal axis is
    the sensor's vertical one.

    1. FocalLengthIn35mmFilm ``f35``: the 35 mm equivalent is defined by the diagonal (the
       crop factor is a ratio of diagonals), so the horizontal extent of the equivalent frame
       is ``43.27 mm * w / hypot(w, h)`` for the upright image of ``w x h`` pixels: 36 mm for a
       3:2 landscape photo, 24 mm for a 3:2 portrait one, 34.6 mm for 4:3 landscape. Then
       ``hfov = 2 atan(extent / (2 f35))``.
    2. Else FocalLength ``f`` (mm) and FocalPlaneX/YResolution (pixels per unit of the sensor
       plane, unit from FocalPlaneResolutionUnit): the sensor extent along the upright image's
       horizontal axis is ``pixels / resolution``; ``hfov = 2 atan(extent / (2 f))``.
       (The resolution refers to the sensor readout, so an image resized after capture gives
       a wrong result; nothing in EXIF tells, and that is rare for uploads.)
    """
    try:
        ifd = exif.get_ifd(_IFD_EXIF)
    except Exception:  # noqa: BLE001 - a malformed EXIF block must not fail the upload
        logger.info("unreadable EXIF sub-IFD; ignoring the FOV")
        return None
    transposed = orientation in (5, 6, 7, 8)
    up_w, up_h = (stored_height, stored_width) if transposed else (stored_width, stored_height)
    f35 = _ratio(ifd.get(_TAG_FOCAL_LENGTH_35MM))
    if f35 is not None:
        extent_mm = FILM_35MM_DIAGONAL_MM * up_w / math.hypot(up_w, up_h)
        return math.degrees(2 * math.atan(extent_mm / (2 * f35)))
    focal_mm = _ratio(ifd.get(_TAG_FOCAL_LENGTH))
    tag = _TAG_FOCAL_PLANE_Y_RES if transposed else _TAG_FOCAL_PLANE_X_RES
    resolution = _ratio(ifd.get(tag))
    if focal_mm is None or resolution is None:
        return None
    unit_mm = _UNIT_MM.get(int(ifd.get(_TAG_FOCAL_PLANE_UNIT, 2) or 2))
    if unit_mm is None:
        return None
    extent_mm = up_w / resolution * unit_mm
    return math.degrees(2 * math.atan(extent_mm / (2 * focal_mm)))


def decode_image(
    data: bytes, max_pixels: int, limit_setting: str = "PANOLOC_MAX_QUERY_PIXELS",
    min_size_px: tuple[int, int] | None = None,
) -> DecodedImage:
    """Decode an upload to upright RGB uint8, refusing oversize images by their header.

    ``limit_setting`` names the setting behind ``max_pixels`` (``PANOLOC_MAX_PANORAMA_PIXELS``
    or ``PANOLOC_MAX_QUERY_PIXELS``) for the error message. ``min_size_px`` ``(width,
    height)``, as displayed: what the caller needs at least; a JPEG is then decoded directly
    at the smallest of libjpeg-turbo's scalings 1/8, 2/8, ..., 8/8 (sides rounded up) that
    keeps both sides at least that (`_decode_jpeg_reduced`: its DCT scaling skips most of the
    work, and no copy of the full image is made), other formats at full size. The pixel limit
    and the EXIF FOV are judged on the full size.
    """
    img = _open(data)
    _check_pixels(img.width, img.height, max_pixels, limit_setting)
    fmt = SUPPORTED_FORMATS[img.format]
    stored_w, stored_h = img.size
    try:
        exif = img.getexif()
        orientation = int(exif.get(_TAG_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - a malformed EXIF block is ignored, not fatal
        exif, orientation = Image.Exif(), 1
    rgb = None
    if min_size_px is not None and fmt == "JPEG":
        want_w, want_h = (max(1, int(n)) for n in min_size_px)
        # As stored: orientations 5-8 swap the axes.
        want = (want_h, want_w) if orientation in (5, 6, 7, 8) else (want_w, want_h)
        rgb = _decode_jpeg_reduced(data, img, want, orientation)
        if rgb is None:  # PIL's reductions (1/2, 1/4, 1/8), picked from the stored size
            img.draft(None, want)
    if rgb is None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                img.load()
                # exif_transpose copies the image even when there is nothing to turn.
                upright = (ImageOps.exif_transpose(img) or img) if orientation != 1 else img
                rgb = _to_rgb(upright)
        except (OSError, SyntaxError, ValueError, EOFError) as exc:
            raise UnsupportedMediaError(f"the {fmt} image could not be decoded: {exc}") from exc
    fov = exif_fov_deg(exif, stored_w, stored_h, orientation)
    if fov is not None and not 1.0 <= fov < 179.0:
        logger.info("ignoring implausible EXIF FOV %.1f°", fov)
        fov = None
    height, width = rgb.shape[:2]
    return DecodedImage(rgb=rgb, width=width, height=height, exif_fov_deg=fov, format=fmt)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """``H x W x 3`` uint8 RGB -> JPEG bytes."""
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"expected an H x W x 3 uint8 RGB image, got {arr.shape} {arr.dtype}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
