"""API keys: write endpoints need ``X-API-Key`` when PANOLOC_API_KEY is set (401 missing,
403 wrong); ``POST /query`` only when PANOLOC_QUERY_API_KEY is set (the write key works too);
keys never appear in the log."""

from __future__ import annotations

import logging

import pytest

from tests.support import upload
from tests.support.images import synthetic_panorama

WRITE_KEY = "w-key-1234567890"
QUERY_KEY = "q-key-0987654321"


def _query(client, headers=None):
    from tests.support.images import encode

    return client.post("/query", files={"image": ("q.jpg", encode(synthetic_panorama(9)[:, :128]),
                                                  "image/jpeg")}, headers=headers or {})


def test_no_key_configured_allows_writes_and_warns(make_client, caplog):
    with caplog.at_level(logging.WARNING, logger="app.main"):
        client = make_client()
    assert any("PANOLOC_API_KEY is not set" in rec.message for rec in caplog.records)
    assert upload(client, synthetic_panorama(1)).status_code == 202


def test_write_endpoints_need_the_key(make_client, caplog):
    with caplog.at_level(logging.DEBUG):
        client = make_client(api_key=WRITE_KEY)
        r = upload(client, synthetic_panorama(1))
        assert r.status_code == 401 and "X-API-Key" in r.json()["detail"]
        r = upload(client, synthetic_panorama(1), headers={"X-API-Key": "wrong"})
        assert r.status_code == 403 and "not valid" in r.json()["detail"]
        ok = upload(client, synthetic_panorama(1), headers={"X-API-Key": WRITE_KEY})
        assert ok.status_code == 202
        pano_id = ok.json()["id"]
        assert client.delete(f"/panoramas/{pano_id}").status_code == 401
        assert client.delete(f"/panoramas/{pano_id}",
                             headers={"X-API-Key": WRITE_KEY + "x"}).status_code == 403
        # Reads stay open; the query is open when no query key is set.
        assert client.get(f"/panoramas/{pano_id}").status_code == 200
        assert client.get("/panoramas").status_code == 200
        assert _query(client).status_code == 200
        assert client.delete(f"/panoramas/{pano_id}",
                             headers={"X-API-Key": WRITE_KEY}).status_code == 204
        client.get("/metrics")
    logged = "\n".join(rec.getMessage() for rec in caplog.records)
    assert WRITE_KEY not in logged and "PANOLOC_API_KEY is not set" not in logged


@pytest.mark.parametrize("with_write_key", [False, True])
def test_query_key(make_client, with_write_key):
    extra = {"api_key": WRITE_KEY} if with_write_key else {}
    client = make_client(query_api_key=QUERY_KEY, **extra)
    assert _query(client).status_code == 401
    assert _query(client, {"X-API-Key": "nope"}).status_code == 403
    assert _query(client, {"X-API-Key": QUERY_KEY}).status_code == 200
    assert _query(client, {"X-API-Key": WRITE_KEY}).status_code == (200 if with_write_key else 403)
    if with_write_key:  # the query key does not grant writes
        r = upload(client, synthetic_panorama(2), headers={"X-API-Key": QUERY_KEY})
        assert r.status_code == 403


READ_KEY = "r-key-5555555555"


def test_reads_need_the_read_key_when_it_is_set_and_probes_never_do(make_client):
    client = make_client(api_key=WRITE_KEY, query_api_key=QUERY_KEY, read_api_key=READ_KEY)
    pano_id = upload(client, synthetic_panorama(2), headers={"X-API-Key": WRITE_KEY}).json()["id"]
    reads = ["/panoramas", f"/panoramas/{pano_id}", f"/panoramas/{pano_id}/view?width=64",
             "/metrics"]
    for path in reads:
        r = client.get(path)
        assert r.status_code == 401 and "PANOLOC_READ_API_KEY" in r.json()["detail"], path
        assert client.get(path, headers={"X-API-Key": "wrong"}).status_code == 403, path
        for key in (READ_KEY, QUERY_KEY, WRITE_KEY):  # whoever may query or write may read
            assert client.get(path, headers={"X-API-Key": key}).status_code == 200, (path, key)
    for path in ("/healthz", "/readyz", "/page-config"):
        assert client.get(path).status_code == 200, path
    # The read key is not a query or write key.
    assert _query(client, {"X-API-Key": READ_KEY}).status_code == 403
    assert upload(client, synthetic_panorama(3), headers={"X-API-Key": READ_KEY}).status_code == 403


def test_reads_stay_public_without_a_read_key_and_the_start_up_says_so(make_client, caplog):
    with caplog.at_level(logging.WARNING, logger="app.main"):
        client = make_client(api_key=WRITE_KEY, query_api_key=QUERY_KEY)
    assert any("PANOLOC_READ_API_KEY is not set" in rec.message for rec in caplog.records)
    assert client.get("/panoramas").status_code == 200
    assert client.get("/metrics").status_code == 200
    scheme = client.get("/openapi.json").json()["components"]["securitySchemes"]["APIKey"]
    assert "reads are public" in scheme["description"]
