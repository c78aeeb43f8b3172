"""The app's ASGI middleware: request ids, security headers, CORS (only when configured),
request metrics, the request body-size limit, the upload spool directory
(`app.api.spool`) and HEAD answered as GET without the body.

All pure ASGI (no ``BaseHTTPMiddleware``: it would buffer streamed bodies and responses).
"""

from __future__ import annotations

import re
import time
import uuid
from collections.abc import Callable
from urllib.parse import urlsplit

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.cors import CORSMiddleware
from starlette.routing import Mount
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.spool import SpoolDirMiddleware
from app.core.config import Settings
from app.core.logs import request_id_var
from app.services.metrics import Metrics

#: Bytes a multipart body may carry beyond the file itself (boundaries, the other fields).
MULTIPART_OVERHEAD_BYTES = 64 * 1024


def install_middleware(app: FastAPI, settings: Settings, metrics: Metrics) -> None:
    """Outermost last: request id, then security headers, CORS, metrics, the size limit,
    the upload spool directory, HEAD answered as GET."""
    app.add_middleware(HeadAsGetMiddleware)
    app.add_middleware(SpoolDirMiddleware, spool_dir=settings.spool_dir)
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD_BYTES,
        max_upload_bytes=settings.max_upload_bytes,
    )
    # Outside the size limit: its 413s are counted too.
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    if settings.cors_allow_origins:
        # Only then: without an allow-list no CORS header is ever sent, so a page of another
        # origin cannot read any answer (it can still *send* a simple form POST: see README).
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_allow_origins,
            allow_methods=["GET", "HEAD", "POST", "PATCH", "DELETE"],
            allow_headers=["X-API-Key", "X-Request-ID", "Content-Type"],
            expose_headers=["X-Request-ID", "Location", "Retry-After", "X-Panoloc-Existing"],
            max_age=600,
        )
    # The tile URL is read per request from the app's settings (cheap: the policy is cached).
    app.add_middleware(SecurityHeadersMiddleware,
                       tile_url=lambda: app.state.settings.map_tile_url)
    app.add_middleware(RequestIdMiddleware)


# --- HEAD --------------------------------------------------------------------------------


class HeadAsGetMiddleware:
    """A HEAD request is answered as its GET, without the body (RFC 9110 §9.3.2: the same
    status and headers, Content-Length included). FastAPI routes a HEAD only to routes that
    declare it, so ``HEAD /panoramas`` used to answer 404. Innermost: the metrics and the
    log still see HEAD."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            await self.app(scope, receive, send)
            return

        async def send_without_body(message: Message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return  # the rest of a streamed body: nothing of it is sent
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        as_get = {**scope, "method": "GET"}
        try:
            await self.app(as_get, receive, send_without_body)
        finally:
            # What routing put in the scope (the route: the metrics' label), the method kept.
            scope.update({k: v for k, v in as_get.items() if k != "method"})


# --- request id --------------------------------------------------------------------------

REQUEST_ID_HEADER = "X-Request-ID"
#: An incoming id is kept when it looks like an id (a load balancer's, a client's trace id);
#: anything else (too long, spaces, control characters: log injection) is replaced.
_SANE_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:@/+=-]{1,128}$")


class RequestIdMiddleware:
    """Gives each request an id, the incoming ``X-Request-ID`` when sane, else a new one;
    sends it back in ``X-Request-ID`` and sets `request_id_var`, which every log line of
    the request carries (`app.core.logs`)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = None
        for name, value in scope.get("headers", ()):
            if name == b"x-request-id":
                candidate = value.decode("latin-1")
                if _SANE_REQUEST_ID.match(candidate):
                    request_id = candidate
        request_id = request_id or uuid.uuid4().hex

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = request_id
            await send(message)

        token = request_id_var.set(request_id)
        await self.app(scope, receive, send_with_id)
        # Not reset when the app raised: Starlette's 500 handler runs after this, in the same
        # task, and its log line and answer carry the id (each request has a task of its own).
        request_id_var.reset(token)


# --- security headers --------------------------------------------------------------------

#: The API docs pages (fastapi-offline): Swagger UI starts from an inline <script>, ReDoc
#: injects <style> elements and runs a blob: worker, so their policy allows those.
DOCS_PATHS = ("/docs", "/docs/oauth2-redirect", "/redoc")


def tile_image_source(tile_url: str | None) -> str | None:
    """The CSP source that lets the page load the map tiles of ``tile_url`` (a Leaflet
    template): its origin, with a ``{s}`` style subdomain placeholder as ``*.``; just the
    scheme when a placeholder sits elsewhere in the host. None without a tile URL."""
    if not tile_url:
        return None
    parts = urlsplit(tile_url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return None
    host = re.sub(r"\{[^}]*\}", "*", parts.netloc)
    if "*" in host and not re.fullmatch(r"\*\.[^*]+", host):
        return f"{parts.scheme}:"
    return f"{parts.scheme}://{host}"


def content_security_policies(tile_url: str | None) -> tuple[str, str]:
    """(the page's and the API's policy, the docs pages' policy)."""
    images = " ".join(filter(None, ("'self' data: blob:", tile_image_source(tile_url))))
    common = "frame-ancestors 'none'; base-uri 'self'; form-action 'self'; object-src 'none'"
    page = (f"default-src 'self'; script-src 'self'; style-src 'self'; img-src {images}; "
            f"connect-src 'self'; {common}")
    docs = ("default-src 'self'; script-src 'self' 'unsafe-inline'; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
            f"worker-src 'self' blob:; connect-src 'self'; {common}")
    return page, docs


class SecurityHeadersMiddleware:
    """``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY``, a Referrer-Policy and
    a Content-Security-Policy on every response (scripts, styles and connections from this
    origin only; images also from the map's tile server when one is set)."""

    def __init__(self, app: ASGIApp, tile_url: Callable[[], str | None] = lambda: None):
        self.app = app
        self.tile_url = tile_url
        self._policies: tuple[str | None, tuple[str, str]] | None = None

    def _policy(self, path: str) -> str:
        tile_url = self.tile_url()
        if self._policies is None or self._policies[0] != tile_url:
            self._policies = (tile_url, content_security_policies(tile_url))
        page, docs = self._policies[1]
        return docs if path in DOCS_PATHS else page

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        policy = self._policy(scope.get("path", ""))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("X-Content-Type-Options", "nosniff")
                headers.setdefault("X-Frame-Options", "DENY")
                # The browsers' default, said explicitly: tile servers (OpenStreetMap's among
                # them) ask for the page's origin in the Referer.
                headers.setdefault("Referrer-Policy", "strict-origin-when-cross-origin")
                headers.setdefault("Content-Security-Policy", policy)
                if headers.get("content-type", "").startswith("text/html"):
                    # Revalidated on every load: the policy follows the settings (the tile
                    # server), and a page cached by heuristics would keep an old one.
                    headers.setdefault("Cache-Control", "no-cache")
            await send(message)

        await self.app(scope, receive, send_with_headers)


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
    """The label of a request: its route template; a mounted app (the page's static files,
    the docs' assets) is one label, ``<mount>/{path}``, whatever file was asked for; raw
    paths are unbounded."""
    route = scope.get("route")
    if isinstance(route, Mount):
        return f"{route.path}/{{path}}"
    if route is None and scope.get("endpoint") is not None:
        # A mounted app (FastAPI's router sets no "route" for it): its prefix is the part of
        # root_path the mount added.
        prefix = scope.get("root_path", "")[len(scope.get("app_root_path", "")):]
        return f"{prefix}/{{path}}"
    path = getattr(route, "path", None)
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
