"""``/redoc`` fetches nothing from a CDN (`app.api.docs`; issue 21, item 7)."""

from __future__ import annotations

import re


def test_redoc_page_and_script_reach_no_cdn(client):
    page = client.get("/redoc")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    scripts = re.findall(r'<script src="([^"]+)"', page.text)
    assert scripts == ["/docs-assets/redoc.standalone.js"], scripts
    script = client.get(scripts[0])
    assert script.status_code == 200
    assert script.headers["content-type"].startswith("text/javascript")
    assert len(script.content) > 500_000  # ReDoc itself, not a stub
    assert b"https://cdn." not in script.content, "ReDoc's logo came from its CDN"
    assert b"redocly logo" in script.content  # the footer stays, its image inline
    # The page's own CSP is the docs' one (ReDoc's inline styles and blob: worker).
    assert "worker-src 'self' blob:" in page.headers["Content-Security-Policy"]
