"""Bad input gets a clear 4xx with a readable ``detail``, never a 5xx, a crash or unbounded
memory; odd-but-valid images are accepted and converted.

Documented behaviour checked here: extra (unknown) form fields are IGNORED (the upload is
accepted), and a client filename is never used as a path (images are stored by SHA-256).
"""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.support import assert_error, open_client, run_worker_until_idle
from tests.support.images import (
    encode,
    image_in_mode,
    jpeg_ending_early,
    jpeg_with_orientation,
    pano_jpeg,
    photo_jpeg,
    png_bomb_header,
    textured_rgb,
)

PANO = pano_jpeg(seed=1)
PHOTO = photo_jpeg(seed=2)


def upload(client, data: bytes, filename: str = "pano.jpg", content_type: str = "image/jpeg",
           **fields):
    form = {"lat": "47.0", "lon": "8.0", **{k: str(v) for k, v in fields.items()}}
    return client.post("/panoramas", files={"image": (filename, data, content_type)}, data=form)


def query(client, data: bytes, filename: str = "photo.jpg", **fields):
    form = {k: str(v) for k, v in fields.items()}
    return client.post("/query", files={"image": (filename, data, "image/jpeg")}, data=form)


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _garbage_body(data: bytes) -> bytes:
    """A valid header followed by bytes that are not entropy-coded data."""
    return data[:600] + bytes(range(256)) * 20


_PNG = encode(Image.fromarray(textured_rgb(256, 128, seed=4)), "PNG")
_WEBP = encode(Image.fromarray(textured_rgb(256, 128, seed=5)), "WEBP", quality=80)

UNREADABLE = {
    "zero bytes": b"",
    "text named .jpg": b"this is not an image, just text\n" * 20,
    "truncated JPEG": _truncated(PANO),
    "JPEG header only": PANO[:300],
    "JPEG with garbage body": _garbage_body(PANO),
    "truncated PNG": _truncated(_PNG),
    "truncated WebP": _truncated(_WEBP),
    "WebP garbage": _WEBP[:40] + b"\x00" * 200,
    "GIF (unsupported format)": encode(Image.fromarray(textured_rgb(64, 32)), "GIF"),
    # Shorter than its header claims, with an end marker: no decoder error, grey rows.
    "JPEG whose header claims more rows": jpeg_ending_early(how="header claims more rows"),
    "JPEG cut, end marker appended": jpeg_ending_early(how="cut with an end marker"),
}


# --- unreadable uploads: 415 ----------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(UNREADABLE))
def test_unreadable_panorama_is_415(client, data_dir: Path, name: str) -> None:
    response = upload(client, UNREADABLE[name])
    detail = assert_error(response, 415)
    assert any(w in detail.lower() for w in ("image", "jpeg", "png", "webp", "empty")), detail
    # Nothing recorded, nothing left in the upload staging directory.
    listing = client.get("/panoramas").json()
    assert listing["total"] == 0
    assert list((data_dir / "tmp").glob("*")) == []


@pytest.mark.parametrize("name", ["zero bytes", "text named .jpg", "truncated JPEG",
                                  "JPEG with garbage body", "truncated PNG", "WebP garbage"])
def test_unreadable_query_is_415(client, name: str) -> None:
    assert_error(query(client, UNREADABLE[name]), 415)


# --- decompression bomb: refused by its header, fast and small ----------------------------------


@pytest.mark.parametrize("endpoint", ["/panoramas", "/query"])
def test_decompression_bomb_refused_by_header(client, endpoint: str) -> None:
    bomb = png_bomb_header(40_000, 20_000)  # 800 Mpx claimed, 2.4 GB if decoded
    assert len(bomb) < 10_000
    tracemalloc.start()
    started = time.perf_counter()
    try:
        if endpoint == "/panoramas":
            response = upload(client, bomb, filename="bomb.png", content_type="image/png")
        else:
            response = client.post("/query", files={"image": ("bomb.png", bomb, "image/png")})
        elapsed_s = time.perf_counter() - started
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"bomb on {endpoint}: {response.status_code} in {elapsed_s * 1000:.0f} ms, "
          f"traced peak {peak_bytes / 2**20:.1f} MiB")
    detail = assert_error(response, 413)
    assert "40000x20000" in detail and "PANOLOC_MAX_" in detail, detail
    assert elapsed_s < 3.0, f"took {elapsed_s:.2f} s: the image was decoded?"
    assert peak_bytes < 50 * 1024 * 1024, f"peak {peak_bytes / 2**20:.1f} MiB"


def test_query_over_pixel_limit_is_413(make_settings) -> None:
    settings = make_settings(max_query_pixels=100 * 100)
    with open_client(settings) as client:
        detail = assert_error(query(client, photo_jpeg(width=200, height=150)), 413)
    assert "PANOLOC_MAX_QUERY_PIXELS" in detail


def test_panorama_over_pixel_limit_is_413(make_settings) -> None:
    settings = make_settings(max_panorama_pixels=200 * 100)
    with open_client(settings) as client:
        detail = assert_error(upload(client, PANO), 413)  # 256 x 128
    assert "PANOLOC_MAX_PANORAMA_PIXELS" in detail


@pytest.mark.parametrize("endpoint", ["/panoramas", "/query"])
@pytest.mark.parametrize("how", ["declared length far over", "just over the limit", "chunked"])
def test_upload_over_max_upload_bytes_is_413(make_settings, data_dir: Path, endpoint: str,
                                             how: str) -> None:
    """Refused by Content-Length before reading, by the staging copy when only the file
    part is over, and by counting streamed bytes when no length is declared."""
    from tests.support import multipart_body

    limit = 100_000
    settings = make_settings(max_upload_bytes=limit)
    # A valid image padded past the limit (JPEG decoders ignore bytes after the end marker).
    extra = 2 * limit if how == "declared length far over" else limit - len(PANO) + 5_000
    data = PANO + b"\x00" * extra
    fields = {"lat": "47.0", "lon": "8.0"} if endpoint == "/panoramas" else {}
    body, content_type = multipart_body(fields, "image", "big.jpg", data)
    with open_client(settings) as client:
        if how == "chunked":
            def chunks():
                for start in range(0, len(body), 16 * 1024):
                    yield body[start:start + 16 * 1024]

            content = chunks()
        else:
            content = body
        response = client.post(endpoint, content=content, headers={"Content-Type": content_type})
        detail = assert_error(response, 413)
        assert "PANOLOC_MAX_UPLOAD_BYTES" in detail and str(limit) in detail, detail
        assert client.get("/panoramas").json()["total"] == 0
    assert [p for p in (data_dir / "tmp").glob("*")] == []


def test_upload_limits_have_safe_defaults() -> None:
    from app.core.config import Settings

    defaults = Settings.model_fields
    assert 0 < defaults["max_upload_bytes"].default <= 200 * 1024 * 1024
    assert 0 < defaults["max_panorama_pixels"].default <= 16384 * 8192
    assert 0 < defaults["max_query_pixels"].default <= 100_000_000


# --- geometry ---------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(256, 256), (300, 128), (128, 256), (250, 128)])
def test_panorama_not_2_to_1_is_422(client, size) -> None:
    data = encode(Image.fromarray(textured_rgb(*size)), "JPEG", quality=90)
    detail = assert_error(upload(client, data), 422)
    assert "2:1" in detail and f"{size[0]}x{size[1]}" in detail, detail


def test_panorama_within_aspect_tolerance_is_accepted(client) -> None:
    data = encode(Image.fromarray(textured_rgb(258, 128)), "JPEG", quality=90)  # 2.016:1
    assert upload(client, data).status_code == 202


@pytest.mark.parametrize("size", [(2, 1), (20, 10), (126, 63)])
def test_tiny_panorama_is_422_naming_the_minimum(client, size) -> None:
    data = encode(Image.fromarray(textured_rgb(*size)), "PNG")
    detail = assert_error(upload(client, data, filename="tiny.png", content_type="image/png"), 422)
    assert "too small" in detail and "PANOLOC_MIN_PANORAMA_HEIGHT_PX" in detail, detail
    assert f"{size[0]}x{size[1]}" in detail


def test_minimum_panorama_size_is_a_setting(make_settings) -> None:
    with open_client(make_settings(min_panorama_height_px=200)) as client:
        detail = assert_error(upload(client, PANO), 422)  # 256 x 128
    assert "at least 400x200" in detail
    with open_client(make_settings(min_panorama_height_px=64)) as client:
        small = encode(Image.fromarray(textured_rgb(128, 64)), "PNG")
        assert upload(client, small, filename="p.png", content_type="image/png").status_code == 202


@pytest.mark.parametrize("orientation", [6, 8])
def test_exif_rotated_panorama_is_checked_upright(client, settings, orientation: int) -> None:
    """A panorama stored 1:2 that its EXIF orientation turns to 2:1 is accepted (and
    extracted), one stored 2:1 that it turns to 1:2 is refused at once: the worker decodes
    them upright, so the upload must judge them upright too."""
    stored_portrait = jpeg_with_orientation(textured_rgb(128, 256, seed=orientation), orientation)
    response = upload(client, stored_portrait)
    assert response.status_code == 202, response.text
    run_worker_until_idle(settings)
    body = client.get(response.json()["status_url"]).json()
    assert body["status"] == "ready", body["error"]
    assert (body["width_px"], body["height_px"]) == (256, 128)

    stored_landscape = jpeg_with_orientation(textured_rgb(256, 128, seed=9), orientation)
    detail = assert_error(upload(client, stored_landscape), 422)
    assert "2:1" in detail and "128x256" in detail, detail


# --- fields -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fields, field_name",
    [
        ({"lat": "abc"}, "lat"),
        ({"lat": "91"}, "lat"),
        ({"lat": "-90.5"}, "lat"),
        ({"lat": "nan"}, "lat"),
        ({"lon": "180.01"}, "lon"),
        ({"lon": "east"}, "lon"),
        ({"lon": "inf"}, "lon"),
        ({"heading_deg": "north"}, "heading_deg"),
        ({"heading_deg": "inf"}, "heading_deg"),
        ({"captured_at": "yesterday"}, "captured_at"),
        ({"captured_at": "2021-13-45"}, "captured_at"),
        ({"external_id": "x" * 5000}, "external_id"),
        ({"external_id": "nul\x00byte"}, "external_id"),
        # Plain decimal numbers only: Python's float() reads "1_0" as 10.
        ({"lat": "1_0"}, "lat"),
        ({"lon": "8_0"}, "lon"),
        ({"heading_deg": "9_0"}, "heading_deg"),
        ({"lat": "0x10"}, "lat"),
        ({"lat": "4 7"}, "lat"),
    ],
)
def test_bad_panorama_fields_are_422(client, fields, field_name) -> None:
    detail = assert_error(upload(client, PANO, **fields), 422)
    assert field_name in detail, detail
    assert client.get("/panoramas").json()["total"] == 0


@pytest.mark.parametrize("missing", ["image", "lat", "lon"])
def test_missing_panorama_fields_are_422(client, missing: str) -> None:
    form = {"lat": "47.0", "lon": "8.0"}
    files = {"image": ("pano.jpg", PANO, "image/jpeg")}
    if missing == "image":
        files = None
    else:
        form.pop(missing)
    response = client.post("/panoramas", data=form, files=files)
    detail = assert_error(response, 422)
    assert missing in detail and "required" in detail, detail


def test_panorama_as_non_multipart_body_is_422(client) -> None:
    response = client.post("/panoramas", json={"lat": 1, "lon": 2})
    assert_error(response, 422)


@pytest.mark.parametrize(
    "fields, field_name",
    [
        ({"top_n": "0"}, "top_n"),
        ({"top_n": "101"}, "top_n"),
        ({"top_n": "five"}, "top_n"),
        ({"top_n": "2.5"}, "top_n"),
        ({"fov_deg": "5"}, "fov_deg"),
        ({"fov_deg": "200"}, "fov_deg"),
        ({"fov_deg": "wide"}, "fov_deg"),
        ({"fov_deg": "nan"}, "fov_deg"),
        ({"lat": "95", "lon": "8", "radius_m": "100"}, "lat"),
        ({"lat": "47", "lon": "-181", "radius_m": "100"}, "lon"),
        ({"lat": "47", "lon": "8", "radius_m": "-5"}, "radius_m"),
        ({"lat": "47", "lon": "8", "radius_m": "0"}, "radius_m"),
        ({"lat": "47", "lon": "8"}, "radius_m"),  # a partial GPS prior
        ({"top_n": "1_0"}, "top_n"),
        ({"fov_deg": "6_0"}, "fov_deg"),
        ({"lat": "4_7", "lon": "8", "radius_m": "100"}, "lat"),
        ({"lat": "47", "lon": "8", "radius_m": "1_00"}, "radius_m"),
    ],
)
def test_bad_query_fields_are_422(client, fields, field_name) -> None:
    detail = assert_error(query(client, PHOTO, **fields), 422)
    assert field_name in detail, detail


def test_missing_query_image_is_422(client) -> None:
    detail = assert_error(client.post("/query", data={"top_n": "3"}), 422)
    assert "image" in detail


@pytest.mark.parametrize(
    "path, params",
    [
        ("/panoramas", {"limit": "0"}),
        ("/panoramas", {"limit": "many"}),
        ("/panoramas", {"offset": "-1"}),
        ("/panoramas", {"status": "done"}),
        ("/panoramas/0", {}),
        ("/panoramas/abc", {}),
        ("/panoramas/1/view", {"fov_deg": "1"}),
        ("/panoramas/1/view", {"width": "100000"}),
        ("/panoramas/1/view", {"pitch_deg": "91"}),
        ("/panoramas/1/view", {"heading_deg": "nan"}),
        ("/panoramas", {"limit": "1_0"}),
        ("/panoramas", {"offset": "1_0"}),
        ("/panoramas", {"offset": str(2**63)}),
        ("/panoramas/1/view", {"width": "6_40"}),
        ("/panoramas/1/view", {"heading_deg": "9_0"}),
    ],
)
def test_bad_query_parameters_are_422(client, path, params) -> None:
    assert_error(client.get(path, params=params), 422)


def test_unknown_panorama_is_404(client) -> None:
    for response in (client.get("/panoramas/999"), client.delete("/panoramas/999"),
                     client.get("/panoramas/999/view")):
        detail = assert_error(response, 404)
        assert "999" in detail


def test_plain_decimal_numbers_are_accepted(client) -> None:
    response = upload(client, PANO, lat=" -47.25 ", lon="8", heading_deg="1e-05")
    assert response.status_code == 202, response.text
    body = client.get(response.json()["status_url"]).json()
    assert (body["lat"], body["lon"], body["heading_deg"]) == (-47.25, 8.0, 1e-05)
    assert query(client, PHOTO, top_n="+3", fov_deg="60.").status_code == 200


@pytest.mark.parametrize("endpoint", ["/panoramas", "/query"])
@pytest.mark.parametrize("repeated", ["image", "lat"])
def test_a_field_sent_twice_is_422_not_last_wins(client, endpoint: str, repeated: str) -> None:
    boundary = "twice-7f3a"
    parts = [("lat", None, b"47.0"), ("lon", None, b"8.0"),
             ("image", "a.jpg", PANO if endpoint == "/panoramas" else PHOTO)]
    if endpoint == "/query":
        parts.append(("radius_m", None, b"100"))
    parts.append(("image", "b.jpg", pano_jpeg(seed=77)) if repeated == "image"
                 else ("lat", None, b"10.0"))
    body = b""
    for name, filename, content in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        head = f"--{boundary}\r\nContent-Disposition: {disposition}\r\n"
        if filename:
            head += "Content-Type: image/jpeg\r\n"
        body += head.encode() + b"\r\n" + content + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    response = client.post(endpoint, content=body,
                           headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    detail = assert_error(response, 422)
    assert f"{repeated} was sent more than once" in detail, detail
    assert client.get("/panoramas").json()["total"] == 0


def test_extra_fields_are_ignored(client) -> None:
    response = upload(client, PANO, color="blue", status="ready", id="7", sha256="0" * 64)
    assert response.status_code == 202, response.text
    body = client.get(response.json()["status_url"]).json()
    assert body["status"] == "queued"  # not "ready" as the extra field asked
    assert body["sha256"] != "0" * 64
    assert query(client, PHOTO, colour="red", model="vgg16").status_code == 200


# --- filenames are never paths --------------------------------------------------------------


@pytest.mark.parametrize(
    "filename",
    ["../../etc/passwd.jpg", "../../../../../../tmp/evil.jpg", "/etc/passwd.jpg",
     "..\\..\\windows\\win.ini.jpg", "пано 🌍 ünïcødé.jpg", "a\x00b.jpg", "x" * 300 + ".jpg"],
)
def test_filenames_are_never_used_as_paths(client, settings, data_dir: Path, filename: str) -> None:
    tmp_root = data_dir.parents[2]
    before = {p for p in tmp_root.rglob("*") if p.is_file()}
    response = upload(client, pano_jpeg(seed=hash(filename) % 1000), filename=filename)
    assert response.status_code == 202, response.text
    after = {p for p in tmp_root.rglob("*") if p.is_file()}
    new_files = after - before
    assert new_files, "the upload was stored somewhere"
    for path in new_files:
        assert path.resolve().is_relative_to(data_dir.resolve()), f"written outside: {path}"
        assert "passwd" not in path.name and "evil" not in path.name and "win.ini" not in path.name
    sha = response.json()["sha256"]
    stored = list((data_dir / "images").rglob(f"{sha}.*"))
    assert len(stored) == 1 and stored[0].name == f"{sha}.jpg"
    assert not Path("/etc/passwd.jpg").exists() and not Path("/tmp/evil.jpg").exists()


# --- odd but valid images: accepted and converted ---------------------------------------------


@pytest.mark.parametrize("mode", ["CMYK", "L", "I;16", "RGB16", "RGBA", "LA", "P", "WEBP-RGBA"])
def test_unusual_modes_are_accepted_and_indexed(client, settings, mode: str) -> None:
    data, suffix = image_in_mode(mode, 256, 128, seed=7)
    content_type = {".jpg": "image/jpeg", ".png": "image/png", ".webp": "image/webp"}[suffix]
    response = upload(client, data, filename=f"pano{suffix}", content_type=content_type)
    assert response.status_code == 202, response.text
    run_worker_until_idle(settings)
    body = client.get(response.json()["status_url"]).json()
    assert body["status"] == "ready", body
    assert (body["width_px"], body["height_px"]) == (256, 128)
    # The query path converts the same modes (a small photo in that mode).
    photo, suffix = image_in_mode(mode, 160, 120, seed=8)
    response = client.post("/query", files={"image": (f"q{suffix}", photo, content_type)})
    assert response.status_code == 200, response.text


def _png_with_orientation(rgb: np.ndarray, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(Image.fromarray(rgb), "PNG", exif=exif.tobytes())


def test_exif_rotated_query_is_turned_upright(client, settings) -> None:
    for seed in (11, 12, 13):
        assert upload(client, pano_jpeg(seed=seed), lat=47 + seed * 1e-3).status_code == 202
    run_worker_until_idle(settings)
    from app.main import refresh_index

    refresh_index(client.app)
    upright = textured_rgb(120, 160, seed=21)  # portrait, 120 wide x 160 tall
    # Orientation 6 = "rotate 90 degrees clockwise to display": store it turned the other way.
    stored = np.ascontiguousarray(np.rot90(upright, k=1))  # 160 wide x 120 tall, CCW
    lossless_upright = encode(Image.fromarray(upright), "PNG")
    rotated = _png_with_orientation(stored, 6)
    ignored = encode(Image.fromarray(stored), "PNG")

    def top(data: bytes) -> dict:
        response = client.post("/query", files={"image": ("q.png", data, "image/png")},
                               data={"top_n": "3", "fov_deg": "60"})
        assert response.status_code == 200, response.text
        return response.json()

    a, b, c = top(lossless_upright), top(rotated), top(ignored)
    assert a["results"], a
    assert [r["panorama_id"] for r in a["results"]] == [r["panorama_id"] for r in b["results"]]
    for ra, rb in zip(a["results"], b["results"]):
        assert abs(ra["score"] - rb["score"]) < 1e-4
        assert abs(ra["heading_deg"] - rb["heading_deg"]) < 1e-3
    # And the orientation really mattered: without it the photo is a different image.
    assert any(abs(ra["score"] - rc["score"]) > 1e-4 for ra, rc in zip(a["results"], c["results"]))


def test_exif_rotated_jpeg_query_is_accepted(client) -> None:
    for orientation in (3, 6, 8):
        data = jpeg_with_orientation(textured_rgb(160, 120, seed=orientation), orientation)
        assert query(client, data).status_code == 200


def test_empty_database_query_gives_empty_results(client) -> None:
    response = query(client, PHOTO)
    assert response.status_code == 200, response.text
    assert response.json()["results"] == []
