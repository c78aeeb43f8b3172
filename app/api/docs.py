"""``/redoc`` without a CDN: fastapi-offline's ReDoc page, with its script served from here
with the one URL it would still fetch from the internet removed.

ReDoc's sidebar footer draws Redocly's logo from ``https://cdn.redoc.ly/redoc/logo-mini.svg``;
the Content-Security-Policy (`app.api.middleware`) refuses it, so every visit logged a CSP
violation in the browser, and an offline service must not reach out anyway. The script is
fastapi-offline's own, read once, with that URL replaced by an empty inline SVG (the footer's
link stays); ``/docs`` (Swagger UI) needs no change.
"""

from __future__ import annotations

import functools
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html
from fastapi.responses import HTMLResponse, Response

#: Where the patched script is served (outside fastapi-offline's ``/static-offline-docs``
#: mount, which would answer first).
REDOC_JS_PATH = "/docs-assets/redoc.standalone.js"
REDOC_CDN_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
EMPTY_SVG = "data:image/svg+xml,%3Csvg xmlns='http://www.w3.org/2000/svg'/%3E"


@functools.cache
def redoc_script() -> bytes:
    """fastapi-offline's ``redoc.standalone.js`` without its CDN logo URL."""
    import fastapi_offline

    path = Path(fastapi_offline.__file__).parent / "static" / "redoc.standalone.js"
    return path.read_bytes().replace(REDOC_CDN_LOGO.encode(), EMPTY_SVG.encode())


def install_redoc(app: FastAPI, redoc_url: str = "/redoc") -> None:
    """The ReDoc page at ``redoc_url`` and its script at `REDOC_JS_PATH` (create the app
    with ``redoc_url=None`` so that fastapi-offline does not add its own)."""

    @app.get(redoc_url, include_in_schema=False)
    async def redoc_html(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{REDOC_JS_PATH}",
            redoc_favicon_url=f"{root}/static-offline-docs/favicon.png",
            with_google_fonts=False,
        )

    @app.get(REDOC_JS_PATH, include_in_schema=False)
    async def redoc_js() -> Response:
        return Response(redoc_script(), media_type="text/javascript",
                        headers={"Cache-Control": "public, max-age=86400"})
