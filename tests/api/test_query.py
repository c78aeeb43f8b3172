"""``POST /query``: the right panorama first with the right heading; positions; GPS prior;
empty DB; error paths."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.vision.projection import render_perspective
from tests.support import upload
from tests.support.images import encode, synthetic_panorama


def query(client, rgb_or_bytes, headers=None, **fields):
    data = rgb_or_bytes if isinstance(rgb_or_bytes, bytes) else encode(rgb_or_bytes)
    form = {k: str(v) for k, v in fields.items() if v is not None}
    return client.post("/query", data=form, files={"image": ("q.jpg", data, "image/jpeg")},
                       headers=headers or {})


def heading_error_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


#: The tiny random test backbone needs a 16-cell wide map (256 px high panoramas) to tell
#: the synthetic panoramas apart reliably; 128 px (8 cells) is too coarse for ranking.
QUERY_PANO_H = 256


@pytest.fixture
def client(make_client):
    return make_client(pano_height_px=QUERY_PANO_H)


@pytest.fixture
def three_panoramas(client, process_queue):
    """Three different synthetic panoramas 100 m apart, ready and indexed."""
    panos = {}
    for i in range(3):
        rgb = synthetic_panorama(100 + i, QUERY_PANO_H)
        r = upload(client, rgb, lat=47.0, lon=8.0 + 0.0013 * i, heading_deg=40.0 * i)
        assert r.status_code == 202, r.text
        panos[r.json()["id"]] = (rgb, 40.0 * i)
    assert process_queue() == 3
    return panos


def test_empty_database_gives_empty_results(client):
    r = query(client, synthetic_panorama(1)[:, :128])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["results"] == []
    assert body["n_panoramas"] == 0
    assert body["best_match_above_background"] is None and body["note"] is None
    assert {"decode", "cnn", "search", "total"} <= set(body["timings_ms"])


def test_view_of_one_panorama_finds_it_first_with_its_heading(client, three_panoramas):
    target_id = list(three_panoramas)[1]
    rgb, pano_heading = three_panoramas[target_id]
    yaw = 37.0
    view = render_perspective(rgb, yaw, 0.0, 90.0, 192, 144)
    r = query(client, view, fov_deg=90, top_n=3)
    assert r.status_code == 200, r.text
    body = r.json()
    results = body["results"]
    assert [res["panorama_id"] for res in results][0] == target_id
    assert len(results) == 3  # three distinct positions
    best = results[0]
    assert set(best) >= {"panorama_id", "lat", "lon", "score", "heading_deg", "fov_deg",
                         "confidence", "heading_margin", "view_url", "member_panorama_ids"}
    assert all(0.0 <= res["confidence"] <= 1.0 for res in results)
    # Compass heading = the panorama's heading (40 deg here) + the view's yaw.
    assert best["heading_deg"] == pytest.approx((pano_heading + best["yaw_deg"]) % 360, abs=0.02)
    # (Heading ACCURACY is not asserted with the random tiny-test backbone: see the real-data
    # test below.)
    assert best["fov_deg"] == 90.0
    assert best["member_panorama_ids"] == [target_id]
    assert results[0]["score"] >= results[1]["score"] >= results[2]["score"]
    assert body["fov_source"] == "request"
    # Whether the best match beats the background, and the note exactly when it does not.
    assert isinstance(body["best_match_above_background"], bool)
    assert (body["note"] is None) == body["best_match_above_background"]
    assert body["model"].startswith("tiny-test")
    assert {"decode", "cnn", "search", "total"} <= set(body["timings_ms"])
    # The view URL renders.
    view_r = client.get(best["view_url"])
    assert view_r.status_code == 200 and view_r.headers["content-type"] == "image/jpeg"


def test_geometric_verification_gives_the_fitted_heading_and_its_timing(
    client, process_queue, monkeypatch
):
    """Panoramas with SIFT texture (ingested with local features): a view of one is verified
    against it, so its heading is the fitted one (a fraction of a degree; the tiny CNN's
    windows are 22.5° apart), and the response times the stage."""
    from dataclasses import replace

    from tests.vision.local.test_geometry import textured_panorama

    ids = {}
    for i, seed in enumerate((1, 2, 3)):
        rgb = textured_panorama(seed)  # 1152 x 576, the local features' detection size
        r = upload(client, rgb, lat=47.0, lon=8.0 + 0.0013 * i, heading_deg=30.0)
        assert r.status_code == 202, r.text
        ids[r.json()["id"]] = rgb
    assert process_queue() == 3
    target = list(ids)[1]
    yaw = 37.0
    view = render_perspective(ids[target], yaw, 3.0, 80.0, 640, 480)
    r = query(client, view, fov_deg=80, top_n=3)
    assert r.status_code == 200, r.text
    body = r.json()
    best = body["results"][0]
    assert best["panorama_id"] == target
    assert heading_error_deg(best["heading_deg"], 30.0 + yaw) < 0.5, best
    assert best["yaw_deg"] == pytest.approx(yaw, abs=0.5)
    assert best["score"] > 1.0  # a verified result scores above every cosine
    timings = body["timings_ms"]
    assert timings["verify"] > 0 and timings["total"] >= timings["verify"]
    # Off: no verification time, and the heading is the ranking's own (the window grid's).
    state = client.app.state
    monkeypatch.setattr(state.model, "rank_options",
                        replace(state.model.rank_options, geometric_verification=False))
    off = query(client, view, fov_deg=80, top_n=3).json()
    assert off["timings_ms"]["verify"] is None
    assert off["results"][0]["score"] <= 1.0


REAL_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cc0-panoramas"


@pytest.mark.slow
@pytest.mark.skipif(not (REAL_DATA / "manifest.csv").is_file(),
                    reason=f"shared panoramas not found at {REAL_DATA}")
def test_real_panoramas_with_the_real_model(make_client, tmp_path):
    """EfficientNet-Lite0 (bundled weights) on 3 real panoramas: views rendered from each
    find it first; the heading is within 10 deg for most of them."""
    from app.main import refresh_index
    from workers.ingest import Worker

    client = make_client(backbone="efficientnet-lite0", pano_height_px=512)
    files = ["ph_potsdamer_platz.jpg", "ph_spree_bank.jpg", "ph_venice_sunset.jpg"]
    ids = {}
    for i, name in enumerate(files):
        r = upload(client, (REAL_DATA / name).read_bytes(), lat=47.0, lon=8.0 + 0.0013 * i,
                   heading_deg=25.0)
        assert r.status_code == 202, r.text
        ids[r.json()["id"]] = np.asarray(Image.open(REAL_DATA / name).convert("RGB"))
    state = client.app.state
    Worker(state.settings, engine=state.engine, model=state.model).run_until_empty()
    refresh_index(client.app)
    errors = []
    for pano_id, rgb in ids.items():
        for yaw in (37.0, -120.0):
            view = render_perspective(rgb, yaw, 0.0, 80.0, 320, 240)
            r = query(client, view, fov_deg=80, top_n=3)
            best = r.json()["results"][0]
            assert best["panorama_id"] == pano_id, (pano_id, yaw, r.json())
            errors.append(heading_error_deg(best["heading_deg"], 25.0 + yaw))
    assert sorted(errors)[len(errors) // 2] < 10.0, errors


def test_without_fov_the_default_is_used(client, three_panoramas):
    target_id = list(three_panoramas)[0]
    rgb, _ = three_panoramas[target_id]
    r = query(client, render_perspective(rgb, -120.0, 0.0, 90.0, 192, 144))
    assert r.status_code == 200
    assert r.json()["fov_source"] == "default" and r.json()["fov_deg"] == 90.0
    assert r.json()["results"][0]["panorama_id"] == target_id


def test_a_known_fov_searches_only_that_fovs_windows(client, three_panoramas, monkeypatch):
    from dataclasses import replace

    state = client.app.state
    seen = []
    search = state.index.search

    def spy(*args, **kwargs):
        seen.append(kwargs.get("fov_deg"))
        return search(*args, **kwargs)

    monkeypatch.setattr(state.index, "search", spy)
    target_id = list(three_panoramas)[2]
    view = render_perspective(three_panoramas[target_id][0], 20.0, 0.0, 90.0, 192, 144)
    r = query(client, view, fov_deg=80)
    assert r.status_code == 200 and r.json()["fov_source"] == "request"
    assert seen and set(seen) == {80.0}
    seen.clear()
    assert query(client, view).json()["fov_source"] == "default"
    assert seen and set(seen) == {None}  # unknown FOV: every FOV's windows
    seen.clear()
    monkeypatch.setattr(state.model, "rank_options",
                        replace(state.model.rank_options, match_query_fov=False))
    r = query(client, view, fov_deg=80)
    assert r.status_code == 200 and r.json()["results"][0]["panorama_id"] == target_id
    assert seen and set(seen) == {None}  # the ranking scores every FOV: so does the search


def test_gps_prior_restricts_candidates(client, three_panoramas):
    ids = list(three_panoramas)
    rgb, _ = three_panoramas[ids[2]]
    view = render_perspective(rgb, 10.0, 0.0, 90.0, 192, 144)
    # Around panorama 0 with 50 m: only it is a candidate, though the view shows panorama 2.
    r = query(client, view, fov_deg=90, lat=47.0, lon=8.0, radius_m=50)
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [res["panorama_id"] for res in results] == [ids[0]]
    assert results[0]["distance_m"] == pytest.approx(0.0, abs=0.01)
    # Nobody within 10 m of a far point: empty, not an error.
    far = query(client, view, lat=10.0, lon=10.0, radius_m=10)
    assert far.status_code == 200 and far.json()["results"] == []


def test_panoramas_closer_than_merge_distance_are_one_position(client, process_queue):
    base = synthetic_panorama(200, QUERY_PANO_H)
    # Two captures of one spot 1 m apart (the second slightly changed) + one far away.
    other_year = np.clip(base.astype(int) + 12, 0, 255).astype(np.uint8)
    a = upload(client, base, lat=47.0, lon=8.0).json()["id"]
    b = upload(client, other_year, lat=47.000009, lon=8.0).json()["id"]
    c = upload(client, synthetic_panorama(201, QUERY_PANO_H), lat=47.001, lon=8.0).json()["id"]
    process_queue()
    r = query(client, render_perspective(base, 50.0, 0.0, 90.0, 192, 144), fov_deg=90, top_n=5)
    results = r.json()["results"]
    assert len(results) == 2
    assert results[0]["panorama_id"] in (a, b)
    assert sorted(results[0]["member_panorama_ids"]) == sorted([a, b])
    assert results[0]["member_panorama_ids"][0] == results[0]["panorama_id"]
    assert results[1]["member_panorama_ids"] == [c]


def _every_ranking_stage_on() -> dict:
    """Every ranking stage's switch that is a setting, on (rendered blending at 0.5)."""
    from dataclasses import fields

    from app.core.config import Settings
    from app.vision.ranking.candidates import RankOptions

    switches = {f.name: True for f in fields(RankOptions)
                if f.type in ("bool", bool) and f.name in Settings.model_fields}
    return {**switches, "rerank_blend": 0.5, "heading_verify_results": 2}


def test_score_never_rises_down_the_answer_with_every_stage_on(make_client):
    on = _every_ranking_stage_on()
    assert {"spatial_rescoring", "heading_verify", "neighbour_fusion"} <= set(on)
    client = make_client(pano_height_px=QUERY_PANO_H, rerank_k=3, **on)
    from app.main import refresh_index
    from tests.support import run_worker_until_idle

    base = synthetic_panorama(300, QUERY_PANO_H)
    images = [base, np.clip(base.astype(int) + 10, 0, 255).astype(np.uint8),
              np.clip(base.astype(int) - 10, 0, 255).astype(np.uint8)]
    images += [synthetic_panorama(301 + i, QUERY_PANO_H) for i in range(3)]
    # Three captures of one place 10 m apart (neighbours, not merged), three far apart.
    lons = [8.0, 8.00013, 8.00026, 8.01, 8.02, 8.03]
    for rgb, lon in zip(images, lons):
        assert upload(client, rgb, lat=47.0, lon=lon).status_code == 202
    state = client.app.state
    run_worker_until_idle(state.settings, worker_id="w", engine=state.engine, model=state.model)
    refresh_index(client.app)
    for rgb, yaw, pitch in ((base, 30.0, 0.0), (images[4], -80.0, 8.0), (images[5], 160.0, -8.0)):
        r = query(client, render_perspective(rgb, yaw, pitch, 90.0, 192, 144), fov_deg=90, top_n=6)
        assert r.status_code == 200, r.text
        results = r.json()["results"]
        assert len(results) == 6
        scores = [res["score"] for res in results]
        assert scores == sorted(scores, reverse=True), scores
        assert all(-1.0 <= s <= 2.0 for s in scores)
        assert all(0.0 <= res["confidence"] <= 1.0 and "heading_margin" in res for res in results)


def test_top_n_limits_positions(client, three_panoramas):
    rgb, _ = next(iter(three_panoramas.values()))
    r = query(client, render_perspective(rgb, 0.0, 0.0, 90.0, 192, 144), top_n=1)
    assert r.status_code == 200 and len(r.json()["results"]) == 1


def test_new_panorama_searchable_within_2_s_and_deleted_one_gone_at_once(client):
    """The background refresh thread (index_refresh_s=0.2 here) picks up a ready panorama."""
    import time

    from workers.ingest import Worker

    rgb = synthetic_panorama(300, QUERY_PANO_H)
    pano_id = upload(client, rgb).json()["id"]
    state = client.app.state
    Worker(state.settings, engine=state.engine, model=state.model).run_until_empty()
    view = render_perspective(rgb, 0.0, 0.0, 90.0, 192, 144)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if query(client, view).json()["results"]:
            break
        time.sleep(0.1)
    assert query(client, view).json()["results"][0]["panorama_id"] == pano_id
    assert client.delete(f"/panoramas/{pano_id}").status_code == 204
    assert query(client, view).json()["results"] == []


def test_a_panorama_polled_ready_is_in_the_very_next_answer(make_client):
    """Ready means searchable: with the refresher thread far off (an hour), the query itself
    brings the index up to date with the DB's ready set first."""
    from workers.ingest import Worker

    client = make_client(pano_height_px=QUERY_PANO_H, index_refresh_s=3600.0)
    rgb = synthetic_panorama(301, QUERY_PANO_H)
    pano_id = upload(client, rgb).json()["id"]
    state = client.app.state
    Worker(state.settings, engine=state.engine, model=state.model).run_until_empty()
    assert client.get(f"/panoramas/{pano_id}").json()["status"] == "ready"
    answer = query(client, render_perspective(rgb, 20.0, 0.0, 90.0, 192, 144)).json()
    assert answer["n_panoramas"] == 1
    assert [r["panorama_id"] for r in answer["results"]] == [pano_id]


def test_query_stage_times_are_in_the_metrics(client, three_panoramas):
    rgb, _ = next(iter(three_panoramas.values()))
    timings = query(client, render_perspective(rgb, 0.0, 0.0, 90.0, 192, 144)).json()["timings_ms"]
    text = client.get("/metrics").text
    for stage in timings:  # decode, cnn, search, load, rank, total (and any later stage)
        assert f'panoloc_query_stage_seconds_count{{stage="{stage}"}} 1.0' in text, stage


def test_query_error_paths(client):
    img = synthetic_panorama(2)[:, :128]
    cases = [
        ({"top_n": 0}, 422, "top_n"),
        ({"top_n": 101}, 422, "top_n"),
        ({"top_n": "many"}, 422, "top_n"),
        ({"fov_deg": 5}, 422, "fov_deg"),
        ({"fov_deg": 175}, 422, "fov_deg"),
        ({"lat": 47.0, "lon": 8.0}, 422, "lat, lon and radius_m"),
        ({"radius_m": 10}, 422, "lat, lon and radius_m"),
        ({"lat": 95, "lon": 8.0, "radius_m": 10}, 422, "lat"),
        ({"lat": 47, "lon": 8.0, "radius_m": -1}, 422, "radius_m"),
    ]
    for fields, status, expected in cases:
        r = query(client, img, **fields)
        assert r.status_code == status, (fields, r.text)
        assert expected in r.json()["detail"], (fields, r.json())
    assert query(client, b"not an image").status_code == 415
    assert client.post("/query", data={"top_n": "3"}).status_code == 422


def test_query_too_large(make_client):
    client = make_client(max_query_pixels=100 * 100, max_upload_bytes=20_000)
    r = query(client, np.zeros((101, 101, 3), np.uint8))
    assert r.status_code == 413 and "PANOLOC_MAX_QUERY_PIXELS" in r.json()["detail"]
    noisy = np.random.default_rng(0).integers(0, 256, (200, 200, 3), dtype=np.uint8)
    r = query(client, encode(noisy, "PNG"))
    assert r.status_code == 413 and "PANOLOC_MAX_UPLOAD_BYTES" in r.json()["detail"]


def test_query_work_is_bounded_by_its_aspect_and_resized_size(client, make_client):
    """A thin strip used to be resized to the panoramas' scale keeping its aspect (10 x 1000
    px -> 384 x 38400 px with the default model): now a 422 naming the setting."""
    rng = np.random.default_rng(3)
    for shape in ((1000, 10, 3), (10, 1000, 3)):  # portrait and landscape strips
        r = query(client, rng.integers(0, 256, shape, dtype=np.uint8))
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert "PANOLOC_MAX_QUERY_ASPECT" in detail and "100.0:1" in detail, detail
    assert query(client, rng.integers(0, 256, (400, 100, 3), dtype=np.uint8)).status_code == 200

    small = make_client(pano_height_px=QUERY_PANO_H, max_query_resized_pixels=20_000)
    photo = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    assert query(small, photo, fov_deg=90).status_code == 200  # 128 x 96 at 512 px / 360°
    r = query(small, photo, fov_deg=170)  # 256 x 192 = 49152 pixels
    assert r.status_code == 422, r.text
    assert "PANOLOC_MAX_QUERY_RESIZED_PIXELS" in r.json()["detail"]
    assert "256x192" in r.json()["detail"]


def test_a_query_needs_no_disk(client, three_panoramas):
    """The photo stays in memory: with the data directory unwritable (here its tmp folder
    is a file) queries still answer; they were a 503 when the photo was staged on disk."""
    import shutil

    tmp_dir = client.app.state.settings.uploads_tmp_dir
    shutil.rmtree(tmp_dir)
    tmp_dir.write_bytes(b"a file where the temporary folder should be")
    try:
        rgb, _ = next(iter(three_panoramas.values()))
        r = query(client, render_perspective(rgb, 0.0, 0.0, 90.0, 192, 144), fov_deg=90)
        assert r.status_code == 200, r.text
        assert r.json()["results"]
    finally:
        tmp_dir.unlink()
        tmp_dir.mkdir()


def test_the_milvus_backend_gives_the_faiss_answers(client, three_panoramas, make_client, tmp_path):
    """The same database served through milvus-lite (`PANOLOC_INDEX_URI`): the same ranked
    answers, the GPS prior as the engine's filter, and a delete gone at once."""
    pytest.importorskip("milvus_lite")
    ids = list(three_panoramas)
    milvus = make_client(pano_height_px=QUERY_PANO_H, index_uri=str(tmp_path / "milvus.db"))
    assert milvus.app.state.index.backend.name == "milvus"
    view = render_perspective(three_panoramas[ids[1]][0], 37.0, 0.0, 90.0, 192, 144)
    for fields in ({"fov_deg": 90, "top_n": 3}, {"lat": 47.0, "lon": 8.0, "radius_m": 120}):
        expected, got = query(client, view, **fields).json(), query(milvus, view, **fields).json()
        assert [r["panorama_id"] for r in got["results"]] == [r["panorama_id"] for r in expected["results"]]
        assert [r["score"] for r in got["results"]] == pytest.approx(
            [r["score"] for r in expected["results"]], abs=1e-3)
    near = query(milvus, view, lat=47.0, lon=8.0, radius_m=120).json()["results"]
    assert [r["panorama_id"] for r in near] == [ids[1], ids[0]]  # panorama 2 is 197 m away
    assert milvus.delete(f"/panoramas/{ids[1]}").status_code == 204
    assert ids[1] not in [r["panorama_id"] for r in query(milvus, view, top_n=3).json()["results"]]


def test_a_large_photo_is_decoded_at_the_size_the_model_needs_not_in_full(client, monkeypatch):
    """A 6000 x 6000 photo at 90° needs ~0.5 Mpx for the CNN; it was decoded at 36 Mpx
    (+895 MB for a 16-bit PNG). The decode must be asked for the reduced size."""
    import app.services.search as search

    asked = []
    decode = search.decode_image

    def spy(data, *args, **kwargs):
        out = decode(data, *args, **kwargs)
        asked.append((kwargs.get("min_size_px"), out.width, out.height))
        return out

    monkeypatch.setattr(search, "decode_image", spy)
    grey16 = np.tile((np.arange(2400, dtype=np.uint16) * 27)[None, :], (1800, 1))
    buf = io.BytesIO()
    Image.fromarray(grey16).save(buf, format="PNG")
    r = client.post("/query", files={"image": ("q.png", buf.getvalue(), "image/png")},
                    data={"fov_deg": "60"})
    assert r.status_code == 200, r.text
    (min_size, width, height), = asked
    assert min_size is not None and width < 1000, f"decoded at {width} x {height} for {min_size}"
    model = client.app.state.model
    need = model.query_decode_size_px(60.0, 2400, 1800)
    assert min_size == need and need[0] < 600
    assert need[0] <= width < 2 * need[0] + 2 and need[1] <= height < 2 * need[1] + 2


def test_a_photo_whose_decode_would_pass_the_decode_limit_is_413_from_its_header(make_client):
    """A WebP cannot be decoded at reduced scale (6000 x 6000 with alpha: +276 MB): above
    PANOLOC_MAX_QUERY_DECODE_MB it is refused before decoding; a JPEG of the same size is
    decoded small and passes."""
    client = make_client(max_query_decode_mb=16)
    y, x = np.mgrid[0:1600, 0:1600]
    rgba = np.dstack([x % 256, y % 256, (x + y) % 256, (x // 7) % 256]).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="WEBP", quality=50, method=0)
    r = client.post("/query", files={"image": ("q.webp", buf.getvalue(), "image/webp")})
    assert r.status_code == 413
    assert "PANOLOC_MAX_QUERY_DECODE_MB" in r.json()["detail"] and "1600x1600 WEBP" in r.json()["detail"]
    buf = io.BytesIO()
    Image.fromarray(rgba[:, :, :3]).save(buf, format="JPEG")
    assert client.post("/query", files={"image": ("q.jpg", buf.getvalue(), "image/jpeg")}).status_code == 200
