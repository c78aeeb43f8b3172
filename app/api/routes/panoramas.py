"""``/panoramas``: upload, status, list, change metadata, retry, delete (the rendered views:
`app.api.routes.views`). Thin: validate, call one service function, return a schema."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import (
    APIRouter,
    File,
    Form,
    Path,
    Query,
    Request,
    Response,
    UploadFile,
    status,
)
from fastapi.responses import JSONResponse
from pydantic import Field
from starlette.concurrency import run_in_threadpool

from app.api.deps import (
    DescriptorStoreDep,
    ImageStoreDep,
    IndexDep,
    ReadKeyDep,
    SessionDep,
    SettingsDep,
    ViewCacheDep,
    WriteKeyDep,
)
from app.api.forms import PLAIN_DECIMAL, PLAIN_INTEGER, SingleFieldsDep
from app.exceptions import InvalidInputError
from app.schemas import (
    ErrorPublic,
    PanoramaCreatedPublic,
    PanoramaListPublic,
    PanoramaMetadataPublic,
    PanoramaPublic,
    PanoramaStatusName,
    PanoramaUpdate,
    ValidationErrorPublic,
)
from app.services import ingest, panoramas, uploads, views

#: Every route here has parameters: its 422 is our error body (not FastAPI's default schema).
router = APIRouter(prefix="/panoramas", tags=["panoramas"], responses={
    422: {"model": ValidationErrorPublic, "description": "A parameter is missing or invalid"}})

_ERRORS = {
    401: {"model": ErrorPublic, "description": "X-API-Key missing (PANOLOC_API_KEY is set)"},
    403: {"model": ErrorPublic, "description": "X-API-Key wrong"},
}
#: The reads' key errors (only where PANOLOC_READ_API_KEY is set; else reads are public).
READ_ERRORS = {
    401: {"model": ErrorPublic,
          "description": "X-API-Key missing (PANOLOC_READ_API_KEY is set; unset: reads are public)"},
    403: {"model": ErrorPublic, "description": "X-API-Key wrong"},
}
#: Ids are 32-bit integers in the DB (PostgreSQL INTEGER); a larger one cannot exist, and
#: passing it to the driver would overflow (a 500) instead of a clear 422.
PANORAMA_ID_MAX = 2**31 - 1
PanoramaId = Annotated[
    int, Path(ge=1, le=PANORAMA_ID_MAX, description="Panorama id"), PLAIN_INTEGER
]
#: A page cannot start beyond the number of ids there can be; a larger offset (2^63) would
#: overflow the driver's 64-bit integer (a 500) instead of a clear 422.
OFFSET_MAX = PANORAMA_ID_MAX
#: The largest page of GET /panoramas (and the most ids it filters on at once).
LIST_MAX = 500


def panorama_public(panorama) -> PanoramaPublic:
    out = PanoramaPublic.model_validate(panorama)
    out.view_url = views.view_url(panorama.id, panorama.heading_deg or 0.0, 90.0)
    return out


def parse_captured_at(value: str | None) -> dt.date | None:
    """ISO date (``2021-06-04``) or datetime (``2021-06-04T10:30:00Z``) -> its date."""
    if value is None or value.strip() == "":
        return None
    text = value.strip()
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        pass
    try:
        return dt.datetime.fromisoformat(text.replace("Z", "+00:00")).date()
    except ValueError:
        raise InvalidInputError(
            f"captured_at must be an ISO date or datetime (e.g. 2021-06-04), got {value!r}",
            field="captured_at",
        ) from None


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=PanoramaCreatedPublic,
    dependencies=[WriteKeyDep, SingleFieldsDep],
    summary="Upload an equirectangular panorama",
    responses={
        200: {"model": PanoramaCreatedPublic,
              "description": "Same image uploaded before (see metadata_differs)"},
        **_ERRORS,
        413: {"model": ErrorPublic, "description": "Too many bytes or pixels"},
        415: {"model": ErrorPublic, "description": "Not a JPEG/PNG/WebP image, or truncated"},
        422: {"model": ValidationErrorPublic,
              "description": "Bad field, a field sent twice, or the image is not 2:1 or too small"},
        503: {"model": ErrorPublic, "description": "Data directory or database not writable"},
    },
)
async def upload_panorama(
    settings: SettingsDep,
    session: SessionDep,
    image_store: ImageStoreDep,
    image: Annotated[UploadFile, File(description="Equirectangular JPEG/PNG/WebP, 2:1")],
    lat: Annotated[
        float, Form(ge=-90, le=90, description="Latitude, WGS84 degrees"), PLAIN_DECIMAL
    ],
    lon: Annotated[
        float, Form(ge=-180, le=180, description="Longitude, WGS84 degrees"), PLAIN_DECIMAL
    ],
    heading_deg: Annotated[
        float | None,
        Form(allow_inf_nan=False,
             description="Compass heading of the centre column (0 = north, clockwise)"),
        PLAIN_DECIMAL,
    ] = None,
    captured_at: Annotated[
        str | None, Form(description="ISO date or datetime of capture", examples=["2021-06-04"])
    ] = None,
    external_id: Annotated[
        str | None, Form(max_length=200, description="Your own id for this panorama")
    ] = None,
):
    """Stores the image (content-addressed by SHA-256) and queues it for descriptor
    extraction: **202** with the status URL to poll. The same image uploaded again returns
    the existing panorama with **200** and `already_existed: true` (header
    `X-Panoloc-Existing: true`); its stored metadata are kept and returned in `stored`, and
    `metadata_differs: true` (with `differing_fields`) says when a field you sent differs
    from them: change them with `PATCH /panoramas/{id}`. A panorama that had **failed** is
    requeued by uploading it again (**202**, `requeued: true`)."""
    captured = parse_captured_at(captured_at)
    staged = await uploads.stage_upload(image.read, settings)
    accepted = await run_in_threadpool(
        ingest.accept_panorama, session, settings, image_store, staged,
        lat=lat, lon=lon, heading_deg=heading_deg, captured_at=captured,
        external_id=external_id or None,
    )
    panorama, created = accepted.panorama, accepted.created
    body = PanoramaCreatedPublic(
        id=panorama.id, status=panorama.status, status_url=f"/panoramas/{panorama.id}",
        already_existed=not created, sha256=panorama.sha256, requeued=accepted.requeued,
        metadata_differs=bool(accepted.differing_fields),
        differing_fields=accepted.differing_fields,
        stored=None if created else PanoramaMetadataPublic.model_validate(panorama),
    )
    queued_now = created or accepted.requeued
    return JSONResponse(
        body.model_dump(mode="json"),
        status_code=status.HTTP_202_ACCEPTED if queued_now else status.HTTP_200_OK,
        headers={"Location": body.status_url,
                 "X-Panoloc-Existing": "false" if created else "true"},
    )


@router.get("", response_model=PanoramaListPublic, summary="List panoramas (newest first)",
            dependencies=[ReadKeyDep], responses=READ_ERRORS)
def list_panoramas(
    session: SessionDep,
    status_filter: Annotated[
        PanoramaStatusName | None,
        Query(alias="status", description="Only panoramas in this state"),
    ] = None,
    ids: Annotated[
        list[Annotated[int, Field(ge=1, le=PANORAMA_ID_MAX)]] | None,
        Query(alias="id", max_length=LIST_MAX,
              description="Only these panoramas (repeat: `?id=3&id=7`); unknown ids are left "
              "out, so a client waiting for its uploads polls them all in one request"),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=LIST_MAX), PLAIN_INTEGER] = 50,
    offset: Annotated[int, Query(ge=0, le=OFFSET_MAX), PLAIN_INTEGER] = 0,
) -> PanoramaListPublic:
    items, total = panoramas.list_panoramas(session, status_filter, limit, offset, ids=ids)
    return PanoramaListPublic(
        items=[panorama_public(p) for p in items], total=total, limit=limit, offset=offset
    )


@router.get(
    "/{panorama_id}",
    response_model=PanoramaPublic,
    summary="A panorama and its processing status",
    dependencies=[ReadKeyDep],
    responses={**READ_ERRORS, 404: {"model": ErrorPublic, "description": "No such panorama"}},
)
def get_panorama(session: SessionDep, panorama_id: PanoramaId) -> PanoramaPublic:
    return panorama_public(panoramas.get_panorama(session, panorama_id))


@router.patch(
    "/{panorama_id}",
    response_model=PanoramaPublic,
    dependencies=[WriteKeyDep],
    summary="Change a panorama's metadata (position, heading, capture date, external id)",
    responses={
        **_ERRORS,
        404: {"model": ErrorPublic, "description": "No such panorama"},
        422: {"model": ValidationErrorPublic, "description": "Bad field"},
    },
)
def update_panorama(
    session: SessionDep, panorama_id: PanoramaId, changes: PanoramaUpdate
) -> PanoramaPublic:
    """Only the fields in the body change; `null` clears `heading_deg`, `captured_at` or
    `external_id`. Queries see the change at once: position and heading are read from the
    database (the GPS prior, position grouping, compass headings); the descriptors do not
    depend on them."""
    values = changes.model_dump(exclude_unset=True)
    if "captured_at" in values:
        values["captured_at"] = parse_captured_at(values["captured_at"])
    return panorama_public(panoramas.update_panorama(session, panorama_id, values))


@router.post(
    "/{panorama_id}/retry",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=PanoramaPublic,
    dependencies=[WriteKeyDep],
    summary="Queue a failed panorama again",
    responses={
        **_ERRORS,
        404: {"model": ErrorPublic, "description": "No such panorama"},
        409: {"model": ErrorPublic, "description": "The panorama has not failed"},
    },
)
def retry_panorama(session: SessionDep, panorama_id: PanoramaId) -> PanoramaPublic:
    """A `failed` panorama goes back to `queued` as if new (its attempts reset, the error
    cleared): **202**. Any other state: **409**."""
    return panorama_public(panoramas.retry_panorama(session, panorama_id))


@router.delete(
    "/{panorama_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[WriteKeyDep],
    summary="Delete a panorama (index, DB row, files)",
    responses={
        **_ERRORS,
        404: {"model": ErrorPublic, "description": "No such panorama"},
        503: {"model": ErrorPublic,
              "description": "The database refused the delete: nothing changed"},
    },
)
def delete_panorama(
    request: Request,
    session: SessionDep,
    index: IndexDep,
    image_store: ImageStoreDep,
    descriptor_store: DescriptorStoreDep,
    cache: ViewCacheDep,
    panorama_id: PanoramaId,
) -> Response:
    """Gone from search results at once. The DB row goes first: if the database refuses,
    **503** and nothing changed (still searchable). A panorama that a worker is processing
    right now is deleted too; the worker's result is then discarded."""
    image_path = panoramas.delete_panorama(session, panorama_id, index, image_store,
                                        descriptor_store)
    cache.drop(image_path)
    refresher = getattr(request.app.state, "refresher", None)
    if refresher is not None:  # the index changed: snapshot it soon
        refresher.mark_dirty()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
