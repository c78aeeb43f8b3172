"""Error responses on a real server: a 500 (or any error) must leave a keep-alive connection
usable. One raw HTTP/1.1 connection (``http.client``) to uvicorn on 127.0.0.1."""

from __future__ import annotations

import http.client
import json
from urllib.parse import urlsplit

from tests.support import multipart_body
from tests.support.images import encode, synthetic_panorama


def _connection(base_url: str) -> http.client.HTTPConnection:
    url = urlsplit(base_url)
    return http.client.HTTPConnection(url.hostname, url.port, timeout=30)


def _exchange(conn: http.client.HTTPConnection, method: str, path: str, body: bytes | None = None,
              headers: dict | None = None) -> tuple[int, dict, http.client.HTTPResponse]:
    conn.request(method, path, body=body, headers=headers or {})
    response = conn.getresponse()
    payload = response.read()
    return response.status, json.loads(payload) if payload else {}, response


def _raise(*args, **kwargs):
    raise RuntimeError("an unexpected bug")


def test_a_500_keeps_the_keep_alive_connection_usable(live_server, monkeypatch):
    """uvicorn closed the connection after every 500 (Starlette's ServerErrorMiddleware sends
    it, then re-raises): the client's next request on it met a connection reset."""
    from app.services import panoramas

    base_url = live_server()
    monkeypatch.setattr(panoramas, "list_panoramas", _raise)
    conn = _connection(base_url)
    try:
        for _ in range(4):
            status, body, response = _exchange(conn, "GET", "/panoramas")
            assert (status, body) == (500, {"detail": "internal error"})
            assert response.getheader("connection", "").lower() != "close"
            status, body, _ = _exchange(conn, "GET", "/healthz")  # the SAME connection
            assert (status, body) == (200, {"status": "ok"})
    finally:
        conn.close()


def test_a_500_after_an_upload_body_keeps_the_connection(live_server, monkeypatch):
    from app.services import ingest

    base_url = live_server()
    monkeypatch.setattr(ingest, "accept_panorama", _raise)
    body, content_type = multipart_body({"lat": "47", "lon": "8"}, "image", "p.jpg",
                                        encode(synthetic_panorama(1)))
    conn = _connection(base_url)
    try:
        for _ in range(2):
            status, answer, _ = _exchange(conn, "POST", "/panoramas", body,
                                          {"Content-Type": content_type})
            assert (status, answer) == (500, {"detail": "internal error"})
            status, answer, _ = _exchange(conn, "GET", "/panoramas")
            assert status == 200 and answer["total"] == 0
    finally:
        conn.close()


def test_client_errors_keep_the_connection_too(live_server):
    base_url = live_server(api_key="secret")
    body, content_type = multipart_body({"lat": "47", "lon": "8"}, "image", "p.jpg",
                                        encode(synthetic_panorama(2)))
    conn = _connection(base_url)
    try:
        for method, path, payload, headers, expected in [
            ("POST", "/panoramas", body, {"Content-Type": content_type}, 401),
            ("GET", "/panoramas/99", None, {}, 404),
            ("GET", "/panoramas?limit=0", None, {}, 422),
            ("POST", "/query", b"not multipart", {"Content-Type": "text/plain"}, 422),
        ]:
            status, answer, _ = _exchange(conn, method, path, payload, headers)
            assert status == expected and answer["detail"], (path, status, answer)
            assert _exchange(conn, "GET", "/healthz")[0] == 200
    finally:
        conn.close()


def test_redact_paths_keeps_urls_and_relative_paths():
    from app.api.errors import redact_paths

    assert redact_paths("could not stage the upload in /srv/panoloc/data/tmp: No space "
                        "(PANOLOC_DATA_DIR=/srv/panoloc/data is writable?)") == (
        "could not stage the upload in …/tmp: No space (PANOLOC_DATA_DIR=…/data is writable?)")
    assert redact_paths("descriptor file /var/lib/panoloc/descriptors/17.npz is missing") == \
        "descriptor file …/17.npz is missing"
    for kept in ("see http://127.0.0.1:8000/docs", "the stored image images/ab/cd.jpg",
                 "PANOLOC_DATA_DIR/tmp", "a/b or c", "1/2"):
        assert redact_paths(kept) == kept
