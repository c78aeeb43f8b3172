"""Recall@N and heading error from hand-made outcomes; table, JSON and plot outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.eval.report import QueryOutcome, markdown_table, plot_recall, score_method, write_json

# panoramas 0, 1, 2 on a line 100 m apart (0.0009° of latitude ~ 100 m); query at pano 1 + 10 m
PANOS = np.array([[47.0, 8.0], [47.0009, 8.0], [47.0018, 8.0]])
QUERIES = np.array([[47.00099, 8.0], [47.0, 8.0], [47.0018, 8.0], [47.0, 8.0]])


def test_recall_and_heading_error():
    outcomes = [
        QueryOutcome([1, 0, 2], heading_deg=355.0, query_ms=10),  # correct at 1 (10 m away)
        QueryOutcome([2, 1, 0], heading_deg=10.0, query_ms=20),  # correct at 3
        QueryOutcome([2], heading_deg=100.0, query_ms=30),  # correct at 1, truth heading unknown
        QueryOutcome([1, 2], heading_deg=0.0, query_ms=40),  # never correct
    ]
    r = score_method("m", outcomes, QUERIES, [5.0, 0.0, None, 0.0], PANOS, 0.5,
                     threshold_m=25.0, max_n=5)
    assert r.recall_curve == pytest.approx([0.5, 0.5, 0.75, 0.75, 0.75])
    assert r.recall_at == {1: 0.5, 5: 0.75}
    # only query 0 is correct at 1 with a known truth: |355 - 5| circular = 10
    assert r.heading_measured == 1 and r.median_heading_error_deg == pytest.approx(10.0)
    assert r.heading_within_10_deg == 1.0 and r.query_ms == 25.0
    tight = score_method("m", outcomes, QUERIES, [5.0, 0.0, None, 0.0], PANOS, 0.5,
                         threshold_m=5.0, max_n=5)
    assert tight.recall_at[1] == 0.25  # the 10 m answer is wrong at 5 m


def test_outputs(tmp_path):
    r = score_method("views", [QueryOutcome([0], 1.0, 5.0)], PANOS[:1], [0.0], PANOS, 0.1, max_n=20)
    table = markdown_table([r], "title", sanity=True)
    assert table.startswith("**SANITY CHECK (same capture)**")
    assert "| views | 100.0 | 100.0 | 100.0 | 100.0 | 1.0 | 100.0 | 0.100 | 5.0 |" in table
    assert "SANITY" not in markdown_table([r], "title", sanity=False)
    data = json.loads(write_json(tmp_path / "r.json", [r], {"label": "x"}).read_text())
    assert data["methods"][0]["recall_at"]["1"] == 1.0
    png = plot_recall(tmp_path / "r.png", [r], "t")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_recall_per_kind():
    outcomes = [QueryOutcome([1], None, 1), QueryOutcome([2, 1, 0], None, 1),
                QueryOutcome([2], None, 1), QueryOutcome([1, 2], None, 1)]
    r = score_method("m", outcomes, QUERIES, [None] * 4, PANOS, 0.1, max_n=20,
                     groups=["a", "b", "a", "b"])
    # a: correct at 1 and 1; b: correct at 3 and never
    assert r.recall_by_group == {"a": {"n_queries": 2, "recall_at": {1: 1.0, 5: 1.0, 10: 1.0}},
                                 "b": {"n_queries": 2, "recall_at": {1: 0.0, 5: 0.5, 10: 0.5}}}
    assert [q["kind"] for q in r.per_query] == ["a", "b", "a", "b"]
    table = markdown_table([r], "t", banner="**X**")
    assert table.startswith("**X**")
    assert "| m | 100.0 | 100.0 | 100.0 | 0.0 | 50.0 | 50.0 |" in table
    assert "per query kind" not in markdown_table([score_method(
        "m", outcomes, QUERIES, [None] * 4, PANOS, 0.1)], "t")


def test_per_result_records_get_their_correctness(tmp_path):
    records = [{"panorama": 1, "score": 0.8, "confidence": 0.7}, {"panorama": 2, "score": 0.6,
                                                                   "confidence": 0.1}]
    r = score_method("m", [QueryOutcome([1, 2], 0.0, 5.0, records)], QUERIES[:1], [None], PANOS,
                     0.1, threshold_m=25.0, max_n=5)
    stored = r.per_query[0]["results"]
    assert [x["correct"] for x in stored] == [True, False]  # 10 m and 90 m from the query
    assert records[0].get("correct") is None  # the outcome's own records are left as they were
    data = json.loads(write_json(tmp_path / "r.json", [r], {}).read_text())
    assert data["methods"][0]["per_query"][0]["results"][1] == {**records[1], "correct": False}
