"""``/healthz`` (process alive), ``/readyz`` (DB, model, index, storage) and ``/metrics``
(behind the read key when ``PANOLOC_READ_API_KEY`` is set; the probes never need a key).

The probes are ``async`` and never block: they run on the event loop, not in the thread pool
that the queries fill under load, so they answer in milliseconds whatever the query load.
``/readyz`` reads the answers of `app.services.readiness.ReadinessMonitor` (its own thread does
the DB round trip) and the app's state. Both answer HEAD too (load balancers use it): every GET
route does (`app.api.middleware.HeadAsGetMiddleware`); their HEAD routes document it.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

from app.api.deps import ReadKeyDep
from app.api.errors import redact_paths
from app.schemas import ErrorPublic, HealthPublic, ReadinessPublic
from app.services.metrics import CONTENT_TYPE_LATEST

router = APIRouter(tags=["health"])

_READY_RESPONSES = {503: {"model": ReadinessPublic, "description": "Some part is not ready"}}


@router.head("/healthz", summary="The process is alive (no body)", name="healthz_head")
@router.get("/healthz", response_model=HealthPublic, summary="The process is alive")
async def healthz() -> HealthPublic:
    return HealthPublic()


@router.head("/readyz", summary="Ready? (the status code only)", name="readyz_head",
             responses=_READY_RESPONSES)
@router.get(
    "/readyz",
    response_model=ReadinessPublic,
    summary="Database reachable, model and index loaded, data directory writable",
    responses=_READY_RESPONSES,
)
async def readyz(request: Request) -> JSONResponse:
    state = request.app.state
    checks: dict[str, str] = {}
    monitor = getattr(state, "readiness", None)
    if getattr(state, "engine", None) is None or monitor is None:
        checks["database"] = "no engine (the app has not started)"
    else:
        # The reasons without the server's paths (the log has them: ReadinessMonitor).
        checks.update({name: redact_paths(answer) for name, answer in monitor.results().items()})
    checks["model"] = "ok" if getattr(state, "model", None) is not None else "not loaded"
    checks["index"] = "ok" if getattr(state, "index", None) is not None else "not loaded"
    ready = all(v == "ok" for v in checks.values())
    learned = getattr(state, "learned", None)
    body = ReadinessPublic(status="ready" if ready else "not ready", checks=checks,
                           learned_whitening=None if learned is None else learned.status())
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get(
    "/metrics",
    response_class=Response,
    summary="Prometheus metrics (text exposition format)",
    dependencies=[ReadKeyDep],
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}},
               401: {"model": ErrorPublic, "description": "X-API-Key missing "
                     "(PANOLOC_READ_API_KEY is set; unset: /metrics is public)"},
               403: {"model": ErrorPublic, "description": "X-API-Key wrong"}},
)
def metrics(request: Request) -> Response:
    # A plain def (the thread pool): the scrape-time gauges count rows in the DB.
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
