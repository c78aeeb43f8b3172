"""Changing panoramas through ``/panoramas``: duplicates with other metadata, ``PATCH``,
``retry`` and re-uploads of failed panoramas, a DELETE that stays consistent with the DB,
control characters and bounds that both databases must refuse alike. On SQLite and
PostgreSQL (``make_client``)."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from app.models import Panorama
from app.vision.projection import render_perspective
from tests.support import PANO_HEIGHT_PX, assert_error, run_worker_until_idle, upload
from tests.support.images import encode, synthetic_panorama


def _row(client, pano_id: int) -> Panorama | None:
    with Session(client.app.state.engine) as session:
        row = session.get(Panorama, pano_id)
        session.expunge_all()
        return row


def _query(client, rgb, **fields):
    form = {k: str(v) for k, v in fields.items()}
    r = client.post("/query", data=form, files={"image": ("q.jpg", encode(rgb), "image/jpeg")})
    assert r.status_code == 200, r.text
    return r.json()["results"]


# --- the same image again, with other metadata ---------------------------------------------


def test_same_image_with_other_metadata_says_so_and_keeps_the_stored_ones(client):
    data = encode(synthetic_panorama(1))
    first = upload(client, data, lat=47.0, lon=8.0, heading_deg=10, external_id="a-1")
    assert first.status_code == 202
    assert first.json()["metadata_differs"] is False and first.json()["stored"] is None

    moved = upload(client, data, lat=47.5, lon=8.0, heading_deg=10, external_id="a-2")
    assert moved.status_code == 200, moved.text
    body = moved.json()
    assert body["already_existed"] is True and body["id"] == first.json()["id"]
    assert body["metadata_differs"] is True
    assert body["differing_fields"] == ["lat", "external_id"]
    assert body["stored"] == {"lat": 47.0, "lon": 8.0, "heading_deg": 10.0,
                              "captured_at": None, "external_id": "a-1"}
    assert client.get(body["status_url"]).json()["lat"] == 47.0  # kept

    same = upload(client, data, lat=47.0, lon=8.0)  # fields left out are not compared
    assert same.status_code == 200
    assert same.json()["metadata_differs"] is False and same.json()["differing_fields"] == []


# --- PATCH ------------------------------------------------------------------------------------


def test_patch_changes_the_metadata_and_validates_like_the_upload(client):
    pano_id = upload(client, synthetic_panorama(2), heading_deg=10,
                     captured_at="2020-01-01", external_id="x").json()["id"]
    r = client.patch(f"/panoramas/{pano_id}",
                     json={"lat": 46.5, "lon": 7.25, "heading_deg": -90,
                           "captured_at": "2021-06-04T10:00:00Z", "external_id": "street-9"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["lat"], body["lon"], body["heading_deg"]) == (46.5, 7.25, 270.0)
    assert (body["captured_at"], body["external_id"]) == ("2021-06-04", "street-9")
    assert client.get(f"/panoramas/{pano_id}").json()["lat"] == 46.5

    cleared = client.patch(f"/panoramas/{pano_id}",
                           json={"heading_deg": None, "captured_at": None, "external_id": None})
    assert cleared.status_code == 200
    assert [cleared.json()[k] for k in ("heading_deg", "captured_at", "external_id", "lat")] \
        == [None, None, None, 46.5]

    for changes, field in [
        ({"lat": 91}, "lat"), ({"lon": -180.5}, "lon"), ({"lat": None}, "lat"),
        ({"lat": "1_0"}, "lat"), ({"lat": "10"}, "lat"), ({"heading_deg": "north"}, "heading_deg"),
        ({"captured_at": "yesterday"}, "captured_at"), ({"external_id": "a\x00b"}, "external_id"),
        ({"external_id": "x" * 201}, "external_id"), ({"status": "ready"}, "status"),
    ]:
        r = client.patch(f"/panoramas/{pano_id}", json=changes)
        assert r.status_code == 422, (changes, r.text)
        assert field in r.json()["detail"], (changes, r.json())
    assert client.get(f"/panoramas/{pano_id}").json()["lat"] == 46.5
    assert client.patch("/panoramas/999", json={"lat": 1}).status_code == 404


def test_patch_without_a_json_object_says_json_is_expected(client):
    """Issue 21, item 7: a text/plain (or form, or no Content-Type) PATCH used to get "request:
    Input should be a valid dictionary or object to extract fields from"."""
    pano_id = upload(client, synthetic_panorama(5)).json()["id"]
    url = f"/panoramas/{pano_id}"
    for content_type in ("text/plain", "application/x-www-form-urlencoded", None):
        headers = {"content-type": content_type} if content_type else {}
        r = client.patch(url, content='{"lat": 1}', headers=headers)
        detail = assert_error(r, 415)
        assert "takes a JSON object" in detail and "Content-Type: application/json" in detail
        assert (content_type or "none") in detail, detail
    detail = assert_error(client.patch(url, content="[1, 2]",
                                       headers={"content-type": "application/json"}), 422)
    assert "JSON, but not an object" in detail
    detail = assert_error(client.patch(url, content='{"lat": 1',
                                       headers={"content-type": "application/json"}), 422)
    assert detail.startswith("the body is not valid JSON at character 9"), detail
    detail = assert_error(client.patch(url, headers={"content-type": "application/json"}), 422)
    assert detail == "the body is missing: send a JSON object"
    assert client.get(url).json()["lat"] != 1


def test_patch_needs_the_write_key(make_client):
    client = make_client(api_key="secret")
    pano_id = upload(client, synthetic_panorama(3), headers={"X-API-Key": "secret"}).json()["id"]
    assert client.patch(f"/panoramas/{pano_id}", json={"lat": 1.0}).status_code == 401
    r = client.patch(f"/panoramas/{pano_id}", json={"lat": 1.0}, headers={"X-API-Key": "secret"})
    assert r.status_code == 200 and r.json()["lat"] == 1.0


def test_a_patched_position_and_heading_are_what_queries_see(client, process_queue):
    """Position-dependent steps read the DB: the GPS prior and the position grouping see a
    moved panorama at once, and a match's compass heading follows a changed heading."""
    rgb_a, rgb_b = synthetic_panorama(4), synthetic_panorama(5)
    a = upload(client, rgb_a, lat=47.0, lon=8.0, heading_deg=0).json()["id"]
    b = upload(client, rgb_b, lat=47.01, lon=8.0, heading_deg=0).json()["id"]  # 1.1 km north
    assert process_queue() == 2
    view = render_perspective(rgb_a, 30.0, 0.0, 90.0, 128, 96)

    def near(lat: float) -> list[int]:
        """Every panorama of the answer within 50 m of (lat, 8.0)."""
        results = _query(client, view, lat=lat, lon=8.0, radius_m=50)
        return sorted(pid for r in results for pid in r["member_panorama_ids"])

    assert near(47.0) == [a] and near(47.01) == [b]
    positions = _query(client, view, top_n=5)
    assert sorted(len(p["member_panorama_ids"]) for p in positions) == [1, 1]
    # The heading of a alone (the prior leaves one candidate), as after the change below: the
    # ranking's yaw may depend on which other candidates it saw (the geometric gate needs them).
    heading_before = _query(client, view, lat=47.0, lon=8.0, radius_m=0.5)[0]["heading_deg"]

    # Panorama a was really taken 1 m from b, facing east.
    r = client.patch(f"/panoramas/{a}", json={"lat": 47.010009, "heading_deg": 90})
    assert r.status_code == 200, r.text
    assert near(47.0) == []
    assert near(47.01) == sorted([a, b])
    positions = _query(client, view, top_n=5)
    assert len(positions) == 1 and sorted(positions[0]["member_panorama_ids"]) == sorted([a, b])
    after = _query(client, view, lat=47.010009, lon=8.0, radius_m=0.5)
    assert [p["panorama_id"] for p in after] == [a]
    assert after[0]["heading_deg"] == pytest.approx((heading_before + 90) % 360, abs=0.01)
    assert after[0]["distance_m"] == pytest.approx(0.0, abs=0.01)


# --- failed panoramas: requeued by a re-upload or a retry -----------------------------------


def test_failed_panorama_is_requeued_by_uploading_it_again(client, process_queue):
    data = encode(synthetic_panorama(6))
    pano_id = upload(client, data).json()["id"]
    state = client.app.state
    image = state.image_store.path(_row(client, pano_id).image_path)
    image.unlink()  # lost from the data directory: the worker fails it for good
    process_queue()
    failed = client.get(f"/panoramas/{pano_id}").json()
    assert failed["status"] == "failed" and "missing" in failed["error"]

    again = upload(client, data)
    assert again.status_code == 202, again.text
    body = again.json()
    assert body["id"] == pano_id and body["already_existed"] is True and body["requeued"] is True
    assert body["status"] == "queued"
    assert image.is_file(), "the re-upload restores the missing image"
    row = _row(client, pano_id)
    assert (row.attempts, row.error) == (0, None)
    assert process_queue() == 1
    assert client.get(f"/panoramas/{pano_id}").json()["status"] == "ready"
    # A ready one uploaded again is left as it is.
    assert upload(client, data).json()["requeued"] is False


def test_retry_requeues_a_failed_panorama_and_only_a_failed_one(client, process_queue):
    pano_id = upload(client, synthetic_panorama(7)).json()["id"]
    with Session(client.app.state.engine) as session:
        session.execute(update(Panorama).where(Panorama.id == pano_id).values(
            status="failed", attempts=3, error="No space left on device"))
        session.commit()
    r = client.post(f"/panoramas/{pano_id}/retry")
    assert r.status_code == 202, r.text
    assert (r.json()["status"], r.json()["error"], r.json()["attempts"]) == ("queued", None, 0)
    conflict = client.post(f"/panoramas/{pano_id}/retry")
    assert conflict.status_code == 409 and "queued, not failed" in conflict.json()["detail"]
    assert process_queue() == 1
    assert client.get(f"/panoramas/{pano_id}").json()["status"] == "ready"
    assert client.post(f"/panoramas/{pano_id}/retry").status_code == 409
    assert client.post("/panoramas/999/retry").status_code == 404


# --- DELETE follows the committed DB state ----------------------------------------------------


def test_delete_whose_commit_fails_changes_nothing(client, process_queue, monkeypatch):
    rgb = synthetic_panorama(8)
    pano_id = upload(client, rgb).json()["id"]
    process_queue()
    state = client.app.state
    image = state.image_store.path(_row(client, pano_id).image_path)

    def refuse(self):
        raise OperationalError("COMMIT", {}, Exception("database or disk is full"))

    monkeypatch.setattr(Session, "commit", refuse)
    r = client.delete(f"/panoramas/{pano_id}")
    monkeypatch.undo()
    assert r.status_code == 503, r.text
    assert "still searchable" in r.json()["detail"]
    assert client.get(f"/panoramas/{pano_id}").status_code == 200
    assert pano_id in state.index
    assert image.is_file() and state.descriptor_store.exists(pano_id)
    view = render_perspective(rgb, 0.0, 0.0, 90.0, 128, 96)
    assert [p["panorama_id"] for p in _query(client, view)] == [pano_id]
    assert client.delete(f"/panoramas/{pano_id}").status_code == 204  # and later it works


def test_delete_whose_files_cannot_be_removed_is_done_and_reconciled(make_client, monkeypatch):
    from app.storage import ImageStore

    client = make_client(orphan_grace_s=0)
    pano_id = upload(client, synthetic_panorama(9)).json()["id"]
    state = client.app.state
    image = state.image_store.path(_row(client, pano_id).image_path)

    def read_only(self, relative):
        raise PermissionError(13, "Read-only file system")

    monkeypatch.setattr(ImageStore, "delete", read_only)
    r = client.delete(f"/panoramas/{pano_id}")
    monkeypatch.undo()
    assert r.status_code == 204, r.text
    assert _row(client, pano_id) is None and pano_id not in state.index
    assert image.is_file()  # left behind: the reconcile's job
    report = state.reconciler.run_now()
    assert report.images_removed == [image.relative_to(state.settings.data_dir).as_posix()]
    assert not image.exists()


# --- bounds both databases must refuse alike ------------------------------------------------


def test_external_id_with_control_characters_is_422_and_stores_nothing(client):
    for bad in ("a\x00b", "line\nbreak", "tab\there", "bell\x07"):
        r = upload(client, synthetic_panorama(10), external_id=bad)
        assert r.status_code == 422, (bad, r.text)
        assert "external_id" in r.json()["detail"] and "control characters" in r.json()["detail"]
    assert client.get("/panoramas").json()["total"] == 0
    settings = client.app.state.settings
    images = settings.images_dir
    assert not images.exists() or not [p for p in images.rglob("*") if p.is_file()]
    assert list(settings.uploads_tmp_dir.iterdir()) == [], "the staged upload is removed"
    assert upload(client, synthetic_panorama(10), external_id="ünïcødé 🌍 ok").status_code == 202


def test_list_offset_is_bounded(client):
    r = client.get("/panoramas", params={"offset": 2**63})
    assert r.status_code == 422 and "offset" in r.json()["detail"]
    assert client.get("/panoramas", params={"offset": 2**31 - 1}).json()["items"] == []


def test_view_width_is_bounded_by_its_setting(make_client):
    client = make_client(max_view_width_px=320)
    pano_id = upload(client, synthetic_panorama(11)).json()["id"]
    r = client.get(f"/panoramas/{pano_id}/view", params={"width": 640})
    assert r.status_code == 422 and "PANOLOC_MAX_VIEW_WIDTH_PX" in r.json()["detail"]
    ok = client.get(f"/panoramas/{pano_id}/view", params={"width": 320})
    assert ok.status_code == 200 and ok.headers["content-type"] == "image/jpeg"


def test_custom_aspect_tolerance_is_the_workers_too(make_client):
    """ONE 2:1 check: a panorama the upload accepts under PANOLOC_ASPECT_TOLERANCE is not
    failed later by the extraction's own check (it had its own default of 2 %)."""
    client = make_client(aspect_tolerance=0.05)
    wide = np.ascontiguousarray(synthetic_panorama(12)[:, :2 * PANO_HEIGHT_PX])
    wide = np.concatenate([wide, wide[:, :10]], axis=1)  # 266 x 128: 2.08:1
    pano_id = upload(client, wide).json()["id"]
    state = client.app.state
    run_worker_until_idle(state.settings, engine=state.engine, model=state.model)
    body = client.get(f"/panoramas/{pano_id}").json()
    assert body["status"] == "ready", body["error"]
