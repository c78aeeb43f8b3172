"""The app's middleware: request ids, security headers (and the page's CSP), CORS only from an
allow-list, request metrics labelled by route template (static files as one label)."""

from __future__ import annotations

import pytest

from app.api.middleware import content_security_policies, tile_image_source
from tests.support import upload
from tests.support.images import synthetic_panorama


def _csp(response) -> dict[str, str]:
    directives = (d.strip() for d in response.headers["Content-Security-Policy"].split(";"))
    return {d.split(" ", 1)[0]: d.split(" ", 1)[1] if " " in d else "" for d in directives if d}


# --- request ids ---------------------------------------------------------------------------


def test_every_response_has_a_request_id_and_a_sane_incoming_one_is_kept(client):
    first, second = client.get("/healthz"), client.get("/nope")
    ids = {first.headers["X-Request-ID"], second.headers["X-Request-ID"]}
    assert len(ids) == 2 and all(len(i) == 32 for i in ids)  # new ones, one per request
    kept = client.get("/panoramas", headers={"X-Request-ID": "lb-7f3a.2024:req/9"})
    assert kept.headers["X-Request-ID"] == "lb-7f3a.2024:req/9"
    for bad in ("has space", "x" * 200, "<script>", "tab\there", ""):
        replaced = client.get("/healthz", headers={"X-Request-ID": bad})
        assert replaced.headers["X-Request-ID"] != bad and len(replaced.headers["X-Request-ID"]) == 32


def test_a_request_id_is_in_the_log_lines_of_its_request(client, caplog):
    import logging

    from app.core.logs import RequestIdFilter

    caplog.handler.addFilter(RequestIdFilter())
    with caplog.at_level(logging.INFO):
        r = upload(client, synthetic_panorama(3), headers={"X-Request-ID": "trace-43"})
    assert r.status_code == 202
    queued = [rec for rec in caplog.records if "queued" in rec.getMessage()]
    assert queued and all(rec.request_id == "trace-43" for rec in queued)  # from a worker thread
    logging.getLogger("app.test").warning("outside any request")
    assert caplog.records[-1].request_id == "-"


# --- security headers ----------------------------------------------------------------------


@pytest.mark.parametrize("path", ["/", "/index.html", "/app.js", "/healthz", "/panoramas",
                                  "/nope", "/openapi.json"])
def test_security_headers_on_every_response(client, path):
    r = client.get(path)
    assert r.headers["X-Content-Type-Options"] == "nosniff"
    assert r.headers["X-Frame-Options"] == "DENY"
    csp = _csp(r)
    assert csp["default-src"] == "'self'" and csp["script-src"] == "'self'"
    assert csp["frame-ancestors"] == "'none'" and csp["object-src"] == "'none'"
    assert "unsafe-inline" not in r.headers["Content-Security-Policy"]


def test_the_docs_pages_may_run_their_inline_script_and_styles(client):
    for path in ("/docs", "/redoc"):
        csp = _csp(client.get(path))
        assert "'unsafe-inline'" in csp["script-src"] and "'unsafe-inline'" in csp["style-src"]
        assert csp["frame-ancestors"] == "'none'"


def test_the_page_may_load_images_from_the_tile_server_only_when_one_is_set(make_client):
    default = _csp(make_client().get("/"))["img-src"].split()
    assert default == ["'self'", "data:", "blob:"]
    tiled = make_client(map_tile_url="https://{s}.tile.example.org/{z}/{x}/{y}.png")
    img_src = _csp(tiled.get("/"))["img-src"].split()
    assert img_src == ["'self'", "data:", "blob:", "https://*.tile.example.org"]
    assert _csp(tiled.get("/"))["connect-src"] == "'self'"
    # The page is revalidated on each load, so a changed tile server is never blocked by the
    # policy of a cached copy.
    assert tiled.get("/").headers["Cache-Control"] == "no-cache"


@pytest.mark.parametrize(("url", "source"), [
    (None, None),
    ("https://tile.openstreetmap.org/{z}/{x}/{y}.png", "https://tile.openstreetmap.org"),
    ("https://{s}.tile.osm.org/{z}/{x}/{y}.png", "https://*.tile.osm.org"),
    ("http://127.0.0.1:8080/tiles/{z}/{x}/{y}.png", "http://127.0.0.1:8080"),
    ("https://tiles{s}.example.org/{z}/{x}/{y}.png", "https:"),  # a wildcard CSP cannot say
    ("/tiles/{z}/{x}/{y}.png", None),  # same origin: 'self' already allows it
])
def test_tile_image_source(url, source):
    assert tile_image_source(url) == source
    page, _ = content_security_policies(url)
    assert (source in page) if source else True


# --- CORS ------------------------------------------------------------------------------------


def test_no_cors_headers_without_an_allow_list(client):
    r = client.get("/panoramas", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    preflight = client.options("/panoramas", headers={
        "Origin": "https://evil.example", "Access-Control-Request-Method": "DELETE"})
    assert "access-control-allow-origin" not in preflight.headers


def test_cors_answers_only_the_allowed_origins(make_client):
    client = make_client(cors_allow_origins=["https://maps.example.org"])
    ok = client.get("/panoramas", headers={"Origin": "https://maps.example.org"})
    assert ok.headers["access-control-allow-origin"] == "https://maps.example.org"
    assert "X-Request-ID" in ok.headers["access-control-expose-headers"]
    preflight = client.options("/panoramas/1", headers={
        "Origin": "https://maps.example.org", "Access-Control-Request-Method": "DELETE",
        "Access-Control-Request-Headers": "x-api-key"})
    assert preflight.status_code == 200
    assert "DELETE" in preflight.headers["access-control-allow-methods"]
    assert "x-api-key" in preflight.headers["access-control-allow-headers"].lower()
    other = client.get("/panoramas", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers


# --- request metrics -------------------------------------------------------------------------


def test_static_files_and_docs_assets_are_one_label_each(client):
    for path in ("/", "/app.js", "/style.css", "/vendor/leaflet/leaflet.js", "/no-such-file",
                 "/static-offline-docs/swagger-ui.css"):
        client.get(path)
    upload(client, synthetic_panorama(5))
    text = client.get("/metrics").text
    routes = {line.split('route="', 1)[1].split('"', 1)[0]
              for line in text.splitlines() if line.startswith("panoloc_http_requests_total{")}
    assert routes == {"/{path}", "/static-offline-docs/{path}", "/panoramas"}, routes
    assert 'panoloc_http_requests_total{method="GET",route="/{path}",status="200"} 4.0' in text
    assert 'panoloc_http_requests_total{method="GET",route="/{path}",status="404"} 1.0' in text


# --- HEAD ------------------------------------------------------------------------------------


def test_head_answers_like_get_without_the_body(client):
    """Issue 21, item 7: HEAD on a GET route is its GET's status and headers, no body (it
    was 404 on every route that did not declare HEAD)."""
    pid = upload(client, synthetic_panorama(4)).json()["id"]
    for path in ("/panoramas", f"/panoramas/{pid}", f"/panoramas/{pid}/view?heading_deg=30",
                 "/metrics", "/page-config", "/docs", "/redoc", "/openapi.json", "/",
                 "/panoramas/999999"):
        got, head = client.get(path), client.head(path)
        assert head.status_code == got.status_code, (path, head.status_code, got.status_code)
        assert head.content == b"", path
        assert head.headers["content-type"] == got.headers["content-type"], path
        if path != "/metrics":  # the metrics change between two requests
            assert head.headers.get("content-length") == got.headers.get("content-length"), path
    assert client.head("/query").status_code == client.get("/query").status_code  # POST only
    metrics = client.get("/metrics").text
    assert 'method="HEAD",route="/panoramas"' in metrics, "the metrics still see HEAD"
