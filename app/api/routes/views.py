"""``/panoramas/{id}/view``: a perspective JPEG rendered from a panorama, revalidated by its
ETag. Thin: validate, call the views service, return the image."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Response, status

from app.api.deps import (
    MemoryBudgetDep,
    ReadKeyDep,
    SessionDep,
    SettingsDep,
    ViewCacheDep,
    ViewSlotsDep,
)
from app.api.forms import PLAIN_DECIMAL, PLAIN_INTEGER
from app.api.routes.panoramas import READ_ERRORS, PanoramaId
from app.schemas import ErrorPublic, ValidationErrorPublic
from app.services import views

router = APIRouter(prefix="/panoramas", tags=["panoramas"], responses={
    422: {"model": ValidationErrorPublic, "description": "A parameter is missing or invalid"}})

#: Views: a client (or proxy) must revalidate with the ETag before reusing one; "private":
#: not kept by shared caches, since reads may need a key.
VIEW_CACHE_CONTROL = "private, no-cache"


@router.get(
    "/{panorama_id}/view",
    response_class=Response,
    summary="A perspective JPEG view rendered from the panorama",
    dependencies=[ReadKeyDep],
    responses={
        200: {"content": {"image/jpeg": {}},
              "description": "JPEG, 4:3, with an ETag (`Cache-Control: private, no-cache`)"},
        304: {"description": "If-None-Match names the current ETag: not rendered again"},
        **READ_ERRORS,
        404: {"model": ErrorPublic, "description": "No such panorama"},
        422: {"model": ValidationErrorPublic,
              "description": "Bad parameter, or wider than PANOLOC_MAX_VIEW_WIDTH_PX"},
        503: {"model": ErrorPublic,
              "description": "The memory budget is taken by requests in flight "
                             "(PANOLOC_MEMORY_BUDGET_MB), or too many views waited to be "
                             "rendered: retry after Retry-After seconds",
              "headers": {"Retry-After": {"description": "Seconds to wait",
                                          "schema": {"type": "integer"}}}},
    },
)
def get_view(
    settings: SettingsDep,
    session: SessionDep,
    cache: ViewCacheDep,
    budget: MemoryBudgetDep,
    slots: ViewSlotsDep,
    panorama_id: PanoramaId,
    heading_deg: Annotated[
        float, Query(allow_inf_nan=False, description="Compass heading to look at"),
        PLAIN_DECIMAL,
    ] = 0.0,
    fov_deg: Annotated[
        float, Query(ge=10, le=170, description="Horizontal FOV"), PLAIN_DECIMAL
    ] = 90.0,
    pitch_deg: Annotated[
        float, Query(ge=-90, le=90, description="Up is positive"), PLAIN_DECIMAL
    ] = 0.0,
    width: Annotated[
        int,
        Query(ge=16, description="Width in pixels (4:3), at most PANOLOC_MAX_VIEW_WIDTH_PX "
                                 "(default 2048)"),
        PLAIN_INTEGER,
    ] = 640,
    if_none_match: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> Response:
    """Rendered from the panorama downscaled to what the view needs; the same URL shows a
    new image after a PATCH of `heading_deg`, so the answer is revalidated (ETag, `private,
    no-cache`) rather than cached for a fixed time."""
    view = views.render_view(
        session, cache, panorama_id, heading_deg=heading_deg, fov_deg=fov_deg,
        pitch_deg=pitch_deg, width_px=width, max_width_px=settings.max_view_width_px,
        budget=budget, slots=slots, if_none_match=if_none_match,
    )
    headers = {"Cache-Control": VIEW_CACHE_CONTROL, "ETag": view.etag}
    if view.jpeg is None:
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return Response(view.jpeg, media_type="image/jpeg", headers=headers)
