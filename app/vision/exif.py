"""What an image's EXIF block says, read from the header only: its orientation and the
horizontal FOV its lens gives (`app.vision.imageio` uses both before decoding a pixel)."""

from __future__ import annotations

import logging
import math

from PIL import Image

from app.vision.png_strips import PngHeader

logger = logging.getLogger(__name__)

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

def header_exif(img: Image.Image, png: PngHeader | None) -> Image.Exif:
    """The EXIF block from the header (for a PNG, its eXIf chunk wherever it stands), or an
    empty one. (Not a PNG's ``getexif()``: without the block in its header it decodes the
    whole image.)"""
    raw = png.exif if png is not None and png.exif else img.info.get("exif")
    exif = Image.Exif()
    if not raw:
        return exif
    try:
        exif.load(raw)
    except Exception:  # noqa: BLE001 - a malformed EXIF block is ignored, not fatal
        return Image.Exif()
    return exif


def orientation(exif: Image.Exif) -> int:
    try:
        orientation = int(exif.get(_TAG_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - a malformed EXIF value is ignored
        return 1
    return orientation if 1 <= orientation <= 8 else 1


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
