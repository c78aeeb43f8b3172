"""The app's ASGI middleware: request metrics and the request body-size limit.

Both are pure ASGI (no ``BaseHTTPMiddleware``: it would buffer streamed bodies and responses).
"""

from __future__ import annotations

import time

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.config import Settings
from app.services.metrics import Metrics

#: Bytes a multipart body may carry beyond the file itself (boundaries, the other fields).
MULTIPART_OVERHEAD_BYTES = 64 * 1024


def install_middleware(app: FastAPI, settings: Settings, metrics: Metrics) -> None:
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD_BYTES,
        max_upload_bytes=settings.max_upload_bytes,
    )
    # Added last, so outermost: the 413s of the size limit are counted too.
    app.add_middleware(MetricsMiddleware, metrics=metrics)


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


def _route_template(scope: Scope) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    # Unmatched paths (404s, static files) share one label: raw paths are unbounded.
    return path if isinstance(path, str) else "<unmatched>"


class MetricsMiddleware:
    """Counts and times every HTTP request, labelled by its route *template*
    (``/panoramas/{panorama_id}``, never the raw path: bounded label cardinality)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status_holder = {"status": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_holder["status"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.observe(
                scope.get("method", "GET"),
                _route_template(scope),
                status_holder["status"],
                time.perf_counter() - started,
            )
