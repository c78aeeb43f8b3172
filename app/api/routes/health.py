"""``/healthz`` (process alive), ``/readyz`` (DB, model, index, storage) and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from app.core.db import ping
from app.schemas import HealthPublic, ReadinessPublic
from app.services.metrics import CONTENT_TYPE_LATEST
from app.services.storage_check import storage_status

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthPublic, summary="The process is alive")
def healthz() -> HealthPublic:
    return HealthPublic()


@router.get(
    "/readyz",
    response_model=ReadinessPublic,
    summary="Database reachable, model and index loaded, data directory writable",
    responses={503: {"model": ReadinessPublic, "description": "Some part is not ready"}},
)
async def readyz(request: Request) -> JSONResponse:
    state = request.app.state
    checks: dict[str, str] = {}
    engine = getattr(state, "engine", None)
    if engine is None:
        checks["database"] = "no engine (the app has not started)"
    else:
        ok = await run_in_threadpool(ping, engine)
        checks["database"] = "ok" if ok else "not reachable (see the server log)"
    checks["model"] = "ok" if getattr(state, "model", None) is not None else "not loaded"
    checks["index"] = "ok" if getattr(state, "index", None) is not None else "not loaded"
    # Uploads and extraction need it (queries do not, but a probe is about the instance).
    checks["storage"] = await run_in_threadpool(storage_status, state.settings.uploads_tmp_dir)
    ready = all(v == "ok" for v in checks.values())
    body = ReadinessPublic(status="ready" if ready else "not ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get(
    "/metrics",
    response_class=Response,
    summary="Prometheus metrics (text exposition format)",
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
