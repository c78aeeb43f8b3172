"""``/page-config``: what the web page at ``/`` needs to know of the settings (the page is
static files; it asks this once when it starts)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.api.deps import SettingsDep

router = APIRouter(tags=["page"])


class PageConfigPublic(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{"map_tile_url": None}]}}

    map_tile_url: str | None = Field(
        description="Tile URL template ({z}/{x}/{y}) of the map's base layer; null: no base "
        "layer (PANOLOC_MAP_TILE_URL)."
    )


@router.get(
    "/page-config",
    response_model=PageConfigPublic,
    summary="Settings the web page uses",
    operation_id="get_page_config",
)
def page_config(settings: SettingsDep) -> PageConfigPublic:
    return PageConfigPublic(map_tile_url=settings.map_tile_url)
