"""The HTTP client of a running service (`app.client`): upload with metadata, then wait until
ready, failed or gone; against a real server on 127.0.0.1."""

from __future__ import annotations

from app.client import PanoramaOutcome, connect, error_detail, upload_panorama, wait_until_settled
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)
from tests.support.images import encode, synthetic_panorama


def test_upload_then_wait_until_ready_or_gone(live_server, tmp_path):
    api = live_server(with_worker=True)
    image = tmp_path / "pano.jpg"
    image.write_bytes(encode(synthetic_panorama(1)))
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    with connect(api + "/") as client:
        # Empty and None fields are left out, not sent as "" (which the service would refuse).
        first = upload_panorama(client, image, {"lat": 47.0, "lon": 8.0, "heading_deg": None,
                                                "external_id": ""})
        again = upload_panorama(client, image, {"lat": 47.0, "lon": 8.0})
        refused = upload_panorama(client, bad, {"lat": 47.0, "lon": 8.0})
        assert (first.status_code, again.status_code, refused.status_code) == (202, 200, 415)
        assert "image" in error_detail(refused).lower()
        pid = first.json()["id"]
        assert again.json()["id"] == pid
        outcomes = wait_until_settled(client, [pid, pid, 999_999], timeout_s=60, poll_s=0.1)
    sha256 = first.json()["sha256"]
    assert outcomes == {pid: PanoramaOutcome("ready", sha256=sha256),
                        999_999: PanoramaOutcome("deleted")}
    assert client.is_closed


def test_wait_gives_up_after_its_timeout(live_server, tmp_path):
    api = live_server(with_worker=False)  # nobody processes the queue
    image = tmp_path / "pano.jpg"
    image.write_bytes(encode(synthetic_panorama(2)))
    with connect(api) as client:
        pid = upload_panorama(client, image, {"lat": 47.0, "lon": 8.0}).json()["id"]
        outcomes = wait_until_settled(client, [pid], timeout_s=0.3, poll_s=0.1)
    assert outcomes == {pid: PanoramaOutcome("pending")}
