"""FastAPI dependencies: settings, DB session, the loaded model and index, API-key checks.

Everything the app holds lives on ``app.state``: the settings given to `create_app` and
what the lifespan in `app.main` loads; these typed aliases hand it to routes (until it is
loaded, a 503 that says so). Tests choose settings by passing them to
``create_app(settings)``.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import AsyncIterator, Iterator
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from app.core.config import Settings
from app.exceptions import (
    AuthenticationError,
    PermissionDeniedError,
    ServiceUnavailableError,
)
from app.index import PanoramaIndex
from app.services.admission import MemoryBudget, QueryGate
from app.services.learned_state import LearnedHolder
from app.services.metrics import Metrics
from app.services.model import VisionModel
from app.services.views import PanoramaCache, RenderSlots
from app.storage import DescriptorStore, ImageStore

logger = logging.getLogger(__name__)


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def _state(request: Request, name: str, what: str) -> Any:
    value = getattr(request.app.state, name, None)
    if value is None:
        raise ServiceUnavailableError(
            f"the {what} is not loaded yet (or failed to load; see the server log and GET /readyz)"
        )
    return value


def get_engine_dep(request: Request) -> Engine:
    return _state(request, "engine", "database engine")


EngineDep = Annotated[Engine, Depends(get_engine_dep)]


def get_session(engine: EngineDep) -> Iterator[Session]:
    """One session per request. Services commit their own writes; whatever is left
    uncommitted when the request ends (an error) is rolled back by close()."""
    session = Session(bind=engine, expire_on_commit=False)
    try:
        yield session
    finally:
        session.close()


SessionDep = Annotated[Session, Depends(get_session)]


def get_index(request: Request) -> PanoramaIndex:
    return _state(request, "index", "search index")


def get_model(request: Request) -> VisionModel:
    return _state(request, "model", "vision model")


def get_image_store(request: Request) -> ImageStore:
    return _state(request, "image_store", "image store")


def get_descriptor_store(request: Request) -> DescriptorStore:
    return _state(request, "descriptor_store", "descriptor store")


def get_view_cache(request: Request) -> PanoramaCache:
    return _state(request, "view_cache", "view cache")


def get_learned(request: Request) -> LearnedHolder:
    return _state(request, "learned", "learned whitening")


def get_searchable_index(request: Request) -> PanoramaIndex:
    """The index, first brought up to date with the DB when the DB's ready set differs from
    the one it last synced (one aggregate query when nothing changed; README, "Ready
    means searchable"): a panorama the API reports ``ready`` is in the very next query's answer,
    not only after the refresher's next pass. A plain def: it queries the DB."""
    index = get_index(request)
    refresher = getattr(request.app.state, "refresher", None)
    if refresher is not None:
        try:
            refresher.refresh_now()
        except Exception:  # the DB hiccupped: answer from the index as it is, as before
            logger.warning("index sync before a query failed; searching the index as it is",
                           exc_info=True)
    return index


def get_view_slots(request: Request) -> RenderSlots:
    return _state(request, "view_slots", "view renderer")


def get_query_gate(request: Request) -> QueryGate:
    return _state(request, "query_gate", "query gate")


def get_memory_budget(request: Request) -> MemoryBudget:
    return _state(request, "memory_budget", "memory budget")


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def query_slot(request: Request) -> AsyncIterator[None]:
    """One of the ``max_pending_queries`` places of `app.services.admission.QueryGate` for the
    whole query, else 503 + Retry-After at once. Async: a refused query takes no thread."""
    gate = _state(request, "query_gate", "query gate")
    with gate.slot():
        yield


IndexDep = Annotated[PanoramaIndex, Depends(get_index)]
SearchableIndexDep = Annotated[PanoramaIndex, Depends(get_searchable_index)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
QuerySlotDep = Depends(query_slot)
ModelDep = Annotated[VisionModel, Depends(get_model)]
ImageStoreDep = Annotated[ImageStore, Depends(get_image_store)]
DescriptorStoreDep = Annotated[DescriptorStore, Depends(get_descriptor_store)]
ViewCacheDep = Annotated[PanoramaCache, Depends(get_view_cache)]
MemoryBudgetDep = Annotated[MemoryBudget, Depends(get_memory_budget)]
QueryGateDep = Annotated[QueryGate, Depends(get_query_gate)]
ViewSlotsDep = Annotated[RenderSlots, Depends(get_view_slots)]
LearnedDep = Annotated[LearnedHolder, Depends(get_learned)]


# --- API keys --------------------------------------------------------------------------------


def _key_matches(sent: str, expected: str) -> bool:
    # Constant time: the comparison must not reveal how many leading characters were right.
    return hmac.compare_digest(sent.encode("utf-8"), expected.encode("utf-8"))


def _check_key(sent: str | None, accepted: list[str], purpose: str) -> None:
    if not sent:
        raise AuthenticationError(
            f"this endpoint needs an API key ({purpose}): send it in the X-API-Key header"
        )
    # Compare against every accepted key (no early exit that would reveal which matched).
    matches = [_key_matches(sent, key) for key in accepted]
    if not any(matches):
        raise PermissionDeniedError("the X-API-Key sent is not valid for this endpoint")


#: The OpenAPI security scheme of both keys (the Authorize button of /docs). auto_error off:
#: whether a key is needed depends on the settings, checked below.
api_key_header = APIKeyHeader(
    name="X-API-Key", scheme_name="APIKey", auto_error=False,
    description="PANOLOC_API_KEY for uploads, changes and deletes; PANOLOC_QUERY_API_KEY (or the "
    "write key) for POST /query; PANOLOC_READ_API_KEY (or either of the others) for listings, "
    "panoramas, views and /metrics. Needed only where the service sets them: without "
    "PANOLOC_READ_API_KEY, reads are public.",
)
ApiKeyHeaderDep = Annotated[str | None, Security(api_key_header)]


def require_write_key(settings: SettingsDep, x_api_key: ApiKeyHeaderDep = None) -> None:
    """Write endpoints: X-API-Key must equal ``settings.api_key`` when one is configured."""
    if settings.api_key is None:
        return
    _check_key(x_api_key, [settings.api_key.get_secret_value()], "PANOLOC_API_KEY")


def require_query_key(settings: SettingsDep, x_api_key: ApiKeyHeaderDep = None) -> None:
    """POST /query: protected only when ``settings.query_api_key`` is set; the write key is
    accepted too (whoever may write may also query)."""
    if settings.query_api_key is None:
        return
    accepted = [settings.query_api_key.get_secret_value()]
    if settings.api_key is not None:
        accepted.append(settings.api_key.get_secret_value())
    _check_key(x_api_key, accepted, "PANOLOC_QUERY_API_KEY")


def require_read_key(settings: SettingsDep, x_api_key: ApiKeyHeaderDep = None) -> None:
    """Reads (listings, a panorama, views, /metrics): protected only when
    ``settings.read_api_key`` is set; the query and write keys are accepted too (a client that
    may query is shown the views of its answers)."""
    if settings.read_api_key is None:
        return
    accepted = [key.get_secret_value()
                for key in (settings.read_api_key, settings.query_api_key, settings.api_key)
                if key is not None]
    _check_key(x_api_key, accepted, "PANOLOC_READ_API_KEY")


def require_any_key(settings: SettingsDep, x_api_key: ApiKeyHeaderDep = None) -> None:
    """Statistics about the database (GET /stats/accuracy): anonymous only when no key is set;
    else any of them (read, query or write)."""
    accepted = [key.get_secret_value()
                for key in (settings.read_api_key, settings.query_api_key, settings.api_key)
                if key is not None]
    if not accepted:
        return
    _check_key(x_api_key, accepted,
               "PANOLOC_READ_API_KEY, PANOLOC_QUERY_API_KEY or PANOLOC_API_KEY")


WriteKeyDep = Depends(require_write_key)
QueryKeyDep = Depends(require_query_key)
ReadKeyDep = Depends(require_read_key)
AnyKeyDep = Depends(require_any_key)
