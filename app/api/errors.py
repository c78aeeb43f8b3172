"""Every error response of the API is made here: the domain exceptions' HTTP status map (the
only place that knows HTTP codes) and the exception handler.

Every error body is ``{"detail": "..."}`` (request validation adds ``errors``, the fields
FastAPI found wrong). Starlette picks a handler by the class of the exception, so the
handler is registered once for each root the framework can raise — our `PanolocError`, FastAPI's
`RequestValidationError`, Starlette's `HTTPException` (404 and 405 for unknown routes,
413 from the body-size limit) and `Exception` (anything unexpected: 500) — and it is the
same function for all four.

Unexpected exceptions are answered by `UnhandledErrorMiddleware`, not by Starlette's
outermost ``ServerErrorMiddleware``: that one sends the 500 and then RE-RAISES the exception
(so that the server logs it), and uvicorn answers an exception that follows a sent response by
closing the connection, so a keep-alive client's next request on it met a connection reset.
The middleware logs the exception once and ends the request normally instead.

A 5xx body never shows an absolute server path (`redact_paths`; the log line keeps it).
"""

from __future__ import annotations

import logging
import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request as StarletteRequest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import exceptions as exc
from app.core.logs import request_id_var

logger = logging.getLogger(__name__)

#: Domain exception -> HTTP status; the first matching class wins (subclasses first).
STATUS_BY_CLASS: list[tuple[type[exc.PanolocError], int]] = [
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
    """The HTTP status of a domain error; 500 for one the table does not list."""
    for cls, status in STATUS_BY_CLASS:
        if isinstance(error, cls):
            return status
    return 500


def _validation_detail(errors: list[dict]) -> str:
    """FastAPI's validation errors as one readable line: ``lat: ...; image: field required``."""
    parts = []
    for error in errors:
        if error.get("type") == "json_invalid":
            position = next((p for p in error.get("loc", ()) if isinstance(p, int)), None)
            where = f" at character {position}" if position is not None else ""
            reason = (error.get("ctx") or {}).get("error")
            parts.append(f"the body is not valid JSON{where}" + (f" ({reason})" if reason else ""))
            continue
        loc = [str(p) for p in error.get("loc", ()) if p not in ("body", "query", "path", "header")]
        field = ".".join(loc) or "request"
        if error.get("type") == "missing":
            parts.append(f"{field}: field required" if loc else
                         "the body is missing: send a JSON object")
        else:
            parts.append(f"{field}: {error.get('msg', 'invalid value')}")
    return "; ".join(parts) or "the request is invalid"


def _json_body_expected(request: Request, errors: list[dict]) -> str | None:
    """Why a request to a JSON endpoint was refused as a whole, when it sent no JSON object
    (another Content-Type, e.g. text/plain, or a JSON value that is not an object); None when
    its fields are what is wrong."""
    if not errors or any(tuple(e.get("loc", ())) != ("body",) for e in errors):
        return None
    if not all(e.get("type") in ("model_attributes_type", "dict_type", "model_type")
               for e in errors):
        return None
    content_type = request.headers.get("content-type") or "none"
    what = f"{request.method} {request.url.path} takes a JSON object"
    if _is_json(content_type):
        return f"{what}; this body is JSON, but not an object"
    return f"{what} with Content-Type: application/json; this request's is {content_type}"


def _is_json(content_type: str) -> bool:
    media_type = content_type.split(";")[0].strip().lower()
    return media_type == "application/json" or media_type.endswith("+json")


#: An absolute POSIX path (two components at least) that is not part of a URL.
_ABSOLUTE_PATH = re.compile(r"(?<![\w:/.~-])/(?:[^\s/:()'\"`,;]+/)+([^\s/:()'\"`,;]*)")


def redact_paths(text: str) -> str:
    """``text`` with each absolute server path shortened to ``…/<its last part>``: answers
    and ``/readyz`` tell a client what failed, not where the server keeps its files (the log
    keeps the whole path)."""
    return _ABSOLUTE_PATH.sub(lambda m: f"…/{m.group(1)}", text)


async def handle_error(request: Request, error: Exception) -> JSONResponse:
    """The one exception handler (see the module docstring)."""
    where = f"{request.method} {request.url.path}"
    if (isinstance(error, StarletteHTTPException) and error.status_code == 400
            and isinstance(error.__cause__, exc.PanolocError)):
        # FastAPI answers any error met while reading a form with a 400 "There was an error
        # parsing the body", the error as its cause: ours (the upload spool's disk is full,
        # `app.api.spool`) is answered as itself.
        error = error.__cause__
    if isinstance(error, exc.PanolocError):
        status = http_status_for(error)
        headers = None
        if isinstance(error, exc.OverloadedError):  # expected under load: the client retries
            logger.info("503 on %s: %s", where, error.message)
            headers = {"Retry-After": str(error.retry_after_s)}
        elif status == 503:  # expected while starting or when the disk is full: not a bug
            logger.warning("503 on %s: %s", where, error.message)
        elif status >= 500:
            logger.error("%s on %s: %s", type(error).__name__, where, error.message)
        detail = redact_paths(error.message) if status >= 500 else error.message
        return JSONResponse({"detail": detail}, status_code=status, headers=headers)
    if isinstance(error, RequestValidationError):
        expected = _json_body_expected(request, error.errors())
        if expected is not None:
            # Not JSON at all: 415 (Unsupported Media Type); a JSON value not an object: 422.
            status = 422 if _is_json(request.headers.get("content-type", "")) else 415
            return JSONResponse({"detail": expected}, status_code=status)
        errors = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type")}
            for e in error.errors()
        ]
        return JSONResponse({"detail": _validation_detail(error.errors()), "errors": errors},
                            status_code=422)
    if isinstance(error, StarletteHTTPException):
        detail = error.detail if isinstance(error.detail, str) else str(error.detail)
        if error.status_code == 404 and detail == "Not Found":
            detail = f"no such endpoint: {where} (see /docs)"
        elif error.status_code == 405:
            detail = f"method {request.method} is not allowed on {request.url.path} (see /docs)"
        return JSONResponse({"detail": detail}, status_code=error.status_code,
                            headers=getattr(error, "headers", None))
    logger.error("unhandled error on %s", where, exc_info=error)
    # Starlette sends this 500 from outside every middleware of the app: the request id (and
    # nosniff) are added here, so that the answer can be matched with the logged traceback.
    headers = {"X-Content-Type-Options": "nosniff"}
    request_id = request_id_var.get()
    if request_id:
        headers["X-Request-ID"] = request_id
    return JSONResponse({"detail": "internal error"}, status_code=500, headers=headers)


class UnhandledErrorMiddleware:
    """Answers an exception that no handler took with `handle_error`'s 500 and ends the
    request normally, keeping the connection usable (see the module docstring). An exception
    after the response has started cannot be answered any more: it propagates, and the server
    closes the connection, as it must."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_wrapper(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception as error:  # noqa: BLE001 - the last line of defence, logged below
            if started:
                raise
            response = await handle_error(StarletteRequest(scope), error)
            await response(scope, receive, send)


def install_exception_handlers(app: FastAPI) -> None:
    """The one handler for every root class, and `UnhandledErrorMiddleware`; call it before
    any other middleware is added, so that it is the innermost one and the others (metrics,
    ...) see its 500 like any response."""
    for cls in (exc.PanolocError, RequestValidationError, StarletteHTTPException, Exception):
        app.add_exception_handler(cls, handle_error)
    app.add_middleware(UnhandledErrorMiddleware)
