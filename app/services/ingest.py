"""Accepting panorama uploads: stream to disk, check, store content-addressed, queue.

The upload is copied in chunks to ``<data_dir>/tmp`` while its SHA-256 is computed and its
size checked against ``max_upload_bytes``; it is never held in memory whole. The header is
then probed (format, size, 2:1 aspect) and the pixels test-decoded cheaply (JPEG at 1/8
scale) so a truncated or corrupt file is refused now with a 4xx instead of failing later
in the worker. A known SHA-256 returns the existing panorama instead of a duplicate; a new
one is renamed into the image store (written once, `ImageStore.adopt`).

Deleting a panorama that a worker is processing right now is allowed: the worker's final
``UPDATE ... WHERE id = ? AND lease_owner = ?`` then matches no row and its result is
dropped (the storage layer guards it), and its descriptor file is removed by the reconcile
at the next index sync.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
import math
import os
import tempfile
import warnings
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from PIL import Image
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.config import Settings
from app.exceptions import (
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    StorageError,
    UnsupportedMediaError,
)
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore, ImageStore
from app.vision.imageio import probe_image

logger = logging.getLogger(__name__)

CHUNK_BYTES = 1024 * 1024
#: Enough of the file for PIL to read the header of any sane JPEG/PNG/WebP (EXIF/XMP blocks
#: in front of the JPEG frame header included).
PROBE_BYTES = 4 * 1024 * 1024

EXTENSION_BY_FORMAT = {"JPEG": "jpg", "PNG": "png", "WEBP": "webp"}


@dataclass
class StagedUpload:
    """An upload copied to ``path`` under ``data_dir/tmp`` (the caller removes it)."""

    path: Path
    sha256: str
    size_bytes: int


async def stage_upload(
    read: Callable[[int], Awaitable[bytes]], settings: Settings
) -> StagedUpload:
    """Copy an upload (``read(n)`` returns up to n bytes, b"" at the end) to a temp file in
    ``settings.uploads_tmp_dir``, hashing it; 413 as soon as it passes ``max_upload_bytes``."""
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
                    raise PayloadTooLargeError(
                        f"the upload is larger than {settings.max_upload_bytes} bytes "
                        "(setting PANOLOC_MAX_UPLOAD_BYTES); send a smaller image",
                        limit=settings.max_upload_bytes,
                        actual=size,
                    )
                digest.update(chunk)
                out.write(chunk)
    except OSError as exc:
        path.unlink(missing_ok=True)
        raise _storage_error(settings, exc) from exc
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return StagedUpload(path=path, sha256=digest.hexdigest(), size_bytes=size)


def _storage_error(settings: Settings, exc: OSError) -> StorageError:
    return StorageError(
        f"could not stage the upload in {settings.uploads_tmp_dir}: {exc.strerror or exc} "
        f"(check free disk space and that PANOLOC_DATA_DIR={settings.data_dir} is writable)"
    )


def read_prefix(path: Path, n_bytes: int = PROBE_BYTES) -> bytes:
    with open(path, "rb") as f:
        return f.read(n_bytes)


def check_decodable(path: Path, fmt: str) -> None:
    """Decode the pixels once, cheaply, so corrupt or truncated files are refused now.

    JPEG decodes at 1/8 scale (PIL ``draft``: the DCT skips the fine coefficients), which
    still reads every entropy-coded segment, so truncation is detected at a fraction of the
    cost of a full decode.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                if fmt == "JPEG":
                    img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
                img.load()
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise UnsupportedMediaError(
            f"the {fmt} image is corrupt or truncated ({exc}); send the complete file"
        ) from exc


def check_equirectangular_size(width: int, height: int, tolerance: float) -> None:
    aspect = width / height if height else math.inf
    if abs(aspect - 2.0) > 2.0 * tolerance:
        raise InvalidInputError(
            f"a panorama must be equirectangular with a 2:1 aspect ratio (within "
            f"{tolerance:.0%}); this image is {width}x{height} (aspect {aspect:.3f})",
            field="image",
        )


def normalize_heading_deg(heading_deg: float | None) -> float | None:
    if heading_deg is None:
        return None
    if not math.isfinite(heading_deg):
        raise InvalidInputError(f"heading_deg must be a finite number, got {heading_deg}",
                                field="heading_deg")
    return float(heading_deg) % 360.0


def find_by_sha256(session: Session, sha256: str) -> Panorama | None:
    return session.scalars(select(Panorama).where(Panorama.sha256 == sha256)).first()


def accept_panorama(
    session: Session,
    settings: Settings,
    image_store: ImageStore,
    staged: StagedUpload,
    *,
    lat: float,
    lon: float,
    heading_deg: float | None = None,
    captured_at: dt.date | None = None,
    external_id: str | None = None,
) -> tuple[Panorama, bool]:
    """Validate a staged upload and record it as ``queued``.

    Returns ``(panorama, created)``; ``created`` is False when an image with the same
    SHA-256 exists already (that panorama is returned unchanged, the new metadata ignored).
    The staged file is consumed (moved into the image store or deleted).
    """
    try:
        existing = find_by_sha256(session, staged.sha256)
        if existing is not None:
            logger.info("upload %s… is panorama %s already", staged.sha256[:12], existing.id)
            return existing, False
        info = probe_image(read_prefix(staged.path))
        pixels = info.width * info.height
        if pixels > settings.max_panorama_pixels:
            raise PayloadTooLargeError(
                f"the panorama has {info.width}x{info.height} = {pixels} pixels, more than "
                f"the limit of {settings.max_panorama_pixels} (setting "
                "PANOLOC_MAX_PANORAMA_PIXELS); downscale it",
                limit=settings.max_panorama_pixels,
                actual=pixels,
            )
        check_equirectangular_size(info.width, info.height, settings.aspect_tolerance)
        check_decodable(staged.path, info.format)
        # Hashed while it was staged: renamed into place, not copied and hashed again.
        rel_path = image_store.adopt(staged.path, staged.sha256, EXTENSION_BY_FORMAT[info.format])
        panorama = Panorama(
            sha256=staged.sha256,
            status=PanoramaStatus.QUEUED.value,
            lat=lat,
            lon=lon,
            heading_deg=normalize_heading_deg(heading_deg),
            captured_at=captured_at,
            external_id=external_id,
            image_path=str(rel_path),
            image_format=info.format,
            width_px=info.width,
            height_px=info.height,
        )
        session.add(panorama)
        try:
            session.commit()
        except IntegrityError:
            # A concurrent upload of the same image won the race: return its row.
            session.rollback()
            existing = find_by_sha256(session, staged.sha256)
            if existing is None:
                raise
            return existing, False
        logger.info("panorama %s queued (%dx%d %s, %d bytes)", panorama.id, info.width,
                    info.height, info.format, staged.size_bytes)
        return panorama, True
    finally:
        staged.path.unlink(missing_ok=True)


def get_panorama(session: Session, panorama_id: int) -> Panorama:
    panorama = session.get(Panorama, panorama_id)
    if panorama is None:
        raise NotFoundError(f"panorama {panorama_id} does not exist")
    return panorama


def list_panoramas(
    session: Session, status: str | None, limit: int, offset: int,
    ids: Sequence[int] | None = None,
) -> tuple[list[Panorama], int]:
    """A page of panoramas, newest first, and the total count matching ``status`` (and
    ``ids``, when given)."""
    query = select(Panorama)
    count = select(func.count()).select_from(Panorama)
    if status is not None:
        query = query.where(Panorama.status == status)
        count = count.where(Panorama.status == status)
    if ids is not None:
        query = query.where(Panorama.id.in_(ids))
        count = count.where(Panorama.id.in_(ids))
    items = session.scalars(
        query.order_by(Panorama.id.desc()).limit(limit).offset(offset)
    ).all()
    return list(items), int(session.scalar(count) or 0)


def delete_panorama(
    session: Session,
    panorama_id: int,
    index: PanoramaIndex,
    image_store: ImageStore,
    descriptor_store: DescriptorStore,
) -> None:
    """Remove a panorama from the index (at once), the DB, and its image and descriptor
    files. The image file is kept if another row still references it (never, with the
    unique SHA-256, but cheap to respect)."""
    panorama = get_panorama(session, panorama_id)
    image_path = panorama.image_path
    index.remove(panorama_id)
    session.delete(panorama)
    session.commit()
    still_used = session.scalar(
        select(func.count()).select_from(Panorama).where(Panorama.image_path == image_path)
    )
    if not still_used:
        image_store.delete(image_path)
    descriptor_store.delete(panorama_id)
    logger.info("panorama %s deleted", panorama_id)
