"""``/healthz``, ``/readyz``, ``/metrics``, the exception handler and the app's plumbing."""

from __future__ import annotations

import logging

from fastapi.testclient import TestClient

from app import exceptions as exc
from app.api.errors import http_status_for
from app.main import create_app
from tests.support import make_api_settings, upload
from tests.support.images import encode, synthetic_panorama


def test_healthz(client):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_readyz_ok_when_started(client):
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json() == {"status": "ready",
                        "checks": {"database": "ok", "model": "ok", "index": "ok",
                                   "storage": "ok"},
                        # Detail, not a check: no fit learned on a new database.
                        "learned_whitening": {"mode": "auto", "in_use": False,
                                              "confidence_calibration": None, "fit": None,
                                              "provenance": None, "decision": None,
                                              "decided_at": None}}


def test_readyz_503_names_the_failing_part(client):
    index = client.app.state.index
    client.app.state.index = None
    try:
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.json()["checks"]["index"] == "not loaded"
        assert r.json()["checks"]["database"] == "ok"
        # Routes that need the index answer 503 with a readable detail meanwhile.
        q = client.post("/query", files={"image": ("q.jpg", b"x", "image/jpeg")})
        assert q.status_code == 503 and "search index is not loaded" in q.json()["detail"]
    finally:
        client.app.state.index = index


def test_readyz_reports_storage_not_writable(client, monkeypatch):
    """A full or read-only data directory: not ready (uploads and extraction would fail),
    while queries still answer (they need no disk). The check runs in the readiness
    monitor's thread; `check_now` stands for its next tick."""
    import os
    import shutil

    from app.services import storage_check

    monkeypatch.setattr(storage_check, "CACHE_S", 0.0)
    tmp_dir = client.app.state.settings.uploads_tmp_dir
    shutil.rmtree(tmp_dir)
    tmp_dir.write_bytes(b"a file where the temporary folder should be")
    try:
        client.app.state.readiness.check_now()
        r = client.get("/readyz")
        assert r.status_code == 503, r.text
        assert r.json()["checks"]["storage"].startswith("storage not writable")
        assert r.json()["checks"]["database"] == "ok"
        photo = encode(synthetic_panorama(3)[:, :128])
        assert client.post("/query", files={"image": ("q.jpg", photo)}).status_code == 200
    finally:
        tmp_dir.unlink()
        tmp_dir.mkdir()
    client.app.state.readiness.check_now()
    assert client.get("/readyz").status_code == 200

    class FullDisk:
        f_bavail, f_frsize = 0, 4096

    monkeypatch.setattr(storage_check.os, "statvfs", lambda path: FullDisk())
    client.app.state.readiness.check_now()
    r = client.get("/readyz")
    assert r.status_code == 503
    # The reason without the server's path (issue 21, item 7): the log line has it.
    assert r.json()["checks"]["storage"] == "storage not writable: no free space left (…/tmp)"
    assert str(tmp_dir) not in r.text
    assert os.listdir(tmp_dir) == [], "the probe file is removed"


def test_readyz_storage_check_is_cached(tmp_path, monkeypatch):
    from app.services import storage_check

    calls = []
    real = storage_check._probe
    monkeypatch.setattr(storage_check, "_probe", lambda d: calls.append(d) or real(d))
    tmp_path.joinpath("tmp").mkdir()
    for _ in range(5):
        assert storage_check.storage_status(tmp_path / "tmp", cache_s=60) == "ok"
    assert len(calls) == 1


def test_readyz_503_before_start(tmp_path):
    app = create_app(make_api_settings(tmp_path / "data"))
    r = TestClient(app).get("/readyz")  # no `with`: the lifespan never ran
    assert r.status_code == 503
    assert set(r.json()["checks"].values()) != {"ok"}


def test_metrics_counts_requests_by_route_and_reports_state(client, process_queue):
    upload(client, synthetic_panorama(1))
    client.get("/panoramas/12345")
    client.get("/healthz")
    text = client.get("/metrics").text
    assert client.get("/metrics").headers["content-type"].startswith("text/plain")
    assert 'panoloc_http_requests_total{method="POST",route="/panoramas",status="202"} 1.0' in text
    assert ('panoloc_http_requests_total{method="GET",route="/panoramas/{panorama_id}",'
            'status="404"} 1.0') in text
    assert "panoloc_http_request_duration_seconds_bucket" in text
    assert 'panoloc_panoramas{status="queued"} 1.0' in text
    assert "panoloc_queue_depth 1.0" in text
    assert "panoloc_index_panoramas 0.0" in text
    process_queue()
    text = client.get("/metrics").text
    assert 'panoloc_panoramas{status="ready"} 1.0' in text
    assert "panoloc_queue_depth 0.0" in text
    assert "panoloc_index_panoramas 1.0" in text
    vectors = [line for line in text.splitlines() if line.startswith("panoloc_index_vectors ")]
    assert vectors and float(vectors[0].split()[1]) > 0


def test_two_apps_have_separate_metrics(tmp_path):
    a = create_app(make_api_settings(tmp_path / "a"))
    b = create_app(make_api_settings(tmp_path / "b"))
    assert a.state.metrics.registry is not b.state.metrics.registry


def test_http_status_for_every_domain_error():
    expected = {
        exc.AuthenticationError("x"): 401,
        exc.PermissionDeniedError("x"): 403, exc.NotFoundError("x"): 404,
        exc.PayloadTooLargeError("x"): 413,
        exc.UnsupportedMediaError("x"): 415, exc.InvalidInputError("x"): 422,
        exc.ConflictError("x"): 409,
        exc.ServiceUnavailableError("x"): 503, exc.ConfigurationError("x"): 503,
        exc.StorageError("x"): 503, exc.PanolocError("x"): 500,
    }
    for error, status in expected.items():
        assert http_status_for(error) == status, error
    # Every class of the exception module is in the map (a new one must be added there).
    classes = set(exc.PanolocError.__subclasses__()) | {exc.PanolocError}
    assert {type(e) for e in expected} == classes


def test_unexpected_error_is_500_internal_error_and_logged(client, caplog, monkeypatch):
    from app.services import panoramas

    def boom(*args, **kwargs):
        raise RuntimeError("secret internals")

    from app.core.logs import RequestIdFilter

    monkeypatch.setattr(panoramas, "list_panoramas", boom)
    caplog.handler.addFilter(RequestIdFilter())
    with caplog.at_level(logging.ERROR, logger="app.api.errors"):
        r = client.get("/panoramas", headers={"X-Request-ID": "req-500"})
    assert r.status_code == 500 and r.json() == {"detail": "internal error"}
    logged = [rec for rec in caplog.records if "unhandled error" in rec.message]
    # The answer and the logged traceback share the request id.
    assert logged and logged[0].request_id == "req-500" and r.headers["X-Request-ID"] == "req-500"


def test_unknown_route_and_method_have_readable_details(client):
    r = client.get("/nope")
    assert r.status_code == 404 and "no such endpoint" in r.json()["detail"]
    r = client.put("/panoramas")
    assert r.status_code == 405 and "not allowed" in r.json()["detail"]


def test_oversized_body_is_refused_by_its_content_length(make_client):
    client = make_client(max_upload_bytes=1000)
    body = b"x" * 200_000  # over the limit plus the multipart allowance
    r = client.post("/panoramas", content=body,
                    headers={"content-type": "multipart/form-data; boundary=b"})
    assert r.status_code == 413 and "PANOLOC_MAX_UPLOAD_BYTES" in r.json()["detail"]


def test_openapi_lists_the_endpoints_with_examples(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in ("/panoramas", "/panoramas/{panorama_id}", "/panoramas/{panorama_id}/view",
                 "/query", "/healthz", "/readyz", "/metrics"):
        assert path in paths, path
    assert schema["components"]["schemas"]["QueryResponsePublic"].get("examples")


def test_docs_and_redoc_are_served_without_a_cdn(client):
    for url in ("/docs", "/redoc"):
        r = client.get(url)
        assert r.status_code == 200
        assert "cdn.jsdelivr.net" not in r.text and "unpkg.com" not in r.text


def test_oversized_chunked_body_is_refused_while_streaming(make_client):
    client = make_client(max_upload_bytes=1000)

    def chunks():
        for _ in range(50):
            yield b"y" * 10_000

    r = client.post("/panoramas", content=chunks(),
                    headers={"content-type": "multipart/form-data; boundary=b"})
    assert r.status_code == 413 and "PANOLOC_MAX_UPLOAD_BYTES" in r.json()["detail"]


def test_probes_answer_head_too(client):
    for path in ("/healthz", "/readyz"):
        r = client.head(path)
        assert r.status_code == 200 and r.content == b"", path
    client.app.state.index, index = None, client.app.state.index
    try:
        assert client.head("/readyz").status_code == 503
    finally:
        client.app.state.index = index


def test_readyz_reads_the_monitors_last_answer_and_a_hung_check_is_not_ready(client):
    monitor = client.app.state.readiness
    assert monitor.results() == {"database": "ok", "storage": "ok"}
    monitor.stale_after_s = 0.0  # as if the DB ping had hung since the last answer
    try:
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["database"].startswith("no answer")
    finally:
        monitor.stale_after_s = 10.0
    assert client.get("/readyz").status_code == 200


def test_metrics_have_the_process_and_python_collectors(client):
    text = client.get("/metrics").text
    for name in ("process_resident_memory_bytes", "process_cpu_seconds_total", "python_info",
                 "python_gc_collections_total", "panoloc_queries_pending",
                 "panoloc_queries_rejected_total", 'panoloc_ingest_panoramas_total{outcome="ready"}'):
        assert name in text, name


def test_in_process_worker_records_ingestion_in_the_apps_metrics(tmp_path, db_url):
    from tests.support import open_client, wait_for

    settings = make_api_settings(tmp_path / "data", database_url=db_url)
    with open_client(settings, with_worker=True) as client:
        pid = upload(client, synthetic_panorama(7)).json()["id"]
        assert wait_for(lambda: client.get(f"/panoramas/{pid}").json()["status"] == "ready", 30)
        text = client.get("/metrics").text
    assert 'panoloc_ingest_panoramas_total{outcome="ready"} 1.0' in text
    assert 'panoloc_ingest_duration_seconds_count{outcome="ready"} 1.0' in text


def test_operation_ids_are_the_function_names(client):
    schema = client.get("/openapi.json").json()
    ids = {(path, method): op["operationId"] for path, ops in schema["paths"].items()
           for method, op in ops.items()}
    assert ids[("/panoramas", "post")] == "upload_panorama"
    assert ids[("/query", "post")] == "query"
    assert ids[("/panoramas", "get")] == "list_panoramas"
    assert ids[("/panoramas/{panorama_id}", "get")] == "get_panorama"
    assert ids[("/panoramas/{panorama_id}", "delete")] == "delete_panorama"
    assert ids[("/healthz", "head")] == "healthz_head"
    assert len(set(ids.values())) == len(ids)  # unique


def test_openapi_declares_the_api_key_scheme_and_the_422_errors_list(client):
    schema = client.get("/openapi.json").json()
    scheme = schema["components"]["securitySchemes"]["APIKey"]
    assert scheme == {**scheme, "type": "apiKey", "in": "header", "name": "X-API-Key"}
    paths = schema["paths"]
    # Reads too: they need the read key where PANOLOC_READ_API_KEY is set. The probes never.
    for path, method in (("/panoramas", "post"), ("/panoramas/{panorama_id}", "delete"),
                         ("/query", "post"), ("/panoramas", "get"),
                         ("/panoramas/{panorama_id}/view", "get"), ("/metrics", "get")):
        assert paths[path][method]["security"] == [{"APIKey": []}], (path, method)
    for path in ("/healthz", "/readyz", "/page-config"):
        assert "security" not in paths[path]["get"], path
    error = schema["components"]["schemas"]["ValidationErrorPublic"]
    assert {"detail", "errors"} <= set(error["properties"])
    for path, ops in paths.items():
        for method, op in ops.items():
            if "422" in op["responses"]:
                ref = op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"]
                assert ref.endswith("/ValidationErrorPublic"), (path, method, ref)
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    assert "Retry-After" in paths["/query"]["post"]["responses"]["503"]["headers"]
