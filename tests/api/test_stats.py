"""``GET /stats/accuracy``: 404 with what to run before any self-evaluation, the latest report
after one, behind the API keys when a key is set (anonymous only when none is)."""

from __future__ import annotations

import datetime as dt

from app.eval.self_eval.decision import decide
from app.eval.self_eval.outcomes import CropOutcome, summarize
from app.eval.self_eval.report import SelfEvalReport, write_report
from app.eval.self_eval.sampling import CROSS_TIME, SAME_CAPTURE
from tests.support import assert_error

WRITE_KEY = "w-key-1234567890"
QUERY_KEY = "q-key-0987654321"


def _outcome(variant: str, kind: str, crop: int, rank: int | None) -> CropOutcome:
    return CropOutcome(panorama_id=crop, kind=kind, width_px=640, crop=0, variant=variant,
                       fov_deg=70.0, yaw_deg=10.0, pitch_deg=1.0, n_positives=1,
                       first_positive_rank=rank, top1_score=0.6, top1_panorama_id=crop)


def _write_planted_report(data_dir) -> SelfEvalReport:
    base = [_outcome("default", CROSS_TIME, i, 1 if i < 12 else 3) for i in range(30)]
    base += [_outcome("default", SAME_CAPTURE, i, 1) for i in range(30)]
    lw = [_outcome("lw", CROSS_TIME, i, 1 if i < 24 else None) for i in range(30)]
    lw += [_outcome("lw", SAME_CAPTURE, i, 1) for i in range(30)]
    report = SelfEvalReport(
        created_at="2026-12-24T15:00:00+00:00", wall_s=12.5,
        parameters={"seed": 0, "max_panoramas": 200}, database={"n_indexed": 63},
        variants=["default", "lw"], rows=summarize(base + lw, ["default", "lw"], [250, 640]),
        decisions=[decide(base, lw, decided_at=dt.datetime(2026, 12, 24, tzinfo=dt.UTC))],
        outcomes=base + lw,
    )
    write_report(report, data_dir)
    return report


def test_no_self_evaluation_yet_is_a_404_that_says_what_to_run(client):
    detail = assert_error(client.get("/stats/accuracy"), 404)
    assert "panoloc eval self" in detail


def test_the_latest_report(client):
    _write_planted_report(client.app.state.settings.data_dir)
    r = client.get("/stats/accuracy")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["variants"] == ["default", "lw"] and body["wall_s"] == 12.5
    row = next(x for x in body["rows"]
               if x["kind"] == CROSS_TIME and x["width_px"] == 640 and x["variant"] == "lw")
    assert row["n_crops"] == 30 and row["r_at_1"] == 0.8 and row["r_at_5"] == 0.8
    assert 0.6 < row["r_at_1_ci95"][0] < 0.8 < row["r_at_1_ci95"][1]
    (decision,) = body["decisions"]
    assert decision["use_variant"] is True and decision["variant"] == "lw"
    kind = next(k for k in decision["kinds"] if k["kind"] == CROSS_TIME)
    assert (kind["wins"], kind["losses"], kind["discordant"]) == (12, 0, 12)
    assert kind["wins_beyond_noise"] is True and decision["decided_at"].startswith("2026-12-24")
    assert body["outcomes_file"] == "stats/accuracy-outcomes.json"
    assert "outcomes" not in body  # the per-crop outcomes stay in their file


def test_a_broken_report_is_a_503_that_says_to_run_again(client):
    path = client.app.state.settings.data_dir / "stats" / "accuracy.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{not json")
    assert "panoloc eval self" in assert_error(client.get("/stats/accuracy"), 503)


def test_a_key_is_needed_when_one_is_set(make_client):
    client = make_client(api_key=WRITE_KEY, query_api_key=QUERY_KEY)
    _write_planted_report(client.app.state.settings.data_dir)
    assert "X-API-Key" in assert_error(client.get("/stats/accuracy"), 401)
    assert_error(client.get("/stats/accuracy", headers={"X-API-Key": "wrong"}), 403)
    for key in (QUERY_KEY, WRITE_KEY):
        assert client.get("/stats/accuracy", headers={"X-API-Key": key}).status_code == 200


def test_the_write_key_alone_protects_it_too(make_client):
    client = make_client(api_key=WRITE_KEY)
    _write_planted_report(client.app.state.settings.data_dir)
    assert_error(client.get("/stats/accuracy"), 401)
    assert client.get("/stats/accuracy", headers={"X-API-Key": WRITE_KEY}).status_code == 200
