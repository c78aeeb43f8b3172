"""``/panoramas``: upload, duplicate, status, list, delete, view — success and error paths."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from tests.support import PANO_HEIGHT_PX, upload
from tests.support.images import encode, synthetic_panorama


def test_upload_returns_202_with_status_url_and_queues(client):
    r = upload(client, synthetic_panorama(1), heading_deg=-30, captured_at="2021-06-04",
               external_id="street-1")
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["status"] == "queued"
    assert body["status_url"] == f"/panoramas/{body['id']}"
    assert body["already_existed"] is False
    assert r.headers["X-Panoloc-Existing"] == "false"

    got = client.get(body["status_url"])
    assert got.status_code == 200
    pano = got.json()
    assert {"id", "status", "error", "lat", "lon", "heading_deg", "captured_at",
            "external_id", "created_at", "updated_at"} <= set(pano)
    assert pano["heading_deg"] == 330.0  # normalised to [0, 360)
    assert pano["captured_at"] == "2021-06-04"
    assert pano["external_id"] == "street-1"
    assert (pano["width_px"], pano["height_px"]) == (2 * PANO_HEIGHT_PX, PANO_HEIGHT_PX)
    assert pano["error"] is None


def test_same_image_twice_returns_200_with_the_existing_panorama(client):
    data = encode(synthetic_panorama(2))
    first = upload(client, data)
    second = upload(client, data, lat=10.0, lon=10.0)
    assert first.status_code == 202 and second.status_code == 200
    assert second.json()["id"] == first.json()["id"]
    assert second.json()["already_existed"] is True
    assert second.headers["X-Panoloc-Existing"] == "true"
    listing = client.get("/panoramas").json()
    assert listing["total"] == 1


def test_png_and_webp_are_accepted_and_captured_at_datetime_is_truncated(client):
    r1 = upload(client, encode(synthetic_panorama(3), "PNG"), filename="a.png",
                content_type="image/png", captured_at="2020-01-02T10:30:00Z")
    r2 = upload(client, encode(synthetic_panorama(4), "WEBP"), filename="b.webp",
                content_type="image/webp")
    assert r1.status_code == 202 and r2.status_code == 202
    assert client.get(r1.json()["status_url"]).json()["captured_at"] == "2020-01-02"


def test_not_an_image_is_415(client):
    r = upload(client, b"this is just text, not a JPEG" * 10, filename="fake.jpg")
    assert r.status_code == 415
    assert "JPEG, PNG or WebP" in r.json()["detail"]


def test_empty_and_truncated_files_are_415(client):
    assert upload(client, b"", filename="empty.jpg").status_code == 415
    data = encode(synthetic_panorama(5))
    r = upload(client, data[: len(data) // 2], filename="cut.jpg")
    assert r.status_code == 415
    assert "truncated" in r.json()["detail"] or "corrupt" in r.json()["detail"]


def test_wrong_aspect_is_422_with_the_size_in_the_detail(client):
    rgb = np.zeros((100, 300, 3), np.uint8)
    r = upload(client, rgb)
    assert r.status_code == 422
    assert "2:1" in r.json()["detail"] and "300x100" in r.json()["detail"]


def test_too_many_bytes_is_413(make_client):
    client = make_client(max_upload_bytes=10_000)
    noise = np.random.default_rng(6).integers(0, 256, (PANO_HEIGHT_PX, 2 * PANO_HEIGHT_PX, 3),
                                              dtype=np.uint8)
    r = upload(client, encode(noise, "PNG"), filename="big.png", content_type="image/png")
    assert r.status_code == 413
    assert "PANOLOC_MAX_UPLOAD_BYTES" in r.json()["detail"]


def test_too_many_pixels_is_413(make_client):
    client = make_client(max_panorama_pixels=2 * PANO_HEIGHT_PX * PANO_HEIGHT_PX - 1)
    r = upload(client, synthetic_panorama(7))
    assert r.status_code == 413
    assert "PANOLOC_MAX_PANORAMA_PIXELS" in r.json()["detail"]


def test_bad_fields_are_422_with_readable_detail(client):
    rgb = synthetic_panorama(8)
    cases = [
        ({"lat": 91}, "lat"),
        ({"lat": "north"}, "lat"),
        ({"lon": -181}, "lon"),
        ({"lat": None}, "lat: field required"),
        ({"heading_deg": "nan"}, "heading_deg"),
        ({"captured_at": "yesterday"}, "captured_at"),
        ({"external_id": "x" * 201}, "external_id"),
    ]
    for fields, expected in cases:
        r = upload(client, rgb, **fields)
        assert r.status_code == 422, (fields, r.text)
        assert expected in r.json()["detail"], (fields, r.json())
    missing_image = client.post("/panoramas", data={"lat": "1", "lon": "2"})
    assert missing_image.status_code == 422
    assert "image: field required" in missing_image.json()["detail"]
    assert client.get("/panoramas").json()["total"] == 0


def test_unknown_panorama_is_404(client):
    for method, url in [("GET", "/panoramas/999"), ("DELETE", "/panoramas/999"),
                        ("GET", "/panoramas/999/view")]:
        r = client.request(method, url)
        assert r.status_code == 404, (method, url)
        assert r.json()["detail"] == "panorama 999 does not exist"
    assert client.get("/panoramas/abc").status_code == 422
    # Larger than any id the DB can hold: a clear 422, not a driver overflow (found by fuzzing).
    for method, url in [("GET", f"/panoramas/{2**63}"), ("DELETE", f"/panoramas/{2**63}"),
                        ("GET", f"/panoramas/{2**63}/view")]:
        r = client.request(method, url, headers={"X-API-Key": "k"})
        assert r.status_code == 422, (method, url, r.text)
        assert "panorama_id" in r.json()["detail"]


def test_list_is_paginated_newest_first_and_filters_by_status(client, process_queue):
    ids = [upload(client, synthetic_panorama(10 + i)).json()["id"] for i in range(3)]
    page = client.get("/panoramas", params={"limit": 2, "offset": 0}).json()
    assert page["total"] == 3 and page["limit"] == 2 and page["offset"] == 0
    assert [p["id"] for p in page["items"]] == ids[::-1][:2]
    rest = client.get("/panoramas", params={"limit": 2, "offset": 2}).json()
    assert [p["id"] for p in rest["items"]] == [ids[0]]
    assert client.get("/panoramas", params={"status": "queued"}).json()["total"] == 3
    process_queue()
    assert client.get("/panoramas", params={"status": "ready"}).json()["total"] == 3
    assert client.get("/panoramas", params={"status": "queued"}).json()["total"] == 0
    assert client.get("/panoramas", params={"status": "bogus"}).status_code == 422
    assert client.get("/panoramas", params={"limit": 0}).status_code == 422


def test_list_filters_by_ids_for_one_request_per_poll(client):
    ids = [upload(client, synthetic_panorama(20 + i)).json()["id"] for i in range(3)]
    page = client.get("/panoramas", params={"id": [ids[0], ids[2], 999_999]}).json()
    assert page["total"] == 2 and [p["id"] for p in page["items"]] == [ids[2], ids[0]]
    both = client.get("/panoramas", params={"id": ids[1], "status": "queued"}).json()
    assert [p["id"] for p in both["items"]] == [ids[1]]
    assert client.get("/panoramas", params={"id": "x"}).status_code == 422
    assert client.get("/panoramas", params={"id": [0]}).status_code == 422
    assert client.get("/panoramas", params={"id": list(range(1, 502))}).status_code == 422


def test_ready_after_worker_and_delete_removes_everything(client, process_queue):
    pano_id = upload(client, synthetic_panorama(20)).json()["id"]
    process_queue()
    assert client.get(f"/panoramas/{pano_id}").json()["status"] == "ready"
    state = client.app.state
    assert pano_id in state.index
    image_path = state.image_store.path(_image_path(state, pano_id))
    assert image_path.is_file() and state.descriptor_store.exists(pano_id)

    r = client.delete(f"/panoramas/{pano_id}")
    assert r.status_code == 204 and r.content == b""
    assert pano_id not in state.index  # at once, not at the next sync
    assert client.get(f"/panoramas/{pano_id}").status_code == 404
    assert not image_path.exists() and not state.descriptor_store.exists(pano_id)
    # The same image can be uploaded again afterwards (a new panorama).
    again = upload(client, synthetic_panorama(20))
    assert again.status_code == 202 and again.json()["id"] != pano_id


def _image_path(state, pano_id):
    from sqlalchemy.orm import Session

    from app.models import Panorama

    with Session(state.engine) as session:
        return session.get(Panorama, pano_id).image_path


def test_view_is_a_jpeg_of_the_requested_size_and_heading(client):
    rgb = synthetic_panorama(30)
    pano_id = upload(client, rgb, heading_deg=90).json()["id"]
    r = client.get(f"/panoramas/{pano_id}/view",
                   params={"heading_deg": 90, "fov_deg": 60, "width": 160})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    view = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"))
    assert view.shape == (120, 160, 3)
    # Heading 90 on a panorama whose centre column faces 90 looks at the centre column.
    centre = rgb[PANO_HEIGHT_PX // 2, PANO_HEIGHT_PX].astype(float)
    assert np.abs(view[60, 80].astype(float) - centre).mean() < 40
    behind = client.get(f"/panoramas/{pano_id}/view",
                        params={"heading_deg": 270, "fov_deg": 60, "width": 160})
    assert behind.status_code == 200 and behind.content != r.content


def test_view_bad_params_are_422(client):
    pano_id = upload(client, synthetic_panorama(31)).json()["id"]
    for params in ({"fov_deg": 5}, {"fov_deg": 171}, {"pitch_deg": 91}, {"width": 5000},
                   {"heading_deg": "inf"}, {"width": "wide"}):
        r = client.get(f"/panoramas/{pano_id}/view", params=params)
        assert r.status_code == 422, params
        assert r.json()["detail"]


def test_delete_marks_the_snapshot_stale_and_the_next_snapshot_forgets_it(client, process_queue):
    import json

    ids = [upload(client, synthetic_panorama(40 + i)).json()["id"] for i in range(2)]
    process_queue()
    refresher = client.app.state.refresher
    refresher.snapshot_if_due(force=True)
    manifest = client.app.state.settings.index_dir / "manifest.json"
    assert json.loads(manifest.read_text())["panorama_ids"] == sorted(ids)
    assert client.delete(f"/panoramas/{ids[0]}").status_code == 204
    refresher.snapshot_if_due(force=True)
    assert json.loads(manifest.read_text())["panorama_ids"] == [ids[1]]


def test_missing_image_file_gives_503_for_views_and_queries_still_work(client, process_queue):
    rgb = synthetic_panorama(50)
    pano_id = upload(client, rgb).json()["id"]
    process_queue()
    state = client.app.state
    state.image_store.path(_image_path(state, pano_id)).unlink()
    r = client.get(f"/panoramas/{pano_id}/view")
    assert r.status_code == 503 and "cannot be read" in r.json()["detail"]
    assert str(state.settings.data_dir.resolve()) not in r.text, "no server path in a 503"
    q = client.post("/query", files={"image": ("q.jpg", encode(rgb[:, :128]), "image/jpeg")})
    assert q.status_code == 200 and q.json()["results"][0]["panorama_id"] == pano_id


def test_a_view_is_revalidated_by_its_etag_which_a_heading_patch_changes(client):
    """It was ``public, max-age=3600`` although a PATCH of heading_deg changes the image at
    the same URL."""
    pano_id = upload(client, synthetic_panorama(32), heading_deg=0).json()["id"]
    url = f"/panoramas/{pano_id}/view?heading_deg=90&fov_deg=60&width=64"
    first = client.get(url)
    assert first.status_code == 200
    assert first.headers["cache-control"] == "private, no-cache"
    etag = first.headers["etag"]
    assert etag.startswith('"') and etag.endswith('"')
    again = client.get(url, headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    assert client.patch(f"/panoramas/{pano_id}", json={"heading_deg": 90}).status_code == 200
    changed = client.get(url, headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag
    assert changed.content != first.content


def test_views_and_queries_share_the_memory_budget(client):
    from app.services.admission import MIB

    rgb = synthetic_panorama(33)
    pano_id = upload(client, rgb).json()["id"]
    budget = client.app.state.memory_budget
    assert client.app.state.query_gate.budget is budget
    with budget.reserve(budget.budget_bytes, "test"):  # held by someone else
        view = client.get(f"/panoramas/{pano_id}/view?width=64")
        assert view.status_code == 503 and "PANOLOC_MEMORY_BUDGET_MB" in view.json()["detail"]
        assert int(view.headers["retry-after"]) >= 1
        query = client.post("/query", files={"image": ("q.jpg", encode(rgb[:, :128]), "image/jpeg")})
        assert query.status_code == 503 and "PANOLOC_MEMORY_BUDGET_MB" in query.json()["detail"]
    assert budget.in_flight_bytes == 0
    assert client.get(f"/panoramas/{pano_id}/view?width=64").status_code == 200
    assert budget.budget_bytes == client.app.state.settings.memory_budget_mb * MIB
    metrics = client.get("/metrics").text
    assert "panoloc_memory_rejected_total 2.0" in metrics
    values = dict(line.rsplit(" ", 1) for line in metrics.splitlines()
                  if line.startswith("panoloc_memory_"))
    assert float(values["panoloc_memory_budget_bytes"]) == budget.budget_bytes
    assert float(values["panoloc_memory_in_flight_bytes"]) == 0
