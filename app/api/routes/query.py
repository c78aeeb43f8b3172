"""``POST /query``: locate a perspective photo. Thin: validate, call the search service."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, UploadFile
from starlette.concurrency import run_in_threadpool

from app.api.deps import IndexDep, ModelDep, QueryKeyDep, SessionDep, SettingsDep, ViewCacheDep
from app.api.forms import PLAIN_DECIMAL, PLAIN_INTEGER, SingleFieldsDep
from app.exceptions import InvalidInputError
from app.schemas import ErrorPublic, QueryResponsePublic
from app.services import ingest, search

router = APIRouter(tags=["query"])


@router.post(
    "/query",
    response_model=QueryResponsePublic,
    dependencies=[QueryKeyDep, SingleFieldsDep],
    summary="Locate a photo: the best matching positions and headings",
    responses={
        401: {"model": ErrorPublic, "description": "X-API-Key missing (query key set)"},
        403: {"model": ErrorPublic, "description": "X-API-Key wrong"},
        413: {"model": ErrorPublic, "description": "Too many bytes or pixels"},
        415: {"model": ErrorPublic, "description": "Not a JPEG/PNG/WebP image"},
        422: {"model": ErrorPublic,
              "description": "Bad field, a field sent twice, only part of the GPS prior, or a "
                             "photo too elongated or too large at the panoramas' scale "
                             "(PANOLOC_MAX_QUERY_ASPECT, PANOLOC_MAX_QUERY_RESIZED_PIXELS)"},
    },
)
async def query(
    settings: SettingsDep,
    session: SessionDep,
    model: ModelDep,
    index: IndexDep,
    cache: ViewCacheDep,
    image: Annotated[UploadFile, File(description="Perspective photo (JPEG/PNG/WebP)")],
    top_n: Annotated[
        int, Form(ge=1, le=100, description="Number of positions returned"), PLAIN_INTEGER
    ] = 5,
    fov_deg: Annotated[
        float | None,
        Form(ge=10, le=170, description="Horizontal FOV of the photo; default: EXIF, else 90"),
        PLAIN_DECIMAL,
    ] = None,
    lat: Annotated[
        float | None, Form(ge=-90, le=90, description="GPS prior latitude"), PLAIN_DECIMAL
    ] = None,
    lon: Annotated[
        float | None, Form(ge=-180, le=180, description="GPS prior longitude"), PLAIN_DECIMAL
    ] = None,
    radius_m: Annotated[
        float | None, Form(gt=0, le=20_000_000, description="GPS prior radius in metres"),
        PLAIN_DECIMAL,
    ] = None,
) -> QueryResponsePublic:
    """Matches the photo against every sliding window of every ready panorama. Results are
    distinct positions (panoramas closer than `PANOLOC_POSITION_MERGE_M` are one position,
    scored by its best panorama), best first; an empty database gives `results: []`."""
    prior_given = [v is not None for v in (lat, lon, radius_m)]
    if any(prior_given) and not all(prior_given):
        raise InvalidInputError(
            "the GPS prior needs all three of lat, lon and radius_m (or none of them)",
            field="radius_m",
        )
    prior = search.GpsPrior(lat, lon, radius_m) if all(prior_given) else None
    # In memory, never on disk: a full or read-only data directory must not fail queries.
    photo = await ingest.read_in_memory(image.read, settings)
    return await run_in_threadpool(
        search.locate, session, settings, model, index, cache, photo,
        top_n=top_n, fov_deg=fov_deg, prior=prior,
    )
