"""The app factory: routers, the ONE exception handler, and the lifespan that loads the
model and the index.

Lifespan, in order: migrate the DB, load the vision model, load (or rebuild) the FAISS index
from the stored descriptors, then start a background thread that every
``settings.index_refresh_s`` brings the index up to date with the DB (new ``ready``
panoramas become searchable; panoramas deleted by another process disappear) and writes a
snapshot shortly after the index changed. On shutdown the thread stops and a final
snapshot is written. ``with_worker=True`` also runs an ingestion worker in a thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import exceptions as exc
from app.core.config import Settings, get_settings
from app.services.metrics import Metrics, MetricsMiddleware

logger = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"

#: Bytes a multipart body may carry beyond the file itself (boundaries, the other fields).
MULTIPART_OVERHEAD_BYTES = 64 * 1024

_STATUS_BY_CLASS: list[tuple[type[exc.PanolocError], int]] = [
    (exc.BadRequestError, 400),
    (exc.AuthenticationError, 401),
    (exc.PermissionDeniedError, 403),
    (exc.NotFoundError, 404),
    (exc.ConflictError, 409),
    (exc.PayloadTooLargeError, 413),
    (exc.UnsupportedMediaError, 415),
    (exc.InvalidInputError, 422),
    (exc.ServiceUnavailableError, 503),
    (exc.ConfigurationError, 503),
    (exc.StorageError, 503),
]


def http_status_for(error: exc.PanolocError) -> int:
    """The HTTP status of a domain error (the only place that knows HTTP codes)."""
    for cls, status in _STATUS_BY_CLASS:
        if isinstance(error, cls):
            return status
    return 500


# --- exception handlers ----------------------------------------------------------------------


def _format_validation_errors(errors: list[dict]) -> str:
    parts = []
    for error in errors:
        loc = [str(p) for p in error.get("loc", ()) if p not in ("body", "query", "path", "header")]
        field = ".".join(loc) or "request"
        msg = error.get("msg", "invalid value")
        if error.get("type") == "missing":
            parts.append(f"{field}: field required")
        else:
            parts.append(f"{field}: {msg}")
    return "; ".join(parts) or "the request is invalid"


def _install_exception_handlers(app: FastAPI) -> None:
    @app.exception_handler(exc.PanolocError)
    async def _domain_error(request: Request, error: exc.PanolocError) -> JSONResponse:
        status = http_status_for(error)
        if status >= 500 and status != 503:
            logger.error("%s on %s %s: %s", type(error).__name__, request.method,
                         request.url.path, error.message)
        elif status == 503:
            logger.warning("503 on %s %s: %s", request.method, request.url.path, error.message)
        return JSONResponse({"detail": error.message}, status_code=status)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type")}
            for e in error.errors()
        ]
        return JSONResponse(
            {"detail": _format_validation_errors(error.errors()), "errors": errors},
            status_code=422,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
        detail = error.detail if isinstance(error.detail, str) else str(error.detail)
        if error.status_code == 404 and detail == "Not Found":
            detail = f"no such endpoint: {request.method} {request.url.path} (see /docs)"
        elif error.status_code == 405:
            detail = f"method {request.method} is not allowed on {request.url.path} (see /docs)"
        return JSONResponse({"detail": detail}, status_code=error.status_code,
                            headers=getattr(error, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": "internal error"}, status_code=500)


# --- body size limit -------------------------------------------------------------------------


class BodySizeLimitMiddleware:
    """413 for request bodies over the upload limit: at once when Content-Length says so,
    else (chunked bodies) as soon as the streamed bytes pass it. Nothing is buffered here."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, max_upload_bytes: int):
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_upload_bytes = max_upload_bytes

    def _detail(self, size: int | None) -> str:
        what = f"the request body is {size} bytes" if size else "the request body is too large"
        return (f"{what}; uploads are limited to {self.max_upload_bytes} bytes "
                "(setting PANOLOC_MAX_UPLOAD_BYTES)")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit():
                declared = int(value)
        if declared is not None and declared > self.max_body_bytes:
            response = JSONResponse({"detail": self._detail(declared)}, status_code=413,
                                    headers={"Connection": "close"})
            await response(scope, receive, send)
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    # FastAPI re-raises HTTPExceptions met while reading the body.
                    raise StarletteHTTPException(413, self._detail(None))
            return message

        await self.app(scope, limited_receive, send)


# --- the app ---------------------------------------------------------------------------------


def _status_counts(engine):
    from sqlalchemy import func, select
    from sqlalchemy.orm import Session

    from app.models import Panorama

    def counts() -> dict[str, int]:
        with Session(engine) as session:
            rows = session.execute(
                select(Panorama.status, func.count()).group_by(Panorama.status)
            ).all()
        return {str(status): int(n) for status, n in rows}

    return counts


def _index_size(state):
    def size() -> tuple[int, int]:
        index = getattr(state, "index", None)
        if index is None:
            return 0, 0
        return len(index), int(index.n_panoramas)

    return size


def _startup(app: FastAPI, settings: Settings, with_worker: bool) -> None:
    from app.core.db import make_engine, run_migrations
    from app.index import PanoramaIndex
    from app.index.refresher import IndexRefresher
    from app.services.model import VisionModel
    from app.services.views import PanoramaCache
    from app.storage import DescriptorStore, ImageStore

    state = app.state
    if settings.api_key is None:
        logger.warning("PANOLOC_API_KEY is not set: anyone who can reach this service can "
                       "upload and delete panoramas")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.uploads_tmp_dir.mkdir(parents=True, exist_ok=True)
    state.engine = make_engine(settings)
    run_migrations(settings, state.engine)
    state.image_store = ImageStore(settings)
    state.descriptor_store = DescriptorStore(settings)
    state.view_cache = PanoramaCache(state.image_store, max_items=8)
    started = time.perf_counter()
    state.model = VisionModel.from_settings(settings)
    logger.info("model %s loaded in %.2f s", state.model.name, time.perf_counter() - started)
    started = time.perf_counter()
    state.index = PanoramaIndex(settings, state.model.fingerprint_hash)
    how = state.index.load_or_rebuild(state.engine)
    logger.info("index %s: %d panoramas, %d windows (%.2f s)", how, state.index.n_panoramas,
                len(state.index), time.perf_counter() - started)
    state.metrics.bind_state(_status_counts(state.engine), _index_size(state))
    state.refresher = IndexRefresher(state.index, state.engine, settings.index_refresh_s)
    state.refresher.start()
    state.worker = None
    state.worker_stop = None
    if with_worker:
        from workers.ingest import Worker

        state.worker_stop = threading.Event()
        state.worker = Worker(settings, engine=state.engine, model=state.model)
        state.worker_thread = threading.Thread(
            target=state.worker.run_forever, args=(state.worker_stop,),
            name="panoloc-worker", daemon=True)
        state.worker_thread.start()
        logger.info("in-process ingestion worker started")


def _shutdown(app: FastAPI) -> None:
    state = app.state
    if getattr(state, "worker_stop", None) is not None:
        state.worker_stop.set()
        state.worker_thread.join(timeout=60)
    refresher = getattr(state, "refresher", None)
    if refresher is not None:
        refresher.stop()
    engine = getattr(state, "engine", None)
    if engine is not None:
        engine.dispose()
    for name in ("model", "index", "engine"):
        setattr(state, name, None)


def create_app(settings: Settings | None = None, *, with_worker: bool = False) -> FastAPI:
    """A new app; ``settings`` default to the environment (``get_settings()``)."""
    settings = settings or get_settings()
    logging.getLogger("app").setLevel(settings.log_level.upper())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        _startup(app, settings, with_worker)
        try:
            yield
        finally:
            _shutdown(app)

    app = FastAPIOffline(
        title="panoloc",
        version="0.1.0",
        description=(
            "Geolocate a perspective photo against a database of GPS-tagged 360° "
            "equirectangular panoramas: sliding windows on each panorama's CNN feature map "
            "give the position and the compass heading (Orhan & Baştanlar, ICCV-W 2021). "
            "Errors are `{\"detail\": \"...\"}`. Write endpoints need `X-API-Key` when "
            "PANOLOC_API_KEY is set."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    for name in ("engine", "model", "index", "image_store", "descriptor_store", "view_cache"):
        setattr(app.state, name, None)

    from app.api.deps import get_settings_dep
    from app.api.routes import api_router

    app.dependency_overrides.setdefault(get_settings_dep, lambda: settings)
    _install_exception_handlers(app)
    app.include_router(api_router)
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD_BYTES,
        max_upload_bytes=settings.max_upload_bytes,
    )
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        # Mounted last: the API routes above take precedence over the page's files.
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app


def refresh_index(app: FastAPI) -> bool:
    """Bring the app's index up to date with the DB now (instead of waiting for the thread)."""
    return app.state.refresher.refresh_now()
