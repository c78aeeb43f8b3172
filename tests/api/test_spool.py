"""Uploads are spooled into the service's own directory (`app.api.spool`), and a full one is a
503 that says so, logged, and seen by ``/readyz`` (issue 21, item 5)."""

from __future__ import annotations

import errno
import logging
import tempfile

import numpy as np
import pytest

from tests.support import assert_error
from tests.support.images import encode

#: Starlette keeps an uploaded file in memory up to 1 MB, then spools it to disk.
SPOOL_MAX_BYTES = 1024 * 1024


def _big_panorama_png() -> bytes:
    """A 2:1 PNG over the 1 MB that Starlette keeps in memory (noise does not compress)."""
    rgb = np.random.default_rng(0).integers(0, 256, (512, 1024, 3), dtype=np.uint8)
    data = encode(rgb, "PNG")
    assert len(data) > 1.2 * SPOOL_MAX_BYTES
    return data


def _upload(client, data: bytes):
    return client.post("/panoramas", files={"image": ("big.png", data, "image/png")},
                       data={"lat": "47.0", "lon": "8.0"})


@pytest.fixture
def full_system_temp_dir(tmp_path, monkeypatch):
    """The system temp dir unusable (a file where the folder should be): what a full /tmp
    does to a temporary file made there."""
    blocked = tmp_path / "system-tmp"
    blocked.write_bytes(b"not a folder")
    monkeypatch.setattr(tempfile, "tempdir", str(blocked))
    return blocked


def test_uploads_over_1_mb_spool_into_the_data_dir_not_the_system_temp_dir(
    make_client, full_system_temp_dir
):
    client = make_client()
    response = _upload(client, _big_panorama_png())
    assert response.status_code == 202, response.text
    photo = np.random.default_rng(1).integers(0, 256, (768, 1024, 3), dtype=np.uint8)
    photo_png = encode(photo, "PNG")
    assert len(photo_png) > SPOOL_MAX_BYTES
    response = client.post("/query", files={"image": ("q.png", photo_png, "image/png")},
                           data={"fov_deg": "90"})
    assert response.status_code == 200, response.text


class _DiskFullFile:
    """A temporary file on a full disk: every write fails with ENOSPC."""

    def __init__(self, real):
        self.real = real

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_a_full_spool_dir_is_a_503_with_the_reason_logged_and_seen_by_readyz(
    make_client, tmp_path, monkeypatch, caplog
):
    spool_dir = tmp_path / "spool"
    client = make_client(upload_spool_dir=spool_dir)
    made_in = []
    real_temporary_file = tempfile.TemporaryFile

    def temporary_file_on_a_full_disk(*args, **kwargs):
        made_in.append(kwargs.get("dir"))
        return _DiskFullFile(real_temporary_file(*args, **kwargs))

    monkeypatch.setattr(tempfile, "TemporaryFile", temporary_file_on_a_full_disk)
    caplog.set_level(logging.WARNING)
    for path in ("/panoramas", "/query"):
        response = client.post(path, files={"image": ("big.png", _big_panorama_png(), "image/png")},
                               data={"lat": "47.0", "lon": "8.0"} if path == "/panoramas" else {})
        detail = assert_error(response, 503)
        assert "spooled" in detail and "No space left on device" in detail, detail
        assert "PANOLOC_UPLOAD_SPOOL_DIR" in detail
        assert str(tmp_path) not in response.text, "no server path in the answer"
    assert made_in and all(str(d) == str(spool_dir) for d in made_in)
    logged = [r.getMessage() for r in caplog.records if r.name == "app.api.spool"]
    assert logged and str(spool_dir) in logged[0], "the log names the directory"

    # /readyz checks the spool directory when it is not the data directory's tmp/.
    monkeypatch.undo()
    from app.services import storage_check

    monkeypatch.setattr(storage_check, "CACHE_S", 0.0)
    spool_dir.rmdir()
    spool_dir.write_bytes(b"a file where the spool folder should be")
    client.app.state.readiness.check_now()
    response = client.get("/readyz")
    assert response.status_code == 503, response.text
    assert response.json()["checks"]["upload_spool"].startswith("storage not writable")
    assert str(tmp_path) not in response.text
