"""Reading and checking what a client sends, before anything is recorded: an upload streamed
to ``<data_dir>/tmp`` (hashed on the way, bounded by ``max_upload_bytes``; never held in memory
whole), a query photo read into memory (a query needs no disk), the image probed and
test-decoded (format, pixel limit, THE 2:1 check on the size as displayed, truncation), and the
metadata fields checked (heading, external_id, position) and compared with a stored
panorama's. `app.services.ingest` records what passes.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import unicodedata
import warnings
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from app.core.config import Settings
from app.core.files import is_transient_os_error
from app.exceptions import (
    InvalidInputError,
    PayloadTooLargeError,
    StorageError,
    UnsupportedMediaError,
)
from app.models import Panorama
from app.vision.imageio import ImageInfo
from app.vision.panorama import check_equirectangular

CHUNK_BYTES = 1024 * 1024
#: Enough of the file for PIL to read the header of any sane JPEG/PNG/WebP (EXIF/XMP blocks
#: in front of the JPEG frame header included).
PROBE_BYTES = 4 * 1024 * 1024
#: Longest ``external_id`` (the column holds 255; the form field allows this many).
EXTERNAL_ID_MAX_CHARS = 200

EXTENSION_BY_FORMAT = {"JPEG": "jpg", "PNG": "png", "WEBP": "webp"}
#: The metadata a caller gives a panorama (upload, ``PATCH``), in the order reported.
METADATA_FIELDS = ("lat", "lon", "heading_deg", "captured_at", "external_id")


# --- reading uploads -----------------------------------------------------------------------


@dataclass
class StagedUpload:
    """An upload copied to ``path`` under ``data_dir/tmp`` (the caller removes it)."""

    path: Path
    sha256: str
    size_bytes: int


def _too_large(settings: Settings, size: int) -> PayloadTooLargeError:
    return PayloadTooLargeError(
        f"the upload is larger than {settings.max_upload_bytes} bytes "
        "(setting PANOLOC_MAX_UPLOAD_BYTES); send a smaller image",
        limit=settings.max_upload_bytes,
        actual=size,
    )


async def stage_upload(
    read: Callable[[int], Awaitable[bytes]], settings: Settings
) -> StagedUpload:
    """Copy an upload (``read(n)`` returns up to n bytes, b"" at the end) to a temp file in
    ``settings.uploads_tmp_dir``, hashing it; 413 as soon as it passes ``max_upload_bytes``.
    (A process killed meanwhile leaves the ``upload-*.part`` file; the reconcile removes it.)"""
    try:
        settings.uploads_tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix="upload-", suffix=".part",
                                    dir=settings.uploads_tmp_dir)
    except OSError as exc:
        raise _storage_error(settings, exc) from exc
    path = Path(name)
    digest = hashlib.sha256()
    size = 0
    try:
        with os.fdopen(fd, "wb") as out:
            while chunk := await read(CHUNK_BYTES):
                size += len(chunk)
                if size > settings.max_upload_bytes:
                    raise _too_large(settings, size)
                digest.update(chunk)
                out.write(chunk)
    except OSError as exc:
        path.unlink(missing_ok=True)
        raise _storage_error(settings, exc) from exc
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return StagedUpload(path=path, sha256=digest.hexdigest(), size_bytes=size)


async def read_in_memory(read: Callable[[int], Awaitable[bytes]], settings: Settings) -> bytes:
    """An upload's bytes in memory (a query photo: it needs no disk, so a full or read-only
    data directory cannot fail a query); 413 as soon as it passes ``max_upload_bytes``."""
    chunks: list[bytes] = []
    size = 0
    while chunk := await read(CHUNK_BYTES):
        size += len(chunk)
        if size > settings.max_upload_bytes:
            raise _too_large(settings, size)
        chunks.append(chunk)
    return b"".join(chunks)


def _storage_error(settings: Settings, exc: OSError) -> StorageError:
    return StorageError(
        f"could not stage the upload in {settings.uploads_tmp_dir}: {exc.strerror or exc} "
        f"(check free disk space and that PANOLOC_DATA_DIR={settings.data_dir} is writable)",
        transient=is_transient_os_error(exc),
    )


def read_prefix(path: Path, n_bytes: int = PROBE_BYTES) -> bytes:
    with open(path, "rb") as f:
        return f.read(n_bytes)


# --- checking the image ----------------------------------------------------------------------


def _jpeg_data_ends_early(img: Image.Image) -> bool:
    """True when the decoder ran out of entropy-coded data before the last row the header
    claims (the file ends, or has its end marker, too early). libjpeg then only warns and
    leaves the missing blocks' coefficients zero: they decode to exactly mid-grey (128 in
    every channel), a whole block row at the bottom. A real photo practically never has a
    full bottom row of exactly 128 (a panorama's nadir is blurred or a patch, not flat
    mid-grey); PIL gives no other sign."""
    if img.mode not in ("RGB", "L"):
        return False  # CMYK/YCCK: missing blocks are not mid-grey after conversion
    arr = np.asarray(img)
    return arr.shape[0] > 1 and bool(np.all(arr[-1] == 128))


def check_decodable(path: Path, fmt: str) -> None:
    """Decode the pixels once, cheaply, so corrupt or truncated files are refused now.

    JPEG decodes at 1/8 scale (PIL ``draft``: the DCT skips the fine coefficients), which
    still reads every entropy-coded segment, so truncation is detected at a fraction of the
    cost of a full decode: a file cut short raises, one whose data ends before the rows its
    header claims (`_jpeg_data_ends_early`) is refused too.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                if fmt == "JPEG":
                    img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
                img.load()
                ends_early = fmt == "JPEG" and _jpeg_data_ends_early(img)
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise UnsupportedMediaError(
            f"the {fmt} image is corrupt or truncated ({exc}); send the complete file"
        ) from exc
    if ends_early:
        raise UnsupportedMediaError(
            "the JPEG image is truncated: its data ends before the last rows its header "
            "claims (they would be flat grey); send the complete file"
        )


def check_panorama_image(info: ImageInfo, settings: Settings) -> tuple[int, int]:
    """Pixel limit, then THE 2:1 check (`app.vision.panorama.check_equirectangular`, which
    the worker's extraction runs too) on the size as displayed, after the EXIF orientation,
    and the minimum size. Returns that upright ``(width, height)``."""
    pixels = info.width * info.height
    if pixels > settings.max_panorama_pixels:
        raise PayloadTooLargeError(
            f"the panorama has {info.width}x{info.height} = {pixels} pixels, more than "
            f"the limit of {settings.max_panorama_pixels} (setting "
            "PANOLOC_MAX_PANORAMA_PIXELS); downscale it",
            limit=settings.max_panorama_pixels,
            actual=pixels,
        )
    width, height = info.upright_size
    check_equirectangular(width, height, settings.aspect_tolerance,
                          min_height_px=settings.min_panorama_height_px)
    return width, height


# --- checking the metadata -------------------------------------------------------------------


def normalize_heading_deg(heading_deg: float | None) -> float | None:
    if heading_deg is None:
        return None
    if not math.isfinite(heading_deg):
        raise InvalidInputError(f"heading_deg must be a finite number, got {heading_deg}",
                                field="heading_deg")
    return float(heading_deg) % 360.0


def check_external_id(value: str | None) -> str | None:
    """``external_id`` as stored: None for empty; control characters (NUL, newlines, ...:
    PostgreSQL refuses NUL in text, logs and CSV exports break on the others) and overlong
    values are a 422 on every database."""
    if value is None or value == "":
        return None
    bad = sorted({f"U+{ord(c):04X}" for c in value if unicodedata.category(c) == "Cc"})
    if bad:
        raise InvalidInputError(
            f"external_id must not contain control characters (found {', '.join(bad)})",
            field="external_id",
        )
    if len(value) > EXTERNAL_ID_MAX_CHARS:
        raise InvalidInputError(
            f"external_id must be at most {EXTERNAL_ID_MAX_CHARS} characters, got {len(value)}",
            field="external_id",
        )
    return value


def check_position(lat: float, lon: float) -> None:
    """The ranges the form fields declare, for callers that bypass them."""
    if not (math.isfinite(lat) and -90 <= lat <= 90):
        raise InvalidInputError(f"lat must be between -90 and 90, got {lat}", field="lat")
    if not (math.isfinite(lon) and -180 <= lon <= 180):
        raise InvalidInputError(f"lon must be between -180 and 180, got {lon}", field="lon")


def metadata_of(panorama: Panorama) -> dict[str, Any]:
    return {name: getattr(panorama, name) for name in METADATA_FIELDS}


def metadata_differences(panorama: Panorama, sent: dict[str, Any]) -> list[str]:
    """The fields in ``sent`` (None = not sent; positions compared to 1e-9 degrees, about
    0.1 mm) whose value differs from the stored one, in `METADATA_FIELDS` order."""
    differ = []
    for name in METADATA_FIELDS:
        new, old = sent.get(name), getattr(panorama, name)
        if new is None:
            continue
        if isinstance(new, float) and old is not None:
            same = abs(new - old) <= 1e-9
        else:
            same = new == old
        if not same:
            differ.append(name)
    return differ
