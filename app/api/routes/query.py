"""``POST /query``: locate a perspective photo. Thin: validate, call the search service."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, Request, Response, UploadFile
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from app.api.deps import (
    LearnedDep,
    MetricsDep,
    ModelDep,
    QueryGateDep,
    QueryKeyDep,
    QuerySlotDep,
    SearchableIndexDep,
    SessionDep,
    SettingsDep,
    ViewCacheDep,
)
from app.api.forms import PLAIN_DECIMAL, PLAIN_INTEGER, SingleFieldsDep
from app.exceptions import InvalidInputError
from app.schemas import ErrorPublic, QueryResponsePublic, ValidationErrorPublic
from app.services import search, uploads
from app.services.positions import GpsPrior


class QueryRoute(APIRoute):
    """When the query gate is full, a query is refused before its upload is parsed: the body
    is drained (read and dropped, so that the keep-alive connection stays usable) and the 503
    goes out at once. Under overload, parsing the multipart bodies of refused queries took the
    CPU that the admitted ones needed. The place itself is taken by `QuerySlotDep`."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def refuse_early_when_full(request: Request) -> Response:
            gate = getattr(request.app.state, "query_gate", None)
            if gate is not None and gate.full:
                async for _chunk in request.stream():
                    pass
                raise gate.refusal()
            return await handler(request)

        return refuse_early_when_full


router = APIRouter(tags=["query"], route_class=QueryRoute)


@router.post(
    "/query",
    response_model=QueryResponsePublic,
    # The slot first: a query refused for load takes no thread and no DB session.
    dependencies=[QuerySlotDep, QueryKeyDep, SingleFieldsDep],
    summary="Locate a photo: the best matching positions and headings",
    responses={
        401: {"model": ErrorPublic, "description": "X-API-Key missing (query key set)"},
        403: {"model": ErrorPublic, "description": "X-API-Key wrong"},
        413: {"model": ErrorPublic,
              "description": "Too many bytes or pixels, or a decode larger than "
                             "PANOLOC_MAX_QUERY_DECODE_MB (a large WebP)"},
        415: {"model": ErrorPublic, "description": "Not a JPEG/PNG/WebP image"},
        422: {"model": ValidationErrorPublic,
              "description": "Bad field, a field sent twice, only part of the GPS prior, or a "
                             "photo too elongated or too large at the panoramas' scale "
                             "(PANOLOC_MAX_QUERY_ASPECT, PANOLOC_MAX_QUERY_RESIZED_PIXELS)"},
        503: {"model": ErrorPublic,
              "description": "Too many queries waiting (PANOLOC_MAX_PENDING_QUERIES), or the "
                             "memory budget taken by requests in flight "
                             "(PANOLOC_MEMORY_BUDGET_MB): retry after the Retry-After "
                             "header's seconds; or not started yet",
              "headers": {"Retry-After": {"description": "Seconds to wait",
                                          "schema": {"type": "integer"}}}},
    },
)
async def query(
    settings: SettingsDep,
    session: SessionDep,
    model: ModelDep,
    index: SearchableIndexDep,
    cache: ViewCacheDep,
    metrics: MetricsDep,
    gate: QueryGateDep,
    learned: LearnedDep,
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
    scored by its best panorama), best first; an empty database gives `results: []`. Every
    panorama reported `ready` is searched (the index catches up with the DB first)."""
    prior_given = [v is not None for v in (lat, lon, radius_m)]
    if any(prior_given) and not all(prior_given):
        raise InvalidInputError(
            "the GPS prior needs all three of lat, lon and radius_m (or none of them)",
            field="radius_m",
        )
    prior = GpsPrior(lat, lon, radius_m) if all(prior_given) else None
    # In memory, never on disk: a full or read-only data directory must not fail queries.
    photo = await uploads.read_in_memory(image.read, settings)
    answer = await run_in_threadpool(
        search.locate, session, settings, model, index, cache, photo,
        top_n=top_n, fov_deg=fov_deg, prior=prior, gate=gate,
        learned_whitening=learned.current(), calibration=learned.calibration(),
    )
    metrics.observe_query_stages(answer.timings_ms.model_dump())
    return answer
