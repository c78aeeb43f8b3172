"""Accepting panorama uploads: check, store content-addressed, queue; and the other changes of
a panorama (metadata, retry, delete).

The upload was staged and is checked by `app.services.uploads` (streamed to
``<data_dir>/tmp`` and hashed, header probed, 2:1 as displayed, test-decoded) so a truncated
or corrupt file is refused now with a 4xx instead of failing later in the worker. A known
SHA-256 returns the existing panorama instead of a duplicate (saying which of the metadata
sent differ from the stored ones: `PATCH /panoramas/{id}` changes them), and requeues it
when it had failed; a new one is renamed into the image store (written once,
`ImageStore.adopt`).

Deleting is consistent with the DB: the row is deleted and committed FIRST; only then do the
index and the files follow. A failed commit leaves everything as it was (still searchable);
a file that cannot be removed after the commit is left to the reconcile
(`app.services.reconcile`). Deleting a panorama that a worker is processing right now is
allowed: the worker's final ``UPDATE ... WHERE id = ? AND lease_owner = ?`` then matches no
row, its result is dropped and the worker removes the descriptor file it wrote.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from app import jobs
from app.core.config import Settings
from app.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ServiceUnavailableError,
    StorageError,
)
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.services.uploads import (
    EXTENSION_BY_FORMAT,
    METADATA_FIELDS,
    StagedUpload,
    check_decodable,
    check_external_id,
    check_panorama_image,
    check_position,
    metadata_differences,
    normalize_heading_deg,
    read_prefix,
)
from app.storage import DescriptorStore, ImageStore
from app.vision.imageio import ImageInfo, probe_image

logger = logging.getLogger(__name__)

# --- accepting an upload ---------------------------------------------------------------------


@dataclass
class Accepted:
    """What `accept_panorama` did: ``created`` a new panorama, or found the same image
    (``created`` False) and ``requeued`` it when it had failed; ``differing_fields`` are the
    metadata sent that differ from the stored ones (kept: see `update_panorama`)."""

    panorama: Panorama
    created: bool
    requeued: bool = False
    differing_fields: list[str] = field(default_factory=list)


def _checked_info(staged: StagedUpload, settings: Settings) -> tuple[ImageInfo, int, int]:
    info = probe_image(read_prefix(staged.path))
    width, height = check_panorama_image(info, settings)
    check_decodable(staged.path, info.format)
    return info, width, height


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
) -> Accepted:
    """Validate a staged upload and record it as ``queued``.

    An image with the same SHA-256 stored already is returned (``created`` False) with its
    own metadata, the fields sent that differ listed; a ``failed`` one is checked again like
    a new upload, its image file restored if it went missing, and requeued. The staged file
    is consumed (moved into the image store or deleted).
    """
    try:
        sent = {"lat": lat, "lon": lon, "heading_deg": normalize_heading_deg(heading_deg),
                "captured_at": captured_at, "external_id": check_external_id(external_id)}
        existing = find_by_sha256(session, staged.sha256)
        if existing is not None:
            return _accept_existing(session, settings, image_store, staged, existing, sent)
        info, width, height = _checked_info(staged, settings)
        # Hashed while it was staged: renamed into place, not copied and hashed again.
        rel_path = image_store.adopt(staged.path, staged.sha256, EXTENSION_BY_FORMAT[info.format])
        panorama = Panorama(
            sha256=staged.sha256,
            status=PanoramaStatus.QUEUED.value,
            image_path=str(rel_path),
            image_format=info.format,
            # As displayed (EXIF orientation applied), as the worker decodes it.
            width_px=width,
            height_px=height,
            **sent,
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
            return Accepted(existing, created=False,
                            differing_fields=metadata_differences(existing, sent))
        except SQLAlchemyError as exc:
            session.rollback()
            _drop_unreferenced_image(session, image_store, str(rel_path))
            raise ServiceUnavailableError(
                f"the panorama could not be recorded: the database refused the write "
                f"({type(exc).__name__}); nothing was stored, try again"
            ) from exc
        logger.info("panorama %s queued (%dx%d %s, %d bytes)", panorama.id, width, height,
                    info.format, staged.size_bytes)
        return Accepted(panorama, created=True)
    finally:
        staged.path.unlink(missing_ok=True)


def _accept_existing(session: Session, settings: Settings, image_store: ImageStore,
                     staged: StagedUpload, existing: Panorama,
                     sent: dict[str, Any]) -> Accepted:
    differing = metadata_differences(existing, sent)
    if differing:
        logger.info("upload %s… is panorama %s already; kept its stored %s (PATCH changes "
                    "them)", staged.sha256[:12], existing.id, ", ".join(differing))
    else:
        logger.info("upload %s… is panorama %s already", staged.sha256[:12], existing.id)
    if existing.status != PanoramaStatus.FAILED.value:
        return Accepted(existing, created=False, differing_fields=differing)
    # A failed panorama uploaded again: the caller wants it processed. Checked like a new
    # upload (the rules may have changed since), its image put back if it went missing.
    info, _, _ = _checked_info(staged, settings)
    image_store.adopt(staged.path, staged.sha256, EXTENSION_BY_FORMAT[info.format])
    requeued = _requeue_failed(session, existing.id)
    logger.info("panorama %s was failed; uploaded again, requeued", existing.id)
    return Accepted(session.get(Panorama, existing.id, populate_existing=True) or existing,
                    created=False, requeued=requeued, differing_fields=differing)


def _requeue_failed(session: Session, panorama_id: int) -> bool:
    """Requeue the panorama if (still) failed, in one guarded UPDATE; True when it was."""
    n = jobs.requeue_where(session, Panorama.id == panorama_id,
                           Panorama.status == PanoramaStatus.FAILED.value)
    session.commit()
    return n == 1


def _drop_unreferenced_image(session: Session, image_store: ImageStore, image_path: str) -> None:
    """Remove a stored image no row references (after a failed insert); when the DB cannot
    tell, the reconcile decides later."""
    try:
        used = session.scalar(
            select(func.count()).select_from(Panorama).where(Panorama.image_path == image_path)
        )
    except SQLAlchemyError:
        session.rollback()
        return
    if not used:
        image_store.delete(image_path)


def find_by_sha256(session: Session, sha256: str) -> Panorama | None:
    return session.scalars(select(Panorama).where(Panorama.sha256 == sha256)).first()


# --- reading, changing, deleting -------------------------------------------------------------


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


def retry_panorama(session: Session, panorama_id: int) -> Panorama:
    """Requeue a ``failed`` panorama (as new: no attempt used); 409 for any other state."""
    panorama = get_panorama(session, panorama_id)
    if not _requeue_failed(session, panorama_id):
        session.refresh(panorama)
        raise ConflictError(
            f"panorama {panorama_id} is {panorama.status}, not failed: there is nothing to retry"
        )
    logger.info("panorama %s requeued by a retry", panorama_id)
    return session.get(Panorama, panorama_id, populate_existing=True) or panorama


def update_panorama(session: Session, panorama_id: int, changes: dict[str, Any]) -> Panorama:
    """Change a panorama's metadata (keys of `METADATA_FIELDS`; None clears heading_deg,
    captured_at and external_id), validated like an upload. Nothing else needs to follow:
    the descriptors do not depend on them, and the query reads position and heading from the
    DB (the GPS prior, position grouping, the compass heading of a match)."""
    unknown = sorted(set(changes) - set(METADATA_FIELDS))
    if unknown:
        raise InvalidInputError(f"cannot change {', '.join(unknown)}", field=unknown[0])
    for name in ("lat", "lon"):
        if name in changes and changes[name] is None:
            raise InvalidInputError(f"{name} cannot be removed, only changed", field=name)
    panorama = get_panorama(session, panorama_id)
    values = dict(changes)
    if "heading_deg" in values:
        values["heading_deg"] = normalize_heading_deg(values["heading_deg"])
    if "external_id" in values:
        values["external_id"] = check_external_id(values["external_id"])
    check_position(values.get("lat", panorama.lat), values.get("lon", panorama.lon))
    for name, value in values.items():
        setattr(panorama, name, value)
    try:
        session.commit()
    except SQLAlchemyError as exc:
        session.rollback()
        raise ServiceUnavailableError(
            f"panorama {panorama_id} could not be changed: the database refused the write "
            f"({type(exc).__name__}); it is unchanged, try again"
        ) from exc
    logger.info("panorama %s metadata changed: %s", panorama_id, ", ".join(sorted(values)))
    return panorama


def delete_panorama(
    session: Session,
    panorama_id: int,
    index: PanoramaIndex,
    image_store: ImageStore,
    descriptor_store: DescriptorStore,
) -> str:
    """Delete a panorama: the DB row first (committed), then the index entry and the files.
    Returns its image path (for the caller's caches).

    A failed commit raises a 503 and changes nothing (the panorama stays searchable). After
    the commit the index forgets it at once; a file that cannot be removed then is logged and
    left for the reconcile, which removes files without a row. The image file is kept if
    another row still references it (never, with the unique SHA-256, but cheap to respect).
    """
    panorama = get_panorama(session, panorama_id)
    image_path = panorama.image_path
    session.delete(panorama)
    try:
        session.commit()
    except SQLAlchemyError as exc:
        session.rollback()
        raise ServiceUnavailableError(
            f"panorama {panorama_id} could not be deleted: the database refused the write "
            f"({type(exc).__name__}); it is unchanged and still searchable, try again"
        ) from exc
    index.remove(panorama_id)
    try:
        still_used = session.scalar(
            select(func.count()).select_from(Panorama).where(Panorama.image_path == image_path)
        )
    except SQLAlchemyError:
        session.rollback()
        still_used = 1  # cannot tell now: the reconcile decides later
    try:
        if not still_used:
            image_store.delete(image_path)
        descriptor_store.delete(panorama_id)
    except (OSError, StorageError) as exc:
        logger.warning("panorama %s deleted, but its files could not all be removed (%s); the "
                       "reconcile removes them later", panorama_id, exc)
    logger.info("panorama %s deleted", panorama_id)
    return image_path
